"""Off-policy learners (MASAC, MADDPG and their TA variants): pieces against references, every switch
on fixed inputs, and tiny end-to-end runs through the shared loop and the evaluation machinery.

Cost: the pieces run on small synthetic arrays (no environment step is compiled). The end-to-end runs
use a two-arm scene (:func:`tiny_env`) and pack several learners into one environment batch
(:func:`combine`), so that each environment configuration compiles its step twice in all (training,
evaluation); the two worlds run on two threads from the file's first test on (:func:`run_world`),
beside the unit tests.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tamarl_jax.envs.env import make_env
from tamarl_jax.envs.observations import GLOBAL_BLOCKS, OBS_BLOCKS
from tamarl_jax.envs.scene_config import make_scene_config
from tamarl_jax.envs.tasks import TaskGraph
from tamarl_jax.train import buffer as buf
from tamarl_jax.train import config as tc
from tamarl_jax.train import offpolicy as op
from tamarl_jax.train import replay as rp
from tamarl_jax.train.checkpoint import Checkpointer
from tamarl_jax.train.cli import parse
from tamarl_jax.train.evaluate import episode_table_sums, make_evaluate
from tamarl_jax.train.learner import Learner
from tamarl_jax.train.loop import make_train, study_metrics
from tamarl_jax.train.maddpg import MADDPGConfig, build_maddpg
from tamarl_jax.train.mappo import TOPOLOGY_GLOBAL, TOPOLOGY_OBS, MAPPOConfig
from tamarl_jax.train.masac import MASACConfig, build_masac
from tamarl_jax.train.networks import MLP, kernel_initializer
from tamarl_jax.train.trainer import make_learner

from .compile_levels import EXECUTION_BOUND

# Small learners for the pieces; the end-to-end runs use E2E (learning rates raised to 1e-3 for a run
# of 100 updates, small networks; every other field is the default).
SMALL = dict(network="S", actor_hidden=(16, 16), critic_hidden=(16, 16), batch_size=16, gradient_steps=2,
             buffer_capacity=256, critical_capacity=64, learning_starts=1)  # fmt: skip
TA = dict(topology=True, dual_pool=True, hierarchy=True)
TA_CRITICAL = 0.02
E2E = dict(network="S", actor_hidden=(64, 64), critic_hidden=(64, 64), batch_size=128, gradient_steps=32,
           buffer_capacity=8192, critical_capacity=2048, learning_starts=256, actor_lr=1e-3,
           critic_lr=1e-3)  # fmt: skip
E2E_UPDATES, E2E_ENVS, E2E_ROLLOUT, EVAL_EPISODES = 100, 8, 8, 16


def tiny_env(coordinator: str, safety: str, **overrides):
    """The ``tiny`` scenario's two arms (a reacher and a nimble one, 4 links and 1 section each, so 2
    commands; no obstacles) on ``simple``'s first two mounts, two one-process tasks (each reachable by
    one arm), 32-step episodes."""
    mounts = make_scene_config("simple").mounts[:2]
    targets = ((7 * math.pi / 4, 0.45), (3 * math.pi / 4, 0.45))
    scene = make_scene_config("tiny", mounts=mounts, targets=targets)
    return make_env("simple", scene=scene, tasks=TaskGraph(("A", "B"), ((1,), (1,))), safety=safety,
                    coordinator=coordinator, max_steps=32, num_initial_states=8, **overrides)  # fmt: skip


@pytest.fixture(scope="session")
def env_greedy():
    # The baselines' world. Their preset's safety mode is "monitor", which only counts would-be
    # interventions (no effect on dynamics or rewards); "off" computes the same steps and compiles faster.
    return tiny_env("greedy", "off")


@pytest.fixture(scope="session")
def env_learned():
    # The TA world. Its arms rarely come close enough to link or to make the safety layer act, so the
    # linking and writhe penalties start at 0 instead of at their dead zones: the topological cost is
    # then small but never 0, the cost critic has something to learn, and a cost above TA_CRITICAL
    # (about 1 transition in 7 under random actions) makes a transition critical.
    return tiny_env("learned", "active", writhe_deadzone=0.0, linking_deadzone=0.0)


# --------------------------------------------------------------------------------------------------
# Replay: routing, wrap-around, written slots only, mixing, fallback


def _pools():
    ex = {"id": jnp.zeros(())}
    return rp.Replay(buf.init_buffer(ex, 4), buf.init_buffer(ex, 3))


def _ids(items):
    return np.asarray(items["id"]).astype(int)


_add = jax.jit(rp.add_replay)  # one shape everywhere below: a few compiles instead of many eager ops
_sample = jax.jit(rp.sample_replay, static_argnums=(2, 3))


def test_replay_routes_by_flag_wraps_around_and_mixes_at_the_configured_fraction():
    r = _add(_pools(), {"id": jnp.arange(6.0)}, jnp.array([1, 0, 0, 1, 0, 1], bool))
    assert _ids(r.critical.items).tolist() == [0, 3, 5] and int(r.critical.size) == 3
    assert _ids(r.ordinary.items)[:3].tolist() == [1, 2, 4] and int(r.ordinary.size) == 3
    r = _add(r, {"id": jnp.arange(6.0, 12.0)}, jnp.arange(6, 12) == 11)
    # ordinary (capacity 4): 1, 2, 4, 6, 7, 8, 9, 10 written in order -> slots hold 7, 8, 9, 10
    assert _ids(r.ordinary.items).tolist() == [7, 8, 9, 10] and int(r.ordinary.size) == 4
    # critical (capacity 3): 0, 3, 5, then 11 overwrites slot 0
    assert _ids(r.critical.items).tolist() == [11, 3, 5] and int(rp.replay_size(r)) == 7
    items, from_crit, valid = _sample(r, jax.random.key(0), 400, 100)
    ids = _ids(items)
    assert bool(valid) and from_crit[:100].all() and not from_crit[100:].any()
    assert set(ids[:100].tolist()) == {11, 3, 5} and set(ids[100:].tolist()) == {7, 8, 9, 10}
    counts = np.bincount(ids[100:], minlength=11)[7:11]  # uniform over the written slots: ~75 each
    assert counts.min() > 45 and counts.max() < 110, counts


def test_replay_samples_only_written_slots_and_falls_back_while_a_pool_is_empty():
    r = _pools()
    _, _, valid = _sample(r, jax.random.key(0), 400, 100)
    assert not bool(valid)  # nothing to learn from: the caller must not learn
    six, two = {"id": jnp.arange(1.0, 7.0)}, jnp.arange(6) < 2
    only_ord = r.replace(ordinary=buf.add(r.ordinary, six, two))  # ids 1, 2; slots 2, 3 unwritten (id 0)
    items, from_crit, valid = _sample(only_ord, jax.random.key(1), 400, 100)
    assert bool(valid) and not from_crit.any() and set(_ids(items).tolist()) == {1, 2}
    only_crit = r.replace(critical=buf.add(r.critical, six, two))
    items, from_crit, valid = _sample(only_crit, jax.random.key(2), 400, 100)
    assert bool(valid) and from_crit.all() and set(_ids(items).tolist()) == {1, 2}
    single = rp.Replay(buf.add(buf.init_buffer({"id": jnp.zeros(())}, 8), {"id": jnp.array([3.0])}), None)
    items, from_crit, valid = rp.sample_replay(single, jax.random.key(3), 50, 0)
    assert bool(valid) and not from_crit.any() and set(_ids(items).tolist()) == {3}
    assert MASACConfig(dual_pool=True, pool_mix=0.25, batch_size=10).critical_rows() == 2
    assert MASACConfig(dual_pool=False, pool_mix=0.25).critical_rows() == 0


def _env_step(**m):
    """An environment state with just what the criticality rule reads."""
    metrics = dict(interventions=0.0, collisions=0.0, braid_length=0.0, entangled=0.0) | m
    return SimpleNamespace(metrics={k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()},
                           done=jnp.asarray(False), truncated=jnp.asarray(False))  # fmt: skip


def test_criticality_rule_flags_each_condition_only_when_listed():
    cfg = MASACConfig(critical_threshold=0.5)
    calm, cost0 = _env_step(braid_length=3.0), jnp.array([0.1, 0.2])
    assert not rp.critical_flags(cfg, calm, _env_step(braid_length=3.0), cost0)
    cases = {
        "cost": (calm, _env_step(braid_length=3.0), jnp.array([0.1, 0.6])),
        "intervention": (calm, _env_step(braid_length=3.0, interventions=1.0), cost0),
        "collision": (calm, _env_step(braid_length=3.0, collisions=2.0), cost0),
        "braid": (calm, _env_step(braid_length=4.0), cost0),
    }
    for name, args in cases.items():
        assert rp.critical_flags(cfg, *args), name
        others = tuple(r for r in rp.CRITICAL_RULES if r != name)
        assert not rp.critical_flags(dataclasses.replace(cfg, critical_rule=others), *args), name
    # An episode's first step: the state before it still shows the finished episode's braid length.
    ended = SimpleNamespace(**{**vars(_env_step(braid_length=6.0)), "truncated": jnp.asarray(True)})
    assert rp.critical_flags(cfg, ended, _env_step(braid_length=1.0), cost0)  # grew from 0 to 1


# --------------------------------------------------------------------------------------------------
# The tanh-squashed Gaussian


def _logp_reference(a, mean, log_std, mask, h=1e-6):
    """float64: log N(atanh a) minus the log of the Jacobian d tanh / du by central differences."""
    a, mean, log_std = (np.asarray(x, np.float64) for x in (a, mean, log_std))
    u = np.arctanh(a)
    jac = (np.tanh(u + h) - np.tanh(u - h)) / (2 * h)
    std = np.exp(log_std)
    lp = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(jac)
    return np.sum(np.where(mask, lp, 0.0), axis=-1)


def test_tanh_gaussian_logp_matches_a_float64_change_of_variables_and_ignores_padding():
    rng = np.random.default_rng(0)
    mean, log_std = rng.normal(size=(64, 3)), rng.uniform(-1.5, 0.5, size=(64, 3))
    a = np.tanh(mean + np.exp(log_std) * rng.normal(size=(64, 3))).clip(-0.999, 0.999)
    mask = np.array([True, True, False])
    got = op.tanh_gaussian_logp(*(jnp.asarray(x, jnp.float32) for x in (a, mean, log_std)), mask)
    np.testing.assert_allclose(got, _logp_reference(a, mean, log_std, mask), rtol=2e-4, atol=2e-4)
    moved = a.copy()
    moved[:, 2] = 0.123  # padding: any value, same log-probability
    again = op.tanh_gaussian_logp(*(jnp.asarray(x, jnp.float32) for x in (moved, mean, log_std)), mask)
    np.testing.assert_array_equal(got, again)
    # A density: it integrates to 1 over (-1, 1) (float64 trapezoid on the float32 values).
    grid = np.linspace(-1 + 1e-6, 1 - 1e-6, 400_001)
    a1 = jnp.asarray(grid[:, None], jnp.float32)
    dens = np.exp(
        np.asarray(op.tanh_gaussian_logp(a1, jnp.array([0.7]), jnp.array([-0.3]), np.array([True])))
    )
    assert np.trapezoid(dens.astype(np.float64), grid) == pytest.approx(1.0, abs=2e-3)


def test_log_probabilities_stay_finite_where_tanh_saturates_to_exactly_one():
    mask = np.array([True, True])
    mean, log_std = jnp.array([[50.0, -50.0]]), jnp.array([[-1.0, -1.0]])
    edge = jnp.array([[1.0, -1.0]])
    assert np.isfinite(float(op.tanh_gaussian_logp(edge, mean, log_std, mask)[0]))
    # Without the clip the same formula is not finite: the clip, not luck, keeps it finite.
    raw = op._gauss_logp(jnp.arctanh(edge), mean, log_std, mask) - jnp.sum(jnp.log(1.0 - edge**2), -1)
    assert not np.isfinite(float(raw[0]))
    noise = jax.random.normal(jax.random.key(0), (1, 2))
    action, logp = op.sample_action(mean, log_std, noise, mask, squash=True)
    assert np.array_equal(np.abs(np.asarray(action)), np.ones((1, 2)))  # tanh(+-50) is +-1 in float32
    assert np.isfinite(float(logp[0]))
    grads = jax.grad(lambda m, s: op.sample_action(m, s, noise, mask, True)[1].sum(), argnums=(0, 1))(
        mean, log_std
    )
    assert all(np.isfinite(np.asarray(g)).all() for g in grads)


def test_sampled_log_probability_is_the_density_of_the_sampled_action():
    rng = np.random.default_rng(1)
    mean, log_std = jnp.asarray(rng.normal(size=(32, 3)), jnp.float32), jnp.full((32, 3), -0.7)
    noise, mask = jnp.asarray(rng.normal(size=(32, 3)), jnp.float32), np.array([True, False, True])
    a, logp = op.sample_action(mean, log_std, noise, mask, squash=True)
    assert np.all(np.asarray(a)[:, 1] == 0.0)  # padding stays 0
    np.testing.assert_allclose(logp, op.tanh_gaussian_logp(a, mean, log_std, mask), rtol=1e-4, atol=1e-3)
    a_plain, logp_plain = op.sample_action(mean, log_std, noise, mask, squash=False)
    u = mean + jnp.exp(log_std) * noise
    np.testing.assert_allclose(a_plain, jnp.where(mask, jnp.clip(u, -1, 1), 0.0))
    np.testing.assert_allclose(logp_plain, op._gauss_logp(u, mean, log_std, mask), rtol=1e-6)


# --------------------------------------------------------------------------------------------------
# Critics, targets, the Gumbel-softmax


def test_target_networks_soft_and_hard_updates():
    target, online = {"w": jnp.zeros(3)}, {"w": jnp.ones(3)}
    soft = MASACConfig(tau=0.1)
    np.testing.assert_allclose(op.update_target(target, online, 1, soft)["w"], 0.1)
    np.testing.assert_array_equal(op.update_target(target, online, 1, soft, fire=False)["w"], 0.0)
    hard = MASACConfig(target_update="hard", hard_update_every=3)

    def body(t, step):  # the step counter is traced, as in the learners' scans
        t = op.update_target(t, {"w": jnp.ones(3) * step}, step, hard)
        return t, t["w"][0]

    _, seen = jax.lax.scan(body, target, jnp.arange(1, 8))
    assert np.asarray(seen).tolist() == [0, 0, 3, 3, 3, 6, 6]


def test_td_target_bootstraps_through_time_limits_and_reduce_q():
    r, nv = jnp.array([1.0, 1.0]), jnp.array([2.0, 2.0])
    np.testing.assert_allclose(op.td_target(r, jnp.array([False, True]), 0.5, nv), [2.0, 1.0])
    q = jnp.array([[1.0, 5.0], [3.0, 2.0]])
    assert op.reduce_q(q, True).tolist() == [1.0, 2.0] and op.reduce_q(q, False).tolist() == [1.0, 5.0]


def test_joint_action_rows_and_the_others_choices():
    own, others = jnp.full((2, 3, 1), 1.0), jnp.arange(6.0).reshape(2, 3, 1)
    rows = op.joint_rows(own, others)  # [B, N rows, N]
    assert rows.shape == (2, 3, 3)
    np.testing.assert_array_equal(rows[1], [[1, 4, 5], [3, 1, 5], [3, 4, 1]])
    np.testing.assert_array_equal(op.shared_rows(others)[1], [[3, 4, 5]] * 3)
    oh = jax.nn.one_hot(jnp.array([[0, 2, 1]]), 3)
    rows = op.others_onehot(oh).reshape(1, 3, 3, 3)
    for i in range(3):
        assert float(rows[0, i, i].sum()) == 0.0  # own choice hidden (it selects the head instead)
        for j in set(range(3)) - {i}:
            np.testing.assert_array_equal(rows[0, i, j], oh[0, j])


def test_gumbel_softmax_is_hard_forward_never_masked_and_has_the_relaxed_gradient():
    logits = op.masked_logits(jnp.array([[0.3, -0.2, 1.0, 0.5]] * 200), jnp.array([True, False, True, True]))
    key = jax.random.key(0)
    y = op.gumbel_softmax_st(key, logits, 0.7)
    assert np.all(np.asarray(y).sum(-1) == 1.0) and np.all(np.asarray(y)[:, 1] == 0.0)
    w = jnp.arange(4.0)
    g = jax.grad(lambda z: jnp.sum(op.gumbel_softmax_st(key, z, 0.7) * w))(logits)
    soft = lambda z: jax.nn.softmax((z + jax.random.gumbel(key, z.shape)) / 0.7, axis=-1)
    np.testing.assert_allclose(g, jax.grad(lambda z: jnp.sum(soft(z) * w))(logits), rtol=1e-5, atol=1e-7)


# --------------------------------------------------------------------------------------------------
# Networks: initialisation, presets, activation and layer norm


class _PreviousMLP(nn.Module):
    """MAPPO's MLP as it was before ``kernel_init`` existed (the reference of byte-identity)."""

    hidden: tuple
    out: int
    out_scale: float

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.tanh(nn.Dense(width, kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


def test_mlp_default_initialisation_is_unchanged_for_mappo():
    x = jnp.ones((2, 7))
    new = MLP((8, 8), 3, out_scale=0.01).init(jax.random.key(3), x)
    old = _PreviousMLP((8, 8), 3, 0.01).init(jax.random.key(3), x)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), new, old))


