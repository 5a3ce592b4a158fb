"""Tests of croa_jax.train_detector and croa_jax.detector_data: target
assignment, loss, schedule, data generation, and that training from scratch
overfits a tiny dataset (and resumes from its checkpoint); the cached dataset
(sparse voxels, left-right mirror, car-centred crop windows)."""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from croa_jax import detector_data as D
from croa_jax import geometry, second
from croa_jax import train_detector as T

TINY = second.SecondConfig(x_range=(0.0, 25.6), y_range=(-6.4, 6.4), mid_channels=16, block1_channels=16,
                           block2_channels=32, up_channels=16, pre_nms=32, max_detections=16)


def _tiny_cfg(epochs):
    return T.TrainConfig(num_train=2, num_val=0, epochs=epochs, batch_size=2, lr=3e-3, lidar_channels=32,
                         lidar_points_per_ring=512, model_override=TINY)


@functools.lru_cache(maxsize=1)
def _sample_fn():
    """One jitted make_sample of the tiny setting, shared by the tests (one compilation)."""
    return jax.jit(lambda k: D.make_sample(k, _tiny_cfg(1).lidar, TINY))


def test_aa_iou_matches_shapely():
    rng = np.random.default_rng(0)
    a = np.c_[rng.uniform(0, 5, (40, 2)), rng.uniform(0, 5, (40, 2))]
    a[:, 2:] += a[:, :2] + 0.1
    b = np.c_[rng.uniform(0, 5, (30, 2)), rng.uniform(0, 5, (30, 2))]
    b[:, 2:] += b[:, :2] + 0.1
    got = np.asarray(T._aa_iou(jnp.asarray(a), jnp.asarray(b)))
    chex.assert_shape(got, (40, 30))
    pa, pb = shapely.box(*a.T), shapely.box(*b.T)
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    ref = inter / (shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter)
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_assign_targets_hand_case():
    cfg = TINY
    anc = np.asarray(second.anchors(cfg)).reshape(-1, 7)
    i0 = 40 * 2 * 16 + 2 * 10  # cell (40, 10), anchor yaw 0
    gt = np.zeros((3, 7), np.float32)
    gt[0] = anc[i0] + np.array([0.05, -0.05, 0.02, 0, 0, 0, 0.05])   # a labelled car on that anchor
    gt[1] = [20.0, -4.0, 0.78, 3.9, 1.6, 1.56, np.pi / 2]              # an ignored car
    gt[2] = [5.0, 5.0, 0.78, 4.0, 1.7, 1.5, 0.0]                       # an empty slot
    labelled = jnp.array([True, False, False])
    ignored = jnp.array([False, True, False])
    assign = jax.jit(lambda g, l, i: T.assign_targets(g, l, i, cfg))
    labels, reg, dirt = assign(jnp.asarray(gt), labelled, ignored)
    n = cfg.num_anchors
    chex.assert_shape([labels, dirt], (n,))
    chex.assert_shape(reg, (n, 7))
    labels = np.asarray(labels)
    assert labels[i0] == 1
    np.testing.assert_allclose(np.asarray(reg[i0]), np.asarray(second.encode_boxes(jnp.asarray(gt[0]),
                                                                                    jnp.asarray(anc[i0]))),
                               atol=1e-6)
    # direction bin: (θ − π/4) mod 2π = 2π − 0.735 ∈ [π, 2π) → bin 1; a car at θ + π gets bin 0
    assert int(dirt[i0]) == 1
    flipped = gt.copy()
    flipped[0, 6] += np.pi
    assert int(assign(jnp.asarray(flipped), labelled, ignored)[2][i0]) == 0
    # brute force over anchors: positives are exactly the anchors with nearest-BEV IoU ≥ 0.6 or the best one
    iou = np.asarray(jax.jit(lambda a, g: T._aa_iou(T._nearest_bev(a), T._nearest_bev(g)))(anc, gt))
    pos_ref = (iou[:, 0] >= T.POS_IOU) | (iou[:, 0] == iou[:, 0].max())
    np.testing.assert_array_equal(labels == 1, pos_ref)
    # anchors near the ignored car are ignored (−1), far anchors are negatives; the empty slot is ignored
    near_ign = (iou[:, 1] >= T.NEG_IOU) & ~pos_ref
    assert near_ign.sum() > 0 and np.all(labels[near_ign] == -1)
    neg_ref = (iou[:, 0] < T.NEG_IOU) & ~near_ign & ~pos_ref
    np.testing.assert_array_equal(labels == 0, neg_ref)


