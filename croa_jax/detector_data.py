"""Training / validation data for the detector: random car layouts and their lidar scans.

Notation (SPEC §8): the ego stands at the world origin with heading 0, so the
world frame *is* the ego frame of :mod:`croa_jax.lidar_mjx` (ground at z = 0,
x forward, y left); ground-truth boxes are therefore directly in the frame of
the detector's input and output.

A layout holds ``NUM_CARS = 12`` car slots: slot 0 is the scenario's target,
slots 1 … 11 its obstacles (the lidar's scene numbering: geom 2 and 3 + k).
It is deliberately *not* the evaluation's multilane layout:

* the number of present cars is uniform in {2, …, 12};
* 70 % of the cars are "in lane": lanes 3.5 m apart with a random lateral
  shift, |y| ≤ 17 m, yaw 0 or π (3 : 1) plus N(0, 0.08²) rad;
  30 % are "free": y uniform in [−17, 17] m, yaw uniform in [−π, π);
* x is uniform in [4, 66] m ahead of the ego;
* sizes uniform in l ∈ [3.5, 5.3], w ∈ [1.55, 2.1], h ∈ [1.35, 2.0] m
  (covers the evaluation's 3.8 × 1.7 × 1.5 target and 5.1 × 2.0 × 1.9
  obstacles), drawn independently per dimension; with
  ``catalogue_fraction = p > 0`` a car is instead, with probability p, one of
  the :data:`VEHICLE_CATALOGUE` models the built-in scenarios use (target,
  obstacle and ego car, each dimension × (1 + N(0, 0.01²))). Independent
  uniform sizes carry no cue linking a car's visible face to its length, so
  a detector trained on them predicts about the mean length (≈ 4.4 m) for
  every car; with real models height and width tell the length, as they
  would for a detector trained on the simulator's vehicle library;
* a car that overlaps an earlier kept car or the ego (0.3 m margin) is
  dropped, so dense layouts with partial occlusions arise naturally;
* absent cars are parked 1 km behind the ego (beyond the lidar's range).

A *sample* is ``(points (R, 4), valid (R,), gt (NUM_CARS, 7), labelled
(NUM_CARS,), ignored (NUM_CARS,), num_points (NUM_CARS,))``: a car is
*labelled* when it is present, its centre is inside the detector's range and
at least ``MIN_POINTS = 5`` lidar points fall on it (OpenPCDet's filter);
present cars that fail this are *ignored* (don't-care during training).
Everything is a pure function of the PRNG key, so a dataset is a list of keys
(``fold_in(key, i)``): nothing is stored, train / validation splits are
disjoint index ranges.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax import geometry, lidar_mjx, scenarios
from croa_jax.types import Box, Road, Scenario, VehicleParams

NUM_CARS = 12
#: (l, w, h) in metres of the vehicle models of the built-in scenarios
#: (:mod:`croa_jax.scenarios`): the target (Audi A2), the obstacles (Nissan
#: Patrol) and the ego (Tesla Model 3).
VEHICLE_CATALOGUE = np.asarray([scenarios.TARGET_SIZE, scenarios.OBSTACLE_SIZE, scenarios.EGO_SIZE], np.float32)
CATALOGUE_JITTER = 0.01
MIN_POINTS = 5
_FAR_X = -1000.0


def _nominal_scenario(num_cars: int = NUM_CARS) -> Scenario:
    """A concrete scenario with ``num_cars`` cars (for :func:`build_scene`)."""
    c = np.zeros((num_cars, 3))
    c[:, 0] = 10.0 + 8.0 * np.arange(num_cars)
    c[:, 2] = 0.75
    s = np.tile([4.0, 1.8, 1.5], (num_cars, 1))
    boxes = Box(center=jnp.asarray(c, jnp.float32), size=jnp.asarray(s, jnp.float32),
                yaw=jnp.zeros(num_cars, jnp.float32))
    return _scenario(boxes)


def _scenario(cars: Box) -> Scenario:
    dtype = cars.center.dtype
    return Scenario(
        ego=jnp.zeros(3, dtype),
        target=cars[0],
        obstacles=cars[1:],
        target_mean=cars.center[0, :2],
        target_cov=jnp.eye(2, dtype=dtype),
        road=Road(lane_centers=jnp.asarray([0.0], dtype), y_min=jnp.asarray(-20.0, dtype),
                  y_max=jnp.asarray(20.0, dtype)),
    )


@functools.lru_cache(maxsize=4)
def scene_meta(num_cars: int = NUM_CARS) -> lidar_mjx.SceneMeta:
    """Static scene metadata (geom ids) of a layout with ``num_cars`` cars."""
    with jax.ensure_compile_time_eval():  # may be first called while tracing
        return lidar_mjx.build_scene(_nominal_scenario(num_cars)).meta


def random_layout(key: jax.Array, num_cars: int = NUM_CARS, x_max: float = 66.0,
                  y_max: float = 17.0, catalogue_fraction: float = 0.0) -> tuple[Box, jax.Array]:
    """One random layout (module docstring).

    Args:
        key: PRNG key.
        num_cars: static number of car slots.
        x_max, y_max: static extent of the car centres (x ∈ [4, x_max],
            |y| ≤ y_max); the defaults fit ``second.SMALL``'s range.
        catalogue_fraction: static probability that a car is a
            :data:`VEHICLE_CATALOGUE` model instead of a uniform size (0 gives
            exactly the layouts of earlier versions).

    Returns:
        cars: Box with leading (num_cars,) (absent cars parked far away);
        present: (num_cars,) bool.
    """
    if not 0.0 <= catalogue_fraction <= 1.0:
        raise ValueError(f"catalogue_fraction must lie in [0, 1], got {catalogue_fraction}")
    ks = jax.random.split(key, 10)
    n = jax.random.randint(ks[0], (), 2, num_cars + 1)
    free = jax.random.uniform(ks[1], (num_cars,)) < 0.3
    x = jax.random.uniform(ks[2], (num_cars,), minval=4.0, maxval=x_max)
    lane_shift = jax.random.uniform(ks[3], (), minval=-1.75, maxval=1.75)
    n_lanes = int(y_max // 3.5)
    lane = jax.random.randint(ks[4], (num_cars,), -n_lanes, n_lanes + 1).astype(jnp.float32) * 3.5 + lane_shift
    y_lane = lane + 0.4 * jax.random.normal(ks[5], (num_cars,))
    y_free = jax.random.uniform(ks[6], (num_cars,), minval=-y_max, maxval=y_max)
    y = jnp.where(free, y_free, jnp.clip(y_lane, -y_max, y_max))
    flip = jax.random.uniform(ks[7], (num_cars,)) < 0.25
    yaw_lane = jnp.where(flip, jnp.pi, 0.0) + 0.08 * jax.random.normal(ks[8], (num_cars,))
    yaw_free = jax.random.uniform(ks[9], (num_cars,), minval=-jnp.pi, maxval=jnp.pi)
    yaw = jnp.where(free, yaw_free, yaw_lane)
    lo = jnp.asarray([3.5, 1.55, 1.35])
    hi = jnp.asarray([5.3, 2.1, 2.0])
    size = lo[None, :] + (hi - lo)[None, :] * jax.random.uniform(jax.random.fold_in(key, 7), (num_cars, 3))
    if catalogue_fraction > 0.0:
        k_use, k_model, k_jit = jax.random.split(jax.random.fold_in(key, 11), 3)
        use = jax.random.uniform(k_use, (num_cars,)) < catalogue_fraction
        model = jax.random.randint(k_model, (num_cars,), 0, VEHICLE_CATALOGUE.shape[0])
        model_size = jnp.asarray(VEHICLE_CATALOGUE)[model] * (
            1.0 + CATALOGUE_JITTER * jax.random.normal(k_jit, (num_cars, 3)))
        size = jnp.where(use[:, None], model_size, size)
    center = jnp.stack([x, y, 0.5 * size[:, 2]], axis=-1)
    cars = Box(center=center, size=size, yaw=yaw)

    margin = 0.3
    grown = Box(center=center, size=size + jnp.asarray([margin, margin, 0.0])[None, :], yaw=yaw)
    vehicle = VehicleParams()
    ego = geometry.ego_box(jnp.zeros(3), vehicle)
    ego = Box(center=ego.center, size=ego.size + jnp.asarray([margin, margin, 0.0]), yaw=ego.yaw)
    hits_ego = jax.vmap(lambda b: geometry.boxes_overlap(b, ego))(grown)
    pair = jax.vmap(lambda a: jax.vmap(lambda b: geometry.boxes_overlap(a, b))(grown))(grown)

    def keep_step(kept, i):
        clash = jnp.any(pair[i] & kept & (jnp.arange(num_cars) < i))
        ok = (i < n) & ~clash & ~hits_ego[i]
        return kept.at[i].set(ok), None

    present, _ = jax.lax.scan(keep_step, jnp.zeros(num_cars, bool), jnp.arange(num_cars))
    far = jnp.stack([_FAR_X - 20.0 * jnp.arange(num_cars), jnp.zeros(num_cars), 0.5 * size[:, 2]], axis=-1)
    cars = Box(center=jnp.where(present[:, None], center, far), size=size, yaw=jnp.where(present, yaw, 0.0))
    return cars, present


def boxes_to_array(b: Box) -> jax.Array:
    """(..., 7) x, y, z, l, w, h, θ of a Box."""
    return jnp.concatenate([b.center, b.size, b.yaw[..., None]], axis=-1)


def layout_extent(det_config) -> tuple[float, float]:
    """(x_max, y_max) of the layouts for a detector range: 2 m / 1 m beyond it."""
    return float(det_config.x_range[1]) + 2.0, min(17.0, float(det_config.y_range[1]) + 1.0)


def in_range(centers: jax.Array, det_config) -> jax.Array:
    """(...) bool: box centre inside the detector's x / y range."""
    return (
        (centers[..., 0] >= det_config.x_range[0]) & (centers[..., 0] < det_config.x_range[1])
        & (centers[..., 1] >= det_config.y_range[0]) & (centers[..., 1] < det_config.y_range[1])
    )


