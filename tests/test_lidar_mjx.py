"""Tests of croa_jax.lidar_mjx against C MuJoCo's mj_ray (SPEC §8, issue 5)."""

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from croa_jax import lidar_mjx as L
from croa_jax import types

K = 6
SMALL = L.LidarConfig(channels=16, points_per_ring=256)  # 4,096 rays
ROAD = types.Road(lane_centers=jnp.array([-3.5, 0.0, 3.5]), y_min=jnp.array(-5.25), y_max=jnp.array(5.25))


def make_scenario(ego, target_xy, target_yaw, obs_xy, obs_yaw, obs_size=(5.1, 2.0, 1.9)):
    obs_xy = np.asarray(obs_xy, dtype=float)
    k = obs_xy.shape[0]
    sizes = np.broadcast_to(np.asarray(obs_size, dtype=float), (k, 3))
    return types.Scenario(
        ego=jnp.asarray(ego, dtype=jnp.float32),
        target=types.make_box(target_xy, [3.8, 1.7, 1.5], target_yaw),
        obstacles=types.make_box(obs_xy, sizes, np.asarray(obs_yaw, dtype=float)),
        target_mean=jnp.asarray(target_xy, dtype=jnp.float32),
        target_cov=jnp.eye(2),
        road=ROAD,
    )


def random_scenario(rng, k=K):
    """Ego near the origin, target ahead, K obstacles in between, random sizes and yaws."""
    ego = [rng.uniform(-2, 2), rng.uniform(-3, 3), rng.uniform(-0.5, 0.5)]
    sizes = np.stack([rng.uniform(3.5, 5.5, k), rng.uniform(1.6, 2.2, k), rng.uniform(1.3, 2.5, k)], -1)
    return make_scenario(
        ego,
        [rng.uniform(30, 50), rng.uniform(-5, 5)],
        rng.uniform(-np.pi, np.pi),
        np.stack([rng.uniform(8, 45, k), rng.uniform(-7, 7, k)], -1),
        rng.uniform(-np.pi, np.pi, k),
        sizes,
    )


def outside_points(rng, scenario, n):
    """(n, 3) random points in the road volume outside every box (5 cm margin)."""
    boxes = [scenario.target] + [scenario.obstacles[k] for k in range(scenario.num_obstacles)]
    pts = rng.uniform([-10, -10, 0.05], [60, 10, 4.0], size=(4 * n, 3))
    inside = np.zeros(len(pts), dtype=bool)
    for b in boxes:
        c, sz, yaw = (np.asarray(a, dtype=np.float64) for a in (b.center, b.size, b.yaw))
        rel = pts - c
        q = np.stack([np.cos(yaw) * rel[:, 0] + np.sin(yaw) * rel[:, 1],
                      -np.sin(yaw) * rel[:, 0] + np.cos(yaw) * rel[:, 1], rel[:, 2]], -1)
        inside |= np.all(np.abs(q) <= 0.5 * sz + 0.05, axis=-1)
    return pts[~inside][:n]


def reference_rays(scene, scenario, ego_pose, origins, directions):
    """C MuJoCo mj_ray per ray (ego body excluded): (R,) dist (inf miss), (R,) geom id."""
    m, d = L.to_mujoco(scene, scenario, np.asarray(ego_pose))
    ego_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ego")
    gid = np.zeros(1, dtype=np.int32)
    dist = np.empty(len(origins))
    ids = np.empty(len(origins), dtype=np.int32)
    for r, (o, v) in enumerate(zip(np.asarray(origins, np.float64), np.asarray(directions, np.float64))):
        x = mujoco.mj_ray(m, d, o, v, None, 1, ego_body, gid)
        dist[r], ids[r] = (np.inf, -1) if x < 0 else (x, gid[0])
    return dist, ids


