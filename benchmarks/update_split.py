"""Where a training update's time goes: the rollout alone against the learner's update alone.

    python benchmarks/update_split.py                                  # CPU preset, ta_mappo and mappo
    python benchmarks/update_split.py --algos ta_mappo --learner pool_batch=4096

For each algorithm, the preset of ``simple`` for this device (or ``--gpu``/``--cpu``) with the
``--learner`` overrides, seed-vmapped as the trainer runs it, it times two programs:

- ``rollout``: the training loop's own rollout (``TrainLoop.rollout``: ``rollout_steps`` steps of the
  learner's ``act`` / ``record`` and ``env.step``, with the episode statistics);
- ``update``: the learner's ``update`` on that trajectory (epochs x minibatches of SGD for MAPPO,
  gradient steps for the off-policy learners).

Best of ``--repeats`` calls after a compiling one; prints seconds per call and the update's share.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax

from tamarl_jax.train import config as tc
from tamarl_jax.train.run_dir import write_json_atomic
from tamarl_jax.train.trainer import build, seed_keys


def _time(fn, *args, repeats: int):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return first, best, out


def measure(algo: str, gpu: bool | None, learner_overrides: dict, repeats: int) -> dict:
    cfg = tc.preset(algo, "simple", gpu=gpu)
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, **learner_overrides))
    _, learner, loop, _ = build(cfg)

    def rollout(runner):
        last_env, traj, _ = loop.rollout(runner.learner, runner.env, runner.key)
        return last_env, traj

    def update(runner, last_env, traj):
        return learner.update(runner.learner, traj, last_env, runner.key)

    # lax.map, not vmap, over seeds for init (trainer.Compiled says why: a batched QR deadlocks on 2 cores)
    runner = jax.block_until_ready(jax.jit(lambda k: jax.lax.map(loop.init, k))(seed_keys(cfg)))
    r_first, r_best, (last_env, traj) = _time(jax.jit(jax.vmap(rollout)), runner, repeats=repeats)
    u_first, u_best, _ = _time(jax.jit(jax.vmap(update)), runner, last_env, traj, repeats=repeats)
    return dict(
        algo=algo,
        overrides=learner_overrides,
        seeds=cfg.seeds,
        num_envs=cfg.num_envs,
        rollout_steps=cfg.rollout_steps,
        rollout_s=r_best,
        update_s=u_best,
        compile_s=dict(rollout=r_first - r_best, update=u_first - u_best),
        device=str(jax.devices()[0].device_kind),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", nargs="+", default=["ta_mappo", "mappo"])
    ap.add_argument("--learner", nargs="*", default=[], metavar="KEY=VALUE", help="learner config overrides")
    dev = ap.add_mutually_exclusive_group()
    dev.add_argument("--gpu", dest="gpu", action="store_true", default=None, help="the GPU preset's sizes")
    dev.add_argument("--cpu", dest="gpu", action="store_false", help="the CPU preset's sizes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    overrides = {}
    for kv in args.learner:
        k, _, v = kv.partition("=")
        overrides[k] = tc.parse_literal(v)
    rows = [measure(a, args.gpu, overrides, args.repeats) for a in args.algos]
    head = ("algo", "overrides", "seeds x envs x steps", "rollout s", "update s", "update %")
    print(f"{head[0]:10} {head[1]:24} {head[2]:>20} {head[3]:>10} {head[4]:>9} {head[5]:>9}")
    for r in rows:
        shape = f"{r['seeds']} x {r['num_envs']} x {r['rollout_steps']}"
        share = 100 * r["update_s"] / (r["update_s"] + r["rollout_s"])
        ov = ",".join(f"{k}={v}" for k, v in r["overrides"].items()) or "-"
        print(f"{r['algo']:10} {ov:24} {shape:>20} {r['rollout_s']:10.3f} {r['update_s']:9.3f} {share:8.0f}%")
    if args.json:
        write_json_atomic(args.json, rows, indent=1)  # a killed run leaves no half-written file
    return rows


if __name__ == "__main__":
    main()
