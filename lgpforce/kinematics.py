"""Symbolic (CasADi) forward kinematics, Jacobians and gravity torques of a Pinocchio arm.

The PyPI ``pin`` wheel has no ``pinocchio.casadi``, so :class:`ArmKinematics` walks the
Pinocchio model (joint placements, joint axes, parents, frame placements, inertias) and
builds the same quantities as CasADi SX expressions of the joint configuration ``q``.
Results agree with Pinocchio (``framesForwardKinematics``, ``getFrameJacobian`` in
``LOCAL_WORLD_ALIGNED``, ``computeGeneralizedGravity``) to round-off.

Conventions:

* ``base`` is the world placement of the model's universe frame; several robots in one
  scene are several :class:`ArmKinematics` instances with different bases.
* Jacobians are ``6 x nq`` with rows ``[linear; angular]``: the linear velocity of the
  frame origin and the angular velocity, both expressed in world axes.
* Gravity torques follow Pinocchio's sign: the torque the motors must produce to hold the
  arm still, ``tau_g = sum_i J_com,i^T (m_i * (-g_world))`` with ``g_world = [0, 0, -9.81]``.

The module also has numeric re-check helpers (:func:`numeric_frame_pose`,
:func:`numeric_frame_jacobian`, :func:`numeric_gravity`) implemented with plain Pinocchio.
"""

from __future__ import annotations

import difflib
import functools
import re
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as cs
import numpy as np
import pinocchio as pin

__all__ = [
    "GRAVITY_WORLD",
    "SUPPORTED_JOINT_TYPES",
    "ArmKinematics",
    "KinematicsError",
    "Payload",
    "numeric_frame_jacobian",
    "numeric_frame_pose",
    "numeric_gravity",
]

#: Gravity acceleration in the world frame (m/s^2).
GRAVITY_WORLD = np.array([0.0, 0.0, -9.81])
#: Entries per joint in a joint chain vector: vec(R) (column-major), then p.
CHAIN_STRIDE = 12
#: Symbolic configurations whose joint chain is kept (least recently used dropped first).
CHAIN_CACHE = 1024

_REVOLUTE_ALIGNED = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}
_PRISMATIC_ALIGNED = {"JointModelPX": 0, "JointModelPY": 1, "JointModelPZ": 2}
_REVOLUTE_UNALIGNED = "JointModelRevoluteUnaligned"
_PRISMATIC_UNALIGNED = "JointModelPrismaticUnaligned"

#: Pinocchio joint types :class:`ArmKinematics` accepts (all 1-DoF with nq == nv == 1).
SUPPORTED_JOINT_TYPES: tuple[str, ...] = (
    *_REVOLUTE_ALIGNED,
    _REVOLUTE_UNALIGNED,
    *_PRISMATIC_ALIGNED,
    _PRISMATIC_UNALIGNED,
)


class KinematicsError(ValueError):
    """The model, a frame name, a configuration or a payload is not usable for kinematics."""


@dataclass(frozen=True)
class Payload:
    """A point mass rigidly attached to ``frame``.

    ``com`` is the centre of mass in ``frame`` coordinates (3,). ``mass`` (kg) and ``com``
    may be numbers or CasADi expressions.
    """

    frame: str
    mass: Any
    com: Any = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class _Joint:
    kind: str  # "R" (revolute) or "P" (prismatic)
    axis: np.ndarray  # unit axis in the joint frame
    aligned: int | None  # 0/1/2 for X/Y/Z-aligned joints, None for unaligned
    idx_q: int
    parent: int
    placement: pin.SE3


def _supported_list() -> str:
    return ", ".join(name.removeprefix("JointModel") for name in SUPPORTED_JOINT_TYPES)


