"""One lidar scan of the multilane scene from the ego's start pose (SPEC §8).

Run: ``python examples/lidar_scan.py [--out lidar_scan.png] [--backend boxes]``.

Builds the MJX scene of the nominal "multilane" layout, scans it once with
the default 64-channel lidar, prints the number of points on the target (and
whether it is detectable, ≥ 10 points) and saves a top-down plot of the
returned points in the ego frame, coloured by the class of the geom they hit.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from croa_jax import lidar_mjx as L
from croa_jax import scenarios


def plot_top_down(points: np.ndarray, classes: np.ndarray, path: str, title: str) -> None:
    """Save a bird's-eye scatter of ego-frame points coloured by geom class.

    Args:
        points: (N, 3) ego-frame points of the returned rays.
        classes: (N,) geom classes (L.CLASS_*).
        path: output PNG path.
        title: plot title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {L.CLASS_GROUND: "0.75", L.CLASS_OBSTACLE: "tab:blue", L.CLASS_TARGET: "tab:red"}
    fig, ax = plt.subplots(figsize=(12, 5))
    for cls, colour in colours.items():
        sel = classes == cls
        size = 0.3 if cls == L.CLASS_GROUND else 1.5
        ax.scatter(points[sel, 0], points[sel, 1], s=size, c=colour, label=f"{L.CLASS_NAMES[cls]} ({sel.sum()})")
    ax.scatter([0], [0], marker=">", c="k", s=60, label="ego (lidar)")
    ax.set_xlim(-20, 70)
    ax.set_ylim(-15, 20)
    ax.set_aspect("equal")
    ax.set_xlabel("x (ego frame, m)")
    ax.set_ylabel("y (ego frame, m)")
    ax.set_title(title)
    legend = ax.legend(loc="upper right")
    for handle in legend.legend_handles:
        handle.set_sizes([25])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="lidar_scan.png")
    p.add_argument("--backend", default="boxes", choices=list(L.BACKENDS))
    args = p.parse_args(argv)

    scenario = scenarios.multilane_nominal()
    scene = L.build_scene(scenario)
    config = L.LidarConfig()
    key = jax.random.PRNGKey(0)
    scan = L.scan(scene, scenario, scenario.ego, config, key, backend=args.backend)
    jax.block_until_ready(scan.distance)
    t0 = time.perf_counter()
    scan = jax.block_until_ready(L.scan(scene, scenario, scenario.ego, config, key, backend=args.backend))
    ms = 1e3 * (time.perf_counter() - t0)

    n_target = int(L.target_point_count(scene, scan))
    cloud, valid = L.to_point_cloud(scan)
    cloud, valid = np.asarray(cloud), np.asarray(valid)
    classes = np.asarray(L.geom_class(scene, scan.geom_id))
    print(f"rays: {config.num_rays}, returns: {int(valid.sum())}, scan time ({args.backend}): {ms:.2f} ms")
    print(f"target points: {n_target} ({'detectable' if n_target >= L.DETECTABLE_POINTS else 'occluded'})")
    print(f"obstacle points: {int((classes == L.CLASS_OBSTACLE).sum())}, ground points: {int((classes == L.CLASS_GROUND).sum())}")
    plot_top_down(
        cloud[valid, :3], classes[valid], args.out,
        f"multilane start pose: {n_target} target points ({args.backend} backend)",
    )
    # from inside the view band through the O0/O1 gap (scenarios module docstring)
    gap_pose = np.array([25.0, 5.0, 0.0], dtype=np.float32)
    gap_scan = L.scan(scene, scenario, gap_pose, config, key, backend=args.backend)
    n_gap = int(L.target_point_count(scene, gap_scan))
    print(f"target points from the gap view pose {gap_pose.tolist()}: {n_gap}")
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
