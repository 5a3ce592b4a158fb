"""Planners behind one interface: CROA and its baselines RDA, OMPC, PF (SPEC §6–7, paper Sec. III–IV).

Notation: ego pose ``s = (x, y, θ)``, control ``u = (v, ψ)``, horizon ``H``,
MPC step ``Δt``, ``K`` obstacle boxes, ``M`` target samples, safety distance
``d0``, weight ``ρ`` of ``C_tar`` (paper eq. 1).

Interface (``get_planner(name)`` → :class:`Planner`)::

    state = planner.init(scenario, config, key=key, rho=None, d0=None)
    control, state, info = planner.step(state, observation)

Both are pure and jit/vmap-able (``config`` is static and travels in the
state's treedef; ``rho``, ``d0`` and the PRNG key are traced leaves of
:class:`PlannerState`, so ``jax.grad`` w.r.t. ρ and d0 through a closed loop is
possible).

* ``"croa"`` (SPEC §6): per MPC step ``config.outer_iterations`` penalty
  alternating iterations (``lax.scan``) between (a) the {s, u, ω} QP of
  :func:`croa_jax.mpc.build_qp` — linearised dynamics around the nominal,
  box-box dual collision half-spaces at the nominal for every (h, k), the CCP
  occlusion rows at ``p_H`` with M samples of the target Gaussian drawn with a
  key split from the state, ``C_tar`` to straight-line waypoints, control
  smoothness — solved by :func:`croa_jax.admm_qp.solve_qp` warm-started from
  the previous iterate / step, and (b) the closed-form {ω} update
  (:func:`croa_jax.ccp.omega_update`) at the new ``p_H``, which also sets the
  reweighting of the next QP. The nominal of the next iteration is the
  nonlinear rollout of the QP's controls.
* ``"rda"``: the same MPC without the occlusion term.
* ``"ompc"``: the same MPC with disc obstacles (ego and obstacles as their
  enclosing discs, linearised disc half-spaces) and a distance-based
  line-of-sight cost (:func:`croa_jax.mpc.los_rows`).
* ``"pf"``: lane keeping at the reference speed (proportional steering to the
  nearest lane centre) and braking so that the box gap to the nearest
  obstacle ahead in the lane (and the stand-off to the target) can be closed at
  deceleration ``pf_decel`` while keeping ``d0``; no steering around obstacles.

Safety check (all planners): the planned first step ``f(s_0, u_0)`` must keep
the exact box clearance (:func:`croa_jax.mpc.box_clearance`) to every obstacle
``≥ min(d0 − safety_tol, current clearance)`` (and the ego must not already
overlap an obstacle); otherwise ``info.collision_risk`` is set and the control becomes an emergency stop ``v = 0`` (speed rate limit
waived; the steering follows the plan, which moves nothing at v = 0 but lets
the next plan start away from the box instead of deadlocking). A non-finite QP solution is rejected the
same way. Nothing is hidden: the flag is recorded by the rollout.

Default ρ: ``C_occ`` is a probability (the reweighted-ℓ1 surrogate is ≈ Σ Q_i
over occluded samples, at most ≈ 1) while ``C_tar`` is a sum of H squared
distances (m²): shifting the horizon end 4 m sideways to look through a gap
costs about ``Σ_h (4h/H)² ≈ 60 m²`` plus heading terms. ``rho = 0.002`` makes a
full view worth ≈ 500 m² of tracking error, so CROA leaves the straight line
for a view (on the nominal multilane scene ρ = 0.005 and 0.02 still pass O0 on
the right like RDA; 0.002 looks through the O0/O1 gap first). The speed
term ``speed_weight (v − v_ref)²`` keeps it from parking where the view is good.

Outer iterations: ``outer_iterations = 1`` by default, a real-time
iteration: each MPC step solves one QP around the chosen expansion point and
then does the closed-form {ω} update; the alternation continues across MPC
steps through the warm start (the next step re-linearises dynamics,
collision duals and CCP rows around the shifted solution). Each QP costs
about the same (≈ 400 ADMM iterations, the cap), so 1 instead of 3 cuts the
step's time by ≈ 3× (14.2 → 5.9 ms median on the 2-core CPU). Over 100
jittered multilane runs (oracle perception, paired, same scenarios), from 3
to 1 iteration, CROA's per-run occlusion ratio changed by +0.012 [95 % CI
−0.020, +0.045] on the CPU and +0.000 [−0.033, +0.033] on an H100, its
detectable frames by −259 [−759, +220] and −197 [−759, +354] (of ≈ 5,000),
0 collisions either way; runs that never reached the target went from 17 to
26 on the CPU (exact McNemar p = 0.035) but from 26 to 27 on the H100
(p = 1.0), so a small loss of reach is possible.

Batched throughput (``jit(vmap(step))``, measured on the 2-core CPU, B = 64
jittered multilane scenarios, first step): the ADMM solve is ≈ 97 % of the
step (everything else, vmapped, 42 ms of 1.3–1.7 s). The QPs (n = 92,
m = 394, A ≈ 3 % non-zero) ran to or near the 400-iteration cap before the
occlusion-row step below (mean 398;
without a cap median 462, max 1,075 — so the batch's slowest problem is not
what costs at this cap), and warm-starting y from the last step saves no
iterations measurably (its samples and CCP rows change every step). Of the
vmapped solve, about half was the refactorisation in every segment (a
``lax.cond`` under ``vmap`` is a select) and the rest the batched dense
mat-vecs, ≈ 3× slower per problem on XLA:CPU than one problem at a time.
``admm_qp`` now refactorises a vmapped batch only when some problem changed
ρ, and ``admm.batching="auto"`` solves the batch's QPs one after the other on
the CPU: B = 64 went from 32–38 to 150–172 scenario-steps/s and B = 256 from
40 to 206 (load 4–9), with the same per-scenario results. A lower cap trades
quality for time: ``max_iter = 200`` halves the QP time, and over 100 oracle
rollouts (``rollout.simulate``, paired) changed CROA's occlusion ratio by
−0.024 [95 % CI −0.050, +0.002] but reached the target in 73 instead of 78
runs with more safety fallbacks, so the default stays 400.

Occlusion-row step (``occlusion_rho_scale = 30``): what made the planner QPs
slow is the occlusion block, not the solver's settings. OSQP 1.x on the same
160 real CROA QPs (16 jittered multilane runs, every third of 30 steps,
eps_abs 1e-3, eps_rel 2e-4, float64, warm-started like the planner) needs a
median 800 iterations (p90 1,577; 800 without adaptive ρ, 668 checking
every iteration), ``admm_qp`` 525 uncapped (p90 825). Varying α, σ, ρ, the
equality-row ρ, the scaling passes or the adaptive-ρ tolerance changed
little; dividing the ω costs by 20 (a different problem) cut the median to
175. The ω costs ``Q_i / ((ω*_i + ε) T ρ)`` reach ≈ 10³, so the multipliers
of the CCP rows and the ω bounds are 10–1000× those of the other rows, and
ADMM with one scalar ρ builds them up slowly; the states, then the
controls, are only as accurate as those large multipliers. A 30× larger
step on exactly those rows (``admm_qp.solve_qp(rho_row_scale=...)``; the QP
and its solution are unchanged) brings the same 160 QPs to the planner's
stopping rule in a median 125 iterations (p90 250, max 525 uncapped; at the
400 cap: median 125 instead of 400), and closer to Clarabel's solution than
before at the cap: max |U − U*| median 0.039 (was 0.081), p90 0.150 (0.195),
max 0.43 (1.12); first control median 0.014 (0.032); objective rel. error
1.8e-4 (1.9e-3); OSQP at these eps: 0.032, 0.096, 0.24 and 2.0e-4 (float32
here, float64 for OSQP). ×3 and ×10 help less, ×100 about as much (worse
worst case). Measured (2-core CPU, load 2.7–3.6 from other jobs, two
before/after pairs back to back, ``bench_planner.py --batches 1,64,256
--config occlusion_rho_scale=1.0`` for before): first-step ADMM iterations
mean 398 → 211–221 (the rest of a QP solve — scaling, the factorisation —
and of the step now weigh more), B = 64 from 212–218 to 311–344
scenario-steps/s, B = 256 from 206–217 to 320–322, single step 4.6–5.0 →
3.6 ms (vs the cvxpy step: 1.3–1.4× → 1.95–2.06×);
``bench_admm_qp.py --croa-qps 64`` (64 real CROA QPs after 6 closed-loop
steps, the planner's warm start, ``lax.map``): 321 QP/s against OSQP's 290
sequential warm solve-only at the same eps (float64, no polishing, 909
iterations mean against our 238), at matching accuracy (max |U − U*|
median 0.034 / p90 0.111 against OSQP's 0.029 / 0.109); with equal row
steps 210 QP/s at 0.113 / 0.225. Closed loop (``rollout.simulate``,
oracle perception, paired, 160 jittered multilane runs in two seed sets):
QP iterations per step mean 263–274 → 160–163, CROA's occlusion ratio
changed by +0.009 [95 % CI −0.010, +0.031] (64 runs) and −0.002 [−0.027,
+0.024] (96 runs), targets reached 47 → 47 and 76 → 74 (McNemar p = 1.0,
0.75), 0 collisions either way; safety fallbacks 3 → 30 and 66 → 22 steps:
they come from a few runs stuck at an obstacle (which runs is chaotic), and
at 155 of 156 fallback steps of a separate 64-run check the exact (Clarabel)
QP solution would have fallen back too, so they are the MPC's, not the
solver's. Tried and not adopted (same QPs / paired closed loops): a dual
warm start that puts each slack's cost on its most violated row (median
288 iterations to the stopping rule from 550, but the controls less
accurate there, p90 0.30 against 0.14; 64 paired runs: occlusion +0.013
[−0.024, +0.051], reached 45 against 47); α = 1.9 without the refinement
step at a 350 cap (as accurate as before at 400, but in closed loop more
iterations to the stopping rule); on top of
the row steps, one Ruiz pass and no refinement step (−24 % QP time at the
same accuracy on the 160 QPs, closed-loop occlusion +0.014 [−0.007,
+0.035] over 96 runs: not clearly worse, not adopted); other row families
(collision, state box, dynamics, rates) ×0.3–10 and other initial ρ gave
nothing. With the row steps a 200 cap is more accurate than the old 400
(on the 160 QPs: U error median 0.043, p90 0.162, max 0.43) and cuts the
closed-loop mean from 160 to 135 iterations; 96 paired runs: occlusion
+0.014 [−0.006, +0.034], reached 77 against 74; kept at 400 (little to gain
on the CPU, where each QP stops on its own) — a candidate for vmapped
batches on a GPU, where every QP of a batch runs as long as the slowest. Polishing (OSQP §4) fails on these QPs (the guessed active set
is wrong; a median 79 rows are active at the optimum for 92 variables),
and Anderson acceleration of the ADMM map (memory 5, unguarded) made it
worse. Also tried (session 9) and not adopted: the last QP's multipliers
shifted one horizon step for the dual warm start (each per-step row group
of blocks 1–5 taking the next group's), and one Ruiz pass instead of five.
On 900 real CROA QPs (32 jittered runs, steps 3–30) they cut the mean
iterations 201 → 194 (shift) and 196 → 193 (one pass; RDA 98 → 98), and
the B = 64 benchmark's 210 → 190. In closed loop less: 200 paired oracle
runs (seeds 7 and 8) went from 146.5 / 160 to 146.3 / 145.7 iterations per
step, within the run-to-run spread of the time: 64 runs took
12.0 / 13.1 / 11.6 / 14.5 s before against 11.2 / 14.5 / 12.7 / 11.5 s with both
(one pinned core, alternated). CROA's occlusion ratio moved by +0.014
[+0.003, +0.025] with both, −0.000 [−0.012, +0.011] with the shift alone and
+0.002 [−0.013, +0.017] with one pass alone; targets reached 174 → 174, 173
and 169 of 200. With the detector in the loop (200 runs, seed 0, both) CROA
had 64.9 % [61.9, 67.8] occlusion and 7,096 detectable frames against 67.0 %
and 6,553. Looser stopping (eps_rel 4e-4, with both) cut the closed-loop iterations by
15–25 % but reached the target in 89 / 80 runs against 87 / 87 over two
100-run seed sets, so it stays at 2e-4.

Occlusion steps: the paper puts C_occ at the horizon end only. In receding
horizon that invites procrastination (the plan keeps postponing the lateral
move to the last steps, and the executed first step never moves); averaging
C_occ over ``occlusion_steps = (5, 10)`` removes it.

Dead ends (ours, not the paper's): with ``v_min = 0`` (no reversing), the
road-aligned heading bound and a 3 s horizon, an MPC drawn by the view (or by
straight-line waypoints that cut through the cars) can drive into a pocket —
nose against a parked car, road edge or a second car beside it — where no
forward motion is free, and stop there for good. :func:`select_nominal` adds
``dead_end_penalty`` (default 10, against C_occ ≤ 1) to any candidate whose
end state is a :func:`dead_end` (no lane-tracking escape from it keeps d0 / 2
from the obstacles), so the expansion point avoids committing to a pocket
one horizon ahead. Oracle closed loops (``rollout.simulate``, 256 jittered
multilane runs, paired, 2-core CPU): CROA runs that never reach the target
45 → 23 (25 freed, 3 newly stuck; McNemar p = 3e-5), RDA 20 → 17, OMPC
256 → 256 (its discs block every run), 0 collisions either way. CROA's
occlusion ratio over the 208 runs that reach the target either way is
unchanged (+0.001 [95 % CI −0.007, +0.008]); over all runs it rises by
+0.018 [+0.006, +0.031], all from the 25 freed runs, which had sat with a
view through the gap of the two cars in front of the target (occlusion
0.40) until the stuck rule ended them and now drive past them to the
target (0.57). With the detector in the loop (``croa-jax evaluate --runs
200``, seed 0): CROA stuck 27 → 18, RDA 14 → 15, 0 collisions; CROA's
occlusion ratio +1.0 pp [0.1, 1.9] on the 170 runs that reach either way,
+3.2 pp overall (again mostly the freed runs). Also applying the
test to the QP's own solution (falling back to the candidate) freed no more
runs; a lane-level route (dynamic programming over lane cells, waypoints
along it instead of the straight line) did not help CROA (5 → 7 stuck of
32), whose view-seeking term dominates the waypoint cost at ρ = 0.002. A
scripted reversing manoeuvre after 1.2 s of standing (2.4 m back, heading
straightened, under the safety check) freed 2 of CROA's 26 unfinished
detector runs (200 runs, seed 0): the MPC drives back into the same pocket,
so it was not adopted (README, "Why runs do not reach the target").
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from croa_jax import admm_qp, ccp, collision, geometry, kinematics, mpc, sampling
from croa_jax.types import Box, Road, Scenario, VehicleParams, Tracer

PLANNER_NAMES = ("croa", "rda", "ompc", "pf")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static planner settings (hashable; part of the jit cache key).

    Attributes:
        horizon: H, MPC steps.
        dt: Δt, MPC step and replanning period in seconds.
        rho: default ρ (weight of C_tar; see module docstring).
        d0: default safety distance in metres.
        num_samples: M target samples.
        occlusion_steps: horizon steps h (1-based) whose C_occ(s_h) enters the
            cost, averaged (the paper uses only h = H; adding a mid-horizon
            step removes the receding-horizon procrastination of a
            terminal-only view cost, see module docstring).
        outer_iterations: penalty-alternating iterations per MPC step
            (default 1: a real-time iteration, see module docstring).
        admm: settings of the QP solver (each choice's measurements and
            closed-loop checks: ``docs/performance_history.md``).
            ``batching="auto"``: under ``jax.vmap`` of a step the QPs are
            solved one after the other on XLA:CPU (each with its own early
            exit; 64 scenario-steps 1.70 s → 0.37 s on the 2-core CPU) and as
            one batched loop on accelerators
            (:attr:`croa_jax.admm_qp.ADMMSettings.batching`); the result of
            each scenario is the same either way. ``inverse_refinement=False``
            (session 20): the iteration's solve is one product with the
            explicit inverse; the planners' ``K`` is well conditioned (cond
            300–530 at the adaptive ρ reached), so the float32 inverse leaves
            ‖I − K K⁻¹‖ ≈ 2e-5, ten times below ``eps_rel``. The compressed
            forms, exact for the MPC QP's structure and indexed by its
            structural pattern (:attr:`structural_pattern`): row-compressed
            products of A (``sparse_row_nnz = mpc.MAX_ROW_NNZ``), ``Âᵀ y``
            from column-compressed entries with the fullest columns dense
            (``sparse_col_nnz=1``, raised to the QP's exact bound by
            :func:`qp_settings`) and the QP's diagonal tail (the slacks,
            ``mpc.num_tail_variables``) eliminated from the iteration's solve
            (``tail_elimination=True,
            tail_coupling_nnz=mpc.MAX_TAIL_COUPLING``). Off the CPU since
            sessions 13–23, each step checked over 1,000 detector runs on the
            card (with the cap below and the GPU inverse ``L⁻ᵀL⁻¹``: batched
            CROA steps at B = 4,096 on an H100 12.7k scenario-steps/s in
            session 13, 84.0k in session 27; 91.3k on an H200); on the CPU
            since session 27: B = 1,024 on two XLA:CPU devices 467–698 →
            709–801 (cold) and 625–712 → 813–886 (warm) scenario-steps/s,
            three interleaved pairs, and the closed loop over 1,600 paired
            oracle runs (seeds 0–7, sessions 24 and 27) CROA −0.1 pp
            [−0.6, +0.4], RDA +0.0 pp [−0.2, +0.3]. The pattern also sets up
            the scaling (session 28: the Ruiz passes and ``ÂᵀWÂ`` at its
            entries; an H100 83.7k → 90.4k scenario-steps/s, a CPU QP
            2.42 → 2.25 ms; closed loop unchanged over 2,000 detector runs on
            an H200 and 800 oracle runs on the CPU). ``pattern_row_runs=1``
            (session 29): on the CPU the row form is one padded (m, 6)
            form instead of runs of rows (one kernel for ``Â x``: a CROA
            QP 2.01 → 1.84 ms, bit-identical). ``pattern_dense_block=True``
            (session 30): on the CPU the 4 dense columns' part of ``Âᵀ y``
            is one product with their (m, 4) block instead of a gathered sum
            over their pattern entries (4–6 % a QP in one process).
            ``accelerator_overrides``: off the CPU, the iteration cap 250
            instead of 400 (1.56× on an H200, the same closed loop over 1,000
            detector runs; session 15), the dense columns' pattern entries
            and the row form's 16 runs (there XLA
            fuses most of them into one kernel), and a vmapped segment's
            refactorisation for the problems that changed ρ alone when they
            are at most 1/8 of the batch (``refactor_fraction``; 1.18× on
            4,096 real CROA QPs on an H200, session 32, and 1.19× on an
            H100, session 33, the same solutions bit for bit);
            ``accelerator_overrides=()`` gives the
            CPU's settings there. To solve a planner's QP outside a step
            (e.g. one from :func:`planning_problem`), pass ``qp_settings(...)``,
            not ``config.admm``: only the former holds the QP's column bound
            and pattern (``sparse_col_nnz=1`` alone truncates a traced A).
        ref_speed: reference speed of the straight-line waypoints (m/s).
        initial_speed: speed of the ego at t = 0 (the first u_{-1}).
        standoff: the waypoints stop this far (m) from the target mean.
        heading_weight: weight w_θ of the heading in C_tar (per rad²).
        speed_rate_weight, steer_rate_weight, steer_weight: control smoothness.
        speed_weight: weight of (v_h − v_ref)² (progress; without it a small ρ
            lets CROA park wherever the view is good).
        trust_pos, trust_heading: trust region around the nominal trajectory.
        heading_max: bound on |θ| (rad) relative to the road direction (+x).
        road_margin: extra margin (m) between ego body and road edge.
        occ_eps: ε of the reweighted ℓ1 occlusion cost.
        ompc_weight: weight of OMPC's line-of-sight slacks.
        collision_penalty: ℓ1 weight of the per-step collision slacks (per metre).
        occlusion_rho_scale: factor on the ADMM step ρ of CROA's occlusion rows
            (CCP rows and ω bounds; ``admm_qp.solve_qp(rho_row_scale=...)``).
            Their multipliers carry the ω costs (up to ≈ 1/(ε T ρ) ≈ 10³),
            orders of magnitude above the other rows'; a larger step there
            cuts the ADMM iterations ≈ 3× at better accuracy (module
            docstring). The QP and its solution are unchanged.
        candidates: choose the expansion point among the shifted solution and
            lane-tracking rollouts (:func:`select_nominal`).
        candidate_penalty: weight (per metre, in C_tar units) of d0 / road violations in
            :func:`candidate_cost`.
        dead_end_penalty: added to the cost of a candidate whose end state is a
            :func:`dead_end` (in units of C_occ, at most ≈ 1; 0 turns the look-ahead
            off). See the module docstring, "Dead ends".
        safety_tol: tolerance (m) of the safety check.
        pf_gain_y, pf_gain_theta, pf_decel: PF lane-keeping gains and braking
            deceleration (m/s²).
        collision: settings of the box-distance duals (``collision.box_distance``);
            default ``method="exact"`` (closed-form closest points, the same duals
            as the SPEC §5 distance QP at a fraction of the cost; ``"qp"`` solves
            the distance QPs with ``admm_qp``).
        vehicle: ego vehicle parameters.
        structural_pattern: where the resolved ADMM settings compress ``Â``,
            ``Âᵀ`` or the tail coupling (the default), give the solver the QP's
            structural pattern (:func:`croa_jax.mpc.structural_pattern`,
            ``ADMMSettings.sparsity_pattern``): the compressed forms at static
            indices shared by the batch, no build per solve (default). The
            same entries as without it, summed in another order. ``False``:
            session 18's per-problem builds.
    """

    horizon: int = 10
    dt: float = 0.3
    rho: float = 0.002
    d0: float = 1.0
    num_samples: int = 16
    occlusion_steps: tuple = (5, 10)
    outer_iterations: int = 1
    admm: admm_qp.ADMMSettings = admm_qp.ADMMSettings(
        eps_abs=1e-3, eps_rel=2e-4, max_iter=400, check_every=25, polish=False, scaling=5, batching="auto",
        inverse_refinement=False, sparse_row_nnz=mpc.MAX_ROW_NNZ, sparse_col_nnz=1,
        tail_elimination=True, tail_coupling_nnz=mpc.MAX_TAIL_COUPLING, pattern_row_runs=1, pattern_dense_block=True,
        accelerator_overrides=(("max_iter", 250), ("pattern_dense_block", False), ("pattern_row_runs", 16),
                               ("refactor_fraction", 0.125)),
    )
    ref_speed: float = 4.5
    initial_speed: float = 4.5
    standoff: float = 8.0
    heading_weight: float = 1.0
    speed_rate_weight: float = 0.2
    steer_rate_weight: float = 2.0
    steer_weight: float = 0.5
    speed_weight: float = 3.0
    trust_pos: float = 3.0
    trust_heading: float = 0.4
    heading_max: float = 0.5
    road_margin: float = 0.2
    occ_eps: float = 0.02
    ompc_weight: float = 1.0
    collision_penalty: float = 300.0
    occlusion_rho_scale: float = 30.0
    candidates: bool = True
    candidate_penalty: float = 5e4
    dead_end_penalty: float = 10.0
    safety_tol: float = 0.25
    pf_gain_y: float = 0.4
    pf_gain_theta: float = 1.5
    pf_decel: float = 2.0
    collision: collision.CollisionSettings = collision.CollisionSettings(method="exact")
    vehicle: VehicleParams = VehicleParams()
    structural_pattern: bool = True

    def __post_init__(self):
        if int(self.horizon) != self.horizon or self.horizon < 2:
            raise ValueError(f"horizon must be an int ≥ 2, got {self.horizon}")
        if int(self.num_samples) != self.num_samples or self.num_samples < 1:
            raise ValueError(f"num_samples must be a positive int, got {self.num_samples}")
        if int(self.outer_iterations) != self.outer_iterations or self.outer_iterations < 1:
            raise ValueError(f"outer_iterations must be a positive int, got {self.outer_iterations}")
        for name in ("dt", "rho", "ref_speed", "trust_pos", "trust_heading", "occ_eps", "pf_decel", "collision_penalty", "heading_max",
                     "occlusion_rho_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("d0", "standoff", "safety_tol", "initial_speed", "road_margin", "dead_end_penalty"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)}")
        steps = tuple(self.occlusion_steps)
        if not steps or any(int(h) != h or not 1 <= h <= self.horizon for h in steps) or len(set(steps)) != len(steps):
            raise ValueError(f"occlusion_steps must be distinct ints in [1, horizon], got {self.occlusion_steps}")
        if not self.vehicle.v_min <= self.initial_speed <= self.vehicle.v_max:
            raise ValueError(f"initial_speed {self.initial_speed} outside [v_min, v_max]")
        # the planners' A is traced, so admm_qp cannot check the row bound itself: a smaller k would drop
        # non-zeros silently
        for k in (self.admm.sparse_row_nnz, dict(self.admm.accelerator_overrides).get("sparse_row_nnz", 0)):
            if 0 < k < mpc.MAX_ROW_NNZ:
                raise ValueError(f"admm sparse_row_nnz = {k} is below the MPC QP's row bound "
                                 f"mpc.MAX_ROW_NNZ = {mpc.MAX_ROW_NNZ}; use 0 (dense) or ≥ {mpc.MAX_ROW_NNZ}")
        for k in (self.admm.tail_coupling_nnz, dict(self.admm.accelerator_overrides).get("tail_coupling_nnz", 0)):
            if 0 < k < mpc.MAX_TAIL_COUPLING:
                raise ValueError(f"admm tail_coupling_nnz = {k} is below the MPC QP's coupling bound "
                                 f"mpc.MAX_TAIL_COUPLING = {mpc.MAX_TAIL_COUPLING}; use 0 (dense) or "
                                 f"≥ {mpc.MAX_TAIL_COUPLING}")


