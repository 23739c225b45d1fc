"""Diagnostic of MASAC and MADDPG (issue #5): a short CPU training of the off-policy preset with the
learner's statistics per chunk (temperature, policy entropy, Q, critic loss; for MADDPG also the
actors' commands on 1024 replayed observations: mean |tanh|, mean |pre-tanh|, share beyond 0.99),
then three checks of what the trained learner does, on rollouts of fresh episodes (MADDPG: the
"stochastic" policy is the deterministic one plus the exploration noise, and alpha is 0):

1. Does the critic track returns? Q_i(s_t, a_t) of the executed actions of the stochastic policy
   against the Monte-Carlo soft return of the same episode
   ``sum_k gamma^k r_{t+k} - alpha sum_{k>=1} gamma^k log pi(a_{t+k})`` (steps t < 100 of 400-step
   episodes that all start at t = 0: the ignored tail is below gamma^300 = 5% of the value).
2. How much does the critic care about an arm's own command? The spread (std) of Q_i over 16 uniform
   own commands (the others held), against the temperature alpha that prices one nat of entropy.
3. Does the deterministic policy move busy arms' tips toward their targets? The progress term
   (10 x distance decrease, m) per busy arm-step and the share of busy arm-steps at the target, for the
   trained deterministic policy, the trained stochastic one, zero commands (hold still) and uniform
   random commands.

    python experiments/diag_offpolicy.py --minutes 8 [--learner init_alpha=0.01 ...] [--env k=v ...]
    python experiments/diag_offpolicy.py --algo maddpg --max-chunks 20 [--learner output_reg=0 ...]
"""

import argparse
import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from tamarl_jax.envs.env import Action
from tamarl_jax.train import config as tc
from tamarl_jax.train import offpolicy as op
from tamarl_jax.train import replay as rp
from tamarl_jax.train.maddpg import build_maddpg
from tamarl_jax.train.masac import build_masac
from tamarl_jax.train.trainer import Compiled, seed_keys

ap = argparse.ArgumentParser()
ap.add_argument("--algo", default="masac")
ap.add_argument("--scenario", default="simple")
ap.add_argument("--minutes", type=float, default=8)
ap.add_argument("--max-chunks", type=int, default=1000)
ap.add_argument("--num-envs", type=int, default=16)
ap.add_argument("--rollout-steps", type=int, default=32)
ap.add_argument("--updates-per-chunk", type=int, default=10)
ap.add_argument("--learner", nargs="*", default=[])
ap.add_argument("--env", nargs="*", default=[])
ap.add_argument("--eval-envs", type=int, default=16)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--gpu-preset", action="store_true", help="start from the GPU preset's learner sizes")
ap.add_argument("--no-checks", action="store_true")
ap.add_argument("--save", default=None, help="pickle the trained learner state (seed 0) here")
a = ap.parse_args()

