"""Rigid-body helpers shared by the NLP (CasADi) and the verifier (numpy).

Poses are 4x4 homogeneous matrices in numpy and (R, p) pairs in CasADi. Each formula
that both sides need is written once over a tiny ops table, like ``mechanics``.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from lgpforce.tracing import traced

try:  # the kernel np.linalg.solve calls for a vector right-hand side
    from numpy.linalg import _umath_linalg
except ImportError:  # pragma: no cover - a numpy without the private module
    _umath_linalg = None


def rot_z(yaw: Any) -> Any:
    """Rotation about z by ``yaw`` (numpy for numbers, CasADi for symbols)."""
    if isinstance(yaw, ca.SX | ca.MX | ca.DM):
        c, s = ca.cos(yaw), ca.sin(yaw)
        return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cross3(a: Any, b: Any) -> np.ndarray:
    """The cross product of two numeric 3-vectors: ``np.cross``'s operations, bit for bit,
    without its overhead on single vectors (~40 us, about 20x this)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def solve_vector(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.linalg.solve(A, b)`` for a nonsingular square float matrix and a vector: the same
    LAPACK kernel (the result bit for bit), without the Python checks around it that cost
    three quarters of the call on the 6 x 6 systems of the IK loops (about 12 us, 3 us here).
    A singular ``A`` gives NaN entries (and numpy's RuntimeWarning) instead of
    ``LinAlgError``: the callers damp their systems."""
    if _umath_linalg is None:  # pragma: no cover
        return np.linalg.solve(A, b)
    return _umath_linalg.solve1(A, b, signature="dd->d")


def rot_x(angle: float) -> np.ndarray:
    """Rotation about x (numeric)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Rotation about y (numeric)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def homogeneous(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """4x4 transform from a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(p, dtype=float).reshape(3)
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    R, p = T[:3, :3], T[:3, 3]
    return homogeneous(R.T, -R.T @ p)


def compose_ca(Ra: Any, pa: Any, Rb: Any, pb: Any) -> tuple[Any, Any]:
    """(Ra, pa) * (Rb, pb) for CasADi or numpy operands."""
    return Ra @ Rb, Ra @ pb + pa


@traced
def orientation_residual(R: Any, R_target: Any) -> Any:
    """Rotation-vector (log map) error of ``R`` relative to ``R_target``: zero iff equal.

    ``e = theta / (2 sin theta) * vee(E - E^T)`` for ``E = R_target^T R``: three residuals
    whose only zero is the identity (the plain ``vee(E - E^T)`` also vanishes at every
    180-degree rotation, where Ipopt then gets stuck). Nine equalities ``R == R_target``
    would leave Ipopt with too few degrees of freedom.
    """
    symbolic = isinstance(R, ca.SX | ca.MX) or isinstance(R_target, ca.SX | ca.MX)
    E = R_target.T @ R
    c = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
    v = [0.5 * (E[2, 1] - E[1, 2]), 0.5 * (E[0, 2] - E[2, 0]), 0.5 * (E[1, 0] - E[0, 1])]
    if symbolic:
        cs = ca.fmax(ca.fmin(c, 1.0 - 1e-7), -1.0 + 1e-7)
        exact = ca.acos(cs) / ca.sqrt(1.0 - cs**2)
        factor = ca.if_else(c > 1.0 - 1e-6, 1.0 + (1.0 - c) / 3.0, exact)
        return factor * ca.vertcat(*v)
    cs = float(np.clip(c, -1.0 + 1e-7, 1.0 - 1e-7))
    factor = 1.0 + (1.0 - c) / 3.0 if c > 1.0 - 1e-6 else np.arccos(cs) / np.sqrt(1 - cs**2)
    return factor * np.array(v, dtype=float)


def rotation_angle(R: np.ndarray, R_target: np.ndarray) -> float:
    """Angle [rad] of the rotation between two rotation matrices."""
    c = (np.trace(R_target.T @ R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_to_list(T: np.ndarray) -> list[float]:
    """4x4 transform -> ``[x, y, z, qx, qy, qz, qw]`` (the plan-certificate pose format)."""
    import pinocchio as pin

    q = pin.Quaternion(T[:3, :3])
    q.normalize()
    return [float(v) for v in (*T[:3, 3], q.x, q.y, q.z, q.w)]


def list_to_pose(v: list[float]) -> np.ndarray:
    """``[x, y, z, qx, qy, qz, qw]`` -> 4x4 transform."""
    import pinocchio as pin

    x, y, z, qx, qy, qz, qw = (float(a) for a in v)
    q = pin.Quaternion(qw, qx, qy, qz)
    q.normalize()
    return homogeneous(q.matrix(), [x, y, z])
