"""Scaling-curve PNGs of the benchmark suite (issue 9), drawn from result entries.

Curves (one line per machine and series, log-log axes):

* ``planner_latency_vs_batch.png``: per-step planner latency (one batched
  call, ms) vs batch size B, from ``planner`` entries whose name carries
  ``B=<n>`` (a rate in scenario-steps/s is turned into ``B / rate``): one
  curve per machine, method and device split, the best figure measured at
  each B over every run of that series (a trailing ``[label]`` other than the
  device split, e.g. ``[after: 0428cd6, pair 1]`` or ``[base]``, names one run
  of the series); ``planner_throughput_variant/`` and ``profile/planner``
  entries, which measure settings other than the default, are left out;
* ``planner_variants.png``: every labelled planner run, variant and profile
  as one bar (ms per batched step), grouped by machine and batch size, so
  that runs of one machine and batch are read side by side;
* ``lidar_rays_vs_scenes.png``: rays/s vs scenes, from
  ``lidar_rays_per_s/<backend>/scenes=<n>/boxes=<m>``;
* ``qp_solves_vs_batch.png``: QP solves/s vs batch size, from ``admm_qp``
  entries with ``B=<n>`` and a unit ending in ``/s`` and no ``[label]`` (the
  device split aside), ``profile/qp`` entries left out;
* ``qp_variants.png``: the labelled QP-rate runs (``[planner]``,
  ``[max_iter=250]``, ...) and the QP profiles as bars of QP solves/s, grouped by machine and
  batch size, fastest first;
* ``evaluation_runs_vs_devices.png``: evaluation runs/s (methods × runs / wall
  s) vs the number of devices of the machine;
* ``qp_accuracy_vs_rate.png``: QP solves/s vs accuracy (median max |U − U*|
  against Clarabel) of the swept settings of ``bench_admm_qp --only-croa``
  (``admm_qp/planner_croa/osqp_sweep/...`` and ``.../ours_sweep/... [devices]``
  entries), one curve per solver and device split, the fastest run of each setting.

matplotlib is imported lazily (Agg backend).
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

_B_RE = re.compile(r"(?:^|[/_ (,])(?:B|batch|scenes)=(\d+)|_B(\d+)$")


def _batch_of(name: str):
    m = _B_RE.search(name)
    return int(m.group(1) or m.group(2)) if m else None


def _series_name(name: str) -> str:
    """The entry name with its batch field removed (``a/B=64/b`` → ``a/b``)."""
    s = re.sub(r"(?:[/_ ,])?(?:B|batch|scenes)=\d+|_B\d+$", "", name)
    return s.strip("/_ ,")


_DEVICES_LABEL_RE = re.compile(r"^\d+ CPU devices$")
_LABEL_RE = re.compile(r"\s*\[([^\[\]]*)\]\s*$")


def _split_label(name: str):
    """``(curve series, run label)`` of an entry name with its batch field removed.

    The device split (``[2 CPU devices]``) stays in the series; any other trailing ``[label]`` is the
    run's label (``None`` when there is none).
    """
    s, label = _series_name(name), None
    m = _LABEL_RE.search(s)
    if m and not _DEVICES_LABEL_RE.match(m.group(1)):
        s, label = s[: m.start()], m.group(1)
    return s.strip(), label


def _bar_label(series: str, label) -> str:
    """A bar's label: the series with its run label (if any) put back."""
    return f"{series} [{label}]" if label is not None else series


def _devices_of(machine: str) -> int:
    m = re.match(r"^[A-Z]+: (\d+)x ", machine or "")
    if m:
        return int(m.group(1))
    m = re.search(r"(\d+) XLA host devices", machine or "")
    return int(m.group(1)) if m else 1


def _short_machine(machine: str) -> str:
    """The machine without its trailing ``(...)`` and XLA host-device count (the series carry the split)."""
    m = machine or "?"
    m = re.sub(r"\s*\([^()]*\)$", "", m)
    m = re.sub(r",\s*\d+ XLA host devices?$", "", m)
    return m[:40]


