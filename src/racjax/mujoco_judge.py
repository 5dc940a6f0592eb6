"""MuJoCo as a second, independent judge of the nonlinear closed loop (eqs. 1, 2, 24).

:func:`simulate_in_mujoco` runs the same controller as :func:`racjax.simulation.simulate` in
MuJoCo's own integrator, on the MJCF model the robot was loaded from:

* the plant is MuJoCo's: its mass matrix, bias forces (Coriolis and gravity) and RK4
  integrator (``mjINT_RK4``, a fixed ``timestep``);
* the passive joints are MJCF springs and dampers: ``jnt_stiffness``, ``dof_damping`` and
  ``qpos_spring`` set on the compiled model from the robot's k_p, k_v and rest angle (whatever
  the file said); every other joint has no stiffness, damping, friction loss or armature;
  contacts, joint limits and equality constraints are off (``mjDSBL_CONSTRAINT``); gravity is
  the robot's;
* hinge and slide joints off the chain are removed from the model (``MjSpec``) where racjax
  locks them at their ``qpos0`` (their reference pose); ball and free joints likewise
  (racjax holds them at ``qpos0``); a lock anywhere else is refused;
* the eq.-24 torque is written to ``qfrc_applied`` by a MuJoCo control callback
  (``mjcb_control``), called at each of RK4's four stages, so the control is evaluated on the
  integrator's own states (no zero-order hold): ``y = r(q) - r_d`` and ``y_dot = J qd`` from
  MuJoCo's tip (``mj_jac`` at a body origin, ``mj_jacSite`` at a site), ``J_v`` and the gravity
  compensation ``g_a`` from MuJoCo at the controller's view (passive joints at rest), as
  :func:`racjax.simulation.controller_torque` reads eq. 24.

Nothing here uses racjax's dynamics: only the robot's names, passive parameters and gains.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .model.mjcf import _mujoco, compile_mjcf
from .model.robot import Robot
from .simulation import Simulation, gain_matrix

__all__ = [
    "PAPER_ARM_MJCF",
    "error_growth",
    "error_verdict",
    "judge_model",
    "judge_release",
    "simulate_in_mujoco",
]


#: the paper's robot (racjax.paper_robot) in MJCF: a spherical shoulder as three joints in one
#: body, the flexible waist a stiff joint, the tip a site (docs/robots.md); its
#: desired tip in ``racjax simulate`` is (0.2, 0.4, -0.2) m
PAPER_ARM_MJCF = """<mujoco model="rac_paper_arm">
  <compiler angle="radian"/>
  <worldbody>
    <body name="torso">
      <joint name="waist" axis="0 0 1" stiffness="3e4" damping="2"/>
      <inertial pos="0.02 0 0" mass="20" diaginertia="0.009 0.07116 0.07116"/>
      <body name="upper_arm" pos="0.2 0 0">
        <joint name="shoulder_x" axis="1 0 0"/>
        <joint name="shoulder_y" axis="0 1 0"/>
        <joint name="shoulder_rot" axis="0 0 -1"/>
        <inertial pos="0 0 -0.15" mass="7" diaginertia="0.0541 0.0541 0.00315"/>
        <body name="forearm" pos="0 0 -0.3">
          <joint name="elbow" axis="0 1 0"/>
          <inertial pos="0 0 0.125" mass="5" diaginertia="0.0272 0.0272 0.00225"/>
          <site name="tip" pos="0 0 0.25"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _spec(mujoco, path_or_xml: Any):
    if isinstance(path_or_xml, str) and path_or_xml.lstrip().startswith("<"):
        return mujoco.MjSpec.from_string(path_or_xml)
    return mujoco.MjSpec.from_file(os.fspath(path_or_xml))