def assert_rays_match(dist, gid, ref_dist, ref_gid, tol=1e-4, far=150.0):
    """Same geom id everywhere; distance within ``tol`` metres up to ``far``
    metres (1.5 × the lidar range) and within float32 relative precision beyond
    (grazing ground hits of random rays reach kilometres)."""
    dist, gid = np.asarray(dist), np.asarray(gid)
    np.testing.assert_array_equal(gid, ref_gid)
    hit = ref_gid >= 0
    assert np.all(np.isinf(dist[~hit]))
    near = hit & (ref_dist <= far)
    np.testing.assert_allclose(dist[near], ref_dist[near], rtol=0, atol=tol)
    np.testing.assert_allclose(dist[hit & ~near], ref_dist[hit & ~near], rtol=1e-6)


@pytest.fixture(scope="module")
def scenes():
    rng = np.random.default_rng(0)
    scenarios = [random_scenario(rng) for _ in range(4)]
    scene = L.build_scene(scenarios[0])
    return scene, scenarios


@pytest.fixture(scope="module")
def cast(scenes):
    """One jitted cast_rays per backend (one scene, any ray count), shared by the tests."""
    scene, _ = scenes
    return {
        b: jax.jit(lambda sc, pose, o, v, b=b: L.cast_rays(scene, sc, pose, o, v, backend=b))
        for b in L.BACKENDS
    }


@pytest.fixture(scope="module")
def scan_small(scenes):
    """One jitted (vmappable) small scan per backend, shared by the tests."""
    scene, _ = scenes
    fns = {
        b: jax.jit(lambda sc, pose, key, b=b: L.scan(scene, sc, pose, SMALL, key, backend=b))
        for b in L.BACKENDS
    }
    return fns


# --------------------------------------------------------------------------------------
# Scene / model
# --------------------------------------------------------------------------------------


def test_scene_model_matches_c_mujoco(scenes):
    scene, scenarios = scenes
    sc = scenarios[1]  # a different scenario than the one the scene was built from
    pose = jnp.array([1.0, -2.0, 0.3])
    m_c, d_c = L.to_mujoco(scene, sc, pose)
    assert mujoco.mj_name2id(m_c, mujoco.mjtObj.mjOBJ_BODY, "ego") == scene.ego_body_id
    assert mujoco.mj_name2id(m_c, mujoco.mjtObj.mjOBJ_BODY, "target") == scene.target_body_id
    assert m_c.nmat >= 1 and m_c.ngeom == K + 3 and m_c.geom_type[0] == mujoco.mjtGeom.mjGEOM_PLANE
    assert scene.target_geom_ids == (2,) and scene.obstacle_geom_ids == tuple(range(3, 3 + K))
    m, d = jax.jit(lambda s, p: L.make_mjx_data(scene, s, p))(sc, pose)
    chex.assert_shape(d.geom_xpos, (K + 3, 3))
    chex.assert_shape(d.geom_xmat, (K + 3, 3, 3))
    np.testing.assert_allclose(np.asarray(d.geom_xpos), d_c.geom_xpos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(d.geom_xmat).reshape(-1, 9), d_c.geom_xmat, atol=1e-6)
    np.testing.assert_allclose(np.asarray(d.mocap_pos), d_c.mocap_pos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(m.geom_size), m_c.geom_size, atol=1e-6)


def test_build_scene_rejects_batched_scenario(scenes):
    _, scenarios = scenes
    batched = types.stack(scenarios[:2])
    with pytest.raises(ValueError, match="shape"):
        L.build_scene(batched)


# --------------------------------------------------------------------------------------
# Agreement with mj_ray
# --------------------------------------------------------------------------------------


def test_cast_rays_both_backends_match_mj_ray(scenes, cast):
    """2,000 random rays (random origins outside the cars, random directions) per scene, 4 scenes."""
    scene, scenarios = scenes
    rng = np.random.default_rng(1)
    nray = 2000
    n_box_hits = 0
    for sc in scenarios:
        # origins outside every box (a lidar never starts inside a car: from inside, the exit
        # through the bottom face ties with the ground plane it lies on)
        origins = outside_points(rng, sc, nray).astype(np.float32)
        dirs = rng.normal(size=(nray, 3))
        dirs[:, 2] *= 0.5  # mostly shallow rays, as a lidar's
        dirs = (dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)).astype(np.float32)
        ref_dist, ref_gid = reference_rays(scene, sc, sc.ego, origins, dirs)
        n_box_hits += int(np.sum(ref_gid > 0))
        for b in L.BACKENDS:
            dist, gid = cast[b](sc, sc.ego, jnp.asarray(origins), jnp.asarray(dirs))
            chex.assert_shape([dist, gid], (nray,))
            assert_rays_match(dist, gid, ref_dist, ref_gid)
    assert n_box_hits > 300  # the rays do exercise the boxes, not just the ground


