"""Profile one hot stage with ``jax.profiler`` and summarise it (issue 9: "profile the slowest stage").

Run: ``python -m benchmarks.profile_stage --stage planner|qp|croa_rate|evaluation [--batch B] [--out DIR]``.

For the chosen stage it (1) compiles outside the trace and records the
compile time, the executable's XLA cost analysis and its optimised HLO (the
XLA dump: ``<stage>.hlo.txt``, with a count of ``while`` loops, host
callbacks/transfers and float64 ops); (2) times a few blocked calls; (3) traces
``--steps`` calls with ``jax.profiler.trace(create_perfetto_trace=True)`` and
summarises the Perfetto trace: the busy time of the device (GPU) timeline vs
wall time (idle gaps = launch / host round-trip overhead), and the top
kernels / ops by total duration. Writes ``profile_<stage>.json`` (summary) and
``profile_<stage>.tar.gz`` (raw trace + HLO; with ``--no-trace`` the HLO alone as
``<stage>.hlo.txt.gz``) into ``--out``, and prints one
benchmark entry line per headline figure.

Stages:

* ``planner``: one CROA MPC step (``get_planner("croa").step``) vmapped over B
  jittered multilane scenarios with oracle observations — the QP-heavy stage
  inside every closed loop.
* ``qp``: the first CROA QP of B jittered multilane scenarios, solved cold by
  :func:`croa_jax.admm_qp.solve_qp` (planner settings), ``jit(vmap)``.
* ``croa_rate``: B real CROA QPs (jittered multilane scenarios after six closed-loop
  steps, each with the planner's warm start), solved by
  :func:`croa_jax.admm_qp.solve_qp_batch` with the planner's settings — the QPs of
  ``bench_admm_qp.py --croa-rate``, the H100 goal's figure.
* ``evaluation``: the closed loop of one method (lidar + detector + tracker +
  planner) for B runs and a short time limit, through
  :func:`croa_jax.evaluation.evaluate` (compiled by a warm-up call first).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tarfile
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks import common


def hlo_stats(text: str) -> dict:
    """Counts in optimised HLO text: while loops, custom calls, host transfers, float64 ops, fusions."""
    return {
        "while_loops": len(re.findall(r"\bwhile\(", text)),
        "conditionals": len(re.findall(r"\bconditional\(", text)),
        "custom_calls": len(re.findall(r"custom-call\(", text)),
        "host_callbacks": len(re.findall(r"xla_python_(?:cpu|gpu)_callback|host_callback|send\(|recv\(", text)),
        "f64_ops": len(re.findall(r"= f64\[", text)),
        "fusions": len(re.findall(r"\bfusion\(", text)),
        "lines": text.count("\n"),
    }


def summarize_trace(trace_dir: str, top: int = 25) -> dict:
    """Busy time per timeline and top ops of the Perfetto trace under ``trace_dir``."""
    files = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not files:
        files = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)
    if not files:
        return {"error": "no perfetto/trace json found", "files": glob.glob(os.path.join(trace_dir, "**"),
                                                                              recursive=True)[:20]}
    with gzip.open(files[0], "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    pname = {}
    for ev in events:
        if ev.get("ph") == "M" and ev.get("name") == "process_name":
            pname[ev.get("pid")] = str(ev.get("args", {}).get("name", ""))
    per_proc = collections.defaultdict(list)
    for ev in events:
        if ev.get("ph") == "X" and "dur" in ev:
            per_proc[pname.get(ev.get("pid"), str(ev.get("pid")))].append(ev)
    out = {"file": os.path.relpath(files[0], trace_dir), "timelines": {}}
    for proc, evs in per_proc.items():
        ts0 = min(e["ts"] for e in evs)
        ts1 = max(e["ts"] + e["dur"] for e in evs)
        # busy = union of intervals (µs)
        iv = sorted((e["ts"], e["ts"] + e["dur"]) for e in evs)
        busy, cur_s, cur_e = 0.0, None, None
        for s, e in iv:
            if cur_e is None or s > cur_e:
                if cur_e is not None:
                    busy += cur_e - cur_s
                cur_s, cur_e = s, e
            else:
                cur_e = max(cur_e, e)
        if cur_e is not None:
            busy += cur_e - cur_s
        by_name = collections.defaultdict(lambda: [0.0, 0])
        for e in evs:
            key = e.get("name", "?")
            by_name[key][0] += e["dur"]
            by_name[key][1] += 1
        tops = sorted(by_name.items(), key=lambda kv: -kv[1][0])[:top]
        out["timelines"][proc] = {
            "events": len(evs), "span_ms": (ts1 - ts0) / 1e3, "busy_ms": busy / 1e3,
            "busy_fraction": busy / max(ts1 - ts0, 1e-9),
            "top": [{"name": k[:160], "total_ms": v[0] / 1e3, "count": v[1]} for k, v in tops],
        }
    return out


def _stage_admm(settings, linear_solver: str | None, sparse_rows: int, admm: str):
    """The planner's ADMM settings with a stage's options (on every backend: ``evaluation.override_admm_settings``)."""
    from croa_jax.evaluation import override_admm_settings

    parts = [f"linear_solver={linear_solver}"] if linear_solver else []
    parts += [f"sparse_row_nnz={sparse_rows}"] if sparse_rows else []
    return override_admm_settings(settings, ",".join(parts + ([admm] if admm else [])))


def _planner_stage(batch: int, linear_solver: str | None = None, sparse_rows: int = 0, admm: str = ""):
    import dataclasses

    from croa_jax import planner as P
    from croa_jax import scenarios

    sc = scenarios.get_scenario("multilane")(jax.random.PRNGKey(0), batch)
    pl = P.get_planner("croa")
    cfg = P.PlannerConfig()
    cfg = dataclasses.replace(cfg, admm=_stage_admm(cfg.admm, linear_solver, sparse_rows, admm))
    keys = jax.random.split(jax.random.PRNGKey(1), batch)
    state = jax.jit(jax.vmap(lambda s, k: pl.init(s, cfg, key=k)))(sc, keys)
    obs = jax.vmap(P.oracle_observation)(sc, sc.ego)
    fn = jax.jit(jax.vmap(pl.step))
    return fn, (state, obs), batch, "scenario-steps/s"


def _qp_stage(batch: int, linear_solver: str | None = None, sparse_rows: int = 0, admm: str = ""):
    """B planner-sized QPs (the first CROA QP of B jittered multilane scenarios), solved cold, batched."""
    import dataclasses

    from croa_jax import admm_qp
    from croa_jax import planner as P
    from croa_jax import scenarios

    sc = scenarios.get_scenario("multilane")(jax.random.PRNGKey(0), batch)
    pl = P.get_planner("croa")
    cfg = P.PlannerConfig()
    # the planner's settings for the default backend (a column-compressed Âᵀ raised to the QP's bound)
    settings = P.qp_settings("croa", cfg.horizon, cfg.num_samples, sc.obstacles.yaw.shape[-1],
                             dataclasses.replace(cfg, admm=_stage_admm(cfg.admm, linear_solver, sparse_rows, admm)))
    keys = jax.random.split(jax.random.PRNGKey(1), batch)
    state = jax.jit(jax.vmap(lambda s, k: pl.init(s, cfg, key=k)))(sc, keys)
    obs = jax.vmap(P.oracle_observation)(sc, sc.ego)
    qp = jax.jit(jax.vmap(P.planning_qp))(state, obs)

    def one(P_, q, A, l, u):
        sol = admm_qp.solve_qp(P_, q, A, l, u, settings)
        return sol.x, sol.iterations, sol.status

    fn = jax.jit(jax.vmap(one))
    return fn, tuple(qp), batch, "QPs/s"


def _croa_rate_stage(batch: int, linear_solver: str | None = None, sparse_rows: int = 0, admm: str = ""):
    """The real, warm-started CROA QPs of ``bench_admm_qp.py --croa-rate``, batched as the planner batches them."""
    from benchmarks import bench_admm_qp as bq
    from croa_jax import mpc

    qp, init, ws, cfg, K = bq.croa_qps(batch)
    tail = mpc.num_tail_variables("croa", cfg.horizon, cfg.num_samples, 0, len(cfg.occlusion_steps))
    over = _stage_admm(cfg.admm, linear_solver, sparse_rows, admm)
    st = bq.croa_settings(cfg, K, over if over != cfg.admm else None)

    def one_batch(ini, *a):
        sol = bq.solve_qp_batch(*a, settings=st, init=ini, rho_row_scale=ws, num_tail=tail)
        return sol.x, sol.iterations, sol.status

    return jax.jit(one_batch), (init, *qp), batch, "QPs/s"


def _evaluation_stage(batch: int, time_limit: float):
    from croa_jax import evaluation as E

    cfg = E.EvaluationConfig(time_limit=time_limit, max_batch=batch)

    def call():
        return E.evaluate(jax.random.PRNGKey(0), ["croa"], batch, cfg, progress=False)

    return call, (), batch, "runs/s"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stage", choices=["planner", "qp", "croa_rate", "evaluation"], default="planner")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=3, help="traced calls")
    p.add_argument("--repeats", type=int, default=5, help="timed calls (median)")
    p.add_argument("--time-limit", type=float, default=3.0, help="evaluation stage: simulated seconds")
    p.add_argument("--out", default=os.environ.get("OUT", "profile_out"))
    p.add_argument("--linear-solver", default="", choices=["", "cholesky", "inverse"],
                   help="planner stage: override the ADMM linear solver (default: the planner's)")
    p.add_argument("--no-trace", action="store_true", help="time only (compile, cost analysis, median)")
    p.add_argument("--sparse-rows", type=int, default=0,
                   help="planner/qp/croa_rate stages: ADMMSettings.sparse_row_nnz (0: the planner's dense A products)")
    p.add_argument("--admm", default="", help="planner/qp/croa_rate stages: more ADMMSettings overrides, 'k=v,k2=v2'")
    p.add_argument("--top", type=int, default=25, help="kernels / ops listed per timeline")
    p.add_argument("--tag", default="", help="suffix of the output names / entry (default: none)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = (args.stage + (f"_{args.linear_solver}" if args.linear_solver else "")
           + (f"_sparse{args.sparse_rows}" if args.sparse_rows else "") + (f"_{args.tag}" if args.tag else "")
           + f"_B{args.batch}")
    machine = common.machine_label()
    summary = {"stage": args.stage, "batch": args.batch, "machine": machine, "tag": tag}
    hlo_path = out / f"{tag}.hlo.txt"
    if args.stage in ("planner", "qp", "croa_rate"):
        stage_fn = {"planner": _planner_stage, "qp": _qp_stage, "croa_rate": _croa_rate_stage}[args.stage]
        fn, fargs, units, unit = stage_fn(args.batch, args.linear_solver or None, args.sparse_rows, args.admm)
        qp_args = fargs[1:] if args.stage == "croa_rate" else fargs
        summary["qp_shape"] = None if args.stage == "planner" else {"n": int(qp_args[1].shape[-1]),
                                                                     "m": int(qp_args[3].shape[-1])}
        summary["linear_solver"] = args.linear_solver or "planner default"
        summary["sparse_row_nnz"] = args.sparse_rows
        summary["admm_overrides"] = args.admm
        t0 = time.perf_counter()
        compiled = fn.lower(*fargs).compile()
        summary["compile_s"] = time.perf_counter() - t0
        text = compiled.as_text()
        hlo_path.write_text(text)
        summary["hlo"] = hlo_stats(text)
        try:
            ca = compiled.cost_analysis()
            ca = ca[0] if isinstance(ca, (list, tuple)) else ca
            summary["cost_analysis"] = {k: float(v) for k, v in ca.items()
                                        if k in ("flops", "bytes accessed", "transcendentals")}
        except Exception as err:  # noqa: BLE001
            summary["cost_analysis"] = {"error": str(err)}
        call = lambda: compiled(*fargs)  # noqa: E731
        try:
            res = call()
            it, st = (res[2].qp_iterations, res[2].qp_status) if args.stage == "planner" else (res[1], res[2])
            it = np.asarray(it)
            summary["qp_iterations"] = {"mean": float(it.mean()), "max": int(it.max())}
            summary["qp_status_counts"] = {str(k): int(v) for k, v in
                                           zip(*np.unique(np.asarray(st), return_counts=True))}
        except Exception as err:  # noqa: BLE001 - diagnostics only
            summary["qp_iterations"] = {"error": str(err)}
    else:
        call, _, units, unit = _evaluation_stage(args.batch, args.time_limit)
        t0 = time.perf_counter()
        call()  # warm-up: compiles the method's runner (cached for the calls below)
        summary["compile_and_first_run_s"] = time.perf_counter() - t0
    t = common.time_call(call, repeats=args.repeats)
    summary["median_s"] = t.median_s
    summary["rate"] = units / t.median_s
    if not args.no_trace:
        tdir = out / f"trace_{tag}"
        with jax.profiler.trace(str(tdir), create_perfetto_trace=True):
            for _ in range(args.steps):
                common.block(call())
        summary["trace"] = summarize_trace(str(tdir), top=args.top)
        tpath = out / f"profile_{tag}.tar.gz"
        with tarfile.open(tpath, "w:gz") as tar:
            tar.add(tdir, arcname=f"trace_{tag}")
            if hlo_path.exists():
                tar.add(hlo_path, arcname=hlo_path.name)
        if tpath.stat().st_size > 15 * 2**20:  # the device tool returns files up to 16 MiB: HLO only
            with tarfile.open(tpath, "w:gz") as tar:
                if hlo_path.exists():
                    tar.add(hlo_path, arcname=hlo_path.name)
            summary["trace_archived"] = False
        import shutil

        shutil.rmtree(tdir, ignore_errors=True)  # keep the output folder to a few files
    if hlo_path.exists():
        if args.no_trace:  # no archive: keep the optimised HLO itself, compressed
            with gzip.open(out / f"{tag}.hlo.txt.gz", "wt") as f:
                f.write(hlo_path.read_text())
        hlo_path.unlink()
    (out / f"profile_{tag}.json").write_text(json.dumps(summary, indent=1, default=str))
    extra = {"median_s": t.median_s, "compile_s": summary.get("compile_s", summary.get("compile_and_first_run_s"))}
    for k in ("linear_solver", "qp_iterations", "qp_shape"):
        if k in summary:
            extra[k] = summary[k]
    common.emit(common.make_entry(f"profile/{tag}", summary["rate"], unit, machine=machine, **extra))
    for proc, tl in summary.get("trace", {}).get("timelines", {}).items():
        print(f"[profile] {proc}: span {tl['span_ms']:.1f} ms, busy {tl['busy_ms']:.1f} ms "
              f"({100 * tl['busy_fraction']:.0f} %), {tl['events']} events", flush=True)
        for row in tl["top"][:8]:
            print(f"[profile]    {row['total_ms']:9.2f} ms  x{row['count']:<5d} {row['name'][:100]}", flush=True)
    if "hlo" in summary:
        print(f"[profile] HLO: {summary['hlo']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
