"""Stability models of the joints of a forceful kinematic chain (numpy + CasADi).

Every model exists once, in two forms: a numpy form vectorised over leading batch
dimensions (re-checking plans, Monte Carlo) and a CasADi form (suffix ``_ca``) that
accepts ``SX``, ``MX``, ``DM`` or numpy inputs (building NLP constraints). Where the
formula is plain arithmetic it is written once in a private helper that receives a tiny
"ops" backend (:class:`_NumpyOps` or :class:`_CasadiOps`), so both forms share it.

Conventions
-----------
* Wrench ``w = [fx, fy, fz, tx, ty, tz]`` (force first, like ``pinocchio.Force``).
* A pose of frame B in frame A is ``(R, p)``: the columns of ``R`` are B's axes in A and
  ``p`` is B's origin in A. :func:`transform_wrench` maps a wrench expressed in B (about
  B's origin) to A (about A's origin): ``f_A = R f_B``, ``t_A = R t_B + p x f_A``, the same
  as ``pin.SE3(R, p).act(pin.Force(w_B))``.
* Planar frictional joints (circular patches) use a contact frame whose **y axis is the
  contact normal**. Friction resists ``(f_x, f_z, m_y)``; ``f_y, m_x, m_z`` are resisted by
  geometry (non-penetration, assumed unlimited).
* Ellipsoidal limit surface, ``k = TORSION_FACTOR * r``, ``n`` pads each pressed with ``N``:
  ``v = (fx^2 + fz^2) / (n mu N)^2 + my^2 / (k n mu N)^2``, stable iff ``v <= 1`` and
  ``N >= 0``.
* Patch contacts (beam, vegetable on a table) are point contacts at the patch corners with
  Coulomb friction; the object is in equilibrium iff contact forces ``f_i`` in their cones
  satisfy ``sum_i [f_i; c_i x f_i] + w_ext = 0`` (``w_ext`` about the frame origin, the
  wrench applied to the object by everything except the patch contacts).
* Robot joints: ``tau = J^T w + g`` with ``J`` the 6 x n LOCAL_WORLD_ALIGNED frame Jacobian
  at the point where the robot exerts ``w`` on the environment (world-aligned axes).
* World z is up; gravity is ``[0, 0, -m g]``.

Numeric patch checks: :func:`patch_equilibrium` (verdict, forces, residual) uses NNLS
(polyhedral) or NNLS column generation (exact cone); :func:`patch_scale_interval` /
:func:`patch_scale_margin` give how far the task wrench can be scaled before the patch slips
or tips (LPs for the polyhedral cone, bisection on the exact verdict for the soc cone).

Sign conventions for residuals: CasADi "residual" functions return expressions that must
be ``<= 0`` (limit surface, cone, torque) or ``== 0`` (equilibrium); the extra
non-negativity conditions (``N >= 0``, ``f_n >= 0``, ``lam >= 0``) are stated per function.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import casadi as ca
import numpy as np

from lgpforce.tracing import traced

__all__ = [
    "GRAVITY",
    "NORMAL_FROM_LOAD",
    "PADS",
    "TORSION_FACTOR",
    "CircularPatch",
    "CornerPatch",
    "JointKind",
    "PatchResult",
    "ScaleInterval",
    "friction_cone_residual",
    "gravity_wrench",
    "gravity_wrench_ca",
    "inverse_transform_wrench",
    "inverse_transform_wrench_ca",
    "joint_torques",
    "joint_torques_ca",
    "limit_surface_residual",
    "limit_surface_residual_ca",
    "limit_surface_stable",
    "limit_surface_value",
    "limit_surface_value_ca",
    "normal_force",
    "normal_force_ca",
    "patch_cone_residuals_soc_ca",
    "patch_equilibrium",
    "patch_equilibrium_residual_ca",
    "patch_equilibrium_residual_soc_ca",
    "patch_feasible_batch",
    "patch_generator_matrix",
    "patch_generator_matrix_ca",
    "patch_scale_interval",
    "patch_scale_margin",
    "point_force_wrench",
    "point_force_wrench_ca",
    "tangent_basis",
    "torque_limit_residuals_ca",
    "torque_limit_value",
    "torque_limit_value_ca",
    "transform_wrench",
    "transform_wrench_ca",
]

#: ``k = TORSION_FACTOR * r`` for a circular patch of radius ``r`` (uniform pressure).
TORSION_FACTOR = 0.6
#: Standard gravity, m/s^2 (world z up).
GRAVITY = 9.81


class JointKind(StrEnum):
    """Joint kinds of a forceful kinematic chain; the values are the names used in reports."""

    ROBOT_JOINTS = "robot_joints"
    GRASP = "grasp"
    ROBOT_CONTACT = "robot_contact"
    VISE = "vise"
    SURFACE_ROUND = "surface_round"
    PATCH = "patch"


#: Number of pads of each circular-patch joint kind (each pad pressed with ``N``).
PADS: dict[JointKind, int] = {
    JointKind.GRASP: 2,
    JointKind.ROBOT_CONTACT: 1,
    JointKind.VISE: 2,
    JointKind.SURFACE_ROUND: 1,
}

#: Circular-patch kinds whose normal force comes from the load (see :func:`normal_force`);
#: the others (grasp, vise) have a prescribed clamping force per pad.
NORMAL_FROM_LOAD: frozenset[JointKind] = frozenset(
    {JointKind.ROBOT_CONTACT, JointKind.SURFACE_ROUND}
)

CasadiExpr = ca.SX | ca.MX | ca.DM
ArrayLike = Any  # numpy-convertible input


# --------------------------------------------------------------------------------------
# Backends: the same formula evaluated with numpy (batched, last axis = components) or
# CasADi (column vectors).
# --------------------------------------------------------------------------------------
class _NumpyOps:
    @staticmethod
    def comp(v: np.ndarray, i: int) -> np.ndarray:
        return v[..., i]

    @staticmethod
    def seg(v: np.ndarray, a: int, b: int) -> np.ndarray:
        return v[..., a:b]

    @staticmethod
    def cat(*parts: np.ndarray) -> np.ndarray:
        lead = np.broadcast_shapes(*(q.shape[:-1] for q in parts))
        return np.concatenate([np.broadcast_to(q, lead + q.shape[-1:]) for q in parts], axis=-1)

    @staticmethod
    def matvec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.einsum("...ij,...j->...i", m, v)

    @staticmethod
    def mat_t_vec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.einsum("...ji,...j->...i", m, v)

    @staticmethod
    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.cross(a, b)


class _CasadiOps:
    @staticmethod
    def comp(v: CasadiExpr, i: int) -> CasadiExpr:
        return v[i]

    @staticmethod
    def seg(v: CasadiExpr, a: int, b: int) -> CasadiExpr:
        return v[a:b]

    @staticmethod
    def cat(*parts: CasadiExpr) -> CasadiExpr:
        return ca.vertcat(*parts)

    @staticmethod
    def matvec(m: CasadiExpr, v: CasadiExpr) -> CasadiExpr:
        return ca.mtimes(m, v)

    @staticmethod
    def mat_t_vec(m: CasadiExpr, v: CasadiExpr) -> CasadiExpr:
        return ca.mtimes(m.T, v)

    @staticmethod
    def cross(a: CasadiExpr, b: CasadiExpr) -> CasadiExpr:
        return ca.cross(a, b)


def _np(x: ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _is_ca(x: Any) -> bool:
    return isinstance(x, ca.SX | ca.MX | ca.DM)


def _ca(x: Any) -> CasadiExpr:
    """Convert to a CasADi matrix (numpy/lists -> DM); CasADi inputs pass through."""
    if _is_ca(x):
        return x
    if isinstance(x, list | tuple) and any(_is_ca(e) for e in x):
        return ca.vertcat(*[_ca(e) for e in x])
    return ca.DM(np.asarray(x, dtype=float))


def _col(x: Any) -> CasadiExpr:
    """CasADi column vector (a row vector is transposed)."""
    m = _ca(x)
    if m.shape[1] != 1 and m.shape[0] == 1:
        m = m.T
    return m


def _rows_ca(x: Any, width: int = 3) -> list[CasadiExpr]:
    """Split ``(n, width)`` rows, a flat ``width*n`` vector, or a sequence into columns."""
    if isinstance(x, list | tuple):
        return [_col(e) for e in x]
    m = _ca(x)
    if m.shape[1] == width:
        return [m[i, :].T for i in range(m.shape[0])]
    if m.shape[1] == 1 and m.shape[0] % width == 0:
        return [m[width * i : width * (i + 1)] for i in range(m.shape[0] // width)]
    raise ValueError(f"expected (n, {width}) rows or a flat vector, got shape {m.shape}")


def _is_numeric(x: Any) -> bool:
    if isinstance(x, ca.DM):
        return True
    if isinstance(x, ca.SX | ca.MX):
        return bool(x.is_constant())
    if isinstance(x, list | tuple):
        return all(_is_numeric(e) for e in x)
    return True


def _to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, list | tuple) and any(_is_ca(e) for e in x):
        return np.array([_to_numpy(e).ravel() for e in x])
    if isinstance(x, ca.SX | ca.MX):
        x = ca.evalf(x)
    return np.array(x, dtype=float) if isinstance(x, ca.DM) else _np(x)


# --------------------------------------------------------------------------------------
# Wrench transforms and point-force wrenches
# --------------------------------------------------------------------------------------
def _transform_wrench(ops: Any, R: Any, p: Any, w: Any) -> Any:
    f = ops.matvec(R, ops.seg(w, 0, 3))
    t = ops.matvec(R, ops.seg(w, 3, 6)) + ops.cross(p, f)
    return ops.cat(f, t)


def _inverse_transform_wrench(ops: Any, R: Any, p: Any, w: Any) -> Any:
    f = ops.seg(w, 0, 3)
    t = ops.seg(w, 3, 6) - ops.cross(p, f)
    return ops.cat(ops.mat_t_vec(R, f), ops.mat_t_vec(R, t))


def _point_force_wrench(ops: Any, point: Any, force: Any) -> Any:
    return ops.cat(force, ops.cross(point, force))


def transform_wrench(R: ArrayLike, p: ArrayLike, w_B: ArrayLike) -> np.ndarray:
    """Wrench in B (about B's origin) -> wrench in A (about A's origin); = ``SE3.act``.

    Batched: ``R (...,3,3)``, ``p (...,3)``, ``w_B (...,6)`` broadcast together.
    """
    return _transform_wrench(_NumpyOps, _np(R), _np(p), _np(w_B))


def inverse_transform_wrench(R: ArrayLike, p: ArrayLike, w_A: ArrayLike) -> np.ndarray:
    """Wrench in A -> wrench in B for the pose ``(R, p)`` of B in A; = ``SE3.actInv``."""
    return _inverse_transform_wrench(_NumpyOps, _np(R), _np(p), _np(w_A))


@traced
def transform_wrench_ca(R: Any, p: Any, w_B: Any) -> CasadiExpr:
    """CasADi form of :func:`transform_wrench` (R 3x3, p 3, w 6; returns a 6x1 column)."""
    return _transform_wrench(_CasadiOps, _ca(R), _col(p), _col(w_B))


@traced
def inverse_transform_wrench_ca(R: Any, p: Any, w_A: Any) -> CasadiExpr:
    """CasADi form of :func:`inverse_transform_wrench`."""
    return _inverse_transform_wrench(_CasadiOps, _ca(R), _col(p), _col(w_A))


def point_force_wrench(point: ArrayLike, force: ArrayLike) -> np.ndarray:
    """Wrench ``[f; point x f]`` of a force applied at ``point`` (about the frame origin)."""
    return _point_force_wrench(_NumpyOps, _np(point), _np(force))


@traced
def point_force_wrench_ca(point: Any, force: Any) -> CasadiExpr:
    """CasADi form of :func:`point_force_wrench`."""
    return _point_force_wrench(_CasadiOps, _col(point), _col(force))


def gravity_wrench(mass: ArrayLike, com_point: ArrayLike, g: float = GRAVITY) -> np.ndarray:
    """Wrench of the weight ``[0, 0, -m g]`` acting at ``com_point`` (world frame, z up)."""
    m = _np(mass)[..., None]
    force = m * np.array([0.0, 0.0, -g])
    return point_force_wrench(com_point, force)


@traced
def gravity_wrench_ca(mass: Any, com_point: Any, g: float = GRAVITY) -> CasadiExpr:
    """CasADi form of :func:`gravity_wrench` (``mass`` may be symbolic)."""
    m = _ca(mass)
    force = ca.vertcat(0 * m, 0 * m, -g * m)
    return point_force_wrench_ca(com_point, force)


# --------------------------------------------------------------------------------------
# Small circular patch: ellipsoidal limit surface
# --------------------------------------------------------------------------------------
def _limit_surface_terms(
    fx: Any, fz: Any, my: Any, mu: Any, N: Any, r: Any, pads: Any
) -> tuple[Any, Any]:
    """The physics, once: friction load ``fx^2 + fz^2 + (my/k)^2`` and capacity ``n mu N``."""
    k = TORSION_FACTOR * r
    load = fx**2 + fz**2 + (my / k) ** 2
    capacity = pads * mu * N
    return load, capacity


def _friction_components(ops: Any, w: Any) -> tuple[Any, Any, Any]:
    return ops.comp(w, 0), ops.comp(w, 2), ops.comp(w, 4)


def normal_force(w_load_contact: ArrayLike) -> np.ndarray:
    """Normal force ``N = -f_y`` of a contact loaded by ``w_load_contact`` (batched).

    ``w_load_contact`` is the wrench applied TO the object by everything except the
    supporting body, in the contact frame whose y axis points from the supporting body into
    the object. A compressive load pushes along -y, so ``N > 0``; ``N < 0`` means the
    contact separates. Round object on a surface: object = the bottle, y = up. Palm or
    fingertip pressing an object: object = the robot link, y = from the pressed object into
    the link, load = the wrench the robot exerts through the link.
    """
    return -_np(w_load_contact)[..., 1]


def normal_force_ca(w_load_contact: Any) -> CasadiExpr:
    """CasADi form of :func:`normal_force`."""
    return -_col(w_load_contact)[1]


def limit_surface_value(
    w_contact: ArrayLike, mu: ArrayLike, N: ArrayLike, r: ArrayLike, pads: ArrayLike = 1
) -> np.ndarray:
    """Ellipsoidal limit-surface value ``v`` (stable iff ``v <= 1``); batched, broadcast.

    ``v = (fx^2 + fz^2)/(n mu N)^2 + my^2/(k n mu N)^2``, ``k = 0.6 r`` (``r > 0``). When the
    capacity ``n mu N`` is not positive: ``v = +inf`` if ``N < 0`` (separation) or the
    friction load is nonzero, else ``0``. So ``v <= 1`` alone is the full verdict.
    """
    w = _np(w_contact)
    fx, fz, my = _friction_components(_NumpyOps, w)
    N = _np(N)
    load, cap = _limit_surface_terms(fx, fz, my, _np(mu), N, _np(r), _np(pads))
    load, cap, N = np.broadcast_arrays(load, cap, N)
    out = np.where(load > 0.0, np.inf, 0.0)
    pos = cap > 0.0
    out = np.where(pos, load / np.where(pos, cap, 1.0) ** 2, out)
    out = np.where(N < 0.0, np.inf, out)
    return out if out.ndim else out[()]


def limit_surface_stable(
    w_contact: ArrayLike, mu: ArrayLike, N: ArrayLike, r: ArrayLike, pads: ArrayLike = 1
) -> np.ndarray:
    """Boolean verdict ``limit_surface_value(...) <= 1`` (batched)."""
    return limit_surface_value(w_contact, mu, N, r, pads) <= 1.0


def limit_surface_residual(
    w_contact: ArrayLike, mu: ArrayLike, N: ArrayLike, r: ArrayLike, pads: ArrayLike = 1
) -> np.ndarray:
    """Squared cone residual ``fx^2 + fz^2 + (my/k)^2 - (n mu N)^2`` (numpy, batched)."""
    fx, fz, my = _friction_components(_NumpyOps, _np(w_contact))
    load, cap = _limit_surface_terms(fx, fz, my, _np(mu), _np(N), _np(r), _np(pads))
    return load - cap**2


@traced
def limit_surface_residual_ca(w_contact: Any, mu: Any, N: Any, r: Any, pads: Any = 1) -> CasadiExpr:
    """Smooth NLP constraint ``fx^2 + fz^2 + (my/k)^2 - (n mu N)^2 <= 0`` (with ``N >= 0``).

    For fixed ``mu, r`` this is a second-order cone in ``(w_contact, N)``.
    """
    fx, fz, my = _friction_components(_CasadiOps, _col(w_contact))
    load, cap = _limit_surface_terms(fx, fz, my, _ca(mu), _ca(N), _ca(r), _ca(pads))
    return load - cap**2


@traced
def limit_surface_value_ca(w_contact: Any, mu: Any, N: Any, r: Any, pads: Any = 1) -> CasadiExpr:
    """Ratio form of the limit surface (for reporting); same edge cases as the numpy form."""
    fx, fz, my = _friction_components(_CasadiOps, _col(w_contact))
    N = _ca(N)
    load, cap = _limit_surface_terms(fx, fz, my, _ca(mu), N, _ca(r), _ca(pads))
    inf = ca.DM(np.inf)
    degenerate = ca.if_else(load > 0, inf, 0)
    ratio = ca.if_else(cap > 0, load / ca.if_else(cap > 0, cap, 1) ** 2, degenerate)
    return ca.if_else(N < 0, inf, ratio)


@dataclass(frozen=True)
class CircularPatch:
    """Parameters of a small circular patch (grasp, fingertip, palm, vise, round object).

    ``normal_force`` is the clamping force per pad; ``None`` means it comes from the load
    (:func:`normal_force`), as for a round object on a surface or a pressing palm.
    """

    mu: float
    radius: float
    pads: int = 1
    normal_force: float | None = None

    @classmethod
    def of_kind(
        cls, kind: JointKind | str, mu: float, radius: float, normal_force: float | None = None
    ) -> CircularPatch:
        """Patch of a circular joint kind with the kind's pad count."""
        kind = JointKind(kind)
        if kind not in PADS:
            raise ValueError(f"{kind.value!r} is not a circular-patch joint kind")
        if normal_force is None and kind not in NORMAL_FROM_LOAD:
            raise ValueError(f"{kind.value!r} needs a prescribed normal force")
        return cls(mu=mu, radius=radius, pads=PADS[kind], normal_force=normal_force)

    def normal(self, w_contact: ArrayLike) -> np.ndarray:
        """Normal force per pad used for ``w_contact`` (prescribed or from the load)."""
        if self.normal_force is not None:
            return np.broadcast_to(float(self.normal_force), _np(w_contact).shape[:-1])
        return normal_force(w_contact)

    def value(self, w_contact: ArrayLike) -> np.ndarray:
        """Limit-surface value of the contact wrench (batched)."""
        return limit_surface_value(
            w_contact, self.mu, self.normal(w_contact), self.radius, self.pads
        )

    def residual_ca(self, w_contact: Any, N: Any = None) -> CasadiExpr:
        """NLP residual (<= 0, with N >= 0); ``N`` overrides the normal force (e.g. a
        decision variable), else the prescribed one or the one from the load."""
        if N is None:
            N = self.normal_force if self.normal_force is not None else normal_force_ca(w_contact)
        return limit_surface_residual_ca(w_contact, self.mu, N, self.radius, self.pads)


