"""Solve a batch of random QPs with croa_jax.admm_qp and differentiate a solution.

    python examples/qp_batch.py [--batch 64] [--n 20] [--m 40]

1. Builds ``batch`` random feasible QPs (same shape), solves them in one
   ``jax.jit(jax.vmap(solve_qp))`` call, and compares with OSQP if installed.
2. Differentiates ``x*(q, u)`` of one QP with respect to ``q`` and ``u``
   (implicit differentiation through the KKT system on the active set) and
   checks it against central finite differences.
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax.admm_qp import ADMMSettings, SOLVED, STATUS_NAMES, solve_qp


def random_qp(rng, n, m):
    M = rng.normal(size=(n, n))
    P = M @ M.T / n + 0.1 * np.eye(n)
    A = rng.normal(size=(m, n))
    z0 = A @ rng.normal(size=n)
    l = z0 - rng.uniform(0, 1, m)
    u = z0 + rng.uniform(0, 1, m)
    l[: m // 4] = -np.inf  # one-sided rows
    return P, rng.normal(size=n), A, l, u


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--m", type=int, default=40)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(0)
    qps = [random_qp(rng, args.n, args.m) for _ in range(args.batch)]
    batch = [jnp.asarray(np.stack(a)) for a in zip(*qps)]

    settings = ADMMSettings()
    solve = jax.jit(jax.vmap(functools.partial(solve_qp, settings=settings)))
    jax.block_until_ready(solve(*batch))  # compile
    t0 = time.perf_counter()
    sol = jax.block_until_ready(solve(*batch))
    dt = time.perf_counter() - t0
    status = np.asarray(sol.status)
    print(f"solved {int((status == SOLVED).sum())}/{args.batch} QPs in {dt * 1e3:.1f} ms "
          f"(iterations median {np.median(sol.iterations):.0f}, max {int(sol.iterations.max())}); "
          f"statuses: {sorted({STATUS_NAMES[int(s)] for s in status})}")

    try:
        import osqp
        import scipy.sparse as sp

        errs = []
        for i, (P, q, A, l, u) in enumerate(qps):
            prob = osqp.OSQP()
            prob.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(A), l, u, verbose=False,
                       eps_abs=1e-8, eps_rel=1e-8, polishing=True)
            r = prob.solve()
            errs.append(np.abs(np.asarray(sol.x[i]) - r.x).max() / max(1.0, np.abs(r.x).max()))
        print(f"max relative x difference to OSQP: {max(errs):.2e}")
    except ImportError:
        print("osqp not installed: skipping the comparison")

    # differentiate the first QP's solution: L(q, u) = ||x*(q, u)||²
    P, q, A, l, u = (jnp.asarray(a) for a in qps[0])

    def loss(q, u):
        return jnp.sum(solve_qp(P, q, A, l, u, settings=settings).x ** 2)

    gq, gu = jax.jit(jax.grad(loss, argnums=(0, 1)))(q, u)
    f = jax.jit(loss)
    h = 1e-6
    dq = jnp.asarray(rng.normal(size=q.shape))
    fd = (f(q + h * dq, u) - f(q - h * dq, u)) / (2 * h)
    print(f"d loss / dq · v: implicit {float(gq @ dq):.6f}, finite differences {float(fd):.6f}")
    print(f"rows of u with a non-zero gradient (active upper bounds): {np.flatnonzero(np.abs(np.asarray(gu)) > 0)}")


if __name__ == "__main__":
    main()
