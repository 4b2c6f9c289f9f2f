"""Numeric inverse kinematics, for initial guesses of the keyframe NLP and the path level.

Damped least squares with joint-limit clamping and seeded random restarts, only used to
start Ipopt near a kinematically consistent point: the NLP imposes the real constraints.
The loop runs compiled (``ik.c``, built once per machine by :mod:`lgpforce.native`: about
3 us an iteration) on the chain of the Pinocchio model's joint placements and axes, and in
Python with Pinocchio (:func:`_dls_python`, about 50 us an iteration) where it cannot:
``LGPFORCE_IK=python``, no C compiler (with a warning), or joints other than 1-DoF revolute
and prismatic ones. The two are the same algorithm and agree to rounding
(``tests/test_ik.py``).
"""

from __future__ import annotations

import ctypes
import math
import os
import warnings
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pinocchio as pin

from lgpforce import native
from lgpforce.spatial import cross3, solve_vector

#: Solved IK problems (the search compiles many skeletons sharing a prefix, whose actions ask
#: for the same guesses): key -> (model kept alive, configuration, residual).
_SOLVED: OrderedDict[tuple, tuple[pin.Model, np.ndarray, float]] = OrderedDict()
SOLVED_CACHE = 4096
#: Damping of the least-squares step.
DAMPING = 1e-4
#: Largest change of a joint in one step [rad or m].
STEP_MAX = 0.4
#: The compiled loop's source and flags (no fast-math: IEEE arithmetic as written).
SOURCE = Path(__file__).with_name("ik.c")
FLAGS = ("-O2", "-fPIC", "-shared")
_LIBRARY: list[ctypes.CDLL | None] = []  # memo: [] until resolved
#: Each model's chain as the compiled loop reads it (by id, the model kept alive).
_CHAINS: OrderedDict[int, tuple[pin.Model, tuple | None]] = OrderedDict()


def solve_ik(model: pin.Model, base: np.ndarray, frame: str, target: np.ndarray,
             q0: np.ndarray, offset: np.ndarray | None = None, axis_only: bool = False,
             restarts: int = 8, iterations: int = 80, seed: int = 0,
             tol: float = 1e-4) -> tuple[np.ndarray, float]:
    """Configuration placing ``frame`` (+ ``offset`` in it) at ``target`` (4x4, world).

    With ``axis_only`` only the position and the z axis are matched (yaw about z free).
    Returns the configuration of the restart that got closest and that restart's last
    residual norm (metres/radians): the configuration it converged at, or, when no restart
    converges, where its iterations ran out (one damped step past the residual's point);
    the same question asked again is answered from a cache.
    """
    key = (id(model), frame, np.asarray(base, float).tobytes(),
           np.asarray(target, float).tobytes(), np.asarray(q0, float).tobytes(),
           None if offset is None else np.asarray(offset, float).tobytes(), axis_only,
           restarts, iterations, seed, tol)
    if key in _SOLVED:
        _SOLVED.move_to_end(key)
        _model, q, err = _SOLVED[key]
        return q.copy(), err
    q, err = _solve(model, base, frame, target, q0, offset, axis_only, restarts, iterations,
                    seed, tol)
    _SOLVED[key] = (model, q.copy(), err)
    while len(_SOLVED) > SOLVED_CACHE:
        _SOLVED.popitem(last=False)
    return q, err


def _solve(model: pin.Model, base: np.ndarray, frame: str, target: np.ndarray,
           q0: np.ndarray, offset: np.ndarray | None, axis_only: bool, restarts: int,
           iterations: int, seed: int, tol: float) -> tuple[np.ndarray, float]:
    """The restarts of :func:`solve_ik`: from ``q0`` (within the limits), then, if that
    fails, from seeded random configurations drawn towards it."""
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    start = np.minimum(np.maximum(q0, lower), upper)
    if restarts < 1:
        return start, np.inf
    goal = np.linalg.inv(base) @ target
    q, err, _e = dls(model, frame, goal, start, offset, axis_only, iterations, tol)
    if err < tol or restarts == 1:
        return q, err
    rng = np.random.default_rng(seed)
    starts = rng.uniform(lower, upper, size=(restarts - 1, model.nq)) * 0.8 + 0.2 * start
    q_more, err_more, _e = dls(model, frame, goal, starts, offset, axis_only, iterations, tol)
    return (q_more, err_more) if err_more < err else (q, err)


