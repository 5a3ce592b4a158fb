"""croa_jax: a JAX-accelerated, differentiable CROA planner for motion-assisted detection.

Modules (one concept each): ``types`` (containers), ``geometry`` (box
polytopes and exact tests), ``kinematics`` (car-like model), ``scenarios``
(registry and the paper's multi-lane layout), ``sampling`` (Gaussian target
samples and occlusion indicators), ``ccp`` (convex-concave surrogates).
"""

from croa_jax import ccp
from croa_jax import geometry
from croa_jax import kinematics
from croa_jax import sampling
from croa_jax import scenarios
from croa_jax import types
from croa_jax.scenarios import get_scenario
from croa_jax.scenarios import list_scenarios
from croa_jax.scenarios import register_scenario
from croa_jax.types import Box
from croa_jax.types import Road
from croa_jax.types import Scenario
from croa_jax.types import VehicleParams
from croa_jax.types import make_box

__version__ = "0.1.0"

__all__ = [
    "Box",
    "Road",
    "Scenario",
    "VehicleParams",
    "ccp",
    "geometry",
    "get_scenario",
    "kinematics",
    "list_scenarios",
    "make_box",
    "register_scenario",
    "sampling",
    "scenarios",
    "types",
]