def test_kernel_init_output_scale_activation_and_layer_norm_switches():
    x = jax.random.normal(jax.random.key(0), (5, 400))
    k = jax.random.key(1)
    p = {
        kind: MLP((300,), 200, "relu", kernel_init=kind).init(k, x)["params"] for kind in ("lecun", "glorot")
    }
    assert float(jnp.std(p["lecun"]["Dense_0"]["kernel"])) == pytest.approx(1 / np.sqrt(400), rel=0.03)
    bound = np.sqrt(6 / (400 + 300))
    glorot = np.asarray(p["glorot"]["Dense_0"]["kernel"])
    assert np.abs(glorot).max() <= bound and np.abs(glorot).max() > 0.99 * bound
    small = MLP((300,), 200, "relu", kernel_init="lecun", out_scale=0.1).init(k, x)["params"]
    np.testing.assert_array_equal(small["Dense_0"]["kernel"], p["lecun"]["Dense_0"]["kernel"])  # hidden same
    ratio = jnp.std(small["Dense_1"]["kernel"]) / jnp.std(p["lecun"]["Dense_1"]["kernel"])
    assert float(ratio) == pytest.approx(0.1, rel=1e-4)
    with pytest.raises(ValueError, match="kernel_init must be one of"):
        kernel_initializer("he", 1.0)
    relu, elu = MLP((32,), 4, "relu", kernel_init="lecun"), MLP((32,), 4, "elu", kernel_init="lecun")
    pr, pe = relu.init(k, x), elu.init(k, x)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), pr, pe))  # same weights
    assert not np.allclose(relu.apply(pr, x), elu.apply(pr, x))  # different function
    ln = MLP((32,), 4, "relu", layer_norm=True, kernel_init="lecun")
    pl = ln.init(k, x)
    assert set(pl["params"]) == {"Dense_0", "LayerNorm_0", "Dense_1"}
    np.testing.assert_array_equal(pl["params"]["Dense_0"]["kernel"], pr["params"]["Dense_0"]["kernel"])
    assert not np.allclose(ln.apply(pl, x), relu.apply(pr, x))