def test_ego_body_is_excluded(scenes, cast):
    """Rays from inside the ego box pass through it (both backends, as mj_ray with
    bodyexclude), while mj_ray without the exclusion hits the ego on every ray."""
    scene, scenarios = scenes
    sc = scenarios[0]
    rng = np.random.default_rng(6)
    origins = np.tile(np.asarray(sc.ego)[None, :2], (2000, 1))
    origins = np.concatenate([origins, np.full((2000, 1), 0.7)], -1).astype(np.float32)
    dirs = rng.normal(size=(2000, 3)).astype(np.float32)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    ref_dist, ref_gid = reference_rays(scene, sc, sc.ego, origins, dirs)
    for b in L.BACKENDS:
        dist, gid = cast[b](sc, sc.ego, jnp.asarray(origins), jnp.asarray(dirs))
        assert not np.any(np.isin(np.asarray(gid), scene.ego_geom_ids))
        assert_rays_match(dist, gid, ref_dist, ref_gid)
    m, d = L.to_mujoco(scene, sc, np.asarray(sc.ego))
    g = np.zeros(1, np.int32)
    up = dirs[:, 2] > 0  # (downward rays exit through the bottom face, on the ground plane)
    hits = [mujoco.mj_ray(m, d, o.astype(float), v.astype(float), None, 1, -1, g) >= 0 and g[0]
            for o, v in zip(origins[up][:50], dirs[up][:50])]
    assert set(hits) == set(scene.ego_geom_ids)


