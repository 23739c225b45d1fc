"""The JaxMARL adapter and our MAPPO on MPE ``simple_spread``: the CPU-sized half of issue #4's check
against a peer (the full comparison with JaxMARL's own MAPPO is experiments/jaxmarl_check.py).

The adapter must give our loop what ``MultiArmEnv`` gives it (shapes, dtypes, a scan-stable state),
end MPE's episodes as time limits (``truncated``, never ``done``) with the last observation kept for
the bootstrap, and accumulate episode metrics exactly as the env does; MAPPO's categorical actions
must learn there through the unchanged ``make_train``.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tamarl_jax.adapters.jaxmarl import make_jaxmarl_env  # needs jaxmarl: the dev extra, never skipped
from tamarl_jax.envs.env import Action
from tamarl_jax.envs.rewards import METRICS
from tamarl_jax.train.evaluate import make_evaluate
from tamarl_jax.train.loop import episode_sums, make_train
from tamarl_jax.train.mappo import MAPPOConfig, make_mappo

from .compile_levels import EXECUTION_BOUND

BATCH, STEPS = 4, 60  # two full 26-step episodes and the start of a third
DT = 0.1  # MPE's integration step: new position = old position + old velocity * dt


@pytest.fixture(scope="module")
def env():
    return make_jaxmarl_env("MPE_simple_spread_v3")


@pytest.fixture(scope="module")
def rollout(env):
    """``STEPS`` steps of ``BATCH`` environments under random discrete actions (one-hot rows)."""
    n, c = env.num_agents, env.action_size_padded

    def run(key):
        k_reset, k_act = jax.random.split(key)
        s0 = jax.vmap(env.reset)(jax.random.split(k_reset, BATCH))

        def body(s, k):
            pick = jax.random.randint(k, (BATCH, n), 0, c)
            a = Action(commands=jax.nn.one_hot(pick, c), assign=jnp.zeros((BATCH, n), jnp.int32))
            nxt = jax.vmap(env.step)(s, a)
            return nxt, (nxt, episode_sums(nxt, n))

        return s0, jax.lax.scan(body, s0, jax.random.split(k_act, STEPS))

    s0, (last, (traj, sums)) = jax.jit(run, compiler_options=EXECUTION_BOUND)(jax.random.key(0))
    return jax.device_get(dict(s0=s0, last=last, traj=traj, sums=sums))


def test_shapes_dtypes_and_a_scan_stable_state(env, rollout):
    n, o, g, c = env.num_agents, env.obs_size_padded, env.global_state_size_padded, env.action_size_padded
    assert (n, o, c) == (3, 18, 5) and g == 3 * 18 + 18  # JaxMARL's world state, then the own obs
    assert env.action_dist == "categorical" and env.action_mask.shape == (n, c) and env.action_mask.all()
    assert env.cfg.max_steps == 26 and env.cfg.coordinator == "none" and env.type_names == ("agent",)
    s = rollout["last"]
    chex.assert_shape(s.obs, (BATCH, n, o))
    chex.assert_shape(s.global_state, (BATCH, n, g))
    chex.assert_shape(s.reward, (BATCH, n))
    chex.assert_shape([s.team_reward, s.done, s.truncated], (BATCH,))
    chex.assert_type([s.obs, s.global_state, s.reward, s.team_reward], jnp.float32)
    chex.assert_type([s.done, s.truncated], bool)
    assert set(s.metrics) == set(METRICS)
    chex.assert_shape(list(s.metrics.values()), (BATCH,))
    chex.assert_type(list(s.metrics.values()), jnp.float32)
    chex.assert_shape([s.info["final_obs"], s.info["final_global_state"]], [(BATCH, n, o), (BATCH, n, g)])
    chex.assert_trees_all_equal_shapes_and_dtypes(rollout["s0"], s)  # the scan carries it
    gs = np.asarray(s.global_state)
    np.testing.assert_array_equal(gs[:, :, o * n :], s.obs)  # own observation last
    np.testing.assert_array_equal(gs[:, 0, : o * n], s.obs.reshape(BATCH, n * o))  # everyone's, shared
    np.testing.assert_array_equal(gs[:, 1, : o * n], gs[:, 2, : o * n])


def test_mpe_episodes_end_by_the_time_limit_as_truncation(env, rollout):
    tr = rollout["traj"]
    ends = np.arange(STEPS)[:, None] % 26 == 25  # after steps 26 and 52 of every environment
    np.testing.assert_array_equal(tr.truncated, np.broadcast_to(ends, tr.truncated.shape))
    assert not tr.done.any()  # a time limit is not a termination
    # The peer's own rule agrees: its step_env ends the episode at its 26th step, not earlier.
    peer_obs, peer = env.env.reset(jax.random.key(1))
    step = jax.jit(env.env.step_env)
    ended = []
    for t in range(26):
        _, peer, _, dones, _ = step(jax.random.key(t), peer, {a: 0 for a in env.agents})
        ended.append(bool(dones["__all__"]))
    assert ended == [False] * 25 + [True]
    # At an end the state is the fresh episode's (agents at rest, counter 0) while final_obs keeps the
    # observation the episode ended in: its position continues the previous step's (x' = x + v dt).
    obs, fin = tr.obs, tr.info["final_obs"]
    for t in (25, 51):
        np.testing.assert_array_equal(obs[t, ..., 0:2], 0.0)  # p_vel of a reset
        assert (tr.info["step"][t] == 0).all()
        x, v = obs[t - 1, ..., 2:4], obs[t - 1, ..., 0:2]
        np.testing.assert_allclose(fin[t, ..., 2:4], x + DT * v, atol=1e-5)
        assert not np.allclose(fin[t], obs[t])
    mid = ~ends[:, 0]
    np.testing.assert_array_equal(fin[mid], obs[mid])  # elsewhere final_obs is just the observation
    np.testing.assert_array_equal(tr.info["final_global_state"][mid], tr.global_state[mid])


def test_episode_metrics_accumulate_like_the_env(rollout):
    tr, sums = rollout["traj"], rollout["sums"]
    m = tr.metrics
    np.testing.assert_allclose(tr.team_reward, tr.reward.sum(-1), rtol=1e-6)
    t_in_ep = np.arange(STEPS) % 26 + 1  # steps into the episode, after this one
    np.testing.assert_array_equal(m["steps"], np.broadcast_to(t_in_ep[:, None], m["steps"].shape))
    ep = np.arange(STEPS) // 26
    for e in range(3):  # running sum of the team reward within each episode, restarted after its end
        sl = ep == e
        np.testing.assert_allclose(m["episode_return"][sl], np.cumsum(tr.team_reward[sl], 0), rtol=1e-5)
    for k in set(METRICS) - {"steps", "episode_return"}:
        assert not m[k].any(), k  # entanglement, tasks, success, nonfinite...: nothing of it here
    # The loop's episode statistics see each finished episode once, with its full sums.
    assert sums["episodes"].sum() == 2 * BATCH and sums["steps"].sum() == 2 * BATCH * 26
    finished = tr.truncated
    np.testing.assert_allclose(sums["episode_return"].sum(), m["episode_return"][finished].sum(), rtol=1e-5)


def test_mappo_refuses_what_a_peer_world_cannot_serve(env):
    base = dict(action_dist="categorical")
    with pytest.raises(ValueError, match="no topology blocks"):
        make_mappo(MAPPOConfig(**base, topology=True), env, num_envs=4)
    with pytest.raises(ValueError, match="action_dist='categorical'"):
        make_mappo(MAPPOConfig(), env, num_envs=4)  # Gaussian commands on discrete actions
    with pytest.raises(ValueError, match="coordinator 'learned'"):
        make_mappo(MAPPOConfig(**base, hierarchy=True), env, num_envs=4)


def test_continuous_mpe_maps_commands_onto_its_box():
    env = make_jaxmarl_env("MPE_simple_spread_v3", action_type="Continuous")  # Box(0, 1, (5,))
    assert env.action_dist == "gaussian" and env.action_size_padded == 5
    cmd = jnp.array([[-1.0, 0.0, 1.0, 3.0, -3.0]] * env.num_agents)
    acts = env._peer_actions(Action(commands=cmd, assign=jnp.zeros((env.num_agents,), jnp.int32)))
    np.testing.assert_allclose(acts["agent_1"], [0.0, 0.5, 1.0, 1.0, 0.0])
    make_mappo(MAPPOConfig(), env, num_envs=4)  # Gaussian commands: accepted


# Measured on the CPU (jax 0.10.2), 12 training seeds of this config: the first update's rollouts (the
# untrained, near-uniform policy) return -82 on average, the last 10 of 40 updates -64 to -70 in every
# seed (gains of 9.6 to 18 against the first update of the seed's group of three; the first 10 updates
# are flat, learning shows from about update 12). A sign error in the categorical log-probability or
# a broken adapter gives no gain; the threshold leaves a margin of a third of the smallest gain seen.
# Compilation dominates the cost (updates are ~0.1 s each here).
TINY = MAPPOConfig(
    action_dist="categorical",
    actor_lr=1e-3,
    critic_lr=1e-3,
    entropy_coef=0.01,
    epochs=4,
    minibatches=2,
    max_grad_norm=0.5,
    activation="relu",
    actor_hidden=(64, 64),
    critic_hidden=(64, 64),
)
SEEDS, NUM_ENVS, ROLLOUT, UPDATES, LAST, EPISODES = 3, 16, 64, 40, 10, 256


def test_tiny_mappo_on_simple_spread_beats_its_untrained_policy(env):
    learner = make_mappo(TINY, env, num_envs=NUM_ENVS)
    loop = make_train(env, learner, num_envs=NUM_ENVS, rollout_steps=ROLLOUT)
    keys = jax.random.split(jax.random.key(0), SEEDS)
    runner, m = jax.jit(jax.vmap(lambda k: loop.train(k, UPDATES)), compiler_options=EXECUTION_BOUND)(keys)
    m = jax.device_get(m)
    assert (m["episodes"] > 0).all() and not m["nonfinite"].any()
    ret = m["episode_return"] / m["episodes"]  # [S, U]: training episodes' team return per update
    untrained, trained = ret[:, 0].mean(), ret[:, -LAST:].mean(axis=1)
    # The untrained policy is near uniform over MPE's 5 actions: entropy log 5 in the first update.
    np.testing.assert_allclose(m["entropy"][:, 0], np.log(5.0), atol=0.05)
    assert (trained - untrained > 6.0).all(), (untrained, trained)
    # evaluate.py through the adapter: one scan of cfg.max_steps sees every episode end exactly once,
    # and the trained (sampling) policy returns what it returned in training, better than untrained.
    evaluate = jax.jit(
        jax.vmap(make_evaluate(env, learner, EPISODES, deterministic=False)), compiler_options=EXECUTION_BOUND
    )
    out = jax.device_get(evaluate(runner.learner, keys))
    assert out["ended"].all() and (out["steps"] == env.cfg.max_steps).all()
    assert (out["episode_return"].mean(-1) - untrained > 6.0).all(), out["episode_return"].mean(-1)
