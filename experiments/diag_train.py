"""Diagnostic: short CPU training of a preset, then an instrumented rollout of the trained policy
(deterministic and stochastic): per task done fraction and completion step, which arm did each
process, per-arm idle / waiting / stuck assignments, coordinator decision points.

    python experiments/diag_train.py --minutes 8 [--algo ta_mappo] [--learner key=val ...] [--env key=val ...]
    python experiments/diag_train.py --run runs/ta_mappo-simple-... --seed-index 2   # a saved run's seed
"""

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tamarl_jax.envs import coordinator as co
from tamarl_jax.train import config as tc
from tamarl_jax.train.trainer import Compiled, seed_keys

ap = argparse.ArgumentParser()
ap.add_argument("--algo", default="ta_mappo")
ap.add_argument("--minutes", type=float, default=8)
ap.add_argument("--num-envs", type=int, default=32)
ap.add_argument("--rollout-steps", type=int, default=32)
ap.add_argument("--max-chunks", type=int, default=100)
ap.add_argument("--learner", nargs="*", default=[])
ap.add_argument("--env", nargs="*", default=[])
ap.add_argument("--eval-envs", type=int, default=32)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--run", default=None, help="instrument this run's last checkpoint instead of training")
ap.add_argument("--seed-index", type=int, default=0, help="with --run: which of its seeds")
a = ap.parse_args()
if a.seed_index and a.run is None:
    ap.error("--seed-index picks a seed of a saved run: pass --run as well")
p = tc.preset(a.algo, "simple", gpu=False)
lo = {k: tc.parse_literal(v) for k, v in (s.split("=") for s in a.learner)}
cfg = dataclasses.replace(
    p,
    seeds=1,
    seed=a.seed,
    num_envs=a.num_envs,
    rollout_steps=a.rollout_steps,
    updates_per_chunk=10,
    env=dict(s.split("=") for s in a.env),
    learner=dataclasses.replace(p.learner, **lo),
    progress=False,
)
if a.run is not None:
    cfg = tc.from_dict(json.loads((Path(a.run) / "config.json").read_text()))
    if not 0 <= a.seed_index < cfg.seeds:
        ap.error(f"--seed-index {a.seed_index}: the run has seeds 0..{cfg.seeds - 1}")
print("config", json.dumps(tc.to_dict(cfg), default=str))
sys.stdout.flush()
c = Compiled(cfg)
env, learner = c.env, c.learner
if a.run is not None:
    from tamarl_jax.train.checkpoint import Checkpointer

    with Checkpointer(a.run) as ckpt:
        step = ckpt.latest_step()
        runner, _ = ckpt.restore(step, c.like)
    print(f"run {a.run}: checkpoint at {step} env steps per seed, seed index {a.seed_index}")
else:
    runner = c.init(seed_keys(cfg))
t0 = time.time()
chunks = 0
while a.run is None and time.time() - t0 < a.minutes * 60 and chunks < a.max_chunks:
    runner, m = c.chunk(runner)
    chunks += 1
    m = jax.device_get(m)
    sums = {
        k: float(np.sum(m[k]))
        for k in m
        if k
        in ("episodes", "tasks_completed", "success", "idle_arm_steps", "pending_arm_steps", "episode_return")
    }
    ep = max(sums.get("episodes", 0), 1)
    learn = {
        k: float(np.mean(v))
        for k, v in m.items()
        if k in ("coord_entropy", "action_std", "approx_kl", "entropy")
    }
    print(
        f"chunk {chunks} t={time.time() - t0:.0f}s steps={chunks * 10 * cfg.env_steps_per_update} episodes={sums.get('episodes')} "  # noqa: E501
        f"tasks/ep={sums.get('tasks_completed', 0) / ep:.3f} succ={sums.get('success', 0) / ep:.3f} ret/ep={sums.get('episode_return', 0) / ep:.1f} {learn}"  # noqa: E501
    )
    sys.stdout.flush()

ls = jax.tree.map(lambda x: x[a.seed_index], runner.learner)
B, S = a.eval_envs, env.cfg.max_steps
reach = jnp.asarray(env.reachable)