def test_network_presets():
    sizes = lambda cfg: tuple(kw["hidden"] for kw in op.network_kwargs(cfg))
    assert sizes(MASACConfig(network="S")) == ((128, 64), (128, 64))
    assert sizes(MASACConfig(network="M")) == ((256, 256), (256, 256))
    actor, critic = op.network_kwargs(MADDPGConfig(network="L"))
    assert actor["hidden"] == (256, 256, 256) and actor["activation"] == "elu" and actor["layer_norm"]
    assert critic["hidden"] == (512, 512, 256) and critic["activation"] == "relu" and not critic["layer_norm"]
    actor, _ = op.network_kwargs(
        MASACConfig(network="S", actor_hidden=(7,), activation="elu", layer_norm=True)
    )
    assert actor == dict(hidden=(7,), activation="elu", layer_norm=True, kernel_init="lecun")


# --------------------------------------------------------------------------------------------------
# Learner-level switches on fixed inputs: what each changes, and that nothing else changes


def _fake_items(spec, key, b=16):
    """A replay batch of random content; the ``available`` blocks say which tasks are choosable."""
    ks = iter(jax.random.split(key, 12))

    def packed():
        obs = jax.random.normal(next(ks), (b, spec.n, spec.o_size))
        avail = jax.random.bernoulli(next(ks), 0.5, (b, spec.n, spec.avail.stop - spec.avail.start))
        obs = obs.at[..., spec.avail].set(avail.astype(jnp.float32))
        return {"obs": obs, "shared": jax.random.normal(next(ks), (b, spec.g_shared))}

    now, nxt = packed(), packed()
    cmd, choice = spec.random_action(now["obs"], next(ks))
    return dict(now=now, cmd=cmd, choice=choice, reward=jax.random.normal(next(ks), (b, spec.n)),
                cost=jnp.abs(jax.random.normal(next(ks), (b, spec.n))), next=nxt,
                done=jax.random.bernoulli(next(ks), 0.3, (b,)), truncated=jnp.zeros((b,), bool))  # fmt: skip


_STATES = {}


def _state(learner, parts, env):
    """(state, fake items, batch) of a learner, computed once per environment and state layout: the
    switch tests compare configurations at one and the same state (jitted: far cheaper than eager)."""
    shape = jax.eval_shape(learner.init, jax.random.key(0))
    key = (id(env), jax.tree.structure(shape), tuple(x.shape for x in jax.tree.leaves(shape)))
    if key not in _STATES:
        spec = parts["spec"]
        state = jax.jit(learner.init)(jax.random.key(0))
        items = jax.jit(lambda k: _fake_items(spec, k))(jax.random.key(1))
        batch = jax.jit(lambda s, i: op.prepare_batch(spec, parts["prep"], s, i))(state, items)
        _STATES[key] = (state, items, batch)
    return _STATES[key]


def _masac(env, **kw):
    learner, parts = build_masac(MASACConfig(**SMALL, **kw), env)
    state, _, batch = _state(learner, parts, env)
    return learner, parts, state, batch


