"""Reproduce a table of the TA-MARL study with the learners that exist: one training run per row.

    python experiments/tables.py main --scenarios simple complex --seeds 3
    python experiments/tables.py ablation --scenarios complex --seeds 3 -- --updates 400
    python experiments/tables.py ablation --ta ta_masac --scenarios complex --seeds 3
    python experiments/tables.py main --algos mappo ta_mappo --scenarios simple -- --num-envs 64

Arguments after ``--`` go to every run's config (the same syntax as ``make train ARGS=...``). Each row
is a full run folder under ``runs/`` (resumable, with checkpoints and curves); the table is printed
and written, with the command, device and git commit, to ``experiments/results/<table>-<time>.md``
and ``.json``.

How the study's tables are read here (see ../shared/README.md of the project brief):

- Baselines run the safety layer in ``monitor`` mode (they report would-be interventions as
  Saf.Int.), TA variants in ``active`` mode; the presets do this.
- Ablation rows switch one component of a TA learner (``--ta``: TA-MAPPO, TA-MASAC or TA-MADDPG)
  off at a time, and add its base algorithm. The study's row named
  "Topology-Aware" (three check marks) is the model *without* topology awareness; "Safety
  Replacement" is "Action Safety Avoidance", "Hierarchical Control" is "Heterogeneous Control".
  Without topology awareness there is no cost critic, so the dual pool (which feeds it) is off too.
- Idle (%) is the share of arm-steps idle while work is pending (docs/environment.md).

MAPPO, MASAC, MADDPG and their TA variants are trainable; the other algorithms of the main table
(HAPPO, FACMAC, MAAC, QDDPG, RRT*+Greedy) are refused by the config, which names them as planned.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
from pathlib import Path

# isort: off
import tamarl_jax  # noqa: F401  (the XLA CPU flag, before jax)

# isort: on
import jax

from tamarl_jax.envs.safety import SafetyConfig
from tamarl_jax.train.cli import parse
from tamarl_jax.train.run_dir import atomic_open, write_json_atomic
from tamarl_jax.train.trainer import train_run

COLUMNS = (("ent_pct", "Ent.(%)"), ("safint_pct", "Saf.Int.(%)"), ("succ_pct", "Succ.(%)"),
           ("idle_pct", "Idle(%)"), ("return", "return"),
           ("max_lk_mean", "max pair |Lk| (mean)"), ("braid_mean", "braid length (mean)"))  # fmt: skip
DECIMALS = {"max_lk_mean": 3, "braid_mean": 2}  # graded entanglement needs more than one decimal
TA_ALGOS = ("ta_mappo", "ta_masac", "ta_maddpg")
# Monitor mode counting would-be interventions by the baselines' rule, the layer's defaults (TA-MASAC's
# preset options are for its active layer: their second prediction round would count more).
_LAYER = SafetyConfig()
MONITOR_AS_BASELINES = ["--safety", "monitor", "--safety-options", f"replacement={_LAYER.replacement}",
                        f"repredict={_LAYER.repredict}"]  # fmt: skip
ABLATION = {  # row -> extra CLI arguments of the TA learner's run
    "full": [],
    "without topology awareness": ["--learner.no-topology", "--learner.no-dual-pool"],
    "without dual experience pool": ["--learner.no-dual-pool"],
    "without safety replacement": MONITOR_AS_BASELINES,
    "without hierarchical control": ["--learner.no-hierarchy"],
}


def rows_of(table: str, algos: list[str], ta: str = "ta_mappo") -> dict[str, tuple[str, list[str]]]:
    """Row name -> (algorithm, extra CLI arguments)."""
    if table == "ablation":
        base = ta.removeprefix("ta_")
        rows = {f"{ta.upper().replace('_', '-')} {name}": (ta, flags) for name, flags in ABLATION.items()}
        return rows | {f"base {base.upper()}": (base, [])}
    return {a: (a, []) for a in algos}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _cell(m: dict, dec: int) -> str:
    """mean +- std, with the seeds that define it where not all do (makespan needs a success)."""
    if m["mean"] is None:
        return "-"
    n = len(m["per_seed"])
    of = "" if m.get("seeds", n) == n else f" ({m['seeds']} of {n} seeds)"
    return f"{m['mean']:.{dec}f} +- {m['std']:.{dec}f}{of}"


def markdown(results: list[dict]) -> str:
    head = "| scenario | row | " + " | ".join(c for _, c in COLUMNS) + " | env steps / seed | seeds |"
    lines = [head, "|" + " --- |" * (len(COLUMNS) + 4)]
    dec = {k: DECIMALS.get(k, 1) for k, _ in COLUMNS}
    for r in results:
        m = r["summary"]["metrics"]
        cells = [_cell(m[k], dec[k]) for k, _ in COLUMNS]
        lines.append(f"| {r['scenario']} | {r['row']} | " + " | ".join(cells)
                     + f" | {r['summary']['env_steps_per_seed']} | {r['summary']['seeds']} |")  # fmt: skip
    return "\n".join(lines)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("table", choices=("main", "ablation"))
    ap.add_argument("--algos", nargs="+", default=["mappo", "ta_mappo", "masac", "ta_masac", "maddpg",
                                                   "ta_maddpg"])  # fmt: skip
    ap.add_argument("--ta", choices=TA_ALGOS, default="ta_mappo", help="the TA learner of the ablation table")
    ap.add_argument("--scenarios", nargs="+", default=["simple", "medium", "complex"])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", default="experiments/results")
    args = ap.parse_args(own)
    rows = rows_of(args.table, args.algos, args.ta)
    configs = []  # validate every row before the first run starts
    for scenario in args.scenarios:
        for name, (algo, flags) in rows.items():
            cli = ["--algo", algo, "--scenario", scenario, "--seeds", str(args.seeds), *flags, *extra]
            cfg, _ = parse(cli)
            configs.append((scenario, name, cfg))
    results = []
    for scenario, name, cfg in configs:
        print(f"# {args.table}: {scenario} / {name}", flush=True)
        results.append(dict(scenario=scenario, row=name, summary=train_run(cfg)))
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(command="python experiments/tables.py " + " ".join(argv), device=jax.devices()[0].device_kind,
                commit=_commit(), date=stamp)  # fmt: skip
    table = markdown(results)
    with atomic_open(out / f"{args.table}-{stamp}.md") as f:
        f.write(f"<!-- {json.dumps(meta)} -->\n\n{table}\n")
    write_json_atomic(out / f"{args.table}-{stamp}.json", dict(meta=meta, results=results))
    print(table)


if __name__ == "__main__":
    main()
