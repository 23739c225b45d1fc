"""The run folder: atomic JSON, run-folder names, the metrics log (JSONL + TensorBoard), checkpoints, plots.

Crashes are simulated by making a write fail half-way (monkeypatched ``json.dump``, orbax's final
rename) or by leaving what a killed process leaves (a cut-off last line, a temporary checkpoint folder).
"""

from __future__ import annotations

import json
import struct as bytestruct
from datetime import datetime
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from tamarl_jax.train import run_dir as rd
from tamarl_jax.train.checkpoint import Checkpointer
from tamarl_jax.train.plots import default_keys, plot_learning_curves
from tamarl_jax.train.run_dir import MetricsLog, make_run_dir, read_metrics, write_json_atomic


def _strict_json(path: Path):
    """Parse like a strict reader: NaN / Infinity tokens are an error."""

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def _leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]


# --------------------------------------------------------------------------------------------------
# Atomic JSON


def test_write_json_atomic_converts_numpy_jax_and_nonfinite(tmp_path):
    @flax.struct.dataclass
    class Cfg:
        lr: float
        sizes: tuple

    obj = {
        "np_int": np.int64(3),
        "np_float": np.float32(0.5),
        "np_bool": np.bool_(True),
        "jax_scalar": jnp.float32(2.0),
        "jax_vec": jnp.arange(3, dtype=jnp.int32),
        "matrix": np.eye(2),
        "nan": float("nan"),
        "vec_nan": np.array([1.0, np.nan, np.inf]),
        "path": tmp_path,
        "cfg": Cfg(lr=1e-3, sizes=(64, 64)),
        7: "int key",
    }
    path = write_json_atomic(tmp_path / "a.json", obj)
    got = _strict_json(path)
    assert got == {
        "np_int": 3,
        "np_float": 0.5,
        "np_bool": True,
        "jax_scalar": 2.0,
        "jax_vec": [0, 1, 2],
        "matrix": [[1.0, 0.0], [0.0, 1.0]],
        "nan": None,
        "vec_nan": [1.0, None, None],
        "path": str(tmp_path),
        "cfg": {"lr": 1e-3, "sizes": [64, 64]},
        "7": "int key",
    }
    assert type(got["np_int"]) is int and _leftovers(tmp_path) == []
    with pytest.raises(TypeError, match="key_data"):
        write_json_atomic(tmp_path / "k.json", {"key": jax.random.key(0)})
    with pytest.raises(TypeError, match="object"):
        write_json_atomic(tmp_path / "o.json", {"x": object()})
    assert not (tmp_path / "k.json").exists() and not (tmp_path / "o.json").exists()


def test_write_json_atomic_failure_mid_write_keeps_old_file(tmp_path, monkeypatch):
    path = write_json_atomic(tmp_path / "config.json", {"version": 1})
    real_dump = json.dump

    def dump_half_then_die(obj, f, **kw):
        f.write('{"version": 2, "trunc')  # part of the new content reaches the temporary file
        f.flush()
        raise OSError("disk died mid-write")

    monkeypatch.setattr(rd.json, "dump", dump_half_then_die)
    with pytest.raises(OSError, match="mid-write"):
        write_json_atomic(path, {"version": 2})
    monkeypatch.setattr(rd.json, "dump", real_dump)
    assert _strict_json(path) == {"version": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]  # temporary file removed
    write_json_atomic(path, {"version": 3})
    assert _strict_json(path) == {"version": 3}


# --------------------------------------------------------------------------------------------------
# Run folder names


def test_make_run_dir_names_and_collisions(tmp_path):
    now = datetime(2025, 3, 7, 14, 5, 9)
    root = tmp_path / "runs"  # created on demand
    first = make_run_dir(root, "ta_mappo", "simple", now=now)
    assert first == root / "ta_mappo-simple-20250307-140509" and first.is_dir()
    second = make_run_dir(root, "ta_mappo", "simple", now=now)
    third = make_run_dir(root, "ta_mappo", "simple", now=now)
    assert (second.name, third.name) == (
        "ta_mappo-simple-20250307-140509-1",
        "ta_mappo-simple-20250307-140509-2",
    )
    assert make_run_dir(root, "mappo", "simple", now=now).name == "mappo-simple-20250307-140509"
    assert make_run_dir(root, "mappo", "simple").name.startswith("mappo-simple-")  # default: the clock
    for bad in ("", "a/b", ".."):
        with pytest.raises(ValueError):
            make_run_dir(root, bad, "simple", now=now)