def test_soft_q_switch_removes_exactly_the_entropy_terms_from_the_target(env_learned):
    _, on, state, b = _masac(env_learned, soft_q=True, **TA)
    _, off, _, _ = _masac(env_learned, soft_q=False, **TA)
    key = jax.random.key(7)
    (y_on, yc_on), (y_off, yc_off) = on["targets"](state, b, key), off["targets"](state, b, key)
    _, logp2, logp_c2, probs2, _ = on["draw"](state.actor.params, b["next_obs"], b["next_raw_obs"], key)
    alpha = jnp.exp(state.temperature.params["log_alpha"])
    alpha_c = jnp.exp(state.temperature.params["log_alpha_coord"])
    entropy_terms = -alpha * logp2 - jnp.sum(probs2 * alpha_c[:, None] * logp_c2, axis=-1)
    np.testing.assert_allclose(y_on - y_off, 0.99 * (1 - b["done"]) * entropy_terms, rtol=1e-4, atol=1e-5)
    assert float(jnp.max(jnp.abs(y_on - y_off))) > 1e-3  # the test would see a missing term
    np.testing.assert_array_equal(yc_on, yc_off)  # the cost critic's target has no entropy term
    temps = (alpha, alpha_c)
    a_on = on["actor_loss"](state.actor.params, state.critic.params, temps, b, key)[0]
    a_off = off["actor_loss"](state.actor.params, state.critic.params, temps, b, key)[0]
    assert float(a_on) == float(a_off)  # the policy stays entropy-regularised either way


def test_clipped_double_q_switch_takes_the_smaller_target(env_learned):
    learner_on, on, state, b = _masac(env_learned, clipped_double_q=True, **TA)
    learner_off, off, _, _ = _masac(env_learned, clipped_double_q=False, **TA)
    key = jax.random.key(3)
    # Next states where every arm can only take "nothing": the expectation over the coordinator's
    # choices is then a single term, and the smaller critic of the target is the smaller target. (With
    # several allowed choices the minimum is taken per choice, inside the expectation.)
    b = dict(b, next_raw_obs=b["next_raw_obs"].at[..., on["spec"].avail].set(0.0))
    y_on, yc_on = on["targets"](state, b, key)

    def single(order):  # the one-critic learner holding critic `order` of the twin pair
        q = jax.tree.map(lambda x: x[order : order + 1], state.target["critic"]["q"])
        return state.replace(target={"critic": {**state.target["critic"], "q": q}})

    (y_first, yc_first), (y_second, _) = off["targets"](single(0), b, key), off["targets"](single(1), b, key)
    np.testing.assert_allclose(y_on, jnp.minimum(y_first, y_second), rtol=1e-6, atol=1e-6)
    assert float(jnp.mean(jnp.abs(y_first - y_second))) > 1e-4  # the two critics disagree
    np.testing.assert_array_equal(yc_on, yc_first)
    sizes = {
        flag: {x.shape[0] for x in jax.tree.leaves(jax.eval_shape(learner.init, key).critic.params["q"])}
        for flag, learner in ((True, learner_on), (False, learner_off))
    }
    assert sizes == {True: {2}, False: {1}}


def test_tanh_squash_switch_changes_the_action_map_and_the_jacobian_only(env_learned):
    learner_on, on, state, b = _masac(env_learned, tanh_squash=True, **TA)
    learner_off, off, _, _ = _masac(env_learned, tanh_squash=False, **TA)
    key = jax.random.key(5)
    d_on, d_off = (
        on["dist"](state.actor.params, b["obs"], b["raw_obs"]),
        off["dist"](state.actor.params, b["obs"], b["raw_obs"]),
    )
    assert all(bool(jnp.array_equal(x, y)) for x, y in zip(d_on, d_off, strict=True))
    a_on, lp_on, *_ = on["draw"](state.actor.params, b["obs"], b["raw_obs"], key)
    a_off, lp_off, *_ = off["draw"](state.actor.params, b["obs"], b["raw_obs"], key)
    mask = np.asarray(on["spec"].act_mask)
    jac = jnp.sum(jnp.where(mask, jnp.log(1 - jnp.clip(a_on, -1 + 1e-6, 1 - 1e-6) ** 2), 0.0), axis=-1)
    np.testing.assert_allclose(lp_on, lp_off - jac, rtol=1e-4, atol=1e-3)
    a_on, a_off = np.asarray(a_on)[:, mask], np.asarray(a_off)[:, mask]
    inside = np.abs(a_off) < 1.0  # there the unsquashed action is the Gaussian sample u itself
    assert inside.mean() > 0.5 and (~inside).any()
    np.testing.assert_allclose(a_on[inside], np.tanh(a_off[inside]), rtol=1e-6, atol=1e-7)
    assert np.all(np.sign(a_on[~inside]) == a_off[~inside]) and np.all(
        np.abs(a_on[~inside]) >= np.tanh(1.0) - 1e-6
    )
    es = SimpleNamespace(obs=b["raw_obs"], global_state=jnp.zeros(b["gs"].shape))
    obs_n = on["prep"](state.obs_stats, state.gs_stats, es.obs, es.global_state)[0]
    mean = on["dist"](state.actor.params, obs_n, es.obs)[0]
    cmd_on = learner_on.policy(state, es, key, True).commands
    cmd_off = learner_off.policy(state, es, key, True).commands
    np.testing.assert_allclose(cmd_on, jnp.where(mask, jnp.tanh(mean), 0.0), rtol=1e-6)
    np.testing.assert_allclose(cmd_off, jnp.where(mask, jnp.clip(mean, -1, 1), 0.0), rtol=1e-6)


def test_topology_switch_masks_inputs_adds_the_cost_critic_and_enters_the_policy_linearly(env_learned):
    _, with_t, state, b = _masac(env_learned, **TA)
    learner0, without = build_masac(MASACConfig(**SMALL, **(TA | {"topology": False})), env_learned)
    state0 = jax.eval_shape(learner0.init, jax.random.key(0))
    assert "cost" in state.critic.params and "cost" not in state0.critic.params
    spec = with_t["spec"]
    env = env_learned
    obs_topo = jnp.asarray(env.obs_layout.mask(TOPOLOGY_OBS))
    g_topo = jnp.asarray(np.concatenate([env.global_layout.mask(TOPOLOGY_GLOBAL), np.asarray(obs_topo)]))
    obs, gs = (
        jax.random.normal(jax.random.key(0), (3, spec.n, spec.o_size)),
        jnp.ones((3, spec.n, spec.g_size)),
    )
    for parts, keeps in ((with_t, True), (without, False)):
        o1, g1 = parts["prep"](state.obs_stats, state.gs_stats, obs, gs)
        o2, g2 = parts["prep"](state.obs_stats, state.gs_stats, obs * ~obs_topo, gs * ~g_topo)
        assert bool(jnp.array_equal(o1, o2)) is not keeps and bool(jnp.array_equal(g1, g2)) is not keeps
    assert set(OBS_BLOCKS) > set(TOPOLOGY_OBS) and set(GLOBAL_BLOCKS) > set(TOPOLOGY_GLOBAL)
    key, temps = jax.random.key(2), (jnp.full((spec.n,), 0.1), jnp.full((spec.n,), 0.05))
    loss = {
        coef: build_masac(MASACConfig(**SMALL, **TA, topo_coef=coef), env)[1]["actor_loss"](
            state.actor.params, state.critic.params, temps, b, key
        )[0]
        for coef in (0.0, 0.5, 1.0)
    }
    slope = float(loss[1.0] - loss[0.0])
    assert abs(slope) > 1e-4 and float(loss[0.5] - loss[0.0]) == pytest.approx(slope / 2, rel=1e-3, abs=1e-6)
    y, y_c = with_t["targets"](state, b, key)
    _, y0_c = without["targets"](state, b, key)  # (the cost critic's parameters are simply unused)
    assert float(jnp.max(jnp.abs(y_c))) > 0 and float(jnp.max(jnp.abs(y0_c))) == 0.0


