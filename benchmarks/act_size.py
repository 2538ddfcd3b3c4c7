"""Training cost of LeRobot's ACT against the CPU U-Net, on keypoint Push-T's or maze2d's features.

For the U-Net ``cot`` policy of ``configs/pusht_keypoints_cot.json`` (``--task maze2d``:
``configs/maze2d_cot.json``'s U-Net (64, 128), horizon 60, and ACT's chunk 60 with the state and its
env-state copy) and ACT at LeRobot's default size and at smaller sizes: parameters, floating-point operations of one training step (forward and backward, batch
64, counted by ``torch.utils.flop_counter``) and seconds per step, measured side by side in one process
(one torch thread). Chooses nothing by itself: the table says which ACT size matches the U-Net's FLOPs.

    python benchmarks/act_size.py --steps 5
    python benchmarks/act_size.py --task maze2d --steps 5
    python benchmarks/act_size.py --act-chunk 100 --steps 3   # the chunk ACT recommends with temporal ensembling
"""

import argparse
import time

import torch
from common import mean_sem
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from torch.utils.flop_counter import FlopCounterMode

from lerobot_cot.policy.configuration_cot import CotConfig
from lerobot_cot.policy.modeling_cot import CotPolicy

# task -> (state size, env-state size, chunk / horizon, the U-Net's down_dims)
TASKS = {"pusht": (2, 16, 16, (64, 128, 256)), "maze2d": (4, 4, 60, (64, 128))}
OUTPUTS = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}
# (name, dim_model, dim_feedforward, n_encoder_layers, n_vae_encoder_layers)
ACT_SIZES = [("default", 512, 3200, 4, 4), ("256/1024, 4+4 layers", 256, 1024, 4, 4),
             ("256/1024, 2+2 layers", 256, 1024, 2, 2), ("128/512, 4+4 layers", 128, 512, 4, 4),
             ("128/512, 2+2 layers", 128, 512, 2, 2), ("64/256, 2+2 layers", 64, 256, 2, 2),
             ("64/256, 1+1 layers", 64, 256, 1, 1)]  # fmt: skip


def inputs(task: str) -> dict[str, PolicyFeature]:
    state, env, _, _ = TASKS[task]
    return {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env,))}  # fmt: skip


def batch(policy_type: str, task: str, b: int = 64, chunk: int | None = None) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    obs = 2 if policy_type == "cot" else 1
    out = {k: torch.randn(b, obs, *f.shape, generator=g) for k, f in inputs(task).items()}
    if policy_type == "act":
        out = {k: v[:, 0] for k, v in out.items()}
    chunk = chunk or TASKS[task][2]
    out["action"] = torch.rand(b, chunk, 2, generator=g) * 2 - 1
    out["action_is_pad"] = torch.zeros(b, chunk, dtype=torch.bool)
    return out


def step_cost(policy: torch.nn.Module, data: dict, steps: int) -> tuple[float, list[float]]:
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
    policy.train()

    def one() -> None:
        loss, _ = policy.forward(data)
        loss.backward()
        opt.step()
        opt.zero_grad()

    with FlopCounterMode(display=False) as counter:
        one()
    seconds = []
    for _ in range(steps):
        t0 = time.perf_counter()
        one()
        seconds.append(time.perf_counter() - t0)
    return float(counter.get_total_flops()), seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=5, help="timed steps per model (after the counted one)")
    p.add_argument("--task", default="pusht", choices=sorted(TASKS), help="whose features, chunk and U-Net")
    p.add_argument("--act-chunk", type=int, default=None,
                   help="ACT's chunk (default: the task's); the U-Net keeps the task's horizon")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="one timed step, the two smallest ACT sizes (a test)")
    a = p.parse_args()
    if a.act_chunk is not None and a.act_chunk < 1:
        p.error("--act-chunk must be a positive number of actions")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    sizes = ACT_SIZES[-2:] if a.quick else ACT_SIZES
    steps = 1 if a.quick else a.steps
    _, _, chunk, dims = TASKS[a.task]
    act_chunk = a.act_chunk or chunk
    extra = {"horizon": chunk, "n_action_steps": 50, "drop_n_last_frames": 9} if a.task == "maze2d" else {}
    unet = CotPolicy(CotConfig(input_features=inputs(a.task), output_features=OUTPUTS, coupling="independent",
                               down_dims=dims, device="cpu", **extra))  # fmt: skip
    models = [(f"cot U-Net {dims}", unet, "cot")]
    for name, dim, ff, enc, vae in sizes:
        cfg = ACTConfig(input_features=inputs(a.task), output_features=OUTPUTS, chunk_size=act_chunk,
                        n_action_steps=min(8 if a.task == "pusht" else 50, act_chunk), dim_model=dim, dim_feedforward=ff,
                        n_encoder_layers=enc, n_vae_encoder_layers=vae, pretrained_backbone_weights=None, device="cpu")  # fmt: skip
        models.append((f"ACT {name}" + (f", chunk {act_chunk}" if act_chunk != chunk else ""), ACTPolicy(cfg), "act"))
    print(f"| model | parameters | training GFLOPs per step (batch 64) | seconds per step (mean ± s.e., {steps} steps) |")
    print("| --- | ---: | ---: | ---: |")
    for name, policy, kind in models:
        flops, seconds = step_cost(policy, batch(kind, a.task, chunk=act_chunk if kind == "act" else None), steps)
        m, s = mean_sem(seconds)
        n = sum(p.numel() for p in policy.parameters())
        print(f"| {name} | {n / 1e6:.2f} M | {flops / 1e9:.1f} | {m:.3f}" + (f" ± {s:.3f} |" if s == s else " |"), flush=True)


if __name__ == "__main__":
    main()
