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
    half = np.array([2.55, 1.0])  # all boxes here are 5.1 x 2.0 at yaw 0
    used = set()
    for d in order:
        occupied = [i for i, s in enumerate(slots) if s["hits"] > 0]
        dists = [(np.hypot(*(np.array(slots[i]["xy"]) - d["xy"])), i) for i in occupied
                 if np.all(np.abs(np.array(slots[i]["xy"]) - d["xy"]) <= half)]
        near = min(dists) if dists else (np.inf, None)
        if near[0] <= cfg.match_radius:
            i = near[1]
            if i in used:  # a second detection on a slot refreshed in this frame: dropped
                continue
            used.add(i)
            hits = slots[i]["hits"] + 1
            w = 1.0 / min(hits, cfg.average_window)  # running mean (all yaws 0 here)
            slots[i].update(xy=slots[i]["xy"] + w * (np.asarray(d["xy"]) - slots[i]["xy"]), hits=hits, last=time)
            continue
        free = [i for i, s in enumerate(slots) if s["hits"] == 0]
        if free:
            slots[free[0]].update(xy=np.asarray(d["xy"], float), hits=1, last=time)
            used.add(free[0])
            continue
        unconf = [i for i, s in enumerate(slots) if s["hits"] < cfg.min_hits]
        if unconf:
            i = min(unconf, key=lambda i: (slots[i]["hits"], slots[i]["last"], i))
            slots[i].update(xy=np.asarray(d["xy"], float), hits=1, last=time)
            used.add(i)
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
                                   np.array([s["xy"] for s in ref])[occ], atol=1e-4)


def test_side_by_side_cars_keep_separate_slots_and_duplicates_are_dropped(jitted):
    # evaluation seed 0, run 150: O1 (42.65, 1.76) and O0 (42.05, -0.32), 0.08 m apart, were merged into one
    # slot at y = 1.34 by the old centre-radius rule, and CROA drove into O0
    o0, o1 = np.array([42.05, -0.32]), np.array([42.65, 1.76])
    mem = perception.init_memory(3)
    for t in range(5):  # O1 seen alone first (O0 hidden)
        mem = jitted["memory"](mem, _boxes([o1, [0.0, 0.0]]), jnp.array([True, False]), jnp.array([0.9, 0.1]),
                               jnp.float32(t * DT))
    for t in range(5, 15):  # then O0 alone, then both
        both = t >= 10
        mem = jitted["memory"](mem, _boxes([o0, o1]), jnp.array([True, both]), jnp.array([0.8, 0.9]),
                               jnp.float32(t * DT))
    hits = np.asarray(mem.hits)
    np.testing.assert_array_equal(hits, [10, 10, 0])
    np.testing.assert_allclose(np.asarray(mem.boxes.center[:2, :2]), [o1, o0], atol=1e-5)
    # two boxes on the same car in one frame refresh its slot once; the duplicate takes no slot
    dup = jitted["memory"](mem, _boxes([o0 + [0.3, 0.1], o0]), jnp.array([True, True]), jnp.array([0.9, 0.8]),
                           jnp.float32(2.0))
    np.testing.assert_array_equal(np.asarray(dup.hits), [10, 11, 0])
    w = 1.0 / CFG.average_window
    np.testing.assert_allclose(np.asarray(dup.boxes.center[1, :2]), o0 + w * np.array([0.3, 0.1]), atol=1e-5)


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
    # ego half sizes (2.345, 0.925): centres (12.34, 0.9) and (10.5, 0.5) lie in its footprint; (12.36, 0) and
    # (10, 0.93) do not although their boxes overlap the ego deeply; (14.89, 0) only touches it (a car being hit)
    boxes = _boxes([[10.5, 0.5], [20.0, 0.0], [12.34, 0.9], [12.36, 0.0], [10.0, 0.93], [10.0 + 4.89, 0.0]])
    over = jax.jit(perception.centred_on_ego)(boxes, ego)
    chex.assert_shape(over, (6,))
    np.testing.assert_array_equal(np.asarray(over), [True, False, True, False, False, False])
    # brute force: a box is dropped iff its centre is inside the ego rectangle (yaw 0 here)
    c = np.asarray(boxes.center[:, :2])
    ref = (np.abs(c[:, 0] - 10.0) <= 0.5 * 4.69) & (np.abs(c[:, 1]) <= 0.5 * 1.85)
    np.testing.assert_array_equal(np.asarray(over), ref)
    mem = perception.init_memory(4)
    for t in range(3):
        mem = perception.update_memory(mem, boxes[jnp.array([0, 1, 5])], jnp.array([True, True, True]),
                                       jnp.array([0.9, 0.8, 0.7]), jnp.float32(t), CFG)
    cleared = jax.jit(perception.forget_under_ego)(mem, ego)
    # the box centred under the ego is freed; the far one and the one the ego is touching are kept
    np.testing.assert_array_equal(np.asarray(cleared.hits), [0, 3, 3, 0])