def rollout(det, key):
    es = jax.vmap(env.reset)(jax.random.split(key, B))

    def body(es, k):
        act = learner.policy(ls, es, k, det)
        n = jax.vmap(env.step)(es, act)
        i = n.info
        ts = i["task"]
        ts0 = es.info["task"]
        navail = jnp.sum(
            (ts0.arm_task < 0)[:, :, None]
            & jax.vmap(co.ready_processes, (0, None))(ts0, env.task_arrays)[:, None, :]
            & reach[None],
            -1,
        )
        rec = dict(
            done=n.done,
            trunc=n.truncated,
            tasks=n.metrics["tasks_completed"],
            task_end=i["task_end"],
            prog=i["progressing"],
            wait=i["waiting"],
            sup=i["suppressed"],
            idle=i["idle"],
            arm_task=ts.arm_task,
            process=ts.process,
            navail=navail,
            choice=act.assign,
            pre_arm_task=ts0.arm_task,
            pre_process=ts0.process,
            dist=jnp.linalg.norm(
                n.data.site_xpos[:, env.index.tip_site_ids][:, :, None]
                - i["target_pos"][:, None, jnp.asarray(env.cfg.task_targets)],
                axis=-1,
            ),
        )
        return n, rec

    _, r = jax.lax.scan(body, es, jax.random.split(key, S))
    return jax.device_get(r)


names = env.cfg.tasks.names
for det in (True, False):
    r = jax.jit(lambda k, det=det: rollout(det, k))(jax.random.key(123))
    end = np.argmax(r["done"] | r["trunc"], axis=0)
    b = np.arange(B)
    # The step that ends an episode returns the auto-reset state, so per-task state is read one step
    # earlier; in an episode that ended in success the final step completed what was still open.
    succ = r["done"][end, b]
    te = r["task_end"][np.maximum(end - 1, 0), b]
    te = np.where((te < 0) & succ[:, None], end[:, None], te)
    out = dict(
        deterministic=det,
        tasks_mean=float(r["tasks"][end, b].mean()),
        success=float(succ.mean()),
    )
    out["task_done_frac"] = {names[t]: float((te[:, t] >= 0).mean()) for t in range(len(names))}
    out["task_end_median"] = {
        names[t]: (float(np.median(te[te[:, t] >= 0, t])) if (te[:, t] >= 0).any() else None)
        for t in range(len(names))
    }
    # who did each (task, process): arm assigned when the process index advanced
    who = {}
    for e in range(B):
        for s in range(1, int(end[e]) + 1):
            for t in range(len(names)):
                if r["process"][s, e, t] > r["process"][s - 1, e, t]:
                    arm = (
                        int(np.nonzero(r["pre_arm_task"][s, e] == t)[0][0])
                        if (r["pre_arm_task"][s, e] == t).any()
                        else -1
                    )
                    key = f"{names[t]}.{int(r['process'][s - 1, e, t])}"
                    who.setdefault(key, {}).setdefault(arm, 0)
                    who[key][arm] += 1
        if succ[e]:  # the final step completed the processes still assigned one step before it
            for i_arm, t in enumerate(r["arm_task"][end[e] - 1, e]):
                if t >= 0:
                    key = f"{names[t]}.{int(r['process'][end[e] - 1, e, t])}"
                    who.setdefault(key, {}).setdefault(i_arm, 0)
                    who[key][i_arm] += 1
    out["process_done_by_arm"] = {k: who[k] for k in sorted(who)}
    # assignments held at the end of the episode that never completed: (arm, task, process, final dist)
    stuck = {}
    for e in np.nonzero(~succ)[0]:
        s = int(end[e]) - 1
        for i_arm, t in enumerate(r["arm_task"][s, e]):
            if t >= 0:
                k = f"arm{i_arm}->{names[t]}.{int(r['process'][s, e, t])}"
                stuck.setdefault(k, []).append(round(float(r["dist"][s, e, i_arm, t]), 3))
    out["assignments_open_at_end(final_dist_m)"] = {
        k: (len(v), float(np.median(v))) for k, v in stuck.items()
    }
    m = np.arange(S)[:, None] <= end[None, :]
    for k in ("prog", "wait", "sup", "idle"):
        out[k + "_per_arm"] = [round(float(r[k][..., i][m].mean()), 3) for i in range(env.num_agents)]
    na = r["navail"][m]
    out["arm_steps_with_2plus_choices_frac"] = [
        round(float((na[..., i] >= 2).mean()), 5) for i in range(env.num_agents)
    ]
    print(json.dumps(out))
    sys.stdout.flush()
