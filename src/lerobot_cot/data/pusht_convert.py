"""Convert Diffusion Policy's Push-T demonstrations (``pusht_cchi_v7_replay.zarr``) to a LeRobotDataset.

The result is LeRobot's v3 format written with its own ``LeRobotDataset.create`` API, with the features
that ``lerobot-eval --env.type=pusht`` (gym-pusht) produces, so a policy trained on it can be evaluated
in gym-pusht directly:

- ``observation.image``: the recorded 96x96 RGB frame as uint8 (left out with ``--no-images``; stored as
  video with ``--videos``, LeRobot's encoder, as Hub datasets are);
- ``observation.state``: agent x, y (``state[:, :2]``);
- ``observation.environment_state``: gym-pusht's 16 numbers (the 8 corners of the T's two rectangles),
  computed by gym-pusht itself after placing its bodies at the recorded pose;
- ``action``: the commanded agent position;
- ``next.reward`` / ``next.success`` / ``next.done``: gym-pusht's reward (coverage / 0.95, clipped to 1)
  and success (coverage > 0.95) of the state the action led to (the next recorded frame; the last frame of
  an episode, having no successor, is scored on its own state), and the episode's end.

The recorded block pose has to be applied angle first, then position: that is the order that reproduces
the recorded frames (mean absolute pixel difference ~0.07 of 255 against gym-pusht's render), while
gym-pusht's ``reset(options={"reset_to_state": ...})`` sets the position first and then rotates the
block about its centre of gravity, which puts the T visibly elsewhere (~4.5 of 255, the T displaced).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_cot.cli import make_parser, one_line_errors, require

TASK = "Push the T-shaped block onto the T-shaped target."
FPS = 10


def make_pusht_env(obs_type: str = "environment_state_agent_pos") -> Any:
    """A gym-pusht env (96x96 observations, as the recorded frames)."""
    require("gym_pusht", "pusht", "the Push-T converter")  # registers gym_pusht/PushT-v0
    import gymnasium as gym

    return gym.make("gym_pusht/PushT-v0", obs_type=obs_type, render_mode="rgb_array")


def set_recorded_state(env: Any, state: np.ndarray) -> None:
    """Place gym-pusht's agent and block at a recorded ``(agent x, agent y, block x, block y, angle)``.

    Rebuilds the physics space (zero velocities), sets the block's angle before its position (the order
    the demonstrations were recorded in, see the module docstring) and runs one physics step, as
    gym-pusht does after setting a state.
    """
    u = env.unwrapped
    u._setup()
    u.agent.position = [float(state[0]), float(state[1])]
    u.block.angle = float(state[4])
    u.block.position = [float(state[2]), float(state[3])]
    u.space.step(u.dt)


def score_state(env: Any, state: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """gym-pusht's environment state (16,), reward and success for a recorded state."""
    set_recorded_state(env, state)
    u = env.unwrapped
    env_state = np.asarray(u.get_keypoints(u._block_shapes), dtype=np.float64).reshape(-1)
    coverage = float(u._get_coverage())
    reward = float(np.clip(coverage / u.success_threshold, 0.0, 1.0))
    return env_state, reward, bool(coverage > u.success_threshold)


