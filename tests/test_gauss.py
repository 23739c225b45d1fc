"""Gauss linking, writhe and clearance against independent float64 references and analytic cases.

References written here use other methods than the library: dense Gauss-Legendre quadrature of
the Gauss double integral, the directional average of signed projection crossings (writhe as the
mean crossing number), and closed-form candidates for segment distances.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tamarl_jax.topology import (
    gauss_linking,
    pairwise_linking,
    topology_features,
    topology_features_xla,
    writhe,
)

# ----------------------------------------------------------------------------- references (float64)

_GL_X, _GL_W = np.polynomial.legendre.leggauss(64)
_GL_X, _GL_W = (_GL_X + 1.0) / 2.0, _GL_W / 2.0


def quad_segment_pair(p1, p2, p3, p4):
    """Gauss integrand integrated over two segments by 64x64-point Gauss-Legendre quadrature."""
    r1 = p1 + _GL_X[:, None] * (p2 - p1)
    r2 = p3 + _GL_X[:, None] * (p4 - p3)
    d = r1[:, None, :] - r2[None, :, :]
    val = (d @ np.cross(p2 - p1, p4 - p3)) / np.linalg.norm(d, axis=-1) ** 3
    return _GL_W @ val @ _GL_W / (4.0 * np.pi)


def quad_linking(a, b):
    return sum(
        quad_segment_pair(a[k], a[k + 1], b[l], b[l + 1])
        for k in range(len(a) - 1)
        for l in range(len(b) - 1)
    )


def quad_writhe(c):
    n = len(c) - 1
    return 2.0 * sum(
        quad_segment_pair(c[k], c[k + 1], c[l], c[l + 1]) for k in range(n) for l in range(k + 2, n)
    )


def crossing_writhe(c, n_dirs=6000):
    """Writhe of a closed polygon as the average signed crossing number over projection directions
    (a quasi-uniform Fibonacci sphere), counting exact 2D crossings of non-adjacent segments."""
    i = np.arange(n_dirs) + 0.5
    z = 1.0 - 2.0 * i / n_dirs
    phi = np.pi * (1.0 + 5**0.5) * i
    dirs = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], -1)
    c = np.concatenate([c, c[:1]])
    p, q = c[:-1], c[1:]
    n = len(p)
    k, l = np.triu_indices(n, 2)
    keep = ~((k == 0) & (l == n - 1))
    k, l = k[keep], l[keep]
    total = 0.0
    for v in dirs:
        e1 = np.cross(v, [1.0, 0, 0] if abs(v[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(v, e1)
        basis = np.stack([e1, e2], -1)
        P, Q = p @ basis, q @ basis
        d1, d2, r = Q[k] - P[k], Q[l] - P[l], P[l] - P[k]
        den = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
        ok = np.abs(den) > 1e-15
        den = np.where(ok, den, 1.0)
        s = (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / den
        t = (r[:, 0] * d1[:, 1] - r[:, 1] * d1[:, 0]) / den
        hit = ok & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
        depth_k = (p[k] + s[:, None] * (q[k] - p[k])) @ v
        depth_l = (p[l] + t[:, None] * (q[l] - p[l])) @ v
        tang = np.cross(q[k] - p[k], q[l] - p[l]) @ v
        over = np.where(depth_k > depth_l, 1.0, -1.0)  # k is nearer the viewer at +v
        total += np.sum(np.where(hit, np.sign(tang) * over, 0.0))
    # Each unordered crossing is one signed crossing of the diagram.
    return total / n_dirs


def point_segment_distance(x, p, q):
    d = q - p
    t = np.clip((x - p) @ d / max(d @ d, 1e-300), 0.0, 1.0)
    return np.linalg.norm(x - (p + t * d))


def segment_distance(p1, q1, p2, q2):
    """Min over the four endpoint-to-segment distances and the interior line-line critical point."""
    cands = [
        point_segment_distance(p1, p2, q2),
        point_segment_distance(q1, p2, q2),
        point_segment_distance(p2, p1, q1),
        point_segment_distance(q2, p1, q1),
    ]
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    m = np.array([[d1 @ d1, -d1 @ d2], [-d1 @ d2, d2 @ d2]])
    if abs(np.linalg.det(m)) > 1e-12:
        s, t = np.linalg.solve(m, [-d1 @ r, d2 @ r])
        if 0 <= s <= 1 and 0 <= t <= 1:
            cands.append(np.linalg.norm(p1 + s * d1 - p2 - t * d2))
    return min(cands)


# ----------------------------------------------------------------------------- curves


def smooth_walk(rng, n_vertices, step=0.3, turn=0.6):
    """A random polyline with correlated directions (no hairpins, so quadrature converges)."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    pts = [rng.normal(size=3)]
    for _ in range(n_vertices - 1):
        d = d + turn * rng.normal(size=3)
        d /= np.linalg.norm(d)
        pts.append(pts[-1] + step * d)
    return np.array(pts)


