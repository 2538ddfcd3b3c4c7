"""dm_control's ``ball_in_cup`` / ``catch`` as a gymnasium env, for LeRobot and for the PPO expert.

dm_control is used directly rather than through shimmy: the env needs the named physics state (the
ball's position for ``obs_type="state"``, the cup's alone for the paper's pixel observation) and seeded
resets of dm_control's own task RNG, and shimmy would add a dependency to flatten what we read anyway.

Observations: ``agent_pos`` = the cup's position and velocity (``CUP_NAMES``) and, with
``obs_type="state"``, ``environment_state`` = the ball's (``BALL_NAMES``), or with ``"pixels_agent_pos"`` a
render in place of the ball. Actions are the cup's 2-D force in [-1, 1]; one step is dm_control's 20 ms control step; the reward is
dm_control's (1 while the ball is in the cup, else 0), so an episode's maximum reward is the COT paper's
score. ``info["is_success"]`` says whether a step so far has ended with the ball in the cup: the same
rule, so success and the maximum reward agree. A ball that starts in the cup (about 1 start in 30) is
not a catch until a step ends with it there. With
``terminate_on_success`` (the default, for evaluation) an episode ends at the catch; the PPO expert trains
without it, on the reward of holding the ball.
"""

from __future__ import annotations

import os

import numpy as np
from gymnasium import Env, spaces

from lerobot_cot.cli import require
from lerobot_cot.envs.cup.task import (
    BALL_INDEX,
    BALL_NAMES,
    CUP_INDEX,
    CUP_NAMES,
    EPISODE_LENGTH,
    OBS_TYPES,
    TASK,
    register_gym_id,
)
from lerobot_cot.envs.task_text import TaskText

__all__ = ["BallInCupEnv", "ball_in_cup"]


def _suite():
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; dm_control reads it on import
    return require("dm_control.suite", "cup", "the cup task")


def ball_in_cup(physics) -> bool:
    """dm_control's success rule (its ``in_target``): the ball inside the cup's target box on both axes."""
    return physics.in_target() > 0


class BallInCupEnv(TaskText, Env):
    """Ball-in-cup ``catch``: swing the ball on its string into the cup."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}
    TASK_TEXT = TASK

    def __init__(
        self,
        obs_type: str = "state",
        episode_length: int = EPISODE_LENGTH,
        image_size: int = 96,
        render_mode: str | None = "rgb_array",
        terminate_on_success: bool = True,
    ) -> None:
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        self._env = _suite().load("ball_in_cup", "catch", task_kwargs={"random": 0})
        self.obs_type = obs_type
        self.episode_length = episode_length
        self.image_size = image_size
        self.render_mode = render_mode
        self.terminate_on_success = terminate_on_success
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        if obs_type == "state":
            self.observation_space = spaces.Dict({
                "agent_pos": spaces.Box(-np.inf, np.inf, shape=(len(CUP_NAMES),), dtype=np.float64),
                "environment_state": spaces.Box(-np.inf, np.inf, shape=(len(BALL_NAMES),), dtype=np.float64),
            })  # fmt: skip
        else:
            self.observation_space = spaces.Dict({
                "pixels": spaces.Box(0, 255, shape=(image_size, image_size, 3), dtype=np.uint8),
                "agent_pos": spaces.Box(-np.inf, np.inf, shape=(len(CUP_NAMES),), dtype=np.float64),
            })  # fmt: skip
        self._t = 0
        self._caught = False

    @property
    def physics(self):
        return self._env.physics

    def set_state(self, state: np.ndarray) -> None:
        """Put the physics in ``state`` (8 numbers in :data:`STATE_NAMES`' order), e.g. a hand-made one."""
        with self.physics.reset_context():
            self.physics.data.qpos[:] = state[:4]
            self.physics.data.qvel[:] = state[4:]

    def state(self) -> np.ndarray:
        """The 8-dimensional physics state, in :data:`STATE_NAMES`' order."""
        return np.concatenate([self.physics.data.qpos, self.physics.data.qvel]).astype(np.float64)

    def _obs(self) -> dict[str, np.ndarray]:
        s = self.state()
        if self.obs_type == "state":
            return {"agent_pos": s[CUP_INDEX], "environment_state": s[BALL_INDEX]}
        return {"pixels": self.render_frame(self.image_size), "agent_pos": s[CUP_INDEX]}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self._env.task.random.seed(seed)  # dm_control draws the ball's start from its task RNG
        self._env.reset()
        self._t = 0
        self._caught = False  # the start is no step: the official score reads the steps' rewards only
        return self._obs(), {"is_success": self._caught}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        ts = self._env.step(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        self._t += 1
        reward = float(ts.reward or 0.0)
        self._caught = self._caught or reward > 0
        terminated = self.terminate_on_success and self._caught
        truncated = self._t >= self.episode_length and not terminated
        return self._obs(), reward, terminated, truncated, {"is_success": self._caught}

    def render_frame(self, size: int) -> np.ndarray:
        return self.physics.render(height=size, width=size, camera_id=0)

    def render(self) -> np.ndarray | None:
        return self.render_frame(256) if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self._env.close()


register_gym_id()
