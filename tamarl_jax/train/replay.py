"""Dual experience replay of the off-policy learners (the study's topology-isolation replay).

Every transition goes to exactly one of two fixed-capacity circular pools (:mod:`.buffer`):
*critical* when the configurable rule ``critical_rule`` holds (some arm's topological cost above
``critical_threshold``, a safety intervention, a collision, braid growth; :func:`critical_flags`),
*ordinary* otherwise. Each batch takes ``critical_rows`` rows (``round(pool_mix * batch_size)``) from
the critical pool and the rest from the ordinary one; while one pool is still empty its rows come from
the other (:func:`sample_replay`), so a batch is never drawn from nothing. Without dual replay there is
one pool (``critical`` is None) and every transition goes to it. Pure functions, jit-safe; the replay
lives in the learner state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from tamarl_jax.train import buffer as buf

CRITICAL_RULES = ("cost", "intervention", "collision", "braid")


@struct.dataclass
class Replay:
    ordinary: buf.Buffer
    critical: buf.Buffer | None  # None without dual replay


def init_replay(example, capacity: int, critical_capacity: int | None) -> Replay:
    """Empty pools for items shaped like ``example`` (one transition); no critical pool where
    ``critical_capacity`` is None (no dual replay)."""
    critical = buf.init_buffer(example, critical_capacity) if critical_capacity is not None else None
    return Replay(buf.init_buffer(example, capacity), critical)


def replay_size(r: Replay):
    return r.ordinary.size + (r.critical.size if r.critical is not None else 0)


def add_replay(r: Replay, items, critical) -> Replay:
    """Rows of ``items`` (leaves ``[B, ...]``) into the pool their ``critical [B]`` flag names."""
    if r.critical is None:
        return Replay(buf.add(r.ordinary, items), None)
    return Replay(buf.add(r.ordinary, items, ~critical), buf.add(r.critical, items, critical))


def sample_replay(r: Replay, key, batch_size: int, critical_rows: int):
    """A batch of ``batch_size`` transitions: ``critical_rows`` from the critical pool, the rest from
    the ordinary one; while either pool is empty, its rows are drawn from the other.

    Returns ``(items, from_critical [batch_size] bool, valid)``: ``valid`` is False only while both
    pools are empty (the caller does not learn then).
    """
    if r.critical is None:
        items, ok = buf.sample(r.ordinary, key, batch_size)
        return items, jnp.zeros((batch_size,), bool), ok[0]
    k_crit, k_ord, k_alt = jax.random.split(key, 3)
    k, rest = critical_rows, batch_size - critical_rows
    draws = ((r.critical, k_crit, k), (r.ordinary, k_ord, batch_size), (r.critical, k_alt, rest))
    crit, ordn, alt = (buf.sample(pool, kk, m)[0] for pool, kk, m in draws)
    has_crit, has_ord = r.critical.size > 0, r.ordinary.size > 0
    pick = lambda flag, a, b: jax.tree.map(lambda x, y: jnp.where(flag, x, y), a, b)
    head = pick(has_crit, crit, jax.tree.map(lambda x: x[:k], ordn))
    tail = pick(has_ord, jax.tree.map(lambda x: x[k:], ordn), alt)
    items = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), head, tail)
    from_crit = jnp.concatenate([jnp.broadcast_to(has_crit, (k,)), jnp.broadcast_to(~has_ord, (rest,))])
    return items, from_crit, has_crit | has_ord


def critical_flags(cfg, env_state, next_env_state, cost):
    """[...] bool: the step is topology-critical under ``cfg.critical_rule`` (any listed condition of
    :data:`CRITICAL_RULES`; ``cfg.critical_threshold`` for "cost"). ``cost [..., N]``: each arm's step cost.

    Braid growth compares the reduced word length after the step with the one before it (0 at an
    episode's first step: a state that ended an episode still shows the old episode's metrics).
    """
    m = next_env_state.metrics
    restart = env_state.done | env_state.truncated
    before = jnp.where(restart, 0.0, env_state.metrics["braid_length"])
    tests = {
        "cost": lambda: jnp.any(cost > cfg.critical_threshold, axis=-1),
        "intervention": lambda: m["interventions"] > 0,
        "collision": lambda: m["collisions"] > 0,
        "braid": lambda: m["braid_length"] > before,
    }
    out = jnp.zeros(next_env_state.done.shape, bool)
    for name in cfg.critical_rule:
        out = out | tests[name]()
    return out
