"""Converged Push-T comparison: CFM vs COT vs OT-CFM vs LeRobot's Diffusion Policy, several training seeds.

Keypoint observations, the first 90 human demonstrations, U-Net (64, 128, 256), batch 64, EMA for the
flows, AdamW lr 1e-4 with a cosine schedule (``configs/pusht_keypoints_<method>.json``), trained for
``--steps`` (the budget at which a CFM run stops gaining: see benchmarks/README.md) through
``lerobot_cot.data.fast_data``. Each flow checkpoint is swept at euler 1, euler 2 and midpoint 2 on the
same 100 env seeds and at euler 4 and dopri5 on 50 of them; each Diffusion Policy checkpoint at DDIM 10
(100 episodes) and DDPM 100 (50). Every training resumes after an interruption and every finished
training or sweep is skipped, so the script can be rerun until the table is complete.

    python benchmarks/pusht_evidence.py --work ../cot_runs --steps 6000 --out benchmarks/results/pusht_converged
    python benchmarks/pusht_evidence.py --jobs cot:K16:s1000 --extra "cot:K16=--policy.num_clusters=16" ...

Job names are ``<method>:<variant>:s<seed>``; ``--extra VARIANT=ARGS`` gives a variant its lerobot-train
arguments (a plain ``<method>:s<seed>`` is the config as it is), ``{seed}`` in them the job's seed: a
student of each seed's own teacher is ``--policy.teacher_path=<work>/train/independent_s{seed}/...``. A
student (``--policy.coupling=teacher``) is swept at euler 1 / 2 / 4 and its row names its teacher.
"""

import argparse
import json
import os
import shlex
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from common import (
    ACT_QUICK,
    DP_QUICK,
    ROOT,
    TINY_NET,
    add_zarr_argument,
    as_cli_args,
    hide_work,
    repo_path,
    write_json,
)
from resumable_train import last_checkpoint, last_step, train

from lerobot_cot.eval.settings import load_results

FLOW_GRID = "euler:1,euler:2,midpoint:2,euler:4,dopri5"
# objective shortcut / meanflow (their own N-step rules) and the students of a teacher: every setting on the
# full --episodes
OBJECTIVE_GRID = "euler:1,euler:2,euler:4"
DIFFUSION_GRID = "ddim:10,ddpm:100"
NOT_FLOWS = ("diffusion", "act")  # LeRobot's own policies: their own settings, no objective
STEP1 = (
    [f"independent:s{s}" for s in (1000, 2000, 3000)]
    + [f"cot:s{s}" for s in (1000, 2000, 3000)]
    + [f"diffusion:s{s}" for s in (1000, 2000)]
    + ["ot:s1000"]
)


def parse_job(spec: str) -> tuple[str, str, str, int]:
    """``cot:K16:s1000`` -> (run name, method, variant, seed)."""
    parts = spec.split(":")
    if len(parts) not in (2, 3) or not parts[-1].startswith("s") or not parts[-1][1:].isdigit():
        raise ValueError(f"job {spec!r}: expected <method>[:<variant>]:s<seed>")
    method, variant, seed = parts[0], (parts[1] if len(parts) == 3 else ""), int(parts[-1][1:])
    if method not in ("cot", "independent", "ot", "diffusion", "act"):
        raise ValueError(f"job {spec!r}: unknown method {method!r}")
    name = f"{method}{'_' + variant if variant else ''}_s{seed}"
    return name, method, variant, seed


def _last_arg(args: list[str], name: str, default: str) -> str:
    """The value the last ``--policy.<name>=`` of lerobot-train arguments sets (``default`` when none does)."""
    found = [a.split("=", 1)[1] for a in args if a.startswith(f"--policy.{name}=")]
    return found[-1] if found else default


def objective_of(args: list[str]) -> str:
    """The training objective a run's lerobot-train arguments set (``flow`` when none does)."""
    return _last_arg(args, "objective", "flow")


