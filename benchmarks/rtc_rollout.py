"""Sync vs Real-Time Chunking on the simulated robot: lerobot-rollout with one checkpoint.

Each setting (inference sync | rtc, solver:NFE, fps) is one ``lerobot-rollout --strategy.type=base
--robot.type=cot_sim_pointmaze`` run of ``--ticks`` control ticks, in its own process, through
LeRobot's own rollout code; this script only listens: it times every ``predict_action_chunk`` call,
marks which executed action was the first of a new chunk (sync: the call of ``select_action`` that
sampled; RTC: the first action taken from LeRobot's ``ActionQueue`` after it merged a new chunk), and
reads the robot's log (actions per tick, episodes, missed ticks). Reports per setting: success rate and
steps to goal of the finished episodes, the action jump ``|a_t - a_(t-1)|`` at chunk boundaries against
inside chunks (mean and max), inference latency (median, p95) and the fraction of ticks missed.

    python benchmarks/rtc_rollout.py <maze checkpoint> --out benchmarks/results/rtc_rollout
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import repo_path, write_json

SETTINGS = "sync:euler:1,rtc:euler:1,sync:midpoint:2,rtc:midpoint:2"


def listen_and_roll_out(args: argparse.Namespace) -> None:
    """In the child process: patch listeners onto the policy and LeRobot's ActionQueue, run lerobot-rollout."""
    from lerobot.policies.rtc.action_queue import ActionQueue
    from lerobot.scripts import lerobot_rollout

    from lerobot_cot.policy.modeling_cot import CotPolicy

    latencies: list[float] = []
    boundary: list[bool] = []  # one flag per action handed to the robot, in order
    merged = {"fresh": False}

    chunk = CotPolicy.predict_action_chunk

    def timed_chunk(self, *a, **kw):
        t0 = time.perf_counter()
        out = chunk(self, *a, **kw)
        latencies.append(time.perf_counter() - t0)
        return out

    select = CotPolicy.select_action

    def marked_select(self, batch, noise=None):
        new_chunk = len(self._queues["action"]) == 0
        out = select(self, batch, noise)
        boundary.append(new_chunk)
        return out

    merge, get = ActionQueue.merge, ActionQueue.get

    def marked_merge(self, *a, **kw):
        merge(self, *a, **kw)
        merged["fresh"] = True

    def marked_get(self):
        out = get(self)
        if out is not None:
            boundary.append(merged["fresh"])
            merged["fresh"] = False
        return out

    CotPolicy.predict_action_chunk = timed_chunk
    CotPolicy.select_action = marked_select
    ActionQueue.merge, ActionQueue.get = marked_merge, marked_get
    inference, solver, nfe = args.setting.split(":")
    sys.argv = [
        "lerobot-rollout", "--strategy.type=base", "--robot.type=cot_sim_pointmaze",
        f"--robot.log_path={args.robot_log}", f"--robot.fps={args.fps}", f"--fps={args.fps}",
        f"--policy.path={args.checkpoint}", "--policy.device=cpu", f"--policy.solver={solver}",
        f"--policy.num_inference_steps={nfe}", f"--inference.type={inference}",
        f"--duration={args.ticks / args.fps}", "--return_to_initial_position=false",
        *([f"--inference.rtc.execution_horizon={args.execution_horizon}"] if inference == "rtc" else []),
    ]  # fmt: skip
    try:
        lerobot_rollout.main()
    finally:
        Path(args.listen_out).write_text(json.dumps({"latency_s": latencies, "boundary": boundary}))


def summarise(setting: str, fps: float, robot_log: Path, listened: Path) -> dict:
    records = [json.loads(line) for line in robot_log.read_text().splitlines()]
    actions = [r for r in records if r["event"] == "action"]
    episodes = [r for r in records if r["event"] == "episode"]
    summary = next(r for r in records if r["event"] == "summary")
    heard = json.loads(listened.read_text())
    flags = heard["boundary"][: len(actions)]
    if len(flags) != len(actions):
        raise RuntimeError(f"{setting}: {len(flags)} actions marked, {len(actions)} received")
    # the first action of each episode follows a reset, not the previous action
    starts, tick = set(), 0
    for e in episodes:
        tick += e["steps"]
        starts.add(tick)
    at_boundary, inside = [], []
    for i in range(1, len(actions)):
        if actions[i]["tick"] in starts:
            continue
        jump = float(np.linalg.norm(np.subtract(actions[i]["action"], actions[i - 1]["action"])))
        (at_boundary if flags[i] else inside).append(jump)
    done = [e for e in episodes if e["finished"]]
    wins = [e["steps"] for e in done if e["success"]]
    lat = np.asarray(heard["latency_s"]) * 1000
    return {
        "setting": setting,
        "fps": fps,
        "ticks": summary["ticks"],
        "episodes": len(done),
        "success_rate": len(wins) / len(done) if done else None,
        "steps_to_goal": float(np.mean(wins)) if wins else None,
        "steps_to_goal_sem": float(np.std(wins, ddof=1) / np.sqrt(len(wins))) if len(wins) > 1 else None,
        "chunks": int(sum(flags)),
        "jump_boundary_mean": float(np.mean(at_boundary)) if at_boundary else None,
        "jump_boundary_max": float(np.max(at_boundary)) if at_boundary else None,
        "jump_inside_mean": float(np.mean(inside)) if inside else None,
        "jump_inside_max": float(np.max(inside)) if inside else None,
        "latency_ms_median": float(np.median(lat)) if len(lat) else None,
        "latency_ms_p95": float(np.percentile(lat, 95)) if len(lat) else None,
        "chunk_calls": int(len(lat)),
        "missed_ticks": summary["missed_ticks"],
        "missed_fraction": summary["missed_ticks"] / max(summary["ticks"], 1),
    }


