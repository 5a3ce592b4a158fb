"""Dense ADMM quadratic-programme solver in pure JAX (OSQP, Stellato et al. 2020).

Problem (SPEC §5, the MPC QP and the box-distance QP)::

    minimise    ½ xᵀ P x + qᵀ x
    subject to  l ≤ A x ≤ u

Notation: ``x`` is ``(n,)``, ``P`` is ``(n, n)`` symmetric positive
semi-definite (it is symmetrised as ``(P + Pᵀ)/2``), ``A`` is ``(m, n)``,
``l, u`` are ``(m,)`` with ``l ≤ u`` (``l = u`` for equality rows, ``±inf``
for missing bounds). ``z = A x`` is the constraint value and ``y`` is the
``(m,)`` multiplier of ``l ≤ z ≤ u`` (``y > 0`` at an active upper bound,
``y < 0`` at an active lower bound), so the KKT conditions read
``P x + q + Aᵀ y = 0``, ``z = A x``, ``z ∈ [l, u]``, ``y ∈ N_[l,u](z)``.

Algorithm: the ADMM of Stellato et al., "OSQP: an operator splitting solver
for quadratic programs", Math. Prog. Comp. 2020, Algorithm 1, with

* Ruiz equilibration of the KKT matrix and cost scaling (paper §5.1);
* a per-row step ``ρ_i`` (larger on equality rows, tiny on free rows, and
  optionally multiplied per row by the caller's ``rho_row_scale``: the
  ADMM converges for any positive diagonal step, so this changes the
  iterates, not the solution);
* over-relaxation ``α``;
* the reduced linear system ``(P + σI + Aᵀ diag(ρ) A) x̃ = σx − q + Aᵀ(ρz − y)``,
  factorised densely by Cholesky (right for n ≤ ~200), or optionally
  (``tail_elimination``) through the Schur complement of a *diagonal tail*
  of slack variables that the caller declares (``solve_qp(num_tail=...)``);
  the products with ``Â`` and ``Âᵀ`` dense, or over row- / column-compressed
  entries (``sparse_row_nnz``, ``sparse_col_nnz``, ``dense_columns``) for
  sparse ``A`` under ``vmap`` on an accelerator;
* termination on the unscaled residuals (paper §3.4, eq. 24) and primal / dual
  infeasibility certificates (paper §3.4, eqs. 25–26);
* adaptive ρ (paper §5.2) applied between fixed-length *segments* of
  ``check_every`` iterations. A segment factorises once and then iterates, so
  the loop stays a plain ``lax.while_loop`` that is cheap under ``vmap``
  (refactorising inside ``lax.cond`` per iteration would run both branches
  every iteration once batched);
* optionally (``active_rho_scale`` > 1; ours, not the paper's) per-row steps by
  activity: large on the rows the iterate holds at a bound, small on the
  others, so that each segment's x-update nears the equality-constrained QP on
  the guessed active set;
* solution polishing (paper §4): a regularised KKT solve on the active set
  guessed from ``y`` with iterative refinement, accepted only if it does not
  worsen the residuals and has multipliers of the right sign.

Under ``vmap`` (``settings.batching="vmap"``) the ``while_loop`` runs until
the slowest problem of the batch has finished (finished problems are frozen)
and a segment refactorises only if some running problem changed ρ (with
``refactor_fraction`` < 1 only those problems, gathered, when they are few);
with ``compaction`` the problems still running are gathered into smaller
batches as the others finish; with ``vmap_layout="batch_minor"`` a segment's
iterations (and its residual products) run with the batch as the last axis of
the iterates and of the compressed forms of ``Â`` (``custom_vmap`` rules), which
XLA:CPU vectorises. ``batching="sequential"`` (or ``"auto"`` on
XLA:CPU) makes ``vmap`` solve the problems one after the other instead, each
with its own early exit.
``iterations`` reports each problem's own count (a multiple of
``check_every``). Warm starts (the MPC's normal case) are where iterations
are saved.

Differentiation (``settings.differentiation``):

* ``"implicit"`` (default): reverse-mode gradients of ``x`` and ``y`` (and
  ``z``, ``objective``) with respect to ``P, q, A, l, u`` by implicit
  differentiation of the KKT system restricted to the active set read from
  ``y`` (fixed shape, masked, so it vmaps), via ``jax.custom_vjp``. Active
  set: row ``i`` is lower-active if ``z_i − l_i < −y_i``, upper-active if
  ``u_i − z_i < y_i`` (OSQP's polishing rule, in the scaled problem), and
  equality rows are always active. When the active set is degenerate (an
  active row with ``y_i = 0``, or linearly dependent active rows with
  singular ``P``) the solution map is not differentiable; the gradient
  returned is then the one of the KKT system with the chosen active set
  (a one-sided / generalised gradient), computed with a tiny regularisation.
  Only reverse mode is defined (``jax.grad``, ``jax.vjp``, ``jax.jacrev``).
* ``"unroll"``: automatic differentiation through exactly ``max_iter``
  iterations (``lax.scan`` over segments, no early exit, no polishing).
  Accurate gradients need a few hundred iterations; kept for comparison.

Status codes are module constants: ``SOLVED``, ``MAX_ITER``,
``PRIMAL_INFEASIBLE``, ``DUAL_INFEASIBLE``, ``NON_CONVEX``. A concrete non-PSD
``P`` raises ``ValueError`` eagerly; a traced one is reported with status
``NON_CONVEX`` (detected by a Cholesky factorisation of ``P + εI``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from croa_jax.types import Tracer

# ----------------------------------------------------------------------------
# Status codes
# ----------------------------------------------------------------------------
RUNNING = 0
SOLVED = 1
MAX_ITER = 2
PRIMAL_INFEASIBLE = 3
DUAL_INFEASIBLE = 4
NON_CONVEX = 5

STATUS_NAMES = {
    RUNNING: "running",
    SOLVED: "solved",
    MAX_ITER: "max_iter",
    PRIMAL_INFEASIBLE: "primal_infeasible",
    DUAL_INFEASIBLE: "dual_infeasible",
    NON_CONVEX: "non_convex",
}

_INF_BOUND = 1e20  # |bound| ≥ this counts as infinite
_MIN_SCALING = 1e-4
_MAX_SCALING = 1e4
_RHO_TOL_EQ = 1e-6  # u − l below this (relative) marks an equality row


@dataclasses.dataclass(frozen=True)
class SparsityPattern:
    """A structural non-zero pattern of ``A`` (m, n), fixed at trace time (``ADMMSettings.sparsity_pattern``).

    With it the compressed forms of ``Â`` and ``Âᵀ`` (``sparse_row_nnz``, ``sparse_col_nnz``,
    ``dense_columns``) and the tail coupling (``tail_coupling_nnz``) take their indices from this
    pattern instead of finding each problem's non-zeros once a solve: no sort or scatter to build them,
    and under ``vmap`` every problem gathers at the same static indices. Exact iff every non-zero of
    ``A`` lies in the pattern (entries of the pattern may be zero); checked for a concrete ``A``, the
    caller's guarantee for a traced one (the planners: :func:`croa_jax.mpc.structural_pattern`).
    Hashable (nested tuples), so settings holding it stay static.

    Attributes:
        shape: ``(m, n)``.
        rows: m tuples, the sorted column indices of each row's structural non-zeros.
    """

    shape: tuple
    rows: tuple

    def __post_init__(self):
        try:
            m, n = (int(v) for v in self.shape)
            rows = tuple(tuple(sorted({int(c) for c in r})) for r in self.rows)
        except (TypeError, ValueError):
            raise ValueError(f"SparsityPattern needs shape (m, n) and m rows of column indices, got "
                             f"shape {self.shape!r}") from None
        if m < 0 or n < 0 or len(rows) != m:
            raise ValueError(f"SparsityPattern: {len(rows)} rows for shape {(m, n)}")
        if any(c < 0 or c >= n for r in rows for c in r):
            raise ValueError(f"SparsityPattern: a column index outside [0, {n})")
        object.__setattr__(self, "shape", (m, n))
        object.__setattr__(self, "rows", rows)

    @classmethod
    def from_mask(cls, mask) -> "SparsityPattern":
        """The pattern of a boolean (m, n) mask (or of any array's non-zeros)."""
        mask = np.asarray(mask) != 0
        if mask.ndim != 2:
            raise ValueError(f"SparsityPattern.from_mask needs a 2-D mask, got shape {mask.shape}")
        return cls(mask.shape, tuple(tuple(np.flatnonzero(r).tolist()) for r in mask))

    def mask(self) -> np.ndarray:
        """(m, n) bool: True on the pattern."""
        out = np.zeros(self.shape, bool)
        for i, r in enumerate(self.rows):
            out[i, list(r)] = True
        return out


def _ell_of(mask: np.ndarray, k: int, what: str):
    """``(idx (r, k) int32, valid (r, k) bool)``: each row's pattern entries of a (r, c) mask in column
    order, padded with index 0 (``valid`` False); ``ValueError`` if a row holds more than k."""
    counts = mask.sum(axis=1)
    if counts.size and counts.max() > k:
        raise ValueError(f"sparsity_pattern has a {what} with {int(counts.max())} entries, more than {k}")
    idx = np.zeros((mask.shape[0], k), np.int32)
    for i, row in enumerate(mask):
        c = np.flatnonzero(row)
        idx[i, : len(c)] = c
    return idx, np.arange(k)[None, :] < counts[:, None]


_MAX_RUNS = 16  # most runs a pattern's column form (and by default its row form, ADMMSettings.pattern_row_runs) is split into


def _runs_of(mask: np.ndarray, k: int, what: str, max_runs: int = _MAX_RUNS):
    """The rows of a (r, c) mask as runs of consecutive rows, each with its own slot count:
    ``((start, stop, idx (stop − start, k_run), valid), ...)`` (see :func:`_ell_of`): consecutive rows of
    one count form a run, and adjacent runs are merged while there are more than ``max_runs`` (first
    the pair whose merge adds the fewest padded slots). A structured QP's blocks hold rows of one count each, so this drops most of a single
    k-slot form's padding. ``ValueError`` if a row holds more than k."""
    counts = mask.sum(axis=1)
    if counts.size and counts.max() > k:
        raise ValueError(f"sparsity_pattern has a {what} with {int(counts.max())} entries, more than {k}")
    runs = _merge_runs([max(int(c), 1) for c in counts], max_runs)
    return tuple((a, b, *_ell_of(mask[a:b], kr, what)) for a, b, kr in runs)


def _merge_runs(counts, max_runs: int):
    """``[[start, stop, slots], ...]``: consecutive items of one count as a run, adjacent runs merged
    (to the larger count) while there are more than ``max_runs``, first the pair whose merge adds the
    fewest padded slots."""
    runs = []
    for i, c in enumerate(counts):
        if runs and runs[-1][2] == c:
            runs[-1][1] = i + 1
        else:
            runs.append([i, i + 1, c])
    while len(runs) > max_runs:
        cost = [(max(a[2], b[2]) * (b[1] - a[0]) - a[2] * (a[1] - a[0]) - b[2] * (b[1] - b[0]), j)
                for j, (a, b) in enumerate(zip(runs, runs[1:]))]
        j = min(cost)[1]
        runs[j:j + 2] = [[runs[j][0], runs[j + 1][1], max(runs[j][2], runs[j + 1][2])]]
    return runs


@functools.lru_cache(maxsize=64)
def _pattern_row_runs(pattern: SparsityPattern, k: int, max_runs: int = _MAX_RUNS):
    """The row form of ``pattern`` as at most ``max_runs`` runs of rows (:func:`_runs_of`), at most k slots
    a row."""
    return _runs_of(pattern.mask(), k, "row", max_runs)


@functools.lru_cache(maxsize=64)
def _pattern_column_runs(pattern: SparsityPattern, k: int, d: int):
    """The column form of ``pattern`` as runs (:func:`_runs_of`) beside its d fullest columns (ties by
    index): ``(heavy (d,) int32, heavy_rows (d, kh), heavy_valid (d, kh), runs)``; the dense columns hold
    their pattern rows too (kh: the most of them), the other columns at most k."""
    mask = pattern.mask()
    heavy = np.argsort(-mask.sum(axis=0), kind="stable")[:d].astype(np.int32)
    light = mask.T.copy()
    light[heavy] = False
    hr, hv = _ell_of(mask[:, heavy].T, max(1, int(mask[:, heavy].sum(axis=0).max(initial=0))), "dense column")
    return heavy, hr, hv, _runs_of(light, k, "column (outside the dense_columns)")


_MAX_HEAVY_COLUMNS = 16  # most columns the Ruiz passes read apart from the others (the fullest ones)


@functools.lru_cache(maxsize=64)
def _pattern_equilibration_forms(pattern: SparsityPattern):
    """The forms of ``|A|`` the Ruiz passes of :func:`_scale` read for A's ``pattern``: ``(rows, cols,
    heavy)``, each an ``(idx, valid)`` pair of :func:`_ell_of`: every row's entries (m, k_r); every
    column's entries (n, k_c) but for the ``heavy`` columns (d,), whose rows there are empty and which get
    their own (d, k_h) form. d (at most ``_MAX_HEAVY_COLUMNS``) is the count of the fullest columns that
    minimises the padded slots ``n k_c + d k_h``. Maxima over these forms equal those over the dense
    ``|A|`` exactly (its other entries are zeros, and scaled entries are non-negative), so the scalings
    do not change."""
    mask = pattern.mask()
    n = mask.shape[1]
    counts = mask.sum(axis=0)
    order = np.argsort(-counts, kind="stable")
    desc = np.append(counts[order], 0)
    d = min(range(min(n, _MAX_HEAVY_COLUMNS) + 1), key=lambda j: n * max(int(desc[j]), 1) + j * max(int(desc[0]), 1))
    heavy = order[:d].astype(np.int32)
    light = mask.T.copy()
    light[heavy] = False
    rows = _ell_of(mask, max(1, int(mask.sum(axis=1).max(initial=0))), "row")
    cols = _ell_of(light, max(1, int(light.sum(axis=1).max(initial=0))), "column")
    heavy_form = _ell_of(mask[:, heavy].T, max(1, int(counts[heavy].max(initial=0))), "column")
    return rows, cols, (heavy, heavy_form)


_MAX_GRAM_GROUPS = 6  # most groups (by term count) the static gathers of M = ÂᵀWÂ are split into


@functools.lru_cache(maxsize=64)
def _pattern_gram(pattern: SparsityPattern):
    """Static gather form of ``M = ÂᵀWÂ`` for A's ``pattern``: ``(groups, where)``. Entry (a, b) of M is
    ``Σ_i w_i Â_ia Â_ib`` over the rows i whose pattern holds both a and b. ``groups``: a tuple of
    ``(rows, a, b, valid)`` int32/bool arrays (g, c), one row per upper-triangle position of M's pattern
    (its rows i in order, padded, ``valid`` False), the positions sorted by their row count and split into
    at most ``_MAX_GRAM_GROUPS`` groups (first merging the pair that adds the fewest padded slots);
    ``where`` (n, n): each entry's index in the groups' concatenated sums, (a, b) and (b, a) the same,
    the pattern's structural zeros one past the last (a zero appended). ``None`` where the pattern is
    too full for it to pay: more than ``m n² / 8`` row terms (the dense product then)."""
    mask = pattern.mask()
    m, n = mask.shape
    counts = mask.sum(axis=1).astype(np.int64)
    if int(np.sum(counts * (counts + 1) // 2)) > m * n * n // 8:
        return None
    rows_of = {}
    for i, row in enumerate(mask):
        cols = np.flatnonzero(row)
        for j, a in enumerate(cols):
            for b in cols[j:]:
                rows_of.setdefault((int(a), int(b)), []).append(i)
    pos = sorted(rows_of, key=lambda ab: (len(rows_of[ab]), ab))
    groups = []  # positions pos[start:stop] of at most c rows each
    for start, stop, c in _merge_runs([len(rows_of[ab]) for ab in pos], _MAX_GRAM_GROUPS):
        rows = np.zeros((stop - start, c), np.int32)
        valid = np.zeros((stop - start, c), bool)
        for r, ab in enumerate(pos[start:stop]):
            rows[r, : len(rows_of[ab])] = rows_of[ab]
            valid[r, : len(rows_of[ab])] = True
        ab = np.asarray(pos[start:stop], np.int32).reshape(-1, 2)
        groups.append((rows, np.broadcast_to(ab[:, :1], rows.shape), np.broadcast_to(ab[:, 1:], rows.shape), valid))
    where = np.full((n, n), len(pos), np.int32)
    for j, (a, b) in enumerate(pos):
        where[a, b] = where[b, a] = j
    return tuple(groups), where


def _gram(A, rho_w, pattern: Optional[SparsityPattern]):
    """``M = AᵀWA`` (n, n) for A (m, n) and ρ weights ``rho_w`` (m,). With a ``pattern`` holding A's
    non-zeros: the sums over each entry's shared rows alone, by the static gathers of :func:`_pattern_gram`
    (on XLA:CPU about a quarter of the dense product's time for the CROA QP, whose rows hold at most 6
    entries); the dense product without one, or where :func:`_pattern_gram` finds it too full."""
    form = None if pattern is None else _pattern_gram(pattern)
    if form is None:
        return A.T @ (rho_w[:, None] * A)
    groups, where = form
    sums = [jnp.sum(jnp.where(valid, rho_w[rows] * (A[rows, a] * A[rows, b]), jnp.zeros((), A.dtype)), axis=1)
            for rows, a, b, valid in groups]
    return jnp.concatenate(sums + [jnp.zeros((1,), A.dtype)])[jnp.asarray(where)]


@functools.lru_cache(maxsize=64)
def _pattern_tail(pattern: SparsityPattern, tail: int, k: int):
    """Tail coupling form: ``(cols (t, k), valid (t, k))``, per tail variable the head variables it shares
    a row of ``A`` with (the pattern of ``K_th`` when ``P``'s tail-head block is zero)."""
    mask = pattern.mask().astype(np.int32)
    h = mask.shape[1] - tail
    return _ell_of((mask[:, h:].T @ mask[:, :h]) > 0, k, "tail variable's coupling")


@functools.lru_cache(maxsize=64)
def _pattern_fanin(pattern: SparsityPattern, tail: int, k: int):
    """The tail form of :func:`_pattern_tail` transposed, as runs of consecutive head variables (each run
    with its own slot count, :func:`_runs_of` of the pattern of ``K_htᵀ``): ``((tails (r, f), pos (r, f), valid (r, f)), ...)``,
    per head variable the tail variables it couples to and the flat positions (i·k + s) of those couplings
    in the tail form, padded with 0 (``valid`` False)."""
    cols, valid = _pattern_tail(pattern, tail, k)
    h = pattern.shape[1] - tail
    tails, slots = np.nonzero(valid)
    mask = np.zeros((h, tail), bool)  # the pattern of K_htᵀ
    mask[cols[tails, slots], tails] = True
    slot_of = np.zeros((tail, h), np.int32)  # slot of head j in tail variable i's coupling form
    slot_of[tails, cols[tails, slots]] = slots
    return tuple((t_idx, np.where(ok, t_idx * k + slot_of[t_idx, np.arange(a, b)[:, None]], 0).astype(np.int32), ok)
                 for a, b, t_idx, ok in _runs_of(mask, max(tail, 1), "head variable's fan-in"))


@dataclasses.dataclass(frozen=True)
class ADMMSettings:
    """Solver settings (static; hashable, so they may be closed over by ``jit``).

    Attributes:
        eps_abs: absolute tolerance of the primal and dual residuals.
        eps_rel: relative tolerance of the primal and dual residuals.
        eps_prim_inf: tolerance of the primal infeasibility certificate.
        eps_dual_inf: tolerance of the dual infeasibility certificate.
        max_iter: maximum ADMM iterations (rounded up to a multiple of
            ``check_every``).
        rho: initial step ``ρ`` of inequality rows (of the scaled problem).
        sigma: proximal term ``σ`` on x; ``None`` → 1e-6 in float64, 1e-4 in
            float32 (the float32 value keeps the Cholesky solve stable).
        alpha: over-relaxation ``α ∈ (0, 2)``.
        rho_eq_scale: ``ρ`` multiplier on equality rows; ``None`` → 1e3 in
            float64, 1e2 in float32.
        rho_min, rho_max: clip range of the adaptive ``ρ``.
        adaptive_rho: adapt ``ρ`` between segments (paper §5.2).
        adaptive_rho_tolerance: change ``ρ`` only if the estimate differs by
            more than this factor.
        check_every: segment length: iterations between termination checks,
            ρ updates and refactorisations.
        scaling: number of Ruiz equilibration passes (0 disables scaling).
        polish: polish the solution on the guessed active set.
        polish_delta: regularisation of the polishing / gradient KKT solves;
            ``None`` → 1e-7 in float64, 1e-4 in float32.
        polish_refine_iter: iterative-refinement steps of those solves.
        differentiation: ``"implicit"`` or ``"unroll"`` (see module doc).
        linear_solver: ``"inverse"``: form ``K⁻¹`` once per factorisation
            (sweep operator on CPU, Cholesky, ``L⁻¹`` and ``L⁻ᵀL⁻¹`` on GPU) so an
            iteration is matrix-vector products plus one step of iterative
            refinement (which keeps the solve accurate in float32); measured
            faster than ``"cholesky"`` for one QP and under ``lax.map`` on
            the 2-core CPU (XLA:CPU lowers triangular solves to slow loops)
            and on an H100 (+30 %, benchmarks/REPORT.md). ``"cholesky"``: two
            triangular solves per iteration with the Cholesky factor
            (backward stable); ~1.25× faster under ``vmap`` on XLA:CPU, where
            the factorisation runs every segment (below) and the sweep does
            not batch well; the batched LAPACK Cholesky inside the loop is
            where XLA:CPU was seen to deadlock (all threads waiting in
            ``ParallelBatchMap``), so on XLA:CPU every Cholesky factorisation
            of this module (this one, the polishing / gradient KKT solves and
            the convexity check) is a pure-JAX loop instead
            (``_loop_cholesky``). ``"auto"`` (default) = ``"inverse"``. The
            factor is recomputed only when the adaptive ρ changes (under
            ``vmap`` the factorisation runs for the whole batch, but only in
            segments where some running problem of the batch changed ρ; see
            ``refactor_fraction``).
        batching: what ``jax.vmap`` of :func:`solve_qp` does (non-unrolled
            solves only). ``"vmap"`` (default): one batched ``while_loop``
            (every problem runs until the slowest one has finished; right on
            GPUs). ``"sequential"``: a ``jax.custom_batching.sequential_vmap``
            rule solves the problems one after the other (``lax.map``) inside
            the same compiled call, each with its own early exit and its own
            ``lax.cond`` refactorisation; on XLA:CPU this is several times
            faster for planner-sized QPs (n ≈ 90, m ≈ 400: 64 warm planner QPs
            in 0.29 s instead of 1.29 s on the 2-core CPU), because batched
            small matrix-vector products lower poorly there and a problem's
            matrices stay in cache. ``"auto"``: ``"sequential"`` on the CPU
            backend, ``"vmap"`` elsewhere (resolved at trace time). Results
            per problem are the same either way (to float rounding).
        sparse_row_nnz: ``0`` (default): the iteration's products with the
            scaled ``Â`` and ``Âᵀ`` are dense mat-vecs. ``k > 0``: ``Â`` is
            also stored row-compressed with ``k`` entries per row (ELLPACK:
            ``k`` non-zeros of row i and their columns, see ``sparse_build``; taken once
            per solve), and every product with ``Â`` / ``Âᵀ`` inside the ADMM
            loop is a gather / a segment sum over those ``m·k`` entries. Exact
            only if no row of ``A`` has more than ``k`` non-zeros: a concrete
            ``A`` with more raises ``ValueError``; for a traced ``A`` the
            caller must guarantee it (e.g. by the QP's structure). Worth it
            for sparse QPs whose dense ``A`` dominates the memory traffic (the
            planner's A is ~3 % non-zero, ≤ 6 per row).
        sparse_col_nnz: ``0`` (default): ``Âᵀ y`` as ``sparse_row_nnz``
            says (dense, or a segment sum over the row-compressed entries,
            which under ``vmap`` is a batched scatter-add). ``k > 0``: ``Âᵀ``
            is also stored column-compressed with ``k`` entries per column
            (the first ``k`` non-zeros of column j and their rows, taken
            once per solve), and ``Âᵀ y`` is a gather of ``y`` and a row sum:
            no scatter. ``dense_columns`` = d > 0 keeps the d columns of ``A``
            with the most non-zeros out of that form, as a dense (m, d) block
            (their d results are written in with a d-entry scatter), so that
            ``k`` only has to bound the other columns (the planner's CROA QP:
            the 4 position columns of the occlusion steps hold ~105
            non-zeros, every other column ≤ 11). Exact only if, after the d
            fullest columns, no column of ``A`` has more than ``k``
            non-zeros: a concrete ``A`` with more raises ``ValueError``; for a
            traced ``A`` the caller must guarantee it (the planners:
            ``croa_jax.mpc.column_nnz_bound``, applied by
            ``croa_jax.planner.qp_settings``). On an H200 at B = 4,096 real CROA QPs, the
            batched ``Âᵀ y`` took 37 µs this way against 99 µs as the row
            segment sum (``benchmarks/profile_at_products.py``).
        dense_columns: see ``sparse_col_nnz`` (0 without it).
        sparse_build: how the row- and column-compressed forms are built,
            once a solve: ``"rank"`` (default; each entry's rank among its
            row's non-zeros, one scatter, entries in column order) or
            ``"top_k"`` (``lax.top_k`` of each row's magnitudes, a sort,
            entries by decreasing magnitude; the row form's build until
            session 17). The same entries whenever the form is exact, summed
            in another order. On the 2-core CPU ``top_k`` builds faster; on an
            H100 at B = 4,096 real CROA QPs the rank build takes 2.8 ms per
            form against 5.4–6.2 ms (``benchmarks/profile_ell_build.py``,
            session 23). Not used with a ``sparsity_pattern``.
        inverse_refinement: with the explicit inverse (``linear_solver``
            ``"inverse"`` / ``"auto"``), refine each solve by one step
            ``x̃ += K⁻¹(rhs − K x̃)`` (default; keeps a float32 solve backward
            stable). ``False`` drops it: one n×n mat-vec per iteration
            instead of three (less memory traffic per batched iteration on a
            GPU, fewer kernels per iteration on XLA:CPU), at the accuracy of
            the explicit inverse: enough for a well-conditioned ``K`` (the
            planners' QPs, which set it on every backend, see
            ``croa_jax.planner.PlannerConfig.admm``).
        tail_elimination: with the explicit inverse, solve the iteration's
            linear system by eliminating the problem's *diagonal tail* (the
            last ``num_tail`` variables of :func:`solve_qp`, e.g. slacks):
            when ``P``'s tail block is diagonal and no row of ``A`` holds two
            tail variables, the tail block of ``K = P̂ + σI + ρ ÂᵀWÂ`` is
            diagonal, and ``K x = r`` reduces to the Schur complement
            ``S = K_hh − K_ht diag(K_tt)⁻¹ K_th`` of the head. The iteration
            then reads ``S⁻¹`` ((n − t)², the planner's CROA QP: 50² instead
            of 92²) and the coupling ``K_th`` instead of ``K⁻¹``. Exact (the
            same linear system); only the memory traffic of a batched
            iteration changes. ``False`` (default) or ``num_tail = 0``: the
            full ``K⁻¹``.
        tail_coupling_nnz: with ``tail_elimination``: ``0`` (default) keeps
            the coupling ``K_th`` dense ((t, n − t)); ``k > 0`` stores, per
            tail variable, its ``k`` largest couplings and their head indices
            (taken at each factorisation). Exact only if no tail variable
            couples to more than ``k`` head variables (through ``P`` or a
            shared row of ``A``): checked for a concrete QP, guaranteed by the
            caller for a traced one (the planners: 3, ``mpc.MAX_TAIL_COUPLING``).
        sparsity_pattern: ``None`` (default), or a :class:`SparsityPattern`
            of ``A`` fixed at trace time. With it the compressed forms above
            (``sparse_row_nnz``, ``sparse_col_nnz`` and ``dense_columns``,
            ``tail_coupling_nnz``) hold the pattern's entries (zero where
            ``A`` is) instead of each problem's own non-zeros: no build per
            solve or factorisation (``sparse_build`` is not used), and under
            ``vmap`` one set of static indices for the whole batch. The
            row and column forms are split into at most 16 runs of
            consecutive rows (columns), each with its own slot count, so a
            structured QP's blocks carry little padding; the
            ``dense_columns`` are then the pattern's fullest columns, held at
            their pattern rows. Exact iff
            every non-zero of ``A`` lies in the pattern and the pattern fits
            the slot counts (a row with more than ``sparse_row_nnz`` entries
            raises ``ValueError`` when the solve is traced); a concrete ``A``
            outside it raises ``ValueError``. It also sets up the scaling,
            whatever the slot counts: the Ruiz passes read ``|A|`` at the
            pattern's entries by row and by column (the same scalings, bit
            for bit, on XLA:CPU) and ``M = ÂᵀWÂ`` of ``K = P̂ + σI + ρM`` is
            summed over each entry's shared rows alone (other rounding than
            the dense product). The planners set it on every backend
            (``croa_jax.planner.qp_settings``).
        pattern_row_runs: with a ``sparsity_pattern``, the most runs of rows
            its row form (``sparse_row_nnz``) is split into (default 16). ``1``:
            one (m, ``sparse_row_nnz``) form, the padding in it: more products,
            but one kernel for ``Â x`` instead of one per run, which pays on
            XLA:CPU, where an iteration is bound by per-kernel overhead (the
            planners' CPU setting: a real CROA QP 1.84 against 2.01 ms,
            the same solutions bit for bit, benchmarks/REPORT.md); on a GPU
            XLA fuses most runs into the kernel that writes ``z`` and ``y``
            (the H100 HLO of a CROA step: three kernels for 11 runs).
        pattern_dense_block: with a ``sparsity_pattern`` and ``dense_columns``,
            hold those columns as the (m, d) block of ``Â`` and take their part
            of ``Âᵀ y`` as one product (``True``), instead of their pattern
            entries (d, kh) gathered against ``y`` and summed (``False``,
            default). On XLA:CPU the product is one kernel where the gathered
            sum is three (a product, a two-stage reduction; a CROA iteration
            13 kernels instead of 14): the planners' CPU setting (a real CROA
            QP 4–6 % faster in one process; other rounding); a GPU keeps the
            gathered entries (fewer bytes to stream; the block is not timed there).
        refactor_fraction: under ``vmap`` (``batching="vmap"``), the share of
            the batch a segment's refactorisation handles on its own: when at
            most ``ceil(refactor_fraction · B)`` of the B problems changed ρ,
            those are gathered, factorised and scattered back; when more did,
            the whole batch is factorised (the only way with ``1.0``, the
            default). The same factors either way. A batch's problems rarely
            change ρ together (2–6 % of the running CROA QPs in a segment), so
            a batch's refactorisations cost about that share: the planners'
            accelerator setting is 0.125 (4,096 real CROA QPs on an H200,
            106,262 → 125,167 QPs/s, session 32; on an H100 100,692 →
            119,952, session 33; the same solutions bit for bit). Without
            ``vmap`` (one problem, ``batching="sequential"``) nothing changes.
        compaction: under ``vmap`` (``batching="vmap"``), fractions
            f₁ > f₂ > … of the batch (default ``()``: none): once at most
            ``ceil(f₁ · B)`` of the B problems still iterate, they are gathered
            into a batch of that size and go on there (then at most
            ``ceil(f₂ · B)``, and so on), their final states scattered back. A
            batched loop otherwise runs every problem until its slowest one has
            finished. Each problem's iterates are those of its own solve,
            to the rounding of the smaller batch's compiled products (on an
            H200 the same bits); each level is one more compiled loop. On
            4,096 real CROA QPs on an H200, ``(0.5, 0.25)`` with
            ``refactor_fraction=0.125`` gave 130,930 QPs/s against 125,167
            without, but a 1,000-run evaluation of CROA and RDA took 145.5 s
            against 112.9 s, most of it the extra compilation (session 32), so
            the planners leave it off: it pays in long batched runs, not in one
            evaluation. Without ``vmap`` nothing changes.
        vmap_layout: under ``vmap`` (``batching="vmap"``), how a segment's
            ADMM iterations lay out the batch. ``"batch_major"`` (default):
            the batching of the one-problem iteration, every array with the
            batch as its leading axis. ``"batch_minor"``: inside the
            iterations the iterates and the compressed forms of ``Â``,
            ``Âᵀ`` and the tail coupling hold the batch as their last axis,
            so each gather at the pattern's static indices reads a whole
            contiguous row of the batch (a vectorised copy, where the
            batch-major gather picks single numbers), and ``K⁻¹`` (or
            ``S⁻¹``) stays batch-major for its batched product; the forms are
            transposed once a segment. A solve needs a ``sparsity_pattern``
            with ``sparse_row_nnz`` and ``sparse_col_nnz`` > 0 (static indices
            shared by the batch; ``ValueError`` otherwise; checked at the
            solve, so the planners' settings, which get their pattern per
            method, may set it). Each problem's iterates are those of the
            batch-major loop to float rounding (the sums run in another
            order). On the 2-core CPU (Zen 5), 128 real CROA QPs with
            ``compaction=(0.5, 0.25)``, ``refactor_fraction=0.125``, the row
            form in runs and the dense columns as pattern entries: 94 against
            233 ms on one XLA:CPU device (2.5×), 2,467 against ``lax.map``'s
            2,159 QPs/s over 8 devices at the planners' tolerance, but no gain
            at tolerances whose slowest QPs run far longer than the rest
            (``benchmarks/REPORT.md``, session 36). The planners keep
            ``batching="auto"`` (``lax.map`` on the CPU). Without ``vmap``
            nothing changes.
        active_rho_scale: per-row steps by activity (default ``1.0``: off,
            OSQP's steps). With s > 1, at each check every inequality row
            whose ``z`` lies on one of its bounds gets s times its step ρ·w,
            every other inequality row 1/s times it (equality and free rows
            keep theirs), and the next segment refactorises with those
            steps. A large step on the active rows and a small one on the
            inactive rows is the limit in which the x-update is the
            equality-constrained QP on the guessed active set, so a segment
            moves towards the KKT point of the current guess while the ADMM
            corrects the guess. Two safeguards keep it from cycling: a row's
            factor changes only when its guess is that of the check before
            too (after the first check), and ρ itself adapts only in
            segments whose rows keep their factors. Each problem then
            refactorises in most segments until its guess settles. Measured
            (session 37, the 2-core Zen 5 CPU, ``lax.map``): 64 real CROA QPs
            with the planners' settings and s = 30 stopped after 110
            iterations mean instead of 230, all of them solved instead of
            92 %, with a control error (max |U − U*| against Clarabel)
            median 0.0016 instead of 0.041, at 1,823 instead of 1,104 QPs/s;
            520 random QPs (as the tests draw them) 79 / 111 iterations mean
            instead of 144 / 230 at the default tolerance, 90 / 128 instead
            of 217 / 409 at 1e-8, every one solved. Under ``vmap`` on an
            H100 the batch's refactorisations in most segments cost more than
            the iterations saved: 4,096 real CROA QPs at the planners'
            accelerator settings, 117 instead of 198 iterations mean and
            99.5 % instead of 64 % solved, but 101,405 instead of 121,530
            QPs/s. The planners leave it off: in 200 paired oracle runs
            (``croa-jax evaluate --admm active_rho_scale=30``) CROA's
            occlusion ratio rose by 1.6 pp [+0.3, +3.0] (RDA −0.1 pp), their
            weights having been tuned against OSQP's steps
            (benchmarks/REPORT.md).
        accelerator_overrides: ``(field, value)`` pairs or a dict (stored
            as pairs sorted by field) that replace these settings' own
            values when the default backend is not the CPU, resolved when the
            solve is traced (:meth:`for_backend`, as ``batching="auto"``).
            ``()`` (default): the same settings everywhere. The planners'
            pairs are the iteration cap 250 (instead of 400), which gained
            1.56× on a GPU at the same closed-loop outcome
            (``croa_jax.planner.PlannerConfig.admm``, benchmarks/REPORT.md),
            the dense columns' pattern entries (``pattern_dense_block=False``;
            the block on the CPU), the row form's 16 runs
            (``pattern_row_runs``; one on the CPU) and
            ``refactor_fraction=0.125``;
            their compressed forms are used on every backend since session 27.
    """

    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    eps_prim_inf: float = 1e-4
    eps_dual_inf: float = 1e-4
    max_iter: int = 4000
    rho: float = 0.1
    sigma: Optional[float] = None
    alpha: float = 1.6
    rho_eq_scale: Optional[float] = None
    rho_min: float = 1e-6
    rho_max: float = 1e6
    adaptive_rho: bool = True
    adaptive_rho_tolerance: float = 5.0
    check_every: int = 25
    scaling: int = 10
    polish: bool = True
    polish_delta: Optional[float] = None
    polish_refine_iter: int = 3
    differentiation: str = "implicit"
    linear_solver: str = "auto"
    batching: str = "vmap"
    sparse_row_nnz: int = 0
    sparse_col_nnz: int = 0
    dense_columns: int = 0
    sparse_build: str = "rank"
    inverse_refinement: bool = True
    tail_elimination: bool = False
    tail_coupling_nnz: int = 0
    sparsity_pattern: Optional[SparsityPattern] = None
    pattern_row_runs: int = _MAX_RUNS
    pattern_dense_block: bool = False
    refactor_fraction: float = 1.0
    compaction: tuple = ()
    vmap_layout: str = "batch_major"
    active_rho_scale: float = 1.0
    accelerator_overrides: tuple = ()

    def __post_init__(self):
        over = self.accelerator_overrides
        if isinstance(over, dict):
            over = over.items()
        try:
            over = tuple(sorted(((str(k), v) for k, v in over), key=lambda kv: kv[0]))
        except (TypeError, ValueError):
            raise ValueError(f"accelerator_overrides must be (field, value) pairs or a dict, got {over!r}") from None
        object.__setattr__(self, "accelerator_overrides", over)  # sorted pairs: one hash per content
        fields = {f.name for f in dataclasses.fields(self)} - {"accelerator_overrides"}
        for i, (k, _) in enumerate(over):
            if k not in fields:
                raise ValueError(f"accelerator_overrides: {k!r} is not an ADMMSettings field")
            if i and over[i - 1][0] == k:
                raise ValueError(f"accelerator_overrides: {k!r} is given twice")
        if over:
            dataclasses.replace(self, accelerator_overrides=(), **dict(over))  # validates the overridden values
        if self.batching not in ("vmap", "sequential", "auto"):
            raise ValueError(f"batching must be 'vmap', 'sequential' or 'auto', got {self.batching!r}")
        if self.sparse_build not in ("rank", "top_k"):
            raise ValueError(f"sparse_build must be 'rank' or 'top_k', got {self.sparse_build!r}")
        if self.linear_solver not in ("auto", "inverse", "cholesky"):
            raise ValueError(f"linear_solver must be 'auto', 'inverse' or 'cholesky', got {self.linear_solver!r}")
        for name in ("eps_abs", "eps_rel"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {getattr(self, name)}")
        if self.eps_abs == 0 and self.eps_rel == 0:
            raise ValueError("eps_abs and eps_rel cannot both be 0")
        for name in ("eps_prim_inf", "eps_dual_inf", "rho", "rho_min", "rho_max"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)}")
        for name in ("sigma", "rho_eq_scale", "polish_delta"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be None or a finite number > 0, got {v}")
        if not self.rho_min <= self.rho <= self.rho_max:
            raise ValueError(f"need rho_min ≤ rho ≤ rho_max, got {self.rho_min}, {self.rho}, {self.rho_max}")
        if not 0 < self.alpha < 2:
            raise ValueError(f"alpha must lie in (0, 2), got {self.alpha}")
        if int(self.max_iter) != self.max_iter or self.max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {self.max_iter}")
        if int(self.check_every) != self.check_every or self.check_every < 1:
            raise ValueError(f"check_every must be a positive integer, got {self.check_every}")
        if int(self.scaling) != self.scaling or self.scaling < 0:
            raise ValueError(f"scaling must be an integer ≥ 0, got {self.scaling}")
        if int(self.polish_refine_iter) != self.polish_refine_iter or self.polish_refine_iter < 0:
            raise ValueError(f"polish_refine_iter must be an integer ≥ 0, got {self.polish_refine_iter}")
        if not self.adaptive_rho_tolerance >= 1:
            raise ValueError(f"adaptive_rho_tolerance must be ≥ 1, got {self.adaptive_rho_tolerance}")
        if int(self.sparse_row_nnz) != self.sparse_row_nnz or self.sparse_row_nnz < 0:
            raise ValueError(f"sparse_row_nnz must be an integer ≥ 0, got {self.sparse_row_nnz}")
        for name in ("sparse_col_nnz", "dense_columns"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 0:
                raise ValueError(f"{name} must be an integer ≥ 0, got {v!r}")
        if self.dense_columns and not self.sparse_col_nnz:
            raise ValueError("dense_columns needs sparse_col_nnz > 0 (the other columns' compressed form)")
        if self.differentiation not in ("implicit", "unroll"):
            raise ValueError(f"differentiation must be 'implicit' or 'unroll', got {self.differentiation!r}")
        if not isinstance(self.tail_elimination, (bool, np.bool_)):
            raise ValueError(f"tail_elimination must be a bool, got {self.tail_elimination!r}")
        if self.tail_elimination and self.linear_solver == "cholesky":
            raise ValueError("tail_elimination needs linear_solver 'inverse' or 'auto' (it inverts the Schur complement)")
        if int(self.tail_coupling_nnz) != self.tail_coupling_nnz or self.tail_coupling_nnz < 0:
            raise ValueError(f"tail_coupling_nnz must be an integer ≥ 0, got {self.tail_coupling_nnz}")
        v = self.pattern_row_runs
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"pattern_row_runs must be an integer ≥ 1, got {v!r}")
        if not isinstance(self.pattern_dense_block, (bool, np.bool_)):
            raise ValueError(f"pattern_dense_block must be a bool, got {self.pattern_dense_block!r}")
        v = self.refactor_fraction
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0 < v <= 1):
            raise ValueError(f"refactor_fraction must be a number in (0, 1], got {v!r}")
        try:
            comp = tuple(float(f) for f in self.compaction)
        except (TypeError, ValueError):
            raise ValueError(f"compaction must be a tuple of fractions in (0, 1), got {self.compaction!r}") from None
        if any(isinstance(f, bool) for f in self.compaction) or not all(0 < f < 1 for f in comp):
            raise ValueError(f"compaction must be a tuple of fractions in (0, 1), got {self.compaction!r}")
        object.__setattr__(self, "compaction", tuple(sorted(comp, reverse=True)))
        if self.sparsity_pattern is not None and not isinstance(self.sparsity_pattern, SparsityPattern):
            raise ValueError(f"sparsity_pattern must be None or a SparsityPattern, got "
                             f"{type(self.sparsity_pattern).__name__}")
        if self.vmap_layout not in ("batch_major", "batch_minor"):
            raise ValueError(f"vmap_layout must be 'batch_major' or 'batch_minor', got {self.vmap_layout!r}")
        v = self.active_rho_scale
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 1):
            raise ValueError(f"active_rho_scale must be a finite number ≥ 1, got {v!r}")

    @property
    def num_segments(self) -> int:
        """Number of segments of ``check_every`` iterations covering ``max_iter``."""
        return -(-int(self.max_iter) // int(self.check_every))

    def for_backend(self) -> "ADMMSettings":
        """These settings with ``accelerator_overrides`` applied when the default backend is not the CPU."""
        if not self.accelerator_overrides or jax.default_backend() == "cpu":
            return self
        return dataclasses.replace(self, accelerator_overrides=(), **dict(self.accelerator_overrides))

    def batching_for_backend(self) -> str:
        """``"vmap"`` or ``"sequential"`` (``"auto"`` resolved for the default backend)."""
        if self.batching == "auto":
            return "sequential" if jax.default_backend() == "cpu" else "vmap"
        return self.batching

    def sigma_for(self, dtype) -> float:
        if self.sigma is not None:
            return self.sigma
        return 1e-6 if jnp.dtype(dtype) == jnp.float64 else 1e-4

    def rho_eq_scale_for(self, dtype) -> float:
        if self.rho_eq_scale is not None:
            return self.rho_eq_scale
        return 1e3 if jnp.dtype(dtype) == jnp.float64 else 1e2

    def polish_delta_for(self, dtype) -> float:
        if self.polish_delta is not None:
            return self.polish_delta
        return 1e-7 if jnp.dtype(dtype) == jnp.float64 else 1e-4


class QPInit(NamedTuple):
    """Warm start (unscaled). ``rho`` optionally restarts the adaptive ρ.

    Attributes:
        x: (n,) primal guess.
        z: (m,) constraint-value guess (≈ A x).
        y: (m,) multiplier guess.
        rho: () or None, initial ρ of inequality rows (e.g. a previous
            solution's ``rho``).
    """

    x: jax.Array
    z: jax.Array
    y: jax.Array
    rho: Optional[jax.Array] = None


class QPSolution(NamedTuple):
    """Result of :func:`solve_qp`.

    Attributes:
        x: (n,) primal solution.
        y: (m,) multipliers of ``l ≤ A x ≤ u``.
        z: (m,) constraint values (``≈ A x``, inside ``[l, u]``).
        status: () int32 status code (``SOLVED``, ``MAX_ITER``, ...).
        iterations: () int32 ADMM iterations run.
        primal_residual: () ``‖A x − z‖∞`` (unscaled).
        dual_residual: () ``‖P x + q + Aᵀ y‖∞`` (unscaled).
        objective: () ``½ xᵀ P x + qᵀ x``.
        rho: () final ρ of inequality rows (scaled problem; reuse in warm starts).
        polished: () bool, whether the polished solution was accepted.
        certificate: (m,) primal infeasibility certificate ``δy`` when
            ``status == PRIMAL_INFEASIBLE``; otherwise the last ``δy``.
    """

    x: jax.Array
    y: jax.Array
    z: jax.Array
    status: jax.Array
    iterations: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    objective: jax.Array
    rho: jax.Array
    polished: jax.Array
    certificate: jax.Array


class _Scaled(NamedTuple):
    """Scaled problem: P̂ = c D P D, q̂ = c D q, Â = E A D, l̂ = E l, û = E u."""

    P: jax.Array  # (n, n)
    q: jax.Array  # (n,)
    A: jax.Array  # (m, n)
    l: jax.Array  # (m,)
    u: jax.Array  # (m,)
    D: jax.Array  # (n,) variable scaling
    E: jax.Array  # (m,) constraint scaling
    c: jax.Array  # () cost scaling
    rho_w: jax.Array  # (m,) per-row ρ weight (1 ineq, eq_scale eq, tiny free)
    M: jax.Array  # (n, n) Âᵀ diag(rho_w) Â
    AT: jax.Array  # (n, m) Âᵀ, materialised once (XLA:CPU otherwise transposes Â in every iteration)
    # row-compressed Â (settings.sparse_row_nnz = k > 0): (m, k), or with a sparsity_pattern a tuple of
    # (r_g, k_g) runs of consecutive rows and their static indices (ell_cols: a tuple of numpy arrays)
    ell_vals: Optional[jax.Array] = None
    ell_cols: Optional[jax.Array] = None  # (m, k) int32 their column indices
    col_vals: Optional[jax.Array] = None  # (n, kc) column-compressed Âᵀ (sparse_col_nnz = kc > 0), or runs as ell_vals
    col_rows: Optional[jax.Array] = None  # (n, kc) int32 their row indices
    heavy_cols: Optional[jax.Array] = None  # (d,) int32 the dense columns (settings.dense_columns = d > 0)
    heavy_block: Optional[jax.Array] = None  # (m, d) Â[:, heavy_cols], or with heavy_rows (d, kh) their entries
    #   (a pattern's entries unless settings.pattern_dense_block)
    heavy_rows: Optional[np.ndarray] = None  # (d, kh) int32 static rows of the dense columns' entries (a pattern)
    # with a sparsity_pattern and a compressed tail coupling: its static indices (constants shared by a batch)
    tail_cols: Optional[np.ndarray] = None  # (t, k) int32 head indices of each tail variable's couplings
    tail_valid: Optional[np.ndarray] = None  # (t, k) bool
    tail_fanin: Optional[tuple] = None  # runs over the head variables of their couplings (_pattern_fanin)


class _TailFactor(NamedTuple):
    """``K`` with its diagonal tail eliminated (``ADMMSettings.tail_elimination``); h = n − t head variables."""

    S_inv: jax.Array  # (h, h) inverse of the Schur complement K_hh − K_ht diag(d)⁻¹ K_th
    coupling: jax.Array  # (t, h) K_th dense, or (t, k) its k largest entries per tail variable
    cols: Optional[jax.Array]  # None (dense coupling), or (t, k) int32 head indices of those entries
    d: jax.Array  # (t,) diagonal of K_tt
    K: Optional[jax.Array]  # (n, n), or None where no refinement step reads it
    # with a sparsity pattern's static indices: the couplings again by head variable, one (r, f) array per
    # run of sc.tail_fanin (K_htᵀ t is then a gather of t, as Âᵀ y is of y)
    fanin: Optional[tuple] = None


class _State(NamedTuple):
    """ADMM state of one problem (scaled variables)."""

    x: jax.Array  # (n,)
    z: jax.Array  # (m,)
    y: jax.Array  # (m,)
    rho: jax.Array  # () ρ of inequality rows
    it: jax.Array  # () int32 iterations done
    status: jax.Array  # () int32
    dy: jax.Array  # (m,) last δy (unscaled)
    prim_res: jax.Array  # () unscaled primal residual
    dual_res: jax.Array  # () unscaled dual residual
    F: "jax.Array | _TailFactor"  # factor of K made with ρ = F_rho: (2, n, n) [Cholesky L or K⁻¹, K], or a _TailFactor
    F_rho: jax.Array  # () ρ of the current factor (−1: none yet; ρ > 0)
    rw: Optional[jax.Array] = None  # (m,) the rows' activity factors (settings.active_rho_scale > 1), else None
    F_rw: Optional[jax.Array] = None  # (m,) those of the current factor
    act: Optional[jax.Array] = None  # (m,) bool, the rows on a bound at the last check


# ----------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------
def _is_traced(*arrays) -> bool:
    return any(isinstance(a, Tracer) for a in jax.tree_util.tree_leaves(arrays))


def validate_qp(P, q, A, l, u, *, psd_tol: float = 1e-9) -> None:
    """Raise ``ValueError`` on malformed concrete QP data (batched data allowed).

    Checks shapes (``P`` square ``(..., n, n)``, ``q (..., n)``, ``A (..., m, n)``,
    ``l, u (..., m)``), NaN / inf in ``P, q, A``, NaN in ``l, u``, ``l ≤ u``,
    and positive semi-definiteness of ``P`` (smallest eigenvalue of the
    symmetrised ``P`` ≥ ``−psd_tol · max(1, ‖P‖)``). Traced arguments are
    skipped (their values are unknown at trace time).
    """
    if _is_traced(P, q, A, l, u):
        return
    P, q, A, l, u = (np.asarray(a) for a in (P, q, A, l, u))
    if P.ndim < 2 or P.shape[-1] != P.shape[-2]:
        raise ValueError(f"P must be square (..., n, n), got shape {P.shape}")
    n = P.shape[-1]
    batch = P.shape[:-2]
    if q.shape != batch + (n,):
        raise ValueError(f"q must have shape {batch + (n,)} to match P {P.shape}, got {q.shape}")
    if A.ndim != P.ndim or A.shape[:-2] != batch or A.shape[-1] != n:
        raise ValueError(f"A must have shape {batch} + (m, {n}), got {A.shape}")
    m = A.shape[-2]
    if l.shape != batch + (m,) or u.shape != batch + (m,):
        raise ValueError(f"l and u must have shape {batch + (m,)}, got {l.shape} and {u.shape}")
    for name, a in (("P", P), ("q", q), ("A", A)):
        if not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"{name} must be numeric, got dtype {a.dtype}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf")
    for name, a in (("l", l), ("u", u)):
        if np.any(np.isnan(a)):
            raise ValueError(f"{name} contains NaN")
    if np.any(l > u):
        i = np.argwhere(l > u)[0]
        raise ValueError(f"infeasible bounds: l > u at index {tuple(i)} ({l[tuple(i)]} > {u[tuple(i)]})")
    if n > 0:
        Ps = 0.5 * (P + np.swapaxes(P, -1, -2)).astype(np.float64)
        lam_min = np.linalg.eigvalsh(Ps)[..., 0]
        scale = np.maximum(1.0, np.abs(Ps).max(axis=(-1, -2)))
        if np.any(lam_min < -psd_tol * scale):
            raise ValueError(
                f"P is not positive semi-definite (smallest eigenvalue {lam_min.min():.3e}); "
                "the QP is non-convex"
            )


def _validate_sparsity(A, settings: ADMMSettings) -> None:
    """``ValueError`` if a concrete ``A`` has a row with more than ``settings.sparse_row_nnz`` non-zeros,
    or (``sparse_col_nnz`` = k > 0) a column outside its ``dense_columns`` fullest ones with more than k;
    or (traced or not) if ``vmap_layout="batch_minor"`` lacks the static indices it needs."""
    if settings.vmap_layout == "batch_minor" and (
            settings.sparsity_pattern is None or not settings.sparse_row_nnz or not settings.sparse_col_nnz):
        raise ValueError("vmap_layout='batch_minor' needs a sparsity_pattern, sparse_row_nnz > 0 and "
                         "sparse_col_nnz > 0 (the static indices its gathers share)")
    if _is_traced(A):
        return
    pat = settings.sparsity_pattern
    if pat is not None and (settings.sparse_row_nnz or settings.sparse_col_nnz or settings.tail_coupling_nnz):
        if tuple(np.shape(A)[-2:]) != pat.shape:
            raise ValueError(f"sparsity_pattern has shape {pat.shape}, A has {tuple(np.shape(A)[-2:])}")
        outside = (np.asarray(A) != 0) & ~pat.mask()
        if np.any(outside):
            i, j = np.argwhere(outside)[0][-2:]
            raise ValueError(f"A has a non-zero at ({int(i)}, {int(j)}) outside its sparsity_pattern")
    k = int(settings.sparse_row_nnz)
    if k > 0:
        nnz = np.count_nonzero(np.asarray(A), axis=-1)
        if nnz.size and nnz.max() > k:
            raise ValueError(f"A has a row with {int(nnz.max())} non-zeros, more than sparse_row_nnz = {k}")
    kc, d = int(settings.sparse_col_nnz), int(settings.dense_columns)
    if kc > 0:
        cnt = np.sort(np.count_nonzero(np.asarray(A), axis=-2), axis=-1)[..., ::-1]  # (…, n) fullest first
        light = cnt[..., d:]
        if light.size and light.max() > kc:
            raise ValueError(f"A has a column with {int(light.max())} non-zeros outside its {d} fullest "
                             f"(dense_columns), more than sparse_col_nnz = {kc}")


def _validate_tail(P, A, settings: ADMMSettings, num_tail) -> int:
    """The number of tail variables to eliminate (0 unless ``settings.tail_elimination``).

    ``ValueError`` if ``num_tail`` is not an integer in [0, n) or, with
    ``tail_elimination`` on a concrete QP, if ``P``'s tail block is not
    diagonal, a row of ``A`` holds two tail variables, or (``tail_coupling_nnz``
    = k > 0) a tail variable couples to more than k head variables.
    """
    n = int(np.shape(P)[-1])
    try:
        ok = not isinstance(num_tail, bool) and int(num_tail) == num_tail and 0 <= num_tail < max(n, 1)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"num_tail must be an integer in [0, n) = [0, {n}), got {num_tail!r}")
    t = int(num_tail)
    if not settings.tail_elimination or t == 0:
        return 0
    if _is_traced(P, A):
        return t
    h = n - t
    P, A = np.asarray(P), np.asarray(A)
    P_tt = P[..., h:, h:]
    if np.any(P_tt * (1 - np.eye(t)) != 0):
        raise ValueError("num_tail: P's tail block is not diagonal")
    if A.shape[-2] and np.count_nonzero(A[..., h:], axis=-1).max() > 1:
        raise ValueError("num_tail: a row of A holds two tail variables")
    k = int(settings.tail_coupling_nnz)
    if k:
        absA = np.abs(A)
        coupling = np.abs(P[..., h:, :h]) + np.swapaxes(absA[..., h:], -1, -2) @ absA[..., :h]  # (..., t, h)
        worst = int(np.count_nonzero(coupling, axis=-1).max())
        if worst > k:
            raise ValueError(f"a tail variable couples to {worst} head variables, more than tail_coupling_nnz = {k}")
        pat = settings.sparsity_pattern
        if pat is not None:
            cols, valid = _pattern_tail(pat, t, min(k, h))
            allowed = np.zeros((t, h), bool)
            allowed[np.nonzero(valid)[0], cols[valid]] = True
            if np.any((coupling != 0) & ~allowed):
                raise ValueError("a tail variable couples (through P or A) to a head variable outside the "
                                 "sparsity_pattern's tail coupling")
    return t


def _validate_rho_row_scale(rho_row_scale, shape) -> None:
    """``ValueError`` unless ``rho_row_scale`` has ``shape`` and (if concrete) is finite and positive."""
    if tuple(np.shape(rho_row_scale)) != tuple(shape):
        raise ValueError(f"rho_row_scale must have shape {tuple(shape)}, got {tuple(np.shape(rho_row_scale))}")
    if not _is_traced(rho_row_scale):
        r = np.asarray(rho_row_scale)
        if not (np.all(np.isfinite(r)) and np.all(r > 0)):
            raise ValueError("rho_row_scale must be finite and positive")


# ----------------------------------------------------------------------------
# Scaling
# ----------------------------------------------------------------------------
def _row_kinds(l, u):
    """``(free, eq)`` (m,) bool for the unscaled bounds ``l``, ``u`` (m,): rows without a finite bound, and
    equality rows (both bounds finite and equal to a relative tolerance), as the per-row ρ weights read them."""
    free = (l <= -_INF_BOUND) & (u >= _INF_BOUND)
    eq = jnp.isfinite(l) & jnp.isfinite(u) & ((u - l) <= _RHO_TOL_EQ * jnp.maximum(1.0, jnp.abs(l)))
    return free, eq


def _scale(P, q, A, l, u, settings: ADMMSettings, rho_row_scale=None, tail=0) -> _Scaled:
    """Ruiz equilibration of [[P, Aᵀ], [A, 0]] and cost scaling (OSQP §5.1).

    ``rho_row_scale`` (m,) or None multiplies the per-row ρ weights (see
    :func:`solve_qp`); ``tail`` (static): the number of eliminated tail variables."""
    n, m = q.shape[0], l.shape[0]
    dtype = q.dtype
    D = jnp.ones((n,), dtype)
    E = jnp.ones((m,), dtype)
    c = jnp.ones((), dtype)
    Ps, qs, As = P, q, A

    def safe_inv_sqrt(v):
        v = jnp.where(v < _MIN_SCALING, 1.0, v)
        v = jnp.clip(v, _MIN_SCALING, _MAX_SCALING)
        return 1.0 / jnp.sqrt(v)

    # Each pass works on |P|, |A| with the accumulated scalings (D, E, c) as a
    # small loop carry; the scaled matrices are formed once at the end. Same
    # scalings as rescaling the matrices in every pass, with a third of the
    # operations per pass (XLA:CPU time here is dominated by per-op overhead).
    absP, absA = jnp.abs(P), jnp.abs(A)
    pat = settings.sparsity_pattern
    scale_pat = pat if m > 0 and n > 0 else None  # the pattern the Ruiz passes and M read
    if scale_pat is not None:  # |A|'s pattern entries by row and by column (static gathers)
        (r_idx, r_ok), (c_idx, c_ok), (heavy, (h_idx, h_ok)) = _pattern_equilibration_forms(scale_pat)
        zero = jnp.zeros((), dtype)
        A_rows = jnp.where(r_ok, jnp.take_along_axis(absA, jnp.asarray(r_idx), axis=1), zero)
        A_cols = jnp.where(c_ok, jnp.take_along_axis(absA.T, jnp.asarray(c_idx), axis=1), zero)
        A_heavy = jnp.where(h_ok, jnp.take_along_axis(absA.T[heavy], jnp.asarray(h_idx), axis=1), zero)

    def abs_A_norms(D, E):
        """Column and row max-norms of ``|E A D|``: (n,), (m,) (each entry as ``(E_i |A_ij|) D_j``)."""
        if scale_pat is None:
            SA = E[:, None] * absA * D[None, :]
            return jnp.max(SA, axis=0, initial=0.0), jnp.max(SA, axis=1, initial=0.0)
        col_z = jnp.max((E[:, None] * A_rows) * D[jnp.asarray(r_idx)], axis=1, initial=0.0)
        col_a = jnp.max((E[jnp.asarray(c_idx)] * A_cols) * D[:, None], axis=1, initial=0.0)
        if heavy.size:
            col_a = col_a.at[heavy].set(jnp.max((E[jnp.asarray(h_idx)] * A_heavy) * D[heavy][:, None], axis=1))
        return col_a, col_z

    def ruiz_pass(_, carry):
        D, E, c = carry
        # column norms of the scaled KKT matrix [[c D P D, D Aᵀ E], [E A D, 0]]
        col_a, col_z = abs_A_norms(D, E)
        col_p = c * D * jnp.max(absP * D[:, None], axis=0, initial=0.0)
        col_x = jnp.maximum(col_p, col_a)
        D = D * safe_inv_sqrt(col_x)
        E = E * safe_inv_sqrt(col_z)
        # cost scaling
        if n > 0:
            pnorm = c * jnp.mean(D * jnp.max(absP * D[:, None], axis=0, initial=0.0))
        else:
            pnorm = jnp.zeros((), dtype)
        qnorm = c * jnp.max(jnp.abs(D * q), initial=0.0)
        g = jnp.maximum(pnorm, qnorm)
        g = jnp.where(g < _MIN_SCALING, 1.0, g)
        g = 1.0 / jnp.clip(g, _MIN_SCALING, _MAX_SCALING)
        return D, E, c * g

    if int(settings.scaling) > 0:
        D, E, c = lax.fori_loop(0, int(settings.scaling), ruiz_pass, (D, E, c))
        Ps = c * (D[:, None] * P * D[None, :])
        qs = c * D * q
        As = E[:, None] * A * D[None, :]

    # infinite bounds stay infinite; E multiplies only the finite ones (a product E · ∞ left in the
    # unselected branch of the where would give 0 · ∞ = NaN cotangents to E, so to q and P, when the
    # solve is differentiated by unrolling)
    l_inf, u_inf = l <= -_INF_BOUND, u >= _INF_BOUND
    ls = jnp.where(l_inf, -jnp.inf, E * jnp.where(l_inf, 0.0, l))
    us = jnp.where(u_inf, jnp.inf, E * jnp.where(u_inf, 0.0, u))
    free, eq = _row_kinds(l, u)
    eq_scale = settings.rho_eq_scale_for(dtype)
    rho_w = jnp.where(free, settings.rho_min / settings.rho, jnp.where(eq, eq_scale, 1.0)).astype(dtype)
    if rho_row_scale is not None:
        rho_w = rho_w * jnp.where(free, 1.0, rho_row_scale).astype(dtype)
    M = _gram(As, rho_w, scale_pat)
    AT = lax.optimization_barrier(As.T)
    ell_vals = ell_cols = None
    k = int(settings.sparse_row_nnz)
    if k > 0 and m > 0 and n > 0:
        k = min(k, n)
        if pat is not None:  # the pattern's entries at static indices, in runs of rows
            ell_vals, ell_cols = _gather_runs(As, _pattern_row_runs(pat, k, int(settings.pattern_row_runs)))
        else:  # each row's non-zeros (settings.sparse_build: by rank in column order, or by lax.top_k)
            ell_vals, ell_cols = _compress_rows(As, k, settings.sparse_build)
    col_vals = col_rows = heavy_cols = heavy_block = heavy_rows = None
    kc, d = int(settings.sparse_col_nnz), min(int(settings.dense_columns), n)
    if kc > 0 and m > 0 and n > 0:
        kc = min(kc, m)
        if pat is not None:
            heavy, hrows, hvalid, runs = _pattern_column_runs(pat, kc, d)
            col_vals, col_rows = _gather_runs(As.T, runs)
            if d > 0:
                heavy_cols = heavy
                if settings.pattern_dense_block:  # one (m, d) block: Âᵀ y's dense part is one product
                    heavy_block = As[:, heavy]
                else:  # their pattern entries (d, kh)
                    heavy_block, heavy_rows = _gather_pattern(As.T[heavy], hrows, hvalid)[0], hrows
        else:
            AT_light = As.T
            if d > 0:
                heavy_cols, heavy_block, AT_light = _split_heavy_columns(As, d)
            # each column's non-zeros in row order (the rows of Âᵀ, compressed as those of Â above)
            col_vals, col_rows = _compress_rows(AT_light, kc, settings.sparse_build)
    tail_forms = {}
    if pat is not None and tail > 0 and int(settings.tail_coupling_nnz) > 0:
        tc, tv = _pattern_tail(pat, tail, min(int(settings.tail_coupling_nnz), n - tail))
        tail_forms = dict(tail_cols=tc, tail_valid=tv, tail_fanin=_pattern_fanin(pat, tail, tc.shape[1]))
    return _Scaled(P=Ps, q=qs, A=As, l=ls, u=us, D=D, E=E, c=c, rho_w=rho_w, M=M, AT=AT, ell_vals=ell_vals,
                   ell_cols=ell_cols, col_vals=col_vals, col_rows=col_rows, heavy_cols=heavy_cols,
                   heavy_block=heavy_block, heavy_rows=heavy_rows, **tail_forms)


def _split_heavy_columns(A, d):
    """``(heavy_cols (d,) int32, heavy_block (r, d), AT_light (c, r))`` for A (r, c): the d columns with
    the most (structural) non-zeros, A's block of them, and Aᵀ with their rows zeroed (the part that
    ``_compress_rows`` compresses). Zero patterns of the scaled Â are those of A (E, D > 0)."""
    _, heavy_cols = lax.top_k(jnp.sum(A != 0, axis=0).astype(jnp.int32), d)
    heavy_cols = heavy_cols.astype(jnp.int32)
    return heavy_cols, A[:, heavy_cols], A.T.at[heavy_cols].set(0.0)


def _gather_pattern(X, idx, valid):
    """``(vals (r, k), idx (r, k) int32)``: X (r, c) at the static pattern ``idx`` (r, k), zero where
    ``valid`` (r, k) is False (the same form as :func:`_compress_rows`, indices shared by a batch)."""
    idx = jnp.asarray(idx)
    return jnp.where(valid, jnp.take_along_axis(X, idx, axis=1), jnp.zeros((), X.dtype)), idx


def _gather_runs(X, runs):
    """``(vals, idx)``: X (r, c) at the static runs of :func:`_runs_of`, as two tuples (a (r_g, k_g)
    value array and its numpy indices per run)."""
    vals = tuple(_gather_pattern(X[a:b], idx, valid)[0] for a, b, idx, valid in runs)
    return vals, tuple(idx for _, _, idx, _ in runs)


def _ell_mul(vals, idx, v):
    """``Σ_s vals[i, s] v[idx[i, s]]`` for every row i: one (r, k) form, or runs of them (tuples, rows in
    order, concatenated)."""
    if isinstance(vals, tuple):
        return jnp.concatenate([jnp.sum(a * v[jnp.asarray(c)], axis=1) for a, c in zip(vals, idx)])
    return jnp.sum(vals * v[idx], axis=1)


def _compress_rows(X, k, build="rank"):
    """ELLPACK form of X (r, c): ``(vals (r, k), cols (r, k) int32)``, k entries of each row and their
    columns, exact iff no row has more than k non-zeros (checked for a concrete A by
    ``_validate_sparsity``). ``build="rank"``: row i's first k non-zeros in column order (zero-padded: value
    0, column 0), by each entry's rank among its row's non-zeros with one scatter (entries past the k-th go
    to a dropped slot). ``"top_k"``: its k entries of largest magnitude (``lax.top_k``, a sort), the
    padding zeros at arbitrary columns."""
    if build == "top_k":
        _, cols = lax.top_k(jnp.abs(X), k)
        return jnp.take_along_axis(X, cols, axis=1), cols.astype(jnp.int32)
    r, c = X.shape
    nz = X != 0
    rank = jnp.cumsum(nz, axis=1, dtype=jnp.int32) - 1
    slot = jnp.where(nz & (rank < k), rank, k)
    row = jnp.arange(r)[:, None]
    vals = jnp.zeros((r, k + 1), X.dtype).at[row, slot].set(X)[:, :k]
    cols = jnp.zeros((r, k + 1), jnp.int32).at[row, slot].set(
        jnp.broadcast_to(jnp.arange(c, dtype=jnp.int32), (r, c)))[:, :k]
    return vals, cols


def _A_mul(sc: _Scaled, x):
    """Â x (m,) for x (n,): dense, or a gather over the row-compressed entries."""
    if sc.ell_vals is None:
        return sc.A @ x
    return _ell_mul(sc.ell_vals, sc.ell_cols, x)


def _AT_mul(sc: _Scaled, y):
    """Âᵀ y (n,) for y (m,): a gather over the column-compressed entries (plus the dense columns),
    dense, or a segment sum over the row-compressed entries."""
    if sc.col_vals is not None:
        out = _ell_mul(sc.col_vals, sc.col_rows, y)
        if sc.heavy_cols is not None:
            heavy = sc.heavy_block.T @ y if sc.heavy_rows is None else _ell_mul(sc.heavy_block, sc.heavy_rows, y)
            out = out.at[sc.heavy_cols].add(heavy)
        return out
    if sc.ell_vals is None:
        return sc.AT @ y
    n = sc.q.shape[0]
    vals, cols = (sc.ell_vals, sc.ell_cols) if isinstance(sc.ell_vals, tuple) else ((sc.ell_vals,), (sc.ell_cols,))
    bounds = np.cumsum([0] + [a.shape[0] for a in vals])
    return sum(jax.ops.segment_sum((a * y[b0:b1, None]).reshape(-1), jnp.asarray(c).reshape(-1), num_segments=n)
               for a, c, b0, b1 in zip(vals, cols, bounds[:-1], bounds[1:]))


# ----------------------------------------------------------------------------
# ADMM core
# ----------------------------------------------------------------------------
def _sweep_inverse(K):
    """Inverse of a symmetric positive definite ``K`` (n, n) by the sweep operator.

    Gauss–Jordan elimination on the diagonal pivots (no pivoting is needed for
    an SPD matrix: every pivot is a positive Schur-complement diagonal), one
    fused rank-1 update per pivot in a ``fori_loop``. On XLA:CPU this is
    several times faster than inverting through triangular solves (which
    lower to slow loops there) and it batches under ``vmap``.
    """
    n = K.shape[0]
    idx = jnp.arange(n)

    def sweep(k, A):
        col = lax.dynamic_index_in_dim(A, k, axis=1, keepdims=False)
        row = lax.dynamic_index_in_dim(A, k, axis=0, keepdims=False)
        inv_d = 1.0 / lax.dynamic_index_in_dim(col, k, keepdims=False)
        ek = idx == k
        colm = jnp.where(ek, 0.0, col)
        rowm = jnp.where(ek, 0.0, row)
        A = A - (colm * inv_d)[:, None] * rowm[None, :]
        A = jnp.where(ek[:, None], (rowm * inv_d)[None, :], A)
        A = jnp.where(ek[None, :], (colm * inv_d)[:, None], A)
        return jnp.where(ek[:, None] & ek[None, :], -inv_d, A)

    Ki = -lax.fori_loop(0, n, sweep, K)
    return 0.5 * (Ki + Ki.T)


def _loop_cholesky(K):
    """Lower Cholesky factor of an SPD ``K`` (n, n) in pure JAX (left-looking, one column per step).

    NaN where ``K`` is not positive definite (the square root of a non-positive
    pivot). Used on XLA:CPU instead of LAPACK's ``potrf``: under ``vmap`` the
    LAPACK custom call splits its batch over XLA's intra-op thread pool
    (``ParallelBatchMap``) and waits for the pieces, and when several XLA:CPU
    devices run programmes at once (``--xla_force_host_platform_device_count``)
    every pool thread can end up waiting that way — a deadlock seen with
    JAX 0.10.2 in the tuning's backward pass on 2 devices.
    """
    n = K.shape[0]
    idx = jnp.arange(n)

    def column(j, L):
        row = jnp.where(idx < j, lax.dynamic_index_in_dim(L, j, axis=0, keepdims=False), 0.0)  # L[j, :j]
        kcol = lax.dynamic_index_in_dim(K, j, axis=1, keepdims=False)
        d = jnp.sqrt(lax.dynamic_index_in_dim(kcol, j, keepdims=False) - jnp.sum(row * row))
        col = jnp.where(idx > j, (kcol - L @ row) / d, jnp.where(idx == j, d, 0.0))
        return lax.dynamic_update_index_in_dim(L, col, j, axis=1)

    return lax.fori_loop(0, n, column, jnp.zeros_like(K))


def _cholesky(K):
    """Lower Cholesky factor: :func:`_loop_cholesky` on XLA:CPU, ``jnp.linalg.cholesky`` elsewhere
    (resolved at trace time). NaN where ``K`` is not positive definite."""
    if jax.default_backend() == "cpu":
        return _loop_cholesky(K)
    return jnp.linalg.cholesky(K)


def _spd_inverse(K, backend=None):
    """K⁻¹ of an SPD (n, n) matrix: the sweep operator on XLA:CPU, elsewhere Cholesky ``K = L Lᵀ``, one
    triangular solve ``L⁻¹`` against the identity and the product ``L⁻ᵀ L⁻¹`` (LAPACK's ``potri`` order;
    batched cuSOLVER / cuBLAS kernels on a GPU, where n sequential sweep kernels would be slower).
    ``backend``: ``None`` resolves ``jax.default_backend()`` at trace time.

    The product must run at full float32 (the caller's ``default_matmul_precision("highest")`` scope): in
    TF32 (session 24) the cold CROA step's QPs ran 246.6 iterations on average instead of 219.6 and the
    closed loop moved (CROA occlusion −2.3 pp). At full precision, on an H200 (session 27, same call):
    91.3k against 85.7k scenario-steps/s for two triangular solves (1.07×), 93.2k against 87.7k real CROA
    QPs/s, 211.9 against 210.8 mean iterations, and the 1,000-run closed loop unchanged over two seeds
    (CROA −0.0 pp [−0.6, +0.5], RDA −0.0 pp [−0.3, +0.2]; ``docs/performance_history.md``)."""
    if (jax.default_backend() if backend is None else backend) == "cpu":
        return _sweep_inverse(K)
    L_inv = jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(K), jnp.eye(K.shape[0], dtype=K.dtype), lower=True)
    return L_inv.T @ L_inv


