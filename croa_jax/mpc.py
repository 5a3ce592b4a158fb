"""The MPC quadratic programme shared by CROA, RDA and OMPC (SPEC §5–7, paper Sec. III).

Notation (one scenario, one MPC step): horizon ``H``, step ``Δt``, ego states
``s_h = (x_h, y_h, θ_h)`` for ``h = 0 … H`` (``s_0`` is the measured pose and
not a variable), controls ``u_h = (v_h, ψ_h)`` for ``h = 0 … H−1``, ``K``
obstacle boxes, ``M`` target samples ``g_i`` with weights ``Q_i``. The QP
variable is

    x = [s_1 … s_H (3H), u_0 … u_{H−1} (2H), σ_1 … σ_H (H), e (n_e)]

with per-step collision slacks ``σ_h ≥ 0`` (an exact ℓ1 penalty
``collision_penalty · Σ σ_h`` keeps the QP feasible when the linearisation
around a nominal that cuts an obstacle has no feasible point; the planner's
safety check guards the executed step) and the method's slack block ``e``:
``ω`` (T·M) for CROA (``ccp``), the line-of-sight slacks (K) for OMPC, none for
RDA. QP form (``admm_qp``):
``min ½ xᵀPx + qᵀx  s.t.  l ≤ A x ≤ u``.

Objective (paper eq. 1 / 7a divided by ρ, which has the same minimiser and
keeps ``P`` O(1) for every ρ; ρ is a traced leaf, so ∂/∂ρ flows):

    C_tar + C_smooth + (1/ρ) c_eᵀ e,
    C_tar    = Σ_{h=1}^{H} (s_h − s_h^⋄)ᵀ W (s_h − s_h^⋄),  W = diag(1, 1, w_θ),
    C_smooth = Σ_h r_v (v_h − v_{h−1})² + r_ψ (ψ_h − ψ_{h−1})² + r_ψ0 ψ_h² + w_v (v_h − v_ref)²
               (v_{−1}, ψ_{−1} = last applied; the speed term is RDA's progress term),

with ``s^⋄`` waypoints on the straight line from the ego to the target mean at
the reference speed, heading along the line, stopping ``standoff`` metres
before the target mean. Since ``C_occ`` is a probability (≤ 1) and ``C_tar``
is in m², the useful ρ is small (``PlannerConfig.rho``).

Rows (all linear; the row order is the block order below):

1. dynamics ``s_{h+1} = A_h s_h + B_h u_h + c_h`` from ``kinematics.linearize``
   around the nominal (previous / shifted) trajectory (3H equalities);
2. control bounds ``u_min ≤ u_h ≤ u_max`` (2H);
3. rate limits ``|u_h − u_{h−1}| ≤ (a_max, ψ̇_max) Δt`` (2H);
4. state box: trust region ``|s_h − s̄_h| ≤ (τ_p, τ_p, τ_θ)`` intersected with
   the road edges on ``y`` (ego half width + margin inside the edges) and a
   road-aligned heading bound ``|θ_h| ≤ heading_max`` (the road runs along +x;
   it keeps the car from turning into nonholonomic traps) (3H);
5. collision rows (H·K): CROA/RDA: ``a_hk · s_h ≤ c_hk`` from the dual variables
   of the box–box distance problem at the nominal pose
   (``collision.box_distance`` → ``collision.collision_halfspace``, SPEC §5,
   eqs. 11–12 linearised in θ), relaxed by ``σ_h`` (plus ``σ ≥ 0``, H rows); OMPC: linearised disc–disc half-spaces
   ``n_hk · (p_h − o_k) ≥ R_ego + R_k + d0`` with ``n_hk`` the unit vector from
   ``o_k`` to the nominal ``p̄_h`` (obstacles and ego as enclosing discs);
6. occlusion rows: CROA: for each occlusion step ``h ∈ T``
   (``config.occlusion_steps``; the paper uses T = {H}) the CCP rows of
   :func:`croa_jax.ccp.ccp_rows` at the nominal ``p̄_h`` with the per-pair shadow discs of
   :func:`croa_jax.ccp.shadow_discs` (M·K, inactive pairs get an infinite bound) plus
   ``0 ≤ ω ≤ 1`` (M), each step with its own ω block and cost
   ``Σ_i Q_i ω_hi / ((ω*_hi + ε) T ρ)``; OMPC: per obstacle between the target mean μ and
   ``p̄_H``, the linearised signed distance from ``o_k`` to the line of sight
   ``p_H → μ`` plus a slack ``e_k ≥ 0`` must reach ``R_k`` (K), plus
   ``e ≥ 0`` (K); RDA: none.

Every function is written for one scenario; batch with ``jax.vmap``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax import admm_qp, ccp, collision, geometry, kinematics
from croa_jax.types import Box, VehicleParams

METHODS_MPC = ("croa", "rda", "ompc")
# The most non-zeros in one row of A, for every method: a dynamics row holds s_{h+1} (1), s_h (3) and
# u_h (2) for dense A_h, B_h (4 with the bicycle model's sparse ones); collision rows 3 + σ_h, CCP /
# line-of-sight rows at most 3 + one slack. A structural bound, so
# ``ADMMSettings(sparse_row_nnz=MAX_ROW_NNZ)`` is exact for the planners' traced A (test_planner).
MAX_ROW_NNZ = 6
# The variables after the 5H states and controls (collision slacks σ_h, then the method's own slacks) are
# the QP's diagonal tail (``admm_qp.solve_qp(num_tail=...)``): P is zero there and every row holds at most
# one of them. Each couples, through K = P + σI + ρAᵀWA, to at most 3 head variables: σ_h to s_h through
# the collision rows of step h, CROA's ω and OMPC's line-of-sight slacks to the position p_h of their step.
MAX_TAIL_COUPLING = 3
_BIG = jnp.inf


def column_nnz_bound(method: str, horizon: int, num_samples: int, num_obstacles: int,
                     num_steps: int = 1) -> tuple[int, int]:
    """Structural column bound ``(d, k)`` of the method's A: at most ``d`` columns hold more than ``k``
    non-zeros (what makes ``ADMMSettings(sparse_col_nnz=k, dense_columns=d)`` exact for the planners'
    traced A; :func:`croa_jax.planner.qp_settings` raises those settings to this bound).

    A state column of ``s_h`` holds its own dynamics row (1), the next step's three (h < H), its state
    box row (1) and the K collision rows of step h: ≤ 5 + K. A control column: 3 dynamics rows, its
    bound and 2 rate rows: 6. ``σ_h`` and CROA's ``ω``: K rows and their bound. The only fuller
    columns are the positions (x, y) that carry the method's own rows: CROA's at each of its
    ``num_steps`` occlusion steps (+ M·K CCP rows), OMPC's at step H (+ K line-of-sight rows).

    Args:
        method: ``"croa"``, ``"rda"`` or ``"ompc"``.
        horizon, num_samples, num_obstacles, num_steps: H, M, K and the number T of occlusion steps.

    Returns:
        ``(d, k)``, two Python ints.

    Raises:
        ValueError: an unknown method.
    """
    num_slacks(method, num_samples, num_obstacles, num_steps)  # validates the method
    light = max(6, 5 + int(num_obstacles))
    heavy = {"croa": 2 * int(num_steps), "ompc": 2, "rda": 0}[method]
    return heavy, light


@functools.lru_cache(maxsize=32)
def structural_pattern(method: str, horizon: int, num_samples: int, num_obstacles: int,
                       occlusion_steps: tuple = ()) -> admm_qp.SparsityPattern:
    """The structural non-zero pattern of :func:`build_qp`'s ``A`` (every entry that can be non-zero for
    some scene), block by block as in the module docstring: what ``ADMMSettings(sparsity_pattern=...)``
    needs to build the solver's compressed forms at static indices (:func:`croa_jax.planner.qp_settings`).

    Row by row: a dynamics row of ``s_h`` holds ``s_h``'s own entry, the three of ``s_{h−1}`` (h > 1)
    and ``u_{h−1}``'s two; a rate row ``u_h`` and ``u_{h−1}`` (h > 0); a bound or box row its variable;
    a collision row of step h the three entries of ``s_h`` and ``σ_h``; CROA's CCP rows of occlusion
    step h the position ``p_h`` and their sample's ``ω``; OMPC's line-of-sight rows ``p_H`` and their
    slack. At most :data:`MAX_ROW_NNZ` a row.

    Args:
        method: ``"croa"``, ``"rda"`` or ``"ompc"``.
        horizon, num_samples, num_obstacles: H, M and K.
        occlusion_steps: CROA's occlusion steps (``PlannerConfig.occlusion_steps``, each in 1..H).

    Returns:
        An :class:`~croa_jax.admm_qp.SparsityPattern` of shape :func:`qp_sizes`.

    Raises:
        ValueError: an unknown method, or an occlusion step outside 1..H.
    """
    H, M, K = int(horizon), int(num_samples), int(num_obstacles)
    steps = tuple(int(h) for h in occlusion_steps)
    if method == "croa" and any(not 1 <= h <= H for h in steps):
        raise ValueError(f"occlusion steps must lie in 1..{H}, got {steps}")
    n, m = qp_sizes(method, H, M, K, len(steps))

    def s(h):  # the 3 columns of s_h, h = 1..H
        return list(range(3 * (h - 1), 3 * h))

    def u(h, j=None):  # the 2 columns of u_h (or its j-th), h = 0..H-1
        return [3 * H + 2 * h + j] if j is not None else [3 * H + 2 * h, 3 * H + 2 * h + 1]

    def sigma(h):  # σ_h, h = 1..H
        return [5 * H + h - 1]

    rows = []
    for h in range(1, H + 1):  # 1. dynamics: s_h − A s_{h−1} − B u_{h−1}
        for i in range(3):
            rows.append([3 * (h - 1) + i] + (s(h - 1) if h > 1 else []) + u(h - 1))
    rows += [[3 * H + j] for j in range(2 * H)]  # 2. control bounds
    for h in range(H):  # 3. rate limits
        for j in range(2):
            rows.append(u(h, j) + (u(h - 1, j) if h > 0 else []))
    rows += [[i] for i in range(3 * H)]  # 4. state box
    for h in range(1, H + 1):  # 5. collision rows, then σ ≥ 0
        rows += [s(h) + sigma(h) for _ in range(K)]
    rows += [sigma(h) for h in range(1, H + 1)]
    own0 = 6 * H  # the method's own slacks
    if method == "croa":  # 6. CCP rows (sample-major, K per sample) and 0 ≤ ω ≤ 1, per occlusion step
        for j, hh in enumerate(steps):
            p = s(hh)[:2]
            rows += [p + [own0 + j * M + i] for i in range(M) for _ in range(K)]
            rows += [[own0 + j * M + i] for i in range(M)]
    elif method == "ompc":  # line of sight at p_H and its slack, then the slacks ≥ 0
        rows += [s(H)[:2] + [own0 + k] for k in range(K)]
        rows += [[own0 + k] for k in range(K)]
    if len(rows) != m:  # the blocks above and qp_sizes disagree: a bug here
        raise AssertionError(f"structural_pattern built {len(rows)} rows, qp_sizes says {m}")
    return admm_qp.SparsityPattern((m, n), tuple(tuple(r) for r in rows))


class QPData(NamedTuple):
    """One MPC quadratic programme ``min ½xᵀPx + qᵀx, l ≤ Ax ≤ u``.

    Attributes:
        P: (n, n), q: (n,), A: (m, n), l: (m,), u: (m,).
    """

    P: jax.Array
    q: jax.Array
    A: jax.Array
    l: jax.Array
    u: jax.Array


def num_slacks(method: str, num_samples: int, num_obstacles: int, num_steps: int = 1) -> int:
    """Static size of the method's own slack block (ω (T·M) for CROA, LOS slacks (K) for OMPC)."""
    if method == "croa":
        return num_samples * num_steps
    if method == "ompc":
        return num_obstacles
    if method == "rda":
        return 0
    raise ValueError(f"unknown MPC method {method!r}; expected one of {METHODS_MPC}")


