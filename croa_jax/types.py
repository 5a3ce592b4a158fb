"""Containers shared by every module of ``croa_jax``.

Notation (SPEC §2): a planar pose is ``s = (x, y, θ)``, a control is
``u = (v, ψ)`` (speed, steering angle). Every vehicle is a box with centre
``(x, y, z)`` (z is the height of the box centre above the ground), size
``(length, width, height)`` and a yaw angle about the vertical axis. Boxes may
carry leading batch dimensions, e.g. ``K`` obstacles or ``B`` scenarios.

All containers are :func:`flax.struct.dataclass` pytrees: array fields are
traced (and get a leading ``B`` when scenarios are batched), static fields
(``pytree_node=False``) are Python numbers that fix shapes or settings.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

try:  # ``jax.core.Tracer`` is deprecated in JAX 0.10 and gone from later releases
    from jax.core import Tracer
except ImportError:  # pragma: no cover - depends on the installed JAX
    from jax._src.core import Tracer


def is_traced(*trees) -> bool:
    """Whether any leaf of the given pytrees is a JAX tracer (so its value is unknown)."""
    return any(isinstance(leaf, Tracer) for leaf in jax.tree_util.tree_leaves(trees))


@struct.dataclass
class Box:
    """An oriented 3D box (a car body).

    Attributes:
        center: (..., 3) centre x, y, z in metres (z = height of the centre).
        size: (..., 3) length, width, height in metres (all > 0).
        yaw: (...) heading about +z in radians.
    """

    center: jax.Array
    size: jax.Array
    yaw: jax.Array

    @property
    def xy(self) -> jax.Array:
        """(..., 2) planar centre."""
        return self.center[..., :2]

    @property
    def half_extents(self) -> jax.Array:
        """(..., 2) half length and half width of the footprint."""
        return 0.5 * self.size[..., :2]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.yaw.shape)

    def __getitem__(self, idx) -> "Box":
        return jax.tree_util.tree_map(lambda a: a[idx], self)


def make_box(center, size, yaw) -> Box:
    """Build a :class:`Box` from array-likes, checking shapes eagerly.

    Args:
        center: (..., 3) or (..., 2) centre; a 2-vector gets z = height / 2.
        size: (..., 3) length, width, height, all strictly positive.
        yaw: (...) heading in radians.

    Returns:
        A :class:`Box` with float arrays.

    Raises:
        ValueError: on wrong shapes, non-finite values or non-positive sizes.
    """
    center = np.asarray(center, dtype=float)
    size = np.asarray(size, dtype=float)
    yaw = np.asarray(yaw, dtype=float)
    if size.shape[-1:] != (3,):
        raise ValueError(f"box size must have a trailing dimension 3, got shape {size.shape}")
    if center.shape[-1:] == (2,):
        center = np.concatenate([center, 0.5 * size[..., 2:3] * np.ones_like(center[..., :1])], axis=-1)
    if center.shape[-1:] != (3,):
        raise ValueError(f"box center must have a trailing dimension 2 or 3, got shape {center.shape}")
    if center.shape[:-1] != size.shape[:-1] or yaw.shape != center.shape[:-1]:
        raise ValueError(
            "box leading shapes disagree: center "
            f"{center.shape}, size {size.shape}, yaw {yaw.shape}"
        )
    validate_box(Box(center=center, size=size, yaw=yaw))
    return Box(center=jnp.asarray(center), size=jnp.asarray(size), yaw=jnp.asarray(yaw))


def validate_box(box: Box) -> None:
    """Raise ``ValueError`` if a concrete box has bad shapes or values.

    Called eagerly (outside ``jit``) by the public entry points. Traced boxes
    are skipped, since their values are unknown at trace time.
    """
    if is_traced(box):
        return
    center, size, yaw = (np.asarray(a) for a in (box.center, box.size, box.yaw))
    if center.shape[-1:] != (3,) or size.shape[-1:] != (3,):
        raise ValueError(
            f"box center and size need a trailing dimension 3, got {center.shape} and {size.shape}"
        )
    if center.shape != size.shape or yaw.shape != center.shape[:-1]:
        raise ValueError(
            f"box shapes disagree: center {center.shape}, size {size.shape}, yaw {yaw.shape}"
        )
    if not (np.all(np.isfinite(center)) and np.all(np.isfinite(size)) and np.all(np.isfinite(yaw))):
        raise ValueError("box has non-finite center, size or yaw")
    if np.any(size <= 0):
        raise ValueError(f"box sizes must be strictly positive, got min {size.min()}")


@struct.dataclass
class VehicleParams:
    """Ego vehicle: car-like kinematics and body (SPEC §2, paper Sec. IV).

    The planar state is the centre of the body box; the kinematic model is the
    bicycle model with wheelbase ``wheelbase`` (x' = v cos θ, y' = v sin θ,
    θ' = v tan ψ / L). All fields are static floats.
    """

    wheelbase: float = struct.field(pytree_node=False, default=2.87)
    track: float = struct.field(pytree_node=False, default=1.75)
    length: float = struct.field(pytree_node=False, default=4.69)
    width: float = struct.field(pytree_node=False, default=1.85)
    height: float = struct.field(pytree_node=False, default=1.45)
    v_min: float = struct.field(pytree_node=False, default=0.0)
    v_max: float = struct.field(pytree_node=False, default=8.0)
    steer_max: float = struct.field(pytree_node=False, default=0.5)
    accel_max: float = struct.field(pytree_node=False, default=3.0)
    steer_rate_max: float = struct.field(pytree_node=False, default=0.6)

    def __post_init__(self):
        if self.wheelbase <= 0 or self.length <= 0 or self.width <= 0 or self.height <= 0:
            raise ValueError("vehicle wheelbase and body size must be positive")
        if not self.v_min <= self.v_max:
            raise ValueError(f"v_min {self.v_min} > v_max {self.v_max}")
        if self.steer_max <= 0 or self.accel_max <= 0 or self.steer_rate_max <= 0:
            raise ValueError("steer_max, accel_max and steer_rate_max must be positive")

    @property
    def u_min(self) -> np.ndarray:
        """(2,) lower control bounds (v, ψ)."""
        return np.array([self.v_min, -self.steer_max])

    @property
    def u_max(self) -> np.ndarray:
        """(2,) upper control bounds (v, ψ)."""
        return np.array([self.v_max, self.steer_max])

    @property
    def size(self) -> np.ndarray:
        """(3,) body length, width, height."""
        return np.array([self.length, self.width, self.height])


@struct.dataclass
class Road:
    """Straight multi-lane road along +x.

    Attributes:
        lane_centers: (NL,) y of each lane centre line, ascending.
        y_min: () lower road edge.
        y_max: () upper road edge.
        lane_width: static lane width in metres.
    """

    lane_centers: jax.Array
    y_min: jax.Array
    y_max: jax.Array
    lane_width: float = struct.field(pytree_node=False, default=3.5)


@struct.dataclass
class Scenario:
    """One motion-assisted-detection scene (SPEC §9); batched: leading B.

    Attributes:
        ego: (3,) initial ego pose x, y, θ (centre of the ego body box).
        target: Box, the target car (no leading dimension).
        obstacles: Box with leading K, the parked obstacle cars.
        target_mean: (2,) prior mean μ of the target point.
        target_cov: (2, 2) prior covariance Σ of the target point (SPD).
        road: the road geometry.
    """

    ego: jax.Array
    target: Box
    obstacles: Box
    target_mean: jax.Array
    target_cov: jax.Array
    road: Road

    @property
    def num_obstacles(self) -> int:
        return int(self.obstacles.yaw.shape[-1])

    def __getitem__(self, idx) -> "Scenario":
        """Index the leading batch dimension of a batched scenario."""
        return jax.tree_util.tree_map(lambda a: a[idx], self)


def to_jsonable(x):
    """A JSON-friendly copy of a (nested) config: dataclasses become dicts, tuples lists,
    NumPy / JAX scalars and arrays Python numbers and lists."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: to_jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if hasattr(x, "tolist"):
        return np.asarray(x).tolist()
    return x


def stack(items: list) -> object:
    """Stack a list of equally-shaped pytrees (scenarios, boxes) along a new axis 0."""
    if not items:
        raise ValueError("cannot stack an empty list")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)
