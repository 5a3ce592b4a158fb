"""Tests for croa_jax.scenarios: registry, multilane layout, jitter, collision-free draws (SPEC §9)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from croa_jax import scenarios
from croa_jax.types import Scenario, VehicleParams

B = 256
K = 6
SAFETY = 1.0  # d0 of the paper


@pytest.fixture(scope="module")
def gen():
    return jax.jit(scenarios.get_scenario("multilane"), static_argnums=1)


@pytest.fixture(scope="module")
def batch(gen):
    return gen(jax.random.PRNGKey(0), B)


def _corners(center_xy, size_lw, yaw):
    """Independent NumPy corners of rotated rectangles: (..., 4, 2)."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    l, w = 0.5 * size_lw[..., 0:1], 0.5 * size_lw[..., 1:2]
    sx = np.array([1, -1, -1, 1])
    sy = np.array([1, 1, -1, -1])
    lx, ly = sx * l, sy * w
    x = center_xy[..., 0:1] + c * lx - s * ly
    y = center_xy[..., 1:2] + s * lx + c * ly
    return np.stack([x, y], axis=-1)


def _all_polygons(sc):
    """(..., K + 2) shapely polygons for ego, target, obstacles of a (batched) scenario."""
    veh = VehicleParams()
    ego_c = np.asarray(sc.ego)[..., :2]
    ego = _corners(ego_c, np.broadcast_to([veh.length, veh.width], ego_c.shape), np.asarray(sc.ego)[..., 2])
    tgt = _corners(np.asarray(sc.target.center)[..., :2], np.asarray(sc.target.size)[..., :2], np.asarray(sc.target.yaw))
    obs = _corners(np.asarray(sc.obstacles.center)[..., :2], np.asarray(sc.obstacles.size)[..., :2], np.asarray(sc.obstacles.yaw))
    corners = np.concatenate([ego[..., None, :, :], tgt[..., None, :, :], obs], axis=-3)
    return shapely.polygons(corners)


def _xy_all(sc):
    return np.concatenate(
        [np.asarray(sc.ego)[..., None, :2], np.asarray(sc.target.center)[..., None, :2], np.asarray(sc.obstacles.center)[..., :2]],
        axis=-2,
    )


def test_registry():
    names = scenarios.list_scenarios()
    assert "multilane" in names and "one_obstacle" in names
    assert scenarios.get_scenario("multilane") is scenarios.multilane
    with pytest.raises(ValueError, match="multilane"):
        scenarios.get_scenario("no_such_scenario")
    with pytest.raises(ValueError):
        scenarios.register_scenario("multilane", scenarios.multilane)
    with pytest.raises(ValueError):
        scenarios.register_scenario("not_callable", 3)
    with pytest.raises(ValueError):
        scenarios.register_scenario("", scenarios.multilane)
    scenarios.register_scenario("_test_copy", scenarios.one_obstacle)
    try:
        assert scenarios.get_scenario("_test_copy") is scenarios.one_obstacle
    finally:
        scenarios._REGISTRY.pop("_test_copy")


def test_batch_shapes(batch):
    assert isinstance(batch, Scenario)
    chex.assert_shape(batch.ego, (B, 3))
    chex.assert_shape(batch.target.center, (B, 3))
    chex.assert_shape(batch.target.size, (B, 3))
    chex.assert_shape(batch.target.yaw, (B,))
    chex.assert_shape(batch.obstacles.center, (B, K, 3))
    chex.assert_shape(batch.obstacles.size, (B, K, 3))
    chex.assert_shape(batch.obstacles.yaw, (B, K))
    chex.assert_shape(batch.target_mean, (B, 2))
    chex.assert_shape(batch.target_cov, (B, 2, 2))
    chex.assert_shape(batch.road.lane_centers, (B, 4))
    assert batch.num_obstacles == K
    one = batch[3]
    chex.assert_shape(one.ego, (3,))
    chex.assert_shape(one.obstacles.center, (K, 3))


def test_no_overlaps_in_batch(batch):
    polys = _all_polygons(batch)  # (B, K + 2)
    i, j = np.triu_indices(K + 2, k=1)
    hits = shapely.intersects(polys[:, i], polys[:, j])
    assert not hits.any(), f"{hits.sum()} overlapping pairs"


