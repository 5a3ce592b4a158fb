"""Roof lidar on a MuJoCo MJX scene of box geoms (SPEC §8, paper Sec. IV).

Notation. The world frame has z up and the ground plane at z = 0. The *ego
frame* has its origin on the ground below the ego body centre, x forward
(along the ego heading θ), y left, z up; it is the frame of
:attr:`Scan.points`. The lidar sits at ``(0, 0, mount_height)`` in the ego
frame (on the roof, above the body centre). A ray is ``o + t d`` with ``o``
(3,) its origin, ``d`` (3,) a unit direction and ``t ≥ 0`` the range in
metres; MuJoCo's ``mj_ray`` semantics are kept: the distance is that of the
first geom surface hit for ``t ≥ 0`` (a ray starting inside a box hits its
exit face), ties go to the lowest geom id, the plane is hit from above only.

Ray pattern (CARLA semantics). Channel ``i`` of ``C`` has elevation
``e_i = lower + i (upper − lower) / (C − 1)`` (``upper`` when ``C = 1``);
azimuth ``j`` of ``P`` points per ring is ``φ_j = 2π j / P`` counter-clockwise
from the ego's +x axis. Ray ``r = i P + j`` (channel-major) has ego-frame
direction ``(cos e_i cos φ_j, cos e_i sin φ_j, sin e_i)``. A scan is
instantaneous (no rolling shutter); ``rotation_frequency`` only sets
``points_per_second``. Optional Gaussian range noise (std ``noise_stddev``)
and a general drop-off (each ray lost with probability
``dropoff_general_rate``) are drawn from the explicit PRNG key. Intensity
follows CARLA's atmospheric attenuation ``exp(−a t)`` with
``a = atmosphere_attenuation_rate`` (0.004 / m), 0 for a miss.

Scene. :func:`build_scene` turns a :class:`~croa_jax.types.Scenario` into an
MJCF model: a ground plane (geom 0), then one mocap body per vehicle holding
one box geom: ``ego`` (body 1, geom 1), ``target`` (body 2, geom 2) and
``obstacle_k`` (body 3 + k, geom 3 + k). Each vehicle is a single box, the
same box the planner and the detector use (no separate cabin), so the
target's geom set :attr:`Scene.target_geom_ids` has one element. Every geom
has a material (mujoco-mjx 3.17's ``mjx.ray`` crashes without one). Per tick
the poses *and sizes* come from the scenario and the ego pose: they are
written into the mocap fields and the geom frames of an ``mjx.Data`` (and the
geom sizes of the ``mjx.Model``), so jittered scenarios of the same layout
(same obstacle count K) reuse one scene without recompiling. MJX's
``kinematics`` does not support models without degrees of freedom, so the
geom frames of the (single-geom, yaw-only) mocap bodies are written directly;
a test checks them against C MuJoCo's ``mj_kinematics``.

Backends of :func:`scan`:

- ``"mjx"``: ``jax.vmap`` of ``mjx.ray`` with ``bodyexclude`` = the ego body.
- ``"boxes"``: a kernel specialised to yaw-rotated boxes plus the ground
  plane. One ray against one box is a slab test in the box frame (the ray is
  rotated by −yaw; the z slab stays axis-aligned): :func:`ray_box_distance`,
  used by :func:`cast_rays` for arbitrary rays. For the lidar pattern the
  test factorises: in the horizontal range ``s = t cos e`` the ray point is
  ``o + s (cos φ, sin φ, tan e)``, so a box's x / y slab interval depends on
  the azimuth φ alone and its z slab interval on the elevation e alone. They
  are tabulated per box ((K + 1) × (P + C) work), and the per-ray kernel
  (vmapped over the P azimuths of a ring, ``lax.map`` over the C rings)
  intersects the intervals with a static loop over the boxes that keeps a
  running minimum. The ego's geoms are skipped. Both forms read the same
  geom frames and sizes as the ``"mjx"`` backend and are much faster (see
  ``benchmarks/bench_lidar.py``).

Both return, per ray, the distance (``inf`` for a miss or beyond ``range``),
the geom id in the model's own numbering (−1 for a miss) and the hit point in
the ego frame. The target is *detectable* when at least 10 points fall on it
(SPEC §8): see :func:`target_point_count`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import sys
from typing import Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from croa_jax import geometry
from croa_jax.types import Box, Scenario, VehicleParams, validate_box, Tracer


def _import_mjx():
    """``mujoco.mjx`` without the "Failed to import warp" lines it prints on stdout when the optional
    ``warp`` package is absent (this module does not use the warp backend); anything else it prints is
    passed on to stderr, so a command's stdout stays its own."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx as module
    for line in buf.getvalue().splitlines():
        if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
            print(line, file=sys.stderr)
    return module


mjx = _import_mjx()

__all__ = [
    "BACKENDS",
    "CLASS_EGO",
    "CLASS_GROUND",
    "CLASS_MISS",
    "CLASS_NAMES",
    "CLASS_OBSTACLE",
    "CLASS_TARGET",
    "DETECTABLE_POINTS",
    "LidarConfig",
    "Scan",
    "Scene",
    "SceneMeta",
    "build_scene",
    "geom_class",
    "geom_frames",
    "lidar_directions",
    "make_mjx_data",
    "ray_boxes",
    "ray_box_distance",
    "cast_rays",
    "scan",
    "scan_points",
    "target_point_count",
    "to_mujoco",
    "to_point_cloud",
]

BACKENDS = ("boxes", "mjx")
DETECTABLE_POINTS = 10  # SPEC §8: detectable when ≥ 10 points are on the target

# Geom classes (see :func:`geom_class`).
CLASS_MISS = 0
CLASS_GROUND = 1
CLASS_TARGET = 2
CLASS_OBSTACLE = 3
CLASS_EGO = 4
CLASS_NAMES = ("miss", "ground", "target", "obstacle", "ego")

