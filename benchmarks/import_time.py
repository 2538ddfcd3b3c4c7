"""What importing the plugin adds to every LeRobot command, measured side by side in one run.

LeRobot's plugin discovery imports ``lerobot_policy_cot`` in every command (``lerobot-teleoperate`` and
``lerobot-record`` included). Each repeat starts fresh interpreters, in alternating order: the baseline
imports what a LeRobot command parses its config with (``lerobot.configs``, ``lerobot.envs.configs``,
``lerobot.processor``); the others add ``import lerobot_policy_cot`` from this tree and, with
``--before-src``, from another source tree (e.g. an older checkout) through ``PYTHONPATH``.

Two figures per row: the median of whole-interpreter times (and its difference to the baseline's), and
the plugin's own import alone, timed inside the same interpreter after the baseline imports. On a loaded
machine the whole-interpreter times spread by tenths of a second from run to run, more than the plugin
costs; the second figure does not carry that spread. The median of the differences of each repeat's
adjacent pair (plugin - baseline) is reported too.

    python benchmarks/import_time.py --repeats 7 --out benchmarks/results/import_time
    python benchmarks/import_time.py --before-src /tmp/old_checkout/src ...
"""

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

from common import save_report

BASE = "import lerobot.configs.policies, lerobot.envs.configs, lerobot.processor"
HEAVY = ("mujoco", "gymnasium_robotics", "tslearn", "zarr", "gym_pusht", "scipy", "sklearn", "matplotlib",
         "dm_control", "stable_baselines3")
PLUGIN = "import lerobot_policy_cot"
# prints: the whole import's seconds, the seconds of the part after the baseline, the heavy modules loaded
PROBE = (
    "import sys, time; t = time.perf_counter(); {base}; t1 = time.perf_counter(); {extra}; t2 = time.perf_counter(); "
    "print(t2 - t, t2 - t1, ','.join(m for m in " + repr(HEAVY) + " if m in sys.modules))"
)


def once(extra: str, pythonpath: str | None) -> tuple[float, float, str]:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    code = PROBE.format(base=BASE, extra=extra)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True).stdout.split()  # fmt: skip
    return float(out[0]), float(out[1]), (out[2] if len(out) > 2 else "")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--before-src", type=Path, default=None, help="another tree's src/ to time as 'before'")
    p.add_argument("--quick", action="store_true", help="1 repeat (a test)")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    variants = {"lerobot (baseline)": ("pass", None), "lerobot + plugin": (PLUGIN, None)}
    if a.before_src:
        variants["lerobot + plugin (before)"] = (PLUGIN, str(a.before_src))
    times: dict[str, list[float]] = {k: [] for k in variants}
    alone: dict[str, list[float]] = {k: [] for k in variants}
    loaded: dict[str, str] = {}
    for i in range(1 if a.quick else a.repeats):
        order = list(variants) if i % 2 == 0 else list(reversed(variants))
        for name in order:
            t, part, heavy = once(*variants[name])
            times[name].append(t)
            alone[name].append(part)
            loaded[name] = heavy
    base_runs = times["lerobot (baseline)"]
    base = statistics.median(base_runs)
    rows = []
    lines = ["| import | median s | added to the baseline | median paired difference | plugin import alone, median s | heavy modules loaded |",
             "| --- | ---: | ---: | ---: | ---: | --- |"]  # fmt: skip
    for name, ts in times.items():
        med = statistics.median(ts)
        paired = statistics.median(t - b for t, b in zip(ts, base_runs, strict=True))
        own = statistics.median(alone[name]) if name != "lerobot (baseline)" else 0.0
        rows.append({"variant": name, "median_s": med, "added_s": med - base, "paired_added_s": paired,
                     "plugin_alone_s": own, "runs_s": ts, "plugin_alone_runs_s": alone[name],
                     "heavy_loaded": loaded[name]})  # fmt: skip
        lines.append(f"| {name} | {med:.3f} | {med - base:+.3f} s | {paired:+.3f} s | {own:.3f} | {loaded[name] or 'none'} |")
    save_report(rows, "\n".join(lines), a.out, "import_time")


if __name__ == "__main__":
    main()
