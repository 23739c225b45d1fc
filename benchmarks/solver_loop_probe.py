"""Probe: what does the constraint solver's ``while_loop`` cost an MJX step, against the same
iterations unrolled?

    python benchmarks/solver_loop_probe.py --scenario simple --batch 16384 --json $OUT/solver_loop.json

MJX's CG solver (``mujoco.mjx._src.solver.solve``) runs its iterations in a ``lax.while_loop`` that
stops on a tolerance; under ``vmap`` the loop runs until the slowest environment is done and masks the
others. On a GPU every iteration of an XLA while loop also ends its fusions and sends the predicate to
the host. This probe times, for one scene and batch, ``jit(scan(vmap(mjx.step)))`` with

- ``while``: stock MJX (the scene's ``iterations``, default 3);
- ``unrolled``: :func:`tamarl_jax.envs.physics.step`, the same solver with its ``while_loop`` replaced
  while tracing by ``iterations`` unrolled bodies, each applied only where the stock loop's condition
  still holds (the same computation: the ``max |dq|`` column compares each variant with ``while``
  after the same calls);
- ``unrolled_all``: the line search's ``ls_iterations`` trips unrolled as well;
- ``perturbed``: stock MJX from initial joint positions moved by 1e-6 rad, the yardstick for how far
  float rounding alone carries two runs apart over the same steps;
- ``iterations=1``: stock MJX with one iteration (MJX skips the loop then);
- ``contacts off``: no constraint rows at all (the solver is skipped).

Variants other than ``unrolled*`` run stock ``mjx.step`` (``solver_loop="while"``). Columns:
physics steps/s (best of ``--calls`` calls of ``--steps`` steps after a warm-up), compile s, the
largest joint-position difference from ``while`` after the same calls, and the deepest arm-obstacle
penetration at the end.
"""

from __future__ import annotations

import argparse
import time

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax
import jax.numpy as jnp
import numpy as np
from env import _commands, _compile, lower_mjx

from tamarl_jax.envs import scene


def build(cfg: scene.SceneConfig, batch: int, steps: int, seed: int):
    """(compiled rollout, initial batched data, compile s) for one variant: ``benchmarks/env.py``'s MJX
    rollout and random section commands, with the variant's solver loop."""
    model, index = scene.build_model(cfg)
    lowered, make, lower_s = lower_mjx(model, batch, steps, cfg)
    exe, secs = _compile(lowered, lower_s)
    return exe, make(jnp.asarray(_commands(index, batch, seed), jnp.float32)), secs


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="simple")
    ap.add_argument("--batch", type=int, default=16384 if jax.default_backend() != "cpu" else 64)
    ap.add_argument("--steps", type=int, default=100 if jax.default_backend() != "cpu" else 20)
    ap.add_argument("--calls", type=int, default=4, help="timed calls after a warm-up (best kept)")
    ap.add_argument("--variants", nargs="+", default=["while", "unrolled", "iterations=1", "contacts off"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)
    base = scene.make_scene_config(args.scenario, solver_loop="while")
    dev = jax.devices()[0]
    print(f"# {dev.platform}:{dev.device_kind}, jax {jax.__version__}, {args.scenario}, batch {args.batch}, "
          f"{args.steps} steps per call, best of {args.calls}; solver {base.iterations} iterations, "
          f"{base.ls_iterations} line-search iterations", flush=True)  # fmt: skip
    print(
        f"{'variant':>14} {'compile s':>9} {'physics steps/s':>15} {'max |dq| vs while':>17} {'pen. mm':>7}"
    )  # noqa: E501
    rows, ref = [], None
    for v in args.variants:
        variants = {
            "while": {},
            "unrolled": dict(solver_loop="unrolled"),
            "unrolled_all": dict(solver_loop="unrolled_all"),
            "iterations=1": dict(iterations=1),
            "perturbed": {},  # stock, initial joint positions moved by 1e-6 rad: the chaos yardstick
            "contacts off": dict(arm_obstacle_contacts=False),
        }
        if v not in variants:
            raise ValueError(f"unknown variant {v!r}; valid: {list(variants)}")
        cfg = scene.make_scene_config(args.scenario, **{"solver_loop": "while", **variants[v]})
        exe, d, comp = build(cfg, args.batch, args.steps, args.seed)
        if v == "perturbed":
            d = d.replace(qpos=d.qpos + 1e-6)
        d = jax.block_until_ready(exe(d))  # warm-up
        qs, best = [d.qpos], float("inf")
        for _ in range(args.calls):
            t0 = time.perf_counter()
            d = jax.block_until_ready(exe(d))
            best = min(best, time.perf_counter() - t0)
            qs.append(d.qpos)
        qs = np.stack([np.asarray(q) for q in qs])
        if v == "while":
            ref = qs
        dq = float(np.abs(qs - ref).max()) if ref is not None and qs.shape == ref.shape else float("nan")
        dist = np.asarray(d._impl.contact.dist) if d._impl.contact.dist.size else np.zeros(1)
        pen = float(max(0.0, -dist.min()) * 1e3)
        rate = args.batch * args.steps / best
        rows.append(dict(variant=v, compile_s=comp, steps_per_s=rate, max_dq_vs_while=dq, pen_mm=pen,
                         finite=bool(np.isfinite(qs).all())))  # fmt: skip
        print(f"{v:>14} {comp:9.1f} {rate:15,.0f} {dq:17.2e} {pen:7.1f}", flush=True)
    out = dict(device=f"{dev.platform}:{dev.device_kind}", scenario=args.scenario, batch=args.batch,
               steps=args.steps, rows=rows)  # fmt: skip
    if args.json:
        from tamarl_jax.train.run_dir import write_json_atomic

        write_json_atomic(args.json, out)
    return out


if __name__ == "__main__":
    main()