# --------------------------------------------------------------------------------------------------
# Metrics log


def _tb_scalars(run: Path) -> tuple[dict[str, list[tuple[int, float]]], list[int]]:
    """Scalars ``{tag: [(step, value), ...]}`` and purge (SessionLog START) steps from ``run/tb``.

    Uses tensorboard's event accumulator if installed, else reads the TFRecord framing (u64 length,
    u32 crc, payload, u32 crc) and parses the payloads with tensorboardX's Event proto.
    """
    from tensorboardX.proto import event_pb2

    scalars: dict[str, list[tuple[int, float]]] = {}
    starts = []
    files = sorted((run / "tb").glob("events.out.tfevents.*"))
    assert files, "no TensorBoard event file"
    for path in files:
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = bytestruct.unpack("<Q", data[pos : pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + length])
            pos += 12 + length + 4
            if event.HasField("session_log") and event.session_log.status == event.session_log.START:
                starts.append(event.step)
            for v in event.summary.value:
                scalars.setdefault(v.tag, []).append((event.step, v.simple_value))
    return scalars, starts


def test_metrics_log_append_read_and_tensorboard(tmp_path):
    with MetricsLog(tmp_path) as log:
        log.write(0, {"return": np.float32(1.5), "success": jnp.asarray([0.0, 1.0, 1.0]), "n": 3})
        log.write(jnp.int32(1000), {"return": jnp.float32(2.5), "success": np.array([1.0, np.nan, 1.0])})
        log.write(1000, {"eval/return": 7.0})  # same step again (e.g. evaluation): allowed
        with pytest.raises(ValueError, match="decrease"):
            log.write(999, {"return": 0.0})
        with pytest.raises(ValueError, match="shape"):
            log.write(2000, {"bad": np.zeros((2, 2))})
        with pytest.raises(ValueError, match="step"):
            log.write(2000, {"step": 1})
        with pytest.raises(TypeError):
            log.write(True, {"return": 1.0})
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3 and all(json.loads(line) for line in lines)
    assert read_metrics(tmp_path) == [
        {"step": 0, "return": 1.5, "success": [0.0, 1.0, 1.0], "n": 3},
        {"step": 1000, "return": 2.5, "success": [1.0, None, 1.0]},
        {"step": 1000, "eval/return": 7.0},
    ]
    scalars, starts = _tb_scalars(tmp_path)
    assert starts == []
    assert scalars["return"] == [(0, 1.5), (1000, 2.5)]
    assert scalars["success"][0] == (0, pytest.approx(2 / 3))
    assert np.isnan(scalars["success"][1][1])  # a NaN seed makes the mean NaN
    assert scalars["success/seed_2"] == [(0, 1.0), (1000, 1.0)]
    assert scalars["eval/return"] == [(1000, 7.0)]
    with pytest.raises(FileExistsError, match="resume_step"):
        MetricsLog(tmp_path)  # a new run must not append to an old run's curve


def test_metrics_log_resume_drops_later_lines_and_purges_tensorboard(tmp_path):
    with MetricsLog(tmp_path) as log:
        for step in range(0, 500, 100):
            log.write(step, {"return": float(step)})
    with MetricsLog(tmp_path, resume_step=200) as log:  # last checkpoint at 200; 300 and 400 come again
        assert log.last_step == 200
        with pytest.raises(ValueError, match="decrease"):
            log.write(100, {"return": 0.0})
        log.write(300, {"return": -3.0})
    assert [(r["step"], r["return"]) for r in read_metrics(tmp_path)] == [
        (0, 0.0),
        (100, 100.0),
        (200, 200.0),
        (300, -3.0),
    ]
    scalars, starts = _tb_scalars(tmp_path)
    assert starts == [201]  # TensorBoard hides the old run's events at steps >= 201
    assert len(list((tmp_path / "tb").glob("events.out.tfevents.*"))) == 2  # the second did not overwrite
    assert scalars["return"][-1] == (300, -3.0)


