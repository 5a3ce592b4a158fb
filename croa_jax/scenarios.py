"""Scenario registry and the paper's multi-lane layout (SPEC §9, paper Sec. IV).

Notation: a scenario holds the ego's initial pose ``s_0 = (x, y, θ)``, the
target box, ``K`` parked obstacle boxes, the target prior ``N(μ, Σ)`` and the
road (``types.Scenario``). A *generator* is a function
``(key, batch_size) -> Scenario`` whose leaves all carry a leading ``B =
batch_size``; it is jit-able in the key with ``batch_size`` static
(``jax.jit(gen, static_argnums=1)``) and built from a per-scenario function
batched with ``jax.vmap``.

The ``"multilane"`` layout (Town04-like, SPEC §9). The road runs along +x with
four 3.5 m lanes centred at y = −3.5, 0, 3.5, 7 (lane 0 … lane 3; edges at
y = −5.25 and 8.75). Nominal positions (x, y), all yaws 0 (parked along the
road):

* ego (Tesla Model 3, 4.69 × 1.85 × 1.45, ``VehicleParams`` defaults):
  (0, 0) in lane 1, heading +x;
* target (Audi A2, 3.8 × 1.7 × 1.5): (50, 0), parked in the ego lane;
* obstacles (Nissan Patrol, 5.1 × 2.0 × 1.9), K = 6:

  - O0 (42, 0): parked in the ego lane before the target. From the start,
    and all the way along the ego lane until the ego passes O0, it hides the
    target.
  - O1 (42, 3.5): parked in lane 2 right beside O0, leaving a narrow 1.5 m
    gap between the two (paper Sec. IV: "the narrow occlusion-free path
    between two close obstacles"). The sight lines target → gap form a thin
    band that reaches the upper half of lane 2 (y ≈ 5) at x ≈ 23–28 and
    lane 3 at x ≈ 12–20: an occlusion-aware planner that moves left early
    sees the target from about 25 m away.
  - O2 (16, −3.5), O5 (28, −3.5): clutter in lane 0. Passing O0 on the
    right (y ≈ −3, a shift of 3 m) is shorter than passing the pair on the
    left (y ≳ 6.4), but from there the target stays hidden behind O0 until
    x ≈ 31–35.
  - O3 (12, 3.5): clutter in lane 2; O4 (6, 7): clutter in lane 3.

Why the two close obstacles stand side by side (in adjacent lanes) and not
end to end in one lane: a sight line through a 1.5 m end-to-end gap between
two 2 m wide cars must cross the lane at more than 53° (|dx/dy| ≤ 0.75), so
it would only ever reach ego positions within a few metres of the target's
x. The side-by-side gap is a 5.1 m long, 1.5 m wide corridor along the road,
which gives the long, narrow view band described above. The band exists for
the exact (box) occlusion model and for discs up to R ≈ 1.5 m; the enclosing
discs of ``geometry.disc_radius`` (R ≈ 2.74 m) overlap and close it (see
``sampling.obstacle_radii``).

Randomisation (SPEC §9: "each vehicle's position varies by ±2 m in x and y
per run"). Every vehicle's x gets an independent uniform offset in [−j, j]
(j = 2 m for "multilane"); the y offsets are uniform too, in ranges that stay
inside [−j, j] but are narrower for three vehicles, and draws are rejected
under two conditions. The departures from a plain independent ±2 m jitter
and their reasons:

* **Target hidden behind O0 from the ego lane.** With independent ±2 m y
  offsets the target (1.7 m wide) and O0 (2.0 m wide) are laterally
  misaligned by up to 4 m, and O0 is often not on the ego lane centre line
  at all: over 1,000 draws of the plain jitter the target was visible
  (exact test, ≥ 20 % of its outline, :func:`croa_jax.rollout.visible_fraction`)
  from the lane-1 centre line at the ego's start x in 76 % of the draws, and
  from somewhere on the centre line before O0 in 84 %. A car that follows
  its lane then sees the target, whereas the paper's scene hides it (PF:
  97.1 % occlusion, "PF brakes behind the obstacle"). The fix keeps the
  premise exactly: O0's y offset is drawn in [−W_O/2, W_O/2] = [−1, 1] m, so
  O0's footprint always covers the lane-1 centre line y = 0, and the
  target's y is O0's y plus an offset in [−(W_O − W_T)/2, (W_O − W_T)/2] =
  [−0.15, 0.15] m, so the target's footprint lies laterally within O0's.
  Then every segment from a point of the lane centre line behind O0 to any
  point of the target stays within O0's y-range (both ends do; convexity)
  and must cross O0's x-extent: the target is hidden from the whole lane
  centre line up to O0 (exact, not a probabilistic statement; tested with
  shapely). Only the lane *centre line* is guaranteed: an ego that starts
  off-centre, or moves sideways, can see the target, as in the paper ("under
  random variations of scenarios, the PF scheme may partially observe the
  target").
* **The ego starts in its lane.** The ego's y offset is truncated to
  ±(lane_width/2 − 0.05) = ±1.7 m, so that the nearest lane centre at the
  start is lane 1's (PF and the candidate lanes follow the nearest lane; with
  ±2 m the ego started nearer lane 0's or lane 2's centre in 12 % of draws).
* **The road stays passable.** O2 (lane 0) and O3 (lane 2) stand side by
  side at x ≈ 12–18; with ±2 m y offsets they left less than the ego width
  plus 2·d0 (1.85 + 2 m) between them in 40 % of draws and less than the
  ego width in 4 % (the road closed for every planner). Draws whose lane-1
  corridor between O2's top edge and O3's bottom edge is narrower than
  ``CORRIDOR_MIN_WIDTH`` = W_ego + 2·d0 = 3.85 m (d0 = 1 m, the paper's
  safety distance) are rejected, whenever the two cars' x-ranges are less
  than L_ego + 2·d0 apart (always, for this layout's jitter).

The other y offsets are drawn uniformly from the part of [−j, j] that keeps
the box on the road (a truncation that only matters for cars in the outer
lanes). Draws with two overlapping boxes (``geometry.boxes_overlap``, touching
counts) or a closed corridor are rejected with a fixed-shape scheme:
``num_candidates`` whole-scene candidates are drawn per scenario and the first
valid one is kept, so the result is distributed as the jitter conditioned on
validity. A single candidate is valid with probability ≈ 0.47, so with the
default 48 candidates every one fails with probability below 1e-12; then
the nominal layout, which is valid, is used. The target prior mean is the
target box centre (no extra noise) and the covariance is
``diag(σ_x², σ_y²)`` with ``σ² = 1 m²`` by default.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax import geometry
from croa_jax.types import Box, Road, Scenario, VehicleParams, Tracer

Generator = Callable[[jax.Array, int], Scenario]

LANE_WIDTH = 3.5
LANE_CENTERS = (-3.5, 0.0, 3.5, 7.0)
ROAD_Y_MIN = LANE_CENTERS[0] - 0.5 * LANE_WIDTH
ROAD_Y_MAX = LANE_CENTERS[-1] + 0.5 * LANE_WIDTH

EGO_SIZE = tuple(VehicleParams().size.tolist())  # Tesla Model 3
TARGET_SIZE = (3.8, 1.7, 1.5)  # Audi A2
OBSTACLE_SIZE = (5.1, 2.0, 1.9)  # Nissan Patrol

MULTILANE_EGO_XY = (0.0, 0.0)
MULTILANE_TARGET_XY = (50.0, 0.0)
MULTILANE_OBSTACLES_XY = (
    (42.0, 0.0),  # O0: ego lane, before the target
    (42.0, 3.5),  # O1: lane 2 beside O0 (1.5 m gap between the two)
    (16.0, -3.5),  # O2: clutter, lane 0
    (12.0, 3.5),  # O3: clutter, lane 2
    (6.0, 7.0),  # O4: clutter, lane 3
    (28.0, -3.5),  # O5: clutter, lane 0
)
MULTILANE_JITTER = 2.0
SAFETY_DISTANCE = 1.0  # d0 of the paper (m), for the corridor rule
CORRIDOR_MIN_WIDTH = EGO_SIZE[1] + 2.0 * SAFETY_DISTANCE  # 3.85 m
EGO_LANE_MARGIN = 0.05  # the ego's centre stays this far inside its lane
# y-jitter half widths that differ from MULTILANE_JITTER (vehicle row -> metres; rows: 0 ego, 1 target, 2.. obstacles)
MULTILANE_Y_JITTER = {
    0: 0.5 * LANE_WIDTH - EGO_LANE_MARGIN,  # ego centre stays in lane 1
    2: 0.5 * OBSTACLE_SIZE[1],  # O0 covers the lane-1 centre line
}
MULTILANE_TARGET_ANCHOR = 0  # the target's y follows O0's ...
MULTILANE_TARGET_REL_Y = 0.5 * (OBSTACLE_SIZE[1] - TARGET_SIZE[1])  # ... within ±0.15 m: laterally inside O0
MULTILANE_CORRIDORS = ((2, 3),)  # (lower, upper) obstacle pairs that must leave CORRIDOR_MIN_WIDTH: O2 / O3
ONE_OBSTACLE_EGO_XY = (0.0, 0.0)
ONE_OBSTACLE_TARGET_XY = (50.0, 0.0)
ONE_OBSTACLE_OBSTACLES_XY = ((25.0, 0.0),)
ONE_OBSTACLE_JITTER = 0.5
DEFAULT_NUM_CANDIDATES = 48

_REGISTRY: dict[str, Generator] = {}


# ----------------------------------------------------------------------------- registry


def register_scenario(name: str, generator: Generator) -> None:
    """Register a scenario generator ``(key, batch_size) -> Scenario`` under ``name``.

    Raises:
        ValueError: if ``name`` is not a non-empty string, ``generator`` is not
            callable, or the name is already taken.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"scenario name must be a non-empty string, got {name!r}")
    if not callable(generator):
        raise ValueError(f"scenario generator for {name!r} must be callable")
    if name in _REGISTRY:
        raise ValueError(f"scenario {name!r} is already registered")
    _REGISTRY[name] = generator


