"""The paper's experiment end to end: lidar + detector + planner in the loop (SPEC §8–9, issue 7).

Protocol (paper Sec. IV, SPEC §9). For each method (CROA, OMPC, RDA, PF) and
each of ``B`` jittered multi-lane scenarios (the same ``B`` scenarios for every
method, so comparisons are paired), a closed loop runs in ticks of
``tick_dt = 0.1`` s (the lidar's 10 Hz). At tick ``t`` (time ``t·tick_dt``):

1. **sense** — the lidar scans from the ego pose ``s_t`` ("boxes" backend of
   :mod:`croa_jax.lidar_mjx`); the ground-truth number of points on the target
   comes from the per-ray geom ids; the frame is *detectable* when it is
   ``≥ 10`` and *occluded* otherwise;
2. **detect** — the shipped SECOND detector (:mod:`croa_jax.second`) turns the
   (R, 4) point cloud into scored boxes (ego frame);
3. **perceive** — :mod:`croa_jax.perception` screens the detections (score,
   size, centred on the ego, wholly behind the ego, free space of the scan) and associates them: the
   target Gaussian (association gated at the prior, mean = latest target
   detection, covariance growing while unseen, scenario prior before the
   first detection) and the persistent obstacle memory (fixed ``K`` slots,
   carved by the scan's free space, running-mean boxes of the detections
   whose centre a slot contains, duplicate slots of one car and passed cars
   freed; see that module's
   docstring for how detections become the planner's obstacles);
   in ``oracle`` mode the planner instead gets the ground-truth obstacle boxes
   and the scenario prior of the target (ablation), while the lidar and the
   detector still run so that the frame metrics are the same;
4. **plan** — every ``plan_every = 3`` ticks (the planner's Δt = 0.3 s) the
   planner's ``step`` returns a control, which is held until the next plan;
5. **guard** — the lidar guard (ours, not the paper's;
   :func:`croa_jax.perception.lidar_guard`) refuses the held control, and the
   ego stops for this tick (speed 0, steering kept), when the step would bring
   its footprint within ``guard_margin`` (0.3 m) of the scan's above-ground
   points (unless it leaves the ego no closer than it is): a safety layer that
   needs nothing but the scan, against what the boxes miss (in the H100
   1,000-run evaluation of session 5, PF drove into a car whose detected box
   sat 1 m behind the rear face the lidar saw). Guard stops are recorded
   (``guard_stop``, ``guard_stops`` in the results), never hidden;
6. **act** — the ego moves by forward Euler over ``tick_dt``
   (:func:`croa_jax.kinematics.step`).

A run ends when the ego centre comes within ``reach_distance`` (10 m, as
:class:`croa_jax.rollout.SimConfig`) of the target centre, when it has stood
still for ``stuck_time`` (5 s: a standing ego in a static scene only repeats
its last frame, so the time limit would merely multiply that frame), or at
``time_limit`` (20 s); frames after the end are *inactive* and excluded from
every metric. Runs that do not reach the target are ``stuck_runs``; for each
of them :func:`unreached_runs` reads why from its final standing stretch
(``planner_stop``, ``safety_check``, ``lidar_guard`` or ``time_limit``) and
records where it ended (``unreached_causes`` / ``unreached_runs`` in the
results, the figure ``unreached_runs.png``).
(The loop is this module's own rather than :func:`croa_jax.rollout.simulate`
because perception here is stateful — tracker and obstacle memory — and runs
at every tick, not only at planning instants.) The collision metric always uses
ground truth: the ego box overlapping any obstacle or the target box.

Per-frame record (:class:`FrameRecord`): ego pose, control, target points
(ground truth from geom ids) and the same count with every other object
removed (for KITTI's occlusion level), detectable / occluded flags, the
detections (ego frame) and their KITTI levels, their greedy matches to the
ground truth cars (BEV and 3D IoU), the ground-truth target box (ego frame)
and its KITTI level, the planner's target Gaussian, the obstacle memory's
slots and the number of confirmed ones, collision and clearance.

AP_R40 (Table 1) is computed over the *detectable* active frames at IoU 0.7 in
**BEV** (3D reported too). Each frame's ground truth is every car of the
scene: the target with its KITTI level (virtual-camera height, lidar
occlusion level, truncation: :mod:`croa_jax.metrics`) and the obstacles with
level 3 — KITTI's "don't care": a detection of an obstacle counts neither as a
true nor as a false positive, since Table 1 scores the *target's* detection.
Detections carry their own level (image height), as KITTI ignores
unmatched detections that are too small for the evaluated difficulty.
Matching happens inside the jitted loop (:func:`croa_jax.metrics.match_iou` on the BEV
and 3D IoUs of :func:`croa_jax.metrics.pairwise_iou_bev_3d`, i.e. :func:`croa_jax.metrics.match_frame`);
the precision/recall aggregation is :func:`croa_jax.metrics.precision_recall_points`,
which reproduces :func:`croa_jax.metrics.ap_r40` exactly (tested).

Batching, compilation and devices. The loop is written for one run and
batched over runs (see ``strategy`` below); the batch is sharded over all devices on a 1-D mesh
with axis ``"batch"`` (``jax.sharding.NamedSharding``; each compiled piece is
a ``shard_map`` of the batched functions, so it is the same code on 1 CPU, on
8 fake CPU devices and on several GPUs). The time loop runs on the host, one
tick per call: ``sense`` (lidar, detector, perception, frame metrics) and
``act`` (motion, end of run) are compiled once per evaluation and shared by
every method; only the planner's ``plan`` (every ``plan_every`` ticks) is
compiled per method. Every ``segment_periods`` planning periods the progress
bar advances and the loop stops once every run has ended. The sensing tick
(scan, detector, perception) and the planner are batched by
``EvaluationConfig.strategy`` (:func:`batch_over_runs`): on a CPU ("map")
they go through the batch one run at a time (``lax.map``) and a ``lax.cond``
skips the runs that have already ended, so a batch costs about what its
active runs cost; on accelerators ("chunks") the sensing sorts the active
runs first and ``vmap``s the batch in ``chunks`` chunks, skipping the chunks
that hold none (in the H100 4 × 1,000-run evaluation about half of the sensed
frames belonged to ended runs), and the planner is ``vmap``-ed; "vmap"
(``--strategy vmap``, the accelerator default before session 5) computes
every run at every tick, ended ones included.

Confidence intervals: 95 % cluster bootstrap over runs (see
:func:`summarize_runs`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from croa_jax import types
from croa_jax import geometry, kinematics, perception
from croa_jax.perception import TrackerConfig
from croa_jax.sharding import BATCH_AXIS, batch_mesh, pad_batch, replicate, shard_batch  # noqa: F401 (public here too)
from croa_jax.types import Box, Scenario, VehicleParams

METHODS = ("croa", "ompc", "rda", "pf")
PERCEPTION_MODES = ("detector", "oracle")
STRATEGIES = ("auto", "map", "vmap", "chunks")
DETECTABLE_MIN_POINTS = 10

#: Paper Table 1 (CARLA, SECOND, 20 runs); ratios as fractions, AP in percent.
PAPER_TABLE1 = {
    "croa": {"detectable_frames": 764, "occlusion_ratio": 0.467, "ap_r40_moderate": 82.5, "ap_r40_hard": 75.0},
    "ompc": {"detectable_frames": 542, "occlusion_ratio": 0.613, "ap_r40_moderate": 77.5, "ap_r40_hard": 75.0},
    "rda": {"detectable_frames": 352, "occlusion_ratio": 0.680, "ap_r40_moderate": 80.0, "ap_r40_hard": 70.0},
    "pf": {"detectable_frames": 45, "occlusion_ratio": 0.971, "ap_r40_moderate": 0.0, "ap_r40_hard": 0.0},
}


# =============================================================================== statistics


def bootstrap_weights(num_runs: int, n_boot: int, seed: int) -> np.ndarray:
    """Multinomial resampling counts: row r says how often each run is drawn.

    Args:
        num_runs: B (> 0).
        n_boot: number of bootstrap resamples (> 0).
        seed: NumPy seed (explicit, so CIs are reproducible).

    Returns:
        (n_boot, B) float array, every row sums to B.
    """
    if num_runs <= 0 or n_boot <= 0:
        raise ValueError(f"num_runs and n_boot must be positive, got {num_runs}, {n_boot}")
    rng = np.random.default_rng(seed)
    return rng.multinomial(num_runs, np.full(num_runs, 1.0 / num_runs), size=n_boot).astype(float)


def percentile_ci(samples, level: float = 0.95) -> list:
    """Percentile interval of bootstrap replicates (non-finite replicates dropped).

    Args:
        samples: (n,) replicates.
        level: coverage, e.g. 0.95.

    Returns:
        [lo, hi] as floats, or [None, None] when no replicate is finite.
    """
    samples = np.asarray(samples, float).reshape(-1)
    samples = samples[np.isfinite(samples)]
    if samples.size == 0:
        return [None, None]
    lo, hi = np.percentile(samples, [50 * (1 - level), 50 * (1 + level)])
    return [float(lo), float(hi)]


def _safe_div(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(b > 0, a / np.where(b > 0, b, 1.0), np.nan)


def hist_quantile(hist: np.ndarray, q: float) -> np.ndarray:
    """Quantile of integer counts given as histograms (``np.quantile(..., method="inverted_cdf")``).

    Args:
        hist: (..., P) number of frames with 0 … P−1 target points.
        q: quantile in [0, 1].

    Returns:
        (...) the smallest value v whose cumulative fraction is ≥ q (NaN for an empty histogram).
    """
    cum = np.cumsum(hist, axis=-1)
    total = cum[..., -1:]
    frac = _safe_div(cum, total)
    idx = np.argmax(frac >= q - 1e-12, axis=-1).astype(float)
    return np.where(total[..., 0] > 0, idx, np.nan)


class RunStats:
    """Per-run sufficient statistics of one method, for the estimates and the bootstrap.

    Notation: ``B`` runs, ``T`` frames. Metrics (over active frames):
    ``frames``, ``detectable_frames`` (target points ≥ 10), ``occlusion_ratio``
    = 1 − detectable/frames (pooled over runs, as Table 1),
    ``target_points_{mean,median,top15}`` (top15 = 85th percentile: the count
    exceeded only by the best 15 % of frames), ``time_to_target_mean`` (over
    runs that reached the target), ``collisions`` (runs with a ground-truth
    overlap), ``collision_frames``, ``stuck_runs`` (runs that did not reach the
    target before the time limit), ``reached_runs``.
    """

    def __init__(self, active, target_points, reached, time_to_target, collision):
        """Args:
            active: (B, T) bool, frames inside each run.
            target_points: (B, T) int lidar points on the target.
            reached: (B,) bool, run reached the target.
            time_to_target: (B,) seconds (ignored where not reached).
            collision: (B, T) bool, ego overlaps a ground-truth box.
        """
        active = np.asarray(active, bool)
        pts = np.asarray(target_points).astype(np.int64)
        if active.ndim != 2 or pts.shape != active.shape:
            raise ValueError(f"active and target_points must be (B, T) alike, got {active.shape}, {pts.shape}")
        self.num_runs = active.shape[0]
        self.frames = active.sum(1).astype(float)
        detectable = active & (pts >= DETECTABLE_MIN_POINTS)
        self.detectable = detectable.sum(1).astype(float)
        self.points_sum = np.where(active, pts, 0).sum(1).astype(float)
        pmax = int(np.max(np.where(active, pts, 0), initial=0)) + 1
        self.hist = np.stack(
            [np.bincount(np.clip(pts[b][active[b]], 0, None), minlength=pmax)[:pmax] for b in range(self.num_runs)]
        ).astype(float)
        self.reached = np.asarray(reached, bool).astype(float)
        self.ttt = np.where(self.reached > 0, np.nan_to_num(np.asarray(time_to_target, float)), 0.0)
        coll = np.asarray(collision, bool) & active
        self.collided = coll.any(1).astype(float)
        self.collision_frames = coll.sum(1).astype(float)

    def statistics(self, w: np.ndarray) -> dict:
        """Every metric for run weights ``w``: (B,) ones for the estimate, (n, B) counts for the bootstrap."""
        frames = w @ self.frames
        det = w @ self.detectable
        hist = w @ self.hist
        return {
            "frames": frames,
            "detectable_frames": det,
            "occlusion_ratio": 1.0 - _safe_div(det, frames),
            "target_points_mean": _safe_div(w @ self.points_sum, frames),
            "target_points_median": hist_quantile(hist, 0.5),
            "target_points_top15": hist_quantile(hist, 0.85),
            "time_to_target_mean": _safe_div(w @ (self.ttt * self.reached), w @ self.reached),
            "collisions": w @ self.collided,
            "collision_frames": w @ self.collision_frames,
            "stuck_runs": w @ (1.0 - self.reached),
            "reached_runs": w @ self.reached,
        }


_INT_METRICS = ("frames", "detectable_frames", "collisions", "collision_frames", "stuck_runs", "reached_runs")


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def summarize_runs(stats: RunStats, weights: np.ndarray, level: float = 0.95) -> dict:
    """Point estimates and cluster-bootstrap CIs of every metric of one method.

    Args:
        stats: the method's :class:`RunStats`.
        weights: (n_boot, B) resampling counts from :func:`bootstrap_weights`.
        level: CI level.

    Returns:
        ``{"runs": B, metric: value, ..., "ci95": {metric: [lo, hi]}}``.
    """
    est = stats.statistics(np.ones(stats.num_runs))
    boot = stats.statistics(weights)
    out: dict = {"runs": int(stats.num_runs)}
    for k, v in est.items():
        out[k] = int(round(float(v))) if k in _INT_METRICS else _num(v)
    out["ci95"] = {k: percentile_ci(boot[k], level) for k in est if k != "frames"}
    return out


def paired_differences(stats: RunStats, reference: RunStats, weights: np.ndarray, level: float = 0.95,
                       keys=("occlusion_ratio", "detectable_frames", "target_points_mean",
                             "time_to_target_mean")) -> dict:
    """Method minus reference over the same scenarios, with paired bootstrap CIs.

    Args:
        stats, reference: :class:`RunStats` of two methods over the same B scenarios.
        weights: (n_boot, B) resampling counts (shared, hence paired).
        level: CI level.
        keys: metrics to compare.

    Returns:
        ``{metric: {"difference": d, "ci95": [lo, hi], "excludes_zero": bool}}``.
    """
    if stats.num_runs != reference.num_runs:
        raise ValueError("paired differences need the same runs for both methods")
    ones = np.ones(stats.num_runs)
    e_m, e_r = stats.statistics(ones), reference.statistics(ones)
    b_m, b_r = stats.statistics(weights), reference.statistics(weights)
    out = {}
    for k in keys:
        ci = percentile_ci(b_m[k] - b_r[k], level)
        out[k] = {
            "difference": _num(e_m[k] - e_r[k]),
            "ci95": ci,
            "excludes_zero": bool(ci[0] is not None and (ci[0] > 0 or ci[1] < 0)),
        }
    return out


def detection_flags(matched: np.ndarray, det_valid: np.ndarray, det_level: np.ndarray, target_level: np.ndarray,
                    difficulty: int):
    """KITTI true/false-positive flags of every detection for one difficulty.

    Ground truth index 0 is the target (evaluated at its level); indices ≥ 1
    are obstacles (level 3, "don't care").

    Args:
        matched: (..., D) int greedy match per detection: −1 none, 0 target, k ≥ 1 obstacle k − 1.
        det_valid: (..., D) bool.
        det_level: (..., D) int detection levels.
        target_level: (...) int target level per frame.
        difficulty: 0 easy, 1 moderate, 2 hard.

    Returns:
        is_tp: (..., D) bool; is_fp: (..., D) bool; gt_counts: (...) bool (the
        target counts as ground truth at this difficulty).
    """
    gt_counts = np.asarray(target_level) <= difficulty
    is_tp = det_valid & (matched == 0) & gt_counts[..., None]
    is_fp = det_valid & (matched < 0) & ~(det_level > difficulty)
    return is_tp, is_fp, gt_counts


def ap_from_flags(scores, is_tp, is_fp, num_gt: int) -> float:
    """AP_R40 in percent from flattened detection flags (:func:`croa_jax.metrics.precision_recall_points`)."""
    from croa_jax import metrics

    keep = is_tp | is_fp
    curve = metrics.precision_recall_points(scores[keep], is_tp[keep], is_fp[keep], int(num_gt))
    return float(100.0 * curve[1:].mean())


def ap_with_ci(rec: dict, frame_mask: np.ndarray, difficulty: int, mode: str, weights: np.ndarray,
               level: float = 0.95, block: int = 25):
    """AP_R40 (percent) over the masked frames, with a cluster-bootstrap CI over runs.

    A bootstrap resample repeats whole runs: its AP is that of the pooled
    detections with each detection weighted by its run's resampling count
    (:func:`croa_jax.metrics.precision_recall_points` with ``weights``, ``block``
    resamples at a time) — the same numbers as concatenating the drawn runs
    and calling :func:`ap_from_flags` on each resample (tested against exactly
    that), without re-pooling per resample.

    Args:
        rec: records of one method (``det_score``, ``det_valid``, ``det_level``,
            ``det_match_{mode}``, ``target_level``), arrays with leading (B, T).
        frame_mask: (B, T) bool, frames to score (active and detectable).
        difficulty: 0, 1, 2.
        mode: "bev" or "3d".
        weights: (n, B) integer resampling counts (n may be 0).
        level: CI level.
        block: resamples evaluated together (memory ∝ block × detections).

    Returns:
        (ap, [lo, hi], num_gt): ``ap`` is None when no frame has a counted target.
    """
    from croa_jax import metrics

    if int(block) < 1:
        raise ValueError(f"block must be a positive integer, got {block}")
    tp, fp, gtc = detection_flags(np.asarray(rec[f"det_match_{mode}"]), np.asarray(rec["det_valid"], bool),
                                  np.asarray(rec["det_level"]), np.asarray(rec["target_level"]), difficulty)
    fm = np.asarray(frame_mask, bool)
    B = fm.shape[0]
    keep = fm[..., None] & (tp | fp)
    run_of = np.nonzero(keep)[0]  # the run of each kept detection
    scores, is_tp, is_fp = np.asarray(rec["det_scores"], float)[keep], tp[keep], fp[keep]
    gt_per_run = (gtc & fm).sum(axis=1).astype(float)

    def ap_of(w: np.ndarray) -> np.ndarray:
        """(n,) AP in percent (NaN where the resample has no counted target) for (n, B) run weights."""
        n_gt = w @ gt_per_run
        curve = metrics.precision_recall_points(scores, is_tp, is_fp, n_gt, weights=w[:, run_of])
        return np.where(n_gt > 0, 100.0 * curve[:, 1:].mean(axis=1), np.nan)

    est = ap_of(np.ones((1, B)))[0]
    n_gt = int(gt_per_run.sum())
    est = None if not np.isfinite(est) else float(est)
    weights = np.asarray(weights, float).reshape(-1, B)
    if est is None or weights.shape[0] == 0:
        return est, [None, None], n_gt
    boots = np.concatenate([ap_of(weights[i:i + block]) for i in range(0, weights.shape[0], block)])
    return est, percentile_ci(boots, level), n_gt


# =============================================================================== configuration


def _default_lidar():
    from croa_jax.lidar_mjx import LidarConfig

    # 64 channels, ±13.45°, 10 Hz, 100 m as the paper / SPEC §8; 1,024 points a
    # ring (65,536 rays) instead of the sensor default 2,048 so that the default
    # command (4 methods × 20 runs, detector in the loop) fits the 5-minute
    # budget on a 2-core CPU (see README / benchmarks/bench_evaluation.py).
    return LidarConfig(points_per_ring=1024)


def _default_planner():
    from croa_jax.planner import PlannerConfig

    return PlannerConfig()


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """Settings of the closed-loop evaluation (static, hashable; validated).

    Attributes:
        scenario: registered scenario name (``croa_jax.scenarios``).
        perception: "detector" (lidar + SECOND + tracker feed the planner) or
            "oracle" (ground-truth obstacles and the scenario's target prior).
        tick_dt: perception period in seconds (lidar scan + detector every tick; 0.1 = 10 Hz).
        plan_every: planning period in ticks; the planner's Δt must equal
            ``plan_every · tick_dt`` (0.3 s).
        time_limit: a run ends at this time (s) if the target is not reached.
        reach_distance: a run ends when the ego centre is within this distance (m)
            of the true target centre (as ``rollout.SimConfig.reach_distance``).
        stuck_time: a run also ends, as *stuck*, once the applied speed has stayed
            below ``stuck_speed`` for this many seconds (the scene is static, so a
            standing ego only repeats the same frame); 0 disables it, so runs
            that never reach the target last until ``time_limit``.
        stuck_speed: speed (m/s) under which the ego counts as standing.
        lidar: the evaluation lidar (``lidar_mjx.LidarConfig``).
        tracker: association / tracking settings (``perception.TrackerConfig``).
        planner: the planners' shared ``planner.PlannerConfig``.
        run_detector: run the detector (always in "detector" mode; in "oracle"
            mode it only feeds the AP metrics, False skips it and AP is null).
        strategy: how the detector and the planner are batched over runs:
            "map" (one run at a time, ended runs skipped), "vmap", "chunks"
            (``chunks`` vmapped chunks, active runs first, chunks without an
            active run skipped), or "auto" ("map" on a CPU, "chunks" on
            accelerators); see :func:`batch_over_runs`. Active runs get the
            same values under every strategy. "chunks" applies to the sensing
            step only; the planner then runs with "vmap".
        chunks: number of chunks of the "chunks" strategy.
        guard_margin: stand-off (m) of the lidar guard (:func:`croa_jax.perception.lidar_guard`):
            a tick's control is replaced by a stop when its step would end closer than this to
            the scan's above-ground points; 0 turns the guard off.
        guard_min_height: lidar points below this height (m) are ground for the guard.
        ap_mode: "bev" (Table 1's AP_R40 here) or "3d" for the headline AP; both are reported.
        iou_threshold: IoU a detection must exceed to match (0.7, cars).
        segment_periods: planning periods between progress updates and end-of-batch checks.
        max_batch: most runs in one batched call; more runs are split into equal chunks.
        n_boot: bootstrap resamples for the CIs of the frame metrics.
        n_boot_ap: bootstrap resamples for the CIs of AP_R40 (0: no AP CI).
        ci_level: confidence level of every interval.
        start_offset: (dx, dy, dθ) added to every run's initial ego pose after the
            scenario draw (m, m, rad; default none). For sensitivity studies: the
            closed loop amplifies differences at the level of float rounding, so
            a shift of 10 µm already moves the 20-run Table 1 figures as much as
            another CPU does (``benchmarks/table1_sensitivity.py``).
    """

    scenario: str = "multilane"
    perception: str = "detector"
    tick_dt: float = 0.1
    plan_every: int = 3
    time_limit: float = 20.0
    reach_distance: float = 10.0
    stuck_time: float = 5.0
    stuck_speed: float = 0.1
    lidar: Any = dataclasses.field(default_factory=_default_lidar)
    tracker: TrackerConfig = TrackerConfig()
    planner: Any = dataclasses.field(default_factory=_default_planner)
    run_detector: bool = True
    strategy: str = "auto"
    chunks: int = 4
    guard_margin: float = 0.3
    guard_min_height: float = 0.3
    ap_mode: str = "bev"
    iou_threshold: float = 0.7
    segment_periods: int = 10
    max_batch: int = 100
    n_boot: int = 1000
    n_boot_ap: int = 200
    ci_level: float = 0.95
    start_offset: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        from croa_jax import scenarios
        from croa_jax.lidar_mjx import LidarConfig
        from croa_jax.planner import PlannerConfig

        scenarios.get_scenario(self.scenario)  # raises for an unknown name
        if self.perception not in PERCEPTION_MODES:
            raise ValueError(f"perception must be one of {', '.join(PERCEPTION_MODES)}, got {self.perception!r}")
        for name in ("tick_dt", "time_limit"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite positive number, got {v!r}")
        if not (isinstance(self.reach_distance, (int, float)) and math.isfinite(self.reach_distance)
                and self.reach_distance > 0):
            raise ValueError(f"reach_distance must be a finite positive number, got {self.reach_distance!r}")
        for name in ("stuck_time", "stuck_speed", "guard_margin", "guard_min_height"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        for name in ("plan_every", "segment_periods", "max_batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("n_boot", "n_boot_ap"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
        if self.n_boot < 1:
            raise ValueError("n_boot must be >= 1")
        if not 0.0 < self.ci_level < 1.0:
            raise ValueError(f"ci_level must lie in (0, 1), got {self.ci_level}")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        if isinstance(self.chunks, bool) or not isinstance(self.chunks, (int, np.integer)) or self.chunks < 1:
            raise ValueError(f"chunks must be a positive integer, got {self.chunks!r}")
        if self.ap_mode not in ("bev", "3d"):
            raise ValueError(f"ap_mode must be 'bev' or '3d', got {self.ap_mode!r}")
        if not 0.0 <= self.iou_threshold < 1.0:
            raise ValueError(f"iou_threshold must lie in [0, 1), got {self.iou_threshold}")
        if not isinstance(self.lidar, LidarConfig):
            raise ValueError(f"lidar must be a LidarConfig, got {type(self.lidar).__name__}")
        if not isinstance(self.tracker, TrackerConfig):
            raise ValueError(f"tracker must be a TrackerConfig, got {type(self.tracker).__name__}")
        if not isinstance(self.planner, PlannerConfig):
            raise ValueError(f"planner must be a PlannerConfig, got {type(self.planner).__name__}")
        if abs(self.planner.dt - self.plan_every * self.tick_dt) > 1e-9:
            raise ValueError(
                f"planner.dt ({self.planner.dt} s) must equal plan_every × tick_dt "
                f"({self.plan_every} × {self.tick_dt} s)"
            )
        offset = self.start_offset
        if (not isinstance(offset, (tuple, list)) or len(offset) != 3
                or not all(isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)
                           and math.isfinite(v) for v in offset)):
            raise ValueError(f"start_offset must be three finite numbers (dx, dy, dθ), got {offset!r}")
        object.__setattr__(self, "start_offset", tuple(float(v) for v in offset))
        if self.perception == "detector" and not self.run_detector:
            raise ValueError("run_detector=False is only allowed with oracle perception")

    @property
    def num_ticks(self) -> int:
        """Ticks within the time limit."""
        return int(math.ceil(self.time_limit / self.tick_dt - 1e-9))

    @property
    def periods_per_segment(self) -> int:
        """Planning periods per jitted call (``segment_periods``, fewer if the whole run is shorter)."""
        return min(self.segment_periods, int(math.ceil(self.num_ticks / self.plan_every)))

    @property
    def ticks_per_segment(self) -> int:
        return self.periods_per_segment * self.plan_every

    @property
    def num_segments(self) -> int:
        return int(math.ceil(self.num_ticks / self.ticks_per_segment))

    def to_dict(self) -> dict:
        """JSON-friendly description (nested configs as dicts)."""
        return types.to_jsonable(self)


# =============================================================================== closed loop


@struct.dataclass
class FrameRecord:
    """What is recorded at one tick of one run (batched: leading (B, T)).

    Attributes:
        time: () seconds.
        active: () bool, the run had not ended before this tick.
        pose: (3,) ego pose at the scan.
        control: (2,) control applied after the scan.
        target_points: () int32 lidar points on the target (ground truth, geom ids).
        target_points_alone: () int32 points the target gets with every other object removed.
        detectable: () bool, ``target_points ≥ 10``; occluded: () its negation.
        det_boxes: Box (D,) detections, ego frame; det_scores: (D,); det_valid: (D,) bool.
        det_level: (D,) int32 KITTI level of each detection (image height).
        det_match_bev / det_match_3d: (D,) int32 greedy match to the ground-truth cars
            (−1 none, 0 target, k ≥ 1 obstacle k − 1) at IoU > threshold.
        target_box: Box () ground-truth target, ego frame.
        target_level: () int32 KITTI level of the target (3 = ignored).
        target_det_index: () int32 detection associated with the target by the tracker (−1 none).
        track_mean: (2,) planner's target mean; track_cov: (2, 2) its covariance.
        confirmed_obstacles: () int32 obstacle slots handed to the planner.
        collision: () bool, ego box overlaps a ground-truth box (obstacles or target).
        clearance: () exact min distance between the ego box and the ground-truth boxes.
        collision_risk: () bool, the planner's safety check fired at the latest plan.
        guard_stop: () bool, the lidar guard replaced this tick's control by a stop.
        memory_boxes: Box (S,) obstacle memory slots after this tick's update (world frame;
            in oracle mode the unused memory); memory_hits: (S,) int32 their hit counts.
    """

    time: jax.Array
    active: jax.Array
    pose: jax.Array
    control: jax.Array
    target_points: jax.Array
    target_points_alone: jax.Array
    detectable: jax.Array
    occluded: jax.Array
    det_boxes: Box
    det_scores: jax.Array
    det_valid: jax.Array
    det_level: jax.Array
    det_match_bev: jax.Array
    det_match_3d: jax.Array
    target_box: Box
    target_level: jax.Array
    target_det_index: jax.Array
    track_mean: jax.Array
    track_cov: jax.Array
    confirmed_obstacles: jax.Array
    collision: jax.Array
    clearance: jax.Array
    collision_risk: jax.Array
    guard_stop: jax.Array
    memory_boxes: Box
    memory_hits: jax.Array


@struct.dataclass
class LoopCarry:
    """State of one run between ticks.

    Attributes:
        tick: () int32 next tick index.
        pose: (3,) ego pose.
        control: (2,) control held since the last plan.
        track: the target track; memory: the obstacle memory.
        done: () bool run ended; reached: () bool target reached; reach_time: () seconds.
        still_time: () seconds the ego has been standing; stuck: () bool run ended as stuck.
        risk: () bool safety flag of the latest plan.
        key: PRNG key of the run's sensing noise.
        guard_points: (R', 3) the latest scan's free-space rays' points (ego frame of that scan),
            read by the lidar guard; guard_valid: (R',) bool.
    """

    tick: jax.Array
    pose: jax.Array
    control: jax.Array
    track: perception.TargetTrack
    memory: perception.ObstacleMemory
    done: jax.Array
    reached: jax.Array
    reach_time: jax.Array
    still_time: jax.Array
    stuck: jax.Array
    risk: jax.Array
    key: jax.Array
    guard_points: jax.Array
    guard_valid: jax.Array


class Detector(NamedTuple):
    """The detector in the loop, for one scan (the loop batches it, see :func:`batch_over_runs`).

    ``fn(params, points (R, 4), valid (R,)) -> (boxes Box (D,), scores (D,), valid (D,))``
    in the ego frame of the scan.
    """

    fn: Callable
    params: Any
    max_detections: int


def make_detector(model_config, params) -> Detector:
    """Wrap :mod:`croa_jax.second` weights as the loop's :class:`Detector` (:func:`croa_jax.second.detect`)."""
    from croa_jax import second

    def fn(p, points, valid):
        det = second.detect(p, points.astype(jnp.float32), model_config, valid=valid)
        return det.boxes, det.scores, det.valid

    return Detector(fn=fn, params=params, max_detections=int(model_config.max_detections))


def resolve_strategy(strategy: str) -> str:
    """``"auto"`` → ``"map"`` on a CPU backend, ``"chunks"`` elsewhere; other values pass through.

    "chunks" on accelerators since session 5 ("vmap" before); active runs get the same
    values under both, and the measured H100 times are in ``benchmarks/REPORT.md``.
    """
    if strategy == "auto":
        return "map" if jax.default_backend() == "cpu" else "chunks"
    return strategy


def batch_over_runs(fn: Callable, skip: Callable, strategy: str, chunks: int = 4) -> Callable:
    """Batch a one-run function over the leading axis of its arguments.

    Args:
        fn: ``fn(*args) -> out`` for one run.
        skip: ``skip(*args) -> out`` of the same structure, used for ended runs.
        strategy: "vmap" (``jax.vmap(fn)``; ended runs are computed anyway),
            "map" (``lax.map`` one run at a time with a ``lax.cond`` on the
            run's ``active`` flag, so ended runs cost nothing; on XLA:CPU this
            also keeps each run's working set in cache and is faster than a
            wide ``vmap`` of the detector or of the QP solver), or "chunks"
            (accelerators: the runs are permuted so that the active ones come
            first, cut into ``chunks`` equal chunks that ``lax.map`` visits in
            turn, each a ``vmap`` of ``fn`` — or of ``skip`` when the chunk
            holds no active run, a real branch since the predicate is not
            batched — and permuted back; a batch where half of the runs have
            ended then costs about half a "vmap" batch, while each active
            run gets ``fn``'s values as under "vmap").
        chunks: number of chunks of the "chunks" strategy (static; at most B).

    Returns:
        ``batched(active (B,), *args with leading B) -> out with leading B``.
    """
    if strategy == "vmap":
        return lambda active, *args: jax.vmap(fn)(*args)
    if strategy == "chunks":
        return _chunked(fn, skip, chunks)

    def batched(active, *args):
        def body(xs):
            a, rest = xs[0], xs[1:]
            return jax.lax.cond(a, lambda r: fn(*r), lambda r: skip(*r), rest)

        return jax.lax.map(body, (active,) + tuple(args))

    return batched


def _chunked(fn: Callable, skip: Callable, chunks: int) -> Callable:
    """The "chunks" strategy of :func:`batch_over_runs` (active runs first, inactive chunks skipped)."""

    def batched(active, *args):
        B = active.shape[0]
        n = min(int(chunks), B)
        c = -(-B // n)  # chunk size; the sorted batch is padded to n c with copies of its last run
        order = jnp.argsort(~active, stable=True)  # active runs first, each group in batch order
        pad = n * c - B

        def arrange(a):
            a = a[order]
            if pad:
                a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0)
            return a.reshape((n, c) + a.shape[1:])

        act = arrange(active)
        if pad:
            act = act.reshape(-1).at[B:].set(False).reshape(n, c)
        xs = jax.tree_util.tree_map(arrange, tuple(args))

        def body(chunk):
            a, rest = chunk
            return jax.lax.cond(jnp.any(a), lambda r: jax.vmap(fn)(*r), lambda r: jax.vmap(skip)(*r), rest)

        out = jax.lax.map(body, (act, xs))
        inverse = jnp.zeros((B,), order.dtype).at[order].set(jnp.arange(B, dtype=order.dtype))
        return jax.tree_util.tree_map(lambda o: o.reshape((n * c,) + o.shape[2:])[inverse], out)

    return batched


@functools.lru_cache(maxsize=1)
def load_detector() -> Detector:
    """The shipped SECOND detector (:func:`croa_jax.second.load_pretrained`), loaded once."""
    from croa_jax import second

    return make_detector(*second.load_pretrained())


def _no_detections(max_det: int, dtype):
    boxes = Box(center=jnp.zeros((max_det, 3), dtype), size=jnp.ones((max_det, 3), dtype),
                yaw=jnp.zeros((max_det,), dtype))
    return boxes, jnp.zeros((max_det,), dtype), jnp.zeros((max_det,), bool)


def _target_alone_points(scene, scenario: Scenario, scan, lidar_cfg) -> jax.Array:
    """Points the target would get with every other object removed (ground kept): KITTI occlusion level."""
    from croa_jax import lidar_mjx

    tgt = scenario.target
    dtype = scan.origins.dtype
    center = tgt.center[None].astype(dtype)
    half = 0.5 * tgt.size[None].astype(dtype)
    yaw_cs = jnp.stack([jnp.cos(tgt.yaw), jnp.sin(tgt.yaw)])[None].astype(dtype)
    gid_t = scene.meta.target_geom_ids[0]
    fn = lambda o, d: lidar_mjx.ray_boxes(o, d, center, half, yaw_cs, (gid_t,), scene.meta.ground_geom_id)  # noqa: E731
    dist, gid = jax.vmap(fn)(scan.origins, scan.directions)
    return jnp.sum((gid == gid_t) & (dist <= lidar_cfg.range), dtype=jnp.int32)


def _ego_clearance(pose, boxes: Box, vehicle: VehicleParams):
    from croa_jax import mpc

    ego = geometry.ego_box(pose, vehicle)
    overlap = jax.vmap(lambda b: geometry.boxes_overlap(ego, b))(boxes)
    clear = mpc.ego_clearances(pose, boxes, vehicle)
    return jnp.any(overlap), jnp.min(clear)


def _free_ray_channels(lidar) -> np.ndarray:
    """The channels :func:`_free_space_rays` keeps: the downward ones (all, if none points down)."""
    down = np.nonzero(lidar.elevations < 0)[0]
    return down if down.size else np.arange(int(lidar.channels))


def _free_ray_count(lidar, stride: int) -> int:
    """R', the number of rays :func:`_free_space_rays` keeps per scan."""
    return len(_free_ray_channels(lidar)) * len(range(0, int(lidar.points_per_ring), stride))


def _free_space_rays(points, valid, lidar, stride: int):
    """The rays of the free-space test: every ``stride``-th azimuth of the downward channels.

    Args:
        points: (B, R, 4) point clouds (ray r = i P + j, channel-major).
        valid: (B, R) bool.
        lidar: the ``LidarConfig`` of the scans.
        stride: azimuth stride.

    Returns:
        (B, R', 3) points and (B, R') valid, R' = (downward channels) × ⌈P / stride⌉.
    """
    C, P = int(lidar.channels), int(lidar.points_per_ring)
    down = _free_ray_channels(lidar)
    B = points.shape[0]
    pts = points.reshape(B, C, P, points.shape[-1])[:, down][:, :, ::stride, :3]
    val = valid.reshape(B, C, P)[:, down][:, :, ::stride]
    return pts.reshape(B, -1, 3), val.reshape(B, -1)


def _make_loop_functions(cfg: EvaluationConfig, scene, detector: Detector | None):
    """Batched ``init(scenario, key)``, ``sense(carry, scenario, det_params)`` and
    ``act(carry, rec, scenario, control, risk)``: everything but the planner, shared by every method.

    Every leaf of the carry and the scenario has a leading batch axis B. The
    per-run pieces (scan, association, motion) are written for one run and
    vmapped; the detector runs on the whole batch in between.
    """
    from croa_jax import lidar_mjx, metrics
    from croa_jax.planner import Observation

    pcfg = cfg.planner
    veh = pcfg.vehicle
    tcfg = cfg.tracker
    oracle = cfg.perception == "oracle"
    use_det = detector is not None
    max_det = detector.max_detections if use_det else 1
    num_ticks = cfg.num_ticks
    reach_dist = cfg.reach_distance
    strategy = resolve_strategy(cfg.strategy)
    n_free = _free_ray_count(cfg.lidar, tcfg.free_ray_stride)
    # KITTI's virtual camera for the difficulty levels, at the lidar, looking along ego +x
    camera = metrics.VirtualCamera(position=(0.0, 0.0, float(cfg.lidar.mount_height)))

    def init(scenario: Scenario, key):
        _, k_sense = jax.random.split(key)
        dtype = scenario.ego.dtype
        return LoopCarry(
            tick=jnp.zeros((), jnp.int32),
            pose=scenario.ego,
            control=jnp.zeros((2,), dtype),
            track=perception.init_track(scenario.target_mean, scenario.target_cov),
            memory=perception.init_memory(scenario.obstacles.yaw.shape[-1], dtype),
            done=jnp.zeros((), bool),
            reached=jnp.zeros((), bool),
            reach_time=jnp.full((), jnp.nan, dtype),
            still_time=jnp.zeros((), dtype),
            stuck=jnp.zeros((), bool),
            risk=jnp.zeros((), bool),
            key=k_sense,
            guard_points=jnp.zeros((n_free, 3), dtype),
            guard_valid=jnp.zeros((n_free,), bool),
        )

    def scan_one(carry: LoopCarry, scenario: Scenario):
        """One run's lidar sweep: (point cloud (R, 4), valid (R,), target points, target points alone)."""
        key = jax.random.fold_in(carry.key, carry.tick)
        scan = lidar_mjx.scan(scene, scenario, carry.pose, cfg.lidar, key, backend="boxes")
        n_target = lidar_mjx.target_point_count(scene, scan)
        n_alone = _target_alone_points(scene, scenario, scan, cfg.lidar)
        points, pvalid = lidar_mjx.to_point_cloud(scan)
        return points.astype(jnp.float32), pvalid, n_target, n_alone

    def perceive_one(carry: LoopCarry, scenario: Scenario, n_target, n_alone, d_boxes, d_scores, d_valid,
                     free_pts, free_valid):
        """One run's association, metrics bookkeeping and planner input; returns (carry, record, observation)."""
        pose = carry.pose
        dtype = pose.dtype
        t = carry.tick.astype(dtype) * cfg.tick_dt
        d_boxes = jax.tree_util.tree_map(lambda a: a.astype(dtype), d_boxes)
        d_scores = d_scores.astype(dtype)
        # ground truth in the ego frame, KITTI levels, greedy matches (target first, then obstacles)
        tgt_ego = perception.boxes_to_ego(jax.tree_util.tree_map(lambda a: a[None], scenario.target), pose)
        obs_ego = perception.boxes_to_ego(scenario.obstacles, pose)
        visible = n_target.astype(dtype) / jnp.maximum(n_alone, 1).astype(dtype)
        t_level = metrics.box_levels(tgt_ego, visible[None], camera)[0]
        d_level = metrics.box_levels(d_boxes, jnp.ones(d_scores.shape, dtype), camera)
        gt_all = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), tgt_ego, obs_ego)
        gt_valid = jnp.ones(gt_all.yaw.shape, bool)
        # both matchings from one footprint clipping per (detection, car) pair (same values as two
        # match_frame calls, "bev" and "3d")
        iou_bev, iou_3d = metrics.pairwise_iou_bev_3d(d_boxes, gt_all)
        m_bev, _ = metrics.match_iou(iou_bev, d_scores, d_valid, gt_valid, cfg.iou_threshold)
        m_3d, _ = metrics.match_iou(iou_3d, d_scores, d_valid, gt_valid, cfg.iou_threshold)
        # perception -> planner input
        if oracle:
            track = carry.track
            memory = carry.memory
            obstacles = scenario.obstacles
            confirmed = jnp.asarray(scenario.obstacles.yaw.shape[-1], jnp.int32)
            t_index = jnp.asarray(-1, jnp.int32)
        else:
            world = perception.boxes_to_world(d_boxes, pose)
            ego_now = geometry.ego_box(pose, veh)
            sensor = jnp.asarray([0.0, 0.0, cfg.lidar.mount_height], dtype)
            free_pts = free_pts.astype(dtype)
            # free-space test of the best max_candidates detections (sorted by score); the rest are unused
            n_cand = min(tcfg.max_candidates, d_scores.shape[0])
            cand = jax.tree_util.tree_map(lambda a: a[:n_cand], d_boxes)
            seen_through = perception.contradicted(cand, sensor, free_pts, free_valid, tcfg)
            seen_through = jnp.concatenate([seen_through, jnp.ones((d_scores.shape[0] - n_cand,), bool)])
            usable = (d_valid & (d_scores >= tcfg.score_threshold) & ~perception.centred_on_ego(world, ego_now)
                      & ~perception.behind_ego(world, ego_now, tcfg.behind_margin)
                      & perception.plausible_size(d_boxes, tcfg) & ~seen_through)
            track = perception.predict_track(carry.track, jnp.where(carry.tick > 0, cfg.tick_dt, 0.0), tcfg)
            track, t_index = perception.update_track(track, world.center[:, :2], usable, tcfg, d_scores)
            not_target = jnp.arange(d_scores.shape[0]) != t_index
            memory, _ = perception.carve_memory(carry.memory, pose, sensor, free_pts, free_valid, tcfg)
            # only the n_cand best can be usable (the rest are marked seen-through above), and unusable
            # detections are no-ops of the merge scan: merging the n_cand first gives the same memory
            # in n_cand scan steps instead of D
            memory = perception.update_memory(memory, world[:n_cand], (usable & not_target)[:n_cand],
                                              d_scores[:n_cand], t, tcfg)
            memory, _ = perception.free_duplicate_slots(memory, tcfg)
            memory = perception.forget_under_ego(memory, ego_now)
            memory = perception.forget_behind_ego(memory, ego_now, tcfg.behind_margin)
            obstacles, conf_mask = perception.planner_obstacles(memory, pose, tcfg)
            confirmed = jnp.sum(conf_mask, dtype=jnp.int32)
        obs = Observation(ego=pose, obstacles=obstacles, target_mean=track.mean, target_cov=track.cov,
                          road=scenario.road)
        gt_boxes = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), scenario.target,
                                          scenario.obstacles)
        collision, clearance = _ego_clearance(pose, gt_boxes, veh)
        active = ~carry.done & (carry.tick < num_ticks)
        rec = FrameRecord(
            time=t,
            active=active,
            pose=pose,
            control=carry.control,  # replaced by the applied control in `act`
            target_points=n_target,
            target_points_alone=n_alone,
            detectable=n_target >= DETECTABLE_MIN_POINTS,
            occluded=n_target < DETECTABLE_MIN_POINTS,
            det_boxes=d_boxes,
            det_scores=d_scores,
            det_valid=d_valid,
            det_level=d_level.astype(jnp.int32),
            det_match_bev=m_bev,
            det_match_3d=m_3d,
            target_box=jax.tree_util.tree_map(lambda a: a[0], tgt_ego),
            target_level=t_level.astype(jnp.int32),
            target_det_index=t_index,
            track_mean=obs.target_mean,
            track_cov=obs.target_cov,
            confirmed_obstacles=confirmed,
            collision=collision,
            clearance=clearance,
            collision_risk=carry.risk,
            guard_stop=jnp.zeros((), bool),  # set in `act`
            memory_boxes=memory.boxes,
            memory_hits=memory.hits,
        )
        return carry.replace(track=track, memory=memory), rec, obs

    def sense_one(carry: LoopCarry, scenario: Scenario, det_params):
        """One run's tick of sensing: scan, detector, free-space rays, association; (carry, record, obs)."""
        points, pvalid, n_target, n_alone = scan_one(carry, scenario)
        if use_det:
            d_boxes, d_scores, d_valid = detector.fn(det_params, points, pvalid)
        else:
            d_boxes, d_scores, d_valid = _no_detections(max_det, carry.pose.dtype)
        free_pts, free_valid = _free_space_rays(points[None], pvalid[None], cfg.lidar, tcfg.free_ray_stride)
        carry, rec, obs = perceive_one(carry, scenario, n_target, n_alone, d_boxes, d_scores, d_valid,
                                       free_pts[0], free_valid[0])
        guard_points = free_pts[0].astype(carry.guard_points.dtype)
        return carry.replace(guard_points=guard_points, guard_valid=free_valid[0]), rec, obs

    def skip_one(carry: LoopCarry, scenario: Scenario, det_params):
        """An ended run's tick: nothing is computed; an inactive record (zeros, the standing pose)."""
        _, rec, obs = jax.eval_shape(sense_one, carry, scenario, det_params)
        zeros = lambda tree: jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), tree)  # noqa: E731
        rec, obs = zeros(rec), zeros(obs)
        t = carry.tick.astype(carry.pose.dtype) * cfg.tick_dt
        rec = rec.replace(time=t, pose=carry.pose, active=jnp.zeros((), bool), collision_risk=carry.risk)
        return carry, rec, obs.replace(ego=carry.pose)

    def sense(carry: LoopCarry, scenario: Scenario, det_params):
        """Batched sensing of every run (:func:`batch_over_runs`: "map" skips the runs that have ended)."""
        active = ~carry.done & (carry.tick < num_ticks)
        run = lambda c, sc: sense_one(c, sc, det_params)  # noqa: E731
        skip = lambda c, sc: skip_one(c, sc, det_params)  # noqa: E731
        return batch_over_runs(run, skip, strategy, cfg.chunks)(active, carry, scenario)

    def act_one(carry: LoopCarry, rec: FrameRecord, scenario: Scenario, control, risk):
        """Apply the held control (of the latest plan) over one tick and check the end of the run."""
        control = jnp.where(carry.done, jnp.zeros_like(carry.control), control.astype(carry.pose.dtype))
        guard, _ = perception.lidar_guard(carry.guard_points, carry.guard_valid, control, cfg.tick_dt, veh,
                                          cfg.guard_margin, cfg.guard_min_height)
        guard = guard & ~carry.done
        control = jnp.where(guard, jnp.stack([jnp.zeros_like(control[0]), control[1]]), control)
        new_pose = kinematics.step(carry.pose, control, cfg.tick_dt, veh)
        new_pose = jnp.where(carry.done, carry.pose, new_pose)
        tick = carry.tick + 1
        dist = jnp.linalg.norm(new_pose[:2] - scenario.target.center[:2])
        reached_now = ~carry.done & (dist <= reach_dist)
        reach_time = jnp.where(reached_now, tick.astype(new_pose.dtype) * cfg.tick_dt, carry.reach_time)
        standing = jnp.abs(control[0]) < cfg.stuck_speed
        still = jnp.where(standing, carry.still_time + cfg.tick_dt, 0.0)
        stuck_now = ~carry.done & ~reached_now & (cfg.stuck_time > 0) & (still >= cfg.stuck_time - 1e-6)
        done = carry.done | reached_now | stuck_now | (tick >= num_ticks)
        carry = carry.replace(tick=tick, pose=new_pose, control=control, risk=risk, done=done,
                              reached=carry.reached | reached_now, reach_time=reach_time, still_time=still,
                              stuck=carry.stuck | stuck_now)
        return carry, rec.replace(control=control, collision_risk=risk, guard_stop=guard)

    return jax.vmap(init), sense, jax.vmap(act_one)