def well_separated_pair(rng, n_a, n_b, min_gap=0.15):
    while True:
        a, b = smooth_walk(rng, n_a), smooth_walk(rng, n_b)
        b = b - b.mean(0) + a.mean(0) + 0.3 * rng.normal(size=3)
        gap = min(
            segment_distance(a[k], a[k + 1], b[l], b[l + 1]) for k in range(n_a - 1) for l in range(n_b - 1)
        )
        if gap > min_gap:
            return a, b


def circle(center, e1, e2, n=96, radius=1.0):
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return center + radius * (np.cos(t)[:, None] * np.asarray(e1) + np.sin(t)[:, None] * np.asarray(e2))


def torus_link_components(n_twists, n_vertices=400, big_r=2.0, small_r=0.8):
    """The two components of the torus link T(2, 2n): each winds once around and n times through."""
    t = np.linspace(0.0, 2.0 * np.pi, n_vertices, endpoint=False)
    comps = []
    for j in range(2):
        ang = n_twists * t + np.pi * j
        comps.append(
            np.stack(
                [
                    (big_r + small_r * np.cos(ang)) * np.cos(t),
                    (big_r + small_r * np.cos(ang)) * np.sin(t),
                    small_r * np.sin(ang),
                ],
                -1,
            )
        )
    return comps


def trefoil(n=240):
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], -1)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# ----------------------------------------------------------------------------- fixtures

jit_link = jax.jit(jax.vmap(gauss_linking))
jit_writhe = jax.jit(jax.vmap(writhe))
link = jax.jit(gauss_linking, static_argnames="closed")
wr = jax.jit(writhe, static_argnames="closed")
features = jax.jit(topology_features_xla)


@pytest.fixture(scope="module")
def random_pairs():
    rng = np.random.default_rng(0)
    pairs = [well_separated_pair(rng, 9, 9) for _ in range(12)]
    a = np.stack([p[0] for p in pairs])
    b = np.stack([p[1] for p in pairs])
    ref = np.array([quad_linking(x, y) for x, y in pairs])
    return a, b, ref


def _rel_err(x, ref, floor=0.05):
    return np.abs(np.asarray(x, np.float64) - ref) / np.maximum(np.abs(ref), floor)


# ----------------------------------------------------------------------------- tests


def test_linking_matches_quadrature_in_float32(random_pairs):
    a, b, ref = random_pairs
    out = jit_link(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    chex.assert_shape(out, (len(ref),))
    chex.assert_type(out, jnp.float32)
    assert np.max(_rel_err(out, ref)) < 1e-4
    assert np.max(np.abs(ref)) > 0.05  # the cases are not trivially unlinked


def test_linking_matches_quadrature_in_float64(random_pairs):
    a, b, ref = random_pairs
    with jax.enable_x64(True):
        out = jax.vmap(gauss_linking)(jnp.asarray(a, jnp.float64), jnp.asarray(b, jnp.float64))
        assert out.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=1e-10)


