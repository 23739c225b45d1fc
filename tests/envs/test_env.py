"""MultiArmEnv: shapes, determinism, vmap, finiteness, a scripted completion of ``simple``, a scripted
crossing (braid letter and linking change), DAG order, auto-reset, safety modes, hooks and errors.

Compile time dominates on a CPU, so the module compiles two programs and reuses them everywhere:

- ``main``: scene ``simple`` with the safety layer in ``monitor`` mode; one jit(scan(vmap(step))) chunk of
  ``CHUNK`` steps over ``BATCH`` environments of three kinds (random actions, a scripted policy that
  drives each arm along a checked path to its planned task, a scripted crossing of arms 1 and 2),
  called ``CHUNKS`` times (and once more for determinism).
- ``aux``: the two-arm ``tiny`` scene (no obstacles: the contact-free path), ``active`` safety,
  ``learned`` coordinator with stall release, a 30-step time limit, every randomisation hook on and
  ``debug`` on: one short rollout.
"""

import copy
import dataclasses
import warnings

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from tamarl_jax.envs import Action, EnvState, NonFiniteError, check_finite, make_env, make_env_config
from tamarl_jax.envs import coordinator as co
from tamarl_jax.envs.arm_ik import ArmIK
from tamarl_jax.envs.rewards import METRICS

BATCH, CHUNK, CHUNKS = 8, 75, 4
RANDOM, SCRIPTED, CROSSING = 0, 1, 2
KINDS = np.array([RANDOM, RANDOM, RANDOM, SCRIPTED, SCRIPTED, SCRIPTED, CROSSING, CROSSING])
# Section commands (fraction of the bend limit) that make arm 1 (nimble, 90 deg) and arm 2 (reacher,
# 180 deg) of ``simple`` swap their tips' order along the braid axis across the free gap at 135 deg,
# keeping > 3 cm between all arms' surfaces on the way (found by a random search on the unloaded
# shapes). They ramp in linearly over RAMP steps from step T0, slower than the rate limits.
CROSS_U = {1: [0.03, -0.94, 0.97, 0.65, -0.84, -0.02], 2: [0.41, 0.3, -0.38, -0.21, 0.0, 0.0]}
T0, RAMP = 5, 40
# The scripted envs' assignment: arm i takes task PLAN[i] of simple (T1, T3, T7, T8), one task per
# arm, each reachable, so that no arm has to travel between two task shapes
PLAN = (3, 0, 1, 2)


# --------------------------------------------------------------------------- helpers
def approach_plan(env, plan, clear=0.01, starts=40, seed=0):
    """[N, 2, C] via and final commands (fraction of the bend limit) for arm i and its task plan[i].

    The final shape puts the tip on the task's target; the path straight -> via -> final (straight
    lines in command space, the path the scripted policy drives) keeps the arm's surface ``clear``
    from static geometry in the unloaded C-engine kinematics, except over the last 15% of the final
    leg, where the tip comes to the casing's surface. Why: a straight command line from the start
    shape to an IK shape often sweeps through the casing or an obstacle; the loaded arm then jams
    there, 0.3 m short, and float rounding on the host decided whether it did (session 12).
    Returns (commands, tip_error [N], worst_shortfall [N] in m below ``clear``).
    """
    idx = env.index
    m = copy.copy(env.mj_model)  # its own model: the arm geoms' margins report contacts up to `clear`
    m.geom_margin[idx.geom_ids[idx.segment_mask]] = clear
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    n, c = idx.command_limit.shape
    out = np.zeros((n, 2, c), np.float32)
    tip_err, worst = np.full(n, np.inf), np.full(n, np.inf)
    for i in range(n):
        target = idx.target_pos[env.cfg.task_targets[plan[i]]]
        arm = ArmIK(m, d, idx, i)  # tip kinematics and damped least-squares IK on this model copy
        fk, ik = arm.fk, arm.ik
        geoms = idx.geom_ids[i][idx.segment_mask[i]]

        def shortfall(a, b, geoms=geoms, fk=fk):  # largest intrusion into `clear` along the line a -> b
            worst = []
            for lam in np.linspace(0.0, 1.0, 21):
                fk(a + lam * (b - a))
                mujoco.mj_collision(m, d)
                con, nc = d.contact, d.ncon
                mine = np.isin(con.geom1[:nc], geoms) | np.isin(con.geom2[:nc], geoms)
                worst.append(np.maximum(clear - con.dist[:nc][mine], 0).max(initial=0.0))
            return np.array(worst)

        def candidates(target=target, i=i, ik=ik):
            """(via or None, final, tip error): no via point first, then approach points."""
            outward = np.array([target[0], target[1], 0.0]) / np.linalg.norm(target[:2])
            up = np.array([0.0, 0.0, 1.0])
            for s in range(starts):
                u0 = np.zeros(c) if s == 0 else rng.uniform(-0.8, 0.8, c) * idx.command_mask[i]
                yield (None, *ik(target, u0))
                for r in (0.06, 0.1, 0.15):
                    for direction in (outward, up, (outward + up) / np.sqrt(2)):
                        via, err = ik(target + r * direction, u0)
                        if err < 0.01:
                            yield (via, *ik(target, via))

        for via, final, err in candidates():
            if err > 0.01:
                continue
            if via is None:  # straight to the final shape
                via, w = final, shortfall(np.zeros(c), final)[:-3].max()
            else:
                w = max(shortfall(np.zeros(c), via).max(), shortfall(via, final)[:-3].max())
            if w < worst[i]:
                worst[i], tip_err[i], out[i] = w, err, (via, final)
            if w == 0:
                break
    return out, tip_err, worst


def cross_commands(env):
    u = np.zeros((env.num_agents, env.action_size_padded), np.float32)
    for i, v in CROSS_U.items():
        u[i] = v
    return u


