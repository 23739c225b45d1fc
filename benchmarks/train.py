"""End-to-end training throughput against the environment's own, at the same batch.

    python benchmarks/train.py                                    # CPU: simple, 16 environments
    python benchmarks/train.py --algos mappo ta_mappo --scenarios simple complex --batches 4096 \
        --json $OUT/train_gpu.json                                # GPU

For each algorithm, scenario and batch B (environments of one seed) it times

- ``env``: ``jit(scan(vmap(env.step)))`` over the algorithm's environment settings (safety mode,
  coordinator) with random actions drawn inside the scan: the environment alone;
- ``train``: one compiled chunk of ``--updates`` updates of the training loop (rollout of
  ``--rollout`` steps with the learner's ``act`` / ``record``, then its update);

and prints environment steps per second for both and their ratio (issue #4 asks for training at
least half as fast as the environment). Best of ``--repeats`` timed calls after a warm-up call;
compile seconds are the first call's.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import time

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax

from tamarl_jax.train import config as tc
from tamarl_jax.train.run_dir import write_json_atomic
from tamarl_jax.train.trainer import Compiled, seed_keys


def _best(fn, arg, repeats: int, carry) -> tuple[float, float, object]:
    """(first call s, best call s, last output); each call continues from ``carry(previous output)``."""
    t = time.perf_counter()
    out = fn(arg)
    jax.block_until_ready(out)
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeats):
        arg = carry(out)
        t = time.perf_counter()
        out = fn(arg)
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t)
    return first, best, out


def measure(
    algo: str,
    scenario: str,
    batch: int,
    rollout: int,
    updates: int,
    repeats: int,
    parallel_compile: bool = False,
) -> dict:
    cfg = dataclasses.replace(tc.preset(algo, scenario), seeds=1, num_envs=batch, rollout_steps=rollout,
                              updates=updates, updates_per_chunk=updates, progress=False)  # fmt: skip
    c = Compiled(cfg)
    env = c.env
    steps = rollout * updates

    def env_only(state):
        def body(es, k):
            actions = jax.vmap(env.sample_action)(jax.random.split(k, batch))
            return jax.vmap(env.step)(es, actions), None

        es, key = state
        key, k = jax.random.split(key)
        es, _ = jax.lax.scan(body, es, jax.random.split(k, steps))
        return es, key

    env_fn, train_fn = jax.jit(env_only), c.chunk
    es = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    runner = c.init(seed_keys(cfg))
    both_s = None
    if parallel_compile:  # both programs compile at once (each first call then only runs)
        t = time.perf_counter()
        lowered = (env_fn.lower((es, jax.random.key(1))), train_fn.lower(runner))
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            env_fn, train_fn = pool.map(lambda lo: lo.compile(), lowered)
        both_s = time.perf_counter() - t
    env_first, env_best, _ = _best(env_fn, (es, jax.random.key(1)), repeats, carry=lambda out: out)
    train_first, train_best, _ = _best(train_fn, runner, repeats, carry=lambda out: out[0])
    env_rate, train_rate = batch * steps / env_best, batch * steps / train_best
    return dict(algo=algo, scenario=scenario, batch=batch, rollout=rollout, updates=updates,
                # with parallel_compile the first calls only run: the compile time is both_s alone
                env_compile_s=None if parallel_compile else env_first - env_best,
                train_compile_s=None if parallel_compile else train_first - train_best,
                parallel_compile_s=both_s,
                env_steps_per_s=env_rate, train_steps_per_s=train_rate, ratio=train_rate / env_rate,
                device=str(jax.devices()[0].device_kind), jax=jax.__version__)  # fmt: skip


def main(argv=None) -> list[dict]:
    gpu = tc.on_gpu()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", nargs="+", default=["ta_mappo"])
    ap.add_argument("--scenarios", nargs="+", default=["simple"])
    ap.add_argument("--batches", type=int, nargs="+", default=[1024, 4096] if gpu else [16])
    ap.add_argument("--rollout", type=int, default=32)
    ap.add_argument("--updates", type=int, default=4 if gpu else 2, help="updates per timed chunk")
    ap.add_argument("--repeats", type=int, default=3 if gpu else 2)
    ap.add_argument("--parallel-compile", action="store_true",
                    help="compile the environment and training programs at once (then 'compile s' is "
                         "the wall time of both, under contention)")  # fmt: skip
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    print(f"# {jax.devices()[0].device_kind}, jax {jax.__version__}; {args.updates} updates x {args.rollout} "
          f"steps per timed call, best of {args.repeats} after a warm-up", flush=True)  # fmt: skip
    head = f"{'algo':>9} {'scenario':>8} {'batch':>6} {'env steps/s':>12} {'train steps/s':>13} {'ratio':>6}"
    print(head + f" {'compile s (env/train)':>22}", flush=True)
    rows = []
    for algo in args.algos:
        for scenario in args.scenarios:
            for b in args.batches:
                r = measure(
                    algo,
                    scenario,
                    b,
                    args.rollout,
                    args.updates,
                    args.repeats,
                    parallel_compile=args.parallel_compile,
                )
                rows.append(r)
                rates = f"{r['env_steps_per_s']:>12,.0f} {r['train_steps_per_s']:>13,.0f} {r['ratio']:>6.2f}"
                if r["parallel_compile_s"] is None:
                    comp = f"{r['env_compile_s']:>10.1f} / {r['train_compile_s']:.1f}"
                else:
                    comp = f"{r['parallel_compile_s']:>10.1f} (both at once)"
                print(f"{algo:>9} {scenario:>8} {b:>6} {rates} {comp}", flush=True)
    if args.json:
        write_json_atomic(args.json, rows, indent=1)
    return rows


if __name__ == "__main__":
    main()
