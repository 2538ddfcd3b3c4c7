"""Where a one-step student loses to its teacher, on keypoint Push-T.

Two measurements, both on the same episodes or frames for student and teacher:

1. **Rollouts.** Each env seed's max coverage of the student's euler 1 beside its teacher's euler 4, read
   from their sweeps (``nfe_sweep.json``, whose rows hold ``per_episode_max_reward``): the paired mean
   difference, how many episodes each side loses by more than 0.1, and the teacher's coverage on the
   episodes the student loses.
2. **Regression error.** The student's one-step endpoint against the teacher's euler-4 endpoint from the
   same noise and observation (what the student is trained to output), mean squared error per action
   element in normalised units, on frames of the demonstrations it trained on (the first ``--train-episodes``)
   and of the demonstrations it never saw (the rest). Equal errors point to a map the student cannot fit;
   a larger error on unseen demonstrations points to overfitting.

    python benchmarks/student_gap.py --student <run>/checkpoints/last/pretrained_model \\
      --teacher <teacher run>/checkpoints/last/pretrained_model \\
      --student-sweep <sweep>/nfe_sweep.json --teacher-sweep <teacher sweep>/nfe_sweep.json --out <dir>
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ZARR as DEFAULT_ZARR  # noqa: E402
from common import hide_work, write_json  # noqa: E402

from lerobot_cot.eval.settings import sem  # noqa: E402

LOSS_MARGIN = 0.1  # an episode "lost" by one side: at least this much less max coverage than the other


def sweep_row(path: Path, solver: str, nfe: int) -> dict:
    """The row of ``solver`` at ``nfe`` in a sweep file (its first checkpoint)."""
    rows = json.loads(Path(path).read_text())["checkpoints"][0]["results"]
    for r in rows:
        if r["solver"] == solver and r["nfe_setting"] == nfe:
            if "per_episode_max_reward" not in r:
                raise ValueError(f"{path}: the {solver} {nfe} row has no per_episode_max_reward; sweep it again")
            return r
    raise ValueError(f"{path}: no {solver} {nfe} row (it has {[(r['solver'], r['nfe_setting']) for r in rows]})")


def start_seed_of(path: Path) -> int:
    """The first env seed of a sweep file's (first checkpoint's) rollouts."""
    return json.loads(Path(path).read_text())["checkpoints"][0]["start_seed"]


def paired_rollouts(student: dict, teacher: dict, start_seed: int) -> dict:
    """Paired per-episode comparison of two sweep rows over the same env seeds."""
    s = np.asarray(student["per_episode_max_reward"], dtype=np.float64)
    t = np.asarray(teacher["per_episode_max_reward"], dtype=np.float64)
    n = min(len(s), len(t))  # the same first n seeds
    s, t = s[:n], t[:n]
    d = s - t
    lost = np.flatnonzero(d < -LOSS_MARGIN)
    won = np.flatnonzero(d > LOSS_MARGIN)
    worst = np.argsort(d)[:5]
    return {
        "n_episodes": n, "start_seed": start_seed,
        "student_mean": float(s.mean()), "teacher_mean": float(t.mean()),
        "mean_difference": float(d.mean()), "mean_difference_sem": sem(d),
        "student_loses": len(lost), "student_wins": len(won),
        "lost_share_of_gap": float(d[lost].sum() / d.sum()) if d.sum() < 0 else float("nan"),
        "teacher_on_lost": float(t[lost].mean()) if len(lost) else float("nan"),
        "student_on_lost": float(s[lost].mean()) if len(lost) else float("nan"),
        "both_below_0.5": int(((s < 0.5) & (t < 0.5)).sum()),
        "worst": [{"seed": start_seed + int(i), "student": float(s[i]), "teacher": float(t[i])} for i in worst],
    }  # fmt: skip


def against_rollouts(student: dict, sweep: Path, setting: str, start_seed: int) -> dict:
    """The student's euler-1 row paired with another policy's ``setting`` (``solver:NFE``, e.g. Diffusion
    Policy's ``ddpm:100``) in its sweep on the same env seeds."""
    solver, nfe = setting.split(":")
    if start_seed_of(sweep) != start_seed:
        raise ValueError(f"{sweep} starts from other env seeds than the student's sweep; a paired comparison needs the same")
    other = sweep_row(sweep, solver, int(nfe))
    if len(other["per_episode_max_reward"]) != len(student["per_episode_max_reward"]):
        raise ValueError(f"{sweep}'s {setting} row has {len(other['per_episode_max_reward'])} episodes, the student's "
                         f"{len(student['per_episode_max_reward'])}; a paired comparison needs the same episodes")  # fmt: skip
    return {**paired_rollouts(student, other, start_seed), "setting": setting,
            "sweep": str(sweep)}  # fmt: skip


def demo_observations(
    zarr_path: Path, episodes: range, n_frames: int, n_obs_steps: int, seed: int
) -> tuple[dict, np.ndarray]:
    """Raw observations (``n_frames``, ``n_obs_steps``, ...) of frames drawn at random from ``episodes``,
    their history clamped to the episode's first frame (as LeRobot's loader pads it), and the frames'
    indices in the zarr."""
    import torch

    from lerobot_cot.data.pusht_convert import make_pusht_env, read_zarr, score_state

    root = read_zarr(zarr_path)
    ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    state = np.asarray(root["data/state"][:], dtype=np.float64)
    rng = np.random.default_rng(seed)
    pool = np.concatenate([np.arange(starts[e], ends[e]) for e in episodes])
    frames = np.sort(rng.choice(pool, size=min(n_frames, len(pool)), replace=False))
    ep_start = starts[np.searchsorted(ends, frames, side="right")]
    env = make_pusht_env()
    env.reset(seed=0)
    cache: dict[int, np.ndarray] = {}

    def env_state(i: int) -> np.ndarray:
        if i not in cache:
            cache[i] = score_state(env, state[i])[0]
        return cache[i]

    hist = np.stack([np.maximum(frames - k, ep_start) for k in range(n_obs_steps - 1, -1, -1)], axis=1)
    obs = {
        "observation.state": torch.tensor(state[hist][..., :2], dtype=torch.float32),
        "observation.environment_state": torch.tensor(
            np.stack([[env_state(int(i)) for i in row] for row in hist]), dtype=torch.float32
        ),
    }
    env.close()
    return obs, frames


def regression_errors(
    student_path: Path, teacher_path: Path, raw: dict, noises: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: the mean over ``noises`` noise draws of the student's euler-1 endpoint's squared error
    against the teacher's euler-4 endpoint, per action element, in the student's normalised units; over the
    whole chunk, and over the actions a rollout executes (``n_action_steps`` from the current step)."""
    import torch
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor.converters import batch_to_transition, transition_to_batch

    from lerobot_cot.core.teacher import teacher_endpoints
    from lerobot_cot.policy.modeling_cot import CotPolicy

    student = CotPolicy.from_pretrained(student_path).eval()
    teacher = CotPolicy.from_pretrained(teacher_path).eval()
    pre, _ = make_pre_post_processors(policy_cfg=student.config, pretrained_path=str(student_path))
    normalizer = next(s for s in pre.steps if type(s).__name__ == "NormalizerProcessorStep")
    # the student's normalised observations, which the teacher also sees in training (a step reads a transition)
    batch = transition_to_batch(normalizer(batch_to_transition(dict(raw))))
    if torch.equal(batch["observation.state"], raw["observation.state"]):
        raise RuntimeError("the normaliser left the observations as they were; the comparison would be meaningless")
    sm, tm, tcfg = student.inference_model, teacher.inference_model, teacher.config
    g = torch.Generator().manual_seed(seed)
    shape = (len(raw["observation.state"]), student.config.horizon, student.config.action_feature.shape[0])
    err = torch.zeros(shape[0], dtype=torch.float64)
    run = torch.zeros(shape[0], dtype=torch.float64)
    first = student.config.n_obs_steps - 1  # the chunk starts at the oldest observation
    executed = slice(first, first + student.config.n_action_steps)
    with torch.no_grad():
        s_cond, t_vel = sm.encode(batch), tm.sampling_velocity(tm.encode(batch))
        student.config.solver, student.config.num_inference_steps = "euler", 1
        for _ in range(noises):
            x0 = torch.randn(shape, generator=g)
            target, _ = teacher_endpoints(t_vel, x0, "euler", 4, tcfg.ode_atol, tcfg.ode_rtol, tcfg.ode_max_nfe,
                                          clip=tcfg.clip_actions)  # fmt: skip
            pred, _ = sm.sample(s_cond, noise=x0)
            sq = (pred.double() - target.double()).pow(2)
            err += sq.flatten(1).mean(1)
            run += sq[:, executed].flatten(1).mean(1)
    return (err / noises).numpy(), (run / noises).numpy()


def markdown(r: dict) -> str:
    p, e = r["rollouts"], r["regression"]
    out = [
        f"Student `{r['student']}`, teacher `{r['teacher']}`.", "",
        f"Rollouts, {p['n_episodes']} episodes from env seed {p['start_seed']} (student euler 1, teacher euler 4):", "",
        "| student | teacher | student − teacher (paired) | episodes the student loses by > 0.1 | ... wins by > 0.1 "
        "| teacher / student on the lost ones | both below 0.5 |",
        "| ---: | ---: | ---: | ---: | ---: | --- | ---: |",
        f"| {p['student_mean']:.3f} | {p['teacher_mean']:.3f} | {p['mean_difference']:+.3f} ± "
        f"{p['mean_difference_sem']:.3f} | {p['student_loses']} | {p['student_wins']} | "
        f"{p['teacher_on_lost']:.2f} / {p['student_on_lost']:.2f} | {p['both_below_0.5']} |", "",
        f"Regression error (student euler 1 against teacher euler 4, same noise; {e['noises']} noises per frame; "
        "mean squared error per normalised action element):", "",
        "| frames | n | whole chunk | ± s.e. | executed actions | ± s.e. | the teacher's own euler 1: chunk / executed |",
        "| --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]  # fmt: skip
    if "against" in r:
        q = r["against"]
        out[8:8] = [f"Against `{q['sweep']}` at {q['setting'].replace(':', ' ')}, the same episodes:", "",
                    "| student | other | student − other (paired) | episodes the student loses by > 0.1 | ... wins by > 0.1 |",
                    "| ---: | ---: | ---: | ---: | ---: |",
                    f"| {q['student_mean']:.3f} | {q['teacher_mean']:.3f} | {q['mean_difference']:+.3f} ± "
                    f"{q['mean_difference_sem']:.3f} | {q['student_loses']} | {q['student_wins']} |", ""]  # fmt: skip
    for name in ("train", "held_out"):
        x = e[name]
        out.append(f"| {x['label']} | {x['n']} | {x['mean']:.4f} | {x['sem']:.4f} | {x['executed_mean']:.4f} "
                   f"| {x['executed_sem']:.4f} | {x['teacher_euler1_mean']:.4f} / {x['teacher_euler1_executed_mean']:.4f} |")  # fmt: skip
    out += ["", f"Unseen / training demonstrations: {e['held_out']['mean'] / e['train']['mean']:.2f} (whole chunk), "
            f"{e['held_out']['executed_mean'] / e['train']['executed_mean']:.2f} (executed actions)."]  # fmt: skip
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--student", type=Path, required=True, help="the student's pretrained_model folder")
    p.add_argument("--teacher", type=Path, required=True, help="its teacher's pretrained_model folder")
    p.add_argument("--student-sweep", type=Path, required=True, help="the student's nfe_sweep.json")
    p.add_argument("--teacher-sweep", type=Path, required=True, help="the teacher's, on the same env seeds")
    p.add_argument("--zarr", type=Path, default=DEFAULT_ZARR)
    p.add_argument("--train-episodes", type=int, default=90, help="demonstrations the student trained on")
    p.add_argument("--frames", type=int, default=1000, help="frames drawn from each side")
    p.add_argument("--noises", type=int, default=4, help="noise draws per frame")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--work", type=Path, default=None, help="named <work> in the report (default: the runs' folder)")
    p.add_argument("--against", type=Path, default=None,
                   help="another policy's nfe_sweep.json on the same env seeds (e.g. Diffusion Policy's)")
    p.add_argument("--against-setting", default="ddpm:100", help="its row to pair with, solver:NFE")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    s_row, t_row = sweep_row(a.student_sweep, "euler", 1), sweep_row(a.teacher_sweep, "euler", 4)
    start = start_seed_of(a.student_sweep)
    if start_seed_of(a.teacher_sweep) != start:
        raise ValueError("the two sweeps start from different env seeds; a paired comparison needs the same")
    n_obs = json.loads((a.student / "config.json").read_text())["n_obs_steps"]
    from lerobot_cot.data.pusht_convert import read_zarr

    n_demos = len(read_zarr(a.zarr)["meta/episode_ends"])
    reg = {"noises": a.noises}
    for name, eps, label in (("train", range(a.train_episodes), f"training demonstrations (first {a.train_episodes})"),
                             ("held_out", range(a.train_episodes, n_demos), "unseen demonstrations (the rest)")):  # fmt: skip
        raw, _ = demo_observations(a.zarr, eps, a.frames, n_obs, a.seed)
        err, run = regression_errors(a.student, a.teacher, raw, a.noises, a.seed)
        ref, ref_run = regression_errors(a.teacher, a.teacher, raw, a.noises, a.seed)  # the scale: its own one step
        reg[name] = {"label": label, "n": len(err), "mean": float(err.mean()), "sem": sem(err),
                     "executed_mean": float(run.mean()), "executed_sem": sem(run),
                     "teacher_euler1_mean": float(ref.mean()), "teacher_euler1_executed_mean": float(ref_run.mean())}  # fmt: skip
        print(f"{label}: error {err.mean():.4f} ± {sem(err):.4f}, executed {run.mean():.4f} ({len(err)} frames)", flush=True)
    report = {"student": str(a.student), "teacher": str(a.teacher),
              "rollouts": paired_rollouts(s_row, t_row, start), "regression": reg}  # fmt: skip
    if a.against is not None:
        report["against"] = against_rollouts(s_row, a.against, a.against_setting, start)
    a.out.mkdir(parents=True, exist_ok=True)
    work = a.work or a.student.resolve().parents[4]  # <work>/train/<run>/checkpoints/last/pretrained_model
    write_json(a.out / "student_gap.json", report)  # strict JSON (a NaN is written as null)
    (a.out / "student_gap.json").write_text(hide_work((a.out / "student_gap.json").read_text(), work))
    (a.out / "student_gap.md").write_text(hide_work(markdown(report), work))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