@struct.dataclass
class Observation:
    """What a planner sees at one replanning instant (oracle now; lidar + detector later).

    Attributes:
        ego: (3,) ego pose.
        obstacles: Box with leading K (world frame).
        target_mean: (2,) target prior / track mean.
        target_cov: (2, 2) its covariance.
        road: road geometry (edges, lane centres).
    """

    ego: jax.Array
    obstacles: Box
    target_mean: jax.Array
    target_cov: jax.Array
    road: Road


def oracle_observation(scenario: Scenario, pose: jax.Array) -> Observation:
    """Ground-truth obstacles and the scenario's target prior at ego ``pose`` (3,)."""
    return Observation(
        ego=pose,
        obstacles=scenario.obstacles,
        target_mean=scenario.target_mean,
        target_cov=scenario.target_cov,
        road=scenario.road,
    )


@struct.dataclass
class PlannerState:
    """Receding-horizon state of one planner (batched: leading B on every leaf).

    Attributes:
        rho: () weight of C_tar (traced, differentiable).
        d0: () safety distance (traced, differentiable).
        key: PRNG key for the target samples.
        controls: (H, 2) last solution u_0 … u_{H−1} (shifted before reuse).
        states: (H + 1, 3) last planned states.
        u_prev: (2,) last applied control.
        omega: (T, M) last closed-form occlusion slacks at the occlusion steps (CROA).
        qp_y: (m,) last QP multipliers (warm start); m = 0 for PF.
        qp_rho: () last ADMM step size (warm start).
        t: () int32 MPC steps done.
        method: static planner name.
        config: static :class:`PlannerConfig`.
    """

    rho: jax.Array
    d0: jax.Array
    key: jax.Array
    controls: jax.Array
    states: jax.Array
    u_prev: jax.Array
    omega: jax.Array
    qp_y: jax.Array
    qp_rho: jax.Array
    t: jax.Array
    method: str = struct.field(pytree_node=False, default="croa")
    config: PlannerConfig = struct.field(pytree_node=False, default=PlannerConfig())