def test_writhe_matches_quadrature_in_float32():
    rng = np.random.default_rng(1)
    curves = np.stack([smooth_walk(rng, 10, step=0.35, turn=0.9) for _ in range(8)])
    ref = np.array([quad_writhe(c) for c in curves])
    out = jit_writhe(jnp.asarray(curves, jnp.float32))
    assert np.max(_rel_err(out, ref)) < 1e-4


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_hopf_link_is_plus_minus_one(sign):
    a = circle(np.zeros(3), [1, 0, 0], [0, 1, 0])
    b = circle(np.array([1.0, 0, 0]), [1, 0, 0], [0, 0, -sign])  # passes up (sign>0) through a's disc
    lk = link(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), closed=True)
    assert abs(float(lk) - sign) < 1e-5
    # Open chains (the closing segments dropped) give a real number near, but not equal to, +-1.
    lk_open = float(link(a, b))
    assert 0.5 < sign * lk_open < 1.0


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_torus_links_t2_2n(n):
    a, b = torus_link_components(n)
    lk = float(link(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), closed=True))
    assert abs(abs(lk) - n) < 1e-3


def test_planar_curve_has_zero_writhe():
    t = np.linspace(0.0, 6 * np.pi, 80)
    spiral = np.stack([(1 + t) * np.cos(t), (1 + t) * np.sin(t), 0 * t], -1)  # embedded, planar
    assert abs(float(wr(jnp.asarray(spiral, jnp.float32)))) < 1e-6
    # A self-crossing planar curve: crossing segments contribute the midpoint 0 of their jump.
    rng = np.random.default_rng(2)
    c = smooth_walk(rng, 30, turn=1.5)
    c[:, 2] = 0.0
    assert abs(float(wr(jnp.asarray(c, jnp.float32)))) < 1e-6
    assert abs(float(wr(jnp.asarray(c, jnp.float32), closed=True))) < 1e-6


def test_trefoil_writhe_matches_crossing_number_average():
    c = trefoil(120)
    ours = float(wr(jnp.asarray(c, jnp.float32), closed=True))
    ref = crossing_writhe(c, n_dirs=3000)
    # Directional averaging converges like a quasi-Monte Carlo estimate: agreement to ~1e-2.
    assert abs(ours - ref) < 2e-2, (ours, ref)
    assert 3.0 < abs(ours) < 4.0  # the standard trefoil coils about 3.4 times
    ours64 = float(wr(c, closed=True))
    assert abs(ours - ours64) < 1e-4


def test_rigid_motion_and_scale_invariance_and_mirror_flip(random_pairs):
    a, b, _ = random_pairs
    rng = np.random.default_rng(3)
    rot, shift, scale = random_rotation(rng), rng.normal(size=3), 3.7
    move = lambda x: scale * x @ rot.T + shift
    mirror = lambda x: x * np.array([1.0, 1.0, -1.0])
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    base = np.asarray(jit_link(f32(a), f32(b)))
    np.testing.assert_allclose(np.asarray(jit_link(f32(move(a)), f32(move(b)))), base, atol=2e-6)
    np.testing.assert_allclose(np.asarray(jit_link(f32(mirror(a)), f32(mirror(b)))), -base, atol=2e-6)
    wr = np.asarray(jit_writhe(f32(a)))
    np.testing.assert_allclose(np.asarray(jit_writhe(f32(move(a)))), wr, atol=2e-6)
    np.testing.assert_allclose(np.asarray(jit_writhe(f32(mirror(a)))), -wr, atol=2e-6)
    # Swapping the two chains leaves the (symmetric) linking integral unchanged.
    np.testing.assert_allclose(np.asarray(jit_link(f32(b), f32(a))), base, atol=2e-6)