def _factor(sc: _Scaled, rho, sigma, linear_solver="inverse", tail=0, tail_nnz=0, keep_K=True, pattern=None):
    """Factor of ``K = P̂ + σI + ρ M``: (2, n, n) [Cholesky L or K⁻¹, K], or with ``tail`` > 0 (static;
    the inverse only) a :class:`_TailFactor` (``tail_nnz``: see ``ADMMSettings.tail_coupling_nnz``; the
    coupling's indices are ``sc.tail_cols`` where a sparsity pattern gave them, else its largest entries;
    ``keep_K`` False: no ``K`` in it, for solves without the refinement step, the only reader of ``K``).
    ``rho`` may be a pair ``(ρ, rw)`` with the rows' activity factors rw (m,) (``ADMMSettings.active_rho_scale``):
    then ``M = ÂᵀWÂ`` is formed anew with the weights ``W = diag(w · rw)`` (by the gathers of the
    ``pattern`` holding Â's non-zeros, or densely without one)."""
    n = sc.q.shape[0]
    if isinstance(rho, tuple):
        rho, rw = rho
        M = _gram(sc.A, sc.rho_w * rw, pattern)
    else:
        M = sc.M
    K = sc.P + sigma * jnp.eye(n, dtype=sc.q.dtype) + rho * M
    if tail > 0:
        h = n - tail
        d = jnp.diagonal(K)[h:]
        K_th = K[h:, :h]
        S_inv = _spd_inverse(K[:h, :h] - K_th.T @ (K_th / d[:, None]))
        if tail_nnz > 0:
            k = min(int(tail_nnz), h)
            if sc.tail_cols is not None:  # the sparsity pattern's static indices
                coupling, cols = _gather_pattern(K_th, sc.tail_cols, sc.tail_valid)
                flat = coupling.reshape(-1)
                fanin = tuple(jnp.where(ok, flat[pos], jnp.zeros((), flat.dtype)) for _, pos, ok in sc.tail_fanin)
                return _TailFactor(S_inv, coupling, cols, d, K if keep_K else None, fanin)
            _, cols = lax.top_k(jnp.abs(K_th), k)
            return _TailFactor(S_inv, jnp.take_along_axis(K_th, cols, axis=1), cols.astype(jnp.int32), d,
                               K if keep_K else None)
        return _TailFactor(S_inv, K_th, None, d, K if keep_K else None)
    if linear_solver == "inverse":
        return jnp.stack([_spd_inverse(K), K])
    return jnp.stack([_cholesky(K), K])


