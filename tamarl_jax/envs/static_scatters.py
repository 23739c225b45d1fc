"""MJX's scatters whose indices are fixed when the model is built, as gathers (``scatters="gather"``).

Why: a scatter ends XLA's fusions on a GPU (it is a kernel of its own), and MJX's step has dozens whose
indices are static numpy arrays (82 in the CPU-compiled ``simple`` step, 2 left with these; the command
is in ``benchmarks/RESULTS.md``, session 28), most of them inside the tree scans that run level after
level down or up each arm (13 levels for an arm of 12 links), on the step's critical path:

- ``scan.body_tree(..., reverse=True)`` (subtree masses and centres of mass in ``com_pos``, composite
  inertias in ``crb``, body forces in ``rne``, the contact Jacobians' body masks) adds each level's
  results into their parents with ``jax.ops.segment_sum``, a scatter-add per level. :func:`segment_sum`:
  for every parent its first child, plus its second where it has one, and so on (as many gathers as the
  most children any parent has; the world body, parent of every arm's base, has the most).
- ``math.axis_angle_to_quat`` (every hinge, every level of ``kinematics``) builds its quaternion with
  ``jnp.insert``, which lowers to a scatter and a scatter-add. :func:`axis_angle_to_quat` concatenates.
- ``support.make_m`` (``crb``) adds the armature onto M's diagonal with ``.at[diag].add``.
  :func:`make_m` adds a gathered vector (zero off the diagonal).

The terms are MJX's; only the order of additions where several children meet one parent may differ from
the scatter's (unspecified) order, so results agree to float rounding (``tests/envs/test_contact_solver.py``).
``tamarl_jax.envs.physics.step`` installs these inside MJX's ``scan`` and ``smooth`` modules while it traces
a step (``SceneConfig.scatters``). Ids that are not a static numpy array go to MJX's code unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import support as _mjx_support


def _layers(segment_ids: np.ndarray, num_segments: int) -> list[np.ndarray]:
    """Source rows per segment, as layers: layer j holds each segment's j-th row (-1 where it has none)."""
    rows = [np.nonzero(segment_ids == s)[0] for s in range(num_segments)]
    depth = max((len(r) for r in rows), default=0)
    return [np.array([r[j] if len(r) > j else -1 for r in rows], dtype=np.int64) for j in range(depth)]


def _take_rows(x: jax.Array, rows: np.ndarray) -> jax.Array:
    """``x[rows]`` with -1 rows zero; a contiguous run of rows is a slice (no gather at all)."""
    valid = rows >= 0
    idx = np.where(valid, rows, 0)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        part = x[int(idx[0]) : int(idx[0]) + idx.size]
    else:
        part = jnp.take(x, jnp.asarray(idx), axis=0)
    if not valid.all():
        part = jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), part, jnp.zeros((), x.dtype))
    return part


def segment_sum(data: jax.Array, segment_ids, num_segments: int | None = None, **kwargs) -> jax.Array:
    """``jax.ops.segment_sum(data, segment_ids, num_segments)`` as static gathers and additions.

    Out-of-range ids are dropped, as ``segment_sum`` drops them."""
    if kwargs or num_segments is None or not isinstance(segment_ids, np.ndarray):
        return jax.ops.segment_sum(data, segment_ids, num_segments, **kwargs)
    layers = _layers(np.asarray(segment_ids, dtype=np.int64), int(num_segments))
    if not layers:
        return jnp.zeros((int(num_segments),) + data.shape[1:], data.dtype)
    out = _take_rows(data, layers[0])
    for rows in layers[1:]:
        out = out + _take_rows(data, rows)
    return out


def axis_angle_to_quat(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """MJX's ``math.axis_angle_to_quat`` (the same two products), without ``jnp.insert``'s scatter."""
    s, c = jnp.sin(angle * 0.5), jnp.cos(angle * 0.5)
    return jnp.concatenate([jnp.reshape(c, (1,)), axis * s])


def add_at(x: jax.Array, idx: np.ndarray, values: jax.Array) -> jax.Array:
    """``x.at[idx].add(values)`` for static, distinct ``idx``, as a gather of ``values`` padded with 0."""
    idx = np.asarray(idx, dtype=np.int64)
    if len(set(idx.tolist())) != idx.size:
        return x.at[idx].add(values)
    where = np.full(x.shape[0], idx.size, dtype=np.int64)  # row idx.size of the padded values is 0
    where[idx] = np.arange(idx.size)
    padded = jnp.concatenate([values, jnp.zeros((1,) + values.shape[1:], values.dtype)])
    return x + jnp.take(padded, jnp.asarray(where), axis=0)


def make_m(m, a: jax.Array, b: jax.Array, d: jax.Array | None = None) -> jax.Array:
    """MJX's ``support.make_m`` (M = a b' + diag(d) in M's layout); the sparse case adds ``d`` by gather."""
    if not _mjx_support.is_sparse(m):
        return _mjx_support.make_m(m, a, b, d)
    i = np.repeat(np.arange(m.nv), m.M_rownnz)
    qm = jax.vmap(jnp.dot)(jnp.take(a, i, axis=0), jnp.take(b, m.M_colind, axis=0))
    if d is not None:
        qm = add_at(qm, m.M_rowadr + m.M_rownnz - 1, d)
    return qm
