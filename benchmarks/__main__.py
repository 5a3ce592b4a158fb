"""Benchmark runner (issue 9): ``python -m benchmarks [--quick] [--out FILE] [--device] [--only NAME,...]``.

Runs every ``benchmarks/bench_*.py`` module, each in its own Python process
(fresh JAX state, fixed seeds inside each module, a time limit, and a crash or
an out-of-memory in one module costs only that module), collects the JSON
lines each prints, and writes:

* ``--out FILE`` (default ``benchmarks/results_<cpu|gpu>.json``): one JSON
  list of entries ``{name, machine, value, unit, reference, reference_value,
  ratio, goal, met}`` (see :mod:`benchmarks.common`); a module that fails or
  times out adds an entry with ``error`` (its partial output is kept);
* ``FILE`` with ``.md``: the Markdown table (REPORT.md format) and the
  issue-9 goal checklist;
* ``FILE`` with ``.meta.json``: machine, load average, per-module wall time,
  arguments and exit status;
* ``--plots DIR`` (default ``benchmarks/plots``): the scaling-curve PNGs.

Modes: default (full CPU sweep), ``--quick`` (< 10 min on the 2-core CPU,
still every CPU goal of issue 9), ``--device`` (the GPU sweep: batch sizes
1 … 4,096), ``--report`` (no runs: rebuild ``benchmarks/REPORT.md`` and the
plots from saved result files).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks import common

ROOT = Path(__file__).resolve().parent.parent
BENCH_DIR = ROOT / "benchmarks"

GPU_BATCHES = ["1", "4", "16", "64", "256", "1024", "4096"]
# persistent compilation cache of the device evaluation (empty on a fresh machine: the first run is cold)
DEVICE_COMPILE_CACHE = "/tmp/croa_bench_xla_cache"


@dataclass(frozen=True)
class Plan:
    """How the runner calls one benchmark module in each mode (argv lists; ``None`` = skip)."""

    module: str  # benchmarks.<module>
    quick: list | None
    full: list | None
    device: list | None
    timeout_quick: float = 120.0
    timeout_full: float = 900.0
    timeout_device: float = 120.0
    doc: str = ""
    # A module that measures one wall-time goal may be cut off at its limit: the runner then records
    # (name, goal) with value = the wall time at the cut (a lower bound) and met = False, per mode.
    timeout_entry: dict = field(default_factory=dict)

    def argv(self, mode: str):
        return {"quick": self.quick, "full": self.full, "device": self.device}[mode]

    def timeout(self, mode: str) -> float:
        return {"quick": self.timeout_quick, "full": self.timeout_full, "device": self.timeout_device}[mode]


# the CPU cores this process may use: the full CPU plans also measure the batch split over that many
# XLA:CPU devices (as croa-jax evaluate / tune do)
HOST_CORES = str(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))
# the QP-heavy full plans (admm_qp, planner) also split the batch over 4 XLA:CPU devices per core: a
# batch of planner QPs or steps ran 1.4-1.7x faster so than over one device per core on the 2-core host
# (session 35, benchmarks/report_notes.md); both splits are timed in the same interleaved rounds
HOST_DEVICES_OVERSUBSCRIBED = str(4 * int(HOST_CORES))
SPLITS = ",".join(str(k) for k in sorted({int(HOST_CORES), int(HOST_DEVICES_OVERSUBSCRIBED)}) if k >= 2)

# Order: short ones first, the evaluation (longest) last.
PLANS: dict[str, Plan] = {
    "admm_qp": Plan("bench_admm_qp", ["--quick"], ["--croa-qps", "128", "--host-devices", HOST_DEVICES_OVERSUBSCRIBED,
                                                   "--split-devices", SPLITS],
                    [["--batch", "256"], ["--batch", "4096"], ["--croa-rate", "4096"]],
                    timeout_quick=150, timeout_full=2400, timeout_device=300,
                    doc="ADMM QP vs OSQP / Clarabel / cvxpy+OSQP (issue 3); full: the accuracy-matched sweep on real "
                        "CROA QPs on one device and split over one and four XLA:CPU devices per core, with lax.map "
                        "and the batch-minor vmapped loop (15 min on a Zen 5 host, most of it compiling); "
                        "device: also the real-QP rate at B = 4,096"),
    "collision": Plan("bench_collision", ["--pairs", "2000"], [], None,
                      timeout_quick=90, timeout_device=45,
                      doc="box-distance duals vs shapely (issue 3/4); not on the GPU machine (no shapely there)"),
    "lidar": Plan("bench_lidar", ["--quick", "--repeats", "10"], [],
                  ["--scenes", *GPU_BATCHES, "--boxes", "16", "--mjx-max-scenes", "16", "--repeats", "10"],
                  timeout_quick=90, timeout_device=75,
                  doc="lidar backends (issue 5)"),
    "detector": Plan("bench_detector", ["--quick"], ["--batch", "1", "8"],
                     ["--batch", "1", "64", "256", "--repeats", "5"],
                     timeout_quick=150, timeout_device=60,
                     doc="SECOND detector inference / training (issue 6)"),
    "planner": Plan("bench_planner",
                    ["--methods", "croa", "--throughput-methods", "croa", "--batches", "1,64", "--repeats", "3"],
                    ["--host-devices", HOST_DEVICES_OVERSUBSCRIBED, "--split-devices", SPLITS],
                    ["--methods", "croa", "--throughput-methods", "croa", "--batches", "1,256,4096",
                     "--repeats", "5", "--warm-steps", "0"],
                    timeout_quick=240, timeout_full=1800, timeout_device=130,
                    doc="CROA / RDA / OMPC / PF planner step (issue 4)"),
    "tuning": Plan("bench_tuning", ["--batch", "64", "--time-limit", "0.3", "--repeats", "1"], [],
                   ["--batch", "64", "--repeats", "2"],
                   timeout_quick=200, timeout_full=1200, timeout_device=90,
                   doc="tuning iteration (issue 8)"),
    "evaluation": Plan("bench_evaluation", [], [], ["--runs", "1000", "--max-batch", "1000", "--goal-s", "120",
                                                    "--compile-cache", DEVICE_COMPILE_CACHE],
                       timeout_quick=330, timeout_full=1200, timeout_device=300,
                       doc="end-to-end evaluation (issue 7)",
                       timeout_entry={
                           "quick": ("evaluate_wall_s (4 methods x 20 runs, detector, 1024 pts/ring)", "<= 300.0 s"),
                           "full": ("evaluate_wall_s (4 methods x 20 runs, detector, 1024 pts/ring)", "<= 300.0 s"),
                           "device": ("evaluate_wall_s (4 methods x 1000 runs, detector, 1024 pts/ring)",
                                      "<= 120.0 s"),
                       }),
    # the same evaluation again in a new process: what a second run costs once the compilation cache is filled
    "evaluation_warm": Plan("bench_evaluation", None, None,
                            ["--runs", "1000", "--max-batch", "1000", "--goal-s", "120",
                             "--compile-cache", DEVICE_COMPILE_CACHE],
                            timeout_device=240, doc="end-to-end evaluation, warm compilation cache (issue 7)"),
    # the same once more with every run sensed at every tick ("vmap", the accelerator default before
    # session 5; "auto" now picks "chunks": the sensing of ended runs skipped chunk by chunk)
    "evaluation_vmap": Plan("bench_evaluation", None, None,
                            ["--runs", "1000", "--max-batch", "1000", "--goal-s", "120",
                             "--compile-cache", DEVICE_COMPILE_CACHE, "--strategy", "vmap"],
                            timeout_device=240,
                            doc="end-to-end evaluation, every run sensed at every tick (issue 7)"),
    # where a sensing tick goes at the evaluation's batch (lidar, detector parts, perception, metrics)
    "sense_split": Plan("profile_sense", None, None, ["--batch", "1000", "--repeats", "5"],
                        timeout_device=180, doc="split of the batched sensing tick (issue 7)"),
}


# On the accelerator the unmet issue-7/9 goals come first (the end-to-end evaluation cold and with a warm
# compilation cache, both with the default "chunks" sensing on accelerators, then with "vmap" for comparison;
# the planner; the sensing split; the QP), the lidar goal
# (met in sessions 1-3) after them, so that a time budget that runs out cuts the secondary figures.
DEVICE_ORDER = ("evaluation", "evaluation_warm", "evaluation_vmap", "planner", "sense_split", "admm_qp", "lidar",
                "detector", "tuning", "collision")


def default_extra_args(mode: str) -> dict:
    """Arguments that depend on the checkout: without shipped detector weights (croa_jax/weights/ not
    trained yet) the detector benchmark times random weights and the evaluation uses oracle perception
    (its entries then say ``oracle`` and no detector-perception goal is judged on them)."""
    weights = ROOT / "croa_jax" / "weights" / "second_small.msgpack"
    if weights.exists():
        return {}
    return {"detector": ["--random-weights"], "evaluation": ["--perception", "oracle"]}


# --quick (< 10 min on the 2-core CPU): the evaluation's wall-time goal first, so that it always gets its full
# limit; then the other issue-9 CPU goals; the secondary figures last, cut by the budget if time runs out.
QUICK_ORDER = ("evaluation", "planner", "admm_qp", "lidar", "detector", "collision", "tuning")
QUICK_BUDGET_S = 570.0


def ordered_plans(mode: str) -> list:
    """(key, Plan) pairs in the order the runner calls them in ``mode``."""
    order = {"device": DEVICE_ORDER, "quick": QUICK_ORDER}.get(mode)
    if order:
        keys = [k for k in order if k in PLANS] + [k for k in PLANS if k not in order]
        return [(k, PLANS[k]) for k in keys]
    return list(PLANS.items())


# --------------------------------------------------------------------------- issue-9 goal checklist
@dataclass(frozen=True)
class Goal:
    """One goal of issue 9, checked against the best matching entry of a machine kind.

    ``pattern`` is a regular expression on entry names; the best value of the
    matching entries (max for ``>=``, min for ``<=``) is compared with
    ``threshold`` (in ``unit``; time entries are converted). ``card``: the GPU
    model the goal names (e.g. ``"H100"``): only entries whose machine names it
    count where there are any; otherwise the kind's other entries do, and the
    result says which card gave the figure.
    """

    key: str
    text: str
    kind: str  # "cpu" | "gpu" | "multi-gpu"
    pattern: str
    op: str  # ">=" | "<="
    threshold: float
    unit: str
    note: str = ""
    field: str = "value"  # or "ratio" (times better than the entry's reference)
    card: str = ""


ISSUE9_GOALS: tuple[Goal, ...] = (
    Goal("qp_cpu_vs_osqp", "ADMM QP: batched warm-started planner QPs/s ≥ OSQP sequential solve-only at matching "
         "accuracy (CPU)", "cpu", r"^admm_qp/planner_croa/batched_warm_matched_to_osqp", ">=", 1.0, "x",
         "ratio of our cheapest swept setting at least as accurate as OSQP at the planner's eps (real CROA QPs, "
         "error against Clarabel) to OSQP's sequential solve-only QPs/s; entries before session 7 compared at "
         "equal eps, not equal accuracy, and no longer count", field="ratio"),
    Goal("qp_cpu_vs_cvxpy", "ADMM QP: ≥ 20× the cvxpy + OSQP path (CPU)",
         "cpu", r"^admm_qp/planner_[^/]*/vs_cvxpy", ">=", 20.0, "x", field="ratio"),
    Goal("qp_gpu_rate", "ADMM QP: ≥ 1e5 planner QPs/s (H100)",
         "gpu", r"^admm_qp/planner_[^/]*/batched_(warm|cold)|^profile/qp_(?!inverse)", ">=", 1e5, "QPs/s",
         card="H100"),
    Goal("planner_cpu_latency", "CROA planner: ≤ 10 ms per step, single scenario (CPU)",
         "cpu", r"^planner_step_ms/croa$", "<=", 10.0, "ms"),
    Goal("planner_gpu_rate", "CROA planner: ≥ 1e5 scenario-steps/s batched (H100)",
         "gpu", r"^planner_throughput/croa/B=|^profile/planner_(?!inverse)", ">=", 1e5, "scenario-steps/s",
         card="H100"),
    Goal("planner_cpu_vs_cvxpy", "CROA planner: ≥ 20× faster than the cvxpy formulation (CPU)",
         "cpu", r"^planner_step_ms/croa$", ">=", 20.0, "x", field="ratio"),
    Goal("lidar_cpu_rate", "Lidar: ≥ 25 M rays/s per scene (CPU, default multilane scan, boxes backend)",
         "cpu", r"^lidar_multilane_rays_per_s/boxes$", ">=", 2.5e7, "rays/s"),
    Goal("lidar_gpu_rate", "Lidar: ≥ 1e10 rays/s summed over a batch of scenes (H100)",
         "gpu", r"^lidar_rays_per_s/boxes/", ">=", 1e10, "rays/s", card="H100"),
    Goal("eval_cpu_wall", "Evaluation: default README run (4 methods × 20 runs, detector) ≤ 5 min (CPU)",
         "cpu", r"^evaluate_wall_s \(4 methods x 20 runs, detector", "<=", 300.0, "s"),
    Goal("eval_gpu_wall", "Evaluation: 1,000 runs × 4 methods ≤ 2 min (H100)",
         "gpu", r"^evaluate_wall_s \(4 methods x 1000 runs, detector", "<=", 120.0, "s", card="H100"),
    Goal("multi_gpu_scaling", "Evaluation/tuning sharded: ≥ 1.8× on 2 GPUs",
         "multi-gpu", r"^evaluate_.*scaling_2gpu", ">=", 1.8, "x"),
)


def check_goal(goal: Goal, entries: list) -> dict:
    """Check one issue-9 goal against ``entries``.

    Returns ``{key, text, kind, status, value, unit, entry, machine, shortfall, other_card}`` with
    ``status`` one of ``"met"``, ``"missed"``, ``"not measured"``; ``other_card`` True where the goal
    names a card (``goal.card``) and no entry of that card matched, so another card's figure judged it.
    """
    cands = []
    for e in entries:
        if e.get("error") or e.get("value") is None or not isinstance(e.get("value"), (int, float)):
            continue
        if e.get("counts_for_goal") is False:  # e.g. a QP rate at a lower iteration cap than the planner's
            continue
        kind = common.machine_kind(str(e.get("machine", "")))
        if goal.kind == "multi-gpu":
            if kind != "gpu":
                continue
        elif kind != goal.kind:
            continue
        if re.search(goal.pattern, str(e.get("name", ""))):
            if goal.field != "value":
                if not isinstance(e.get(goal.field), (int, float)):
                    continue
                cands.append((float(e[goal.field]), e))
                continue
            v = float(e["value"])
            if e.get("unit") in common.TIME_UNITS and goal.unit in common.TIME_UNITS:
                v = v * common.TIME_UNITS[e["unit"]] / common.TIME_UNITS[goal.unit]
            cands.append((v, e))
    out = {"key": goal.key, "text": goal.text, "kind": goal.kind, "unit": goal.unit,
           "threshold": goal.threshold, "op": goal.op}
    on_card = [c for c in cands if goal.card and goal.card in str(c[1].get("machine", ""))]
    other_card = bool(goal.card) and bool(cands) and not on_card
    cands = on_card or cands
    out["other_card"] = other_card
    if not cands:
        return {**out, "status": "not measured", "value": None, "entry": None, "machine": None, "shortfall": None}
    best = max(cands, key=lambda c: c[0]) if goal.op == ">=" else min(cands, key=lambda c: c[0])
    v, e = best
    met = v >= goal.threshold if goal.op == ">=" else v <= goal.threshold
    sf = common.shortfall(v, f"{goal.op} {goal.threshold}")
    return {**out, "status": "met" if met else "missed", "value": v, "entry": e["name"],
            "machine": e.get("machine"), "shortfall": sf}


def goals_table(entries: list, note_unmeasured: dict | None = None) -> str:
    """Markdown checklist of :data:`ISSUE9_GOALS` against ``entries``."""
    note_unmeasured = note_unmeasured or {}
    lines = ["| goal | status | best value | entry | machine |", "| --- | --- | ---: | --- | --- |"]
    for g in ISSUE9_GOALS:
        r = check_goal(g, entries)
        lower = any(e.get("lower_bound") for e in entries if e.get("name") == r["entry"])
        if r["status"] == "missed" and r["shortfall"] is not None:
            status = f"**missed** ({'≥ ' if lower else ''}{r['shortfall']:.2f}× off" + (
                ", lower bound: cut off at the runner's limit)" if lower else ")")
        elif r["status"] == "not measured":
            status = "not measured" + (f": {note_unmeasured[g.key]}" if g.key in note_unmeasured else "")
        else:
            status = r["status"]
        if r["other_card"]:
            status += f" (no {g.card} figure: judged on another card)"
        val = "" if r["value"] is None else f"{common.fmt_value(r['value'])} {g.unit}"
        lines.append(f"| {g.text} | {status} | {val} | {r['entry'] or ''} | {r['machine'] or ''} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- running modules
def _child_env(device: bool) -> dict:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("PYTHONHASHSEED", "0")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    if not device:
        env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def run_module(plan: Plan, mode: str, machine: str, log_dir: Path | None = None, timeout: float | None = None,
               extra_args: list | None = None, log_suffix: str = "") -> tuple[list, dict]:
    """Run one module in a subprocess; (entries, meta). Never raises for a failing module."""
    name = plan.module
    argv = plan.argv(mode) or []
    if argv and isinstance(argv[0], (list, tuple)):  # a sweep: one run per argument list, names tagged B=
        entries, metas = [], []
        t0 = time.perf_counter()
        for i, a in enumerate(argv):
            left = (timeout if timeout is not None else plan.timeout(mode)) - (time.perf_counter() - t0)
            if left < 10:
                entries.append(common.error_entry(f"{name}: sweep {a} not run", "module time limit spent", machine,
                                                  module=name))
                continue
            sub = dataclasses.replace(plan, quick=list(a), full=list(a), device=list(a))
            e, m = run_module(sub, mode, machine, log_dir, timeout=left, extra_args=extra_args, log_suffix=f".{i}")
            for x in e:
                b = x.get("batch")
                if b is not None and "B=" not in x["name"]:
                    x["name"] = f"{x['name']}/B={b}"
            entries += e
            metas.append(m)
        status = "ok" if all(m["status"] == "ok" for m in metas) else "error"
        return entries, {"module": name, "sweep": metas, "status": status, "wall_s": time.perf_counter() - t0}
    argv = list(argv) + list(extra_args or [])
    timeout = plan.timeout(mode) if timeout is None else timeout
    meta = {"module": name, "argv": argv, "timeout_s": timeout}
    path = BENCH_DIR / f"{name}.py"
    if not path.exists():
        meta.update(status="missing", wall_s=0.0)
        return [common.error_entry(f"{name}: not run", f"benchmarks/{name}.py does not exist (not written yet)",
                                   machine, module=name)], meta
    cmd = [sys.executable, "-m", f"benchmarks.{name}", *argv]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_child_env(mode == "device"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    timed_out = False
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # this child's own process group only
        except ProcessLookupError:
            pass
        out, err = proc.communicate()
    wall = time.perf_counter() - t0
    meta.update(wall_s=wall, returncode=proc.returncode, timed_out=timed_out)
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        (log_dir / f"{name}.{mode}{log_suffix}.log").write_text(f"$ {' '.join(cmd)}\n--- stdout\n{out}\n--- stderr\n{err}\n")
    raw, infos = common.parse_lines(out or "")
    entries = []
    for r in raw:
        try:
            entries.append(common.normalize_entry(r, machine, module=name))
        except ValueError:
            continue
    if infos:
        meta["info"] = infos
    if timed_out or proc.returncode != 0:
        tail = (err or "").strip().splitlines()
        reason = (f"timed out after {timeout:.0f} s" if timed_out else f"exit code {proc.returncode}")
        last = next((line for line in reversed(tail) if line.strip()), "")
        entries.append(common.error_entry(f"{name}: failed", f"{reason}: {last[-300:]}", machine, module=name,
                                          wall_s=wall, partial_entries=len(raw)))
        cut = plan.timeout_entry.get(mode)
        if cut and "--perception" in argv[:-1]:
            cut = (cut[0].replace("detector", argv[argv.index("--perception") + 1]), cut[1])
        if timed_out and cut and not any(e["name"] == cut[0] for e in entries):
            entries.append(common.normalize_entry(
                {"name": cut[0], "value": wall, "unit": "s", "reference": "lower bound: cut off at the runner's limit",
                 "goal": cut[1], "met": False, "lower_bound": True}, machine, module=name))
        meta["status"] = "timeout" if timed_out else "error"
        meta["stderr_tail"] = "\n".join(tail[-30:])
    else:
        meta["status"] = "ok"
    return entries, meta


def profile_command(spec: str, out_dir) -> list:
    """argv of :mod:`benchmarks.profile_stage` for ``spec`` = ``stage[:B[:solver[:notrace]]]``."""
    parts = spec.split(":")
    if parts[0] not in ("planner", "qp", "evaluation") or len(parts) > 4:
        raise ValueError(f"bad --profile spec {spec!r}; use stage[:B[:solver[:notrace]]], stage planner|qp|evaluation")
    cmd = [sys.executable, "-m", "benchmarks.profile_stage", "--stage", parts[0], "--out", str(out_dir)]
    if len(parts) > 1 and parts[1]:
        cmd += ["--batch", str(int(parts[1]))]
    if len(parts) > 2 and parts[2]:
        cmd += ["--linear-solver", parts[2]]
    if len(parts) > 3 and parts[3] == "notrace":
        cmd += ["--no-trace"]
    return cmd


def run_profile(spec: str, out_dir, machine: str, device: bool, timeout: float = 300.0) -> tuple[list, dict]:
    """Run one profile spec in a subprocess; (entries, meta). Never raises for a failing profile."""
    cmd = profile_command(spec, out_dir)
    print(f"[bench] profiling: {' '.join(cmd[2:])}", flush=True)
    t0 = time.perf_counter()
    try:
        res = subprocess.run(cmd, cwd=ROOT, env=_child_env(device), capture_output=True, text=True,
                             timeout=timeout)
    except subprocess.TimeoutExpired:
        return ([common.error_entry(f"profile {spec}: failed", f"timed out after {timeout:.0f} s", machine)],
                {"module": "profile_stage", "spec": spec, "status": "timeout"})
    print("\n".join(x for x in res.stdout.splitlines() if x.startswith("[profile]"))[-4000:], flush=True)
    pe, _ = common.parse_lines(res.stdout)
    entries = [common.normalize_entry(e, machine, module="profile_stage") for e in pe]
    meta = {"module": "profile_stage", "spec": spec, "returncode": res.returncode,
            "status": "ok" if res.returncode == 0 else "error", "wall_s": time.perf_counter() - t0}
    if res.returncode != 0:
        last = (res.stderr.strip().splitlines() or [""])[-1]
        entries.append(common.error_entry(f"profile {spec}: failed", f"exit {res.returncode}: {last[-300:]}",
                                          machine))
        meta["stderr_tail"] = "\n".join(res.stderr.strip().splitlines()[-30:])
    return entries, meta


def load_average() -> list | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def detect_machine(device: bool) -> str:
    """The machine label, computed in a child process so this one never holds the accelerator."""
    code = "from benchmarks.common import machine_label; print(machine_label())"
    env = _child_env(device)
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    try:
        res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                             timeout=120)
        label = res.stdout.strip().splitlines()[-1] if res.stdout.strip() else ""
    except (subprocess.TimeoutExpired, OSError):
        label = ""
    if not label:
        label = f"CPU: {common.cpu_model()}, {common.cpu_cores()} cores"
    return label


def run_all(mode: str, only: list | None, machine: str, log_dir: Path | None, budget_s: float | None = None,
            extra: dict | None = None, progress=print, profiles: list | None = None, profile_out=None,
            profile_after: str = "planner") -> tuple[list, list]:
    """Run the selected modules in order, the ``profiles`` specs right after ``profile_after``.

    With ``budget_s``, nothing starts once the budget is spent (an entry says so) and each
    step's limit is cut to what is left. Returns (entries, per-step meta).
    """
    entries, metas = [], []
    t_start = time.perf_counter()
    steps = []
    for key, plan in ordered_plans(mode):
        if (not only or key in only or plan.module in only) and plan.argv(mode) is not None:
            steps.append(("module", key, plan))
        if key == profile_after:
            steps += [("profile", spec, None) for spec in (profiles or [])]
    if profiles and not any(s[0] == "profile" for s in steps):
        steps += [("profile", spec, None) for spec in profiles]

    for kind, key, plan in steps:
        label = plan.module if plan is not None else f"profile {key}"
        timeout = plan.timeout(mode) if plan is not None else 300.0
        if budget_s is not None:
            left = budget_s - (time.perf_counter() - t_start)
            if left < 15:
                entries.append(common.error_entry(f"{label}: not run", "runner time budget spent", machine,
                                                  module=label))
                metas.append({"module": label, "status": "skipped (budget)"})
                continue
            timeout = min(timeout, left)
        progress(f"[bench] {label} ({mode}, limit {timeout:.0f} s) ...")
        if kind == "module":
            e, m = run_module(plan, mode, machine, log_dir, timeout=timeout, extra_args=(extra or {}).get(key))
        else:
            e, m = run_profile(key, profile_out or ".", machine, mode == "device", timeout=timeout)
        progress(f"[bench] {label}: {m['status']} in {m.get('wall_s', 0):.1f} s, {len(e)} entries")
        entries += e
        metas.append(m)
    return entries, metas


# --------------------------------------------------------------------------- outputs
def write_results(entries: list, out: Path, meta: dict) -> list:
    """Write the JSON list, the Markdown table and the meta file; returns the paths written."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(entries, indent=1, default=str) + "\n")
    md = out.with_suffix(".md")
    md.write_text(f"# Benchmark results ({meta.get('mode')})\n\nMachine: {meta.get('machine')}  \n"
                  f"Load average at start / end: {meta.get('load_start')} / {meta.get('load_end')}  \n"
                  f"Started {meta.get('started_utc')}, wall {meta.get('wall_s', 0):.0f} s\n\n"
                  "## Issue 9 goals\n\n" + goals_table(entries) + "\n## All entries\n\n"
                  + common.markdown_table(entries))
    mpath = out.with_suffix(".meta.json")
    mpath.write_text(json.dumps(meta, indent=1, default=str) + "\n")
    return [out, md, mpath]


