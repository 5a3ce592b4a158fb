"""The GPU's batched CROA step on the CPU, with the refactorisation's products rounded as TF32 would round them.

Session 25 found that on a GPU the batched refactorisation's products (the tail's Schur complement
``K_htᵀ D⁻¹ K_ht`` and, in session 24's code, the inverse's ``L⁻ᵀ L⁻¹``) had run at JAX's default
precision, TF32 on an H100 (a 10-bit mantissa), and fixed it. This script shows the mechanism on the
CPU: it solves the cold batched CROA step with the GPU's settings (``accelerator_overrides`` applied,
``batching="vmap"``) and, per ``--mode``, rounds the operands of those products to TF32
(``lax.reduce_precision(x, 8, 10)``) in a patched copy of ``admm_qp._factor``. The mean QP iterations
to compare with the H100's (``bench_planner.py --batches 4096 --warm-steps 0``): 219.2–219.6 in
sessions 18–25 (TF32 Schur complement, two triangular solves), 246.6 in session 24 (both products
TF32).

Usage::

    python benchmarks/emulate_tf32_refactor.py --mode schur [--batch 256]
    python benchmarks/emulate_tf32_refactor.py --mode schur --evaluate --perception oracle --runs 200 ...
    python benchmarks/emulate_tf32_refactor.py --mode potri --tf32-default [--evaluate ...]

With ``--evaluate`` the rest of the command line goes to ``croa-jax evaluate`` instead, run with the
same patch and the GPU's ADMM settings (``--admm``, vmapped batches): the closed loop as a GPU would
run it, up to the detector's own products (use ``--perception oracle``). Session 25's four 200-run
oracle evaluations reproduced the H100's closed-loop shift of session 24's inverse this way.

With ``--tf32-default`` every other float32 product left at JAX's default precision is rounded too (its
operands, through a CPU lowering of ``dot_general`` registered here; the solver's own products are at
``HIGHEST`` and untouched): the planners' geometry, CCP, kinematics and QP assembly, as a GPU would run
them if XLA gave all of them to TF32 tensor cores (an upper bound: whether it does for such small
products is what ``JAX_DEFAULT_MATMUL_PRECISION=highest`` on the card measures).

Modes: ``potri`` (the code as it is since session 27: the inverse as ``L⁻ᵀ L⁻¹``, every product at
full float32), ``fp32`` (the inverse by two triangular solves at full float32: sessions 25–26's code),
``schur`` (that with the Schur complement in TF32: the GPU before session 25's fix), ``schur+potri``
(the Schur complement and ``L⁻ᵀ L⁻¹`` in TF32: session 24's GPU). Prints
``bench_planner.py``'s JSON entry as a ``planner_throughput_variant/`` entry tagged with the mode.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import inspect
import io
import json
import os
import runpy
import sys
import textwrap

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from croa_jax import admm_qp, planner  # noqa: E402

MODES = ("fp32", "schur", "schur+potri", "potri")
# the planners' accelerator settings, spelled out as `--admm` overrides so that they apply on the CPU
GPU_ADMM = ",".join(["accelerator_overrides=()"] + [
    f"{k}={v}" for k, v in planner.PlannerConfig().admm.accelerator_overrides])
_SCHUR = "K[:h, :h] - K_th.T @ (K_th / d[:, None])"


def _tf32(a):
    return jax.lax.reduce_precision(a, exponent_bits=8, mantissa_bits=10)


def patch(mode: str) -> None:
    """Replace ``admm_qp._factor`` / ``admm_qp._spd_inverse`` (module globals) for ``mode``."""
    ns = admm_qp.__dict__
    if "schur" in mode:
        src = textwrap.dedent(inspect.getsource(admm_qp._factor))
        if src.count(_SCHUR) != 1:
            raise SystemExit(f"admm_qp._factor no longer computes the Schur complement as {_SCHUR!r}: update this script")
        ns["_tf32_operand"] = _tf32
        src = src.replace(_SCHUR, "K[:h, :h] - _tf32_operand(K_th.T) @ _tf32_operand(K_th / d[:, None])")
        exec(compile(src, f"admm_qp._factor ({mode})", "exec"), ns)
    if "potri" in mode:
        rnd = _tf32 if "schur" in mode else (lambda a: a)

        def inverse(K, backend=None):
            L_inv = jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(K), jnp.eye(K.shape[0], dtype=K.dtype),
                                                      lower=True)
            return rnd(L_inv.T) @ rnd(L_inv)
    else:
        def inverse(K, backend=None):  # two triangular solves (the accelerators' formula before session 27)
            return admm_qp._cho_solve(jnp.linalg.cholesky(K), jnp.eye(K.shape[0], dtype=K.dtype))
    ns["_spd_inverse"] = inverse


@contextlib.contextmanager
def tf32_default_products():
    """Within it, every float32 ``dot_general`` at the default precision lowers on the CPU with its operands
    rounded to TF32 (8 exponent, 10 mantissa bits), as an H100's tensor cores take them; products at
    ``HIGH`` / ``HIGHEST`` or of other dtypes lower as before. Applies to what is compiled inside it (a
    function compiled before keeps its executable); the CPU's own lowering is put back on exit."""
    import numpy as np
    from jax._src.interpreters import mlir
    from jax._src.lax import lax as lax_internal
    from jax._src.lib.mlir.dialects import hlo

    default = (None, jax.lax.Precision.DEFAULT, (jax.lax.Precision.DEFAULT, jax.lax.Precision.DEFAULT))
    lower = functools.partial(lax_internal._dot_general_lower, platform="cpu")

    def rounded(ctx, lhs, rhs, *, precision, **params):
        if precision in default and all(a.dtype == np.float32 for a in ctx.avals_in[:2]):
            lhs, rhs = (hlo.reduce_precision(x, mlir.i32_attr(8), mlir.i32_attr(10)) for x in (lhs, rhs))
        return lower(ctx, lhs, rhs, precision=precision, **params)

    mlir.register_lowering(lax_internal.dot_general_p, rounded, platform="cpu")
    try:
        yield
    finally:
        mlir.register_lowering(lax_internal.dot_general_p, lower, platform="cpu")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", choices=MODES, required=True)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--tf32-default", action="store_true",
                    help="also round the operands of every other float32 product at the default precision")
    ap.add_argument("--evaluate", nargs=argparse.REMAINDER, default=None, metavar="ARGS",
                    help="run `croa-jax evaluate ARGS` (plus the GPU's --admm settings) instead of the timing")
    args = ap.parse_args(argv)
    if args.batch < 1:
        raise SystemExit("--batch must be >= 1")
    patch(args.mode)
    rounding = tf32_default_products() if args.tf32_default else contextlib.nullcontext()
    if args.evaluate is not None:
        if any(a == "--admm" or a.startswith("--admm=") for a in args.evaluate):
            raise SystemExit("--evaluate: the GPU's --admm settings are set here; give no --admm")
        from croa_jax import cli

        with rounding:
            raise SystemExit(cli.main(["evaluate", *args.evaluate, "--admm", GPU_ADMM + ",batching=vmap"]))
    sys.argv = ["bench_planner.py", "--batches", str(args.batch), "--methods=", "--throughput-methods", "croa",
                "--warm-steps", "0", "--qp-batching", "vmap", "--admm", GPU_ADMM]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), rounding:
        runpy.run_path(os.path.join(_ROOT, "benchmarks", "bench_planner.py"), run_name="__main__")
    for line in out.getvalue().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        # a variant entry (not the CPU's default settings): left out of the latency-vs-batch curve
        entry["name"] = entry["name"].replace("planner_throughput/", "planner_throughput_variant/", 1) + \
            f" [GPU settings on the CPU, refactorisation products: {args.mode}" + \
            (", other default-precision products: tf32]" if args.tf32_default else "]")
        entry["tf32_emulation"] = args.mode
        entry["tf32_default_products"] = args.tf32_default
        print(json.dumps(entry), flush=True)


if __name__ == "__main__":
    main()