def test_padded_commands_are_masked_out_of_actions_and_log_probabilities(env_learned):
    """A shorter arm's padding commands (``env.action_mask`` False) are 0 in every action and add
    nothing to log-probabilities (so nothing to entropies); the target entropy counts active ones."""
    learner, parts, state, b = _masac(env_learned, **TA)
    spec = parts["spec"]
    spec.act_mask = jnp.array([[True, True], [True, False]])  # pretend arm 1 has one command
    key = jax.random.key(4)
    mean, log_std, _ = parts["dist"](state.actor.params, b["obs"], b["raw_obs"])
    cmd, logp, *_ = parts["draw"](state.actor.params, b["obs"], b["raw_obs"], key)
    assert np.all(np.asarray(cmd)[:, 1, 1] == 0.0) and np.all(np.asarray(cmd)[:, 1, 0] != 0.0)
    one = op.tanh_gaussian_logp(cmd[:, 1, :1], mean[:, 1, :1], log_std[:, 1, :1], np.array([True]))
    np.testing.assert_allclose(logp[:, 1], one, rtol=1e-4, atol=1e-3)  # the padded entry adds nothing
    es = SimpleNamespace(obs=b["raw_obs"], global_state=jnp.zeros(b["gs"].shape))
    assert np.all(np.asarray(learner.policy(state, es, key, True).commands)[:, 1, 1] == 0.0)
    assert np.all(np.asarray(spec.random_action(b["raw_obs"], key)[0])[:, 1, 1] == 0.0)
    maddpg, mparts = build_maddpg(MADDPGConfig(**SMALL, **TA), env_learned)
    mparts["spec"].act_mask = spec.act_mask
    mstate = jax.eval_shape(maddpg.init, key)
    mstate = jax.tree.map(lambda x: jnp.full(x.shape, 0.3, x.dtype), mstate)  # any parameters
    assert np.all(
        np.asarray(mparts["forward"](mstate.actor.params, b["obs"], b["raw_obs"])[0])[:, 1, 1] == 0.0
    )
    _, scaled = build_masac(MASACConfig(**SMALL, **TA, target_entropy_scale=0.5), env_learned)
    np.testing.assert_allclose(scaled["target_entropy"], -0.5 * np.asarray(env_learned.action_mask).sum(-1))


def test_hierarchy_choices_follow_the_available_block(env_learned):
    learner, parts, state, b = _masac(env_learned, **TA)
    spec = parts["spec"]
    assert spec.k == env_learned.num_tasks + 1 and spec.critic_in == spec.g_size + spec.n * (spec.c + spec.k)
    allowed, avail = spec.allowed(b["raw_obs"]), np.asarray(b["raw_obs"][..., spec.avail] > 0.5)
    assert avail.any(-1).any() and not avail.any(-1).all()  # states with and without a task in reach
    np.testing.assert_array_equal(allowed[..., 1:], avail)
    np.testing.assert_array_equal(allowed[..., 0], ~avail.any(-1))  # "nothing" only where no task is
    may_decline = op.Spec(MASACConfig(**SMALL, **TA, coord_may_decline=True), env_learned)
    assert bool(may_decline.allowed(b["raw_obs"])[..., 0].all())
    _, _, logp_c, probs, choice = parts["draw"](state.actor.params, b["obs"], b["raw_obs"], jax.random.key(1))
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)
    assert float(jnp.max(jnp.where(allowed, 0.0, probs))) == 0.0
    assert bool(jnp.take_along_axis(allowed, choice[..., None], -1).all())
    _, r_choice = spec.random_action(jnp.tile(b["raw_obs"], (20, 1, 1)), jax.random.key(2))
    assert bool(jnp.take_along_axis(jnp.tile(allowed, (20, 1, 1)), r_choice[..., None], -1).all())
    es = SimpleNamespace(obs=b["raw_obs"], global_state=jnp.zeros(b["gs"].shape))
    action, extras = learner.act(state, es, jax.random.key(3))
    np.testing.assert_array_equal(action.assign, extras["choice"] - 1)
    assert bool(jnp.take_along_axis(allowed, extras["choice"][..., None], -1).all())


def _maddpg(env, **kw):
    learner, parts = build_maddpg(MADDPGConfig(**SMALL, **kw), env)
    state, items, batch = _state(learner, parts, env)
    return learner, parts, state, batch, items


def test_target_smoothing_switch_and_symmetric_clipped_exploration(env_learned):
    learner, on, state, b, items = _maddpg(env_learned, target_smoothing=True, target_noise=0.0, **TA)
    _, off, _, _, _ = _maddpg(env_learned, target_smoothing=False, **TA)
    _, noisy, _, _, _ = _maddpg(env_learned, target_smoothing=True, target_noise=0.3, **TA)
    key = jax.random.key(4)
    y_zero, y_off, y_noisy = (p["targets"](state, b, key)[0] for p in (on, off, noisy))
    np.testing.assert_array_equal(y_zero, y_off)  # zero noise: smoothing changes nothing else
    assert float(jnp.max(jnp.abs(y_noisy - y_off))) > 1e-4
    # Exploration: N(0, sigma) around the actor's action, clipped to [-1, 1], padding 0, after warm-up.
    spec = on["spec"]
    obs = jnp.tile(items["now"]["obs"][:1], (4000, 1, 1))
    es = SimpleNamespace(
        obs=obs, global_state=spec.unpack({"obs": obs, "shared": jnp.zeros((4000, spec.g_shared))})[1]
    )
    warm = learner.act(state, es, jax.random.key(5))[0].commands  # replay empty: uniform warm-up
    full = state.replay.ordinary.replace(size=jnp.asarray(state.replay.ordinary.capacity, jnp.int32))
    learned_state = state.replace(replay=state.replay.replace(ordinary=full))  # past warm-up
    cmd = learner.act(learned_state, es, jax.random.key(6))[0].commands
    mu = learner.policy(learned_state, es, jax.random.key(7), True).commands
    mask = np.asarray(spec.act_mask, bool)
    for sample, center, std in ((cmd, mu, 0.1), (warm, 0.0 * mu, 1 / np.sqrt(3))):
        dev = np.asarray(sample - center)[:, mask]
        inside = np.abs(np.asarray(center)[:, mask]) < 0.5  # away from the clip
        assert np.abs(np.asarray(sample)).max() <= 1.0 and np.all(np.asarray(sample)[:, ~mask] == 0.0)
        assert abs(dev[inside].mean()) < 0.02 and dev[inside].std() == pytest.approx(std, rel=0.1)
        assert (dev[inside] < 0).mean() == pytest.approx(0.5, abs=0.05)


def test_policy_delay_updates_the_actor_only_every_kth_step(env_learned):
    learner, parts, state, _, items = _maddpg(env_learned, policy_delay=3, **TA)
    replay = rp.add_replay(state.replay, items, jnp.zeros((16,), bool))
    state = state.replace(replay=replay)
    step = jax.jit(parts["sgd_step"])
    same = lambda a, b: jax.tree.all(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b))
    changed = []
    for i in range(6):
        new, _ = step(state, jax.random.key(i))
        changed.append(
            tuple(not same(getattr(new, f), getattr(state, f)) for f in ("actor", "critic", "target"))
        )
        state = new
    actor, critic, target = zip(*changed, strict=True)
    assert list(actor) == [False, False, True, False, False, True] and all(critic)
    assert list(target) == list(actor)  # TD3: soft target updates ride on the actor's steps
    assert int(state.actor_updates) == 2 and int(state.grad_steps) == 6


