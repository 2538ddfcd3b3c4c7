"""benchmarks/latency_coverage.py: each row's latency over ACT's from one run, and its coverage over seeds
on the tables' env seeds and, separately, on the held-out ones."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import latency_coverage as lc  # noqa: E402


def _run(name, method, variant, steps, seed, setting, a, b=None):
    res = lambda v: {"results": [{"solver": setting[0], "nfe_setting": setting[1], "avg_max_reward": v,  # noqa: E731
                                  "n_episodes": 100}]}
    return {"name": name, "method": method, "variant": variant, "steps": steps, "seed": seed, "sweep": res(a),
            **({"heldout_sweep": res(b)} if b is not None else {})}  # fmt: skip


def test_rows_pair_one_latency_run_with_coverage_over_seeds_on_each_range(tmp_path):
    lat = [{"batch": 1, "images": False, "median_s": {"act 128/512": 0.002, "cot euler NFE 1": 0.005}},
           {"batch": 32, "images": False, "median_s": {"act 128/512": 1.0, "cot euler NFE 1": 1.0}}]  # fmt: skip
    runs = [_run("act_lr1e-3_s1000", "act", "lr1e-3", 10000, 1000, ("act", 1), 0.7, 0.8),
            _run("independent_s1000", "independent", "", 6000, 1000, ("euler", 1), 0.70),
            _run("independent_s2000", "independent", "", 6000, 2000, ("euler", 1), 0.80, 0.6),
            _run("independent_s2000", "independent", "", 6000, 2000, ("euler", 1), 0.90, 0.5)]  # a later file's
    rows = {(r["policy"], r["setting"]): r for r in lc.build(lat, lc.load_runs_from(runs))}
    act, cfm = rows[("ACT 128/512, AdamW lr 1e-3, cosine", "one pass")], rows[("CFM", "euler 1")]
    assert act["latency_over_act"] == 1.0 and cfm["latency_over_act"] == pytest.approx(2.5)  # batch 1 only
    assert cfm["coverage_100000"]["seeds"] == [1000, 2000] and cfm["coverage_100000"]["mean"] == pytest.approx(0.8)
    assert cfm["coverage_200000"] == {"mean": 0.5, "sem": pytest.approx(float("nan"), nan_ok=True), "seeds": [2000]}
    assert rows[("CFM", "midpoint 2")]["latency_s"] is None  # not timed in this run
    text = lc.table(list(rows.values()))
    assert "| CFM | euler 1 | 1 | 5.0 ms | 2.50 | 0.800 ± 0.100 (2) | 0.500 (1) |" in text
    lc.plot(list(rows.values()), tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_heldout_table_joins_runs_files_and_pairs_each_checkpoint_across_ranges(tmp_path):
    import json

    import heldout_table

    a = [_run("act_lr1e-3_s1000", "act", "lr1e-3", 10000, 1000, ("act", 1), 0.70, 0.75),
         _run("independent_s1000", "independent", "", 6000, 1000, ("euler", 1), 0.80, 0.60)]  # fmt: skip
    b = [_run("independent_s1000", "independent", "", 6000, 1000, ("euler", 1), 0.90, 0.70),  # replaces a's
         _run("independent_s2000", "independent", "", 6000, 2000, ("euler", 1), 0.80, 0.80),
         _run("independent_s3000", "independent", "", 6000, 3000, ("euler", 1), 0.50)]  # no held-out sweep
    for name, runs in (("a.json", a), ("b.json", b)):
        (tmp_path / name).write_text(json.dumps({"runs": runs}))
    out = tmp_path / "t" / "heldout.md"
    assert heldout_table.main(["--runs", str(tmp_path / "a.json"), "--runs", str(tmp_path / "b.json"), "--out", str(out)]) == 0
    rows = [line for line in out.read_text().splitlines() if line.startswith("| act") or line.startswith("| independent")]
    assert rows[0].startswith("| act | lr1e-3 | 10000 | act 1 | 1000: 0.700 (100) → 0.750 (100) |")
    assert rows[1].startswith("| independent | – | 6000 | euler 1 | 1000: 0.900 (100) → 0.700 (100); 2000: 0.800")
    assert rows[1].endswith("| 0.850 | 0.750 | -0.100 ± 0.100 |") and len(rows) == 2
