"""Physics benchmark of the generated scenes: MJX against MuJoCo's C engine on the same machine.

    python benchmarks/env.py                                  # CPU: batches 32 128; GPU: 1024 4096 16384
    python benchmarks/env.py --scenarios simple --batches 16384 --json $OUT/env_gpu.json

For every scenario, arm-obstacle contacts on and off, and batch size B it times

- ``mjx``: ``jit(scan(vmap(physics.step)))`` over B environments for ``--steps`` physics steps (the
  env's physics step: ``mjx.step`` with the scene's ``solver_loop``, unrolled by default; ``--sweep
  solver_loop=while`` times stock ``mjx.step``) (float32, the
  device jax runs on); ``compile s`` is the time from tracing to an executable (trace + lower + XLA
  compile), with JAX's persistent compilation cache off unless ``--cache``;
- ``c-rollout``: the same model, initial state (``qpos0``, at rest) and controls stepped by MuJoCo's C
  engine through ``mujoco.rollout`` (float64) on ``os.cpu_count()`` threads, one ``MjData`` per thread,
  the reference a user would otherwise pick; batches larger than ``--c-chunk`` run in chunks of it (to
  bound the state output held in memory; the chunks' times add up).

Every environment holds its own random section commands (uniform within the limits), the same in both
engines. Physics steps/s = B x steps / the fastest of ``--repeats`` timed calls (more while they add up to
less than ``--min-time`` seconds) after one warm-up call; each call continues from the state the previous
one left. ``speedup`` is mjx over c-rollout for the same
scenario, contacts and batch. Environment (control) steps with topology and safety come with the env.

Compilation dominates CPU runs: 15-30 s per program on 2 cores (12 programs by default) against seconds
of stepping, so a default CPU run takes about 5 minutes; ``--batches 32`` halves it. ``--compile-workers
2`` compiles two programs at a time before anything is timed: on the 2-core CPU that cut the wall time by
15-25% but made each program's compile s 40-70% longer (contention), so the default is 1 and the column
is a clean compile time. The header records the load average before and after, since other work on the
machine slows both engines; the last column, ``others``, is the CPU cores that *other* processes kept
busy while the row was timed (from /proc/stat less this process's own CPU time): on the 2-core machine,
``others`` near 1 means c-rollout's two threads effectively had one core.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import importlib.metadata
import os
import platform
import sys
import time

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from _cli import parse_overrides
from mujoco import mjx, rollout

from tamarl_jax.envs import physics, scene
from tamarl_jax.train.run_dir import write_json_atomic

COLUMNS = (
    ("scenario", 8), ("options", 24), ("contacts", 8), ("batch", 6), ("engine", 9), ("compile s", 9),
    ("physics steps/s", 15), ("speedup", 7), ("others", 6), ("pen. mm", 7),
)  # fmt: skip


def _commands(index: scene.SceneIndex, batch: int, seed: int) -> np.ndarray:
    """[B, nu] actuator ctrl of random section commands within the limits (same for both engines)."""
    rng = np.random.default_rng(seed)
    cmd = rng.uniform(-1, 1, (batch,) + index.command_limit.shape) * index.command_limit
    return np.asarray(scene.section_commands_to_ctrl(cmd, index), np.float64)


# --------------------------------------------------------------------------- MJX
def lower_mjx(model: mujoco.MjModel, batch: int, steps: int, cfg: scene.SceneConfig):
    """(lowered jit(scan(vmap(physics.step))) for [B] environments with ``cfg``'s physics options, its
    batched data maker, lower s)."""
    mx = mjx.put_model(model)

    def make(ctrl):
        return jax.vmap(lambda c: mjx.make_data(mx).replace(ctrl=c))(ctrl)

    def run(d):
        def body(d, _):
            return jax.vmap(lambda x: physics.scene_step(mx, x, cfg))(d), None

        return jax.lax.scan(body, d, None, length=steps)[0]

    t0 = time.perf_counter()
    shapes = jax.eval_shape(make, jax.ShapeDtypeStruct((batch, model.nu), jnp.float32))
    lowered = jax.jit(run).lower(shapes)
    return lowered, jax.jit(make), time.perf_counter() - t0


def _compile(lowered, lower_s: float):
    """(executable, lower s + XLA compile s)."""
    t0 = time.perf_counter()
    exe = lowered.compile()
    return exe, lower_s + time.perf_counter() - t0


def best_of(call, repeats: int, min_time: float, max_calls: int = 100) -> float:
    """Fastest of ``repeats`` timed calls, or of more while their total is under ``min_time`` seconds.

    The minimum over several calls is the least disturbed by other work on the machine; short calls
    (small batches on CPU) get more samples.
    """
    times = [call()]
    while len(times) < max_calls and (len(times) < repeats or sum(times) < min_time):
        times.append(call())
    return min(times)


def time_mjx(compiled, make, ctrl: np.ndarray, repeats: int, min_time: float) -> tuple[float, dict]:
    """(best seconds per call, extras) of a compiled MJX rollout from the given ctrl [B, nu]."""
    d = jax.block_until_ready(make(jnp.asarray(ctrl, jnp.float32)))
    d = jax.block_until_ready(compiled(d))  # warm-up

    def call() -> float:
        nonlocal d
        t0 = time.perf_counter()
        d = jax.block_until_ready(compiled(d))
        return time.perf_counter() - t0

    best = best_of(call, repeats, min_time)
    contact = getattr(getattr(d, "_impl", None), "contact", None)
    slots = int(contact.dist.shape[-1]) if contact is not None else -1
    dist = np.asarray(contact.dist) if slots > 0 else np.zeros((1, 0))
    active = int((dist < 0).sum(-1).max()) if slots > 0 else 0
    # deepest penetration at the end of the last call (a solver-fidelity check when options change)
    depth_mm = float(max(0.0, -dist.min()) * 1e3) if slots > 0 else 0.0
    extras = dict(contact_slots=slots, max_active_contacts=active, max_penetration_mm=depth_mm,
                  finite=bool(np.isfinite(d.qpos).all()))  # fmt: skip
    return best, extras


# --------------------------------------------------------------------------- C engine
def time_c_rollout(
    model: mujoco.MjModel,
    ctrl: np.ndarray,
    steps: int,
    repeats: int,
    min_time: float,
    nthread: int,
    chunk: int,
) -> tuple[float, dict]:
    """(best seconds for all B environments, extras) of ``mujoco.rollout`` on ``nthread`` threads."""
    batch = ctrl.shape[0]
    d = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, d, x0, spec)
    datas = [mujoco.MjData(model) for _ in range(max(1, nthread))]  # one MjData per thread
    chunk = min(chunk, batch)
    state = np.empty((chunk, steps, x0.size))  # output, reused by every chunk
    sens = np.empty((chunk, steps, model.nsensordata))
    starts = [np.tile(x0, (min(chunk, batch - s), 1)) for s in range(0, batch, chunk)]
    finite = True
    with rollout.Rollout(nthread=nthread if nthread > 1 else 0) as pool:

        def call() -> float:  # seconds spent in the C engine, over all chunks
            nonlocal starts, finite
            total = 0.0
            for k, s in enumerate(range(0, batch, chunk)):
                n = starts[k].shape[0]
                u = np.ascontiguousarray(np.broadcast_to(ctrl[s : s + n, None, :], (n, steps, model.nu)))
                t0 = time.perf_counter()
                out, _ = pool.rollout(
                    model, datas, starts[k], u, nstep=steps, state=state[:n], sensordata=sens[:n],
                )  # fmt: skip
                total += time.perf_counter() - t0
                starts[k] = out[:, -1].copy()  # the next call continues from here, as MJX does
                finite &= bool(np.isfinite(starts[k]).all())
            return total

        call()  # warm-up (thread pool start, first touches of memory)
        best = best_of(call, repeats, min_time)
    return best, dict(nthread=len(datas), finite=finite)


# --------------------------------------------------------------------------- driver
def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "cpu"


def _cpu_busy_s() -> float | None:
    """Busy CPU seconds of the whole machine since boot (Linux /proc/stat), None elsewhere."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = v
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