def get_scenario(name: str) -> Generator:
    """The generator ``(key, batch_size) -> Scenario`` (batched) registered as ``name``.

    Raises:
        ValueError: for an unknown name (the message lists the known ones).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown scenario {name!r}; known scenarios: {', '.join(list_scenarios())}")
    return _REGISTRY[name]


def list_scenarios() -> list[str]:
    """Sorted names of the registered scenarios."""
    return sorted(_REGISTRY)


# ----------------------------------------------------------------------------- building blocks


def _road(dtype) -> Road:
    return Road(
        lane_centers=jnp.asarray(LANE_CENTERS, dtype=dtype),
        y_min=jnp.asarray(ROAD_Y_MIN, dtype=dtype),
        y_max=jnp.asarray(ROAD_Y_MAX, dtype=dtype),
        lane_width=LANE_WIDTH,
    )


def _sizes(num_obstacles: int, dtype) -> jax.Array:
    """(N, 3) sizes of ego, target, obstacles (N = K + 2)."""
    rows = [EGO_SIZE, TARGET_SIZE] + [OBSTACLE_SIZE] * num_obstacles
    return jnp.asarray(rows, dtype=dtype)


def _boxes(xy: jax.Array, sizes: jax.Array) -> Box:
    """Parked (yaw 0) boxes standing on the ground. xy: (N, 2), sizes: (N, 3)."""
    center = jnp.concatenate([xy, 0.5 * sizes[:, 2:3]], axis=-1)
    return Box(center=center, size=sizes, yaw=jnp.zeros(xy.shape[:1], dtype=xy.dtype))


def _any_overlap(boxes: Box) -> jax.Array:
    """() bool: does any pair of the N boxes overlap (touching counts)?"""
    n = boxes.yaw.shape[0]
    i, j = np.triu_indices(n, k=1)
    hits = jax.vmap(geometry.boxes_overlap)(boxes[i], boxes[j])
    return jnp.any(hits)


def _assemble(xy: jax.Array, sizes: jax.Array, target_cov: jax.Array) -> Scenario:
    """One scenario from the (N, 2) centres of ego, target, obstacles."""
    boxes = _boxes(xy, sizes)
    ego = jnp.concatenate([xy[0], jnp.zeros((1,), dtype=xy.dtype)])
    return Scenario(
        ego=ego,
        target=boxes[1],
        obstacles=boxes[2:],
        target_mean=xy[1],
        target_cov=target_cov,
        road=_road(xy.dtype),
    )


def _check_batch_size(batch_size) -> None:
    if isinstance(batch_size, Tracer):
        raise ValueError("batch_size must be a static Python int (use static_argnums with jax.jit)")
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size <= 0:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")


def _check_key(key) -> None:
    shape = np.shape(key)
    if not (shape == (2,) or (shape == () and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key))):
        raise ValueError(f"key must be a single PRNG key (shape (2,) or a typed key), got shape {shape}")


def _target_cov(target_var, dtype) -> jax.Array:
    if isinstance(target_var, Tracer):  # traced: no value checks
        return jnp.diag(jnp.broadcast_to(jnp.asarray(target_var, dtype=dtype), (2,)))
    var = np.asarray(target_var, dtype=float)
    if var.shape == ():
        var = np.full((2,), float(var))
    if var.shape != (2,) or not np.all(np.isfinite(var)) or np.any(var <= 0):
        raise ValueError(f"target_var must be a positive scalar or (2,) vector, got {target_var!r}")
    return jnp.diag(jnp.asarray(var, dtype=dtype))


def jitter_bounds(nominal_xy: np.ndarray, sizes: np.ndarray, jitter: float, y_jitter=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-vehicle offset ranges: ±j in x, ±j_y in y truncated to keep the box on the road.

    Args:
        nominal_xy: (N, 2) nominal centres.
        sizes: (N, 3) box sizes (yaw 0, so the half width is the y extent).
        jitter: half width j of the uniform offset.
        y_jitter: optional (N,) per-vehicle half widths of the y offset
            (default: ``jitter`` for every vehicle).

    Returns:
        lo, hi: (N, 2) lower and upper offsets.

    Raises:
        ValueError: if a nominal box is not on the road, or ``y_jitter`` has a
            bad shape or a negative entry.
    """
    nominal_xy = np.asarray(nominal_xy, dtype=float)
    n = nominal_xy.shape[0]
    jy = np.full((n,), float(jitter)) if y_jitter is None else np.asarray(y_jitter, dtype=float)
    if jy.shape != (n,) or np.any(~np.isfinite(jy)) or np.any(jy < 0):
        raise ValueError(f"y_jitter must be ({n},) non-negative, got {y_jitter!r}")
    half_w = 0.5 * np.asarray(sizes, dtype=float)[:, 1]
    y_lo = ROAD_Y_MIN + half_w - nominal_xy[:, 1]
    y_hi = ROAD_Y_MAX - half_w - nominal_xy[:, 1]
    if np.any(y_lo > 0) or np.any(y_hi < 0):
        raise ValueError("a nominal vehicle is not on the road")
    lo = np.stack([np.full_like(y_lo, -jitter), np.maximum(-jy, y_lo)], axis=-1)
    hi = np.stack([np.full_like(y_hi, jitter), np.minimum(jy, y_hi)], axis=-1)
    return lo, hi


