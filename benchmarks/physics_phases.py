"""Where does an MJX physics step spend its time? Cumulative prefixes of the step, timed (not a test).

    python3 benchmarks/physics_phases.py --scenario simple --batch 16384 --json $OUT/phases.json

``mjx.step`` (MJX 3.17, Euler) is a fixed pipeline: smooth position terms (kinematics, centre of mass,
composite inertia, factorising M), collision, constraint rows, velocity terms and actuation, the
constraint solver, and the Euler update (with implicit damping one more factorisation of M). Issue #3's
targets need to know which of them to attack, so this times ``jit(scan(vmap(prefix_k)))`` for each
prefix of that pipeline on the same state and batch; a phase's cost is the difference between two
consecutive prefixes. Each prefix's output data is the next trip's input (the scan's carry), so XLA
cannot hoist the work out of the loop; the prefixes before the Euler update leave ``qpos`` unchanged,
so every trip repeats the same work on the same state. That state is the one reached after
``--warm`` full steps of random section commands (arms pressing on the casing), so collision and
the solver see the contacts of a running simulation.

The solver runs as the scene's ``solver_loop`` says (``tamarl_jax.envs.physics``; ``--solver-loop``
overrides it). The last prefix is the whole step: its result is checked against ``physics.step`` (equal
on CPU; on a GPU the two programs may fuse differently, so the difference is printed).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import time

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax
import jax.numpy as jnp
import numpy as np
from _cli import parse_overrides
from env import _commands, best_of
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, sensor, smooth
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src import solver as mjx_solver

from tamarl_jax.envs import contact_solver, physics, scene


def _smooth_position(m, d):
    for f in (smooth.kinematics, smooth.com_pos, smooth.camlight, smooth.tendon, smooth.crb,
              smooth.tendon_armature, smooth.factor_m):  # fmt: skip
        d = f(m, d)
    return d


def _constraint_rows(m, d):
    d = constraint.make_constraint(m, d)
    return sensor.sensor_pos(m, smooth.transmission(m, d))


def _velocity_actuation(m, d):
    d = sensor.sensor_vel(m, mjx_forward.fwd_velocity(m, d))
    return mjx_forward.fwd_acceleration(m, mjx_forward.fwd_actuation(m, d))


def _solver(solver_loop: str):
    def solve(m, d):
        if d._impl.efc_J.size == 0:
            return d.replace(qacc=d.qacc_smooth)
        if solver_loop == "exact":
            return sensor.sensor_acc(m, contact_solver.solve(m, d))
        if solver_loop == "while":
            return sensor.sensor_acc(m, mjx_solver.solve(m, d))
        calls: list = []
        n, line_search = int(m.opt.iterations), solver_loop == "unrolled_all"
        with physics._unrolled_solver(n, calls, line_search=line_search):
            d = sensor.sensor_acc(m, mjx_solver.solve(m, d))
        if n > 1 and not calls:  # as physics.step: never time the stock loop by mistake
            raise RuntimeError(f"solver_loop={solver_loop!r} did not apply to MJX's solver")
        return d

    return solve


def phases(solver_loop: str) -> list[tuple[str, object]]:
    """The Euler step's pipeline (``mujoco.mjx._src.forward.step``), in order, as (name, fn(m, d))."""
    return [
        ("smooth position (kinematics, com, crb, factor M)", _smooth_position),
        ("collision", collision_driver.collision),
        ("constraint rows, transmission", _constraint_rows),
        ("velocity, passive, rne, actuation, qacc_smooth", _velocity_actuation),
        (f"constraint solver ({solver_loop})", _solver(solver_loop)),
        ("Euler update (implicit damping if on)", mjx_forward.euler),
    ]


def prefix_rollout(mx, steps: int, fns):
    """jit(scan over ``steps`` trips of vmap(the composition of ``fns``)), carry = the data."""

    def one(d):
        for f in fns:
            d = f(mx, d)
        return d

    def run(d):
        return jax.lax.scan(lambda c, _: (jax.vmap(one)(c), None), d, None, length=steps)[0]

    return jax.jit(run)