def num_tail_variables(method: str, horizon: int, num_samples: int, num_obstacles: int, num_steps: int = 1) -> int:
    """Static size of the QP's diagonal tail: the H collision slacks and the method's own slacks."""
    return horizon + num_slacks(method, num_samples, num_obstacles, num_steps)


def _shared_rows(horizon: int, num_obstacles: int) -> int:
    """Rows every MPC method's QP starts with (blocks 1–5: dynamics 3H, control bounds 2H, rates 2H,
    state box 3H, collision H·K, collision slacks H); the method's own block follows."""
    H, K = horizon, num_obstacles
    return 3 * H + 2 * H + 2 * H + 3 * H + H * K + H


def qp_sizes(method: str, horizon: int, num_samples: int, num_obstacles: int, num_steps: int = 1) -> tuple[int, int]:
    """Static (n, m): numbers of QP variables and rows (T = num_steps occlusion steps)."""
    H, K, M = horizon, num_obstacles, num_samples
    ne = H + num_slacks(method, M, K, num_steps)
    n = 5 * H + ne
    m = _shared_rows(H, K)
    if method == "croa":
        m += num_steps * (M * K + M)
    elif method == "ompc":
        m += K + K
    return n, m


def occlusion_row_mask(method: str, horizon: int, num_samples: int, num_obstacles: int, num_steps: int = 1) -> np.ndarray:
    """Static (m,) bool mask of the occlusion rows of :func:`build_qp` (block 6).

    CROA: the CCP rows and the ``0 ≤ ω ≤ 1`` rows of every occlusion step; RDA
    and OMPC: none (all False). The planner gives these rows a larger ADMM
    step (``PlannerConfig.occlusion_rho_scale``).

    Args:
        method: "croa", "rda" or "ompc" (static).
        horizon, num_samples, num_obstacles, num_steps: H, M, K and the
            number T of occlusion steps, as for :func:`qp_sizes`.

    Returns:
        (m,) bool, True on the rows after the shared blocks 1–5 for CROA
        (its whole block 6, T·(M·K + M) rows).
    """
    _, m = qp_sizes(method, horizon, num_samples, num_obstacles, num_steps)
    mask = np.zeros((m,), bool)
    if method == "croa":
        mask[_shared_rows(horizon, num_obstacles):] = True
    return mask


