"""Perception for the tightly-coupled loop: detections → target Gaussian + obstacle boxes.

SPEC §1, §8–9 and issue 7 (the screening and free-space rules are ours, not
the paper's). Every tick (0.1 s) the lidar scans and the detector returns a
fixed-size list of scored car boxes in the ego frame. This module
turns that list into what the planner needs (paper Sec. II: the detector output
``B_t = {T_t} ∪ {O_1,t … O_K,t}`` is split into the target and the obstacles):

* **Target track** (:class:`TargetTrack`): the planner's Gaussian
  ``N(μ, Σ)`` of the target point. Before the first target detection it is the
  scenario prior ``(μ_0, Σ_0)``. A detection is associated with the target when
  its centre ``c`` passes a gate around the *prior* (the target is parked, so
  it is where the scenario says, up to Σ_0): the squared Mahalanobis distance
  ``(c − μ_0)ᵀ (Σ_0 + R)⁻¹ (c − μ_0) ≤ gate_chi2`` *and*
  ``‖c − μ_0‖ ≤ gate_radius`` (the Euclidean cap keeps a wide prior from
  grabbing an obstacle); the highest-scored gated detection wins (ties: the
  one closest to the current mean). Gating at the prior rather than at the
  latest estimate means that one wrong association (a box placed on the near
  side of the target's visible face, say) cannot lock the track onto a wrong
  place. On association ``μ ← c`` (the mean is the latest target detection)
  and ``Σ ← R = meas_std² I``. While the target is unseen after having been
  seen, ``Σ = R + min(q τ, max_var) I`` grows linearly with the unseen time
  ``τ`` at rate ``q = growth_rate`` (m²/s), capped at ``max_var``.
* **Detection screening**: a detection is used (for the target or the
  obstacles) only when it is valid, scores ≥ ``score_threshold``, is among
  the ``max_candidates`` best of its frame, has a plausible car size
  (:func:`plausible_size`, ``min_size ≤ (l, w, h) ≤ max_size``), is not
  centred on the ego's footprint (:func:`centred_on_ego`: nothing but the ego
  can be where the ego is; a box that only touches the ego is kept), is not
  wholly behind the ego (:func:`behind_ego`) and is not contradicted by the
  scan's free space (below).
* **Free space** (:func:`free_space_counts`, :func:`contradicted`): a lidar
  ray that returned a point at range ``L`` proves the space along it empty up
  to the point; we use the segment from the sensor to ``free_margin`` metres
  before the point. A box's *core* is the box with its half sizes scaled by
  ``free_core`` (same centre and yaw). A box is *contradicted* by a scan when
  at least ``free_min_rays`` ray segments cross its core (exact 3D
  segment–box slab clipping, :func:`segment_crosses_box`; boxes × rays as a
  double ``vmap``). A box on a real car is never contradicted: rays stop at
  the car's surface, and the core stays inside the car as long as the box is
  less than ``(1 − free_core)`` half sizes off. A phantom — a box on the
  near side of a car's visible face (the detector's typical error from a
  side view), a false positive on the road, a stale box — is crossed by the
  rays that reach the surfaces behind it. A box hidden behind another car
  gets no rays and is not contradicted (occluded obstacles are remembered).
  Only rays that return a point count, and the evaluation loop passes every
  ``free_ray_stride``-th azimuth of the downward channels (a ray from the
  roof going up cannot cross a car's core) for cost.
* **Obstacle memory** (:class:`ObstacleMemory`): a fixed number of slots (the
  planner needs a fixed-size obstacle set). Every scan first frees the
  occupied slots it contradicts (:func:`carve_memory`), the slots whose
  centre the ego's footprint covers (:func:`forget_under_ego`) and the slots
  wholly behind the ego (:func:`forget_behind_ego`: the ego never reverses,
  so a passed car needs no slot; otherwise passed cars and persistent
  phantoms could fill every slot and a car ahead would find none). Then each screened
  non-target detection (taken in descending score order) updates the nearest
  occupied slot whose centre is within ``match_radius`` *and* which contains
  the detection's centre in its footprint or whose centre lies in the
  detection's footprint (so two distinct cars parked side by side, centres
  about a car width apart, are never merged into one slot); a slot takes at
  most one detection per frame (a second box on a slot already refreshed in
  this frame is a duplicate and is dropped). The slot's hit count
  grows and its box is refreshed by a running mean with weight
  ``1 / min(hits, average_window)`` (centre, size, and yaw modulo π; a
  detection whose yaw disagrees by more than π/4 — a box turned by 90° —
  counts as a hit but leaves the box as it is). Otherwise the detection takes
  the first free slot; if none is free it evicts the unconfirmed slot with
  the fewest hits (ties: the one seen least recently); if every slot is
  confirmed the detection is dropped. After the merge, two occupied slots
  whose boxes overlap with BEV IoU ≥ ``duplicate_iou`` hold the same car
  (parked cars do not overlap; two cars side by side overlap by a few
  per cent at most), and the one with fewer hits is freed
  (:func:`free_duplicate_slots`). Without that, a far car whose detected
  centre wanders by more than half its length can take two slots, and with
  as many slots as cars the last car ahead then finds none: in the 200-run
  evaluation that left the lane-0 car O2 of run 180 out of the memory, so
  every planner drove up to it until the lidar guard stopped the ego for good.
  Slots are never cleared merely because
  their obstacle is out of view (obstacles are parked). A slot is
  *confirmed* — handed to the planner — once it has ``min_hits`` hits, which
  filters one-frame false positives. Unconfirmed slots are handed to the
  planner as a small placeholder box far behind the ego
  (:func:`planner_obstacles`), which no planner term reacts to.

* **Lidar guard** (:func:`point_clearance`, :func:`lidar_guard`; used by the
  evaluation loop at every tick): a control whose one-tick step would bring
  the ego's footprint within ``guard_margin`` of the scan's above-ground
  points is replaced by a stop, unless the step leaves the ego no closer than
  it is. It reads the points, not the boxes, so it holds where a box is off
  (a detected box a metre behind the rear face the lidar sees).

Frames: detections arrive in the ego frame (origin at the ego body centre on
the ground, x forward, yaw relative to the ego heading) and are moved to the
world frame by :func:`boxes_to_world`.

Every function is written for one run (one scenario) and batched with
``jax.vmap``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from croa_jax import metrics
from croa_jax.geometry import box_vertices, point_box_distance, point_in_box, rotation, to_box_frame
from croa_jax.types import Box

# Placeholder for an empty / unconfirmed obstacle slot: a 0.1 m cube this far
# behind the ego (in its own frame), so it is never between the ego and the
# target and never near the ego's path.
PLACEHOLDER_OFFSET = 500.0
PLACEHOLDER_SIZE = 0.1


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Association and tracking settings (static, hashable).

    Attributes:
        meas_std: std (m) of a detected target centre; R = meas_std² I.
        growth_rate: q, variance growth (m²/s) per axis while the target is unseen.
        max_var: cap of the grown variance (m²) per axis.
        gate_chi2: Mahalanobis gate for target association (2 dof; 9.21 = 99 %).
        gate_radius: Euclidean cap (m) of the target gate.
        score_threshold: detections below this score are ignored.
        match_radius: centre distance (m) under which a detection updates a slot.
        min_hits: hits after which an obstacle slot is handed to the planner.
        average_window: a matched detection refreshes its slot's box by a running
            mean with weight ``1 / min(hits + 1, average_window)`` (1: the slot
            takes the latest box).
        min_size, max_size: (l, w, h) bounds (m) of a plausible car box; detections
            outside them are ignored.
        free_core: fraction of a box's half sizes kept for the free-space test (its core).
        free_margin: a ray's segment ends this far (m) before its returned point.
        free_min_rays: a box is contradicted by the scan when at least this many
            (subsampled) ray segments cross its core.
        free_ray_stride: azimuth stride of the rays the free-space test uses (the
            evaluation loop passes every ``free_ray_stride``-th azimuth of the
            downward channels: a ray from the roof going up cannot cross a car's core).
        max_candidates: only the ``max_candidates`` highest-scored detections of a
            frame are used (the detector returns them sorted by score); this bounds
            the cost of the free-space test.
        duplicate_iou: two occupied memory slots whose boxes overlap with at least
            this BEV IoU are one car; the slot with fewer hits is freed
            (:func:`free_duplicate_slots`). A value above 1 turns this off.
        behind_margin: a box whose whole footprint lies this far (m) behind the
            ego's rear bumper is out of the planner's reach (the ego never
            reverses and its heading is bounded): such detections are ignored
            and such slots freed (:func:`behind_ego`), so passed cars do not
            hold the slots that the cars ahead need.
    """

    meas_std: float = 0.3
    growth_rate: float = 0.5
    max_var: float = 4.0
    gate_chi2: float = 9.21
    gate_radius: float = 3.0
    score_threshold: float = 0.3
    match_radius: float = 2.5
    min_hits: int = 2
    average_window: int = 10
    min_size: tuple = (2.5, 1.2, 0.8)
    max_size: tuple = (7.0, 3.0, 3.0)
    free_core: float = 0.5
    free_margin: float = 0.3
    free_min_rays: int = 3
    free_ray_stride: int = 4
    max_candidates: int = 10
    duplicate_iou: float = 0.2
    behind_margin: float = 2.0

    def __post_init__(self):
        for name in ("meas_std", "max_var", "gate_chi2", "gate_radius", "match_radius"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"TrackerConfig.{name} must be a finite positive number, got {value}")
        if not (np.isfinite(self.growth_rate) and self.growth_rate >= 0):
            raise ValueError(f"TrackerConfig.growth_rate must be finite and >= 0, got {self.growth_rate}")
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ValueError(f"TrackerConfig.score_threshold must lie in [0, 1], got {self.score_threshold}")
        for name in ("min_hits", "average_window", "free_min_rays", "free_ray_stride", "max_candidates"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"TrackerConfig.{name} must be an integer >= 1, got {value}")
        lo, hi = np.asarray(self.min_size, float), np.asarray(self.max_size, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) \
                or np.any(lo < 0) or np.any(hi <= lo):
            raise ValueError(f"TrackerConfig.min_size/max_size must be finite (l, w, h) triples with "
                             f"0 <= min < max, got {self.min_size}, {self.max_size}")
        if not (np.isfinite(self.free_core) and 0.0 < self.free_core <= 1.0):
            raise ValueError(f"TrackerConfig.free_core must lie in (0, 1], got {self.free_core}")
        if not (np.isfinite(self.free_margin) and self.free_margin >= 0):
            raise ValueError(f"TrackerConfig.free_margin must be finite and >= 0, got {self.free_margin}")
        if not (self.duplicate_iou > 0):  # > 1: off
            raise ValueError(f"TrackerConfig.duplicate_iou must be > 0 (above 1: off), got {self.duplicate_iou}")
        if not (self.behind_margin >= 0):  # +inf: never forget a passed car
            raise ValueError(f"TrackerConfig.behind_margin must be >= 0 (inf: off), got {self.behind_margin}")