def test_boxes_kernel_float64_matches_mj_ray_tightly(x64, scenes):
    """In float64 the boxes kernel equals mj_ray to 1e-9 m at every range."""
    scene, _ = scenes
    rng = np.random.default_rng(5)
    sc = random_scenario(rng)
    assert sc.obstacles.center.dtype == jnp.float64
    origins = outside_points(rng, sc, 2000)
    dirs = rng.normal(size=(2000, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    dist, gid = jax.jit(lambda s, p, o, v: L.cast_rays(scene, s, p, o, v))(sc, sc.ego, jnp.asarray(origins), jnp.asarray(dirs))
    assert dist.dtype == jnp.float64
    ref_dist, ref_gid = reference_rays(scene, sc, sc.ego, origins, dirs)
    assert_rays_match(dist, gid, ref_dist, ref_gid, tol=1e-9, far=np.inf)


def test_scan_both_backends_match_mj_ray(scenes, scan_small):
    """Every ray of a 4,096-ray scan, 3 scenes, random ego poses."""
    scene, scenarios = scenes
    rng = np.random.default_rng(2)
    key = jax.random.PRNGKey(0)
    for sc in scenarios[:3]:
        pose = jnp.asarray(
            np.asarray(sc.ego) + rng.uniform([-1, -1, -0.5], [1, 1, 0.5]), dtype=jnp.float32
        )
        ref = None
        for b in L.BACKENDS:
            s = scan_small[b](sc, pose, key)
            chex.assert_shape([s.origins, s.directions, s.points], (SMALL.num_rays, 3))
            chex.assert_shape([s.distance, s.geom_id, s.hit, s.intensity], (SMALL.num_rays,))
            if ref is None:
                ref = reference_rays(scene, sc, pose, s.origins, s.directions)
                ref_dist = np.where(ref[0] <= SMALL.range, ref[0], np.inf)
                ref_gid = np.where(ref[0] <= SMALL.range, ref[1], -1)
                assert np.sum(ref_gid >= 2) > 20  # boxes are hit, not just the ground
            assert_rays_match(s.distance, s.geom_id, ref_dist, ref_gid)


def test_scan_geometry_and_point_cloud(scenes, scan_small):
    scene, scenarios = scenes
    sc = scenarios[0]
    pose = jnp.array([0.5, 1.0, 0.4])
    s = scan_small["boxes"](sc, pose, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(s.directions), axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.origins), np.tile([0.5, 1.0, SMALL.mount_height], (SMALL.num_rays, 1)))
    # elevations and azimuths of the CARLA pattern (ray r = i P + j)
    d = np.asarray(s.directions).reshape(SMALL.channels, SMALL.points_per_ring, 3)
    el = np.degrees(np.arcsin(d[:, 0, 2]))
    np.testing.assert_allclose(el, np.linspace(SMALL.lower_fov, SMALL.upper_fov, SMALL.channels), atol=1e-4)
    az = np.arctan2(d[0, :, 1], d[0, :, 0])
    np.testing.assert_allclose(np.unwrap(az - 0.4), 2 * np.pi * np.arange(SMALL.points_per_ring) / SMALL.points_per_ring, atol=1e-5)
    # ego-frame points map back to the world hit points
    hit = np.asarray(s.hit)
    world = np.asarray(s.origins) + np.where(hit, np.asarray(s.distance), 0)[:, None] * np.asarray(s.directions)
    c, sn = np.cos(0.4), np.sin(0.4)
    p = np.asarray(s.points)
    back = np.stack([0.5 + c * p[:, 0] - sn * p[:, 1], 1.0 + sn * p[:, 0] + c * p[:, 1], p[:, 2]], -1)
    np.testing.assert_allclose(back[hit], world[hit], atol=2e-4)
    ground = np.asarray(s.geom_id) == scene.ground_geom_id
    np.testing.assert_allclose(p[ground, 2], 0.0, atol=2e-4)
    # point cloud: fixed shape, misses masked
    pc, valid = L.to_point_cloud(s)
    chex.assert_shape(pc, (SMALL.num_rays, 4))
    chex.assert_shape(valid, (SMALL.num_rays,))
    np.testing.assert_array_equal(np.asarray(valid), hit)
    assert np.all(np.asarray(pc)[~hit] == 0) and (~hit).sum() > 0
    np.testing.assert_allclose(np.asarray(pc)[hit, :3], p[hit])
    np.testing.assert_allclose(np.asarray(pc)[hit, 3], np.exp(-0.004 * np.asarray(s.distance)[hit]), rtol=1e-5)
    pc2, valid2 = L.scan_points(s, L.LidarConfig(atmosphere_attenuation_rate=0.01))
    np.testing.assert_allclose(np.asarray(pc2)[hit, 3], np.exp(-0.01 * np.asarray(s.distance)[hit]), rtol=1e-5)
    cls = np.asarray(L.geom_class(scene, s.geom_id))
    chex.assert_shape(cls, (SMALL.num_rays,))
    assert set(np.unique(cls)) <= {L.CLASS_MISS, L.CLASS_GROUND, L.CLASS_TARGET, L.CLASS_OBSTACLE}
    np.testing.assert_array_equal(cls == L.CLASS_TARGET, np.isin(np.asarray(s.geom_id), scene.target_geom_ids))
    np.testing.assert_array_equal(cls == L.CLASS_MISS, ~hit)


# --------------------------------------------------------------------------------------
# Target points, occlusion, default config
# --------------------------------------------------------------------------------------


def test_target_behind_obstacle_gets_no_points_and_backends_agree(scenes, scan_small):
    """A tall wall-like obstacle between ego and target hides it completely;
    without it (moved away) the same target is seen. Counts agree per backend."""
    scene, _ = scenes
    far = [[80.0 + 10 * k, 40.0] for k in range(K - 1)]
    hidden = make_scenario([0, 0, 0], [20, 0], 0.0, [[10, 0]] + far, np.zeros(K), [[1.0, 6.0, 4.0]] + [[5.1, 2.0, 1.9]] * (K - 1))
    open_ = make_scenario([0, 0, 0], [20, 0], 0.0, [[10, 30]] + far, np.zeros(K), [[1.0, 6.0, 4.0]] + [[5.1, 2.0, 1.9]] * (K - 1))
    key = jax.random.PRNGKey(0)
    for b in L.BACKENDS:
        s_hidden = scan_small[b](hidden, hidden.ego, key)
        s_open = scan_small[b](open_, open_.ego, key)
        n_hidden = L.target_point_count(scene, s_hidden)
        chex.assert_shape(n_hidden, ())
        assert int(n_hidden) == 0
        assert int(np.sum(np.asarray(s_hidden.geom_id) == scene.obstacle_geom_ids[0])) > 10
        assert int(L.target_point_count(scene, s_open)) > 0


@pytest.mark.timeout(300)
def test_default_config_target_in_open_at_20m(scenes):
    """The one test with the default 131,072-ray config, both backends."""
    scene, _ = scenes
    cfg = L.LidarConfig()
    assert cfg.num_rays == 131072 and cfg.channels == 64 and cfg.points_per_ring == 2048
    assert (cfg.upper_fov, cfg.lower_fov, cfg.range, cfg.rotation_frequency, cfg.mount_height) == (
        13.45, -13.45, 100.0, 10.0, 1.9
    )
    far = [[80.0 + 10 * k, 40.0] for k in range(K)]
    sc = make_scenario([0, 0, 0], [20, 0], 0.0, far, np.zeros(K))
    key = jax.random.PRNGKey(0)
    counts = {}
    for b in L.BACKENDS:
        s = L.scan(scene, sc, sc.ego, cfg, key, backend=b)
        chex.assert_shape(s.distance, (cfg.num_rays,))
        counts[b] = int(L.target_point_count(scene, s))
    assert counts["boxes"] == counts["mjx"]
    # 1.7 m wide, 1.5 m tall at ~18 m: ~30 azimuths × ~10 rings hit the rear face
    assert counts["boxes"] >= 10 * L.DETECTABLE_POINTS


def test_target_point_count_on_batch_and_geom_sets(scenes, scan_small):
    scene, scenarios = scenes
    batch = types.stack(scenarios)
    poses = batch.ego
    keys = jax.random.split(jax.random.PRNGKey(0), len(scenarios))
    s = jax.vmap(scan_small["boxes"])(batch, poses, keys)
    counts = L.target_point_count(scene, s)
    chex.assert_shape(counts, (len(scenarios),))
    expected = np.sum(np.asarray(s.geom_id) == scene.target_geom_ids[0], axis=-1)
    np.testing.assert_array_equal(np.asarray(counts), expected)


# --------------------------------------------------------------------------------------
# Batching, retracing, noise
# --------------------------------------------------------------------------------------


def test_vmap_over_scenes_equals_single_calls(scenes, scan_small):
    scene, scenarios = scenes
    batch = types.stack(scenarios)
    rng = np.random.default_rng(3)
    poses = jnp.asarray(np.asarray(batch.ego) + rng.uniform(-1, 1, size=(len(scenarios), 3)), dtype=jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(1), len(scenarios))
    for b in L.BACKENDS:
        batched = jax.jit(jax.vmap(lambda sc, p, k, b=b: L.scan(scene, sc, p, SMALL, k, backend=b)))(batch, poses, keys)
        chex.assert_shape(batched.points, (len(scenarios), SMALL.num_rays, 3))
        for i, sc in enumerate(scenarios):
            single = scan_small[b](sc, poses[i], keys[i])
            np.testing.assert_array_equal(np.asarray(batched.geom_id[i]), np.asarray(single.geom_id))
            np.testing.assert_allclose(np.asarray(batched.distance[i]), np.asarray(single.distance), rtol=1e-6)
            np.testing.assert_allclose(np.asarray(batched.points[i]), np.asarray(single.points), atol=1e-5)


def test_moving_ego_changes_scan_without_retracing(scenes):
    scene, scenarios = scenes
    sc = scenarios[0]
    for b in L.BACKENDS:
        chex.clear_trace_counter()  # f below is a new function per backend

        @jax.jit
        @chex.assert_max_traces(n=1)
        def f(scenario, pose, key, b=b):
            return L.scan(scene, scenario, pose, SMALL, key, backend=b)

        key = jax.random.PRNGKey(0)
        first = f(sc, jnp.array([0.0, 0.0, 0.0]), key)
        moved = f(sc, jnp.array([3.0, 1.0, 0.2]), key)
        jittered = f(scenarios[1], jnp.array([3.0, 1.0, 0.2]), key)  # same layout, new poses
        assert np.mean(np.asarray(first.geom_id) != np.asarray(moved.geom_id)) > 0.01
        assert np.mean(np.asarray(moved.geom_id) != np.asarray(jittered.geom_id)) > 0.01
        np.testing.assert_allclose(np.asarray(moved.origins[0]), [3.0, 1.0, SMALL.mount_height])
    # the public entry point re-uses its compiled scan for new poses too
    before = L._scan_boxes_jit._cache_size()
    for x in (0.0, 1.0, 2.0):
        L.scan(scene, sc, jnp.array([x, 0.0, 0.1]), SMALL, jax.random.PRNGKey(0))
    assert L._scan_boxes_jit._cache_size() - before <= 1


def test_noise_and_dropoff_follow_the_key(scenes):
    scene, scenarios = scenes
    sc = scenarios[0]
    clean_cfg = SMALL
    noisy_cfg = L.LidarConfig(channels=16, points_per_ring=256, noise_stddev=0.05, dropoff_general_rate=0.3)
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    clean = L.scan(scene, sc, sc.ego, clean_cfg, k1)
    a = L.scan(scene, sc, sc.ego, noisy_cfg, k1)
    a2 = L.scan(scene, sc, sc.ego, noisy_cfg, k1)
    b = L.scan(scene, sc, sc.ego, noisy_cfg, k2)
    np.testing.assert_array_equal(np.asarray(a.distance), np.asarray(a2.distance))  # same key, same scan
    assert np.any(np.asarray(a.hit) != np.asarray(b.hit))
    hit0, hit = np.asarray(clean.hit), np.asarray(a.hit)
    assert not np.any(hit & ~hit0)  # drop-off only removes returns
    kept = hit.sum() / hit0.sum()
    assert abs(kept - 0.7) < 0.05
    np.testing.assert_array_equal(np.asarray(a.geom_id)[hit], np.asarray(clean.geom_id)[hit])
    err = np.asarray(a.distance)[hit] - np.asarray(clean.distance)[hit]
    assert abs(err.std() - 0.05) < 0.005 and abs(err.mean()) < 0.005
    assert np.all(np.asarray(a.geom_id)[~hit] == -1) and np.all(np.isinf(np.asarray(a.distance)[~hit]))


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(channels=0), "channels"),
        (dict(channels=2.5), "channels"),
        (dict(points_per_ring=0), "points_per_ring"),
        (dict(upper_fov=-20.0, lower_fov=10.0), "upper_fov"),
        (dict(upper_fov=95.0), "FOV"),
        (dict(range=0.0), "range"),
        (dict(range=-5.0), "range"),
        (dict(range=float("nan")), "range"),
        (dict(mount_height=0.0), "mount_height"),
        (dict(rotation_frequency=0.0), "rotation_frequency"),
        (dict(noise_stddev=-0.1), "noise_stddev"),
        (dict(dropoff_general_rate=1.0), "dropoff"),
    ],
)
def test_bad_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        L.LidarConfig(**kwargs)