def load_entries(paths) -> list:
    """Entries from saved result files (JSON lists); missing files are skipped."""
    entries = []
    for p in paths:
        p = Path(p)
        if p.exists():
            data = json.loads(p.read_text())
            entries += [e for e in data if isinstance(e, dict) and "name" in e]
    return entries


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    return run(args)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The runner's options (shared with ``croa-jax bench``)."""
    p.add_argument("--quick", action="store_true", help="the < 10 min CPU run that still measures every CPU goal")
    p.add_argument("--device", action="store_true", help="the accelerator sweep (batch sizes 1 … 4,096)")
    p.add_argument("--out", type=Path, default=None,
                   help="JSON list of entries (default benchmarks/results_<cpu|gpu>[_quick].json)")
    p.add_argument("--only", default="", help="comma-separated modules (admm_qp,lidar,... or bench_lidar)")
    p.add_argument("--plots", type=Path, default=BENCH_DIR / "plots", help="folder for the scaling-curve PNGs")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--logs", type=Path, default=None, help="folder for each module's stdout/stderr")
    p.add_argument("--budget-s", type=float, default=None,
                   help=f"stop starting modules after this many seconds (default {QUICK_BUDGET_S:.0f} with --quick)")
    p.add_argument("--profile", default="", metavar="SPEC[,SPEC]",
                   help="after the modules, profile stages with jax.profiler; SPEC = stage[:B[:solver[:notrace]]] "
                        "(stage planner|evaluation, solver cholesky|inverse); output to --profile-out")
    p.add_argument("--profile-out", type=Path, default=None, help="folder for --profile (default: beside --out)")
    p.add_argument("--list", action="store_true", help="print the modules and their arguments, run nothing")
    p.add_argument("--report", nargs="*", default=None, metavar="RESULTS.json",
                   help="run nothing: rebuild benchmarks/REPORT.md and the plots from these result files")
    p.add_argument("--notes", type=Path, default=BENCH_DIR / "report_notes.md",
                   help="hand-written notes included in REPORT.md by --report")