# ----------------------------------------------------------------------------- target association at the prior


def test_wrong_association_does_not_lock_the_track(jitted):
    tr = _prior()  # μ_0 = (50, 0), Σ_0 = I
    # a wrong detection inside the prior gate (2.7 m short of the target) is taken first ...
    tr, idx = jitted["update"](tr, jnp.array([[47.3, 0.0]]), jnp.array([True]))
    assert int(idx) == 0
    np.testing.assert_allclose(tr.mean, [47.3, 0.0], rtol=1e-6)
    # ... and the true target, 3.0 m from that mean (beyond a gate around the current mean), is taken later
    tr = jitted["predict"](tr, DT)
    tr, idx = jitted["update"](tr, jnp.array([[50.3, 0.2]]), jnp.array([True]))
    assert int(idx) == 0
    np.testing.assert_allclose(tr.mean, [50.3, 0.2], rtol=1e-6)
    chex.assert_shape(tr.prior_mean, (2,))
    np.testing.assert_allclose(tr.prior_mean, [50.0, 0.0])


def test_highest_scored_gated_detection_wins():
    tr = _prior()
    upd = jax.jit(lambda tr, c, v, s: perception.update_track(tr, c, v, CFG, s))
    centers = jnp.array([[50.1, 0.0], [48.5, 1.0], [60.0, 0.0]])
    valid = jnp.array([True, True, True])
    _, idx = upd(tr, centers, valid, jnp.array([0.4, 0.9, 1.0]))  # index 2 is outside the gate
    assert int(idx) == 1
    _, idx = upd(tr, centers, valid, jnp.array([0.9, 0.9, 1.0]))  # tie: closest to the current mean
    assert int(idx) == 0
    _, idx = upd(tr, centers, jnp.array([False, False, True]), jnp.array([0.9, 0.9, 1.0]))
    assert int(idx) == -1


# ----------------------------------------------------------------------------- running mean, sizes


def test_running_mean_and_yaw_modulo_pi(jitted):
    mem = perception.init_memory(2)
    one = jnp.array([True])
    mem = jitted["memory"](mem, _boxes([[20.0, 0.0]]), one, jnp.array([0.9]), jnp.float32(0))
    mem = jitted["memory"](mem, _boxes([[21.0, 0.4]], yaw=np.pi + 0.1), one, jnp.array([0.9]), jnp.float32(1))
    # second hit: weight 1/2; yaw π + 0.1 is the same box orientation as 0.1
    np.testing.assert_allclose(mem.boxes.center[0, :2], [20.5, 0.2], atol=1e-5)
    np.testing.assert_allclose(mem.boxes.yaw[0], 0.05, atol=1e-5)
    # a 90°-confused detection counts as a hit but leaves the box as it is
    before = mem
    mem = jitted["memory"](mem, _boxes([[21.0, 0.0]], yaw=0.5 * np.pi), one, jnp.array([0.9]), jnp.float32(2))
    assert int(mem.hits[0]) == 3
    np.testing.assert_allclose(mem.boxes.center[0], before.boxes.center[0])
    np.testing.assert_allclose(mem.boxes.yaw[0], before.boxes.yaw[0])
    # the window caps the weight: after many hits a detection moves the box by 1/average_window
    for t in range(3, 40):
        mem = jitted["memory"](mem, _boxes([[20.5, 0.2]], yaw=0.05), one, jnp.array([0.9]), jnp.float32(t))
    mem = jitted["memory"](mem, _boxes([[21.5, 0.2]], yaw=0.05), one, jnp.array([0.9]), jnp.float32(40))
    np.testing.assert_allclose(mem.boxes.center[0, 0], 20.5 + 1.0 / CFG.average_window, atol=1e-4)


