"""The learners' small pure pieces against independent references: GAE, running statistics, the buffer,
configuration errors."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tamarl_jax.train import buffer as buf
from tamarl_jax.train import config as tc
from tamarl_jax.train.cli import parse, parse_with_extension
from tamarl_jax.train.mappo import MAPPOConfig, mappo_config
from tamarl_jax.train.normalize import (
    denormalize,
    init_stats,
    normalize,
    preserve_outputs,
    renormalize,
    update_stats,
)
from tamarl_jax.train.returns import gae


def gae_reference(r, v, nv, done, trunc, gamma, lam):
    """Float64 loop over time: termination zeroes the bootstrap, either end cuts the trace."""
    t_len = len(r)
    adv = np.zeros_like(r, np.float64)
    nxt = 0.0
    for t in reversed(range(t_len)):
        delta = r[t] + gamma * (0.0 if done[t] else nv[t]) - v[t]
        nxt = delta + (0.0 if (done[t] or trunc[t]) else gamma * lam * nxt)
        adv[t] = nxt
    return adv, adv + v


def test_gae_matches_a_float64_loop_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    t_len, e = 40, 6
    r, v, nv = (rng.normal(size=(t_len, e)) for _ in range(3))
    done = rng.random((t_len, e)) < 0.08
    trunc = (rng.random((t_len, e)) < 0.08) & ~done
    adv, ret = gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, nv)), done, trunc, 0.97, 0.9)
    for j in range(e):
        ra, rr = gae_reference(r[:, j], v[:, j], nv[:, j], done[:, j], trunc[:, j], 0.97, 0.9)
        np.testing.assert_allclose(adv[:, j], ra, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ret[:, j], rr, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_and_termination_does_not():
    """One step, reward 0, next value 5: truncated keeps gamma * 5, terminated gives 0."""
    z = jnp.zeros((1, 1))
    nv = jnp.full((1, 1), 5.0)
    adv_trunc, _ = gae(z, z, nv, jnp.array([[False]]), jnp.array([[True]]), 0.9, 0.95)
    adv_done, _ = gae(z, z, nv, jnp.array([[True]]), jnp.array([[False]]), 0.9, 0.95)
    assert float(adv_trunc[0, 0]) == pytest.approx(4.5)
    assert float(adv_done[0, 0]) == 0.0


def test_running_stats_equal_the_batch_statistics_of_everything_seen():
    rng = np.random.default_rng(1)
    parts = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (5, 17, 1, 40)]
    s = init_stats((4,))
    for p in parts:
        s = update_stats(s, jnp.asarray(p, jnp.float32))
    allx = np.concatenate(parts)
    np.testing.assert_allclose(s.mean, allx.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s.var, allx.var(0), rtol=1e-3)
    x = jnp.asarray(allx[:3], jnp.float32)
    np.testing.assert_allclose(denormalize(s, normalize(s, x)), x, rtol=1e-5, atol=1e-5)


def test_popart_keeps_the_critics_real_valued_predictions_when_the_statistics_move():
    """preserve_outputs against a float64 reference: the rescaled output layer, de-normalised with the
    new statistics, predicts what the old layer did with the old ones; renormalize likewise."""
    from tamarl_jax.train.networks import MLP

    net = MLP((8, 8), 1)
    x = jax.random.normal(jax.random.key(0), (32, 5))
    params = net.init(jax.random.key(1), x)
    old = update_stats(
        init_stats(), jnp.asarray(np.random.default_rng(0).normal(-40.0, 6.0, 500), jnp.float32)
    )
    new = update_stats(old, jnp.asarray(np.random.default_rng(1).normal(15.0, 30.0, 500), jnp.float32))
    assert abs(float(new.mean - old.mean)) > 10 and float(new.var / old.var) > 4  # a real move
    kept = {
        "params": {**params["params"], "Dense_2": preserve_outputs(params["params"]["Dense_2"], old, new)}
    }
    before = np.asarray(net.apply(params, x), np.float64) * np.sqrt(float(old.var) + 1e-8) + float(old.mean)
    after = np.asarray(net.apply(kept, x), np.float64) * np.sqrt(float(new.var) + 1e-8) + float(new.mean)
    np.testing.assert_allclose(after, before, rtol=1e-5, atol=1e-4)
    # The hidden layers are untouched; only the output layer changes.
    for k in ("Dense_0", "Dense_1"):
        assert kept["params"][k] is params["params"][k]
    v = jnp.asarray([-50.0, -40.0, 0.3])
    np.testing.assert_allclose(denormalize(new, renormalize(old, new, v)), denormalize(old, v), rtol=1e-5)


def test_buffer_writes_selected_rows_in_order_and_wraps_around():
    b = buf.init_buffer({"x": jnp.zeros(()), "y": jnp.zeros((2,), jnp.int32)}, capacity=5)
    rows = {"x": jnp.arange(4.0), "y": jnp.stack([jnp.arange(4)] * 2, 1).astype(jnp.int32)}
    b = buf.add(b, rows, jnp.array([True, False, True, True]))
    assert int(b.size) == 3 and int(b.position) == 3
    np.testing.assert_array_equal(b.items["x"][:3], [0.0, 2.0, 3.0])
    b = buf.add(b, {"x": jnp.arange(10.0, 14.0), "y": jnp.zeros((4, 2), jnp.int32)})
    # 3 + 4 rows in 5 slots: slots 3, 4 then 0, 1 are overwritten in order
    np.testing.assert_array_equal(b.items["x"], [12.0, 13.0, 3.0, 10.0, 11.0])
    assert int(b.size) == 5 and int(b.position) == 2
    # more selected rows than capacity: the last `capacity` survive, as with sequential writes
    b = buf.add(b, {"x": jnp.arange(100.0, 108.0), "y": jnp.zeros((8, 2), jnp.int32)})
    assert sorted(np.asarray(b.items["x"]).tolist()) == [103.0, 104.0, 105.0, 106.0, 107.0]


def test_buffer_samples_only_written_slots_and_flags_an_empty_buffer():
    b = buf.init_buffer({"x": jnp.zeros(())}, capacity=100)
    _, ok = buf.sample(b, jax.random.key(0), 8)
    assert not np.any(ok)
    b = buf.add(b, {"x": jnp.arange(1.0, 4.0)})
    items, ok = buf.sample(b, jax.random.key(1), 2000)
    assert np.all(ok)
    assert set(np.asarray(items["x"]).tolist()) == {1.0, 2.0, 3.0}
    with pytest.raises(ValueError, match="capacity"):
        buf.init_buffer({"x": jnp.zeros(())}, 0)


def test_bad_configurations_fail_at_once_naming_the_valid_choices():
    with pytest.raises(ValueError, match="available: \\['mappo', 'ta_mappo', 'masac', 'ta_masac', 'maddpg'"):
        tc.preset("mapo")
    with pytest.raises(ValueError, match="'happo' is not available yet \\(not built yet\\)"):
        tc.preset("happo")
    valid = "valid names: \\['simple', 'medium', 'complex', 'simple_arc', 'tiny'\\]"
    with pytest.raises(ValueError, match=valid):
        tc.preset("mappo", "huge")
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        tc.validate(dataclasses.replace(tc.preset("mappo", gpu=False), num_envs=0))
    with pytest.raises(ValueError, match="safety must be one of"):
        tc.validate(dataclasses.replace(tc.preset("mappo", gpu=False), safety="on"))
    with pytest.raises(ValueError, match="coordinator through learner.hierarchy"):
        tc.validate(dataclasses.replace(tc.preset("mappo", gpu=False), env={"coordinator": "greedy"}))
    with pytest.raises(ValueError, match="dual_pool .* needs topology"):
        MAPPOConfig(dual_pool=True, topology=False)
    with pytest.raises(ValueError, match="pool_batch must be >= 1 or None"):
        MAPPOConfig(pool_batch=0)
    with pytest.raises(ValueError, match="unknown MAPPOConfig field"):
        mappo_config(learning_rate=1.0)


def test_cli_errors_and_presets(tmp_path):
    with pytest.raises(SystemExit, match="unknown algorithm 'foo'"):
        parse(["--algo", "foo"])
    with pytest.raises(SystemExit, match="unknown scenario"):
        parse(["--algo", "mappo", "--scenario", "huge"])
    cfg, resume = parse(["--algo", "mappo", "--seeds", "2", "--env", "max_steps=50", "obs_noise=0.01"])
    assert resume is None and cfg.algo == "mappo" and cfg.seeds == 2
    assert cfg.env == {"max_steps": "50", "obs_noise": "0.01"}
    assert tc.env_overrides(cfg)["max_steps"] == 50 and tc.env_overrides(cfg)["safety"] == {"mode": "monitor"}
    # the safety layer's parts, one at a time: no concurrency cap for 4 arms, the suppression kept
    ta, _ = parse(["--algo", "ta_mappo", "--safety-options", "max_concurrent=4", "min_concurrent=4"])
    want = {"mode": "active", "max_concurrent": 4, "min_concurrent": 4}
    assert tc.env_overrides(ta)["safety"] == want and tc.from_dict(tc.to_dict(ta)) == ta
    # a preset's options stay under the command line's, key by key (TA-MASAC's: replacement, repredict)
    tms, _ = parse(["--algo", "ta_masac", "--safety-options", "min_clearance=0.02", "repredict=False"])
    want = {"mode": "active", "replacement": "stop", "repredict": False, "min_clearance": 0.02}
    assert tc.env_overrides(tms)["safety"] == want and tc.from_dict(tc.to_dict(tms)) == tms
    unknown = "unknown safety option\\(s\\) \\['max_movers'\\]; valid: \\['min_clearance'"
    with pytest.raises(SystemExit, match=unknown):
        parse(["--algo", "ta_mappo", "--safety-options", "max_movers=4"])
    with pytest.raises(SystemExit, match="need 1 <= min_concurrent <= max_concurrent"):
        parse(["--algo", "ta_mappo", "--safety-options", "min_concurrent=3", "max_concurrent=2"])
    with pytest.raises(SystemExit, match="min_concurrent=5 is more than the scene's 4 arms"):
        parse(["--algo", "ta_mappo", "--safety-options", "min_concurrent=5"])  # the cap's top is every arm
    assert not cfg.learner.topology and not cfg.learner.hierarchy
    cfg, _ = parse(["--algo", "ta_mappo", "--learner.topo-coef", "0.25"])
    assert cfg.safety == "active" and cfg.learner.topology and cfg.learner.dual_pool and cfg.learner.hierarchy
    assert cfg.learner.topo_coef == 0.25 and tc.env_overrides(cfg)["coordinator"] == "learned"
    assert tc.from_dict(tc.to_dict(cfg)) == cfg
    gpu = tc.validate(tc.preset("ta_mappo", gpu=True))  # the measured GPU size: whole minibatches
    assert gpu.num_envs % gpu.learner.minibatches == 0 and gpu.env_steps_per_update > cfg.env_steps_per_update
    with pytest.raises(SystemExit, match="--resume continues"):
        parse(["--resume", "runs/x", "--seeds", "2"])
    # --updates alone may come with --resume, and only to lengthen the run
    (tmp_path / "config.json").write_text(json.dumps(tc.to_dict(cfg)))
    assert parse_with_extension(["--resume", str(tmp_path)]) == (None, str(tmp_path), None)
    longer = parse_with_extension(["--resume", str(tmp_path), "--updates", str(cfg.updates + 5)])
    assert longer == (None, str(tmp_path), cfg.updates + 5)
    with pytest.raises(SystemExit, match="runs only grow"):
        parse_with_extension(["--resume", str(tmp_path), "--updates", str(cfg.updates - 1)])


def test_ablation_rows_switch_off_one_component_each():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments"))
    from tables import rows_of

    for ta in ("ta_mappo", "ta_masac", "ta_maddpg"):
        got = {}
        for name, (algo, flags) in rows_of("ablation", [], ta).items():
            cfg, _ = parse(["--algo", algo, *flags])
            lc = cfg.learner
            layer = tc.env_overrides(cfg)["safety"]
            rule = (layer.get("replacement", "hold"), layer.get("repredict", False))
            got[name] = (cfg.algo, cfg.safety, lc.topology, lc.dual_pool, lc.hierarchy, rule)
        t, b = ta.upper().replace("_", "-"), ta.removeprefix("ta_")
        own = ("stop", True) if ta == "ta_masac" else ("hold", False)  # the TA-MASAC preset's layer
        assert got == {
            f"{t} full": (ta, "active", True, True, True, own),
            f"{t} without topology awareness": (ta, "active", False, False, True, own),
            f"{t} without dual experience pool": (ta, "active", True, False, True, own),
            f"{t} without safety replacement": (ta, "monitor", True, True, True, ("hold", False)),
            f"{t} without hierarchical control": (ta, "active", True, True, False, own),
            f"base {b.upper()}": (b, "monitor", False, False, False, ("hold", False)),
        }, ta


def test_curve_comparison_reads_each_run_at_or_before_the_step(tmp_path):
    """experiments/compare_curves.py: the last record at or before each step, mean +- std over seeds,
    NaN seeds skipped, '-' where a run had not reached the step; evaluation records are not curves."""
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments"))
    from compare_curves import main

    a, b = tmp_path / "a", tmp_path / "b.jsonl"
    a.mkdir()
    rows_a = [
        {"step": 100, "train/ent_pct": [1.0, 3.0]},
        {"step": 200, "train/ent_pct": [2.0, None]},
        {"step": 200, "eval/ent_pct": [9.0, 9.0]},
        {"step": 300, "train/ent_pct": [None, None], "train/episodes": [0.0, 0.0]},
    ]  # no episode ended
    (a / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows_a) + "\n")
    b.write_text(json.dumps({"step": 150, "train/ent_pct": [5.0, 5.0, 8.0]}) + "\n")
    out = main([f"A={a}", f"B={b}", "--keys", "train/ent_pct", "--steps", "120", "250", "90", "--digits=2"])
    lines = out.splitlines()[2:]
    assert lines[0] == "| 120 (at 100) | A | 2.00 +- 1.00 |"
    assert lines[1] == "| 120 (at -) | B | - |"
    assert lines[2] == "| 250 (at 200) | A | 2.00 +- 0.00 |"  # the NaN seed is skipped
    assert lines[3] == "| 250 (at 150) | B | 6.00 +- 1.41 |"
    assert lines[4] == "| 90 (at -) | A | - |"
    # The chunk at 300 finished no episode: 350 reads the record at 200.
    assert main([f"A={a}", "--keys", "train/ent_pct", "--steps", "350", "--digits=2"]).splitlines()[2] == (
        "| 350 (at 200) | A | 2.00 +- 0.00 |"
    )
    # Run-wide means: per seed over its finite records (1.5 and 3.0), then over seeds.
    mean = main([f"A={a}", f"B={b}", "--keys", "train/ent_pct", "--run-mean", "--digits=2"]).splitlines()[2:]
    assert mean == ["| A | 2 | 200 | 2.25 +- 0.75 (1.50, 3.00) |",
                    "| B | 1 | 150 | 6.00 +- 1.41 (5.00, 5.00, 8.00) |"]  # fmt: skip
    assert main([f"A={a}", "--keys", "train/ent_pct", "--run-mean", "--up-to", "150"]).splitlines()[2] == (
        "| A | 1 | 100 | 2.000 +- 1.000 (1.000, 3.000) |"
    )
    with pytest.raises(SystemExit, match="drop --steps"):
        main([f"A={a}", "--run-mean", "--steps", "100"])
    with pytest.raises(SystemExit, match="label=path"):
        main([str(a)])


def test_determinism_comparison_finds_the_first_difference():
    """benchmarks/determinism.py: bit-equal records (NaN = NaN, timings ignored) compare equal; the
    first differing value is named by step and key, with the largest relative difference."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from determinism import compare

    base = [{"step": 10, "train/return": [-1.0, None], "time/chunk_s": 3.0},
            {"step": 20, "train/return": [-0.5, 2.0], "learn/kl": 0.01}]  # fmt: skip
    same = [{"step": 10, "train/return": [-1.0, None], "time/chunk_s": 9.0},
            {"step": 20, "train/return": [-0.5, 2.0], "learn/kl": 0.01}]  # fmt: skip
    assert compare(base, same) == dict(equal=True, first_diff="-", max_rel_diff=0.0)
    off = [same[0], {"step": 20, "train/return": [-0.5, 2.5], "learn/kl": 0.011}]
    c = compare(base, off)
    assert not c["equal"] and c["first_diff"] == "20 learn/kl[0]"  # keys in sorted order
    assert c["max_rel_diff"] == pytest.approx(0.5 / 2.5)
    assert compare(base, base[:1])["equal"] is False  # a missing record is a difference
