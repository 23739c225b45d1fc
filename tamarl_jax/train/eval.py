"""Deterministic evaluation of a finished (or interrupted) run: ``make eval RUN=runs/...``.

    python -m tamarl_jax.train.eval runs/ta_mappo-simple-... [--episodes 100] [--video] [--stochastic]
    python -m tamarl_jax.train.eval runs/ta_mappo-simple-... --safety monitor --env obs_noise=0.01

Restores the run's latest checkpoint, runs ``--episodes`` fresh episodes per seed with the mean
action (``--stochastic``: sampled), and writes ``eval-<checkpoint step>.json`` into the run folder:
the study's columns per seed and their mean and std (``--stochastic``: ``eval-<step>-stochastic.json``,
so that neither overwrites the other). ``--video`` renders seed 0's first episode to
``eval-<step>.mp4`` (the same suffixes; headless MuJoCo rendering, see :mod:`tamarl_jax.envs.render`).

Its episodes are drawn from their own key (the run's seed folded with 20000), not the one of the
trainer's final evaluation (10000): ``make eval`` is a second, independent sample of episodes, so
its numbers differ from ``summary.json``'s by sampling noise. Run twice, it gives the same numbers.

``--safety`` and ``--env key=value`` evaluate the trained policy in a changed environment (the safety
layer only monitoring, sensor noise, actuator faults: what a component or a robustness study asks);
the file is then ``eval-<step>-<key>=<value>....json`` and records the overrides. The run's own
config is not touched.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from tamarl_jax.train import config as tc
from tamarl_jax.train.checkpoint import Checkpointer
from tamarl_jax.train.evaluate import episode_table_sums
from tamarl_jax.train.loop import study_metrics
from tamarl_jax.train.run_dir import write_json_atomic
from tamarl_jax.train.trainer import Compiled, compiled, format_metric, summarize


def _episode_qpos(c: Compiled, learner_state, key, deterministic: bool) -> np.ndarray:
    """qpos [T, nq] of one episode of seed 0 (until it ends), for rendering."""
    env, learner = c.env, c.learner
    k_reset, k_run = jax.random.split(key)

    def body(carry, k):
        es, ended = carry
        action = learner.policy(learner_state, es, k, deterministic)
        nxt = jax.vmap(env.step)(es, action)
        return (nxt, ended | nxt.done[0] | nxt.truncated[0]), (es.data.qpos[0], ended)

    es = jax.vmap(env.reset)(jax.random.split(k_reset, 1))
    steps = env.cfg.max_steps
    _, (qpos, ended) = jax.jit(lambda es: jax.lax.scan(body, (es, False), jax.random.split(k_run, steps)))(es)
    qpos, ended = np.asarray(qpos), np.asarray(ended)
    return qpos[~ended]


def evaluate_run(
    run: str | Path,
    episodes: int = 100,
    video: bool = False,
    deterministic: bool = True,
    safety: str | None = None,
    env: dict[str, str] | None = None,
) -> dict:
    run = Path(run)
    if not (run / "config.json").exists():
        raise FileNotFoundError(f"{run} is not a run folder (no config.json)")
    cfg = tc.from_dict(json.loads((run / "config.json").read_text()))
    env = dict(env or {})
    overrides = ({} if safety is None else {"safety": safety}) | env
    if overrides:
        strings = {**cfg.env, **{k: str(v) for k, v in env.items()}}  # TrainConfig.env holds strings
        cfg = tc.validate(dataclasses.replace(cfg, safety=safety or cfg.safety, env=strings))
    c = compiled(cfg)  # the training process's programs where this runs in it (tests, notebooks)
    with Checkpointer(run) as ckpt:
        step = ckpt.latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {run / 'checkpoints'}: nothing to evaluate")
        runner, _ = ckpt.restore(step, c.like)
    ev = c.evaluator(episodes, deterministic)
    key = jax.random.fold_in(jax.random.key(cfg.seed), 20_000)
    per_ep = jax.tree.map(np.asarray, ev(runner.learner, jax.random.split(key, cfg.seeds)))
    per_seed = study_metrics(episode_table_sums(per_ep), c.env.num_agents)
    out = dict(run=str(run), checkpoint_step=step, episodes=episodes, deterministic=deterministic,
               overrides=overrides, device=str(jax.devices()[0].device_kind),
               metrics=summarize(per_seed))  # fmt: skip
    # A stochastic evaluation is its own file: it must not overwrite the deterministic one.
    tag = "".join(f"-{k}={v}" for k, v in sorted(overrides.items()))
    tag += "" if deterministic else "-stochastic"
    write_json_atomic(run / f"eval-{step}{tag}.json", out)
    if video:
        from tamarl_jax.envs import render

        seed0 = jax.tree.map(lambda x: x[0], runner.learner)
        qpos = _episode_qpos(c, seed0, key, deterministic)
        frames = render.render_frames(c.env.mj_model, qpos)
        fps = round(1 / c.env.cfg.scene.control_dt)
        out["video"] = str(render.write_video(frames, run / f"eval-{step}{tag}.mp4", fps=fps))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a run folder, runs/<algo>-<scenario>-<time>")
    ap.add_argument("--episodes", type=int, default=100, help="episodes per seed")
    ap.add_argument("--video", action="store_true", help="render seed 0's first episode to MP4")
    ap.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    ap.add_argument("--safety", choices=tc.SAFETY_MODES, default=None, help="evaluate with this safety mode")
    ap.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="EnvConfig overrides")
    args = ap.parse_args(argv)
    bad = [a for a in args.env if "=" not in a]
    if bad:
        ap.error(f"--env takes KEY=VALUE pairs, got {bad}")
    env = dict(a.split("=", 1) for a in args.env)
    try:
        out = evaluate_run(args.run, args.episodes, args.video, not args.stochastic, args.safety, env)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    for k, v in out["metrics"].items():
        print(format_metric(k, v))
    if "video" in out:
        print("video:", out["video"])
    return out


if __name__ == "__main__":
    import tamarl_jax  # noqa: F401

    main()