def test_linking_jumps_by_exactly_one_when_segments_pass_through_each_other():
    a = np.array([[-1.0, -0.3, 0.2], [-0.2, 0.1, 0.0], [1.0, 0.0, 0.0], [1.5, 0.8, 0.4]])

    def chain_b(z):
        return np.array([[0.3, -1.0, z + 0.5], [0.4, -0.8, z], [0.4, 1.0, z], [-0.2, 1.3, z - 0.6]])

    eps = 1e-4
    lo = float(link(jnp.asarray(a, jnp.float32), jnp.asarray(chain_b(-eps), jnp.float32)))
    hi = float(link(jnp.asarray(a, jnp.float32), jnp.asarray(chain_b(eps), jnp.float32)))
    assert abs(abs(hi - lo) - 1.0) < 1e-3, (lo, hi)
    # Far from the crossing the integral varies continuously (no jump between 0.2 and 0.3).
    f = lambda z: float(link(a, chain_b(z)))
    assert abs(f(0.3) - f(0.2)) < 0.2


def test_gradients_are_finite_on_random_and_degenerate_input(random_pairs):
    a, b, _ = random_pairs
    a0, b0 = a[0][:6], b[0][:6]
    shared = b0.copy()
    shared[0] = a0[0]  # shared endpoint
    zero_len = a0.copy()
    zero_len[3] = zero_len[2]  # zero-length segment
    coplanar_a = a0 * np.array([1.0, 1.0, 0.0])
    coplanar_b = b0 * np.array([1.0, 1.0, 0.0])
    line = np.linspace([0.0, 0, 0], [1.0, 0, 0], 6)
    overlapping = line + np.array([0.5, 0, 0])  # collinear and overlapping
    cross_a = np.linspace([-1.0, 0, 0], [1.0, 0, 0], 6)
    cross_b = np.linspace([0.0, -1, 0], [0.0, 1, 0], 6)  # segments intersect exactly
    cases = [
        (a0, b0),
        (a0, shared),
        (zero_len, b0),
        (coplanar_a, coplanar_b),
        (line, overlapping),
        (a0, a0),
        (cross_a, cross_b),
        (line, line[::-1]),
        (line * 0.0, b0),
    ]
    xs = jnp.asarray(np.stack([c[0] for c in cases]), jnp.float32)
    ys = jnp.asarray(np.stack([c[1] for c in cases]), jnp.float32)
    vals, (gx, gy) = jax.jit(jax.vmap(jax.value_and_grad(gauss_linking, argnums=(0, 1))))(xs, ys)
    assert np.all(np.isfinite(vals)) and np.all(np.isfinite(gx)) and np.all(np.isfinite(gy))
    wv, gw = jax.jit(jax.vmap(jax.value_and_grad(writhe)))(jnp.concatenate([xs, ys]))
    assert np.all(np.isfinite(wv)) and np.all(np.isfinite(gw))

    def feature_sum(arms):
        f = topology_features(arms)
        return (
            jnp.sum(f.linking)
            + jnp.sum(f.writhe)
            + jnp.sum(jnp.where(jnp.isfinite(f.clearance), f.clearance, 0))
        )

    arms = jnp.stack([xs[4], ys[4], xs[8], xs[6], ys[6]])  # overlapping, collapsed and crossing arms
    assert np.all(np.isfinite(jax.jit(jax.grad(feature_sum))(arms)))


def test_closed_linking_is_integral_for_random_closed_polygons():
    rng = np.random.default_rng(4)
    for _ in range(5):
        a = smooth_walk(rng, 25, turn=1.2)
        b = smooth_walk(rng, 25, turn=1.2) + 0.2 * rng.normal(size=3)
        lk = float(link(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), closed=True))
        assert abs(lk - round(lk)) < 1e-4


def test_pairwise_linking_symmetric_zero_diagonal_and_relabelling():
    rng = np.random.default_rng(5)
    arms = np.stack([smooth_walk(rng, 7) for _ in range(5)])
    m = np.asarray(jax.jit(pairwise_linking)(jnp.asarray(arms, jnp.float32)))
    chex.assert_shape(m, (5, 5))
    np.testing.assert_array_equal(m, m.T)
    np.testing.assert_array_equal(np.diag(m), 0.0)
    assert abs(m[1, 3] - float(link(arms[1], arms[3]))) < 1e-6
    perm = rng.permutation(5)
    mp = np.asarray(pairwise_linking(jnp.asarray(arms[perm], jnp.float32)))
    np.testing.assert_allclose(mp, m[np.ix_(perm, perm)], atol=1e-7)