@struct.dataclass
class StepInfo:
    """Diagnostics of one planner step.

    Attributes:
        collision_risk: () bool, the safety check failed (control = emergency stop).
        planned_clearance: () min exact clearance of the planned first step.
        qp_status: () int32 status of the last QP (0 for PF).
        qp_iterations: () int32 total ADMM iterations this step.
        predicted_occlusion: () disc-model C_occ at the planned p_H (Σ Q_i [ω_i > 0]).
        planned_states: (H + 1, 3) the planned trajectory.
    """

    collision_risk: jax.Array
    planned_clearance: jax.Array
    qp_status: jax.Array
    qp_iterations: jax.Array
    predicted_occlusion: jax.Array
    planned_states: jax.Array


class Planner(NamedTuple):
    """A planner: its name and pure ``init`` / ``step`` functions."""

    name: str
    init: Callable
    step: Callable


# ----------------------------------------------------------------------------- validation


@jax.jit
def _batch_clearances_impl(ego, obstacles, vehicle):
    return jax.vmap(lambda pose, obs: mpc.ego_clearances(pose, obs, vehicle))(ego, obstacles)


def _batch_clearances(ego, obstacles, vehicle):
    """(B, K) exact clearances of the initial ego boxes (jitted once per shape)."""
    return _batch_clearances_impl(ego, obstacles, vehicle)


