"""How exact is ``solver_loop="exact"``, and how far is MJX's CG-3 from the optimum? (a probe, not a test)

    python benchmarks/contact_solver_probe.py --scenarios simple complex --json results/contact_probe.json

On states of a running simulation with arms curled onto the casing (random section commands with
positive x-bends, ``--warm`` physics steps, a snapshot every ``--every`` steps), the forward pass is run
up to the solver and then solved four ways: the exact contact-space solve with 1..``--max-passes``
active-set passes, MJX's CG with the scene's 3 iterations, and MJX's CG with 300 iterations and
tolerance 1e-14 (the converged yardstick). Columns: how many environments' active sets had settled
(the solve is exact), the largest contact-force error against a float64 brute-force search over
active sets (relative to the largest force), and the largest qacc error against converged CG
(relative to the largest |qacc| of that environment), for the exact solve and for CG-3.
"""

from __future__ import annotations

import argparse
import itertools

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src import solver as mjx_solver

from tamarl_jax.envs import contact_solver, physics, scene
from tamarl_jax.train.run_dir import write_json_atomic


def brute_force_lcp(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """f >= 0 with w = a f + b >= 0 and f'w = 0, by trying active sets in order of size (float64)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    n, tol = len(b), 1e-9 * (1 + np.abs(b).max())
    live = [i for i in range(n) if b[i] < 0 or np.abs(a[i]).sum() > abs(a[i, i])]  # padded rows stay 0
    for r in range(len(live) + 1):
        for s in itertools.combinations(live, r):
            s, f = list(s), np.zeros(n)
            if s:
                f[s] = np.linalg.solve(a[np.ix_(s, s)], -b[s])
            if (f >= -tol).all() and (a @ f + b >= -tol).all():
                return f
    raise RuntimeError("no complementary solution found")


def _pre_solver(mx, d):
    for f in (mjx_forward.fwd_position, mjx_forward.fwd_velocity, mjx_forward.fwd_actuation,
              mjx_forward.fwd_acceleration):  # fmt: skip
        d = f(mx, d)
    return d


def probe(name: str, batch: int, warm: int, every: int, max_passes: int, seed: int) -> list[dict]:
    cfg = scene.make_scene_config(name)
    model, idx = scene.build_model(cfg)
    mx = mjx.put_model(model)
    if mjx.make_data(mx)._impl.nefc == 0:  # the rows contact_solver.check_model counts
        raise SystemExit(f"scenario {name!r} has no contact rows (arm-obstacle contacts off)")
    rng = np.random.default_rng(seed)
    cmd = rng.uniform(-1, 1, (batch,) + idx.command_limit.shape) * idx.command_limit
    cmd[..., ::2] = np.abs(cmd[..., ::2])  # positive x-bends curl toward the casing
    ctrl = jax.vmap(lambda c: scene.section_commands_to_ctrl(c, idx))(jnp.asarray(cmd, jnp.float32))
    d = jax.jit(jax.vmap(lambda c: mjx.make_data(mx).replace(ctrl=c)))(ctrl)
    run = jax.jit(lambda x: jax.lax.fori_loop(0, every, lambda _, y: jax.vmap(
        lambda z: physics.scene_step(mx, z, cfg))(y), x))  # fmt: skip
    states = []
    for _ in range(warm // every):
        d = run(d)
        states.append(jax.jit(jax.vmap(lambda y: _pre_solver(mx, y)))(d))
    conv = mx.replace(opt=mx.opt.replace(iterations=300, tolerance=1e-14, ls_iterations=50))
    cg_conv = jax.jit(jax.vmap(lambda y: mjx_solver.solve(conv, y)))
    cg3 = jax.jit(jax.vmap(lambda y: mjx_solver.solve(mx, y)))
    system = jax.jit(jax.vmap(lambda y: contact_solver.contact_system(mx, y)[:2]))

    def exact(passes):
        mp = mx.replace(opt=mx.opt.replace(iterations=passes))

        def one(y):
            a, b, _ = contact_solver.contact_system(mp, y)
            return contact_solver.solve(mp, y), contact_solver.lcp(a, b, passes)[1]

        return jax.jit(jax.vmap(one))

    refs = []
    for st in states:
        a, b = (np.asarray(x) for x in system(st))
        refs.append((np.stack([brute_force_lcp(a[k], b[k]) for k in range(batch)]),
                     np.asarray(cg_conv(st).qacc), np.asarray(cg3(st).qacc)))  # fmt: skip
    rel = lambda q, ref: (np.abs(q - ref).max(-1) / (np.abs(ref).max(-1) + 1e-9)).max()  # noqa: E731
    active = sum(int((f > 0).sum()) for f, _, _ in refs)
    cg3_err = max(rel(q3, qc) for _, qc, q3 in refs)
    rows = []
    for passes in range(1, max_passes + 1):
        fn, settled, f_err, q_err = exact(passes), 0, 0.0, 0.0
        for st, (f_ref, qc, _) in zip(states, refs, strict=True):
            out, ok = fn(st)
            settled += int(np.sum(ok))
            f = np.asarray(out._impl.efc_force)
            f_err = max(f_err, float((np.abs(f - f_ref).max(-1) / (np.abs(f_ref).max(-1) + 1e-9)).max()))
            q_err = max(q_err, float(rel(np.asarray(out.qacc), qc)))
        rows.append(dict(scenario=name, passes=passes, states=len(states) * batch, settled=settled,
                         active_contacts=active, force_err=f_err, qacc_err_exact=q_err,
                         qacc_err_cg3=float(cg3_err)))  # fmt: skip
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=["simple"])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--warm", type=int, default=60, help="physics steps in all")
    ap.add_argument("--every", type=int, default=10, help="physics steps between snapshots")
    ap.add_argument("--max-passes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    print(f"# {dev.platform}:{dev.device_kind}, jax {jax.__version__}; batch {args.batch}, snapshots every "
          f"{args.every} of {args.warm} physics steps (arms curled onto the casing)")  # fmt: skip
    print(f"{'scenario':>9} {'passes':>6} {'settled':>13} {'active':>6} {'|f - brute| rel':>15} "
          f"{'qacc err exact':>14} {'qacc err CG-3':>13}")  # fmt: skip
    rows = []
    for name in args.scenarios:
        for r in probe(name, args.batch, args.warm, args.every, args.max_passes, args.seed):
            rows.append(r)
            print(f"{r['scenario']:>9} {r['passes']:>6} {r['settled']:>6}/{r['states']:<6} "
                  f"{r['active_contacts']:>6} {r['force_err']:>15.2e} {r['qacc_err_exact']:>14.2e} "
                  f"{r['qacc_err_cg3']:>13.2e}", flush=True)  # fmt: skip
    if args.json:
        out = dict(device=f"{dev.platform}:{dev.device_kind}", args=vars(args), rows=rows)
        write_json_atomic(args.json, out, indent=1)
    return rows


if __name__ == "__main__":
    main()
