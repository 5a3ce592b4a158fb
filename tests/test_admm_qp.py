"""Tests of croa_jax.admm_qp against Clarabel (interior point) and OSQP."""

import dataclasses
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
    x = np.asarray(sol.x)
    if str(sol.status) == "Solved":
        x = _refine_on_active_set(P, q, A, l, u, x)
    return x, 0.5 * x @ P @ x + q @ x, str(sol.status)


def _refine_on_active_set(P, q, A, l, u, x, tol=1e-5):
    """Interior-point x is accurate to ~sqrt(gap); re-solve the KKT system on the
    active set Clarabel found (numpy lstsq) and keep it if feasible and no worse."""
    z = A @ x
    up = np.isfinite(u) & (np.abs(z - u) <= tol * np.maximum(1, np.abs(u)))
    lo = np.isfinite(l) & (np.abs(z - l) <= tol * np.maximum(1, np.abs(l))) & ~up
    act = up | lo
    b = np.where(up, u, l)[act]
    As = A[act]
    n, k = len(q), int(act.sum())
    K = np.block([[P, As.T], [As, np.zeros((k, k))]])
    sol = np.linalg.lstsq(K, np.concatenate([-q, b]), rcond=None)[0]
    xr = sol[:n]
    zr = A @ xr
    feas = np.all(zr <= u + 1e-10 * np.maximum(1, np.abs(u))) and np.all(zr >= l - 1e-10 * np.maximum(1, np.abs(l)))
    better = 0.5 * xr @ P @ xr + q @ xr <= 0.5 * x @ P @ x + q @ x + 1e-12 * max(1.0, abs(q @ x))
    return xr if (feas and better and np.all(np.isfinite(xr))) else x


