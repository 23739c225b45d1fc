"""Which MJX routines do one physics step's GPU kernels belong to, and what does each cost? (not a test)

    # on the GPU: the wall time without ncu, then the optimized HLO of jit(scan(vmap(physics.step)))
    # and one profiled call under ncu (application-only: ncu's default also follows the compiler's
    # child processes and segfaulted; boost clock, as the timed runs)
    python3 benchmarks/physics_kernels.py run --scenario simple --json $OUT/plain.json
    ncu --target-processes application-only --apply-rules no --clock-control none \\
        --profile-from-start off --metrics gpu__time_duration.sum --csv \\
        python3 benchmarks/physics_kernels.py run --scenario simple --batch 16384 --hlo $OUT/hlo.txt.gz \\
        --json $OUT/ncu.json > $OUT/ncu.csv
    # anywhere: GPU time and kernel count per routine; the scatters left in a dump (any device's)
    python3 benchmarks/physics_kernels.py summarize $OUT/hlo.txt.gz $OUT/ncu.csv --meta $OUT/ncu.json \\
        --wall $OUT/plain.json --json $OUT/kernels.json
    python3 benchmarks/physics_kernels.py scatters $OUT/hlo.txt.gz
    python3 benchmarks/physics_kernels.py top $OUT/hlo.txt.gz $OUT/ncu.csv  # the largest kernels

Why: ``benchmarks/physics_phases.py`` times prefixes of the step, which says how much each phase adds
but not which of its routines, nor how much of a phase is kernels launched one after another (every
level of MJX's tree scans is its own small kernel). Here each MJX routine of the step (kinematics,
com_pos, crb, factor_m, collision, make_constraint, com_vel, passive, rne, solve_m, the contact solve,
euler, ...) is wrapped in a ``jax.named_scope`` while the step is traced, so the optimized HLO's
``op_name`` of every fusion names the routines it came from; ncu measures each kernel's GPU time; the
summary joins the two by kernel name. ``run`` also times the call: wall time minus the kernels' summed
time is what launches and gaps between kernels cost, from a run without ncu (``--wall``): under ncu
every launch is slower even outside the profiled region.

Only the call between ``cudaProfilerStart`` and ``cudaProfilerStop`` is profiled (ncu's
``--profile-from-start off``), on the state reached after ``--warm`` physics steps of random section
commands (arms pressing on the casing; stepped by the same program, so one compile), as in
``physics_phases.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import ctypes
import dataclasses
import functools
import glob
import gzip
import io
import json
import os
import re
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

# Routines wrapped in a named scope while the step is traced: (module, attribute, scope name). Nested
# calls (solve_m inside euler, mul_m inside the contact solve) show as a chain, e.g. "euler>solve_m".
# physics.step installs mass_matrix's routines over smooth's/support's while it traces (reading them
# from mass_matrix then), so those are wrapped at their source too.
ROUTINES = (
    ("smooth", "kinematics"), ("smooth", "com_pos"), ("smooth", "crb"), ("smooth", "factor_m"),
    ("smooth", "solve_m"), ("smooth", "transmission"), ("smooth", "com_vel"), ("smooth", "rne"),
    ("smooth", "tendon"), ("smooth", "tendon_bias"), ("support", "mul_m"), ("support", "jac"),
    ("passive", "passive"), ("collision_driver", "collision"), ("constraint", "make_constraint"),
    ("sensor", "sensor_pos"), ("sensor", "sensor_vel"), ("sensor", "sensor_acc"),
    ("mass_matrix", "factor_m"), ("mass_matrix", "solve_m"), ("mass_matrix", "mul_m"),
    ("contact_solver", "solve", "contact_solve"),
)  # fmt: skip
# Scopes MJX names itself (forward.py's named_scope) and ours: kept in the chains too.
KNOWN = {r[-1] for r in ROUTINES} | {
    "fwd_position", "fwd_velocity", "fwd_actuation", "fwd_acceleration", "solve", "euler", "_advance",
    "_integrate_pos",
}  # fmt: skip


@contextlib.contextmanager
def scoped_routines():
    """While inside, each routine of ``ROUTINES`` runs inside ``jax.named_scope(<its scope name>)``.

    Wraps whatever the module holds when entered; ``physics.step``'s own swaps, entered while it
    traces, read the wrapped ``mass_matrix`` and ``contact_solver`` functions."""
    import jax
    from mujoco.mjx._src import collision_driver, constraint, passive, sensor, smooth, support

    from tamarl_jax.envs import contact_solver, mass_matrix, physics

    mods = dict(smooth=smooth, support=support, passive=passive, collision_driver=collision_driver,
                constraint=constraint, sensor=sensor, mass_matrix=mass_matrix,
                contact_solver=contact_solver)  # fmt: skip
    names: dict[str, dict] = defaultdict(dict)
    for mod_name, attr, *scope in ROUTINES:
        fn = getattr(mods[mod_name], attr)

        @functools.wraps(fn)  # physics.step checks its swaps were called by their __name__
        def wrapped(*args, _fn=fn, _name=(scope or [attr])[0], **kwargs):
            with jax.named_scope(_name):
                return _fn(*args, **kwargs)

        names[mod_name][attr] = wrapped
    with contextlib.ExitStack() as stack:
        for mod_name, attrs in names.items():
            stack.enter_context(physics._patched(mods[mod_name], **attrs))
        yield


def _loaded_libs(stem: str) -> list[str]:
    """Paths of the shared libraries named ``stem*`` that this process has loaded (Linux)."""
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if stem in line}
    except OSError:
        return []
    return sorted(p for p in paths if os.path.basename(p).startswith(stem))


def _profiler():
    """(start, stop, which) for ncu's ``--profile-from-start off``, or None.

    The CUDA runtime that JAX loaded (read from the process's memory map: JAX's CUDA 13 wheels keep it
    under ``nvidia/cu13``, CUDA 12's under ``nvidia/cuda_runtime``), whose ``cudaProfilerStart`` binds
    the device's primary context, JAX's; else the driver's ``cuProfilerStart`` with that context pushed.
    Either returns 0 when it worked; the caller checks."""
    candidates = _loaded_libs("libcudart.so")
    for p in sys.path:
        candidates += glob.glob(os.path.join(p, "nvidia", "*", "lib", "libcudart.so*"))
    for c in candidates:
        try:
            lib = ctypes.CDLL(c)
        except OSError:
            continue
        return lib.cudaProfilerStart, lib.cudaProfilerStop, c
    try:
        cuda = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return None
    ctx = ctypes.c_void_p()
    if cuda.cuDevicePrimaryCtxRetain(ctypes.byref(ctx), 0) or cuda.cuCtxPushCurrent(ctx):
        return None
    return cuda.cuProfilerStart, cuda.cuProfilerStop, "libcuda.so.1"


def run(args) -> dict:
    # isort: off
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

    # isort: on
    import jax
    import jax.numpy as jnp
    from _cli import parse_overrides
    from env import _commands, best_of
    from mujoco import mjx

    from tamarl_jax.envs import physics, scene
    from tamarl_jax.train.run_dir import write_json_atomic

    jax.config.update("jax_enable_compilation_cache", False)
    cfg = scene.make_scene_config(args.scenario, **parse_overrides(args.set))
    model, index = scene.build_model(cfg)
    mx = mjx.put_model(model)
    ctrl = jnp.asarray(_commands(index, args.batch, args.seed), jnp.float32)
    d0 = jax.jit(jax.vmap(lambda c: mjx.make_data(mx).replace(ctrl=c)))(ctrl)

    def rollout(d):
        step = lambda y: physics.scene_step(mx, y, cfg)  # noqa: E731
        return jax.lax.scan(lambda c, _: (jax.vmap(step)(c), None), d, None, length=args.steps)[0]

    with scoped_routines():  # physics.step enters its own swaps while tracing, over these
        lowered = jax.jit(rollout).lower(d0)
    t0 = time.perf_counter()
    exe = lowered.compile()
    compile_s = time.perf_counter() - t0
    if args.hlo:  # the profiled run's; the timing-only run without ncu needs none
        with gzip.open(args.hlo + ".tmp", "wt") as f:
            f.write(exe.as_text())
        os.replace(args.hlo + ".tmp", args.hlo)
    d = d0
    for _ in range(max(1, -(-args.warm // args.steps))):  # the warm-up steps, by the program itself
        d = exe(d)
    state = {"d": jax.block_until_ready(d)}

    def call() -> float:
        t = time.perf_counter()
        state["d"] = jax.block_until_ready(exe(state["d"]))
        return time.perf_counter() - t

    wall = best_of(call, args.repeats, 1.0)
    prof = _profiler() if jax.default_backend() == "gpu" else None
    started = prof[0]() if prof else None
    call()
    stopped = prof[1]() if prof else None
    profiled = bool(prof) and started == 0 and stopped == 0
    dev = jax.devices()[0]
    out = dict(device=f"{dev.platform}:{dev.device_kind}", jax=jax.__version__, scenario=args.scenario,
               batch=args.batch, steps=args.steps, warm=args.warm, solver_loop=cfg.solver_loop,
               mass_ops=physics.resolve_mass_ops(cfg.mass_ops),
               scatters=cfg.scatters, tree_scans=cfg.tree_scans, point_jacobians=cfg.point_jacobians,
               compile_s=compile_s, call_s=wall,
               us_per_env_step=wall / (args.steps * args.batch) * 1e6, profiled_region=profiled,
               profiler=prof[2] if prof else None, profiler_rc=[started, stopped])  # fmt: skip
    print(f"# {out}", file=sys.stderr, flush=True)  # stdout is ncu's CSV
    if args.json:
        write_json_atomic(args.json, out)
    return out


# ------------------------------------------------------------------------------------------ summary
_KERNEL_OPS = (
    "fusion|custom-call|copy|transpose|sort|scatter|gather|reduce|dynamic-update-slice|"
    "dynamic-slice|concatenate|select-and-scatter"
)
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?\b(" + _KERNEL_OPS + r")\(")
_OPNAME = re.compile(r'op_name="([^"]*)"')
_COMP = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_CALLS = re.compile(r"calls=%?([\w.\-]+)")
_COMMENT = re.compile(r"/\*.*?\*/")


def scope_chain(op_name: str) -> str:
    """'jit(rollout)/while/body/vmap(...)/fwd_position/kinematics/mul' -> 'fwd_position>kinematics'."""
    parts = [p for p in re.split(r"/", op_name) if p in KNOWN]
    return ">".join(parts) or "(other)"


@dataclasses.dataclass
class _Hlo:
    """One pass over an optimized HLO dump: per computation, the scope chains of its instructions and
    how many there are; per top-level instruction, the computation it calls, its own chain and its
    output shape."""

    chains: dict[str, list[str]]
    sizes: dict[str, int]
    instrs: dict[str, tuple[str | None, str, str]]


def _walk_hlo(text: str) -> _Hlo:
    chains: dict[str, list[str]] = defaultdict(list)
    sizes: dict[str, int] = defaultdict(int)
    instrs: dict[str, tuple[str | None, str, str]] = {}
    current = None
    for line in text.splitlines():
        m = _COMP.match(line)
        # a computation's header has no "=" before its body's "{" (the /*index=N*/ comments of a long
        # parameter list aside: missing those put every fusion of 6+ parameters into the one before)
        if m and "=" not in _COMMENT.sub("", line).split("{")[0]:
            current = m.group(1)
            continue
        op = _OPNAME.search(line)
        if current is not None:
            sizes[current] += "=" in line
            if op:
                chains[current].append(scope_chain(op.group(1)))
        im = _INSTR.match(line)
        if im:
            calls = _CALLS.search(line)
            own = scope_chain(op.group(1)) if op else "(other)"
            shape = line.split("=", 1)[1].split()[0]
            instrs[im.group(1)] = (calls.group(1) if calls else None, own, shape)
    return _Hlo(chains, sizes, instrs)


def hlo_scopes(text: str | _Hlo) -> dict[str, str]:
    """{instruction name: scope chain} for every top-level instruction that launches a kernel.

    A fusion's scope is the most common chain among the instructions of its fused computation (its
    own metadata is its root's, which for a multi-output fusion is a tuple without one)."""
    hlo = _walk_hlo(text) if isinstance(text, str) else text
    out = {}
    for name, (called, own, _) in hlo.instrs.items():
        chains = [c for c in hlo.chains.get(called, []) if c != "(other)"] if called else []
        # ties go to the chain met first (max over a set would break them by string hash, which
        # changes from run to run)
        out[name] = Counter(chains).most_common(1)[0][0] if chains else own
    return out


_UNITS = {"ns": 1e-3, "nsecond": 1e-3, "us": 1.0, "usecond": 1.0, "ms": 1e3, "msecond": 1e3}


def _kernel_key(name: str) -> str:
    return re.sub(r"[.\-]", "_", name)


def _ncu_rows(csv_path: str) -> list[dict]:
    opener = gzip.open if csv_path.endswith(".gz") else open
    with opener(csv_path, "rt") as f:
        lines = [ln for ln in f if ln.startswith('"')]  # ncu's CSV rows; its own log lines start with ==
    return list(csv.DictReader(io.StringIO("".join(lines))))


def _kernel_us(row: dict) -> float:
    return float(row["Metric Value"].replace(",", "")) * _UNITS[row["Metric Unit"]]


def top_kernels(hlo_path: str, csv_path: str, steps: int = 2, n: int = 25) -> list[dict]:
    """The ``n`` kernels with the most GPU time: per step, their scope, the instruction count of the
    fused computation they run and their output shape. Why: a loop fusion of ~1,000 instructions
    whose output is a reassembled [nv, B] array is the sign of recomputation that session 31's
    profile found in the mass-matrix solve (and that ``mass_ops="unrolled_barrier"`` removed)."""
    with gzip.open(hlo_path, "rt") as f:
        hlo = _walk_hlo(f.read())
    scopes = {_kernel_key(k): v for k, v in hlo_scopes(hlo).items()}
    launches = {_kernel_key(k): (called, shape) for k, (called, _, shape) in hlo.instrs.items()}
    us: dict[str, float] = defaultdict(float)
    count: dict[str, int] = defaultdict(int)
    for r in _ncu_rows(csv_path):
        if r.get("Metric Name") == "gpu__time_duration.sum":
            key = _kernel_key(r["Kernel Name"].split("(")[0].strip())
            us[key] += _kernel_us(r)
            count[key] += 1
    total = sum(us.values())
    out = []
    for key in sorted(us, key=lambda k: -us[k])[:n]:
        called, shape = launches.get(key, (None, "?"))
        out.append(dict(kernel=key, us_per_step=us[key] / steps, share=us[key] / total,
                        launches_per_step=count[key] / steps, scope=scopes.get(key, "(library kernel)"),
                        instructions=hlo.sizes.get(called, 0) if called else 0, shape=shape))  # fmt: skip
    print(f"{'us/step':>8} {'share':>6} {'n/step':>6} {'scope':>36} {'instrs':>6}  kernel, output shape")
    for k in out:
        print(f"{k['us_per_step']:8.1f} {100 * k['share']:5.1f}% {k['launches_per_step']:6.1f} "
              f"{k['scope']:>36} {k['instructions']:6d}  {k['kernel']}, {k['shape'][:50]}")  # fmt: skip
    return out


def summarize(hlo_path: str, csv_path: str, meta: dict | None = None, wall: dict | None = None) -> dict:
    with gzip.open(hlo_path, "rt") as f:
        scopes = {_kernel_key(k): v for k, v in hlo_scopes(f.read()).items()}
    rows = _ncu_rows(csv_path)
    per_scope: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    unmatched: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    kernels = 0
    for r in rows:
        if r.get("Metric Name") != "gpu__time_duration.sum":
            continue
        name, t = r["Kernel Name"], _kernel_us(r)
        key = _kernel_key(name.split("(")[0].strip())
        scope = scopes.get(key)
        if scope is None:  # cuBLAS/cuSOLVER kernels and anything not named after an HLO instruction
            scope = "(library kernel)"
            unmatched[name[:60]][0] += t
            unmatched[name[:60]][1] += 1
        per_scope[scope][0] += t
        per_scope[scope][1] += 1
        kernels += 1
    if not kernels:
        raise SystemExit(
            f"no kernel rows in {csv_path}: did the profiled region start (the run's profiled_region, "
            "profiler, profiler_rc in its JSON)? Rerun ncu without --profile-from-start off to profile "
            "every call."
        )
    total = sum(v[0] for v in per_scope.values())
    table = sorted(((k, v[0], v[1]) for k, v in per_scope.items()), key=lambda x: -x[1])
    steps = (meta or {}).get("steps")
    print(f"{'scope':>44} {'GPU us':>10} {'share':>6} {'kernels':>8}" + (" kernels/step" if steps else ""))
    for k, t, n in table:
        print(f"{k:>44} {t:10.1f} {100 * t / total:5.1f}% {n:8d}" + (f" {n / steps:12.1f}" if steps else ""))
    scopes = [dict(scope=k, gpu_us=t, kernels=n) for k, t, n in table]
    summary = dict(kernels=kernels, gpu_us=total, scopes=scopes, library_kernels=dict(unmatched))
    if meta or wall:
        # The wall time of a run without ncu when there is one: ncu's injection slows every launch even
        # outside the profiled region (session 31: 90 ms per 2-step call under ncu), so the profiled
        # run's own call_s overstates what launches and gaps cost.
        src = wall or meta
        wall_us = src["call_s"] * 1e6
        which = "without ncu" if wall else "under ncu (launches slowed by its injection)"
        summary.update(meta=meta, wall=wall, wall_us=wall_us, wall_source=which)
        summary["gap_share"] = 1 - total / wall_us
        print(
            f"# {kernels} kernels, {total:,.0f} us of GPU time in one call against {wall_us:,.0f} us of "
            f"wall time {which}: launches and gaps {100 * (1 - total / wall_us):.0f}% of the call"
        )
    return summary


def count_scatters(hlo_path: str) -> dict[str, int]:
    """{scope chain: scatter instructions} of an optimized HLO dump (top level and inside fusions)."""
    counts: dict[str, int] = defaultdict(int)
    with gzip.open(hlo_path, "rt") as f:
        for line in f:
            if re.search(r"\bscatter\(", line):
                op = _OPNAME.search(line)
                counts[scope_chain(op.group(1)) if op else "(other)"] += 1
    for k, n in sorted(counts.items(), key=lambda x: -x[1]):
        print(f"{n:5d}  {k}")
    print(f"{sum(counts.values()):5d}  in all")
    return dict(counts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="compile, dump the HLO, time, profile one call")
    r.add_argument("--scenario", default="simple")
    r.add_argument("--batch", type=int, default=16384)
    r.add_argument("--steps", type=int, default=2, help="physics steps per call (kernels repeat per step)")
    r.add_argument("--warm", type=int, default=40)
    r.add_argument("--repeats", type=int, default=5)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="SceneConfig overrides")
    r.add_argument("--hlo", default=None, help="where the optimized HLO text goes (.gz; for summarize)")
    r.add_argument("--json", default=None, help="timings of the run")
    s = sub.add_parser("summarize", help="join the HLO's scopes with ncu's kernel times")
    s.add_argument("hlo")
    s.add_argument("csv")
    s.add_argument("--meta", default=None, help="the profiled run's --json, for steps (and wall time)")
    s.add_argument("--wall", default=None, help="the --json of the same run without ncu, for wall time")
    s.add_argument("--json", default=None)
    c = sub.add_parser(
        "scatters", help="count the scatter instructions of an HLO dump, per scope (any device)"
    )
    c.add_argument("hlo")
    t = sub.add_parser("top", help="the kernels with the most GPU time: scope, fused instructions, shape")
    t.add_argument("hlo")
    t.add_argument("csv", help="ncu's CSV (or .csv.gz)")
    t.add_argument("--steps", type=int, default=2, help="physics steps in the profiled call")
    t.add_argument("-n", type=int, default=25)
    args = ap.parse_args(argv)
    if args.cmd == "run":
        return run(args)
    if args.cmd == "top":
        return top_kernels(args.hlo, args.csv, args.steps, args.n)
    if args.cmd == "scatters":
        return count_scatters(args.hlo)
    from tamarl_jax.train.run_dir import write_json_atomic

    meta = json.loads(Path(args.meta).read_text()) if args.meta else None
    wall = json.loads(Path(args.wall).read_text()) if args.wall else None
    out = summarize(args.hlo, args.csv, meta, wall)
    if args.json:
        write_json_atomic(args.json, out)
    return out


if __name__ == "__main__":
    main()