def _make_plan_functions(method: str, cfg: EvaluationConfig):
    """Batched ``init(scenario, key)`` and ``plan(state, obs, done) -> (state, control, risk)`` of one method.

    The runs are batched by :func:`batch_over_runs` with ``cfg.strategy``
    ("map" skips the runs that have ended), except that "chunks" plans with
    "vmap": the solver's iteration loop is latency-bound on an accelerator,
    and chunks visited in turn would multiply its latency by their number.
    """
    from croa_jax.planner import get_planner

    planner = get_planner(method)
    pcfg = cfg.planner
    strategy = resolve_strategy(cfg.strategy)
    strategy = "vmap" if strategy == "chunks" else strategy

    def init(scenario: Scenario, key):
        k_plan, _ = jax.random.split(key)
        return planner.init(scenario, pcfg, key=k_plan)

    def step(state, obs):
        control, state, info = planner.step(state, obs)
        return state, control.astype(obs.ego.dtype), info.collision_risk

    def hold(state, obs):
        return state, jnp.zeros((2,), obs.ego.dtype), jnp.zeros((), bool)

    batched = batch_over_runs(step, hold, strategy, cfg.chunks)

    def plan(state, obs, done):
        return batched(~done, state, obs)

    return jax.vmap(init), plan


# =============================================================================== batching / sharding