def scan_layout(key: jax.Array, cars: Box, lidar: lidar_mjx.LidarConfig):
    """Lidar scan of a layout from the ego at the origin ("boxes" backend).

    Returns:
        points: (R, 4), valid: (R,), num_points: (num_cars,) points on each car.
    """
    num_cars = cars.yaw.shape[0]
    meta = scene_meta(num_cars)
    scene = lidar_mjx.Scene.from_meta(meta)
    sc = lidar_mjx.scan(scene, _scenario(cars), jnp.zeros(3, cars.center.dtype), lidar, key, backend="boxes")
    points, valid = lidar_mjx.to_point_cloud(sc)
    geom_ids = jnp.asarray(meta.target_geom_ids + meta.obstacle_geom_ids)  # slot order
    num_points = jnp.sum(sc.geom_id[None, :] == geom_ids[:, None], axis=-1)
    return points, valid, num_points


def make_sample(key: jax.Array, lidar: lidar_mjx.LidarConfig, det_config, num_cars: int = NUM_CARS,
                catalogue_fraction: float = 0.0):
    """One training sample (module docstring). Pure in ``key``; vmap for batches.

    Args:
        key: PRNG key.
        lidar: lidar configuration (static).
        det_config: :class:`croa_jax.second.SecondConfig` (static; its range).
        num_cars: static number of car slots.
        catalogue_fraction: static share of catalogue cars (:func:`random_layout`).

    Returns:
        points (R, 4), valid (R,), gt (num_cars, 7), labelled (num_cars,),
        ignored (num_cars,), num_points (num_cars,).
    """
    k_layout, k_scan = jax.random.split(key)
    cars, present = random_layout(k_layout, num_cars, *layout_extent(det_config), catalogue_fraction)
    points, valid, num_points = scan_layout(k_scan, cars, lidar)
    inside = in_range(cars.center, det_config)
    labelled = present & inside & (num_points >= MIN_POINTS)
    ignored = present & ~labelled
    return points, valid, boxes_to_array(cars), labelled, ignored, num_points


