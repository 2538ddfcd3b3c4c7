"""The paper's 2-D moons task in quick mode: COT must beat CFM and OT-CFM at one network evaluation.

This is the check that fails when COT's pairing ignores the condition (it then equals OT-CFM, which
sends half the noise to the wrong moon).
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import toy  # noqa: E402

pytestmark = pytest.mark.slow  # trains toy flows


def run_toy(*args: str) -> list[dict]:
    """``benchmarks/toy.py ARGS``: it must succeed; the json rows it printed (one per finished run)."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "toy.py"), *args],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]


def test_quick_mode_cot_beats_cfm_and_ot_cfm_at_nfe1_on_moons(tmp_path):
    """`benchmarks/toy.py --quick`: conditional W2^2 at euler NFE 1, with margins."""
    rows = run_toy("--quick", "--out", str(tmp_path))
    w2 = {r["method"]: r["metrics"]["euler1"]["conditional"] for r in rows}
    assert w2["COT-CFM"] < 0.7 * w2["CFM"], w2
    assert w2["COT-CFM"] < 0.5 * w2["OT-CFM"], w2
    assert (tmp_path / "table.md").exists()


def test_objectives_mode_resumes_and_reports(tmp_path):
    """`toy.py --objectives`: every coupling trains the objective, the table gets its rows, and a rerun
    trains nothing again (the runs are kept per run)."""
    args = ["--quick", "--steps", "30", "--objectives", "shortcut,meanflow@0.5", "--out", str(tmp_path)]
    rows = run_toy(*args)
    assert sorted((r["objective"], r["method"]) for r in rows) == sorted(
        (o, m) for o in ("shortcut", "meanflow@0.5") for m in toy.METHODS
    )
    assert all(math.isfinite(r["metrics"]["euler1"]["conditional"]) for r in rows)
    table = (tmp_path / "table.md").read_text()
    assert "| meanflow@0.5 | COT-CFM | 1 |" in table and "| shortcut | CFM | 1 |" in table
    assert not run_toy(*args)


def test_objective_labels_name_their_options_and_a_bad_one_is_one_line():
    assert toy.objective_options("regression") == ("flow", {"time_sampling": "zero"})
    assert toy.objective_options("meanflow@separate") == ("meanflow", toy.NAMED_DRAWS["separate"])
    assert toy.objective_options("meanflow@p0.5") == ("meanflow", {"loss_power": 0.5})
    assert toy.objective_options("meanflow@0.5") == ("meanflow", {"equal_fraction": 0.5})
    assert toy.objective_options("meanflow@zero") == ("meanflow", {"time_sampling": "zero"})
    with pytest.raises(SystemExit, match="meanflow@<option> takes a draw of"):
        toy.objective_options("meanflow@seperate")
    task = toy.TASKS["moons"]  # the regression label trains at t = 0 in the objectives mode too
    torch.manual_seed(0)
    plain = toy.train(task, "CFM", seed=1, steps=5)
    zero = toy.train(task, "CFM", seed=1, steps=5, options={"time_sampling": "zero"})
    assert any(not torch.equal(p, q) for p, q in zip(plain.parameters(), zero.parameters(), strict=True))


def test_single_cluster_cot_is_ot_cfm():
    """K = 1 reduces COT to OT-CFM: same seed, same training, identical weights."""
    task = toy.TASKS["moons"]
    torch.manual_seed(0)
    ot_model = toy.train(task, "OT-CFM", seed=1, steps=30)
    cot_model = toy.train(task, "COT-CFM", seed=1, steps=30, k=1)
    for p, q in zip(ot_model.parameters(), cot_model.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-6)


def test_regression_student_learns_the_teachers_one_step_map():
    """The one-step regression on a teacher's pairs: its single euler step lands on the teacher's dopri5
    endpoints, far closer than the teacher's own single step (which it starts from)."""
    task = toy.TASKS["moons"]
    torch.manual_seed(3)
    teacher = toy.train(task, "CFM", seed=3, steps=200)
    c, x0, x1, _ = toy.teacher_pool(task, teacher, seed=0, n=4096)

    def one_step_error(model):
        with torch.no_grad():
            return float((x0 + model(torch.zeros(len(c)), x0, c) - x1).pow(2).sum(1).mean())

    start = toy.train_student(task, teacher, (c, x0, x1), seed=0, steps=0, label="regression")
    for p, q in zip(start.parameters(), teacher.parameters(), strict=True):
        assert torch.equal(p, q)  # a flow student starts from the teacher's weights
    student = toy.train_student(task, teacher, (c, x0, x1), seed=0, steps=400, label="regression")
    assert one_step_error(student) < 0.3 * one_step_error(teacher)
    fresh = toy.train_student(task, teacher, (c, x0, x1), seed=0, steps=0, label="shortcut")
    assert fresh.second_time  # shortcut / MeanFlow students have a second time input: no weights to take


def test_students_mode_reports_each_teacher_and_resumes(tmp_path):
    """`toy.py --students`: a row per teacher x label (the teacher's own row too) and a rerun trains
    nothing again; a missing teacher is one line."""
    for method in toy.TEACHERS:
        torch.save(toy.MLP(2).state_dict(), tmp_path / f"model_moons_{method}.pt")
    args = ["--quick", "--steps", "20", "--students", "regression", "--out", str(tmp_path)]
    rows = run_toy(*args)
    assert sorted((r["method"], r["objective"]) for r in rows) == sorted(
        (f"teacher:{m}", label) for m in toy.TEACHERS for label in ("teacher", "regression")
    )
    assert all(r["pool_nfe"] > 1 for r in rows)  # dopri5 endpoints
    table = (tmp_path / "table.md").read_text()
    assert "| COT-CFM | regression | 1 |" in table and "| CFM | (the teacher itself) | 1 |" in table
    assert not run_toy(*args)  # a rerun trains nothing again
    (tmp_path / "model_moons_CFM.pt").unlink()
    with pytest.raises(SystemExit, match="no teacher .*model_moons_CFM.pt"):
        toy.load_teacher(tmp_path, "moons", "CFM")
