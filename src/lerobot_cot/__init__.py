"""COT Policy for LeRobot: conditional optimal-transport flow matching (Sochopoulos et al., 2025).

Importing this package (LeRobot's plugin discovery does, on every command) registers the ``cot`` policy
config, the ``pointmaze``, ``maze2d`` and ``cup`` env configs, the ``cot_sim_pointmaze`` robot config (plain dataclasses) and the ``cot_observation_check``
processor step, and nothing heavier: LeRobot resolves
``policy.modeling_cot.CotPolicy`` and ``policy.processor_cot.make_cot_pre_post_processors`` by naming
convention when a policy is built; SciPy, MuJoCo and the evaluation tools load when first used.

Subpackages: ``core`` (pure math), ``policy`` (LeRobot glue), ``envs`` (the maze and cup tasks), ``data``
(Push-T converter, in-memory frames), ``eval`` (NFE sweeps, maze evaluation, Trajectory Variance).
"""

from lerobot_cot.envs.cup.configuration import CupEnvConfig
from lerobot_cot.envs.maze2d.configuration import Maze2dEnvConfig
from lerobot_cot.envs.pointmaze.configuration import PointMazeEnvConfig
from lerobot_cot.policy.configuration_cot import CotConfig
from lerobot_cot.policy.feature_check import CotObservationCheckStep  # registers the processor step
from lerobot_cot.robots.config_cot_sim_pointmaze import CotSimPointMazeConfig

__all__ = [
    "CotConfig", "CotObservationCheckStep", "CotSimPointMazeConfig", "CupEnvConfig", "Maze2dEnvConfig",
    "PointMazeEnvConfig",
]
__version__ = "0.1.0"