@struct.dataclass
class TargetTrack:
    """The planner's belief about the target point (one run).

    Attributes:
        mean: (2,) μ, world frame.
        cov: (2, 2) Σ.
        seen: () bool, a target detection has been associated at least once.
        unseen_time: () seconds since the last associated detection (0 before the first).
        detected: () bool, associated in the latest update.
        prior_mean: (2,) μ_0, the scenario prior (the association gate's centre).
        prior_cov: (2, 2) Σ_0.
    """

    mean: jax.Array
    cov: jax.Array
    seen: jax.Array
    unseen_time: jax.Array
    detected: jax.Array
    prior_mean: jax.Array
    prior_cov: jax.Array


@struct.dataclass
class ObstacleMemory:
    """Persistent obstacle slots (one run).

    Attributes:
        boxes: Box with leading S (slots), world frame.
        hits: (S,) int32 number of detections merged into each slot (0 = free).
        last_seen: (S,) time (s) of each slot's latest detection (−inf when free).
    """

    boxes: Box
    hits: jax.Array
    last_seen: jax.Array


def init_track(prior_mean: jax.Array, prior_cov: jax.Array) -> TargetTrack:
    """Track before any detection: the scenario prior.

    Args:
        prior_mean: (2,) μ_0.
        prior_cov: (2, 2) Σ_0.

    Returns:
        A :class:`TargetTrack` with ``seen = False``.
    """
    prior_mean = jnp.asarray(prior_mean)
    prior_cov = jnp.asarray(prior_cov, dtype=prior_mean.dtype)
    return TargetTrack(
        mean=prior_mean,
        cov=prior_cov,
        seen=jnp.zeros((), bool),
        unseen_time=jnp.zeros((), prior_mean.dtype),
        detected=jnp.zeros((), bool),
        prior_mean=prior_mean,
        prior_cov=prior_cov,
    )