def validate_scenario(scenario: Scenario, vehicle: VehicleParams = VehicleParams()) -> None:
    """Raise ``ValueError`` for a concrete scenario (batched or not) the planners cannot start from.

    Rejected: an ego box that overlaps an obstacle box at t = 0, and a target
    mean that is not ahead of the ego (``(μ − p_0)·(cos θ_0, sin θ_0) ≤ 0``).
    Traced scenarios are skipped (use the ``collision_risk`` flags then).
    """
    leaves = jax.tree_util.tree_leaves(scenario)
    if any(isinstance(a, Tracer) for a in leaves):
        return
    # a concrete scenario closed over inside a jitted function: compute eagerly
    with jax.ensure_compile_time_eval():
        _validate_concrete(scenario, vehicle)


def _validate_concrete(scenario: Scenario, vehicle: VehicleParams) -> None:
    ego = np.asarray(scenario.ego)
    if ego.shape[-1:] != (3,):
        raise ValueError(f"scenario.ego must have a trailing dimension 3, got {ego.shape}")
    batched = ego.ndim == 2
    sc = scenario if batched else jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], scenario)
    mean = np.asarray(sc.target_mean)
    e = np.asarray(sc.ego)
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(mean))):
        raise ValueError("scenario has non-finite ego pose or target mean")
    ahead = (mean[:, 0] - e[:, 0]) * np.cos(e[:, 2]) + (mean[:, 1] - e[:, 1]) * np.sin(e[:, 2])
    if np.any(ahead <= 0):
        raise ValueError(f"target is behind the ego in scenario(s) {np.nonzero(ahead <= 0)[0].tolist()}")
    clear = np.asarray(_batch_clearances(sc.ego, sc.obstacles, vehicle))
    if np.any(clear <= 0):
        raise ValueError(f"ego starts in collision with an obstacle in scenario(s) {np.nonzero((clear <= 0).any(1))[0].tolist()}")


