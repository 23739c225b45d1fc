"""Is explicit joint damping (``eulerdamp=false``) stable and accurate enough for the arms? (not a test)

    .venv/bin/python benchmarks/eulerdamp_probe.py --scenarios simple complex

MuJoCo's Euler integrator by default integrates joint damping implicitly (``eulerdamp``), at the cost of
one more factorization of the mass matrix per step. Switched off, damping is explicit, which is stable
only while ``h * lambda_max(M^-1 D) < 2``. This prints, per scenario and setting, with MuJoCo's C
engine in float64 (the physics is the same model MJX steps in float32):

- ``h*lam(M^-1 D)``: the largest ``h * lambda(M^-1 D)`` over random configurations, and the bound that
  holds in every configuration, ``h * max_i(damping_i / armature_i)`` (``M >= diag(armature)``);
- ``rho``: the largest spectral radius of the linearised Euler update (joint springs, servo gains and
  damping; no contacts), over the same configurations: below 1 is stable;
- tip error: the arm tips' distance (RMS and max over arms, control steps and episodes, mm) from a
  reference stepped at a tenth of the time step, under the same smooth random section commands that
  also curl the arms onto the casing;
- ``pen. mm``: the deepest arm-obstacle penetration seen in those rollouts (every physics step).

The reference row's tip columns compare the reference with its own explicit-damping twin (same fine
step): a check that the reference has converged, so that it can judge the two settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import mujoco
import numpy as np

from tamarl_jax.envs import scene
from tamarl_jax.train.run_dir import write_json_atomic


def _stiffness(m: mujoco.MjModel) -> np.ndarray:
    """Position stiffness per DoF: the joint spring plus the servo's ``-biasprm[1]`` (= kp)."""
    k = m.jnt_stiffness[m.dof_jntid].astype(np.float64).copy()
    for a in range(m.nu):
        k[m.jnt_dofadr[m.actuator_trnid[a, 0]]] += -m.actuator_biasprm[a, 1]
    return k


def linear_stability(m: mujoco.MjModel, eulerdamp: bool, configs: int, seed: int) -> tuple[float, float]:
    """(max h*lambda(M^-1 D), max spectral radius of the linearised Euler update) over random qpos."""
    d, h, n = mujoco.MjData(m), m.opt.timestep, m.nv
    K, D, eye = np.diag(_stiffness(m)), np.diag(m.dof_damping), np.eye(m.nv)
    rng = np.random.default_rng(seed)
    lam = rho = 0.0
    for c in range(configs):
        d.qpos[:] = 0.0 if c == 0 else rng.uniform(-1.0, 1.0, m.nq)
        mujoco.mj_forward(m, d)
        M = np.zeros((n, n))
        mujoco.mj_fullM(m, d, M)
        lam = max(lam, h * np.linalg.eigvals(np.linalg.solve(M, D)).real.max())
        Mi = np.linalg.inv(M + h * D) if eulerdamp else np.linalg.inv(M)
        B, C = Mi @ D, Mi @ K  # v' = (I - hB) v - hC q ;  q' = q + h v'
        A = np.block([[eye - h * h * C, h * (eye - h * B)], [-h * C, eye - h * B]])
        rho = max(rho, float(np.abs(np.linalg.eigvals(A)).max()))
    return lam, rho


def command_plan(idx, episodes: int, control_steps: int, seed: int) -> np.ndarray:
    """[episodes, control_steps, N, C] section commands: piecewise-linear between random waypoints
    every 20 control steps (1 s), within the limits; every third waypoint curls all sections toward the
    casing (+x bend at the limit) so that the arms press on it."""
    rng = np.random.default_rng(seed)
    lim = np.asarray(idx.command_limit, np.float64)
    n_way = control_steps // 20 + 2
    way = rng.uniform(-1.0, 1.0, (episodes, n_way) + lim.shape) * lim
    way[:, 2::3, :, 0::2] = lim[None, None, :, 0::2]
    t = np.arange(control_steps) / 20.0
    i0, frac = np.floor(t).astype(int), (t - np.floor(t))[None, :, None, None]
    return way[:, i0] * (1 - frac) + way[:, i0 + 1] * frac


