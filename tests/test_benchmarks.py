"""The benchmark scripts' --quick modes run and report sane numbers (the full runs are in benchmarks/)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ZARR = ROOT.parent / "shared" / "data" / "pusht_cchi_v7_replay.zarr"
pytestmark = pytest.mark.slow  # each runs a benchmark script in a subprocess


def run(script, *args, timeout=600):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")], proc.stdout


def test_latency_quick():
    rows, out = run("latency.py", "--quick", "--student-dims", "8,16", "--cot-settings", "euler:1,euler:4,midpoint:4")
    (row,) = rows
    med = row["median_s"]  # midpoint 2 joins the asked settings: the encoder share is measured against it
    assert set(med) == {"cot euler NFE 1", "cot euler NFE 4", "cot midpoint NFE 4", "cot midpoint NFE 2", "diffusion DDPM 100 steps",
                        "diffusion DDIM 10 steps", "act 128/512", "act default 512/3200", "cot euler NFE 1, U-Net (8, 16)"}  # fmt: skip
    assert row["params"]["act default 512/3200"] > row["params"]["act 128/512"] > 0
    assert 0 < row["params"]["cot euler NFE 1, U-Net (8, 16)"] < row["params_cot"]  # the narrower student's own U-Net
    # timings are reported, never compared here (a busy machine reorders them): finite and positive
    assert all(math.isfinite(v) and v > 0 for v in med.values())
    assert "DDPM 100 / this" in out


def test_train_overhead_quick():
    rows, out = run("train_overhead.py", "--quick")
    (row,) = rows
    assert row["coupling"]["total_s"] > 0 and row["step_s"]["cot"] > 0
    assert math.isfinite(row["coupling_share_of_cot_step"]) and row["coupling_share_of_cot_step"] > 0
    assert "cot / independent" in out


def test_objective_cost_quick(tmp_path):
    _, out = run("objective_cost.py", "--quick", "--meanflow-teacher-nfe", "3", "--out", str(tmp_path))
    *per_objective, flops = json.loads((tmp_path / "objective_cost.json").read_text())
    assert [r["variant"] for r in per_objective] == ["flow", "shortcut", "meanflow", "flow, teacher euler 2",
                                                     "flow, teacher euler 4",
                                                     "meanflow regression, MeanFlow teacher euler 3"]  # fmt: skip
    # the teacher rows train on pairs the teacher integrated in as many evaluations as they ask for
    assert [(r["coupling"], r["teacher_nfe"]) for r in per_objective[2:]] == [("independent", 0), ("teacher", 2),
                                                                               ("teacher", 4), ("teacher", 3)]  # fmt: skip
    assert per_objective[-1]["objective"] == "meanflow"
    assert per_objective[0]["step_ratio"] == 1.0 and all(r["step_s"] > 0 for r in per_objective)
    assert all(r["saved_mib"] > 0 and r["chunk_latency_nfe1_s"] > 0 for r in per_objective)
    assert 0 < flops["step_embedding_mflop"] < flops["unet_call_mflop"]
    assert "step embedding" in out


@pytest.mark.skipif(not ZARR.exists(), reason="needs ../shared/data (the Push-T demonstrations)")
def test_coupler_fit_quick(tmp_path):
    rows, out = run("coupler_fit.py", "--quick", "--out", str(tmp_path))
    streaming, in_memory = rows
    assert streaming["mode"] == "streaming" and streaming["pca"] == "randomized"
    assert streaming["explained_variance_ratio"] == pytest.approx(
        in_memory["explained_variance_ratio"], rel=0.02
    )
    assert streaming["kmeans_inertia_per_sample"] == pytest.approx(
        in_memory["kmeans_inertia_per_sample"], rel=0.05
    )
    assert "Adjusted Rand index" in out


def test_compile_gain_quick(tmp_path):
    run("compile_gain.py", "--quick", "--out", str(tmp_path))
    (row,) = json.loads((tmp_path / "compile_gain.json").read_text())
    assert row["max_abs_diff"] < 1e-4  # compiled sampling computes the same chunk
    assert all(v > 0 for v in row["median_s"].values()) and set(row["median_s"]) == {"eager", "compiled"}


@pytest.mark.skipif(not ZARR.exists(), reason="needs ../shared/data (the Push-T demonstrations)")
def test_pusht_cpu_quick(tmp_path):
    out = tmp_path / "out"
    run(
        "pusht_cpu.py", "--quick", "--methods", "cot,diffusion", "--work", str(tmp_path / "work"),
        "--dataset-root", str(tmp_path / "ds"), "--out", str(out), timeout=900,
    )  # fmt: skip
    res = json.loads((out / "pusht_cpu.json").read_text())
    names = sorted(r["name"] for r in res["runs"])
    assert names == ["cot_K4", "cot_s1000", "diffusion_s1000"]
    for r in res["runs"]:
        assert r["sweep"]["results"] and all(0 <= x["avg_max_reward"] <= 1 for x in r["sweep"]["results"])
    assert "| diffusion_s1000 | diffusion | ddpm 100 | 100.0 |" in (out / "nfe_sweep.md").read_text()
    assert (out / "nfe_sweep.png").exists() and (out / "k_sweep.md").exists()


def test_maze_quick(tmp_path):
    out = tmp_path / "out"
    _, stdout = run("maze.py", "--quick", "--work", str(tmp_path / "work"), "--out", str(out), timeout=900)
    res = json.loads((out / "maze_eval.json").read_text())["checkpoints"]
    assert [(c["label"], c["coupling"]) for c in res] == [("cot", "cot"), ("independent", "independent")]
    for c in res:
        assert [r["nfe_setting"] for r in c["results"]] == [1, 2, 5]
        assert [r["nfe_per_chunk"] for r in c["results"]] == [1.0, 2.0, 5.0]
    assert "| independent | independent | euler 5 | 5.0 | 2 |" in stdout
    for f in ("maze_eval.png", "demos.png", "run.json"):
        assert (out / f).stat().st_size > 0
    assert not (out / "maze_paths.npz").exists()  # the paths stay in --work
    for f in ("maze_eval.json", "run.json"):  # the work folder is named, not its path
        assert str(tmp_path / "work") not in (out / f).read_text() and "<work>" in (out / f).read_text(), f


def test_maze_quick_baselines_train_on_the_env_state_copy_and_take_their_own_settings(tmp_path, monkeypatch, capsys):
    """--methods act,diffusion: LeRobot's ACT and Diffusion Policy on the same demonstrations with the
    state's env-state copy, each in its own settings; the flows' options are refused for them."""
    import numpy as np
    import pyarrow.parquet as pq

    out, work = tmp_path / "out", tmp_path / "work"
    run("maze.py", "--quick", "--methods", "act,diffusion", "--work", str(work), "--out", str(out), timeout=900)
    res = {c["label"]: c for c in json.loads((out / "maze_eval.json").read_text())["checkpoints"]}
    assert {k: [(r["solver"], r["nfe_setting"]) for r in c["results"]] for k, c in res.items()} == {
        "act": [("act", 1)], "diffusion": [("ddim", 10), ("ddpm", 100)]}
    plain, copy = (pq.read_table(sorted((work / d / "data").rglob("*.parquet"))[0]).to_pandas()
                   for d in ("demos", "demos_envstate"))  # fmt: skip
    assert "observation.environment_state" not in plain
    state = np.stack(copy["observation.state"])
    assert np.array_equal(np.stack(copy["observation.environment_state"]), state)
    assert np.array_equal(np.stack(plain["observation.state"]), state)  # the same episodes
    # the refusals come from the argument parser, before any work: checked in this process (no start-up cost)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import maze

    for bad, said in ((["--methods", "act", "--objective", "shortcut"], "flows' options"),
                      (["--methods", "diffusion", "--grid", "euler:1"], "--grid sets the flows'"),
                      (["--methods", "act", "--feature-names", "robot"], "observes no env state"),
                      (["--methods", "bogus"], "unknown ['bogus']")):  # fmt: skip
        monkeypatch.setattr(sys, "argv", ["maze.py", "--quick", "--work", str(work), "--out", str(out), *bad])
        with pytest.raises(SystemExit) as exit_:
            maze.main()
        assert exit_.value.code != 0 and said in capsys.readouterr().err


def test_import_time_quick(tmp_path):
    run("import_time.py", "--quick", "--out", str(tmp_path))
    rows = {r["variant"]: r for r in json.loads((tmp_path / "import_time.json").read_text())}
    assert set(rows) == {"lerobot (baseline)", "lerobot + plugin"}
    assert rows["lerobot + plugin"]["heavy_loaded"] == ""  # behaviour, not speed
    assert all(math.isfinite(r["median_s"]) and r["median_s"] > 0 for r in rows.values())


@pytest.mark.skipif(not ZARR.exists(), reason="needs ../shared/data (the Push-T demonstrations)")
def test_pusht_evidence_quick_trains_sweeps_and_skips_finished_work(tmp_path):
    args = ["pusht_evidence.py", "--quick", "--work", str(tmp_path / "work"), "--steps", "3",
            "--jobs", "independent:s1,cot:K4:s1,act:s1", "--extra", "cot:K4=--policy.num_clusters=4 --policy.optimizer_lr={seed}e-4",
            "--out", str(tmp_path / "out")]  # fmt: skip
    run(*args, timeout=900)
    runs = {r["name"]: r for r in json.loads((tmp_path / "out" / "runs.json").read_text())["runs"]}
    assert set(runs) == {"independent_s1", "cot_K4_s1", "act_s1"}
    # LeRobot's ACT through the same driver: one network call per chunk, counted; no flow objective
    act = runs.pop("act_s1")
    assert act["method"] == "act" and "objective" not in act and "--policy.dim_model=16" in act["extra"]
    (x,) = act["sweep"]["results"]
    assert (x["solver"], x["nfe_setting"], x["nfe_per_chunk"], x["unet_calls_per_chunk"]) == ("act", 1, 1.0, 1.0)
    assert {"--policy.num_clusters=4", "--policy.optimizer_lr=1e-4"} <= set(runs["cot_K4_s1"]["extra"])  # {seed} filled
    assert runs["cot_K4_s1"]["coupling_stats"]["clusters"] <= 4
    # the recorded command is the one that reproduces the job, and the verdict compares it with CFM
    assert runs["cot_K4_s1"]["command"] == ("python benchmarks/pusht_evidence.py --work <work> --steps 3 --jobs cot:K4:s1 "
                                            "--extra 'cot:K4=--policy.num_clusters=4 --policy.optimizer_lr={seed}e-4' --quick")
    verdict = (tmp_path / "out" / "verdict.md").read_text().splitlines()
    assert [line.split(" | ")[:4] for line in verdict[2:]] == [["| cot", "K4", "3", "1"]]
    for r in runs.values():
        assert [x["solver"] for x in r["sweep"]["results"]] == ["euler", "midpoint"]
        assert not r["checkpoint"].startswith("/") or "work" in r["checkpoint"]
    logs = {p.name: p.stat().st_mtime for p in (tmp_path / "work" / "logs").iterdir()}
    _, out = run(*args, timeout=900)  # everything is on disk: nothing retrains or re-sweeps
    assert {p.name: p.stat().st_mtime for p in (tmp_path / "work" / "logs").iterdir()} == logs
    assert "trained independent_s1 (3 steps)" in out
    # a baseline's row records its optimiser (LeRobot's ACT preset: AdamW lr 1e-5, no schedule); the held-out
    # sweep runs from its own env seeds, and every checkpoint's sweep reuses the run's own for the last one
    assert (act["policy_training_preset"], act["optimizer"], act["optimizer_lr"], act["scheduler"], act["kl_weight"]) == (
        True, "adamw", 1e-5, None, 10.0)
    run(*args[:-2], "--jobs", "act:s1", "--heldout-seed", "200000", "--every-checkpoint", "--out", str(tmp_path / "out"),
        timeout=900)  # fmt: skip
    act = next(r for r in json.loads((tmp_path / "out" / "runs.json").read_text())["runs"] if r["name"] == "act_s1")
    assert act["heldout_sweep"]["start_seed"] == 200000 and act["sweep"]["start_seed"] == 100000
    assert act["heldout_sweep"]["results"][0]["n_episodes"] == 2
    assert act["checkpoint_sweeps"] == {"3": act["sweep"]}
    # the held-out table: that run's figure on each range and their difference
    a, b = act["sweep"]["results"][0]["avg_max_reward"], act["heldout_sweep"]["results"][0]["avg_max_reward"]
    (row,) = (tmp_path / "out" / "heldout.md").read_text().splitlines()[2:]
    assert row.startswith("| act | – | 3 | act 1 | 1: ") and row.endswith(f"| {a:.3f} | {b:.3f} | {b - a:+.3f} |")


def test_rtc_guidance_random_reproduces_the_prefix(tmp_path):
    """The guidance check on a random tiny policy: the capped weight reproduces the frozen actions."""
    run("rtc_guidance.py", "--random", "--trials", "2", "--out", str(tmp_path))
    rows = {r["solver"] + str(r["nfe"]): r for r in json.loads((tmp_path / "rtc_guidance_random.json").read_text())["rows"]}
    assert set(rows) == {"euler1", "midpoint2", "euler4"}
    for r in rows.values():
        assert r["max_err_ours"] < 1e-5 < r["max_err_none"]


@pytest.mark.skipif(not ZARR.exists(), reason="needs ../shared/data (the Push-T demonstrations)")
def test_video_reading_quick(tmp_path):
    run("video_reading.py", "--quick", "--work", str(tmp_path / "work"), "--out", str(tmp_path / "out"))
    rows = json.loads((tmp_path / "out" / "video_reading.json").read_text())
    assert [(r["storage"], r["reading"]) for r in rows] == [("frames", "item"), ("video", "item"), ("video", "episode")]
    assert len({r["frames"] for r in rows}) == 1 and rows[0]["frames"] > 0
    assert all(r["identical_video_frames"] for r in rows)  # behaviour, not speed


def test_maze2d_quick_averages_over_seeds_and_reuses_finished_work(tmp_path):
    def args(seeds: str = "1,2", work: str = "w") -> list[str]:
        return ["maze2d.py", "--quick", "--methods", "independent", "--seeds", seeds, "--grid", "euler:1,euler:2",
                "--work", str(tmp_path / work), "--out", str(tmp_path / "out")]  # fmt: skip

    run(*args(), timeout=900)
    report = json.loads((tmp_path / "out" / "maze2d.json").read_text())
    assert [(r["method"], r["setting"], r["seeds"]) for r in report["rows"]] == [
        ("independent", "euler 1", 2), ("independent", "euler 2", 2)
    ]
    assert sorted(report["runs"]) == ["independent_s1", "independent_s2"]
    first = report["rows"][0]
    per_seed = [report["runs"][f"independent_s{s}"]["results"][0]["stalled_steps"] for s in (1, 2)]
    assert math.isclose(first["stalled_steps"], sum(per_seed) / 2)  # the mean over the training seeds
    assert sum(first["route_histogram"].values()) == 2 * 2  # two rollouts per seed, each classified
    assert math.isclose(sum(m for m, _ in first["route_shares"].values()), 1.0)  # each seed's shares sum to 1
    assert str(tmp_path / "w") not in (tmp_path / "out" / "maze2d.json").read_text()  # <work>, not the path
    stamp = {p: p.stat().st_mtime for p in (tmp_path / "w" / "train").rglob("model.safetensors")}
    run(*args(), timeout=900)  # everything is reused
    assert stamp and stamp == {p: p.stat().st_mtime for p in (tmp_path / "w" / "train").rglob("model.safetensors")}
    # a new machine: empty work folder, the committed report in --out. A call naming one seed keeps the other's
    # recorded run in the table, and its recorded runs are neither retrained nor evaluated again. The one-step
    # student (same call) trains its seed's CFM teacher there first, since the table records that run but this
    # work folder lacks its checkpoint, then regresses onto that teacher's euler 5
    run(*args(seeds="2", work="w2"), "--methods", "independent,student", timeout=900)
    assert sorted(x.name for x in (tmp_path / "w2" / "train").iterdir()) == [
        "medium_default_independent_s2_3", "medium_default_student_s2_3_teacher3"]
    assert [x.name for x in (tmp_path / "w2" / "eval").iterdir()] == ["medium_default_student_s2_3_teacher3_e0_2"]
    again = json.loads((tmp_path / "out" / "maze2d.json").read_text())
    assert again["rows"][:2] == report["rows"]
    assert {k: v for k, v in again["runs"].items() if k.startswith("independent")} == report["runs"]
    student = again["runs"]["student_s2"]
    assert student["student_steps"] == 3 and [(r["solver"], r["nfe_per_chunk"]) for r in student["results"]] == [("euler", 1.0)]
    config = json.loads((tmp_path / "w2" / "train" / "medium_default_student_s2_3_teacher3" / "checkpoints" / "last"
                         / "pretrained_model" / "config.json").read_text())  # fmt: skip
    teacher = tmp_path / "w2" / "train" / "medium_default_independent_s2_3" / "checkpoints" / "last" / "pretrained_model"
    assert (config["coupling"], config["teacher_path"], config["teacher_num_inference_steps"]) == ("teacher", str(teacher), 5)
    assert ("student", "euler 1", [2]) in [(p["method"], p["setting"], p["seeds"]) for p in again["minus_independent"]]
    # LeRobot's ACT and Diffusion Policy join the table: their own configs, demonstrations with the state's
    # env-state copy, their own settings (the network calls counted, not assumed), each paired with CFM's
    # first setting on the seed both have
    run(*args(seeds="1"), "--methods", "act,diffusion", timeout=900)
    report = json.loads((tmp_path / "out" / "maze2d.json").read_text())
    assert sorted(report["runs"]) == ["act_s1", "diffusion_s1", "independent_s1", "independent_s2", "student_s2"]
    assert [(r["method"], r["setting"], r["seeds"]) for r in report["rows"] if r["method"] in ("act", "diffusion")] == [
        ("act", "act 1", 1), ("diffusion", "ddim 10", 1), ("diffusion", "ddpm 100", 1)
    ]
    assert (tmp_path / "w" / "demos_medium_default_4_envstate").is_dir()
    for name, kind, calls in (("act_s1", "act", [1.0]), ("diffusion_s1", "diffusion", [10.0, 100.0])):
        run_ = report["runs"][name]
        assert run_["policy_type"] == kind and [r["nfe_per_chunk"] for r in run_["results"]] == calls
        assert all(len(r["route_labels"]) == 2 for r in run_["results"])
    assert [(p["method"], p["setting"], p["seeds"]) for p in report["minus_independent"] if p["method"] != "student"] == [
        ("act", "act 1 − CFM euler 1", [1]), ("diffusion", "ddim 10 − CFM euler 1", [1]),
        ("diffusion", "ddpm 100 − CFM euler 1", [1]),
    ]


def test_maze_seeds_means_over_training_seeds_and_pairs_cot_with_cfm(tmp_path):
    def result(steps, success):
        return {"solver": "euler", "nfe_setting": 1, "success_rate": success, "steps_to_goal": steps,
                "stalled_steps": steps / 10, "first_chunk_routed": 0.5}  # fmt: skip

    folders = []
    for seed, (cot, cfm) in {1000: (200.0, 240.0), 2000: (180.0, 190.0), 3000: (190.0, 230.0)}.items():
        f = tmp_path / f"s{seed}"
        f.mkdir()
        (f / "run.json").write_text(json.dumps({"command": f"benchmarks/maze.py --steps 2000 --seed {seed} --out x"}))
        ck = [{"label": "cot", "seed": 0, "results": [result(cot, 1.0)]},
              {"label": "independent", "seed": 0, "results": [result(cfm, 0.9)]}]  # fmt: skip
        (f / "maze_eval.json").write_text(json.dumps({"checkpoints": ck}))
        folders.append(str(f))
    run("maze_seeds.py", *folders, "--out", str(tmp_path / "out"))
    report = json.loads((tmp_path / "out" / "maze_seeds.json").read_text())
    cot = next(r for r in report["rows"] if r["method"] == "cot")
    assert cot["training_seeds"] == [1000, 2000, 3000] and math.isclose(cot["steps_to_goal"], 190.0)
    assert math.isclose(cot["steps_to_goal_sem"], 10.0 / math.sqrt(3))  # sd 10 over 3 seeds
    (paired,) = report["cot_minus_cfm"]
    assert math.isclose(paired["steps_to_goal"], -30.0)  # (-40, -10, -40) / 3
    assert math.isclose(paired["success_rate"], 0.1)


@pytest.mark.skipif(not ZARR.exists(), reason="needs ../shared/data (the Push-T demonstrations)")
def test_gpu_check_quick_runs_every_stage_and_reports_it(tmp_path):
    import os

    out = tmp_path / "out"
    proc = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--quick", "--out", str(out), "--work", str(tmp_path / "w")],
        capture_output=True, text=True, timeout=1200, cwd=ROOT, env={**os.environ, "PYTHON": sys.executable},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-5000:] + proc.stderr[-2000:]
    assert "gpu_check: all stages passed" in proc.stdout
    text = (out / "gpu_check.json").read_text()
    r = json.loads(text)
    assert r["failed"] is None and str(tmp_path) not in text  # <work>, not the machine's path
    assert r["device"]["name"] and r["device"]["torch"] and r["device"]["date_utc"] and r["device"]["mode"] == "quick"
    assert {k: s["status"] for k, s in r["stages"].items()} == dict.fromkeys(
        ["env", "a", "b", "d", "c0", "c1", "c2", "c3"], "ok"
    )
    for key, stage in r["stages"].items():  # a header per stage, and its time
        assert f"== [{key}]" in proc.stdout and stage["seconds"] >= 0
    assert r["tests"]["passed"] > 0 and r["tests"]["failed"] == 0
    amp = r["amp"]
    assert math.isfinite(amp["loss_fp32"]) and math.isfinite(amp["loss_amp"]) and amp["ok"]
    assert amp["loss_rel_diff"] <= amp["tolerance"] and amp["loss_fp32"] != amp["loss_amp"]  # autocast did act
    pusht = r["pusht"]
    assert pusht["steps"]["cot"] == pusht["steps"]["diffusion"] > 0 and pusht["steps_equal"]
    assert pusht["train"]["cot"]["stopped_by"] in ("budget", "step") and pusht["train"]["diffusion"]["stopped_by"] == "step"
    rows = {(x["policy"], x["setting"]): x for x in pusht["eval"]["rows"]}
    assert sorted(rows) == [("cot", "euler 1"), ("cot", "midpoint 2"), ("diffusion", "ddim 10")]
    assert [rows[k]["nfe_per_chunk"] for k in sorted(rows)] == [1.0, 2.0, 10.0]
    assert all(x["n_episodes"] == 2 and 0 <= x["avg_max_reward"] <= 1 for x in rows.values())
    (lat,) = r["latency"]
    assert set(lat["median_s"]) == {"cot euler NFE 1", "cot midpoint NFE 2", "cot midpoint NFE 4",
                                    "diffusion DDPM 100 steps", "diffusion DDIM 10 steps"}  # fmt: skip
    assert lat["batch"] == 1 and all(math.isfinite(v) and v > 0 for v in lat["median_s"].values())
    md = (out / "gpu_check.md").read_text()
    assert "| c3 | evaluate both in gym-pusht | ok |" in md and "DDIM 10 / this" in md
    assert (out / "gpu_check_log.txt").stat().st_size > 0


def test_meanflow_draws_quick_prints_each_draws_tails():
    _, out = run("meanflow_draws.py", "--quick")
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert len(rows) == 5
    tails = {r[0].lstrip("| "): (float(r[1]), float(r[2].rstrip(" |"))) for r in rows}
    py = next(v for k, v in tails.items() if k.startswith("py-meanflow"))
    assert 0.01 < py[0] < 0.03 and 0.2 < py[1] < 0.27
    whole = next(v for k, v in tails.items() if "whole" in k)
    assert whole[0] >= 0.1  # every whole-interval row has h = 1


def test_act_size_quick_counts_flops_side_by_side():
    _, out = run("act_size.py", "--quick", timeout=600)
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| ") and "---" not in line][1:]
    flops = {r[0].lstrip("| "): float(r[2]) for r in rows}
    assert set(flops) == {"cot U-Net (64, 128, 256)", "ACT 64/256, 2+2 layers", "ACT 64/256, 1+1 layers"}
    assert flops["ACT 64/256, 1+1 layers"] < flops["ACT 64/256, 2+2 layers"]  # fewer layers, fewer FLOPs
    assert flops["cot U-Net (64, 128, 256)"] > 1
    # a longer ACT chunk costs ACT more and leaves the U-Net's horizon alone
    _, out = run("act_size.py", "--quick", "--act-chunk", "100", timeout=600)
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| ") and "---" not in line][1:]
    long = {r[0].lstrip("| "): float(r[2]) for r in rows}
    assert long["cot U-Net (64, 128, 256)"] == flops["cot U-Net (64, 128, 256)"]
    assert long["ACT 64/256, 1+1 layers, chunk 100"] > 3 * flops["ACT 64/256, 1+1 layers"]


def test_act_search_gives_each_job_its_learning_rate_schedule_and_kl_weight(tmp_path):
    """act_search.sh's arguments to pusht_evidence.py (its Python replaced by one that prints them): every
    variant's AdamW lr, the cosine schedule from that peak down to 1% of it, the KL weight, and the stage-B
    variants' schedule length."""
    printer = tmp_path / "print_args"
    printer.write_text("#!/usr/bin/env python3\nimport json, sys\nprint(json.dumps(sys.argv[1:]))\n")
    printer.chmod(0o755)
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "act_search.sh"), "<work>", "act:lr1e-3kl1:s2000", "--steps", "7"],
                          capture_output=True, text=True, timeout=60, env={"PATH": "/usr/bin:/bin", "PYTHON": str(printer)})  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    args = json.loads(proc.stdout)
    assert args[:2] == ["benchmarks/pusht_evidence.py", "--work"] and args[args.index("--jobs") + 1] == "act:lr1e-3kl1:s2000"
    extras = dict(args[i + 1].split("=", 1) for i, a in enumerate(args) if a == "--extra")
    lrs = ("1e-4", "3e-4", "1e-3", "3e-3")
    budgets = (16000, 20000, 24000, 30000, 40000)
    assert set(extras) == ({f"act:lr{lr}{kl}" for lr in lrs for kl in ("", "kl1")}
                           | {f"act:lr{lr}d{n}" for lr in lrs for n in budgets})  # fmt: skip
    long = dict(f.removeprefix("--").split("=", 1) for f in extras["act:lr1e-3d24000"].split())
    assert (long["scheduler.num_decay_steps"], long["optimizer.lr"], long["policy.kl_weight"]) == ("24000", "1e-3", "10")
    assert "--scheduler.decay_lr=3e-5" in extras["act:lr3e-3"]  # 1% of its peak too
    flags = dict(f.removeprefix("--").split("=", 1) for f in extras["act:lr1e-3kl1"].split())
    assert flags["use_policy_training_preset"] == "false" and flags["optimizer.type"] == "adamw"
    assert (flags["optimizer.lr"], flags["scheduler.peak_lr"], flags["scheduler.decay_lr"]) == ("1e-3", "1e-3", "1e-5")
    assert (flags["optimizer.weight_decay"], flags["scheduler.type"], flags["policy.kl_weight"]) == ("1e-4", "cosine_decay_with_warmup", "1")
    assert flags["scheduler.num_decay_steps"] == "10000"
    assert "--policy.kl_weight=10" in extras["act:lr3e-4"] and "--scheduler.decay_lr=3e-6" in extras["act:lr3e-4"]