def expected_crossing(env):
    """The letter of the crossing, from C-engine kinematics of the unloaded commanded shapes."""
    m, idx = env.mj_model, env.index
    d = mujoco.MjData(m)
    a = env.cfg.braid_axis_angle
    u_full = cross_commands(env) * idx.command_limit
    tips = []
    for lam in np.linspace(0.0, 1.0, 401):
        d.qpos[:] = m.qpos0
        d.qpos[idx.actuator_qpos_adr] = (lam * u_full)[
            idx.actuator_arm, idx.actuator_command
        ] * idx.actuator_scale
        mujoco.mj_kinematics(m, d)
        tips.append(d.site_xpos[idx.tip_site_ids, :2].copy())
    xy = np.array(tips)  # [401, N, 2]
    u = xy[..., 0] * np.cos(a) + xy[..., 1] * np.sin(a)
    v = -xy[..., 0] * np.sin(a) + xy[..., 1] * np.cos(a)
    order0, order1 = np.argsort(u[0]), np.argsort(u[-1])
    assert order0.tolist() == [2, 1, 3, 0] and order1.tolist() == [1, 2, 3, 0]  # one adjacent swap
    k = np.nonzero(np.sign(u[:, 1] - u[:, 2]) != np.sign(u[0, 1] - u[0, 2]))[0][0]
    left, right = 2, 1  # arm 2 is left of arm 1 before the swap, at positions 0 and 1: sigma_1
    assert abs(v[k, left] - v[k, right]) > 0.05  # the strands pass well apart in depth: sign is robust
    return 1 if v[k, left] < v[k, right] else -1


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def main():
    # The scripted and crossing policies command bends ("absolute"; the default is "rate"); the
    # scripted envs assign by PLAN ("learned" coordinator), the others at random
    env = make_env("simple", safety="monitor", command_mode="absolute", coordinator="learned")
    plan, tip_err, shortfall = approach_plan(env, PLAN)
    assert (tip_err < 0.01).all() and (shortfall < 0.005).all(), (tip_err, shortfall)  # >= 5 mm clear
    assert np.asarray(env.reachable)[np.arange(env.num_agents), PLAN].all()
    via, final = jnp.asarray(plan[:, 0]), jnp.asarray(plan[:, 1])
    limit = jnp.asarray(env.index.command_limit)
    rate = jnp.asarray(env.index.max_bend_rate * env.cfg.scene.control_dt, jnp.float32)[:, None]
    inv_limit = jnp.where(limit > 0, 1.0 / jnp.where(limit > 0, limit, 1.0), 0.0)
    plan_task, cross, kinds = jnp.asarray(PLAN), jnp.asarray(cross_commands(env)), jnp.asarray(KINDS)
    nproc = jnp.asarray(env.task_arrays.num_processes)

    def scripted(state):
        """Straight lines in command space: to the via shape, then on to the final shape; hold once
        the arm's task is done. Each step moves the largest component by the rate limit (all of
        them proportionally), so the applied commands follow the line that approach_plan checked;
        an arm is past the via shape when its applied commands lie on the segment via -> final."""
        prev = state.info["prev_commands"]
        a, b = via * limit, final * limit
        lam = jnp.clip(
            jnp.sum((prev - a) * (b - a), -1) / jnp.maximum(jnp.sum((b - a) ** 2, -1), 1e-12), 0, 1
        )
        on_leg = jnp.max(jnp.abs(a + lam[:, None] * (b - a) - prev), -1) < 1e-4
        done = state.info["task"].process[plan_task] >= nproc[plan_task]
        goal = jnp.where(done[:, None], prev, jnp.where(on_leg[:, None], b, a))
        delta = goal - prev
        scale = jnp.minimum(1.0, rate[:, 0] / jnp.maximum(jnp.max(jnp.abs(delta), -1), 1e-9))
        return (prev + scale[:, None] * delta) * inv_limit

    def policy(state, key, kind):
        rand = env.sample_action(key)
        ramp = jnp.clip((state.info["step"] - T0) / RAMP, 0.0, 1.0)
        cmd = jnp.select([kind == RANDOM, kind == SCRIPTED], [rand.commands, scripted(state)], cross * ramp)
        return Action(commands=cmd, assign=jnp.where(kind == SCRIPTED, plan_task, rand.assign))

    def chunk(state, keys):
        def body(state, step_keys):
            action = jax.vmap(policy)(state, step_keys, kinds)
            new = jax.vmap(env.step)(state, action)
            info = new.info
            rec = dict(
                done=new.done,
                truncated=new.truncated,
                metrics=new.metrics,
                reward=new.reward,
                team_reward=new.team_reward,
                step=info["step"],
                process=info["task"].process,
                progress=info["task"].progress,
                task_arm=info["task"].task_arm,
                letters=info["letters"],
                linking=info["topology"].linking,
                word_length=info["word"].length,
                prev_commands=info["prev_commands"],
                would=info["would_intervene"],
                cache_index=info["cache_index"],
                qpos=new.data.qpos,
                qvel=new.data.qvel,
                obs_finite=jnp.all(jnp.isfinite(new.obs), axis=(1, 2)),
                final_differs=jnp.any(info["final_obs"] != new.obs, axis=(1, 2)),
                commands=action.commands,
                executed=info["executed_action"],
            )
            return new, rec

        return jax.lax.scan(body, state, keys)

    reset = jax.jit(jax.vmap(env.reset))
    run = jax.jit(chunk)
    s0 = reset(jax.random.split(jax.random.key(0), BATCH))
    keys = jax.random.split(jax.random.key(1), CHUNKS * CHUNK * BATCH).reshape(CHUNKS, CHUNK, BATCH)
    state, recs = s0, []
    for c in range(CHUNKS):
        state, rec = run(state, keys[c])
        recs.append(jax.device_get(rec))
    traj = jax.tree.map(lambda *x: np.concatenate(x), *recs)
    return dict(env=env, s0=s0, state=state, traj=traj, run=run, keys=keys, reset=reset)


