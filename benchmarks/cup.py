"""Ball-in-cup (the COT paper's ``cup``): CFM, COT, OT-CFM and LeRobot's Diffusion Policy and ACT, several seeds.

State observations (the cup's 4 numbers as ``observation.state``, the ball's as
``observation.environment_state``), the sampled PPO expert's 100 demonstrations
(``lerobot-cot-cup-demos``, made in ``<work>/demos`` with the expert in ``<work>/expert`` when absent),
the paper's settings (horizon 16, 2 observations, 8 executed, batch 64, K = 64) on the CPU U-Net
(64, 128, 256) of the Push-T rows (``configs/cup_state_<method>.json``; ACT at the Push-T rows' 128/512, one
observation), trained ``--steps`` through
``lerobot_cot.data.fast_data``. Every checkpoint is evaluated as the paper does: 150 env seeds from
10000, each twice (2 torch seeds for the policy's noise; ACT samples no noise, so once), success = a step of 200 ends with the ball in
the cup.
Flows at euler 1 / 2, midpoint 2, euler 4; Diffusion Policy at DDIM 4 / 20 and DDPM 100; ACT in its one pass
per chunk; the one-step objectives (shortcut, meanflow) at euler 1 / 2 / 4. Trainings and sweeps resume and are skipped when done.

    python benchmarks/cup.py --work <work> --budget independent:s1000,cot:s1000 --budget-steps 12000 --out benchmarks/results/cup
    python benchmarks/cup.py --work <work> --steps <budget> --jobs independent:s1000,cot:s1000,... --out benchmarks/results/cup

``--budget`` trains each job for ``--budget-steps`` (the flows' and DP's cosine schedule over them; ACT has
none), keeps a checkpoint every ``--save-freq`` steps and evaluates each at midpoint 2 (Diffusion Policy at
DDIM 20, ACT in its one pass; the shortcut and MeanFlow objectives at euler 1, their target), writing ``budget.{json,md}``; the budget is the last
checkpoint before the run gains less than 0.02. Job names as in ``pusht_evidence.py``:
``<method>[:<variant>]:s<seed>``, ``--extra VARIANT=ARGS`` for a variant's lerobot-train arguments.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from common import ACT_QUICK, ROOT, TINY_NET, as_cli_args, hide_work, mean_sem, write_json
from pusht_evidence import NOT_FLOWS, coupling_stats, objective_of, parse_job
from resumable_train import last_checkpoint, last_step, train

from lerobot_cot.eval.settings import load_results

FLOW_GRID = "euler:1,euler:2,midpoint:2,euler:4"
OBJECTIVE_GRID = "euler:1,euler:2,euler:4"
DIFFUSION_GRID = "ddim:4,ddim:20,ddpm:100"
ACT_GRID = "act:1"
BUDGET_SETTING = "midpoint:2"
START_SEED = 10_000  # the paper's test seeds
CONFIG = "cup_state"


def ensure_demos(work: Path) -> Path:
    """``<work>/demos``: the sampled expert's demonstrations, written (and the expert trained) if absent."""
    demos = work / "demos"
    if not (demos / "meta" / "info.json").is_file():
        subprocess.run([sys.executable, "-m", "lerobot_cot.envs.cup.demos", str(demos), "--episodes=100",
                        "--seed=0", f"--expert={work / 'expert'}", "--plot"], check=True, cwd=ROOT)  # fmt: skip
    return demos


def noise_seeds_of(method: str, noise_seeds: int) -> int:
    """Torch seeds per env seed: ACT's latent is zero at inference, so a second seed would repeat every rollout."""
    return 1 if method == "act" else noise_seeds


