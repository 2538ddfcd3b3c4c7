"""benchmarks/adaflow.py: its step arithmetic, its row merge, and a quick run end to end on the maze."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import adaflow  # noqa: E402


def test_head_steps_end_every_block_on_a_checkpoint():
    # Push-T's 10,867 frames at batch 64: 20 epochs are 3,396 steps, 200 exactly ten times that
    assert adaflow.head_steps(20, 10867, 64, 20) == 3396
    assert adaflow.head_steps(200, 10867, 64, 20) == 33960
    assert adaflow.head_steps(200, 12951, 64, 20) == 10 * 4048
    assert adaflow.head_steps(3, 100, 64, 1) == 6  # each epoch rounded up on its own
    with pytest.raises(ValueError, match="whole number of 20-epoch blocks"):
        adaflow.head_steps(30, 10867, 64, 20)


def test_merge_rows_replaces_a_row_measured_again_and_keeps_the_rest():
    old = [{"task": "pusht", "run": "independent_s1000", "epochs": 20, "v": "old"},
           {"task": "pusht", "run": "independent_s3000", "epochs": 20, "v": "old"},
           {"task": "maze", "run": "independent_s1000", "epochs": 20, "v": "old"}]  # fmt: skip
    new = [{"task": "pusht", "run": "independent_s1000", "epochs": 20, "v": "new"},
           {"task": "pusht", "run": "independent_s1000", "epochs": 200, "v": "new"}]  # fmt: skip
    merged = adaflow.merge_rows(old, new)
    assert [(r["task"], r["run"], r["epochs"], r["v"]) for r in merged] == [
        ("maze", "independent_s1000", 20, "old"),
        ("pusht", "independent_s1000", 20, "new"),
        ("pusht", "independent_s3000", 20, "old"),
        ("pusht", "independent_s1000", 200, "new"),
    ]


def _run(*args: str) -> str:
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


@pytest.mark.slow
def test_quick_maze_head_is_evaluated_at_each_asked_epoch_and_reported(tmp_path):
    """A tiny maze CFM, its head trained 2 epochs and evaluated after 1 and 2: the epoch-1 checkpoint is
    the one at half the steps, a rerun trains and evaluates nothing, and the report keeps older rows."""
    work = tmp_path / "work"
    _run("benchmarks/maze.py", "--quick", "--train-only", "--methods=independent", f"--work={work / 'maze'}")
    ada = ["benchmarks/adaflow.py", "maze", "independent_s1000", "--work", str(work), "--epochs", "2",
           "--eval-epochs", "1,2", "--quick"]  # fmt: skip
    _run(*ada)
    done = work / "adaflow"
    rows = {e: json.loads((done / f"maze_independent_s1000_e{e}.json").read_text()) for e in (1, 2)}
    assert rows[2]["steps"] == 2 * rows[1]["steps"] > 0
    assert rows[1]["head_checkpoint"].endswith(f"{rows[1]['steps']:06d}/pretrained_model")
    assert rows[1]["head_checkpoint"].startswith("<work>/adaflow/maze_independent_s1000_e2/")
    for r in rows.values():
        (x,) = r["results"]
        assert x["solver"] == "adaflow" and 1.0 <= x["nfe_per_chunk"] <= 2.0 and x["n_rollouts"] == 2
        assert [(f["solver"], f["nfe_setting"]) for f in r["flow"]] == [("euler", 1), ("euler", 2)]
    logs = {p.name: p.stat().st_mtime for p in (work / "logs").iterdir()}
    _run(*ada)  # everything is on disk: nothing retrains or re-evaluates
    assert {p.name: p.stat().st_mtime for p in (work / "logs").iterdir()} == logs

    out = tmp_path / "out"
    out.mkdir()
    older = {**rows[1], "run": "independent_s2000", "measured": "2026-01-01"}
    (out / "adaflow.json").write_text(json.dumps({"runs": [older, {**rows[2], "measured": "2026-01-01"}]}))
    text = _run("benchmarks/adaflow.py", "--report", "--work", str(work), "--out", str(out))
    merged = json.loads((out / "adaflow.json").read_text())["runs"]
    assert sorted((r["run"], r["epochs"], r["measured"]) for r in merged) == [
        ("independent_s1000", 1, rows[1]["measured"]),
        ("independent_s1000", 2, rows[2]["measured"]),  # measured again: replaced
        ("independent_s2000", 1, "2026-01-01"),  # not measured again: kept
    ]
    assert "| maze | 1 | 2 |" in text and "| maze | 2 | 1 |" in text  # the per-epochs summary