p = tc.preset(a.algo, a.scenario, gpu=a.gpu_preset)
lo = {k: tc.parse_literal(v) for k, v in (s.split("=") for s in a.learner)}
cfg = dataclasses.replace(
    p,
    seeds=1,
    seed=a.seed,
    num_envs=a.num_envs,
    rollout_steps=a.rollout_steps,
    updates_per_chunk=a.updates_per_chunk,
    env=dict(s.split("=") for s in a.env),
    learner=dataclasses.replace(p.learner, **lo),
    progress=False,
)
lc = cfg.learner
print("learner", json.dumps(dataclasses.asdict(lc), default=str))
print("env", cfg.env, "num_envs", cfg.num_envs, "rollout", cfg.rollout_steps)
sys.stdout.flush()
c = Compiled(cfg)
env = c.env
runner = c.init(seed_keys(cfg))
t0 = time.time()
chunks = 0
LEARN = ("alpha", "entropy", "q_mean", "target_mean", "critic_loss", "actor_loss", "at_bound", "grad_steps")
ddpg = a.algo.endswith("maddpg")
if ddpg:
    _, dparts = build_maddpg(lc, env)

    @jax.jit
    def actor_stats(ls, key):
        """The current actors' commands on 1024 replayed observations (seed 0); ``cmd_state_std``: the
        std over those observations of each command entry (0: the same command in every state)."""
        items, _, _ = rp.sample_replay(ls.replay, key, 1024, 0)
        b = op.prepare_batch(dparts["spec"], dparts["prep"], ls, items)
        cmd, _, _, pre = dparts["forward"](ls.actor.params, b["obs"], b["raw_obs"])
        m = jnp.broadcast_to(dparts["spec"].act_mask, pre.shape)
        mean = lambda x: jnp.sum(jnp.where(m, x, 0.0)) / jnp.sum(m)
        return dict(abs_cmd=mean(jnp.abs(cmd)), abs_pre=mean(jnp.abs(pre)), sat099=mean(jnp.abs(cmd) > 0.99),
                    abs_stored_cmd=mean(jnp.abs(items["cmd"])),
                    cmd_state_std=mean(jnp.broadcast_to(jnp.std(cmd, axis=0), pre.shape)))  # fmt: skip


while time.time() - t0 < a.minutes * 60 and chunks < a.max_chunks:
    runner, m = c.chunk(runner)
    chunks += 1
    m = jax.device_get(m)
    ep = float(np.sum(m["episodes"]))
    tasks = float(np.sum(m["tasks_completed"])) / max(ep, 1)
    ret = float(np.sum(m["episode_return"])) / max(ep, 1)
    learn = {k: round(float(np.mean(m[k][..., -1])), 4) for k in LEARN if k in m}
    steps = chunks * cfg.updates_per_chunk * cfg.env_steps_per_update
    team = float(np.mean(m["team_reward_per_step"]))
    if ddpg:
        st = actor_stats(jax.tree.map(lambda x: x[0], runner.learner), jax.random.key(chunks))
        learn.update({k: round(float(v), 4) for k, v in st.items()})
    print(
        f"chunk {chunks} t={time.time() - t0:.0f}s steps={steps} episodes={ep:.0f} tasks/ep={tasks:.3f} "
        f"ret/ep={ret:.1f} team_r/step={team:.3f} {learn}"
    )
    sys.stdout.flush()
if a.no_checks or not (a.algo.endswith("masac") or ddpg) or lc.hierarchy:
    sys.exit(0)

# ------------------------------------------------------------------------------------- the checks
ls = jax.tree.map(lambda x: x[0], runner.learner)
parts = dparts if ddpg else build_masac(lc, env)[1]
spec, prep = parts["spec"], parts["prep"]
critic_net = op.make_critic_nets(spec, lc)
if ddpg:
    alpha = jnp.zeros((env.num_agents,))
else:
    alpha = jnp.exp(ls.temperature.params["log_alpha"])  # [N]
sl = env.obs_layout.slices()
B, L, R = a.eval_envs, env.cfg.max_steps, 16
mask = spec.act_mask


def q_rows(obs, gs, rows):
    obs_n, gs_n = prep(ls.obs_stats, ls.gs_stats, obs, gs)
    x = op.critic_input(gs_n, rows, None)
    q = op.apply_ensemble(critic_net, ls.critic.params["q"], x)
    return op.reduce_q(q, lc.clipped_double_q)[..., 0]  # [.., N]


