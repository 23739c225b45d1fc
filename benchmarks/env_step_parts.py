"""Where the environment step's time goes: its parts, each timed alone at the same batch.

    python benchmarks/env_step_parts.py --scenario complex --batch 16384     # GPU
    python benchmarks/env_step_parts.py --scenario simple --batch 32         # CPU, about 3 minutes

``benchmarks/env_step.py`` splits a step into physics and the rest (the ``overhead``). This script
splits the rest. Each row is a ``jit(scan(vmap(part)))`` over ``--steps`` control steps from the same
B states (B resets advanced by ``--warm`` random steps, so that tasks, braid words and commands are
not all at their initial values), the part's output folded into the carry so that XLA can neither
drop it nor hoist it out of the loop:

- ``step``: ``env.step`` with the safety layer active and ``env_step.FULL_HOOKS`` (the ``full`` row of
  ``env_step.py``);
- ``physics``: the env's command path and ``substeps`` ``mjx.step`` (``env_step.physics_program``);
- ``safety``: ``safety_filter`` alone (active): its forward kinematics of the commanded shape (the
  closed-form chain of ``tamarl_jax.envs.kinematics`` since 2026-12-17; ``mjx.kinematics`` before),
  second topology pass, braid prediction, blame and concurrency cap;
- ``kinematics``: ``mjx.kinematics`` alone (what the safety prediction ran before the closed form);
- ``topology``: ``topology_features`` on the current centerlines;
- ``observe``: observations and global states (``env._observe``), noise included;
- ``auto_reset``: drawing fresh episodes (``env._fresh``) and the tree-select of ``env.step`` over
  the whole state, with episodes ending at the rate of one per ``max_steps`` steps;
- ``braid``: the tips' braid letters and their insertion into the reduced word.

``ms/step`` is the fastest of ``--repeats`` calls divided by ``--steps``; ``share`` = that over the
``step`` row's (always timed, first: its program also makes the start states). The parts
overlap (``safety`` contains a ``topology``) and XLA
fuses differently inside the whole step, so the shares need not add up to 1 - physics.
"""

from __future__ import annotations

import argparse
import time

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax
import jax.numpy as jnp
from _cli import parse_overrides
from env_step import FULL_HOOKS, physics_program
from jax import lax
from mujoco import mjx

from tamarl_jax.envs import make_env, scene
from tamarl_jax.envs.safety import safety_filter
from tamarl_jax.topology import append_reduced, braid_letters, topology_features
from tamarl_jax.train.run_dir import write_json_atomic

PARTS = ("step", "physics", "safety", "kinematics", "topology", "observe", "auto_reset", "braid")


def _fold(acc, tree):
    """acc + a scalar that depends on every leaf of ``tree`` (keeps the part alive in the scan)."""
    return acc + sum(jnp.sum(jnp.asarray(x, jnp.float32)) * 0.0 for x in jax.tree.leaves(tree))


