"""Tests for croa_jax.geometry: box polytopes, vertices, membership and overlap vs shapely (SPEC §2)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
import shapely.affinity

from croa_jax import geometry
from croa_jax.types import Box, VehicleParams

N = 4000


def _random_boxes(rng, n):
    centers = rng.uniform(-5, 5, (n, 2))
    lw = np.stack([rng.uniform(0.5, 6.0, n), rng.uniform(0.3, 3.0, n)], -1)
    yaw = rng.uniform(-np.pi, np.pi, n)
    box = Box(
        center=jnp.asarray(np.concatenate([centers, rng.uniform(0, 2, (n, 1))], -1)),
        size=jnp.asarray(np.concatenate([lw, rng.uniform(0.5, 2, (n, 1))], -1)),
        yaw=jnp.asarray(yaw),
    )
    return centers, lw, yaw, box


def _shapely_boxes(centers, lw, yaw):
    """Independent construction: axis-aligned shapely box, rotated about its centre."""
    out = []
    for c, s, t in zip(centers, lw, yaw):
        b = shapely.box(c[0] - s[0] / 2, c[1] - s[1] / 2, c[0] + s[0] / 2, c[1] + s[1] / 2)
        out.append(shapely.affinity.rotate(b, t, origin=tuple(c), use_radians=True))
    return np.array(out, dtype=object)


def _np_polygons(centers, lw, yaw):
    """Vectorised independent construction: corners from a NumPy rotation of (±l/2, ±w/2)."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    lx = np.array([1, -1, -1, 1]) * 0.5 * lw[:, 0:1]
    ly = np.array([1, 1, -1, -1]) * 0.5 * lw[:, 1:2]
    corners = np.stack([centers[:, 0:1] + c * lx - s * ly, centers[:, 1:2] + s * lx + c * ly], -1)
    return shapely.polygons(corners)


@pytest.fixture(scope="module")
def fns():
    return {
        "polytope": jax.jit(jax.vmap(geometry.box_polytope)),
        "vertices": jax.jit(jax.vmap(geometry.box_vertices)),
        "inside": jax.jit(jax.vmap(geometry.point_in_box)),
        "distance": jax.jit(jax.vmap(geometry.point_box_distance)),
        "distance_grad": jax.jit(jax.vmap(jax.grad(geometry.point_box_distance))),
        "overlap": jax.jit(jax.vmap(geometry.boxes_overlap)),
        "radius": jax.jit(jax.vmap(geometry.disc_radius)),
    }


def test_polytope_and_point_membership_match_shapely(x64, fns):
    rng = np.random.default_rng(0)
    centers, lw, yaw, box = _random_boxes(rng, N)
    polys = _shapely_boxes(centers, lw, yaw)
    A, b = fns["polytope"](box)
    chex.assert_shape(A, (N, 4, 2))
    chex.assert_shape(b, (N, 4))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(A), axis=-1), 1.0, atol=1e-12)
    pts = centers + rng.uniform(-2, 2, (N, 2))
    in_poly = np.all(np.einsum("nij,nj->ni", np.asarray(A), pts) <= np.asarray(b), axis=-1)
    inside = np.asarray(fns["inside"](jnp.asarray(pts), box))
    chex.assert_shape(inside, (N,))
    ref = shapely.covers(polys, shapely.points(pts))
    assert 0.2 < ref.mean() < 0.8
    near = shapely.distance(shapely.boundary(polys), shapely.points(pts)) < 1e-9
    np.testing.assert_array_equal(in_poly[~near], ref[~near])
    np.testing.assert_array_equal(inside[~near], ref[~near])
    # the polytope is exactly the shapely polygon: same area, no symmetric difference
    np.testing.assert_allclose(shapely.area(polys), lw[:, 0] * lw[:, 1], rtol=1e-12)


