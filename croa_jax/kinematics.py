"""Car-like (kinematic bicycle) model of the ego vehicle, SPEC §2.

Notation: the state is ``s = (x, y, θ)`` (the ego body centre and heading),
the control is ``u = (v, ψ)`` (speed in m/s, steering angle in rad), ``L`` is
the wheelbase and ``Δt`` the step. The continuous model (RDA Sec. III-B, as
cited by the CROA paper Sec. III-B) is

    x' = v cos θ,   y' = v sin θ,   θ' = v tan ψ / L,

integrated with forward Euler: ``s_{h+1} = f(s_h, u_h) = s_h + Δt ẋ(s_h, u_h)``.
A horizon has ``H`` steps; a rollout returns the ``H + 1`` states
``s_0 … s_H``. The MPC linearises ``f`` around a nominal trajectory
``(s̄_h, ū_h)``:

    s_{h+1} ≈ A_h s_h + B_h u_h + c_h,
    A_h = ∂f/∂s, B_h = ∂f/∂u, c_h = f(s̄_h, ū_h) − A_h s̄_h − B_h ū_h,

which is exact to first order at the nominal point.

Bounds: ``u_min ≤ u ≤ u_max`` (``VehicleParams.u_min``/``u_max``) and the
optional rate limits ``|v_h − v_{h−1}| ≤ accel_max Δt``,
``|ψ_h − ψ_{h−1}| ≤ steer_rate_max Δt``.

Every function is written for one trajectory; batch with ``jax.vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax.types import VehicleParams, Tracer


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, Tracer) for x in xs)


def _check_dt(dt) -> None:
    if _is_concrete(dt):
        dt_np = np.asarray(dt)
        if dt_np.shape != ():
            raise ValueError(f"dt must be a scalar, got shape {dt_np.shape}")
        if not np.isfinite(dt_np) or dt_np <= 0:
            raise ValueError(f"dt must be a finite positive number, got {dt_np}")


def _check_trailing(name: str, x, dim: int, ndim: int | None = None) -> None:
    shape = np.shape(x)
    if shape[-1:] != (dim,) or (ndim is not None and len(shape) != ndim):
        want = f"({'H, ' if ndim == 2 else ''}{dim})" if ndim is not None else f"(..., {dim})"
        raise ValueError(f"{name} must have shape {want}, got {shape}")


def state_derivative(state: jax.Array, control: jax.Array, vehicle: VehicleParams) -> jax.Array:
    """Continuous-time kinematics ``ṡ = (v cos θ, v sin θ, v tan ψ / L)``.

    Args:
        state: (3,) x, y, θ.
        control: (2,) v, ψ.
        vehicle: ego parameters (static).

    Returns:
        (3,) time derivative of the state.
    """
    v, psi = control[0], control[1]
    theta = state[2]
    return jnp.stack([v * jnp.cos(theta), v * jnp.sin(theta), v * jnp.tan(psi) / vehicle.wheelbase])


def step(state: jax.Array, control: jax.Array, dt, vehicle: VehicleParams) -> jax.Array:
    """One forward-Euler step ``s + Δt ṡ(s, u)`` (no clipping of ``u``).

    Args:
        state: (3,) x, y, θ.
        control: (2,) v, ψ.
        dt: () step length Δt in seconds (> 0).
        vehicle: ego parameters (static).

    Returns:
        (3,) the next state.

    Raises:
        ValueError: on wrong shapes or a non-positive ``dt`` (concrete inputs).
    """
    _check_trailing("state", state, 3, 1)
    _check_trailing("control", control, 2, 1)
    _check_dt(dt)
    return state + dt * state_derivative(state, control, vehicle)


def clip_controls(u: jax.Array, vehicle: VehicleParams) -> jax.Array:
    """Clip controls to the box ``[u_min, u_max]``.

    Args:
        u: (..., 2) controls v, ψ.
        vehicle: ego parameters (static).

    Returns:
        (..., 2) clipped controls.
    """
    _check_trailing("u", u, 2)
    u = jnp.asarray(u)
    lo = jnp.broadcast_to(jnp.asarray(vehicle.u_min, dtype=u.dtype), u.shape)
    hi = jnp.broadcast_to(jnp.asarray(vehicle.u_max, dtype=u.dtype), u.shape)
    return jnp.clip(u, lo, hi)


def clip_control_rate(u: jax.Array, u_prev: jax.Array, dt, vehicle: VehicleParams) -> jax.Array:
    """Limit the change from ``u_prev`` to ``u`` and then clip to the bounds.

    The speed may change by at most ``accel_max Δt`` and the steering angle by
    at most ``steer_rate_max Δt``; the result is then clipped to
    ``[u_min, u_max]``. If ``u_prev`` is itself within the bounds, the result
    satisfies both the rate and the box limits.

    Args:
        u: (..., 2) requested controls.
        u_prev: (..., 2) previous controls (same shape as ``u``).
        dt: () step length (> 0).
        vehicle: ego parameters (static).

    Returns:
        (..., 2) feasible controls.
    """
    _check_trailing("u", u, 2)
    _check_trailing("u_prev", u_prev, 2)
    if np.shape(u) != np.shape(u_prev):
        raise ValueError(f"u and u_prev shapes differ: {np.shape(u)} vs {np.shape(u_prev)}")
    _check_dt(dt)
    u = jnp.asarray(u)
    u_prev = jnp.asarray(u_prev, dtype=u.dtype)
    rate = jnp.broadcast_to(dt * jnp.asarray([vehicle.accel_max, vehicle.steer_rate_max], dtype=u.dtype), u.shape)
    u = jnp.clip(u, u_prev - rate, u_prev + rate)
    return clip_controls(u, vehicle)


def rollout(state0: jax.Array, controls: jax.Array, dt, vehicle: VehicleParams) -> jax.Array:
    """Roll the model forward over a control sequence with ``lax.scan``.

    Controls are first clipped to ``[u_min, u_max]``.

    Args:
        state0: (3,) initial state s_0.
        controls: (H, 2) control sequence u_0 … u_{H−1}.
        dt: () step length (> 0).
        vehicle: ego parameters (static).

    Returns:
        (H + 1, 3) states s_0 … s_H (``state0`` first).
    """
    _check_trailing("state0", state0, 3, 1)
    _check_trailing("controls", controls, 2, 2)
    _check_dt(dt)
    state0 = jnp.asarray(state0)
    controls = clip_controls(jnp.asarray(controls, dtype=state0.dtype), vehicle)

    def body(s, u):
        s_next = s + dt * state_derivative(s, u, vehicle)
        return s_next, s_next

    _, states = jax.lax.scan(body, state0, controls)
    return jnp.concatenate([state0[None], states], axis=0)


def linearize(states: jax.Array, controls: jax.Array, dt, vehicle: VehicleParams):
    """Affine model of the Euler step around a nominal trajectory.

    ``s_{h+1} ≈ A_h s_h + B_h u_h + c_h`` with ``A_h = ∂f/∂s``,
    ``B_h = ∂f/∂u`` evaluated at ``(s̄_h, ū_h)`` and
    ``c_h = f(s̄_h, ū_h) − A_h s̄_h − B_h ū_h`` (closed form, equal to
    ``jax.jacfwd`` of :func:`step`).

    Args:
        states: (H, 3) nominal states s̄_0 … s̄_{H−1}.
        controls: (H, 2) nominal controls ū_0 … ū_{H−1}.
        dt: () step length (> 0).
        vehicle: ego parameters (static).

    Returns:
        A: (H, 3, 3), B: (H, 3, 2), c: (H, 3).
    """
    _check_trailing("states", states, 3, 2)
    _check_trailing("controls", controls, 2, 2)
    if np.shape(states)[0] != np.shape(controls)[0]:
        raise ValueError(
            f"states and controls need the same horizon H, got {np.shape(states)} and {np.shape(controls)}"
        )
    _check_dt(dt)
    states = jnp.asarray(states)
    controls = jnp.asarray(controls, dtype=states.dtype)

    def one(s, u):
        theta = s[2]
        v, psi = u[0], u[1]
        c, sn = jnp.cos(theta), jnp.sin(theta)
        tan_psi = jnp.tan(psi)
        L = vehicle.wheelbase
        zero = jnp.zeros_like(theta)
        one_ = jnp.ones_like(theta)
        A = jnp.stack(
            [
                jnp.stack([one_, zero, -dt * v * sn]),
                jnp.stack([zero, one_, dt * v * c]),
                jnp.stack([zero, zero, one_]),
            ]
        )
        B = jnp.stack(
            [
                jnp.stack([dt * c, zero]),
                jnp.stack([dt * sn, zero]),
                jnp.stack([dt * tan_psi / L, dt * v / (L * jnp.cos(psi) ** 2)]),
            ]
        )
        f = s + dt * state_derivative(s, u, vehicle)
        cvec = f - A @ s - B @ u
        return A, B, cvec

    return jax.vmap(one)(states, controls)