# ----------------------------------------------------------------------------- geometry helpers


_VERTEX_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))  # box-frame corners (±l, ±w), counter-clockwise


def box_clearance(box_a: Box, box_b: Box) -> jax.Array:
    """Exact planar distance between two box footprints (0 if they overlap or touch).

    Two disjoint convex polygons are closest at a vertex of one of them, so
    the distance is the least of the 8 distances from one box's vertices to
    the other box as a solid rectangle; they overlap (touching included)
    unless one of the 4 face normals separates them (the separating-axis
    test). Both are read from the same 8 vertices, each taken in the other
    box's frame (centre offset rotated by the one box's angle, half extents
    by the relative angle ``θ_b − θ_a``), the same quantities as
    :func:`croa_jax.geometry.point_box_distance` of
    :func:`croa_jax.geometry.box_vertices` and
    :func:`croa_jax.geometry.boxes_overlap`, rounded differently. Written as
    scalar arithmetic over the 4 vertex signs (no (4, 2) arrays, small dots
    or reductions), so a vmapped batch fuses into one loop: on the 2-core
    CPU 7 ns a pair against 210–250 ns for the array form (vmapped over 6
    obstacles × 81,920 poses; the planner scores ≈ 960 pairs a step in
    :func:`croa_jax.planner.select_nominal`). A double ``where`` keeps the
    gradient finite where the distance is 0. Used for the planner's safety
    check, its candidate scoring and dead-end test, and the rollout's
    clearance record (independent of the ADMM-based ``collision.box_distance``).

    Args:
        box_a, box_b: one box each.

    Returns:
        () distance in metres (≥ 0).
    """
    ca, sa = jnp.cos(box_a.yaw), jnp.sin(box_a.yaw)
    cb, sb = jnp.cos(box_b.yaw), jnp.sin(box_b.yaw)
    ha0, ha1 = 0.5 * box_a.size[0], 0.5 * box_a.size[1]
    hb0, hb1 = 0.5 * box_b.size[0], 0.5 * box_b.size[1]
    dx, dy = box_b.center[0] - box_a.center[0], box_b.center[1] - box_a.center[1]
    c = ca * cb + sa * sb  # cos(θ_b − θ_a)
    s = ca * sb - sa * cb  # sin(θ_b − θ_a)
    # b's centre in a's frame, a's centre in b's frame
    bx0, by0 = ca * dx + sa * dy, ca * dy - sa * dx
    ax0, ay0 = -(cb * dx + sb * dy), -(cb * dy - sb * dx)
    # b's half-extent vectors (length, width) in a's frame, a's in b's frame
    bxl, byl, bxw, byw = c * hb0, s * hb0, -s * hb1, c * hb1
    axl, ayl, axw, ayw = c * ha0, -s * ha0, s * ha1, c * ha1
    mn, mx = jnp.minimum, jnp.maximum
    for i, (gl, gw) in enumerate(_VERTEX_SIGNS):
        bx, by = bx0 + gl * bxl + gw * bxw, by0 + gl * byl + gw * byw  # vertex i of b, in a's frame
        ax, ay = ax0 + gl * axl + gw * axw, ay0 + gl * ayl + gw * ayw  # vertex i of a, in b's frame
        ebx, eby = mx(jnp.abs(bx) - ha0, 0.0), mx(jnp.abs(by) - ha1, 0.0)
        eax, eay = mx(jnp.abs(ax) - hb0, 0.0), mx(jnp.abs(ay) - hb1, 0.0)
        v = mn(ebx * ebx + eby * eby, eax * eax + eay * eay)  # squared vertex-to-box distances
        if i == 0:
            sq, bx_lo, bx_hi, by_lo, by_hi, ax_lo, ax_hi, ay_lo, ay_hi = v, bx, bx, by, by, ax, ax, ay, ay
        else:
            sq = mn(sq, v)
            bx_lo, bx_hi, by_lo, by_hi = mn(bx_lo, bx), mx(bx_hi, bx), mn(by_lo, by), mx(by_hi, by)
            ax_lo, ax_hi, ay_lo, ay_hi = mn(ax_lo, ax), mx(ax_hi, ax), mn(ay_lo, ay), mx(ay_hi, ay)
    # separated iff all of one box's vertices lie beyond a face of the other (strictly: touching overlaps)
    apart = ((bx_lo > ha0) | (bx_hi < -ha0) | (by_lo > ha1) | (by_hi < -ha1)
             | (ax_lo > hb0) | (ax_hi < -hb0) | (ay_lo > hb1) | (ay_hi < -hb1))
    dist = jnp.where(sq > 0.0, jnp.sqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)
    return jnp.where(apart, dist, 0.0)