def _meas_cov(config: TrackerConfig, dtype) -> jax.Array:
    return (config.meas_std**2) * jnp.eye(2, dtype=dtype)


def predict_track(track: TargetTrack, dt, config: TrackerConfig) -> TargetTrack:
    """Advance the track by ``dt`` seconds without a measurement.

    Before the first detection the prior is kept unchanged; afterwards
    ``Σ = R + min(q τ, max_var) I`` with τ the time since the last detection.

    Args:
        track: current track.
        dt: () elapsed time in seconds.
        config: tracker settings.

    Returns:
        The predicted track (``detected = False``).
    """
    dtype = track.mean.dtype
    tau = track.unseen_time + jnp.where(track.seen, jnp.asarray(dt, dtype), 0.0)
    grown = _meas_cov(config, dtype) + jnp.minimum(config.growth_rate * tau, config.max_var) * jnp.eye(2, dtype=dtype)
    cov = jnp.where(track.seen, grown, track.cov)
    return track.replace(cov=cov, unseen_time=tau, detected=jnp.zeros((), bool))


def associate_target(track: TargetTrack, centers: jax.Array, valid: jax.Array, config: TrackerConfig,
                     scores: jax.Array | None = None):
    """Gate detections around the target prior and pick the best one.

    The gate is fixed at the scenario prior (the target is parked): squared
    Mahalanobis distance ``(c − μ_0)ᵀ (Σ_0 + R)⁻¹ (c − μ_0) ≤ gate_chi2`` and
    ``‖c − μ_0‖ ≤ gate_radius``. Among the gated detections the highest score
    wins, ties (or ``scores=None``) going to the one closest to the current
    mean. Gating at the prior rather than at the current estimate means that
    one wrong association cannot lock the track onto a wrong place.

    Args:
        track: current (predicted) track.
        centers: (D, 2) detection centres, world frame.
        valid: (D,) bool, usable detections (valid and above the score threshold).
        config: tracker settings.
        scores: (D,) detection scores, or None.

    Returns:
        index: () int32 index of the associated detection, −1 if none.
        d2: (D,) squared Mahalanobis distances to the prior (inf where not gated).
    """
    S = track.prior_cov + _meas_cov(config, track.mean.dtype)
    diff = centers - track.prior_mean[None, :]
    sol = jnp.linalg.solve(S, diff.T).T  # (D, 2)
    d2 = jnp.sum(diff * sol, axis=-1)
    dist = jnp.linalg.norm(diff, axis=-1)
    ok = valid & (d2 <= config.gate_chi2) & (dist <= config.gate_radius)
    d2 = jnp.where(ok, d2, jnp.inf)
    to_mean = jnp.linalg.norm(centers - track.mean[None, :], axis=-1)
    score = jnp.zeros(centers.shape[:1], centers.dtype) if scores is None else jnp.asarray(scores, centers.dtype)
    best = jnp.lexsort((to_mean, -score, ~ok))[0]
    index = jnp.where(jnp.any(ok), best, -1).astype(jnp.int32)
    return index, d2