def test_plausible_size():
    sizes = np.array([[4.5, 1.8, 1.5], [0.5, 1.8, 1.5], [4.5, 1.8, 5.0], [12.0, 2.5, 2.0], [2.5, 1.2, 0.8]])
    boxes = Box(center=jnp.zeros((5, 3)), size=jnp.asarray(sizes, jnp.float32), yaw=jnp.zeros(5))
    ok = jax.jit(lambda b: perception.plausible_size(b, CFG))(boxes)
    chex.assert_shape(ok, (5,))
    ref = np.all((sizes >= np.array(CFG.min_size)) & (sizes <= np.array(CFG.max_size)), axis=1)
    np.testing.assert_array_equal(np.asarray(ok), ref)
    assert ref.tolist() == [True, False, False, False, True]


def test_bad_new_tracker_fields():
    with pytest.raises(ValueError, match="free_core"):
        TrackerConfig(free_core=0.0)
    with pytest.raises(ValueError, match="free_min_rays"):
        TrackerConfig(free_min_rays=0)
    with pytest.raises(ValueError, match="min_size"):
        TrackerConfig(min_size=(5.0, 1.0, 1.0), max_size=(4.0, 3.0, 3.0))
    with pytest.raises(ValueError, match="free_margin"):
        TrackerConfig(free_margin=-1.0)


# ----------------------------------------------------------------------------- free space


def _brute_segment_box(start, end, center, half, yaw, n=4001):
    """Dense sampling reference: max over the segment of the inside depth min_a(half_a − |q_a|).

    Returns (crosses, ambiguous): the depth is 1-Lipschitz along the segment, so
    the sampled max is within the sample spacing of the true max.
    """
    t = np.linspace(0.0, 1.0, n)[None, :, None]
    p = start[:, None, :] + t * (end - start)[:, None, :]  # (N, n, 3)
    r = p - center[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    q = np.stack([c * r[..., 0] + s * r[..., 1], c * r[..., 1] - s * r[..., 0], r[..., 2]], axis=-1)
    depth = np.min(half[:, None, :] - np.abs(q), axis=-1).max(axis=1)
    spacing = np.linalg.norm(end - start, axis=-1) / (n - 1)
    return depth >= 0, np.abs(depth) <= spacing + 1e-6


def test_segment_crosses_box_vs_dense_sampling():
    rng = np.random.default_rng(3)
    N = 2000
    start = rng.uniform(-5, 5, (N, 3))
    end = rng.uniform(-5, 5, (N, 3))
    center = rng.uniform(-1, 1, (N, 3))
    half = rng.uniform(0.5, 2.5, (N, 3))
    yaw = rng.uniform(-np.pi, np.pi, N)
    # a few axis-parallel segments (zero direction components)
    end[:200, 1:] = start[:200, 1:]
    end[200:400, 2] = start[200:400, 2]
    f = jax.jit(jax.vmap(perception.segment_crosses_box))
    got = np.asarray(f(*(jnp.asarray(a, jnp.float32) for a in (start, end, center, half, yaw))))
    chex.assert_shape(got, (N,))
    ref, amb = _brute_segment_box(start, end, center, half, yaw, n=2001)
    ok = ~amb
    assert ok.sum() > 0.95 * N and 0.2 < ref[ok].mean() < 0.8
    np.testing.assert_array_equal(got[ok], ref[ok])


def test_free_space_counts_core_and_margin():
    # a box straight ahead of a sensor at the origin, rays along +x at three heights
    box = _boxes([[10.0, 0.0]], size=(4.0, 2.0, 2.0))  # x 8–12, core (free_core 0.5): x 9–11, z 0.5–1.5
    z = np.array([1.0, 1.2, 3.0])
    def rays(x_end):
        return jnp.asarray(np.stack([np.full(3, x_end), np.zeros(3), z], axis=1), jnp.float32)
    cnt = jax.jit(lambda b, s, p, v: perception.free_space_counts(b, s, p, v, CFG))
    for x_end, expect in ((30.0, 2), (8.0, 0), (9.2, 0), (9.4, 2)):
        # horizontal rays from (0, 0, z): the ones at z 1.0 and 1.2 cross the core (x ≥ 9) when their
        # free segment, which ends free_margin = 0.3 m before the point, reaches it; z = 3 passes above
        pts = rays(x_end)
        n = 0
        for i in range(3):
            sensor = jnp.asarray([0.0, 0.0, z[i]], jnp.float32)
            c = cnt(box, sensor, pts[i:i + 1], jnp.array([True]))
            chex.assert_shape(c, (1,))
            n += int(c[0])
        assert n == expect, (x_end, n)
    # invalid rays never count
    sensor = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)
    assert int(cnt(box, sensor, rays(30.0)[:1], jnp.array([False]))[0]) == 0


