"""Benchmark of croa_jax.admm_qp against OSQP (issue 3 / issue 9 goals).

Prints one JSON line per measurement:
{name, machine, value, unit, reference, reference_value, ratio, goal, met}.

Problems:
* ``random``: n = 40, m = 60 (20 equality rows), as in issue 3's measured facts.
* ``planner``: an MPC-shaped QP (SPEC §4): H = 10 steps of a linearised
  kinematic car, variables (s_1..s_H, u_0..u_{H-1}) (n = 50), dynamics as
  equality rows, control / road bounds and H × K = 60 collision half-spaces
  (m = 150). Warm-started solves re-solve a slightly perturbed problem (the
  next MPC step) from the previous solution.
* ``planner_croa`` (``--croa-qps B``): B real CROA planner QPs (n = 92,
  m = 394) after 6 closed-loop steps on jittered multilane scenarios, with
  the planner's own warm start and settings (occlusion-row steps; and
  ``planner_croa_equal_row_rho`` without them), against OSQP warm-started
  alike at the planner's eps; accuracy of both against Clarabel. Then the
  accuracy-matched comparison: both solvers swept (OSQP's eps, our eps /
  max_iter / refinement), accuracy = median over the QPs of max |U − U*|
  against Clarabel; ``batched_warm_matched_to_osqp`` is our cheapest setting
  at least as accurate as OSQP at the planner's eps (the issue-9 goal entry),
  ``batched_warm_osqp_matched_to_ours`` the other way round,
  ``cvxpy_path`` the cvxpy + OSQP path the paper used (setup included) with
  its own accuracy, ``vs_cvxpy_osqp`` the OSQP-matched setting against it and
  ``vs_cvxpy_osqp_matched_to_cvxpy`` our cheapest setting at least as accurate
  as that path (``…_median_and_p90``: in the median and the 90th percentile of
  the errors); each on one device and, with ``--host-devices N``, with the
  batch split over N XLA:CPU devices, or over each k of ``--split-devices``
  (``solve_qp_batch(devices=...)``; OSQP stays sequential on one core). The
  settings of a split are timed in the same interleaved rounds (since session
  37 split by split: all of them compiled at once held more memory mappings
  than Linux's default ``vm.max_map_count`` allows). Our QPs are
  solved as the planner solves them (its slacks eliminated, ``num_tail``;
  since session 36), with ``lax.map`` and, for some settings (``…,vmap_minor``),
  as one batched loop in the batch-minor layout (``ADMMSettings.vmap_layout``);
  the sweep includes per-row steps by activity (``active_rho_scale``, session 37).

* ``--qp-cost``: where one real CROA QP's solve time goes: the time at
  fixed iteration counts (tolerance 1e-12, so every count runs in full), the
  least-squares fixed part and per-iteration slope, and the set-up pieces
  (Ruiz scaling, convexity check, first factorisation) jitted alone.

Usage: python benchmarks/bench_admm_qp.py [--batch 256] [--quick] [--croa-qps 64] [--host-devices 8]
[--split-devices 2,8] [--only-croa] [--qp-cost]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import gc
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # `benchmarks` as a script too

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import common  # noqa: E402
from croa_jax.admm_qp import ADMMSettings, QPInit, SOLVED, solve_qp, solve_qp_batch  # noqa: E402


def machine() -> str:
    return common.machine_label()


def emit(name, value, unit, reference=None, reference_value=None, goal=None, met=None, **extra):
    ratio = None
    if reference_value not in (None, 0) and value is not None:
        ratio = float(value) / float(reference_value)
    rec = dict(name=name, machine=machine(), value=value, unit=unit, reference=reference,
               reference_value=reference_value, ratio=ratio, goal=goal, met=met)
    rec.update(extra)
    print(json.dumps(rec), flush=True)


def random_qp(rng, n=40, m=60, n_eq=20):
    M = rng.normal(size=(n, n))
    P = M @ M.T / n + 1e-2 * np.eye(n)
    q = rng.normal(size=n)
    A = rng.normal(size=(m, n))
    x0 = rng.normal(size=n)
    z0 = A @ x0
    l = z0 - rng.uniform(0, 1, m)
    u = z0 + rng.uniform(0, 1, m)
    l[:n_eq] = u[:n_eq] = z0[:n_eq]
    return P, q, A, l, u


def planner_qp(rng, H=10, K=6, dt=0.3, L=2.87, v=5.0):
    """MPC-shaped QP with variables (s_1..s_H (3 each), u_0..u_{H-1} (2 each))."""
    ns, nu = 3, 2
    n = H * (ns + nu)
    theta = rng.normal(0, 0.05, H)
    s0 = np.array([0.0, rng.uniform(-1, 1), theta[0]])
    iS = lambda k: slice(k * ns, (k + 1) * ns)  # s_{k+1}
    iU = lambda k: slice(H * ns + k * nu, H * ns + (k + 1) * nu)  # u_k
    rows, lo, hi = [], [], []
    # dynamics: s_{k+1} − A_k s_k − B_k u_k = c_k (about a nominal v, θ)
    s_nom = s0.copy()
    traj = []
    for k in range(H):
        th = theta[k]
        Ak = np.eye(3) + dt * np.array([[0, 0, -v * np.sin(th)], [0, 0, v * np.cos(th)], [0, 0, 0]])
        Bk = dt * np.array([[np.cos(th), 0], [np.sin(th), 0], [0, v / L]])
        f = s_nom + dt * np.array([v * np.cos(th), v * np.sin(th), 0.0])
        ck = f - Ak @ s_nom - Bk @ np.array([v, 0.0])
        R = np.zeros((ns, n))
        R[:, iS(k)] = np.eye(ns)
        if k > 0:
            R[:, iS(k - 1)] = -Ak
            rhs = ck
        else:
            rhs = ck + Ak @ s0
        R[:, iU(k)] = -Bk
        rows.append(R)
        lo.append(rhs)
        hi.append(rhs)
        s_nom = f
        traj.append(f)
    # control bounds and road edges
    Ru = np.zeros((H * nu, n))
    Ru[:, H * ns:] = np.eye(H * nu)
    rows.append(Ru)
    lo.append(np.tile([0.0, -0.5], H))
    hi.append(np.tile([8.0, 0.5], H))
    Ry = np.zeros((H, n))
    for k in range(H):
        Ry[k, k * ns + 1] = 1.0
    rows.append(Ry)
    lo.append(np.full(H, -5.0))
    hi.append(np.full(H, 5.0))  # |y| ≤ 5 holds on the nominal trajectory (|y0| ≤ 1, small θ)
    # collision half-spaces a·s ≤ c: mostly inactive, some active; the nominal
    # trajectory (dynamically feasible with u = (v, 0)) satisfies them, so the QP is feasible
    Rc = np.zeros((H * K, n))
    cc = np.zeros(H * K)
    for k in range(H):
        for j in range(K):
            ang = rng.uniform(-np.pi, np.pi)
            a = np.array([np.cos(ang), np.sin(ang), rng.normal(0, 0.5)])
            Rc[k * K + j, iS(k)] = a
            cc[k * K + j] = a @ traj[k] + rng.uniform(0.05, 4.0)
    rows.append(Rc)
    lo.append(np.full(H * K, -np.inf))
    hi.append(cc)
    A = np.vstack(rows)
    l = np.concatenate(lo)
    u = np.concatenate(hi)
    # cost: track a straight reference at lane centre + control effort
    y_ref = rng.uniform(-2, 2)
    Pd = np.zeros(n)
    q = np.zeros(n)
    for k in range(H):
        Pd[k * ns: (k + 1) * ns] = [0.1, 1.0, 0.5]
        q[k * ns + 1] = -1.0 * y_ref
        q[k * ns] = -0.1 * (v * dt * (k + 1) + 2.0)
    Pd[H * ns:] = np.tile([0.1, 1.0], H)
    q[H * ns::2] = -0.1 * v
    return np.diag(Pd), q, A, l, u


def perturb(rng, qp, scale=0.02):
    P, q, A, l, u = qp
    dq = scale * rng.normal(size=q.shape)
    dl = scale * rng.normal(size=l.shape)
    du = np.where(l == u, dl, scale * rng.normal(size=u.shape))
    l2 = l + np.where(np.isfinite(l), dl, 0)
    u2 = u + np.where(np.isfinite(u), du, 0)
    # narrow two-sided rows can cross under the perturbation (seen on a 256 batch): keep l <= u
    mid = 0.5 * (l2 + u2)
    crossed = l2 > u2
    return P, q + dq, A, np.where(crossed, mid, l2), np.where(crossed, mid, u2)


def osqp_solve_all(qps, eps, warm_from=None, eps_rel=None, polishing=True):
    """OSQP sequential: returns (solve-only seconds, setup+solve seconds, solutions).

    ``eps`` is eps_abs (and eps_rel unless ``eps_rel`` is given); a solution is
    ``(x, y)``, or ``(x, y, iterations)`` when ``polishing`` is False."""
    import osqp
    import scipy.sparse as sp

    t_solve, t_total, xs = 0.0, 0.0, []
    for i, (P, q, A, l, u) in enumerate(qps):
        t0 = time.perf_counter()
        prob = osqp.OSQP()
        prob.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(A), l, u, verbose=False,
                   eps_abs=eps, eps_rel=eps if eps_rel is None else eps_rel, polishing=polishing, max_iter=4000)
        if warm_from is not None:  # (a failed OSQP solve returns NaN, which warm_start rejects)
            prob.warm_start(x=np.nan_to_num(warm_from[0][i]), y=np.nan_to_num(warm_from[1][i]))
        t1 = time.perf_counter()
        r = prob.solve()
        t2 = time.perf_counter()
        t_solve += t2 - t1
        t_total += t2 - t0
        xs.append((r.x, r.y) if polishing else (r.x, r.y, r.info.iter))
    return t_solve, t_total, xs


def cvxpy_solve(qps, eps, eps_rel=None, passes=1):
    """The cvxpy + OSQP path (a problem built and solved for every QP, cvxpy's OSQP defaults otherwise,
    polishing included; bounds with |value| ≥ 1e19 are treated as absent).

    Returns ``(seconds, xs)``: seconds per QP, the fastest of ``passes`` passes, and the solutions x of the
    last pass (NaN where cvxpy returned none)."""
    import cvxpy as cp

    best, xs = np.inf, []
    for _ in range(passes):
        xs = []
        t0 = time.perf_counter()
        for P, q, A, l, u in qps:
            x = cp.Variable(len(q))
            fin_u, fin_l = np.isfinite(u) & (u < 1e19), np.isfinite(l) & (l > -1e19)
            cons = [A[fin_u] @ x <= u[fin_u], A[fin_l] @ x >= l[fin_l]]
            cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(0.5 * (P + P.T))) + q @ x), cons).solve(
                solver=cp.OSQP, eps_abs=eps, eps_rel=eps if eps_rel is None else eps_rel)
            xs.append(np.full(len(q), np.nan) if x.value is None else np.asarray(x.value))
        best = min(best, (time.perf_counter() - t0) / len(qps))
    return best, xs


def cvxpy_time(qps, eps, eps_rel=None):
    """Seconds per QP of the cvxpy + OSQP path (:func:`cvxpy_solve`, one pass)."""
    return cvxpy_solve(qps, eps, eps_rel)[0]


def timeit(f, *args, reps=3):
    jax.block_until_ready(f(*args))
    best = np.inf
    out = None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = f(*args)
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t0)
    return best, out


def rel_err(x, xr):
    return float(np.max(np.abs(x - xr)) / max(1.0, np.max(np.abs(xr))))


def bench_family(name, make, rng, B, eps, dtype):
    settings = ADMMSettings(eps_abs=eps, eps_rel=eps)
    qps = [make(rng) for _ in range(B)]
    batch = [jnp.asarray(np.stack(a), dtype) for a in zip(*qps)]
    one = jax.jit(functools.partial(solve_qp, settings=settings))
    many = jax.jit(lambda *a: solve_qp_batch(*a, settings=settings, strategy="vmap"))
    many_warm = jax.jit(lambda init, *a: solve_qp_batch(*a, settings=settings, init=init, strategy="vmap"))
    map_cold = jax.jit(lambda *a: solve_qp_batch(*a, settings=settings, strategy="map"))
    map_warm = jax.jit(lambda init, *a: solve_qp_batch(*a, settings=settings, init=init, strategy="map"))

    on_cpu = jax.default_backend() == "cpu"
    # single-QP latency (cold), median over a few problems
    lat = []
    for i in range(min(B, 20)):
        t, _ = timeit(one, *[b[i] for b in batch], reps=3)
        lat.append(t)
    t_one = float(np.median(lat))
    # batched cold
    t_b, sol = timeit(many, *batch)
    its = np.asarray(sol.iterations)
    ok = float(np.mean(np.asarray(sol.status) == SOLVED))
    # OSQP reference (cold, sequential)
    os_solve, os_total, os_x = osqp_solve_all(qps, eps)
    err = max(rel_err(np.asarray(sol.x[i], np.float64), os_x[i][0]) for i in range(B))
    if on_cpu:  # lax.map runs the QPs one after the other: the CPU strategy, not the GPU's
        t_m, sol_m = timeit(map_cold, *batch)
        emit(f"admm_qp/{name}/batched_cold_lax_map", B / t_m, "QP/s", "osqp sequential solve-only", B / os_solve,
             goal=">= osqp", met=bool(B / t_m >= B / os_solve), batch=B,
             solved_fraction=float(np.mean(np.asarray(sol_m.status) == SOLVED)),
             max_rel_x_err_vs_osqp=max(rel_err(np.asarray(sol_m.x[i], np.float64), os_x[i][0]) for i in range(B)))
    emit(f"admm_qp/{name}/single_latency_cold", t_one * 1e3, "ms", "osqp solve-only per QP",
         os_solve / B * 1e3, goal="<= 1 ms", met=bool(t_one <= 1e-3), dtype=str(dtype.__name__ if hasattr(dtype, '__name__') else dtype))
    emit(f"admm_qp/{name}/batched_cold", B / t_b, "QP/s", "osqp sequential solve-only", B / os_solve,
         goal=">= osqp", met=bool(B / t_b >= B / os_solve), batch=B, iterations_median=float(np.median(its)),
         iterations_max=int(its.max()), solved_fraction=ok, max_rel_x_err_vs_osqp=err)
    # warm start: next MPC step = perturbed problem, from the previous solution
    qps2 = [perturb(rng, qp) for qp in qps]
    batch2 = [jnp.asarray(np.stack(a), dtype) for a in zip(*qps2)]
    init = QPInit(sol.x, sol.z, sol.y, sol.rho)
    t_w, sol_w = timeit(many_warm, init, *batch2)
    its_w = np.asarray(sol_w.iterations)
    os_solve_w, os_total_w, os_x_w = osqp_solve_all(qps2, eps, warm_from=([x for x, _ in os_x], [y for _, y in os_x]))
    err_w = max(rel_err(np.asarray(sol_w.x[i], np.float64), os_x_w[i][0]) for i in range(B))
    t_mw = np.inf
    if on_cpu:
        t_mw, sol_mw = timeit(map_warm, init, *batch2)
        emit(f"admm_qp/{name}/batched_warm_lax_map", B / t_mw, "QP/s", "osqp sequential warm solve-only",
             B / os_solve_w, goal=">= osqp", met=bool(B / t_mw >= B / os_solve_w), batch=B,
             iterations_median=float(np.median(np.asarray(sol_mw.iterations))),
             solved_fraction=float(np.mean(np.asarray(sol_mw.status) == SOLVED)),
             max_rel_x_err_vs_osqp=max(rel_err(np.asarray(sol_mw.x[i], np.float64), os_x_w[i][0]) for i in range(B)))
    t_best_w = min(t_w, t_mw)
    emit(f"admm_qp/{name}/batched_warm", B / t_w, "QP/s", "osqp sequential warm solve-only", B / os_solve_w,
         goal=">= osqp", met=bool(B / t_w >= B / os_solve_w), batch=B, iterations_median=float(np.median(its_w)),
         iterations_max=int(its_w.max()), solved_fraction=float(np.mean(np.asarray(sol_w.status) == SOLVED)),
         max_rel_x_err_vs_osqp=err_w)
    return qps, t_best_w


def clarabel_x(P, q, A, l, u):
    """Reference x of one QP (Clarabel, default tolerances; ±1e19 bounds are infinite)."""
    import clarabel
    import scipy.sparse as sp

    P, q, A, l, u = (np.asarray(a, np.float64) for a in (P, q, A, l, u))
    lf, uf = l > -1e19, u < 1e19
    eq = lf & uf & (np.abs(u - l) < 1e-9)
    ub, lb = uf & ~eq, lf & ~eq
    s = clarabel.DefaultSettings()
    s.verbose = False
    cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(ub.sum() + lb.sum()))]
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(0.5 * (P + P.T))), q, sp.csc_matrix(np.vstack([A[eq], A[ub], -A[lb]])),
                                    np.concatenate([l[eq], u[ub], -l[lb]]), cones, s)
    return np.asarray(solver.solve().x)


def croa_qps(B, steps=6):
    """B real CROA planner QPs after ``steps`` closed-loop steps on jittered multilane scenarios:
    ``(qp, init, rho_row_scale (B, m), config, K)``, each QP with the warm start the planner gives it (K: the
    scenes' obstacle count, for :func:`croa_settings`)."""
    from croa_jax import planner, scenarios

    cfg = planner.PlannerConfig()
    pl = planner.get_planner("croa")
    sc = scenarios.get_scenario("multilane")(jax.random.PRNGKey(B), B)
    states = jax.vmap(lambda s, k: pl.init(s, cfg, key=k))(sc, jax.random.split(jax.random.PRNGKey(1), B))
    problem = jax.jit(jax.vmap(planner.planning_problem))
    states, obs = common.closed_loop(jax.jit(jax.vmap(pl.step)), sc, states, cfg, steps)
    qp, init = problem(states, obs)
    scale = planner.qp_row_scale("croa", cfg.horizon, cfg.num_samples, sc.obstacles.yaw.shape[-1], cfg)
    K = sc.obstacles.yaw.shape[-1]
    return qp, init, jnp.asarray(np.broadcast_to(scale, (B, scale.shape[0])), qp.q.dtype), cfg, K


def croa_settings(cfg, K, settings=None):
    """The ADMM settings the planner solves its CROA QPs with (:func:`croa_jax.planner.qp_settings`: the
    accelerator overrides resolved, a column-compressed ``Âᵀ`` raised to the QP's bound), for ``settings``
    (default: ``cfg.admm``)."""
    from croa_jax import planner

    if settings is not None:
        cfg = dataclasses.replace(cfg, admm=settings)
    return planner.qp_settings("croa", cfg.horizon, cfg.num_samples, K, cfg)


def bench_croa_rate(B, variants, n_ref=64, save_x=None):
    """QPs/s of ``solve_qp_batch`` on B real CROA QPs (strategy "auto": one vmapped loop on a GPU) for each
    variant (``;``-separated ``k=v,...`` overrides of the planner's ADMMSettings; ``planner`` = none), with
    the accuracy (max |U − U*| against Clarabel) on the first ``n_ref`` QPs. The issue-9 GPU goal entry.
    ``save_x``: an .npz path for each variant's solutions and iteration counts (arrays ``x_<i>``,
    ``iterations_<i>`` for the i-th variant, and ``variants``), to compare two checkouts bit for bit."""
    from croa_jax import mpc
    from croa_jax.evaluation import override_admm_settings

    qp, init, ws, cfg, K = croa_qps(B)
    H = cfg.horizon
    # the QP's diagonal tail (collision slacks and ω), used by variants with tail_elimination=True as the
    # planner uses it (CROA's tail does not depend on the obstacle count)
    tail = mpc.num_tail_variables("croa", H, cfg.num_samples, 0, len(cfg.occlusion_steps))
    assert tail == qp.q.shape[-1] - 5 * H
    qps = [tuple(np.asarray(a[i], np.float64) for a in qp) for i in range(min(n_ref, B))]
    try:
        u_ref = np.stack([clarabel_x(*p)[3 * H : 5 * H] for p in qps])
    except ImportError:
        u_ref = None
    x_first = None  # the first variant's solutions: each later one reports its largest difference to them
    saved = {}
    names = [x.strip() for x in variants.split(";") if x.strip()]
    for i, v in enumerate(names):
        st = croa_settings(cfg, K, None if v == "planner" else override_admm_settings(cfg.admm, v))
        f = jax.jit(lambda ini, *a, st=st: solve_qp_batch(*a, settings=st, init=ini, rho_row_scale=ws, num_tail=tail))
        t0 = time.perf_counter()
        jax.block_until_ready(f(init, *qp))
        compile_s = time.perf_counter() - t0
        t, sol = timeit(f, init, *qp, reps=5)
        err = None
        if u_ref is not None:
            e = np.abs(np.asarray(sol.x[: len(qps)], np.float64)[:, 3 * H : 5 * H] - u_ref).max(axis=1)
            err = (float(np.median(e)), float(np.percentile(e, 90)))
        # the goal is for QPs solved as the planner solves them: a variant with a lower iteration cap
        # stops most QPs early (solved_fraction), so its rate does not count towards it
        x_b = np.asarray(sol.x, np.float64)
        saved[f"x_{i}"], saved[f"iterations_{i}"] = np.asarray(sol.x), np.asarray(sol.iterations)
        x_diff = None if x_first is None else float(np.abs(x_b - x_first).max())
        x_first = x_b if x_first is None else x_first
        capped = st.for_backend().max_iter < cfg.admm.for_backend().max_iter
        emit(f"admm_qp/planner_croa/batched_warm_rate/B={B} [{v}]", B / t, "QPs/s", None, None,
             goal=None if capped else ">= 1e5 (H100)", met=None if capped else bool(B / t >= 1e5),
             counts_for_goal=not capped, sparse_row_nnz=st.for_backend().sparse_row_nnz,
             sparse_col_nnz=st.sparse_col_nnz, dense_columns=st.dense_columns,
             inverse_refinement=st.for_backend().inverse_refinement, batch=B, batch_time_s=t, compile_s=compile_s,
             iterations_mean=float(np.mean(np.asarray(sol.iterations))),
             iterations_max=int(np.max(np.asarray(sol.iterations))),
             solved_fraction=float(np.mean(np.asarray(sol.status) == SOLVED)),
             u_err_median=err and err[0], u_err_p90=err and err[1], x_max_diff_to_first_variant=x_diff)
    if save_x:
        np.savez_compressed(save_x, variants=np.array(names), **saved)


def bench_croa_qps(B, steps=6, split_counts=None):
    """Real CROA planner QPs: B jittered multilane scenarios after ``steps`` closed-loop planner steps,
    each QP with the warm start the planner gives it (:func:`croa_jax.planner.planning_problem`).
    ``admm_qp`` with the planner's settings and occlusion-row steps (``lax.map``, the CPU strategy; and
    with equal row steps for comparison) against OSQP sequential warm solve-only at the same eps
    (polishing off, float64); accuracy of both: max |U − U*| over the controls against Clarabel."""
    from croa_jax import mpc

    qp, init, ws_planner, cfg, K = croa_qps(B, steps)
    settings = croa_settings(cfg, K)
    H = cfg.horizon
    tail = mpc.num_tail_variables("croa", H, cfg.num_samples, 0, len(cfg.occlusion_steps))  # as the planner solves
    scale = np.asarray(ws_planner[0])
    qps = [tuple(np.asarray(a[i], np.float64) for a in qp) for i in range(B)]
    u_ref = np.stack([clarabel_x(*p)[3 * H : 5 * H] for p in qps])

    def u_err(xs):
        e = np.abs(np.asarray(xs, np.float64)[:, 3 * H : 5 * H] - u_ref).max(axis=1)
        return float(np.median(e)), float(np.percentile(e, 90))

    eps_abs, eps_rel = cfg.admm.eps_abs, cfg.admm.eps_rel
    os_solve, _, os_sol = osqp_solve_all(qps, eps_abs, warm_from=(np.asarray(init.x), np.asarray(init.y)),
                                         eps_rel=eps_rel, polishing=False)
    os_err = u_err([x for x, _, _ in os_sol])
    os_its = float(np.mean([it for _, _, it in os_sol]))
    for name, w in (("planner_croa", scale), ("planner_croa_equal_row_rho", np.ones_like(scale))):
        ws = jnp.asarray(np.broadcast_to(w, (B, w.shape[0])), qp.q.dtype)
        f = jax.jit(lambda ini, *a: solve_qp_batch(*a, settings=settings, init=ini, strategy="map", rho_row_scale=ws,
                                                   num_tail=tail))
        t, sol = timeit(f, init, *qp)
        err = u_err(sol.x)
        emit(f"admm_qp/{name}/batched_warm_lax_map", B / t, "QP/s",
             f"osqp sequential warm solve-only (eps_abs {eps_abs}, eps_rel {eps_rel}, no polishing, float64)", B / os_solve,
             goal=">= osqp", met=bool(t <= os_solve), batch=B, occlusion_rho_scale=float(w.max()),
             iterations_mean=float(np.mean(np.asarray(sol.iterations))), osqp_iterations_mean=os_its,
             u_err_median=err[0], u_err_p90=err[1], osqp_u_err_median=os_err[0], osqp_u_err_p90=os_err[1])
    accuracy_matched(qp, init, jnp.asarray(np.broadcast_to(scale, (B, scale.shape[0])), qp.q.dtype), qps, settings,
                     u_err, split_counts, tail)


# our settings swept for the accuracy-matched comparison (overrides of the planner's ADMMSettings)
OUR_SWEEP = (
    ("planner", {}),
    ("max_iter=800", {"max_iter": 800}),
    ("max_iter=1600,eps/1.5", {"max_iter": 1600, "eps_scale": 2 / 3}),
    ("max_iter=1600,eps/2", {"max_iter": 1600, "eps_scale": 0.5}),
    ("max_iter=1600,eps/2,refined", {"max_iter": 1600, "eps_scale": 0.5, "inverse_refinement": True}),
    ("max_iter=1600,eps/2.5", {"max_iter": 1600, "eps_scale": 0.4}),
    ("max_iter=1600,eps/3", {"max_iter": 1600, "eps_scale": 1 / 3}),
    ("max_iter=1600,eps/3,refined", {"max_iter": 1600, "eps_scale": 1 / 3, "inverse_refinement": True}),
    ("max_iter=1600,eps/4", {"max_iter": 1600, "eps_scale": 0.25}),
    # per-row steps by activity (ADMMSettings.active_rho_scale, session 37), at the planner's eps and looser
    ("active_rho_scale=30", {"active_rho_scale": 30.0}),
    ("active_rho_scale=30,eps*4", {"active_rho_scale": 30.0, "eps_scale": 4.0}),
    ("active_rho_scale=30,eps*8", {"active_rho_scale": 30.0, "eps_scale": 8.0}),
)
# the batched loop with the batch-minor layout (ADMMSettings.vmap_layout), timed beside lax.map for the settings
# of OUR_SWEEP named here (each compiles in 20-30 s on the 2-core CPU)
VMAP_MINOR = {"batching": "vmap", "vmap_layout": "batch_minor", "pattern_row_runs": 16, "pattern_dense_block": False,
              "refactor_fraction": 0.125, "compaction": (0.5, 0.25)}
VMAP_MINOR_SWEEP = ("planner", "max_iter=1600,eps/1.5", "max_iter=1600,eps/2", "max_iter=1600,eps/2.5",
                    "max_iter=1600,eps/3", "active_rho_scale=30,eps*4")
OSQP_EPS_SCALES = (8.0, 4.0, 2.0, 1.0, 0.5, 0.25)  # × the planner's (eps_abs, eps_rel)
TIMING_ROUNDS = 5  # every setting timed once a round, the settings interleaved; the fastest round counts


def _cheapest_at_least_as_accurate(points, u_err_median, u_err_p90=None):
    """The fastest of ``points`` whose median control error is at most ``u_err_median`` (and, if given, whose
    90th percentile is at most ``u_err_p90``), or None."""
    good = [p for p in points
            if p["u_err_median"] <= u_err_median and (u_err_p90 is None or p["u_err_p90"] <= u_err_p90)]
    return max(good, key=lambda p: p["qps_per_s"]) if good else None


def accuracy_matched(qp, init, ws, qps, admm, u_err, split_counts=None, tail=0):
    """Throughput at matching accuracy on the real CROA QPs: both solvers swept, the accuracy of each
    setting measured the same way (median over the QPs of max |U − U*| against Clarabel).

    Our settings are timed in interleaved rounds (each once a round, the fastest round counts), those of one
    device split in the same rounds, the splits one after the other (their compiled loops dropped in
    between); OSQP's too, so that a drift of this shared host's speed moves the settings alike. Emits
    ``.../batched_warm_matched_to_osqp`` (our cheapest setting at least as accurate as OSQP at the
    planner's eps, against that OSQP), ``.../batched_warm_osqp_matched_to_ours`` (the planner's own setting
    against OSQP's cheapest eps at least as accurate), ``.../cvxpy_path`` (the cvxpy + OSQP path the paper
    used, cold, setup included, at the planner's eps: its rate and its own accuracy), ``.../vs_cvxpy_osqp``
    (the OSQP-matched setting against that path) and ``.../vs_cvxpy_osqp_matched_to_cvxpy`` (our cheapest
    setting at least as accurate as the cvxpy path's own solutions, against it), and, stricter,
    ``..._median_and_p90`` entries of the two matched comparisons (our cheapest setting at least as
    accurate in the median and in the 90th percentile of the QPs' errors); each for one device and,
    when this process has more than one CPU device (``--host-devices``), for the batch split over the first
    k of them for each k in ``split_counts`` (default: all of them). Our settings run as the planner solves
    its QPs (``num_tail`` = ``tail`` slacks eliminated) with ``lax.map`` and, for the settings of
    ``VMAP_MINOR_SWEEP`` (labels ``…,vmap_minor``), as one batched loop in the batch-minor layout
    (``VMAP_MINOR``); the matched entries pick the cheapest of either.
    """
    B = len(qps)
    warm = (np.asarray(init.x), np.asarray(init.y))
    best_t = {k: np.inf for k in OSQP_EPS_SCALES}
    sols = {}
    for _ in range(TIMING_ROUNDS):
        for k in OSQP_EPS_SCALES:
            t, _, sol = osqp_solve_all(qps, admm.eps_abs * k, warm_from=warm, eps_rel=admm.eps_rel * k,
                                       polishing=False)
            best_t[k] = min(best_t[k], t)
            sols.setdefault(k, sol)
    osqp_pts = []
    for k in OSQP_EPS_SCALES:
        e = u_err([x for x, _, _ in sols[k]])
        osqp_pts.append({"eps_scale": k, "qps_per_s": B / best_t[k], "u_err_median": e[0], "u_err_p90": e[1],
                         "iterations_mean": float(np.mean([it for _, _, it in sols[k]]))})
        emit(f"admm_qp/planner_croa/osqp_sweep/eps_x{k:g}", B / best_t[k], "QP/s", None, None, batch=B,
             **osqp_pts[-1])
    try:
        t_cv, x_cv = cvxpy_solve(qps, admm.eps_abs, eps_rel=admm.eps_rel, passes=3)
        e = u_err(x_cv)
        cvx = {"qps_per_s": 1.0 / t_cv, "u_err_median": e[0], "u_err_p90": e[1]}
        emit("admm_qp/planner_croa/cvxpy_path", cvx["qps_per_s"], "QP/s", None, None, batch=B,
             eps_abs=admm.eps_abs, eps_rel=admm.eps_rel, **cvx)
    except ImportError as e:  # cvxpy is a test extra
        cvx = None
        emit("admm_qp/planner_croa/cvxpy_path", None, "QP/s", f"cvxpy unavailable: {e}", None)
    cvx_ref = None if cvx is None else (
        f"cvxpy+osqp per QP (setup included, eps_abs {admm.eps_abs}, eps_rel {admm.eps_rel}; "
        f"its u error median {cvx['u_err_median']:.3g})")
    o_ref = next(p for p in osqp_pts if p["eps_scale"] == 1.0)
    devs = jax.devices("cpu") if jax.default_backend() == "cpu" else []
    counts = [len(devs)] if split_counts is None else [k for k in split_counts if k <= len(devs)]
    splits = [("1 device", None)] + [(f"{k} CPU devices", devs[:k]) for k in counts if k > 1]
    # a split's settings are compiled first, then timed in the same rounds, then dropped: XLA:CPU's
    # executables of all splits at once (54 since session 37) held more memory mappings than Linux's default
    # vm.max_map_count (65,530) allows, and LLVM's next compilation failed ("Cannot allocate memory")
    points, best_t = {}, {}
    for split_name, devices in splits:
        fns = {}
        points[split_name] = []
        sweep = [(label, over, "map") for label, over in OUR_SWEEP]
        sweep += [(label + ",vmap_minor", {**over, **VMAP_MINOR}, "vmap") for label, over in OUR_SWEEP
                  if label in VMAP_MINOR_SWEEP]
        for label, over, strategy in sweep:
            over = dict(over)
            k = over.pop("eps_scale", 1.0)
            st = dataclasses.replace(admm, eps_abs=admm.eps_abs * k, eps_rel=admm.eps_rel * k, **over)
            f = jax.jit(lambda ini, *a, st=st, devices=devices, strategy=strategy: solve_qp_batch(
                *a, settings=st, init=ini, strategy=strategy, rho_row_scale=ws, devices=devices, num_tail=tail))
            sol = jax.block_until_ready(f(init, *qp))  # compiled before any timing
            fns[split_name, label] = f
            e = u_err(sol.x)
            points[split_name].append({"setting": label, "u_err_median": e[0], "u_err_p90": e[1],
                                       "iterations_mean": float(np.mean(np.asarray(sol.iterations))),
                                       "solved_fraction": float(np.mean(np.asarray(sol.status) == SOLVED))})
        best_t.update({key: t.min_s for key, t in common.time_calls_interleaved(
            fns, init, *qp, repeats=TIMING_ROUNDS, fresh_compile=False).items()})
        del fns, f, sol
        jax.clear_caches()
        gc.collect()
    for split_name, devices in splits:
        ours = points[split_name]
        for p in ours:
            p["qps_per_s"] = B / best_t[split_name, p["setting"]]
            emit(f"admm_qp/planner_croa/ours_sweep/{p['setting']} [{split_name}]", p["qps_per_s"], "QP/s", None,
                 None, batch=B, **{k: v for k, v in p.items() if k != "setting"})
        tag = "" if devices is None else f" [{split_name}]"
        best = _cheapest_at_least_as_accurate(ours, o_ref["u_err_median"])
        for name, pick, also_p90 in (
                ("batched_warm_matched_to_osqp_median_and_p90",
                 _cheapest_at_least_as_accurate(ours, o_ref["u_err_median"], o_ref["u_err_p90"]), True),
                ("batched_warm_matched_to_osqp", best, False)):
            emit(f"admm_qp/planner_croa/{name}{tag}", pick and pick["qps_per_s"], "QP/s",
                 f"osqp sequential warm solve-only at the planner's eps (u error median {o_ref['u_err_median']:.3g}"
                 + (f", p90 {o_ref['u_err_p90']:.3g})" if also_p90 else ")"),
                 o_ref["qps_per_s"], goal=">= osqp at matching accuracy",
                 met=bool(pick is not None and pick["qps_per_s"] >= o_ref["qps_per_s"]), batch=B,
                 **({"error": "no swept setting of ours reached OSQP's accuracy"} if pick is None else
                    {"setting": pick["setting"], "u_err_median": pick["u_err_median"], "u_err_p90": pick["u_err_p90"],
                     "osqp_u_err_median": o_ref["u_err_median"], "osqp_u_err_p90": o_ref["u_err_p90"]}))
        if cvx is not None:  # against the cvxpy + OSQP path the paper used (setup included)
            for name, pick in (("vs_cvxpy_osqp", best),
                               ("vs_cvxpy_osqp_matched_to_cvxpy",
                                _cheapest_at_least_as_accurate(ours, cvx["u_err_median"])),
                               ("vs_cvxpy_osqp_matched_to_cvxpy_median_and_p90",
                                _cheapest_at_least_as_accurate(ours, cvx["u_err_median"], cvx["u_err_p90"]))):
                emit(f"admm_qp/planner_croa/{name}{tag}", pick and pick["qps_per_s"], "QP/s", cvx_ref,
                     cvx["qps_per_s"], goal=">= 20x", met=bool(pick is not None and
                                                               pick["qps_per_s"] >= 20 * cvx["qps_per_s"]),
                     batch=B, **({"error": "no swept setting of ours reached the accuracy"} if pick is None else
                                 {"setting": pick["setting"], "u_err_median": pick["u_err_median"],
                                  "u_err_p90": pick["u_err_p90"], "solved_fraction": pick["solved_fraction"],
                                  "cvxpy_u_err_median": cvx["u_err_median"], "cvxpy_u_err_p90": cvx["u_err_p90"]}))
        mine = ours[0]
        o_best = _cheapest_at_least_as_accurate(osqp_pts, mine["u_err_median"])
        emit(f"admm_qp/planner_croa/batched_warm_osqp_matched_to_ours{tag}", mine["qps_per_s"], "QP/s",
             "osqp sequential warm solve-only, its fastest eps at least as accurate as ours"
             + ("" if o_best is None else f" (eps × {o_best['eps_scale']:g})"),
             None if o_best is None else o_best["qps_per_s"], goal=">= osqp at matching accuracy",
             met=bool(o_best is not None and mine["qps_per_s"] >= o_best["qps_per_s"]), batch=B,
             u_err_median=mine["u_err_median"],
             osqp_u_err_median=None if o_best is None else o_best["u_err_median"])


def bench_qp_cost(iterations=(25, 50, 100, 200, 400)):
    """One real CROA QP (the first of :func:`croa_qps`): solve time at fixed iteration counts, the fixed part
    and per-iteration cost of a least-squares line through them, and the set-up pieces jitted alone."""
    from croa_jax import admm_qp

    qp, init, ws, cfg, K = croa_qps(2)
    settings = croa_settings(cfg, K)
    one = tuple(a[0] for a in qp)
    init0 = jax.tree_util.tree_map(lambda a: a[0], init)
    row = ws[0]
    times = []
    for it in iterations:
        s = dataclasses.replace(settings, eps_abs=1e-12, eps_rel=0.0, max_iter=int(it))
        f = jax.jit(lambda qp_, init_, s=s: admm_qp.solve_qp(*qp_, settings=s, init=init_, rho_row_scale=row))
        times.append(common.time_call(f, one, init0, repeats=7, min_time_s=1.0).median_s)
        emit(f"admm_qp/planner_croa/solve_ms_at_{it}_iterations", 1e3 * times[-1], "ms", n=int(one[1].shape[0]),
             m=int(one[3].shape[0]))
    slope, fixed = np.polyfit(np.asarray(iterations, float), np.asarray(times), 1)
    emit("admm_qp/planner_croa/fixed_part_ms", 1e3 * fixed, "ms", fit="least squares over " + str(list(iterations)))
    emit("admm_qp/planner_croa/per_iteration_us", 1e6 * slope, "us")
    P, q, A, l, u, dtype = admm_qp._prepare(*one, init0)
    sc = jax.jit(lambda *a: admm_qp._scale(*a, settings, row))(P, q, A, l, u)
    pieces = {
        "scaling": (lambda *a: admm_qp._scale(*a, settings, row), (P, q, A, l, u)),
        "convexity_check": (lambda P_: admm_qp._convexity_ok(P_, dtype), (P,)),
        "first_factorisation": (lambda sc_: admm_qp._factor(sc_, jnp.asarray(settings.rho, dtype),
                                                            settings.sigma_for(dtype), "inverse"), (sc,)),
    }
    for name, (fn, args) in pieces.items():
        emit(f"admm_qp/planner_croa/setup_{name}_ms", 1e3 * common.time_call(jax.jit(fn), *args, repeats=7,
                                                                              min_time_s=1.0).median_s, "ms")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--eps", type=float, default=1e-4)
    ap.add_argument("--float64", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--croa-qps", type=int, default=0,
                    help="also benchmark B real CROA planner QPs (planner settings, occlusion-row steps) vs OSQP")
    ap.add_argument("--host-devices", type=int, default=1,
                    help="XLA:CPU devices (set before JAX starts; the real-QP comparison then also splits the batch "
                         "over all of them with solve_qp_batch(devices=...))")
    ap.add_argument("--split-devices", default="",
                    help="comma-separated device counts k (2 ≤ k ≤ --host-devices): the real-QP comparison splits the "
                         "batch over the first k devices for each (default: all --host-devices); more devices than "
                         "cores can pay on a CPU, see benchmarks/report_notes.md")
    ap.add_argument("--only-croa", action="store_true", help="skip the random / planner-shaped families")
    ap.add_argument("--croa-rate", type=int, default=0,
                    help="only: QPs/s of B real CROA QPs batched (the GPU goal), per --croa-variants")
    ap.add_argument("--save-x", default="", help="--croa-rate: save each variant's solutions to this .npz")
    ap.add_argument("--qp-cost", action="store_true",
                    help="only: fixed part and per-iteration cost of one real CROA QP solve, and its set-up pieces")
    ap.add_argument("--croa-variants", default="planner;inverse_refinement=True;sparse_build=top_k",
                    help="';'-separated ADMMSettings overrides for --croa-rate ('planner' = the planner's own; "
                         "default: it, the refined solve it dropped in session 20, and the compressed forms built "
                         "by lax.top_k, session 18's open GPU question)")
    args = ap.parse_args(argv)
    split_counts = common.parse_split_devices(ap, args.split_devices, args.host_devices) or None
    if args.host_devices > 1:  # before JAX starts its CPU backend, as the console script does
        from croa_jax import cli

        cli.configure_xla(["--host-devices", str(args.host_devices)])
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.float64 else jnp.float32
    B = 32 if args.quick else args.batch
    rng = np.random.default_rng(0)
    if args.qp_cost:
        bench_qp_cost()
        return
    if args.croa_rate > 0:
        bench_croa_rate(args.croa_rate, args.croa_variants, save_x=args.save_x or None)
        return
    if args.only_croa:
        bench_croa_qps(args.croa_qps or B, split_counts=split_counts)
        return
    bench_family("random_n40_m60", random_qp, rng, B, args.eps, dtype)
    qps, t_w = bench_family("planner_n50_m150", planner_qp, rng, B, args.eps, dtype)
    try:
        n_cv = min(len(qps), 20)
        t_cv = cvxpy_time(qps[:n_cv], args.eps)
        emit("admm_qp/planner_n50_m150/vs_cvxpy_osqp", B / t_w, "QP/s", "cvxpy+osqp per QP (setup included)",
             1.0 / t_cv, goal=">= 20x", met=bool((B / t_w) * t_cv >= 20))
    except Exception as e:  # cvxpy optional
        emit("admm_qp/planner_n50_m150/vs_cvxpy_osqp", None, "QP/s", f"cvxpy unavailable: {e}", None)
    if args.croa_qps > 0:
        bench_croa_qps(args.croa_qps, split_counts=split_counts)


if __name__ == "__main__":
    main()
