"""What each training objective costs: seconds per training step and peak memory against ``flow``, and the
chunk latency at one network evaluation, on the Push-T keypoint network (U-Net (64, 128, 256), state 2 +
keypoints 16, horizon 16, batch 64: the committed recipe).

A step is what lerobot-train times as ``update_s``: forward (loss), backward, AdamW step, EMA update.
The objectives are timed interleaved (flow, shortcut, meanflow, flow, ...) in one process after a warm-up,
so a busy machine slows them alike and the ratios hold; the figure is the median per objective. The flow
objective on a teacher's pairs (``coupling=teacher``, the teacher an untrained flow policy of the same
network: its cost does not depend on its weights) is timed beside them at ``--teacher-nfe`` euler steps, and
with ``--meanflow-teacher-nfe`` a MeanFlow network's one-step regression on a MeanFlow teacher's pairs. Memory:
the tensors autograd keeps for one step's backward pass (distinct storages; what an objective adds to
training memory on any device), and on CUDA ``torch.cuda.max_memory_allocated`` of one step. The step embedding of shortcut / MeanFlow is counted
in FLOPs against the U-Net's (it is no extra network evaluation).

    python benchmarks/objective_cost.py --quick
    python benchmarks/objective_cost.py --out benchmarks/results/objective_cost
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from common import TINY_NET, save_report
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_cot.policy.configuration_cot import CotConfig
from lerobot_cot.policy.modeling_cot import CotPolicy

OBJECTIVES = ("flow", "shortcut", "meanflow")


def make(objective: str, quick: bool, device: str, teacher: tuple[Path, int] | None = None,
         time_sampling: str = "uniform") -> CotPolicy:  # fmt: skip
    """The policy of one row; ``teacher`` = (its checkpoint, its euler steps) for ``coupling=teacher``."""
    net = dict(TINY_NET) if quick else {"down_dims": (64, 128, 256)}
    pairs = {"coupling": "independent"} if teacher is None else {
        "coupling": "teacher", "teacher_path": str(teacher[0]), "teacher_solver": "euler",
        "teacher_num_inference_steps": teacher[1], "time_sampling": time_sampling}  # fmt: skip
    cfg = CotConfig(
        device=device,
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(16,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        objective=objective, solver="euler", num_inference_steps=1, **pairs, **net,
    )  # fmt: skip
    return CotPolicy(cfg).to(device)


def batch(cfg: CotConfig, b: int, seed: int, device: str) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = cfg.n_obs_steps
    return {
        "observation.state": torch.rand(b, s, 2, generator=g).to(device) * 2 - 1,
        "observation.environment_state": torch.rand(b, s, 16, generator=g).to(device) * 2 - 1,
        "action": torch.rand(b, cfg.horizon, 2, generator=g).to(device) * 2 - 1,
    }


class Trainer:
    def __init__(self, objective: str, quick: bool, device: str, batch_size: int,
                 teacher: tuple[Path, int] | None = None, time_sampling: str = "uniform"):  # fmt: skip
        self.policy = make(objective, quick, device, teacher, time_sampling)
        self.policy.train()
        self.opt = torch.optim.AdamW(self.policy.get_optim_params(), lr=1e-4)
        self.batch = batch(self.policy.config, batch_size, 0, device)
        self.device = device

    def step(self) -> float:
        t0 = time.perf_counter()
        loss, self.info = self.policy.forward(self.batch)
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        self.policy.update()
        if self.device == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - t0


def step_embedding_flops(policy: CotPolicy) -> tuple[int, int]:
    """(FLOPs of the step embedding, FLOPs of one U-Net call) per sample, counted by torch's counter."""
    from torch.utils.flop_counter import FlopCounterMode

    m = policy.model
    cfg = policy.config
    x = torch.zeros(1, cfg.horizon, 2)
    cond = m.encode(batch(cfg, 1, 0, "cpu"))
    s = torch.zeros(1)
    with torch.no_grad():
        with FlopCounterMode(display=False) as fc:
            m.step_encoder(s)
        emb = fc.get_total_flops()
        full_cond = torch.cat([cond, m.step_encoder(s)], -1)
        with FlopCounterMode(display=False) as fc:
            m.unet(x, torch.zeros(1), global_cond=full_cond)
    return emb, fc.get_total_flops()


def chunk_latency(policy: CotPolicy, reps: int) -> float:
    """Median seconds of one ``predict_action_chunk`` at euler 1 for a single observation (batch 1)."""
    policy.eval()
    obs = {k: v[:1] for k, v in batch(policy.config, 1, 1, "cpu").items() if k != "action"}
    times = []
    for _ in range(reps + 3):
        policy.reset()
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs)
        times.append(time.perf_counter() - t0)
    return statistics.median(times[3:])


