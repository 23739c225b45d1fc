"""``envs.physics.step``: the solver's iterations unrolled compute what ``mjx.step`` computes."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from tamarl_jax.envs import physics, scene

BATCH, STEPS = 8, 40


def _rollout(mx, idx, cmd, solver_loop):
    """Final data and, per step, the deepest contact of the batch, under ``physics.step``."""

    def run(c):
        ctrl = jax.vmap(lambda ci: scene.section_commands_to_ctrl(ci, idx))(c)
        d0 = jax.vmap(lambda u: mjx.make_data(mx).replace(ctrl=u))(ctrl)

        def body(d, _):
            d = jax.vmap(physics.step, in_axes=(None, 0, None))(mx, d, solver_loop)
            return d, d._impl.contact.dist.min()

        return jax.lax.scan(body, d0, None, length=STEPS)

    return jax.device_get(jax.jit(run)(jnp.asarray(cmd)))


@pytest.fixture(scope="module")
def contact_model():
    # ``tiny``'s two 4-link arms with their contacts against the casing switched on: under random
    # commands they press on it in most steps (31 of these 40), so the solver has work to do. On the
    # 2-core VM (2026-12-24, jax 0.10.2) the three rollouts took 47 s alone, and the test 84 s in a full
    # suite run against 107 s with ``simple``'s 8-link arms; the solver code under test does not depend
    # on the arm count.
    cfg = scene.make_scene_config("tiny", arm_obstacle_contacts=True)
    m, idx = scene.build_model(cfg)
    return cfg, mjx.put_model(m), idx


def test_unrolled_solver_equals_mjx_step_while_arms_press_on_the_casing(contact_model):
    cfg, mx, idx = contact_model
    assert cfg.iterations == 3  # the CG iterations this test stands for (the scene's default is "exact")
    rng = np.random.default_rng(3)
    cmd = (rng.uniform(-1, 1, (BATCH,) + idx.command_limit.shape) * idx.command_limit).astype(np.float32)
    d_while, depth_while = _rollout(mx, idx, cmd, "while")
    assert (depth_while < 0).sum() >= STEPS // 4  # contacts are active: the solver has work to do
    # the same computation, up to float rounding: XLA fuses the unrolled loops differently. With the
    # suite's older CPU loop emitters (tests/conftest.py), measured after the 40 steps (2026-12-25):
    # 10 of 128 joint positions apart for each, at most 1.5e-7 rad ("unrolled") and 4.2e-7 rad
    # ("unrolled_all"), joint velocities at most 3.0e-6 and 3.9e-6 rad/s, the deepest contact at most
    # 2.5e-7 m. (With XLA's default fusion emitters "unrolled" was bit-identical and "unrolled_all" at
    # most 1.3e-7 rad apart.) One CG iteration fewer (2 instead of 3, both under the while loop) moves
    # the joint positions by up to 5.7e-4 rad, the velocities by 1.1e-2 rad/s and the deepest contact
    # by 5.8e-3 m: far outside these tolerances. On a GPU both differ by rounding;
    # benchmarks/solver_loop_probe.py measures how far that carries.
    for loop, atol in (("unrolled", 1e-6), ("unrolled_all", 1e-6)):
        d_unrolled, depth_unrolled = _rollout(mx, idx, cmd, loop)
        np.testing.assert_allclose(d_unrolled.qpos, d_while.qpos, rtol=0, atol=atol, err_msg=loop)
        np.testing.assert_allclose(d_unrolled.qvel, d_while.qvel, rtol=0, atol=100 * atol, err_msg=loop)
        np.testing.assert_allclose(depth_unrolled, depth_while, rtol=0, atol=atol, err_msg=loop)


def test_unrolled_loop_matches_lax_while_loop_on_a_counting_loop():
    cond = lambda x: (x[0] < x[1]) & (x[2] < 3)  # noqa: E731  (stops early for small targets)
    body = lambda x: (x[0] + 2.0, x[1], x[2] + 1)  # noqa: E731
    for target in (0.0, 1.0, 3.0, 10.0):
        init = (jnp.float32(0.0), jnp.float32(target), jnp.int32(0))
        want = jax.lax.while_loop(cond, body, init)
        got = physics.unrolled_while_loop(3)(cond, body, init)
        assert [float(v) for v in got] == [float(v) for v in want]


def test_unrolled_scan_matches_mjx_while_loop_scan():
    from mujoco.mjx._src.solver import _while_loop_scan

    cond = lambda x: x[0] < x[1]  # noqa: E731
    body = lambda x: (x[0] + 1.5, x[1])  # noqa: E731
    for target in (-1.0, 0.0, 2.0, 4.0, 100.0):
        init = (jnp.float32(0.0), jnp.float32(target))
        want = _while_loop_scan(cond, body, init, 4)
        got = physics.unrolled_while_loop_scan(cond, body, init, 4)
        assert [float(v) for v in got] == [float(v) for v in want], target


def test_a_solver_that_no_longer_loops_is_an_error_not_a_silent_fallback(contact_model, monkeypatch):
    _, mx, _ = contact_model
    monkeypatch.setattr(
        physics, "_unrolled_solver", lambda n, calls, line_search=False: contextlib.nullcontext()
    )
    d = mjx.make_data(mx)
    with pytest.raises(RuntimeError, match="did not call jax.lax.while_loop while"):
        jax.eval_shape(lambda dd: physics.step(mx, dd, "unrolled"), d)
    with pytest.raises(RuntimeError, match="did not call jax.lax.while_loop or _while_loop_scan"):
        jax.eval_shape(lambda dd: physics.step(mx, dd, "unrolled_all"), d)
    jax.eval_shape(lambda dd: physics.step(mx, dd, "while"), d)  # stock mjx.step is unaffected


def test_unknown_solver_loop_is_rejected(contact_model):
    _, mx, _ = contact_model
    with pytest.raises(ValueError, match="solver_loop must be one of"):
        physics.step(mx, mjx.make_data(mx), "scan")
    with pytest.raises(ValueError, match="must be 'unrolled', 'unrolled_all', 'while' or 'exact'"):
        scene.make_scene_config("simple", solver_loop="fast")
    with pytest.raises(ValueError, match="mass_ops must be one of"):
        physics.step(mx, mjx.make_data(mx), "unrolled", "scatter")
    with pytest.raises(ValueError, match="mass_ops must be one of"):
        scene.make_scene_config("simple", mass_ops="dense")
    with pytest.raises(ValueError, match="scatters must be one of"):
        physics.step(mx, mjx.make_data(mx), "exact", "mjx", "scatter")
    with pytest.raises(ValueError, match="scatters must be one of"):
        scene.make_scene_config("simple", scatters="unrolled")
    with pytest.raises(ValueError, match="tree_scans must be one of"):
        physics.step(mx, mjx.make_data(mx), "exact", "mjx", "mjx", "fenced")
    with pytest.raises(ValueError, match="tree_scans must be one of"):
        scene.make_scene_config("simple", tree_scans="auto")  # no platform choice until it is measured
    with pytest.raises(ValueError, match="point_jacobians must be one of"):
        physics.step(mx, mjx.make_data(mx), "exact", "mjx", "mjx", "mjx", "direct")
    with pytest.raises(ValueError, match="point_jacobians must be one of"):
        scene.make_scene_config("simple", point_jacobians="scan")
    assert scene.make_scene_config("simple").point_jacobians == "table"  # the default (faster on CPU and GPU)


def test_gathered_scatters_are_installed_only_while_inside_and_auto_is_not_an_option():
    assert physics.resolve_scatters("gather") == "gather" and physics.resolve_scatters("mjx") == "mjx"
    with pytest.raises(ValueError, match="scatters must be one of"):
        physics.resolve_scatters("auto")  # measured slower on an H200 and on a CPU: no platform choice
    with pytest.raises(ValueError, match="scatters must be one of"):
        scene.make_scene_config("simple", scatters="auto")
    from mujoco.mjx._src import scan

    stock = scan.jax.ops.segment_sum
    with physics._scatters("gather", []):
        assert scan.jax.ops.segment_sum is not stock
    assert scan.jax.ops.segment_sum is stock  # put back


def test_auto_mass_ops_are_unrolled_on_a_gpu_only():
    assert physics.resolve_mass_ops("auto", "gpu") == "unrolled_barrier"
    assert physics.resolve_mass_ops("auto", "cpu") == "mjx"
    assert physics.resolve_mass_ops("unrolled", "cpu") == "unrolled"
    on_gpu = jax.default_backend() == "gpu"
    assert physics.resolve_mass_ops("auto") == ("unrolled_barrier" if on_gpu else "mjx")
    from mujoco.mjx._src import smooth

    stock = smooth.factor_m
    with physics._mass_ops("unrolled", []):
        assert smooth.factor_m is not stock
    assert smooth.factor_m is stock  # put back
    with physics._mass_ops("auto", []):
        assert (smooth.factor_m is stock) == (jax.default_backend() != "gpu")