def random_qp(rng, n, m, *, singular=False, eq_frac=0.15, inf_frac=0.2):
    """A random feasible, bounded QP with equality rows, one-sided and free bounds.

    Singular ``P`` (rank n/2) keeps a generic ``q`` and gets a box on x, so the
    solution stays bounded and (generically) unique.
    """
    M = rng.normal(size=(n, n))
    if singular:
        k = max(1, n // 2)
        P = M[:, :k] @ M[:, :k].T
    else:
        P = M @ M.T / n + 0.1 * np.eye(n)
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
        A = np.vstack([A, np.eye(n)])
        l = np.concatenate([l, x0 - 2.0])
        u = np.concatenate([u, x0 + 2.0])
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


# groups of padded fixed shapes: (count, n range, m range, padded n, padded m)
GROUPS = [
    (320, (2, 20), (1, 40), 20, 60),
    (200, (20, 61), (10, 100), 60, 160),
]


@pytest.fixture(scope="module")
def random_batches():
    """≥ 500 random feasible QPs of mixed structure, grouped into padded batches."""
    rng = np.random.default_rng(1234)
    out = []
    for count, (n_lo, n_hi), (m_lo, m_hi), N, Mr in GROUPS:
        probs, refs, sizes = [], [], []
        while len(probs) < count:
            n = int(rng.integers(n_lo, n_hi))
            m = int(rng.integers(m_lo, m_hi))
            singular = bool(rng.random() < 0.35)
            qp = random_qp(rng, n, m, singular=singular)
            if qp[2].shape[0] > Mr:
                continue
            xr, fr, st = clarabel_solve(*qp)
            if st != "Solved":
                continue
            probs.append(pad_qp(*qp, N, Mr))
            refs.append((xr, fr))
            sizes.append(n)
        batch = tuple(np.stack(a) for a in zip(*probs))
        out.append((batch, refs, sizes))
    return out


def _batched_solver(settings):
    # the package's batch API (lax.map on CPU, vmap on GPU); vmap == loop is tested separately
    return jax.jit(lambda *a: admm_qp.solve_qp_batch(*a, settings=settings))


def _check_kkt(batch, sol):
    """KKT conditions of the returned solutions, evaluated in numpy (relative 1e-4)."""
    P, q, A, l, u = batch
    x, y = np.asarray(sol.x), np.asarray(sol.y)
    Px = np.einsum("bij,bj->bi", P, x)
    Aty = np.einsum("bji,bj->bi", A, y)
    Ax = np.einsum("bij,bj->bi", A, x)
    stat = np.abs(Px + q + Aty).max(axis=1)
    dual_scale = np.maximum.reduce([np.abs(Px).max(1), np.abs(Aty).max(1), np.abs(q).max(1), np.ones(len(q))])
    assert np.all(stat <= 1e-4 * dual_scale)
    tol = 1e-4 * np.maximum(1.0, np.abs(Ax).max(axis=1, keepdims=True))
    assert np.all(Ax <= u + tol) and np.all(Ax >= l - tol)
    # multiplier signs: y > 0 only at the upper bound, y < 0 only at the lower
    ys = 1e-4 * np.maximum(1.0, np.abs(y).max(axis=1, keepdims=True))
    assert np.all(np.where(y > ys, np.abs(Ax - u) <= tol, True))
    assert np.all(np.where(y < -ys, np.abs(Ax - l) <= tol, True))


def _check_against_reference(sol, refs, sizes, rtol):
    x = np.asarray(sol.x)
    obj = np.asarray(sol.objective)
    for i, ((xr, fr), n) in enumerate(zip(refs, sizes)):
        scale = max(1.0, np.abs(xr).max())
        err_x = np.abs(x[i, :n] - xr).max() / scale
        err_f = abs(obj[i] - fr) / max(1.0, abs(fr))
        assert err_x <= rtol, f"problem {i} (n={n}): x error {err_x:.2e}"
        assert err_f <= rtol, f"problem {i} (n={n}): objective error {err_f:.2e}"


@pytest.mark.timeout(300)
def test_random_qps_default_tolerance(x64, random_batches):
    """≥ 500 QPs (n 2..60, equalities, one-sided / free rows, singular and PD P) vs Clarabel, 1e-4."""
    solve = _batched_solver(ADMMSettings())
    total = 0
    for batch, refs, sizes in random_batches:
        sol = solve(*batch)
        B, N = batch[1].shape
        chex.assert_shape(sol.x, (B, N))
        chex.assert_shape(sol.y, (B, batch[2].shape[1]))
        chex.assert_shape(sol.status, (B,))
        assert sol.x.dtype == jnp.float64
        assert np.all(np.asarray(sol.status) == admm_qp.SOLVED)
        _check_against_reference(sol, refs, sizes, 1e-4)
        _check_kkt(batch, sol)
        total += B
    assert total >= 500


@pytest.mark.timeout(300)
def test_random_qps_tight_tolerance(x64, random_batches):
    """The same QPs with tight tolerances (eps 1e-8): x and objective to 1e-7."""
    solve = _batched_solver(ADMMSettings(eps_abs=1e-8, eps_rel=1e-8, max_iter=20000))
    for batch, refs, sizes in random_batches:
        sol = solve(*batch)
        assert np.all(np.asarray(sol.status) == admm_qp.SOLVED)
        _check_against_reference(sol, refs, sizes, 1e-7)


@pytest.mark.timeout(300)
def test_rho_row_scale_keeps_the_solution(x64, random_batches):
    """Per-row step factors (``rho_row_scale``, log-uniform in [0.1, 10], per problem under vmap) change
    the iterates, not the solution: 32 random QPs still match Clarabel to 1e-4 and satisfy the KKT
    conditions; all factors 1 is bit-identical to the default."""
    batch, refs, sizes = random_batches[0]
    B = 32
    batch, refs, sizes = tuple(a[:B] for a in batch), refs[:B], sizes[:B]
    m = batch[2].shape[1]
    scale = jnp.asarray(10.0 ** np.random.default_rng(7).uniform(-1, 1, (B, m)))
    solve = jax.jit(jax.vmap(lambda s, *a: solve_qp(*a, rho_row_scale=s)))
    sol = solve(scale, *batch)
    chex.assert_shape(sol.x, (B, batch[1].shape[1]))
    chex.assert_shape(sol.iterations, (B,))
    assert np.all(np.asarray(sol.status) == admm_qp.SOLVED)
    _check_against_reference(sol, refs, sizes, 1e-4)
    _check_kkt(batch, sol)
    ones = solve(jnp.ones((B, m)), *batch)
    base = jax.jit(jax.vmap(solve_qp))(*batch)
    np.testing.assert_array_equal(np.asarray(ones.x), np.asarray(base.x))
    np.testing.assert_array_equal(np.asarray(ones.iterations), np.asarray(base.iterations))
    # the factors reach the iteration: some problem takes a different number of iterations
    assert np.any(np.asarray(sol.iterations) != np.asarray(base.iterations))


@pytest.mark.timeout(300)
def test_linear_solvers_agree_with_reference(x64, random_batches):
    """Both linear solvers ("inverse": sweep-operator K⁻¹ + one refinement step; "cholesky"), under
    lax.map (vmap = loop is tested below), in float64 (1e-4 vs Clarabel) and float32 at eps 1e-4 (≥ 95 % solved, 1e-2 vs Clarabel)."""
    batch, refs, sizes = random_batches[0]
    k = 32
    batch = tuple(a[:k] for a in batch)
    refs, sizes = refs[:k], sizes[:k]
    for ls in ("inverse", "cholesky"):
        settings = ADMMSettings(linear_solver=ls)
        sol = jax.jit(lambda *a, s=settings: admm_qp.solve_qp_batch(*a, settings=s, strategy="map"))(*batch)
        chex.assert_shape(sol.x, batch[1].shape)
        assert np.all(np.asarray(sol.status) == admm_qp.SOLVED), ls
        _check_against_reference(sol, refs, sizes, 1e-4)
        s32 = ADMMSettings(eps_abs=1e-4, eps_rel=1e-4, linear_solver=ls)
        sol32 = jax.jit(lambda *a, s=s32: admm_qp.solve_qp_batch(*a, settings=s, strategy="map"))(
            *(jnp.asarray(a, jnp.float32) for a in batch)
        )
        assert sol32.x.dtype == jnp.float32
        assert np.mean(np.asarray(sol32.status) == admm_qp.SOLVED) >= 0.95, ls
        ok = np.asarray(sol32.status) == admm_qp.SOLVED
        x32 = np.asarray(sol32.x, np.float64)
        for i in np.nonzero(ok)[0]:
            xr, n = refs[i][0], sizes[i]
            assert np.abs(x32[i, :n] - xr).max() / max(1.0, np.abs(xr).max()) <= 1e-2, (ls, i)
    with pytest.raises(ValueError, match="linear_solver"):
        ADMMSettings(linear_solver="lu")


# ----------------------------------------------------------------------------
# infeasibility
# ----------------------------------------------------------------------------
def _infeasible_batch(rng, count, n=6, m=8):
    """Primal-infeasible (contradictory rows) and dual-infeasible (unbounded) QPs."""
    prim, dual = [], []
    for _ in range(count):
        # primal infeasible: a row and its negative with incompatible bounds
        A = rng.normal(size=(m, n))
        A[1] = -A[0]
        l = np.full(m, -np.inf)
        u = np.full(m, np.inf)
        l[0], u[0] = 1.0, 2.0
        l[1], u[1] = 0.5, np.inf  # −a·x ≥ 0.5 ⇔ a·x ≤ −0.5
        M = rng.normal(size=(n, n))
        prim.append((M @ M.T, rng.normal(size=n), A, l, u))
        # dual infeasible: P singular, q has a component along null(P) that is unconstrained
        k = n // 2
        Mk = rng.normal(size=(n, k))
        Pd = Mk @ Mk.T
        w = np.linalg.svd(Pd)[2][-1]  # null direction of P
        Ad = rng.normal(size=(m, n))
        Ad -= np.outer(Ad @ w, w)  # constraints blind to w
        zd = Ad @ rng.normal(size=n)
        qd = rng.normal(size=n)
        qd -= (qd @ w) * w
        qd -= 1.0 * w  # cost decreases along +w
        dual.append((Pd, qd, Ad, zd - 1.0, zd + 1.0))
    return prim, dual


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_infeasibility_detection(dtype, x64):
    rng = np.random.default_rng(7)
    prim, dual = _infeasible_batch(rng, 16)
    solve = _batched_solver(ADMMSettings())
    for probs, expected in ((prim, admm_qp.PRIMAL_INFEASIBLE), (dual, admm_qp.DUAL_INFEASIBLE)):
        batch = [jnp.asarray(np.stack(a), dtype) for a in zip(*probs)]
        sol = solve(*batch)
        status = np.asarray(sol.status)
        assert np.all(status == expected), status
    # the primal certificate: Aᵀδy ≈ 0 and uᵀδy₊ + lᵀδy₋ < 0
    batch = [np.stack(a) for a in zip(*prim)]
    sol = solve(*[jnp.asarray(b, dtype) for b in batch])
    dy = np.asarray(sol.certificate, np.float64)
    A, l, u = batch[2], batch[3], batch[4]
    Atdy = np.einsum("bji,bj->bi", A, dy)
    lf, uf = np.where(np.isfinite(l), l, 0.0), np.where(np.isfinite(u), u, 0.0)
    support = np.sum(uf * np.maximum(dy, 0) + lf * np.minimum(dy, 0), axis=1)
    ndy = np.abs(dy).max(axis=1)
    assert np.all(support < 0)
    assert np.all(np.abs(Atdy).max(axis=1) <= 1e-3 * ndy)


def test_segment_length_does_not_change_the_iterates(x64):
    """A segment runs ``check_every`` ADMM iterations (all but its last in a loop, the last one after it,
    beside the checks): with ρ fixed and no termination, 60 iterations as 60 segments of one, 4 of 15 or
    one of 60 give the same iterate."""
    rng = np.random.default_rng(17)
    P, q, A, l, u = (jnp.asarray(a) for a in random_qp(rng, 6, 9))
    out = {}
    for c in (1, 15, 60):
        st = ADMMSettings(eps_abs=1e-300, eps_rel=0.0, max_iter=60, check_every=c, adaptive_rho=False, polish=False)
        sol = jax.jit(lambda *a, st=st: solve_qp(*a, settings=st))(P, q, A, l, u)
        chex.assert_shape(sol.x, (6,))
        assert int(sol.iterations) == 60 and int(sol.status) == admm_qp.MAX_ITER, c
        out[c] = np.asarray(sol.x)
    np.testing.assert_allclose(out[1], out[60], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[15], out[60], rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------
# vmap, jit, dtype, warm start
# ----------------------------------------------------------------------------
def test_vmap_equals_loop_and_compiles_once(x64):
    rng = np.random.default_rng(3)
    probs = [pad_qp(*random_qp(rng, int(rng.integers(2, 8)), int(rng.integers(1, 10))), 8, 20) for _ in range(4)]
    batch = [np.stack(a) for a in zip(*probs)]
    settings = ADMMSettings()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def solve_one(P, q, A, l, u):
        return solve_qp(P, q, A, l, u, settings=settings)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def solve_batch(P, q, A, l, u):
        return jax.vmap(lambda *a: solve_qp(*a, settings=settings))(P, q, A, l, u)

    sol_b = solve_batch(*batch)
    sol_b2 = solve_batch(*[b + 0.0 for b in batch])  # same shapes: no retrace
    for i, p in enumerate(probs):
        s = solve_one(*p)
        chex.assert_shape(s.x, (8,))
        np.testing.assert_allclose(np.asarray(sol_b.x[i]), np.asarray(s.x), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(sol_b.y[i]), np.asarray(s.y), rtol=1e-9, atol=1e-9)
        assert int(sol_b.status[i]) == int(s.status)
        assert int(sol_b.iterations[i]) == int(s.iterations)
    np.testing.assert_array_equal(np.asarray(sol_b.x), np.asarray(sol_b2.x))
    # solve_qp_batch with lax.map (the CPU strategy) gives the same solutions
    sol_m = jax.jit(lambda *a: admm_qp.solve_qp_batch(*a, settings=settings, strategy="map"))(*batch)
    chex.assert_shape(sol_m.x, (4, 8))
    np.testing.assert_allclose(np.asarray(sol_m.x), np.asarray(sol_b.x), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(sol_m.status), np.asarray(sol_b.status))
    with pytest.raises(ValueError, match="strategy"):
        admm_qp.solve_qp_batch(*batch, strategy="pmap")
    chex.clear_trace_counter()


@pytest.mark.timeout(300)
def test_batching_rules_match_loop(x64):
    """vmap with batching="vmap" (refactorisation only when some ρ changed; with
    refactor_fraction < 1 only the problems that changed it, gathered and scattered
    back) and batching="sequential" (lax.map rule) give each problem exactly its
    unbatched solve, on a batch whose problems change the adaptive ρ in different
    segments."""
    rng = np.random.default_rng(21)
    probs = [pad_qp(*random_qp(rng, int(rng.integers(4, 10)), int(rng.integers(4, 14))), 10, 20) for _ in range(6)]
    batch = [np.stack(a) for a in zip(*probs)]
    base = ADMMSettings(polish=False, check_every=10, adaptive_rho_tolerance=2.0, rho=0.1)
    one = jax.jit(lambda *a: solve_qp(*a, settings=base))
    singles = [one(*p) for p in probs]
    rho_final = np.array([float(s.rho) for s in singles])
    # the batch mixes problems that changed ρ and problems that did not
    assert np.any(rho_final != base.rho) and len(np.unique(rho_final)) > 2
    # refactor_fraction 1/6 and 1/2: at most 1 and 3 of the 6 problems refactorised on their own
    # compaction: the running problems gathered into batches of 4, then 2, then 1 (the last level needs a
    # padding slot whenever fewer run)
    for batching, fraction, compaction in (("vmap", 1.0, ()), ("vmap", 1 / 6, ()), ("vmap", 0.5, ()),
                                           ("vmap", 1.0, (0.6, 0.3, 0.1)), ("vmap", 0.5, (0.5,)), ("sequential", 1.0, ())):
        settings = dataclasses.replace(base, batching=batching, refactor_fraction=fraction, compaction=compaction)
        lowered = jax.jit(jax.vmap(lambda *a, s=settings: solve_qp(*a, settings=s))).lower(*batch)
        if batching == "vmap":
            # the refactorisation stays a real conditional (not a select that runs every segment)
            hlo = lowered.as_text()
            assert "stablehlo.case" in hlo or "stablehlo.if" in hlo
        sol = lowered.compile()(*batch)
        chex.assert_shape(sol.x, (6, 10))
        chex.assert_shape(sol.y, (6, 20))
        for i, s in enumerate(singles):
            np.testing.assert_allclose(np.asarray(sol.x[i]), np.asarray(s.x), rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(np.asarray(sol.y[i]), np.asarray(s.y), rtol=1e-9, atol=1e-9)
            assert int(sol.iterations[i]) == int(s.iterations), (batching, fraction, compaction)
            assert float(sol.rho[i]) == float(s.rho), (batching, fraction, compaction)
    # sequential rule: one problem at a time inside the jit (a scan), and the implicit gradient still vmaps
    sq = dataclasses.replace(base, batching="sequential")
    jaxpr = str(jax.make_jaxpr(jax.vmap(lambda *a: solve_qp(*a, settings=sq).x))(*batch))
    assert "scan" in jaxpr
    f = lambda s, *a: jnp.sum(solve_qp(*a, settings=s).x ** 2)  # noqa: E731
    g_seq = jax.jit(jax.vmap(jax.grad(functools.partial(f, sq), argnums=1)))(*batch)
    g_one = jax.jit(jax.grad(functools.partial(f, base), argnums=1))
    chex.assert_shape(g_seq, (6, 10))
    np.testing.assert_allclose(np.asarray(g_seq), np.stack([np.asarray(g_one(*p)) for p in probs]), rtol=1e-7, atol=1e-9)
    with pytest.raises(ValueError, match="batching"):
        ADMMSettings(batching="pmap")


def sparse_qp(rng, n, m, k, full_cols=()):
    """A random feasible QP whose A has at most k non-zeros per row (random columns), plus, for the
    j-th entry c of ``full_cols``, column c filled in every (j + 1)-th row."""
    M = rng.normal(size=(n, n))
    P = M @ M.T / n + 0.1 * np.eye(n)
    A = np.zeros((m, n))
    for i in range(m):
        cols = rng.choice(n, size=int(rng.integers(1, k + 1)), replace=False)
        A[i, cols] = rng.normal(size=cols.size)
    for j, c in enumerate(full_cols):
        A[:: j + 1, c] = rng.normal(size=A[:: j + 1, c].shape)
    x0 = rng.normal(size=n)
    z0 = A @ x0
    l = z0 - rng.uniform(0.0, 1.0, m)
    u = z0 + rng.uniform(0.0, 1.0, m)
    l[rng.random(m) < 0.2] = -np.inf
    u[rng.random(m) < 0.2] = np.inf
    e = rng.random(m) < 0.15
    l[e] = u[e] = z0[e]
    return P, rng.normal(size=n), A, l, u


@pytest.mark.timeout(300)
def test_sparse_rows_match_dense_and_reference(x64):
    """sparse_row_nnz = k (row-compressed Â inside the loop) solves the same QPs as the dense
    products: against Clarabel at tight tolerance, batched under jit + vmap with traced A;
    so does the unrefined explicit-inverse solve (inverse_refinement=False)."""
    rng = np.random.default_rng(31)
    k = 3
    probs = [sparse_qp(rng, 12, 30, k) for _ in range(6)]
    batch = [np.stack(a) for a in zip(*probs)]
    tight = ADMMSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polish=False)
    out = {}
    for nnz in (0, k):
        s = dataclasses.replace(tight, sparse_row_nnz=nnz)
        out[nnz] = jax.jit(jax.vmap(lambda *a, s=s: solve_qp(*a, settings=s)))(*batch)
        chex.assert_shape(out[nnz].x, (6, 12))
        chex.assert_shape(out[nnz].y, (6, 30))
        assert np.all(np.asarray(out[nnz].status) == admm_qp.SOLVED)
    for i, p in enumerate(probs):
        xr, fr, st = clarabel_solve(*p)
        assert st == "Solved"
        scale = max(1.0, np.abs(xr).max())
        assert np.abs(np.asarray(out[k].x[i]) - xr).max() <= 1e-6 * scale
        assert abs(float(out[k].objective[i]) - fr) <= 1e-6 * max(1.0, abs(fr))
    np.testing.assert_allclose(np.asarray(out[k].x), np.asarray(out[0].x), rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(np.asarray(out[k].y), np.asarray(out[0].y), rtol=1e-6, atol=1e-6)
    # inverse_refinement=False (one n×n product per iteration): same solutions in float64
    s = dataclasses.replace(tight, sparse_row_nnz=k, inverse_refinement=False)
    nr = jax.jit(jax.vmap(lambda *a: solve_qp(*a, settings=s)))(*batch)
    assert np.all(np.asarray(nr.status) == admm_qp.SOLVED)
    np.testing.assert_allclose(np.asarray(nr.x), np.asarray(out[0].x), rtol=1e-7, atol=1e-7)
    # a concrete A with a denser row is refused, not silently truncated
    P, q, A, l, u = probs[0]
    A = A.copy()
    A[0, :] = 1.0
    with pytest.raises(ValueError, match="sparse_row_nnz"):
        solve_qp(P, q, A, l, u, settings=dataclasses.replace(tight, sparse_row_nnz=k))
    with pytest.raises(ValueError, match="sparse_row_nnz"):
        ADMMSettings(sparse_row_nnz=-1)


@pytest.mark.timeout(300)
def test_sparse_columns_match_dense_and_reference(x64):
    """sparse_col_nnz = kc with dense_columns = d (Âᵀ y as a gather over column-compressed entries, the
    d fullest columns dense) solves the same QPs as the dense products, alone and with row-compressed
    Â x (both forms built by rank or by top_k), batched under jit + vmap with traced A: against
    Clarabel at tight tolerance; a concrete A that breaks the column bound is refused."""
    rng = np.random.default_rng(37)
    # two full columns, like CROA's occlusion-step positions
    probs = [sparse_qp(rng, 12, 30, 3, full_cols=(4, 9)) for _ in range(4)]
    batch = [np.stack(a) for a in zip(*probs)]
    counts = np.sort((batch[2] != 0).sum(axis=1), axis=1)[:, ::-1]
    kc = int(counts[:, 2:].max())
    assert counts[:, :2].min() > kc  # the dense columns matter: without them kc would not do
    tight = ADMMSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polish=False)
    solve = lambda s: jax.jit(jax.vmap(lambda *a: solve_qp(*a, settings=s)))(*batch)  # noqa: E731
    dense = solve(tight)
    assert np.all(np.asarray(dense.status) == admm_qp.SOLVED)
    # (the dense columns with row-compressed Â x, as the planners would use them; no dense columns)
    # (and both forms built by lax.top_k instead of by rank)
    for over in (dict(sparse_col_nnz=kc, dense_columns=2, sparse_row_nnz=5), dict(sparse_col_nnz=int(counts.max())),
                 dict(sparse_col_nnz=kc, dense_columns=2, sparse_row_nnz=5, sparse_build="top_k")):
        sol = solve(dataclasses.replace(tight, **over))
        chex.assert_shape(sol.x, (4, 12))
        chex.assert_shape(sol.y, (4, 30))
        assert np.all(np.asarray(sol.status) == admm_qp.SOLVED), over
        np.testing.assert_allclose(np.asarray(sol.x), np.asarray(dense.x), rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(np.asarray(sol.y), np.asarray(dense.y), rtol=1e-6, atol=1e-6)
        for i, p in enumerate(probs):
            xr, fr, st = clarabel_solve(*p)
            assert st == "Solved"
            assert np.abs(np.asarray(sol.x[i]) - xr).max() <= 1e-6 * max(1.0, np.abs(xr).max())
    P, q, A, l, u = probs[0]
    with pytest.raises(ValueError, match="sparse_col_nnz"):
        solve_qp(P, q, A, l, u, settings=dataclasses.replace(tight, sparse_col_nnz=kc, dense_columns=1))
    for bad in (dict(dense_columns=2), dict(sparse_col_nnz=-1), dict(sparse_col_nnz=True), dict(sparse_build="sort")):
        with pytest.raises(ValueError):
            ADMMSettings(**bad)
    assert ADMMSettings(compaction=[0.25, 0.5]).compaction == (0.5, 0.25)  # stored largest first, hashable


def test_spd_inverse_both_backends_match_numpy(x64):
    """The explicit SPD inverse of both code paths (the sweep operator of XLA:CPU and the Cholesky path
    of the accelerators, one triangular solve and ``L⁻ᵀL⁻¹``, run here on the CPU) against NumPy's inverse, batched under jit."""
    rng = np.random.default_rng(53)
    G = rng.normal(size=(4, 7, 7))
    K = G @ np.swapaxes(G, 1, 2) + 0.5 * np.eye(7)
    for backend in ("cpu", "gpu"):
        inv = jax.jit(jax.vmap(functools.partial(admm_qp._spd_inverse, backend=backend)))(K)
        chex.assert_shape(inv, (4, 7, 7))
        np.testing.assert_allclose(np.asarray(inv), np.linalg.inv(K), rtol=1e-9, atol=1e-11, err_msg=backend)


def test_sparsity_pattern_forms_match_brute_force():
    """SparsityPattern's static forms against NumPy loops: the row form (each row's pattern columns in
    order, zero-padded and marked invalid), the column form (the d fullest columns out and held at their
    rows, the others' rows), the tail coupling (the head variables a tail variable shares a row with) and its transpose
    (per head variable the flat slots that couple it); a row over the slots is refused."""
    rng = np.random.default_rng(47)
    m, n, t = 14, 10, 3
    mask = rng.random((m, n)) < 0.25
    mask[:, 2] = True  # a full column (the dense one)
    mask[3] = False  # an empty row
    pat = admm_qp.SparsityPattern.from_mask(mask)
    chex.assert_shape(pat.mask(), (m, n))
    np.testing.assert_array_equal(pat.mask(), mask)
    assert pat == admm_qp.SparsityPattern.from_mask(mask.astype(float)) and hash(pat) == hash(admm_qp.SparsityPattern(
        (m, n), tuple(tuple(np.flatnonzero(r)[::-1]) for r in mask)))  # (rows sorted on construction)

    def check(idx, valid, lists):
        for i, want in enumerate(lists):
            assert list(idx[i][valid[i]]) == list(want) and np.all(idx[i][~valid[i]] == 0), i

    def concat(runs):  # the runs' rows, in order
        assert [a for a, *_ in runs[1:]] == [b for _, b, *_ in runs[:-1]]
        k_all = max(r[2].shape[1] for r in runs)
        pad = lambda a: np.pad(a, ((0, 0), (0, k_all - a.shape[1])))  # noqa: E731
        return np.concatenate([pad(r[2]) for r in runs]), np.concatenate([pad(r[3]) for r in runs])

    k = int(mask.sum(axis=1).max())
    idx, valid = concat(admm_qp._pattern_row_runs(pat, k))
    chex.assert_shape((idx, valid), (m, k))
    check(idx, valid, [np.flatnonzero(r) for r in mask])
    counts = mask.sum(axis=0)
    heavy, hrows, hvalid, runs = admm_qp._pattern_column_runs(pat, int(np.sort(counts)[::-1][1:].max()), 1)
    assert list(heavy) == [2]
    check(hrows, hvalid, [np.flatnonzero(mask[:, 2])])
    rows, valid = concat(runs)
    chex.assert_shape(rows, (n, rows.shape[1]))
    check(rows, valid, [[] if j == 2 else np.flatnonzero(mask[:, j]) for j in range(n)])
    h = n - t
    one_tail = mask.copy()
    one_tail[:, h:] = False
    for i in range(m):  # at most one tail variable a row, as the tail elimination needs
        one_tail[i, h + i % t] = mask[i, h:].any()
    tp = admm_qp.SparsityPattern.from_mask(one_tail)
    want = [sorted({j for i in range(m) if one_tail[i, h + v] for j in np.flatnonzero(one_tail[i, :h])})
            for v in range(t)]
    kt = max(len(w) for w in want)
    cols, valid = admm_qp._pattern_tail(tp, t, kt)
    chex.assert_shape((cols, valid), (t, kt))
    check(cols, valid, want)
    fanin = admm_qp._pattern_fanin(tp, t, kt)
    assert 1 <= len(fanin) <= admm_qp._MAX_RUNS
    tails, pos, fvalid = (np.concatenate([np.pad(r[i], ((0, 0), (0, max(q[1].shape[1] for q in fanin) - r[i].shape[1])))
                                          for r in fanin]) for i in range(3))
    chex.assert_shape((tails, pos, fvalid), (h, pos.shape[1]))
    for j in range(h):
        got = sorted(int(p) for p in pos[j][fvalid[j]])
        assert got == sorted(v * kt + s for v in range(t) for s in range(kt) if valid[v, s] and cols[v, s] == j), j
        assert list(tails[j][fvalid[j]]) == [p // kt for p in pos[j][fvalid[j]]], j
    with pytest.raises(ValueError, match="more than"):
        admm_qp._pattern_row_runs(pat, k - 1)


def test_pattern_runs_cover_every_row_and_multiply_exactly():
    """The run forms of a pattern (consecutive rows, each run with its own slot count, merged down to
    _MAX_RUNS): the runs tile the rows in order, hold each row's pattern entries, and the products
    Â x and Âᵀ y built on them (rows and columns, the dense columns apart) equal the dense ones, under jit."""
    rng = np.random.default_rng(59)
    m, n = 60, 12
    counts = rng.integers(0, 6, size=m)  # blocks of rows with different counts, more runs than _MAX_RUNS
    mask = np.zeros((m, n), bool)
    for i, c in enumerate(np.repeat(counts[::3], 3)[:m]):
        mask[i, rng.choice(n, size=c, replace=False)] = True
    mask[:, 4] = True  # a dense column
    pat = admm_qp.SparsityPattern.from_mask(mask)
    k = int(mask.sum(axis=1).max())
    runs = admm_qp._pattern_row_runs(pat, k)
    assert 1 < len(runs) <= admm_qp._MAX_RUNS
    assert runs[0][0] == 0 and runs[-1][1] == m and all(a[1] == b[0] for a, b in zip(runs, runs[1:]))
    for a, b, idx, valid in runs:
        chex.assert_shape((idx, valid), (b - a, idx.shape[1]))
        for i in range(a, b):
            assert list(idx[i - a][valid[i - a]]) == list(np.flatnonzero(mask[i])), i
    assert sum((b - a) * idx.shape[1] for a, b, idx, _ in runs) < m * k  # less padding than one k-slot form
    (one,) = admm_qp._pattern_row_runs(pat, k, 1)  # pattern_row_runs=1: one k-slot form over every row
    chex.assert_shape((one[2], one[3]), (m, k))
    assert one[:2] == (0, m) and all(list(one[2][i][one[3][i]]) == list(np.flatnonzero(mask[i])) for i in range(m))
    heavy, hrows, hvalid, cruns = admm_qp._pattern_column_runs(pat, m, 1)
    assert list(heavy) == [4] and list(hrows[0][hvalid[0]]) == list(range(m))
    A = np.where(mask, rng.normal(size=(m, n)), 0.0)
    x, y = rng.normal(size=n), rng.normal(size=m)

    @jax.jit
    def products(A, x, y):
        vals, idx = admm_qp._gather_runs(A, runs)
        cvals, cidx = admm_qp._gather_runs(A.T, cruns)
        hv = admm_qp._gather_pattern(A.T[heavy], hrows, hvalid)[0]
        ATy = admm_qp._ell_mul(cvals, cidx, y).at[heavy].add(admm_qp._ell_mul(hv, hrows, y))
        return admm_qp._ell_mul(vals, idx, x), ATy

    Ax, ATy = products(A, x, y)
    chex.assert_shape((Ax, ATy), [(m,), (n,)])
    np.testing.assert_allclose(np.asarray(Ax), A @ x, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ATy), A.T @ y, rtol=1e-5, atol=1e-5)


def test_pattern_scaling_equals_dense_and_gram_matches_brute_force(x64):
    """With a sparsity pattern the Ruiz passes read |A| by row and by column (the fullest columns apart)
    and ``M = ÂᵀWÂ`` is summed over each entry's shared rows alone: the static forms hold exactly the
    pattern's entries (against NumPy loops); the scalings D, E, c equal the dense passes' bit for bit
    (float32 and float64, under jit); M matches the dense product (float32) and NumPy's (float64), and is
    exactly symmetric."""
    rng = np.random.default_rng(61)
    m, n = 40, 11
    mask = rng.random((m, n)) < 0.2
    mask[:, [3, 7]] = rng.random((m, 2)) < 0.9  # two full columns (the heavy ones)
    mask[5] = False  # an empty row
    mask[:, 9] = False  # an empty column
    pat = admm_qp.SparsityPattern.from_mask(mask)
    (r_idx, r_ok), (c_idx, c_ok), (heavy, (h_idx, h_ok)) = admm_qp._pattern_equilibration_forms(pat)
    chex.assert_shape((r_idx, r_ok), (m, int(mask.sum(axis=1).max())))
    chex.assert_equal_shape((c_idx, c_ok))
    assert sorted(heavy.tolist()) == [3, 7]
    for i in range(m):
        assert list(r_idx[i][r_ok[i]]) == list(np.flatnonzero(mask[i])), i
    for j in range(n):
        assert list(c_idx[j][c_ok[j]]) == ([] if j in heavy else list(np.flatnonzero(mask[:, j]))), j
    for s, j in enumerate(heavy):
        assert list(h_idx[s][h_ok[s]]) == list(np.flatnonzero(mask[:, j]))
    groups, where = admm_qp._pattern_gram(pat)
    chex.assert_shape(where, (n, n))
    assert len(groups) <= admm_qp._MAX_GRAM_GROUPS
    sums = {}
    for rows, a, b, valid in groups:
        for r in range(rows.shape[0]):
            sums[(int(a[r, 0]), int(b[r, 0]))] = list(rows[r][valid[r]])
    assert sums == {(a, b): list(np.flatnonzero(mask[:, a] & mask[:, b])) for a in range(n) for b in range(a, n)
                    if (mask[:, a] & mask[:, b]).any()}
    A = np.where(mask, rng.normal(size=(m, n)) * 10.0 ** rng.uniform(-2, 2, (m, n)), 0.0)
    x0 = rng.normal(size=n)
    P, q, l, u = np.diag(rng.uniform(0.1, 2.0, n)), rng.normal(size=n), A @ x0 - 1.0, A @ x0 + 1.0
    l[:4] = u[:4] = A[:4] @ x0  # equality rows: other ρ weights
    u[6] = np.inf
    row_scale = rng.uniform(0.5, 2.0, m)
    dense, patterned = ADMMSettings(), ADMMSettings(sparsity_pattern=pat)
    for dtype in (np.float32, np.float64):
        data = [jnp.asarray(a, dtype) for a in (P, q, A, l, u)]
        out = [jax.jit(lambda *a, s=s: admm_qp._scale(*a, s, jnp.asarray(row_scale, dtype)))(*data)
               for s in (dense, patterned)]
        chex.assert_shape((out[1].D, out[1].E, out[1].M), [(n,), (m,), (n, n)])
        for name in ("D", "E", "c"):
            np.testing.assert_array_equal(np.asarray(getattr(out[1], name)), np.asarray(getattr(out[0], name)),
                                          err_msg=f"{name} {dtype.__name__}")
        M = np.asarray(out[1].M)
        np.testing.assert_array_equal(M, M.T)
        As, w = (np.asarray(out[1].A, np.float64), np.asarray(out[1].rho_w, np.float64))
        rtol = 1e-5 if dtype == np.float32 else 1e-13
        np.testing.assert_allclose(M, As.T @ (w[:, None] * As), rtol=rtol, atol=rtol * np.abs(M).max())
        np.testing.assert_allclose(M, np.asarray(out[0].M), rtol=rtol, atol=rtol * np.abs(M).max())
        assert np.all(M[~((mask.T.astype(int) @ mask) > 0)] == 0)
    # a full pattern keeps the dense product (the gathers would not pay)
    full = admm_qp.SparsityPattern.from_mask(np.ones((m, n), bool))
    assert admm_qp._pattern_gram(full) is None
    data = [jnp.asarray(a) for a in (P, q, A, l, u)]
    out = [jax.jit(lambda *a, s=s: admm_qp._scale(*a, s))(*data) for s in (dense, ADMMSettings(sparsity_pattern=full))]
    for name in ("D", "E", "c", "M"):
        np.testing.assert_array_equal(np.asarray(getattr(out[1], name)), np.asarray(getattr(out[0], name)), err_msg=name)


def tail_qp(rng, h, t, m, k):
    """A random feasible QP whose last t variables form a diagonal tail (P's tail block diagonal and
    PSD, one tail variable per row at most) and couple to at most k head variables each."""
    n = h + t
    M = rng.normal(size=(h, h))
    P = np.zeros((n, n))
    P[:h, :h] = M @ M.T / h + 0.1 * np.eye(h)
    P[h:, h:] = np.diag(rng.uniform(0.0, 1.0, t) * (rng.random(t) < 0.5))  # zero (slack-like) or not
    heads = [rng.choice(h, size=int(rng.integers(1, k + 1)), replace=False) for _ in range(t)]
    A = np.zeros((m, n))
    for i in range(m):
        j = int(rng.integers(-1, t))
        cols = heads[j] if j >= 0 else rng.choice(h, size=2, replace=False)
        sub = rng.choice(cols, size=int(rng.integers(1, cols.size + 1)), replace=False)
        A[i, sub] = rng.normal(size=sub.size)
        if j >= 0:
            A[i, h + j] = rng.normal()
    x0 = rng.normal(size=n)
    z0 = A @ x0
    l = z0 - rng.uniform(0.0, 1.0, m)
    u = z0 + rng.uniform(0.0, 1.0, m)
    u[rng.random(m) < 0.2] = np.inf
    e = rng.random(m) < 0.1
    l[e] = u[e] = z0[e]
    return P, rng.normal(size=n), A, l, u


def test_tail_factor_solves_the_linear_system(x64):
    """The eliminated-tail factor (Schur complement of the diagonal tail) solves K x = b as numpy does,
    with the coupling dense or compressed to its k largest entries per tail variable."""
    rng = np.random.default_rng(41)
    h, t, k = 9, 6, 3
    P, q, A, l, u = tail_qp(rng, h, t, 25, k)
    settings = ADMMSettings(tail_elimination=True, tail_coupling_nnz=k)
    data = [jnp.asarray(a) for a in admm_qp._prepare(P, q, A, l, u, None)[:5]]
    sc = admm_qp._scale(*data, settings)
    K = np.asarray(sc.P + 1e-6 * np.eye(h + t) + 0.3 * sc.M)
    b = rng.normal(size=h + t)
    # (and the coupling at the static indices of a sparsity pattern: A's own, with two extra entries)
    mask = A != 0
    mask[0, :2] = True
    pattern = admm_qp.SparsityPattern.from_mask(mask)
    kp = int(((mask[:, h:].T.astype(int) @ mask[:, :h]) > 0).sum(axis=1).max())
    sc_p = admm_qp._scale(*data, dataclasses.replace(settings, tail_coupling_nnz=kp, sparsity_pattern=pattern), tail=t)
    chex.assert_shape((sc_p.tail_cols, sc_p.tail_valid), ((t, kp), (t, kp)))
    for nnz, s in ((0, sc), (k, sc), (kp, sc_p)):
        F = jax.jit(lambda s, nnz=nnz: admm_qp._factor(s, 0.3, 1e-6, "inverse", t, nnz))(s)
        chex.assert_shape(F.S_inv, (h, h))
        chex.assert_shape(F.coupling, (t, nnz if nnz else h))
        x = jax.jit(lambda F, b, s=s: admm_qp._factor_solve(F, b, "inverse", s))(F, b)
        chex.assert_shape(x, (h + t,))
        np.testing.assert_allclose(np.asarray(x), np.linalg.solve(K, b), rtol=1e-9, atol=1e-10)


@pytest.mark.timeout(300)
def test_tail_elimination_matches_full_inverse_and_reference(x64):
    """tail_elimination with num_tail = t solves the same QPs as the full K⁻¹ (iterate for iterate; with a
    pattern, its row form in runs or in one) and as Clarabel, batched under jit + vmap with traced data;
    a concrete QP that contradicts the
    tail structure is refused."""
    rng = np.random.default_rng(43)
    h, t, m, k = 10, 5, 24, 3
    probs = [tail_qp(rng, h, t, m, k) for _ in range(6)]
    batch = [np.stack(a) for a in zip(*probs)]
    tight = ADMMSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polish=False)
    # every compressed form at the static indices of one pattern for the batch (the union of its
    # non-zeros, so each problem's A has zeros in it), slot counts from the union
    union = np.any(batch[2] != 0, axis=0)
    pattern = admm_qp.SparsityPattern.from_mask(union)
    col_counts = np.sort(union.sum(axis=0))[::-1]
    pattern_settings = dataclasses.replace(
        tight, tail_elimination=True, sparsity_pattern=pattern, sparse_row_nnz=int(union.sum(axis=1).max()),
        sparse_col_nnz=int(col_counts[2]), dense_columns=2,
        tail_coupling_nnz=int(((union[:, h:].T.astype(int) @ union[:, :h]) > 0).sum(axis=1).max()))
    out = {}
    for name, s, nt in (
        ("full", tight, 0),
        ("dense", dataclasses.replace(tight, tail_elimination=True), t),
        ("k", dataclasses.replace(tight, tail_elimination=True, tail_coupling_nnz=k, sparse_row_nnz=4), t),
        ("pattern", pattern_settings, t),
        ("pattern, one row run", dataclasses.replace(pattern_settings, pattern_row_runs=1), t),
        ("pattern, dense block", dataclasses.replace(pattern_settings, pattern_dense_block=True), t),
    ):
        out[name] = jax.jit(jax.vmap(lambda *a, s=s, nt=nt: solve_qp(*a, settings=s, num_tail=nt)))(*batch)
        chex.assert_shape(out[name].x, (6, h + t))
        chex.assert_shape(out[name].y, (6, m))
        assert np.all(np.asarray(out[name].status) == admm_qp.SOLVED), name
    for name in ("dense", "k", "pattern", "pattern, one row run", "pattern, dense block"):
        np.testing.assert_array_equal(np.asarray(out[name].iterations), np.asarray(out["full"].iterations))
        np.testing.assert_allclose(np.asarray(out[name].x), np.asarray(out["full"].x), rtol=1e-7, atol=1e-7)
    for i, p in enumerate(probs):
        xr, fr, st = clarabel_solve(*p)
        assert st == "Solved"
        assert np.abs(np.asarray(out["k"].x[i]) - xr).max() <= 1e-6 * max(1.0, np.abs(xr).max())
    # one QP, sequential rule and the unrolled differentiation take the same path
    P, q, A, l, u = probs[0]
    one = dataclasses.replace(tight, tail_elimination=True, tail_coupling_nnz=k, batching="sequential")
    np.testing.assert_allclose(np.asarray(solve_qp(P, q, A, l, u, settings=one, num_tail=t).x),
                               np.asarray(out["full"].x[0]), rtol=1e-7, atol=1e-7)
    unrolled = dataclasses.replace(tight, differentiation="unroll", max_iter=50, tail_elimination=True)
    g = jax.grad(lambda q, s: jnp.sum(solve_qp(P, q, A, l, u, settings=s, num_tail=t).x ** 2))
    g_tail, g_full = np.asarray(g(q, unrolled)), np.asarray(g(q, dataclasses.replace(unrolled, tail_elimination=False)))
    assert np.all(np.isfinite(g_tail)) and np.abs(g_tail).max() > 1e-3 and np.isinf(u).any()
    np.testing.assert_allclose(g_tail, g_full, rtol=1e-8, atol=1e-10)
    # bad input
    on = dataclasses.replace(tight, tail_elimination=True)
    A2 = A.copy()
    A2[0, h:h + 2] = 1.0
    with pytest.raises(ValueError, match="two tail variables"):
        solve_qp(P, q, A2, l, u, settings=on, num_tail=t)
    P2 = P.copy()
    P2[h, h + 1] = P2[h + 1, h] = 0.01
    P2[h, h] = P2[h + 1, h + 1] = 1.0
    with pytest.raises(ValueError, match="not diagonal"):
        solve_qp(P2, q, A, l, u, settings=on, num_tail=t)
    with pytest.raises(ValueError, match="couples to"):
        solve_qp(P, q, A, l, u, settings=dataclasses.replace(on, tail_coupling_nnz=1), num_tail=t)
    for bad in (-1, h + t, 2.5, True, "3"):
        with pytest.raises(ValueError, match="num_tail"):
            solve_qp(P, q, A, l, u, settings=on, num_tail=bad)
    # the batched entry point checks a concrete batch before tracing
    bad_batch = [np.stack([a, b]) for a, b in zip((P, q, A2, l, u), probs[1])]
    with pytest.raises(ValueError, match="two tail variables"):
        admm_qp.solve_qp_batch(*bad_batch, settings=on, num_tail=t)
    with pytest.raises(ValueError, match="tail_elimination"):
        ADMMSettings(tail_elimination=True, linear_solver="cholesky")
    with pytest.raises(ValueError, match="tail_coupling_nnz"):
        ADMMSettings(tail_coupling_nnz=-1)
    # a sparsity pattern: a concrete A outside it, of another shape, or with a row over the slots
    with pytest.raises(ValueError, match="outside its sparsity_pattern"):
        solve_qp(P, q, np.where(union, 0.0, 1.0) + A, l, u, settings=pattern_settings, num_tail=t)
    with pytest.raises(ValueError, match="shape"):
        solve_qp(P, q, A, l, u, num_tail=t, settings=dataclasses.replace(
            pattern_settings, sparsity_pattern=admm_qp.SparsityPattern.from_mask(union[1:])))
    with pytest.raises(ValueError, match="more than"):
        jax.jit(lambda A: solve_qp(P, q, A, l, u, num_tail=t, settings=dataclasses.replace(
            pattern_settings, sparse_row_nnz=pattern_settings.sparse_row_nnz - 1)).x)(A)
    for bad in (dict(sparsity_pattern=union), dict(sparsity_pattern="rows")):
        with pytest.raises(ValueError, match="sparsity_pattern"):
            ADMMSettings(**bad)
    with pytest.raises(ValueError, match="outside"):
        admm_qp.SparsityPattern((2, 3), ((0, 3), ()))
    with pytest.raises(ValueError, match="rows"):
        admm_qp.SparsityPattern((2, 3), ((0,),))


@pytest.mark.timeout(400)
def test_batch_minor_layout_matches_batch_major_and_reference(x64, monkeypatch):
    """vmap_layout="batch_minor" (the batch last inside the iterations and the segment's products, at a
    pattern's static indices) solves a batch as the batch-major loop does: the same iterations and, to
    rounding, the same iterates, for the full inverse (refined), the tail factor with dense coupling
    (unrefined) and with compressed coupling, the dense columns as a block or as pattern entries (one with
    more slots than are summed one by one), the row form in runs or in one, compaction and
    refactor_fraction; against Clarabel; its implicit gradient under vmap as the batch-major one; bad
    settings refused."""
    rng = np.random.default_rng(47)
    h, t, m, k = 10, 5, 24, 3
    probs = []
    for _ in range(6):
        P, q, A, l, u = tail_qp(rng, h, t, m, k)
        A[:, 0] = np.where(A[:, 0] == 0, rng.normal(size=m), A[:, 0])  # a full column: 24 > _BM_UNROLL slots
        z0 = A @ rng.normal(size=h + t)
        probs.append((P, q, A, np.minimum(l, z0), np.maximum(u, z0)))
    batch = [np.stack(a) for a in zip(*probs)]
    union = np.any(batch[2] != 0, axis=0)
    assert union[:, 0].sum() > admm_qp._BM_UNROLL
    col_counts = np.sort(union.sum(axis=0))[::-1]
    base = ADMMSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polish=False, batching="vmap",
                        sparsity_pattern=admm_qp.SparsityPattern.from_mask(union),
                        sparse_row_nnz=int(union.sum(axis=1).max()), sparse_col_nnz=int(col_counts[2]),
                        dense_columns=2)
    coupling = int(((union[:, h:].T.astype(int) @ union[:, :h]) > 0).sum(axis=1).max())
    calls = []
    real = admm_qp._bm_ell_mul
    monkeypatch.setattr(admm_qp, "_bm_ell_mul", lambda *a: calls.append(1) or real(*a))
    cases = (
        ("full inverse, refined, dense block", dict(pattern_dense_block=True), 0),
        ("tail, dense coupling, one row run, unrefined",
         dict(tail_elimination=True, pattern_row_runs=1, inverse_refinement=False), t),
        ("tail, compressed coupling, compaction, refactor_fraction",
         dict(tail_elimination=True, tail_coupling_nnz=coupling, compaction=(0.5, 0.25), refactor_fraction=0.34), t),
    )
    for name, over, nt in cases:
        major = dataclasses.replace(base, **over)
        minor = dataclasses.replace(major, vmap_layout="batch_minor")
        out = {}
        for layout, s in (("major", major), ("minor", minor)):
            calls.clear()
            out[layout] = jax.jit(jax.vmap(lambda *a, s=s, nt=nt: solve_qp(*a, settings=s, num_tail=nt)))(*batch)
            assert bool(calls) == (layout == "minor"), name  # the batch-minor rules ran, and only there
        sol = out["minor"]
        chex.assert_shape(sol.x, (6, h + t))
        chex.assert_shape(sol.y, (6, m))
        assert np.all(np.asarray(sol.status) == admm_qp.SOLVED), name
        np.testing.assert_array_equal(np.asarray(sol.iterations), np.asarray(out["major"].iterations), err_msg=name)
        np.testing.assert_allclose(np.asarray(sol.x), np.asarray(out["major"].x), rtol=1e-8, atol=1e-8, err_msg=name)
        np.testing.assert_allclose(np.asarray(sol.y), np.asarray(out["major"].y), rtol=1e-8, atol=1e-8, err_msg=name)
    for i, p in enumerate(probs):
        xr, _, st = clarabel_solve(*p)
        assert st == "Solved"
        assert np.abs(np.asarray(sol.x[i]) - xr).max() <= 1e-6 * max(1.0, np.abs(xr).max())
    # one problem (no vmap): the plain iteration, the same solve
    one = jax.jit(lambda *a: solve_qp(*a, settings=minor, num_tail=t))(*probs[0])
    np.testing.assert_allclose(np.asarray(one.x), np.asarray(sol.x[0]), rtol=1e-8, atol=1e-8)
    # the implicit gradient under vmap
    loose = dict(eps_abs=1e-7, eps_rel=1e-7)
    f = lambda s, q, P, A, l, u: jnp.sum(solve_qp(P, q, A, l, u, settings=s, num_tail=t).x ** 2)  # noqa: E731
    grads = [jax.jit(jax.vmap(jax.grad(functools.partial(f, dataclasses.replace(s, **loose)))))(
        batch[1], batch[0], *batch[2:]) for s in (major, minor)]
    chex.assert_shape(grads[1], (6, h + t))
    np.testing.assert_allclose(np.asarray(grads[1]), np.asarray(grads[0]), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="vmap_layout"):
        ADMMSettings(vmap_layout="minor")
    P, q, A, l, u = probs[0]
    for bad in (dict(), dict(sparsity_pattern=base.sparsity_pattern), dict(sparsity_pattern=base.sparsity_pattern,
                                                                          sparse_row_nnz=8)):
        with pytest.raises(ValueError, match="batch_minor"):
            solve_qp(P, q, A, l, u, settings=ADMMSettings(vmap_layout="batch_minor", **bad))


@pytest.mark.timeout(400)
def test_active_rho_scale_keeps_the_solution(x64, random_batches, monkeypatch):
    """active_rho_scale (steps ×s on the rows at a bound, ×1/s on the other inequality rows, refactorised
    when the guess changes) changes the iterates, not the solution: 32 random QPs (padded with free rows)
    match Clarabel to 1e-4 and satisfy the KKT conditions at the default tolerance, batched by lax.map and
    by vmap alike; on tail-structured QPs with a sparsity pattern, the steps' M = ÂᵀWÂ from the pattern's
    gathers gives the iterations of the dense product, the batch-minor layout (with compaction and
    refactor_fraction) those of the batch-major loop, the eliminated tail those of the full inverse, and
    Clarabel's solution to 1e-6; the implicit gradient is the one without it; the unrolled solve
    refactorises too; bad values are refused."""
    batch, refs, sizes = random_batches[0]
    B = 32
    batch, refs, sizes = tuple(a[:B] for a in batch), refs[:B], sizes[:B]
    N, m = batch[1].shape[1], batch[2].shape[1]
    on = ADMMSettings(active_rho_scale=30.0)
    base = _batched_solver(ADMMSettings())(*batch)
    for strategy in ("map", "vmap"):
        sol = jax.jit(lambda *a, st=strategy: admm_qp.solve_qp_batch(*a, settings=on, strategy=st))(*batch)
        chex.assert_shape(sol.x, (B, N))
        chex.assert_shape(sol.y, (B, m))
        chex.assert_shape(sol.iterations, (B,))
        assert np.all(np.asarray(sol.status) == admm_qp.SOLVED), strategy
        _check_against_reference(sol, refs, sizes, 1e-4)
        _check_kkt(batch, sol)
        # the activity factors reach the iteration
        assert np.any(np.asarray(sol.iterations) != np.asarray(base.iterations)), strategy
    # every factorisation of the solve builds M from the activity factors (a spy on the gram)
    grams = []
    real_gram = admm_qp._gram
    monkeypatch.setattr(admm_qp, "_gram", lambda A, w, p: grams.append(1) or real_gram(A, w, p))
    rng = np.random.default_rng(53)
    h, t, k = 10, 5, 3
    mt = 24
    probs = []
    for _ in range(6):
        P, q, A, l, u = tail_qp(rng, h, t, mt, k)
        probs.append((P, q, A, l, u))
    tb = [np.stack(a) for a in zip(*probs)]
    union = np.any(tb[2] != 0, axis=0)
    col_counts = np.sort(union.sum(axis=0))[::-1]
    coupling = int(((union[:, h:].T.astype(int) @ union[:, :h]) > 0).sum(axis=1).max())
    tight = ADMMSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polish=False, batching="vmap",
                         active_rho_scale=30.0)
    pattern = dataclasses.replace(tight, sparsity_pattern=admm_qp.SparsityPattern.from_mask(union),
                                  sparse_row_nnz=int(union.sum(axis=1).max()), sparse_col_nnz=int(col_counts[2]),
                                  dense_columns=2)
    cases = {
        "dense": (tight, 0),
        "pattern": (pattern, 0),
        "pattern, tail": (dataclasses.replace(pattern, tail_elimination=True, tail_coupling_nnz=coupling), t),
        "pattern, tail, batch-minor": (dataclasses.replace(
            pattern, tail_elimination=True, tail_coupling_nnz=coupling, vmap_layout="batch_minor",
            compaction=(0.5, 0.25), refactor_fraction=0.34), t),
    }
    out = {}
    for name, (st, nt) in cases.items():
        grams.clear()
        out[name] = jax.jit(jax.vmap(lambda *a, st=st, nt=nt: solve_qp(*a, settings=st, num_tail=nt)))(*tb)
        chex.assert_shape(out[name].x, (6, h + t))
        assert len(grams) >= 2, name  # _scale's M and the factorisations' own
        assert np.all(np.asarray(out[name].status) == admm_qp.SOLVED), name
    for name in cases:
        np.testing.assert_array_equal(np.asarray(out[name].iterations), np.asarray(out["dense"].iterations),
                                      err_msg=name)
        np.testing.assert_allclose(np.asarray(out[name].x), np.asarray(out["dense"].x), rtol=1e-7, atol=1e-7,
                                   err_msg=name)
    for i, p in enumerate(probs):
        xr, _, st = clarabel_solve(*p)
        assert st == "Solved"
        assert np.abs(np.asarray(out["pattern, tail, batch-minor"].x[i]) - xr).max() <= 1e-6 * max(1.0, np.abs(xr).max())
    # the solution's implicit gradient does not depend on the path to it
    P, q, A, l, u = probs[0]
    loose = dict(eps_abs=1e-8, eps_rel=1e-8, batching="sequential")
    g = jax.grad(lambda q, s: jnp.sum(solve_qp(P, q, A, l, u, settings=s).x ** 2))
    g_on = g(q, dataclasses.replace(tight, **loose))
    g_off = g(q, dataclasses.replace(tight, active_rho_scale=1.0, **loose))
    chex.assert_shape(g_on, (h + t,))
    np.testing.assert_allclose(np.asarray(g_on), np.asarray(g_off), rtol=1e-5, atol=1e-7)
    # unrolled: the segments refactorise with the activity factors too (gradient finite, solution right)
    unrolled = dataclasses.replace(tight, differentiation="unroll", max_iter=400)
    grams.clear()
    x_u = solve_qp(P, q, A, l, u, settings=unrolled).x
    assert len(grams) >= 2
    assert np.abs(np.asarray(x_u) - np.asarray(out["dense"].x[0])).max() <= 1e-5
    assert np.all(np.isfinite(np.asarray(g(q, unrolled))))
    for bad in (0.5, 0.0, float("nan"), float("inf"), True, "30"):
        with pytest.raises(ValueError, match="active_rho_scale"):
            ADMMSettings(active_rho_scale=bad)