def ego_clearances(pose: jax.Array, obstacles: Box, vehicle: VehicleParams) -> jax.Array:
    """(K,) exact clearance of the ego box at ``pose`` (3,) to each obstacle box."""
    ego = geometry.ego_box(pose, vehicle)
    return jax.vmap(lambda o: box_clearance(ego, o))(obstacles)


def reference_waypoints(pose0: jax.Array, target_mean: jax.Array, horizon: int, dt: float, speed: float, standoff: float) -> jax.Array:
    """Straight-line waypoints ``s_1^⋄ … s_H^⋄`` towards the target (paper eq. 1, C_tar).

    Waypoint h lies ``min(h v_ref Δt, max(||μ − p_0|| − standoff, 0))`` along the
    line from ``p_0`` to μ; its heading is the line's direction, unwrapped to
    within π of the ego heading.

    Args:
        pose0: (3,) current ego pose.
        target_mean: (2,) target prior mean μ.
        horizon, dt, speed, standoff: static floats / ints.

    Returns:
        (H, 3) waypoints.
    """
    p0 = pose0[:2]
    d = target_mean - p0
    dist = jnp.sqrt(jnp.dot(d, d))
    direction = d / jnp.maximum(dist, 1e-6)
    heading = jnp.arctan2(direction[1], direction[0])
    heading = pose0[2] + jnp.arctan2(jnp.sin(heading - pose0[2]), jnp.cos(heading - pose0[2]))
    steps = jnp.arange(1, horizon + 1, dtype=pose0.dtype) * (speed * dt)
    along = jnp.minimum(steps, jnp.maximum(dist - standoff, 0.0))
    pts = p0[None, :] + along[:, None] * direction[None, :]
    return jnp.concatenate([pts, jnp.full((horizon, 1), heading, dtype=pose0.dtype)], axis=1)