def judge_model(robot: Robot, path_or_xml: Any, timestep: float = 1e-4):
    """The compiled ``mujoco.MjModel`` that :func:`simulate_in_mujoco` integrates (module
    docstring): ``path_or_xml`` the MJCF (or URDF) file or text ``robot`` was loaded from, or
    its compiled ``MjModel`` (then every joint must be on the robot's chain)."""
    mujoco = _mujoco()
    if not timestep > 0:
        raise ValueError(f"timestep must be > 0 s, got {timestep}")
    chain = set(robot.joint_names)
    if isinstance(path_or_xml, mujoco.MjModel):
        model = path_or_xml.__copy__()
        off = [model.joint(j).name for j in range(model.njnt) if model.joint(j).name not in chain]
        if off:
            raise ValueError(
                f"the MjModel has joints off the chain ({', '.join(off[:3])}...): pass the MJCF "
                "file or text instead, so they can be removed"
            )
    else:
        model, _ = compile_mjcf(path_or_xml)  # MuJoCo's compile error as one line
        qpos0 = {model.joint(j).name: model.qpos0[model.jnt_qposadr[j]] for j in range(model.njnt)}
        spec = _spec(mujoco, path_or_xml)
        for joint in list(spec.joints):
            if joint.name in chain:
                continue
            # racjax's value of an off-chain hinge or slide (mujoco_qpos): its lock, else 0
            lock = dict(robot.locked_joints).get(joint.name, 0.0)
            if int(joint.type) >= 2 and lock != qpos0[joint.name]:
                raise ValueError(
                    f"joint {joint.name!r} is locked at {lock:g}, not at its reference pose "
                    f"{qpos0[joint.name]:g}: MuJoCo's judge removes off-chain joints at qpos0 only"
                )
            spec.delete(joint)
        model = spec.compile()
    missing = [
        n for n in robot.joint_names if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) < 0
    ]
    if missing:
        raise ValueError(f"the MuJoCo model has no joint {missing[0]!r} of the robot's chain")
    model.opt.timestep = float(timestep)
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    model.opt.gravity[:] = np.asarray(robot.gravity, np.float64)
    model.jnt_stiffness[:] = 0.0
    model.dof_damping[:] = 0.0
    model.dof_armature[:] = 0.0
    model.dof_frictionloss[:] = 0.0
    stiffness = np.asarray(robot.stiffness, np.float64)
    damping = np.asarray(robot.damping, np.float64)
    rest = np.asarray(robot.equilibrium, np.float64)
    for k, i in enumerate(robot.passive_index):
        j = model.joint(robot.joint_names[i]).id
        model.jnt_stiffness[j] = stiffness[k]
        model.dof_damping[model.jnt_dofadr[j]] = damping[k]
        model.qpos_spring[model.jnt_qposadr[j]] = rest[k]
    return model


class _Tip:
    """MuJoCo's tip of ``robot``: a body origin or a site, with its (3, nv) Jacobian."""

    def __init__(self, mujoco, model, name: str):
        self.mujoco, self.model = mujoco, model
        self.site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if self.body < 0 and self.site < 0:
            raise ValueError(f"the MuJoCo model has no body or site {name!r} (the robot's tip)")
        self.jacp = np.zeros((3, model.nv))

    def position_and_jacobian(self, data) -> tuple[np.ndarray, np.ndarray]:
        if self.body < 0:
            self.mujoco.mj_jacSite(self.model, data, self.jacp, None, self.site)
            return data.site_xpos[self.site].copy(), self.jacp.copy()
        tip = data.xpos[self.body].copy()
        self.mujoco.mj_jac(self.model, data, self.jacp, None, tip, self.body)
        return tip, self.jacp.copy()


