"""Sync vs Real-Time Chunking on the simulated robot: lerobot-rollout with one checkpoint.

Each setting (inference sync | rtc, solver:NFE, fps) is one ``lerobot-rollout --strategy.type=base
--robot.type=cot_sim_pointmaze`` run of ``--ticks`` control ticks, in its own process, through
LeRobot's own rollout code; this script only listens: it times every ``predict_action_chunk`` call,
marks which executed action was the first of a new chunk (sync: the call of ``select_action`` that
sampled; RTC: the first action taken from LeRobot's ``ActionQueue`` after it merged a new chunk), and
reads the robot's log (actions per tick, episodes, missed ticks). Reports per setting: success rate and
steps to goal of the finished episodes, the action jump ``|a_t - a_(t-1)|`` at chunk boundaries against
inside chunks (mean and max), inference latency (median, p95) and the fraction of ticks missed.
``--async-seconds S`` also runs ``lerobot-cot-policy-server`` and LeRobot's robot client with the robot
for S seconds and reports the chunk latency over gRPC from their logs: the client's time from capturing
an observation to receiving its chunk, and the server's inference + serialisation time.

    python benchmarks/rtc_rollout.py <maze checkpoint> --out benchmarks/results/rtc_rollout
"""

from __future__ import annotations

import argparse
import contextlib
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

    if os.environ.get("COT_BENCH_REPEAT_FRAME") == "1":  # ablation: no kept history in direct calls
        window = CotPolicy._observation_window

        def repeated(self, batch):
            self.reset()
            return window(self, batch)

        CotPolicy._observation_window = repeated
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
        *([f"--inference.{x}" for x in args.inference_arg] if inference == "rtc" else []),
    ]  # fmt: skip
    try:
        lerobot_rollout.main()
    finally:
        Path(args.listen_out).write_text(json.dumps({"latency_s": latencies, "boundary": boundary}))


def listen_to_client(args: argparse.Namespace, client_args: list[str]) -> None:
    """In the child process: LeRobot's robot client, timing each chunk from its observation's capture."""
    from lerobot.async_inference import robot_client
    from lerobot.utils.import_utils import register_third_party_plugins

    aggregate = robot_client.RobotClient._aggregate_action_queues
    out = open(args.listen_out, "a")  # noqa: SIM115 (one line per chunk: survives a killed client)

    def timed(self, incoming, *a, **kw):
        if incoming:  # a chunk's first action carries its observation's timestamp (time.time())
            out.write(f"{(time.time() - incoming[0].get_timestamp()) * 1000}\n")
            out.flush()
        return aggregate(self, incoming, *a, **kw)

    robot_client.RobotClient._aggregate_action_queues = timed
    register_third_party_plugins()
    sys.argv = ["robot_client", *client_args]
    with contextlib.suppress(KeyboardInterrupt):
        robot_client.async_client()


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


