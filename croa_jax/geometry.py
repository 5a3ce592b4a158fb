"""Planar box geometry: polytopes, vertices and exact membership tests.

Notation (SPEC §2): a box footprint is the polytope ``{x ∈ R² : A x ≤ b}``
with four rows, rotation and translation folded into ``(A, b)``. Rows are
ordered +length, +width, −length, −width in the box frame, so ``A[j]`` is the
outward unit normal of face j and ``b[j] = A[j]·c + half_extent_j``. The ego
box at pose ``s = (x, y, θ)`` is ``G(s) x ≤ g(s)`` and obstacle k is
``H_k y ≤ h_k`` (paper Sec. III-C).

Every function is written for one box (or one point/segment) and is batched
with ``jax.vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from croa_jax.types import Box, VehicleParams


def rotation(theta: jax.Array) -> jax.Array:
    """(2, 2) rotation matrix of angle ``theta`` (scalar)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.array([[c, -s], [s, c]])


def footprint_polytope(center: jax.Array, yaw: jax.Array, half_extents: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Half-space form of a rotated rectangle.

    Args:
        center: (2,) centre.
        yaw: () heading.
        half_extents: (2,) half length, half width.

    Returns:
        A: (4, 2) outward unit normals; b: (4,) offsets, so the rectangle is
        ``{x : A x ≤ b}``.
    """
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    ex = jnp.stack([c, s])  # body x axis in the world
    ey = jnp.stack([-s, c])  # body y axis in the world
    A = jnp.stack([ex, ey, -ex, -ey])
    half = jnp.concatenate([half_extents, half_extents])
    b = A @ center + half
    return A, b


def box_polytope(box: Box) -> tuple[jax.Array, jax.Array]:
    """Footprint polytope of one :class:`~croa_jax.types.Box`.

    Args:
        box: one box (center (3,), size (3,), yaw ()).

    Returns:
        A: (4, 2), b: (4,) with footprint ``{x : A x ≤ b}``.
    """
    return footprint_polytope(box.center[:2], box.yaw, 0.5 * box.size[:2])


def ego_polytope(pose: jax.Array, vehicle: VehicleParams) -> tuple[jax.Array, jax.Array]:
    """Ego footprint ``G(s) x ≤ g(s)`` at pose ``s``.

    Args:
        pose: (3,) x, y, θ of the ego body centre.
        vehicle: ego parameters (static).

    Returns:
        G: (4, 2), g: (4,).
    """
    half = 0.5 * jnp.array([vehicle.length, vehicle.width], dtype=pose.dtype)
    return footprint_polytope(pose[:2], pose[2], half)


def ego_box(pose: jax.Array, vehicle: VehicleParams) -> Box:
    """The ego body as a :class:`Box` at pose ``s`` (standing on the ground).

    Args:
        pose: (3,) x, y, θ.
        vehicle: ego parameters (static).

    Returns:
        A box with center (3,), size (3,), yaw ().
    """
    size = jnp.array([vehicle.length, vehicle.width, vehicle.height], dtype=pose.dtype)
    center = jnp.concatenate([pose[:2], 0.5 * size[2:3]])
    return Box(center=center, size=size, yaw=pose[2])


def footprint_vertices(center: jax.Array, yaw: jax.Array, half_extents: jax.Array) -> jax.Array:
    """Corners of a rotated rectangle, counter-clockwise.

    Args:
        center: (2,), yaw: (), half_extents: (2,).

    Returns:
        (4, 2) vertices at (+l, +w), (−l, +w), (−l, −w), (+l, −w) in the
        box frame (l, w the half extents).
    """
    signs = jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=center.dtype)
    local = signs * half_extents[None, :]
    return center[None, :] + local @ rotation(yaw).T


def box_vertices(box: Box) -> jax.Array:
    """(4, 2) footprint corners (counter-clockwise) of one box."""
    return footprint_vertices(box.center[:2], box.yaw, 0.5 * box.size[:2])


def to_box_frame(point: jax.Array, box: Box) -> jax.Array:
    """(2,) coordinates of a world point in the box's frame (centre origin)."""
    return rotation(box.yaw).T @ (point - box.center[:2])


def point_in_box(point: jax.Array, box: Box) -> jax.Array:
    """Whether a point lies in a box footprint (boundary included).

    Args:
        point: (2,) world point.
        box: one box.

    Returns:
        () bool.
    """
    q = to_box_frame(point, box)
    return jnp.all(jnp.abs(q) <= 0.5 * box.size[:2])


def point_box_distance(point: jax.Array, box: Box) -> jax.Array:
    """Planar distance from a point to a box footprint as a solid rectangle (0 on or inside it).

    The norm of the point's box-frame coordinates' excess over the half
    extents. A double ``where`` keeps the gradient finite where it is 0.

    Args:
        point: (2,) world point.
        box: one box.

    Returns:
        () distance in metres (≥ 0).
    """
    excess = jnp.maximum(jnp.abs(to_box_frame(point, box)) - 0.5 * box.size[:2], 0.0)
    sq = jnp.dot(excess, excess)
    return jnp.where(sq > 0.0, jnp.sqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)


def segment_intersects_box(p: jax.Array, z: jax.Array, box: Box) -> jax.Array:
    """Exact test: does the closed segment p→z meet the box footprint?

    Liang–Barsky clipping of the segment against the box's two slabs in the
    box frame; no division by a zero direction component.

    Args:
        p: (2,) segment start (e.g. the robot).
        z: (2,) segment end (e.g. a target sample).
        box: one box.

    Returns:
        () bool, true if the segment and the rectangle share a point.
    """
    a = to_box_frame(p, box)
    d = to_box_frame(z, box) - a
    half = 0.5 * box.size[:2]
    tiny = jnp.finfo(d.dtype).tiny
    parallel = jnp.abs(d) <= tiny
    safe_d = jnp.where(parallel, 1.0, d)
    t1 = (-half - a) / safe_d
    t2 = (half - a) / safe_d
    t_lo = jnp.where(parallel, -jnp.inf, jnp.minimum(t1, t2))
    t_hi = jnp.where(parallel, jnp.inf, jnp.maximum(t1, t2))
    inside_slab = jnp.where(parallel, jnp.abs(a) <= half, True)
    t_enter = jnp.maximum(jnp.max(t_lo), 0.0)
    t_exit = jnp.minimum(jnp.min(t_hi), 1.0)
    return jnp.all(inside_slab) & (t_enter <= t_exit)


def boxes_overlap(box_a: Box, box_b: Box) -> jax.Array:
    """Separating-axis test for two rotated rectangles (touching counts).

    Args:
        box_a, box_b: one box each.

    Returns:
        () bool.
    """
    va, vb = box_vertices(box_a), box_vertices(box_b)
    Aa, _ = box_polytope(box_a)
    Ab, _ = box_polytope(box_b)
    axes = jnp.concatenate([Aa[:2], Ab[:2]])  # (4, 2)
    pa, pb = va @ axes.T, vb @ axes.T  # (4 vertices, 4 axes)
    separated = (pa.max(0) < pb.min(0)) | (pb.max(0) < pa.min(0))
    return ~jnp.any(separated)


def disc_radius(box: Box) -> jax.Array:
    """() radius of the disc about the centre that encloses the footprint."""
    return 0.5 * jnp.linalg.norm(box.size[:2])
