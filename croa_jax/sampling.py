"""Target samples and the occlusion probability C_occ (SPEC §3, paper Sec. III-A).

Notation: ``p`` (2,) is the robot (lidar) position, ``z`` (2,) a point of the
target, ``o_k`` (2,) and ``R_k`` the centre and radius of obstacle k's disc,
``K`` the number of obstacles and ``M`` the number of target samples
``g_1 … g_M ~ N(μ, Σ)`` with pdf ``Ξ``.

* Disc test, eq. 4: obstacle k hides ``p`` from ``z`` iff
  ``R_k / ||o_k − z|| ≥ dist(p, z, o_k) / ||p − z||``, evaluated without
  divisions as ``R_k ||p − z|| ≥ ||o_k − z|| dist``, where
  ``dist = |n·(p − o_k)|`` and ``n`` is the unit normal of the line through
  ``z`` and ``o_k`` (eq. 3, no division by ``z_x − o_x``), together with the
  between-ness conditions of the paper's footnote:
  ``(p − z)·(o_k − z) > 0`` and ``||o_k − z|| < ||p − z||``. A target point at
  an obstacle centre (``o_k = z``) fails the first one and is not occluded.
* Exact test (beyond the paper): some obstacle box footprint meets the
  segment ``p → z`` (``geometry.segment_intersects_box``).
* C_occ, eq. 5–6: ``Σ_i Q_i 1[g_i occluded]`` with the paper's weights
  ``Q_i = Ξ(g_i) / Σ_j Ξ(g_j)``.

  Note on eq. 6: the samples already come from ``Ξ``, so weighting them by
  ``Ξ`` again makes the self-normalised estimate converge (as M → ∞) to the
  probability under the density ∝ Ξ², i.e. under ``N(μ, Σ/2)``, not under
  ``N(μ, Σ)``. ``sample_target(..., weighting="pdf")`` (default, the paper)
  keeps eq. 6; ``weighting="uniform"`` gives ``Q_i = 1/M``, the plain Monte
  Carlo estimate of the probability under ``N(μ, Σ)``. Both are tested
  against brute force.
* Smooth relaxation (for gradients in ``p``): with temperature ``T`` (metres)
  and ``σ`` the logistic function, obstacle k's soft occlusion is
  ``σ(a_cone/T) σ(a_dir/T) σ(a_range/T)`` with the margins (all in metres)

    a_cone  = (R_k ||p − z|| − ||o_k − z|| dist) / ||o_k − z||   (eq. 4),
    a_dir   = (p − z)·(o_k − z) / ||o_k − z||,
    a_range = ||p − z|| − ||o_k − z||,

  and "any of K" becomes ``1 − Π_k (1 − occ_k)``. As ``T → 0`` this tends to
  the hard disc test wherever no margin is exactly 0.

Every function is written for one robot position (and one target point where
relevant); batch with ``jax.vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax import geometry
from croa_jax.types import Box, validate_box, Tracer

_MODELS = ("disc", "exact")
_WEIGHTINGS = ("pdf", "uniform")


def _concrete(*xs) -> bool:
    return not any(isinstance(x, Tracer) for x in xs)


def _check_shape(name: str, x, shape: tuple) -> None:
    got = np.shape(x)
    if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")
        raise ValueError(f"{name} must have shape {want}, got {got}")


def _check_finite(name: str, x) -> None:
    if _concrete(x) and not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"{name} has non-finite values")


# ----------------------------------------------------------------------------- samples (eq. 6)


def validate_covariance(cov, tol: float = 1e-9) -> None:
    """Raise ``ValueError`` unless a concrete ``cov`` is a symmetric PSD (2, 2) matrix.

    Args:
        cov: (2, 2) covariance.
        tol: relative tolerance for symmetry and for negative eigenvalues.
    """
    _check_shape("cov", cov, (2, 2))
    if not _concrete(cov):
        return
    c = np.asarray(cov, dtype=float)
    if not np.all(np.isfinite(c)):
        raise ValueError("cov has non-finite values")
    scale = max(np.abs(c).max(), 1e-300)
    if np.abs(c - c.T).max() > tol * scale:
        raise ValueError(f"cov must be symmetric, got {c.tolist()}")
    eig = np.linalg.eigvalsh(0.5 * (c + c.T))
    if eig.min() < -tol * scale:
        raise ValueError(f"cov must be positive semi-definite, got eigenvalues {eig.tolist()}")
    if eig.max() <= 0:
        raise ValueError("cov must not be zero")


def sample_target(key: jax.Array, mean: jax.Array, cov: jax.Array, num_samples: int, weighting: str = "pdf"):
    """Draw M target points ``g_i ~ N(μ, Σ)`` and their weights ``Q_i`` (eq. 6).

    Sampling uses the symmetric square root of Σ (eigendecomposition), so a
    singular PSD Σ works; the density is then taken on its support (pseudo-
    inverse Mahalanobis distance; the constant cancels in ``Q``).

    Args:
        key: PRNG key.
        mean: (2,) μ.
        cov: (2, 2) Σ, symmetric positive semi-definite.
        num_samples: M > 0, static.
        weighting: ``"pdf"`` for the paper's ``Q_i = Ξ(g_i) / Σ_j Ξ(g_j)``
            or ``"uniform"`` for ``Q_i = 1 / M`` (see the module docstring).

    Returns:
        samples: (M, 2); weights: (M,) non-negative, summing to 1.

    Raises:
        ValueError: on M ≤ 0, wrong shapes, a non-symmetric or non-PSD Σ, or
            an unknown weighting (raised before tracing).
    """
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)) or num_samples <= 0:
        raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
    if weighting not in _WEIGHTINGS:
        raise ValueError(f"weighting must be one of {_WEIGHTINGS}, got {weighting!r}")
    _check_shape("mean", mean, (2,))
    _check_finite("mean", mean)
    validate_covariance(cov)
    mean = jnp.asarray(mean)
    cov = jnp.asarray(cov, dtype=mean.dtype)
    cov = 0.5 * (cov + cov.T)
    lam, vec = jnp.linalg.eigh(cov)
    lam = jnp.maximum(lam, 0.0)
    normal = jax.random.normal(key, (int(num_samples), 2), dtype=mean.dtype)
    samples = mean[None] + (normal * jnp.sqrt(lam)[None]) @ vec.T
    if weighting == "uniform":
        weights = jnp.full((int(num_samples),), 1.0 / num_samples, dtype=mean.dtype)
        return samples, weights
    tol = jnp.finfo(mean.dtype).eps * 10 * jnp.max(lam)
    inv_lam = jnp.where(lam > tol, 1.0 / jnp.where(lam > tol, lam, 1.0), 0.0)
    proj = (samples - mean[None]) @ vec  # (M, 2) coordinates in the eigenbasis
    log_xi = -0.5 * jnp.sum(proj**2 * inv_lam[None], axis=-1)
    weights = jax.nn.softmax(log_xi)
    return samples, weights


# ----------------------------------------------------------------------------- occlusion tests


def _disc_terms(p, z, center, radius):
    """Pieces of eq. 4 for one obstacle: (cone margin ×||o−z||, dir, range, ||o−z||)."""
    d = center - z
    dn = jnp.sqrt(jnp.sum(d**2))
    safe_dn = jnp.where(dn > 0, dn, 1.0)
    n = jnp.stack([-d[1], d[0]]) / safe_dn
    dist = jnp.abs(jnp.dot(n, p - center))
    pz = jnp.sqrt(jnp.sum((p - z) ** 2))
    cone = radius * pz - dn * dist  # ≥ 0 ⇔ eq. 4
    direction = jnp.dot(p - z, d)  # > 0: obstacle on the z → p side
    rng = pz - dn  # > 0: obstacle closer to z than p is
    return cone, direction, rng, dn


def occluded_disc_single(p: jax.Array, z: jax.Array, center: jax.Array, radius: jax.Array) -> jax.Array:
    """Eq. 4 with the between-ness conditions for ONE obstacle disc.

    Args:
        p: (2,) robot position; z: (2,) target point; center: (2,) o_k;
        radius: () R_k.

    Returns:
        () bool.
    """
    cone, direction, rng, _ = _disc_terms(p, z, center, radius)
    return (cone >= 0) & (direction > 0) & (rng > 0)


def occluded_disc(p: jax.Array, z: jax.Array, centers: jax.Array, radii: jax.Array) -> jax.Array:
    """Whether any obstacle disc hides ``p`` from ``z`` (eq. 4 + between-ness).

    Args:
        p: (2,) robot position.
        z: (2,) target point.
        centers: (K, 2) disc centres o_k.
        radii: (K,) disc radii R_k.

    Returns:
        () bool.

    Raises:
        ValueError: on wrong shapes (checked before tracing).
    """
    _check_shape("p", p, (2,))
    _check_shape("z", z, (2,))
    _check_shape("centers", centers, (None, 2))
    _check_shape("radii", radii, (np.shape(centers)[0],))
    hits = jax.vmap(occluded_disc_single, in_axes=(None, None, 0, 0))(jnp.asarray(p), jnp.asarray(z), jnp.asarray(centers), jnp.asarray(radii))
    return jnp.any(hits)


_RADII = ("enclosing", "area", "inscribed")


def obstacle_radii(boxes: Box, kind: str = "enclosing") -> jax.Array:
    """Disc radii R_k that stand for box footprints in the disc model (eq. 4).

    ``"enclosing"`` (the default of :func:`occlusion_probability`) is
    ``geometry.disc_radius``, half the footprint diagonal: conservative, it
    hides at least what the box hides, but for 5.1 × 2.0 m cars side by side
    in adjacent lanes the discs (R ≈ 2.74 m, centres 3.5 m apart) overlap and
    close the narrow gap of the multilane scenario. ``"area"`` is the disc of
    equal area, ``sqrt(l w / π)``; ``"inscribed"`` is half the width (the
    largest disc inside the box: optimistic, never hides what the box does not
    hide within its width).

    Args:
        boxes: boxes with leading K.
        kind: one of ``"enclosing"``, ``"area"``, ``"inscribed"``.

    Returns:
        (K,) radii.
    """
    if kind not in _RADII:
        raise ValueError(f"kind must be one of {_RADII}, got {kind!r}")
    _check_boxes(boxes)
    lw = boxes.size[:, :2]
    if kind == "enclosing":
        return jax.vmap(geometry.disc_radius)(boxes)
    if kind == "area":
        return jnp.sqrt(lw[:, 0] * lw[:, 1] / jnp.pi)
    return 0.5 * jnp.min(lw, axis=-1)


def _check_boxes(boxes: Box) -> None:
    if np.ndim(boxes.yaw) != 1:
        raise ValueError(f"boxes must have exactly one leading dimension K, got yaw shape {np.shape(boxes.yaw)}")
    validate_box(boxes)


def occluded_exact(p: jax.Array, z: jax.Array, boxes: Box) -> jax.Array:
    """Whether any obstacle box footprint meets the segment ``p → z``.

    Args:
        p: (2,) robot position.
        z: (2,) target point.
        boxes: obstacle boxes with leading K.

    Returns:
        () bool.

    Raises:
        ValueError: on wrong shapes or invalid boxes (checked before tracing).
    """
    _check_shape("p", p, (2,))
    _check_shape("z", z, (2,))
    _check_boxes(boxes)
    hits = jax.vmap(geometry.segment_intersects_box, in_axes=(None, None, 0))(jnp.asarray(p), jnp.asarray(z), boxes)
    return jnp.any(hits)


def _check_samples(p, samples, weights) -> None:
    _check_shape("p", p, (2,))
    _check_shape("samples", samples, (None, 2))
    _check_shape("weights", weights, (np.shape(samples)[0],))
    if np.shape(samples)[0] == 0:
        raise ValueError("need at least one sample")
    if _concrete(weights):
        w = np.asarray(weights)
        if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError("weights must be finite, non-negative and not all zero")


def occlusion_probability(
    p: jax.Array, samples: jax.Array, weights: jax.Array, boxes: Box, model: str = "disc", radii: jax.Array | None = None
) -> jax.Array:
    """Weighted fraction of target samples hidden from ``p`` (eq. 5–6).

    ``C_occ(p) = Σ_i Q_i 1[g_i occluded] / Σ_i Q_i``.

    Args:
        p: (2,) robot position.
        samples: (M, 2) target samples g_i.
        weights: (M,) weights Q_i (non-negative; normalised here).
        boxes: obstacle boxes with leading K.
        model: ``"disc"`` (eq. 4 with centres = box centres and radii
            ``radii`` or, by default, the enclosing disc
            ``geometry.disc_radius``) or ``"exact"`` (segment vs box).
        radii: optional (K,) disc radii for ``model="disc"``.

    Returns:
        () occlusion probability in [0, 1].

    Raises:
        ValueError: on an unknown model, wrong shapes, bad weights or boxes.
    """
    if model not in _MODELS:
        raise ValueError(f"model must be one of {_MODELS}, got {model!r}")
    _check_samples(p, samples, weights)
    _check_boxes(boxes)
    p, samples = jnp.asarray(p), jnp.asarray(samples)
    weights = jnp.asarray(weights, dtype=samples.dtype)
    if model == "disc":
        k = np.shape(boxes.yaw)[0]
        if radii is None:
            radii = jax.vmap(geometry.disc_radius)(boxes)
        _check_shape("radii", radii, (k,))
        centers = boxes.center[:, :2]
        occ = jax.vmap(lambda z: occluded_disc(p, z, centers, radii))(samples)
    else:
        if radii is not None:
            raise ValueError("radii is only used with model='disc'")
        occ = jax.vmap(lambda z: occluded_exact(p, z, boxes))(samples)
    return jnp.sum(weights * occ) / jnp.sum(weights)


def occluded_disc_smooth(p: jax.Array, z: jax.Array, centers: jax.Array, radii: jax.Array, temperature) -> jax.Array:
    """Sigmoid relaxation of :func:`occluded_disc` (see the module docstring).

    Args:
        p: (2,) robot position; z: (2,) target point;
        centers: (K, 2); radii: (K,); temperature: () T > 0 in metres.

    Returns:
        () soft occlusion in [0, 1], differentiable in ``p``.
    """
    _check_shape("p", p, (2,))
    _check_shape("z", z, (2,))
    _check_shape("centers", centers, (None, 2))
    _check_shape("radii", radii, (np.shape(centers)[0],))
    _check_temperature(temperature)

    def one(center, radius):
        cone, direction, rng, dn = _disc_terms(p, z, center, radius)
        safe_dn = jnp.where(dn > 0, dn, 1.0)
        a_cone = jnp.where(dn > 0, cone / safe_dn, -jnp.inf)
        a_dir = jnp.where(dn > 0, direction / safe_dn, -jnp.inf)
        return jax.nn.sigmoid(a_cone / temperature) * jax.nn.sigmoid(a_dir / temperature) * jax.nn.sigmoid(rng / temperature)

    occ = jax.vmap(one)(jnp.asarray(centers), jnp.asarray(radii))
    return 1.0 - jnp.prod(1.0 - occ)


def _check_temperature(temperature) -> None:
    if _concrete(temperature):
        t = np.asarray(temperature)
        if t.shape != () or not np.isfinite(t) or t <= 0:
            raise ValueError(f"temperature must be a positive finite scalar, got {temperature!r}")


def occlusion_probability_smooth(
    p: jax.Array, samples: jax.Array, weights: jax.Array, centers: jax.Array, radii: jax.Array, temperature
) -> jax.Array:
    """Differentiable occlusion probability ``Σ_i Q_i occ_T(p, g_i) / Σ_i Q_i``.

    Args:
        p: (2,) robot position.
        samples: (M, 2) target samples.
        weights: (M,) weights (normalised here).
        centers: (K, 2) disc centres; radii: (K,) disc radii.
        temperature: () T > 0 in metres; T → 0 recovers the hard disc model.

    Returns:
        () soft occlusion probability in [0, 1].
    """
    _check_samples(p, samples, weights)
    _check_shape("centers", centers, (None, 2))
    _check_shape("radii", radii, (np.shape(centers)[0],))
    _check_temperature(temperature)
    samples = jnp.asarray(samples)
    weights = jnp.asarray(weights, dtype=samples.dtype)
    occ = jax.vmap(lambda z: occluded_disc_smooth(p, z, centers, radii, temperature))(samples)
    return jnp.sum(weights * occ) / jnp.sum(weights)
