"""Generated MJCF scenes: compile, sizes, MJX rollouts, bending direction, centerlines, contact filtering."""

import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import collision_driver

from tamarl_jax.envs import scene

BATCH = 8
STEPS = 60


@pytest.fixture(scope="module")
def models():
    out = {}
    for name in scene.SCENARIO_NAMES:
        cfg = scene.make_scene_config(name)
        m, idx = scene.build_model(cfg)
        out[name] = (cfg, m, idx)
    return out


def _commands(idx, rng):
    """Batch of section commands: 0 straight, 1 section-0 bend +x, 2 bend +y, 3 bend -x, rest random."""
    cmd = np.zeros((BATCH,) + idx.command_limit.shape, np.float32)
    cmd[1, :, 0], cmd[2, :, 1], cmd[3, :, 0] = 0.25, 0.25, -0.25  # small enough to touch nothing
    cmd[4:] = rng.uniform(-1, 1, cmd[4:].shape) * idx.command_limit
    return cmd


@pytest.fixture(scope="module")
def simple_rollout(models):
    """One compiled jit+vmap+scan rollout of ``simple`` (contacts on) over 8 environments."""
    cfg, m, idx = models["simple"]
    mx = mjx.put_model(m)
    cmd = _commands(idx, np.random.default_rng(0))

    @jax.jit
    def ctrl_of(c):
        return jax.vmap(lambda ci: scene.section_commands_to_ctrl(ci, idx))(c)

    def rollout(ctrl):
        d0 = jax.vmap(lambda c: mjx.make_data(mx).replace(ctrl=c))(ctrl)

        def body(d, _):
            return jax.vmap(mjx.step, in_axes=(None, 0))(mx, d), None

        return jax.lax.scan(body, d0, None, length=STEPS)[0]

    d = jax.jit(rollout)(ctrl_of(jnp.asarray(cmd)))
    return cfg, m, idx, cmd, jax.device_get(d)


def test_unknown_scenario_raises_with_valid_names():
    valid = r"valid names: \['simple', 'medium', 'complex', 'simple_arc', 'tiny'\]"
    with pytest.raises(ValueError, match=r"unknown scenario 'huge'; " + valid):
        scene.make_scene_config("huge")


@pytest.mark.parametrize(
    "name, arms, targets",
    [("simple", 4, 4), ("medium", 6, 6), ("complex", 10, 8), ("simple_arc", 4, 4), ("tiny", 2, 2)],
)
def test_scenarios_compile_with_expected_sizes(models, name, arms, targets):
    cfg, m, idx = models[name]
    xml = scene.build_mjcf(cfg)
    assert "file=" not in xml
    mujoco.MjModel.from_xml_string(xml)
    mjx.put_model(m)
    assert cfg.num_arms == idx.num_arms == arms and len(idx.target_site_ids) == targets
    assert {a.name for a in cfg.arm_types} == {"reacher", "nimble"}  # heterogeneous
    dofs = sum(2 * a.n_links for a in cfg.arm_types)
    assert m.nq == m.nv == m.nu == dofs
    assert m.njnt == dofs and (m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE).all()
    assert not m.jnt_limited.any() and m.neq == 0 and m.nsensor == 0
    assert m.actuator_ctrllimited.all()
    for i, arm in enumerate(cfg.arm_types):
        n = arm.n_links
        assert idx.n_links[i] == n and idx.command_mask[i].sum() == 2 * arm.n_sections
        assert len(set(idx.qpos_adr[i, :n].ravel())) == 2 * n and (idx.qpos_adr[i, n:] == -1).all()
        assert len(set(idx.actuator_ids[i, :n].ravel())) == 2 * n
        assert (idx.actuator_arm == i).sum() == 2 * n
    np.testing.assert_allclose(m.site_pos[idx.target_site_ids], idx.target_pos, atol=1e-6)
    np.testing.assert_allclose(m.opt.timestep * cfg.substeps, cfg.control_dt)


