"""How close do arms come to the entanglement bounds? Quantiles of the Ent.(%) criteria under a policy.

    python experiments/entanglement_probe.py --scenario simple --batch 32 --steps 400
    python experiments/entanglement_probe.py --scenario complex --batch 8 --steps 300 --env braid_threshold=16

The study's Ent.(%) counts steps where some arm pair's |Lk|, some arm's |writhe| or the reduced braid
word of the arm tips passes a bound (``EnvConfig.entanglement_thresholds``, by default the safety
layer's). A comparison of algorithms by Ent.(%) means something only where the bounds are reached
at all, and not at every step: this script rolls ``--batch`` environments for ``--steps`` control
steps under uniform random actions (``env.sample_action``, the learned coordinator's choices
included), safety in ``monitor`` mode, and prints the quantiles over all environment-steps of each
criterion beside its bound, the share of entangled steps and the share due to each criterion.
Random actions are a reference, not a trained policy: arms that reach across to far targets can
come closer than random bending does.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

import tamarl_jax  # noqa: E402,F401  (XLA flags before jax starts)
from tamarl_jax.envs import make_env  # noqa: E402
from tamarl_jax.topology.braids import word_length  # noqa: E402
from tamarl_jax.train.config import parse_literal  # noqa: E402
from tamarl_jax.train.run_dir import write_json_atomic  # noqa: E402

QUANTILES = (0.5, 0.9, 0.99, 0.999, 1.0)


def criteria_rollout(env, batch: int, steps: int, key):
    """Per environment-step: max |Lk| over arm pairs, max |writhe| over arms, reduced braid length."""
    n = env.num_agents
    off_diagonal = ~jnp.eye(n, dtype=bool)

    def body(s, k):
        a = jax.vmap(env.sample_action)(jax.random.split(k, batch))
        s = jax.vmap(env.step)(s, a)
        topo = s.info["topology"]
        lk = jnp.max(jnp.where(off_diagonal, jnp.abs(topo.linking), 0.0), axis=(-1, -2))
        wr = jnp.max(jnp.abs(topo.writhe), axis=-1)
        return s, (lk, wr, jax.vmap(word_length)(s.info["word"]), s.metrics["entangled"])

    k_reset, k_run = jax.random.split(key)
    s0 = jax.vmap(env.reset)(jax.random.split(k_reset, batch))
    _, out = lax.scan(body, s0, jax.random.split(k_run, steps))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="simple")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=400, help="control steps per environment")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE",
                    help="EnvConfig overrides, parsed as make train's --env")  # fmt: skip
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    overrides = {k: parse_literal(v) for k, v in (p.split("=", 1) for p in args.env)}
    env = make_env(args.scenario, safety="monitor", coordinator="learned", **overrides)
    t0 = time.perf_counter()
    run = jax.jit(lambda k: criteria_rollout(env, args.batch, args.steps, k))
    lk, wr, br, ent = map(np.asarray, jax.block_until_ready(run(jax.random.key(args.seed))))
    wall = time.perf_counter() - t0
    bounds = env.cfg.entanglement_thresholds
    device = f"{jax.default_backend()}:{jax.devices()[0].device_kind}"
    print(f"# {device}, jax {jax.__version__}; {args.scenario}, {args.batch} envs x {args.steps} steps, "
          f"random actions, seed {args.seed}, overrides {overrides}; {wall:.0f} s incl. compile")  # fmt: skip
    head = " ".join(f"{'q' + format(q, 'g'):>8}" for q in QUANTILES)
    print(f"{'criterion':>22} {'bound':>6} {head} {'over bound':>10}")
    rows = {}
    for name, x, bound in (("max |Lk| of a pair", lk, bounds[0]), ("max |writhe| of an arm", wr, bounds[1]),
                           ("reduced braid length", br, bounds[2])):  # fmt: skip
        q = np.quantile(x, QUANTILES)
        over = float(np.mean(x > bound))
        rows[name] = dict(bound=bound, quantiles=dict(zip(map(str, QUANTILES), map(float, q), strict=True)),
                          over_bound=over)  # fmt: skip
        print(f"{name:>22} {bound:>6g} " + " ".join(f"{v:>8.3f}" for v in q) + f" {100 * over:>9.2f}%")
    print(f"entangled steps (the env's metric): {100 * float(np.mean(ent)):.2f}%")
    result = dict(scenario=args.scenario, batch=args.batch, steps=args.steps, seed=args.seed, device=device,
                  overrides=overrides, criteria=rows, entangled=float(np.mean(ent)))  # fmt: skip
    if args.json:
        write_json_atomic(args.json, result, indent=1)
    return result


if __name__ == "__main__":
    main()
