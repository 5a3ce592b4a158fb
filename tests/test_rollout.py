"""Closed-loop rollouts over jittered multilane scenarios (issue 4 "Must show", CI-sized).

The ≥ 100-run figures are produced by ``examples/compare_planners.py --runs 100``
(outside the test suite); here a batch of B = 8 checks the same properties. The
rollouts use ``simulate``'s default batching ("map" on the CPU backend); the
batch-invariance test also runs the "vmap" strategy.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from croa_jax import planner, rollout, scenarios
from croa_jax.planner import PlannerConfig

B = 8
CFG = PlannerConfig()
SIM = rollout.SimConfig()
T = int(np.ceil(SIM.time_limit / CFG.dt - 1e-9)) * int(round(CFG.dt / SIM.sim_dt))


@pytest.fixture(scope="module")
def batch():
    """The nominal (paper Fig. 3) layout first, then B − 1 jittered ones."""
    jit = scenarios.get_scenario("multilane")(jax.random.PRNGKey(0), B)
    nominal = scenarios.multilane_nominal()
    return jax.tree_util.tree_map(lambda a, n: a.at[0].set(n), jit, nominal)


@pytest.fixture(scope="module")
def runs(batch):
    out = {}
    for name in ("croa", "rda", "pf"):
        rec, info = rollout.simulate(planner.get_planner(name), batch, CFG, jax.random.PRNGKey(1))
        out[name] = (rec, info, rollout.run_metrics(rec))
    return out


@pytest.mark.timeout(900)
def test_records_shapes_and_no_collisions(runs, batch):
    K = batch.num_obstacles
    for name, (rec, info, m) in runs.items():
        chex.assert_shape(rec.pose, (B, T, 3))
        chex.assert_shape(rec.control, (B, T, 2))
        chex.assert_shape(rec.clearance, (B, T, K + 1))
        chex.assert_shape((rec.visible_fraction, rec.occluded, rec.active), (B, T))
        chex.assert_shape((rec.reached, rec.time_to_target), (B,))
        chex.assert_shape(info.planned_states, (B, T // 3, CFG.horizon + 1, 3))
        for leaf in jax.tree_util.tree_leaves(rec):
            assert np.all(np.isfinite(np.asarray(leaf, dtype=float))), name
        clear = np.where(np.asarray(rec.active)[..., None], np.asarray(rec.clearance), np.inf)
        assert clear.min() > 0.0, f"{name} collided (min clearance {clear.min():.3f})"
        assert not m["collision"].any(), name
        # planned steps keep d0 up to the safety tolerance whenever no fallback fired
        assert m["min_clearance"].min() > 0.0


def test_croa_less_occluded_than_rda_and_pf(runs):
    """Nominal scene: CROA < RDA < PF (paper Fig. 3 / 4a). Jittered batch: CROA < RDA and CROA < PF on average.

    The jittered multilane layout keeps the target hidden behind O0 from the
    ego lane (``scenarios`` module docstring), so the ordering holds on the
    batch too; B = 8 cannot give a tight CI for the gap — the ≥ 100-run
    figures with CIs come from ``examples/compare_planners.py --runs 100``
    (or ``croa-jax evaluate --perception oracle``).
    """
    occ = {name: m["occlusion_ratio"] for name, (_, _, m) in runs.items()}
    assert occ["croa"][0] < occ["rda"][0] < occ["pf"][0] + 1e-9, {k: float(v[0]) for k, v in occ.items()}
    assert not runs["croa"][2]["stuck"][0] and not runs["rda"][2]["stuck"][0]
    means = {k: float(v.mean()) for k, v in occ.items()}
    assert means["croa"] < means["rda"] < means["pf"], means
    lo, hi = rollout.bootstrap_ci(jax.random.PRNGKey(2), occ["rda"], paired_with=occ["croa"])
    assert lo <= means["rda"] - means["croa"] <= hi
    # the summary's pooled ratio and per-run mean, each with its own CI
    rec, _, m = runs["croa"]
    s = rollout.summarize(rec, jax.random.PRNGKey(3))
    assert s["runs"] == B and s["collisions"] == 0 and s["stuck_runs"] == int(m["stuck"].sum())
    assert s["occlusion_ratio"] == pytest.approx(m["occluded_ticks"].sum() / m["active_ticks"].sum())
    assert s["occlusion_ratio_mean"] == pytest.approx(means["croa"])
    assert s["occlusion_ratio_ci"][0] <= s["occlusion_ratio"] <= s["occlusion_ratio_ci"][1]
    assert s["occlusion_ratio_mean_ci"][0] <= s["occlusion_ratio_mean"] <= s["occlusion_ratio_mean_ci"][1]


def test_croa_rho_to_infinity_is_rda(runs, batch):
    """With ρ → ∞ CROA's objective is RDA's (the occlusion term vanishes): same closed loop up to solver noise."""
    rec_inf, _ = rollout.simulate(planner.get_planner("croa"), batch, CFG, jax.random.PRNGKey(1), rho=1e7)
    rec_rda = runs["rda"][0]
    n0 = int(round(5.0 / SIM.sim_dt))  # first 5 s, before closed-loop divergence can build up
    both = (np.asarray(rec_inf.active) & np.asarray(rec_rda.active))[:, :n0]
    gap = np.linalg.norm(np.asarray(rec_inf.pose)[:, :n0, :2] - np.asarray(rec_rda.pose)[:, :n0, :2], axis=-1)
    gap_croa = np.linalg.norm(np.asarray(runs["croa"][0].pose)[:, :n0, :2] - np.asarray(rec_rda.pose)[:, :n0, :2], axis=-1)
    info = (float(np.median(gap[both])), float(np.quantile(gap[both], 0.9)), float(np.median(gap_croa[both])))
    assert np.median(gap[both]) < 0.1, info
    assert np.quantile(gap[both], 0.9) < 0.5, info
    # default-ρ CROA departs from RDA much more
    assert np.mean(gap_croa[both]) > 2 * np.mean(gap[both]), info
    m_inf = rollout.run_metrics(rec_inf)
    m_rda = runs["rda"][2]
    assert abs(m_inf["occlusion_ratio"].mean() - m_rda["occlusion_ratio"].mean()) < 0.1
    assert not m_inf["collision"].any()


def test_batch_invariance(runs, batch):
    """A run's result does not depend on the other scenarios of its batch (same per-run key)."""
    other = scenarios.get_scenario("multilane")(jax.random.PRNGKey(7), B)
    keep = np.array([0, 3])
    mixed = jax.tree_util.tree_map(lambda a, b: b.at[keep].set(a[keep]), batch, other)
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    rec_mixed, _ = rollout.simulate(planner.get_planner("croa"), mixed, CFG, keys)
    rec = runs["croa"][0]
    for field in ("pose", "control", "visible_fraction", "clearance"):
        np.testing.assert_allclose(np.asarray(getattr(rec_mixed, field))[keep], np.asarray(getattr(rec, field))[keep], atol=1e-4)
    # and a single rollout (B = 1) equals its run in the batch, with both batching strategies
    one = jax.tree_util.tree_map(lambda a: a[keep[1] : keep[1] + 1], batch)
    pf = planner.get_planner("pf")
    default = "map" if jax.default_backend() == "cpu" else "vmap"
    for strategy in ("map", "vmap"):
        rec_b = runs["pf"][0] if strategy == default else rollout.simulate(pf, batch, CFG, keys, batch=strategy)[0]
        rec_one, _ = rollout.simulate(pf, one, CFG, keys[keep[1] : keep[1] + 1], batch=strategy)
        np.testing.assert_allclose(np.asarray(rec_one.pose[0]), np.asarray(rec_b.pose[keep[1]]), atol=1e-4)
        # the two strategies agree (PF: no iterative solver whose rounding a closed loop could amplify)
        np.testing.assert_allclose(np.asarray(rec_b.pose), np.asarray(runs["pf"][0].pose), atol=1e-3)