def _order_breaking_assignments(env) -> int:
    """How many complete assignments (arm -> distinct task, each within ``env.reachable``) send some arm
    past a neighbour: the targets, read in the arms' ring order (base azimuth), are not in cyclic
    azimuth order. Only such assignments can braid arms around the casing."""
    reach = np.asarray(env.reachable)
    n, t = reach.shape
    assert n <= t, "complete assignments need a task for every arm"
    ring = np.argsort([m.azimuth % (2 * np.pi) for m in env.cfg.scene.mounts])
    tgt = env.index.target_pos[np.asarray(env.cfg.task_targets)]
    task_az = np.arctan2(tgt[:, 1], tgt[:, 0]) % (2 * np.pi)
    count = 0
    for tasks in itertools.permutations(range(t), n):
        if not reach[np.arange(n), tasks].all():
            continue
        az = task_az[np.asarray(tasks)[ring]]
        steps = np.diff(np.append(az, az[0])) % (2 * np.pi)  # ccw turn from each to the next
        count += not np.isclose(steps.sum(), 2 * np.pi)  # cyclic order kept iff the turns sum to 2 pi
    return count


def test_simple_arc_lets_arms_pass_their_neighbours_where_simple_cannot():
    """Why simple_arc exists (scene_config._simple_arc_scene): in simple every feasible assignment keeps
    the ring order, so no coordinator or policy can entangle the arms; in simple_arc some do not."""
    from tamarl_jax.envs import make_env

    simple = make_env("simple", num_initial_states=1)
    arc = make_env("simple_arc", num_initial_states=1)
    assert np.asarray(simple.reachable).sum(0).tolist() == [2, 2, 2, 2]
    assert _order_breaking_assignments(simple) == 0
    assert np.asarray(arc.reachable).sum(0).tolist() == [3, 3, 3, 2]
    assert _order_breaking_assignments(arc) > 0
    assert arc.cfg.tasks.names == simple.cfg.tasks.names  # same tasks, arms and arm types
    assert [a.name for a in arc.cfg.scene.arm_types] == [a.name for a in simple.cfg.scene.arm_types]


def test_arm_types_differ_in_reach_segments_and_speed():
    a, b = scene.REACHER, scene.NIMBLE
    assert a.reach > b.reach + 0.1 and a.n_links != b.n_links and a.n_sections != b.n_sections
    assert b.max_bend_rate > a.max_bend_rate
    assert (b.kp + b.joint_stiffness) / b.joint_damping > (a.kp + a.joint_stiffness) / a.joint_damping


def test_centerline_mask_pads_shorter_arms(models):
    cfg, m, idx = models["complex"]
    s_max = max(a.n_links for a in cfg.arm_types)
    mask = scene.centerline_mask(idx)
    assert mask.shape == (10, s_max) and idx.centerline_ids.shape == (10, s_max + 1)
    for i, arm in enumerate(cfg.arm_types):
        assert mask[i].sum() == arm.n_links and mask[i, : arm.n_links].all()
        assert (idx.centerline_ids[i, arm.n_links :] == m.nbody + idx.tip_site_ids[i]).all()
    assert (~mask).any()  # the scenario really has shorter arms


def test_arm_arm_pairs_are_never_contact_candidates(models):
    for name, (cfg, m, idx) in models.items():
        if not cfg.arm_obstacle_contacts:  # tiny: no contact candidates at all
            assert not scene.contact_geoms(cfg, m).size and not list(collision_driver.geom_pairs(m)), name
            continue
        arm_geoms = idx.geom_ids[idx.segment_mask]
        ct, ca = m.geom_contype, m.geom_conaffinity
        for g1, g2 in itertools.combinations(arm_geoms, 2):
            assert not (ct[g1] & ca[g2]) | (ct[g2] & ca[g1]), (name, g1, g2)
        static = scene.contact_geoms(cfg, m)
        assert len(static) >= 2 and (m.body_weldid[m.geom_bodyid[static]] == 0).all()
        for g in arm_geoms:
            assert (ct[g] & ca[static]).all() and not ca[g]
        # MJX's own candidate list: one arm geom and one static geom each, minus the exclusions
        pairs = list(collision_driver.geom_pairs(m))
        excluded = scene.contact_exclusions(cfg)
        assert len(pairs) == len(arm_geoms) * len(static) - len(excluded) > 0
        for g1, g2, _ in pairs:
            assert (g1 in static) != (g2 in static) and (g1 in arm_geoms) != (g2 in arm_geoms)
        # contact slots in MJX data are bounded by max_contact_points
        max_points, _ = cfg.contact_bounds()
        assert mjx.make_data(mjx.put_model(m))._impl.contact.dist.shape[0] <= max_points


