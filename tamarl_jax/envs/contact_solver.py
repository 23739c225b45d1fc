"""MuJoCo's frictionless soft-contact problem solved exactly in contact space (``solver_loop="exact"``).

Why: the scene's only constraint rows are frictionless contacts (condim 1; no joint limits, no
equality constraints, no friction loss), at most ``max_contact_points`` of them (8 on ``simple``, 20 on
``complex``). MuJoCo's solvers find the constrained acceleration by minimising, over ``qacc``,

    0.5 (qacc - qacc_smooth)' M (qacc - qacc_smooth) + sum_i 0.5 D_i min(0, J_i qacc - aref_i)^2

iteratively: MJX's CG runs ``iterations`` (3) passes, each with a sparse solve with M, a product with M
and a line search, and stops short of the optimum. At the optimum ``M (qacc - qacc_smooth) = J' f`` with
``f = -D min(0, J qacc - aref)``, so the contact forces ``f`` solve the linear complementarity problem

    f >= 0,   w = A f + b >= 0,   f' w = 0,   A = J M^-1 J' + diag(1 / D),   b = J qacc_smooth - aref

of size ``nefc``, and ``qacc = qacc_smooth + M^-1 J' f``. Here one sparse solve with ``nefc``
right-hand sides gives ``M^-1 J'`` (the same sequence of tree levels as one solve), and the LCP (A is
symmetric positive definite) is solved by the primal-dual active-set method: guess the set S of
pushing contacts, solve ``A_SS f_S = -b_S`` with the others at zero (a Cholesky solve written out
entry by entry, :func:`spd_solve`), move every contact with
``f_i < 0`` out of S and every one with ``w_i < 0`` into it, repeat. When the set repeats, ``f`` is the
exact optimum of MuJoCo's problem (float rounding aside), not an approximation of it: the same physics
as a converged MuJoCo solver, at a fixed cost with no loop. ``passes`` bounds the repetitions (the
scene's ``iterations``); :func:`lcp` also returns whether the set had settled, which
``benchmarks/contact_solver_probe.py`` counts on rollouts and the tests check against a float64
brute-force reference and MJX's own CG run to convergence. :func:`solve` records it in MJX's
``solver_niter``: ``iterations`` where the set settled, ``iterations + 1`` where it had not (the
forces are then the last pass's, clipped at zero, not the optimum); the environment counts those
physics steps in its ``unsettled`` metric, so that a run says how often its contact forces were not
exact.

Speed (one H100, batch 16384, ``benchmarks/RESULTS.md`` session 22): with a batched cuSOLVER Cholesky
per pass and MJX's scatter-based ``solve_m`` this solve was no faster than CG-3 on ``simple`` (2.13M
physics steps/s against 1.94M) and half as fast on ``complex`` (0.35M against 0.69M); with the
Cholesky written out (:func:`spd_solve`) and the straight-line M routines of :mod:`.mass_matrix` it
runs ``simple`` at 2.99M and ``complex`` at 0.83M.

Rows that MJX pads for contacts out of range have ``J = 0`` and ``aref = 0``, so ``b = 0`` and their
force stays 0. Models with other rows (limits, equalities, friction, condim > 1) are refused.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
from mujoco.mjx._src import smooth


def spd_solve(a: jax.Array, r: jax.Array) -> jax.Array:
    """``a^-1 r`` for a small symmetric positive definite ``a`` [n, n]: Cholesky written out entry by entry.

    Straight-line code (n is static and small), so that XLA fuses it into elementwise work per
    environment instead of calling a batched dense solver per pass.
    """
    n = r.shape[-1]
    low: dict[tuple[int, int], jax.Array] = {}
    for j in range(n):
        s = a[..., j, j] - sum(low[j, k] * low[j, k] for k in range(j))
        low[j, j] = jnp.sqrt(s)
        inv = 1.0 / low[j, j]
        for i in range(j + 1, n):
            low[i, j] = (a[..., i, j] - sum(low[i, k] * low[j, k] for k in range(j))) * inv
    y: list = []
    for i in range(n):
        y.append((r[..., i] - sum(low[i, k] * y[k] for k in range(i))) / low[i, i])
    x: list = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[k, i] * x[k] for k in range(i + 1, n))) / low[i, i]
    return jnp.stack(x, axis=-1)


def lcp(a: jax.Array, b: jax.Array, passes: int) -> tuple[jax.Array, jax.Array]:
    """(f, settled): the primal-dual active-set solution of ``f >= 0, a f + b >= 0, f'(a f + b) = 0``.

    ``a`` [n, n] symmetric positive definite, ``b`` [n]. ``passes`` dense solves; ``settled`` is True
    when the last pass left the active set unchanged and feasible, i.e. ``f`` is the exact solution.
    """
    n = b.shape[-1]
    eye = jnp.eye(n, dtype=a.dtype)
    active = b < 0
    f = jnp.zeros_like(b)
    settled = jnp.asarray(False)
    for _ in range(passes):
        m = active.astype(a.dtype)
        a_s = a * m[:, None] * m[None, :] + eye * (1.0 - m)
        f = spd_solve(a_s, -b * m)
        w = a @ f + b
        nxt = jnp.where(active, f > 0, w < 0)
        settled = jnp.all(nxt == active)
        active = nxt
    return jnp.maximum(f, 0.0), settled


def check_model(m: mjx.Model, d: mjx.Data) -> None:
    """Raise unless every constraint row of ``d`` is a frictionless contact (what :func:`solve` handles)."""
    impl = d._impl
    others = {"equality": impl.ne, "friction loss": impl.nf, "joint/tendon limit": impl.nl}
    bad = [k for k, v in others.items() if v]
    dims = set(int(x) for x in impl.contact.dim)
    if bad or dims - {1} or impl.nefc != impl.ncon:
        raise ValueError(
            "solver_loop='exact' solves frictionless contacts only (condim 1, no limits, equalities or "
            f"friction loss); this model has rows for {bad or 'none of those'} and contact dims "
            f"{sorted(dims)}: use solver_loop='unrolled'"
        )
    if m.opt.iterations < 1:
        raise ValueError("solver_loop='exact' needs iterations >= 1 (its active-set passes)")


def contact_system(m: mjx.Model, d: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(A, b, M^-1 J') of the contact LCP (module doc) at ``d`` after ``fwd_acceleration``."""
    j = d._impl.efc_J  # [nefc, nv]
    minv_jt = jax.vmap(lambda row: smooth.solve_m(m, d, row))(j)  # [nefc, nv]: rows of M^-1 J'
    r = 1.0 / jnp.maximum(d._impl.efc_D, mujoco.mjMINVAL)
    a = j @ minv_jt.T + jnp.diag(r)
    a = 0.5 * (a + a.T)
    b = j @ d.qacc_smooth - d._impl.efc_aref
    return a, b, minv_jt


def solve(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Stand-in for ``mjx._src.solver.solve``: qacc, qfrc_constraint and efc_force at the exact optimum."""
    check_model(m, d)
    a, b, minv_jt = contact_system(m, d)
    passes = int(m.opt.iterations)
    f, settled = lcp(a, b, passes)
    niter = jnp.where(settled, passes, passes + 1).astype(d._impl.solver_niter.dtype)
    return d.tree_replace({
        "qacc": d.qacc_smooth + minv_jt.T @ f,
        "qfrc_constraint": d._impl.efc_J.T @ f,
        "_impl.efc_force": f,
        "_impl.solver_niter": niter,  # iterations + 1: the active set had not settled (module doc)
    })  # fmt: skip


def unsettled(m: mjx.Model, d: mjx.Data) -> jax.Array:
    """Bool: the last :func:`solve` on ``d`` ended with an unsettled active set (inexact forces)."""
    return d._impl.solver_niter > m.opt.iterations


__all__ = ["check_model", "contact_system", "lcp", "solve", "spd_solve", "unsettled"]
