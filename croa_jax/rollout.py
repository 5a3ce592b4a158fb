"""Closed-loop simulation of a planner over a batch of scenarios (issue 4; SPEC §9 protocol).

Notation: a simulation *tick* lasts ``sim_dt`` (0.1 s, the lidar rate); the
planner replans every ``n_sub = round(Δt / sim_dt)`` ticks (3 for Δt = 0.3 s)
and its first control is held (zero-order hold) over those ticks, each tick
integrated by :func:`croa_jax.kinematics.step` with ``sim_dt``. A run has a
fixed number ``T = n_plan · n_sub`` of ticks covering ``time_limit`` (20 s);
after termination (target reached) the ego is frozen and the remaining ticks
are masked out (``active = False``).

Per tick, :class:`Records` hold the pose, the applied control, the exact
clearance (:func:`croa_jax.mpc.box_clearance`) from the ego box to every
obstacle box and to the target box, and the target's visibility from the
lidar at the ego centre: the fraction of ``num_target_points`` points spread
evenly on the target footprint's boundary whose segment to the lidar meets no
obstacle box (the exact test, :func:`croa_jax.geometry.segment_intersects_box`;
the target's own body is not counted as an occluder). A tick is *occluded*
when that fraction is below ``visibility_threshold`` (default 0.2: the
lidar detector needs ≥ 10 points, a small part of the body, SPEC §8).

Reached: the ego centre within ``reach_distance`` of the target box centre.
A run also ends when the ego has stood still for ``stuck_time`` (3 s). A run
is *stuck* when it never reaches the target (stood still, or the time limit);
a *collision* is any active tick with clearance ≤ 0 to any box.

Batching: :func:`simulate` runs B scenarios in one ``jax.jit``, either as
``jax.vmap(simulate_one)`` or as ``jax.lax.map`` over the runs (the default
on XLA:CPU, where it is several times faster; see its ``batch`` argument).

Perception is pluggable: ``perceive(key, scenario, pose) -> Observation``;
:func:`oracle_perception` returns the ground-truth boxes and the scenario's
prior (the lidar + detector pipeline plugs in behind the same type).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from croa_jax import geometry, kinematics, mpc
from croa_jax.planner import Observation, Planner, PlannerConfig, StepInfo, oracle_observation, validate_scenario
from croa_jax.types import Box, Scenario


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static closed-loop settings.

    Attributes:
        sim_dt: simulation tick (s), the lidar period.
        time_limit: run length (s).
        reach_distance: reached when the ego centre is this close (m) to the target centre.
        num_target_points: points on the target footprint boundary for visibility.
        visibility_threshold: occluded when the visible fraction is below this.
        stuck_time: a run also ends (stuck) after the ego has stood still
            (applied speed < 0.05 m/s) for this long (s); 0 disables it.
    """

    sim_dt: float = 0.1
    time_limit: float = 20.0
    reach_distance: float = 10.0
    num_target_points: int = 24
    visibility_threshold: float = 0.2
    stuck_time: float = 3.0

    def __post_init__(self):
        if not (self.sim_dt > 0 and self.time_limit > 0 and self.reach_distance > 0):
            raise ValueError("sim_dt, time_limit and reach_distance must be positive")
        if int(self.num_target_points) != self.num_target_points or self.num_target_points < 4:
            raise ValueError("num_target_points must be an int ≥ 4")
        if not 0 < self.visibility_threshold <= 1:
            raise ValueError("visibility_threshold must lie in (0, 1]")


@struct.dataclass
class Records:
    """Per-tick records of closed-loop runs (leading B when batched).

    Attributes:
        pose: (T, 3) ego pose at the start of each tick.
        control: (T, 2) control applied during the tick.
        clearance: (T, K + 1) exact clearance to each obstacle and (last) the target.
        visible_fraction: (T,) fraction of target boundary points in view.
        occluded: (T,) bool, visible_fraction < threshold.
        active: (T,) bool, tick before termination.
        replan: (T,) bool, a planner step happened at this tick.
        collision_risk: (T,) bool, the safety check fired at this tick's plan.
        reached: () bool, the target was reached within the time limit.
        time_to_target: () seconds until reached (time_limit if never).
        sim_dt: static tick length.
    """

    pose: jax.Array
    control: jax.Array
    clearance: jax.Array
    visible_fraction: jax.Array
    occluded: jax.Array
    active: jax.Array
    replan: jax.Array
    collision_risk: jax.Array
    reached: jax.Array
    time_to_target: jax.Array
    sim_dt: float = struct.field(pytree_node=False, default=0.1)


def oracle_perception(key: jax.Array, scenario: Scenario, pose: jax.Array) -> Observation:
    """Ground-truth perception: true obstacle boxes and the scenario's target prior (key unused)."""
    del key
    return oracle_observation(scenario, pose)


