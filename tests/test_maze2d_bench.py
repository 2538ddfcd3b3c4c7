"""benchmarks/maze2d.py's tables from recorded runs: means over seeds and differences paired by seed."""

import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import maze2d  # noqa: E402

DEMOS = {"route_counts": {"via A": 60, "via B": 40, "mixed": 0}, "route_entropy_bits": 0.97}


def _run(success: float, steps: float, a: int, b: int) -> dict:
    result = {"solver": "euler", "nfe_setting": 1, "success_rate": success, "steps_to_goal": steps,
              "route_counts": {"via A": a, "via B": b, "mixed": 10 - a - b}}  # fmt: skip
    for _, key, _ in maze2d.METRICS:
        result.setdefault(key, 0.0)
    return {"results": [result]}


def test_paired_differences_are_taken_seed_by_seed_on_each_demonstrated_route():
    # seed 2 is better for both methods; pairing removes it, so COT's +0.1 success shows with s.e. 0
    evals = {("independent", 1): _run(0.5, 400, 10, 0), ("independent", 2): _run(0.9, 300, 8, 2),
             ("cot", 1): _run(0.6, 410, 7, 3), ("cot", 2): _run(1.0, 290, 4, 5),
             ("ot", 1): _run(0.2, 500, 5, 5), ("ot", 3): _run(0.0, 0, 0, 0)}  # fmt: skip
    rows, table = maze2d.paired(evals, DEMOS)
    cot, ot = rows
    assert (cot["method"], cot["seeds"], ot["method"], ot["seeds"]) == ("cot", [1, 2], "ot", [1])  # seed 3 unpaired
    assert math.isclose(cot["success_rate"], 0.1) and math.isclose(cot["success_rate_sem_over_seeds"], 0.0, abs_tol=1e-12)
    assert math.isclose(cot["steps_to_goal"], 0.0)  # +10 and -10
    # route B: +0.3 on seed 1 and +0.3 on seed 2 (a fixed route, not each run's rarer one)
    assert all(math.isclose(x, y, abs_tol=1e-12) for x, y in zip(cot["route_shares"]["via B"], (0.3, 0.0), strict=True))
    assert math.isclose(cot["route_shares"]["via A"][0], -0.35)  # -0.3 and -0.4, the mixed 0.1 in seed 2
    assert list(cot["route_shares"]) == ["via A", "via B"]  # demonstrated routes only
    assert math.isclose(ot["route_shares"]["via B"][0], 0.5) and math.isnan(ot["route_shares"]["via B"][1])
    assert "| cot | euler 1 | 2 | +0.10 ± 0.00 |" in table


def test_act_and_diffusion_are_paired_with_cfms_first_setting_by_seed():
    # CFM has euler 1 and euler 5; ACT one setting, DP two: each of theirs against CFM's euler 1
    def cfm(success1, success5, a1):
        one, five = _run(success1, 400, a1, 10 - a1), _run(success5, 400, 5, 5)
        five["results"][0]["nfe_setting"] = 5
        return {"results": [one["results"][0], five["results"][0]]}

    def dp(s10, s100):
        r10, r100 = _run(s10, 300, 5, 5)["results"][0], _run(s100, 300, 5, 5)["results"][0]
        return {"results": [{**r10, "solver": "ddim", "nfe_setting": 10}, {**r100, "solver": "ddpm", "nfe_setting": 100}]}

    act = {"results": [{**_run(0.4, 300, 10, 0)["results"][0], "solver": "act"}]}
    evals = {("independent", 1): cfm(0.9, 0.1, 8), ("act", 1): act, ("diffusion", 1): dp(0.7, 1.0)}
    rows, table = maze2d.paired(evals, DEMOS)
    assert [(r["method"], r["setting"]) for r in rows] == [
        ("act", "act 1 − CFM euler 1"), ("diffusion", "ddim 10 − CFM euler 1"), ("diffusion", "ddpm 100 − CFM euler 1")
    ]
    assert math.isclose(rows[0]["success_rate"], 0.4 - 0.9) and math.isclose(rows[2]["success_rate"], 1.0 - 0.9)
    assert math.isclose(rows[0]["route_shares"]["via B"][0], 0.0 - 0.2)  # ACT on one route, CFM's euler 1 at 0.2
    assert "| act | act 1 − CFM euler 1 | 1 | -0.50 |" in table