# y-offset half widths per row (ego, target, O0..O5) of the multilane rules (module docstring):
# the ego stays in lane 1, O0 covers the lane-1 centre line, the target follows O0 within ±0.15 m
Y_HALF = np.array([1.7, 1.15, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0])


def test_jitter_within_bounds_and_used(batch):
    nominal = _xy_all(scenarios.multilane_nominal())
    off = _xy_all(batch) - nominal[None]
    assert np.all(np.abs(off) <= 2.0 + 1e-5)  # SPEC §9: at most ±2 m per vehicle
    # the jitter is really used: x offsets fill most of [-2, 2]; in y each vehicle's range
    # (narrower for ego, target, O0; for the others the part of [-2, 2] that keeps the box
    # on the road: outer-lane cars are truncated at the edge)
    half_w = np.array([0.5 * 1.85, 0.5 * 1.7] + [1.0] * K)
    y_hi = np.minimum(Y_HALF, 8.75 - half_w - nominal[:, 1])
    y_lo = np.maximum(-Y_HALF, -5.25 + half_w - nominal[:, 1])
    assert np.all(off[..., 1] <= y_hi + 1e-5) and np.all(off[..., 1] >= y_lo - 1e-5)
    assert np.sum(y_hi < Y_HALF) + np.sum(y_lo > -Y_HALF) >= 1  # some truncation happens in this layout
    assert np.all(off[..., 0].max(axis=0) > 1.5) and np.all(off[..., 0].min(axis=0) < -1.5)
    span = y_hi - y_lo
    assert np.all(off[..., 1].max(axis=0) > y_hi - 0.25 * span) and np.all(off[..., 1].min(axis=0) < y_lo + 0.25 * span)
    assert np.all(off[..., 0].std(axis=0) > 0.7)


def test_target_follows_o0_and_ego_in_its_lane(batch):
    y = _xy_all(batch)[..., 1]
    rel = y[:, 1] - y[:, 2]  # target − O0
    assert np.all(np.abs(rel) <= 0.15 + 1e-5) and rel.max() > 0.1 and rel.min() < -0.1
    assert np.all(np.abs(y[:, 2]) <= 1.0 + 1e-5)  # O0's footprint covers y = 0
    lanes = np.asarray(batch.road.lane_centers[0])
    nearest = np.argmin(np.abs(y[:, 0:1] - lanes[None]), axis=1)
    assert np.all(nearest == 1)  # the ego starts nearest to lane 1's centre


def _shadow(p, box_corners, far=1e3):
    """(..., 8, 2) points whose convex hull is the shadow of a box (corners (..., 4, 2)) seen from p (..., 2)."""
    d = box_corners - p[..., None, :]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.concatenate([box_corners, box_corners + far * d], axis=-2)


def test_target_hidden_behind_o0_along_the_lane_centreline(batch):
    """In every draw, O0's shadow from every point of the lane-1 centre line behind O0 covers the whole target.

    Independent check with shapely (convex hull of O0 and its far projection,
    ``covers`` the target polygon): the target is fully hidden — no lidar ray
    from the lane centre line reaches it — up to O0's rear face.
    """
    polys = _all_polygons(batch)
    o0_corners = np.asarray(shapely.get_coordinates(polys[:, 2])).reshape(B, 5, 2)[:, :4]
    x_ego = np.asarray(batch.ego[:, 0])
    x_rear = np.asarray(batch.obstacles.center[:, 0, 0]) - 2.55
    fracs = np.linspace(0.0, 1.0, 12)[None, :]
    xs = x_ego[:, None] + fracs * (x_rear[:, None] - 0.05 - x_ego[:, None])  # (B, 12), start .. just behind O0
    p = np.stack([xs, np.zeros_like(xs)], axis=-1)  # (B, 12, 2) on y = 0
    pts = _shadow(p, np.broadcast_to(o0_corners[:, None], (B, 12, 4, 2)))
    shadows = shapely.convex_hull(shapely.multipoints(pts))
    covered = shapely.covers(shadows, np.broadcast_to(polys[:, 1:2], (B, 12)))
    assert covered.all(), f"target not hidden in {np.sum(~covered.all(1))} of {B} draws"
    # sanity of the check itself: from a point well to the side (lane 2), the target is not covered in most draws
    side = _shadow(np.stack([x_ego, np.full_like(x_ego, 5.0)], -1), o0_corners)
    assert np.mean(shapely.covers(shapely.convex_hull(shapely.multipoints(side)), polys[:, 1])) < 0.5


