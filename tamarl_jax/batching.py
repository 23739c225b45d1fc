"""``as_batched``: a loop carry that ``vmap`` treats as batched from the first trace of the loop body.

Under ``vmap``, ``lax.scan`` (and ``fori_loop``) must know which carry leaves are batched before it
batches its body. A leaf that starts unbatched (a constant: a zero counter, an optimiser step count,
an empty replay pool) and that the body makes batched has the batching rule batch the whole body again,
once per round of such promotions. For ``vmap(train)`` over seeds of ``tiny`` TA-MAPPO, MASAC or
MADDPG, bodies of over 2000 equations (the update with its rollout, the environment's substep) were
batched 14 times, 4 with ``as_batched``; ``vmap(env.step)`` batched its physics substep twice, now once
(jax 0.10.2; ``benchmarks/trace.py`` counts them: 30-37% less tracing of such a training run).
``as_batched`` broadcasts the unbatched leaves at every enclosing ``vmap`` level at which some leaf
of the tree is batched (a level that maps none of them never sees the call), so the body is batched
once per level. Outside ``vmap`` it is the identity.
"""

from __future__ import annotations

import jax


@jax.custom_batching.custom_vmap
def _identity(tree):
    return tree


@_identity.def_vmap
def _broadcast_unbatched(axis_size, in_batched, tree):
    (flags,) = in_batched
    out = jax.tree.map(lambda x, b: x if b else jax.lax.broadcast(x, (axis_size,)), tree, flags)
    # Through ``_identity`` again, so that an enclosing vmap level broadcasts as well.
    return _identity(out), jax.tree.map(lambda _: True, out)


def as_batched(tree, select=None):
    """``tree`` (of arrays) unchanged in value; under ``vmap``, every leaf batched (unbatched ones
    broadcast), or only the leaves for which ``select(leaf)`` is true: a counter left out stays
    unbatched, so that a ``lax.cond`` on it stays a branch instead of a select of both branches."""
    if select is None:
        return _identity(tree)
    leaves, treedef = jax.tree.flatten(tree)
    chosen = [i for i, x in enumerate(leaves) if select(x)]
    for i, x in zip(chosen, _identity([leaves[i] for i in chosen]), strict=True):
        leaves[i] = x
    return jax.tree.unflatten(treedef, leaves)


def is_floating(x) -> bool:
    """A ``select`` for :func:`as_batched`: floating-point leaves (data), not integer counters or keys."""
    return jax.numpy.issubdtype(x.dtype, jax.numpy.floating)


__all__ = ["as_batched", "is_floating"]