def curves(entries: list) -> dict:
    """``{plot: {(machine, series): [(x, y), ...]}}`` for the scaling plots.

    ``"planner_variants"`` and ``"qp_variants"`` are ``{(machine, B): [(label, y), ...]}`` instead: the
    bars of ``planner_variants.png`` (ms) and ``qp_variants.png`` (QP solves/s), fastest first.
    """
    out = {"planner": {}, "lidar": {}, "qp": {}, "evaluation": {}, "qp_accuracy": {}, "planner_variants": {},
           "qp_variants": {}}
    best, best_sweep = {}, {}
    for e in entries:
        name, v, unit = str(e.get("name", "")), e.get("value"), e.get("unit") or ""
        if e.get("error") or e.get("lower_bound") or not isinstance(v, (int, float)) or v <= 0:
            continue  # a run cut off at its limit gives no point
        mach = _short_machine(e.get("machine", ""))
        sweep = re.match(r"^admm_qp/[^/]+/(osqp|ours)_sweep/[^\[]*(?:\[(.+)\])?$", name)
        if sweep:  # accuracy sweep: one point per setting, never a batch-size curve
            err = e.get("u_err_median")
            if isinstance(err, (int, float)) and err > 0:
                series = "OSQP, sequential" if sweep.group(1) == "osqp" else f"ADMM [{sweep.group(2) or '1 device'}]"
                key = (mach, series, name)  # several runs of one setting: its fastest
                if key not in best_sweep or v > best_sweep[key][1]:
                    best_sweep[key] = (float(err), v)
            continue
        b = _batch_of(name)
        if b is None and isinstance(e.get("batch"), int):
            b = e["batch"]
        if name.startswith("lidar_rays_per_s/") and b is not None:
            out["lidar"].setdefault((mach, _series_name(name)), []).append((b, v))
        elif (name.startswith("planner") or name.startswith("profile/planner")) and b is not None:
            if unit == "ms":
                y = v
            elif unit.endswith("/s"):
                y = 1e3 * b / v
            else:
                continue
            series, label = _split_label(name)
            variant = name.startswith(("planner_throughput_variant/", "profile/"))
            if label is not None or variant:
                out["planner_variants"].setdefault((mach, b), []).append((_bar_label(series, label), y))
            if not variant:
                key = (mach, series, b)
                best[key] = min(best.get(key, y), y)
        elif (name.startswith("admm_qp") or name.startswith("profile/qp")) and b is not None and unit.endswith("/s") \
                and not re.search(r"matched_to_|/vs_cvxpy", name):  # one-batch comparisons: REPORT's tables
            series, label = _split_label(name)
            if label is None and not name.startswith("profile/"):
                out["qp"].setdefault((mach, series), []).append((b, v))
            else:
                out["qp_variants"].setdefault((mach, b), []).append((_bar_label(series, label), v))
        elif name.startswith("evaluate_wall_s (") and unit == "s":
            m = re.search(r"(\d+) methods x (\d+) runs", name)
            if m:
                runs = int(m.group(1)) * int(m.group(2))
                out["evaluation"].setdefault((mach, "runs/s"), []).append((_devices_of(e.get("machine")),
                                                                           runs / v))
    for (mach, series, b), y in best.items():
        out["planner"].setdefault((mach, series), []).append((b, y))
    for (mach, series, _), point in best_sweep.items():
        out["qp_accuracy"].setdefault((mach, series), []).append(point)
    for key, plot in out.items():
        for k in plot:
            if key.endswith("_variants"):  # bars: fastest first
                plot[k] = sorted(set(plot[k]), key=lambda p: (p[1] if key == "planner_variants" else -p[1], p[0]))
            else:
                plot[k] = sorted(set(plot[k]))
    return out


