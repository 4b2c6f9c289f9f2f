"""Numeric inverse kinematics with plain Pinocchio, for initial guesses of the keyframe NLP.

Damped least squares with joint-limit clamping and seeded random restarts. Fast (about a
millisecond per try) and only used to start Ipopt near a kinematically consistent point:
the NLP imposes the real constraints.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np
import pinocchio as pin

from lgpforce.spatial import cross3, solve_vector

#: Solved IK problems (the search compiles many skeletons sharing a prefix, whose actions ask
#: for the same guesses): key -> (model kept alive, configuration, residual).
_SOLVED: OrderedDict[tuple, tuple[pin.Model, np.ndarray, float]] = OrderedDict()
SOLVED_CACHE = 4096
#: Damping of the least-squares step.
_DAMPING = 1e-4 * np.eye(6)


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
    q, err = _solve_ik(model, base, frame, target, q0, offset, axis_only, restarts,
                       iterations, seed, tol)
    _SOLVED[key] = (model, q.copy(), err)
    while len(_SOLVED) > SOLVED_CACHE:
        _SOLVED.popitem(last=False)
    return q, err


def _solve_ik(model: pin.Model, base: np.ndarray, frame: str, target: np.ndarray,
              q0: np.ndarray, offset: np.ndarray | None, axis_only: bool, restarts: int,
              iterations: int, seed: int, tol: float) -> tuple[np.ndarray, float]:
    """The restarts of :func:`solve_ik` (the loop written with scalar and preallocated
    operations: about 50 us an iteration on this project's machine)."""
    data = model.createData()
    fid = model.getFrameId(frame)
    base_inv = np.linalg.inv(base)
    goal = base_inv @ target
    offset = np.zeros(3) if offset is None else np.asarray(offset, float)
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    rng = np.random.default_rng(seed)
    start = np.minimum(np.maximum(q0, lower), upper)
    best_q, best_err = start, np.inf
    goal_p, goal_z, goal_R = goal[:3, 3], goal[:3, 2], goal[:3, :3]
    Jfull = np.empty((6, model.nv))
    for attempt in range(restarts):
        q = (start.copy() if attempt == 0
             else rng.uniform(lower, upper) * 0.8 + 0.2 * start)
        err_norm = np.inf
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
            step = Jfull.T @ solve_vector(Jfull @ Jfull.T + _DAMPING, e)
            q = np.minimum(np.maximum(q + np.minimum(np.maximum(step, -0.4), 0.4), lower), upper)
        if err_norm < best_err:
            best_q, best_err = q.copy(), err_norm
        if best_err < tol:
            break
    return best_q, best_err

