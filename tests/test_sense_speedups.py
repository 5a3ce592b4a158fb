"""The cheaper sensing tick gives the same numbers as the formulation it replaced.

Three changes of the evaluation's per-tick sensing (issue 7) are checked
against the previous formulations, kept here as independent references:

* :func:`croa_jax.second.detect` runs the box / direction heads only at the
  ``pre_nms`` best anchors and computes only the i < j NMS IoUs (unrolled
  greedy pass); the reference is the dense network (every head at every
  cell) followed by the old decode (full K × K IoU matrix, ``fori_loop``),
  and a plain numpy / shapely decode + NMS;
* :func:`croa_jax.metrics.bev_intersection_area` clips in a 4-step
  ``lax.scan``; the reference is the unrolled four clips of before;
* the frame matching uses one clipping for the BEV and 3D IoUs
  (:func:`croa_jax.metrics.pairwise_iou_bev_3d` + :func:`croa_jax.metrics.match_iou`);
  the reference is two :func:`croa_jax.metrics.match_frame` calls.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from croa_jax import lidar_mjx, metrics, scenarios, second
from croa_jax.geometry import box_vertices
from croa_jax.lidar_mjx import LidarConfig
from croa_jax.types import Box


# ----------------------------------------------------------------- references (previous formulations)


def _old_intersection_area(box_a, box_b):
    """The footprint clipping as it was: four unrolled Sutherland–Hodgman stages."""
    origin = box_a.center[:2]
    va = box_vertices(box_a) - origin[None, :]
    vb = box_vertices(box_b) - origin[None, :]
    poly = jnp.zeros((8, 2), va.dtype).at[:4].set(va)
    count = jnp.asarray(4)
    for j in range(4):
        poly, count = metrics._clip_halfplane(poly, count, vb[j], vb[(j + 1) % 4])
    return metrics._polygon_area(poly, count)


def _old_iou(box_a, box_b, mode):
    inter = _old_intersection_area(box_a, box_b)
    if mode == "bev":
        union = box_a.size[0] * box_a.size[1] + box_b.size[0] * box_b.size[1] - inter
    else:
        top = jnp.minimum(box_a.center[2] + 0.5 * box_a.size[2], box_b.center[2] + 0.5 * box_b.size[2])
        bot = jnp.maximum(box_a.center[2] - 0.5 * box_a.size[2], box_b.center[2] - 0.5 * box_b.size[2])
        inter = inter * jnp.maximum(top - bot, 0.0)
        union = jnp.prod(box_a.size) + jnp.prod(box_b.size) - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


def _old_decode(cls, box, dirs, config):
    """second.decode as it was: dense maps, the full K × K IoU matrix, a fori_loop greedy pass."""
    anc = second.anchors(config).reshape(-1, 7)
    logits = cls.reshape(-1)
    logits = jnp.where(jnp.isfinite(logits), logits, -jnp.inf)
    scores, top = jax.lax.top_k(logits, config.pre_nms)
    scores = jax.nn.sigmoid(scores)
    res = box.reshape(-1, 7)[top]
    dir_label = jnp.argmax(dirs.reshape(-1, 2)[top], axis=-1)
    b = second.decode_boxes(res, anc[top])
    rot = second.limit_period(b[:, 6] - config.dir_offset, 0.0, np.pi)
    yaw = second.limit_period(rot + config.dir_offset + np.pi * dir_label.astype(b.dtype), 0.5, 2 * np.pi)
    b = b.at[:, 6].set(yaw)
    finite = jnp.all(jnp.isfinite(b), axis=-1) & jnp.isfinite(scores)
    b = jnp.where(finite[:, None], b, jnp.asarray([1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0], b.dtype)[None, :])
    cand = finite & (scores >= config.score_threshold)
    boxes = Box(center=b[:, :3], size=b[:, 3:6], yaw=b[:, 6])
    iou = jax.vmap(lambda p: jax.vmap(lambda q: _old_iou(p, q, "bev"))(boxes))(boxes)
    k = config.pre_nms
    later = jnp.arange(k)[None, :] > jnp.arange(k)[:, None]
    keep = jax.lax.fori_loop(0, k, lambda i, kp: kp & ~(kp[i] & later[i] & (iou[i] > config.nms_iou)), cand)
    s_out, idx = jax.lax.top_k(jnp.where(keep, scores, -1.0), config.max_detections)
    valid = s_out >= config.score_threshold
    sel = b[idx]
    return Box(center=sel[:, :3], size=sel[:, 3:6], yaw=sel[:, 6]), jnp.where(valid, s_out, 0.0), valid


def _numpy_detections(cls, box, dirs, config):
    """Plain numpy decode + greedy NMS with shapely IoUs (the dense head maps as input)."""
    flat = np.asarray(cls, np.float64).reshape(-1)
    top = np.argsort(-flat, kind="stable")[: config.pre_nms]
    scores = 1.0 / (1.0 + np.exp(-flat[top]))
    anc = np.asarray(second.anchors(config), np.float64).reshape(-1, 7)[top]
    r = np.clip(np.asarray(box, np.float64).reshape(-1, 7)[top], -4, 4)
    da = np.hypot(anc[:, 3], anc[:, 4])
    b = np.c_[r[:, 0] * da + anc[:, 0], r[:, 1] * da + anc[:, 1], r[:, 2] * anc[:, 5] + anc[:, 2],
              np.exp(r[:, 3:6]) * anc[:, 3:6], np.asarray(box).reshape(-1, 7)[top, 6] + anc[:, 6]]
    lab = np.argmax(np.asarray(dirs).reshape(-1, 2)[top], axis=1)
    b[:, 6] = (b[:, 6] - config.dir_offset) % np.pi + config.dir_offset + np.pi * lab

    def poly(x):
        c, s = np.cos(x[6]), np.sin(x[6])
        loc = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * 0.5 * x[3:5]
        return shapely.Polygon(loc @ np.array([[c, s], [-s, c]]) + x[:2])

    kept = []
    for i in np.nonzero(scores >= config.score_threshold)[0]:
        pi = poly(b[i])
        if all(pi.intersection(poly(b[j])).area / pi.union(poly(b[j])).area <= config.nms_iou for j in kept):
            kept.append(i)
    kept = kept[: config.max_detections]
    return b[kept], scores[kept]


# ------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def real_scans():
    """Scans of four jittered multilane scenarios from four points along the road (evaluation lidar)."""
    cfg, params = second.load_pretrained()
    lidar = LidarConfig(points_per_ring=1024)
    sc = scenarios.get_scenario("multilane")(jax.random.PRNGKey(5), 4)
    scene = lidar_mjx.build_scene(sc[0])
    poses = sc.ego + jnp.stack([jnp.asarray([0.0, 12.0, 25.0, 40.0]), jnp.zeros(4), jnp.zeros(4)], -1)
    scan = jax.jit(jax.vmap(lambda s, p: lidar_mjx.scan(scene, s, p, lidar, jax.random.PRNGKey(0))))
    pts, valid = jax.vmap(lidar_mjx.to_point_cloud)(scan(sc, poses))
    return cfg, params, pts, valid


@pytest.fixture(scope="module")
def detections(real_scans):
    """New detect, the dense head maps and the old decode on the same scans (one jitted call each)."""
    cfg, params, pts, valid = real_scans
    new = jax.jit(jax.vmap(lambda p, v: second._detect_jit.__wrapped__(params, p, v, cfg)))(pts, valid)

    def dense(p, v):
        heads = second.SecondNet(cfg).apply(params, second.voxelize(p, v, cfg))
        return heads, _old_decode(*heads, cfg)

    heads, old = jax.jit(jax.vmap(dense))(pts, valid)
    return cfg, new, heads, old


# ----------------------------------------------------------------------------------------- tests


def test_detect_equals_dense_heads_and_full_nms(detections):
    cfg, new, _, (o_boxes, o_scores, o_valid) = detections
    m = cfg.max_detections
    chex.assert_shape([new.scores, new.valid, new.boxes.yaw], (4, m))
    chex.assert_shape([new.boxes.center, new.boxes.size], (4, m, 3))
    assert int(new.valid.sum()) >= 8  # real scans with cars in view
    np.testing.assert_array_equal(np.asarray(new.valid), np.asarray(o_valid))
    np.testing.assert_allclose(np.asarray(new.scores), np.asarray(o_scores), rtol=1e-6, atol=1e-7)
    for f in ("center", "size", "yaw"):
        np.testing.assert_allclose(np.asarray(getattr(new.boxes, f)), np.asarray(getattr(o_boxes, f)),
                                   rtol=1e-5, atol=1e-5)


def test_detect_equals_numpy_shapely_reference(detections):
    cfg, new, (cls, box, dirs), _ = detections
    for s in range(4):
        ref_b, ref_s = _numpy_detections(cls[s], box[s], dirs[s], cfg)
        n = int(new.valid[s].sum())
        assert n == len(ref_s)
        np.testing.assert_allclose(np.asarray(new.scores[s, :n]), ref_s, rtol=1e-5)
        got = np.c_[np.asarray(new.boxes.center[s, :n]), np.asarray(new.boxes.size[s, :n])]
        np.testing.assert_allclose(got, ref_b[:, :6], atol=1e-4)
        yaw_err = np.angle(np.exp(1j * (np.asarray(new.boxes.yaw[s, :n]) - ref_b[:, 6])))
        np.testing.assert_allclose(yaw_err, 0.0, atol=1e-4)


def test_selected_heads_equal_dense_heads(real_scans):
    cfg, params, pts, valid = real_scans
    bev = jax.jit(lambda p, v: second.voxelize(p, v, cfg))(pts[0], valid[0])
    net = second.SecondNet(cfg)
    sel = lambda c: second._top_anchors(c, cfg)  # noqa: E731
    (cls, top, res, dl), (c_d, b_d, d_d) = jax.jit(lambda x: (net.apply(params, x, select=sel),
                                                              net.apply(params, x)))(bev)
    chex.assert_shape(top, (cfg.pre_nms,))
    chex.assert_shape(res, (cfg.pre_nms, 7))
    chex.assert_shape(dl, (cfg.pre_nms, 2))
    np.testing.assert_array_equal(np.asarray(cls), np.asarray(c_d))
    np.testing.assert_allclose(np.asarray(res), np.asarray(b_d).reshape(-1, 7)[np.asarray(top)], rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(dl), np.asarray(d_d).reshape(-1, 2)[np.asarray(top)], rtol=1e-5,
                               atol=1e-6)
    with pytest.raises(ValueError, match="one scan"):
        net.apply(params, bev[None], select=sel)


def test_nms_pairs_table():
    I, J, table = second.nms_suppression_pairs(5)
    chex.assert_shape([I, J], (10,))
    chex.assert_shape(table, (5, 5))
    for i in range(5):
        for j in range(5):
            p = table[i, j]
            assert (p == 10) if j <= i else (I[p], J[p]) == (i, j)


def test_scan_clipping_equals_unrolled_clipping():
    rng = np.random.default_rng(7)
    n = 4000
    def boxes(c, s, y):
        return Box(center=jnp.asarray(c, jnp.float32), size=jnp.asarray(s, jnp.float32),
                   yaw=jnp.asarray(y, jnp.float32))
    a = boxes(np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(-0.5, 0.5, n)], rng.uniform(0.3, 5, (n, 3)),
              rng.uniform(-4, 4, n))
    b = boxes(np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(-0.5, 0.5, n)], rng.uniform(0.3, 5, (n, 3)),
              rng.uniform(-4, 4, n))
    # degenerate pairs: identical, same yaw with a shared edge, contained, a zero-size box
    k = 50
    b = jax.tree_util.tree_map(lambda x, y: x.at[:k].set(y[:k]), b, a)
    shift = a.center.at[:, 0].add(a.size[:, 0] * jnp.cos(a.yaw)).at[:, 1].add(a.size[:, 0] * jnp.sin(a.yaw))
    b = Box(center=b.center.at[k:2 * k].set(shift[k:2 * k]), size=b.size.at[k:2 * k].set(a.size[k:2 * k]),
            yaw=b.yaw.at[k:2 * k].set(a.yaw[k:2 * k]))
    b = Box(center=b.center.at[2 * k:3 * k].set(a.center[2 * k:3 * k]),
            size=b.size.at[2 * k:3 * k].set(0.5 * a.size[2 * k:3 * k]), yaw=b.yaw.at[2 * k:3 * k].set(a.yaw[2 * k:3 * k]))
    b = Box(center=b.center, size=b.size.at[3 * k:4 * k].set(0.0), yaw=b.yaw)

    def both(a, b):
        new = (jax.vmap(metrics.iou_bev)(a, b), jax.vmap(metrics.iou_3d)(a, b), jax.vmap(metrics.iou_bev_3d)(a, b))
        old = (jax.vmap(lambda p, q: _old_iou(p, q, "bev"))(a, b), jax.vmap(lambda p, q: _old_iou(p, q, "3d"))(a, b))
        return new, old

    (bev, v3, (bev2, v32)), (o_bev, o_3d) = jax.jit(both)(a, b)
    chex.assert_shape([bev, v3, bev2, v32], (n,))
    assert 0.1 < float(jnp.mean(o_bev > 0)) < 0.95
    # the same arithmetic in a loop: equal to float rounding (bit-equal on XLA:CPU), except on the zero-size
    # boxes (3k:4k), where the old formulation's union rounded to a tiny positive number and gave IoUs far
    # above 1, and metrics now clamps the intersection (IoU 0)
    proper = np.ones(n, bool)
    proper[3 * k:4 * k] = False
    np.testing.assert_allclose(np.asarray(bev)[proper], np.asarray(o_bev)[proper], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(v3)[proper], np.asarray(o_3d)[proper], rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(bev)[~proper], 0.0)
    np.testing.assert_array_equal(np.asarray(v3)[~proper], 0.0)
    np.testing.assert_array_equal(np.asarray(bev2), np.asarray(bev))
    np.testing.assert_array_equal(np.asarray(v32), np.asarray(v3))
    np.testing.assert_allclose(np.asarray(bev[:k]), 1.0, atol=1e-5)  # float32
    np.testing.assert_allclose(np.asarray(bev[k:2 * k]), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(bev[2 * k:3 * k]), 0.25, atol=1e-5)


def test_match_iou_equals_two_match_frames(detections):
    cfg, new, _, _ = detections
    rng = np.random.default_rng(3)
    # ground truth: perturbed copies of some detections (so some match at 0.7) plus far boxes
    g = 7
    gt = Box(center=new.boxes.center[:, :g] + jnp.asarray(rng.normal(0, 0.3, (4, g, 3)), jnp.float32),
             size=new.boxes.size[:, :g], yaw=new.boxes.yaw[:, :g])
    gt_valid = jnp.asarray(rng.uniform(size=(4, g)) < 0.8)

    def one(db, ds, dv, gb, gv):
        ib, i3 = metrics.pairwise_iou_bev_3d(db, gb)
        fast = metrics.match_iou(ib, ds, dv, gv, 0.7), metrics.match_iou(i3, ds, dv, gv, 0.7)
        ref = (metrics.match_frame(db, ds, dv, gb, gv, 0.7, "bev"), metrics.match_frame(db, ds, dv, gb, gv, 0.7, "3d"))
        return ib, fast, ref

    ib, fast, ref = jax.jit(jax.vmap(one))(new.boxes, new.scores, new.valid, gt, gt_valid)
    chex.assert_shape(ib, (4, cfg.max_detections, g))
    chex.assert_trees_all_equal(fast, ref)
    assert int(jnp.sum(fast[0][0] >= 0)) >= 4  # some detections do match


@pytest.mark.parametrize("B,chunks", [(7, 3), (8, 4), (3, 5)])
def test_chunks_strategy_equals_vmap_for_active_runs_and_skips_empty_chunks(B, chunks):
    from croa_jax import evaluation

    def fn(x, y):  # a per-run function with a pytree output
        return {"a": jnp.sin(x) * y[0], "b": y + x}

    def skip(x, y):
        return {"a": jnp.full((), -7.0), "b": jnp.zeros_like(y)}

    rng = np.random.default_rng(B)
    x = jnp.asarray(rng.normal(size=B), jnp.float32)
    y = jnp.asarray(rng.normal(size=(B, 2)), jnp.float32)
    masks = np.array([rng.uniform(size=B) < p for p in (0.0, 0.3, 0.6, 1.0)])
    f = jax.jit(evaluation.batch_over_runs(fn, skip, "chunks", chunks))  # one compilation, a real lax.cond
    outs = [f(jnp.asarray(m), x, y) for m in masks]
    out = jax.tree_util.tree_map(lambda *o: jnp.stack(o), *outs)
    ref = jax.vmap(fn)(x, y)
    chex.assert_shape(out["a"], (4, B))
    chex.assert_shape(out["b"], (4, B, 2))
    for i, m in enumerate(masks):
        np.testing.assert_array_equal(np.asarray(out["a"][i])[m], np.asarray(ref["a"])[m])
        np.testing.assert_array_equal(np.asarray(out["b"][i])[m], np.asarray(ref["b"])[m])
        # runs of a chunk without an active run get skip's output; the others fn's (active first, batch order)
        c = -(-B // min(chunks, B))
        order = np.argsort(~m, kind="stable")
        skipped_sorted = np.array([not m[order[k // c * c:(k // c + 1) * c]].any() for k in range(B)])
        skipped = np.empty(B, bool)
        skipped[order] = skipped_sorted
        np.testing.assert_array_equal(np.asarray(out["a"][i])[skipped], -7.0)
        np.testing.assert_array_equal(np.asarray(out["a"][i])[~skipped], np.asarray(ref["a"])[~skipped])
    assert np.asarray(out["a"][0] == -7.0).all()  # nobody active: every chunk skipped
    with pytest.raises(ValueError, match="chunks"):
        evaluation.EvaluationConfig(strategy="chunks", chunks=0)


@pytest.mark.timeout(300)
def test_chunks_strategy_evaluation_equals_map_strategy():
    """The whole loop with "chunks" (one run per sensing chunk, so an ended run's chunk is skipped; the planner
    vmapped) equals "map".

    Oracle perception without the detector keeps the two compilations cheap; the batching code is the same.
    """
    import dataclasses

    from croa_jax import evaluation

    key = jax.random.PRNGKey(0)
    sc = scenarios.get_scenario("multilane")(jax.random.split(key)[0], 2)
    d0 = np.linalg.norm(np.asarray(sc.target.center[:, :2]) - np.asarray(sc.ego[:, :2]), axis=1)
    base = evaluation.EvaluationConfig(time_limit=0.9, lidar=LidarConfig(points_per_ring=256), n_boot=10,
                                       n_boot_ap=0, reach_distance=float(d0.min() - 1.0), chunks=2,
                                       perception="oracle", run_detector=False)
    res = {s: evaluation.evaluate(key, ("pf",), 2, dataclasses.replace(base, strategy=s))["methods"]["pf"]
           for s in ("map", "chunks")}
    ref, got = res["map"]["frames"], res["chunks"]["frames"]
    act = ref["active"]
    assert not act.all() and act[:, 0].all()  # one run ends within the 0.9 s, and its chunk is then skipped
    np.testing.assert_array_equal(got["active"], act)
    for k in res["map"]["runs"]:
        np.testing.assert_array_equal(res["chunks"]["runs"][k], res["map"]["runs"][k], err_msg=k)
    for k in (k for k in ref if np.ndim(ref[k]) >= 2):
        np.testing.assert_allclose(got[k][act], ref[k][act], rtol=1e-5, atol=1e-5, err_msg=k)


def test_memory_merge_of_the_candidates_equals_merge_of_all_detections():
    """The loop merges only the max_candidates best detections (the others are never usable): same memory."""
    from croa_jax import perception

    tcfg = perception.TrackerConfig()
    rng = np.random.default_rng(11)
    D, S, n = 32, 6, tcfg.max_candidates
    mem = perception.init_memory(S)
    boxes = Box(center=jnp.asarray(np.c_[rng.uniform(0, 30, (D, 2)), np.full(D, 0.8)], jnp.float32),
                size=jnp.asarray(np.tile([4.5, 1.9, 1.6], (D, 1)), jnp.float32),
                yaw=jnp.asarray(rng.uniform(-0.2, 0.2, D), jnp.float32))
    scores = jnp.asarray(np.sort(rng.uniform(0.3, 0.9, D))[::-1].copy(), jnp.float32)

    def both(mem, boxes, usable, scores):
        return (perception.update_memory(mem, boxes, usable, scores, 1.0, tcfg),
                perception.update_memory(mem, boxes[:n], usable[:n], scores[:n], 1.0, tcfg))

    f = jax.jit(both)
    for step in range(3):  # a few frames, so that matches, refreshes and new slots all happen
        usable = jnp.asarray(np.r_[rng.uniform(size=n) < 0.8, np.zeros(D - n, bool)])
        jitter = jnp.asarray(np.c_[rng.normal(0, 0.3, (D, 2)), np.zeros(D)], jnp.float32)
        full, cut = f(mem, boxes.replace(center=boxes.center + jitter), usable, scores)
        chex.assert_trees_all_equal(full, cut)
        mem = full
    assert int(jnp.sum(mem.hits > 1)) >= 1 and int(jnp.sum(mem.hits > 0)) >= 3


def test_profile_two_stage_top_k_equals_top_anchors():
    """The alternative selection that benchmarks/profile_sense.py times on the GPU picks the same anchors."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "profile_sense.py"
    spec = importlib.util.spec_from_file_location("profile_sense", path)
    prof = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prof)
    cfg = second.SMALL
    cls = jax.random.normal(jax.random.PRNGKey(0), (3,) + cfg.grid_shape[:2] + (cfg.num_anchors_per_cell,))
    cls = cls.at[:, 3:5].set(1.0).at[0, 7, 7, 0].set(jnp.nan)  # ties across rows, a NaN
    f = jax.jit(jax.vmap(lambda c: (second._top_anchors(c, cfg), prof.top_k_two_stage(c, cfg.pre_nms))))
    a, b = f(cls)
    chex.assert_shape(b, (3, cfg.pre_nms))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
