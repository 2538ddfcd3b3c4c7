"""Maze benchmark: does COT keep the demonstrations' routes apart at 1-2 network evaluations?

Generates the noisy-planner demonstrations (``lerobot-cot-maze-demos``), trains ``cot`` and
``independent`` (plain CFM) from ``configs/pointmaze_cot.json`` (the paper's maze settings: horizon 60,
n_action_steps 50, 16 clusters; a CPU-sized U-Net) with ``lerobot-train`` through
:mod:`lerobot_cot.data.fast_data` (the same trainer and batches, served from memory), then rolls every
checkpoint out with ``lerobot-cot-maze-eval`` at euler NFE 1, 2 and 5 from one env seed, and writes the
success / Trajectory Variance table, the paths' PNG and the run's JSON to ``--out`` (the paths
themselves, ``maze_paths.npz``, stay in ``--work``). Demonstrations and finished trainings already in
``--work`` are reused (and refused if made with other ``--episodes`` / ``--steps``).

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

from common import ROOT, TINY_NET, as_cli_args, hide_work, repo_path, write_json
from pusht_cpu import _logged_train_seconds, _run

SMALL = [*as_cli_args(TINY_NET), "--batch_size=8"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a few steps and rollouts, small network")
    p.add_argument("--methods", default="cot,independent")
    p.add_argument("--seed", type=int, default=1000, help="training seed")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--episodes", type=int, default=100, help="demonstrations")
    p.add_argument("--rollouts", type=int, default=100, help="rollouts per (checkpoint, NFE)")
    p.add_argument("--grid", default="euler:1,euler:2,euler:5")
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--num-clusters", type=int, default=None, help="override the config's 16 (an ablation)")
    p.add_argument("--objective", default="flow", choices=("flow", "shortcut", "meanflow"),
                   help="--policy.objective of every method's run (named in its folder when not flow)")  # fmt: skip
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
    demos = a.work / "demos"
    info = demos / "meta" / "info.json"
    if info.is_file() and json.loads(info.read_text())["total_episodes"] != a.episodes:
        raise SystemExit(f"{demos} holds other demonstrations than --episodes {a.episodes}; use another --work")
    if not info.is_file():
        if demos.exists():
            shutil.rmtree(demos)  # an interrupted earlier run
        _run([sys.executable, "-m", "lerobot_cot.envs.pointmaze.demos", str(demos), f"--episodes={a.episodes}", "--seed=0", "--plot",
              f"--feature-names={a.feature_names}"],
             a.work / "logs" / "demos.log", 2)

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
            cmd = [
                sys.executable, "-m", "lerobot_cot.data.fast_data", f"--config_path={ROOT / 'configs' / 'pointmaze_cot.json'}",
                f"--dataset.root={demos}", f"--output_dir={out}", f"--steps={a.steps}", f"--save_freq={a.steps}",
                f"--log_freq={max(1, a.steps // 20)}", f"--policy.coupling={method}", f"--seed={a.seed}",
                f"--job_name=pointmaze_{method}", *extra,
            ]
            seconds = _run(cmd, log, a.threads)
        return {"name": name, "method": method, "checkpoint": repo_path(ckpt), "train_s": seconds}

    t0 = time.perf_counter()
    methods = [m for m in a.methods.split(",") if m]
    with ThreadPoolExecutor(max_workers=a.parallel) as pool:
        jobs = list(pool.map(train, methods))
    if a.train_only:
        print("\n".join(f"trained {j['name']}: {j['checkpoint']}" for j in jobs))
        return
    cmd = [
        sys.executable, "-m", "lerobot_cot.eval.maze_eval", *[j["checkpoint"] for j in jobs], f"--out={a.work / f'eval_{tag}'}",
        f"--labels={','.join(j['method'] for j in jobs)}", f"--grid={a.grid}", f"--rollouts={a.rollouts}",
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