def update_track(track: TargetTrack, centers: jax.Array, valid: jax.Array, config: TrackerConfig,
                 scores: jax.Array | None = None):
    """Measurement update with the associated detection, if any (:func:`associate_target`).

    Args:
        track: current (predicted) track.
        centers: (D, 2) detection centres, world frame.
        valid: (D,) bool usable detections.
        config: tracker settings.
        scores: (D,) detection scores, or None (closest to the current mean wins).

    Returns:
        (track, index): the updated track and the associated detection index (−1 if none).
    """
    index, _ = associate_target(track, centers, valid, config, scores)
    hit = index >= 0
    c = centers[jnp.maximum(index, 0)]
    dtype = track.mean.dtype
    return (
        track.replace(
            mean=jnp.where(hit, c, track.mean),
            cov=jnp.where(hit, _meas_cov(config, dtype), track.cov),
            seen=track.seen | hit,
            unseen_time=jnp.where(hit, jnp.zeros((), dtype), track.unseen_time),
            detected=hit,
        ),
        index,
    )


def init_memory(num_slots: int, dtype=jnp.float32) -> ObstacleMemory:
    """Empty obstacle memory with ``num_slots`` slots (static)."""
    if int(num_slots) != num_slots or num_slots < 1:
        raise ValueError(f"num_slots must be a positive integer, got {num_slots}")
    return ObstacleMemory(
        boxes=Box(
            center=jnp.zeros((num_slots, 3), dtype),
            size=jnp.full((num_slots, 3), PLACEHOLDER_SIZE, dtype),
            yaw=jnp.zeros((num_slots,), dtype),
        ),
        hits=jnp.zeros((num_slots,), jnp.int32),
        last_seen=jnp.full((num_slots,), -jnp.inf, dtype),
    )