def target_points(target: Box, num: int) -> jax.Array:
    """(num, 2) points evenly spaced along the target footprint's boundary (perimeter)."""
    v = geometry.box_vertices(target)
    edges = jnp.roll(v, -1, axis=0) - v
    lengths = jnp.sqrt(jnp.sum(edges**2, axis=1))
    cum = jnp.concatenate([jnp.zeros((1,), v.dtype), jnp.cumsum(lengths)])
    s = (jnp.arange(num, dtype=v.dtype) + 0.5) / num * cum[-1]
    idx = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, 3)
    t = (s - cum[idx]) / lengths[idx]
    return v[idx] + t[:, None] * edges[idx]


def visible_fraction(pose: jax.Array, target: Box, obstacles: Box, num: int) -> jax.Array:
    """() fraction of target boundary points whose segment from the ego centre misses every obstacle."""
    pts = target_points(target, num)
    hit = jax.vmap(lambda z: jnp.any(jax.vmap(lambda b: geometry.segment_intersects_box(pose[:2], z, b))(obstacles)))(pts)
    return jnp.mean(1.0 - hit.astype(pose.dtype))


def _all_boxes(scenario: Scenario) -> Box:
    return jax.tree_util.tree_map(lambda o, t: jnp.concatenate([o, t[None]], axis=0), scenario.obstacles, scenario.target)


def simulate_one(
    planner: Planner,
    scenario: Scenario,
    config: PlannerConfig,
    key: jax.Array,
    rho=None,
    d0=None,
    perceive: Callable = oracle_perception,
    sim: SimConfig = SimConfig(),
) -> tuple[Records, StepInfo]:
    """Closed loop for ONE scenario (jit/vmap-able; see :func:`simulate` for a batch).

    Args:
        planner: from :func:`croa_jax.planner.get_planner`.
        scenario: one scenario (no batch dimension).
        config: static planner config.
        key: PRNG key (planner samples and perception).
        rho, d0: () traced ρ and d0 (defaults from ``config``).
        perceive: ``(key, scenario, pose) -> Observation``.
        sim: static :class:`SimConfig`.

    Returns:
        (:class:`Records` with T ticks, :class:`StepInfo` per plan step, leading n_plan).
    """
    n_sub = int(round(config.dt / sim.sim_dt))
    if n_sub < 1 or abs(n_sub * sim.sim_dt - config.dt) > 1e-9:
        raise ValueError(f"planner dt {config.dt} must be a multiple of sim_dt {sim.sim_dt}")
    n_plan = int(np.ceil(sim.time_limit / config.dt - 1e-9))
    k_plan, k_perc = jax.random.split(key)
    state = planner.init(scenario, config, key=k_plan, rho=rho, d0=d0)
    boxes = _all_boxes(scenario)
    veh = config.vehicle
    target_xy = scenario.target.center[:2]

    stuck_ticks = int(round(sim.stuck_time / sim.sim_dt)) if sim.stuck_time > 0 else n_plan * n_sub + 1

    def tick(carry, j):
        pose, control, done, t_reach, t_idx, still = carry
        clear = jax.vmap(lambda b: mpc.box_clearance(geometry.ego_box(pose, veh), b))(boxes)
        vis = visible_fraction(pose, scenario.target, scenario.obstacles, sim.num_target_points)
        active = ~done
        applied = jnp.where(done, jnp.zeros_like(control), control)
        rec = (pose, applied, clear, vis, vis < sim.visibility_threshold, active)
        new_pose = jnp.where(done, pose, kinematics.step(pose, applied, sim.sim_dt, veh))
        reached_now = jnp.sqrt(jnp.sum((new_pose[:2] - target_xy) ** 2)) <= sim.reach_distance
        t_reach = jnp.where(~done & reached_now, (t_idx + 1) * sim.sim_dt, t_reach)
        still = jnp.where(jnp.abs(applied[0]) < 0.05, still + 1, 0)
        done = done | reached_now | (still >= stuck_ticks)
        return (new_pose, control, done, t_reach, t_idx + 1, still), rec

    def plan_step(carry, i):
        pose, pstate, done, t_reach, t_idx, still, kp = carry
        kp, ko = jax.random.split(kp)
        obs = perceive(ko, scenario, pose)
        control, new_pstate, info = planner.step(pstate, obs)
        # after termination the planner state is frozen too (masking)
        pstate = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), pstate, new_pstate)
        (pose, _, done_new, t_reach, t_idx, still), recs = jax.lax.scan(
            tick, (pose, control, done, t_reach, t_idx, still), jnp.arange(n_sub)
        )
        risk = jnp.zeros((n_sub,), bool).at[0].set(info.collision_risk & ~done)
        replan = jnp.zeros((n_sub,), bool).at[0].set(~done)
        return (pose, pstate, done_new, t_reach, t_idx, still, kp), (recs, risk, replan, info)

    dtype = jnp.asarray(scenario.ego).dtype
    reached0 = jnp.sqrt(jnp.sum((scenario.ego[:2] - target_xy) ** 2)) <= sim.reach_distance
    init = (
        jnp.asarray(scenario.ego),
        state,
        reached0,
        jnp.where(reached0, 0.0, sim.time_limit).astype(dtype),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        k_perc,
    )
    (_, _, _, t_reach, _, _, _), (recs, risk, replan, info) = jax.lax.scan(plan_step, init, jnp.arange(n_plan))
    flat = lambda a: a.reshape((n_plan * n_sub,) + a.shape[2:])  # noqa: E731
    pose, control, clear, vis, occ, active = (flat(a) for a in recs)
    records = Records(
        pose=pose,
        control=control,
        clearance=clear,
        visible_fraction=vis,
        occluded=occ,
        active=active,
        replan=flat(replan),
        collision_risk=flat(risk),
        reached=t_reach < sim.time_limit - 0.5 * sim.sim_dt,
        time_to_target=t_reach,
        sim_dt=sim.sim_dt,
    )
    return records, info