def test_topology_features_fused_pass_matches_separate_functions_and_distance_reference():
    rng = np.random.default_rng(6)
    arms = np.stack([smooth_walk(rng, 9, step=0.4) for _ in range(4)])
    batch = np.stack([arms, arms[::-1] * 0.9])
    f = jax.jit(topology_features)(jnp.asarray(batch, jnp.float32))
    chex.assert_shape([f.linking, f.writhe, f.clearance], [(2, 4, 4), (2, 4), (2, 4, 4)])
    chex.assert_type([f.linking, f.writhe, f.clearance], jnp.float32)
    np.testing.assert_allclose(f.linking, pairwise_linking(jnp.asarray(batch, jnp.float32)), atol=1e-6)
    np.testing.assert_allclose(f.writhe, jax.vmap(jax.vmap(writhe))(jnp.asarray(batch)), atol=1e-5)
    for e, env in enumerate(batch):
        for i in range(4):
            for j in range(4):
                segs = [(k, l) for k in range(8) for l in range(8) if i != j or l >= k + 2]
                ref = min(
                    segment_distance(env[i][k], env[i][k + 1], env[j][l], env[j][l + 1]) for k, l in segs
                )
                assert abs(float(f.clearance[e, i, j]) - ref) < 1e-5


def test_masks_make_padding_contribute_exactly_zero():
    rng = np.random.default_rng(7)
    long_arm, short_arm = smooth_walk(rng, 9), smooth_walk(rng, 6)
    padded = np.concatenate([short_arm, rng.normal(size=(3, 3)) * 50.0])  # garbage past the tip
    mask = np.arange(8) < 5
    full_mask = np.ones(8, bool)
    other = padded.copy()
    other[6:] = rng.normal(size=(3, 3)) * 1e3  # different garbage: the result must not move at all
    link_fn = jax.jit(lambda b: gauss_linking(long_arm, b, mask_a=full_mask, mask_b=mask))
    writhe_fn = jax.jit(lambda c: writhe(c, mask=mask))
    lk = lambda b: float(link_fn(jnp.asarray(b, jnp.float32)))
    wr = lambda c: float(writhe_fn(jnp.asarray(c, jnp.float32)))
    assert lk(padded) == lk(other)
    assert wr(padded) == wr(other)
    lk_ref = float(link(long_arm, short_arm))
    assert lk(padded) == pytest.approx(lk_ref, rel=1e-5)
    assert wr(padded) == pytest.approx(float(writhe(short_arm)), rel=1e-5, abs=1e-6)
    arms = np.stack([long_arm, padded])
    masks = np.stack([full_mask, mask])
    f = features(jnp.asarray(arms), mask=jnp.asarray(masks))
    assert float(f.linking[0, 1]) == pytest.approx(lk_ref, abs=1e-6)
    ref_clear = min(
        segment_distance(long_arm[k], long_arm[k + 1], short_arm[l], short_arm[l + 1])
        for k in range(8)
        for l in range(5)
    )
    assert float(f.clearance[0, 1]) == pytest.approx(ref_clear, abs=1e-5)


def test_bad_mask_shape_and_closed_with_mask_raise():
    a = np.zeros((5, 3))
    with pytest.raises(ValueError, match="segments"):
        link(a, a, mask_a=np.ones(3, bool))
    with pytest.raises(ValueError, match="open chains"):
        wr(a, closed=True, mask=np.ones(4, bool))