def test_accelerator_overrides_apply_off_the_cpu_only(monkeypatch):
    """ADMMSettings.accelerator_overrides replace fields when the default backend is not the CPU
    (resolved at trace time): on the CPU a solve is unchanged; with the backend reported as "gpu" the
    overridden iteration cap is what the solve runs with (and the result equals the explicit settings)."""
    rng = np.random.default_rng(8)
    P, q, A, l, u = (jnp.asarray(a) for a in random_qp(rng, 10, 16, inf_frac=0.1))
    tight = ADMMSettings(eps_abs=1e-5, eps_rel=1e-5, polish=False)
    over = dataclasses.replace(tight, accelerator_overrides={"max_iter": 25, "inverse_refinement": False})
    assert over.accelerator_overrides == (("inverse_refinement", False), ("max_iter", 25))
    assert over.for_backend() is over  # this machine's backend is the CPU
    cpu = jax.jit(lambda *a: solve_qp(*a, settings=over))(P, q, A, l, u)
    assert int(cpu.status) == admm_qp.SOLVED and int(cpu.iterations) > 25
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    resolved = over.for_backend()
    assert resolved == dataclasses.replace(tight, max_iter=25, inverse_refinement=False)
    gpu = jax.jit(lambda *a: solve_qp(*a, settings=over))(P, q, A, l, u)
    ref = jax.jit(lambda *a: solve_qp(*a, settings=resolved))(P, q, A, l, u)
    chex.assert_shape(gpu.x, (10,))
    assert int(gpu.status) == admm_qp.MAX_ITER and int(gpu.iterations) == 25
    np.testing.assert_array_equal(np.asarray(gpu.x), np.asarray(ref.x))
    assert ADMMSettings(accelerator_overrides=(("max_iter", 25), ("inverse_refinement", False))) == over.__class__(
        accelerator_overrides={"inverse_refinement": False, "max_iter": 25})  # stored sorted: one hash per content
    for bad, msg in (({"nope": 1}, "not an ADMMSettings field"), ({"alpha": 2.5}, "alpha"), (3, "pairs"),
                     ((("max_iter", 5), ("max_iter", 6)), "twice")):
        with pytest.raises(ValueError, match=msg):
            ADMMSettings(accelerator_overrides=bad)


