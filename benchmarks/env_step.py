"""Environment-step benchmark: control steps per second of ``env.step`` and what physics costs of it.

    python benchmarks/env_step.py                                   # GPU: batches 1024 4096 16384
    python benchmarks/env_step.py --scenarios simple --batches 32   # CPU: about 2-3 minutes
    python benchmarks/env_step.py --scenarios complex --batches 16384 --json $OUT/env_step_gpu.json

For every scenario and batch size B it compiles and times these programs, each a
``jit(scan(vmap(...)))`` over B environments for ``--steps`` control steps, starting from ``B`` resets:

- ``full``: ``env.step`` with the safety layer ``active`` and the randomisation hooks that leave the
  model alone on (``FULL_HOOKS``: target jitter, observation noise, actuator faults); ``obstacle_jitter``
  is left out because it changes the model (mocap obstacles, fewer contact exclusions): pass ``--set
  obstacle_jitter=0.01`` to put it into every row, physics included;
- ``monitor``: ``env.step``, safety layer in ``monitor`` mode (the default env);
- ``safety_off``: ``env.step``, safety layer ``off``;
- ``physics``: only the env's physics on the same model, batch and initial states: per control step the
  env's command path (random commands, clip, rate limit, section commands to ctrl) and ``substeps``
  physics steps (``envs.physics.step``) in a ``fori_loop``, as in ``env.step``; no topology, safety,
  tasks, rewards, observations or auto-reset;
- ``topology``: the topology pass alone, ``topology_features`` on the env's centerlines
  ([B, N, S + 1, 3], those of the reset states, shifted by a step-dependent offset so that XLA cannot
  hoist the pass out of the loop), once per control step: "control steps/s" is then passes per second.

Every env program draws its random actions inside the scan (``env.sample_action`` under ``vmap``, from
a key carried on device), so nothing crosses to the host while it is timed. All programs of a
(scenario, batch) are compiled and warmed up first, then timed interleaved (round robin), so that a
slow drift of the machine touches every row alike: the shares below are ratios of rows. Control
steps/s = B x steps / the fastest of a program's ``--repeats`` timed calls (more while they add up
to less than ``--min-time`` seconds, at most 100), each call continuing from the state the previous
one left (the state is donated); ``jax.block_until_ready`` on the result. Physics steps/s = control
steps/s x ``substeps``. ``overhead`` = 1 - t_physics / t_row: the share of the row's step not spent
in physics (topology, safety, task logic, rewards, observations, auto-reset); ``topology`` =
t_topology / t_row: the share one topology pass accounts for (the safety layer's prediction runs a
second one in ``monitor`` and ``active`` mode). ``compile s`` is trace + lower + XLA compile, with
JAX's persistent compilation cache off unless ``--cache``. ``--set KEY=VALUE`` overrides
:class:`EnvConfig` fields in every row (``scene.KEY=VALUE`` and ``safety.KEY=VALUE`` for the nested
configs). ``others`` is the CPU cores that other processes kept busy while the case was timed (see
``benchmarks/env.py``).

Every (scenario, batch) compiles five programs (and one reset per env variant): on the 2-core CPU the
four with MJX physics take 20-40 s each, so ``--scenarios simple --batches 32`` takes about 2.5
minutes and a default CPU run (three scenarios, larger programs) several times that. A default GPU
run compiles 45 programs; split it by ``--scenarios`` / ``--batches`` where a command has a time limit,
or pass ``--compile-workers N``: every program of every case is then lowered first (from the carries'
shapes) and compiled N at a time before any is timed (on a GPU host's 16 cores this turns a matrix
of 100-150 s compiles into a few rounds of them), at the price of ``compile s`` measured under
contention.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import sys
import time

# isort: off
import tamarl_jax  # noqa: F401  (sets the XLA CPU flag; must come before jax)

# isort: on
import jax
import jax.numpy as jnp
from _cli import parse_overrides
from env import OtherCPU, _cpu_name, _loadavg, save_rows
from env import header as env_header
from jax import lax

from tamarl_jax.envs import make_env, physics, scene
from tamarl_jax.topology import topology_features

VARIANTS = ("full", "monitor", "safety_off", "physics", "topology")
ENV_VARIANTS = {"full": "active", "monitor": "monitor", "safety_off": "off"}  # variant -> safety mode
FULL_HOOKS = dict(target_jitter=0.01, obs_noise=0.01, fault_prob=0.1)
COLUMNS = (
    ("scenario", 8), ("batch", 6), ("variant", 10), ("compile s", 9), ("control steps/s", 15),
    ("physics steps/s", 15), ("overhead", 8), ("topology", 8), ("others", 6),
)  # fmt: skip


def split_overrides(pairs: list[str]) -> dict:
    """``--set`` pairs -> EnvConfig overrides; ``scene.K=V`` / ``safety.K=V`` go into nested dicts."""
    out: dict = {}
    for key, value in parse_overrides(pairs).items():
        head, _, tail = key.partition(".")
        if tail and head in ("scene", "safety"):
            out.setdefault(head, {})[tail] = value
        else:
            out[key] = value
    return out


def build_envs(name: str, variants, overrides: dict) -> dict:
    """{variant: env} for the env variants asked for, plus ``"base"`` for physics and topology."""
    safety = overrides.get("safety", {})
    if isinstance(safety, str):
        raise ValueError("give the safety mode through the variants, other safety fields as safety.KEY=VALUE")
    rest = {k: v for k, v in overrides.items() if k != "safety"}
    envs = {}
    for v, mode in ENV_VARIANTS.items():
        if v in variants:
            hooks = {k: rest.get(k, x) for k, x in FULL_HOOKS.items()} if v == "full" else {}
            envs[v] = make_env(name, safety=dict(safety, mode=mode), **{**rest, **hooks})
    base = envs.get("monitor") or envs.get("safety_off") or envs.get("full")
    envs["base"] = base or make_env(name, safety=dict(safety, mode="off"), **rest)
    for v, env in envs.items():  # one model for every row, or the physics reference would be ambiguous
        if env.cfg.scene != envs["base"].cfg.scene:
            raise ValueError(f"variant {v} has another scene than the others: {env.cfg.scene}")
    return envs


# --------------------------------------------------------------------------- programs: run(carry, key)
def env_program(env, batch: int, steps: int):
    def run(state, key):
        k_next, k_steps = jax.random.split(key)

        def body(s, k):
            action = jax.vmap(env.sample_action)(jax.random.split(k, batch))
            return jax.vmap(env.step)(s, action), None

        state, _ = lax.scan(body, state, jax.random.split(k_steps, steps))
        return state, k_next

    return run


def physics_program(env, batch: int, steps: int):
    """The env's command path and ``substeps`` physics steps per control step; carry (data, prev commands)."""
    idx, mx, substeps = env.index, env.mjx_model, env.cfg.scene.substeps
    limit = jnp.asarray(idx.command_limit)
    rate = jnp.asarray(idx.max_bend_rate * env.cfg.scene.control_dt, jnp.float32)[:, None]

    def one(d, prev, k):
        want = jnp.clip(env.sample_action(k).commands, -1.0, 1.0) * limit
        cmd = prev + jnp.clip(want - prev, -rate, rate)
        d = d.replace(ctrl=scene.section_commands_to_ctrl(cmd, idx))
        sc = env.cfg.scene
        step = lambda x: physics.scene_step(mx, x, sc)  # noqa: E731
        return lax.fori_loop(0, substeps, lambda _, x: step(x), d), cmd

    def run(carry, key):
        k_next, k_steps = jax.random.split(key)

        def body(c, k):
            return jax.vmap(one)(*c, jax.random.split(k, batch)), None

        carry, _ = lax.scan(body, carry, jax.random.split(k_steps, steps))
        return carry, k_next

    return run