def test_bad_input_and_summary(batch):
    bad = batch.replace(target_mean=batch.target_mean.at[1].set(batch.ego[1, :2] - jnp.array([10.0, 0.0])))
    with pytest.raises(ValueError, match="behind"):
        rollout.simulate(planner.get_planner("pf"), bad, CFG, jax.random.PRNGKey(0))
    obstacles = batch.obstacles.replace(center=batch.obstacles.center.at[2, 0, :2].set(batch.ego[2, :2]))
    with pytest.raises(ValueError, match="collision"):
        rollout.simulate(planner.get_planner("pf"), batch.replace(obstacles=obstacles), CFG, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="batched"):
        rollout.simulate(planner.get_planner("pf"), batch[0], CFG, jax.random.PRNGKey(0))
    with pytest.raises(ValueError):
        rollout.SimConfig(visibility_threshold=0.0)
    with pytest.raises(ValueError, match="batch"):
        rollout.simulate(planner.get_planner("pf"), batch, CFG, jax.random.PRNGKey(0), batch="pmap")


def test_bootstrap_ci_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    v = np.random.default_rng(0).uniform(0, 1, 200)
    lo, hi = rollout.bootstrap_ci(jax.random.PRNGKey(0), v, num=4000)
    ref = stats.bootstrap((v,), np.mean, n_resamples=4000, method="percentile", random_state=1).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.01) and hi == pytest.approx(ref.high, abs=0.01)
    assert lo < v.mean() < hi


