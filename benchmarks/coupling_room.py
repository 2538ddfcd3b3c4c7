"""The room of the coupling on Push-T keypoint batches, without training: how much each setting's pairing
can straighten.

For each setting (K clusters, pool of P gradient batches, γ rule, coupler block scaling), fits the
condition coupler on the converted dataset exactly as ``lerobot-train`` does (cached), draws ``--batches``
random coupling problems of ``P x 64`` normalised training items (LeRobot's history / chunk windows,
served from memory by ``lerobot_cot.data.fast_data.InMemoryFrames``), pairs fresh noise with them by the
policy's own ``couple`` and reports: the distinct clusters per coupling problem, the cut in the mean
action pair cost ``||x0 - x1||^2`` against random pairing, and the fraction of pairs whose noise condition
is another cluster than its action's. ``ot`` (plain minibatch OT) bounds what any coupling can cut. For
a γ rule other than the paper's, each problem is also paired by the paper's rule from the same generator
state (same noise conditions ``c0``), and the share of problems where the two pairings are identical is
reported.

    python benchmarks/coupling_room.py --dataset-root <work>/datasets/pusht_cchi_90 --out benchmarks/results/pusht_converged
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from common import write_json

SETTINGS = (
    # (label, coupling, K, pool, gamma_rule, block scaling)
    ("OT-CFM (K = 1 bound)", "ot", 64, 1, "paper", "per_block"),
    ("COT K = 64 (default)", "cot", 64, 1, "paper", "per_block"),
    ("COT K = 16", "cot", 16, 1, "paper", "per_block"),
    ("COT K = 8", "cot", 8, 1, "paper", "per_block"),
    # 256 items per coupling problem: a pool of 4 batches of 64, or one batch of 256 (the same problem)
    ("COT K = 64, pool 4 / batch 256", "cot", 64, 4, "paper", "per_block"),
    ("COT K = 64, official γ", "cot", 64, 1, "official", "per_block"),
    ("COT K = 64, unscaled blocks", "cot", 64, 1, "paper", "none"),
    ("OT-CFM, pool 4 / batch 256", "ot", 64, 4, "paper", "per_block"),
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset-root", type=Path, required=True, help="a converted keypoint Push-T dataset")
    p.add_argument("--repo-id", default="local/pusht_cchi_90")
    p.add_argument("--batches", type=int, default=200)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    from lerobot.configs import FeatureType
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_cot.core.coupling import couple
    from lerobot_cot.data.fast_data import InMemoryFrames
    from lerobot_cot.policy.configuration_cot import CotConfig
    from lerobot_cot.policy.coupler_data import coupler_blocks, make_coupler, prepare_coupler
    from lerobot_cot.policy.processor_cot import make_cot_pre_post_processors

    meta = LeRobotDataset(a.repo_id, root=a.dataset_root, episodes=[0]).meta
    features = dataset_to_policy_features(meta.features)
    base = {"input_features": {k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
            "output_features": {k: f for k, f in features.items() if f.type is FeatureType.ACTION},
            "device": "cpu", "crop_shape": None}  # fmt: skip
    cfg0 = CotConfig(**base)
    ds = LeRobotDataset(a.repo_id, root=a.dataset_root, delta_timestamps=resolve_delta_timestamps(cfg0, meta))
    frames = InMemoryFrames(ds)
    pre, _ = make_cot_pre_post_processors(cfg0, meta.stats)
    rows = []
    for label, coupling, k, pool, rule, scaling in SETTINGS:
        cfg = CotConfig(**base, num_clusters=k, coupler_block_scaling=scaling, gamma_rule=rule)
        coupler = make_coupler(cfg)
        prepare_coupler(coupler, cfg, meta)
        g = torch.Generator().manual_seed(a.seed)
        clusters, cuts, cross, same = [], [], [], []
        n = a.batch_size * pool
        for _ in range(a.batches):
            idx = torch.randint(len(frames), (n,), generator=g).tolist()
            batch = pre(torch.utils.data.default_collate([frames[i] for i in idx]))
            x1 = batch["action"]
            x0 = torch.randn(x1.shape, generator=g)
            c1, ids = coupler(*coupler_blocks(batch, cfg))
            twin = torch.Generator().set_state(g.get_state())  # the same c0 draw, for the paper's rule
            result = couple(x0, x1, coupling, c1=c1 if coupling == "cot" else None, gamma_rule=rule, generator=g)
            if rule != "paper":  # does the rule change any pair?
                paper = couple(x0, x1, coupling, c1=c1, gamma_rule="paper", generator=twin)
                same.append(bool(torch.equal(paper.perm, result.perm)))
            clusters.append(torch.unique(ids).numel())
            cuts.append(1 - result.action_cost_after / result.action_cost_before)
            if result.c0 is not None:
                cross.append(float((result.c0 != c1).any(dim=1).float().mean()))
        rows.append({"setting": label, "coupling": coupling, "num_clusters": k, "problem_size": n,
                     "gamma_rule": rule, "block_scaling": scaling,
                     "distinct_clusters": float(np.mean(clusters)), "cost_cut": float(np.mean(cuts)),
                     "cross_cluster_pairs": float(np.mean(cross)) if cross else None,
                     "same_pairing_as_paper_rule": float(np.mean(same)) if same else None})  # fmt: skip
        r = rows[-1]
        print(f"{label}: {r['distinct_clusters']:.1f} clusters in {n}, cut {100 * r['cost_cut']:.1f}%, "
              f"cross {'–' if r['cross_cluster_pairs'] is None else f'{100 * r['cross_cluster_pairs']:.2f}%'}"
              + (f", same pairing as the paper rule in {100 * r['same_pairing_as_paper_rule']:.1f}% of problems"
                 if same else ""), flush=True)  # fmt: skip
    lines = ["| setting | items per coupling problem | distinct clusters | action pair cost cut vs random | "
             "pairs across clusters | problems paired as by the paper's γ rule |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for r in rows:
        cross_cell = "–" if r["cross_cluster_pairs"] is None else f"{100 * r['cross_cluster_pairs']:.2f}%"
        clusters_cell = "–" if r["coupling"] == "ot" else f"{r['distinct_clusters']:.1f}"
        share = r["same_pairing_as_paper_rule"]
        same_cell = "–" if share is None else f"{100 * share:.1f}%"
        lines.append(f"| {r['setting']} | {r['problem_size']} | {clusters_cell} | {100 * r['cost_cut']:.1f}% "
                     f"| {cross_cell} | {same_cell} |")  # fmt: skip
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        write_json(a.out / "coupling_room.json", {"batches": a.batches, "batch_size": a.batch_size, "rows": rows})
        (a.out / "coupling_room.md").write_text(text)


if __name__ == "__main__":
    main()