def test_lane1_corridor_between_o2_and_o3_stays_open(batch):
    polys = _all_polygons(batch)
    b = shapely.bounds(polys)  # (B, K+2, 4): xmin, ymin, xmax, ymax
    width = b[:, 2 + 3, 1] - b[:, 2 + 2, 3]  # O3's bottom edge − O2's top edge
    assert np.all(width >= scenarios.CORRIDOR_MIN_WIDTH - 1e-4), width.min()
    np.testing.assert_allclose(scenarios.CORRIDOR_MIN_WIDTH, 1.85 + 2 * SAFETY)
    assert width.min() < scenarios.CORRIDOR_MIN_WIDTH + 0.3  # the rule binds (it rejects draws)
    # the two stand side by side: closer along x than an ego length + 2 d0 (no weaving between them)
    x_gap = np.maximum(b[:, 2 + 2, 0], b[:, 2 + 3, 0]) - np.minimum(b[:, 2 + 2, 2], b[:, 2 + 3, 2])
    assert np.all(x_gap < 4.69 + 2 * SAFETY)


def test_corridor_rule_functions():
    from croa_jax.types import make_box

    low = make_box(jnp.array([16.0, -3.5, 0.95]), jnp.array([5.1, 2.0, 1.9]), 0.0)
    for y_up, x_up, expect in ((3.5, 12.0, True), (1.0, 12.0, False), (1.0, 30.0, True)):
        up = make_box(jnp.array([x_up, y_up, 0.95]), jnp.array([5.1, 2.0, 1.9]), 0.0)
        got = bool(jax.jit(scenarios.corridor_open)(low, up))
        assert got == expect, (y_up, x_up)
    np.testing.assert_allclose(float(scenarios.corridor_width(low, make_box(jnp.array([12.0, 3.5, 0.95]), jnp.array([5.1, 2.0, 1.9]), 0.0))), 5.0)
    with pytest.raises(ValueError):
        scenarios.jitter_bounds(np.zeros((2, 2)), np.ones((2, 3)), 2.0, y_jitter=np.array([1.0]))
    with pytest.raises(ValueError):
        scenarios.jitter_bounds(np.zeros((2, 2)), np.ones((2, 3)), 2.0, y_jitter=np.array([1.0, -1.0]))


