"""Controller export: a plan certificate as joint trajectories and Cartesian impedance setpoints.

For every forceful operation of a solved plan (``docs/plan-format.md``) :func:`setpoints` computes
what a Cartesian impedance controller (Franka FCI / ``franka_ros``-style: a spring-damper between
the end effector and a target pose) needs to exert the certificate's wrench:

* the **K frame** (the stiffness frame): the operation's task frame, rigidly attached to the hand
  (``ee_T_K`` = inverse(TCP at the keyframe) * task frame); stiffness, damping, offsets and the
  expected wrench are all expressed in it;
* per-axis stiffness ``K`` (``x, y, z`` in N/m, ``rx, ry, rz`` in N*m/rad) from a
  :class:`StiffnessPolicy`, damping ``D = 2 sqrt(K)`` (critically damped for a unit mass, as the
  reference paper);
* the **offset target**: the K frame moved by ``offset_i = model.offset(i, K_i, w_i)`` along (and
  rotated by the rotation vector ``offset[3:]`` about) its own axes, so that a spring blocked at
  the contact pushes with the exerted wrench ``w`` (what the robot exerts **on** the object);
* the setpoint sequence: approach, make contact (guarded), ramp to the offset target, hold,
  unload, retreat, with guard conditions.

The offset-force relation is an :class:`OffsetModel`: the default :class:`LinearOffsetModel`
(``offset = wrench / K`` per axis, the ideal spring; the paper's appendix measures a nearly
linear relation) or a :class:`CalibrationTable` read from a CSV of ``stiffness, offset, force``
measurements (optionally per ``axis``), interpolated. A table named ``<problem stem>.offsets.csv``
next to the problem file is the problem's own model (:func:`model_for_problem`).

:func:`export` writes the joint trajectories and the setpoints as JSON or CSV; every field and
sign convention is documented in ``docs/execution.md``. The joint path between keyframes comes
from :func:`transit_path`, the one place to swap in an optimised path.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pinocchio as pin

from lgpforce.outputs import write_text
from lgpforce.problem import Box, Cylinder, Problem, root_object
from lgpforce.spatial import homogeneous, inverse, list_to_pose, pose_to_list

__all__ = [
    "AXES",
    "CalibrationError",
    "CalibrationTable",
    "ExecutionModel",
    "LinearOffsetModel",
    "OffsetModel",
    "OperationSetpoints",
    "StiffnessPolicy",
    "cmd_export",
    "export",
    "model_for_problem",
    "offset_target",
    "pose_error",
    "setpoints",
    "timeline",
    "transit_path",
]

#: The six impedance axes of the K frame, in wrench order ``[fx, fy, fz, tx, ty, tz]``.
AXES = ("x", "y", "z", "rx", "ry", "rz")
#: Axis groups a calibration row may name instead of one axis.
GROUPS = {"translational": (0, 1, 2), "rotational": (3, 4, 5)}
FORMAT = "lgpforce-execution"
VERSION = 1
_EPS = 1e-9


# --- the offset-force relation -----------------------------------------------------------------


class OffsetModel(Protocol):
    """The relation between a target offset and the wrench the controller then exerts, per axis.

    ``axis`` indexes :data:`AXES`; translational offsets are metres, rotational ones radians;
    forces N, torques N*m. Both directions are odd functions: a negative wrench needs the
    negative offset.
    """

    name: str

    def offset(self, axis: int, stiffness: float, wrench: float) -> float: ...

    def wrench(self, axis: int, stiffness: float, offset: float) -> float: ...

    def stiffness_range(self, axis: int) -> tuple[float, float] | None: ...

    def describe(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class LinearOffsetModel:
    """The ideal spring: ``offset = wrench / K`` (forces and torques about the K frame's axes)."""

    name: str = "linear"

    def offset(self, axis: int, stiffness: float, wrench: float) -> float:
        return float(wrench) / float(stiffness)

    def wrench(self, axis: int, stiffness: float, offset: float) -> float:
        return float(stiffness) * float(offset)

    def stiffness_range(self, axis: int) -> tuple[float, float] | None:
        return None

    def covers(self, axis: int) -> bool:
        return True

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "relation": "offset_i = wrench_i / K_i (per K-frame axis)"}


class CalibrationError(ValueError):
    """A calibration table that cannot be used; the message names the file, line and problem."""

    def __init__(self, source: str, what: str, line: int | None = None):
        self.source, self.line, self.what = source, line, what
        where = f"{source}, line {line}" if line is not None else source
        super().__init__(f"{where}: {what}")


@dataclass(frozen=True)
class _Curve:
    """One calibrated stiffness level: force as a piecewise-linear increasing function of the
    offset through the origin."""

    stiffness: float
    offsets: np.ndarray
    forces: np.ndarray

    def force(self, d: float, extrapolate: bool) -> float:
        if d <= self.offsets[-1] + 1e-15:
            return float(np.interp(d, self.offsets, self.forces))
        if not extrapolate:
            raise ValueError("offset")
        slope = (self.forces[-1] - self.forces[-2]) / (self.offsets[-1] - self.offsets[-2])
        return float(self.forces[-1] + slope * (d - self.offsets[-1]))


_COLUMNS = ("stiffness", "offset", "force")


