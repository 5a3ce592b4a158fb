"""Tests for croa_jax.kinematics: Euler step, bounds, rollout, linearisation (SPEC §2)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from croa_jax import kinematics
from croa_jax.types import VehicleParams

VEH = VehicleParams()
DT = 0.3
H = 10


def _np_step(s, u, dt, L):
    """Independent NumPy forward-Euler step of the bicycle model."""
    x, y, th = s
    v, psi = u
    return np.array([x + dt * v * np.cos(th), y + dt * v * np.sin(th), th + dt * v * np.tan(psi) / L])


@pytest.fixture(scope="module")
def jitted():
    return {
        "step": jax.jit(jax.vmap(lambda s, u: kinematics.step(s, u, DT, VEH))),
        "rollout": jax.jit(jax.vmap(lambda s, u: kinematics.rollout(s, u, DT, VEH))),
        "linearize": jax.jit(lambda s, u: kinematics.linearize(s, u, DT, VEH)),
        "clip": jax.jit(lambda u: kinematics.clip_controls(u, VEH)),
        "rate": jax.jit(lambda u, up: kinematics.clip_control_rate(u, up, DT, VEH)),
    }


def _random_controls(rng, shape, spread=1.5):
    v = rng.uniform(VEH.v_min - spread * VEH.v_max, (1 + spread) * VEH.v_max, size=shape)
    psi = rng.uniform(-(1 + spread) * VEH.steer_max, (1 + spread) * VEH.steer_max, size=shape)
    return np.stack([v, psi], axis=-1)


def test_step_matches_numpy(jitted):
    rng = np.random.default_rng(0)
    s = rng.normal(size=(64, 3)) * np.array([10.0, 10.0, 2.0])
    u = np.stack([rng.uniform(0, 8, 64), rng.uniform(-0.5, 0.5, 64)], axis=-1)
    out = jitted["step"](jnp.asarray(s, jnp.float32), jnp.asarray(u, jnp.float32))
    chex.assert_shape(out, (64, 3))
    ref = np.stack([_np_step(si, ui, DT, VEH.wheelbase) for si, ui in zip(s, u)])
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-4)


def test_step_straight_and_turning():
    s = jnp.array([1.0, 2.0, 0.0])
    out = jax.jit(lambda s, u: kinematics.step(s, u, DT, VEH))(s, jnp.array([5.0, 0.0]))
    chex.assert_shape(out, (3,))
    np.testing.assert_allclose(np.asarray(out), [1.0 + 1.5, 2.0, 0.0], atol=1e-6)
    # positive steering turns left (θ increases)
    out = kinematics.step(s, jnp.array([5.0, 0.3]), DT, VEH)
    assert float(out[2]) > 0.0


def test_clip_controls_and_rate(jitted):
    rng = np.random.default_rng(1)
    u = jnp.asarray(_random_controls(rng, (500,)), jnp.float32)
    c = jitted["clip"](u)
    chex.assert_shape(c, (500, 2))
    c = np.asarray(c)
    assert np.all(c >= VEH.u_min - 1e-7) and np.all(c <= VEH.u_max + 1e-7)
    inside = np.all((np.asarray(u) >= VEH.u_min) & (np.asarray(u) <= VEH.u_max), axis=-1)
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(c[inside], np.asarray(u)[inside])
    np.testing.assert_allclose(c, np.clip(np.asarray(u), VEH.u_min, VEH.u_max))

    u_prev = jnp.asarray(np.clip(_random_controls(rng, (500,)), VEH.u_min, VEH.u_max), jnp.float32)
    r = jitted["rate"](u, u_prev)
    chex.assert_shape(r, (500, 2))
    r = np.asarray(r)
    rate = DT * np.array([VEH.accel_max, VEH.steer_rate_max])
    assert np.all(np.abs(r - np.asarray(u_prev)) <= rate + 1e-6)
    assert np.all(r >= VEH.u_min - 1e-7) and np.all(r <= VEH.u_max + 1e-7)
    # a request that is feasible for both limits is returned unchanged
    up = np.asarray(u_prev)
    small = up + 0.5 * rate[None] * np.sign(0.5 * (VEH.u_min + VEH.u_max)[None] - up)
    small = jnp.asarray(small, jnp.float32)
    np.testing.assert_allclose(np.asarray(jitted["rate"](small, u_prev)), np.asarray(small), atol=1e-6)


def test_rollout_matches_step_loop_and_bounds(jitted):
    rng = np.random.default_rng(2)
    B = 16
    s0 = rng.normal(size=(B, 3)) * np.array([5.0, 5.0, 1.0])
    u = _random_controls(rng, (B, H))
    traj = jitted["rollout"](jnp.asarray(s0, jnp.float32), jnp.asarray(u, jnp.float32))
    chex.assert_shape(traj, (B, H + 1, 3))
    traj = np.asarray(traj)
    np.testing.assert_allclose(traj[:, 0], s0, atol=1e-6)
    uc = np.clip(u, VEH.u_min, VEH.u_max)
    for b in range(B):
        s = s0[b]
        for h in range(H):
            s = _np_step(s, uc[b, h], DT, VEH.wheelbase)
            np.testing.assert_allclose(traj[b, h + 1], s, rtol=1e-4, atol=1e-3)
    # within bounds: per-step displacement ≤ v_max Δt, never backwards along the heading,
    # heading change ≤ v_max tan(ψ_max) Δt / L
    d = np.diff(traj, axis=1)
    step_len = np.linalg.norm(d[..., :2], axis=-1)
    assert np.all(step_len <= VEH.v_max * DT + 1e-4)
    along = d[..., 0] * np.cos(traj[:, :-1, 2]) + d[..., 1] * np.sin(traj[:, :-1, 2])
    assert np.all(along >= -1e-4)
    assert np.all(np.abs(d[..., 2]) <= VEH.v_max * np.tan(VEH.steer_max) * DT / VEH.wheelbase + 1e-5)


def test_linearize_matches_jacfwd(x64):
    rng = np.random.default_rng(3)
    states = jnp.asarray(rng.normal(size=(H, 3)) * np.array([10.0, 10.0, 2.0]))
    controls = jnp.asarray(np.stack([rng.uniform(0, 8, H), rng.uniform(-0.5, 0.5, H)], axis=-1))
    A, B, c = jax.jit(lambda s, u: kinematics.linearize(s, u, DT, VEH))(states, controls)
    chex.assert_shape(A, (H, 3, 3))
    chex.assert_shape(B, (H, 3, 2))
    chex.assert_shape(c, (H, 3))
    f = lambda s, u: kinematics.step(s, u, DT, VEH)
    A_ref = jax.vmap(jax.jacfwd(f, argnums=0))(states, controls)
    B_ref = jax.vmap(jax.jacfwd(f, argnums=1))(states, controls)
    f_ref = jax.vmap(f)(states, controls)
    np.testing.assert_allclose(np.asarray(A), np.asarray(A_ref), atol=1e-12)
    np.testing.assert_allclose(np.asarray(B), np.asarray(B_ref), atol=1e-12)
    # affine model is exact at the nominal point
    pred = jnp.einsum("hij,hj->hi", A, states) + jnp.einsum("hij,hj->hi", B, controls) + c
    np.testing.assert_allclose(np.asarray(pred), np.asarray(f_ref), atol=1e-10)
    # and first-order accurate: error of a perturbation shrinks like eps²
    ds = jnp.asarray(rng.normal(size=(H, 3)))
    du = jnp.asarray(rng.normal(size=(H, 2)))
    errs = []
    for eps in (1e-2, 1e-3):
        s2, u2 = states + eps * ds, controls + eps * du
        lin = jnp.einsum("hij,hj->hi", A, s2) + jnp.einsum("hij,hj->hi", B, u2) + c
        errs.append(float(jnp.max(jnp.abs(lin - jax.vmap(f)(s2, u2)))))
    assert errs[1] < errs[0] * 0.02


def test_linearize_float32_jit(jitted):
    states = jnp.zeros((H, 3)).at[:, 0].set(jnp.arange(H, dtype=jnp.float32))
    controls = jnp.tile(jnp.array([5.0, 0.1]), (H, 1))
    A, B, c = jitted["linearize"](states, controls)
    chex.assert_shape(A, (H, 3, 3))
    chex.assert_shape(B, (H, 3, 2))
    chex.assert_shape(c, (H, 3))
    assert A.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(A[:, 1, 2]), DT * 5.0, rtol=1e-6)


@pytest.mark.parametrize(
    "call",
    [
        lambda: kinematics.step(jnp.zeros(3), jnp.zeros(2), 0.0, VEH),
        lambda: kinematics.step(jnp.zeros(3), jnp.zeros(2), -0.1, VEH),
        lambda: kinematics.step(jnp.zeros(3), jnp.zeros(2), float("nan"), VEH),
        lambda: kinematics.step(jnp.zeros(2), jnp.zeros(2), DT, VEH),
        lambda: kinematics.step(jnp.zeros(3), jnp.zeros(3), DT, VEH),
        lambda: kinematics.rollout(jnp.zeros(3), jnp.zeros((H, 3)), DT, VEH),
        lambda: kinematics.rollout(jnp.zeros(3), jnp.zeros(2), DT, VEH),
        lambda: kinematics.rollout(jnp.zeros(3), jnp.zeros((H, 2)), 0.0, VEH),
        lambda: kinematics.linearize(jnp.zeros((H, 3)), jnp.zeros((H - 1, 2)), DT, VEH),
        lambda: kinematics.linearize(jnp.zeros((H, 2)), jnp.zeros((H, 2)), DT, VEH),
        lambda: kinematics.clip_controls(jnp.zeros((4, 3)), VEH),
        lambda: kinematics.clip_control_rate(jnp.zeros((4, 2)), jnp.zeros((3, 2)), DT, VEH),
        lambda: kinematics.clip_control_rate(jnp.zeros((4, 2)), jnp.zeros((4, 2)), 0.0, VEH),
    ],
)
def test_bad_input_raises(call):
    with pytest.raises(ValueError):
        call()


def test_rollout_differentiable():
    s0 = jnp.array([0.0, 0.0, 0.0])
    u = jnp.tile(jnp.array([4.0, 0.1]), (H, 1))
    g = jax.jit(jax.grad(lambda u: kinematics.rollout(s0, u, DT, VEH)[-1, 1]))(u)
    chex.assert_shape(g, (H, 2))
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).sum()) > 0