def chunk_sizes(num_runs: int, max_batch: int, num_devices: int) -> tuple[int, int]:
    """(number of chunks, padded chunk size): equal chunks ≤ max_batch (rounded up to the device count)."""
    chunks = int(math.ceil(num_runs / max_batch))
    size = int(math.ceil(num_runs / chunks))
    size = int(math.ceil(size / num_devices)) * num_devices
    return chunks, size


class LoopRunner:
    """The compiled, sharded sensing / acting part of the closed loop, shared by every method.

    Built once per (settings, scene layout, detector, devices) and reused for
    every method and chunk, so the lidar, the detector and the association
    are compiled once per evaluation.
    """

    def __init__(self, cfg: EvaluationConfig, scene, detector: Detector | None, mesh):
        from jax.sharding import PartitionSpec as P

        self.cfg, self.mesh, self.detector = cfg, mesh, detector
        b_init, b_sense, b_act = _make_loop_functions(cfg, scene, detector)
        spec = P(BATCH_AXIS)
        sm = lambda f, ins: jax.shard_map(f, mesh=mesh, in_specs=ins, out_specs=spec, check_vma=False)  # noqa: E731
        self.init = jax.jit(sm(b_init, (spec, spec)))
        self.sense = jax.jit(sm(b_sense, (spec, spec, P())), donate_argnums=(0,))
        self.act = jax.jit(sm(b_act, (spec,) * 5), donate_argnums=(0, 1))
        self.det_params = replicate(detector.params, mesh) if detector is not None else replicate(jnp.zeros(()), mesh)