def wait_for_port(port: int, server: subprocess.Popen, timeout: float = 300) -> None:
    """Return once the server accepts connections on 127.0.0.1:port (LeRobot's client gives up at once)."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the policy server exited ({server.returncode}) before listening")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"the policy server did not listen on port {port} within {timeout} s")


def async_latency(checkpoint: Path, seconds: float, fps: float, work: Path, env: dict) -> dict:
    """Chunk latency of the async policy server and LeRobot's robot client on localhost (from their logs)."""
    import re
    import signal
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    bin_dir = Path(sys.executable).parent
    server_log, client_log, robot_log = (work / f"async_{n}" for n in ("server.log", "client.log", "robot.jsonl"))
    robot_log.unlink(missing_ok=True)
    with open(server_log, "w") as s_out, open(client_log, "w") as c_out:
        server = subprocess.Popen([str(bin_dir / "lerobot-cot-policy-server"), "--host=127.0.0.1", f"--port={port}",
                                   f"--fps={fps:.0f}"], stdout=s_out, stderr=subprocess.STDOUT, env=env, cwd=work)  # fmt: skip
        wait_for_port(port, server)
        heard = work / "async_client.listen.json"
        heard.unlink(missing_ok=True)
        client = subprocess.Popen(
            [sys.executable, __file__, str(checkpoint), "--async-client", f"--listen-out={heard}", "--",
             f"--server_address=127.0.0.1:{port}",
             "--robot.type=cot_sim_pointmaze", f"--robot.log_path={robot_log}", f"--robot.fps={fps}",
             f"--fps={fps:.0f}", "--policy_type=cot", f"--pretrained_name_or_path={checkpoint}",
             "--actions_per_chunk=8", "--policy_device=cpu"],
            stdout=c_out, stderr=subprocess.STDOUT, env=env, cwd=work)  # fmt: skip
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and client.poll() is None and not (
            robot_log.is_file() and '"event": "action"' in robot_log.read_text()
        ):
            time.sleep(0.5)
        time.sleep(seconds)  # actions are flowing: measure this long
        client.send_signal(signal.SIGINT)
        try:
            client.wait(timeout=30)
        except subprocess.TimeoutExpired:  # LeRobot's client does not always stop on SIGINT
            client.kill()
            client.wait()
        server.send_signal(signal.SIGINT)
        server.wait(timeout=60)
    round_trip = [float(x) for x in heard.read_text().split()] if heard.is_file() else []
    server_ms = [float(x) for x in re.findall(r"generated \| Total time: ([0-9.]+)ms", server_log.read_text())]
    records = [json.loads(line) for line in robot_log.read_text().splitlines()]
    # a killed client writes no summary: count from the actions and episodes logged
    summary = next((r for r in records if r["event"] == "summary"), None) or {
        "ticks": max((r["tick"] for r in records if r["event"] == "action"), default=0),
        "missed_ticks": sum(r["missed_ticks"] for r in records if r["event"] == "episode"),
    }
    return {
        "fps": fps,
        "seconds": seconds,
        "chunks": len(round_trip),
        "round_trip_ms_median": float(np.median(round_trip)) if round_trip else None,
        "round_trip_ms_p95": float(np.percentile(round_trip, 95)) if round_trip else None,
        "server_ms_median": float(np.median(server_ms)) if server_ms else None,
        "ticks": summary["ticks"],
        "missed_ticks": summary["missed_ticks"],
        "server_exit": server.returncode,
        "client_exit": client.returncode,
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
    p.add_argument("--inference-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="an RTC engine option, passed as --inference.KEY=VALUE (e.g. queue_threshold=50, "
                   "rtc.max_guidance_weight=1e-6); repeatable, RTC settings only")  # fmt: skip
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--reuse", action="store_true", help="summarise settings whose logs are already in --work")
    p.add_argument("--async-seconds", type=float, default=0, help="also measure the async server this long")
    p.add_argument("--work", type=Path, default=Path("outputs/rtc_rollout"))
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--setting", help=argparse.SUPPRESS)  # the child's
    p.add_argument("--robot-log", help=argparse.SUPPRESS)
    p.add_argument("--listen-out", help=argparse.SUPPRESS)
    p.add_argument("--async-client", action="store_true", help=argparse.SUPPRESS)
    argv = sys.argv[1:]
    client_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    a = p.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if a.async_client:
        listen_to_client(a, client_args)
        return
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
            if a.reuse and heard.is_file() and log.is_file():
                rows.append(summarise(setting, fps, log, heard))
                continue
            log.unlink(missing_ok=True)
            cmd = [sys.executable, __file__, str(a.checkpoint), f"--setting={setting}", f"--fps={fps}",
                   f"--ticks={a.ticks}", f"--execution-horizon={a.execution_horizon}", f"--robot-log={log}",
                   f"--listen-out={heard}", *[f"--inference-arg={x}" for x in a.inference_arg]]  # fmt: skip
            with open(stem.with_suffix(".log"), "w") as f:
                rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
            if rc != 0:
                raise SystemExit(f"{setting} at {fps} fps failed ({rc}); see {stem.with_suffix('.log')}")
            rows.append(summarise(setting, fps, log, heard))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows)
    measured_async = None
    if a.async_seconds > 0:
        fps = float(a.fps.split(",")[0])
        measured_async = async_latency(a.checkpoint.resolve(), a.async_seconds, fps, a.work.resolve(), env)
        saved = json.loads((a.checkpoint / "config.json").read_text())
        measured_async["sampler"] = f"{saved['solver']} {saved['num_inference_steps']}"
        text += (
            f"\nAsync (lerobot-cot-policy-server + LeRobot's robot client, localhost, {fps:.0f} fps, "
            f"{measured_async['seconds']:.0f} s, the checkpoint's {measured_async['sampler']}): "
            f"{measured_async['chunks']} chunks; observation -> chunk at the client: median "
            f"{fmt(measured_async['round_trip_ms_median'], '.1f')} ms, p95 {fmt(measured_async['round_trip_ms_p95'], '.1f')} ms; "
            f"server inference + serialisation median {fmt(measured_async['server_ms_median'], '.1f')} ms; "
            f"missed ticks {measured_async['missed_ticks']} of {measured_async['ticks']}.\n"
        )
    print(text)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        write_json(a.out / "rtc_rollout.json", {
            "command": "python benchmarks/rtc_rollout.py <checkpoint> " + " ".join(sys.argv[2:]),
            "checkpoint": repo_path(a.checkpoint), "ticks": a.ticks, "execution_horizon": a.execution_horizon,
            "inference_args": a.inference_arg, "repeat_frame": os.environ.get("COT_BENCH_REPEAT_FRAME") == "1", "rows": rows, "async": measured_async})  # fmt: skip
        (a.out / "rtc_rollout.md").write_text(text)


if __name__ == "__main__":
    main()