def dls(model: pin.Model, frame: str, goal: np.ndarray, starts: np.ndarray,
        offset: np.ndarray | None = None, axis_only: bool = False, iterations: int = 80,
        tol: float = 1e-4, damping: float = DAMPING, step_max: float = STEP_MAX
        ) -> tuple[np.ndarray, float, np.ndarray]:
    """Damped least squares from each row of ``starts`` (one configuration, or one per row)
    in turn until one converges (residual norm under ``tol``): the configuration of the
    closest, its last residual norm and that residual (6: position, orientation; the
    model's axes). ``goal`` is the 4x4 target of ``frame`` (+ ``offset`` in it) in the
    model's frame; with ``axis_only`` the orientation residual is the z axes' cross product
    (yaw free). Each step is ``J^T (J J^T + damping I)^-1 e``, clamped to ``+-step_max``
    (``step_max <= 0``: unclamped), then to the joint limits. The compiled loop where it
    can run, else the Python one (the same steps to rounding)."""
    starts = np.ascontiguousarray(starts, float).reshape(-1, model.nq)
    run = _dls_native if _chain(model) is not None and model.existFrame(frame) else _dls_python
    return run(model, frame, np.asarray(goal, float), starts,
               np.zeros(3) if offset is None else np.asarray(offset, float).reshape(3),
               axis_only, iterations, tol, damping, step_max)


def _dls_python(model: pin.Model, frame: str, goal: np.ndarray, starts: np.ndarray,
                offset: np.ndarray, axis_only: bool, iterations: int, tol: float,
                damping: float, step_max: float) -> tuple[np.ndarray, float, np.ndarray]:
    """:func:`dls` with Pinocchio (the loop written with scalar and preallocated operations:
    about 50 us an iteration on this project's machine)."""
    data = model.createData()
    fid = model.getFrameId(frame)
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    best_q, best_err, best_e = starts[0].copy(), np.inf, np.full(6, np.inf)
    goal_p, goal_z, goal_R = goal[:3, 3], goal[:3, 2], goal[:3, :3]
    damped = damping * np.eye(6)
    Jfull = np.empty((6, model.nv))
    for start in starts:
        q = start.copy()
        err_norm, e = np.inf, np.full(6, np.inf)
        for _ in range(iterations):
            pin.framesForwardKinematics(model, data, q)
            M = data.oMf[fid]
            R = M.rotation
            point = M.translation + R @ offset
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
            arm = R @ offset
            e_pos = goal_p - point
            if axis_only:
                e_rot = cross3(R[:, 2], goal_z)
            else:
                e_rot = R @ pin.log3(R.T @ goal_R)
            e = np.concatenate([e_pos, e_rot])
            err_norm = math.sqrt(e @ e)
            if err_norm < tol:
                break
            Jfull[:3] = J[:3] - pin.skew(arm) @ J[3:]
            Jfull[3:] = J[3:]
            step = Jfull.T @ solve_vector(Jfull @ Jfull.T + damped, e)
            if step_max > 0:
                step = np.minimum(np.maximum(step, -step_max), step_max)
            q = np.minimum(np.maximum(q + step, lower), upper)
        if err_norm < best_err:
            best_q, best_err, best_e = q.copy(), err_norm, e
        if best_err < tol:
            break
    return best_q, best_err, best_e


def choice() -> str:
    """``"python"`` when ``LGPFORCE_IK`` asks for the Pinocchio loop, else ``"native"``."""
    value = os.environ.get("LGPFORCE_IK", "native").strip().lower()
    if value not in ("native", "python"):
        raise ValueError(f"LGPFORCE_IK={value!r}: expected 'native' or 'python'")
    return value


