"""The evaluation route of a robot, decided once: :func:`route_of` -> :class:`Route`.

Which arm-angle IK a robot has, and so which kernel evaluates the RAC measure at (tip, arm
angle) pairs, follows from its structure alone (names, joint types and the model's numbers at
the home pose). :func:`route_of` reads every structure check once
(:func:`racjax.model.structure.find_arm_structure` through ``robot.arm_joints``,
:func:`racjax.batch.fast_kernel.fast_path_reason`,
:func:`racjax.model.structure.find_general_arm`,
:func:`racjax.ik.free_joint.find_decomposition`) and returns one immutable :class:`Route`: the
arm kind (:class:`ArmKind`), what each route needs (the shoulder-elbow joints, the general
arm's joints, the free-joint decomposition) and, for each alternative that does not apply,
the sentence saying why (the reasons ``racjax robot`` prints). Every caller (grid, resolver,
maps, lookup table, design gradients, simulation, CLI, paper reproduction) reads the Route;
the user-facing ``method=`` options are validated and mapped to a :class:`Kernel` in one
place, :meth:`Route.kernel`.

Arm kinds (the automatic choice, ``method="auto"``):

* analytic arm, a spherical shoulder and an elbow (``robot.arm_joints``; the closed-form
  arm-angle IK of :mod:`racjax.ik.arm_angle`): the fused kernel of
  :mod:`racjax.batch.fast_kernel` where its assumptions hold (:attr:`ArmKind.ANALYTIC_FAST`),
  else the generic ``vmap`` of IK + modal analysis (:attr:`ArmKind.ANALYTIC`);
* general four-joint arm (:mod:`racjax.ik.general`; also an analytic arm whose declared
  ``robot.elbow_joint`` is not its elbow, whose arm angle is then the general one): with the
  closed-form free-joint decomposition of :mod:`racjax.ik.free_joint`
  (:attr:`ArmKind.FREE_JOINT`) or without (:attr:`ArmKind.MULTISTART`);
* none (:attr:`ArmKind.NONE`): no arm-angle IK (:attr:`Route.problem` says why; the
  projected-gradient resolver, :func:`racjax.resolve_redundancy`, serves any redundant chain).

Kernels: on general arms the search for the best arm angle (:func:`racjax.best_arm_angle`)
takes the free-joint route where the decomposition exists, while the measure at given arm
angles (:func:`racjax.measure_on_grid`, maps) keeps the multi-start route unless
``method="free-joint"`` (docs/general-arms.md).
"""

from __future__ import annotations

import enum
import weakref
from dataclasses import dataclass

from ..ik.free_joint import Decomposition, describe_decomposition, find_decomposition
from ..model.robot import Robot
from ..model.structure import Found, GeneralArm, find_arm_structure, find_general_arm
from .fast_kernel import fast_path_reason

#: the ``method=`` options of :func:`racjax.measure_on_grid` and :func:`racjax.best_arm_angle`
#: (:meth:`Route.kernel`): ``"auto"`` (the robot's route), ``"fast"`` and ``"generic"`` (the
#: analytic arm's fused and generic kernels), ``"general"`` (the general arm's route: on a
#: search the free-joint route where it applies, else the multi-start one),
#: ``"free-joint"`` and ``"general-multistart"`` (the general arm's two routes explicitly)
METHODS = ("auto", "fast", "generic", "general", "free-joint", "general-multistart")


class ArmKind(enum.Enum):
    """The arm kind of a robot (its automatic route); the value is a label for messages."""

    ANALYTIC_FAST = "analytic arm (spherical shoulder), fused kernel"
    ANALYTIC = "analytic arm (spherical shoulder), generic kernel"
    FREE_JOINT = "general four-joint arm, closed-form free-joint IK"
    MULTISTART = "general four-joint arm, multi-start numerical IK"
    NONE = "no arm-angle IK"

    @property
    def analytic(self) -> bool:
        """The closed-form arm-angle IK of :mod:`racjax.ik.arm_angle` (``robot.arm_joints``)."""
        return self in (ArmKind.ANALYTIC_FAST, ArmKind.ANALYTIC)

    @property
    def general(self) -> bool:
        """The general arm-angle IK of :mod:`racjax.ik.general` (four active joints)."""
        return self in (ArmKind.FREE_JOINT, ArmKind.MULTISTART)

    @property
    def family(self) -> str:
        """``"analytic"``, ``"general"`` or ``"none"`` (the label simulation files store)."""
        return "analytic" if self.analytic else "general" if self.general else "none"


