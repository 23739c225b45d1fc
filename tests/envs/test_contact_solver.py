"""The exact contact solver (``solver_loop="exact"``), the straight-line M routines (``mass_ops``) and the
gathered tree sums (``scatters``).

References are independent of the code under test: float64 numpy (a brute-force search over active
sets for the LCP, ``numpy.linalg`` for M), and MJX's own CG solver run to convergence.
"""

import contextlib
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src import smooth, support
from mujoco.mjx._src import solver as mjx_solver

from tamarl_jax.envs import contact_solver, mass_matrix, physics, point_jacobians, scene, static_scatters

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from contact_solver_probe import brute_force_lcp  # noqa: E402  (float64 search over active sets)

BATCH, WARM = 4, 30


def _spd(rng, n):
    q = rng.normal(size=(n, n))
    return q @ q.T + 0.05 * n * np.eye(n)


def test_written_out_cholesky_solves_like_numpy():
    rng = np.random.default_rng(4)
    for n in (1, 5, 20):  # 20: complex's contact rows
        a = np.stack([_spd(rng, n) for _ in range(8)])
        r = rng.normal(size=(8, n))
        x = np.asarray(jax.jit(jax.vmap(contact_solver.spd_solve))(jnp.asarray(a, jnp.float32),
                                                                  jnp.asarray(r, jnp.float32)))  # fmt: skip
        want = np.linalg.solve(a, r[..., None])[..., 0]
        np.testing.assert_allclose(x, want, rtol=0, atol=2e-4 * np.abs(want).max(), err_msg=str(n))


