"""Command line of training runs: ``python -m tamarl_jax.train`` (what ``make train`` calls).

    python -m tamarl_jax.train --algo ta_mappo --scenario simple --seeds 3
    python -m tamarl_jax.train --algo mappo --updates 50 --learner.actor-lr 3e-4 --env max_steps=200
    python -m tamarl_jax.train --algo ta_masac --learner.gradient-steps 128 --learner.no-clipped-double-q
    python -m tamarl_jax.train --resume runs/ta_mappo-simple-20261212-120000
    python -m tamarl_jax.train --resume runs/ta_mappo-simple-20261212-120000 --updates 1000  # train on

``--algo`` and ``--scenario`` pick the preset (:func:`config.preset`, sized for the device); every other
field of :class:`config.TrainConfig` (``--help`` lists them, with the preset's values) overrides it,
through tyro. An unknown algorithm or scenario fails before anything is built, listing the valid names.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import tyro

from tamarl_jax.train import config as tc


def parse(argv: list[str]) -> tuple[tc.TrainConfig | None, str | None]:
    """(config, None) for a new run, or (None, run folder) for ``--resume``."""
    cfg, resume, _ = parse_with_extension(argv)
    return cfg, resume


def parse_with_extension(argv: list[str]) -> tuple[tc.TrainConfig | None, str | None, int | None]:
    """:func:`parse` plus the ``--updates`` that may come with ``--resume`` (extend a finished run)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--algo", default="ta_mappo")
    pre.add_argument("--scenario", default="simple")
    pre.add_argument("--resume", default=None)
    known, rest = pre.parse_known_args(argv)
    if known.resume is not None:
        ext = argparse.ArgumentParser(add_help=False)
        ext.add_argument("--updates", type=int, default=None)
        extra, rest = ext.parse_known_args(rest)
        if rest:
            raise SystemExit(
                f"--resume continues a run with its saved config (only --updates may raise its "
                f"length); drop the other arguments {rest}"
            )
        if extra.updates is not None:
            saved = json.loads((Path(known.resume) / "config.json").read_text())["updates"]
            if extra.updates < saved:
                raise SystemExit(
                    f"error: --updates {extra.updates} is below the run's {saved}; runs only grow"
                )
        return None, known.resume, extra.updates
    try:
        default = tc.preset(known.algo, known.scenario)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    rest = _env_pairs(rest)
    # The preset's --env / --safety-options entries go underneath the command line's, key by key (a
    # dict default with entries would make tyro parse fixed --safety-options.KEY fields instead).
    base = dict(env=default.env, safety_options=default.safety_options)
    default = dataclasses.replace(default, env={}, safety_options={})
    # AvoidSubcommands: ``learner`` is a union of config types (one per algorithm family); with the
    # preset's value as the default, tyro parses ``--learner.<field>`` of that type, no subcommand.
    cfg = tyro.cli(
        tc.TrainConfig,
        default=default,
        args=rest,
        prog="python -m tamarl_jax.train",
        config=(tyro.conf.AvoidSubcommands,),
    )
    cfg = dataclasses.replace(cfg, **{k: v | getattr(cfg, k) for k, v in base.items()})
    try:
        return tc.validate(cfg), None, None
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


def _env_pairs(args: list[str]) -> list[str]:
    """Accept ``--env key=value key=value`` (friendlier than tyro's dict syntax ``--env key value``), and
    the same for ``--safety-options``."""
    out, i = [], 0
    while i < len(args):
        a = args[i]
        out.append(a)
        i += 1
        if a in ("--env", "--safety-options", "--safety_options"):
            while i < len(args) and not args[i].startswith("--"):
                k, sep, v = args[i].partition("=")
                out += [k, v] if sep else [args[i]]
                i += 1
    return out


def main(argv: list[str] | None = None) -> dict:
    from tamarl_jax.train.trainer import format_metric, train_run

    cfg, resume, extend_to = parse_with_extension(sys.argv[1:] if argv is None else argv)
    summary = train_run(cfg, resume=resume, extend_to=extend_to)
    print(json.dumps({k: v for k, v in summary.items() if k != "metrics"}, indent=1))
    for k, v in summary["metrics"].items():
        print(format_metric(k, v))
    return summary
