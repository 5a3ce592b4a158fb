"""Tests of croa_jax.metrics: rotated IoU against shapely, AP_R40 against hand
values and against an independent KITTI-protocol reference written here."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from croa_jax import metrics as M
from croa_jax.types import Box


def _np_box(c, s, y):
    return Box(center=jnp.asarray(np.asarray(c, float)), size=jnp.asarray(np.asarray(s, float)),
               yaw=jnp.asarray(np.asarray(y, float)))


def _random_boxes(rng, n):
    c = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(-0.5, 0.5, n)]
    return _np_box(c, rng.uniform(0.3, 5.0, (n, 3)), rng.uniform(-4, 4, n))


def _shapely_corners(c, s, yaw):
    """Footprint polygon from first principles (not croa_jax.geometry)."""
    l, w = s[0] / 2, s[1] / 2
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local = np.array([[l, w], [-l, w], [-l, -w], [l, -w]])
    return Polygon(local @ R.T + c[:2])


def _ref_iou(ca, sa, ya, cb, sb, yb, mode):
    pa, pb = _shapely_corners(ca, sa, ya), _shapely_corners(cb, sb, yb)
    inter = pa.intersection(pb).area
    if mode == "bev":
        return inter / (pa.area + pb.area - inter)
    zo = max(0.0, min(ca[2] + sa[2] / 2, cb[2] + sb[2] / 2) - max(ca[2] - sa[2] / 2, cb[2] - sb[2] / 2))
    vi = inter * zo
    return vi / (np.prod(sa) + np.prod(sb) - vi)


def _ref_iou_vectorised(a, b):
    """BEV and 3D IoU of paired box arrays with shapely's vectorised polygons."""
    def polys(box):
        c, sz, y = (np.asarray(x, float) for x in (box.center, box.size, box.yaw))
        l, w = sz[:, 0] / 2, sz[:, 1] / 2
        local = np.stack([np.c_[l, w], np.c_[-l, w], np.c_[-l, -w], np.c_[l, -w]], axis=1)  # (n, 4, 2)
        cs, sn = np.cos(y)[:, None], np.sin(y)[:, None]
        xy = np.stack([cs * local[..., 0] - sn * local[..., 1], sn * local[..., 0] + cs * local[..., 1]], -1)
        return shapely.polygons(xy + c[:, None, :2]), c, sz
    pa, ca, sa = polys(a)
    pb, cb, sb = polys(b)
    inter = shapely.area(shapely.intersection(pa, pb))
    bev = inter / (shapely.area(pa) + shapely.area(pb) - inter)
    zo = np.maximum(0.0, np.minimum(ca[:, 2] + sa[:, 2] / 2, cb[:, 2] + sb[:, 2] / 2)
                    - np.maximum(ca[:, 2] - sa[:, 2] / 2, cb[:, 2] - sb[:, 2] / 2))
    vi = inter * zo
    return bev, vi / (sa.prod(1) + sb.prod(1) - vi)


def test_rotated_iou_matches_shapely(x64):
    rng = np.random.default_rng(0)
    n = 1500
    a, b = _random_boxes(rng, n), _random_boxes(rng, n)
    # some identical pairs, some sharing an edge / axis-aligned, some disjoint
    b = jax.tree_util.tree_map(lambda x, y: x.at[:100].set(y[:100]), b, a)
    f = jax.jit(lambda a, b: (jax.vmap(M.iou_bev)(a, b), jax.vmap(M.iou_3d)(a, b)))
    bev, v3 = f(a, b)
    chex.assert_shape([bev, v3], (n,))
    ref_bev, ref_3d = _ref_iou_vectorised(a, b)
    assert 0.1 < np.mean(ref_bev > 0) < 0.95  # the random set mixes overlapping and disjoint pairs
    np.testing.assert_allclose(np.asarray(bev), ref_bev, atol=1e-5)
    np.testing.assert_allclose(np.asarray(v3), ref_3d, atol=1e-5)
    np.testing.assert_allclose(np.asarray(bev[:100]), 1.0, atol=1e-9)
    # pairwise matrix agrees with the per-pair function
    pw = M.pairwise_iou(a[:5], b[:7], "bev")
    chex.assert_shape(pw, (5, 7))
    np.testing.assert_allclose(np.asarray(pw[2, 2]), np.asarray(bev[2]), atol=1e-12)