@pytest.fixture(scope="module")
def aux():
    env = make_env(
        "tiny",
        safety="active",
        coordinator="learned",
        max_steps=30,
        fault_prob=0.5,
        fault_gain=0.5,
        target_jitter=0.01,
        obs_noise=0.01,
        debug=True,
        stall_release_steps=6,
    )
    n_steps = 36

    def rollout(state, keys):
        def body(state, key):
            action = jax.vmap(env.sample_action)(key)
            new = jax.vmap(env.step)(state, action)
            rec = dict(
                truncated=new.truncated,
                done=new.done,
                metrics=new.metrics,
                step=new.info["step"],
                arm_task=new.info["task"].arm_task,
                released=new.info["released"],
                shaping_term=new.info["reward_terms"]["progress"] + new.info["reward_terms"]["precision"],
                release_term=new.info["reward_terms"]["release"],
                barred=new.info["task"].barred,
                suppressed=new.info["suppressed"],
                waiting=new.info["waiting"],
                would=new.info["would_intervene"],
                prev_commands=new.info["prev_commands"],
                executed=new.info["executed_action"],
                fault=new.info["fault"],
                commands=action.commands,
                assign=action.assign,
            )
            return new, (rec, state)

        return jax.lax.scan(body, state, keys)

    s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(5), BATCH))
    # Poison one environment's velocities: its observations go non-finite (check_finite, debug report).
    s0 = s0.replace(data=s0.data.replace(qvel=s0.data.qvel.at[BATCH - 1].set(jnp.nan)))
    keys = jax.random.split(jax.random.key(6), n_steps * BATCH).reshape(n_steps, BATCH)
    run = jax.jit(rollout)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        state, (rec, before) = jax.device_get(run(s0, keys))
        jax.effects_barrier()
    return dict(
        env=env, s0=s0, state=state, rec=rec, before=before, warnings=[str(w.message) for w in caught]
    )