def saved_activation_mib(tr: Trainer) -> float:
    """MiB of tensors autograd keeps for the backward pass of one training step (distinct storages): what
    an objective adds to training memory on any device. On CUDA the allocator's peak is reported too."""
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        try:
            st = t.untyped_storage()
            seen[st.data_ptr()] = st.nbytes()
        except RuntimeError:  # a functorch (JVP) wrapper has no storage of its own: count its size
            seen[-len(seen) - 1] = t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss, _ = tr.policy.forward(tr.batch)
    loss.backward()
    tr.opt.zero_grad()
    return sum(seen.values()) / 2**20


def cuda_peak_mib(tr: Trainer) -> float | None:
    if tr.device != "cuda":
        return None
    torch.cuda.reset_peak_memory_stats()
    tr.step()
    return torch.cuda.max_memory_allocated() / 2**20


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the tiny network, a few steps (a test)")
    p.add_argument("--rounds", type=int, default=40, help="timed steps per objective (interleaved)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--device", default="cpu")
    p.add_argument("--teacher-nfe", default="2,4", help="euler steps of the teacher rows (comma-separated; '' for none)")
    p.add_argument("--meanflow-teacher-nfe", default="",
                   help="euler steps of rows that train a MeanFlow network's one-step regression on a MeanFlow "
                   "teacher's pairs (time_sampling=zero; comma-separated; '' for none)")  # fmt: skip
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    rounds = 3 if a.quick else a.rounds
    trainers = {o: Trainer(o, a.quick, a.device, a.batch_size) for o in OBJECTIVES}
    scratch = tempfile.TemporaryDirectory()
    if a.teacher_nfe:
        teacher_dir = Path(scratch.name) / "teacher"
        make("flow", a.quick, "cpu").save_pretrained(teacher_dir)
        for n in (int(x) for x in a.teacher_nfe.split(",")):
            trainers[f"flow, teacher euler {n}"] = Trainer("flow", a.quick, a.device, a.batch_size, (teacher_dir, n))
    if a.meanflow_teacher_nfe:
        mf_dir = Path(scratch.name) / "meanflow_teacher"
        make("meanflow", a.quick, "cpu").save_pretrained(mf_dir)
        for n in (int(x) for x in a.meanflow_teacher_nfe.split(",")):
            trainers[f"meanflow regression, MeanFlow teacher euler {n}"] = Trainer(
                "meanflow", a.quick, a.device, a.batch_size, (mf_dir, n), time_sampling="zero")
    variants = list(trainers)
    for tr in trainers.values():  # warm-up
        for _ in range(2 if a.quick else 5):
            tr.step()
    times: dict[str, list[float]] = {o: [] for o in variants}
    for _ in range(rounds):
        for o, tr in trainers.items():
            times[o].append(tr.step())
    mem = {o: saved_activation_mib(tr) for o, tr in trainers.items()}
    cuda_mem = {o: cuda_peak_mib(tr) for o, tr in trainers.items()}
    lat = {o: chunk_latency(trainers[o].policy, 5 if a.quick else 50) for o in variants}
    emb, unet = step_embedding_flops(trainers["shortcut"].policy)
    base = statistics.median(times["flow"])
    rows = []
    for o in variants:
        med = statistics.median(times[o])
        tr = trainers[o]
        rows.append({"variant": o, "objective": tr.policy.config.objective, "coupling": tr.policy.config.coupling,
                     "teacher_nfe": tr.info.get("teacher_nfe", 0.0), "step_s": med, "step_ratio": med / base, "saved_mib": mem[o],
                     "saved_ratio": mem[o] / mem["flow"], "cuda_peak_mib": cuda_mem[o],
                     "chunk_latency_nfe1_s": lat[o], "latency_ratio": lat[o] / lat["flow"]})  # fmt: skip
    lines = [f"device {a.device}, batch {a.batch_size}, {'tiny' if a.quick else 'U-Net (64, 128, 256)'}, "
             f"{rounds} interleaved steps each; step embedding {emb / 1e6:.3f} MFLOP per sample against "
             f"{unet / 1e6:.1f} MFLOP per U-Net call ({100 * emb / unet:.2f}%)", "",
             "| objective | teacher NFE per step | s / step (median) | × flow | activations kept for backward (MiB) | × flow | chunk latency euler 1 (ms) | × flow |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for r in rows:
        pr = f"{r['saved_ratio']:.2f}" + (f" (CUDA peak {r['cuda_peak_mib']:.0f} MiB)" if r["cuda_peak_mib"] else "")
        lines.append(f"| {r['variant']} | {r['teacher_nfe']:.0f} | {r['step_s']:.4f} | {r['step_ratio']:.2f} | {r['saved_mib']:.1f} | {pr} "
                     f"| {1000 * r['chunk_latency_nfe1_s']:.2f} | {r['latency_ratio']:.2f} |")  # fmt: skip
    rows.append({"step_embedding_mflop": emb / 1e6, "unet_call_mflop": unet / 1e6})
    save_report(rows, "\n".join(lines), a.out, "objective_cost")
    scratch.cleanup()


if __name__ == "__main__":
    main()
