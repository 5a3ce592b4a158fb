"""croa_jax: a JAX-accelerated, differentiable CROA planner for motion-assisted detection.

Modules, one concept each:

* ``types`` — containers (Box, Scenario, Road, VehicleParams);
* ``geometry`` — box polytopes and exact membership / segment tests;
* ``kinematics`` — the car-like model, rollouts and linearisation;
* ``scenarios`` — the scenario registry and the paper's multi-lane layout;
* ``sampling`` — Gaussian target samples and occlusion indicators (eqs. 4–6);
* ``ccp`` — the convex-concave surrogates of the occlusion constraint (eqs. 7–9);
* ``admm_qp`` — the package's own OSQP-style ADMM QP solver, differentiable;
* ``collision`` — box-box distances and the dual collision half-spaces (eqs. 10–12);
* ``mpc`` / ``planner`` — the CROA MPC and the PF, RDA and OMPC baselines;
* ``rollout`` — the closed loop over a batch of scenarios;
* ``lidar_mjx`` — MuJoCo-MJX box scenes and the vectorised lidar;
* ``second`` / ``metrics`` / ``train_detector`` — the SECOND-style detector, AP_R40, training;
* ``perception`` / ``evaluation`` — detector-in-the-loop evaluation (Table 1, Fig. 5);
* ``sharding`` — splitting a batch (runs, scenarios, QPs) over devices;
* ``tuning`` — gradient-based tuning of ρ and d0 through the closed loop.
"""

from croa_jax import admm_qp
from croa_jax import ccp
from croa_jax import collision
from croa_jax import evaluation
from croa_jax import geometry
from croa_jax import kinematics
from croa_jax import lidar_mjx
from croa_jax import metrics
from croa_jax import mpc
from croa_jax import perception
from croa_jax import planner
from croa_jax import rollout
from croa_jax import sampling
from croa_jax import scenarios
from croa_jax import sharding
from croa_jax import second
from croa_jax import tuning
from croa_jax import types
from croa_jax.admm_qp import ADMMSettings
from croa_jax.admm_qp import QPSolution
from croa_jax.admm_qp import SparsityPattern
from croa_jax.admm_qp import solve_qp
from croa_jax.collision import box_distance
from croa_jax.collision import collision_halfspace
from croa_jax.lidar_mjx import LidarConfig
from croa_jax.lidar_mjx import build_scene
from croa_jax.lidar_mjx import scan
from croa_jax.lidar_mjx import target_point_count
from croa_jax.metrics import ap_r40
from croa_jax.planner import Observation
from croa_jax.planner import PlannerConfig
from croa_jax.planner import get_planner
from croa_jax.planner import list_planners
from croa_jax.rollout import simulate
from croa_jax.sampling import occlusion_probability
from croa_jax.sampling import sample_target
from croa_jax.scenarios import get_scenario
from croa_jax.scenarios import list_scenarios
from croa_jax.scenarios import register_scenario
from croa_jax.second import detect
from croa_jax.second import load_pretrained
from croa_jax.tuning import closed_loop_objective
from croa_jax.types import Box
from croa_jax.types import Road
from croa_jax.types import Scenario
from croa_jax.types import VehicleParams
from croa_jax.types import make_box

__version__ = "0.1.0"

__all__ = [
    "ADMMSettings",
    "Box",
    "LidarConfig",
    "Observation",
    "PlannerConfig",
    "QPSolution",
    "Road",
    "Scenario",
    "SparsityPattern",
    "VehicleParams",
    "admm_qp",
    "ap_r40",
    "box_distance",
    "build_scene",
    "ccp",
    "closed_loop_objective",
    "collision",
    "collision_halfspace",
    "detect",
    "evaluation",
    "geometry",
    "get_planner",
    "get_scenario",
    "kinematics",
    "lidar_mjx",
    "list_planners",
    "list_scenarios",
    "load_pretrained",
    "make_box",
    "metrics",
    "mpc",
    "occlusion_probability",
    "perception",
    "planner",
    "register_scenario",
    "rollout",
    "sample_target",
    "sampling",
    "scan",
    "scenarios",
    "second",
    "sharding",
    "simulate",
    "solve_qp",
    "target_point_count",
    "tuning",
    "types",
]
