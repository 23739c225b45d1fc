"""One MJX physics step with the scene's constraint solver (``solver_loop``), mass-matrix routines
(``mass_ops``), static-index scatters (``scatters``), tree scans (``tree_scans``) and point Jacobians
(``point_jacobians``: contact rows and applied forces from a static table by default,
:mod:`.point_jacobians`), swapped into MJX's pipeline while the step is traced.

``solver_loop="exact"`` (default) replaces MJX's iterative solver by the exact contact-space solution of
the same problem (:mod:`.contact_solver`; frictionless contacts only, which is all the scene has).
``mass_ops="unrolled"`` (``"auto"``: ``"unrolled_barrier"`` on a GPU) replaces MJX's scatter-based
sparse factor / solve / multiply by M with the same arithmetic written out per environment
(:mod:`.mass_matrix`; the barrier added 1.2x more on one H200, session 32). Together, on
one H100 at batch 16384: ``simple`` 2.99M physics steps/s against 1.94M for MJX's CG-3 with the
unrolled loop below, ``complex`` 0.83M against 0.68M, and contact forces at the optimum of MuJoCo's problem
where CG-3 stopped far from it (``benchmarks/contact_solver_probe.py``; ``benchmarks/RESULTS.md``,
session 22). ``scatters="gather"`` replaces the scatters whose indices are fixed when the model is built
(the tree scans' children-to-parent sums, the hinge quaternions of ``kinematics``, the armature on M's
diagonal) by gathers (:mod:`.static_scatters`): 80 of the 82 scatters of the CPU-compiled ``simple`` step
gone, yet 6% slower on one H200 (2.84M against 3.02M physics steps/s at batch 16384) and 10% on a CPU, so the
default keeps MJX's (``"mjx"``; ``benchmarks/RESULTS.md``, sessions 28-29).

``solver_loop="unrolled"``: MJX's CG/Newton solver (``mujoco.mjx._src.solver.solve``) runs its
``iterations`` in a ``lax.while_loop`` that stops on a tolerance. Under ``vmap`` that loop runs until
the slowest environment of the batch is done, masking the others, so a batch of thousands pays the full
``iterations`` at (almost) every step anyway; and on a GPU every trip of an XLA while loop ends the
fusions around it and sends the predicate to the host. Tracing the same body ``iterations`` times in
straight-line code, each trip applied only where the stock loop's condition still holds, computes the
same thing without the loop: bit-identical to ``mjx.step`` on CPU (``tests/envs/test_physics.py``),
and on one H100 (``simple``, batch 16384, 3 iterations) 1.96M against 1.21M physics steps/s, with
GPU differences from ``mjx.step`` smaller than those a 1e-6 rad change of the initial joint positions
makes over the same 20 steps (``benchmarks/solver_loop_probe.py``; ``benchmarks/RESULTS.md``).

How: while ``mjx.step`` is traced, names inside MJX's modules are swapped (the solver module's ``jax``
for a view whose ``lax.while_loop`` is the unrolled loop; the forward module's ``solver`` for a view
whose ``solve`` is the exact one; ``smooth.factor_m``, ``smooth.solve_m`` and ``support.mul_m``; the
scan module's ``jax`` for a view whose ``ops.segment_sum`` is the gathered one; ``smooth``'s ``math``
and ``support`` for views with the gathered quaternion and ``make_m``; with ``tree_scans="barrier"``
the scan module's ``body_tree``, for one whose per-level ``_nvmap`` ends in a barrier; with
``point_jacobians="table"`` ``constraint._efc_contact_frictionless`` and ``support.xfrc_accumulate``),
and swapped back afterwards.
This touches private MJX modules, so it is checked: if a step with constraint
rows is traced and the replacement was never called (a changed MJX), the step raises instead of
silently falling back; the pinned mujoco-mjx version is the one it was tested with.
``solver_loop="while"`` is stock ``mjx.step``'s solver loop (and, with ``mass_ops="mjx"``,
``point_jacobians="mjx"``, stock ``mjx.step``). ``"unrolled_all"`` also unrolls the line search's
``ls_iterations`` trips (MJX runs them as a ``scan`` of ``lax.cond``s, another XLA loop per solver
iteration); equal on CPU to float32 rounding (at most 2.2e-8 rad after 40 steps: the straight-line
code fuses differently); on one H100 it was 2% faster than ``"unrolled"`` on simple and no faster on
complex.
"""

