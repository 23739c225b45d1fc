"""Helpers of the diagnostic scripts: IK commands for every arm and target (C-engine kinematics).

``ik_table`` was in ``tests/envs/test_env.py`` until 4b40004 replaced the tests' scripted policy by
one that follows paths checked clear of the statics (``approach_plan``); the diagnostics here still
drive arms straight to IK shapes, as they did when their results in ``experiments/README.md`` were
measured, so they keep this copy.
"""

import mujoco
import numpy as np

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
    jac = np.zeros((3, m.nv))
    for i in range(n):
        acts = np.nonzero(idx.actuator_arm == i)[0]
        cmd, adr = idx.actuator_command[acts], idx.actuator_qpos_adr[acts]
        gain = idx.command_limit[i, cmd] * idx.actuator_scale[acts]
        geoms = idx.geom_ids[i][idx.segment_mask[i]]

        def fk(u, cmd=cmd, adr=adr, gain=gain, i=i):
            d.qpos[:] = m.qpos0
            d.qpos[adr] = u[cmd] * gain
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            return d.site_xpos[idx.tip_site_ids[i]].copy()

        for k, target in enumerate(targets):
            for s in range(starts):
                u = np.zeros(c) if s == 0 else rng.uniform(-0.8, 0.8, c) * idx.command_mask[i]
                for _ in range(iters):
                    e = target - fk(u)
                    mujoco.mj_jacSite(m, d, jac, None, idx.tip_site_ids[i])
                    j = np.zeros((3, c))
                    np.add.at(j.T, cmd, (jac[:, adr] * gain).T)
                    u = np.clip(u + 0.5 * j.T @ np.linalg.solve(j @ j.T + 1e-3 * np.eye(3), e), -1, 1)
                    u = u * idx.command_mask[i]
                err = np.linalg.norm(target - fk(u))
                mujoco.mj_collision(m, d)
                con = d.contact
                mine = np.isin(con.geom1[: d.ncon], geoms) | np.isin(con.geom2[: d.ncon], geoms)
                score = err - 10 * np.minimum(con.dist[: d.ncon][mine], 0).sum()
                if score < best[i, k]:
                    best[i, k], out[i, k] = score, u
    return out, best
