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

Numbers are means over all arm-steps of all environments (one episode each, auto-reset on), in %;
the last column splits the colliding arm pairs (each pair once per step) by how many of the two
arms the layer held that step.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from tamarl_jax.envs import make_env
from tamarl_jax.envs.rewards import surface_gaps

CONFIGS = {
    "monitor": dict(mode="monitor"),
    "hold": dict(mode="active"),
    "retract": dict(mode="active", replacement="retract"),
    "hold_repredict": dict(mode="active", repredict=True),
    "retract_repredict": dict(mode="active", replacement="retract", repredict=True),
    "stop": dict(mode="active", replacement="stop"),
    "stop_repredict": dict(mode="active", replacement="stop", repredict=True),
}


def measure(scenario: str, safety: dict, envs: int, steps: int, seed: int) -> dict:
    env = make_env(scenario, coordinator="learned", safety=safety)
    keys = jax.random.split(jax.random.key(seed), envs)
    radius = jnp.asarray([a.link_radius for a in env.cfg.scene.arm_types], jnp.float32)
    upper = jnp.triu(jnp.ones((env.num_agents, env.num_agents), bool), 1)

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
            # colliding arm pairs (each once) by how many of the two the layer held this step
            pair = (surface_gaps(inf["topology"].clearance, radius) < env.cfg.collision_margin) & upper
            n_held = held[:, None].astype(jnp.int32) + held[None, :].astype(jnp.int32)
            pairs = jnp.stack([jnp.sum(pair & (n_held == h)) for h in range(3)]).astype(jnp.float32)
            return s, (row, pairs)

        _, out = jax.lax.scan(body, state, jax.random.split(k1, steps))
        return out  # [steps, 7, N], [steps, 3]

    t0 = time.perf_counter()
    rows, pairs = jax.jit(jax.vmap(one))(keys)  # [envs, steps, 7, N], [envs, steps, 3]
    rows, pairs = np.asarray(rows), np.asarray(pairs).sum(axis=(0, 1))
    wall = time.perf_counter() - t0
    m = rows.mean(axis=(0, 1, 3)) * 100
    names = ("collision", "arm_arm", "suppressed", "waiting", "collision_held", "arm_arm_held", "would")
    out = dict(zip(names, m.tolist(), strict=True))
    out["held_share_of_arm_arm"] = float(m[5] / m[1] * 100) if m[1] > 0 else float("nan")
    out["pairs_by_held"] = (pairs / max(pairs.sum(), 1) * 100).tolist()  # % of colliding pairs: 0, 1, 2 held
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
          "| collision of a held arm | arm-arm of a held arm | held share of arm-arm "
          "| colliding pairs with 0 / 1 / 2 arms held | wall s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for c, r in rows:
        print(
            f"| {c} | {r['collision']:.2f} | {r['arm_arm']:.2f} | {r['suppressed']:.2f} "
            f"| {r['waiting']:.2f} | {r['would']:.2f} | {r['collision_held']:.2f} "
            f"| {r['arm_arm_held']:.2f} | {r['held_share_of_arm_arm']:.0f}% "
            f"| {' / '.join(f'{x:.0f}%' for x in r['pairs_by_held'])} | {r['wall_s']:.0f} |"
        )
    return rows


if __name__ == "__main__":
    main()
