"""Cost of one tuning iteration (forward + backward) vs one finite-difference gradient (issue 8).

Run: ``python benchmarks/bench_tuning.py [--batch 64] [--time-limit S] [--repeats 2]``.

Prints one JSON line per measurement:
``{name, machine, value, unit, reference, reference_value, ratio, goal, met}``.

* ``tuning_forward_s``: one closed-loop objective over ``--batch`` multilane
  scenarios (default ``TuningConfig``: full CROA planner, a
  ``time_limit``-second rollout), jitted, warm.
* ``tuning_value_and_grad_s``: one tuning iteration, the adjoint gradient of
  the objective w.r.t. (log ρ, d̃0) through the rollout, the MPC iterations
  and every QP (implicit differentiation), jitted, warm. Reference: a central
  finite-difference gradient of the same two parameters, which needs
  2 × 2 = 4 forward passes (``reference_value``; "one finite-difference
  gradient" per parameter is 2 forwards, for both parameters 4). ``ratio`` =
  FD cost / adjoint cost; goal ≥ 1 (the adjoint is cheaper than FD for both
  parameters — and, unlike FD, its cost does not grow with the number of
  tuned parameters).
* ``tuning_compile_s``: compile time of the value-and-grad function (reported
  separately, not a goal).

Timing: minimum over ``--repeats`` calls after a warm-up (compile) call,
``block_until_ready``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp

from croa_jax import scenarios, tuning


def machine() -> str:
    dev = jax.devices()[0]
    kind = dev.device_kind if dev.platform != "cpu" else (platform.processor() or platform.machine())
    return f"{dev.platform}:{kind} x{jax.device_count()}, {os.cpu_count()} CPU cores, jax {jax.__version__}"


def emit(name, value, unit, reference=None, reference_value=None, goal=None, met=None, ratio=None):
    print(json.dumps(dict(name=name, machine=machine(), value=value, unit=unit, reference=reference,
                          reference_value=reference_value, ratio=ratio, goal=goal, met=met)), flush=True)


def _time(fn, repeats):
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--time-limit", type=float, default=None, help="rollout seconds (default: TuningConfig's)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    kw = {} if args.time_limit is None else {"time_limit": args.time_limit}
    cfg = tuning.TuningConfig(**kw)
    sc = scenarios.get_scenario(cfg.scenario)(jax.random.PRNGKey(args.seed), args.batch)
    params = tuning.unconstrain(cfg.planner.rho, cfg.planner.d0, cfg)
    vg = tuning.make_value_and_grad(cfg)

    key = tuning.sample_key(cfg)

    @jax.jit
    def forward(p, s):
        rho, d0 = tuning.constrain(p, cfg)
        return jnp.mean(tuning.objective_terms(key, rho, d0, s, cfg)["objective"])

    t0 = time.perf_counter()
    jax.block_until_ready(vg(params, sc))
    t_compile_vg = time.perf_counter() - t0
    jax.block_until_ready(forward(params, sc))
    t_f = _time(lambda: forward(params, sc), args.repeats)
    t_vg = _time(lambda: vg(params, sc), args.repeats)
    fd = 4 * t_f
    tag = f"B={args.batch},T={cfg.time_limit}s"
    emit(f"tuning_forward_s/{tag}", t_f, "s")
    emit(f"tuning_value_and_grad_s/{tag}", t_vg, "s", reference="central FD gradient of (rho, d0) = 4 forwards",
         reference_value=fd, ratio=fd / t_vg, goal="ratio >= 1", met=bool(fd / t_vg >= 1.0))
    emit(f"tuning_value_and_grad_over_forward/{tag}", t_vg / t_f, "x", reference="one FD gradient per parameter = 2 forwards",
         reference_value=2.0, ratio=2.0 / (t_vg / t_f), goal=None, met=None)
    emit(f"tuning_compile_s/{tag}", t_compile_vg, "s")


if __name__ == "__main__":
    main()