class OtherCPU:
    """Context manager: ``cores`` = mean CPU cores used by other processes during the block (or None)."""

    cores: float | None = None

    def __enter__(self):
        self._t, self._busy, self._own = time.perf_counter(), _cpu_busy_s(), sum(os.times()[:2])
        return self

    def __exit__(self, *exc):
        busy = _cpu_busy_s()
        if busy is not None and self._busy is not None:
            wall = time.perf_counter() - self._t
            own = sum(os.times()[:2]) - self._own
            self.cores = max(0.0, (busy - self._busy - own) / wall)


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def header(args, device: str) -> dict:
    v = importlib.metadata.version
    meta = dict(
        device=device,
        devices=jax.device_count(),
        host=platform.node(),
        cpu_count=os.cpu_count(),
        python=platform.python_version(),
        jax=jax.__version__,
        jaxlib=v("jaxlib"),
        mujoco=mujoco.__version__,
        mujoco_mjx=v("mujoco-mjx"),
        numpy=np.__version__,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        date=datetime.datetime.now().isoformat(timespec="seconds"),
        steps=args.steps,
        repeats=args.repeats,
        min_time_s=args.min_time,
        compile_workers=args.compile_workers,
        compilation_cache=bool(args.cache),
        overrides=args.overrides,
        loadavg_start=_loadavg(),
    )
    return meta


