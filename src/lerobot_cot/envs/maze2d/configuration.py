"""LeRobot env config of D4RL's maze2d mazes (``--env.type=maze2d``).

``--env.maze=medium|large`` picks the map; ``--env.start_cell=[row,col]`` / ``--env.goal_cell=[row,col]``
the cells (defaults: the maze's multimodal start and D4RL's goal; ``--env.maze=large
--env.start_cell=[1,8]`` is the start with three routes). Importing :mod:`lerobot_cot` registers it; like
``pointmaze`` it is a plain dataclass: the gym id is registered when :attr:`Maze2dEnvConfig.gym_id` is
first read, and MuJoCo loads only when an env is built.
"""

from dataclasses import dataclass, field

from lerobot.configs.types import PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_cot.envs.maze2d.maps import (
    EPISODE_LENGTH,
    GOALS,
    GYM_ID,
    MAZES,
    STARTS,
    check_cells,
    register_gym_id,
)
from lerobot_cot.envs.pointmaze.configuration import (
    add_environment_state,
    point_mass_features,
    point_mass_features_map,
)


@EnvConfig.register_subclass("maze2d")
@dataclass
class Maze2dEnvConfig(EnvConfig):
    """Point mass in D4RL's medium or large maze, from a start with equally short routes to the goal.

    Observation ``observation.state`` = (x, y, vx, vy); action = 2-D force in [-1, 1]; success = within
    0.45 m of the goal before ``episode_length`` steps (100 steps per second).
    """

    # D4RL's maze: "medium" or "large".
    maze: str = "medium"
    # [row, col] of the start cell; None = the maze's multimodal start (medium [5,1], large [1,1]).
    start_cell: tuple[int, int] | None = None
    # [row, col] of the goal cell; None = D4RL's goal (medium [6,6], large [7,9]).
    goal_cell: tuple[int, int] | None = None
    task: str | None = "Maze2d-v0"
    fps: int = 100  # PointMaze's MuJoCo step is 10 ms
    # Steps before the episode is cut off; None = D4RL's limit (medium 600, large 800).
    episode_length: int | None = None
    # Half-width of the uniform noise on the start position, in cells (PointMaze's default 0.25).
    start_noise: float = 0.25
    render_mode: str = "rgb_array"
    # Pixels per maze cell in rendered frames (videos of lerobot-eval).
    cell_pixels: int = 32
    # Also observe the state as observation.environment_state (a copy): LeRobot's ACT and Diffusion
    # Policy refuse inputs with neither an image nor an environment state. Their demonstrations need it
    # too (lerobot-cot-maze2d-demos --environment-state).
    environment_state: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=point_mass_features)
    features_map: dict[str, str] = field(default_factory=point_mass_features_map)

    def __post_init__(self) -> None:
        if self.environment_state:
            add_environment_state(self.features, self.features_map)
        if self.maze not in MAZES:
            raise ValueError(f"env.maze must be one of {sorted(MAZES)}, got {self.maze!r}")
        if self.task != "Maze2d-v0":
            raise ValueError(f"env.task must be 'Maze2d-v0' (pick the maze with env.maze), got {self.task!r}")
        try:
            check_cells(self.maze, self.start, self.goal)
        except ValueError as e:
            raise ValueError(f"env.{e}") from None
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"env.episode_length must be >= 1, got {self.episode_length}")
        if self.start_noise < 0 or self.start_noise >= 0.5:
            raise ValueError(f"env.start_noise must be in [0, 0.5) cells, got {self.start_noise}")
        if self.cell_pixels < 4:
            raise ValueError(f"env.cell_pixels must be >= 4, got {self.cell_pixels}")

    @property
    def start(self) -> tuple[int, int]:
        return tuple(self.start_cell) if self.start_cell is not None else STARTS[self.maze][0]

    @property
    def goal(self) -> tuple[int, int]:
        return tuple(self.goal_cell) if self.goal_cell is not None else GOALS[self.maze]

    @property
    def max_steps(self) -> int:
        return self.episode_length if self.episode_length is not None else EPISODE_LENGTH[self.maze]

    @property
    def package_name(self) -> str:
        return "lerobot_cot.envs.maze2d.env"

    @property
    def gym_id(self) -> str:
        register_gym_id()  # here, not on import: the plugin import stays free of env side effects
        return GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {
            "maze": self.maze,
            "start_cell": self.start,
            "goal_cell": self.goal,
            "render_mode": self.render_mode,
            "start_noise": self.start_noise,
            "cell_pixels": self.cell_pixels,
            "max_episode_steps": self.max_steps,
            "environment_state": self.environment_state,
        }
