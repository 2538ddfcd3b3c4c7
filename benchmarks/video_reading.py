"""The coupler fit's frame reading on Push-T stored as frames and as video, side by side.

Converts the demonstrations twice with ``lerobot-cot-convert-pusht`` (``--videos`` the second time:
LeRobot's own encoder, as Hub datasets are) into ``--work``, then reads every frame the coupler fit reads
(camera + agent position) in a fresh subprocess per mode, one after another:

- frames, per item: LeRobot's ``__getitem__`` through a DataLoader (``read_by_item``, the fit's path
  for frame datasets);
- video, per item: the same on the video dataset (each item seeks in the video: the path the fit took
  for video datasets before ``read_by_episode``);
- video, per episode: ``read_by_episode`` (each episode decoded forward in blocks; the fit's path now).

Reported: wall time, frames per second, and whether the two video modes return identical frames.

    python benchmarks/video_reading.py --work <work>/video --out benchmarks/results/video_reading
    python benchmarks/video_reading.py --quick --work /tmp/vr      # 3 episodes (a test runs this)
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

from common import add_zarr_argument, save_report

KEYS = ["observation.image", "observation.state"]
MODES = [("frames", "item"), ("video", "item"), ("video", "episode")]


def measure(root: Path, repo_id: str, how: str, backend: str | None, digest: Path | None) -> dict:
    """Read every frame of KEYS from the dataset at ``root``; the caller runs this in its own process."""
    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.import_utils import get_safe_default_video_backend

    from lerobot_cot.policy.coupler_data import read_by_episode, read_by_item

    backend = backend or get_safe_default_video_backend()
    ds = LeRobotDataset(repo_id, root=root, video_backend=backend)
    t0 = time.perf_counter()
    if how == "item":
        frames, _ = read_by_item(ds, KEYS, 256, progress=False)
    else:
        frames, _ = read_by_episode(ds, KEYS, progress=False, video_backend=backend)
    seconds = time.perf_counter() - t0
    if digest is not None:  # the decoded frames, for the identity check across modes
        torch.save(frames["observation.image"], digest)
    return {"frames": len(ds), "seconds": seconds, "backend": backend if ds.meta.video_keys else None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_zarr_argument(p)
    p.add_argument("--work", type=Path, required=True, help="the two converted datasets (outside the repository)")
    p.add_argument("--episodes", type=int, default=None, help="convert the first N episodes (default: all 206)")
    p.add_argument("--quick", action="store_true", help="3 episodes")
    p.add_argument("--backend", default=None, help="LeRobot video backend (default: LeRobot's own choice)")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--measure", nargs=4, metavar=("ROOT", "REPO_ID", "HOW", "DIGEST"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.measure:
        root, repo_id, how, digest = a.measure
        print(json.dumps(measure(Path(root), repo_id, how, a.backend, Path(digest) if digest != "-" else None)))
        return
    if a.quick:
        a.episodes = 3
    tag = f"{a.episodes}ep" if a.episodes else "all"
    roots = {}
    for storage in ("frames", "video"):
        root = a.work / f"pusht_{storage}_{tag}"
        if not (root / "meta" / "info.json").is_file():
            cmd = [sys.executable, "-m", "lerobot_cot.data.pusht_convert", str(a.zarr), str(root),
                   f"--repo-id=local/pusht_{storage}", *(["--videos"] if storage == "video" else []),
                   *([f"--episodes={a.episodes}"] if a.episodes else [])]  # fmt: skip
            subprocess.run(cmd, check=True, capture_output=True)
        roots[storage] = root
    rows = []
    for storage, how in MODES:
        digest = a.work / f"frames_{storage}_{how}.pt" if storage == "video" else None
        cmd = [sys.executable, __file__, "--work", str(a.work), "--measure", str(roots[storage]),
               f"local/pusht_{storage}", how, str(digest or "-"), *(["--backend", a.backend] if a.backend else [])]  # fmt: skip
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        rows.append({"storage": storage, "reading": how, **r, "frames_per_s": r["frames"] / r["seconds"]})
    import torch

    same = torch.equal(*(torch.load(a.work / f"frames_video_{h}.pt") for h in ("item", "episode")))
    base = rows[0]["seconds"]
    lines = [
        f"machine: {platform.node() or 'unknown'} ({platform.machine()}), {rows[0]['frames']} frames, "
        f"video backend {rows[1]['backend']}; video per item and per episode return identical frames: {same}",
        "",
        "| storage | reading | seconds | frames / s | seconds / frames-per-item |",
        "| --- | --- | --- | --- | --- |",
    ]
    lines += [f"| {r['storage']} | per {r['reading']} | {r['seconds']:.1f} | {r['frames_per_s']:.0f} | "
              f"{r['seconds'] / base:.2f}x |" for r in rows]  # fmt: skip
    for r in rows:
        r["identical_video_frames"] = same
    save_report(rows, "\n".join(lines), a.out, "video_reading")
    if not same:
        raise SystemExit("the two video readings disagree")


if __name__ == "__main__":
    main()