def topology_program(env, batch: int, steps: int):
    """``topology_features`` once per step on [B, N, S + 1, 3] centerlines; carry (lines, features)."""
    mask, impl = scene.centerline_mask(env.index), env.cfg.topology_impl
    feats = jax.vmap(lambda x: topology_features(x, mask, impl=impl))

    def run(carry, key):
        lines, _ = carry

        def body(c, t):
            shifted = lines + (1e-6 * t.astype(lines.dtype))  # step-dependent: no loop-invariant hoisting
            return (lines, feats(shifted)), None

        carry, _ = lax.scan(body, carry, jnp.arange(steps))
        return carry, key

    return run


# --------------------------------------------------------------------------- timing
class Program:
    """One compiled program of a case: ``jit(run)`` with the carry donated, and its call times.

    Compiled from the carry's shapes alone (``abstract``), so that several programs can compile at
    once before any state exists; ``warm(carry)`` then makes the first (untimed) call."""

    def __init__(self, variant: str, run, abstract, key, check):
        t0 = time.perf_counter()
        self.lowered = jax.jit(run, donate_argnums=0).lower(abstract, key)
        self.lower_s = time.perf_counter() - t0  # trace + lower (holds the GIL)
        self.variant, self.check, self.times, self.exe, self.out = variant, check, [], None, None

    def compile(self) -> Program:
        t0 = time.perf_counter()
        self.exe = self.lowered.compile()
        self.compile_s = self.lower_s + time.perf_counter() - t0  # trace + lower + XLA compile
        self.lowered = None
        return self

    def warm(self, carry, key) -> None:
        self.out = jax.block_until_ready(self.exe(carry, key))  # warm-up

    def call(self) -> None:
        t = time.perf_counter()
        self.out = jax.block_until_ready(self.exe(*self.out))
        self.times.append(time.perf_counter() - t)

    def wants_more(self, repeats: int, min_time: float, max_calls: int = 100) -> bool:
        n = len(self.times)
        return n < repeats or (sum(self.times) < min_time and n < max_calls)