def simulate(
    planner: Planner,
    scenarios: Scenario,
    config: PlannerConfig,
    key: jax.Array,
    *,
    rho=None,
    d0=None,
    perceive: Callable = oracle_perception,
    sim: SimConfig = SimConfig(),
    validate: bool = True,
    batch: str = "auto",
) -> tuple[Records, StepInfo]:
    """Closed loop for a batch of B scenarios: one ``jax.jit`` of a batched :func:`simulate_one`.

    Args:
        planner: a :class:`~croa_jax.planner.Planner`.
        scenarios: batched scenario (leading B on every leaf).
        config: static planner config.
        key: PRNG key, split into B per-run keys, or (B, 2) per-run keys.
        rho, d0: () or (B,) ρ and d0 (traced; defaults from ``config``).
        perceive: perception function (static, hashable).
        sim: static :class:`SimConfig`.
        validate: check the scenarios eagerly (ego in collision / target behind
            → ``ValueError``).
        batch: how the B runs are batched inside the jit: ``"vmap"``
            (``jax.vmap(simulate_one)``), ``"map"`` (``jax.lax.map``: one run
            after the other) or ``"auto"`` (default: ``"map"`` on the CPU
            backend, ``"vmap"`` on accelerators). On XLA:CPU ``"map"`` is much
            faster for the MPC planners (CROA, B = 8, 20 s runs on the 2-core
            CPU: 3.0 s instead of 13.4 s per call, compile 32 s instead of
            52 s): a vmapped ADMM ``while_loop`` runs every problem until the
            slowest one has converged, and batched small matrix products lower
            poorly there. Each run's result does not depend on the other runs
            of its batch with either strategy; the two strategies agree to
            float rounding, which a closed loop can amplify over many steps.

    Returns:
        (:class:`Records`, :class:`StepInfo`) with a leading B.
    """
    if np.ndim(scenarios.ego) != 2:
        raise ValueError(f"simulate takes a batched scenario (ego (B, 3)), got ego {np.shape(scenarios.ego)}")
    if validate:
        validate_scenario(scenarios, config.vehicle)
    B = np.shape(scenarios.ego)[0]
    dtype = jnp.asarray(scenarios.ego).dtype
    rho = jnp.broadcast_to(jnp.asarray(config.rho if rho is None else rho, dtype), (B,))
    d0 = jnp.broadcast_to(jnp.asarray(config.d0 if d0 is None else d0, dtype), (B,))
    keys = key if np.shape(key) == (B, 2) else jax.random.split(key, B)
    if batch not in BATCH_STRATEGIES:
        raise ValueError(f"batch must be one of {', '.join(BATCH_STRATEGIES)}, got {batch!r}")
    if batch == "auto":
        batch = "map" if jax.default_backend() == "cpu" else "vmap"
    return _simulate_batch(planner, config, perceive, sim, batch)(scenarios, keys, rho, d0)


BATCH_STRATEGIES = ("auto", "vmap", "map")
_CACHE: dict = {}


def _simulate_batch(planner, config, perceive, sim, batch="vmap"):
    """Cached ``jit(vmap(simulate_one))`` or ``jit(lax.map(simulate_one))`` for one static setting."""
    k = (planner.name, config, perceive, sim, batch)
    if k not in _CACHE:
        fn = lambda sc, key, rho, d0: simulate_one(planner, sc, config, key, rho, d0, perceive, sim)  # noqa: E731
        if batch == "vmap":
            _CACHE[k] = jax.jit(jax.vmap(fn))
        else:
            _CACHE[k] = jax.jit(lambda sc, key, rho, d0: jax.lax.map(lambda a: fn(*a), (sc, key, rho, d0)))
    return _CACHE[k]


