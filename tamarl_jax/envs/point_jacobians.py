"""MJX's point Jacobians of contact rows and applied body forces from a static table
(``point_jacobians="table"``).

Why: MJX's ``support.jac`` finds which DoFs move a body by a reverse scan of the body tree over a
one-hot mask (a scatter per tree level), for every point it is asked about, and returns the full
[nv, 3] point Jacobians. Two callers pay for this at every step. ``constraint._efc_contact_frictionless``
builds both bodies' Jacobians for each contact and multiplies their difference by the whole 3x3 contact
frame to keep row 0 (the normal); ``support.xfrc_accumulate`` builds one for every body to apply
``xfrc_applied``. The kernel profile of ``simple`` on one H100 (batch 16384, ``benchmarks/RESULTS.md``
session 33) put make_constraint at 13.8% of the physics step's kernel time, the [B, 8, 60, 3] Jacobian
difference (282 us per step) and the [8B, 3, 60] frame product (252 us) alone at 10%, and the
[B, 42, 60, 3] Jacobians of xfrc_accumulate at 201 us (3.7%).

Which DoFs move a body is fixed by the model, so here it is a static [nbody, nv] table. A
frictionless row needs only the normal n: per DoF d, ``n . (lin_d + ang_d x off) = n . lin_d + ang_d .
(off x n)``, with ``off`` the point's offset from the body's subtree centre of mass. The applied forces
(f, t) of all bodies reduce to one subtree sum: ``qfrc_d = lin_d . sum_b f_b + ang_d . sum_b (t_b +
off_b x f_b)`` over the bodies b that d moves.

Everything else is MJX's (``constraint._row`` with the same position, inverse weight, solref, solimp
and margin); only the summation order differs, so results agree to float rounding
(``tests/envs/test_contact_solver.py``, against MJX and MuJoCo's float64 ``mj_jac``).
``tamarl_jax.envs.physics.step`` installs these while it traces a step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import constraint


def moving_dofs(body_parentid: np.ndarray, dof_bodyid: np.ndarray) -> np.ndarray:
    """[nbody, nv] float table: 1 where DoF d moves body b (d's body is b or one of b's ancestors)."""
    nbody = len(body_parentid)
    ancestor = np.zeros((nbody, nbody), bool)  # ancestor[b, a]: a is b or above it
    for b in range(nbody):
        a = b
        while True:
            ancestor[b, a] = True
            if a == 0:
                break
            a = int(body_parentid[a])
    return ancestor[:, np.asarray(dof_bodyid, int)].astype(np.float32)


def _table(m) -> jax.Array:
    return jnp.asarray(moving_dofs(np.asarray(m.body_parentid), np.asarray(m.dof_bodyid)))


def normal_jacobian(cdof: jax.Array, moves1: jax.Array, moves2: jax.Array, off1: jax.Array,
                    off2: jax.Array, normal: jax.Array) -> jax.Array:  # fmt: skip
    """[nv] row: ``normal . (J2(point) - J1(point))`` for one contact, from the DoFs' motion axes
    ``cdof`` [nv, 6] (angular, linear), each body's moving-DoF mask and its point offset."""
    lin = cdof[:, 3:] @ normal  # [nv]
    ang2 = cdof[:, :3] @ jnp.cross(off2, normal)
    ang1 = cdof[:, :3] @ jnp.cross(off1, normal)
    return moves2 * (lin + ang2) - moves1 * (lin + ang1)


def efc_contact_frictionless(m, d):
    """Drop-in for ``constraint._efc_contact_frictionless`` (same rows; module doc)."""
    con_id = np.nonzero(d._impl.contact.dim == 1)[0]
    if con_id.size == 0:
        return None
    moves = _table(m)
    geom_body = jnp.asarray(np.asarray(m.geom_bodyid))
    root = jnp.asarray(np.asarray(m.body_rootid))

    @jax.vmap
    def rows(c):
        pos = c.dist - c.includemargin
        active = pos < 0
        body1, body2 = geom_body[c.geom]
        off1 = c.pos - d.subtree_com[root[body1]]
        off2 = c.pos - d.subtree_com[root[body2]]
        j = normal_jacobian(d.cdof, moves[body1], moves[body2], off1, off2, c.frame[0])
        invweight = m.body_invweight0[body1, 0] + m.body_invweight0[body2, 0]
        return constraint._row(j * active, pos * active, pos, invweight, c.solref, c.solimp,
                               c.includemargin, jnp.zeros_like(pos))  # fmt: skip

    contact = jax.tree_util.tree_map(lambda x: x[con_id], d._impl.contact)
    return rows(contact)


def xfrc_accumulate(m, d) -> jax.Array:
    """Drop-in for ``support.xfrc_accumulate``: [nv] generalised force of ``xfrc_applied`` (force,
    torque at each body's centre of mass ``xipos``; module doc)."""
    force, torque = d.xfrc_applied[:, :3], d.xfrc_applied[:, 3:]
    off = d.xipos - d.subtree_com[jnp.asarray(np.asarray(m.body_rootid))]
    moves = _table(m)  # [nbody, nv]
    f_sum = moves.T @ force  # [nv, 3]: the force on the bodies that each DoF moves
    t_sum = moves.T @ (torque + jnp.cross(off, force))
    return jnp.sum(d.cdof[:, 3:] * f_sum, -1) + jnp.sum(d.cdof[:, :3] * t_sum, -1)


__all__ = ["efc_contact_frictionless", "moving_dofs", "normal_jacobian", "xfrc_accumulate"]
