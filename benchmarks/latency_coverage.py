"""Chunk latency against Push-T coverage: the picture a user chooses a policy and a sampler from.

Reads one ``latency.py`` run (``latency.json``: every contender timed side by side at batch 1) and the
recorded Push-T runs (``runs.json`` files of ``pusht_evidence.py``; a later file's run replaces an earlier
one of the same name) and writes one table and one plot: each method at each sampler setting, its median
chunk latency, that latency over ACT 128/512's, and its coverage (mean ± s.e. over training seeds) on the
env seeds from 100000, on which settings were chosen, and on the held-out ones from 200000.

    python benchmarks/latency_coverage.py --latency <latency run>/latency.json \\
      --runs benchmarks/results/pusht_converged/runs.json --runs benchmarks/results/heldout/runs.json --out <out>
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import mean_sem, write_json  # noqa: E402

ACT = "act 128/512"
# (row label, (method, variant, steps) of the runs, their sweep setting, the latency.py contender timed for it)
ROWS = [
    ("ACT 128/512, AdamW lr 1e-3, cosine", ("act", "lr1e-3", 10000), ("act", 1), ACT),
    ("ACT 128/512, AdamW lr 1e-3, cosine over 24,000 steps", ("act", "lr1e-3d24000", 24000), ("act", 1), ACT),
    ("CFM", ("independent", "", 6000), ("euler", 1), "cot euler NFE 1"),
    ("CFM", ("independent", "", 6000), ("midpoint", 2), "cot midpoint NFE 2"),
    ("CFM", ("independent", "", 6000), ("euler", 4), "cot euler NFE 4"),
    ("MeanFlow", ("independent", "meanflow", 6000), ("euler", 1), "cot euler NFE 1"),
    ("MeanFlow", ("independent", "meanflow", 6000), ("euler", 2), "cot euler NFE 2"),
    ("MeanFlow", ("independent", "meanflow", 6000), ("euler", 4), "cot euler NFE 4"),
    ("student of CFM, 1,000 steps", ("independent", "teacherzero1k", 1000), ("euler", 1), "cot euler NFE 1"),
    ("student of MeanFlow, 1,000 steps", ("independent", "mfteacherzero1k", 1000), ("euler", 1), "cot euler NFE 1"),
    ("student of MeanFlow, its euler-8 pairs, 1,000 steps", ("independent", "mfteacherzero1ke8", 1000), ("euler", 1),
     "cot euler NFE 1"),
    ("small student of MeanFlow, U-Net (16, 32, 64), lr 1e-4", ("independent", "mfsmall16", 3000), ("euler", 1),
     "cot euler NFE 1, U-Net (16, 32, 64)"),
    ("small student of MeanFlow, U-Net (16, 32, 64), lr 1e-3", ("independent", "mfsmall16lr1e-3", 3000),
     ("euler", 1), "cot euler NFE 1, U-Net (16, 32, 64)"),
    ("small student of MeanFlow, U-Net (48, 96), lr 1e-3", ("independent", "mfsmall48lr1e-3", 6000),
     ("euler", 1), "cot euler NFE 1, U-Net (48, 96)"),
    ("Diffusion Policy", ("diffusion", "envnorm", 6000), ("ddim", 10), "diffusion DDIM 10 steps"),
    ("Diffusion Policy", ("diffusion", "envnorm", 6000), ("ddpm", 100), "diffusion DDPM 100 steps"),
]  # fmt: skip


def load_runs(paths: list[Path]) -> list[dict]:
    """The runs of ``runs.json`` files, in order; see :func:`load_runs_from`."""
    return load_runs_from([r for p in paths for r in json.loads(Path(p).read_text())["runs"]])


def load_runs_from(runs: list[dict]) -> list[dict]:
    """One run per name: a later one replaces an earlier one."""
    return list({r["name"]: r for r in runs}.values())


def coverage(runs: list[dict], key: tuple[str, str, int], setting: tuple[str, int], sweep: str) -> dict | None:
    """Mean ± s.e. over the seeds of ``key``'s runs of ``setting`` in their ``sweep`` (None if none has it)."""
    vals, seeds = [], []
    for r in sorted(runs, key=lambda r: r["seed"]):
        if (r["method"], r["variant"], r["steps"]) != key or not r.get(sweep):
            continue
        x = {(y["solver"], y["nfe_setting"]): y for y in r[sweep]["results"]}.get(setting)
        if x:
            vals.append(x["avg_max_reward"])
            seeds.append(r["seed"])
    if not vals:
        return None
    m, s = mean_sem(vals)
    return {"mean": m, "sem": s, "seeds": seeds}