def test_loss_terms():
    cfg = TINY
    nx, ny, _ = cfg.grid_shape
    a = cfg.num_anchors_per_cell
    n = cfg.num_anchors
    rng = np.random.default_rng(1)
    labels = jnp.asarray(rng.choice([-1, 0, 1], (2, n), p=[0.1, 0.85, 0.05]))
    reg = jnp.asarray(rng.normal(0, 0.3, (2, n, 7)), jnp.float32)
    dirt = jnp.asarray(rng.integers(0, 2, (2, n)))
    # perfect box / direction prediction: only the classification term remains
    logits_dir = jax.nn.one_hot(dirt, 2) * 30.0
    outs = (jnp.zeros((2, nx, ny, a)), reg.reshape(2, nx, ny, a, 7), logits_dir.reshape(2, nx, ny, a, 2))
    total, parts = jax.jit(T.detection_loss)(outs, (labels, reg, dirt))
    chex.assert_shape(total, ())
    assert float(parts["loc"]) == pytest.approx(0.0, abs=1e-6) and float(parts["dir"]) < 1e-6
    # focal loss at p = 1/2 by hand: α (1/2)² log 2 per positive, (1 − α)(1/2)² log 2 per negative, / #pos
    npos, nneg = int((labels == 1).sum()), int((labels == 0).sum())
    ref = (0.25 * npos + 0.75 * nneg) * 0.25 * np.log(2.0) / npos
    assert float(parts["cls"]) == pytest.approx(ref, rel=1e-4)
    # a heading error of π costs nothing in the sine term (the direction classifier owns it)
    flipped = outs[1].at[..., 6].add(jnp.pi)
    _, parts2 = T.detection_loss((outs[0], flipped, outs[2]), (labels, reg, dirt))
    assert float(parts2["loc"]) == pytest.approx(0.0, abs=1e-5)


def test_onecycle_schedule():
    peak = 3e-3
    assert T.onecycle_lr(0.0, peak) == pytest.approx(peak / 10)
    assert T.onecycle_lr(0.3, peak) == pytest.approx(peak)
    assert T.onecycle_lr(1.0, peak) == pytest.approx(peak / 1000)
    lrs = [T.onecycle_lr(p, peak) for p in np.linspace(0.3, 1.0, 20)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))


def test_random_layout_and_sample():
    cars, present = jax.jit(jax.vmap(lambda k: D.random_layout(k)))(jax.random.split(jax.random.PRNGKey(0), 64))
    chex.assert_shape(cars.center, (64, D.NUM_CARS, 3))
    chex.assert_shape(present, (64, D.NUM_CARS))
    c, s, y, pr = (np.asarray(x) for x in (cars.center, cars.size, cars.yaw, present))
    assert 2 <= pr.sum(1).max() <= D.NUM_CARS and pr.sum(1).min() >= 1
    # present cars never overlap each other or the ego, and stand on the ground within the layout extent
    pair = jax.jit(jax.vmap(lambda bx: jax.vmap(lambda a: jax.vmap(lambda b: geometry.boxes_overlap(a, b))(bx))(bx)))
    ov = np.asarray(pair(cars))
    both = pr[:, :, None] & pr[:, None, :] & ~np.eye(D.NUM_CARS, dtype=bool)[None]
    assert not np.any(ov & both)
    ego = geometry.ego_box(jnp.zeros(3), __import__("croa_jax").VehicleParams())
    hits_ego = np.asarray(jax.vmap(jax.vmap(lambda b: geometry.boxes_overlap(b, ego)))(cars))
    assert not np.any(hits_ego & pr)
    assert np.all((c[..., 0][pr] >= 4.0) & (c[..., 0][pr] <= 66.0) & (np.abs(c[..., 1][pr]) <= 17.0))
    np.testing.assert_allclose(c[..., 2], s[..., 2] / 2, rtol=1e-6)
    free = np.abs(np.angle(np.exp(1j * y[pr])))
    assert 0.1 < np.mean((free > 0.3) & (free < np.pi - 0.3)) < 0.5  # some cars at arbitrary yaw
    cfg = _tiny_cfg(1)
    pts, valid, gt, lab, ign, npts = _sample_fn()(jax.random.PRNGKey(5))
    r = cfg.lidar.num_rays
    chex.assert_shape(pts, (r, 4))
    chex.assert_shape([valid], (r,))
    chex.assert_shape(gt, (D.NUM_CARS, 7))
    assert not bool(jnp.any(lab & ign))
    assert bool(jnp.all(npts[lab] >= D.MIN_POINTS))
    assert int(npts.sum()) <= int(valid.sum())