def test_vehicles_on_road_parked_and_sized(batch):
    veh = VehicleParams()
    y_min, y_max = float(batch.road.y_min[0]), float(batch.road.y_max[0])
    polys = _all_polygons(batch)
    bounds = shapely.bounds(polys)  # (B, K+2, 4): xmin, ymin, xmax, ymax
    assert np.all(bounds[..., 1] >= y_min - 1e-5) and np.all(bounds[..., 3] <= y_max + 1e-5)
    np.testing.assert_allclose(y_max - y_min, 4 * 3.5)
    np.testing.assert_allclose(np.diff(np.asarray(batch.road.lane_centers[0])), 3.5)
    np.testing.assert_array_equal(np.asarray(batch.obstacles.yaw), 0.0)
    np.testing.assert_array_equal(np.asarray(batch.target.yaw), 0.0)
    np.testing.assert_array_equal(np.asarray(batch.ego[:, 2]), 0.0)
    np.testing.assert_allclose(np.asarray(batch.obstacles.size), np.broadcast_to([5.1, 2.0, 1.9], (B, K, 3)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(batch.target.size), np.broadcast_to([3.8, 1.7, 1.5], (B, 3)), rtol=1e-6)
    # boxes stand on the ground
    np.testing.assert_allclose(np.asarray(batch.obstacles.center[..., 2]), 0.95, rtol=1e-6)
    assert veh.length == pytest.approx(4.69)


def test_target_prior(batch):
    np.testing.assert_allclose(np.asarray(batch.target_mean), np.asarray(batch.target.center[:, :2]))
    np.testing.assert_allclose(np.asarray(batch.target_cov), np.broadcast_to(np.eye(2), (B, 2, 2)))
    sc = scenarios.multilane(jax.random.PRNGKey(0), 8, target_var=(0.25, 4.0))
    np.testing.assert_allclose(np.asarray(sc.target_cov[0]), np.diag([0.25, 4.0]))
    np.testing.assert_allclose(np.asarray(scenarios.multilane_nominal(2.0).target_cov), 2.0 * np.eye(2))
    for bad in (0.0, -1.0, (1.0, 2.0, 3.0), float("nan")):
        with pytest.raises(ValueError):
            scenarios.multilane(jax.random.PRNGKey(0), 8, target_var=bad)


def test_determinism_and_jit(gen, batch):
    again = gen(jax.random.PRNGKey(0), B)
    chex.assert_trees_all_equal(again, batch)
    other = gen(jax.random.PRNGKey(1), B)
    assert not np.allclose(np.asarray(other.obstacles.center), np.asarray(batch.obstacles.center))
    eager = scenarios.multilane(jax.random.PRNGKey(0), 8)
    jitted = gen(jax.random.PRNGKey(0), 8)
    chex.assert_trees_all_close(eager, jitted, atol=1e-6)
    # vmap over keys: (3 keys) x (batch 8)
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    nested = jax.jit(jax.vmap(lambda k: scenarios.multilane(k, 8)))(keys)
    chex.assert_shape(nested.obstacles.center, (3, 8, K, 3))
    chex.assert_trees_all_close(nested[1], scenarios.multilane(keys[1], 8), atol=1e-6)


def test_rejection_falls_back_to_nominal():
    # with one candidate per scenario, rejected draws fall back to the nominal layout
    sc = scenarios.multilane(jax.random.PRNGKey(7), 64, num_candidates=1)
    nominal = _xy_all(scenarios.multilane_nominal())
    is_nominal = np.all(np.isclose(_xy_all(sc), nominal[None]), axis=(1, 2))
    assert 0 < is_nominal.sum() < 64
    polys = _all_polygons(sc)
    i, j = np.triu_indices(K + 2, k=1)
    assert not shapely.intersects(polys[:, i], polys[:, j]).any()


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, None, "4"])
def test_bad_batch_size(bad):
    with pytest.raises(ValueError):
        scenarios.multilane(jax.random.PRNGKey(0), bad)
    with pytest.raises(ValueError):
        scenarios.one_obstacle(jax.random.PRNGKey(0), bad)


def test_typed_key_and_traced_variance():
    sc = scenarios.multilane(jax.random.key(0), 8)
    chex.assert_shape(sc.ego, (8, 3))
    cov = jax.jit(lambda v: scenarios.multilane(jax.random.PRNGKey(0), 8, target_var=v).target_cov)(jnp.float32(0.5))
    chex.assert_shape(cov, (8, 2, 2))
    np.testing.assert_allclose(np.asarray(cov[0]), 0.5 * np.eye(2))


def test_bad_key_and_candidates():
    with pytest.raises(ValueError):
        scenarios.multilane(jax.random.split(jax.random.PRNGKey(0), 3), 4)
    with pytest.raises(ValueError):
        scenarios.multilane(jax.random.PRNGKey(0), 4, num_candidates=0)


# --------------------------------------------------------------------- the nominal layout's design


def _nominal_geometry():
    sc = scenarios.multilane_nominal()
    polys = _all_polygons(sc)  # ego, target, obstacles
    return sc, polys[2:], np.asarray(sc.target_mean)


def _occluded(p, z, obstacles):
    line = LineString([tuple(p), tuple(z)])
    return any(line.intersects(o) for o in obstacles)


def test_nominal_collision_free_and_target_occluded_from_start():
    sc, obstacles, z = _nominal_geometry()
    polys = _all_polygons(sc)
    i, j = np.triu_indices(K + 2, k=1)
    assert not shapely.intersects(polys[i], polys[j]).any()
    assert _occluded(np.asarray(sc.ego[:2]), z, obstacles)
    np.testing.assert_allclose(np.asarray(sc.target.center[:2]), [50.0, 0.0])
    assert 45.0 <= float(sc.target.center[0] - sc.ego[0]) <= 55.0


def test_nominal_lane_following_stays_occluded():
    sc, obstacles, z = _nominal_geometry()
    o0 = np.asarray(sc.obstacles.center[0, :2])
    # an obstacle stands in the ego lane between ego and target
    assert abs(o0[1] - float(sc.ego[1])) < 0.5 and 0 < o0[0] < z[0]
    # driving straight down the ego lane, the target is hidden until the ego reaches O0
    xs = np.arange(0.0, o0[0] - 2.55 - 0.5 * 4.69, 0.5)
    assert all(_occluded((x, 0.0), z, obstacles) for x in xs)
    assert len(xs) > 60


