"""Gradient-based tuning of ρ and d0 through the closed-loop CROA planner (SPEC §10, issue 8).

Notation: ``ρ`` is the weight of ``C_tar`` (paper eq. 1; the MPC divides its
objective by ρ, see :mod:`croa_jax.mpc`), ``d0`` the safety distance (paper
eq. 2), ``B`` scenarios, ``T`` simulation ticks of ``sim_dt`` (the planner
replans every ``Δt / sim_dt`` ticks, :mod:`croa_jax.rollout`), ``K``
obstacles, ``N`` points on the true target's footprint boundary.

Objective (:func:`closed_loop_objective`, one value for a batch of
scenarios; every term is a mean over the B runs of a per-run value computed
from the closed-loop ego poses ``s_t`` of :func:`croa_jax.rollout.simulate_one`)::

    J(ρ, d0) = w_occ · J_occ + w_prog · J_prog + w_clear · J_clear

* ``J_occ`` — smooth occlusion of the *true* target, the quantity CROA exists
  to lower: the mean over active ticks and over the N boundary points ``z_j``
  of the true target box of the sigmoid-relaxed disc test
  (:func:`croa_jax.sampling.occluded_disc_smooth`, temperature
  ``temperature`` metres) with, for every point, the per-pair shadow discs of
  :func:`croa_jax.ccp.shadow_discs` (their cone from ``z_j`` is exactly the
  box's angular shadow, so as T → 0 this is the exact box test that the
  evaluation counts, for ego positions beyond the obstacle). The exact test
  itself is piecewise constant (zero gradient); its relaxation is not.
* ``J_prog`` — a smooth time-to-target proxy. Time to target is an integer
  number of ticks (no gradient) and a short rollout rarely reaches the
  target, so we use the mean over all T ticks of the remaining distance
  ``[‖p_t − c_tgt‖ − reach_distance]^+ / [‖p_0 − c_tgt‖ − reach_distance]^+``
  (0 after arrival). At constant speed this is an affine function of the
  arrival time; without it the occlusion term alone would reward braking or
  crawling behind the gap (a standing ego that sees nothing better is never
  penalised), which is what ρ → 0 does.
* ``J_clear`` — a clearance barrier that keeps d0 meaningful: the mean over
  active ticks of ``Σ_k τ · softplus((m − c_tk)/τ)`` with ``c_tk`` the true
  box–box clearance (:func:`croa_jax.mpc.box_clearance`) of the ego to
  obstacle k and to the target, ``m = safety_margin`` and softness ``τ``.
  Smaller d0 lets the planner pass closer to obstacles, which shortens the
  path and opens views, so ``J_occ + J_prog`` alone would drive d0 to its
  lower bound. The barrier (≈ 0 for ``c ≫ m``, ≈ ``m − c`` metres inside
  the margin) prices real proximity, so the tuned d0 ends where the gain of
  a tighter plan balances the margin's cost; d0 itself stays ≥ ``d0_min``.

Parameterisation (:func:`constrain`): ``ρ = exp(log ρ)`` (positive,
scale-free steps: ρ spans decades) and ``d0 = d0_min + softplus(d̃0)``
(bounded below). Adam (optax) steps on ``(log ρ, d̃0)``.

Common random numbers: the planner's target samples come from a PRNG key
fixed by ``TuningConfig.sample_seed`` (:func:`closed_loop_objective`), or
passed explicitly to :func:`objective_terms`; so J is a deterministic
function of (ρ, d0) — required for finite-difference checks and for a
full-batch optimiser with early stopping.

How the gradient gets through (reverse mode, ``jax.grad``):

* The closed loop is the ``lax.scan`` of :func:`croa_jax.rollout.simulate_one`
  (plan steps × ``lax.scan`` of ticks); each planner step is wrapped in
  ``jax.checkpoint`` (``TuningConfig.remat``) so the backward pass stores
  only the step inputs and recomputes the step (memory O(steps) instead of
  O(steps × QP data)).
* Inside a step, the CROA planner's penalty-alternating iterations are a
  ``lax.scan`` (differentiated as such). The collision half-spaces depend on
  the nominal trajectory through the box-distance duals λ; the planner's
  default treats λ as constants (``stop_gradient``, the paper's fixed λ̂),
  which is *not* the derivative of what the planner computes (measured: the
  adjoint of the heading sensitivity was off by ~400× against finite
  differences). The tuning planner therefore uses
  ``CollisionSettings(method="exact", dual_gradient=True)``: the same duals
  from the closed-form closest points, differentiated.
* Each MPC QP is solved by :func:`croa_jax.admm_qp.solve_qp` with
  ``differentiation="implicit"``: the ADMM loop (a ``lax.while_loop``,
  which has no reverse mode) runs on stop-gradient data and the solution is
  attached to the QP data by a ``jax.custom_vjp`` that solves the KKT system
  on the active set read from the multipliers. We use implicit
  differentiation rather than unrolling because (i) the MPC's ADMM runs with
  early exit and adaptive ρ, which unrolling cannot follow (it needs a fixed
  ``max_iter``), (ii) unrolling needs ≥ 400 iterations for accurate
  gradients (issue 3's measurements), i.e. storing ~400 iterates of a
  92-variable, ~400-row QP per solve × 3 iterations × steps × scenarios,
  against one small KKT solve per QP, and (iii) the implicit gradient is the
  derivative of the *exact* QP solution, whatever the warm start and
  iteration count were. The gradient is a generalised (one-sided) one where
  the active set is degenerate (admm_qp's docstring).
* Accuracy: the implicit VJP is the derivative of the *exact* QP solutions.
  It is the derivative of the computed closed loop where every QP converged
  (and was polished): with :func:`tiny_config` the adjoint matched central
  finite differences to ~1e-8 relative at such points, and missed only where
  some QP hit ``max_iter`` (a truncated ADMM iterate is a different function
  of the data). With the planner's default tolerances (eps 1e-3, no
  polishing, float32), used by the default :class:`TuningConfig` for speed,
  the gradient is that of the exact-solution closed loop evaluated along the
  inexact one: a good descent direction, not an FD-exact derivative.
* Warm starts (previous multipliers, ADMM step size) enter only the ADMM
  iterations, which are stop-gradient: the QP solution does not depend on
  them, so this is exact, not an approximation.

Non-differentiable pieces, and why they do not produce NaN:

* argmin choices — the planner's expansion-point candidate (``argmin`` of
  candidate costs), the target's nearest lane, ``max`` over obstacles of the
  CCP slacks — are integer selections: the gradient flows through the
  selected value only (piecewise derivative), integer indices carry none.
* The safety fallback (emergency stop when the planned first step violates
  d0) and the QP-failure fallback are ``jnp.where`` selections between two
  finite values; the boolean condition has no gradient. Termination
  (target reached) freezes the state with ``jnp.where`` as well.
* Control clipping (bounds, rate limits) has zero gradient where active.
* The objective's own pieces are NaN-safe: target points and their shadow
  discs depend on the scenario only (``stop_gradient``), distances use
  ``sqrt(d·d + ε)``, the barrier uses ``softplus``.
* The evaluation metrics (exact occlusion, collisions) are reported, not
  differentiated.

Everything that varies between gradient steps (ρ, d0) is traced, so one
compiled ``value_and_grad`` serves the whole optimisation
(:func:`make_value_and_grad`), and one compiled held-out rollout
(:func:`make_heldout_function`) serves the evaluation at every (ρ, d0).

Robust batch gradient (:func:`robust_mean_gradient`). The value-and-grad
returns every run's own gradient (the parameters are broadcast to one copy
per run, so one backward pass gives all B). The implicit QP gradient is exact
where the active set read from the multipliers is right and non-degenerate;
with the planner's inexact float32 QPs a few runs per batch return spikes
(measured on 8 multilane runs: at ρ = 6e-4 one run gave d/dlog ρ = 2.5e4
while the other seven were < 5 in magnitude; at ρ = 2e-4 most runs gave
1e4–1e6; at 2e-5 NaN), which dominate the mean and, through Adam's second
moment, freeze the optimiser. The step uses the mean of the per-run
gradients after dropping non-finite ones and clipping each to
``± min(gradient_clip · median |g_b|, gradient_cap)``.

Landscape (why a start "ρ 100× too large" is hard, measured with
``examples/tune_from_poor_start.py --scan``; that script's docstring has the
numbers). For ρ ≳ 0.02 the plan hardly reacts to the view term (C_occ weighs
1/ρ in the MPC): J changes by 0.3 % between ρ = 0.02 and 0.2 and the batch
gradient there is ~5e-4 per unit log ρ. The smooth occlusion's temperature
is not what makes it flat (the closed-loop trajectories themselves barely
move; on an earlier layout the exact occlusion of 8 runs was identical for
every ρ in [0.02, 2]). Adam's steps do not shrink with the gradient's
magnitude (≈ lr per step in log ρ while the sign holds), so with the robust
batch gradient the loss stays flat for ~12 iterations while ρ falls 10×,
then drops; early stopping must outlast that (``patience`` 20; 6 and 12
stopped on the plateau) and the iteration budget must cover ~6 units of
log ρ at lr 0.3.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax import types
from croa_jax import ccp, rollout, sampling
from croa_jax.types import Scenario


def _differentiable_collision():
    from croa_jax.collision import CollisionSettings

    return CollisionSettings(method="exact", dual_gradient=True)


def _default_planner():
    """The planner's defaults, with gradients through the collision duals (see module docstring)."""
    from croa_jax.planner import PlannerConfig

    return PlannerConfig(collision=_differentiable_collision())


