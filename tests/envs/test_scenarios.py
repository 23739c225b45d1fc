"""The ``medium`` and ``complex`` scenarios: reset and step shapes, a finite random rollout, time limit,
termination and auto-reset, the ``topology`` coordinator on ``medium``; and obstacle randomisation
(``EnvConfig.obstacle_jitter``): config, movable (mocap) obstacles in the scene, per-episode positions,
and contacts against the moved obstacles.

Both rollouts come from the session fixtures of ``conftest.py`` (built in ``scenario_runs``): one
compiled reset and one compiled rollout per scenario; ``medium_run`` has ``obstacle_jitter`` 2 cm,
``complex_run`` none. They are compiled once per test process, which is why these tests share a file
(``make test`` hands each file to one worker).
"""

import dataclasses
import itertools

import chex
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scenario_runs import (
    COMPLEX_BATCH,
    COMPLEX_MAX_STEPS,
    COMPLEX_STEPS,
    FINISHED,
    MEDIUM_BATCH,
    MEDIUM_MAX_STEPS,
    MEDIUM_STEPS,
    OBSTACLE,
    PREPARED,
    PUSH,
    RANDOM,
    ring_order_holds,
)

from tamarl_jax.envs import EnvState, make_env_config, scene
from tamarl_jax.envs.config import OBSTACLE_CLIP
from tamarl_jax.envs.rewards import METRICS

RUNS = {  # fixture: (arms, tasks, batch, rollout steps, max_steps)
    "medium_run": (6, 6, MEDIUM_BATCH, MEDIUM_STEPS, MEDIUM_MAX_STEPS),
    "complex_run": (10, 8, COMPLEX_BATCH, COMPLEX_STEPS, COMPLEX_MAX_STEPS),
}