def test_rotated_iou_float32_accuracy():
    rng = np.random.default_rng(1)
    a = _random_boxes(rng, 500)
    shift = _np_box(np.asarray(a.center) + rng.normal(0, 0.2, (500, 3)), np.asarray(a.size) * 1.05,
                    np.asarray(a.yaw) + 0.1)
    far = jax.tree_util.tree_map(lambda x: x, a)
    far = Box(center=far.center + jnp.array([[60.0, 10.0, 0.0]]), size=far.size, yaw=far.yaw)
    sh = Box(center=shift.center + jnp.array([[60.0, 10.0, 0.0]]), size=shift.size, yaw=shift.yaw)
    got = np.asarray(jax.jit(jax.vmap(M.iou_bev))(far.__class__(
        center=far.center.astype(jnp.float32), size=far.size.astype(jnp.float32), yaw=far.yaw.astype(jnp.float32)),
        Box(center=sh.center.astype(jnp.float32), size=sh.size.astype(jnp.float32), yaw=sh.yaw.astype(jnp.float32))))
    ref, _ = _ref_iou_vectorised(far, sh)
    np.testing.assert_allclose(got, ref, atol=2e-5)


def test_iou_degenerate_boxes_stay_in_unit_interval():
    """A zero-size box (length, width or both 0) has IoU 0 with anything, itself included; the clipped
    intersection's rounding must not push a ratio out of [0, 1] (before the clamp it gave small positive
    IoUs here, and values far above 1 in other degenerate pairs)."""
    rng = np.random.default_rng(3)
    n = 400
    a = _random_boxes(rng, n)
    size = np.asarray(a.size).copy()
    size[: n // 3, 0] = 0.0
    size[n // 3: 2 * n // 3, 1] = 0.0
    size[2 * n // 3:, :2] = 0.0
    zero = Box(center=a.center.astype(jnp.float32), size=jnp.asarray(size, jnp.float32), yaw=a.yaw.astype(jnp.float32))
    near = Box(center=zero.center + jnp.asarray(rng.normal(0, 0.3, (n, 3)), jnp.float32),
               size=jnp.asarray(rng.uniform(0.0, 5.0, (n, 3)), jnp.float32), yaw=jnp.asarray(rng.uniform(-4, 4, n), jnp.float32))
    f = jax.jit(jax.vmap(lambda p, q: (M.iou_bev(p, q), M.iou_3d(p, q), *M.iou_bev_3d(p, q))))
    for other in (zero, near):
        outs = [np.asarray(o) for o in f(zero, other)]
        chex.assert_shape(outs, (n,))
        for o in outs:
            assert np.all(np.isfinite(o)) and np.all(o >= 0.0) and np.all(o <= 1.0), float(np.max(o))
            np.testing.assert_array_equal(o, 0.0)  # a zero-area footprint overlaps nothing
    # identical proper boxes: exactly 1 after the clamp, not 1 + rounding
    b = Box(center=a.center.astype(jnp.float32), size=a.size.astype(jnp.float32), yaw=a.yaw.astype(jnp.float32))
    same = [np.asarray(o) for o in f(b, b)]
    for o in same:
        assert np.all(o <= 1.0)
        np.testing.assert_allclose(o, 1.0, atol=1e-5)


# ----------------------------------------------------------------- hand cases


def _frame_gt(boxes, levels):
    return {"boxes": boxes, "levels": np.asarray(levels)}


def _frame_det(boxes, scores, valid=None):
    n = len(np.asarray(scores))
    return {"boxes": boxes, "scores": np.asarray(scores, float),
            "valid": np.ones(n, bool) if valid is None else np.asarray(valid)}


CARS = _np_box([[10.0, 0.0, -1.0], [20.0, 4.0, -1.0]], [[3.9, 1.6, 1.5], [4.2, 1.8, 1.6]], [0.1, -0.4])


@pytest.mark.parametrize("mode", ["bev", "3d"])
def test_ap_perfect_detections_is_100(mode):
    gts = [_frame_gt(CARS, [0, 1]) for _ in range(3)]
    dets = [_frame_det(CARS, [0.9, 0.3]), _frame_det(CARS, [0.5, 0.8]), _frame_det(CARS, [0.7, 0.6])]
    ap, curve = M.ap_r40(dets, gts, "moderate", 0.7, mode, return_curve=True)
    chex.assert_shape(curve, (41,))
    assert ap == pytest.approx(100.0)


def test_ap_all_misses_is_0():
    gts = [_frame_gt(CARS, [0, 1]) for _ in range(2)]
    missed = Box(center=CARS.center + jnp.array([[3.0, 0.0, 0.0]]), size=CARS.size, yaw=CARS.yaw)
    dets = [_frame_det(missed, [0.9, 0.8]) for _ in range(2)]
    assert M.ap_r40(dets, gts, "moderate") == 0.0
    # no detections at all: also 0
    empty = [_frame_det(CARS, [0.1, 0.1], valid=[False, False]) for _ in range(2)]
    assert M.ap_r40(empty, gts, "hard") == 0.0


def test_ap_one_of_two_found_at_full_precision():
    # recall reaches 1/2 at precision 1: p(k/40) = 1 for k = 1..20, 0 for k > 20 → 20/40 = 50 %
    gts = [_frame_gt(CARS, [1, 1])]
    dets = [_frame_det(CARS[:1], [0.9])]
    assert M.ap_r40(dets, gts, "moderate") == pytest.approx(50.0)
    # one of three found: k/40 ≤ 1/3 ⇔ k ≤ 13 → 13/40 = 32.5 %
    three = _np_box([[10, 0, -1], [20, 4, -1], [30, -4, -1]], [[4, 1.7, 1.5]] * 3, [0, 0, 0])
    assert M.ap_r40([_frame_det(three[:1], [0.5])], [_frame_gt(three, [0, 0, 0])], "easy") == pytest.approx(32.5)


def test_ap_false_positive_ranked_first():
    # FP at 0.95 then the TP at 0.9: thresholds give (P, R) = (0, 0) and (1/2, 1) → p(r) = 1/2 for all r > 0 → 50 %
    gts = [_frame_gt(CARS[:1], [0])]
    fp = Box(center=CARS.center[:1] + jnp.array([[0.0, 6.0, 0.0]]), size=CARS.size[:1], yaw=CARS.yaw[:1])
    boxes = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), fp, CARS[:1])
    assert M.ap_r40([_frame_det(boxes, [0.95, 0.9])], gts, "easy") == pytest.approx(50.0)
    # ... and ranked last it costs nothing
    assert M.ap_r40([_frame_det(boxes, [0.1, 0.9])], gts, "easy") == pytest.approx(100.0)


def test_ap_ignored_ground_truth_and_difficulty():
    # second car is 'hard' only: at moderate its detection is neither TP nor FP
    gts = [_frame_gt(CARS, [1, 2])]
    dets = [_frame_det(CARS, [0.5, 0.9])]
    assert M.ap_r40(dets, gts, "moderate") == pytest.approx(100.0)
    assert M.ap_r40(dets, gts, "hard") == pytest.approx(100.0)
    # at easy nothing counts: no ground truth → 0 by convention
    assert M.ap_r40(dets, gts, "easy") == 0.0
    # an unmatched detection flagged harder than the difficulty is ignored, not a FP
    far = Box(center=CARS.center + jnp.array([[0.0, 6.0, 0.0]]), size=CARS.size, yaw=CARS.yaw)
    boxes = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), CARS[:1], far[:1])
    d = _frame_det(boxes, [0.5, 0.9])
    assert M.ap_r40([d], [_frame_gt(CARS[:1], [1])], "moderate") == pytest.approx(50.0)
    d["levels"] = np.array([1, 3])
    assert M.ap_r40([d], [_frame_gt(CARS[:1], [1])], "moderate") == pytest.approx(100.0)


