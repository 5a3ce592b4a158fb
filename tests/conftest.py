"""Shared test settings: strict numerics, x64 where a test asks for it.

XLA:CPU's multi-threaded Eigen pool can wedge on batched (vmap) while-loop
programmes with every thread waiting (seen with JAX 0.10.2 on 2 cores; see
the README's troubleshooting note), so the suite runs with single-threaded
Eigen. The flags must be set before JAX creates its CPU backend.

Compile time dominates the suite, so it also compiles with three
code-generation settings, none of them fast-math:

- ``--xla_cpu_use_fusion_emitters=false``: XLA:CPU's classic generator. It
  halves the XLA compile of the largest programme (test_tuning's closed-loop
  value-and-grad: 49 s → 26 s).
- ``--xla_backend_optimization_level=1`` (XLA's default is 2): the level LLVM
  optimises the emitted code at. On the classic generator level 2 spends most
  of a threefry-heavy compile in LLVM (one ``vmap`` of the detector's
  ``random_layout``: 15 s to compile, 0.03 s to run). Levels 1 and 2 both form
  fused multiply-adds; level 0 does not, and four tests that compare two
  compiled programmes iterate for iterate failed with it, so it is not used.
- ``--xla_llvm_disable_expensive_passes=true``.

Together they took the suite from 20 min to about 11 min on a 2-core Zen 1
host, all tests passing (figures per setting: docs/performance_history.md,
sessions 21 and 22). They change float rounding at most (like another
machine), and every test compares against an independent reference with its
own tolerance. The package and the CLI keep XLA's defaults: the main job was
no faster with these settings.

The suite runs on two pytest-xdist workers (``addopts`` in pyproject.toml);
``pytest_collection_modifyitems`` below puts the longest modules first.

The run's processes (the xdist workers and the CLI / example subprocesses some
tests start) share one persistent compilation cache: a programme that another
module, or a new ``jax.jit`` wrapper of the same function, compiled before is
read back instead of compiled again (the suite took 8 min 14 s against 8 min
55 s without it, and about 75 s less CPU time, on a 2-core Zen 3 host in
session 35). The controlling process creates the directory before the workers
start (they inherit its environment) and removes it at the end; a cache
directory the caller set in ``JAX_COMPILATION_CACHE_DIR`` is used as it is and
kept. A failed cache read only warns, and JAX compiles instead.
"""

import os
import shutil
import tempfile

for _flag in ("--xla_cpu_multi_thread_eigen=false", "--xla_cpu_use_fusion_emitters=false",
              "--xla_backend_optimization_level=1", "--xla_llvm_disable_expensive_passes=true"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

_OWN_CACHE = None
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _OWN_CACHE = tempfile.mkdtemp(prefix="croa_jax_tests_xla_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
# every programme is cached, however small or quick to compile (JAX's defaults skip those under 1 s)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
jax.config.update("jax_persistent_cache_min_entry_size_bytes",
                  int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))


def pytest_unconfigure(config):
    """The controlling process removes the compilation cache it created (workers inherited it, not own it)."""
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture
def x64():
    """Run a test in float64 (reference comparisons at tight tolerances)."""
    with jax.enable_x64(True):
        yield


def _jaxpr_eqns(jaxpr):
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    yield from _jaxpr_eqns(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    yield from _jaxpr_eqns(sub)


@pytest.fixture(scope="session")
def jaxpr_eqns():
    """A function of a jaxpr: every equation in it and in the jaxprs nested in its equations' parameters
    (loop bodies, branches, inner jit calls), for tests that inspect what a transformation traced."""
    return _jaxpr_eqns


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
