"""Tests of croa_jax.tuning: gradients of the closed-loop objective vs finite differences, no NaN, CLI.

One compiled ``value_and_grad`` (float64, :func:`croa_jax.tuning.tiny_config`,
B = 2 one-obstacle scenarios with the ego started 14 m further, so that the
obstacle, the collision constraints (d0) and the occlusion term (ρ) all act
within the 1.2 s rollout) is shared by every test through module-scoped
fixtures; the CLI test reuses the same compilations (same objective settings, batch
size and held-out run length), so the file compiles three programmes: the
value-and-grad, the forward objective and the held-out rollout.
"""

import argparse
import json
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from croa_jax import cli, scenarios, tuning

pytestmark = pytest.mark.timeout(600)

HELDOUT_T = 2.4  # held-out run length (s) shared by the held-out test and the CLI test (one compilation)


@pytest.fixture(scope="module")
def x64_module():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def setup(x64_module):
    cfg = tuning.tiny_config()
    sc = scenarios.get_scenario(cfg.scenario)(jax.random.PRNGKey(0), 2)
    sc = sc.replace(ego=sc.ego.at[:, 0].add(14.0))
    vg = tuning.make_value_and_grad(cfg)
    return cfg, sc, vg


def _eval(setup, rho, d0):
    """(J, dJ/dρ, dJ/dd0) at (ρ, d0) through the shared compiled function (chain rule of the parameterisation)."""
    cfg, sc, vg = setup
    params = tuning.unconstrain(rho, d0, cfg)
    (loss, aux), g = vg(params, sc)
    # log_rho = log ρ  ⇒ dJ/dρ = g_logρ / ρ;  d0 = d0_min + softplus(raw) ⇒ dJ/dd0 = g_raw / sigmoid(raw)
    s = float(jax.nn.sigmoid(params["d0_raw"]))
    return float(loss), float(g["log_rho"]) / rho, float(g["d0_raw"]) / s, aux


_OBJ = jax.jit(tuning.closed_loop_objective, static_argnums=3)


def test_objective_shapes_and_terms(setup):
    cfg, sc, vg = setup
    (loss, aux), grads = vg(tuning.unconstrain(0.02, 1.0, cfg), sc)
    chex.assert_shape(loss, ())
    chex.assert_shape([grads["log_rho"], grads["d0_raw"]], [(), ()])
    terms = aux["per_run"]
    for k in ("objective", "occlusion", "progress", "clearance", "exact_occlusion", "min_clearance"):
        chex.assert_shape(terms[k], (2,))
        assert np.all(np.isfinite(np.asarray(terms[k]))), k
    t = {k: np.asarray(v) for k, v in terms.items()}
    np.testing.assert_allclose(
        t["objective"],
        cfg.occlusion_weight * t["occlusion"] + cfg.progress_weight * t["progress"] + cfg.clearance_weight * t["clearance"],
        rtol=1e-12,
    )
    np.testing.assert_allclose(float(loss), t["objective"].mean(), rtol=1e-12)
    assert np.all((t["occlusion"] >= 0) & (t["occlusion"] <= 1))
    assert np.all((t["progress"] > 0) & (t["progress"] <= 1))
    assert not np.any(t["collision"])
    # the public objective (its own jit, shared with the finite-difference tests) gives the same value
    J = _OBJ(0.02, 1.0, sc, cfg)
    chex.assert_shape(J, ())
    np.testing.assert_allclose(float(J), float(loss), rtol=1e-9)


POINTS = [(0.02, 1.0), (0.1, 0.6), (0.04, 1.2)]


@pytest.mark.parametrize("rho,d0", POINTS)
def test_gradient_matches_central_finite_differences(setup, rho, d0):
    """Adjoint gradient vs central FD of the public objective (float64, tight polished QPs)."""
    cfg, sc, _ = setup
    _, g_rho, g_d0, _ = _eval(setup, rho, d0)
    J = lambda r, d: float(_OBJ(r, d, sc, cfg))  # noqa: E731
    hr, hd = 1e-4 * rho, 1e-4
    fd_rho = (J(rho + hr, d0) - J(rho - hr, d0)) / (2 * hr)
    fd_d0 = (J(rho, d0 + hd) - J(rho, d0 - hd)) / (2 * hd)
    for name, g, fd in (("rho", g_rho, fd_rho), ("d0", g_d0, fd_d0)):
        assert math.isfinite(g), name
        assert abs(g - fd) <= 0.05 * abs(fd) + 1e-6, f"d/d{name}: adjoint {g:.6g} vs central FD {fd:.6g}"
    # the test must not be vacuous: ρ always acts on this problem
    assert abs(fd_rho) * rho > 1e-4


