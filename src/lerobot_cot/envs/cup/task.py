"""The ``cup`` task's constants and gym id, importable without MuJoCo or dm_control."""

from __future__ import annotations

import gymnasium as gym

GYM_ID = "lerobot_cot/BallInCup-v0"
EPISODE_LENGTH = 200  # the COT paper's episodes: 200 control steps of 20 ms
CONTROL_HZ = 50
# dm_control's physics state, positions then velocities (the expert's input, BallInCupEnv.state())
STATE_NAMES = ["cup_x", "cup_z", "ball_x", "ball_z", "cup_vx", "cup_vz", "ball_vx", "ball_vz"]
# observation.state (agent_pos), both obs types: the cup, which the policy moves (the paper's agent_pos)
CUP_NAMES = ["cup_x", "cup_z", "cup_vx", "cup_vz"]
# observation.environment_state with obs_type="state": the ball (with pixels it is only in the image).
# Split from the cup as Push-T's keypoints are: LeRobot's Diffusion Policy and ACT refuse inputs that
# have neither an image nor an environment state.
BALL_NAMES = ["ball_x", "ball_z", "ball_vx", "ball_vz"]
CUP_INDEX, BALL_INDEX = [0, 1, 4, 5], [2, 3, 6, 7]  # their places in STATE_NAMES
OBS_TYPES = ("state", "pixels_agent_pos")
TASK = "Swing the ball into the cup."  # the datasets' task string and the env's task_description


def register_gym_id() -> None:
    """Register ``lerobot_cot/BallInCup-v0`` (idempotent; a string entry point, so nothing heavy loads)."""
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="lerobot_cot.envs.cup.env:BallInCupEnv")
