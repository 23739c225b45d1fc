"""Compare training curves of several runs at equal environment steps (mean +- std over seeds).

Each run is ``label=path``, where path is a run folder or its ``metrics.jsonl`` (the trainer writes
one record per chunk, every value a list with one entry per seed). At each requested step the script
takes, per run, the last training record at or before that step, so that runs with different chunk
sizes (on-policy 65k transitions per chunk, off-policy 82k) are read at the same budget and never
ahead of it. A run that has not reached a step shows ``-``. A chunk in which no episode finished (many
off-policy chunks: 160 steps, shorter than a 400-step episode) has no training values and is skipped,
so the record read is the last with finished episodes.

``--run-mean`` prints instead, per run and key, the mean over all of its chunks with finished episodes
(up to ``--up-to`` steps), first per seed, then mean +- std over seeds, with the per-seed means: the
run-wide rates that a single step's record is too noisy for.

    python experiments/compare_curves.py masac=runs/masac-simple-... ta_masac=runs/ta_masac-simple-... \
        --keys train/ent_pct train/max_lk_mean train/tasks_completed --steps 500000 1000000 1500000
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

COUNTS = ("train/episodes", "train/nonfinite")  # defined (0) even in a chunk where no episode finished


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
        ended = any(k.startswith("train/") and k not in COUNTS and _defined(v) for k, v in r.items())
        if "step" in r and ended:
            rows.append(r)
    return sorted(rows, key=lambda r: r["step"])


def _seeds(values) -> list:
    """A record's value as a per-seed list (a plain number counts as one seed)."""
    return values if isinstance(values, list) else [values]


def _finite(v) -> bool:
    """A seed's value is usable: not None (NaN as written) and finite."""
    return v is not None and math.isfinite(float(v))


def _defined(values) -> bool:
    """Whether a per-seed list (or a number) holds at least one finite value."""
    return any(map(_finite, _seeds(values)))


def run_means(rows: list[dict], key: str, up_to: int | None = None) -> tuple[float, float, list] | None:
    """(mean, std over seeds, per-seed means) of ``key`` over the records up to ``up_to`` steps."""
    per_seed: list[list[float]] = []
    for r in rows:
        if (up_to is not None and r["step"] > up_to) or key not in r:
            continue
        vals = _seeds(r[key])
        per_seed += [[] for _ in range(len(vals) - len(per_seed))]
        for i, v in enumerate(vals):
            if _finite(v):
                per_seed[i].append(float(v))
    means = [sum(v) / len(v) if v else None for v in per_seed]
    ms = mean_std(means)
    return None if ms is None else (ms[0], ms[1], means)


def run_mean_table(runs: dict[str, list[dict]], keys: list[str], up_to: int | None, digits: int = 3) -> str:
    """A markdown table: one row per run, one column per key (mean +- std over seeds; per seed)."""
    lines = ["| run | records | last step | " + " | ".join(keys) + " |", "|" + " --- |" * (len(keys) + 3)]
    for label, rows in runs.items():
        used = [r for r in rows if up_to is None or r["step"] <= up_to]
        cells = []
        for k in keys:
            m = run_means(rows, k, up_to)
            if m is None:
                cells.append("-")
                continue
            seeds = ", ".join("-" if v is None else f"{v:.{digits}f}" for v in m[2])
            cells.append(f"{m[0]:.{digits}f} +- {m[1]:.{digits}f} ({seeds})")
        last = used[-1]["step"] if used else "-"
        lines.append(f"| {label} | {len(used)} | {last} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def at_step(rows: list[dict], step: int) -> dict | None:
    """The last record at or before ``step`` (None: the run had not reached it)."""
    best = None
    for r in rows:
        if r["step"] <= step:
            best = r
    return best


def mean_std(values) -> tuple[float, float] | None:
    """Mean and (population) std of a per-seed list, skipping None (NaN as written); None if empty."""
    vals = [float(v) for v in _seeds(values) if _finite(v)]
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
    ap.add_argument("--run-mean", action="store_true", help="per run: the mean over all its records")
    ap.add_argument("--up-to", type=int, default=None, help="with --run-mean: only records up to this step")
    args = ap.parse_args(argv)
    runs = {}
    for spec in args.runs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"a run is label=path, got {spec!r}")
        runs[label] = load(path)
        if not runs[label]:
            raise SystemExit(f"{label}: no training records in {path}")
    if args.run_mean:
        if args.steps:
            raise SystemExit("--run-mean averages over every record: drop --steps (use --up-to)")
        out = run_mean_table(runs, args.keys, args.up_to, args.digits)
        print(out)
        return out
    steps = args.steps or [r["step"] for r in min(runs.values(), key=lambda rows: rows[-1]["step"])]
    out = table(runs, args.keys, steps, args.digits)
    print(out)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
