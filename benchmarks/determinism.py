"""Same seed, same numbers? Train one command several times in fresh processes and compare the metrics.

On the CPU every run of a command gives identical numbers (tests/train). On a GPU two runs of one
command differed from the first chunk on (benchmarks/RESULTS.md, session 21): XLA's autotuner picks
kernels by timing, and some reductions use atomics. This script measures that, and what a flag set
such as ``--xla_gpu_deterministic_ops=true`` changes and costs. Each flag set (appended to
``XLA_FLAGS``; ``none`` for none, flags named without their leading ``--``, which argparse would
take for options of this script) trains ``--repeats`` times, each in its own process (XLA reads its
flags when its backend starts); every numeric value of every record of ``metrics.jsonl`` is
compared with the first repeat's. JAX's persistent compilation cache is off in those processes
unless ``--cache``: with it, later repeats load the first one's executables, autotuning included, so
only run-time sources (atomics) remain.

    python benchmarks/determinism.py --algo ta_mappo --scenario simple_arc --updates 20 \
        --updates-per-chunk 10 --flags none xla_gpu_deterministic_ops=true --json det.json

Columns: ``equal`` (every value of every record bit-equal to repeat 0's), ``first diff`` (the first
record's step where some value differs, and the key), ``max rel diff`` (the largest relative
difference of any value), ``steps/s`` (median over chunks after the first, each repeat; the runs
share nothing, so this is the flag set's cost), ``first chunk s`` (the first chunk's wall time, each
repeat: compilation and autotuning dominate it, so flags such as ``xla_gpu_autotune_level=0`` show
their compile-time saving there).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tamarl_jax.train.run_dir import write_json_atomic


def flatten(record: dict) -> dict[str, float]:
    """Every number of a metrics record as key[i] -> value (timings left out: they always differ)."""
    out = {}
    for k, v in record.items():
        if k.startswith("time/"):
            continue
        vals = v if isinstance(v, list) else [v]
        for i, x in enumerate(vals):
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                out[f"{k}[{i}]"] = float(x)
            elif x is None:
                out[f"{k}[{i}]"] = math.nan
    return out


def compare(base: list[dict], other: list[dict]) -> dict:
    """Where two runs' records first differ, and by how much at most (NaN equals NaN)."""
    if [r["step"] for r in base] != [r["step"] for r in other]:
        return dict(equal=False, first_diff="records differ in steps", max_rel_diff=math.inf)
    first, worst = None, 0.0
    for a, b in zip(base, other, strict=True):
        fa, fb = flatten(a), flatten(b)
        for k in sorted(set(fa) | set(fb)):
            x, y = fa.get(k, math.inf), fb.get(k, math.inf)
            if x == y or (math.isnan(x) and math.isnan(y)):
                continue
            finite = math.isfinite(x) and math.isfinite(y)
            rel = abs(x - y) / max(abs(x), abs(y), 1e-12) if finite else math.inf
            worst = max(worst, rel)
            if first is None:
                first = f"{a['step']} {k}"
    return dict(equal=first is None, first_diff=first or "-", max_rel_diff=worst)


def flag_set(spec: str) -> str:
    """``"a=1 b=2"`` -> ``"--a=1 --b=2"``; ``"none"`` or ``""`` -> ``""``."""
    names = [] if spec.strip() in ("", "none") else spec.split()
    return " ".join("--" + n.lstrip("-") for n in names)


def train_once(args, flags: str, root: Path) -> tuple[list[dict], float, float, str]:
    """One run in a fresh process: (records, median steps/s after the first chunk, wall s, device)."""
    env = dict(os.environ)
    if not args.cache:  # each process compiles (and autotunes) afresh, as on two machines
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
    cmd = [sys.executable, "-m", "tamarl_jax.train", "--algo", args.algo, "--scenario", args.scenario,
           "--seeds", str(args.seeds), "--updates", str(args.updates),
           "--updates-per-chunk", str(args.updates_per_chunk), "--eval-episodes", str(args.eval_episodes),
           "--run-root", str(root), "--no-progress", *args.train_args]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    (run,) = [p for p in root.iterdir() if p.is_dir()]
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    sps = [r["time/env_steps_per_s"] for r in records if "time/env_steps_per_s" in r][1:]
    device = json.loads((run / "summary.json").read_text())["device"]
    return records, (statistics.median(sps) if sps else math.nan), wall, device


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", default="ta_mappo")
    ap.add_argument("--scenario", default="simple")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--updates", type=int, default=20)
    ap.add_argument("--updates-per-chunk", type=int, default=10)
    ap.add_argument("--eval-episodes", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    sets = 'XLA flag sets, each one string of names without "--" ("none" for none)'
    ap.add_argument("--flags", nargs="+", default=["none"], type=flag_set, help=sets)
    ap.add_argument("--train-args", nargs=argparse.REMAINDER, default=[], help="more train arguments (last)")
    keep = "keep JAX_COMPILATION_CACHE_DIR: later repeats load the first one's executables"
    ap.add_argument("--cache", action="store_true", help=keep)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.repeats < 2:
        raise SystemExit("--repeats must be >= 2: determinism is a comparison")
    rows, device = [], "-"
    with tempfile.TemporaryDirectory() as tmp:
        for fi, flags in enumerate(args.flags):
            runs = []
            for rep in range(args.repeats):
                root = Path(tmp) / f"f{fi}_r{rep}"
                root.mkdir()
                runs.append(train_once(args, flags, root))
                device = runs[-1][3]
                print(f"flags {flags or '(none)'!r} repeat {rep}: {runs[-1][2]:.0f} s", flush=True)
            for rep in range(1, args.repeats):
                c = compare(runs[0][0], runs[rep][0])
                first = [r[0][0].get("time/chunk_s", math.nan) if r[0] else math.nan for r in runs]
                rows.append(dict(flags=flags, repeat=rep, **c, steps_per_s=[r[1] for r in runs],
                                 wall_s=[r[2] for r in runs], first_chunk_s=first))  # fmt: skip
    print(f"\n{args.algo} on {args.scenario}, {args.seeds} seeds, {args.updates} updates, {device}")
    print(
        "| XLA flags | repeat vs 0 | equal | first diff (step key) | max rel diff | steps/s per repeat "
        "| first chunk s per repeat |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        sps = ", ".join(f"{s:,.0f}" for s in r["steps_per_s"])
        first = ", ".join(f"{s:.0f}" for s in r["first_chunk_s"])
        print(f"| {r['flags'] or '(none)'} | {r['repeat']} | {r['equal']} | {r['first_diff']} | "
              f"{r['max_rel_diff']:.3g} | {sps} | {first} |")  # fmt: skip
    if args.json:
        write_json_atomic(args.json, dict(meta=dict(argv=sys.argv, device=device), rows=rows))
    return rows


if __name__ == "__main__":
    main()
