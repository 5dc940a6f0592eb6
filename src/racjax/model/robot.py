"""The robot model: one immutable pytree for a serial chain of revolute and prismatic joints.

Numeric parameters are pytree leaves, so ``jax.grad`` can differentiate any result with respect
to masses, centres of mass, inertias, link offsets, stiffness and damping. Names and topology
(which joints are passive, the tip frame, the URDF text) are static metadata.

Conventions
-----------
* ``q`` (N,) is in chain order, root to tip; ``robot.passive_index`` / ``robot.active_index``
  select the passive (visco-elastic, unactuated) and active (motorised) joints.
* Joint ``i`` frame: ``parent_T_i = Trans(origin_xyz[i]) Rot(origin_rot[i]) Rot(axis[i], q[i])``
  for a revolute joint, ``... Rot(origin_rot[i]) Trans(axis[i] q[i])`` for a prismatic one
  (``joint_types``), where *parent* is the frame of joint ``i - 1`` (or the world for
  ``i = 0``). Fixed and locked URDF joints are folded into these origins and their links'
  inertia into the moving link they hang on (:mod:`racjax.model.reduce`).
* Link ``i`` is the rigid body moved by joint ``i``; its centre of mass ``link_com[i]`` (m) and
  its inertia about that centre ``link_inertia[i]`` (kg m^2) are expressed in joint frame ``i``.
* SI units throughout: m, kg, rad, N m / rad, N m s / rad; a prismatic joint's q is in m and
  its stiffness / damping in N/m and N s/m.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike


@dataclass(frozen=True)
class Robot:
    """A serial chain of ``N`` joints, ``m`` of them passive visco-elastic (eq. 2).

    Attributes (leaves; shapes with N joints, m passive joints):
        origin_xyz: (N, 3) translation of joint frame i in its parent frame, m.
        origin_rot: (N, 3, 3) rotation of joint frame i in its parent frame (before the joint).
        axis: (N, 3) unit joint axis in joint frame i.
        link_mass: (N,) mass of the body moved by joint i, kg.
        link_com: (N, 3) its centre of mass in joint frame i, m.
        link_inertia: (N, 3, 3) its inertia about the centre of mass, joint-frame axes, kg m^2.
        tip_xyz: (3,) tip point in the frame of the last joint, m.
        tip_rot: (3, 3) tip frame orientation in the frame of the last joint.
        stiffness: (m,) k_p of the passive joints, N m / rad (N / m if prismatic).
        damping: (m,) k_v of the passive joints, N m s / rad (N s / m if prismatic).
        equilibrium: (m,) rest values theta-bar of the passive joints, rad (m if prismatic).
        gravity: (3,) gravitational acceleration in the world frame, m / s^2.
        lower, upper: (N,) joint limits from URDF ``<limit>``, rad or m (+-inf when unlimited).

    Static metadata:
        joint_names: (N,) names in chain order.
        link_names: (N,) name of the URDF link moved by each joint.
        passive_index: indices into q of the passive joints (m >= 1), chain order.
        tip_name: name of the tip frame.
        urdf: the URDF text the model was built from ("" when built by hand).
        name: robot name.
        arm_joints: (shoulder 1, shoulder 2, shoulder 3, elbow) indices into q when the chain
            has a spherical shoulder and an elbow (arm-angle IK available), else ().
        joint_types: (N,) URDF type of each joint ("revolute", "continuous", "prismatic");
            () means all revolute (a chain built by hand).
        base_name: the URDF link the chain starts from when it is not the root, else "".
        locked_joints: ((joint, value), ...) every joint of the URDF locked off the chain, at
            its value (rad or m), file order; () for a plain chain.
        elbow_joint: the joint whose frame origin is the elbow point of the general arm-angle
            IK (:mod:`racjax.ik.general`); "" means the last active joint.
    """

    origin_xyz: jax.Array
    origin_rot: jax.Array
    axis: jax.Array
    link_mass: jax.Array
    link_com: jax.Array
    link_inertia: jax.Array
    tip_xyz: jax.Array
    tip_rot: jax.Array
    stiffness: jax.Array
    damping: jax.Array
    equilibrium: jax.Array
    gravity: jax.Array
    lower: jax.Array
    upper: jax.Array
    joint_names: tuple[str, ...] = ()
    link_names: tuple[str, ...] = ()
    passive_index: tuple[int, ...] = ()
    tip_name: str = "tip"
    urdf: str = ""
    name: str = "robot"
    arm_joints: tuple[int, ...] = ()
    joint_types: tuple[str, ...] = ()
    base_name: str = ""
    locked_joints: tuple[tuple[str, float], ...] = ()
    elbow_joint: str = ""

    # -- static structure -------------------------------------------------------------------
    @property
    def num_joints(self) -> int:
        """N, the number of joints (passive + active)."""
        return len(self.joint_names)

    @property
    def num_passive(self) -> int:
        """m, the number of passive visco-elastic joints (= number of vibration modes)."""
        return len(self.passive_index)

    @property
    def active_index(self) -> tuple[int, ...]:
        """Indices into q of the active joints, chain order."""
        passive = set(self.passive_index)
        return tuple(i for i in range(self.num_joints) if i not in passive)

    @property
    def prismatic(self) -> tuple[bool, ...]:
        """(N,) True for the prismatic joints (static)."""
        if not self.joint_types:
            return (False,) * self.num_joints
        return tuple(t == "prismatic" for t in self.joint_types)

    @property
    def passive_names(self) -> tuple[str, ...]:
        return tuple(self.joint_names[i] for i in self.passive_index)

    @property
    def active_names(self) -> tuple[str, ...]:
        return tuple(self.joint_names[i] for i in self.active_index)

    @property
    def dtype(self):
        return self.origin_xyz.dtype

    def rest_configuration(self) -> jax.Array:
        """(N,) zero active angles with the passive joints at their equilibrium."""
        q = jnp.zeros(self.num_joints, self.dtype)
        return q.at[jnp.asarray(self.passive_index)].set(self.equilibrium)

    def astype(self, dtype: DTypeLike) -> Robot:
        """The same robot with every numeric leaf cast to ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    def replace(self, **changes: Any) -> Robot:
        """A copy with some fields replaced.

        Numeric leaves given as lists, floats or NumPy arrays become JAX arrays of the replaced
        leaf's dtype; JAX arrays (and tracers, inside jit/grad/vmap) are kept as they are.
        """
        unknown = [k for k in changes if k not in _DATA_FIELDS + _META_FIELDS]
        if unknown:
            raise ValueError(f"Robot has no field(s) {unknown}")
        for name in _DATA_FIELDS:
            if name in changes and not isinstance(changes[name], jax.Array):
                old = getattr(self, name)
                dtype = getattr(old, "dtype", None)
                changes[name] = jnp.asarray(changes[name], dtype=dtype)
        return dataclasses.replace(self, **changes)

    def passive_parameters(self) -> dict[str, dict[str, float]]:
        """``{joint name: {"stiffness", "damping", "equilibrium"}}`` as plain floats."""
        return {
            name: {
                "stiffness": float(self.stiffness[k]),
                "damping": float(self.damping[k]),
                "equilibrium": float(self.equilibrium[k]),
            }
            for k, name in enumerate(self.passive_names)
        }

    def reduction(self) -> dict:
        """``{"base": link, "locked": {joint: value}}`` of a robot reduced from a URDF tree
        (what, with the URDF text, tip and passive joints, rebuilds it through
        ``parse_urdf(..., locked=, base=)``); ``{}`` for a plain chain."""
        if not self.locked_joints and not self.base_name:
            return {}
        return {"base": self.base_name, "locked": dict(self.locked_joints)}

    def numpy(self) -> dict[str, np.ndarray]:
        """The numeric leaves as NumPy arrays (for oracles and file metadata)."""
        return {
            f.name: np.asarray(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name in _DATA_FIELDS
        }


_DATA_FIELDS = (
    "origin_xyz",
    "origin_rot",
    "axis",
    "link_mass",
    "link_com",
    "link_inertia",
    "tip_xyz",
    "tip_rot",
    "stiffness",
    "damping",
    "equilibrium",
    "gravity",
    "lower",
    "upper",
)
_META_FIELDS = (
    "joint_names",
    "link_names",
    "passive_index",
    "tip_name",
    "urdf",
    "name",
    "arm_joints",
    "joint_types",
    "base_name",
    "locked_joints",
    "elbow_joint",
)

jax.tree_util.register_dataclass(
    Robot, data_fields=list(_DATA_FIELDS), meta_fields=list(_META_FIELDS)
)
