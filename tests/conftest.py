import os
import sys
from pathlib import Path

# Offline, always: the tests build their datasets locally.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

sys.path.insert(0, str(Path(__file__).parent))

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def lerobot_home(tmp_path_factory):
    """An isolated HF_LEROBOT_HOME (for the coupler cache) shared by the session."""
    home = tmp_path_factory.mktemp("lerobot_home")
    return home


@pytest.fixture(scope="session")
def tiny_image_ds(tmp_path_factory):
    """Images (64x64) + state, 4 episodes of 24 frames.

    64 x 64 (crops of 60): the ResNet's last feature map is 2 x 2, so the encoding depends on the image. At
    32 x 32 it is 1 x 1, the spatial softmax's keypoint is fixed and the encoder ignores the image."""
    from lerobot.datasets import LeRobotDatasetMetadata

    from helpers import make_tiny_dataset

    root = tmp_path_factory.mktemp("ds") / "tiny_image"
    make_tiny_dataset(root, repo_id="local/tiny_image", image_hw=(64, 64))
    return LeRobotDatasetMetadata("local/tiny_image", root=root)


@pytest.fixture(scope="session")
def tiny_state_ds(tmp_path_factory):
    """State + environment state, no images (Push-T keypoints-like), 6 episodes of 30 frames."""
    from lerobot.datasets import LeRobotDatasetMetadata

    from helpers import make_tiny_dataset

    root = tmp_path_factory.mktemp("ds") / "tiny_state"
    make_tiny_dataset(
        root, repo_id="local/tiny_state", image_hw=None, env_state=True, n_episodes=6, episode_len=30, seed=1
    )
    return LeRobotDatasetMetadata("local/tiny_state", root=root)


# tests/run.sh runs the suite on two pytest-xdist workers (--dist loadgroup): tests are spread one by one,
# except the modules whose expensive module-scoped fixture (a trained checkpoint, converted
# demonstrations) would otherwise be built once per worker; each of those runs whole on one worker.
ONE_WORKER_MODULES = {
    "test_cup", "test_deploy", "test_e2e", "test_maze", "test_maze2d", "test_pusht", "test_videos",
}  # fmt: skip


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rpartition(".")[2]
        if module in ONE_WORKER_MODULES:
            item.add_marker(pytest.mark.xdist_group(module))


# CI (CI=true, which .ci/run sets) installs every extra and FFmpeg, creates the policy-only venv and has
# ../shared/data. There a skip for one of those being missing means the environment is broken, not that the
# test does not apply: it fails. Anywhere else it stays a skip. A module-level importorskip fails at
# collection, which stops the whole run: in CI that is a broken environment too.
MISSING_IN_CI = ("could not import", "needs ../shared/data", "needs the policy-only venv", "torchcodec does not load")


def _skip_reason(report) -> str:
    return str(report.longrepr[2]) if isinstance(report.longrepr, tuple) else str(report.longrepr)


def _fail_skip_in_ci(report) -> None:
    if os.environ.get("CI") != "true" or not report.skipped or hasattr(report, "wasxfail"):
        return
    reason = _skip_reason(report)
    if any(p in reason for p in MISSING_IN_CI):
        report.outcome = "failed"
        report.longrepr = f"skipped in CI, where nothing it needs may be missing: {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_skip_in_ci(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):  # a module-level importorskip skips the whole module here
    outcome = yield
    _fail_skip_in_ci(outcome.get_result())
