"""Small datasets and configs for the tests (built locally; the Hub is never reached)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from synthetic import make_tiny_dataset  # noqa: F401  (re-exported for the tests)

from lerobot_cot.policy.configuration_cot import CotConfig
from lerobot_cot.policy.presets import TINY_NET, as_cli_args

# the shared Push-T human demonstrations, next to the repository (see ../shared/data/README.md)
PUSHT_ZARR = Path(__file__).resolve().parents[2] / "shared" / "data" / "pusht_cchi_v7_replay.zarr"
needs_pusht_demos = pytest.mark.skipif(not PUSHT_ZARR.exists(), reason="needs ../shared/data (the Push-T demonstrations)")

SMALL_NET = dict(TINY_NET)  # the package's tiny preset, shared with the benchmarks' --quick modes
SMALL_ARGS = as_cli_args(TINY_NET)


def tiny_config(
    image_hw: tuple[int, int] | None = (32, 32), env_state: bool = False, **overrides
) -> CotConfig:
    """A small CotConfig with features set by hand (no dataset needed)."""
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,))}
    if image_hw is not None:
        inputs["observation.image"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, *image_hw))
    if env_state:
        inputs["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(4,))
    kw = dict(SMALL_NET)
    kw.update(
        device="cpu",
        crop_shape=(image_hw[0] - 4, image_hw[1] - 4) if image_hw else None,
        pca_components=8,
        num_clusters=4,
        horizon=16,
        n_action_steps=8,
    )
    kw.update(overrides)
    return CotConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        **kw,
    )


def random_batch(config: CotConfig, batch_size: int = 8, seed: int = 0) -> dict[str, torch.Tensor]:
    """A normalised-looking training batch with observation history for ``config``."""
    g = torch.Generator().manual_seed(seed)
    b, s = batch_size, config.n_obs_steps
    batch = {}
    for key, ft in config.input_features.items():
        batch[key] = torch.randn((b, s, *ft.shape), generator=g)
    batch["action"] = torch.rand((b, config.horizon, config.action_feature.shape[0]), generator=g) * 2 - 1
    batch["action_is_pad"] = torch.zeros((b, config.horizon), dtype=torch.bool)
    return batch


def config_for(meta, **overrides) -> CotConfig:
    """A small CotConfig whose features come from a dataset's metadata (as lerobot-train sets them)."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(meta.features)
    kw = dict(SMALL_NET)
    img = [ft for ft in features.values() if ft.type is FeatureType.VISUAL]
    kw.update(device="cpu", pca_components=8, num_clusters=4)
    kw["crop_shape"] = (img[0].shape[1] - 4, img[0].shape[2] - 4) if img else None
    kw.update(overrides)
    return CotConfig(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        **kw,
    )


def training_batches(meta, config: CotConfig, batch_size: int = 16, seed: int = 0):
    """Normalised training batches from a local dataset, as lerobot-train builds them."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_cot.policy.processor_cot import make_cot_pre_post_processors

    delta = resolve_delta_timestamps(config, meta)
    ds = LeRobotDataset(meta.repo_id, root=meta.root, delta_timestamps=delta)
    pre, _ = make_cot_pre_post_processors(config, meta.stats)
    g = torch.Generator().manual_seed(seed)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, generator=g, drop_last=True)
    while True:
        for b in loader:
            yield pre(b)


def train_steps(policy, batches, steps: int, lr: float) -> list[tuple[float, dict]]:
    """``steps`` optimiser steps of ``policy`` (Adam on ``get_optim_params()``, then ``update()``, as
    lerobot-train does) on the next items of ``batches``; returns each step's (loss, info)."""
    opt = torch.optim.Adam(policy.get_optim_params(), lr=lr)
    history = []
    for _ in range(steps):
        loss, info = policy(next(batches))
        loss.backward()
        opt.step()
        opt.zero_grad()
        policy.update()
        history.append((loss.item(), info))
    return history


# ---- subprocess runs of LeRobot's command-line tools ------------------------------------------

BIN = Path(sys.executable).parent