# --------------------------------------------------------------------------------------
# Robot joint torque limits
# --------------------------------------------------------------------------------------
def _joint_torques(ops: Any, J: Any, w: Any, g: Any) -> Any:
    return ops.mat_t_vec(J, w) + g


def joint_torques(J: ArrayLike, w: ArrayLike, g: ArrayLike) -> np.ndarray:
    """``tau = J^T w + g`` (batched: ``J (...,6,n)``, ``w (...,6)``, ``g (...,n)``)."""
    return _joint_torques(_NumpyOps, _np(J), _np(w), _np(g))


@traced
def joint_torques_ca(J: Any, w: Any, g: Any) -> CasadiExpr:
    """CasADi form of :func:`joint_torques`."""
    return _joint_torques(_CasadiOps, _ca(J), _col(w), _col(g))


def torque_limit_value(J: ArrayLike, w: ArrayLike, g: ArrayLike, tau_lim: ArrayLike) -> np.ndarray:
    """``max_i |tau_i| / tau_lim_i`` (stable iff ``<= 1``), batched over leading dims."""
    tau = joint_torques(J, w, g)
    return np.max(np.abs(tau) / _np(tau_lim), axis=-1)


@traced
def torque_limit_value_ca(J: Any, w: Any, g: Any, tau_lim: Any) -> CasadiExpr:
    """CasADi form of :func:`torque_limit_value` (for reporting; not smooth)."""
    tau = joint_torques_ca(J, w, g)
    return ca.mmax(ca.fabs(tau) / _col(tau_lim))


