"""Every recorded Push-T run that has a held-out sweep, in one table: each setting's coverage on the env
seeds from 100000 (where settings were chosen) beside the same checkpoint's on the held-out ones from
200000, and the difference, per seed and over seeds.

The runs come from several ``runs.json`` files (``pusht_evidence.py``'s, ``act_search.sh``'s); a later
file's run replaces an earlier one of the same name.

    python benchmarks/heldout_table.py --runs benchmarks/results/pusht_converged/runs.json \\
      --runs benchmarks/results/heldout/runs.json --out benchmarks/results/heldout/all_heldout.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from latency_coverage import load_runs  # noqa: E402
from pusht_evidence import heldout_table  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, action="append", required=True, help="runs.json (repeatable)")
    p.add_argument("--out", type=Path, required=True, help="the markdown table to write")
    a = p.parse_args(argv)
    text = heldout_table(load_runs(a.runs))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
