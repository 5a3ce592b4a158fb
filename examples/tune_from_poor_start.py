"""Tune ρ and d0 of CROA by gradient descent through the closed loop, from a deliberately poor start.

The start ρ is ``--factor`` × the planner's default (100 by default): C_tar
dominates the MPC objective, CROA behaves like RDA (shortest path, no view
seeking) and the target stays hidden. Adam on (log ρ, d̃0) over a training
batch of jittered multilane scenarios (gradients through the rollout, the MPC
iterations and every QP solve, robust to single-run gradient spikes:
croa_jax.tuning) brings ρ down; the held-out evaluation (oracle perception,
exact visibility test, 20 s runs, 0 collisions required) is printed before and
after, with 95 % bootstrap confidence intervals and the paired change.

``--scan`` first prints the held-out objective and occlusion ratio on a grid
of log ρ at the start d0 (one compiled rollout serves every ρ: ρ and d0 are
traced), i.e. the landscape the optimiser walks on.

The landscape (``--scan --heldout 32``, seed 0, d0 = 1 m, multilane layout of
2026-12-14 03:35 UTC; objective over the first 6 s, occlusion ratio over 20 s,
95 % bootstrap CIs over runs)::

    rho      objective              occlusion ratio       stuck runs (of 32)
    0.2      1.636 [1.618, 1.658]   82.8 % [77.8, 86.7]   5
    0.02     1.631 [1.611, 1.654]   78.4 % [72.8, 83.4]   5
    0.006    1.609 [1.587, 1.635]   72.4 % [66.5, 78.1]   5
    0.002    1.537 [1.502, 1.574]   60.0 % [52.8, 67.4]   6   (planner default)
    6e-4     1.445 [1.399, 1.494]   47.6 % [38.5, 57.2]  15
    2e-4     1.387 [1.335, 1.444]   40.3 % [30.5, 52.4]  23

For ρ ≳ 0.02 the plan hardly reacts to the view term (it weighs 1/ρ in the
MPC): J changes by 0.3 % between ρ = 0.2 and 0.02 and the exact gradient there
is ~5e-4 per unit log ρ (measured +5.6e-4 on 8 training runs at ρ = 0.2).
That plateau is why the first version never moved from the poor start: its
early stopping (patience 6, 0.1 % improvement) ended on the plateau, and
single-run gradient spikes (up to 1e6, and NaN at ρ = 2e-5) reached Adam
through the batch mean. Adam's step is ~lr in log ρ whatever the gradient's
size, so with the robust batch gradient (croa_jax.tuning.robust_mean_gradient),
lr 0.3 and patience 12 it crosses the plateau in ~12 iterations (loss flat)
and then descends. Lower ρ also leaves more runs short of the target after
20 s ("stuck": the ego waits where the view is good); the 6 s objective does
not see that, so it is reported beside the objective, not hidden.

Result (defaults: ρ 0.2 → tuned, d0 1 m start, 16 training runs, 48 held-out
runs × 20 s, oracle perception; shared 2-core CPU, load average 3–12, 05:12 UTC
2026-12-14, ~9.5 min wall)::

    seed 0: tuned rho 3.65e-4, d0 0.80 m (best of 44 iterations, at 25)
                      before                 after
      objective       1.619 [1.606, 1.632]   1.453 [1.424, 1.486]
      occlusion ratio 77.7 % [73.7, 81.3]    48.9 % [42.7, 56.1]
      collisions      0                      0
      stuck runs      3                      12
      min clearance   0.80 m                 0.47 m
      paired change: objective −0.166 [−0.193, −0.138], occlusion ratio −28.8 pts [−34.8, −22.6]
    seed 1 (d0 step scale 1.0, before that default was set):
      tuned rho 5.1e-4, d0 0.71 m; objective 1.621 → 1.451 (paired −0.170 [−0.195, −0.144]),
      occlusion ratio 75.3 % → 42.9 % (−32.4 pts [−38.0, −26.8]), collisions 0 → 0, stuck 5 → 11

With equal Adam steps on log ρ and d̃0 the seed-0 run failed (d0 rose to
2.3 m on a wrong-signed d0 gradient while ρ crossed the plateau, the loss never
beat the start, held-out unchanged): hence ``d0_step_scale`` = 0.3.

Run (about 10 minutes on a loaded 2-core CPU with the defaults; smaller
--batch / --heldout / --iterations are faster)::

    python examples/tune_from_poor_start.py --out results/tune_poor_start [--scan]

Writes ``tuning.json`` and ``tuning.png`` into ``--out`` (the same files as
``croa-jax tune``; with ``--scan`` the grid is in ``tuning.json["landscape"]``).
"""