# --------------------------------------------------------------------------- shapes, sizes
def test_shapes_and_dtypes(main):
    env, s = main["env"], main["state"]
    n, t, c, o = env.num_agents, env.num_tasks, env.action_size_padded, env.obs_size_padded
    g, m = env.global_state_size_padded, env.mj_model
    assert isinstance(s, EnvState)
    chex.assert_shape(s.obs, (BATCH, n, o))
    chex.assert_shape(s.global_state, (BATCH, n, g))
    chex.assert_shape(s.reward, (BATCH, n))
    chex.assert_shape([s.team_reward, s.done, s.truncated], (BATCH,))
    chex.assert_type([s.obs, s.global_state, s.reward, s.team_reward], jnp.float32)
    chex.assert_type([s.done, s.truncated], bool)
    chex.assert_shape([s.data.qpos, s.data.qvel, s.data.ctrl], (BATCH, m.nq))
    assert set(s.metrics) == set(METRICS)
    chex.assert_shape(list(s.metrics.values()), (BATCH,))
    chex.assert_type(list(s.metrics.values()), jnp.float32)
    info = s.info
    shapes = dict(step=(), task_start=(t,), task_end=(t,), letters=(n * (n - 1) // 2,), non_generic=(),
                  prev_commands=(n, c), target_pos=(len(env.index.target_pos), 3), fault=(n,), cache_index=(),
                  collision=(n,), collision_kind=(n, 3), progressing=(n,), idle=(n,), would_intervene=(n,),
                  suppressed=(n,), waiting=(n,), decision_point=(), final_obs=(n, o), executed_action=(n, c),
                  final_global_state=(n, g))  # fmt: skip
    for k, shape in shapes.items():
        chex.assert_shape(info[k], (BATCH, *shape))
    chex.assert_type([info["step"], info["task_start"], info["letters"], info["cache_index"]], jnp.int32)
    chex.assert_type([info["fault"], info["collision"], info["idle"], info["decision_point"]], bool)
    chex.assert_shape([info["task"].process, info["task"].progress, info["task"].task_arm], (BATCH, t))
    chex.assert_shape(info["task"].arm_task, (BATCH, n))
    chex.assert_type([info["task"].process, info["task"].arm_task], jnp.int32)
    chex.assert_shape([info["topology"].linking, info["topology"].clearance], (BATCH, n, n))
    chex.assert_shape(info["topology"].writhe, (BATCH, n))
    chex.assert_shape(info["word"].letters, (BATCH, env.cfg.braid_capacity))
    chex.assert_type(info["word"].letters, jnp.int32)
    assert set(info["reward_terms"]) >= {"progress", "collision", "idle", "intervention", "success", "braid"}
    # the reset state has exactly the structure of a stepped one (scan carries it)
    chex.assert_trees_all_equal_shapes_and_dtypes(main["s0"], s)


def test_sizes_are_consistent(main):
    env = main["env"]
    assert env.num_agents == 4 and env.num_tasks == 4
    assert env.agent_types == ("reacher", "nimble", "reacher", "nimble")
    assert env.action_size == {"reacher": 4, "nimble": 6} and env.action_size_padded == 6
    for i, a in enumerate(env.agent_types):
        assert env.obs_mask[i].sum() == env.obs_size[a] <= env.obs_size_padded
        assert env.global_state_size[a] == env.global_layout.size + env.obs_size[a]
    assert env.obs_size["reacher"] - env.obs_size["nimble"] == 4 * (8 - 7) - (6 - 4)
    assert env.obs_layout.size == env.obs_size_padded
    # padded observation entries stay zero
    pad = ~env.obs_mask
    assert (np.asarray(main["state"].obs)[:, pad] == 0).all()


# --------------------------------------------------------------------------- determinism, vmap, finiteness
def test_determinism_same_key_same_state(main):
    again, rec = main["run"](main["s0"], main["keys"][0])
    first = jax.tree.map(lambda x: x[:CHUNK], main["traj"])
    chex.assert_trees_all_equal(jax.device_get(rec), first)
    s1 = main["reset"](jax.random.split(jax.random.key(0), BATCH))
    chex.assert_trees_all_equal(s1, main["s0"])


def test_vmap_environments_are_independent(main):
    q = main["traj"]["qpos"]
    assert not np.allclose(q[10, 0], q[10, 1]) and not np.allclose(q[10, 3], q[10, 4])
    idx = np.asarray(main["s0"].info["cache_index"])
    assert len(set(idx.tolist())) > 1  # different keys draw different cached states


def test_long_random_rollout_stays_finite(main):
    tr = main["traj"]
    random_envs = KINDS == RANDOM
    assert tr["obs_finite"].all() and (tr["metrics"]["nonfinite"] == 0).all()
    for k in ("qpos", "qvel", "reward", "linking"):
        assert np.isfinite(tr[k][:, random_envs]).all(), k
    assert tr["step"].shape[0] == CHUNKS * CHUNK >= 200
    assert np.abs(tr["qvel"][:, random_envs]).max() < 100
    main["env"].check_finite(main["state"])


# --------------------------------------------------------------------------- tasks
def _first_done(tr, b):
    hits = np.nonzero(tr["done"][:, b])[0]
    assert len(hits), f"scripted environment {b} never completed its tasks"
    return int(hits[0])


def test_scripted_policy_completes_simple(main):
    env, tr = main["env"], main["traj"]
    for b in np.nonzero(KINDS == SCRIPTED)[0]:
        t = _first_done(tr, b)
        m = {k: v[t, b] for k, v in tr["metrics"].items()}
        assert m["success"] == 1 and m["tasks_completed"] == env.num_tasks
        assert m["processes_completed"] == sum(len(d) for d in env.cfg.tasks.durations)
        assert m["makespan"] == m["steps"] == t + 1 <= env.cfg.max_steps
        lower = env.cfg.tasks.makespan_lower_bound(env.num_agents) * env.cfg.steps_per_time_unit
        assert lower <= m["makespan"] <= 1.6 * lower  # travel costs some steps, not many
        assert not tr["truncated"][: t + 1, b].any()
        assert m["collision_arm_steps"] <= 0.02 * env.num_agents * m["steps"]
        assert m["entangled_steps"] == 0


def test_dag_respected(main):
    env, tr = main["env"], main["traj"]
    pred = np.asarray(env.task_arrays.predecessors)
    nproc = np.asarray(env.task_arrays.num_processes)
    done = tr["process"] >= nproc  # [steps, B, T]
    started = (tr["task_arm"] >= 0) | (tr["progress"] > 0) | (tr["process"] > 0)
    violation = started[..., :, None] & pred[None, None] & ~done[..., None, :]
    assert not violation.any()
    assert started[:, KINDS == SCRIPTED].any(axis=0)[:, pred.any(axis=1)].all()  # dependants did start


def test_auto_reset_returns_a_cached_initial_state(main):
    env, tr = main["env"], main["traj"]
    cache_q, cache_v = np.asarray(env.cache_data.qpos), np.asarray(env.cache_data.qvel)
    for b in np.nonzero(KINDS == SCRIPTED)[0]:
        t = _first_done(tr, b)
        i = tr["cache_index"][t, b]
        np.testing.assert_array_equal(tr["qpos"][t, b], cache_q[i])
        np.testing.assert_array_equal(tr["qvel"][t, b], cache_v[i])
        np.testing.assert_array_equal(tr["prev_commands"][t, b], np.asarray(env.cache_commands)[i])
        assert tr["step"][t, b] == 0 and tr["word_length"][t, b] == 0
        assert (tr["process"][t, b] == 0).all() and (tr["progress"][t, b] == 0).all()
        assert tr["final_differs"][t, b]  # the terminal observation is kept in info
        assert tr["metrics"]["success"][t, b] == 1  # final metrics of the finished episode
        assert tr["step"][t + 1, b] == 1 and tr["metrics"]["steps"][t + 1, b] == 1  # accumulators restart
        assert tr["metrics"]["tasks_completed"][t + 1, b] == 0 and not tr["done"][t + 1, b]


def test_scripted_crossing_gives_the_expected_letter_and_linking_change(main):
    env, tr = main["env"], main["traj"]
    letter = expected_crossing(env)
    for b in np.nonzero(KINDS == CROSSING)[0]:
        emitted = tr["letters"][: T0 + RAMP + 20, b]
        emitted = emitted[emitted != 0].tolist()
        assert emitted == [letter], emitted
        assert tr["word_length"][T0 + RAMP + 20, b] == 1
        before, after = tr["linking"][T0 - 1, b, 1, 2], tr["linking"][T0 + RAMP + 20, b, 1, 2]
        assert after - before > 0.08, (before, after)  # the unloaded shapes predict +0.13


def test_rewards_sum_to_team_reward_and_metrics_accumulate(main):
    tr = main["traj"]
    np.testing.assert_allclose(tr["reward"].sum(-1), tr["team_reward"], rtol=1e-5, atol=1e-5)
    m = tr["metrics"]
    random_envs = KINDS == RANDOM  # no episode ends there: accumulators are running sums
    np.testing.assert_allclose(m["steps"][:, random_envs], tr["step"][:, random_envs])
    ret = np.cumsum(tr["team_reward"], 0)[:, random_envs]
    np.testing.assert_allclose(m["episode_return"][:, random_envs], ret, rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(
        m["idle_arm_steps"][:, random_envs], np.cumsum(m["idle"], 0)[:, random_envs]
    )
    assert (m["idle_arm_steps"] <= m["pending_arm_steps"]).all()
    assert (m["entangled"] <= 1).all() and (m["collisions"] <= 4).all()
    subs = main["env"].cfg.scene.substeps
    assert ((m["unsettled"] >= 0) & (m["unsettled"] <= subs)).all()  # substeps with an unsettled contact set
    # graded entanglement: running sums of the largest off-diagonal |Lk| and of the braid length
    lk = np.abs(tr["linking"][:, random_envs])
    off = ~np.eye(lk.shape[-1], dtype=bool)
    max_lk = np.where(off, lk, 0.0).max(axis=(-2, -1))
    assert max_lk[-1].max() > 0  # random arms do link a little: the check below is not of zeros
    sums = m["max_linking_sum"][:, random_envs]
    np.testing.assert_allclose(sums, np.cumsum(max_lk, 0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        m["braid_length_sum"][:, random_envs], np.cumsum(tr["word_length"][:, random_envs], 0)
    )


def test_precision_shaping_pays_most_near_the_target():
    """reward_precision: the increase of exp(-d / precision_scale), so closing the last centimetres
    pays more than the same distance far away; 0 (off) adds exactly nothing."""
    from tamarl_jax.envs.rewards import compute_rewards

    cfg = make_env_config("simple", reward_precision=2.0, precision_scale=0.03)
    n = 4
    d_prev, d_now = np.array([0.30, 0.077, 0.05, 0.04]), np.array([0.253, 0.03, 0.05, 0.04])
    busy = np.array([True, True, True, False])
    prec = np.where(busy, np.exp(-d_now / 0.03) - np.exp(-d_prev / 0.03), 0.0)
    zeros, no = jnp.zeros(n), jnp.zeros(n, bool)
    kw = dict(progress_delta=jnp.asarray(np.where(busy, d_prev - d_now, 0.0), jnp.float32),
              process_completed=no, task_completed=no, success_now=False, linking=jnp.zeros((n, n)),
              writhe=zeros, braid_growth=0, collided=no, idle=no, intervened=no)  # fmt: skip
    _, _, terms = compute_rewards(cfg, precision_delta=jnp.asarray(prec, jnp.float32), **kw)
    np.testing.assert_allclose(terms["precision"], 2.0 * prec, rtol=1e-6)
    assert terms["precision"][1] > 10 * terms["precision"][0] > 0  # the same 4.7 cm, near vs far
    assert float(terms["precision"][3]) == 0.0
    assert make_env_config("simple").reward_precision == 5.0  # on by default (experiments/README.md)
    off = make_env_config("simple", reward_precision=0.0)
    _, _, terms = compute_rewards(off, precision_delta=jnp.asarray(prec, jnp.float32), **kw)
    assert not np.asarray(terms["precision"]).any()
    with pytest.raises(ValueError, match="precision_scale"):
        make_env_config("simple", precision_scale=0.0)
    # approach_shaping: the env's inputs of both terms, and the shaping an assignment earned so far
    from tamarl_jax.envs.rewards import approach_shaping

    carried = jnp.asarray([1.0, 0.5, 0.0, 7.0])
    args = (jnp.asarray(busy), jnp.asarray(d_prev), jnp.asarray(d_now), carried)
    dp, pd, earned = approach_shaping(cfg, *args)
    np.testing.assert_allclose(dp, np.where(busy, d_prev - d_now, 0.0), rtol=1e-6)
    np.testing.assert_allclose(pd, prec, rtol=1e-5, atol=1e-7)
    want = np.where(busy, carried + cfg.reward_progress * (d_prev - d_now) + 2.0 * prec, 0.0)
    np.testing.assert_allclose(earned, want, rtol=1e-5)
    assert approach_shaping(off, *args)[1] is None


# --------------------------------------------------------------------------- safety modes
def test_monitor_counts_would_be_interventions_without_changing_commands(main):
    env, tr = main["env"], main["traj"]
    lim, rate = env.index.command_limit, env.index.max_bend_rate[:, None] * env.cfg.scene.control_dt
    random_envs = np.nonzero(KINDS == RANDOM)[0]
    prev = tr["prev_commands"][:-1, random_envs]
    want = np.clip(tr["commands"][1:, random_envs], -1, 1) * lim
    np.testing.assert_allclose(tr["prev_commands"][1:, random_envs], prev + np.clip(want - prev, -rate, rate),
                               atol=1e-6)  # fmt: skip
    assert tr["would"][:, random_envs].sum() > 0  # random motion trips the (monitoring) safety layer
    # nothing was replaced, so the executed action is the commanded one (clipped), reset or not
    np.testing.assert_array_equal(tr["executed"], np.clip(tr["commands"], -1, 1))
    np.testing.assert_array_equal(tr["metrics"]["interventions"], tr["would"].sum(-1))


def test_active_safety_replaces_commands_and_counts(aux):
    env, rec, before = aux["env"], aux["rec"], aux["before"]
    ok = np.arange(BATCH) < BATCH - 1  # the last environment was poisoned with NaN
    would = rec["would"][:, ok]
    assert would.sum() > 0
    np.testing.assert_array_equal(would, rec["suppressed"][:, ok] | rec["waiting"][:, ok])
    prev = before.info["prev_commands"][:, ok]
    held = rec["prev_commands"][:, ok][would]
    if env.cfg.safety.replacement == "hold":
        np.testing.assert_allclose(held, prev[would], atol=1e-6)
    # info["executed_action"]: the commands where nothing was replaced; where the layer held an arm,
    # the action that applies the hold (0: the mode is "rate"); applied again, it gives what was applied
    ex, cmd = rec["executed"][:, ok], np.clip(rec["commands"][:, ok], -1, 1)
    np.testing.assert_array_equal(ex[~would], cmd[~would])
    assert env.cfg.command_mode == "rate" and env.cfg.safety.replacement == "hold"
    assert np.abs(cmd[would]).max() > 0.1  # the held arms had asked to move
    np.testing.assert_array_equal(ex[would], 0.0)
    from tamarl_jax.envs.scene import applied_commands

    lim, rate = env.index.command_limit, env.index.max_bend_rate[:, None] * env.cfg.scene.control_dt
    gain_of = np.where(rec["fault"][:, ok, :, None], env.cfg.fault_gain, 1.0)
    going = rec["step"][:, ok] > 0  # not auto-reset: info["prev_commands"] is this step's
    again = applied_commands("rate", ex, prev, lim, rate, gain_of)
    np.testing.assert_allclose(np.asarray(again)[going], rec["prev_commands"][:, ok][going], atol=1e-5)
    assert (rec["metrics"]["intervention_arm_steps"][:, ok] > 0).any()
    # waiting_arm_steps accumulates the concurrency cap's holds, a part of the interventions
    m, wait = rec["metrics"]["waiting_arm_steps"][:, ok], rec["waiting"][:, ok].sum(-1)
    base = np.where(rec["step"][1:, ok] == 1, 0.0, m[:-1])  # accumulators restart after an auto-reset
    np.testing.assert_array_equal(m[1:], base + wait[1:])
    assert (m <= rec["metrics"]["intervention_arm_steps"][:, ok]).all() and wait.sum() > 0


def test_truncation_and_hooks(aux):
    env, rec, before = aux["env"], aux["rec"], aux["before"]
    trunc = rec["truncated"]
    assert trunc[env.cfg.max_steps - 1].all() and trunc.sum() == BATCH  # at step 30 exactly, everywhere
    assert not rec["done"].any()
    t = env.cfg.max_steps - 1
    assert (rec["step"][t] == 0).all() and (rec["metrics"]["steps"][t] == env.cfg.max_steps).all()
    assert (rec["step"][t + 1] == 1).all()
    # actuator faults: drawn per episode, about half the arms; the default "rate" commands integrate
    # the action x rate, a faulty, unreplaced arm's at gain x rate (a slower arm), within the bend limit
    assert env.cfg.command_mode == "rate"
    fault = before.info["fault"][:, : BATCH - 1]
    assert 0 < fault.mean() < 1
    lim, rate = env.index.command_limit, env.index.max_bend_rate[:, None] * env.cfg.scene.control_dt
    prev = before.info["prev_commands"][:, : BATCH - 1]
    step = np.clip(rec["commands"][:, : BATCH - 1], -1, 1) * rate
    live = ~rec["would"][:, : BATCH - 1] & ~trunc[:, : BATCH - 1, None]  # (at a reset: cached commands)
    for gain, arms in ((0.5, live & fault), (1.0, live & ~fault)):
        want = np.clip(prev + gain * step, -lim, lim)
        np.testing.assert_allclose(rec["prev_commands"][:, : BATCH - 1][arms], want[arms], atol=1e-6)
    # target jitter: about 1 cm, different per environment
    jitter = before.info["target_pos"][0] - env.index.target_pos
    assert 0.001 < np.abs(jitter).mean() < 0.03 and not np.allclose(jitter[0], jitter[1])
    # observation noise on sensor entries only: the critic's copy of the observation is clean
    g = env.global_layout.size
    noise = before.obs[1:, : BATCH - 1] - before.global_state[1:, : BATCH - 1, :, g:]
    noisy = np.broadcast_to(np.asarray(env._st.noise_mask), noise.shape)
    assert 0.005 < noise[noisy].std() < 0.015 and (noise[~noisy] == 0).all()


def test_learned_assignment_in_env(aux):
    rec, before = aux["rec"], aux["before"]
    assert (before.info["task"].arm_task[0] == -1).all()  # no built-in assignment at reset
    arm_task = rec["arm_task"][:, : BATCH - 1]
    assert (arm_task >= 0).any()
    # every new assignment was the arm's own choice
    was_free = before.info["task"].arm_task[:, : BATCH - 1] < 0
    new = was_free & (arm_task >= 0)
    np.testing.assert_array_equal(arm_task[new], rec["assign"][:, : BATCH - 1][new])
    # stall release (6 steps): random arms rarely hold a target, so assignments are released; a
    # released arm is free after the step and barred from its task, which it never retakes while barred
    rel = rec["released"][:, : BATCH - 1]
    assert rel.sum() > 0
    prev_task = before.info["task"].arm_task[:, : BATCH - 1]
    assert (prev_task[rel] >= 0).all() and (arm_task[rel] == -1).all()
    np.testing.assert_array_equal(rec["barred"][:, : BATCH - 1][rel], prev_task[rel])
    barred_now = before.info["task"].barred[:, : BATCH - 1]
    retook = new & (barred_now >= 0) & (arm_task == barred_now)
    assert not retook.any()
    # a release pays back exactly the approach shaping (progress + precision) earned on that assignment
    # (no cycle can farm it)
    prog, pay = rec["shaping_term"][:, : BATCH - 1], rec["release_term"][:, : BATCH - 1]
    trunc = rec["truncated"][:, : BATCH - 1, None]
    acc, checked = np.zeros(prog.shape[1:]), 0
    for t in range(prog.shape[0]):
        acc = acc + prog[t]
        live = ~trunc[t]  # at a time limit the state shown is the fresh episode's
        np.testing.assert_allclose(pay[t][rel[t] & live], -acc[rel[t] & live], atol=1e-4)
        assert (pay[t][~rel[t] & live] == 0).all()
        checked += int((rel[t] & live & (np.abs(acc) > 1e-3)).sum())
        acc = np.where((arm_task[t] < 0) | trunc[t], 0.0, acc)
    assert checked > 0


@pytest.mark.parametrize(
    "name, coordinator", [("simple", "topology"), ("medium", "greedy"), ("complex", "topology")]
)
def test_reset_other_scenarios_and_coordinators(name, coordinator):
    env = make_env(name, coordinator=coordinator, safety="off", num_initial_states=4)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), 2))
    n = env.num_agents
    chex.assert_shape(s.obs, (2, n, env.obs_size_padded))
    chex.assert_shape(s.global_state, (2, n, env.global_state_size_padded))
    check_finite(s)
    arm_task, task_arm = np.asarray(s.info["task"].arm_task), np.asarray(s.info["task"].task_arm)
    no_pred = ~np.asarray(env.task_arrays.predecessors).any(axis=1)
    for b in range(2):
        busy = np.nonzero(arm_task[b] >= 0)[0]
        assert len(busy) == min(n, no_pred.sum()) or coordinator == "topology"
        assert len(busy) > 0 and (task_arm[b][arm_task[b][busy]] == busy).all()
        assert env.reachable[busy, arm_task[b][busy]].all() and no_pred[arm_task[b][busy]].all()
        if coordinator == "topology":  # angular positions stay in ring order
            tips = np.asarray(s.data.site_xpos[b][env.index.tip_site_ids])
            tgt = np.asarray(s.info["target_pos"][b])[list(env.cfg.task_targets)]
            pos = np.arctan2(tips[:, 1], tips[:, 0])
            pos[busy] = np.arctan2(tgt[arm_task[b][busy], 1], tgt[arm_task[b][busy], 0])
            _, nxt = co.ring_neighbours([mt.azimuth for mt in env.cfg.scene.mounts])
            assert np.isclose(np.mod(pos[nxt] - pos, 2 * np.pi).sum(), 2 * np.pi, atol=1e-4)
    pad = env.obs_size_padded
    assert env.obs_size == {"reacher": pad - 2, "nimble": pad - 4}  # 2 fewer commands; 1 link less (x 4)