# ----------------------------------------------------------------------------- common pieces


def _init_state(method: str, scenario: Scenario, config: PlannerConfig, key, rho, d0) -> PlannerState:
    if not isinstance(config, PlannerConfig):
        raise ValueError(f"config must be a PlannerConfig, got {type(config).__name__}")
    validate_scenario(scenario, config.vehicle)
    if np.shape(scenario.ego) != (3,):
        raise ValueError(f"init takes one scenario (ego (3,)); vmap it for a batch, got ego {np.shape(scenario.ego)}")
    dtype = jnp.asarray(scenario.ego).dtype
    rho = jnp.asarray(config.rho if rho is None else rho, dtype)
    d0 = jnp.asarray(config.d0 if d0 is None else d0, dtype)
    for name, v in (("rho", rho), ("d0", d0)):
        if not isinstance(v, Tracer) and not np.isfinite(np.asarray(v)):
            raise ValueError(f"{name} must be finite")
    if not isinstance(rho, Tracer) and not np.asarray(rho) > 0:
        raise ValueError(f"rho must be positive, got {rho}")
    if not isinstance(d0, Tracer) and not np.asarray(d0) >= 0:
        raise ValueError(f"d0 must be ≥ 0, got {d0}")
    H, M = config.horizon, config.num_samples
    K = scenario.obstacles.yaw.shape[-1]
    u0 = jnp.array([config.initial_speed, 0.0], dtype)
    controls = jnp.tile(u0, (H, 1))
    states = kinematics.rollout(scenario.ego, controls, config.dt, config.vehicle)
    m = mpc.qp_sizes(method, H, M, K, len(config.occlusion_steps))[1] if method in mpc.METHODS_MPC else 0
    return PlannerState(
        rho=rho,
        d0=d0,
        key=key,
        controls=controls,
        states=states,
        u_prev=u0,
        omega=jnp.zeros((len(config.occlusion_steps), M), dtype),
        qp_y=jnp.zeros((m,), dtype),
        qp_rho=jnp.asarray(config.admm.rho, dtype),
        t=jnp.zeros((), jnp.int32),
        method=method,
        config=config,
    )


def _safety(pose0, u0, u_prev, obs: Observation, d0, config: PlannerConfig):
    """Apply the safety check; returns (control, collision_risk, planned clearance, next pose)."""
    veh = config.vehicle
    nxt = kinematics.step(pose0, u0, config.dt, veh)
    clear_next = mpc.ego_clearances(nxt, obs.obstacles, veh)
    clear_now = mpc.ego_clearances(pose0, obs.obstacles, veh)
    bound = jnp.minimum(d0 - config.safety_tol, clear_now - 1e-3)
    risk = jnp.any(clear_next < bound) | jnp.any(clear_now <= 0.0) | ~jnp.all(jnp.isfinite(u0))
    # Emergency stop: speed 0, but the steering still follows the plan (steering in place does not move
    # the car, θ' = v tan ψ / L), so that the next plan can start away from the box instead of deadlocking.
    steer = jnp.where(jnp.isfinite(u0[1]), u0[1], jnp.where(jnp.isfinite(u_prev[1]), u_prev[1], 0.0))
    u_safe = jnp.stack([jnp.zeros_like(u0[0]), steer])
    control = jnp.where(risk, u_safe, jnp.nan_to_num(u0))
    return control, risk, jnp.min(clear_next)


def _predicted_occlusion(p, samples, weights, obstacles):
    """Disc-model (shadow discs) C_occ at p (2,) and the closed-form ω (M,)."""
    centers, radii = ccp.shadow_discs(samples, obstacles)
    om = ccp.omega_update(p, samples, centers, radii)
    return jnp.sum(weights * (om > 0)), om