def _is_traced(x) -> bool:
    return types.is_traced(x)


def _validate_scenarios(scenarios: Scenario, vehicle) -> None:
    """``planner.validate_scenario`` on a concrete batch, also when called while tracing a ``jax.jit``.

    Under ``jit`` a scenario closed over as a constant is concrete, but every
    ``jnp`` operation on it is staged out (omnistaging), so the planner's
    NumPy checks would meet tracers (``TracerArrayConversionError``).
    ``jax.ensure_compile_time_eval`` evaluates those operations eagerly on the
    concrete values instead. Traced scenarios are skipped (as in the planner).
    """
    if _is_traced(scenarios):
        return
    from croa_jax.planner import validate_scenario

    with jax.ensure_compile_time_eval():
        validate_scenario(scenarios, vehicle)


def _finite_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """Settings of the tuning objective and optimiser (static, hashable, validated).

    Attributes:
        scenario: registered scenario name used by :func:`tune` to draw scenarios.
        planner: the CROA ``planner.PlannerConfig`` (its ``rho``/``d0`` are
            ignored: they are the traced arguments). Default: the planner's
            defaults with differentiated collision duals (module docstring).
        time_limit: rollout length in seconds (short: gradients through long
            closed loops get expensive and, with many kinks, noisy).
        sim_dt: simulation tick (s); ``planner.dt`` must be a multiple.
        reach_distance: the run ends (and J_prog hits 0) within this distance
            (m) of the target centre.
        occlusion_weight, progress_weight, clearance_weight: ``w_occ``,
            ``w_prog``, ``w_clear`` of the module docstring.
        safety_margin: ``m`` (m) of the clearance barrier.
        barrier_softness: ``τ`` (m) of the barrier's softplus.
        temperature: sigmoid temperature T (m) of the smooth occlusion.
        num_target_points: N points on the true target's boundary.
        d0_min: lower bound of d0 in the parameterisation (m).
        remat: ``jax.checkpoint`` every planner step (memory vs recompute).
        sample_seed: seed of the fixed planner key of :func:`closed_loop_objective`.
        learning_rate: Adam step on (log ρ, d̃0).
        iterations: maximum optimiser iterations.
        patience: early stopping: stop after this many iterations without a
            relative improvement of ``min_improvement`` of the best loss. It
            must outlast a plateau: from ρ = 0.2 on multilane the loss stayed
            within 0.1 % of the start for 12 iterations before it fell with
            one training seed (a patience of 6 stopped there) and for more
            than 12 with another (a patience of 12 stopped there).
        min_improvement: relative improvement that resets the patience.
        gradient_clip: robust batch gradient (:func:`robust_mean_gradient`):
            each run's own gradient is clipped to ± ``gradient_clip`` × the
            median over runs of its magnitude before averaging, and
            non-finite per-run gradients are dropped; 0 uses the plain mean.
        d0_step_scale: Adam's step on d̃0 is this fraction of its step on
            log ρ. Measured: with equal steps, a run from ρ = 0.2 moved d0
            from 1.0 to 2.3 m within 8 iterations on a consistently wrong-signed
            d0 gradient (the loss rose 11 %) before ρ had left the plateau.
        gradient_cap: absolute bound on each run's gradient per parameter
            (per unit of log ρ or d̃0; 0: none). A run's objective lies in
            about [0, 3], so a slope beyond ~10 per unit is a kink's local
            derivative, not the trend a step of ~0.2 in log ρ would follow.
        shard_batch: split the batch of runs over ``jax.devices()`` (a
            ``shard_map``; per-run keys are drawn for the whole batch first,
            so every run gets the key and inputs it gets unsplit) — over the
            largest number of devices that divides the batch size. On a CPU
            with several XLA:CPU devices (``croa-jax tune`` makes one per
            core, ``--host-devices``) the shares run on threads of their own
            (the README tuning example: 3 min 26 s → 2 min 17 s on 2 cores).
            Each device compiles the programme for its smaller share, which
            can round differently; the closed loop and the optimiser's path
            then drift (the example ended at another ρ), so results repeat
            for a fixed device count, not across device counts.
    """

    scenario: str = "multilane"
    planner: Any = dataclasses.field(default_factory=_default_planner)
    time_limit: float = 6.0
    sim_dt: float = 0.1
    reach_distance: float = 10.0
    occlusion_weight: float = 1.0
    progress_weight: float = 1.0
    clearance_weight: float = 5.0
    safety_margin: float = 0.5
    barrier_softness: float = 0.1
    temperature: float = 0.5
    num_target_points: int = 16
    d0_min: float = 0.25
    remat: bool = True
    sample_seed: int = 0
    learning_rate: float = 0.3
    iterations: int = 50
    patience: int = 20
    min_improvement: float = 1e-3
    gradient_clip: float = 3.0
    gradient_cap: float = 10.0
    d0_step_scale: float = 0.3
    shard_batch: bool = True

    def __post_init__(self):
        from croa_jax import scenarios
        from croa_jax.planner import PlannerConfig

        scenarios.get_scenario(self.scenario)  # raises ValueError for an unknown name
        if not isinstance(self.planner, PlannerConfig):
            raise ValueError(f"planner must be a PlannerConfig, got {type(self.planner).__name__}")
        for name in ("time_limit", "sim_dt", "reach_distance", "barrier_softness", "temperature", "learning_rate"):
            v = getattr(self, name)
            if not (_finite_number(v) and v > 0):
                raise ValueError(f"{name} must be a finite positive number, got {v!r}")
        for name in ("occlusion_weight", "progress_weight", "clearance_weight", "safety_margin", "d0_min",
                     "min_improvement", "gradient_clip", "gradient_cap", "d0_step_scale"):
            v = getattr(self, name)
            if not (_finite_number(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {v!r}")
        if self.occlusion_weight + self.progress_weight + self.clearance_weight <= 0:
            raise ValueError("at least one objective weight must be positive")
        for name in ("num_target_points", "iterations", "patience"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.num_target_points < 4:
            raise ValueError(f"num_target_points must be ≥ 4, got {self.num_target_points}")
        if isinstance(self.sample_seed, bool) or not isinstance(self.sample_seed, (int, np.integer)):
            raise ValueError(f"sample_seed must be an integer, got {self.sample_seed!r}")
        n_sub = self.planner.dt / self.sim_dt
        if abs(n_sub - round(n_sub)) > 1e-9 or round(n_sub) < 1:
            raise ValueError(f"planner.dt ({self.planner.dt}) must be a multiple of sim_dt ({self.sim_dt})")
        if self.time_limit < self.planner.dt:
            raise ValueError(f"time_limit ({self.time_limit} s) must cover at least one planner step ({self.planner.dt} s)")

    @property
    def sim(self) -> rollout.SimConfig:
        """The :class:`croa_jax.rollout.SimConfig` of the tuning rollout."""
        return rollout.SimConfig(sim_dt=self.sim_dt, time_limit=self.time_limit, reach_distance=self.reach_distance)

    def to_dict(self) -> dict:
        """JSON-friendly description (nested dataclasses as dicts)."""
        return types.to_jsonable(self)


def tiny_config(**overrides) -> TuningConfig:
    """A CI-sized :class:`TuningConfig`: one obstacle, H = 4, M = 4, 4 plan steps, tight float64-ready QPs.

    Used by the tests (gradient vs finite differences). The QPs converge
    (eps 1e-7, generous max_iter) and are polished, so that the forward
    objective is the exact, piecewise smooth function of (ρ, d0) whose
    derivative the implicit VJP computes, and a central finite difference is
    itself a trustworthy reference. (With the planner's default tolerances,
    eps 1e-3 and no polishing, the adjoint is the derivative of the exact QP
    solutions, an approximation of the derivative of the inexact forward
    pass — good enough for a descent direction, not for a 5 % FD check.)
    """
    from croa_jax import admm_qp
    from croa_jax.planner import PlannerConfig

    # eps 1e-7 converges well within max_iter (measured: at 1e-9 some QPs hit max_iter, and a truncated
    # ADMM iterate is not the exact solution whose derivative the implicit VJP returns); polishing then
    # makes the returned x the exact KKT solution on its active set.
    admm = admm_qp.ADMMSettings(eps_abs=1e-7, eps_rel=1e-7, max_iter=10000, check_every=25, polish=True)
    planner = PlannerConfig(horizon=4, num_samples=4, occlusion_steps=(2, 4), outer_iterations=2, admm=admm,
                            candidates=False, collision=_differentiable_collision())
    kw = dict(scenario="one_obstacle", planner=planner, time_limit=1.2, num_target_points=8, remat=False)
    kw.update(overrides)
    return TuningConfig(**kw)


# ----------------------------------------------------------------------------- parameters


def validate_parameters(rho, d0) -> None:
    """Raise ``ValueError`` for a concrete ρ ≤ 0 or d0 < 0 (or non-finite); traced values are skipped."""
    if not _is_traced(rho):
        r = np.asarray(rho, dtype=float)
        if not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"rho must be a finite number > 0, got {rho!r}")
    if not _is_traced(d0):
        d = np.asarray(d0, dtype=float)
        if not np.all(np.isfinite(d)) or np.any(d < 0):
            raise ValueError(f"d0 must be a finite number ≥ 0 (metres), got {d0!r}")


def _inverse_softplus(y: float) -> float:
    return float(y + math.log(-math.expm1(-y)))


def unconstrain(rho: float, d0: float, config: TuningConfig) -> dict:
    """Optimiser parameters ``{"log_rho", "d0_raw"}`` for a start (ρ, d0).

    d0 is mapped through ``d0 = d0_min + softplus(d0_raw)``; a start at or
    below ``d0_min`` is lifted to ``d0_min + 0.01`` m (the bound is strict).
    """
    validate_parameters(rho, d0)
    excess = max(float(d0) - config.d0_min, 1e-2)
    # strongly typed (not weak) default-float arrays: the same jit signature as tune()'s parameters
    dtype = jnp.result_type(float)
    return {"log_rho": jnp.asarray(math.log(float(rho)), dtype), "d0_raw": jnp.asarray(_inverse_softplus(excess), dtype)}


def constrain(params: dict, config: TuningConfig) -> tuple[jax.Array, jax.Array]:
    """(ρ, d0) = (exp(log_rho), d0_min + softplus(d0_raw)); both () arrays."""
    return jnp.exp(params["log_rho"]), config.d0_min + jax.nn.softplus(params["d0_raw"])


# ----------------------------------------------------------------------------- objective


def target_shadows(scenario: Scenario, num_points: int):
    """Target boundary points and their per-pair shadow discs (no gradient: scenario data only).

    Args:
        scenario: one scenario (no batch dimension).
        num_points: N.

    Returns:
        points: (N, 2); centers: (N, K, 2); radii: (N, K).
    """
    pts = rollout.target_points(scenario.target, num_points)
    centers, radii = ccp.shadow_discs(pts, scenario.obstacles)
    sg = jax.lax.stop_gradient
    return sg(pts), sg(centers), sg(radii)


def smooth_target_occlusion(p: jax.Array, points: jax.Array, centers: jax.Array, radii: jax.Array, temperature) -> jax.Array:
    """() mean sigmoid-relaxed occlusion of the target points seen from ``p`` (J_occ of one tick).

    Args:
        p: (2,) ego (lidar) position.
        points: (N, 2) target points; centers: (N, K, 2) and radii: (N, K)
            their shadow discs (:func:`target_shadows`).
        temperature: () T > 0 (m).
    """
    occ = jax.vmap(lambda z, c, r: sampling.occluded_disc_smooth(p, z, c, r, temperature))(points, centers, radii)
    return jnp.mean(occ)


def _planner(config: TuningConfig):
    from croa_jax.planner import Planner, get_planner

    base = get_planner("croa")
    if not config.remat:
        return base
    return Planner(base.name, base.init, jax.checkpoint(base.step))


def simulate_run(key: jax.Array, rho, d0, scenario: Scenario, config: TuningConfig, time_limit=None):
    """Closed-loop :class:`~croa_jax.rollout.Records` of ONE run with traced ρ and d0 (oracle perception).

    Args:
        key: PRNG key of the planner's target samples.
        rho, d0: () traced ρ > 0 and d0 ≥ 0.
        scenario: one scenario (no batch dimension).
        config: static :class:`TuningConfig`.
        time_limit: static run length (s); default ``config.time_limit``.

    Returns:
        Records with ``T = ceil(time_limit / Δt) · Δt / sim_dt`` ticks. The
        first ticks of a longer run equal those of a shorter one (same key),
        which lets one held-out rollout serve both the objective and the
        evaluation metrics (:func:`heldout_evaluation`).
    """
    sim = config.sim if time_limit is None else dataclasses.replace(config.sim, time_limit=float(time_limit))
    records, _ = rollout.simulate_one(_planner(config), scenario, config.planner, key, rho, d0, sim=sim)
    return records


def terms_from_records(records, scenario: Scenario, config: TuningConfig, num_ticks=None) -> dict:
    """Objective terms of ONE run from its records (first ``num_ticks`` ticks; default all).

    Args:
        records: :class:`~croa_jax.rollout.Records` of one run (leading T).
        scenario: the run's scenario (no batch dimension).
        config: static :class:`TuningConfig`.
        num_ticks: static number of leading ticks the objective covers.

    Returns:
        dict of () values, keys as :func:`run_terms`.
    """
    if num_ticks is not None:
        records = jax.tree_util.tree_map(lambda a: a[:num_ticks] if jnp.ndim(a) >= 1 else a, records)
    dtype = records.pose.dtype
    active = jax.lax.stop_gradient(records.active).astype(dtype)  # (T,)
    n_active = jnp.maximum(jnp.sum(active), 1.0)
    xy = records.pose[:, :2]  # (T, 2)

    # J_occ: smooth occlusion of the true target
    pts, centers, radii = target_shadows(scenario, config.num_target_points)
    occ_t = jax.vmap(lambda p: smooth_target_occlusion(p, pts, centers, radii, config.temperature))(xy)
    j_occ = jnp.sum(active * occ_t) / n_active

    # J_prog: remaining distance to the target, normalised, over all ticks
    c_tgt = jax.lax.stop_gradient(scenario.target.center[:2])
    d = xy - c_tgt[None]
    dist = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-9)
    d_start = jnp.sqrt(jnp.sum((jax.lax.stop_gradient(scenario.ego[:2]) - c_tgt) ** 2) + 1e-9)
    denom = jnp.maximum(d_start - config.reach_distance, 1.0)
    j_prog = jnp.mean(jax.nn.relu(dist - config.reach_distance)) / denom

    # J_clear: softplus barrier on the true clearance to every box
    tau = config.barrier_softness
    clear = records.clearance  # (T, K + 1)
    barrier = jnp.sum(tau * jax.nn.softplus((config.safety_margin - clear) / tau), axis=-1)
    j_clear = jnp.sum(active * barrier) / n_active

    objective = config.occlusion_weight * j_occ + config.progress_weight * j_prog + config.clearance_weight * j_clear
    min_clear = jnp.min(jnp.where(records.active[:, None], clear, jnp.inf))
    return {
        "objective": objective,
        "occlusion": j_occ,
        "progress": j_prog,
        "clearance": j_clear,
        "exact_occlusion": jnp.sum(active * records.occluded.astype(dtype)) / n_active,
        "min_clearance": jax.lax.stop_gradient(min_clear),
        "collision": jax.lax.stop_gradient(min_clear <= 0.0),
        "safety_stops": jnp.sum(records.collision_risk & records.active),
        "reached": records.reached,
    }


def run_terms(key: jax.Array, rho, d0, scenario: Scenario, config: TuningConfig) -> dict:
    """Objective terms of ONE closed-loop run (jit/vmap/grad-able in ρ and d0).

    Args:
        key: PRNG key of the planner's target samples.
        rho, d0: () traced ρ > 0 and d0 ≥ 0.
        scenario: one scenario (no batch dimension).
        config: static :class:`TuningConfig`.

    Returns:
        dict of () values: ``objective``, ``occlusion`` (J_occ), ``progress``
        (J_prog), ``clearance`` (J_clear) — differentiable — and diagnostics
        ``exact_occlusion`` (fraction of active ticks occluded by the
        rollout's exact test), ``min_clearance`` (m), ``collision`` (bool),
        ``safety_stops`` (count), ``reached`` (bool).
    """
    return terms_from_records(simulate_run(key, rho, d0, scenario, config), scenario, config)


def _check_scenarios(scenarios: Scenario) -> int:
    if _is_traced(scenarios):
        return int(np.shape(scenarios.ego)[0])
    if np.ndim(scenarios.ego) != 2 or np.shape(scenarios.ego)[-1] != 3:
        raise ValueError(f"scenarios must be a batch (ego (B, 3)), got ego {np.shape(scenarios.ego)}")
    return int(np.shape(scenarios.ego)[0])


def objective_terms(key: jax.Array, rho, d0, scenarios: Scenario, config: Optional[TuningConfig] = None) -> dict:
    """Per-run objective terms for a batch of B scenarios (vmap of :func:`run_terms`).

    Args:
        key: PRNG key, split into B per-run planner keys.
        rho, d0: () or (B,) ρ > 0 and d0 ≥ 0 (traced or concrete; concrete
            values are validated); (B,) gives every run its own value.
        scenarios: batched scenario (leading B).
        config: :class:`TuningConfig` (default ``TuningConfig()``).

    Returns:
        dict of (B,) arrays (keys as :func:`run_terms`).
    """
    config = TuningConfig() if config is None else config
    if not isinstance(config, TuningConfig):
        raise ValueError(f"config must be a TuningConfig, got {type(config).__name__}")
    validate_parameters(rho, d0)
    B = _check_scenarios(scenarios)
    _validate_scenarios(scenarios, config.planner.vehicle)  # concrete scenarios, eager or closed over in a jit
    dtype = jnp.asarray(scenarios.ego).dtype
    rho = jnp.broadcast_to(jnp.asarray(rho, dtype), (B,))
    d0 = jnp.broadcast_to(jnp.asarray(d0, dtype), (B,))
    keys = jax.random.split(key, B)
    per_run = jax.vmap(lambda k, r, d, sc: run_terms(k, r, d, sc, config))
    return over_devices(per_run, B, config)(keys, rho, d0, scenarios)


def batch_devices(batch_size: int, config: TuningConfig) -> list:
    """Devices a batch of ``batch_size`` runs is split over: the first ``k`` of ``jax.devices()``, ``k`` the
    largest count ≤ the device count that divides ``batch_size`` (one device if ``config.shard_batch`` is off)."""
    devices = jax.devices()
    if not config.shard_batch:
        return devices[:1]
    k = max(d for d in range(1, len(devices) + 1) if batch_size % d == 0)
    return devices[:k]


def over_devices(fn, batch_size: int, config: TuningConfig):
    """``fn`` (batched over a leading axis of every argument and output) split over :func:`batch_devices`."""
    from croa_jax import sharding

    return sharding.split_batch(fn, batch_devices(batch_size, config))


def sample_key(config: TuningConfig) -> jax.Array:
    """The fixed planner key of :func:`closed_loop_objective` (common random numbers)."""
    return jax.random.PRNGKey(config.sample_seed)


def closed_loop_objective(rho, d0, scenarios: Scenario, config: Optional[TuningConfig] = None) -> jax.Array:
    """() closed-loop objective J(ρ, d0) over a batch of scenarios (module docstring).

    Differentiable in ``rho`` and ``d0`` with ``jax.grad``; the planner's
    samples use the fixed key :func:`sample_key` (so J is deterministic).

    Args:
        rho: () ρ > 0 (weight of C_tar).
        d0: () d0 ≥ 0 (safety distance, m).
        scenarios: batched scenario (leading B).
        config: :class:`TuningConfig` (default ``TuningConfig()``).

    Returns:
        () mean over the B runs of ``w_occ J_occ + w_prog J_prog + w_clear J_clear``.

    Raises:
        ValueError: (concrete inputs) ρ ≤ 0, d0 < 0, non-finite values, an
            unbatched or invalid scenario, a bad config.
    """
    config = TuningConfig() if config is None else config
    return jnp.mean(objective_terms(sample_key(config), rho, d0, scenarios, config)["objective"])


_VG_CACHE: dict = {}
_OPTIMISER_FIELDS = ("learning_rate", "iterations", "patience", "min_improvement", "gradient_clip", "gradient_cap",
                     "d0_step_scale")


def _objective_config(config: TuningConfig) -> TuningConfig:
    """``config`` with the optimiser-only fields at their defaults: the cache key of compiled objectives."""
    d = TuningConfig.__dataclass_fields__
    return dataclasses.replace(config, **{k: d[k].default for k in _OPTIMISER_FIELDS})


def make_value_and_grad(config: TuningConfig, key: Optional[jax.Array] = None):
    """A jitted ``f(params, scenarios) -> ((loss, terms), grads)`` on the unconstrained parameters.

    ``params = {"log_rho", "d0_raw"}`` (:func:`constrain`); ``terms`` holds the
    batch means of the objective terms, (ρ, d0), ``per_run`` (the (B,)
    arrays of :func:`objective_terms`) and ``per_run_grads`` (each run's own
    gradient, (B,) per parameter, from the same backward pass: the parameters
    are broadcast to one copy per run; their mean is ``grads``). Compiled once per batch
    shape and dtype; ρ and d0 are traced. With the default key the function is
    cached per ``config``, so repeated :func:`tune` calls share the compilation.
    """
    if key is None:
        ck = _objective_config(config)
        if ck not in _VG_CACHE:
            _VG_CACHE[ck] = make_value_and_grad(ck, sample_key(config))
        return _VG_CACHE[ck]

    def loss(pvec, scenarios):
        rho, d0 = constrain(pvec, config)  # (B,) each: every run has its own copy of the parameters
        t = objective_terms(key, rho, d0, scenarios, config)
        means = {k: jnp.mean(t[k].astype(rho.dtype)) for k in ("objective", "occlusion", "progress", "clearance")}
        means.update(rho=rho[0], d0=d0[0], per_run=t)
        return means["objective"], means

    def value_and_grad(params, scenarios):
        B = np.shape(scenarios.ego)[0]
        pvec = {k: jnp.broadcast_to(v, (B,)) for k, v in params.items()}
        (value, aux), gvec = jax.value_and_grad(loss, has_aux=True)(pvec, scenarios)
        # d(mean)/dθ = Σ_b ∂(mean)/∂θ_b; B·∂(mean)/∂θ_b is run b's own gradient
        aux["per_run_grads"] = {k: g * B for k, g in gvec.items()}
        return (value, aux), {k: jnp.sum(g) for k, g in gvec.items()}

    return jax.jit(value_and_grad)


# ----------------------------------------------------------------------------- optimisation


def robust_mean_gradient(per_run: np.ndarray, clip: float, cap: float = 0.0) -> tuple[float, int]:
    """Batch gradient of one parameter from the runs' own gradients, robust to single-run spikes.

    The implicit QP gradient is the derivative on the active set read from
    the (inexact) multipliers; where that set is degenerate or wrong — which
    happens in a few runs per batch, more often at small ρ where the
    occlusion rows weigh 1/ρ (measured on 8 multilane runs: at ρ = 6e-4 one
    run's d/dlog ρ was 2.5e4 while the others were |g| < 5; at ρ = 2e-3 all
    were |g| < 0.5) — a single run's value can exceed the others by orders
    of magnitude, dominate the mean and, through Adam's second moment,
    freeze the optimiser for many iterations. We therefore drop non-finite
    per-run values and clip each to ``± min(clip · median_b |g_b|, cap)``
    before the mean (``clip = 0`` / ``cap = 0``: that bound is off). The
    result is ``Σ_b clip(g_b) / B`` (dropped runs count as 0).

    Args:
        per_run: (B,) each run's gradient (``per_run_grads`` of :func:`make_value_and_grad`).
        clip: the relative clipping factor (≥ 0).
        cap: the absolute bound (≥ 0).

    Returns:
        (gradient, number of per-run values that were dropped or clipped).
    """
    g = np.asarray(per_run, float).reshape(-1)
    ok = np.isfinite(g)
    if not ok.any():
        return float("nan"), int(g.size)
    g_ok = g[ok]
    n_changed = int(g.size - g_ok.size)
    c = math.inf
    if clip > 0:
        c = clip * float(np.median(np.abs(g_ok)))
    if cap > 0:
        c = min(c, float(cap))
    if math.isfinite(c):
        n_changed += int(np.sum(np.abs(g_ok) > c))
        g_ok = np.clip(g_ok, -c, c)
    return float(np.sum(g_ok) / g.size), n_changed


def split_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """(train_key, heldout_key): disjoint scenario streams of one seed (fold_in 0 and 1)."""
    base = jax.random.PRNGKey(int(seed))
    return jax.random.fold_in(base, 0), jax.random.fold_in(base, 1)


def tune(train_scenarios: Scenario, rho0: float, d00: float, config: Optional[TuningConfig] = None, *,
         iterations: Optional[int] = None, progress: bool = True, value_and_grad=None) -> dict:
    """Adam on (log ρ, d̃0) over a fixed training batch (robust batch gradient), with early stopping.

    Args:
        train_scenarios: batched training scenarios (leading B).
        rho0, d00: start ρ > 0 and d0 ≥ 0.
        config: :class:`TuningConfig`.
        iterations: overrides ``config.iterations``.
        progress: show a tqdm progress bar (stderr).
        value_and_grad: optional precompiled :func:`make_value_and_grad` (shared across calls).

    Returns:
        ``{"history": [{iteration, loss, rho, d0, occlusion, progress, clearance,
        grad_log_rho, grad_d0_raw (the exact batch-mean gradient), step_grad_log_rho,
        step_grad_d0_raw (the robust gradient Adam used, :func:`robust_mean_gradient`),
        runs_clipped, seconds}], "best": {iteration, loss, rho, d0},
        "start": {rho, d0}, "stopped_early": bool, "iterations_run": int}``.
        The history entry of iteration i holds the loss at the parameters
        *before* update i (so entry 0 is the start).
    """
    import optax

    config = TuningConfig() if config is None else config
    validate_parameters(rho0, d00)
    n_iter = config.iterations if iterations is None else int(iterations)
    if n_iter < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    _check_scenarios(train_scenarios)
    _validate_scenarios(train_scenarios, config.planner.vehicle)
    dtype = jnp.asarray(train_scenarios.ego).dtype
    params = {k: v.astype(dtype) for k, v in unconstrain(rho0, d00, config).items()}
    vg = make_value_and_grad(config) if value_and_grad is None else value_and_grad
    opt = optax.adam(config.learning_rate)
    opt_state = opt.init(params)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_iter, desc="tune", unit="it", file=sys.stderr, dynamic_ncols=True)
    history, best, since_best, stopped = [], None, 0, False
    for it in range(n_iter):
        t0 = time.perf_counter()
        (loss, aux), grads = vg(params, train_scenarios)
        loss = float(loss)
        g = {k: float(v) for k, v in grads.items()}
        used, n_clipped = {}, 0
        for k in params:
            used[k], n = robust_mean_gradient(np.asarray(aux["per_run_grads"][k]), config.gradient_clip,
                                              config.gradient_cap)
            n_clipped = max(n_clipped, n)
        entry = {"iteration": it, "loss": loss, "rho": float(aux["rho"]), "d0": float(aux["d0"]),
                 "occlusion": float(aux["occlusion"]), "progress": float(aux["progress"]),
                 "clearance": float(aux["clearance"]), "grad_log_rho": g["log_rho"], "grad_d0_raw": g["d0_raw"],
                 "step_grad_log_rho": used["log_rho"], "step_grad_d0_raw": used["d0_raw"],
                 "runs_clipped": n_clipped, "seconds": time.perf_counter() - t0}
        history.append(entry)
        if not (math.isfinite(loss) and all(math.isfinite(v) for v in used.values())):
            stopped = True  # never step on a non-finite value; keep the best so far
            if bar is not None:
                bar.set_postfix_str("non-finite loss/gradient: stopped")
            break
        if best is None or loss < best["loss"] * (1.0 - config.min_improvement) - 1e-12:
            best, since_best = {"iteration": it, "loss": loss, "rho": entry["rho"], "d0": entry["d0"]}, 0
        else:
            since_best += 1
            if loss < best["loss"]:
                best = {"iteration": it, "loss": loss, "rho": entry["rho"], "d0": entry["d0"]}
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"loss {loss:.4f} rho {entry['rho']:.4g} d0 {entry['d0']:.3f}")
        if since_best >= config.patience:
            stopped = True
            break
        step = {k: jnp.asarray(used[k], dtype) for k in params}
        updates, opt_state = opt.update(step, opt_state, params)
        updates = {**updates, "d0_raw": updates["d0_raw"] * config.d0_step_scale}
        params = optax.apply_updates(params, updates)
    if bar is not None:
        bar.close()
    return {"history": history, "best": best, "start": {"rho": float(rho0), "d0": float(d00)},
            "stopped_early": bool(stopped and len(history) < n_iter), "iterations_run": len(history)}


