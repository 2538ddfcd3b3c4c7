"""Mean ± s.e. over training seeds of ``maze.py`` results (one ``maze_eval.json`` per training seed).

Groups every checkpoint of the given reports by (method label, env seed, setting) and writes, per env seed
and pooled over env seeds, success, steps to goal (successful rollouts), stalled steps and the share of
first chunks that pick a route, with the s.e. over training seeds (each seed's value is its mean over
its rollouts), and COT minus CFM per training seed where both were run.

    python benchmarks/maze_seeds.py benchmarks/results/maze_closed_loop/s{1000,2000,3000,4000,5000}{,_e7} \
        --out benchmarks/results/maze_closed_loop/summary
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from common import mean_sem, mean_sem_cell, repo_path, write_json

METRICS = [("success", "success_rate", "{:.2f}"), ("steps to goal", "steps_to_goal", "{:.1f}"),
           ("stalled steps", "stalled_steps", "{:.1f}"), ("first chunk picks a route", "first_chunk_routed", "{:.2f}")]  # fmt: skip


def collect(folders: list[Path]) -> dict:
    """{(label, env_seed, setting): {training_seed: result row}} from each folder's maze_eval.json + run.json."""
    out: dict = defaultdict(dict)
    for folder in folders:
        report = json.loads((folder / "maze_eval.json").read_text())
        run = json.loads((folder / "run.json").read_text())
        seed = int(run["command"].split("--seed ")[1].split()[0]) if "--seed " in run["command"] else 1000
        for ck in report["checkpoints"]:
            env_seed = int(ck.get("seed", 0))
            for r in ck["results"]:
                out[(ck["label"], env_seed, f"{r['solver']} {r['nfe_setting']}")][seed] = r
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", type=Path, help="maze.py --out folders (maze_eval.json + run.json)")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    groups = collect(a.folders)
    rows = []
    env_seeds = sorted({k[1] for k in groups})
    for scope in [*[(e,) for e in env_seeds], tuple(env_seeds)] if len(env_seeds) > 1 else [(env_seeds[0],)]:
        keys = sorted({(lab, st) for lab, e, st in groups if e in scope})
        for label, setting in keys:
            per_seed: dict[int, list[dict]] = defaultdict(list)
            for e in scope:
                for seed, r in groups.get((label, e, setting), {}).items():
                    per_seed[seed].append(r)
            row = {"method": label, "setting": setting, "env_seeds": list(scope), "training_seeds": sorted(per_seed)}
            for _, key, _ in METRICS:  # a training seed's value: its mean over the env seeds in scope
                row[key], row[f"{key}_sem"] = mean_sem([float(np.mean([r[key] for r in rs])) for rs in per_seed.values()])
            rows.append(row)
    lines = ["| env seeds | method | setting | training seeds | " + " | ".join(c for c, _, _ in METRICS) + " |",
             "| --- | --- | --- | ---: |" + " --- |" * len(METRICS)]  # fmt: skip
    for r in rows:
        cells = [mean_sem_cell(r[k], r[f"{k}_sem"], f) for _, k, f in METRICS]
        seeds = ", ".join(map(str, r["env_seeds"]))
        lines.append(f"| {seeds} | {r['method']} | {r['setting']} | {len(r['training_seeds'])} | " + " | ".join(cells) + " |")
    # COT - CFM per training seed (paired), pooled over env seeds
    diffs = []
    for (label, e, setting), by_seed in groups.items():
        if label != "cot":
            continue
        other = groups.get(("independent", e, setting), {})
        for seed in set(by_seed) & set(other):
            diffs.append((setting, e, seed, {k: by_seed[seed][k] - other[seed][k] for _, k, _ in METRICS}))
    paired = []
    for setting in sorted({d[0] for d in diffs}):
        by_seed: dict[int, list[dict]] = defaultdict(list)
        for s, _, seed, d in diffs:
            if s == setting:
                by_seed[seed].append(d)
        row = {"setting": setting, "training_seeds": sorted(by_seed)}
        for _, k, _ in METRICS:
            row[k], row[f"{k}_sem"] = mean_sem([float(np.mean([d[k] for d in ds])) for ds in by_seed.values()])
        paired.append(row)
    lines += ["", "COT − CFM, paired by training seed (pooled over the env seeds):", "",
              "| setting | training seeds | " + " | ".join(c for c, _, _ in METRICS) + " |",
              "| --- | ---: |" + " --- |" * len(METRICS)]  # fmt: skip
    for r in paired:
        cells = [mean_sem_cell(r[k], r[f"{k}_sem"], f, signed=True) for _, k, f in METRICS]
        lines.append(f"| {r['setting']} | {len(r['training_seeds'])} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "maze_seeds.md").write_text(text)
        write_json(a.out / "maze_seeds.json", {"folders": [repo_path(f) for f in a.folders], "rows": rows, "cot_minus_cfm": paired})


if __name__ == "__main__":
    main()
