"""MJX's sparse mass-matrix operations as straight-line per-environment code (``mass_ops="unrolled"``).

Why: with ``nv >= 60`` MJX keeps M sparse (MuJoCo's layout: row i holds i's ancestor DoFs) and runs
``factor_m`` (L'DL), ``solve_m`` (M^-1 x) and ``mul_m`` (M x) as gathers and scatter-adds over the
batch, one pair per level of the kinematic tree. On one H100 (``simple``, batch 16384) a contact-space
solve with 8 right-hand sides through them cost about as much as CG's four single solves, a sign that
the scatters rather than the arithmetic set the cost (``benchmarks/RESULTS.md``, session 22). Here the
same updates, in the same order, are written out with static indices (the tree is fixed when the model
is built) as elementwise arithmetic that XLA fuses, with the arms of one type (trees of the same shape)
batched together. Measured on that H100: ``simple`` 2.99M physics steps/s with the exact contact
solve against 2.13M with MJX's routines; ``complex`` with CG-3 0.85M against 0.68M. On a 2-core CPU it
is slower (6.4k against 7.2k, ``simple`` at batch 128) and compiles about twice as long, hence
``mass_ops="auto"``. The arithmetic is MJX's; only the summation order of several updates landing on
one entry within a level may differ (a scatter-add's order is unspecified), so results agree to float
rounding (``tests/envs/test_contact_solver.py`` checks them against MJX's and against float64).

``barrier=True`` (``mass_ops="unrolled_barrier"``) puts an ``optimization_barrier`` between a routine's
per-tree results and their reassembly into MJX's order. Why: the kernel profile of ``simple`` on one
H200 (``benchmarks/RESULTS.md``, session 31) found fwd_acceleration's whole solve fused into one loop
fusion whose output is the reassembled [B, nv] array: 617 us of the step's 6.05 ms of kernel time.
A loop fusion computes each output element in its own thread, so every DoF's thread recomputes the
chain of levels that it depends on, shared with the other DoFs of its tree. Behind the barrier, the
fused outputs are the per-tree columns, whose elements are one (environment, tree) each, and one
thread can compute a whole tree. Measured on one H200 at batch 16384 (session 32): ``simple`` 3.74M
physics steps/s against 3.01M without the barrier, ``complex`` 1.15M against 0.95M, hence the GPU
default (``mass_ops="auto"``). The arithmetic is the same.

Dense models (``nv < 60`` by default, or ``jacobian=dense``) keep MJX's Cholesky: there is nothing to
unroll. ``tamarl_jax.envs.physics.step`` installs these while it traces a step.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import smooth, support

_mjx = {"factor_m": smooth.factor_m, "solve_m": smooth.solve_m, "mul_m": support.mul_m}


def _local_plan(nv: int, parent: tuple, rowadr: tuple, rownnz: tuple, colind: tuple):
    """Static index lists of MJX's three sparse routines for one tree (their loops, in MJX's order)."""
    depth: list[int] = []
    for i in range(nv):
        depth.append(depth[parent[i]] + 1 if parent[i] != -1 else 0)
    # factor_m: per level of the updated row's DoF j (deepest first): a prefix of row i updates row j
    fact: dict[int, list] = {}
    diag_ds: list[int] = []
    for i in range(nv):
        diag_i, start_i = rowadr[i] + rownnz[i] - 1, rowadr[i]
        diag_ds += [diag_i] * rownnz[i]
        for k in range(rownnz[i] - 1):
            adr = start_i + k
            j = colind[adr]
            fact.setdefault(depth[j], []).append((rowadr[j], rownnz[j], diag_i, adr, start_i))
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
    return dict(
        nv=nv, nm=sum(rownnz), fact=[fact[k] for k in sorted(fact, reverse=True)], diag_ds=diag_ds,
        lt=[upd_j[k] for k in sorted(upd_j, reverse=True)], l=[upd_i[k] for k in sorted(upd_i)],
        diag_adr=[rowadr[i] + rownnz[i] - 1 for i in range(nv)], pairs=pairs,
    )  # fmt: skip


@dataclass(frozen=True)
class _Group:
    """Trees of the same shape (one per arm of a type): a local plan and each tree's offsets."""

    plan: dict
    dof: np.ndarray  # [trees, local nv]: global DoF index of each local DoF
    adr: np.ndarray  # [trees, local nM]: global index into M / qLD of each local entry


@functools.lru_cache(maxsize=16)
def _groups(nv: int, parent: tuple, rowadr: tuple, rownnz: tuple, colind: tuple):
    """The DoF forest split into trees (contiguous DoF ranges), trees grouped by shape, and the inverse
    permutations that put the groups' outputs back in MJX's order. A forest whose trees are not
    contiguous is one tree (no grouping, the same arithmetic)."""
    roots = [i for i in range(nv) if parent[i] == -1] + [nv]
    spans = list(zip(roots[:-1], roots[1:], strict=True))
    contiguous = all(a <= parent[i] < b for a, b in spans for i in range(a + 1, b))
    if not contiguous:
        spans = [(0, nv)]
    shapes: dict[tuple, list] = {}
    for a, b in spans:
        r0 = rowadr[a]
        sig = (tuple(parent[i] - a if parent[i] != -1 else -1 for i in range(a, b)),
               tuple(rowadr[i] - r0 for i in range(a, b)), tuple(rownnz[a:b]),
               tuple(colind[k] - a for k in range(r0, rowadr[b - 1] + rownnz[b - 1])))  # fmt: skip
        shapes.setdefault(sig, []).append((a, r0))
    groups = []
    for (par, radr, rnnz, cind), trees in shapes.items():
        plan = _local_plan(len(par), par, radr, rnnz, cind)
        dof = np.array([[a + i for i in range(plan["nv"])] for a, _ in trees])
        adr = np.array([[r0 + k for k in range(plan["nm"])] for _, r0 in trees])
        groups.append(_Group(plan, dof, adr))
    inv_dof = np.argsort(np.concatenate([g.dof.ravel() for g in groups]))
    inv_adr = np.argsort(np.concatenate([g.adr.ravel() for g in groups]))
    return tuple(groups), inv_dof, inv_adr