_MINVAL = 1e-15  # mujoco.mjMINVAL: |direction component| below it is parallel


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


@struct.dataclass
class LidarConfig:
    """Rotating multi-channel lidar with CARLA's semantics (all fields static).

    Attributes:
        channels: number of lasers (rings), > 0.
        upper_fov: elevation of the top channel in degrees, in (−90, 90).
        lower_fov: elevation of the bottom channel in degrees, ≤ upper_fov.
        points_per_ring: azimuth samples per ring over 360°, > 0.
        range: maximum range in metres, > 0; farther hits are misses.
        rotation_frequency: turns per second (Hz), > 0 (sets points_per_second).
        mount_height: sensor height above the ground in metres, > 0.
        noise_stddev: std of Gaussian range noise in metres, ≥ 0.
        dropoff_general_rate: probability that a ray is dropped, in [0, 1).
        atmosphere_attenuation_rate: a in intensity = exp(−a · range), ≥ 0.
    """

    channels: int = struct.field(pytree_node=False, default=64)
    upper_fov: float = struct.field(pytree_node=False, default=13.45)
    lower_fov: float = struct.field(pytree_node=False, default=-13.45)
    points_per_ring: int = struct.field(pytree_node=False, default=2048)
    range: float = struct.field(pytree_node=False, default=100.0)
    rotation_frequency: float = struct.field(pytree_node=False, default=10.0)
    mount_height: float = struct.field(pytree_node=False, default=1.9)
    noise_stddev: float = struct.field(pytree_node=False, default=0.0)
    dropoff_general_rate: float = struct.field(pytree_node=False, default=0.0)
    atmosphere_attenuation_rate: float = struct.field(pytree_node=False, default=0.004)

    def __post_init__(self):
        def finite(name):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"LidarConfig.{name} must be a Python number, got {type(v).__name__}")
            if not math.isfinite(float(v)):
                raise ValueError(f"LidarConfig.{name} must be finite, got {v}")

        for name in (
            "channels", "upper_fov", "lower_fov", "points_per_ring", "range", "rotation_frequency",
            "mount_height", "noise_stddev", "dropoff_general_rate", "atmosphere_attenuation_rate",
        ):
            finite(name)
        if int(self.channels) != self.channels or self.channels <= 0:
            raise ValueError(f"LidarConfig.channels must be a positive integer, got {self.channels}")
        if int(self.points_per_ring) != self.points_per_ring or self.points_per_ring <= 0:
            raise ValueError(
                f"LidarConfig.points_per_ring must be a positive integer, got {self.points_per_ring}"
            )
        if self.upper_fov < self.lower_fov:
            raise ValueError(
                f"LidarConfig.upper_fov ({self.upper_fov}) must be ≥ lower_fov ({self.lower_fov})"
            )
        if not (-90.0 < self.lower_fov and self.upper_fov < 90.0):
            raise ValueError(
                f"LidarConfig FOV must lie in (−90°, 90°), got [{self.lower_fov}, {self.upper_fov}]"
            )
        if self.range <= 0:
            raise ValueError(f"LidarConfig.range must be positive, got {self.range}")
        if self.rotation_frequency <= 0:
            raise ValueError(
                f"LidarConfig.rotation_frequency must be positive, got {self.rotation_frequency}"
            )
        if self.mount_height <= 0:
            raise ValueError(f"LidarConfig.mount_height must be positive, got {self.mount_height}")
        if self.noise_stddev < 0:
            raise ValueError(f"LidarConfig.noise_stddev must be ≥ 0, got {self.noise_stddev}")
        if not 0.0 <= self.dropoff_general_rate < 1.0:
            raise ValueError(
                f"LidarConfig.dropoff_general_rate must be in [0, 1), got {self.dropoff_general_rate}"
            )
        if self.atmosphere_attenuation_rate < 0:
            raise ValueError(
                "LidarConfig.atmosphere_attenuation_rate must be ≥ 0, got "
                f"{self.atmosphere_attenuation_rate}"
            )

    @property
    def num_rays(self) -> int:
        """R = channels × points_per_ring."""
        return int(self.channels) * int(self.points_per_ring)

    @property
    def points_per_second(self) -> float:
        """CARLA's points_per_second = R × rotation_frequency."""
        return self.num_rays * float(self.rotation_frequency)

    @property
    def elevations(self) -> np.ndarray:
        """(C,) channel elevations in radians, ascending."""
        if self.channels == 1:
            return np.radians(np.array([self.upper_fov], dtype=np.float64))
        return np.radians(np.linspace(self.lower_fov, self.upper_fov, int(self.channels)))

    @property
    def azimuths(self) -> np.ndarray:
        """(P,) ring azimuths in radians, 2π j / P, counter-clockwise from ego +x."""
        return 2.0 * np.pi * np.arange(int(self.points_per_ring)) / int(self.points_per_ring)


# --------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SceneMeta:
    """Static (hashable) description of a scene's layout.

    Attributes:
        num_obstacles: K.
        ngeom: number of geoms in the model (K + 3).
        ground_geom_id: id of the ground plane geom.
        ego_body_id / target_body_id: body ids of ``ego`` and ``target``.
        obstacle_body_ids: (K,) body ids of ``obstacle_k``.
        ego_geom_ids / target_geom_ids / obstacle_geom_ids: geom id tuples.
        box_geom_ids: every box geom id, ascending (ego, target, obstacles).
        vehicle: ego parameters (size of the ego box).
    """

    num_obstacles: int
    ngeom: int
    ground_geom_id: int
    ego_body_id: int
    target_body_id: int
    obstacle_body_ids: Tuple[int, ...]
    ego_geom_ids: Tuple[int, ...]
    target_geom_ids: Tuple[int, ...]
    obstacle_geom_ids: Tuple[int, ...]
    box_geom_ids: Tuple[int, ...]
    vehicle: VehicleParams