# ----------------------------------------------------------------------------- QP assembly


def dual_halfspaces(nominal_states: jax.Array, obstacles: Box, d0: jax.Array, vehicle: VehicleParams, settings=None):
    """Collision half-spaces ``a_hk·s_h ≤ c_hk`` from the box-distance duals at the nominal poses.

    Thin wrapper of :func:`croa_jax.collision.collision_halfspaces` (distance
    QPs by ``admm_qp``, batched over (h, k); duals held constant).

    Args:
        nominal_states: (H + 1, 3) nominal s̄_0 … s̄_H (s̄_0 unused).
        obstacles: Box with leading K.
        d0: () safety distance (traced).
        vehicle: static.
        settings: ``collision.CollisionSettings`` (static) or None.

    Returns:
        a: (H, K, 3), c: (H, K).
    """
    a, c, _ = collision.collision_halfspaces(nominal_states[1:], obstacles, vehicle, d0, settings)
    return a, c


def disc_halfspaces(nominal_states: jax.Array, obstacles: Box, d0: jax.Array, vehicle: VehicleParams):
    """OMPC's conservative disc–disc half-spaces ``a_hk·s_h ≤ c_hk`` (a has no θ part).

    ``n·(p_h − o_k) ≥ R_ego + R_k + d0`` with ``n`` the unit vector from ``o_k``
    to the nominal ``p̄_h``; R the enclosing disc radii.

    Returns:
        a: (H, K, 3), c: (H, K).
    """
    r_ego = 0.5 * jnp.sqrt(vehicle.length**2 + vehicle.width**2)
    radii = jax.vmap(geometry.disc_radius)(obstacles)
    centers = obstacles.center[:, :2]

    def one(pose, o, r):
        d = pose[:2] - o
        nrm = jnp.sqrt(jnp.dot(d, d))
        n = jnp.where(nrm > 1e-6, d / jnp.maximum(nrm, 1e-6), jnp.array([-1.0, 0.0], d.dtype))
        a = jnp.concatenate([-n, jnp.zeros((1,), d.dtype)])
        c = -(jnp.dot(n, o) + r_ego + r + d0)
        return a, c

    return jax.vmap(lambda pose: jax.vmap(lambda o, r: one(pose, o, r))(centers, radii))(nominal_states[1:])