def test_output_regularisation_adds_its_penalty_and_reaches_a_saturated_actor(env_learned):
    """MADDPG's ``output_reg`` adds exactly ``output_reg`` x (mean square of the active pre-tanh
    commands + mean square of the allowed coordinator logits) to the actor loss and changes nothing
    else; on a saturated actor (tanh exactly +-1: the critic's gradient cannot pass) it is the only
    gradient that reaches the command layers."""
    _, off, state, b, _ = _maddpg(env_learned, output_reg=0.0, **TA)
    _, on, _, _, _ = _maddpg(env_learned, output_reg=0.1, **TA)
    key, critic = jax.random.key(8), state.critic.params
    big = lambda x: x * 1e4  # the commands' output layer, scaled: every |pre-tanh| far above 9
    out_layer = f"Dense_{len(SMALL['actor_hidden'])}"
    types = state.actor.params["types"]
    saturated = {**state.actor.params, "types": {"params": {**types["params"],
                 out_layer: jax.tree.map(big, types["params"][out_layer])}}}  # fmt: skip

    @jax.jit
    def probe(p):
        loss = lambda parts, q: parts["actor_loss"](q, critic, b, key)[0]
        grads = [jax.grad(loss, argnums=1)(parts, p)["types"] for parts in (off, on)]
        return loss(off, p), loss(on, p), off["forward"](p, b["obs"], b["raw_obs"]), grads

    l_off, l_on, (cmd, logits, allowed, pre), _ = probe(state.actor.params)
    mask = np.broadcast_to(np.asarray(off["spec"].act_mask), pre.shape)
    penalty = np.mean(np.asarray(pre)[mask] ** 2) + np.mean(np.asarray(logits)[np.asarray(allowed)] ** 2)
    assert float(l_on - l_off) == pytest.approx(0.1 * penalty, rel=1e-4) and penalty > 1e-3
    np.testing.assert_array_equal(on["targets"](state, b, key)[0], off["targets"](state, b, key)[0])
    _, _, (cmd, _, _, pre), (g_off, g_on) = probe(saturated)
    assert np.all(np.abs(np.asarray(cmd)[:, mask[0]]) == 1.0)
    assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(g_off))  # nothing passes tanh
    g_bias = np.asarray(g_on["params"][out_layer]["bias"])  # [types, C]: d penalty / d bias ~ pre
    assert np.abs(g_bias).max() > 0


# --------------------------------------------------------------------------------------------------
# Storage, configuration, command line, trainer dispatch


def test_packed_storage_rebuilds_the_global_state(env_greedy):
    spec = op.Spec(MASACConfig(), env_greedy)
    obs = jax.random.normal(jax.random.key(0), (5, spec.n, spec.o_size))
    shared = jax.random.normal(jax.random.key(1), (5, spec.g_shared))
    gs = jnp.concatenate([jnp.broadcast_to(shared[:, None], (5, spec.n, spec.g_shared)), obs], -1)
    packed = spec.pack(obs, gs)
    assert set(packed) == {"obs", "shared"}  # noise-free: the global state's own part is the observation
    np.testing.assert_array_equal(spec.unpack(packed)[1], gs)
    spec.noisy_obs = True  # with observation noise the clean own part is kept apart
    noisy_obs = obs + 0.1
    packed = spec.pack(noisy_obs, gs)
    rebuilt_obs, rebuilt_gs = spec.unpack(packed)
    np.testing.assert_array_equal(rebuilt_obs, noisy_obs)
    np.testing.assert_array_equal(rebuilt_gs, gs)


@pytest.mark.parametrize("cls", [MASACConfig, MADDPGConfig])
def test_replay_action_switch_stores_the_commanded_or_the_executed_commands(env_greedy, cls):
    """``replay_action``: a transition stores the actors' commands, or the environment's
    ``info["executed_action"]`` (here arm 0 held: 0); nothing else in the transition changes."""
    spec, b = op.Spec(cls(), env_greedy), 3
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    obs = jax.random.normal(k1, (b, spec.n, spec.o_size))
    shared = jax.random.normal(k2, (b, spec.g_shared))
    gs = jnp.concatenate([jnp.broadcast_to(shared[:, None], (b, spec.n, spec.g_shared)), obs], -1)
    cmd, choice = spec.random_action(obs, k3)
    executed = cmd.at[:, 0].set(0.0)
    per_arm, per_env, no = jnp.full((b, spec.n), 0.1), jnp.full((b,), 0.2), jnp.zeros((b,), bool)
    metrics = dict(interventions=per_env, collisions=per_env, braid_length=per_env, entangled=per_env)
    now = SimpleNamespace(obs=obs, global_state=gs, done=no, truncated=no, metrics=metrics)
    terms = dict(linking=per_arm, writhe=per_arm, collision=per_arm, braid=per_env)
    info = dict(reward_terms=terms, final_obs=obs + 1, final_global_state=gs + 1, executed_action=executed)
    nxt = SimpleNamespace(reward=per_arm, team_reward=per_env, done=no, truncated=no, metrics=metrics,
                          info=info)  # fmt: skip
    rows = {}
    for mode in ("commanded", "executed"):
        record = op.make_record(spec, cls(replay_action=mode))
        rows[mode] = jax.device_get(record(None, now, None, dict(cmd=cmd, choice=choice), nxt))
    np.testing.assert_array_equal(rows["commanded"]["cmd"], cmd)
    np.testing.assert_array_equal(rows["executed"]["cmd"], executed)
    assert np.abs(np.asarray(cmd[:, 0])).max() > 0  # the two differ, so the check above can fail
    rest = lambda r: {k: v for k, v in r.items() if k != "cmd"}
    jax.tree.map(np.testing.assert_array_equal, rest(rows["commanded"]), rest(rows["executed"]))
    with pytest.raises(ValueError, match="replay_action"):
        cls(replay_action="shielded")


@pytest.mark.parametrize("algo", ["masac", "maddpg", "ta_masac", "ta_maddpg"])
def test_presets_parse_and_round_trip(algo):
    cls = MASACConfig if "masac" in algo else MADDPGConfig
    cfg, resume = parse(["--algo", algo, "--learner.gradient-steps", "7", "--learner.critical-rule", "cost",
                         "braid", "--learner.actor-hidden", "32", "16"])  # fmt: skip
    assert resume is None and type(cfg.learner) is cls
    assert cfg.learner.gradient_steps == 7 and cfg.learner.critical_rule == ("cost", "braid")
    assert cfg.learner.actor_hidden == (32, 16)
    ta = algo.startswith("ta_")
    assert (cfg.learner.topology, cfg.learner.dual_pool, cfg.learner.hierarchy) == (ta, ta, ta)
    assert cfg.safety == ("active" if ta else "monitor")
    layer = {"replacement": "stop", "repredict": True} if algo == "ta_masac" else {}  # config.preset says why
    assert tc.env_overrides(cfg)["safety"] == {"mode": cfg.safety, **layer}
    assert tc.preset(algo, gpu=True).safety_options == tc.preset(algo, gpu=False).safety_options
    assert tc.env_overrides(cfg)["coordinator"] == ("learned" if ta else "greedy")
    assert tc.from_dict(json.loads(json.dumps(tc.to_dict(cfg)))) == cfg
    gpu = tc.preset(algo, gpu=True)
    assert gpu.learner.network == "M" and gpu.num_envs * gpu.rollout_steps <= gpu.learner.buffer_capacity
    assert gpu.checkpoint_every == 10 and tc.preset(algo, gpu=False).checkpoint_every == 1  # replay-sized
    for size in (gpu, tc.preset(algo, gpu=False)):  # the measured values (config.preset says where)
        lc = size.learner
        assert (lc.gamma, lc.tau, lc.actor_lr, lc.critic_lr) == (0.95, 0.02, 3e-4, 3e-4)
        assert lc.init_alpha == 0.01 if cls is MASACConfig else lc.exploration_noise == 0.5


