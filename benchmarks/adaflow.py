"""AdaFlow's variance-adaptive sampler on trained CFM checkpoints (Push-T keypoints, the maze).

For one CFM run (``coupling=independent``) of ``pusht_evidence.py`` or ``maze.py``: trains the variance
head with the flow frozen through LeRobot's trainer (``python -m lerobot_cot.data.fast_data``, which is
lerobot-train with the batches served from memory)::

    lerobot-train --policy.path=<cfm checkpoint> --policy.adaflow=true --policy.solver=adaflow \\
        --policy.num_inference_steps=2 --dataset.root=<its dataset> --batch_size=64 --steps=<epochs x frames / 64>

keeping a checkpoint at every epoch of ``--eval-epochs`` (the head trains at a constant learning rate, so
its checkpoint after 20 epochs of a 200-epoch run is the head a 20-epoch run ends with), then evaluates
those checkpoints at ``adaflow:2`` (η = 0.5, at most 2 euler steps) on the same env seeds as the flow's
own sweep (Push-T: ``lerobot-cot-nfe-sweep``, 100 episodes from env seed 100000; maze:
``lerobot-cot-maze-eval``, 100 rollouts from env seed 0), together with the flow itself at euler 1 and 2
where its sweep is not in ``--work`` yet, and writes one JSON per (run, epochs) to ``<work>/adaflow/``.
An interrupted head training resumes; finished trainings and evaluations are skipped.

``--report`` gathers them into ``--out``/adaflow.{json,md}, keeping the rows already there that
``--work`` does not measure again (each row holds its own flow's euler 1 / euler 2 figures).

    python benchmarks/adaflow.py pusht independent_s1000 --work ../cot_runs --epochs 200 --eval-epochs 20,200
    python benchmarks/adaflow.py maze independent_s1000 --work ../cot_runs --epochs 200 --eval-epochs 20,200
    python benchmarks/adaflow.py --report --work ../cot_runs --out benchmarks/results/adaflow
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import re
import shutil
import sys
from pathlib import Path

import numpy as np
from common import hide_work, repo_path, write_json
from pusht_cpu import _run, logged_bar
from resumable_train import last_step

from lerobot_cot.eval.settings import load_results

TASKS = {
    # dataset (relative to --work), repo id, flow runs folder, batch size of the flows
    "pusht": ("datasets/pusht_cchi_90", "local/pusht_cchi_90", "train", 64),
    "maze": ("maze/demos", "local/pointmaze_two_routes", "maze/train", 64),
}
FLOW_GRID = "euler:1,euler:2"  # the flow's own rows the head is compared with
# episodes per evaluation: the same env seeds as the flows' own sweeps (--quick: two short ones, a test)
SIZE = {"pusht": ["--episodes=100", "--batch-size=50"], "maze": ["--rollouts=100", "--batch-size=50"]}
QUICK_SIZE = {"pusht": ["--episodes=2", "--batch-size=2", "--episode-length=20"],
              "maze": ["--rollouts=2", "--batch-size=2", "--episode-length=40"]}  # fmt: skip


def _flow_dir(task: str, run: str, work: Path) -> Path:
    return work / TASKS[task][2] / run / "checkpoints" / "last" / "pretrained_model"


def _frames(task: str, work: Path) -> int:
    return json.loads((work / TASKS[task][0] / "meta" / "info.json").read_text())["total_frames"]


def _log_freq(per_block: int) -> int:
    return max(1, per_block // 20)  # 20 loss lines per block: the loss of the first e epochs can be cut out


def head_steps(epochs: int, frames: int, batch: int, block: int) -> int:
    """Optimizer steps for ``epochs`` epochs, counted in blocks of ``block`` epochs (each rounded up to a
    whole step), so that every block ends on a checkpoint: 20 epochs of Push-T's 10,867 frames at batch
    64 are 3,396 steps, and 200 epochs exactly ten times that."""
    if epochs % block:
        raise ValueError(f"{epochs} epochs are not a whole number of {block}-epoch blocks")
    return epochs // block * math.ceil(block * frames / batch)


def merge_rows(kept: list[dict], new: list[dict]) -> list[dict]:
    """``kept`` rows that ``new`` does not measure again (same task, run and epochs), then ``new``."""
    key = lambda r: (r["task"], r["run"], r["epochs"])  # noqa: E731
    again = {key(r) for r in new}
    return sorted(
        [r for r in kept if key(r) not in again] + new, key=lambda r: (r["task"], r["epochs"], r["run"])
    )


def checkpoints_by_step(out: Path) -> dict[int, Path]:
    """``{step: pretrained_model folder}`` of a training's numbered checkpoints."""
    found = {}
    for state in out.glob("checkpoints/[0-9]*/training_state/training_step.json"):
        found[json.loads(state.read_text())["step"]] = state.parent.parent / "pretrained_model"
    return found


