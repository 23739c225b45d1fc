"""The run folder: its name, crash-safe JSON files, and the metrics log (JSON lines + TensorBoard).

A run folder ``<root>/<algo>-<scenario>-<YYYYmmdd-HHMMSS>`` holds everything one training run writes:
``config.json`` and other small JSON files (:func:`write_json_atomic`), ``metrics.jsonl`` and ``tb/``
(:class:`MetricsLog`), ``checkpoints/`` (:mod:`.checkpoint`) and ``curves.png`` (:mod:`.plots`).

Crash safety, because long runs get killed (preemption, OOM, a cluster's wall-clock limit):

- Whole files are written to a temporary file in the same folder, flushed, ``fsync``-ed and moved over
  the old one with ``os.replace`` (:func:`atomic_open`): a reader sees the old file or the new one,
  never half of one.
- ``metrics.jsonl`` grows by one line per :meth:`MetricsLog.write`, each one ``os.write`` + ``fsync``:
  a crash loses at most the line being written. Such a cut-off last line is dropped, with a warning,
  when the file is read or the run resumes.

JSON has no NaN or Infinity (strict parsers such as ``jq`` and JavaScript's ``JSON.parse`` reject
them), so every non-finite float is written as ``null`` and files are dumped with ``allow_nan=False``;
numpy and JAX scalars and arrays become Python numbers and (nested) lists (:func:`to_jsonable`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
import uuid
import warnings
from collections.abc import Iterator, Mapping
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import jax
import numpy as np

METRICS_FILE = "metrics.jsonl"
TB_DIR = "tb"


# --------------------------------------------------------------------------------------------------
# Atomic files and JSON


def fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (POSIX); silently skipped where folders can't be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO[Any]]:
    """Write a temporary file beside ``path``; on a clean exit flush, fsync and move it onto ``path``.

    If the body raises, the temporary file is removed and ``path`` keeps its old content. The temporary
    file is created with mode 0o666 less the umask (like ``open``), not ``mkstemp``'s 0o600, so that the
    final file is as readable as any other. ``mode`` is ``"w"`` (text, UTF-8) or ``"wb"``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode must be 'w' or 'wb', not {mode!r}")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with open(fd, mode, encoding=None if "b" in mode else "utf-8") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _is_key_array(x: Any) -> bool:
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def to_jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON types: numpy / JAX scalars and arrays to numbers and lists, NaN and inf to None.

    Also: mappings (keys must be str or int; int keys become str, as ``json`` would do), lists, tuples
    (named tuples become objects), dataclasses (their fields, as an object), and ``Path`` (a string).
    Typed PRNG key arrays are refused: their bits only mean something with their implementation, so
    store ``jax.random.key_data(key)`` explicitly if you want them.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)  # IntEnum and friends become plain ints
    if isinstance(obj, float):
        return _finite_or_none(float(obj))
    if isinstance(obj, Path):
        return str(obj)
    if _is_key_array(obj):
        raise TypeError("a typed PRNG key array is not JSON; write jax.random.key_data(key) instead")
    if isinstance(obj, (np.generic, np.ndarray, jax.Array)):
        arr = np.asarray(obj)
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"cannot write an array of dtype {arr.dtype} as JSON")
        return to_jsonable(arr.tolist())  # tolist gives Python scalars; recurse to map NaN -> None
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if isinstance(k, bool) or not isinstance(k, (str, int)):
                raise TypeError(f"JSON object keys must be str or int, not {type(k).__name__} ({k!r})")
            out[str(k)] = to_jsonable(v)
        return out
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return to_jsonable(obj._asdict())
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    raise TypeError(f"cannot write {type(obj).__name__} as JSON: {obj!r:.80}")


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> Path:
    """Write ``obj`` (see :func:`to_jsonable`) as JSON to ``path`` atomically; return the path.

    ``obj`` is converted before anything touches the disk, so a value JSON can't hold raises
    ``TypeError`` with ``path`` untouched; a failure while writing leaves the old file as it was.
    """
    path = Path(path)
    data = to_jsonable(obj)
    with atomic_open(path, "w") as f:
        json.dump(data, f, allow_nan=False, indent=indent)
        f.write("\n")
    return path


# --------------------------------------------------------------------------------------------------
# Run folder