def test_bad_scan_input_raises_before_tracing(scenes):
    scene, scenarios = scenes
    sc = scenarios[0]
    key = jax.random.PRNGKey(0)
    before = L._scan_boxes_jit._cache_size()
    with pytest.raises(ValueError, match="backend"):
        L.scan(scene, sc, sc.ego, SMALL, key, backend="optix")
    with pytest.raises(ValueError, match="ego_pose"):
        L.scan(scene, sc, jnp.zeros(2), SMALL, key)
    with pytest.raises(ValueError, match="ego_pose"):
        L.scan(scene, sc, jnp.array([0.0, jnp.nan, 0.0]), SMALL, key)
    with pytest.raises(ValueError, match="LidarConfig"):
        L.scan(scene, sc, sc.ego, {"channels": 64}, key)
    with pytest.raises(ValueError, match="K = "):
        L.scan(scene, make_scenario([0, 0, 0], [20, 0], 0.0, [[10, 0]], [0.0]), sc.ego, SMALL, key)
    with pytest.raises(ValueError, match="one scenario"):
        L.scan(scene, types.stack(scenarios[:2]), sc.ego, SMALL, key)
    bad = sc.replace(obstacles=sc.obstacles.replace(size=sc.obstacles.size.at[0, 0].set(-1.0)))
    with pytest.raises(ValueError, match="positive"):
        L.scan(scene, bad, sc.ego, SMALL, key)
    with pytest.raises(ValueError, match="origins"):
        L.cast_rays(scene, sc, sc.ego, jnp.zeros((4, 2)), jnp.zeros((4, 2)))
    assert L._scan_boxes_jit._cache_size() == before  # nothing was traced