@pytest.mark.parametrize("batching, rules", [("vmap", {}), ("sequential", {}),
                                             ("vmap", {"refactor_fraction": 0.5, "compaction": (0.5,)})])
def test_every_product_runs_at_full_precision_off_the_cpu(monkeypatch, jaxpr_eqns, batching, rules):
    """Traced as for a GPU (the default backend reported as "gpu"), every matrix product of a batched
    float32 solve is at ``Precision.HIGHEST`` (a GPU would otherwise run it in TF32, a 10-bit
    mantissa), also where ``jax.vmap`` reaches the solve through ``jax.jit`` and so batches it only
    after ``solve_qp`` has returned: the custom batching rules (the refactorisation of ``vmap`` with
    its gathered form, the compacted loops, the sequential loop) are traced then, outside
    ``solve_qp``'s precision scope."""
    rng = np.random.default_rng(61)
    h, t, m, k = 8, 4, 18, 3
    batch = [np.stack(a).astype(np.float32) for a in zip(*[tail_qp(rng, h, t, m, k) for _ in range(3)])]
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    settings = ADMMSettings(batching=batching, max_iter=50, accelerator_overrides={
        "tail_elimination": True, "tail_coupling_nnz": k, "sparse_row_nnz": 4, "inverse_refinement": False, **rules})
    solve = jax.jit(lambda *a: solve_qp(*a, settings=settings, num_tail=t))
    jaxpr = jax.make_jaxpr(jax.vmap(solve))(*batch).jaxpr
    dots = [e for e in jaxpr_eqns(jaxpr) if e.primitive.name == "dot_general"]
    assert len(dots) >= 8  # the products of scaling, iteration, factorisation and residuals
    coarse = [(str(e.params["precision"]), [str(v.aval) for v in e.invars]) for e in dots
              if e.params["precision"] != (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)]
    assert not coarse, coarse


