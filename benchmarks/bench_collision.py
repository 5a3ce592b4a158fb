"""Benchmark of croa_jax.collision: batched box-box distances and duals.

Prints JSON lines {name, machine, value, unit, reference, reference_value,
ratio, goal, met}: pairs per second of ``box_distance`` (QP route and closed
form) in one vmapped call, against shapely's polygon distance (sequential),
plus the accuracy against shapely.

Usage: python benchmarks/bench_collision.py [--pairs 6000]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax.collision import CollisionSettings, box_distance
from croa_jax.geometry import box_vertices
from croa_jax.types import Box


def machine() -> str:
    dev = jax.devices()[0]
    return f"{platform.node()} {os.cpu_count()}cpu {dev.platform}"


def emit(**rec):
    base = dict(name=None, machine=machine(), value=None, unit=None, reference=None, reference_value=None,
                ratio=None, goal=None, met=None)
    base.update(rec)
    if base["reference_value"] and base["value"] is not None:
        base["ratio"] = base["value"] / base["reference_value"]
    print(json.dumps(base), flush=True)


def random_boxes(rng, n):
    c = np.concatenate([rng.uniform(-8, 8, (n, 2)), np.full((n, 1), 0.7)], 1)
    s = np.concatenate([rng.uniform(0.5, 5, (n, 2)), np.full((n, 1), 1.4)], 1)
    return Box(center=jnp.asarray(c, jnp.float32), size=jnp.asarray(s, jnp.float32),
               yaw=jnp.asarray(rng.uniform(-np.pi, np.pi, n), jnp.float32))


def main(argv=None):
    import shapely

    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=6000)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    A, B = random_boxes(rng, args.pairs), random_boxes(rng, args.pairs)
    va, vb = np.asarray(jax.vmap(box_vertices)(A), np.float64), np.asarray(jax.vmap(box_vertices)(B), np.float64)
    t0 = time.perf_counter()
    ref = shapely.distance(shapely.polygons(va), shapely.polygons(vb))
    t_shp = time.perf_counter() - t0
    for method in ("qp", "exact"):
        f = jax.jit(jax.vmap(functools.partial(box_distance, settings=CollisionSettings(method=method))))
        jax.block_until_ready(f(A, B))
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            r = jax.block_until_ready(f(A, B))
            best = min(best, time.perf_counter() - t0)
        err = float(np.abs(np.asarray(r.distance, np.float64) - ref).max())
        emit(name=f"collision/box_distance_{method}_float32", value=args.pairs / best, unit="pairs/s",
             reference="shapely.distance (vectorised, float64)", reference_value=args.pairs / t_shp,
             goal="max error <= 1e-4 m", met=bool(err <= 1e-4), max_abs_err_m=err, pairs=args.pairs)


if __name__ == "__main__":
    main()