def corridor_width(lower: Box, upper: Box) -> jax.Array:
    """() free lateral width (m) between two parked (yaw 0) boxes: ``upper``'s bottom edge − ``lower``'s top edge."""
    return (upper.center[1] - 0.5 * upper.size[1]) - (lower.center[1] + 0.5 * lower.size[1])


def corridor_open(lower: Box, upper: Box, min_width: float = CORRIDOR_MIN_WIDTH, ego_length: float = EGO_SIZE[0], d0: float = SAFETY_DISTANCE) -> jax.Array:
    """() bool: the corridor between two parked boxes is passable, or they are far apart along x.

    Passable: :func:`corridor_width` ≥ ``min_width``. The rule only binds when
    the boxes' x-ranges are less than ``ego_length + 2 d0`` apart (closer
    than that, the ego cannot weave between them).
    """
    x_gap = jnp.abs(upper.center[0] - lower.center[0]) - 0.5 * (upper.size[0] + lower.size[0])
    return (corridor_width(lower, upper) >= min_width) | (x_gap >= ego_length + 2.0 * d0)


def _jittered_scenario(key, nominal_xy, sizes, lo, hi, num_candidates, target_cov, anchor=None, rel_y=0.0, corridors=()) -> Scenario:
    """One scenario: first valid candidate among ``num_candidates`` jittered draws.

    Args:
        key: PRNG key.
        nominal_xy: (N, 2) nominal centres (ego, target, obstacles); valid.
        sizes: (N, 3) box sizes.
        lo, hi: (N, 2) offset ranges (see :func:`jitter_bounds`).
        num_candidates: C, static number of whole-scene candidates.
        target_cov: (2, 2) prior covariance.
        anchor: static obstacle index whose y offset the target's follows
            (the target's y offset is uniform in the part of its own range
            within ``rel_y`` of the anchor's), or None (independent).
        rel_y: static half width of the target's offset relative to the anchor's.
        corridors: static (lower, upper) obstacle index pairs that must stay
            passable (:func:`corridor_open`).

    Returns:
        A :class:`Scenario` (no batch dimension).
    """
    n = nominal_xy.shape[0]
    u = jax.random.uniform(key, (num_candidates, n, 2), dtype=nominal_xy.dtype)
    offsets = lo[None] + (hi - lo)[None] * u  # (C, N, 2)
    if anchor is not None:
        a = 2 + anchor
        t_lo = jnp.maximum(lo[1, 1], offsets[:, a, 1] - rel_y)
        t_hi = jnp.minimum(hi[1, 1], offsets[:, a, 1] + rel_y)
        offsets = offsets.at[:, 1, 1].set(t_lo + (t_hi - t_lo) * u[:, 1, 1])
    candidates = nominal_xy[None] + offsets  # (C, N, 2)

    def valid(xy):
        boxes = _boxes(xy, sizes)
        ok = ~_any_overlap(boxes)
        for lower, upper in corridors:
            ok = ok & corridor_open(boxes[2 + lower], boxes[2 + upper])
        return ok

    ok = jax.vmap(valid)(candidates)  # (C,)
    first = jnp.argmax(ok)
    xy = jnp.where(jnp.any(ok), candidates[first], nominal_xy)
    return _assemble(xy, sizes, target_cov)


