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


def _fma_args(a, b, c):
    """The three operands as arrays of one shape and dtype (inline PTX takes no Python scalars and no
    broadcasting); both fma implementations go through here, so the interpreter tests check it."""
    shape = jnp.broadcast_shapes(*(jnp.shape(x) for x in (a, b, c)))
    dtype = next(x.dtype for x in (a, b, c) if hasattr(x, "dtype"))
    return tuple(jnp.broadcast_to(jnp.asarray(x, dtype), shape) for x in (a, b, c))


def _fma_ptx(a, b, c):
    """a * b + c as one fused multiply-add (PTX ``fma.rn.f32``): one rounding, one instruction.

    Why inline PTX: the kernel's Triton code, as compiled through XLA, keeps every ``a * b + c`` as a
    separate FMUL and FADD (ncu on an H100: 656M unfused FP32 instructions against 5M FFMA, two
    thirds of all the kernel issued, with issue slots 85% busy). ptxas folds negated operands into
    the FFMA, so ``fma(x, y, -(u * v))`` is two instructions, not three.
    """
    from jax.experimental.pallas import triton as pl_triton

    a, b, c = _fma_args(a, b, c)
    (out,) = pl_triton.elementwise_inline_asm(
        "fma.rn.f32 $0, $1, $2, $3;",
        args=[a, b, c],
        constraints="=f,f,f,f",
        pack=1,
        result_shape_dtypes=[jax.ShapeDtypeStruct(a.shape, a.dtype)],
    )
    return out


def _fma_plain(a, b, c):
    """a * b + c in two roundings (Pallas' interpreter on CPU, float64, and the reference)."""
    a, b, c = _fma_args(a, b, c)
    return a * b + c


def _unary_ptx(instruction: str, x):
    """One single-operand float32 PTX instruction on x (``instruction $0, $1;``)."""
    from jax.experimental.pallas import triton as pl_triton

    (out,) = pl_triton.elementwise_inline_asm(
        f"{instruction} $0, $1;",
        args=[x],
        constraints="=f,f",
        pack=1,
        result_shape_dtypes=[jax.ShapeDtypeStruct(x.shape, x.dtype)],
    )
    return out


def _rcp_ptx(x):
    """1 / x by the hardware's approximate reciprocal (PTX ``rcp.approx.ftz.f32``, one MUFU
    instruction, relative error under 2^-22) instead of IEEE division (about 8 instructions)."""
    return _unary_ptx("rcp.approx.ftz.f32", x)


def _rsqrt_ptx(x):
    """1 / sqrt(x) as one MUFU instruction (PTX ``rsqrt.approx.ftz.f32``, relative error under
    2^-22.9); ``lax.rsqrt`` goes through libdevice, which adds the denormal handling around it. A
    denormal or zero input gives +inf, so a zero vector still yields NaN components (see
    :meth:`_Ops.unit`)."""
    return _unary_ptx("rsqrt.approx.ftz.f32", x)


def _div_ptx(num, den):
    """num / den as num times the approximate reciprocal."""
    return num * _rcp_ptx(den)


def _div_plain(num, den):
    return num / den