class PlanRunner:
    """The compiled, sharded planner of one method (built once, reused for every chunk)."""

    def __init__(self, method: str, cfg: EvaluationConfig, mesh):
        from jax.sharding import PartitionSpec as P

        self.method, self.cfg, self.mesh = method, cfg, mesh
        b_init, b_plan = _make_plan_functions(method, cfg)
        spec = P(BATCH_AXIS)
        sm = lambda f, ins: jax.shard_map(f, mesh=mesh, in_specs=ins, out_specs=spec, check_vma=False)  # noqa: E731
        self.init = jax.jit(sm(b_init, (spec, spec)))
        self.plan = jax.jit(sm(b_plan, (spec, spec, spec)), donate_argnums=(0,))


class MethodRunner:
    """One method's closed loop: the shared :class:`LoopRunner` plus the method's :class:`PlanRunner`.

    The time loop runs on the host, one tick per call (sense → plan every
    ``plan_every`` ticks → act); every ``ticks_per_segment`` ticks the progress
    callback runs and the loop stops once every run has ended.
    """

    def __init__(self, loop: LoopRunner, plan: PlanRunner):
        self.loop, self.planner, self.cfg, self.mesh = loop, plan, loop.cfg, loop.mesh
        self.method = plan.method

    def run(self, scenario: Scenario, keys, progress=None) -> tuple[dict, dict]:
        """Roll out one (padded, sharded) batch.

        Args:
            scenario: batched Scenario (leading B, a multiple of the device count).
            keys: (B, 2) PRNG keys.
            progress: optional callback ``(frames_done_increment, runs_done)``.

        Returns:
            (frames, runs): NumPy dicts of the per-frame records (B, T, ...) and
            per-run results (B,).
        """
        cfg, loop, plan = self.cfg, self.loop, self.planner
        scenario = shard_batch(scenario, self.mesh)
        keys = shard_batch(keys, self.mesh)
        carry = loop.init(scenario, keys)
        pstate = plan.init(scenario, keys)
        B = int(np.shape(keys)[0])
        recs = []
        control = risk = None
        timing = {"sense_s": 0.0, "plan_s": 0.0, "act_s": 0.0, "first_sense_s": 0.0, "first_plan_s": 0.0,
                  "ticks": 0, "plans": 0}
        clock = time.perf_counter

        def timed(name, fn, *args):
            t0 = clock()
            out = jax.block_until_ready(fn(*args))
            timing[name] += clock() - t0
            return out

        for tick in range(cfg.num_segments * cfg.ticks_per_segment):
            first = tick == 0
            carry, rec, obs = timed("first_sense_s" if first else "sense_s", loop.sense, carry, scenario,
                                    loop.det_params)
            if tick % cfg.plan_every == 0:
                pstate, control, risk = timed("first_plan_s" if first else "plan_s", plan.plan, pstate, obs,
                                              carry.done)
                timing["plans"] += 1
            carry, rec = timed("act_s", loop.act, carry, rec, scenario, control, risk)
            timing["ticks"] += 1
            recs.append(rec)
            if (tick + 1) % cfg.ticks_per_segment == 0:
                done = np.asarray(jax.device_get(carry.done))
                if progress is not None:
                    progress(B * cfg.ticks_per_segment, int(done.sum()))
                if done.all():
                    break
        frames = _records_to_numpy(jax.device_get(recs))
        runs = {
            "reached": np.asarray(jax.device_get(carry.reached)),
            "time_to_target": np.asarray(jax.device_get(carry.reach_time)),
            "stuck_stop": np.asarray(jax.device_get(carry.stuck)),
        }
        self.last_timing = timing
        return frames, runs


