"""Checkpoints of a run: an orbax ``CheckpointManager`` on ``<run>/checkpoints``, one folder per step.

A checkpoint of step ``s`` is the folder ``checkpoints/<s>`` with three orbax items:

- ``state``: the leaves of the training state (any JAX pytree), as a flat dict ``leaf_00000, ...``.
  Typed PRNG key arrays (``jax.random.key``) are stored as their raw bits (``jax.random.key_data``)
  and re-wrapped on restore with ``jax.random.wrap_key_data`` and their implementation (threefry,
  rbg, ...), so the result does not depend on how a given orbax version treats key dtypes.
- ``layout``: JSON, one entry per leaf (tree path, shape, dtype, key implementation), so that a
  restore into a different structure fails with a message that names the differing leaves, instead of
  orbax's tree-mismatch dump or, worse, a silent cast (orbax casts a float checkpoint into an int
  target without a word).
- ``meta``: a small JSON dict of the caller's (chunk index, env steps, wall time, ...).

Why this is crash-safe: saves are synchronous (async checkpointing off), and orbax writes each step
to ``<s>.orbax-checkpoint-tmp-*`` and renames it to ``<s>`` only when every item is written, so a
crash mid-save leaves a temporary folder that :meth:`Checkpointer.latest_step` does not list and the
next ``Checkpointer`` on the folder deletes. After the rename, this module fsyncs the step's files
so that the checkpoint also survives a power loss or a killed VM, not only a killed process.

Restoring goes into the structure, dtypes and shardings of ``like`` (e.g. a freshly initialised
state, or ``jax.eval_shape`` of the init): static (non-pytree) fields come from ``like``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from tamarl_jax.train.run_dir import fsync_dir, to_jsonable

CHECKPOINT_DIR = "checkpoints"
LAYOUT_FORMAT = 1
T = TypeVar("T")

_PYTHON_SCALARS = (bool, int, float)


# --------------------------------------------------------------------------------------------------
# Leaves: what is stored for each, and how to describe it


def _is_key(leaf: Any) -> bool:
    dtype = getattr(leaf, "dtype", None)
    return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _key_impl(leaf: jax.Array | jax.ShapeDtypeStruct) -> str:
    """The name of a key array's PRNG implementation (``threefry2x32``, ``rbg``, ...)."""
    if isinstance(leaf, jax.Array):
        return str(jax.random.key_impl(leaf))
    impl = getattr(leaf.dtype, "_impl", None)  # abstract keys: jax has no public accessor for the impl
    if impl is None:
        raise TypeError(f"cannot tell the PRNG implementation of the abstract key {leaf}")
    return str(impl.name)


def _describe(path: str, leaf: Any) -> dict[str, Any]:
    """The layout entry of one leaf: kind (``array``, ``key`` or ``python``), shape, dtype, key impl."""
    if isinstance(leaf, _PYTHON_SCALARS):
        return {"path": path, "kind": "python", "shape": [], "dtype": type(leaf).__name__, "impl": None}
    if not isinstance(leaf, (jax.Array, np.ndarray, np.generic, jax.ShapeDtypeStruct)):
        raise TypeError(
            f"state leaf {path or '<root>'} is a {type(leaf).__name__}; checkpoints hold arrays and Python "
            "numbers (mark other fields static, e.g. flax.struct.field(pytree_node=False))"
        )
    if _is_key(leaf):
        return {"path": path, "kind": "key", "shape": list(leaf.shape), "dtype": str(leaf.dtype),
                "impl": _key_impl(leaf)}  # fmt: skip
    dtype = jnp.dtype(leaf.dtype)
    if dtype.kind == "O":
        raise TypeError(f"state leaf {path} is an object array; checkpoints hold numeric arrays")
    return {"path": path, "kind": "array", "shape": list(np.shape(leaf)), "dtype": dtype.name, "impl": None}


def _category(dtype_name: str) -> str:
    """``b``, ``i`` or ``f``: what a Python scalar leaf may be exchanged with (``''`` for anything else)."""
    if dtype_name in ("bool", "int", "float"):
        return dtype_name[0]
    dtype = jnp.dtype(dtype_name)
    if dtype == jnp.bool_:
        return "b"
    if jnp.issubdtype(dtype, jnp.integer):
        return "i"
    if jnp.issubdtype(dtype, jnp.floating):
        return "f"
    return ""


