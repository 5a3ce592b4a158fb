"""Tests for croa_jax.perception: target tracker, obstacle memory, frames (issue 7)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from croa_jax import perception
from croa_jax.perception import TrackerConfig
from croa_jax.types import Box

CFG = TrackerConfig()
DT = 0.1


@pytest.fixture(scope="module")
def jitted():
    predict = jax.jit(lambda tr, dt: perception.predict_track(tr, dt, CFG))
    update = jax.jit(lambda tr, c, v: perception.update_track(tr, c, v, CFG))
    memory = jax.jit(lambda m, b, u, s, t: perception.update_memory(m, b, u, s, t, CFG))
    return {"predict": predict, "update": update, "memory": memory}


def _prior():
    return perception.init_track(jnp.array([50.0, 0.0]), jnp.eye(2) * 1.0)


def _boxes(xy, size=(5.1, 2.0, 1.9), yaw=0.0):
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = xy.shape[0]
    center = np.concatenate([xy, np.full((n, 1), 0.5 * size[2])], axis=1)
    return Box(center=jnp.asarray(center, jnp.float32), size=jnp.asarray(np.tile(size, (n, 1)), jnp.float32),
               yaw=jnp.full((n,), yaw, jnp.float32))


def test_prior_kept_until_first_detection(jitted):
    tr = _prior()
    for _ in range(5):
        tr = jitted["predict"](tr, DT)
    chex.assert_shape(tr.mean, (2,))
    chex.assert_shape(tr.cov, (2, 2))
    np.testing.assert_allclose(tr.cov, np.eye(2))
    np.testing.assert_allclose(tr.mean, [50.0, 0.0])
    assert not bool(tr.seen) and float(tr.unseen_time) == 0.0


def test_covariance_grows_while_unseen_and_resets_on_detection(jitted):
    tr = _prior()
    centers = jnp.array([[50.4, -0.3], [30.0, 3.5]])
    tr, idx = jitted["update"](tr, centers, jnp.array([True, True]))
    assert int(idx) == 0 and bool(tr.detected) and bool(tr.seen)
    np.testing.assert_allclose(tr.mean, [50.4, -0.3], rtol=1e-6)  # mean = latest detection
    R = CFG.meas_std**2
    np.testing.assert_allclose(tr.cov, R * np.eye(2), rtol=1e-6)
    # unseen for n ticks: Σ = R + min(q τ, max_var) I, strictly growing then capped
    traces = []
    for n in range(1, 120):
        tr = jitted["predict"](tr, DT)
        tr, idx = jitted["update"](tr, centers[1:], jnp.array([True]))  # only an obstacle far away
        assert int(idx) == -1 and not bool(tr.detected)
        expected = R + min(CFG.growth_rate * n * DT, CFG.max_var)
        np.testing.assert_allclose(tr.cov, expected * np.eye(2), rtol=1e-5, atol=1e-6)
        traces.append(float(jnp.trace(tr.cov)))
    traces = np.array(traces)
    n_cap = int(np.ceil(CFG.max_var / (CFG.growth_rate * DT)))
    assert np.all(np.diff(traces[: n_cap - 1]) > 0)
    np.testing.assert_allclose(traces[n_cap:], 2 * (R + CFG.max_var), rtol=1e-5)
    np.testing.assert_allclose(tr.mean, [50.4, -0.3], rtol=1e-6)  # mean stays at the last detection
    # re-detection resets the covariance
    tr = jitted["predict"](tr, DT)
    tr, idx = jitted["update"](tr, jnp.array([[50.2, 0.1]]), jnp.array([True]))
    assert int(idx) == 0
    np.testing.assert_allclose(tr.cov, R * np.eye(2), rtol=1e-6)
    assert float(tr.unseen_time) == 0.0


def test_gate_picks_closest_and_rejects_far_or_invalid(jitted):
    tr = _prior()
    # closest gated one wins (index 2), the invalid closer one (index 1) is ignored
    centers = jnp.array([[51.5, 0.0], [50.0, 0.1], [50.3, 0.2], [45.0, 0.0]])
    valid = jnp.array([True, False, True, True])
    _, idx = jitted["update"](tr, centers, valid)
    assert int(idx) == 2
    # brute-force reference of the gate
    S = np.eye(2) * 1.0 + CFG.meas_std**2 * np.eye(2)
    d = np.asarray(centers) - np.array([50.0, 0.0])
    d2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(S), d)
    ok = np.asarray(valid) & (d2 <= CFG.gate_chi2) & (np.linalg.norm(d, axis=1) <= CFG.gate_radius)
    assert int(idx) == int(np.argmin(np.where(ok, d2, np.inf)))
    # a detection beyond the Euclidean cap is never the target, even with a huge covariance
    wide = perception.init_track(jnp.array([50.0, 0.0]), jnp.eye(2) * 100.0)
    _, idx = jitted["update"](wide, jnp.array([[50.0 + CFG.gate_radius + 0.5, 0.0]]), jnp.array([True]))
    assert int(idx) == -1


def _reference_memory(slots, dets, cfg, time):
    """Independent Python re-statement of the slot rules (module docstring)."""
    slots = [dict(s) for s in slots]
    order = sorted([d for d in dets if d["usable"]], key=lambda d: -d["score"])
    for d in order:
        occupied = [i for i, s in enumerate(slots) if s["hits"] > 0]
        dists = [(np.hypot(*(np.array(slots[i]["xy"]) - d["xy"])), i) for i in occupied]
        near = min(dists) if dists else (np.inf, None)
        if near[0] <= cfg.match_radius:
            i = near[1]
            slots[i].update(xy=d["xy"], hits=slots[i]["hits"] + 1, last=time)
            continue
        free = [i for i, s in enumerate(slots) if s["hits"] == 0]
        if free:
            slots[free[0]].update(xy=d["xy"], hits=1, last=time)
            continue
        unconf = [i for i, s in enumerate(slots) if s["hits"] < cfg.min_hits]
        if unconf:
            i = min(unconf, key=lambda i: (slots[i]["hits"], slots[i]["last"], i))
            slots[i].update(xy=d["xy"], hits=1, last=time)
    return slots


def test_memory_matches_reference_on_random_sequences(jitted):
    rng = np.random.default_rng(0)
    S, D = 4, 6
    true_xy = rng.uniform([0, -5], [60, 8], size=(7, 2))
    mem = perception.init_memory(S)
    ref = [dict(xy=np.zeros(2), hits=0, last=-np.inf) for _ in range(S)]
    for t in range(40):
        pick = rng.choice(7, size=D)
        xy = true_xy[pick] + rng.normal(0, 0.3, size=(D, 2))
        usable = rng.uniform(size=D) < 0.6
        scores = rng.uniform(0.3, 1.0, size=D)
        mem = jitted["memory"](mem, _boxes(xy), jnp.asarray(usable), jnp.asarray(scores, jnp.float32),
                               jnp.float32(t * DT))
        dets = [dict(xy=xy[i], usable=bool(usable[i]), score=float(scores[i])) for i in range(D)]
        ref = _reference_memory(ref, dets, CFG, np.float32(t * DT))
        chex.assert_shape(mem.hits, (S,))
        chex.assert_shape(mem.boxes.center, (S, 3))
        np.testing.assert_array_equal(np.asarray(mem.hits), [s["hits"] for s in ref])
        occ = np.asarray(mem.hits) > 0
        np.testing.assert_allclose(np.asarray(mem.boxes.center[:, :2])[occ],
                                   np.array([s["xy"] for s in ref])[occ], atol=1e-5)


def test_hidden_obstacle_is_not_forgotten_and_false_positive_not_confirmed(jitted):
    mem = perception.init_memory(3)
    a, b = [20.0, 0.0], [30.0, 0.0]
    for t in range(3):  # both seen
        mem = jitted["memory"](mem, _boxes([a, b]), jnp.array([True, True]), jnp.array([0.9, 0.8]), jnp.float32(t))
    for t in range(3, 30):  # b hidden behind a: only a detected
        mem = jitted["memory"](mem, _boxes([a, [0.0, 0.0]]), jnp.array([True, False]), jnp.array([0.9, 0.1]),
                               jnp.float32(t))
    fp = [12.0, 5.0]  # one-frame false positive
    mem = jitted["memory"](mem, _boxes([fp]), jnp.array([True]), jnp.array([0.5]), jnp.float32(30))
    pose = jnp.array([0.0, 0.0, 0.0])
    boxes, confirmed = jax.jit(lambda m, p: perception.planner_obstacles(m, p, CFG))(mem, pose)
    chex.assert_shape(boxes.center, (3, 3))
    chex.assert_shape(confirmed, (3,))
    np.testing.assert_array_equal(np.asarray(confirmed), [True, True, False])
    np.testing.assert_allclose(np.asarray(boxes.center[:2, :2]), [a, b], atol=1e-6)
    # the unconfirmed slot is the placeholder far behind the ego
    np.testing.assert_allclose(np.asarray(boxes.center[2, :2]), [-perception.PLACEHOLDER_OFFSET, 0.0], atol=1e-3)
    np.testing.assert_allclose(np.asarray(boxes.size[2]), perception.PLACEHOLDER_SIZE)
    # every slot confirmed: a new far detection is dropped, nothing is evicted
    mem2 = jitted["memory"](mem, _boxes([fp]), jnp.array([True]), jnp.array([0.5]), jnp.float32(31))
    full = jitted["memory"](mem2, _boxes([[45.0, 3.0]]), jnp.array([True]), jnp.array([0.9]), jnp.float32(32))
    assert int(np.sum(np.asarray(full.hits) >= CFG.min_hits)) == 3
    np.testing.assert_allclose(np.asarray(full.boxes.center[:, :2]), np.asarray(mem2.boxes.center[:, :2]))


def test_frames_roundtrip_and_reference():
    rng = np.random.default_rng(1)
    pose = jnp.array([3.0, -1.0, 0.4])
    boxes = Box(center=jnp.asarray(rng.normal(size=(5, 3)) * 10, jnp.float32),
                size=jnp.ones((5, 3), jnp.float32), yaw=jnp.asarray(rng.normal(size=5), jnp.float32))
    world = jax.jit(perception.boxes_to_world)(boxes, pose)
    chex.assert_shape(world.center, (5, 3))
    c, s = np.cos(0.4), np.sin(0.4)
    ref = np.asarray(boxes.center[:, :2]) @ np.array([[c, s], [-s, c]]) + np.array([3.0, -1.0])
    np.testing.assert_allclose(np.asarray(world.center[:, :2]), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(world.yaw), np.asarray(boxes.yaw) + 0.4, rtol=1e-6)
    back = jax.jit(perception.boxes_to_ego)(world, pose)
    np.testing.assert_allclose(np.asarray(back.center), np.asarray(boxes.center), atol=1e-4)


def test_bad_tracker_config():
    with pytest.raises(ValueError, match="meas_std"):
        TrackerConfig(meas_std=0.0)
    with pytest.raises(ValueError, match="min_hits"):
        TrackerConfig(min_hits=0)
    with pytest.raises(ValueError, match="score_threshold"):
        TrackerConfig(score_threshold=1.5)
    with pytest.raises(ValueError, match="num_slots"):
        perception.init_memory(0)


def test_detections_and_slots_under_the_ego_are_dropped():
    from croa_jax.geometry import ego_box
    from croa_jax.types import VehicleParams

    ego = ego_box(jnp.array([10.0, 0.0, 0.0]), VehicleParams())
    boxes = _boxes([[10.5, 0.5], [20.0, 0.0], [10.0 + 4.89, 0.0], [10.0 + 4.91, 0.0]])
    over = jax.jit(perception.overlaps_ego)(boxes, ego)
    chex.assert_shape(over, (4,))
    # half lengths 2.345 (ego) + 2.55 (obstacle) = 4.895: the third box overlaps, the fourth does not
    np.testing.assert_array_equal(np.asarray(over), [True, False, True, False])
    mem = perception.init_memory(3)
    for t in range(3):
        mem = perception.update_memory(mem, boxes[:2], jnp.array([True, True]), jnp.array([0.9, 0.8]),
                                       jnp.float32(t), CFG)
    cleared = jax.jit(perception.forget_under_ego)(mem, ego)
    np.testing.assert_array_equal(np.asarray(cleared.hits), [0, 3, 0])
