"""The point-mass maze behind LeRobot's ``Robot`` interface, in real time (``--robot.type=cot_sim_pointmaze``).

What a deployment test needs from a robot, with no hardware: observations at a fixed rate, actions that
arrive late or not at all when the controller falls behind, episodes that end and restart by
themselves, and a record of what happened. Timing model (see :class:`CotSimPointMazeConfig`): the
clock starts with the first action; ``get_observation`` sleeps to the next tick and then steps the
simulation once per tick that has passed, holding the last action, so lateness costs ticks, as on a
real robot, and each tick beyond the first is counted in ``missed_ticks``.
"""

from __future__ import annotations

import json
import math
import time
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_cot.robots.config_cot_sim_pointmaze import ACTION_NAMES, OBSERVATION_NAMES, CotSimPointMazeConfig


class CotSimPointMaze(Robot):
    """Simulated point mass in a maze: state ``x.pos, y.pos, x.vel, y.vel``, action ``fx.vel, fy.vel``.

    After ``disconnect()`` (or at any time) ``episodes`` holds one dict per episode (``success``,
    ``steps``, ``missed_ticks``, ``finished``) and ``received`` every action as ``(tick, wall_time,
    [fx, fy])``; ``config.log_path`` gets the same as JSON lines.
    """

    config_class = CotSimPointMazeConfig
    name = "cot_sim_pointmaze"

    def __init__(self, config: CotSimPointMazeConfig):
        super().__init__(config)
        self.config = config
        self._env: Any = None
        self._log: Any = None
        self._state = np.zeros(4)
        self._held = np.zeros(2)  # the force applied until the next action arrives
        self._t0: float | None = None  # wall time of tick 0 (the first action)
        self.tick = 0  # ticks simulated since the first action
        self._observed_tick = -1  # the last tick get_observation returned
        self._fresh = False  # an action arrived since the last step
        self.episodes: list[dict] = []
        self.received: list[tuple[int, float, list[float]]] = []
        self.ignored_actions = 0
        self._episode_start_tick = 0
        self._episode_missed = 0

    # ---- the Robot interface ---------------------------------------------------------------------

    @cached_property
    def observation_features(self) -> dict[str, type]:
        return dict.fromkeys(OBSERVATION_NAMES, float)

    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(ACTION_NAMES, float)

    @property
    def is_connected(self) -> bool:
        return self._env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate in a simulation."""

    def configure(self) -> None:
        """Nothing to configure in a simulation."""

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected.")
        from lerobot_cot.envs.pointmaze.env import PointMazeRoutesEnv  # MuJoCo loads here

        self._env = PointMazeRoutesEnv(self.config.layout, render_mode=None, start_noise=self.config.start_noise)
        self._reset_episode()
        if self.config.log_path:
            Path(self.config.log_path).parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.config.log_path, "a")  # noqa: SIM115 (closed in disconnect)
            self._write({"event": "connect", "layout": self.config.layout, "fps": self.config.fps})

    def get_observation(self) -> dict[str, float]:
        self._check_connected()
        if self._t0 is not None:
            self._catch_up(wait_for_new_tick=True)
        self._observed_tick = self.tick
        return {name: float(v) for name, v in zip(OBSERVATION_NAMES, self._state, strict=True)}

    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        """Hold ``action`` until the next one; returns the force applied (clipped to [-1, 1]).

        An action without the force keys (``lerobot-rollout`` sends joint positions when it returns a
        robot to its start pose) is counted in ``ignored_actions`` and changes nothing.
        """
        self._check_connected()
        if not all(k in action for k in ACTION_NAMES):
            self.ignored_actions += 1
            return {}
        force = np.array([float(action[k]) for k in ACTION_NAMES])
        if not np.all(np.isfinite(force)):
            raise ValueError(f"action must be finite, got {dict(zip(ACTION_NAMES, force, strict=True))}")
        if self._t0 is None:
            self._t0 = time.perf_counter()  # the clock starts with control, not with connect()
        else:
            self._catch_up(wait_for_new_tick=False)  # ticks that passed ran with the previous action
        self._held = np.clip(force, -1.0, 1.0)
        self._fresh = True
        now = time.perf_counter()
        self.received.append((self.tick, now - self._t0, self._held.tolist()))
        if self._log is not None:
            self._write({"event": "action", "tick": self.tick, "t": now - self._t0, "action": self._held.tolist()})
        return dict(zip(ACTION_NAMES, self._held.tolist(), strict=True))

    def disconnect(self) -> None:
        self._check_connected()
        if self.tick > self._episode_start_tick:
            self._end_episode(success=False, finished=False)
        summary = self.summary()
        if self._log is not None:
            self._write({"event": "summary", **summary})
            self._log.close()
            self._log = None
        self._env.close()
        self._env = None

    # ---- bookkeeping -----------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """Episodes, successes, mean steps to the goal, actions received and missed ticks so far."""
        done = [e for e in self.episodes if e["finished"]]
        wins = [e["steps"] for e in done if e["success"]]
        return {
            "episodes": len(done),
            "successes": len(wins),
            "mean_steps_to_goal": float(np.mean(wins)) if wins else None,
            "ticks": self.tick,
            "actions": len(self.received),
            "missed_ticks": sum(e["missed_ticks"] for e in self.episodes),
            "ignored_actions": self.ignored_actions,
        }

    def _check_connected(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")

    def _write(self, record: dict) -> None:
        self._log.write(json.dumps(record) + "\n")
        self._log.flush()

    def _catch_up(self, wait_for_new_tick: bool) -> None:
        """Simulate every tick whose time has come (after waiting for one, if asked and none has)."""
        if self.config.fps <= 0:  # no clock: one tick per observation
            if wait_for_new_tick:
                self._step_physics()
            return
        period = 1.0 / self.config.fps
        if wait_for_new_tick and self._observed_tick == self.tick:
            wait = self._t0 + (self.tick + 1) * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        due = math.floor((time.perf_counter() - self._t0) / period + 1e-9)
        while self.tick < due:
            self._step_physics()

    def _step_physics(self) -> None:
        if not self._fresh:
            self._episode_missed += 1
        self._fresh = False
        obs, _, terminated, _, info = self._env.step(self._held.astype(np.float32))
        self._state = np.asarray(obs["agent_pos"], dtype=np.float64)
        self.tick += 1
        if terminated or info.get("is_success"):
            self._end_episode(success=True, finished=True)
        elif self.tick - self._episode_start_tick >= self.config.episode_length:
            self._end_episode(success=False, finished=True)

    def _end_episode(self, success: bool, finished: bool) -> None:
        record = {
            "index": len(self.episodes),
            "success": success,
            "steps": self.tick - self._episode_start_tick,
            "missed_ticks": self._episode_missed,
            "finished": finished,
        }
        self.episodes.append(record)
        if self._log is not None:
            self._write({"event": "episode", **record})
        if finished:
            self._reset_episode()

    def _reset_episode(self) -> None:
        obs, _ = self._env.reset(seed=self.config.seed + len(self.episodes))
        self._state = np.asarray(obs["agent_pos"], dtype=np.float64)
        self._held = np.zeros(2)
        self._fresh = True  # the first tick of an episode is not the controller's fault
        self._episode_start_tick = self.tick
        self._episode_missed = 0
