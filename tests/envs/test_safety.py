"""Safety layer: suppression of colliding and braiding commands, concurrency cap, modes, vmap.

Scene ``simple`` (arms 0, 2 reachers, 1, 3 nimbles at azimuths 0, 90, 180, 270 deg). States are the
unloaded shapes of section commands (``settle``), so that "current" and "predicted" come from the
same forward kinematics. Every filter configuration is compiled once per module and reused.
"""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from tamarl_jax.envs import scene
from tamarl_jax.envs.config import make_env_config
from tamarl_jax.envs.safety import REASONS, SafetyConfig, predict, safety_filter, surface_clearance
from tamarl_jax.topology import TopologyFeatures, append_letters, empty_word, topology_features

# A generic braid axis: at angle 0 the tips of arms 1 and 3 share x = 0 (a non-generic projection).
ACTIVE = SafetyConfig(mode="active", braid_axis_angle=0.3)
CLEARANCE, LINKING, WRITHE, BRAID = range(len(REASONS))


@pytest.fixture(scope="module")
def world():
    cfg = scene.make_scene_config("simple")
    m, idx = scene.build_model(cfg)
    mx = mjx.put_model(m)
    radius = jnp.asarray([a.link_radius for a in cfg.arm_types], jnp.float32)
    d0 = mjx.make_data(mx)

    @jax.jit
    def settle(mx, commands):
        """The data and topology of the configuration that ``commands`` settle to (no load)."""
        d = mjx.kinematics(mx, d0.replace(qpos=scene.commanded_qpos(commands, idx, d0.qpos)))
        return d, topology_features(scene.centerlines(d, idx), scene.centerline_mask(idx))

    predict_jit = jax.jit(lambda d, c: predict(idx, d, c))

    @functools.cache
    def filt(cfg: SafetyConfig, batched: bool = False):
        f = lambda *args: safety_filter(cfg, idx, *args)
        if batched:  # data, commands, prev, priority, (radius shared), word, current
            f = jax.vmap(f, in_axes=(0, 0, 0, 0, None, 0, 0))
        return jax.jit(f)

    class World:
        pass

    w = World()
    w.cfg, w.idx, w.mx, w.radius, w.settle, w.filt = cfg, idx, mx, radius, settle, filt
    w.zero = np.zeros(idx.command_limit.shape, np.float32)
    w.gap = lambda d, c: np.asarray(surface_clearance(predict_jit(d, c).features.clearance, radius))
    return w


def _cmd(w, **arms):
    """Commands with arm i's first entries set: ``_cmd(w, a0=[1, -1])``."""
    c = w.zero.copy()
    for k, v in arms.items():
        c[int(k[1:]), : len(v)] = v
    return jnp.asarray(c)


def _run(w, cfg, state_cmd, prev, cmd, priority, word=None, current=None):
    d, feats = w.settle(w.mx, state_cmd)
    word = empty_word(16) if word is None else word
    current = feats if current is None else current
    out = w.filt(cfg)(d, cmd, prev, jnp.asarray(priority, jnp.float32), w.radius, word, current)
    return jax.device_get(out), d


PRIORITY = [0.9, 0.2, 0.5, 0.1]  # arm 0 above arm 1
HIT = dict(a0=[1.0, -1.0], a1=[1.8, 1.8])  # section-0 bends of arms 0 and 1 toward each other


@pytest.fixture(scope="module")
def collision(world):
    """Straight arms, both neighbours commanded into each other; checked to collide without safety."""
    w = world
    cmd, zero = _cmd(w, **HIT), jnp.asarray(w.zero)
    d, _ = w.settle(w.mx, zero)
    gap = w.gap(d, cmd)
    assert gap[0, 1] < ACTIVE.min_clearance < w.gap(d, zero)[0, 1]
    return cmd, zero, gap


def test_active_suppresses_the_lower_priority_mover(world, collision):
    w, (cmd, zero, unsafe_gap) = world, collision
    out, d = _run(w, ACTIVE, zero, zero, cmd, PRIORITY)
    np.testing.assert_array_equal(out.suppressed, [False, True, False, False])
    assert out.reasons[1, CLEARANCE] and not out.reasons[0].any()
    np.testing.assert_array_equal(out.commands[1], zero[1])  # hold
    np.testing.assert_array_equal(out.commands[0], cmd[0])  # the higher-priority arm goes
    assert out.predicted_clearance[0, 1] == pytest.approx(unsafe_gap[0, 1], abs=1e-6)
    applied = w.gap(d, jnp.asarray(out.commands))
    assert applied[0, 1] >= max(ACTIVE.min_clearance, unsafe_gap[0, 1])
    assert out.would_intervene[1] and not out.waiting.any()