_LOOPS: dict = {}
_PLANS: dict = {}


def get_runner(method: str, cfg: EvaluationConfig, scene, detector: Detector | None, mesh) -> MethodRunner:
    """A :class:`MethodRunner` from cached parts, so that evaluations with the same settings reuse compilations.

    The shared :class:`LoopRunner` is keyed by (config, scene layout, detector
    object, mesh devices) — the "boxes" lidar backend reads only the scene's
    static layout, so scenes of the same layout share it — and the
    :class:`PlanRunner` by (method, config, mesh devices).
    """
    loop_cfg = dataclasses.replace(cfg, n_boot=1, n_boot_ap=0, ci_level=0.95, max_batch=1)  # host-only fields
    devs = tuple(d.id for d in mesh.devices.reshape(-1))
    key = (loop_cfg, scene.meta, id(detector) if detector is not None else None, devs)
    loop = _LOOPS.get(key)
    if loop is None or loop.detector is not detector:
        loop = LoopRunner(cfg, scene, detector, mesh)
        _LOOPS[key] = loop
    pkey = (method, loop_cfg, devs)
    plan = _PLANS.get(pkey)
    if plan is None:
        plan = PlanRunner(method, cfg, mesh)
        _PLANS[pkey] = plan
    return MethodRunner(loop, plan)


def _records_to_numpy(ticks: list) -> dict:
    """Stack per-tick records (leading B) along time into a flat dict of NumPy arrays (B, T, ...)."""
    def stack(*xs):
        return np.stack([np.asarray(x) for x in xs], axis=1)

    rec = jax.tree_util.tree_map(stack, *ticks)
    out = {}
    for f in dataclasses.fields(FrameRecord):
        v = getattr(rec, f.name)
        if isinstance(v, Box):
            for part in ("center", "size", "yaw"):
                out[f"{f.name}_{part}"] = np.asarray(getattr(v, part))
        else:
            out[f.name] = np.asarray(v)
    out["time"] = out["time"][0]
    return out


# =============================================================================== evaluation


def _scenario_arrays(scenario: Scenario) -> dict:
    """Per-run scenario arrays for plots and the CSV (NumPy, leading B)."""
    g = lambda a: np.asarray(jax.device_get(a))  # noqa: E731
    return {
        "ego_start": g(scenario.ego),
        "target_center": g(scenario.target.center),
        "target_size": g(scenario.target.size),
        "target_yaw": g(scenario.target.yaw),
        "obstacle_center": g(scenario.obstacles.center),
        "obstacle_size": g(scenario.obstacles.size),
        "obstacle_yaw": g(scenario.obstacles.yaw),
        "road": (float(np.asarray(scenario.road.y_min).reshape(-1)[0]),
                 float(np.asarray(scenario.road.y_max).reshape(-1)[0]),
                 np.asarray(scenario.road.lane_centers)[0].tolist()),
    }


def parse_methods(text) -> tuple[str, ...]:
    """Parse a comma-separated method list (case-insensitive, duplicates dropped, order kept).

    Raises:
        ValueError: empty list or unknown names (the message lists the known ones).
    """
    if isinstance(text, str):
        names = [t.strip().lower() for t in text.split(",")]
    else:
        names = [str(t).strip().lower() for t in text]
    names = [n for n in names if n]
    if not names:
        raise ValueError(f"no method given; choose from {','.join(METHODS)}")
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {','.join(unknown)}; choose from {','.join(METHODS)}")
    return tuple(dict.fromkeys(names))


def draw_scenarios(key, num_runs: int, config: EvaluationConfig) -> tuple[Scenario, jax.Array]:
    """The ``num_runs`` scenarios and per-run keys :func:`evaluate` runs for ``key``.

    ``key`` splits into the scenario key (``config.scenario``'s generator) and the
    per-run sensing / planning keys; ``config.start_offset`` is then added to every
    run's initial ego pose.

    Returns:
        (scenario, run_keys): Scenario with leading (num_runs,); run_keys (num_runs, 2).
    """
    from croa_jax import scenarios

    k_scen, k_runs = jax.random.split(key)
    scenario = scenarios.get_scenario(config.scenario)(k_scen, int(num_runs))
    if any(config.start_offset):
        offset = jnp.asarray(config.start_offset, scenario.ego.dtype)
        scenario = scenario.replace(ego=scenario.ego + jnp.broadcast_to(offset, scenario.ego.shape))
    return scenario, jax.random.split(k_runs, int(num_runs))


