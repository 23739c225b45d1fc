"""End-to-end training on CPU with a tiny configuration: the run folder, determinism, exact resume,
evaluation, a critic that fits, and the sharded loop against the single-device one."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tamarl_jax.envs.env import make_env
from tamarl_jax.train import buffer
from tamarl_jax.train import config as tc
from tamarl_jax.train.buffer import sample
from tamarl_jax.train.checkpoint import Checkpointer
from tamarl_jax.train.eval import evaluate_run
from tamarl_jax.train.mappo import MAPPOConfig, make_mappo
from tamarl_jax.train.run_dir import read_metrics
from tamarl_jax.train.trainer import train_run

# The two-arm ``tiny`` world (4-link arms): MJX compiles a step in time that grows with link depth, and
# this file compiles training, evaluation and sharded programs.
TINY = tc.TrainConfig(
    algo="ta_mappo",
    scenario="tiny",
    seeds=2,
    num_envs=8,
    rollout_steps=8,
    updates=4,
    updates_per_chunk=2,
    eval_episodes=2,
    safety="active",
    env={"max_steps": "24"},
    progress=False,
    # Four minibatch groups on any device count, so that the sharded run below (4 devices) draws the
    # same minibatches as this one-device run.
    data_shards=4,
    learner=MAPPOConfig(
        topology=True,
        dual_pool=True,
        hierarchy=True,
        epochs=2,
        minibatches=2,
        actor_hidden=(32, 32),
        critic_hidden=(32, 32),
        pool_capacity=256,
        pool_batch=32,
    ),
)
STEPS_PER_CHUNK = TINY.updates_per_chunk * TINY.env_steps_per_update


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("train") / "full"
    summary = train_run(TINY, run_dir=run)
    return run, summary


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory):
    """The same config, killed after its first chunk (at a checkpoint) and resumed."""
    run = tmp_path_factory.mktemp("train") / "resumed"
    assert train_run(TINY, run_dir=run, stop_after=1) is None
    assert [r["step"] for r in read_metrics(run)] == [STEPS_PER_CHUNK]
    return run, train_run(None, resume=run)


@pytest.fixture(scope="module")
def extended_run(tmp_path_factory):
    """Half of TINY's updates run to the end (evaluation included), then extended to all of them."""
    import dataclasses

    run = tmp_path_factory.mktemp("train") / "extended"
    half = dataclasses.replace(TINY, updates=TINY.updates // 2)
    first = train_run(half, run_dir=run)
    return run, first, train_run(None, resume=run, extend_to=TINY.updates)


def _rows(run):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in read_metrics(run)]


def test_run_folder_holds_config_metrics_checkpoints_summary_and_curves(full_run):
    run, summary = full_run
    assert tc.from_dict(json.loads((run / "config.json").read_text())) == TINY
    rows = read_metrics(run)
    assert [r["step"] for r in rows] == [STEPS_PER_CHUNK, 2 * STEPS_PER_CHUNK, 2 * STEPS_PER_CHUNK]
    train, final = rows[:2], rows[2]
    for r in train:
        for k in ("train/return", "train/ent_pct", "train/succ_pct", "learn/value_loss", "learn/cost_loss"):
            assert len(r[k]) == TINY.seeds, k  # one value per seed
        assert all(np.isfinite(r["learn/value_loss"])) and all(np.isfinite(r["learn/policy_loss"]))
        assert r["train/nonfinite"] == [0, 0]
        assert r["time/env_steps_per_s"] > 0
    # The two seeds are different random streams.
    assert train[0]["learn/policy_loss"][0] != train[0]["learn/policy_loss"][1]
    assert set(final) >= {f"eval/{k}" for k in ("ent_pct", "safint_pct", "succ_pct", "idle_pct", "return")}
    assert Checkpointer(run).latest_step() == 2 * STEPS_PER_CHUNK
    assert any((run / "tb").iterdir()) and (run / "curves.png").stat().st_size > 1000
    saved = json.loads((run / "summary.json").read_text())
    for k in ("ent_pct", "safint_pct", "succ_pct", "idle_pct", "return"):
        m = saved["metrics"][k]
        assert len(m["per_seed"]) == TINY.seeds
        assert m["mean"] == pytest.approx(np.mean(m["per_seed"])) and m["std"] == pytest.approx(
            np.std(m["per_seed"])
        )
    assert saved["env_steps_per_seed"] == 2 * STEPS_PER_CHUNK
    assert summary["run_dir"] == str(run)


