"""Shared test settings: strict numerics, x64 where a test asks for it.

XLA:CPU's multi-threaded Eigen pool can wedge on batched (vmap) while-loop
programmes with every thread waiting (seen with JAX 0.10.2 on 2 cores; see
the README's troubleshooting note), so the suite runs with single-threaded
Eigen. The flags must be set before JAX creates its CPU backend.

The suite also compiles with XLA:CPU's classic (non-"fusion emitter")
codegen, ``--xla_cpu_use_fusion_emitters=false``: JAX compile time dominates
the suite, and this halves the XLA compile of the largest programme (the
closed-loop value-and-grad of test_tuning: 49 s → 26 s, session 21, 2-core
AMD EPYC). It is a code-generation choice, not a numerical setting: both
paths emit IEEE float arithmetic without fast-math, and every test compares
against an independent reference with its own tolerance. The package itself
(and the CLI) keeps XLA's default; see docs/performance_history.md.

And it compiles at LLVM optimisation level 1 (``--xla_backend_optimization_level=1``;
XLA's default is 2), the level XLA:CPU asks LLVM to optimise the code it
emits at. On the classic generator the default
level spends most of a compile on threefry-heavy programmes (the detector's
random layouts: 15 s for one ``vmap`` of ``random_layout``, 1 s at level 0),
and level 1 took the suite from 16 min 10 s to 12 min 54 s, all 371 tests
passing (test_train_detector 283 s → 86 s; session 22, same Zen 1 host).
Levels 1 and 2 both contract ``a * b + c`` into one fused multiply-add
(checked on 1e5 float32 triples: all rounded once, as an FMA), but they are
not bit for bit the same: the 20-run main job at level 1 gave another Table 1
draw (CROA 603 detectable frames against 778 at level 2), as another machine
does. It took 351 s, and 340 s at level 2 from a clean clone the same session:
no gain, so the package keeps XLA's default here too. Level 0 is not
used: it emits no FMAs, which changes the float32 rounding, and four tests
that compare two compiled programmes iterate for iterate (or hold an
iteration-count bound) failed with it. On top of level 1,
``--xla_llvm_disable_expensive_passes=true`` took the suite to 11 min 21 s
(against 12 min 30 s and 12 min 54 s in two runs without it; tuning 239 →
203 s, admm_qp 244 → 197 s), all 371 passing.

The suite runs on two pytest-xdist workers (``addopts`` in pyproject.toml);
``pytest_collection_modifyitems`` below puts the longest modules first.
"""

import os

for _flag in ("--xla_cpu_multi_thread_eigen=false", "--xla_cpu_use_fusion_emitters=false",
              "--xla_backend_optimization_level=1", "--xla_llvm_disable_expensive_passes=true"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

import jax  # noqa: E402
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Run a test in float64 (reference comparisons at tight tolerances)."""
    with jax.enable_x64(True):
        yield


# The suite runs on two pytest-xdist workers, one test module per worker at a
# time (``-n 2 --dist loadfile`` in pyproject.toml): every module-scoped
# compiled fixture is built once. Workers take modules in collection order, so
# the longest modules (measured on the 2-core CI machine) go first and the
# short ones fill in at the end, instead of one long module running alone.
_LONG_MODULES_FIRST = ("test_tuning.py", "test_planner.py", "test_admm_qp.py", "test_evaluation.py",
                       "test_sharding.py", "test_rollout.py", "test_train_detector.py", "test_second.py")


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return _LONG_MODULES_FIRST.index(name) if name in _LONG_MODULES_FIRST else len(_LONG_MODULES_FIRST)

    items.sort(key=rank)  # stable: the order inside a module is kept