def train_head(
    task: str, run: str, work: Path, epochs: int, block: int, threads: int
) -> tuple[Path, int, Path]:
    """Train (or finish) the head of ``run`` for ``epochs``; returns its folder, steps per block, log."""
    _, repo_id, _, batch = TASKS[task]
    flow = _flow_dir(task, run, work)
    if not flow.is_dir():
        raise SystemExit(f"{flow} does not exist: train the CFM run first")
    steps = head_steps(epochs, _frames(task, work), batch, block)
    per_block = steps * block // epochs
    name = f"{task}_{run}_e{epochs}"  # epochs in the name: a 20-epoch run is never taken for a 200-epoch one
    out = work / "adaflow" / name
    log = work / "logs" / f"adaflow_train_{name}.log"
    done = last_step(out)
    if done is not None and done >= steps:
        return out, per_block, log
    seed = int(run.rsplit("_s", 1)[-1]) if "_s" in run else 1000
    if done is None:
        if out.exists():
            shutil.rmtree(out)  # started, but never reached its first checkpoint
        cmd = [
            sys.executable, "-m", "lerobot_cot.data.fast_data", f"--policy.path={flow}", "--policy.adaflow=true",
            "--policy.solver=adaflow", "--policy.num_inference_steps=2", f"--dataset.repo_id={repo_id}",
            f"--dataset.root={work / TASKS[task][0]}", f"--batch_size={batch}", f"--steps={steps}",
            f"--save_freq={per_block}", f"--log_freq={_log_freq(per_block)}", f"--output_dir={out}", f"--seed={seed}",
            "--wandb.enable=false", "--policy.push_to_hub=false", "--num_workers=0", f"--job_name=adaflow_{name}",
        ]  # fmt: skip
    else:  # resume from the newest checkpoint (LeRobot's --resume)
        cmd = [sys.executable, "-m", "lerobot_cot.data.fast_data",
               f"--config_path={out / 'checkpoints' / 'last' / 'pretrained_model' / 'train_config.json'}", "--resume=true"]  # fmt: skip
    _run(cmd, log, threads, append=done is not None)  # a resumed training's log follows its first part
    if (last_step(out) or 0) < steps:
        raise RuntimeError(f"{out} ended before step {steps}; see {log}")
    return out, per_block, log


def _evaluate(task: str, ckpt: Path, out: Path, label: str, grid: str, log: Path, threads: int) -> list[dict]:
    """``ckpt``'s results at ``grid`` on the task's env seeds (read back from ``out`` when already there)."""
    if task == "pusht":
        done = out / "nfe_sweep.json"
        cmd = ["lerobot_cot.eval.nfe_sweep", "--seed=100000", "--low-nfe-max=2"]
    else:
        done = out / "maze_eval.json"
        cmd = ["lerobot_cot.eval.maze_eval", "--seed=0"]
    if not done.is_file():
        _run([sys.executable, "-m", cmd[0], str(ckpt), f"--out={out}", f"--labels={label}", f"--grid={grid}",
              *SIZE[task], *cmd[1:]], log, threads)  # fmt: skip
    return [_lean(r) for r in load_results(done)["checkpoints"][0]["results"]]