def offline_env(tmp: Path) -> dict[str, str]:
    """The subprocesses' environment: no Hub, no wandb, a private HF_LEROBOT_HOME (coupler cache)."""
    return {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_LEROBOT_HOME": str(tmp / "home"),
        "WANDB_MODE": "disabled",
    }


def run(cmd, env, timeout=600):
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{cmd[0]} failed ({proc.returncode}):\n{out[-6000:]}"
    return out


# Each Python process of a run_multiprocess command imports this (a sitecustomize.py in a temporary
# folder put first on its PYTHONPATH): it arms faulthandler to write every thread's stack to a file of
# its own shortly before the helper's deadline, from a watchdog thread that needs no GIL, so a rank stuck
# in C code (a collective, a join) still reports where it is. Only the tests' subprocesses see it.
_STACK_DUMP_HOOK = """\
import faulthandler, os, time
_at = os.environ.get("COT_TEST_STACKS_AT")
if _at:
    _who = "rank" + os.environ["RANK"] if "RANK" in os.environ else "no RANK"
    _f = open(os.path.join(os.environ["COT_TEST_STACKS_DIR"], f"stacks.pid{os.getpid()}.txt"), "w")
    try:
        with open("/proc/self/cmdline", "rb") as _c:
            _cmd = _c.read().replace(b"\\0", b" ").decode(errors="replace")[:200]
    except OSError:
        _cmd = ""
    _f.write(f"----- {_who}, pid {os.getpid()}: {_cmd}\\n")
    _f.flush()
    faulthandler.dump_traceback_later(max(float(_at) - time.time(), 1.0), file=_f)
"""


