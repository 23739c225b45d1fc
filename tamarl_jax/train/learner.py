"""The interface every learner implements, so that one compiled loop drives them all.

A learner is a bundle of pure functions over its own state pytree (parameters, optimiser states,
running statistics, replay buffers: whatever it needs), in the style of optax's
``GradientTransformation``: no classes to subclass, no Python-side mutation.

    init(key)                                   -> state
    act(state, env_state, key)                  -> (Action, extras)   batched over environments
    record(state, env_state, action, extras, next_env_state) -> transition pytree
    update(state, trajectory, last_env_state, key) -> (state, metrics)
    policy(state, env_state, key, deterministic) -> Action            for evaluation

``act`` and ``record`` run at every step of the rollout (``lax.scan``); ``trajectory`` is the stack of
``record``'s outputs, time-major ``[T, E, ...]``. An on-policy learner (MAPPO) records log-probs and
values and updates on the trajectory; an off-policy learner (MASAC, MADDPG) records transitions,
writes them into the replay buffer held in its state and updates from samples of it. The loop knows
nothing of either.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple


class Learner(NamedTuple):
    init: Callable[..., Any]
    act: Callable[..., Any]
    record: Callable[..., Any]
    update: Callable[..., Any]
    policy: Callable[..., Any]


def check_hierarchy(hierarchy: bool, env) -> None:
    """A learned high-level coordinator and the environment must agree: the env's ``learned``
    coordinator waits for the learner's choices, and a learner's choices are ignored by any other."""
    coordinator = env.cfg.coordinator
    if coordinator == "learned" and not hierarchy:
        raise ValueError("the env's coordinator is 'learned' but hierarchy=False: nothing would assign")
    if hierarchy and coordinator != "learned":
        raise ValueError(f"hierarchy=True needs the environment's coordinator 'learned', got {coordinator!r}")
