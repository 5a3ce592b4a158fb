"""Tests of croa_jax.collision against shapely polygon distances."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from croa_jax import collision
from croa_jax.collision import CollisionSettings, box_distance, collision_halfspace
from croa_jax.geometry import box_polytope, box_vertices, ego_box
from croa_jax.types import Box, VehicleParams

VEHICLE = VehicleParams()
# The planner's route (closed-form closest points). The distance-QP route ("qp", solved by
# admm_qp) is checked against shapely in test_box_distance_vs_shapely_and_duals; the tests of
# what is built on the duals use the planner's route, whose duals are the same (that test) and
# which compiles in a fraction of the time.
EXACT = CollisionSettings(method="exact")


def random_pairs(rng, n):
    """n separated / touching / overlapping box pairs (numpy arrays)."""
    ca = rng.uniform(-6, 6, (n, 2))
    sa = rng.uniform(0.5, 5.0, (n, 2))
    ya = rng.uniform(-np.pi, np.pi, n)
    cb = rng.uniform(-6, 6, (n, 2))
    sb = rng.uniform(0.5, 5.0, (n, 2))
    yb = rng.uniform(-np.pi, np.pi, n)
    # a third: face-touching pairs (b beside a, same yaw, random slide along the face)
    k = n // 3
    ex = np.stack([np.cos(ya[:k]), np.sin(ya[:k])], 1)
    ey = np.stack([-np.sin(ya[:k]), np.cos(ya[:k])], 1)
    slide = rng.uniform(-0.4, 0.4, (k, 1)) * (sa[:k, 1:2] + sb[:k, 1:2])
    cb[:k] = ca[:k] + 0.5 * (sa[:k, 0:1] + sb[:k, 0:1]) * ex + slide * ey
    yb[:k] = ya[:k] + rng.choice([0.0, np.pi, -np.pi], k)
    # a sixth: heavily overlapping (b near a's centre)
    j = slice(k, k + n // 6)
    cb[j] = ca[j] + rng.uniform(-0.5, 0.5, (n // 6, 2))

    def box(c, s, y):
        return Box(center=np.concatenate([c, np.full((len(c), 1), 0.7)], 1), size=np.concatenate([s, np.full((len(c), 1), 1.4)], 1), yaw=y)

    return box(ca, sa, ya), box(cb, sb, yb)


def shapely_distance(va, vb):
    pa = shapely.polygons(va)
    pb = shapely.polygons(vb)
    return shapely.distance(pa, pb), shapely.area(shapely.intersection(pa, pb))


@pytest.fixture(scope="module")
def pairs64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        A, B = random_pairs(rng, 2400)
        va = np.asarray(jax.vmap(box_vertices)(jax.tree_util.tree_map(jnp.asarray, A)))
        vb = np.asarray(jax.vmap(box_vertices)(jax.tree_util.tree_map(jnp.asarray, B)))
    d_ref, area = shapely_distance(va, vb)
    return A, B, d_ref, area


@pytest.mark.parametrize("method", ["qp", "exact"])
@pytest.mark.timeout(300)
def test_box_distance_vs_shapely_and_duals(x64, pairs64, method):
    A, B, d_ref, area = pairs64
    A, B = (jax.tree_util.tree_map(jnp.asarray, b) for b in (A, B))
    f = jax.jit(jax.vmap(functools.partial(box_distance, settings=CollisionSettings(method=method))))
    r = f(A, B)
    N = len(d_ref)
    chex.assert_shape(r.distance, (N,))
    chex.assert_shape(r.lam, (N, 4))
    chex.assert_shape(r.mu, (N, 4))
    chex.assert_shape(r.point_a, (N, 2))
    assert np.all(np.asarray(r.status) == 1)
    # the mix: separated, touching, overlapping
    touching = (d_ref < 1e-9) & (area < 1e-9)
    assert touching.sum() > 300 and (area > 1e-6).sum() > 300 and (d_ref > 1e-3).sum() > 300
    dist = np.asarray(r.distance)
    np.testing.assert_allclose(dist, d_ref, atol=1e-4, rtol=0)
    assert np.abs(dist - d_ref).max() < 1e-7  # float64: far below the 1e-4 m requirement
    pen = np.asarray(r.penetrating)
    np.testing.assert_array_equal(pen, area > 1e-9)
    # dual feasibility: λ, μ ≥ 0, ‖Hᵀλ‖ ≤ 1, Gᵀμ + Hᵀλ = 0, −λᵀh − μᵀg = distance
    G, g = jax.vmap(box_polytope)(A)
    H, h = jax.vmap(box_polytope)(B)
    lam, mu = np.asarray(r.lam), np.asarray(r.mu)
    G, g, H, h = (np.asarray(a) for a in (G, g, H, h))
    assert lam.min() >= 0 and mu.min() >= 0
    Htl = np.einsum("bji,bj->bi", H, lam)
    Gtm = np.einsum("bji,bj->bi", G, mu)
    assert np.all(np.linalg.norm(Htl, axis=1) <= 1 + 1e-12)
    assert np.abs(Gtm + Htl).max() < 1e-12
    dual = -np.sum(lam * h, 1) - np.sum(mu * g, 1)
    np.testing.assert_allclose(dual[~pen], d_ref[~pen], atol=1e-7)
    np.testing.assert_allclose(np.asarray(r.signed_distance), dual, atol=1e-12)
    # closest points lie on the boxes and realise the distance
    pa, pb = np.asarray(r.point_a), np.asarray(r.point_b)
    sep = ~pen
    np.testing.assert_allclose(np.linalg.norm(pa - pb, axis=1)[sep], d_ref[sep], atol=1e-6)
    assert np.all(np.einsum("bij,bj->bi", G, pa) <= g + 1e-6)
    assert np.all(np.einsum("bij,bj->bi", H, pb) <= h + 1e-6)
    # overlapping pairs: −signed distance is the minimum translation depth along n
    idx = np.flatnonzero(area > 1e-3)[:40]
    n = Htl[idx]
    depth = -dual[idx]
    assert np.all(depth > 0)
    va = np.asarray(jax.vmap(box_vertices)(A))[idx]
    vb = np.asarray(jax.vmap(box_vertices)(B))[idx]
    out = va + (depth + 1e-6)[:, None, None] * n[:, None, :]
    inn = va + (depth - 1e-3)[:, None, None] * n[:, None, :]
    d_out, a_out = shapely_distance(out, vb)
    _, a_in = shapely_distance(inn, vb)
    assert np.all(a_out < 1e-9) and np.all(d_out < 1e-5)
    assert np.all(a_in > 0)


def test_box_distance_float32_accuracy():
    rng = np.random.default_rng(1)
    A, B = random_pairs(rng, 600)
    with jax.enable_x64(True):
        va = np.asarray(jax.vmap(box_vertices)(jax.tree_util.tree_map(jnp.asarray, A)))
        vb = np.asarray(jax.vmap(box_vertices)(jax.tree_util.tree_map(jnp.asarray, B)))
    d_ref, _ = shapely_distance(va, vb)
    A32, B32 = (jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), b) for b in (A, B))
    r = jax.jit(jax.vmap(box_distance))(A32, B32)
    assert r.distance.dtype == jnp.float32
    assert np.all(np.asarray(r.status) == 1)
    np.testing.assert_allclose(np.asarray(r.distance), d_ref, atol=1e-4, rtol=0)


def _ego_vertices(poses):
    with jax.enable_x64(True):
        return np.asarray(jax.vmap(lambda p: box_vertices(ego_box(p, VEHICLE)))(jnp.asarray(poses)))


@pytest.mark.timeout(300)
def test_collision_halfspace_is_safe_up_to_linearisation(x64):
    rng = np.random.default_rng(2)
    K = 300
    obst = Box(
        center=jnp.asarray(np.concatenate([rng.uniform(-2, 2, (K, 2)), np.full((K, 1), 0.7)], 1)),
        size=jnp.asarray(np.concatenate([rng.uniform(1.0, 5.0, (K, 2)), np.full((K, 1), 1.4)], 1)),
        yaw=jnp.asarray(rng.uniform(-np.pi, np.pi, K)),
    )
    # nominal ego poses 2..6 m away from the obstacle centre
    ang = rng.uniform(-np.pi, np.pi, K)
    rad = rng.uniform(5.0, 9.0, K)
    pose_nom = np.stack([np.asarray(obst.center[:, 0]) + rad * np.cos(ang), np.asarray(obst.center[:, 1]) + rad * np.sin(ang), rng.uniform(-np.pi, np.pi, K)], 1)
    # a quarter aligned with the obstacle (ego face parallel: active-vertex ties)
    pose_nom[: K // 4, 2] = np.asarray(obst.yaw[: K // 4])
    d0 = jnp.asarray(1.0)
    ego_boxes = jax.vmap(lambda p: ego_box(p, VEHICLE))(jnp.asarray(pose_nom))
    dist = jax.jit(jax.vmap(functools.partial(box_distance, settings=EXACT)))(ego_boxes, obst)
    keep = np.asarray(dist.distance) > 0.2
    hs = jax.jit(jax.vmap(lambda p, o, lam: collision_halfspace(p, o, lam, VEHICLE, d0)))
    a, c = hs(jnp.asarray(pose_nom), obst, dist.lam)
    chex.assert_shape(a, (K, 3))
    chex.assert_shape(c, (K,))
    a, c = np.asarray(a), np.asarray(c)
    # value at the nominal pose: a·s − c = d0 − dist (exact with the optimal λ)
    np.testing.assert_allclose((np.sum(a * pose_nom, 1) - c)[keep], (1.0 - np.asarray(dist.distance))[keep], atol=1e-9)
    # perturbed poses: where the half-space holds, the true distance ≥ d0 − bound(Δθ)
    ov = np.asarray(jax.vmap(box_vertices)(obst))
    S = 8
    worst_tie, n_ok = 0.0, 0
    for dth_scale in (0.0, 0.05, 0.2):
        dp = rng.normal(size=(S, K, 2)) * 1.5
        dth = rng.uniform(-1, 1, (S, K)) * dth_scale
        s = np.concatenate([pose_nom[None, :, :2] + dp, pose_nom[None, :, 2:] + dth[..., None]], -1)
        ok = (np.einsum("kj,skj->sk", a, s) <= c[None]) & keep[None]
        ev = _ego_vertices(s.reshape(-1, 3)).reshape(S, K, 4, 2)
        d_true, _ = shapely_distance(ev.reshape(-1, 4, 2), np.broadcast_to(ov, (S, K, 4, 2)).reshape(-1, 4, 2))
        d_true = d_true.reshape(S, K)
        bound_tie = np.asarray(collision.linearisation_error_bound(dth, VEHICLE, tie=True))
        bound = np.asarray(collision.linearisation_error_bound(dth, VEHICLE, tie=False))
        viol = np.where(ok, 1.0 - d_true, -np.inf)
        assert np.all(viol <= bound_tie + 1e-9)
        # no tie at θ0 (|nᵀR e_i| ≥ TIE_EPS) and no sign change of nᵀR e_i up to θ:
        # the active ego vertex is unique and the error is second order in Δθ
        n = -a[:, :2]

        def proj(theta):
            e1 = np.stack([np.cos(theta), np.sin(theta)], -1)
            e2 = np.stack([-np.sin(theta), np.cos(theta)], -1)
            return np.sum(n * e1, -1), np.sum(n * e2, -1)

        p1_0, p2_0 = proj(np.broadcast_to(pose_nom[None, :, 2], dth.shape))
        p1, p2 = proj(pose_nom[None, :, 2] + dth)
        clean = (np.minimum(np.abs(p1_0), np.abs(p2_0)) >= collision.TIE_EPS) & (p1 * p1_0 > 0) & (p2 * p2_0 > 0)
        assert np.all(np.where(clean, viol, -np.inf) <= bound + 1e-9)
        worst_tie = max(worst_tie, float(np.max(np.where(ok, viol, -np.inf))))
        if dth_scale == 0.0:
            assert np.all(viol <= 1e-9)  # exact in (x, y)
        n_ok += ok.sum()
    assert n_ok > 500
    # the observed worst θ-linearisation error (m) over |Δθ| ≤ 0.2 rad, ties included
    assert worst_tie <= float(collision.linearisation_error_bound(0.2, VEHICLE, tie=True))


def test_collision_halfspace_gradients(x64):
    """a is the gradient of the clearance at the nominal pose; c is linear in d0."""
    obst = Box(center=jnp.array([0.0, 0.0, 0.7]), size=jnp.array([4.5, 1.9, 1.4]), yaw=jnp.array(0.3))
    pose = jnp.array([1.0, 5.0, 0.7])
    hs = jax.jit(lambda d0: collision.collision_halfspaces(pose[None], obst[None], VEHICLE, d0, EXACT))
    f = lambda d0: hs(d0)[1][0, 0]
    np.testing.assert_allclose(jax.grad(f)(1.0), -1.0)
    np.testing.assert_allclose(f(2.0) - f(1.0), -1.0)
    a = hs(1.0)[0][0, 0]
    # −a = ∂ dist / ∂ s by central differences of the shapely distance
    ov = np.asarray(box_vertices(obst))[None]
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        dp, _ = shapely_distance(_ego_vertices(np.asarray(pose)[None] + e), ov)
        dm, _ = shapely_distance(_ego_vertices(np.asarray(pose)[None] - e), ov)
        np.testing.assert_allclose(-float(a[j]), (dp[0] - dm[0]) / (2 * h), atol=1e-6)


def test_penetrating_nominal_pose_halfspace(x64):
    """A penetrating nominal pose gets a finite half-space that pushes out along n."""
    obst = Box(center=jnp.array([0.0, 0.0, 0.7]), size=jnp.array([4.5, 1.9, 1.4]), yaw=jnp.array(0.0))
    pose = jnp.array([0.5, 1.0, 0.1])
    r = jax.jit(box_distance)(ego_box(pose, VEHICLE), obst)
    assert bool(r.penetrating) and float(r.distance) == 0.0 and float(r.signed_distance) < 0
    a, c = jax.jit(lambda p, o, lam: collision_halfspace(p, o, lam, VEHICLE, 1.0))(pose, obst, r.lam)
    assert np.all(np.isfinite(np.asarray(a))) and np.isfinite(float(c))
    # violated at the nominal pose by depth + d0
    np.testing.assert_allclose(float(a @ pose - c), 1.0 - float(r.signed_distance), atol=1e-9)


def test_pairwise_batches(x64):
    rng = np.random.default_rng(4)
    Hh, K = 10, 6
    poses = jnp.asarray(np.stack([np.linspace(0, 20, Hh), np.zeros(Hh), np.zeros(Hh)], 1))
    obst = Box(
        center=jnp.asarray(np.concatenate([rng.uniform(0, 20, (K, 1)), rng.choice([-3.5, 3.5], (K, 1)), np.full((K, 1), 0.7)], 1)),
        size=jnp.tile(jnp.array([4.5, 1.9, 1.4]), (K, 1)),
        yaw=jnp.asarray(rng.uniform(-0.2, 0.2, K)),
    )
    a, c, d = jax.jit(lambda p, o, d0: collision.collision_halfspaces(p, o, VEHICLE, d0, EXACT))(poses, obst, 1.0)
    chex.assert_shape(d.distance, (Hh, K))
    chex.assert_shape(d.lam, (Hh, K, 4))
    chex.assert_shape(a, (Hh, K, 3))
    chex.assert_shape(c, (Hh, K))
    ev = _ego_vertices(np.asarray(poses))
    ov = np.asarray(jax.vmap(box_vertices)(obst))
    for i in range(Hh):
        ref, _ = shapely_distance(np.repeat(ev[i : i + 1], K, 0), ov)
        np.testing.assert_allclose(np.asarray(d.distance[i]), ref, atol=1e-7)


def test_bad_inputs():
    good = Box(center=jnp.zeros(3), size=jnp.ones(3), yaw=jnp.zeros(()))
    with pytest.raises(ValueError):
        box_distance(Box(center=jnp.zeros(2), size=jnp.ones(3), yaw=jnp.zeros(())), good)
    with pytest.raises(ValueError):
        box_distance(good, Box(center=jnp.zeros(3), size=-jnp.ones(3), yaw=jnp.zeros(())))
    with pytest.raises(ValueError):
        box_distance(good, Box(center=jnp.full(3, jnp.nan), size=jnp.ones(3), yaw=jnp.zeros(())))
    with pytest.raises(ValueError, match="one box"):
        box_distance(Box(center=jnp.zeros((2, 3)), size=jnp.ones((2, 3)), yaw=jnp.zeros(2)), good)
    with pytest.raises(ValueError):
        CollisionSettings(method="gjk")


def test_dual_gradient_option(x64):
    """dual_gradient=True differentiates through the duals (finite, matches central differences)."""
    obst = Box(center=jnp.array([[0.0, 0.0, 0.7]]), size=jnp.array([[4.5, 1.9, 1.4]]), yaw=jnp.array([0.3]))
    st = CollisionSettings(method="exact", dual_gradient=True)  # what tuning.py differentiates
    f = jax.jit(lambda p: jnp.sum(collision.collision_halfspaces(p[None], obst, VEHICLE, 1.0, st)[1]))
    pose = jnp.array([1.0, 5.0, 0.7])
    g = np.asarray(jax.grad(f)(pose))
    assert np.all(np.isfinite(g))
    h = 1e-6
    fd = np.array([(f(pose.at[j].add(h)) - f(pose.at[j].add(-h))) / (2 * h) for j in range(3)])
    np.testing.assert_allclose(g, fd, atol=1e-5)