def rollout(key, mode):
    """mode 0: deterministic policy, 1: stochastic policy, 2: zero commands, 3: uniform commands."""
    k0, k1 = jax.random.split(key)
    es = jax.vmap(env.reset)(jax.random.split(k0, B))

    def body(es, k):
        ka, kb, kc = jax.random.split(k, 3)
        obs_n, _ = prep(ls.obs_stats, ls.gs_stats, es.obs, es.global_state)
        if ddpg:
            det, _, _, mean = parts["forward"](ls.actor.params, obs_n, es.obs)
            eps = lc.exploration_noise * jax.random.normal(ka, det.shape)
            sto = jnp.where(mask, jnp.clip(det + eps, -1.0, 1.0), 0.0)
            log_std = jnp.full_like(mean, jnp.log(max(lc.exploration_noise, 1e-6)))  # for "std" only
        else:
            mean, log_std, _ = parts["dist"](ls.actor.params, obs_n, es.obs)
            det = jnp.where(mask, jnp.tanh(mean), 0.0)
            sto, _ = op.sample_action(mean, log_std, jax.random.normal(ka, mean.shape), mask, True)
        rnd = spec.random_action(es.obs, kb)[0]
        cmd = jnp.stack([det, sto, jnp.zeros_like(det), rnd])[mode]
        if ddpg:
            logp = jnp.zeros(cmd.shape[:-1])
        else:
            logp = op.tanh_gaussian_logp(cmd, mean, log_std, mask)
        q = q_rows(es.obs, es.global_state, op.shared_rows(cmd))
        own = jax.random.uniform(kc, (R,) + cmd.shape, minval=-1.0, maxval=1.0) * mask
        q_r = jax.vmap(lambda o: q_rows(es.obs, es.global_state, op.joint_rows(o, cmd)))(own)  # [R, B, N]
        q_det = q_rows(es.obs, es.global_state, op.joint_rows(det, cmd))
        nxt = jax.vmap(env.step)(es, Action(commands=cmd, assign=jnp.full(cmd.shape[:-1], -1, jnp.int32)))
        n_act = jnp.sum(mask, -1)
        rec = dict(
            q=q, q_det=q_det, q_rand_mean=q_r.mean(0), q_rand_std=q_r.std(0), logp=logp,
            reward=nxt.reward, done=nxt.done, trunc=nxt.truncated,
            busy=es.obs[..., sl["assigned"]][..., 0] > 0.5,
            at=nxt.info["final_obs"][..., sl["at_target"]][..., 0] > 0.5,
            progress=nxt.info["reward_terms"]["progress"],
            tasks=nxt.metrics["tasks_completed"],
            std=jnp.sum(jnp.where(mask, jnp.exp(log_std), 0.0), -1) / n_act,
            absmean=jnp.sum(jnp.where(mask, jnp.abs(det), 0.0), -1) / n_act,
            abspre=jnp.sum(jnp.where(mask, jnp.abs(mean), 0.0), -1) / n_act,
            absrate=jnp.sum(jnp.abs(cmd), -1) / n_act,
            sat_cmd=jnp.sum((jnp.abs(cmd) > 0.9) & mask, -1) / n_act,
            sat_mean=jnp.sum((jnp.abs(det) > 0.9) & mask, -1) / n_act,
        )  # fmt: skip
        return nxt, rec

    _, r = jax.lax.scan(body, es, jax.random.split(k1, L))
    return r


if a.save:
    import pickle

    with open(a.save, "wb") as f:
        pickle.dump(jax.device_get(ls), f)
