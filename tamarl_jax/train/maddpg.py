"""MADDPG and TA-MADDPG: deterministic actors, centralised critics, with TD3's three options.

MADDPG (Lowe et al. 2017):

- deterministic actors shared within an arm type, ``a = tanh(mu(o))`` on the arm's section commands
  (padding masked); exploration adds symmetric Gaussian noise ``N(0, exploration_noise)`` and clips
  to the action bounds [-1, 1];
- centralised critics (:mod:`.offpolicy`) on agent i's global state and every agent's commands; in
  agent i's policy gradient its own action comes from its actor and the others' from the replayed
  transition (the MADDPG paper's estimator); target actors and critics.

TD3's options (Fujimoto et al. 2018), each a switch: ``clipped_double_q`` (twin critics, the smaller
in the target; the policy gradient uses the first, as TD3 does), ``target_smoothing`` (the target
actions get clipped noise ``clip(N(0, target_noise), -target_noise_clip, target_noise_clip)`` and are
clipped to the bounds), and ``policy_delay`` (actors and, with soft updates, the target networks are
updated every ``policy_delay`` critic steps). The delay counts the learner's own gradient steps, a
counter carried in the ``lax.scan`` carry of the update (``OffPolicyState.grad_steps``), so it delays
in compiled code; a Python counter would be frozen at trace time and fire every step or never.

TA-MADDPG switches on the components of :class:`~.offpolicy.OffPolicyConfig`; ``hierarchy`` adds a
coordinator head per arm (logits over "take nothing" and the T tasks, masked as MAPPO's: the
observation's ``available`` tasks, "nothing" only where none is) trained through a straight-through
Gumbel-softmax sample (MADDPG's way with discrete actions): the hard one-hot picks the critic head's
value of the arm's own choice, and its relaxed gradient reaches the logits. Acting samples the choice
(the Gumbel-max of the logits); evaluation takes the argmax.

``output_reg`` penalises the mean square of the actors' pre-activation outputs (the commands before
``tanh`` and the coordinator's allowed logits), as the reference MADDPG code does. It is not cosmetic
here: a section command is a bend *target* that the environment approaches at a limited rate, so
every target beyond the reachable step has the same effect and the critic is nearly flat in the
command there. Without the penalty the deterministic actors drift into that flat region, ``tanh``
saturates (its gradient vanishes) and the commands stay at +-1 (bang-bang, overshooting the targets);
a seed whose actor saturated the wrong way never recovers. The penalty keeps the pre-activations
where the critic's gradient reaches them. Measured on the two-arm world of the tests (8 seeds of 100
updates): with weight 0 every deterministic command sat at +-1 and one TA-MADDPG seed stayed at the
random policy's return; with the reference code's 1e-3, 7-68% of the commands still did; with 1e-2
(the default) none did, and the worst seed's gain over the random policy rose from 3.1 to 5.9.
"""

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
class MADDPGConfig(op.OffPolicyConfig):
    """MADDPG / TA-MADDPG hyperparameters (the shared ones in :class:`~.offpolicy.OffPolicyConfig`).
    Defaults: TD3's (exploration 0.1, target noise 0.2 clipped at 0.5, policy delay 2)."""

    exploration_noise: float = 0.1  # std of the Gaussian noise added when acting
    target_smoothing: bool = True
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    policy_delay: int = 2  # critic steps per actor step (1: no delay)
    gumbel_temperature: float = 1.0
    output_reg: float = 1e-2  # x mean square of pre-tanh commands and allowed logits (module doc)

    def __post_init__(self):
        super().__post_init__()
        if self.exploration_noise < 0 or self.target_noise < 0 or self.target_noise_clip < 0:
            raise ValueError("exploration_noise, target_noise and target_noise_clip must be >= 0")
        if self.policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {self.policy_delay}")
        if self.gumbel_temperature <= 0 or self.output_reg < 0:
            raise ValueError("gumbel_temperature must be positive and output_reg >= 0")


def make_maddpg(cfg: MADDPGConfig, env: MultiArmEnv) -> Learner:
    """The MADDPG / TA-MADDPG learner for ``env`` (any number of environments per seed)."""
    return build_maddpg(cfg, env)[0]