def fmt(v: float | None, spec: str = ".3f") -> str:
    return "–" if v is None else format(v, spec)


def table(rows: list[dict]) -> str:
    lines = [
        "| fps | inference | setting | episodes | success | steps to goal | chunks | jump at boundary (mean / max) "
        "| jump inside chunks (mean / max) | latency ms (median / p95) | missed ticks |",
        "| ---: | --- | --- | ---: | ---: | ---: | ---: | --- | --- | --- | ---: |",
    ]
    for r in rows:
        inference, solver, nfe = r["setting"].split(":")
        steps = fmt(r["steps_to_goal"], ".0f") + (f" ± {r['steps_to_goal_sem']:.0f}" if r["steps_to_goal_sem"] else "")
        lines.append(
            f"| {r['fps']:.0f} | {inference} | {solver} {nfe} | {r['episodes']} | {fmt(r['success_rate'], '.2f')} "
            f"| {steps} | {r['chunks']} | {fmt(r['jump_boundary_mean'])} / {fmt(r['jump_boundary_max'])} "
            f"| {fmt(r['jump_inside_mean'])} / {fmt(r['jump_inside_max'])} "
            f"| {fmt(r['latency_ms_median'], '.1f')} / {fmt(r['latency_ms_p95'], '.1f')} "
            f"| {r['missed_ticks']} ({100 * r['missed_fraction']:.1f}%) |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path, help="a maze cot checkpoint (pretrained_model folder)")
    p.add_argument("--settings", default=SETTINGS, help="inference:solver:nfe, comma-separated")
    p.add_argument("--fps", default="30,100")
    p.add_argument("--ticks", type=int, default=2000, help="control ticks per run")
    p.add_argument("--execution-horizon", type=int, default=10, help="RTC's execution_horizon")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--work", type=Path, default=Path("outputs/rtc_rollout"))
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--setting", help=argparse.SUPPRESS)  # the child's
    p.add_argument("--robot-log", help=argparse.SUPPRESS)
    p.add_argument("--listen-out", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.setting:
        a.fps = float(a.fps)
        listen_and_roll_out(a)
        return
    a.work.mkdir(parents=True, exist_ok=True)
    rows = []
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS=str(a.threads), MKL_NUM_THREADS=str(a.threads))
    for fps in [float(f) for f in a.fps.split(",")]:
        for setting in a.settings.split(","):
            stem = a.work / f"{setting.replace(':', '_')}_{fps:.0f}fps"
            log, heard = stem.with_suffix(".robot.jsonl"), stem.with_suffix(".listen.json")
            log.unlink(missing_ok=True)
            cmd = [sys.executable, __file__, str(a.checkpoint), f"--setting={setting}", f"--fps={fps}",
                   f"--ticks={a.ticks}", f"--execution-horizon={a.execution_horizon}", f"--robot-log={log}",
                   f"--listen-out={heard}"]  # fmt: skip
            with open(stem.with_suffix(".log"), "w") as f:
                rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
            if rc != 0:
                raise SystemExit(f"{setting} at {fps} fps failed ({rc}); see {stem.with_suffix('.log')}")
            rows.append(summarise(setting, fps, log, heard))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows)
    print(text)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        write_json(a.out / "rtc_rollout.json", {
            "command": "python benchmarks/rtc_rollout.py <checkpoint> " + " ".join(sys.argv[2:]),
            "checkpoint": repo_path(a.checkpoint), "ticks": a.ticks, "execution_horizon": a.execution_horizon,
            "rows": rows})  # fmt: skip
        (a.out / "rtc_rollout.md").write_text(text)


if __name__ == "__main__":
    main()
