"""Detection metrics: rotated BEV / 3D IoU, greedy matching and KITTI-style AP_R40.

Notation (SPEC §9, paper Table 1): boxes are :class:`~croa_jax.types.Box`
(centre x, y, z; size l, w, h; yaw) in one common frame (the ego / lidar frame
of each scan: x forward, y left, z up). ``IoU_bev`` is the area of the
intersection of the two rotated footprints over the area of their union;
``IoU_3d`` multiplies the footprint intersection by the overlap of the two
height intervals ``[z - h/2, z + h/2]`` and divides by the union volume.

Rotated IoU
    Sutherland–Hodgman clipping of footprint A (4 vertices, counter-clockwise)
    by the four half-planes of footprint B, in fixed-size buffers: clipping a
    convex polygon by a half-plane adds at most one vertex, so the intersection
    of two quadrilaterals has at most 8 vertices and every stage fits an
    8-slot buffer with a vertex count (the four clips are one 4-step
    ``lax.scan``, so the clipping is compiled once). The area is the shoelace formula.
    Coordinates are shifted to A's centre first (float32 cancellation).
    :func:`iou_bev` / :func:`iou_3d` take one pair; :func:`pairwise_iou`
    vmaps them over two box sets; :func:`iou_bev_3d` / :func:`pairwise_iou_bev_3d`
    give both from one clipping (the same values).

AP_R40 (Simonelli et al., "Disentangling monocular 3D object detection",
ICCV 2019; the KITTI benchmark's metric since 2019)
    Per frame, detections are matched greedily in descending score order to
    the unmatched ground-truth box of highest IoU, if that IoU is
    ``> iou_threshold`` (KITTI uses a strict ``>``). Over all frames the
    detections are sorted by score; at every distinct score threshold τ
    ``precision(τ) = TP / (TP + FP)`` and ``recall(τ) = TP / N_gt`` with
    ``N_gt`` the number of non-ignored ground-truth boxes. The interpolated
    precision at recall r is ``p(r) = max {precision(τ) : recall(τ) ≥ r}``
    (0 when no threshold reaches r); it is reported at the 41 recall points
    r_k = k / 40, k = 0 … 40, and

        AP_R40 = 100 · (1 / 40) · Σ_{k=1}^{40} p(k / 40)       (recall 0 excluded).

    This is the definition evaluated exactly. KITTI's devkit
    (``get_thresholds`` in ``eval.py``) instead samples 41 score thresholds
    whose recall is the nearest to k / 40, which converges to the same value
    when ``N_gt`` is large (≫ 40) but is biased for small ``N_gt``.

    Ignored boxes follow KITTI's ``clean_data`` / ``compute_statistics``: a
    ground-truth box outside the evaluated difficulty is *ignored*: a detection
    matched to it counts neither as TP nor FP, and it is not a miss. A
    detection may carry a difficulty level too (its own image height); an
    unmatched detection whose level is harder than the evaluated difficulty is
    ignored instead of being a false positive (KITTI's ``ignored_det == 1``).
    Because ground-truth cars do not overlap, at IoU thresholds ≥ 0.5 a
    detection can match at most one ground-truth box, and greedy matching in
    score order gives, at every threshold, the same TP / FP counts as KITTI's
    per-threshold "highest-overlap detection for each ground truth" matching.

KITTI difficulty levels and how the simulator maps to them
    KITTI defines, for a car: easy = 2-D box height ≥ 40 px, occlusion level
    0, truncation ≤ 0.15; moderate = height ≥ 25 px, occlusion ≤ 1,
    truncation ≤ 0.30; hard = height ≥ 25 px, occlusion ≤ 2, truncation ≤ 0.50.
    The sets are nested (easy ⊂ moderate ⊂ hard); a box's *level* is the
    easiest set it belongs to (0, 1, 2) or 3 when it belongs to none
    (ignored at every difficulty), and it counts at difficulty D iff
    ``level ≤ D``. Our simulator has no camera, so:

    * height: the box's 8 corners are projected into a *virtual* camera with
      KITTI's intrinsics (f = 721.54 px, principal point (609.6, 172.9),
      image 1242 × 375 px) at the lidar, looking along the ego +x axis; the
      height is that of the 2-D bounding box clipped to the image. A 1.5 m
      tall car is 25 px tall at ≈ 43 m, 40 px at ≈ 27 m.
    * truncation: the fraction of the (unclipped) 2-D bounding box area that
      lies outside the image (KITTI: the fraction of the object that leaves
      the image bounds); a box behind the camera has truncation 1.
    * occlusion level: from lidar visibility, ``v = points on the box /
      points the same box gets with every other object removed``;
      level 0 ("fully visible") if v ≥ 0.8, 1 ("partly occluded") if
      v ≥ 0.4, 2 ("largely occluded") if v > 0, 3 ("unknown") if v = 0.
      The caller computes ``v`` with the lidar (two scans); see
      :func:`occlusion_level`.

Per-frame input of :func:`ap_r40`
    ``detections``: a list, one entry per frame, of objects with attributes
    (or dict keys) ``boxes`` (:class:`Box` with leading (D,)), ``scores``
    (D,) and ``valid`` (D,) bool — :class:`croa_jax.second.Detections`
    qualifies — and optionally ``levels`` (D,) int (the detection's
    difficulty level; absent = every unmatched detection is a false positive).
    ``ground_truth``: a list of the same length of objects / dicts with
    ``boxes`` (Box, (G,)), ``levels`` (G,) int in {0, 1, 2, 3} and optionally
    ``valid`` (G,) bool (absent = all valid). D and G may differ per frame.
    Include *every* car in the scene as ground truth (obstacles too, possibly
    with level 3): a correct detection of an un-listed car is a false positive.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from croa_jax.geometry import box_vertices
from croa_jax.types import Box

#: KITTI car difficulty thresholds, indexed easy, moderate, hard.
MIN_HEIGHT_PX = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)
DIFFICULTIES = {"easy": 0, "moderate": 1, "hard": 2}
NUM_RECALL_POINTS = 41

_MAX_VERTS = 8


# --------------------------------------------------------------------------- IoU


def _cross2(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _clip_halfplane(poly: jax.Array, count: jax.Array, a: jax.Array, b: jax.Array):
    """Clip a convex polygon by the half-plane left of the directed line a→b.

    Args:
        poly: (8, 2) vertex buffer, the first ``count`` entries in order.
        count: () int number of vertices.
        a, b: (2,) points of the clip line (interior to the left).

    Returns:
        (8, 2) clipped buffer and its () vertex count.
    """
    idx = jnp.arange(_MAX_VERTS)
    nxt_idx = jnp.where(idx + 1 < count, idx + 1, 0)
    cur = poly
    nxt = poly[nxt_idx]
    edge = b - a
    s_cur = _cross2(jnp.broadcast_to(edge, cur.shape), cur - a[None, :])
    s_nxt = _cross2(jnp.broadcast_to(edge, nxt.shape), nxt - a[None, :])
    live = idx < count
    in_cur = s_cur >= 0
    in_nxt = s_nxt >= 0
    crosses = live & (in_cur != in_nxt)
    denom = jnp.where(crosses, s_cur - s_nxt, 1.0)
    t = jnp.where(crosses, s_cur / denom, 0.0)
    inter = cur + t[:, None] * (nxt - cur)
    cand = jnp.stack([cur, inter], axis=1).reshape(2 * _MAX_VERTS, 2)
    keep = jnp.stack([live & in_cur, crosses], axis=1).reshape(2 * _MAX_VERTS)
    pos = jnp.cumsum(keep) - 1
    pos = jnp.where(keep, pos, 2 * _MAX_VERTS)  # out of range -> dropped
    out = jnp.zeros_like(poly).at[pos].set(cand, mode="drop")
    return out, jnp.minimum(jnp.sum(keep), _MAX_VERTS)


def _polygon_area(poly: jax.Array, count: jax.Array) -> jax.Array:
    """() area of the polygon in the first ``count`` slots of an (8, 2) buffer."""
    idx = jnp.arange(_MAX_VERTS)
    nxt = poly[jnp.where(idx + 1 < count, idx + 1, 0)]
    terms = jnp.where(idx < count, _cross2(poly, nxt), 0.0)
    return 0.5 * jnp.abs(jnp.sum(terms))


def bev_intersection_area(box_a: Box, box_b: Box) -> jax.Array:
    """Area of the intersection of two rotated box footprints.

    Args:
        box_a, box_b: one box each (center (3,), size (3,), yaw ()).

    Returns:
        () intersection area in m².
    """
    origin = box_a.center[:2]
    va = box_vertices(box_a) - origin[None, :]  # (4, 2) counter-clockwise
    vb = box_vertices(box_b) - origin[None, :]
    poly = jnp.zeros((_MAX_VERTS, 2), va.dtype).at[:4].set(va)

    def clip(carry, edge):  # one edge of B; a 4-step scan rather than 4 unrolled copies: ~2x faster to
        return _clip_halfplane(*carry, edge[0], edge[1]), None  # compile, same values (every caller jits it)

    (poly, count), _ = jax.lax.scan(clip, (poly, jnp.asarray(4)), (vb, jnp.roll(vb, -1, axis=0)))
    return _polygon_area(poly, count)


def _iou_from_parts(inter: jax.Array, size_a: jax.Array, size_b: jax.Array) -> jax.Array:
    """() ``inter / (size_a + size_b - inter)`` in [0, 1] (areas or volumes).

    The clipped intersection can exceed the smaller box by rounding (by far,
    relatively, for a degenerate zero-size box); it is clamped to
    ``[0, min(size_a, size_b)]`` first, so the union is never below the
    intersection and two empty boxes give 0.
    """
    inter = jnp.clip(inter, 0.0, jnp.minimum(size_a, size_b))
    union = size_a + size_b - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


def iou_bev(box_a: Box, box_b: Box) -> jax.Array:
    """Rotated bird's-eye-view IoU of two boxes.

    Args:
        box_a, box_b: one box each.

    Returns:
        () IoU in [0, 1].
    """
    inter = bev_intersection_area(box_a, box_b)
    return _iou_from_parts(inter, box_a.size[0] * box_a.size[1], box_b.size[0] * box_b.size[1])


def iou_3d(box_a: Box, box_b: Box) -> jax.Array:
    """Rotated 3D IoU of two boxes (yaw about z only).

    Args:
        box_a, box_b: one box each.

    Returns:
        () IoU in [0, 1].
    """
    return _iou_3d_from_bev(box_a, box_b, bev_intersection_area(box_a, box_b))


def _iou_3d_from_bev(box_a: Box, box_b: Box, inter_bev: jax.Array) -> jax.Array:
    top = jnp.minimum(box_a.center[2] + 0.5 * box_a.size[2], box_b.center[2] + 0.5 * box_b.size[2])
    bot = jnp.maximum(box_a.center[2] - 0.5 * box_a.size[2], box_b.center[2] - 0.5 * box_b.size[2])
    inter = inter_bev * jnp.maximum(top - bot, 0.0)
    return _iou_from_parts(inter, jnp.prod(box_a.size), jnp.prod(box_b.size))


def iou_bev_3d(box_a: Box, box_b: Box) -> tuple[jax.Array, jax.Array]:
    """Both IoUs of one pair from one footprint clipping: ``(iou_bev(a, b), iou_3d(a, b))``, the same values.

    Args:
        box_a, box_b: one box each.

    Returns:
        (() BEV IoU, () 3D IoU).
    """
    inter = bev_intersection_area(box_a, box_b)
    bev = _iou_from_parts(inter, box_a.size[0] * box_a.size[1], box_b.size[0] * box_b.size[1])
    return bev, _iou_3d_from_bev(box_a, box_b, inter)


def pairwise_iou(boxes_a: Box, boxes_b: Box, mode: str = "bev") -> jax.Array:
    """IoU of every pair of two box sets.

    Args:
        boxes_a: Box with leading (M,).
        boxes_b: Box with leading (N,).
        mode: "bev" or "3d" (static).

    Returns:
        (M, N) IoU matrix.
    """
    fn = _iou_fn(mode)
    return jax.vmap(lambda a: jax.vmap(lambda b: fn(a, b))(boxes_b))(boxes_a)


def pairwise_iou_bev_3d(boxes_a: Box, boxes_b: Box) -> tuple[jax.Array, jax.Array]:
    """BEV and 3D IoU of every pair, one footprint clipping per pair (:func:`iou_bev_3d`).

    Args:
        boxes_a: Box with leading (M,).
        boxes_b: Box with leading (N,).

    Returns:
        ((M, N) BEV IoU, (M, N) 3D IoU), equal to ``pairwise_iou(…, "bev")`` and ``pairwise_iou(…, "3d")``.
    """
    return jax.vmap(lambda a: jax.vmap(lambda b: iou_bev_3d(a, b))(boxes_b))(boxes_a)


def _iou_fn(mode: str):
    if mode == "bev":
        return iou_bev
    if mode == "3d":
        return iou_3d
    raise ValueError(f"mode must be 'bev' or '3d', got {mode!r}")


# ------------------------------------------------------------------- difficulty


@struct.dataclass
class VirtualCamera:
    """A pinhole camera used only to define KITTI difficulty (module docstring).

    The camera sits at ``position`` in the ego frame and looks along ego +x
    (image u to the right = ego −y, image v down = ego −z). Defaults are KITTI's
    P2 intrinsics and image size.
    """

    focal: float = struct.field(pytree_node=False, default=721.5377)
    cu: float = struct.field(pytree_node=False, default=609.5593)
    cv: float = struct.field(pytree_node=False, default=172.854)
    width: float = struct.field(pytree_node=False, default=1242.0)
    height: float = struct.field(pytree_node=False, default=375.0)
    position: tuple = struct.field(pytree_node=False, default=(0.0, 0.0, 0.0))


def box_corners_3d(box: Box) -> jax.Array:
    """(8, 3) corners of one box: the four footprint corners at bottom then top."""
    v = box_vertices(box)
    zb = box.center[2] - 0.5 * box.size[2]
    zt = box.center[2] + 0.5 * box.size[2]
    bottom = jnp.concatenate([v, jnp.full((4, 1), zb, v.dtype)], axis=1)
    top = jnp.concatenate([v, jnp.full((4, 1), zt, v.dtype)], axis=1)
    return jnp.concatenate([bottom, top], axis=0)


def image_box(box: Box, camera: VirtualCamera) -> tuple[jax.Array, jax.Array]:
    """2-D image-plane height and truncation of one box in the virtual camera.

    Args:
        box: one box in the ego frame.
        camera: the virtual camera (static).

    Returns:
        height_px: () height of the 2-D bounding box clipped to the image
        (0 if the box is behind the camera or outside the image);
        truncation: () fraction of the unclipped 2-D box outside the image
        (1 if any corner is behind the camera plane, 0.1 m ahead).
    """
    corners = box_corners_3d(box) - jnp.asarray(camera.position, box.center.dtype)[None, :]
    depth = corners[:, 0]
    in_front = jnp.all(depth > 0.1)
    d = jnp.where(depth > 0.1, depth, 0.1)
    u = camera.cu - camera.focal * corners[:, 1] / d
    v = camera.cv - camera.focal * corners[:, 2] / d
    u0, u1, v0, v1 = u.min(), u.max(), v.min(), v.max()
    cu0, cu1 = jnp.clip(u0, 0.0, camera.width), jnp.clip(u1, 0.0, camera.width)
    cv0, cv1 = jnp.clip(v0, 0.0, camera.height), jnp.clip(v1, 0.0, camera.height)
    full = jnp.maximum((u1 - u0) * (v1 - v0), 1e-9)
    clipped = jnp.maximum(cu1 - cu0, 0.0) * jnp.maximum(cv1 - cv0, 0.0)
    trunc = jnp.where(in_front, 1.0 - clipped / full, 1.0)
    height = jnp.where(in_front, jnp.maximum(cv1 - cv0, 0.0), 0.0)
    return height, trunc


def occlusion_level(visible_fraction: jax.Array) -> jax.Array:
    """KITTI occlusion level from lidar visibility (module docstring).

    Args:
        visible_fraction: (...) points on the box divided by the points the
            same box gets when nothing else is in the scene.

    Returns:
        (...) int32 in {0, 1, 2, 3}: fully visible, partly occluded,
        largely occluded, unknown (no point at all).
    """
    v = jnp.asarray(visible_fraction)
    return jnp.where(v >= 0.8, 0, jnp.where(v >= 0.4, 1, jnp.where(v > 0, 2, 3))).astype(jnp.int32)


def difficulty_level(height_px: jax.Array, occlusion: jax.Array, truncation: jax.Array) -> jax.Array:
    """Easiest KITTI difficulty a car belongs to.

    Args:
        height_px: (...) 2-D box height in pixels.
        occlusion: (...) int occlusion level 0–3.
        truncation: (...) truncation in [0, 1].

    Returns:
        (...) int32: 0 easy, 1 moderate, 2 hard, 3 none (ignored everywhere).
    """
    level = jnp.full(jnp.shape(height_px), 3, jnp.int32)
    for d in (2, 1, 0):  # static: assign from hard to easy so the easiest wins
        ok = (height_px >= MIN_HEIGHT_PX[d]) & (occlusion <= MAX_OCCLUSION[d]) & (truncation <= MAX_TRUNCATION[d])
        level = jnp.where(ok, d, level)
    return level


def box_levels(boxes: Box, visible_fraction: jax.Array, camera: VirtualCamera = VirtualCamera()) -> jax.Array:
    """KITTI difficulty levels of a set of boxes.

    Args:
        boxes: Box with leading (G,) in the ego frame.
        visible_fraction: (G,) lidar visibility (see :func:`occlusion_level`);
            pass ones for detections (KITTI judges detections by height only).
        camera: the virtual camera.

    Returns:
        (G,) int32 levels.
    """
    height, trunc = jax.vmap(lambda b: image_box(b, camera))(boxes)
    return difficulty_level(height, occlusion_level(visible_fraction), trunc)


# --------------------------------------------------------------------- matching


def match_frame(
    det_boxes: Box,
    det_scores: jax.Array,
    det_valid: jax.Array,
    gt_boxes: Box,
    gt_valid: jax.Array,
    iou_threshold: float,
    mode: str = "bev",
) -> tuple[jax.Array, jax.Array]:
    """Greedy matching of one frame's detections to its ground truth.

    Detections are visited in descending score order; each takes the unmatched
    valid ground-truth box of highest IoU if that IoU is ``> iou_threshold``.

    Args:
        det_boxes: Box (D,); det_scores: (D,); det_valid: (D,) bool.
        gt_boxes: Box (G,); gt_valid: (G,) bool.
        iou_threshold: static float.
        mode: "bev" or "3d" (static).

    Returns:
        matched_gt: (D,) int32 index of the matched ground truth, −1 if none
        (also −1 for invalid detections); best_iou: (D,) IoU of that match (0 if none).
    """
    iou = pairwise_iou(det_boxes, gt_boxes, mode)  # (D, G)
    return match_iou(iou, det_scores, det_valid, gt_valid, iou_threshold)


def match_iou(iou: jax.Array, det_scores: jax.Array, det_valid: jax.Array, gt_valid: jax.Array,
              iou_threshold: float) -> tuple[jax.Array, jax.Array]:
    """:func:`match_frame` from a precomputed IoU matrix (e.g. one of :func:`pairwise_iou_bev_3d`).

    Args:
        iou: (D, G) IoU of every detection with every ground-truth box.
        det_scores: (D,); det_valid: (D,) bool; gt_valid: (G,) bool.
        iou_threshold: static float.

    Returns:
        matched_gt: (D,) int32 (−1 none); best_iou: (D,), as :func:`match_frame`.
    """
    order = jnp.argsort(-jnp.where(det_valid, det_scores, -jnp.inf))

    def step(taken, d):
        cand = jnp.where(gt_valid & ~taken & det_valid[d], iou[d], -1.0)
        g = jnp.argmax(cand)
        ok = cand[g] > iou_threshold
        taken = taken.at[g].set(taken[g] | ok)
        return taken, (jnp.where(ok, g, -1).astype(jnp.int32), jnp.where(ok, cand[g], 0.0))

    _, (g_sorted, iou_sorted) = jax.lax.scan(step, jnp.zeros(gt_valid.shape, bool), order)
    matched = jnp.zeros(det_scores.shape, jnp.int32).at[order].set(g_sorted)
    best = jnp.zeros(det_scores.shape, iou.dtype).at[order].set(iou_sorted)
    return matched, best


@functools.partial(jax.jit, static_argnames=("iou_threshold", "mode"))
def _match_batch(det_boxes, det_scores, det_valid, gt_boxes, gt_valid, iou_threshold, mode):
    return jax.vmap(lambda a, b, c, d, e: match_frame(a, b, c, d, e, iou_threshold, mode))(
        det_boxes, det_scores, det_valid, gt_boxes, gt_valid
    )


def _get(obj: Any, name: str, default=None):
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _pad_frames(frames: Sequence[Any], with_scores: bool):
    """Stack a list of per-frame box sets into padded numpy arrays."""
    sizes = []
    for f in frames:
        boxes = _get(f, "boxes")
        if boxes is None:
            raise ValueError("every frame needs a 'boxes' entry (a Box)")
        sizes.append(int(np.asarray(boxes.yaw).reshape(-1).shape[0]))
    n = _bucket(max(sizes), 8)  # padded sizes in buckets: few distinct jit shapes
    F = _bucket(len(frames), 8)
    center = np.zeros((F, n, 3))
    size = np.ones((F, n, 3))
    yaw = np.zeros((F, n))
    valid = np.zeros((F, n), bool)
    scores = np.zeros((F, n))
    levels = np.zeros((F, n), np.int64)
    has_levels = True
    for i, (f, m) in enumerate(zip(frames, sizes)):
        boxes = _get(f, "boxes")
        c = np.asarray(boxes.center, float).reshape(m, 3)
        s = np.asarray(boxes.size, float).reshape(m, 3)
        y = np.asarray(boxes.yaw, float).reshape(m)
        v = _get(f, "valid")
        v = np.ones(m, bool) if v is None else np.asarray(v, bool).reshape(m)
        lv = _get(f, "levels")
        if lv is None:
            has_levels = False
            lv = np.zeros(m, np.int64)
        lv = np.asarray(lv).reshape(m)
        if with_scores:
            sc = _get(f, "scores")
            if sc is None:
                raise ValueError("every detection frame needs 'scores'")
            sc = np.asarray(sc, float).reshape(m)
        else:
            sc = np.zeros(m)
        ok = v & np.all(np.isfinite(c), -1) & np.all(np.isfinite(s), -1) & np.isfinite(y) & np.all(s > 0, -1)
        if with_scores:
            ok &= np.isfinite(sc)
        if np.any(v & ~ok):
            raise ValueError(f"frame {i}: a valid box has non-finite or non-positive values")
        center[i, :m], size[i, :m], yaw[i, :m], valid[i, :m] = c, s, y, v
        scores[i, :m], levels[i, :m] = sc, lv
    return center, size, yaw, valid, scores, levels, has_levels


def _bucket(n: int, minimum: int) -> int:
    """Smallest power of two ≥ max(n, minimum)."""
    b = minimum
    while b < n:
        b *= 2
    return b


def _difficulty_index(difficulty) -> int:
    if isinstance(difficulty, str):
        if difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {list(DIFFICULTIES)}, got {difficulty!r}")
        return DIFFICULTIES[difficulty]
    d = int(difficulty)
    if d not in (0, 1, 2):
        raise ValueError(f"difficulty index must be 0, 1 or 2, got {difficulty}")
    return d


def precision_recall_points(
    scores: np.ndarray, is_tp: np.ndarray, is_fp: np.ndarray, num_gt, weights: np.ndarray | None = None
) -> np.ndarray:
    """Interpolated precision at the 41 recall points k / 40, k = 0 … 40.

    Args:
        scores: (M,) scores of the non-ignored detections of all frames.
        is_tp: (M,) bool, true positive; is_fp: (M,) bool, false positive
            (a detection is one or the other).
        num_gt: number of non-ignored ground-truth boxes; (n,) with ``weights``.
        weights: optional (n, M) non-negative integer multiplicities: row r is
            the detection set in which detection j occurs ``weights[r, j]``
            times (a bootstrap resample of whole runs, say). The detections
            are sorted once and each row's counts are weighted cumulative
            sums, which equals repeating the detections.

    Returns:
        (41,) interpolated precision p(k / 40) in [0, 1]; (n, 41) with ``weights``.
    """
    scores = np.asarray(scores, float).reshape(-1)
    single = weights is None
    w = np.ones((1, scores.size)) if single else np.asarray(weights, float)
    if w.ndim != 2 or w.shape[1] != scores.size:
        raise ValueError(f"weights must be (n, {scores.size}) for {scores.size} detections, got {w.shape}")
    n_gt = np.broadcast_to(np.asarray(num_gt, float).reshape(-1), (w.shape[0],))
    out = np.zeros((w.shape[0], NUM_RECALL_POINTS))
    if scores.size > 0:
        order = np.argsort(-scores, kind="stable")
        s = scores[order]
        wo = w[:, order]
        tp = np.cumsum(wo * np.asarray(is_tp, float).reshape(-1)[order], axis=1)
        fp = np.cumsum(wo * np.asarray(is_fp, float).reshape(-1)[order], axis=1)
        last_of_tie = np.append(s[1:] != s[:-1], True)  # a threshold τ = s[i] keeps all ties
        tp, fp = tp[:, last_of_tie], fp[:, last_of_tie]
        precision = tp / np.maximum(tp + fp, 1)
        # running max from the right: p_interp at index i = max precision over thresholds with recall ≥ recall[i]
        pmax = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]
        r_k = np.arange(NUM_RECALL_POINTS) / (NUM_RECALL_POINTS - 1)
        for i in np.nonzero(n_gt > 0)[0]:
            recall = tp[i] / n_gt[i]
            # first threshold (in descending score = ascending recall) with recall ≥ r_k - eps
            idx = np.searchsorted(recall, r_k - 1e-12, side="left")
            ok = idx < recall.size
            out[i, ok] = pmax[i, idx[ok]]
    return out[0] if single else out


def ap_r40(
    detections: Sequence[Any],
    ground_truth: Sequence[Any],
    difficulty="moderate",
    iou_threshold: float = 0.7,
    mode: str = "bev",
    return_curve: bool = False,
):
    """KITTI AP_R40 over a list of frames (module docstring for the definition).

    Args:
        detections: list of F per-frame detections (``boxes`` Box (D,),
            ``scores`` (D,), ``valid`` (D,), optional ``levels`` (D,)).
        ground_truth: list of F per-frame ground truths (``boxes`` Box (G,),
            ``levels`` (G,) int, optional ``valid`` (G,)).
        difficulty: "easy" | "moderate" | "hard" or 0 | 1 | 2.
        iou_threshold: IoU a match must exceed (0.7 for cars).
        mode: "bev" or "3d".
        return_curve: also return the (41,) interpolated precision.

    Returns:
        AP_R40 in percent (float); with ``return_curve`` a tuple
        ``(ap, precision_41)``. 0 when there is no non-ignored ground truth.

    Raises:
        ValueError: on mismatched frame counts, unknown difficulty or mode,
            missing fields, or non-finite valid boxes.
    """
    _iou_fn(mode)
    d_idx = _difficulty_index(difficulty)
    if len(detections) != len(ground_truth):
        raise ValueError(f"{len(detections)} detection frames but {len(ground_truth)} ground-truth frames")
    if not 0.0 <= float(iou_threshold) < 1.0:
        raise ValueError(f"iou_threshold must be in [0, 1), got {iou_threshold}")
    if len(detections) == 0:
        return (0.0, np.zeros(NUM_RECALL_POINTS)) if return_curve else 0.0
    for g in ground_truth:
        if _get(g, "levels") is None:
            raise ValueError("every ground-truth frame needs 'levels' (see difficulty_level)")
    dc, ds, dy, dv, dsc, dlv, d_has_lv = _pad_frames(detections, with_scores=True)
    gc, gs, gy, gv, _, glv, _ = _pad_frames(ground_truth, with_scores=False)
    matched, _ = _match_batch(
        Box(center=jnp.asarray(dc), size=jnp.asarray(ds), yaw=jnp.asarray(dy)),
        jnp.asarray(dsc),
        jnp.asarray(dv),
        Box(center=jnp.asarray(gc), size=jnp.asarray(gs), yaw=jnp.asarray(gy)),
        jnp.asarray(gv),
        float(iou_threshold),
        mode,
    )
    matched = np.asarray(matched)
    gt_counts = gv & (glv <= d_idx)  # (F, G) non-ignored ground truth
    num_gt = int(gt_counts.sum())
    has_match = matched >= 0
    m_safe = np.where(has_match, matched, 0)
    match_counts = np.take_along_axis(gt_counts, m_safe, axis=1) & has_match
    det_ignored_level = (dlv > d_idx) if d_has_lv else np.zeros_like(dv)
    is_tp = dv & match_counts
    is_fp = dv & ~has_match & ~det_ignored_level
    keep = is_tp | is_fp
    curve = precision_recall_points(dsc[keep], is_tp[keep], is_fp[keep], num_gt)
    ap = float(100.0 * curve[1:].mean())
    return (ap, curve) if return_curve else ap