from __future__ import annotations

import argparse
import sys

from croa_jax import cli, scenarios, tuning
from croa_jax.planner import PlannerConfig

# as the console script, before JAX starts its CPU backend: single-threaded Eigen (README troubleshooting) and
# one XLA:CPU device per core, over which tuning.TuningConfig.shard_batch splits the runs (--host-devices N)
cli.configure_xla(sys.argv[1:])

SCAN_RHOS = (2e-4, 6e-4, 2e-3, 6e-3, 2e-2, 6e-2, 0.2)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], parents=[cli.host_devices_parser()])
    parser.add_argument("--factor", type=float, default=100.0, help="start ρ = factor × default ρ (default: 100)")
    parser.add_argument("--d0", type=float, default=PlannerConfig().d0, help="start d0 in metres (default: planner's)")
    parser.add_argument("--batch", type=int, default=16, help="training scenarios (default: 16)")
    parser.add_argument("--heldout", type=int, default=48, help="held-out scenarios (default: 48)")
    parser.add_argument("--iterations", type=int, default=tuning.TuningConfig().iterations)
    parser.add_argument("--lr", type=float, default=tuning.TuningConfig().learning_rate,
                        help="Adam learning rate on (log ρ, d0_raw)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scan", action="store_true", help="print the held-out landscape along log ρ first")
    parser.add_argument("--out", default="results/tune_poor_start")
    args = parser.parse_args(argv)
    if not args.factor > 0:
        raise SystemExit("--factor must be positive")
    rho0 = args.factor * PlannerConfig().rho
    config = tuning.TuningConfig(iterations=args.iterations, learning_rate=args.lr)
    print(f"poor start: rho = {rho0:.4g} ({args.factor:g} x the default {PlannerConfig().rho:g}), d0 = {args.d0} m")
    landscape = None
    if args.scan:
        _, k_held = tuning.split_keys(args.seed)
        held = scenarios.get_scenario(config.scenario)(k_held, args.heldout)
        landscape = []
        print(f"held-out landscape at d0 = {args.d0} m ({args.heldout} runs x 20 s, oracle perception):")
        for r in SCAN_RHOS:
            h = tuning.heldout_evaluation(None, r, args.d0, args.heldout, config, scenarios=held)
            landscape.append({k: v for k, v in h.items() if not k.startswith("_")})
            print(f"  rho {r:8.3g}  objective {h['objective']:.4f} [{h['objective_ci95'][0]:.4f}, "
                  f"{h['objective_ci95'][1]:.4f}]  occlusion ratio {100 * h['occlusion_ratio']:5.1f}% "
                  f"[{100 * h['occlusion_ratio_ci95'][0]:.1f}, {100 * h['occlusion_ratio_ci95'][1]:.1f}]  "
                  f"collisions {h['collisions']}", flush=True)
    report = tuning.run_tuning(args.seed, rho0, args.d0, args.batch, args.heldout, config)
    report["command"] = "examples/tune_from_poor_start.py " + " ".join(argv if argv is not None else [])
    if landscape is not None:
        report["landscape"] = landscape
    tuning.write_report(args.out, report)
    print(tuning.format_summary(report))
    print(f"wrote tuning.json, tuning.png to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
