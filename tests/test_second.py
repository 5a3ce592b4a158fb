"""Tests of croa_jax.second: voxelisation, box coding, decoding + rotated NMS
(vs a numpy/shapely reference), bad input, and the shipped weights on a real scan."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from croa_jax import detector_data, lidar_mjx, metrics, scenarios, second
from croa_jax.types import Box

TINY = second.SecondConfig(x_range=(0.0, 12.8), y_range=(-3.2, 3.2), z_range=(-0.2, 2.6), mid_channels=8,
                           block1_channels=8, block2_channels=8, up_channels=8, pre_nms=16, max_detections=8)


@pytest.fixture(scope="module")
def pretrained():
    return second.load_pretrained()


@pytest.fixture(scope="module")
def tiny_params():
    return second.init_params(jax.random.PRNGKey(0), TINY)


def test_config_validation():
    with pytest.raises(ValueError, match="multiple"):
        second.SecondConfig(x_range=(0.0, 10.1))
    with pytest.raises(ValueError, match="min < max"):
        second.SecondConfig(y_range=(1.0, -1.0))
    with pytest.raises(ValueError, match="max_detections"):
        second.SecondConfig(pre_nms=8, max_detections=16)
    assert second.SMALL.grid_shape == (160, 80, 7)
    assert second.SecondConfig.from_dict(second.LARGE.to_dict()) == second.LARGE


def test_voxelize_hand_case():
    # two points in one voxel, one in another, one outside, one NaN, one masked
    pts = jnp.array([
        [0.1, -3.1, 0.0, 0.5],   # voxel (0, 0, 0): centre (0.2, -3.0, 0.0)
        [0.3, -2.9, 0.1, 0.7],   # same voxel
        [5.0, 1.0, 1.9, 0.2],    # voxel (12, 10, 5)
        [20.0, 0.0, 0.5, 1.0],   # outside x
        [jnp.nan, 0.0, 0.5, 1.0],
        [1.0, 1.0, 1.0, 1.0],    # masked invalid
    ])
    valid = jnp.array([True, True, True, True, True, False])
    vox = jax.jit(lambda p, v: second.voxelize(p, v, TINY))(pts, valid)
    nx, ny, nz = TINY.grid_shape
    chex.assert_shape(vox, (nx, ny, nz * 6))
    v = np.asarray(vox).reshape(nx, ny, nz, 6)
    occ = v[..., 4]
    assert occ.sum() == 2
    np.testing.assert_allclose(v[0, 0, 0], [0.0, 0.0, 0.125, 0.6, 1.0, np.log(3.0)], atol=1e-5)
    # point (5.0, 1.0, 1.9): voxel centre (5.0 − 0.2 → idx 12 → 5.0, idx 10 → 1.0, idx 5 → 2.0)
    np.testing.assert_allclose(v[12, 10, 5], [0.0, 0.0, -0.25, 0.2, 1.0, np.log(2.0)], atol=1e-5)
    assert np.all(np.isfinite(v))


def test_box_coding_round_trip():
    rng = np.random.default_rng(0)
    anc = jnp.asarray(np.c_[rng.uniform(0, 60, (50, 2)), np.full(50, 0.78), np.tile([3.9, 1.6, 1.56], (50, 1)),
                            rng.choice([0.0, np.pi / 2], 50)], jnp.float32)
    gt = anc + jnp.asarray(np.c_[rng.normal(0, 0.5, (50, 3)), np.zeros((50, 3)), rng.normal(0, 0.3, 50)], jnp.float32)
    gt = gt.at[:, 3:6].multiply(jnp.asarray(np.exp(rng.normal(0, 0.1, (50, 3))), jnp.float32))
    res = second.encode_boxes(gt, anc)
    chex.assert_shape(res, (50, 7))
    np.testing.assert_allclose(np.asarray(second.decode_boxes(res, anc)), np.asarray(gt), atol=1e-4)
    # SECOND's formula for x: (x_g − x_a) / sqrt(l_a² + w_a²)
    np.testing.assert_allclose(np.asarray(res[:, 0]), np.asarray((gt[:, 0] - anc[:, 0]) / np.hypot(3.9, 1.6)),
                               rtol=1e-5)
    a = second.anchors(second.SMALL)
    chex.assert_shape(a, (160, 80, 2, 7))
    np.testing.assert_allclose(np.asarray(a[0, 0, 1]), [0.2, -15.8, 0.78, 3.9, 1.6, 1.56, np.pi / 2], atol=1e-6)


def _numpy_nms(boxes, scores, thr, score_thr, max_det):
    """Greedy rotated NMS from the definition, IoU by shapely."""
    def poly(b):
        c, s = np.cos(b[6]), np.sin(b[6])
        loc = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * b[3:5] / 2
        return shapely.Polygon(loc @ np.array([[c, s], [-s, c]]) + b[:2])
    order = np.argsort(-scores, kind="stable")
    kept = []
    for i in order:
        if scores[i] < score_thr:
            continue
        pi = poly(boxes[i])
        if all(pi.intersection(poly(boxes[j])).area / pi.union(poly(boxes[j])).area <= thr for j in kept):
            kept.append(i)
    return kept[:max_det]


def test_decode_nms_matches_reference():
    cfg = TINY
    nx, ny, _ = cfg.grid_shape
    a = cfg.num_anchors_per_cell
    rng = np.random.default_rng(3)
    cls = rng.normal(-3, 2, (nx, ny, a)).astype(np.float32)
    box = (0.3 * rng.normal(size=(nx, ny, a, 7))).astype(np.float32)
    dirs = rng.normal(size=(nx, ny, a, 2)).astype(np.float32)
    det = jax.jit(lambda c, b, d: second.decode(c, b, d, cfg))(cls, box, dirs)
    chex.assert_shape([det.scores, det.valid, det.boxes.yaw], (cfg.max_detections,))
    chex.assert_shape(det.boxes.center, (cfg.max_detections, 3))
    # reference: the same top-K decoding, then greedy NMS with shapely
    flat = cls.reshape(-1)
    top = np.argsort(-flat)[: cfg.pre_nms]
    scores = 1 / (1 + np.exp(-flat[top]))
    anc = np.asarray(second.anchors(cfg)).reshape(-1, 7)[top]
    b = np.array(second.decode_boxes(jnp.asarray(box.reshape(-1, 7)[top]), jnp.asarray(anc)))
    lab = np.argmax(dirs.reshape(-1, 2)[top], axis=1)
    rot = (b[:, 6] - cfg.dir_offset) % np.pi
    b[:, 6] = rot + cfg.dir_offset + np.pi * lab
    kept = _numpy_nms(b, scores, cfg.nms_iou, cfg.score_threshold, cfg.max_detections)
    n = int(det.valid.sum())
    assert n == len(kept) and n >= 2
    np.testing.assert_allclose(np.asarray(det.scores[:n]), scores[kept], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(det.boxes.center[:n]), b[kept, :3], atol=1e-4)
    yaw_err = np.angle(np.exp(1j * (np.asarray(det.boxes.yaw[:n]) - b[kept, 6])))
    np.testing.assert_allclose(yaw_err, 0.0, atol=1e-4)
    # survivors overlap each other by at most the NMS threshold
    bx = det.boxes[:n]
    iou = np.asarray(metrics.pairwise_iou(bx, bx))
    assert np.all(iou[~np.eye(n, dtype=bool)] <= cfg.nms_iou + 1e-6)


def test_detect_bad_input(tiny_params):
    p = tiny_params
    m = TINY.max_detections
    empty = second.detect(p, jnp.zeros((0, 4)), TINY)
    chex.assert_shape(empty.scores, (m,))
    assert not bool(empty.valid.any())
    nan = second.detect(p, jnp.full((100, 4), jnp.nan), TINY)
    assert not bool(nan.valid.any()) and bool(jnp.all(jnp.isfinite(nan.boxes.center)))
    far = second.detect(p, jnp.tile(jnp.array([[500.0, 0.0, 1.0, 0.5]]), (100, 1)), TINY)
    assert not bool(far.valid.any())
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        second.detect(p, jnp.zeros((10, 3)), TINY)
    with pytest.raises(ValueError, match="valid"):
        second.detect(p, jnp.zeros((10, 4)), TINY, valid=jnp.ones(9, bool))
    with pytest.raises(ValueError, match="SecondConfig"):
        second.detect(p, jnp.zeros((10, 4)), {"x_range": (0, 1)})


def test_detect_vmap_shapes(tiny_params):
    b, n = 3, 256
    pts = jax.random.uniform(jax.random.PRNGKey(1), (b, n, 4), minval=-2.0, maxval=12.0)
    valid = jnp.ones((b, n), bool)
    f = jax.jit(jax.vmap(lambda x, v: second.detect(tiny_params, x, TINY, v)))
    det = f(pts, valid)
    m = TINY.max_detections
    chex.assert_shape([det.scores, det.valid, det.boxes.yaw], (b, m))
    chex.assert_shape([det.boxes.center, det.boxes.size], (b, m, 3))
    one = second.detect(tiny_params, pts[1], TINY, valid[1])
    np.testing.assert_allclose(np.asarray(det.scores[1]), np.asarray(one.scores), atol=1e-5)
    mapped = second.detect_batch(tiny_params, pts, TINY, valid)
    chex.assert_shape(mapped.boxes.center, (b, m, 3))
    np.testing.assert_allclose(np.asarray(mapped.scores), np.asarray(det.scores), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(mapped.valid), np.asarray(det.valid))
    with pytest.raises(ValueError, match=r"\(B, N, 4\)"):
        second.detect_batch(tiny_params, pts[0], TINY)


def test_save_load_round_trip(tmp_path, tiny_params):
    second.save_weights(str(tmp_path / "w"), tiny_params, TINY, {"note": "test"})
    cfg, params = second.load_weights(str(tmp_path / "w"))
    assert cfg == TINY
    chex.assert_trees_all_close(params, tiny_params)
    with pytest.raises(ValueError, match="no detector weights"):
        second.load_weights(str(tmp_path / "missing"))


def _single_car(x, y, yaw, size):
    """A detector_data layout with one car (slot 0) at (x, y) on the ground and every other slot parked far away."""
    n = detector_data.NUM_CARS
    center = np.stack([-1000.0 - 20.0 * np.arange(n), np.zeros(n), np.full(n, 0.75)], -1)
    center[0] = [x, y, size[2] / 2]
    sizes = np.tile(np.asarray(size, np.float32), (n, 1))
    yaws = np.zeros(n)
    yaws[0] = yaw
    return Box(center=jnp.asarray(center, jnp.float32), size=jnp.asarray(sizes, jnp.float32),
               yaw=jnp.asarray(yaws, jnp.float32))


def test_pretrained_detects_a_clearly_visible_car(pretrained):
    cfg, params = pretrained
    assert isinstance(cfg, second.SecondConfig)
    # one Audi-A2-sized car 15 m ahead, slightly to the left, yaw 0.1; nothing else
    cars = _single_car(15.0, 1.5, 0.1, (3.8, 1.7, 1.5))
    pts, valid, npts = jax.jit(lambda c: detector_data.scan_layout(jax.random.PRNGKey(0), c,
                                                                     lidar_mjx.LidarConfig()))(cars)
    assert int(npts[0]) > 500
    det = second.detect(params, pts, cfg, valid)
    chex.assert_shape(det.scores, (cfg.max_detections,))
    gt = cars[0]
    ious = jax.vmap(lambda b: metrics.iou_bev(b, gt))(det.boxes)
    best = int(jnp.argmax(jnp.where(det.valid, det.scores, -1.0)))
    # the top-scoring detection is the car, at IoU > 0.7 (the AP threshold)
    assert bool(det.valid[best]) and float(det.scores[best]) > 0.3
    assert float(ious[best]) > 0.7
    # heading within 20° modulo π (the shipped, briefly trained direction classifier is not reliable)
    assert abs(np.angle(np.exp(2j * (float(det.boxes.yaw[best]) - 0.1)))) / 2 < np.radians(20)
    # any detection away from the car scores clearly lower
    others = det.valid & (ious < 0.1)
    assert float(jnp.max(jnp.where(others, det.scores, 0.0))) < 0.75 * float(det.scores[best])


def test_pretrained_sizes_the_scenario_cars(pretrained):
    """The shipped weights tell the scenarios' small target (3.8 m Audi A2) from their 5.1 m obstacles
    (Nissan Patrol) on single clearly visible cars at the evaluation's lidar (1,024 points per ring):
    mean |length error| over 10 car poses < 0.45 m and mean BEV IoU with the true box > 0.75. The H100
    weights before the catalogue fine-tune predicted ≈ 4.3 m for both (0.63 m, IoU 0.76)."""
    cfg, params = pretrained
    poses = [(15.0, 1.5, 0.1), (12.0, -3.5, 0.0), (20.0, 3.5, 0.05), (25.0, 0.0, 0.0), (10.0, 4.0, 0.3)]
    layouts = [_single_car(x, y, th, sz) for sz in (scenarios.TARGET_SIZE, scenarios.OBSTACLE_SIZE)
               for (x, y, th) in poses]
    cars = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *layouts)
    true_length = np.asarray(cars.size[:, 0, 0])
    lidar = lidar_mjx.LidarConfig(points_per_ring=1024)

    @jax.jit
    def one(c):
        pts, valid, _ = detector_data.scan_layout(jax.random.PRNGKey(0), c, lidar)
        det = second.detect(params, pts, cfg, valid=valid)
        ious = jax.vmap(lambda b: metrics.iou_bev(b, c[0]))(det.boxes)
        best = jnp.argmax(jnp.where(det.valid, det.scores, -1.0))
        return det.boxes.size[best], ious[best], det.valid[best]

    got_size, iou, valid = jax.lax.map(one, cars)
    chex.assert_shape(got_size, (10, 3))
    chex.assert_shape([iou, valid], (10,))
    assert bool(jnp.all(valid))
    length_err = np.abs(np.asarray(got_size[:, 0]) - true_length)
    assert length_err.mean() < 0.45, length_err
    assert float(jnp.mean(iou)) > 0.75, iou
    # the small target comes out shorter than the obstacles
    assert float(jnp.mean(got_size[:5, 0])) + 0.3 < float(jnp.mean(got_size[5:, 0]))
