"""The paper's low-dimensional table: CFM vs OT-CFM vs COT-CFM on conditional moons and fork.

Exercises the math modules alone (couplings, flow objective, solvers, condition coupler); nothing
here touches LeRobot.

Tasks
- moons: source = ring of 8 Gaussians (radius 5, std sqrt(0.1)); target = two moons (scikit-learn's
  construction with noise 0.1, scaled by 3 and shifted by -1); the condition c in {0, 1} says which moon.
- fork (after AdaFlow): source N(0, 1) in 1-D; condition x ~ U[-2, 2]; y = 0 if x <= 0, y = +x or -x
  with equal probability if x > 0.

Model: MLP of 4 linear layers, 64 units, SELU, input concat(x_t, t, condition) (no embedding of t).
Adam lr 1e-3, batch 256, constant lr. COT: k-means on the condition (K = 2 by default), gamma auto.

Metric: squared 2-Wasserstein distance (exact OT with POT's emd2 on equal-size sample sets):
- conditional: per condition value (moons: c = 0, 1 with 1000 samples each; fork: 21 values of x on
  a grid over [-2, 2] with 500 samples each), then averaged over the condition values;
- pooled: all generated samples against all target samples, conditions dropped.
For euler NFE 1 and 2 and dopri5 (atol = rtol = 1e-5; its NFE is reported).

Usage:
    python benchmarks/toy.py --quick                 # seconds: a few hundred steps, 1 seed
    python benchmarks/toy.py --out benchmarks/results/toy   # the full run (50,000 steps, 3 seeds)
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import ot
import torch
from torch import Tensor, nn

from lerobot_cot.core.condition_coupler import ConditionCoupler, fit_coupler
from lerobot_cot.core.coupling import couple
from lerobot_cot.core.flow import flow_matching_loss, interpolate
from lerobot_cot.core.objectives import objective_loss, sampling_step
from lerobot_cot.core.objectives.meanflow import NAMED_DRAWS
from lerobot_cot.core.solvers import integrate
from lerobot_cot.core.teacher import teacher_endpoints

METHODS = {"CFM": "independent", "OT-CFM": "ot", "COT-CFM": "cot"}
SHORTCUT_FINEST = 128  # M: the finest shortcut step 1/M, as the policy's default
SOLVERS = [("euler", 1), ("euler", 2), ("dopri5", 0)]
PAPER = {  # W2^2, euler 1 / euler 2 / dopri5 (NFE)
    "moons": {"CFM": (1.490, 1.094, 0.335, 134), "OT-CFM": (0.777, 0.709, 0.683, 74),
              "COT-CFM": (0.345, 0.322, 0.253, 62)},
    "fork": {"CFM": (1.134, 0.575, 0.157, 74), "OT-CFM": (2.678, 0.992, 0.981, 62),
             "COT-CFM": (0.349, 0.125, 0.072, 74)},
}  # fmt: skip


# ---- tasks -----------------------------------------------------------------------------------------


def eight_gaussians(n: int, g: torch.Generator) -> Tensor:
    k = torch.randint(0, 8, (n,), generator=g).float()
    centres = 5.0 * torch.stack([torch.cos(k * math.pi / 4), torch.sin(k * math.pi / 4)], 1)
    return centres + math.sqrt(0.1) * torch.randn(n, 2, generator=g)


def moon(c: Tensor, g: torch.Generator) -> Tensor:
    """Samples of the moon each label of ``c`` (n,) names (scikit-learn's layout), scaled x3, shifted -1."""
    theta = math.pi * torch.rand(c.shape[0], generator=g)
    upper = torch.stack([torch.cos(theta), torch.sin(theta)], 1)
    lower = torch.stack([1 - torch.cos(theta), 0.5 - torch.sin(theta)], 1)
    x = torch.where(c[:, None] > 0.5, lower, upper) + 0.1 * torch.randn(c.shape[0], 2, generator=g)
    return 3 * x - 1


def fork_target(x: Tensor, g: torch.Generator) -> Tensor:
    sign = torch.where(torch.rand(x.shape[0], generator=g) < 0.5, -1.0, 1.0)
    return torch.where(x > 0, sign * x, torch.zeros_like(x))[:, None]


@dataclass
class Task:
    name: str
    dim: int

    def conditions(self, n: int, g: torch.Generator) -> Tensor:
        if self.name == "moons":
            return torch.randint(0, 2, (n,), generator=g).float()
        return 4 * torch.rand(n, generator=g) - 2

    def source(self, n: int, g: torch.Generator) -> Tensor:
        return eight_gaussians(n, g) if self.name == "moons" else torch.randn(n, 1, generator=g)

    def target(self, c: Tensor, g: torch.Generator) -> Tensor:
        return moon(c, g) if self.name == "moons" else fork_target(c, g)

    def eval_conditions(self) -> list[float]:
        return [0.0, 1.0] if self.name == "moons" else np.linspace(-2, 2, 21).tolist()

    def eval_samples(self) -> int:
        return 1000 if self.name == "moons" else 500


TASKS = {"moons": Task("moons", 2), "fork": Task("fork", 1)}


# ---- model and training ----------------------------------------------------------------------------


class MLP(nn.Module):
    """``second_time``: a third scalar input, the step length ``s`` of the shortcut / MeanFlow objectives."""

    def __init__(self, dim: int, width: int = 64, second_time: bool = False):
        super().__init__()
        self.second_time = second_time
        self.net = nn.Sequential(
            nn.Linear(dim + 2 + second_time, width), nn.SELU(),
            nn.Linear(width, width), nn.SELU(),
            nn.Linear(width, width), nn.SELU(),
            nn.Linear(width, dim),
        )  # fmt: skip

    def forward(self, t: Tensor, x: Tensor, c: Tensor, s: Tensor | None = None) -> Tensor:
        if self.second_time:
            return self.net(torch.cat([x, t[:, None], c[:, None], s[:, None]], 1))
        return self.net(torch.cat([x, t[:, None], c[:, None]], 1))


def make_coupler(task: Task, k: int, seed: int) -> ConditionCoupler:
    """k-means (K = k) on the scalar condition, fit once on 10,000 draws."""
    g = torch.Generator().manual_seed(10_000 + seed)
    c = task.conditions(10_000, g)[:, None]
    coupler = ConditionCoupler(0, [1], pca_components=1, num_clusters=k)
    fit_coupler(coupler, lambda: iter([(None, [c])]), 10_000, seed=seed, progress=False)
    return coupler


def train(
    task: Task, method: str, seed: int, steps: int, k: int = 2, batch: int = 256, gamma: float | str = "auto",
    objective: str = "flow", options: dict | None = None,
) -> MLP:
    """``objective`` != "flow" trains through core.objectives (its self-consistency targets, if any, from
    the current weights: the toy keeps no EMA), and so does "flow" with options (the regression's t = 0);
    "flow" without options is the original loop, step for step."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    g_pair = torch.Generator().manual_seed(seed + 1)  # own stream: every method sees the same data
    model = MLP(task.dim, second_time=objective != "flow")
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    coupler = make_coupler(task, k, seed) if METHODS[method] == "cot" else None
    for _ in range(steps):
        c = task.conditions(batch, g)
        x1 = task.target(c, g)
        x0 = task.source(batch, g)
        cond = coupler(None, [c[:, None]])[0] if coupler is not None else None
        x0 = couple(x0, x1, METHODS[method], c1=cond, gamma=gamma, generator=g_pair).x0
        if objective == "flow" and not options:
            t = torch.rand(batch, generator=g)
            loss = flow_matching_loss(model(t, interpolate(x0, x1, t), c), x0, x1)
        else:

            def f(x: Tensor, t: Tensor, s: Tensor, c: Tensor = c) -> Tensor:
                return model(t, x, c[: x.shape[0]], s)  # the batch's first rows (core.objectives' contract)

            loss = objective_loss(objective, f, x0, x1, generator=g, **(options or {})).losses.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model


# ---- evaluation ------------------------------------------------------------------------------------


def w2sq(a: Tensor, b: Tensor) -> float:
    """Exact squared 2-Wasserstein distance between two equal-size empirical measures (POT)."""
    a64, b64 = a.double().numpy(), b.double().numpy()
    n = a64.shape[0]
    w = np.full(n, 1.0 / n)
    return float(ot.emd2(w, w, ot.dist(a64, b64), numItermax=10_000_000))


@torch.no_grad()
def generate(
    model: MLP, task: Task, c: Tensor, solver: str, nfe: int, g: torch.Generator, objective: str = "flow"
) -> tuple[Tensor, int]:
    x0 = task.source(c.shape[0], g)
    s_value = sampling_step(objective, solver, max(nfe, 1), SHORTCUT_FINEST)
    s = None if s_value is None else torch.full((c.shape[0],), s_value)
    return integrate(lambda t, x: model(t, x, c, s), x0, solver=solver, num_inference_steps=max(nfe, 1))


def evaluate(model: MLP, task: Task, seed: int, objective: str = "flow") -> dict:
    out = {}
    for solver, nfe in SOLVERS:
        g = torch.Generator().manual_seed(20_000 + seed)
        per, gens, tgts, used = [], [], [], []
        for cv in task.eval_conditions():
            c = torch.full((task.eval_samples(),), cv)
            x, n_used = generate(model, task, c, solver, nfe, g, objective)
            y = task.target(c, g)
            per.append(w2sq(x, y))
            gens.append(x)
            tgts.append(y)
            used.append(n_used)
        key = f"{solver}{nfe}" if solver != "dopri5" else "dopri5"
        n = task.eval_samples()
        gi = torch.cat(gens)
        ti = torch.cat(tgts)
        # Pooled over conditions: a subsample of equal size keeps emd2's cost matrix small.
        sel = torch.randperm(gi.shape[0], generator=g)[: min(gi.shape[0], 2 * n)]
        out[key] = {"conditional": float(np.mean(per)), "pooled": w2sq(gi[sel], ti[sel]),
                    "nfe": float(np.mean(used))}  # fmt: skip
    return out


@torch.no_grad()
def trajectories(model: MLP, task: Task, c: Tensor, g: torch.Generator, n_steps: int = 50) -> Tensor:
    x = task.source(c.shape[0], g)
    path = [x]
    for i in range(n_steps):
        t = torch.full((x.shape[0],), i / n_steps)
        x = x + model(t, x, c) / n_steps
        path.append(x)
    return torch.stack(path)  # (steps + 1, n, dim)


# ---- runs ------------------------------------------------------------------------------------------


def run(
    task_name: str, method: str, seed: int, steps: int, k: int = 2, gamma: float | str = "auto",
    objective: str = "flow", options: dict | None = None,
) -> tuple[MLP, dict]:
    task = TASKS[task_name]
    t0 = time.perf_counter()
    model = train(task, method, seed, steps, k, gamma=gamma, objective=objective, options=options)
    res = evaluate(model, task, seed, objective)
    res["train_s"] = time.perf_counter() - t0
    return model, res


def summarise(results: list[dict]) -> dict:
    """Mean and sample standard deviation over seeds, per (task, method, K, steps[, objective], solver,
    metric); the objective is in the key only where it is not "flow" (the keys of the earlier results)."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        obj = r.get("objective", "flow")
        key = (r["task"], r["method"], r["k"], r["steps"]) + (() if obj == "flow" else (obj,))
        groups.setdefault(key, []).append(r["metrics"])
    out = {}
    for key, ms in groups.items():
        agg = {}
        for s in ms[0]:
            if s == "train_s":
                continue
            agg[s] = {
                m: (float(np.mean([x[s][m] for x in ms])), float(np.std([x[s][m] for x in ms], ddof=1))
                    if len(ms) > 1 else 0.0)
                for m in ms[0][s]
            }  # fmt: skip
        out["/".join(map(str, key))] = {"seeds": len(ms), **agg}
    return out


def table(summary: dict, task: str, metric: str, steps: int, k_default: int = 2) -> str:
    rows = ["| method | euler NFE 1 | euler NFE 2 | dopri5 (NFE) | paper: euler 1 / euler 2 / dopri5 (NFE) |",
            "| --- | --- | --- | --- | --- |"]  # fmt: skip
    for method in METHODS:
        s = summary.get(f"{task}/{method}/{k_default if method == 'COT-CFM' else 0}/{steps}")
        if s is None:
            continue

        def cell(key: str, s=s) -> str:
            mean, sd = s[key][metric]
            return f"{mean:.3f} ± {sd:.3f}"

        p = PAPER[task][method]
        rows.append(
            f"| {method} | {cell('euler1')} | {cell('euler2')} | {cell('dopri5')} ({s['dopri5']['nfe'][0]:.0f}) "
            f"| {p[0]:.3f} / {p[1]:.3f} / {p[2]:.3f} ({p[3]}) |"
        )
    return "\n".join(rows)


def k_table(summary: dict, task: str, ks: list[int], steps: int) -> str:
    rows = ["| K | euler NFE 1 | euler NFE 2 | dopri5 |", "| --- | --- | --- | --- |"]
    labels = sorted({key.split("/")[1] for key in summary if key.startswith(f"{task}/COT-CFM")})
    for name, key in [("CFM", f"{task}/CFM/0/{steps}"), ("OT-CFM", f"{task}/OT-CFM/0/{steps}")] + [
        (f"{label.replace('COT-CFM', 'COT')} K={k}", f"{task}/{label}/{k}/{steps}")
        for label in labels
        for k in ks
    ]:
        s = summary.get(key)
        if s is None:
            continue
        rows.append(f"| {name} | " + " | ".join(
            f"{s[x]['conditional'][0]:.3f} ± {s[x]['conditional'][1]:.3f}" for x in ("euler1", "euler2", "dopri5")
        ) + " |")  # fmt: skip
    return "\n".join(rows)


def objective_table(summary: dict, task: str, steps: int, objectives: list[str]) -> str:
    """Conditional W2^2 per objective x coupling at euler 1 / euler 2 (and dopri5), mean ± sd over seeds."""
    rows = ["| objective | coupling | seeds | euler NFE 1 | euler NFE 2 | dopri5 (NFE) |",
            "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for obj in dict.fromkeys(["flow", *objectives]):
        for method in METHODS:
            k = 2 if method == "COT-CFM" else 0
            s = summary.get(f"{task}/{method}/{k}/{steps}" + ("" if obj == "flow" else f"/{obj}"))
            if s is None:
                continue
            cells = [f"{s[x]['conditional'][0]:.3f} ± {s[x]['conditional'][1]:.3f}" for x in ("euler1", "euler2")]
            d = s["dopri5"]["conditional"]
            rows.append(f"| {obj} | {method} | {s['seeds']} | {' | '.join(cells)} | {d[0]:.3f} ± {d[1]:.3f} "
                        f"({s['dopri5']['nfe'][0]:.0f}) |")  # fmt: skip
    return "\n".join(rows)


def plot(models: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 8))
    g = torch.Generator().manual_seed(0)
    for col, method in enumerate(METHODS):
        for row, task_name in enumerate(("moons", "fork")):
            ax = axes[row, col]
            task = TASKS[task_name]
            model = models.get((task_name, method))
            if model is None:
                ax.axis("off")
                continue
            if task_name == "moons":
                for cv, colour in ((0.0, "tab:blue"), (1.0, "tab:orange")):
                    c = torch.full((300,), cv)
                    path = trajectories(model, task, c[:60], g)
                    ax.plot(path[:, :, 0].numpy(), path[:, :, 1].numpy(), color=colour, alpha=0.15, lw=0.7)
                    x, _ = generate(model, task, c, "euler", 1, g)
                    ax.scatter(x[:, 0], x[:, 1], s=3, color=colour, label=f"NFE 1, c={int(cv)}")
                ax.set_title(f"moons: {method}")
            else:
                xs = torch.linspace(-2, 2, 400)
                y, _ = generate(model, task, xs, "euler", 1, g)
                path = trajectories(model, task, xs[::8], g)
                ts = torch.linspace(0, 1, path.shape[0])
                for j in range(path.shape[1]):
                    ax.plot(
                        xs[::8][j].item() + 0.15 * ts.numpy(),
                        path[:, j, 0].numpy(),
                        color="grey",
                        alpha=0.3,
                        lw=0.6,
                    )
                ax.scatter(xs, y[:, 0], s=3, color="tab:red", label="NFE 1 samples")
                ax.plot(xs, torch.where(xs > 0, xs, 0), "k--", lw=0.8)
                ax.plot(xs, torch.where(xs > 0, -xs, 0), "k--", lw=0.8)
                ax.set_title(f"fork: {method} (x vs y; grey = flow paths)")
            ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def report(out: Path) -> str:
    """Merge every ``results_<task>.json`` under ``out`` into ``table.md`` and ``toy.png``."""
    results, steps, ks, objectives, students, pools = [], {}, {}, {}, {}, {}
    for f in sorted(out.glob("results_*.json")):  # a task may have a main file and a sweep-only file
        d = json.loads(f.read_text())
        results += d["runs"]
        if d.get("students"):  # students of the teachers (--students)
            students.setdefault(d["task"], {})[d["steps"]] = d["students"]
            pools[(d["task"], d["steps"])] = d["pool"]
            continue
        if d.get("objectives"):  # an objective run (--objectives): its own table, its own step count
            objectives.setdefault(d["task"], {})[d["steps"]] = d["objectives"]
            continue
        st, kst, seeds = steps.get(d["task"], (0, 0, 0))
        if not d.get("sweep_only"):
            st, seeds = d["steps"], d["seeds"]
        if d["k_sweep"]:
            kst = d["k_sweep_steps"]
            ks[d["task"]] = sorted(set(ks.get(d["task"], [])) | set(d["k_sweep"]))
        steps[d["task"]] = (st, kst, seeds)
        ks.setdefault(d["task"], [])
    summary = summarise(results)
    lines = []
    for task in {**steps, **objectives, **students}:
        st, kst, seeds = steps.get(task, (0, 0, 0))
        if task not in steps:  # objective or student runs only
            lines += [f"## {task}"]
            ks.setdefault(task, [])
        lines += [] if task not in steps else [f"## {task}: {st} training steps, batch 256, {seeds} seed(s)"]
        for metric in ("conditional", "pooled") if task in steps else ():
            lines += ["", f"W2^2 {metric} (mean ± sd over seeds):", "", table(summary, task, metric, st)]
        if ks[task]:
            lines += [
                "",
                f"K sweep ({kst} steps; conditional W2^2):",
                "",
                k_table(summary, task, ks[task], kst),
                "",
            ]
        for ost, objs in sorted(objectives.get(task, {}).items()):
            lines += ["", f"Objectives ({ost} steps; conditional W2^2, mean ± sd over seeds; the flow rows "
                      f"are the table above where the steps match):", "", objective_table(summary, task, ost, objs), ""]  # fmt: skip
        for sst, labels in sorted(students.get(task, {}).items()):
            lines += ["", f"Students of the teachers ({sst} steps on {pools[(task, sst)]:,} pairs of each teacher's dopri5 "
                      f"endpoints; conditional W2^2, mean ± sd over seeds):", "", student_table(summary, task, sst, labels), ""]  # fmt: skip
    text = "\n".join(lines) + "\n"
    (out / "table.md").write_text(text)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    models = {}
    for f in out.glob("model_*.pt"):
        _, task, method = f.stem.split("_", 2)
        m = MLP(TASKS[task].dim)
        m.load_state_dict(torch.load(f))
        models[(task, method)] = m
    try:
        plot(models, out / "toy.png")
    except ImportError:
        print("matplotlib is not installed (pip install -e '.[bench]'): no plot")
    return text


def objective_options(label: str) -> tuple[str, dict]:
    """An objective label -> (objective, its keyword options):

    - ``"meanflow@0.5"``: ``meanflow_equal_fraction`` 0.5; ``"meanflow@separate"``: a named interval draw
      of ``core.objectives.meanflow.NAMED_DRAWS``; ``"meanflow@p0.5"``: the adaptive weight's power 0.5;
    - ``"regression"``: the one-step regression onto the endpoint, ``flow`` with ``time_sampling="zero"``;
      ``"meanflow@zero"`` / ``"shortcut@zero"``: the same regression at a step-size network's one step;
    - other labels take the objective's defaults (shortcut's finest step as the policy's).
    """
    name, _, arg = label.partition("@")
    if name == "regression" and not arg:
        return "flow", {"time_sampling": "zero"}
    if arg == "zero" and name in ("meanflow", "shortcut"):
        return name, {"time_sampling": "zero"}
    if arg:
        if name != "meanflow":
            raise SystemExit(f"only meanflow takes @<option>, got {label!r}")
        if arg in NAMED_DRAWS:
            return name, dict(NAMED_DRAWS[arg])
        try:
            return name, ({"loss_power": float(arg[1:])} if arg.startswith("p") else {"equal_fraction": float(arg)})
        except ValueError:
            raise SystemExit(f"{label!r}: meanflow@<option> takes a draw of {list(NAMED_DRAWS)}, "
                             "p<power> or an equal fraction") from None  # fmt: skip
    return name, ({"finest_steps": SHORTCUT_FINEST} if name == "shortcut" else {})


def finished_runs(path: Path) -> tuple[list[dict], set[tuple]]:
    """The runs a results file holds and their (method, objective, seed) keys: runs resume per run."""
    done = json.loads(path.read_text())["runs"] if path.exists() else []
    return done, {(r["method"], r["objective"], r["seed"]) for r in done}


def run_objectives(a: argparse.Namespace) -> None:
    """Every objective of ``--objectives`` x every coupling x ``--seeds`` seeds; one json per task."""
    torch.set_num_threads(1)
    steps = a.steps or (400 if a.quick else 50_000)
    seeds = 1 if a.quick else a.seeds
    labels = a.objectives.split(",")
    a.out.mkdir(parents=True, exist_ok=True)
    for task in ["moons"] if a.quick else a.tasks.split(","):
        path = a.out / f"results_{task}_objectives_{steps}.json"
        done, have = finished_runs(path)
        for label in labels:
            objective, options = objective_options(label)
            for method in METHODS:
                for seed in range(seeds):
                    if (method, label, seed) in have:
                        continue
                    _, res = run(task, method, seed, steps, 2 if method == "COT-CFM" else 0,
                                 objective=objective, options=options)  # fmt: skip
                    k = 2 if method == "COT-CFM" else 0
                    done.append({"task": task, "method": method, "k": k, "steps": steps, "seed": seed,
                                 "objective": label, "metrics": res})  # fmt: skip
                    print(json.dumps(done[-1]), flush=True)
                    objs = list(dict.fromkeys(r["objective"] for r in done))
                    payload = {"task": task, "steps": steps, "seeds": seeds, "objectives": objs, "runs": done}
                    path.write_text(json.dumps(payload, indent=1))


# ---- students of a teacher (the ``teacher`` coupling) --------------------------------------------

TEACHERS = ("CFM", "COT-CFM")  # the committed 50,000-step flow runs (seed 0), model_<task>_<method>.pt
POOL = 100_000  # pairs per (task, teacher, seed): the toys' data is endless, so the pairs are made once


def teacher_pool(task: Task, teacher: MLP, seed: int, n: int = POOL) -> tuple[Tensor, Tensor, Tensor, int]:
    """``(c, x0, T(x0 | c))`` for ``n`` fresh draws: the teacher's dopri5 endpoints (its best sampler
    here), made once, and the network evaluations they took."""
    g = torch.Generator().manual_seed(30_000 + seed)
    c, x0 = task.conditions(n, g), task.source(n, g)
    x1, nfe = teacher_endpoints(lambda t, x: teacher(t, x, c), x0, "dopri5", 1, clip=False)
    return c, x0, x1, nfe


def train_student(
    task: Task, teacher: MLP, pool: tuple[Tensor, Tensor, Tensor], seed: int, steps: int, label: str,
    batch: int = 256,
) -> MLP:
    """A student on the teacher's pairs; a ``flow`` student (reflow, the regression) starts from the
    teacher's weights, as the policy's ``teacher_init``; the others, with their second time input, fresh."""
    objective, options = objective_options(label)
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = MLP(task.dim, second_time=objective != "flow")
    if objective == "flow":
        model.load_state_dict(teacher.state_dict())
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    c_all, x0_all, x1_all = pool
    for _ in range(steps):
        i = torch.randint(c_all.shape[0], (batch,), generator=g)
        c, x0, x1 = c_all[i], x0_all[i], x1_all[i]

        def f(x: Tensor, t: Tensor, s: Tensor, c: Tensor = c) -> Tensor:
            return model(t, x, c[: x.shape[0]], s)

        loss = objective_loss(objective, f, x0, x1, generator=g, **options).losses.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model


def load_teacher(out: Path, task: str, method: str) -> MLP:
    path = out / f"model_{task}_{method}.pt"
    if not path.exists():
        raise SystemExit(f"--students: no teacher {path}; train it with `toy.py --tasks {task}` first")
    teacher = MLP(TASKS[task].dim)
    teacher.load_state_dict(torch.load(path))
    return teacher.eval()


def run_students(a: argparse.Namespace) -> None:
    """Every label of ``--students`` on the pairs of each teacher, ``--seeds`` seeds; the teachers'
    own rows (same evaluation seeds) beside them. One json per task, resumable per run."""
    torch.set_num_threads(1)
    steps = a.steps or (300 if a.quick else 10_000)
    seeds = 1 if a.quick else a.seeds
    labels = list(dict.fromkeys(a.students.split(",")))
    if "teacher" in labels:
        raise SystemExit("--students: 'teacher' is the teacher's own row, written always; not a student label")
    for label in labels:
        objective_options(label)  # a bad label stops before any training
    a.out.mkdir(parents=True, exist_ok=True)
    for task_name in ["moons"] if a.quick else a.tasks.split(","):
        task = TASKS[task_name]
        path = a.out / f"results_{task_name}_students_{steps}.json"
        done, have = finished_runs(path)
        for method in TEACHERS:
            teacher = load_teacher(a.teachers or a.out, task_name, method)
            for seed in range(seeds):
                todo = [label for label in ["teacher", *labels] if (f"teacher:{method}", label, seed) not in have]
                if not todo:
                    continue
                t0 = time.perf_counter()
                c, x0, x1, pool_nfe = teacher_pool(task, teacher, seed)
                pool_s = time.perf_counter() - t0
                for label in todo:
                    t0 = time.perf_counter()
                    if label == "teacher":
                        model, objective = teacher, "flow"
                    else:
                        model = train_student(task, teacher, (c, x0, x1), seed, steps, label)
                        objective = objective_options(label)[0]
                    res = evaluate(model, task, seed, objective)
                    res["train_s"] = time.perf_counter() - t0
                    done.append({"task": task_name, "method": f"teacher:{method}", "k": 0, "steps": steps,
                                 "seed": seed, "objective": label, "pool_nfe": pool_nfe,
                                 "pool_s": round(pool_s, 2), "metrics": res})  # fmt: skip
                    print(json.dumps(done[-1]), flush=True)
                    payload = {"task": task_name, "steps": steps, "seeds": seeds, "pool": POOL,
                               "students": list(dict.fromkeys(r["objective"] for r in done)), "runs": done}  # fmt: skip
                    path.write_text(json.dumps(payload, indent=1))


def student_table(summary: dict, task: str, steps: int, labels: list[str]) -> str:
    """Conditional W2^2 of each teacher's own row and its students, mean ± sd over seeds."""
    rows = ["| teacher | student | seeds | euler NFE 1 | euler NFE 2 | dopri5 (NFE) |",
            "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for method in TEACHERS:
        for label in labels:
            s = summary.get(f"{task}/teacher:{method}/0/{steps}" + ("" if label == "flow" else f"/{label}"))
            if s is None:
                continue
            cells = [f"{s[x]['conditional'][0]:.3f} ± {s[x]['conditional'][1]:.3f}" for x in ("euler1", "euler2")]
            d = s["dopri5"]["conditional"]
            name = "(the teacher itself)" if label == "teacher" else label
            rows.append(f"| {method} | {name} | {s['seeds']} | {' | '.join(cells)} | {d[0]:.3f} ± {d[1]:.3f} "
                        f"({s['dopri5']['nfe'][0]:.0f}) |")  # fmt: skip
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a few hundred steps, one seed, moons only")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--tasks", default="moons,fork")
    p.add_argument("--k-sweep", default="1,2,8,64,256", help="K values for the sweep ('' to skip)")
    p.add_argument("--k-sweep-steps", type=int, default=None, help="steps for the sweep (default: --steps)")
    p.add_argument("--k-sweep-seeds", type=int, default=None, help="seeds for the sweep (default: --seeds)")
    p.add_argument("--report", action="store_true", help="only merge the results under --out")
    p.add_argument("--sweep-only", action="store_true", help="only the K sweep (and its baselines)")
    p.add_argument(
        "--k-sweep-gamma", default="auto", help="gamma of the sweep's COT runs ('auto' or a float)"
    )
    p.add_argument(
        "--objectives", default="",
        help="objectives to train for every coupling instead of the main table, e.g. shortcut,meanflow; "
        "'meanflow@0.5' sets meanflow_equal_fraction (the share of rows with r = t). Written to "
        "results_<task>_objectives_<steps>.json",
    )  # fmt: skip
    p.add_argument(
        "--students", default="",
        help="objective labels to train on the pairs of each teacher (the committed CFM and COT-CFM models "
        "under --teachers), e.g. flow,regression,shortcut,meanflow,meanflow@separate; written to "
        "results_<task>_students_<steps>.json",
    )  # fmt: skip
    p.add_argument("--teachers", type=Path, default=None, help="folder of model_<task>_<method>.pt (default: --out)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/toy"))
    a = p.parse_args()
    if a.report:
        print(report(a.out))
        return
    if a.students:
        run_students(a)
        print(report(a.out))
        return
    if a.objectives:
        run_objectives(a)
        print(report(a.out))
        return
    torch.set_num_threads(1)
    steps = a.steps or (400 if a.quick else 50_000)
    seeds = 1 if a.quick else a.seeds
    tasks = ["moons"] if a.quick else a.tasks.split(",")
    ks = [] if a.quick or not a.k_sweep else [int(k) for k in a.k_sweep.split(",")]
    k_steps = a.k_sweep_steps or steps
    sweep_gamma = "auto" if a.k_sweep_gamma == "auto" else float(a.k_sweep_gamma)
    sweep_label = "COT-CFM" if sweep_gamma == "auto" else f"COT-CFM gamma={a.k_sweep_gamma}"
    k_seeds = a.k_sweep_seeds or seeds
    a.out.mkdir(parents=True, exist_ok=True)
    for task in tasks:
        results = []
        for method in [] if a.sweep_only else METHODS:
            for seed in range(seeds):
                model, res = run(task, method, seed, steps)
                k = 2 if method == "COT-CFM" else 0
                results.append(
                    {"task": task, "method": method, "k": k, "steps": steps, "seed": seed, "metrics": res}
                )
                if seed == 0:
                    torch.save(model.state_dict(), a.out / f"model_{task}_{method}.pt")
                print(json.dumps(results[-1]), flush=True)
        sweep = []
        for k in ks:
            for seed in range(k_seeds):
                if k == 2 and k_steps == steps and seed < seeds and not a.sweep_only:
                    continue  # the main COT runs are K = 2 already
                _, res = run(task, "COT-CFM", seed, k_steps, k, gamma=sweep_gamma)
                sweep.append(
                    {
                        "task": task,
                        "method": sweep_label,
                        "k": k,
                        "steps": k_steps,
                        "seed": seed,
                        "metrics": res,
                    }
                )
                print(json.dumps(sweep[-1]), flush=True)
        if ks and k_steps != steps and not (a.sweep_only and sweep_gamma != "auto"):
            # The sweep's own baselines at its step budget, so its rows compare like with like.
            for method in ("CFM", "OT-CFM"):
                for seed in range(k_seeds):
                    _, res = run(task, method, seed, k_steps)
                    sweep.append(
                        {
                            "task": task,
                            "method": method,
                            "k": 0,
                            "steps": k_steps,
                            "seed": seed,
                            "metrics": res,
                        }
                    )
                    print(json.dumps(sweep[-1]), flush=True)
        payload = {"task": task, "steps": steps, "seeds": seeds, "k_sweep": ks, "k_sweep_steps": k_steps,
                   "sweep_only": a.sweep_only, "runs": results + sweep}  # fmt: skip
        name = f"results_{task}_sweep{'' if sweep_gamma == 'auto' else '_gamma' + a.k_sweep_gamma}.json"
        name = name if a.sweep_only else f"results_{task}.json"
        (a.out / name).write_text(json.dumps(payload, indent=1))
    print(report(a.out))


if __name__ == "__main__":
    main()
