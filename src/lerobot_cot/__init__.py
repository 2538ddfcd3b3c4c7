"""COT Policy for LeRobot: conditional optimal-transport flow matching (Sochopoulos et al., 2025).

Importing this package registers the ``cot`` policy config with LeRobot's factory; LeRobot resolves
``modeling_cot.CotPolicy`` and ``processor_cot.make_cot_pre_post_processors`` by naming convention. It
also registers the ``pointmaze`` env config (``--env.type=pointmaze``, see :mod:`lerobot_cot.maze_env`).
"""

from .configuration_cot import CotConfig
from .configuration_maze import PointMazeEnvConfig

__all__ = ["CotConfig", "PointMazeEnvConfig"]
__version__ = "0.1.0"