@struct.dataclass
class Scene:
    """An MJX box scene: the model plus static layout metadata.

    Attributes:
        model: the ``mjx.Model`` (pytree) built once by :func:`build_scene`.
        data: an ``mjx.Data`` template of that model (pytree); per-tick
            poses are written into a copy by :func:`make_mjx_data`.
        meta: static :class:`SceneMeta` (geom/body ids, K, ego size).
    """

    model: mjx.Model
    data: mjx.Data
    meta: SceneMeta = struct.field(pytree_node=False)

    @classmethod
    def from_meta(cls, meta: SceneMeta) -> "Scene":
        """A boxes-only scene (no MJX arrays): enough for ``backend="boxes"``,
        which reads only the static layout; e.g. to scan inside a jitted data
        generator without carrying the model."""
        return cls(model=None, data=None, meta=meta)

    @property
    def ego_body_id(self) -> int:
        return self.meta.ego_body_id

    @property
    def target_body_id(self) -> int:
        return self.meta.target_body_id

    @property
    def target_geom_ids(self) -> Tuple[int, ...]:
        return self.meta.target_geom_ids

    @property
    def obstacle_geom_ids(self) -> Tuple[int, ...]:
        return self.meta.obstacle_geom_ids

    @property
    def ego_geom_ids(self) -> Tuple[int, ...]:
        return self.meta.ego_geom_ids

    @property
    def ground_geom_id(self) -> int:
        return self.meta.ground_geom_id

    @property
    def num_obstacles(self) -> int:
        return self.meta.num_obstacles


def _check_scenario(scenario: Scenario, num_obstacles: int | None = None) -> None:
    """Shape checks (always) and value checks (when concrete) of one scenario."""
    ego = scenario.ego
    if tuple(np.shape(ego)) != (3,):
        raise ValueError(f"scenario.ego must have shape (3,) (one scenario), got {np.shape(ego)}")
    if tuple(np.shape(scenario.target.yaw)) != ():
        raise ValueError(
            f"scenario.target must be one box (yaw shape ()), got yaw shape {np.shape(scenario.target.yaw)}"
        )
    if len(np.shape(scenario.obstacles.yaw)) != 1:
        raise ValueError(
            "scenario.obstacles must have exactly one leading dimension K, got yaw shape "
            f"{np.shape(scenario.obstacles.yaw)}; vmap over batched scenarios"
        )
    k = int(np.shape(scenario.obstacles.yaw)[0])
    if num_obstacles is not None and k != num_obstacles:
        raise ValueError(f"scene was built for K = {num_obstacles} obstacles, scenario has K = {k}")
    validate_box(scenario.target)
    validate_box(scenario.obstacles)


def _check_pose(ego_pose) -> None:
    if tuple(np.shape(ego_pose)) != (3,):
        raise ValueError(f"ego_pose must have shape (3,), got {np.shape(ego_pose)}")
    if not isinstance(ego_pose, Tracer) and not np.all(np.isfinite(np.asarray(ego_pose))):
        raise ValueError("ego_pose must be finite")


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))  # round-trip exact


def _yaw_quat(yaw) -> np.ndarray:
    return np.array([np.cos(0.5 * yaw), 0.0, 0.0, np.sin(0.5 * yaw)])


def _scene_xml(ego_box: Box, target: Box, obstacles: Box) -> str:
    """MJCF text of the scene (numpy boxes; geom order as in the module docstring)."""

    def body(name, box, material):
        c = np.asarray(box.center, dtype=np.float64)
        half = 0.5 * np.asarray(box.size, dtype=np.float64)
        q = _yaw_quat(float(np.asarray(box.yaw)))
        return (
            f'    <body name="{name}" mocap="true" pos="{_fmt(c)}" quat="{_fmt(q)}">\n'
            f'      <geom name="{name}_box" type="box" size="{_fmt(half)}" material="{material}"/>\n'
            "    </body>\n"
        )

    k = int(np.shape(obstacles.yaw)[0])
    bodies = body("ego", ego_box, "ego") + body("target", target, "target")
    for i in range(k):
        bodies += body(f"obstacle_{i}", obstacles[i], "obstacle")
    return (
        '<mujoco model="croa_lidar_scene">\n'
        '  <compiler angle="radian"/>\n'
        "  <visual><global offwidth=\"1280\" offheight=\"720\"/></visual>\n"
        "  <asset>\n"
        '    <material name="ground" rgba="0.45 0.45 0.45 1"/>\n'
        '    <material name="ego" rgba="0.2 0.4 0.9 1"/>\n'
        '    <material name="target" rgba="0.9 0.2 0.2 1"/>\n'
        '    <material name="obstacle" rgba="0.6 0.6 0.6 1"/>\n'
        "  </asset>\n"
        "  <worldbody>\n"
        '    <light pos="0 0 50" dir="0 0 -1" directional="true"/>\n'
        '    <geom name="ground" type="plane" size="0 0 1" material="ground"/>\n'
        f"{bodies}"
        "  </worldbody>\n"
        "</mujoco>\n"
    )


def _numpy_boxes(scenario: Scenario, ego_pose, vehicle: VehicleParams):
    """float64 numpy boxes of the ego (at ``ego_pose``), the target and the obstacles."""
    to_np = lambda b: jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=np.float64), b)  # noqa: E731
    pose = np.asarray(ego_pose, dtype=np.float64)
    ego_b = Box(
        center=np.array([pose[0], pose[1], 0.5 * vehicle.height]),
        size=np.asarray(vehicle.size, dtype=np.float64),
        yaw=pose[2],
    )
    return ego_b, to_np(scenario.target), to_np(scenario.obstacles)