def _parse_joints(model: pin.Model) -> list[_Joint | None]:
    """Validate every joint of ``model`` and return its description (index 0 = universe)."""
    joints: list[_Joint | None] = [None]
    for jid in range(1, model.njoints):
        jmodel = model.joints[jid]
        kind_name = jmodel.shortname()
        name = model.names[jid]
        if kind_name in _REVOLUTE_ALIGNED or kind_name in _PRISMATIC_ALIGNED:
            aligned = _REVOLUTE_ALIGNED.get(kind_name, _PRISMATIC_ALIGNED.get(kind_name))
            axis = np.zeros(3)
            axis[aligned] = 1.0
            kind = "R" if kind_name in _REVOLUTE_ALIGNED else "P"
        elif kind_name in (_REVOLUTE_UNALIGNED, _PRISMATIC_UNALIGNED):
            aligned = None
            axis = np.array(jmodel.extract().axis, dtype=float).reshape(3)
            norm = float(np.linalg.norm(axis))
            if not np.isfinite(norm) or abs(norm - 1.0) > 1e-9:
                raise KinematicsError(
                    f"joint {name!r} ({kind_name}) has a non-unit axis {axis.tolist()}: "
                    "expected a unit axis"
                )
            kind = "R" if kind_name == _REVOLUTE_UNALIGNED else "P"
        else:
            raise KinematicsError(
                f"joint {name!r} has unsupported type {kind_name} (nq={jmodel.nq}, "
                f"nv={jmodel.nv}): supported joint types are {_supported_list()} "
                "(1-DoF revolute or prismatic; lock or remove other joints first)"
            )
        joints.append(
            _Joint(
                kind=kind,
                axis=axis,
                aligned=aligned,
                idx_q=int(jmodel.idx_q),
                parent=int(model.parents[jid]),
                placement=pin.SE3(model.jointPlacements[jid]),
            )
        )
    return joints


def _frame_id(model: pin.Model, frame: str) -> int:
    """Index of ``frame`` in ``model.frames``; :class:`KinematicsError` listing valid names."""
    if not isinstance(frame, str):
        raise KinematicsError(f"frame name must be a string, got {type(frame).__name__}")
    if model.existFrame(frame):
        return int(model.getFrameId(frame))
    names = [f.name for f in model.frames]
    close = difflib.get_close_matches(frame, names, n=3)
    bodies = [f.name for f in model.frames if f.type in (pin.BODY, pin.OP_FRAME)]
    sample = bodies[-6:] if len(bodies) > 6 else bodies
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    raise KinematicsError(
        f"unknown frame {frame!r}{hint}: expected one of the model's {len(names)} frames, "
        f"e.g. {', '.join(sample)}"
    )


_EYE3 = np.eye(3)
_ORTHO_TOL = 1e-9 + 1e-5 * _EYE3


def _as_base(base: pin.SE3 | np.ndarray | None) -> pin.SE3:
    if base is None:
        return pin.SE3.Identity()
    if isinstance(base, pin.SE3):
        se3 = pin.SE3(base)
    else:
        arr = np.asarray(base, dtype=float)
        if arr.shape != (4, 4):
            raise KinematicsError(
                f"base pose must be a pinocchio.SE3 or a 4x4 homogeneous matrix, got shape "
                f"{arr.shape}"
            )
        se3 = pin.SE3(arr[:3, :3].copy(), arr[:3, 3].copy())
    rot = se3.rotation
    # (np.allclose(rot.T @ rot, I, atol=1e-9) written out: |d| <= 1e-9 + 1e-5 |I|, a tenth of
    # the time on these 3 x 3 matrices, which every numeric FK and Jacobian call checks)
    if (
        not np.isfinite(se3.homogeneous).all()
        or not (np.abs(rot.T @ rot - _EYE3) <= _ORTHO_TOL).all()
        or np.linalg.det(rot) <= 0.0
    ):
        raise KinematicsError("base pose rotation must be a proper rotation matrix")
    return se3