def test_metrics_log_recovers_from_a_cut_off_last_line(tmp_path):
    with MetricsLog(tmp_path) as log:
        log.write(0, {"return": 1.0})
        log.write(100, {"return": 2.0})
    path = tmp_path / "metrics.jsonl"
    with open(path, "ab") as f:
        f.write(b'{"step": 200, "retu')  # the process died inside this write
    with pytest.warns(UserWarning, match="without a newline"):
        assert [r["step"] for r in read_metrics(tmp_path)] == [0, 100]
    with pytest.warns(UserWarning, match="without a newline"), MetricsLog(tmp_path, resume_step=100) as log:
        log.write(200, {"return": 3.0})
    assert path.read_bytes().endswith(b"\n") and [r["step"] for r in read_metrics(tmp_path)] == [0, 100, 200]
    assert _leftovers(tmp_path) == []

    path.write_bytes(b'{"step": 0}\n\x00\x00\x00\n{"step": 5}\n')  # garbage before the last line: not a crash
    with pytest.raises(ValueError, match="line 2"):
        read_metrics(tmp_path)
    path.write_bytes(b'{"step": 0}\n{"st\x00\x00\n')  # garbage as the last, terminated line: a crash
    with pytest.warns(UserWarning, match="unreadable last line"):
        assert read_metrics(tmp_path) == [{"step": 0}]


# --------------------------------------------------------------------------------------------------
# Checkpoints


@flax.struct.dataclass
class TrainState:
    params: dict
    opt_count: jax.Array  # int32
    done: jax.Array  # bool
    key: jax.Array  # typed threefry keys, one per seed
    rbg_key: jax.Array  # typed rbg key
    host: np.ndarray  # a numpy leaf stays numpy
    step: int  # a Python number leaf
    name: str = flax.struct.field(pytree_node=False, default="ta_mappo")


def _state(seed: int) -> TrainState:
    k = jax.random.key(seed)
    w = jax.random.normal(k, (3, 4))
    w = w.at[0, 0].set(jnp.nan).at[0, 1].set(-0.0)  # bit-level details a lossy path would lose
    return TrainState(
        params={"w": w, "b": jnp.full((4,), seed, jnp.bfloat16), "u8": jnp.arange(5, dtype=jnp.uint8) + seed},
        opt_count=jnp.int32(seed * 7),
        done=jnp.asarray([True, False, seed % 2 == 0]),
        key=jax.random.split(jax.random.key(seed + 100), 3),
        rbg_key=jax.random.key(seed, impl="rbg"),
        host=np.arange(3, dtype=np.int16) * seed,
        step=seed,
    )


def _bits(x):
    """(dtype, shape, raw bytes) of a leaf; key arrays by their impl and key data."""
    if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
        return (str(jax.random.key_impl(x)), *_bits(jax.random.key_data(x)))
    a = np.asarray(x)
    return (a.dtype, a.shape, a.tobytes())


def _assert_identical(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)

    def check(x, y):
        assert type(x) is type(y), (type(x), type(y))
        assert _bits(x) == _bits(y)
        if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=np.asarray(x).dtype.kind == "f")

    jax.tree.map(check, a, b)


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    saved = _state(3)
    with Checkpointer(tmp_path) as ckpt:
        assert ckpt.latest_step() is None
        folder = ckpt.save(4096, saved, {"chunk": np.int64(2), "env_steps": 4096, "wall_time": 12.5})
        assert folder == tmp_path.resolve() / "checkpoints" / "4096" and folder.is_dir()
        assert ckpt.latest_step() == 4096

    with Checkpointer(tmp_path) as ckpt:  # a new process: everything comes from disk
        like = _state(0).replace(name="from-like")
        restored, meta = ckpt.restore(None, like)
        assert meta == {"chunk": 2, "env_steps": 4096, "wall_time": 12.5}
        assert restored.name == "from-like"  # static fields come from like
        _assert_identical(restored.replace(name=saved.name), saved)
        assert restored.key.dtype == saved.key.dtype and str(jax.random.key_impl(restored.rbg_key)) == "rbg"
        assert restored.params["w"].sharding == like.params["w"].sharding
        assert isinstance(restored.host, np.ndarray) and type(restored.step) is int
        # the restored keys are live keys: they draw the same numbers as the saved ones
        np.testing.assert_array_equal(jax.random.uniform(restored.key[1]), jax.random.uniform(saved.key[1]))

        abstract = jax.eval_shape(lambda: _state(0))  # restore without materialising an init
        abstract = abstract.replace(host=np.zeros(3, np.int16), step=0)
        restored2, _ = ckpt.restore(4096, abstract)
        _assert_identical(restored2, saved)

        # Python-number leaves may become 0-d arrays after an update (and back): same category accepted
        promoted = saved.replace(step=jnp.int32(saved.step + 1))
        ckpt.save(8192, promoted, {})
        back, _ = ckpt.restore(8192, like)
        assert type(back.step) is int and back.step == saved.step + 1
        forward, _ = ckpt.restore(4096, like.replace(step=jnp.int32(0)))
        assert forward.step.dtype == jnp.int32 and int(forward.step) == saved.step


