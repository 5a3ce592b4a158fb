"""``croa-jax bench``: run the benchmark suite of issue 9 (a thin wrapper of ``python -m benchmarks``).

The suite lives in the source checkout's ``benchmarks/`` folder (it is not
part of the installed package: it needs the test extra's reference solvers,
OSQP / Clarabel / cvxpy). This module finds that folder next to the package
and hands over to :mod:`benchmarks.__main__`; see there for the options
(``--quick``, ``--device``, ``--out``, ``--only``, ``--report``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path


def _runner():
    """The ``benchmarks.__main__`` module of the source checkout.

    Raises:
        ValueError: no ``benchmarks/`` folder beside the package (installed from a wheel).
    """
    root = Path(__file__).resolve().parent.parent
    if not (root / "benchmarks" / "__main__.py").exists():
        raise ValueError(f"croa-jax bench needs a source checkout: no benchmarks/ folder in {root}")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return importlib.import_module("benchmarks.__main__")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the runner's options to ``parser`` (the ``croa-jax bench`` subcommand)."""
    try:
        _runner().add_arguments(parser)
    except ValueError:  # keep ``croa-jax --help`` working without a checkout
        parser.add_argument("rest", nargs=argparse.REMAINDER)


def run(args) -> int:
    """Run the suite with parsed ``args``; returns the exit code."""
    return int(_runner().run(args) or 0)