def test_float32_follows_inputs_and_warm_start():
    rng = np.random.default_rng(5)
    P, q, A, l, u = random_qp(rng, 12, 20, inf_frac=0.1)
    args = [jnp.asarray(a, jnp.float32) for a in (P, q, A, l, u)]
    solve = jax.jit(lambda init, *a: solve_qp(*a, init=init))
    n, m = len(q), len(l)
    cold = QPInit(jnp.zeros(n, jnp.float32), jnp.zeros(m, jnp.float32), jnp.zeros(m, jnp.float32), jnp.float32(0.1))
    sol = solve(cold, *args)
    assert sol.x.dtype == jnp.float32 and sol.y.dtype == jnp.float32
    assert int(sol.status) == admm_qp.SOLVED
    xr, fr, _ = clarabel_solve(P, q, A, l, u)
    assert np.abs(np.asarray(sol.x) - xr).max() <= 2e-3 * max(1.0, np.abs(xr).max())
    # warm start from the solution: converges in the first segment
    warm = solve(QPInit(sol.x, sol.z, sol.y, sol.rho), *args)
    assert int(warm.status) == admm_qp.SOLVED
    assert int(warm.iterations) <= ADMMSettings().check_every < int(sol.iterations)


# ----------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------
def test_bad_inputs_raise():
    P, q, A, l, u = np.eye(3), np.ones(3), np.ones((2, 3)), -np.ones(2), np.ones(2)
    with pytest.raises(ValueError, match="square"):
        solve_qp(np.ones((3, 2)), q, A, l, u)
    with pytest.raises(ValueError, match="q must have shape"):
        solve_qp(P, np.ones(4), A, l, u)
    with pytest.raises(ValueError, match="A must have shape"):
        solve_qp(P, q, np.ones((2, 4)), l, u)
    with pytest.raises(ValueError, match="l and u"):
        solve_qp(P, q, A, -np.ones(3), u)
    with pytest.raises(ValueError, match="l > u"):
        solve_qp(P, q, A, np.array([2.0, -1.0]), u)
    with pytest.raises(ValueError, match="NaN"):
        solve_qp(P, np.array([1.0, np.nan, 0.0]), A, l, u)
    with pytest.raises(ValueError, match="NaN"):
        solve_qp(P, q, A, np.array([np.nan, -1.0]), u)
    with pytest.raises(ValueError, match="NaN or inf"):
        solve_qp(P * np.inf, q, A, l, u)
    with pytest.raises(ValueError, match="positive semi-definite"):
        solve_qp(np.diag([1.0, -1.0, 1.0]), q, A, l, u)
    with pytest.raises(ValueError, match="init shapes"):
        solve_qp(P, q, A, l, u, init=QPInit(np.zeros(2), np.zeros(2), np.zeros(2)))
    with pytest.raises(ValueError, match="rho_row_scale must have shape"):
        solve_qp(P, q, A, l, u, rho_row_scale=np.ones(3))
    for bad in (np.array([1.0, 0.0]), np.array([1.0, np.inf]), np.array([-1.0, 1.0])):
        with pytest.raises(ValueError, match="finite and positive"):
            solve_qp(P, q, A, l, u, rho_row_scale=bad)
    for bad in (dict(alpha=2.0), dict(eps_abs=-1.0), dict(max_iter=0), dict(rho=0.0),
                dict(check_every=0), dict(differentiation="magic"), dict(eps_abs=0.0, eps_rel=0.0),
                dict(pattern_row_runs=0), dict(pattern_row_runs=True), dict(pattern_dense_block=1),
                dict(refactor_fraction=0.0), dict(refactor_fraction=1.5), dict(refactor_fraction=True),
                dict(compaction=(1.0,)), dict(compaction=(0.0,)), dict(compaction=0.5), dict(compaction=(True,)),
                dict(compaction=("half",))):
        with pytest.raises(ValueError):
            ADMMSettings(**bad)


