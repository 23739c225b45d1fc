"""Compare training curves of several runs at equal environment steps (mean +- std over seeds).

Each run is ``label=path``, where path is a run folder or its ``metrics.jsonl`` (the trainer writes
one record per chunk, every value a list with one entry per seed). At each requested step the script
takes, per run, the last training record at or before that step, so that runs with different chunk
sizes (on-policy 65k transitions per chunk, off-policy 82k) are read at the same budget and never
ahead of it. A run that has not reached a step shows ``-``.

    python experiments/compare_curves.py masac=runs/masac-simple-... ta_masac=runs/ta_masac-simple-... \
        --keys train/ent_pct train/max_lk_mean train/tasks_completed --steps 500000 1000000 1500000
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def load(path: str | Path) -> list[dict]:
    """Training records (those with a ``train/`` key) of a run folder or metrics file, by step."""
    p = Path(path)
    p = p / "metrics.jsonl" if p.is_dir() else p
    if not p.exists():
        raise FileNotFoundError(f"no metrics file at {p}")
    rows = []
    for line in p.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        r = json.loads(line)
        if "step" in r and any(k.startswith("train/") for k in r):
            rows.append(r)
    return sorted(rows, key=lambda r: r["step"])


def at_step(rows: list[dict], step: int) -> dict | None:
    """The last record at or before ``step`` (None: the run had not reached it)."""
    best = None
    for r in rows:
        if r["step"] <= step:
            best = r
    return best


def mean_std(values) -> tuple[float, float] | None:
    """Mean and (population) std of a per-seed list, skipping None (NaN as written); None if empty."""
    vals = [float(v) for v in (values if isinstance(values, list) else [values]) if v is not None]
    vals = [v for v in vals if math.isfinite(v)]
    if not vals:
        return None
    m = sum(vals) / len(vals)
    return m, math.sqrt(sum((v - m) ** 2 for v in vals) / len(vals))


def table(runs: dict[str, list[dict]], keys: list[str], steps: list[int], digits: int = 3) -> str:
    """A markdown table: one row per (step, run), one column per key."""
    lines = ["| env steps / seed | run | " + " | ".join(keys) + " |", "|" + " --- |" * (len(keys) + 2)]
    for s in steps:
        for label, rows in runs.items():
            r = at_step(rows, s)
            cells = []
            for k in keys:
                ms = None if r is None or k not in r else mean_std(r[k])
                cells.append("-" if ms is None else f"{ms[0]:.{digits}f} +- {ms[1]:.{digits}f}")
            at = "-" if r is None else str(r["step"])
            lines.append(f"| {s} (at {at}) | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="label=path (a run folder or its metrics.jsonl)")
    ap.add_argument("--keys", nargs="+", default=["train/ent_pct", "train/max_lk_mean", "train/braid_mean",
                                                   "train/tasks_completed", "train/return"])  # fmt: skip
    ap.add_argument("--steps", nargs="+", type=int, help="default: every step the shortest run logged")
    ap.add_argument("--digits", type=int, default=3)
    args = ap.parse_args(argv)
    runs = {}
    for spec in args.runs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"a run is label=path, got {spec!r}")
        runs[label] = load(path)
        if not runs[label]:
            raise SystemExit(f"{label}: no training records in {path}")
    steps = args.steps or [r["step"] for r in min(runs.values(), key=lambda rows: rows[-1]["step"])]
    out = table(runs, args.keys, steps, args.digits)
    print(out)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
