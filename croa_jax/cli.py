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
# One XLA:CPU device per usable core: the evaluation and the tuning shard their batch of runs
# over every device (``evaluation.batch_mesh``), and XLA:CPU runs the devices' programmes on
# threads of their own, so a 2-core machine does the 20-run main job in 99 s instead of 137 s
# (same results). Only the host (CPU) platform is affected; on a GPU machine jax.devices() are
# still the GPUs.
_HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"
HOST_DEVICES_ENV = "CROA_JAX_HOST_DEVICES"

# subcommand name -> (module implementing add_arguments/run, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "evaluate": (
        "croa_jax.evaluation",
        "run the paper's experiment: CROA vs OMPC, RDA, PF with lidar + detector in the loop (Table 1, Fig. 5)",
    ),
    "tune": ("croa_jax.tuning", "tune rho and d0 by gradient through the closed-loop planner"),
    "bench": ("croa_jax.bench", "run the benchmark suite (source checkout) and write its report"),
}
# subcommands that shard their batch of runs over every device (and so take --host-devices)
SHARDED_SUBCOMMANDS = ("evaluate", "tune")
# subcommands whose module parses its own arguments: name -> (module with main(argv), help)
PASSTHROUGH: dict[str, tuple[str, str]] = {
    "train-detector": (
        "croa_jax.train_detector",
        "train the SECOND-style detector on scans from random layouts (see --help of the subcommand)",
    ),
}


def default_host_devices() -> int:
    """Number of CPU cores this process may run on (≥ 1): the default of ``--host-devices``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _host_devices_type(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def host_devices_parser() -> argparse.ArgumentParser:
    """``--host-devices`` (read by :func:`configure_xla` before JAX starts its backend)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--host-devices", type=_host_devices_type, default=None, metavar="N",
        help=f"XLA:CPU devices to shard the batch of runs over (default: ${HOST_DEVICES_ENV} or the number of "
             "usable CPU cores; 1 = one device). Only the CPU backend is affected (GPUs are used as they are); "
             "no effect when XLA_FLAGS already sets --xla_force_host_platform_device_count.",
    )
    return common


def configure_xla(argv: list[str], environ=os.environ) -> None:
    """Set ``XLA_FLAGS`` for the console script before JAX creates its CPU backend.

    Single-threaded Eigen (see ``_EIGEN_FLAG``) unless the user set XLA_FLAGS, and
    ``--xla_force_host_platform_device_count`` = ``--host-devices`` (or ``$CROA_JAX_HOST_DEVICES``, or the
    number of usable cores) unless XLA_FLAGS already names a device count. Has no effect once JAX's CPU
    backend exists (e.g. when :func:`main` is called inside a process that has already computed with JAX).

    Raises:
        ValueError: ``--host-devices`` or ``$CROA_JAX_HOST_DEVICES`` is not a positive integer.
    """
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--host-devices", default=None)
    known, _ = pre.parse_known_args(argv)
    text = known.host_devices if known.host_devices is not None else environ.get(HOST_DEVICES_ENV)
    try:
        n = default_host_devices() if text is None else _host_devices_type(str(text))
    except argparse.ArgumentTypeError as err:
        raise ValueError(f"--host-devices / ${HOST_DEVICES_ENV} {err}") from None
    flags = environ.get("XLA_FLAGS")
    if flags is None:
        flags = _EIGEN_FLAG
    if _HOST_DEVICES_FLAG not in flags:
        flags = f"{flags} {_HOST_DEVICES_FLAG}={n}".strip()
    environ["XLA_FLAGS"] = flags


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
        parents = [host_devices_parser()] if name in SHARDED_SUBCOMMANDS else []
        p = sub.add_parser(name, help=help_text, description=help_text, parents=parents)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    for name, (_, help_text) in PASSTHROUGH.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``croa-jax`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASSTHROUGH:
        if "XLA_FLAGS" not in os.environ:
            os.environ["XLA_FLAGS"] = _EIGEN_FLAG
        module = importlib.import_module(PASSTHROUGH[argv[0]][0])
        try:
            return int(module.main(argv[1:]) or 0)
        except ValueError as err:
            print(f"croa-jax {argv[0]}: error: {err}", file=sys.stderr)
            return 2
    try:
        configure_xla(argv)
    except ValueError as err:
        print(f"croa-jax: error: {err}", file=sys.stderr)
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
