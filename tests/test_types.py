"""Tests for croa_jax.types: make_box / validate_box, VehicleParams, containers as pytrees."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from croa_jax import scenarios
from croa_jax.types import Box, Scenario, VehicleParams, make_box, stack, validate_box


def test_make_box_valid_and_z_default():
    b = make_box([1.0, 2.0], [4.0, 2.0, 1.6], 0.3)
    chex.assert_shape(b.center, (3,))
    chex.assert_shape(b.size, (3,))
    chex.assert_shape(b.yaw, ())
    np.testing.assert_allclose(np.asarray(b.center), [1.0, 2.0, 0.8])
    bb = make_box(np.zeros((5, 3)), np.ones((5, 3)), np.zeros(5))
    chex.assert_shape(bb.center, (5, 3))
    assert bb.batch_shape == (5,)
    chex.assert_shape(bb.xy, (5, 2))
    np.testing.assert_allclose(np.asarray(bb.half_extents), 0.5)
    chex.assert_shape(bb[1:3].center, (2, 3))
    # 2-vector centres for a batch
    b2 = make_box(np.zeros((3, 2)), np.full((3, 3), 2.0), np.zeros(3))
    np.testing.assert_allclose(np.asarray(b2.center[:, 2]), 1.0)


@pytest.mark.parametrize(
    "center, size, yaw",
    [
        ([0.0, 0.0, 0.0], [0.0, 1.0, 1.0], 0.0),  # zero length
        ([0.0, 0.0, 0.0], [1.0, -1.0, 1.0], 0.0),  # negative width
        ([0.0, 0.0, 0.0], [1.0, 1.0, 0.0], 0.0),  # zero height
        ([0.0, 0.0, 0.0], [1.0, 1.0], 0.0),  # size has 2 entries
        ([0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.0),  # centre has 4 entries
        ([0.0], [1.0, 1.0, 1.0], 0.0),
        ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0]),  # yaw shape
        (np.zeros((3, 3)), np.ones((2, 3)), np.zeros(3)),  # leading shapes disagree
        (np.zeros((3, 3)), np.ones((3, 3)), np.zeros(2)),
        ([np.nan, 0.0, 0.0], [1.0, 1.0, 1.0], 0.0),  # NaN
        ([0.0, 0.0, 0.0], [1.0, np.nan, 1.0], 0.0),
        ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], np.nan),
        ([0.0, np.inf, 0.0], [1.0, 1.0, 1.0], 0.0),
    ],
)
def test_make_box_bad_input(center, size, yaw):
    with pytest.raises(ValueError):
        make_box(center, size, yaw)


def test_validate_box_direct_and_skipped_under_jit():
    good = make_box([0.0, 0.0], [1.0, 1.0, 1.0], 0.0)
    validate_box(good)
    with pytest.raises(ValueError):
        validate_box(good.replace(size=jnp.array([1.0, 0.0, 1.0])))
    with pytest.raises(ValueError):
        validate_box(good.replace(center=jnp.array([0.0, 0.0])))

    @jax.jit
    def f(b):
        validate_box(b)  # traced: must not inspect values
        return b.center * 2

    out = f(good)
    chex.assert_shape(out, (3,))


def test_vehicle_params_defaults_and_validation():
    v = VehicleParams()
    assert v.wheelbase == 2.87 and v.track == 1.75
    np.testing.assert_allclose(v.size, [4.69, 1.85, 1.45])
    np.testing.assert_allclose(v.u_min, [0.0, -0.5])
    np.testing.assert_allclose(v.u_max, [8.0, 0.5])
    assert jax.tree_util.tree_leaves(v) == []  # all static
    for kwargs in ({"wheelbase": 0.0}, {"length": -1.0}, {"v_min": 5.0, "v_max": 1.0}, {"steer_max": 0.0}, {"accel_max": -1.0}):
        with pytest.raises(ValueError):
            VehicleParams(**kwargs)
    out = jax.jit(lambda x, veh: x * veh.wheelbase, static_argnums=())(jnp.ones(2), v)
    chex.assert_shape(out, (2,))


def test_scenario_pytree_and_stack():
    sc = scenarios.multilane_nominal()
    assert isinstance(sc, Scenario)
    assert sc.num_obstacles == 6
    st = stack([sc, sc, sc])
    chex.assert_shape(st.ego, (3, 3))
    chex.assert_shape(st.obstacles.center, (3, 6, 3))
    chex.assert_trees_all_equal(st[1], sc)
    doubled = jax.jit(lambda s: s.replace(ego=s.ego * 2))(sc)
    chex.assert_shape(doubled.ego, (3,))
    with pytest.raises(ValueError):
        stack([])
    leaves = jax.tree_util.tree_leaves(Box(center=jnp.zeros(3), size=jnp.ones(3), yaw=jnp.zeros(())))
    assert len(leaves) == 3


def test_to_jsonable_nested_config_round_trips_through_json():
    import dataclasses
    import json

    import jax.numpy as jnp

    from croa_jax.types import to_jsonable

    @dataclasses.dataclass(frozen=True)
    class Inner:
        a: float = 1.5
        b: tuple = (1, 2)

    @dataclasses.dataclass(frozen=True)
    class Outer:
        inner: Inner = Inner()
        n: np.int64 = np.int64(3)
        arr: object = dataclasses.field(default_factory=lambda: jnp.array([0.5, 2.0]))

    out = to_jsonable(Outer())
    assert out == {"inner": {"a": 1.5, "b": [1, 2]}, "n": 3, "arr": [0.5, 2.0]}
    assert isinstance(out["n"], int)
    assert json.loads(json.dumps(out)) == out