def rollout(m: mujoco.MjModel, idx, plan: np.ndarray, substeps: int) -> tuple[np.ndarray, float, bool]:
    """Tips [episodes, control_steps, N, 3], the deepest arm-obstacle penetration (m), all finite."""
    d = mujoco.MjData(m)
    tip_site = np.asarray(idx.tip_site_ids)
    tips = np.zeros(plan.shape[:3] + (3,))
    pen, finite = 0.0, True
    ctrl = np.asarray(scene.section_commands_to_ctrl(plan, idx), np.float64)  # [E, T, nu]
    for e in range(plan.shape[0]):
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        for t in range(plan.shape[1]):
            d.ctrl[:] = ctrl[e, t]
            for _ in range(substeps):
                mujoco.mj_step(m, d)
                if d.ncon:
                    pen = max(pen, -float(d.contact.dist[: d.ncon].min()))
            finite &= bool(np.isfinite(d.qpos).all())
            mujoco.mj_kinematics(m, d)  # tips at the state reached, not the last step's start
            tips[e, t] = d.site_xpos[tip_site]
    return tips, pen, finite


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=["simple", "complex"])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--control-steps", type=int, default=200, help="per episode (50 ms each by default)")
    ap.add_argument("--configs", type=int, default=100, help="random configurations for the linear check")
    ap.add_argument("--refine", type=int, default=10, help="the reference's time step is h / refine")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write {meta, rows} to this JSON file (atomically)")
    args = ap.parse_args(argv)
    print(f"# mujoco {mujoco.__version__} (C engine, float64); {args.episodes} episodes x "
          f"{args.control_steps} control steps; reference: h / {args.refine}, eulerdamp on")  # fmt: skip
    cols = (
        "scenario  eulerdamp  h ms  h*lam(M^-1 D)  bound  rho       tip RMS mm  tip max mm  pen. mm  finite"
    )
    print(cols)
    rows = []
    for name in args.scenarios:
        base = scene.make_scene_config(name)
        ref_cfg = dataclasses.replace(base, timestep=base.timestep / args.refine, eulerdamp=True)
        m_ref, idx = scene.build_model(ref_cfg)
        plan = command_plan(idx, args.episodes, args.control_steps, args.seed)
        ref_tips, ref_pen, _ = rollout(m_ref, idx, plan, base.substeps * args.refine)
        for damp in (True, False):
            m, _ = scene.build_model(dataclasses.replace(base, eulerdamp=damp))
            lam, rho = linear_stability(m, damp, args.configs, args.seed)
            bound = m.opt.timestep * float(np.max(m.dof_damping / m.dof_armature))
            tips, pen, finite = rollout(m, idx, plan, base.substeps)
            err = np.linalg.norm(tips - ref_tips, axis=-1) * 1e3
            row = dict(scenario=name, eulerdamp=damp, h=m.opt.timestep, lam=lam, bound=bound, rho=rho,
                       tip_rms_mm=float(np.sqrt(np.mean(err**2))), tip_max_mm=float(err.max()),
                       pen_mm=pen * 1e3, finite=finite)  # fmt: skip
            rows.append(row)
            print(f"{name:>8}  {str(damp):>9}  {row['h'] * 1e3:4.1f}  {lam:13.3f}  {bound:5.2f}  {rho:.5f}  "
                  f"{row['tip_rms_mm']:10.2f}  {row['tip_max_mm']:10.2f}  {row['pen_mm']:7.1f}  "
                  f"{finite}")  # fmt: skip
        # The reference's own error: the same fine step with explicit damping (h / refine keeps
        # h * lambda near 0.15, where the two treatments should agree); small next to the rows above
        # means the reference has converged in the time step.
        m_chk, _ = scene.build_model(dataclasses.replace(ref_cfg, eulerdamp=False))
        chk_tips, _, _ = rollout(m_chk, idx, plan, base.substeps * args.refine)
        chk = np.linalg.norm(chk_tips - ref_tips, axis=-1) * 1e3
        rows.append(dict(scenario=name, eulerdamp="reference", h=ref_cfg.timestep, pen_mm=ref_pen * 1e3,
                         check_rms_mm=float(np.sqrt(np.mean(chk**2))),
                         check_max_mm=float(chk.max())))  # fmt: skip
        print(f"{name:>8}  reference  {ref_cfg.timestep * 1e3:4.1f}  {'':13}  {'':5}  {'':7}  "
              f"{rows[-1]['check_rms_mm']:10.2f}  {rows[-1]['check_max_mm']:10.2f}  {ref_pen * 1e3:7.1f}"
              "  (tip columns: the reference with eulerdamp off against itself on)")  # fmt: skip
    if args.json:
        meta = dict(
            mujoco=mujoco.__version__, argv=sys.argv[1:] if argv is None else argv, cpu_count=os.cpu_count()
        )
        write_json_atomic(args.json, dict(meta=meta, rows=rows))
    return rows


if __name__ == "__main__":
    main()
