"""The learned coordinator's entropy metrics: ``coord_entropy`` is the mean over every arm-step, and is
exactly 0 wherever the choice mask leaves one choice (a busy arm, or a free arm with one task in reach:
on ``simple`` that is all but about one arm-step in 1,600), so it cannot show how random the real
decisions are. ``coord_decision_frac`` counts the arm-steps with >= 2 allowed choices; their ratio is
the entropy per decision (``learn/coord_entropy_per_decision`` in the run's metrics)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tamarl_jax.envs import make_env
from tamarl_jax.train import config as tc
from tamarl_jax.train.mappo import MAPPOConfig, make_mappo
from tamarl_jax.train.trainer import SUM_KEYS, chunk_record


def test_coordinator_entropy_per_decision_is_reported():
    env = make_env("tiny", safety="off", coordinator="learned", max_steps=24)  # two tasks, two arms
    cfg = MAPPOConfig(
        hierarchy=True,
        epochs=1,
        minibatches=1,
        actor_hidden=(16,),
        critic_hidden=(16,),
        actor_lr=0.0,
        critic_lr=0.0,
    )
    e, t_len, n = 4, 5, env.num_agents
    learner = make_mappo(cfg, env, num_envs=e)
    state = learner.init(jax.random.key(0))
    sl = env.obs_layout.slices()["available"]
    obs = jnp.zeros((t_len, e, n, env.obs_size_padded))
    # Exactly one arm-step in ten has two tasks available (a decision); one in ten has one (forced).
    avail = np.zeros((t_len, e, n, env.num_tasks), np.float32)
    flat = avail.reshape(-1, env.num_tasks)
    flat[0::10, :2] = 1.0
    flat[5::10, 0] = 1.0
    obs = obs.at[..., sl].set(jnp.asarray(avail))
    z = jnp.zeros((t_len, e, n))
    traj = dict(
        obs=obs,
        gs=jnp.zeros((t_len, e, n, env.global_state_size_padded)),
        raw=jnp.zeros((t_len, e, n, env.action_size_padded)),
        choice=jnp.asarray(avail.any(-1), jnp.int32),
        logp=z,
        value_raw=z,
        cost_raw=z,
        value=z,
        next_value=z,
        cost_value=z,
        next_cost_value=z,
        reward=z,
        cost=z,
        done=jnp.zeros((t_len, e), bool),
        truncated=jnp.zeros((t_len, e), bool),
    )
    _, m = jax.jit(learner.update)(state, traj, None, jax.random.key(1))
    frac = float(m["coord_decision_frac"])
    assert abs(frac - 0.1) < 1e-6, frac
    # Initial logits are near uniform (output scale 0.01): ln 2 per decision, 0 at forced steps.
    assert abs(float(m["coord_entropy"]) - 0.1 * np.log(2)) < 2e-3
    metrics = {k: np.asarray(v)[None, None] for k, v in m.items()}
    for k in (*SUM_KEYS, "nonfinite", "unsettled"):
        metrics[k] = np.zeros((1, 1))
    row = chunk_record(dataclasses.replace(tc.preset("ta_mappo", gpu=False), seeds=1), metrics, n, 1.0)
    assert abs(row["learn/coord_entropy_per_decision"][0] - np.log(2)) < 2e-2