def run(args) -> int:
    mode = "device" if args.device else ("quick" if args.quick else "full")
    only = [s.strip() for s in args.only.split(",") if s.strip()] or None
    if only:
        known = set(PLANS) | {pl.module for pl in PLANS.values()}
        bad = [o for o in only if o not in known]
        if bad:
            raise ValueError(f"unknown benchmark module(s) {bad}; known: {sorted(PLANS)}")
    for spec in [x for x in args.profile.split(",") if x.strip()]:
        profile_command(spec.strip(), ".")  # a bad spec is an error before anything runs
    if args.list:
        for key, plan in ordered_plans(mode):
            print(f"{key:12s} {plan.module:18s} {mode}: {plan.argv(mode)} (limit {plan.timeout(mode):.0f} s)"
                  f"  {plan.doc}")
        return 0
    if args.report is not None:
        from benchmarks import report

        files = args.report or [BENCH_DIR / "results_cpu.json", BENCH_DIR / "results_gpu.json"]
        path = report.write_report(files, BENCH_DIR / "REPORT.md", args.notes, None if args.no_plots else args.plots)
        print(f"[bench] wrote {path}")
        return 0
    kind = "gpu" if args.device else "cpu"
    out = args.out or BENCH_DIR / f"results_{kind}{'_quick' if args.quick else ''}.json"
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    load_start = load_average()
    machine = detect_machine(args.device)
    print(f"[bench] machine: {machine}; load average {load_start}", flush=True)
    profiles = [x.strip() for x in args.profile.split(",") if x.strip()]
    budget = args.budget_s if args.budget_s is not None else (QUICK_BUDGET_S if mode == "quick" else None)
    entries, metas = run_all(mode, only, machine, args.logs, budget,
                             extra=default_extra_args(mode), progress=lambda s: print(s, flush=True),
                             profiles=profiles, profile_out=args.profile_out or out.parent)
    meta = {"mode": mode, "machine": machine, "started_utc": started, "load_start": load_start,
            "load_end": load_average(), "wall_s": time.perf_counter() - t0, "only": only, "modules": metas,
            "python": sys.version.split()[0], "argv": sys.argv[1:]}
    paths = write_results(entries, out, meta)
    if not args.no_plots:
        try:
            from benchmarks import plotting

            paths += plotting.write_plots(entries, args.plots)
        except Exception as err:  # noqa: BLE001 - plots are a convenience, never fail the run
            print(f"[bench] plots failed: {err}", flush=True)
    print(common.markdown_table(entries), flush=True)
    print(goals_table(entries), flush=True)
    print(f"[bench] wrote {', '.join(str(x) for x in paths)} in {meta['wall_s']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
