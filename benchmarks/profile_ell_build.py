"""How the solver's compressed forms of ``Â`` are built, batched: three exact builds on real CROA QPs
(session 18's open question, issue 3).

Off the CPU the planners keep ``Â`` row-compressed (ELLPACK, ``sparse_row_nnz`` = 6 entries a row) and
``Âᵀ`` column-compressed (``sparse_col_nnz`` = 11 entries a column after CROA's 4 fullest columns),
both built once per solve in ``admm_qp._scale``. Until session 17 the row form came from a
``lax.top_k`` sort (4.1 ms of a 77 ms H200 step); since session 18 both come from one scatter by
rank (``admm_qp._compress_rows``), in which every zero entry of a row lands in the same dropped
slot. Session 18's H200 call could not tell whether that scatter is cheaper than the sort. This
script times, at one batch size, the build of both forms three ways:

* ``topk``: ``lax.top_k`` of ``|Â|`` per row and ``take_along_axis`` (the row form until session 17;
  ``ADMMSettings(sparse_build="top_k")``);
* ``rank_scatter``: ``admm_qp._compress_rows`` by rank (the default, ``sparse_build="rank"``);
* ``count_gather``: no sort, no scatter: slot s of row i holds the column of the row's (s + 1)-th
  non-zero, which is the number of entries whose running non-zero count is ≤ s (a compare and a
  sum over (r, k, c)), and a ``take_along_axis`` of the values.

``rank_scatter`` and ``count_gather`` give identical arrays (the first k non-zeros of each row, in
column order; the script checks it, bit for bit); ``topk`` gives the same entries in another order
(checked as sets). For the column form the fullest columns (CROA: 4, ``mpc.column_nnz_bound``) are
zeroed first, as the solver does.

The QPs: :func:`bench_admm_qp.croa_qps` of ``--distinct`` scenarios, tiled to ``--batch`` (only the
sparsity pattern matters, and building 4,096 QPs on a GPU takes longer than the timing). Prints one
JSON entry per build and form (ms per batched build), and exits non-zero if a build disagrees.

Usage: python benchmarks/profile_ell_build.py [--batch 4096] [--distinct 16] [--repeats 5]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # `benchmarks` as a script too

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import common  # noqa: E402
from croa_jax import admm_qp, mpc  # noqa: E402


def build_count(X, k):
    """(vals (r, k), cols (r, k)): each row's first k non-zeros of X (r, c) in column order and their
    columns (zero-padded: value 0, column 0), by counting instead of sorting or scattering."""
    r, c = X.shape
    running = jnp.cumsum(X != 0, axis=1, dtype=jnp.int32)  # (r, c): non-zeros up to and including j
    cols = jnp.sum(running[:, None, :] <= jnp.arange(k, dtype=jnp.int32)[None, :, None], axis=2, dtype=jnp.int32)
    found = cols < c
    cols = jnp.where(found, cols, 0)
    return jnp.where(found, jnp.take_along_axis(X, cols, axis=1), 0), cols


BUILDS = {"topk": functools.partial(admm_qp._compress_rows, build="top_k"),
          "rank_scatter": functools.partial(admm_qp._compress_rows, build="rank"), "count_gather": build_count}


def forms(A, d):
    """The two matrices the solver compresses: Â (m, n) and Âᵀ (n, m) with its d fullest columns zeroed
    (the dense block of the column form), as ``admm_qp._scale`` builds them."""
    return {"row": A, "col": admm_qp._split_heavy_columns(A, d)[2]}


def same_sets(a, b):
    """Whether two (vals, cols) builds hold the same non-zero (column, value) pairs in every row."""
    def pairs(vals, cols):
        v, c = np.asarray(vals), np.asarray(cols)
        return [sorted((int(cc), float(vv)) for vv, cc in zip(vr, cr) if vv != 0) for vr, cr in zip(v, c)]
    return pairs(*a) == pairs(*b)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--distinct", type=int, default=16, help="real CROA QPs built, tiled to --batch")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    for name in ("batch", "distinct", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")

    from benchmarks.bench_admm_qp import croa_qps

    qp, _, _, cfg, K = croa_qps(min(args.distinct, args.batch))
    A = jnp.tile(qp.A, (-(-args.batch // qp.A.shape[0]), 1, 1))[: args.batch]  # (B, m, n)
    # the planner's sizes (planner.qp_settings): 6 entries a row; the bound's d dense columns, kc entries a column
    d, kc = mpc.column_nnz_bound("croa", cfg.horizon, cfg.num_samples, K, len(cfg.occlusion_steps))
    sizes = {"row": mpc.MAX_ROW_NNZ, "col": kc}
    mats = jax.jit(jax.vmap(lambda a: forms(a, d)))(A)
    machine = common.machine_label()
    ok = True
    for form, k in sizes.items():
        out = {}
        for name, build in BUILDS.items():
            fn = jax.jit(jax.vmap(lambda X, build=build, k=k: build(X, k)))
            t = common.time_call(fn, mats[form], repeats=args.repeats, min_time_s=0.5, fresh_compile=False)
            out[name] = jax.tree_util.tree_map(np.asarray, fn(mats[form][:8]))
            common.emit(common.make_entry(f"admm_qp/ell_build/{form}/{name}/B={args.batch}", 1e3 * t.median_s, "ms",
                                          machine=machine, k=k, shape=list(mats[form].shape), compile_s=t.compile_s))
        exact = all(np.array_equal(a, b) for a, b in zip(out["rank_scatter"], out["count_gather"]))
        sets = all(same_sets(tuple(x[i] for x in out["topk"]), tuple(x[i] for x in out["rank_scatter"]))
                   for i in range(len(out["topk"][0])))
        print(f"[ell_build] {form}: rank_scatter == count_gather bit for bit: {exact}; same entries as topk: {sets}",
              file=sys.stderr, flush=True)
        ok &= exact and sets
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