def part_program(env, part: str, batch: int, steps: int):
    """run((states, acc), key) -> ((states, acc), key) for one part; the states stay fixed except in
    ``step`` and ``physics``."""
    idx, st, cfg = env.index, env._st, env.cfg

    def per_env(s, k, t):
        """The part on one environment's state ``s`` at scan step ``t`` with key ``k``."""
        eps = 1e-6 * t.astype(jnp.float32)  # step-dependent input: nothing to hoist
        if part == "safety":
            prev = s.info["prev_commands"]
            cmd = prev + 0.05 * jax.random.normal(k, prev.shape) * jnp.asarray(env.action_mask)
            ts = s.info["task"]
            busy = ts.arm_task >= 0
            tk = env.task_arrays
            prio = jnp.where(busy, tk.priority[jnp.maximum(ts.arm_task, 0)] + 1, 0)
            return safety_filter(cfg.safety, idx, s.data, cmd, prev, prio, st.link_radius,
                                 s.info["word"], s.info["topology"], cfg.topology_impl)  # fmt: skip
        if part == "kinematics":
            return mjx.kinematics(env.mjx_model, s.data.replace(qpos=s.data.qpos + eps)).site_xpos
        if part == "topology":
            lines = scene.centerlines(s.data, idx) + eps
            return topology_features(lines, scene.centerline_mask(idx), impl=cfg.topology_impl)
        if part == "observe":
            return env._observe(s.data, s.info, k)
        if part == "braid":
            tips = scene.tip_positions(s.data, idx)
            moved = tips + 0.02 * jax.random.normal(k, tips.shape)
            letters, _ = braid_letters(tips[:, :2], moved[:, :2], cfg.braid_axis_angle)
            return append_reduced(s.info["word"], letters, max_letters=8)
        raise ValueError(part)

    if part == "step":

        def body(c, k):
            s, acc = c
            a = jax.vmap(env.sample_action)(jax.random.split(k, batch))
            return (jax.vmap(env.step)(s, a), acc), None

    elif part == "auto_reset":

        def body(c, k):
            s, acc = c
            k1, k2 = jax.random.split(k)
            fresh = jax.vmap(env._fresh)(jax.random.split(k1, batch))
            finished = jax.random.bernoulli(k2, 1.0 / cfg.max_steps, (batch,))
            sel = lambda a, b: jnp.where(finished.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
            s = s.replace(data=jax.tree.map(sel, fresh.data, s.data), obs=sel(fresh.obs, s.obs),
                          global_state=sel(fresh.global_state, s.global_state),
                          info=jax.tree.map(sel, {**fresh.info, "reward_terms": s.info["reward_terms"]},
                                            s.info))  # fmt: skip
            return (s, acc), None

    else:

        def body(c, kt):
            s, acc = c
            k, t = kt
            out = jax.vmap(per_env, in_axes=(0, 0, None))(s, jax.random.split(k, batch), t)
            return (s, _fold(acc, out)), None

    def run(carry, key):
        k_next, k_steps = jax.random.split(key)
        ks = jax.random.split(k_steps, steps)
        xs = ks if part in ("step", "auto_reset") else (ks, jnp.arange(steps))
        carry, _ = lax.scan(body, carry, xs)
        return carry, k_next

    return run


def main(argv=None) -> list[dict]:
    gpu = jax.default_backend() != "cpu"
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="complex" if gpu else "simple")
    ap.add_argument("--batch", type=int, default=16384 if gpu else 32)
    ap.add_argument("--steps", type=int, default=10 if gpu else 3, help="control steps per timed call")
    ap.add_argument("--warm", type=int, default=20, help="random steps before the states are used")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    ap.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="EnvConfig overrides")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    env = make_env(args.scenario, safety="active", **{**FULL_HOOKS, **parse_overrides(args.env)})
    b = args.batch
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), b))
    device = f"{jax.default_backend()}:{jax.devices()[0].device_kind}"
    print(f"# {device}, jax {jax.__version__}; {args.scenario}, batch {b}, {args.steps} control steps per "
          f"call, best of {args.repeats}; states after {args.warm} random steps; topology_impl "
          f"{env.cfg.topology_impl}; overrides {args.env}", flush=True)  # fmt: skip
    print(f"{'part':>11} {'compile s':>9} {'ms/step':>9} {'share':>6}", flush=True)

    def compile_part(part, carry):
        run = (
            physics_program(env, b, args.steps)
            if part == "physics"
            else part_program(env, part, b, args.steps)
        )
        t0 = time.perf_counter()
        exe = jax.jit(run).lower(carry, jax.random.key(2)).compile()
        return exe, time.perf_counter() - t0

    # The step program (compiled once) also advances the resets to the states every part starts from.
    step_exe, step_compile = compile_part("step", (s, jnp.zeros(())))
    out = (s, jnp.zeros(())), jax.random.key(1)
    for _ in range(-(-args.warm // args.steps)):
        out = step_exe(*out)
    s = jax.block_until_ready(out[0][0])
    rows, t_step = [], None
    for part in ("step",) + tuple(p for p in args.parts if p != "step"):
        carry = (s.data, s.info["prev_commands"]) if part == "physics" else (s, jnp.zeros(()))
        exe, compile_s = (step_exe, step_compile) if part == "step" else compile_part(part, carry)
        out = jax.block_until_ready(exe(carry, jax.random.key(2)))
        best = float("inf")
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out = jax.block_until_ready(exe(*out))
            best = min(best, time.perf_counter() - t0)
        ms = 1e3 * best / args.steps
        t_step = ms if part == "step" else t_step
        share = ms / t_step if t_step else None
        rows.append(dict(scenario=args.scenario, batch=b, part=part, steps=args.steps, compile_s=compile_s,
                         ms_per_step=ms, share=share, device=device, jax=jax.__version__))  # fmt: skip
        sh = "-" if share is None else f"{100 * share:.0f}%"
        print(f"{part:>11} {compile_s:>9.1f} {ms:>9.3f} {sh:>6}", flush=True)
        del exe, out
    if args.json:
        write_json_atomic(args.json, rows, indent=1)
    return rows


if __name__ == "__main__":
    main()
