"""MAPPO and TA-MAPPO as one learner: MAPPO plus four switchable topology-aware components.

MAPPO (Yu et al. 2022, "The surprising effectiveness of PPO in cooperative multi-agent games"):

- actors shared within an arm type (the observation carries the agent id and arm type one-hots), a
  diagonal Gaussian over the arm's section commands (padding commands of shorter arms masked out of
  log-probabilities and entropies), state-independent log-std per arm type; or, with
  ``action_dist="categorical"``, one categorical choice among the C action entries (for peer worlds
  with discrete actions, e.g. JaxMARL's MPE through :mod:`tamarl_jax.adapters.jaxmarl`; the choice
  travels as a one-hot ``Action.commands`` row);
- one centralised critic on each agent's *agent-specific global state* (``EnvState.global_state``);
- value normalisation (running mean / variance of the returns), observation normalisation, Huber
  value loss with value clipping, clipped ratio, entropy bonus, gradient-norm clipping, epochs and
  minibatches; GAE that bootstraps through time limits (:mod:`.returns`).

TA-MAPPO adds, each behind its own switch (the study ablates them one at a time):

1. ``topology``: linking, writhe, clearance and braid entries stay in observations and global state
   (MAPPO zeroes them), and a *topological cost critic* predicts the discounted future entanglement
   risk ``c`` (below), trained with weight ``topo_loss_weight``; the policy's advantage is
   ``A_reward - topo_coef * A_cost``.
2. ``dual_pool``: transitions whose cost exceeds ``pool_threshold`` are also written into a separate
   fixed-capacity pool (:mod:`.buffer`); every cost-critic minibatch mixes in samples of that pool at
   ``pool_mix``, so rare dangerous states are not forgotten once the policy stops visiting them.
3. Safety replacement: an environment setting (``safety.mode = "active"``), chosen by the algorithm
   preset (:mod:`.config`); baselines run ``monitor``.
4. ``hierarchy``: a coordinator head (categorical over "take nothing" and the T tasks, masked to the
   processes that are ready, unassigned and within the arm's reach: the observation's ``available``
   block; "take nothing" only where none is, unless ``coord_may_decline``) trained with the same PPO
   objective, its log-probability added to the arm's; the environment then runs its ``learned``
   coordinator. Switched off, the environment's fixed ``greedy`` assignment is used.

The per-step cost of arm i (all terms >= 0, from the environment's own reward terms so that they
agree with what the reward penalises):

    c_i = -(linking_i + writhe_i + collision_i + braid / N) + cost_entangled * entangled
          + cost_intervention * interventions / N

A cost critic trained on it is what the study calls the topological value head. Every default and
where it comes from is in :class:`MAPPOConfig`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from tamarl_jax.envs import coordinator as co
from tamarl_jax.envs.env import Action, MultiArmEnv
from tamarl_jax.envs.observations import GLOBAL_BLOCKS, OBS_BLOCKS
from tamarl_jax.train import buffer as buf
from tamarl_jax.train.learner import Learner, check_hierarchy
from tamarl_jax.train.networks import MLP, select_by_type
from tamarl_jax.train.normalize import (
    RunningStats,
    denormalize,
    init_stats,
    normalize,
    preserve_outputs,
    renormalize,
    update_stats,
)
from tamarl_jax.train.returns import gae

TOPOLOGY_OBS = ("linking", "writhe", "clearance", "self_clearance")
TOPOLOGY_GLOBAL = ("linking", "clearance", "writhe", "braid")


@dataclass(frozen=True)
class MAPPOConfig:
    """MAPPO / TA-MAPPO hyperparameters. Sources: the study (learning rates 1e-4), MAPPO's paper and
    code (discount 0.99, GAE 0.95, clip 0.2, Huber delta 10, gradient norm 10, value normalisation,
    few epochs), and our own small sweeps where noted."""

    actor_lr: float = 1e-4  # the study
    critic_lr: float = 1e-4  # the study
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_clip: float = 0.2  # on normalised values (MAPPO's clip for the value, same as the ratio)
    # 0.001 and log_std_init -1.2 (std 0.3) with the env's rate commands: the pair that learned simple
    # (experiments/README.md, session 10); 0.005 and -0.5 (std 0.6) before, with absolute commands
    entropy_coef: float = 0.001
    max_grad_norm: float = 10.0  # MAPPO's default
    huber_delta: float = 10.0  # MAPPO's default
    epochs: int = 5  # MAPPO uses 5-15; 5 for continuous control
    minibatches: int = 2  # split along environments
    actor_hidden: tuple[int, ...] = (128, 128)
    critic_hidden: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    layer_norm: bool = False
    log_std_init: float = -1.2
    value_norm: bool = True
    # PopArt's output preservation with value_norm (normalize.preserve_outputs says why): off, a move
    # of the statistics moves every de-normalised prediction, which bootstrapped targets amplify.
    preserve_outputs: bool = True
    obs_norm: bool = True
    reward: str = "agent"  # "agent": each arm's own reward; "team": the team reward for every arm
    # "gaussian": diagonal Gaussian over continuous commands (our arms); "categorical": one discrete
    # choice among the C entries, sent as a one-hot command row (discrete peer envs: JaxMARL's MPE)
    action_dist: str = "gaussian"
    # --- TA component 1: topology awareness
    topology: bool = False
    topo_coef: float = 0.5  # weight of the cost advantage subtracted from the policy's advantage
    topo_loss_weight: float = 0.5  # weight of the cost critic's loss
    topo_gamma: float = 0.95  # discount of the cost (risk over the next ~20 steps, 1 s)
    cost_entangled: float = 1.0
    cost_intervention: float = 0.5
    # --- TA component 2: dual experience pool
    dual_pool: bool = False
    pool_capacity: int = 16384
    pool_mix: float = 0.25  # fraction of the cost critic's loss taken on pool samples
    pool_threshold: float = 0.5  # a transition is topology-critical when its cost exceeds this
    # Pool samples per minibatch of the cost critic. None: as many as the minibatch has cost-critic rows
    # (steps x environments x arms), e.g. 4096 for the GPU preset on `simple` and 256 for the CPU one.
    # The pool's share of the loss is set by pool_mix, not by this count, which only sets the noise of
    # its estimate and the cost: a fixed 4096, 16x the CPU preset's minibatch, made its update take 8.7 s
    # instead of 1.5 s (benchmarks/RESULTS.md, "TA-MAPPO's update on a CPU"). Runs before 2026-12-22
    # used 4096.
    pool_batch: int | None = None
    # --- TA component 4: hierarchical control
    hierarchy: bool = False
    coord_entropy_coef: float = 0.01
    # May a free arm with a task in reach decline it? Off: it must take one (envs.coordinator.choice_mask
    # says why: a coordinator free to decline can learn to never take a task).
    coord_may_decline: bool = False

    def __post_init__(self):
        if self.reward not in ("agent", "team"):
            raise ValueError(f"reward must be 'agent' or 'team', got {self.reward!r}")
        if self.action_dist not in ("gaussian", "categorical"):
            raise ValueError(f"action_dist must be 'gaussian' or 'categorical', got {self.action_dist!r}")
        if self.epochs < 1 or self.minibatches < 1:
            raise ValueError(f"epochs and minibatches must be >= 1, got {self.epochs}, {self.minibatches}")
        if not 0.0 <= self.pool_mix < 1.0:
            raise ValueError(f"pool_mix must be in [0, 1), got {self.pool_mix}")
        if self.dual_pool and not self.topology:
            raise ValueError("dual_pool feeds the topological cost critic: it needs topology=True")
        if self.pool_batch is not None and self.pool_batch < 1:
            raise ValueError(f"pool_batch must be >= 1 or None, got {self.pool_batch}")


@struct.dataclass
class Optimised:
    params: dict
    opt_state: optax.OptState


@struct.dataclass
class MAPPOState:
    actor: Optimised
    critic: Optimised
    obs_stats: RunningStats
    gs_stats: RunningStats
    value_stats: RunningStats
    cost_stats: RunningStats
    pool: buf.Buffer | None
    updates: jnp.ndarray


def _huber(x, delta):
    a = jnp.abs(x)
    return jnp.where(a <= delta, 0.5 * x**2, delta * (a - 0.5 * delta))


def _gauss_logp(x, mean, log_std, mask):
    z = (x - mean) * jnp.exp(-log_std)
    lp = -0.5 * z**2 - log_std - 0.5 * np.log(2.0 * np.pi)
    return jnp.sum(jnp.where(mask, lp, 0.0), axis=-1)


def _gauss_entropy(log_std, mask):
    return jnp.sum(jnp.where(mask, log_std + 0.5 * np.log(2.0 * np.pi * np.e), 0.0), axis=-1)


def _masked_logits(logits, allowed):
    return jnp.where(allowed, logits, -1e9)


def _categorical_entropy(log_probs):
    """Entropy of a categorical from its log-probabilities; masked choices (<= -1e8) contribute 0."""
    return -jnp.sum(jnp.where(log_probs > -1e8, jnp.exp(log_probs) * log_probs, 0.0), axis=-1)


def make_mappo(cfg: MAPPOConfig, env: MultiArmEnv, num_envs: int, data_shards: int = 1) -> Learner:
    """The MAPPO / TA-MAPPO learner for ``env`` with ``num_envs`` environments per seed, their batch
    split over ``data_shards`` devices (minibatches are drawn within each device's share)."""
    check_hierarchy(cfg.hierarchy, env)
    # An environment may say which distribution its actions need (the JaxMARL adapter does; our arms,
    # which don't, take continuous commands).
    needed = getattr(env, "action_dist", "gaussian")
    if cfg.action_dist != needed:
        raise ValueError(f"this environment's actions need action_dist={needed!r}, got {cfg.action_dist!r}")
    categorical = cfg.action_dist == "categorical"
    if num_envs % (data_shards * cfg.minibatches):
        raise ValueError(
            f"num_envs={num_envs} must be a multiple of data_shards x minibatches "
            f"= {data_shards * cfg.minibatches}"
        )
    n, t = env.num_agents, env.num_tasks
    c = env.action_size_padded
    types = env.type_names
    agent_type = np.array([types.index(a) for a in env.agent_types])
    act_mask = jnp.asarray(env.action_mask)  # [N, C]
    obs_keep = jnp.asarray(
        env.obs_layout.mask([b for b in OBS_BLOCKS if cfg.topology or b not in TOPOLOGY_OBS])
    )
    g_keep = env.global_layout.mask([b for b in GLOBAL_BLOCKS if cfg.topology or b not in TOPOLOGY_GLOBAL])
    gs_keep = jnp.asarray(np.concatenate([g_keep, np.asarray(obs_keep)]))
    avail_slice = env.obs_layout.slices()["available"]
    o_size, g_size = env.obs_size_padded, env.global_state_size_padded

    actor_net = MLP(cfg.actor_hidden, c, cfg.activation, cfg.layer_norm, out_scale=0.01)
    coord_net = MLP(cfg.actor_hidden, t + 1, cfg.activation, cfg.layer_norm, out_scale=0.01)
    value_net = MLP(cfg.critic_hidden, 1, cfg.activation, cfg.layer_norm, out_scale=1.0)
    cost_net = MLP(cfg.critic_hidden, 1, cfg.activation, cfg.layer_norm, out_scale=1.0)
    actor_tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.actor_lr, eps=1e-5))
    critic_tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.critic_lr, eps=1e-5))

    # ---------------------------------------------------------------- pieces
    def prep(state: MAPPOState, obs, gs):
        obs, gs = obs * obs_keep, gs * gs_keep
        if cfg.obs_norm:
            obs = jnp.clip(normalize(state.obs_stats, obs), -10.0, 10.0) * obs_keep
            gs = jnp.clip(normalize(state.gs_stats, gs), -10.0, 10.0) * gs_keep
        return obs, gs

    def allowed_choices(raw_obs):
        return co.choice_mask(raw_obs[..., avail_slice] > 0.5, cfg.coord_may_decline)

    def dist(actor_params, obs_n, raw_obs):
        """(Gaussian mean [.., N, C] or masked action logits, log-std [N, C] or None, coordinator logits)."""
        mean = select_by_type([actor_net.apply(p, obs_n) for p in actor_params["types"]], agent_type)
        if categorical:
            mean, log_std = _masked_logits(mean, act_mask), None
        else:
            log_std = actor_params["log_std"][agent_type]  # [N, C]
        logits = None
        if cfg.hierarchy:
            logits = _masked_logits(coord_net.apply(actor_params["coord"], obs_n), allowed_choices(raw_obs))
        return mean, log_std, logits

    def logp_entropy(actor_params, obs_n, raw_obs, raw_cmd, choice):
        return logp_entropy_of(*dist(actor_params, obs_n, raw_obs), raw_cmd, choice)

    def logp_entropy_of(mean, log_std, logits, raw_cmd, choice):
        if categorical:  # raw_cmd is the one-hot of the chosen entry
            lsm_a = jax.nn.log_softmax(mean)
            logp = jnp.sum(raw_cmd * lsm_a, axis=-1)
            ent = _categorical_entropy(lsm_a)
        else:
            logp = _gauss_logp(raw_cmd, mean, log_std, act_mask)
            ent = jnp.broadcast_to(_gauss_entropy(log_std, act_mask), logp.shape)
        coord_ent = jnp.zeros_like(logp)
        if cfg.hierarchy:
            lsm = jax.nn.log_softmax(logits)
            logp = logp + jnp.take_along_axis(lsm, choice[..., None], axis=-1)[..., 0]
            coord_ent = _categorical_entropy(lsm)
        return logp, ent, coord_ent

    def values(critic_params, gs_n):
        v = value_net.apply(critic_params["value"], gs_n)[..., 0]
        cv = cost_net.apply(critic_params["cost"], gs_n)[..., 0] if cfg.topology else jnp.zeros_like(v)
        return v, cv

    def cost_of(next_env_state):
        terms, m = next_env_state.info["reward_terms"], next_env_state.metrics
        own = -(terms["linking"] + terms["writhe"] + terms["collision"])  # [..., N]
        shared = (-terms["braid"] + cfg.cost_intervention * m["interventions"]) / n
        return own + (shared + cfg.cost_entangled * m["entangled"])[..., None]

    # ---------------------------------------------------------------- learner functions
    def init(key) -> MAPPOState:
        ks = jax.random.split(key, len(types) + 3)
        dummy_o, dummy_g = jnp.zeros((1, n, o_size)), jnp.zeros((1, n, g_size))
        actor = {"types": [actor_net.init(ks[i], dummy_o) for i in range(len(types))]}
        if not categorical:
            actor["log_std"] = jnp.full((len(types), c), cfg.log_std_init, jnp.float32)
        if cfg.hierarchy:
            actor["coord"] = coord_net.init(ks[-3], dummy_o)
        critic = {"value": value_net.init(ks[-2], dummy_g)}
        if cfg.topology:
            critic["cost"] = cost_net.init(ks[-1], dummy_g)
        pool = None
        if cfg.dual_pool:
            pool = buf.init_buffer({"gs": jnp.zeros((g_size,)), "target": jnp.zeros(())}, cfg.pool_capacity)
        return MAPPOState(
            actor=Optimised(actor, actor_tx.init(actor)),
            critic=Optimised(critic, critic_tx.init(critic)),
            obs_stats=init_stats((o_size,)),
            gs_stats=init_stats((g_size,)),
            value_stats=init_stats(),
            cost_stats=init_stats(),
            pool=pool,
            updates=jnp.zeros((), jnp.int32),
        )

    def policy(state: MAPPOState, env_state, key, deterministic: bool = False):
        """(action, raw commands, choice, (normalised global state, distribution)) for ``env_state``."""
        obs_n, gs_n = prep(state, env_state.obs, env_state.global_state)
        mean, log_std, logits = dist(state.actor.params, obs_n, env_state.obs)
        k1, k2 = jax.random.split(key)
        if categorical:
            pick = jnp.argmax(mean, -1) if deterministic else jax.random.categorical(k1, mean)
            raw = jax.nn.one_hot(pick, c, dtype=mean.dtype)
        else:
            raw = mean if deterministic else mean + jnp.exp(log_std) * jax.random.normal(k1, mean.shape)
        raw = jnp.where(act_mask, raw, 0.0)
        if cfg.hierarchy:
            choice = jnp.argmax(logits, -1) if deterministic else jax.random.categorical(k2, logits)
        else:
            choice = jnp.zeros(raw.shape[:-1], jnp.int32)
        action = Action(commands=jnp.clip(raw, -1.0, 1.0), assign=(choice - 1).astype(jnp.int32))
        return action, raw, choice.astype(jnp.int32), (gs_n, (mean, log_std, logits))

    def act(state: MAPPOState, env_state, key):
        # One actor forward pass per step: the log-probability comes from the sampling distribution.
        action, raw, choice, (gs_n, d) = policy(state, env_state, key)
        logp, _, _ = logp_entropy_of(*d, raw, choice)
        v, cv = values(state.critic.params, gs_n)
        return action, dict(raw=raw, choice=choice, logp=logp, value_raw=v, cost_raw=cv)

    def record(state: MAPPOState, env_state, action, extras, next_env_state):
        _, next_gs_n = prep(state, next_env_state.obs, next_env_state.info["final_global_state"])
        nv, ncv = values(state.critic.params, next_gs_n)
        reward = next_env_state.reward
        if cfg.reward == "team":
            reward = jnp.broadcast_to(next_env_state.team_reward[..., None], reward.shape)
        dn = denormalize if cfg.value_norm else (lambda s, x: x)
        return dict(
            obs=env_state.obs,
            gs=env_state.global_state,
            **extras,
            value=dn(state.value_stats, extras["value_raw"]),
            next_value=dn(state.value_stats, nv),
            cost_value=dn(state.cost_stats, extras["cost_raw"]),
            next_cost_value=dn(state.cost_stats, ncv),
            reward=reward,
            cost=cost_of(next_env_state),
            done=next_env_state.done,
            truncated=next_env_state.truncated,
        )

    def update(state: MAPPOState, traj, last_env_state, key):
        del last_env_state  # next values were recorded at every step
        done, trunc = traj["done"][..., None], traj["truncated"][..., None]
        adv, ret = gae(
            traj["reward"], traj["value"], traj["next_value"], done, trunc, cfg.gamma, cfg.gae_lambda
        )
        cost_adv = cost_ret = jnp.zeros_like(adv)
        if cfg.topology:
            cost_adv, cost_ret = gae(
                traj["cost"],
                traj["cost_value"],
                traj["next_cost_value"],
                done,
                trunc,
                cfg.topo_gamma,
                cfg.gae_lambda,
            )
        pol_adv = adv - cfg.topo_coef * cost_adv if cfg.topology else adv
        pol_adv = (pol_adv - jnp.mean(pol_adv)) / (jnp.std(pol_adv) + 1e-8)
        value_stats = update_stats(state.value_stats, ret) if cfg.value_norm else state.value_stats
        cost_stats = update_stats(state.cost_stats, cost_ret) if cfg.value_norm else state.cost_stats
        nz = (lambda s, x: normalize(s, x)) if cfg.value_norm else (lambda s, x: x)
        critic0, value_raw, cost_raw = state.critic, traj["value_raw"], traj["cost_raw"]
        if cfg.value_norm and cfg.preserve_outputs:
            out = f"Dense_{len(cfg.critic_hidden)}"  # the MLP's output layer
            keep = lambda p, old, new: {
                "params": {**p["params"], out: preserve_outputs(p["params"][out], old, new)}
            }
            params = dict(critic0.params, value=keep(critic0.params["value"], state.value_stats, value_stats))
            if cfg.topology:
                params["cost"] = keep(critic0.params["cost"], state.cost_stats, cost_stats)
            critic0 = Optimised(params, critic0.opt_state)
            # The recorded predictions, for value clipping, in the new statistics' units.
            value_raw = renormalize(state.value_stats, value_stats, value_raw)
            cost_raw = renormalize(state.cost_stats, cost_stats, cost_raw)
        data = dict(
            obs=traj["obs"],
            gs=traj["gs"],
            raw=traj["raw"],
            choice=traj["choice"],
            logp=traj["logp"],
            value_raw=value_raw,
            cost_raw=cost_raw,
            adv=pol_adv,
            target=nz(value_stats, ret),
            cost_target=nz(cost_stats, cost_ret),
        )
        pool = state.pool
        if cfg.dual_pool:
            critical = traj["cost"] > cfg.pool_threshold  # [T, E, N]
            _, gs_all = prep(state, traj["obs"], traj["gs"])
            flat = lambda x: x.reshape((-1,) + x.shape[3:])
            pool = buf.add(pool, {"gs": flat(gs_all), "target": flat(cost_ret)}, flat(critical))
            # The pool holds cost returns in real units: normalised with the current statistics at use.

        t_len, e = traj["reward"].shape[:2]
        local = e // data_shards
        mb = local // cfg.minibatches
        pool_rows = cfg.pool_batch if cfg.pool_batch is not None else t_len * data_shards * mb * n

        def loss_fn(params, batch, pool_batch, pool_ok):
            actor_p, critic_p = params
            obs_n, gs_n = prep(state, batch["obs"], batch["gs"])
            logp, ent, coord_ent = logp_entropy(actor_p, obs_n, batch["obs"], batch["raw"], batch["choice"])
            log_ratio = logp - batch["logp"]
            ratio = jnp.exp(log_ratio)
            a = batch["adv"]
            pg = -jnp.mean(jnp.minimum(ratio * a, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * a))
            entropy = jnp.mean(ent)
            actor_loss = pg - cfg.entropy_coef * entropy - cfg.coord_entropy_coef * jnp.mean(coord_ent)
            # Arm-steps where the coordinator has a real choice (>= 2 allowed): everywhere else its
            # entropy is exactly 0, so coord_entropy / coord_decision_frac is the entropy per decision.
            if cfg.hierarchy:
                decision_frac = jnp.mean(jnp.sum(allowed_choices(batch["obs"]), axis=-1) >= 2)
            else:
                decision_frac = jnp.zeros(())
            v, cv = values(critic_p, gs_n)

            def vloss(pred, old, target):
                clipped = old + jnp.clip(pred - old, -cfg.value_clip, cfg.value_clip)
                return jnp.mean(
                    jnp.maximum(
                        _huber(target - pred, cfg.huber_delta), _huber(target - clipped, cfg.huber_delta)
                    )
                )

            value_loss = vloss(v, batch["value_raw"], batch["target"])
            cost_loss = jnp.zeros(())
            if cfg.topology:
                cost_loss = vloss(cv, batch["cost_raw"], batch["cost_target"])
                if cfg.dual_pool:
                    pv = cost_net.apply(critic_p["cost"], pool_batch["gs"])[..., 0]
                    pt = nz(cost_stats, pool_batch["target"])
                    pool_loss = jnp.sum(
                        jnp.where(pool_ok, _huber(pt - pv, cfg.huber_delta), 0.0)
                    ) / jnp.maximum(jnp.sum(pool_ok), 1)
                    mix = jnp.where(jnp.any(pool_ok), cfg.pool_mix, 0.0)
                    cost_loss = (1.0 - mix) * cost_loss + mix * pool_loss
            critic_loss = value_loss + cfg.topo_loss_weight * cost_loss
            stats = dict(
                policy_loss=pg,
                entropy=entropy,
                value_loss=value_loss,
                cost_loss=cost_loss,
                approx_kl=jnp.mean((ratio - 1.0) - log_ratio),
                clip_frac=jnp.mean(jnp.abs(ratio - 1.0) > cfg.clip_eps),
                coord_entropy=jnp.mean(coord_ent),
                coord_decision_frac=decision_frac.astype(jnp.float32),
            )
            return actor_loss + critic_loss, stats

        grad_fn = jax.grad(loss_fn, has_aux=True)

        def epoch(carry, k):
            actor, critic = carry
            k_perm, k_pool = jax.random.split(k)
            perm = jax.random.permutation(k_perm, local)  # the same local order on every data shard

            def take(x, i):  # minibatch i of every shard: [T, data_shards * mb, ...]
                x = x.reshape((t_len, data_shards, local) + x.shape[2:])
                idx = (
                    perm[i * mb : (i + 1) * mb]
                    if isinstance(i, int)
                    else jax.lax.dynamic_slice(perm, (i * mb,), (mb,))
                )
                x = jnp.take(x, idx, axis=2)
                return x.reshape((t_len, data_shards * mb) + x.shape[3:])

            def minibatch(carry, inp):
                actor, critic = carry
                i, kp = inp
                batch = jax.tree.map(lambda x: take(x, i), data)
                if cfg.dual_pool:
                    pool_batch, pool_ok = buf.sample(pool, kp, pool_rows)
                else:
                    pool_batch, pool_ok = None, None
                (ga, gc), stats = grad_fn((actor.params, critic.params), batch, pool_batch, pool_ok)
                ua, sa = actor_tx.update(ga, actor.opt_state, actor.params)
                uc, sc = critic_tx.update(gc, critic.opt_state, critic.params)
                stats["grad_norm_actor"] = optax.tree.norm(ga)
                stats["grad_norm_critic"] = optax.tree.norm(gc)
                actor = Optimised(optax.apply_updates(actor.params, ua), sa)
                critic = Optimised(optax.apply_updates(critic.params, uc), sc)
                return (actor, critic), stats

            ks = jax.random.split(k_pool, cfg.minibatches)
            (actor, critic), stats = jax.lax.scan(
                minibatch, (actor, critic), (jnp.arange(cfg.minibatches), ks)
            )
            return (actor, critic), stats

        (actor, critic), stats = jax.lax.scan(
            epoch, (state.actor, critic0), jax.random.split(key, cfg.epochs)
        )
        metrics = {k: jnp.mean(v) for k, v in stats.items()}
        metrics.update(
            value_mean=jnp.mean(ret),
            cost_mean=jnp.mean(traj["cost"]),
            cost_return_mean=jnp.mean(cost_ret),
            pool_size=(pool.size if pool is not None else jnp.zeros((), jnp.int32)).astype(jnp.float32),
        )
        if not categorical:
            metrics["action_std"] = jnp.mean(jnp.exp(actor.params["log_std"]))
        obs_stats, gs_stats = state.obs_stats, state.gs_stats
        if cfg.obs_norm:  # after the epochs: the ratio must start at 1 under the rollout's normalisation
            obs_stats = update_stats(obs_stats, traj["obs"])
            gs_stats = update_stats(gs_stats, traj["gs"])
        new = MAPPOState(actor, critic, obs_stats, gs_stats, value_stats, cost_stats, pool, state.updates + 1)
        return new, metrics

    def eval_policy(state, env_state, key, deterministic=True):
        return policy(state, env_state, key, deterministic)[0]

    return Learner(init=init, act=act, record=record, update=update, policy=eval_policy)


def mappo_config(**overrides) -> MAPPOConfig:
    """A validated config with overrides; unknown names are an error listing the valid ones."""
    names = {f.name for f in dataclasses.fields(MAPPOConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown MAPPOConfig field(s) {unknown}; valid: {sorted(names)}")
    return MAPPOConfig(**overrides)