def test_straight_arms_touch_nothing_at_rest(models):
    for name, (cfg, m, idx) in models.items():
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        assert d.ncon == 0, name
        for g, s in itertools.product(idx.geom_ids[idx.segment_mask], scene.contact_geoms(cfg, m)):
            assert mujoco.mj_geomDistance(m, d, int(g), int(s), 0.5, None) >= 0.005, (name, g, s)


def test_excluded_pairs_never_touch(models):
    """Exclusions drop only (static, link) pairs out of the link's reach: sample configurations."""
    cfg, m, idx = models["medium"]
    body = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(m.nbody)}
    pairs = [(m.body_geomadr[body[b1]], m.body_geomadr[body[b2]]) for b1, b2 in scene.contact_exclusions(cfg)]
    assert len(pairs) > 100
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    closest = np.inf
    for _ in range(100):
        cmd = rng.choice([-1.0, 1.0], idx.command_limit.shape) * idx.command_limit
        d.qpos[:] = np.asarray(scene.commanded_qpos(cmd, idx, m.qpos0))
        mujoco.mj_kinematics(m, d)
        closest = min(closest, min(mujoco.mj_geomDistance(m, d, int(a), int(b), 1.0, None) for a, b in pairs))
    assert closest > 0.005


def test_contacts_can_be_switched_off():
    cfg = scene.make_scene_config("simple", arm_obstacle_contacts=False)
    m, idx = scene.build_model(cfg)
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert not (m.geom_contype | m.geom_conaffinity).any() or len(scene.contact_geoms(cfg, m)) == 0
    assert mjx.make_data(mjx.put_model(m))._impl.contact.dist.shape[0] == 0


def test_custom_config_builds():
    cfg = scene.SceneConfig(
        arm_types=(scene.REACHER, scene.NIMBLE),
        mounts=(scene.Mount(0.0, 0.6, 0.05), scene.Mount(np.pi, 0.45, 0.3, 0.4)),
        targets=((0.5, 0.35),),
        obstacles=(
            scene.Obstacle("sphere", (0.4, 0.3, 0.4), (0.05,)),
            scene.Obstacle("box", (-0.4, 0.3, 0.3), (0.05, 0.05, 0.1)),
            scene.Obstacle("cylinder", (0.0, -0.4, 0.3), (0.03, 0.2), axis=(1.0, 0.0, 0.0)),
        ),
        floor_contacts=True,
        substeps=10,
        name="two",
    )
    m, idx = scene.build_model(cfg)
    mjx.put_model(m)  # every pair type has an MJX collision function
    assert idx.num_arms == 2 and m.nu == 30 and np.isclose(cfg.control_dt, 0.1)
    assert len(scene.contact_geoms(cfg, m)) == 6  # floor, casing, 3 obstacles, 1 pedestal
    with pytest.raises(ValueError, match="arm types"):
        scene.SceneConfig(arm_types=(scene.REACHER,), mounts=(), targets=((0.0, 0.4),))
    with pytest.raises(ValueError, match="off the casing"):
        scene.make_scene_config("simple", targets=((0.0, 0.05),))
    with pytest.raises(ValueError, match="n_sections"):
        scene.ArmType(
            "bad", n_links=2, link_length=0.1, link_radius=0.01, n_sections=3, max_bend=1, max_bend_rate=1
        )
    with pytest.raises(ValueError, match="obstacle kind"):
        scene.Obstacle("mesh", (0, 0, 0), (1,))