def library() -> ctypes.CDLL | None:
    """The compiled loop (built on first use, then read from the cache), or None when the
    Python loop is to be used: asked for, or the library cannot be built here."""
    if _LIBRARY:
        return _LIBRARY[0]
    found = None
    if choice() == "native":
        try:
            found = ctypes.CDLL(str(native.build("ik", SOURCE, FLAGS, ("-lm",))))
        except (native.NativeBuildError, OSError) as error:
            warnings.warn(f"lgpforce's compiled IK loop could not be built ({error}): the "
                          "Python loop is used", RuntimeWarning, stacklevel=3)
    if found is not None:
        int_p, dbl_p = ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_double)
        found.lgp_ik_solve.restype = ctypes.c_int
        found.lgp_ik_solve.argtypes = [
            ctypes.c_int, ctypes.c_int, int_p, int_p, int_p, int_p, dbl_p, dbl_p, ctypes.c_int,
            dbl_p, dbl_p, dbl_p, ctypes.c_int, dbl_p, dbl_p, dbl_p, ctypes.c_int, ctypes.c_int,
            ctypes.c_double, ctypes.c_double, ctypes.c_double, dbl_p, dbl_p, dbl_p]
        found.lgp_log3.restype = None
        found.lgp_log3.argtypes = [dbl_p, dbl_p]
        found.lgp_ik_kinematics.restype = ctypes.c_int
        found.lgp_ik_kinematics.argtypes = [
            ctypes.c_int, ctypes.c_int, int_p, int_p, int_p, int_p, dbl_p, dbl_p, ctypes.c_int,
            dbl_p, dbl_p, dbl_p, dbl_p, dbl_p, dbl_p]
    _LIBRARY.append(found)
    return found


def _chain(model: pin.Model) -> tuple | None:
    """The arguments :func:`library`'s functions take for ``model``'s joints (their count,
    parents, prismatic flags, aligned axes, configuration indices, axes, placements, the
    joint limits), or None when the compiled loop cannot run it (no library, or a joint
    other than a 1-DoF revolute or prismatic one)."""
    entry = _CHAINS.get(id(model))
    if entry is not None and entry[0] is model:
        return entry[1]
    from lgpforce.kinematics import KinematicsError, _parse_joints

    arguments = None
    if library() is not None and model.nq == model.nv:
        try:
            joints = _parse_joints(model)[1:]
        except KinematicsError:
            joints = None
        if joints is not None:
            ints = [np.array(v, dtype=np.intc) for v in (
                [j.parent for j in joints], [j.kind == "P" for j in joints],
                [-1 if j.aligned is None else j.aligned for j in joints],
                [j.idx_q for j in joints])]
            floats = [np.ascontiguousarray(v, float) for v in (
                np.concatenate([j.axis for j in joints]),
                np.concatenate([_placement(j.placement.rotation, j.placement.translation)
                                for j in joints]))]
            limits = [np.ascontiguousarray(v, float) for v in (model.lowerPositionLimit,
                                                               model.upperPositionLimit)]
            # (the arrays themselves kept beside their pointers: the memory they point to)
            arguments = (len(joints), [*ints, *floats, *limits],
                         [_ptr(a, ctypes.c_int) for a in ints],
                         [_ptr(a, ctypes.c_double) for a in floats],
                         [_ptr(a, ctypes.c_double) for a in limits])
    _CHAINS[id(model)] = (model, arguments)
    while len(_CHAINS) > 64:
        _CHAINS.popitem(last=False)
    return arguments


def _placement(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """A placement as ``ik.c`` reads it: the rotation's entries row by row, the translation."""
    return np.concatenate([np.asarray(R, float).reshape(9), np.asarray(p, float).reshape(3)])


def _ptr(a: np.ndarray, kind: type) -> ctypes._Pointer:
    return a.ctypes.data_as(ctypes.POINTER(kind))


def _dls_native(model: pin.Model, frame: str, goal: np.ndarray, starts: np.ndarray,
                offset: np.ndarray, axis_only: bool, iterations: int, tol: float,
                damping: float, step_max: float) -> tuple[np.ndarray, float, np.ndarray]:
    """:func:`dls` by the compiled loop (needs :func:`_chain` (model) not None)."""
    lib, chain = library(), _chain(model)
    assert lib is not None and chain is not None
    n_joints, _arrays, ints, floats, limits = chain
    frame_ = model.frames[model.getFrameId(frame)]
    at = [np.ascontiguousarray(v, float) for v in (
        _placement(frame_.placement.rotation, frame_.placement.translation), offset,
        _placement(goal[:3, :3], goal[:3, 3]))]
    q, e, err, d = np.empty(model.nq), np.empty(6), ctypes.c_double(), ctypes.c_double
    status = lib.lgp_ik_solve(
        n_joints, model.nq, *ints, *floats, int(frame_.parentJoint), _ptr(at[0], d),
        _ptr(at[1], d), _ptr(at[2], d), int(bool(axis_only)), *limits, _ptr(starts, d),
        starts.shape[0], iterations, tol, damping, step_max, _ptr(q, d), ctypes.byref(err),
        _ptr(e, d))
    if status != 0:
        raise ValueError(f"the compiled IK loop rejected a chain of {n_joints} joints")
    return q, err.value, e