def _keeps_K(settings: ADMMSettings) -> bool:
    """Whether a tail factor keeps ``K``: only the refinement step of the explicit inverse reads it."""
    return bool(settings.inverse_refinement) and settings.linear_solver in ("inverse", "auto")


def _zero_factor(n, dtype, tail=0, tail_nnz=0, keep_K=True, fanin=None):
    """A factor of the shapes :func:`_factor` returns, filled with zeros (the state before the first one;
    ``fanin``: ``sc.tail_fanin``)."""
    if tail > 0:
        h = n - tail
        k = min(int(tail_nnz), h) if tail_nnz > 0 else h
        cols = jnp.zeros((tail, k), jnp.int32) if tail_nnz > 0 else None
        return _TailFactor(jnp.zeros((h, h), dtype), jnp.zeros((tail, k), dtype), cols, jnp.ones((tail,), dtype),
                           jnp.zeros((n, n), dtype) if keep_K else None,
                           None if fanin is None else tuple(jnp.zeros(pos.shape, dtype) for _, pos, _ in fanin))
    return jnp.zeros((2, n, n), dtype)


def _factor_solve(F, b, linear_solver, sc: Optional[_Scaled] = None):
    """K⁻¹ b (n,) for ``F``: a (factor, K) pair split from :func:`_factor`'s array, or a :class:`_TailFactor`
    (its coupling at the static indices of ``sc.tail_cols`` / ``sc.tail_fanin`` where ``sc`` has them:
    gathers shared by a batch instead of a scatter)."""
    if not isinstance(F, _TailFactor):
        return _lin_solve(F[0], b, linear_solver)
    h = F.S_inv.shape[0]
    b_h, b_t = b[:h], b[h:]
    t = b_t / F.d
    static = sc is not None and sc.tail_cols is not None
    if F.cols is None:
        r = b_h - F.coupling.T @ t
    elif static:  # K_htᵀ t by head variable: a gather of t beside the couplings held by head variable
        r = b_h - _ell_mul(F.fanin, tuple(tails for tails, _, _ in sc.tail_fanin), t)
    else:
        r = b_h - jax.ops.segment_sum((F.coupling * t[:, None]).reshape(-1), F.cols.reshape(-1), num_segments=h)
    x_h = F.S_inv @ r
    if F.cols is None:
        K_th_x = F.coupling @ x_h
    else:
        K_th_x = jnp.sum(F.coupling * x_h[jnp.asarray(sc.tail_cols) if static else F.cols], axis=1)
    return jnp.concatenate([x_h, (b_t - K_th_x) / F.d])


