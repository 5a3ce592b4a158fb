"""Tests of croa_jax.admm_qp against Clarabel (interior point) and OSQP."""

import functools

import chex
import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from croa_jax import admm_qp
from croa_jax.admm_qp import ADMMSettings, QPInit, solve_qp


# ----------------------------------------------------------------------------
# reference solver and random problems
# ----------------------------------------------------------------------------
def clarabel_solve(P, q, A, l, u):
    """Reference solution (x, objective, status string) by Clarabel at 1e-10."""
    eq = np.isfinite(l) & np.isfinite(u) & (l == u)
    fu = (~eq) & np.isfinite(u)
    fl = (~eq) & np.isfinite(l)
    Am = np.vstack([A[eq], A[fu], -A[fl]])
    bm = np.concatenate([u[eq], u[fu], -l[fl]])
    cones = []
    if eq.sum():
        cones.append(clarabel.ZeroConeT(int(eq.sum())))
    if fu.sum() + fl.sum():
        cones.append(clarabel.NonnegativeConeT(int(fu.sum() + fl.sum())))
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-11
    s.tol_ktratio = 1e-9
    n = len(q)
    if Am.shape[0] == 0:
        Am = np.zeros((1, n))
        bm = np.ones(1)
        cones = [clarabel.NonnegativeConeT(1)]
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(Am), bm, cones, s).solve()
    return np.asarray(sol.x), sol.obj_val, str(sol.status)


def random_qp(rng, n, m, *, singular=False, eq_frac=0.15, inf_frac=0.2):
    """A random feasible, bounded QP with equality rows, one-sided and free bounds."""
    M = rng.normal(size=(n, n))
    if singular:
        k = max(1, n // 2)
        P = M[:, :k] @ M[:, :k].T
    else:
        P = M @ M.T + 0.1 * np.eye(n)
    A = rng.normal(size=(m, n))
    x0 = rng.normal(size=n)
    z0 = A @ x0
    l = z0 - rng.uniform(0.0, 1.0, m)
    u = z0 + rng.uniform(0.0, 1.0, m)
    l[rng.random(m) < inf_frac] = -np.inf
    u[rng.random(m) < inf_frac] = np.inf
    e = rng.random(m) < eq_frac
    l[e] = u[e] = z0[e]
    q = rng.normal(size=n)
    if singular:
        # keep it bounded: the linear cost lies in the range of P (+ a box on x)
        q = P @ rng.normal(size=n)
        A = np.vstack([A, np.eye(n)])
        l = np.concatenate([l, x0 - 3.0])
        u = np.concatenate([u, x0 + 3.0])
    return P, q, A, l, u


def pad_qp(P, q, A, l, u, N, Mrows):
    """Pad to (N, Mrows): extra variables with unit cost curvature, extra free rows."""
    n, m = len(q), len(l)
    Pp = np.eye(N)
    Pp[:n, :n] = P
    qp = np.zeros(N)
    qp[:n] = q
    Ap = np.zeros((Mrows, N))
    Ap[:m, :n] = A
    lp = np.full(Mrows, -np.inf)
    up = np.full(Mrows, np.inf)
    lp[:m] = l
    up[:m] = u
    return Pp, qp, Ap, lp, up


def test_quick_batch_vs_clarabel(x64):
    rng = np.random.default_rng(0)
    N, Mr = 24, 56
    probs, refs = [], []
    for i in range(24):
        n = int(rng.integers(2, 20))
        m = int(rng.integers(1, 30))
        qp = random_qp(rng, n, m, singular=bool(i % 3 == 0))
        probs.append(pad_qp(*qp, N, Mr))
        refs.append((n, clarabel_solve(*qp)))
    batch = [np.stack(a) for a in zip(*probs)]
    solve = jax.jit(jax.vmap(functools.partial(solve_qp, settings=ADMMSettings())))
    sol = solve(*batch)
    chex.assert_shape(sol.x, (24, N))
    chex.assert_shape(sol.y, (24, Mr))
    assert np.all(np.asarray(sol.status) == admm_qp.SOLVED)
    for i, (n, (xr, fr, st)) in enumerate(refs):
        assert st == "Solved"
        np.testing.assert_allclose(np.asarray(sol.x[i, :n]), xr, rtol=0, atol=1e-4 * max(1.0, np.abs(xr).max()))
        assert abs(float(sol.objective[i]) - fr) <= 1e-4 * max(1.0, abs(fr))
