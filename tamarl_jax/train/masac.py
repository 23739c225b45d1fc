"""MASAC and TA-MASAC: multi-agent soft actor-critic with centralised twin soft-Q critics.

MASAC (soft actor-critic, Haarnoja et al. 2018, with centralised critics as in MADDPG / MAAC):

- actors shared within an arm type (the observation carries the agent id and arm type one-hots): a
  state-dependent diagonal Gaussian over the arm's section commands, squashed by ``tanh``
  (``tanh_squash``; off: the Gaussian sample clipped to the bounds). Padding commands of shorter arms
  are masked out of actions, log-probabilities and entropies. Log-probabilities of squashed actions
  are taken at actions clipped to ``[-1 + 1e-6, 1 - 1e-6]`` (:func:`~.offpolicy.tanh_gaussian_logp`),
  so a saturated ``tanh`` (exactly +-1 in float32) never gives ``inf`` or NaN.
- twin centralised soft-Q critics (:mod:`.offpolicy`: agent i's global state, every agent's commands,
  the others' coordinator choices; one output per own choice), the smaller of the two in the target
  and the actors' objective (``clipped_double_q``; off: one critic), target networks by Polyak
  averaging or hard copies.
- soft Bellman target ``r_i + gamma (1 - done) [Q'(s', a') - alpha_i log pi_i(a'_i | o'_i)]`` with
  ``a'`` drawn from the current actors (``soft_q``; off: the entropy term leaves the target, the
  actors still maximise ``Q - alpha log pi``), automatic temperature per arm with target entropy
  ``-target_entropy_scale x`` the arm's active command dimensions (``autotune``).
- in the actors' objective, agent i's own action is the reparameterised sample and the other agents'
  are fresh samples of their current policies (no gradient), as in MAAC's policy step.

TA-MASAC switches on the components of :class:`~.offpolicy.OffPolicyConfig`; ``hierarchy`` adds a
coordinator head per arm (categorical over "take nothing" and the T tasks, masked exactly as MAPPO's:
the observation's ``available`` tasks, "nothing" only where none is) trained as a *discrete* soft policy
(Christodoulou 2019): the critic's head gives Q for each of the arm's T+1 choices, so the target and the
policy objective use the exact expectation over them, with its own automatic temperature whose target
entropy is ``coord_target_entropy_scale x log(allowed choices)`` of each state (0 where only one choice
is allowed: busy arms do not push the temperature up)."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import optax

from tamarl_jax.envs.env import MultiArmEnv
from tamarl_jax.train import offpolicy as op
from tamarl_jax.train import replay as rp
from tamarl_jax.train.learner import Learner
from tamarl_jax.train.mappo import Optimised
from tamarl_jax.train.networks import MLP

COORD_OUT_SCALE = 0.01  # coordinator logits start near uniform over the allowed choices


@dataclass(frozen=True)
class MASACConfig(op.OffPolicyConfig):
    """MASAC / TA-MASAC hyperparameters (the shared ones in :class:`~.offpolicy.OffPolicyConfig`)."""

    alpha_lr: float = 3e-4  # SAC's learning rate of the temperature
    init_alpha: float = 0.1
    autotune: bool = True  # learn the temperature; off: it stays init_alpha
    target_entropy_scale: float = 1.0  # target entropy = -scale x active command dimensions of the arm
    soft_q: bool = True  # entropy term in the critic's target
    tanh_squash: bool = True
    coord_init_alpha: float = 0.05
    coord_target_entropy_scale: float = 0.5  # x log(number of allowed choices) of the state

    def __post_init__(self):
        super().__post_init__()
        if self.alpha_lr <= 0 or self.init_alpha <= 0 or self.coord_init_alpha <= 0:
            raise ValueError("alpha_lr, init_alpha and coord_init_alpha must be positive")
        if self.target_entropy_scale < 0 or self.coord_target_entropy_scale < 0:
            raise ValueError("target entropy scales must be >= 0")


def make_masac(cfg: MASACConfig, env: MultiArmEnv) -> Learner:
    """The MASAC / TA-MASAC learner for ``env`` (any number of environments per seed)."""
    return build_masac(cfg, env)[0]


def build_masac(cfg: MASACConfig, env: MultiArmEnv) -> tuple[Learner, dict]:
    """The learner and its pure pieces (targets, losses, one SGD step), which the tests check on
    fixed inputs."""
    spec = op.Spec(cfg, env)
    n, c, k = spec.n, spec.c, spec.k
    actor_kw, _ = op.network_kwargs(cfg)
    actor_net = MLP(out=2 * c, out_scale=cfg.actor_out_scale, **actor_kw)
    coord_net = MLP(out=k, out_scale=COORD_OUT_SCALE, **actor_kw)
    critic_net = op.make_critic_nets(spec, cfg)
    actor_tx = op.make_tx(cfg.actor_lr, cfg.max_grad_norm)
    critic_tx = op.make_tx(cfg.critic_lr, cfg.max_grad_norm)
    temp_tx = optax.adam(cfg.alpha_lr)
    prep = op.make_prep(spec, cfg)
    target_entropy = -cfg.target_entropy_scale * jnp.asarray(spec.active_dims)  # [N]

    # ---------------------------------------------------------------- pieces
    def dist(actor_params, obs_n, raw_obs):
        """(mean [.., N, C], log-std [.., N, C], masked coordinator logits [.., N, K])."""
        out = op.per_type(actor_net, actor_params["types"], obs_n, spec.agent_type)
        mean, log_std = out[..., :c], op.bounded_log_std(out[..., c:])
        if cfg.hierarchy:
            logits = op.masked_logits(coord_net.apply(actor_params["coord"], obs_n), spec.allowed(raw_obs))
        else:
            logits = jnp.zeros(obs_n.shape[:-1] + (1,))
        return mean, log_std, logits

    def draw(actor_params, obs_n, raw_obs, key):
        """A fresh sample of every agent: commands, their log-probability, the coordinator's
        log-probabilities and probabilities of every choice, and a sampled choice."""
        mean, log_std, logits = dist(actor_params, obs_n, raw_obs)
        k_cmd, k_choice = jax.random.split(key)
        cmd, logp = op.sample_action(
            mean, log_std, jax.random.normal(k_cmd, mean.shape), spec.act_mask, cfg.tanh_squash
        )
        allowed = spec.allowed(raw_obs)
        logp_c = jnp.where(allowed, jax.nn.log_softmax(logits), 0.0)
        probs = jnp.where(allowed, jax.nn.softmax(logits), 0.0)
        choice = jax.random.categorical(k_choice, logits)
        return cmd, logp, logp_c, probs, choice

    def temperatures(state):
        t = state.temperature.params
        alpha = jnp.exp(t["log_alpha"])
        alpha_c = jnp.exp(t["log_alpha_coord"]) if cfg.hierarchy else jnp.zeros((n,))
        return jax.lax.stop_gradient(alpha), jax.lax.stop_gradient(alpha_c)

    def onehot_or_none(choice):
        return jax.nn.one_hot(choice, k) if cfg.hierarchy else None

    def soft_value(q, probs, logp_c, logp, alpha, alpha_c, soft: bool):
        """``sum_c pi(c) [Q(c) - alpha_c log pi(c)] - alpha log pi(a)`` (entropy terms where ``soft``)."""
        if not soft:
            return jnp.sum(probs * q, axis=-1)
        return jnp.sum(probs * (q - alpha_c[:, None] * logp_c), axis=-1) - alpha * logp

    def targets(state, b, key):
        """Critic targets ``y [B, N]`` and cost-critic targets ``y_c [B, N]`` (zeros without topology)."""
        alpha, alpha_c = temperatures(state)
        cmd2, logp2, logp_c2, probs2, choice2 = draw(
            state.actor.params, b["next_obs"], b["next_raw_obs"], key
        )
        x2 = op.critic_input(b["next_gs"], op.shared_rows(cmd2), onehot_or_none(choice2))
        tgt = state.target["critic"]
        q2 = op.reduce_q(op.apply_ensemble(critic_net, tgt["q"], x2), cfg.clipped_double_q)
        v2 = soft_value(q2, probs2, logp_c2, logp2, alpha, alpha_c, cfg.soft_q)
        y = op.td_target(b["reward"], b["done"], cfg.gamma, v2)
        y_c = jnp.zeros_like(y)
        if cfg.topology:
            vc2 = jnp.sum(probs2 * critic_net.apply(tgt["cost"], x2), axis=-1)
            y_c = op.td_target(b["cost"], b["done"], cfg.topo_gamma, vc2)
        return jax.lax.stop_gradient(y), jax.lax.stop_gradient(y_c)

    def critic_loss(critic_params, b, y, y_c):
        x = op.critic_input(b["gs"], op.shared_rows(b["cmd"]), b["onehot"] if cfg.hierarchy else None)
        q = jnp.sum(op.apply_ensemble(critic_net, critic_params["q"], x) * b["onehot"], axis=-1)  # [E, B, N]
        loss = 0.5 * jnp.sum(jnp.mean((q - y) ** 2, axis=(1, 2)))
        cost_loss = jnp.zeros(())
        if cfg.topology:
            qc = jnp.sum(critic_net.apply(critic_params["cost"], x) * b["onehot"], axis=-1)
            cost_loss = 0.5 * jnp.mean((qc - y_c) ** 2)
        return loss + cost_loss, dict(critic_loss=loss, cost_loss=cost_loss, q_mean=jnp.mean(q))

    def actor_loss(actor_params, critic_params, alphas, b, key):
        alpha, alpha_c = alphas
        cmd, logp, logp_c, probs, choice = draw(actor_params, b["obs"], b["raw_obs"], key)
        rows = op.joint_rows(cmd, jax.lax.stop_gradient(cmd))  # own sample; the others' without gradient
        x = op.critic_input(b["gs"], rows, onehot_or_none(choice))
        critic_params = jax.lax.stop_gradient(critic_params)
        q = op.reduce_q(op.apply_ensemble(critic_net, critic_params["q"], x), cfg.clipped_double_q)
        if cfg.topology:
            q = q - cfg.topo_coef * critic_net.apply(critic_params["cost"], x)
        objective = soft_value(q, probs, logp_c, logp, alpha, alpha_c, True)
        coord_entropy = -jnp.sum(probs * logp_c, axis=-1)
        # Fraction of the sampled commands at the bounds (tanh saturated to +-1 in float32, or clipped).
        at_bound = jnp.sum((jnp.abs(cmd) >= 1.0) & spec.act_mask) / (jnp.sum(spec.act_mask) * cmd.shape[0])
        return -jnp.mean(objective), (logp, coord_entropy, at_bound)

    def temperature_loss(temp_params, logp, coord_entropy, coord_target):
        loss = -jnp.mean(temp_params["log_alpha"] * (logp + target_entropy))
        if cfg.hierarchy:
            loss = loss - jnp.mean(temp_params["log_alpha_coord"] * (coord_target - coord_entropy))
        return loss

    def sgd_step(state: op.OffPolicyState, key):
        k_batch, k_target, k_actor = jax.random.split(key, 3)
        items, from_critical, _ = rp.sample_replay(state.replay, k_batch, cfg.batch_size, cfg.critical_rows())
        b = op.prepare_batch(spec, prep, state, items)
        y, y_c = targets(state, b, k_target)
        g_c, c_stats = jax.grad(critic_loss, has_aux=True)(state.critic.params, b, y, y_c)
        upd, opt = critic_tx.update(g_c, state.critic.opt_state, state.critic.params)
        critic = Optimised(optax.apply_updates(state.critic.params, upd), opt)

        g_a, (logp, coord_entropy, at_bound) = jax.grad(actor_loss, has_aux=True)(
            state.actor.params, critic.params, temperatures(state), b, k_actor
        )
        upd, opt = actor_tx.update(g_a, state.actor.opt_state, state.actor.params)
        actor = Optimised(optax.apply_updates(state.actor.params, upd), opt)

        temperature = state.temperature
        n_allowed = jnp.sum(spec.allowed(b["raw_obs"]), axis=-1).astype(jnp.float32)
        coord_target = cfg.coord_target_entropy_scale * jnp.log(n_allowed)
        if cfg.autotune:
            g_t = jax.grad(temperature_loss)(
                temperature.params,
                jax.lax.stop_gradient(logp),
                jax.lax.stop_gradient(coord_entropy),
                coord_target,
            )
            upd, opt = temp_tx.update(g_t, temperature.opt_state, temperature.params)
            temperature = Optimised(optax.apply_updates(temperature.params, upd), opt)

        step = state.grad_steps + 1
        target = {"critic": op.update_target(state.target["critic"], critic.params, step, cfg)}
        new = state.replace(
            actor=actor,
            critic=critic,
            target=target,
            temperature=temperature,
            grad_steps=step,
            actor_updates=state.actor_updates + 1,
        )
        alpha, alpha_c = temperatures(new)
        stats = dict(
            c_stats,
            entropy=-jnp.mean(logp),
            at_bound=at_bound,
            coord_entropy=jnp.mean(coord_entropy),
            alpha=jnp.mean(alpha),
            alpha_coord=jnp.mean(alpha_c),
            target_mean=jnp.mean(y),
            cost_target_mean=jnp.mean(y_c),
            batch_critical_frac=jnp.mean(from_critical.astype(jnp.float32)),
        )
        return new, stats

    # ---------------------------------------------------------------- learner functions
    def init(key) -> op.OffPolicyState:
        ks = jax.random.split(key, len(spec.types) + 2)
        dummy_o = jnp.zeros((1, n, spec.o_size))
        actor = {"types": op.init_ensemble(actor_net, ks[: len(spec.types)], dummy_o)}
        if cfg.hierarchy:
            actor["coord"] = coord_net.init(ks[-2], dummy_o)
        critic = op.init_critics(spec, cfg, critic_net, ks[-1])
        temp = {"log_alpha": jnp.full((n,), jnp.log(cfg.init_alpha), jnp.float32)}
        if cfg.hierarchy:
            temp["log_alpha_coord"] = jnp.full((n,), jnp.log(cfg.coord_init_alpha), jnp.float32)
        target = {"critic": critic}
        return op.init_common(
            spec, cfg, actor, critic, target, Optimised(temp, temp_tx.init(temp)), actor_tx, critic_tx
        )

    def choose(state, env_state, key, deterministic: bool):
        """(commands [.., N, C] in [-1, 1], choice [.., N] int) of the current policy."""
        obs_n, _ = prep(state.obs_stats, state.gs_stats, env_state.obs, env_state.global_state)
        if deterministic:
            mean, _, logits = dist(state.actor.params, obs_n, env_state.obs)
            cmd = jnp.tanh(mean) if cfg.tanh_squash else jnp.clip(mean, -1.0, 1.0)
            return jnp.where(spec.act_mask, cmd, 0.0), jnp.argmax(logits, -1).astype(jnp.int32)
        cmd, _, _, _, choice = draw(state.actor.params, obs_n, env_state.obs, key)
        return cmd, choice.astype(jnp.int32)

    learner = op.make_learner(spec, cfg, init, choose, sgd_step)
    parts = dict(spec=spec, prep=prep, dist=dist, draw=draw, targets=targets, critic_loss=critic_loss,
                 actor_loss=actor_loss, sgd_step=sgd_step, target_entropy=target_entropy)  # fmt: skip
    return learner, parts