def test_a_student_is_paired_with_cfms_one_step_and_with_its_teachers_setting():
    def cfm(success1, success5):
        one, five = _run(success1, 400, 5, 5)["results"][0], _run(success5, 400, 8, 2)["results"][0]
        return {"results": [one, {**five, "nfe_setting": 5}]}

    evals = {("independent", 1): cfm(0.7, 0.9), ("independent", 2): cfm(0.8, 1.0),
             ("student", 1): _run(0.85, 380, 8, 2), ("student", 2): _run(0.95, 380, 7, 3)}  # fmt: skip
    rows, table = maze2d.paired(evals, DEMOS)
    assert [(r["setting"], r["seeds"]) for r in rows] == [("euler 1", [1, 2]), ("euler 1 − CFM euler 5", [1, 2])]
    assert math.isclose(rows[0]["success_rate"], 0.15) and math.isclose(rows[1]["success_rate"], -0.05)
    assert math.isclose(rows[1]["route_shares"]["via B"][0], 0.05)  # 0.2 − 0.2 and 0.3 − 0.2
    assert "| student | euler 1 − CFM euler 5 | 2 | -0.05 ± 0.00 |" in table


def test_another_objectives_table_is_paired_with_the_flow_tables_cfm_runs_by_seed(tmp_path):
    import json

    # a MeanFlow table (its own "independent" is MeanFlow) against the CFM runs of the flow table beside it
    settings = {"maze": "medium", "start_cell": None, "steps": 6000, "objective": "meanflow", "episodes": 100,
                "rollouts": 100, "grid": "euler:1", "eval_seed": 0}  # fmt: skip
    flow = {**settings, "objective": "flow", "steps": 4000}
    path = tmp_path / "maze2d.json"
    path.write_text(json.dumps({**flow, "runs": {"independent_s1": _run(0.5, 400, 6, 4), "independent_s2": _run(0.7, 400, 9, 1),
                                                 "cot_s1": _run(0.0, 400, 0, 0)}}))  # fmt: skip
    base = maze2d.cfm_runs(path, settings)
    assert sorted(base) == [1, 2]  # CFM's runs only, by seed
    evals = {("independent", 1): _run(0.6, 400, 5, 5), ("independent", 2): _run(0.8, 400, 8, 2),
             ("student", 1): _run(0.9, 400, 7, 3)}  # fmt: skip
    rows, table = maze2d.paired(evals, DEMOS, "CFM", base)
    assert [(r["method"], r["seeds"], r["baseline"]) for r in rows] == [("independent", [1, 2], "CFM"), ("student", [1], "CFM")]
    assert math.isclose(rows[0]["success_rate"], 0.1) and math.isclose(rows[1]["success_rate"], 0.4)
    assert math.isclose(rows[1]["route_shares"]["via B"][0], 0.3 - 0.4)
    assert "| method − CFM |" in table and "| student | euler 1 | 1 | +0.40 |" in table
    # another maze or evaluation is refused, not paired
    path.write_text(json.dumps({**flow, "rollouts": 50, "runs": {"independent_s1": _run(0.5, 400, 6, 4)}}))
    with pytest.raises(SystemExit, match="not a flow maze2d.json"):
        maze2d.cfm_runs(path, settings)


def test_no_paired_block_without_cfm_runs():
    assert maze2d.paired({("cot", 1): _run(1.0, 300, 5, 5)}, DEMOS) == ([], "")


def test_route_shares_of_successful_rollouts_beside_those_of_all():
    # seed 1: 6 via A, 4 via B of which only 2 via A and 4 via B succeeded; seed 2 evaluated before the column
    one = _run(0.6, 300, 6, 4)
    one["results"][0][maze2d.WON] = {"via A": 2, "via B": 4, "mixed": 0}
    rows, table = maze2d.summarise({("cot", 1): one}, DEMOS)
    assert math.isclose(rows[0]["route_shares"]["via A"][0], 0.6)  # over all 10 rollouts
    assert math.isclose(rows[0]["successful_route_shares"]["via A"][0], 2 / 6)  # over the 6 that succeeded
    assert "| via A 0.60, via B 0.40 | via A 0.33, via B 0.67 | - |" in table  # no overshoot histogram: "-"
    one["results"][0][maze2d.UNSWUNG] = {"via A": 7, "via B": 3, "mixed": 0}
    mixed = _run(0.6, 300, 5, 3)  # 2 of 10 mixed, one of which only overshot
    mixed["results"][0][maze2d.UNSWUNG] = {"via A": 6, "via B": 3, "mixed": 1}
    rows, table = maze2d.summarise({("cot", 1): one, ("cot", 2): mixed}, DEMOS)
    assert all(math.isclose(x, y) for x, y in zip(rows[0]["mixed_without_overshoots"], (0.05, 0.05), strict=True))
    assert "| 0.05 ± 0.05 |" in table
    rows, table = maze2d.summarise({("cot", 1): one, ("cot", 2): _run(0.6, 300, 6, 4)}, DEMOS)
    assert "successful_route_shares" not in rows[0] and "| via A 0.60 ± 0.00, via B 0.40 ± 0.00 | - |" in table