def test_gradients_finite_on_a_grid(setup):
    grid_rho = [1e-4, 1e-2, 1.0, 100.0]
    grid_d0 = [0.0, 0.5, 2.0]
    for r in grid_rho:
        for d in grid_d0:
            J, g_rho, g_d0, _ = _eval(setup, r, d)
            assert all(math.isfinite(v) for v in (J, g_rho, g_d0)), (r, d, J, g_rho, g_d0)


def test_parameterisation_round_trip_and_bounds():
    cfg = tuning.TuningConfig(d0_min=0.25)
    p = tuning.unconstrain(0.02, 1.0, cfg)
    rho, d0 = tuning.constrain(p, cfg)
    np.testing.assert_allclose([float(rho), float(d0)], [0.02, 1.0], rtol=1e-5)
    rho, d0 = tuning.constrain({"log_rho": jnp.asarray(-50.0), "d0_raw": jnp.asarray(-50.0)}, cfg)
    assert float(rho) > 0 and float(d0) >= 0.25
    for bad in ((0.0, 1.0), (-1.0, 1.0), (0.1, -0.5), (float("nan"), 1.0)):
        with pytest.raises(ValueError):
            tuning.unconstrain(*bad, cfg)


def test_robust_mean_gradient():
    """Per-run spikes are clipped to clip·median|g| (and the absolute cap), NaN dropped; clip=cap=0 is the mean."""
    g = np.array([0.1, -0.2, 0.3, 2.5e4, 0.2, np.nan, -0.1, 0.15])
    ok = g[np.isfinite(g)]
    plain, n = tuning.robust_mean_gradient(g, 0.0, 0.0)
    np.testing.assert_allclose(plain, ok.sum() / g.size)
    assert n == 1
    c = 3.0 * np.median(np.abs(ok))
    rob, n = tuning.robust_mean_gradient(g, 3.0, 0.0)
    np.testing.assert_allclose(rob, np.clip(ok, -c, c).sum() / g.size)
    assert n == 2 and abs(rob) < 0.2  # the spike no longer decides the step
    capped, _ = tuning.robust_mean_gradient(np.array([50.0, -40.0, 30.0]), 0.0, 10.0)
    np.testing.assert_allclose(capped, 10.0 / 3)
    nan, n = tuning.robust_mean_gradient(np.array([np.nan, np.inf]), 3.0, 10.0)
    assert math.isnan(nan) and n == 2


def test_bad_config_and_inputs():
    with pytest.raises(ValueError):
        tuning.TuningConfig(time_limit=0.0)
    with pytest.raises(ValueError):
        tuning.TuningConfig(scenario="nope")
    with pytest.raises(ValueError):
        tuning.TuningConfig(clearance_weight=-1.0)
    sc = scenarios.get_scenario("one_obstacle")(jax.random.PRNGKey(0), 1)
    with pytest.raises(ValueError, match="rho"):
        tuning.closed_loop_objective(0.0, 1.0, sc, tuning.tiny_config())
    with pytest.raises(ValueError, match="d0"):
        tuning.closed_loop_objective(0.1, -0.1, sc, tuning.tiny_config())


def test_objective_traces_with_closed_over_scenarios(setup):
    """Scenarios closed over as jit constants (concrete while tracing): validation runs, no tracer error."""
    cfg, sc, _ = setup
    # ρ traced, scenarios constant; and everything constant (the planner's validation meets a concrete batch)
    jax.jit(lambda r: tuning.closed_loop_objective(r, 1.0, sc, cfg)).lower(0.02)
    jax.jit(lambda: tuning.closed_loop_objective(0.02, 1.0, sc, cfg)).lower()
    bad = sc.replace(ego=sc.ego.at[0, :2].set(sc.obstacles.center[0, 0, :2]))  # ego inside the obstacle
    with pytest.raises(ValueError, match="collision"):
        jax.jit(lambda r: tuning.closed_loop_objective(r, 1.0, bad, cfg)).lower(0.02)
    with pytest.raises(ValueError, match="collision"):
        tuning.closed_loop_objective(0.02, 1.0, bad, cfg)


