"""Config of the simulated point-mass maze robot (``--robot.type=cot_sim_pointmaze``)."""

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig

from lerobot_cot.envs.pointmaze.layouts import LAYOUTS

# Feature names as LeRobot's deployment tools expect them: only float features whose names end in
# ``.pos`` / ``.vel`` (and cameras) reach the policy, packed into ``observation.state`` in this order.
OBSERVATION_NAMES = ("x.pos", "y.pos", "x.vel", "y.vel")
ACTION_NAMES = ("fx.vel", "fy.vel")


@RobotConfig.register_subclass("cot_sim_pointmaze")
@dataclass(kw_only=True)
class CotSimPointMazeConfig(RobotConfig):
    """The point-mass maze as a robot that keeps real time.

    One control tick is one 10 ms MuJoCo step of the maze, taken every ``1 / fps`` seconds of wall time
    from the first action on, with the last action received: a controller that falls behind sees the
    world move on without it (ticks without a new action are counted as missed). ``get_observation``
    returns each tick once, waiting for the next one if needed. An episode ends at the goal or after
    ``episode_length`` ticks and the next one starts at once from the start cell.
    """

    # Maze layout (see lerobot_cot.envs.pointmaze.layouts.LAYOUTS).
    layout: str = "PointMazeTwoRoutes-v0"
    # Control ticks per second of wall time; 0 = no clock, one tick per observation.
    fps: float = 100.0
    # Ticks before an episode is cut off (the maze env's default).
    episode_length: int = 400
    # Half-width of the uniform noise on the start position, in metres.
    start_noise: float = 0.0
    seed: int = 0
    # JSON-lines log of every action received (tick, wall time, value) and every episode's outcome.
    log_path: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.layout not in LAYOUTS:
            raise ValueError(f"robot.layout must be one of {sorted(LAYOUTS)}, got {self.layout!r}")
        if self.fps < 0:
            raise ValueError(f"robot.fps must be >= 0, got {self.fps}")
        if self.episode_length < 1:
            raise ValueError(f"robot.episode_length must be >= 1, got {self.episode_length}")
        if self.start_noise < 0:
            raise ValueError(f"robot.start_noise must be >= 0, got {self.start_noise}")
