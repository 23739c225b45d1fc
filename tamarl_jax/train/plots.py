"""Learning curves of a run folder: ``metrics.jsonl`` to one PNG, ``<run>/curves.png``.

One panel per metric against environment steps. A per-seed metric (a list in the JSON line) is drawn
as the mean over seeds with a band of +-1 standard deviation over seeds (population std, ``ddof=0``:
a spread of the seeds run, not an estimate of anything); a NaN seed (``null``) makes that point's mean
NaN, drawn as a gap, as in TensorBoard's mean (:class:`.run_dir.MetricsLog`). A scalar metric is a
plain line.

Figures are built with ``matplotlib.figure.Figure`` and its Agg canvas, not ``pyplot``: no display,
no global figure state, safe to call from a training process between chunks. The PNG is written
atomically (a temporary file, then ``os.replace``), so a viewer never reads half an image.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from tamarl_jax.train.run_dir import atomic_open, read_metrics

CURVES_FILE = "curves.png"
# Default panels: metrics whose name contains one of these (e.g. "loss/actor"), in this order.
DEFAULT_PATTERNS = ("return", "success", "entangle", "loss")


def default_keys(records: list[dict]) -> list[str]:
    """The metrics plotted by default: names containing ``return``, ``success``, ``entangle`` or ``loss``
    (in that order, then file order), or every metric if none does."""
    present = list(dict.fromkeys(k for r in records for k in r if k != "step"))
    chosen = [k for pat in DEFAULT_PATTERNS for k in present if pat in k.lower()]
    return list(dict.fromkeys(chosen)) or present


def _series(records: list[dict], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
    """Steps, mean, std over seeds (None for a scalar metric) and the largest seed count of ``key``."""
    steps, means, stds, n_seeds = [], [], [], 0
    per_seed = False
    for r in records:
        if key not in r:
            continue
        v = r[key]
        if isinstance(v, list):
            per_seed = True
            arr = np.asarray(v, dtype=np.float64)  # None (NaN in the run) becomes NaN
            n_seeds = max(n_seeds, arr.size)
            means.append(arr.mean())
            stds.append(arr.std())
        else:
            means.append(np.nan if v is None else float(v))
            stds.append(0.0)
        steps.append(r["step"])
    return np.asarray(steps), np.asarray(means), np.asarray(stds) if per_seed else None, n_seeds


def plot_learning_curves(
    run_dir: str | os.PathLike, keys: list[str] | None = None, out: str | os.PathLike | None = None
) -> Path:
    """Plot ``keys`` (default: :func:`default_keys`) of ``<run_dir>/metrics.jsonl``; return the PNG's path.

    ``out`` defaults to ``<run_dir>/curves.png``. Raises ``ValueError`` if the file has no records and
    ``KeyError`` naming the available metrics if a requested key is not in it.
    """
    run_dir = Path(run_dir)
    records = read_metrics(run_dir)
    if not records:
        raise ValueError(f"{run_dir}: metrics.jsonl has no records to plot")
    present = {k for r in records for k in r if k != "step"}
    keys = default_keys(records) if keys is None else list(keys)
    if missing := [k for k in keys if k not in present]:
        raise KeyError(f"{run_dir}: no metric {missing} in metrics.jsonl; it has {sorted(present)}")
    if not keys:
        raise ValueError(f"{run_dir}: no metrics to plot")

    ncols = min(3, len(keys))
    nrows = math.ceil(len(keys) / ncols)
    fig = Figure(figsize=(4.4 * ncols, 3.1 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, key in zip(axes, keys, strict=False):
        steps, mean, std, n_seeds = _series(records, key)
        marker = "o" if len(steps) <= 30 else None  # a handful of points: show where they are
        if std is None:
            ax.plot(steps, mean, marker=marker, markersize=3, lw=1.5)
        else:
            ax.plot(steps, mean, marker=marker, markersize=3, lw=1.5, label=f"mean of {n_seeds} seeds")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.25, lw=0, label="±1 std over seeds")
            ax.legend(fontsize="x-small", loc="best")
        ax.set_title(key, fontsize="medium")
        ax.set_xlabel("environment steps")
        ax.grid(True, alpha=0.3)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    for ax in axes[len(keys) :]:
        ax.set_visible(False)
    fig.suptitle(run_dir.name, fontsize="medium")

    out = run_dir / CURVES_FILE if out is None else Path(out)
    fmt = out.suffix.lstrip(".").lower() or "png"
    with atomic_open(out, "wb") as f:
        fig.savefig(f, format=fmt, dpi=120)
    return out
