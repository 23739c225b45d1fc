"""Diagnostic: does a scripted IK policy complete `simple` under each env setting the learners use?

Per config: greedy/monitor (the test's), greedy/active (safety as TA-MAPPO), learned/active (TA-MAPPO's
env) with a scripted coordinator (first available task in priority order). Command noise sigma (the
Gaussian policy's exploration, in command units) is added to the IK commands.
Prints per task the mean completion step, fraction of episodes that complete it, and per arm
fractions of steps progressing / waiting / suppressed.
"""

import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _ik import FAST_COMPILE, ik_table

from tamarl_jax.envs import Action, make_env
from tamarl_jax.envs import coordinator as co

B = int(sys.argv[1]) if len(sys.argv) > 1 else 8
STEPS = 400

TRACE = os.environ.get("TRACE") == "1"


def run(env, sigma, key):
    table, err = ik_table(env.mj_model, env.index, env.index.target_pos)
    table = jnp.asarray(table)
    tt = jnp.asarray(env.cfg.task_targets)
    ag = jnp.arange(env.num_agents)
    order = jnp.argsort(-env.task_arrays.priority, stable=True)
    reach = jnp.asarray(env.reachable)
    mask = jnp.asarray(env.action_mask)

    def policy(s, k):
        at = s.info["task"].arm_task
        ik = jnp.where((at >= 0)[:, None], table[ag, tt[jnp.maximum(at, 0)]], 0.0)
        ik = ik + sigma * jax.random.normal(k, ik.shape)
        ik = jnp.where(mask, jnp.clip(ik, -1, 1), 0.0)
        ready = co.ready_processes(s.info["task"], env.task_arrays)
        # each free arm: highest-priority ready reachable task (conflicts resolved by the env)
        score = jnp.where(ready[order][None, :] & reach[:, order], jnp.arange(order.shape[0])[None, :], 99)
        pick = order[jnp.argmin(score, axis=1)]
        assign = jnp.where(jnp.min(score, axis=1) < 99, pick, -1)
        return Action(commands=ik, assign=assign.astype(jnp.int32))

    def body(s, k):
        a = jax.vmap(policy)(s, jax.random.split(k, B))
        n = jax.vmap(env.step)(s, a)
        i = n.info
        return n, dict(
            done=n.done,
            trunc=n.truncated,
            tasks=n.metrics["tasks_completed"],
            steps=n.metrics["steps"],
            ret=n.metrics["episode_return"],
            task_end=i["task_end"],
            prog=i["progressing"],
            wait=i["waiting"],
            sup=i["suppressed"],
            arm_task=i["task"].arm_task,
            idle=i["idle"],
            navail=jnp.sum(
                (i["task"].arm_task < 0)[:, :, None]
                & jax.vmap(co.ready_processes, (0, None))(i["task"], env.task_arrays)[:, None, :]
                & reach[None],
                axis=-1,
            ),
            process=i["task"].process,
            progress=i["task"].progress,
            dist=jnp.linalg.norm(
                n.data.site_xpos[:, env.index.tip_site_ids][:, :, None] - i["target_pos"][:, None, tt],
                axis=-1,
            ),
        )

    s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(key, B))
    f = jax.jit(lambda s, k: jax.lax.scan(body, s, jax.random.split(k, STEPS)), compiler_options=FAST_COMPILE)
    t0 = time.time()
    _, r = f(s0, key)
    r = jax.device_get(r)
    return r, time.time() - t0


def summarize(name, env, r):
    # first episode of each env ends at first done|trunc
    end = np.argmax(r["done"] | r["trunc"], axis=0)  # [B]
    b = np.arange(B)
    T = env.num_tasks
    tasks = r["tasks"][end, b]
    succ = r["done"][end, b]
    te = r["task_end"][end - 1, b]  # [B, T] task_end just before reset
    out = dict(
        name=name,
        tasks_mean=float(tasks.mean()),
        success=float(succ.mean()),
        ep_len_mean=float((end + 1).mean()),
        return_mean=float(r["ret"][end, b].mean()),
    )
    out["task_done_frac"] = {env.cfg.tasks.names[t]: float((te[:, t] >= 0).mean()) for t in range(T)}
    out["task_end_mean"] = {
        env.cfg.tasks.names[t]: (float(te[te[:, t] >= 0, t].mean()) if (te[:, t] >= 0).any() else None)
        for t in range(T)
    }
    m = np.arange(STEPS)[:, None] <= end[None, :]
    for k in ("prog", "wait", "sup", "idle"):
        out[k + "_per_arm"] = [round(float(r[k][..., a][m].mean()), 3) for a in range(env.num_agents)]
    na = r["navail"][m]  # [arm-steps..., N] -> per arm
    out["frac_steps_with_2plus_choices_per_arm"] = [
        round(float((na[..., a] >= 2).mean()), 4) for a in range(env.num_agents)
    ]
    out["frac_steps_with_1_choice_per_arm"] = [
        round(float((na[..., a] == 1).mean()), 4) for a in range(env.num_agents)
    ]
    print(json.dumps(out))
    sys.stdout.flush()
    if TRACE:
        for t in range(0, int(end[0]) + 1, 10):
            at = r["arm_task"][t, 0]
            d = [round(float(r["dist"][t, 0, a, at[a]]), 3) if at[a] >= 0 else None for a in range(len(at))]
            print(
                t,
                "arm_task",
                at.tolist(),
                "process",
                r["process"][t, 0].tolist(),
                "progress",
                r["progress"][t, 0].tolist(),
                "own_dist",
                d,
                "wait",
                r["wait"][t, 0].astype(int).tolist(),
                "sup",
                r["sup"][t, 0].astype(int).tolist(),
            )


def make_env_abs(**kw):
    """The policy commands bends (IK shapes), not rates: the env's default became "rate" in session 10."""
    return make_env("simple", command_mode="absolute", **kw)


if __name__ == "__main__":
    e0 = make_env_abs(safety="monitor")
    print("arm types", e0.agent_types)
    print("reachable [arm, task]", e0.cfg.tasks.names, "\n", np.asarray(e0.reachable).astype(int))
    print(
        "priority",
        np.asarray(e0.task_arrays.priority),
        "durations(steps)",
        [np.array(d) * 4 for d in e0.cfg.tasks.durations],
    )
    print("max_steps", e0.cfg.max_steps, "lower bound steps", e0.cfg.tasks.makespan_lower_bound(4) * 4)
    key = jax.random.key(0)
    which = sys.argv[2].split(",") if len(sys.argv) > 2 else ["gm", "ga", "la"]
    sig = [float(x) for x in sys.argv[3].split(",")] if len(sys.argv) > 3 else [0.0]
    envs = dict(
        gm=lambda: e0,
        ga=lambda: make_env_abs(safety="active"),
        la=lambda: make_env_abs(safety="active", coordinator="learned"),
        lm=lambda: make_env_abs(safety="monitor", coordinator="learned"),
        # the learned coordinator with conflicts going to the nearest arm (EnvConfig.learned_conflicts)
        lan=lambda: make_env_abs(safety="active", coordinator="learned", learned_conflicts="nearest"),
        # ... to the arm that completed the task's previous process, else by index
        lac=lambda: make_env_abs(safety="active", coordinator="learned", learned_conflicts="continuity"),
    )
    for w in which:
        env = envs[w]()
        for s in sig:
            r, dt = run(env, s, key)
            summarize(f"{w} sigma={s} ({dt:.0f}s)", env, r)