def time_interleaved(programs: list[Program], repeats: int, min_time: float) -> None:
    """Round-robin calls until every program has ``repeats`` calls filling ``min_time`` seconds (at
    most 100): slow drifts of the machine (other jobs, clocks) then touch every row alike, which the
    overhead shares (ratios of rows) need."""
    while any(p.wants_more(repeats, min_time) for p in programs):
        for p in programs:
            if p.wants_more(repeats, min_time):
                p.call()


_RESETS: dict = {}  # id(env) -> jit(vmap(env.reset))


def _fresh(env, batch: int, seed: int):
    """B reset states (a new copy each time: programs donate their carry)."""
    reset = _RESETS.setdefault(id(env), jax.jit(jax.vmap(env.reset)))
    return jax.block_until_ready(reset(jax.random.split(jax.random.key(seed), batch)))


def _finite(tree) -> bool:
    return bool(all(jnp.isfinite(x).all() for x in jax.tree.leaves(tree)))


def _resets(env, batch: int, seed: int, abstract: bool):
    """B reset states, or their shapes (``abstract``)."""
    keys = jax.random.split(jax.random.key(seed), batch)
    return jax.eval_shape(jax.vmap(env.reset), keys) if abstract else _fresh(env, batch, seed)


def case_programs(batch: int, envs: dict, variants, args) -> list[tuple[Program, object]]:
    """The lowered (not yet compiled) programs of (scenario, batch), each with a maker of its real
    carry (called only when the case is timed, so that compiling many cases holds no states)."""
    base, steps, seed = envs["base"], args.steps, args.seed
    key = jax.random.key(seed + 1)
    out = []
    if "physics" in variants:

        def carry(abstract=False):
            s = _resets(base, batch, seed, abstract)
            return (s.data, s.info["prev_commands"])

        check = lambda out: _finite((out[0].qpos, out[0].qvel))
        out.append((Program("physics", physics_program(base, batch, steps), carry(True), key, check), carry))
    if "topology" in variants:
        mask = scene.centerline_mask(base.index)
        lines_of = jax.vmap(lambda d: scene.centerlines(d, base.index))

        def carry(abstract=False):
            s = _resets(base, batch, seed, abstract)
            lines = jax.eval_shape(lines_of, s.data) if abstract else jax.jit(lines_of)(s.data)
            feats = jax.eval_shape(jax.vmap(lambda x: topology_features(x, mask)), lines)
            return (lines, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), feats))

        check = lambda out: _finite(out[1])
        prog = Program("topology", topology_program(base, batch, steps), carry(True), key, check)
        out.append((prog, carry))
    for variant in (v for v in ENV_VARIANTS if v in variants):
        env = envs[variant]
        check = lambda out: float(jnp.sum(out.metrics["nonfinite"])) == 0
        carry = lambda abstract=False, env=env: _resets(env, batch, seed, abstract)
        out.append((Program(variant, env_program(env, batch, steps), carry(True), key, check), carry))
    return out