@traced
def torque_limit_residuals_ca(J: Any, w: Any, g: Any, tau_lim: Any) -> CasadiExpr:
    """NLP residuals ``[tau - tau_lim; -tau - tau_lim] <= 0`` (2n x 1)."""
    tau = joint_torques_ca(J, w, g)
    lim = _col(tau_lim)
    return ca.vertcat(tau - lim, -tau - lim)


# --------------------------------------------------------------------------------------
# Patch contacts: point contacts at the corners with Coulomb friction
# --------------------------------------------------------------------------------------
def tangent_basis(normals: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangents ``(t1, t2)`` of (unit-normalised) normals, ``t2 = n x t1``.

    Deterministic rule: ``t1`` is world x projected onto the tangent plane, or world y when
    ``|n_x| >= 0.9``. For ``n = +z`` this gives ``t1 = x``, ``t2 = y``.
    """
    n = _np(normals)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    ref = np.where(np.abs(n[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    t1 = ref - np.sum(ref * n, axis=-1, keepdims=True) * n
    t1 = t1 / np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(n, t1)


def _pyramid_directions(n: Any, t1: Any, t2: Any, mu: Any) -> list[Any]:
    """The 4 generators of the polyhedral cone at one contact (the physics, once)."""
    return [n + mu * t1, n - mu * t1, n + mu * t2, n - mu * t2]


def _soc_cone_terms(f_dot_f: Any, f_n: Any, mu: Any) -> Any:
    """``||f_t||^2 - (mu f_n)^2`` written basis-free: ``|f|^2 - (1 + mu^2) f_n^2``."""
    return f_dot_f - (1.0 + mu**2) * f_n**2


def _patch_arrays(
    points: ArrayLike, normals: ArrayLike, mu: ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = _np(points).reshape(-1, 3)
    n = np.broadcast_to(_np(normals), c.shape)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    m = np.broadcast_to(_np(mu), (c.shape[0],)).astype(float)
    return c, n, m


def _pyramid_dirs_np(
    n: np.ndarray, mu: np.ndarray, tangents: tuple[ArrayLike, ArrayLike] | None
) -> np.ndarray:
    t1, t2 = tangent_basis(n) if tangents is None else (_np(tangents[0]), _np(tangents[1]))
    t1 = np.broadcast_to(t1, n.shape)
    t2 = np.broadcast_to(t2, n.shape)
    dirs = _pyramid_directions(n, t1, t2, mu[:, None])
    return np.stack(dirs, axis=1)  # (n, 4, 3)


def _columns_np(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Wrench columns ``[d; c x d]`` of force directions ``dirs (k,3)`` at ``points (k,3)``."""
    return point_force_wrench(points, dirs).T


def patch_generator_matrix(
    points: ArrayLike,
    normals: ArrayLike,
    mu: ArrayLike,
    tangents: tuple[ArrayLike, ArrayLike] | None = None,
) -> np.ndarray:
    """Polyhedral generator matrix ``G (6, 4n)``: column ``4i+j`` is ``[g_ij; c_i x g_ij]``.

    ``g_i0..3 = n_i + mu t1, n_i - mu t1, n_i + mu t2, n_i - mu t2`` (unit ``n_i`` pointing
    into the object; ``t1, t2`` from :func:`tangent_basis` unless given). ``mu`` may be per
    contact. Contact force ``f_i = sum_j lam_ij g_ij``.
    """
    c, n, m = _patch_arrays(points, normals, mu)
    dirs = _pyramid_dirs_np(n, m, tangents)
    return _columns_np(np.repeat(c, 4, axis=0), dirs.reshape(-1, 3))


def friction_cone_residual(
    normals: ArrayLike, mu: ArrayLike, forces: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Exact cone: ``(||f_t||^2 - (mu f_n)^2, f_n)``; stable iff first <= 0 and f_n >= 0."""
    f = _np(forces)
    n = _np(normals)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    f_n = np.sum(f * n, axis=-1)
    return _soc_cone_terms(np.sum(f * f, axis=-1), f_n, _np(mu)), f_n


@dataclass(frozen=True)
class PatchResult:
    """Outcome of :func:`patch_equilibrium`.

    ``forces (n,3)``: contact forces on the object at the least-squares solution;
    ``residual``: ``||sum_i [f_i; c_i x f_i] + w_ext||`` there (~0 iff feasible);
    ``lam``: generator weights ``(4n,)`` for the polyhedral cone (None for soc);
    ``iterations``: column-generation rounds (soc) or 1.
    """

    feasible: bool
    forces: np.ndarray
    residual: float
    lam: np.ndarray | None = None
    iterations: int = 1


#: scipy's NNLS, once loaded (:func:`_nnls`).
_NNLS: Callable[..., tuple[np.ndarray, float]] | None = None
#: The compiled module behind ``scipy.optimize.nnls`` (scipy 1.17; checked when loaded).
_NNLS_CORE = "scipy.optimize._slsqplib"


def _nnls() -> Callable[..., tuple[np.ndarray, float]]:
    """scipy's NNLS (compiled Lawson-Hanson: ``scipy.optimize.nnls``), loaded on first use.

    Importing the ``scipy.optimize`` package takes 0.4-0.6 s (its other solvers, mostly
    ``scipy.linalg``), of which NNLS needs none: unless the package is imported already,
    only its compiled core (``scipy.optimize._slsqplib``) is loaded, in a few milliseconds,
    and called the way ``scipy.optimize.nnls`` calls it (the same arrays, so the same
    numbers bit for bit). A scipy without that core falls back to the package."""
    global _NNLS
    if _NNLS is None:
        core = None if "scipy.optimize" in sys.modules else _load_nnls_core()
        if core is None:
            from scipy.optimize import nnls as _NNLS
        else:
            _NNLS = _core_nnls(core)
    return _NNLS


def _load_nnls_core() -> Any:
    """``scipy.optimize._slsqplib`` loaded without running ``scipy/optimize/__init__`` or
    even ``scipy/__init__`` (20-25 ms in a fresh process; the package is only looked up),
    registered under its own name so that a later import of the package reuses it; None
    when this scipy has no such module or its ``nnls`` is not the one expected."""
    import importlib.machinery
    import importlib.util

    try:
        module = sys.modules.get(_NNLS_CORE)
        if module is None:
            package = importlib.util.find_spec("scipy")
            if package is None or not package.submodule_search_locations:
                return None
            found = importlib.machinery.PathFinder.find_spec(
                _NNLS_CORE.rpartition(".")[2],
                [f"{path}/optimize" for path in package.submodule_search_locations])
            if found is None or not isinstance(found.loader,
                                               importlib.machinery.ExtensionFileLoader):
                return None
            spec = importlib.util.spec_from_file_location(_NNLS_CORE, found.origin)
            if spec is None or spec.loader is None:
                return None
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            sys.modules[_NNLS_CORE] = module
        core = module.nnls
        # the expected signature: (A C-ordered, b, maxiter) -> (x, rnorm, info)
        x, _rnorm, info = core(np.eye(2), np.array([1.0, -1.0]), 6)
    except Exception:  # noqa: BLE001 - any other scipy layout: use the package
        return None
    return core if info == 1 and np.allclose(x, [1.0, 0.0]) else None


def _core_nnls(core: Any) -> Callable[..., tuple[np.ndarray, float]]:
    def nnls(A: ArrayLike, b: ArrayLike, maxiter: int | None = None
             ) -> tuple[np.ndarray, float]:
        """``scipy.optimize.nnls(A, b, maxiter=maxiter)`` (its input handling, its error)."""
        A = np.asarray_chkfinite(A, dtype=np.float64, order="C")
        b = np.asarray_chkfinite(b, dtype=np.float64).reshape(-1)
        if A.ndim != 2 or A.shape[0] != b.shape[0]:
            raise ValueError(f"nnls: A {A.shape} and b {b.shape} do not match")
        x, rnorm, info = core(A, b, maxiter or 3 * A.shape[1])
        if info == 3:
            raise RuntimeError("Maximum number of iterations reached.")
        return x, rnorm

    nnls.core = core  # type: ignore[attr-defined]  # for _nnls_batch
    return nnls


def _nnls_batch(A: np.ndarray, b: np.ndarray, maxiter: int) -> np.ndarray:
    """The NNLS solutions ``(B, n)`` of the cases ``A[i] (m, n)``, ``b[i] (m,)``: what
    :func:`_nnls` gives case by case, its inputs checked once for the whole batch (the
    per-case checks were half the time of a Monte Carlo batch)."""
    nnls = _nnls()
    core = getattr(nnls, "core", None)
    if core is None:  # scipy's own function
        return np.array([nnls(A[i], b[i], maxiter=maxiter)[0] for i in range(A.shape[0])])
    A = np.ascontiguousarray(A, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    if not (np.isfinite(A).all() and np.isfinite(b).all()):
        raise ValueError("array must not contain infs or NaNs")
    out = np.empty((A.shape[0], A.shape[2]))
    for i in range(A.shape[0]):
        out[i], _rnorm, info = core(A[i], b[i], maxiter)
        if info == 3:
            raise RuntimeError("Maximum number of iterations reached.")
    return out


def _feasible_tol(w_ext: np.ndarray, rtol: float) -> float:
    return rtol * float(np.linalg.norm(w_ext)) + 1e-12


def _solve_polyhedral(
    c: np.ndarray,
    n: np.ndarray,
    m: np.ndarray,
    w: np.ndarray,
    tangents: tuple[ArrayLike, ArrayLike] | None,
    rtol: float,
) -> PatchResult:
    dirs = _pyramid_dirs_np(n, m, tangents)
    G = _columns_np(np.repeat(c, 4, axis=0), dirs.reshape(-1, 3))
    lam, _ = _nnls()(G, -w, maxiter=50 * G.shape[1])
    res = float(np.linalg.norm(G @ lam + w))  # nnls' own rnorm can be 0 when it is not
    forces = np.einsum("ij,ijk->ik", lam.reshape(-1, 4), dirs)
    return PatchResult(bool(res <= _feasible_tol(w, rtol)), forces, float(res), lam, 1)


def _solve_soc(
    c: np.ndarray,
    n: np.ndarray,
    m: np.ndarray,
    w: np.ndarray,
    tangents: tuple[ArrayLike, ArrayLike] | None,
    rtol: float,
    max_iter: int,
    pool: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[PatchResult, np.ndarray, np.ndarray]:
    """Column generation: NNLS over a growing set of cone-boundary generators.

    Each round solves ``min ||A lam + w||, lam >= 0`` exactly (NNLS) over the current
    generators (an inner approximation of the cones). With ``r = A lam + w`` and
    ``g_i = r_f + r_t x c_i``, the solution is optimal over the exact cones iff every
    ``g_i`` lies in the dual cone, ``g_i.n_i >= mu ||g_i,t||``; otherwise the most descending
    generator ``n_i - mu g_t/||g_t||`` of each violating contact is added. A zero residual
    certifies feasibility (generators lie in the cones); an optimal nonzero residual is a
    Farkas certificate of infeasibility. Stops when no new direction (up to 1e-12 in
    cosine) would be added. ``pool``: extra starting directions ``(dirs (k,3), owner (k,))``.
    Returns the result and the directions/owners with positive weight (a warm-start pool).
    """
    nnls = _nnls()
    k = c.shape[0]
    D = _pyramid_dirs_np(n, m, tangents).reshape(-1, 3)
    own = np.repeat(np.arange(k), 4)
    if pool is not None and len(pool[0]):
        D = np.vstack([D, pool[0]])
        own = np.concatenate([own, pool[1]])
    tol = _feasible_tol(w, rtol)
    unit = D / np.linalg.norm(D, axis=1, keepdims=True)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - the count is reported
        A = _columns_np(c[own], D)
        lam, _ = nnls(A, -w, maxiter=50 * A.shape[1])
        r = A @ lam + w
        res = float(np.linalg.norm(r))  # recomputed: nnls' rnorm is 0 on a full passive set
        if res <= tol:
            break
        g = r[:3] + np.cross(r[3:], c)  # (k, 3): A_i^T r
        g_n = np.sum(g * n, axis=1)
        g_t = g - g_n[:, None] * n
        g_tn = np.linalg.norm(g_t, axis=1)
        gain = g_n - m * g_tn
        new_dirs = n - m[:, None] * g_t / np.maximum(g_tn, 1e-300)[:, None]
        col_norm = np.linalg.norm(point_force_wrench(c, new_dirs), axis=1)
        added = False
        for i in np.flatnonzero(gain < -1e-12 * res * col_norm):
            u = new_dirs[i] / np.linalg.norm(new_dirs[i])
            if np.max(unit[own == i] @ u) > 1.0 - 1e-12:
                continue  # already there: no further progress possible at this contact
            D = np.vstack([D, new_dirs[i]])
            unit = np.vstack([unit, u])
            own = np.append(own, i)
            added = True
        if not added:
            break
    forces = np.zeros((k, 3))
    np.add.at(forces, own, lam[:, None] * D)
    keep = lam > 0
    result = PatchResult(bool(res <= tol), forces, res, None, it)
    return result, D[keep], own[keep]


def patch_equilibrium(
    points: ArrayLike,
    normals: ArrayLike,
    mu: ArrayLike,
    w_ext: ArrayLike,
    cone: str = "polyhedral",
    *,
    tangents: tuple[ArrayLike, ArrayLike] | None = None,
    rtol: float = 1e-9,
    max_iter: int = 300,
) -> PatchResult:
    """Static equilibrium of an object on point contacts under the external wrench ``w_ext``.

    Feasible iff contact forces ``f_i`` in their friction cones satisfy
    ``sum_i [f_i; c_i x f_i] + w_ext = 0`` (``points (n,3)``, ``normals`` (n,3) or (3,)
    pointing into the object, ``mu`` scalar or (n,), ``w_ext (6,)``, all in one frame, about
    its origin). ``cone``: ``"polyhedral"`` (4 generators per contact) or ``"soc"``.

    Method: ``scipy.optimize.nnls`` on ``min ||G lam + w_ext||, lam >= 0``. Lawson-Hanson is
    an exact, finitely terminating active-set method, so the verdict is a plain residual
    test (``residual <= rtol ||w_ext||``) with no infeasibility-detection tolerance to tune,
    the residual doubles as a distance to feasibility, and the 6 x 4n problem is solved in
    ~20 us (a QP solver's infeasibility detection is tolerance-driven and slower to set up).
    ``"soc"`` uses NNLS inside exact column generation (see ``_solve_soc``).
    """
    c, n, m = _patch_arrays(points, normals, mu)
    w = _np(w_ext).reshape(6)
    if cone == "polyhedral":
        return _solve_polyhedral(c, n, m, w, tangents, rtol)
    if cone == "soc":
        return _solve_soc(c, n, m, w, tangents, rtol, max_iter)[0]
    raise ValueError(f"cone must be 'polyhedral' or 'soc', got {cone!r}")


def patch_feasible_batch(
    points: ArrayLike,
    normals: ArrayLike,
    mu: ArrayLike,
    w_ext: ArrayLike,
    cone: str = "polyhedral",
) -> np.ndarray:
    """Verdicts of :func:`patch_equilibrium` over a batch (loops; ~20 us per polyhedral case).

    ``points (B,n,3)`` or ``(n,3)``, ``normals (B,n,3)/(n,3)/(3,)``, ``mu (B,)``/scalar/
    ``(B,n)``, ``w_ext (B,6)``; returns ``bool (B,)``.
    """
    w = _np(w_ext).reshape(-1, 6)
    B = w.shape[0]
    P = _np(points)
    P = np.broadcast_to(P, (B,) + P.shape[-2:])
    Nn = np.broadcast_to(_np(normals), P.shape)
    M = _np(mu)
    M = np.broadcast_to(M[:, None] if M.ndim == 1 else M, (B, P.shape[1]))
    if cone != "polyhedral":
        return np.array([patch_equilibrium(P[b], Nn[b], M[b], w[b], cone).feasible
                         for b in range(B)])
    # the generator matrices of the whole batch at once; one exact NNLS per case
    n = Nn / np.linalg.norm(Nn, axis=-1, keepdims=True)
    t1, t2 = tangent_basis(n)
    dirs = np.stack(_pyramid_directions(n, t1, t2, M[..., None]), axis=2)  # (B, k, 4, 3)
    pts = np.broadcast_to(P[:, :, None, :], dirs.shape)
    G = np.concatenate([dirs, np.cross(pts, dirs)], axis=-1).reshape(B, -1, 6)
    G = np.ascontiguousarray(np.swapaxes(G, 1, 2))  # (B, 6, 4k)
    lam = _nnls_batch(G, -w, 50 * G.shape[2])
    res = np.einsum("bij,bj->bi", G, lam) + w
    # (each case's residual norm against _feasible_tol(w, 1e-9), for the whole batch at once)
    return np.sqrt((res * res).sum(axis=1)) <= 1e-9 * np.sqrt((w * w).sum(axis=1)) + 1e-12


# --------------------------------------------------------------------------------------
# Feasibility margin: how far the task wrench can be scaled
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScaleInterval:
    """The (convex) set ``{s : w_fixed + s w_task is in equilibrium}`` = ``[lo, hi]``.

    Empty when ``lo > hi`` (then ``lo = +inf, hi = -inf``); ends may be infinite.
    """

    lo: float
    hi: float

    @property
    def empty(self) -> bool:
        return self.lo > self.hi

    def contains(self, s: float) -> bool:
        return self.lo <= s <= self.hi


_EMPTY = ScaleInterval(math.inf, -math.inf)
_S_BOUND = 1e9


def _lp_interval(G: np.ndarray, w_fixed: np.ndarray, w_task: np.ndarray) -> ScaleInterval:
    """min/max s s.t. G lam + s w_task = -w_fixed, lam >= 0 (two HiGHS LPs)."""
    from scipy.optimize import linprog

    k = G.shape[1]
    A = np.hstack([G, w_task[:, None]])
    bounds = [(0.0, None)] * k + [(-_S_BOUND, _S_BOUND)]
    ends = []
    for sign in (1.0, -1.0):  # minimise s, then maximise s
        cost = np.zeros(k + 1)
        cost[-1] = sign
        res = linprog(cost, A_eq=A, b_eq=-w_fixed, bounds=bounds, method="highs")
        if res.status == 2:
            return _EMPTY
        if res.status != 0:
            raise RuntimeError(f"LP failed: {res.message}")
        s = float(res.x[-1])
        ends.append(-sign * math.inf if abs(s) >= 0.999 * _S_BOUND else s)
    lo, hi = ends
    return ScaleInterval(lo, hi)


def _gon_generator_matrix(
    c: np.ndarray, n: np.ndarray, m: np.ndarray, sides: int, outer: bool
) -> np.ndarray:
    """Pyramid with ``sides`` generators inscribed in (or circumscribing) each exact cone."""
    t1, t2 = tangent_basis(n)
    ang = 2 * np.pi * np.arange(sides) / sides
    scale = m / math.cos(math.pi / sides) if outer else m
    d = n[:, None, :] + scale[:, None, None] * (
        np.cos(ang)[None, :, None] * t1[:, None, :] + np.sin(ang)[None, :, None] * t2[:, None, :]
    )
    return _columns_np(np.repeat(c, sides, axis=0), d.reshape(-1, 3))


def _edge(feasible: Callable[[float], bool], a: float, b: float, rtol: float) -> float:
    """Boundary of a convex feasible set of s between feasible ``a`` and ``b`` (maybe inf)."""
    if math.isinf(b):
        direction = math.copysign(1.0, b)
        step = max(1.0, abs(a))
        for _ in range(60):
            probe = a + direction * step
            if not feasible(probe):
                b = probe
                break
            a, step = probe, 2 * step
        else:
            return b
    for _ in range(200):
        if abs(b - a) <= rtol * max(1.0, abs(a)):
            break
        mid = 0.5 * (a + b)
        if feasible(mid):
            a = mid
        else:
            b = mid
    return a


def patch_scale_interval(
    points: ArrayLike,
    normals: ArrayLike,
    mu: ArrayLike,
    w_fixed: ArrayLike,
    w_task: ArrayLike,
    cone: str = "polyhedral",
    *,
    rtol: float = 1e-7,
) -> ScaleInterval:
    """Interval of scales ``s`` with ``w_fixed + s * w_task`` in equilibrium.

    ``w_fixed``: loads that do not scale (own gravity, weights); ``w_task``: the task wrench.
    Polyhedral: two exact LPs (HiGHS). SOC: bracketed by LPs on a 16-sided inscribed and a
    circumscribed pyramid, then bisection with the exact soc verdict to ``rtol``.
    """
    c, n, m = _patch_arrays(points, normals, mu)
    wf = _np(w_fixed).reshape(6)
    wt = _np(w_task).reshape(6)
    if cone == "polyhedral":
        return _lp_interval(patch_generator_matrix(c, n, m), wf, wt)
    if cone != "soc":
        raise ValueError(f"cone must be 'polyhedral' or 'soc', got {cone!r}")
    inner = _lp_interval(_gon_generator_matrix(c, n, m, 16, outer=False), wf, wt)
    outer = _lp_interval(_gon_generator_matrix(c, n, m, 16, outer=True), wf, wt)
    if outer.empty:
        return _EMPTY

    pool: list[tuple[np.ndarray, np.ndarray]] = []

    def feasible(s: float) -> bool:
        # warm start with the active directions of recent solves (they cluster at the edge)
        start = None
        if pool:
            start = (np.vstack([q[0] for q in pool]), np.concatenate([q[1] for q in pool]))
        result, dirs, owner = _solve_soc(c, n, m, wf + s * wt, None, 1e-9, 300, start)
        pool.append((dirs, owner))
        del pool[:-8]
        return result.feasible

    if inner.empty:  # rare: the feasible set is thinner than the pyramid gap
        ends = [e for e in (outer.lo, outer.hi) if math.isfinite(e)] or [0.0]
        lo_o = outer.lo if math.isfinite(outer.lo) else min(ends) - 1.0
        hi_o = outer.hi if math.isfinite(outer.hi) else max(ends) + 1.0
        seeds = [s for s in np.linspace(lo_o, hi_o, 33) if feasible(float(s))]
        if not seeds:
            return _EMPTY
        inner = ScaleInterval(float(seeds[0]), float(seeds[-1]))
    lo = _edge(feasible, inner.lo, outer.lo, rtol) if inner.lo > outer.lo else inner.lo
    hi = _edge(feasible, inner.hi, outer.hi, rtol) if inner.hi < outer.hi else inner.hi
    return ScaleInterval(lo, hi)


def patch_scale_margin(
    points: ArrayLike,
    normals: ArrayLike,
    mu: ArrayLike,
    w_fixed: ArrayLike,
    w_task: ArrayLike,
    cone: str = "polyhedral",
) -> float:
    """Signed robustness margin ``delta = min(hi - 1, 1 - lo)`` of :func:`patch_scale_interval`.

    The patch holds for every task-wrench scale in ``[1 - delta, 1 + delta]``; ``delta >= 0``
    iff it holds at scale 1; ``-inf`` if no scale works. (Robustness model "applied wrench
    x U[0.5, 1.5]" holds surely iff ``delta >= 0.5``, other parameters fixed.)
    """
    iv = patch_scale_interval(points, normals, mu, w_fixed, w_task, cone)
    if iv.empty:
        return -math.inf
    return min(iv.hi - 1.0, 1.0 - iv.lo)


@dataclass(frozen=True)
class CornerPatch:
    """Parameters of a general patch: corner points, normals (into the object), friction."""

    points: np.ndarray
    normals: np.ndarray
    mu: float
    cone: str = "polyhedral"

    def equilibrium(self, w_ext: ArrayLike) -> PatchResult:
        """:func:`patch_equilibrium` of this patch."""
        return patch_equilibrium(self.points, self.normals, self.mu, w_ext, self.cone)


# --------------------------------------------------------------------------------------
# Patch contacts, CasADi forms
# --------------------------------------------------------------------------------------
def _mu_at(mu: Any, i: int) -> Any:
    if _is_ca(mu):
        return mu[i] if mu.numel() > 1 else mu
    arr = np.asarray(mu, dtype=float)
    return float(arr.reshape(-1)[i]) if arr.size > 1 else float(arr)


def _unit_normals_ca(normals: Any, count: int) -> list[Any]:
    """Unit normals as CasADi columns; one normal is repeated for all ``count`` contacts."""
    if _is_numeric(normals):
        n = np.broadcast_to(_to_numpy(normals), (count, 3))
        return [ca.DM(v / np.linalg.norm(v)) for v in n]
    ns = _rows_ca(normals)
    if len(ns) == 1:
        ns = ns * count
    return [v / ca.norm_2(v) for v in ns]


def _normals_and_tangents_ca(
    normals: Any, count: int, tangents: tuple[Any, Any] | None
) -> tuple[list[Any], list[Any], list[Any]]:
    """Unit normals and tangents as CasADi columns (numeric normals use :func:`tangent_basis`)."""
    if _is_numeric(normals) and (tangents is None or _is_numeric(list(tangents))):
        n = np.broadcast_to(_to_numpy(normals), (count, 3))
        n = n / np.linalg.norm(n, axis=-1, keepdims=True)
        if tangents is None:
            t1, t2 = tangent_basis(n)
        else:
            t1 = np.broadcast_to(_to_numpy(tangents[0]), (count, 3))
            t2 = np.broadcast_to(_to_numpy(tangents[1]), (count, 3))
        return ([ca.DM(v) for v in n], [ca.DM(v) for v in t1], [ca.DM(v) for v in t2])
    ns = _unit_normals_ca(normals, count)
    if tangents is not None:
        t1s, t2s = _rows_ca(tangents[0]), _rows_ca(tangents[1])
        if len(t1s) == 1:
            t1s, t2s = t1s * count, t2s * count
        return ns, t1s, t2s
    # symbolic normals: project world x (singular when a normal is parallel to world x)
    ex = ca.DM([1.0, 0.0, 0.0])
    t1s = []
    for v in ns:
        t = ex - ca.dot(ex, v) * v
        t1s.append(t / ca.norm_2(t))
    return ns, t1s, [ca.cross(v, t) for v, t in zip(ns, t1s, strict=True)]


def patch_generator_matrix_ca(
    points: Any, normals: Any, mu: Any, tangents: tuple[Any, Any] | None = None
) -> CasadiExpr:
    """CasADi form of :func:`patch_generator_matrix` (6 x 4n).

    ``points``: (n,3) CasADi/numpy matrix, flat 3n vector, or a list of 3-vectors (may be
    symbolic: placements are decision variables). ``normals``: same layouts or one (3,)
    for all; numeric normals use :func:`tangent_basis` (identical to numpy); symbolic
    normals use ``tangents`` if given, else world x projected (singular if ``n || x``).
    ``mu``: scalar or per contact, may be symbolic.
    """
    cs = _rows_ca(points)
    ns, t1s, t2s = _normals_and_tangents_ca(normals, len(cs), tangents)
    cols = []
    for i, c in enumerate(cs):
        for d in _pyramid_directions(ns[i], t1s[i], t2s[i], _mu_at(mu, i)):
            cols.append(_point_force_wrench(_CasadiOps, c, d))
    return ca.horzcat(*cols)


@traced
def patch_equilibrium_residual_ca(
    points: Any,
    normals: Any,
    mu: Any,
    lam: Any,
    w_ext: Any,
    tangents: tuple[Any, Any] | None = None,
) -> CasadiExpr:
    """Equilibrium residual ``G lam + w_ext`` (6x1, == 0); the caller imposes ``lam >= 0``."""
    G = patch_generator_matrix_ca(points, normals, mu, tangents)
    return ca.mtimes(G, _col(lam)) + _col(w_ext)


def patch_equilibrium_residual_soc_ca(points: Any, forces: Any, w_ext: Any) -> CasadiExpr:
    """SOC variant: ``sum_i [f_i; c_i x f_i] + w_ext`` (6x1, == 0); forces (n,3) or flat 3n."""
    cs = _rows_ca(points)
    fs = _rows_ca(forces)
    total = _col(w_ext)
    for c, f in zip(cs, fs, strict=True):
        total = total + _point_force_wrench(_CasadiOps, c, f)
    return total


def patch_cone_residuals_soc_ca(
    normals: Any, mu: Any, forces: Any
) -> tuple[CasadiExpr, CasadiExpr]:
    """Exact cones: ``(||f_t||^2 - (mu f_n)^2 <= 0, f_n >= 0)`` per contact (n x 1 each)."""
    fs = _rows_ca(forces)
    ns = _unit_normals_ca(normals, len(fs))
    cone, fn = [], []
    for i, (f, n) in enumerate(zip(fs, ns, strict=True)):
        f_n = ca.dot(f, n)
        cone.append(_soc_cone_terms(ca.dot(f, f), f_n, _mu_at(mu, i)))
        fn.append(f_n)
    return ca.vertcat(*cone), ca.vertcat(*fn)