from __future__ import annotations

import contextlib
import functools
import threading

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
from mujoco.mjx._src import constraint as _mjx_constraint
from mujoco.mjx._src import forward as _mjx_forward
from mujoco.mjx._src import scan as _mjx_scan
from mujoco.mjx._src import smooth, support
from mujoco.mjx._src import solver as _mjx_solver

from tamarl_jax.envs import contact_solver, mass_matrix, point_jacobians, static_scatters
from tamarl_jax.envs.scene_config import MASS_OPS, POINT_JACOBIANS, SCATTERS, SOLVER_LOOPS, TREE_SCANS

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_LOCK = threading.RLock()  # the swap is module-global: one trace at a time goes through it


class _View:
    """``target`` with some attributes replaced (a read-only stand-in for a module)."""

    def __init__(self, target, **overrides):
        self._target, self._overrides = target, overrides

    def __getattr__(self, name):
        return self._overrides[name] if name in self._overrides else getattr(self._target, name)


def unrolled_while_loop(n: int, calls: list | None = None):
    """A ``lax.while_loop`` stand-in: ``n`` traced bodies, each kept only where ``cond`` held before it.

    Equal to ``lax.while_loop(cond, body, init)`` whenever the loop would stop within ``n`` trips (MJX's
    solver loop always does: its condition includes ``iterations``). ``calls`` records each use.
    """

    def while_loop(cond, body, init):
        if calls is not None:
            calls.append(n)
        x = init
        for _ in range(n):
            go = cond(x)
            y = body(x)
            x = jax.tree_util.tree_map(lambda new, old, go=go: jnp.where(go, new, old), y, x)
        return x

    return while_loop


def unrolled_while_loop_scan(cond_fun, body_fun, init_val, max_iter: int):
    """MJX's ``_while_loop_scan`` (a ``scan`` of ``max_iter`` trips, each a ``lax.cond`` that runs the
    body while ``cond_fun`` held after the previous trip) as ``max_iter`` straight-line trips. Under
    ``vmap`` the ``cond`` is a select of both branches anyway, so this is the same arithmetic."""
    val, go = init_val, cond_fun(init_val)
    for _ in range(max_iter):
        new = body_fun(val)
        go_new = cond_fun(new)
        val = jax.tree_util.tree_map(lambda a, b, go=go: jnp.where(go, a, b), new, val)
        go = go & go_new
    return val


@contextlib.contextmanager
def _patched(module, **names):
    """While inside, ``module``'s attributes ``names`` are replaced (under the lock), then put back."""
    with _LOCK:
        saved = {k: getattr(module, k) for k in names}
        for k, v in names.items():
            setattr(module, k, v)
        try:
            yield
        finally:
            for k, v in saved.items():
                setattr(module, k, v)


@contextlib.contextmanager
def _unrolled_solver(n: int, calls: list, line_search: bool = False):
    """While inside, MJX's solver traces unrolled loops: its iterations, and with ``line_search`` also
    the trips of every line search. ``calls`` gets ``n`` per solver loop and ``"ls"`` per line search."""

    def line_search_scan(*args):
        calls.append("ls")
        return unrolled_while_loop_scan(*args)

    names = dict(jax=_View(jax, lax=_View(jax.lax, while_loop=unrolled_while_loop(n, calls))))
    if line_search:
        names["_while_loop_scan"] = line_search_scan
    with _patched(_mjx_solver, **names):
        yield