# --------------------------------------------------------------------------------------
# The multilane layout (croa_jax.scenarios)
# --------------------------------------------------------------------------------------


def test_multilane_scene_reused_for_jittered_batch(scenes, scan_small):
    """One scene from the nominal layout serves jittered draws; backends agree;
    the start pose sees no target behind O0, the gap view pose does."""
    from croa_jax import scenarios

    nominal = scenarios.multilane_nominal()
    scene = L.build_scene(nominal)
    assert scene.meta == scenes[0].meta  # same K: the same static layout, same compiled scans
    batch = scenarios.get_scenario("multilane")(jax.random.PRNGKey(4), 4)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    geoms = {}
    for b in L.BACKENDS:
        s = jax.vmap(scan_small[b])(batch, batch.ego, keys)
        geoms[b] = np.asarray(s.geom_id)
    np.testing.assert_array_equal(geoms["boxes"], geoms["mjx"])
    cfg = L.LidarConfig()
    key = jax.random.PRNGKey(0)
    start = L.scan(scene, nominal, nominal.ego, cfg, key)
    assert int(L.target_point_count(scene, start)) == 0
    gap = L.scan(scene, nominal, jnp.array([25.0, 5.0, 0.0]), cfg, key)
    assert int(L.target_point_count(scene, gap)) > L.DETECTABLE_POINTS


