"""The paper's 2-D moons task in quick mode: COT must beat CFM and OT-CFM at one network evaluation.

This is the check that fails when COT's pairing ignores the condition (it then equals OT-CFM, which
sends half the noise to the wrong moon).
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import toy  # noqa: E402


def conditional_w2_nfe1(model, task, seed=0):
    g = torch.Generator().manual_seed(123 + seed)
    per = []
    for cv in task.eval_conditions():
        c = torch.full((600,), cv)
        x, nfe = toy.generate(model, task, c, "euler", 1, g)
        assert nfe == 1
        per.append(toy.w2sq(x, task.target(c, g)))
    return sum(per) / len(per)


def test_cot_beats_cfm_and_ot_cfm_at_nfe1_on_moons():
    torch.set_num_threads(1)
    task = toy.TASKS["moons"]
    w2 = {m: conditional_w2_nfe1(toy.train(task, m, seed=0, steps=400), task) for m in toy.METHODS}
    assert w2["COT-CFM"] < 0.7 * w2["CFM"], w2
    assert w2["COT-CFM"] < 0.5 * w2["OT-CFM"], w2


def test_single_cluster_cot_is_ot_cfm():
    """K = 1 reduces COT to OT-CFM: same seed, same training, identical weights."""
    task = toy.TASKS["moons"]
    torch.manual_seed(0)
    ot_model = toy.train(task, "OT-CFM", seed=1, steps=30)
    cot_model = toy.train(task, "COT-CFM", seed=1, steps=30, k=1)
    for p, q in zip(ot_model.parameters(), cot_model.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-6)