def _select_rows(keep, new, old):
    """Pytrees of batched arrays: ``new``'s row where ``keep`` (B,) is True, else ``old``'s."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, old)


def _broadcast_unbatched(tree, batched, size):
    """``tree`` with each leaf whose ``batched`` flag (a custom_vmap rule's ``in_batched``) is False repeated
    to a leading axis of ``size``."""
    return jax.tree_util.tree_map(lambda a, b: a if b else jnp.broadcast_to(a, (size,) + jnp.shape(a)), tree, batched)


def _take_rows(tree, batched, idx):
    """Rows ``idx`` (k,) of ``tree``'s batched leaves (indices past the end clipped to the last row); the
    unbatched leaves as they are."""
    return jax.tree_util.tree_map(lambda a, b: jnp.take(a, idx, axis=0, mode="clip") if b else a, tree, batched)


def _put_rows(tree, idx, new):
    """``tree``'s batched leaves with rows ``idx`` (k,) replaced by ``new``'s k rows (indices past the end
    dropped: the padding slots of :func:`_take_rows`)."""
    return jax.tree_util.tree_map(lambda a, n: a.at[idx].set(n, mode="drop"), tree, new)


def _is_running(state: "_State", settings: ADMMSettings):
    """() bool: the problem of ``state`` still iterates (no status yet, below the iteration cap)."""
    return (state.status == RUNNING) & (state.it < int(settings.num_segments) * int(settings.check_every))


def _refactor_if(pred, sc: _Scaled, rho, F, sigma, linear_solver, tail=0, tail_nnz=0, keep_K=True, fraction=1.0,
                 pattern=None):
    """``F`` refactorised with ``rho`` if ``pred`` (one problem: a ``lax.cond``).

    Under ``jax.vmap`` a ``lax.cond`` with a batched predicate becomes a
    select that runs the factorisation of every problem in every segment
    (measured: half the time of 64 vmapped planner QPs on the 2-core CPU).
    The ``custom_vmap`` rule below instead factorises only when *some*
    problem needs it (``lax.cond`` on ``any(pred)``) and keeps the old
    factor of the others, so each problem gets exactly what the unbatched
    ``lax.cond`` gives it. With ``fraction`` < 1 (``ADMMSettings.refactor_fraction``)
    a segment in which at most ``ceil(fraction · B)`` of the B problems need
    a factor gathers those, factorises them alone and scatters their factors
    back (padding slots dropped); more than that, the whole batch as before.

    Args:
        pred: () bool. sc: scaled problem. rho: () step, or the pair (ρ, rw (m,)) of :func:`_factor`.
        F: the current factor (:func:`_factor`). sigma, linear_solver, tail, tail_nnz, keep_K, fraction,
        pattern: static.

    Returns:
        the factor, with F's structure.
    """

    def factor(s, r):
        return _factor(s, r, sigma, linear_solver, tail, tail_nnz, keep_K, pattern)

    # both functions set the products' precision themselves: the rule is traced when an outer vmap
    # batches the solve, which can be after solve_qp (and its precision scope) has returned
    @jax.custom_batching.custom_vmap
    def refactor(pred, sc, rho, F):
        with jax.default_matmul_precision("highest"):
            return lax.cond(pred, lambda: factor(sc, rho), lambda: F)

    @refactor.def_vmap
    def _rule(axis_size, in_batched, pred, sc, rho, F):
        pred_b, sc_b, rho_b, F_b = in_batched
        pred = pred if pred_b else jnp.broadcast_to(pred, (axis_size,))
        F = _broadcast_unbatched(F, F_b, axis_size)
        # the problems' unbatched data (shared by the batch) stays unbatched: in_axes None, not a broadcast
        axes = jax.tree_util.tree_map(lambda b: 0 if b else None, (sc_b, rho_b))
        batched_factor = jax.vmap(factor, in_axes=axes)

        def whole_batch():
            new = batched_factor(sc, rho)
            return _select_rows(pred, new, F)

        cap = int(np.ceil(float(fraction) * axis_size))
        with jax.default_matmul_precision("highest"):
            if cap >= axis_size:
                out = lax.cond(jnp.any(pred), whole_batch, lambda: F)
            else:
                def compacted():
                    # the (at most cap) problems that need a factor; padding slots point past the batch
                    idx = jnp.nonzero(pred, size=cap, fill_value=axis_size)[0]
                    new = batched_factor(_take_rows(sc, sc_b, idx), _take_rows(rho, rho_b, idx))
                    return _put_rows(F, idx, new)

                count = jnp.sum(pred.astype(jnp.int32))
                branch = jnp.where(count == 0, 0, jnp.where(count <= cap, 1, 2))
                out = lax.switch(branch, (lambda: F, compacted, whole_batch))
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return refactor(pred, sc, rho, F)


def _lin_solve(F, b, linear_solver):
    if linear_solver == "inverse":
        return F @ b
    return _cho_solve(F, b)


def _cho_solve(L, b):
    w = jax.scipy.linalg.solve_triangular(L, b, lower=True)
    return jax.scipy.linalg.solve_triangular(L, w, lower=True, trans=1)


def _admm_update(q, l, u, rho_vec, sigma, alpha, x, z, y, AT_mul, solve, A_mul, K_mul=None):
    """One iteration of OSQP Algorithm 1 (lines numbered as in the paper), with the products given:
    ``AT_mul(w) = Âᵀ w``, ``solve(b) = K⁻¹ b`` (the factor's solve), ``A_mul(v) = Â v`` and, for one step
    of iterative refinement of the solve, ``K_mul(v) = K v`` (``None``: no refinement)."""
    # line 3: (x̃, ν) from the KKT system, here in its reduced (quasi-definite
    #         eliminated) form  (P + σI + Aᵀ diag(ρ) A) x̃ = σx − q + Aᵀ(ρz − y)
    rhs = sigma * x - q + AT_mul(rho_vec * z - y)
    x_t = solve(rhs)
    if K_mul is not None:
        # one step of iterative refinement: an explicit float32 inverse of a
        # badly conditioned K is not backward stable, the refined solve is
        x_t = x_t + solve(rhs - K_mul(x_t))
    # line 4: z̃ = z + ρ⁻¹(ν − y)  ==  A x̃ in the reduced form
    z_t = A_mul(x_t)
    # line 5: x ← α x̃ + (1 − α) x
    x_new = alpha * x_t + (1.0 - alpha) * x
    # line 6: z ← Π(α z̃ + (1 − α) z + ρ⁻¹ y)
    z_relax = alpha * z_t + (1.0 - alpha) * z
    z_new = jnp.clip(z_relax + y / rho_vec, l, u)
    # line 7: y ← y + ρ(α z̃ + (1 − α) z − z)
    y_new = y + rho_vec * (z_relax - z_new)
    return x_new, z_new, y_new


def _admm_step(sc: _Scaled, F, rho_vec, sigma, alpha, x, z, y, linear_solver="cholesky", refine=True):
    """One ADMM iteration of one problem (:func:`_admm_update`); ``F``: the (factor, K) pair or the
    :class:`_TailFactor` of :func:`_factor`."""
    K_mul = None
    if linear_solver == "inverse" and refine:
        K = F.K if isinstance(F, _TailFactor) else F[1]
        K_mul = functools.partial(jnp.matmul, K)
    return _admm_update(sc.q, sc.l, sc.u, rho_vec, sigma, alpha, x, z, y, functools.partial(_AT_mul, sc),
                        lambda b: _factor_solve(F, b, linear_solver, sc), functools.partial(_A_mul, sc), K_mul)


# batch-minor forms (ADMMSettings.vmap_layout="batch_minor"): arrays (…, B), the batch last, a compressed
# form's values slot-major, (k, r, B); the static indices of a sparsity pattern are shared by the batch, so
# that a gather reads whole rows of B numbers
_BM_UNROLL = 16  # compressed forms with at most this many slots are summed slot by slot (elementwise adds)


class _BMIndices(NamedTuple):
    """The static (numpy) indices of a pattern's compressed forms, as :func:`_scale` builds them, taken from
    the settings: a ``custom_vmap`` rule may receive ``_Scaled``'s own copies as traced values."""

    ell_cols: tuple  # per run of rows: (r, k) column indices of the row form
    col_rows: tuple  # per run of columns: (c, kc) row indices of the column form
    heavy_cols: Optional[np.ndarray]  # (d,) the dense columns, or None
    heavy_rows: Optional[np.ndarray]  # (d, kh) their pattern rows, or None (the dense (m, d) block)
    tail_cols: Optional[np.ndarray]  # (t, k) head indices of the tail couplings, or None (dense coupling)
    tail_fanin: Optional[tuple]  # per run of head variables: (r, f) the tail variables each couples to


def _bm_indices(settings: ADMMSettings, n: int, m: int, tail: int) -> _BMIndices:
    """:class:`_BMIndices` of ``settings.sparsity_pattern`` for a QP with n variables, m rows and ``tail``
    eliminated tail variables (the same calls, so the same indices, as :func:`_scale`)."""
    pat = settings.sparsity_pattern
    k = min(int(settings.sparse_row_nnz), n)
    ell_cols = tuple(idx for _, _, idx, _ in _pattern_row_runs(pat, k, int(settings.pattern_row_runs)))
    kc, d = min(int(settings.sparse_col_nnz), m), min(int(settings.dense_columns), n)
    heavy, hrows, _, runs = _pattern_column_runs(pat, kc, d)
    tail_cols = fanin = None
    if tail > 0 and int(settings.tail_coupling_nnz) > 0:
        tail_cols, _ = _pattern_tail(pat, tail, min(int(settings.tail_coupling_nnz), n - tail))
        fanin = tuple(tails for tails, _, _ in _pattern_fanin(pat, tail, tail_cols.shape[1]))
    return _BMIndices(ell_cols, tuple(idx for _, _, idx, _ in runs), heavy if d > 0 else None,
                      None if d == 0 or settings.pattern_dense_block else hrows, tail_cols, fanin)


def _bm_ell_mul(vals, idx, v):
    """:func:`_ell_mul` batch-minor: vals (k, r, B) (or runs of them), static idx (r, k), v (c, B) → (r, B).

    Up to ``_BM_UNROLL`` slots the sum runs slot by slot (one elementwise fusion on XLA:CPU; as a reduction
    over the small slot axis, a YNNPACK fusion there ran at under 1 GFLOP/s, and the batch-minor loop at
    0.71× ``lax.map``'s rate against 1.6× slot by slot, in one run of session 36), beyond as a reduction
    over the leading slot axis."""
    if isinstance(vals, tuple):
        return jnp.concatenate([_bm_ell_mul(a, c, v) for a, c in zip(vals, idx)])
    idx = np.asarray(idx)
    if idx.shape[1] > _BM_UNROLL:
        return jnp.sum(vals * v[idx.T], axis=0)
    acc = vals[0] * v[idx[:, 0]]
    for s in range(1, idx.shape[1]):
        acc = acc + vals[s] * v[idx[:, s]]
    return acc


def _bm_matvec(K, v):
    """K (B, r, c) batch-major times v (c, B) batch-minor → (r, B): one batched product."""
    return jnp.einsum("bij,bj->bi", K, v.T).T


def _bm_AT_mul(ix: _BMIndices, col_vals, heavy_block, y):
    """:func:`_AT_mul` batch-minor (the column-compressed form): y (m, B) → Âᵀ y (n, B)."""
    out = _bm_ell_mul(col_vals, ix.col_rows, y)
    if ix.heavy_cols is not None:
        if ix.heavy_rows is None:  # the dense (m, d, B) block
            heavy = jnp.sum(heavy_block * y[:, None, :], axis=0)
        else:
            heavy = _bm_ell_mul(heavy_block, ix.heavy_rows, y)
        out = out.at[ix.heavy_cols].add(heavy)
    return out


def _bm_factor_solve(ix: _BMIndices, F, b):
    """:func:`_factor_solve` batch-minor: b (n, B); ``F`` with its matrices (K⁻¹ or S⁻¹, K) batch-major and a
    :class:`_TailFactor`'s diagonal, couplings and fan-in batch-minor (as :func:`_iterations`'s rule lays them out)."""
    if not isinstance(F, _TailFactor):
        return _bm_matvec(F[0], b)
    h = F.S_inv.shape[-1]
    b_h, b_t = b[:h], b[h:]
    t = b_t / F.d
    if ix.tail_cols is None:  # dense coupling (t, h, B)
        r = b_h - jnp.sum(F.coupling * t[:, None, :], axis=0)
    else:
        r = b_h - _bm_ell_mul(F.fanin, ix.tail_fanin, t)
    x_h = _bm_matvec(F.S_inv, r)
    if ix.tail_cols is None:
        K_th_x = jnp.sum(F.coupling * x_h[None], axis=1)
    else:
        K_th_x = _bm_ell_mul(F.coupling, ix.tail_cols, x_h)
    return jnp.concatenate([x_h, (b_t - K_th_x) / F.d])


_BM_NAMES = ("q", "l", "u", "ell_vals", "col_vals", "heavy_block")  # the arrays of _Scaled an iteration reads


def _bm_with(sc: _Scaled, arrays) -> _Scaled:
    """``sc`` with its :data:`_BM_NAMES` arrays replaced by ``arrays`` and the arrays no product reads
    dropped, so that no batched value but its arguments enters a ``custom_vmap`` function closed over ``sc``
    (what stays are index arrays shared by the batch)."""
    return sc._replace(P=None, A=None, D=None, E=None, c=None, M=None, AT=None, rho_w=None,
                       **dict(zip(_BM_NAMES, arrays)))


def _last(tree):
    """Batched leaves (B, …) → (…, B)."""
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), tree)


