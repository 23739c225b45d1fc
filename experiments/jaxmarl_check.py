"""Issue #4's check against a peer: our MAPPO against JaxMARL's own MAPPO on MPE ``simple_spread``.

    python experiments/jaxmarl_check.py --total-steps 2000000 --seeds 3 --json jaxmarl_check.json
    python experiments/jaxmarl_check.py --side peer --peer-parallel --json peer.json   # one side only
    python experiments/jaxmarl_check.py --merge ours.json peer.json --json both.json  # table of both

(a) **Ours**: :func:`tamarl_jax.train.loop.make_train` and :func:`tamarl_jax.train.mappo.make_mappo`,
unchanged, on JaxMARL's ``MPE_simple_spread_v3`` through :mod:`tamarl_jax.adapters.jaxmarl`, all
seeds in one compiled program (``vmap``), as our trainer runs them.

(b) **Peer**: JaxMARL's baseline ``baselines/MAPPO/mappo_rnn_mpe.py`` with its hydra config
``mappo_homogenous_rnn_mpe.yaml``, from a snapshot of JaxMARL's repository extracted *outside our
package* into the ignored ``.peer/jaxmarl/`` (never committed; see ``--peer-dir``). It runs as a
subprocess per seed with hydra command-line overrides of ``TOTAL_TIMESTEPS`` and ``SEED`` only
(``NUM_ENVS`` / ``NUM_STEPS`` are restated at their config's values, 16 and 128); every other
hyperparameter is the baseline's own. The baseline logs through ``wandb.log`` from an io_callback
once per update; a stand-in ``wandb`` module (written to a temporary folder and put first on the
subprocess's ``PYTHONPATH``) appends each logged dict to a JSONL file, so wandb need not be installed.

Apples to apples: the same env (discrete actions, 3 agents, 26-step episodes), the same action space
(both sample a categorical over MPE's 5 actions: JaxMARL's MPE MAPPO baseline is discrete only, it
sizes its actor with ``action_space(...).n``), the same rollout shape (16 envs x 128 steps per
update, so the same number of updates for a budget) and the same number of env steps, 3 seeds.
Steps are vectorised env steps (one step of one environment, all agents), both sides' unit.

The return compared is the same quantity on both sides: an episode's sum over agents of their
rewards (JaxMARL's ``MPELogWrapper`` logs N x each agent's return, averaged over agents), from the
*training* episodes (stochastic policies). The baseline logs, per update, the mean over its 16 envs of
the latest finished episode; ours, the mean of every episode that ended during the update. "Final
return" = the mean of those per-update values over the last ``--window`` (default 10%) of the
updates, per seed; the table gives mean and std over seeds.

Our learner's hyperparameters (:data:`OURS`): every one that both implementations have is set to
the baseline's config (learning rate 2e-3, entropy, epochs, minibatches, clip, gradient norm, gamma,
lambda, relu, width 128), and our switches that the baseline lacks are off (value and observation
normalisation; see :data:`OURS` for what value normalisation did here). What cannot be switched stays
ours, as documented in :mod:`~tamarl_jax.train.mappo`: feed-forward MLPs where the baseline has a
GRU, a constant learning rate where the baseline anneals it linearly to 0, Huber value loss,
advantages normalised over the whole batch, bootstrapping through the time limit where the baseline
treats it as a termination. ``--ours KEY=VALUE`` overrides any field (e.g. ``--ours value_norm=True``).

Wall time: ours includes compilation (one program for all seeds); the peer's is per subprocess
(python start, imports, compilation, run), summed over seeds when they run one after another.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

# One GPU is shared by our process and the peer's subprocesses: allocate on demand (JAX preallocates
# 75% of the GPU memory by default, which would leave a subprocess none).
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# isort: off
import tamarl_jax  # noqa: F401  (the XLA CPU flag, before jax)

# isort: on
import jax
import numpy as np

from tamarl_jax.train.run_dir import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
ENV_NAME = "MPE_simple_spread_v3"
NUM_ENVS, ROLLOUT_STEPS = 16, 128  # the baseline config's NUM_ENVS and NUM_STEPS
PEER_SCRIPT = Path("baselines/MAPPO/mappo_rnn_mpe.py")
# Every hyperparameter that both implementations have takes the baseline's value
# (mappo_homogenous_rnn_mpe.yaml: LR 2e-3, ENT_COEF 0.01, UPDATE_EPOCHS 4, NUM_MINIBATCHES 4,
# CLIP_EPS 0.2, MAX_GRAD_NORM 0.5, GAMMA 0.99, GAE_LAMBDA 0.95; its layers are 128 wide with relu);
# the switches the baseline lacks are off (value and observation normalisation). Measured on the
# CPU at 410k steps: with value normalisation on, a constant 2e-3 diverged (the mean return target
# ran from -46 to +4000 though every MPE reward is <= 0, and the return fell to -150) until the
# critic's outputs were preserved across moves of the statistics (PopArt, c28fe4a); with that,
# `--ours value_norm=True` gave -51.99 +- 0.48 (3 seeds) and this config -52.95 +- 0.66. The
# recorded check keeps this config (value normalisation off), the one the peer table was made with.
OURS = dict(
    action_dist="categorical",
    actor_lr=2e-3,
    critic_lr=2e-3,
    entropy_coef=0.01,
    epochs=4,
    minibatches=4,
    clip_eps=0.2,
    max_grad_norm=0.5,
    gamma=0.99,
    gae_lambda=0.95,
    activation="relu",
    actor_hidden=(128, 128),
    critic_hidden=(128, 128),
    value_norm=False,
    obs_norm=False,
)
WANDB_SHIM = '''"""wandb stand-in for JaxMARL's baseline (written by experiments/jaxmarl_check.py)."""
import json, os
import numpy as np

