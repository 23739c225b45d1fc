"""Obstacle randomisation (``EnvConfig.obstacle_jitter``): config, movable (mocap) obstacles in the scene,
per-episode positions, and contacts against the moved obstacles.

The rollouts are the session fixtures of ``conftest.py``: ``medium_run`` has ``obstacle_jitter`` 2 cm,
``complex_run`` none.
"""

import dataclasses
import itertools

import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scenario_runs import OBSTACLE, PUSH, RANDOM

from tamarl_jax.envs import make_env_config, scene
from tamarl_jax.envs.config import OBSTACLE_CLIP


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