def test_single_mover_is_blamed_whatever_its_priority(world):
    """Arm 0 already bent (and held there); arm 1 (now the higher priority) moves into it."""
    w = world
    state = _cmd(w, a0=HIT["a0"])
    out, d = _run(w, ACTIVE, state, state, _cmd(w, **HIT), [0.1, 0.9, 0.5, 0.3])
    np.testing.assert_array_equal(out.suppressed, [False, True, False, False])
    np.testing.assert_array_equal(out.commands, state)
    np.testing.assert_allclose(w.gap(d, jnp.asarray(out.commands)), w.gap(d, state), atol=1e-6)


def test_arm_in_a_bad_state_may_move_out(world, collision):
    """From the colliding shape, a small retreat of arm 1 is still below min_clearance but better: allowed."""
    w, (cmd, _, unsafe_gap) = world, collision
    d, _ = w.settle(w.mx, cmd)
    retreat = _cmd(w, a0=HIT["a0"], a1=[1.8, 1.6])
    assert unsafe_gap[0, 1] < w.gap(d, retreat)[0, 1] < ACTIVE.min_clearance
    out, _ = _run(w, ACTIVE, cmd, cmd, retreat, PRIORITY)
    assert not out.suppressed.any()
    out, _ = _run(w, ACTIVE, retreat, retreat, cmd, PRIORITY)  # and back in again: worse, suppressed
    np.testing.assert_array_equal(out.suppressed, [False, True, False, False])


def test_retract_moves_suppressed_commands_toward_straight(world, collision):
    w, (cmd, _, _) = world, collision
    prev = _cmd(w, a1=[0.4, 0.4])
    out, _ = _run(w, dataclasses.replace(ACTIVE, replacement="retract"), prev, prev, cmd, PRIORITY)
    assert out.suppressed[1]
    np.testing.assert_allclose(out.commands[1], 0.5 * np.asarray(prev[1]))


def test_current_commands_invert_the_commanded_shape(world):
    w = world
    rng = np.random.default_rng(0)
    lim = np.asarray(w.idx.command_limit)
    cmd = jnp.asarray(rng.uniform(-1, 1, lim.shape) * lim, jnp.float32)  # padding: limit 0 -> 0
    q = scene.commanded_qpos(cmd, w.idx, jnp.zeros(w.mx.nq, jnp.float32))
    np.testing.assert_allclose(scene.current_commands(q, w.idx), cmd, atol=1e-6)
    far = scene.commanded_qpos(cmd * 3.0, w.idx, jnp.zeros(w.mx.nq, jnp.float32))  # beyond the limits
    np.testing.assert_allclose(scene.current_commands(far, w.idx), np.clip(3 * cmd, -lim, lim), atol=1e-5)


def test_stop_replaces_with_the_current_shape_not_the_previous_command(world, collision):
    """Arm 1 lags its previous command (bent 0.4 of the way to 1.0): hold would keep it heading for
    1.0, stop commands the 0.4 it has."""
    w, (cmd, _, _) = world, collision
    state, prev = _cmd(w, a1=[0.4, 0.4]), _cmd(w, a1=[1.0, 1.0])
    out, _ = _run(w, dataclasses.replace(ACTIVE, replacement="stop"), state, prev, cmd, PRIORITY)
    np.testing.assert_array_equal(out.suppressed, [False, True, False, False])
    np.testing.assert_allclose(out.commands[1], np.asarray(state[1]), atol=1e-6)
    np.testing.assert_array_equal(out.commands[0], cmd[0])  # the unsuppressed arm is untouched
    hold, _ = _run(w, ACTIVE, state, prev, cmd, PRIORITY)
    np.testing.assert_array_equal(hold.commands[1], prev[1])