def evaluate(key, methods, num_runs: int, config: EvaluationConfig | None = None, *,
             detector: Detector | None = None, devices=None, progress: bool = False) -> dict:
    """Run the closed loop for every method on the same ``num_runs`` jittered scenarios.

    Args:
        key: PRNG key; split into the scenario key and the per-run sensing/planning keys.
        methods: method names (subset of :data:`METHODS`), in output order.
        num_runs: B > 0.
        config: the evaluation settings (default ``EvaluationConfig()``).
        detector: the detector in the loop (default: :func:`load_detector` when
            ``config.run_detector``).
        devices: devices to shard the batch over (default ``jax.devices()``).
        progress: show a tqdm bar per method (frames; runs done in the postfix).

    Returns:
        ``{"methods": {m: {"frames": {...(B, T, ...)}, "runs": {...(B,)}, "wall_time_s": s, "timing": {...}}},
        "scenario": per-run arrays, "num_runs": B, "devices": [...]}``; ``timing`` holds the seconds
        spent in the sense / plan / act calls (``first_*``: the first call of each chunk, which
        includes compilation when it is not cached) and the numbers of ticks and plans.

    Raises:
        ValueError: unknown methods, ``num_runs ≤ 0``, or scenarios the planners cannot start from.
    """
    from croa_jax.lidar_mjx import build_scene
    from croa_jax.planner import validate_scenario

    methods = parse_methods(methods)
    config = EvaluationConfig() if config is None else config
    if isinstance(num_runs, bool) or not isinstance(num_runs, (int, np.integer)) or num_runs <= 0:
        raise ValueError(f"the number of runs must be a positive integer, got {num_runs!r}")
    if not isinstance(config, EvaluationConfig):
        raise ValueError(f"config must be an EvaluationConfig, got {type(config).__name__}")
    if detector is None and config.run_detector:
        detector = load_detector()
    if not config.run_detector:
        detector = None
    scenario, run_keys = draw_scenarios(key, int(num_runs), config)
    validate_scenario(scenario, config.planner.vehicle)
    scene = build_scene(scenario[0], config.planner.vehicle)
    mesh = batch_mesh(devices)
    n_dev = mesh.devices.size
    n_chunks, chunk = chunk_sizes(int(num_runs), config.max_batch, n_dev)
    per = int(math.ceil(num_runs / n_chunks))
    out = {"methods": {}, "scenario": _scenario_arrays(scenario), "num_runs": int(num_runs),
           "devices": [str(d) for d in mesh.devices.reshape(-1)], "chunks": n_chunks, "chunk_size": chunk}
    for m in methods:
        t0 = time.perf_counter()
        runner = get_runner(m, config, scene, detector, mesh)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=int(num_runs) * config.num_ticks, desc=f"{m:>4}", unit="frame", file=sys.stderr,
                       dynamic_ncols=True, leave=True)
        frame_parts, run_parts = [], []
        timing: dict = {}
        runs_done = 0
        for c in range(n_chunks):
            lo, hi = c * per, min((c + 1) * per, int(num_runs))
            n = hi - lo
            sc = pad_batch(jax.tree_util.tree_map(lambda a: a[lo:hi], scenario), chunk)
            ks = pad_batch(run_keys[lo:hi], chunk)

            def cb(_frames, done, n=n, base=runs_done):
                if bar is not None:
                    bar.update(min(n * config.ticks_per_segment, bar.total - bar.n))
                    bar.set_postfix_str(f"runs done {base + min(done, n)}/{num_runs}")

            frames, runs = runner.run(sc, ks, progress=cb)
            for k_t, v_t in runner.last_timing.items():
                timing[k_t] = timing.get(k_t, 0) + v_t
            frame_parts.append({k: (v if k == "time" else v[:n]) for k, v in frames.items()})
            run_parts.append({k: v[:n] for k, v in runs.items()})
            runs_done += n
        if bar is not None:
            bar.update(bar.total - bar.n)
            bar.close()
        T = max(p["time"].shape[0] for p in frame_parts)
        frames = {}
        for k in frame_parts[0]:
            if k == "time":
                frames[k] = np.arange(T) * config.tick_dt
                continue
            parts = []
            for p in frame_parts:
                v = p[k]
                if v.shape[1] < T:  # a chunk that stopped early: pad with inactive frames
                    pad = np.repeat(v[:, -1:], T - v.shape[1], axis=1)
                    if k == "active":
                        pad = np.zeros_like(pad)
                    v = np.concatenate([v, pad], axis=1)
                parts.append(v)
            frames[k] = np.concatenate(parts, axis=0)
        runs = {k: np.concatenate([p[k] for p in run_parts]) for k in run_parts[0]}
        out["methods"][m] = {"frames": frames, "runs": runs, "wall_time_s": time.perf_counter() - t0,
                             "timing": timing}
    return out


UNREACHED_CAUSES = ("planner_stop", "safety_check", "lidar_guard", "time_limit")
CAUSE_LABELS = {"planner_stop": "planner stop", "safety_check": "safety check", "lidar_guard": "lidar guard",
                "time_limit": "time limit"}


def unreached_runs(active, pose, control, collision_risk, guard_stop, clearance, reached, stuck_speed: float,
                   tick_dt: float) -> list:
    """Why and where each run that did not reach the target ended.

    The cause is read from the run's final standing stretch (the last active
    frames with ``|v| < stuck_speed``, as the standing rule counts them):

    * ``"lidar_guard"``: the lidar guard stopped the ego in most of its frames;
    * ``"safety_check"``: else the planner's safety check refused the plan
      (emergency stop) in most of them;
    * ``"planner_stop"``: else the planner itself chose to stand (a dead end:
      no plan it finds makes progress while keeping ``d0``);
    * ``"time_limit"``: the ego was still moving at its last frame (too slow
      to arrive within the time limit).

    Args:
        active: (B, T) bool frames inside each run (a prefix of each row).
        pose: (B, T, 3) ego pose. control: (B, T, 2) applied control.
        collision_risk: (B, T) bool safety-check flags. guard_stop: (B, T) bool.
        clearance: (B, T) exact clearance to the ground-truth boxes.
        reached: (B,) bool.
        stuck_speed: speed (m/s) under which the ego counts as standing.
        tick_dt: seconds per frame.

    Returns:
        A list, by run index, of ``{"run", "cause", "time_s"`` (the last active
        frame's time), ``"x", "y", "heading", "clearance", "standing_frames"}``
        for every run with ``reached`` false and at least one active frame.

    Raises:
        ValueError: inconsistent shapes.
    """
    active = np.asarray(active, bool)
    B, T = active.shape
    pose, control = np.asarray(pose, float), np.asarray(control, float)
    risk, guard = np.asarray(collision_risk, bool), np.asarray(guard_stop, bool)
    clear, reached = np.asarray(clearance, float), np.asarray(reached, bool)
    if pose.shape != (B, T, 3) or control.shape != (B, T, 2) or risk.shape != (B, T) or guard.shape != (B, T) \
            or clear.shape != (B, T) or reached.shape != (B,):
        raise ValueError(f"unreached_runs: inconsistent shapes, active {active.shape}, pose {pose.shape}, "
                         f"control {control.shape}, flags {risk.shape} / {guard.shape}, clearance {clear.shape}, "
                         f"reached {reached.shape}")
    out = []
    for b in np.flatnonzero(~reached):
        n = int(active[b].sum())
        if n == 0:
            continue
        last = n - 1
        standing = np.abs(control[b, :n, 0]) < stuck_speed
        k = 0
        while k < n and standing[last - k]:
            k += 1
        if k == 0:
            cause = "time_limit"
        else:
            stretch = slice(n - k, n)
            if 2 * int(guard[b, stretch].sum()) > k:
                cause = "lidar_guard"
            elif 2 * int(risk[b, stretch].sum()) > k:
                cause = "safety_check"
            else:
                cause = "planner_stop"
        out.append({"run": int(b), "cause": cause, "time_s": round(last * float(tick_dt), 3),
                    "x": float(pose[b, last, 0]), "y": float(pose[b, last, 1]), "heading": float(pose[b, last, 2]),
                    "clearance": float(clear[b, last]), "standing_frames": int(k)})
    return out


def summarize(result: dict, config: EvaluationConfig, seed: int = 0) -> dict:
    """Table 1 / Fig. 5 metrics with 95 % CIs for every method of :func:`evaluate`'s result.

    Returns:
        ``{"methods": {m: metrics}, "comparisons": {m: paired differences vs CROA}}``.
    """
    B = result["num_runs"]
    W = bootstrap_weights(B, config.n_boot, seed)
    W_ap = W[: config.n_boot_ap]
    level = config.ci_level
    stats, summary = {}, {}
    for m, r in result["methods"].items():
        fr, ru = r["frames"], r["runs"]
        st = RunStats(fr["active"], fr["target_points"], ru["reached"], ru["time_to_target"], fr["collision"])
        stats[m] = st
        s = summarize_runs(st, W, level)
        ci = s.pop("ci95")
        res = {
            "runs": s["runs"],
            "frames": s["frames"],
            "detectable_frames": s["detectable_frames"],
            "occlusion_ratio": s["occlusion_ratio"],
        }
        mask = np.asarray(fr["active"], bool) & np.asarray(fr["detectable"], bool)
        have_det = bool(config.run_detector)
        for mode in ("bev", "3d"):
            for d_idx, d_name in ((1, "moderate"), (2, "hard")):
                key = f"ap_r40_{d_name}" if mode == config.ap_mode else f"ap_r40_{mode}_{d_name}"
                if have_det:
                    ap, ap_ci, n_gt = ap_with_ci(fr, mask, d_idx, mode, W_ap, level)
                else:
                    ap, ap_ci, n_gt = None, [None, None], 0
                res[key] = ap
                ci[key] = ap_ci
                if mode == config.ap_mode:
                    res[f"ap_ground_truth_{d_name}"] = n_gt
        res["ap_mode"] = config.ap_mode
        res["target_points"] = {
            "mean": s["target_points_mean"],
            "median": s["target_points_median"],
            "top15": s["target_points_top15"],
        }
        res["time_to_target"] = {"mean": s["time_to_target_mean"], "reached_runs": s["reached_runs"]}
        res["collisions"] = s["collisions"]
        res["collision_frames"] = s["collision_frames"]
        res["stuck_runs"] = s["stuck_runs"]
        res["stuck_stops"] = int(np.asarray(ru["stuck_stop"], bool).sum())
        act = np.asarray(fr["active"], bool)
        res["min_clearance"] = _num(np.min(np.where(act, fr["clearance"], np.inf))) if act.any() else None
        res["safety_stops"] = int((np.asarray(fr["collision_risk"], bool) & act).sum())
        res["guard_stops"] = int((np.asarray(fr["guard_stop"], bool) & act).sum())
        ends = unreached_runs(fr["active"], fr["pose"], fr["control"], fr["collision_risk"], fr["guard_stop"],
                              fr["clearance"], ru["reached"], config.stuck_speed, config.tick_dt)
        res["unreached_causes"] = {c: sum(e["cause"] == c for e in ends) for c in UNREACHED_CAUSES}
        res["unreached_runs"] = ends
        res["target_detected_frames"] = int(((np.asarray(fr["target_det_index"]) >= 0) & act).sum())
        res["ci95"] = ci
        res["wall_time_s"] = float(r["wall_time_s"])
        if "timing" in r:
            res["timing"] = {k: (int(v) if k in ("ticks", "plans") else float(v)) for k, v in r["timing"].items()}
        summary[m] = res
    comparisons = {}
    ref = "croa" if "croa" in stats else None
    if ref is not None:
        for m in stats:
            if m != ref:
                comparisons[f"{m}_minus_{ref}"] = paired_differences(stats[m], stats[ref], W, level)
    return {"methods": summary, "comparisons": comparisons}


# =============================================================================== reporting


def _fmt_pct(x, digits=1):
    return "—" if x is None else f"{100 * x:.{digits}f}%"


def _fmt_ci(ci, scale=1.0, digits=1, pct=False):
    if ci is None or ci[0] is None:
        return ""
    suffix = "%" if pct else ""
    return f"[{scale * ci[0]:.{digits}f}, {scale * ci[1]:.{digits}f}]{suffix}"


def _table1_rows(summary: dict) -> list[list[str]]:
    """The cells of Table 1, one row a method: ours (with 95 % CIs) beside the paper's numbers."""
    rows = []
    for m, s in summary["methods"].items():
        p = PAPER_TABLE1.get(m, {})
        ci = s["ci95"]
        ap_m, ap_h = s.get("ap_r40_moderate"), s.get("ap_r40_hard")
        ttt = s["time_to_target"]["mean"]
        rows.append([
            m.upper(),
            f"{s['detectable_frames']} {_fmt_ci(ci.get('detectable_frames'), digits=0)}",
            f"{p.get('detectable_frames', '—')}",
            f"{_fmt_pct(s['occlusion_ratio'])} {_fmt_ci(ci.get('occlusion_ratio'), 100, pct=True)}",
            _fmt_pct(p.get("occlusion_ratio")),
            "—" if ap_m is None else f"{ap_m:.1f}% {_fmt_ci(ci.get('ap_r40_moderate'), pct=True)}",
            "—" if "ap_r40_moderate" not in p else f"{p['ap_r40_moderate']:.1f}%",
            "—" if ap_h is None else f"{ap_h:.1f}% {_fmt_ci(ci.get('ap_r40_hard'), pct=True)}",
            "—" if "ap_r40_hard" not in p else f"{p['ap_r40_hard']:.1f}%",
            f"{s['collisions']}",
            f"{s['stuck_runs']}",
            "—" if ttt is None else f"{ttt:.1f} {_fmt_ci(ci.get('time_to_target_mean'))}",
        ])
    return [[c.strip() for c in r] for r in rows]


_TABLE1_COLUMNS = ["method", "detectable frames", "(paper)", "occlusion ratio", "(paper)", "AP_R40 mod.", "(paper)",
                   "AP_R40 hard", "(paper)", "collisions", "stuck", "time to target [s]"]


def _table1_title(num_runs: int, perception_mode: str, ap_mode: str) -> str:
    return (f"Table 1 — ours: {num_runs} runs, {perception_mode} perception, AP_R40 @ IoU 0.7 ({ap_mode.upper()}) "
            f"on detectable frames; paper: CARLA, 20 runs. 95 % CIs over runs in brackets.")


