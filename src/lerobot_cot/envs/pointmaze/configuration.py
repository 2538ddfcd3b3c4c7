"""LeRobot env config for the point-mass maze (``--env.type=pointmaze``).

Importing :mod:`lerobot_cot` registers it, so ``lerobot-eval --env.type=pointmaze`` and ``lerobot-train
--env.type=pointmaze`` work with no extra flag once the package is installed. It is a plain dataclass:
the gymnasium ids are registered the first time :attr:`PointMazeEnvConfig.gym_id` is read, in whatever
process reads it (LeRobot's async vector envs rebuild the env in fresh worker processes from a pickled
factory that reads it there), and MuJoCo loads only when an env is built.
"""

from dataclasses import dataclass, field

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_cot.envs.pointmaze.layouts import LAYOUTS, NAMESPACE, register_gym_ids

MAZE_LAYOUTS = tuple(LAYOUTS)


def point_mass_features() -> dict[str, PolicyFeature]:
    """The point mass's env features (2-D force; x, y, vx, vy), shared by ``pointmaze`` and ``maze2d``."""
    return {
        ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
    }


def point_mass_features_map() -> dict[str, str]:
    """How the point mass's env features map to the policy's."""
    return {ACTION: ACTION, "agent_pos": OBS_STATE}


def add_environment_state(features: dict[str, PolicyFeature], features_map: dict[str, str]) -> None:
    """Add the state's copy under LeRobot's env-state key (``environment_state=True`` of both mazes)."""
    features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(4,))
    features_map["environment_state"] = OBS_ENV_STATE


@EnvConfig.register_subclass("pointmaze")
@dataclass
class PointMazeEnvConfig(EnvConfig):
    """Point mass in a maze with equally short routes from a fixed start to a fixed goal.

    Observation ``observation.state`` = (x, y, vx, vy); action = 2-D force in [-1, 1]; success = within
    0.45 m of the goal before ``episode_length`` steps (100 steps per second).
    """

    # Layout name (see lerobot_cot.envs.pointmaze.env.LAYOUTS).
    task: str | None = "PointMazeTwoRoutes-v0"
    # PointMaze's MuJoCo step is 10 ms.
    fps: int = 100
    # Steps before the episode is cut off; the demonstrations reach the goal in about 130-200.
    episode_length: int = 400
    # Half-width of the uniform noise on the start position, in metres (0 = the same start every time).
    start_noise: float = 0.0
    render_mode: str = "rgb_array"
    # Pixels per maze cell in rendered frames (videos of lerobot-eval).
    cell_pixels: int = 32
    # Also observe the state as observation.environment_state (a copy): LeRobot's ACT and Diffusion
    # Policy refuse inputs with neither an image nor an environment state. Their demonstrations need it
    # too (lerobot-cot-maze-demos --environment-state).
    environment_state: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=point_mass_features)
    features_map: dict[str, str] = field(default_factory=point_mass_features_map)

    def __post_init__(self) -> None:
        if self.environment_state:
            add_environment_state(self.features, self.features_map)
        if self.task not in MAZE_LAYOUTS:
            raise ValueError(f"env.task must be one of {list(MAZE_LAYOUTS)}, got {self.task!r}")
        if self.episode_length < 1:
            raise ValueError(f"env.episode_length must be >= 1, got {self.episode_length}")
        if self.start_noise < 0:
            raise ValueError(f"env.start_noise must be >= 0, got {self.start_noise}")
        if self.cell_pixels < 4:
            raise ValueError(f"env.cell_pixels must be >= 4, got {self.cell_pixels}")

    @property
    def package_name(self) -> str:
        return "lerobot_cot.envs.pointmaze.env"

    @property
    def gym_id(self) -> str:
        register_gym_ids()  # here, not on import: the plugin import stays free of env side effects
        return f"{NAMESPACE}/{self.task}"

    @property
    def gym_kwargs(self) -> dict:
        return {
            "render_mode": self.render_mode,
            "start_noise": self.start_noise,
            "cell_pixels": self.cell_pixels,
            "max_episode_steps": self.episode_length,
            "environment_state": self.environment_state,
        }
