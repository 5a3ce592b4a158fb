"""croa_jax: a JAX-accelerated, differentiable CROA planner for motion-assisted detection."""

from croa_jax import geometry
from croa_jax import types
from croa_jax.types import Box, Road, Scenario, VehicleParams, make_box

__version__ = "0.1.0"

__all__ = [
    "Box",
    "Road",
    "Scenario",
    "VehicleParams",
    "geometry",
    "make_box",
    "types",
]
