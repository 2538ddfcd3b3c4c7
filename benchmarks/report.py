"""Shared output of the benchmark scripts: print the table, and keep it with the raw rows."""

from __future__ import annotations

import json
from pathlib import Path

import torch


def save_report(rows: list[dict], table: str, out: Path | None, stem: str) -> str:
    """Print ``table`` (headed by the torch thread count) and, with ``out``, write ``<stem>.json`` / ``.md``."""
    text = f"torch threads: {torch.get_num_threads()}\n\n" + table
    print(text)
    if out:
        out.mkdir(parents=True, exist_ok=True)
        (out / f"{stem}.json").write_text(json.dumps(rows, indent=1))
        (out / f"{stem}.md").write_text(text + "\n")
    return text
