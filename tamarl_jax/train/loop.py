"""The one compiled rollout-and-update loop that every learner shares (PureJaxRL's ``make_train``).

    loop = make_train(env, learner, num_envs=64, rollout_steps=32)
    runner = loop.init(key)                   # one seed; jax.vmap over seeds
    runner, metrics = loop.run(runner, 10)    # 10 updates in one lax.scan (a compiled chunk)
    runner, metrics = loop.train(key, 100)    # init + 100 updates: a pure function of the key

One update = a rollout of ``rollout_steps`` steps of ``num_envs`` vmapped environments (``lax.scan``;
the learner's ``act`` and ``record`` at every step), then the learner's ``update`` on the trajectory.
Training runs as compiled chunks of updates; the thin Python driver (:mod:`.trainer`) sits between
chunks only for logging, checkpoints, evaluation and progress.

Episode statistics: the environment accumulates each episode's metrics and shows their totals at the
step where ``done | truncated``; the loop sums them over the episodes that ended during the update
(``episodes``, ``steps``, ``entangled_steps``, ...), so that rates over many updates are ratios of
sums (:func:`study_metrics`), never means of per-update ratios.

Multi-device: pass ``mesh`` (a :class:`jax.sharding.Mesh` with axes ``("seed", "data")``, see
:func:`make_mesh`) to :meth:`TrainLoop.shardings`; the trainer places the runner with them and jit
does the rest: the environment batch is split over ``data``, parameters are replicated, and the
minibatch losses' means become all-reduces, so gradients are averaged across devices by XLA itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from tamarl_jax.batching import as_batched, is_floating
from tamarl_jax.envs.env import MultiArmEnv
from tamarl_jax.train.learner import Learner

EPISODE_KEYS = (
    "steps",
    "entangled_steps",
    "intervention_arm_steps",
    "idle_arm_steps",
    "pending_arm_steps",
    "collision_arm_steps",
    "processes_completed",
    "tasks_completed",
    "success",
    "makespan",
    "episode_return",
    "max_linking_sum",
    "braid_length_sum",
    "waiting_arm_steps",
)


@struct.dataclass
class Runner:
    learner: object
    env: object  # batched EnvState, leaves [E, ...]
    key: jax.Array
    updates: jax.Array  # () int32
    env_steps: jax.Array  # () int32: environment (control) steps taken, summed over environments


def episode_sums(env_state, num_agents: int) -> dict:
    """Sums of the final metrics of the episodes that ended at this step (``episodes`` counts them)."""
    fin = (env_state.done | env_state.truncated).astype(jnp.float32)
    out = {k: jnp.sum(fin * env_state.metrics[k]) for k in EPISODE_KEYS}
    out["episodes"] = jnp.sum(fin)
    out["success_makespan"] = jnp.sum(fin * env_state.metrics["success"] * env_state.metrics["makespan"])
    return out


def study_metrics(sums: dict, num_agents: int) -> dict:
    """The study's columns (percent) and means per episode from summed episode statistics
    (host-side numpy; arrays allowed, e.g. one entry per seed). NaN where no episode ended."""
    s = {k: np.asarray(v, np.float64) for k, v in sums.items()}
    with np.errstate(invalid="ignore", divide="ignore"):
        ep = s["episodes"]
        return {
            "episodes": ep,
            "ent_pct": 100.0 * s["entangled_steps"] / s["steps"],
            "safint_pct": 100.0 * s["intervention_arm_steps"] / (num_agents * s["steps"]),
            "succ_pct": 100.0 * s["success"] / ep,
            "idle_pct": 100.0 * s["idle_arm_steps"] / s["pending_arm_steps"],
            "collision_pct": 100.0 * s["collision_arm_steps"] / (num_agents * s["steps"]),
            # the concurrency cap's part of safint_pct (arm-steps held because the shared zone was full)
            "wait_pct": 100.0 * s["waiting_arm_steps"] / (num_agents * s["steps"]),
            "return": s["episode_return"] / ep,
            "episode_steps": s["steps"] / ep,
            "tasks_completed": s["tasks_completed"] / ep,
            "makespan": s["success_makespan"] / s["success"],
            # graded entanglement, per step: the largest pair |Lk| and the reduced braid length
            "max_lk_mean": s["max_linking_sum"] / s["steps"],
            "braid_mean": s["braid_length_sum"] / s["steps"],
        }


@dataclass(frozen=True)
class TrainLoop:
    env: MultiArmEnv
    learner: Learner
    num_envs: int
    rollout_steps: int

    @property
    def env_steps_per_update(self) -> int:
        return self.num_envs * self.rollout_steps

    def init(self, key) -> Runner:
        k_learner, k_env, k_run = jax.random.split(key, 3)
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, self.num_envs))
        return Runner(
            self.learner.init(k_learner), env_state, k_run, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32)
        )

    def rollout(self, learner_state, env_state, key):
        """``rollout_steps`` steps of the learner's ``act`` / ``record`` and the vmapped ``env.step``
        (``lax.scan``): returns (last env state, trajectory, per-step episode statistics)."""
        env, learner, n = self.env, self.learner, self.env.num_agents

        def step(es, k):
            action, extras = learner.act(learner_state, es, k)
            nxt = jax.vmap(env.step)(es, action)
            tr = learner.record(learner_state, es, action, extras, nxt)
            stats = episode_sums(nxt, n)
            stats["team_reward"] = jnp.mean(nxt.team_reward)
            stats["nonfinite"] = jnp.sum(nxt.metrics["nonfinite"])
            stats["unsettled"] = jnp.sum(nxt.metrics["unsettled"])
            return nxt, (tr, stats)

        es, (traj, stats) = jax.lax.scan(step, env_state, jax.random.split(key, self.rollout_steps))
        return es, traj, stats

    def _update(self, runner: Runner, _):
        key, k_roll, k_update = jax.random.split(runner.key, 3)
        es, traj, stats = self.rollout(runner.learner, runner.env, k_roll)
        ls, learn_metrics = self.learner.update(runner.learner, traj, es, k_update)
        sums = {k: jnp.sum(v) for k, v in stats.items() if k != "team_reward"}
        metrics = {**sums, "team_reward_per_step": jnp.mean(stats["team_reward"]), **learn_metrics}
        runner = Runner(ls, es, key, runner.updates + 1, runner.env_steps + self.env_steps_per_update)
        return runner, metrics

    def run(self, runner: Runner, num_updates: int):
        """``num_updates`` updates in one ``lax.scan``; metrics stacked ``[num_updates]``."""
        # Under vmap over seeds of a runner made inside it (``vmap(train)``: its constant leaves are
        # unbatched), the environment state and the learner's floating-point state (its data) are
        # batched from the start, so that vmap batches the large loop bodies 4 times instead of 14
        # (tiny; tamarl_jax.batching). The learner's counters stay as they come, so that a cond on one
        # (MADDPG's policy delay) stays a branch where it was one. (The trainer's runner comes from
        # lax.map, every leaf batched already.)
        runner = runner.replace(env=as_batched(runner.env), learner=as_batched(runner.learner, is_floating))
        return jax.lax.scan(self._update, runner, None, length=num_updates)

    def train(self, key, num_updates: int):
        """The whole training run as one pure function of the key (``jax.jit(vmap(...))``-able)."""
        return self.run(self.init(key), num_updates)

    def shardings(self, runner_shape, mesh: Mesh):
        """NamedShardings for a seed-batched runner ``[S, ...]``: environment leaves split over the
        mesh's ``data`` axis (their axis 1), everything sharded over ``seed`` on axis 0."""
        env_spec = NamedSharding(mesh, P("seed", "data"))
        seed_spec = NamedSharding(mesh, P("seed"))
        return Runner(
            learner=jax.tree.map(lambda _: seed_spec, runner_shape.learner),
            env=jax.tree.map(lambda _: env_spec, runner_shape.env),
            key=seed_spec,
            updates=seed_spec,
            env_steps=seed_spec,
        )


def make_train(env: MultiArmEnv, learner: Learner, num_envs: int, rollout_steps: int) -> TrainLoop:
    if num_envs < 1 or rollout_steps < 1:
        raise ValueError(f"num_envs and rollout_steps must be >= 1, got {num_envs}, {rollout_steps}")
    return TrainLoop(env, learner, num_envs, rollout_steps)


def make_mesh(num_seeds: int, num_envs: int, devices=None, seed_devices: int | None = None) -> Mesh:
    """A ``("seed", "data")`` mesh over ``devices`` (default: all). Seeds take as many devices as
    divide both (``seed_devices``, default the largest such count), the environment batch the rest."""
    devices = list(jax.devices() if devices is None else devices)
    d = len(devices)
    if seed_devices is None:
        seed_devices = max(k for k in range(1, d + 1) if d % k == 0 and num_seeds % k == 0)
    if d % seed_devices or num_seeds % seed_devices:
        raise ValueError(f"seed_devices={seed_devices} must divide both {d} devices and {num_seeds} seeds")
    data = d // seed_devices
    if num_envs % data:
        raise ValueError(f"num_envs={num_envs} must be a multiple of the {data} data-parallel devices")
    return Mesh(np.array(devices).reshape(seed_devices, data), ("seed", "data"))
