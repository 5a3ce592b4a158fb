"""Tests for croa_jax.sampling: target samples (eq. 6), disc (eq. 4) and exact occlusion, C_occ (SPEC §3)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
import shapely

from croa_jax import geometry, sampling, scenarios
from croa_jax.types import Box


# ----------------------------------------------------------------------------- independent references


def _np_disc_occluded(p, z, centers, radii):
    """Direct NumPy eq. 4 (sin θ ≤ sin β, via the cross product) + between-ness.

    p, z: (N, 2); centers: (N, K, 2) or (K, 2); radii: (K,). Returns (occluded (N,), margin (N, K)).
    """
    oz = centers - z[:, None, :]
    pz = (p - z)[:, None, :]
    n_oz = np.linalg.norm(oz, axis=-1)
    n_pz = np.linalg.norm(pz, axis=-1)
    cross = np.abs(oz[..., 0] * pz[..., 1] - oz[..., 1] * pz[..., 0])
    sin_theta = cross / (n_oz * n_pz)  # dist / ||p - z||  with dist = |cross| / ||o - z||
    sin_beta = radii / n_oz
    between = (np.sum(oz * pz, axis=-1) > 0) & (n_oz < n_pz)
    occ = (sin_theta <= sin_beta) & between
    return occ.any(axis=-1), sin_beta - sin_theta


def _np_corners(center, lw, yaw):
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lx = np.array([1, -1, -1, 1]) * 0.5 * lw[..., 0:1]
    ly = np.array([1, 1, -1, -1]) * 0.5 * lw[..., 1:2]
    return np.stack([center[..., 0:1] + c * lx - s * ly, center[..., 1:2] + s * lx + c * ly], axis=-1)


def _shapely_occluded(p, z, centers, lw, yaw):
    """p, z: (N, 2); boxes (K, ...) shared. Returns (N,) bool: any box meets segment p→z."""
    lines = shapely.linestrings(np.stack([p, z], axis=1))
    polys = shapely.polygons(_np_corners(centers, lw, yaw))
    return np.any(shapely.intersects(lines[:, None], polys[None, :]), axis=1)


# ----------------------------------------------------------------------------- sampling


def test_sample_target_moments_and_weights(x64):
    mean = jnp.array([3.0, -1.0])
    cov = jnp.array([[2.0, 0.6], [0.6, 0.5]])
    M = 40000
    f = jax.jit(sampling.sample_target, static_argnums=(3, 4))
    s, w = f(jax.random.PRNGKey(0), mean, cov, M, "pdf")
    chex.assert_shape(s, (M, 2))
    chex.assert_shape(w, (M,))
    np.testing.assert_allclose(np.mean(s, 0), mean, atol=0.03)
    np.testing.assert_allclose(np.cov(np.asarray(s).T), cov, atol=0.05)
    # Q_i = Ξ(g_i) / Σ_j Ξ(g_j) against scipy's Gaussian pdf
    pdf = scipy.stats.multivariate_normal(np.asarray(mean), np.asarray(cov)).pdf(np.asarray(s))
    np.testing.assert_allclose(np.asarray(w), pdf / pdf.sum(), rtol=1e-9)
    assert float(jnp.sum(w)) == pytest.approx(1.0)
    # eq. 6 re-weights samples of Ξ by Ξ: the weighted moments are those of N(μ, Σ/2)
    s = np.asarray(s)
    ws = np.asarray(w)[:, None] * s
    wmean = ws.sum(0)
    wcov = (np.asarray(w)[:, None, None] * np.einsum("mi,mj->mij", s - wmean, s - wmean)).sum(0)
    np.testing.assert_allclose(wcov, 0.5 * np.asarray(cov), atol=0.04)
    su, wu = f(jax.random.PRNGKey(0), mean, cov, M, "uniform")
    np.testing.assert_allclose(np.asarray(su), np.asarray(s))
    np.testing.assert_allclose(np.asarray(wu), 1.0 / M)


def test_sample_target_singular_psd_and_float32():
    s, w = jax.jit(sampling.sample_target, static_argnums=3)(
        jax.random.PRNGKey(1), jnp.array([1.0, 2.0]), jnp.array([[1.0, 1.0], [1.0, 1.0]]), 500
    )
    chex.assert_shape(s, (500, 2))
    chex.assert_shape(w, (500,))
    assert s.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(w))) and float(jnp.sum(w)) == pytest.approx(1.0, abs=1e-5)
    # all samples lie on the line y - x = 1 (the support of the singular Gaussian)
    np.testing.assert_allclose(np.asarray(s[:, 1] - s[:, 0]), 1.0, atol=1e-4)


@pytest.mark.parametrize(
    "mean, cov, m, weighting",
    [
        ([0.0, 0.0], [[1.0, 0.0], [0.0, -0.1]], 10, "pdf"),  # not PSD
        ([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]], 10, "pdf"),  # symmetric, indefinite
        ([0.0, 0.0], [[1.0, 0.3], [0.0, 1.0]], 10, "pdf"),  # not symmetric
        ([0.0, 0.0], [[0.0, 0.0], [0.0, 0.0]], 10, "pdf"),  # zero
        ([0.0, 0.0], [[np.nan, 0.0], [0.0, 1.0]], 10, "pdf"),
        ([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], 0, "pdf"),  # M ≤ 0
        ([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], -5, "pdf"),
        ([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], 2.5, "pdf"),
        ([0.0, 0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], 10, "pdf"),  # wrong shapes
        ([0.0, 0.0], np.eye(3), 10, "pdf"),
        ([0.0, 0.0], [1.0, 1.0], 10, "pdf"),
        ([np.nan, 0.0], np.eye(2), 10, "pdf"),
        ([0.0, 0.0], np.eye(2), 10, "importance"),
    ],
)
def test_sample_target_bad_input(mean, cov, m, weighting):
    with pytest.raises(ValueError):
        sampling.sample_target(jax.random.PRNGKey(0), jnp.asarray(mean), jnp.asarray(cov), m, weighting)


# ----------------------------------------------------------------------------- exact test vs shapely


def test_exact_matches_shapely_on_random_triples(x64):
    rng = np.random.default_rng(0)
    N = 12000
    centers = rng.uniform(-4, 4, (N, 2))
    lw = np.stack([rng.uniform(0.5, 6.0, N), rng.uniform(0.3, 3.0, N)], axis=-1)
    yaw = rng.uniform(-np.pi, np.pi, N)
    p = rng.uniform(-9, 9, (N, 2))
    z = rng.uniform(-9, 9, (N, 2))
    # a share of segments that start or end inside the box, or are axis-aligned in the box frame
    z[:500] = centers[:500] + rng.uniform(-0.2, 0.2, (500, 2))
    boxes = Box(
        center=jnp.asarray(np.concatenate([centers, np.ones((N, 1))], -1))[:, None],
        size=jnp.asarray(np.concatenate([lw, np.ones((N, 1))], -1))[:, None],
        yaw=jnp.asarray(yaw)[:, None],
    )  # N triples, each with K = 1 box
    f = jax.jit(jax.vmap(sampling.occluded_exact))
    got = np.asarray(f(jnp.asarray(p), jnp.asarray(z), boxes))
    chex.assert_shape(got, (N,))
    lines = shapely.linestrings(np.stack([p, z], axis=1))
    polys = shapely.polygons(_np_corners(centers, lw, yaw))
    ref = shapely.intersects(lines, polys)
    assert 0.2 < ref.mean() < 0.8
    mismatch = np.flatnonzero(got != ref)
    # any disagreement must be a numerical tie: the segment grazes the box boundary
    d = shapely.distance(lines[mismatch], shapely.boundary(polys[mismatch]))
    assert np.all(d < 1e-9), f"{len(mismatch)} mismatches, distances {d[:5]}"
    assert len(mismatch) <= 2


def test_exact_many_boxes_matches_shapely():
    sc = scenarios.multilane_nominal()
    rng = np.random.default_rng(1)
    N = 4000
    p = np.stack([rng.uniform(-2, 55, N), rng.uniform(-5, 8.5, N)], -1)
    z = np.stack([rng.uniform(44, 56, N), rng.uniform(-3, 3, N)], -1)
    f = jax.jit(jax.vmap(lambda p, z: sampling.occluded_exact(p, z, sc.obstacles)))
    got = np.asarray(f(jnp.asarray(p, jnp.float32), jnp.asarray(z, jnp.float32)))
    chex.assert_shape(got, (N,))
    obs = sc.obstacles
    ref = _shapely_occluded(p, z, np.asarray(obs.center[:, :2]), np.asarray(obs.size[:, :2]), np.asarray(obs.yaw))
    assert 0.2 < ref.mean() < 0.9
    assert np.mean(got == ref) > 0.999  # float32: only boundary grazers may differ


# ----------------------------------------------------------------------------- disc test


def _random_disc_scene(rng, N, K=6):
    centers = rng.uniform(-10, 10, (K, 2))
    radii = rng.uniform(0.5, 3.0, K)
    p = rng.uniform(-15, 15, (N, 2))
    z = rng.uniform(-15, 15, (N, 2))
    return p, z, centers, radii


@pytest.fixture(scope="module")
def disc_fn():
    return jax.jit(jax.vmap(sampling.occluded_disc, in_axes=(0, 0, None, None)))


def test_disc_matches_numpy_eq4(x64, disc_fn):
    rng = np.random.default_rng(2)
    N = 10000
    p, z, centers, radii = _random_disc_scene(rng, N)
    got = np.asarray(disc_fn(jnp.asarray(p), jnp.asarray(z), jnp.asarray(centers), jnp.asarray(radii)))
    chex.assert_shape(got, (N,))
    ref, margin = _np_disc_occluded(p, z, centers[None], radii)
    assert 0.1 < ref.mean() < 0.9
    near_tie = np.any(np.abs(margin) < 1e-9, axis=-1)
    assert near_tie.sum() < 5
    np.testing.assert_array_equal(got[~near_tie], ref[~near_tie])


def test_disc_between_ness_and_single_cases(x64):
    c = jnp.array([[5.0, 0.0]])
    r = jnp.array([1.0])
    f = jax.jit(sampling.occluded_disc)
    out = f(jnp.array([10.0, 0.0]), jnp.array([0.0, 0.0]), c, r)
    chex.assert_shape(out, ())
    assert bool(out)  # obstacle between
    assert not bool(f(jnp.array([-10.0, 0.0]), jnp.array([0.0, 0.0]), c, r))  # behind the target
    assert not bool(f(jnp.array([3.0, 0.0]), jnp.array([0.0, 0.0]), c, r))  # robot before the obstacle
    assert not bool(f(jnp.array([10.0, 0.0]), jnp.array([5.0, 0.0]), c, r))  # z at the centre
    # vertical line z → o (z_x = o_x): no division by z_x - o_x
    assert bool(f(jnp.array([5.0, 10.0]), jnp.array([5.0, -4.0]), c, r))
    assert not bool(f(jnp.array([9.0, 10.0]), jnp.array([5.0, -4.0]), c, r))  # sin θ = 0.275 > sin β = 0.25


def test_disc_invariant_to_rigid_motion(x64, disc_fn):
    rng = np.random.default_rng(3)
    N = 10000
    p, z, centers, radii = _random_disc_scene(rng, N)
    base = np.asarray(disc_fn(jnp.asarray(p), jnp.asarray(z), jnp.asarray(centers), jnp.asarray(radii)))
    _, margin = _np_disc_occluded(p, z, centers[None], radii)
    near_tie = np.any(np.abs(margin) < 1e-9, axis=-1)
    for angle, shift in ((0.7, (3.0, -2.0)), (np.pi / 2, (0.0, 0.0)), (-2.9, (100.0, 40.0))):
        R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        tf = lambda x: x @ R.T + np.asarray(shift)
        moved = np.asarray(disc_fn(jnp.asarray(tf(p)), jnp.asarray(tf(z)), jnp.asarray(tf(centers)), jnp.asarray(radii)))
        np.testing.assert_array_equal(moved[~near_tie], base[~near_tie])
    assert 0.1 < base.mean() < 0.9


# ----------------------------------------------------------------------------- occlusion probability


P_TEST = np.array([[20.0, 5.0], [33.0, -3.0], [36.0, -3.0], [0.0, 0.0]])
M_MAX = 8192
NKEYS = 16
M_LIST = (64, 512, 8192)


def _brute_force(sc, cov, model, n=200000, seed=11):
    """Unweighted Monte Carlo with NumPy samples and independent occlusion code."""
    rng = np.random.default_rng(seed)
    g = rng.multivariate_normal(np.asarray(sc.target_mean, float), cov, size=n)
    obs = sc.obstacles
    out = []
    for p in P_TEST:
        pp = np.broadcast_to(p, g.shape)
        if model == "exact":
            occ = _shapely_occluded(pp, g, np.asarray(obs.center[:, :2], float), np.asarray(obs.size[:, :2], float), np.asarray(obs.yaw, float))
        else:
            radii = 0.5 * np.linalg.norm(np.asarray(obs.size[:, :2], float), axis=-1)
            occ, _ = _np_disc_occluded(pp, g, np.asarray(obs.center[:, :2], float)[None], radii)
        out.append(occ.mean())
    return np.array(out)


@pytest.fixture(scope="module")
def prob_fn():
    sc = scenarios.multilane_nominal()

    def run(keys, weighting, model):
        def one_key(key):
            s, w = sampling.sample_target(key, sc.target_mean, sc.target_cov, M_MAX, weighting)
            idx = jnp.arange(M_MAX)

            def one_m(m):
                wm = jnp.where(idx < m, w, 0.0)  # the first m samples, weights renormalised inside
                return jax.vmap(lambda p: sampling.occlusion_probability(p, s, wm, sc.obstacles, model=model))(jnp.asarray(P_TEST, s.dtype))

            return jnp.stack([one_m(m) for m in M_LIST])

        return jax.vmap(one_key)(keys)

    return sc, jax.jit(run, static_argnums=(1, 2))


@pytest.mark.timeout(300)
@pytest.mark.parametrize("model", ["exact", "disc"])
@pytest.mark.parametrize("weighting", ["uniform", "pdf"])
def test_occlusion_probability_converges_to_brute_force(prob_fn, model, weighting):
    sc, run = prob_fn
    keys = jax.random.split(jax.random.PRNGKey(4), NKEYS)
    est = np.asarray(run(keys, weighting, model))  # (NKEYS, len(M_LIST), P)
    chex.assert_shape(est, (NKEYS, len(M_LIST), len(P_TEST)))
    cov = np.asarray(sc.target_cov, float)
    # uniform weights estimate P under N(μ, Σ); the paper's eq. 6 weights estimate it under N(μ, Σ/2)
    ref = _brute_force(sc, cov if weighting == "uniform" else 0.5 * cov, model)
    rmse = np.sqrt(np.mean((est - ref[None, None]) ** 2, axis=(0, 2)))
    assert np.all(np.diff(rmse) < 0), rmse
    assert rmse[-1] < 0.01, rmse
    assert rmse[0] > 2 * rmse[-1]
    if model == "exact":
        assert np.any((ref > 0.2) & (ref < 0.8))  # the test points are not all trivially 0 or 1


def test_occlusion_probability_eq6_differs_from_plain_mc(prob_fn):
    """The two weightings converge to different numbers where the prior straddles an edge."""
    sc, run = prob_fn
    keys = jax.random.split(jax.random.PRNGKey(5), NKEYS)
    est_u = np.asarray(run(keys, "uniform", "exact"))[:, -1].mean(0)
    est_p = np.asarray(run(keys, "pdf", "exact"))[:, -1].mean(0)
    assert np.max(np.abs(est_u - est_p)) > 0.05


def test_occlusion_probability_disc_radii_and_shapes():
    sc = scenarios.multilane_nominal()
    s, w = sampling.sample_target(jax.random.PRNGKey(0), sc.target_mean, sc.target_cov, 256)
    p = jnp.array([20.0, 5.0])
    radii = jax.vmap(geometry.disc_radius)(sc.obstacles)

    @jax.jit
    def all_models(p, s, w, r):
        return (
            sampling.occlusion_probability(p, s, w, sc.obstacles, "disc"),
            sampling.occlusion_probability(p, s, w, sc.obstacles, "disc", r),
            sampling.occlusion_probability(p, s, w, sc.obstacles, "disc", jnp.full((6,), 0.5)),
            sampling.occlusion_probability(p, s, w, sc.obstacles, "exact"),
            jax.vmap(lambda z: sampling.occluded_disc(p, z, sc.obstacles.center[:, :2], r))(s),
        )

    default, given, small, exact, occ = all_models(p, s, w, radii)
    for x in (default, given, small, exact):
        chex.assert_shape(x, ())
    chex.assert_shape(occ, (256,))
    np.testing.assert_allclose(float(given), float(default))
    np.testing.assert_allclose(float(default), float(jnp.sum(w * occ)), rtol=1e-5)
    assert float(small) < float(default)
    assert 0.0 <= float(exact) <= float(default) + 1e-6  # the enclosing disc hides at least what the box hides


def test_obstacle_radii():
    sc = scenarios.multilane_nominal()
    f = jax.jit(sampling.obstacle_radii, static_argnums=1)
    enc, area, ins = (np.asarray(f(sc.obstacles, k)) for k in ("enclosing", "area", "inscribed"))
    for r in (enc, area, ins):
        chex.assert_shape(r, (6,))
    np.testing.assert_allclose(enc, 0.5 * np.hypot(5.1, 2.0), rtol=1e-6)
    np.testing.assert_allclose(np.pi * area**2, 5.1 * 2.0, rtol=1e-6)
    np.testing.assert_allclose(ins, 1.0, rtol=1e-6)
    with pytest.raises(ValueError):
        sampling.obstacle_radii(sc.obstacles, "huge")
    # the enclosing discs of the two close obstacles overlap (the disc model closes the gap),
    # the inscribed ones leave it open
    gap = float(jnp.linalg.norm(sc.obstacles.center[0, :2] - sc.obstacles.center[1, :2]))
    assert enc[0] + enc[1] > gap > ins[0] + ins[1]


# ----------------------------------------------------------------------------- smooth relaxation


def test_smooth_converges_to_hard_and_is_differentiable(x64):
    rng = np.random.default_rng(6)
    N = 4000
    p, z, centers, radii = _random_disc_scene(rng, N)
    hard, margin = _np_disc_occluded(p, z, centers[None], radii)
    soft = jax.jit(jax.vmap(sampling.occluded_disc_smooth, in_axes=(0, 0, None, None, None)))
    errs = []
    for T in (1.0, 0.1, 0.01, 1e-3, 1e-5):
        out = soft(jnp.asarray(p), jnp.asarray(z), jnp.asarray(centers), jnp.asarray(radii), T)
        chex.assert_shape(out, (N,))
        out = np.asarray(out)
        assert np.all((out >= 0) & (out <= 1))
        errs.append(np.mean(np.abs(out - hard)))
    assert np.all(np.diff(errs) < 0), errs
    assert errs[-1] < 1e-3

    # C_occ: smooth → hard disc model on the nominal scene
    sc = scenarios.multilane_nominal()
    s, w = sampling.sample_target(jax.random.PRNGKey(2), sc.target_mean, sc.target_cov, 1000)
    c, r = sc.obstacles.center[:, :2], jax.vmap(geometry.disc_radius)(sc.obstacles)
    p0 = jnp.array([33.0, -3.0])
    hard_c = float(jax.jit(lambda p: sampling.occlusion_probability(p, s, w, sc.obstacles, "disc"))(p0))
    smooth = jax.jit(lambda p, r, T: sampling.occlusion_probability_smooth(p, s, w, c, r, T))
    vals = [float(smooth(p0, r, T)) for T in (0.3, 0.03, 1e-4)]
    chex.assert_shape(smooth(p0, r, 0.1), ())
    assert abs(vals[-1] - hard_c) < 1e-3 and abs(vals[-1] - hard_c) <= abs(vals[0] - hard_c)
    # gradient in p: finite, non-zero, and matches central finite differences
    small_r = 0.5 * r
    g_fn = jax.jit(jax.grad(smooth))
    p1 = jnp.array([30.0, 2.0])
    g = g_fn(p1, small_r, 0.5)
    chex.assert_shape(g, (2,))
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 1e-4
    h = 1e-5
    fd = [(float(smooth(p1 + h * e, small_r, 0.5)) - float(smooth(p1 - h * e, small_r, 0.5))) / (2 * h) for e in jnp.eye(2)]
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5, atol=1e-8)


# ----------------------------------------------------------------------------- bad input


def _good():
    sc = scenarios.one_obstacle_nominal()
    return jnp.zeros(2), jnp.ones((4, 2)), jnp.full((4,), 0.25), sc.obstacles


@pytest.mark.parametrize(
    "call",
    [
        lambda p, s, w, b: sampling.occlusion_probability(p, s, w, b, model="ball"),
        lambda p, s, w, b: sampling.occlusion_probability(jnp.zeros(3), s, w, b),
        lambda p, s, w, b: sampling.occlusion_probability(p, jnp.ones((4, 3)), w, b),
        lambda p, s, w, b: sampling.occlusion_probability(p, s, jnp.ones(5), b),
        lambda p, s, w, b: sampling.occlusion_probability(p, s, -w, b),
        lambda p, s, w, b: sampling.occlusion_probability(p, s, jnp.zeros(4), b),
        lambda p, s, w, b: sampling.occlusion_probability(p, jnp.ones((0, 2)), jnp.ones(0), b),
        lambda p, s, w, b: sampling.occlusion_probability(p, s, w, b, "disc", jnp.ones(3)),
        lambda p, s, w, b: sampling.occlusion_probability(p, s, w, b, "exact", jnp.ones(1)),
        lambda p, s, w, b: sampling.occlusion_probability(p, s, w, b.replace(size=-b.size)),
        lambda p, s, w, b: sampling.occlusion_probability(p, s, w, b[0]),
        lambda p, s, w, b: sampling.occluded_exact(p, jnp.zeros(3), b),
        lambda p, s, w, b: sampling.occluded_exact(p, p, b.replace(size=b.size.at[0, 1].set(0.0))),
        lambda p, s, w, b: sampling.occluded_disc(p, p, jnp.zeros((3, 2)), jnp.ones(2)),
        lambda p, s, w, b: sampling.occluded_disc(p, p, jnp.zeros((3, 3)), jnp.ones(3)),
        lambda p, s, w, b: sampling.occlusion_probability_smooth(p, s, w, jnp.zeros((1, 2)), jnp.ones(1), 0.0),
        lambda p, s, w, b: sampling.occlusion_probability_smooth(p, s, w, jnp.zeros((1, 2)), jnp.ones(1), -1.0),
        lambda p, s, w, b: sampling.occlusion_probability_smooth(p, s, w, jnp.zeros((1, 2)), jnp.ones(2), 0.1),
        lambda p, s, w, b: sampling.occlusion_probability_smooth(p, s, w[:2], jnp.zeros((1, 2)), jnp.ones(1), 0.1),
    ],
)
def test_bad_input_raises(call):
    with pytest.raises(ValueError):
        call(*_good())


def test_validation_skipped_under_jit():
    """Traced inputs are not inspected: the functions still trace and run under jit."""
    p, s, w, b = _good()
    out = jax.jit(lambda p, s, w, b: sampling.occlusion_probability(p, s, w, b, "exact"))(p, s, w, b)
    chex.assert_shape(out, ())
    s2, w2 = jax.jit(lambda k, m, c: sampling.sample_target(k, m, c, 8))(jax.random.PRNGKey(0), jnp.zeros(2), jnp.eye(2))
    chex.assert_shape(s2, (8, 2))
    chex.assert_shape(w2, (8,))