_META = {
    "planner": ("planner_latency_vs_batch.png", "Planner: latency of one batched step (best measured at each B)",
                "batch size B", "ms per batched step"),
    "planner_variants": ("planner_variants.png", "Planner runs, variants and profiles at one batch size",
                         "ms per batched step", None),
    "qp_variants": ("qp_variants.png", "ADMM QP: labelled runs at one batch size", "QP solves/s", None),
    "lidar": ("lidar_rays_vs_scenes.png", "Lidar: rays per second vs scenes", "scenes", "rays/s"),
    "qp": ("qp_solves_vs_batch.png", "ADMM QP: solves per second vs batch size", "batch size B", "QP solves/s"),
    "evaluation": ("evaluation_runs_vs_devices.png", "Evaluation: runs per second vs devices", "devices",
                   "runs/s (methods × runs / wall s)"),
    "qp_accuracy": ("qp_accuracy_vs_rate.png", "Real CROA QPs: throughput vs accuracy (swept settings)",
                    "median max |U − U*| against Clarabel (lower = more accurate)", "QP solves/s"),
}


def write_plots(entries: list, folder) -> list:
    """Write the scaling PNGs that have data to ``folder``; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for key, data in curves(entries).items():
        if not data:
            continue
        fname, title, xlabel, ylabel = _META[key]
        if key.endswith("_variants"):
            written.append(_write_bars(plt, data, folder / fname, title, xlabel))
            continue
        fig, ax = plt.subplots(figsize=(7, 4.5))
        colours = plt.get_cmap("tab20" if len(data) > 10 else "tab10")
        for i, ((mach, series), pts) in enumerate(sorted(data.items())):
            xs, ys = zip(*pts)
            label = f"{series} — {mach}" if key != "evaluation" else mach
            ax.plot(xs, ys, "o-", color=colours(i % colours.N), label=textwrap.fill(label, 110, subsequent_indent="    "))
        if key == "evaluation":
            ax.set_xscale("linear")
            ax.set_xticks(sorted({x for pts in data.values() for x, _ in pts} | {1, 2}))
            ax.text(0.02, 0.02, "multi-GPU machines withheld this session: >1 device not measured",
                    transform=ax.transAxes, fontsize=8)
        elif key == "qp_accuracy":
            ax.set_xscale("log")
        else:
            ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        # below the axes, so that long series names never cover the curves
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.14), frameon=False)
        path = folder / fname
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written


def _write_bars(plt, data: dict, path: Path, title: str, xlabel: str) -> Path:
    """Horizontal bars, one per ``(label, value)`` of ``data``, in blocks of ``(machine, B)``, in the given order."""
    rows, colours, ticks = [], [], []
    cmap = plt.get_cmap("tab10")
    for i, ((mach, b), bars) in enumerate(sorted(data.items())):
        if rows:
            rows.append(None)  # a gap between blocks
        ticks.append((len(rows), f"{mach}, B = {b:,}"))
        for label, value in bars:
            rows.append((textwrap.shorten(label, 95, placeholder=" …"), value))
            colours.append(cmap(i % cmap.N))
    ys = [j for j, r in enumerate(rows) if r is not None]
    fig, ax = plt.subplots(figsize=(9, 1.2 + 0.24 * len(rows)))
    ax.barh(ys, [rows[j][1] for j in ys], color=colours, height=0.7)
    for j in ys:
        ax.text(rows[j][1], j, f" {rows[j][1]:,.0f}" if rows[j][1] >= 100 else f" {rows[j][1]:.3g}", va="center", fontsize=6)
    ax.set_yticks(ys, [rows[j][0] for j in ys], fontsize=6)
    for j, block in ticks:  # the block's machine and batch above its first bar
        ax.text(0.0, j - 0.65, block, transform=ax.get_yaxis_transform(), fontsize=7, fontweight="bold")
    ax.set_ylim(len(rows) - 0.4, -1.4)
    ax.set_xscale("log")
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.grid(True, axis="x", which="both", alpha=0.3)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