def make_run_dir(root: str | os.PathLike, algo: str, scenario: str, now: datetime | None = None) -> Path:
    """Create and return ``root/<algo>-<scenario>-<YYYYmmdd-HHMMSS>``, adding ``-1``, ``-2``, ... if taken.

    ``now`` defaults to the local time. The folder is claimed with an exclusive ``mkdir``, so two runs
    started in the same second (a sweep launcher) get different folders instead of sharing one.
    """
    for name, value in (("algo", algo), ("scenario", scenario)):
        if not value or value in (".", "..") or "/" in value or os.sep in value:
            raise ValueError(f"{name} must be a non-empty folder-name part without '/', not {value!r}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    base = f"{algo}-{scenario}-{stamp}"
    for n in range(10_000):
        candidate = root / (base if n == 0 else f"{base}-{n}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate
    raise FileExistsError(f"{root / base} and 9999 suffixed variants already exist")


# --------------------------------------------------------------------------------------------------
# Metrics log


def _read_lines(path: Path) -> tuple[list[bytes], list[dict]]:
    """The complete lines of a JSON-lines file and their records; a damaged last line is dropped (warning).

    A line is complete when it ends with a newline and parses as a JSON object with an integer
    ``step``. Only the last line can be the victim of a crash; a bad line before it means the file was
    damaged some other way, and that is an error rather than something to skip silently.
    """
    data = path.read_bytes()
    pieces = data.split(b"\n")
    tail = pieces.pop()  # b"" when the file ends with a newline (or is empty)
    lines, records = [], []
    for i, line in enumerate(pieces):
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or not isinstance(record.get("step"), int):
                raise ValueError("not a JSON object with an integer 'step'")
        except ValueError as e:
            if i == len(pieces) - 1 and not tail:
                warnings.warn(
                    f"{path}: dropping an unreadable last line ({e}); a crash probably cut it off",
                    stacklevel=3,
                )
                break
            raise ValueError(f"{path}: line {i + 1} is not a metrics record: {line[:80]!r}") from e
        lines.append(line)
        records.append(record)
    if tail:
        warnings.warn(
            f"{path}: dropping a last line without a newline ({len(tail)} bytes); a crash cut it off",
            stacklevel=3,
        )
    return lines, records


def read_metrics(run_dir: str | os.PathLike) -> list[dict]:
    """The records of ``<run_dir>/metrics.jsonl`` in file order: ``{"step": int, name: value, ...}``.

    Values are as written: numbers, ``None`` for NaN / inf, lists (one entry per seed) for vectors.
    """
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        raise FileNotFoundError(f"no {METRICS_FILE} in {Path(run_dir)}")
    return _read_lines(path)[1]


def _as_step(step: Any) -> int:
    """``step`` as a non-negative Python int: Python, numpy or 0-d JAX integers, never bools."""
    if isinstance(step, (int, np.integer)) and not isinstance(step, bool):
        value = int(step)
    elif isinstance(step, (np.ndarray, jax.Array)) and step.shape == () and step.dtype.kind in "iu":
        value = int(step)
    else:
        raise TypeError(f"step must be an integer number of environment steps, not {step!r}")
    if value < 0:
        raise ValueError(f"step must be >= 0, not {value}")
    return value


def _metric_value(name: str, value: Any) -> np.ndarray:
    if _is_key_array(value):
        raise TypeError(f"metric {name!r} is a PRNG key array, not a number")
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"metric {name!r} must be a number or an array of numbers, not dtype {arr.dtype}")
    if arr.ndim > 1 or (arr.ndim == 1 and arr.size == 0):
        raise ValueError(
            f"metric {name!r} has shape {arr.shape}: a metric is a scalar or a per-seed vector [n_seeds]"
        )
    return arr


class MetricsLog:
    """Append-only metrics of a run: ``metrics.jsonl`` (the record) and TensorBoard event files in ``tb/``.

    Each :meth:`write` appends one line ``{"step": <env steps>, name: value, ...}``. A value is a scalar
    or a vector over seeds (shape ``[n_seeds]``): the JSON line holds the list, TensorBoard gets the
    mean over seeds as ``name`` and each seed as ``name/seed_<k>``. A NaN seed makes the mean NaN
    (``null`` in JSON) rather than being averaged away. Steps must not decrease; the same step may be
    written twice (e.g. training and evaluation metrics separately).

    ``resume_step=s`` continues a run whose last checkpoint was at env step ``s``: records after ``s``
    (written after that checkpoint, and about to be written again) are removed from ``metrics.jsonl``
    first (an atomic rewrite), and the TensorBoard writer starts with ``purge_step=s + 1``, which makes
    TensorBoard hide the old events after ``s``. Without ``resume_step`` the run must be new: a non-empty
    ``metrics.jsonl`` raises ``FileExistsError`` rather than mixing two runs' curves. For this to lose
    nothing, write a chunk's metrics *before* saving that chunk's checkpoint: a crash between the two
    then only costs a line that the resumed run writes again.

    ``metrics.jsonl`` is the durable record (fsync per line); TensorBoard files are flushed after each
    write, but tensorboardX writes from a background thread, so after a crash they can miss the last
    few points. Each writer gets its own event file (a nanosecond suffix), because tensorboardX names
    files by the second and truncates an existing one.
    """

    def __init__(self, run_dir: str | os.PathLike, resume_step: int | None = None):
        import logging

        from tensorboardX import SummaryWriter  # a heavy import, kept out of run_dir's import time

        # NaN is a legitimate value here (no episode ended in a chunk); tensorboardX warns on each.
        logging.getLogger("tensorboardX.x2num").setLevel(logging.ERROR)

        self.run_dir = Path(run_dir)
        if not self.run_dir.is_dir():
            raise FileNotFoundError(f"run folder {self.run_dir} does not exist (make it with make_run_dir)")
        self.path = self.run_dir / METRICS_FILE
        self.last_step: int | None = None
        purge_step = None
        if resume_step is not None:
            resume_step = _as_step(resume_step)
            purge_step = resume_step + 1
            if self.path.exists():
                self._truncate_after(resume_step)
        elif self.path.exists() and self.path.stat().st_size > 0:
            raise FileExistsError(
                f"{self.path} already holds metrics: pass resume_step to continue that run, or use a new run"
            )
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        self._tb = SummaryWriter(
            str(self.run_dir / TB_DIR), purge_step=purge_step, filename_suffix=f".{time.time_ns()}"
        )

    def _truncate_after(self, step: int) -> None:
        lines, records = _read_lines(self.path)
        keep = [i for i, r in enumerate(records) if r["step"] <= step]
        new = b"".join(lines[i] + b"\n" for i in keep)
        if new != self.path.read_bytes():  # later records, or a cut-off last line, to remove
            with atomic_open(self.path, "wb") as f:
                f.write(new)
        if keep:
            self.last_step = max(records[i]["step"] for i in keep)

    def write(self, step: int, metrics: Mapping[str, Any]) -> None:
        """Append the metrics of env step ``step``: scalars, or vectors over seeds (see the class doc)."""
        if self._fd is None:
            raise RuntimeError(f"MetricsLog of {self.run_dir} is closed")
        step = _as_step(step)
        if self.last_step is not None and step < self.last_step:
            raise ValueError(
                f"step {step} is before the last logged step {self.last_step}; steps must not decrease"
            )
        metrics = jax.device_get(dict(metrics))  # one host transfer for all device arrays
        record: dict[str, Any] = {"step": step}
        values = {}
        for name, value in metrics.items():
            if not isinstance(name, str) or not name or name == "step":
                raise ValueError(f"metric names must be non-empty strings other than 'step', not {name!r}")
            values[name] = _metric_value(name, value)
            record[name] = to_jsonable(values[name])
        line = (json.dumps(record, allow_nan=False) + "\n").encode()
        view = memoryview(line)
        while view:  # os.write may write less than asked (signals, full disks): finish the line
            view = view[os.write(self._fd, view) :]
        os.fsync(self._fd)
        self.last_step = step
        for name, arr in values.items():
            if arr.ndim == 0:
                self._tb.add_scalar(name, float(arr), step)
            else:
                self._tb.add_scalar(name, float(np.mean(arr, dtype=np.float64)), step)
                for k, v in enumerate(arr.tolist()):
                    self._tb.add_scalar(f"{name}/seed_{k}", float(v), step)
        self._tb.flush()

    def close(self) -> None:
        """Close the file and the TensorBoard writer (which writes any events still queued); idempotent."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
            self._tb.close()

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