def test_section_commands_map_to_joint_targets(models):
    cfg, m, idx = models["medium"]
    rng = np.random.default_rng(2)
    cmd = rng.uniform(-2, 2, idx.command_limit.shape).astype(np.float32) * idx.command_limit
    ctrl = np.asarray(scene.section_commands_to_ctrl(cmd, idx))
    clipped = np.asarray(scene.clip_commands(cmd, idx))
    assert (np.abs(clipped) <= idx.command_limit + 1e-6).all()
    for i, arm in enumerate(cfg.arm_types):
        for c in range(2 * arm.n_sections):
            acts = idx.command_actuators[i, c]
            acts = acts[acts >= 0]
            np.testing.assert_allclose(ctrl[acts].sum(), clipped[i, c], rtol=1e-5, atol=1e-6)  # PCC
            np.testing.assert_allclose(ctrl[acts], ctrl[acts[0]])
    assert (np.abs(ctrl) <= m.actuator_ctrlrange[:, 1] + 1e-6).all()
    q = np.asarray(scene.commanded_qpos(cmd, idx, m.qpos0))
    np.testing.assert_allclose(q[m.jnt_qposadr[m.actuator_trnid[:, 0]]], ctrl)
    for i, arm in enumerate(cfg.arm_types):  # qpos_adr / actuator_ids agree with the model
        j = idx.actuator_ids[i, : arm.n_links].ravel()
        np.testing.assert_array_equal(
            m.jnt_qposadr[m.actuator_trnid[j, 0]], idx.qpos_adr[i, : arm.n_links].ravel()
        )
    batched = jax.jit(lambda c: scene.commanded_qpos(c, idx, m.qpos0))(np.stack([cmd, -cmd]))
    np.testing.assert_allclose(batched[0], q, atol=1e-6)
    np.testing.assert_allclose(batched[1], -q, atol=1e-6)


def test_unloaded_arms_settle_on_commanded_joint_targets():
    # C engine, contacts off: the actuator gain compensates the joint springs, so q -> ctrl exactly
    cfg = scene.make_scene_config("simple", arm_obstacle_contacts=False)
    m, idx = scene.build_model(cfg)
    cmd = np.random.default_rng(3).uniform(-0.5, 0.5, idx.command_limit.shape) * idx.command_limit
    d = mujoco.MjData(m)
    d.ctrl[:] = np.asarray(scene.section_commands_to_ctrl(cmd, idx))
    for _ in range(500):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.qpos, np.asarray(scene.commanded_qpos(cmd, idx, m.qpos0)), atol=2e-3)


def test_mjx_rollout_is_finite_under_jit_vmap(simple_rollout):
    cfg, m, idx, cmd, d = simple_rollout
    assert d.qpos.shape == (BATCH, m.nq)
    for x in (d.qpos, d.qvel, d.xpos, d.site_xpos):
        assert np.isfinite(x).all()
    assert np.abs(d.qvel).max() < 50.0
    np.testing.assert_allclose(d.time, STEPS * cfg.timestep, rtol=1e-5)
    assert not np.allclose(d.qpos[4], d.qpos[5])  # environments are independent


def test_constant_section_bend_moves_tip_the_expected_way(simple_rollout):
    cfg, m, idx, cmd, d = simple_rollout
    tips = np.asarray(jax.vmap(lambda di: scene.tip_positions(di, idx))(d))[:4]
    straight = tips[0]
    assert (d._impl.contact.dist[:4] > 0).all()  # free motion: no contact in the scripted environments
    for i in range(idx.num_arms):
        x_axis, y_axis = idx.base_rot[i][:, 0], idx.base_rot[i][:, 1]
        for env, axis, sign in ((1, x_axis, 1), (2, y_axis, 1), (3, x_axis, -1)):
            moved = tips[env, i] - straight[i]
            along = sign * moved @ axis
            assert along > 0.05, (i, env, along)
            assert along > 2 * abs(moved @ np.cross(idx.base_rot[i][:, 2], axis)), (i, env)