@contextlib.contextmanager
def _exact_solver(calls: list):
    """While inside, MJX's forward pass calls :func:`.contact_solver.solve` in place of its solver."""

    def solve(m, d):
        calls.append("exact")
        return contact_solver.solve(m, d)

    with _patched(_mjx_forward, solver=_View(_mjx_solver, solve=solve)):
        yield


def _counted(fn, calls: list):
    """``fn``, appending its name to ``calls`` each time it is called (i.e. traced)."""

    def wrapped(*args, **kwargs):
        calls.append(fn.__name__)
        return fn(*args, **kwargs)

    return wrapped


@contextlib.contextmanager
def _mass_ops(kind: str, calls: list):
    """While inside (``kind`` "unrolled" or "unrolled_barrier", or "auto" on a GPU:
    :func:`resolve_mass_ops`), MJX's sparse M routines are those of :mod:`.mass_matrix`; ``calls`` gets
    each one's name when it is traced."""
    kind = resolve_mass_ops(kind)
    if kind == "mjx":
        yield
        return

    barrier = kind == "unrolled_barrier"

    def routine(name: str):
        fn = getattr(mass_matrix, name)
        return _counted(functools.wraps(fn)(functools.partial(fn, barrier=barrier)), calls)

    with (
        _patched(smooth, factor_m=routine("factor_m"), solve_m=routine("solve_m")),
        _patched(support, mul_m=routine("mul_m")),
    ):
        yield


@contextlib.contextmanager
def _scatters(kind: str, calls: list):
    """While inside (``kind`` "gather"), MJX's static-index scatters are those of :mod:`.static_scatters`:
    the tree scans' ``segment_sum`` (``scan``), the hinge quaternion and ``make_m`` (``smooth``);
    ``calls`` gets each one's name when it is traced."""
    if resolve_scatters(kind) == "mjx":
        yield
        return

    ops = _View(jax.ops, segment_sum=_counted(static_scatters.segment_sum, calls))
    math = _View(smooth.math, axis_angle_to_quat=_counted(static_scatters.axis_angle_to_quat, calls))
    sup = _View(smooth.support, make_m=_counted(static_scatters.make_m, calls))
    with _patched(_mjx_scan, jax=_View(jax, ops=ops)), _patched(smooth, math=math, support=sup):
        yield


@contextlib.contextmanager
def _tree_scans(kind: str, calls: list):
    """While inside (``kind`` "barrier"), the inputs of MJX's ``scan.body_tree`` and each tree level's
    results pass an ``optimization_barrier``, so that the levels and the reassembly read stored results
    and no fusion can recompute a body's ancestors (or all bodies' inputs) for every output element (the
    pattern that the mass-matrix barrier, 1.2x on a GPU, was aimed at; session 33 on one H100, levels
    only: 1.03x). ``calls`` gets "body_tree" each time a scan is traced. ``scan.flat`` (no levels) is
    untouched."""
    if resolve_tree_scans(kind) == "mjx":
        yield
        return

    stock_nvmap, stock_tree = _mjx_scan._nvmap, _mjx_scan.body_tree

    def nvmap(f, *args):
        return jax.lax.optimization_barrier(stock_nvmap(f, *args))

    def body_tree(m, f, in_types, out_types, *args, **kwargs):
        calls.append("body_tree")
        # the scanned inputs too: rne's per-body forces, computed for all bodies by one vmap, were
        # fused into each level's gather and recomputed there (session 33's H100 profile)
        # (traced arrays only: numpy inputs such as kinematics' joint types steer Python branches)
        leaves, tree = jax.tree.flatten(args)
        traced = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array)]
        fenced = jax.lax.optimization_barrier([leaves[i] for i in traced])
        for i, x in zip(traced, fenced, strict=True):
            leaves[i] = x
        args = jax.tree.unflatten(tree, leaves)
        with _patched(_mjx_scan, _nvmap=nvmap):  # body_tree's one per-level vmap
            return stock_tree(m, f, in_types, out_types, *args, **kwargs)

    with _patched(_mjx_scan, body_tree=body_tree):
        yield


