"""The simulated robot ``cot_sim_pointmaze``: LeRobot's Robot interface, its clock, episodes and log.

The clock is tested with a fake ``time`` (no wall-clock assertion); the real-time runs are in
tests/test_deploy.py.
"""

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from lerobot.robots import make_robot_from_config  # noqa: E402
from lerobot.utils.errors import DeviceNotConnectedError  # noqa: E402

import lerobot_cot.robots.cot_sim_pointmaze as sim  # noqa: E402
from lerobot_cot.envs.pointmaze.env import PointMazeRoutesEnv  # noqa: E402
from lerobot_cot.robots.config_cot_sim_pointmaze import CotSimPointMazeConfig  # noqa: E402


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def perf_counter(self):
        return self.now

    def sleep(self, s):
        self.now += max(s, 0.0)


@pytest.fixture
def clock(monkeypatch):
    c = FakeClock()
    monkeypatch.setattr(sim.time, "perf_counter", c.perf_counter)
    monkeypatch.setattr(sim.time, "sleep", c.sleep)
    return c


def make(tmp_path=None, **kw):
    cfg = CotSimPointMazeConfig(calibration_dir=tmp_path, **kw)
    return make_robot_from_config(cfg)  # LeRobot's factory finds the class by the config's name


def test_lerobot_builds_it_from_the_config_and_it_follows_the_interface(tmp_path):
    robot = make(tmp_path, fps=0)
    assert type(robot).__name__ == "CotSimPointMaze"
    assert list(robot.observation_features) == ["x.pos", "y.pos", "x.vel", "y.vel"]
    assert list(robot.action_features) == ["fx.vel", "fy.vel"]
    assert not robot.is_connected and robot.is_calibrated
    with pytest.raises(DeviceNotConnectedError):
        robot.get_observation()
    robot.connect()
    obs = robot.get_observation()
    assert set(obs) == set(robot.observation_features) and all(isinstance(v, float) for v in obs.values())
    robot.disconnect()
    assert not robot.is_connected


def test_it_moves_like_the_maze_env(tmp_path):
    """With no clock (fps=0) each observation is one env step with the last action: the same states as
    stepping PointMazeRoutesEnv directly."""
    robot = make(tmp_path, fps=0)
    robot.connect()
    env = PointMazeRoutesEnv(render_mode=None)
    ref, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    first = robot.get_observation()
    np.testing.assert_allclose([first[k] for k in robot.observation_features], ref["agent_pos"])
    for _ in range(20):
        a = rng.uniform(-1, 1, 2)
        robot.send_action({"fx.vel": a[0], "fy.vel": a[1]})
        obs = robot.get_observation()
        ref, *_ = env.step(a.astype(np.float32))
        np.testing.assert_allclose([obs[k] for k in robot.observation_features], ref["agent_pos"], rtol=0, atol=0)
    robot.disconnect()
    env.close()


def test_position_only_actions_are_ignored_and_bad_actions_refused(tmp_path):
    robot = make(tmp_path, fps=0)
    robot.connect()
    before = robot.get_observation()
    assert robot.send_action({"x.pos": 0.3, "y.pos": -0.2}) == {}  # lerobot-rollout's return to start
    assert robot.ignored_actions == 1 and robot.received == []
    assert robot.send_action({"fx.vel": 3.0, "fy.vel": -0.5}) == {"fx.vel": 1.0, "fy.vel": -0.5}  # clipped
    with pytest.raises(ValueError, match="finite"):
        robot.send_action({"fx.vel": float("nan"), "fy.vel": 0.0})
    assert robot.get_observation() != before
    robot.disconnect()


def test_the_clock_counts_ticks_without_a_new_action_as_missed(tmp_path, clock):
    robot = make(tmp_path, fps=100)
    robot.connect()
    robot.get_observation()
    assert robot.tick == 0  # nothing moves before the first action
    robot.send_action({"fx.vel": 0.5, "fy.vel": 0.0})
    for _ in range(10):  # a controller on time: one observation and one action per tick
        robot.get_observation()
        clock.now += 0.002  # inference
        robot.send_action({"fx.vel": 0.5, "fy.vel": 0.0})
    assert robot.tick == 10 and robot._episode_missed == 0
    clock.now += 0.035  # a late chunk: 3.5 ticks pass without an action
    robot.send_action({"fx.vel": 0.5, "fy.vel": 0.0})
    assert robot.tick == 13 and robot._episode_missed == 2  # tick 11 had the fresh action, 12 and 13 not
    robot.get_observation()  # tick 13 has not been observed yet: no wait
    assert robot.tick == 13
    robot.get_observation()  # each observation is a new tick: this one waits for tick 14
    assert robot.tick == 14
    robot.disconnect()
    assert robot.summary()["missed_ticks"] == 2
    assert robot.episodes[-1]["finished"] is False


def test_episodes_end_at_the_time_limit_and_restart(tmp_path):
    log = tmp_path / "robot.jsonl"
    robot = make(tmp_path, fps=0, episode_length=15, log_path=str(log))
    robot.connect()
    start = robot.get_observation()
    for _ in range(40):
        robot.send_action({"fx.vel": 0.0, "fy.vel": 0.0})
        robot.get_observation()
    robot.disconnect()
    assert [e["steps"] for e in robot.episodes] == [15, 15, 10]
    assert [e["finished"] for e in robot.episodes] == [True, True, False]
    assert not any(e["success"] for e in robot.episodes)
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["event"] for r in records].count("action") == 40
    assert records[-1]["event"] == "summary" and records[-1]["episodes"] == 2 and records[-1]["ticks"] == 40
    assert sum(r["event"] == "episode" for r in records) == 3
    # after a reset the ball is back at the start
    robot.connect()
    assert robot.get_observation() == start
    robot.disconnect()


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="robot.layout"):
        CotSimPointMazeConfig(layout="nope")
    with pytest.raises(ValueError, match="robot.fps"):
        CotSimPointMazeConfig(fps=-1)
    with pytest.raises(ValueError, match="robot.episode_length"):
        CotSimPointMazeConfig(episode_length=0)