def build_scene(scenario: Scenario, vehicle: VehicleParams = VehicleParams()) -> Scene:
    """Build the MJX scene of one scenario (the obstacle count K fixes the model).

    Args:
        scenario: one (un-batched) scenario: ego (3,), target box, obstacles (K,).
        vehicle: ego parameters; the ego box is ``vehicle.length × width × height``.

    Returns:
        A :class:`Scene`; reuse it for every scenario with the same K.

    Raises:
        ValueError: on a batched or malformed scenario.
    """
    if any(isinstance(a, Tracer) for a in jax.tree_util.tree_leaves(scenario)):
        raise ValueError("build_scene needs a concrete scenario (call it outside jit)")
    _check_scenario(scenario)
    _check_pose(np.asarray(scenario.ego))
    ego_b, target, obstacles = _numpy_boxes(scenario, np.asarray(scenario.ego), vehicle)
    xml = _scene_xml(ego_b, target, obstacles)
    mj_model = mujoco.MjModel.from_xml_string(xml)
    k = int(np.shape(scenario.obstacles.yaw)[0])
    name2body = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    name2geom = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    meta = SceneMeta(
        num_obstacles=k,
        ngeom=int(mj_model.ngeom),
        ground_geom_id=name2geom("ground"),
        ego_body_id=name2body("ego"),
        target_body_id=name2body("target"),
        obstacle_body_ids=tuple(name2body(f"obstacle_{i}") for i in range(k)),
        ego_geom_ids=(name2geom("ego_box"),),
        target_geom_ids=(name2geom("target_box"),),
        obstacle_geom_ids=tuple(name2geom(f"obstacle_{i}_box") for i in range(k)),
        box_geom_ids=tuple(range(1, int(mj_model.ngeom))),
        vehicle=vehicle,
    )
    assert meta.ground_geom_id == 0 and meta.box_geom_ids == (
        meta.ego_geom_ids + meta.target_geom_ids + meta.obstacle_geom_ids
    )
    model = mjx.put_model(mj_model)
    # frames of the static geoms (the ground) from C MuJoCo; box frames are written per tick
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_kinematics(mj_model, mj_data)
    data = mjx.make_data(model)
    data = data.replace(
        xpos=jnp.asarray(mj_data.xpos, dtype=data.xpos.dtype),
        xquat=jnp.asarray(mj_data.xquat, dtype=data.xquat.dtype),
        xmat=jnp.asarray(mj_data.xmat.reshape(-1, 3, 3), dtype=data.xmat.dtype),
        geom_xpos=jnp.asarray(mj_data.geom_xpos, dtype=data.geom_xpos.dtype),
        geom_xmat=jnp.asarray(mj_data.geom_xmat.reshape(-1, 3, 3), dtype=data.geom_xmat.dtype),
    )
    return Scene(model=model, data=data, meta=meta)


def geom_frames(scene: Scene, scenario: Scenario, ego_pose: jax.Array):
    """Poses and sizes of every box geom for one tick, in geom-id order.

    Args:
        scene: the scene.
        scenario: one scenario with the scene's K.
        ego_pose: (3,) ego x, y, θ.

    Returns:
        center: (NB, 3) box centres, half: (NB, 3) half sizes, yaw: (NB,)
        yaws, for the NB = K + 2 box geoms ``scene.meta.box_geom_ids``
        (ego, target, obstacles).
    """
    ego_pose = jnp.asarray(ego_pose)
    dtype = jnp.result_type(ego_pose.dtype, scenario.target.center.dtype, jnp.float32)
    ego_pose = ego_pose.astype(dtype)
    ego_b = geometry.ego_box(ego_pose, scene.meta.vehicle)
    center = jnp.concatenate(
        [ego_b.center[None], scenario.target.center[None], scenario.obstacles.center]
    ).astype(dtype)
    size = jnp.concatenate(
        [ego_b.size[None], scenario.target.size[None], scenario.obstacles.size]
    ).astype(dtype)
    yaw = jnp.concatenate(
        [ego_b.yaw[None], scenario.target.yaw[None], scenario.obstacles.yaw]
    ).astype(dtype)
    return center, 0.5 * size, yaw


