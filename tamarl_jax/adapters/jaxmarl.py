"""A JaxMARL ``MultiAgentEnv`` behind the interface that our loop, MAPPO and evaluation use.

Issue #4's peer check: our learners must not be tuned only to our own world, so the same compiled
loop (:func:`tamarl_jax.train.loop.make_train`) and the same MAPPO (:func:`~tamarl_jax.train.mappo.
make_mappo`) train on JaxMARL's MPE ``simple_spread``, unchanged. This module maps one world onto
the other and does nothing else:

    env = make_jaxmarl_env("MPE_simple_spread_v3")
    learner = make_mappo(MAPPOConfig(action_dist="categorical"), env, num_envs=16)
    loop = make_train(env, learner, num_envs=16, rollout_steps=128)

What is mapped, and why (``MultiArmEnv`` is the reference; see ``tamarl_jax/envs/env.py``):

- **State.** Our :class:`~tamarl_jax.envs.env.EnvState`, with the peer's state in ``data`` and our
  step counter and random key in ``info``: the loop and learners read only ``obs``, ``global_state``,
  ``reward``, ``team_reward``, ``done``, ``truncated``, ``metrics`` and ``info``.
- **Observations** ``obs [N, O]``: the agents' observations stacked in ``env.agents`` order, zero
  padded to the largest (``O``). No agent id is added: JaxMARL's MAPPO shares one actor over MPE's
  identical agents without one, and so do we (one agent type, ``"agent"``).
- **Global state** ``[N, G + O]``: JaxMARL's MAPPO world state for MPE (every agent's observation,
  concatenated: ``G``, the same row for all agents), then the agent's own observation, which makes
  it agent-specific as MAPPO's critic wants (our ``MultiArmEnv`` builds its global state the same
  way: shared block, then own observation). JaxMARL's critic sees the world state alone; the own
  observation appended here is already inside it, so ours sees the same information plus which
  agent it values.
- **Layouts.** ``obs_layout`` / ``global_layout`` are :class:`PeerLayout`: one flat block. MAPPO asks
  them for the mask of our non-topology blocks (all kept) and for the ``available`` slice (empty:
  no tasks). Asking for topology blocks (``MAPPOConfig(topology=True)``) is an error: a peer world
  has no linking, writhe, clearance or braids.
- **Actions.** ``Action.commands [N, C]``. Discrete spaces (MPE's default, and what JaxMARL's MAPPO
  baseline uses): ``C`` = the largest number of choices, and the agent's choice is the argmax of its
  row over its own choices (MAPPO's ``action_dist="categorical"`` sends one-hot rows; the env
  declares ``action_dist`` so MAPPO refuses a Gaussian). Box spaces: the row's first entries,
  clipped to [-1, 1], mapped affinely onto ``[low, high]`` (``action_dist="gaussian"``).
  ``Action.assign`` is ignored (``cfg.coordinator == "none"``: nothing to assign).
- **Rewards.** ``reward [N]``: the peer's per-agent rewards, as JaxMARL's MAPPO trains on them.
  ``team_reward``: their *sum* over agents. JaxMARL's MPE log wrapper (``MPELogWrapper``) logs each
  agent's return times N and averages over agents, which is this sum, so our ``episode_return`` and
  the baseline's logged ``returns`` are the same quantity.
- **Episode ends.** The peer's ``step_env`` (no auto-reset: its ``step`` would throw away the last
  observation), then our own auto-reset, Brax style as in ``MultiArmEnv``: the returned state holds
  the fresh episode's ``obs``/``global_state``/``data``, but ``reward``, ``done``, ``truncated`` and
  ``metrics`` of the finished step, and ``info["final_obs"]`` / ``info["final_global_state"]`` the
  observation it ended in. An end at the time limit (``episode_steps``) is ``truncated`` (a time
  limit, bootstrapped through by our GAE); an earlier end of the peer is ``done`` (a termination).
  MPE episodes end only by the time limit, so they are always truncated. Note MPE's count: its
  ``step_env`` ends when the step counter *before* the step reaches ``max_steps``, so an episode has
  ``max_steps + 1`` = 26 steps; ``cfg.max_steps`` is that length (evaluation scans that many steps).
- **Metrics.** The same keys as ``MultiArmEnv`` (``rewards.METRICS``), accumulated over the episode
  and shown in full at its last step (the accumulators restart on the step after an end), exactly
  as the env does. Only ``steps``, ``episode_return`` (team return) and ``nonfinite`` are live; the
  rest (entanglement, tasks, success, ...) are 0: they don't exist in a peer world.
- **Reward terms.** ``info["reward_terms"]``: MAPPO's ``record`` computes the topological cost from
  ``linking``, ``writhe``, ``collision`` and ``braid`` at every step, also with topology off (for its
  ``cost_mean`` diagnostic), so these four are present and 0 (a peer world has no topological cost).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from tamarl_jax.envs.env import Action, EnvState
from tamarl_jax.envs.rewards import METRICS
from tamarl_jax.train.mappo import TOPOLOGY_GLOBAL, TOPOLOGY_OBS

TOPOLOGY_BLOCKS = frozenset(TOPOLOGY_OBS) | frozenset(TOPOLOGY_GLOBAL)


@dataclass(frozen=True)
class PeerConfig:
    """The fields of our ``EnvConfig`` that learners and evaluation read."""

    max_steps: int  # steps of a full episode: evaluation scans this many
    coordinator: str = "none"  # no tasks: MAPPO's hierarchy switch must stay off


@dataclass(frozen=True)
class PeerLayout:
    """A peer's flat vector as one block, answering what MAPPO asks of our ``Layout``."""

    size: int

    def slices(self) -> dict[str, slice]:
        return {"peer": slice(0, self.size), "available": slice(self.size, self.size)}

    def mask(self, names) -> np.ndarray:
        """Every entry is kept for our non-topology blocks; topology blocks don't exist here."""
        asked = sorted(TOPOLOGY_BLOCKS.intersection(names))
        if asked:
            raise ValueError(
                f"a JaxMARL environment has no topology blocks {asked}: topology awareness (TA-MAPPO) "
                "needs our MultiArmEnv; use MAPPOConfig(topology=False, dual_pool=False) on a peer env"
            )
        return np.ones(self.size, bool)


