"""Compare CROA, OMPC, RDA and PF in closed loop on the multilane scenario (paper Fig. 3 / 4a, Table 1).

Usage::

    python examples/compare_planners.py [--runs 128] [--chunk 32] [--methods croa,rda,pf,ompc] [--out DIR]

Writes ``DIR/trajectories.png`` (top-down view of the nominal scene: obstacles,
target, the four trajectories), ``DIR/visibility.png`` (target visible
fraction over time), and, with ``--runs N > 0``, ``DIR/results.json`` with the
per-method summary over N jittered scenarios (the pooled occlusion ratio, occluded ticks over
ticks, with its 95 % bootstrap CI over runs, beside the per-run mean and its CI; collisions, stuck
runs, time to target) and the paired baseline − CROA gaps of the per-run means with CIs; it prints
them as a Markdown table. Oracle perception (ground truth).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from croa_jax import geometry, planner, rollout, scenarios


def _plot(out_dir, scenario, records, sim):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    colors = {"croa": "tab:red", "ompc": "tab:purple", "rda": "tab:blue", "pf": "tab:gray"}
    fig, ax = plt.subplots(figsize=(12, 3.6))
    for k in range(scenario.num_obstacles):
        v = np.asarray(geometry.box_vertices(scenario.obstacles[k]))
        ax.add_patch(Polygon(v, closed=True, fc="lightsteelblue", ec="navy"))
        ax.text(*np.asarray(scenario.obstacles.center[k, :2]), f"O{k}", ha="center", va="center", fontsize=7)
    ax.add_patch(Polygon(np.asarray(geometry.box_vertices(scenario.target)), closed=True, fc="lightgreen", ec="darkgreen"))
    road = scenario.road
    for y in (float(road.y_min), float(road.y_max)):
        ax.axhline(y, color="k", lw=1)
    for y in np.asarray(road.lane_centers)[:-1] + 0.5 * road.lane_width:
        ax.axhline(y, color="k", lw=0.5, ls="--")
    for name, rec in records.items():
        act = np.asarray(rec.active[0])
        p = np.asarray(rec.pose[0])[act]
        ax.plot(p[:, 0], p[:, 1], color=colors.get(name, "k"), label=name.upper())
        ax.quiver(p[::10, 0], p[::10, 1], np.cos(p[::10, 2]), np.sin(p[::10, 2]), color=colors.get(name, "k"), scale=40, width=0.002)
    ax.set_aspect("equal")
    ax.set_xlim(-3, 56)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Nominal multilane scene: trajectories (oracle perception)")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "trajectories.png"), dpi=130)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 3))
    for name, rec in records.items():
        act = np.asarray(rec.active[0])
        t = np.arange(act.size) * sim.sim_dt
        vis = np.where(act, np.asarray(rec.visible_fraction[0]), np.nan)
        ax.plot(t, vis, color=colors.get(name, "k"), label=name.upper())
    ax.axhline(sim.visibility_threshold, color="k", ls=":", lw=1, label="occlusion threshold")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("visible fraction of target")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "visibility.png"), dpi=130)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=0, help="jittered runs per method for results.json (0: plots only)")
    ap.add_argument("--chunk", type=int, default=32, help="scenarios per jitted batch")
    ap.add_argument("--methods", default="croa,ompc,rda,pf")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/compare_planners")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    methods = args.methods.split(",")
    cfg, sim = planner.PlannerConfig(), rollout.SimConfig()

    nominal = scenarios.multilane_nominal()
    one = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], nominal)
    recs = {}
    for name in methods:
        t0 = time.time()
        recs[name], _ = rollout.simulate(planner.get_planner(name), one, cfg, jax.random.PRNGKey(args.seed))
        m = rollout.run_metrics(recs[name])
        print(f"nominal {name}: occlusion {m['occlusion_ratio'][0]:.3f} reached {not m['stuck'][0]} "
              f"t={m['time_to_target'][0]:.1f}s min clearance {m['min_clearance'][0]:.2f} m ({time.time() - t0:.0f}s)", flush=True)
    _plot(args.out, nominal, recs, sim)
    if args.runs <= 0:
        return
    key = jax.random.PRNGKey(args.seed)
    gen = scenarios.get_scenario("multilane")
    results, per_run = {}, {}
    for name in methods:
        chunks = []
        t0 = time.time()
        for c in range(0, args.runs, args.chunk):
            b = min(args.chunk, args.runs - c)
            sc = gen(jax.random.fold_in(key, c), args.chunk)
            sc = jax.tree_util.tree_map(lambda a: a[:b], sc)
            rec, _ = rollout.simulate(planner.get_planner(name), sc, cfg, jax.random.fold_in(jax.random.PRNGKey(args.seed + 1), c))
            chunks.append(rec)
            print(f"  {name}: {c + b}/{args.runs} runs ({time.time() - t0:.0f}s)", flush=True)
        rec = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *chunks)
        results[name] = rollout.summarize(rec, jax.random.PRNGKey(100))
        per_run[name] = rollout.run_metrics(rec)
        print(name, results[name], flush=True)
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump({"runs": args.runs, "methods": results}, f, indent=2)
    gaps = {}
    if "croa" in per_run:
        for name in per_run:
            if name == "croa":
                continue
            d = per_run[name]["occlusion_ratio"] - per_run["croa"]["occlusion_ratio"]
            gaps[f"{name}_minus_croa"] = {
                "mean": float(d.mean()),
                "ci95": rollout.bootstrap_ci(jax.random.PRNGKey(7), d),
            }
    out = {"runs": args.runs, "seed": args.seed, "perception": "oracle", "methods": results, "occlusion_gap": gaps}
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(out, f, indent=2)
    print(format_table(results, gaps))


def format_table(results: dict, gaps: dict) -> str:
    """The per-method summary as a Markdown table (README "Results"), then the paired gaps."""
    rows = ["| method | occlusion ratio, pooled [95 % CI] | per-run mean [95 % CI] | collisions | stuck runs "
            "| time to target | min. clearance |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in results.items():
        lo, hi = r["occlusion_ratio_ci"]
        mlo, mhi = r["occlusion_ratio_mean_ci"]
        ttt = "never reached" if r["time_to_target"] is None else f"{r['time_to_target']:.1f} s"
        rows.append(f"| {name.upper()} | {r['occlusion_ratio']:.3f} [{lo:.3f}, {hi:.3f}] "
                    f"| {r['occlusion_ratio_mean']:.3f} [{mlo:.3f}, {mhi:.3f}] | {r['collisions']} "
                    f"| {r['stuck_runs']} | {ttt} | {r['min_clearance']:.2f} m |")
    for k, g in gaps.items():
        rows.append(f"{k.replace('_minus_', ' − ').upper()} (per-run means, paired): {g['mean']:+.3f} "
                    f"[{g['ci95'][0]:+.3f}, {g['ci95'][1]:+.3f}]")
    return "\n".join(rows)


if __name__ == "__main__":
    main()
