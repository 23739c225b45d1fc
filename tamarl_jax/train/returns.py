"""Generalised advantage estimation that keeps terminations and time limits apart.

A time limit is not a termination: when an episode is cut by ``truncated``, the value of the state it
reached still counts (Pardo et al. 2018, "Time limits in reinforcement learning"). The loop therefore
records, for every step, the value of the *next* state before any auto-reset (``next_value``, from
the environment's ``final_global_state``), so the bootstrap is always right without special cases:

    delta_t = r_t + gamma * (1 - done_t) * next_value_t - value_t
    A_t     = delta_t + gamma * lambda * (1 - done_t) * (1 - truncated_t) * A_{t+1}

``done`` (termination) zeroes the bootstrap; ``truncated`` only cuts the trace (the next step belongs
to a fresh episode).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gae(reward, value, next_value, done, truncated, gamma: float, lam: float):
    """Advantages and returns over time-major arrays ``[T, ...]`` (any trailing shape).

    ``done`` and ``truncated`` broadcast against ``reward`` (e.g. ``[T, E, 1]`` against ``[T, E, N]``).
    Returns ``(advantages, returns)`` with ``returns = advantages + value``.
    """
    done = jnp.broadcast_to(done, reward.shape).astype(reward.dtype)
    cut = jnp.maximum(done, jnp.broadcast_to(truncated, reward.shape).astype(reward.dtype))
    delta = reward + gamma * (1.0 - done) * next_value - value

    def body(carry, x):
        d, c = x
        adv = d + gamma * lam * (1.0 - c) * carry
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(reward[0]), (delta, cut), reverse=True)
    return adv, adv + value