def check_shapes(env, s, batch):
    n, t, c, o = env.num_agents, env.num_tasks, env.action_size_padded, env.obs_size_padded
    g, m, k = env.global_state_size_padded, env.mj_model, len(env.index.target_pos)
    assert isinstance(s, EnvState)
    chex.assert_shape(s.obs, (batch, n, o))
    chex.assert_shape(s.global_state, (batch, n, g))
    chex.assert_shape(s.reward, (batch, n))
    chex.assert_shape([s.team_reward, s.done, s.truncated], (batch,))
    chex.assert_type([s.obs, s.global_state, s.reward, s.team_reward], jnp.float32)
    chex.assert_type([s.done, s.truncated], bool)
    chex.assert_shape([s.data.qpos, s.data.qvel, s.data.ctrl], (batch, m.nq))
    chex.assert_shape(s.data.mocap_pos, (batch, m.nmocap, 3))
    assert set(s.metrics) == set(METRICS)
    chex.assert_shape(list(s.metrics.values()), (batch,))
    info = s.info
    shapes = dict(step=(), task_start=(t,), task_end=(t,), letters=(n * (n - 1) // 2,), prev_commands=(n, c),
                  target_pos=(k, 3), obstacle_pos=(len(env.cfg.scene.obstacles), 3), fault=(n,),
                  collision=(n,), collision_kind=(n, 3), idle=(n,), would_intervene=(n,), decision_point=(),
                  final_obs=(n, o), final_global_state=(n, g))  # fmt: skip
    for key, shape in shapes.items():
        chex.assert_shape(info[key], (batch, *shape))
    chex.assert_type([info["step"], info["task_start"], info["letters"]], jnp.int32)
    chex.assert_shape([info["task"].process, info["task"].task_arm], (batch, t))
    chex.assert_shape(info["task"].arm_task, (batch, n))
    chex.assert_shape([info["topology"].linking, info["topology"].clearance], (batch, n, n))
    chex.assert_shape(info["topology"].writhe, (batch, n))
    chex.assert_shape(info["word"].letters, (batch, env.cfg.braid_capacity))


@pytest.mark.parametrize("run", list(RUNS))
def test_reset_and_step_shapes(run, request):
    r = request.getfixturevalue(run)
    env = r["env"]
    arms, tasks, batch, _, max_steps = RUNS[run]
    assert env.num_agents == arms and env.num_tasks == tasks and env.cfg.max_steps == max_steps
    assert set(env.agent_types) == {"reacher", "nimble"}
    check_shapes(env, r["s0"], batch)
    check_shapes(env, r["state"], batch)
    chex.assert_trees_all_equal_shapes_and_dtypes(r["s0"], r["state"])  # the scan carries a reset state
    assert (r["state"].obs[:, ~env.obs_mask] == 0).all()  # padding stays zero


@pytest.mark.parametrize("run", list(RUNS))
def test_random_rollout_stays_finite(run, request):
    r = request.getfixturevalue(run)
    rec = r["rec"]
    for k in ("obs_finite", "global_finite", "physics_finite"):
        assert rec[k].all(), k
    assert (rec["metrics"]["nonfinite"] == 0).all()
    assert np.isfinite(rec["reward"]).all() and np.isfinite(rec["team_reward"]).all()
    np.testing.assert_allclose(rec["reward"].sum(-1), rec["team_reward"], rtol=1e-5, atol=1e-5)
    r["env"].check_finite(r["state"])


def _episode_ends(run):
    """{env: (done record indices, truncated record indices)} the rollout must show."""
    _, _, batch, _, max_steps = RUNS[run]
    ends = {b: ([], [max_steps - 1]) for b in range(batch)}
    if run == "medium_run":
        ends[FINISHED] = ([0], [max_steps])  # terminates at once, then a full episode to the time limit
    return ends


@pytest.mark.parametrize("run", list(RUNS))
def test_time_limit_termination_and_auto_reset(run, request):
    r = request.getfixturevalue(run)
    rec, max_steps = r["rec"], r["env"].cfg.max_steps
    m = rec["metrics"]
    assert not (rec["done"] & rec["truncated"]).any()
    for b, (done_at, trunc_at) in _episode_ends(run).items():
        assert np.nonzero(rec["done"][:, b])[0].tolist() == done_at, b
        assert np.nonzero(rec["truncated"][:, b])[0].tolist() == trunc_at, b
        ends = sorted(done_at + trunc_at)
        start = 0
        for t in ends:  # within an episode: step and episode-step count climb together from 1
            np.testing.assert_array_equal(rec["step"][start:t, b], np.arange(1, t - start + 1))
            np.testing.assert_array_equal(m["steps"][start:t, b], np.arange(1, t - start + 1))
            # the ending step returns the reset episode but the finished episode's metrics
            assert rec["step"][t, b] == 0 and m["steps"][t, b] == t - start + 1
            assert rec["final_differs"][t, b]  # the terminal observation is kept in info["final_obs"]
            if t + 1 < len(rec["step"]):
                assert rec["step"][t + 1, b] == 1 and m["steps"][t + 1, b] == 1  # accumulators restart
            start = t + 1
    trunc = rec["truncated"]
    assert (m["steps"][trunc] == max_steps).all() and (m["success"][trunc] == 0).all()


def test_termination_when_every_task_is_done(medium_run):
    r = medium_run
    env, rec = r["env"], r["rec"]
    assert np.asarray(r["start"].info["task"].process[FINISHED] == env.task_arrays.num_processes).all()
    assert rec["done"][0, FINISHED] and not rec["truncated"][0, FINISHED]
    # success is the state (every task complete); completions before the episode's first step are not
    # credited to it: no completion counted, no makespan, no success bonus (penalties only, no busy arm)
    assert rec["metrics"]["success"][0, FINISHED] == 1
    for k in ("tasks_completed", "processes_completed", "makespan"):
        assert rec["metrics"][k][0, FINISHED] == 0, k
    assert rec["team_reward"][0, FINISHED] <= 0
    # the returned state is a fresh episode: no process done, its ready tasks assigned again
    assert (rec["process"][0, FINISHED] == 0).all() and (rec["arm_task"][0, FINISHED] >= 0).any()
    assert not rec["done"][1:, FINISHED].any()


def test_topology_coordinator_on_medium(medium_run):
    r = medium_run
    env, rec, s0 = r["env"], r["rec"], r["s0"]
    assert env.cfg.coordinator == "topology"
    nproc = np.asarray(env.task_arrays.num_processes)
    pred = np.asarray(env.task_arrays.predecessors)
    arm_task, task_arm, process = rec["arm_task"], rec["task_arm"], rec["process"]
    steps, batch, n = arm_task.shape
    for t in range(steps):
        for b in range(batch):
            busy = np.nonzero(arm_task[t, b] >= 0)[0]
            tasks = arm_task[t, b, busy]
            assert (task_arm[t, b, tasks] == busy).all() and (task_arm[t, b] >= 0).sum() == len(busy)
            assert env.reachable[busy, tasks].all()
            done = process[t, b] >= nproc
            assert not (pred[tasks] & ~done[None, :]).any()  # every predecessor of a task at work is done
            assert not done[tasks].any()
            # assignments are never revoked: within an episode an arm keeps its task (no process ends
            # in this short random rollout)
            if t and rec["step"][t, b] == rec["step"][t - 1, b] + 1:
                before = arm_task[t - 1, b]
                assert (arm_task[t, b][before >= 0] == before[before >= 0]).all()
    # the angular-order rule: at every reset (the first and the automatic ones) and after the first
    # step of the PREPARED environment (whose dependants were assigned then) positions are in ring order
    for b in range(batch):
        info = s0.info
        assert ring_order_holds(env, s0.data.site_xpos[b][env.index.tip_site_ids], info["target_pos"][b],
                                info["task"].arm_task[b])  # fmt: skip
        for t in np.nonzero(rec["step"][:, b] == 0)[0]:
            assert ring_order_holds(env, rec["tips"][t, b], rec["target_pos"][t, b], arm_task[t, b]), (t, b)
    first = arm_task[0, PREPARED]
    roots = ~pred.any(axis=1)
    assert (first >= 0).any() and not roots[first[first >= 0]].any()  # dependants, now ready, were taken
    assert ring_order_holds(env, rec["tips"][0, PREPARED], rec["target_pos"][0, PREPARED], first)
    # at reset only the preparation tasks are ready: the rule let each go to some arm
    assert ((s0.info["task"].arm_task >= 0).sum(axis=1) == roots.sum()).all()


# --------------------------------------------------------------------------- obstacle randomisation
def _offsets(env, obstacle_pos):
    return np.asarray(obstacle_pos) - env.index.obstacle_pos


# --------------------------------------------------------------------------- config and scene (no jit)
def test_obstacle_jitter_config():
    assert make_env_config("simple").scene.obstacle_shift == 0.0  # default: fixed obstacles, model unchanged
    cfg = make_env_config("simple", obstacle_jitter=0.02)
    assert cfg.scene.obstacle_shift == pytest.approx(OBSTACLE_CLIP * 0.02)
    wide = make_env_config("simple", obstacle_jitter=0.02, scene=dict(obstacle_shift=0.2))
    assert wide.scene.obstacle_shift == 0.2  # a larger given bound is kept
    more = make_env_config(cfg, obstacle_jitter=0.05)
    assert more.scene.obstacle_shift == pytest.approx(OBSTACLE_CLIP * 0.05)
    assert make_env_config(cfg, obstacle_jitter=0.0).scene == cfg.scene  # a movable scene stays movable
    with pytest.raises(ValueError, match="obstacle_jitter must be >= 0"):
        make_env_config("simple", obstacle_jitter=-0.01)
    with pytest.raises(ValueError, match="obstacle_shift must be a finite number >= 0"):
        scene.make_scene_config("simple", obstacle_shift=-0.1)


def test_movable_obstacles_are_mocap_bodies_with_wider_exclusions():
    fixed_cfg = scene.make_scene_config("medium")
    cfg = dataclasses.replace(fixed_cfg, obstacle_shift=0.08)
    (fixed, fixed_idx), (m, idx) = scene.build_model(fixed_cfg), scene.build_model(cfg)
    n_obs = len(cfg.obstacles)
    assert fixed.nmocap == 0 and (fixed_idx.obstacle_mocap_ids == -1).all()
    assert m.nmocap == n_obs and (idx.obstacle_mocap_ids == np.arange(n_obs)).all()
    assert (m.geom_bodyid[idx.obstacle_geom_ids] == idx.obstacle_body_ids).all()
    # the same geoms at the same nominal places; only the obstacles are movable
    d0, d = mujoco.MjData(fixed), mujoco.MjData(m)
    mujoco.mj_forward(fixed, d0)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.geom_xpos, d0.geom_xpos, atol=1e-12)
    np.testing.assert_allclose(d.geom_xpos[idx.obstacle_geom_ids], idx.obstacle_pos, atol=1e-6)
    static = scene.contact_geoms(cfg, m)
    np.testing.assert_array_equal(static, scene.contact_geoms(fixed_cfg, fixed))
    # exclusions: a subset of the fixed scene's, fewer; MJX's candidates are still arm x static pairs
    excl, excl0 = set(scene.contact_exclusions(cfg)), set(scene.contact_exclusions(fixed_cfg))
    assert excl < excl0
    from mujoco.mjx._src import collision_driver

    arm_geoms = idx.geom_ids[idx.segment_mask]
    pairs = list(collision_driver.geom_pairs(m))
    assert len(pairs) == len(arm_geoms) * len(static) - len(excl)
    for g1, g2, _ in pairs:
        assert (g1 in static) != (g2 in static) and (g1 in arm_geoms) != (g2 in arm_geoms)
    mjx.put_model(m)
    # no excluded pair touches for obstacles moved up to obstacle_shift in any direction (sampled)
    body = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(m.nbody)}
    moved = [(m.body_geomadr[body[b1]], m.body_geomadr[body[b2]]) for b1, b2 in excl
             if m.body_mocapid[body[b1]] >= 0]  # fmt: skip
    assert len(moved) > 10
    rng = np.random.default_rng(7)
    closest = np.inf
    for _ in range(60):
        u = rng.choice([-1.0, 1.0], idx.command_limit.shape) * idx.command_limit
        d.qpos[:] = np.asarray(scene.commanded_qpos(u, idx, m.qpos0))
        v = rng.normal(size=(n_obs, 3))
        d.mocap_pos[:] = cfg.obstacle_shift * v / np.linalg.norm(v, axis=1, keepdims=True)
        mujoco.mj_kinematics(m, d)
        closest = min(closest, min(mujoco.mj_geomDistance(m, d, int(a), int(b), 1.0, None) for a, b in moved))
    assert closest > 0.0