@contextlib.contextmanager
def _point_jacobians(kind: str, calls: list):
    """While inside (``kind`` "table"), MJX's frictionless contact rows and applied body forces are
    those of :mod:`.point_jacobians`; ``calls`` gets each one's name when it is traced."""
    if resolve_point_jacobians(kind) == "mjx":
        yield
        return
    rows = _counted(point_jacobians.efc_contact_frictionless, calls)
    xfrc = _counted(point_jacobians.xfrc_accumulate, calls)
    with _patched(_mjx_constraint, _efc_contact_frictionless=rows), _patched(support, xfrc_accumulate=xfrc):
        yield


def resolve_point_jacobians(kind: str) -> str:
    """``kind``, checked."""
    if kind not in POINT_JACOBIANS:
        raise ValueError(f"point_jacobians must be one of {POINT_JACOBIANS}, got {kind!r}")
    return kind


def resolve_tree_scans(kind: str) -> str:
    """``kind``, checked (no ``"auto"``: levels-only, the barrier gave 1.03x on one H100; with the
    inputs fenced too it is not measured on a GPU)."""
    if kind not in TREE_SCANS:
        raise ValueError(f"tree_scans must be one of {TREE_SCANS}, got {kind!r}")
    return kind


@contextlib.contextmanager
def routines(scene_cfg):
    """While inside, MJX's M routines, static-index scatters and tree scans are those ``scene_cfg`` (a
    :class:`SceneConfig`) names: for tracing parts of a step (``benchmarks/physics_phases.py``)."""
    with (
        _mass_ops(scene_cfg.mass_ops, []),
        _scatters(scene_cfg.scatters, []),
        _tree_scans(scene_cfg.tree_scans, []),
        _point_jacobians(scene_cfg.point_jacobians, []),
    ):
        yield


def resolve_scatters(kind: str) -> str:
    """``kind``, checked (no ``"auto"``: gathers were slower on both platforms measured)."""
    if kind not in SCATTERS:
        raise ValueError(f"scatters must be one of {SCATTERS}, got {kind!r}")
    return kind


def resolve_mass_ops(kind: str, backend: str | None = None) -> str:
    """``"auto"`` is ``"unrolled_barrier"`` on a GPU (1.4x MJX's routines, and 1.2x more from the
    barrier, ``benchmarks/RESULTS.md`` sessions 22 and 32) and ``"mjx"`` elsewhere (the straight-line
    code is slower to compile and, on a CPU, to run); other values are checked and returned."""
    if kind not in MASS_OPS:
        raise ValueError(f"mass_ops must be one of {MASS_OPS}, got {kind!r}")
    if kind != "auto":
        return kind
    return "unrolled_barrier" if (backend or jax.default_backend()) == "gpu" else "mjx"


def scene_step(model: mjx.Model, data: mjx.Data, scene_cfg) -> mjx.Data:
    """:func:`step` with the options of ``scene_cfg`` (a :class:`SceneConfig`): the one call every
    rollout uses, so that a new physics option reaches all of them."""
    return step(model, data, scene_cfg.solver_loop, scene_cfg.mass_ops, scene_cfg.scatters,
                scene_cfg.tree_scans, scene_cfg.point_jacobians)  # fmt: skip


