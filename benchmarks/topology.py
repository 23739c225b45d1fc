"""Benchmark of the fused topology pass: time per environment and segment pairs per second.

For every (arms N, segments S, batch B) it times ``topology_features`` (pairwise linking, per-arm
writhe and pairwise clearance, each unordered arm pair once) on random smooth centerlines, and,
with ``--naive``, a naive pass that evaluates ``gauss_linking`` on all N x N ordered arm pairs
plus ``writhe`` separately (what one writes first). Prints a table; ``--json`` writes the rows.

    python benchmarks/topology.py                       # the default grid (CPU: small reps)
    python benchmarks/topology.py --arms 10 --segments 12 --batches 16384 --naive
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import tamarl_jax  # noqa: E402,F401  (XLA flags before jax starts)
from tamarl_jax.topology import gauss_linking, topology_features, writhe  # noqa: E402
from tamarl_jax.train.run_dir import write_json_atomic  # noqa: E402


def random_centerlines(key, batch: int, n_arms: int, n_seg: int, dtype) -> jax.Array:
    """Arms as smooth random walks from bases on a ring: realistic spacing, no coincidences."""
    k1, k2 = jax.random.split(key)
    ang = jnp.linspace(0.0, 2 * jnp.pi, n_arms, endpoint=False)
    base = jnp.stack([jnp.cos(ang), jnp.sin(ang), jnp.zeros_like(ang)], -1)
    steps = jax.random.normal(k1, (batch, n_arms, n_seg, 3), dtype) * 0.3
    steps = steps + jnp.asarray([0.0, 0.0, 1.0], dtype) - 0.5 * base[None, :, None, :]
    steps = 0.15 * steps / jnp.linalg.norm(steps, axis=-1, keepdims=True)
    pts = base[None, :, None, :] + jnp.cumsum(steps, axis=2)
    pts = pts + 0.01 * jax.random.normal(k2, pts.shape, dtype)
    return jnp.concatenate([jnp.broadcast_to(base[None, :, None, :], (batch, n_arms, 1, 3)), pts], axis=2)


def hard_centerlines(x: jax.Array) -> jax.Array:
    """The random batch with a hard case in every environment, cycling through four kinds: a vertex
    shared by two arms, a zero-length segment, two vertices 1 micrometre apart, and arms 0 and 1
    replaced by a straight arm and a helix wound 2.7 times around it (linking beyond +-1, so the
    kernel's running product must count its turns). The kernel's degenerate-input guards
    must give the XLA pass's finite numbers on all of them (``--hard-cases``)."""
    b, n, v, _ = x.shape
    kind = jnp.arange(b) % 4
    shared = x.at[:, 1, v // 2].set(x[:, 0, v // 2 - 1])
    zero_len = x.at[:, n - 1, v // 2 + 1].set(x[:, n - 1, v // 2])
    near = x.at[:, 1, v // 2].set(x[:, 0, v // 2] + jnp.asarray([1e-6, 0.0, 0.0], x.dtype))
    s = jnp.linspace(0.0, 1.0, v, dtype=x.dtype)
    phase = 2 * jnp.pi * 2.7 * s
    straight = jnp.stack([0.05 * jnp.sin(9 * s), 0 * s, 2 * s], -1)
    helix = jnp.stack([0.3 * jnp.cos(phase), 0.3 * jnp.sin(phase), 2 * s], -1)
    wound = x.at[:, 0].set(straight).at[:, 1].set(helix)
    pick = lambda k: (kind == k)[:, None, None, None]
    return jnp.where(pick(0), shared, jnp.where(pick(1), zero_len, jnp.where(pick(2), near, wound)))


def naive_pass(c):
    """All N x N ordered arm pairs through gauss_linking, writhe separately (the baseline)."""
    all_pairs = jax.vmap(jax.vmap(gauss_linking, (None, 0)), (0, None))  # [N], [N] -> [N, N]
    return jax.vmap(lambda arms: (all_pairs(arms, arms), jax.vmap(writhe)(arms)))(c)


def fused_pass(c):
    f = topology_features(c, impl="xla")
    return f.linking, f.writhe, f.clearance


def kernel_pass(c):
    f = topology_features(c, impl="kernel")
    return f.linking, f.writhe, f.clearance


# Named variants of the Pallas kernel for --kernel-variants (keyword arguments of
# topology_features_kernel, relative to its defaults, kernel v5): each cut of v5 undone alone, v4,
# launch shapes, and each half of its work alone. (Arithmetic and unrolling variants measured in
# benchmarks/RESULTS.md that gained nothing were removed; they are in commit 0fa8742.)
KERNEL_VARIANTS = {
    "k_v4": dict(unroll=False, approx_div=False, approx_rsqrt=False, corner_flags=True),
    "k_nofma": dict(fma=False),  # every a * b + c as FMUL + FADD (as XLA's Triton path emits it)
    "k_exact": dict(approx_div=False, approx_rsqrt=False),  # IEEE division, libdevice rsqrt
    "k_flags": dict(corner_flags=True),  # zero corners flagged, not only rejected through NaN
    "k_r2": dict(rescale_every=2),  # renormalise the running product every second step
    "k_u1": dict(unroll=False),  # a one-step loop body (copies of the carry)
    "k_direct": dict(direct=True),  # the kernel writes the final features (no XLA assembly)
    "k_w2": dict(num_warps=2),
    "k_inner": dict(unroll="inner"),  # arm j's walk as straight-line code
    "k_b256_w4": dict(block=256, num_warps=4),  # two environments per thread (more independent work)
    "k_w8_b256": dict(num_warps=8, block=256),
    "k_link_only": dict(only="linking"),  # breakdown: not the full result
    "k_clear_only": dict(only="clearance"),
}


def kernel_variant(options: dict):
    from tamarl_jax.topology.kernel import topology_features_kernel

    def run(c):
        f = topology_features_kernel(c, **options)
        return f.linking, f.writhe, f.clearance

    return run


def kernel_parts(x, reps: int) -> list[tuple[str, float, float]]:
    """(part, compile s, median s) of the kernel path's three stages, each timed alone on the
    previous stage's outputs: layout change in, the Pallas launch, the symmetric assembly out."""
    from tamarl_jax.topology import kernel as K

    v = x.shape[2]
    m = jnp.ones(x.shape[:2] + (v - 1,), bool)
    cpu = jax.default_backend() == "cpu"  # Pallas' interpreter there (slow; a check of the plumbing)
    gpu = not cpu  # the defaults of topology_features_kernel, resolved
    opts = dict(interpret=cpu, block=K.BLOCK_ENVS, num_warps=None, unroll=2, only=None, fma=gpu,
                approx_div=gpu, approx_rsqrt=gpu, corner_flags=False, rescale_every=1)  # fmt: skip
    prepared = jax.jit(lambda x: K._prepare(x, m, K.BLOCK_ENVS))(x)
    launched = jax.jit(lambda a: K._launch(*a, **opts))(prepared)
    e, n, v, _ = x.shape
    omega_em = jnp.moveaxis(launched[0][..., :e], -1, 0)  # env-major copies of the kernel's outputs
    stages = [
        ("k_prepare", lambda x: K._prepare(x, m, K.BLOCK_ENVS), x),
        # the two halves of the layout change alone: the vertex rows, the mask rows
        ("k_prep_rows", lambda x: jnp.transpose(x.reshape(e, n * v * 3)).reshape(n, 3 * v, e), x),
        ("k_prep_mask", lambda m: jnp.transpose(m.reshape(e, -1).astype(x.dtype)).reshape(n, v - 1, e), m),
        ("k_launch", lambda a: K._launch(*a, **opts), prepared),
        ("k_assemble", lambda a: K._assemble(*a, x.shape[0]), launched),
        # the assembly's two transposes alone, and a plain [N, N, E] -> [E, N, N] copy
        ("k_asm_transp", lambda a: [jnp.moveaxis(t[..., :e], -1, 0) for t in a], launched),
        ("k_asm_envmajor", lambda o: o + jnp.swapaxes(o, 1, 2), omega_em),
    ]
    out = []
    for name, fn, arg in stages:
        comp, run, _ = time_fn(fn, arg, reps)
        out.append((name, comp, run))
    return out


def max_abs_diff(out, ref) -> float:
    """Largest |difference| of a pass's outputs from the reference pass's (finite entries)."""
    diffs = [jnp.max(jnp.where(jnp.isfinite(r), jnp.abs(o - r), 0.0)) for o, r in zip(out, ref, strict=True)]
    return float(max(diffs))


def time_fn(fn, x, reps: int) -> tuple[float, float, object]:
    """(compile seconds, median run seconds, outputs) of a jitted fn, timed with block_until_ready."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(x).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(x))  # warm-up
    runs = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(x))
        runs.append(time.perf_counter() - t0)
    return compile_s, statistics.median(runs), out


def time_pipelined(fn, x, reps: int) -> float:
    """Mean seconds per call of ``reps`` calls queued back to back, one wait at the end: the cost
    inside a longer program (an env step), without the per-call wait for the host that
    :func:`time_fn`'s blocking median includes."""
    compiled = jax.jit(fn).lower(x).compile()
    jax.block_until_ready(compiled(x))
    t0 = time.perf_counter()
    outs = [compiled(x) for _ in range(reps)]
    jax.block_until_ready(outs)
    return (time.perf_counter() - t0) / reps


def segment_pairs(n_arms: int, n_seg: int) -> int:
    """Segment pairs that carry information: arm-pair linking plus non-adjacent self pairs."""
    return n_arms * (n_arms - 1) // 2 * n_seg * n_seg + n_arms * (n_seg - 1) * (n_seg - 2) // 2


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arms", type=int, nargs="+", default=[4, 6, 10])
    p.add_argument("--segments", type=int, nargs="+", default=[8, 12, 16])
    p.add_argument("--batches", type=int, nargs="+", default=[1024, 4096, 16384])
    p.add_argument("--reps", type=int, default=None, help="timed repetitions (default: 20 GPU, 3 CPU)")
    p.add_argument("--naive", action="store_true", help="also time the naive all-pairs pass")
    p.add_argument("--kernel", action="store_true", help="also time the Pallas kernel (GPU only)")
    p.add_argument(
        "--kernel-variants", nargs="*", default=[], choices=sorted(KERNEL_VARIANTS),
        help="also time these kernel variants (GPU only), with their max |difference| from the XLA pass",
    )  # fmt: skip
    p.add_argument("--kernel-parts", action="store_true", help="time the kernel path's stages alone (GPU)")
    p.add_argument(
        "--hard-cases", action="store_true",
        help="also check every kernel pass on hard_centerlines (finite, max |difference| from XLA)",
    )  # fmt: skip
    p.add_argument("--x64", action="store_true", help="float64 instead of float32")
    p.add_argument("--json", type=str, default=None, help="write the rows to this JSON file")
    args = p.parse_args(argv)

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.x64 else jnp.float32
    dev = jax.devices()[0]
    reps = args.reps or (20 if dev.platform == "gpu" else 3)
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}".rstrip(":")
    print(f"# device {device} ({jax.device_count()} visible), jax {jax.__version__}, {platform.node()}")
    print(f"# dtype {jnp.dtype(dtype).name}, median of {reps} runs after one warm-up")
    cols = ("pass", 15), ("N", 3), ("S", 3), ("batch", 6), ("compile s", 9), ("ms/call", 9), ("us/env", 8)
    head = " ".join(f"{name:>{width}}" for name, width in cols)
    print(head + f" {'Gpairs/s':>9} {'max |diff|':>10} {'ms queued':>9}")  # queued: time_pipelined
    rows = []
    key = jax.random.key(0)
    for n in args.arms:
        for s in args.segments:
            for b in args.batches:
                x = random_centerlines(key, b, n, s, dtype)
                passes, ref = [("xla", fused_pass)], None
                passes += [("kernel", kernel_pass)] if args.kernel else []
                passes += [("naive", naive_pass)] if args.naive else []
                passes += [(v, kernel_variant(KERNEL_VARIANTS[v])) for v in args.kernel_variants]
                for name, fn in passes:
                    try:
                        comp, run, out = time_fn(fn, x, reps)
                    except Exception as err:  # a pass that cannot run here (e.g. the kernel on CPU)
                        msg = f"{type(err).__name__}: {str(err)[:70]}"
                        print(f"{name:>15} {n:>3} {s:>3} {b:>6} failed: {msg}")
                        continue
                    if name == "xla":  # first in every group: the reference of the kernel rows
                        ref = out
                    # The naive pass returns (linking with self-pair diagonal, writhe): not comparable.
                    diff = float("nan") if name == "naive" or ref is None else max_abs_diff(out, ref)
                    queued = time_pipelined(fn, x, reps)
                    pairs = segment_pairs(n, s) * b
                    row = dict(
                        pass_=name, arms=n, segments=s, batch=b, compile_s=comp, ms_per_call=run * 1e3,
                        us_per_env=run * 1e6 / b, gpairs_per_s=pairs / run / 1e9, device=device,
                        dtype=jnp.dtype(dtype).name, max_abs_diff_vs_xla=diff, ms_queued=queued * 1e3,
                    )  # fmt: skip
                    if args.hard_cases and name.startswith("k"):  # the kernel and its variants
                        hard = hard_centerlines(x)
                        hard_out = jax.jit(fn)(hard)
                        finite = all(bool(jnp.isfinite(o).all()) for o in hard_out)
                        row["hard_cases"] = dict(
                            all_finite=finite, max_abs_diff=max_abs_diff(hard_out, jax.jit(fused_pass)(hard))
                        )
                    rows.append(row)
                    print(
                        f"{name:>15} {n:>3} {s:>3} {b:>6} {comp:>9.2f} {row['ms_per_call']:>9.3f} "
                        f"{row['us_per_env']:>8.3f} {row['gpairs_per_s']:>9.3f} {diff:>10.2e} "
                        f"{queued * 1e3:>9.3f}",
                        flush=True,
                    )
                    if "hard_cases" in row:
                        h = row["hard_cases"]
                        print(f"{'':>15} hard cases: all finite {h['all_finite']}, ", end="")
                        print(f"max |diff| {h['max_abs_diff']:.2e}")
                if args.kernel_parts:
                    for name, comp, run in kernel_parts(x, reps):
                        rows.append(dict(pass_=name, arms=n, segments=s, batch=b, compile_s=comp,
                                         ms_per_call=run * 1e3, device=device))  # fmt: skip
                        print(f"{name:>15} {n:>3} {s:>3} {b:>6} {comp:>9.2f} {run * 1e3:>9.3f}", flush=True)
    if args.json:
        write_json_atomic(args.json, rows, indent=1)
    return rows


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
