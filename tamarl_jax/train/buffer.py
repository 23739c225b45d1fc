"""A fixed-capacity circular buffer that lives inside a learner's state (jit-safe, pure).

One buffer serves every use: the off-policy learners' replay memory and the topology-critical pool
of the dual experience pool. Items are any pytree with a leading batch axis; ``add`` writes only the
rows selected by a mask (so "keep the critical transitions" is one call), in order, wrapping around;
``sample`` draws uniformly from the slots written so far.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Buffer:
    items: object  # pytree, leaves [capacity, ...]
    position: jnp.ndarray  # () int32: next slot to write
    size: jnp.ndarray  # () int32: slots written (<= capacity)

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.items)[0].shape[0]


def init_buffer(example, capacity: int) -> Buffer:
    """An empty buffer for items shaped like ``example`` (one item, no batch axis)."""
    if capacity < 1:
        raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
    items = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return Buffer(items, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add(buf: Buffer, batch, mask=None) -> Buffer:
    """Append the rows of ``batch`` (leaves ``[B, ...]``) where ``mask [B]`` is True (all if None).

    Rows are written in order at ``position, position + 1, ...`` modulo the capacity; if more than
    ``capacity`` rows are selected, the last ``capacity`` of them survive (as with sequential writes).
    """
    b = jax.tree.leaves(batch)[0].shape[0]
    cap = buf.capacity
    mask = jnp.ones((b,), bool) if mask is None else jnp.asarray(mask, bool)
    rank = jnp.cumsum(mask) - 1  # order among the selected rows
    count = jnp.sum(mask).astype(jnp.int32)
    # Of the selected rows only the last `cap` are kept; the others are sent to an out-of-range slot.
    keep = mask & (rank >= count - cap)
    slot = jnp.where(keep, (buf.position + rank) % cap, cap)
    items = jax.tree.map(lambda store, x: store.at[slot].set(x, mode="drop"), buf.items, batch)
    return Buffer(items, (buf.position + count) % cap, jnp.minimum(buf.size + count, cap).astype(jnp.int32))


def sample(buf: Buffer, key, batch_size: int):
    """``batch_size`` items drawn uniformly (with replacement) from the written slots, and a validity
    flag ``[batch_size]`` that is False for every row while the buffer is still empty."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda x: x[idx], buf.items), jnp.broadcast_to(buf.size > 0, (batch_size,))