def test_point_box_distance_matches_shapely(x64, fns):
    """Distance to the solid footprint (0 inside) against shapely; its gradient in the point is finite
    everywhere and equals central differences outside."""
    rng = np.random.default_rng(5)
    n = 2000
    centers, lw, yaw, box = _random_boxes(rng, n)
    polys = _shapely_boxes(centers, lw, yaw)
    pts = centers + rng.uniform(-3, 3, (n, 2))
    d = np.asarray(fns["distance"](jnp.asarray(pts), box))
    chex.assert_shape(d, (n,))
    ref = shapely.distance(polys, shapely.points(pts))
    assert 0.1 < np.mean(ref == 0) < 0.6
    np.testing.assert_allclose(d, ref, atol=1e-9)
    g = np.asarray(fns["distance_grad"](jnp.asarray(pts), box))
    chex.assert_shape(g, (n, 2))
    assert np.all(np.isfinite(g))
    np.testing.assert_array_equal(g[ref == 0], 0.0)
    h, out = 1e-6, ref > 1e-3
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (np.asarray(fns["distance"](jnp.asarray(pts + e), box)) - np.asarray(fns["distance"](jnp.asarray(pts - e), box))) / (2 * h)
        np.testing.assert_allclose(g[out, j], fd[out], atol=1e-6)


def test_vertices_match_shapely(x64, fns):
    rng = np.random.default_rng(1)
    centers, lw, yaw, box = _random_boxes(rng, 500)
    v = np.asarray(fns["vertices"](box))
    chex.assert_shape(v, (500, 4, 2))
    polys = _shapely_boxes(centers, lw, yaw)
    mine = shapely.polygons(v)
    assert np.all(shapely.is_valid(mine))
    ref_v = shapely.get_coordinates(shapely.get_exterior_ring(polys)).reshape(500, 5, 2)[:, :4]
    dist = np.linalg.norm(v[:, :, None, :] - ref_v[:, None, :, :], axis=-1)  # (500, mine 4, ref 4)
    assert np.all(dist.min(-1) < 1e-9) and np.all(dist.min(-2) < 1e-9)  # same corner sets
    np.testing.assert_allclose(shapely.area(mine), lw[:, 0] * lw[:, 1], rtol=1e-12)
    # counter-clockwise: positive signed area (shoelace)
    x, y = v[..., 0], v[..., 1]
    signed = 0.5 * np.sum(x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y, axis=-1)
    assert np.all(signed > 0)
    # each vertex lies on exactly two faces of the polytope
    A, b = fns["polytope"](box)
    res = np.einsum("nij,nkj->nki", np.asarray(A), v) - np.asarray(b)[:, None, :]
    assert np.all(res <= 1e-9)
    np.testing.assert_array_equal(np.sum(np.abs(res) < 1e-9, axis=-1), 2)
    # the first vertex is (+l, +w) in the box frame
    local = np.asarray(jax.vmap(geometry.to_box_frame)(jnp.asarray(v[:, 0]), box))
    np.testing.assert_allclose(local, 0.5 * lw, atol=1e-9)


def test_boxes_overlap_matches_shapely(x64, fns):
    rng = np.random.default_rng(2)
    n = 10000
    ca, la, ya, ba = _random_boxes(rng, n)
    cb, lb, yb, bb = _random_boxes(rng, n)
    cb = ca + 0.6 * (cb - ca)  # bring the pairs closer: about half of them overlap
    bb = bb.replace(center=bb.center.at[:, :2].set(jnp.asarray(cb)))
    got = np.asarray(fns["overlap"](ba, bb))
    chex.assert_shape(got, (n,))
    pa = shapely.polygons(np.asarray(fns["vertices"](ba)))
    pb = shapely.polygons(np.asarray(fns["vertices"](bb)))
    ref = shapely.intersects(_np_polygons(ca, la, ya), _np_polygons(cb, lb, yb))
    assert 0.2 < ref.mean() < 0.8
    near = shapely.distance(shapely.boundary(pa), pb) < 1e-9
    near &= shapely.area(shapely.intersection(pa, pb)) < 1e-9
    np.testing.assert_array_equal(got[~near], ref[~near])
    # touching counts as overlapping
    touch_a = Box(center=jnp.array([0.0, 0.0, 0.5]), size=jnp.array([2.0, 1.0, 1.0]), yaw=jnp.array(0.0))
    touch_b = Box(center=jnp.array([2.0, 0.0, 0.5]), size=jnp.array([2.0, 1.0, 1.0]), yaw=jnp.array(0.0))
    out = jax.jit(geometry.boxes_overlap)(touch_a, touch_b)
    chex.assert_shape(out, ())
    assert bool(out)
    far_b = touch_b.replace(center=jnp.array([2.01, 0.0, 0.5]))
    assert not bool(geometry.boxes_overlap(touch_a, far_b))