class Kernel(enum.Enum):
    """How the measure at (tip, arm angle) pairs is computed; the value is the route's name in
    messages and run-time estimates. Hashable: jitted functions take it as a static argument."""

    #: :mod:`racjax.batch.fast_kernel`: fused structure-of-arrays kernel, analytic arms
    FAST = "fast"
    #: :func:`racjax.arm_angle_ik` + :func:`racjax.modal_analysis`, vmapped, analytic arms
    GENERIC = "generic"
    #: :mod:`racjax.batch.general`: multi-start numerical IK branch tables, general arms
    MULTISTART = "general"
    #: :mod:`racjax.batch.free_joint`: closed-form free-joint IK, general arms
    FREE_JOINT = "free-joint"

    @property
    def general(self) -> bool:
        """A general arm's kernel (the arm angle about ``robot.elbow_joint``)."""
        return self in (Kernel.MULTISTART, Kernel.FREE_JOINT)

    @property
    def description(self) -> str:
        """The name with what it computes, for messages (``racjax robot``)."""
        return {
            Kernel.FAST: "fast (fused kernel)",
            Kernel.GENERIC: "generic (arm-angle IK + modal analysis)",
            Kernel.MULTISTART: "general (multi-start numerical IK)",
            Kernel.FREE_JOINT: "free-joint (closed-form free-joint IK)",
        }[self]


@dataclass(frozen=True)
class Route:
    """What a robot's arm-angle evaluation needs, decided once by :func:`route_of`.

    robot_name, joint_names: the robot's, for messages.
    kind: the :class:`ArmKind` (the automatic route).
    arm_joints: (shoulder 1, 2, 3, elbow) joint indices of the analytic arm-angle IK
        (``robot.arm_joints``), or None.
    general_arm: the general arm-angle IK's joints (:class:`racjax.model.structure.GeneralArm`:
        four active joints, elbow), or None.
    decomposition: the closed-form free-joint decomposition
        (:class:`racjax.ik.free_joint.Decomposition`), or None.
    analytic_reason: why the automatic route is not the analytic one ("" when it is): the
        spherical shoulder's structure check, "arm_joints not set", or a declared elbow
        joint that is not the analytic arm's elbow.
    fast_reason: why the fused kernel does not apply ("" when it does).
    general_reason: why the chain is no general four-joint arm ("" when it is).
    free_joint_reason: why it has no free-joint decomposition ("" when it has one).
    """

    robot_name: str
    joint_names: tuple[str, ...]
    kind: ArmKind
    arm_joints: tuple[int, int, int, int] | None
    general_arm: GeneralArm | None
    decomposition: Decomposition | None
    analytic_reason: str = ""
    fast_reason: str = ""
    general_reason: str = ""
    free_joint_reason: str = ""

    @property
    def analytic_kernel(self) -> Kernel | None:
        """The analytic arm's kernel, whatever ``kind`` is: FAST where the fused kernel
        applies, else GENERIC; None without ``arm_joints``."""
        if self.arm_joints is None:
            return None
        return Kernel.GENERIC if self.fast_reason else Kernel.FAST

    @property
    def problem(self) -> str | None:
        """Why the robot has no arm-angle IK (e.g. "robot 'x' has no arm-angle IK (the chain
        has 7 active joints; ...)"), or None when it has one."""
        if self.kind is not ArmKind.NONE:
            return None
        why = f"{self.analytic_reason}; no general four-joint arm either: {self.general_reason}"
        return f"robot {self.robot_name!r} has no arm-angle IK ({why})"

    def general_joints(self) -> GeneralArm:
        """:attr:`general_arm`, or ValueError saying why the robot has none."""
        found: Found[GeneralArm] = Found(self.general_arm, self.general_reason)
        return found.get(f"robot {self.robot_name!r} has no arm-angle IK")

    def free_joint_ik(self) -> str:
        """One line for ``racjax robot``: which IK the general route takes and why."""
        found: Found[Decomposition] = Found(self.decomposition, self.free_joint_reason)
        return describe_decomposition(found, self.joint_names)

    def kernel(self, method: str = "auto", *, search: bool = False) -> Kernel:
        """The :class:`Kernel` for the user-facing option ``method`` (:data:`METHODS`).

        ``search``: for the search of the best arm angle (:func:`racjax.best_arm_angle`), where
        a general arm's ``"auto"`` and ``"general"`` take the free-joint route if the arm has
        the decomposition; the measure at given arm angles (False) keeps the multi-start route
        unless ``"free-joint"`` is asked for.

        Raises:
            ValueError: an unknown method, or one that does not apply to the robot (saying
                why).
        """
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        name = self.robot_name
        if method == "auto":
            if self.kind.analytic and self.analytic_kernel is not None:
                return self.analytic_kernel
            if self.kind is ArmKind.NONE:
                raise ValueError(
                    f"{self.problem}. Use racjax.resolve_redundancy for general redundant chains."
                )
            method = "general"
        if method in ("fast", "generic"):
            if self.arm_joints is None:
                raise ValueError(
                    f"robot {name!r} has no spherical shoulder and elbow (robot.arm_joints is "
                    f"not set): method={method!r} needs them; use 'auto' or 'general'"
                )
            if method == "fast" and self.fast_reason:
                raise ValueError(
                    f"method='fast' does not apply to robot {name!r}: {self.fast_reason}"
                )
            return Kernel.FAST if method == "fast" else Kernel.GENERIC
        if self.general_arm is None:
            raise ValueError(f"robot {name!r} has no arm-angle IK: {self.general_reason}")
        if method == "free-joint" or (method == "general" and search):
            if self.decomposition is not None:
                return Kernel.FREE_JOINT
            if method == "free-joint":
                raise ValueError(
                    f"method='free-joint' does not apply to robot {name!r}: "
                    f"{self.free_joint_reason}"
                )
        return Kernel.MULTISTART


