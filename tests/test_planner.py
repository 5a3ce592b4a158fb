"""Planner interface, MPC QP vs a reference solver, shapes under jit, bad input (issue 4)."""

import dataclasses
from unittest import mock

import chex
import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from croa_jax import admm_qp, geometry, kinematics, mpc, planner, scenarios
from croa_jax.planner import PlannerConfig
from croa_jax.types import Box

CFG = PlannerConfig()
# the planners' solve with dense products and the full inverse: the reference of the compressed forms
DENSE = dataclasses.replace(CFG.admm, sparse_row_nnz=0, sparse_col_nnz=0, tail_elimination=False, tail_coupling_nnz=0)


def test_registry_and_config_validation():
    assert {"croa", "rda", "ompc", "pf"} <= set(planner.list_planners())
    for name in ("croa", "rda", "ompc", "pf"):
        assert planner.get_planner(name).name == name
    with pytest.raises(ValueError, match="croa, rda, ompc, pf"):
        planner.get_planner("astar")
    with pytest.raises(ValueError, match="horizon"):
        PlannerConfig(horizon=1)
    with pytest.raises(ValueError, match="rho"):
        PlannerConfig(rho=0.0)
    with pytest.raises(ValueError, match="occlusion_steps"):
        PlannerConfig(occlusion_steps=(11,))
    # a row-compressed A below the MPC rows' bound would drop non-zeros of the traced A silently
    admm = PlannerConfig().admm
    for bad in (dataclasses.replace(admm, sparse_row_nnz=3),
                dataclasses.replace(admm, accelerator_overrides={"sparse_row_nnz": 5})):
        with pytest.raises(ValueError, match="MAX_ROW_NNZ"):
            PlannerConfig(admm=bad)
    with pytest.raises(ValueError, match="rho"):
        planner.get_planner("croa").init(scenarios.multilane_nominal(), CFG, key=jax.random.PRNGKey(0), rho=-1.0)


def test_register_planner_adds_a_usable_planner():
    """A user planner (here: PF's init, a step that always stands) is found by name and steps under jit."""
    pf = planner.get_planner("pf")

    def stand(state, obs):
        control, state, info = pf.step(state, obs)
        return jnp.zeros_like(control), state, info

    try:
        planner.register_planner(planner.Planner("stand_still", pf.init, stand))
        assert "stand_still" in planner.list_planners()
        got = planner.get_planner("stand_still")
        sc = scenarios.multilane_nominal()
        state = got.init(sc, CFG, key=jax.random.PRNGKey(0))
        control, _, _ = jax.jit(got.step)(state, planner.oracle_observation(sc, sc.ego))
        chex.assert_shape(control, (2,))
        np.testing.assert_array_equal(np.asarray(control), 0.0)
        with pytest.raises(ValueError, match="already registered"):
            planner.register_planner(planner.Planner("stand_still", pf.init, stand))
        with pytest.raises(ValueError, match="already registered"):
            planner.register_planner(pf)
    finally:
        planner._REGISTRY.pop("stand_still", None)
    assert "stand_still" not in planner.list_planners()


@pytest.fixture(scope="module")
def croa_after_steps():
    """CROA state and observation after 6 closed-loop MPC steps on the nominal multilane scene; ``outs`` holds
    each step's (control, info, QP data)."""
    sc = scenarios.multilane_nominal()
    croa = planner.get_planner("croa")
    step, planning_qp = jax.jit(croa.step), jax.jit(planner.planning_qp)
    state = croa.init(sc, CFG, key=jax.random.PRNGKey(0))
    pose = sc.ego
    outs = []
    for _ in range(6):
        obs = planner.oracle_observation(sc, pose)
        qp = planning_qp(state, obs)
        u, state, info = step(state, obs)
        outs.append((u, info, qp))
        pose = kinematics.step(pose, u, CFG.dt, CFG.vehicle)
    return sc, state, planner.oracle_observation(sc, pose), outs


def test_step_shapes_and_traced_leaves(croa_after_steps):
    sc, state, obs, outs = croa_after_steps
    H, M, K = CFG.horizon, CFG.num_samples, sc.num_obstacles
    u, info, _ = outs[-1]
    chex.assert_shape(u, (2,))
    chex.assert_shape(info.planned_states, (H + 1, 3))
    chex.assert_shape((info.collision_risk, info.planned_clearance, info.qp_status, info.predicted_occlusion), ())
    chex.assert_shape(state.controls, (H, 2))
    chex.assert_shape(state.omega, (len(CFG.occlusion_steps), M))
    chex.assert_shape(state.qp_y, (mpc.qp_sizes("croa", H, M, K, len(CFG.occlusion_steps))[1],))
    assert np.all(np.isfinite(np.asarray(u)))
    # rho and d0 are traced leaves, config and method are static
    leaves = jax.tree_util.tree_leaves(state)
    assert any(leaf is state.rho for leaf in leaves) and any(leaf is state.d0 for leaf in leaves)
    # every planned first step kept the safety distance (no fallback on this scene)
    assert not any(bool(i.collision_risk) for _, i, _ in outs)
    for _, i, _ in outs:
        assert float(i.planned_clearance) >= CFG.d0 - CFG.safety_tol
    # control bounds respected
    us = np.stack([np.asarray(o[0]) for o in outs])
    assert np.all(us[:, 0] >= CFG.vehicle.v_min - 1e-6) and np.all(us[:, 0] <= CFG.vehicle.v_max + 1e-6)
    assert np.all(np.abs(us[:, 1]) <= CFG.vehicle.steer_max + 1e-6)