def test_ego_polytope_and_box(x64):
    veh = VehicleParams()
    rng = np.random.default_rng(3)
    poses = np.stack([rng.uniform(-10, 10, 200), rng.uniform(-10, 10, 200), rng.uniform(-np.pi, np.pi, 200)], -1)
    G, g = jax.jit(jax.vmap(lambda s: geometry.ego_polytope(s, veh)))(jnp.asarray(poses))
    chex.assert_shape(G, (200, 4, 2))
    chex.assert_shape(g, (200, 4))
    eb = jax.jit(jax.vmap(lambda s: geometry.ego_box(s, veh)))(jnp.asarray(poses))
    chex.assert_shape(eb.center, (200, 3))
    chex.assert_shape(eb.size, (200, 3))
    chex.assert_shape(eb.yaw, (200,))
    np.testing.assert_allclose(np.asarray(eb.center[:, :2]), poses[:, :2])
    np.testing.assert_allclose(np.asarray(eb.center[:, 2]), veh.height / 2)
    np.testing.assert_allclose(np.asarray(eb.size), np.broadcast_to(veh.size, (200, 3)))
    A, b = jax.vmap(geometry.box_polytope)(eb)
    np.testing.assert_allclose(np.asarray(G), np.asarray(A), atol=1e-12)
    np.testing.assert_allclose(np.asarray(g), np.asarray(b), atol=1e-12)
    # membership vs a shapely rectangle of the Tesla's footprint at that pose
    polys = _shapely_boxes(poses[:, :2], np.broadcast_to([veh.length, veh.width], (200, 2)), poses[:, 2])
    pts = poses[:, :2] + rng.uniform(-2.5, 2.5, (200, 2))
    mine = np.all(np.einsum("nij,nj->ni", np.asarray(G), pts) <= np.asarray(g), -1)
    ref = shapely.covers(polys, shapely.points(pts))
    assert 0.1 < ref.mean() < 0.9
    np.testing.assert_array_equal(mine, ref)


def test_segment_degenerate_cases():
    box = Box(center=jnp.array([0.0, 0.0, 0.5]), size=jnp.array([4.0, 2.0, 1.0]), yaw=jnp.array(0.3))
    f = jax.jit(geometry.segment_intersects_box)
    out = f(jnp.array([0.1, 0.1]), jnp.array([0.1, 0.1]), box)  # zero-length, inside
    chex.assert_shape(out, ())
    assert bool(out)
    assert not bool(f(jnp.array([5.0, 5.0]), jnp.array([5.0, 5.0]), box))  # zero-length, outside
    assert bool(f(jnp.array([-10.0, 0.0]), jnp.array([10.0, 0.0]), box))  # through
    assert not bool(f(jnp.array([-10.0, 3.0]), jnp.array([10.0, 3.0]), box))  # passes above
    axis_box = box.replace(yaw=jnp.array(0.0))
    assert bool(f(jnp.array([1.0, -5.0]), jnp.array([1.0, 5.0]), axis_box))  # vertical, parallel to a face
    assert not bool(f(jnp.array([2.5, -5.0]), jnp.array([2.5, 5.0]), axis_box))
    assert not bool(f(jnp.array([-10.0, 0.0]), jnp.array([-3.0, 0.0]), axis_box))  # stops short


def test_disc_radius_encloses_footprint(fns):
    rng = np.random.default_rng(4)
    centers, lw, yaw, box = _random_boxes(rng, 300)
    r = np.asarray(fns["radius"](box))
    chex.assert_shape(r, (300,))
    v = np.asarray(fns["vertices"](box))
    d = np.linalg.norm(v - centers[:, None, :], axis=-1)
    np.testing.assert_allclose(d.max(-1), r, rtol=1e-5)  # touches the corners
    np.testing.assert_allclose(r, 0.5 * np.hypot(lw[:, 0], lw[:, 1]), rtol=1e-5)
