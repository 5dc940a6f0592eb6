"""Lookup tables of the best arm angle for controllers: trilinear, circular, jit/vmap-able.

A :class:`LookupTable` holds, on a rectilinear (x, y, z) grid of tips (m, world frame), the best
arm angle psi* (rad) and the best RAC measure w* (m/N) per node, plus the robot. A query
interpolates psi* at the tip and returns the joint angles through the arm-angle IK at that
angle, so the tip is reached exactly whatever the interpolation error in psi.

Interpolation rules (per query tip p, with the 8 corners of its grid cell and their trilinear
weights; corners of weight exactly 0 do not take part, so a query at a node returns that
node's stored values bit for bit):

* Angles are circular: the corners' angles are unwrapped relative to the nearest corner's,
  ``psi = psi_ref + sum_i w_i wrap(psi_i - psi_ref)``, never averaged across the 2 pi seam the
  wrong way. The result is wrapped into [0, 2 pi) (:func:`racjax.ik.arm_angle.wrap_arm_angle`),
  the convention of every reported arm angle.
* Peak switch: when some corner's best angle differs from the nearest corner's by more than
  ``switch_threshold`` (circular distance, default pi/2), the corners hold their best on
  different robustness peaks (the switch between r_d7 and r_d8 of the paper). Averaging the two
  would land between the peaks, on a poor configuration. The point is flagged
  :data:`FLAG_PEAK_SWITCH`. Without second-peak data the nearest corner's angle is used as it
  is. Where the table holds the nodes' second robustness peaks (``second_arm_angle``,
  ``second_measure``: from a ``racjax map --refine`` file or given to
  :meth:`LookupTable.from_arrays`), each corner's value on either peak is known: peak A is the
  nearest corner's best peak (a corner contributes whichever of its best and second angles is
  within the threshold of the nearest corner's), peak B the other one. Angle and measure are
  interpolated along each peak that every taking-part corner has, and the peak with the higher
  interpolated measure is taken (w* is the upper envelope of the two); a peak some corner lacks
  is not used, peak B only with known second measures, and with neither the nearest corner's
  angle is used. The reported measure is always the interpolated best measure (w* is
  continuous across a switch).
* Outside the grid: NaN and :data:`FLAG_OUTSIDE`, or, with ``clamp=True``, the values at the
  nearest point of the grid box (still flagged; the IK uses the true tip).
* A taking-part corner that is unreachable, or a tip the IK cannot reach: NaN and
  :data:`FLAG_UNREACHABLE`.

General four-joint arms (no spherical shoulder: their route,
:func:`racjax.batch.route.route_of`, the maps of :mod:`racjax.batch.general`): the table holds
the map's ``best_joint_angles`` and ``best_branch`` per node. The arm angle is interpolated by
the same rules; q comes from the numerical IK :func:`racjax.ik.general.solve` at (tip, psi),
:data:`GENERAL_STEPS` Levenberg-Marquardt steps warm-started from the stored best joint angles
of the nearest corner (so on that corner's best branch; at a node, from its own solution).
Where that start does not converge (residual above :data:`racjax.ik.general.TIP_TOL`, m: the
corner's branch does not reach (tip, psi)), the solution from the next heaviest corner's start
is taken, else the converged solution from the fixed seeds of :func:`racjax.ik.general.seeds`
nearest to the nearest corner's joint angles; such a result is flagged
:data:`FLAG_BRANCH_SWITCH` (it is not the continuation of the nearest corner's best branch, and
its measure is not known to be the interpolated one). All starts are solved in one vmapped
program. Nothing converged: NaN and :data:`FLAG_UNREACHABLE`. Nodes without stored joint angles
count as unreachable.

Use: ``table(tips)`` (tips (T, 3) -> :class:`LookupResult`, jitted and vmapped), or the pure
single-tip ``query(table, tip)`` inside your own jit/vmap (the table is a pytree of arrays).

Standalone ``.npz`` layout (:meth:`LookupTable.to_npz`, readable with NumPy alone,
``np.load(path)`` without pickle; every array float64 unless stated):

==================  ==================  ======================================================
key                 shape / dtype       meaning
==================  ==================  ======================================================
format              () str              ``"racjax-lookup"``
version             () int64            layout version, 1
x, y, z             (nx,), (ny,), (nz,) grid coordinates, m, world frame, strictly increasing
best_arm_angle      (nx, ny, nz)        best arm angle psi*, rad, in [0, 2 pi); NaN unreachable
best_measure        (nx, ny, nz)        best RAC measure w* (mode 0), m/N; NaN unreachable
reachable           (nx, ny, nz) uint8  1 where the node holds a valid optimum, else 0
second_arm_angle    (nx, ny, nz)        arm angle of the second robustness peak, rad; NaN
                                        where none (optional key: absent = all NaN)
second_measure      (nx, ny, nz)        measure at the second peak, m/N (optional, as above)
switch_threshold    ()                  peak-switch threshold, rad
robot_urdf          () str              URDF text of the robot
tip_frame           () str              name of the tip link
passive_joints      () str              JSON {joint: {stiffness, damping, equilibrium}}
gravity             (3,)                world gravity, m/s^2
arm_angle_conv      () str              the arm-angle convention (text)
best_joint_angles   (nx, ny, nz, N)     general arms only (optional key): the map's joint
                                        angles at the best, rad; NaN unreachable
best_branch         (nx, ny, nz)        general arms only (optional key): IK branch index of
                                        best_joint_angles (float; NaN unreachable)
elbow_joint         () str              general arms only (optional key): the elbow joint
==================  ==================  ======================================================

A node's value applies to the tip at (x[i], y[j], z[k]). The arm angle is that of
:mod:`racjax.ik.arm_angle`: psi = 0 puts the elbow lowest (reference -z, or +y for a
vertical shoulder->tip line), psi grows right-handed about the shoulder->tip line.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..batch.chunks import call_rows
from ..batch.route import ArmKind, route_of
from ..ik import general as gik
from ..ik.arm_angle import (
    ARM_ANGLE_CONVENTION,
    angle_difference,
    arm_angle_ik,
    wrap_arm_angle,
)
from ..model.robot import Robot
from ..model.structure import general_arm_joints
from ..model.urdf import parse_urdf
from ..util.files import require_regular_file
from .mapfile import MapFileError, read_checked, values_problem
from .readers import open_map

#: query flag bits
FLAG_OUTSIDE = 1
FLAG_UNREACHABLE = 2
FLAG_PEAK_SWITCH = 4
#: general arms: q is not the continuation of the nearest corner's solution (another corner's
#: start, or a fresh seed, converged instead)
FLAG_BRANCH_SWITCH = 8
#: general arms: Levenberg-Marquardt steps of a query's IK from the nearest corner's solution
GENERAL_STEPS = 20
NPZ_FORMAT = "racjax-lookup"
NPZ_VERSION = 1
DEFAULT_SWITCH_THRESHOLD = 0.5 * np.pi


class LookupResult(NamedTuple):
    """Result of a table query for T tips (shapes for a batch; drop T for one tip).

    arm_angle: (T,) interpolated best arm angle, rad, in [0, 2 pi); NaN when not valid.
    q: (T, N) joint angles from the arm-angle IK at ``arm_angle`` (canonical branch, passive
        joints at equilibrium; general arms: the numerical IK on the nearest corner's best
        branch), rad; NaN when not valid (general arms: also where the IK did not converge).
    measure: (T,) interpolated best RAC measure w*, m/N; NaN when not valid.
    flags: (T,) int32 bit set of FLAG_OUTSIDE | FLAG_UNREACHABLE | FLAG_PEAK_SWITCH |
        FLAG_BRANCH_SWITCH.
    valid: (T,) bool, values are finite (inside or clamped, all taking-part cells reachable).
    """

    arm_angle: jax.Array
    q: jax.Array
    measure: jax.Array
    flags: jax.Array
    valid: jax.Array


#: the arrays a lookup table is built from (map file variables, NPZ keys)
_REQUIRED = ("x", "y", "z", "best_arm_angle", "best_measure", "reachable")
#: stored when the map has them: the second peak, the general route's q and branch
_OPTIONAL = ("second_arm_angle", "second_measure", "best_joint_angles", "best_branch")


@dataclass(frozen=True)
class LookupTable:
    """Best arm angle and measure on an (x, y, z) grid, with the robot (a pytree).

    Attributes (leaves):
        x, y, z: (nx,), (ny,), (nz,) strictly increasing grid coordinates, m, world frame.
        best_arm_angle: (nx, ny, nz) psi* per node, rad, in [0, 2 pi); NaN where unreachable.
        best_measure: (nx, ny, nz) w* per node, m/N; NaN where unreachable.
        reachable: (nx, ny, nz) bool, the node holds a valid optimum.
        second_arm_angle: (nx, ny, nz) angle of the second robustness peak per node, rad, in
            [0, 2 pi); NaN where there is none or it is unknown (then peak switches use the
            nearest corner's angle).
        second_measure: (nx, ny, nz) measure at the second peak, m/N; NaN where unknown.
        robot: the :class:`~racjax.Robot` (with an arm-angle IK) for the joint angles.
        best_joint_angles: (nx, ny, nz, N) general arms: the map's q at the best per node, rad
            (warm starts of the numerical IK); NaN where unreachable or not a general arm.
        best_branch: (nx, ny, nz) general arms: IK branch index of best_joint_angles (float);
            NaN where unreachable or not a general arm.

    Static:
        switch_threshold: circular distance (rad) between a corner's angle and the nearest
            corner's above which the cell counts as a peak switch.
        general: the robot is a general four-joint arm (q by :mod:`racjax.ik.general`).
    """

    x: jax.Array
    y: jax.Array
    z: jax.Array
    best_arm_angle: jax.Array
    best_measure: jax.Array
    reachable: jax.Array
    second_arm_angle: jax.Array
    second_measure: jax.Array
    robot: Robot
    best_joint_angles: jax.Array
    best_branch: jax.Array
    switch_threshold: float = DEFAULT_SWITCH_THRESHOLD
    general: bool = False

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        robot: Robot,
        x,
        y,
        z,
        best_arm_angle,
        best_measure,
        reachable=None,
        switch_threshold: float = DEFAULT_SWITCH_THRESHOLD,
        second_arm_angle=None,
        second_measure=None,
        best_joint_angles=None,
        best_branch=None,
    ) -> LookupTable:
        """A table from NumPy-like arrays (shapes as in the class docstring).

        ``reachable`` defaults to "angle and measure finite"; nodes with a non-finite angle or
        measure count as unreachable whatever it says. Angles are wrapped into [0, 2 pi).
        ``second_arm_angle``, ``second_measure`` (optional, NaN where a node has no second
        peak): let queries at peak switches interpolate along the robustness peaks and take
        the better one (module docstring).
        ``best_joint_angles`` (nx, ny, nz, N) rad, ``best_branch`` (nx, ny, nz): required for a
        general four-joint arm (the map's variables of the same names; ``best_branch`` may be
        None, then every node counts as one branch); a node whose joint angles are not finite
        counts as unreachable. Ignored for spherical-shoulder arms.

        Raises:
            ValueError: axes not 1-D strictly increasing finite, mismatched shapes, a robot
                without an arm-angle IK, a general arm without ``best_joint_angles``, or a
                non-positive threshold.
        """
        axes = []
        for name, c in (("x", x), ("y", y), ("z", z)):
            c = np.asarray(c, dtype=np.float64)
            if c.ndim != 1 or c.size < 1 or not np.all(np.isfinite(c)):
                raise ValueError(
                    f"lookup table axis {name}: expected a non-empty 1-D array of "
                    f"finite coordinates (m), got shape {c.shape}"
                )
            if np.any(np.diff(c) <= 0):
                raise ValueError(
                    f"lookup table axis {name}: coordinates must be strictly increasing"
                )
            axes.append(c)
        shape = tuple(c.size for c in axes)
        psi = np.asarray(best_arm_angle, dtype=np.float64)
        w = np.asarray(best_measure, dtype=np.float64)
        psi2, w2 = (
            np.full(shape, np.nan) if a is None else np.asarray(a, dtype=np.float64)
            for a in (second_arm_angle, second_measure)
        )
        for name, a in (
            ("best_arm_angle", psi),
            ("best_measure", w),
            ("second_arm_angle", psi2),
            ("second_measure", w2),
        ):
            if a.shape != shape:
                raise ValueError(
                    f"lookup table {name}: shape {a.shape} does not match the grid "
                    f"(x, y, z) = {shape}"
                )
        ok = np.isfinite(psi) & np.isfinite(w)
        if reachable is not None:
            reachable = np.asarray(reachable)
            if reachable.shape != shape:
                raise ValueError(
                    f"lookup table reachable: shape {reachable.shape} does not "
                    f"match the grid (x, y, z) = {shape}"
                )
            ok &= (reachable == 1) if reachable.dtype != bool else reachable
        N = robot.num_joints
        q_best = np.full(shape + (N,), np.nan)
        branch = np.full(shape, np.nan)
        route = route_of(robot)
        if route.kind is ArmKind.NONE:
            why = route.analytic_reason
            raise ValueError(f"lookup table robot {robot.name!r} has no arm-angle IK: {why}")
        general = route.kind.general
        if general:
            if best_joint_angles is None:
                raise ValueError(
                    f"lookup table robot {robot.name!r} is a general four-joint arm (no "
                    "spherical shoulder): the table needs the map's best_joint_angles "
                    "(nx, ny, nz, N) to start the numerical IK from"
                )
            q_best = np.asarray(best_joint_angles, dtype=np.float64)
            if q_best.shape != shape + (N,):
                raise ValueError(
                    f"lookup table best_joint_angles: shape {q_best.shape} does not match the "
                    f"grid and joints (x, y, z, N) = {shape + (N,)}"
                )
            if best_branch is not None:
                branch = np.asarray(best_branch, dtype=np.float64)
                if branch.shape != shape:
                    raise ValueError(
                        f"lookup table best_branch: shape {branch.shape} does not match the "
                        f"grid (x, y, z) = {shape}"
                    )
            else:
                branch = np.zeros(shape)
            ok &= np.all(np.isfinite(q_best), axis=-1)
            q_best = np.where(ok[..., None], q_best, np.nan)
            branch = np.where(ok & np.isfinite(branch), branch, np.nan)
        if not (np.isfinite(switch_threshold) and 0 < switch_threshold <= np.pi):
            raise ValueError(f"switch_threshold must be in (0, pi] rad, got {switch_threshold}")
        psi = np.where(ok, wrap_arm_angle(psi), np.nan)
        psi2 = np.where(ok & np.isfinite(psi2), wrap_arm_angle(psi2), np.nan)
        w2 = np.where(np.isfinite(psi2), w2, np.nan)
        w = np.where(ok, w, np.nan)
        dt = robot.dtype
        gx, gy, gz = (jnp.asarray(c, dt) for c in axes)
        return cls(
            gx,
            gy,
            gz,
            jnp.asarray(psi, dt),
            jnp.asarray(w, dt),
            jnp.asarray(ok),
            jnp.asarray(psi2, dt),
            jnp.asarray(w2, dt),
            robot,
            jnp.asarray(q_best, dt),
            jnp.asarray(branch, dt),
            float(switch_threshold),
            general,
        )

    @classmethod
    def from_hdf5(
        cls,
        path: str | os.PathLike,
        robot: Robot | None = None,
        switch_threshold: float = DEFAULT_SWITCH_THRESHOLD,
    ) -> LookupTable:
        """A table from a complete ``racjax map`` HDF5 file (layout of :mod:`racjax.maps.mapfile`).

        Reads ``x``, ``y``, ``z``, ``best_arm_angle``, ``best_measure``, ``reachable`` (and
        ``second_arm_angle``, ``second_measure`` where the map was refined: ``racjax map
        --refine``), for a general four-joint arm ``best_joint_angles`` and ``best_branch``;
        the robot is rebuilt from the root attributes ``robot_urdf``, ``tip_frame``,
        ``passive_joints`` (JSON) and ``gravity`` (JSON) unless given. The map's best angles
        are those it stores (the sampled maximum of K arm angles, or refined values where the
        map was refined): the table cannot be more accurate than its map.

        Raises:
            MapFileError (a ValueError, the message names the file and what is wrong): not a
                regular file (a FIFO or device is refused before it is opened), not a racjax
                map, incomplete, or damaged: the file is checked as every map reader checks
                it (:func:`racjax.maps.mapfile.check_structure`: attributes, fingerprint,
                robot, coordinates, variables; every chunk read decodes and holds values the
                layout allows, :func:`racjax.maps.mapfile.read_checked`).
        """
        path = os.fspath(path)
        try:
            with open_map(path) as f:
                if int(f.attrs.get("complete", 0)) != 1:
                    raise MapFileError(f"{path}: the map is incomplete (its job has not finished)")
                names = [n for n in _REQUIRED + _OPTIONAL if n in f and n not in ("x", "y", "z")]
                data = read_checked(f, path, names)
                data.update({a: f[a][...] for a in "xyz"})
                attrs = {k: _text(v) for k, v in f.attrs.items()}
            if robot is None:
                robot = _robot_from_attrs(attrs, path)
            return cls._from_stored(robot, data, switch_threshold)
        except _LOAD_ERRORS as exc:
            raise _load_error(path, exc) from None

    @classmethod
    def from_npz(cls, path: str | os.PathLike, robot: Robot | None = None) -> LookupTable:
        """A table from a file written by :meth:`to_npz` (layout in the module docstring).

        Raises:
            MapFileError (a ValueError naming the file and what is wrong): not a regular file
                (a FIFO or device is refused before it is opened), not a racjax table, a key
                missing or of the wrong type, values the layout does not allow, a robot that
                does not build.
        """
        path = os.fspath(path)
        try:
            require_regular_file(path)
            with np.load(path, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
            if str(data.get("format", "")) != NPZ_FORMAT:
                raise MapFileError(
                    f"{path}: not a racjax lookup table "
                    f"(format {str(data.get('format', 'missing'))[:40]!r})"
                )
            if not _is_integer_scalar(data.get("version")) or int(data["version"]) != NPZ_VERSION:
                raise MapFileError(
                    f"{path}: lookup layout version {str(data.get('version'))[:20]}, this "
                    f"racjax reads {NPZ_VERSION}"
                )
            _check_npz(path, data)
            if robot is None:
                keys = (
                    "robot_urdf",
                    "tip_frame",
                    "passive_joints",
                    "robot_reduction",
                    "elbow_joint",
                )
                attrs = {k: str(data[k]) for k in keys if k in data}
                attrs["gravity"] = json.dumps(np.asarray(data["gravity"]).tolist())
                robot = _robot_from_attrs(attrs, path)
            return cls._from_stored(robot, data, float(data["switch_threshold"]))
        except _LOAD_ERRORS as exc:
            raise _load_error(path, exc) from None

    @classmethod
    def _from_stored(
        cls, robot: Robot, data: dict[str, np.ndarray], switch_threshold: float
    ) -> LookupTable:
        """:meth:`from_arrays` on the arrays read from a map file or an NPZ table (the
        :data:`_REQUIRED` names, and whichever of :data:`_OPTIONAL` the file has)."""
        return cls.from_arrays(
            robot,
            data["x"],
            data["y"],
            data["z"],
            data["best_arm_angle"],
            data["best_measure"],
            data["reachable"] == 1,
            switch_threshold,
            *(data.get(n) for n in _OPTIONAL),
        )

    def to_npz(self, path: str | os.PathLike) -> None:
        """Write the standalone ``.npz`` (layout in the module docstring; no pickled objects)."""
        r = self.robot
        if not r.urdf:
            raise ValueError(
                "to_npz: the table's robot has no URDF text (built by hand); "
                "build it with racjax.parse_urdf / load_urdf"
            )
        extra: dict[str, Any] = {}  # the optional keys of a general arm
        if self.general:
            extra = {
                "best_joint_angles": np.asarray(self.best_joint_angles, np.float64),
                "best_branch": np.asarray(self.best_branch, np.float64),
                "elbow_joint": np.array(r.elbow_joint),
            }
        np.savez(
            os.fspath(path),
            format=np.array(NPZ_FORMAT),
            version=np.array(NPZ_VERSION),
            x=np.asarray(self.x, np.float64),
            y=np.asarray(self.y, np.float64),
            z=np.asarray(self.z, np.float64),
            best_arm_angle=np.asarray(self.best_arm_angle, np.float64),
            best_measure=np.asarray(self.best_measure, np.float64),
            reachable=np.asarray(self.reachable).astype(np.uint8),
            second_arm_angle=np.asarray(self.second_arm_angle, np.float64),
            second_measure=np.asarray(self.second_measure, np.float64),
            switch_threshold=np.array(self.switch_threshold, np.float64),
            robot_urdf=np.array(r.urdf),
            tip_frame=np.array(r.tip_name),
            passive_joints=np.array(json.dumps(r.passive_parameters())),
            robot_reduction=np.array(json.dumps(r.reduction())),
            gravity=np.asarray(r.gravity, np.float64),
            arm_angle_conv=np.array(ARM_ANGLE_CONVENTION),
            **extra,
        )

    # -- queries ----------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """(nx, ny, nz)."""
        return tuple(self.best_measure.shape)  # type: ignore[return-value]

    def __call__(self, tips, clamp: bool = False) -> LookupResult:
        """Query tips (T, 3) m (or one tip (3,)) -> :class:`LookupResult` (see :func:`query`)."""
        tips = jnp.asarray(tips, self.robot.dtype)
        if tips.shape[-1:] != (3,) or tips.ndim > 2:
            raise ValueError(f"tips must have shape (T, 3) or (3,) (m), got {tips.shape}")
        if tips.ndim == 1:
            return _query_jit(self, tips, clamp)
        if not self.general:
            return self._batch(tips, clamp, True)
        # general arms: every tip from its nearest corner alone (one IK solve), then the few
        # that did not converge with every start (the same result as query() for all)
        res = self._batch(tips, clamp, False)
        again = np.flatnonzero(~np.asarray(res.valid))
        if again.size == 0:
            return res
        full = self._batch(tips[jnp.asarray(again)], clamp, True)
        at = jnp.asarray(again)
        return LookupResult(*(a.at[at].set(b) for a, b in zip(res, full)))

    def _batch(self, tips: jax.Array, clamp: bool, fallback: bool) -> LookupResult:
        # pad the batch to a power of two (>= 64): one compilation serves many batch sizes
        T = tips.shape[0]
        size = call_rows(max(T, 64))
        if size != T:
            tips = jnp.concatenate(
                [
                    tips,
                    jnp.broadcast_to(
                        tips[-1:] if T else jnp.zeros((1, 3), tips.dtype), (size - T, 3)
                    ),
                ]
            )
        return LookupResult(*(x[:T] for x in _query_batch(self, tips, clamp, fallback)))


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else value


#: what reading a damaged or foreign table raises (RecursionError: a RuntimeError;
#: UnicodeError: a ValueError; zipfile.BadZipFile, EOFError: a truncated or foreign .npz)
_LOAD_ERRORS = (
    OSError,
    ValueError,
    KeyError,
    TypeError,
    RuntimeError,
    IndexError,
    AttributeError,
    ArithmeticError,
    EOFError,
    zipfile.BadZipFile,
)


def _load_error(path: str, exc: BaseException) -> MapFileError:
    """The one documented error of the table readers, naming the file (one line)."""
    if isinstance(exc, MapFileError):
        return exc
    if isinstance(exc, RecursionError):
        what = "a JSON entry is nested too deeply"
    else:
        what = f"{exc.__class__.__name__}: {exc}"
    text = f"{path}: cannot read a racjax lookup table from it ({what})"
    return MapFileError(text.splitlines()[0])


def _is_integer_scalar(a) -> bool:
    return isinstance(a, np.ndarray) and a.shape == () and a.dtype.kind in "iu"


#: (dtype kinds, trailing shape after the grid or None for the coordinates) of the .npz keys
_NPZ_ARRAYS = {
    "x": "f",
    "y": "f",
    "z": "f",
    "best_arm_angle": "f",
    "best_measure": "f",
    "reachable": "u",
    "second_arm_angle": "f",
    "second_measure": "f",
    "best_joint_angles": "f",
    "best_branch": "f",
    "switch_threshold": "f",
    "gravity": "f",
}
_NPZ_TEXT = ("robot_urdf", "tip_frame", "passive_joints", "robot_reduction", "elbow_joint")


def _check_npz(path: str, data: dict[str, np.ndarray]) -> None:
    """MapFileError unless the arrays of a .npz table have the kinds and values of its layout
    (the shapes are checked by :meth:`LookupTable.from_arrays`)."""
    for key in _REQUIRED + ("switch_threshold", "gravity"):
        if key not in data:
            raise MapFileError(f"{path}: the lookup table has no {key!r}")
    for key, kind in _NPZ_ARRAYS.items():
        if key in data and data[key].dtype.kind != kind:
            raise MapFileError(f"{path}: {key!r} has dtype {data[key].dtype}, not the layout's")
    for key in _NPZ_TEXT:
        if key in data and (data[key].dtype.kind != "U" or data[key].shape != ()):
            raise MapFileError(f"{path}: {key!r} is not a text entry")
    for a in "xyz":
        if data[a].ndim != 1 or not np.all(np.isfinite(data[a])):
            raise MapFileError(f"{path}: coordinate {a!r} is not a finite 1-D array")
    shape = tuple(len(data[a]) for a in "xyz")
    done = np.ones(shape, bool)
    for key in (
        "best_arm_angle",
        "best_measure",
        "reachable",
        "second_arm_angle",
        "second_measure",
    ):
        if key in data:
            if data[key].shape != shape:
                raise MapFileError(f"{path}: {key!r} has shape {data[key].shape}, not {shape}")
            problem = values_problem(key, data[key], done, "weighted")
            if problem:
                raise MapFileError(f"{path}: {key!r} holds {problem}")
    if data["gravity"].shape != (3,) or not np.all(np.isfinite(data["gravity"])):
        raise MapFileError(f"{path}: gravity is not three finite numbers (m/s^2)")


def _robot_from_attrs(attrs: dict, source: str) -> Robot:
    for key in ("robot_urdf", "passive_joints"):
        if key not in attrs:
            raise ValueError(
                f"{source}: no {key!r} attribute to rebuild the robot from; pass robot="
            )
    try:
        passive = json.loads(attrs["passive_joints"])
        gravity = json.loads(attrs["gravity"]) if "gravity" in attrs else (0.0, 0.0, -9.81)
        # locks and base of a chain reduced from a URDF tree (model.robot.Robot.reduction)
        job = json.loads(attrs["job"]) if "job" in attrs else {}
        reduction = json.loads(attrs.get("robot_reduction") or "{}") or job.get(
            "robot_reduction", {}
        )
    except (TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"{source}: bad passive_joints / gravity JSON ({exc})") from None
    return parse_urdf(
        attrs["robot_urdf"],
        passive=passive,
        tip=attrs.get("tip_frame", "tip"),
        gravity=gravity,
        source=f"{source} (robot_urdf)",
        locked=reduction.get("locked"),
        base=reduction.get("base") or None,
        elbow=attrs.get("elbow_joint") or job.get("general_arm", {}).get("elbow_joint") or None,
    )


jax.tree_util.register_dataclass(
    LookupTable,
    data_fields=[
        "x",
        "y",
        "z",
        "best_arm_angle",
        "best_measure",
        "reachable",
        "second_arm_angle",
        "second_measure",
        "robot",
        "best_joint_angles",
        "best_branch",
    ],
    meta_fields=["switch_threshold", "general"],
)


def _axis_cell(c: jax.Array, p: jax.Array):
    """(lower index, upper index, fraction t in [0, 1], inside) of coordinate p on axis c."""
    n = c.shape[0]
    span = c[-1] - c[0]
    tol = 1e-9 * jnp.maximum(span, 1e-3)  # m: absorbs rounding at the grid faces
    inside = (p >= c[0] - tol) & (p <= c[-1] + tol)
    if n == 1:
        zero = jnp.zeros((), jnp.int32)
        return zero, zero, jnp.zeros((), c.dtype), inside
    i0 = jnp.clip(jnp.searchsorted(c, p, side="right") - 1, 0, n - 2)
    t = jnp.clip((p - c[i0]) / (c[i0 + 1] - c[i0]), 0.0, 1.0)
    return i0, i0 + 1, t, inside


def _switch_angle(table: LookupTable, ix, iy, iz, weight, takes_part, nearest) -> jax.Array:
    """The angle at a peak switch from the corners' two peaks (module docstring), rad."""
    thr = table.switch_threshold
    psi1, w1 = table.best_arm_angle[ix, iy, iz], table.best_measure[ix, iy, iz]
    psi2, w2 = table.second_arm_angle[ix, iy, iz], table.second_measure[ix, iy, iz]
    psi_ref = psi1[nearest]
    d1, d2 = angle_difference(psi1 - psi_ref), angle_difference(psi2 - psi_ref)
    # peak A (the nearest corner's best): each corner's best or second, whichever is near
    from1 = jnp.abs(d1) <= thr
    from2 = ~from1 & (jnp.abs(d2) <= thr)  # NaN compares False: no second peak
    a_ok = jnp.all(~takes_part | from1 | from2)
    psi_a = psi_ref + jnp.sum(jnp.where(takes_part, weight * jnp.where(from1, d1, d2), 0.0))
    w_a = jnp.sum(jnp.where(takes_part, weight * jnp.where(from1, w1, w2), 0.0))
    # peak B: each corner's other value
    b_psi, b_w = jnp.where(from1, psi2, psi1), jnp.where(from1, w2, w1)
    ref_b = b_psi[nearest]
    d_b = angle_difference(b_psi - ref_b)
    b_ok = jnp.all(~takes_part | (jnp.abs(d_b) <= thr)) & jnp.isfinite(ref_b)
    psi_b = ref_b + jnp.sum(jnp.where(takes_part, weight * d_b, 0.0))
    w_b = jnp.sum(jnp.where(takes_part, weight * b_w, 0.0))
    # B needs known measures (NaN second measures: B is never taken)
    take_b = b_ok & jnp.isfinite(w_b) & (~a_ok | (w_b > w_a))
    return wrap_arm_angle(jnp.where(take_b, psi_b, jnp.where(a_ok, psi_a, psi_ref)))


def query(
    table: LookupTable, tip: jax.Array, clamp: bool = False, fallback: bool = True
) -> LookupResult:
    """Query one tip (3,) m: pure, jit- and vmap-compatible (rules in the module docstring).

    ``clamp`` (static): outside the grid, use the nearest point of the grid box instead of NaN.
    ``fallback`` (static, general arms only): False solves the IK from the nearest corner's
    joint angles alone (1 solve instead of 25; NaN and FLAG_UNREACHABLE where that start does
    not converge, else the same result).
    """
    tip = jnp.asarray(tip, table.robot.dtype)
    cells = [_axis_cell(c, tip[k]) for k, c in enumerate((table.x, table.y, table.z))]
    inside = cells[0][3] & cells[1][3] & cells[2][3]
    # the 8 corners: index and weight per axis, then gathered
    corner_idx, corner_w = [], []
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                idx, wt = [], jnp.ones((), tip.dtype)
                for (lo, hi, t, _), d in zip(cells, (dx, dy, dz)):
                    idx.append(hi if d else lo)
                    wt = wt * (t if d else 1.0 - t)
                corner_idx.append(idx)
                corner_w.append(wt)
    ix, iy, iz = (jnp.stack([c[k] for c in corner_idx]) for k in range(3))
    weight = jnp.stack(corner_w)  # (8,), sums to 1
    psi_c = table.best_arm_angle[ix, iy, iz]
    w_c = table.best_measure[ix, iy, iz]
    ok_c = table.reachable[ix, iy, iz]
    takes_part = weight > 0
    nearest = jnp.argmax(weight)
    psi_ref = psi_c[nearest]
    delta = angle_difference(psi_c - psi_ref)
    thr = table.switch_threshold
    switch = jnp.any(takes_part & (jnp.abs(delta) > thr))
    unreachable = jnp.any(takes_part & ~ok_c)
    psi = wrap_arm_angle(psi_ref + jnp.sum(jnp.where(takes_part, weight * delta, 0.0)))
    psi = jnp.where(switch, _switch_angle(table, ix, iy, iz, weight, takes_part, nearest), psi)
    measure = jnp.sum(jnp.where(takes_part, weight * w_c, 0.0))
    branch_switch = jnp.zeros((), bool)
    if table.general:
        q, ik_ok, branch_switch = _general_ik(
            table, tip, psi, ix, iy, iz, weight, unreachable, fallback
        )
    else:
        q, ik_ok = arm_angle_ik(table.robot, tip, jnp.where(unreachable, 0.0, psi))
    unreachable = unreachable | ~ik_ok
    valid = ~unreachable & (inside | clamp)
    flags = (
        jnp.where(inside, 0, FLAG_OUTSIDE)
        | jnp.where(unreachable, FLAG_UNREACHABLE, 0)
        | jnp.where(switch & ~unreachable, FLAG_PEAK_SWITCH, 0)
        | jnp.where(branch_switch & ~unreachable, FLAG_BRANCH_SWITCH, 0)
    ).astype(jnp.int32)
    nan = jnp.asarray(jnp.nan, tip.dtype)
    return LookupResult(
        jnp.where(valid, psi, nan),
        jnp.where(valid, q, nan),
        jnp.where(valid, measure, nan),
        flags,
        valid,
    )


def _general_ik(table: LookupTable, tip, psi, ix, iy, iz, weight, unreachable, fallback=True):
    """(q (N,), converged (), switched ()) of a general arm at (tip (3,) m, psi () rad): the
    numerical IK from the stored best joint angles of the 8 corners (ix, iy, iz (8,), trilinear
    weights (8,)) and from the fresh seeds of :func:`racjax.ik.general.seeds`, all solved
    (vmapped); the converged solution of the heaviest corner's start is taken, else (none
    converged) the converged seed solution nearest to the heaviest corner's joint angles.
    ``switched``: the result is not the continuation of the heaviest corner's solution.
    ``fallback`` False: the heaviest corner's start alone."""
    robot = table.robot
    # static (joint names and types): usable when traced; a general arm's table has them
    active, _ = general_arm_joints(robot).get(f"robot {robot.name!r} has no general arm-angle IK")
    idx = jnp.asarray(active)
    corners = table.best_joint_angles[ix, iy, iz][:, idx]  # (8, 4), NaN where unreachable
    have = jnp.all(jnp.isfinite(corners), axis=-1)
    target = jnp.where(unreachable, 0.0, psi)
    nearest = jnp.argmax(weight)
    if not fallback:
        qa, ok = gik.solve(
            robot, tip, target, jnp.where(have[nearest], corners[nearest], 0.0), GENERAL_STEPS
        )
        ok = ok & have[nearest] & jnp.all(jnp.isfinite(qa))
        return gik.with_active(robot, jnp.where(ok, qa, 0.0)), ok, jnp.zeros((), bool)
    fresh = gik.seeds(robot)
    starts = jnp.concatenate([jnp.where(have[:, None], corners, 0.0), fresh])
    qa, ok = jax.vmap(lambda s: gik.solve(robot, tip, target, s, GENERAL_STEPS))(starts)
    ok = ok & jnp.all(jnp.isfinite(qa), axis=-1)
    n = corners.shape[0]
    ok_c = ok[:n] & have
    # corners by weight (heaviest first; ties by index), then seeds by distance to the nearest
    rank_c = jnp.where(ok_c, -weight, jnp.inf)
    prismatic = jnp.asarray([robot.prismatic[i] for i in active])
    diff = qa[n:] - jnp.where(have[nearest], corners[nearest], 0.0)
    dist = jnp.max(jnp.abs(jnp.where(prismatic, diff, angle_difference(diff))), axis=-1)
    rank_s = jnp.where(ok[n:], 2.0 + dist, jnp.inf)  # weights are <= 1: corners come first
    rank = jnp.concatenate([rank_c, rank_s])
    pick = jnp.argmin(rank)
    converged = jnp.isfinite(rank[pick])
    switched = pick != nearest
    return gik.with_active(robot, jnp.where(converged, qa[pick], 0.0)), converged, switched


@partial(jax.jit, static_argnames=("clamp",))
def _query_jit(table: LookupTable, tip: jax.Array, clamp: bool = False) -> LookupResult:
    return query(table, tip, clamp)


@partial(jax.jit, static_argnames=("clamp", "fallback"))
def _query_batch(
    table: LookupTable, tips: jax.Array, clamp: bool = False, fallback: bool = True
) -> LookupResult:
    return jax.vmap(lambda t: query(table, t, clamp, fallback))(tips)