def test_learner_fields_follow_the_algorithm_and_bad_values_fail():
    cfg, _ = parse(["--algo", "maddpg", "--learner.policy-delay", "3", "--learner.no-clipped-double-q",
                    "--learner.target-update", "hard"])  # fmt: skip
    assert cfg.learner.policy_delay == 3 and not cfg.learner.clipped_double_q
    assert cfg.learner.target_update == "hard"
    cfg, _ = parse(["--algo", "masac", "--learner.no-soft-q", "--learner.no-tanh-squash"])
    assert not cfg.learner.soft_q and not cfg.learner.tanh_squash
    for algo, flag in (("masac", "--learner.policy-delay"), ("maddpg", "--learner.soft-q"),
                       ("masac", "--learner.clip-eps"), ("mappo", "--learner.gradient-steps")):  # fmt: skip
        with pytest.raises(SystemExit):
            parse(["--algo", algo, flag, "2"])
    base = tc.preset("masac", gpu=False)
    with pytest.raises(ValueError, match="takes a MASACConfig learner config, got MAPPOConfig"):
        tc.validate(dataclasses.replace(base, learner=MAPPOConfig()))
    with pytest.raises(ValueError, match="smaller than one update's transitions"):
        tc.validate(dataclasses.replace(base, learner=dataclasses.replace(base.learner, buffer_capacity=100)))
    with pytest.raises(ValueError, match="learning would never start"):
        tc.validate(
            dataclasses.replace(base, learner=dataclasses.replace(base.learner, learning_starts=10**6))
        )
    bad = [dict(gamma=1.0), dict(pool_mix=1.5), dict(network="XL"), dict(kernel_init="he"),
           dict(critical_rule=("cost", "fear")), dict(batch_size=0), dict(target_update="sometimes"),
           dict(dual_pool=True, critical_rule=())]  # fmt: skip
    for kw in bad:
        with pytest.raises(ValueError):
            MASACConfig(**kw)
    with pytest.raises(ValueError, match="policy_delay"):
        MADDPGConfig(policy_delay=0)
    assert "masac" in tc.ALGORITHMS and "masac" not in tc.PLANNED


def test_trainer_builds_the_learner_of_the_algorithm(env_greedy, env_learned):
    for algo, env in (("masac", env_greedy), ("ta_maddpg", env_learned)):
        base = tc.preset(algo, gpu=False)
        cfg = dataclasses.replace(base, learner=dataclasses.replace(base.learner, **SMALL))
        shape = jax.eval_shape(make_learner(cfg, env).init, jax.random.key(0))
        assert isinstance(shape, op.OffPolicyState)
        assert (shape.temperature is not None) == (algo == "masac")
        assert ("actor" in shape.target) == (algo == "ta_maddpg")
        assert (shape.replay.critical is not None) == algo.startswith("ta_")
    with pytest.raises(ValueError, match="hierarchy=True needs the environment's coordinator 'learned'"):
        build_masac(MASACConfig(**SMALL, hierarchy=True), env_greedy)
    with pytest.raises(ValueError, match="nothing would assign"):
        build_maddpg(MADDPGConfig(**SMALL), env_learned)


# --------------------------------------------------------------------------------------------------
# End to end: the shared loop and evaluation drive every algorithm


def combine(learners: list[Learner]) -> Learner:
    """One learner over an environment batch split into equal consecutive groups, group g driven by
    ``learners[g]``: several learners share one compiled environment step (a test device only)."""
    g = len(learners)

    def parts(tree):
        size = jax.tree.leaves(tree)[0].shape[0] // g
        return [jax.tree.map(lambda x, i=i: x[i * size : (i + 1) * size], tree) for i in range(g)]

    cat = lambda xs: jax.tree.map(lambda *x: jnp.concatenate(x), *xs)
    keys = lambda k: jax.random.split(k, g)

    def act(state, es, key):
        out = [lr.act(s, e, k) for lr, s, e, k in zip(learners, state, parts(es), keys(key), strict=True)]
        return cat([a for a, _ in out]), tuple(x for _, x in out)

    def record(state, es, action, extras, nxt):
        z = zip(learners, state, parts(es), parts(action), extras, parts(nxt), strict=True)
        return tuple(lr.record(s, e, a, x, n) for lr, s, e, a, x, n in z)

    def update(state, traj, last, key):
        new, metrics = [], {}
        for i, (lr, s, t, e, k) in enumerate(zip(learners, state, traj, parts(last), keys(key), strict=True)):
            s, m = lr.update(s, t, e, k)
            new.append(s)
            metrics |= {f"g{i}/{name}": v for name, v in m.items()}
        return tuple(new), metrics

    def policy(state, es, key, deterministic=True):
        z = zip(learners, state, parts(es), keys(key), strict=True)
        return cat([lr.policy(s, e, k, deterministic) for lr, s, e, k in z])

    init = lambda key: tuple(lr.init(k) for lr, k in zip(learners, keys(key), strict=True))
    return Learner(init=init, act=act, record=record, update=update, policy=policy)


def random_learner(env) -> Learner:
    """The baseline: ``env.sample_action`` (uniform commands, uniform coordinator choices)."""

    def policy(state, es, key, deterministic=True):
        return jax.vmap(env.sample_action)(jax.random.split(key, es.obs.shape[0]))

    return Learner(init=lambda key: jnp.zeros(()), act=lambda s, es, k: (policy(s, es, k), {}),
                   record=lambda *a: {}, update=lambda s, t, e, k: (s, {}), policy=policy)  # fmt: skip


# Fragile combinations (Furuta et al. 2021; the public JAX MASAC's failure modes), trained end to end
# beside MASAC and MADDPG in the greedy world (fewer SGD steps per update): saturated tanh actions
# (output scale 30: tanh is exactly +-1 in float32), no squashing, no clipped double Q with hard target
# copies, ELU + layer norm, Glorot init, a fixed temperature, and MADDPG without any of TD3's options.
FRAGILE = {
    "masac_saturated_tanh": (MASACConfig, dict(actor_out_scale=30.0, clipped_double_q=False,
                                               target_update="hard", hard_update_every=16, activation="elu",
                                               layer_norm=True)),
    "masac_no_squash": (MASACConfig, dict(tanh_squash=False, soft_q=False, kernel_init="glorot",
                                          autotune=False, init_alpha=0.2)),
    "maddpg_no_td3": (MADDPGConfig, dict(clipped_double_q=False, target_smoothing=False, policy_delay=1,
                                         target_update="hard", hard_update_every=16, layer_norm=True,
                                         activation="elu")),
}  # fmt: skip
FRAGILE_STEPS = 8
MAKERS = {MASACConfig: build_masac, MADDPGConfig: build_maddpg}


def _world_groups(world: str) -> dict:
    """The learners of one world, by name, in their order in the environment batch."""
    if world == "learned":
        ta = TA | {"critical_threshold": TA_CRITICAL}
        return {"ta_masac": MASACConfig(**E2E, **ta), "ta_maddpg": MADDPGConfig(**E2E, **ta)}
    steps = {"gradient_steps": FRAGILE_STEPS}
    fragile = {name: cls(**{**E2E, **kw, **steps}) for name, (cls, kw) in FRAGILE.items()}
    return {"masac": MASACConfig(**E2E), "maddpg": MADDPGConfig(**E2E), **fragile}


_COMPILE = threading.Lock()


def _compiled(lowered):
    """One XLA compile at a time: a compile already keeps both cores of the CPU VM busy (two at once
    took 2.4x as long as one), while training runs beside another world's compile. These runs execute
    for a minute or more: level 1, not the suite's 0 (:mod:`.compile_levels`)."""
    with _COMPILE:
        return lowered.compile(compiler_options=EXECUTION_BOUND)