def test_traced_non_convex_is_reported():
    """Under jit a non-PSD P cannot raise; it is reported as NON_CONVEX."""
    P = jnp.diag(jnp.array([1.0, -1.0, 1.0]))
    q, A, l, u = jnp.ones(3), jnp.eye(3), -jnp.ones(3), jnp.ones(3)
    sol = jax.jit(solve_qp)(P, q, A, l, u)
    assert int(sol.status) == admm_qp.NON_CONVEX


# ----------------------------------------------------------------------------
# differentiation
# ----------------------------------------------------------------------------
GRAD_SETTINGS = ADMMSettings(eps_abs=1e-10, eps_rel=1e-10, max_iter=20000)


def planted_qp(rng, n, m, n_eq=1):
    """A strictly complementary QP with a known solution (non-degenerate)."""
    M = rng.normal(size=(n, n))
    P = M @ M.T / n + 0.5 * np.eye(n)
    A = rng.normal(size=(m, n))
    x = rng.normal(size=n)
    z = A @ x
    kind = rng.integers(0, 3, size=m)  # 0 inactive, 1 upper active, 2 lower active
    kind[:n_eq] = 3  # equality rows
    n_act = max(1, min(n - 1, m // 3))
    act = np.zeros(m, bool)
    act[: n_act] = True
    kind = np.where(act & (kind == 0), 1, kind)
    kind = np.where(~act & (kind != 0), 0, kind)
    kind[:n_eq] = 3
    y = np.zeros(m)
    l = z - rng.uniform(0.5, 1.5, m)
    u = z + rng.uniform(0.5, 1.5, m)
    up, lo, eq = kind == 1, kind == 2, kind == 3
    y[up] = rng.uniform(0.5, 1.5, up.sum())
    u[up] = z[up]
    y[lo] = -rng.uniform(0.5, 1.5, lo.sum())
    l[lo] = z[lo]
    y[eq] = rng.normal(size=eq.sum())
    l[eq] = u[eq] = z[eq]
    q = -P @ x - A.T @ y
    return P, q, A, l, u, x, y




def _loss(settings, wx, wy):
    def f(P, q, A, l, u):
        s = solve_qp(P, q, A, l, u, settings=settings)
        return jnp.sum(wx * s.x) + jnp.sum(wy * s.y)

    return f


def _weighted_loss(settings):
    """Loss with the weights as arguments, so one compilation serves several tests."""

    def f(P, q, A, l, u, wx, wy):
        s = solve_qp(P, q, A, l, u, settings=settings)
        return jnp.sum(wx * s.x) + jnp.sum(wy * s.y)

    return f


_IMPLICIT_GRAD = jax.jit(jax.vmap(jax.grad(_weighted_loss(GRAD_SETTINGS), argnums=(0, 1, 2, 3, 4)), in_axes=(0, 0, 0, 0, 0, None, None)))


def test_planted_solution_recovered(x64):
    rng = np.random.default_rng(11)
    P, q, A, l, u, x, y = planted_qp(rng, 6, 9)
    sol = jax.jit(lambda *a: solve_qp(*a, settings=GRAD_SETTINGS))(P, q, A, l, u)
    np.testing.assert_allclose(np.asarray(sol.x), x, atol=1e-8)
    np.testing.assert_allclose(np.asarray(sol.y), y, atol=1e-7)


@pytest.mark.timeout(300)
def test_implicit_gradient_vs_finite_differences(x64):
    """Implicit gradients vs central differences on random non-degenerate QPs (vectorised)."""
    rng = np.random.default_rng(12)
    n, m, B = 5, 8, 6
    probs = [planted_qp(rng, n, m)[:5] for _ in range(B)]
    P, q, A, l, u = (np.stack(a) for a in zip(*probs))
    wx, wy = rng.normal(size=n), rng.normal(size=m)
    f = _loss(GRAD_SETTINGS, wx, wy)
    grads = _IMPLICIT_GRAD(P, q, A, l, u, wx, wy)
    chex.assert_shape(grads[0], (B, n, n))
    chex.assert_shape(grads[2], (B, m, n))
    fb = jax.jit(jax.vmap(f))
    h = 1e-6
    names = ["P", "q", "A", "l", "u"]
    for k, arg in enumerate((P, q, A, l, u)):
        g = np.asarray(grads[k])
        # random directions (symmetric for P), all problems at once
        d = rng.normal(size=arg.shape)
        if k == 0:
            d = d + np.swapaxes(d, 1, 2)
        if k in (3, 4):
            # equality rows: moving only one of l = u is a kink (l > u is infeasible);
            # they are checked below by moving both together
            d = np.where(l == u, 0.0, d)
        args_p = [P, q, A, l, u]
        args_m = [P, q, A, l, u]
        args_p[k] = arg + h * d
        args_m[k] = arg - h * d
        fd = (np.asarray(fb(*args_p)) - np.asarray(fb(*args_m))) / (2 * h)
        an = np.sum((g * d).reshape(B, -1), axis=1)
        np.testing.assert_allclose(an, fd, rtol=1e-4, atol=1e-6, err_msg=names[k])
    # equality rows: b = l = u moved together; gradient = ḡ_l + ḡ_u
    eq = l == u
    assert eq.any()
    d = np.where(eq, rng.normal(size=l.shape), 0.0)
    fd = (np.asarray(fb(P, q, A, l + h * d, u + h * d)) - np.asarray(fb(P, q, A, l - h * d, u - h * d))) / (2 * h)
    an = np.sum((np.asarray(grads[3]) + np.asarray(grads[4])) * d, axis=1)
    np.testing.assert_allclose(an, fd, rtol=1e-4, atol=1e-6, err_msg="l = u")


def test_check_grads(x64):
    from jax.test_util import check_grads

    rng = np.random.default_rng(13)
    # no equality rows: check_grads moves l and u separately (l = u is a kink)
    P, q, A, l, u, _, _ = planted_qp(rng, 4, 6, n_eq=0)
    wx, wy = rng.normal(size=4), rng.normal(size=6)
    f = _loss(GRAD_SETTINGS, wx, wy)
    check_grads(jax.jit(f), (P, q, A, l, u), order=1, modes=["rev"], eps=1e-6, atol=1e-5, rtol=1e-5)


def _with_infinite_inactive_sides(rng, P, q, A, l, u, x, y):
    """The same planted QP with the bound on the inactive side of an upper-active row at −∞ and, for
    about half of the inactive rows, the upper bound at +∞ (same solution and active set)."""
    l, u = l.copy(), u.copy()
    l[y > 0] = -np.inf
    u[(y == 0) & (rng.random(y.shape) < 0.5)] = np.inf
    return P, q, A, l, u


@pytest.mark.timeout(300)
def test_implicit_matches_unrolled(x64):
    """The unrolled and implicit gradients agree, on QPs with infinite bounds too (an unrolled solve once
    gave NaN cotangents there: the scaling multiplied the infinite bounds inside a where)."""
    rng = np.random.default_rng(14)
    n, m, B = 5, 8, 6
    probs = [_with_infinite_inactive_sides(rng, *planted_qp(rng, n, m)) for _ in range(B)]
    P, q, A, l, u = (np.stack(a) for a in zip(*probs))
    assert np.isinf(l).any() and np.isinf(u).any()
    wx, wy = rng.normal(size=n), rng.normal(size=m)
    gi = _IMPLICIT_GRAD(P, q, A, l, u, wx, wy)
    unroll = ADMMSettings(differentiation="unroll", max_iter=1500, eps_abs=1e-12, eps_rel=1e-12)
    gu = jax.jit(jax.vmap(jax.grad(_loss(unroll, wx, wy), argnums=(0, 1, 2, 3, 4))))(P, q, A, l, u)
    for g in (*gi, *gu):
        assert np.all(np.isfinite(np.asarray(g)))  # assert_allclose alone would pass NaN against NaN
    close = functools.partial(np.testing.assert_allclose, rtol=1e-3, atol=1e-4)
    for k in range(3):  # P, q, A
        close(np.asarray(gi[k]), np.asarray(gu[k]))
    # bounds: on equality rows l = u only the sum is defined (unrolling splits it
    # between l and u, the implicit rule gives it to the active side)
    eq = l == u
    close(np.where(eq, 0.0, np.asarray(gi[3])), np.where(eq, 0.0, np.asarray(gu[3])))
    close(np.where(eq, 0.0, np.asarray(gi[4])), np.where(eq, 0.0, np.asarray(gu[4])))
    close(np.asarray(gi[3] + gi[4]), np.asarray(gu[3] + gu[4]))


def test_gradient_under_vmap_float32():
    """grad w.r.t. q and u stays vmap-able and finite in float32 (the tuning use case)."""
    rng = np.random.default_rng(15)
    probs = [planted_qp(rng, 5, 8)[:5] for _ in range(8)]
    P, q, A, l, u = (jnp.asarray(np.stack(a), jnp.float32) for a in zip(*probs))
    f = lambda q, u, P, A, l: jnp.sum(solve_qp(P, q, A, l, u).x ** 2)
    gq, gu = jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1))))(q, u, P, A, l)
    chex.assert_shape(gq, (8, 5))
    chex.assert_shape(gu, (8, 8))
    assert gq.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(gq))) and np.all(np.isfinite(np.asarray(gu)))
    with jax.enable_x64(True):
        g64 = jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1))))(*(jnp.asarray(np.asarray(a), jnp.float64) for a in (q, u, P, A, l)))
    np.testing.assert_allclose(np.asarray(gq), np.asarray(g64[0]), rtol=2e-2, atol=2e-2)
    # the accelerator path: one batched loop, the running problems compacted, few refactorised alone
    acc = ADMMSettings(batching="vmap", compaction=(0.5, 0.25), refactor_fraction=0.25)
    fa = lambda q, u, P, A, l: jnp.sum(solve_qp(P, q, A, l, u, settings=acc).x ** 2)
    ga = jax.jit(jax.vmap(jax.grad(fa, argnums=(0, 1))))(q, u, P, A, l)
    chex.assert_shape(ga[0], (8, 5))
    np.testing.assert_allclose(np.asarray(ga[0]), np.asarray(g64[0]), rtol=2e-2, atol=2e-2)
    np.testing.assert_allclose(np.asarray(ga[1]), np.asarray(g64[1]), rtol=2e-2, atol=2e-2)


