"""Tests of croa_jax.tuning: gradients of the closed-loop objective vs finite differences, no NaN, CLI.

One compiled ``value_and_grad`` (float64, :func:`croa_jax.tuning.tiny_config`,
B = 2 one-obstacle scenarios with the ego started 14 m further, so that the
obstacle, the collision constraints (d0) and the occlusion term (ρ) all act
within the 1.2 s rollout) is shared by every test through module-scoped
fixtures; the CLI test reuses the same compilation (same config and batch).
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

pytestmark = pytest.mark.timeout(900)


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
    # the public objective (its own jit) gives the same value
    J = jax.jit(tuning.closed_loop_objective, static_argnums=3)(0.02, 1.0, sc, cfg)
    chex.assert_shape(J, ())
    np.testing.assert_allclose(float(J), float(loss), rtol=1e-9)


POINTS = [(0.02, 1.0), (0.1, 0.6), (0.04, 1.2)]


_OBJ = jax.jit(tuning.closed_loop_objective, static_argnums=3)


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


@pytest.mark.timeout(900)
def test_cli_writes_tuning_json(setup, monkeypatch, tmp_path, capsys):
    """End to end through the CLI (tiny preset, the fixture's compilation): schema of tuning.json + PNG."""
    _tune_cli(monkeypatch)
    out = tmp_path / "tune"
    code = cli.main(["tune", "--preset", "tiny", "--iterations", "1", "--batch", "2", "--heldout", "2",
                     "--heldout-time-limit", "0.6", "--seed", "3", "--rho", "0.05", "--d0", "0.8",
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
    fd = np.stack([(np.asarray(f_on(poses.ravel().at[j].add(h).reshape(poses.shape)))
                    - np.asarray(f_on(poses.ravel().at[j].add(-h).reshape(poses.shape)))) / (2 * h)
                   for j in range(poses.size)], 1)
    np.testing.assert_allclose(J, fd, atol=1e-6)
    J_off = np.asarray(jax.jacrev(lambda p: f(p, off))(poses)).reshape(-1, poses.size)
    assert np.abs(J_off - fd).max() > 1e-3  # the default (constant duals) is not the derivative