def test_mount_frame_observations_are_the_world_ones_rotated():
    """obs_frame="mount": the tip (from the base) and target_rel blocks are the world ones in each
    arm's mount frame, and nothing else changes (the global state's shared part stays in world)."""
    keys = jax.random.split(jax.random.key(5), 2)
    out = {}
    for frame in ("world", "mount"):
        env = make_env("simple", safety="off", num_initial_states=4, obs_frame=frame)
        out[frame] = jax.jit(jax.vmap(env.reset))(keys)
    sl = env.obs_layout.slices()
    world, mount = np.asarray(out["world"].obs), np.asarray(out["mount"].obs)
    rot, base = env.index.base_rot, env.index.base_pos  # [N, 3, 3] columns: mount axes in world
    to_mount = lambda v: np.einsum("nji,bnj->bni", rot, v)
    busy = np.asarray(out["world"].info["task"].arm_task) >= 0
    assert busy.any()
    np.testing.assert_allclose(mount[..., sl["tip"]], to_mount(world[..., sl["tip"]] - base), atol=1e-6)
    np.testing.assert_allclose(
        mount[..., sl["target_rel"]], to_mount(world[..., sl["target_rel"]]), atol=1e-6
    )
    rest = np.ones(world.shape[-1], bool)
    rest[sl["tip"]] = rest[sl["target_rel"]] = False
    np.testing.assert_array_equal(mount[..., rest], world[..., rest])
    g = env.global_layout.size  # the shared global part; the agent's own observation follows it
    gs = {k: np.asarray(v.global_state) for k, v in out.items()}
    np.testing.assert_array_equal(gs["mount"][..., :g], gs["world"][..., :g])
    np.testing.assert_array_equal(gs["mount"][..., g:], mount)
    with pytest.raises(ValueError, match="obs_frame"):
        make_env("simple", obs_frame="base")


