"""Would a sparsity pattern fixed at trace time speed up the solver's compressed products? (issue 3)

Off the CPU the planners solve with ``Â`` row-compressed (``sparse_row_nnz`` = 6 entries a row) and
``Âᵀ`` column-compressed (``sparse_col_nnz`` entries a column beside the ``dense_columns`` fullest
ones). Both compressed forms are built per problem, once a solve (``admm_qp._compress_rows``), so under
``vmap`` every product in the ADMM loop is a gather whose indices are batched: problem b reads
``x_b[cols_b]``. The planners' QPs all share one structural pattern, though (``mpc.build_qp``'s blocks),
so the column indices could be one static (m, k) array for the whole batch: no build, and a gather whose
indices are the same for every problem.

This script measures both, on real CROA QPs (:func:`bench_admm_qp.croa_qps` of ``--distinct`` scenarios,
tiled to ``--batch``):

* ``build``: the per-problem build (rank scatter, the default) against taking the values at the static
  pattern (one gather);
* ``products``: ``--iters`` chained ``x ← x₀ + ε Âᵀ(Â x)`` in a ``lax.fori_loop`` (the loop's two
  products, as in one ADMM iteration), with batched indices against static ones.

The static pattern here is the union of the distinct QPs' non-zeros (an empirical stand-in for
:func:`croa_jax.mpc.structural_pattern`), its forms built and multiplied by ``admm_qp``'s own pattern
helpers, which since session 23 the planners use off the CPU (``ADMMSettings.sparsity_pattern``): since
session 24 runs of rows with their own slot counts and the dense columns at their pattern rows
(session 23's figures in ``results_gpu_session23.json`` are from one k-slot form and a dense column
block). The script checks that both formulations give the same products (to float32 rounding) and
prints one JSON entry per figure.

Usage: python benchmarks/profile_static_pattern.py [--batch 4096] [--distinct 16] [--iters 250]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # `benchmarks` as a script too

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import common  # noqa: E402
from croa_jax import admm_qp, mpc  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--distinct", type=int, default=16)
    ap.add_argument("--iters", type=int, default=250)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    from benchmarks.bench_admm_qp import croa_qps

    qp, _, _, cfg, K = croa_qps(min(args.distinct, args.batch))
    d, kc = mpc.column_nnz_bound("croa", cfg.horizon, cfg.num_samples, K, len(cfg.occlusion_steps))
    kr = mpc.MAX_ROW_NNZ
    A_np = np.asarray(qp.A)
    # the static forms as the solver builds them from a pattern (admm_qp.SparsityPattern), here the union
    pattern = admm_qp.SparsityPattern.from_mask(np.any(A_np != 0, axis=0))
    row_runs = admm_qp._pattern_row_runs(pattern, kr)
    heavy, heavy_rows, heavy_valid, col_runs = admm_qp._pattern_column_runs(pattern, kc, d)
    reps = -(-args.batch // A_np.shape[0])
    A = jnp.tile(qp.A, (reps, 1, 1))[: args.batch]
    m, n = A.shape[1:]
    x0 = jax.random.normal(jax.random.PRNGKey(0), (args.batch, n), A.dtype)
    eps = 1e-3
    machine = common.machine_label()

    def build_batched(a):
        rv, rc = admm_qp._compress_rows(a, kr)
        hc, hb, atl = admm_qp._split_heavy_columns(a, d)
        cv, cr = admm_qp._compress_rows(atl, kc)
        return rv, rc, cv, cr, hc, hb

    def build_static(a):
        rv, _ = admm_qp._gather_runs(a, row_runs)
        cv, _ = admm_qp._gather_runs(a.T, col_runs)
        return rv, cv, admm_qp._gather_pattern(a.T[heavy], heavy_rows, heavy_valid)[0]

    def loop_batched(forms, x0):
        rv, rc, cv, cr, hc, hb = forms

        def body(_, x):
            y = jnp.sum(rv * x[rc], axis=1)
            z = jnp.sum(cv * y[cr], axis=1).at[hc].add(hb.T @ y)
            return x0 + eps * z
        return jax.lax.fori_loop(0, args.iters, body, x0)

    def loop_static(forms, x0):
        rv, cv, hb = forms
        rcs, crs = tuple(r[2] for r in row_runs), tuple(r[2] for r in col_runs)

        def body(_, x):  # the solver's own products (admm_qp._A_mul / _AT_mul with a pattern)
            y = admm_qp._ell_mul(rv, rcs, x)
            z = admm_qp._ell_mul(cv, crs, y).at[heavy].add(admm_qp._ell_mul(hb, heavy_rows, y))
            return x0 + eps * z
        return jax.lax.fori_loop(0, args.iters, body, x0)

    fb, fs = jax.jit(jax.vmap(build_batched)), jax.jit(jax.vmap(build_static))
    lb, ls = jax.jit(jax.vmap(loop_batched)), jax.jit(jax.vmap(loop_static))
    forms_b, forms_s = fb(A), fs(A)
    xb, xs = np.asarray(lb(forms_b, x0)), np.asarray(ls(forms_s, x0))
    dense = np.asarray(jax.jit(jax.vmap(lambda a, x: jax.lax.fori_loop(
        0, args.iters, lambda _, v: x + eps * (a.T @ (a @ v)), x)))(A, x0))
    err_b = float(np.max(np.abs(xb - dense)) / np.max(np.abs(dense)))
    err_s = float(np.max(np.abs(xs - dense)) / np.max(np.abs(dense)))
    print(f"[static_pattern] B={args.batch} m={m} n={n} k_row={kr} k_col={kc} d={d}; relative error against "
          f"dense products: batched {err_b:.2e}, static {err_s:.2e}", file=sys.stderr, flush=True)
    for name, fn, arg in (("build/batched", fb, (A,)), ("build/static", fs, (A,)),
                          (f"products{args.iters}/batched", lb, (forms_b, x0)),
                          (f"products{args.iters}/static", ls, (forms_s, x0))):
        t = common.time_call(fn, *arg, repeats=args.repeats, min_time_s=0.5, fresh_compile=False)
        common.emit(common.make_entry(f"admm_qp/static_pattern/{name}/B={args.batch}", 1e3 * t.median_s, "ms",
                                      machine=machine, compile_s=t.compile_s, shape=[args.batch, m, n]))
    return 0 if max(err_b, err_s) < 1e-4 else 1


if __name__ == "__main__":
    sys.exit(main())
