"""Diagnostic: how many collisions does the active safety layer let through, and to whom?

Session 24's TA-MASAC evaluation (benchmarks/RESULTS.md) collided in 18% of arm-steps in one seed with
the active layer on, arms held while others pushed into them. This script drives the environment
with a random policy (``env.sample_action``: uniform rate commands, uniform assignment choices; the
learned coordinator, as the TA learners use it) in several safety settings and counts, per arm-step:
collisions (any kind, and arm-arm), interventions (suppressed, waiting), and collisions of an arm that
the layer held this very step (suppressed or waiting). If the layer worked as its module doc says, the
active rows would collide far less than ``monitor``; collisions of held arms are the ones a hold cannot
prevent (the arm lags its previous command, or another arm comes to it).

    python experiments/diag_safety_hits.py [--scenario simple_arc] [--envs 32] [--steps 400]
        [--configs monitor hold retract hold_repredict]

Numbers are means over all arm-steps of all environments (one episode each, auto-reset on), in %.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from tamarl_jax.envs import make_env

CONFIGS = {
    "monitor": dict(mode="monitor"),
    "hold": dict(mode="active"),
    "retract": dict(mode="active", replacement="retract"),
    "hold_repredict": dict(mode="active", repredict=True),
    "retract_repredict": dict(mode="active", replacement="retract", repredict=True),
}


def measure(scenario: str, safety: dict, envs: int, steps: int, seed: int) -> dict:
    env = make_env(scenario, coordinator="learned", safety=safety)
    keys = jax.random.split(jax.random.key(seed), envs)

    def one(key):
        k0, k1 = jax.random.split(key)
        state = env.reset(k0)

        def body(s, k):
            s = env.step(s, env.sample_action(k))
            inf = s.info
            held = inf["suppressed"] | inf["waiting"]
            hit = inf["collision"]
            arm_arm = inf["collision_kind"][:, 0]
            row = jnp.stack([hit, arm_arm, inf["suppressed"], inf["waiting"], hit & held, arm_arm & held,
                             inf["would_intervene"]]).astype(jnp.float32)  # fmt: skip
            return s, row

        _, rows = jax.lax.scan(body, state, jax.random.split(k1, steps))
        return rows  # [steps, 7, N]

    t0 = time.perf_counter()
    rows = np.asarray(jax.jit(jax.vmap(one))(keys))  # [envs, steps, 7, N]
    wall = time.perf_counter() - t0
    m = rows.mean(axis=(0, 1, 3)) * 100
    names = ("collision", "arm_arm", "suppressed", "waiting", "collision_held", "arm_arm_held", "would")
    out = dict(zip(names, m.tolist(), strict=True))
    out["held_share_of_arm_arm"] = float(m[5] / m[1] * 100) if m[1] > 0 else float("nan")
    out["wall_s"] = wall
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="simple_arc")
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--configs", nargs="+", default=["monitor", "hold", "retract", "hold_repredict"],
                    choices=list(CONFIGS))  # fmt: skip
    args = ap.parse_args(argv)
    rows = [(c, measure(args.scenario, CONFIGS[c], args.envs, args.steps, args.seed)) for c in args.configs]
    print(f"\n{args.scenario}, random policy, learned coordinator, {args.envs} envs x {args.steps} steps, "
          f"seed {args.seed}, {jax.devices()[0].device_kind}; % of arm-steps")  # fmt: skip
    print("| safety | collision | arm-arm | suppressed | waiting | would-be (monitor) "
          "| collision of a held arm | arm-arm of a held arm | held share of arm-arm | wall s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for c, r in rows:
        print(
            f"| {c} | {r['collision']:.2f} | {r['arm_arm']:.2f} | {r['suppressed']:.2f} "
            f"| {r['waiting']:.2f} | {r['would']:.2f} | {r['collision_held']:.2f} "
            f"| {r['arm_arm_held']:.2f} | {r['held_share_of_arm_arm']:.0f}% | {r['wall_s']:.0f} |"
        )
    return rows


if __name__ == "__main__":
    main()
