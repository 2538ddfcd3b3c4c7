"""D4RL maze2d (medium / large on Gymnasium-Robotics' PointMaze): CFM, COT and OT-CFM over training seeds.

Writes 100 D4RL-expert demonstrations of one (maze, start) with ``lerobot-cot-maze2d-demos`` (each with its
route), trains every (method, seed) from ``configs/maze2d_cot.json`` (the paper's maze settings: horizon 60
with 50 executed, 2 observations, K = 16, batch 64, AdamW 1e-4, cosine with 1,500 warm-up steps; a
CPU-sized U-Net) through :mod:`lerobot_cot.data.fast_data`, rolls each checkpoint out 100 times with
``lerobot-cot-maze-eval --env maze2d`` at euler 1 / 2 / 5, and writes per method and setting the mean ± s.e.
over training seeds of success, steps to goal, stalled steps, wall contacts, routes used, route entropy,
TV and the first chunk's route pick, beside the route histogram summed over seeds and the demonstrations'
split; then COT and OT-CFM minus CFM paired by training seed (the same metrics and each demonstrated route's
share), the figures a comparison of couplings is read from. ``--methods act,diffusion`` adds LeRobot's
ACT (``configs/maze2d_act.json``, evaluated in its one pass) and Diffusion Policy
(``configs/maze2d_diffusion.json``, DDIM 10 and DDPM 100) on the same demonstrations written with the
state's ``observation.environment_state`` copy that both need; their paired rows set each of their
settings beside CFM's first (euler 1). Finished demonstrations, trainings and
evaluations in ``--work`` are reused, and so are the runs already recorded in ``--out``'s ``maze2d.json``
with the same settings (a new machine, whose work folder is empty, trains only what the committed table
lacks); the table keeps those recorded runs beside this call's ``--methods`` × ``--seeds``, so jobs run one
(method, seed) at a time add up to one table.
``--methods student`` is the one-step regression onto the endpoints of its seed's ``independent`` run of the
same ``--objective`` (CFM, or MeanFlow: its teacher, trained first); ``--pair-with`` pairs every run of a
MeanFlow table with the CFM runs of the flow table of the same maze, by seed.

    python benchmarks/maze2d.py --work <work>/maze2d --maze medium --out benchmarks/results/maze2d/medium
    python benchmarks/maze2d.py --work <work>/maze2d --maze large --start-cell 1,8 --seeds 1000 --out ...
    python benchmarks/maze2d.py --objective shortcut --methods independent,cot --seeds 1000,2000 --out ...
    python benchmarks/maze2d.py --objective meanflow --methods independent,student --pair-with <flow table>/maze2d.json ...
    python benchmarks/maze2d.py --quick --work /tmp/m2 --out /tmp/m2/out       # a test runs this
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from common import (
    ACT_QUICK,
    DP_QUICK,
    ROOT,
    TINY_NET,
    as_cli_args,
    hide_work,
    mean_sem,
    mean_sem_cell,
    write_json,
)
from pusht_cpu import _run
from resumable_train import last_step

from lerobot_cot.envs.maze2d.routes import MIXED, NONE, route_entropy

TEACHER_SETTING = ("euler", 5)  # the teacher's sampler for a student's pairs
# method -> lerobot-train arguments; OT-CFM is COT's K = 1 limit, run as minibatch OT; ACT and Diffusion
# Policy are LeRobot's, from their own configs (BASELINES) with maze_eval's grids for them
METHODS = {"independent": ["--policy.coupling=independent"], "cot": ["--policy.coupling=cot"],
           "ot": ["--policy.coupling=ot"], "act": [], "diffusion": [],
           # the best one-step student on Push-T (results/distill): the regression onto the CFM run of its own seed, whose
           # euler 5 (the grid's many-step setting, the one that keeps both routes) makes the pairs
           "student": ["--policy.coupling=teacher", "--policy.time_sampling=zero", f"--policy.teacher_solver={TEACHER_SETTING[0]}",
                       f"--policy.teacher_num_inference_steps={TEACHER_SETTING[1]}", "--policy.solver=euler", "--policy.num_inference_steps=1",
                       "--policy.scheduler_warmup_steps=500"]}  # fmt: skip
# an objective's independent run in the paired tables: a shortcut table compares couplings (CFM's pairs against
# COT's), a MeanFlow table's students their MeanFlow teacher
BASE_NAMES = {"flow": "CFM", "shortcut": "CFM", "meanflow": "MeanFlow"}
STUDENT_GRID = "euler:1"  # the regression trains the velocity at t = 0 only: the one euler step
BASELINES = {"act": "maze2d_act.json", "diffusion": "maze2d_diffusion.json"}
BUDGET_GRIDS = {"diffusion": "ddim:10", "act": "act:1"}  # --budget: the setting a budget is chosen at
QUICK = {"act": ACT_QUICK, "diffusion": [*DP_QUICK, "--batch_size=8", "--policy.scheduler_warmup_steps=0"]}
WON = "successful_route_counts"  # maze_eval's route histogram over the successful rollouts only
UNSWUNG = "route_counts_without_overshoots"  # its histogram when a cell the path turns back from is no visit
METRICS = [  # (column, maze_eval result key, format)
    ("success", "success_rate", "{:.2f}"),
    ("steps to goal", "steps_to_goal", "{:.0f}"),
    ("stalled", "stalled_steps", "{:.0f}"),
    ("wall contacts", "wall_contacts", "{:.1f}"),
    ("routes used", "routes_used", "{:.1f}"),
    ("entropy (bits)", "route_entropy_bits", "{:.2f}"),
    ("TV", "trajectory_variance", "{:.0f}"),
    ("first chunk picks a route", "first_chunk_routed", "{:.2f}"),
]


def summarise(evals: dict[tuple[str, int], dict], demos: dict) -> tuple[list[dict], str]:
    """Rows (method, setting) with mean ± s.e. over seeds, and the markdown table."""
    rows = []
    methods = sorted({m for m, _ in evals}, key=list(METHODS).index)
    for method in methods:
        runs = [evals[k] for k in sorted(evals) if k[0] == method]
        for i, first in enumerate(runs[0]["results"]):
            per_seed = [r["results"][i] for r in runs]
            hist: dict[str, int] = {}
            for r in per_seed:
                for route, n in r["route_counts"].items():
                    hist[route] = hist.get(route, 0) + n
            # each seed's share of rollouts per route, so the split gets an s.e. over training seeds too
            shares = {route: mean_sem([_share(r, route) for r in per_seed]) for route in hist}
            row = {"method": method, "setting": f"{first['solver']} {first['nfe_setting']}", "seeds": len(runs),
                   "route_histogram": hist, "route_shares": shares}  # fmt: skip
            if all(WON in r for r in per_seed):  # evaluations from before the column lack it
                row["successful_route_shares"] = {route: mean_sem([_share(r, route, WON) for r in per_seed])
                                                  for route in hist}  # fmt: skip
            if all(UNSWUNG in r for r in per_seed):  # likewise
                row["mixed_without_overshoots"] = mean_sem([_share(r, "mixed", UNSWUNG) for r in per_seed])
            for _, key, _ in METRICS:
                row[key], row[f"{key}_sem_over_seeds"] = mean_sem([r.get(key) for r in per_seed])
            rows.append(row)
    head = ("| method | setting | seeds | " + " | ".join(c for c, _, _ in METRICS)
            + " | route shares (± s.e. over seeds) | shares of successful rollouts | mixed, overshoots ignored | routes (all seeds) |")
    used = len(_demonstrated_routes(demos))
    lines = [f"demonstrations: {_hist(demos['route_counts'])} ({used} routes, "
             f"{demos['route_entropy_bits']:.2f} bits)", "", head, "|" + " --- |" * (len(METRICS) + 7)]  # fmt: skip
    for r in rows:
        cells = [mean_sem_cell(r[key], r[f"{key}_sem_over_seeds"], fmt) for _, key, fmt in METRICS]
        split, won = (", ".join(f"{k} {mean_sem_cell(m, e, '{:.2f}')}" for k, (m, e) in r.get(key, {}).items()
                                if r["route_histogram"][k] and math.isfinite(m)) or "-"
                      for key in ("route_shares", "successful_route_shares"))  # fmt: skip
        unswung = mean_sem_cell(*r["mixed_without_overshoots"], "{:.2f}") if "mixed_without_overshoots" in r else "-"
        lines.append(f"| {r['method']} | {r['setting']} | {r['seeds']} | " + " | ".join(cells)
                     + f" | {split} | {won} | {unswung} | {_hist(r['route_histogram'])} |")  # fmt: skip
    return rows, "\n".join(lines) + "\n"


def paired(evals: dict[tuple[str, int], dict], demos: dict, base_name: str = "CFM",
           base_runs: dict[int, dict] | None = None) -> tuple[list[dict], str]:  # fmt: skip
    """Each method minus ``base_name`` on the same training seed, mean ± s.e. of the differences. The baseline is
    ``evals``' own ``independent`` runs (CFM, or the objective's own independent run), or ``base_runs`` by
    seed (another table's CFM), against which every method here is paired, ``independent`` too.

    Pairing by seed takes out what a seed does to both methods alike (the seeds' spread is most of the s.e.
    of the main table), so this is where a difference between couplings is read. Route shares are per
    demonstrated route, a fixed route rather than each run's rarer one, so a seed that swaps routes shows.
    """
    routes = _demonstrated_routes(demos)
    base = base_runs if base_runs is not None else {s: e for (m, s), e in evals.items() if m == "independent"}
    own_base = set() if base_runs is not None else {"independent"}
    rows = []
    for method in sorted({m for m, _ in evals} - own_base, key=list(METHODS).index):
        seeds = sorted(s for m, s in evals if m == method and s in base)
        if not seeds:
            continue
        # a flow against CFM at the same setting; ACT / DP (their own settings) each against CFM's first; the
        # student against CFM's one step and against its teacher's setting, whose endpoints it was taught
        own = evals[(method, seeds[0])]["results"]
        cfm = [(r["solver"], r["nfe_setting"]) for r in base[seeds[0]]["results"]]
        against_of = [(i, 0 if method in BASELINES else i) for i in range(len(own))]
        if method == "student" and TEACHER_SETTING in cfm:
            against_of.append((0, cfm.index(TEACHER_SETTING)))
        for i, j in against_of:
            first = own[i]
            pairs = [(evals[(method, s)]["results"][i], base[s]["results"][j]) for s in seeds]
            against = base[seeds[0]]["results"][j]
            setting = f"{first['solver']} {first['nfe_setting']}"
            if method in BASELINES or j != i:
                setting += f" − {base_name} {against['solver']} {against['nfe_setting']}"
            row = {"method": method, "baseline": "independent" if base_runs is None else base_name, "setting": setting, "seeds": seeds}
            for _, key, _ in METRICS:
                row[key], row[f"{key}_sem_over_seeds"] = mean_sem(
                    [a[key] - b[key] if a.get(key) is not None and b.get(key) is not None else None for a, b in pairs])
            # over all rollouts, never an empty histogram (every rollout has a route label), so no None here
            row["route_shares"] = {r: mean_sem([_share(a, r) - _share(b, r) for a, b in pairs]) for r in routes}
            rows.append(row)
    if not rows:
        return rows, ""
    lines = [f"Paired by training seed: method − {base_name} (independent), mean ± s.e. of the per-seed differences", "",
             f"| method − {base_name} | setting | seeds | " + " | ".join(c for c, _, _ in METRICS) + " | " +
             " | ".join(f"share {r}" for r in routes) + " |", "|" + " --- |" * (len(METRICS) + len(routes) + 3)]  # fmt: skip
    for r in rows:
        cells = [mean_sem_cell(r[key], r[f"{key}_sem_over_seeds"], fmt, signed=True) for _, key, fmt in METRICS]
        cells += [mean_sem_cell(*r["route_shares"][k], "{:.2f}", signed=True) for k in routes]
        lines.append(f"| {r['method']} | {r['setting']} | {len(r['seeds'])} | " + " | ".join(cells) + " |")
    return rows, "\n".join(lines) + "\n"


def _demonstrated_routes(demos: dict) -> list[str]:
    return [k for k, v in demos["route_counts"].items() if v and k not in ("mixed", "none")]


def _share(result: dict, route: str, key: str = "route_counts") -> float | None:
    """The route's share of the histogram ``key``; None when it is empty (no successful rollout: no split)."""
    total = sum(result[key].values())
    return result[key].get(route, 0) / total if total else None


def recorded_runs(path: Path, settings: dict) -> dict[tuple[str, int], dict]:
    """The evaluations of an earlier report at ``path`` made with the same ``settings``, by (method, seed)."""
    if not path.is_file():
        return {}
    report = json.loads(path.read_text())
    if any(report.get(k) != v for k, v in settings.items()) or report.get("starts") != settings.get("starts"):
        return {}  # another maze, budget or evaluation: nothing in it is this table's
    runs = {(key.rsplit("_s", 1)[0], int(key.rsplit("_s", 1)[1])): e for key, e in report["runs"].items()}
    for e in runs.values():
        for r in e["results"]:
            recount(r)
            split_successful(r)
    return runs


def cfm_runs(path: Path, settings: dict) -> dict[int, dict]:
    """The CFM (``independent``) evaluations by seed of the flow table at ``path``, recorded with ``settings``
    but for the objective and the budget; refused in one line when it has none with its maze or evaluation."""
    steps = json.loads(path.read_text()).get("steps") if path.is_file() else None  # another objective may train longer
    runs = recorded_runs(path, {**settings, "objective": "flow", "steps": steps})
    if not (cfm := {s: e for (m, s), e in runs.items() if m == "independent"}):
        raise SystemExit(f"--pair-with {path}: not a flow maze2d.json with CFM runs of this maze, start and evaluation")
    return cfm


RECOUNT = "steps_to_goal_recount"


def recount(result: dict) -> None:
    """Steps to the goal as the actions, for an evaluation recorded before maze-eval counted them (it
    counted the recorded states minus one: one short for every successful rollout, so the mean is exactly
    1 low and its s.e. the same). Those evaluations lack the successful-rollouts histogram, which came with
    the fix; the correction is marked in the result, so a table written again is not corrected twice."""
    if WON in result or RECOUNT in result:
        return
    if result.get("steps_to_goal") is not None and math.isfinite(result["steps_to_goal"]):
        result["steps_to_goal"] += 1
    result[RECOUNT] = "+1: recorded when the evaluation counted one step short"


DERIVED = "successful_route_counts_from"


def split_successful(result: dict) -> None:
    """The successful rollouts' route histogram of an evaluation recorded before maze-eval wrote it, from
    its per-rollout ``successes`` and ``route_labels`` (what maze-eval computes it from). Left out when the
    labels do not give the recorded histogram back, so a label order other than maze-eval's writes nothing."""
    if WON in result or not {"successes", "route_labels"} <= result.keys():
        return
    names = list(result["route_counts"])  # maze-eval's order: each route by index, then mixed, then none
    routes = [k for k in names if k not in ("mixed", "none")]

    def histogram(labels: list[int]) -> dict[str, int]:  # as routes.route_counts, without the RouteSet
        named = Counter(routes[x] if x >= 0 else {MIXED: "mixed", NONE: "none"}[x] for x in labels)
        return {k: named[k] for k in names}

    labels, successes = result["route_labels"], result["successes"]
    if len(labels) != len(successes) or histogram(labels) != result["route_counts"]:
        return
    kept = [x for x, ok in zip(labels, successes, strict=True) if ok]
    result[WON] = histogram(kept)
    result["successful_route_entropy_bits"] = route_entropy(kept, len(routes))
    result[DERIVED] = "the recorded successes and route labels"


def budget_table(points: list[tuple[tuple[str, int], int, dict]], demos: dict) -> tuple[list[dict], str]:
    """Per (method, seed) and checkpoint step: success, the demonstrations' rarer route's share, route
    entropy and steps to the goal, with the success gained since the previous checkpoint."""
    rarer = min(_demonstrated_routes(demos), key=lambda r: demos["route_counts"][r])
    rows, last = [], {}
    for (method, seed), step, result in sorted(points, key=lambda x: (x[0], x[1])):
        for r in result["results"]:
            key = (method, seed, r["solver"], r["nfe_setting"])
            gain = r["success_rate"] - last[key] if key in last else None
            last[key] = r["success_rate"]
            rows.append({"method": method, "seed": seed, "step": step, "setting": f"{r['solver']} {r['nfe_setting']}",
                         "success_rate": r["success_rate"], "gain": gain, "second_route": _share(r, rarer),
                         "route_entropy_bits": r.get("route_entropy_bits"), "steps_to_goal": r.get("steps_to_goal")})  # fmt: skip
    lines = [f"second route: {rarer} (demonstrations {demos['route_counts'][rarer] / sum(demos['route_counts'].values()):.2f})", "",
             "| method | seed | setting | step | success | gain | second route | entropy (bits) | steps to goal |",
             "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for r in rows:
        cells = [mean_sem_cell(r[k] if r[k] is not None else math.nan, math.nan, f, signed=k == "gain")
                 for k, f in (("success_rate", "{:.2f}"), ("gain", "{:.2f}"), ("second_route", "{:.2f}"),
                              ("route_entropy_bits", "{:.2f}"), ("steps_to_goal", "{:.0f}"))]  # fmt: skip
        lines.append(f"| {r['method']} | {r['seed']} | {r['setting']} | {r['step']} | " + " | ".join(cells) + " |")
    return rows, "\n".join(lines) + "\n"


def _hist(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items() if v)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maze", default="medium", choices=("medium", "large"))
    p.add_argument("--start-cell", default=None, help="ROW,COL (default: the maze's multimodal start)")
    p.add_argument("--methods", default="independent,cot,ot")
    p.add_argument("--seeds", default="1000,2000,3000", help="training seeds")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the config's)")
    p.add_argument("--student-steps", type=int, default=1000,
                   help="training steps of --methods student (its teacher trains --steps; default: the Push-T budget)")  # fmt: skip
    p.add_argument("--episodes", type=int, default=100, help="demonstrations")
    p.add_argument("--rollouts", type=int, default=100, help="rollouts per (checkpoint, setting)")
    p.add_argument("--grid", default="euler:1,euler:2,euler:5")
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--spread-starts", action="store_true", help="rollout i from env seed EVAL_SEED + i (the demos' start spread)")
    p.add_argument("--objective", default="flow", choices=("flow", "shortcut", "meanflow"))
    p.add_argument("--pair-with", type=Path, default=None,
                   help="a flow table's maze2d.json (same maze and evaluation): every method here minus its CFM runs")  # fmt: skip
    p.add_argument("--save-freq", type=int, default=None,
                   help="a checkpoint every N training steps (default: the last only); --budget evaluates each")
    p.add_argument("--budget", action="store_true",
                   help="evaluate every checkpoint (--save-freq) at --budget-grid and write budget.md / budget.json")
    p.add_argument("--budget-grid", default=None, help="default: DDIM 10 for diffusion, ACT's pass, else --grid's first")
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="4 demonstrations, 3 steps, 2 short rollouts, tiny network")
    p.add_argument("--work", type=Path, required=True, help="demonstrations, runs and logs (outside the repository)")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    methods = [m for m in a.methods.split(",") if m]
    if unknown := [m for m in methods if m not in METHODS]:
        p.error(f"--methods: unknown {unknown}; choose from {list(METHODS)}")
    seeds = [int(s) for s in a.seeds.split(",") if s]
    if a.budget and not a.save_freq:
        p.error("--budget evaluates the checkpoints that --save-freq keeps: give --save-freq")
    if a.budget and "student" in methods:
        p.error("--budget: a student's budget is its own --student-steps run, not a checkpoint of its teacher's")
    if a.student_steps < 1:
        p.error("--student-steps must be a positive number of steps")
    if a.objective != "flow" and (named := [m for m in methods if m in BASELINES]):
        p.error(f"--objective {a.objective} is a cot objective; {named} train their own")
    if a.pair_with and a.objective == "flow":
        p.error("--pair-with: a flow table's own independent runs are its CFM already")
    if a.objective == "shortcut" and "student" in methods:  # the pairs come from euler 5, not a power of two
        p.error(f"--methods student: its teacher samples at {TEACHER_SETTING[0]} {TEACHER_SETTING[1]}, which a shortcut model cannot")
    extra, eval_extra = [], []
    if a.quick:
        a.episodes, a.rollouts, a.steps, a.student_steps = 4, 2, 3, 3
        extra = [*as_cli_args(TINY_NET), "--batch_size=8", "--policy.num_clusters=2", "--policy.scheduler_warmup_steps=0"]
        eval_extra = ["--episode-length=40"]
    if a.objective != "flow":
        extra.append(f"--policy.objective={a.objective}")
        if a.objective == "shortcut" and a.grid == p.get_default("grid"):
            a.grid = "euler:1,euler:2,euler:4"  # a shortcut model's euler N needs N a power of two
    start = a.start_cell or "default"
    place = f"{a.maze}_{start.replace(',', '_')}"

    def demo_folder(env_state: bool) -> Path:
        """The demonstrations (seed 0); with ``env_state`` the same episodes with the state's env-state copy."""
        folder = a.work / f"demos_{place}_{a.episodes}{'_envstate' if env_state else ''}"
        if not (folder / "meta" / "info.json").is_file():
            cmd = [sys.executable, "-m", "lerobot_cot.envs.maze2d.demos", str(folder), f"--maze={a.maze}",
                   f"--episodes={a.episodes}", "--seed=0", "--plot", *([f"--start-cell={a.start_cell}"] if a.start_cell else []),
                   *(["--environment-state"] if env_state else [])]  # fmt: skip
            _run(cmd, a.work / "logs" / f"demos_{folder.name}.log", 2)
        return folder

    needs = {m in BASELINES for m in methods}
    folders = {env_state: demo_folder(env_state) for env_state in sorted(needs)}
    demos = folders[min(needs)]  # the route split the table quotes: the same episodes either way
    env_args = [f"--env.maze={a.maze}", *([f"--env.start_cell=[{a.start_cell}]"] if a.start_cell else [])]
    suffix = "" if a.objective == "flow" else f"_{a.objective}"
    steps = a.steps or json.loads((ROOT / "configs" / "maze2d_cot.json").read_text())["steps"]

    teacher_lock = threading.Lock()  # a student trains its teacher first; two jobs must not train it twice

    def train(job: tuple[str, int]) -> Path:
        method, seed = job
        own_steps, teacher = steps, []
        if method == "student":
            with teacher_lock:
                teacher = [f"--policy.teacher_path={train(('independent', seed))}"]
            own_steps = a.student_steps
        name = f"{place}_{method}{suffix}_s{seed}_{own_steps}" + (f"_teacher{steps}" if teacher else "")
        out = a.work / "train" / name
        ckpt = out / "checkpoints" / "last" / "pretrained_model"
        baseline = method in BASELINES
        done = last_step(out)
        log = a.work / "logs" / f"train_{out.name}.log"
        if done is not None and done < own_steps:  # interrupted: LeRobot restores weights, optimiser, schedule, RNG
            _run([sys.executable, "-m", "lerobot_cot.data.fast_data", f"--config_path={ckpt / 'train_config.json'}",
                  "--resume=true", f"--steps={own_steps}"], log, a.threads, append=True)  # fmt: skip
        elif done is None:
            if out.exists():
                shutil.rmtree(out)  # started but never reached its first checkpoint
            config = ROOT / "configs" / BASELINES.get(method, "maze2d_cot.json")
            own = (QUICK[method] if a.quick else []) if baseline else extra
            _run([sys.executable, "-m", "lerobot_cot.data.fast_data", f"--config_path={config}",
                  f"--dataset.repo_id=local/maze2d_{place}{'_envstate' if baseline else ''}", f"--dataset.root={folders[baseline]}",
                  f"--output_dir={out}", f"--steps={own_steps}", f"--save_freq={min(a.save_freq or own_steps, own_steps)}",
                  f"--seed={seed}", f"--job_name=maze2d_{method}",
                  *env_args, *METHODS[method], *teacher, *own], log, a.threads)  # fmt: skip
        return ckpt

    def evaluate(job: tuple[str, int], ckpt: Path, grid: str | None = None, tag: str = "") -> dict:
        """maze_eval of ``ckpt`` (its method's grid, or ``grid``; ``tag`` names an earlier checkpoint's folder)."""
        out = a.work / "eval" / f"{ckpt.parents[2].name}{tag}_e{a.eval_seed}_{a.rollouts}{'_spread' if a.spread_starts else ''}"
        own = [] if job[0] in BASELINES else [f"--grid={STUDENT_GRID if job[0] == 'student' else a.grid}"]
        if not (out / "maze_eval.json").is_file():
            _run([sys.executable, "-m", "lerobot_cot.eval.maze_eval", str(ckpt), f"--out={out}", f"--labels={job[0]}_s{job[1]}",
                  *([f"--grid={grid}"] if grid else own), f"--rollouts={a.rollouts}", f"--seed={a.eval_seed}", f"--batch-size={min(a.rollouts, 50)}",
                  "--env=maze2d", f"--maze={a.maze}", *([f"--start-cell={a.start_cell}"] if a.start_cell else []),
                  f"--demos={demos}", *(["--spread-starts"] if a.spread_starts else []), *eval_extra], a.work / "logs" / f"eval_{out.name}.log", a.threads)  # fmt: skip
        result = json.loads((out / "maze_eval.json").read_text())["checkpoints"][0]
        if job[0] == "student":  # the table's steps are the teacher's
            result["student_steps"] = a.student_steps
        return result

    settings = {"maze": a.maze, "start_cell": a.start_cell, "steps": steps, "objective": a.objective,
                "episodes": a.episodes, "rollouts": a.rollouts, "grid": a.grid, "eval_seed": a.eval_seed}  # fmt: skip
    if a.spread_starts:  # only then, so the reports of one start from before the option still match
        settings["starts"] = "spread"
    cfm_base = cfm_runs(a.pair_with, settings) if a.pair_with else None  # refused before anything trains
    recorded = recorded_runs(a.out / "maze2d.json", settings)
    todo = [(m, s) for m in methods for s in seeds if (m, s) not in recorded]
    if a.budget:  # every checkpoint of every job, at one setting; the table is budget.md, not maze2d.md
        jobs = [(m, s) for m in methods for s in seeds]
        with ThreadPoolExecutor(a.parallel) as pool:
            finals = list(pool.map(train, jobs))
        points = [(job, ck / "pretrained_model", int(ck.name)) for job, final in zip(jobs, finals, strict=True)
                  for ck in sorted(final.parents[1].iterdir()) if ck.name.isdigit()]  # fmt: skip
        with ThreadPoolExecutor(a.parallel) as pool:
            results = list(pool.map(lambda x: evaluate(x[0], x[1], a.budget_grid or BUDGET_GRIDS.get(x[0][0], a.grid.split(",")[0]),
                                                       f"_at{x[2]}"), points))  # fmt: skip
        demo_meta = json.loads((demos / "maze_demos.json").read_text())
        rows, table = budget_table([(job, step, r) for (job, _, step), r in zip(points, results, strict=True)], demo_meta)
        a.out.mkdir(parents=True, exist_ok=True)
        command = hide_work("python benchmarks/maze2d.py " + " ".join(sys.argv[1:]), a.work)
        header = (f"maze2d {a.maze}, start {a.start_cell or 'default'}: every checkpoint of a {steps}-step run "
                  f"(one schedule over the {steps} steps), {a.rollouts} rollouts from env seed {a.eval_seed}"
                  f"{' + i (spread starts)' if a.spread_starts else ''}\n\n")  # fmt: skip
        (a.out / "budget.md").write_text(header + table)
        write_json(a.out / "budget.json", {"command": command, **settings, "save_freq": a.save_freq, "rows": rows})
        print(header + table)
        return
    with ThreadPoolExecutor(a.parallel) as pool:
        ckpts = list(pool.map(train, todo))
        evals = dict(zip(todo, pool.map(evaluate, todo, ckpts), strict=True))
    # the table holds every recorded run with these settings plus this call's: jobs run one at a time add up
    # (read again now, so a job that finished beside this one while it trained is kept too)
    evals = recorded_runs(a.out / "maze2d.json", settings) | evals
    evals = {j: evals[j] for j in sorted(evals, key=lambda j: (list(METHODS).index(j[0]), j[1]))}
    demo_meta = json.loads((demos / "maze_demos.json").read_text())
    rows, table = summarise(evals, demo_meta)
    differences, paired_table = paired(evals, demo_meta, BASE_NAMES[a.objective])
    if paired_table:
        table += "\n" + paired_table
    if cfm_base is not None:
        differences += (cfm := paired(evals, demo_meta, "CFM", cfm_base))[0]
        table += "\n" + cfm[1]
    a.out.mkdir(parents=True, exist_ok=True)
    header = (f"maze2d {a.maze}, start {a.start_cell or 'default'}, objective {a.objective}, {steps} steps, "
              f"{a.rollouts} rollouts per setting from env seed {a.eval_seed}{' + i (spread starts)' if a.spread_starts else ''}; "
              "mean ± s.e. over training seeds\n\n")  # fmt: skip
    if students := sorted({e["student_steps"] for (m, _), e in evals.items() if m == "student"}):
        header += (f"student: the one-step regression onto its seed's {BASE_NAMES[a.objective]} run at "
                   f"{TEACHER_SETTING[0]} {TEACHER_SETTING[1]}, "
                   f"{' / '.join(map(str, students))} steps from its weights\n\n")  # fmt: skip
    (a.out / "maze2d.md").write_text(header + table)
    command = hide_work("python benchmarks/maze2d.py " + " ".join(sys.argv[1:]), a.work)
    write_json(a.out / "maze2d.json", {"command": command, **settings, "demonstrations": {k: demo_meta[k] for k in ("route_counts", "route_entropy_bits")},
                                       "rows": rows, "minus_independent": differences, "runs": {f"{m}_s{s}": e for (m, s), e in evals.items()}})  # fmt: skip
    (a.out / "maze2d.json").write_text(hide_work((a.out / "maze2d.json").read_text(), a.work))  # checkpoint paths
    if (demos / "demos.png").is_file():
        (a.out / "demos.png").write_bytes((demos / "demos.png").read_bytes())
    print(header + table)


if __name__ == "__main__":
    main()