def flow_rows(task: str, run: str, work: Path, threads: int) -> list[dict]:
    """The flow's own euler 1 / euler 2 results on the head's env seeds (its sweep, or one made here)."""
    if task == "pusht":  # pusht_evidence.py's sweep of this run, or one of its euler 1 / euler 2 only
        rows = _evaluate(task, _flow_dir(task, run, work), work / "sweep" / run, run, FLOW_GRID,
                         work / "logs" / f"sweep_{run}.log", threads)  # fmt: skip
    else:
        ev = work / "maze" / f"eval_{run.rsplit('_', 1)[-1]}" / "maze_eval.json"  # maze.py's evaluation
        if ev.is_file():
            (flow,) = [c for c in load_results(ev)["checkpoints"] if c["coupling"] == "independent"]
            rows = flow["results"]
        else:
            rows = _evaluate(task, _flow_dir(task, run, work), work / "maze" / f"eval_flow_{run}", run, FLOW_GRID,
                             work / "logs" / f"maze_eval_flow_{run}.log", threads)  # fmt: skip
    return [_lean(r) for r in rows if (r["solver"], r.get("nfe_setting")) in (("euler", 1), ("euler", 2))]


def _lean(r: dict) -> dict:
    return {k: v for k, v in r.items() if k not in ("paths", "successes")}


def evaluate(task: str, run: str, head: Path, epochs: int, work: Path, threads: int) -> list[dict]:
    """The head checkpoint at ``adaflow:2``."""
    tag = f"adaflow_{run}_e{epochs}"
    out = work / "sweep" / tag if task == "pusht" else work / "maze" / f"eval_{tag}"
    log = work / "logs" / (f"adaflow_sweep_{task}_{run}_e{epochs}.log" if task == "pusht"
                           else f"adaflow_eval_{task}_{run}_e{epochs}.log")  # fmt: skip
    return _evaluate(task, head, out, tag, "adaflow:2", log, threads)


