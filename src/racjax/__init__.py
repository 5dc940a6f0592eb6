"""racjax: the robust arm configuration (RAC) measure of manipulators on flexible bases.

``import racjax`` applies :mod:`racjax._config` once: float64 by default (``RACJAX_X64=0`` opts
out), XLA's CPU Eigen thread pool off for this process only (a deadlock workaround; the
environment of subprocesses is left unchanged) and JAX's persistent compilation cache in
``~/.cache/racjax/jax`` (``RACJAX_JAX_CACHE=0`` opts out). See docs/configuration.md.
"""

from . import _config  # noqa: F401  (applies the settings once, on import)
from ._version import __version__
from .batch.grid import GridResult, measure_on_grid
from .design import OptimalMeasure, OptimalMeasureGrad, optimal_measure, optimal_measure_grad
from .ik.arm_angle import (
    arm_angle_ik,
    arm_angle_of,
    elbow_position,
    other_branch,
    shoulder_frame,
)
from .maps.lookup import LookupResult, LookupTable
from .maps.readers import map_summary, read_slice
from .maps.runner import map_workspace
from .maps.spec import GridSpec
from .maps.summaries import summarise_chunk
from .model.limits import JointLimits, human_like_limits, urdf_limits, within_limits
from .model.mjcf import load_mjcf
from .model.robot import Robot
from .model.structure import detect_arm
from .model.urdf import load_urdf, paper_config, paper_robot, parse_urdf
from .rac.measure import (
    measure_from_modes,
    measure_from_residue,
    passivity_index,
    positive_real_conditions,
    rac_measure,
    rank_one_measure,
)
from .rac.modal import (
    Modes,
    modal_analysis,
    modal_transfer_matrix,
    state_space_matrices,
    transfer_matrix,
)
from .rac.objectives import Objective
from .rbd.dynamics import (
    coriolis_centrifugal,
    gravity_torque,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)
from .rbd.kinematics import (
    forward_kinematics,
    joint_positions,
    tip_jacobian,
    tip_position,
)
from .redundancy.projected import RedundancyResult, resolve_redundancy
from .redundancy.resolver import ArmAngleResult, best_arm_angle

__all__ = [
    "ArmAngleResult",
    "ClosedLoopEigen",
    "GridResult",
    "GridSpec",
    "JointLimits",
    "LookupResult",
    "LookupTable",
    "Modes",
    "Objective",
    "OptimalMeasure",
    "OptimalMeasureGrad",
    "RedundancyResult",
    "Robot",
    "Simulation",
    "__version__",
    "arm_angle_ik",
    "arm_angle_of",
    "best_arm_angle",
    "closed_loop_eigenvalues",
    "coriolis_centrifugal",
    "detect_arm",
    "elbow_position",
    "forward_kinematics",
    "gravity_torque",
    "human_like_limits",
    "joint_positions",
    "kinetic_energy",
    "load_mjcf",
    "load_urdf",
    "map_summary",
    "map_workspace",
    "mass_matrix",
    "measure_from_modes",
    "measure_from_residue",
    "measure_on_grid",
    "modal_analysis",
    "modal_transfer_matrix",
    "optimal_measure",
    "optimal_measure_grad",
    "other_branch",
    "paper_config",
    "paper_robot",
    "parse_urdf",
    "passivity_index",
    "positive_real_conditions",
    "potential_energy",
    "rac_measure",
    "rank_one_measure",
    "read_slice",
    "release_state",
    "resolve_redundancy",
    "shoulder_frame",
    "simulate",
    "stability_margin",
    "state_space_matrices",
    "summarise_chunk",
    "tip_jacobian",
    "tip_position",
    "transfer_matrix",
    "urdf_limits",
    "within_limits",
]

# The closed-loop simulation imports diffrax: load it lazily (racjax.paper.reproduce is a module).
_LAZY = {
    "ClosedLoopEigen": "simulation",
    "Simulation": "simulation",
    "closed_loop_eigenvalues": "simulation",
    "release_state": "simulation",
    "simulate": "simulation",
    "stability_margin": "simulation",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module = importlib.import_module(f".{_LAZY[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'racjax' has no attribute {name!r}")
