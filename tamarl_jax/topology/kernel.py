"""A Pallas (Triton) GPU kernel for the fused topology pass, with the XLA pass as its reference.

Why a kernel: expressed in XLA, each arm pair's [S, S] grid of segment pairs becomes a fused
elementwise-plus-reduction kernel that recomputes all four corner directions of every segment
pair, with no way to carry work from one segment pair to the next. Here one GPU thread owns one
(environment, arm pair) and walks the S x S grid in registers: segment l+1 reuses the two corner
unit vectors and the end point of segment l, so each segment pair normalises 2 vectors instead of
4 and loads 3 floats instead of 12. Environments lie along the vector lanes (batch-minor layout),
so every load is coalesced.

One launch covers a grid (arm i, arm j, environment block): programs with i < j walk an arm pair,
i == j an arm's own non-adjacent segment pairs (writhe, self-clearance), i > j return at once; each
program reads its two arms straight from the batch-minor centerline array (a first version that
gathered the 45 arm pairs in XLA spent half its 2.2 ms in that gather and its transposes). The
reference is :func:`tamarl_jax.topology.gauss.topology_features_xla`; the tests compare the two
through Pallas' interpreter on CPU.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from tamarl_jax.topology import gauss as _g

BLOCK_ENVS = 128  # environments per program (vector lanes); a power of two, as Triton needs


def _unit_fast(v: _g.Vec) -> tuple[_g.Vec, jax.Array]:
    """Unit vector without per-component selects: a zero vector stays (near) zero, flagged."""
    sq = _g._dot(v, v)
    ok = sq > _g._tiny(sq.dtype)
    inv = jax.lax.rsqrt(jnp.where(ok, sq, 1.0))
    return (v[0] * inv, v[1] * inv, v[2] * inv), ok


def _corner_factor(a, b, c, d, ok):
    """(re, im) of the quadrilateral's two Van Oosterom-Strackee triangles, multiplied; (1, 0) if
    the pair is masked or degenerate, so that it is neutral in a running product."""
    ac = _g._dot(a, c)
    n1, d1 = _g._triple(a, b, c), 1.0 + _g._dot(a, b) + ac + _g._dot(b, c)
    n2, d2 = _g._triple(a, c, d), 1.0 + ac + _g._dot(a, d) + _g._dot(c, d)
    re = d1 * d2 - n1 * n2
    im = d1 * n2 + d2 * n1
    eps = jnp.finfo(re.dtype).eps
    through = (re < 0.0) & (jnp.abs(im) <= 64.0 * eps * jnp.abs(re))
    valid = ok & ~through & (re * re + im * im > _g._tiny(re.dtype))
    return jnp.where(valid, re, 1.0), jnp.where(valid, im, 0.0)


def _distance_sq_row(p1, d1, a, inv_a, a_ok, p3, p4):
    """Squared segment distance with the first segment's terms (d1, |d1|^2, 1/|d1|^2) hoisted out
    of the inner loop; same clamping as :func:`gauss._segment_distance_sq`."""
    tiny = _g._tiny(a.dtype)
    d2, r = _g._sub(p4, p3), _g._sub(p1, p3)
    e = _g._dot(d2, d2)
    e_ok = e > tiny
    inv_e = jnp.where(e_ok, 1.0 / jnp.where(e_ok, e, 1.0), 0.0)
    b, c, f = _g._dot(d1, d2), _g._dot(d1, r), _g._dot(d2, r)
    denom = a * e - b * b
    par = denom <= 1e-6 * a * e + tiny
    s = jnp.where(par, 0.0, jnp.clip((b * f - c * e) / jnp.where(par, 1.0, denom), 0.0, 1.0))
    s = jnp.where(a_ok, s, 0.0)
    t = (b * s + f) * inv_e
    s = jnp.where(
        t < 0.0, jnp.clip(-c * inv_a, 0.0, 1.0), jnp.where(t > 1.0, jnp.clip((b - c) * inv_a, 0.0, 1.0), s)
    )
    t = jnp.clip(t, 0.0, 1.0)
    gap = tuple(r[i] + s * d1[i] - t * d2[i] for i in range(3))
    return _g._dot(gap, gap)


def _loop(lo: int, hi: int, body, carry, unroll: bool):
    """``fori_loop`` over static bounds, or the same loop unrolled in Python (straight-line code
    that Triton can schedule across iterations)."""
    if not unroll:
        return jax.lax.fori_loop(lo, hi, body, carry)
    for i in range(lo, hi):
        carry = body(i, carry)
    return carry


def _walk(a_ref, b_ref, ma_ref, mb_ref, *, n_seg: int, self_pairs: bool, unroll: bool = False, only=None):
    """Summed Omega and min squared distance over one arm pair's (or one arm's) segment grid.

    a_ref, b_ref: [3 * (S + 1), E] vertex rows (row 3 v + axis); ma_ref, mb_ref: [S, E] masks as
    float32. Self pairs walk only |k - l| >= 2.

    Along a row (fixed segment k) the quadrilateral factors (re + i im) are multiplied into a
    running product instead of taking one atan2 per segment pair; each factor turns the product by
    less than pi, so a crossing of the negative real axis is recognised from the signs of the
    imaginary parts alone, and the row's angle is atan2 of the product plus 2 pi per crossing.

    ``only``: "linking" or "clearance" computes just that part (the other output stays 0 / inf), for
    the benchmark's breakdown of the kernel's time.
    """
    dtype = a_ref.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    two_pi = jnp.asarray(2.0 * np.pi, dtype)
    tiny = _g._tiny(dtype)

    def vertex(ref, v):
        return ref[3 * v, :], ref[3 * v + 1, :], ref[3 * v + 2, :]

    def k_body(k, acc):
        omega_acc, dist_acc = acc
        p1, p2 = vertex(a_ref, k), vertex(a_ref, k + 1)
        d1 = _g._sub(p2, p1)
        a = _g._dot(d1, d1)
        a_ok = a > tiny
        inv_a = jnp.where(a_ok, 1.0 / jnp.where(a_ok, a, 1.0), 0.0)
        mk = ma_ref[k, :] > 0.5
        l0 = k + 2 if self_pairs else 0
        p3 = vertex(b_ref, l0)
        ua, oka = _unit_fast(_g._sub(p3, p1))
        ud, okd = _unit_fast(_g._sub(p3, p2))
        one, zero = jnp.ones_like(a), jnp.zeros_like(a)

        def l_body(l, carry):
            pre, pim, wraps, dist_acc, p3, ua, oka, ud, okd = carry
            p4 = vertex(b_ref, l + 1)
            ub, okb = _unit_fast(_g._sub(p4, p1))
            uc, okc = _unit_fast(_g._sub(p4, p2))
            pair_ok = mk & (mb_ref[l, :] > 0.5)
            if only == "clearance":
                zre, zim = one, zero
            else:
                zre, zim = _corner_factor(ua, ub, uc, ud, pair_ok & oka & okb & okc & okd)
            nre, nim = pre * zre - pim * zim, pre * zim + pim * zre
            wraps = wraps + jnp.where((zim > 0) & (pim >= 0) & (nim < 0), 1.0, 0.0)
            wraps = wraps - jnp.where((zim < 0) & (pim < 0) & (nim >= 0), 1.0, 0.0)
            scale = jax.lax.rsqrt(jnp.maximum(nre * nre + nim * nim, tiny))  # keep |product| = 1
            if only == "linking":
                dist = inf
            else:
                dist = jnp.where(pair_ok, _distance_sq_row(p1, d1, a, inv_a, a_ok, p3, p4), inf)
            return nre * scale, nim * scale, wraps, jnp.minimum(dist_acc, dist), p4, ub, okb, uc, okc

        carry = (one, zero, zero, dist_acc, p3, ua, oka, ud, okd)
        pre, pim, wraps, dist_acc, *_ = _loop(l0, n_seg, l_body, carry, unroll)
        row_omega = -2.0 * (jnp.arctan2(pim, pre) + two_pi * wraps)
        return omega_acc + row_omega, dist_acc

    n_k = n_seg - 2 if self_pairs else n_seg
    zeros = jnp.zeros(a_ref.shape[-1:], dtype)
    return _loop(0, max(n_k, 0), k_body, (zeros, zeros + inf), unroll)


def _grid_kernel(a_ref, b_ref, ma_ref, mb_ref, omega_ref, dist_ref, *, n_seg: int, unroll: bool, only):
    """Program (i, j, q): arms i and j of environment block q. i < j walks the arm pair, i == j the
    arm's own non-adjacent pairs (writhe, self-clearance); i > j returns at once, unwritten."""
    i, j = pl.program_id(0), pl.program_id(1)

    def write(self_pairs):
        opts = dict(n_seg=n_seg, self_pairs=self_pairs, unroll=unroll, only=only)
        omega, dist = _walk(a_ref, b_ref, ma_ref, mb_ref, **opts)
        omega_ref[0, :] = omega
        dist_ref[0, :] = dist

    pl.when(i < j)(lambda: write(False))
    pl.when(i == j)(lambda: write(True))


