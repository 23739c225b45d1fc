"""Does a trained MASAC (or, with ``--algo maddpg``, MADDPG) critic know which own command brings a
busy arm's tip toward its target? (issue #5; loads a learner state pickled by ``diag_offpolicy.py
--save``.) MADDPG's rollout policy is its deterministic actor plus the exploration noise; for it the
script also reports the critic's gradient in the arm's own command at the actor's command (what the
actor follows) against the finite-difference effect of the command on the tip's approach.

At states of a rollout of the stochastic policy, for every busy arm and K random own commands
(the other arms' commands held at the policy's sample), compare the critic's Q_i(s, a_k) with what
the environment does with a_k: the decrease of the arm's tip-to-target distance after one step with
a_k and after that step plus ``hold`` steps of zero commands (in rate mode the command's effect
persists). Per (state, arm): the correlation over k of Q with the true decrease, then the mean over
states; also the spread (std over k) of Q and of the true 1-step reward effect.

    python experiments/diag_action_gap.py /tmp/diag/E.pkl --learner tau=0.02 ...   # the run's overrides
    python experiments/diag_action_gap.py /tmp/diag/M0.pkl --algo maddpg [--learner ...]
"""

import argparse
import dataclasses
import pickle
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from tamarl_jax.envs.env import Action, make_env
from tamarl_jax.train import config as tc
from tamarl_jax.train import offpolicy as op
from tamarl_jax.train.maddpg import build_maddpg
from tamarl_jax.train.masac import build_masac

ap = argparse.ArgumentParser()
ap.add_argument("state")
ap.add_argument("--algo", default="masac", choices=("masac", "maddpg"))
ap.add_argument("--learner", nargs="*", default=[])
ap.add_argument("--envs", type=int, default=16)
ap.add_argument("--k", type=int, default=16)
ap.add_argument("--hold", type=int, default=4)
ap.add_argument("--times", default="40,80,120,160,200")
a = ap.parse_args()

p = tc.preset(a.algo, "simple", gpu=False)
lc = dataclasses.replace(p.learner, **{k: tc.parse_literal(v) for k, v in (s.split("=") for s in a.learner)})
env = make_env("simple", **tc.env_overrides(dataclasses.replace(p, learner=lc)))
with open(a.state, "rb") as f:
    ls = pickle.load(f)
ls = jax.tree.map(jnp.asarray, ls)
ddpg = a.algo == "maddpg"
_, parts = (build_maddpg if ddpg else build_masac)(lc, env)
spec, prep = parts["spec"], parts["prep"]
critic_net = op.make_critic_nets(spec, lc)
mask = spec.act_mask
B, K = a.envs, a.k
times = [int(t) for t in a.times.split(",")]
tip_ids = env.index.tip_site_ids
tgt_idx = jnp.asarray(env.cfg.task_targets)


def dist_to_assigned(es):
    """[..., N] tip distance to the arm's assigned task's target (nan where free)."""
    tips = es.data.site_xpos[..., tip_ids, :]
    targets = es.info["target_pos"][..., tgt_idx, :]  # [.., T, 3]
    at = es.info["task"].arm_task  # [.., N]
    tp = jnp.take_along_axis(targets, jnp.maximum(at, 0)[..., None].repeat(3, -1), axis=-2)
    return jnp.where(at >= 0, jnp.linalg.norm(tips - tp, axis=-1), jnp.nan)


def q_rows(es, rows):
    obs_n, gs_n = prep(ls.obs_stats, ls.gs_stats, es.obs, es.global_state)
    q = op.apply_ensemble(critic_net, ls.critic.params["q"], op.critic_input(gs_n, rows, None))
    return op.reduce_q(q, lc.clipped_double_q)[..., 0]


def policy_cmd(es, key):
    obs_n, _ = prep(ls.obs_stats, ls.gs_stats, es.obs, es.global_state)
    if ddpg:
        det = parts["forward"](ls.actor.params, obs_n, es.obs)[0]
        return jnp.where(
            mask, jnp.clip(det + lc.exploration_noise * jax.random.normal(key, det.shape), -1, 1), 0
        )
    return parts["draw"](ls.actor.params, obs_n, es.obs, key)[0]


def det_cmd(es):
    obs_n, _ = prep(ls.obs_stats, ls.gs_stats, es.obs, es.global_state)
    return parts["forward"](ls.actor.params, obs_n, es.obs)[0]


def first_q(es, rows):
    """Q_i of the first critic (the one MADDPG's actor follows)."""
    obs_n, gs_n = prep(ls.obs_stats, ls.gs_stats, es.obs, es.global_state)
    return op.apply_ensemble(critic_net, ls.critic.params["q"], op.critic_input(gs_n, rows, None))[0][..., 0]


step = jax.vmap(env.step)
no_assign = jnp.full((B, env.num_agents), -1, jnp.int32)


@partial(jax.jit, static_argnums=2)
def advance(es, key, n):
    def body(es, k):
        return step(es, Action(commands=policy_cmd(es, k), assign=no_assign)), None

    return jax.lax.scan(body, es, jax.random.split(key, n))[0] if n else es


