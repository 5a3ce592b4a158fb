"""How much the 20-run Table 1 moves under perturbations far below any physical scale.

The closed loop (lidar → detector → tracker → planner → kinematics) amplifies differences at the
level of float rounding: two CPUs whose XLA code rounds differently, or an initial ego pose shifted
by 10 µm, give different trajectories after a few seconds and so different Table 1 figures. This
script reruns ``croa-jax evaluate`` (same scenarios, seed and weights) with tiny ``--start-offset``
shifts of the ego start and reports, per method and Table 1 figure, the spread of the draws and, per
baseline, in how many draws CROA is ahead and in how many the paired CI excludes 0.

Usage::

    python benchmarks/table1_sensitivity.py --out results_sensitivity [--runs 20] [--methods croa,ompc,rda,pf]
        [--offsets "0,0,0;1e-5,0,0;..."] [--compile-cache DIR] [-- EXTRA EVALUATE ARGS]

Each draw is one ``croa-jax evaluate`` subprocess writing ``OUT/draw_<k>/results.json``; a draw whose
results.json exists is reused, so an interrupted study resumes. All draws share a persistent
compilation cache (``--compile-cache``, default ``OUT/xla_cache``), so only the first compiles.
Writes ``OUT/sensitivity.json`` and prints a Markdown table.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

# the default shifts (dx m, dy m, dθ rad): none, then 10 µm along and across the road and 1 µrad of heading
DEFAULT_OFFSETS = "0,0,0;1e-5,0,0;-1e-5,0,0;0,1e-5,0;0,-1e-5,0;0,0,1e-6;0,0,-1e-6;1e-3,0,0"
FIGURES = ("detectable_frames", "occlusion_ratio", "ap_r40_moderate", "ap_r40_hard", "stuck_runs", "collisions")


def parse_offsets(text: str) -> list[tuple[float, float, float]]:
    """``"dx,dy,dθ;dx,dy,dθ;..."`` → list of float triples, each read as ``--start-offset`` reads it
    (:func:`croa_jax.evaluation.parse_start_offset`; ``ValueError`` on a malformed item)."""
    from croa_jax.evaluation import parse_start_offset

    out = [parse_start_offset(item) for item in filter(None, (t.strip() for t in text.split(";")))]
    if not out:
        raise ValueError("--offsets gave no offset")
    return out


def _stats(values: list) -> dict:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"values": values, "min": None, "median": None, "max": None}
    return {"values": values, "min": min(vals), "median": statistics.median(vals), "max": max(vals)}


def aggregate(draws: list[dict], reference: str = "croa") -> dict:
    """Spread of the Table 1 figures over ``draws`` (``results.json`` payloads of the same command).

    Returns:
        ``{"draws": n, "methods": {m: {figure: {"values", "min", "median", "max"}}},
        "orderings": {baseline: {"occlusion_lower": k, "frames_higher": k, "occlusion_ci_excludes_zero": k,
        "frames_ci_excludes_zero": k}}}``: ``k`` counts the draws where ``reference`` has the lower
        occlusion ratio (more detectable frames) than the baseline, and where the paired 95 % CI of
        the difference excludes 0. Methods missing from a draw count as None.
    """
    if not draws:
        raise ValueError("no draws to aggregate")
    methods = list(dict.fromkeys(m for d in draws for m in d["methods"]))
    table = {m: {f: _stats([d["methods"].get(m, {}).get(f) for d in draws]) for f in FIGURES} for m in methods}
    orderings = {}
    for m in methods:
        if m == reference:
            continue
        cmp_key = f"{m}_minus_{reference}"
        rec = {"occlusion_lower": 0, "frames_higher": 0, "occlusion_ci_excludes_zero": 0,
               "frames_ci_excludes_zero": 0}
        for d in draws:
            a, b = d["methods"].get(reference), d["methods"].get(m)
            if a is None or b is None:
                continue
            rec["occlusion_lower"] += int(a["occlusion_ratio"] < b["occlusion_ratio"])
            rec["frames_higher"] += int(a["detectable_frames"] > b["detectable_frames"])
            comp = d.get("comparisons", {}).get(cmp_key, {})
            rec["occlusion_ci_excludes_zero"] += int(bool(comp.get("occlusion_ratio", {}).get("excludes_zero")))
            rec["frames_ci_excludes_zero"] += int(bool(comp.get("detectable_frames", {}).get("excludes_zero")))
        orderings[m] = rec
    return {"draws": len(draws), "methods": table, "orderings": orderings}


def markdown(agg: dict, offsets: list) -> str:
    """The aggregate as a Markdown table: ``median [min, max]`` per method and figure."""
    def fmt(f, v):
        if v is None:
            return "—"
        return f"{100 * v:.1f} %" if f == "occlusion_ratio" else (f"{v:.1f} %" if f.startswith("ap_") else f"{v:g}")

    lines = [f"{agg['draws']} draws, start offsets (dx m, dy m, dθ rad): "
             + "; ".join(",".join(f"{v:g}" for v in o) for o in offsets), "",
             "| method | " + " | ".join(FIGURES) + " |", "| --- |" + " --- |" * len(FIGURES)]
    for m, figs in agg["methods"].items():
        cells = [f"{fmt(f, s['median'])} [{fmt(f, s['min'])}, {fmt(f, s['max'])}]" for f, s in figs.items()]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines.append("")
    for m, rec in agg["orderings"].items():
        lines.append(f"- CROA vs {m}: lower occlusion in {rec['occlusion_lower']}/{agg['draws']} draws "
                     f"(paired CI excludes 0 in {rec['occlusion_ci_excludes_zero']}), more detectable frames "
                     f"in {rec['frames_higher']}/{agg['draws']} (CI excludes 0 in {rec['frames_ci_excludes_zero']})")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="study folder (one draw_<k>/ per offset)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", default="croa,ompc,rda,pf")
    ap.add_argument("--offsets", default=DEFAULT_OFFSETS, help=f"';'-separated dx,dy,dθ (default {DEFAULT_OFFSETS})")
    ap.add_argument("--compile-cache", default=None, help="persistent XLA cache (default OUT/xla_cache)")
    ap.add_argument("extra", nargs="*", help="further croa-jax evaluate arguments (after --)")
    args = ap.parse_args(argv)
    if args.runs <= 0:
        raise SystemExit("--runs must be positive")
    offsets = parse_offsets(args.offsets)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = args.compile_cache or str(out / "xla_cache")
    draws = []
    for k, off in enumerate(offsets):
        d = out / f"draw_{k}"
        res = d / "results.json"
        if not res.exists():
            cmd = [sys.executable, "-m", "croa_jax.cli", "evaluate", "--runs", str(args.runs), "--seed",
                   str(args.seed), "--methods", args.methods, "--out", str(d), "--no-plots", "--no-progress",
                   "--compile-cache", cache, "--start-offset=" + ",".join(repr(v) for v in off), *args.extra]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
                raise SystemExit(f"draw {k} (offset {off}) failed with exit code {proc.returncode}")
            print(f"draw {k + 1}/{len(offsets)} offset {off}: {time.perf_counter() - t0:.0f} s", flush=True)
        payload = json.loads(res.read_text())
        if tuple(payload["config"].get("start_offset", (0.0, 0.0, 0.0))) != tuple(off):
            raise SystemExit(f"{res} was written with another start offset; remove it or use another --out")
        if (payload.get("runs"), payload.get("seed")) != (args.runs, args.seed):
            raise SystemExit(f"{res} has runs / seed {payload.get('runs')} / {payload.get('seed')}, not "
                             f"{args.runs} / {args.seed}; remove it or use another --out")
        draws.append(payload)
    agg = aggregate(draws)
    agg.update(offsets=offsets, runs=args.runs, seed=args.seed, methods_arg=args.methods,
               machine=draws[0].get("machine"))
    (out / "sensitivity.json").write_text(json.dumps(agg, indent=1))
    print(markdown(agg, offsets))
    return 0


if __name__ == "__main__":
    sys.exit(main())