def los_rows(p_star: jax.Array, target_mean: jax.Array, obstacles: Box):
    """OMPC line-of-sight rows: ``σ·dist(o_k, line p_H→μ)`` linearised at ``p*``.

    Row k: ``G_k·p + e_k ≥ h_k`` (active iff o_k is between μ and p*, SPEC §3),
    i.e. the line of sight should pass at least the disc radius R_k from o_k.

    Returns:
        G: (K, 2), h: (K,), active: (K,) bool.
    """
    radii = jax.vmap(geometry.disc_radius)(obstacles)
    centers = obstacles.center[:, :2]

    def one(o, r):
        sign = jnp.where(ccp._cross(target_mean - p_star, o - p_star) >= 0, 1.0, -1.0)

        def f(p):
            los = target_mean - p
            return sign * ccp._cross(los, o - p) / jnp.sqrt(jnp.dot(los, los) + 1e-12)

        val, grad = jax.value_and_grad(f)(p_star)
        return grad, r - val + jnp.dot(grad, p_star), ccp.is_between(p_star, target_mean, o)

    return jax.vmap(one)(centers, radii)


class StepData(NamedTuple):
    """Everything besides the QP variables that one MPC QP depends on."""

    pose0: jax.Array  # (3,) measured pose s_0
    u_prev: jax.Array  # (2,) last applied control
    nominal_states: jax.Array  # (H+1, 3)
    nominal_controls: jax.Array  # (H, 2)
    waypoints: jax.Array  # (H, 3)
    obstacles: Box  # leading K
    target_mean: jax.Array  # (2,)
    road_y: jax.Array  # (2,) road edges y_min, y_max
    samples: jax.Array  # (M, 2)
    weights: jax.Array  # (M,)
    omega_star: jax.Array  # (T, M) at config.occlusion_steps
    rho: jax.Array  # ()
    d0: jax.Array  # ()


@functools.lru_cache(maxsize=None)
def _a_layout(method: str, H: int, M: int, K: int, steps: tuple):
    """Static layout of :func:`build_qp`'s ``A`` (m, n): the constant entries and where the others go.

    Returns ``(A0, rows, cols)``: ``A0`` (m, n) float64 numpy array holding the constant ±1 entries
    (the identity parts, the rate limits' differences, the slacks' coefficients) and zeros elsewhere;
    ``rows``, ``cols`` (nv,) int32 the positions of the scene-dependent entries, in the order of
    :func:`build_qp`'s value vector: ``−A_h`` (h ≥ 1) and ``−B_h`` of the dynamics rows, the collision rows'
    ``a_hk``, then CROA's CCP rows' ``G`` per occlusion step (OMPC: its line-of-sight rows' ``G``). Every
    entry here is one of :func:`structural_pattern`'s (``test_planner`` checks the two against each
    other); ``A`` is ``A0`` with those values scattered in, one scatter at static indices instead of a
    concatenation of dense blocks (the dense assembly cost ≈ 0.2 ms a CROA step on the 2-core CPU).
    """
    n, m = qp_sizes(method, H, M, K, len(steps))
    A0 = np.zeros((m, n))
    rows, cols = [], []

    def var(r, c):
        rows.append(np.asarray(r).reshape(-1))
        cols.append(np.asarray(c).reshape(-1))

    h, i, c = np.meshgrid(np.arange(H), np.arange(3), np.arange(3), indexing="ij")  # (H, 3, 3)
    # 1. dynamics s_{h+1} − A_h s_h − B_h u_h (rows 3h + i): the identity, −A_h (h ≥ 1), −B_h
    A0[np.arange(3 * H), np.arange(3 * H)] = 1.0
    var(3 * h[1:] + i[1:], 3 * (h[1:] - 1) + c[1:])
    hu, iu, cu = np.meshgrid(np.arange(H), np.arange(3), np.arange(2), indexing="ij")  # (H, 3, 2)
    var(3 * hu + iu, 3 * H + 2 * hu + cu)
    r = 3 * H
    # 2. control bounds, 3. rate limits u_h − u_{h−1}, 4. state box
    A0[r + np.arange(2 * H), 3 * H + np.arange(2 * H)] = 1.0
    r += 2 * H
    A0[r + np.arange(2 * H), 3 * H + np.arange(2 * H)] = 1.0
    A0[r + np.arange(2, 2 * H), 3 * H + np.arange(2 * H - 2)] = -1.0
    r += 2 * H
    A0[r + np.arange(3 * H), np.arange(3 * H)] = 1.0
    r += 3 * H
    # 5. collision rows a_hk · s_h − σ_h (rows h K + k), then σ_h ≥ 0
    hc, kc, dc = np.meshgrid(np.arange(H), np.arange(K), np.arange(3), indexing="ij")  # (H, K, 3)
    var(r + hc * K + kc, 3 * hc + dc)
    A0[r + np.arange(H * K), 5 * H + np.repeat(np.arange(H), K)] = -1.0
    r += H * K
    A0[r + np.arange(H), 5 * H + np.arange(H)] = 1.0
    r += H
    # 6. occlusion rows
    if method == "croa":  # per step: CCP rows G_ik · p_hh − ω_i (rows i K + k), then 0 ≤ ω_i ≤ 1
        ig, kg, dg = np.meshgrid(np.arange(M), np.arange(K), np.arange(2), indexing="ij")  # (M, K, 2)
        for j, hh in enumerate(steps):
            var(r + ig * K + kg, 3 * (hh - 1) + dg)
            A0[r + np.arange(M * K), 6 * H + j * M + np.repeat(np.arange(M), K)] = -1.0
            r += M * K
            A0[r + np.arange(M), 6 * H + j * M + np.arange(M)] = 1.0
            r += M
    elif method == "ompc":  # line of sight G_k · p_H + e_k (rows k), then e_k ≥ 0
        kl, dl = np.meshgrid(np.arange(K), np.arange(2), indexing="ij")
        var(r + kl, 3 * (H - 1) + dl)
        A0[r + np.arange(K), 6 * H + np.arange(K)] = 1.0
        r += K
        A0[r + np.arange(K), 6 * H + np.arange(K)] = 1.0
        r += K
    if r != m:  # the blocks above and qp_sizes disagree: a bug here
        raise AssertionError(f"_a_layout built {r} rows, qp_sizes says {m}")
    A0.setflags(write=False)
    return A0, np.concatenate(rows).astype(np.int32), np.concatenate(cols).astype(np.int32)