def _solve_reference(qp):
    P, q, A, l, u = (np.asarray(a, dtype=np.float64) for a in qp)
    n = q.shape[0]
    x = cp.Variable(n)
    cons = []
    lo_f, up_f = np.isfinite(l) & (l > -1e19), np.isfinite(u) & (u < 1e19)
    eq = lo_f & up_f & (np.abs(u - l) < 1e-9)
    if eq.any():
        cons.append(A[eq] @ x == l[eq])
    if (lo_f & ~eq).any():
        cons.append(A[lo_f & ~eq] @ x >= l[lo_f & ~eq])
    if (up_f & ~eq).any():
        cons.append(A[up_f & ~eq] @ x <= u[up_f & ~eq])
    Ps = 0.5 * (P + P.T)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(Ps)) + q @ x), cons)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == "optimal"
    return x.value, prob.value


@pytest.fixture(scope="module")
def croa_qp(croa_after_steps):
    """QP data of the next CROA planning step (float32, as the planner builds it)."""
    _, state, obs, _ = croa_after_steps
    return jax.jit(planner.planning_qp)(state, obs)


def test_mpc_qp_matches_clarabel(croa_after_steps, croa_qp):
    """The CROA QP of a real planning step: admm_qp (planner settings) vs Clarabel."""
    sc, state, obs, _ = croa_after_steps
    qp = croa_qp
    n, m = mpc.qp_sizes("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, len(CFG.occlusion_steps))
    chex.assert_shape(qp.P, (n, n))
    chex.assert_shape(qp.A, (m, n))
    chex.assert_shape((qp.l, qp.u), (m,))
    # the QP has active occlusion rows (finite upper bounds in the CCP block)
    assert np.isfinite(np.asarray(qp.u)).sum() > 5 * CFG.horizon + 3 * CFG.horizon
    x_ref, obj_ref = _solve_reference(qp)
    _, U_ref, _, _ = mpc.split_solution(x_ref, CFG.horizon)
    # planner settings (float32, loose tolerance, iteration cap; the planner uses the result
    # whether or not the cap was hit): objective within 1 %, controls within 0.1
    settings = planner.qp_settings("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, CFG)  # (any backend)
    sol = jax.jit(lambda *a: admm_qp.solve_qp(*a, settings=settings))(*qp)
    assert int(sol.status) in (admm_qp.SOLVED, admm_qp.MAX_ITER)
    assert float(sol.objective) == pytest.approx(obj_ref, rel=1e-2, abs=1e-2)
    _, U, _, _ = mpc.split_solution(np.asarray(sol.x), CFG.horizon)
    np.testing.assert_allclose(U, U_ref, atol=0.1)
    # the same tolerances without the cap: the solver reports convergence, to the same solution
    uncapped = dataclasses.replace(settings, max_iter=4000)
    sol = jax.jit(lambda *a: admm_qp.solve_qp(*a, settings=uncapped))(*qp)
    assert int(sol.status) == admm_qp.SOLVED
    assert float(sol.objective) == pytest.approx(obj_ref, rel=1e-2, abs=1e-2)
    np.testing.assert_allclose(mpc.split_solution(np.asarray(sol.x), CFG.horizon)[1], U_ref, atol=0.1)


def test_occlusion_rho_scale_fewer_iterations_same_solution(croa_after_steps, croa_qp):
    """The planner's larger ADMM step on the occlusion rows (PlannerConfig.occlusion_rho_scale): on the real
    CROA QPs of seven closed-loop steps, uncapped at the planner's tolerances, it converges in far fewer
    iterations than equal row steps (median and total at most half; one QP's ratio varies with the host's
    float32 rounding: 0.16–0.73 seen), at least as close to Clarabel's solution (controls, objective)."""
    sc, _, _, outs = croa_after_steps
    qp = croa_qp
    scale = planner.qp_row_scale("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, CFG)
    chex.assert_shape(scale, qp.l.shape)
    mask = mpc.occlusion_row_mask("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, len(CFG.occlusion_steps))
    assert CFG.occlusion_rho_scale > 1 and np.all(scale[mask] == CFG.occlusion_rho_scale) and np.all(scale[~mask] == 1)
    # the mask is the CCP rows (one-sided, u finite or inf) and the 0 <= omega <= 1 rows
    assert mask.sum() == len(CFG.occlusion_steps) * CFG.num_samples * (sc.num_obstacles + 1)
    # ... located from the QP itself: exactly the rows that touch the omega columns (the last T*M variables)
    n_omega = len(CFG.occlusion_steps) * CFG.num_samples
    np.testing.assert_array_equal(mask, np.any(np.asarray(qp.A)[:, -n_omega:] != 0, axis=1))
    assert not mpc.occlusion_row_mask("rda", CFG.horizon, CFG.num_samples, sc.num_obstacles).any()
    x_ref, obj_ref = _solve_reference(qp)
    U_ref = mpc.split_solution(x_ref, CFG.horizon)[1]
    settings = planner.qp_settings("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, CFG)  # (any backend)
    uncapped = dataclasses.replace(settings, max_iter=4000)
    solve = jax.jit(lambda s, *a: admm_qp.solve_qp(*a, settings=uncapped, rho_row_scale=s))
    iters = []
    for step_qp in [o[2] for o in outs] + [qp]:
        sol_eq, sol = solve(jnp.ones(qp.l.shape), *step_qp), solve(jnp.asarray(scale, jnp.float32), *step_qp)
        assert int(sol_eq.status) == admm_qp.SOLVED and int(sol.status) == admm_qp.SOLVED
        iters.append((int(sol_eq.iterations), int(sol.iterations)))
    eq_iters, scaled_iters = np.asarray(iters).T
    assert np.median(scaled_iters) <= 0.5 * np.median(eq_iters), iters
    assert scaled_iters.sum() <= 0.5 * eq_iters.sum(), iters
    # accuracy on the last of them, croa_qp (sol_eq, sol are its two solves)
    err = lambda s: np.abs(mpc.split_solution(np.asarray(s.x), CFG.horizon)[1] - U_ref).max()  # noqa: E731
    assert err(sol) <= max(err(sol_eq), 0.02), (err(sol), err(sol_eq))
    assert abs(float(sol.objective) - obj_ref) <= abs(float(sol_eq.objective) - obj_ref) + 1e-3 * abs(obj_ref)
    # planning_problem gives the step's own QP and warm start: solved as the step solves it, the same iterations
    _, state, obs, _ = croa_after_steps
    qp2, init = jax.jit(planner.planning_problem)(state, obs)
    chex.assert_shape((init.x, init.z, init.y), ((qp.q.shape[0],), qp.l.shape, qp.l.shape))
    np.testing.assert_array_equal(np.asarray(qp2.A), np.asarray(qp.A))
    info = jax.jit(planner.get_planner("croa").step)(state, obs)[2]
    tail = mpc.num_tail_variables("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, len(CFG.occlusion_steps))
    sol_step = jax.jit(lambda *a: admm_qp.solve_qp(*a[:5], settings=settings, init=a[5], rho_row_scale=scale,
                                                   num_tail=tail))(*qp2, init)
    assert int(sol_step.iterations) == int(info.qp_iterations)
    # ... and the same solution: the step's planned states are the rollout of this solve's controls
    U_step = kinematics.clip_controls(mpc.split_solution(sol_step.x, CFG.horizon)[1], CFG.vehicle)
    np.testing.assert_allclose(np.asarray(kinematics.rollout(obs.ego, U_step, CFG.dt, CFG.vehicle)),
                               np.asarray(info.planned_states), atol=1e-4)


def test_mpc_qp_tight_x64_matches_clarabel(croa_qp, x64):
    qp32 = croa_qp
    qp = mpc.QPData(*(jnp.asarray(np.asarray(a, np.float64)) for a in qp32))
    x_ref, obj_ref = _solve_reference(qp)
    tight = admm_qp.ADMMSettings(eps_abs=1e-8, eps_rel=1e-8, max_iter=20000)
    sol = admm_qp.solve_qp(*qp, settings=tight)
    assert int(sol.status) == admm_qp.SOLVED
    assert float(sol.objective) == pytest.approx(obj_ref, rel=1e-5, abs=1e-6)
    S, U, _, _ = mpc.split_solution(np.asarray(sol.x), CFG.horizon)
    S_ref, U_ref, _, _ = mpc.split_solution(x_ref, CFG.horizon)
    np.testing.assert_allclose(S, S_ref, atol=1e-3)
    np.testing.assert_allclose(U, U_ref, atol=1e-3)
    # row-compressed products (ADMMSettings.sparse_row_nnz = 6, the structural bound of the MPC QP's
    # rows: dynamics 1 + 3 + 2): the concrete A is checked eagerly, same solution
    sol_s = admm_qp.solve_qp(*qp, settings=dataclasses.replace(tight, sparse_row_nnz=6))
    assert int(sol_s.status) == admm_qp.SOLVED
    assert float(sol_s.objective) == pytest.approx(obj_ref, rel=1e-5, abs=1e-6)
    np.testing.assert_allclose(mpc.split_solution(np.asarray(sol_s.x), CFG.horizon)[1], U_ref, atol=1e-3)


@pytest.fixture(scope="module")
def mpc_qps(croa_qp):
    """QP data of every MPC method on the nominal multilane scene: CROA's after 6 steps, RDA's and
    OMPC's at the first step."""
    sc = scenarios.multilane_nominal()
    obs = planner.oracle_observation(sc, sc.ego)
    qps = {"croa": croa_qp}
    for name in ("rda", "ompc"):
        state = planner.get_planner(name).init(sc, CFG, key=jax.random.PRNGKey(2))
        qps[name] = jax.jit(planner.planning_qp)(state, obs)
    return qps


def test_max_row_nnz_bounds_every_mpc_qp(mpc_qps):
    """mpc.MAX_ROW_NNZ is the row bound of every MPC method's A (what makes
    ``sparse_row_nnz=MAX_ROW_NNZ`` exact for the planners' traced A). The bicycle model's A_h, B_h
    are sparse, so real rows hold at most 4 (the bound is the structural one of dense A_h, B_h)."""
    for name, qp in mpc_qps.items():
        nnz = (np.asarray(qp.A) != 0).sum(axis=1)
        assert 4 <= nnz.max() <= mpc.MAX_ROW_NNZ, (name, nnz.max())


def test_column_nnz_bound_every_mpc_qp(mpc_qps):
    """mpc.column_nnz_bound is a column bound of every MPC method's A: outside its d fullest columns
    no column holds more than k non-zeros (tight for CROA: its 4 occlusion-step positions need the
    dense block, the other columns reach k); planner.qp_settings raises sparse_col_nnz and
    dense_columns to it (also for the shipped accelerator default, sparse_col_nnz=1), and the
    column-compressed solve of the real QPs gives the dense one's
    solution (float64)."""
    K = scenarios.multilane_nominal().num_obstacles
    T = len(CFG.occlusion_steps)
    for name, qp in mpc_qps.items():
        d, k = mpc.column_nnz_bound(name, CFG.horizon, CFG.num_samples, K, T)
        counts = np.sort((np.asarray(qp.A) != 0).sum(axis=0))[::-1]
        assert counts[d:].max() <= k, (name, counts[:8])
        if name == "croa":
            assert (d, k) == (4, 11) and counts[d - 1] > k and counts[d:].max() == k
        settings = planner.qp_settings(name, CFG.horizon, CFG.num_samples, K,
                                       dataclasses.replace(CFG, admm=dataclasses.replace(CFG.admm, sparse_col_nnz=1)))
        assert (settings.dense_columns, settings.sparse_col_nnz) == (d, k)
        cpu = planner.qp_settings(name, CFG.horizon, CFG.num_samples, K, CFG)  # the shipped default, on this CPU
        with mock.patch.object(jax, "default_backend", return_value="gpu"):  # and on an accelerator
            acc = planner.qp_settings(name, CFG.horizon, CFG.num_samples, K, CFG)
        assert (cpu.dense_columns, cpu.sparse_col_nnz, cpu.max_iter) == (d, k, 400), name
        assert (acc.dense_columns, acc.sparse_col_nnz, acc.max_iter, acc.accelerator_overrides) == (d, k, 250, ()), name
        if d:  # (the solves: the methods with dense columns; RDA's bound is the counts above)
            with jax.enable_x64(True):
                qp64 = [np.asarray(a, np.float64) for a in qp]
                full = admm_qp.solve_qp(*qp64, settings=DENSE)  # (compiled once with the tail test's)
                sol = admm_qp.solve_qp(*qp64, settings=settings)  # the concrete check accepts the bound
            assert int(sol.status) == int(full.status), name
            np.testing.assert_allclose(np.asarray(sol.x), np.asarray(full.x), rtol=1e-7, atol=1e-7, err_msg=name)
            with pytest.raises(ValueError, match="sparse_col_nnz"):
                admm_qp.solve_qp(*qp, settings=dataclasses.replace(settings, dense_columns=d - 1))
    with pytest.raises(ValueError, match="unknown MPC method"):
        mpc.column_nnz_bound("pf", CFG.horizon, CFG.num_samples, K)


def test_step_with_column_compression_uses_the_bound(croa_after_steps):
    """A CROA step whose config asks for column-compressed Âᵀ (``--admm sparse_col_nnz=1``) solves its
    QP with planner.qp_settings' bound (d = 4, k = 11 here): the standalone solve of the step's own QP
    and warm start with those settings gives the step's iterations and planned states."""
    sc, state, obs, _ = croa_after_steps
    cfg = dataclasses.replace(CFG, admm=dataclasses.replace(CFG.admm, sparse_col_nnz=1))
    state = state.replace(config=cfg)
    settings = planner.qp_settings("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, cfg)
    assert (settings.dense_columns, settings.sparse_col_nnz) == (4, 11)
    info = jax.jit(planner.get_planner("croa").step)(state, obs)[2]
    qp, init = jax.jit(planner.planning_problem)(state, obs)
    scale = planner.qp_row_scale("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, cfg)
    # (jitted as in the step: an eager float32 solve rounds differently and can take other iterations)
    tail = mpc.num_tail_variables("croa", CFG.horizon, CFG.num_samples, sc.num_obstacles, len(CFG.occlusion_steps))
    sol = jax.jit(lambda *a: admm_qp.solve_qp(*a[:5], settings=settings, init=a[5], rho_row_scale=scale,
                                              num_tail=tail))(*qp, init)
    chex.assert_shape(sol.x, qp.q.shape)
    assert int(sol.iterations) == int(info.qp_iterations)
    U = kinematics.clip_controls(mpc.split_solution(sol.x, CFG.horizon)[1], CFG.vehicle)
    np.testing.assert_allclose(np.asarray(kinematics.rollout(obs.ego, U, CFG.dt, CFG.vehicle)),
                               np.asarray(info.planned_states), atol=1e-4)


def test_max_tail_coupling_bounds_every_mpc_qp(mpc_qps):
    """The slacks after the states and controls are every MPC method's diagonal tail
    (mpc.num_tail_variables) and couple to at most mpc.MAX_TAIL_COUPLING head variables: the
    solver's concrete check accepts the real QPs at that bound and refuses one below it, and the
    eliminated solve gives the full-inverse solution (in float64: float32 solves of these QPs
    differ by ~0.3 % in objective with any rounding change, e.g. sparse_row_nnz)."""
    num_obstacles = scenarios.multilane_nominal().num_obstacles
    k = mpc.MAX_TAIL_COUPLING
    on = dataclasses.replace(DENSE, tail_elimination=True, tail_coupling_nnz=k)
    for name, qp in mpc_qps.items():
        t = mpc.num_tail_variables(name, CFG.horizon, CFG.num_samples, num_obstacles, len(CFG.occlusion_steps))
        assert t == qp.q.shape[0] - 5 * CFG.horizon
        if name != "rda":  # (RDA's tail, the collision slacks, is the first part of CROA's)
            with jax.enable_x64(True):
                qp64 = [np.asarray(a, np.float64) for a in qp]
                full = admm_qp.solve_qp(*qp64, settings=DENSE)
                sol = admm_qp.solve_qp(*qp64, settings=on, num_tail=t)
            assert int(sol.status) == int(full.status), name
            assert int(sol.iterations) == int(full.iterations), name
            np.testing.assert_allclose(np.asarray(sol.x), np.asarray(full.x), rtol=1e-7, atol=1e-7, err_msg=name)
        P, A = np.asarray(qp.P), np.abs(np.asarray(qp.A))
        h = P.shape[0] - t
        coupling = (np.abs(P[h:, :h]) + A[:, h:].T @ A[:, :h]) != 0
        worst = int(coupling.sum(axis=1).max())
        assert worst <= k, name  # OMPC's disc half-spaces have no θ part: 2
        assert worst == k or name == "ompc", name
        if worst == k:
            with pytest.raises(ValueError, match=f"couples to {k}"):
                admm_qp.solve_qp(*qp, settings=dataclasses.replace(on, tail_coupling_nnz=k - 1), num_tail=t)
    with pytest.raises(ValueError, match="MAX_TAIL_COUPLING"):
        PlannerConfig(admm=dataclasses.replace(CFG.admm, tail_coupling_nnz=2))


def test_ompc_and_pf_steps_shapes():
    sc = scenarios.multilane_nominal()
    for name in ("ompc", "pf"):
        pl = planner.get_planner(name)
        st = pl.init(sc, CFG, key=jax.random.PRNGKey(1))
        u, st2, info = jax.jit(pl.step)(st, planner.oracle_observation(sc, sc.ego))
        chex.assert_shape(u, (2,))
        chex.assert_shape(info.planned_states, (CFG.horizon + 1, 3))
        chex.assert_shape(st2.controls, (CFG.horizon, 2))
        assert np.all(np.isfinite(np.asarray(u))), name
        assert int(st2.t) == 1


def _shift_obstacle_onto_ego(sc):
    o = sc.obstacles
    center = o.center.at[0, :2].set(sc.ego[:2] + jnp.array([1.0, 0.0]))
    return sc.replace(obstacles=o.replace(center=center))


def test_bad_input_clear_errors_and_traced_status():
    sc = scenarios.multilane_nominal()
    bad = _shift_obstacle_onto_ego(sc)
    for name in ("croa", "pf"):
        with pytest.raises(ValueError, match="collision"):
            planner.get_planner(name).init(bad, CFG, key=jax.random.PRNGKey(0))
    behind = sc.replace(target_mean=sc.ego[:2] - jnp.array([20.0, 0.0]))
    with pytest.raises(ValueError, match="behind"):
        planner.get_planner("rda").init(behind, CFG, key=jax.random.PRNGKey(0))
    # traced (inside jit, no eager validation): documented status, no NaN — safety flag and emergency stop
    pf = planner.get_planner("pf")

    @jax.jit
    def run(scn):
        st = pf.init(scn, CFG, key=jax.random.PRNGKey(0))
        return pf.step(st, planner.oracle_observation(scn, scn.ego))

    u, _, info = run(bad)
    assert bool(info.collision_risk)
    assert float(u[0]) == 0.0 and np.all(np.isfinite(np.asarray(u)))


def test_validation_of_a_closed_over_scenario_under_jit():
    """A concrete scenario closed over by a jitted function is still validated eagerly (no tracer error)."""
    sc = scenarios.multilane_nominal()
    pf = planner.get_planner("pf")

    def first_control(scn):
        st = pf.init(scn, CFG, key=jax.random.PRNGKey(0))
        return pf.step(st, planner.oracle_observation(scn, scn.ego))[0]

    u = jax.jit(lambda: first_control(sc))()
    chex.assert_shape(u, (2,))
    np.testing.assert_allclose(np.asarray(u), np.asarray(first_control(sc)), rtol=1e-5, atol=1e-6)
    bad = _shift_obstacle_onto_ego(sc)
    with pytest.raises(ValueError, match="collision"):
        jax.jit(lambda: first_control(bad))()


def test_box_clearance_matches_shapely():
    shapely = pytest.importorskip("shapely.geometry")
    rng = np.random.default_rng(3)
    n = 400
    ca, cb = rng.uniform(-6, 6, (n, 2)), rng.uniform(-6, 6, (n, 2))
    sa, sb = rng.uniform(0.5, 5, (n, 2)), rng.uniform(0.5, 5, (n, 2))
    ya, yb = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    yb[:100] = ya[:100] + rng.choice([0.0, 0.5 * np.pi, np.pi], 100)  # parallel edges: edge-edge closest pairs

    def box(c, s, y):
        return geometry.Box(center=jnp.concatenate([c, jnp.ones(1)]), size=jnp.concatenate([s, jnp.ones(1)]), yaw=y)

    f = jax.jit(jax.vmap(lambda c1, s1, y1, c2, s2, y2: mpc.box_clearance(box(c1, s1, y1), box(c2, s2, y2))))
    got = np.asarray(f(*(jnp.asarray(a, jnp.float32) for a in (ca, sa, ya, cb, sb, yb))))
    chex.assert_shape(got, (n,))
    verts = jax.vmap(lambda c, s, y: geometry.box_vertices(box(c, s, y)))
    va = np.asarray(verts(jnp.asarray(ca), jnp.asarray(sa), jnp.asarray(ya)))
    vb = np.asarray(verts(jnp.asarray(cb), jnp.asarray(sb), jnp.asarray(yb)))
    want = np.array([shapely.Polygon(a).distance(shapely.Polygon(b)) for a, b in zip(va, vb)])
    np.testing.assert_allclose(got, want, atol=2e-4)
    assert (want == 0).any() and (want > 0).any()
    # 0 exactly where the separating-axis test of geometry.boxes_overlap finds an overlap, and for touching
    # boxes (an edge shared, a corner on an edge): touching counts as overlap in both
    hit = np.asarray(jax.jit(jax.vmap(lambda c1, s1, y1, c2, s2, y2: geometry.boxes_overlap(box(c1, s1, y1), box(c2, s2, y2))))(
        *(jnp.asarray(a, jnp.float32) for a in (ca, sa, ya, cb, sb, yb))))
    np.testing.assert_array_equal(got == 0, hit)
    touch = [((0.0, 0.0), (4.0, 2.0), 0.0, (4.0, 0.5), (4.0, 2.0), 0.0),  # edge against edge
             ((0.0, 0.0), (2.0, 2.0), 0.0, (1.0 + np.sqrt(0.5), 0.0), (1.0, 1.0), 0.25 * np.pi)]  # corner on an edge
    t = np.asarray(f(*(jnp.asarray(np.array([p[i] for p in touch]), jnp.float32) for i in range(6))))
    np.testing.assert_allclose(t, 0.0, atol=1e-6)
    # the gradient in the first box's centre: finite everywhere (overlap included), central differences
    # where the boxes are apart
    g = jax.jit(jax.vmap(jax.grad(lambda c1, s1, y1, c2, s2, y2: mpc.box_clearance(box(c1, s1, y1), box(c2, s2, y2)))))
    with jax.enable_x64(True):
        args64 = [jnp.asarray(a, jnp.float64) for a in (ca, sa, ya, cb, sb, yb)]
        grad = np.asarray(g(*args64))
        chex.assert_shape(grad, (n, 2))
        assert np.all(np.isfinite(grad))
        h = 1e-6
        for j in range(2):
            e = np.zeros(2)
            e[j] = h
            fd = (np.asarray(f(args64[0] + e[None], *args64[1:])) - np.asarray(f(args64[0] - e[None], *args64[1:]))) / (2 * h)
            apart = want > 1e-2
            np.testing.assert_allclose(grad[apart, j], fd[apart], atol=1e-5)


def _pocket_scene():
    """Ego in the lowest lane facing a car 1.4 m ahead, road edge on its right (the run-7 pocket)."""
    sc = scenarios.multilane_nominal()
    lanes = np.asarray(sc.road.lane_centers)
    y0 = float(lanes[0])
    car = Box(center=jnp.array([[12.0, y0 - 0.3, 0.95]]), size=jnp.array([[5.1, 2.0, 1.9]]), yaw=jnp.zeros((1,)))
    return sc, car, y0


def test_dead_end_pocket_open_road_and_near_target():
    shapely = pytest.importorskip("shapely.geometry")
    sc, car, y0 = _pocket_scene()
    lanes = sc.road.lane_centers.astype(jnp.float32)
    far_target = jnp.array([60.0, 0.0])
    f = jax.jit(lambda pose, u, obs, tgt: planner.dead_end(pose, u, obs, tgt, jnp.float32(CFG.d0), lanes, CFG))
    half_len = 0.5 * CFG.vehicle.length
    # nose 1.4 m from the car's rear face, heading down into the road edge, stopped: every lane
    # rollout (heading bound 0.5 rad, steering rate limits) hits the car -> a dead end
    pocket = jnp.array([12.0 - 2.55 - 1.4 - half_len, y0 - 0.6, -0.5])
    stopped = jnp.zeros((2,))
    out = f(pocket, stopped, car, far_target)
    chex.assert_shape(out, ())
    assert bool(out)
    # independent check of the claim: every lane rollout's closest approach, by shapely over its states
    car_poly = shapely.Polygon(np.asarray(geometry.box_vertices(jax.tree_util.tree_map(lambda a: a[0], car))))
    rollouts = jax.jit(jax.vmap(lambda y: kinematics.rollout(pocket, planner.lane_candidate(pocket, stopped, y, CFG),
                                                             CFG.dt, CFG.vehicle)))(lanes)
    for S in np.asarray(rollouts):
        closest = min(shapely.Polygon(np.asarray(geometry.box_vertices(geometry.ego_box(jnp.asarray(st), CFG.vehicle))))
                      .distance(car_poly) for st in S[1:])
        assert closest < 0.5 * CFG.d0
    # the same car 20 m further away: an escape exists
    far_car = car.replace(center=car.center.at[0, 0].add(20.0))
    assert not bool(f(pocket, stopped, far_car, far_target))
    # within standoff + 2 m of the target, stopping is the goal: not a dead end
    near_target = pocket[:2] + jnp.array([CFG.standoff + 1.0, 0.0])
    assert not bool(f(pocket, stopped, car, near_target))
    # batched over poses equals the loop
    poses = jnp.stack([pocket, pocket.at[0].add(-20.0)])
    chex.assert_shape(jax.vmap(lambda p: f(p, stopped, car, far_target))(poses), (2,))
    batched = np.asarray(jax.vmap(lambda p: f(p, stopped, car, far_target))(poses))
    np.testing.assert_array_equal(batched, [bool(f(p, stopped, car, far_target)) for p in poses])
    np.testing.assert_array_equal(batched, [True, False])  # 20 m further back the ego can still steer out


def test_build_qp_rows_are_the_documented_rows(croa_after_steps):
    """Every row block of mpc.build_qp's A (a scatter into _a_layout's constants) against the module
    docstring's definition, evaluated in numpy at a random x from the pieces it is built from (the
    linearised dynamics, the collision half-spaces, the CCP / line-of-sight rows); and _a_layout's
    entries are exactly structural_pattern's (the two statements of A's pattern agree)."""
    from croa_jax import ccp

    _, state_croa, obs_croa, _ = croa_after_steps
    sc = scenarios.multilane_nominal()
    H, M, dt, veh = CFG.horizon, CFG.num_samples, CFG.dt, CFG.vehicle
    steps = tuple(CFG.occlusion_steps)
    rng = np.random.default_rng(0)
    for method in mpc.METHODS_MPC:
        if method == "croa":
            state, obs = state_croa, obs_croa
        else:
            obs = planner.oracle_observation(sc, sc.ego)
            state = planner.get_planner(method).init(sc, CFG, key=jax.random.PRNGKey(2))
        _, samples, weights = planner._draw(state, obs)
        data = planner.mpc_step_data(state, obs, samples, weights)
        qp = jax.jit(lambda d, method=method: mpc.build_qp(method, d, CFG))(data)
        K = data.obstacles.yaw.shape[0]
        n, m = mpc.qp_sizes(method, H, M, K, len(steps))
        chex.assert_shape(qp.A, (m, n))
        A = np.asarray(qp.A, np.float64)
        x = rng.normal(size=n)
        got = A @ x
        S, U, sig, e = (np.asarray(a) for a in mpc.split_solution(x, H))
        A_d, B_d, _ = (np.asarray(a, np.float64) for a in kinematics.linearize(data.nominal_states[:-1], data.nominal_controls, dt, veh))
        prev_s = np.concatenate([np.zeros((1, 3)), S[:-1]])
        prev_u = np.concatenate([np.zeros((1, 2)), U[:-1]])
        want = [
            (S - np.einsum("hij,hj->hi", np.concatenate([np.zeros((1, 3, 3)), A_d[1:]]), prev_s)
             - np.einsum("hij,hj->hi", B_d, U)).reshape(-1),  # 1. s_h − A s_{h−1} − B u_{h−1} (s_0 is data)
            U.reshape(-1),  # 2. control bounds
            (U - prev_u).reshape(-1),  # 3. rate limits (u_{−1} is data)
            S.reshape(-1),  # 4. state box
        ]
        if method == "ompc":
            a_c, _ = mpc.disc_halfspaces(data.nominal_states, data.obstacles, data.d0, veh)
        else:
            a_c, _ = mpc.dual_halfspaces(data.nominal_states, data.obstacles, data.d0, veh, CFG.collision)
        want.append((np.einsum("hkd,hd->hk", np.asarray(a_c, np.float64), S) - sig[:, None]).reshape(-1))  # 5.
        want.append(sig)
        if method == "croa":
            centers, radii = ccp.shadow_discs(data.samples, data.obstacles)
            for j, hh in enumerate(steps):
                G, _, _ = ccp.ccp_rows(data.nominal_states[hh, :2], data.samples, centers, radii)
                om = e[j * M:(j + 1) * M]
                want.append((np.asarray(G, np.float64) @ S[hh - 1, :2] - om[:, None]).reshape(-1))  # 6. CCP rows
                want.append(om)
        elif method == "ompc":
            G, _, _ = mpc.los_rows(data.nominal_states[H, :2], data.target_mean, data.obstacles)
            want.append(np.asarray(G, np.float64) @ S[H - 1, :2] + e)
            want.append(e)
        np.testing.assert_allclose(got, np.concatenate(want), rtol=1e-6, atol=1e-6, err_msg=method)
        A0, rows, cols = mpc._a_layout(method, H, M, K, steps)
        layout = A0 != 0
        layout[rows, cols] = True
        assert len(set(zip(rows.tolist(), cols.tolist()))) == rows.size, method  # each entry written once
        np.testing.assert_array_equal(layout, mpc.structural_pattern(method, H, M, K, steps).mask(), err_msg=method)


def test_dead_end_penalty_validation():
    with pytest.raises(ValueError, match="dead_end_penalty"):
        PlannerConfig(dead_end_penalty=-1.0)


def test_structural_pattern_covers_every_mpc_qp(mpc_qps):
    """mpc.structural_pattern holds every non-zero of every MPC method's real A, within the row bound
    MAX_ROW_NNZ, the column bound column_nnz_bound and the tail coupling bound MAX_TAIL_COUPLING (the
    slot counts the planners give the solver); planner.qp_settings hands it to the solver exactly where
    the resolved settings compress a form (off the CPU), and the pattern-indexed solve of the real QPs
    gives the dense one's solution (float64)."""
    K = scenarios.multilane_nominal().num_obstacles
    steps = tuple(CFG.occlusion_steps)
    for name, qp in mpc_qps.items():
        pattern = mpc.structural_pattern(name, CFG.horizon, CFG.num_samples, K, steps)
        chex.assert_equal(pattern.shape, np.shape(qp.A))
        mask, nz = pattern.mask(), np.asarray(qp.A) != 0
        assert not np.any(nz & ~mask), name
        assert mask.sum(axis=1).max() == mpc.MAX_ROW_NNZ and mask.sum(axis=1).min() >= 1, name
        d, k = mpc.column_nnz_bound(name, CFG.horizon, CFG.num_samples, K, len(steps))
        assert np.sort(mask.sum(axis=0))[::-1][d:].max() <= k, name
        t = mpc.num_tail_variables(name, CFG.horizon, CFG.num_samples, K, len(steps))
        h = mask.shape[1] - t
        coupling = (mask[:, h:].T.astype(int) @ mask[:, :h]) > 0  # (t, h): the tail-head pattern of K
        assert coupling.sum(axis=1).max() <= mpc.MAX_TAIL_COUPLING, name
        assert planner.qp_settings(name, CFG.horizon, CFG.num_samples, K, CFG).sparsity_pattern == pattern  # (CPU)
        with mock.patch.object(jax, "default_backend", return_value="gpu"):
            acc = planner.qp_settings(name, CFG.horizon, CFG.num_samples, K, CFG)
            off = planner.qp_settings(name, CFG.horizon, CFG.num_samples, K,
                                      dataclasses.replace(CFG, structural_pattern=False))
        assert acc.sparsity_pattern == pattern and off.sparsity_pattern is None, name
        if name == "croa":  # every form at the pattern's indices (rows, columns, tail coupling)
            with jax.enable_x64(True):
                qp64 = [np.asarray(a, np.float64) for a in qp]
                full = admm_qp.solve_qp(*qp64, settings=DENSE)  # (compiled once with the column test's)
                sol = admm_qp.solve_qp(*qp64, settings=dataclasses.replace(acc, max_iter=CFG.admm.max_iter),
                                       num_tail=t)  # the concrete checks accept the pattern
            assert int(sol.status) == int(full.status) and int(sol.iterations) == int(full.iterations)
            np.testing.assert_allclose(np.asarray(sol.x), np.asarray(full.x), rtol=1e-7, atol=1e-7)
    with pytest.raises(ValueError, match="occlusion steps"):
        mpc.structural_pattern("croa", CFG.horizon, CFG.num_samples, K, (0,))
    with pytest.raises(ValueError, match="unknown MPC method"):
        mpc.structural_pattern("pf", CFG.horizon, CFG.num_samples, K)


def test_batched_step_solves_at_full_precision_off_the_cpu(croa_after_steps, monkeypatch, jaxpr_eqns):
    """The vmapped CROA step traced as for a GPU (default backend reported as "gpu", the accelerator
    settings): every matrix product that the QP solver's code makes is at ``Precision.HIGHEST``, the
    batched refactorisation's included (session 25: it ran in TF32 on an H100)."""
    sc, state, obs, _ = croa_after_steps
    croa = planner.get_planner("croa")
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), (state, obs))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    jaxpr = jax.make_jaxpr(jax.vmap(croa.step))(*batch).jaxpr
    solver = []
    for e in jaxpr_eqns(jaxpr):
        tb = e.source_info.traceback
        if e.primitive.name == "dot_general" and tb is not None and any(
                f.file_name.endswith("admm_qp.py") for f in tb.frames):
            solver.append((e.params["precision"], [f.function_name for f in tb.frames
                                                   if f.file_name.endswith("admm_qp.py")][:1]))
    assert len(solver) >= 6, solver  # scaling, iteration, residuals, infeasibility, refactorisation, objective
    assert any(where == ["_refactor_if"] for _, where in solver), solver
    highest = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)
    assert all(p == highest for p, _ in solver), [s for s in solver if s[0] != highest]
