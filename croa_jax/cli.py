"""Command-line interface ``croa-jax``: a thin dispatcher to the package's modules.

Each subcommand lives in its own module and exposes ``add_arguments(parser)``
and ``run(args) -> int``; this file only wires them up, so ``croa-jax --help``
stays fast (heavy imports happen inside ``run``). Errors in user input exit with
code 2 and a one-line message.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# XLA:CPU's multi-threaded Eigen pool can wedge on the batched while-loop programmes of the
# planner (every thread waiting; seen with JAX 0.10.2). The console script runs with
# single-threaded Eigen unless the user set XLA_FLAGS; it only affects the CPU backend.
_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"

# subcommand name -> (module implementing add_arguments/run, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "evaluate": (
        "croa_jax.evaluation",
        "run the paper's experiment: CROA vs OMPC, RDA, PF with lidar + detector in the loop (Table 1, Fig. 5)",
    ),
    "tune": ("croa_jax.tuning", "tune rho and d0 by gradient through the closed-loop planner"),
    "bench": ("croa_jax.bench", "run the benchmark suite (source checkout) and write its report"),
}
# subcommands whose module parses its own arguments: name -> (module with main(argv), help)
PASSTHROUGH: dict[str, tuple[str, str]] = {
    "train-detector": (
        "croa_jax.train_detector",
        "train the SECOND-style detector on scans from random layouts (see --help of the subcommand)",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    """The ``croa-jax`` argument parser with every registered subcommand."""
    from croa_jax import __version__

    parser = argparse.ArgumentParser(
        prog="croa-jax",
        description=(
            "CROA (clutter-resilient occlusion avoidance, ICASSP 2025) in JAX: plan an ego car's "
            "path so that its lidar sees an occluded target sooner, against PF, RDA and OMPC."
        ),
    )
    parser.add_argument("--version", action="version", version=f"croa_jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    for name, (_, help_text) in PASSTHROUGH.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``croa-jax`` console script."""
    if "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = _EIGEN_FLAG
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASSTHROUGH:
        module = importlib.import_module(PASSTHROUGH[argv[0]][0])
        try:
            return int(module.main(argv[1:]) or 0)
        except ValueError as err:
            print(f"croa-jax {argv[0]}: error: {err}", file=sys.stderr)
            return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args._module.run(args) or 0)
    except ValueError as err:  # bad user input: one clear line, exit code 2
        print(f"croa-jax {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