# --------------------------------------------------------------------------- env (session rollouts)
def test_jitter_moves_obstacles_per_episode(medium_run):
    r = medium_run
    env, s0, again, rec = r["env"], r["s0"], r["again"], r["rec"]
    shift, ids = env.cfg.scene.obstacle_shift, env.index.obstacle_geom_ids
    off = np.concatenate([_offsets(env, s0.info["obstacle_pos"]), _offsets(env, again.info["obstacle_pos"])])
    assert (np.linalg.norm(off, axis=-1) <= shift + 1e-6).all()
    assert 0.01 < off.std() < 0.03  # 2 cm per axis (96 samples)
    for a, b in itertools.combinations(range(len(off)), 2):  # every reset draws its own positions
        assert not np.allclose(off[a], off[b])
    # the reset data holds them: mocap pose (physics) and the moved geoms
    for s in (s0, again):
        np.testing.assert_allclose(s.data.geom_xpos[:, ids], s.info["obstacle_pos"], atol=1e-6)
        mocap = s.data.mocap_pos[:, env.index.obstacle_mocap_ids]
        np.testing.assert_allclose(mocap + env.mj_model.geom_pos[ids], s.info["obstacle_pos"], atol=1e-6)
    # MJX's kinematics puts the geoms there in every step; an episode keeps its positions, the auto-reset
    # draws new ones
    np.testing.assert_allclose(rec["obstacle_xpos"], rec["obstacle_pos"], atol=1e-6)
    t = np.nonzero(rec["truncated"][:, RANDOM])[0][0]
    pos = rec["obstacle_pos"][:, RANDOM]
    np.testing.assert_array_equal(pos[:t], np.broadcast_to(s0.info["obstacle_pos"][RANDOM], pos[:t].shape))
    assert not np.allclose(pos[t], pos[t - 1])
    np.testing.assert_array_equal(pos[t:], np.broadcast_to(pos[t], pos[t:].shape))


