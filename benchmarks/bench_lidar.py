"""Lidar ray-casting speed (issue 5): rays per second of the "boxes" and "mjx" backends.

Run: ``python benchmarks/bench_lidar.py [--quick] [--scenes 1 8] [--boxes 16 64]
[--mjx-channels 16]``.

Prints one JSON line per measurement:
``{name, machine, value, unit, reference, reference_value, ratio, goal, met}``.

Measurements:

* ``lidar_multilane_scan_ms``: one default scan (64 × 2,048 = 131,072 rays)
  of the nominal multilane scene (K = 6: 8 boxes + ground) with the "boxes"
  backend, full :class:`~croa_jax.lidar_mjx.Scan` returned, jitted; goal
  ≤ 5 ms on the 2-core CI CPU. Reference: the same scan with "mjx".
* ``lidar_multilane_speedup_vs_mjx``: mjx time / boxes time; goal ≥ 10.
* ``lidar_rays_per_s/<backend>/scenes=<B>/boxes=<N>``: throughput of a
  jitted ``vmap`` of :func:`~croa_jax.lidar_mjx.scan` over B random scenes
  with N box geoms (ego + target + N − 2 obstacles), returning distance and
  geom id. The "mjx" backend uses ``--mjx-channels`` rings (default 16, i.e.
  32,768 rays a scene) to bound its memory and run time; rays/s are per ray
  either way. On a GPU, ``--scenes 1 64 512 4096`` gives the issue's sweep
  (goal there: ≥ 1e10 rays/s summed over the batch on an H100).

Timing: the minimum over ``--repeats`` calls after a warm-up (compile)
call, with ``block_until_ready``.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import common  # noqa: E402
from croa_jax import lidar_mjx as L  # noqa: E402
from croa_jax import scenarios, types  # noqa: E402


def _emit(name, value, unit, reference=None, reference_value=None, goal=None, met=None):
    """One JSON line in the runner's format (``benchmarks.common``)."""
    common.emit(common.make_entry(name, value, unit, reference, reference_value, goal, met))


def _timed(fn, *args, repeats: int) -> float:
    """Seconds per call: the minimum over ``repeats`` calls after one warm-up."""
    return common.time_call(fn, *args, repeats=repeats, fresh_compile=False).min_s


def random_scenarios(num_boxes: int, batch: int, seed: int = 0) -> types.Scenario:
    """B random scenes with ``num_boxes`` box geoms (ego + target + obstacles).

    The draws are made per scene in the same order as before, but the batch is
    built with one ``make_box`` call per field (NumPy), not B eager JAX calls:
    building 4,096 scenes one by one took over a minute of host time on the GPU
    machine (benchmark runner fix, issue 9).
    """
    k = num_boxes - 2
    rng = np.random.default_rng(seed)
    ego, t_xy, t_yaw, o_xy, o_yaw = [], [], [], [], []
    for _ in range(batch):
        xy = np.stack([rng.uniform(5, 95, k), rng.uniform(-10, 10, k)], -1)
        ego.append([0.0, 0.0, rng.uniform(-0.2, 0.2)])
        t_xy.append([rng.uniform(30, 60), rng.uniform(-4, 4)])
        t_yaw.append(rng.uniform(-3, 3))
        o_xy.append(xy)
        o_yaw.append(rng.uniform(-np.pi, np.pi, k))
    return types.Scenario(
        ego=jnp.asarray(np.asarray(ego), dtype=jnp.float32),
        target=types.make_box(np.asarray(t_xy), np.tile([3.8, 1.7, 1.5], (batch, 1)), np.asarray(t_yaw)),
        obstacles=types.make_box(np.asarray(o_xy), np.tile([5.1, 2.0, 1.9], (batch, k, 1)), np.asarray(o_yaw)),
        target_mean=jnp.zeros((batch, 2)),
        target_cov=jnp.tile(jnp.eye(2), (batch, 1, 1)),
        road=types.Road(lane_centers=jnp.zeros((batch, 1)), y_min=jnp.full((batch,), -10.0),
                        y_max=jnp.full((batch,), 10.0)),
    )


def bench_multilane(repeats: int) -> None:
    sc = scenarios.multilane_nominal()
    scene = L.build_scene(sc)
    cfg = L.LidarConfig()
    key = jax.random.PRNGKey(0)
    times = {}
    for backend in L.BACKENDS:
        fn = jax.jit(lambda s, p, k, b=backend: L.scan(scene, s, p, cfg, k, backend=b))
        times[backend] = _timed(fn, sc, sc.ego, key, repeats=repeats if backend == "boxes" else max(2, repeats // 5))
    # the public (eager) entry point: validation + dispatch to the cached jit
    public = _timed(lambda s, p, k: L.scan(scene, s, p, cfg, k), sc, sc.ego, key, repeats=repeats)
    boxes_ms, mjx_ms = 1e3 * times["boxes"], 1e3 * times["mjx"]
    _emit("lidar_multilane_scan_ms", boxes_ms, "ms", "mjx backend, same scan", mjx_ms, "<= 5 ms", boxes_ms <= 5.0)
    _emit("lidar_multilane_scan_public_call_ms", 1e3 * public, "ms", "jitted boxes scan", boxes_ms, None, None)
    _emit(
        "lidar_multilane_rays_per_s/boxes", cfg.num_rays / times["boxes"], "rays/s",
        "mjx backend", cfg.num_rays / times["mjx"], ">= 2.5e7 rays/s", cfg.num_rays / times["boxes"] >= 2.5e7,
    )
    speedup = times["mjx"] / times["boxes"]
    _emit("lidar_multilane_speedup_vs_mjx", speedup, "x", None, None, ">= 10", speedup >= 10)


def bench_throughput(scene_counts, box_counts, mjx_channels: int, repeats: int, backends, mjx_max_scenes: int) -> None:
    key = jax.random.PRNGKey(0)
    for nb in box_counts:
        batch_all = random_scenarios(nb, max(scene_counts))
        scene = L.build_scene(batch_all[0])
        for backend in backends:
            cfg = L.LidarConfig() if backend == "boxes" else L.LidarConfig(channels=mjx_channels)
            for b in scene_counts:
                if backend == "mjx" and b > mjx_max_scenes:
                    continue  # mjx.ray's per-geom temporaries grow as scenes × rays × geoms
                batch = batch_all[:b]
                keys = jax.random.split(key, b)

                def one(s, p, k, backend=backend, cfg=cfg):
                    out = L.scan(scene, s, p, cfg, k, backend=backend)
                    return out.distance, out.geom_id

                fn = jax.jit(jax.vmap(one))
                rep = repeats if backend == "boxes" else max(2, repeats // 5)
                t = _timed(fn, batch, batch.ego, keys, repeats=rep)
                _emit(f"lidar_rays_per_s/{backend}/scenes={b}/boxes={nb}", b * cfg.num_rays / t, "rays/s")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="multilane scan only")
    p.add_argument("--scenes", type=int, nargs="+", default=[1, 8])
    p.add_argument("--boxes", type=int, nargs="+", default=[16, 64])
    p.add_argument("--backends", nargs="+", default=list(L.BACKENDS), choices=list(L.BACKENDS))
    p.add_argument("--mjx-channels", type=int, default=16)
    p.add_argument("--mjx-max-scenes", type=int, default=8)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    bench_multilane(args.repeats)
    if not args.quick:
        bench_throughput(
            args.scenes, args.boxes, args.mjx_channels, args.repeats, args.backends, args.mjx_max_scenes
        )


if __name__ == "__main__":
    main()
