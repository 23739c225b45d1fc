"""Helpers of the diagnostic scripts: IK commands for every arm and target (C-engine kinematics).

``ik_table`` drives every arm straight to an IK shape, as the diagnostics did when their results in
``experiments/README.md`` were measured (the tests' scripted policy instead follows approach paths
checked clear of the statics, ``tests/envs/test_env.py::approach_plan``); both solve the IK with
:class:`tamarl_jax.envs.arm_ik.ArmIK`.
"""

import mujoco
import numpy as np

from tamarl_jax.envs.arm_ik import ArmIK

FAST_COMPILE = {"xla_backend_optimization_level": 0}  # small diagnostic programs: compile time dominates


def ik_table(m, idx, targets, starts=6, iters=120, seed=0):
    """([N, K, C] commands as fractions of the limits, [N, K] scores): arm i's tip on target k.

    Damped least squares on the unloaded C-engine kinematics from ``starts`` starts (the straight arm,
    then random shapes); the score is the tip error (m) plus 10 x the arm's penetration into static
    geoms, the best start is kept.
    """
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    n, c = idx.command_limit.shape
    out = np.zeros((n, len(targets), c), np.float32)
    best = np.full((n, len(targets)), np.inf)
    for i in range(n):
        arm = ArmIK(m, d, idx, i)
        geoms = idx.geom_ids[i][idx.segment_mask[i]]
        for k, target in enumerate(targets):
            for s in range(starts):
                u = np.zeros(c) if s == 0 else rng.uniform(-0.8, 0.8, c) * idx.command_mask[i]
                u, err = arm.ik(target, u, iters)
                mujoco.mj_collision(m, d)  # in the shape ik evaluated last: u's
                con = d.contact
                mine = np.isin(con.geom1[: d.ncon], geoms) | np.isin(con.geom2[: d.ncon], geoms)
                score = err - 10 * np.minimum(con.dist[: d.ncon][mine], 0).sum()
                if score < best[i, k]:
                    best[i, k], out[i, k] = score, u
    return out, best