def _slot_major(tree):
    """Batched compressed forms (B, r, k) → (k, r, B)."""
    return jax.tree_util.tree_map(lambda a: jnp.transpose(a, (2, 1, 0)), tree)


def _bm_arrays(ix: _BMIndices, arrays):
    """The batched :data:`_BM_NAMES` ``arrays`` (leading B) in batch-minor form."""
    q, l, u, ell_vals, col_vals, heavy_block = arrays
    dense_heavy = ix.heavy_cols is not None and ix.heavy_rows is None  # the (B, m, d) block → (m, d, B)
    return (*_last((q, l, u)), _slot_major(ell_vals), _slot_major(col_vals),
            _last(heavy_block) if dense_heavy else _slot_major(heavy_block))


def _bm_product(sc: _Scaled, ix: _BMIndices, transpose: bool, v):
    """``Â v`` (``transpose`` False) or ``Âᵀ v`` of one problem, whose ``vmap`` runs the batch-minor product
    (``ADMMSettings.vmap_layout="batch_minor"``: the batch transposed in and out, the forms as in
    :func:`_iterations`)."""
    plain = _AT_mul if transpose else _A_mul

    @jax.custom_batching.custom_vmap
    def product(arrays, v):
        return plain(_bm_with(sc, arrays), v)

    @product.def_vmap
    def _rule(axis_size, in_batched, arrays, v):
        arrays, v = _broadcast_unbatched((arrays, v), tuple(in_batched), axis_size)
        _, _, _, ell_vals, col_vals, heavy_block = _bm_arrays(ix, arrays)
        if transpose:
            out = _bm_AT_mul(ix, col_vals, heavy_block, v.T)
        else:
            out = _bm_ell_mul(ell_vals, ix.ell_cols, v.T)
        return out.T, True

    return product(tuple(getattr(sc, k) for k in _BM_NAMES), v)