def teacher_of(args: list[str]) -> dict:
    """A student's provenance from its lerobot-train arguments (empty for a run trained on the dataset): the
    teacher run's name and sampler, and its training steps when its checkpoint records them."""
    if coupling_of(args) != "teacher":
        return {}
    opts = dict(a.split("=", 1) for a in args if a.startswith("--policy.teacher_"))
    path = Path(opts["--policy.teacher_path"])
    teacher = {"name": path.parents[2].name if len(path.parents) > 2 else str(path),
               "solver": opts.get("--policy.teacher_solver"),
               "num_inference_steps": int(n) if (n := opts.get("--policy.teacher_num_inference_steps")) else None}  # fmt: skip
    cfg = path / "train_config.json"
    steps = json.loads(cfg.read_text())["steps"] if cfg.is_file() else None
    return {"coupling": "teacher", "teacher": teacher, "teacher_steps": steps}


def optimiser_of(ckpt: Path) -> dict:
    """What a baseline's checkpoint trained with: LeRobot's policy preset, or the optimiser and scheduler
    given instead (``--use_policy_training_preset=false``), and ACT's KL weight."""
    cfg_path = ckpt / "train_config.json"
    if not cfg_path.is_file():
        return {}
    cfg = json.loads(cfg_path.read_text())
    opt, sched, policy = cfg.get("optimizer") or {}, cfg.get("scheduler"), cfg["policy"]
    row = {"policy_training_preset": cfg.get("use_policy_training_preset", True),
           "optimizer": opt.get("type"), "optimizer_lr": opt.get("lr"), "optimizer_weight_decay": opt.get("weight_decay"),
           "scheduler": sched}  # fmt: skip
    if "kl_weight" in policy:
        row["kl_weight"] = policy["kl_weight"]
    return row


def network_of(ckpt: Path) -> dict:
    """A flow checkpoint's U-Net widths, and for a student whether it started from its teacher's weights."""
    cfg_path = ckpt / "config.json"
    if not cfg_path.is_file():
        return {}
    cfg = json.loads(cfg_path.read_text())
    row = {"down_dims": cfg.get("down_dims")}
    if cfg.get("coupling") == "teacher":
        row["teacher_init"] = cfg.get("teacher_init")
    return row


def coupling_of(args: list[str]) -> str:
    """The coupling a run's lerobot-train arguments set ('' when none does: the config's)."""
    return _last_arg(args, "coupling", "")


def sweep_dir(work: Path, name: str, start_seed: int = 100_000, tag: str = "") -> Path:
    """Where a run's sweep from env seed ``start_seed`` goes (``tag``: another checkpoint's, ``_at<step>``)."""
    return work / "sweep" / f"{name}{tag}{f'_from{start_seed}' if start_seed != 100_000 else ''}"


def sweep(work: Path, name: str, method: str, ckpt: Path, episodes: int, threads: int, quick: bool = False,
          objective: str = "flow", coupling: str = "", start_seed: int = 100_000, tag: str = "") -> dict:  # fmt: skip
    """The run's sweep from env seed ``start_seed``. From the tables' 100000 a many-step setting (dopri5,
    DDPM 100) gets 50 episodes; from any other range (held out) every setting gets ``episodes``. ``tag``
    names another checkpoint's folder (``_at<step>``)."""
    held_out = start_seed != 100_000
    out = sweep_dir(work, name, start_seed, tag)
    done = out / "nfe_sweep.json"
    if done.is_file():
        return load_results(done)["checkpoints"][0]
    grid, low_max, high = (DIFFUSION_GRID, 10, 50) if method == "diffusion" else (FLOW_GRID, 2, 50)
    if held_out:
        high = episodes
    if objective != "flow" or coupling == "teacher":  # a student: its few steps, not the teacher's dopri5
        grid, low_max = OBJECTIVE_GRID, 4
    if quick:
        grid = "ddim:2" if method == "diffusion" else "euler:1,midpoint:2"
    if method == "act":  # one pass per chunk
        grid, low_max = "act:1", 1
    cmd = [
        sys.executable, "-m", "lerobot_cot.eval.nfe_sweep", str(ckpt), f"--out={out}", f"--labels={name}",
        f"--grid={grid}", f"--episodes={episodes}", f"--episodes-high-nfe={min(high, episodes)}",
        f"--low-nfe-max={low_max}", f"--seed={start_seed}", f"--batch-size={min(50, episodes)}",
    ] + (["--episode-length=20"] if quick else [])  # fmt: skip
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    log = work / "logs" / f"sweep_{out.name}.log"
    with open(log, "a") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT).returncode
    if rc != 0:
        raise RuntimeError(f"sweep of {out.name} failed ({rc}); see {log}")
    return load_results(done)["checkpoints"][0]


