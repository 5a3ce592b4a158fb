"""Per-run summary of a ``croa-jax evaluate`` frames.csv, for paired comparisons between two runs.

Usage: ``python benchmarks/per_run_summary.py OUT/frames.csv per_run.csv``. Writes one row per
(method, run) with the number of recorded frames and of detectable, occluded and collision-risk
frames (the columns of :data:`croa_jax.evaluation.CSV_COLUMNS`). Standard library only, so it runs on the
device machine without the package's dependencies.
"""
from __future__ import annotations

import csv
import sys
from collections import defaultdict

COUNTED = ("detectable", "occluded", "collision_risk")


def summarise(frames_csv: str, out_csv: str) -> int:
    """Write the per-run counts of ``frames_csv`` to ``out_csv``; returns the number of rows written."""
    counts: dict[tuple[str, int], list[int]] = defaultdict(lambda: [0] * (1 + len(COUNTED)))
    with open(frames_csv, newline="") as fh:
        for row in csv.DictReader(fh):
            c = counts[(row["method"], int(row["run"]))]
            c[0] += 1
            for i, k in enumerate(COUNTED, 1):
                c[i] += int(row[k])
    with open(out_csv, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("method", "run", "frames") + COUNTED)
        for (m, r), c in sorted(counts.items()):
            w.writerow((m, r, *c))
    return len(counts)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    print(summarise(sys.argv[1], sys.argv[2]), "rows")
