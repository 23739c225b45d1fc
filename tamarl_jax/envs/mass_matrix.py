"""MJX's sparse mass-matrix operations as straight-line per-environment code (``mass_ops="unrolled"``).

Why: with ``nv >= 60`` MJX keeps M sparse (MuJoCo's layout: row i holds i's ancestor DoFs) and runs
``factor_m`` (L'DL), ``solve_m`` (M^-1 x) and ``mul_m`` (M x) as gathers and scatter-adds, one pair per
level of the kinematic tree. Under ``vmap`` on a GPU each level is a scatter over the whole batch, so
the cost grows with the number of updates rather than with the arithmetic: on one H100 (``simple``,
batch 16384) the contact solver, whose passes are made of these operations, was 38% of the physics
step, and a contact-space solve with 8 right-hand sides cost about as much as CG's 4 single solves
(``benchmarks/RESULTS.md``, session 22). Here the same updates, in the same order, are written out per
environment with static indices (the tree is fixed when the model is built), so that XLA sees a chain
of scalar multiply-adds per environment that it can fuse, one GPU thread per environment, instead of
scatters. The arithmetic is MJX's; only the summation order of several updates landing on one entry
within a level may differ (a scatter-add's order is unspecified), so results agree to float rounding.

Dense models (``nv < 60`` by default, or ``jacobian=dense``) keep MJX's Cholesky: there is nothing to
unroll. ``tamarl_jax.envs.physics.step`` installs these while it traces a step.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import smooth, support

_mjx = {"factor_m": smooth.factor_m, "solve_m": smooth.solve_m, "mul_m": support.mul_m}


def _depth(m) -> list[int]:
    depth: list[int] = []
    for i in range(m.nv):
        p = int(m.dof_parentid[i])
        depth.append(depth[p] + 1 if p != -1 else 0)
    return depth


@functools.lru_cache(maxsize=16)
def _plan(nv: int, parent: tuple, rowadr: tuple, rownnz: tuple, colind: tuple):
    """Static index lists of MJX's three sparse routines (their loops, already in execution order)."""

    class _M:  # the model fields the plan needs, from hashable tuples
        pass

    m = _M()
    m.nv, m.dof_parentid = nv, np.array(parent)
    depth = _depth(m)
    # factor_m: per level of the updated row's DoF j (deepest first): rows[i] prefix updates row j
    fact: dict[int, list] = {}
    diag_ds: list[int] = []
    for i in range(nv):
        diag_i, start_i = rowadr[i] + rownnz[i] - 1, rowadr[i]
        diag_ds += [diag_i] * rownnz[i]
        for k in range(rownnz[i] - 1):
            adr = start_i + k
            j = colind[adr]
            fact.setdefault(depth[j], []).append((rowadr[j], rownnz[j], diag_i, adr, start_i))
    fact_levels = [fact[k] for k in sorted(fact, reverse=True)]
    # solve_m: x <- L'^-1 x by level of j (deepest first), then D^-1, then L^-1 by level of i
    upd_i: dict[int, list] = {}
    upd_j: dict[int, list] = {}
    pairs = []
    for i in range(nv):
        for k in range(rownnz[i] - 1):
            adr = rowadr[i] + k
            j = colind[adr]
            upd_i.setdefault(depth[i], []).append((i, adr, j))
            upd_j.setdefault(depth[j], []).append((j, adr, i))
            pairs.append((i, j, adr))
    lt_levels = [upd_j[k] for k in sorted(upd_j, reverse=True)]
    l_levels = [upd_i[k] for k in sorted(upd_i)]
    diag_adr = tuple(rowadr[i] + rownnz[i] - 1 for i in range(nv))
    return fact_levels, tuple(diag_ds), lt_levels, l_levels, diag_adr, tuple(pairs)


def plan(m):
    """The cached plan of model ``m`` (keyed by its sparsity pattern)."""
    args = (int(m.nv), tuple(int(x) for x in m.dof_parentid), tuple(int(x) for x in m.M_rowadr),
            tuple(int(x) for x in m.M_rownnz), tuple(int(x) for x in m.M_colind))  # fmt: skip
    return _plan(*args)


def _apply_level(x: list, updates) -> list:
    """Add every update of one level, each computed from the values before the level (a scatter-add)."""
    deltas = [(t, fn(x)) for t, fn in updates]
    x = list(x)
    for t, v in deltas:
        x[t] = x[t] + v
    return x


def factor_m(m, d):
    """``smooth.factor_m`` for sparse models: qLD and qLDiagInv, straight-line (module doc)."""
    if not support.is_sparse(m):
        return _mjx["factor_m"](m, d)
    fact_levels, diag_ds, _, _, diag_adr, _ = plan(m)
    qm = d._impl.M
    q = [qm[k] for k in range(qm.shape[-1])]
    for level in fact_levels:
        ups = []
        for b, width, piv, madr, start in level:
            c = q[madr] / q[piv]
            ups += [(b + t, lambda x, c=c, r=start + t: -c * x[r]) for t in range(width)]
        q = _apply_level(q, ups)
    diag = [q[a] for a in diag_adr]
    is_diag = set(diag_adr)
    q = [q[k] if k in is_diag else q[k] / q[diag_ds[k]] for k in range(len(q))]
    return d.tree_replace({"_impl.qLD": jnp.stack(q), "_impl.qLDiagInv": 1.0 / jnp.stack(diag)})


def solve_m(m, d, x: jax.Array) -> jax.Array:
    """``smooth.solve_m`` for sparse models: inv(L'DL) x, straight-line (module doc)."""
    if not support.is_sparse(m):
        return _mjx["solve_m"](m, d, x)
    _, _, lt_levels, l_levels, _, _ = plan(m)
    qld, dinv = d._impl.qLD, d._impl.qLDiagInv
    v = [x[i] for i in range(x.shape[-1])]
    for level in lt_levels:
        v = _apply_level(v, [(j, lambda y, a=a, i=i: -qld[a] * y[i]) for j, a, i in level])
    v = [v[i] * dinv[i] for i in range(len(v))]
    for level in l_levels:
        v = _apply_level(v, [(i, lambda y, a=a, j=j: -qld[a] * y[j]) for i, a, j in level])
    return jnp.stack(v)


def mul_m(m, d, vec: jax.Array) -> jax.Array:
    """``support.mul_m`` for sparse models: M vec, straight-line (module doc)."""
    if not support.is_sparse(m):
        return _mjx["mul_m"](m, d, vec)
    _, _, _, _, diag_adr, pairs = plan(m)
    mm = d._impl.M
    out = [mm[diag_adr[i]] * vec[i] for i in range(vec.shape[-1])]
    for i, j, a in pairs:  # MJX: all i-updates, then all j-updates
        out[i] = out[i] + mm[a] * vec[j]
    for i, j, a in pairs:
        out[j] = out[j] + mm[a] * vec[i]
    return jnp.stack(out)


__all__ = ["factor_m", "mul_m", "plan", "solve_m"]