def test_loop_cholesky_matches_lapack_and_flags_indefinite(x64):
    """The pure-JAX Cholesky used on XLA:CPU against numpy's LAPACK factor; NaN (so the convexity check
    fails) for an indefinite matrix; batched under vmap and jit."""
    rng = np.random.default_rng(3)
    f = jax.jit(jax.vmap(admm_qp._loop_cholesky))
    for n in (1, 5, 40):
        G = rng.standard_normal((4, n, n))
        K = G @ G.transpose(0, 2, 1) + 0.1 * np.eye(n)
        L = f(jnp.asarray(K))
        chex.assert_shape(L, (4, n, n))
        np.testing.assert_allclose(np.asarray(L), np.linalg.cholesky(K), rtol=1e-10, atol=1e-12)
    bad = np.diag([1.0, -1.0, 2.0])
    assert not np.all(np.isfinite(np.asarray(admm_qp._loop_cholesky(jnp.asarray(bad)))))
    assert not bool(admm_qp._convexity_ok(jnp.asarray(bad), jnp.float64))
    assert bool(admm_qp._convexity_ok(jnp.asarray(np.eye(3)), jnp.float64))


def test_convexity_check_gershgorin_shortcut_agrees_with_eigenvalues(x64):
    """_convexity_ok (Gershgorin shortcut, else a Cholesky) against numpy's eigenvalues: PSD matrices that are
    and are not diagonally dominant (a rate-penalty tridiagonal, a diagonal with zero entries as the planner's
    slack variables have), indefinite ones (one only slightly), and a NaN entry."""
    rng = np.random.default_rng(11)
    check = jax.jit(jax.vmap(lambda P: admm_qp._convexity_ok(P, jnp.float64)))
    n = 6
    G = rng.standard_normal((8, n, n))
    psd_dense = G @ G.transpose(0, 2, 1)  # PSD, generally not diagonally dominant
    tri = np.diag(np.full(n, 2.0)) - np.eye(n, k=1) - np.eye(n, k=-1)  # rate penalty: dominant, PSD
    slack = np.diag([1.0, 0.0, 3.0, 0.0, 2.0, 1.0])  # zero diagonal entries: PSD
    indefinite = psd_dense - 2.0 * np.max(np.linalg.eigvalsh(psd_dense), axis=1)[:, None, None] * np.eye(n) / 3
    mats = np.concatenate([psd_dense, tri[None], slack[None], indefinite, np.diag([1.0, -1e-3, 1, 1, 1, 1])[None]])
    got = np.asarray(check(jnp.asarray(mats)))
    chex.assert_shape(got, (mats.shape[0],))
    want = np.linalg.eigvalsh(mats).min(axis=1) > -1e-9 * n * np.maximum(1.0, np.abs(mats).max(axis=(1, 2)))
    np.testing.assert_array_equal(got, want)
    assert got[:10].all() and not got[10:].any()  # the cases really are of both kinds
    nan = np.eye(n); nan[0, 1] = nan[1, 0] = np.nan
    assert not bool(admm_qp._convexity_ok(jnp.asarray(nan), jnp.float64))
    # a batch the Gershgorin test passes whole (its factorisation skipped under vmap)
    np.testing.assert_array_equal(np.asarray(check(jnp.asarray(np.stack([tri, slack])))), [True, True])