def bench_case(name: str, batch: int, envs: dict, programs, args, device: str) -> list[dict]:
    """Warm up the compiled programs of (scenario, batch), time them interleaved, return their rows."""
    key = jax.random.key(args.seed + 1)
    for p, carry in programs:
        p.warm(carry(), key)
    programs = [p for p, _ in programs]
    with OtherCPU() as other:
        time_interleaved(programs, args.repeats, args.min_time)

    base, steps = envs["base"], args.steps
    substeps = base.cfg.scene.substeps
    best = {p.variant: min(p.times) for p in programs}
    t_phys, t_topo = best.get("physics"), best.get("topology")
    rows = []
    for p in programs:
        sec, env_row = best[p.variant], p.variant in ENV_VARIANTS
        rate = batch * steps / sec
        rows.append(dict(
            scenario=name, batch=batch, variant=p.variant, steps=steps, substeps=substeps, device=device,
            arms=base.num_agents, nv=base.mj_model.nv, compile_s=p.compile_s, calls=len(p.times),
            seconds_per_call=sec, control_steps_per_s=rate,
            physics_steps_per_s=rate * substeps if p.variant != "topology" else None,
            overhead=1.0 - t_phys / sec if env_row and t_phys else None,
            topology_share=t_topo / sec if env_row and t_topo else None,
            safety=envs[p.variant].cfg.safety.mode if env_row else None,
            other_cores=other.cores, finite=p.check(p.out[0]),
            compile_workers=args.compile_workers,
        ))  # fmt: skip
        print(_row_line(rows[-1]), flush=True)
        p.out = None
    return rows


# --------------------------------------------------------------------------- driver
def _fmt(x, spec: str, suffix: str = "") -> str:
    return "-" if x is None else f"{x:{spec}}{suffix}"


def _row_line(r: dict) -> str:
    vals = (r["scenario"], r["batch"], r["variant"], _fmt(r["compile_s"], ".1f"),
            _fmt(r["control_steps_per_s"], ",.0f"), _fmt(r["physics_steps_per_s"], ",.0f"),
            _fmt(None if r["overhead"] is None else 100 * r["overhead"], ".0f", "%"),
            _fmt(None if r["topology_share"] is None else 100 * r["topology_share"], ".0f", "%"),
            _fmt(r["other_cores"], ".2f"))  # fmt: skip
    return " ".join(f"{str(x):>{w}}" for x, (_, w) in zip(vals, COLUMNS, strict=True))


def header(args, device: str) -> dict:
    """env.py's run header (versions, host, settings) and the hooks of the ``full`` variant."""
    return env_header(args, device) | dict(full_hooks=FULL_HOOKS)