def test_boxes_only_scene_from_meta(scenes, scan_small):
    """Scene.from_meta (no MJX arrays) scans like the full scene with "boxes", refuses "mjx"."""
    scene, scenarios = scenes
    light = L.Scene.from_meta(scene.meta)
    sc = scenarios[2]
    key = jax.random.PRNGKey(0)
    a = jax.jit(lambda s, p, k: L.scan(light, s, p, SMALL, k))(sc, sc.ego, key)
    b = scan_small["boxes"](sc, sc.ego, key)
    np.testing.assert_array_equal(np.asarray(a.geom_id), np.asarray(b.geom_id))
    with pytest.raises(ValueError, match="mjx"):
        L.scan(light, sc, sc.ego, SMALL, key, backend="mjx")


def test_ring_loop_and_ring_vmap_forms_agree(scenes, monkeypatch):
    """The CPU (lax.map over rings) and accelerator (vmap) forms of the kernel agree."""
    scene, scenarios = scenes
    sc = scenarios[3]
    key = jax.random.PRNGKey(0)
    out = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("CROA_LIDAR_RING_LOOP", flag)
        fn = jax.jit(lambda s, p, k: L._scan_impl(L.Scene.from_meta(scene.meta), s, p, k, SMALL, "boxes"))
        out[flag] = fn(sc, sc.ego, key)
    np.testing.assert_array_equal(np.asarray(out["0"].geom_id), np.asarray(out["1"].geom_id))
    np.testing.assert_array_equal(np.asarray(out["0"].distance), np.asarray(out["1"].distance))


def test_import_keeps_stdout_clean():
    """mujoco.mjx prints "Failed to import warp" on stdout without the optional warp package; importing
    croa_jax must leave stdout to the caller (a CLI's JSON output, a pipe)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", "import croa_jax, croa_jax.lidar_mjx"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "", r.stdout
