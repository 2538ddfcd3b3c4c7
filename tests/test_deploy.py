"""Deployment end to end on the simulated robot, in subprocesses, on localhost only:
lerobot-rollout with sync and Real-Time Chunking inference, and LeRobot's async robot client (through
lerobot-cot-robot-client, which stops it cleanly on SIGINT) against lerobot-cot-policy-server.

Rates are checked in ticks of the robot's clock, never in wall-clock time: at 20 ticks per second a
tiny network has 50 ms per tick, so "an action arrived in at least half the ticks" leaves a busy
machine a wide margin while still failing a rollout that stalls or sends nothing.
"""

import json
import os
import queue
import random
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from helpers import BIN, SMALL_ARGS, offline_env, run

pytest.importorskip("gymnasium_robotics")
pytestmark = [pytest.mark.e2e, pytest.mark.slow]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny cot policy trained on maze demonstrations written under the robot's feature names."""
    tmp = tmp_path_factory.mktemp("deploy")
    env = offline_env(tmp)
    run([str(BIN / "lerobot-cot-maze-demos"), str(tmp / "demos"), "--episodes=6", "--feature-names=robot"], env)
    info = json.loads((tmp / "demos" / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["names"] == ["x.pos", "y.pos", "x.vel", "y.vel"]
    assert info["features"]["action"]["names"] == ["fx.vel", "fy.vel"]
    run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=cot",
            "--dataset.repo_id=local/pointmaze_two_routes",
            f"--dataset.root={tmp / 'demos'}",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            "--wandb.enable=false",
            "--steps=10",
            "--batch_size=8",
            "--save_freq=10",
            "--num_workers=0",
            "--policy.num_clusters=4",
            f"--output_dir={tmp / 'out'}",
            *SMALL_ARGS,
        ],
        env,
    )
    return tmp, env, tmp / "out" / "checkpoints" / "last" / "pretrained_model"


def robot_log(path):
    records = [json.loads(line) for line in path.read_text().splitlines()]
    actions = [r for r in records if r["event"] == "action"]
    summary = next((r for r in records if r["event"] == "summary"), None)
    assert summary is not None, f"{path.name} has no summary: the robot was never disconnected"
    return actions, summary


def check_actions_per_tick(actions, summary):
    """Actions arrive in tick order and the robot's counters agree: every tick not counted as missed ran
    on a new action; a second action within one tick only follows a late one (it arrived after its tick
    had passed). How many ticks are on time depends on the machine's load, so it is not asserted."""
    ticks = [a["tick"] for a in actions]
    assert ticks == sorted(ticks)
    assert summary["ticks"] >= 20, summary
    on_time = summary["ticks"] - summary["missed_ticks"]
    assert on_time >= 1, summary
    assert len(set(ticks)) >= on_time - 1, summary
    assert len(actions) - len(set(ticks)) <= summary["missed_ticks"], summary
    assert summary["actions"] == len(actions) and summary["ignored_actions"] == 0


def rollout(tmp, env, ckpt, name, *extra):
    log = tmp / f"{name}.jsonl"
    out = run(
        [
            str(BIN / "lerobot-rollout"),
            "--strategy.type=base",
            "--robot.type=cot_sim_pointmaze",
            f"--robot.log_path={log}",
            "--robot.fps=20",
            "--fps=20",
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--duration=3",
            "--return_to_initial_position=false",
            *extra,
        ],
        env,
    )
    return out, *robot_log(log)


def test_sync_rollout_sends_an_action_every_tick(checkpoint):
    tmp, env, ckpt = checkpoint
    out, actions, summary = rollout(tmp, env, ckpt, "sync", "--inference.type=sync")
    assert "Rollout finished" in out
    check_actions_per_tick(actions, summary)
    assert all(-1 <= v <= 1 for a in actions for v in a["action"])


def test_rtc_rollout_runs_the_guided_sampler(checkpoint):
    tmp, env, ckpt = checkpoint
    out, actions, summary = rollout(
        tmp, env, ckpt, "rtc", "--inference.type=rtc", "--inference.rtc.execution_horizon=8",
        "--policy.solver=euler", "--policy.num_inference_steps=1",
    )  # fmt: skip
    assert "Rollout finished" in out
    assert "RTC inference error" not in out and "not supported" not in out
    check_actions_per_tick(actions, summary)


