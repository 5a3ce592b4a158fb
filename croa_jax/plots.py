"""Figures of the evaluation (paper Figs. 3, 4a, 5a, 5b) from host-side records.

Inputs are the NumPy records of :mod:`croa_jax.evaluation` (per method:
``pose`` (B, T, 3), ``active`` (B, T), ``target_points`` (B, T), ``detectable``
(B, T), ``time`` (T,)) and the scenario boxes of the runs. matplotlib is
imported lazily inside each function (it is an optional dependency) with the
non-interactive ``Agg`` backend.
"""

from __future__ import annotations

import numpy as np

METHOD_COLORS = {"croa": "tab:red", "ompc": "tab:orange", "rda": "tab:green", "pf": "tab:purple"}
METHOD_LABELS = {"croa": "CROA", "ompc": "OMPC", "rda": "RDA", "pf": "PF"}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _label(m: str) -> str:
    return METHOD_LABELS.get(m, m.upper())


def _color(m: str) -> str:
    return METHOD_COLORS.get(m, "tab:gray")


def _draw_box(ax, center, size, yaw, **kw):
    from matplotlib.patches import Polygon

    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * size[0], 0.5 * size[1]
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    world = local @ np.array([[c, s], [-s, c]]) + np.asarray(center)[:2]
    ax.add_patch(Polygon(world, closed=True, **kw))


def _draw_road(ax, road) -> None:
    """Road edges (solid) and lane lines (dashed) of ``road = (y_min, y_max, lane_centers)``; nothing if None."""
    if road is None:
        return
    y_min, y_max, lanes = road
    for y in (y_min, y_max):
        ax.axhline(y, color="k", lw=1.0)
    for y in np.asarray(lanes)[:-1] + 0.5 * np.diff(np.asarray(lanes)):
        ax.axhline(y, color="k", lw=0.6, ls="--", alpha=0.5)