def test_lcp_matches_brute_force_on_random_spd_problems():
    rng = np.random.default_rng(0)
    n, cases = 6, 200
    a = np.stack([_spd(rng, n) for _ in range(cases)])
    b = rng.normal(size=(cases, n))
    b[: cases // 4] = np.abs(b[: cases // 4])  # nothing pushes: the answer is f = 0
    f, settled = jax.jit(jax.vmap(lambda x, y: contact_solver.lcp(x, y, 6)))(
        jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    )
    f, settled = np.asarray(f), np.asarray(settled)
    assert (f[: cases // 4] == 0).all()
    ok = 0
    for k in range(cases):
        want = brute_force_lcp(a[k], b[k])
        if settled[k]:
            ok += 1
            np.testing.assert_allclose(f[k], want, rtol=1e-3, atol=1e-4 * (1 + np.abs(want).max()))
    # coupled random problems are harder than contacts (mostly one or two per arm); most still settle
    assert ok >= 0.9 * cases, ok


def test_lcp_reports_an_unsettled_active_set():
    a = jnp.asarray(_spd(np.random.default_rng(1), 5), jnp.float32)
    b = -jnp.ones(5, jnp.float32)
    _, settled_one = contact_solver.lcp(a, b, 1)  # one pass cannot confirm its own guess
    _, settled = contact_solver.lcp(a, b, 8)
    assert not bool(settled_one) and bool(settled)


@pytest.fixture(scope="module")
def pressing_states():
    """Simple's model and a batch of states with arms curled onto the casing (live contacts)."""
    cfg = scene.make_scene_config("simple")
    m, idx = scene.build_model(cfg)
    mx = mjx.put_model(m)
    rng = np.random.default_rng(5)
    cmd = rng.uniform(-1, 1, (BATCH,) + idx.command_limit.shape) * idx.command_limit
    cmd[..., ::2] = np.abs(cmd[..., ::2])  # positive x-bends curl toward the casing
    ctrl = jax.vmap(lambda c: scene.section_commands_to_ctrl(c, idx))(jnp.asarray(cmd, jnp.float32))

    def run(u):
        d = jax.vmap(lambda c: mjx.make_data(mx).replace(ctrl=c))(u)
        d = jax.lax.fori_loop(0, WARM, lambda _, x: jax.vmap(lambda y: physics.step(mx, y))(x), d)
        # the forward pass up to the solver, on which both solvers act
        for f in (mjx_forward.fwd_position, mjx_forward.fwd_velocity, mjx_forward.fwd_actuation,
                  mjx_forward.fwd_acceleration):  # fmt: skip
            d = jax.vmap(lambda y, f=f: f(mx, y))(d)
        return d

    d = jax.jit(run)(ctrl)
    assert int((np.asarray(d._impl.contact.dist) < 0).sum()) >= BATCH  # the solvers have work to do
    return mx, d


@pytest.fixture(scope="module")
def tiny_sparse():
    """``tiny`` with arm-obstacle contacts and MJX's sparse M layout: the options' tracing checks need a
    sparse model with contact rows, not simple's size (each trace of simple's step takes ~10 s)."""
    cfg = scene.make_scene_config("tiny", arm_obstacle_contacts=True, jacobian="sparse")
    m, _ = scene.build_model(cfg)
    mx = mjx.put_model(m)
    assert support.is_sparse(mx) and (mjx.make_data(mx)._impl.contact.dim == 1).any()
    return mx


def test_exact_solver_is_the_lcp_optimum_and_the_converged_cg_answer(pressing_states):
    mx, d = pressing_states
    exact = jax.jit(jax.vmap(lambda y: contact_solver.solve(mx, y)))(d)
    a, b, _ = jax.jit(jax.vmap(lambda y: contact_solver.contact_system(mx, y)))(d)
    a, b, f = np.asarray(a), np.asarray(b), np.asarray(exact._impl.efc_force)
    for k in range(BATCH):
        want = brute_force_lcp(a[k], b[k])
        np.testing.assert_allclose(f[k], want, rtol=1e-4, atol=1e-5 * (1 + np.abs(want).max()))
    conv = mx.replace(opt=mx.opt.replace(iterations=200, tolerance=1e-12, ls_iterations=40))
    cg = jax.jit(jax.vmap(lambda y: mjx_solver.solve(conv, y)))(d)
    scale = np.abs(np.asarray(cg.qacc)).max()
    np.testing.assert_allclose(np.asarray(exact.qacc), np.asarray(cg.qacc), rtol=0, atol=1e-2 * scale)
    # and the scene's default CG-3 is much farther from that optimum than the exact solve
    cg3 = jax.jit(jax.vmap(lambda y: mjx_solver.solve(mx, y)))(d)
    err = lambda q: np.abs(np.asarray(q) - np.asarray(cg.qacc)).max()  # noqa: E731
    assert err(exact.qacc) < err(cg3.qacc)


def test_exact_solver_refuses_rows_it_does_not_solve():
    with pytest.raises(ValueError, match="frictionless contacts only"):
        scene.make_scene_config("simple", contact_condim=3)  # the config says so first
    cfg = scene.make_scene_config("simple", contact_condim=3, solver_loop="unrolled")
    m, _ = scene.build_model(cfg)
    mx = mjx.put_model(m)
    with pytest.raises(ValueError, match="frictionless contacts only"):
        jax.eval_shape(lambda dd: physics.step(mx, dd, "exact"), mjx.make_data(mx))


def test_straight_line_mass_matrix_routines_equal_mjx_and_float64(pressing_states):
    mx, d = pressing_states
    assert support.is_sparse(mx)  # simple: nv = 60, MJX's sparse layout
    x = jnp.asarray(np.random.default_rng(2).normal(size=(BATCH, mx.nv)), jnp.float32)

    def both(y, v):
        ref, ours = smooth.factor_m(mx, y), mass_matrix.factor_m(mx, y)
        fenced = mass_matrix.factor_m(mx, y, barrier=True)  # mass_ops="unrolled_barrier"
        return (ref._impl.qLD, ours._impl.qLD, smooth.solve_m(mx, ref, v), mass_matrix.solve_m(mx, ours, v),
                support.mul_m(mx, y, v), mass_matrix.mul_m(mx, y, v), support.full_m(mx, y),
                (fenced._impl.qLD, fenced._impl.qLDiagInv, mass_matrix.solve_m(mx, fenced, v, barrier=True),
                 mass_matrix.mul_m(mx, y, v, barrier=True), ours._impl.qLDiagInv))  # fmt: skip

    q_ref, q, s_ref, s, p_ref, p, full, fenced = jax.jit(jax.vmap(both))(d, x)
    q_ref, q, s_ref, s, p_ref, p, full = (np.asarray(t) for t in (q_ref, q, s_ref, s, p_ref, p, full))
    # the barrier changes where XLA may fuse, not the arithmetic: the same values to float rounding
    q_b, dinv_b, s_b, p_b, dinv = (np.asarray(t) for t in fenced)
    np.testing.assert_allclose(q_b, q, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(dinv_b, dinv, rtol=1e-6, atol=0)
    np.testing.assert_allclose(s_b, s, rtol=1e-6, atol=1e-6 * np.abs(s).max())
    np.testing.assert_allclose(p_b, p, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(q, q_ref, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(p, p_ref, rtol=1e-6, atol=1e-6)
    sc = np.abs(s_ref).max()
    np.testing.assert_allclose(s, s_ref, rtol=1e-5, atol=1e-6 * sc)
    x64, full = np.asarray(x, np.float64), full.astype(np.float64)
    for k in range(BATCH):
        np.testing.assert_allclose(p[k], full[k] @ x64[k], rtol=1e-4, atol=1e-5)
        want = np.linalg.solve(full[k], x64[k])
        np.testing.assert_allclose(s[k], want, rtol=0, atol=1e-4 * np.abs(want).max())


def test_unrolled_mass_ops_are_traced_or_the_step_fails(tiny_sparse, monkeypatch):
    mx = tiny_sparse
    d = mjx.make_data(mx)
    for kind in ("unrolled", "unrolled_barrier"):
        jax.eval_shape(lambda dd, kind=kind: physics.step(mx, dd, "exact", kind), d)
    # the barrier variant's step holds the barriers (and the plain one none of them)
    text = {kind: jax.jit(lambda dd, kind=kind: physics.step(mx, dd, "exact", kind)).lower(d).as_text()
            for kind in ("unrolled", "unrolled_barrier")}  # fmt: skip
    assert "optimization_barrier" in text["unrolled_barrier"]
    assert "optimization_barrier" not in text["unrolled"]
    monkeypatch.setattr(physics, "_mass_ops", lambda kind, calls: contextlib.nullcontext())
    for kind in ("unrolled", "unrolled_barrier"):
        with pytest.raises(RuntimeError, match=f"mass_ops='{kind}'.*did not call smooth.factor_m"):
            jax.eval_shape(lambda dd, kind=kind: physics.step(mx, dd, "exact", kind), d)


def test_gathered_segment_sum_equals_jax_segment_sum():
    """Static ids with 0-4 rows per segment, ids out of range (dropped) and empty segments."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        n, rows = int(rng.integers(1, 9)), int(rng.integers(1, 15))
        ids = rng.integers(-1, n + 1, rows)
        x = jnp.asarray(rng.normal(size=(rows, 3, 2)), jnp.float32)
        want = jax.ops.segment_sum(x, jnp.asarray(ids), n)
        got = static_scatters.segment_sum(x, ids, n)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6, err_msg=str(ids))
    x = jnp.arange(6.0)
    np.testing.assert_array_equal(static_scatters.segment_sum(x, np.arange(6), 6), x)  # one row each: a slice
    np.testing.assert_array_equal(
        static_scatters.segment_sum(x, np.full(6, 9), 3), np.zeros(3)
    )  # ids too large


def test_gathered_quaternion_and_diagonal_add_equal_mjx():
    from mujoco.mjx._src import math as mjx_math

    rng = np.random.default_rng(1)
    for _ in range(10):
        axis, angle = jnp.asarray(rng.normal(size=3), jnp.float32), jnp.float32(rng.normal() * 3)
        np.testing.assert_array_equal(static_scatters.axis_angle_to_quat(axis, angle),
                                      mjx_math.axis_angle_to_quat(axis, angle))  # fmt: skip
    x, v = (
        jnp.asarray(rng.normal(size=(7, 2)), jnp.float32),
        jnp.asarray(rng.normal(size=(3, 2)), jnp.float32),
    )
    for idx in (np.array([0, 4, 6]), np.array([5, 1, 2]), np.array([2, 2, 3])):  # the last: repeated ids
        np.testing.assert_allclose(static_scatters.add_at(x, idx, v), x.at[idx].add(v), rtol=1e-6, atol=1e-6)


def _substatic_scatters64(parent: np.ndarray, x: np.ndarray) -> np.ndarray:
    """float64 reference: every body's value plus those of all bodies below it."""
    out = x.astype(np.float64).copy()
    for b in range(len(parent) - 1, 0, -1):  # children have larger ids than their parents
        out[parent[b]] += out[b]
    return out


def test_gathered_static_scatters_equal_mjx_and_float64(pressing_states):
    """kinematics, com_pos, crb and rne (MJX's tree scans) with scatters='gather' against MJX's scatters
    and, for the composite inertias, against float64 subtree sums."""
    mx, d = pressing_states

    def routines(y):
        y = smooth.com_pos(mx, smooth.kinematics(mx, y))
        y = smooth.crb(mx, y)
        y = smooth.rne(mx, smooth.com_vel(mx, y))
        return y.subtree_com, y._impl.cinert, y._impl.crb, y.qfrc_bias, y.xquat, y._impl.M

    ref = [np.asarray(t) for t in jax.jit(jax.vmap(routines))(d)]
    calls: list = []
    with physics._scatters("gather", calls):
        ours = [np.asarray(t) for t in jax.jit(jax.vmap(lambda y: routines(y)))(d)]
    assert {"segment_sum", "axis_angle_to_quat", "make_m"} <= set(calls)
    for name, r, o in zip(
        ("subtree_com", "cinert", "crb", "qfrc_bias", "xquat", "M"), ref, ours, strict=True
    ):
        np.testing.assert_allclose(o, r, rtol=1e-5, atol=1e-6 * np.abs(r).max(), err_msg=name)
    parent = np.asarray(mx.body_parentid)
    for k in range(BATCH):
        want = _substatic_scatters64(parent, ours[1][k])
        want[0] = 0.0  # MJX zeroes the world body's composite inertia
        np.testing.assert_allclose(ours[2][k], want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def test_gathered_static_scatters_are_traced_or_the_step_fails(tiny_sparse, monkeypatch):
    mx = tiny_sparse
    d = mjx.make_data(mx)
    jax.eval_shape(lambda dd: physics.step(mx, dd, "exact", "mjx", "gather"), d)
    monkeypatch.setattr(physics, "_scatters", lambda kind, calls: contextlib.nullcontext())
    with pytest.raises(RuntimeError, match=r"did not call \['axis_angle_to_quat', 'make_m', 'segment_sum'\]"):
        jax.eval_shape(lambda dd: physics.step(mx, dd, "exact", "mjx", "gather"), d)


def _tree_routines(mx, y):
    """MJX's body-tree scans in step order (rne has two), and what each of them writes."""
    y = smooth.com_pos(mx, smooth.kinematics(mx, y))
    y = smooth.crb(mx, y)
    y = smooth.rne(mx, smooth.com_vel(mx, y))
    return dict(xpos=y.xpos, xquat=y.xquat, subtree_com=y.subtree_com, cinert=y._impl.cinert,
                crb=y._impl.crb, cvel=y.cvel, cdof_dot=y.cdof_dot, qfrc_bias=y.qfrc_bias)  # fmt: skip


def test_tree_scan_barriers_change_no_value(tiny_sparse):
    """tree_scans='barrier' fences the tree scans' inputs and every level's results with an
    optimization_barrier: where XLA may fuse changes, the arithmetic does not (random joint states)."""
    mx = tiny_sparse
    rng = np.random.default_rng(6)
    q = jnp.asarray(rng.uniform(-1, 1, (BATCH, mx.nq)), jnp.float32)
    v = jnp.asarray(rng.normal(size=(BATCH, mx.nv)), jnp.float32)
    d = jax.vmap(lambda a, b: mjx.make_data(mx).replace(qpos=a, qvel=b))(q, v)
    ref = jax.jit(jax.vmap(lambda y: _tree_routines(mx, y)))(d)
    calls: list = []
    with physics._tree_scans("barrier", calls):
        fenced_fn = jax.jit(jax.vmap(lambda y: _tree_routines(mx, y)))
        ours = fenced_fn(d)
        text = fenced_fn.lower(d).as_text()
    assert calls.count("body_tree") == 6  # kinematics, com_pos, crb, com_vel, rne (down, then up)
    parent, depth = np.asarray(mx.body_parentid), np.zeros(mx.nbody, int)
    for b in range(1, mx.nbody):
        depth[b] = depth[parent[b]] + 1
    # at least one barrier per tree level (below the world body) in each of the six scans
    assert text.count("optimization_barrier") >= 6 * depth.max() > 6
    assert "optimization_barrier" not in jax.jit(jax.vmap(lambda y: _tree_routines(mx, y))).lower(d).as_text()
    for name in ref:
        r, o = np.asarray(ref[name]), np.asarray(ours[name])
        np.testing.assert_allclose(o, r, rtol=1e-6, atol=1e-6 * np.abs(r).max(), err_msg=name)


def test_tree_scan_barriers_are_traced_or_the_step_fails(tiny_sparse, monkeypatch):
    mx = tiny_sparse
    d = mjx.make_data(mx)
    jax.eval_shape(lambda dd: physics.step(mx, dd, "exact", "mjx", "mjx", "barrier"), d)
    monkeypatch.setattr(physics, "_tree_scans", lambda kind, calls: contextlib.nullcontext())
    with pytest.raises(RuntimeError, match="tree_scans='barrier'.*did not call scan.body_tree"):
        jax.eval_shape(lambda dd: physics.step(mx, dd, "exact", "mjx", "mjx", "barrier"), d)


def test_solve_records_unsettled_active_sets_in_solver_niter(pressing_states):
    """solver_niter is iterations where lcp's active set settled and iterations + 1 where it had not."""
    mx, d = pressing_states
    # and the same states with random reference accelerations: harder problems, where one pass
    # leaves sets unsettled (the live contacts alone mostly settle in one)
    aref = np.asarray(d._impl.efc_aref)
    noise = np.random.default_rng(3).normal(size=aref.shape) * (1 + np.abs(aref).max())
    hard = d.tree_replace({"_impl.efc_aref": jnp.asarray(np.where(aref != 0, noise, 0.0), aref.dtype)})
    d = jax.tree.map(lambda x, y: jnp.concatenate([x, y]), d, hard)
    a, b, _ = jax.jit(jax.vmap(lambda y: contact_solver.contact_system(mx, y)))(d)
    for passes in (1, 3):
        mp = mx.replace(opt=mx.opt.replace(iterations=passes))
        out = jax.jit(jax.vmap(lambda y, mp=mp: contact_solver.solve(mp, y)))(d)
        _, settled = jax.jit(jax.vmap(lambda x, y, p=passes: contact_solver.lcp(x, y, p)))(a, b)
        settled = np.asarray(settled)
        niter = np.asarray(out._impl.solver_niter)
        np.testing.assert_array_equal(niter, np.where(settled, passes, passes + 1))
        flagged = jax.vmap(lambda y, mp=mp: contact_solver.unsettled(mp, y))(out)
        np.testing.assert_array_equal(np.asarray(flagged), ~settled)
        if passes == 1:
            assert not settled.all() and settled.any()  # both outcomes occur: the check is not vacuous


def test_env_counts_unsettled_contact_solves_per_substep(monkeypatch):
    """The env's ``unsettled`` metric counts every substep whose solve reports an unsettled set."""
    from tamarl_jax.envs import make_env

    env = make_env("tiny", safety="off", num_initial_states=2)
    s = env.reset(jax.random.key(0))
    a = env.sample_action(jax.random.key(1))
    assert env.cfg.scene.solver_loop == "exact" and env.cfg.scene.substeps > 1
    monkeypatch.setattr(contact_solver, "unsettled", lambda m, d: jnp.asarray(True))
    stepped = jax.jit(env.step)(s, a)  # traced while the patch holds
    assert stepped.metrics["unsettled"].shape == ()
    assert float(stepped.metrics["unsettled"]) == env.cfg.scene.substeps


def test_table_point_jacobians_match_mjx_and_float64_mujoco(pressing_states):
    """point_jacobians='table': the rows of MJX's frictionless contacts and its generalised force of
    random xfrc_applied; the rows' Jacobian also that of MuJoCo's own mj_jac in float64 (an
    independent reference: C's point Jacobians of both bodies)."""
    import mujoco
    from mujoco.mjx._src import constraint

    mx, d = pressing_states
    xfrc = np.random.default_rng(7).normal(size=(BATCH, mx.nbody, 6)).astype(np.float32)
    d = d.replace(xfrc_applied=jnp.asarray(xfrc))
    ref = jax.jit(jax.vmap(lambda y: constraint._efc_contact_frictionless(mx, y)))(d)
    ours = jax.jit(jax.vmap(lambda y: point_jacobians.efc_contact_frictionless(mx, y)))(d)
    for name in ("J", "pos_aref", "pos_imp", "invweight", "solref", "solimp", "margin", "frictionloss"):
        r, o = np.asarray(getattr(ref, name)), np.asarray(getattr(ours, name))
        np.testing.assert_allclose(o, r, rtol=1e-5, atol=1e-6 * (1 + np.abs(r).max()), err_msg=name)
    q_ref = np.asarray(jax.jit(jax.vmap(lambda y: support.xfrc_accumulate(mx, y)))(d))
    q = np.asarray(jax.jit(jax.vmap(lambda y: point_jacobians.xfrc_accumulate(mx, y)))(d))
    np.testing.assert_allclose(q, q_ref, rtol=0, atol=1e-5 * np.abs(q_ref).max())
    m, _ = scene.build_model(scene.make_scene_config("simple"))
    md = mujoco.MjData(m)
    con, jac = d._impl.contact, np.asarray(ours.J)
    live = 0
    for k in range(BATCH):
        md.qpos[:] = np.asarray(d.qpos[k], np.float64)
        mujoco.mj_kinematics(m, md)
        mujoco.mj_comPos(m, md)
        want_q = np.zeros(m.nv)
        for b in range(1, m.nbody):
            mujoco.mj_applyFT(m, md, xfrc[k, b, :3].astype(np.float64), xfrc[k, b, 3:].astype(np.float64),
                              md.xipos[b], b, want_q)  # fmt: skip
        np.testing.assert_allclose(q[k], want_q, rtol=0, atol=2e-5 * np.abs(want_q).max())
        for c in range(jac.shape[1]):
            if not float(con.dist[k, c]) - float(con.includemargin[k, c]) < 0:
                assert not jac[k, c].any()  # inactive rows are zero, as MJX's
                continue
            live += 1
            point, normal = np.asarray(con.pos[k, c], np.float64), np.asarray(con.frame[k, c, 0], np.float64)
            rows = []
            for g in np.asarray(con.geom[k, c]):
                jp = np.zeros((3, m.nv))
                mujoco.mj_jac(m, md, jp, None, point, int(m.geom_bodyid[g]))
                rows.append(normal @ jp)
            want = rows[1] - rows[0]
            np.testing.assert_allclose(jac[k, c], want, rtol=0, atol=2e-5 * (1 + np.abs(want).max()))
    assert live >= BATCH  # live contacts were compared, not only zeros


def test_table_point_jacobians_are_traced_or_the_step_fails(tiny_sparse, monkeypatch):
    mx = tiny_sparse
    d = mjx.make_data(mx)
    jax.eval_shape(lambda dd: physics.step(mx, dd, "exact", "mjx", "mjx", "mjx", "table"), d)
    monkeypatch.setattr(physics, "_point_jacobians", lambda kind, calls: contextlib.nullcontext())
    want = r"point_jacobians='table'.*did not call \['efc_contact_frictionless', 'xfrc_accumulate'\]"
    with pytest.raises(RuntimeError, match=want):
        jax.eval_shape(lambda dd: physics.step(mx, dd, "exact", "mjx", "mjx", "mjx", "table"), d)