def test_iou_threshold_is_strict_and_modes_differ():
    gt = _np_box([[10.0, 0.0, 0.0]], [[4.0, 2.0, 1.5]], [0.0])
    # BEV IoU = 0.75 (shift 4/7 m along x: inter 4-d over 4+d with l=4 → d = 4/7), z shifted so 3D IoU < 0.7
    d = 4.0 / 7.0
    det = _np_box([[10.0 + d, 0.0, 0.3]], [[4.0, 2.0, 1.5]], [0.0])
    assert float(M.iou_bev(gt[0], det[0])) == pytest.approx(0.75)
    args = ([_frame_det(det, [0.5])], [_frame_gt(gt, [0])], "easy")
    assert M.ap_r40(*args, iou_threshold=0.7, mode="bev") == pytest.approx(100.0)
    assert M.ap_r40(*args, iou_threshold=0.7, mode="3d") == 0.0
    assert M.ap_r40(*args, iou_threshold=0.75 + 1e-6, mode="bev") == 0.0


def test_difficulty_levels_virtual_camera():
    cam = M.VirtualCamera(position=(0.0, 0.0, 0.0))
    # a 1.5 m tall car centred at the camera height, d metres ahead: height ≈ f·1.5/(d − l/2)
    boxes = _np_box([[20.0, 0.0, 0.0], [35.0, 0.0, 0.0], [60.0, 0.0, 0.0], [20.0, 0.0, 0.0], [3.0, 8.0, 0.0]],
                    [[4.0, 1.7, 1.5]] * 5, [0.0] * 5)
    h, tr = jax.jit(jax.vmap(lambda b: M.image_box(b, cam)))(boxes)
    chex.assert_shape([h, tr], (5,))
    np.testing.assert_allclose(np.asarray(h[:3]), 721.5377 * 1.5 / (np.array([20, 35, 60]) - 2.0), rtol=1e-5)
    assert float(tr[0]) == pytest.approx(0.0) and float(tr[4]) > 0.5  # the last one is mostly out of view
    vis = np.array([1.0, 1.0, 1.0, 0.5, 1.0])
    lv = M.box_levels(boxes, vis, cam)
    chex.assert_shape(lv, (5,))
    # 20 m: 60 px, visible → easy; 35 m: 32 px → moderate; 60 m: 19 px → none; half occluded → moderate
    np.testing.assert_array_equal(np.asarray(lv[:4]), [0, 1, 3, 1])
    np.testing.assert_array_equal(np.asarray(M.occlusion_level(jnp.array([1.0, 0.8, 0.5, 0.1, 0.0]))), [0, 0, 1, 2, 3])