def _mismatch(saved: dict[str, Any], want: dict[str, Any]) -> str | None:
    """Why the saved leaf can't be restored into ``want``'s leaf, or None if it can.

    Python-number leaves (e.g. a ``step = 0`` that becomes an int32 array after one update) may trade
    places with 0-d arrays of the same category (bool / integer / floating); anything else must match,
    key arrays including their PRNG implementation.
    """
    if "python" in (saved["kind"], want["kind"]):
        if saved["shape"] == want["shape"] == [] and _category(saved["dtype"]) == _category(want["dtype"]):
            return None
    elif all(saved[f] == want[f] for f in ("kind", "shape", "dtype", "impl")):
        return None

    def show(e: dict[str, Any]) -> str:
        if e["kind"] == "key":
            return f"{e['impl']} key{tuple(e['shape'])}"
        return f"{'Python ' if e['kind'] == 'python' else ''}{e['dtype']}{tuple(e['shape'])}"

    return f"{show(saved)} in the checkpoint, {show(want)} in like"


def _encode(leaf: Any) -> Any:
    """What orbax stores for a leaf: key bits for key arrays, 0-d ndarrays for numpy scalars."""
    if _is_key(leaf):
        return jax.random.key_data(leaf)
    if isinstance(leaf, np.generic):
        return np.asarray(leaf)
    return leaf


def _target(leaf: Any) -> Any:
    """What orbax restores into for a leaf of ``like``: shape, dtype and sharding, no data needed."""
    if _is_key(leaf):
        if isinstance(leaf, jax.Array):
            data = jax.random.key_data(leaf)
            return jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=data.sharding)
        return jax.eval_shape(jax.random.key_data, leaf)
    if isinstance(leaf, jax.Array):
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=leaf.sharding)
    if isinstance(leaf, np.generic):
        return np.asarray(leaf)
    return leaf  # np.ndarray (restored as numpy), ShapeDtypeStruct, Python number


def _decode(restored: Any, like_leaf: Any, entry: dict[str, Any]) -> Any:
    if entry["kind"] == "key":
        return jax.random.wrap_key_data(restored, impl=entry["impl"])
    if isinstance(like_leaf, np.generic):
        return np.asarray(restored, dtype=like_leaf.dtype)[()]
    if isinstance(like_leaf, _PYTHON_SCALARS):
        return type(like_leaf)(restored)
    return restored


def _empty_like(leaf: Any) -> Any:
    """A zero-size leaf (e.g. MJX's contact arrays of a contact-free model), rebuilt from ``like``."""
    if isinstance(leaf, np.ndarray):
        return np.zeros(leaf.shape, leaf.dtype)
    sharding = getattr(leaf, "sharding", None)
    out = jnp.zeros(leaf.shape, leaf.dtype)
    return jax.device_put(out, sharding) if sharding is not None else out


def _flatten(tree: Any) -> tuple[list[tuple[str, Any]], Any]:
    leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [(jax.tree_util.keystr(p), leaf) for p, leaf in leaves], treedef


def _fsync_tree(folder: Path) -> None:
    """fsync every file and folder under ``folder`` (orbax only renames; it does not fsync)."""
    for dirpath, _, filenames in os.walk(folder):
        for name in filenames:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


# --------------------------------------------------------------------------------------------------
# The checkpointer


