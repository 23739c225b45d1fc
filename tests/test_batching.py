"""``tamarl_jax.batching.as_batched``: values unchanged, every leaf batched under each vmap level, and
a loop body batched once."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.interpreters import batching  # private: the one place that counts batching passes

from tamarl_jax.batching import as_batched


def _carry(x):
    # A batched leaf, a constant counter that the body makes batched, and a constant PRNG key.
    return (x, jnp.zeros((), jnp.int32), jax.random.key(7))


def _body(_, c):
    return c[0] + 1.0, c[1] + (c[0] > 1.5).astype(jnp.int32), c[2]


def _loop(wrap):
    return lambda x: jax.lax.fori_loop(0, 3, _body, wrap(_carry(x)))


def test_values_are_unchanged_with_and_without_vmap():
    x = jnp.array([0.0, 1.0, 2.0, 3.0])
    got = jax.jit(jax.vmap(jax.vmap(_loop(as_batched))))(x.reshape(2, 2))
    want = jax.vmap(_loop(lambda c: c))(x)
    np.testing.assert_array_equal(got[0].reshape(-1), want[0])
    np.testing.assert_array_equal(got[1].reshape(-1), want[1])
    key_data = jax.random.key_data(jax.random.key(7))
    assert got[2].shape == (2, 2) and bool(jnp.all(jax.random.key_data(got[2]) == key_data))
    same = jax.jit(as_batched)(_carry(jnp.float32(2.0)))
    assert float(same[0]) == 2.0 and int(same[1]) == 0


def test_every_leaf_is_batched_at_every_vmap_level():
    # A constant beside a mapped leaf: plain, vmap leaves it unbatched; through as_batched it is
    # batched (out_axes=None then refuses it), at each of two vmap levels.
    pair = lambda x: (x, jnp.zeros(3))  # noqa: E731
    assert jax.vmap(pair, out_axes=(0, None))(jnp.ones(4))[1].shape == (3,)
    with pytest.raises(ValueError, match="out_axes"):
        jax.vmap(lambda x: as_batched(pair(x)), out_axes=(0, None))(jnp.ones(4))
    nested = jax.vmap(jax.vmap(lambda x: as_batched(pair(x))))(jnp.ones((2, 5)))
    assert nested[1].shape == (2, 5, 3)


def test_a_loop_body_is_batched_once_per_vmap_level(monkeypatch):
    passes = []
    orig = batching._batch_jaxpr_axes
    monkeypatch.setattr(batching, "_batch_jaxpr_axes", lambda *a: passes.append(1) or orig(*a))
    x = jnp.ones((2, 4))
    for wrap, want in ((lambda c: c, 4), (as_batched, 2)):  # the counter's promotion costs a pass a level
        passes.clear()
        jax.make_jaxpr(jax.vmap(jax.vmap(_loop(wrap))))(x)
        assert len(passes) == want
