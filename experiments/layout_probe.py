"""Can a coordinator entangle the arms of a 4-arm scene at all? Reach and a scripted IK policy per layout.

    PYTHONPATH=. python experiments/layout_probe.py --layouts ring arc --coordinators greedy topology

Why: on the named ``simple`` scene (the ``ring`` layout here) every target is in reach of exactly the
two arms beside it (experiments/README.md), so every feasible assignment keeps the arms' ring order
and Ent.(%) is 0 for every learner: the study's "lower entanglement on simple" cannot be shown there.
This script measures the world in which it could: ``arc``, the named scene ``simple_arc``: the same
four arms and targets packed on one side of the casing (arm bases 45 degrees apart from -67.5 to
67.5, targets at -45, -15, 15 and 45 degrees, alternating heights as in ``simple``, a post in the
first and last gap, no pipe), so that a target is in reach of up to three arms and arms can be sent
past their neighbours.

Per layout it prints the reach tables (the env's ``reachable``, a distance test, and the IK score of
every arm and target: unloaded C-engine kinematics, below 1 cm counts as reachable), then, per
coordinator, a scripted policy: every busy arm drives straight (rate-limited by the env) to the IK
shape of its task's target, every free arm back to the straight pose, plus Gaussian command noise
``--sigma``; safety in ``monitor`` mode (``--safety active``: commands replaced, as for the TA
learners). Over ``--batch`` environments for ``--steps`` control steps (episodes auto-reset) it
reports Ent.(%) with the share of each criterion (and of each arm pair over the |Lk| bound), the
largest |Lk|, the share of steps each arm is assigned, the reduced braid length,
collisions and would-be interventions per arm-step, tasks completed per finished episode and
success. A scripted policy is not a learner: the numbers say what the
coordinator's assignments alone do to the arms in each world.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# isort: off
import tamarl_jax  # noqa: E402,F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _ik import FAST_COMPILE, ik_table  # noqa: E402

from tamarl_jax.envs import Action, make_env  # noqa: E402
from tamarl_jax.topology.braids import word_length  # noqa: E402

LAYOUTS = {"ring": "simple", "arc": "simple_arc"}  # layout name -> named scene


def rollout(env, table, sigma, batch, steps, key):
    """Scripted IK policy (module doc) over ``batch`` envs for ``steps`` steps; per-step records."""
    table = jnp.asarray(table)  # [N, T, C] IK commands per arm and task
    mask = jnp.asarray(env.action_mask)
    n = env.num_agents

    def policy(s, k):
        at = s.info["task"].arm_task
        cmd = jnp.where((at >= 0)[:, None], table[jnp.arange(n), jnp.maximum(at, 0)], 0.0)
        cmd = cmd + sigma * jax.random.normal(k, cmd.shape)
        return Action(commands=jnp.where(mask, jnp.clip(cmd, -1, 1), 0.0), assign=jnp.full(n, -1, jnp.int32))

    def body(s, k):
        new = jax.vmap(env.step)(s, jax.vmap(policy)(s, jax.random.split(k, batch)))
        lk = jnp.abs(new.info["topology"].linking).max((-1, -2))
        wr = jnp.abs(new.info["topology"].writhe).max(-1)
        rec = dict(
            entangled=new.metrics["entangled"],
            collisions=new.metrics["collisions"],
            interventions=new.metrics["interventions"],
            max_lk=lk,
            linking=jnp.abs(new.info["topology"].linking),
            busy=new.info["task"].arm_task >= 0,
            max_writhe=wr,
            braid=jax.vmap(word_length)(new.info["word"]),
            end=new.done | new.truncated,
            tasks=new.metrics["tasks_completed"],
            success=new.metrics["success"],
        )
        return new, rec

    s0 = jax.jit(jax.vmap(env.reset), compiler_options=FAST_COMPILE)(jax.random.split(key, batch))
    scan = lambda s, k: jax.lax.scan(body, s, jax.random.split(k, steps))  # noqa: E731
    run = jax.jit(scan, compiler_options=FAST_COMPILE)
    t0 = time.time()
    _, rec = run(s0, key)
    return jax.device_get(rec), time.time() - t0


def summarize(env, rec):
    lk_b, wr_b, br_b = env.cfg.entanglement_thresholds
    n = env.num_agents
    lk, wr, br = rec["max_lk"], rec["max_writhe"], rec["braid"]
    end = rec["end"]
    over = rec["linking"] > lk_b  # [steps, batch, N, N]
    pairs = {
        f"{i}-{j}": round(100 * float(over[..., i, j].mean()), 2) for i in range(n) for j in range(i + 1, n)
    }
    return dict(
        ent_pct=round(100 * float(rec["entangled"].mean()), 2),
        ent_by_linking_pct=round(100 * float((lk > lk_b).mean()), 2),
        linking_over_bound_pct_by_pair={k: v for k, v in pairs.items() if v > 0},
        ent_by_writhe_pct=round(100 * float((wr > wr_b).mean()), 2),
        ent_by_braid_pct=round(100 * float((br > br_b).mean()), 2),
        max_abs_lk_q50_q99_max=[round(float(q), 3) for q in np.quantile(lk, [0.5, 0.99, 1.0])],
        braid_len_mean_max=[round(float(br.mean()), 2), int(br.max())],
        busy_pct_by_arm=[round(100 * float(rec["busy"][..., i].mean()), 1) for i in range(n)],
        collision_pct_arm_steps=round(100 * float(rec["collisions"].mean()) / n, 2),
        intervention_pct_arm_steps=round(100 * float(rec["interventions"].mean()) / n, 2),
        episodes=int(end.sum()),
        tasks_per_episode=round(float(rec["tasks"][end].mean()), 2) if end.any() else None,
        success_pct=round(100 * float(rec["success"][end].mean()), 1) if end.any() else None,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=list(LAYOUTS))
    coords = ["greedy", "topology"]
    ap.add_argument("--coordinators", nargs="+", default=coords, choices=coords)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--sigma", type=float, default=0.0, help="std of the command noise (fractions of limits)")
    ap.add_argument("--safety", default="monitor", choices=["monitor", "active"])
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    for name in a.layouts:
        env0 = make_env(LAYOUTS[name], command_mode="absolute", safety="monitor")
        tt = np.asarray(env0.cfg.task_targets)
        table, score = ik_table(env0.mj_model, env0.index, env0.index.target_pos)
        ik_ok = score[:, tt] < 0.01
        reach = np.asarray(env0.reachable)
        print(f"== layout {name}: tasks {list(env0.cfg.tasks.names)} at targets {tt.tolist()}")
        print(f"   env.reachable [arm, task]: arms per task {reach.sum(0).tolist()}\n{reach.astype(int)}")
        print(f"   IK score [arm, task] (cm; < 1 reachable): arms per task {ik_ok.sum(0).tolist()}")
        print(np.round(100 * score[:, tt], 1))
        if (reach & ~ik_ok).any():
            bad = np.argwhere(reach & ~ik_ok).tolist()
            print("   note: env.reachable allows [arm, task] pairs that IK cannot reach:", bad)
        for coord in a.coordinators:
            env = make_env(LAYOUTS[name], command_mode="absolute", safety=a.safety, coordinator=coord)
            rec, dt = rollout(env, table[:, tt], a.sigma, a.batch, a.steps, jax.random.key(a.seed))
            out = dict(layout=name, coordinator=coord, safety=a.safety, sigma=a.sigma, batch=a.batch)
            out.update(steps=a.steps, seconds=round(dt))
            out.update(summarize(env, rec))
            print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