def main(argv=None) -> dict:
    gpu = jax.default_backend() != "cpu"
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=list(scene.STUDY_SCENARIOS))
    ap.add_argument("--batches", type=int, nargs="+", default=[1024, 4096, 16384] if gpu else [32])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--steps", type=int, default=20 if gpu else 5, help="control steps per timed call")
    ap.add_argument("--repeats", type=int, default=5 if gpu else 3, help="timed calls (best kept)")
    ap.add_argument("--min-time", type=float, default=1.0, help="more calls while their total is shorter")
    ap.add_argument("--cache", action="store_true", help="keep JAX's persistent compilation cache on")
    ap.add_argument(
        "--compile-workers",
        type=int,
        default=1,
        help="programs compiled at a time (>1: all cases' programs compile before any is timed)",
    )
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="EnvConfig overrides; scene.KEY=VALUE / safety.KEY=VALUE set their fields (scene.mass_ops=mjx)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write {meta, rows} to this JSON file")
    args = ap.parse_args(argv)
    args.overrides = split_overrides(args.set)
    if not args.cache:
        jax.config.update("jax_enable_compilation_cache", False)

    dev = jax.devices()[0]
    device = f"{dev.platform}:{_cpu_name() if dev.platform == 'cpu' else dev.device_kind}"
    meta = header(args, device)
    print(
        f"# {device} ({meta['devices']} visible), {meta['cpu_count']} CPU cores, host {meta['host']}, "
        f"{meta['date']}\n# jax {meta['jax']}, jaxlib {meta['jaxlib']}, mujoco {meta['mujoco']}, "
        f"mujoco-mjx {meta['mujoco_mjx']}, numpy {meta['numpy']}, python {meta['python']}\n"
        f"# XLA_FLAGS={meta['xla_flags']!r}; {args.steps} control steps per call, best of {args.repeats} "
        f"(or more, to fill {args.min_time} s) after a warm-up; persistent cache "
        f"{'on' if args.cache else 'off'}\n# full = safety active + {FULL_HOOKS}; overrides "
        f"{args.overrides}; load average {meta['loadavg_start']}",
        flush=True,
    )
    print(" ".join(f"{name:>{w}}" for name, w in COLUMNS), flush=True)
    rows = []
    if args.compile_workers > 1:  # every program of every case first, several compiling at a time
        t_all = time.perf_counter()
        cases = []
        for name in args.scenarios:
            envs = build_envs(name, args.variants, args.overrides)
            cases += [(name, b, envs, case_programs(b, envs, args.variants, args)) for b in args.batches]
        todo = [p for *_, progs in cases for p, _ in progs]
        n, w = len(todo), args.compile_workers
        print(f"# compiling {n} programs, {w} at a time", file=sys.stderr, flush=True)
        with concurrent.futures.ThreadPoolExecutor(args.compile_workers) as pool:
            list(pool.map(Program.compile, todo))
        print(f"# compiled in {time.perf_counter() - t_all:.0f} s wall", file=sys.stderr, flush=True)
        for name, b, envs, progs in cases:
            rows += bench_case(name, b, envs, progs, args, device)
            save_rows(args, meta, rows)
    else:  # one case at a time: compile s is then each program's own, without contention
        for name in args.scenarios:
            envs = build_envs(name, args.variants, args.overrides)
            for b in args.batches:
                progs = case_programs(b, envs, args.variants, args)
                for p, _ in progs:
                    p.compile()
                rows += bench_case(name, b, envs, progs, args, device)
                save_rows(args, meta, rows)
            _RESETS.clear()
            del envs
    bad = [f"{r['scenario']}/{r['batch']}/{r['variant']}" for r in rows if not r["finite"]]
    if bad:
        print(f"# WARNING: non-finite state in {bad}", flush=True)
    meta["loadavg_end"] = _loadavg()
    print(f"# load average at the end {meta['loadavg_end']} (1, 5, 15 min; {meta['cpu_count']} cores)")
    return save_rows(args, meta, rows, complete=True)


if __name__ == "__main__":
    main()