def test_pallas_kernel_matches_xla_pass_through_the_interpreter():
    """The GPU kernel's arithmetic, run by Pallas' CPU interpreter, equals the XLA pass."""
    rng = np.random.default_rng(8)
    arms = np.stack([np.stack([smooth_walk(rng, 7, step=0.4) for _ in range(4)]) for _ in range(3)])
    mask = np.ones((3, 4, 6), bool)
    mask[:, 2, 4:] = False  # a shorter arm, padded
    arms[:, 2, 5:] = 40.0  # garbage past its tip
    ref = features(jnp.asarray(arms, jnp.float32), mask=jnp.asarray(mask))
    out = topology_features(jnp.asarray(arms, jnp.float32), mask=jnp.asarray(mask), impl="interpret")
    for name in ("linking", "writhe", "clearance"):
        np.testing.assert_allclose(getattr(out, name), getattr(ref, name), atol=2e-6, err_msg=name)
    # Arms wound around each other several times: the kernel's running product of quadrilateral
    # factors must count its crossings of the negative real axis to get angles beyond +-pi.
    s = np.linspace(0.0, 1.0, 25)
    wound = []
    for turns in (0.5, 2.0, 3.7, -2.5):
        straight = np.stack([0.05 * np.sin(9 * s), 0 * s, 2 * s], -1)
        phase = 2 * np.pi * turns * s
        wound.append(np.stack([straight, np.stack([0.3 * np.cos(phase), 0.3 * np.sin(phase), 2 * s], -1)]))
    wound = jnp.asarray(np.stack(wound), jnp.float32)
    ref, out = features(wound), topology_features(wound, impl="interpret")
    assert float(jnp.max(jnp.abs(ref.linking))) > 3.0
    for name in ("linking", "writhe", "clearance"):
        np.testing.assert_allclose(getattr(out, name), getattr(ref, name), atol=5e-6, err_msg=name)
    # Degenerate corners the kernel must neutralise by selection (no NaN may get through): a vertex
    # shared by two arms, and an unmasked zero-length segment.
    degenerate = arms[:1].copy()
    degenerate[0, 1, 3] = degenerate[0, 0, 2]
    degenerate[0, 3, 4] = degenerate[0, 3, 3]
    ref = features(jnp.asarray(degenerate, jnp.float32))
    out = topology_features(jnp.asarray(degenerate, jnp.float32), impl="interpret")
    for name in ("linking", "writhe", "clearance"):
        assert np.isfinite(getattr(out, name)).all(), name
        np.testing.assert_allclose(getattr(out, name), getattr(ref, name), atol=2e-6, err_msg=name)
    with pytest.raises(ValueError, match="impl"):
        topology_features(jnp.asarray(arms), impl="cuda")