def build(latency_rows: list[dict], runs: list[dict]) -> list[dict]:
    (lat,) = [r for r in latency_rows if r["batch"] == 1 and not r["images"]]
    med = lat["median_s"]
    out = []
    for label, key, setting, contender in ROWS:
        out.append({
            "policy": label, "setting": f"{setting[0]} {setting[1]}" if setting[0] != "act" else "one pass",
            "network_calls": 1 if setting[0] == "act" else setting[1], "contender": contender,
            "latency_s": med.get(contender), "latency_over_act": med[contender] / med[ACT] if contender in med else None,
            "coverage_100000": coverage(runs, key, setting, "sweep"),
            "coverage_200000": coverage(runs, key, setting, "heldout_sweep"),
        })  # fmt: skip
    return out


def cell(c: dict | None) -> str:
    if c is None:
        return "–"
    err = f" ± {c['sem']:.3f}" if len(c["seeds"]) > 1 else ""
    return f"{c['mean']:.3f}{err} ({len(c['seeds'])})"


def table(rows: list[dict]) -> str:
    out = ["| policy | setting | network calls per chunk | chunk latency, batch 1 | × ACT 128/512 | coverage, env seeds "
           "100000… (seeds) | coverage, held out: 200000… (seeds) |",
           "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for r in rows:
        lat = f"{r['latency_s'] * 1e3:.1f} ms" if r["latency_s"] is not None else "–"
        ratio = f"{r['latency_over_act']:.2f}" if r["latency_over_act"] is not None else "–"
        out.append(f"| {r['policy']} | {r['setting']} | {r['network_calls']} | {lat} | {ratio} "
                   f"| {cell(r['coverage_100000'])} | {cell(r['coverage_200000'])} |")  # fmt: skip
    return "\n".join(out) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in rows:
        c = r["coverage_200000"] or r["coverage_100000"]
        if c is None or r["latency_s"] is None:
            continue
        held = r["coverage_200000"] is not None
        ax.errorbar(r["latency_s"] * 1e3, c["mean"], yerr=c["sem"] if len(c["seeds"]) > 1 else None,
                    fmt="o" if held else "s", mfc="C0" if held else "white", color="C0", capsize=3)  # fmt: skip
        ax.annotate(f"{r['policy'].split(',')[0]} {r['setting']}", (r["latency_s"] * 1e3, c["mean"]),
                    fontsize=7, xytext=(4, 2), textcoords="offset points")  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlabel("chunk latency at batch 1 (ms, log scale; one latency.py run)")
    ax.set_ylabel("Push-T average max coverage")
    ax.set_title("filled: held-out env seeds (200000...); open: 100000... only", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--latency", type=Path, required=True, help="latency.json of one latency.py run")
    p.add_argument("--runs", type=Path, action="append", required=True, help="runs.json (repeatable)")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    rows = build(json.loads(a.latency.read_text()), load_runs(a.runs))
    a.out.mkdir(parents=True, exist_ok=True)
    write_json(a.out / "latency_coverage.json", rows)
    (a.out / "latency_coverage.md").write_text(table(rows))
    plot(rows, a.out / "latency_coverage.png")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
