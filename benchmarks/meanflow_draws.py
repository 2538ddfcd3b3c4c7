"""How often MeanFlow's interval draws give a long interval ``h = t - r`` (the one step is ``h = 1``).

For each named draw (``lerobot_cot.core.objectives.meanflow.sample_interval``, in this project's time
direction: noise at t = 0), the share of training rows with ``h > 0.9`` and ``h > 0.5`` over ``--rows``
draws. No training: a table of the draws' tails.

    python benchmarks/meanflow_draws.py --rows 10000000
"""

import argparse

from lerobot_cot.core.objectives.meanflow import NAMED_DRAWS, interval_tail_probabilities

LABELS = {
    "default": "default (paired 0.4 / 1.0, 75 % t = r)",
    "mp1": "MP1 (paired 0.4 / 1.0, 50 % t = r)",
    "separate": "py-meanflow (separate 0.6 / 1.6 and 4.0 / 1.6, 25 % t = r)",
    "uniform": "uniform (25 % t = r)",
    "whole": "default + 10 % whole intervals",
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rows", type=int, default=10_000_000)
    p.add_argument("--quick", action="store_true", help="100,000 rows (a test)")
    a = p.parse_args()
    rows = 100_000 if a.quick else a.rows
    print(f"| draw ({rows:,} rows) | P(h > 0.9) | P(h > 0.5) |\n| --- | ---: | ---: |")
    for name, options in NAMED_DRAWS.items():
        tail = interval_tail_probabilities(rows, **options)
        print(f"| {LABELS[name]} (`{name}`) | {tail[0.9]:.2g} | {tail[0.5]:.3g} |")


if __name__ == "__main__":
    main()
