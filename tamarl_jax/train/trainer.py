"""The thin Python driver around the compiled loop: run folder, chunks, progress, checkpoints, evaluation.

    summary = train_run(preset("ta_mappo", "simple"))       # -> runs/ta_mappo-simple-<time>/
    summary = train_run(cfg, resume="runs/ta_mappo-simple-...")

Per chunk (``updates_per_chunk`` compiled updates of every seed at once): metrics are written to
``metrics.jsonl`` and TensorBoard first, then the whole runner state (learner, environments, keys) is
checkpointed, so that a crash loses at most the chunk in flight and ``resume`` continues exactly where
the run stopped: the same numbers as an uninterrupted run. At the end: deterministic evaluation of
every seed (:mod:`.evaluate`), ``summary.json`` (the study's columns, mean and std over seeds) and
``curves.png``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from tamarl_jax.envs.env import make_env
from tamarl_jax.train import config as tc
from tamarl_jax.train.checkpoint import Checkpointer
from tamarl_jax.train.evaluate import episode_table_sums, make_evaluate
from tamarl_jax.train.loop import EPISODE_KEYS, make_mesh, make_train, study_metrics
from tamarl_jax.train.maddpg import MADDPGConfig, make_maddpg
from tamarl_jax.train.mappo import MAPPOConfig, make_mappo
from tamarl_jax.train.masac import MASACConfig, make_masac
from tamarl_jax.train.plots import plot_learning_curves
from tamarl_jax.train.run_dir import MetricsLog, make_run_dir, write_json_atomic

SUMMARY_KEYS = (
    "ent_pct",
    "safint_pct",
    "succ_pct",
    "idle_pct",
    "collision_pct",
    "wait_pct",
    "return",
    "makespan",
    "tasks_completed",
    "max_lk_mean",
    "braid_mean",
)
SUM_KEYS = (*EPISODE_KEYS, "episodes", "success_makespan")


def build(cfg: tc.TrainConfig, devices=None):
    """(env, learner, loop, mesh) of a validated config."""
    tc.validate(cfg)
    env = make_env(cfg.scenario, **tc.env_overrides(cfg))
    mesh = make_mesh(cfg.seeds, cfg.num_envs, devices, cfg.seed_devices)
    data_shards = cfg.data_shards or mesh.shape["data"]
    if data_shards % mesh.shape["data"]:
        raise ValueError(f"data_shards={data_shards} must be a multiple of {mesh.shape['data']} data devices")
    learner = make_learner(cfg, env, data_shards)
    return env, learner, make_train(env, learner, cfg.num_envs, cfg.rollout_steps), mesh


def make_learner(cfg: tc.TrainConfig, env, data_shards: int = 1):
    """The learner of a validated config's algorithm family. MAPPO draws its minibatches within each
    of ``data_shards`` groups of the environment batch; the off-policy learners sample their replay
    memory (replicated per seed) and need no such grouping."""
    lc = cfg.learner
    if isinstance(lc, MAPPOConfig):
        return make_mappo(lc, env, cfg.num_envs, data_shards)
    if isinstance(lc, MASACConfig):
        return make_masac(lc, env)
    if isinstance(lc, MADDPGConfig):
        return make_maddpg(lc, env)
    raise TypeError(f"no learner for a {type(lc).__name__}")


def seed_keys(cfg: tc.TrainConfig) -> jax.Array:
    base = jax.random.key(cfg.seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(np.arange(cfg.seeds))


class Compiled:
    """The jitted, seed-vmapped init / chunk / evaluation of one configuration on one mesh."""

    def __init__(self, cfg: tc.TrainConfig, devices=None):
        self.cfg = cfg
        self.env, self.learner, self.loop, self.mesh = build(cfg, devices)
        shape = jax.eval_shape(jax.vmap(self.loop.init), seed_keys(cfg))
        self.shardings = self.loop.shardings(shape, self.mesh)
        # lax.map, not vmap: a seed-batched orthogonal initialisation becomes one batched LAPACK QR,
        # whose FFI kernel fans out on the CPU thread pool it already runs on and deadlocks on a
        # 2-core machine (seen with jax 0.10.2: every thread waiting). Per-seed QRs run inline.
        self.init = jax.jit(lambda k: jax.lax.map(self.loop.init, k), out_shardings=self.shardings)
        run = lambda r: self.loop.run(r, cfg.updates_per_chunk)
        self.chunk = jax.jit(
            jax.vmap(run),
            in_shardings=(self.shardings,),
            out_shardings=(self.shardings, None),
            donate_argnums=0,
        )
        self._evaluators = {}
        self.evaluate = self.evaluator(cfg.eval_episodes)
        self.like = shape

    def evaluator(self, episodes: int, deterministic: bool = True):
        """The jitted, seed-vmapped evaluation over ``episodes`` episodes (one program per setting)."""
        key = (episodes, deterministic)
        if key not in self._evaluators:
            ev = make_evaluate(self.env, self.learner, episodes, deterministic)
            self._evaluators[key] = jax.jit(jax.vmap(ev))
        return self._evaluators[key]


_COMPILED: dict = {}
_COMPILED_KEEP = 4  # configurations kept per process (each holds its compiled programs)
# Fields that do not change what is compiled.
_NOT_COMPILED = ("run_root", "progress", "video", "seed", "updates", "eval_episodes", "checkpoint_every")


def compiled(cfg: tc.TrainConfig, devices=None) -> Compiled:
    """The :class:`Compiled` of ``cfg`` on ``devices``, built once per process: a resumed run, a
    notebook's or a table's repeated runs of one configuration compile once (jit's cache is tied to
    the function objects, so a fresh ``Compiled`` would trace and compile everything again)."""
    d = tc.to_dict(cfg)
    for k in _NOT_COMPILED:
        d.pop(k)
    ids = tuple(x.id for x in (jax.devices() if devices is None else devices))
    key = (json.dumps(d, sort_keys=True, default=str), ids)
    if key not in _COMPILED:
        while len(_COMPILED) >= _COMPILED_KEEP:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key] = Compiled(cfg, devices)
    c = _COMPILED[key]
    c.cfg = cfg
    c.evaluate = c.evaluator(cfg.eval_episodes)
    return c


def _host(tree):
    return jax.tree.map(np.asarray, jax.device_get(tree))


def chunk_record(cfg: tc.TrainConfig, metrics: dict, num_agents: int, wall: float) -> dict:
    """One metrics.jsonl row from a chunk's stacked per-update metrics ``{k: [S, U]}``: episode
    statistics as ratios of the chunk's sums, learner losses as the chunk's means; one value per seed."""
    m = _host(metrics)
    sums = {k: m[k].sum(axis=1) for k in SUM_KEYS}
    row = {f"train/{k}": v for k, v in study_metrics(sums, num_agents).items()}
    for k, v in m.items():
        if k not in sums and k not in ("nonfinite", "unsettled"):
            row[f"learn/{k}"] = v.mean(axis=1)
    if "coord_entropy" in m and "coord_decision_frac" in m:
        # The coordinator's entropy is 0 wherever it has one allowed choice (most arm-steps), so the mean
        # over all arm-steps says little; per decision point (>= 2 allowed choices), 0 where none came.
        frac = m["coord_decision_frac"].mean(axis=1)
        ent = m["coord_entropy"].mean(axis=1)
        row["learn/coord_entropy_per_decision"] = np.where(frac > 0, ent / np.maximum(frac, 1e-30), 0.0)
    row["train/nonfinite"] = m["nonfinite"].sum(axis=1)
    # physics steps of the chunk whose exact contact solve had not settled (inexact forces; 0 for CG)
    row["train/unsettled_solves"] = m["unsettled"].sum(axis=1)
    row["time/chunk_s"] = wall
    row["time/env_steps_per_s"] = cfg.seeds * cfg.updates_per_chunk * cfg.env_steps_per_update / wall
    return row


# Columns that a seed may leave undefined without anything being wrong: makespan is measured over
# successful episodes only.
CONDITIONAL_KEYS = ("makespan",)


def summarize(per_seed: dict) -> dict:
    """{column: {"mean", "std", "per_seed", "seeds"}} over seeds (std with ddof=0).

    A conditional column (:data:`CONDITIONAL_KEYS`: ``makespan`` where none of a seed's episodes
    succeeded) can be undefined for a seed: that seed's entry is ``None`` (JSON null; JSON has no NaN)
    and it is left out of the mean and std; ``seeds`` counts the seeds that define the column, and
    mean and std are ``None`` where none does. Any other column that is not finite is a fault (a
    diverged seed), so it stays NaN in the mean and std, loudly, instead of being averaged away.
    """
    out = {}
    for k in SUMMARY_KEYS:
        v = np.asarray(per_seed[k], np.float64).reshape(-1)
        ok = np.isfinite(v)
        if k not in CONDITIONAL_KEYS:
            mean, std = float(np.mean(v)), float(np.std(v))
        elif ok.any():
            mean, std = float(np.mean(v[ok])), float(np.std(v[ok]))
        else:
            mean = std = None
        seeds = [float(x) if f else None for x, f in zip(v, ok, strict=True)]
        out[k] = dict(mean=mean, std=std, per_seed=seeds, seeds=int(ok.sum()))
    return out


def format_metric(name: str, m: dict) -> str:
    """One line of a summary for the terminal: mean +- std, the seeds that define it, per seed."""
    num = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731  (NaN prints as nan)
    n = len(m["per_seed"])
    of = "" if m["seeds"] == n else f" over {m['seeds']} of {n} seeds"
    if m["mean"] is not None and not np.isfinite(m["mean"]):
        of = f" (not finite in {n - m['seeds']} of {n} seeds)"
    seeds = ", ".join(map(num, m["per_seed"]))
    return f"{name:>16}: {num(m['mean']):>8} +- {num(m['std'])}{of}  (per seed {seeds})"


def _progress(total: int, initial: int, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(
        total=total, initial=initial, unit="step", unit_scale=True, disable=not enabled, dynamic_ncols=True
    )


def train_run(
    cfg: tc.TrainConfig,
    resume: str | Path | None = None,
    run_dir: str | Path | None = None,
    devices=None,
    stop_after: int | None = None,
    extend_to: int | None = None,
) -> dict | None:
    """Train ``cfg`` (or continue the run in ``resume``) and return the evaluation summary.

    ``stop_after``: stop (as if killed) after that many chunks of this call, before evaluation, and
    return None: what the resume tests use to interrupt a run at a checkpoint.

    ``extend_to``: with ``resume``, raise the run's ``updates`` to this many (never lower) and train
    on from its last checkpoint. Nothing compiled depends on ``updates`` and a chunk's randomness
    lives in the saved state, so the extended run's curve is the one a run started with that many
    updates would have drawn; the earlier final evaluation stays in ``metrics.jsonl`` and
    ``summary.json`` is rewritten after the new one.
    """
    if extend_to is not None and resume is None:
        raise ValueError("extend_to continues a saved run: pass resume as well")
    if resume is not None:
        run = Path(resume)
        saved = json.loads((run / "config.json").read_text())
        cfg = tc.validate(tc.from_dict(saved))
        if extend_to is not None:
            if extend_to < cfg.updates:
                raise ValueError(
                    f"extend_to={extend_to} is below the run's updates={cfg.updates}; runs only grow"
                )
            cfg = dataclasses.replace(cfg, updates=extend_to)
            write_json_atomic(run / "config.json", tc.to_dict(cfg))
    else:
        cfg = tc.validate(cfg)
        run = Path(run_dir) if run_dir is not None else make_run_dir(cfg.run_root, cfg.algo, cfg.scenario)
        run.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run / "config.json", tc.to_dict(cfg))
    c = compiled(cfg, devices)
    n = c.env.num_agents
    steps_per_chunk = cfg.updates_per_chunk * cfg.env_steps_per_update  # per seed
    ckpt = Checkpointer(run)
    start_chunk, runner = 0, None
    if resume is not None and ckpt.latest_step() is not None:
        runner, meta = ckpt.restore(None, c.like)
        runner = jax.device_put(runner, c.shardings)
        start_chunk = int(meta["chunk"]) + 1
    if runner is None:
        runner = c.init(seed_keys(cfg))
    log = MetricsLog(run, resume_step=start_chunk * steps_per_chunk if resume is not None else None)
    total = cfg.num_chunks * steps_per_chunk * cfg.seeds
    bar = _progress(total, start_chunk * steps_per_chunk * cfg.seeds, cfg.progress)
    try:
        for chunk in range(start_chunk, cfg.num_chunks):
            t0 = time.perf_counter()
            runner, metrics = c.chunk(runner)
            jax.block_until_ready(metrics)
            row = chunk_record(cfg, metrics, n, time.perf_counter() - t0)
            step = (chunk + 1) * steps_per_chunk
            if np.any(row["train/nonfinite"] > 0):
                raise FloatingPointError(
                    f"non-finite obs or rewards in chunk {chunk} (per seed {row['train/nonfinite']}); "
                    "rerun with --env debug=True to locate them"
                )
            log.write(step, row)
            if (chunk + 1) % cfg.checkpoint_every == 0 or chunk + 1 == cfg.num_chunks:
                ckpt.save(step, runner, dict(chunk=chunk, env_steps=step, time=time.time()))
            bar.update(cfg.seeds * steps_per_chunk)
            done_here = chunk + 1 - start_chunk
            if stop_after is not None and done_here >= stop_after and chunk + 1 < cfg.num_chunks:
                return None
            fmt = lambda k, row=row: "-" if np.all(np.isnan(row[k])) else f"{np.nanmean(row[k]):.3g}"
            bar.set_postfix(
                ret=fmt("train/return"),
                succ=fmt("train/succ_pct"),
                ent=fmt("train/ent_pct"),
                sps=f"{row['time/env_steps_per_s']:.3g}",
            )
        bar.close()
        key = jax.random.fold_in(jax.random.key(cfg.seed), 10_000)
        per_ep = _host(c.evaluate(runner.learner, jax.random.split(key, cfg.seeds)))
        per_seed = study_metrics(episode_table_sums(per_ep), n)
        summary = dict(
            algo=cfg.algo,
            scenario=cfg.scenario,
            seeds=cfg.seeds,
            eval_episodes=cfg.eval_episodes,
            env_steps_per_seed=cfg.num_chunks * steps_per_chunk,
            device=str(jax.devices()[0].device_kind),
            metrics=summarize(per_seed),
        )
        write_json_atomic(run / "summary.json", summary)
        log.write(cfg.num_chunks * steps_per_chunk, {f"eval/{k}": per_seed[k] for k in SUMMARY_KEYS})
    finally:
        bar.close()
        log.close()
        ckpt.close()
    plot_learning_curves(run)
    summary["run_dir"] = str(run)
    return summary