def _iterations(sc: _Scaled, F, rho_vec, sigma, alpha, x, z, y, count, linear_solver, refine, ix=None):
    """``count`` ≥ 1 ADMM iterations from ``(x, z, y)``: ``(x, y)`` after ``count − 1`` of them and
    ``(x1, z1, y1)`` after all (the infeasibility test reads the last differences).

    One problem: a ``fori_loop`` of :func:`_admm_step`. With the static indices ``ix`` of a pattern
    (``ADMMSettings.vmap_layout="batch_minor"``) a ``custom_vmap`` rule runs a batch of them with the
    batch as the last axis of the iterates and of the compressed forms (transposed here, once a call;
    ``K⁻¹`` / ``S⁻¹`` and ``K`` stay batch-major) and returns the batch-major results.
    """
    def plain(sc, F, rho_vec, x, z, y):
        def step(x, z, y):
            return _admm_step(sc, F, rho_vec, sigma, alpha, x, z, y, linear_solver=linear_solver, refine=refine)

        x, z, y = lax.fori_loop(0, int(count) - 1, lambda _, c: step(*c), (x, z, y))
        x1, z1, y1 = step(x, z, y)
        return x, y, x1, z1, y1

    if ix is None:
        return plain(sc, F, rho_vec, x, z, y)

    keep_K = linear_solver == "inverse" and refine

    @jax.custom_batching.custom_vmap
    def run(arrays, F, rho_vec, x, z, y):
        with jax.default_matmul_precision("highest"):
            return plain(_bm_with(sc, arrays), F, rho_vec, x, z, y)

    @run.def_vmap
    def _rule(axis_size, in_batched, arrays, F, rho_vec, x, z, y):
        arrays, F, rho_vec, x, z, y = _broadcast_unbatched((arrays, F, rho_vec, x, z, y), tuple(in_batched), axis_size)
        q, l, u, ell_vals, col_vals, heavy_block = _bm_arrays(ix, arrays)
        rho_vec, x, z, y = _last((rho_vec, x, z, y))
        if isinstance(F, _TailFactor):  # S⁻¹ and K batch-major, the rest batch-minor
            coupling = _last(F.coupling) if ix.tail_cols is None else _slot_major(F.coupling)
            F = F._replace(coupling=coupling, d=_last(F.d), fanin=_slot_major(F.fanin))
        K = F.K if isinstance(F, _TailFactor) else F[1]
        K_mul = functools.partial(_bm_matvec, K) if keep_K else None

        def step(x, z, y):
            return _admm_update(q, l, u, rho_vec, sigma, alpha, x, z, y,
                                functools.partial(_bm_AT_mul, ix, col_vals, heavy_block),
                                functools.partial(_bm_factor_solve, ix, F),
                                functools.partial(_bm_ell_mul, ell_vals, ix.ell_cols), K_mul)

        with jax.default_matmul_precision("highest"):
            x, z, y = lax.fori_loop(0, int(count) - 1, lambda _, c: step(*c), (x, z, y))
            x1, z1, y1 = step(x, z, y)
        out = tuple(jnp.moveaxis(a, -1, 0) for a in (x, y, x1, z1, y1))
        return out, (True,) * 5

    return run(tuple(getattr(sc, k) for k in _BM_NAMES), F, rho_vec, x, z, y)


def _unscale(sc: _Scaled, x, z, y):
    return sc.D * x, z / sc.E, sc.E * y / sc.c


def _products(sc: _Scaled, ix: Optional[_BMIndices]):
    """``(Â·, Âᵀ·)`` of one problem; with a pattern's static indices ``ix`` their ``vmap`` runs batch-minor."""
    if ix is not None:
        return functools.partial(_bm_product, sc, ix, False), functools.partial(_bm_product, sc, ix, True)
    return functools.partial(_A_mul, sc), functools.partial(_AT_mul, sc)


def _residuals(sc: _Scaled, settings: ADMMSettings, x, z, y, ix=None):
    """Unscaled residuals and the termination test (OSQP eq. 24); ``ix``: see :func:`_products`."""
    A_mul, AT_mul = _products(sc, ix)
    Ax = A_mul(x)
    Px = sc.P @ x
    Aty = AT_mul(y)
    inv_E = 1.0 / sc.E
    inv_cD = 1.0 / (sc.c * sc.D)
    r_prim_vec = inv_E * (Ax - z)
    r_dual_vec = inv_cD * (Px + sc.q + Aty)
    prim = jnp.max(jnp.abs(r_prim_vec), initial=0.0)
    dual = jnp.max(jnp.abs(r_dual_vec), initial=0.0)
    prim_scale = jnp.maximum(jnp.max(jnp.abs(inv_E * Ax), initial=0.0), jnp.max(jnp.abs(inv_E * z), initial=0.0))
    dual_scale = jnp.maximum(
        jnp.maximum(jnp.max(jnp.abs(inv_cD * Px), initial=0.0), jnp.max(jnp.abs(inv_cD * Aty), initial=0.0)),
        jnp.max(jnp.abs(inv_cD * sc.q), initial=0.0),
    )
    eps_prim = settings.eps_abs + settings.eps_rel * prim_scale
    eps_dual = settings.eps_abs + settings.eps_rel * dual_scale
    converged = (prim <= eps_prim) & (dual <= eps_dual)
    # ρ estimate (OSQP §5.2), in the scaled problem
    tiny = jnp.finfo(x.dtype).tiny ** 0.5
    sp = jnp.max(jnp.abs(Ax - z), initial=0.0) / (
        jnp.maximum(jnp.max(jnp.abs(Ax), initial=0.0), jnp.max(jnp.abs(z), initial=0.0)) + tiny
    )
    sd = jnp.max(jnp.abs(Px + sc.q + Aty), initial=0.0) / (
        jnp.maximum(
            jnp.maximum(jnp.max(jnp.abs(Px), initial=0.0), jnp.max(jnp.abs(Aty), initial=0.0)),
            jnp.max(jnp.abs(sc.q), initial=0.0),
        )
        + tiny
    )
    ratio = jnp.sqrt(sp / (sd + tiny))
    return prim, dual, converged, ratio