def test_catalogue_layouts_change_only_the_sizes():
    keys = jax.random.split(jax.random.PRNGKey(1), 128)
    lay = {p: jax.device_get(jax.jit(jax.vmap(lambda k, p=p: D.random_layout(k, catalogue_fraction=p)))(keys))
           for p in (0.0, 0.5, 1.0)}
    base = jax.device_get(jax.jit(jax.vmap(lambda k: D.random_layout(k)))(keys))
    np.testing.assert_array_equal(lay[0.0][0].size, base[0].size)  # p = 0: the layouts of earlier versions
    np.testing.assert_array_equal(lay[0.0][1], base[1])
    for p, (cars, present) in lay.items():
        chex.assert_shape(cars.size, (128, D.NUM_CARS, 3))
        s = np.asarray(cars.size)[present]
        rel = np.abs(s[:, None, :] / D.VEHICLE_CATALOGUE[None] - 1.0).max(-1)  # (cars, models)
        near = rel.min(-1) < 5 * D.CATALOGUE_JITTER
        if p == 1.0:
            assert near.all()
            counts = np.bincount(rel.argmin(-1), minlength=len(D.VEHICLE_CATALOGUE))
            assert counts.min() > 0.2 * len(s)  # every model is drawn
        elif p == 0.5:  # uniform sizes land within 5 % of a model ~6 % of the time
            assert 0.42 < near.mean() < 0.62, near.mean()
        else:
            assert near.mean() < 0.12
    # positions and headings are those of the uniform-size layout wherever a car is present in both
    both = lay[0.0][1] & lay[1.0][1]
    assert both.mean() > 0.3
    np.testing.assert_array_equal(lay[1.0][0].center[..., :2][both], lay[0.0][0].center[..., :2][both])
    np.testing.assert_array_equal(lay[1.0][0].yaw[both], lay[0.0][0].yaw[both])
    with pytest.raises(ValueError, match="catalogue_fraction"):
        D.random_layout(keys[0], catalogue_fraction=1.5)
    with pytest.raises(ValueError, match="catalogue_fraction"):
        T.TrainConfig(catalogue_fraction=-0.1)


@pytest.mark.timeout(300)
def test_training_starts_from_init_weights(tmp_path):
    init = second.init_params(jax.random.PRNGKey(123), TINY)
    second.save_weights(str(tmp_path / "init"), init, TINY)
    cfg = dataclasses.replace(_tiny_cfg(1), init_weights=str(tmp_path / "init"))
    msgs = []
    out = T.train(cfg, str(tmp_path / "run"), progress=False, log=msgs.append)
    assert any("initialised from" in m for m in msgs)
    flat = lambda t: np.concatenate([np.ravel(a) for a in jax.tree_util.tree_leaves(t)])  # noqa: E731
    moved = np.linalg.norm(flat(out["params"]) - flat(init))
    fresh = np.linalg.norm(flat(second.init_params(jax.random.PRNGKey(0), TINY)) - flat(init))
    assert 0.0 < moved < 0.05 * fresh, (moved, fresh)  # one step from the given weights, not from a new init
    other = dataclasses.replace(TINY, max_detections=8)
    with pytest.raises(ValueError, match="another model configuration"):
        T.train(dataclasses.replace(cfg, model_override=other), str(tmp_path / "run2"), progress=False,
                log=lambda *a: None)
    with pytest.raises(ValueError, match="init_weights"):
        T.TrainConfig(init_weights=str(tmp_path / "missing"))