class JaxMARLEnv:
    """One unbatched JaxMARL environment with ``MultiArmEnv``'s reset / step (module doc)."""

    def __init__(self, env, episode_steps: int):
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        self.env = env
        self.agents = tuple(env.agents)
        self.cfg = PeerConfig(max_steps=int(episode_steps))
        self.obs_sizes = tuple(int(np.prod(env.observation_space(a).shape)) for a in self.agents)
        spaces = [env.action_space(a) for a in self.agents]
        discrete = [hasattr(s, "n") for s in spaces]
        if any(discrete) and not all(discrete):
            raise ValueError("agents with discrete and continuous actions together are not supported")
        self.action_dist = "categorical" if discrete[0] else "gaussian"
        if self.action_dist == "categorical":
            self.action_sizes = tuple(int(s.n) for s in spaces)
        else:
            if any(not hasattr(s, "low") or len(s.shape) != 1 for s in spaces):
                raise ValueError(f"only Discrete and 1-D Box action spaces are supported, got {spaces}")
            self.action_sizes = tuple(int(s.shape[0]) for s in spaces)
            c, sizes = max(self.action_sizes), self.action_sizes
            pad = lambda v, k: np.pad(np.broadcast_to(np.asarray(v, np.float32), (k,)), (0, c - k))
            self._low = jnp.asarray(np.stack([pad(s.low, k) for s, k in zip(spaces, sizes, strict=True)]))
            self._high = jnp.asarray(np.stack([pad(s.high, k) for s, k in zip(spaces, sizes, strict=True)]))
        c = max(self.action_sizes)
        self._action_mask = np.arange(c)[None, :] < np.array(self.action_sizes)[:, None]
        self.obs_layout = PeerLayout(max(self.obs_sizes))
        self.global_layout = PeerLayout(sum(self.obs_sizes))

    # ------------------------------------------------------------------ what learners read
    num_tasks = 0
    type_names = ("agent",)

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    @property
    def agent_types(self) -> tuple[str, ...]:
        return ("agent",) * self.num_agents

    @property
    def obs_size_padded(self) -> int:
        return self.obs_layout.size

    @property
    def global_state_size_padded(self) -> int:
        return self.global_layout.size + self.obs_layout.size

    @property
    def action_size_padded(self) -> int:
        return self._action_mask.shape[1]

    @property
    def action_mask(self) -> np.ndarray:
        return self._action_mask

    # ------------------------------------------------------------------ mapping
    def _observe(self, obs_dict):
        per = [jnp.asarray(obs_dict[a], jnp.float32).reshape(-1) for a in self.agents]
        o = self.obs_size_padded
        obs = jnp.stack([jnp.pad(x, (0, o - x.shape[0])) for x in per])
        world = jnp.concatenate(per)
        gs = jnp.concatenate([jnp.broadcast_to(world, (self.num_agents, world.shape[0])), obs], axis=1)
        return obs, gs

    def _peer_actions(self, action: Action) -> dict:
        cmd = jnp.asarray(action.commands, jnp.float32)
        if self.action_dist == "categorical":
            pick = jnp.argmax(jnp.where(self._action_mask, cmd, -jnp.inf), axis=-1).astype(jnp.int32)
            return {a: pick[i] for i, a in enumerate(self.agents)}
        x = self._low + 0.5 * (jnp.clip(cmd, -1.0, 1.0) + 1.0) * (self._high - self._low)
        return {a: x[i, :k] for i, (a, k) in enumerate(zip(self.agents, self.action_sizes, strict=True))}

    def _zero_terms(self):
        z = jnp.zeros((self.num_agents,), jnp.float32)
        return {"linking": z, "writhe": z, "collision": z, "braid": jnp.zeros((), jnp.float32)}

    # ------------------------------------------------------------------ reset / step
    def reset(self, key: jax.Array) -> EnvState:
        k_env, k_next = jax.random.split(key)
        obs_dict, peer = self.env.reset(k_env)
        obs, gs = self._observe(obs_dict)
        zero = jnp.zeros((), jnp.float32)
        info = dict(
            rng=k_next,
            step=jnp.zeros((), jnp.int32),
            final_obs=obs,
            final_global_state=gs,
            reward_terms=self._zero_terms(),
        )
        return EnvState(
            data=peer,
            obs=obs,
            global_state=gs,
            reward=jnp.zeros((self.num_agents,), jnp.float32),
            team_reward=zero,
            done=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            metrics={k: zero for k in METRICS},
            info=info,
        )

    def step(self, state: EnvState, action: Action) -> EnvState:
        """One peer step (``step_env``, no peer auto-reset), then our auto-reset (module doc)."""
        restart = state.done | state.truncated  # this state is a fresh episode: restart the accumulators
        acc = {k: jnp.where(restart, 0.0, v) for k, v in state.metrics.items()}
        rng, k_step, k_reset = jax.random.split(state.info["rng"], 3)
        obs_dict, peer, rewards, dones, _ = self.env.step_env(k_step, state.data, self._peer_actions(action))
        obs, gs = self._observe(obs_dict)
        reward = jnp.stack([jnp.asarray(rewards[a], jnp.float32).reshape(()) for a in self.agents])
        team = jnp.sum(reward)
        step_no = state.info["step"] + 1
        at_limit = step_no >= self.cfg.max_steps
        ended = jnp.asarray(dones["__all__"], bool) | at_limit
        truncated = ended & at_limit
        done = ended & ~truncated
        nonfinite = sum(jnp.sum(~jnp.isfinite(x)) for x in (obs, gs, reward)).astype(jnp.float32)
        metrics = {k: jnp.zeros((), jnp.float32) for k in METRICS}
        metrics.update(
            steps=acc["steps"] + 1.0, episode_return=acc["episode_return"] + team, nonfinite=nonfinite
        )

        fresh = self.reset(k_reset)
        sel = lambda a, b: jnp.where(ended, a, b)
        info = dict(
            rng=rng,
            step=sel(fresh.info["step"], step_no),
            final_obs=obs,
            final_global_state=gs,
            reward_terms=self._zero_terms(),
        )
        return EnvState(
            data=jax.tree.map(sel, fresh.data, peer),
            obs=sel(fresh.obs, obs),
            global_state=sel(fresh.global_state, gs),
            reward=reward,
            team_reward=team,
            done=done,
            truncated=truncated,
            metrics=metrics,
            info=info,
        )


def make_jaxmarl_env(
    name: str = "MPE_simple_spread_v3", episode_steps: int | None = None, **kwargs
) -> JaxMARLEnv:
    """``jaxmarl.make(name, **kwargs)`` behind the adapter. ``episode_steps`` (the time limit in steps)
    defaults, for MPE, to ``max_steps + 1`` (module doc); other envs must give it."""
    try:
        import jaxmarl
        from jaxmarl.environments.mpe.simple import SimpleMPE
    except ImportError as e:  # a dev extra, not a runtime dependency
        raise ImportError("the JaxMARL adapter needs the dev extra: pip install -e '.[dev]'") from e
    env = jaxmarl.make(name, **kwargs)
    if episode_steps is None:
        if not isinstance(env, SimpleMPE):
            raise ValueError(
                f"{name}: give episode_steps (its time limit in steps); only MPE's is known here"
            )
        episode_steps = env.max_steps + 1
    return JaxMARLEnv(env, episode_steps)