def build_qp(method: str, data: StepData, config) -> QPData:
    """Assemble the MPC QP of ``method`` (module docstring) around the nominal trajectory.

    Args:
        method: "croa", "rda" or "ompc" (static).
        data: :class:`StepData` of one scenario.
        config: a ``planner.PlannerConfig`` (static).

    Returns:
        :class:`QPData` with n, m from :func:`qp_sizes`.
    """
    veh: VehicleParams = config.vehicle
    H, dt = config.horizon, config.dt
    K = data.obstacles.yaw.shape[0]
    M = data.samples.shape[0]
    steps = tuple(config.occlusion_steps)
    T = len(steps)
    ne = H + num_slacks(method, M, K, T)  # collision slacks σ_1..σ_H, then the method's own
    dtype = data.pose0.dtype
    S_nom, U_nom = data.nominal_states, data.nominal_controls

    # --- cost
    w_s = jnp.tile(jnp.array([1.0, 1.0, config.heading_weight], dtype), H)  # (3H,)
    P_S = 2.0 * jnp.diag(w_s)
    q_S = -2.0 * w_s * data.waypoints.reshape(-1)
    Dm = jnp.eye(H, dtype=dtype) - jnp.eye(H, k=-1, dtype=dtype)  # (v_h - v_{h-1})
    e0 = jnp.zeros((H,), dtype).at[0].set(1.0)
    P_U = jnp.zeros((2 * H, 2 * H), dtype)
    q_U = jnp.zeros((2 * H,), dtype)
    refs = (config.ref_speed, 0.0)
    for j, (r_rate, r_abs) in enumerate(((config.speed_rate_weight, config.speed_weight), (config.steer_rate_weight, config.steer_weight))):
        Pj = 2.0 * r_rate * Dm.T @ Dm + 2.0 * r_abs * jnp.eye(H, dtype=dtype)
        qj = -2.0 * r_rate * Dm.T @ (e0 * data.u_prev[j]) - 2.0 * r_abs * refs[j] * jnp.ones((H,), dtype)
        idx = jnp.arange(H) * 2 + j
        P_U = P_U.at[idx[:, None], idx[None, :]].set(Pj)
        q_U = q_U.at[idx].set(qj)
    P = jax.scipy.linalg.block_diag(P_S, P_U, jnp.zeros((ne, ne), dtype))
    if method == "croa":
        q_E = jax.vmap(lambda om: ccp.reweighted_cost(data.weights, om, config.occ_eps))(data.omega_star).reshape(-1) / (T * data.rho)
    elif method == "ompc":
        radii = jax.vmap(geometry.disc_radius)(data.obstacles)
        q_E = config.ompc_weight / (radii * data.rho)
    else:
        q_E = jnp.zeros((0,), dtype)
    q_sig = jnp.full((H,), config.collision_penalty, dtype)
    q = jnp.concatenate([q_S, q_U, q_sig, q_E.astype(dtype)])

    # A: the constant entries of _a_layout with the scene's values scattered in (static indices)
    A0, a_rows, a_cols = _a_layout(method, H, M, K, steps)
    vals, lows, ups = [], [], []

    def bounds(lo, up):
        lows.append(lo)
        ups.append(up)

    # 1. dynamics
    A_d, B_d, c_d = kinematics.linearize(S_nom[:-1], U_nom, dt, veh)
    vals += [-A_d[1:], -B_d]
    rhs = c_d.at[0].add(A_d[0] @ data.pose0)
    bounds(rhs.reshape(-1), rhs.reshape(-1))
    # 2. control bounds
    bounds(jnp.tile(jnp.asarray(veh.u_min, dtype), H), jnp.tile(jnp.asarray(veh.u_max, dtype), H))
    # 3. rate limits
    rate = jnp.asarray([veh.accel_max, veh.steer_rate_max], dtype) * dt
    prev = jnp.zeros((2 * H,), dtype).at[:2].set(data.u_prev)
    bounds(prev - jnp.tile(rate, H), prev + jnp.tile(rate, H))
    # 4. state box: trust region ∩ road
    tr = jnp.asarray([config.trust_pos, config.trust_pos, config.trust_heading], dtype)
    lo_s = S_nom[1:] - tr[None, :]
    up_s = S_nom[1:] + tr[None, :]
    half_w = 0.5 * veh.width + config.road_margin
    y_lo = jnp.maximum(lo_s[:, 1], data.road_y[0] + half_w)
    y_up = jnp.minimum(up_s[:, 1], data.road_y[1] - half_w)
    y_lo = jnp.minimum(y_lo, y_up)
    th_lo = jnp.maximum(lo_s[:, 2], -config.heading_max)
    th_up = jnp.minimum(up_s[:, 2], config.heading_max)
    th_lo = jnp.minimum(th_lo, th_up)
    lo_s = lo_s.at[:, 1].set(y_lo).at[:, 2].set(th_lo)
    up_s = up_s.at[:, 1].set(y_up).at[:, 2].set(th_up)
    bounds(lo_s.reshape(-1), up_s.reshape(-1))
    # 5. collision rows
    if method == "ompc":
        a_c, c_c = disc_halfspaces(S_nom, data.obstacles, data.d0, veh)
    else:
        a_c, c_c = dual_halfspaces(S_nom, data.obstacles, data.d0, veh, config.collision)
    vals.append(a_c)
    bounds(jnp.full((H * K,), -_BIG, dtype), c_c.reshape(-1))
    bounds(jnp.zeros((H,), dtype), jnp.full((H,), _BIG, dtype))
    # 6. occlusion rows
    if method == "croa":
        centers, radii = ccp.shadow_discs(data.samples, data.obstacles)
        for hh in steps:
            G, h, active = ccp.ccp_rows(S_nom[hh, :2], data.samples, centers, radii)
            vals.append(G)
            bounds(jnp.full((M * K,), -_BIG, dtype), jnp.where(active, h, _BIG).reshape(-1))
            bounds(jnp.zeros((M,), dtype), jnp.ones((M,), dtype))
    elif method == "ompc":
        G, h, active = los_rows(S_nom[H, :2], data.target_mean, data.obstacles)
        vals.append(G)
        bounds(jnp.where(active, h, -_BIG), jnp.full((K,), _BIG, dtype))
        bounds(jnp.zeros((K,), dtype), jnp.full((K,), _BIG, dtype))

    A = jnp.asarray(A0, dtype).at[a_rows, a_cols].set(
        jnp.concatenate([v.reshape(-1).astype(dtype) for v in vals]), indices_are_sorted=False, unique_indices=True)
    lo = jnp.concatenate(lows).astype(dtype)
    up = jnp.concatenate(ups).astype(dtype)
    return QPData(P=P, q=q, A=A, l=lo, u=up)


def split_solution(x: jax.Array, horizon: int) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Pieces of a QP solution x (n,): states (H, 3) s_1..s_H, controls (H, 2),
    collision slacks (H,) and the method's own slacks."""
    H = horizon
    return x[: 3 * H].reshape(H, 3), x[3 * H : 5 * H].reshape(H, 2), x[5 * H : 6 * H], x[6 * H :]


def pack_solution(states: jax.Array, controls: jax.Array, collision_slacks: jax.Array, slacks: jax.Array) -> jax.Array:
    """(n,) QP vector from states (H, 3), controls (H, 2), collision slacks (H,) and own slacks."""
    return jnp.concatenate([states.reshape(-1), controls.reshape(-1), collision_slacks, slacks])