def init(*args, **kwargs):
    return None

def log(data, *args, **kwargs):
    row = {k: float(np.mean(v)) for k, v in data.items()}
    with open(os.environ["PEER_LOG"], "a") as f:
        f.write(json.dumps(row) + "\\n")

def finish(*args, **kwargs):
    return None
'''


def summarise(curves: np.ndarray, steps_per_update: int, window: float) -> dict:
    """Per-update returns ``[S, U]`` -> final return per seed (mean of the last ``window`` share of
    updates), its mean and std over seeds, the untrained (first-update) return and the curve."""
    u = curves.shape[1]
    k = max(1, int(round(window * u)))
    final = curves[:, -k:].mean(axis=1)
    return dict(
        updates=u,
        env_steps=u * steps_per_update,
        final_window_updates=k,
        final_return=dict(per_seed=final.tolist(), mean=float(final.mean()), std=float(final.std())),
        first_update_return=float(curves[:, 0].mean()),
        curve=dict(env_steps=((np.arange(u) + 1) * steps_per_update).tolist(), ret=curves.tolist()),
    )


# ---------------------------------------------------------------------- (a) ours
def run_ours(total_steps: int, seeds: list[int], window: float, overrides: dict) -> dict:
    from tamarl_jax.adapters.jaxmarl import make_jaxmarl_env
    from tamarl_jax.train.loop import make_train
    from tamarl_jax.train.mappo import make_mappo, mappo_config

    cfg = mappo_config(**{**OURS, **overrides})
    env = make_jaxmarl_env(ENV_NAME)
    loop = make_train(env, make_mappo(cfg, env, NUM_ENVS), NUM_ENVS, ROLLOUT_STEPS)
    updates = total_steps // loop.env_steps_per_update
    if updates < 1:
        raise SystemExit(f"--total-steps {total_steps} is less than one update ({loop.env_steps_per_update})")
    keys = jax.vmap(jax.random.key)(np.asarray(seeds, np.uint32))
    t0 = time.perf_counter()
    train = jax.jit(jax.vmap(lambda k: loop.train(k, updates)[1]))
    compiled = train.lower(keys).compile()
    t1 = time.perf_counter()
    metrics = jax.block_until_ready(compiled(keys))
    t2 = time.perf_counter()
    m = jax.device_get(metrics)
    curves = m["episode_return"] / np.maximum(m["episodes"], 1)  # [S, U]: every update ends >= 16 episodes
    if not np.all(m["episodes"] > 0) or np.any(m["nonfinite"]):
        raise RuntimeError("an update ended no episode, or non-finite values appeared")
    out = summarise(curves, loop.env_steps_per_update, window)
    out.update(
        name="ours: tamarl_jax MAPPO (MLP) via adapter",
        seeds=seeds,
        wall_s=t2 - t0,
        compile_s=t1 - t0,
        run_s=t2 - t1,
        run_s_per_update=(t2 - t1) / updates,
        config=asdict(cfg),
        num_envs=NUM_ENVS,
        rollout_steps=ROLLOUT_STEPS,
    )
    return out


# ---------------------------------------------------------------------- (b) peer
def peer_command(script: Path, total_steps: int, seed: int, run_dir: Path) -> list[str]:
    overrides = [
        f"TOTAL_TIMESTEPS={total_steps}",
        f"SEED={seed}",
        f"NUM_ENVS={NUM_ENVS}",
        f"NUM_STEPS={ROLLOUT_STEPS}",
        "WANDB_MODE=disabled",
        f"hydra.run.dir={run_dir}",
        "hydra.output_subdir=null",
        "hydra/job_logging=disabled",
        "hydra/hydra_logging=disabled",
    ]
    return [sys.executable, str(script), *overrides]


def run_peer(total_steps: int, seeds: list[int], window: float, peer_dir: Path, parallel: bool) -> dict:
    script = peer_dir / PEER_SCRIPT
    if not script.exists():
        raise SystemExit(
            f"{script} not found: extract JaxMARL's baselines/MAPPO/{{mappo_rnn_mpe.py,config/}} from a "
            "snapshot of github.com/FLAIROx/JaxMARL into --peer-dir (an ignored folder, never committed)"
        )
    tmp = Path(tempfile.mkdtemp(prefix="jaxmarl_peer_"))
    (tmp / "shim" / "wandb").mkdir(parents=True)
    (tmp / "shim" / "wandb" / "__init__.py").write_text(WANDB_SHIM)

    def start(seed: int) -> subprocess.Popen:
        env = dict(os.environ, PEER_LOG=str(tmp / f"seed{seed}.jsonl"), PYTHONUNBUFFERED="1")
        inherited = [str(Path(p).resolve()) for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        env["PYTHONPATH"] = os.pathsep.join([str(tmp / "shim"), *inherited])  # absolute: cwd changes
        cmd = peer_command(script, total_steps, seed, tmp / f"hydra{seed}")
        with open(tmp / f"seed{seed}.out", "w") as out:
            return subprocess.Popen(cmd, cwd=script.parent, env=env, stdout=out, stderr=subprocess.STDOUT)

    walls = []  # per seed when sequential; one number (all seeds) when parallel
    t0 = time.perf_counter()
    if parallel:  # seeds share the GPU; each process allocates on demand (set at the top, inherited)
        procs = [start(s) for s in seeds]
        for p in procs:
            p.wait()
        walls.append(time.perf_counter() - t0)
    else:
        procs = []
        for s in seeds:
            t = time.perf_counter()
            procs.append(start(s))
            procs[-1].wait()
            walls.append(time.perf_counter() - t)
    curves = []
    for seed, p in zip(seeds, procs, strict=True):
        if p.returncode != 0:
            tail = (tmp / f"seed{seed}.out").read_text()[-3000:]
            raise RuntimeError(f"peer seed {seed} failed (exit {p.returncode}):\n{tail}")
        rows = [json.loads(x) for x in (tmp / f"seed{seed}.jsonl").read_text().splitlines()]
        curves.append([r["returns"] for r in rows])
    lengths = {len(c) for c in curves}
    if len(lengths) != 1 or not lengths.pop():
        raise RuntimeError(
            f"peer runs logged different or zero numbers of updates: {[len(c) for c in curves]}"
        )
    out = summarise(np.asarray(curves, np.float64), NUM_ENVS * ROLLOUT_STEPS, window)
    commit = peer_dir / "COMMIT"
    out.update(
        name="peer: JaxMARL MAPPO baseline (GRU), mappo_rnn_mpe.py",
        seeds=seeds,
        wall_s=float(sum(walls)),
        wall_s_per_seed=None if parallel else walls,
        parallel=parallel,
        command=peer_command(script, total_steps, seeds[0], Path("<tmp>")),
        peer_commit=commit.read_text().strip() if commit.exists() else None,
        logs=str(tmp),
    )
    return out


# ---------------------------------------------------------------------- table
def table(result: dict) -> str:
    lines = [
        f"MPE {ENV_NAME}, {result.get('device', '?')}; final return = mean of the last "
        f"{int(100 * result['window'])}% of updates' training-episode returns (sum over agents)",
        "",
        "| side | final return (mean +- std over seeds) | seeds | env steps / seed | first update | "
        "wall s (all seeds) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for side in ("ours", "peer"):
        r = result.get(side)
        if r is None:
            continue
        f = r["final_return"]
        lines.append(
            f"| {r['name']} | {f['mean']:.2f} +- {f['std']:.2f} | {len(r['seeds'])} | {r['env_steps']} | "
            f"{r['first_update_return']:.2f} | {r['wall_s']:.1f}{' parallel' if r.get('parallel') else ''} |"
        )
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--total-steps", type=int, default=2_000_000, help="env steps per seed, both sides")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--side", choices=("both", "ours", "peer"), default="both")
    ap.add_argument("--window", type=float, default=0.1, help="share of the last updates averaged")
    ap.add_argument("--peer-dir", type=Path, default=ROOT / ".peer" / "jaxmarl")
    ap.add_argument("--peer-parallel", action="store_true", help="run the peer's seeds at the same time")
    ap.add_argument("--ours", action="append", default=[], metavar="KEY=VALUE", help="MAPPOConfig override")
    ap.add_argument("--merge", nargs="+", type=Path, help="print the table of earlier --json outputs")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)

    if args.merge:
        result = {}
        for p in args.merge:
            result.update({k: v for k, v in json.loads(p.read_text()).items() if v is not None})
    else:
        overrides = {}
        for kv in args.ours:
            k, _, v = kv.partition("=")
            try:
                overrides[k] = ast.literal_eval(v)
            except (ValueError, SyntaxError):
                overrides[k] = v
        seeds = list(range(args.seeds))
        result = dict(
            env=ENV_NAME,
            jax=jax.__version__,
            total_steps_requested=args.total_steps,
            window=args.window,
            command=" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        )
        try:
            import jaxmarl

            result["jaxmarl"] = jaxmarl.__version__
        except ImportError:
            pass
        if args.side in ("both", "peer"):  # first, while our process holds no GPU memory
            print(f"peer: {len(seeds)} seeds x {args.total_steps} steps ...", file=sys.stderr, flush=True)
            result["peer"] = run_peer(args.total_steps, seeds, args.window, args.peer_dir, args.peer_parallel)
            print(f"peer: done in {result['peer']['wall_s']:.0f} s", file=sys.stderr, flush=True)
        if args.side in ("both", "ours"):
            print(f"ours: {len(seeds)} seeds x {args.total_steps} steps ...", file=sys.stderr, flush=True)
            result["ours"] = run_ours(args.total_steps, seeds, args.window, overrides)
            print(f"ours: done in {result['ours']['wall_s']:.0f} s", file=sys.stderr, flush=True)
        result["device"] = f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind}"
    print(table(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(args.json, result, indent=1)
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
