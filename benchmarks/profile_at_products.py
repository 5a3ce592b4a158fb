"""The ADMM iteration's product ``Âᵀ y``, batched: four formulations on real CROA QPs (issue 3 lead).

Since session 13 the planners' QPs off the CPU use ``ADMMSettings(sparse_row_nnz=6)``: ``Â`` is kept
row-compressed (ELLPACK, ≤ 6 entries a row), ``Â x`` is a gather and ``Âᵀ y`` a segment sum, which
under ``vmap`` lowers to a batched scatter-add. XLA:GPU has had regressions on exactly that pattern
(CAS loops instead of native float atomics in jaxlib 0.10.2–0.11.0, openxla/xla#46225; strided writes
of a vmapped ``segment_sum``, jax-ml/jax#39959). This script times, at one batch size, the product
that every ADMM iteration computes, in four exact formulations of the same ``Âᵀ y``:

* ``dense``: ``Âᵀ y`` with the dense (n, m) ``Âᵀ`` (session 12's default);
* ``row_segment_sum``: the row-compressed entries and ``jax.ops.segment_sum`` (the default off the
  CPU in sessions 13–17);
* ``col_gather``: ``Âᵀ`` column-compressed, ``kc`` = the most non-zeros of any column of the batch
  (a static bound), and a gather of ``y``: no scatter at all, but CROA's position columns at the
  occlusion steps hold ~105 entries, so this reads the most bytes;
* ``hybrid``: the ``heavy`` columns with the most non-zeros as a dense (m, heavy) block, the other
  columns column-compressed with ``kc`` = the most non-zeros among them (the dense block's ``heavy``
  results go in with a scatter of ``heavy`` entries, nothing like the row form's m·6); the default
  off the CPU since session 18 (``ADMMSettings(sparse_col_nnz=..., dense_columns=...)``).

Each is run as ``--chain`` chained products in one ``lax.fori_loop`` (so launch overhead is
amortised as inside the solver), vmapped over the batch, and checked against the dense product.
Also timed, for scale: the row-ELL gather ``Â x`` (today's) and the dense ``Â x``.

Prints one JSON entry per formulation (microseconds per batched product and per QP) and the
largest deviation from the dense product; exits non-zero if a formulation deviates by more than
1e-5 relative (they are the same sum, in another order). The QPs are :func:`bench_admm_qp.croa_qps` (B jittered
multilane scenarios after 6 closed-loop steps), scaled by nothing: the sparsity pattern is what
matters here. The timings are of the product alone, not of a solve.

Usage: python benchmarks/profile_at_products.py [--batch 4096] [--chain 100] [--heavy 4] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # `benchmarks` as a script too

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from benchmarks import common  # noqa: E402


def row_ell(A, k):
    """(vals (m, k), cols (m, k)): the k largest |A_ij| of each row of one (m, n) A."""
    _, cols = lax.top_k(jnp.abs(A), k)
    return jnp.take_along_axis(A, cols, axis=1), cols.astype(jnp.int32)


def col_ell(A, kc, skip=None):
    """(vals (n, kc), rows (n, kc)): the kc largest |A_ij| of each column (columns in ``skip`` (h,)
    zeroed first)."""
    AT = A.T
    if skip is not None:
        AT = AT.at[skip].set(0.0)
    _, rows = lax.top_k(jnp.abs(AT), kc)
    return jnp.take_along_axis(AT, rows, axis=1), rows.astype(jnp.int32)


def at_dense(op, y):
    return op @ y


def at_row_segment_sum(op, y):
    vals, cols, n = op
    return jax.ops.segment_sum((vals * y[:, None]).reshape(-1), cols.reshape(-1), num_segments=n)


def at_col_gather(op, y):
    vals, rows = op
    return jnp.sum(vals * y[rows], axis=1)


def at_hybrid(op, y):
    (vals, rows), heavy_idx, heavy_cols = op
    out = jnp.sum(vals * y[rows], axis=1)
    return out.at[heavy_idx].add(heavy_cols.T @ y)


def a_row_gather(op, x):
    vals, cols = op
    return jnp.sum(vals * x[cols], axis=1)


def chained(product, chain):
    """``chain`` products ``y_i ↦ product(op, y_i)``, y_i a perturbed copy of y (nothing to hoist)."""

    def run(op, y):
        def body(i, acc):
            return acc + product(op, y * (1.0 + 1e-6 * i.astype(y.dtype)))

        return lax.fori_loop(0, chain, body, jnp.zeros_like(product(op, y)))

    return run


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--chain", type=int, default=100, help="chained products per timed call")
    ap.add_argument("--heavy", type=int, default=4, help="dense columns of the hybrid formulation")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    for name in ("batch", "chain", "heavy", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")

    from benchmarks.bench_admm_qp import croa_qps
    from croa_jax import mpc

    qp, _, _, _, _ = croa_qps(args.batch)
    A = qp.A  # (B, m, n)
    B, m, n = A.shape
    nz = np.asarray(A) != 0
    col_nnz = nz.sum(axis=1)  # (B, n)
    kc_all = int(col_nnz.max())
    heavy = min(args.heavy, n)
    order = np.argsort(-col_nnz, axis=1, kind="stable")
    kc_light = int(np.take_along_axis(col_nnz, order[:, heavy:], axis=1).max()) if heavy < n else 1
    key = jax.random.PRNGKey(0)
    y = jax.random.normal(key, (B, m), A.dtype)
    x = jax.random.normal(jax.random.fold_in(key, 1), (B, n), A.dtype)

    vrow = jax.jit(jax.vmap(lambda a: row_ell(a, mpc.MAX_ROW_NNZ)))
    rows_op = vrow(A)
    heavy_idx = jnp.asarray(order[:, :heavy], jnp.int32)
    ops = {
        "dense": jnp.swapaxes(A, 1, 2),
        "row_segment_sum": (rows_op[0], rows_op[1]),
        "col_gather": jax.jit(jax.vmap(lambda a: col_ell(a, kc_all)))(A),
        "hybrid": (jax.jit(jax.vmap(lambda a, h: col_ell(a, kc_light, h)))(A, heavy_idx), heavy_idx,
                   jnp.take_along_axis(A, heavy_idx[:, None, :], axis=2)),
    }
    products = {
        "dense": at_dense,
        "row_segment_sum": lambda op, y: at_row_segment_sum((op[0], op[1], n), y),
        "col_gather": at_col_gather,
        "hybrid": at_hybrid,
    }
    machine = common.machine_label()
    ref = np.asarray(jax.vmap(at_dense)(ops["dense"], y))
    scale = float(np.abs(ref).max())
    wrong = []
    for name, product in products.items():
        fn = jax.jit(jax.vmap(chained(product, args.chain)))
        got = np.asarray(jax.vmap(product)(ops[name], y))
        if not np.abs(got - ref).max() <= 1e-5 * max(scale, 1e-30):
            wrong.append(name)
        timing = common.time_call(fn, ops[name], y, repeats=args.repeats, fresh_compile=False)
        per = timing.median_s / args.chain
        common.emit(common.make_entry(f"admm_qp/at_product/{name}/B={B}", per * 1e6, "us", machine=machine,
                                      per_qp_ns=per / B * 1e9, max_abs_dev=float(np.abs(got - ref).max()),
                                      rel_dev=float(np.abs(got - ref).max()) / max(scale, 1e-30),
                                      m=m, n=n, kc_all=kc_all, kc_light=kc_light, heavy=heavy,
                                      chain=args.chain))
    for name, product, op in (("a_row_gather", a_row_gather, rows_op), ("a_dense", lambda a, v: a @ v, A)):
        fn = jax.jit(jax.vmap(chained(product, args.chain)))
        timing = common.time_call(fn, op, x, repeats=args.repeats, fresh_compile=False)
        per = timing.median_s / args.chain
        common.emit(common.make_entry(f"admm_qp/a_product/{name}/B={B}", per * 1e6, "us", machine=machine,
                                      per_qp_ns=per / B * 1e9, m=m, n=n, chain=args.chain))
    if wrong:
        raise SystemExit(f"these formulations differ from the dense product by more than 1e-5 relative: {wrong}")


if __name__ == "__main__":
    main()