@pytest.mark.timeout(300)
def test_training_overfits_tiny_dataset_and_resumes(tmp_path):
    steps = 150
    out = T.train(_tiny_cfg(steps), str(tmp_path), progress=False, log=lambda *a: None)
    hist = out["history"]["train_loss"]
    assert len(hist) == steps
    first, last = np.mean(hist[:3]), np.mean(hist[-5:])
    assert first / last >= 10.0, (first, last)
    assert (tmp_path / "loss.png").exists() and (tmp_path / "weights.msgpack").exists()
    cfg_w, _ = second.load_weights(str(tmp_path / "weights"))
    assert cfg_w == TINY
    # resume: a longer run continues from the checkpoint (same compiled step, history kept)
    msgs = []
    out2 = T.train(_tiny_cfg(steps + 5), str(tmp_path), progress=False, log=msgs.append)
    assert any("resumed from step 150" in m for m in msgs)
    assert len(out2["history"]["train_loss"]) == steps + 5
    np.testing.assert_allclose(out2["history"]["train_loss"][:steps], hist, rtol=1e-6)  # restored in order
    assert np.mean(out2["history"]["train_loss"][-5:]) < 2 * last


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as e:
        T.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--num-train", "--catalogue-fraction", "--points-per-ring", "--init-weights", "--eval-catalogue"):
        assert flag in out


def _cached_cfg(epochs, **kw):
    return T.TrainConfig(num_train=2, num_val=0, epochs=epochs, batch_size=2, lr=3e-3, lidar_channels=32,
                         lidar_points_per_ring=512, model_override=TINY, cache=True, **kw)


def test_cache_matches_voxelize_and_flip_mirrors():
    cfg = _cached_cfg(1, flip=True)
    keys, _ = T.split_keys(cfg)
    ds = T.build_cache(cfg, keys, chunk=2, log=lambda *a: None)
    k = ds["idx"].shape[1]
    chex.assert_shape(ds["idx"], (2, k))
    chex.assert_shape(ds["feat"], (2, k, 5))
    chex.assert_shape(ds["gt"], (2, D.NUM_CARS, 7))
    assert k % 256 == 0 and k >= ds["count"].max() > 0
    pts, valid, gt, lab, ign, _ = _sample_fn()(keys[0])
    np.testing.assert_array_equal(ds["gt"][0], np.asarray(gt))
    np.testing.assert_array_equal(ds["labelled"][0], np.asarray(lab))
    dense = jax.jit(lambda i, f, fl: T.dense_bev(i, f, fl, TINY))
    got = dense(ds["idx"][0], ds["feat"][0], jnp.asarray(False))
    ref = second.voxelize(pts, valid, TINY)
    chex.assert_shape(got, ref.shape)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=5e-3)  # float16 storage
    # mirrored: the scan with y → −y voxelised directly (points exactly on a cell edge may move: tiny fraction)
    got_f = np.asarray(dense(ds["idx"][0], ds["feat"][0], jnp.asarray(True)))
    ref_f = np.asarray(second.voxelize(pts * jnp.asarray([1.0, -1.0, 1.0, 1.0])[None, :], valid, TINY))
    bad = np.abs(got_f - ref_f) > 5e-3
    assert np.mean(bad) < 1e-3, np.mean(bad)
    assert np.abs(ref_f).sum() > 0
    # mirrored boxes: footprint vertices are the mirror images of the original ones
    fb = T.flip_boxes(jnp.asarray(ds["gt"][0]), jnp.asarray(True))
    chex.assert_shape(fb, (D.NUM_CARS, 7))
    to_box = lambda a: second._to_box(a)  # noqa: E731
    v0 = np.asarray(jax.vmap(geometry.box_vertices)(to_box(jnp.asarray(ds["gt"][0]))))
    v1 = np.asarray(jax.vmap(geometry.box_vertices)(to_box(fb)))
    for a, b in zip(v0[:, :, :2], v1[:, :, :2]):
        pa, pb = shapely.Polygon(a * np.array([1.0, -1.0])), shapely.Polygon(b)
        assert pa.symmetric_difference(pb).area < 1e-3 * pa.area
    np.testing.assert_array_equal(np.asarray(T.flip_boxes(fb, jnp.asarray(False))), np.asarray(fb))