def _occlusion_over_steps(states, samples, weights, obstacles, steps):
    """C_occ (T,) and ω (T, M) at the occlusion steps ``steps`` (static tuple) of states (H+1, 3)."""
    idx = jnp.asarray(steps)
    return jax.vmap(lambda p: _predicted_occlusion(p, samples, weights, obstacles))(states[idx, :2])


# ----------------------------------------------------------------------------- MPC planners


def mpc_step_data(state: PlannerState, obs: Observation, samples, weights) -> mpc.StepData:
    """The :class:`croa_jax.mpc.StepData` of this step's first QP (nominal = shifted last solution)."""
    cfg = state.config
    U_nom = jnp.concatenate([state.controls[1:], state.controls[-1:]], axis=0)
    U_nom = kinematics.clip_controls(U_nom, cfg.vehicle)
    S_nom = kinematics.rollout(obs.ego, U_nom, cfg.dt, cfg.vehicle)
    wps = mpc.reference_waypoints(obs.ego, obs.target_mean, cfg.horizon, cfg.dt, cfg.ref_speed, cfg.standoff)
    _, omega = _occlusion_over_steps(S_nom, samples, weights, obs.obstacles, cfg.occlusion_steps)
    return mpc.StepData(
        pose0=obs.ego,
        u_prev=state.u_prev,
        nominal_states=S_nom,
        nominal_controls=U_nom,
        waypoints=wps,
        obstacles=obs.obstacles,
        target_mean=obs.target_mean,
        road_y=jnp.stack([obs.road.y_min, obs.road.y_max]).astype(obs.ego.dtype),
        samples=samples,
        weights=weights,
        omega_star=omega,
        rho=state.rho,
        d0=state.d0,
    )


def _draw(state: PlannerState, obs: Observation):
    key, sub = jax.random.split(state.key)
    samples, weights = sampling.sample_target(sub, obs.target_mean, obs.target_cov, state.config.num_samples)
    return key, samples.astype(obs.ego.dtype), weights.astype(obs.ego.dtype)


def _slack_guess(method, data: mpc.StepData, K):
    if method == "croa":
        return data.omega_star.reshape(-1)
    return jnp.zeros((mpc.num_slacks(method, data.samples.shape[0], K),), data.pose0.dtype)


def lane_candidate(pose0, u_prev, y_lane, config: PlannerConfig) -> jax.Array:
    """(H, 2) controls of a simple lane-tracking rollout at the reference speed towards lane ``y_lane``.

    Heading command ``θ_d = clip(−atan(k_y (y − y_lane)), ±heading_max)``,
    steering ``ψ = k_θ (θ_d − θ)``, both rate-limited (PF's controller).
    """
    veh = config.vehicle

    def body(carry, _):
        s, u_p = carry
        th_des = jnp.clip(-jnp.arctan(config.pf_gain_y * (s[1] - y_lane)), -config.heading_max, config.heading_max)
        psi = jnp.clip(config.pf_gain_theta * (th_des - s[2]), -veh.steer_max, veh.steer_max)
        u = kinematics.clip_control_rate(jnp.stack([jnp.full_like(psi, config.ref_speed), psi]), u_p, config.dt, veh)
        return (kinematics.step(s, u, config.dt, veh), u), u

    _, U = jax.lax.scan(body, (pose0, u_prev), None, length=config.horizon)
    return U


def candidate_cost(method: str, states: jax.Array, data: mpc.StepData, config: PlannerConfig, controls=None) -> jax.Array:
    """() objective of problem P (paper eq. 1) of a candidate trajectory, for picking the expansion point.

    ``C_occ + ρ (C_tar + penalty · (violation of d0 and of the road edges))``
    (the penalty scales with ρ like C_tar, so RDA's choice does not depend on ρ
    and CROA's tends to RDA's as ρ → ∞)
    with the method's own occlusion measure (CROA: disc/cone C_occ of eq. 6;
    OMPC: its line-of-sight cost; RDA: none) and its own collision model
    (exact box clearance; OMPC: discs).

    Args:
        method: static name. states: (H + 1, 3) candidate trajectory.
        data: this step's :class:`~croa_jax.mpc.StepData`. config: static.
        controls: optional (H, 2) controls (adds the speed term).
    """
    veh = config.vehicle
    w = jnp.array([1.0, 1.0, config.heading_weight], states.dtype)
    c_tar = jnp.sum(w[None, :] * (states[1:] - data.waypoints) ** 2)
    if controls is not None:
        c_tar = c_tar + config.speed_weight * jnp.sum((controls[:, 0] - config.ref_speed) ** 2)
    obstacles = data.obstacles
    if method == "ompc":
        r_ego = 0.5 * jnp.sqrt(veh.length**2 + veh.width**2)
        radii = jax.vmap(geometry.disc_radius)(obstacles)
        d = jnp.sqrt(jnp.sum((states[1:, None, :2] - obstacles.center[None, :, :2]) ** 2, -1))
        clear = d - radii[None] - r_ego
        G, h, active = mpc.los_rows(states[-1, :2], data.target_mean, obstacles)
        # value of the linearised row at its own expansion point = R_k − σ dist
        deficit = jnp.where(active, h - jnp.sum(G * states[-1, None, :2], -1), 0.0)
        occ = config.ompc_weight * jnp.sum(jnp.maximum(deficit, 0.0) / radii)
    else:
        clear = jax.vmap(lambda s: mpc.ego_clearances(s, obstacles, veh))(states[1:])
        if method == "croa":
            occ_t, _ = _occlusion_over_steps(states, data.samples, data.weights, obstacles, config.occlusion_steps)
            occ = jnp.mean(occ_t)
        else:
            occ = jnp.zeros((), states.dtype)
    half_w = 0.5 * veh.width + config.road_margin
    road = jnp.maximum(data.road_y[0] + half_w - states[1:, 1], 0.0) + jnp.maximum(states[1:, 1] - data.road_y[1] + half_w, 0.0)
    viol = jnp.sum(jnp.maximum(data.d0 - clear, 0.0)) + jnp.sum(road)
    return occ + data.rho * (c_tar + config.candidate_penalty * viol)


def dead_end(pose: jax.Array, u_prev: jax.Array, obstacles: Box, target_mean: jax.Array, d0: jax.Array,
             lane_centers: jax.Array, config: PlannerConfig) -> jax.Array:
    """Whether ``pose`` is a dead end: no lane-tracking escape keeps ``d0 / 2`` from the obstacles.

    From ``pose`` (with ``u_prev`` as the last control), one :func:`lane_candidate`
    rollout per lane runs over a further horizon; the pose is a dead end when
    every one of them comes closer than ``d0 / 2`` to some obstacle box
    (exact clearance, :func:`croa_jax.mpc.ego_clearances`) and the pose is more
    than ``standoff + 2`` m from the target mean (near the target, stopping is
    the goal). With ``v_min = 0`` (no reversing) and the road-aligned heading
    bound, an ego that has driven into such a pose stays there.

    Args:
        pose: (3,) ego pose. u_prev: (2,) last control.
        obstacles: K boxes (leading K). target_mean: (2,) target prior mean.
        d0: () safety distance. lane_centers: (NL,) lane centre y.
        config: static :class:`PlannerConfig`.

    Returns:
        () bool.
    """
    veh = config.vehicle
    U_esc = jax.vmap(lambda y: lane_candidate(pose, u_prev, y, config))(lane_centers)
    S_esc = jax.vmap(lambda U: kinematics.rollout(pose, U, config.dt, veh))(U_esc)
    clear = jax.vmap(lambda S: jnp.min(jax.vmap(lambda st: mpc.ego_clearances(st, obstacles, veh))(S[1:])))(S_esc)
    blocked = jnp.all(clear < 0.5 * d0)
    far = jnp.sqrt(jnp.sum((pose[:2] - target_mean) ** 2)) > config.standoff + 2.0
    return blocked & far