def pusht_features(image_hw: tuple[int, int] | None = (96, 96), videos: bool = False) -> dict[str, dict]:
    """The dataset's features; ``image_hw=None`` leaves the camera out (keypoint-only training),
    ``videos=True`` stores the camera as video (LeRobot encodes each episode, as on the Hub)."""
    image = {}
    if image_hw is not None:
        image["observation.image"] = {
            "dtype": "video" if videos else "image",
            "shape": (image_hw[0], image_hw[1], 3),
            "names": ["height", "width", "channels"],
        }
    return {
        **image,
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "observation.environment_state": {"dtype": "float32", "shape": (16,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }


def read_zarr(path: Path) -> Any:
    zarr = require("zarr", "pusht", "reading the Push-T zarr")

    if not (Path(path) / "data" / "state").exists():
        raise FileNotFoundError(
            f"{path} is not a Push-T replay zarr (expected data/state, data/action, data/img, "
            "meta/episode_ends), e.g. ../shared/data/pusht_cchi_v7_replay.zarr"
        )
    return zarr.open(str(path), mode="r")


def convert(
    zarr_path: Path,
    out_dir: Path,
    repo_id: str = "local/pusht_cchi_v7",
    num_episodes: int | None = None,
    image_writer_threads: int = 4,
    with_images: bool = True,
    videos: bool = False,
) -> Any:
    """Write the first ``num_episodes`` (all if None) episodes to ``out_dir``; return the dataset.

    ``with_images=False`` writes no camera: LeRobot's loader then does not decode frames that a keypoint
    policy never reads (several times faster per batch on a small CPU). ``videos=True`` encodes the
    camera with LeRobot's own video encoder (its defaults: AV1 through PyAV) instead of storing frames.
    """
    import datasets
    from lerobot.datasets import LeRobotDataset
    from tqdm import tqdm

    datasets.disable_progress_bars()  # one bar per episode from save_episode otherwise

    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists; the converter writes a new dataset folder")
    root = read_zarr(zarr_path)
    ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    total = len(ends)
    if videos and not with_images:
        raise ValueError("--videos encodes the camera: it cannot be combined with --no-images")
    if num_episodes is None:
        num_episodes = total
    if not 1 <= num_episodes <= total:
        raise ValueError(f"--episodes must be in [1, {total}], got {num_episodes}")
    starts = np.concatenate([[0], ends[:-1]])
    n_frames = int(ends[num_episodes - 1])
    states = np.asarray(root["data/state"][:n_frames], dtype=np.float64)
    actions = np.asarray(root["data/action"][:n_frames], dtype=np.float32)
    images = root["data/img"]

    env = make_pusht_env()
    env.reset(seed=0)
    ds = LeRobotDataset.create(
        repo_id,
        fps=FPS,
        features=pusht_features(tuple(images.shape[1:3]) if with_images else None, videos=videos),
        root=out_dir,
        use_videos=videos,
        image_writer_threads=image_writer_threads,
    )
    for ep in tqdm(range(num_episodes), desc="Converting Push-T episodes", unit="ep"):
        s, e = int(starts[ep]), int(ends[ep])
        scored = [score_state(env, states[i]) for i in range(s, e)]
        ep_images = np.asarray(images[s:e]) if with_images else None
        for j, i in enumerate(range(s, e)):
            last = i == e - 1
            _, reward, success = scored[j if last else j + 1]
            frame = {
                "observation.state": states[i, :2].astype(np.float32),
                "observation.environment_state": scored[j][0].astype(np.float32),
                "action": actions[i],
                "next.reward": np.array([reward], dtype=np.float32),
                "next.success": np.array([success], dtype=bool),
                "next.done": np.array([last], dtype=bool),
                "task": TASK,
            }
            if ep_images is not None:
                frame["observation.image"] = np.clip(ep_images[j], 0, 255).round().astype(np.uint8)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    env.close()
    return ds


DESCRIPTION = "Convert pusht_cchi_v7_replay.zarr (Diffusion Policy's Push-T demonstrations) to a LeRobotDataset that lerobot-train reads with --dataset.repo_id=REPO_ID --dataset.root=OUT_DIR."


def run(argv: list[str] | None = None) -> None:
    p = make_parser("lerobot-cot-convert-pusht", DESCRIPTION)
    p.add_argument("zarr", type=Path, help="path to pusht_cchi_v7_replay.zarr")
    p.add_argument("out_dir", type=Path, help="new dataset folder (must not exist)")
    p.add_argument("--episodes", type=int, default=None, help="convert the first N episodes (default: all)")
    p.add_argument("--repo-id", default="local/pusht_cchi_v7", help="repo id stored in the dataset's metadata")
    p.add_argument("--no-images", action="store_true", help="leave the camera out (keypoint-only training)")
    p.add_argument("--videos", action="store_true",
                   help="store the camera as video (LeRobot's encoder, as Hub datasets are) instead of frames")  # fmt: skip
    p.add_argument("--image-writer-threads", type=int, default=4)
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    ds = convert(a.zarr, a.out_dir, a.repo_id, a.episodes, a.image_writer_threads, with_images=not a.no_images,
                 videos=a.videos)  # fmt: skip
    print(
        f"wrote {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames to {a.out_dir} "
        f"in {time.perf_counter() - t0:.1f} s"
    )


# the console script: user errors print one line (see lerobot_cot.cli.one_line_errors)
main = one_line_errors("lerobot-cot-convert-pusht")(run)


if __name__ == "__main__":
    main()