# ----------------------------------------------------------------------------- held-out evaluation


def objective_ticks(config: TuningConfig) -> int:
    """Number of simulation ticks the tuning objective covers (``ceil(time_limit / Δt)`` plan steps)."""
    n_sub = int(round(config.planner.dt / config.sim_dt))
    return int(np.ceil(config.time_limit / config.planner.dt - 1e-9)) * n_sub


_HELDOUT_CACHE: dict = {}


def make_heldout_function(config: TuningConfig, time_limit: float):
    """A jitted ``f(key, rho, d0, scenarios) -> dict of (B,)`` per-run held-out results.

    ρ and d0 are traced arguments, so one compilation (per batch shape,
    dtype and ``time_limit``) serves the evaluation before and after tuning
    and any other (ρ, d0). Cached per (objective settings, ``time_limit``).
    The dict holds the objective terms of :func:`terms_from_records` over the
    first :func:`objective_ticks` ticks (the tuning objective) and, over the
    whole ``time_limit`` run, ``frames`` (active ticks), ``occluded_frames``,
    ``collision`` (any active tick with clearance ≤ 0), ``reached``,
    ``time_to_target`` and ``run_min_clearance``.
    """
    ck = (_objective_config(config), float(time_limit))
    if ck in _HELDOUT_CACHE:
        return _HELDOUT_CACHE[ck]
    n_obj = objective_ticks(config)

    def one(key, rho, d0, scenario):
        rec = simulate_run(key, rho, d0, scenario, config, time_limit=max(float(time_limit), config.time_limit))
        out = terms_from_records(rec, scenario, config, num_ticks=n_obj)
        T = objective_ticks(dataclasses.replace(config, time_limit=float(time_limit)))
        rec = jax.tree_util.tree_map(lambda a: a[:T] if jnp.ndim(a) >= 1 else a, rec)
        active = rec.active
        reached = rec.time_to_target < float(time_limit) - 0.5 * config.sim_dt  # as rollout.simulate_one
        min_clear = jnp.min(jnp.where(active[:, None], rec.clearance, jnp.inf))
        out.update(frames=jnp.sum(active), occluded_frames=jnp.sum(active & rec.occluded),
                   collision=jnp.any(active[:, None] & (rec.clearance <= 0.0)),
                   reached=reached, time_to_target=jnp.where(reached, rec.time_to_target, float(time_limit)),
                   run_min_clearance=min_clear,
                   run_safety_stops=jnp.sum(rec.collision_risk & active))
        return out

    def batch(key, rho, d0, scenarios):
        B = np.shape(scenarios.ego)[0]
        keys = jax.random.split(key, B)
        dtype = jnp.asarray(scenarios.ego).dtype
        rho_b = jnp.broadcast_to(jnp.asarray(rho, dtype), (B,))
        d0_b = jnp.broadcast_to(jnp.asarray(d0, dtype), (B,))
        per_run = jax.vmap(lambda k, r, d, sc: one(k, r, d, sc))
        return over_devices(per_run, B, config)(keys, rho_b, d0_b, scenarios)

    fn = jax.jit(batch)
    _HELDOUT_CACHE[ck] = fn
    return fn


