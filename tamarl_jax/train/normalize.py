"""Running mean and variance (Welford / Chan's parallel update) for value normalisation.

MAPPO (Yu et al. 2022) trains its critics on normalised returns: targets are standardised with
running statistics and predictions de-normalised before they enter GAE. Without it, the return scale
of a task with sparse completion bonuses swamps the critic's learning rate.

When the statistics move, a critic's de-normalised predictions move with them unless its output
layer is rescaled (PopArt's "preserving outputs", van Hasselt et al. 2016: :func:`preserve_outputs`).
Without that, a shift of the mean is added at once to every prediction, and where every target
bootstraps on those predictions (episodes cut by time limits) the shift feeds itself: on MPE
``simple_spread`` at learning rate 2e-3 our critic's targets ran from -46 to +4040 although no reward
is positive.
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


def renormalize(old: RunningStats, new: RunningStats, x):
    """Values normalised with ``old`` statistics, re-expressed in ``new`` ones (same real values)."""
    return normalize(new, denormalize(old, x))


def preserve_outputs(dense: dict, old: RunningStats, new: RunningStats) -> dict:
    """PopArt: the output Dense layer's ``{"kernel", "bias"}`` rescaled so that de-normalising its
    outputs with ``new`` gives what de-normalising the old outputs with ``old`` gave."""
    s_old, s_new = jnp.sqrt(old.var + 1e-8), jnp.sqrt(new.var + 1e-8)
    return dict(
        dense,
        kernel=dense["kernel"] * (s_old / s_new),
        bias=(dense["bias"] * s_old + old.mean - new.mean) / s_new,
    )