def _lidar_world():
    """A hand-made scene (independent of the registered layouts): ego at the origin, three parked cars."""
    from croa_jax.types import Road, Scenario, make_box

    obstacles = make_box(np.array([[12.0, 3.5], [30.0, 0.0], [20.0, -3.5]]), np.tile([5.1, 2.0, 1.9], (3, 1)),
                         np.zeros(3))
    target = make_box(np.array([38.0, 0.0]), np.array([3.8, 1.7, 1.5]), np.array(0.0))
    road = Road(lane_centers=jnp.array([-3.5, 0.0, 3.5, 7.0]), y_min=jnp.array(-5.25), y_max=jnp.array(8.75))
    return Scenario(ego=jnp.zeros(3), target=target, obstacles=obstacles, target_mean=jnp.array([38.0, 0.0]),
                    target_cov=jnp.eye(2), road=road)


@pytest.mark.timeout(300)
def test_scan_carves_a_stale_box_in_the_path_and_keeps_real_and_hidden_ones():
    from croa_jax import lidar_mjx

    sc = _lidar_world()
    cfg = lidar_mjx.LidarConfig(points_per_ring=512)
    scene = lidar_mjx.build_scene(sc)
    pose = jnp.zeros(3)
    scan = lidar_mjx.scan(scene, sc, pose, cfg, jax.random.PRNGKey(0))
    pts, valid = lidar_mjx.to_point_cloud(scan)
    down = np.nonzero(cfg.elevations < 0)[0]
    pts = pts.reshape(cfg.channels, cfg.points_per_ring, 4)[down][:, ::2, :3].reshape(-1, 3)
    valid = valid.reshape(cfg.channels, cfg.points_per_ring)[down][:, ::2].reshape(-1)
    sensor = jnp.asarray([0.0, 0.0, cfg.mount_height])
    # memory: the three real cars, the target hidden behind obstacle 1 (x 30), a stale box in the ego's path
    # at x 20 (nothing there), and a mirrored box of obstacle 0 (on the ego's side of its visible face)
    slots_xy = [[12.0, 3.5], [30.0, 0.0], [20.0, -3.5], [38.0, 0.0], [20.0, 0.0], [12.0, 1.6]]
    sizes = [(5.1, 2.0, 1.9)] * 3 + [(3.8, 1.7, 1.5)] + [(4.5, 1.9, 1.8)] * 2
    boxes = Box(center=jnp.asarray([[x, y, 0.5 * s[2]] for (x, y), s in zip(slots_xy, sizes)], jnp.float32),
                size=jnp.asarray(sizes, jnp.float32), yaw=jnp.zeros(6, jnp.float32))
    mem = perception.ObstacleMemory(boxes=boxes, hits=jnp.full((6,), 3, jnp.int32), last_seen=jnp.zeros(6))
    carve = jax.jit(lambda m, p, s, x, v: perception.carve_memory(m, p, s, x, v, CFG))
    carved, freed = carve(mem, pose, sensor, pts, valid)
    chex.assert_shape(freed, (6,))
    chex.assert_shape(carved.hits, (6,))
    np.testing.assert_array_equal(np.asarray(freed), [False, False, False, False, True, True])
    np.testing.assert_array_equal(np.asarray(carved.hits), [3, 3, 3, 3, 0, 0])
    # the freed slots are no longer handed to the planner
    _, confirmed = perception.planner_obstacles(carved, pose, CFG)
    np.testing.assert_array_equal(np.asarray(confirmed), [True, True, True, True, False, False])
    # same counts as an independent NumPy count over every ray against every slot core
    ego_boxes = perception.boxes_to_ego(mem.boxes, pose)
    p = np.asarray(pts, float)[np.asarray(valid)]
    v = p - np.asarray(sensor)[None]
    L = np.linalg.norm(v, axis=1)
    ends = np.asarray(sensor)[None] + (np.maximum(L - CFG.free_margin, 0) / L)[:, None] * v
    counts = []
    s0 = np.asarray(sensor, float)
    for k in range(6):
        c = np.asarray(ego_boxes.center[k], float)
        h = CFG.free_core * 0.5 * np.asarray(ego_boxes.size[k], float)
        # segments farther from the centre than the core's half diagonal cannot cross it: sample the rest
        u = np.clip(((c - s0)[None] * (ends - s0)).sum(1) / np.maximum(((ends - s0) ** 2).sum(1), 1e-12), 0, 1)
        near = np.linalg.norm(s0 + u[:, None] * (ends - s0) - c, axis=1) <= np.linalg.norm(h) + 0.1
        n = int(near.sum())
        cross, amb = _brute_segment_box(np.repeat(s0[None], n, 0), ends[near], np.repeat(c[None], n, 0),
                                        np.repeat(h[None], n, 0), np.repeat(float(ego_boxes.yaw[k]), n), n=2001)
        counts.append((int(cross.sum()), int(amb.sum())))
    got = np.asarray(perception.free_space_counts(ego_boxes, sensor, pts, valid, CFG))
    for k, (ref, amb) in enumerate(counts):
        assert abs(int(got[k]) - ref) <= amb, (k, got[k], ref, amb)
    assert got[4] >= CFG.free_min_rays and got[5] >= CFG.free_min_rays and got[:4].max() < CFG.free_min_rays


