"""Paired comparison of two ``croa-jax evaluate`` runs over the same scenarios and seed.

Usage::

    python benchmarks/paired_runs.py BASE.per_run.csv OTHER.per_run.csv [--resamples 2000]
    python benchmarks/paired_runs.py BASE_SEED0 OTHER_SEED0 BASE_SEED1 OTHER_SEED1 ...  # pooled too

Inputs are the per-run summaries of :mod:`benchmarks.per_run_summary` (or of a ``frames.csv``
directly: a file named ``frames.csv`` is summarised first). For every method present in both, prints
one JSON line: the per-run mean occlusion (occluded / recorded frames) of each, the mean paired
difference OTHER − BASE with its 95 % percentile-bootstrap CI over runs
(:func:`croa_jax.rollout.bootstrap_ci`, key 0), the detectable frames of each and the number of runs
whose occlusion is identical. Several BASE OTHER pairs (e.g. the same comparison on other seeds, whose
run numbers repeat) give one line per pair (``"pair": i``) and then one line per method over all their
runs together (``"pair": "pooled"``).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from per_run_summary import summarise  # noqa: E402

from croa_jax.rollout import bootstrap_ci  # noqa: E402


def load(path: str) -> dict[tuple[str, int], dict[str, int]]:
    """(method, run) → counts of a per-run summary (a ``frames.csv`` is summarised on the fly)."""
    p = Path(path)
    if p.name == "frames.csv":
        tmp = p.with_name("per_run.tmp.csv")
        summarise(str(p), str(tmp))
        p = tmp
    with open(p, newline="") as fh:
        return {(r["method"], int(r["run"])): {k: int(v) for k, v in r.items() if k not in ("method", "run")}
                for r in csv.DictReader(fh)}


def compare(base: dict, other: dict, resamples: int = 2000) -> list[dict]:
    """One record per method present in both summaries (runs present in both)."""
    out = []
    for method in sorted({m for m, _ in base} & {m for m, _ in other}):
        runs = sorted(r for m, r in base if m == method and (m, r) in other)
        if not runs:
            continue
        occ = {name: np.array([d[(method, r)]["occluded"] / max(d[(method, r)]["frames"], 1) for r in runs])
               for name, d in (("base", base), ("other", other))}
        lo, hi = bootstrap_ci(jax.random.PRNGKey(0), occ["other"], num=resamples, paired_with=occ["base"])
        out.append({
            "method": method, "runs": len(runs),
            "occlusion_base": float(occ["base"].mean()), "occlusion_other": float(occ["other"].mean()),
            "difference": float((occ["other"] - occ["base"]).mean()), "ci95": [lo, hi],
            "detectable_base": sum(base[(method, r)]["detectable"] for r in runs),
            "detectable_other": sum(other[(method, r)]["detectable"] for r in runs),
            "identical_runs": int(np.sum(occ["other"] == occ["base"])),
        })
    return out


def pool(pairs: list) -> tuple[dict, dict]:
    """``(base, other)`` of several ``(base, other)`` summaries, pair i's runs renumbered ``(i, run)``."""
    base, other = {}, {}
    for i, (b, o) in enumerate(pairs):
        base.update({(m, (i, r)): v for (m, r), v in b.items()})
        other.update({(m, (i, r)): v for (m, r), v in o.items()})
    return base, other


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", metavar="BASE OTHER", help="per-run summaries (or frames.csv), in pairs")
    ap.add_argument("--resamples", type=int, default=2000)
    args = ap.parse_args(argv)
    if len(args.files) % 2:
        ap.error(f"files come in BASE OTHER pairs, got {len(args.files)}")
    pairs = [(load(b), load(o)) for b, o in zip(args.files[::2], args.files[1::2])]
    if len(pairs) == 1:
        for rec in compare(*pairs[0], args.resamples):
            print(json.dumps(rec))
        return 0
    for i, pair in enumerate(pairs):
        for rec in compare(*pair, args.resamples):
            print(json.dumps({"pair": i, **rec}))
    for rec in compare(*pool(pairs), args.resamples):
        print(json.dumps({"pair": "pooled", **rec}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