def test_command_modes_absolute_and_rate():
    """``command_mode``: "absolute" approaches the wanted bend at the rate limit; "rate" integrates the
    action's per-step change. Rate actions of (want - prev) / rate reproduce absolute mode; zero holds;
    the bend limit and padding (limit 0) bound the integral; a fault scales the change (a slower arm)."""
    from tamarl_jax.envs.scene import applied_commands

    rng = np.random.default_rng(3)
    limit = np.array([[2.0, 2.0, 0.0], [1.8, 1.8, 1.8]], np.float32)  # arm 0 has a padding entry
    rate = np.array([[0.075], [0.15]], np.float32)
    prev = (rng.uniform(-1, 1, (2, 3)) * limit).astype(np.float32)
    a = rng.uniform(-1.5, 1.5, (2, 3)).astype(np.float32)  # beyond [-1, 1]: clipped
    absolute = np.asarray(applied_commands("absolute", a, prev, limit, rate))
    a1 = np.clip(a, -1, 1)
    np.testing.assert_allclose(absolute, prev + np.clip(a1 * limit - prev, -rate, rate), atol=1e-7)
    as_rate = np.where(limit > 0, (absolute - prev) / rate, 0.0)
    assert np.abs(as_rate).max() <= 1 + 1e-6
    np.testing.assert_allclose(applied_commands("rate", as_rate, prev, limit, rate), absolute, atol=1e-6)
    np.testing.assert_array_equal(applied_commands("rate", np.zeros_like(a), prev, limit, rate), prev)
    c = np.zeros_like(prev)
    for _ in range(40):  # full speed ahead: reaches the bend limit (27 steps for arm 0) and stays
        c = np.asarray(applied_commands("rate", np.ones_like(a), c, limit, rate))
    np.testing.assert_allclose(c, limit, atol=1e-6)
    gain = np.array([[0.5], [1.0]], np.float32)
    slow = np.asarray(applied_commands("rate", a, prev, limit, rate, gain))
    np.testing.assert_allclose(slow, np.clip(prev + a1 * rate * gain, -limit, limit), atol=1e-7)
    assert slow[0, 2] == 0.0  # padding
    weak = np.asarray(applied_commands("absolute", a, prev, limit, rate, gain))
    np.testing.assert_allclose(weak, absolute * gain, atol=1e-7)
    with pytest.raises(ValueError, match="command_mode"):
        make_env_config("simple", command_mode="velocity")