def _yaw_mat(yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(yaw.shape + (3, 3))


def make_mjx_data(scene: Scene, scenario: Scenario, ego_pose: jax.Array):
    """Write one tick's poses and sizes into the scene's MJX model and data.

    The mocap bodies get ``mocap_pos`` / ``mocap_quat``; since MJX's
    ``kinematics`` rejects models without degrees of freedom, the body and
    geom frames (``xpos``, ``xquat``, ``xmat``, ``geom_xpos``, ``geom_xmat``)
    of these single-geom, yaw-only bodies are written directly, and the box
    half sizes go into ``model.geom_size``.

    Args:
        scene: the scene.
        scenario: one scenario with the scene's K.
        ego_pose: (3,) ego x, y, θ.

    Returns:
        (mjx.Model, mjx.Data) ready for ``mjx.ray``.
    """
    center, half, yaw = geom_frames(scene, scenario, ego_pose)
    m, d = scene.model, scene.data
    ids = np.asarray(scene.meta.box_geom_ids)
    dtype = d.geom_xpos.dtype
    center, half, yaw = center.astype(dtype), half.astype(dtype), yaw.astype(dtype)
    mat = _yaw_mat(yaw)
    quat = jnp.stack(
        [jnp.cos(0.5 * yaw), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(0.5 * yaw)], axis=-1
    )
    bodies = ids  # body b holds geom b (module docstring)
    d = d.replace(
        mocap_pos=center,
        mocap_quat=quat,
        xpos=d.xpos.at[bodies].set(center),
        xquat=d.xquat.at[bodies].set(quat),
        xmat=d.xmat.at[bodies].set(mat),
        geom_xpos=d.geom_xpos.at[ids].set(center),
        geom_xmat=d.geom_xmat.at[ids].set(mat),
    )
    m = m.replace(geom_size=jnp.asarray(m.geom_size).at[ids].set(half.astype(m.geom_size.dtype)))
    return m, d


def to_mujoco(scene: Scene, scenario: Scenario, ego_pose) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The same world as a C MuJoCo model and data (reference, viewer).

    Args:
        scene: the scene (its layout: K, ego size).
        scenario: one concrete scenario with the scene's K.
        ego_pose: (3,) ego x, y, θ.

    Returns:
        (MjModel, MjData) after ``mj_forward``, with bodies ``ego``,
        ``target``, ``obstacle_k`` and the geom numbering of the scene.
    """
    _check_scenario(scenario, scene.meta.num_obstacles)
    _check_pose(ego_pose)
    ego_b, target, obstacles = _numpy_boxes(scenario, np.asarray(ego_pose), scene.meta.vehicle)
    m = mujoco.MjModel.from_xml_string(_scene_xml(ego_b, target, obstacles))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


# --------------------------------------------------------------------------------------
# Ray casting
# --------------------------------------------------------------------------------------


def ray_box_distance(
    origin: jax.Array, direction: jax.Array, center: jax.Array, half: jax.Array, yaw_cs: jax.Array
) -> jax.Array:
    """Distance along one ray to one yaw-rotated box (slab test, mj_ray semantics).

    The ray is rotated into the box frame by −yaw (z stays axis-aligned) and
    clipped against the three slabs ``|q_a| ≤ half_a``. Written per component
    (no stacking or reductions) so that XLA fuses the whole box loop into one
    elementwise kernel over the rays.

    Args:
        origin: (3,) ray origin (world).
        direction: (3,) ray direction (world, unit for metres).
        center: (3,) box centre.
        half: (3,) half sizes (> 0).
        yaw_cs: (2,) cos and sin of the box yaw.

    Returns:
        () the smallest ``t ≥ 0`` with ``origin + t direction`` on the box
        surface (the exit face when the origin is inside), ``inf`` if none.
    """
    c, s = yaw_cs[0], yaw_cs[1]
    rx, ry, rz = origin[0] - center[0], origin[1] - center[1], origin[2] - center[2]
    ox, oy = c * rx + s * ry, c * ry - s * rx
    dx = c * direction[0] + s * direction[1]
    dy = c * direction[1] - s * direction[0]
    dz = direction[2]

    def slab(o, d, h):
        d = jnp.where(jnp.abs(d) < _MINVAL, _MINVAL, d)  # parallel: slab (-inf, inf) or empty
        inv = 1.0 / d
        t1, t2 = (-h - o) * inv, (h - o) * inv
        return jnp.minimum(t1, t2), jnp.maximum(t1, t2)

    nx, fx = slab(ox, dx, half[0])
    ny, fy = slab(oy, dy, half[1])
    nz, fz = slab(rz, dz, half[2])
    t_near = jnp.maximum(jnp.maximum(nx, ny), nz)
    t_far = jnp.minimum(jnp.minimum(fx, fy), fz)
    t = jnp.where(t_near >= 0, t_near, t_far)
    return jnp.where((t_near <= t_far) & (t_far >= 0), t, jnp.inf)


def _ray_plane_distance(origin: jax.Array, direction: jax.Array) -> jax.Array:
    """() distance to the ground plane z = 0, hit from above only (mj_ray)."""
    dz = direction[2]
    t = -origin[2] / jnp.where(dz <= -_MINVAL, dz, -1.0)
    return jnp.where((dz <= -_MINVAL) & (t >= 0), t, jnp.inf)


def ray_boxes(
    origin: jax.Array,
    direction: jax.Array,
    center: jax.Array,
    half: jax.Array,
    yaw_cs: jax.Array,
    geom_ids: Tuple[int, ...],
    ground_geom_id: int | None = 0,
) -> tuple[jax.Array, jax.Array]:
    """First hit of one ray among boxes and the ground plane (running minimum).

    Boxes are tested in the given (ascending geom id) order with a strict
    ``<``, so ties go to the lowest id, as in ``mj_ray``.

    Args:
        origin: (3,) ray origin.
        direction: (3,) ray direction.
        center: (NB, 3) box centres, half: (NB, 3) half sizes, yaw_cs: (NB, 2)
            cos / sin of the yaws.
        geom_ids: static tuple of NB geom ids (ascending, above the ground's).
        ground_geom_id: static id of the ground plane (tested first), or None.

    Returns:
        dist: () distance (inf for a miss); geom: () int32 geom id (−1).
    """
    best = jnp.asarray(jnp.inf, dtype=jnp.result_type(origin.dtype, direction.dtype))
    gid = jnp.asarray(-1, dtype=jnp.int32)
    if ground_geom_id is not None:
        best = _ray_plane_distance(origin, direction).astype(best.dtype)
        gid = jnp.where(jnp.isfinite(best), jnp.int32(ground_geom_id), gid)
    for k, g in enumerate(geom_ids):  # static loop: one fused elementwise kernel
        t = ray_box_distance(origin, direction, center[k], half[k], yaw_cs[k])
        closer = t < best
        best = jnp.where(closer, t, best)
        gid = jnp.where(closer, jnp.int32(g), gid)
    return best, gid


def _hit_boxes_arrays(scene: Scene, scenario: Scenario, ego_pose: jax.Array, exclude_ego: bool):
    center, half, yaw = geom_frames(scene, scenario, ego_pose)
    ids = scene.meta.box_geom_ids
    if exclude_ego:
        keep = [i for i, g in enumerate(ids) if g not in scene.meta.ego_geom_ids]
        center, half, yaw = center[np.asarray(keep)], half[np.asarray(keep)], yaw[np.asarray(keep)]
        ids = tuple(ids[i] for i in keep)
    yaw_cs = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], axis=-1)
    return center, half, yaw_cs, ids


def cast_rays(
    scene: Scene,
    scenario: Scenario,
    ego_pose: jax.Array,
    origins: jax.Array,
    directions: jax.Array,
    backend: str = "boxes",
) -> tuple[jax.Array, jax.Array]:
    """Cast arbitrary rays into one tick of the scene, ego body excluded.

    No range limit, no noise: the raw geometric query of both backends, as
    ``mujoco.mj_ray(m, d, pnt, vec, None, 1, ego_body_id, geomid)``.

    Args:
        scene: the scene.
        scenario: one scenario with the scene's K.
        ego_pose: (3,) ego x, y, θ.
        origins: (R, 3) ray origins (world).
        directions: (R, 3) ray directions (world; distances are in units of
            their length).
        backend: "boxes" or "mjx".

    Returns:
        dist: (R,) distances (inf for a miss); geom_id: (R,) int32 (−1).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if np.ndim(origins) != 2 or np.shape(origins)[-1] != 3 or np.shape(directions) != np.shape(origins):
        raise ValueError(
            f"origins and directions must both have shape (R, 3), got {np.shape(origins)} and "
            f"{np.shape(directions)}"
        )
    _check_scenario(scenario, scene.meta.num_obstacles)
    _check_pose(ego_pose)
    origins, directions = jnp.asarray(origins), jnp.asarray(directions)
    if backend == "mjx" and scene.model is None:
        raise ValueError("backend='mjx' needs a scene from build_scene (this one has no MJX model)")
    if backend == "boxes":
        center, half, yaw_cs, ids = _hit_boxes_arrays(scene, scenario, ego_pose, exclude_ego=True)
        origins, directions = origins.astype(center.dtype), directions.astype(center.dtype)
        fn = lambda o, v: ray_boxes(o, v, center, half, yaw_cs, ids, scene.meta.ground_geom_id)  # noqa: E731
        return jax.vmap(fn)(origins, directions)
    m, d = make_mjx_data(scene, scenario, ego_pose)
    origins, directions = origins.astype(d.geom_xpos.dtype), directions.astype(d.geom_xpos.dtype)
    fn = lambda o, v: mjx.ray(m, d, o, v, bodyexclude=scene.meta.ego_body_id)  # noqa: E731
    dist, gid = jax.vmap(fn)(origins, directions)
    miss = gid < 0
    return jnp.where(miss, jnp.inf, dist), jnp.where(miss, -1, gid).astype(jnp.int32)


# --------------------------------------------------------------------------------------
# Lidar scan
# --------------------------------------------------------------------------------------


@struct.dataclass
class Scan:
    """One lidar sweep; R = channels × points_per_ring, ray r = i P + j.

    Attributes:
        origins: (R, 3) world-frame ray origins (the sensor).
        directions: (R, 3) world-frame unit directions.
        distance: (R,) range in metres (noise included), inf for a miss.
        geom_id: (R,) int32 hit geom id in the model's numbering, −1 for a miss.
        points: (R, 3) hit points in the ego frame, 0 for a miss.
        hit: (R,) bool, True where the ray returned a point.
        intensity: (R,) exp(−a · distance) for a hit, 0 for a miss.
    """

    origins: jax.Array
    directions: jax.Array
    distance: jax.Array
    geom_id: jax.Array
    points: jax.Array
    hit: jax.Array
    intensity: jax.Array


def _pattern_trig(config: LidarConfig, dtype):
    """Constant (C,) cos / sin / tan of the elevations and (P,) cos / sin of the azimuths."""
    el, az = config.elevations, config.azimuths
    cast = lambda a: jnp.asarray(a, dtype=dtype)  # noqa: E731
    return cast(np.cos(el)), cast(np.sin(el)), cast(np.tan(el)), cast(np.cos(az)), cast(np.sin(az))


def lidar_directions(config: LidarConfig, yaw: jax.Array | float = 0.0, dtype=jnp.float32) -> jax.Array:
    """(R, 3) unit ray directions of the pattern, rotated by ``yaw`` about +z.

    The elevation / azimuth cos and sin are constants of the config; the yaw
    enters through one 2×2 rotation, so no per-ray trigonometry is traced.

    Args:
        config: the lidar.
        yaw: () rotation (the ego heading for world directions, 0 for ego frame).
        dtype: float dtype.

    Returns:
        (R, 3) directions, ray r = i P + j.
    """
    ce, se, _, ca, sa = _pattern_trig(config, dtype)
    cy, sy = jnp.cos(jnp.asarray(yaw, dtype)), jnp.sin(jnp.asarray(yaw, dtype))
    cw, sw = ca * cy - sa * sy, sa * cy + ca * sy  # (P,) world azimuth cos / sin
    c, p = int(config.channels), int(config.points_per_ring)
    dx = (ce[:, None] * cw[None, :]).reshape(-1)
    dy = (ce[:, None] * sw[None, :]).reshape(-1)
    dz = jnp.broadcast_to(se[:, None], (c, p)).reshape(-1)
    return jnp.stack([dx, dy, dz], axis=-1)


def _slab(o, d, h):
    """Interval of ``s`` with ``|o + s d| ≤ h`` (any shapes; parallel-safe)."""
    d = jnp.where(jnp.abs(d) < _MINVAL, _MINVAL, d)
    inv = 1.0 / d
    t1, t2 = (-h - o) * inv, (h - o) * inv
    return jnp.minimum(t1, t2), jnp.maximum(t1, t2)


def _box_pattern_slabs(origin, center, half, yaw_cs, ego_yaw, config: LidarConfig):
    """Slab intervals of one box for the whole lidar pattern (horizontal range s).

    With ``s = t cos e`` the horizontal distance along a ray, the ray point is
    ``o + s (cos φ, sin φ, tan e)``: the box's x / y slabs depend only on the
    world azimuth φ (the ring index j), its z slab only on the elevation e
    (the channel index i). This tabulates both.

    Args:
        origin: (3,) sensor position (world).
        center: (3,), half: (3,), yaw_cs: (2,) the box.
        ego_yaw: () ego heading (the pattern's azimuth offset).
        config: the lidar (static).

    Returns:
        near_xy, far_xy: (P,) horizontal-slab interval per azimuth;
        near_z, far_z: (C,) vertical-slab interval per channel.
    """
    dtype = origin.dtype
    _, _, te, ca, sa = _pattern_trig(config, dtype)
    c, s = yaw_cs[0], yaw_cs[1]
    rx, ry, rz = origin[0] - center[0], origin[1] - center[1], origin[2] - center[2]
    ox, oy = c * rx + s * ry, c * ry - s * rx
    ce_y, se_y = jnp.cos(ego_yaw), jnp.sin(ego_yaw)
    cd, sd = ce_y * c + se_y * s, se_y * c - ce_y * s  # cos / sin of (ego yaw − box yaw)
    cphi, sphi = ca * cd - sa * sd, sa * cd + ca * sd  # (P,) ray azimuth in the box frame
    nx, fx = _slab(ox, cphi, half[0])
    ny, fy = _slab(oy, sphi, half[1])
    nz, fz = _slab(rz, te, half[2])
    return jnp.maximum(nx, ny), jnp.minimum(fx, fy), nz, fz


def _pattern_ray(near_xy, far_xy, near_z, far_z, s_ground, geom_ids, ground_geom_id):
    """First hit of one lidar ray from its tabulated slabs (running minimum).

    Args:
        near_xy, far_xy: (NB,) horizontal-slab intervals of this ray's azimuth.
        near_z, far_z: (NB,) vertical-slab intervals of this ray's channel.
        s_ground: () horizontal range to the ground plane (inf if none).
        geom_ids: static (NB,) ascending box geom ids; ground_geom_id: static.

    Returns:
        s: () horizontal range of the first hit (inf for a miss);
        geom: () int32 id (−1).
    """
    best = s_ground
    gid = jnp.where(jnp.isfinite(s_ground), jnp.int32(ground_geom_id), jnp.int32(-1))
    for k, g in enumerate(geom_ids):  # static loop: one fused elementwise kernel
        near = jnp.maximum(near_xy[k], near_z[k])
        far = jnp.minimum(far_xy[k], far_z[k])
        s = jnp.where(near >= 0, near, far)  # origin inside the box: its exit face
        closer = (near <= far) & (far >= 0) & (s < best)
        best = jnp.where(closer, s, best)
        gid = jnp.where(closer, jnp.int32(g), gid)
    return best, gid


def _ring_loop() -> bool:
    """Loop over the rings (CPU) or vmap them (GPU/TPU); env CROA_LIDAR_RING_LOOP=0/1 overrides.

    Read at trace time; both forms compute the same values.
    """
    flag = os.environ.get("CROA_LIDAR_RING_LOOP", "")
    if flag in ("0", "1"):
        return flag == "1"
    return jax.default_backend() == "cpu"


def _scan_boxes_kernel(center, half, yaw_cs, geom_ids, ground_geom_id, origin, ego_yaw, config):
    """(R,) distance and geom id of the lidar pattern against boxes + ground."""
    dtype = origin.dtype
    ce, _, te, _, _ = _pattern_trig(config, dtype)
    # K × (P + C) table work; lax.map keeps the tables materialised so that the
    # per-ray kernel below does not recompute them for every ray
    tables = jax.lax.map(
        lambda b: _box_pattern_slabs(origin, b[0], b[1], b[2], ego_yaw, config), (center, half, yaw_cs)
    )
    near_xy, far_xy, near_z, far_z = tables  # (NB, P), (NB, P), (NB, C), (NB, C)
    down = te <= -_MINVAL
    s_ground = jnp.where(down, origin[2] / -jnp.where(down, te, -1.0), jnp.inf)  # (C,)

    def channel_row(args):  # one ring: vmap of the one-ray kernel over the P azimuths
        nz_i, fz_i, sg_i = args
        ray = lambda a, b: _pattern_ray(a, b, nz_i, fz_i, sg_i, geom_ids, ground_geom_id)  # noqa: E731
        return jax.vmap(ray, in_axes=(1, 1))(near_xy, far_xy)

    rings = (near_z.T, far_z.T, s_ground)
    if _ring_loop():
        # a loop over the C rings (rather than one (C, P) vmap) keeps each ring's
        # z slabs scalar and its working set in cache: ~5x faster on CPU
        s, gid = jax.lax.map(channel_row, rings)  # (C, P)
    else:
        s, gid = jax.vmap(channel_row)(rings)  # (C, P): one wide kernel (accelerators)
    return (s / ce[:, None]).reshape(-1), gid.reshape(-1)


def _scan_impl(scene: Scene, scenario: Scenario, ego_pose, key, config: LidarConfig, backend: str) -> Scan:
    dtype = jnp.result_type(jnp.asarray(ego_pose).dtype, scenario.target.center.dtype, jnp.float32)
    ego_pose = jnp.asarray(ego_pose, dtype=dtype)
    r = config.num_rays
    dirs_world = lidar_directions(config, ego_pose[2], dtype)
    dirs_ego = lidar_directions(config, 0.0, dtype)
    origin = jnp.stack([ego_pose[0], ego_pose[1], jnp.asarray(config.mount_height, dtype)])
    if backend == "boxes":
        center, half, yaw_cs, ids = _hit_boxes_arrays(scene, scenario, ego_pose, exclude_ego=True)
        dist, gid = _scan_boxes_kernel(
            center, half, yaw_cs, ids, scene.meta.ground_geom_id, origin, ego_pose[2], config
        )
    else:
        m, d = make_mjx_data(scene, scenario, ego_pose)
        fn = lambda v: mjx.ray(m, d, origin, v, bodyexclude=scene.meta.ego_body_id)  # noqa: E731
        dist, gid = jax.vmap(fn)(dirs_world)
        dist = jnp.where(gid < 0, jnp.inf, dist).astype(dtype)
        gid = gid.astype(jnp.int32)
    hit = jnp.isfinite(dist) & (dist <= config.range)
    k_noise, k_drop = jax.random.split(key)
    if config.dropoff_general_rate > 0:
        hit &= jax.random.uniform(k_drop, (r,), dtype) >= config.dropoff_general_rate
    if config.noise_stddev > 0:
        dist = jnp.maximum(dist + config.noise_stddev * jax.random.normal(k_noise, (r,), dtype), 0.0)
    dist = jnp.where(hit, dist, jnp.inf)
    gid = jnp.where(hit, gid, -1)
    t = jnp.where(hit, dist, 0.0)
    sensor_ego = jnp.asarray([0.0, 0.0, config.mount_height], dtype)
    points = jnp.where(hit[:, None], sensor_ego[None, :] + t[:, None] * dirs_ego, 0.0)
    intensity = jnp.where(hit, jnp.exp(-config.atmosphere_attenuation_rate * t), 0.0)
    return Scan(
        origins=jnp.broadcast_to(origin[None, :], (r, 3)),
        directions=dirs_world,
        distance=dist,
        geom_id=gid,
        points=points,
        hit=hit,
        intensity=intensity,
    )


_scan_boxes_jit = jax.jit(
    lambda meta, scenario, ego_pose, key, config: _scan_impl(
        Scene.from_meta(meta), scenario, ego_pose, key, config, "boxes"
    ),
    static_argnums=(0, 4),
)
_scan_mjx_jit = jax.jit(
    lambda scene, scenario, ego_pose, key, config: _scan_impl(scene, scenario, ego_pose, key, config, "mjx"),
    static_argnums=(4,),
)


def scan(
    scene: Scene,
    scenario: Scenario,
    ego_pose: jax.Array,
    config: LidarConfig,
    key: jax.Array,
    backend: str = "boxes",
) -> Scan:
    """One lidar sweep from the ego's roof (jit-compiled; vmap for batches).

    Args:
        scene: the scene built by :func:`build_scene` (same K as ``scenario``).
        scenario: one scenario: target and obstacle poses/sizes for this tick.
        ego_pose: (3,) ego x, y, θ (body centre); the sensor is at
            ``(x, y, config.mount_height)``.
        config: the lidar (static).
        key: PRNG key for range noise and drop-off (unused when both are 0).
        backend: "boxes" (fast kernel) or "mjx" (``mjx.ray``).

    Returns:
        A :class:`Scan` with R = config.num_rays rays.

    Raises:
        ValueError: bad backend, config type, shapes or values (eagerly).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if not isinstance(config, LidarConfig):
        raise ValueError(f"config must be a LidarConfig, got {type(config).__name__}")
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a Scene from build_scene, got {type(scene).__name__}")
    _check_scenario(scenario, scene.meta.num_obstacles)
    _check_pose(ego_pose)
    if backend == "mjx" and scene.model is None:
        raise ValueError("backend='mjx' needs a scene from build_scene (this one has no MJX model)")
    if backend == "boxes":
        # the boxes kernel needs no MJX arrays: keep the large model pytree out of the call
        return _scan_boxes_jit(scene.meta, scenario, ego_pose, key, config)
    return _scan_mjx_jit(scene, scenario, ego_pose, key, config)


def target_point_count(scene: Scene, scan: Scan) -> jax.Array:
    """Number of returned points on the target's geoms.

    Args:
        scene: the scene.
        scan: a scan (geom_id (..., R)); leading batch dimensions are kept.

    Returns:
        (...) int32 counts; the target is detectable when ≥ DETECTABLE_POINTS.
    """
    on = jnp.zeros(scan.geom_id.shape, dtype=bool)
    for g in scene.meta.target_geom_ids:
        on |= scan.geom_id == g
    return jnp.sum(on, axis=-1, dtype=jnp.int32)


def geom_class(scene: Scene, geom_id: jax.Array) -> jax.Array:
    """Class of each geom id: CLASS_MISS / GROUND / TARGET / OBSTACLE / EGO.

    Args:
        scene: the scene.
        geom_id: (...) int geom ids (−1 for a miss).

    Returns:
        (...) int32 class labels (see CLASS_NAMES).
    """
    table = np.full(scene.meta.ngeom + 1, CLASS_MISS, dtype=np.int32)  # last slot: id −1
    table[scene.meta.ground_geom_id] = CLASS_GROUND
    for g in scene.meta.target_geom_ids:
        table[g] = CLASS_TARGET
    for g in scene.meta.obstacle_geom_ids:
        table[g] = CLASS_OBSTACLE
    for g in scene.meta.ego_geom_ids:
        table[g] = CLASS_EGO
    return jnp.asarray(table)[jnp.where(geom_id < 0, scene.meta.ngeom, geom_id)]


def to_point_cloud(scan: Scan) -> tuple[jax.Array, jax.Array]:
    """Detector input: ego-frame points with intensity, fixed shape.

    Args:
        scan: a scan (fields with leading (..., R)).

    Returns:
        points: (..., R, 4) x, y, z, intensity (zeros where invalid);
        valid: (..., R) bool mask of returned points.
    """
    pts = jnp.concatenate([scan.points, scan.intensity[..., None]], axis=-1)
    return jnp.where(scan.hit[..., None], pts, 0.0), scan.hit


def scan_points(scan: Scan, config: LidarConfig) -> tuple[jax.Array, jax.Array]:
    """Like :func:`to_point_cloud`, with intensity recomputed from ``config``.

    Args:
        scan: a scan (fields with leading (..., R)).
        config: its ``atmosphere_attenuation_rate`` sets exp(−a · distance).

    Returns:
        points: (..., R, 4) x, y, z, intensity (zeros where invalid);
        valid: (..., R) bool.
    """
    if not isinstance(config, LidarConfig):
        raise ValueError(f"config must be a LidarConfig, got {type(config).__name__}")
    t = jnp.where(scan.hit, scan.distance, 0.0)
    intensity = jnp.where(scan.hit, jnp.exp(-config.atmosphere_attenuation_rate * t), 0.0)
    return to_point_cloud(scan.replace(intensity=intensity))
