"""End-to-end evaluation speed (issue 7): the default ``croa-jax evaluate`` command.

Run: ``python benchmarks/bench_evaluation.py [--runs 20] [--methods croa,ompc,rda,pf]
[--perception detector] [--points-per-ring 1024] [--max-batch 100] [--goal-s 300]
[--strategy auto|map|vmap|chunks] [--chunks 4] [--compile-cache DIR]``.

Prints one JSON line per measurement:
``{name, machine, value, unit, reference, reference_value, ratio, goal, met}``.

Measurements:

* ``evaluate_wall_s``: wall time of :func:`croa_jax.evaluation.evaluate` +
  :func:`croa_jax.evaluation.summarize` for all methods (compilation
  included, as a user sees it; result files not written). Goal on the 2-core
  CPU: ≤ 300 s for 4 methods × 20 runs, detector perception. On an H100:
  ``--runs 1000 --max-batch 1000 --goal-s 120``.
* ``evaluate_wall_s/<method>``: the same per method (its compilation included).
* ``evaluate_frames_per_s``: simulated frames (runs × executed ticks, every
  frame running the lidar, the detector and the tracker) per second of wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

from croa_jax import evaluation
from croa_jax.lidar_mjx import LidarConfig


def machine() -> str:
    dev = jax.devices()[0]
    kind = dev.device_kind if dev.platform != "cpu" else (platform.processor() or platform.machine())
    return f"{dev.platform}:{kind} x{jax.device_count()}, {os.cpu_count()} CPU cores, jax {jax.__version__}"


def emit(name, value, unit, reference=None, reference_value=None, goal=None, met=None):
    ratio = None if not reference_value else value / reference_value
    print(json.dumps({"name": name, "machine": machine(), "value": value, "unit": unit, "reference": reference,
                      "reference_value": reference_value, "ratio": ratio, "goal": goal, "met": met}), flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--methods", default="croa,ompc,rda,pf")
    p.add_argument("--perception", default="detector")
    p.add_argument("--points-per-ring", type=int, default=1024)
    p.add_argument("--max-batch", type=int, default=100)
    p.add_argument("--time-limit", type=float, default=20.0)
    p.add_argument("--goal-s", type=float, default=300.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--strategy", default="auto", choices=list(evaluation.STRATEGIES),
                   help="batching of sensing/planning over runs (EvaluationConfig.strategy)")
    p.add_argument("--chunks", type=int, default=4, help="chunks of --strategy chunks")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent compilation cache (entries say whether it was empty: cold, or filled: warm)")
    args = p.parse_args(argv)
    cache_tag = ""
    if args.compile_cache:
        from pathlib import Path

        warm = Path(args.compile_cache).is_dir() and any(Path(args.compile_cache).iterdir())
        evaluation.enable_compile_cache(args.compile_cache)
        cache_tag = ", warm compile cache" if warm else ", cold compile cache"
    cfg = evaluation.EvaluationConfig(perception=args.perception, time_limit=args.time_limit,
                                      lidar=LidarConfig(points_per_ring=args.points_per_ring),
                                      max_batch=args.max_batch, strategy=args.strategy, chunks=args.chunks)
    methods = evaluation.parse_methods(args.methods)
    t0 = time.perf_counter()
    result = evaluation.evaluate(jax.random.PRNGKey(args.seed), methods, args.runs, cfg, progress=False)
    summary = evaluation.summarize(result, cfg, seed=args.seed)
    wall = time.perf_counter() - t0
    frames = sum(int(np.asarray(r["frames"]["time"]).shape[0]) * args.runs for r in result["methods"].values())
    # the strategy actually used ("auto" on an accelerator is "chunks"); the CPU default "map" stays
    # untagged, so that the CPU entries keep their earlier names
    resolved = evaluation.resolve_strategy(args.strategy)
    strategy_tag = "" if resolved == "map" else f", strategy {resolved}" + (
        f" x{args.chunks}" if resolved == "chunks" else "")
    tag = (f"{len(methods)} methods x {args.runs} runs, {args.perception}, {args.points_per_ring} pts/ring"
           f"{cache_tag}{strategy_tag}")
    emit(f"evaluate_wall_s ({tag})", wall, "s", goal=f"<= {args.goal_s} s", met=bool(wall <= args.goal_s))
    for m, r in result["methods"].items():
        emit(f"evaluate_wall_s/{m}", float(r["wall_time_s"]), "s")
    emit("evaluate_frames_per_s", frames / wall, "frames/s")
    for m, s in summary["methods"].items():
        print(json.dumps({"method": m, "detectable_frames": s["detectable_frames"], "frames": s["frames"],
                          "occlusion_ratio": s["occlusion_ratio"], "ap_r40_moderate": s["ap_r40_moderate"],
                          "collisions": s["collisions"], "stuck_runs": s["stuck_runs"]}), flush=True)
        for detail in collision_details(result, m):
            print(json.dumps(detail), flush=True)


def collision_details(result: dict, method: str) -> list:
    """One dict per run of ``method`` that collided: run index, first collision tick and what the planner
    was given there (ego pose, confirmed memory slots) beside the ground-truth obstacles, so that a
    collision seen only in a large (GPU) evaluation can be diagnosed and replayed on the CPU."""
    fr = result["methods"][method]["frames"]
    col = np.asarray(fr["collision"]) & np.asarray(fr["active"])
    sc = result["scenario"]
    out = []
    for b in np.nonzero(col.any(axis=1))[0]:
        t = int(np.argmax(col[b]))
        hits = np.asarray(fr["memory_hits"][b, t])
        out.append({
            "collision_run": int(b), "method": method, "tick": t, "frames": int(col[b].sum()),
            "pose": np.round(fr["pose"][b, t], 3).tolist(),
            "clearance_before": np.round(fr["clearance"][b, max(t - 3, 0):t + 1], 3).tolist(),
            "collision_risk": bool(fr["collision_risk"][b, t]),
            "confirmed_obstacles": int(fr["confirmed_obstacles"][b, t]),
            "memory": [np.round(np.r_[fr["memory_boxes_center"][b, t, k, :2], fr["memory_boxes_size"][b, t, k, :2],
                                      fr["memory_boxes_yaw"][b, t, k], hits[k]], 2).tolist()
                       for k in range(hits.shape[0]) if hits[k] > 0],
            "obstacles": np.round(np.c_[sc["obstacle_center"][b][:, :2], sc["obstacle_size"][b][:, :2],
                                        sc["obstacle_yaw"][b]], 2).tolist(),
            "target": np.round(sc["target_center"][b][:2], 2).tolist(),
        })
    return out


if __name__ == "__main__":
    main()
