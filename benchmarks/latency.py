"""Chunk latency: COT (euler NFE 1, midpoint NFE 2 and 4) against LeRobot's Diffusion Policy (DDPM 100
steps, DDIM 10 steps) with the SAME U-Net and image encoder sizes, and LeRobot's ACT (one transformer
pass per chunk: the reduced size of ``configs/pusht_keypoints_act.json`` and LeRobot's default size, both
with chunk 16 and one observation, as the Push-T runs), in one process, interleaved, after warm-up;
medians and ratios.

Observations are Push-T shaped: ``state`` (2) + ``environment_state`` (16) for the state-only case,
plus a 96x96 camera for the image case. Each measurement is one ``predict_action_chunk`` call (the
network work of producing a chunk; the robot's ``select_action`` calls it every ``n_action_steps``).
The image-encoder share is the time of the observation encoding alone over the chunk time.

Usage:
    python benchmarks/latency.py --quick                  # a test runs this: small U-Net, 1 repeat
    python benchmarks/latency.py --sizes small,paper --out benchmarks/results/latency
    python benchmarks/latency.py --sizes small --obs state --batches 1 --student-dims '32,64,128;16,32,64'
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from common import TINY_NET, save_report
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_cot.policy.configuration_cot import CotConfig
from lerobot_cot.policy.modeling_cot import CotPolicy

SIZES = {
    "small": {"down_dims": (64, 128, 256)},
    "paper": {"down_dims": (512, 1024, 2048)},
}
COT_SETTINGS = [("euler", 1), ("midpoint", 2), ("midpoint", 4)]
DP_SETTINGS = [("DDPM", 100), ("DDIM", 10)]
# ACT sizes (dim_model, dim_feedforward): configs/pusht_keypoints_act.json's and LeRobot's default; the
# layers stay LeRobot's (4 encoder, 1 decoder, a 4-layer VAE encoder that inference skips)
ACT_SIZES = {"act 128/512": (128, 512), "act default 512/3200": (512, 3200)}


def features(images: bool) -> tuple[dict, dict]:
    inputs = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(16,)),
    }
    if images:
        inputs["observation.image"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 96, 96))
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}


def make_cot(size: str, images: bool, solver: str, nfe: int, down_dims: tuple[int, ...] | None = None) -> CotPolicy:
    """A cot policy of ``size`` (``down_dims``: another U-Net width, a smaller student's)."""
    inputs, outputs = features(images)
    dims = SIZES[size] if down_dims is None else {**SIZES[size], "down_dims": down_dims}
    cfg = CotConfig(device="cpu", input_features=inputs, output_features=outputs, coupling="independent",
                    solver=solver, num_inference_steps=nfe, **dims)  # fmt: skip
    return CotPolicy(cfg).eval()


def make_dp(size: str, images: bool, scheduler: str, steps: int):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = features(images)
    # The same encoder as COT's defaults: random init, GroupNorm, crop 76, 32 keypoints; the same U-Net.
    cfg = DiffusionConfig(
        device="cpu", input_features=inputs, output_features=outputs, horizon=16, n_action_steps=8,
        pretrained_backbone_weights=None, use_group_norm=True, crop_shape=(76, 76),
        noise_scheduler_type=scheduler, num_inference_steps=steps,
        **{("diffusion_step_embed_dim" if k == "time_embed_dim" else k): v for k, v in SIZES[size].items()},
    )  # fmt: skip
    return DiffusionPolicy(cfg).eval()


def make_act(images: bool, dim_model: int, dim_feedforward: int, quick: bool = False):
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    inputs, outputs = features(images)
    small = {"n_heads": 2, "n_encoder_layers": 1, "n_vae_encoder_layers": 1} if quick else {}
    cfg = ACTConfig(device="cpu", input_features=inputs, output_features=outputs, chunk_size=16, n_action_steps=8,
                    dim_model=dim_model, dim_feedforward=dim_feedforward, pretrained_backbone_weights=None, **small)  # fmt: skip
    return ACTPolicy(cfg).eval()


def obs_batch(batch_size: int, images: bool) -> dict[str, torch.Tensor]:
    b = {"observation.state": torch.randn(batch_size, 2, 2),
         "observation.environment_state": torch.randn(batch_size, 2, 16)}  # fmt: skip
    if images:
        b["observation.image"] = torch.randn(batch_size, 2, 3, 96, 96)
    return b


@torch.no_grad()
def chunk_time(policy, batch: dict) -> float:
    policy.reset()
    t0 = time.perf_counter()
    policy.predict_action_chunk(dict(batch))
    return time.perf_counter() - t0


@torch.no_grad()
def encode_time(policy: CotPolicy, batch: dict) -> float:
    t0 = time.perf_counter()
    policy.inference_model.encode(policy._with_history(dict(batch)))
    return time.perf_counter() - t0


def measure(size: str, images: bool, batch_size: int, repeats: int, dp_repeats: int, act: bool = True,
            quick: bool = False, student_dims: tuple[tuple[int, ...], ...] = ()) -> dict:  # fmt: skip
    torch.manual_seed(0)
    contenders = {f"cot {s} NFE {n}": make_cot(size, images, s, n) for s, n in COT_SETTINGS}
    contenders.update({f"diffusion {s} {n} steps": make_dp(size, images, s, n) for s, n in DP_SETTINGS})
    if act:  # ACT's size is its own, not the U-Net's: timed with the small rows only, beside smaller students
        contenders.update({name: make_act(images, d, f, quick) for name, (d, f) in ACT_SIZES.items()})
        contenders.update({f"cot euler NFE 1, U-Net {d}": make_cot(size, images, "euler", 1, d) for d in student_dims})
    batch = obs_batch(batch_size, images)
    last = {k: v[:, -1] for k, v in batch.items()}  # ACT reads one observation (n_obs_steps = 1)

    def inputs(name: str) -> dict:
        return last if name.startswith("act") else batch

    for name, p in contenders.items():  # warm-up (DDPM-100 warms up on 2 of its steps: the same kernels)
        steps = getattr(getattr(p, "diffusion", None), "num_inference_steps", None)
        if steps is not None:
            p.diffusion.num_inference_steps = min(steps, 2)
        chunk_time(p, inputs(name))
        if steps is not None:
            p.diffusion.num_inference_steps = steps
    times: dict[str, list[float]] = {k: [] for k in contenders}
    enc: list[float] = []
    cot_ref = contenders["cot midpoint NFE 2"]
    for r in range(repeats):  # interleaved: every contender once per round
        for name, p in contenders.items():
            if name.startswith("diffusion DDPM") and r >= dp_repeats:
                continue
            times[name].append(chunk_time(p, inputs(name)))
        enc.append(encode_time(cot_ref, batch))
    med = {k: statistics.median(v) for k, v in times.items()}
    n_params = sum(p.numel() for p in cot_ref.model.parameters())
    return {
        "size": size, "images": images, "batch": batch_size, "params_cot": n_params,
        "params": {k: sum(q.numel() for q in p.parameters()) for k, p in contenders.items() if k.startswith("act")}
        | {k: sum(q.numel() for q in p.model.parameters()) for k, p in contenders.items() if "U-Net (" in k},
        "median_s": med, "n": {k: len(v) for k, v in times.items()},
        "encode_s": statistics.median(enc),
        "encoder_share_midpoint2": statistics.median(enc) / med["cot midpoint NFE 2"],
    }  # fmt: skip


def table(rows: list[dict]) -> str:
    out = ["| network | obs | batch | contender | median per chunk | DDPM 100 / this | DDIM 10 / this |",
           "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        ddpm, ddim = r["median_s"]["diffusion DDPM 100 steps"], r["median_s"]["diffusion DDIM 10 steps"]
        for name, t in r["median_s"].items():
            sizes = r.get("params", {})  # gpu_check's rows time no ACT or narrower student
            own = f", {sizes[name] / 1e6:.2f}M" if name in sizes else ""  # not the U-Net's size
            out.append(
                f"| {r['size']} ({r['params_cot'] / 1e6:.1f}M) | {'image+state' if r['images'] else 'state'} "
                f"| {r['batch']} | {name} (n={r['n'][name]}{own}) | {t * 1e3:.1f} ms | {ddpm / t:.1f}x | {ddim / t:.1f}x |"
            )
    out += ["", "| network | obs | batch | observation encoding | share of a midpoint NFE 2 chunk |",
            "| --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        out.append(f"| {r['size']} | {'image+state' if r['images'] else 'state'} | {r['batch']} "
                   f"| {r['encode_s'] * 1e3:.1f} ms | {100 * r['encoder_share_midpoint2']:.0f}% |")  # fmt: skip
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--sizes", default="small,paper")
    p.add_argument("--batches", default="1,32")
    p.add_argument("--obs", default="state,image")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--dp-repeats", type=int, default=3, help="repeats of the slow DDPM-100 contender")
    p.add_argument("--student-dims", default="",
                   help="U-Net widths of smaller students, timed at euler 1 beside ACT: '32,64,128;16,32,64'")
    p.add_argument("--cot-settings", default=",".join(f"{s}:{n}" for s, n in COT_SETTINGS),
                   help="cot's sampler settings (solver:NFE); midpoint:2, the encoder share's reference, is always timed")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    settings = [(s, int(n)) for s, n in (x.split(":") for x in a.cot_settings.split(",") if x)]
    COT_SETTINGS[:] = settings + ([("midpoint", 2)] if ("midpoint", 2) not in settings else [])
    student_dims = tuple(tuple(int(x) for x in d.split(",")) for d in a.student_dims.split(";") if d)
    if a.quick:
        SIZES["small"] = dict(TINY_NET)
        a.sizes, a.batches, a.obs, a.repeats, a.dp_repeats = "small", "1", "state", 1, 1
    rows = []
    for size in a.sizes.split(","):
        for obs in a.obs.split(","):
            if size == "paper" and obs == "state" and "image" in a.obs:
                continue  # the paper-sized network is timed on images + state only (its slowest case)
            for bs in (int(b) for b in a.batches.split(",")):
                dp_repeats = 1 if (size == "paper" and bs > 1) else a.dp_repeats
                rows.append(measure(size, obs == "image", bs, a.repeats, dp_repeats, size == "small", a.quick,
                                    student_dims if size == "small" else ()))  # fmt: skip
                print(json.dumps(rows[-1]), flush=True)
    save_report(rows, table(rows), a.out, "latency")


if __name__ == "__main__":
    main()
