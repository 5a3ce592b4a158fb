"""Planner step latency and batched throughput (issue 4 benchmark).

Run: ``python benchmarks/bench_planner.py [--batches 1,64,1024] [--methods croa,rda,ompc,pf] [--repeats 5]
[--qp-batching auto|vmap|sequential] [--sparse-rows K] [--admm 'adaptive_rho=False,...']
[--config 'occlusion_rho_scale=1.0,...'] [--host-devices 8] [--split-devices 2,8]``
(``--methods ""`` skips the single-step part).

Prints one JSON line per measurement ``{name, machine, value, unit, reference,
reference_value, ratio, goal, met}``:

* ``planner_step_ms/<method>``: one jitted, warm planner step for ONE
  multilane scenario (K = 6, H = 10), state taken after 6 closed-loop steps
  on the nominal scene (warm start, active occlusion rows). For CROA the
  reference is the same MPC step written with cvxpy (what the paper used):
  ``outer_iterations`` solves of the identical QP data (Clarabel), problem
  construction included; goal ≤ 10 ms.
* ``planner_compile_s/<method>``: compile time of that step (not a goal).
* ``planner_step_non_qp_ms/croa``: the part of that step outside the ADMM
  solves (target samples, shifted nominal, candidate selection, the QP
  assembly with its collision duals and CCP rows, safety check), jitted
  alone; the rest of the step is ``outer_iterations`` QP solves.
* ``planner_throughput/<method>/B=<B>``: scenario-steps per second of
  ``jit(vmap(step))`` over B scenarios (jittered multilane); goal for CROA at
  B = 1024: a batch in well under a second, i.e. ≥ 1024 scenario-steps/s.
  With ``--host-devices N`` also ``... [k CPU devices]``: the batch split over
  the first k XLA:CPU devices, for k = N or each k of ``--split-devices``, all
  timed in the same interleaved rounds as the unsplit batch.
  The entry also records the mean / max ADMM iterations per scenario-step and
  the ADMM batching and sparsity used (``--qp-batching``, ``--sparse-rows``).
  These scenario-steps are the first of each closed loop (the planner's cold
  start).
* ``planner_throughput_warm/<method>/B=<B>``: the same after ``--warm-steps``
  closed-loop steps of the batch (default 6; oracle observations, the
  kinematics applied), i.e. warm-started QPs as inside a rollout; not a goal
  entry.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import common  # noqa: E402
from croa_jax import kinematics, mpc, planner, scenarios, sharding  # noqa: E402
from croa_jax.evaluation import override_admm_settings  # noqa: E402


def common_overrides(text: str) -> dict:
    """``"k=v,k2=v2"`` → ``{k: literal(v)}`` (Python literals; other values stay strings, e.g. ``batching=vmap``)."""
    from croa_jax.evaluation import parse_overrides

    return parse_overrides(text, "overrides", bare_strings=True)


def _warm_state(name, sc, cfg, steps=6):
    pl = planner.get_planner(name)
    step = jax.jit(pl.step)
    state = pl.init(sc, cfg, key=jax.random.PRNGKey(0))
    pose = sc.ego
    for _ in range(steps):
        u, state, _ = step(state, planner.oracle_observation(sc, pose))
        pose = kinematics.step(pose, u, cfg.dt, cfg.vehicle)
    return pl, state, planner.oracle_observation(sc, pose)


def _non_qp_part(state, obs):
    """Everything a CROA/RDA/OMPC step computes besides the ADMM solves (first outer iteration)."""
    cfg = state.config
    _, samples, weights = planner._draw(state, obs)
    data = planner.mpc_step_data(state, obs, samples, weights)
    if cfg.candidates:
        data = planner.select_nominal(state.method, data, obs.road.lane_centers.astype(obs.ego.dtype), cfg)
    qp = mpc.build_qp(state.method, data, cfg)
    u0 = data.nominal_controls[0]
    control, risk, clear = planner._safety(obs.ego, u0, state.u_prev, obs, state.d0, cfg)
    occ, _ = planner._predicted_occlusion(data.nominal_states[-1, :2], samples, weights, obs.obstacles)
    return qp, control, risk, clear, occ


def _cvxpy_step_time(qp, outer, repeats):
    import cvxpy as cp

    P, q, A, l, u = (np.asarray(a, dtype=np.float64) for a in qp)
    lo_f, up_f = l > -1e19, u < 1e19
    eq = lo_f & up_f & (np.abs(u - l) < 1e-9)

    def solve():
        x = cp.Variable(q.shape[0])
        cons = [A[eq] @ x == l[eq], A[lo_f & ~eq] @ x >= l[lo_f & ~eq], A[up_f & ~eq] @ x <= u[up_f & ~eq]]
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(0.5 * (P + P.T))) + q @ x), cons)
        prob.solve(solver=cp.CLARABEL)
        return prob.value

    solve()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(outer):
            solve()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description="planner latency / throughput")
    ap.add_argument("--batches", default="1,64,1024")
    ap.add_argument("--methods", default="croa,rda,ompc,pf")
    ap.add_argument("--throughput-methods", default="croa,rda,pf")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--qp-batching", default="", choices=["", "auto", "vmap", "sequential"],
                    help="override ADMMSettings.batching of the planner's QPs (default: the planner's, 'auto')")
    ap.add_argument("--sparse-rows", type=int, default=None,
                    help="override ADMMSettings.sparse_row_nnz (0: dense A products; 6 bounds the planner QP's rows)")
    ap.add_argument("--admm", default="", help="more ADMMSettings overrides, e.g. 'adaptive_rho=False,max_iter=200'")
    ap.add_argument("--config", default="", help="PlannerConfig overrides, e.g. 'occlusion_rho_scale=1.0'")
    ap.add_argument("--warm-steps", type=int, default=6,
                    help="closed-loop steps before the warm throughput entries (0 skips them)")
    ap.add_argument("--host-devices", type=int, default=1,
                    help="XLA:CPU devices (set before JAX starts); with N > 1 the throughput is also measured with the "
                         "batch split over the N devices (shard_map, as croa-jax evaluate does)")
    ap.add_argument("--split-devices", default="",
                    help="comma-separated device counts k (2 ≤ k ≤ --host-devices) to split the batch over, each timed "
                         "in the same interleaved rounds as the unsplit batch (default: all --host-devices); more "
                         "devices than cores can pay on a CPU, see benchmarks/report_notes.md")
    args = ap.parse_args(argv)
    if args.warm_steps < 0:
        ap.error(f"--warm-steps must be >= 0, got {args.warm_steps}")
    splits = common.parse_split_devices(ap, args.split_devices, args.host_devices) or (
        [args.host_devices] if args.host_devices > 1 else [])
    if args.host_devices > 1:  # before JAX starts its CPU backend, as the console script does
        from croa_jax import cli

        cli.configure_xla(["--host-devices", str(args.host_devices)])
    machine = common.machine_label()
    cfg = dataclasses.replace(planner.PlannerConfig(), **common_overrides(args.config))
    admm = override_admm_settings(cfg.admm, args.admm)
    if args.qp_batching:
        admm = override_admm_settings(admm, f"batching={args.qp_batching}")
    if args.sparse_rows is not None:
        admm = override_admm_settings(admm, f"sparse_row_nnz={args.sparse_rows}")
    cfg = dataclasses.replace(cfg, admm=admm)
    used = admm.for_backend()  # what the solves run with on this backend
    variant = {"qp_batching": used.batching, "sparse_row_nnz": used.sparse_row_nnz,
               "inverse_refinement": used.inverse_refinement, "admm_overrides": args.admm,
               "config_overrides": args.config}
    sc = scenarios.multilane_nominal()
    for name in [m for m in args.methods.split(",") if m]:
        pl, state, obs = _warm_state(name, sc, cfg)
        timing = common.time_call(jax.jit(pl.step), state, obs, repeats=args.repeats, min_time_s=1.0)
        ref_name, ref_val = None, None
        if name == "croa":
            qp = jax.jit(planner.planning_qp)(state, obs)
            ref_name, ref_val = "cvxpy+clarabel, same QP x outer_iterations", 1e3 * _cvxpy_step_time(qp, cfg.outer_iterations, 3)
        goal = "<= 10 ms" if name == "croa" else None
        common.emit(common.make_entry(f"planner_step_ms/{name}", 1e3 * timing.median_s, "ms", ref_name, ref_val,
                                      goal=goal, met="auto" if goal else None, machine=machine))
        common.emit(common.make_entry(f"planner_compile_s/{name}", timing.compile_s, "s", machine=machine))
        if name == "croa":
            part = common.time_call(jax.jit(_non_qp_part), state, obs, repeats=args.repeats, min_time_s=1.0)
            common.emit(common.make_entry("planner_step_non_qp_ms/croa", 1e3 * part.median_s, "ms", machine=machine,
                                          step_ms=1e3 * timing.median_s, outer_iterations=cfg.outer_iterations))
    gen = scenarios.get_scenario("multilane")
    for name in [m for m in args.throughput_methods.split(",") if m]:
        pl = planner.get_planner(name)
        for B in (int(b) for b in args.batches.split(",")):
            batch = gen(jax.random.PRNGKey(B), B)
            states = jax.vmap(lambda s, k: pl.init(s, cfg, key=k))(batch, jax.random.split(jax.random.PRNGKey(1), B))
            obs = jax.vmap(lambda s: planner.oracle_observation(s, s.ego))(batch)
            fn = jax.jit(jax.vmap(pl.step))
            devs = jax.devices("cpu") if jax.default_backend() == "cpu" else []
            sharded = {k: jax.jit(sharding.split_batch(jax.vmap(pl.step), devs[:k]))
                       for k in splits if k <= len(devs) and B % k == 0}
            goal = ">= 1024 scenario-steps/s" if (name == "croa" and B == 1024) else None
            _emit_throughput(f"planner_throughput/{name}/B={B}", fn, sharded, states, obs, args.repeats, goal,
                             machine, variant)
            if args.warm_steps:
                states, obs = common.closed_loop(fn, batch, states, cfg, args.warm_steps)
                _emit_throughput(f"planner_throughput_warm/{name}/B={B}", fn, sharded, states, obs, args.repeats,
                                 None, machine, dict(variant, warm_steps=args.warm_steps))


def _emit_throughput(name, fn, sharded, states, obs, repeats, goal, machine, variant):
    """Time ``fn`` (jit(vmap(step))) on one batch and emit its scenario-steps/s entry, and for each
    ``sharded[k]`` (the same batch split over the first k XLA:CPU devices) an entry ``... [k CPU devices]``;
    all of them timed in the same interleaved rounds (:func:`common.time_calls_interleaved`)."""
    B = int(np.shape(obs.target_mean)[0])
    timings = common.time_calls_interleaved({None: fn, **sharded}, states, obs, repeats=max(2, repeats // 2))
    info = fn(states, obs)[2]
    for k, timing in timings.items():
        entry = dict(batch_time_s=timing.median_s, compile_s=timing.compile_s, **variant)
        if k is None:
            entry.update(qp_iterations_mean=float(np.mean(np.asarray(info.qp_iterations))),
                         qp_iterations_max=int(np.max(np.asarray(info.qp_iterations))))
        common.emit(common.make_entry(name if k is None else f"{name} [{k} CPU devices]", B / timing.median_s,
                                      "scenario-steps/s", goal=goal, met="auto" if goal else None, machine=machine,
                                      **entry))


if __name__ == "__main__":
    main()