class CalibrationTable:
    """A measured offset-force relation, interpolated (see ``docs/execution.md``).

    Rows are ``(stiffness, offset, force)`` with an optional ``axis`` (one of :data:`AXES`,
    ``translational`` or ``rotational``; a table without the column calibrates the translational
    axes, as the paper's measurement along z). Rows with the same axis and stiffness form one
    curve: ``force(offset)``, piecewise linear through its points and the origin, strictly
    increasing. Between two calibrated stiffness levels ``K_a < K < K_b`` the force is the linear
    blend ``(1 - t) F_a(d) + t F_b(d)``, ``t = (K - K_a) / (K_b - K_a)``; the offset for a wrench
    inverts that blend exactly. Magnitudes only: ``F(-d) = -F(d)``. Stiffness outside the
    calibrated range, or a wrench beyond the largest calibrated force (unless ``extrapolate``), is
    an error. Axes the table does not cover use ``fallback`` (the linear model).
    """

    name = "calibration"

    def __init__(self, curves: Mapping[int, Sequence[_Curve]], source: str = "<table>",
                 extrapolate: bool = False, fallback: OffsetModel | None = None):
        self.curves = {a: sorted(c, key=lambda cv: cv.stiffness) for a, c in curves.items()}
        self.source = source
        self.extrapolate = extrapolate
        self.fallback = fallback or LinearOffsetModel()

    # construction and validation -------------------------------------------------------------

    @classmethod
    def from_csv(cls, path: str | Path, extrapolate: bool = False) -> CalibrationTable:
        """Read and validate a CSV table (header ``stiffness,offset,force[,axis]``; ``#``
        comments and blank lines are skipped)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise CalibrationError(str(path), "file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise CalibrationError(str(path), f"cannot read the file ({exc})") from None
        return cls.from_text(text, str(path), extrapolate)

    @classmethod
    def from_text(cls, text: str, source: str = "<text>",
                  extrapolate: bool = False) -> CalibrationTable:
        lines = [(i + 1, line) for i, line in enumerate(text.splitlines())
                 if line.strip() and not line.lstrip().startswith("#")]
        if not lines:
            raise CalibrationError(source, "empty table: expected a header line "
                                           "'stiffness,offset,force' (optionally ',axis') and rows")
        header_line, header = lines[0]
        names = [h.strip().lower() for h in next(csv.reader([header]))]
        missing = [c for c in _COLUMNS if c not in names]
        if missing:
            raise CalibrationError(source, f"header {header.strip()!r} lacks column(s) "
                                   f"{', '.join(missing)}: expected 'stiffness,offset,force' "
                                   "(optionally ',axis')", header_line)
        unknown = [n for n in names if n not in (*_COLUMNS, "axis")]
        if unknown:
            raise CalibrationError(source, f"unknown column(s) {', '.join(map(repr, unknown))}: "
                                   "expected stiffness, offset, force and optionally axis",
                                   header_line)
        if len(set(names)) != len(names):
            raise CalibrationError(source, "a column appears twice in the header", header_line)
        rows = []
        for number, line in lines[1:]:
            cells = [c.strip() for c in next(csv.reader([line]))]
            if len(cells) != len(names):
                raise CalibrationError(source, f"expected {len(names)} values "
                                       f"({', '.join(names)}), got {len(cells)}", number)
            rows.append((number, dict(zip(names, cells, strict=True))))
        return cls.from_rows(rows, source, extrapolate)

    @classmethod
    def from_rows(cls, rows: Iterable[tuple[int | None, Mapping[str, Any]]] | Iterable[Mapping],
                  source: str = "<rows>", extrapolate: bool = False) -> CalibrationTable:
        """Build from rows: mappings with ``stiffness, offset, force`` (and ``axis``), or
        ``(line number, mapping)`` pairs."""
        levels: dict[tuple[int, float], list[tuple[float, float, int | None]]] = {}
        count = 0
        for item in rows:
            number, row = item if isinstance(item, tuple) else (None, item)
            count += 1
            values = {}
            for col in _COLUMNS:
                raw = row.get(col)
                try:
                    v = float(raw)
                except (TypeError, ValueError):
                    raise CalibrationError(source, f"{col}: expected a number, got {raw!r}",
                                           number) from None
                if not math.isfinite(v):
                    raise CalibrationError(source, f"{col}: expected a finite number, got {raw!r}",
                                           number)
                values[col] = v
            if values["stiffness"] <= 0:
                raise CalibrationError(source, f"stiffness: expected a number > 0, got "
                                       f"{values['stiffness']:g}", number)
            for col in ("offset", "force"):
                if values[col] < 0:
                    raise CalibrationError(source, f"{col}: expected a magnitude >= 0 (the "
                                           "relation is applied symmetrically), got "
                                           f"{values[col]:g}", number)
            axis_text = str(row.get("axis") or "translational").strip().lower()
            if axis_text in GROUPS:
                axes = GROUPS[axis_text]
            elif axis_text in AXES:
                axes = (AXES.index(axis_text),)
            else:
                raise CalibrationError(source, f"axis: expected one of {', '.join(AXES)}, "
                                       f"translational or rotational, got {axis_text!r}", number)
            for a in axes:
                levels.setdefault((a, values["stiffness"]), []).append(
                    (values["offset"], values["force"], number))
        if count == 0:
            raise CalibrationError(source, "no data rows after the header")
        curves: dict[int, list[_Curve]] = {}
        for (axis, k), points in levels.items():
            # a single-axis row overrides its group's rows at the same stiffness
            curves.setdefault(axis, []).append(_curve(source, AXES[axis], k, points))
        return cls(curves, source, extrapolate)

    # the model -------------------------------------------------------------------------------

    def covers(self, axis: int) -> bool:
        return axis in self.curves

    def stiffness_range(self, axis: int) -> tuple[float, float] | None:
        if axis not in self.curves:
            return None
        ks = [c.stiffness for c in self.curves[axis]]
        return min(ks), max(ks)

    def _bracket(self, axis: int, stiffness: float) -> tuple[_Curve, _Curve, float]:
        curves = self.curves[axis]
        lo, hi = curves[0].stiffness, curves[-1].stiffness
        if not (lo * (1 - 1e-9) <= stiffness <= hi * (1 + 1e-9)):
            raise CalibrationError(self.source, f"stiffness {stiffness:g} for axis {AXES[axis]} "
                                   f"is outside the calibrated range [{lo:g}, {hi:g}]")
        for a, b in zip(curves, curves[1:], strict=False):
            if a.stiffness <= stiffness <= b.stiffness:
                t = (stiffness - a.stiffness) / (b.stiffness - a.stiffness)
                return a, b, float(t)
        c = min(curves, key=lambda cv: abs(cv.stiffness - stiffness))
        return c, c, 0.0

    def wrench(self, axis: int, stiffness: float, offset: float) -> float:
        if axis not in self.curves:
            return self.fallback.wrench(axis, stiffness, offset)
        a, b, t = self._bracket(axis, stiffness)
        d = abs(float(offset))
        try:
            f = (1 - t) * a.force(d, self.extrapolate) + t * b.force(d, self.extrapolate)
        except ValueError:
            top = min(a.offsets[-1], b.offsets[-1])
            raise CalibrationError(self.source, f"offset {d:g} for axis {AXES[axis]} exceeds "
                                   f"the calibrated offsets (up to {top:g}) at stiffness "
                                   f"{stiffness:g}") from None
        return math.copysign(f, offset) if d > 0 else 0.0

    def offset(self, axis: int, stiffness: float, wrench: float) -> float:
        if axis not in self.curves:
            return self.fallback.offset(axis, stiffness, wrench)
        a, b, t = self._bracket(axis, stiffness)
        target = abs(float(wrench))
        if target == 0.0:
            return 0.0
        ds = np.union1d(a.offsets, b.offsets)
        ds = ds[ds <= min(a.offsets[-1], b.offsets[-1]) + 1e-15]
        fs = (1 - t) * np.interp(ds, a.offsets, a.forces) + t * np.interp(ds, b.offsets, b.forces)
        if target <= fs[-1] + 1e-12:
            d = float(np.interp(target, fs, ds))
        elif self.extrapolate:
            # beyond the table: both curves continue with their last slopes, so does the blend
            d_top = ds[-1]
            slope = ((1 - t) * _end_slope(a) + t * _end_slope(b))
            d = float(d_top + (target - fs[-1]) / slope)
        else:
            raise CalibrationError(self.source, f"wrench {target:g} for axis {AXES[axis]} "
                                   f"exceeds the calibrated range (up to {fs[-1]:g} at "
                                   f"stiffness {stiffness:g}); add measurements, lower the "
                                   "wrench or allow extrapolation")
        return math.copysign(d, wrench)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "source": self.source, "extrapolate": self.extrapolate,
                "axes": {AXES[a]: [{"stiffness": c.stiffness, "offsets": c.offsets.tolist(),
                                    "forces": c.forces.tolist()} for c in cs]
                         for a, cs in sorted(self.curves.items())},
                "fallback": self.fallback.describe(),
                "relation": "per-stiffness piecewise-linear force(offset) through the origin, "
                            "blended linearly in stiffness, inverted exactly; odd in the sign"}


def _end_slope(c: _Curve) -> float:
    return float((c.forces[-1] - c.forces[-2]) / (c.offsets[-1] - c.offsets[-2]))


def _curve(source: str, axis: str, k: float,
           points: list[tuple[float, float, int | None]]) -> _Curve:
    pts = sorted(points)
    for (d0, _f0, n0), (d1, _f1, n1) in zip(pts, pts[1:], strict=False):
        if abs(d1 - d0) <= 1e-15:
            raise CalibrationError(source, f"axis {axis}, stiffness {k:g}: offset {d0:g} appears "
                                   f"twice (lines {n0} and {n1}); average repeated runs first",
                                   n1)
    if pts[0][0] == 0.0:
        if pts[0][1] != 0.0:
            raise CalibrationError(source, f"axis {axis}, stiffness {k:g}: force at offset 0 "
                                   f"must be 0, got {pts[0][1]:g}", pts[0][2])
    else:
        pts = [(0.0, 0.0, None), *pts]
    if len(pts) < 3:
        raise CalibrationError(source, f"axis {axis}, stiffness {k:g}: expected at least two "
                               f"measurements (offset > 0), got {len(pts) - 1}", pts[-1][2])
    for (d0, f0, _n0), (d1, f1, n1) in zip(pts, pts[1:], strict=False):
        if not f1 > f0:
            raise CalibrationError(source, f"axis {axis}, stiffness {k:g}: force must increase "
                                   f"with the offset, but {f1:g} at offset {d1:g} is not above "
                                   f"{f0:g} at offset {d0:g}", n1)
    return _Curve(k, np.array([p[0] for p in pts]), np.array([p[1] for p in pts]))


# --- stiffness -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class StiffnessPolicy:
    """How the per-axis stiffness of an operation is chosen.

    A loaded axis (``|w_i| > 0``) gets ``K_i = |w_i| / min_offset`` clipped to the controller's
    range: the offset is then at least ``min_offset`` (2 cm, 0.1 rad), so a contact located
    ``delta`` off the plan changes the force by at most ``delta / min_offset`` (25 % for the
    robustness model's 5 mm), and at most the stiffest setting. An unloaded axis gets the
    compliant ``hold`` stiffness, so a pose error there adds little wrench. ``fixed`` overrides
    everything with six values. With a calibration table the result is clipped to the table's
    calibrated stiffness range of that axis.
    """

    min_offset: tuple[float, float] = (0.02, 0.1)
    translational: tuple[float, float] = (100.0, 3000.0)
    rotational: tuple[float, float] = (5.0, 300.0)
    hold: tuple[float, float] = (200.0, 10.0)
    fixed: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.fixed is not None:
            if len(self.fixed) != 6 or not all(math.isfinite(k) and k > 0 for k in self.fixed):
                raise ValueError(f"fixed stiffness: expected 6 positive numbers "
                                 f"(x y z rx ry rz), got {self.fixed!r}")

    def choose(self, wrench: Sequence[float], model: OffsetModel) -> np.ndarray:
        if self.fixed is not None:
            return np.array(self.fixed, float)
        K = np.zeros(6)
        for i, w in enumerate(wrench):
            rot = i >= 3
            lo, hi = self.rotational if rot else self.translational
            if abs(w) <= 1e-6:
                k = self.hold[1 if rot else 0]
            else:
                k = min(max(abs(w) / self.min_offset[1 if rot else 0], lo), hi)
            rng = model.stiffness_range(i)
            if rng is not None:
                k = min(max(k, rng[0]), rng[1])
            K[i] = k
        return K

    def describe(self) -> dict[str, Any]:
        if self.fixed is not None:
            return {"fixed": list(self.fixed)}
        return {"min_offset": list(self.min_offset), "translational_range": list(
            self.translational), "rotational_range": list(self.rotational),
                "hold": list(self.hold),
                "rule": "loaded axis: K = clip(|w| / min_offset, range); unloaded axis: hold"}


@dataclass(frozen=True)
class ExecutionModel:
    """Every choice of the export: the offset model, the stiffness policy, the phase timings and
    guard thresholds (defaults documented in ``docs/execution.md``)."""

    offsets: OffsetModel = field(default_factory=LinearOffsetModel)
    stiffness: StiffnessPolicy = field(default_factory=StiffnessPolicy)
    approach_distance: float = 0.03  # m along the task frame's +z, before contact
    overtravel: float = 0.01  # m past the contact the guarded move may go
    approach_speed: float = 0.02  # m/s of the guarded move
    contact_force: float = 3.0  # N: the guard (at most half the planned push)
    ramp_time: float = 1.0  # s from the contact pose to the offset target (and back)
    hold_time: float = 2.0  # s at the offset target
    release_force: float = 1.0  # N: contact counts as broken below this
    wrench_tolerance: float = 0.25  # relative, monitored during the hold
    drift_tolerance: tuple[float, float] = (0.005, 0.05)  # m, rad: abort if the hand drifts
    joint_speed: float = 0.5  # rad/s, peak joint speed of the quintic time scaling
    min_motion_time: float = 1.0  # s per motion segment
    motion_samples: int = 20  # points per joint-trajectory segment
    gripper_speed: float = 0.05  # m/s
    gripper_epsilon: float = 0.005  # m: width tolerance of a grasp

    def describe(self) -> dict[str, Any]:
        return {"offset_model": self.offsets.describe(), "stiffness": self.stiffness.describe(),
                "damping": "D_i = 2 sqrt(K_i)",
                "approach_distance": self.approach_distance, "overtravel": self.overtravel,
                "approach_speed": self.approach_speed, "contact_force": self.contact_force,
                "ramp_time": self.ramp_time, "hold_time": self.hold_time,
                "release_force": self.release_force, "wrench_tolerance": self.wrench_tolerance,
                "drift_tolerance": list(self.drift_tolerance), "joint_speed": self.joint_speed,
                "min_motion_time": self.min_motion_time}


def model_for_problem(problem: Problem, calibration: str | Path | None = None,
                      **overrides: Any) -> ExecutionModel:
    """The problem's execution model: ``calibration`` (a CSV path, or ``"linear"``), else a
    ``<problem stem>.offsets.csv`` next to the problem file if there is one, else linear."""
    offsets: OffsetModel = LinearOffsetModel()
    if calibration is not None and str(calibration) != "linear":
        offsets = CalibrationTable.from_csv(calibration)
    elif calibration is None and problem.source:
        side = Path(problem.source).with_suffix(".offsets.csv")
        if side.is_file():
            offsets = CalibrationTable.from_csv(side)
    return replace(ExecutionModel(offsets=offsets), **overrides)


# --- poses ---------------------------------------------------------------------------------------


def offset_target(T_K: np.ndarray, offset: Sequence[float]) -> np.ndarray:
    """The K frame moved by ``offset[:3]`` along its own axes and rotated by the rotation vector
    ``offset[3:]`` (K axes) about its own origin."""
    d = np.asarray(offset, float)
    return T_K @ homogeneous(pin.exp3(d[3:]), d[:3])


def pose_error(T: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """``[p_target - p, log(R_target R^T)]`` in the axes of ``T`` (the inverse of
    :func:`offset_target` for ``T`` the K frame): what a linear spring of the K frame sees."""
    R = T[:3, :3]
    dp = R.T @ (T_target[:3, 3] - T[:3, 3])
    dr = pin.log3(R.T @ T_target[:3, :3])
    return np.concatenate([dp, dr])


def _wrench_world(T: np.ndarray, w_local: np.ndarray) -> np.ndarray:
    """A wrench in frame ``T`` (about its origin) as a world wrench about the world origin."""
    R, p = T[:3, :3], T[:3, 3]
    f = R @ w_local[:3]
    return np.concatenate([f, R @ w_local[3:] + np.cross(p, f)])


# --- the operations ------------------------------------------------------------------------------


@dataclass
class Phase:
    """One setpoint of the sequence: the target pose, for how long, and when it ends."""

    name: str
    target_K: np.ndarray  # world pose of the K-frame target
    target_tcp: np.ndarray  # world pose of the TCP target
    duration: float
    wrench_K: np.ndarray  # the wrench expected at the end of the phase (K frame)
    guard: dict[str, Any]
    gripper: dict[str, Any] | None = None


@dataclass
class OperationSetpoints:
    """The impedance program of one forceful operation (or a press that fixtures)."""

    index: int
    kind: str  # "operation" or "press"
    operation: str
    keyframe: int
    action: str
    robot: str
    interface: str  # "contact", "grasp" or "tool"
    T_tcp: np.ndarray  # world pose of the TCP at the keyframe (in contact)
    T_K: np.ndarray  # world pose of the K frame (task frame) at the keyframe
    base: np.ndarray  # world pose of the robot base
    wrench_K: np.ndarray  # the exerted wrench (certificate), K frame
    stiffness: np.ndarray
    damping: np.ndarray
    offset: np.ndarray
    model_axes: list[str]
    phases: list[Phase]
    load: dict[str, Any] | None = None
    keeps_contact: bool = False
    q_contact: np.ndarray | None = None
    q_approach: np.ndarray | None = None
    approach_residual: float = 0.0
    part: str | None = None
    T_flange: np.ndarray | None = None  # world pose of panda_link8 at the keyframe

    @property
    def ee_T_K(self) -> np.ndarray:
        return inverse(self.T_tcp) @ self.T_K

    @property
    def target(self) -> np.ndarray:
        """World pose of the K-frame offset target."""
        return offset_target(self.T_K, self.offset)

    def reproduced_wrench(self, model: OffsetModel) -> np.ndarray:
        """The wrench ``model`` predicts at the offset target (a spring blocked at the contact)."""
        e = pose_error(self.T_K, self.target)
        return np.array([model.wrench(i, self.stiffness[i], e[i]) for i in range(6)])

    def matrices_base(self) -> tuple[np.ndarray, np.ndarray]:
        """6x6 stiffness and damping in the robot base axes (a base-frame impedance controller,
        e.g. franka_ros' example, whose pose error is taken at the K frame)."""
        R = self.base[:3, :3].T @ self.T_K[:3, :3]
        out = []
        for diag in (self.stiffness, self.damping):
            M = np.zeros((6, 6))
            M[:3, :3] = R @ np.diag(diag[:3]) @ R.T
            M[3:, 3:] = R @ np.diag(diag[3:]) @ R.T
            out.append(M)
        return out[0], out[1]

    def to_dict(self, model: OffsetModel, t0: float | None = None) -> dict[str, Any]:
        base_inv = inverse(self.base)
        Kb, Db = self.matrices_base()
        phases = []
        t = t0
        for ph in self.phases:
            entry = {"phase": ph.name, "duration": ph.duration,
                     "target_tcp_base": pose_to_list(base_inv @ ph.target_tcp),
                     "target_tcp_world": pose_to_list(ph.target_tcp),
                     "target_K_world": pose_to_list(ph.target_K),
                     "expected_wrench_K": ph.wrench_K.tolist(), "guard": ph.guard}
            if ph.gripper is not None:
                entry["gripper"] = ph.gripper
            if t is not None:
                entry["t_start"] = t
                t += ph.duration
            phases.append(entry)
        return {
            "index": self.index, "kind": self.kind, "operation": self.operation,
            "keyframe": self.keyframe, "action": self.action, "robot": self.robot,
            "interface": self.interface,
            "frames": {"tcp_contact_world": pose_to_list(self.T_tcp),
                       "tcp_contact_base": pose_to_list(base_inv @ self.T_tcp),
                       "K_world": pose_to_list(self.T_K),
                       "ee_T_K": pose_to_list(self.ee_T_K),
                       "flange_T_K": None if self.T_flange is None else pose_to_list(
                           inverse(self.T_flange) @ self.T_K),
                       "K_target_world": pose_to_list(self.target)},
            "stiffness_K": self.stiffness.tolist(), "damping_K": self.damping.tolist(),
            "stiffness_base": Kb.tolist(), "damping_base": Db.tolist(),
            "expected_wrench_K": self.wrench_K.tolist(),
            "expected_wrench_world": _wrench_world(self.T_K, self.wrench_K).tolist(),
            "offset_K": self.offset.tolist(), "offset_model": self.model_axes,
            "reproduced_wrench_K": self.reproduced_wrench(model).tolist(),
            "load": self.load, "keeps_contact": self.keeps_contact,
            "q_contact": None if self.q_contact is None else self.q_contact.tolist(),
            "q_approach": None if self.q_approach is None else self.q_approach.tolist(),
            "approach_ik_residual": self.approach_residual,
            "phases": phases,
        }


class _PlanContext:
    """Robots (plain Pinocchio), poses and attachments of a plan."""

    def __init__(self, plan: dict[str, Any], problem: Problem):
        from lgpforce.verify import PlanRobots

        if plan.get("status") != "solved":
            raise ValueError(f"the plan is {plan.get('status')!r}; only solved plans are exported")
        self.plan, self.problem = plan, problem
        self.robots = PlanRobots(plan, problem)
        self.names = [r["name"] for r in plan["robots"]]
        self.entries = {r["name"]: r for r in plan["robots"]}

    def q(self, k: int, robot: str) -> np.ndarray:
        return np.asarray(self.plan["keyframes"][k]["q"][robot], float)

    def pose(self, k: int, name: str) -> np.ndarray:
        return list_to_pose(self.plan["keyframes"][k]["objects"][name]["pose"])

    def attached(self, k: int, name: str) -> dict[str, Any]:
        return self.plan["keyframes"][k]["objects"][name]["attached"]

    def base(self, robot: str) -> np.ndarray:
        return list_to_pose(self.entries[robot]["base"])

    def tcp(self, robot: str, q: np.ndarray) -> np.ndarray:
        return self.robots.tcp(robot, q)

    def held_by(self, k: int, robot: str) -> list[str]:
        kf = self.plan["keyframes"][k]["objects"]
        return [n for n, e in kf.items()
                if e["attached"]["kind"] == "held" and e["attached"]["robot"] == robot]


def acting_robot(op: dict[str, Any]) -> str | None:
    """The robot whose joints carry the operation's exerted wrench."""
    for j in op["chain"]:
        if j["type"] == "robot_joints" and any(t.get("kind") == "exerted"
                                               for t in j["load_terms"]):
            return j["parameters"]["robot"]
    return None


def _interface(ctx: _PlanContext, op: dict[str, Any], robot: str) -> tuple[str, str | None]:
    """How the acting robot touches the acted object: ``("grasp", part)`` when it grasps a part
    of it in this action, ``("tool", tool)`` through a held tool, ``("contact", None)`` with a
    robot surface (palm, fingertips)."""
    problem = ctx.problem
    acted_root = root_object(problem, problem.task.operations[op["operation"]].object)
    k = op["keyframe"]
    for name in ctx.held_by(k, robot):
        if root_object(problem, name) != acted_root:
            return "tool", name
    for j in op["chain"]:
        if j["type"] == "grasp" and j["name"].startswith(f"{robot} "):
            body = j["parameters"].get("body")
            if body and root_object(problem, body) == acted_root:
                return "grasp", body
    return "contact", None


def _grip_width(obj_shape: Box | Cylinder, T_obj: np.ndarray, T_tcp: np.ndarray) -> float:
    """Width of an object across the fingers (the TCP's y axis)."""
    if isinstance(obj_shape, Cylinder):
        axis = T_obj[:3, 2]
        y = T_tcp[:3, 1]
        if abs(float(axis @ y)) < 0.5:
            return 2 * obj_shape.radius
        return obj_shape.height
    local = T_obj[:3, :3].T @ T_tcp[:3, 1]
    return float(np.abs(local) @ np.array(obj_shape.size))


def _ik(ctx: _PlanContext, robot: str, target_tcp: np.ndarray,
        q0: np.ndarray) -> tuple[np.ndarray, float]:
    from lgpforce.ik import solve_ik

    return solve_ik(ctx.robots.models[robot], ctx.base(robot), ctx.robots.frames[robot],
                    target_tcp, q0, restarts=1, iterations=200, tol=1e-6)


def _contact_guard(model: ExecutionModel, w: np.ndarray) -> dict[str, Any]:
    push = -float(w[2])  # exerted along -z of the K frame (into the acted surface)
    if push >= 1.0:
        return {"type": "force_above", "axis": "-z_K", "threshold": min(model.contact_force,
                                                                        0.5 * push),
                "max_travel": model.approach_distance + model.overtravel,
                "on_timeout": "abort",
                "meaning": "the force the robot exerts along -z of the K frame reaches the "
                           "threshold (contact made); abort if it has not after max_travel"}
    return {"type": "pose_reached", "tolerance": [0.002, 0.02],
            "meaning": "position-controlled approach to the contact pose (no force along the "
                       "approach axis to detect: the tool engages by shape)"}


def _phases(model: ExecutionModel, T_K: np.ndarray, ee_T_K: np.ndarray, w: np.ndarray,
            offset: np.ndarray, first: bool, last: bool, keeps_contact: bool,
            interface: str, grip: dict[str, Any] | None, prev_target: np.ndarray | None,
            prev_wrench: np.ndarray | None) -> list[Phase]:
    K_T_ee = inverse(ee_T_K)

    def tcp(TK: np.ndarray) -> np.ndarray:
        return TK @ K_T_ee

    up = T_K[:3, 2]
    T_app = T_K.copy()
    T_app[:3, 3] += model.approach_distance * up
    T_past = T_K.copy()
    T_past[:3, 3] -= model.overtravel * up
    target = offset_target(T_K, offset)
    zero = np.zeros(6)
    phases: list[Phase] = []
    if first:
        phases.append(Phase("approach", T_app, tcp(T_app), 0.0, zero,
                            {"type": "joint_trajectory_done",
                             "meaning": "the joint trajectory ends at the approach pose"}))
        travel = (model.approach_distance + model.overtravel) / model.approach_speed
        if interface == "grasp":
            guard = {"type": "pose_reached", "tolerance": [0.002, 0.02],
                     "meaning": "position-controlled move to the grasp pose, then the gripper "
                                "closes"}
            phases.append(Phase("make_contact", T_K, tcp(T_K),
                                model.approach_distance / model.approach_speed, zero, guard,
                                grip))
        else:
            guard = _contact_guard(model, w)
            goal = T_past if guard["type"] == "force_above" else T_K
            phases.append(Phase("make_contact", goal, tcp(goal),
                                travel if guard["type"] == "force_above"
                                else model.approach_distance / model.approach_speed, zero,
                                guard))
    start_w = zero if prev_wrench is None else prev_wrench
    phases.append(Phase("ramp", target, tcp(target), model.ramp_time, w,
                        {"type": "duration", "seconds": model.ramp_time,
                         "from_wrench_K": start_w.tolist(),
                         "meaning": "the target moves linearly (translation and rotation "
                                    "vector) from the previous target to the offset target"}))
    phases.append(Phase("hold", target, tcp(target), model.hold_time, w,
                        {"type": "duration", "seconds": model.hold_time,
                         "monitor": {"wrench_tolerance": model.wrench_tolerance,
                                     "max_drift": list(model.drift_tolerance),
                                     "on_violation": "abort: unload and retreat"},
                         "meaning": "hold the offset target; the measured wrench should stay "
                                    "within the tolerance of the expected one and the hand "
                                    "within max_drift of the contact pose"}))
    if last:
        phases.append(Phase("unload", T_K, tcp(T_K), model.ramp_time, zero,
                            {"type": "duration", "seconds": model.ramp_time,
                             "meaning": "the target returns to the contact pose"}))
        if not keeps_contact:
            release = None
            if interface == "grasp":
                release = {"command": "open", "width": 0.08, "speed": model.gripper_speed}
            phases.append(Phase("retreat", T_app, tcp(T_app),
                                model.approach_distance / model.approach_speed, zero,
                                {"type": "force_below", "threshold": model.release_force,
                                 "meaning": "the contact is broken once the measured force "
                                            "falls below the threshold; then back to the "
                                            "approach pose"}, release))
    return phases


def setpoints(plan: dict[str, Any], problem: Problem,
              model: ExecutionModel | None = None) -> list[OperationSetpoints]:
    """The impedance program of every forceful operation of a solved plan, in plan order."""
    model = model or ExecutionModel()
    ctx = _PlanContext(plan, problem)
    ops = plan.get("forceful_operations", [])
    out: list[OperationSetpoints] = []
    by_key: dict[tuple[int, str], list[int]] = {}
    for i, op in enumerate(ops):
        robot = acting_robot(op)
        if robot is None:
            raise ValueError(f"forceful operation {i} ({op['action']}): no robot joints carry "
                             "its exerted wrench")
        by_key.setdefault((op["keyframe"], robot), []).append(i)
    n_kf = len(plan["keyframes"])
    for i, op in enumerate(ops):
        robot = acting_robot(op)
        assert robot is not None
        k = op["keyframe"]
        group = by_key[(k, robot)]
        first, last = group[0] == i, group[-1] == i
        q = ctx.q(k, robot)
        T_tcp = ctx.tcp(robot, q)
        T_K = list_to_pose(op["task_frame"])
        w = np.asarray(op["exerted_wrench_local"], float)
        K = model.stiffness.choose(w, model.offsets)
        D = 2.0 * np.sqrt(K)
        offset = np.array([model.offsets.offset(a, K[a], w[a]) for a in range(6)])
        axes = ["calibration" if ctx_covers(model, a) else "linear" for a in range(6)]
        interface, part = _interface(ctx, op, robot)
        keeps = False
        if k + 1 < n_kf:
            held_next = ctx.held_by(k + 1, robot)
            if interface == "grasp" and part in held_next:
                keeps = True
        grip = None
        if interface == "grasp" and part is not None:
            width = _grip_width(problem.object(part).shape, ctx.pose(k, part), T_tcp)
            grip = {"command": "grasp", "object": part, "width": width,
                    "force_per_pad": problem.robot(robot).grasp.normal_force,
                    "speed": model.gripper_speed, "epsilon": model.gripper_epsilon}
        load = None
        if interface == "tool" and part is not None:
            obj = problem.object(part)
            T_obj = ctx.pose(k, part)
            com_w = T_obj[:3, :3] @ obj.centre_of_mass() + T_obj[:3, 3]
            flange = ctx.robots.frame(robot, q, "panda_link8")
            load = {"object": part, "mass": obj.mass,
                    "com_in_tcp": (inverse(T_tcp) @ np.append(com_w, 1.0))[:3].tolist(),
                    "com_in_flange": (inverse(flange) @ np.append(com_w, 1.0))[:3].tolist(),
                    "meaning": "set as the controller's end-effector load (Franka setLoad) so "
                               "the tool's weight is compensated; the offset then produces the "
                               "contact wrench alone"}
        prev = out[-1] if (not first and out) else None
        phases = _phases(model, T_K, inverse(T_tcp) @ T_K, w, offset, first, last, keeps,
                         interface, grip, prev.target if prev else None,
                         prev.wrench_K if prev else None)
        entry = OperationSetpoints(i, "operation", op["operation"], k, op["action"], robot,
                                   interface, T_tcp, T_K, ctx.base(robot), w, K, D, offset,
                                   axes, phases, load, keeps, q, part=part)
        entry.T_flange = ctx.robots.frame(robot, q, "panda_link8")
        if first:
            T_app = phases[0].target_tcp
            q_app, res = _ik(ctx, robot, T_app, q)
            entry.q_approach, entry.approach_residual = q_app, float(res)
        out.append(entry)
    out += _press_programs(ctx, model, len(ops))
    return out


def _press_programs(ctx: _PlanContext, model: ExecutionModel,
                    first_index: int) -> list[OperationSetpoints]:
    """Robots that fixture by pressing (``pushin_rcontact`` / ``pushin_tool``): the press is a
    load term of the later forceful operations (force, point); its program starts at the
    pushin keyframe (approach, guarded contact, ramp, hold until the pushout keyframe) and the
    pushout keyframe unloads and retreats."""
    plan = ctx.plan
    presses: dict[str, dict[str, Any]] = {}
    for op in plan.get("forceful_operations", []):
        for j in op["chain"]:
            for term in j.get("load_terms", []):
                if term.get("kind") == "press":
                    presses.setdefault(term["robot"], term)
    out = []
    actions = plan["skeleton"]
    for robot, term in presses.items():
        k_in = next((i + 1 for i, a in enumerate(actions)
                     if a["action"].startswith("pushin") and robot in a["args"].values()), None)
        if k_in is None:
            continue
        k_out = next((i + 1 for i, a in enumerate(actions) if i + 1 > k_in
                      and a["action"].startswith("pushout") and robot in a["args"].values()),
                     None)
        q = ctx.q(k_in, robot)
        T_tcp = ctx.tcp(robot, q)
        T_K = homogeneous(np.eye(3), np.asarray(term["point"], float))  # z up at the point
        w = np.array([0.0, 0.0, -float(term["force"]), 0.0, 0.0, 0.0])
        K = model.stiffness.choose(w, model.offsets)
        offset = np.array([model.offsets.offset(a, K[a], w[a]) for a in range(6)])
        phases = _phases(model, T_K, inverse(T_tcp) @ T_K, w, offset, True, False, False,
                         "contact", None, None, None)
        phases[-1].guard = dict(phases[-1].guard, type="until_keyframe",
                                keyframe=k_out if k_out is not None else len(plan["keyframes"]),
                                meaning="hold the press until the pushout action (the other "
                                        "operations run meanwhile)")
        phases[-1].duration = 0.0
        index = first_index + len(out)
        entry = OperationSetpoints(index, "press", "press", k_in,
                                   plan["keyframes"][k_in]["action"], robot, "contact", T_tcp,
                                   T_K, ctx.base(robot), w, K, 2.0 * np.sqrt(K), offset,
                                   ["linear" if not ctx_covers(model, a) else "calibration"
                                    for a in range(6)], phases, keeps_contact=True, q_contact=q)
        q_app, res = _ik(ctx, robot, phases[0].target_tcp, q)
        entry.q_approach, entry.approach_residual = q_app, float(res)
        entry.T_flange = ctx.robots.frame(robot, q, "panda_link8")
        out.append(entry)
        if k_out is not None:
            release = _phases(model, T_K, inverse(T_tcp) @ T_K, w, offset, False, True, False,
                              "contact", None, None, None)[2:]  # unload, retreat
            rel = OperationSetpoints(index + 1, "press_release", "press", k_out,
                                     plan["keyframes"][k_out]["action"], robot, "contact",
                                     T_tcp, T_K, ctx.base(robot), np.zeros(6), K,
                                     2.0 * np.sqrt(K), np.zeros(6), entry.model_axes, release,
                                     q_contact=q)
            rel.q_approach, rel.approach_residual = q_app, float(res)
            out.append(rel)
    return out


def ctx_covers(model: ExecutionModel, axis: int) -> bool:
    """Whether the model's offset relation on ``axis`` comes from a calibration table."""
    return model.offsets.name == "calibration" and bool(
        getattr(model.offsets, "covers", lambda _a: False)(axis))


# --- joint trajectories --------------------------------------------------------------------------


def transit_path(plan: dict[str, Any], robot: str, keyframe: int, q_from: np.ndarray,
                 q_to: np.ndarray, samples: int) -> np.ndarray:
    """Joint path (``samples x 7``, geometric, untimed) of ``robot`` from ``q_from`` to ``q_to``
    for the transit into ``keyframe``. **The one place to swap in a path optimiser**: when the
    certificate's ``trajectory`` carries optimised ``segments`` (``lgpforce.path``), the transit
    segment into ``keyframe`` is used, its end blended onto ``q_to`` (the approach pose of a
    forceful keyframe lies 3 cm before the keyframe) and its start onto ``q_from``; otherwise the
    straight line in joint space between the keyframes."""
    q_from, q_to = np.asarray(q_from, float), np.asarray(q_to, float)
    traj = plan.get("trajectory") or {}
    dense = None
    for seg in traj.get("segments", []) or []:
        if seg.get("kind") == "transit" and seg.get("to") == keyframe and "samples" in seg:
            Q = np.asarray(traj["robots"][robot], float)[seg["samples"]]
            if len(Q) >= 2:
                dense = Q
            break
    s = np.linspace(0.0, 1.0, samples)
    if dense is None:
        return q_from[None, :] + s[:, None] * (q_to - q_from)[None, :]
    u = np.linspace(0.0, 1.0, len(dense))
    Q = np.stack([np.interp(s, u, dense[:, j]) for j in range(dense.shape[1])], axis=1)
    # blend the ends onto the requested endpoints (identical when they already match)
    Q += (1 - s)[:, None] * (q_from - Q[0])[None, :] + s[:, None] * (q_to - Q[-1])[None, :]
    return Q


def _quintic(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = 30 * tau**2 - 60 * tau**3 + 30 * tau**4
    return s, ds


def _timed(path: np.ndarray, model: ExecutionModel) -> tuple[float, np.ndarray, np.ndarray,
                                                             np.ndarray]:
    """Time a geometric path with a quintic scaling of its arc parameter: zero velocity at both
    ends, the peak joint speed at most ``joint_speed``."""
    steps = np.abs(np.diff(path, axis=0))
    length = float(np.max(np.sum(steps, axis=0))) if len(path) > 1 else 0.0
    duration = max(model.min_motion_time, 1.875 * length / model.joint_speed)
    n = len(path)
    tau = np.linspace(0.0, 1.0, n)
    s, ds = _quintic(tau)
    u = np.linspace(0.0, 1.0, n)
    q = np.stack([np.interp(s, u, path[:, j]) for j in range(path.shape[1])], axis=1)
    dq_du = np.gradient(path, u, axis=0) if n > 1 else np.zeros_like(path)
    dq_du_at = np.stack([np.interp(s, u, dq_du[:, j]) for j in range(path.shape[1])], axis=1)
    qd = dq_du_at * (ds / duration)[:, None]
    return duration, tau * duration, q, qd


@dataclass
class Timeline:
    """The execution as a time-ordered list of segments plus per-robot joint trajectories."""

    segments: list[dict[str, Any]]
    trajectories: dict[str, list[dict[str, Any]]]
    operations: list[OperationSetpoints]
    duration: float


def timeline(plan: dict[str, Any], problem: Problem,
             model: ExecutionModel | None = None) -> Timeline:
    """Segments in order: joint motions (all robots move together, the others hold), gripper
    commands at picks and places, and the impedance program of each forceful keyframe."""
    model = model or ExecutionModel()
    ctx = _PlanContext(plan, problem)
    ops = setpoints(plan, problem, model)
    kfs = plan["keyframes"]
    current = {r: ctx.q(0, r) for r in ctx.names}
    t = 0.0
    segments: list[dict[str, Any]] = []
    traj: dict[str, list[dict[str, Any]]] = {r: [{"time_from_start": 0.0, "positions":
                                                  current[r].tolist(),
                                                  "velocities": [0.0] * 7}] for r in ctx.names}
    gripper_on: dict[str, str | None] = {r: (ctx.held_by(0, r) or [None])[0] for r in ctx.names}
    for k in range(1, len(kfs)):
        k_ops = [o for o in ops if o.keyframe == k]
        target = {r: ctx.q(k, r) for r in ctx.names}
        for o in k_ops:
            if o.kind == "press_release":
                target[o.robot] = current[o.robot]  # still pressing: release in place
            elif o.q_approach is not None and o.approach_residual < 1e-4:
                target[o.robot] = o.q_approach
        moving = [r for r in ctx.names if np.max(np.abs(target[r] - current[r])) > 1e-9]
        if moving:
            paths = {r: transit_path(plan, r, k, current[r], target[r], model.motion_samples)
                     for r in moving}
            timed = {r: _timed(p, model) for r, p in paths.items()}
            duration = max(v[0] for v in timed.values())
            seg = {"kind": "joint_trajectory", "keyframe": k, "action": kfs[k]["action"],
                   "t_start": t, "t_end": t + duration, "robots": {}}
            for r in moving:
                _d, _ts, q, qd = timed[r]
                # stretch every robot's motion over the common duration
                ts = np.linspace(0.0, duration, len(q))
                qd = qd * (timed[r][0] / duration)
                pts = [{"time_from_start": float(t + tt), "positions": qq.tolist(),
                        "velocities": vv.tolist()} for tt, qq, vv in zip(ts, q, qd, strict=True)]
                seg["robots"][r] = {"points": pts}
                traj[r].extend(pts[1:])
            segments.append(seg)
            t += duration
            current.update({r: target[r] for r in moving})
        # grasps and releases of picks and places (forceful grasps are inside their program)
        forceful_grip = {o.robot for o in k_ops if o.interface == "grasp"}
        for r in ctx.names:
            held = (ctx.held_by(k, r) or [None])[0]
            if held != gripper_on[r] and r not in forceful_grip:
                if held is None:
                    cmd = {"command": "open", "width": 0.08, "speed": model.gripper_speed}
                else:
                    shape = problem.object(held).shape
                    cmd = {"command": "grasp", "object": held,
                           "width": _grip_width(shape, ctx.pose(k, held), ctx.tcp(r, target[r])),
                           "force_per_pad": problem.robot(r).grasp.normal_force,
                           "speed": model.gripper_speed, "epsilon": model.gripper_epsilon}
                dur = 1.0
                segments.append({"kind": "gripper", "keyframe": k, "action": kfs[k]["action"],
                                 "robot": r, "t_start": t, "t_end": t + dur} | cmd)
                t += dur
                for rr in ctx.names:  # everyone holds while the gripper acts
                    traj[rr].append({"time_from_start": t, "positions": current[rr].tolist(),
                                     "velocities": [0.0] * 7, "note": "hold"})
            gripper_on[r] = held
        # the impedance programs of this keyframe, robot by robot
        for r in ctx.names:
            mine = [o for o in k_ops if o.robot == r]
            if not mine:
                continue
            for o in mine:
                seg = {"kind": "cartesian_impedance", "keyframe": k, "action": o.action,
                       "robot": r, "operation": o.index, "t_start": t}
                t += sum(ph.duration for ph in o.phases)
                seg["t_end"] = t
                segments.append(seg)
            last = mine[-1]
            end_q = last.q_contact if (last.keeps_contact or mine[0].q_approach is None
                                       or mine[0].approach_residual >= 1e-4) \
                else mine[0].q_approach
            if last.keeps_contact and last.part is not None:
                gripper_on[r] = last.part
            for rr in ctx.names:  # everyone holds while the program runs
                traj[rr].append({"time_from_start": t, "positions": (
                    end_q if rr == r else current[rr]).tolist(), "velocities": [0.0] * 7,
                    "note": "cartesian impedance" if rr == r else "hold"})
            current[r] = np.asarray(end_q, float)
    return Timeline(segments, traj, ops, t)


# --- export --------------------------------------------------------------------------------------


_CONVENTIONS = {
    "units": "SI: m, rad, s, N, N*m; stiffness N/m and N*m/rad; damping N*s/m and N*m*s/rad",
    "pose": "[x, y, z, qx, qy, qz, qw]: position then unit quaternion (scalar last)",
    "wrench": "[fx, fy, fz, tx, ty, tz], force first; *_K: in the K frame's axes about its "
              "origin; *_world: world axes about the world origin",
    "wrench_sign": "expected wrenches are what the robot exerts ON the object (the reaction on "
                   "the robot is the negative; check your force/torque estimate's sign)",
    "K_frame": "the task frame of the operation (z out of the acted surface), rigidly attached "
               "to the end effector by ee_T_K; stiffness, damping, offsets and expected "
               "wrenches are per K-frame axis",
    "impedance_law": "wrench_K = K * e - D * v, e = [R_K^T (p_target - p), log(R_K^T R_target)] "
                     "(translation, rotation vector) of the K frame; blocked at the contact the "
                     "controller exerts model.wrench(K, offset)",
    "base": "*_base poses are in the robot base frame (panda_link0 at robots.<r>.base_in_world)",
    "ee": "the end-effector frame is panda_hand_tcp (Franka's default EE with the hand)",
    "rotation_error": "rotation vector (axis * angle); controllers that use the vector part of "
                      "the error quaternion (sin(angle/2) * axis, as franka_ros' example) exert "
                      "about half the torque for the same offset: double their rotational "
                      "stiffness or see docs/execution.md",
}


def _export_doc(plan: dict[str, Any], problem: Problem, model: ExecutionModel) -> dict[str, Any]:
    tl = timeline(plan, problem, model)
    ctx = _PlanContext(plan, problem)
    robots = {}
    for r in ctx.names:
        q0 = ctx.q(0, r)
        flange = ctx.robots.frame(r, q0, "panda_link8")
        robots[r] = {"joint_names": ctx.entries[r]["joint_names"],
                     "base_in_world": ctx.entries[r]["base"],
                     "base_frame": "panda_link0", "ee_frame": ctx.entries[r]["grasp_frame"],
                     "flange_T_ee": pose_to_list(inverse(flange) @ ctx.tcp(r, q0)),
                     "torque_limits": ctx.entries[r]["torque_limits"]}
    starts = {s["operation"]: s["t_start"] for s in tl.segments
              if s["kind"] == "cartesian_impedance"}
    return {
        "format": FORMAT, "version": VERSION,
        "source": {"problem": plan["problem"]["name"], "problem_file": plan["problem"]["file"],
                   "skeleton": plan.get("skeleton_text"), "cost": plan.get("cost"),
                   "success_probability": plan.get("success_probability")},
        "conventions": _CONVENTIONS, "model": model.describe(), "robots": robots,
        "duration": tl.duration, "segments": tl.segments,
        "joint_trajectories": {r: {"joint_names": robots[r]["joint_names"], "points": pts}
                               for r, pts in tl.trajectories.items()},
        "operations": [o.to_dict(model.offsets, starts.get(o.index)) for o in tl.operations],
    }


_SETPOINT_COLUMNS = (
    ["operation_index", "operation", "keyframe", "robot", "interface", "phase", "t_start",
     "duration"]
    + [f"tcp_base_{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    + [f"ee_T_K_{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    + [f"K_{a}" for a in AXES] + [f"D_{a}" for a in AXES]
    + [f"wrench_K_{c}" for c in ("fx", "fy", "fz", "tx", "ty", "tz")]
    + ["guard", "guard_threshold", "gripper", "gripper_width", "gripper_force_per_pad"])


def _csv_files(doc: dict[str, Any]) -> dict[str, str]:
    joints = io.StringIO()
    w = csv.writer(joints, lineterminator="\n")
    w.writerow(["robot", "time_from_start"] + [f"q{i + 1}" for i in range(7)]
               + [f"qd{i + 1}" for i in range(7)])
    for r, tr in doc["joint_trajectories"].items():
        for p in tr["points"]:
            w.writerow([r, f"{p['time_from_start']:.6f}"] + [f"{v:.9f}" for v in p["positions"]]
                       + [f"{v:.9f}" for v in p["velocities"]])
    sp = io.StringIO()
    w = csv.writer(sp, lineterminator="\n")
    w.writerow(_SETPOINT_COLUMNS)
    for op in doc["operations"]:
        for ph in op["phases"]:
            g = ph["guard"]
            grip = ph.get("gripper") or {}
            w.writerow([op["index"], op["operation"], op["keyframe"], op["robot"],
                        op["interface"], ph["phase"], f"{ph.get('t_start', 0.0):.6f}",
                        f"{ph['duration']:.6f}"]
                       + [f"{v:.9f}" for v in ph["target_tcp_base"]]
                       + [f"{v:.9f}" for v in op["frames"]["ee_T_K"]]
                       + [f"{v:.6g}" for v in op["stiffness_K"]]
                       + [f"{v:.6g}" for v in op["damping_K"]]
                       + [f"{v:.9g}" for v in ph["expected_wrench_K"]]
                       + [g["type"], g.get("threshold", g.get("seconds", "")),
                          grip.get("command", ""), grip.get("width", ""),
                          grip.get("force_per_pad", "")])
    events = io.StringIO()
    w = csv.writer(events, lineterminator="\n")
    w.writerow(["t_start", "t_end", "kind", "keyframe", "robot", "detail"])
    for s in doc["segments"]:
        if s["kind"] == "joint_trajectory":
            detail = "moving: " + " ".join(s["robots"])
            robot = ""
        elif s["kind"] == "gripper":
            detail = f"{s['command']} {s.get('object', '')} width {s['width']:.4f}".strip()
            robot = s["robot"]
        else:
            detail = f"operation {s['operation']}"
            robot = s["robot"]
        w.writerow([f"{s['t_start']:.6f}", f"{s['t_end']:.6f}", s["kind"], s["keyframe"], robot,
                    detail])
    return {"joints.csv": joints.getvalue(), "setpoints.csv": sp.getvalue(),
            "segments.csv": events.getvalue()}


def export(plan: dict[str, Any], problem: Problem, fmt: str = "json",
           path: str | Path | None = None, model: ExecutionModel | None = None
           ) -> dict[str, Any]:
    """The joint trajectories and impedance setpoints of a solved plan.

    ``fmt="json"`` returns the document (``docs/execution.md``) and writes it to ``path``;
    ``fmt="csv"`` returns ``{"joints.csv": text, "setpoints.csv": text, "segments.csv": text}``
    and writes ``<path stem>_joints.csv`` etc. next to ``path``.
    """
    if fmt not in ("json", "csv"):
        raise ValueError(f"format {fmt!r}: expected 'json' or 'csv'")
    model = model or model_for_problem(problem)
    doc = _export_doc(plan, problem, model)
    if fmt == "json":
        if path is not None:
            write_text(path, json.dumps(doc, indent=1) + "\n")
        return doc
    files = _csv_files(doc)
    if path is not None:
        p = Path(path)
        stem = p.with_suffix("") if p.suffix else p
        for name, text in files.items():
            write_text(f"{stem}_{name}", text)
    return files


# --- command line --------------------------------------------------------------------------------


def cmd_export(args: argparse.Namespace) -> int:
    """``lgpforce export``: exit 0 written, 2 bad input."""
    from lgpforce.cli import load_solved_plan

    loaded = load_solved_plan(args, "exported")
    if loaded is None:
        return 2
    plan, problem = loaded
    fmt = args.format or ("csv" if str(args.out).endswith(".csv") else "json")
    try:
        overrides: dict[str, Any] = {}
        if args.hold_time is not None:
            if not args.hold_time > 0:
                raise ValueError(f"--hold-time: expected seconds > 0, got {args.hold_time}")
            overrides["hold_time"] = args.hold_time
        model = model_for_problem(problem, args.calibration, **overrides)
        if args.stiffness is not None:
            model = replace(model, stiffness=StiffnessPolicy(fixed=tuple(args.stiffness)))
        doc = export(plan, problem, fmt, args.out, model)
    except CalibrationError as exc:
        print(f"error: calibration: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if fmt == "json":
        n = len(doc["operations"])
        print(f"wrote {args.out}: {n} impedance program(s), {len(doc['segments'])} segments, "
              f"{doc['duration']:.1f} s")
        for op in doc["operations"]:
            off = op["offset_K"]
            print(f"  {op['operation']} at keyframe {op['keyframe']} ({op['robot']}, "
                  f"{op['interface']}): K = {np.round(op['stiffness_K'], 1).tolist()}, offset "
                  f"{np.round(np.array(off[:3]) * 1000, 2).tolist()} mm / "
                  f"{np.round(np.degrees(off[3:]), 2).tolist()} deg")
    else:
        stem = Path(args.out).with_suffix("")
        print("wrote " + ", ".join(f"{stem}_{name}" for name in doc))
    return 0