def test_heldout_one_compilation_and_same_objective(setup):
    """Held-out rollout: ρ, d0 traced (one compilation), its objective equals the tuning objective per run."""
    cfg, sc, vg = setup
    fn = tuning.make_heldout_function(cfg, HELDOUT_T)
    n0 = fn._cache_size()
    res = [tuning.heldout_evaluation(None, r, d, 2, cfg, time_limit=HELDOUT_T, scenarios=sc)
           for r, d in ((0.02, 1.0), (0.1, 0.6))]
    assert fn._cache_size() - n0 <= 1  # the second (ρ, d0) reused the first compilation
    for (r, d), h in zip(((0.02, 1.0), (0.1, 0.6)), res):
        (_, aux), _ = vg(tuning.unconstrain(r, d, cfg), sc)
        # the held-out runs are 2.4 s, the objective covers their first 1.2 s: same ticks, same planner key
        np.testing.assert_allclose(h["_stats"]["stats"].objective, np.asarray(aux["per_run"]["objective"]),
                                   rtol=1e-9)
        chex.assert_shape(h["_stats"]["stats"].objective, (2,))
        assert h["collisions"] == 0 and 0.0 <= h["occlusion_ratio"] <= 1.0
        assert h["frames"] == 2 * round(HELDOUT_T / cfg.sim_dt)  # no run reaches the target in 2.4 s
        lo, hi = h["objective_ci95"]
        assert lo <= h["objective"] <= hi
    ch = tuning.compare_heldout(res[0], res[1])
    np.testing.assert_allclose(ch["objective"]["difference"], res[1]["objective"] - res[0]["objective"], rtol=1e-9)
    np.testing.assert_allclose(ch["occlusion_ratio"]["difference"],
                               res[1]["occlusion_ratio"] - res[0]["occlusion_ratio"], atol=1e-12)


def test_tuning_from_poor_start_improves_heldout(setup):
    """Must show: from a poor start (ρ 15× the tiny planner's best, on the flat part of J where the planner
    ignores the view), Adam lowers the held-out objective and occlusion ratio with 0 collisions."""
    import dataclasses

    cfg, sc, vg = setup
    held = scenarios.get_scenario(cfg.scenario)(jax.random.PRNGKey(1), 2)  # disjoint from the training seed 0
    held = held.replace(ego=held.ego.at[:, 0].add(14.0))
    rho0, d00 = 0.03, 1.0
    before = tuning.heldout_evaluation(None, rho0, d00, 2, cfg, time_limit=HELDOUT_T, scenarios=held)
    run = dataclasses.replace(cfg, learning_rate=0.5, iterations=6, patience=6)
    res = tuning.tune(sc, rho0, d00, run, progress=False, value_and_grad=vg)
    assert len(res["history"]) == 6 and res["history"][0]["rho"] == pytest.approx(rho0, rel=1e-6)
    best = res["best"]
    assert best["loss"] < res["history"][0]["loss"] - 0.02  # training objective went down
    assert best["rho"] < rho0 / 2  # by lowering ρ (raising the weight of the view)
    after = tuning.heldout_evaluation(None, best["rho"], best["d0"], 2, cfg, time_limit=HELDOUT_T, scenarios=held)
    assert after["objective"] < before["objective"] - 0.02, (before["objective"], after["objective"])
    assert after["occlusion_ratio"] < before["occlusion_ratio"] - 0.1, (before["occlusion_ratio"],
                                                                         after["occlusion_ratio"])
    assert before["collisions"] == 0 and after["collisions"] == 0
    ch = tuning.compare_heldout(before, after)
    assert ch["objective"]["difference"] < 0 and ch["occlusion_ratio"]["difference"] < 0


def _tune_cli(monkeypatch):
    monkeypatch.setitem(cli.SUBCOMMANDS, "tune", ("croa_jax.tuning", "tune ρ and d0 by gradient descent"))