def test_passed_cars_are_forgotten_so_a_car_ahead_gets_a_slot():
    from croa_jax.geometry import ego_box
    from croa_jax.types import VehicleParams

    veh = VehicleParams()
    rng = np.random.default_rng(5)
    pose = jnp.array([30.0, -1.0, 0.3])
    ego = ego_box(pose, veh)
    xy = rng.uniform([10.0, -8.0], [45.0, 8.0], size=(64, 2))
    yaw = rng.uniform(-np.pi, np.pi, size=64)
    boxes = Box(center=jnp.asarray(np.c_[xy, np.full(64, 0.95)], jnp.float32),
                size=jnp.asarray(np.tile([5.1, 2.0, 1.9], (64, 1)), jnp.float32), yaw=jnp.asarray(yaw, jnp.float32))
    fn = jax.jit(lambda b, e: perception.behind_ego(b, e, CFG.behind_margin))
    behind = np.asarray(fn(boxes, ego))
    chex.assert_shape(behind, (64,))
    # brute force: every corner's coordinate along the ego heading, measured from the ego centre
    c, s = np.cos(yaw), np.sin(yaw)
    corners = xy[:, None, :] + np.stack([np.stack([c * dx - s * dy, s * dx + c * dy], -1)
                                         for dx, dy in ((2.55, 1.0), (-2.55, 1.0), (-2.55, -1.0), (2.55, -1.0))], 1)
    along = (corners - np.asarray(pose[:2])) @ np.array([np.cos(0.3), np.sin(0.3)])
    ref = np.all(along < -0.5 * veh.length - CFG.behind_margin, axis=1)
    np.testing.assert_array_equal(behind, ref)
    assert 0 < ref.sum() < 64
    # three slots, all confirmed by passed cars; after the ego has passed them a car ahead finds a slot
    mem = perception.init_memory(3)
    passed = _boxes([[5.0, 0.0], [12.0, 3.0], [18.0, -3.0]])
    for t in range(3):
        mem = perception.update_memory(mem, passed, jnp.ones(3, bool), jnp.array([0.9, 0.8, 0.7]), jnp.float32(t),
                                       CFG)
    ahead = _boxes([[45.0, -4.0]])
    full = perception.update_memory(mem, ahead, jnp.ones(1, bool), jnp.array([0.9]), jnp.float32(3), CFG)
    assert not np.any(np.isclose(np.asarray(full.boxes.center[:, 0]), 45.0))  # dropped: every slot confirmed
    freed = jax.jit(lambda m, e: perception.forget_behind_ego(m, e, CFG.behind_margin))(mem, ego)
    chex.assert_shape(freed.hits, (3,))
    np.testing.assert_array_equal(np.asarray(freed.hits), [0, 0, 0])
    taken = perception.update_memory(freed, ahead, jnp.ones(1, bool), jnp.array([0.9]), jnp.float32(3), CFG)
    np.testing.assert_allclose(np.asarray(taken.boxes.center[0, :2]), [45.0, -4.0])
    # a car beside the ego is not behind it; margin inf turns the rule off
    beside = _boxes([[30.0, 2.5]])
    assert not bool(perception.behind_ego(beside, ego, CFG.behind_margin)[0])
    assert not np.any(np.asarray(perception.behind_ego(passed, ego, np.inf)))
    with pytest.raises(ValueError, match="behind_margin"):
        TrackerConfig(behind_margin=-1.0)


