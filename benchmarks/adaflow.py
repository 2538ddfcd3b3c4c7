"""AdaFlow's variance-adaptive sampler on trained CFM checkpoints (Push-T keypoints, the maze).

For one CFM run (``coupling=independent``) of ``pusht_evidence.py`` or ``maze.py``: trains the variance
head with the flow frozen through LeRobot's trainer (``python -m lerobot_cot.data.fast_data``, which is
lerobot-train with the batches served from memory)::

    lerobot-train --policy.path=<cfm checkpoint> --policy.adaflow=true --policy.solver=adaflow \\
        --policy.num_inference_steps=2 --dataset.root=<its dataset> --batch_size=64 --steps=<epochs x frames / 64>

then evaluates the head's checkpoint at ``adaflow:2`` (η = 0.5, at most 2 euler steps) on the same env
seeds as the flow's own sweep (Push-T: ``lerobot-cot-nfe-sweep``, 100 episodes from env seed 100000;
maze: ``lerobot-cot-maze-eval``, 100 rollouts from env seed 0) and writes one JSON per run to
``<work>/adaflow/``. ``--report`` gathers them with the flows' own euler 1 / euler 2 figures into
``--out``/adaflow.{json,md}. Finished trainings and evaluations are skipped.

    python benchmarks/adaflow.py pusht independent_s1000 --work ../cot_runs --epochs 20
    python benchmarks/adaflow.py maze independent_s1000 --work ../cot_runs --epochs 20
    python benchmarks/adaflow.py --report --work ../cot_runs --out benchmarks/results/adaflow
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np
from common import repo_path, write_json
from pusht_cpu import _run, logged_bar

from lerobot_cot.eval.settings import load_results

TASKS = {
    # dataset (relative to --work), repo id, flow runs folder, batch size of the flows
    "pusht": ("datasets/pusht_cchi_90", "local/pusht_cchi_90", "train", 64),
    "maze": ("maze/demos", "local/pointmaze_two_routes", "maze/train", 64),
}


def run_one(task: str, run: str, work: Path, epochs: int, threads: int) -> dict:
    data, repo_id, runs, batch = TASKS[task]
    flow = work / runs / run / "checkpoints" / "last" / "pretrained_model"
    if not flow.is_dir():
        raise SystemExit(f"{flow} does not exist: train the CFM run first")
    frames = json.loads((work / data / "meta" / "info.json").read_text())["total_frames"]
    steps = math.ceil(epochs * frames / batch)
    name = f"{task}_{run}_e{epochs}"  # the epochs in the name: a 20-epoch head is not taken for a 200-epoch one
    out = work / "adaflow" / name
    head = out / "checkpoints" / "last" / "pretrained_model"
    log = work / "logs" / f"adaflow_train_{name}.log"
    if not head.is_dir():
        seed = int(run.rsplit("_s", 1)[-1]) if "_s" in run else 1000
        _run([
            sys.executable, "-m", "lerobot_cot.data.fast_data", f"--policy.path={flow}", "--policy.adaflow=true",
            "--policy.solver=adaflow", "--policy.num_inference_steps=2", f"--dataset.repo_id={repo_id}",
            f"--dataset.root={work / data}", f"--batch_size={batch}", f"--steps={steps}", f"--save_freq={steps}",
            f"--log_freq={max(1, steps // 20)}", f"--output_dir={out}", f"--seed={seed}", "--wandb.enable=false",
            "--policy.push_to_hub=false", "--num_workers=0", f"--job_name=adaflow_{name}",
        ], log, threads)  # fmt: skip
    losses = [float(x) for x in re.findall(r"\bloss:(-?[0-9.]+)", log.read_text(errors="replace"))]
    result_file = work / "adaflow" / f"{name}.json"
    if task == "pusht":
        sweep = work / "sweep" / f"adaflow_{run}_e{epochs}"
        if not (sweep / "nfe_sweep.json").is_file():
            _run([sys.executable, "-m", "lerobot_cot.eval.nfe_sweep", str(head), f"--out={sweep}",
                  f"--labels=adaflow_{run}_e{epochs}", "--grid=adaflow:2", "--episodes=100", "--seed=100000",
                  "--batch-size=50", "--low-nfe-max=2"], work / "logs" / f"adaflow_sweep_{name}.log", threads)  # fmt: skip
        rows = load_results(sweep / "nfe_sweep.json")["checkpoints"][0]["results"]
        flow_log = work / "logs" / f"train_{run}.log"
    else:
        ev = work / "maze" / f"eval_adaflow_{run}_e{epochs}"
        if not (ev / "maze_eval.json").is_file():
            _run([sys.executable, "-m", "lerobot_cot.eval.maze_eval", str(head), f"--out={ev}",
                  f"--labels=adaflow_{run}_e{epochs}", "--grid=adaflow:2", "--rollouts=100", "--seed=0",
                  "--batch-size=50"], work / "logs" / f"adaflow_eval_{name}.log", threads)  # fmt: skip
        rows = load_results(ev / "maze_eval.json")["checkpoints"][0]["results"]
        flow_log = work / "maze" / "logs" / f"train_{run}.log"
    head_rate, flow_rate = logged_bar(log), logged_bar(flow_log)
    result = {
        "task": task, "run": run, "epochs": epochs, "frames": frames, "batch_size": batch, "steps": steps,
        "flow_checkpoint": repo_path(flow), "head_checkpoint": repo_path(head),
        "head_s_per_step": head_rate[1] / head_rate[0] if head_rate else None,
        "flow_s_per_step": flow_rate[1] / flow_rate[0] if flow_rate else None,
        "loss_first_tenth": float(np.mean(losses[: max(1, len(losses) // 10)])) if losses else None,
        "loss_last_tenth": float(np.mean(losses[-max(1, len(losses) // 10):])) if losses else None,
        "results": [{k: v for k, v in r.items() if k not in ("paths", "successes")} for r in rows],
    }  # fmt: skip
    result["head_checkpoint"] = result["head_checkpoint"].replace(str(work.resolve()), "<work>")
    result["flow_checkpoint"] = result["flow_checkpoint"].replace(str(work.resolve()), "<work>")
    write_json(result_file, result, indent=1)
    return result


def report(work: Path, out: Path) -> None:
    rows = [json.loads(p.read_text()) for p in sorted((work / "adaflow").glob("*.json"))]
    lines = ["| task | CFM run | head: epochs (steps) | head s/step / flow s/step | loss first → last tenth "
             "| setting | mean NFE / chunk | episodes | result ± s.e. | flow at euler 1 | flow at euler 2 |",
             "| --- | --- | --- | --- | --- | --- | ---: | ---: | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        if r["task"] == "pusht":
            flow = load_results(work / "sweep" / r["run"] / "nfe_sweep.json")["checkpoints"][0]["results"]
            metric, err = "avg_max_reward", "avg_max_reward_sem"
            n = "n_episodes"
        else:
            path = work / "maze" / f"eval_{r['run'].rsplit('_', 1)[-1]}" / "maze_eval.json"
            flow = []
            if path.is_file():
                flow = [c for c in load_results(path)["checkpoints"] if c["coupling"] == "independent"][0]["results"]
            metric, err, n = "success_rate", "success_rate_sem", "n_rollouts"
        by = {(x["solver"], x.get("nfe_setting")): x for x in flow}

        def cell(x: dict | None, metric: str = metric, err: str = err) -> str:
            return "–" if x is None else f"{x[metric]:.3f} ± {x[err]:.3f}"

        for x in r["results"]:
            rate = (f"{r['head_s_per_step']:.3f} / {r['flow_s_per_step']:.3f}"
                    if r["head_s_per_step"] and r["flow_s_per_step"] else "–")  # fmt: skip
            extra = ""
            if r["task"] == "maze" and x.get("steps_to_goal") is not None:
                extra = f", {x['steps_to_goal']:.0f} steps to goal, TV {x['trajectory_variance']:.1f}"
            lines.append(
                f"| {r['task']} | {r['run']} | {r['epochs']} ({r['steps']}) | {rate} | "
                f"{r['loss_first_tenth']:.3f} → {r['loss_last_tenth']:.3f} | adaflow η={0.5} ≤ 2 steps | "
                f"{x['nfe_per_chunk']:.2f} | {x[n]} | {cell(x)}{extra} | {cell(by.get(('euler', 1)))} | "
                f"{cell(by.get(('euler', 2)))} |"
            )
    text = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "adaflow.json", {"command": "python benchmarks/adaflow.py <task> <run> --work <work> --epochs E",
                                      "runs": rows}, indent=1)  # fmt: skip
    (out / "adaflow.md").write_text(text)
    print(text)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("task", nargs="?", choices=sorted(TASKS))
    p.add_argument("run", nargs="?", help="the CFM run's name, e.g. independent_s1000")
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--epochs", type=int, default=200, help="the paper's 200; fewer where compute is short")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--report", action="store_true")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    if a.report:
        if a.out is None:
            p.error("--report needs --out")
        report(a.work, a.out)
        return
    if not (a.task and a.run):
        p.error("give TASK and RUN, or --report")
    print(json.dumps(run_one(a.task, a.run, a.work, a.epochs, a.threads), indent=1))


if __name__ == "__main__":
    main()