def test_ap_bad_input():
    gts = [_frame_gt(CARS, [0, 0])]
    dets = [_frame_det(CARS, [0.5, 0.4])]
    with pytest.raises(ValueError, match="frames"):
        M.ap_r40(dets, gts + gts)
    with pytest.raises(ValueError, match="difficulty"):
        M.ap_r40(dets, gts, "medium")
    with pytest.raises(ValueError, match="mode"):
        M.ap_r40(dets, gts, "easy", mode="2d")
    with pytest.raises(ValueError, match="levels"):
        M.ap_r40(dets, [{"boxes": CARS}])
    bad = _frame_det(Box(center=CARS.center.at[0, 0].set(jnp.nan), size=CARS.size, yaw=CARS.yaw), [0.5, 0.4])
    with pytest.raises(ValueError, match="non-finite"):
        M.ap_r40([bad], gts)
    # an invalid (masked) NaN detection is fine
    bad["valid"] = np.array([False, True])
    assert 0.0 <= M.ap_r40([bad], gts, "easy") <= 100.0


# ------------------------------------------------- independent KITTI reference


def _reference_ap(dets, gts, diff, thr, mode):
    """KITTI protocol from its definition: per score threshold, per frame, each
    counted ground truth takes the highest-overlap unassigned detection above
    the threshold (KITTI's compute_statistics with compute_fp); then AP_R40 =
    mean over k = 1..40 of max precision at recall ≥ k/40. IoU via shapely."""
    all_scores = np.unique(np.concatenate([d["scores"][d["valid"]] for d in dets]))[::-1]
    num_gt = sum(int(np.sum(g["levels"] <= diff)) for g in gts)
    if num_gt == 0:
        return 0.0
    ious = []
    for d, g in zip(dets, gts):
        nd, ng = len(d["scores"]), len(g["levels"])
        ii, jj = np.meshgrid(np.arange(nd), np.arange(ng), indexing="ij")
        rep = lambda box, idx: Box(*(np.asarray(x)[idx.ravel()] for x in (box.center, box.size, box.yaw)))
        bev, v3 = _ref_iou_vectorised(rep(d["boxes"], ii), rep(g["boxes"], jj)) if nd * ng else (np.zeros(0),) * 2
        ious.append((bev if mode == "bev" else v3).reshape(nd, ng))
    P, R = [], []
    for t in all_scores:
        tp = fp = 0
        for d, g, m in zip(dets, gts, ious):
            active = d["valid"] & (d["scores"] >= t)
            det_lv = d.get("levels", np.zeros(len(active), int))
            assigned = np.zeros(len(active), bool)
            for j in range(len(g["levels"])):
                cand = np.where(active & ~assigned & (m[:, j] > thr), m[:, j], -1.0)
                best_i = int(np.argmax(cand)) if cand.size and cand.max() > thr else -1
                if best_i >= 0:
                    assigned[best_i] = True
                    if g["levels"][j] <= diff:
                        tp += 1
            fp += int(np.sum(active & ~assigned & (det_lv <= diff)))
        P.append(tp / max(tp + fp, 1))
        R.append(tp / num_gt)
    P, R = np.array(P), np.array(R)
    total = 0.0
    for k in range(1, 41):
        sel = R >= k / 40 - 1e-12
        total += P[sel].max() if np.any(sel) else 0.0
    return 100.0 * total / 40