def sweep(work: Path, name: str, method: str, ckpt: Path, episodes: int, noise_seeds: int, threads: int,
          objective: str = "flow", grid: str | None = None, quick: bool = False) -> dict:  # fmt: skip
    """Evaluate one checkpoint on the cup protocol (``<work>/sweep/<name>/nfe_sweep.json``, reused when there)."""
    out = work / "sweep" / name
    done = out / "nfe_sweep.json"
    if done.is_file():
        return load_results(done)["checkpoints"][0]
    if grid is None:
        own = {"diffusion": DIFFUSION_GRID, "act": ACT_GRID}
        grid = own.get(method, FLOW_GRID if objective == "flow" else OBJECTIVE_GRID)
    cmd = [
        sys.executable, "-m", "lerobot_cot.eval.nfe_sweep", str(ckpt), f"--out={out}", f"--labels={name}",
        "--env=cup", f"--grid={grid}", f"--episodes={episodes}", f"--episodes-high-nfe={episodes}",
        "--low-nfe-max=1000", f"--seed={START_SEED}", f"--noise-seeds={noise_seeds_of(method, noise_seeds)}",
        f"--batch-size={min(50, episodes)}",
    ] + (["--episode-length=20"] if quick else [])  # fmt: skip
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    (work / "logs").mkdir(parents=True, exist_ok=True)
    with open(work / "logs" / f"sweep_{name}.log", "a") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT).returncode
    if rc != 0:
        raise RuntimeError(f"sweep of {name} failed ({rc}); see {work / 'logs' / f'sweep_{name}.log'}")
    return load_results(done)["checkpoints"][0]


def success(result: dict, solver: str, nfe: int | None) -> dict | None:
    return next((x for x in result["results"] if x["solver"] == solver and x["nfe_setting"] == nfe), None)


def budget_grid(method: str, extra: list[str]) -> str:
    """The one setting a budget run's checkpoints are evaluated at: midpoint 2 for the flow objective,
    DDIM 20 for Diffusion Policy, ACT's one pass, euler 1 (their target, as on Push-T) for the shortcut and
    MeanFlow objectives."""
    if method == "diffusion":
        return "ddim:20"
    if method == "act":
        return ACT_GRID
    return BUDGET_SETTING if objective_of(extra) == "flow" else "euler:1"


def budget_table(curves: dict[str, list[dict]]) -> str:
    """Success at the budget setting per checkpoint of each budget run, with the gain per checkpoint."""
    lines = ["| run | step | success ± s.e. (episodes) | gain |", "| --- | ---: | ---: | ---: |"]
    for name, rows in curves.items():
        prev = None
        for r in rows:
            gain = "–" if prev is None else f"{r['success_rate'] - prev:+.3f}"
            lines.append(f"| {name} | {r['step']} | {r['success_rate']:.3f} ± {r['success_rate_sem']:.3f} "
                         f"({r['n_episodes']}) | {gain} |")  # fmt: skip
            prev = r["success_rate"]
    return "\n".join(lines) + "\n"


def variant_tag(objective: str, variant: str) -> str:
    """`` (<variant>)`` unless the variant is empty or only names the objective (as ``shortcut`` does)."""
    return f" ({variant})" if variant not in ("", objective) else ""


def label(r: dict) -> str:
    objective = r.get("objective", "flow")
    base = {"independent": "CFM", "cot": "COT", "ot": "OT-CFM", "diffusion": "Diffusion Policy", "act": "ACT"}[r["method"]]
    return base + (f" {objective}" if objective != "flow" else "") + variant_tag(objective, r["variant"])