def build_maddpg(cfg: MADDPGConfig, env: MultiArmEnv) -> tuple[Learner, dict]:
    """The learner and its pure pieces (targets, losses, one SGD step), which the tests check on
    fixed inputs."""
    spec = op.Spec(cfg, env)
    n, c, k = spec.n, spec.c, spec.k
    actor_kw, _ = op.network_kwargs(cfg)
    actor_net = MLP(out=c, out_scale=cfg.actor_out_scale, **actor_kw)
    coord_net = MLP(out=k, out_scale=COORD_OUT_SCALE, **actor_kw)
    critic_net = op.make_critic_nets(spec, cfg)
    actor_tx = op.make_tx(cfg.actor_lr, cfg.max_grad_norm)
    critic_tx = op.make_tx(cfg.critic_lr, cfg.max_grad_norm)
    prep = op.make_prep(spec, cfg)

    # ---------------------------------------------------------------- pieces
    def forward(actor_params, obs_n, raw_obs):
        """(commands [.., N, C] in (-1, 1), raw coordinator logits, allowed choices, pre-tanh commands)
        of the actors."""
        pre = op.per_type(actor_net, actor_params["types"], obs_n, spec.agent_type)
        cmd = jnp.where(spec.act_mask, jnp.tanh(pre), 0.0)
        if cfg.hierarchy:
            logits = coord_net.apply(actor_params["coord"], obs_n)
        else:
            logits = jnp.zeros(obs_n.shape[:-1] + (1,))
        return cmd, logits, spec.allowed(raw_obs), pre

    def onehot_or_none(choice):
        return jax.nn.one_hot(choice, k) if cfg.hierarchy else None

    def noisy(cmd, key, std, clip):
        """``cmd`` plus Gaussian noise (clipped at +-``clip`` when given), clipped to the bounds."""
        eps = std * jax.random.normal(key, cmd.shape)
        if clip is not None:
            eps = jnp.clip(eps, -clip, clip)
        return jnp.where(spec.act_mask, jnp.clip(cmd + eps, -1.0, 1.0), 0.0)

    def targets(state, b, key):
        """Critic targets ``y [B, N]`` and cost-critic targets ``y_c [B, N]`` (zeros without topology)."""
        k_noise, k_choice = jax.random.split(key)
        tgt = state.target
        cmd2, logits2, allowed2, _ = forward(tgt["actor"], b["next_obs"], b["next_raw_obs"])
        if cfg.target_smoothing:
            cmd2 = noisy(cmd2, k_noise, cfg.target_noise, cfg.target_noise_clip)
        choice2 = jax.random.categorical(k_choice, op.masked_logits(logits2, allowed2))
        onehot2 = jax.nn.one_hot(choice2, k)
        x2 = op.critic_input(b["next_gs"], op.shared_rows(cmd2), onehot_or_none(choice2))
        q2 = op.reduce_q(op.apply_ensemble(critic_net, tgt["critic"]["q"], x2), cfg.clipped_double_q)
        y = op.td_target(b["reward"], b["done"], cfg.gamma, jnp.sum(onehot2 * q2, axis=-1))
        y_c = jnp.zeros_like(y)
        if cfg.topology:
            vc2 = jnp.sum(onehot2 * critic_net.apply(tgt["critic"]["cost"], x2), axis=-1)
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

    def output_penalty(pre, logits, allowed):
        """Mean square of the active pre-tanh commands plus that of the allowed logits (hierarchy)."""
        mask = jnp.broadcast_to(spec.act_mask, pre.shape)
        pen = jnp.sum(jnp.where(mask, pre**2, 0.0)) / jnp.sum(mask)
        if cfg.hierarchy:
            pen = pen + jnp.sum(jnp.where(allowed, logits**2, 0.0)) / jnp.sum(allowed)
        return pen

    def actor_loss(actor_params, critic_params, b, key):
        cmd, logits, allowed, pre = forward(actor_params, b["obs"], b["raw_obs"])
        rows = op.joint_rows(cmd, b["cmd"])  # own from the actor, the others' as replayed
        x = op.critic_input(b["gs"], rows, b["onehot"] if cfg.hierarchy else None)
        critic_params = jax.lax.stop_gradient(critic_params)
        q = op.apply_ensemble(critic_net, critic_params["q"], x)[0]  # the first critic (TD3)
        if cfg.topology:
            q = q - cfg.topo_coef * critic_net.apply(critic_params["cost"], x)
        own = op.gumbel_softmax_st(key, op.masked_logits(logits, allowed), cfg.gumbel_temperature)
        reg = cfg.output_reg * output_penalty(pre, logits, allowed) if cfg.output_reg > 0 else 0.0
        at_bound = jnp.sum((jnp.abs(cmd) > 0.99) & spec.act_mask) / (jnp.sum(spec.act_mask) * cmd.shape[0])
        return -jnp.mean(jnp.sum(own * q, axis=-1)) + reg, at_bound

    def sgd_step(state: op.OffPolicyState, key):
        k_batch, k_target, k_actor = jax.random.split(key, 3)
        items, from_critical, _ = rp.sample_replay(state.replay, k_batch, cfg.batch_size, cfg.critical_rows())
        b = op.prepare_batch(spec, prep, state, items)
        y, y_c = targets(state, b, k_target)
        g_c, c_stats = jax.grad(critic_loss, has_aux=True)(state.critic.params, b, y, y_c)
        upd, opt = critic_tx.update(g_c, state.critic.opt_state, state.critic.params)
        critic = Optimised(optax.apply_updates(state.critic.params, upd), opt)

        step = state.grad_steps + 1  # traced: the delay below is decided at run time, every step
        fire = step % cfg.policy_delay == 0

        def actor_step(actor):
            (loss, at_bound), g_a = jax.value_and_grad(actor_loss, has_aux=True)(
                actor.params, critic.params, b, k_actor
            )
            upd, opt = actor_tx.update(g_a, actor.opt_state, actor.params)
            return Optimised(optax.apply_updates(actor.params, upd), opt), loss, at_bound

        def hold(actor):
            return actor, jnp.zeros(()), jnp.zeros(())

        # A branch only where ``grad_steps`` is unbatched over seeds (vmap(loop.train)). In the trainer's
        # chunk every runner leaf is batched (trainer.Compiled.init), so vmap turns this cond into a
        # select that computes the actor step at every critic step (jaxpr of tiny MADDPG: 1 cond in the
        # chunk against 3 in vmap(train), session 35). Not measured on a GPU.
        actor, a_loss, at_bound = jax.lax.cond(fire, actor_step, hold, state.actor)
        online = {"actor": actor.params, "critic": critic.params}
        target = op.update_target(state.target, online, step, cfg, fire=fire)
        new = state.replace(
            actor=actor,
            critic=critic,
            target=target,
            grad_steps=step,
            actor_updates=state.actor_updates + fire.astype(jnp.int32),
        )
        stats = dict(
            c_stats,
            actor_loss=a_loss,
            at_bound=at_bound,  # fraction of the actors' commands beyond 0.99 (0 on held steps)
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
        return op.init_common(
            spec, cfg, actor, critic, {"actor": actor, "critic": critic}, None, actor_tx, critic_tx
        )

    def choose(state, env_state, key, deterministic: bool):
        """(commands [.., N, C] in [-1, 1], choice [.., N] int) of the current actors."""
        obs_n, _ = prep(state.obs_stats, state.gs_stats, env_state.obs, env_state.global_state)
        cmd, logits, allowed, _ = forward(state.actor.params, obs_n, env_state.obs)
        logits = op.masked_logits(logits, allowed)
        if deterministic:
            return cmd, jnp.argmax(logits, -1).astype(jnp.int32)
        k_noise, k_choice = jax.random.split(key)
        cmd = noisy(cmd, k_noise, cfg.exploration_noise, None)
        return cmd, jax.random.categorical(k_choice, logits).astype(jnp.int32)

    learner = op.make_learner(spec, cfg, init, choose, sgd_step)
    parts = dict(spec=spec, prep=prep, forward=forward, targets=targets, critic_loss=critic_loss,
                 actor_loss=actor_loss, sgd_step=sgd_step)  # fmt: skip
    return learner, parts