def _random_set(rng, n_frames=8, max_gt=6, max_det=8):
    dets, gts = [], []
    for _ in range(n_frames):
        ng = int(rng.integers(0, max_gt + 1))
        slots = rng.permutation(12)[:ng]  # 12 grid slots 8 m apart: ground truths never overlap
        gc = np.c_[(slots % 4) * 8.0 + rng.uniform(-1, 1, ng), (slots // 4) * 8.0 + rng.uniform(-1, 1, ng),
                   rng.uniform(-1, 0, ng)]
        gs = np.c_[rng.uniform(3.5, 5, ng), rng.uniform(1.5, 2, ng), rng.uniform(1.3, 1.9, ng)]
        gy = rng.uniform(-np.pi, np.pi, ng)
        nd = int(rng.integers(0, max_det + 1))
        src = rng.integers(0, max(ng, 1), nd)
        noise = rng.uniform(0.0, 0.6)
        if ng:
            dc = gc[src] + rng.normal(0, noise * 0.5, (nd, 3))
            ds = gs[src] * np.exp(rng.normal(0, noise * 0.15, (nd, 3)))
            dy = gy[src] + rng.normal(0, noise * 0.2, nd)
        else:
            dc, ds, dy = np.zeros((nd, 3)), np.ones((nd, 3)) * 4, np.zeros(nd)
        fp = rng.random(nd) < 0.25  # pure false positives somewhere else
        dc[fp] = np.c_[rng.uniform(-5, 30, fp.sum()), rng.uniform(-5, 20, fp.sum()), rng.uniform(-1, 0, fp.sum())]
        g_lv = rng.integers(0, 4, ng)
        # a detection's level is a function of its own box (image height), so copies of one car share it
        d_lv = np.where(fp, rng.integers(0, 4, nd), g_lv[src] if ng else 0)
        dets.append({"boxes": _np_box(dc.reshape(nd, 3), ds.reshape(nd, 3), dy.reshape(nd)),
                     "scores": rng.random(nd), "valid": rng.random(nd) < 0.9, "levels": d_lv})
        gts.append({"boxes": _np_box(gc.reshape(ng, 3), gs.reshape(ng, 3), gy.reshape(ng)), "levels": g_lv})
    return dets, gts


def test_ap_matches_independent_kitti_reference(x64):
    rng = np.random.default_rng(42)
    cases = [("moderate", 1, 0.7, "bev"), ("hard", 2, 0.7, "3d"), ("easy", 0, 0.5, "bev")]
    aps, refs = [], []
    for s in range(200):
        name, d, thr, mode = cases[s % 3]
        dets, gts = _random_set(rng)
        aps.append(M.ap_r40(dets, gts, name, thr, mode))
        refs.append(_reference_ap(dets, gts, d, thr, mode))
    aps, refs = np.array(aps), np.array(refs)
    assert np.std(refs) > 5.0 and np.mean((refs > 0) & (refs < 100)) > 0.5  # non-trivial sets
    np.testing.assert_allclose(aps, refs, atol=0.1)


def test_weighted_precision_points_equal_repeating_the_detections():
    rng = np.random.default_rng(4)
    m, n = 60, 12
    scores = np.round(rng.uniform(size=m), 1)  # many ties
    is_tp = rng.uniform(size=m) < 0.4
    is_fp = ~is_tp & (rng.uniform(size=m) < 0.8)
    w = rng.integers(0, 4, size=(n, m)).astype(float)
    w[0] = 0.0  # an empty set: all zeros
    num_gt = rng.integers(0, 30, size=n)
    num_gt[1] = 0  # no ground truth: all zeros
    curves = M.precision_recall_points(scores, is_tp, is_fp, num_gt, weights=w)
    chex.assert_shape(curves, (n, M.NUM_RECALL_POINTS))
    for r in range(n):
        k = w[r].astype(int)
        ref = M.precision_recall_points(np.repeat(scores, k), np.repeat(is_tp, k), np.repeat(is_fp, k), int(num_gt[r]))
        np.testing.assert_array_equal(curves[r], ref)
    np.testing.assert_array_equal(curves[0], 0.0)
    np.testing.assert_array_equal(curves[1], 0.0)
    assert curves[2:].max() > 0
    with pytest.raises(ValueError, match="weights must be"):
        M.precision_recall_points(scores, is_tp, is_fp, num_gt, weights=w[:, :-1])
