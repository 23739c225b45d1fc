"""Test-session setup: XLA flags before jax starts, and JAX's persistent compilation cache.

``import tamarl_jax`` first: it sets the CPU XLA flag that MJX rollouts need on small CPUs. The
compilation cache lives in the repo's ignored ``.cache/jax`` (the Makefile sets the same path),
so a second ``make test`` skips most compiles.
"""

import os
from pathlib import Path

import tamarl_jax  # noqa: F401  (sets XLA flags before jax starts)

_CACHE = Path(__file__).resolve().parents[1] / ".cache" / "jax"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)


# With pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup``), every test file goes to one worker
# whole, so module-scoped fixtures (compiled environments and training runs) are built once. Files that
# share a session fixture share a group for the same reason. The files that compile the most run first,
# so that the two workers finish close together (the scheduler hands out groups in collection order).
_SHARED_GROUPS = {"test_obstacles.py": "scenario_runs", "test_scenarios.py": "scenario_runs"}
_HEAVY_FIRST = ("test_training.py", "test_offpolicy.py", "test_obstacles.py", "test_scenarios.py")


def pytest_collection_modifyitems(config, items):
    import pytest

    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order otherwise
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group(_SHARED_GROUPS.get(name, str(item.path))))
