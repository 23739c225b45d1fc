"""What MASAC and MADDPG (and their TA variants) share: transitions, dual replay, critics, targets.

Both learners follow the same plan, so that the loop of :mod:`.loop` drives them unchanged:

- ``act`` draws an action from the current actor (uniform random actions during warm-up, until the
  replay memory holds ``learning_starts`` transitions); ``record`` packs one transition per
  environment (:func:`make_record`); ``update`` writes the rollout's ``num_envs x rollout_steps``
  transitions into the replay memory held in the learner state and then takes ``gradient_steps``
  SGD steps, each on a fresh sample (:func:`make_update`).
- A transition holds the observation and agent-specific global state, the section commands the actors
  gave (before the environment's rate limit and safety layer; or, with ``replay_action="executed"``,
  those the arms carried out: where the active safety layer replaced a command, the action that
  applied its replacement; with hierarchical control also the coordinator choice), each arm's
  reward and topological cost,
  the *true* successor (the environment auto-resets: ``info["final_obs"]`` and
  ``info["final_global_state"]`` hold the state the step reached), and ``done`` (termination: cuts the
  bootstrap) apart from ``truncated`` (a time limit: bootstrap through it).
- **Dual experience replay** (the study's topology-isolation replay, switch ``dual_pool``): two
  pools, critical and ordinary, and a mixing fraction per batch (:mod:`.replay`).
- **Centralised critics**: one network shared by all agents (the agent-specific global state carries
  the agent id) on ``[global state of agent i, every agent's commands, every *other* agent's
  coordinator choice as a one-hot]`` with one output per choice of agent i itself (``T + 1`` with
  hierarchy, else 1): ``Q_i(s, a, c) = head(s, a, c_{-i})[c_i]``. That is how discrete SAC exposes a
  Q value per discrete action (the exact expectation over an agent's own T+1 choices is one forward
  pass) and how a Gumbel-softmax one-hot reaches the critic differentiably (a dot product with the
  head). Twin critics (an ensemble of two, ``clipped_double_q``) or one; target networks updated by
  Polyak averaging (``tau``) or copied every ``hard_update_every`` gradient steps (``target_update``).
- **Topology awareness** (switch ``topology``): the topology entries of observations and global state
  (which baselines zero, exactly as MAPPO does, :data:`~.mappo.TOPOLOGY_OBS`) and a topological cost
  critic ``Q_c`` trained on the per-step cost (:func:`step_cost`, MAPPO's formula) with its own
  discount ``topo_gamma``; the actors' objective subtracts ``topo_coef * Q_c``.

Every random draw takes its own key, split from the update's key; nothing is reused.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from tamarl_jax.envs import coordinator as co
from tamarl_jax.envs.env import Action, MultiArmEnv
from tamarl_jax.envs.observations import GLOBAL_BLOCKS, OBS_BLOCKS
from tamarl_jax.train import replay as rp
from tamarl_jax.train.learner import Learner, check_hierarchy
from tamarl_jax.train.mappo import TOPOLOGY_GLOBAL, TOPOLOGY_OBS, Optimised
from tamarl_jax.train.networks import ACTIVATIONS, KERNEL_INITS, MLP, select_by_type
from tamarl_jax.train.normalize import RunningStats, init_stats, normalize, update_stats
from tamarl_jax.train.replay import CRITICAL_RULES

ACTION_EPS = 1e-6  # squashed actions are clipped to [-1 + eps, 1 - eps] before log-probabilities
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
# Network presets of Furuta et al. (2021): hidden sizes of the policy and value networks; L's policy
# also has layer normalisation and ELU (its value network uses the config's activation / layer_norm).
NETWORKS = {
    "S": dict(actor=(128, 64), critic=(128, 64)),
    "M": dict(actor=(256, 256), critic=(256, 256)),
    "L": dict(actor=(256, 256, 256), critic=(512, 512, 256), actor_activation="elu", actor_layer_norm=True),
}
_NEG = -1e9  # logit of a masked choice


@dataclass(frozen=True)
class OffPolicyConfig:
    """Fields shared by MASAC and MADDPG. Sources: the study (learning rates 1e-4), SAC / TD3 (discount
    0.99, Polyak tau 0.005, batch 256), Furuta et al. 2021 (the implementation-detail switches)."""

    actor_lr: float = 1e-4  # the study
    critic_lr: float = 1e-4  # the study
    gamma: float = 0.99
    tau: float = 0.005  # Polyak averaging of the target networks (target_update="soft")
    target_update: str = "soft"  # "soft": Polyak every update of the online net; "hard": copy
    hard_update_every: int = 1000  # gradient steps between hard copies
    buffer_capacity: int = 100_000  # transitions (one per environment and step) of the ordinary pool
    batch_size: int = 256
    gradient_steps: int = 64  # SGD steps per loop update (update-to-data ratio: / num_envs x rollout_steps)
    learning_starts: int = 2048  # uniform random actions, no learning, until the replay holds this many
    network: str = "M"  # S (128, 64) | M (256, 256) | L (policy 256x3 + LN + ELU, value 512-512-256)
    actor_hidden: tuple[int, ...] = ()  # non-empty: overrides the preset's policy sizes
    critic_hidden: tuple[int, ...] = ()  # non-empty: overrides the preset's value sizes
    activation: str = "relu"
    layer_norm: bool = False
    kernel_init: str = "lecun"  # orthogonal | lecun | glorot
    actor_out_scale: float = 1.0  # initial scale of the policy's output layer (x the plain scheme)
    critic_out_scale: float = 1.0
    max_grad_norm: float = 10.0  # global gradient-norm clip; 0 switches it off
    reward: str = "agent"  # "agent": each arm's own reward; "team": the team reward for every arm
    obs_norm: bool = True  # running statistics of the stored observations, applied at use
    clipped_double_q: bool = True  # twin critics, the smaller in targets; off: one critic
    # The commands a transition stores: "commanded", what the actors gave; "executed", the
    # environment's info["executed_action"] (where the active safety layer replaced an arm's command,
    # the action that applied the replacement), so that the critic is not shown a command the arm
    # never carried out. Untested on a GPU: which helps TA learners is open (benchmarks/RESULTS.md).
    replay_action: str = "commanded"
    # --- TA component 1: topology awareness
    topology: bool = False
    topo_coef: float = 0.5  # weight of the cost critic subtracted in the actors' objective
    topo_gamma: float = 0.95  # discount of the cost (risk over the next ~20 steps, 1 s)
    cost_entangled: float = 1.0
    cost_intervention: float = 0.5
    # --- TA component 2: dual experience replay
    dual_pool: bool = False
    critical_capacity: int = 16384
    pool_mix: float = 0.25  # fraction of every batch drawn from the critical pool
    critical_rule: tuple[str, ...] = CRITICAL_RULES  # any of these makes a transition critical
    critical_threshold: float = 0.5  # rule "cost": some arm's step cost above this
    # --- TA component 4: hierarchical control (the environment's learned coordinator)
    hierarchy: bool = False
    # May a free arm with a task in reach decline it? Off (MAPPO's default): it must take one
    # (envs.coordinator.choice_mask says why: a coordinator free to decline can learn to never take one).
    coord_may_decline: bool = False

    def __post_init__(self):
        rules = dict(
            positive=("actor_lr", "critic_lr", "tau", "actor_out_scale", "critic_out_scale"),
            at_least_one=("hard_update_every", "buffer_capacity", "critical_capacity", "batch_size",
                          "gradient_steps", "learning_starts"),
            non_negative=("max_grad_norm", "topo_coef", "cost_entangled", "cost_intervention"),
        )  # fmt: skip
        tests = dict(positive=lambda v: v > 0, at_least_one=lambda v: v >= 1, non_negative=lambda v: v >= 0)
        for rule, names in rules.items():
            bad = [(k, getattr(self, k)) for k in names if not tests[rule](getattr(self, k))]
            if bad:
                raise ValueError(f"{type(self).__name__}: {bad} must be {rule.replace('_', ' ')}")
        if not (
            0 <= self.gamma < 1 and 0 <= self.topo_gamma < 1 and self.tau <= 1 and 0 <= self.pool_mix <= 1
        ):
            raise ValueError("need 0 <= gamma, topo_gamma < 1, tau <= 1 and 0 <= pool_mix <= 1")
        choices = dict(
            target_update=("soft", "hard"),
            network=tuple(NETWORKS),
            activation=tuple(ACTIVATIONS),
            kernel_init=KERNEL_INITS,
            reward=("agent", "team"),
            replay_action=("commanded", "executed"),
        )
        for k, valid in choices.items():
            if getattr(self, k) not in valid:
                raise ValueError(f"{k} must be one of {list(valid)}, got {getattr(self, k)!r}")
        unknown = sorted(set(self.critical_rule) - set(CRITICAL_RULES))
        if unknown or (self.dual_pool and not self.critical_rule):
            raise ValueError(
                f"critical_rule must be a non-empty subset of {CRITICAL_RULES}, got {self.critical_rule}"
            )
        if any(w < 1 for w in self.actor_hidden + self.critic_hidden):
            raise ValueError("hidden layer widths must be >= 1")

    @property
    def num_critics(self) -> int:
        return 2 if self.clipped_double_q else 1

    def critical_rows(self) -> int:
        """Rows of every batch drawn from the critical pool (0 without dual replay)."""
        return int(round(self.pool_mix * self.batch_size)) if self.dual_pool else 0


def network_kwargs(cfg: OffPolicyConfig) -> tuple[dict, dict]:
    """MLP keyword arguments (without ``out`` and ``out_scale``) of the policy and value networks."""
    p = NETWORKS[cfg.network]
    actor = dict(hidden=cfg.actor_hidden or p["actor"], kernel_init=cfg.kernel_init,
                 activation=p.get("actor_activation", cfg.activation),
                 layer_norm=p.get("actor_layer_norm", cfg.layer_norm))  # fmt: skip
    critic = dict(hidden=cfg.critic_hidden or p["critic"], activation=cfg.activation,
                  layer_norm=cfg.layer_norm, kernel_init=cfg.kernel_init)  # fmt: skip
    return actor, critic


def make_tx(lr: float, max_grad_norm: float):
    """Adam, after a global gradient-norm clip unless ``max_grad_norm`` is 0."""
    adam = optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), adam) if max_grad_norm > 0 else adam


# ---------------------------------------------------------------------------------- action pieces
def tanh_gaussian_logp(action, mean, log_std, mask):
    """log-density of a tanh-squashed diagonal Gaussian at ``action`` (change of variables
    ``a = tanh(u)``: ``log N(u) - sum log(1 - a^2)``), summed over the unmasked entries.

    ``action`` is clipped to ``[-1 + ACTION_EPS, 1 - ACTION_EPS]`` first: in float32 ``tanh`` reaches
    exactly +-1 for ``|u| > 9``, where ``atanh`` is infinite and ``log(1 - a^2)`` is ``-inf``.
    """
    a = jnp.clip(action, -1.0 + ACTION_EPS, 1.0 - ACTION_EPS)
    return _gauss_logp(jnp.arctanh(a), mean, log_std, mask) - _squash_correction(a, mask)


def _gauss_logp(u, mean, log_std, mask):
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(jnp.where(mask, -0.5 * z**2 - log_std - 0.5 * np.log(2.0 * np.pi), 0.0), axis=-1)


def _squash_correction(a_clipped, mask):
    return jnp.sum(jnp.where(mask, jnp.log(1.0 - a_clipped**2), 0.0), axis=-1)


def sample_action(mean, log_std, noise, mask, squash: bool):
    """A reparameterised action and its log-probability (unmasked entries; padding 0).

    ``squash``: ``a = tanh(u)``, ``u = mean + std * noise``; the Gaussian term is taken at ``u`` (exact
    gradients) and the Jacobian term at the clipped ``a`` (finite even where ``tanh`` saturates).
    Without squashing the action is the Gaussian sample clipped to the bounds (what the environment
    executes; entries outside the bounds get no gradient) and its log-probability the Gaussian one.
    """
    u = mean + jnp.exp(log_std) * noise
    logp = _gauss_logp(u, mean, log_std, mask)
    if squash:
        a = jnp.tanh(u)
        logp = logp - _squash_correction(jnp.clip(a, -1.0 + ACTION_EPS, 1.0 - ACTION_EPS), mask)
    else:
        a = jnp.clip(u, -1.0, 1.0)
    return jnp.where(mask, a, 0.0), logp


def bounded_log_std(raw):
    """Smooth map of a network output onto ``[LOG_STD_MIN, LOG_STD_MAX]``."""
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw) + 1.0)


def masked_logits(logits, allowed):
    return jnp.where(allowed, logits, _NEG)


def gumbel_softmax_st(key, logits, temperature: float):
    """Straight-through Gumbel-softmax: a hard one-hot sample forward, the relaxed sample's gradient
    backward (Jang et al. 2017; MADDPG's way to train deterministic critics on discrete choices)."""
    soft = jax.nn.softmax((logits + jax.random.gumbel(key, logits.shape)) / temperature, axis=-1)
    hard = jax.nn.one_hot(jnp.argmax(soft, -1), logits.shape[-1], dtype=soft.dtype)
    return hard + (soft - jax.lax.stop_gradient(soft))  # forward: exactly the one-hot


# ---------------------------------------------------------------------------------- critics, targets
def joint_rows(own, others):
    """Per-row joint actions: row i holds agent i's ``own [..., N, X]`` entry and every other agent's
    ``others [..., N, X]`` entry -> ``[..., N (rows), N * X]``."""
    n = own.shape[-2]
    eye = jnp.eye(n, dtype=bool)[:, :, None]
    rows = jnp.where(eye, own[..., None, :, :], others[..., None, :, :])
    return rows.reshape(rows.shape[:-2] + (-1,))


def others_onehot(onehot):
    """Row i: every other agent's choice one-hot, agent i's own zeroed -> ``[..., N, N * K]``."""
    n = onehot.shape[-2]
    rows = onehot[..., None, :, :] * (1.0 - jnp.eye(n, dtype=onehot.dtype))[:, :, None]
    return rows.reshape(rows.shape[:-2] + (-1,))


def reduce_q(q, clipped: bool):
    """Ensemble ``[E, ...]`` -> one value: the minimum (clipped double Q) or the first critic."""
    return jnp.min(q, axis=0) if clipped else q[0]


def td_target(reward, done, gamma: float, next_value):
    """``r + gamma (1 - done) V(s')``: only termination cuts the bootstrap (time limits do not)."""
    return reward + gamma * (1.0 - done.astype(reward.dtype)) * next_value


def polyak(target, online, tau: float):
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def update_target(target, online, step, cfg: OffPolicyConfig, fire=True):
    """The target after gradient step ``step`` (1-based, a traced counter): Polyak averaging where
    ``fire`` (soft), or a copy every ``hard_update_every`` steps (hard)."""
    if cfg.target_update == "soft":
        new = polyak(target, online, cfg.tau)
        return jax.tree.map(lambda n, t: jnp.where(fire, n, t), new, target)
    copy = step % cfg.hard_update_every == 0
    return jax.tree.map(lambda o, t: jnp.where(copy, o, t), online, target)


# ---------------------------------------------------------------------------------- the env's layout
class Spec:
    """Sizes, masks and layout slices of an environment that the off-policy learners close over."""

    def __init__(self, cfg: OffPolicyConfig, env: MultiArmEnv):
        check_hierarchy(cfg.hierarchy, env)
        if getattr(env, "action_dist", "gaussian") != "gaussian":
            raise ValueError("the off-policy learners act with continuous section commands only")
        self.n, self.t, self.c = env.num_agents, env.num_tasks, env.action_size_padded
        self.k = self.t + 1 if cfg.hierarchy else 1  # choices per arm: nothing or one of T tasks
        self.may_decline = cfg.coord_may_decline
        self.types = env.type_names
        self.agent_type = np.array([self.types.index(a) for a in env.agent_types])
        self.act_mask = jnp.asarray(env.action_mask)  # [N, C]
        self.active_dims = np.asarray(env.action_mask).sum(-1).astype(np.float32)  # [N]
        self.obs_keep = jnp.asarray(
            env.obs_layout.mask([b for b in OBS_BLOCKS if cfg.topology or b not in TOPOLOGY_OBS])
        )
        g_keep = env.global_layout.mask(
            [b for b in GLOBAL_BLOCKS if cfg.topology or b not in TOPOLOGY_GLOBAL]
        )
        self.gs_keep = jnp.asarray(np.concatenate([g_keep, np.asarray(self.obs_keep)]))
        self.avail = env.obs_layout.slices()["available"]
        self.o_size, self.g_size = env.obs_size_padded, env.global_state_size_padded
        self.g_shared = env.global_layout.size  # the part of the global state common to all agents
        self.noisy_obs = env.cfg.obs_noise > 0  # otherwise the global state's own part is the observation
        self.critic_in = self.g_size + self.n * self.c + (self.n * self.k if cfg.hierarchy else 0)

    def allowed(self, raw_obs):
        """[..., N, K] bool: the coordinator choices an arm may make (MAPPO's rule,
        :func:`~tamarl_jax.envs.coordinator.choice_mask`): task t where the observation's ``available``
        block says, "nothing" only where no task is available (always with ``coord_may_decline``)."""
        if self.k == 1:
            return jnp.ones(raw_obs.shape[:-1] + (1,), bool)
        return co.choice_mask(raw_obs[..., self.avail] > 0.5, self.may_decline)

    def pack(self, obs, gs) -> dict:
        """Storage form of (observation, global state): the shared global part once per environment."""
        out = {"obs": obs, "shared": gs[..., 0, : self.g_shared]}
        if self.noisy_obs:
            out["own"] = gs[..., self.g_shared :]
        return out

    def unpack(self, packed) -> tuple[jnp.ndarray, jnp.ndarray]:
        obs = packed["obs"]
        own = packed.get("own", obs)
        shared = jnp.broadcast_to(packed["shared"][..., None, :], own.shape[:-1] + (self.g_shared,))
        return obs, jnp.concatenate([shared, own], axis=-1)

    def random_action(self, raw_obs, key):
        """Uniform commands in [-1, 1] (0 on padding) and a uniform allowed choice: the warm-up policy."""
        k_cmd, k_choice = jax.random.split(key)
        shape = raw_obs.shape[:-1] + (self.c,)
        cmd = jnp.where(self.act_mask, jax.random.uniform(k_cmd, shape, jnp.float32, -1.0, 1.0), 0.0)
        allowed = self.allowed(raw_obs)
        choice = jax.random.categorical(k_choice, masked_logits(jnp.zeros(allowed.shape), allowed))
        return cmd, choice.astype(jnp.int32)


def make_prep(spec: Spec, cfg: OffPolicyConfig):
    """(obs, global state) -> the networks' inputs: topology entries masked where ``topology`` is
    off, standardised with the learner's running statistics where ``obs_norm`` is on."""

    def prep(obs_stats: RunningStats, gs_stats: RunningStats, obs, gs):
        obs, gs = obs * spec.obs_keep, gs * spec.gs_keep
        if cfg.obs_norm:
            obs = jnp.clip(normalize(obs_stats, obs), -10.0, 10.0) * spec.obs_keep
            gs = jnp.clip(normalize(gs_stats, gs), -10.0, 10.0) * spec.gs_keep
        return obs, gs

    return prep


# ---------------------------------------------------------------------------------- transitions
def step_cost(next_env_state, num_agents: int, cost_entangled: float, cost_intervention: float):
    """Per-arm topological cost of the step that produced ``next_env_state`` (MAPPO's definition):
    ``-(linking + writhe + collision)_i + (-braid + cost_intervention * interventions) / N
    + cost_entangled * entangled``; every term >= 0."""
    terms, m = next_env_state.info["reward_terms"], next_env_state.metrics
    own = -(terms["linking"] + terms["writhe"] + terms["collision"])
    shared = (-terms["braid"] + cost_intervention * m["interventions"]) / num_agents
    return own + (shared + cost_entangled * m["entangled"])[..., None]


def make_record(spec: Spec, cfg: OffPolicyConfig):
    """``record`` of the Learner interface: one stored transition per environment (module doc)."""

    def record(state, env_state, action, extras, next_env_state):
        del state, action  # the actors' commands and choice come in ``extras``
        cost = step_cost(next_env_state, spec.n, cfg.cost_entangled, cfg.cost_intervention)
        cmd = extras["cmd"] if cfg.replay_action == "commanded" else next_env_state.info["executed_action"]
        reward = next_env_state.reward
        if cfg.reward == "team":
            reward = jnp.broadcast_to(next_env_state.team_reward[..., None], reward.shape)
        info = next_env_state.info
        return dict(
            now=spec.pack(env_state.obs, env_state.global_state),
            cmd=cmd,
            choice=extras["choice"],
            reward=reward,
            cost=cost,
            next=spec.pack(info["final_obs"], info["final_global_state"]),
            done=next_env_state.done,
            truncated=next_env_state.truncated,
            critical=rp.critical_flags(cfg, env_state, next_env_state, cost),
        )

    return record


# ---------------------------------------------------------------------------------- learner state
@struct.dataclass
class OffPolicyState:
    actor: Optimised
    critic: Optimised  # {"q": ensemble params (leading axis = num_critics), "cost": params (topology)}
    target: dict  # {"critic": ..., "actor": ... (MADDPG)}
    temperature: Optimised | None  # MASAC: {"log_alpha": [N], "log_alpha_coord": [N] (hierarchy)}
    replay: rp.Replay
    obs_stats: RunningStats
    gs_stats: RunningStats
    grad_steps: jnp.ndarray  # () int32: gradient steps taken (the counter of delays and hard copies)
    actor_updates: jnp.ndarray  # () int32: gradient steps that updated the actors
    updates: jnp.ndarray  # () int32: loop updates


def stored_example(spec: Spec):
    """One stored transition with zeros (shapes and dtypes of the replay's items)."""
    n, o = spec.n, spec.o_size
    packed = {"obs": jnp.zeros((n, o)), "shared": jnp.zeros((spec.g_shared,))}
    if spec.noisy_obs:
        packed["own"] = jnp.zeros((n, o))
    return dict(
        now=packed,
        cmd=jnp.zeros((n, spec.c)),
        choice=jnp.zeros((n,), jnp.int32),
        reward=jnp.zeros((n,)),
        cost=jnp.zeros((n,)),
        next=packed,
        done=jnp.zeros((), bool),
        truncated=jnp.zeros((), bool),
    )


def init_common(spec: Spec, cfg: OffPolicyConfig, actor, critic, target, temperature, actor_tx, critic_tx):
    """The learner state around freshly initialised parameters: empty pools, fresh statistics."""
    example = stored_example(spec)
    replay = rp.init_replay(example, cfg.buffer_capacity, cfg.critical_capacity if cfg.dual_pool else None)
    zero = jnp.zeros((), jnp.int32)
    return OffPolicyState(
        actor=Optimised(actor, actor_tx.init(actor)),
        critic=Optimised(critic, critic_tx.init(critic)),
        target=target,
        temperature=temperature,
        replay=replay,
        obs_stats=init_stats((spec.o_size,)),
        gs_stats=init_stats((spec.g_size,)),
        grad_steps=zero,
        actor_updates=zero,
        updates=zero,
    )


def init_ensemble(net, keys, dummy):
    """Parameters of ``len(keys)`` networks stacked on a leading axis (a Python loop, not ``vmap``:
    a batched orthogonal initialisation is one batched QR, which deadlocks 2-core CPUs; see trainer)."""
    return jax.tree.map(lambda *p: jnp.stack(p), *[net.init(k, dummy) for k in keys])


def apply_ensemble(net, params, x):
    return jax.vmap(net.apply, in_axes=(0, None))(params, x)


def per_type(net, stacked, obs_n, agent_type):
    """Actors shared within an arm type: every type's network (parameters stacked on a leading axis,
    one ``vmap``: one network in the compiled program, not one per type) on every agent, then each
    agent's own type's output."""
    return select_by_type(list(apply_ensemble(net, stacked, obs_n)), agent_type)


def make_critic_nets(spec: Spec, cfg: OffPolicyConfig):
    _, kw = network_kwargs(cfg)
    return MLP(out=spec.k, out_scale=cfg.critic_out_scale, **kw)


def init_critics(spec: Spec, cfg: OffPolicyConfig, net, key):
    k_q, k_c = jax.random.split(key)
    dummy = jnp.zeros((1, spec.n, spec.critic_in))
    critic = {"q": init_ensemble(net, jax.random.split(k_q, cfg.num_critics), dummy)}
    if cfg.topology:
        critic["cost"] = net.init(k_c, dummy)
    return critic


def shared_rows(cmd):
    """Every row sees the same joint commands: ``[..., N, C]`` -> ``[..., N (rows), N * C]``."""
    n = cmd.shape[-2]
    flat = cmd.reshape(cmd.shape[:-2] + (1, -1))
    return jnp.broadcast_to(flat, cmd.shape[:-2] + (n, flat.shape[-1]))


def critic_input(gs_n, cmd_rows, onehot=None):
    """[..., N, critic_in]: normalised global state of each agent, the per-row joint commands and (with
    hierarchy) the other agents' choice one-hots."""
    parts = [gs_n, cmd_rows] + ([others_onehot(onehot)] if onehot is not None else [])
    return jnp.concatenate(parts, axis=-1)


# ---------------------------------------------------------------------------------- update driver
def make_update(spec: Spec, cfg: OffPolicyConfig, sgd_step):
    """``update`` of the Learner interface: store the rollout, then ``gradient_steps`` calls of
    ``sgd_step(state, key) -> (state, stats)`` in a ``lax.scan`` once the replay holds
    ``learning_starts`` transitions (before that, everything but the replay and the observation
    statistics stays as it was, and the learning statistics read 0)."""

    def update(state: OffPolicyState, traj, last_env_state, key):
        del last_env_state  # every transition carries its own successor
        flat = lambda x: x.reshape((-1,) + x.shape[2:])
        items = jax.tree.map(flat, {k: v for k, v in traj.items() if k != "critical"})
        critical = flat(traj["critical"])
        replay = rp.add_replay(state.replay, items, critical)
        obs_stats, gs_stats = state.obs_stats, state.gs_stats
        if cfg.obs_norm:  # statistics of everything stored so far, applied when batches are used
            obs, gs = spec.unpack(items["now"])
            obs_stats, gs_stats = update_stats(obs_stats, obs), update_stats(gs_stats, gs)
        state = state.replace(replay=replay, obs_stats=obs_stats, gs_stats=gs_stats)

        # Learning runs once the replay holds learning_starts transitions. A select, not lax.cond:
        # under the trainer's vmap over seeds a cond with a batched predicate runs both branches
        # anyway, and this way the SGD steps are traced once.
        ready = rp.replay_size(replay) >= cfg.learning_starts
        learned, stats = jax.lax.scan(sgd_step, state, jax.random.split(key, cfg.gradient_steps))
        state = jax.tree.map(lambda a, b: jnp.where(ready, a, b), learned, state)
        stats = {k: jnp.where(ready, jnp.mean(v), 0.0) for k, v in stats.items()}
        f = lambda x: jnp.asarray(x, jnp.float32)
        metrics = dict(
            stats,
            learning=f(ready),
            replay_size=f(rp.replay_size(replay)),
            critical_size=f(replay.critical.size if replay.critical is not None else 0),
            critical_frac=jnp.mean(f(critical)),
            cost_mean=jnp.mean(traj["cost"]),
            actor_updates=f(state.actor_updates),
            grad_steps=f(state.grad_steps),
        )
        return state.replace(updates=state.updates + 1), metrics

    return update


def make_learner(spec: Spec, cfg: OffPolicyConfig, init, choose, sgd_step) -> Learner:
    """The Learner of an off-policy algorithm from its own pieces: ``choose(state, env_state, key,
    deterministic) -> (commands, choice)`` (choice 0 is "take nothing") and ``sgd_step``. Exploration
    is uniform over valid actions until the replay holds ``learning_starts`` transitions."""

    def act(state, env_state, key):
        k_policy, k_random = jax.random.split(key)
        cmd, choice = choose(state, env_state, k_policy, False)
        r_cmd, r_choice = spec.random_action(env_state.obs, k_random)
        warm = rp.replay_size(state.replay) < cfg.learning_starts
        cmd, choice = jnp.where(warm, r_cmd, cmd), jnp.where(warm, r_choice, choice)
        return Action(commands=cmd, assign=choice - 1), dict(cmd=cmd, choice=choice)

    def policy(state, env_state, key, deterministic: bool = True):
        cmd, choice = choose(state, env_state, key, deterministic)
        return Action(commands=cmd, assign=choice - 1)

    return Learner(init=init, act=act, record=make_record(spec, cfg), update=make_update(spec, cfg, sgd_step),
                   policy=policy)  # fmt: skip


def prepare_batch(spec: Spec, prep, state: OffPolicyState, items):
    """A sampled batch in the networks' terms: normalised inputs, raw observations (for the choice
    masks), choice one-hots, float ``done``."""
    obs, gs = spec.unpack(items["now"])
    nobs, ngs = spec.unpack(items["next"])
    obs_n, gs_n = prep(state.obs_stats, state.gs_stats, obs, gs)
    nobs_n, ngs_n = prep(state.obs_stats, state.gs_stats, nobs, ngs)
    return dict(
        obs=obs_n,
        gs=gs_n,
        raw_obs=obs,
        next_obs=nobs_n,
        next_gs=ngs_n,
        next_raw_obs=nobs,
        cmd=items["cmd"],
        onehot=jax.nn.one_hot(items["choice"], spec.k),
        reward=items["reward"],
        cost=items["cost"],
        done=jnp.broadcast_to(items["done"][..., None], items["reward"].shape).astype(jnp.float32),
    )