def main(argv=None) -> dict:
    gpu = jax.default_backend() != "cpu"
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="simple")
    ap.add_argument("--batch", type=int, default=16384 if gpu else 32)
    ap.add_argument("--steps", type=int, default=50 if gpu else 10, help="trips per timed call")
    ap.add_argument("--warm", type=int, default=40, help="full physics steps before timing")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compile-workers", type=int, default=3, help="programs compiled at a time")
    ap.add_argument("--solver-loop", default=None, help="override the scene's solver_loop")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="SceneConfig overrides")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)
    over = parse_overrides(args.set)
    if args.solver_loop:
        over["solver_loop"] = args.solver_loop
    cfg = scene.make_scene_config(args.scenario, **over)
    model, index = scene.build_model(cfg)
    mx = mjx.put_model(model)
    ctrl = jnp.asarray(_commands(index, args.batch, args.seed), jnp.float32)
    d0 = jax.jit(jax.vmap(lambda c: mjx.make_data(mx).replace(ctrl=c)))(ctrl)
    full = jax.jit(lambda d: jax.lax.fori_loop(0, args.warm, lambda _, x: jax.vmap(
        lambda y: physics.scene_step(mx, y, cfg))(x), d))  # fmt: skip
    d0 = jax.block_until_ready(full(d0))
    dev = jax.devices()[0]
    device = f"{dev.platform}:{dev.device_kind}"
    active = int((np.asarray(d0._impl.contact.dist) < 0).sum(-1).max()) if d0._impl.contact.dist.size else 0
    print(f"# {device}, jax {jax.__version__}, {args.scenario} (nv {model.nv}), batch {args.batch}, "
          f"{args.steps} trips per call, best of {args.repeats}; solver_loop {cfg.solver_loop}, mass_ops "
          f"{cfg.mass_ops}, scatters {cfg.scatters}, tree_scans {cfg.tree_scans}, point_jacobians "
          f"{cfg.point_jacobians}, overrides "
          f"{over}; state after {args.warm} steps, up to {active} active contacts per environment",
          flush=True)  # fmt: skip
    print(f"{'phase':>50} {'compile s':>9} {'prefix us/step':>14} {'phase us/step':>13} {'share':>6}")
    steps_fns, rows, prev = phases(cfg.solver_loop), [], 0.0
    with physics.routines(cfg):  # the scene's routines
        lowered = [prefix_rollout(mx, args.steps, [f for _, f in steps_fns[:k]]).lower(d0)  # tracing: serial
                   for k in range(1, len(steps_fns) + 1)]  # fmt: skip

    def compile_timed(lo):
        t0 = time.perf_counter()
        return lo.compile(), time.perf_counter() - t0

    with concurrent.futures.ThreadPoolExecutor(args.compile_workers) as pool:  # XLA compiles off the GIL
        compiled = list(pool.map(compile_timed, lowered))
    for k in range(1, len(steps_fns) + 1):
        name = steps_fns[k - 1][0]
        exe, comp = compiled[k - 1]
        state = {"d": jax.block_until_ready(exe(d0))}  # warm-up

        def call(exe=exe, state=state) -> float:
            t = time.perf_counter()
            state["d"] = jax.block_until_ready(exe(state["d"]))  # the whole step moves on, as a rollout
            return time.perf_counter() - t

        us = best_of(call, args.repeats, 1.0) / (args.steps * args.batch) * 1e6  # per environment-step
        rows.append(dict(phase=name, compile_s=comp, prefix_us=us, phase_us=us - prev))
        prev = us
    total = rows[-1]["prefix_us"]
    for r in rows:
        r["share"] = r["phase_us"] / total
        print(f"{r['phase']:>50} {r['compile_s']:9.1f} {r['prefix_us']:14.4f} {r['phase_us']:13.4f} "
              f"{100 * r['share']:5.1f}%")  # fmt: skip
    # The last prefix is the whole step: the same state as physics.step from the same data.
    with physics.routines(cfg):
        one = prefix_rollout(mx, 1, [f for _, f in steps_fns])(d0)
    ref = jax.jit(jax.vmap(lambda y: physics.scene_step(mx, y, cfg)))(d0)
    diff = float(jnp.max(jnp.abs(one.qpos - ref.qpos)))
    print(f"# whole-step prefix against physics.step after one step: max |dq| = {diff:.2e}; physics "
          f"steps/s implied by the whole prefix: {1e6 / total:,.0f}")  # fmt: skip
    out = dict(device=device, scenario=args.scenario, batch=args.batch, steps=args.steps, warm=args.warm,
               solver_loop=cfg.solver_loop, overrides=over, active_contacts=active, rows=rows,
               check_max_dq=diff)  # fmt: skip
    if args.json:
        from tamarl_jax.train.run_dir import write_json_atomic

        write_json_atomic(args.json, out)
    return out


if __name__ == "__main__":
    main()