class _Ops:
    """Vector arithmetic of the kernel on (x, y, z) tuples, every product-sum through ``fma`` and
    every division of the distance through ``div``, every reciprocal square root through ``rsqrt``."""

    def __init__(self, fma, div=_div_plain, rsqrt=jax.lax.rsqrt):
        self.fma, self.div, self.rsqrt = fma, div, rsqrt

    def dot(self, p, q, add=None):
        """p . q (+ add), two FMA and one multiply (or three FMA with ``add``)."""
        f = self.fma
        last = p[2] * q[2] if add is None else f(p[2], q[2], add)
        return f(p[0], q[0], f(p[1], q[1], last))

    def cross(self, p, q):
        f = self.fma
        return (f(p[1], q[2], -(p[2] * q[1])), f(p[2], q[0], -(p[0] * q[2])), f(p[0], q[1], -(p[1] * q[0])))

    def triple(self, a, b, c):
        return self.dot(a, self.cross(b, c))

    def unit(self, v):
        """Unit vector and a 'nonzero' flag. A zero vector gives NaN components, flagged: the only
        consumer, :meth:`corner_factor`, selects (1, 0) for flagged pairs, so no NaN gets past it
        (one select less per corner than guarding the rsqrt)."""
        sq = self.dot(v, v)
        inv = self.rsqrt(sq)
        return (v[0] * inv, v[1] * inv, v[2] * inv), sq > _g._tiny(sq.dtype)

    def corner_factor(self, a, b, c, d, ok):
        """(re, im) of the quadrilateral's two Van Oosterom-Strackee triangles, multiplied; (1, 0) if
        the pair is masked or degenerate, so that it is neutral in a running product."""
        f = self.fma
        one_ac = self.dot(a, c, 1.0)
        n1, d1 = self.triple(a, b, c), self.dot(b, c, self.dot(a, b, one_ac))
        n2, d2 = self.triple(a, c, d), self.dot(c, d, self.dot(a, d, one_ac))
        re = f(d1, d2, -(n1 * n2))
        im = f(d1, n2, d2 * n1)
        eps = jnp.finfo(re.dtype).eps
        through = (re < 0.0) & (jnp.abs(im) <= 64.0 * eps * jnp.abs(re))
        valid = ok & ~through & (f(re, re, im * im) > _g._tiny(re.dtype))
        return jnp.where(valid, re, 1.0), jnp.where(valid, im, 0.0)

    def distance_sq_row(self, d1, a, a6, inv_a, a_ok, r, d2):
        """Squared distance between segments p1 + s d1 and q + t d2 (s, t in [0, 1]), r = p1 - q,
        with the first segment's terms (d1, |d1|^2, 1e-6 |d1|^2, 1/|d1|^2) hoisted out of the inner
        loop; same clamping as :func:`gauss._segment_distance_sq`."""
        f = self.fma
        tiny = _g._tiny(a.dtype)
        e = self.dot(d2, d2)
        e_ok = e > tiny
        inv_e = jnp.where(e_ok, self.div(1.0, e), 0.0)  # 1 / 0 = inf is selected away, never multiplied
        b, c, g = self.dot(d1, d2), self.dot(d1, r), self.dot(d2, r)
        denom = f(a, e, -(b * b))
        par = denom <= f(a6, e, tiny)
        s = jnp.where(par, 0.0, jnp.clip(self.div(f(b, g, -(c * e)), jnp.where(par, 1.0, denom)), 0.0, 1.0))
        s = jnp.where(a_ok, s, 0.0)
        t = f(b, s, g) * inv_e
        s = jnp.where(
            t < 0.0,
            jnp.clip(-c * inv_a, 0.0, 1.0),
            jnp.where(t > 1.0, jnp.clip((b - c) * inv_a, 0.0, 1.0), s),
        )
        t = jnp.clip(t, 0.0, 1.0)
        gap = tuple(f(-t, d2[i], f(s, d1[i], r[i])) for i in range(3))
        return self.dot(gap, gap)


def _loop(lo, hi, body, carry, unroll: bool | int, first=None):
    """``fori_loop``, or the same loop unrolled in Python (straight-line code that Triton can
    schedule across iterations; static bounds), or (``unroll=2``, static bounds) a loop whose body
    takes two steps: the second step's results land in the carry's registers, where a one-step
    body must copy the next carry (ncu: 12 MOV per segment pair in kernel v4). ``first``: the
    body of the first of each two steps, where it differs (default ``body``)."""
    first = body if first is None else first
    if unroll is True:
        for i in range(lo, hi):
            carry = body(i, carry)
        return carry
    if unroll == 2:
        carry = jax.lax.fori_loop(
            0, (hi - lo) // 2, lambda i, c: body(lo + 2 * i + 1, first(lo + 2 * i, c)), carry
        )
        return body(hi - 1, carry) if (hi - lo) % 2 else carry
    return jax.lax.fori_loop(lo, hi, body, carry)


