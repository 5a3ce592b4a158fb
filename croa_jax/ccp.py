"""Convex-concave (CCP) surrogate of the occlusion constraints, SPEC §4, paper eqs. 7–9.

Notation (paper Sec. III-B): ``p = p_{t+H}`` (2,) is the ego position at the
horizon end, ``g_i`` (2,) the i-th of ``M`` samples of the target point with
weight ``Q_i`` (eq. 6), ``o_k`` (2,) and ``R_k`` the centre and radius of the
k-th obstacle's disc. With ``e_ik = o_k − g_i``, ``a_ik = ||e_ik||²`` and the
distance from ``p`` to the line through ``g_i`` and ``o_k``

    dist(p, g_i, o_k) = |n_ik · (p − o_k)|,   n_ik = e_ik^⊥ / ||e_ik||    (eq. 3)

the occlusion test of eq. 4 is ``R_k² ||p − g_i||² ≥ a_ik dist²`` and the
per-sample slack constraint (7c) is ``Φ_ik(p, ξ_i) + Θ_ik(p) ≤ 0`` with

    Φ_ik(p, ξ) = R_k² ||p − g_i||² / ξ                (convex: perspective of a quadratic)
    Θ_ik(p)    = −a_ik dist²(p, g_i, o_k) = −(e_ik × (p − o_k))²   (concave quadratic)

(``×`` is the planar cross product; the second form needs no division at all).
CCP replaces Θ by its first-order expansion ``Θ̂_ik(p | p*)`` (eq. 9), an
upper bound of Θ that touches it in value and gradient at ``p*``; the gap is
exactly ``(e_ik × (p − p*))² ≥ 0``.

Between-ness (SPEC §3, paper footnote 2): constraint (7c) is imposed for pair
(i, k) only when the obstacle lies between sample and ego:
``(p − g_i)·(o_k − g_i) > 0`` and ``||o_k − g_i|| < ||p − g_i||``.

Closed-form {w, ξ} update for fixed p (:func:`xi_w_update`): the optimum of
``P_1`` activates (7b)–(7c) (paper, after eq. 7), so
``ξ_i = max_{k between} R_k² ||p − g_i||² / (a_ik dist²)`` and
``w_i = [ξ_i − 1]^+``. With no obstacle between, (7c) is void and we return
``ξ_i = 0`` (the smallest value the remaining constraints allow, since the
ratio is non-negative) and hence ``w_i = 0``. On the line of sight
(``dist = 0``) the ratio is infinite; it is capped at ``xi_max``.

QP form used by the MPC (:func:`ccp_rows`). A QP takes only linear rows, so
the constraint is handled as follows, and this is a *first-order*, not an
inner, approximation:

* ``ξ`` is eliminated. ``||w||_0`` only depends on whether ``ξ_i ≤ 1``, so we
  evaluate (7c) at ``ξ_i = 1`` (the "visible" threshold) and put a
  non-negative slack ``ω_i`` on its residual normalised by ``a_ik ||p* − g_i||²``:

      f̂_ik(p) = [Φ̂_ik(p, 1 | p*) + Θ̂_ik(p | p*)] / (a_ik ||p* − g_i||²) ≤ ω_i,   ω_i ≥ 0.

  At ``p = p*`` the normalised residual is ``f_ik = sin²θ_ik − sin²β_ik
  = (R_k²/a_ik)(1 − 1/ξ_ik)``, which is positive iff ``ξ_ik > 1``; so
  ``ω_i > 0 ⇔ w_i > 0`` and ``||ω||_0 = ||w||_0``: the two slack families have
  the same support, but ``ω_i ≤ sin²θ ≤ 1`` is bounded (rows are O(1)) while
  the paper's ``w_i`` blows up in the deep shadow. :func:`omega_update` is
  the closed form of ω for fixed p.
* The convex ``Φ(p, 1) = R²||p − g||²`` is replaced by its tangent
  ``Φ̂(p | p*)``; a tangent of a convex function *under*-estimates it, so the
  surrogate row may admit slightly occluded points (error
  ``R²||p − p*||² / (a ||p* − g||²)``, second order in the step). The MPC
  bounds it with a trust region on ``p_H`` and re-evaluates at the next iterate
  (penalty alternation, SPEC §6).
* ``||ω||_0`` is relaxed by a reweighted ℓ1 norm ``Σ_i Q_i ω_i / (ω_i* + ε)``
  with ``ω*`` the closed-form update at the expansion point (Candès, Wakin &
  Boyd 2008); at ``ω = ω*`` each occluded sample costs ≈ ``Q_i``, as in eq. 7a.

Disc model. Every function accepts one disc per obstacle (``centers`` (K, 2),
``radii`` (K,), the paper's model) or one disc per (sample, obstacle) pair
(``(M, K, 2)``, ``(M, K)``). The MPC uses :func:`shadow_discs`, whose cone
from each sample is the box's exact angular shadow: a single enclosing disc per
car closes the narrow gap between two neighbouring cars, which is the case
CROA is meant to exploit (beyond the paper; the constraint's form is unchanged
because the discs do not depend on p).

Every function is written for one sample/obstacle pair or one end point and
batched with ``jax.vmap`` inside.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax.types import Tracer

XI_MAX = 1e6


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """() planar cross product a × b of (2,) vectors."""
    return a[0] * b[1] - a[1] * b[0]


def is_between(p: jax.Array, g: jax.Array, o: jax.Array) -> jax.Array:
    """SPEC §3 between-ness: obstacle centre ``o`` lies between sample ``g`` and ego ``p``.

    Args:
        p: (2,) ego position. g: (2,) target sample. o: (2,) obstacle centre.

    Returns:
        () bool, ``(p − g)·(o − g) > 0`` and ``||o − g|| < ||p − g||``.
    """
    pg, og = p - g, o - g
    return (jnp.dot(pg, og) > 0) & (jnp.dot(og, og) < jnp.dot(pg, pg))


def line_dist_sq(p: jax.Array, g: jax.Array, o: jax.Array) -> jax.Array:
    """Squared distance from ``p`` to the line through ``g`` and ``o`` (eq. 3).

    Computed as ``(n·(p − o))²`` with ``n`` the unit normal of the line.

    Args:
        p, g, o: (2,) points (``g ≠ o``).

    Returns:
        () dist².
    """
    e = o - g
    return _cross(e, p - o) ** 2 / jnp.dot(e, e)


def phi(p: jax.Array, xi: jax.Array, g: jax.Array, radius: jax.Array) -> jax.Array:
    """Convex part ``Φ_ik(p, ξ) = R_k² ||p − g_i||² / ξ`` of (7c) (``ξ > 0``).

    Args:
        p: (2,) ego end position. xi: () slack ξ_i > 0. g: (2,) sample. radius: () R_k.

    Returns:
        () Φ value.
    """
    d = p - g
    return radius**2 * jnp.dot(d, d) / xi


def theta(p: jax.Array, g: jax.Array, o: jax.Array) -> jax.Array:
    """Concave part ``Θ_ik(p) = −||o_k − g_i||² dist²(p, g_i, o_k) = −(e × (p − o))²``.

    Args:
        p: (2,) ego end position. g: (2,) sample. o: (2,) obstacle centre.

    Returns:
        () Θ value (≤ 0).
    """
    return -(_cross(o - g, p - o) ** 2)


def theta_grad(p: jax.Array, g: jax.Array, o: jax.Array) -> jax.Array:
    """(2,) gradient of :func:`theta` in ``p``: ``−2 (e × (p − o)) e^⊥`` with ``e^⊥ = (−e_y, e_x)``."""
    e = o - g
    return -2.0 * _cross(e, p - o) * jnp.stack([-e[1], e[0]])


def theta_hat(p: jax.Array, p_star: jax.Array, g: jax.Array, o: jax.Array) -> jax.Array:
    """First-order expansion ``Θ̂_ik(p | p*) = Θ(p*) + ∇Θ(p*)·(p − p*)`` (eq. 9).

    Args:
        p: (2,) evaluation point. p_star: (2,) expansion point. g: (2,) sample.
        o: (2,) obstacle centre.

    Returns:
        () Θ̂ value; ``Θ̂ ≥ Θ`` everywhere with equality (and equal gradient) at ``p*``.
    """
    return theta(p_star, g, o) + jnp.dot(theta_grad(p_star, g, o), p - p_star)


def _pair_ratio(p, g, o, radius, xi_max):
    """(ratio, between) for one (i, k): ``R² ||p − g||² / (a dist²)`` capped at ``xi_max``."""
    d = p - g
    num = radius**2 * jnp.dot(d, d)
    den = _cross(o - g, p - o) ** 2  # = a * dist²
    ratio = jnp.where(den * xi_max > num, num / jnp.where(den > 0, den, 1.0), xi_max)
    return ratio, is_between(p, g, o)


def _check_shapes(p, samples, centers, radii) -> None:
    if np.shape(p) != (2,):
        raise ValueError(f"p must have shape (2,), got {np.shape(p)}")
    if len(np.shape(samples)) != 2 or np.shape(samples)[1] != 2:
        raise ValueError(f"samples must have shape (M, 2), got {np.shape(samples)}")
    M = np.shape(samples)[0]
    cs = np.shape(centers)
    if not ((len(cs) == 2 and cs[1] == 2) or (len(cs) == 3 and cs[0] == M and cs[2] == 2)):
        raise ValueError(f"centers must have shape (K, 2) or (M, K, 2), got {cs}")
    K = cs[-2]
    if np.shape(radii) not in ((K,), (M, K)):
        raise ValueError(f"radii must have shape (K,) = ({K},) or (M, K) = ({M}, {K}), got {np.shape(radii)}")
    if not isinstance(radii, Tracer) and np.any(np.asarray(radii) <= 0):
        raise ValueError("obstacle radii must be positive")


def _radii_mk(radii, samples):
    """Broadcast radii (K,) or (M, K) to (M, K)."""
    radii = jnp.asarray(radii)
    if radii.ndim == 1:
        radii = jnp.broadcast_to(radii[None, :], (samples.shape[0], radii.shape[0]))
    return radii


def _centers_mk(centers, samples):
    """Broadcast centres (K, 2) or (M, K, 2) to (M, K, 2)."""
    centers = jnp.asarray(centers)
    if centers.ndim == 2:
        centers = jnp.broadcast_to(centers[None], (samples.shape[0],) + centers.shape)
    return centers


def shadow_discs(samples: jax.Array, boxes) -> tuple[jax.Array, jax.Array]:
    """Per-pair discs ``(o_ik, R_ik)`` whose cone from ``g_i`` is box k's exact angular shadow.

    Beyond the paper (one disc (o_k, R_k) per obstacle, whose cone from a
    sample overestimates a long box's shadow and closes the narrow gap
    between two neighbouring cars — the very case CROA targets): for sample
    ``g_i`` the footprint corners of box k span the angles ``[φ_min, φ_max]``
    about the direction to the box centre; the disc is centred on the bisector
    at the centre's projected distance ``D``, with ``R = D sin((φ_max − φ_min)/2)``.
    Its cone from ``g_i`` is exactly the box's shadow cone, so eq. 4 with these
    discs is the exact test for ego positions beyond ``o_ik``. (7c) keeps its
    form since ``(o_ik, R_ik)`` do not depend on ``p``.

    Args:
        samples: (M, 2) target samples (outside the boxes).
        boxes: Box with leading K.

    Returns:
        centers: (M, K, 2); radii: (M, K) > 0.
    """
    from croa_jax import geometry  # local import keeps ccp free of geometry at import time

    verts = jax.vmap(geometry.box_vertices)(boxes)  # (K, 4, 2)
    centers = boxes.center[:, :2]

    def one(g, o, v):
        d = o - g
        D0 = jnp.sqrt(jnp.dot(d, d))
        u = d / jnp.maximum(D0, 1e-9)
        rel = v - g[None, :]
        ang = jnp.arctan2(rel[:, 0] * u[1] * -1.0 + rel[:, 1] * u[0], rel @ u)  # angle of each corner from u
        lo, hi = jnp.min(ang), jnp.max(ang)
        mid = 0.5 * (lo + hi)
        half = jnp.clip(0.5 * (hi - lo), 1e-4, 0.45 * jnp.pi)
        c, s = jnp.cos(mid), jnp.sin(mid)
        bis = jnp.stack([c * u[0] - s * u[1], s * u[0] + c * u[1]])
        D = jnp.maximum(D0 * c, 1e-3)
        return g + D * bis, D * jnp.sin(half)

    return jax.vmap(lambda g: jax.vmap(one, (None, 0, 0))(g, centers, verts))(samples)


def xi_w_update(
    p: jax.Array, samples: jax.Array, centers: jax.Array, radii: jax.Array, xi_max: float = XI_MAX
) -> tuple[jax.Array, jax.Array]:
    """Closed-form {ξ, w} subproblem of ``P_1`` for fixed ``p`` (paper after eq. 7).

    ``ξ_i = max over obstacles k between g_i and p of R_k²||p − g_i||² / (a_ik dist²)``
    (0 when none is between), ``w_i = [ξ_i − 1]^+``.

    Args:
        p: (2,) ego end position.
        samples: (M, 2) target samples g_i.
        centers: (K, 2) obstacle disc centres o_k, or (M, K, 2) per-pair centres.
        radii: (K,) obstacle disc radii R_k, or (M, K) per-pair radii R_ik.
        xi_max: cap of the ratio on the line of sight (dist = 0).

    Returns:
        xi: (M,) slacks ξ_i ≥ 0; w: (M,) ``[ξ_i − 1]^+``.
    """
    _check_shapes(p, samples, centers, radii)
    radii = _radii_mk(radii, samples)
    per_pair = jax.vmap(jax.vmap(_pair_ratio, (None, None, 0, 0, None)), (None, 0, 0, 0, None))
    ratio, between = per_pair(p, samples, _centers_mk(centers, samples), radii, xi_max)  # (M, K)
    xi = jnp.max(jnp.where(between, ratio, 0.0), axis=1)
    return xi, jnp.maximum(xi - 1.0, 0.0)


def _normalised_residual(p, p_star, g, o, radius):
    """f̂_ik(p) for one pair (see module docstring)."""
    e = o - g
    a = jnp.dot(e, e)
    ds = p_star - g
    b_star = jnp.dot(ds, ds)
    phi_lin = radius**2 * (b_star + 2.0 * jnp.dot(ds, p - p_star))
    return (phi_lin + theta_hat(p, p_star, g, o)) / (a * b_star)


def omega_update(p: jax.Array, samples: jax.Array, centers: jax.Array, radii: jax.Array) -> jax.Array:
    """Closed-form normalised slack ``ω_i = [max_{k between} sin²θ_ik − sin²β_ik]^+`` for fixed p.

    ``sin²θ_ik = R_k² / ||o_k − g_i||²``, ``sin²β_ik = dist²/||p − g_i||²``;
    ``ω_i > 0`` iff sample i is occluded by the disc model (eq. 4) iff ``w_i > 0``.

    Args:
        p: (2,) ego end position. samples: (M, 2). centers: (K, 2) or (M, K, 2). radii: (K,) or (M, K).

    Returns:
        (M,) ω ≥ 0 (0 when no obstacle is between).
    """
    _check_shapes(p, samples, centers, radii)

    def pair(g, o, r):
        return _normalised_residual(p, p, g, o, r), is_between(p, g, o)

    f, between = jax.vmap(jax.vmap(pair, (None, 0, 0)), (0, 0, 0))(samples, _centers_mk(centers, samples), _radii_mk(radii, samples))
    return jnp.maximum(jnp.max(jnp.where(between, f, 0.0), axis=1), 0.0)


def ccp_rows(
    p_star: jax.Array, samples: jax.Array, centers: jax.Array, radii: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Linear QP rows of the CCP-linearised occlusion constraints at the horizon end.

    Row (i, k): ``G_ik · p − ω_i ≤ h_ik``, the tangent of the normalised residual
    ``f̂_ik(p) ≤ ω_i`` at ``p*`` (module docstring), imposed only where obstacle
    k is between sample i and ``p*`` (``active``); inactive rows are to be
    dropped (e.g. infinite upper bound).

    Args:
        p_star: (2,) expansion point (previous solution's p_H).
        samples: (M, 2) target samples g_i.
        centers: (K, 2) obstacle centres o_k, or (M, K, 2) per-pair centres.
        radii: (K,) obstacle radii R_k, or (M, K) per-pair radii.

    Returns:
        G: (M, K, 2) row coefficients on p; h: (M, K) right-hand sides;
        active: (M, K) bool.
    """
    _check_shapes(p_star, samples, centers, radii)

    def pair(g, o, r):
        f = lambda q: _normalised_residual(q, p_star, g, o, r)  # noqa: E731  (affine in q)
        val, grad = jax.value_and_grad(f)(p_star)
        return grad, jnp.dot(grad, p_star) - val, is_between(p_star, g, o)

    return jax.vmap(jax.vmap(pair, (None, 0, 0)), (0, 0, 0))(samples, _centers_mk(centers, samples), _radii_mk(radii, samples))


def reweighted_cost(weights: jax.Array, omega_star: jax.Array, eps: float) -> jax.Array:
    """(M,) linear cost on ω: ``Q_i / (ω_i* + ε)`` (reweighted ℓ1 surrogate of ``Σ Q_i ||w_i||_0``).

    Args:
        weights: (M,) sample weights Q_i (eq. 6).
        omega_star: (M,) ω at the expansion point.
        eps: > 0 reweighting floor.
    """
    if not isinstance(eps, Tracer) and not eps > 0:
        raise ValueError(f"eps must be positive, got {eps}")
    return weights / (omega_star + eps)
