"""Deterministic evaluation: N fresh episodes, run to their end, the study's columns.

Every episode starts from ``reset`` at the same time and ends (``done`` or ``truncated``) within
``max_steps`` control steps, so one ``lax.scan`` of ``max_steps`` steps sees each end exactly once;
the metrics of each environment are captured at its first end (later steps belong to auto-reset
episodes and are ignored).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tamarl_jax.batching import as_batched
from tamarl_jax.envs.env import MultiArmEnv
from tamarl_jax.train.learner import Learner
from tamarl_jax.train.loop import EPISODE_KEYS


def make_evaluate(env: MultiArmEnv, learner: Learner, num_episodes: int, deterministic: bool = True):
    """``evaluate(learner_state, key) -> {metric: [num_episodes]}`` (one seed; vmap over seeds)."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    steps = env.cfg.max_steps

    def evaluate(learner_state, key):
        k_reset, k_run = jax.random.split(key)
        es = jax.vmap(env.reset)(jax.random.split(k_reset, num_episodes))
        empty = {k: jnp.zeros((num_episodes,), jnp.float32) for k in EPISODE_KEYS}

        def body(carry, k):
            es, captured, seen = carry
            action = learner.policy(learner_state, es, k, deterministic)
            es = jax.vmap(env.step)(es, action)
            first = (es.done | es.truncated) & ~seen
            captured = {m: jnp.where(first, es.metrics[m], captured[m]) for m in captured}
            return (es, captured, seen | first), None

        carry = as_batched((es, empty, jnp.zeros((num_episodes,), bool)))  # (tamarl_jax.batching)
        (_, captured, seen), _ = jax.lax.scan(body, carry, jax.random.split(k_run, steps))
        return {**captured, "ended": seen.astype(jnp.float32)}

    return evaluate


def episode_table_sums(per_episode: dict) -> dict:
    """Per-episode captures ``[..., E]`` -> sums over episodes in :func:`loop.study_metrics`'s form."""
    out = {k: jnp.sum(v, axis=-1) for k, v in per_episode.items() if k in EPISODE_KEYS}
    out["episodes"] = jnp.sum(per_episode["ended"], axis=-1)
    out["success_makespan"] = jnp.sum(per_episode["success"] * per_episode["makespan"], axis=-1)
    return out