def _rotation(joint: _Joint, c: cs.SX, s: cs.SX) -> cs.SX:
    """Rotation matrix of a revolute joint for cos/sin of its angle."""
    rot = cs.SX.eye(3)
    if joint.aligned is not None:
        i, j = [(1, 2), (2, 0), (0, 1)][joint.aligned]
        rot[i, i] = c
        rot[j, j] = c
        rot[i, j] = -s
        rot[j, i] = s
        return rot
    a = joint.axis
    skew = cs.DM([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return c * cs.DM.eye(3) + s * skew + (1.0 - c) * cs.DM(np.outer(a, a))


class ArmKinematics:
    """CasADi kinematics and statics of one (reduced) Pinocchio arm placed at ``base``.

    ``model`` must contain only supported 1-DoF joints (see ``SUPPORTED_JOINT_TYPES``);
    ``base`` is the world placement of the model's universe frame (default identity);
    ``gravity`` is the gravity acceleration in world coordinates.
    """

    def __init__(
        self,
        model: pin.Model,
        base: pin.SE3 | np.ndarray | None = None,
        gravity: Sequence[float] | np.ndarray = GRAVITY_WORLD,
    ) -> None:
        if not isinstance(model, pin.Model):
            raise KinematicsError(f"expected a pinocchio.Model, got {type(model).__name__}")
        self._joints = _parse_joints(model)
        if model.nq != model.nv:
            raise KinematicsError(f"model has nq={model.nq} != nv={model.nv}: expected nq == nv")
        self._model = model.copy()
        self._base = _as_base(base)
        g = np.asarray(gravity, dtype=float).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise KinematicsError(f"gravity must be a finite 3-vector, got {gravity!r}")
        self._gravity = g
        self._nq = int(model.nq)
        self._q = cs.SX.sym("q", self._nq)
        #: what every function below depends on (with each function's own part): the key
        #: under which the on-disk cache keeps them (:func:`lgpforce.tracing.stored`)
        self._key = (self._nq, self._base.homogeneous.tobytes(), self._gravity.tobytes(),
                     tuple((j.kind, j.axis.tobytes(), j.aligned, j.idx_q, j.parent,
                            j.placement.homogeneous.tobytes())
                           for j in self._joints[1:] if j is not None))
        self._chain_fun = self._stored("chain", self._build_chain_fun)
        #: the joint chain of each symbolic configuration seen (by the id of the object
        #: passed, kept alive here): every frame, Jacobian and gravity torque at the same q
        #: is built on one chain instead of each inlining its own
        self._chains: OrderedDict[int, tuple[Any, cs.SX]] = OrderedDict()
        self._pose_funs: dict[int, cs.Function] = {}
        self._jac_funs: dict[int, cs.Function] = {}
        self._point_jac_funs: dict[int, cs.Function] = {}
        self._gravity_fun: cs.Function | None = None
        self._last_joint: dict[str, float | None] = {}

    # ------------------------------------------------------------------ properties
    @property
    def model(self) -> pin.Model:
        """The Pinocchio model (a private copy taken at construction)."""
        return self._model

    @property
    def base(self) -> pin.SE3:
        """World placement of the model's universe frame (a copy)."""
        return pin.SE3(self._base)

    @property
    def gravity(self) -> np.ndarray:
        """Gravity acceleration in world coordinates."""
        return self._gravity.copy()

    @property
    def nq(self) -> int:
        """Number of configuration variables."""
        return self._nq

    @property
    def joint_names(self) -> list[str]:
        """Joint names in configuration order (universe excluded)."""
        return list(self._model.names)[1:]

    @property
    def frame_names(self) -> list[str]:
        """All frame names of the model."""
        return [f.name for f in self._model.frames]

    @property
    def lower(self) -> np.ndarray:
        """Lower joint position limits."""
        return np.array(self._model.lowerPositionLimit, dtype=float)

    @property
    def upper(self) -> np.ndarray:
        """Upper joint position limits."""
        return np.array(self._model.upperPositionLimit, dtype=float)

    @property
    def torque_limit(self) -> np.ndarray:
        """Joint effort limits (N·m or N) from the URDF."""
        return np.array(self._model.effortLimit, dtype=float)

    def last_joint_about(self, frame: str) -> float | None:
        """If the last joint is a revolute joint turning about ``frame``'s z axis through its
        origin (rigidly, as the Panda's joint 7 turns the hand about its approach axis): a
        bound on that joint's gravity torque from the bodies it carries (N*m); else None.

        Then the last joint's torque under a wrench at ``frame`` is its moment about the z
        axis, whatever the configuration (:meth:`Compiler.robot_joints`). Computed once per
        frame."""
        if frame not in self._last_joint:
            self._last_joint[frame] = self._last_joint_about(frame)
        return self._last_joint[frame]

    def _last_joint_about(self, frame: str) -> float | None:
        model = self._model
        fid = _frame_id(model, frame)
        last = model.njoints - 1
        if last < 1 or model.frames[fid].parentJoint != last or model.joints[last].nv != 1:
            return None
        data = model.createData()
        q = pin.neutral(model)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        v, w = J[:3, -1], J[3:, -1]
        z = data.oMf[fid].rotation[:, 2]
        if not (abs(np.linalg.norm(w) - 1.0) < 1e-9 and np.linalg.norm(v) < 1e-9
                and abs(abs(float(w @ z)) - 1.0) < 1e-9):
            return None
        inertia = model.inertias[last]
        com = data.oMi[last].act(inertia.lever) - data.oMi[last].translation
        off_axis = float(np.linalg.norm(com - (com @ w) * w))
        return float(inertia.mass) * float(np.linalg.norm(self._gravity)) * off_axis

    # ------------------------------------------------------------------ construction
    def _stored(self, kind: str, build: Callable[[], cs.Function], *part: Any) -> cs.Function:
        """The function ``build()`` makes (``kind``, ``part``: what names it besides the
        chain), read from the on-disk cache where an earlier process stored it."""
        from lgpforce.tracing import stored

        return stored(("kinematics", kind, self._key, *part), build)

    @functools.cached_property
    def _placements(self) -> tuple[list[cs.SX], list[cs.SX]]:
        """World rotation/position of every joint frame as SX expressions of ``self._q``."""
        q = self._q
        rots: list[cs.SX] = [cs.SX(cs.DM(self._base.rotation))]
        poss: list[cs.SX] = [cs.SX(cs.DM(self._base.translation))]
        for joint in self._joints[1:]:
            assert joint is not None
            r_parent, p_parent = rots[joint.parent], poss[joint.parent]
            r_place = cs.mtimes(r_parent, cs.DM(joint.placement.rotation))
            p_place = p_parent + cs.mtimes(r_parent, cs.DM(joint.placement.translation))
            qi = q[joint.idx_q]
            if joint.kind == "R":
                rots.append(cs.mtimes(r_place, _rotation(joint, cs.cos(qi), cs.sin(qi))))
                poss.append(p_place)
            else:
                rots.append(r_place)
                poss.append(p_place + cs.mtimes(r_place, cs.DM(joint.axis)) * qi)
        return rots, poss

    def _build_chain_fun(self) -> cs.Function:
        # the placements as one vector (each joint's vec(R) then p): a frame's pose,
        # Jacobian or gravity torque is a function of the chain, which is built once per
        # configuration
        rots, poss = self._placements
        return cs.Function(
            "chain", [self._q], [cs.vertcat(*[cs.vertcat(cs.vec(r), p) for r, p in zip(
                rots, poss, strict=True)])], ["q"], ["chain"])

    @functools.cached_property
    def _chain_parts(self) -> tuple[cs.SX, list[cs.SX], list[cs.SX]]:
        """A chain symbol and its joints' rotations and positions, for the functions of the
        chain below."""
        chain = cs.SX.sym("chain", CHAIN_STRIDE * len(self._joints))
        at = [CHAIN_STRIDE * j for j in range(len(self._joints))]
        return (chain, [cs.reshape(chain[a:a + 9], 3, 3) for a in at],
                [chain[a + 9:a + 12] for a in at])

    def _chain(self, q: Any) -> Any:
        """The joint chain at ``q`` (a checked configuration): built once per symbolic
        configuration object, so the frames at the same configuration share it."""
        qc = self._check_q(q)
        if not isinstance(q, cs.SX):
            return self._chain_fun(qc)
        key = id(q)
        if key in self._chains:
            self._chains.move_to_end(key)
        else:
            self._chains[key] = (q, self._chain_fun(qc))
            while len(self._chains) > CHAIN_CACHE:
                self._chains.popitem(last=False)
        return self._chains[key][1]

    def _point_jacobian_expr(self, joint_id: int, point_world: cs.SX,
                             rots: list[cs.SX], poss: list[cs.SX]) -> cs.SX:
        """6 x nq Jacobian of a point rigidly attached to ``joint_id`` (world axes), from the
        joint placements ``rots``, ``poss``."""
        jac = cs.SX.zeros(6, self._nq)
        for jid in list(self._model.supports[joint_id])[1:]:
            joint = self._joints[jid]
            assert joint is not None
            axis_world = cs.mtimes(rots[jid], cs.DM(joint.axis))
            col = joint.idx_q
            if joint.kind == "R":
                jac[0:3, col] = cs.cross(axis_world, point_world - poss[jid])
                jac[3:6, col] = axis_world
            else:
                jac[0:3, col] = axis_world
        return jac

    def _frame_expr(self, fid: int, rots: list[cs.SX], poss: list[cs.SX]
                    ) -> tuple[cs.SX, cs.SX]:
        frame = self._model.frames[fid]
        jid = int(frame.parentJoint)
        rot = cs.mtimes(rots[jid], cs.DM(frame.placement.rotation))
        pos = poss[jid] + cs.mtimes(rots[jid], cs.DM(frame.placement.translation))
        return rot, pos

    def _frame_key(self, fid: int) -> tuple[str, int, bytes]:
        frame = self._model.frames[fid]
        return frame.name, int(frame.parentJoint), frame.placement.homogeneous.tobytes()

    def _pose_fun(self, fid: int) -> cs.Function:
        """chain -> (R, p) of frame ``fid``."""
        if fid not in self._pose_funs:
            def build() -> cs.Function:
                chain, rots, poss = self._chain_parts
                rot, pos = self._frame_expr(fid, rots, poss)
                return cs.Function(f"pose_{_safe(self._model.frames[fid].name)}", [chain],
                                   [rot, pos], ["chain"], ["R", "p"])
            self._pose_funs[fid] = self._stored("pose", build, *self._frame_key(fid))
        return self._pose_funs[fid]

    def _jac_fun(self, fid: int) -> cs.Function:
        """chain -> the LOCAL_WORLD_ALIGNED Jacobian of frame ``fid``."""
        if fid not in self._jac_funs:
            def build() -> cs.Function:
                chain, rots, poss = self._chain_parts
                _, pos = self._frame_expr(fid, rots, poss)
                jac = self._point_jacobian_expr(int(self._model.frames[fid].parentJoint), pos,
                                                rots, poss)
                return cs.Function(f"frame_jac_{_safe(self._model.frames[fid].name)}",
                                   [chain], [jac], ["chain"], ["J"])
            self._jac_funs[fid] = self._stored("jac", build, *self._frame_key(fid))
        return self._jac_funs[fid]

    def _point_jac_fun(self, fid: int) -> cs.Function:
        """(chain, point in frame ``fid``) -> its linear Jacobian."""
        if fid not in self._point_jac_funs:
            def build() -> cs.Function:
                point = cs.SX.sym("point", 3)
                chain, rots, poss = self._chain_parts
                rot, pos = self._frame_expr(fid, rots, poss)
                jid = int(self._model.frames[fid].parentJoint)
                jac = self._point_jacobian_expr(jid, pos + cs.mtimes(rot, point), rots,
                                                poss)[0:3, :]
                return cs.Function(f"point_jac_{_safe(self._model.frames[fid].name)}",
                                   [chain, point], [jac], ["chain", "point"], ["J"])
            self._point_jac_funs[fid] = self._stored("point_jac", build, *self._frame_key(fid))
        return self._point_jac_funs[fid]

    def _robot_gravity_fun(self) -> cs.Function:
        """chain -> the arm's own gravity torque."""
        if self._gravity_fun is None:
            def build() -> cs.Function:
                chain, rots, poss = self._chain_parts
                weight_dir = cs.DM(-self._gravity)
                tau = cs.SX.zeros(self._nq, 1)
                for jid in range(1, self._model.njoints):
                    inertia = self._model.inertias[jid]
                    mass = float(inertia.mass)
                    if mass == 0.0:
                        continue
                    com = poss[jid] + cs.mtimes(rots[jid], cs.DM(inertia.lever))
                    jac = self._point_jacobian_expr(jid, com, rots, poss)[0:3, :]
                    tau += cs.mtimes(jac.T, mass * weight_dir)
                return cs.Function("gravity", [chain], [tau], ["chain"], ["tau"])
            inertias = tuple((float(i.mass), np.asarray(i.lever, float).tobytes())
                             for i in self._model.inertias)
            self._gravity_fun = self._stored("gravity", build, inertias)
        return self._gravity_fun

    # ------------------------------------------------------------------ helpers
    def frame_id(self, frame: str) -> int:
        """Index of ``frame`` in ``model.frames`` (KinematicsError if unknown)."""
        return _frame_id(self._model, frame)

    def _check_q(self, q: Any) -> Any:
        if isinstance(q, cs.SX | cs.MX | cs.DM):
            if q.numel() != self._nq or (q.size1() != 1 and q.size2() != 1):
                raise KinematicsError(
                    f"q has shape {q.shape}: expected a vector of length nq={self._nq}"
                )
            return q if q.size2() == 1 else cs.reshape(q, self._nq, 1)
        arr = np.asarray(q, dtype=float)
        if arr.size != self._nq or arr.ndim > 2 or (arr.ndim == 2 and min(arr.shape) != 1):
            raise KinematicsError(
                f"q has shape {arr.shape}: expected a vector of length nq={self._nq}"
            )
        return cs.DM(arr.reshape(-1))

    # ------------------------------------------------------------------ expressions
    def frame_pose(self, q: Any, frame: str) -> tuple[Any, Any]:
        """World placement of ``frame``: ``(R (3x3), p (3x1))`` as CasADi expressions of q."""
        fid = self.frame_id(frame)
        rot, pos = self._pose_fun(fid)(self._chain(q))
        return rot, pos

    def frame_jacobian(self, q: Any, frame: str) -> Any:
        """6 x nq frame Jacobian in LOCAL_WORLD_ALIGNED: ``[v_origin; omega]`` in world axes."""
        fid = self.frame_id(frame)
        return self._jac_fun(fid)(self._chain(q))

    def point_jacobian(self, q: Any, frame: str, point_in_frame: Any) -> Any:
        """3 x nq linear Jacobian (world axes) of a point fixed in ``frame`` (frame coords)."""
        fid = self.frame_id(frame)
        return self._point_jac_fun(fid)(self._chain(q), _as_point(point_in_frame))

    def gravity_torque(self, q: Any, payloads: Sequence[Payload] = ()) -> Any:
        """Static gravity torque (nq x 1), Pinocchio's sign, including point-mass payloads."""
        chain = self._chain(q)
        tau = self._robot_gravity_fun()(chain)
        weight_dir = cs.DM(-self._gravity)
        for payload in payloads:
            if not isinstance(payload, Payload):
                raise KinematicsError(
                    f"payloads must be Payload(frame, mass, com) objects, got "
                    f"{type(payload).__name__}"
                )
            fid = self.frame_id(payload.frame)
            mass = _as_mass(payload.mass)
            jac = self._point_jac_fun(fid)(chain, _as_point(payload.com))
            tau = tau + cs.mtimes(jac.T, weight_dir) * mass
        return tau

    # ------------------------------------------------------------------ functions
    def fk_function(self, frame: str) -> cs.Function:
        """``casadi.Function`` q -> 4x4 homogeneous world placement of ``frame``."""
        fid = self.frame_id(frame)
        rot, pos = self._frame_expr(fid, *self._placements)
        hom = cs.vertcat(cs.horzcat(rot, pos), cs.DM([[0.0, 0.0, 0.0, 1.0]]))
        return cs.Function(f"fk_{_safe(frame)}", [self._q], [hom], ["q"], ["T"])

    def jacobian_function(self, frame: str) -> cs.Function:
        """``casadi.Function`` q -> 6 x nq LOCAL_WORLD_ALIGNED Jacobian of ``frame``."""
        jac = self._jac_fun(self.frame_id(frame))(self._chain_fun(self._q))
        return cs.Function(f"frame_jac_{_safe(frame)}", [self._q], [jac], ["q"], ["J"])

    def gravity_function(
        self, payloads: Sequence[Payload] = (), params: Sequence[cs.SX] = ()
    ) -> cs.Function:
        """``casadi.Function`` (q, *params) -> gravity torque (nq x 1).

        Payload masses/coms may be SX symbols; pass those symbols as ``params`` so they
        become extra inputs of the function.
        """
        tau = self.gravity_torque(self._q, payloads)
        try:
            return cs.Function("gravity", [self._q, *params], [tau])
        except RuntimeError as exc:
            raise KinematicsError(
                "cannot build the gravity function: every CasADi symbol used in the payloads "
                f"must be passed in params as a pure SX symbol ({exc})"
            ) from exc


def _safe(name: str) -> str:
    """A CasADi-valid name fragment (letters, digits, single underscores) for a frame name."""
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_") or "frame"


def _as_point(point: Any) -> Any:
    if isinstance(point, cs.SX | cs.MX | cs.DM):
        if point.numel() != 3:
            raise KinematicsError(f"point/com has shape {point.shape}: expected 3 elements")
        return cs.reshape(point, 3, 1)
    arr = np.asarray(point, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise KinematicsError(f"point/com {point!r} is invalid: expected 3 finite numbers")
    return cs.DM(arr)


def _as_mass(mass: Any) -> Any:
    if isinstance(mass, cs.SX | cs.MX | cs.DM):
        if mass.numel() != 1:
            raise KinematicsError(f"payload mass has shape {mass.shape}: expected a scalar")
        return mass
    value = float(mass)
    if not np.isfinite(value) or value < 0.0:
        raise KinematicsError(f"payload mass {mass!r} is invalid: expected a finite mass >= 0")
    return value


# ---------------------------------------------------------------------- numeric helpers
def _numeric_q(model: pin.Model, q: Any) -> np.ndarray:
    arr = np.asarray(q, dtype=float).reshape(-1)
    if arr.shape != (model.nq,):
        raise KinematicsError(f"q has {arr.size} elements: expected nq={model.nq}")
    return arr


def reach_sphere(model: pin.Model, frame: str) -> tuple[np.ndarray, float] | None:
    """A sphere that the origin of ``frame`` never leaves, whatever the joints do: centred at
    the origin of the chain's first joint (in the model's base frame; a revolute joint turns
    about an axis through it), of radius the sum of the distances between consecutive joint
    origins along the chain plus the frame's offset from its joint (the triangle inequality:
    a revolute joint changes directions, never these distances). None when a joint of the
    chain is not revolute."""
    f = model.frames[_frame_id(model, frame)]
    chain = []
    j = int(f.parentJoint)
    while j > 0:
        chain.append(j)
        j = int(model.parents[j])
    chain.reverse()
    if not chain or any(not model.joints[j].shortname().startswith("JointModelR")
                        for j in chain):
        return None
    radius = sum(float(np.linalg.norm(model.jointPlacements[j].translation)) for j in chain[1:])
    radius += float(np.linalg.norm(f.placement.translation))
    return np.array(model.jointPlacements[chain[0]].translation, float), radius


#: Per thread: the work data of each model (``id`` -> (model kept alive, data)), the validated
#: bases (their bytes -> SE3) and the gravity-rotated copies of payload-free models, which the
#: numeric helpers reuse: the path level and the verifier call them per sample, where making
#: a model's data, validating a base and copying a model took 70 of a call's ~120 us.
_NUMERIC = threading.local()
#: Entries each of those per-thread memos keeps (least recently used dropped first).
NUMERIC_CACHE = 64


def _memo(name: str) -> OrderedDict:
    table = getattr(_NUMERIC, name, None)
    if table is None:
        table = OrderedDict()
        setattr(_NUMERIC, name, table)
    return table


def _remember(table: OrderedDict, key: Any, value: Any) -> Any:
    table[key] = value
    while len(table) > NUMERIC_CACHE:
        table.popitem(last=False)
    return value


def _work_data(model: pin.Model) -> pin.Data:
    """This thread's data of ``model`` (each helper below overwrites what it reads)."""
    table = _memo("data")
    entry = table.get(id(model))
    if entry is None or entry[0] is not model:
        entry = _remember(table, id(model), (model, model.createData()))
    return entry[1]


def _numeric_base(base: pin.SE3 | np.ndarray | None) -> pin.SE3:
    """``_as_base(base)`` for reading only, validated once per distinct base."""
    if base is None:
        return _as_base(None)
    matrix = base.homogeneous if isinstance(base, pin.SE3) else np.asarray(base, dtype=float)
    key = matrix.tobytes() + str(matrix.shape).encode()
    table = _memo("bases")
    if key not in table:
        _remember(table, key, _as_base(base))
    return table[key]


def numeric_frame_pose(
    model: pin.Model, q: Any, frame: str, base: pin.SE3 | np.ndarray | None = None
) -> pin.SE3:
    """World placement of ``frame`` with plain Pinocchio (``base * oMf``)."""
    fid = _frame_id(model, frame)
    data = _work_data(model)
    pin.framesForwardKinematics(model, data, _numeric_q(model, q))
    return _numeric_base(base) * data.oMf[fid]


def numeric_frame_jacobian(
    model: pin.Model, q: Any, frame: str, base: pin.SE3 | np.ndarray | None = None
) -> np.ndarray:
    """6 x nv LOCAL_WORLD_ALIGNED frame Jacobian with plain Pinocchio, in world axes."""
    fid = _frame_id(model, frame)
    data = _work_data(model)
    qn = _numeric_q(model, q)
    pin.computeJointJacobians(model, data, qn)
    pin.updateFramePlacements(model, data)
    jac = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
    rot = _numeric_base(base).rotation
    return np.vstack([rot @ jac[:3], rot @ jac[3:]])


def numeric_gravity(
    model: pin.Model,
    q: Any,
    base: pin.SE3 | np.ndarray | None = None,
    payloads: Sequence[Payload] = (),
    gravity: Sequence[float] | np.ndarray = GRAVITY_WORLD,
) -> np.ndarray:
    """Generalized gravity with plain Pinocchio: numeric payloads appended to their joints,
    world gravity rotated into the model frame (``R_base^T g``)."""
    rot = _numeric_base(base).rotation
    g_model = rot.T @ np.asarray(gravity, dtype=float).reshape(3)
    if not payloads:  # the model with that gravity, copied once
        table = _memo("gravity")
        key = (id(model), g_model.tobytes())
        entry = table.get(key)
        if entry is None or entry[0] is not model:
            work = model.copy()
            work.gravity = pin.Motion(g_model, np.zeros(3))
            entry = _remember(table, key, (model, work, work.createData()))
        _model, work, data = entry
        return np.array(pin.computeGeneralizedGravity(work, data, _numeric_q(work, q)))
    work = model.copy()
    work.gravity = pin.Motion(g_model, np.zeros(3))
    for payload in payloads:
        fid = _frame_id(work, payload.frame)
        frame = work.frames[fid]
        mass = _as_mass(payload.mass)
        if not isinstance(mass, float):
            raise KinematicsError("numeric_gravity needs numeric payload masses")
        com = np.asarray(payload.com, dtype=float).reshape(3)
        work.appendBodyToJoint(
            frame.parentJoint, pin.Inertia(mass, com, np.zeros((3, 3))), frame.placement
        )
    data = work.createData()
    return np.array(pin.computeGeneralizedGravity(work, data, _numeric_q(work, q)))