def test_executed_action_inverts_applied_commands():
    """``executed_action`` is the action that ``applied_commands`` turns into the given commands: a
    round trip reproduces them in both modes, with and without a fault; a hold is 0 in rate mode and
    the previous bend / limit in absolute mode; padding gives 0; a retract beyond one step's rate clips."""
    from tamarl_jax.envs.scene import applied_commands, executed_action

    rng = np.random.default_rng(4)
    limit = np.array([[2.0, 2.0, 0.0], [1.8, 1.8, 1.8]], np.float32)
    rate = np.array([[0.075], [0.15]], np.float32)
    prev = (rng.uniform(-0.9, 0.9, (2, 3)) * limit).astype(np.float32)
    pad = limit == 0
    for gain in (None, np.array([[0.5], [1.0]], np.float32)):
        a = np.where(pad, 0.0, rng.uniform(-1, 1, (2, 3))).astype(np.float32)
        cmd = applied_commands("rate", a, prev, limit, rate, gain)
        back = np.asarray(executed_action("rate", cmd, prev, limit, rate, gain))
        np.testing.assert_allclose(back, a, atol=2e-5)
        np.testing.assert_allclose(applied_commands("rate", back, prev, limit, rate, gain), cmd, atol=1e-6)
        # absolute mode: exact where the wanted change is within the rate limit
        near = np.clip(prev / np.where(pad, 1, limit) + rng.uniform(-0.02, 0.02, (2, 3)), -1, 1)
        cmd = applied_commands("absolute", np.where(pad, 0.0, near), prev, limit, rate, gain)
        back = np.asarray(executed_action("absolute", cmd, prev, limit, rate, gain))
        again = applied_commands("absolute", back, prev, limit, rate, gain)
        np.testing.assert_allclose(again, cmd, atol=1e-6)
    hold = np.asarray(executed_action("rate", prev, prev, limit, rate))
    np.testing.assert_array_equal(hold, np.zeros_like(prev))
    held = np.asarray(executed_action("absolute", prev, prev, limit, rate))
    np.testing.assert_allclose(held, np.where(pad, 0.0, prev / np.where(pad, 1, limit)), atol=1e-7)
    far = np.asarray(executed_action("rate", prev - 10 * rate, prev, limit, rate))  # a long retract
    np.testing.assert_array_equal(far, np.where(pad, 0.0, -1.0))