def _table1_footer(summary: dict) -> list[str]:
    """The lines under Table 1: paired differences, safety-layer counts, unreached runs by cause."""
    out = []
    comps = summary.get("comparisons", {})
    if comps:
        out.append("Paired differences vs CROA (same scenarios), 95 % CI:")
        for name, d in comps.items():
            o, f = d["occlusion_ratio"], d["detectable_frames"]
            out.append(f"  {name}: occlusion ratio {100 * o['difference']:+.1f} pp "
                       f"{_fmt_ci(o['ci95'], 100)}; detectable frames {f['difference']:+.0f} "
                       f"{_fmt_ci(f['ci95'], digits=0)}")
    stops = [(m.upper(), s.get("safety_stops"), s.get("guard_stops")) for m, s in summary["methods"].items()]
    if any(g is not None for _, _, g in stops):
        out.append("Safety layers (active frames): planner safety-check fallbacks / lidar-guard stops: "
                   + ", ".join(f"{m} {a if a is not None else '—'} / {g if g is not None else '—'}"
                               for m, a, g in stops))
    causes = [(m.upper(), s["unreached_causes"]) for m, s in summary["methods"].items() if "unreached_causes" in s]
    if causes:
        def _one(c):
            parts = [f"{CAUSE_LABELS[k]} {c[k]}" for k in UNREACHED_CAUSES if c.get(k)]
            return f"{sum(c.values())}" + (f" ({', '.join(parts)})" if parts else "")

        out.append("Runs that did not reach the target, by cause: " + ", ".join(f"{m} {_one(c)}" for m, c in causes))
    return out


def format_table(summary: dict, num_runs: int, perception_mode: str, ap_mode: str = "bev") -> str:
    """Table 1 in the paper's format as aligned text (what ``croa-jax evaluate`` prints)."""
    rows = _table1_rows(summary)
    cols = _TABLE1_COLUMNS
    widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c) for i, c in enumerate(cols)]
    line = lambda r: " | ".join(x.ljust(w) for x, w in zip(r, widths))  # noqa: E731
    out = [_table1_title(num_runs, perception_mode, ap_mode), line(cols), "-+-".join("-" * w for w in widths)]
    out += [line(r) for r in rows]
    return "\n".join(out + _table1_footer(summary))


def format_table_markdown(summary: dict, num_runs: int, perception_mode: str, ap_mode: str = "bev") -> str:
    """The same Table 1 as Markdown (``table1.md`` of ``croa-jax evaluate``), ready to paste."""
    cells = lambda r: "| " + " | ".join(c.replace("|", "\\|") for c in r) + " |"  # noqa: E731
    out = [f"**{_table1_title(num_runs, perception_mode, ap_mode)}**", "", cells(_TABLE1_COLUMNS),
           cells(["---"] * len(_TABLE1_COLUMNS))]
    out += [cells(r) for r in _table1_rows(summary)]
    for ln in _table1_footer(summary):  # a paragraph per line, the paired differences as a list
        out += [f"- {ln.strip()}"] if ln.startswith("  ") else ["", ln]
    return "\n".join(out) + "\n"


def machine_info() -> dict:
    """Platform, CPU and JAX device description for results.json."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }


CSV_COLUMNS = (
    "method", "run", "tick", "time", "x", "y", "theta", "v", "steer", "target_points", "target_points_alone",
    "detectable", "occluded", "num_detections", "target_det_index", "target_det_x", "target_det_y",
    "target_det_score", "target_level", "gt_target_x", "gt_target_y", "gt_target_yaw", "track_mean_x",
    "track_mean_y", "track_std", "confirmed_obstacles", "clearance", "collision", "collision_risk",
    "guard_stop",
)


def write_frames_csv(path, result: dict) -> int:
    """Per-frame records of every method (active frames only) as CSV; returns the row count.

    Columns: :data:`CSV_COLUMNS`; the associated target detection (``target_det_*``)
    is in the world frame and empty where the tracker associated none.
    """
    def col(a, fmt):
        return np.char.mod(fmt, np.asarray(a))

    n = 0
    with open(path, "w", newline="") as fh:
        fh.write(",".join(CSV_COLUMNS) + "\n")
        sc = result["scenario"]
        for m, r in result["methods"].items():
            fr = r["frames"]
            act = np.asarray(fr["active"], bool)
            b, t = np.nonzero(act)
            if b.size == 0:
                continue
            pose, ctrl = fr["pose"][b, t], fr["control"][b, t]
            j = np.asarray(fr["target_det_index"])[b, t]
            c = fr["det_boxes_center"][b, t, np.maximum(j, 0)]
            th = pose[:, 2]
            tx = pose[:, 0] + np.cos(th) * c[:, 0] - np.sin(th) * c[:, 1]
            ty = pose[:, 1] + np.sin(th) * c[:, 0] + np.cos(th) * c[:, 1]
            tsc = fr["det_scores"][b, t, np.maximum(j, 0)]
            has = j >= 0
            empty = lambda a: np.where(has, a, "")  # noqa: E731
            cov = fr["track_cov"][b, t]
            std = np.sqrt(np.maximum(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]), 0.0))
            cols = [
                np.full(b.shape, m), col(b, "%d"), col(t, "%d"), col(np.asarray(fr["time"])[t], "%.2f"),
                col(pose[:, 0], "%.3f"), col(pose[:, 1], "%.3f"), col(pose[:, 2], "%.4f"),
                col(ctrl[:, 0], "%.3f"), col(ctrl[:, 1], "%.4f"),
                col(fr["target_points"][b, t], "%d"), col(fr["target_points_alone"][b, t], "%d"),
                col(np.asarray(fr["detectable"][b, t], int), "%d"), col(np.asarray(fr["occluded"][b, t], int), "%d"),
                col(np.asarray(fr["det_valid"][b, t], bool).sum(-1), "%d"), col(j, "%d"),
                empty(col(tx, "%.3f")), empty(col(ty, "%.3f")), empty(col(tsc, "%.3f")),
                col(fr["target_level"][b, t], "%d"),
                col(sc["target_center"][b, 0], "%.3f"), col(sc["target_center"][b, 1], "%.3f"),
                col(sc["target_yaw"][b], "%.4f"),
                col(fr["track_mean"][b, t, 0], "%.3f"), col(fr["track_mean"][b, t, 1], "%.3f"), col(std, "%.3f"),
                col(fr["confirmed_obstacles"][b, t], "%d"), col(fr["clearance"][b, t], "%.3f"),
                col(np.asarray(fr["collision"][b, t], int), "%d"), col(np.asarray(fr["collision_risk"][b, t], int), "%d"),
                col(np.asarray(fr["guard_stop"][b, t], int), "%d"),
            ]
            rows = np.stack(cols, axis=1)
            fh.write("\n".join(",".join(row) for row in rows.tolist()) + "\n")
            n += rows.shape[0]
    return n


def check_output_dir(out) -> Path:
    """Validate ``--out`` before any computation.

    The folder may exist (it must be a writable directory) or not (its nearest
    existing ancestor must be a writable directory). A probe file is created
    and removed to catch read-only file systems.

    Raises:
        ValueError: with a one-line reason.
    """
    out = Path(out).expanduser()
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {str(out)!r} exists and is not a directory")
    probe = out
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"output folder {str(out)!r} cannot be created: {str(probe)!r} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"output folder {str(out)!r} is not writable ({str(probe)!r} denies writing)")
    try:
        fd, name = tempfile.mkstemp(prefix=".croa-probe-", dir=probe)
        os.close(fd)
        os.unlink(name)
    except OSError as err:
        raise ValueError(f"output folder {str(out)!r} is not writable: {err.strerror}") from None
    return out


def _staging_parent(out: Path) -> Path:
    p = out
    while not p.exists():
        p = p.parent
    return p


def write_outputs(out, payload: dict, result: dict, summary: dict, plots: bool = True,
                  table_md: str | None = None) -> list[str]:
    """Write results.json, frames.csv, ``table1.md`` (when ``table_md`` is given) and the PNGs
    atomically into ``out``.

    Everything is written into a temporary folder beside ``out`` first; only
    when every file is complete are they moved into ``out`` (``os.replace``
    per file), so a failure leaves ``out`` untouched.

    Returns:
        The names of the files written.
    """
    out = Path(out).expanduser()
    stage = Path(tempfile.mkdtemp(prefix=".croa-eval-", dir=_staging_parent(out)))
    try:
        with open(stage / "results.json", "w") as fh:
            json.dump(payload, fh, indent=2, allow_nan=False)
        write_frames_csv(stage / "frames.csv", result)
        if table_md is not None:
            (stage / "table1.md").write_text(table_md)
        if plots:
            from croa_jax import plots as plotlib

            recs = {m: r["frames"] for m, r in result["methods"].items()}
            sc = result["scenario"]
            plotlib.plot_trajectories(stage / "trajectories.png", recs, sc, run=0, road=sc["road"])
            plotlib.plot_occlusion_states(stage / "occlusion_states.png", recs, run=0)
            plotlib.plot_points_cdf(stage / "target_points_cdf.png", recs, DETECTABLE_MIN_POINTS)
            plotlib.plot_points_bars(stage / "target_points_bars.png", summary["methods"])
            plotlib.plot_unreached(stage / "unreached_runs.png", summary["methods"], sc, road=sc["road"])
        out.mkdir(parents=True, exist_ok=True)
        names = sorted(p.name for p in stage.iterdir())
        for name in names:
            os.replace(stage / name, out / name)
        return names
    finally:
        shutil.rmtree(stage, ignore_errors=True)


# =============================================================================== CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``croa-jax evaluate`` (validated in :func:`run`, before any computation)."""
    parser.add_argument("--methods", default=",".join(METHODS),
                        help=f"comma-separated methods (default: {','.join(METHODS)})")
    parser.add_argument("--runs", type=int, default=20, help="jittered scenarios per method (default: 20)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of scenarios and sensing (default: 0)")
    parser.add_argument("--perception", default="detector",
                        help="detector (lidar + SECOND + tracker feed the planner) or oracle "
                             "(ground-truth boxes, scenario prior); default: detector")
    parser.add_argument("--out", default="results", help="output folder (default: results/)")
    parser.add_argument("--time-limit", type=float, default=20.0, help="seconds per run (default: 20)")
    parser.add_argument("--stuck-time", type=float, default=5.0,
                        help="end a run once the ego has stood still this long, s (default: 5; 0: never)")
    parser.add_argument("--points-per-ring", type=int, default=None,
                        help="lidar azimuth resolution (default: 1024; the sensor default is 2048)")
    parser.add_argument("--max-batch", type=int, default=100, help="most runs in one batched call (default: 100)")
    parser.add_argument("--strategy", default="auto",
                        help="batching of the sensing and planning over runs: auto (map on a CPU, chunks on "
                             "accelerators), map, vmap, or chunks (sensing in vmapped chunks, chunks of ended "
                             "runs skipped; planning vmapped)")
    parser.add_argument("--chunks", type=int, default=4, help="chunks of --strategy chunks (default: 4)")
    parser.add_argument("--detector-weights", default=None,
                        help="path prefix of other detector weights (<prefix>.msgpack/.json as written by "
                             "croa_jax.second.save_weights); default: the shipped weights")
    parser.add_argument("--qp-max-iter", type=int, default=None,
                        help="ADMM iteration cap of the planners' QPs on every backend (default: the planner's, 400 on a "
                             "CPU and 250 on accelerators; lower is faster "
                             "batched on a GPU and less accurate, figures in benchmarks/REPORT.md)")
    parser.add_argument("--admm", default=None, metavar="K=V[,K=V]",
                        help="ADMMSettings overrides of the planners' QPs on every backend, e.g. 'eps_rel=1e-4'. "
                             "The planners solve on every backend without the refinement step "
                             "(inverse_refinement=False) and with the compressed forms sparse_row_nnz=6,"
                             "sparse_col_nnz=1,tail_elimination=True,tail_coupling_nnz=3, each at the QP's "
                             "structural pattern (--planner-config structural_pattern=False builds them per solve; "
                             "'sparse_row_nnz=0,sparse_col_nnz=0,tail_elimination=False' gives the dense products); "
                             "off the CPU the iteration cap is 250 (accelerator_overrides; "
                             "'accelerator_overrides=()' keeps 400 there too). Figures: "
                             "docs/performance_history.md. See croa_jax.admm_qp.ADMMSettings")
    parser.add_argument("--dead-end-penalty", type=float, default=None,
                        help="cost of a dead-end expansion point (default: the planner's, 10; 0 turns the "
                             "look-ahead off, as in the paper)")
    parser.add_argument("--planner-config", default=None, metavar="K=V[,K=V]",
                        help="PlannerConfig field overrides for every planner, e.g. 'heading_max=0.3,rho=0.005' "
                             "(scalar and tuple fields; see croa_jax.planner.PlannerConfig)")
    parser.add_argument("--start-offset", default=None, metavar="DX,DY,DTHETA",
                        help="shift every run's initial ego pose by this much (m, m, rad) after the scenario "
                             "draw, for sensitivity studies: 1e-5,0,0 moves the 20-run Table 1 as much as "
                             "another CPU does (benchmarks/table1_sensitivity.py); write --start-offset=-1e-5,0,0 when the "
                             "first value is negative; default: none")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--compile-cache", default=None, metavar="DIR",
                        help="persistent XLA compilation cache folder: a second run with the same settings "
                             "skips most compilation (default: off; JAX_COMPILATION_CACHE_DIR also works)")


