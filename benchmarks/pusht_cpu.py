"""Push-T CPU benchmark: COT vs CFM (independent) vs OT-CFM vs LeRobot's Diffusion Policy.

Each method is trained with ``lerobot-train`` from its ``configs/pusht_keypoints_<method>.json`` (keypoint
observations: ``observation.environment_state`` + ``observation.state``, U-Net (64, 128, 256), batch 64,
the first 90 human demonstrations), through :mod:`lerobot_cot.data.fast_data` (the same trainer, sampler and
batches, served from memory instead of decoding images the policy never reads). Each checkpoint is then
swept with ``lerobot-cot-nfe-sweep`` on fixed seeds. Runs ``--parallel`` jobs at once, each with
``--threads`` torch threads.

    python benchmarks/pusht_cpu.py --steps 4000 --out benchmarks/results/pusht
    python benchmarks/pusht_cpu.py --k-sweep 8,16,32,64,128 --k-steps 2000 --methods '' --out ...
    python benchmarks/pusht_cpu.py --quick        # a test runs this: a few steps and episodes
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from common import ROOT, add_zarr_argument, repo_path, write_json

from lerobot_cot.eval.settings import load_results


def _env(threads: int) -> dict:
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    env.setdefault("MUJOCO_GL", "egl")
    return env


def _run(cmd: list[str], log: Path, threads: int, append: bool = False) -> float:
    """Run ``cmd`` with its output in ``log`` (``append``: after what is there, e.g. a resumed training)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "a" if append else "w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env(threads), cwd=ROOT).returncode
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({rc}); see {log}")
    return time.perf_counter() - t0


def logged_bar(log: Path) -> tuple[int, float] | None:
    """(steps, seconds) of the last finished tqdm training bar in a log, None if there is none."""
    import re

    if not log.is_file():
        return None
    found = re.findall(r"\| (\d+)/\1 \[(?:(\d+):)?(\d+):(\d+)<", log.read_text(errors="replace"))
    if not found:
        return None
    n, h, m, sec = found[-1]
    return int(n), int(h or 0) * 3600 + int(m) * 60 + int(sec)


def _logged_train_seconds(log: Path) -> float:
    """Training wall time from the tqdm bar of an earlier run's log (NaN if absent)."""
    bar = logged_bar(log)
    return float("nan") if bar is None else bar[1]


def train_job(name: str, method: str, a: argparse.Namespace, extra: list[str]) -> dict:
    steps = a.k_steps if name.startswith("cot_K") else a.steps
    out = a.work / "train" / name
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    if not ckpt.is_dir():
        if out.exists():
            raise FileExistsError(f"{out} exists without a finished checkpoint; remove it to retrain")
        cmd = [
            sys.executable, "-m", "lerobot_cot.data.fast_data",
            f"--config_path={ROOT / 'configs' / f'pusht_keypoints_{method}.json'}",
            f"--dataset.root={a.dataset_root}", f"--output_dir={out}", f"--steps={steps}",
            f"--save_freq={steps}", f"--log_freq={max(1, steps // 20)}",
        ] + extra
        seconds = _run(cmd, a.work / "logs" / f"train_{name}.log", a.threads)
    else:
        seconds = _logged_train_seconds(a.work / "logs" / f"train_{name}.log")
    return {"name": name, "method": method, "checkpoint": repo_path(ckpt), "train_s": seconds, "extra": extra}