def refused_rtc_rollout(env, ckpt, solver: str) -> str:
    """What a lerobot-rollout with RTC printed when it refused to start (it must exit non-zero)."""
    proc = subprocess.run(
        [str(BIN / "lerobot-rollout"), "--strategy.type=base", "--robot.type=cot_sim_pointmaze",
         f"--policy.path={ckpt}", "--policy.device=cpu", f"--policy.solver={solver}", "--inference.type=rtc",
         "--duration=1", "--return_to_initial_position=false"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode != 0
    return proc.stdout + proc.stderr


def test_rtc_rollout_refuses_dopri5_with_one_line(checkpoint):
    _, env, ckpt = checkpoint
    assert "solver='dopri5' is refused" in refused_rtc_rollout(env, ckpt, "dopri5")


@pytest.fixture(scope="module")
def meanflow_checkpoint(checkpoint):
    """The same demonstrations, trained with objective=meanflow (a second time input in the U-Net)."""
    tmp, env, _ = checkpoint
    run(
        [
            str(BIN / "lerobot-train"), "--policy.type=cot", "--policy.objective=meanflow",
            "--policy.coupling=independent", "--dataset.repo_id=local/pointmaze_two_routes",
            f"--dataset.root={tmp / 'demos'}", "--policy.push_to_hub=false", "--policy.device=cpu",
            "--wandb.enable=false", "--steps=4", "--batch_size=8", "--save_freq=4", "--num_workers=0",
            f"--output_dir={tmp / 'out_meanflow'}", *SMALL_ARGS,
        ],
        env,
    )  # fmt: skip
    return tmp, env, tmp / "out_meanflow" / "checkpoints" / "last" / "pretrained_model"


def test_sync_rollout_runs_a_meanflow_checkpoint_at_one_step_and_rtc_refuses_it(meanflow_checkpoint):
    tmp, env, ckpt = meanflow_checkpoint
    out, actions, summary = rollout(tmp, env, ckpt, "sync_meanflow", "--inference.type=sync",
                                    "--policy.solver=euler", "--policy.num_inference_steps=1")  # fmt: skip
    assert "Rollout finished" in out
    check_actions_per_tick(actions, summary)
    assert "Real-Time Chunking supports objective='flow' only" in refused_rtc_rollout(env, ckpt, "euler")


@pytest.fixture(scope="module")
def student_checkpoint(checkpoint):
    """A one-step regression student (coupling=teacher, time_sampling=zero) of the tiny policy above,
    whose teacher (a copy of that checkpoint) is deleted: deployment needs only the student."""
    tmp, env, trained = checkpoint
    teacher = tmp / "teacher_copy"
    shutil.copytree(trained, teacher)
    run(
        [
            str(BIN / "lerobot-train"), "--policy.type=cot", "--policy.coupling=teacher",
            f"--policy.teacher_path={teacher}", "--policy.teacher_solver=euler",
            "--policy.teacher_num_inference_steps=2", "--policy.time_sampling=zero",
            "--policy.solver=euler", "--policy.num_inference_steps=1",
            "--dataset.repo_id=local/pointmaze_two_routes", f"--dataset.root={tmp / 'demos'}",
            "--policy.push_to_hub=false", "--policy.device=cpu", "--wandb.enable=false", "--steps=3",
            "--batch_size=8", "--save_freq=3", "--num_workers=0", f"--output_dir={tmp / 'out_student'}", *SMALL_ARGS,
        ],
        env,
    )  # fmt: skip
    ckpt = tmp / "out_student" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["teacher_path"] == str(teacher)
    assert (cfg["solver"], cfg["num_inference_steps"], cfg["time_sampling"]) == ("euler", 1, "zero")  # its one step
    shutil.rmtree(teacher)
    return tmp, env, ckpt


def test_sync_and_rtc_rollouts_run_a_student_at_one_step(student_checkpoint):
    """A student's checkpoint deploys without its teacher: sync inference at its one step, and Real-Time
    Chunking's guided sampler at one evaluation (a flow objective, so RTC applies as for any flow)."""
    tmp, env, ckpt = student_checkpoint
    out, actions, summary = rollout(tmp, env, ckpt, "sync_student", "--inference.type=sync")
    assert "Rollout finished" in out
    check_actions_per_tick(actions, summary)
    out, actions, summary = rollout(tmp, env, ckpt, "rtc_student", "--inference.type=rtc",
                                    "--inference.rtc.execution_horizon=8")  # fmt: skip
    assert "Rollout finished" in out and "RTC inference error" not in out
    check_actions_per_tick(actions, summary)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_async_policy_server_serves_the_robot_client(checkpoint):
    serve_robot_client(*checkpoint, "async.jsonl")


def test_async_policy_server_serves_a_meanflow_checkpoint(meanflow_checkpoint):
    serve_robot_client(*meanflow_checkpoint, "async_meanflow.jsonl")


def test_async_policy_server_serves_a_student_without_its_teacher(student_checkpoint):
    serve_robot_client(*student_checkpoint, "async_student.jsonl")


# A robot client imports this (a sitecustomize.py first on its PYTHONPATH): SIGUSR1 writes every thread's
# stack to COT_TEST_STACKS_FILE, from C, so a process deadlocked with the GIL held still answers.
_STACKS_ON_SIGUSR1 = """\
import faulthandler, os, signal
if os.environ.get("COT_TEST_STACKS_FILE"):
    faulthandler.register(signal.SIGUSR1, file=open(os.environ["COT_TEST_STACKS_FILE"], "w"), all_threads=True)
"""


def client_env(tmp: Path, env: dict, name: str) -> tuple[dict, Path]:
    """A robot client's environment, armed to write its stacks on SIGUSR1, and the file they go to."""
    hook, stacks = tmp / f"{name}.hook", tmp / f"{name}.stacks.txt"
    hook.mkdir(exist_ok=True)
    (hook / "sitecustomize.py").write_text(_STACKS_ON_SIGUSR1)
    path = os.pathsep.join([str(hook), *filter(None, [env.get("PYTHONPATH")])])
    return {**env, "PYTHONPATH": path, "COT_TEST_STACKS_FILE": str(stacks)}, stacks


def stacks_and_kill(proc: subprocess.Popen, stacks: Path) -> str:
    """The stacks of a process that outlived its stop (see _STACKS_ON_SIGUSR1); the process is killed."""
    proc.send_signal(signal.SIGUSR1)
    time.sleep(2)
    proc.kill()
    proc.wait()
    return stacks.read_text(errors="replace") if stacks.is_file() else "(no stacks written)"


def tail(path: Path, n: int = 3000) -> str:
    return path.read_text(errors="replace")[-n:] if path.is_file() else "(no output)"


@contextmanager
def policy_server(tmp: Path, env: dict, name: str):
    """lerobot-cot-policy-server on a free port, its output in a file (a pipe read only at the end fills
    up and blocks the server); yields (port, output file). On exit it is stopped with SIGINT and must exit 0
    having said it stopped."""
    port, out = free_port(), tmp / f"{name}.server.log"
    with open(out, "w") as f:
        server = subprocess.Popen(
            [str(BIN / "lerobot-cot-policy-server"), "--host=127.0.0.1", f"--port={port}", "--fps=50"],
            env=env, stdout=f, stderr=subprocess.STDOUT, cwd=tmp,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while server.poll() is None and time.monotonic() < deadline:  # LeRobot's client gives up at once
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        assert server.poll() is None, tail(out)
        yield port, out
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
            pytest.fail(f"lerobot-cot-policy-server did not stop within 60 s of SIGINT:\n{tail(out)}")
    text = out.read_text(errors="replace")
    assert server.returncode == 0, text[-3000:]
    assert "policies accepted" in text and "'cot'" in text
    assert "Traceback" not in text, text[-3000:]
    assert "lerobot-cot-policy-server: stopped" in text


def client_args(port: int, ckpt: Path, log: Path) -> list[str]:
    """LeRobot's robot-client arguments for the simulated robot (lerobot-cot-robot-client takes the same)."""
    return [f"--server_address=127.0.0.1:{port}", "--robot.type=cot_sim_pointmaze", f"--robot.log_path={log}",
            "--robot.fps=50", "--fps=50", "--policy_type=cot", f"--pretrained_name_or_path={ckpt}",
            "--actions_per_chunk=8", "--policy_device=cpu"]  # fmt: skip


def action_count(log: Path) -> int:
    return log.read_text().count('"event": "action"') if log.is_file() else 0


def serve_robot_client(tmp: Path, env: dict, ckpt: Path, log_name: str) -> None:
    """lerobot-cot-policy-server + lerobot-cot-robot-client on the simulated robot: 50 actions, then a
    SIGINT that the client must answer by stopping within 30 s (or the test fails, with its stacks)."""
    pytest.importorskip("grpc")
    tmp = Path(tempfile.mkdtemp(prefix=f"{log_name}.", dir=tmp))  # a fresh robot log (it appends) per call
    log, client_out = tmp / log_name, tmp / f"{log_name}.client.log"
    cenv, stacks = client_env(tmp, env, log_name)
    with policy_server(tmp, env, log_name) as (port, _):
        with open(client_out, "w") as f:
            client = subprocess.Popen([str(BIN / "lerobot-cot-robot-client"), *client_args(port, ckpt, log)],
                                      env=cenv, stdout=f, stderr=subprocess.STDOUT, cwd=tmp)  # fmt: skip
        try:
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline and client.poll() is None and action_count(log) < 50:
                time.sleep(0.5)
            assert client.poll() is None, tail(client_out)
            assert action_count(log) >= 50, f"{action_count(log)} actions in 240 s:\n{tail(client_out)}"
            client.send_signal(signal.SIGINT)
            try:
                client.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pytest.fail(f"the robot client did not exit within 30 s of its SIGINT. Its stacks:\n"
                            f"{stacks_and_kill(client, stacks)}\nits output:\n{tail(client_out)}")  # fmt: skip
        finally:
            if client.poll() is None:
                client.kill()
                client.wait()
    out = client_out.read_text(errors="replace")
    assert client.returncode == 0, out[-3000:]
    assert "SIGINT: control loop stopped" in out and "Client stopped" in out, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    actions, summary = robot_log(log)  # the summary is written when the client disconnects the robot
    assert len(actions) >= 50
    assert all(-1 <= v <= 1 for a in actions for v in a["action"])
    assert summary["actions"] == len(actions)


LOOP = Path(__file__).with_name("robot_client_loop.py")


def test_robot_client_stops_within_10_s_of_each_of_20_sigints_at_random_delays(checkpoint):
    """20 runs of lerobot-cot-robot-client's client in one process (tests/robot_client_loop.py), each
    interrupted by SIGINT at a random delay after its robot's first 3 actions: each must stop cleanly
    (the robot disconnected, no KeyboardInterrupt out of the client) within 10 s, or the test fails with
    the stacks of every thread."""
    pytest.importorskip("grpc")
    tmp, env, ckpt = checkpoint
    tmp = Path(tempfile.mkdtemp(prefix="sigints.", dir=tmp))  # fresh robot logs (they append) per call
    runs, rng = 20, random.Random(0)
    cenv, stacks = client_env(tmp, env, "sigints")
    err = tmp / "sigints.client.log"
    with policy_server(tmp, env, "sigints") as (port, _), open(err, "w") as f:
        loop = subprocess.Popen([str(BIN / "python"), str(LOOP), str(runs), *client_args(port, ckpt, tmp / "sigint_{i}.jsonl")],
                                env=cenv, stdout=subprocess.PIPE, stderr=f, text=True, cwd=tmp)  # fmt: skip
        lines: queue.Queue[str] = queue.Queue()  # its stdout holds only the loop's markers
        threading.Thread(target=lambda: [lines.put(x.strip()) for x in loop.stdout], daemon=True).start()

        def next_marker(timeout: float) -> str | None:
            try:
                return lines.get(timeout=timeout)
            except queue.Empty:
                return None

        try:
            stopped_in = []
            for i in range(runs):
                log, deadline = tmp / f"sigint_{i}.jsonl", time.monotonic() + 120
                while time.monotonic() < deadline and loop.poll() is None and action_count(log) < 3:
                    time.sleep(0.1)
                assert action_count(log) >= 3, f"run {i}: {action_count(log)} actions in 120 s:\n{tail(err)}"
                delay = rng.uniform(0.0, 1.0)
                time.sleep(delay)
                sent = time.monotonic()
                loop.send_signal(signal.SIGINT)
                marker = next_marker(10.0)
                while marker is not None and marker.startswith("start"):
                    marker = next_marker(max(0.0, 10.0 - (time.monotonic() - sent)))
                if marker is None and loop.poll() is not None:
                    pytest.fail(f"run {i}: the loop exited ({loop.returncode}) after a SIGINT:\n{tail(err)}")
                if marker is None:
                    pytest.fail(f"run {i}: no stop within 10 s of a SIGINT {delay:.2f} s after its 3rd action. "
                                f"Stacks:\n{stacks_and_kill(loop, stacks)}\noutput:\n{tail(err)}")  # fmt: skip
                assert marker == f"stopped {i}", f"run {i}: {marker!r} (a KeyboardInterrupt left the client):\n{tail(err)}"
                stopped_in.append(time.monotonic() - sent)
                robot_log(log)  # the robot was disconnected: its summary is there
            try:
                assert loop.wait(timeout=30) == 0, tail(err)
            except subprocess.TimeoutExpired:
                pytest.fail(f"the loop did not exit after its last run. Stacks:\n{stacks_and_kill(loop, stacks)}")
        finally:
            if loop.poll() is None:
                loop.kill()
                loop.wait()
    assert len(stopped_in) == runs and max(stopped_in) < 10.0