def test_duplicate_slots_are_freed_and_side_by_side_cars_kept():
    """free_duplicate_slots against a brute-force reference with shapely's polygon IoU."""
    pytest.importorskip("shapely")
    from shapely.geometry import Polygon

    from croa_jax.geometry import box_vertices

    rng = np.random.default_rng(17)
    S, trials = 8, 40
    fn = jax.jit(lambda m: perception.free_duplicate_slots(m, CFG))
    freed_any = kept_pairs = 0
    for trial in range(trials):
        # clustered centres so that overlaps, near misses and clear separations all occur
        xy = rng.uniform([0.0, -4.0], [14.0, 4.0], (S, 2))
        size = np.c_[rng.uniform(3.5, 5.3, S), rng.uniform(1.6, 2.1, S), np.full(S, 1.8)]
        yaw = rng.choice([0.0, 0.0, 0.1, np.pi / 2], S) + rng.normal(0, 0.05, S)
        hits = rng.integers(0, 6, S).astype(np.int32)
        hits[rng.random(S) < 0.2] = 0  # some empty slots
        boxes = Box(center=jnp.asarray(np.c_[xy, np.full(S, 0.9)], jnp.float32), size=jnp.asarray(size, jnp.float32),
                    yaw=jnp.asarray(yaw, jnp.float32))
        mem = perception.ObstacleMemory(boxes=boxes, hits=jnp.asarray(hits),
                                        last_seen=jnp.where(jnp.asarray(hits) > 0, 1.0, -jnp.inf))
        out, freed = fn(mem)
        chex.assert_shape(freed, (S,))
        chex.assert_shape(out.hits, (S,))
        polys = [Polygon(np.asarray(box_vertices(jax.tree_util.tree_map(lambda a: a[i], boxes)))) for i in range(S)]
        ref = np.zeros(S, bool)
        for i in range(S):
            for j in range(S):
                if i == j or hits[i] == 0 or hits[j] == 0:
                    continue
                inter = polys[i].intersection(polys[j]).area
                iou = inter / (polys[i].area + polys[j].area - inter)
                if iou >= CFG.duplicate_iou and (hits[j] > hits[i] or (hits[j] == hits[i] and j < i)):
                    ref[i] = True
                elif 0 < iou < CFG.duplicate_iou:
                    kept_pairs += 1
        np.testing.assert_array_equal(np.asarray(freed), ref, err_msg=f"trial {trial}")
        np.testing.assert_array_equal(np.asarray(out.hits), np.where(ref, 0, hits))
        freed_any += int(ref.sum())
    assert freed_any > 10 and kept_pairs > 0  # both branches were exercised

    # the two cases that matter: one far car detected twice, 2.1 m wandering along its length, shares a slot no
    # more; two cars parked side by side (centres 1.9 m apart: the 2 m wide boxes overlap by 0.1 m) keep theirs
    mem = perception.init_memory(4)
    mem = mem.replace(boxes=_boxes([[26.4, -2.9], [28.5, -2.8], [40.0, 0.0], [40.0, 1.9]]),
                      hits=jnp.array([9, 11, 5, 5], jnp.int32), last_seen=jnp.ones(4))
    out, freed = fn(mem)
    np.testing.assert_array_equal(np.asarray(freed), [True, False, False, False])
    # a detection of a car that found no slot takes the freed one
    ahead = _boxes([[15.3, -2.6]])
    full = perception.update_memory(mem, ahead, jnp.ones(1, bool), jnp.array([0.9]), jnp.float32(2), CFG)
    assert not np.any(np.isclose(np.asarray(full.boxes.center[:, 0]), 15.3))
    taken = perception.update_memory(out, ahead, jnp.ones(1, bool), jnp.array([0.9]), jnp.float32(2), CFG)
    np.testing.assert_allclose(np.asarray(taken.boxes.center[0, :2]), [15.3, -2.6])
    # above 1 turns it off; 0 or negative is refused
    off = perception.free_duplicate_slots(mem, TrackerConfig(duplicate_iou=1.5))[1]
    assert not np.any(np.asarray(off))
    with pytest.raises(ValueError, match="duplicate_iou"):
        TrackerConfig(duplicate_iou=0.0)


# ----------------------------------------------------------------------------- lidar guard