def _row_line(r: dict) -> str:
    comp = "-" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
    speed = "-" if r["speedup"] is None else f"{r['speedup']:.2f}x"
    other = "-" if r["other_cores"] is None else f"{r['other_cores']:.2f}"
    rate = f"{r['steps_per_s']:,.0f}"
    pen = f"{r['max_penetration_mm']:.1f}" if "max_penetration_mm" in r else "-"
    vals = (r["scenario"], r["options"], r["contacts"], r["batch"], r["engine"], comp, rate, speed, other,
            pen)  # fmt: skip
    return " ".join(f"{str(x):>{w}}" for x, (_, w) in zip(vals, COLUMNS, strict=True))


def save_rows(args, meta: dict, rows: list[dict], complete: bool = False) -> dict:
    """``{meta, rows, complete}``, written to ``--json`` (atomically) after every case and at the end,
    so that a run stopped by a time limit keeps its finished cases (``complete`` false)."""
    out = dict(meta=meta, rows=rows, complete=complete)
    if args.json:
        write_json_atomic(args.json, out, indent=1)
    return out


def main(argv=None) -> dict:
    gpu = jax.default_backend() != "cpu"
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=list(scene.STUDY_SCENARIOS))
    ap.add_argument("--batches", type=int, nargs="+", default=[1024, 4096, 16384] if gpu else [32, 128])
    ap.add_argument("--contacts", nargs="+", default=["on", "off"], choices=["on", "off"])
    ap.add_argument("--steps", type=int, default=100 if gpu else 25, help="physics steps per timed call")
    ap.add_argument("--repeats", type=int, default=5 if gpu else 3, help="timed calls (best kept)")
    ap.add_argument("--min-time", type=float, default=1.0, help="more calls while their total is shorter")
    ap.add_argument("--engines", nargs="+", default=["mjx", "c-rollout"], choices=["mjx", "c-rollout"])
    ap.add_argument("--compile-workers", type=int, default=1, help="programs compiled at a time")
    ap.add_argument("--c-threads", type=int, default=os.cpu_count(), help="mujoco.rollout threads")
    ap.add_argument("--c-chunk", type=int, default=2048, help="environments per mujoco.rollout call")
    ap.add_argument("--cache", action="store_true", help="keep JAX's persistent compilation cache on")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="SceneConfig overrides")
    ap.add_argument("--sweep", nargs="+", default=["default"], metavar="K=V[,K=V]",
                    help="option sets, each timed as its own case on top of --set ('default': none), e.g. "
                         "--sweep default jacobian=dense solver=Newton,iterations=1")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write {meta, rows} to this JSON file")
    args = ap.parse_args(argv)
    args.overrides = parse_overrides(args.set)
    sweep = {label: parse_overrides([] if label == "default" else label.split(",")) for label in args.sweep}
    if not args.cache:
        jax.config.update("jax_enable_compilation_cache", False)

    dev = jax.devices()[0]
    device = f"{dev.platform}:{_cpu_name() if dev.platform == 'cpu' else dev.device_kind}"
    meta = header(args, device)
    print(
        f"# {device} ({meta['devices']} visible), {meta['cpu_count']} CPU cores, host {meta['host']}, "
        f"{meta['date']}\n# jax {meta['jax']}, jaxlib {meta['jaxlib']}, mujoco {meta['mujoco']}, "
        f"mujoco-mjx {meta['mujoco_mjx']}, numpy {meta['numpy']}, python {meta['python']}\n"
        f"# XLA_FLAGS={meta['xla_flags']!r}; {args.steps} physics steps per call, best of {args.repeats} "
        f"(or more, to fill {args.min_time} s) after a warm-up\n# c-rollout on {args.c_threads} threads; "
        f"compile {args.compile_workers} at a time, persistent cache {'on' if args.cache else 'off'}; "
        f"overrides {args.overrides}; load average {meta['loadavg_start']}",
        flush=True,
    )

    cases = []  # (scenario, options label, contacts, batch, model, index, scene config)
    for name in args.scenarios:
        for label, opts in sweep.items():
            for c in args.contacts:
                opts_all = {**args.overrides, **opts}
                cfg = scene.make_scene_config(name, arm_obstacle_contacts=c == "on", **opts_all)
                model, index = scene.build_model(cfg)
                cases += [(name, label, c, b, model, index, cfg) for b in args.batches]

    compiled = {}  # (scenario, options, contacts, batch) -> (executable, data maker, compile s)
    if "mjx" in args.engines and args.compile_workers > 1:  # all compiles first, several at a time
        t_all = time.perf_counter()
        print(f"# compiling {len(cases)} MJX programs, {args.compile_workers} at a time", file=sys.stderr)
        with concurrent.futures.ThreadPoolExecutor(args.compile_workers) as pool:
            futures = {}
            for name, label, c, b, model, _, cfg in cases:
                # tracing holds the GIL: serial
                lowered, make, lower_s = lower_mjx(model, b, args.steps, cfg)
                futures[name, label, c, b] = (pool.submit(_compile, lowered, lower_s), make)
            for key, (fut, make) in futures.items():
                exe, secs = fut.result()
                compiled[key] = (exe, make, secs)
        print(f"# compiled in {time.perf_counter() - t_all:.0f} s wall", file=sys.stderr, flush=True)

    print(" ".join(f"{name:>{w}}" for name, w in COLUMNS), flush=True)
    rows = []
    for name, label, c, b, model, index, cfg in cases:
        ctrl = _commands(index, b, args.seed)
        base = dict(scenario=name, options=label, contacts=c, batch=b, steps=args.steps, nv=model.nv,
                    nu=model.nu, device=device)  # fmt: skip
        pair = {}
        if "c-rollout" in args.engines:
            with OtherCPU() as other:
                sec, extra = time_c_rollout(
                    model, ctrl, args.steps, args.repeats, args.min_time, args.c_threads, args.c_chunk
                )
            extra["other_cores"] = other.cores
            rate = b * args.steps / sec
            pair["c-rollout"] = dict(base, engine="c-rollout", compile_s=None, steps_per_s=rate, speedup=None,
                                     **extra)  # fmt: skip
        if "mjx" in args.engines:
            key = (name, label, c, b)
            if key not in compiled:  # one at a time: compile right before timing
                lowered, make, lower_s = lower_mjx(model, b, args.steps, cfg)
                exe, secs = _compile(lowered, lower_s)
                compiled[key] = (exe, make, secs)
            exe, make, comp = compiled[key]
            with OtherCPU() as other:
                sec, extra = time_mjx(exe, make, ctrl, args.repeats, args.min_time)
            extra["other_cores"] = other.cores
            rate = b * args.steps / sec
            ref = pair.get("c-rollout")
            pair["mjx"] = dict(base, engine="mjx", compile_s=comp, steps_per_s=rate,
                               speedup=rate / ref["steps_per_s"] if ref else None, **extra)  # fmt: skip
            del compiled[key]  # free the executable
        for eng in ("mjx", "c-rollout"):
            if eng in pair:
                rows.append(pair[eng])
                print(_row_line(pair[eng]), flush=True)
        save_rows(args, meta, rows)
    bad = [f"{r['scenario']}/{r['options']}/{r['contacts']}/{r['batch']}/{r['engine']}" for r in rows
           if not r["finite"]]  # fmt: skip
    if bad:
        print(f"# WARNING: non-finite state in {bad}", flush=True)
    meta["loadavg_end"] = _loadavg()
    print(f"# load average at the end {meta['loadavg_end']} (1, 5, 15 min; {meta['cpu_count']} cores)")
    return save_rows(args, meta, rows, complete=True)


if __name__ == "__main__":
    main()