def _make_generator(ego_xy, target_xy, obstacles_xy, jitter: float, y_jitter=None, anchor=None, rel_y=0.0, corridors=()) -> tuple[Callable, Callable]:
    """Build the (nominal, batched generator) pair of one layout.

    ``y_jitter``: optional {vehicle row: half width} overrides of the y jitter
    (rows: 0 ego, 1 target, 2 + k obstacle k); ``anchor``, ``rel_y``,
    ``corridors`` as :func:`_jittered_scenario`.
    """
    nominal_rows = np.asarray([ego_xy, target_xy, *obstacles_xy], dtype=float)
    k = len(obstacles_xy)
    sizes_np = np.asarray([EGO_SIZE, TARGET_SIZE] + [OBSTACLE_SIZE] * k, dtype=float)
    jy = np.full((k + 2,), float(jitter))
    for row, value in (y_jitter or {}).items():
        jy[row] = value
    lo_np, hi_np = jitter_bounds(nominal_rows, sizes_np, jitter, jy)
    corridors = tuple(tuple(c) for c in corridors)
    @functools.cache
    def check_nominal() -> None:
        # the nominal layout must satisfy the rules it is the fallback for; checked on first use, not at
        # import, so that importing croa_jax does not start a JAX backend (the console script sets
        # XLA_FLAGS first)
        with jax.ensure_compile_time_eval():  # concrete even when first called under jit
            nominal_boxes = _boxes(jnp.asarray(nominal_rows), jnp.asarray(sizes_np))
            bad = bool(_any_overlap(nominal_boxes)) or not all(
                bool(corridor_open(nominal_boxes[2 + a], nominal_boxes[2 + b])) for a, b in corridors)
        if bad:
            raise ValueError("the nominal layout must be collision-free with open corridors")

    def nominal(target_var=1.0) -> Scenario:
        check_nominal()
        dtype = jnp.asarray(0.0).dtype
        sizes = _sizes(k, dtype)
        return _assemble(jnp.asarray(nominal_rows, dtype=dtype), sizes, _target_cov(target_var, dtype))

    def generator(key: jax.Array, batch_size: int, target_var=1.0, num_candidates: int = DEFAULT_NUM_CANDIDATES) -> Scenario:
        _check_batch_size(batch_size)
        _check_key(key)
        check_nominal()
        if isinstance(num_candidates, bool) or not isinstance(num_candidates, (int, np.integer)) or num_candidates <= 0:
            raise ValueError(f"num_candidates must be a positive int, got {num_candidates!r}")
        dtype = jnp.asarray(0.0).dtype
        cov = _target_cov(target_var, dtype)
        return batched(key, cov, int(batch_size), int(num_candidates))

    @functools.partial(jax.jit, static_argnums=(2, 3))
    def batched(key, cov, batch_size, num_candidates):
        dtype = cov.dtype
        sizes = _sizes(k, dtype)
        nominal_xy = jnp.asarray(nominal_rows, dtype=dtype)
        lo = jnp.asarray(lo_np, dtype=dtype)
        hi = jnp.asarray(hi_np, dtype=dtype)
        keys = jax.random.split(key, batch_size)
        return jax.vmap(
            lambda kk: _jittered_scenario(kk, nominal_xy, sizes, lo, hi, num_candidates, cov, anchor, rel_y, corridors)
        )(keys)

    return nominal, generator


