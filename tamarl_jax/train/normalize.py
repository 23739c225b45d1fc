"""Running mean and variance (Welford / Chan's parallel update) for value normalisation.

MAPPO (Yu et al. 2022) trains its critics on normalised returns: targets are standardised with
running statistics and predictions de-normalised before they enter GAE. Without it, the return scale
of a task with sparse completion bonuses swamps the critic's learning rate.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningStats:
    mean: jnp.ndarray
    var: jnp.ndarray
    count: jnp.ndarray


def init_stats(shape=()) -> RunningStats:
    return RunningStats(jnp.zeros(shape), jnp.ones(shape), jnp.full(shape, 1e-4, jnp.float32))


def update_stats(s: RunningStats, x: jnp.ndarray, weight=None) -> RunningStats:
    """Fold a batch ``x [..., *shape]`` (optionally weighted 0/1 per element) into the statistics."""
    w = jnp.ones_like(x) if weight is None else jnp.broadcast_to(weight, x.shape).astype(x.dtype)
    axes = tuple(range(x.ndim - s.mean.ndim))
    n = jnp.sum(w, axis=axes)
    safe = jnp.maximum(n, 1e-8)
    mean = jnp.sum(w * x, axis=axes) / safe
    var = jnp.sum(w * (x - mean) ** 2, axis=axes) / safe
    total = s.count + n
    delta = mean - s.mean
    new_mean = s.mean + delta * n / total
    m2 = s.var * s.count + var * n + delta**2 * s.count * n / total
    return RunningStats(new_mean, m2 / total, total)


def normalize(s: RunningStats, x):
    return (x - s.mean) / jnp.sqrt(s.var + 1e-8)


def denormalize(s: RunningStats, x):
    return x * jnp.sqrt(s.var + 1e-8) + s.mean
