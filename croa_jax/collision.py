"""Box-box distance by duality and the collision half-spaces of the MPC (SPEC §5).

Notation (paper Sec. III-C, SPEC §5): the ego footprint at pose
``s = (x, y, θ)`` is ``G(s) x ≤ g(s)`` and obstacle k is ``H y ≤ h`` (4 rows
each, from :func:`croa_jax.geometry.box_polytope`). Their distance is, by
strong duality (problem D),

    dist = max_{λ ≥ 0, μ ≥ 0}  −λᵀh − μᵀg   s.t.  ‖Hᵀλ‖ ≤ 1,  Gᵀμ + Hᵀλ = 0.

Route (SPEC §5 "practical route"): the primal minimum-distance QP

    min ‖x − y‖²  s.t.  G x ≤ g,  H y ≤ h

is solved with :func:`croa_jax.admm_qp.solve_qp` (4 variables, 8 rows, solved
in a frame centred between the two boxes for float32 accuracy). Its
multipliers ``(μ', λ')`` satisfy ``Hᵀλ' = 2(x − y) = −Gᵀμ'``, so
``λ = λ'/(2d)``, ``μ = μ'/(2d)`` are the optimal duals of D. For a rectangle
those normalised multipliers are unique functions of the unit direction
``n = (x − y)/d`` (the face normals are ±e₁, ±e₂ of the box frame), namely
``λ_j = max(0, H_j·n)`` and ``μ_j = max(0, −G_j·n)``; this module evaluates
them in that closed form from the QP's closest points, which makes
``Hᵀλ = n`` (``‖Hᵀλ‖ = 1``) and ``Gᵀμ + Hᵀλ = 0`` hold to rounding and gives
``−λᵀh − μᵀg = min_{x∈A} nᵀx − max_{y∈B} nᵀy`` (the separation along ``n``,
≤ the distance by weak duality, equal at the optimum). ``distance`` is this
dual value, so ``−λᵀh − μᵀg = distance`` exactly.

Overlapping boxes: ``distance = 0``, ``penetrating = True``, and the duals are
built the same way from the separating-axis (SAT) direction of minimum
penetration (one of the four face normals, oriented from box_b to box_a); then
``−λᵀh − μᵀg = −depth < 0`` is the negative penetration depth. Touching boxes
(depth 0) give ``distance = 0``, ``penetrating = False`` and SAT duals.

``method="exact"`` computes the same closest points in closed form (the
closest pair of two disjoint convex polygons has a vertex of one of them), as
a fast alternative to the QP.

Half-space (SPEC §5, paper eqs. 11–12): with ``n = Hᵀλ`` (unit, from the
obstacle towards the ego) and ``λᵀh = max_{y∈O} nᵀy``, ``dist(ego(s), O) ≥ d0``
holds if

    nᵀp − σ(n, θ) ≥ λᵀh + d0,   σ(n, θ) = Σ_i half_i |nᵀR(θ)e_i|

(``σ`` is the ego's support in direction −n about its centre, ``= −μᵀg(s) +
nᵀp``). ``σ`` is linearised in θ at the nominal pose with the derivative of
the ego vertex that is active there (the vertex minimising ``nᵀx``), giving
``a·s ≤ c``. The θ-linearisation error is bounded by ``r Δθ²/2`` (r the ego's
circumradius) when the active vertex is unique, and by
``2 max(half) |Δθ| + r Δθ²/2`` near a tie of two vertices (an ego face
parallel to the separating face: at an exact tie the slope is taken as 0, so
the error is ``max(half)|Δθ|`` on both sides), see
:func:`linearisation_error_bound`. Planners should keep θ close to the
nominal heading (trust region) or add that bound to ``d0``.

All functions are written for one pair and batched with ``jax.vmap``; see
:func:`pairwise_distances` and :func:`collision_halfspaces` for the
horizon × obstacle batches.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax import admm_qp
from croa_jax.geometry import box_polytope, box_vertices, ego_box, rotation
from croa_jax.types import Box, VehicleParams, validate_box, Tracer


@dataclasses.dataclass(frozen=True)
class CollisionSettings:
    """Settings of :func:`box_distance`.

    Attributes:
        method: ``"qp"`` (SPEC route: the distance QP by ``admm_qp``) or
            ``"exact"`` (closed-form closest points).
        qp: settings of the distance QP (``None``: eps 1e-8 in float64, 2e-6
            in float32, ``check_every=10``).
        touch_tol: distances below this (m) use the SAT direction for the
            duals, and only overlaps deeper than this count as penetrating
            duals (the direction ``(x − y)/d`` is ill-conditioned there).
        dual_gradient: if True, :func:`collision_halfspaces` lets gradients
            flow through the duals λ (the half-space's dependence on the
            nominal pose: the exact derivative of the planner's computation,
            needed by ``croa_jax.tuning``); False (default) treats them as
            constants (``stop_gradient``), like the paper's fixed λ̂.
    """

    method: str = "qp"
    qp: Optional[admm_qp.ADMMSettings] = None
    touch_tol: float = 1e-6
    dual_gradient: bool = False

    def qp_for(self, dtype) -> admm_qp.ADMMSettings:
        """QP settings: ``qp`` or, if ``None``, tolerances fitted to the dtype."""
        if self.qp is not None:
            return self.qp
        eps = 1e-8 if jnp.dtype(dtype) == jnp.float64 else 2e-6
        return admm_qp.ADMMSettings(eps_abs=eps, eps_rel=eps, max_iter=2000, check_every=10)

    def __post_init__(self):
        if self.method not in ("qp", "exact"):
            raise ValueError(f"method must be 'qp' or 'exact', got {self.method!r}")
        if self.qp is not None and not isinstance(self.qp, admm_qp.ADMMSettings):
            raise ValueError("qp must be None or an ADMMSettings")
        if not (np.isfinite(self.touch_tol) and self.touch_tol >= 0):
            raise ValueError(f"touch_tol must be finite and ≥ 0, got {self.touch_tol}")


class BoxDistance(NamedTuple):
    """Result of :func:`box_distance` (one pair; batched: leading dims).

    Attributes:
        distance: () distance between the footprints (0 if they overlap).
        lam: (4,) dual of box_b's polytope ``H y ≤ h``.
        mu: (4,) dual of box_a's polytope ``G x ≤ g``.
        penetrating: () bool, the footprints overlap with positive depth.
        point_a: (2,) closest point on box_a (if penetrating: the vertex of
            box_a furthest along −n).
        point_b: (2,) closest point on box_b (if penetrating: the vertex of
            box_b furthest along n).
        status: () int32, the QP status (``admm_qp.SOLVED`` ...;
            ``SOLVED`` for ``method="exact"``).
        signed_distance: () ``−λᵀh − μᵀg``: the distance, or minus the
            penetration depth when penetrating.
    """

    distance: jax.Array
    lam: jax.Array
    mu: jax.Array
    penetrating: jax.Array
    point_a: jax.Array
    point_b: jax.Array
    status: jax.Array
    signed_distance: jax.Array


def _face_duals(A: jax.Array, direction: jax.Array) -> jax.Array:
    """(4,) ``max(0, A_j·direction)``: nonneg weights with ``Aᵀw = direction``.

    Exact for a rectangle's polytope (rows ±e₁, ±e₂ of its frame).
    """
    return jnp.maximum(A @ direction, 0.0)


def _sat_axis(box_a: Box, box_b: Box):
    """Separating-axis direction of minimum penetration.

    Returns:
        n: (2,) unit axis oriented from box_b towards box_a; gap: () the
        largest signed gap over the 4 face axes (< 0: overlap depth −gap).
    """
    va, vb = box_vertices(box_a), box_vertices(box_b)
    Ga, _ = box_polytope(box_a)
    Hb, _ = box_polytope(box_b)
    axes = jnp.concatenate([Ga[:2], Hb[:2]])  # (4, 2)
    pa, pb = va @ axes.T, vb @ axes.T  # (4 vertices, 4 axes)
    gap_pos = pa.min(0) - pb.max(0)  # a on the + side of b along the axis
    gap_neg = pb.min(0) - pa.max(0)  # a on the − side
    use_pos = gap_pos >= gap_neg
    gap = jnp.where(use_pos, gap_pos, gap_neg)
    k = jnp.argmax(gap)
    n = jnp.where(use_pos[k], 1.0, -1.0) * axes[k]
    return n, gap[k]


def _closest_points_qp(box_a: Box, box_b: Box, qp_settings):
    """Closest points by the distance QP (boxes given in a frame centred between them)."""
    dtype = box_a.center.dtype
    origin = jnp.zeros((2,), dtype)
    G, g = box_polytope(box_a)
    H, h = box_polytope(box_b)
    g = g - G @ origin
    h = h - H @ origin
    I2 = jnp.eye(2, dtype=dtype)
    P = 2.0 * jnp.block([[I2, -I2], [-I2, I2]])
    q = jnp.zeros((4,), dtype)
    Z = jnp.zeros((4, 2), dtype)
    A = jnp.block([[G, Z], [Z, H]])
    l = jnp.full((8,), -jnp.inf, dtype)
    u = jnp.concatenate([g, h])
    init = admm_qp.QPInit(
        x=jnp.concatenate([box_a.center[:2], box_b.center[:2]]) - jnp.concatenate([origin, origin]),
        z=jnp.concatenate([G @ (box_a.center[:2] - origin), H @ (box_b.center[:2] - origin)]),
        y=jnp.zeros((8,), dtype),
    )
    sol = admm_qp.solve_qp(P, q, A, l, u, settings=qp_settings, init=init)
    return sol.x[:2] + origin, sol.x[2:] + origin, sol.status


def _point_box_closest(p: jax.Array, box: Box) -> jax.Array:
    """(2,) closest point of a box footprint to the point p."""
    R = rotation(box.yaw)
    local = R.T @ (p - box.center[:2])
    half = 0.5 * box.size[:2]
    return box.center[:2] + R @ jnp.clip(local, -half, half)


def _closest_points_exact(box_a: Box, box_b: Box):
    """Closest points of two disjoint rectangles in closed form (vertex–box)."""
    va, vb = box_vertices(box_a), box_vertices(box_b)
    qa_on_b = jax.vmap(lambda p: _point_box_closest(p, box_b))(va)  # (4, 2)
    qb_on_a = jax.vmap(lambda p: _point_box_closest(p, box_a))(vb)
    d1 = jnp.sum((va - qa_on_b) ** 2, axis=-1)
    d2 = jnp.sum((qb_on_a - vb) ** 2, axis=-1)
    i, j = jnp.argmin(d1), jnp.argmin(d2)
    first = d1[i] <= d2[j]
    xa = jnp.where(first, va[i], qb_on_a[j])
    yb = jnp.where(first, qa_on_b[i], vb[j])
    return xa, yb, jnp.asarray(admm_qp.SOLVED, jnp.int32)


def box_distance(box_a: Box, box_b: Box, settings: Optional[CollisionSettings] = None) -> BoxDistance:
    """Distance and dual variables (λ, μ) of two box footprints (SPEC §5).

    box_a plays the ego (``G x ≤ g``, dual ``mu``), box_b the obstacle
    (``H y ≤ h``, dual ``lam``). ``n = Hᵀλ`` points from box_b to box_a.

    Args:
        box_a: one box (center (3,), size (3,), yaw ()).
        box_b: one box.
        settings: :class:`CollisionSettings` (default: QP route).

    Returns:
        :class:`BoxDistance` with distance (), lam (4,), mu (4,), penetrating
        (), point_a (2,), point_b (2,), status (), signed_distance ().

    Raises:
        ValueError: on concrete boxes with bad shapes or values.
    """
    settings = CollisionSettings() if settings is None else settings
    for b in (box_a, box_b):
        validate_box(b)
        if not isinstance(b.yaw, Tracer) and np.ndim(b.yaw) != 0:
            raise ValueError(f"box_distance takes one box per argument (vmap for batches), got yaw shape {np.shape(b.yaw)}")
    dtype = jnp.result_type(box_a.center, box_b.center)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    # work in a frame centred between the boxes (float32 accuracy); the duals
    # are translation invariant, the points are shifted back at the end
    ca = jnp.asarray(box_a.center, dtype)
    cb = jnp.asarray(box_b.center, dtype)
    origin = 0.5 * (ca[:2] + cb[:2])
    shift = jnp.concatenate([origin, jnp.zeros((1,), dtype)])
    box_a = Box(center=ca - shift, size=jnp.asarray(box_a.size, dtype), yaw=jnp.asarray(box_a.yaw, dtype))
    box_b = Box(center=cb - shift, size=jnp.asarray(box_b.size, dtype), yaw=jnp.asarray(box_b.yaw, dtype))

    n_sat, gap = _sat_axis(box_a, box_b)
    # Overlapping / touching pairs take their duals from the SAT axis; their
    # QP (whose minimiser would not be unique) is replaced by one with box_b
    # moved 1 m clear along −n, so that every QP of a vmapped batch is well
    # posed and converges fast. Its result is not used.
    qp_ok = gap > settings.touch_tol
    away = jnp.where(qp_ok, 0.0, jnp.maximum(-gap, 0.0) + 1.0)
    shift_b = jnp.concatenate([-away * n_sat, jnp.zeros((1,), dtype)])
    box_b_qp = Box(center=box_b.center + shift_b, size=box_b.size, yaw=box_b.yaw)
    if settings.method == "qp":
        xa, yb, status = _closest_points_qp(box_a, box_b_qp, settings.qp_for(dtype))
    else:
        xa, yb, status = _closest_points_exact(box_a, box_b_qp)
    G, g = box_polytope(box_a)
    H, h = box_polytope(box_b)
    diff = xa - yb
    ss = jnp.sum(diff**2)
    d_pts = jnp.where(ss > 0, jnp.sqrt(jnp.where(ss > 0, ss, 1.0)), 0.0)  # NaN-free gradient at 0
    use_pts = qp_ok & (d_pts > settings.touch_tol)
    n = jnp.where(use_pts, diff / jnp.where(use_pts, d_pts, 1.0), n_sat)
    lam = _face_duals(H, n)
    mu = _face_duals(G, -n)
    signed = -lam @ h - mu @ g
    penetrating = gap < -settings.touch_tol
    distance = jnp.maximum(jnp.where(gap > 0, signed, 0.0), 0.0)
    # support points along the SAT axis when the boxes overlap
    va, vb = box_vertices(box_a), box_vertices(box_b)
    sa = va[jnp.argmin(va @ n)]
    sb = vb[jnp.argmax(vb @ n)]
    xt, yt, _ = _closest_points_exact(box_a, box_b)  # touching: contact points
    point_a = jnp.where(qp_ok, xa, jnp.where(penetrating, sa, xt))
    point_b = jnp.where(qp_ok, yb, jnp.where(penetrating, sb, yt))
    return BoxDistance(
        distance=distance,
        lam=lam,
        mu=mu,
        penetrating=penetrating,
        point_a=point_a + origin,
        point_b=point_b + origin,
        status=status,
        signed_distance=signed,
    )


TIE_EPS = 0.05  # |nᵀR e_i| below this counts as an active-vertex tie (≈ 3°)


def ego_support(n: jax.Array, theta: jax.Array, vehicle: VehicleParams, tie_eps: float = TIE_EPS):
    """Ego support σ(n, θ) = Σ_i half_i |nᵀR(θ)e_i| and its θ-derivative.

    ``σ`` is ``max_{x ∈ ego} (−n)ᵀ(x − p)``: how far the ego body reaches from
    its centre ``p`` towards ``−n``. The derivative is the one of the active
    vertex (the ego vertex minimising ``nᵀx``): ``half_i sign(p_i) p_i'`` with
    ``p_i = nᵀR e_i``. Near a tie (an ego face parallel to the separating
    face, ``|p_i| < tie_eps``, the common case of cars parked along the road)
    σ has a convex kink and no single slope is safe on both sides; there
    ``sign(p_i)`` is replaced by ``p_i / tie_eps`` (slope 0 at an exact tie),
    which halves the worst first-order error and keeps the linearisation
    continuous in the nominal pose.

    Args:
        n: (2,) direction (unit).
        theta: () ego heading.
        vehicle: ego parameters (static).

    Returns:
        sigma: (), dsigma: () ∂σ/∂θ.
    """
    dtype = n.dtype
    half = 0.5 * jnp.array([vehicle.length, vehicle.width], dtype=dtype)
    c, s = jnp.cos(theta), jnp.sin(theta)
    e1 = jnp.stack([c, s])
    e2 = jnp.stack([-s, c])
    p1, p2 = n @ e1, n @ e2  # nᵀR e_i
    dp1, dp2 = n @ e2, -(n @ e1)  # ∂/∂θ of nᵀR e_i
    s1 = jnp.clip(p1 / tie_eps, -1.0, 1.0)
    s2 = jnp.clip(p2 / tie_eps, -1.0, 1.0)
    sigma = half[0] * jnp.abs(p1) + half[1] * jnp.abs(p2)
    dsigma = half[0] * s1 * dp1 + half[1] * s2 * dp2
    return sigma, dsigma


def collision_halfspace(pose_nom: jax.Array, obstacle: Box, lam: jax.Array, vehicle: VehicleParams, d0):
    """Linear constraint ``a·s ≤ c`` on the ego pose for ``dist ≥ d0`` (SPEC §5).

    From the obstacle dual ``λ`` (``n = Hᵀλ``, normalised), the exact
    sufficient condition ``nᵀp − σ(n, θ) ≥ λᵀh + d0`` is linearised in θ at
    ``pose_nom``:  ``−nᵀp + σ'(θ₀) θ ≤ −λᵀh − d0 − σ(θ₀) + σ'(θ₀) θ₀``.
    It is exact in (x, y) and holds up to the θ-linearisation error of
    :func:`linearisation_error_bound`. For a penetrating nominal pose (λ from
    the SAT direction) the same formula asks the ego to leave the obstacle
    along ``n`` by the penetration depth plus ``d0`` (it may be infeasible in
    one MPC step; the planner should soften it).

    Args:
        pose_nom: (3,) nominal ego pose (x, y, θ) of the linearisation.
        obstacle: one obstacle box.
        lam: (4,) obstacle dual (from :func:`box_distance` at ``pose_nom``).
        vehicle: ego parameters (static).
        d0: () safety distance (may be traced; the constraint is linear in it).

    Returns:
        a: (3,), c: () with the constraint ``a @ s ≤ c``.
    """
    dtype = jnp.result_type(pose_nom, lam, obstacle.center)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    pose_nom = jnp.asarray(pose_nom, dtype)
    lam = jnp.asarray(lam, dtype)
    H, h = box_polytope(Box(center=jnp.asarray(obstacle.center, dtype), size=jnp.asarray(obstacle.size, dtype), yaw=jnp.asarray(obstacle.yaw, dtype)))
    n_raw = H.T @ lam
    norm = jnp.sqrt(jnp.sum(n_raw**2))
    safe = jnp.where(norm > 0, norm, 1.0)
    n = n_raw / safe
    support = (lam @ h) / safe  # max_{y∈O} nᵀy for face duals
    theta0 = pose_nom[2]
    sigma0, dsigma = ego_support(n, theta0, vehicle)
    a = jnp.stack([-n[0], -n[1], dsigma])
    c = -support - jnp.asarray(d0, dtype) - sigma0 + dsigma * theta0
    return a, c


def linearisation_error_bound(dtheta, vehicle: VehicleParams, tie: bool = True):
    """Bound on how much the half-space can over-state the clearance.

    If ``a·s ≤ c`` holds at a pose whose heading differs from the nominal one
    by ``dtheta``, the true distance is at least ``d0`` minus this bound
    (for separated nominal poses with the optimal λ).

    Args:
        dtheta: (...) heading deviation from ``pose_nom``.
        vehicle: ego parameters.
        tie: allow an active-vertex tie (ego face parallel to ``n``).

    Returns:
        (...) bound in metres: ``r Δθ²/2`` when the active vertex is unique
        (``|nᵀR e_i| ≥ TIE_EPS`` at θ₀ and no sign change of ``nᵀR e_i``
        up to θ); with ties add ``2 max(half)|Δθ|`` (at an exact tie the
        smoothed slope makes it ``max(half)|Δθ|``).
    """
    half = 0.5 * np.array([vehicle.length, vehicle.width])
    r = float(np.hypot(*half))
    dtheta = jnp.abs(dtheta)
    out = 0.5 * r * dtheta**2
    if tie:
        out = out + 2.0 * float(half.max()) * dtheta
    return out


def pairwise_distances(
    ego_poses: jax.Array, obstacles: Box, vehicle: VehicleParams, settings: Optional[CollisionSettings] = None
) -> BoxDistance:
    """Distances and duals of every (horizon step, obstacle) pair.

    Args:
        ego_poses: (H, 3) ego poses.
        obstacles: Box with leading K.
        vehicle: ego parameters (static).
        settings: :class:`CollisionSettings`.

    Returns:
        :class:`BoxDistance` with leading (H, K): distance (H, K), lam (H, K, 4),
        mu (H, K, 4), ...
    """
    settings = CollisionSettings() if settings is None else settings
    validate_box(obstacles)

    def one(pose, obs):
        return box_distance(ego_box(pose, vehicle), obs, settings)

    return jax.vmap(lambda p: jax.vmap(lambda o: one(p, o))(obstacles))(ego_poses)


def collision_halfspaces(
    ego_poses: jax.Array,
    obstacles: Box,
    vehicle: VehicleParams,
    d0,
    settings: Optional[CollisionSettings] = None,
):
    """Half-spaces ``a[h,k]·s_h ≤ c[h,k]`` at nominal poses (distance QPs batched).

    Args:
        ego_poses: (H, 3) nominal poses.
        obstacles: Box with leading K.
        vehicle: ego parameters (static).
        d0: () safety distance (traced, differentiable).
        settings: :class:`CollisionSettings`.

    Returns:
        a: (H, K, 3), c: (H, K), dist: :class:`BoxDistance` with leading (H, K)
        (duals are constants, ``jax.lax.stop_gradient``, unless ``settings.dual_gradient``).
    """
    settings = CollisionSettings() if settings is None else settings
    dist = pairwise_distances(ego_poses, obstacles, vehicle, settings)
    lam = dist.lam if settings.dual_gradient else jax.lax.stop_gradient(dist.lam)

    def one(pose, lam_k):
        return jax.vmap(lambda o, lk: collision_halfspace(pose, o, lk, vehicle, d0))(obstacles, lam_k)

    a, c = jax.vmap(one)(ego_poses, lam)
    return a, c, dist