class HeldoutStats:
    """Per-run held-out counts, and every reported statistic for run weights (bootstrap by runs)."""

    def __init__(self, per_run: dict, time_limit: float):
        """Args:
            per_run: NumPy dict of (B,) arrays from :func:`make_heldout_function`.
            time_limit: run length (s), the time to target of a run that never reached it.
        """
        self.num_runs = int(np.shape(per_run["objective"])[0])
        self.objective = np.asarray(per_run["objective"], float)
        self.frames = np.asarray(per_run["frames"], float)
        self.occluded = np.asarray(per_run["occluded_frames"], float)
        self.collided = np.asarray(per_run["collision"], bool).astype(float)
        self.reached = np.asarray(per_run["reached"], bool).astype(float)
        self.ttt = np.where(self.reached > 0, np.asarray(per_run["time_to_target"], float), 0.0)
        self.run_ratio = self.occluded / np.maximum(self.frames, 1.0)

    def statistics(self, w: np.ndarray) -> dict:
        """Statistics for run weights ``w``: (B,) ones for the estimate, (n, B) counts for the bootstrap."""
        from croa_jax.evaluation import _safe_div

        n = w.sum(-1)
        return {
            "objective": (w @ self.objective) / n,
            "occlusion_ratio": _safe_div(w @ self.occluded, w @ self.frames),
            "occlusion_ratio_run_mean": (w @ self.run_ratio) / n,
            "time_to_target_mean": _safe_div(w @ (self.ttt * self.reached), w @ self.reached),
            "collisions": w @ self.collided,
            "stuck_runs": w @ (1.0 - self.reached),
        }