def visibility(key: jax.Array, cars: Box, present: jax.Array, lidar: lidar_mjx.LidarConfig,
               num_points: jax.Array) -> jax.Array:
    """Lidar visibility of every car: its points over the points it gets alone.

    Args:
        key: PRNG key (the same as the scene's scan, so noise-free scans agree).
        cars: Box (num_cars,); present: (num_cars,) bool.
        lidar: lidar configuration (static).
        num_points: (num_cars,) points on each car in the full scene.

    Returns:
        (num_cars,) visible fraction in [0, 1] (0 for absent cars or cars
        that get no point even alone).
    """
    num_cars = cars.yaw.shape[0]
    far = jnp.stack([_FAR_X - 20.0 * jnp.arange(num_cars), jnp.zeros(num_cars), cars.center[:, 2]], axis=-1)

    def alone(i):
        keep = jnp.arange(num_cars) == i
        solo = Box(center=jnp.where(keep[:, None], cars.center, far), size=cars.size,
                   yaw=jnp.where(keep, cars.yaw, 0.0))
        return scan_layout(key, solo, lidar)[2][i]

    solo_points = jax.lax.map(alone, jnp.arange(num_cars))
    frac = num_points / jnp.maximum(solo_points, 1)
    return jnp.where(present & (solo_points > 0), jnp.clip(frac, 0.0, 1.0), 0.0)