def test_centerlines_from_mjx_match_c_engine(models):
    cfg, m, idx = models["complex"]
    mx = mjx.put_model(m)
    rng = np.random.default_rng(4)
    cmd = rng.uniform(-1, 1, (BATCH,) + idx.command_limit.shape) * idx.command_limit
    qpos = np.stack([np.asarray(scene.commanded_qpos(c, idx, m.qpos0)) for c in cmd]).astype(np.float32)

    def lines(q):
        d = mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=q))
        return scene.centerlines(d, idx)

    got = np.asarray(jax.jit(jax.vmap(lines))(jnp.asarray(qpos)))
    assert got.shape == (BATCH, 10, idx.max_links + 1, 3)
    d = mujoco.MjData(m)
    for b in range(BATCH):
        d.qpos[:] = qpos[b]
        mujoco.mj_forward(m, d)
        for i, arm in enumerate(cfg.arm_types):
            bodies = idx.body_ids[i, : arm.n_links]
            # independent reference: link j starts at its body origin and ends L along its local z
            start = d.xpos[bodies]
            end = start + d.xmat[bodies].reshape(-1, 3, 3)[:, :, 2] * arm.link_length
            want = np.concatenate([start[:1], end])
            np.testing.assert_allclose(got[b, i, : arm.n_links + 1], want, atol=1e-5)
            np.testing.assert_allclose(want[-1], d.site_xpos[idx.tip_site_ids[i]], atol=1e-9)
            padded = got[b, i, arm.n_links :]
            np.testing.assert_allclose(padded, np.broadcast_to(want[-1], padded.shape), atol=1e-5)
            np.testing.assert_allclose(got[b, i, 0], idx.base_pos[i], atol=1e-5)


@pytest.mark.parametrize("name", ["simple", "complex"])
def test_closed_form_chain_kinematics_matches_the_c_engine(models, name):
    """The safety layer's forward kinematics (envs.kinematics) against MuJoCo's, at random joint angles
    well past the bend limits, under jit and vmap; padded links repeat the tip."""
    from tamarl_jax.envs.kinematics import chain_centerlines

    cfg, m, idx = models[name]
    rng = np.random.default_rng(7)
    qpos = (m.qpos0 + rng.uniform(-1.5, 1.5, (BATCH, m.nq))).astype(np.float32)
    fk = jax.jit(jax.vmap(lambda q: chain_centerlines(q, idx)))
    lines, tips = map(np.asarray, fk(jnp.asarray(qpos)))
    assert lines.shape == (BATCH, cfg.num_arms, idx.max_links + 1, 3)
    assert tips.shape == (BATCH, cfg.num_arms, 3)
    d = mujoco.MjData(m)
    for b in range(BATCH):
        d.qpos[:] = qpos[b]
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(lines[b], np.asarray(scene.centerlines(d, idx)), atol=2e-6)
        np.testing.assert_allclose(tips[b], d.site_xpos[idx.tip_site_ids], atol=2e-6)


def test_tiny_targets_lie_on_their_arms_reach_and_the_arms_rest_apart(models):
    """``tiny``'s design (scene_config._tiny_scene): each arm's target is a tip position of its one
    constant-curvature section, across the other arm's side; straight, the arms keep clear."""
    cfg, m, idx = models["tiny"]
    d = mujoco.MjData(m)
    # section commands (rad, about the mount's x and y) that put each tip on its target
    for arm, target, cmd in ((0, 0, (0.875, 0.525)), (1, 1, (1.17, -0.315))):
        c = np.zeros(idx.command_limit.shape, np.float32)
        c[arm, :2] = cmd
        d.qpos[:] = 0.0
        d.qpos[idx.actuator_qpos_adr] = np.asarray(scene.section_commands_to_ctrl(jnp.asarray(c), idx))
        mujoco.mj_kinematics(m, d)
        assert np.linalg.norm(d.site_xpos[idx.tip_site_ids[arm]] - idx.target_pos[target]) < 0.005
    azimuth = np.arctan2(idx.target_pos[:, 1], idx.target_pos[:, 0])
    mount = np.array([mt.azimuth for mt in cfg.mounts])
    assert (np.sign(azimuth) == -np.sign(mount)).all()  # each target on the other arm's side
    d.qpos[:] = 0.0
    mujoco.mj_kinematics(m, d)
    lines = np.asarray(scene.centerlines(d, idx))
    t = np.linspace(0, 1, 50)[:, None, None]
    pts = [(p[:-1] + t * (p[1:] - p[:-1])).reshape(-1, 3) for p in lines]  # dense points on every link
    gap = np.min(np.linalg.norm(pts[0][:, None] - pts[1][None], axis=-1)) - sum(
        a.link_radius for a in cfg.arm_types
    )
    assert gap > 0.02, gap