def groups(m):
    """The cached tree groups of model ``m`` (keyed by its sparsity pattern)."""
    args = (int(m.nv), tuple(int(x) for x in m.dof_parentid), tuple(int(x) for x in m.M_rowadr),
            tuple(int(x) for x in m.M_rownnz), tuple(int(x) for x in m.M_colind))  # fmt: skip
    return _groups(*args)


def _cols(x: jax.Array, index: np.ndarray) -> list:
    """Local entry k of every tree of a group, as a list over k of [..., trees] arrays."""
    g = x[..., index]  # [..., trees, local]
    return [g[..., k] for k in range(index.shape[-1])]


def _assemble(per_group: list, inverse: np.ndarray) -> jax.Array:
    """Lists of [..., trees] columns per group back into one array in MJX's order."""
    flat = [jnp.stack(cols, axis=-1).reshape(cols[0].shape[:-1] + (-1,)) for cols in per_group]
    return jnp.concatenate(flat, axis=-1)[..., inverse]


def _apply_level(x: list, updates) -> list:
    """Add every update of one level, each computed from the values before the level (a scatter-add)."""
    deltas = [(t, fn(x)) for t, fn in updates]
    x = list(x)
    for t, v in deltas:
        x[t] = x[t] + v
    return x


def _factor_local(plan: dict, q: list) -> tuple[list, list]:
    for level in plan["fact"]:
        ups = []
        for b, width, piv, madr, start in level:
            c = q[madr] / q[piv]
            ups += [(b + t, lambda x, c=c, r=start + t: -c * x[r]) for t in range(width)]
        q = _apply_level(q, ups)
    diag = [q[a] for a in plan["diag_adr"]]
    is_diag, dd = set(plan["diag_adr"]), plan["diag_ds"]
    return [q[k] if k in is_diag else q[k] / q[dd[k]] for k in range(len(q))], diag


def _solve_local(plan: dict, qld: list, dinv: list, v: list) -> list:
    for level in plan["lt"]:
        v = _apply_level(v, [(j, lambda y, a=a, i=i: -qld[a] * y[i]) for j, a, i in level])
    v = [v[i] * dinv[i] for i in range(len(v))]
    for level in plan["l"]:
        v = _apply_level(v, [(i, lambda y, a=a, j=j: -qld[a] * y[j]) for i, a, j in level])
    return v


def _mul_local(plan: dict, mm: list, vec: list) -> list:
    out = [mm[plan["diag_adr"][i]] * vec[i] for i in range(len(vec))]
    for i, j, a in plan["pairs"]:  # MJX: all i-updates, then all j-updates
        out[i] = out[i] + mm[a] * vec[j]
    for i, j, a in plan["pairs"]:
        out[j] = out[j] + mm[a] * vec[i]
    return out


def _barrier(per_group: list, on: bool) -> list:
    """The per-tree columns materialised before reassembly when ``on`` (module doc: ``barrier``)."""
    return jax.lax.optimization_barrier(per_group) if on else per_group


def factor_m(m, d, barrier: bool = False):
    """``smooth.factor_m`` for sparse models: qLD and qLDiagInv, straight-line (module doc)."""
    if not support.is_sparse(m):
        return _mjx["factor_m"](m, d)
    grps, inv_dof, inv_adr = groups(m)
    qs, diags = [], []
    for g in grps:
        q, diag = _factor_local(g.plan, _cols(d._impl.M, g.adr))
        qs.append(q)
        diags.append(diag)
    qs, diags = _barrier([qs, diags], barrier)
    qld, diag = _assemble(qs, inv_adr), _assemble(diags, inv_dof)
    return d.tree_replace({"_impl.qLD": qld, "_impl.qLDiagInv": 1.0 / diag})


def solve_m(m, d, x: jax.Array, barrier: bool = False) -> jax.Array:
    """``smooth.solve_m`` for sparse models: inv(L'DL) x, straight-line (module doc)."""
    if not support.is_sparse(m):
        return _mjx["solve_m"](m, d, x)
    grps, inv_dof, _ = groups(m)
    out = [_solve_local(g.plan, _cols(d._impl.qLD, g.adr), _cols(d._impl.qLDiagInv, g.dof), _cols(x, g.dof))
           for g in grps]  # fmt: skip
    return _assemble(_barrier(out, barrier), inv_dof)


def mul_m(m, d, vec: jax.Array, barrier: bool = False) -> jax.Array:
    """``support.mul_m`` for sparse models: M vec, straight-line (module doc)."""
    if not support.is_sparse(m):
        return _mjx["mul_m"](m, d, vec)
    grps, inv_dof, _ = groups(m)
    out = [_mul_local(g.plan, _cols(d._impl.M, g.adr), _cols(vec, g.dof)) for g in grps]
    return _assemble(_barrier(out, barrier), inv_dof)


__all__ = ["factor_m", "groups", "mul_m", "solve_m"]