class Checkpointer:
    """Save and restore ``(state, meta)`` under ``<run_dir>/checkpoints``, keeping the last ``max_to_keep``.

    ``step`` is the caller's counter (env steps, usually); steps must increase from save to save, since
    orbax silently skips a save whose step is not after the latest one (here: a ``ValueError``).
    """

    def __init__(self, run_dir: str | os.PathLike, max_to_keep: int = 3):
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, not {max_to_keep}")
        self.directory = Path(run_dir).resolve() / CHECKPOINT_DIR
        # Leftovers of a crash mid-save go first, synchronously: orbax's own cleanup
        # (cleanup_tmp_directories) runs in a background future, so a restarted run could still see
        # them right after opening (a test caught it in 2 of 6 runs beside other test files).
        if self.directory.is_dir():
            for leftover in self.directory.glob("*.orbax-checkpoint-tmp*"):
                shutil.rmtree(leftover, ignore_errors=True)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            create=True,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,  # leftovers of a crash mid-save
        )
        self._manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "layout", "meta")
        )

    def all_steps(self) -> list[int]:
        """The steps of the finished checkpoints on disk, ascending."""
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        """The newest finished checkpoint's step, or None if there is none."""
        return self._manager.latest_step()

    def save(self, step: int, state: Any, meta: dict[str, Any]) -> Path:
        """Write ``state`` and the JSON-able ``meta`` as checkpoint ``step``; return its folder, once on disk.

        Blocks until the checkpoint is written, renamed into place and fsynced; older checkpoints beyond
        ``max_to_keep`` are deleted.
        """
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise ValueError(f"step must be a non-negative integer, not {step!r}")
        step = int(step)
        latest = self.latest_step()
        if latest is not None and step <= latest:
            raise ValueError(
                f"checkpoint step {step} is not after the latest one, {latest}, in {self.directory}"
            )
        if not isinstance(meta, dict):
            raise TypeError(f"meta must be a dict, not {type(meta).__name__}")
        leaves, _ = _flatten(state)
        if not leaves:
            raise ValueError("state has no leaves to checkpoint")
        layout = []
        arrays = {}
        for i, (path, leaf) in enumerate(leaves):
            entry = _describe(path, leaf)
            entry["name"] = f"leaf_{i:05d}"
            layout.append(entry)
            if entry.get("kind") != "key" and 0 in tuple(np.shape(leaf)):
                entry["empty"] = True  # orbax refuses zero-size arrays: the layout alone restores it
                continue
            arrays[entry["name"]] = _encode(leaf)
        saved = self._manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(arrays),
                layout=ocp.args.JsonSave({"format": LAYOUT_FORMAT, "leaves": layout}),
                meta=ocp.args.JsonSave(to_jsonable(meta)),
            ),
        )
        self._manager.wait_until_finished()
        if not saved:
            raise RuntimeError(f"orbax declined to save step {step} in {self.directory}")
        folder = self.directory / str(step)
        _fsync_tree(folder)
        return folder

    def restore(self, step: int | None, like: T) -> tuple[T, dict[str, Any]]:
        """Checkpoint ``step`` (None: the latest) as ``(state, meta)``, state shaped like ``like``.

        ``like`` gives the tree structure, dtypes and shardings (its leaves may be arrays or
        ``jax.ShapeDtypeStruct``); the values come from the checkpoint, bit for bit. Raises
        ``FileNotFoundError`` if there is no such checkpoint and ``ValueError`` if ``like`` does not
        match the saved leaves (listing which, and how).
        """
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if step is None:
            step = steps[-1]
        elif step not in steps:
            raise FileNotFoundError(
                f"no checkpoint of step {step} in {self.directory}; it holds steps {steps}"
            )
        layout = self._manager.restore(step, args=ocp.args.Composite(layout=ocp.args.JsonRestore())).layout
        if layout.get("format") != LAYOUT_FORMAT:
            raise ValueError(
                f"checkpoint {self.directory / str(step)} has layout format {layout.get('format')}"
            )
        saved = {e["path"]: e for e in layout["leaves"]}

        like_leaves, treedef = _flatten(like)
        wanted = {path: _describe(path, leaf) for path, leaf in like_leaves}
        problems = [f"{p}: in the checkpoint, not in like" for p in saved if p not in wanted]
        problems += [f"{p}: in like, not in the checkpoint" for p in wanted if p not in saved]
        problems += [f"{p}: {why}" for p in wanted if p in saved and (why := _mismatch(saved[p], wanted[p]))]
        if problems:
            more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
            shown = "\n  ".join(problems[:20]) + more
            raise ValueError(
                f"checkpoint {self.directory / str(step)} does not match the structure of like "
                f"({len(saved)} saved leaves, {len(wanted)} in like):\n  {shown}"
            )

        targets = {
            saved[path]["name"]: _target(leaf) for path, leaf in like_leaves if not saved[path].get("empty")
        }
        restored = self._manager.restore(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardRestore(targets), meta=ocp.args.JsonRestore()),
        )
        leaves = [
            _empty_like(leaf) if saved[path].get("empty")
            else _decode(restored.state[saved[path]["name"]], leaf, saved[path])
            for path, leaf in like_leaves
        ]  # fmt: skip
        return jax.tree_util.tree_unflatten(treedef, leaves), dict(restored.meta)

    def close(self) -> None:
        """Wait for pending work and release orbax's threads."""
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
