"""Quickstart: the multi-lane scenario, target samples and the occlusion probability.

Builds the nominal ``"multilane"`` layout (SPEC §9) and a jittered batch,
draws M target samples (eq. 6), prints the occlusion probability C_occ
(disc model, eq. 4, and the exact box model) at a few candidate ego end
points, and saves a top-down PNG of lanes, boxes and samples (occluded
samples in another colour).

Run:  python examples/quickstart.py --out quickstart.png
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax import geometry, sampling, scenarios
from croa_jax.types import VehicleParams

CANDIDATES = {
    "start (lane 1)": (0.0, 0.0),
    "lane 1, behind O0": (30.0, 0.0),
    "left, gap view": (25.0, 5.0),
    "lane 3": (15.0, 7.0),
    "right, lane 0": (33.0, -3.0),
}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="quickstart.png", help="path of the PNG to write")
    parser.add_argument("--num-samples", type=int, default=1000, help="target samples M")
    parser.add_argument("--batch", type=int, default=64, help="number of jittered scenarios")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed")
    parser.add_argument("--view", default="left, gap view", choices=sorted(CANDIDATES), help="viewpoint for the plot")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    t0 = time.perf_counter()
    key_scen, key_samp, key_batch = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    del key_scen

    sc = scenarios.multilane_nominal()
    samples, weights = sampling.sample_target(key_samp, sc.target_mean, sc.target_cov, args.num_samples)
    points = jnp.asarray(list(CANDIDATES.values()))

    @jax.jit
    def probabilities(points, samples, weights):
        inscribed = sampling.obstacle_radii(sc.obstacles, "inscribed")

        def at(p):
            return (
                sampling.occlusion_probability(p, samples, weights, sc.obstacles, model="disc"),
                sampling.occlusion_probability(p, samples, weights, sc.obstacles, model="disc", radii=inscribed),
                sampling.occlusion_probability(p, samples, weights, sc.obstacles, model="exact"),
            )

        return jax.vmap(at)(points)

    disc, disc_small, exact = probabilities(points, samples, weights)
    print(f"multilane nominal: ego {np.asarray(sc.ego).tolist()}, target at {np.asarray(sc.target_mean).tolist()}, "
          f"K = {sc.num_obstacles}, M = {args.num_samples} samples (eq. 6 weights)")
    print("C_occ with the disc model (eq. 4; enclosing discs R = half diagonal, and inscribed discs R = half width)")
    print("and with the exact box model (segment sample -> ego vs obstacle boxes):")
    print(f"{'candidate end point':<22} {'(x, y)':>14} {'disc':>8} {'disc R=w/2':>11} {'exact':>8}")
    for (name, xy), d, ds, e in zip(CANDIDATES.items(), np.asarray(disc), np.asarray(disc_small), np.asarray(exact)):
        print(f"{name:<22} {str(xy):>14} {d:8.3f} {ds:11.3f} {e:8.3f}")

    # a jittered batch: occlusion seen from each scenario's own start pose
    batch = scenarios.get_scenario("multilane")(key_batch, args.batch)
    keys = jax.random.split(key_samp, args.batch)

    @jax.jit
    def from_start(batch, keys):
        def one(s, k):
            g, w = sampling.sample_target(k, s.target_mean, s.target_cov, args.num_samples)
            p = s.ego[:2]
            centre_hidden = sampling.occluded_exact(p, s.target_mean, s.obstacles)
            return sampling.occlusion_probability(p, g, w, s.obstacles, model="exact"), centre_hidden

        return jax.vmap(one)(batch, keys)

    c_start, hidden = from_start(batch, keys)
    print(f"jittered batch of {args.batch}: C_occ(exact) from the start pose mean {float(jnp.mean(c_start)):.3f}, "
          f"target centre hidden in {100 * float(jnp.mean(hidden)):.0f}% of the scenarios")

    view = jnp.asarray(CANDIDATES[args.view])
    occluded = np.asarray(jax.jit(jax.vmap(lambda z: sampling.occluded_exact(view, z, sc.obstacles)))(samples))
    plot(args.out, sc, np.asarray(samples), occluded, np.asarray(view), args.view)
    print(f"wrote {args.out} ({time.perf_counter() - t0:.1f} s)")


def plot(path, sc, samples, occluded, view, view_name) -> None:
    """Top-down plot of lanes, boxes, samples (occluded from ``view`` in red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    veh_box = geometry.ego_box(sc.ego, VehicleParams())
    fig, ax = plt.subplots(figsize=(12, 4.4))
    road = sc.road
    ax.axhspan(float(road.y_min), float(road.y_max), color="0.92", zorder=0)
    edges = np.asarray(road.lane_centers) - 0.5 * road.lane_width
    for y in list(edges[1:]):
        ax.axhline(y, color="0.6", ls="--", lw=0.8, zorder=1)
    for y in (float(road.y_min), float(road.y_max)):
        ax.axhline(y, color="0.3", lw=1.2, zorder=1)

    def draw(box, color, label):
        ax.add_patch(Polygon(np.asarray(geometry.box_vertices(box)), closed=True, fc=color, ec="k", alpha=0.8, label=label, zorder=3))

    draw(veh_box, "tab:blue", "ego")
    draw(sc.target, "tab:green", "target")
    for k in range(sc.num_obstacles):
        draw(sc.obstacles[k], "0.45", "obstacles" if k == 0 else None)
        c = np.asarray(sc.obstacles.center[k, :2])
        ax.text(c[0], c[1], f"O{k}", ha="center", va="center", fontsize=7, color="w", zorder=4)
    ax.scatter(*samples[occluded].T, s=3, c="tab:red", label=f"samples occluded from '{view_name}'", zorder=6)
    ax.scatter(*samples[~occluded].T, s=4, c="lime", ec="k", lw=0.2, label="visible samples", zorder=6)
    ax.plot(*np.stack([view, np.asarray(sc.target_mean)]).T, c="gold", lw=0.8, ls=":", zorder=5)
    ax.plot(*view, marker="*", ms=14, c="gold", mec="k", zorder=5, label="viewpoint")
    for name, xy in CANDIDATES.items():
        ax.plot(*xy, marker="x", c="k", zorder=5)
        ax.annotate(name, xy, textcoords="offset points", xytext=(3, 4), fontsize=7)
    ax.set_xlim(-5, 58)
    ax.set_ylim(float(road.y_min) - 0.5, float(road.y_max) + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("croa_jax multilane scenario (nominal): target samples and occlusion")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), fontsize=7, ncol=6)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


if __name__ == "__main__":
    main()
