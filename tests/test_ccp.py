"""Tests of the CCP occlusion surrogate (croa_jax.ccp), issue 2 "Must show" items on ccp."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from croa_jax import ccp

N = 4000


def _paper_dist(p, z, o):
    """Eq. 3 written as in the paper (slope form), NumPy."""
    m = (z[..., 1] - o[..., 1]) / (z[..., 0] - o[..., 0])
    return np.abs(-m * (p[..., 0] - o[..., 0]) + p[..., 1] - o[..., 1]) / np.sqrt(m**2 + 1)


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(0)


def test_line_distance_matches_paper_formula(rng, x64):
    p, g, o = (rng.normal(scale=10.0, size=(N, 2)) for _ in range(3))
    got = jax.jit(jax.vmap(ccp.line_dist_sq))(p, g, o)
    chex.assert_shape(got, (N,))
    np.testing.assert_allclose(np.sqrt(np.asarray(got)), _paper_dist(p, g, o), rtol=1e-9, atol=1e-9)
    # Theta = -||o - g||^2 dist^2
    th = jax.jit(jax.vmap(ccp.theta))(p, g, o)
    chex.assert_shape(th, (N,))
    np.testing.assert_allclose(th, -np.sum((o - g) ** 2, -1) * _paper_dist(p, g, o) ** 2, rtol=1e-8, atol=1e-8)


def test_theta_hat_upper_bound_and_touching(rng, x64):
    p, p_star, g, o = (rng.normal(scale=10.0, size=(N, 2)) for _ in range(4))
    th = jax.jit(jax.vmap(ccp.theta))(p, g, o)
    th_hat = jax.jit(jax.vmap(ccp.theta_hat))(p, p_star, g, o)
    chex.assert_shape(th_hat, (N,))
    assert np.all(np.asarray(th_hat) >= np.asarray(th) - 1e-9 * (1 + np.abs(th)))
    # gap is exactly (e x (p - p*))^2
    e = o - g
    gap = (e[:, 0] * (p - p_star)[:, 1] - e[:, 1] * (p - p_star)[:, 0]) ** 2
    np.testing.assert_allclose(np.asarray(th_hat - th), gap, rtol=1e-7, atol=1e-6)
    # touches in value and gradient at p*
    at = jax.jit(jax.vmap(ccp.theta_hat))(p_star, p_star, g, o)
    np.testing.assert_allclose(at, jax.vmap(ccp.theta)(p_star, g, o), rtol=1e-12, atol=1e-9)
    g_hat = jax.vmap(jax.grad(ccp.theta_hat))(p_star, p_star, g, o)
    g_true = jax.vmap(jax.grad(ccp.theta))(p_star, g, o)
    np.testing.assert_allclose(g_hat, g_true, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(jax.vmap(ccp.theta_grad)(p_star, g, o), g_true, rtol=1e-10, atol=1e-9)


def test_phi_convex_random_chords(rng, x64):
    p1, p2, g = (rng.normal(scale=10.0, size=(N, 2)) for _ in range(3))
    xi1, xi2 = rng.uniform(0.05, 20.0, size=(2, N))
    r = rng.uniform(0.5, 3.0, size=N)
    lam = rng.uniform(0, 1, size=N)
    f = jax.jit(jax.vmap(ccp.phi))
    mid = f(lam[:, None] * p1 + (1 - lam[:, None]) * p2, lam * xi1 + (1 - lam) * xi2, g, r)
    chord = lam * f(p1, xi1, g, r) + (1 - lam) * f(p2, xi2, g, r)
    chex.assert_shape(mid, (N,))
    assert np.all(np.asarray(mid) <= np.asarray(chord) * (1 + 1e-10) + 1e-10)
    # Hessian PSD at random points (perspective of a quadratic)
    hess = jax.vmap(jax.hessian(lambda v, gg, rr: ccp.phi(v[:2], v[2], gg, rr)))(
        jnp.concatenate([p1, xi1[:, None]], 1)[:200], g[:200], r[:200]
    )
    eig = np.linalg.eigvalsh(np.asarray(hess))
    assert eig.min() >= -1e-8 * np.abs(eig).max()


def _scene(rng, m=24, k=5):
    p = np.array([0.0, 0.0]) + rng.normal(scale=1.0, size=2)
    samples = np.array([30.0, 1.0]) + rng.normal(scale=1.5, size=(m, 2))
    centers = np.stack([rng.uniform(5, 25, size=k), rng.uniform(-4, 4, size=k)], 1)
    radii = rng.uniform(1.5, 3.0, size=k)
    return p, samples, centers, radii


def test_xi_w_closed_form_matches_brute_force(rng, x64):
    for trial in range(4):
        p, samples, centers, radii = _scene(rng)
        xi, w = jax.jit(ccp.xi_w_update)(p, samples, centers, radii)
        chex.assert_shape((xi, w), (samples.shape[0],))
        # brute force: smallest xi on a fine log grid satisfying Phi + Theta <= 0 for every between k
        grid = np.concatenate([[0.0], np.logspace(-4, 5, 20001)])
        for i, g in enumerate(samples):
            feas = np.ones_like(grid, dtype=bool)
            for o, r in zip(centers, radii):
                between = np.dot(p - g, o - g) > 0 and np.linalg.norm(o - g) < np.linalg.norm(p - g)
                if not between:
                    continue
                lhs_num = r**2 * np.sum((p - g) ** 2)
                theta = -np.sum((o - g) ** 2) * _paper_dist(p, g, o) ** 2
                with np.errstate(divide="ignore"):
                    feas &= np.where(grid > 0, lhs_num / np.where(grid > 0, grid, 1) + theta <= 0, False)
            xi_bf = grid[np.argmax(feas)] if feas.any() else np.inf
            if not np.isfinite(xi_bf):
                continue
            # grid spacing is ~0.1 %
            assert xi[i] == pytest.approx(xi_bf, rel=2e-3, abs=1e-12), (trial, i)
            # w = argmin of w subject to w >= [xi - 1]^+, on a grid
            wg = np.concatenate([[0.0], np.logspace(-5, 7, 400001)])
            w_bf = wg[np.argmax(wg >= max(xi_bf - 1, 0.0))]
            assert w[i] == pytest.approx(w_bf, rel=3e-3, abs=5e-4)


def test_omega_same_support_as_w_and_bounded(rng, x64):
    p, samples, centers, radii = _scene(rng, m=64, k=6)
    xi, w = ccp.xi_w_update(p, samples, centers, radii)
    om = jax.jit(ccp.omega_update)(p, samples, centers, radii)
    chex.assert_shape(om, (64,))
    np.testing.assert_array_equal(np.asarray(om) > 1e-12, np.asarray(w) > 1e-9)
    assert np.all(np.asarray(om) <= np.max(radii**2 / np.min(np.sum((centers[None] - samples[:, None]) ** 2, -1))) + 1e-12)
    assert (np.asarray(w) > 0).any(), "test scene should have occluded samples"


def test_ccp_rows_are_tangent_of_normalised_residual(rng, x64):
    p_star, samples, centers, radii = _scene(rng, m=16, k=4)
    G, h, active = jax.jit(ccp.ccp_rows)(p_star, samples, centers, radii)
    chex.assert_shape(G, (16, 4, 2))
    chex.assert_shape((h, active), (16, 4))
    p = p_star + rng.normal(scale=2.0, size=2)
    for i, g in enumerate(samples):
        for k, (o, r) in enumerate(zip(centers, radii)):
            a = np.sum((o - g) ** 2)
            b_star = np.sum((p_star - g) ** 2)
            phi_lin = r**2 * (b_star + 2 * np.dot(p_star - g, p - p_star))
            th_star = -a * _paper_dist(p_star, g, o) ** 2
            grad_th = -2 * ((o - g)[0] * (p_star - o)[1] - (o - g)[1] * (p_star - o)[0]) * np.array([-(o - g)[1], (o - g)[0]])
            th_hat = th_star + grad_th @ (p - p_star)
            want = (phi_lin + th_hat) / (a * b_star)
            assert G[i, k] @ p - h[i, k] == pytest.approx(want, rel=1e-8, abs=1e-10)
            # at p*: residual equals sin^2(theta) - sin^2(beta)
            sin2t = r**2 / a
            sin2b = _paper_dist(p_star, g, o) ** 2 / b_star
            assert G[i, k] @ p_star - h[i, k] == pytest.approx(sin2t - sin2b, rel=1e-8, abs=1e-10)
            between = np.dot(p_star - g, o - g) > 0 and np.linalg.norm(o - g) < np.linalg.norm(p_star - g)
            assert bool(active[i, k]) == between


def test_reweighted_cost_and_bad_input(x64):
    c = jax.jit(ccp.reweighted_cost, static_argnums=2)(jnp.array([0.5, 0.5]), jnp.array([0.0, 1.0]), 0.1)
    chex.assert_shape(c, (2,))
    np.testing.assert_allclose(c, [5.0, 0.5 / 1.1])
    with pytest.raises(ValueError, match="eps"):
        ccp.reweighted_cost(jnp.ones(2), jnp.zeros(2), 0.0)
    with pytest.raises(ValueError, match="samples"):
        ccp.xi_w_update(jnp.zeros(2), jnp.zeros((3, 3)), jnp.zeros((2, 2)), jnp.ones(2))
    with pytest.raises(ValueError, match="radii"):
        ccp.omega_update(jnp.zeros(2), jnp.zeros((3, 2)), jnp.zeros((2, 2)), jnp.ones(3))
    with pytest.raises(ValueError, match="positive"):
        ccp.ccp_rows(jnp.zeros(2), jnp.zeros((3, 2)), jnp.ones((2, 2)), jnp.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="p must"):
        ccp.ccp_rows(jnp.zeros(3), jnp.zeros((3, 2)), jnp.ones((2, 2)), jnp.ones(2))


def test_shadow_discs_match_exact_box_shadow(rng):
    """Eq. 4 with the per-pair shadow discs equals the exact segment test beyond the disc centre."""
    from croa_jax import geometry
    from croa_jax.types import Box

    K, M, N = 3, 16, 400
    centers = np.stack([rng.uniform(10, 30, K), rng.uniform(-5, 5, K)], 1)
    boxes = Box(
        center=jnp.asarray(np.concatenate([centers, np.ones((K, 1))], 1), jnp.float32),
        size=jnp.asarray(np.stack([rng.uniform(3, 6, K), rng.uniform(1.5, 2.5, K), np.ones(K)], 1), jnp.float32),
        yaw=jnp.asarray(rng.uniform(-0.5, 0.5, K), jnp.float32),
    )
    samples = jnp.asarray(np.array([40.0, 0.0]) + rng.normal(scale=1.5, size=(M, 2)), jnp.float32)
    oc, rad = jax.jit(ccp.shadow_discs)(samples, boxes)
    chex.assert_shape(oc, (M, K, 2))
    chex.assert_shape(rad, (M, K))
    ps = jnp.asarray(np.stack([rng.uniform(-10, 5, N), rng.uniform(-12, 12, N)], 1), jnp.float32)

    def disc_occluded(p, g, o, r):  # eq. 4 with between-ness, one pair
        return ccp.is_between(p, g, o) & (r**2 * jnp.sum((p - g) ** 2) >= ccp._cross(o - g, p - o) ** 2)

    def exact(p, g, box):
        return geometry.segment_intersects_box(p, g, box)

    f_disc = jax.jit(jax.vmap(lambda p: jax.vmap(lambda g, o_row, r_row: jax.vmap(disc_occluded, (None, None, 0, 0))(p, g, o_row, r_row))(samples, oc, rad)))
    f_exact = jax.jit(jax.vmap(lambda p: jax.vmap(lambda g: jax.vmap(lambda b: exact(p, g, b))(boxes))(samples)))
    d, e = np.asarray(f_disc(ps)), np.asarray(f_exact(ps))
    chex.assert_shape(d, (N, M, K))
    assert e.any() and (~e).any()
    agree = (d == e).mean()
    assert agree > 0.995, agree
    # the paper's single enclosing disc is much coarser on the same triples
    from croa_jax import geometry as geo

    r_enc = jax.vmap(geo.disc_radius)(boxes)
    f_enc = jax.jit(jax.vmap(lambda p: jax.vmap(lambda g: jax.vmap(disc_occluded, (None, None, 0, 0))(p, g, boxes.center[:, :2], r_enc))(samples)))
    assert (np.asarray(f_enc(ps)) == e).mean() < agree