def seed_table(runs: list[dict]) -> str:
    """Per method and setting: success ± s.e. over training seeds (each seed 2 × 150 rollouts), the
    per-seed figures, and COT − CFM paired by seed."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        groups.setdefault(label(r), []).append(r)
    lines = ["| method | steps | seeds | setting | per seed | mean ± s.e. over seeds |",
             "| --- | ---: | --- | --- | --- | ---: |"]  # fmt: skip
    for name, rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["seed"])
        for x0 in rs[0]["sweep"]["results"]:
            vals = [
                x["success_rate"] for r in rs if (x := success(r["sweep"], x0["solver"], x0["nfe_setting"]))
            ]
            m, s = mean_sem(vals)
            setting = f"{x0['solver']} {x0['nfe_setting']}"
            lines.append(f"| {name} | {rs[0]['steps']} | {', '.join(str(r['seed']) for r in rs)} | {setting} | "
                         f"{'; '.join(f'{v:.3f}' for v in vals)} | {m:.3f}" + (f" ± {s:.3f} |" if len(vals) > 1 else " |"))  # fmt: skip
    by = {(r["method"], r.get("objective", "flow"), r["variant"], r["seed"]): r for r in runs}
    paired = []
    for (method, objective, variant, seed), cot in sorted(by.items()):
        cfm = by.get(("independent", objective, variant, seed))
        if method != "cot" or cfm is None:
            continue
        # Runs of one objective at two budgets (variants) are paired and averaged apart.
        kind = objective + variant_tag(objective, variant)
        for x0 in cot["sweep"]["results"]:
            if (y := success(cfm["sweep"], x0["solver"], x0["nfe_setting"])) is not None:
                paired.append((kind, x0["solver"], x0["nfe_setting"], seed, x0["success_rate"] - y["success_rate"]))
    if paired:
        lines += ["", "| COT − CFM, paired by seed | setting | seeds | per seed | mean ± s.e. |",
                  "| --- | --- | --- | --- | ---: |"]  # fmt: skip
        keys = sorted({p[:3] for p in paired}, key=lambda k: (k[0], k[2] or 0, k[1]))
        for kind, solver, nfe in keys:
            ds = [(p[3], p[4]) for p in paired if p[:3] == (kind, solver, nfe)]
            m, s = mean_sem([d for _, d in ds])
            lines.append(f"| {kind} | {solver} {nfe} | {', '.join(str(k) for k, _ in ds)} | "
                         f"{'; '.join(f'{d:+.3f}' for _, d in ds)} | {m:+.3f}" + (f" ± {s:.3f} |" if len(ds) > 1 else " |"))  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--work", type=Path, required=True, help="demos, runs, sweeps and logs (outside the repository)"
    )
    p.add_argument(
        "--demos", type=Path, default=None, help="the dataset (default: <work>/demos, made when absent)"
    )
    p.add_argument("--steps", type=int, default=None, help="training steps of each --jobs run (the budget)")
    p.add_argument("--jobs", default="")
    p.add_argument("--budget", default="", help="jobs whose checkpoints are each evaluated at one setting (budget_grid)")
    p.add_argument("--budget-steps", type=int, default=12_000)
    p.add_argument("--extra", action="append", default=[], help="VARIANT=lerobot-train args (repeatable)")
    p.add_argument("--episodes", type=int, default=150, help="env seeds per setting (each run twice)")
    p.add_argument("--noise-seeds", type=int, default=2)
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--save-freq", type=int, default=2000)
    p.add_argument("--evaluate-only", action="store_true",
                   help="train nothing: evaluate the checkpoints already there (after a change of the evaluation, "
                        "with the old sweeps moved away)")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="tiny network, 3 steps, 2 short episodes (a test)")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    quick: list[str] = []
    if a.quick:
        a.steps, a.budget_steps, a.save_freq, a.episodes, a.noise_seeds = 4, 4, 2, 2, 2
        quick = [*as_cli_args(TINY_NET), "--batch_size=8", "--policy.scheduler_warmup_steps=0", "--log_freq=1",
                 "--policy.num_clusters=4"]  # fmt: skip
    extras = {v: shlex.split(args) for v, _, args in (e.partition("=") for e in a.extra)}
    jobs, budget = ([parse_job(j) for j in s.split(",") if j] for s in (a.jobs, a.budget))
    if jobs and a.steps is None:
        p.error("--jobs needs --steps (the budget)")
    demos = a.demos or ensure_demos(a.work)

    def args_of(method: str, variant: str, seed: int) -> list[str]:
        key = f"{method}:{variant}" if variant else method
        if variant and key not in extras:
            raise ValueError(f"job {key}:s{seed}: no --extra {key}=...")
        if method == "act":  # ACT's own tiny network: none of the U-Net's arguments apply
            return [f"--seed={seed}", *(ACT_QUICK if a.quick else []), *extras.get(key, [])]
        extra = [f"--seed={seed}", *quick, *extras.get(key, [])]
        if method == "diffusion":  # LeRobot's diffusion config has no coupler or time embedding of ours
            extra = [e for e in extra if not e.startswith(("--policy.time_embed_dim", "--policy.spatial_softmax",
                                                            "--policy.num_clusters"))]  # fmt: skip
        return extra

    def command(job: tuple[str, str, str, int], steps_flag: str) -> str:
        name, method, variant, seed = job
        key = f"{method}:{variant}" if variant else method
        tail = f" --extra {shlex.quote(f'{key}=' + shlex.join(extras[key]))}" if key in extras else ""
        return f"python benchmarks/cup.py --work <work> {steps_flag} {key}:s{seed}{tail}" + (
            " --quick" if a.quick else ""
        )

    def run_budget(job: tuple[str, str, str, int]) -> dict:
        name, method, variant, seed = job
        work, extra = a.work / "budget", args_of(method, variant, seed)
        if not a.evaluate_only:
            train(work, name, method, a.budget_steps, a.save_freq, extra, a.threads, demos, CONFIG)
        grid = budget_grid(method, extra)
        rows = []
        for ck in sorted((work / "train" / name / "checkpoints").glob("[0-9]*")):
            r = sweep(work, f"{name}_{ck.name}", method, ck / "pretrained_model", a.episodes, a.noise_seeds,
                      a.threads, grid=grid, quick=a.quick)  # fmt: skip
            rows.append({"step": int(ck.name), **r["results"][0]})
        # its own setting and noise seeds: budget.json's file-level ones are the flows'
        return {"setting": grid, "noise_seeds": noise_seeds_of(method, a.noise_seeds), "curve": rows}

    def run_job(job: tuple[str, str, str, int]) -> dict:
        name, method, variant, seed = job
        extra = args_of(method, variant, seed)
        if a.evaluate_only:
            ckpt = last_checkpoint(a.work, name)
            if not ckpt.is_dir():
                raise FileNotFoundError(f"--evaluate-only: {name} has no checkpoint in {a.work / 'train'}")
        else:
            ckpt = train(a.work, name, method, a.steps, a.save_freq, extra, a.threads, demos, CONFIG)
        objective = objective_of(extra)
        result = sweep(
            a.work, name, method, ckpt, a.episodes, a.noise_seeds, a.threads, objective, quick=a.quick
        )
        result["path"] = hide_work(str(result["path"]), a.work)
        return {"name": name, "method": method, "variant": variant, "seed": seed, "steps": last_step(a.work / "train" / name),
                **({"objective": objective} if method not in NOT_FLOWS else {}),
                "command": hide_work(command(job, f"--steps {a.steps} --jobs"), a.work),
                "extra": [hide_work(e, a.work) for e in extra], "coupling_stats": coupling_stats(a.work / "logs" / f"train_{name}.log"), "sweep": result}  # fmt: skip

    with ThreadPoolExecutor(a.parallel) as pool:
        curves = dict(zip([j[0] for j in budget], pool.map(run_budget, budget), strict=True))
        runs = list(pool.map(run_job, jobs))
    if a.out is None:
        return
    a.out.mkdir(parents=True, exist_ok=True)
    if curves:
        old = a.out / "budget.json"
        kept = json.loads(old.read_text())["runs"] if old.is_file() else {}
        kept.update({n: {"command": command(j, f"--budget-steps {a.budget_steps} --budget"), **curves[n]}
                     for n, j in zip(curves, budget, strict=True)})  # fmt: skip
        for v in kept.values():
            for r in v["curve"]:
                r.pop("path", None)
        write_json(old, {"setting": BUDGET_SETTING, "episodes": a.episodes, "noise_seeds": a.noise_seeds,
                         "start_seed": START_SEED, "runs": kept})  # fmt: skip
        (a.out / "budget.md").write_text(budget_table({n: v["curve"] for n, v in kept.items()}))
        print(f"wrote {old} and budget.md")
    if runs:
        old = a.out / "runs.json"
        kept = [r for r in (json.loads(old.read_text())["runs"] if old.is_file() else [])
                if r["name"] not in {x["name"] for x in runs}]  # fmt: skip
        everything = kept + runs
        write_json(old, {"command": "python benchmarks/cup.py --work <work> --steps <steps> (each run's own in "
                         "its 'command')", "runs": everything})  # fmt: skip
        (a.out / "table.md").write_text(seed_table(everything))
        print(f"wrote {old} and table.md")


if __name__ == "__main__":
    main()