def test_bootstrap_ci_of_a_pooled_ratio_matches_scipy():
    """The pooled ratio's CI resamples each run's numerator and denominator together (scipy's paired
    bootstrap of Σ a / Σ b is the reference); with equal denominators it is the mean's CI."""
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(3)
    den = rng.integers(5, 60, 150).astype(float)
    num = np.floor(den * rng.uniform(0.2, 0.9, 150))
    lo, hi = rollout.bootstrap_ci(jax.random.PRNGKey(0), num, num=4000, denominators=den)
    ref = stats.bootstrap((num, den), lambda a, b: a.sum() / b.sum(), paired=True, vectorized=False,
                          n_resamples=4000, method="percentile", random_state=1).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.01) and hi == pytest.approx(ref.high, abs=0.01)
    assert lo < num.sum() / den.sum() < hi
    # not the per-run mean's CI when long runs have other ratios than short ones
    mean_lo, mean_hi = rollout.bootstrap_ci(jax.random.PRNGKey(0), num / den, num=4000)
    assert (lo, hi) != pytest.approx((mean_lo, mean_hi), abs=1e-3)
    same = rollout.bootstrap_ci(jax.random.PRNGKey(0), num, num=500, denominators=np.full(150, 40.0))
    np.testing.assert_allclose(same, rollout.bootstrap_ci(jax.random.PRNGKey(0), num / 40.0, num=500), rtol=1e-12)
    with pytest.raises(ValueError, match="match"):
        rollout.bootstrap_ci(jax.random.PRNGKey(0), num, denominators=den[:-1])
    with pytest.raises(ValueError, match="not both"):
        rollout.bootstrap_ci(jax.random.PRNGKey(0), num, paired_with=num, denominators=den)


def test_visibility_geometry():
    sc = scenarios.multilane_nominal()
    pts = jax.jit(rollout.target_points, static_argnums=1)(sc.target, 24)
    chex.assert_shape(pts, (24, 2))
    # points lie on the target footprint boundary
    from croa_jax import geometry

    q = np.asarray(jax.vmap(lambda p: geometry.to_box_frame(p, sc.target))(pts))
    half = np.asarray(sc.target.size[:2]) / 2
    on_edge = np.isclose(np.abs(q[:, 0]), half[0], atol=1e-4) | np.isclose(np.abs(q[:, 1]), half[1], atol=1e-4)
    assert on_edge.all()
    f = jax.jit(rollout.visible_fraction, static_argnums=3)
    assert float(f(sc.ego, sc.target, sc.obstacles, 24)) == 0.0  # hidden behind O0 at the start
    beside = jnp.array([44.0, -3.5, 0.0])
    assert float(f(beside, sc.target, sc.obstacles, 24)) > 0.3