# ----------------------------------------------------------------------------- metrics


def run_metrics(records: Records) -> dict[str, np.ndarray]:
    """Per-run metrics (NumPy arrays of shape (B,)) from batched :class:`Records`.

    Keys: occlusion_ratio (occluded active ticks / active ticks), collision
    (any active tick with clearance ≤ 0), stuck (never reached),
    time_to_target (s; time_limit if never reached), min_clearance (m),
    collision_risk_steps (count of safety-check fallbacks).
    """
    active = np.asarray(records.active)
    occ = np.asarray(records.occluded) & active
    n_act = np.maximum(active.sum(-1), 1)
    clear = np.asarray(records.clearance).min(-1)
    min_clear = np.where(active, clear, np.inf).min(-1)
    return {
        "occlusion_ratio": occ.sum(-1) / n_act,
        "occluded_ticks": occ.sum(-1),
        "active_ticks": active.sum(-1),
        "collision": min_clear <= 0.0,
        "stuck": ~np.asarray(records.reached),
        "time_to_target": np.asarray(records.time_to_target),
        "min_clearance": min_clear,
        "collision_risk_steps": (np.asarray(records.collision_risk) & active).sum(-1),
    }


def bootstrap_ci(key: jax.Array, values, num: int = 2000, level: float = 0.95, paired_with=None,
                 denominators=None) -> tuple[float, float]:
    """Percentile bootstrap CI over runs of the mean of ``values`` (B,), of ``values − paired_with``, or
    of the pooled ratio ``Σ values / Σ denominators``.

    Args:
        key: PRNG key for the resampling (explicit).
        values: (B,) per-run values (the numerators of a pooled ratio).
        num: bootstrap resamples.
        level: confidence level.
        paired_with: optional (B,) values of the same runs for a paired difference.
        denominators: optional (B,) per-run denominators: the statistic is then the pooled ratio of
            each resample (a run's numerator and denominator drawn together; a cluster bootstrap).

    Returns:
        (low, high).
    """
    v = np.asarray(values, dtype=float)
    if paired_with is not None:
        if denominators is not None:
            raise ValueError("bootstrap_ci: give paired_with or denominators, not both")
        v = v - np.asarray(paired_with, dtype=float)
    if denominators is not None and np.shape(denominators) != v.shape:
        raise ValueError(f"bootstrap_ci: denominators {np.shape(denominators)} do not match values {v.shape}")
    if v.size == 0:
        return (float("nan"), float("nan"))
    idx = np.asarray(jax.random.randint(key, (num, v.size), 0, v.size))
    if denominators is None:
        means = v[idx].mean(axis=1)
    else:
        means = v[idx].sum(axis=1) / np.maximum(np.asarray(denominators, dtype=float)[idx].sum(axis=1), 1e-300)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def summarize(records: Records, key: jax.Array) -> dict:
    """Summary of one method's batched runs, with 95 % bootstrap CIs over runs.

    Args:
        records: batched :class:`Records` (leading B).
        key: PRNG key of the bootstrap.

    Returns:
        dict with runs, occlusion_ratio (pooled: occluded ticks / ticks) and its _ci (the pooled
        ratio's, runs resampled), occlusion_ratio_mean (per-run mean) and its _mean_ci, collisions (runs),
        stuck_runs, time_to_target (mean over reached runs) and its _ci,
        collision_risk_steps.
    """
    m = run_metrics(records)
    k1, k2 = jax.random.split(key)
    reached = ~m["stuck"]
    ttt = m["time_to_target"][reached]
    return {
        "runs": int(m["stuck"].size),
        "occlusion_ratio": float(m["occluded_ticks"].sum() / max(m["active_ticks"].sum(), 1)),
        "occlusion_ratio_ci": bootstrap_ci(jax.random.fold_in(key, 2), m["occluded_ticks"],
                                           denominators=m["active_ticks"]),
        "occlusion_ratio_mean": float(m["occlusion_ratio"].mean()),
        "occlusion_ratio_mean_ci": bootstrap_ci(k1, m["occlusion_ratio"]),
        "collisions": int(m["collision"].sum()),
        "stuck_runs": int(m["stuck"].sum()),
        "time_to_target": float(ttt.mean()) if ttt.size else None,
        "time_to_target_ci": bootstrap_ci(k2, ttt) if ttt.size else None,
        "min_clearance": float(m["min_clearance"].min()),
        "collision_risk_steps": int(m["collision_risk_steps"].sum()),
    }