def heldout_evaluation(key: jax.Array, rho: float, d0: float, num_runs: int, config: TuningConfig, *,
                       time_limit: float = 20.0, scenarios=None, n_boot: int = 2000, ci_level: float = 0.95) -> dict:
    """Held-out evaluation with oracle perception: occlusion ratio, collisions and the tuning objective.

    The CROA closed loop (:func:`croa_jax.rollout.simulate_one`, oracle
    perception: true boxes and the scenario's target prior) runs ``time_limit``
    seconds (the evaluation protocol's 20 s) on ``num_runs`` held-out
    scenarios drawn with ``key``; a frame (tick) is *occluded* when fewer than
    20 % of the target's boundary points are in view by the exact segment-box
    test (:mod:`croa_jax.rollout`; the lidar needs ≥ 10 points on the body);
    the occlusion ratio is occluded frames / frames, pooled over runs (as the
    evaluation's Table 1). The *objective* is the tuning objective (same
    definition and planner key as :func:`closed_loop_objective`) over the
    first ``config.time_limit`` seconds of the same runs. ρ and d0 are traced
    (:func:`make_heldout_function`): one compilation for every (ρ, d0).

    Args:
        key: PRNG key of the held-out scenarios (ignored when ``scenarios`` is given).
        rho, d0: ρ > 0, d0 ≥ 0.
        num_runs: B.
        config: :class:`TuningConfig`.
        time_limit: seconds per run.
        scenarios: optional batched scenarios to use instead of drawing them.
        n_boot, ci_level: bootstrap resamples (runs drawn with replacement) and CI level.

    Returns:
        ``{"rho", "d0", "runs", "objective", "objective_ci95", "occlusion_ratio",
        "occlusion_ratio_ci95", "occlusion_ratio_run_mean", "frames", "occluded_frames",
        "collisions", "stuck_runs", "time_to_target", "time_to_target_ci95",
        "min_clearance", "safety_stops", "_stats"}``; ``_stats`` (dropped from
        JSON) holds the :class:`HeldoutStats` and bootstrap weights for paired comparisons.
    """
    from croa_jax import evaluation
    from croa_jax import scenarios as scen

    validate_parameters(rho, d0)
    if not (_finite_number(time_limit) and time_limit > 0):
        raise ValueError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    if scenarios is None:
        scenarios = scen.get_scenario(config.scenario)(key, int(num_runs))
    B = _check_scenarios(scenarios)
    _validate_scenarios(scenarios, config.planner.vehicle)
    dtype = jnp.asarray(scenarios.ego).dtype
    fn = make_heldout_function(config, float(time_limit))
    per_run = jax.device_get(fn(sample_key(config), jnp.asarray(rho, dtype), jnp.asarray(d0, dtype), scenarios))
    per_run = {k: np.asarray(v) for k, v in per_run.items()}
    st = HeldoutStats(per_run, float(time_limit))
    W = evaluation.bootstrap_weights(B, int(n_boot), 0)
    est, boot = st.statistics(np.ones(B)), st.statistics(W)
    ci = {k: evaluation.percentile_ci(boot[k], ci_level) for k in est}
    return {
        "rho": float(rho),
        "d0": float(d0),
        "runs": B,
        "time_limit": float(time_limit),
        "objective": float(est["objective"]),
        "objective_ci95": ci["objective"],
        "occlusion_ratio": float(est["occlusion_ratio"]),
        "occlusion_ratio_ci95": ci["occlusion_ratio"],
        "occlusion_ratio_run_mean": float(est["occlusion_ratio_run_mean"]),
        "frames": int(st.frames.sum()),
        "occluded_frames": int(st.occluded.sum()),
        "collisions": int(st.collided.sum()),
        "stuck_runs": int(round(float(est["stuck_runs"]))),
        "time_to_target": None if not math.isfinite(est["time_to_target_mean"]) else float(est["time_to_target_mean"]),
        "time_to_target_ci95": ci["time_to_target_mean"],
        "min_clearance": float(np.min(per_run["run_min_clearance"])),
        "safety_stops": int(np.sum(per_run["run_safety_stops"])),
        "_stats": {"stats": st, "weights": W, "level": float(ci_level)},
    }