def test_point_clearance_matches_shapely():
    pytest.importorskip("shapely")
    from shapely.geometry import Point, Polygon

    from croa_jax.geometry import box_vertices

    rng = np.random.default_rng(11)
    n_box, n_pts = 40, 64
    xy = rng.uniform(-3, 3, (n_box, 2))
    size = np.c_[rng.uniform(1, 6, n_box), rng.uniform(0.5, 3, n_box), np.full(n_box, 1.5)]
    yaw = rng.uniform(-np.pi, np.pi, n_box)
    boxes = Box(center=jnp.asarray(np.c_[xy, np.full(n_box, 0.75)], jnp.float32),
                size=jnp.asarray(size, jnp.float32), yaw=jnp.asarray(yaw, jnp.float32))
    pts = rng.uniform(-8, 8, (n_box, n_pts, 3))
    pts[..., 2] = rng.uniform(-0.2, 2.0, (n_box, n_pts))
    valid = rng.random((n_box, n_pts)) < 0.8
    min_h = 0.3
    f = jax.jit(jax.vmap(lambda p, v, b: perception.point_clearance(p, v, b, min_h)))
    got = np.asarray(f(jnp.asarray(pts, jnp.float32), jnp.asarray(valid), boxes))
    chex.assert_shape(got, (n_box,))
    for k in range(n_box):
        poly = Polygon(np.asarray(box_vertices(jax.tree_util.tree_map(lambda a: a[k], boxes))))
        counts = valid[k] & (pts[k, :, 2] >= min_h)
        ref = min((poly.distance(Point(*p[:2])) for p in pts[k][counts]), default=np.inf)
        np.testing.assert_allclose(got[k], ref, atol=1e-4)
    assert (got == 0).any() and (got > 0).any()  # points inside and outside the boxes were drawn
    # no point counts (all ground or invalid): +inf
    none = perception.point_clearance(jnp.asarray(pts[0] * np.array([1.0, 1.0, 0.0]), jnp.float32),
                                      jnp.asarray(valid[0]), jax.tree_util.tree_map(lambda a: a[0], boxes), min_h)
    assert np.isinf(float(none))


def test_lidar_guard_stops_before_a_seen_surface_and_lets_the_ego_back_off():
    from croa_jax.types import VehicleParams

    veh = VehicleParams()
    half = 0.5 * veh.length
    dt, margin = 0.1, 0.3
    guard = jax.jit(lambda p, v, u, m: perception.lidar_guard(p, v, u, dt, veh, m, 0.3))
    # a wall of returns 0.5 m ahead of the front bumper (x = half + 0.5) at 0.8 m height, plus ground returns
    ys = np.linspace(-1.5, 1.5, 31)
    wall = np.stack([np.full_like(ys, half + 0.5), ys, np.full_like(ys, 0.8)], axis=1)
    ground = np.stack([np.full_like(ys, half + 0.05), ys, np.zeros_like(ys)], axis=1)
    pts = jnp.asarray(np.concatenate([wall, ground]), jnp.float32)
    valid = jnp.ones((pts.shape[0],), bool)
    for v, expect in ((1.0, False), (1.9, False), (2.1, True), (4.0, True), (-1.0, False), (0.0, False)):
        # a step of v·dt: the gap becomes 0.5 − v dt, refused once it is below the 0.3 m margin
        stop, clear = guard(pts, valid, jnp.array([v, 0.0]), margin)
        chex.assert_shape(stop, ())
        chex.assert_shape(clear, ())
        np.testing.assert_allclose(float(clear), 0.5 - v * dt, atol=1e-5)
        assert bool(stop) == expect, (v, float(clear))
    # margin 0 turns the guard off; invalid points are not seen; ground points alone never stop it
    assert not bool(guard(pts, valid, jnp.array([4.0, 0.0]), 0.0)[0])
    assert not bool(guard(pts, jnp.zeros_like(valid), jnp.array([4.0, 0.0]), margin)[0])
    assert not bool(guard(jnp.asarray(ground, jnp.float32), valid[:31], jnp.array([4.0, 0.0]), margin)[0])
    # already within the margin (0.1 m): standing or backing off is allowed, creeping closer is not
    near = pts.at[:31, 0].set(half + 0.1)
    assert not bool(guard(near, valid, jnp.array([0.0, 0.3]), margin)[0])
    assert not bool(guard(near, valid, jnp.array([-0.5, 0.0]), margin)[0])
    assert bool(guard(near, valid, jnp.array([0.2, 0.0]), margin)[0])