def step(model: mjx.Model, data: mjx.Data, solver_loop: str = "exact", mass_ops: str = "auto",
         scatters: str = "mjx", tree_scans: str = "mjx",
         point_jacobians: str = "table") -> mjx.Data:  # fmt: skip
    """``mjx.step(model, data)``, with the solver loop as ``solver_loop`` says, MJX's sparse
    mass-matrix routines as ``mass_ops`` says, its static-index scatters as ``scatters`` says, its
    body-tree scans as ``tree_scans`` says and the point Jacobians of its contact rows and applied forces
    as ``point_jacobians`` says (module doc)."""
    if solver_loop not in SOLVER_LOOPS:
        raise ValueError(f"solver_loop must be one of {SOLVER_LOOPS}, got {solver_loop!r}")
    mass_ops, scatters = resolve_mass_ops(mass_ops), resolve_scatters(scatters)
    tree_scans, point_jac = resolve_tree_scans(tree_scans), resolve_point_jacobians(point_jacobians)
    calls: list = []
    scatter_calls: list = []
    tree_calls: list = []
    jac_calls: list = []
    with (
        _mass_ops(mass_ops, calls),
        _scatters(scatters, scatter_calls),
        _tree_scans(tree_scans, tree_calls),
        _point_jacobians(point_jac, jac_calls),
    ):
        out = _step(model, data, solver_loop)
    if point_jac == "table":
        want = {"xfrc_accumulate"} | (
            {"efc_contact_frictionless"} if (data._impl.contact.dim == 1).any() else set()
        )
        if missing := want - set(jac_calls):
            raise RuntimeError(
                f"point_jacobians='table': MJX's step did not call {sorted(missing)} while tracing (a "
                "mujoco-mjx other than the pinned one?); use point_jacobians='mjx'"
            )
    if tree_scans == "barrier" and not tree_calls:
        raise RuntimeError(
            "tree_scans='barrier': MJX's step did not call scan.body_tree while tracing (a mujoco-mjx other "
            "than the pinned one?); use tree_scans='mjx'"
        )
    if scatters == "gather":
        hinges = (model.jnt_type == _HINGE).any()
        want = {"segment_sum", "make_m"} | ({"axis_angle_to_quat"} if hinges else set())
        if missing := want - set(scatter_calls):
            raise RuntimeError(
                f"scatters='gather': MJX's step did not call {sorted(missing)} while tracing (a mujoco-mjx "
                "other than the pinned one?); use scatters='mjx'"
            )
    if mass_ops.startswith("unrolled") and support.is_sparse(model) and "factor_m" not in calls:
        raise RuntimeError(
            f"mass_ops={mass_ops!r}: MJX's step did not call smooth.factor_m while tracing (a mujoco-mjx "
            "other than the pinned one?); use mass_ops='mjx'"
        )
    return out


def _step(model: mjx.Model, data: mjx.Data, solver_loop: str) -> mjx.Data:
    if solver_loop == "while":
        return mjx.step(model, data)
    calls: list = []
    if solver_loop == "exact":
        with _exact_solver(calls):
            out = mjx.step(model, data)
        if data._impl.efc_J.size > 0 and not calls:
            raise RuntimeError(
                "solver_loop='exact': MJX's forward pass did not call solver.solve while tracing this step "
                "(a mujoco-mjx other than the pinned one?); use solver_loop='while'"
            )
        return out
    n = int(model.opt.iterations)
    with _unrolled_solver(n, calls, line_search=solver_loop == "unrolled_all"):
        out = mjx.step(model, data)
    has_rows = data._impl.efc_J.size > 0
    missing = []
    if has_rows and n > 1 and n not in calls:
        missing.append("jax.lax.while_loop")
    if has_rows and solver_loop == "unrolled_all" and "ls" not in calls:
        missing.append("_while_loop_scan")
    if missing:
        raise RuntimeError(
            f"solver_loop={solver_loop!r}: MJX's solver did not call {' or '.join(missing)} while tracing "
            "this step, so the unrolled loop did not apply (a mujoco-mjx other than the pinned one?); use "
            "solver_loop='while'"
        )
    return out


__all__ = [
    "MASS_OPS",
    "POINT_JACOBIANS",
    "SOLVER_LOOPS",
    "SCATTERS",
    "TREE_SCANS",
    "resolve_mass_ops",
    "resolve_point_jacobians",
    "resolve_scatters",
    "resolve_tree_scans",
    "routines",
    "scene_step",
    "step",
    "unrolled_while_loop",
    "unrolled_while_loop_scan",
]