def compare_heldout(before: dict, after: dict) -> dict:
    """Paired (same scenarios, same bootstrap resamples) after − before differences with CIs."""
    from croa_jax import evaluation

    sb, sa = before["_stats"]["stats"], after["_stats"]["stats"]
    if sb.num_runs != sa.num_runs:
        raise ValueError("paired differences need the same held-out runs before and after")
    W, level = before["_stats"]["weights"], before["_stats"]["level"]
    ones = np.ones(sb.num_runs)
    eb, ea, bb, ba = sb.statistics(ones), sa.statistics(ones), sb.statistics(W), sa.statistics(W)
    out = {}
    for k in ("objective", "occlusion_ratio", "occlusion_ratio_run_mean", "time_to_target_mean"):
        ci = evaluation.percentile_ci(ba[k] - bb[k], level)
        d = float(ea[k] - eb[k])
        out[k] = {"difference": d if math.isfinite(d) else None, "ci95": ci,
                  "excludes_zero": bool(ci[0] is not None and (ci[0] > 0 or ci[1] < 0))}
    return out


def _public(d: dict) -> dict:
    return {k: v for k, v in d.items() if not k.startswith("_")}


# ----------------------------------------------------------------------------- report


def plot_report(path, report: dict) -> None:
    """PNG: loss, ρ and d0 over iterations, and held-out before/after with 95 % CIs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = report["history"]
    it = [e["iteration"] for e in h]
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    ax[0, 0].plot(it, [e["loss"] for e in h], "o-", label="J (train)")
    for k, lab in (("occlusion", "J_occ"), ("progress", "J_prog")):
        ax[0, 0].plot(it, [e[k] for e in h], ".--", label=lab)
    ax[0, 0].set(xlabel="iteration", ylabel="objective", title="training objective")
    ax[0, 0].legend(fontsize=8)
    ax[0, 1].semilogy(it, [e["rho"] for e in h], "o-")
    ax[0, 1].set(xlabel="iteration", ylabel="ρ", title="ρ (weight of C_tar)")
    ax[1, 0].plot(it, [e["d0"] for e in h], "o-")
    ax[1, 0].set(xlabel="iteration", ylabel="d0 [m]", title="safety distance d0")
    b, a = report["heldout_before"], report["heldout_after"]
    labels = ["objective", "occlusion ratio"]
    for j, (key, cik) in enumerate((("objective", "objective_ci95"), ("occlusion_ratio", "occlusion_ratio_ci95"))):
        for off, res, name, col in ((-0.18, b, "before", "tab:gray"), (0.18, a, "after", "tab:blue")):
            v = res[key]
            lo, hi = res[cik] if res[cik][0] is not None else (v, v)
            ax[1, 1].bar(j + off, v, 0.34, color=col, label=name if j == 0 else None,
                         yerr=[[v - lo], [hi - v]], capsize=4)
    ax[1, 1].set_xticks(range(len(labels)), labels)
    ax[1, 1].set_title(f"held-out ({b['runs']} runs × {b['time_limit']:g} s, oracle perception, 95 % CI)")
    ax[1, 1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _machine() -> str:
    dev = jax.devices()[0]
    kind = dev.device_kind if dev.platform != "cpu" else (platform.processor() or platform.machine())
    return f"{dev.platform}:{kind} x{jax.device_count()}, {os.cpu_count()} CPU cores, jax {jax.__version__}"


def run_tuning(seed: int, rho0: float, d00: float, batch: int, heldout_runs: int, config: TuningConfig, *,
               iterations: Optional[int] = None, progress: bool = True, heldout_time_limit: float = 20.0) -> dict:
    """The whole protocol: train/held-out split, held-out before, tune, held-out after.

    Args:
        seed: seed of the scenario split (:func:`split_keys`).
        rho0, d00: start ρ > 0 and d0 ≥ 0.
        batch: training scenarios B.
        heldout_runs: held-out scenarios.
        config: :class:`TuningConfig`.
        iterations: overrides ``config.iterations``.
        progress: progress bar.
        heldout_time_limit: seconds per held-out run (the protocol's 20 s).

    Returns:
        the report dict written to ``tuning.json`` (see :func:`run`).
    """
    from croa_jax import scenarios

    validate_parameters(rho0, d00)
    for name, v in (("batch", batch), ("heldout_runs", heldout_runs)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    t_start = time.perf_counter()
    k_train, k_held = split_keys(seed)
    train = scenarios.get_scenario(config.scenario)(k_train, int(batch))
    held = scenarios.get_scenario(config.scenario)(k_held, int(heldout_runs))
    t0 = time.perf_counter()
    before = heldout_evaluation(k_held, rho0, d00, heldout_runs, config, time_limit=heldout_time_limit, scenarios=held)
    t_before = time.perf_counter() - t0
    res = tune(train, rho0, d00, config, iterations=iterations, progress=progress)
    best = res["best"] if res["best"] is not None else {"rho": float(rho0), "d0": float(d00)}
    t0 = time.perf_counter()
    after = heldout_evaluation(k_held, best["rho"], best["d0"], heldout_runs, config,
                               time_limit=heldout_time_limit, scenarios=held)
    t_after = time.perf_counter() - t0
    report = {
        "history": res["history"],
        "start": res["start"],
        "best": res["best"],
        "stopped_early": res["stopped_early"],
        "iterations_run": res["iterations_run"],
        "heldout_before": _public(before),
        "heldout_after": _public(after),
        "heldout_change": compare_heldout(before, after),
        "train_batch": int(batch),
        "seed": int(seed),
        "split": "train scenarios from fold_in(PRNGKey(seed), 0), held-out from fold_in(PRNGKey(seed), 1)",
        "definitions": {
            "loss": "closed_loop_objective on the training batch: w_occ·J_occ + w_prog·J_prog + w_clear·J_clear "
                    f"over a {config.time_limit} s rollout (see croa_jax.tuning)",
            "objective": "the same objective on each held-out scenario (first "
                         f"{config.time_limit} s of its run), mean and 95 % bootstrap CI over runs",
            "occlusion_ratio": "oracle perception (true boxes, scenario prior), "
                               f"{heldout_time_limit} s runs: occluded frames / frames pooled over runs; a frame "
                               "is occluded when < 20 % of the target's boundary points are in view by the exact "
                               "segment-box test (croa_jax.rollout); 95 % bootstrap CI over runs",
            "collisions": "held-out runs with an active frame at exact box clearance ≤ 0 to any box",
            "heldout_change": "after − before on the same scenarios, paired 95 % bootstrap CI (same resamples)",
        },
        "timing_s": {"heldout_before": t_before, "heldout_after": t_after,
                     "tuning": float(sum(e["seconds"] for e in res["history"]))},
        "config": config.to_dict(),
        "machine": _machine(),
        "wall_time_s": time.perf_counter() - t_start,
    }
    return report


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``croa-jax tune`` (validated in :func:`run`, before any computation)."""
    from croa_jax.planner import PlannerConfig

    d = TuningConfig.__dataclass_fields__
    parser.add_argument("--iterations", type=int, default=d["iterations"].default,
                        help=f"maximum Adam iterations (default: {d['iterations'].default})")
    parser.add_argument("--batch", type=int, default=16, help="training scenarios (default: 16)")
    parser.add_argument("--heldout", type=int, default=48, help="held-out scenarios for before/after (default: 48)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the train/held-out scenario split (default: 0)")
    parser.add_argument("--rho", type=float, default=PlannerConfig().rho,
                        help=f"start ρ > 0 (default: the planner's {PlannerConfig().rho})")
    parser.add_argument("--d0", type=float, default=PlannerConfig().d0,
                        help=f"start d0 ≥ 0 in metres (default: the planner's {PlannerConfig().d0})")
    parser.add_argument("--time-limit", type=float, default=None,
                        help=f"tuning rollout length in seconds (default: {d['time_limit'].default}; tiny preset 1.2)")
    parser.add_argument("--lr", type=float, default=d["learning_rate"].default,
                        help=f"Adam learning rate on (log ρ, d0_raw) (default: {d['learning_rate'].default})")
    parser.add_argument("--patience", type=int, default=d["patience"].default,
                        help=f"early-stopping patience in iterations (default: {d['patience'].default})")
    parser.add_argument("--heldout-time-limit", type=float, default=20.0,
                        help="seconds per held-out evaluation run (default: 20, the evaluation protocol)")
    parser.add_argument("--preset", choices=("default", "tiny"), default="default",
                        help="default: multilane with the planner's settings; tiny: CI-sized smoke problem "
                             "(one obstacle, H = 4, M = 4, 1.2 s rollouts; see tuning.tiny_config)")
    parser.add_argument("--out", required=True, help="output folder (tuning.json, tuning.png)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def config_from_args(args) -> TuningConfig:
    """:class:`TuningConfig` of parsed CLI arguments (``ValueError`` on bad values)."""
    validate_parameters(args.rho, args.d0)
    for name in ("iterations", "batch", "heldout", "patience"):
        v = getattr(args, name)
        if v < 1:
            raise ValueError(f"--{name} must be a positive integer, got {v}")
    if args.time_limit is not None and not (math.isfinite(args.time_limit) and args.time_limit > 0):
        raise ValueError(f"--time-limit must be a positive number of seconds, got {args.time_limit}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise ValueError(f"--lr must be a positive number, got {args.lr}")
    if not (math.isfinite(args.heldout_time_limit) and args.heldout_time_limit > 0):
        raise ValueError(f"--heldout-time-limit must be a positive number of seconds, got {args.heldout_time_limit}")
    kw = dict(learning_rate=float(args.lr), iterations=int(args.iterations), patience=int(args.patience))
    if args.time_limit is not None:
        kw["time_limit"] = float(args.time_limit)
    if args.preset == "tiny":
        return tiny_config(**kw)
    return TuningConfig(**kw)


def _check_out(out) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    return path


def write_report(out, report: dict) -> list[str]:
    """Write ``tuning.json`` and ``tuning.png`` into ``out`` (created); returns the file names."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "tuning.json.tmp"
    tmp.write_text(json.dumps(report, indent=2, default=float))
    tmp.replace(out / "tuning.json")
    plot_report(out / "tuning.png", report)
    return ["tuning.json", "tuning.png"]


def format_summary(report: dict) -> str:
    """A few lines: start → tuned parameters and held-out before/after with CIs."""
    b, a = report["heldout_before"], report["heldout_after"]

    def ci(c, pct=False):
        if c is None or c[0] is None:
            return ""
        s = 100.0 if pct else 1.0
        return f" [{s * c[0]:.{1 if pct else 4}f}, {s * c[1]:.{1 if pct else 4}f}]"

    lines = [
        f"start  rho {report['start']['rho']:.4g}  d0 {report['start']['d0']:.3f} m",
        f"tuned  rho {a['rho']:.4g}  d0 {a['d0']:.3f} m  ({report['iterations_run']} iterations"
        + (", stopped early" if report["stopped_early"] else "") + ")",
        f"held-out ({b['runs']} runs, oracle perception)         before                    after",
        f"  objective        {b['objective']:.4f}{ci(b['objective_ci95'])}   {a['objective']:.4f}{ci(a['objective_ci95'])}",
        f"  occlusion ratio  {100 * b['occlusion_ratio']:.1f}%{ci(b['occlusion_ratio_ci95'], True)}"
        f"    {100 * a['occlusion_ratio']:.1f}%{ci(a['occlusion_ratio_ci95'], True)}",
        f"  collisions       {b['collisions']}                          {a['collisions']}",
        f"  stuck runs       {b['stuck_runs']}                          {a['stuck_runs']}",
        f"  min clearance    {b['min_clearance']:.3f} m                    {a['min_clearance']:.3f} m",
    ]
    if b.get("time_to_target") is not None and a.get("time_to_target") is not None:
        lines.append(f"  time to target   {b['time_to_target']:.2f} s{ci(b['time_to_target_ci95'])}   "
                     f"{a['time_to_target']:.2f} s{ci(a['time_to_target_ci95'])}  (runs that reached it)")
    ch = report["heldout_change"]
    lines.append(f"  paired change: objective {ch['objective']['difference']:+.4f}{ci(ch['objective']['ci95'])}, "
                 f"occlusion ratio {100 * ch['occlusion_ratio']['difference']:+.1f} pts"
                 f"{ci(ch['occlusion_ratio']['ci95'], True)}")
    return "\n".join(lines)


def run(args) -> int:
    """``croa-jax tune``: validate, tune, write ``--out/tuning.json`` and ``tuning.png``."""
    config = config_from_args(args)
    out = _check_out(args.out)
    report = run_tuning(int(args.seed), float(args.rho), float(args.d0), int(args.batch), int(args.heldout), config,
                        progress=not args.no_progress, heldout_time_limit=float(args.heldout_time_limit))
    report["command"] = "croa-jax tune " + " ".join(sys.argv[2:]) if len(sys.argv) > 1 else "tune"
    names = write_report(out, report)
    print(format_summary(report))
    print(f"wrote {', '.join(names)} to {out}")
    return 0