def job_command(method: str, variant: str, seed: int, steps: int, args: list[str], quick: bool = False) -> str:
    """The driver invocation that trains and sweeps one job (recorded next to its result); ``args`` are
    its ``--extra`` arguments."""
    key = f"{method}:{variant}" if variant else method
    job = f"{key}:s{seed}"
    # each argument quoted only where the shell would split it ({seed} stays as written: the outer quotes keep it)
    inner = " ".join(x if not any(c.isspace() or c in "'\"" for c in x) else shlex.quote(x) for x in args)
    tail = f" --extra {shlex.quote(f'{key}=' + inner)}" if args else ""
    return f"python benchmarks/pusht_evidence.py --work <work> --steps {steps} --jobs {job}{tail}" + (
        " --quick" if quick else ""
    )


def coupling_stats(log: Path) -> dict:
    """Means of the coupling statistics of lerobot-train's log lines over the second half of training."""
    import re

    keys = ("cost_before", "cost_after", "action_cost_before", "action_cost_after", "clusters", "gamma", "teacher_nfe",
            "teacher_gap")
    text = log.read_text(errors="replace") if log.is_file() else ""
    rows = [dict(re.findall(r"\b(" + "|".join(keys) + r"):(-?[0-9.e+-]+)", line)) for line in re.split(r"[\r\n]", text)]
    rows = [{k: float(v) for k, v in r.items()} for r in rows if r]
    tail = rows[len(rows) // 2 :]
    return {k: sum(r[k] for r in tail if k in r) / n for k in keys if (n := sum(k in r for r in tail))}


def seed_table(runs: list[dict]) -> str:
    """Per method and setting: each seed's coverage ± s.e. over episodes, the mean ± s.e. over seeds, and
    for flows the gap from euler 1 to dopri5 (how much a straighter flow would still gain)."""
    import numpy as np

    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["method"], r["variant"]), []).append(r)
    lines = ["| method | variant | steps | seeds | setting | per seed (avg max coverage ± s.e.) | mean ± s.e. over seeds |",
             "| --- | --- | ---: | --- | --- | --- | ---: |"]  # fmt: skip
    for (method, variant), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["seed"])
        settings = [(x["solver"], x["nfe_setting"]) for x in rs[0]["sweep"]["results"]]
        for solver, nfe in settings + ([("gap", None)] if method not in NOT_FLOWS else []):
            vals, cells = [], []
            for r in rs:
                res = {(x["solver"], x["nfe_setting"]): x for x in r["sweep"]["results"]}
                if solver == "gap":
                    if ("euler", 1) in res and ("dopri5", None) in res:
                        v = res[("dopri5", None)]["avg_max_reward"] - res[("euler", 1)]["avg_max_reward"]
                        vals.append(v)
                        cells.append(f"{v:+.3f}")
                    continue
                x = res.get((solver, nfe))
                if x:
                    vals.append(x["avg_max_reward"])
                    cells.append(f"{x['avg_max_reward']:.3f} ± {x['avg_max_reward_sem']:.3f} ({x['n_episodes']})")
            if not vals:
                continue
            mean = f"{np.mean(vals):.3f}" + (f" ± {np.std(vals, ddof=1) / np.sqrt(len(vals)):.3f}" if len(vals) > 1 else "")
            name = "euler 1 → dopri5 gap" if solver == "gap" else (f"{solver} {nfe}" if nfe else solver)
            lines.append(f"| {method} | {variant or '–'} | {rs[0]['steps']} | {', '.join(str(r['seed']) for r in rs)} "
                         f"| {name} | {'; '.join(cells)} | {mean} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def heldout_table(runs: list[dict]) -> str:
    """Per method, variant and setting, for the runs with a held-out sweep: each seed's coverage on the
    tables' env seeds (100000...) beside the same checkpoint's on the held-out ones, and the difference;
    then the means over seeds and the mean paired difference ± s.e. over seeds."""
    import numpy as np

    groups: dict[tuple[str, str, int], list[dict]] = {}
    for r in runs:
        if r.get("heldout_sweep"):
            groups.setdefault((r["method"], r["variant"], r["steps"]), []).append(r)
    lines = ["| method | variant | steps | setting | per seed: 100000… → held-out (episodes) | mean 100000… | "
             "mean held-out | held-out − 100000…, ± s.e. over seeds |",
             "| --- | --- | ---: | --- | --- | ---: | ---: | ---: |"]  # fmt: skip
    for (method, variant, steps), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["seed"])
        for solver, nfe in [(x["solver"], x["nfe_setting"]) for x in rs[0]["heldout_sweep"]["results"]]:
            a, b, cells = [], [], []
            for r in rs:
                x = {(y["solver"], y["nfe_setting"]): y for y in r["sweep"]["results"]}.get((solver, nfe))
                y = {(z["solver"], z["nfe_setting"]): z for z in r["heldout_sweep"]["results"]}.get((solver, nfe))
                if x and y:
                    a.append(x["avg_max_reward"])
                    b.append(y["avg_max_reward"])
                    cells.append(f"{r['seed']}: {a[-1]:.3f} ({x['n_episodes']}) → {b[-1]:.3f} ({y['n_episodes']})")
            if not a:
                continue
            d = np.subtract(b, a)
            err = f" ± {d.std(ddof=1) / np.sqrt(len(d)):.3f}" if len(d) > 1 else ""
            name = f"{solver} {nfe}" if nfe else solver
            lines.append(f"| {method} | {variant or '–'} | {steps} | {name} | {'; '.join(cells)} | {np.mean(a):.3f} "
                         f"| {np.mean(b):.3f} | {d.mean():+.3f}{err} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _flow_groups(runs: list[dict]) -> dict[tuple[str, str], list[dict]]:
    """The flow runs (not Diffusion Policy, not ACT) by (method, variant)."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        if r["method"] not in NOT_FLOWS:
            groups.setdefault((r["method"], r["variant"]), []).append(r)
    return groups


def _steps_seeds(rs: list[dict]) -> str:
    """The ``| steps | seeds`` cells of one setting."""
    return (f"{', '.join(sorted({str(r['steps']) for r in rs}))} "
            f"| {', '.join(str(r['seed']) for r in sorted(rs, key=lambda r: r['seed']))}")  # fmt: skip


def _seed_stats(rs: list[dict], solver: str, nfe: int | None) -> tuple[float, float, int] | None:
    """Mean over seeds, its s.e. (0 for one seed) and the number of seeds of one setting's coverage."""
    import numpy as np

    vals = [x["avg_max_reward"] for r in rs for x in r["sweep"]["results"]
            if x["solver"] == solver and x["nfe_setting"] == nfe]  # fmt: skip
    if not vals:
        return None
    return float(np.mean(vals)), (float(np.std(vals, ddof=1) / np.sqrt(len(vals))) if len(vals) > 1 else 0.0), len(vals)


def room_table(runs: list[dict]) -> str:
    """The coupling's room per flow setting: the pair-cost cut its coupling makes (training log, second
    half), the distinct clusters per coupling problem (a batch, or a pool with coupling_pool), coverage
    at NFE 1 and 2 (mean ± s.e. over seeds) and the euler 1 -> dopri5 gap."""
    import numpy as np

    groups = _flow_groups(runs)
    lines = ["| coupling | setting | steps | seeds | action pair cost after / before | cut | distinct clusters per coupling "
             "| euler 1 | euler 2 | midpoint 2 | gap euler 1 → dopri5 |",
             "| --- | --- | ---: | --- | --- | ---: | ---: | --- | --- | --- | --- |"]  # fmt: skip

    def cell(v: tuple[float, float, int] | None) -> str:
        return "–" if v is None else f"{v[0]:.3f}" + (f" ± {v[1]:.3f}" if v[2] > 1 else "")

    for (method, variant), rs in sorted(groups.items()):
        stats = [r["coupling_stats"] for r in rs if "action_cost_before" in r["coupling_stats"]]  # not a student's
        before = sum(s_["action_cost_before"] for s_ in stats) / len(stats) if stats else float("nan")
        after = sum(s_["action_cost_after"] for s_ in stats) / len(stats) if stats else float("nan")
        clusters = [s_["clusters"] for s_ in stats if "clusters" in s_]
        gaps = []
        for r in rs:
            res = {(x["solver"], x["nfe_setting"]): x["avg_max_reward"] for x in r["sweep"]["results"]}
            if ("euler", 1) in res and ("dopri5", None) in res:
                gaps.append(res[("dopri5", None)] - res[("euler", 1)])
        gap = (f"{np.mean(gaps):+.3f}" + (f" ± {np.std(gaps, ddof=1) / np.sqrt(len(gaps)):.3f}" if len(gaps) > 1 else "")
               if gaps else "–")  # fmt: skip
        lines.append(
            f"| {method} | {variant or 'default'} | {_steps_seeds(rs)} "
            + (f"| {after:.2f} / {before:.2f} | {100 * (1 - after / before):.1f}% " if stats else "| – | – ")  # a student
            + f"| {f'{sum(clusters) / len(clusters):.1f}' if clusters else '–'} "
            f"| {cell(_seed_stats(rs, 'euler', 1))} | {cell(_seed_stats(rs, 'euler', 2))} "
            f"| {cell(_seed_stats(rs, 'midpoint', 2))} | {gap} |"
        )
    return "\n".join(lines) + "\n"


def _setting_stats(rs: list[dict], solver: str, nfe: int | None) -> tuple[float, float] | None:
    """Mean coverage of one setting and its s.e.: over seeds with two or more, else over episodes."""
    v = _seed_stats(rs, solver, nfe)
    if v is None or v[2] > 1:
        return v and v[:2]
    x = next(x for x in rs[0]["sweep"]["results"] if x["solver"] == solver and x["nfe_setting"] == nfe)
    return v[0], x["avg_max_reward_sem"]


def verdict_table(runs: list[dict]) -> str:
    """Each flow setting against plain CFM (``independent``, default) at euler 1, euler 2 and midpoint 2:
    the difference, its s.e. (both settings' s.e. in quadrature) and whether it beats CFM by more than
    two of them."""
    import math

    groups = _flow_groups(runs)
    base = groups.get(("independent", ""))
    lines = ["| coupling | setting | steps | seeds | Δ euler 1 (s.e.) | Δ euler 2 (s.e.) | Δ midpoint 2 (s.e.) "
             "| beats CFM by > 2 s.e. |", "| --- | --- | ---: | --- | --- | --- | --- | --- |"]  # fmt: skip
    if not base:
        return "\n".join(lines) + "\n"
    for (method, variant), rs in sorted(groups.items()):
        if (method, variant) == ("independent", ""):
            continue
        cells, wins = [], []
        for solver, nfe in (("euler", 1), ("euler", 2), ("midpoint", 2)):
            a, b = _setting_stats(rs, solver, nfe), _setting_stats(base, solver, nfe)
            if a is None or b is None:
                cells.append("–")
                continue
            d, se = a[0] - b[0], math.hypot(a[1], b[1])
            cells.append(f"{d:+.3f} ({se:.3f})")
            if d > 2 * se:
                wins.append(f"{solver} {nfe}")
        lines.append(f"| {method} | {variant or 'default'} | {_steps_seeds(rs)} | {' | '.join(cells)} "
                     f"| {', '.join(wins) if wins else 'no'} |")  # fmt: skip
    return "\n".join(lines) + "\n"


# The settings README's advice recommends, and the baselines a LeRobot user would pick instead: the plot's
# first panel. Every other (method, variant) is an ablation, drawn in the second panel beside plain CFM.
RECOMMENDED = {("independent", ""), ("cot", ""), ("independent", "shortcut10k"), ("independent", "meanflow"),
               ("diffusion", "envnorm"), ("act", "")}  # fmt: skip
LABELS = {("independent", ""): "CFM (independent)", ("cot", ""): "COT (K = 64)",
          ("independent", "shortcut10k"): "shortcut, CFM pairs, 10k steps",
          ("independent", "meanflow"): "MeanFlow, CFM pairs", ("diffusion", "envnorm"): "Diffusion Policy",
          ("diffusion", ""): "Diffusion Policy, keypoints unnormalised", ("act", ""): "ACT"}  # fmt: skip


def _draw_settings(ax, groups: dict[tuple[str, str], list[dict]]) -> None:
    """One line per setting: euler 1 / 2 / 4 joined, midpoint 2 and dopri5 (at its measured mean NFE) as
    markers, a baseline's own settings (DP's DDIM 10 / DDPM 100, ACT's one pass) as squares."""
    import numpy as np

    for (method, variant), rs in sorted(groups.items()):
        n = len(rs)
        label = LABELS.get((method, variant), f"{method}{' ' + variant if variant else ''}")
        name = f"{label} ({n} seed{'s' if n > 1 else ''})"
        if method in ("diffusion", "act"):
            own = (("ddim", 10), ("ddpm", 100)) if method == "diffusion" else (("act", 1),)
            pts = [(k, v) for s_, k in own if (v := _seed_stats(rs, s_, k))]
            if pts:
                ax.errorbar([k for k, _ in pts], [v[0] for _, v in pts], [v[1] for _, v in pts], marker="s",
                            capsize=3, label=name)  # fmt: skip
            continue
        pts = [(k, v) for k in (1, 2, 4) if (v := _seed_stats(rs, "euler", k))]
        if not pts:
            continue
        line = ax.errorbar([k for k, _ in pts], [v[0] for _, v in pts], [v[1] for _, v in pts], marker="o",
                           capsize=3, label=name)  # fmt: skip
        color = line[0].get_color()
        mid = _seed_stats(rs, "midpoint", 2)
        if mid:
            ax.errorbar([2.1], [mid[0]], [mid[1]], marker="D", mfc="none", color=color, capsize=3)
        nfe = [x["nfe_per_chunk"] for r in rs for x in r["sweep"]["results"] if x["solver"] == "dopri5"]
        dop = _seed_stats(rs, "dopri5", None)
        if dop and nfe:
            ax.errorbar([float(np.mean(nfe))], [dop[0]], [dop[1]], marker="*", ms=10, color=color, capsize=3)
    ax.set_xscale("log")
    ax.set_xlabel("network evaluations per chunk (log; ◇ midpoint 2, ★ dopri5 at its mean NFE)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3)  # below: many settings


def plot_coverage(runs: list[dict], path: Path) -> None:
    """Coverage vs NFE in two panels: the recommended settings with Diffusion Policy (and ACT), and the
    ablations beside plain CFM; error bars: s.e. over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["method"], r["variant"]), []).append(r)
    main = {k: v for k, v in groups.items() if k in RECOMMENDED}
    ablations = {k: v for k, v in groups.items() if k not in RECOMMENDED}
    if ("independent", "") in groups:
        ablations[("independent", "")] = groups[("independent", "")]  # the reference each ablation varies
    fig, (left, right) = plt.subplots(1, 2, figsize=(14, 6.4), sharey=True)
    tab20 = plt.get_cmap("tab20").colors
    for ax in (left, right):
        ax.set_prop_cycle(color=[*tab20[::2], *tab20[1::2]])  # distinct colours, the strong ones first
    _draw_settings(left, main)
    _draw_settings(right, ablations)
    left.set_ylabel("average max coverage")
    left.set_title("Push-T keypoints: recommended settings and baselines")
    right.set_title("ablations (K, pool, batch 256, γ rule, time draws, objectives' other runs)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, required=True, help="runs, sweeps and logs (outside the repository)")
    p.add_argument("--steps", type=int, required=True)
    add_zarr_argument(p)
    p.add_argument("--jobs", default=",".join(STEP1))
    p.add_argument("--extra", action="append", default=[], help="VARIANT=lerobot-train args (repeatable; {seed} is the job's seed)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--save-freq", type=int, default=2000)
    p.add_argument("--dataset-root", type=Path, default=None, help="default: <work>/datasets/pusht_cchi_90")
    p.add_argument("--heldout-seed", type=int, default=None,
                   help="also sweep each run from this env seed (200000: held out), --episodes for every setting")
    p.add_argument("--every-checkpoint", action="store_true",
                   help="also sweep every saved checkpoint (a budget curve), from env seed 100000")
    p.add_argument("--quick", action="store_true", help="tiny network, 3 steps, 2 short episodes (a test)")
    p.add_argument("--report-only", action="store_true", help="write --out from the finished runs, train nothing")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    quick: list[str] = []
    quick_of: dict[str, list[str]] = {}
    if a.quick:
        a.steps, a.save_freq, a.episodes = 3, 3, 2
        short = ["--batch_size=8", "--policy.scheduler_warmup_steps=0", "--log_freq=1"]
        quick = [*as_cli_args(TINY_NET), *short]
        # LeRobot's baselines take their own tiny networks (common.py), not the flows' TINY_NET
        quick_of = {"act": ACT_QUICK, "diffusion": [*DP_QUICK, *short]}
    extras = {}
    for e in a.extra:
        variant, _, args = e.partition("=")
        extras[variant] = shlex.split(args)
    jobs = [parse_job(j) for j in a.jobs.split(",") if j]
    (a.work / "logs").mkdir(parents=True, exist_ok=True)
    root = a.dataset_root or a.work / "datasets" / "pusht_cchi_90"
    if not a.report_only and not (root / "meta" / "info.json").is_file():
        subprocess.run([sys.executable, "-m", "lerobot_cot.data.pusht_convert",
                        str(a.zarr), str(root),
                        "--episodes=90", "--repo-id=local/pusht_cchi_90", "--no-images"], check=True)  # fmt: skip
    lock = threading.Lock()

    def variant_args(method: str, variant: str, seed: int | None = None) -> list[str]:
        """A variant's --extra arguments; with ``seed``, its ``{seed}`` filled in (a student's own teacher)."""
        args = extras.get(f"{method}:{variant}" if variant else method, [])
        return args if seed is None else [x.replace("{seed}", str(seed)) for x in args]

    def record(job: tuple[str, str, str, int], extra: list[str], ckpt: Path, result: dict, quick: bool = False,
               more: dict | None = None) -> dict:  # fmt: skip
        """One run's row of runs.json (a training run or a report read back from the work folder); ``more``:
        its held-out sweep and its checkpoints' sweeps."""
        name, method, variant, seed = job
        return {"name": name, "method": method, "variant": variant, "seed": seed, "steps": a.steps,
                **({"objective": objective_of(extra), **network_of(ckpt)} if method not in NOT_FLOWS else optimiser_of(ckpt)), "command": job_command(method, variant, seed, a.steps, variant_args(method, variant), quick),
                **teacher_of(extra), "extra": extra, "checkpoint": repo_path(ckpt), "coupling_stats":
                coupling_stats(a.work / "logs" / f"train_{name}.log"), "sweep": result, **(more or {})}  # fmt: skip

    def more_sweeps(job: tuple[str, str, str, int], ckpt: Path, extra: list[str], last: dict,
                    report_only: bool = False) -> dict:  # fmt: skip
        """The held-out sweep (``heldout_sweep``, with its ``start_seed``) and the sweeps of the earlier
        checkpoints (``checkpoint_sweeps`` by step; the last one is ``last``, the run's sweep), as asked for;
        ``report_only``: only those on disk."""
        name, method, _, _ = job
        more: dict = {}

        def one(path: Path, start_seed: int = 100_000, tag: str = "") -> dict | None:
            done = sweep_dir(a.work, name, start_seed, tag) / "nfe_sweep.json"
            if report_only:
                return load_results(done)["checkpoints"][0] if done.is_file() else None
            return sweep(a.work, name, method, path, a.episodes, a.threads, a.quick, objective_of(extra), coupling_of(extra),
                         start_seed, tag)  # fmt: skip

        if a.heldout_seed is not None and (r := one(ckpt, a.heldout_seed)) is not None:
            more["heldout_sweep"] = {"start_seed": a.heldout_seed, **r}
        if a.every_checkpoint:
            steps = sorted(int(c.name) for c in ckpt.parents[1].iterdir() if c.name.isdigit())
            found = {str(k): r for k in steps[:-1] if (r := one(ckpt.parents[1] / f"{k:06d}" / "pretrained_model", tag=f"_at{k}"))}
            more["checkpoint_sweeps"] = {**found, str(steps[-1]): last} if steps else found
        return more

    def run(job: tuple[str, str, str, int]) -> dict:
        name, method, variant, seed = job
        extra = [f"--seed={seed}", *quick_of.get(method, quick), *variant_args(method, variant, seed)]
        if variant and f"{method}:{variant}" not in extras:
            raise ValueError(f"job {name}: no --extra {method}:{variant}=...")
        ckpt = train(a.work, name, method, a.steps, a.save_freq, extra, a.threads, root)
        with lock:
            print(f"trained {name} ({last_step(a.work / 'train' / name)} steps)", flush=True)
        result = sweep(a.work, name, method, ckpt, a.episodes, a.threads, a.quick, objective_of(extra),
                       coupling_of(extra))
        more = more_sweeps(job, ckpt, extra, result)
        with lock:
            print(f"swept {name}", flush=True)
        return record(job, extra, ckpt, result, a.quick, more)

    if a.report_only:  # read what is on disk; never train, resume or convert
        runs = []
        for job in jobs:
            name, method, variant, seed = job
            done = a.work / "sweep" / name / "nfe_sweep.json"
            if done.is_file() and last_step(a.work / "train" / name) == a.steps:
                extra = [f"--seed={seed}", *variant_args(method, variant, seed)]
                ckpt = last_checkpoint(a.work, name)
                result = load_results(done)["checkpoints"][0]
                runs.append(record(job, extra, ckpt, result, more=more_sweeps(job, ckpt, extra, result, report_only=True)))
    else:
        with ThreadPoolExecutor(a.parallel) as pool:
            runs = list(pool.map(run, jobs))
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        old = a.out / "runs.json"
        recorded = json.loads(old.read_text())["runs"] if old.is_file() else []
        kept = [r for r in recorded if r["name"] not in {x["name"] for x in runs}]
        for r in kept:  # rows from before the objective axis trained the flow objective
            if r["method"] not in NOT_FLOWS:
                r.setdefault("objective", "flow")
        for r in runs:  # the work folder lies outside the repository: name it, not the machine's path
            r["checkpoint"] = hide_work(r["checkpoint"], a.work)
            for x in [r["sweep"], r.get("heldout_sweep", {}), *r.get("checkpoint_sweeps", {}).values()]:
                if "path" in x:
                    x["path"] = hide_work(str(x["path"]), a.work)
        if a.report_only:  # a report keeps what an earlier write recorded and this work folder lacks
            by_name = {x["name"]: x for x in recorded}
            for r in runs:
                old_row = by_name.get(r["name"], {})
                for key in ("heldout_sweep", "checkpoint_sweeps"):
                    if key in old_row and key not in r:
                        r[key] = old_row[key]
        everything = kept + runs
        write_json(old, {"command": "python benchmarks/pusht_evidence.py --work <work> --steps <steps> "
                         "(each run's own in its 'command')", "runs": everything}, indent=1)  # fmt: skip
        old.write_text(hide_work(old.read_text(), a.work))  # paths in the arguments too (a teacher's checkpoint)
        (a.out / "converged.md").write_text(seed_table(everything))
        (a.out / "room.md").write_text(room_table(everything))
        (a.out / "verdict.md").write_text(verdict_table(everything))
        (a.out / "heldout.md").write_text(heldout_table(everything))
        plot_coverage(everything, a.out / "coverage_vs_nfe.png")
        print(f"wrote {old}, converged.md, room.md, verdict.md, heldout.md and coverage_vs_nfe.png")


if __name__ == "__main__":
    main()
