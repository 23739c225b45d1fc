"""The children-to-parent sums of MJX's tree scans as gathers instead of scatter-adds (``tree_ops="gather"``).

Why: ``scan.body_tree(..., reverse=True)`` (subtree masses and centres of mass in ``com_pos``, composite
inertias in ``crb``, the body forces of ``rne``) adds each level's results into their parents with
``jax.ops.segment_sum``, a scatter-add, once per level of the tree: 13 levels for an arm of 12 links, so
dozens of scatters per physics step. A scatter-add ends XLA's fusions on a GPU (it is its own kernel).
The parent of every body is known when the model is built, so the same sums can be written as static
gathers: for every parent, its first child, plus its second child where it has one, and so on (as many
gathers as the most children any parent has, usually one; the world body, parent of every arm's base,
has the most). Gathers fuse with the arithmetic around them. The terms are MJX's; only the order of
additions where several children meet one parent may differ from the scatter's (unspecified) order, so
results agree to float rounding (``tests/envs/test_physics.py``).

``tamarl_jax.envs.physics.step`` installs :func:`segment_sum` in place of ``jax.ops.segment_sum`` inside
MJX's ``scan`` module while it traces a step (``SceneConfig.tree_ops``). Segment ids that are not a
static numpy array (never the case in ``body_tree``) go to ``jax.ops.segment_sum`` unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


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