def test_monitor_flags_without_changing_and_off_does_nothing(world, collision):
    w, (cmd, zero, _) = world, collision
    mon, _ = _run(w, dataclasses.replace(ACTIVE, mode="monitor"), zero, zero, cmd, PRIORITY)
    np.testing.assert_array_equal(mon.commands, cmd)
    np.testing.assert_array_equal(mon.would_intervene, [False, True, False, False])
    assert mon.suppressed[1] and mon.reasons[1, CLEARANCE]
    off, _ = _run(w, dataclasses.replace(ACTIVE, mode="off"), zero, zero, cmd, PRIORITY)
    np.testing.assert_array_equal(off.commands, cmd)
    assert not (off.would_intervene.any() or off.suppressed.any() or off.waiting.any())
    assert off.cap == w.idx.num_arms and off.risk == 0


def test_repredict_catches_a_held_command_that_still_collides(world):
    """Arm 1 lags a previous command that, with arm 0's new one, still collides once arm 1 is held."""
    w = world
    zero, prev = jnp.asarray(w.zero), _cmd(w, a1=[1.8, 1.6])
    cmd = _cmd(w, **HIT)
    d, _ = w.settle(w.mx, zero)
    assert w.gap(d, _cmd(w, a0=HIT["a0"], a1=[1.8, 1.6]))[0, 1] < ACTIVE.min_clearance
    once, _ = _run(w, ACTIVE, zero, prev, cmd, PRIORITY)
    np.testing.assert_array_equal(once.suppressed, [False, True, False, False])  # documented limit
    twice, _ = _run(w, dataclasses.replace(ACTIVE, repredict=True), zero, prev, cmd, PRIORITY)
    np.testing.assert_array_equal(twice.suppressed, [True, True, False, False])
    np.testing.assert_array_equal(twice.commands, prev)
    assert w.gap(d, jnp.asarray(twice.commands))[0, 1] >= ACTIVE.min_clearance


def test_harmless_command_passes_unchanged(world):
    w = world
    zero, cmd = jnp.asarray(w.zero), _cmd(w, a2=[0.05])
    out, _ = _run(w, ACTIVE, zero, zero, cmd, PRIORITY)
    np.testing.assert_array_equal(out.commands, cmd)
    assert not (out.would_intervene.any() or out.reasons.any())
    assert out.moving_in_zone.tolist() == [False, False, True, False]


def _with_linking(feats, lk):
    """``feats`` with |Lk| = lk on pair (0, 1) (built from device arrays: no recompile of the filter)."""
    link = jnp.zeros_like(feats.linking).at[0, 1].set(lk).at[1, 0].set(lk)
    return TopologyFeatures(linking=link, writhe=feats.writhe, clearance=feats.clearance)


@pytest.mark.parametrize(
    "max_concurrent, want",
    # risk ~0.02, 0.5, 1. Default None: C from all 4 arms; a fixed 3: C = 3, 2, 1 (halves round up).
    [(None, [4, 3, 1]), (3, [3, 2, 1])],
)
def test_concurrency_cap_falls_with_risk_and_keeps_the_highest_priorities(world, max_concurrent, want):
    w = world
    cfg = dataclasses.replace(ACTIVE, max_concurrent=max_concurrent)
    zero = jnp.asarray(w.zero)
    cmd = _cmd(w, a0=[0.05], a1=[0.05], a2=[0.05], a3=[0.05])  # four small moves, all tips in the zone
    priority = [0.1, 0.9, 0.5, 0.3]
    order = np.argsort(priority)[::-1]  # 1, 2, 3, 0
    _, feats = w.settle(w.mx, zero)
    caps = []
    for lk in (0.0, 0.25, 0.5):
        out, _ = _run(w, cfg, zero, zero, cmd, priority, current=_with_linking(feats, lk))
        assert out.moving_in_zone.all() and not out.suppressed.any()
        moving = np.any(out.commands != np.asarray(zero), axis=1)
        assert moving.sum() == out.cap
        np.testing.assert_array_equal(moving, np.isin(np.arange(4), order[: out.cap]))
        np.testing.assert_array_equal(out.waiting, ~moving)
        caps.append(int(out.cap))
        assert out.risk == pytest.approx(max(lk / cfg.max_abs_linking, 0.01 / 0.478), abs=1e-3)
    assert caps == want


def _sigma1_word(n):
    return append_letters(empty_word(16), jnp.ones((n,), jnp.int32))