def decide_route(robot: Robot) -> Route:
    """The :class:`Route` of a concrete robot (its numbers are read: not under ``jax.jit``),
    computed afresh; :func:`route_of` caches it."""
    a = robot.arm_joints
    arm = (a[0], a[1], a[2], a[3]) if len(a) == 4 else None
    elbow = robot.elbow_joint
    declared = bool(elbow) and arm is not None and robot.joint_names.index(elbow) != arm[3]
    if arm is None:
        analytic_reason = (
            find_arm_structure(robot).reason or "arm_joints not set (load with arm='auto')"
        )
    elif declared:
        analytic_reason = (
            f"the declared elbow joint {elbow!r} is not the spherical-shoulder arm's elbow "
            f"{robot.joint_names[arm[3]]!r}: its arm angle is the general arm's"
        )
    else:
        analytic_reason = ""
    fast_reason = fast_path_reason(robot) or ""
    general = find_general_arm(robot)
    dec = find_decomposition(robot) if general.value is not None else Found(None, general.reason)
    if not analytic_reason:
        kind = ArmKind.ANALYTIC if fast_reason else ArmKind.ANALYTIC_FAST
    elif general.value is not None:
        kind = ArmKind.FREE_JOINT if dec.value is not None else ArmKind.MULTISTART
    else:
        kind = ArmKind.NONE
    return Route(
        robot_name=robot.name,
        joint_names=tuple(robot.joint_names),
        kind=kind,
        arm_joints=arm,
        general_arm=general.value,
        decomposition=dec.value,
        analytic_reason=analytic_reason,
        fast_reason=fast_reason,
        general_reason=general.reason,
        free_joint_reason=dec.reason,
    )


#: id(robot) -> its Route, for as long as the robot lives (robots are immutable)
_ROUTES: dict[int, Route] = {}


def route_of(robot: Robot) -> Route:
    """The :class:`Route` of ``robot`` (:func:`decide_route`), cached per robot object.

    A robot is immutable, so its route is computed once (the free-joint check runs forward
    kinematics eagerly: ~0.2 s on the first call of a process, ~3 ms after) and forgotten
    when the robot is garbage-collected. A changed robot (``robot.replace(...)``) is another
    object with its own route.
    """
    key = id(robot)
    route = _ROUTES.get(key)
    if route is None:
        route = decide_route(robot)
        _ROUTES[key] = route
        weakref.finalize(robot, _ROUTES.pop, key, None)
    return route