def _triton_params(num_warps: int):
    from jax.experimental.pallas import triton as pl_triton

    return pl_triton.CompilerParams(num_warps=num_warps, num_stages=1)


def _rows(c: jax.Array) -> jax.Array:
    """[E, M, V, 3] -> [M, 3 V, E]: vertex rows per arm, environments minor."""
    e, m, v, _ = c.shape
    return jnp.transpose(c.reshape(e, m, v * 3), (1, 2, 0))


def _run_grid(c, m, *, interpret: bool, block: int, num_warps: int | None, unroll: bool, only=None):
    """c: [E, N, V, 3]; m: [E, N, S] -> (omega, min dist^2), each [E, N, N]; valid for i <= j."""
    e, n, v, _ = c.shape
    n_seg = v - 1
    e_pad = -(-e // block) * block
    pad = lambda x: jnp.pad(x, [(0, e_pad - e)] + [(0, 0)] * (x.ndim - 1))
    rows = _rows(pad(c))
    mask_rows = jnp.transpose(pad(m).astype(c.dtype), (1, 2, 0))
    arm_i = pl.BlockSpec((None, 3 * v, block), lambda i, j, q: (i, 0, q))
    arm_j = pl.BlockSpec((None, 3 * v, block), lambda i, j, q: (j, 0, q))
    mask_i = pl.BlockSpec((None, n_seg, block), lambda i, j, q: (i, 0, q))
    mask_j = pl.BlockSpec((None, n_seg, block), lambda i, j, q: (j, 0, q))
    out_spec = pl.BlockSpec((None, None, 1, block), lambda i, j, q: (i, j, 0, q))
    out_shape = jax.ShapeDtypeStruct((n, n, 1, e_pad), c.dtype)
    omega, dist = pl.pallas_call(
        functools.partial(_grid_kernel, n_seg=n_seg, unroll=unroll, only=only),
        grid=(n, n, e_pad // block),
        in_specs=[arm_i, arm_j, mask_i, mask_j],
        out_specs=[out_spec, out_spec],
        out_shape=[out_shape, out_shape],
        interpret=interpret,
        name="topology_grid",  # the kernel's name in profilers (ncu -k regex:topology_grid)
        compiler_params=None if (interpret or num_warps is None) else _triton_params(num_warps),
    )(rows, rows, mask_rows, mask_rows)
    back = lambda x: jnp.transpose(x[:, :, 0, :e], (2, 0, 1))
    return back(omega), back(dist)


def topology_features_kernel(
    centerlines,
    mask=None,
    *,
    interpret: bool = False,
    block: int = BLOCK_ENVS,
    num_warps: int | None = None,
    unroll: bool = False,
    only: str | None = None,
) -> _g.TopologyFeatures:
    """Same result as :func:`topology_features` through the Pallas kernel (GPU, or ``interpret``).

    ``unroll``: walk the segment grid as straight-line code (Python-unrolled loops) instead of
    loops. ``only``: one part alone, for benchmarks (see :func:`_walk`). Accepts any leading batch
    shape; the batch is flattened onto the kernel's vector lanes. The only work outside the kernel is
    one transpose to the batch-minor layout and the symmetric assembly of its [N, N] outputs. Forward
    only: its gradient is the XLA pass's (see features).
    """
    c = _g._as_float(centerlines)
    batch, (n, v, _) = c.shape[:-3], c.shape[-3:]
    m = _g._segment_mask(c, mask)
    omega, dist = _run_grid(
        c.reshape((-1, n, v, 3)),
        m.reshape((-1, n, v - 1)),
        interpret=interpret,
        block=block,
        num_warps=num_warps,
        unroll=unroll,
        only=only,
    )
    upper = jnp.asarray(np.triu(np.ones((n, n), bool), 1))
    diag = np.arange(n)
    lk = jnp.where(upper, omega * _g._INV_4PI, 0.0)
    clear = jnp.where(upper, _g._safe_sqrt(dist), 0.0)
    out = _g.TopologyFeatures(
        linking=lk + jnp.swapaxes(lk, -1, -2),
        writhe=2.0 * omega[:, diag, diag] * _g._INV_4PI,
        clearance=(clear + jnp.swapaxes(clear, -1, -2))
        .at[:, diag, diag]
        .set(_g._safe_sqrt(dist[:, diag, diag])),
    )
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), out)