def test_braid_growth_past_the_threshold_is_suppressed(world):
    """Arm 0 bends inward, its tip passing arm 1's along the projection axis (one crossing)."""
    w = world
    zero, cmd = jnp.asarray(w.zero), _cmd(w, a0=[1.0])
    free, _ = _run(w, ACTIVE, zero, zero, cmd, PRIORITY, word=_sigma1_word(0))
    assert not free.suppressed.any() and free.predicted_braid_length == 1
    full, _ = _run(w, ACTIVE, zero, zero, cmd, PRIORITY, word=_sigma1_word(ACTIVE.max_braid_length))
    assert full.predicted_braid_length == ACTIVE.max_braid_length + 1
    np.testing.assert_array_equal(full.suppressed, [True, False, False, False])
    assert full.reasons[0, BRAID] and not full.reasons[:, :BRAID].any()
    np.testing.assert_array_equal(full.commands, zero)
    # Both arms of the swapping pair move: the lower-priority one (arm 1) is held.
    both, _ = _run(w, ACTIVE, zero, zero, _cmd(w, a0=[1.0], a1=[0.0, 1.8]), PRIORITY, word=_sigma1_word(8))
    np.testing.assert_array_equal(both.suppressed, [False, True, False, False])
    assert both.reasons[1, BRAID]


def test_invalid_settings_raise():
    with pytest.raises(ValueError, match="mode"):
        SafetyConfig(mode="on")
    with pytest.raises(ValueError, match="replacement"):
        SafetyConfig(replacement="freeze")
    with pytest.raises(ValueError, match="min_concurrent"):
        SafetyConfig(min_concurrent=0)
    with pytest.raises(ValueError, match="min_concurrent"):
        SafetyConfig(min_concurrent=3, max_concurrent=2)
    SafetyConfig(min_concurrent=3)  # max None (every arm): checked against the scene's arm count
    with pytest.raises(ValueError, match="min_concurrent=5 is more than the scene's 4 arms"):
        make_env_config("simple", safety=dict(mode="active", min_concurrent=5))


def test_shapes_dtypes_and_vmap(world, collision):
    w, (cmd, zero, _) = world, collision
    n, c = w.zero.shape
    cases = [  # state, prev, commands, priority
        (zero, zero, cmd, PRIORITY),
        (zero, zero, _cmd(w, a2=[0.05]), PRIORITY),
        (zero, zero, _cmd(w, a0=[0.05], a1=[0.05], a2=[0.05], a3=[0.05]), [0.1, 0.9, 0.5, 0.3]),
        (cmd, cmd, _cmd(w, a0=HIT["a0"], a1=[1.8, 1.6]), PRIORITY),
    ]
    cap3 = dataclasses.replace(ACTIVE, max_concurrent=3)  # so that one of case 2's four movers waits
    singles = [_run(w, cap3, *case)[0] for case in cases]
    out = singles[0]
    chex.assert_shape([out.commands], (n, c))
    chex.assert_shape([out.would_intervene, out.suppressed, out.waiting, out.moving_in_zone], (n,))
    chex.assert_shape([out.cap, out.risk, out.predicted_braid_length], ())
    chex.assert_shape(out.predicted_clearance, (n, n))
    chex.assert_shape(out.reasons, (n, len(REASONS)))
    chex.assert_type([out.commands, out.risk, out.predicted_clearance], jnp.float32)
    chex.assert_type([out.would_intervene, out.suppressed, out.waiting, out.reasons], bool)
    chex.assert_type([out.cap, out.predicted_braid_length], jnp.int32)

    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    settled = [w.settle(w.mx, s) for s, *_ in cases]
    data, feats = stack([s[0] for s in settled]), stack([s[1] for s in settled])
    prev, cmds = stack([p for _, p, _, _ in cases]), stack([x for _, _, x, _ in cases])
    prio = jnp.asarray([p for *_, p in cases], jnp.float32)
    words = stack([empty_word(16)] * len(cases))
    batched = jax.device_get(w.filt(cap3, True)(data, cmds, prev, prio, w.radius, words, feats))
    for k, single in enumerate(singles):
        row = jax.tree.map(lambda b, k=k: b[k], batched)
        jax.tree.map(lambda b, s: np.testing.assert_allclose(b, s, atol=1e-5), row, single)
    assert [s.suppressed.any() for s in singles] == [True, False, False, False]
    assert singles[2].waiting.sum() == 1