def test_checkpoint_latest_step_max_to_keep_and_order(tmp_path):
    with Checkpointer(tmp_path, max_to_keep=2) as ckpt:
        for i, step in enumerate((100, 200, 300, 400)):
            ckpt.save(step, {"x": jnp.float32(i)}, {"i": i})
        assert ckpt.all_steps() == [300, 400] and ckpt.latest_step() == 400
        assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["300", "400"]
        state, meta = ckpt.restore(300, {"x": jnp.float32(0)})
        assert float(state["x"]) == 2.0 and meta == {"i": 2}
        with pytest.raises(ValueError, match="not after"):
            ckpt.save(400, {"x": jnp.float32(0)}, {})  # orbax would silently skip this


def test_checkpoint_restore_errors(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        with pytest.raises(FileNotFoundError, match=str(tmp_path / "checkpoints")):
            ckpt.restore(None, {"x": jnp.zeros(2)})
        ckpt.save(10, {"w": jnp.zeros((2, 3)), "k": jax.random.key(0), "n": jnp.int32(1)}, {})
        with pytest.raises(FileNotFoundError, match=r"step 11 .*\[10\]"):
            ckpt.restore(11, {"x": jnp.zeros(2)})
        ok = {"w": jnp.ones((2, 3)), "k": jax.random.key(1), "n": jnp.int32(0)}
        cases = {
            "extra leaf": ({**ok, "extra": jnp.zeros(1)}, r"\['extra'\]: in like, not in the checkpoint"),
            "missing leaf": ({"w": ok["w"], "k": ok["k"]}, r"\['n'\]: in the checkpoint, not in like"),
            "shape": (
                {**ok, "w": jnp.ones((3, 2))},
                r"\['w'\]: float32\(2, 3\) in the checkpoint, float32\(3, 2\)",
            ),
            "dtype": ({**ok, "w": jnp.ones((2, 3), jnp.int32)}, r"\['w'\]: float32\(2, 3\) .* int32\(2, 3\)"),
            "key impl": (
                {**ok, "k": jax.random.key(1, impl="rbg")},
                r"\['k'\]: threefry2x32 key\(\) in the checkpoint, rbg key\(\) in like",
            ),
            "raw key": (
                {**ok, "k": jax.random.key_data(ok["k"])},
                r"\['k'\]: threefry2x32 key\(\) .* uint32\(2,\)",
            ),
        }
        for like, message in cases.values():
            with pytest.raises(ValueError, match=message):
                ckpt.restore(10, like)
        with pytest.raises(TypeError, match="static"):
            ckpt.save(20, {"s": "a string leaf"}, {})


def test_checkpoint_crash_mid_save_keeps_the_previous_one(tmp_path, monkeypatch):
    """Orbax writes ``<step>.orbax-checkpoint-tmp-*`` and renames it at the end: kill it before the rename."""
    ckpt = Checkpointer(tmp_path)
    ckpt.save(1, {"x": jnp.arange(3.0)}, {"ok": True})

    def die(self, *args, **kwargs):
        raise KeyboardInterrupt("killed before the final rename")

    monkeypatch.setattr(ocp.path.atomicity.AtomicRenameTemporaryPath, "finalize", die)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(2, {"x": jnp.arange(3.0) + 1}, {"ok": False})
    monkeypatch.undo()
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert "1" in names and "2" not in names and any(".orbax-checkpoint-tmp" in n for n in names), names

    with Checkpointer(tmp_path) as again:  # the restarted run
        assert again.latest_step() == 1
        state, meta = again.restore(None, {"x": jnp.zeros(3)})
        np.testing.assert_array_equal(state["x"], [0.0, 1.0, 2.0])
        assert meta == {"ok": True}
        assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["1"]  # tmp folder cleaned up
        again.save(2, {"x": jnp.zeros(3)}, {})
        assert again.all_steps() == [1, 2]


# --------------------------------------------------------------------------------------------------
# Plots


def test_plot_learning_curves(tmp_path):
    with MetricsLog(tmp_path) as log:
        for i, step in enumerate(range(0, 5000, 1000)):
            log.write(step, {"episode_return": np.array([i, i + 1.0, i - 1.0]), "loss/actor": 1.0 / (i + 1),
                             "entangled_steps": float(i), "sps": 1e4})  # fmt: skip
    assert default_keys(read_metrics(tmp_path)) == ["episode_return", "entangled_steps", "loss/actor"]
    out = plot_learning_curves(tmp_path)
    assert out == tmp_path / "curves.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
    custom = plot_learning_curves(tmp_path, keys=["sps"], out=tmp_path / "sps.png")
    assert custom.read_bytes()[:4] == b"\x89PNG" and _leftovers(tmp_path) == []
    with pytest.raises(KeyError, match="sps"):
        plot_learning_curves(tmp_path, keys=["nope"])


def test_zero_size_leaves_round_trip(tmp_path):
    """MJX data of a contact-free model holds zero-size arrays, which orbax refuses to write."""
    state = {"empty": jnp.zeros((0, 3)), "ids": jnp.zeros((2, 0), jnp.int32), "x": jnp.arange(3.0)}
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, state, {})
        back, _ = ckpt.restore(None, jax.eval_shape(lambda: state))
    assert back["empty"].shape == (0, 3) and back["ids"].dtype == jnp.int32
    np.testing.assert_array_equal(back["x"], state["x"])


