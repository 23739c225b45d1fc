"""Closed-form forward kinematics of the arms' link chains, for the safety layer's prediction.

Why not ``mjx.kinematics``: it walks the whole body tree level by level (one traced, vmapped level per
body depth, 9 for a reacher), and it was about half of the kinematics cost of tracing an env step
(the other half is the one inside ``mjx.step``), while the prediction needs only the arms'
centerlines. The chain of :mod:`.scene` is simple enough to write down: link 0 starts at the mount,
each link's frame is its parent's turned by its two hinges (about local +y by the x-joint angle, then
about local -x by the y-joint angle, MuJoCo's order for joints of one body), and the next link starts
``link_length`` along the turned local z. Tested against the C engine (tests/envs/test_scene.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .scene import SceneIndex


def _turn(rot: jax.Array, qx: jax.Array, qy: jax.Array) -> jax.Array:
    """``rot [N, 3, 3] @ R_y(qx) @ R_x(-qy)`` for angles ``[N]``."""
    cx, sx, cy, sy = jnp.cos(qx), jnp.sin(qx), jnp.cos(qy), jnp.sin(qy)
    zero, one = jnp.zeros_like(qx), jnp.ones_like(qx)
    ry = jnp.stack([jnp.stack([cx, zero, sx], -1), jnp.stack([zero, one, zero], -1),
                    jnp.stack([-sx, zero, cx], -1)], -2)  # fmt: skip
    rnx = jnp.stack([jnp.stack([one, zero, zero], -1), jnp.stack([zero, cy, sy], -1),
                     jnp.stack([zero, -sy, cy], -1)], -2)  # fmt: skip
    return rot @ ry @ rnx


def chain_centerlines(qpos: jax.Array, index: SceneIndex) -> tuple[jax.Array, jax.Array]:
    """Centerlines ``[N, S + 1, 3]`` (as :func:`.scene.centerlines`: base point, link ends, the tip
    repeated on padding) and tips ``[N, 3]`` of the arms at joint angles ``qpos [nq]``."""
    angles = jnp.where(index.qpos_adr >= 0, jnp.asarray(qpos)[jnp.maximum(index.qpos_adr, 0)], 0.0)
    mask = jnp.asarray(index.segment_mask, angles.dtype)
    step = jnp.asarray(index.link_length, angles.dtype)[:, None]

    def link(carry, x):
        point, rot = carry
        q, m = x  # [N, 2], [N]
        rot = _turn(rot, q[:, 0], q[:, 1])
        return (point + (m[:, None] * step) * rot[:, :, 2], rot), point

    base = (jnp.asarray(index.base_pos, angles.dtype), jnp.asarray(index.base_rot, angles.dtype))
    (tip, _), points = jax.lax.scan(link, base, (jnp.swapaxes(angles, 0, 1), mask.T))
    lines = jnp.concatenate([jnp.swapaxes(points, 0, 1), tip[:, None]], axis=1)
    return lines, tip


__all__ = ["chain_centerlines"]