@pytest.mark.parametrize("argv", [["--rho", "0"], ["--rho", "-1"], ["--d0", "-0.5"], ["--rho", "nan"]])
def test_cli_bad_input_exits_2(monkeypatch, tmp_path, capsys, argv):
    _tune_cli(monkeypatch)
    code = cli.main(["tune", *argv, "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err
    assert "error" in err and ("rho" in err or "d0" in err)
    assert not (tmp_path / "o").exists()  # rejected before any computation
    parser = argparse.ArgumentParser()
    tuning.add_arguments(parser)
    with pytest.raises(ValueError):
        tuning.run(parser.parse_args([*argv, "--out", str(tmp_path / "o")]))


@pytest.mark.timeout(600)
def test_cli_writes_tuning_json(setup, monkeypatch, tmp_path, capsys):
    """End to end through the CLI (tiny preset, the fixture's compilation): schema of tuning.json + PNG."""
    _tune_cli(monkeypatch)
    out = tmp_path / "tune"
    code = cli.main(["tune", "--preset", "tiny", "--iterations", "1", "--batch", "2", "--heldout", "2",
                     "--heldout-time-limit", str(HELDOUT_T), "--seed", "3", "--rho", "0.05", "--d0", "0.8",
                     "--no-progress", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    rep = json.loads((out / "tuning.json").read_text())
    assert (out / "tuning.png").stat().st_size > 1000
    assert isinstance(rep["history"], list) and len(rep["history"]) == 1
    for e in rep["history"]:
        assert {"loss", "rho", "d0"} <= set(e)
        assert all(math.isfinite(e[k]) for k in ("loss", "rho", "d0"))
    np.testing.assert_allclose([rep["history"][0]["rho"], rep["history"][0]["d0"]], [0.05, 0.8], rtol=1e-5)
    for k in ("heldout_before", "heldout_after"):
        h = rep[k]
        assert {"objective", "occlusion_ratio", "collisions"} <= set(h)
        assert h["runs"] == 2
        assert 0.0 <= h["occlusion_ratio"] <= 1.0
        assert isinstance(h["collisions"], int)
        lo, hi = h["objective_ci95"]
        assert lo <= h["objective"] + 1e-12 and h["objective"] <= hi + 1e-12
    assert "objective" in rep["heldout_change"] and "occlusion_ratio" in rep["heldout_change"]


def test_collision_dual_gradient_option(x64_module):
    """collision.CollisionSettings(dual_gradient=True): same half-spaces, gradient through the duals matches FD."""
    from croa_jax import collision
    from croa_jax.types import Box, VehicleParams

    veh = VehicleParams()
    obs = Box(center=jnp.array([[25.0, 0.5, 0.95], [30.0, 4.0, 0.95]]), size=jnp.array([[5.1, 2.0, 1.9]] * 2),
              yaw=jnp.array([0.1, -0.2]))
    poses = jnp.array([[15.0, 0.3, 0.05], [18.0, 1.0, 0.2], [21.0, -1.5, -0.1]])
    on = collision.CollisionSettings(method="exact", dual_gradient=True)
    off = collision.CollisionSettings(method="exact")

    def f(p, st):
        a, c, _ = collision.collision_halfspaces(p, obs, veh, 1.0, st)
        return jnp.concatenate([a.ravel(), c.ravel()])

    f_on = jax.jit(lambda p: f(p, on))
    np.testing.assert_allclose(np.asarray(f_on(poses)), np.asarray(f(poses, off)), rtol=1e-12, atol=1e-12)
    J = np.asarray(jax.jit(jax.jacrev(lambda p: f(p, on)))(poses)).reshape(-1, poses.size)
    h = 1e-6
    steps = h * jnp.eye(poses.size, dtype=poses.dtype).reshape((poses.size,) + poses.shape)
    fd = np.asarray((jax.vmap(f_on)(poses[None] + steps) - jax.vmap(f_on)(poses[None] - steps)) / (2 * h)).T
    np.testing.assert_allclose(J, fd, atol=1e-6)
    J_off = np.asarray(jax.jit(jax.jacrev(lambda p: f(p, off)))(poses)).reshape(-1, poses.size)
    assert np.abs(J_off - fd).max() > 1e-3  # the default (constant duals) is not the derivative


SHARDED_SCRIPT = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
from croa_jax import scenarios, tuning
assert len(jax.devices()) == 2, jax.devices()
cfg = tuning.tiny_config()
sc = scenarios.get_scenario(cfg.scenario)(jax.random.PRNGKey(0), 2)
sc = sc.replace(ego=sc.ego.at[:, 0].add(14.0))
(loss, aux), g = tuning.make_value_and_grad(cfg)(tuning.unconstrain(0.04, 1.2, cfg), sc)
print("REPORT" + json.dumps({"devices": len(tuning.batch_devices(2, cfg)), "loss": float(loss),
                             "grads": {k: float(v) for k, v in g.items()},
                             "per_run": [float(v) for v in aux["per_run"]["objective"]]}))
"""


def test_batch_split_over_two_devices_gives_the_same_objective_and_gradient(setup):
    """TuningConfig.shard_batch: the batch split over 2 (fake CPU) devices, in a fresh process, equals the
    unsplit value, per-run objectives and gradient of the shared compiled function."""
    import os
    import subprocess
    import sys

    cfg, sc, vg = setup
    (loss, aux), g = vg(tuning.unconstrain(0.04, 1.2, cfg), sc)
    assert len(tuning.batch_devices(2, cfg)) == 1  # this process has one CPU device
    assert len(tuning.batch_devices(3, tuning.tiny_config(shard_batch=False))) == 1
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("REPORT")][-1][len("REPORT"):])
    assert rep["devices"] == 2
    np.testing.assert_allclose(rep["loss"], float(loss), rtol=1e-10)
    np.testing.assert_allclose(rep["per_run"], np.asarray(aux["per_run"]["objective"]), rtol=1e-10)
    for k in ("log_rho", "d0_raw"):
        np.testing.assert_allclose(rep["grads"][k], float(g[k]), rtol=1e-8, atol=1e-12)
    assert abs(float(g["log_rho"])) > 1e-6  # not vacuous: ρ acts here