_multilane_nominal, _multilane = _make_generator(
    MULTILANE_EGO_XY,
    MULTILANE_TARGET_XY,
    MULTILANE_OBSTACLES_XY,
    MULTILANE_JITTER,
    y_jitter=MULTILANE_Y_JITTER,
    anchor=MULTILANE_TARGET_ANCHOR,
    rel_y=MULTILANE_TARGET_REL_Y,
    corridors=MULTILANE_CORRIDORS,
)
_one_obstacle_nominal, _one_obstacle = _make_generator(
    ONE_OBSTACLE_EGO_XY, ONE_OBSTACLE_TARGET_XY, ONE_OBSTACLE_OBSTACLES_XY, ONE_OBSTACLE_JITTER
)


def multilane(key: jax.Array, batch_size: int, target_var=1.0, num_candidates: int = DEFAULT_NUM_CANDIDATES) -> Scenario:
    """A batch of jittered multi-lane scenarios (K = 6); see the module docstring.

    Args:
        key: PRNG key.
        batch_size: B, static positive int.
        target_var: scalar or (2,) prior variances (m²) of the target point;
            ``target_cov = diag(target_var)``.
        num_candidates: static number of whole-scene candidates per scenario
            for the rejection of overlapping draws.

    Returns:
        A :class:`Scenario` whose leaves have a leading ``B``: ego (B, 3),
        target boxes (B,), obstacles (B, 6), target_mean (B, 2),
        target_cov (B, 2, 2).

    Raises:
        ValueError: for a non-positive or non-int ``batch_size``, a bad key,
            bad ``target_var`` or ``num_candidates``.
    """
    return _multilane(key, batch_size, target_var, num_candidates)


def multilane_nominal(target_var=1.0) -> Scenario:
    """The deterministic multi-lane layout (no jitter, no batch dimension)."""
    return _multilane_nominal(target_var)


def one_obstacle(key: jax.Array, batch_size: int, target_var=1.0, num_candidates: int = DEFAULT_NUM_CANDIDATES) -> Scenario:
    """Smoke-test scenarios: ego (0, 0), one obstacle (25, 0), target (50, 0), ±0.5 m jitter.

    Args and returns as :func:`multilane`, with K = 1.
    """
    return _one_obstacle(key, batch_size, target_var, num_candidates)


def one_obstacle_nominal(target_var=1.0) -> Scenario:
    """The deterministic one-obstacle layout (no jitter, no batch dimension)."""
    return _one_obstacle_nominal(target_var)


register_scenario("multilane", multilane)
register_scenario("one_obstacle", one_obstacle)
