"""How well Real-Time Chunking's guidance reproduces the frozen prefix, per guidance weight and sampler.

For a checkpoint (or a randomly initialised tiny policy with ``--random``): sample a chunk from one
observation, take its actions from ``delay`` on as the previous chunk's left-over (what the robot still
has to execute), and sample the next chunk with new noise from the same observation, guided towards that
left-over. Reports the largest error on the ``delay`` frozen actions (normalised units) without guidance,
with LeRobot's weight (pi0's formula capped at ``max_guidance_weight``, 10 by default) and with this
policy's ``min(max_guidance_weight, 1 / (1 - t))``, at euler 1, midpoint 2 and euler 4 (``--samplers``),
over ``--trials`` noise draws. Above NFE = ``--max-guidance-weight`` the cap binds at the last
evaluations, which need a weight of NFE, and this policy's weight misses the prefix too.

    python benchmarks/rtc_guidance.py --checkpoint <maze checkpoint> --out benchmarks/results/rtc_rollout
    python benchmarks/rtc_guidance.py --random
    python benchmarks/rtc_guidance.py --random --samplers euler:10,euler:16,midpoint:12
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
from common import TINY_NET, write_json


def pi0_weight(t: float, max_guidance_weight: float) -> float:
    """LeRobot's RTCProcessor weight in our time (its tau is our t): ``c / r^2`` capped."""
    if t <= 0:
        return max_guidance_weight
    w = (1 - t) / t * ((1 - t) ** 2 + t**2) / (1 - t) ** 2
    return min(w, max_guidance_weight) if math.isfinite(w) else max_guidance_weight


def load_policy(args: argparse.Namespace):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    from lerobot_cot.policy.configuration_cot import CotConfig
    from lerobot_cot.policy.modeling_cot import CotPolicy

    if args.random:
        torch.manual_seed(0)
        cfg = CotConfig(
            input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,))},
            output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
            coupling="independent", use_ema=False, device="cpu", crop_shape=None, **TINY_NET,
        )  # fmt: skip
        policy = CotPolicy(cfg)
    else:
        policy = CotPolicy.from_pretrained(args.checkpoint)
    policy.config.rtc_config = RTCConfig(execution_horizon=args.execution_horizon,
                                         max_guidance_weight=args.max_guidance_weight)  # fmt: skip
    policy.init_rtc_processor()
    return policy.eval()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--random", action="store_true", help="a randomly initialised tiny policy instead")
    p.add_argument("--delay", type=int, default=3, help="frozen actions (RTC's inference_delay)")
    p.add_argument("--execution-horizon", type=int, default=10)
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--samplers", default="euler:1,midpoint:2,euler:4", help="solver:NFE, comma-separated")
    p.add_argument("--max-guidance-weight", type=float, default=10.0, help="RTC's cap (LeRobot's default 10)")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    if not (a.random or a.checkpoint):
        p.error("give --checkpoint or --random")
    import lerobot_cot.policy.rtc as rtc

    policy = load_policy(a)
    cfg = policy.config
    state = {"observation.state": torch.zeros(1, cfg.robot_state_feature.shape[0])}
    ours = rtc.guidance_weight
    rows = []
    samplers = [(name, int(n)) for name, n in (item.split(":") for item in a.samplers.split(","))]
    for solver, nfe in samplers:
        cfg.solver, cfg.num_inference_steps = solver, nfe
        errs = {"none": [], "lerobot": [], "ours": []}
        for trial in range(a.trials):
            g = torch.Generator().manual_seed(trial)
            shape = (1, cfg.horizon, cfg.action_feature.shape[0])
            policy.reset()
            previous = policy.predict_action_chunk(state, noise=torch.randn(shape, generator=g))
            prefix = previous[:, a.delay : a.delay + a.execution_horizon]
            noise = torch.randn(shape, generator=g)
            for name, weight in (("none", None), ("lerobot", pi0_weight), ("ours", ours)):
                rtc.guidance_weight = weight or ours
                chunk = policy.predict_action_chunk(
                    state, noise=noise, inference_delay=a.delay,
                    prev_chunk_left_over=None if weight is None else prefix,
                )  # fmt: skip
                errs[name].append(float((chunk[:, : a.delay] - prefix[:, : a.delay]).abs().max()))
        rtc.guidance_weight = ours
        row = {"solver": solver, "nfe": nfe, **{f"max_err_{k}": max(v) for k, v in errs.items()},
               **{f"mean_err_{k}": sum(v) / len(v) for k, v in errs.items()}}  # fmt: skip
        rows.append(row)
    cap = a.max_guidance_weight
    lines = [f"Frozen-prefix error (max |a - prefix| over the {a.delay} frozen actions, normalised; mean / max "
             f"over {a.trials} noise draws), execution_horizon {a.execution_horizon}, "
             f"{'random tiny policy' if a.random else 'checkpoint'}:", "",
             f"| sampler | no guidance | LeRobot's weight (pi0 formula, cap {cap:g}) | min({cap:g}, 1 / (1 - t)) |",
             "| --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['solver']} {r['nfe']} | " + " | ".join(
            f"{r[f'mean_err_{k}']:.2e} / {r[f'max_err_{k}']:.2e}" for k in ("none", "lerobot", "ours")) + " |")  # fmt: skip
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        stem = "rtc_guidance_random" if a.random else "rtc_guidance"
        write_json(a.out / f"{stem}.json", {"delay": a.delay, "trials": a.trials, "rows": rows}, indent=1)
        (a.out / f"{stem}.md").write_text(text)


if __name__ == "__main__":
    main()
