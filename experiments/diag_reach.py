"""Diagnostic: can each arm physically reach / hold each task target it is allowed (env.reachable), from
rest and from the pose at its other allowed target? IK commands (tests/envs/test_env.ik_table), physics.
Phase 1 (steps 0-99): arm i commanded to target a; phase 2 (100-299): to target b. Other arms at rest (0).
"""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _ik import FAST_COMPILE, ik_table

from tamarl_jax.envs import Action, make_env

env = make_env("simple", safety="monitor", command_mode="absolute")  # IK shapes, not rates
table, err = ik_table(env.mj_model, env.index, env.index.target_pos)
tt = list(env.cfg.task_targets)
names = env.cfg.tasks.names
R = np.asarray(env.reachable)
print("IK (unloaded) tip error [arm, task] (m):\n", np.round(err[:, tt], 4))
combos = [(i, a, b) for i in range(4) for a in range(4) for b in range(4) if R[i, a] and R[i, b]]
B = len(combos)
cmdA = np.zeros((B, 4, env.action_size_padded), np.float32)
cmdB = cmdA.copy()
for k, (i, a, b) in enumerate(combos):
    cmdA[k, i] = table[i, tt[a]]
    cmdB[k, i] = table[i, tt[b]]
cmdA, cmdB = jnp.asarray(cmdA), jnp.asarray(cmdB)
tgt = jnp.asarray(env.index.target_pos[tt])
ai = jnp.array([c[0] for c in combos])
aa = jnp.array([c[1] for c in combos])
bb = jnp.array([c[2] for c in combos])


def body(s, t):
    cmd = jnp.where(t < 100, cmdA, cmdB)
    n = jax.vmap(env.step)(s, Action(commands=cmd, assign=jnp.full((B, 4), -1, jnp.int32)))
    tips = n.data.site_xpos[:, env.index.tip_site_ids]  # [B, 4, 3]
    tip = tips[jnp.arange(B), ai]
    da = jnp.linalg.norm(tip - tgt[aa], axis=-1)
    db = jnp.linalg.norm(tip - tgt[bb], axis=-1)
    return n, dict(da=da, db=db, coll=n.info["collision_kind"][jnp.arange(B), ai])


s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), B))
_, r = jax.jit(lambda s: jax.lax.scan(body, s, jnp.arange(300)), compiler_options=FAST_COMPILE)(s0)
r = jax.device_get(r)
tol = env.cfg.tip_tolerance
for k, (i, a, b) in enumerate(combos):
    da, db = r["da"][:, k], r["db"][:, k]
    hitA = np.nonzero(da[:100] < tol)[0]
    hitB = np.nonzero(db[100:] < tol)[0]
    print(
        f"arm {i} {env.agent_types[i]:7s} rest->{names[a]}: first<tol {hitA[0] if len(hitA) else None}, d@99 {da[99]:.3f}; "  # noqa: E501
        f"then ->{names[b]}: first<tol {hitB[0] if len(hitB) else None}, min {db[100:].min():.3f}, d@299 {db[-1]:.3f}, "  # noqa: E501
        f"static-contact steps {int(r['coll'][:, k, 2].sum())}, arm-arm {int(r['coll'][:, k, 0].sum())}"
    )