def test_no_jitter_keeps_obstacles_nominal(complex_run):
    r = complex_run
    env, s0, rec = r["env"], r["s0"], r["rec"]
    assert env.cfg.obstacle_jitter == 0 and env.mj_model.nmocap == 0  # the model is the fixed scene
    assert rec["truncated"].any()  # several resets
    reset_xpos = s0.data.geom_xpos[:, env.index.obstacle_geom_ids]
    for pos in (s0.info["obstacle_pos"], rec["obstacle_pos"], rec["obstacle_xpos"], reset_xpos):
        np.testing.assert_allclose(pos, np.broadcast_to(env.index.obstacle_pos, pos.shape), atol=1e-6)


def test_contacts_use_the_moved_obstacles(medium_run):
    r = medium_run
    env, start, rec = r["env"], r["start"], r["rec"]
    j, g = r["pushed"]
    og = env.index.obstacle_geom_ids[j]
    arm = np.nonzero((env.index.geom_ids == g).any(axis=1))[0][0]
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    d.qpos[:] = start.data.qpos[OBSTACLE]

    def distance(mocap_pos):
        d.mocap_pos[:] = mocap_pos
        mujoco.mj_kinematics(m, d)
        return mujoco.mj_geomDistance(m, d, int(og), int(g), 0.5, None)

    nominal = m.body_pos[m.body_mocapid >= 0]  # mocap ids follow body order
    assert distance(nominal) > 0.005  # apart in the nominal scene
    np.testing.assert_allclose(distance(start.data.mocap_pos[OBSTACLE]), -PUSH, atol=2e-3)
    # MJX's contacts after the first step see the moved obstacle in that link
    pair = ((rec["contact_geom1"][0, OBSTACLE] == og) & (rec["contact_geom2"][0, OBSTACLE] == g)) | (
        (rec["contact_geom1"][0, OBSTACLE] == g) & (rec["contact_geom2"][0, OBSTACLE] == og)
    )
    assert pair.any() and rec["contact_dist"][0, OBSTACLE][pair].min() < -env.cfg.penetration_tolerance
    assert rec["collision_kind"][0, OBSTACLE, arm, 2]  # counted as the arm's static collision