def _walk(
    a_ref,
    b_ref,
    ma_ref,
    mb_ref,
    *,
    n_seg: int,
    self_pairs: bool,
    ops: _Ops,
    unroll: bool | str | int = False,
    only=None,
    corner_flags: bool = True,
    rescale_every: int = 1,
):
    """Summed Omega and min squared distance over one arm pair's (or one arm's) segment grid.

    a_ref, b_ref: [3 * (S + 1), E] vertex rows (row 3 v + axis); ma_ref, mb_ref: [S, E] masks as
    float32. Self pairs walk only |k - l| >= 2.

    Along a row (fixed segment k) the quadrilateral factors (re + i im) are multiplied into a
    running product instead of taking one atan2 per segment pair; each factor turns the product by
    less than pi, so a crossing of the negative real axis is recognised from the signs of the
    imaginary parts alone, and the row's angle is atan2 of the product plus 2 pi per crossing.

    ``only``: "linking" or "clearance" computes just that part (the other output stays 0 / inf), for
    the benchmark's breakdown of the kernel's time. ``corner_flags=False`` drops the four
    zero-corner flags from a quadrilateral's validity: a zero corner's NaN components make its
    factor NaN, which the factor's own magnitude test (a comparison, false for NaN) rejects anyway.
    ``rescale_every=2`` (with ``unroll=2``) renormalises the running product every second step: a
    factor's squared magnitude lies in (tiny, 17^2], so two steps cannot overflow, but two factors
    both near that floor (|z| ~ 3e-10) would underflow the product's squared magnitude; it measured
    no faster (benchmarks/RESULTS.md), so the default renormalises at every step.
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
        a = ops.dot(d1, d1)
        a_ok = a > tiny
        a6 = 1e-6 * a
        inv_a = jnp.where(a_ok, 1.0 / jnp.where(a_ok, a, 1.0), 0.0)
        mk = ma_ref[k, :] > 0.5
        l0 = k + 2 if self_pairs else 0
        p3 = vertex(b_ref, l0)
        ua, oka = ops.unit(_g._sub(p3, p1))
        ud, okd = ops.unit(_g._sub(p3, p2))
        one, zero = jnp.ones_like(a), jnp.zeros_like(a)

        def l_body(l, carry, rescale=True):
            pre, pim, wraps, dist_acc, p3, ua, oka, ud, okd = carry
            p4 = vertex(b_ref, l + 1)
            vb = _g._sub(p4, p1)
            ub, okb = ops.unit(vb)
            uc, okc = ops.unit(_g._sub(p4, p2))
            pair_ok = mk & (mb_ref[l, :] > 0.5)
            if only == "clearance":
                zre, zim = one, zero
            else:
                ok = (pair_ok & oka & okb & okc & okd) if corner_flags else pair_ok
                zre, zim = ops.corner_factor(ua, ub, uc, ud, ok)
            nre, nim = ops.fma(pre, zre, -(pim * zim)), ops.fma(pre, zim, pim * zre)
            wraps = wraps + jnp.where((zim > 0) & (pim >= 0) & (nim < 0), 1.0, 0.0)
            wraps = wraps - jnp.where((zim < 0) & (pim < 0) & (nim >= 0), 1.0, 0.0)
            if rescale:  # keep |product| = 1
                scale = ops.rsqrt(jnp.maximum(ops.fma(nre, nre, nim * nim), tiny))
                nre, nim = nre * scale, nim * scale
            if only == "linking":
                dist = inf
            else:
                # segment l taken from p4 to p3, so that r = p1 - p4 = -vb is already at hand
                neg_vb = (-vb[0], -vb[1], -vb[2])
                dist = jnp.where(
                    pair_ok, ops.distance_sq_row(d1, a, a6, inv_a, a_ok, neg_vb, _g._sub(p3, p4)), inf
                )
            return nre, nim, wraps, jnp.minimum(dist_acc, dist), p4, ub, okb, uc, okc

        carry = (one, zero, zero, dist_acc, p3, ua, oka, ud, okd)
        if unroll is True or (unroll == "inner" and not self_pairs):
            inner = True
        else:  # self pairs start at l0 = k + 2, traced in the outer loop: no static bounds there
            inner = 2 if (unroll == 2 and not self_pairs) else False
        first = functools.partial(l_body, rescale=False) if (inner == 2 and rescale_every == 2) else None
        pre, pim, wraps, dist_acc, *_ = _loop(l0, n_seg, l_body, carry, inner, first)
        row_omega = -2.0 * (jnp.arctan2(pim, pre) + two_pi * wraps)
        return omega_acc + row_omega, dist_acc

    n_k = n_seg - 2 if self_pairs else n_seg
    zeros = jnp.zeros(a_ref.shape[-1:], dtype)
    return _loop(0, max(n_k, 0), k_body, (zeros, zeros + inf), unroll is True)


def _grid_kernel(
    a_ref,
    b_ref,
    ma_ref,
    mb_ref,
    *out_refs,
    n_seg: int,
    unroll,
    only,
    fma: bool,
    approx_div: bool,
    approx_rsqrt: bool,
    corner_flags: bool,
    rescale_every: int,
    direct: bool,
):
    """Program (i, j, q): arms i and j of environment block q. i < j walks the arm pair, i == j the
    arm's own non-adjacent pairs (writhe, self-clearance); i > j returns at once, unwritten.

    Outputs: ``direct``: the final features of the block's environments (linking [E, N, N], writhe
    [E, N], clearance [E, N, N]; program (i, j) writes entries (i, j) and (j, i), strided stores that
    replace an XLA assembly and its transposes); else Omega and min dist^2 at [i, j] of [N, N, E]."""
    i, j = pl.program_id(0), pl.program_id(1)

    def write(self_pairs):
        ops = _Ops(
            _fma_ptx if fma else _fma_plain,
            _div_ptx if approx_div else _div_plain,
            _rsqrt_ptx if approx_rsqrt else jax.lax.rsqrt,
        )
        opts = dict(n_seg=n_seg, self_pairs=self_pairs, ops=ops, unroll=unroll, only=only,
                    corner_flags=corner_flags, rescale_every=rescale_every)  # fmt: skip
        omega, dist = _walk(a_ref, b_ref, ma_ref, mb_ref, **opts)
        if not direct:
            omega_ref, dist_ref = out_refs
            omega_ref[0, :] = omega
            dist_ref[0, :] = dist
            return
        lk_ref, wr_ref, cl_ref = out_refs
        clear = _g._safe_sqrt(dist)
        if self_pairs:
            lk_ref[:, i, i] = jnp.zeros_like(omega)
            wr_ref[:, i] = 2.0 * _g._INV_4PI * omega
            cl_ref[:, i, i] = clear
        else:
            lk = omega * _g._INV_4PI
            lk_ref[:, i, j] = lk
            lk_ref[:, j, i] = lk
            cl_ref[:, i, j] = clear
            cl_ref[:, j, i] = clear

    pl.when(i < j)(lambda: write(False))
    pl.when(i == j)(lambda: write(True))


def _triton_params(num_warps: int):
    from jax.experimental.pallas import triton as pl_triton

    return pl_triton.CompilerParams(num_warps=num_warps, num_stages=1)


def _prepare(c: jax.Array, m: jax.Array, block: int) -> tuple[jax.Array, jax.Array]:
    """c: [E, N, V, 3], m: [E, N, S] -> vertex rows [N, 3 V, E'] and masks [N, S, E'] as floats:
    environments minor (the vector lanes), padded to whole blocks E'."""
    e, n, v, _ = c.shape
    e_pad = -(-e // block) * block
    pad = lambda x: jnp.pad(x, [(0, e_pad - e)] + [(0, 0)] * (x.ndim - 1))
    rows = jnp.transpose(pad(c).reshape(e_pad, n, v * 3), (1, 2, 0))
    return rows, jnp.transpose(pad(m).astype(c.dtype), (1, 2, 0))


def _launch(
    rows,
    mask_rows,
    *,
    interpret: bool,
    block: int,
    num_warps: int | None,
    unroll,
    only,
    fma,
    approx_div=False,
    approx_rsqrt=False,
    corner_flags=True,
    rescale_every=1,
    direct=False,
):
    """The kernel over grid (arm i, arm j, env block) -> (Omega, min dist^2), each [N, N, E'],
    entries i > j unwritten; ``direct``: -> (linking, writhe, clearance), [E', ...] (see
    :func:`_grid_kernel`)."""
    n, three_v, e_pad = rows.shape
    v, n_seg = three_v // 3, three_v // 3 - 1
    arm_i = pl.BlockSpec((None, 3 * v, block), lambda i, j, q: (i, 0, q))
    arm_j = pl.BlockSpec((None, 3 * v, block), lambda i, j, q: (j, 0, q))
    mask_i = pl.BlockSpec((None, n_seg, block), lambda i, j, q: (i, 0, q))
    mask_j = pl.BlockSpec((None, n_seg, block), lambda i, j, q: (j, 0, q))
    if direct:
        pair_spec = pl.BlockSpec((block, n, n), lambda i, j, q: (q, 0, 0))
        out_specs = [pair_spec, pl.BlockSpec((block, n), lambda i, j, q: (q, 0)), pair_spec]
        pair_shape = jax.ShapeDtypeStruct((e_pad, n, n), rows.dtype)
        out_shape = [pair_shape, jax.ShapeDtypeStruct((e_pad, n), rows.dtype), pair_shape]
    else:
        out_specs = [pl.BlockSpec((None, None, 1, block), lambda i, j, q: (i, j, 0, q))] * 2
        out_shape = [jax.ShapeDtypeStruct((n, n, 1, e_pad), rows.dtype)] * 2
    out = pl.pallas_call(
        functools.partial(
            _grid_kernel,
            n_seg=n_seg,
            unroll=unroll,
            only=only,
            fma=fma,
            approx_div=approx_div,
            approx_rsqrt=approx_rsqrt,
            corner_flags=corner_flags,
            rescale_every=rescale_every,
            direct=direct,
        ),  # fmt: skip
        grid=(n, n, e_pad // block),
        in_specs=[arm_i, arm_j, mask_i, mask_j],
        out_specs=out_specs,
        out_shape=out_shape,
        interpret=interpret,
        name="topology_grid",  # the kernel's name in profilers (ncu -k regex:topology_grid)
        compiler_params=None if (interpret or num_warps is None) else _triton_params(num_warps),
    )(rows, rows, mask_rows, mask_rows)
    return tuple(out) if direct else (out[0][:, :, 0], out[1][:, :, 0])


def _assemble(omega, dist, e: int) -> _g.TopologyFeatures:
    """[N, N, E'] kernel outputs -> features [E, ...]: symmetric linking and clearance from the
    upper triangle, writhe and self-clearance from the diagonal. Elementwise work stays in the
    kernel's layout (environments minor, so every op is coalesced); one transpose per output last."""
    n = omega.shape[0]
    upper = jnp.asarray(np.triu(np.ones((n, n), bool), 1))[:, :, None]
    eye = jnp.asarray(np.eye(n, dtype=bool))[:, :, None]
    diag = np.arange(n)
    lk = jnp.where(upper, omega * _g._INV_4PI, 0.0)
    clear = _g._safe_sqrt(jnp.where(upper | eye, dist, 0.0))
    clear = jnp.where(eye, clear, clear + jnp.swapaxes(clear, 0, 1))
    env_major = lambda x: jnp.moveaxis(x[..., :e], -1, 0)
    return _g.TopologyFeatures(
        linking=env_major(lk + jnp.swapaxes(lk, 0, 1)),
        writhe=env_major(2.0 * _g._INV_4PI * omega[diag, diag]),
        clearance=env_major(clear),
    )


def topology_features_kernel(
    centerlines,
    mask=None,
    *,
    interpret: bool = False,
    block: int = BLOCK_ENVS,
    num_warps: int | None = None,
    unroll: bool | str | int = 2,
    only: str | None = None,
    fma: bool | None = None,
    approx_div: bool | None = None,
    approx_rsqrt: bool | None = None,
    corner_flags: bool = False,
    rescale_every: int = 1,
    direct: bool = False,
) -> _g.TopologyFeatures:
    """Same result as :func:`topology_features` through the Pallas kernel (GPU, or ``interpret``).

    The defaults are the fastest combination measured on an H100 (benchmarks/RESULTS.md, kernel v5);
    the other values stay selectable for the benchmark's variants.

    ``unroll``: ``2`` (default) gives the walk along arm j a two-step loop body (no copies of the
    loop carry); ``False`` a one-step loop; ``"inner"`` that walk as straight-line code; ``True``
    the whole grid as straight-line code (a full unroll took minutes to compile). ``only``: one part
    alone, for benchmarks (see :func:`_walk`). ``fma``: fused multiply-adds through inline PTX;
    ``approx_div``: the clearance's two divisions per segment pair by the hardware's approximate
    reciprocal; ``approx_rsqrt``: every reciprocal square root as one ``rsqrt.approx.ftz``. The
    three are PTX, so ``None`` (default) turns them on exactly when the kernel is compiled for a
    GPU in float32; the interpreter and float64 run the same formulas in plain arithmetic.
    ``corner_flags``, ``rescale_every``: see :func:`_walk`.
    ``direct``: the kernel writes the final features itself (see :func:`_grid_kernel`). Accepts
    any leading batch shape; the batch is flattened onto the kernel's vector lanes. Outside the
    kernel: one transpose to the batch-minor layout (and, unless ``direct``, the symmetric assembly
    of its [N, N] outputs). Forward only: its gradient is the XLA pass's (see features).
    """
    c = _g._as_float(centerlines)
    batch, (n, v, _) = c.shape[:-3], c.shape[-3:]
    m = _g._segment_mask(c, mask)
    ptx_ok = not interpret and c.dtype == jnp.float32
    ptx = dict(fma=fma, approx_div=approx_div, approx_rsqrt=approx_rsqrt)
    for name, on in ptx.items():
        if on and not ptx_ok:
            raise ValueError(f"{name}=True needs a compiled float32 kernel (no interpreter, no float64)")
    ptx = {name: ptx_ok if on is None else on for name, on in ptx.items()}
    if rescale_every not in (1, 2) or (rescale_every == 2 and unroll != 2):
        raise ValueError(
            f"rescale_every must be 1, or 2 with unroll=2; got {rescale_every} with unroll={unroll!r}"
        )
    flat_c, flat_m = c.reshape((-1, n, v, 3)), m.reshape((-1, n, v - 1))
    rows, mask_rows = _prepare(flat_c, flat_m, block)
    opts = dict(interpret=interpret, block=block, num_warps=num_warps, unroll=unroll, only=only,
                corner_flags=corner_flags, rescale_every=rescale_every, direct=direct, **ptx)  # fmt: skip
    e = flat_c.shape[0]
    if direct:
        lk, wr, cl = _launch(rows, mask_rows, **opts)
        out = _g.TopologyFeatures(linking=lk[:e], writhe=wr[:e], clearance=cl[:e])
    else:
        out = _assemble(*_launch(rows, mask_rows, **opts), e)
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), out)