def run_world(world: str, env) -> dict:
    """Train every learner of ``world`` beside a random policy (one environment batch, :func:`combine`)
    through ``make_train``, then evaluate every group with :func:`make_evaluate` (deterministic
    policies; the random one samples). Per group: study metrics, training metrics per update, the final
    learner state and its config."""
    groups = _world_groups(world)
    names = [*groups, f"random_{world}"]
    comp = combine([MAKERS[type(c)](c, env)[0] for c in groups.values()] + [random_learner(env)])
    loop = make_train(env, comp, E2E_ENVS * len(names), E2E_ROLLOUT)
    key = jax.random.key(0)
    train = _compiled(jax.jit(lambda k: loop.train(k, E2E_UPDATES)).lower(key))
    runner, metrics = jax.block_until_ready(train(key))
    evaluate = _compiled(
        jax.jit(make_evaluate(env, comp, EVAL_EPISODES * len(names))).lower(runner.learner, key)
    )
    per_episode = jax.tree.map(np.asarray, evaluate(runner.learner, jax.random.key(1)))
    out = {}
    for g, name in enumerate(names):
        part = {k: v[g * EVAL_EPISODES : (g + 1) * EVAL_EPISODES] for k, v in per_episode.items()}
        out[name] = dict(
            eval=study_metrics(episode_table_sums(part), env.num_agents),
            metrics={k.split("/", 1)[1]: np.asarray(v) for k, v in metrics.items() if k.startswith(f"g{g}/")},
            state=runner.learner[g],
            cfg=groups.get(name),
            world=world,
        )
    out[world] = dict(nonfinite=int(np.sum(metrics["nonfinite"])))
    return out


# The two worlds (each one and a half to two minutes of compiling and training) run on two threads,
# one each, started with the first test of this file: XLA compiles and executes outside the GIL, so
# one world's compile (one at a time, :func:`_compiled`), the other's training and tracing, and the
# unit tests overlap on the two cores of the CPU VM.
_WORLDS: dict = {}  # world -> Future of run_world's result


@pytest.fixture(scope="session", autouse=True)
def _start_e2e(request, env_greedy, env_learned):
    if not _WORLDS and any("e2e" in item.fixturenames for item in request.session.items):
        pool = ThreadPoolExecutor(2, thread_name_prefix="e2e")
        _WORLDS.update(learned=pool.submit(run_world, "learned", env_learned),
                       greedy=pool.submit(run_world, "greedy", env_greedy))  # fmt: skip
        pool.shutdown(wait=False)
    yield


@pytest.fixture(scope="session")
def e2e():
    """MASAC, MADDPG and the fragile combinations in the greedy world; TA-MASAC and TA-MADDPG in the
    learned-coordinator world with active safety; each world beside a random policy (:func:`run_world`)."""
    return _WORLDS["learned"].result() | _WORLDS["greedy"].result()  # started by _start_e2e


@pytest.mark.parametrize("algo", ["masac", "maddpg", "ta_masac", "ta_maddpg"])
def test_a_tiny_run_improves_on_a_random_policy(e2e, algo):
    """100 updates of 64 transitions and 32 SGD steps each (6400 transitions): each learner's
    deterministic policy beats the random one by more than 2 return units (the random policy scores
    about -3.1 in the greedy world, -3.8 in the learned one). Trained alone over seeds 0-7 of this
    setting (random policy over 64 episodes), the smallest gaps were 8.1 (MASAC), 10.5 (TA-MASAC), 5.5
    (MADDPG) and 5.9 (TA-MADDPG); without MADDPG's ``output_reg`` its commands saturate at +-1 and
    TA-MADDPG's smallest gap was 0.1 (a seed at the random policy's return, which this margin fails)."""
    got = float(e2e[algo]["eval"]["return"])
    rnd = float(e2e[f"random_{e2e[algo]['world']}"]["eval"]["return"])
    assert got > rnd + 2.0, (algo, got, rnd)
    assert float(e2e[algo]["eval"]["episodes"]) == EVAL_EPISODES


def test_short_runs_stay_finite_under_the_fragile_switch_combinations(e2e):
    for world in ("greedy", "learned"):
        assert e2e[world]["nonfinite"] == 0
    for name in [*FRAGILE, "masac", "maddpg", "ta_masac", "ta_maddpg"]:
        m, state = e2e[name]["metrics"], e2e[name]["state"]
        assert m["learning"][-1] == 1.0, name
        for k, v in m.items():
            assert np.isfinite(v).all(), (name, k)
        for leaf in jax.tree.leaves((state.actor, state.critic, state.target, state.temperature)):
            assert (
                np.isfinite(np.asarray(leaf)).all() if jnp.issubdtype(leaf.dtype, jnp.floating) else True
            ), name
    # The saturated actor's samples are +-1 exactly (tanh in float32) for most commands from its first
    # learning update on, with finite log-probabilities throughout: the clip, not luck, keeps them finite.
    m = e2e["masac_saturated_tanh"]["metrics"]
    assert m["at_bound"][np.argmax(m["learning"] > 0)] > 0.5
    # A fixed temperature stays fixed while an automatic one moves.
    m = e2e["masac_no_squash"]["metrics"]
    np.testing.assert_allclose(m["alpha"][m["learning"] > 0], 0.2, rtol=1e-6)
    assert abs(float(e2e["masac"]["metrics"]["alpha"][-1]) - 0.1) > 1e-3


def test_the_policy_delay_counter_lives_in_the_scan_carry(e2e):
    """After the run, MADDPG's actor was updated on every second gradient step (its delay), counted
    by the learner's own traced counter; MASAC's on every step."""
    for name, delay in (("maddpg", 2), ("ta_maddpg", 2), ("maddpg_no_td3", 1), ("masac", 1), ("ta_masac", 1)):
        s = e2e[name]["state"]
        learning_updates = int(np.sum(e2e[name]["metrics"]["learning"]))
        assert int(s.grad_steps) == learning_updates * e2e[name]["cfg"].gradient_steps > 0
        assert int(s.actor_updates) == int(s.grad_steps) // delay, name


def test_dual_replay_routes_critical_transitions_and_mixes_them_into_every_batch(e2e):
    per_update = E2E_ENVS * E2E_ROLLOUT
    for name in ("ta_masac", "ta_maddpg"):
        r, m = e2e[name]["state"].replay, e2e[name]["metrics"]
        critical = int(round(float(np.sum(m["critical_frac"])) * per_update))  # flagged by the rule
        assert critical > 0, name
        assert int(r.critical.size) == min(critical, r.critical.capacity)  # flagged ones in the critical pool
        assert int(r.ordinary.size) == min(
            E2E_UPDATES * per_update - critical, r.ordinary.capacity
        )  # ... the rest
        # Once the critical pool holds something, every batch takes round(pool_mix x batch) rows of it.
        full = m["critical_size"] > 0
        assert full.sum() > E2E_UPDATES // 2
        np.testing.assert_allclose(m["batch_critical_frac"][full & (m["learning"] > 0)], 32 / 128)
        assert m["cost_mean"].mean() > 0 and abs(m["cost_loss"][-1]) > 0  # the cost critic learns
    assert e2e["masac"]["state"].replay.critical is None


def test_an_offpolicy_learner_state_survives_a_checkpoint(e2e, tmp_path):
    state = e2e["ta_masac"]["state"]
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, state, {"chunk": 0})
        restored, _ = ckpt.restore(1, jax.tree.map(jnp.zeros_like, state))
    same = jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), state, restored)
    assert jax.tree.all(same)