@jax.jit
def probe(es, key):
    """For each of K own-command draws (all arms' own commands replaced at once; row i of the critic
    only sees arm i's own replaced, the others at the policy's sample): Q_i, 1-step reward_i and
    distance decrease after 1 and 1 + hold steps."""
    k_pol, k_own = jax.random.split(key)
    base = policy_cmd(es, k_pol)
    own = jax.random.uniform(k_own, (K,) + base.shape, minval=-1.0, maxval=1.0) * mask
    d0 = dist_to_assigned(es)

    def one(o):
        q = q_rows(es, op.joint_rows(o, base))
        # the environment: arm i's own command o_i with the others at base (arms interact weakly;
        # all replaced at once is the cheap approximation of that, equal for the target distance of i
        # up to contacts between arms)
        nxt = step(es, Action(commands=o, assign=no_assign))
        d1 = dist_to_assigned(nxt)
        zero = jnp.zeros_like(o)

        def hold(s, _):
            return step(s, Action(commands=zero, assign=no_assign)), None

        late = jax.lax.scan(hold, nxt, None, length=a.hold)[0]
        dh = dist_to_assigned(late)
        return q, nxt.reward, d0 - d1, d0 - dh, (nxt.done | nxt.truncated | late.done | late.truncated)

    return jax.lax.map(one, own)  # each [K, B, N]


@jax.jit
def grad_probe(es, key):
    """MADDPG: at the actor's deterministic command d (others at the behaviour sample), the critic's
    gradient g_i = dQ_i/da_i and the environment's directional effect: the tip's approach to the
    target after 1 + hold steps with d_i + h u vs d_i - h u for random unit directions u (all arms
    perturbed at once, as in ``probe``), against g_i . u."""
    k_pol, k_u = jax.random.split(key)
    base = policy_cmd(es, k_pol)
    d = det_cmd(es)
    g = jax.grad(lambda o: jnp.sum(first_q(es, op.joint_rows(o, base))))(d) * mask  # [B, N, C]
    u = jax.random.normal(k_u, (K,) + d.shape) * mask
    u = u / jnp.linalg.norm(u, axis=-1, keepdims=True).clip(1e-9)
    h = 0.2
    d0 = dist_to_assigned(es)
    zero = jnp.zeros_like(d)

    def after(o):
        nxt = step(es, Action(commands=jnp.clip(o, -1, 1) * mask, assign=no_assign))
        late = jax.lax.scan(lambda s, _: (step(s, Action(commands=zero, assign=no_assign)), None), nxt, None,
                            length=a.hold)[0]  # fmt: skip
        return d0 - dist_to_assigned(late), nxt.done | nxt.truncated | late.done | late.truncated

    def one(uk):
        up, e1 = after(d + h * uk)
        dn, e2 = after(d - h * uk)
        return jnp.sum(g * uk, -1), (up - dn) / (2 * h), e1 | e2

    gu, eff, ended = jax.lax.map(one, u)  # [K, B, N]
    return gu, eff, ended, jnp.linalg.norm(g, axis=-1), jnp.mean(jnp.abs(d), -1)


key = jax.random.key(3)
es = jax.vmap(env.reset)(jax.random.split(key, B))
t_prev = 0
rows = []
grads = []
for t in times:
    key, k1, k2 = jax.random.split(key, 3)
    es = advance(es, k1, t - t_prev)
    t_prev = t
    q, r, dd1, ddh, ended = jax.device_get(probe(es, k2))
    busy = np.isfinite(dd1).all(0) & ~ended.any(0)[..., None]  # [B, N]
    if ddpg:
        key, k3 = jax.random.split(key)
        gu, eff, gend, gnorm, absd = jax.device_get(grad_probe(es, k3))
        gbusy = np.isfinite(eff).all(0) & ~gend.any(0)[..., None]
        for b, i in zip(*np.nonzero(gbusy), strict=True):
            x, y = gu[:, b, i], eff[:, b, i]
            ok = x.std() > 1e-12 and y.std() > 1e-12
            grads.append(dict(corr=np.corrcoef(x, y)[0, 1] if ok else np.nan, gnorm=gnorm[b, i],
                              eff_norm=np.sqrt(np.mean(y**2)), sign=float(np.mean(np.sign(x) == np.sign(y))),
                              absd=absd[b, i]))  # fmt: skip
    for b, i in zip(*np.nonzero(busy), strict=True):
        qq, x1, xh, rr = q[:, b, i], dd1[:, b, i], ddh[:, b, i], r[:, b, i]
        c = lambda u, v: np.corrcoef(u, v)[0, 1] if u.std() > 1e-9 and v.std() > 1e-9 else np.nan
        rows.append(dict(t=t, arm=int(i), corr_q_d1=c(qq, x1), corr_q_dh=c(qq, xh), corr_q_r=c(qq, rr),
                         q_std=qq.std(), r_std=rr.std(), dd1_std=x1.std(), ddh_std=xh.std(),
                         best_is_q_best=float(np.argmax(qq) == np.argmax(xh))))  # fmt: skip
print(f"busy (state, arm) pairs: {len(rows)}  K={K} hold={a.hold}")
for key_ in ("corr_q_d1", "corr_q_dh", "corr_q_r", "q_std", "r_std", "dd1_std", "ddh_std", "best_is_q_best"):
    v = np.array([row[key_] for row in rows], float)
    print(f"{key_}: mean {np.nanmean(v):.4f}  median {np.nanmedian(v):.4f}")
for arm in range(env.num_agents):
    v = np.array([row["corr_q_dh"] for row in rows if row["arm"] == arm], float)
    if len(v):
        print(f"arm {arm}: n={len(v)} corr(Q, decrease after 1+{a.hold} steps) {np.nanmean(v):.3f}")
if ddpg:
    print(f"MADDPG actor's gradient: busy (state, arm) pairs {len(grads)}, K={K} random directions, h=0.2")
    for key_ in ("corr", "sign", "gnorm", "eff_norm", "absd"):
        v = np.array([g[key_] for g in grads], float)
        print(f"grad {key_}: mean {np.nanmean(v):.4f}  median {np.nanmedian(v):.4f}")