def run_multiprocess(cmd, env, timeout: float = 120) -> str:
    """Run a multi-process command (torchrun) that must not hang; return its output (stdout + stderr).

    The command starts in a session (process group) of its own. Every Python process in it dumps all its
    threads' stacks 10 s before ``timeout`` (see ``_STACK_DUMP_HOOK``). On a timeout, or once the command
    has ended either way, every process of it is killed (``_kill_run``), so no worker outlives the test (a
    killed torchrun alone leaves its workers behind, orphaned). A failure or timeout fails the test with
    the tail of the output and the stacks of every process that was still running at the dump.
    """
    with tempfile.TemporaryDirectory(prefix="cot_multiprocess_") as tmp:
        tmp = Path(tmp)
        (tmp / "sitecustomize.py").write_text(_STACK_DUMP_HOOK)
        start = time.monotonic()
        path = [str(tmp), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
        env = {
            **env,
            "PYTHONPATH": os.pathsep.join(path),
            "PYTHONFAULTHANDLER": "1",  # a crash (SIGSEGV, SIGABRT) prints its stacks too
            "COT_TEST_STACKS_DIR": str(tmp),
            "COT_TEST_STACKS_AT": str(time.time() + max(timeout - 10, timeout / 2)),
        }
        log = tmp / "output.log"
        with open(log, "wb") as out:
            proc = subprocess.Popen(
                cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )
            try:
                proc.wait(timeout=timeout)
                hung = False
            except subprocess.TimeoutExpired:
                hung = True
            finally:
                _kill_run(proc, str(tmp))
        elapsed = time.monotonic() - start
        text = log.read_text(errors="replace")
        if not hung and proc.returncode == 0:
            return text
        stacks = []  # the first line names the process; a dump follows when it was still running then
        for f in sorted(tmp.glob("stacks.*.txt")):
            dump = f.read_text(errors="replace").strip()
            if "\n" in dump:
                stacks.append(dump)
        what = f"failed ({proc.returncode}) in {elapsed:.0f} s"
        if hung:
            what = f"hung, killed after {timeout:.0f} s"
        dumps = "\n".join(stacks) if stacks else "(no stack dumps: every process had ended before the dump)"
        pytest.fail(f"{Path(cmd[0]).name} {what}:\n{text[-6000:]}\n{dumps}", pytrace=False)


def _kill_run(proc: subprocess.Popen, marker: str) -> None:
    """SIGKILL every process of a ``run_multiprocess`` command and reap the launcher.

    The launcher's process group is not enough: torchrun starts each worker in a session of its own, and a
    worker whose launcher died is re-parented to init. So: the group, the launcher's descendants, and any
    process whose environment carries this run's ``COT_TEST_STACKS_DIR`` (``marker``), until none is left.
    """
    import psutil  # an accelerate requirement, so there wherever lerobot-train runs

    victims = []
    if proc.returncode is None:  # not reaped yet, so its pid and group id are still its own
        with contextlib.suppress(psutil.Error):  # found while it lives: once it dies they move to init
            victims = psutil.Process(proc.pid).children(recursive=True)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    for _ in range(10):
        for p in victims:
            with contextlib.suppress(psutil.Error):
                p.kill()
        psutil.wait_procs(victims, timeout=10)
        victims = []
        for p in psutil.process_iter():
            with contextlib.suppress(psutil.Error):
                if p.pid != proc.pid and p.environ().get("COT_TEST_STACKS_DIR") == marker:
                    victims.append(p)
        if not victims:
            break
    proc.wait()


# CPU always, CUDA when the machine has it: device-placement bugs only show on a second device.
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


# One out-of-range value per checked CotConfig field (tests/test_config.py checks every field has one).
BAD_VALUES = [
    ("coupling", "sinkhorn"),
    ("solver", "heun"),
    ("num_inference_steps", 0),
    ("gamma", "large"),
    ("gamma", "-2"),
    ("gamma_ratio", 0.0),
    ("gamma_rule", "torchcfm"),
    ("coupler_block_scaling", "global"),
    ("coupling_pool", 0),
    ("num_clusters", -1),
    ("pca_components", 0),
    ("n_obs_steps", 0),
    ("horizon", 10),
    ("n_action_steps", 16),
    ("down_dims", (16, 30)),
    ("crop_shape", (0, 5)),
    ("vision_backbone", "vit_b_16"),
    ("ema_max_decay", 1.0),
    ("ema_min_decay", -0.1),
    ("ode_atol", 0.0),
    ("ode_rtol", float("nan")),
    ("ode_max_nfe", 0),
    ("time_scale", -1.0),
    ("optimizer_lr", 0.0),
    ("optimizer_betas", (0.9, 1.0)),
    ("scheduler_warmup_steps", -1),
    ("coupler_batch_size", 0),
    ("coupler_in_memory_max_mb", 0),
    ("kernel_size", 0),
    ("n_groups", 0),
    ("time_embed_dim", -4),
    ("spatial_softmax_num_keypoints", 0),
    ("drop_n_last_frames", -1),
    ("ema_power", 0.0),
    ("ema_inv_gamma", -1.0),
    ("optimizer_eps", 0.0),
    ("optimizer_weight_decay", -1e-6),
    ("optimizer_grad_clip_norm", float("inf")),
    ("adaflow_eta", 0.0),
    ("adaflow_hidden_dim", 0),
    ("objective", "consistency"),
    ("time_sampling", "logit_normal"),
    ("time_sampling", "zero"),  # only with coupling="teacher" (on random pairs it learns the mean)
    ("teacher_path", "some/teacher"),  # only with coupling="teacher"
    ("teacher_solver", "adaflow"),
    ("teacher_num_inference_steps", 0),
    ("teacher_state_noise", -0.1),
    ("teacher_state_noise", float("nan")),
    ("teacher_state_noise", 0.1),  # > 0 without coupling="teacher"
    ("meanflow_time_draw", "logit"),
    ("meanflow_end_mean", float("nan")),
    ("meanflow_end_std", 0.0),
    ("meanflow_whole_fraction", 0.5),  # with the default meanflow_equal_fraction 0.75
    ("shortcut_finest_steps", 96),
    ("shortcut_bootstrap_fraction", 1.0),
    ("shortcut_target", "target"),
    ("meanflow_equal_fraction", 1.5),
    ("meanflow_time_mean", float("nan")),
    ("meanflow_time_std", 0.0),
    ("meanflow_loss_power", -1.0),
    ("meanflow_loss_eps", 0.0),
    ("meanflow_loss_reduction", "total"),
]