@pytest.mark.timeout(300)
def test_cached_training_matches_on_the_fly_and_reuses_cache(tmp_path):
    steps = 12
    ref = T.train(_tiny_cfg(steps), str(tmp_path / "fly"), progress=False, log=lambda *a: None)
    msgs = []
    out = T.train(_cached_cfg(steps), str(tmp_path / "cached"), progress=False, log=msgs.append)
    assert (tmp_path / "cached" / T.CACHE_FILE).exists()
    assert not any("loaded" in m for m in msgs)
    # same samples in the same order (no crop, no flip): the loss curve is the on-the-fly one up to float16 input
    np.testing.assert_allclose(out["history"]["train_loss"], ref["history"]["train_loss"], rtol=2e-2)
    assert out["record"]["samples_seen"] == steps * 2
    # a resumed run reads the stored set instead of scanning again
    msgs2 = []
    T.train(_cached_cfg(steps + 2), str(tmp_path / "cached"), progress=False, log=msgs2.append)
    assert any("cache: loaded" in m for m in msgs2) and any("resumed from step 12" in m for m in msgs2)
    with pytest.raises(ValueError, match="flip"):
        T.TrainConfig(flip=True)


def test_crop_focus_windows_contain_a_labelled_car():
    nx, ny, _ = TINY.grid_shape  # 64 × 32 cells
    crop = (16, 16)
    rng = np.random.default_rng(3)
    n = 256
    gt = np.zeros((n, D.NUM_CARS, 7), np.float32)
    gt[..., 0] = rng.uniform(0.0, 25.6, (n, D.NUM_CARS))
    gt[..., 1] = rng.uniform(-6.4, 6.4, (n, D.NUM_CARS))
    lab = rng.uniform(size=(n, D.NUM_CARS)) < 0.2
    lab[:8] = False  # no labelled car: uniform window
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    for focus in (1.0, 0.0):
        off = jax.jit(jax.vmap(lambda k, g, l: T._crop_offsets(k, g, l, TINY, crop, focus)))
        ox, oy = (np.asarray(a) for a in off(keys, jnp.asarray(gt), jnp.asarray(lab)))
        chex.assert_shape([ox, oy], (n,))
        assert np.all(ox % 2 == 0) and np.all(oy % 2 == 0)
        assert np.all((ox >= 0) & (ox <= nx - crop[0]) & (oy >= 0) & (oy <= ny - crop[1]))
        ix, iy = np.floor(gt[..., 0] / 0.4), np.floor((gt[..., 1] + 6.4) / 0.4)
        inside = ((ix >= ox[:, None]) & (ix < ox[:, None] + crop[0]) & (iy >= oy[:, None])
                  & (iy < oy[:, None] + crop[1]) & lab)
        hit = inside.any(axis=1)[lab.any(axis=1)]
        if focus == 1.0:
            assert hit.all()
        else:
            assert 0.2 < hit.mean() < 0.95  # uniform windows miss the cars often
    with pytest.raises(ValueError, match="crop_focus"):
        T.TrainConfig(crop_focus=0.5, cache=True)