def _infeasibility(sc: _Scaled, settings: ADMMSettings, l, u, dx_s, dy_s, ix=None):
    """Primal / dual infeasibility certificates (OSQP eqs. 25–26), unscaled.

    Args:
        l, u: (m,) unscaled bounds; dx_s (n,), dy_s (m,) scaled last steps.
        ix: see :func:`_products`.
    """
    A_mul, AT_mul = _products(sc, ix)
    eps_p = settings.eps_prim_inf
    eps_d = settings.eps_dual_inf
    u_inf = u >= _INF_BOUND
    l_inf = l <= -_INF_BOUND
    # primal: δy projected onto the polar of the recession cone of [l, u]
    dy = sc.E * dy_s / sc.c
    dy = jnp.where(u_inf & l_inf, 0.0, jnp.where(u_inf, jnp.minimum(dy, 0.0), jnp.where(l_inf, jnp.maximum(dy, 0.0), dy)))
    ndy = jnp.max(jnp.abs(dy), initial=0.0)
    Atdy = AT_mul(dy / sc.E) / sc.D  # = Aᵀ δy unscaled
    u_fin = jnp.where(u_inf, 0.0, u)
    l_fin = jnp.where(l_inf, 0.0, l)
    support = jnp.sum(u_fin * jnp.maximum(dy, 0.0)) + jnp.sum(l_fin * jnp.minimum(dy, 0.0))
    tiny = jnp.finfo(dy.dtype).tiny ** 0.5
    prim_inf = (
        (ndy > tiny)
        & (jnp.max(jnp.abs(Atdy), initial=0.0) <= eps_p * ndy)
        & (support < -eps_p * ndy)
    )
    # dual: δx a recession direction with negative cost
    dx = sc.D * dx_s
    ndx = jnp.max(jnp.abs(dx), initial=0.0)
    Pdx = (sc.P @ dx_s) / (sc.c * sc.D)
    Adx = A_mul(dx_s) / sc.E
    qdx = jnp.sum(sc.q * dx_s) / sc.c
    ok_u = jnp.where(u_inf, True, Adx <= eps_d * ndx)
    ok_l = jnp.where(l_inf, True, Adx >= -eps_d * ndx)
    dual_inf = (
        (ndx > tiny)
        & (jnp.max(jnp.abs(Pdx), initial=0.0) <= eps_d * ndx)
        & (qdx < -eps_d * ndx)
        & jnp.all(ok_u)
        & jnp.all(ok_l)
    )
    return prim_inf, dual_inf, dy


def _segment(sc: _Scaled, settings: ADMMSettings, sigma, l, u, state: _State, early_exit: bool, tail=0) -> _State:
    """``check_every`` ADMM iterations with one factorisation, then the checks (``tail``: static, the
    number of eliminated tail variables, 0 for none)."""
    alpha = settings.alpha
    ls = "inverse" if settings.linear_solver == "auto" else settings.linear_solver
    tnnz = int(settings.tail_coupling_nnz)
    keep_K = _keeps_K(settings)
    # refactorise only when ρ changed since the last factorisation (one QP /
    # lax.map: a lax.cond; under vmap: only in segments where some running
    # problem of the batch changed ρ, see _refactor_if)
    by_activity = state.rw is not None  # settings.active_rho_scale > 1: the rows' steps follow their activity
    changed = state.rho != state.F_rho
    key = state.rho
    pattern = None
    if by_activity:
        changed = changed | jnp.any(state.rw != state.F_rw)
        key = (state.rho, state.rw)
        pattern = settings.sparsity_pattern if sc.q.shape[0] and sc.l.shape[0] else None
    if early_exit:
        # only a running problem needs its factor: under vmap the batched while_loop runs the segment for
        # the finished ones too and drops their results (a finished problem whose last segment changed ρ
        # made every later segment refactorise the whole batch); alone, a running problem is the only one
        stale = changed & _is_running(state, settings)
        L = _refactor_if(stale, sc, key, state.F, sigma, ls, tail, tnnz, keep_K, settings.refactor_fraction, pattern)
    else:  # unrolled (differentiated) solves keep the plain lax.cond
        L = lax.cond(changed, lambda: _factor(sc, key, sigma, ls, tail, tnnz, keep_K, pattern), lambda: state.F)
    rho_vec = state.rho * sc.rho_w
    if by_activity:
        rho_vec = rho_vec * state.rw
    FK = L if isinstance(L, _TailFactor) else (L[0], L[1])  # (factor, K), split outside the iteration loop

    # the loop carries the iterates alone and the segment's last iteration runs after it: carrying the
    # previous iterate too (for the infeasibility test's differences) copied x and y in every iteration
    # on a GPU (an H100 at B = 4,096 CROA steps: 90.5k -> 96.0k scenario-steps/s)
    n, m = sc.q.shape[0], sc.l.shape[0]
    # the batch-minor layout (vmap_layout) for the solve's iterations, with the pattern's static indices
    ix = _bm_indices(settings, n, m, tail) if early_exit and settings.vmap_layout == "batch_minor" and n and m else None
    x, y, x1, z1, y1 = _iterations(sc, FK, rho_vec, sigma, alpha, state.x, state.z, state.y, int(settings.check_every),
                                   ls, settings.inverse_refinement, ix)
    prim, dual, converged, ratio = _residuals(sc, settings, x1, z1, y1, ix)
    prim_inf, dual_inf, dy = _infeasibility(sc, settings, l, u, x1 - x, y1 - y, ix)
    it = state.it + int(settings.check_every)
    finite = jnp.all(jnp.isfinite(x1)) & jnp.all(jnp.isfinite(y1))
    status = jnp.where(
        ~finite,
        NON_CONVEX,
        jnp.where(converged, SOLVED, jnp.where(prim_inf, PRIMAL_INFEASIBLE, jnp.where(dual_inf, DUAL_INFEASIBLE, RUNNING))),
    ).astype(jnp.int32)
    if not early_exit:
        status = jnp.where(status == NON_CONVEX, NON_CONVEX, RUNNING).astype(jnp.int32)
    rw = act = None
    if by_activity:
        # the next segment's activity factors: s on the inequality rows whose z lies on a bound (z is the
        # projection onto [l, u], so exactly on it), 1/s on the other inequality rows; a row's factor
        # changes only where its activity is that of the last check too (rows whose guess flips from check
        # to check keep their step, so that a guess cannot cycle), except at the first check
        free, eq = _row_kinds(l, u)
        s = jnp.asarray(settings.active_rho_scale, z1.dtype)
        act = (z1 == sc.l) | (z1 == sc.u)
        new = jnp.where(act, s, 1.0 / s)
        rw = jnp.where(free | eq, 1.0, jnp.where((state.rw == 1.0) | (act == state.act), new, state.rw))
        rw = rw.astype(z1.dtype)
    # adaptive ρ between segments (by activity: only in a segment whose rows keep their factors, as the
    # residuals' balance that sets ρ shifts when they change)
    rho = state.rho
    if settings.adaptive_rho:
        rho_new = jnp.clip(rho * ratio, settings.rho_min, settings.rho_max)
        change = (rho_new > settings.adaptive_rho_tolerance * rho) | (rho_new < rho / settings.adaptive_rho_tolerance)
        change = change & jnp.isfinite(rho_new)
        if by_activity:
            change = change & jnp.all(rw == state.rw)
        rho = jnp.where(change, rho_new, rho)
    return _State(
        x=x1, z=z1, y=y1, rho=rho, it=it, status=status, dy=dy, prim_res=prim, dual_res=dual, F=L, F_rho=state.rho,
        rw=rw, F_rw=state.rw, act=act,
    )


# ----------------------------------------------------------------------------
# Active-set KKT solves (polishing and implicit gradients)
# ----------------------------------------------------------------------------
def active_set(z, y, l, u):
    """OSQP's polishing rule for the active set.

    Args:
        z: (m,) constraint values, y: (m,) multipliers, l, u: (m,) bounds.

    Returns:
        lower: (m,) bool, row active at ``l``; upper: (m,) bool, active at
        ``u``. Equality rows (``l == u``) are always active (as upper if
        ``y ≥ 0``, else as lower).
    """
    lower = (z - l) < -y
    upper = (u - z) < y
    eq = (l == u) & jnp.isfinite(l)
    upper = upper | (eq & ~lower & (y >= 0))
    lower = lower | (eq & ~upper)
    return lower, upper


def _kkt_solve(P, A, mask, r1, r2, delta, refine, linear_solver="cholesky"):
    """Solve ``[[P, A_Sᵀ], [A_S, 0]] [w; v_S] = [r1; r2_S]`` on active rows S.

    Uses the regularised quasi-definite matrix ``[[P + δI, A_Sᵀ], [A_S, −δI]]``
    reduced to ``(P + δI + A_Sᵀ A_S / δ)`` (one n×n Cholesky, or its inverse by
    the sweep operator with ``linear_solver="inverse"``) and ``refine`` steps
    of iterative refinement against the unregularised system. Rows outside S
    get ``v = 0``.

    Args:
        P: (n, n), A: (m, n), mask: (m,) float 0/1, r1: (n,), r2: (m,).

    Returns:
        w: (n,), v: (m,).
    """
    n = P.shape[0]
    Am = mask[:, None] * A
    K = P + delta * jnp.eye(n, dtype=P.dtype) + (Am.T @ Am) / delta
    L = _spd_inverse(K) if linear_solver == "inverse" else _cholesky(K)
    r2 = mask * r2

    def reg_solve(s1, s2):
        # [[P+δI, A_Sᵀ], [A_S, −δI]] [a; b] = [s1; s2]  ⇒  b = (A_S a − s2)/δ
        a = _lin_solve(L, s1 + Am.T @ s2 / delta, linear_solver)
        b = mask * (Am @ a - s2) / delta
        return a, b

    def refine_step(_, wv):
        w, v = wv
        e1 = r1 - (P @ w + Am.T @ v)
        e2 = r2 - Am @ w
        dw, dv = reg_solve(e1, e2)
        return w + dw, v + dv

    w, v = reg_solve(r1, r2)
    if int(refine) > 0:
        w, v = lax.fori_loop(0, int(refine), refine_step, (w, v))
    return w, v


def _polish(P, q, A, l, u, x, z, y, delta, refine, linear_solver="cholesky"):
    """Polished candidate on the active set guessed from (z, y) (OSQP §4)."""
    lower, upper = active_set(z, y, l, u)
    mask = (lower | upper).astype(q.dtype)
    b = jnp.where(upper, u, jnp.where(lower, l, 0.0))
    b = jnp.where(mask > 0, b, 0.0)
    xp, yp = _kkt_solve(P, A, mask, -q, b, delta, refine, linear_solver)
    zp = jnp.clip(A @ xp, l, u)
    return xp, zp, yp, lower, upper


# ----------------------------------------------------------------------------
# Solver
# ----------------------------------------------------------------------------
def _prepare(P, q, A, l, u, init):
    dtype = jnp.result_type(*(jnp.asarray(a) for a in (P, q, A, l, u)))
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    P, q, A, l, u = (jnp.asarray(a, dtype) for a in (P, q, A, l, u))
    P = 0.5 * (P + P.T)
    l = jnp.where(l <= -_INF_BOUND, -jnp.inf, l)
    u = jnp.where(u >= _INF_BOUND, jnp.inf, u)
    return P, q, A, l, u, dtype


def _init_state(sc: _Scaled, settings: ADMMSettings, init: Optional[QPInit], dtype, tail=0) -> _State:
    n, m = sc.q.shape[0], sc.l.shape[0]
    if init is None:
        x0 = jnp.zeros((n,), dtype)
        z0 = jnp.zeros((m,), dtype)
        y0 = jnp.zeros((m,), dtype)
        rho = jnp.asarray(settings.rho, dtype)
    else:
        x0 = jnp.asarray(init.x, dtype) / sc.D
        z0 = jnp.clip(jnp.asarray(init.z, dtype) * sc.E, sc.l, sc.u)
        y0 = jnp.asarray(init.y, dtype) * sc.c / sc.E
        rho = jnp.asarray(settings.rho if init.rho is None else init.rho, dtype)
        rho = jnp.clip(rho, settings.rho_min, settings.rho_max)
    return _State(
        x=x0, z=z0, y=y0, rho=rho, it=jnp.zeros((), jnp.int32), status=jnp.asarray(RUNNING, jnp.int32),
        dy=jnp.zeros((m,), dtype), prim_res=jnp.asarray(jnp.inf, dtype), dual_res=jnp.asarray(jnp.inf, dtype),
        F=_zero_factor(n, dtype, tail, int(settings.tail_coupling_nnz), _keeps_K(settings), sc.tail_fanin),
        F_rho=jnp.asarray(-1.0, dtype),
        # the first segment with OSQP's steps (every factor 1), the later ones by activity
        rw=jnp.ones((m,), dtype) if settings.active_rho_scale != 1 else None,
        F_rw=jnp.ones((m,), dtype) if settings.active_rho_scale != 1 else None,
        act=jnp.zeros((m,), bool) if settings.active_rho_scale != 1 else None,
    )


def _convexity_ok(P, dtype):
    """() bool: P + εI admits a Cholesky factorisation (λ_min(P) > −ε).

    ``P`` (n, n) symmetric. Gershgorin's circle theorem decides first:
    λ_min(P) ≥ minᵢ (Pᵢᵢ − Σ_{j≠i} |Pᵢⱼ|), so a diagonally dominant ``P``
    with a non-negative diagonal (the planner's QPs: diagonal weights plus
    rate penalties) is convex without a factorisation. Only otherwise is
    ``P + εI`` factorised (a ``lax.cond``; under ``vmap`` with
    ``batching="vmap"`` a ``custom_vmap`` rule factorises the batch only
    when some problem of it fails the test). For a planner QP
    (n = 92) on the 2-core CPU the check alone went from 0.35 to 0.05 ms, a
    whole solve on one pinned core 0.1–0.17 ms faster (benchmarks/REPORT.md).
    """
    n = P.shape[0]
    if n == 0:
        return jnp.asarray(True)
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(P)))
    eps = (1e-9 if jnp.dtype(dtype) == jnp.float64 else 1e-5) * scale * n
    diag = jnp.diagonal(P)
    gershgorin = jnp.min(diag - (jnp.sum(jnp.abs(P), axis=1) - jnp.abs(diag))) >= -eps  # False on NaN

    def factorise(P, eps):
        return jnp.all(jnp.isfinite(_cholesky(P + eps * jnp.eye(n, dtype=dtype))))

    # under vmap a batched lax.cond runs both branches for the whole batch (a select): the rule below
    # factorises the batch only when some problem of it fails the Gershgorin test, so a batch of planner
    # QPs skips the n-step factorisation (the same flags either way)
    @jax.custom_batching.custom_vmap
    def check(gershgorin, P, eps):
        return lax.cond(gershgorin, lambda: jnp.asarray(True), lambda: factorise(P, eps))

    @check.def_vmap
    def _rule(axis_size, in_batched, gershgorin, P, eps):
        g_b, P_b, eps_b = in_batched
        gershgorin = gershgorin if g_b else jnp.broadcast_to(gershgorin, (axis_size,))
        batched = jax.vmap(factorise, in_axes=(0 if P_b else None, 0 if eps_b else None))
        out = lax.cond(jnp.all(gershgorin), lambda: jnp.ones((axis_size,), bool),
                       lambda: gershgorin | jnp.broadcast_to(batched(P, eps), (axis_size,)))
        return out, True

    # a flag, no gradient: custom_vmap functions are not differentiable, and an unrolled solve differentiates P
    return check(gershgorin, lax.stop_gradient(P), lax.stop_gradient(eps))