# --------------------------------------------------------------------------------------------------
# Summary over seeds


def test_summary_leaves_out_only_the_seeds_where_a_column_is_undefined(tmp_path):
    """``makespan`` is defined only where an episode succeeded: one seed without a success must not
    turn the column into NaN (as it did before), nor be averaged in as a number; every other column
    keeps all seeds, and a NaN in one of them stays NaN."""
    from tamarl_jax.train.trainer import SUMMARY_KEYS, format_metric, summarize

    per_seed = {k: np.array([1.0, 2.0, 4.0]) for k in SUMMARY_KEYS}
    per_seed["makespan"] = np.array([397.5, 136.5, np.nan])
    per_seed["succ_pct"] = np.array([60.0, 100.0, 0.0])
    out = summarize(per_seed)
    assert out["makespan"] == dict(mean=267.0, std=130.5, per_seed=[397.5, 136.5, None], seeds=2)
    assert out["succ_pct"]["mean"] == pytest.approx(160 / 3) and out["succ_pct"]["seeds"] == 3
    assert out["return"]["std"] == pytest.approx(np.std([1.0, 2.0, 4.0]))
    none = summarize({**per_seed, "makespan": np.full(3, np.nan)})["makespan"]
    assert none == dict(mean=None, std=None, per_seed=[None] * 3, seeds=0)
    # It round-trips through strict JSON and prints what it is.
    write_json_atomic(tmp_path / "s.json", out)
    assert _strict_json(tmp_path / "s.json")["makespan"]["seeds"] == 2
    assert format_metric("makespan", out["makespan"]) == (
        "        makespan:   267.00 +- 130.50 over 2 of 3 seeds  (per seed 397.50, 136.50, -)"
    )
    assert (
        format_metric("makespan", none)
        == "        makespan:        - +- - over 0 of 3 seeds  (per seed -, -, -)"
    )
    assert "over" not in format_metric("return", out["return"])
    # A column that must be defined for every seed stays NaN when one seed diverged: a fault is not
    # averaged away (JSON gets null for it).
    bad = summarize({**per_seed, "return": np.array([1.0, np.nan, 4.0])})["return"]
    assert np.isnan(bad["mean"]) and np.isnan(bad["std"]) and bad["per_seed"] == [1.0, None, 4.0]
    assert bad["seeds"] == 2
    assert format_metric("return", bad) == (
        "          return:      nan +- nan (not finite in 1 of 3 seeds)  (per seed 1.00, -, 4.00)"
    )
    write_json_atomic(tmp_path / "bad.json", {"return": bad})
    assert _strict_json(tmp_path / "bad.json")["return"]["mean"] is None