def update_memory(memory: ObstacleMemory, boxes: Box, usable: jax.Array, scores: jax.Array, time,
                  config: TrackerConfig) -> ObstacleMemory:
    """Merge one frame's obstacle detections into the slots (see module docstring).

    Args:
        memory: current memory with S slots.
        boxes: Box with leading D, detections in the world frame.
        usable: (D,) bool, detections to merge (valid, above threshold, not the target).
        scores: (D,) detection scores (merge order: descending).
        time: () current time in seconds.
        config: tracker settings.

    Returns:
        The updated memory.
    """
    order = jnp.argsort(-jnp.where(usable, scores, -jnp.inf))
    dtype = memory.boxes.center.dtype
    time = jnp.asarray(time, dtype)

    def merge(carry, d):
        mem, used = carry
        det = jax.tree_util.tree_map(lambda a: a[d], boxes)
        c = det.center[:2]
        occupied = mem.hits > 0
        # a slot is a candidate when the centres are within match_radius and one box's centre lies in the
        # other's footprint: two distinct cars parked side by side (centres ~2 m apart) never match
        inside = (jax.vmap(point_in_box, in_axes=(None, 0))(c, mem.boxes)
                  | jax.vmap(point_in_box, in_axes=(0, None))(mem.boxes.center[:, :2], det))
        dist = jnp.linalg.norm(mem.boxes.center[:, :2] - c[None, :], axis=-1)
        dist = jnp.where(occupied & inside & (dist <= config.match_radius), dist, jnp.inf)
        nearest = jnp.argmin(dist)
        matched = jnp.isfinite(dist[nearest])
        # one detection per slot and frame: a second box on a slot already refreshed now is a duplicate
        ok = usable[d] & ~(matched & used[nearest])
        free = ~occupied
        first_free = jnp.argmax(free)
        # eviction candidate: unconfirmed slot with the fewest hits, then the oldest
        unconfirmed = mem.hits < config.min_hits
        evict_key = jnp.where(unconfirmed, mem.hits.astype(dtype) * 1e6 + mem.last_seen, jnp.inf)
        evict = jnp.argmin(evict_key)
        slot = jnp.where(matched, nearest, jnp.where(jnp.any(free), first_free, evict))
        writable = ok & (matched | jnp.any(free) | jnp.any(unconfirmed))
        new_hits = jnp.where(matched, mem.hits[slot] + 1, 1)
        # running mean of a matched slot (weight 1 / min(hits + 1, window)); yaw modulo π (a box is
        # symmetric), and a detection whose yaw disagrees by more than π/4 leaves the box as it is
        old_c, old_s, old_y = mem.boxes.center[slot], mem.boxes.size[slot], mem.boxes.yaw[slot]
        dyaw = _wrap_half_pi(boxes.yaw[d] - old_y)
        w = 1.0 / jnp.minimum(new_hits, config.average_window).astype(dtype)
        w = jnp.where(matched & (jnp.abs(dyaw) > 0.25 * jnp.pi), 0.0, w)
        new_c = old_c + w * (boxes.center[d] - old_c)
        new_s = old_s + w * (boxes.size[d] - old_s)
        new_y = old_y + w * dyaw
        onehot = (jnp.arange(mem.hits.shape[0]) == slot) & writable
        sel = lambda new, old: jnp.where(onehot.reshape(onehot.shape + (1,) * (old.ndim - 1)), new, old)
        mem = ObstacleMemory(
            boxes=Box(
                center=sel(new_c[None, :], mem.boxes.center),
                size=sel(new_s[None, :], mem.boxes.size),
                yaw=sel(new_y, mem.boxes.yaw),
            ),
            hits=sel(new_hits, mem.hits),
            last_seen=sel(time, mem.last_seen),
        )
        return (mem, used | onehot), None

    (memory, _), _ = jax.lax.scan(merge, (memory, jnp.zeros(memory.hits.shape, bool)), order)
    return memory


def _wrap_half_pi(a):
    """Angle difference wrapped to [−π/2, π/2) (boxes are symmetric under a half turn)."""
    return jnp.mod(a + 0.5 * jnp.pi, jnp.pi) - 0.5 * jnp.pi


def plausible_size(boxes: Box, config: TrackerConfig) -> jax.Array:
    """(D,) bool: box sizes within ``[min_size, max_size]`` (a car, not a wall or a sliver).

    Args:
        boxes: Box with leading D.
        config: tracker settings.
    """
    dtype = boxes.size.dtype
    lo = jnp.asarray(config.min_size, dtype)[None, :]
    hi = jnp.asarray(config.max_size, dtype)[None, :]
    return jnp.all((boxes.size >= lo) & (boxes.size <= hi), axis=-1)