def sweep_job(job: dict, grid: str | None, a: argparse.Namespace) -> dict:
    out = a.work / "sweep" / job["name"]
    done = out / "nfe_sweep.json"
    if done.is_file() and load_results(done)["checkpoints"][0]["path"] == job["checkpoint"]:
        job["sweep_s"] = float("nan")  # swept by an earlier run of this script
        job["sweep"] = load_results(done)["checkpoints"][0]
        return job
    cmd = [
        sys.executable, "-m", "lerobot_cot.eval.nfe_sweep", job["checkpoint"], f"--out={out}",
        f"--labels={job['name']}", f"--episodes={a.episodes}", f"--episodes-high-nfe={a.episodes_high_nfe}",
        f"--seed={a.eval_seed}", f"--batch-size={a.eval_batch}",
    ] + ([f"--grid={grid}"] if grid else []) + ([f"--episode-length={a.episode_length}"] if a.episode_length else [])
    job["sweep_s"] = _run(cmd, a.work / "logs" / f"sweep_{job['name']}.log", a.threads)
    job["sweep"] = load_results(out / "nfe_sweep.json")["checkpoints"][0]
    return job


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    add_zarr_argument(p)
    p.add_argument("--methods", default="cot,independent,ot,diffusion")
    p.add_argument("--seeds", default="1000", help="training seeds for cot and independent")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--k-sweep", default="", help="num_clusters values for a cot ablation (NFE 1 and 2)")
    p.add_argument("--k-steps", type=int, default=2000)
    p.add_argument("--episodes", type=int, default=100, help="episodes at NFE <= 2")
    p.add_argument("--episodes-high-nfe", type=int, default=50)
    p.add_argument("--episode-length", type=int, default=None, help="cap episode steps (quick mode)")
    p.add_argument("--eval-seed", type=int, default=100_000)
    p.add_argument("--eval-batch", type=int, default=50)
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--dataset-root", type=Path, default=ROOT / "outputs" / "datasets" / "pusht_cchi_90")
    p.add_argument("--work", type=Path, default=ROOT / "outputs" / "pusht_bench")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    if a.quick:
        a.steps, a.k_steps, a.episodes, a.episodes_high_nfe, a.eval_batch = 3, 3, 2, 2, 2
        a.episode_length = a.episode_length or 20
        a.k_sweep = a.k_sweep or "4"
    k_values = [int(k) for k in a.k_sweep.split(",") if k]

    if not (a.dataset_root / "meta" / "info.json").is_file():
        n = 3 if a.quick else 90
        print(f"converting the first {n} Push-T episodes to {a.dataset_root}", flush=True)
        _run([sys.executable, "-m", "lerobot_cot.data.pusht_convert", str(a.zarr), str(a.dataset_root),
              f"--episodes={n}", "--repo-id=local/pusht_cchi_90", "--no-images"], a.work / "logs" / "convert.log", 2)

    seeds = [int(s) for s in a.seeds.split(",")]
    jobs = []
    methods = [m for m in a.methods.split(",") if m]
    # the slowest trainer first, so the parallel lanes finish together
    methods.sort(key=lambda m: m != "diffusion")
    for m in methods:
        for s in (seeds if m in ("cot", "independent") else seeds[:1]):
            jobs.append((f"{m}_s{s}", m, [f"--seed={s}"]))
    for k in k_values:
        jobs.append((f"cot_K{k}", "cot", [f"--policy.num_clusters={k}", f"--seed={seeds[0]}"]))

    t0 = time.perf_counter()
    def train_and_sweep(job: tuple[str, str, list[str]]) -> dict:
        trained = train_job(job[0], job[1], a, job[2])
        print(f"trained {job[0]} in {trained['train_s']:.0f} s", flush=True)
        # extra seeds and the K sweep: the NFE 1 and 2 settings only (dopri5 alone costs ~15 min a sweep)
        extra_seed = not job[0].startswith("cot_K") and not job[0].endswith(f"_s{seeds[0]}")
        grid = "euler:1,midpoint:2" if job[0].startswith("cot_K") else ("euler:1,euler:2,midpoint:2" if extra_seed else None)
        swept = sweep_job(trained, grid, a)
        print(f"swept {job[0]} in {swept['sweep_s']:.0f} s", flush=True)
        return swept

    with ThreadPoolExecutor(a.parallel) as pool:
        swept = list(pool.map(train_and_sweep, jobs))
    total = time.perf_counter() - t0

    result = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.processor() or platform.platform()}",
        "torch_threads_per_job": a.threads,
        "parallel_jobs": a.parallel,
        "steps": a.steps,
        "k_steps": a.k_steps,
        # read from what ran: each checkpoint's train_config.json
        "batch_size": sorted({json.loads((ROOT / j["checkpoint"] / "train_config.json").read_text())["batch_size"]
                              for j in swept}),
        "episodes": [a.episodes, a.episodes_high_nfe],
        "eval_seed": a.eval_seed,
        "wall_s": total,
        "runs": swept,
    }
    print(json.dumps({j["name"]: [j["train_s"], j["sweep_s"]] for j in swept}))  # NaN: done by an earlier run
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        write_json(a.out / "pusht_cpu.json", result)
        from lerobot_cot.eval.nfe_sweep import write_report

        first = [j["sweep"] for j in swept if not j["name"].startswith("cot_K") and j["name"].endswith(f"_s{seeds[0]}")]
        if first:
            write_report(first, a.out)  # one line per method: its first seed, the full grid
        by_method: dict[str, list[dict]] = {}
        for j in swept:
            if not j["name"].startswith("cot_K"):
                by_method.setdefault(j["method"], []).append(j)
        multi = {m: js for m, js in by_method.items() if len(js) > 1}
        if multi:
            lines = ["| method | setting | " + " | ".join(f"seed {s}" for s in seeds) + " | mean over seeds |",
                     "| --- | --- | " + " | ".join("---:" for _ in seeds) + " | ---: |"]  # fmt: skip
            for m, js in multi.items():
                for solver, nfe in (("euler", 1), ("euler", 2), ("midpoint", 2)):
                    vals = []
                    for j in js:
                        r = [x for x in j["sweep"]["results"] if (x["solver"], x["nfe_setting"]) == (solver, nfe)]
                        vals.append(r[0] if r else None)
                    got = [v["avg_max_reward"] for v in vals if v]
                    cells = [f"{v['avg_max_reward']:.3f} ± {v['avg_max_reward_sem']:.3f}" if v else "–" for v in vals]
                    spread = f" ± {np.std(got, ddof=1) / np.sqrt(len(got)):.3f}" if len(got) > 1 else ""
                    lines.append(f"| {m} | {solver} {nfe} | " + " | ".join(cells) + f" | {np.mean(got):.3f}{spread} |")
            (a.out / "seeds.md").write_text("\n".join(lines) + "\n")
        k_runs = [j for j in swept if j["name"].startswith("cot_K")]
        if k_runs:
            lines = ["| num_clusters | NFE | avg max coverage | success rate |", "| ---: | --- | ---: | ---: |"]
            for j in k_runs:
                for r in j["sweep"]["results"]:
                    lines.append(
                        f"| {j['name'][5:]} | {r['solver']} {r['nfe_setting']} | {r['avg_max_reward']:.3f} ± "
                        f"{r['avg_max_reward_sem']:.3f} | {r['success_rate']:.2f} ± {r['success_rate_sem']:.2f} |"
                    )
            (a.out / "k_sweep.md").write_text("\n".join(lines) + "\n")
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
