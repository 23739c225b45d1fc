"""Test-session setup: XLA flags before jax starts, and JAX's persistent compilation cache.

The suite is compile-bound (tiny batches, a few steps each), so the tests compile with XLA's CPU
backend at optimisation level 0 unless ``XLA_FLAGS`` already chooses one: on the 2-core VM a
``tiny`` environment step then compiled in 26 s instead of 44 s and ran 3x slower (0.029 s against
0.009 s a call), and test_training's tiny ``train_run`` took 131 instead of 193 CPU-seconds (measured
back to back, 2026-12-17; the VM's speed drifts too much to compare whole-suite runs). Set here, in the
environment, the flag also reaches the subprocesses (the sharded run, the notebook kernels). The
off-policy end-to-end runs and the JaxMARL learning check execute for half a minute or more: they
compile at level 1 explicitly (``tests/train/compile_levels.py``, where the measurements are).

They also compile with XLA's older CPU loop emitters (``--xla_cpu_use_fusion_emitters=false``, a
flag of the pinned jaxlib 0.10.2): the MLIR fusion emitters that are its default took twice as long to
compile the same programs. Measured on the AMD EPYC 2-core VM (2026-12-25, a cold cache each time,
``jit(vmap(env.step))`` of ``tiny`` with active safety and the learned coordinator, batch 8, level 0):
XLA compile 3.7-5.1 s against 7.8-9.1 s (four runs each), and a call 3.7-5.1 ms against 6.0-9.2 ms;
``simple``'s step 12.9-17.2 s against 15.3-20.3 s. The whole suite spent 631 s in XLA compiles
against 877 s and took 9 min 6 s against 10 min 40 s (pytest alone, back to back). Rounding differs
from the default emitters (test_physics says by how much); the long-running programs of
``train/compile_levels.py`` switch the fusion emitters back on.

``import tamarl_jax`` next: it adds the CPU XLA flag that MJX rollouts need on small CPUs. The
compilation cache lives in the repo's ignored ``.cache/jax`` (the Makefile sets the same path),
so a second ``make test`` skips most compiles.
"""

import os
from pathlib import Path

for _flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

import tamarl_jax  # noqa: E402, F401  (sets XLA flags before jax starts)

_CACHE = Path(__file__).resolve().parents[1] / ".cache" / "jax"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)


# ``make test`` runs ``-n 2 --dist loadfile --no-loadscope-reorder``: every test file goes to one
# worker whole, so module- and session-scoped fixtures (compiled environments and training runs) are
# built once; tests that share a session fixture share a file for the same reason. (``loadgroup`` with
# ``xdist_group`` marks, used before, does not group under pytest 9 with xdist 3.8: xdist writes the
# group into ``item._nodeid``, which pytest 9 no longer reads, so files were split over both workers
# and their fixtures compiled twice.) The files that compile the most run first, so that the two
# workers finish close together; ``--no-loadscope-reorder`` keeps this order instead of xdist's
# most-tests-first.
_HEAVY_FIRST = ("test_training.py", "test_offpolicy.py", "test_scenarios.py", "test_env.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order otherwise