def segment_crosses_box(start: jax.Array, end: jax.Array, center: jax.Array, half: jax.Array,
                        yaw: jax.Array) -> jax.Array:
    """() bool: the closed 3D segment start→end meets the yaw-rotated box (slab clipping).

    Written per component (no stacking or reductions) so that XLA fuses the
    boxes × rays double vmap of :func:`free_space_counts` into one elementwise kernel.

    Args:
        start: (3,) segment start.
        end: (3,) segment end.
        center: (3,) box centre.
        half: (3,) half sizes (≥ 0).
        yaw: () box yaw about +z.
    """
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    rx, ry = start[0] - center[0], start[1] - center[1]
    ex, ey = end[0] - center[0], end[1] - center[1]
    ax, ay, az = c * rx + s * ry, c * ry - s * rx, start[2] - center[2]
    dx, dy, dz = c * ex + s * ey - ax, c * ey - s * ex - ay, end[2] - start[2]
    tiny = jnp.finfo(dx.dtype).tiny

    def slab(a, d, h):
        parallel = jnp.abs(d) <= tiny
        inv = 1.0 / jnp.where(parallel, 1.0, d)
        t1, t2 = (-h - a) * inv, (h - a) * inv
        lo = jnp.where(parallel, jnp.where(jnp.abs(a) <= h, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
        hi = jnp.where(parallel, jnp.inf, jnp.maximum(t1, t2))
        return lo, hi

    lx, hx = slab(ax, dx, half[0])
    ly, hy = slab(ay, dy, half[1])
    lz, hz = slab(az, dz, half[2])
    t_in = jnp.maximum(jnp.maximum(jnp.maximum(lx, ly), lz), 0.0)
    t_out = jnp.minimum(jnp.minimum(jnp.minimum(hx, hy), hz), 1.0)
    return t_in <= t_out


def ray_crosses_core(box: Box, sensor: jax.Array, point: jax.Array, valid: jax.Array,
                     config: TrackerConfig) -> jax.Array:
    """() bool: one lidar ray's free segment crosses one box's core (the free-space rule).

    The ray went from ``sensor`` to its returned ``point``, so the space along
    it is empty up to ``free_margin`` before the point. The box's *core* is
    the box with its half sizes scaled by ``free_core`` (same centre and yaw),
    so that a box a few decimetres off its object is not contradicted by rays
    that graze the object.

    Args:
        box: one box (same frame as sensor and point).
        sensor: (3,) ray origin.
        point: (3,) returned point.
        valid: () bool, the ray returned a point (missed rays are ignored).
        config: tracker settings.
    """
    v = point - sensor
    length = jnp.sqrt(jnp.sum(v * v))
    keep = jnp.maximum(length - config.free_margin, 0.0) / jnp.maximum(length, 1e-9)
    half = config.free_core * 0.5 * box.size
    crosses = segment_crosses_box(sensor, sensor + keep * v, box.center, half, box.yaw)
    return valid & (length > config.free_margin) & crosses


def free_space_counts(boxes: Box, sensor: jax.Array, points: jax.Array, valid: jax.Array,
                      config: TrackerConfig) -> jax.Array:
    """(N,) int32: for each box, how many lidar rays' free segments cross its core.

    Boxes × rays as a double ``jax.vmap`` of :func:`ray_crosses_core`. Pass
    the (subsampled) rays of one scan, e.g. ``points[::config.free_ray_stride]``.

    Args:
        boxes: Box with leading N (same frame as the points, e.g. the ego frame).
        sensor: (3,) the lidar origin in that frame.
        points: (R, 3) returned points.
        valid: (R,) bool returned-point mask.
        config: tracker settings.
    """
    per_ray = lambda b: jax.vmap(lambda p, v: ray_crosses_core(b, sensor, p, v, config))(points, valid)  # noqa: E731
    return jnp.sum(jax.vmap(per_ray)(boxes), axis=-1, dtype=jnp.int32)


def contradicted(boxes: Box, sensor: jax.Array, points: jax.Array, valid: jax.Array,
                 config: TrackerConfig) -> jax.Array:
    """(N,) bool: the scan says these boxes' cores are empty (``free_space_counts ≥ free_min_rays``)."""
    return free_space_counts(boxes, sensor, points, valid, config) >= config.free_min_rays


def point_clearance(points: jax.Array, valid: jax.Array, box: Box, min_height) -> jax.Array:
    """() smallest footprint distance from the above-ground lidar points to a box (the lidar guard).

    A point counts when it is valid and its height ``z ≥ min_height`` (ground
    returns do not); its distance is the planar distance to the box's
    footprint rectangle, 0 for a point on or inside it. Exact for the sampled
    points: the guard sees a surface only through its returns.

    Args:
        points: (R, 3) returned points (the box's frame, e.g. the ego frame of the scan).
        valid: (R,) bool returned-point mask.
        box: one box in that frame (its footprint is used).
        min_height: () points below this height (m) are ground and ignored.

    Returns:
        () the distance (m); +inf when no point counts.
    """
    dist = jax.vmap(lambda p: point_box_distance(p, box))(points[:, :2])  # (R,)
    counts = valid & (points[:, 2] >= min_height)
    return jnp.min(jnp.where(counts, dist, jnp.inf))


def lidar_guard(points: jax.Array, valid: jax.Array, control: jax.Array, dt, vehicle, margin,
                min_height) -> tuple[jax.Array, jax.Array]:
    """Should the ego stop before applying ``control``? The point-cloud safety layer.

    The ego moves by one kinematic step ``f(0, u)`` in the frame of the scan
    (the bicycle model is invariant to the starting pose). The step is refused
    when it brings the ego's footprint closer than ``min(margin, clearance
    now − 1 mm)`` to the scan's above-ground points (:func:`point_clearance`):
    a move may not end within ``margin`` of a surface the lidar sees, unless
    it leaves the ego no closer than it already is (so a car that stopped
    near a surface can still pull away). This guards against what the boxes
    miss — a detection placed a metre behind the rear face it sees, say —
    and needs nothing but the scan.

    Args:
        points: (R, 3) returned points in the ego frame of the scan.
        valid: (R,) bool.
        control: (2,) the control (v, ψ) about to be applied.
        dt: () the time it is applied for (s).
        vehicle: the ego's ``VehicleParams`` (static).
        margin: () the stand-off (m) the guard keeps; 0 turns it off.
        min_height: () points below this height (m) are ground.

    Returns:
        (stop, clearance_next): () bool, refuse the step; () the point clearance after it.
    """
    from croa_jax import geometry, kinematics

    dtype = points.dtype
    here = jnp.zeros((3,), dtype)
    nxt = kinematics.step(here, control.astype(dtype), dt, vehicle)
    clear_now = point_clearance(points, valid, geometry.ego_box(here, vehicle), min_height)
    clear_next = point_clearance(points, valid, geometry.ego_box(nxt, vehicle), min_height)
    bound = jnp.minimum(margin, clear_now - 1e-3)
    return (margin > 0) & (clear_next < bound), clear_next


def carve_memory(memory: ObstacleMemory, ego_pose: jax.Array, sensor: jax.Array, points: jax.Array,
                 valid: jax.Array, config: TrackerConfig):
    """Free the occupied slots whose remembered box the current scan sees through.

    Args:
        memory: memory with S slots (world frame).
        ego_pose: (3,) ego pose of the scan.
        sensor: (3,) lidar origin in the ego frame.
        points: (R, 3) returned points in the ego frame (subsampled).
        valid: (R,) bool.
        config: tracker settings.

    Returns:
        (memory, freed): the carved memory and the (S,) bool slots freed now.
    """
    ego_boxes = boxes_to_ego(memory.boxes, ego_pose)
    freed = (memory.hits > 0) & contradicted(ego_boxes, sensor, points, valid, config)
    return free_slots(memory, freed), freed


def free_slots(memory: ObstacleMemory, mask: jax.Array) -> ObstacleMemory:
    """The memory with the slots of ``mask`` (S,) bool emptied (no hits, never seen)."""
    return memory.replace(hits=jnp.where(mask, 0, memory.hits), last_seen=jnp.where(mask, -jnp.inf, memory.last_seen))


def free_duplicate_slots(memory: ObstacleMemory, config: TrackerConfig) -> tuple[ObstacleMemory, jax.Array]:
    """Free the occupied slots that hold the same car as a stronger slot (module docstring).

    Slot ``i`` is a duplicate when some other occupied slot ``j`` overlaps it
    with BEV IoU ≥ ``config.duplicate_iou`` and has more hits (ties: the lower
    index wins). Of a group of mutually overlapping slots only the strongest
    stays.

    Args:
        memory: memory with S slots.
        config: tracker settings.

    Returns:
        (memory with the duplicates freed, (S,) bool mask of the freed slots).
    """
    hits = memory.hits
    occupied = hits > 0
    iou = metrics.pairwise_iou(memory.boxes, memory.boxes, "bev")
    idx = jnp.arange(hits.shape[0])
    stronger = (hits[None, :] > hits[:, None]) | ((hits[None, :] == hits[:, None]) & (idx[None, :] < idx[:, None]))
    dup = occupied[:, None] & occupied[None, :] & (idx[:, None] != idx[None, :]) & (iou >= config.duplicate_iou) & stronger
    freed = jnp.any(dup, axis=1)
    return free_slots(memory, freed), freed


def planner_obstacles(memory: ObstacleMemory, ego_pose: jax.Array, config: TrackerConfig):
    """Fixed-size obstacle set for the planner from the memory.

    Confirmed slots keep their box; the others become a small placeholder box
    ``PLACEHOLDER_OFFSET`` metres behind the ego.

    Args:
        memory: memory with S slots.
        ego_pose: (3,) current ego pose (x, y, θ).
        config: tracker settings.

    Returns:
        boxes: Box with leading S; confirmed: (S,) bool.
    """
    confirmed = memory.hits >= config.min_hits
    dtype = memory.boxes.center.dtype
    behind = ego_pose[:2] - PLACEHOLDER_OFFSET * jnp.stack([jnp.cos(ego_pose[2]), jnp.sin(ego_pose[2])])
    ph_center = jnp.concatenate([behind, jnp.full((1,), 0.5 * PLACEHOLDER_SIZE, dtype)])
    c = confirmed[:, None]
    boxes = Box(
        center=jnp.where(c, memory.boxes.center, ph_center[None, :]),
        size=jnp.where(c, memory.boxes.size, jnp.full((1, 3), PLACEHOLDER_SIZE, dtype)),
        yaw=jnp.where(confirmed, memory.boxes.yaw, ego_pose[2]),
    )
    return boxes, confirmed


def boxes_to_world(boxes: Box, ego_pose: jax.Array) -> Box:
    """Move boxes from the ego frame to the world frame.

    Args:
        boxes: Box with leading D in the ego frame (origin at the ego centre on the ground).
        ego_pose: (3,) ego pose x, y, θ.

    Returns:
        Box with leading D in the world frame (z unchanged, yaw + θ).
    """
    R = rotation(ego_pose[2]).astype(boxes.center.dtype)
    origin = ego_pose[:2].astype(boxes.center.dtype).reshape((1,) * (boxes.center.ndim - 1) + (2,))
    xy = boxes.center[..., :2] @ R.T + origin
    return Box(
        center=jnp.concatenate([xy, boxes.center[..., 2:]], axis=-1),
        size=boxes.size,
        yaw=boxes.yaw + ego_pose[2],
    )


def boxes_to_ego(boxes: Box, ego_pose: jax.Array) -> Box:
    """Inverse of :func:`boxes_to_world`.

    Args:
        boxes: Box with leading D, world frame.
        ego_pose: (3,) ego pose.

    Returns:
        Box with leading D in the ego frame.
    """
    R = rotation(ego_pose[2]).astype(boxes.center.dtype)
    origin = ego_pose[:2].astype(boxes.center.dtype).reshape((1,) * (boxes.center.ndim - 1) + (2,))
    xy = (boxes.center[..., :2] - origin) @ R
    return Box(
        center=jnp.concatenate([xy, boxes.center[..., 2:]], axis=-1),
        size=boxes.size,
        yaw=boxes.yaw - ego_pose[2],
    )


def centred_on_ego(boxes: Box, ego_box: Box) -> jax.Array:
    """(D,) bool: which boxes are centred on the ego's own footprint (boundary included).

    Nothing but the ego can be where the ego is: a box whose centre lies in the
    ego's footprint is a false positive (or a badly placed box of a
    neighbour), and a memory slot whose centre the ego's footprint covers holds
    no obstacle. A box that merely *touches* the ego is kept: that is what a
    real car does when the ego is about to hit it (or is hitting it), and
    dropping it then would hide the car from the planner exactly when it
    matters (an earlier touch-based rule could let the ego drive on into cars whose
    box it had grazed).

    Args:
        boxes: Box with leading D (world frame).
        ego_box: the ego body at the current pose (no leading dimension).
    """
    return jax.vmap(lambda c: point_in_box(c, ego_box))(boxes.center[..., :2])


def behind_ego(boxes: Box, ego_box: Box, margin) -> jax.Array:
    """(D,) bool: boxes whose every footprint corner lies more than ``margin`` behind the ego's rear bumper.

    In the ego frame (x forward) a corner ``q`` is behind when
    ``q_x < −L/2 − margin`` (``L`` the ego length).

    Args:
        boxes: Box with leading D (world frame).
        ego_box: the ego body at the current pose (no leading dimension).
        margin: () metres (≥ 0; +inf: nothing is behind).
    """
    def one(box):
        corners = jax.vmap(lambda c: to_box_frame(c, ego_box))(box_vertices(box))  # (4, 2) in the ego frame
        return jnp.all(corners[:, 0] < -0.5 * ego_box.size[0] - margin)

    return jax.vmap(one)(boxes)


def forget_behind_ego(memory: ObstacleMemory, ego_box: Box, margin) -> ObstacleMemory:
    """Free the slots whose box lies wholly behind the ego (:func:`behind_ego`): passed cars."""
    return free_slots(memory, behind_ego(memory.boxes, ego_box, margin))


def forget_under_ego(memory: ObstacleMemory, ego_box: Box) -> ObstacleMemory:
    """Free the slots whose box centre the ego's footprint covers (see :func:`centred_on_ego`).

    The ego standing on a slot's centre proves that the remembered box was
    wrong. (Slots are also freed by :func:`carve_memory` and
    :func:`forget_behind_ego`; never merely for being out of view.)
    """
    return free_slots(memory, centred_on_ego(memory.boxes, ego_box))