def _iterate(sc: _Scaled, l, u, state: _State, settings: ADMMSettings, sigma, tail=0) -> _State:
    """The ADMM segments until the problem is solved, certified or at ``max_iter`` (a ``while_loop``).

    Under ``jax.vmap`` a batched ``while_loop`` runs the segment for the whole
    batch until its slowest problem stops, and drops the finished problems'
    results. With ``settings.compaction`` (fractions f₁ > f₂ > …) the
    ``custom_vmap`` rule below runs the whole batch only while more than
    ``ceil(f₁ · B)`` of its B problems are running, then gathers the running
    ones into a batch of that size and goes on there (until at most
    ``ceil(f₂ · B)`` run, and so on), and scatters each problem's final state
    back. Each problem runs the same segments on the same data either way (the
    batched products may round differently at another batch size).

    Args:
        sc: the scaled problem. l, u: (m,) unscaled bounds. state: the start.
        settings, sigma, tail: static.

    Returns:
        The final :class:`_State`.
    """
    def running(s):
        return _is_running(s, settings)

    def body(sc, l, u, s):
        return _segment(sc, settings, sigma, l, u, s, early_exit=True, tail=tail)

    def loop(sc, l, u, s):
        return lax.while_loop(running, functools.partial(body, sc, l, u), s)

    if not settings.compaction:
        return loop(sc, l, u, state)

    # both functions set the products' precision themselves, as _refactor_if's do: the rule is traced when
    # an outer vmap batches the solve, which can be after solve_qp (and its precision scope) has returned
    @jax.custom_batching.custom_vmap
    def iterate(sc, l, u, s):
        with jax.default_matmul_precision("highest"):
            return loop(sc, l, u, s)

    @iterate.def_vmap
    def _rule(axis_size, in_batched, sc, l, u, s):
        with jax.default_matmul_precision("highest"):
            return _compacted(axis_size, in_batched, sc, l, u, s)

    def _compacted(axis_size, in_batched, sc, l, u, s):
        data_b, s_b = tuple(in_batched[:3]), in_batched[3]
        s = _broadcast_unbatched(s, s_b, axis_size)
        data = (sc, l, u)
        # the problems' unbatched data (shared by the batch) stays unbatched
        axes = jax.tree_util.tree_map(lambda b: 0 if b else None, data_b) + (0,)

        def run_until(data, s, cap):
            """The batched loop (the batching of ``lax.while_loop``) until at most ``cap`` problems run."""
            def go(s):
                r = jax.vmap(running)(s)
                return jnp.any(r) & (jnp.sum(r.astype(jnp.int32)) > cap)

            def step(s):
                return _select_rows(jax.vmap(running)(s), jax.vmap(body, in_axes=axes)(*data, s), s)

            return lax.while_loop(go, step, s)

        caps = sorted({min(axis_size, int(np.ceil(float(f) * axis_size))) for f in settings.compaction}, reverse=True)
        size, level_data, level_s, idx_stack = axis_size, data, s, []
        for cap in caps:
            if cap >= size:
                continue
            level_s = run_until(level_data, level_s, cap)
            # the (at most cap) running problems; the padding slots point past the batch, are not running
            # (their status set to MAX_ITER, so they run no segment) and are dropped by the scatter back
            idx = jnp.nonzero(jax.vmap(running)(level_s), size=cap, fill_value=size)[0]
            sub_s = _take_rows(level_s, jax.tree_util.tree_map(lambda _: True, level_s), idx)
            sub_s = sub_s._replace(status=jnp.where(idx < size, sub_s.status, MAX_ITER).astype(jnp.int32))
            sub_data = _take_rows(level_data, data_b, idx)
            idx_stack.append((idx, level_s))
            size, level_data, level_s = cap, sub_data, sub_s
        level_s = run_until(level_data, level_s, 0)
        for idx, outer in reversed(idx_stack):
            level_s = _put_rows(outer, idx, level_s)
        return level_s, jax.tree_util.tree_map(lambda _: True, level_s)

    return iterate(sc, l, u, state)


def _run(P, q, A, l, u, init, settings: ADMMSettings, unroll: bool, rho_row_scale=None, tail=0):
    """Scale, iterate, polish; returns unscaled (x, z, y), the state and masks (``tail``: static, the
    number of tail variables to eliminate, already resolved against the settings)."""
    dtype = q.dtype
    sigma = settings.sigma_for(dtype)
    sc = _scale(P, q, A, l, u, settings, rho_row_scale, tail)
    state = _init_state(sc, settings, init, dtype, tail)
    convex = _convexity_ok(P, dtype)

    if unroll:
        def seg(s, _):
            return _segment(sc, settings, sigma, l, u, s, early_exit=False, tail=tail), None

        state, _ = lax.scan(seg, state, None, length=settings.num_segments)
        # final classification without early exit
        prim, dual, converged, _ = _residuals(sc, settings, state.x, state.z, state.y)
        status = jnp.where(state.status == NON_CONVEX, NON_CONVEX, jnp.where(converged, SOLVED, MAX_ITER))
        state = state._replace(status=status.astype(jnp.int32))
    else:
        state = _iterate(sc, l, u, state, settings, sigma, tail)
        state = state._replace(status=jnp.where(state.status == RUNNING, MAX_ITER, state.status).astype(jnp.int32))

    status = jnp.where(convex, state.status, NON_CONVEX).astype(jnp.int32)
    x, z, y = _unscale(sc, state.x, state.z, state.y)
    prim, dual = state.prim_res, state.dual_res

    # polishing (in the scaled problem), accepted only if it is no worse
    lower_s, upper_s = active_set(state.z, state.y, sc.l, sc.u)
    polished = jnp.asarray(False)
    if settings.polish and not unroll:
        delta = settings.polish_delta_for(dtype)
        xp, zp, yp, lower_s, upper_s = _polish(
            sc.P, sc.q, sc.A, sc.l, sc.u, state.x, state.z, state.y, delta, settings.polish_refine_iter,
            "cholesky",  # the regularised active-set KKT matrix is too badly conditioned for an explicit inverse in float32
        )
        pp, dp, _, _ = _residuals(sc, settings, xp, zp, yp)
        # sign check: multipliers must lie in the normal cone of [l, u] at z
        tol = settings.eps_abs + settings.eps_rel * jnp.max(jnp.abs(yp), initial=0.0)
        yp_u = sc.E * yp / sc.c
        sign_ok = jnp.all(jnp.where(upper_s & ~lower_s & (sc.l != sc.u), yp_u >= -tol, True)) & jnp.all(
            jnp.where(lower_s & (sc.l != sc.u), yp_u <= tol, True)
        )
        small = 10 * jnp.finfo(dtype).eps
        accept = (
            (status == SOLVED)
            & sign_ok
            & jnp.all(jnp.isfinite(xp))
            & ((pp <= prim) | (pp <= small))
            & ((dp <= dual) | (dp <= small))
        )
        xpu, zpu, ypu = _unscale(sc, xp, zp, yp)
        x = jnp.where(accept, xpu, x)
        z = jnp.where(accept, zpu, z)
        y = jnp.where(accept, ypu, y)
        prim = jnp.where(accept, pp, prim)
        dual = jnp.where(accept, dp, dual)
        polished = accept
        # active set of the returned solution
        lower_s = jnp.where(accept, lower_s, active_set(state.z, state.y, sc.l, sc.u)[0])
        upper_s = jnp.where(accept, upper_s, active_set(state.z, state.y, sc.l, sc.u)[1])
    return x, z, y, status, state, prim, dual, polished, lower_s, upper_s


def _run_batchable(settings: ADMMSettings, tail=0):
    """``_run(P, q, A, l, u, init)`` (not unrolled) with the batching rule of ``settings.batching``."""

    def run(P, q, A, l, u, init, rho_row_scale):
        # full float32 products here too: sequential_vmap traces run again when an outer vmap batches
        # the solve, possibly after solve_qp's precision scope has closed
        with jax.default_matmul_precision("highest"):
            return _run(P, q, A, l, u, init, settings, False, rho_row_scale, tail)

    if settings.batching_for_backend() == "sequential":
        return jax.custom_batching.sequential_vmap(run)
    return run


@jax.custom_vjp
def _attach(x, y, P, q, A, l, u, lower, upper, delta):
    """Identity on (x, y) whose VJP is the implicit KKT gradient (see module doc)."""
    return x, y


def _attach_fwd(x, y, P, q, A, l, u, lower, upper, delta):
    return (x, y), (x, y, P, A, l, u, lower, upper, delta)


def _attach_bwd(res, cts):
    x, y, P, A, l, u, lower, upper, delta = res
    xb, yb = cts
    mask = jnp.maximum(lower, upper)
    # J_s w = [x̄; ȳ] with J_s = [[P, Aᵀ D], [D A, −(I − D)]] (symmetric)
    with jax.default_matmul_precision("highest"):
        wx, wy = _kkt_solve(P, A, mask, xb, yb, delta, 3)
    wy = mask * wy
    Pb = -0.5 * (jnp.outer(wx, x) + jnp.outer(x, wx))
    qb = -wx
    Ab = -(jnp.outer(y, wx) + jnp.outer(wy, x))
    bb = wy  # ∂F2/∂b = −D  ⇒  b̄ = D w_y
    ub = upper * bb
    lb = (1.0 - upper) * lower * bb
    zeros = lambda a: jnp.zeros_like(a)
    return (zeros(x), zeros(y), Pb, qb, Ab, lb, ub, zeros(lower), zeros(upper), zeros(delta))


_attach.defvjp(_attach_fwd, _attach_bwd)


def solve_qp(
    P, q, A, l, u, settings: Optional[ADMMSettings] = None, init: Optional[QPInit] = None, rho_row_scale=None,
    num_tail: int = 0,
) -> QPSolution:
    """Solve ``min ½ xᵀPx + qᵀx  s.t.  l ≤ Ax ≤ u`` by ADMM (OSQP Algorithm 1).

    Written for one QP: batch with ``jax.vmap`` (``settings`` closed over).
    The dtype of the computation follows the inputs (float32 or float64).

    Args:
        P: (n, n) symmetric PSD cost matrix (symmetrised as (P + Pᵀ)/2).
        q: (n,) linear cost.
        A: (m, n) constraint matrix (m may be 0).
        l: (m,) lower bounds (``-inf`` allowed).
        u: (m,) upper bounds (``+inf`` allowed), ``l ≤ u``.
        settings: :class:`ADMMSettings` (default settings if ``None``).
        init: optional :class:`QPInit` warm start ``(x (n,), z (m,), y (m,))``.
        rho_row_scale: optional (m,) positive factors on the step of each
            row: row i iterates with ``ρ_i = ρ · w_i · rho_row_scale_i``
            (``w_i``: 1, ``rho_eq_scale`` on equality rows; free rows keep
            their tiny weight); the adaptive ρ still scales all rows
            together. It changes the iterates, not the solution: give a
            larger step to rows whose multipliers are large relative to
            their (scaled) constraint values, e.g. the rows behind an
            expensive ℓ1 slack (the planner's occlusion rows, see
            :mod:`croa_jax.planner`). ``None``: all factors 1.
        num_tail: static ``t`` (0 ≤ t < n): the last t variables form a
            *diagonal tail*: ``P``'s (t, t) tail block is diagonal and no row
            of ``A`` holds two of them (slack variables typically). A fact
            about the problem, used only with
            ``settings.tail_elimination`` (see :class:`ADMMSettings`); checked
            for a concrete QP, the caller's guarantee for a traced one.

    Returns:
        :class:`QPSolution` with x (n,), y (m,), z (m,), status (), iterations
        (), primal_residual (), dual_residual (), objective (), rho (),
        polished (), certificate (m,).

    Raises:
        ValueError: eagerly (concrete inputs only) on mismatched shapes,
            non-square P, NaN/inf in P, q, A, NaN in l, u, l > u, non-PSD P,
            a ``rho_row_scale`` of the wrong shape or not finite and positive,
            or a ``num_tail`` out of range or (with ``tail_elimination``)
            contradicted by the data.
    """
    settings = ADMMSettings() if settings is None else settings
    if not isinstance(settings, ADMMSettings):
        raise ValueError(f"settings must be an ADMMSettings, got {type(settings).__name__}")
    settings = settings.for_backend()
    validate_qp(P, q, A, l, u)
    _validate_sparsity(A, settings)
    tail = _validate_tail(P, A, settings, num_tail)
    P, q, A, l, u, dtype = _prepare(P, q, A, l, u, init)
    m = l.shape[0]
    if rho_row_scale is None:
        rho_row_scale = jnp.ones((m,), dtype)
    else:
        _validate_rho_row_scale(rho_row_scale, (m,))
        rho_row_scale = jnp.asarray(rho_row_scale, dtype)
    if init is not None and not _is_traced(init.x, init.z, init.y):
        n, m = q.shape[0], l.shape[0]
        if np.shape(init.x) != (n,) or np.shape(init.z) != (m,) or np.shape(init.y) != (m,):
            raise ValueError(
                f"init shapes must be x ({n},), z ({m},), y ({m},), got "
                f"{np.shape(init.x)}, {np.shape(init.z)}, {np.shape(init.y)}"
            )
    # full float32 products: GPUs otherwise run float32 matmuls in TF32 (10-bit mantissa), too coarse for
    # the ADMM fixed point (no effect on CPU)
    with jax.default_matmul_precision("highest"):
        unroll = settings.differentiation == "unroll"
        if unroll:
            x, z, y, status, state, prim, dual, polished, lower, upper = _run(
                P, q, A, l, u, init, settings, True, jax.lax.stop_gradient(rho_row_scale), tail
            )
        else:
            sg = jax.lax.stop_gradient
            x, z, y, status, state, prim, dual, polished, lower, upper = _run_batchable(settings, tail)(
                sg(P), sg(q), sg(A), sg(l), sg(u), None if init is None else jax.tree_util.tree_map(sg, init),
                sg(rho_row_scale),
            )
            delta = jnp.asarray(settings.polish_delta_for(dtype), dtype)
            x, y = _attach(x, y, P, q, A, l, u, lower.astype(dtype), upper.astype(dtype), delta)
            Ax = A @ x
            z = z + (Ax - jax.lax.stop_gradient(Ax))
        objective = 0.5 * x @ (P @ x) + q @ x
    return QPSolution(
        x=x,
        y=y,
        z=z,
        status=status,
        iterations=state.it,
        primal_residual=prim,
        dual_residual=dual,
        objective=objective,
        rho=state.rho,
        polished=polished,
        certificate=state.dy,
    )


def solve_qp_batch(
    P, q, A, l, u, settings: Optional[ADMMSettings] = None, init: Optional[QPInit] = None, strategy: str = "auto",
    rho_row_scale=None, devices=None, num_tail: int = 0,
) -> QPSolution:
    """Solve a batch of same-shaped QPs (leading axis B on every argument).

    Args:
        P: (B, n, n), q: (B, n), A: (B, m, n), l: (B, m), u: (B, m).
        settings: shared :class:`ADMMSettings`.
        init: optional :class:`QPInit` with leading B.
        strategy: ``"vmap"`` (one batched loop: every QP runs as many
            iterations as the slowest; best on GPU), ``"map"`` (``lax.map``,
            one QP after the other inside one compiled call; best on XLA:CPU,
            where batched small linear algebra is poorly lowered), or
            ``"auto"`` (``"map"`` on CPU, ``"vmap"`` otherwise).
        rho_row_scale: optional (B, m) per-row step factors (see :func:`solve_qp`).
        num_tail: static size of the diagonal tail (see :func:`solve_qp`).
        devices: optional sequence of devices to split the batch over (a
            ``shard_map`` on a 1-D mesh; the batch is padded to a multiple of
            the device count by repeating its last QP, and the padding is
            dropped from the result). Each device solves its share with
            ``strategy``. On a CPU started with
            ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` this runs
            the shares on N threads (the 2-core CPU: 1.9–2.2× the QPs/s of
            one device on real CROA QPs; N above the core count pays too, as one
            device leaves the cores partly idle: 4 per core gave 1.4× the QPs/s of
            one per core, benchmarks/report_notes.md, session 35); with several GPUs,
            one share per GPU. ``None`` or one device: no sharding.

    Returns:
        :class:`QPSolution` with leading B. Differentiable like
        :func:`solve_qp`.
    """
    if strategy == "auto":
        strategy = "map" if jax.default_backend() == "cpu" else "vmap"
    if strategy not in ("vmap", "map"):
        raise ValueError(f"strategy must be 'auto', 'vmap' or 'map', got {strategy!r}")
    validate_qp(P, q, A, l, u)
    if rho_row_scale is not None:
        _validate_rho_row_scale(rho_row_scale, np.shape(l))
    _validate_tail(P, A, (ADMMSettings() if settings is None else settings).for_backend(), num_tail)

    def one(args):
        Pi, qi, Ai, li, ui, ii, si = args
        return solve_qp(Pi, qi, Ai, li, ui, settings=settings, init=ii, rho_row_scale=si, num_tail=num_tail)

    def local(args):
        if strategy == "vmap":
            return jax.vmap(one)(args)
        return lax.map(one, args)

    args = (P, q, A, l, u, init, rho_row_scale)
    devices = None if devices is None else list(devices)
    if not devices or len(devices) == 1:
        return local(args)
    from croa_jax import sharding

    B, k = int(np.shape(q)[0]), len(devices)
    padded = sharding.pad_batch(args, -(-B // k) * k)
    return jax.tree_util.tree_map(lambda a: a[:B], sharding.split_batch(local, devices)(padded))