def select_nominal(method: str, data: mpc.StepData, lane_centers: jax.Array, config: PlannerConfig) -> mpc.StepData:
    """Pick the expansion point among the shifted last solution and one lane-tracking rollout per lane.

    CCP and the dual collision constraints are local (the paper's CCP
    converges to a local optimum of P_1 from its expansion point); scoring a
    few cheap candidate trajectories with :func:`candidate_cost` and expanding
    around the best one is a standard globalisation. All MPC planners use it
    with their own objective, so the comparison stays fair. With
    ``config.dead_end_penalty > 0`` a candidate whose end state is a
    :func:`dead_end` costs that much more (in units of ``C_occ``, a probability).
    """
    veh = config.vehicle
    U_lanes = jax.vmap(lambda y: lane_candidate(data.pose0, data.u_prev, y, config))(lane_centers)
    U_all = jnp.concatenate([data.nominal_controls[None], U_lanes], axis=0)  # (1 + NL, H, 2)
    S_all = jax.vmap(lambda U: kinematics.rollout(data.pose0, U, config.dt, veh))(U_all)
    costs = jax.vmap(lambda S, U: candidate_cost(method, S, data, config, U))(S_all, U_all)
    if config.dead_end_penalty > 0:
        trapped = jax.vmap(lambda S, U: dead_end(S[-1], U[-1], data.obstacles, data.target_mean, data.d0, lane_centers,
                                                 config))(S_all, U_all)
        costs = costs + config.dead_end_penalty * trapped.astype(costs.dtype)
    best = jnp.argmin(costs)
    S, U = S_all[best], U_all[best]
    _, omega = _occlusion_over_steps(S, data.samples, data.weights, data.obstacles, config.occlusion_steps)
    return data._replace(nominal_states=S, nominal_controls=U, omega_star=omega)


def qp_row_scale(method: str, horizon: int, num_samples: int, num_obstacles: int, config: PlannerConfig) -> np.ndarray:
    """Static ``rho_row_scale`` of the planner's QPs (see module docstring).

    Args:
        method: "croa", "rda" or "ompc" (static).
        horizon, num_samples, num_obstacles: H, M, K of the QP (static ints).
        config: the planner's :class:`PlannerConfig` (its ``occlusion_rho_scale``
            and ``occlusion_steps``).

    Returns:
        (m,) float64 numpy array: ``config.occlusion_rho_scale`` on the rows of
        :func:`croa_jax.mpc.occlusion_row_mask`, 1 elsewhere.
    """
    mask = mpc.occlusion_row_mask(method, horizon, num_samples, num_obstacles, len(config.occlusion_steps))
    return np.where(mask, float(config.occlusion_rho_scale), 1.0)


def qp_settings(method: str, horizon: int, num_samples: int, num_obstacles: int,
                config: PlannerConfig) -> admm_qp.ADMMSettings:
    """The ADMM settings the method's QPs are solved with, for the default backend.

    ``config.admm`` with its ``accelerator_overrides`` resolved; where it asks
    for column-compressed ``Âᵀ`` (``sparse_col_nnz > 0``, the default), ``sparse_col_nnz``
    and ``dense_columns`` are raised to the QP's structural bound
    (:func:`croa_jax.mpc.column_nnz_bound`, which depends on the obstacle count),
    so any ``sparse_col_nnz > 0`` is exact for every scene.

    Args:
        method: ``"croa"``, ``"rda"`` or ``"ompc"``.
        horizon, num_samples, num_obstacles: H, M and K of the QP (static).
        config: the planner configuration.

    Returns:
        The :class:`~croa_jax.admm_qp.ADMMSettings` to pass to ``solve_qp``.
    """
    settings = config.admm.for_backend()
    if settings.sparse_col_nnz > 0:
        d, k = mpc.column_nnz_bound(method, horizon, num_samples, num_obstacles, len(config.occlusion_steps))
        settings = dataclasses.replace(settings, sparse_col_nnz=max(int(settings.sparse_col_nnz), k),
                                       dense_columns=max(int(settings.dense_columns), d))
    compressed = settings.sparse_row_nnz or settings.sparse_col_nnz or (
        settings.tail_elimination and settings.tail_coupling_nnz)
    if compressed and config.structural_pattern and settings.sparsity_pattern is None:
        settings = dataclasses.replace(settings, sparsity_pattern=mpc.structural_pattern(
            method, horizon, num_samples, num_obstacles, tuple(config.occlusion_steps)))
    return settings


def _qp_and_init(method: str, d: mpc.StepData, y, rho_admm, config: PlannerConfig):
    """The QP around ``d``'s nominal and its warm start (nominal states and controls, slacks guessed)."""
    H, K = config.horizon, d.obstacles.yaw.shape[0]
    qp = mpc.build_qp(method, d, config)
    x0 = mpc.pack_solution(d.nominal_states[1:], d.nominal_controls, jnp.zeros((H,), d.pose0.dtype), _slack_guess(method, d, K))
    z0 = jnp.clip(qp.A @ x0, qp.l, qp.u)
    return qp, admm_qp.QPInit(x=x0, z=z0, y=y, rho=rho_admm)


def _mpc_iterate(method: str, data: mpc.StepData, qp_y, qp_rho, config: PlannerConfig):
    """Penalty-alternating iterations; returns (data at the final nominal, solution pieces)."""
    H = config.horizon
    K = data.obstacles.yaw.shape[0]
    veh = config.vehicle
    row_scale = qp_row_scale(method, H, data.samples.shape[0], K, config)
    num_tail = mpc.num_tail_variables(method, H, data.samples.shape[0], K, len(config.occlusion_steps))
    settings = qp_settings(method, H, data.samples.shape[0], K, config)

    def body(carry, _):
        d, y, rho_admm = carry
        qp, init = _qp_and_init(method, d, y, rho_admm, config)
        sol = admm_qp.solve_qp(*qp, settings=settings, init=init, rho_row_scale=row_scale, num_tail=num_tail)
        _, U, _, _ = mpc.split_solution(sol.x, H)
        ok = jnp.all(jnp.isfinite(sol.x))
        U = jnp.where(ok, kinematics.clip_controls(U, veh), d.nominal_controls)
        S = kinematics.rollout(d.pose0, U, config.dt, veh)
        _, omega = _occlusion_over_steps(S, d.samples, d.weights, d.obstacles, config.occlusion_steps)  # (b)
        d = d._replace(nominal_states=S, nominal_controls=U, omega_star=omega)
        y = jnp.where(ok, sol.y, y)
        return (d, y, jnp.where(ok, sol.rho, rho_admm)), (sol.status, sol.iterations)

    (data, y, rho_admm), (status, iters) = jax.lax.scan(body, (data, qp_y, qp_rho), None, length=config.outer_iterations)
    return data, y, rho_admm, status[-1], jnp.sum(iters)