def simulate_in_mujoco(
    robot: Robot,
    path_or_xml: Any,
    r_d,
    q0,
    qd0=None,
    duration: float = 0.5,
    samples: int = 501,
    Kp=8.0e4,
    Kv=2.4e3,
    timestep: float = 1e-4,
    stop_error: float = 0.1,
) -> Simulation:
    """Integrate the eq.-24 closed loop in MuJoCo (module docstring), the counterpart of
    :func:`racjax.simulation.simulate` with the same arguments.

    Args:
        robot: the model, loaded from ``path_or_xml`` (:func:`racjax.load_mjcf`).
        path_or_xml: its MJCF (or URDF) file or text, or a compiled ``MjModel`` of the chain
            only (:func:`judge_model`).
        r_d: (3,) desired tip, m. q0, qd0: (N,) release state, rad and rad/s (default zero).
        duration: s, a whole number of time steps; samples: equally spaced outputs in
            [0, duration], every ``(duration / timestep) / (samples - 1)`` steps (a whole
            number).
        Kp, Kv: eq. 24 gains (scalar, (3,) or (3, 3)), N/m and N s/m.
        timestep: MuJoCo's fixed RK4 step, s.
        stop_error: stop when |r(q) - r_d| exceeds this, m (``stats["terminated"]``).

    Returns:
        :class:`racjax.simulation.Simulation` (t (T,) s, q (T, N), qd (T, N), tip_error
        (T, 3) m; stats: num_steps, timestep, integrator, terminated).
    """
    mujoco = _mujoco()
    model = judge_model(robot, path_or_xml, timestep)
    N = robot.num_joints
    q0 = np.asarray(q0, np.float64)
    qd0 = np.zeros(N) if qd0 is None else np.asarray(qd0, np.float64)
    if q0.shape != (N,) or qd0.shape != (N,):
        raise ValueError(f"q0 and qd0 must have shape ({N},), got {q0.shape}, {qd0.shape}")
    steps = round(duration / timestep)
    if not duration > 0 or abs(steps * timestep - duration) > 1e-9 * duration:
        raise ValueError(f"duration {duration} s must be a positive multiple of {timestep} s")
    if samples < 2 or steps % (samples - 1):
        raise ValueError(f"samples - 1 = {samples - 1} must divide the {steps} time steps")
    every = steps // (samples - 1)
    r_d = np.asarray(r_d, np.float64)
    Kp, Kv = np.asarray(gain_matrix(Kp, "Kp")), np.asarray(gain_matrix(Kv, "Kv"))

    qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in robot.joint_names])
    dadr = np.array([model.jnt_dofadr[model.joint(n).id] for n in robot.joint_names])
    active, passive = np.asarray(robot.active_index), np.asarray(robot.passive_index)
    rest = np.asarray(robot.equilibrium, np.float64)
    tip = _Tip(mujoco, model, robot.tip_name)
    seen = mujoco.MjData(model)  # the controller's view: passive joints at rest, at rest

    def control(m, d):
        r, J = tip.position_and_jacobian(d)
        y, y_dot = r - r_d, J @ d.qvel
        seen.qpos[:] = d.qpos
        seen.qpos[qadr[passive]] = rest
        seen.qvel[:] = 0.0
        mujoco.mj_fwdPosition(m, seen)
        mujoco.mj_fwdVelocity(m, seen)  # qfrc_bias = gravity torque at qvel = 0
        _, J_seen = tip.position_and_jacobian(seen)
        J_v = J_seen[:, dadr[active]]
        tau_a = -J_v.T @ (Kp @ y + Kv @ y_dot) + seen.qfrc_bias[dadr[active]]
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[dadr[active]] = tau_a

    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0  # (the model has the chain's joints only: judge_model)
    data.qpos[qadr] = q0
    data.qvel[:] = 0.0
    data.qvel[dadr] = qd0
    t, qs, qds, errs = [], [], [], []
    terminated = False
    previous = mujoco.get_mjcb_control()
    mujoco.set_mjcb_control(control)
    try:
        mujoco.mj_forward(model, data)
        for k in range(steps + 1):
            if k % every == 0:
                mujoco.mj_kinematics(model, data)  # the tip at this qpos (mj_step recomputes)
                err = tip.position_and_jacobian(data)[0] - r_d
                if np.linalg.norm(err) > stop_error or not np.all(np.isfinite(data.qpos)):
                    terminated = True
                    break
                t.append(data.time)
                qs.append(data.qpos[qadr].copy())
                qds.append(data.qvel[dadr].copy())
                errs.append(err)
            if k < steps:
                mujoco.mj_step(model, data)
    finally:
        mujoco.set_mjcb_control(previous)
    stats = {
        "num_steps": k,
        "timestep": float(timestep),
        "integrator": "mjINT_RK4",
        "terminated": terminated,
        "stop_error": float(stop_error),
    }
    return Simulation(np.asarray(t), np.asarray(qs), np.asarray(qds), np.asarray(errs), stats)