def test_interrupted_and_resumed_run_equals_the_uninterrupted_one(full_run, resumed_run):
    """Same seed, same numbers; and a resume continues exactly where the run stopped."""
    (full, full_summary), (resumed, resumed_summary) = full_run, resumed_run
    assert _rows(full) == _rows(resumed)
    same = lambda a, b: json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # NaN == NaN here
    assert same(full_summary["metrics"], resumed_summary["metrics"])


def test_an_extended_run_trains_on_as_if_it_had_been_started_longer(full_run, extended_run):
    """``--resume RUN --updates N``: the training curve of the longer run, the first run's evaluation
    kept in the log at its step, the new length saved, and shortening refused."""
    (full, full_summary), (ext, first, ext_summary) = full_run, extended_run
    train_rows = lambda run: [r for r in _rows(run) if not any(k.startswith("eval/") for k in r)]
    assert train_rows(ext) == train_rows(full)
    eval_steps = [r["step"] for r in read_metrics(ext) if "eval/succ_pct" in r]
    assert eval_steps == [STEPS_PER_CHUNK, 2 * STEPS_PER_CHUNK]
    assert first["env_steps_per_seed"] == STEPS_PER_CHUNK
    assert ext_summary["env_steps_per_seed"] == 2 * STEPS_PER_CHUNK
    same = lambda a, b: json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert same(full_summary["metrics"], ext_summary["metrics"])
    assert json.loads((ext / "config.json").read_text())["updates"] == TINY.updates
    with pytest.raises(ValueError, match="runs only grow"):
        train_run(None, resume=ext, extend_to=TINY.updates - 1)
    with pytest.raises(ValueError, match="pass resume"):
        train_run(TINY, extend_to=TINY.updates)


def test_evaluation_of_a_saved_run(full_run):
    run, _ = full_run
    # The training run's episode count: evaluate_run reuses the programs train_run compiled.
    out = evaluate_run(run, episodes=TINY.eval_episodes)
    assert out["checkpoint_step"] == 2 * STEPS_PER_CHUNK
    saved = json.loads((run / f"eval-{out['checkpoint_step']}.json").read_text())
    assert saved["episodes"] == TINY.eval_episodes
    assert len(saved["metrics"]["succ_pct"]["per_seed"]) == TINY.seeds
    with pytest.raises(FileNotFoundError, match="not a run folder"):
        evaluate_run(run / "checkpoints")
    # The trained policy, sampling, in a changed environment: its own file (neither the overrides nor
    # the sampling overwrite the deterministic one), the overrides recorded, the run's config
    # untouched; with the safety layer off nothing is counted as an intervention. The same sampling
    # policy with the layer active was stopped during training: so 0 below means "off".
    assert any(v and v > 0 for r in read_metrics(run) for v in r.get("train/safint_pct", []))
    off = evaluate_run(run, TINY.eval_episodes, deterministic=False, safety="off", env={"max_steps": 16})
    assert off["overrides"] == {"safety": "off", "max_steps": 16} and not off["deterministic"]
    name = f"eval-{off['checkpoint_step']}-max_steps=16-safety=off-stochastic.json"
    saved = json.loads((run / name).read_text())
    assert saved["metrics"]["safint_pct"]["per_seed"] == [0.0] * TINY.seeds
    assert json.loads((run / f"eval-{out['checkpoint_step']}.json").read_text())["deterministic"]
    assert tc.from_dict(json.loads((run / "config.json").read_text())) == TINY


def test_an_untrained_deterministic_coordinator_takes_an_available_task():
    """The learned coordinator may decline ("take none") only where no task is available, unless
    coord_may_decline; with declining allowed, the argmax of near-uniform initial logits declines."""
    import dataclasses

    from tamarl_jax.envs.coordinator import choice_mask

    env = make_env("tiny", coordinator="learned", safety="off", max_steps=24)
    cfg = dataclasses.replace(TINY.learner, topology=False, dual_pool=False)
    es = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 8))
    available = np.asarray(es.obs[..., env.obs_layout.slices()["available"]] > 0.5)
    assert available.any(-1).any(), "the test needs arms with a task in reach at reset"
    for may_decline in (False, True):
        learner = make_mappo(dataclasses.replace(cfg, coord_may_decline=may_decline), env, num_envs=8)
        state = learner.init(jax.random.key(1))
        policy = jax.jit(learner.policy, static_argnames="deterministic")
        action = policy(state, es, jax.random.key(2), deterministic=True)
        assign = np.asarray(action.assign)
        allowed = np.asarray(choice_mask(available, may_decline))
        assert allowed[np.arange(8)[:, None], np.arange(env.num_agents)[None], assign + 1].all()
        if not may_decline:
            assert ((assign >= 0) == available.any(-1)).all()
        else:
            # Declining is one of the choices, and at initialisation the argmax takes it somewhere.
            assert (assign[available.any(-1)] == -1).any()