# --------------------------------------------------------------------------- NaN checks and errors
def test_check_finite_raises_on_nan(main, aux):
    env, s = main["env"], main["state"]
    env.check_finite(s)
    bad = s.replace(obs=s.obs.at[2, 1, 5].set(jnp.nan))
    with pytest.raises(NonFiniteError, match=r"obs: 1 of .* first at index \[2, 1, 5\]"):
        env.check_finite(bad)
    with pytest.raises(NonFiniteError, match="qvel"):
        aux["env"].check_finite(aux["s0"])
    with pytest.raises(TypeError, match="outside jit"):
        jax.jit(lambda st: env.check_finite(st) or 0)(s)


def test_debug_reports_nonfinite_inside_jit(aux):
    rec, t = aux["rec"], aux["env"].cfg.max_steps
    assert (rec["metrics"]["nonfinite"][:t, BATCH - 1] > 0).all()
    assert (rec["metrics"]["nonfinite"][t:, BATCH - 1] == 0).all()  # the auto-reset cleared it
    assert (rec["metrics"]["nonfinite"][:, : BATCH - 1] == 0).all()
    reports = [w for w in aux["warnings"] if "non-finite entries" in w]
    assert len(reports) == aux["env"].cfg.max_steps and "at step 1" in reports[0]


@pytest.mark.parametrize(
    "args, kwargs, message",
    [
        (
            ("huge",),
            {},
            r"unknown scenario 'huge'; valid names: \['simple', 'medium', 'complex', 'simple_arc', 'tiny'\]",
        ),
        (("simple",), dict(speed=2), r"unknown EnvConfig field\(s\) \['speed'\]"),
        (("simple",), dict(tasks="complex"), "8 tasks but the scene only 4 targets"),
        (("simple",), dict(arm_priority=(0, 1, 2)), "3 entries but the scene 4 arms"),
        (("simple",), dict(steps_per_time_unit=0), "steps_per_time_unit must be an integer >= 1"),
        (("simple",), dict(tip_tolerance=-0.01), "tip_tolerance must be positive"),
        (("simple",), dict(max_steps=0), "max_steps must be an integer >= 1"),
        (("simple",), dict(penalty_idle=-1.0), "penalty_idle must be a finite number >= 0"),
        (("simple",), dict(coordinator="random"), "coordinator must be one of"),
        (("simple",), dict(learned_conflicts="random"), "learned_conflicts must be one of"),
        (("simple",), dict(safety="on"), "safety mode must be one of"),
        (("simple",), dict(fault_prob=1.5), r"fault_prob must be in \[0, 1\]"),
        (("simple",), dict(task_targets=(0, 1, 2, 2)), "repeat a target"),
        (("simple",), dict(scene=dict(num_arms=3)), "bad scene override"),
        ((3,), {}, "scenario must be a name"),
    ],
)
def test_config_errors(args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_env_config(*args, **kwargs)


def test_config_overrides_and_hashable():
    cfg = make_env_config("medium", coordinator="topology", safety=dict(mode="off"), steps_per_time_unit=2)
    assert cfg.num_arms == 6 and cfg.num_tasks == 6 and cfg.safety.mode == "off"
    assert cfg.max_steps == 3 * cfg.tasks.makespan_lower_bound(6) * 2 + 100
    assert cfg.safety.braid_axis_angle == cfg.braid_axis_angle  # one projection axis
    again = make_env_config(cfg, obs_noise=0.01)
    assert again.obs_noise == 0.01 and again.scene == cfg.scene and hash(again) != hash(cfg)
    assert make_env_config(cfg, steps_per_time_unit=4).max_steps == make_env_config("medium").max_steps
    assert make_env_config(cfg, max_steps=77).max_steps == 77
    assert dataclasses.replace(cfg) == cfg