def run_one(task: str, run: str, work: Path, epochs: int, eval_epochs: list[int], threads: int) -> list[dict]:
    if any(e > epochs for e in eval_epochs):
        raise SystemExit(f"--eval-epochs {eval_epochs} go past --epochs {epochs}")
    block = math.gcd(*eval_epochs, epochs)
    out, per_block, log = train_head(task, run, work, epochs, block, threads)
    batch, frames = TASKS[task][3], _frames(task, work)
    flow_log = (work / "maze" if task == "maze" else work) / "logs" / f"train_{run}.log"
    head_rate, flow_rate = logged_bar(log), logged_bar(flow_log)
    losses = [float(x) for x in re.findall(r"\bloss:(-?[0-9.]+)", log.read_text(errors="replace"))]
    flow = flow_rows(task, run, work, threads)
    ckpts = checkpoints_by_step(out)
    results = []
    for e in eval_epochs:
        steps = e // block * per_block
        head = ckpts[steps]
        upto = losses[: steps // _log_freq(per_block)]  # the logged losses of the first e epochs
        result = {
            "task": task, "run": run, "epochs": e, "trained_in": f"{out.name} ({epochs} epochs)", "frames": frames,
            "batch_size": batch, "steps": steps, "measured": datetime.date.today().isoformat(),
            "flow_checkpoint": repo_path(_flow_dir(task, run, work)),
            "head_checkpoint": repo_path(head),
            "head_s_per_step": head_rate[1] / head_rate[0] if head_rate else None,
            "flow_s_per_step": flow_rate[1] / flow_rate[0] if flow_rate else None,
            "loss_first_tenth": float(np.mean(upto[: max(1, len(upto) // 10)])) if upto else None,
            "loss_last_tenth": float(np.mean(upto[-max(1, len(upto) // 10):])) if upto else None,
            "results": evaluate(task, run, head, e, work, threads),
            "flow": flow,
        }  # fmt: skip
        for k in ("head_checkpoint", "flow_checkpoint"):  # the work folder is not the repository's: name it
            result[k] = hide_work(result[k], work)
        write_json(work / "adaflow" / f"{task}_{run}_e{e}.json", result, indent=1)
        results.append(result)
    return results


def _cell(x: dict | None, metric: str, err: str) -> str:
    return "–" if x is None else f"{x[metric]:.3f} ± {x[err]:.3f}"


def _mean_se(vals: list[float]) -> str:
    if len(vals) == 1:
        return f"{vals[0]:.3f}"
    return f"{np.mean(vals):.3f} ± {np.std(vals, ddof=1) / np.sqrt(len(vals)):.3f}"


def report_table(rows: list[dict]) -> str:
    """One line per (task, run, epochs), then per (task, epochs) the mean ± s.e. over the runs."""
    lines = ["| task | CFM run | head: epochs (steps) | measured | head s/step / flow s/step | loss first → last tenth "
             "| setting | mean NFE / chunk | episodes | result ± s.e. | flow at euler 1 | flow at euler 2 |",
             "| --- | --- | --- | --- | --- | --- | --- | ---: | ---: | --- | --- | --- |"]  # fmt: skip
    groups: dict[tuple[str, int], list[tuple[dict, dict, dict]]] = {}
    for r in rows:
        metric, err, n = (("avg_max_reward", "avg_max_reward_sem", "n_episodes") if r["task"] == "pusht"
                          else ("success_rate", "success_rate_sem", "n_rollouts"))  # fmt: skip
        by = {(x["solver"], x.get("nfe_setting")): x for x in r.get("flow", [])}
        for x in r["results"]:
            rate = (f"{r['head_s_per_step']:.3f} / {r['flow_s_per_step']:.3f}"
                    if r.get("head_s_per_step") and r.get("flow_s_per_step") else "–")  # fmt: skip
            extra = ""
            if r["task"] == "maze" and x.get("steps_to_goal") is not None:
                extra = f", {x['steps_to_goal']:.0f} steps to goal, TV {x['trajectory_variance']:.1f}"
            lines.append(
                f"| {r['task']} | {r['run']} | {r['epochs']} ({r['steps']}) | {r.get('measured', '–')} | "
                f"{rate} | {r['loss_first_tenth']:.3f} → {r['loss_last_tenth']:.3f} | adaflow η=0.5 ≤ 2 steps | "
                f"{x['nfe_per_chunk']:.2f} | {x[n]} | {_cell(x, metric, err)}{extra} | "
                f"{_cell(by.get(('euler', 1)), metric, err)} | {_cell(by.get(('euler', 2)), metric, err)} |"
            )
            groups.setdefault((r["task"], r["epochs"]), []).append(
                (x, by.get(("euler", 1)), by.get(("euler", 2)))
            )
    lines += ["", "| task | head epochs | runs | mean NFE / chunk | AdaFlow | flow at euler 1 | flow at euler 2 |",
              "| --- | ---: | ---: | ---: | --- | --- | --- |"]  # fmt: skip
    for (task, epochs), xs in sorted(groups.items()):
        metric = "avg_max_reward" if task == "pusht" else "success_rate"
        cols = [_mean_se([x[i][metric] for x in xs]) if all(x[i] for x in xs) else "–" for i in range(3)]
        lines.append(f"| {task} | {epochs} | {len(xs)} | {np.mean([x[0]['nfe_per_chunk'] for x in xs]):.2f} | "
                     f"{cols[0]} | {cols[1]} | {cols[2]} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def report(work: Path, out: Path) -> None:
    new = [json.loads(p.read_text()) for p in sorted((work / "adaflow").glob("*.json"))]
    old = out / "adaflow.json"
    rows = merge_rows(json.loads(old.read_text())["runs"] if old.is_file() else [], new)
    text = report_table(rows)
    out.mkdir(parents=True, exist_ok=True)
    write_json(old, {"command": "python benchmarks/adaflow.py <task> <run> --work <work> --epochs E --eval-epochs ...",
                     "runs": rows}, indent=1)  # fmt: skip
    (out / "adaflow.md").write_text(text)
    print(text)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("task", nargs="?", choices=sorted(TASKS))
    p.add_argument("run", nargs="?", help="the CFM run's name, e.g. independent_s1000")
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--epochs", type=int, default=200, help="the paper's 200; fewer where compute is short")
    p.add_argument(
        "--eval-epochs", default=None, help="comma-separated epochs to evaluate (default: --epochs)"
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="evaluate on 2 short episodes (a test)")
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
    if a.quick:
        SIZE.update(QUICK_SIZE)
    eval_epochs = [int(e) for e in a.eval_epochs.split(",")] if a.eval_epochs else [a.epochs]
    if min(eval_epochs) < 1 or a.epochs < 1:
        p.error("epochs must be >= 1")
    rows = run_one(a.task, a.run, a.work, a.epochs, eval_epochs, a.threads)
    print(json.dumps([{k: v for k, v in r.items() if k != "flow"} for r in rows], indent=1))


if __name__ == "__main__":
    main()