run = jax.jit(rollout)
gamma = lc.gamma
res = {}
for mode, name in enumerate(("deterministic", "stochastic", "zero", "uniform")):
    r = jax.device_get(run(jax.random.key(7), mode))
    ended = np.cumsum(r["done"] | r["trunc"], axis=0)  # [L, B]
    live = np.concatenate([np.ones((1, B), bool), ended[:-1] == 0], 0)  # first episode only
    tasks = float(np.mean(r["tasks"][np.argmax(r["done"] | r["trunc"], 0), np.arange(B)]))
    busy = r["busy"] & live[..., None]
    out = dict(
        tasks_mean=round(tasks, 3),
        busy_frac=round(float(busy.mean()), 3),
        progress_per_busy_step=round(float(r["progress"][busy].mean()), 5),
        moving_closer_frac=round(float((r["progress"][busy] > 0).mean()), 3),
        at_target_frac_of_busy=round(float(r["at"][busy].mean()), 4),
        mean_abs_command=round(float(r["absrate"][live].mean()), 3),
        frac_cmd_abs_gt_09=round(float(r["sat_cmd"][live].mean()), 3),
        frac_mean_abs_gt_09=round(float(r["sat_mean"][live].mean()), 3),
    )
    if name == "stochastic":
        # Monte-Carlo soft return of agent i from t (episodes all start at 0 and end by L).
        rew, lp = r["reward"], r["logp"]
        cut = (r["done"] | r["trunc"]).astype(np.float64)[..., None]
        G = np.zeros_like(rew, np.float64)
        Gs = np.zeros_like(rew, np.float64)
        g = np.zeros(rew.shape[1:])
        gs = np.zeros(rew.shape[1:])
        for t in range(L - 1, -1, -1):
            nxt_lp = lp[t + 1] if t + 1 < L else 0.0
            g = rew[t] + gamma * (1 - cut[t]) * g
            gs = rew[t] + gamma * (1 - cut[t]) * (gs - np.asarray(alpha) * nxt_lp)
            G[t], Gs[t] = g, gs
        w = live[:100]
        q = r["q"][:100][w]
        mc, mcs = G[:100][w], Gs[:100][w]
        out.update(
            Q_mean=round(float(q.mean()), 3), MC_return_mean=round(float(mc.mean()), 3),
            MC_soft_return_mean=round(float(mcs.mean()), 3),
            corr_Q_MCsoft=round(float(np.corrcoef(q.ravel(), mcs.ravel())[0, 1]), 3),
            per_agent_Q=[round(float(r["q"][:100][w][:, i].mean()), 3) for i in range(env.num_agents)],
            per_agent_MCsoft=[round(float(Gs[:100][w][:, i].mean()), 3) for i in range(env.num_agents)],
        )  # fmt: skip
        # Alignment check (meaningful with gamma=0, where Q should be E[r | s, a]): Q_t against the
        # reward of the same step and of the steps before and after it.
        qq, rr, ww = r["q"], r["reward"], np.broadcast_to(live[..., None], r["reward"].shape)
        cc = lambda x, y, m: round(float(np.corrcoef(x[m].ravel(), y[m].ravel())[0, 1]), 3)
        out.update(
            corr_Q_r_same_step=cc(qq, rr, ww),
            corr_Q_r_next_step=cc(qq[:-1], rr[1:], ww[1:]),
            corr_Q_r_prev_step=cc(qq[1:], rr[:-1], ww[1:]),
            reward_std=round(float(rr[ww].std()), 4),
            rms_Q_minus_r=round(float(np.sqrt(((qq - rr)[ww] ** 2).mean())), 4),
        )
        out.update(
            alpha=[float(x) for x in np.asarray(alpha)],
            entropy_per_arm=[round(float(-r["logp"][live][:, i].mean()), 3) for i in range(env.num_agents)],
            target_entropy=[float(x) for x in np.asarray(parts["target_entropy"])] if not ddpg else None,
            max_entropy_uniform=[round(float(x * np.log(2)), 3) for x in spec.active_dims],
            policy_std_pre_tanh=round(float(r["std"][live].mean()), 3),
            abs_tanh_mean=round(float(r["absmean"][live].mean()), 3),
            abs_pre_tanh_mean=round(float(r["abspre"][live].mean()), 3),
            Q_std_over_own_random_cmd=round(float(r["q_rand_std"][live].mean()), 4),
            Q_det_minus_Q_random_mean=round(float((r["q_det"] - r["q_rand_mean"])[live].mean()), 4),
            Q_std_over_own_random_cmd_busy=round(float(r["q_rand_std"][busy].mean()), 4),
        )  # fmt: skip
    res[name] = out
    print(name, json.dumps(out))
    sys.stdout.flush()