def test_no_successful_rollout_has_no_share_of_successful_rollouts():
    # ACT's medium run: every rollout on one route, none reaching the goal; a split over no rollouts is
    # undefined, not "0.00 on every route"
    none = _run(0.0, float("nan"), 10, 0)
    none["results"][0][maze2d.WON] = {"via A": 0, "via B": 0, "mixed": 0}
    rows, table = maze2d.summarise({("act", 1): none}, DEMOS)
    assert math.isnan(rows[0]["successful_route_shares"]["via A"][0])
    assert "| via A 1.00 | - |" in table
    # beside a seed with successes the mean is over the seeds that have a split
    some = _run(0.5, 300, 6, 4)
    some["results"][0][maze2d.WON] = {"via A": 1, "via B": 4, "mixed": 0}
    rows, _ = maze2d.summarise({("act", 1): none, ("act", 2): some}, DEMOS)
    assert math.isclose(rows[0]["successful_route_shares"]["via A"][0], 0.2)


def test_recorded_runs_from_before_the_step_fix_count_one_more_step_once(tmp_path):
    import json

    old, new = _run(1.0, 399, 6, 4), _run(1.0, 401, 6, 4)
    new["results"][0][maze2d.WON] = {"via A": 6, "via B": 4, "mixed": 0}  # evaluated after the fix
    settings = {"maze": "medium", "steps": 4000}
    path = tmp_path / "maze2d.json"
    path.write_text(json.dumps({**settings, "runs": {"independent_s1": old, "cot_s1": new}}))
    runs = maze2d.recorded_runs(path, settings)
    assert runs[("independent", 1)]["results"][0]["steps_to_goal"] == 400  # 399 counted one short
    assert runs[("cot", 1)]["results"][0]["steps_to_goal"] == 401  # counted right: unchanged
    # written again (as the benchmark does) and read back: not corrected a second time
    path.write_text(json.dumps({**settings, "runs": {f"{m}_s{s}": e for (m, s), e in runs.items()}}))
    assert maze2d.recorded_runs(path, settings)[("independent", 1)]["results"][0]["steps_to_goal"] == 400


def test_runs_recorded_before_the_column_get_their_successful_split_from_their_labels(tmp_path):
    import json

    # 4 via A (0), 3 via B (1), 1 mixed (-2), 2 none (-1); successes: A, A, B, mixed
    labels = [0, 0, 0, 0, 1, 1, 1, -2, -1, -1]
    successes = [True, True, False, False, True, False, False, True, False, False]
    old = _run(0.4, 300, 4, 3)
    old["results"][0].update(route_labels=labels, successes=successes,
                             route_counts={"via A": 4, "via B": 3, "mixed": 1, "none": 2})  # fmt: skip
    settings = {"maze": "medium", "steps": 4000}
    path = tmp_path / "maze2d.json"
    path.write_text(json.dumps({**settings, "runs": {"independent_s1": old}}))
    result = maze2d.recorded_runs(path, settings)[("independent", 1)]["results"][0]
    assert result[maze2d.WON] == {"via A": 2, "via B": 1, "mixed": 1, "none": 0}
    assert math.isclose(result["successful_route_entropy_bits"], 0.9182958340544896)  # 2 : 1
    rows, table = maze2d.summarise({("independent", 1): {"results": [result]}}, DEMOS)
    assert "| via A 0.50, via B 0.25, mixed 0.25, none 0.00 |" in table  # of the 4 that succeeded
    # labels that do not give the recorded histogram back (another label order): no split is made up
    wrong = {**old["results"][0], "route_labels": [1, 1, 1, 1, 0, 0, 0, -2, -1, -1]}
    maze2d.split_successful(wrong)
    assert maze2d.WON not in wrong


def test_the_budget_table_gives_each_checkpoints_gain_since_the_last_and_the_rarer_routes_share():
    def at(success: float, a: int, b: int) -> dict:
        return {"results": [{**_run(success, 400, a, b)["results"][0], "solver": "ddim", "nfe_setting": 10}]}

    # out of order on purpose: the table sorts by seed, then step
    points = [(("diffusion", 1000), 4000, at(0.6, 6, 3)), (("diffusion", 1000), 2000, at(0.4, 8, 1)),
              (("diffusion", 2000), 2000, at(0.9, 5, 5))]  # fmt: skip
    rows, table = maze2d.budget_table(points, DEMOS)
    assert [(r["seed"], r["step"]) for r in rows] == [(1000, 2000), (1000, 4000), (2000, 2000)]
    assert rows[0]["gain"] is None and math.isclose(rows[1]["gain"], 0.2) and rows[2]["gain"] is None  # per seed
    assert math.isclose(rows[1]["second_route"], 0.3)  # via B, the demonstrations' rarer route (40 of 100)
    assert "second route: via B (demonstrations 0.40)" in table
    assert "| diffusion | 1000 | ddim 10 | 4000 | 0.60 | +0.20 | 0.30 |" in table
