"""Tune ρ and d0 of CROA by gradient descent through the closed loop, from a deliberately poor start.

The start ρ is 100× the planner's default: C_tar dominates the MPC objective,
CROA behaves like RDA (shortest path, no view seeking) and the target stays
hidden. Adam on (log ρ, d̃0) over a training batch of jittered multilane
scenarios (gradients through the rollout, the MPC iterations and every QP
solve: croa_jax.tuning) should bring ρ back down; the held-out evaluation
(oracle perception, lidar target points, 20 s runs) is printed before and
after, with 95 % bootstrap confidence intervals.

Run (minutes on a 2-core CPU; smaller --batch / --heldout / --iterations are faster)::

    python examples/tune_from_poor_start.py --out results/tune_poor_start

Writes ``tuning.json`` and ``tuning.png`` into ``--out`` (the same files as
``croa-jax tune``).
"""

from __future__ import annotations

import argparse

from croa_jax import tuning
from croa_jax.planner import PlannerConfig


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--factor", type=float, default=100.0, help="start ρ = factor × default ρ (default: 100)")
    parser.add_argument("--d0", type=float, default=PlannerConfig().d0, help="start d0 in metres (default: planner's)")
    parser.add_argument("--batch", type=int, default=64, help="training scenarios (default: 64)")
    parser.add_argument("--heldout", type=int, default=32, help="held-out scenarios (default: 32)")
    parser.add_argument("--iterations", type=int, default=tuning.TuningConfig().iterations)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/tune_poor_start")
    args = parser.parse_args(argv)
    if not args.factor > 0:
        raise SystemExit("--factor must be positive")
    rho0 = args.factor * PlannerConfig().rho
    config = tuning.TuningConfig(iterations=args.iterations)
    print(f"poor start: rho = {rho0:.4g} ({args.factor:g} x the default {PlannerConfig().rho:g}), d0 = {args.d0} m")
    report = tuning.run_tuning(args.seed, rho0, args.d0, args.batch, args.heldout, config)
    report["command"] = "examples/tune_from_poor_start.py"
    tuning.write_report(args.out, report)
    print(tuning.format_summary(report))
    print(f"wrote tuning.json, tuning.png to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