def test_the_critics_fit_a_fixed_batch_and_the_value_loss_falls(monkeypatch):
    """Repeated updates on one synthetic trajectory whose returns depend on the global state. The pool
    batch is left at its default: as many pool rows per minibatch as the minibatch has cost-critic
    rows (steps x environments x arms), which a spy on the pool's sampler checks."""
    drawn = []

    def spy(pool, key, batch_size):
        drawn.append(batch_size)
        return sample(pool, key, batch_size)

    monkeypatch.setattr(buffer, "sample", spy)
    env = make_env("tiny", safety="active", coordinator="learned", max_steps=24)
    cfg = MAPPOConfig(
        topology=True,
        dual_pool=True,
        hierarchy=True,
        epochs=4,
        minibatches=1,
        critic_lr=1e-3,
        value_clip=100.0,  # old values are 0 here: clipping would pin the predictions near 0
        actor_hidden=(32, 32),
        critic_hidden=(64, 64),
        pool_capacity=64,
    )
    e, t_len, n = 4, 6, env.num_agents
    learner = make_mappo(cfg, env, num_envs=e)
    state = learner.init(jax.random.key(0))
    k = iter(jax.random.split(jax.random.key(1), 8))
    gs = jax.random.normal(next(k), (t_len, e, n, env.global_state_size_padded))
    obs = jax.random.normal(next(k), (t_len, e, n, env.obs_size_padded))
    obs = obs.at[..., env.obs_layout.slices()["available"]].set(0.0)  # no task to choose: choice 0
    z = jnp.zeros((t_len, e, n))
    traj = dict(
        obs=obs,
        gs=gs,
        raw=jax.random.normal(next(k), (t_len, e, n, env.action_size_padded)) * env.action_mask,
        choice=jnp.zeros((t_len, e, n), jnp.int32),
        logp=z - 3.0,
        value_raw=z,
        cost_raw=z,
        value=z,
        next_value=z,
        cost_value=z,
        next_cost_value=z,
        reward=jnp.tanh(gs[..., 0]),
        cost=jax.nn.relu(gs[..., 1]),
        done=jnp.zeros((t_len, e), bool),
        truncated=jnp.ones((t_len, e), bool),
    )
    update = jax.jit(learner.update)
    losses = []
    for i in range(12):
        state, m = update(state, traj, None, jax.random.key(i))
        losses.append((float(m["value_loss"]), float(m["cost_loss"])))
    v, c = np.array(losses).T
    assert v[-1] < 0.5 * v[0] and c[-1] < 0.5 * c[0], losses
    assert int(state.pool.size) > 0  # costs above the threshold reached the critical pool
    assert drawn and set(drawn) == {t_len * e * n}  # one minibatch: every environment


SHARDED = textwrap.dedent(
    """
    import json, sys
    import tamarl_jax, jax
    from tamarl_jax.train import config as tc
    from tamarl_jax.train.trainer import compiled, train_run
    assert jax.device_count() == 4, jax.devices()
    cfg = tc.from_dict(json.load(open(sys.argv[1])))
    assert train_run(cfg, run_dir=sys.argv[2], stop_after=1) is None
    mesh = compiled(cfg).mesh
    print("RESULT" + json.dumps(dict(mesh.shape)))
    """
)


@pytest.mark.slow
def test_sharded_loop_on_four_host_devices_matches_one_device(full_run, tmp_path):
    """The first chunk of the tiny run on 4 forced host devices (2 seeds x 2 data shards) gives the
    one-device run's metrics (losses, gradient norms, episode statistics) up to float tolerance."""
    run, _ = full_run
    env = dict(
        os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
    )
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run(
        [sys.executable, "-c", SHARDED, str(run / "config.json"), str(tmp_path / "sharded")],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    assert json.loads(line[len("RESULT") :]) == {"seed": 2, "data": 2}
    (one,), (four,) = _rows(run)[:1], _rows(tmp_path / "sharded")
    assert set(one) == set(four)
    for k, v in one.items():
        np.testing.assert_allclose(np.asarray(four[k], float), np.asarray(v, float), rtol=2e-4, atol=1e-5,
                                   err_msg=k)  # fmt: skip