def _make_mpc_step(method: str):
    def step(state: PlannerState, obs: Observation):
        cfg = state.config
        key, samples, weights = _draw(state, obs)
        data = mpc_step_data(state, obs, samples, weights)
        if cfg.candidates:
            data = select_nominal(method, data, obs.road.lane_centers.astype(obs.ego.dtype), cfg)
        data, y, rho_admm, status, iters = _mpc_iterate(method, data, state.qp_y, state.qp_rho, cfg)
        U, S = data.nominal_controls, data.nominal_states
        u0 = kinematics.clip_control_rate(U[0], state.u_prev, cfg.dt, cfg.vehicle)
        control, risk, clear = _safety(obs.ego, u0, state.u_prev, obs, state.d0, cfg)
        occ, _ = _predicted_occlusion(S[-1, :2], samples, weights, obs.obstacles)
        new_state = state.replace(
            key=key,
            controls=U.at[0].set(control),
            states=S,
            u_prev=control,
            omega=data.omega_star,
            qp_y=y,
            qp_rho=rho_admm,
            t=state.t + 1,
        )
        info = StepInfo(
            collision_risk=risk,
            planned_clearance=clear,
            qp_status=status.astype(jnp.int32),
            qp_iterations=iters.astype(jnp.int32),
            predicted_occlusion=occ,
            planned_states=S,
        )
        return control, new_state, info

    return step


def planning_problem(state: PlannerState, obs: Observation) -> tuple[mpc.QPData, admm_qp.QPInit]:
    """The first QP that ``step(state, obs)`` would solve and its warm start (for inspection,
    reference tests and benchmarks).

    Same samples, same expansion point (:func:`select_nominal` when
    ``config.candidates``), same :class:`~croa_jax.admm_qp.QPInit` as the
    step; the step solves it with ``settings=qp_settings(...)``,
    ``rho_row_scale=qp_row_scale(...)`` and
    ``num_tail=mpc.num_tail_variables(...)`` (the slacks the default settings
    eliminate from the iteration's solve; without it the same QP is solved
    with the full inverse, rounded differently).
    """
    if state.method not in mpc.METHODS_MPC:
        raise ValueError(f"planner {state.method!r} does not solve a QP")
    cfg = state.config
    _, samples, weights = _draw(state, obs)
    data = mpc_step_data(state, obs, samples, weights)
    if cfg.candidates:
        data = select_nominal(state.method, data, obs.road.lane_centers.astype(obs.ego.dtype), cfg)
    return _qp_and_init(state.method, data, state.qp_y, state.qp_rho, cfg)


def planning_qp(state: PlannerState, obs: Observation) -> mpc.QPData:
    """The first QP that ``step(state, obs)`` would solve (:func:`planning_problem` without the warm start)."""
    return planning_problem(state, obs)[0]


# ----------------------------------------------------------------------------- PF


def _pf_step(state: PlannerState, obs: Observation):
    cfg = state.config
    veh = cfg.vehicle
    pose = obs.ego
    lanes = obs.road.lane_centers
    y_ref = lanes[jnp.argmin(jnp.abs(lanes - pose[1]))]
    # lane keeping: heading towards the lane centre line
    theta_des = -jnp.arctan(cfg.pf_gain_y * (pose[1] - y_ref))
    psi = jnp.clip(cfg.pf_gain_theta * (theta_des - pose[2]), -veh.steer_max, veh.steer_max)
    # gap to the nearest obstacle ahead in the lane corridor
    obs_xy = obs.obstacles.center[:, :2]
    c, s = jnp.cos(obs.obstacles.yaw), jnp.sin(obs.obstacles.yaw)
    half_l = 0.5 * obs.obstacles.size[:, 0]
    half_w = 0.5 * obs.obstacles.size[:, 1]
    ext_x = jnp.abs(c) * half_l + jnp.abs(s) * half_w
    ext_y = jnp.abs(s) * half_l + jnp.abs(c) * half_w
    in_lane = jnp.abs(obs_xy[:, 1] - pose[1]) < ext_y + 0.5 * veh.width + state.d0
    gap = obs_xy[:, 0] - ext_x - (pose[0] + 0.5 * veh.length) - state.d0
    ahead = obs_xy[:, 0] > pose[0]
    gap_obs = jnp.min(jnp.where(in_lane & ahead, gap, jnp.inf))
    gap_tgt = jnp.sqrt(jnp.sum((obs.target_mean - pose[:2]) ** 2)) - cfg.standoff
    gap_min = jnp.maximum(jnp.minimum(gap_obs, gap_tgt), 0.0)
    v_des = jnp.minimum(cfg.ref_speed, jnp.sqrt(2.0 * cfg.pf_decel * gap_min))
    u0 = kinematics.clip_control_rate(jnp.stack([v_des, psi]).astype(pose.dtype), state.u_prev, cfg.dt, veh)
    control, risk, clear = _safety(pose, u0, state.u_prev, obs, state.d0, cfg)
    plan = kinematics.rollout(pose, jnp.tile(control, (cfg.horizon, 1)), cfg.dt, veh)
    new_state = state.replace(controls=jnp.tile(control, (cfg.horizon, 1)), states=plan, u_prev=control, t=state.t + 1)
    info = StepInfo(
        collision_risk=risk,
        planned_clearance=clear,
        qp_status=jnp.zeros((), jnp.int32),
        qp_iterations=jnp.zeros((), jnp.int32),
        predicted_occlusion=jnp.zeros((), pose.dtype),
        planned_states=plan,
    )
    return control, new_state, info


# ----------------------------------------------------------------------------- registry


def _make_init(method: str):
    def init(scenario: Scenario, config: PlannerConfig, *, key: jax.Array, rho=None, d0=None) -> PlannerState:
        """Initial :class:`PlannerState` for one scenario (see module docstring)."""
        return _init_state(method, scenario, config, key, rho, d0)

    return init


_REGISTRY: dict[str, Planner] = {
    "croa": Planner("croa", _make_init("croa"), _make_mpc_step("croa")),
    "rda": Planner("rda", _make_init("rda"), _make_mpc_step("rda")),
    "ompc": Planner("ompc", _make_init("ompc"), _make_mpc_step("ompc")),
    "pf": Planner("pf", _make_init("pf"), _pf_step),
}


def register_planner(planner: Planner) -> None:
    """Add a planner to the registry (name must be new)."""
    if planner.name in _REGISTRY:
        raise ValueError(f"planner {planner.name!r} already registered")
    _REGISTRY[planner.name] = planner


def get_planner(name: str) -> Planner:
    """The registered :class:`Planner` ``name`` ("croa", "rda", "ompc", "pf")."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown planner {name!r}; available: {', '.join(list_planners())}")
    return _REGISTRY[name]


def list_planners() -> list[str]:
    """Names of the registered planners."""
    return list(_REGISTRY)
