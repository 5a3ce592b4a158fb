"""Real CROA QPs saved to a file with their reference solution, solved later by any checkout's solver.

A per-QP check of a solver change on the GPU machine, which has no Clarabel: the QPs and their
float64 Clarabel reference are made here, the file travels with the working tree, and each checkout
(an untracked folder holding an older commit's ``croa_jax``, or the root) solves the same QPs there.
Session 25 used it to show that two explicit-inverse formulas solve CROA's warm QPs equally well one
by one (``docs/performance_history.md``).

Usage::

    python benchmarks/saved_croa_qps.py make OUT.npz [--batch 512] [--steps 6]
    python benchmarks/saved_croa_qps.py solve QPS.npz [--checkout DIR] [--tag NAME] [--accelerator-settings]
        [--save SOL.npz] [--admm 'k=v,...']

``make`` runs ``--steps`` closed-loop CROA steps on ``--batch`` jittered multilane scenarios (as
:func:`benchmarks.bench_admm_qp.croa_qps`), saves each step's QP (P, q, A, l, u), the warm start the
planner gives it, the occlusion rows' step scale and Clarabel's controls ``U*`` (needs the test extras).
``solve`` imports ``croa_jax`` from ``--checkout`` (default: this one), solves the saved QPs in one
jitted ``solve_qp_batch`` with the planner's settings for the default backend (``--accelerator-settings``:
the GPU's, applied on the CPU too) and prints one JSON line: time of the batch, solved fraction,
mean iterations and ``max |U − U*|`` per QP (median, mean, 90th percentile, max).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make(path: str, batch: int, steps: int) -> None:
    sys.path.insert(0, _ROOT)
    from benchmarks.bench_admm_qp import clarabel_x, croa_qps

    qp, init, ws, cfg, K = croa_qps(batch, steps)
    H = cfg.horizon
    arrays = {f"qp_{k}": np.asarray(v) for k, v in qp._asdict().items()}
    arrays.update({f"init_{k}": np.asarray(v) for k, v in init._asdict().items() if v is not None})
    qps = [tuple(np.asarray(a[i], np.float64) for a in qp) for i in range(batch)]
    arrays["u_ref"] = np.stack([clarabel_x(*p)[3 * H: 5 * H] for p in qps])
    np.savez_compressed(path, ws=np.asarray(ws), num_obstacles=K, steps=steps, **arrays)
    print(json.dumps({"wrote": path, "batch": batch, "steps": steps, "n": int(qp.q.shape[-1]), "m": int(qp.l.shape[-1])}))


def solve(path: str, checkout: str, tag: str, accelerator_settings: bool, save: str | None, admm: str = "") -> None:
    checkout = os.path.abspath(checkout)
    sys.path.insert(0, checkout)
    import jax
    import jax.numpy as jnp

    import croa_jax
    from croa_jax import admm_qp, mpc, planner

    if not os.path.abspath(croa_jax.__file__).startswith(checkout + os.sep):
        raise SystemExit(f"croa_jax came from {croa_jax.__file__}, not from {checkout}")
    d = np.load(path)
    P, q, A, l, u = (jnp.asarray(d[f"qp_{k}"]) for k in ("P", "q", "A", "l", "u"))
    init = admm_qp.QPInit(**{k: jnp.asarray(d[f"init_{k}"]) for k in ("x", "z", "y", "rho")})
    ws, u_ref = jnp.asarray(d["ws"]), d["u_ref"]
    cfg = planner.PlannerConfig()
    if accelerator_settings:
        a = cfg.admm
        cfg = dataclasses.replace(cfg, admm=dataclasses.replace(a, accelerator_overrides=(), batching="vmap",
                                                                 **dict(a.accelerator_overrides)))
    if admm:
        from croa_jax.evaluation import override_admm_settings

        cfg = dataclasses.replace(cfg, admm=override_admm_settings(cfg.admm, admm))
    settings = planner.qp_settings("croa", cfg.horizon, cfg.num_samples, int(d["num_obstacles"]), cfg)
    H = cfg.horizon
    tail = mpc.num_tail_variables("croa", H, cfg.num_samples, 0, len(cfg.occlusion_steps))
    f = jax.jit(lambda ini, *qp: admm_qp.solve_qp_batch(*qp, settings=settings, init=ini, rho_row_scale=ws,
                                                        num_tail=tail))
    jax.block_until_ready(f(init, P, q, A, l, u))
    t0 = time.perf_counter()
    sol = jax.block_until_ready(f(init, P, q, A, l, u))
    t = time.perf_counter() - t0
    x, it, status = np.asarray(sol.x), np.asarray(sol.iterations), np.asarray(sol.status)
    err = np.abs(x[:, 3 * H: 5 * H].astype(np.float64) - u_ref).max(axis=1)
    print(json.dumps({"tag": tag or os.path.basename(checkout), "backend": jax.default_backend(), "batch": len(x),
                      "batch_time_s": t, "solved_fraction": float(np.mean(status == admm_qp.SOLVED)),
                      "iterations_mean": float(it.mean()), "u_err_median": float(np.median(err)),
                      "u_err_mean": float(err.mean()), "u_err_p90": float(np.percentile(err, 90)),
                      "u_err_max": float(err.max())}), flush=True)
    if save:
        np.savez(save, x=x, iterations=it, status=status, u_err=err)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    mk = sub.add_parser("make", help="save real CROA QPs and their Clarabel reference")
    mk.add_argument("out")
    mk.add_argument("--batch", type=int, default=512)
    mk.add_argument("--steps", type=int, default=6, help="closed-loop steps before the saved QPs (0: the first)")
    sv = sub.add_parser("solve", help="solve saved QPs with a checkout's croa_jax")
    sv.add_argument("qps")
    sv.add_argument("--checkout", default=_ROOT, help="folder whose croa_jax to import (default: this checkout)")
    sv.add_argument("--tag", default="")
    sv.add_argument("--accelerator-settings", action="store_true",
                    help="the planner's GPU settings (accelerator_overrides applied) on any backend")
    sv.add_argument("--save", default=None, help="write x, iterations, status and |U − U*| per QP (.npz)")
    sv.add_argument("--admm", default="", help="ADMMSettings overrides of the planner's, 'k=v,k2=v2' (as --admm of "
                    "croa-jax evaluate)")
    args = ap.parse_args(argv)
    if args.cmd == "make":
        if args.batch < 1 or args.steps < 0:
            raise SystemExit("--batch must be >= 1 and --steps >= 0")
        make(args.out, args.batch, args.steps)
    else:
        solve(args.qps, args.checkout, args.tag, args.accelerator_settings, args.save, args.admm)


if __name__ == "__main__":
    main()
