"""Rollouts of the ``medium`` and ``complex`` scenarios (session-scoped fixtures in ``conftest.py``).

Compile time dominates on a CPU (15-30 s per program), so each scenario compiles two programs once per
session: ``jit(vmap(reset))`` and one ``jit(scan(vmap(step)))`` of random actions, with tiny batches,
short time limits (so that every environment truncates inside the rollout); like the whole suite, they
compile with LLVM optimisation off (tests/conftest.py).

- ``medium_run``: ``medium``, ``topology`` coordinator, safety ``monitor``, ``obstacle_jitter`` 2 cm,
  ``max_steps`` 12, 4 environments, 14 steps. The initial states are edited on the host before the
  rollout (the compiled program takes the state as an argument, so edits cost no compile):
  env 0 (``RANDOM``) as reset; env 1 (``OBSTACLE``) has the obstacle nearest an arm link moved from its
  nominal position 2.5 cm into that link (an offset within ``obstacle_shift``, found with the C engine)
  and holds its commands; env 2 (``PREPARED``) starts with the preparation tasks (no predecessors) done
  and every arm free, so the coordinator assigns the dependants in the first step; env 3 (``FINISHED``)
  starts with every task done, so the first step terminates it.
- ``complex_run``: ``complex`` with its defaults (greedy, monitor, no randomisation), ``max_steps`` 6,
  2 environments, 8 steps.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tamarl_jax.envs import Action, make_env
from tamarl_jax.envs import coordinator as co

MEDIUM_BATCH, MEDIUM_STEPS, MEDIUM_MAX_STEPS = 4, 14, 12
COMPLEX_BATCH, COMPLEX_STEPS, COMPLEX_MAX_STEPS = 2, 8, 6
PUSH = 0.025  # m: how deep env 1's obstacle is moved into the arm link
RANDOM, OBSTACLE, PREPARED, FINISHED = 0, 1, 2, 3  # medium_run's environments


def _record(env, new):
    """What the tests read of every step (host arrays after the rollout)."""
    info, contact = new.info, new.data._impl.contact
    ts = info["task"]
    return dict(
        done=new.done,
        truncated=new.truncated,
        reward=new.reward,
        team_reward=new.team_reward,
        metrics=new.metrics,
        step=info["step"],
        arm_task=ts.arm_task,
        task_arm=ts.task_arm,
        process=ts.process,
        tips=new.data.site_xpos[:, env.index.tip_site_ids],
        target_pos=info["target_pos"],
        obstacle_pos=info["obstacle_pos"],
        obstacle_xpos=new.data.geom_xpos[:, env.index.obstacle_geom_ids],
        mocap_pos=new.data.mocap_pos,
        contact_geom1=contact.geom1,
        contact_geom2=contact.geom2,
        contact_dist=contact.dist,
        collision_kind=info["collision_kind"],
        obs_finite=jnp.all(jnp.isfinite(new.obs), axis=(1, 2)),
        global_finite=jnp.all(jnp.isfinite(new.global_state), axis=(1, 2)),
        physics_finite=jnp.all(jnp.isfinite(new.data.qpos) & jnp.isfinite(new.data.qvel), axis=1),
        final_differs=jnp.any(info["final_obs"] != new.obs, axis=(1, 2)),
    )


def _rollout(env, s0, key, steps, hold):
    """Random actions (``hold`` [B] bool: keep the previous commands instead), recorded every step."""
    batch = hold.shape[0]
    inv = np.where(env.index.command_limit > 0, 1.0 / np.maximum(env.index.command_limit, 1e-9), 0.0)
    inv, hold = jnp.asarray(inv, jnp.float32), jnp.asarray(hold)

    def body(state, k):
        rand = jax.vmap(env.sample_action)(jax.random.split(k, batch))
        keep = state.info["prev_commands"] * inv
        action = Action(commands=jnp.where(hold[:, None, None], keep, rand.commands), assign=rand.assign)
        new = jax.vmap(env.step)(state, action)
        return new, _record(env, new)

    def run(s, k):
        return jax.lax.scan(body, s, jax.random.split(k, steps))

    state, rec = jax.jit(run)(s0, key)
    return jax.device_get(state), jax.device_get(rec)


def push_obstacle_into_arm(env, qpos, push=PUSH):
    """(obstacle j, arm link geom g, offset [3]) that moves obstacle j from its nominal position into
    link g of the configuration ``qpos`` by ``push``, the nearest such pair whose offset stays within
    ``obstacle_shift`` (so the contact pair is a candidate); C-engine geometry."""
    m, idx = env.mj_model, env.index
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.mocap_pos[:] = m.body_pos[m.body_mocapid >= 0]  # nominal obstacles (mocap ids follow body order)
    mujoco.mj_kinematics(m, d)
    best, fromto, shift = None, np.zeros(6), env.cfg.scene.obstacle_shift
    for j, og in enumerate(idx.obstacle_geom_ids):
        for g in idx.geom_ids[idx.segment_mask]:
            dist = mujoco.mj_geomDistance(m, d, int(og), int(g), 0.5, fromto)
            if 0.005 < dist < shift - push and (best is None or dist < best[0]):
                direction = (fromto[3:] - fromto[:3]) / dist
                best = (dist, j, int(g), direction * (dist + push))
    assert best is not None, "no arm link within obstacle_shift of an obstacle"
    return best[1:]


def build_medium_run():
    env = make_env("medium", coordinator="topology", safety="monitor", obstacle_jitter=0.02,
                   max_steps=MEDIUM_MAX_STEPS, num_initial_states=4)  # fmt: skip
    reset = jax.jit(jax.vmap(env.reset))
    s0 = jax.device_get(reset(jax.random.split(jax.random.key(11), MEDIUM_BATCH)))
    again = jax.device_get(reset(jax.random.split(jax.random.key(12), MEDIUM_BATCH)))

    j, g, offset = push_obstacle_into_arm(env, s0.data.qpos[OBSTACLE])
    mocap = env.index.obstacle_mocap_ids[j]
    data = s0.data.replace(mocap_pos=s0.data.mocap_pos.copy())
    data.mocap_pos[OBSTACLE, mocap] = env.mj_model.body_pos[env.index.obstacle_body_ids[j]] + offset
    info = dict(s0.info, obstacle_pos=s0.info["obstacle_pos"].copy())
    info["obstacle_pos"][OBSTACLE, j] = env.index.obstacle_pos[j] + offset

    ta = env.task_arrays
    nproc = np.asarray(ta.num_processes)
    roots = ~np.asarray(ta.predecessors).any(axis=1)
    ts = jax.tree.map(np.copy, s0.info["task"])
    ts.process[PREPARED] = np.where(roots, nproc, 0)
    ts.process[FINISHED] = nproc
    for b in (PREPARED, FINISHED):
        ts.progress[b], ts.task_arm[b], ts.arm_task[b] = 0, -1, -1
    info["task"] = ts
    start = s0.replace(data=data, info=info)

    hold = np.arange(MEDIUM_BATCH) == OBSTACLE
    state, rec = _rollout(env, start, jax.random.key(13), MEDIUM_STEPS, hold)
    return dict(env=env, s0=s0, again=again, start=start, state=state, rec=rec, pushed=(j, g))


def build_complex_run():
    env = make_env("complex", max_steps=COMPLEX_MAX_STEPS, num_initial_states=4)
    reset = jax.jit(jax.vmap(env.reset))
    s0 = jax.device_get(reset(jax.random.split(jax.random.key(21), COMPLEX_BATCH)))
    hold = np.zeros(COMPLEX_BATCH, bool)
    state, rec = _rollout(env, s0, jax.random.key(22), COMPLEX_STEPS, hold)
    return dict(env=env, s0=s0, state=state, rec=rec)


def ring_order_holds(env, tips, target_pos, arm_task) -> bool:
    """The topology coordinator's invariant: angular positions (assigned target's azimuth if busy, else
    the tip's) are in the ring order of the bases (the ccw gaps around the ring add up to one turn)."""
    tgt = target_pos[list(env.cfg.task_targets)]
    pos = np.arctan2(tips[:, 1], tips[:, 0])
    busy = arm_task >= 0
    pos[busy] = np.arctan2(tgt[arm_task[busy], 1], tgt[arm_task[busy], 0])
    _, nxt = co.ring_neighbours([mt.azimuth for mt in env.cfg.scene.mounts])
    return bool(np.isclose(np.mod(pos[nxt] - pos, 2 * np.pi).sum(), 2 * np.pi, atol=1e-4))