def plot_trajectories(path, records: dict, scene: dict, run: int = 0, road=None) -> None:
    """Fig. 3 style: one top-down panel per method for one run.

    Obstacles are blue boxes, the target green, the ego trajectory a red line
    with heading arrows every second; frames where the target is detectable
    are marked with gold dots, and each panel's title counts them.

    Args:
        path: output PNG path.
        records: {method: records dict} (``pose``, ``active``, ``detectable``, ``time``).
        scene: per-run scenario arrays: ``target_center`` (B, 3), ``target_size``,
            ``target_yaw`` (B,), ``obstacle_center`` (B, K, 3), ``obstacle_size``,
            ``obstacle_yaw`` (B, K).
        run: which run to draw.
        road: optional (y_min, y_max, lane_centers) for lane lines.
    """
    plt = _plt()
    methods = list(records)
    fig, axes = plt.subplots(len(methods), 1, figsize=(10, 2.3 * len(methods) + 0.5), sharex=True, squeeze=False)
    for ax, m in zip(axes[:, 0], methods):
        rec = records[m]
        _draw_road(ax, road)
        for k in range(scene["obstacle_center"].shape[1]):
            _draw_box(ax, scene["obstacle_center"][run, k], scene["obstacle_size"][run, k],
                      scene["obstacle_yaw"][run, k], facecolor="tab:blue", alpha=0.6, edgecolor="navy")
        _draw_box(ax, scene["target_center"][run], scene["target_size"][run], scene["target_yaw"][run],
                  facecolor="tab:green", alpha=0.7, edgecolor="darkgreen")
        act = np.asarray(rec["active"][run], bool)
        pose = np.asarray(rec["pose"][run])[act]
        det = np.asarray(rec["detectable"][run], bool)[act]
        if pose.shape[0]:
            ax.plot(pose[:, 0], pose[:, 1], color="tab:red", lw=1.5)
            step = 10  # ticks of 0.1 s: an arrow a second
            p = pose[::step]
            ax.quiver(p[:, 0], p[:, 1], np.cos(p[:, 2]), np.sin(p[:, 2]), color="tab:red",
                      angles="xy", scale_units="xy", scale=0.4, width=0.004)
            if det.any():
                ax.scatter(pose[det, 0], pose[det, 1], s=12, color="gold", edgecolors="k", linewidths=0.3,
                           zorder=3, label="target detectable")
                ax.legend(loc="lower left", fontsize=7)
        ax.set_aspect("equal")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{_label(m)} (run {run}: target detectable in {int(det.sum())} of {int(act.sum())} frames)",
                     fontsize=9)
    axes[-1, 0].set_xlabel("x [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_occlusion_states(path, records: dict, run: int = 0) -> None:
    """Fig. 4a: occlusion state (1 = detectable, 0 = occluded) over time for one run,
    and below it the fraction of all runs whose target is detectable at each time.

    Args:
        path: output PNG path.
        records: {method: records dict} (``time``, ``active``, ``detectable``).
        run: the run of the upper panel.
    """
    plt = _plt()
    methods = list(records)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for i, m in enumerate(methods):
        rec = records[m]
        t = np.asarray(rec["time"])
        act = np.asarray(rec["active"], bool)
        det = np.asarray(rec["detectable"], bool)
        a = act[run]
        ax0.step(t[a], det[run][a].astype(float) + 1.2 * i, where="post", color=_color(m), label=_label(m))
        n_active = act.sum(0)
        frac = np.where(n_active > 0, (det & act).sum(0) / np.maximum(n_active, 1), np.nan)
        ax1.plot(t, frac, color=_color(m), label=_label(m))
    ax0.set_yticks([1.2 * i + 0.5 for i in range(len(methods))], [_label(m) for m in methods])
    ax0.set_title(f"Occlusion state of run {run} (high = detectable, low = occluded)", fontsize=9)
    ax1.set_ylabel("fraction of active runs detectable")
    ax1.set_xlabel("time [s]")
    ax1.set_ylim(-0.02, 1.02)
    ax1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_points_cdf(path, records: dict, threshold: int = 10) -> None:
    """Fig. 5a: empirical CDF of the target points per frame (active frames, all runs).

    Args:
        path: output PNG path.
        records: {method: records dict} (``active``, ``target_points``).
        threshold: detectability threshold, drawn as a vertical line.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for m, rec in records.items():
        pts = np.sort(np.asarray(rec["target_points"])[np.asarray(rec["active"], bool)])
        if pts.size == 0:
            continue
        cdf = np.arange(1, pts.size + 1) / pts.size
        ax.step(pts, cdf, where="post", color=_color(m), label=_label(m))
    ax.axvline(threshold, color="k", ls=":", lw=1, label=f"{threshold} points")
    ax.set_xscale("symlog", linthresh=10)
    ax.set_xlim(left=0)  # counts are never negative: no empty negative decade
    ax.set_xlabel("target points per frame")
    ax.set_ylabel("CDF")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_points_bars(path, summary: dict) -> None:
    """Fig. 5b: mean / median / top-15 % target points per method, with 95 % CIs.

    Args:
        path: output PNG path.
        summary: {method: summary dict with ``target_points`` = {mean, median, top15}
            and ``ci95`` with keys ``target_points_{mean,median,top15}``}.
    """
    plt = _plt()
    keys = ("target_points_mean", "target_points_median", "target_points_top15")
    names = ("mean", "median", "top 15 %")
    methods = list(summary)
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(keys))
    for i, m in enumerate(methods):
        tp = summary[m]["target_points"]
        vals = np.array([np.nan if tp[k.rsplit("_", 1)[1]] is None else tp[k.rsplit("_", 1)[1]] for k in keys], float)
        lo = np.array([np.nan if summary[m]["ci95"][k][0] is None else summary[m]["ci95"][k][0] for k in keys])
        hi = np.array([np.nan if summary[m]["ci95"][k][1] is None else summary[m]["ci95"][k][1] for k in keys])
        err = np.stack([np.clip(vals - lo, 0, None), np.clip(hi - vals, 0, None)])
        ax.bar(x + (i - 0.5 * (len(methods) - 1)) * width, np.nan_to_num(vals), width,
               yerr=np.nan_to_num(err), capsize=3, color=_color(m), label=_label(m))
    ax.set_xticks(x, names)
    ax.set_ylabel("target points per frame")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


CAUSE_STYLES = {"planner_stop": ("o", "tab:red"), "safety_check": ("s", "tab:orange"), "lidar_guard": ("^", "tab:purple"),
                "time_limit": ("x", "k")}  # marker, colour; labels: croa_jax.evaluation.CAUSE_LABELS


def plot_unreached(path, summary: dict, scene: dict, road=None, max_layouts: int = 200) -> None:
    """Where the runs that did not reach the target ended, by cause: one top-down panel per method.

    Every run's obstacle boxes are drawn faintly (the jitter shows as a cloud)
    and its target box in green; each unreached run's final ego position is a
    marker whose shape and colour give the cause
    (:func:`croa_jax.evaluation.unreached_runs`), with a short heading tick.

    Args:
        path: output PNG path.
        summary: {method: summary dict with ``unreached_runs``, a list of
            ``{"cause", "x", "y", "heading"}``}.
        scene: per-run scenario arrays as :func:`plot_trajectories`; the boxes of
            the first ``max_layouts`` runs are drawn (every end point is).
        road: optional (y_min, y_max, lane_centers) for lane lines.
        max_layouts: most runs whose boxes are drawn.
    """
    from croa_jax.evaluation import CAUSE_LABELS

    plt = _plt()
    methods = list(summary)
    fig, axes = plt.subplots(len(methods), 1, figsize=(11.5, 2.3 * len(methods) + 0.7), sharex=True, squeeze=False)
    oc, osz, oy = (np.asarray(scene[k]) for k in ("obstacle_center", "obstacle_size", "obstacle_yaw"))
    drawn = range(min(oc.shape[0], max_layouts))  # the layout cloud of the first runs keeps large B cheap
    alpha = float(np.clip(3.0 / max(len(drawn), 1), 0.015, 0.5))
    for ax, m in zip(axes[:, 0], methods):
        _draw_road(ax, road)
        for b in drawn:
            for k in range(oc.shape[1]):
                _draw_box(ax, oc[b, k], osz[b, k], oy[b, k], facecolor="tab:blue", alpha=alpha, edgecolor="none")
            _draw_box(ax, scene["target_center"][b], scene["target_size"][b], scene["target_yaw"][b],
                      facecolor="tab:green", alpha=alpha, edgecolor="none")
        ends = summary[m].get("unreached_runs", [])
        for cause, (marker, color) in CAUSE_STYLES.items():
            label = CAUSE_LABELS[cause]
            pts = np.array([[e["x"], e["y"], e["heading"]] for e in ends if e["cause"] == cause]).reshape(-1, 3)
            if pts.shape[0]:
                ax.plot(pts[:, 0], pts[:, 1], marker, color=color, ms=5, ls="none", label=f"{label} ({len(pts)})",
                        markerfacecolor="none" if marker != "x" else color)
                ax.quiver(pts[:, 0], pts[:, 1], np.cos(pts[:, 2]), np.sin(pts[:, 2]), color=color,
                          angles="xy", scale_units="xy", scale=0.6, width=0.003)
        ax.set_aspect("equal")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{_label(m)}: {len(ends)} of {int(summary[m].get('runs', oc.shape[0]))} runs did not reach "
                     "the target (where they ended)", fontsize=9)
        if ends:
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    axes[-1, 0].set_xlabel("x [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
