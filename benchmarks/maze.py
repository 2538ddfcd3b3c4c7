"""Maze benchmark: does COT keep the demonstrations' routes apart at 1-2 network evaluations?

Generates the noisy-planner demonstrations (``lerobot-cot-maze-demos``), trains ``cot`` and
``independent`` (plain CFM) from ``configs/pointmaze_cot.json`` (the paper's maze settings: horizon 60,
n_action_steps 50, 16 clusters; a CPU-sized U-Net) with ``lerobot-train`` through
:mod:`lerobot_cot.data.fast_data` (the same trainer and batches, served from memory), then rolls every
checkpoint out with ``lerobot-cot-maze-eval`` at euler NFE 1, 2 and 5 from one env seed, and writes the
success / Trajectory Variance table, the paths' PNG and the run's JSON to ``--out`` (the paths
themselves, ``maze_paths.npz``, stay in ``--work``). Demonstrations and finished trainings already in
``--work`` are reused (and refused if made with other ``--episodes`` / ``--steps``).

``--methods act,diffusion`` trains LeRobot's ACT and Diffusion Policy (``configs/pointmaze_<method>.json``)
on the same demonstrations with the state's ``observation.environment_state`` copy (both refuse inputs
with neither an image nor an env state) and evaluates them in their own settings: ACT in one pass,
Diffusion Policy at DDIM 10 and DDPM 100.

    python benchmarks/maze.py --steps 2000 --out benchmarks/results/maze
    python benchmarks/maze.py --methods cot --num-clusters 1 --out ...   # a num_clusters ablation
    python benchmarks/maze.py --objective shortcut --grid euler:1,euler:2 --out ...   # another objective
    python benchmarks/maze.py --quick --work /tmp/mq/work --out /tmp/mq/out   # a test runs this
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from common import ACT_QUICK, DP_QUICK, ROOT, TINY_NET, as_cli_args, hide_work, repo_path, write_json
from pusht_cpu import _logged_train_seconds, _run

from lerobot_cot.eval.maze_eval import DEFAULT_GRID  # the flows' settings when --grid is not passed on

SMALL = [*as_cli_args(TINY_NET), "--batch_size=8"]
FLOWS = ("cot", "independent", "ot")
BASELINES = {"act": ACT_QUICK, "diffusion": [*DP_QUICK, "--batch_size=8"]}  # each with its quick network


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a few steps and rollouts, small network")
    p.add_argument("--methods", default="cot,independent")
    p.add_argument("--seed", type=int, default=1000, help="training seed")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--episodes", type=int, default=100, help="demonstrations")
    p.add_argument("--rollouts", type=int, default=100, help="rollouts per (checkpoint, NFE)")
    p.add_argument("--grid", default=DEFAULT_GRID, help="the flows' settings (ACT and DP take their own)")
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--num-clusters", type=int, default=None, help="override the config's 16 (an ablation)")
    p.add_argument("--objective", default="flow", choices=("flow", "shortcut", "meanflow"),
                   help="--policy.objective of the flows' runs (named in its folder when not flow)")  # fmt: skip
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--work", type=Path, default=ROOT / "outputs" / "maze_bench")
    p.add_argument("--out", type=Path, default=None, help="results folder (required unless --train-only)")
    p.add_argument("--train-only", action="store_true", help="train (or reuse) the checkpoints, evaluate nothing")
    p.add_argument("--feature-names", default="env", choices=("env", "robot"),
                   help="'robot': demonstrations under --robot.type=cot_sim_pointmaze's names (same values)")  # fmt: skip
    a = p.parse_args()
    if a.out is None and not a.train_only:
        p.error("--out is required unless --train-only")
    methods = [m for m in a.methods.split(",") if m]
    if unknown := [m for m in methods if m not in (*FLOWS, *BASELINES)]:
        p.error(f"--methods: unknown {unknown}; choose from {[*FLOWS, *BASELINES]}")
    baselines = [m for m in methods if m in BASELINES]
    if baselines and (a.num_clusters is not None or a.objective != "flow"):
        p.error("--num-clusters and --objective are the flows' options; train act / diffusion without them")
    if baselines and a.feature_names != "env":
        p.error("--feature-names robot: the sim robot observes no env state, which act / diffusion need")
    if baselines and a.grid != DEFAULT_GRID:
        p.error("--grid sets the flows' settings; evaluate act / diffusion in a call of their own, without --grid")
    extra: list[str] = []
    eval_extra: list[str] = []
    if a.quick:
        a.steps, a.episodes, a.rollouts = 3, 6, 2
        extra, eval_extra = SMALL, ["--episode-length=40"]
    tag = f"s{a.seed}" + (f"_K{a.num_clusters}" if a.num_clusters is not None else "")
    tag += f"_{a.objective}" if a.objective != "flow" else ""
    if a.num_clusters is not None:
        extra = [*extra, f"--policy.num_clusters={a.num_clusters}"]
    if a.objective != "flow":
        extra = [*extra, f"--policy.objective={a.objective}"]

    def make_demos(environment_state: bool) -> Path:
        """The demonstrations (seed 0), with the state's env-state copy for ACT / DP: the same episodes."""
        demos = a.work / ("demos_envstate" if environment_state else "demos")
        info = demos / "meta" / "info.json"
        if info.is_file() and json.loads(info.read_text())["total_episodes"] != a.episodes:
            raise SystemExit(f"{demos} holds other demonstrations than --episodes {a.episodes}; use another --work")
        if not info.is_file():
            if demos.exists():
                shutil.rmtree(demos)  # an interrupted earlier run
            _run([sys.executable, "-m", "lerobot_cot.envs.pointmaze.demos", str(demos), f"--episodes={a.episodes}", "--seed=0", "--plot",
                  f"--feature-names={a.feature_names}", *(["--environment-state"] if environment_state else [])],
                 a.work / "logs" / ("demos_envstate.log" if environment_state else "demos.log"), 2)  # fmt: skip
        return demos

    demos = make_demos(False)
    demos_envstate = make_demos(True) if baselines else None

    def train(method: str) -> dict:
        name = f"{method}_{tag}"
        out = a.work / "train" / name
        ckpt = out / "checkpoints" / "last" / "pretrained_model"
        log = a.work / "logs" / f"train_{name}.log"
        if ckpt.is_dir():
            trained = json.loads((ckpt.parent / "training_state" / "training_step.json").read_text())["step"]
            if trained != a.steps:
                raise SystemExit(f"{out} was trained for {trained} steps, not --steps {a.steps}; use another --work")
            seconds = _logged_train_seconds(log)  # trained by an earlier run of this script
        else:
            if out.exists():
                raise FileExistsError(f"{out} exists without a finished checkpoint; remove it to retrain")
            own = ([f"--config_path={ROOT / 'configs' / f'pointmaze_{method}.json'}", f"--dataset.root={demos_envstate}",
                    *(BASELINES[method] if a.quick else [])] if method in BASELINES else
                   [f"--config_path={ROOT / 'configs' / 'pointmaze_cot.json'}", f"--dataset.root={demos}",
                    f"--policy.coupling={method}", *extra])  # fmt: skip
            cmd = [
                sys.executable, "-m", "lerobot_cot.data.fast_data", *own, f"--output_dir={out}", f"--steps={a.steps}",
                f"--save_freq={a.steps}", f"--log_freq={max(1, a.steps // 20)}", f"--seed={a.seed}",
                f"--job_name=pointmaze_{method}",
            ]  # fmt: skip
            seconds = _run(cmd, log, a.threads)
        return {"name": name, "method": method, "checkpoint": repo_path(ckpt), "train_s": seconds}

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=a.parallel) as pool:
        jobs = list(pool.map(train, methods))
    if a.train_only:
        print("\n".join(f"trained {j['name']}: {j['checkpoint']}" for j in jobs))
        return
    cmd = [
        sys.executable, "-m", "lerobot_cot.eval.maze_eval", *[j["checkpoint"] for j in jobs], f"--out={a.work / f'eval_{tag}'}",
        f"--labels={','.join(j['method'] for j in jobs)}", *([] if baselines else [f"--grid={a.grid}"]), f"--rollouts={a.rollouts}",
        f"--seed={a.eval_seed}", f"--batch-size={min(a.rollouts, 50)}", *eval_extra,
    ]
    eval_s = _run(cmd, a.work / "logs" / f"maze_eval_{tag}.log", 2)
    a.out.mkdir(parents=True, exist_ok=True)
    shutil.copy(demos / "demos.png", a.out / "demos.png")
    for f in ("maze_eval.png", "maze_first_chunk.png"):  # the npz stays in --work
        shutil.copy(a.work / f"eval_{tag}" / f, a.out / f)
    for f in ("maze_eval.json", "maze_eval.md"):  # checkpoints in --work, named <work>
        (a.out / f).write_text(hide_work((a.work / f"eval_{tag}" / f).read_text(), a.work))
    for j in jobs:
        j["checkpoint"] = hide_work(j["checkpoint"], a.work)
    run = {
        "command": hide_work(" ".join(sys.argv), a.work),
        "machine": f"{platform.node()} ({platform.processor() or platform.machine()})",
        "steps": a.steps,
        "demonstrations": a.episodes,
        "jobs": jobs,
        "eval_s": eval_s,
        "wall_s_of_this_invocation": time.perf_counter() - t0,  # without reused trainings
    }
    write_json(a.out / "run.json", run, indent=2)
    print((a.out / "maze_eval.md").read_text())
    print(f"wrote {a.out}/maze_eval.{{json,md,png}}, maze_first_chunk.png, demos.png, run.json")


if __name__ == "__main__":
    main()