def enable_compile_cache(path) -> Path:
    """Turn on JAX's persistent compilation cache in ``path`` (created) for every compile of this process.

    Every program is cached (no minimum compile time or size), and on GPUs
    the per-fusion autotuning results too. Call before the first compilation.

    Raises:
        ValueError: ``path`` exists and is not a folder.
    """
    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise ValueError(f"--compile-cache {path} exists and is not a folder")
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        jax.config.update("jax_persistent_cache_enable_xla_caches", "xla_gpu_per_fusion_autotune_cache_dir")
    except (AttributeError, KeyError, ValueError):  # older jax without the option: programs are still cached
        pass
    return path


def parse_overrides(text: str, option: str, bare_strings: bool = False) -> dict:
    """``"k=v,k2=v2"`` → ``{k: literal(v)}``, splitting at commas outside brackets (``steps=(5, 10)`` stays whole).

    Args:
        text: the option's value. option: its name, for the error messages.
        bare_strings: keep a value that is not a Python literal as a string
            (e.g. ``batching=vmap``) instead of raising.

    Raises:
        ValueError: an item without ``=`` or a key, or (unless ``bare_strings``) a non-literal value.
    """
    import ast

    parts, depth, cur = [], 0, []
    for ch in text:
        depth += (ch in "([") - (ch in ")]")
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    out = {}
    for item in filter(None, (t.strip() for t in parts)):
        key, sep, val = item.partition("=")
        key, val = key.strip(), val.strip()
        if not sep or not key:
            raise ValueError(f"{option} items must be k=v, got {item!r}")
        try:
            out[key] = ast.literal_eval(val)
        except (ValueError, SyntaxError) as exc:
            if not bare_strings:
                raise ValueError(f"{option}: {key}={val!r} is not a Python literal") from exc
            out[key] = val
    return out


def override_planner_config(config, text: str):
    """``config`` with the ``"k=v,k2=v2"`` overrides of ``text`` applied (``--planner-config``).

    Values are Python literals (numbers, booleans, tuples such as ``(5, 10)``;
    :func:`parse_overrides`). The nested settings (``admm``, ``collision``,
    ``vehicle``) are not overridable here; ``admm`` is, with ``--admm``
    (:func:`override_admm_settings`).

    Raises:
        ValueError: a malformed item, an unknown or nested field, a value that is
            not a literal, or one that :class:`~croa_jax.planner.PlannerConfig` rejects.
    """
    fields = {f.name for f in dataclasses.fields(config)}
    nested = {"admm", "collision", "vehicle"}
    over = parse_overrides(text, "--planner-config")
    for key in over:
        if key == "admm":
            raise ValueError("--planner-config: the QP solver's settings are set with --admm K=V[,K=V]")
        if key not in fields or key in nested:
            allowed = ", ".join(sorted(fields - nested))
            raise ValueError(f"--planner-config: {key!r} is not an overridable PlannerConfig field ({allowed})")
    try:
        return dataclasses.replace(config, **over)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--planner-config: {exc}") from exc


def override_admm_settings(settings, text: str):
    """The planners' ``settings`` with the ``"k=v,k2=v2"`` overrides of ``text`` applied (``--admm``).

    Values are Python literals, or bare strings for the string fields
    (``batching=vmap``). The overrides apply on every backend: they replace
    the planners' ``accelerator_overrides`` where they set the same field
    (``accelerator_overrides=()`` turns the accelerator settings off). The
    :class:`~croa_jax.planner.PlannerConfig` built from the result checks
    ``sparse_row_nnz`` against the MPC QP's row bound.

    Raises:
        ValueError: a malformed item, an unknown field, a flag that is not
            ``True``/``False``, or a value that
            :class:`~croa_jax.admm_qp.ADMMSettings` rejects.
    """
    fields = {f.name for f in dataclasses.fields(settings)}
    over = parse_overrides(text, "--admm", bare_strings=True)
    for key, val in over.items():
        if key not in fields:
            raise ValueError(f"--admm: {key!r} is not an ADMMSettings field ({', '.join(sorted(fields))})")
        if isinstance(getattr(settings, key), bool) and not isinstance(val, bool):
            raise ValueError(f"--admm: {key} takes True or False, got {val!r}")
    if "accelerator_overrides" not in over:
        kept = tuple((k, v) for k, v in settings.accelerator_overrides if k not in over)
        over["accelerator_overrides"] = kept
    try:
        return dataclasses.replace(settings, **over)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--admm: {exc}") from exc


def config_from_args(args) -> EvaluationConfig:
    """The :class:`EvaluationConfig` of parsed CLI arguments (raises ``ValueError`` on bad values)."""
    lidar = _default_lidar()
    if args.points_per_ring is not None:
        if args.points_per_ring <= 0:
            raise ValueError(f"--points-per-ring must be positive, got {args.points_per_ring}")
        lidar = dataclasses.replace(lidar, points_per_ring=int(args.points_per_ring))
    if args.perception not in PERCEPTION_MODES:
        raise ValueError(f"--perception must be one of {', '.join(PERCEPTION_MODES)}, got {args.perception!r}")
    if not (math.isfinite(args.time_limit) and args.time_limit > 0):
        raise ValueError(f"--time-limit must be a positive number of seconds, got {args.time_limit}")
    stuck = getattr(args, "stuck_time", 5.0)
    if not (math.isfinite(stuck) and stuck >= 0):
        raise ValueError(f"--stuck-time must be a non-negative number of seconds, got {stuck}")
    if args.max_batch <= 0:
        raise ValueError(f"--max-batch must be positive, got {args.max_batch}")
    strategy = getattr(args, "strategy", "auto")
    if strategy not in STRATEGIES:
        raise ValueError(f"--strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
    chunks = getattr(args, "chunks", 4)
    if chunks <= 0:
        raise ValueError(f"--chunks must be positive, got {chunks}")
    planner_cfg = _default_planner()
    overrides = getattr(args, "planner_config", None)
    if overrides:
        planner_cfg = override_planner_config(planner_cfg, overrides)
    admm_over = getattr(args, "admm", None)
    if admm_over:
        admm = override_admm_settings(planner_cfg.admm, admm_over)
        try:
            planner_cfg = dataclasses.replace(planner_cfg, admm=admm)
        except ValueError as exc:
            raise ValueError(f"--admm: {exc}") from exc
    max_iter = getattr(args, "qp_max_iter", None)
    if max_iter is not None:
        if admm_over and "max_iter" in parse_overrides(admm_over, "--admm", bare_strings=True):
            raise ValueError("give the ADMM iteration cap once: --qp-max-iter or --admm max_iter=...")
        if max_iter <= 0:
            raise ValueError(f"--qp-max-iter must be a positive integer, got {max_iter}")
        # on every backend, like --admm max_iter=...
        planner_cfg = dataclasses.replace(planner_cfg, admm=override_admm_settings(planner_cfg.admm, f"max_iter={int(max_iter)}"))
    penalty = getattr(args, "dead_end_penalty", None)
    if penalty is not None:
        if not (math.isfinite(penalty) and penalty >= 0):
            raise ValueError(f"--dead-end-penalty must be a finite number ≥ 0, got {penalty}")
        planner_cfg = dataclasses.replace(planner_cfg, dead_end_penalty=float(penalty))
    offset = parse_start_offset(getattr(args, "start_offset", None))
    return EvaluationConfig(perception=args.perception, time_limit=float(args.time_limit), lidar=lidar,
                            max_batch=int(args.max_batch), stuck_time=float(stuck), strategy=strategy,
                            chunks=int(chunks), planner=planner_cfg, start_offset=offset)


def parse_start_offset(text) -> tuple[float, float, float]:
    """``"dx,dy,dθ"`` of ``--start-offset`` → three floats (``None`` → no offset).

    Raises:
        ValueError: not three comma-separated finite numbers.
    """
    if text is None:
        return (0.0, 0.0, 0.0)
    parts = [t.strip() for t in str(text).split(",")]
    try:
        values = tuple(float(t) for t in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"--start-offset takes three finite numbers DX,DY,DTHETA, got {text!r}")
    return values


def run(args) -> int:
    """``croa-jax evaluate``: validate, run every method, print Table 1, write ``--out``."""
    methods = parse_methods(args.methods)
    if args.runs <= 0:
        raise ValueError(f"--runs must be a positive integer, got {args.runs}")
    out = check_output_dir(args.out)
    cfg = config_from_args(args)
    if getattr(args, "compile_cache", None):
        enable_compile_cache(args.compile_cache)
    detector = None
    if getattr(args, "detector_weights", None):
        from croa_jax import second

        detector = make_detector(*second.load_weights(str(args.detector_weights)))  # ValueError if missing
    t0 = time.perf_counter()
    result = evaluate(jax.random.PRNGKey(args.seed), methods, args.runs, cfg, detector=detector,
                      progress=not args.no_progress)
    summary = summarize(result, cfg, seed=args.seed)
    wall = time.perf_counter() - t0
    payload = {
        "command": "croa-jax evaluate " + " ".join(sys.argv[2:]) if len(sys.argv) > 1 else "evaluate",
        "runs": int(args.runs),
        "seed": int(args.seed),
        "perception": cfg.perception,
        "methods": summary["methods"],
        "comparisons": summary["comparisons"],
        "paper_table1": PAPER_TABLE1,
        "definitions": {
            "occlusion_ratio": "occluded frames / frames over all runs (fraction); occluded = < 10 target points",
            "ap_r40": f"KITTI AP_R40 in percent, IoU > {cfg.iou_threshold}, {cfg.ap_mode.upper()} "
                      "(ap_r40_3d_*: 3D), detectable frames only; ground truth = target (KITTI level) "
                      "+ obstacles as don't-care",
            "target_points_top15": "85th percentile of target points per frame",
            "ci95": "95 % percentile cluster bootstrap over runs",
            "collisions": "runs whose ego box overlapped a ground-truth box in some frame",
            "stuck_runs": "runs that did not reach the target (stood still for stuck_time s, or hit the time limit)",
            "stuck_stops": "runs ended by the standing rule (subset of stuck_runs)",
            "unreached_causes": "stuck_runs by the cause of their final standing stretch: planner_stop (the "
                                "planner chose to stand), safety_check (its plans were refused), lidar_guard "
                                "(the guard stopped the ego), time_limit (still moving at the end)",
            "unreached_runs": "per stuck run: index, cause, end time, end pose and ground-truth clearance",
        },
        "config": cfg.to_dict(),
        "machine": machine_info(),
        "devices_used": result["devices"],
        "detector_weights": getattr(args, "detector_weights", None) or "shipped (croa_jax/weights)",
        "wall_time_s": wall,
    }
    print(format_table(summary, int(args.runs), cfg.perception, cfg.ap_mode))
    names = write_outputs(out, payload, result, summary, plots=not args.no_plots,
                          table_md=format_table_markdown(summary, int(args.runs), cfg.perception, cfg.ap_mode))
    devs = result["devices"]
    print(f"wrote {', '.join(names)} to {out} in {wall:.1f} s (batch sharded over {len(devs)} device(s): {devs[0]}"
          f"{' ...' if len(devs) > 1 else ''})")
    return 0


def main(argv=None) -> int:
    """``python -m croa_jax.evaluation [...]``: the same as ``croa-jax evaluate [...]``."""
    from croa_jax import cli

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        cli.configure_xla(argv)  # before JAX creates its CPU backend, as the console script does
    except ValueError as err:
        print(f"croa-jax evaluate: error: {err}", file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog="croa-jax evaluate", description="The paper's evaluation (issue 7).",
                                     parents=[cli.host_devices_parser()])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return int(run(args) or 0)
    except ValueError as err:
        print(f"croa-jax evaluate: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
