"""Trace, lowering and XLA compile seconds of the environment step and of a training run, and how
many times ``vmap`` batched a large loop body (``tamarl_jax.batching`` says why that count matters).

    python benchmarks/trace.py                                  # tiny, env step + TA-MAPPO / MASAC / MADDPG
    python benchmarks/trace.py --as-batched off                 # the same without tamarl_jax.batching
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python benchmarks/trace.py --programs env

Programs: ``env`` is ``jit(vmap(env.step))`` over ``--batch`` environments (active safety, learned
coordinator); ``mappo`` / ``masac`` / ``maddpg`` are ``jit(vmap(loop.train))`` over 2 seeds of 2 updates
(the tests' end-to-end form), with the topology switches on for ``mappo``. Each row is one cold
compile in this process (no persistent cache); ``--repeats`` alternates the rows that many times.
The pass count reads JAX's private batching hook (pinned jax 0.10.2): bodies over 2000 equations.
"""

from __future__ import annotations

import argparse
import os
import time

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax
from jax._src.interpreters import batching as _jax_batching

from tamarl_jax import batching
from tamarl_jax.envs import make_env
from tamarl_jax.train.loop import make_train

BIG_BODY = 2000
_passes = [0]
_orig_batch = _jax_batching._batch_jaxpr_axes


def _counting(closed_jaxpr, *args):
    if len(closed_jaxpr.jaxpr.eqns) > BIG_BODY:
        _passes[0] += 1
    return _orig_batch(closed_jaxpr, *args)


def _program(name: str, scenario: str, batch: int):
    """(jitted function, its arguments)."""
    if name == "env":
        env = make_env(scenario, safety="active", coordinator="learned", max_steps=24, num_initial_states=4)
        keys = jax.random.split(jax.random.key(0), batch)
        state = jax.jit(jax.vmap(env.reset))(keys)
        return jax.jit(jax.vmap(env.step)), (state, jax.vmap(env.sample_action)(keys))
    if name == "mappo":
        from tamarl_jax.train.mappo import MAPPOConfig, make_mappo

        env = make_env(scenario, safety="active", coordinator="learned", max_steps=24, num_initial_states=4)
        small = dict(actor_hidden=(32, 32), critic_hidden=(32, 32), pool_capacity=256, pool_batch=32)
        cfg = MAPPOConfig(topology=True, dual_pool=True, hierarchy=True, epochs=2, minibatches=2, **small)
        learner = make_mappo(cfg, env, num_envs=batch)
    else:
        from tamarl_jax.train.maddpg import MADDPGConfig, build_maddpg
        from tamarl_jax.train.masac import MASACConfig, build_masac

        env = make_env(scenario, safety="off", coordinator="greedy", max_steps=24, num_initial_states=4)
        kw = dict(network="S", actor_hidden=(16, 16), critic_hidden=(16, 16), batch_size=16, gradient_steps=2,
                  buffer_capacity=256, critical_capacity=64, learning_starts=1)  # fmt: skip
        build, config = (build_maddpg, MADDPGConfig) if name == "maddpg" else (build_masac, MASACConfig)
        learner = build(config(**kw), env)[0]
    loop = make_train(env, learner, batch, 8)
    return jax.jit(jax.vmap(lambda k: loop.train(k, 2))), (jax.random.split(jax.random.key(0), 2),)


def measure(name: str, scenario: str, batch: int) -> dict:
    fn, args = _program(name, scenario, batch)
    _passes[0] = 0
    t0 = time.perf_counter()
    traced = fn.trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    return dict(program=name, scenario=scenario, trace_s=t1 - t0, lower_s=t2 - t1, compile_s=t3 - t2,
                big_passes=_passes[0])  # fmt: skip


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--programs", nargs="+", default=["env", "mappo", "masac", "maddpg"],
                    choices=["env", "mappo", "masac", "maddpg"])  # fmt: skip
    ap.add_argument("--scenario", default="tiny")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=1)
    off = "off: tamarl_jax.batching.as_batched becomes the identity (the code before it)"
    ap.add_argument("--as-batched", choices=["on", "off"], default="on", help=off)
    args = ap.parse_args(argv)
    jax.config.update("jax_compilation_cache_dir", None)  # cold compiles only
    if args.as_batched == "off":
        batching._identity = lambda tree: tree
    _jax_batching._batch_jaxpr_axes = _counting
    flags = os.environ.get("XLA_FLAGS", "")
    print(f"# {jax.devices()[0].device_kind}, jax {jax.__version__}, XLA_FLAGS={flags!r}, "
          f"as_batched {args.as_batched}, batch {args.batch}", flush=True)  # fmt: skip
    head = f"{'program':>8} {'scenario':>8} {'trace s':>8} {'lower s':>8} {'compile s':>10} {'passes':>7}"
    print(head, flush=True)
    rows = []
    for _ in range(args.repeats):
        for name in args.programs:
            r = measure(name, args.scenario, args.batch)
            rows.append(r)
            times = f"{r['trace_s']:>8.2f} {r['lower_s']:>8.2f} {r['compile_s']:>10.2f}"
            print(f"{name:>8} {args.scenario:>8} {times} {r['big_passes']:>7d}", flush=True)
    return rows


if __name__ == "__main__":
    main()