def test_unrolled_kernel_equals_the_looped_kernel_in_the_interpreter():
    """Unrolling the segment grid (a scheduling choice for Triton) must not change a single value,
    nor may computing one half of the work alone (``only``) change that half."""
    from tamarl_jax.topology.kernel import topology_features_kernel

    rng = np.random.default_rng(9)
    arms = jnp.asarray(np.stack([np.stack([smooth_walk(rng, 6, step=0.4) for _ in range(3)])]), jnp.float32)
    mask = jnp.ones((1, 3, 5), bool).at[:, 1, 3:].set(False)
    ref = topology_features_kernel(arms, mask, interpret=True, block=8)
    for unroll in (True, "inner"):  # 2 is the default (ref); False: the v4 walk below
        out = topology_features_kernel(arms, mask, interpret=True, block=8, unroll=unroll)
        for name in ("linking", "writhe", "clearance"):
            np.testing.assert_allclose(getattr(out, name), getattr(ref, name), atol=1e-6, err_msg=name)
    # The default's cuts (two-step walk, zero corners rejected by their NaN alone) against the walk
    # without them, the product renormalised every second step, and the kernel writing the final
    # features, on the same arms plus exactly degenerate ones: a vertex shared by two arms and a
    # zero-length segment, whose corner vectors are exactly zero.
    degenerate = np.asarray(arms).copy()
    degenerate[0, 1, 3] = degenerate[0, 0, 2]
    degenerate[0, 2, 2] = degenerate[0, 2, 1]
    both = jnp.concatenate([arms, jnp.asarray(degenerate)])
    both_mask = jnp.concatenate([mask, jnp.ones_like(mask)])
    ref2 = topology_features_kernel(both, both_mask, interpret=True, block=8)
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(ref2))
    lean = [
        dict(unroll=False, corner_flags=True),  # kernel v4's walk
        dict(rescale_every=2),
        dict(corner_flags=True),
        dict(direct=True),  # the kernel writes the final [E, ...] features itself
    ]
    for opts in lean:
        out = topology_features_kernel(both, both_mask, interpret=True, block=8, **opts)
        for name in ("linking", "writhe", "clearance"):
            np.testing.assert_allclose(
                getattr(out, name), getattr(ref2, name), atol=1e-6, err_msg=f"{name} {opts}"
            )
    with pytest.raises(ValueError, match="rescale_every"):
        topology_features_kernel(arms, mask, interpret=True, block=8, unroll=False, rescale_every=2)
    # The benchmark's breakdown switch: each half alone gives its own outputs unchanged.
    link = topology_features_kernel(arms, mask, interpret=True, block=8, only="linking")
    clear = topology_features_kernel(arms, mask, interpret=True, block=8, only="clearance")
    for name, part in (("linking", link), ("writhe", link), ("clearance", clear)):
        np.testing.assert_allclose(getattr(part, name), getattr(ref, name), atol=1e-6, err_msg=name)
    # Fused multiply-adds are inline PTX: the interpreter must refuse them rather than run without,
    # and the GPU program must at least trace here (inline PTX takes only same-shape array operands).
    with pytest.raises(ValueError, match="fma"):
        topology_features_kernel(arms, mask, interpret=True, block=8, fma=True)
    with pytest.raises(ValueError, match="approx_div"):
        topology_features_kernel(arms, mask, interpret=True, block=8, approx_div=True)
    with pytest.raises(ValueError, match="approx_rsqrt"):
        topology_features_kernel(arms, mask, interpret=True, block=8, approx_rsqrt=True)
    every_cut = dict(
        fma=True,
        approx_div=True,
        approx_rsqrt=True,
        unroll=2,
        rescale_every=2,
        corner_flags=False,
        direct=True,
    )
    for opts in (dict(fma=True), dict(fma=True, approx_div=True, unroll=2), every_cut):
        jaxpr = jax.make_jaxpr(lambda c, o=opts: topology_features_kernel(c, mask, block=8, **o))(arms)
        assert "elementwise_inline_asm" in str(jaxpr), opts


def _pallas_grids(jaxpr) -> list[tuple]:
    """Grids of every pallas_call in a (nested) jaxpr."""
    grids = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "pallas_call":
            grids.append(tuple(eqn.params["grid_mapping"].grid))
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    grids += _pallas_grids(inner)
    return grids


def test_vmapped_kernel_folds_the_mapped_axes_into_one_launch():
    """vmap over seeds and environments (as the env and the safety layer call it) must give the
    batched pass's numbers from one launch whose grid is still (arm i, arm j, env block): a
    pallas_call's default vmap rule adds a grid axis per mapped element instead, each program
    then filling one of its vector lanes."""
    rng = np.random.default_rng(10)
    arms = jnp.asarray(np.stack([[[smooth_walk(rng, 6, step=0.4) for _ in range(3)] for _ in range(4)]
                                 for _ in range(2)]), jnp.float32)  # fmt: skip
    mask = jnp.ones((3, 5), bool).at[1, 3:].set(False)  # shared by every environment (unbatched)
    per_env = lambda c: topology_features(c, mask, impl="interpret")
    out = jax.vmap(jax.vmap(per_env))(arms)
    ref = features(arms, mask=jnp.broadcast_to(mask, (2, 4, 3, 5)))
    for name in ("linking", "writhe", "clearance"):
        np.testing.assert_allclose(getattr(out, name), getattr(ref, name), atol=2e-6, err_msg=name)
    grids = _pallas_grids(jax.make_jaxpr(jax.vmap(jax.vmap(per_env)))(arms).jaxpr)
    assert grids and all(g == (3, 3, 1) for g in grids), grids  # 8 environments fit one block