def test_nominal_narrow_gap_gives_a_view():
    sc, obstacles, z = _nominal_geometry()
    veh = VehicleParams()
    o0, o1 = (np.asarray(sc.obstacles.center[k, :2]) for k in (0, 1))
    # the two close obstacles leave a 1.5 m gap
    assert abs(o0[0] - o1[0]) < 0.1
    np.testing.assert_allclose(abs(o1[1] - o0[1]) - 2.0, 1.5, atol=1e-6)
    gap = Polygon([(o0[0] - 2.55, o0[1] + 1), (o0[0] + 2.55, o0[1] + 1), (o0[0] + 2.55, o1[1] - 1), (o0[0] - 2.55, o1[1] - 1)])
    # ego poses on the road, at least d0 from every box, that see the target: their sight line
    # goes through the gap, and some of them are far (> 20 m) from the target
    seen = []
    for x in np.arange(5.0, 30.0, 0.5):
        for y in np.arange(-4.0, 7.6, 0.25):
            ego = Polygon(_corners(np.array([x, y]), np.array([veh.length, veh.width]), np.array(0.0)))
            if min(ego.distance(o) for o in obstacles) < SAFETY:
                continue
            if not _occluded((x, y), z, obstacles):
                seen.append((x, y))
                assert LineString([(x, y), tuple(z)]).intersects(gap)
    seen = np.array(seen)
    assert len(seen) > 10
    assert seen[:, 0].min() < z[0] - 20.0
    assert np.all(seen[:, 1] > 2.0)  # all early views are on the left (the gap side)


def test_nominal_right_side_is_shorter_but_occluded():
    sc, obstacles, z = _nominal_geometry()
    o0 = np.asarray(sc.obstacles.center[0, :2])
    # lateral shift needed to pass O0 with d0 on the right vs. the pair on the left
    right = (float(sc.ego[1]) - (o0[1] - 1.0 - 0.925 - SAFETY))
    left = (o0[1] + 3.5 + 1.0 + 0.925 + SAFETY) - float(sc.ego[1])
    assert right < left
    xs = np.arange(0.0, 30.0, 0.5)
    assert all(_occluded((x, -3.0), z, obstacles) for x in xs)


def test_one_obstacle():
    gen = jax.jit(scenarios.get_scenario("one_obstacle"), static_argnums=1)
    sc = gen(jax.random.PRNGKey(3), 32)
    chex.assert_shape(sc.obstacles.center, (32, 1, 3))
    chex.assert_shape(sc.ego, (32, 3))
    chex.assert_shape(sc.target_mean, (32, 2))
    nominal = scenarios.one_obstacle_nominal()
    off = _xy_all(sc) - _xy_all(nominal)[None]
    assert np.all(np.abs(off) <= 0.5 + 1e-6) and off.std() > 0.1
    polys = _all_polygons(sc)
    assert not shapely.intersects(polys[:, 0:1], polys[:, 1:]).any()
    assert not shapely.intersects(polys[:, 1], polys[:, 2]).any()
    _, obstacles, z = None, _all_polygons(nominal)[2:], np.asarray(nominal.target_mean)
    assert _occluded(np.asarray(nominal.ego[:2]), z, obstacles)
    # every jittered scene keeps the target hidden from the start
    for b in range(32):
        assert _occluded(np.asarray(sc.ego[b, :2]), np.asarray(sc.target_mean[b]), _all_polygons(sc[b])[2:])


def test_bad_nominal_layout_is_refused_on_first_use():
    # an obstacle on top of the ego: the generator pair is built lazily (no JAX work at import), and the
    # first call of either function refuses the layout
    nominal, generator = scenarios._make_generator((0.0, 0.0), (50.0, 0.0), [(1.0, 0.0)], jitter=1.0)
    with pytest.raises(ValueError, match="collision-free"):
        nominal()
    with pytest.raises(ValueError, match="collision-free"):
        generator(jax.random.PRNGKey(0), 2)
    ok_nominal, _ = scenarios._make_generator((0.0, 0.0), (50.0, 0.0), [(20.0, 0.0)], jitter=1.0)
    chex.assert_shape(jax.jit(ok_nominal)().obstacles.center, (1, 3))