def error_growth(sim: Simulation, period: float) -> float:
    """Exponential growth rate (1/s) of the tip error's envelope after its minimum
    (:func:`racjax.paper.reproduce.growth_rate`, windows of ``period`` s); NaN when the error
    only decays. A run that passed its ``stop_error`` counts as growing (+inf when no rate
    can be fitted)."""
    from .paper.reproduce import growth_rate

    rate = growth_rate(sim.t, np.linalg.norm(sim.tip_error, axis=1), period)
    if sim.stats["terminated"] and not rate > 0:
        return float("inf")
    return rate


def error_verdict(rate: float) -> str:
    """``"unstable"`` for a growing error (:func:`error_growth` > 0), else ``"stable"``."""
    return "unstable" if rate > 0 else "stable"


def judge_release(
    robot: Robot,
    path_or_xml: Any,
    r_d,
    arm_angle="best",
    tip_offset=None,
    duration: float = 0.5,
    samples: int = 501,
    Kp=8.0e4,
    Kv=2.4e3,
    timestep: float = 1e-4,
    rtol: float = 1e-8,
    atol: float = 1e-10,
) -> dict:
    """The release of ``racjax simulate`` at one arm angle, integrated by racjax
    (:func:`racjax.simulation.simulate`) and by MuJoCo (:func:`simulate_in_mujoco`) at
    ``timestep`` and ``timestep / 2``.

    ``arm_angle``: "best", "worst" or rad (:func:`racjax.simulation.operating_point`);
    ``tip_offset`` (3,) m, default 2 mm along (1, 1, -1) as ``racjax simulate``. Returns a dict:
    arm_angle (rad), measure (m/N), linear_max_real (1/s), linear verdict ("stable" /
    "unstable"), racjax, mujoco, mujoco_half (the :class:`Simulation` s), growth (the tip
    error's growth rates of racjax and MuJoCo, 1/s, NaN when it decays: :func:`error_growth`),
    verdicts (:func:`error_verdict` of racjax and MuJoCo), and the largest differences over
    the samples both runs have: q_difference (rad), tip_difference (m), q_halving and
    tip_halving (MuJoCo at ``timestep`` against ``timestep / 2``), max_tip_error (m, racjax's).
    """
    from .simulation import closed_loop_eigenvalues, operating_point, release_state, simulate

    r_d = np.asarray(r_d, np.float64)
    op = operating_point(robot, r_d, arm_angle)
    offset = (
        np.array([1.0, 1.0, -1.0]) * 0.002 / np.sqrt(3)
        if tip_offset is None
        else np.asarray(tip_offset, np.float64)
    )
    q0 = np.asarray(release_state(robot, op.q, offset))
    eig = closed_loop_eigenvalues(robot, op.q, Kp, Kv)
    ours = simulate(
        robot, r_d, q0, duration=duration, samples=samples, Kp=Kp, Kv=Kv, rtol=rtol, atol=atol
    )
    runs = [
        simulate_in_mujoco(robot, path_or_xml, r_d, q0, None, duration, samples, Kp, Kv, dt)
        for dt in (timestep, timestep / 2)
    ]
    n = min(len(ours.t), len(runs[0].t), len(runs[1].t))
    osc = eig.eigenvalues[np.argmax(np.abs(eig.eigenvalues.imag))]
    period = 2 * np.pi / max(abs(osc.imag), 1.0)  # the envelope window, s
    growth = (error_growth(ours, period), error_growth(runs[0], period))

    def largest(a, b):
        return float(np.abs(a[:n] - b[:n]).max())

    return {
        "arm_angle": op.arm_angle,
        "measure": op.measure,
        "linear_max_real": float(eig.max_real),
        "linear": "stable" if eig.max_real < 0 else "unstable",
        "racjax": ours,
        "mujoco": runs[0],
        "mujoco_half": runs[1],
        "growth": growth,
        "verdicts": (error_verdict(growth[0]), error_verdict(growth[1])),
        "q_difference": largest(ours.q, runs[0].q),
        "tip_difference": largest(ours.tip_error, runs[0].tip_error),
        "q_halving": largest(runs[0].q, runs[1].q),
        "tip_halving": largest(runs[0].tip_error, runs[1].tip_error),
        "max_tip_error": float(np.linalg.norm(ours.tip_error[:n], axis=1).max()),
        "samples_compared": n,
    }
