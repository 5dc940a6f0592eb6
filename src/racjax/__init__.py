"""racjax: the robust arm configuration (RAC) measure of manipulators on flexible bases.

float64 by default: importing racjax enables ``jax_enable_x64`` so that every public entry
point computes in double precision unless given float32 inputs (``robot.astype(jnp.float32)``).
"""

import os

# XLA's multi-threaded Eigen intra-op pool can deadlock on CPU (a vmapped program then waits
# forever at 0 % CPU; seen here with jaxlib 0.10.2 on 2 cores, and reported upstream). racjax
# turns it off unless the user's XLA_FLAGS already decide; it must happen before JAX starts
# its backend. See README "Troubleshooting".
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_cpu_multi_thread_eigen=false").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from .arm_angle import (  # noqa: E402
    arm_angle_ik,
    arm_angle_of,
    detect_arm,
    elbow_position,
    other_branch,
    shoulder_frame,
)
from .dynamics import (  # noqa: E402
    coriolis_centrifugal,
    gravity_torque,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)
from .grid import GridResult, measure_on_grid  # noqa: E402
from .kinematics import (  # noqa: E402
    forward_kinematics,
    joint_positions,
    tip_jacobian,
    tip_position,
)
from .mapping import GridSpec, map_summary, map_workspace, read_slice, summarise_chunk  # noqa: E402
from .measure import (  # noqa: E402
    passivity_index,
    positive_real_conditions,
    rac_measure,
    rank_one_measure,
    measure_from_modes,
    measure_from_residue,
)
from .modal import Modes, modal_analysis, modal_transfer_matrix, state_space_matrices, transfer_matrix  # noqa: E402
from .model import Robot  # noqa: E402
from .urdf import load_urdf, paper_config, paper_robot, parse_urdf  # noqa: E402
from .limits import JointLimits, human_like_limits, urdf_limits, within_limits  # noqa: E402
from .objectives import Objective  # noqa: E402
from .resolver import ArmAngleResult, best_arm_angle  # noqa: E402
from .projected import RedundancyResult, resolve_redundancy  # noqa: E402
from .lookup import LookupResult, LookupTable  # noqa: E402
from .design import OptimalMeasure, OptimalMeasureGrad, optimal_measure, optimal_measure_grad  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "GridResult", "Modes", "Robot", "measure_on_grid", "arm_angle_ik", "arm_angle_of", "coriolis_centrifugal", "detect_arm",
    "elbow_position", "forward_kinematics", "gravity_torque", "joint_positions",
    "kinetic_energy", "load_urdf", "mass_matrix", "measure_from_modes", "measure_from_residue",
    "modal_analysis", "modal_transfer_matrix", "other_branch", "paper_config", "paper_robot",
    "parse_urdf", "passivity_index", "positive_real_conditions", "potential_energy",
    "rac_measure", "rank_one_measure", "shoulder_frame", "state_space_matrices", "tip_jacobian",
    "tip_position", "transfer_matrix", "__version__",
    "GridSpec", "map_summary", "map_workspace", "read_slice", "summarise_chunk",
    "ClosedLoopEigen", "Simulation", "closed_loop_eigenvalues", "release_state", "simulate",
    "stability_margin",
    "ArmAngleResult", "JointLimits", "Objective", "best_arm_angle", "human_like_limits",
    "urdf_limits", "within_limits", "RedundancyResult", "resolve_redundancy",
    "LookupResult", "LookupTable", "OptimalMeasure", "OptimalMeasureGrad", "optimal_measure",
    "optimal_measure_grad",
]

# The closed-loop simulation imports diffrax: load it lazily (racjax.reproduce is a module).
_LAZY = {"ClosedLoopEigen": "simulation", "Simulation": "simulation",
         "closed_loop_eigenvalues": "simulation", "release_state": "simulation",
         "simulate": "simulation", "stability_margin": "simulation"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module = importlib.import_module(f".{_LAZY[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'racjax' has no attribute {name!r}")
