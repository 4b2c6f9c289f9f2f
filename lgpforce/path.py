"""Path level: collision-free joint trajectories between the keyframes of a solved plan.

:func:`plan_paths` takes a plan certificate (``docs/plan-format.md``) and its problem and returns
a :class:`PathResult`; its ``trajectory`` replaces the certificate's keyframes-only
``trajectory`` field. The layout, the method and measured timings are in ``docs/path.md``.

Segments
    Action ``k`` gives a *transit* from where the robots are (keyframe ``k - 1``, or where an
    operation left a robot) to keyframe ``k``. A keyframe with forceful operations then adds one
    *operation* segment per operation, in order, which **starts at the keyframe
    configuration** (the one the certificate's chains were checked at) and moves the acting
    robot's grasp frame along the operation while it exerts the operation's wrench: a twist
    rotates it by :attr:`PathOptions.twist_angle` about the task frame's z axis through the task
    point, in the sense of the task torque; a press moves it :attr:`PathOptions.press_depth`
    along the pressing force; a slice draws it :attr:`PathOptions.slice_length` along the
    slicing force's horizontal part. The next transit starts where the operation ended.

    Where a transit starts or ends in contact (the robot's last action, or the keyframe's,
    touches objects, or it carries something) its first / last ``approach`` fraction is a
    *contact zone*: the hand leaves along -z of its grasp frame and arrives along +z, over
    :data:`APPROACH_DISTANCE` (straight up / down when it carries something), a prescribed
    grasp-frame path. A zone that turns out blocked (a collision in it) is freed on retry.

Optimisation (one CasADi ``nlpsol`` per arm model and waypoint count, built once)
    Waypoints ``q_0 .. q_n`` of one robot, ``q_0`` (and in a transit ``q_n``) fixed; minimise
    ``sum |q_i+1 - q_i|^2`` subject to the joint limits (bounds); ``|J^T w + g| <= tau_lim`` at
    every waypoint, ``w`` the weight of what the hand carries and, in an operation, the exerted
    wrench at a point fixed in the hand; the grasp-frame targets of an operation or a zone
    (position and orientation); and, for every sphere of links 3 to the fingers
    (:func:`lgpforce.spheres.fit_link_spheres`) and the spheres covering carried objects, a
    clearance from the floor (the half-space above the surface the robot stands on), from its
    ``slots`` nearest obstacles among the other surfaces, vise jaws and pedestal, the objects
    it does not carry (boxes and cylinders), the other robots' link spheres and (links 5 to
    the fingers) its own base link. Base pose, obstacles, carried-object spheres, load,
    targets and bounds are parameters, so one program serves every segment and robot.

    Per sphere and waypoint the slots and the floor are merged by a soft minimum
    ``-tau log sum exp(-(gap - lb - sweep) / tau) >= 0`` (conservative by at most
    ``tau log(slots + 1)``); ``gap`` is the Euclidean distance to the primitive minus the radii,
    ``sweep`` half the sphere's chord to its neighbouring waypoints (so the straight chords
    between waypoints stay clear too; free waypoints only), ``lb`` the required gap: the
    clearance; along a prescribed path no closer than along its IK guess, ramping back to the
    clearance next to a zone; near a free end ramping from the endpoint's own gap. Slots are
    filled at the initial guess and re-filled at the solution while some pair ends up closer
    than its bound (:data:`ACTIVATION_ROUNDS`). A guess that already meets every constraint
    (to :data:`GUESS_TOL`) is kept without Ipopt (a straight line is then the optimum of the
    smoothness objective; another guess is kept unsmoothed). Ipopt runs with the objective's
    (constant) Hessian as a Gauss-Newton Hessian and stops at a feasible point whose
    objective has settled (:data:`IPOPT_OPTIONS`).

Certification (independent of the optimiser)
    Every segment is re-checked on a dense linear interpolation of its waypoints (``dense``
    samples per interval) with coal (:class:`lgpforce.collision.SceneCollisionChecker`, as in
    ``lgpforce.verify``), carried objects at ``FK(q, grasp frame) * relative_pose``. Allowed
    contacts: the segment's support / attachment / holding relations; in the first and last
    ``approach`` fraction of a transit also what ``verify`` allows at the keyframe at that end
    (and, at the start, at the robot's own last action); throughout an operation what it allows
    at the operation's keyframe. Joint limits and torques (plain Pinocchio) are checked at every
    waypoint, the operation's grasp-frame path to 0.1 mm. A failed transit is retried: a deep
    collision restarts through the home configuration with a larger clearance, a shallow one
    refines with twice the waypoints; the reason of a final failure names the colliding pair
    or the limit.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pinocchio as pin

from lgpforce import jit, linsolve
from lgpforce.collision import NEUTRAL_Q, checker_for, jaw_width, vise_boxes
from lgpforce.ik import dls
from lgpforce.kinematics import ArmKinematics, numeric_frame_jacobian, numeric_gravity
from lgpforce.nlp import TWIST_ANGLE
from lgpforce.problem import Box, Cylinder, Problem, load_problem, rpy_to_matrix, shape_height
from lgpforce.robots import load_arm
from lgpforce.spatial import cross3, homogeneous, inverse, list_to_pose, pose_to_list
from lgpforce.spheres import fit_link_spheres

__all__ = ["PathOptions", "PathResult", "plan_paths"]

#: Links whose spheres take part in the path NLP. ``panda_link1`` and ``panda_link2`` (the
#: shoulder, at most 0.2 m from the base axis) are left out: nothing in these scenes comes
#: that close to a base; the coal check covers them.
NLP_LINKS = ("panda_link3", "panda_link4", "panda_link5", "panda_link6", "panda_link7",
             "panda_hand", "panda_leftfinger", "panda_rightfinger")
#: Links (and carried objects) kept clear of the robot's own base link ``panda_link0``: the
#: links the SRDF lets collide with it.
SELF_LINKS = ("panda_link5", "panda_link6", "panda_link7", "panda_hand", "panda_leftfinger",
              "panda_rightfinger")
#: The robot's static base link, an obstacle for its own distal links.
BASE_LINK = "panda_link0"
#: Spheres reserved for carried objects (in the grasp frame).
HELD_SPHERES = 8
#: Extra radius of the spheres covering carried objects [m].
HELD_MARGIN = 0.003
#: Obstacle sets a path planner keeps (``_PathPlanner._obstacles``) before forgetting them.
OBSTACLE_MEMO = 4096
#: Soft-minimum temperature [m] merging a sphere's obstacle slots.
SOFTMIN_TAU = 0.004
#: Obstacles farther than this from a sphere (at the guess) fill no slot [m].
SLOT_CUTOFF = 0.35
#: How much closer than along the initial IK guess a sphere may come to an obstacle during
#: an operation [m].
OP_SLACK = 0.01
#: A failed attempt whose deepest collision exceeds this [m] is retried from a guess through
#: the home configuration rather than from its own path.
DEEP = 0.01
#: Solves per attempt while the solution comes closer than its bound to an obstacle that held
#: no slot (slots re-selected at the solution), and the tolerance of that test [m].
ACTIVATION_ROUNDS = 3
ACTIVATION_TOL = 2e-3
#: How far the hand leaves and arrives along its approach axis in a transit's contact zones
#: [m].
APPROACH_DISTANCE = 0.08
#: A guess that meets every constraint of the path program to this tolerance is taken as
#: is, without Ipopt; its status then reads :data:`GUESS_FEASIBLE`.
GUESS_TOL = 1e-9
#: Configurations whose grasp frame and sphere centres an arm keeps (then it starts again).
FK_MEMO = 4096
GUESS_FEASIBLE = "initial guess feasible"
#: Weight of the swept margin (half of a sphere's chord to its neighbouring waypoints) added
#: to the clearance of free waypoints; 0 turns it off.
SWEEP = 1.0
#: Relative tolerance on the joint-torque limits along a path.
TORQUE_TOL = 1e-6
#: Joint-limit tolerance [rad] (as verify).
JOINT_TOL = 1e-6
#: Configurations that differ by less than this do not move [rad].
STILL = 1e-9
#: Slot value of a disabled constraint (``gap - lb`` is at least this) [m].
_OFF = 100.0
#: The grasp frame.
GRASP_FRAME = "panda_hand_tcp"
_ROUND = 9  # decimals of configurations written to the trajectory
_IPOPT_PRINT_LEVEL = 0  # raise to debug
#: Ipopt options of the path NLP. Ipopt stops at a feasible point whose objective has
#: settled (``acceptable_*``: any optimality error, constraints to 1e-6, the objective changing
#: by < 1 % from the iteration before): the coal check judges the path, and smoothness need
#: not be optimal to many digits. (Three such iterations in a row, as before, the iterates of
#: the Gauss-Newton program often never give: docs/path.md.) No second-order corrections
#: (``max_soc`` 0): with the Gauss-Newton Hessian they kept a two-arm transit cycling between
#: two points to the iteration cap (60 iterations; 29 without them).
IPOPT_OPTIONS: dict[str, Any] = {
    "tol": 1e-3, "acceptable_tol": 1e20, "acceptable_dual_inf_tol": 1e20,
    "acceptable_obj_change_tol": 1e-2, "acceptable_iter": 1, "constr_viol_tol": 1e-6,
    "acceptable_constr_viol_tol": 1e-6, "mu_strategy": "monotone", "mu_init": 1e-3,
    "bound_push": 1e-6, "bound_frac": 1e-6, "mumps_permuting_scaling": 0, "mumps_scaling": 0,
    "min_refinement_steps": 0, "max_soc": 0}


@dataclass(frozen=True)
class PathOptions:
    """Numerical options of :func:`plan_paths` (see ``docs/path.md``).

    ``waypoints``: intervals per segment (a retry may double them); ``dense``: coal samples per
    interval; ``clearance`` / ``retry_clearance`` [m]: sphere clearance of the first attempt
    and of a retry after a deep collision; ``slots``: obstacles per sphere and waypoint;
    ``approach``: fraction of a transit at each end where contacts of that end are allowed (and
    the contact zones lie); ``twist_angle`` [rad], ``press_depth`` [m], ``slice_length`` [m]:
    the operation motions; ``max_iter``: Ipopt iterations per solve; ``attempts`` per transit.
    """

    waypoints: int = 10
    dense: int = 5
    clearance: float = 0.01
    retry_clearance: float = 0.02
    slots: int = 2
    approach: float = 0.2
    twist_angle: float = TWIST_ANGLE  # the turn the keyframe NLP checks too
    press_depth: float = 0.005
    slice_length: float = 0.03
    max_iter: int = 60
    attempts: int = 3


@dataclass
class PathResult:
    """Outcome of :func:`plan_paths`: ``trajectory`` replaces the certificate's field."""

    ok: bool
    reasons: list[str]
    trajectory: dict[str, Any]
    seconds: float
    timing: dict[str, float] = field(default_factory=dict)

    @property
    def segments(self) -> list[dict[str, Any]]:
        return self.trajectory.get("segments", [])


# --- obstacles ---------------------------------------------------------------------------------


@dataclass
class _Obstacles:
    """Primitives: boxes, upright-in-their-frame cylinders, spheres (all arrays of length K).

    ``R`` (K, 3, 3) and ``c`` (K, 3) place the primitive's centre; ``half`` (K, 3) are the box
    half extents (a cylinder uses only the z one, a sphere none); ``ro`` the cylinder radius;
    ``box`` 1 for boxes and spheres, 0 for cylinders; ``rnd`` a rounding radius (a sphere is a
    point rounded by its radius). ``names`` are coal body names.
    """

    names: list[str]
    R: np.ndarray
    c: np.ndarray
    half: np.ndarray
    ro: np.ndarray
    box: np.ndarray
    rnd: np.ndarray

    @classmethod
    def empty(cls) -> _Obstacles:
        return cls([], np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0),
                   np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return len(self.names)

    @staticmethod
    def join(parts: Sequence[_Obstacles]) -> _Obstacles:
        parts = [p for p in parts if len(p)]
        if not parts:
            return _Obstacles.empty()
        return _Obstacles(sum((p.names for p in parts), []),
                          *(np.concatenate([getattr(p, a) for p in parts])
                            for a in ("R", "c", "half", "ro", "box", "rnd")))

    def params(self) -> np.ndarray:
        """(K, 18) rows: R columns (9), centre (3), half (3), ro, box, rnd."""
        Rcols = self.R.transpose(0, 2, 1).reshape(-1, 9)
        return np.column_stack([Rcols, self.c, self.half, self.ro, self.box, self.rnd])


def _primitive(name: str, T: np.ndarray, shape: Box | Cylinder) -> _Obstacles:
    """An object (frame at the centre of its bottom face) as a primitive."""
    h = shape_height(shape)
    centre = T[:3, :3] @ np.array([0.0, 0.0, h / 2]) + T[:3, 3]
    if isinstance(shape, Cylinder):
        half, ro, box = np.array([0.0, 0.0, h / 2]), shape.radius, 0.0
    else:
        half, ro, box = np.array(shape.size, float) / 2, 0.0, 1.0
    return _Obstacles([name], T[None, :3, :3].copy(), centre[None], half[None],
                      np.array([ro]), np.array([box]), np.zeros(1))


def _box(name: str, T: np.ndarray, size: np.ndarray) -> _Obstacles:
    return _Obstacles([name], T[None, :3, :3].copy(), T[None, :3, 3].copy(),
                      np.asarray(size, float)[None] / 2, np.zeros(1), np.ones(1), np.zeros(1))


def _spheres_as_obstacles(name: str, centres: np.ndarray, radii: np.ndarray) -> _Obstacles:
    k = len(radii)
    return _Obstacles([name] * k, np.tile(np.eye(3), (k, 1, 1)), np.asarray(centres, float),
                      np.zeros((k, 3)), np.zeros(k), np.ones(k), np.asarray(radii, float))


def _gaps(centres: np.ndarray, radii: np.ndarray, obs: _Obstacles) -> np.ndarray:
    """(S, K) sphere-obstacle gaps, the same formula as the NLP (numpy)."""
    if not len(obs):
        return np.zeros((len(radii), 0))
    d = centres[:, None, :] - obs.c[None]  # S, K, 3
    local = np.einsum("kab,ska->skb", obs.R, d)
    lx, ly, lz = local[..., 0], local[..., 1], local[..., 2]
    cyl = np.sqrt(lx**2 + ly**2 + 1e-12) - obs.ro
    c1 = obs.box * (np.abs(lx) - obs.half[:, 0]) + (1 - obs.box) * cyl
    c2 = obs.box * (np.abs(ly) - obs.half[:, 1]) - (1 - obs.box)
    c3 = np.abs(lz) - obs.half[:, 2]
    out = np.sqrt(np.maximum(c1, 0) ** 2 + np.maximum(c2, 0) ** 2 + np.maximum(c3, 0) ** 2)
    inside = np.minimum(np.maximum(c1, np.maximum(c2, c3)), 0.0)
    return out + inside - obs.rnd - radii[:, None]


def _centres_along(arm: _Arm, Q: np.ndarray, Hc: np.ndarray) -> list[np.ndarray]:
    """World centres (S, 3) of ``arm``'s spheres and the carried ones (``Hc``: their centres
    in the grasp frame, 3 x H) at each waypoint of ``Q``."""
    Cs = []
    for q in Q:
        T = arm.tcp(q)
        Cs.append(np.vstack([arm.centres(q), (T[:3, :3] @ Hc + T[:3, 3:4]).T]))
    return Cs


def _gaps_along(Cs: list[np.ndarray], radii: np.ndarray, obstacles: list[_Obstacles]
                ) -> list[np.ndarray]:
    """The (S, K) gaps of the sphere centres ``Cs`` of each waypoint (:func:`_centres_along`)
    to that waypoint's obstacles: one call of :func:`_gaps` when every waypoint has the same
    obstacles (the other robots still)."""
    if all(obs is obstacles[0] for obs in obstacles):
        return np.split(_gaps(np.concatenate(Cs), np.tile(radii, len(Cs)), obstacles[0]),
                        len(Cs))
    return [_gaps(C, radii, obs) for C, obs in zip(Cs, obstacles, strict=True)]


# --- the NLP -------------------------------------------------------------------------------


@dataclass
class _WaypointFunctions:
    """The per-waypoint functions a path program is assembled from (compiled where the cache
    holds them, ``lgpforce.jit``): the sphere centres of a configuration and one waypoint's
    rows; their Jacobians on first need (:attr:`jacobians`)."""

    rows: Any
    centres: Any
    radii: np.ndarray  # of the arm's spheres (the held ones' are parameters)
    s: int  # spheres per configuration, the held ones included
    nq: int
    #: builds (or loads) the rows' and centres' Jacobian functions and the sparsity of the
    #: rows' Jacobian block by (qa, q, qc): called by the solver's build, once
    jacobians: Callable[[], tuple[Any, Any, Any]]


#: The inputs of a waypoint's rows (after its centres, and their Jacobians) that every waypoint
#: shares: the base, the load, the held spheres, the limits and the floor.
_SHARED = range(1, 9)


def _waypoint_functions(model: pin.Model, link_spheres: list[tuple[str, np.ndarray, np.ndarray]],
                        slots: int, wait: bool = False) -> _WaypointFunctions:
    """The per-waypoint functions of ``model`` with ``link_spheres`` and ``slots`` obstacle
    slots: from the cache's stamp of their compiled libraries (:func:`_stamped`: no SX to
    build, 0.04 instead of 0.16 s in a fresh process), else built here (and stamped once all
    four are compiled)."""
    key = _stamp_key(model, link_spheres, slots)
    return _stamped(key) or _built(model, link_spheres, slots, wait, key)


def _built(model: pin.Model, link_spheres: list[tuple[str, np.ndarray, np.ndarray]],
           slots: int, wait: bool, key: str) -> _WaypointFunctions:
    """The per-waypoint functions built from the arm's SX kinematics."""
    kin = ArmKinematics(model)
    nq = model.nq
    q = ca.SX.sym("q", nq)
    Rb, pb, gl = ca.SX.sym("Rb", 3, 3), ca.SX.sym("pb", 3), ca.SX.sym("gl", 3)
    Hc, Hr = ca.SX.sym("Hc", 3, HELD_SPHERES), ca.SX.sym("Hr", HELD_SPHERES)
    L = ca.SX.sym("L", 21)
    cents, radii = [], []
    for frame, centres, rs in link_spheres:
        R, p = kin.frame_pose(q, frame)
        for c, r in zip(centres, rs, strict=True):
            cents.append(R @ ca.DM(c) + p)
            radii.append(float(r))
    Rt, pt = kin.frame_pose(q, GRASP_FRAME)
    held = Rt @ Hc + ca.repmat(pt, 1, HELD_SPHERES)
    C = ca.horzcat(*cents, held)
    s = C.shape[1]
    Cw = Rb @ C + ca.repmat(pb, 1, s)
    Rtw, ptw = Rb @ Rt, Rb @ pt + pb
    # joint torques: J^T w + g, w at the grasp-frame origin (world axes, here rotated into
    # the base axes of the Jacobian)
    Wc, f_ex, t_ex, a_ex, f_g, com = (L[6 * 0:6], L[6:9], L[9:12], L[12:15], L[15:18],
                                      L[18:21])
    force = Wc[:3] + f_ex + f_g
    moment = (Wc[3:] - ca.cross(ptw, Wc[:3]) + t_ex + ca.cross(Rtw @ a_ex, f_ex)
              + ca.cross(Rtw @ com, f_g))
    J = kin.frame_jacobian(q, GRASP_FRAME)
    tau = J.T @ ca.vertcat(Rb.T @ force, Rb.T @ moment)
    for jid in range(1, model.njoints):
        inertia = model.inertias[jid]
        if float(inertia.mass) == 0.0:
            continue
        Jc = kin.point_jacobian(q, model.names[jid], np.asarray(inertia.lever))
        tau = tau - float(inertia.mass) * (Jc.T @ gl)
    fk = ca.Function("path_fk", [q, Rb, pb, gl, Hc, L], [ca.cse(ca.vertcat(
        ca.vec(Cw), ca.vec(Rtw), ptw, tau))])
    radii_arr = np.array(radii)

    # The program is assembled from two functions mapped over the waypoints, so that it
    # is differentiated once for a generic waypoint instead of once per waypoint in one
    # large graph: the sphere centres of a configuration with their Jacobian, and one
    # waypoint's rows (clearances, torques, grasp-frame tracking) from its configuration
    # and the centres at it and at its neighbours (at the last waypoint the next one is
    # itself: that chord is exactly zero, and so are its derivatives).
    C = ca.cse(ca.vec(Cw))
    centres = ca.Function("path_centres", [q, Rb, pb, Hc], [C])
    ca_v, ci_v, cc_v = (ca.SX.sym(name, 3 * s) for name in ("Ca", "Ci", "Cc"))
    Ca, Ci, Cc = (ca.reshape(v, 3, s) for v in (ca_v, ci_v, cc_v))
    qb = ca.SX.sym("q", nq)
    zt, lim = ca.SX.sym("zt"), ca.SX.sym("lim", nq)
    sw_i, P_i = ca.SX.sym("sw"), ca.SX.sym("P", 18, s * slots)
    Off_i, Offz_i, T_i = ca.SX.sym("Off", s, slots), ca.SX.sym("Offz", s), ca.SX.sym("T", 12)
    rad = ca.vertcat(ca.DM(radii_arr), Hr)
    rrep = ca.repmat(rad.T, 1, slots)
    out = fk(qb, Rb, pb, gl, Hc, L)

    def step2(a: ca.SX, b: ca.SX) -> ca.SX:  # per sphere: its squared move (1 x s)
        return ca.sum1((b - a) ** 2)

    # swept margin: a sphere's chord to a neighbouring waypoint stays clear when both ends
    # keep half its length (distance functions are 1-Lipschitz); the root of the sum of
    # both squared chords bounds the larger one, smoothly
    moves = step2(Ca, Ci) + step2(Ci, Cc)
    sweep = 0.5 * sw_i * ca.sqrt(moves + 1e-12).T
    Ri = ca.reshape(out[3 * s:3 * s + 9], 3, 3)
    pi = out[3 * s + 9:3 * s + 12]
    taui = out[3 * s + 12:]
    d = ca.repmat(Ci, 1, slots) - P_i[9:12, :]
    lx = P_i[0, :] * d[0, :] + P_i[1, :] * d[1, :] + P_i[2, :] * d[2, :]
    ly = P_i[3, :] * d[0, :] + P_i[4, :] * d[1, :] + P_i[5, :] * d[2, :]
    lz = P_i[6, :] * d[0, :] + P_i[7, :] * d[1, :] + P_i[8, :] * d[2, :]
    hx, hy, hz, ro, box, rnd = (P_i[12 + k, :] for k in range(6))
    cyl = ca.sqrt(lx**2 + ly**2 + 1e-12) - ro
    c1 = box * (ca.fabs(lx) - hx) + (1 - box) * cyl
    c2 = box * (ca.fabs(ly) - hy) - (1 - box)
    c3 = ca.fabs(lz) - hz
    dist = ca.sqrt(ca.fmax(c1, 0) ** 2 + ca.fmax(c2, 0) ** 2 + ca.fmax(c3, 0) ** 2
                   + 1e-10) - 1e-5
    inside = ca.fmin(ca.fmax(c1, ca.fmax(c2, c3)), 0)
    gap = dist + inside - rnd - rrep
    # the slots and the floor (half-space above the standing surface's top), merged
    E = ca.horzcat(ca.reshape(gap, s, slots) - Off_i,
                   Ci[2, :].T - rad - zt - Offz_i) - ca.repmat(sweep, 1, slots + 1)
    low = E[:, 0]
    for k in range(1, slots + 1):
        low = ca.fmin(low, E[:, k])
    acc = 0
    for k in range(slots + 1):
        acc = acc + ca.exp(-(E[:, k] - low) / SOFTMIN_TAU)
    clear = low - SOFTMIN_TAU * ca.log(acc)
    Rg = ca.reshape(T_i[:9], 3, 3)
    Er = Rg.T @ Ri
    track = ca.vertcat(pi - T_i[9:12], 0.5 * ca.vertcat(Er[2, 1] - Er[1, 2],
                                                         Er[0, 2] - Er[2, 0],
                                                         Er[1, 0] - Er[0, 1]))
    arm = ca.vertcat(taui / lim, track)  # the rows that depend on q directly
    w_mid = [qb, Rb, pb, gl, Hc, Hr, L, lim, zt, sw_i, P_i, Off_i, Offz_i, T_i]
    # the per-waypoint functions as compiled code where this machine has compiled them
    # before (lgpforce.jit: about 7x faster than CasADi's virtual machine; the rows' and
    # centres' libraries declare their Jacobian sparsity, so CasADi finds the program's
    # as before)
    rows = jit.compiled(ca.Function("path_rows", [ca_v, ci_v, cc_v] + w_mid,
                                    [ca.vertcat(clear, arm)]), wait)
    centres = jit.compiled(centres, wait)

    def make_jacobians() -> tuple[Any, Any, Any]:
        """The Jacobian by (qa, q, qc) of the rows, and the centres' Jacobian."""
        # a clearance depends on its sphere's three centres only, so reverse mode takes
        # all of them in one sweep; chained with the centres' Jacobians
        ja, jb, jc = (ca.SX.sym(name, 3 * s, nq) for name in ("JCa", "JCb", "JCc"))
        j_clear = ca.jacobian(clear, ca.vertcat(ca_v, ci_v, cc_v),
                              {"helper_options": {"ad_weight": 1, "ad_weight_sp": 1}})
        jac_r = ca.vertcat(
            ca.horzcat(j_clear[:, :3 * s] @ ja, j_clear[:, 3 * s:6 * s] @ jb,
                       j_clear[:, 6 * s:] @ jc),
            ca.horzcat(ca.SX(nq + 6, nq), ca.jacobian(arm, qb), ca.SX(nq + 6, nq)))
        rows_jac = jit.compiled(ca.Function("path_rows_jac", [ca_v, ci_v, cc_v, ja, jb, jc]
                                            + w_mid, [ca.densify(jac_r)]), wait,
                                sparsity=False)  # (only the custom Jacobian calls it)
        centres_jac = jit.compiled(ca.Function("path_centres_jac", [q, Rb, pb, Hc],
                                               [C, ca.jacobian(C, q)]), wait)
        block = jac_r.sparsity()
        _stamp(key, (rows, centres, rows_jac, centres_jac), s, radii_arr, nq, block)
        return rows_jac, centres_jac, block

    return _WaypointFunctions(rows, centres, radii_arr, s, nq, make_jacobians)


#: The layout of a stamp (part of its key).
STAMP_FORMAT = "lgpforce.path stamp 1"
_FUNCTION_NAMES = ("path_rows", "path_centres", "path_rows_jac", "path_centres_jac")


def _stamp_key(model: pin.Model, link_spheres: list[tuple[str, np.ndarray, np.ndarray]],
               slots: int) -> str:
    """What the per-waypoint functions are made from: lgpforce's own source as this process
    imported it (every module, so that no change to how they are built can be missed), the
    versions of CasADi, Pinocchio and numpy, the compiler and its flags, the arm model
    (Pinocchio's own serialisation of it), its spheres and the slot count."""
    import lgpforce

    digest = hashlib.sha256(lgpforce.SOURCE_DIGEST.encode())
    for frame, centres, radii in link_spheres:
        digest.update(frame.encode() + np.asarray(centres, float).tobytes()
                      + np.asarray(radii, float).tobytes())
    digest.update(model.saveToString().encode())
    return "\n".join([STAMP_FORMAT, ca.__version__, pin.__version__, np.__version__,
                      jit.FORMAT, str(jit.compiler()), " ".join(jit.FLAGS), str(slots),
                      digest.hexdigest()])


def _stamp(key: str, functions: tuple[Any, ...], s: int, radii: np.ndarray, nq: int,
           block: Any) -> None:
    """Record the compiled libraries of the four per-waypoint functions under ``key`` (only
    when all four are: each was verified bit for bit against its SX function on loading, and
    is named as it was then), with what a program needs besides them, so that later
    processes skip the SX. Nothing is recorded when a source file has changed since this
    process imported lgpforce: its functions may not be what the files now say."""
    from lgpforce.cache import cache_file, source_unchanged, write_atomically

    libraries = [jit.loaded_from(f) for f in functions]
    path = cache_file("path-functions", key, ".json")
    if (path is None or None in libraries or jit.mode() == "off"
            or not source_unchanged()):
        return
    stamp = {"libraries": [[str(so), size, mtime] for so, size, mtime in libraries],
             "s": s, "radii": radii.tolist(), "nq": nq, "block": block.serialize()}
    write_atomically(path, json.dumps(stamp).encode())


def _stamped(key: str) -> _WaypointFunctions | None:
    """The per-waypoint functions from the stamp under ``key``, their libraries loaded as
    they were when stamped (same size and modification time), else None."""
    from lgpforce.cache import cache_file

    path = cache_file("path-functions", key, ".json")
    if path is None or jit.mode() == "off" or jit.compiler() is None or not path.exists():
        return None
    try:
        stamp = json.loads(path.read_bytes())
        libraries = []
        for (so, size, mtime), name in zip(stamp["libraries"], _FUNCTION_NAMES, strict=True):
            info = Path(so).stat()
            if ((info.st_size, info.st_mtime_ns) != (size, mtime)
                    or Path(so).with_suffix(".failed").exists()):
                return None
            libraries.append(ca.external(name, so))
        block = ca.Sparsity.deserialize(stamp["block"])
        radii = np.array(stamp["radii"], float)
        s, nq = int(stamp["s"]), int(stamp["nq"])
    except (OSError, ValueError, KeyError, TypeError, RuntimeError):
        return None
    rows, centres, rows_jac, centres_jac = libraries
    return _WaypointFunctions(rows, centres, radii, s, nq,
                              lambda: (rows_jac, centres_jac, block))


class _Solver:
    """The path NLP of one arm model for ``n`` waypoint intervals (see the module docstring
    and docs/path.md, *Assembly*). Its derivatives by the parameters ``p`` are not provided:
    they evaluate to zero."""

    def __init__(self, model: pin.Model, link_spheres: list[tuple[str, np.ndarray, np.ndarray]],
                 n: int, slots: int, options: PathOptions, wait: bool = False):
        start = time.perf_counter()
        fns = _waypoint_functions(model, link_spheres, slots, wait)
        self.n, self.m = n, slots
        self.s = s = fns.s
        self.radii = fns.radii
        nq = fns.nq
        self.compiled = sum(f.class_name() != "SXFunction" for f in (fns.rows, fns.centres))
        rows = fns.rows.map("path_rows_n", "serial", n, [3 + k for k in _SHARED], [])
        centres_n = fns.centres.map("path_centres_n", "serial", n + 1, [1, 2, 3], [])

        # the program: x = vec(Q), Q the waypoints (nq x n+1); p the parameters in this order
        sizes = [("Rb", 9), ("pb", 3), ("gl", 3), ("Hc", 3 * HELD_SPHERES), ("Hr", HELD_SPHERES),
                 ("L", 21), ("lim", nq), ("zt", 1), ("sw", n), ("P", 18 * n * s * slots),
                 ("Off", s * n * slots), ("Offz", s * n), ("T", 12 * n)]
        x = ca.MX.sym("x", nq * (n + 1))
        p = ca.MX.sym("p", sum(k for _, k in sizes))
        cut = np.cumsum([0] + [k for _, k in sizes]).tolist()
        part = {name: p[a:b] for (name, _), a, b in zip(sizes, cut, cut[1:], strict=False)}
        Q = ca.reshape(x, nq, n + 1)
        Rb_, Hc_ = ca.reshape(part["Rb"], 3, 3), ca.reshape(part["Hc"], 3, HELD_SPHERES)

        def around(M: ca.MX, w: int) -> list[ca.MX]:
            """Per waypoint 1..n, the blocks (``w`` columns each) of M at its previous
            configuration, its own and its next (its own at the last)."""
            return [M[:, :w * n], M[:, w:], ca.horzcat(M[:, 2 * w:], M[:, w * n:])]

        Cs = centres_n(Q, Rb_, part["pb"], Hc_)  # 3s x n+1
        rest = [Q[:, 1:], Rb_, part["pb"], part["gl"], Hc_, part["Hr"], part["L"], part["lim"],
                part["zt"], part["sw"].T, ca.reshape(part["P"], 18, n * s * slots),
                ca.reshape(part["Off"], s, n * slots), ca.reshape(part["Offz"], s, n),
                ca.reshape(part["T"], 12, n)]
        R = rows(*around(Cs, 1), *rest)  # n_rows x n: waypoint i's rows in column i
        g = ca.vertcat(ca.vec(R[:s, :]), ca.vec(R[s:s + nq, :]), ca.vec(R[s + nq:, :]))
        # the constraints alone, for checking a guess: the solver (its derivatives, the
        # Jacobian's functions, Ipopt) is built on the first solve, which a plan whose every
        # guess is feasible never needs (53 of the 130 ms a build takes)
        self._check = ca.Function("path_g_check", [x, p], [g])

        def derivatives() -> Any:
            """The solver: the Jacobian by (qa, q, qc) of the rows, then Ipopt."""
            start = time.perf_counter()
            rows_jac, centres_jac, block = fns.jacobians()
            self.compiled += sum(f.class_name() != "SXFunction" for f in (rows_jac, centres_jac))
            rows_jac = rows_jac.map("path_rows_jac_n", "serial", n, [6 + k for k in _SHARED], [])
            centres_jac_n = centres_jac.map("path_centres_jac_n", "serial", n + 1, [1, 2, 3],
                                            [])
            Cj, JCs = centres_jac_n(Q, Rb_, part["pb"], Hc_)  # the centres, and 3s x nq (n+1)
            # the constraints' Jacobian by x assembled from the waypoints' blocks. Its block
            # by the parameters is declared empty: nothing differentiates by them (Ipopt's
            # lam_p is off), and any derivative by p of this program is therefore silently
            # zero, so do not switch on calc_lam_p or ask it for parametric sensitivities
            jac_sparsity, scatter = _scatter(block, n, s, nq)
            jac_x = ca.MX(jac_sparsity, ca.mtimes(scatter, ca.vec(
                rows_jac(*around(Cj, 1), *around(JCs, nq), *rest))))
            out_g = ca.MX.sym("out_g", g.shape[0])
            jac = ca.Function("jac_path_g", [x, p, out_g],
                              [jac_x, ca.MX(g.shape[0], p.shape[0])],
                              ["x", "p", "out_g"], ["jac_g_x", "jac_g_p"])
            g_fn = ca.Function("path_g", [x, p], [g], ["x", "p"], ["g"],
                               {"custom_jacobian": jac, "jac_penalty": 0, "never_inline": True})
            # the objective, smoothness, once in SX: the program calls it, and its constant
            # Hessian is the Gauss-Newton Hessian of the Lagrangian
            xs = ca.SX.sym("x", nq * (n + 1))
            Qs = ca.reshape(xs, nq, n + 1)
            smooth = ca.sumsqr(Qs[:, 1:] - Qs[:, :-1])
            f = ca.Function("path_smoothness", [xs], [smooth])(x)
            ps = ca.SX.sym("p", p.shape[0])
            lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
            hess = ca.Function("path_gn_hessian", [xs, ps, lam_f, lam_g],
                               [ca.triu(lam_f * ca.hessian(smooth, xs)[0])],
                               ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
            ipopt = {"print_level": _IPOPT_PRINT_LEVEL, "sb": "yes",
                     "max_iter": options.max_iter} | IPOPT_OPTIONS | linsolve.ipopt_options()
            solver = ca.nlpsol("path", "ipopt", {"x": x, "p": p, "f": f, "g": g_fn(x, p)},
                               {"ipopt": ipopt, "print_time": False, "error_on_fail": False,
                                "hess_lag": hess, "calc_lam_p": False})
            self.build_seconds += time.perf_counter() - start
            return solver

        self._derivatives: Any = derivatives
        self._solver: Any = None
        self.ng = (s * n, nq * n, 6 * n)
        self.nq = nq
        self.build_seconds = time.perf_counter() - start

    @property
    def solver(self) -> Any:
        """The Ipopt solver of the program, built on first use."""
        if self._solver is None:
            self._solver = self._derivatives()
        return self._solver

    def feasible(self, x0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, p: np.ndarray,
                 lbg: np.ndarray, ubg: np.ndarray) -> bool:
        """Whether ``x0`` already satisfies every bound and constraint of the program (to
        :data:`GUESS_TOL`): such a guess is kept as it is (a straight line is then also the
        optimum of the smoothness objective; a guess through the home configuration or along
        an IK path is feasible but not smoothed)."""
        if np.any(x0 < lbx - GUESS_TOL) or np.any(x0 > ubx + GUESS_TOL):
            return False
        g = np.array(self._check(x0, p)).reshape(-1)
        return bool(np.all(g >= lbg - GUESS_TOL) and np.all(g <= ubg + GUESS_TOL))

    def solve(self, x0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, p: np.ndarray,
              lbg: np.ndarray, ubg: np.ndarray) -> tuple[np.ndarray, str, int]:
        sol = self.solver(x0=x0, lbx=lbx, ubx=ubx, p=p, lbg=lbg, ubg=ubg)
        stats = self.solver.stats()
        x = np.array(sol["x"]).reshape(self.n + 1, self.nq)  # column-major vec of (nq, n+1)
        return x, str(stats.get("return_status", "")), int(stats.get("iter_count", 0))


def _scatter(block: ca.Sparsity, n: int, s: int, nq: int) -> tuple[ca.Sparsity, ca.DM]:
    """The path constraints' Jacobian by x from the waypoints' dense blocks: its sparsity and
    the 0/1 matrix that takes the mapped blocks' entries (``vec`` of ``n_rows x 3 nq n``) to its
    nonzeros. Waypoint ``i`` (0-based) has rows ``i s ..`` (clearances), ``n s + i nq ..``
    (torques) and ``n (s + nq) + 6 i ..`` (tracking), its three configurations columns
    ``nq i .. nq (i + 3)``. The last waypoint's third configuration is its own, where the chord
    and its derivatives are exactly zero: those entries are left out."""
    n_rows = s + nq + 6
    r0, c0 = (np.array(v) for v in block.get_triplet())
    rows, cols, src = [], [], []
    for i in range(n):
        keep = c0 < (2 * nq if i == n - 1 else 3 * nq)
        r, c = r0[keep], c0[keep]
        rows.append(np.where(r < s, i * s + r,
                             np.where(r < s + nq, n * s + i * nq + r - s,
                                      n * (s + nq) + 6 * i + r - s - nq)))
        cols.append(nq * i + c)
        src.append((3 * nq * i + c) * n_rows + r)  # the entry in vec of the mapped blocks
    rows, cols, src = np.concatenate(rows), np.concatenate(cols), np.concatenate(src)
    sp = ca.Sparsity.triplet(n * n_rows, nq * (n + 1), rows.tolist(), cols.tolist())
    # sp's nonzeros are column-major: nonzero k is the k-th (col, row) pair in sorted order
    order = np.argsort(cols * (n * n_rows) + rows, kind="stable")
    if len(order) != sp.nnz():  # each entry must be its own nonzero
        raise RuntimeError(f"path Jacobian: {len(order)} entries for {sp.nnz()} nonzeros")
    scatter = ca.DM(ca.Sparsity.triplet(sp.nnz(), 3 * nq * n * n_rows,
                                        np.arange(len(order)).tolist(), src[order].tolist()),
                    1.0)
    return sp, scatter


_SOLVERS: dict[tuple, _Solver] = {}
#: The arm (model, finger opening) of every shipped problem: the program that the path worker
#: builds before its first task and that :func:`compile_program` compiles.
DEFAULT_ARM = ("panda", 0.04)


def compile_program(options: PathOptions | None = None) -> int:
    """Compile the default path program's Jacobian functions (the Panda's, with the default
    options) into the cache now, waiting for the compiler, so that fresh processes load them
    (``lgpforce.jit``); how many are compiled (0 with the JIT off or no compiler). The
    benchmarks call it first, so that no run pays or misses the one-time compilation."""
    options = options or PathOptions()
    program = _new_solver(*DEFAULT_ARM, options.waypoints, options, wait=True)
    _ = program.solver  # the Jacobian's functions are compiled with the solver
    return program.compiled


def _new_solver(model_name: str, finger_opening: float, n: int, options: PathOptions,
                wait: bool = False) -> _Solver:
    return _Solver(load_arm(model_name, finger_opening),
                   _link_spheres(model_name, finger_opening), n, options.slots, options, wait)


def _solver(model_name: str, finger_opening: float, n: int, options: PathOptions) -> _Solver:
    key = (model_name, float(finger_opening), n, options.slots, options.max_iter)
    if key not in _SOLVERS:
        _SOLVERS[key] = _new_solver(model_name, finger_opening, n, options)
    return _SOLVERS[key]


@functools.lru_cache(maxsize=8)
def _link_spheres(model_name: str, finger_opening: float
                  ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    return [(ls.frame, np.asarray(ls.centres), np.asarray(ls.radii))
            for ls in fit_link_spheres(model_name, finger_opening, links=NLP_LINKS)]


@functools.lru_cache(maxsize=8)
def _all_link_spheres(model_name: str, finger_opening: float
                      ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    return [(ls.frame, np.asarray(ls.centres), np.asarray(ls.radii))
            for ls in fit_link_spheres(model_name, finger_opening)]


# --- robots (numeric) ---------------------------------------------------------------------


class _Arm:
    """Plain-Pinocchio model of one plan robot: FK, spheres, torques."""

    def __init__(self, entry: dict[str, Any], problem: Problem):
        self.name = entry["name"]
        self.model_name = problem.robot(self.name).model
        self.opening = float(entry["finger_opening"])
        self.model = load_arm(self.model_name, self.opening)
        self.data = self.model.createData()
        self._memo: dict[tuple[str, bytes], np.ndarray] = {}
        self.base = list_to_pose(entry["base"])
        self.base_se3 = pin.SE3(self.base[:3, :3].copy(), self.base[:3, 3].copy())
        self.frame = entry.get("grasp_frame", GRASP_FRAME)
        self.tcp_id = self.model.getFrameId(self.frame)
        self.lower = np.array(self.model.lowerPositionLimit, float)
        self.upper = np.array(self.model.upperPositionLimit, float)
        self.tau_limit = np.array(entry["torque_limits"], float)
        self.nlp_spheres = [(self.model.getFrameId(f), c, r)
                            for f, c, r in _link_spheres(self.model_name, self.opening)]
        self.all_spheres = [(self.model.getFrameId(f), c, r)
                            for f, c, r in _all_link_spheres(self.model_name, self.opening)]
        self.nlp_radii = np.concatenate([r for _, _, r in self.nlp_spheres])
        self.all_radii = np.concatenate([r for _, _, r in self.all_spheres])
        self.self_mask = np.concatenate(
            [np.full(len(r), self.model.frames[fid].name in SELF_LINKS)
             for fid, _, r in self.nlp_spheres] + [np.ones(HELD_SPHERES, bool)])
        home = problem.robot(self.name).home
        self.home = np.array(home if home is not None else NEUTRAL_Q, float)
        base_link = fit_link_spheres(self.model_name, self.opening, links=[BASE_LINK])[0]
        self._fk(self.home)
        M = self.base @ self.data.oMf[self.model.getFrameId(BASE_LINK)].homogeneous
        self.base_obstacles = _spheres_as_obstacles(
            f"{self.name}/{BASE_LINK}", np.asarray(base_link.centres) @ M[:3, :3].T + M[:3, 3],
            np.asarray(base_link.radii))

    def _fk(self, q: np.ndarray) -> None:
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))

    def _at(self, q: np.ndarray, what: str) -> np.ndarray:
        """``what`` ("tcp", "nlp" or "all" centres) at ``q``, computed once per configuration
        (read-only): a segment asks for the same configurations many times (every waypoint
        of a still robot, a guess's gaps and its plane gaps, the coal check)."""
        key = (what, np.asarray(q, float).tobytes())
        out = self._memo.get(key)
        if out is None:
            if len(self._memo) > FK_MEMO:
                self._memo.clear()
            out = self._forward(q, what)
            out.flags.writeable = False
            self._memo[key] = out
        return out

    def _forward(self, q: np.ndarray, what: str) -> np.ndarray:
        """``what`` at ``q``, computed now."""
        self._fk(q)
        if what == "tcp":
            return self.base @ self.data.oMf[self.tcp_id].homogeneous
        rows = []
        for fid, c, _r in (self.nlp_spheres if what == "nlp" else self.all_spheres):
            M = self.data.oMf[fid]
            rows.append(c @ M.rotation.T + M.translation)
        return np.vstack(rows) @ self.base[:3, :3].T + self.base[:3, 3]

    def tcp(self, q: np.ndarray) -> np.ndarray:
        """The grasp frame's world pose (4x4) at ``q``, kept for the next ask (read-only)."""
        return self._at(q, "tcp")

    def centres(self, q: np.ndarray, which: str = "nlp") -> np.ndarray:
        """World centres (s, 3; read-only) of the NLP's spheres (``"nlp"``) or of ``"all"``
        fitted spheres at ``q``."""
        if which not in ("nlp", "all"):
            raise ValueError(f"which: expected 'nlp' or 'all', got {which!r}")
        return self._at(q, which)

    def torques(self, q: np.ndarray, load: _Load) -> np.ndarray:
        """``J^T w + g`` with plain Pinocchio (LOCAL_WORLD_ALIGNED, the arm's own gravity)."""
        T = self.tcp(q)
        w = load.at_tcp(T)
        J = numeric_frame_jacobian(self.model, q, self.frame, self.base_se3)
        g = numeric_gravity(self.model, q, self.base_se3)
        return J.T @ w + g


@dataclass
class _Load:
    """The wrench a robot exerts on the world along a segment (see the module docstring).

    ``Wc``: constant world wrench about the origin; ``f_ex``/``t_ex``: the exerted force and
    its moment about the application point (world axes), the point ``a_ex`` fixed in the grasp
    frame; ``f_g``: the force on the carried objects' combined centre ``com`` (grasp frame).
    """

    Wc: np.ndarray = field(default_factory=lambda: np.zeros(6))
    f_ex: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_ex: np.ndarray = field(default_factory=lambda: np.zeros(3))
    a_ex: np.ndarray = field(default_factory=lambda: np.zeros(3))
    f_g: np.ndarray = field(default_factory=lambda: np.zeros(3))
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def vector(self) -> np.ndarray:
        return np.concatenate([self.Wc, self.f_ex, self.t_ex, self.a_ex, self.f_g, self.com])

    def at_tcp(self, T: np.ndarray) -> np.ndarray:
        """The wrench at the grasp-frame origin (world axes) with the hand at ``T``."""
        R, p = T[:3, :3], T[:3, 3]
        force = self.Wc[:3] + self.f_ex + self.f_g
        moment = (self.Wc[3:] - cross3(p, self.Wc[:3]) + self.t_ex
                  + cross3(R @ self.a_ex, self.f_ex) + cross3(R @ self.com, self.f_g))
        return np.concatenate([force, moment])


# --- the plan's state ---------------------------------------------------------------------


@dataclass
class _Segment:
    index: int
    kind: str  # "transit" or "operation"
    action: int  # keyframe / action index k
    text: str
    start: dict[str, np.ndarray]
    end: dict[str, np.ndarray] | None  # transit: the keyframe; operation: found by the NLP
    moving: list[str]
    state_kf: int  # keyframe whose attachments hold during the motion
    operation: dict[str, Any] | None = None
    op_index: int | None = None
    motion: dict[str, Any] | None = None


class _Scene:
    """Poses, carried objects and allowed contacts of a plan, per keyframe."""

    def __init__(self, plan: dict[str, Any], problem: Problem):
        self.plan, self.problem = plan, problem
        self.keyframes = plan["keyframes"]
        self.poses = [{o: list_to_pose(e["pose"]) for o, e in kf["objects"].items()}
                      for kf in self.keyframes]
        self.objects = {o.name: o for o in problem.objects}

    def openings(self, k: int) -> dict[str, float]:
        out = {}
        for v in self.problem.vises:
            held = self.keyframes[k].get("vises", {}).get(v.name, {}).get("closed_on")
            out[v.name] = (v.max_opening if held is None else
                           min(jaw_width(self.problem.object(held), self.poses[k][held][:3, :3],
                                         v), v.max_opening))
        return out

    def rules(self, k: int, moving: Iterable[str]) -> dict[str, tuple]:
        """How each object moves while keyframe ``k``'s attachments hold: ``("held", robot,
        rel)``, ``("attached", parent, rel)`` or ``("fixed", pose)``."""
        kf = self.keyframes[k]
        rules: dict[str, tuple] = {}
        for name, entry in kf["objects"].items():
            att = entry["attached"]
            if att["kind"] == "held":
                rules[name] = ("held", att["robot"], list_to_pose(att["relative_pose"]))
            elif att["kind"] == "attached":
                rules[name] = ("attached", att["to"], list_to_pose(att["relative_pose"]))
        carried = set(rules)
        moving = set(moving)

        def moves(name: str, depth: int = 0) -> bool:
            rule = rules.get(name)
            if rule is None or depth > 32:
                return False
            if rule[0] == "held":
                return rule[1] in moving
            return rule[0] == "attached" and moves(rule[1], depth + 1)

        for name, entry in kf["objects"].items():
            if name in carried:
                continue
            att = entry["attached"]
            support = att.get("on")
            if att["kind"] == "resting" and support in self.objects and moves(support):
                rel = inverse(self.poses[k][support]) @ self.poses[k][name]
                rules[name] = ("attached", support, rel)
            else:
                rules[name] = ("fixed", self.poses[k][name])
        return rules

    @staticmethod
    def place(rules: dict[str, tuple], tcps: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """World poses of every object for grasp frames ``tcps``."""
        out: dict[str, np.ndarray] = {}

        def pose(name: str, depth: int = 0) -> np.ndarray:
            if name not in out:
                rule = rules[name]
                if rule[0] == "held":
                    out[name] = tcps[rule[1]] @ rule[2]
                elif rule[0] == "attached" and depth < 32:
                    out[name] = pose(rule[1], depth + 1) @ rule[2]
                else:
                    out[name] = rule[1] if rule[0] == "fixed" else np.eye(4)
            return out[name]

        for name in rules:
            pose(name)
        return out

    @staticmethod
    def carried_by(rules: dict[str, tuple], robot: str) -> list[str]:
        """Objects that move with ``robot``'s hand (held, or attached to something held)."""

        def root(name: str, depth: int = 0) -> str | None:
            rule = rules[name]
            if rule[0] == "held":
                return rule[1]
            if rule[0] == "attached" and depth < 32:
                return root(rule[1], depth + 1)
            return None

        return [n for n in rules if root(n) == robot]

    def relations(self, k: int, moving: Iterable[str]) -> set[frozenset[str]]:
        """Contacts that hold during a motion under keyframe ``k``'s attachments: carried
        objects with their robot, resting objects with their support, attachments; a held
        object with the support it was picked from while its robot keeps still."""
        moving = set(moving)
        kf = self.keyframes[k]
        pairs: set[frozenset[str]] = set()
        rules = self.rules(k, moving)
        for robot in {r["name"] for r in self.plan["robots"]}:
            for name in self.carried_by(rules, robot):
                pairs.add(frozenset((f"object/{name}", f"robot/{robot}")))
        for name, entry in kf["objects"].items():
            att = entry["attached"]
            if att["kind"] == "held":
                support = att.get("resting_on")
                if support and att["robot"] not in moving:
                    pairs.add(frozenset((f"object/{name}", self._body(support))))
            elif att["kind"] == "attached":
                pairs.add(frozenset((f"object/{name}", f"object/{att['to']}")))
            else:
                support = att.get("on") or att.get("vise")
                if support:
                    pairs.add(frozenset((f"object/{name}", self._body(support))))
        return pairs

    def _body(self, name: str) -> str:
        if any(s.name == name for s in self.problem.surfaces):
            return f"surface/{name}"
        if any(v.name == name for v in self.problem.vises):
            return f"vise/{name}"
        return f"object/{name}"


def _allowed_at(problem: Problem, plan: dict[str, Any], k: int) -> set[frozenset[str]]:
    """The contacts ``lgpforce.verify`` allows at keyframe ``k``."""
    from lgpforce.verify import _allowed_contacts

    return _allowed_contacts(problem, plan, k)


# --- held-object spheres ------------------------------------------------------------------


def _cover(shape: Box | Cylinder, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` spheres (object frame) covering a box or cylinder: slabs along its longest
    axis (a cylinder's own axis), each covered by its circumscribed sphere."""
    h = shape_height(shape)
    if isinstance(shape, Cylinder):
        dims, axis = np.array([2 * shape.radius, 2 * shape.radius, h]), 2
    else:
        dims = np.array(shape.size, float)
        axis = int(np.argmax(dims))
    length = dims[axis] / count
    centres = np.zeros((count, 3))
    centres[:, 2] = h / 2
    centres[:, axis] += -dims[axis] / 2 + length * (np.arange(count) + 0.5)
    if isinstance(shape, Cylinder):
        r = math.hypot(shape.radius, length / 2)
    else:
        other = [dims[i] / 2 for i in range(3) if i != axis]
        r = math.sqrt(other[0] ** 2 + other[1] ** 2 + (length / 2) ** 2)
    return centres, np.full(count, r + HELD_MARGIN)


def _sphere_counts(shapes: list[Box | Cylinder], budget: int) -> list[int]:
    counts = []
    for shape in shapes:
        if isinstance(shape, Cylinder):
            ratio = 1.5 * shape.height / (2 * shape.radius)
        else:
            dims = sorted(shape.size)
            ratio = dims[2] / max(dims[1], 1e-6)
        counts.append(int(np.clip(math.ceil(ratio - 1e-9), 1, 6)))
    while sum(counts) > budget and max(counts) > 1:
        counts[int(np.argmax(counts))] -= 1
    return counts


# --- segments ---------------------------------------------------------------------------------


def _robot_args(problem: Problem, action: dict[str, Any]) -> list[str]:
    names = {r.name for r in problem.robots}
    return [a for a in action.get("args", {}).values() if a in names]


def _motion(op: dict[str, Any], options: PathOptions) -> dict[str, Any] | None:
    """How the grasp frame moves during an operation (world), or None (it holds still)."""
    F = list_to_pose(op["task_frame"])
    local = np.asarray(op["exerted_wrench_local"], float)
    name = op["operation"]
    if name in ("twist", "push_twist"):
        sense = 1.0 if local[5] >= 0 else -1.0
        return {"type": "rotation", "axis": F[:3, 2].tolist(), "point": F[:3, 3].tolist(),
                "angle": sense * options.twist_angle}
    if name == "press":
        f = F[:3, :3] @ local[:3]
        if np.linalg.norm(f) < 1e-9:
            return None
        return {"type": "translation", "direction": (f / np.linalg.norm(f)).tolist(),
                "distance": options.press_depth}
    if name == "slice":
        t = F[:3, :3] @ np.array([local[0], local[1], 0.0])
        if np.linalg.norm(t) < 1e-9:
            return None
        return {"type": "translation", "direction": (t / np.linalg.norm(t)).tolist(),
                "distance": options.slice_length}
    return None


def _motion_at(motion: dict[str, Any], s: float) -> np.ndarray:
    """World rigid motion (4x4) at fraction ``s`` of an operation."""
    if motion["type"] == "rotation":
        axis = np.asarray(motion["axis"], float)
        point = np.asarray(motion["point"], float)
        R = pin.exp3(axis * motion["angle"] * s)
        return homogeneous(R, point - R @ point)
    return homogeneous(np.eye(3), s * motion["distance"] * np.asarray(motion["direction"]))


# --- the planner --------------------------------------------------------------------------


class _PathPlanner:
    def __init__(self, plan: dict[str, Any], problem: Problem, options: PathOptions):
        self.plan, self.problem, self.options = plan, problem, options
        self.scene = _Scene(plan, problem)
        self.arms = {r["name"]: _Arm(r, problem) for r in plan["robots"]}
        self.checker = checker_for(problem)
        self.gravity = np.array([0.0, 0.0, -float(problem.gravity)])
        self.timing = {"nlp": 0.0, "coal": 0.0, "build": 0.0, "worker_segments": 0}
        self.static_obstacles: dict[tuple, _Obstacles] = {}
        self._obstacle_memo: dict[tuple, tuple[dict[str, tuple], _Obstacles]] = {}
        # the surface a robot stands on is the half-space z >= its top for that robot's spheres
        self.floors = {r: self.checker.standing_surface(r) for r in self.arms}
        self.floor_top = {r: (next(s.centre[2] for s in problem.surfaces if s.name == f)
                              if f is not None else None) for r, f in self.floors.items()}

    # --- obstacles ---------------------------------------------------------------------

    def _static(self, openings: dict[str, float], floor: str | None) -> _Obstacles:
        """Surfaces (but ``floor``, a half-space of its own in the NLP) and vise boxes."""
        key = (tuple(sorted(openings.items())), floor)
        if key not in self.static_obstacles:
            parts = []
            for s in self.problem.surfaces:
                if s.name == floor:
                    continue
                T = homogeneous(rpy_to_matrix(0.0, 0.0, s.yaw),
                                np.array(s.centre) - [0.0, 0.0, s.thickness / 2])
                parts.append(_box(f"surface/{s.name}", T, np.array([*s.size, s.thickness])))
            for v in self.problem.vises:
                for _part, size, T in vise_boxes(self.problem, v, openings[v.name]):
                    parts.append(_box(f"vise/{v.name}", T, size))
            self.static_obstacles[key] = _Obstacles.join(parts)
        return self.static_obstacles[key]

    def _obstacles(self, robot: str, rules: dict[str, tuple], qs: dict[str, np.ndarray],
                   openings: dict[str, float]) -> _Obstacles:
        """Everything ``robot`` must stay clear of, with the others at ``qs`` (read-only).
        What it carries is not among them, so its own configuration does not matter: the
        obstacles are kept per rules, openings and the other robots' configurations (a
        segment asks at every waypoint, the others mostly still)."""
        key = (robot, id(rules), tuple(sorted(openings.items())),
               tuple((r, np.asarray(q, float).tobytes()) for r, q in qs.items() if r != robot))
        kept = self._obstacle_memo.get(key)
        if kept is not None and kept[0] is rules:
            return kept[1]
        if len(self._obstacle_memo) > OBSTACLE_MEMO:
            self._obstacle_memo.clear()
        obstacles = self._obstacles_now(robot, rules, qs, openings)
        self._obstacle_memo[key] = (rules, obstacles)
        return obstacles

    def _obstacles_now(self, robot: str, rules: dict[str, tuple], qs: dict[str, np.ndarray],
                       openings: dict[str, float]) -> _Obstacles:
        tcps = {r: self.arms[r].tcp(q) for r, q in qs.items()}
        poses = _Scene.place(rules, tcps)
        mine = set(_Scene.carried_by(rules, robot))
        parts = [self._static(openings, self.floors[robot]), self.arms[robot].base_obstacles]
        for name, T in poses.items():
            if name not in mine:
                parts.append(_primitive(f"object/{name}", T, self.scene.objects[name].shape))
        for other, q in qs.items():
            if other != robot:
                arm = self.arms[other]
                parts.append(_spheres_as_obstacles(f"robot/{other}", arm.centres(q, "all"),
                                                   arm.all_radii))
        return _Obstacles.join(parts)

    def _held(self, robot: str, rules: dict[str, tuple], tcps: dict[str, np.ndarray]
              ) -> tuple[np.ndarray, np.ndarray]:
        """Spheres (grasp frame) covering what ``robot`` carries: centres (3, H), radii (H)."""
        names = _Scene.carried_by(rules, robot)
        poses = _Scene.place(rules, tcps)
        shapes = [self.scene.objects[n].shape for n in names]
        counts = _sphere_counts(shapes, HELD_SPHERES)
        centres, radii = [], []
        inv = inverse(tcps[robot])
        for name, shape, count in zip(names, shapes, counts, strict=True):
            c, r = _cover(shape, count)
            T = inv @ poses[name]
            centres.append(c @ T[:3, :3].T + T[:3, 3])
            radii.append(r)
        Hc = np.zeros((3, HELD_SPHERES))
        Hr = np.zeros(HELD_SPHERES)
        if centres:
            C = np.vstack(centres)[:HELD_SPHERES]
            Rr = np.concatenate(radii)[:HELD_SPHERES]
            Hc[:, :len(Rr)] = C.T
            Hr[:len(Rr)] = Rr
        return Hc, Hr

    def _carry_load(self, robot: str, rules: dict[str, tuple], tcps: dict[str, np.ndarray]
                    ) -> _Load:
        """The weight of what ``robot`` carries, held up by the hand."""
        names = _Scene.carried_by(rules, robot)
        poses = _Scene.place(rules, tcps)
        load = _Load()
        mass = sum(self.scene.objects[n].mass for n in names)
        if mass > 0:
            inv = inverse(tcps[robot])
            moment = np.zeros(3)
            for name in names:
                obj = self.scene.objects[name]
                c = poses[name][:3, :3] @ obj.centre_of_mass() + poses[name][:3, 3]
                moment += obj.mass * (inv @ np.append(c, 1.0))[:3]
            load.f_g = -mass * self.gravity
            load.com = moment / mass
        return load

    def _load(self, seg: _Segment, robot: str, rules: dict[str, tuple]) -> _Load:
        if seg.kind == "operation":
            return self._operation_load(robot, seg.operation, rules)
        tcps = {r: self.arms[r].tcp(q) for r, q in seg.start.items()}
        return self._carry_load(robot, rules, tcps)

    def _operation_load(self, robot: str, op: dict[str, Any], rules: dict[str, tuple]
                        ) -> _Load:
        """The certificate's load on ``robot``'s joints in ``op``, split into the parts that
        move with the hand (the exerted wrench at its point, the weight of carried objects:
        both fixed in the grasp frame, so taken at the keyframe) and the constant rest."""
        k = op["keyframe"]
        tcps = {r: self.arms[r].tcp(np.asarray(q, float))
                for r, q in self.plan["keyframes"][k]["q"].items()}
        tcp = tcps[robot]
        chain = [j for j in op["chain"] if j["type"] == "robot_joints"
                 and j["parameters"].get("robot") == robot]
        if not chain:
            return self._carry_load(robot, rules, tcps)
        carried = set(_Scene.carried_by(rules, robot))
        inv = inverse(tcp)
        load = _Load()
        signed_mass, moment_arm = 0.0, np.zeros(3)
        F = list_to_pose(op["task_frame"])
        for term in chain[0]["load_terms"]:
            w = np.asarray(term["wrench_world"], float) * term["sign"]
            if term["kind"] == "exerted":
                p = F[:3, 3]
                load.f_ex = load.f_ex + w[:3]
                load.t_ex = load.t_ex + w[3:] - np.cross(p, w[:3])
                load.a_ex = (inv @ np.append(p, 1.0))[:3]
            elif term["kind"] == "gravity" and term["object"] in carried:
                obj = self.scene.objects[term["object"]]
                T = self.scene.poses[op["keyframe"]][term["object"]]
                c = T[:3, :3] @ obj.centre_of_mass() + T[:3, 3]
                m = term["sign"] * obj.mass
                signed_mass += m
                moment_arm += m * (inv @ np.append(c, 1.0))[:3]
            else:
                load.Wc = load.Wc + w
        if abs(signed_mass) > 1e-12:
            load.f_g = signed_mass * self.gravity
            load.com = moment_arm / signed_mass
        return load

    # --- one segment -------------------------------------------------------------------

    def run(self, key: str | None = None, lender: _Lender | None = None) -> PathResult:
        """Every segment in plan order. The forceful operations are planned first (each
        starts where the transits before it end: at their keyframes), then the transits, in
        two processes when a path worker is ready (:class:`_Lender`; ``key`` names the plan
        there: a transit is lent while the operations are planned too, and ``lender`` may
        hold transits lent before, by :func:`start_early`); the segments are assembled in
        order either way."""
        start = time.perf_counter()
        current = {r: np.asarray(q, float) for r, q in self.plan["keyframes"][0]["q"].items()}
        segs: list[_Segment] = []
        lender = lender or _Lender(self, key, {})
        done = lender.done
        try:
            self._plan_segments(segs, done, lender, current)
            lender.transits([s for s in segs if s.index not in done])
        finally:
            lender.abandon()
        timeline = {r: [np.asarray(q, float).copy()]
                    for r, q in self.plan["keyframes"][0]["q"].items()}
        current = {r: timeline[r][-1].copy() for r in self.arms}
        segments: list[dict[str, Any]] = []
        reasons: list[str] = []
        keyframe_samples = [0]
        for seg in segs:
            if any(not np.array_equal(seg.start[r], current[r]) for r in self.arms):
                # not where the segment before ended (a transit whose keyframe configuration
                # collides ends every robot at its keyframe): plan it again from there
                moving = seg.moving if seg.kind == "operation" else [
                    r for r in self.arms if np.linalg.norm(seg.end[r] - current[r]) > STILL]
                seg = replace(seg, start=dict(current), moving=moving)
                done[seg.index] = self._segment(seg)
            record, path = done[seg.index]
            self._append(timeline, segments, record, path, current)
            reasons += record.pop("_reasons")
            if seg.kind == "transit":
                keyframe_samples.append(record["samples"][-1])
            current = {r: timeline[r][-1].copy() for r in self.arms}
        seconds = time.perf_counter() - start
        return self._result(timeline, segments, reasons, keyframe_samples, seconds)

    def _plan_segments(self, segs: list[_Segment],
                       done: dict[int, tuple[dict[str, Any], dict[str, np.ndarray]]],
                       lender: _Lender, current: dict[str, np.ndarray]) -> None:
        """Every segment of the plan into ``segs``, the operations planned into ``done``
        (a transit lent to the worker meanwhile); the transits' starts predicted."""
        o = self.options
        for k in range(1, len(self.plan["keyframes"])):
            current = self._transit(segs, k, current)
            ops = self._operations(k)
            acting = _robot_args(self.problem, self.plan["skeleton"][k - 1])
            for i, op in ops:
                robot = acting[0] if acting else None
                motion = _motion(op, o) if robot is not None else None
                seg = _Segment(len(segs), "operation", k, self.plan["keyframes"][k]["action"],
                               dict(current), None, [robot] if motion is not None else [], k,
                               op, i, motion)
                segs.append(seg)
                # one transit for the worker while this process plans the operation (the
                # transit after the operation starts where its motion ends: it is known, and
                # lent, once the operation is planned)
                lender.offer([s for s in segs if s.kind == "transit" and s.index not in done],
                             at_least=1, depth=1)
                done[seg.index] = record, path = lender.timed(seg)
                lender.collect(wait=False)
                current = {r: (np.asarray(path[r][-1], float) if r in path else current[r]).copy()
                           for r in self.arms}

    def _transit(self, segs: list[_Segment], k: int, current: dict[str, np.ndarray]
                 ) -> dict[str, np.ndarray]:
        """Append transit ``k`` (from ``current`` to keyframe ``k``) to ``segs``; where the
        robots are after it."""
        kf = self.plan["keyframes"][k]
        target = {r: np.asarray(q, float) for r, q in kf["q"].items()}
        moving = [r for r in self.arms if np.linalg.norm(target[r] - current[r]) > STILL]
        segs.append(_Segment(len(segs), "transit", k, kf["action"], dict(current), target,
                             moving, k - 1))
        # a transit ends exactly at its keyframe (the robots that move) or where it began
        return {r: (target[r] if r in moving else current[r]).copy() for r in self.arms}

    def _operations(self, k: int) -> list[tuple[int, dict[str, Any]]]:
        """The forceful operations of keyframe ``k`` with their certificate indices."""
        return [(i, op) for i, op in enumerate(self.plan.get("forceful_operations", []))
                if op["keyframe"] == k]

    def leading_transits(self) -> list[_Segment]:
        """The transits up to the first keyframe with a forceful operation (its own
        included): the segments whose starts are known before any operation is planned, as
        :meth:`_plan_segments` numbers them."""
        current = {r: np.asarray(q, float) for r, q in self.plan["keyframes"][0]["q"].items()}
        segs: list[_Segment] = []
        for k in range(1, len(self.plan["keyframes"])):
            current = self._transit(segs, k, current)
            if self._operations(k):
                break
        return segs

    def _result(self, timeline: dict[str, list[np.ndarray]], segments: list[dict[str, Any]],
                reasons: list[str], keyframe_samples: list[int], seconds: float) -> PathResult:
        o = self.options
        trajectory = {
            "method": "optimised",
            "waypoints_per_segment": o.waypoints,
            "dense_samples": o.dense,
            "interpolation": "linear in joint space between consecutive samples",
            "robots": {r: [[round(float(v), _ROUND) for v in q] for q in path]
                       for r, path in timeline.items()},
            "keyframe_samples": keyframe_samples,
            "segments": segments,
            "ok": not reasons,
            "reasons": reasons,
            "seconds": seconds,
        }
        timing = dict(self.timing, total=seconds)
        return PathResult(not reasons, reasons, trajectory, seconds, timing)

    @staticmethod
    def _append(timeline: dict[str, list[np.ndarray]], segments: list[dict[str, Any]],
                record: dict[str, Any], path: dict[str, np.ndarray],
                current: dict[str, np.ndarray]) -> None:
        first = len(next(iter(timeline.values()))) - 1
        n = record["waypoints"]
        for r, samples in timeline.items():
            Q = path.get(r)
            for i in range(1, n + 1):
                samples.append(Q[i].copy() if Q is not None else current[r].copy())
        record["samples"] = list(range(first, first + n + 1))
        segments.append(record)

    def _segment(self, seg: _Segment) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        o = self.options
        where = f"segment {seg.index} ({seg.text}" + (
            f", {seg.operation['operation']}" if seg.operation else "") + ")"
        rules = self.scene.rules(seg.state_kf, seg.moving)
        record: dict[str, Any] = {
            "index": seg.index, "from": seg.action - 1 if seg.kind == "transit" else seg.action,
            "to": seg.action, "kind": seg.kind, "action": seg.text,
            "forceful": seg.kind == "operation", "robots": list(seg.moving),
            "operation": seg.operation["operation"] if seg.operation else None,
            "motion": seg.motion, "waypoints": o.waypoints,
            "objects": self._object_record(rules),
        }
        if seg.kind == "transit":
            open_a, open_b = self.scene.openings(seg.action - 1), self.scene.openings(seg.action)
        else:
            open_a = open_b = self.scene.openings(seg.action)
        record["vise_openings"] = {v: [open_a[v], open_b[v]] for v in open_a}
        reasons: list[str] = []
        n = o.waypoints
        if not seg.moving:
            path = {r: np.tile(seg.start[r], (n + 1, 1)) for r in self.arms}
            record.update(_public(self._finish(seg, path, rules, open_a, open_b, n,
                                               ends_only=True)))
            record["clearance"] = None
            record["attempts"] = 0
            record["ipopt_status"] = None
            if record["collisions"]:
                reasons.append(f"{where}: {record['collisions'][0]}")
            record["_reasons"] = reasons
            return record, path
        # the endpoints themselves must be admissible: no re-optimisation can repair them
        ends = {r: np.tile(seg.start[r], (2, 1)) for r in self.arms}
        if seg.end is not None:
            for r in self.arms:
                ends[r][1] = seg.end[r]
        end_check = _public(self._finish(seg, ends, rules, open_a, open_b, 1, ends_only=True))
        if end_check["collisions"]:
            record.update(end_check, clearance=None, attempts=0, ipopt_status=None)
            record["ok"] = False
            reasons.append(f"{where}: {end_check['collisions'][0]}, a keyframe configuration "
                           "(no path can repair it)")
            # the straight line, so that the timeline still meets the keyframes
            path = {r: np.linspace(ends[r][0], ends[r][1], n + 1) for r in self.arms}
            record["_reasons"] = reasons
            return record, path
        attempts = []
        guess: dict[str, np.ndarray] | None = None
        plan_n = n
        result = None
        tried_home = False
        drop: set[str] = set()
        for attempt in range(o.attempts if seg.kind == "transit" else 1):
            # attempt 0: n waypoints from the straight line (with the contact zones' IK);
            # then a deep collision restarts through the home configuration with a larger
            # clearance, a shallow one (typically cut between two waypoints) refines the
            # previous path with twice the waypoints; the last attempt has both
            deep = result is not None and result[1]["_deepest"] > DEEP
            via_home = deep and not tried_home
            clearance = o.clearance if attempt == 0 or not deep else o.retry_clearance
            if attempt > 0 and (not deep or attempt == o.attempts - 1):
                plan_n = 2 * n
            if via_home:
                tried_home = True
                guess = None
            elif guess is not None and len(next(iter(guess.values()))) != plan_n + 1:
                guess = {r: _resample(Q, plan_n) for r, Q in guess.items()}
            path, status = self._optimise(seg, rules, open_a, plan_n, clearance, guess,
                                          via_home, drop)
            check = self._finish(seg, path, rules, open_a, open_b, plan_n)
            if not check["ok"]:
                # a zone that collides is blocked (e.g. by the other arm): free it, and start
                # again rather than refine the blocked path
                blocked = set(check["_zone_hits"]) - drop
                if blocked:
                    drop |= blocked
                    check["_deepest"] = max(check["_deepest"], 2 * DEEP)
            if seg.kind == "operation" and not check["ok"]:
                # a diverged solve says less than the motion itself: judge the IK path
                follow = {r: (self._follow(seg, r, plan_n) if r in seg.moving else Q)
                          for r, Q in path.items()}
                alt = self._finish(seg, follow, rules, open_a, open_b, plan_n)
                if len(alt["limits"]) < len(check["limits"]) or alt["ok"]:
                    path, check, status = follow, alt, status + " (IK path kept)"
            attempts.append(status)
            result = (path, check, clearance, plan_n)
            if check["ok"]:
                break
            guess = path
        path, check, clearance, plan_n = result
        check = _public(check)
        record.update(check, waypoints=plan_n, clearance=clearance, attempts=len(attempts),
                      ipopt_status=attempts[-1])
        if not check["ok"]:
            again = " after re-optimisation" if len(attempts) > 1 else ""
            for problem_text in (check["collisions"][:1] + check["limits"][:1]):
                reasons.append(f"{where}: {problem_text}{again}")
        record["_reasons"] = reasons
        return record, path

    def _object_record(self, rules: dict[str, tuple]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, rule in rules.items():
            if rule[0] == "held":
                out[name] = {"held_by": rule[1], "frame": self.arms[rule[1]].frame,
                             "relative_pose": pose_to_list(rule[2])}
            elif rule[0] == "attached":
                out[name] = {"attached_to": rule[1], "relative_pose": pose_to_list(rule[2])}
            else:
                out[name] = {"fixed": pose_to_list(rule[1])}
        return out

    # --- optimisation --------------------------------------------------------------------

    def _optimise(self, seg: _Segment, rules: dict[str, tuple], openings: dict[str, float],
                  n: int, clearance: float, guess: dict[str, np.ndarray] | None,
                  via_home: bool = False, drop: set[str] = frozenset()
                  ) -> tuple[dict[str, np.ndarray], str]:
        """Optimise every moving robot in turn (the others follow their current paths)."""
        paths: dict[str, np.ndarray] = {}
        targets: dict[str, dict[int, np.ndarray]] = {}
        for r in self.arms:
            if r not in seg.moving:
                paths[r] = np.tile(seg.start[r], (n + 1, 1))
                continue
            if seg.end is None:
                paths[r] = self._follow(seg, r, n)
                tcp0 = self.arms[r].tcp(seg.start[r])
                targets[r] = {i: _motion_at(seg.motion, i / n) @ tcp0 for i in range(1, n + 1)}
                continue
            targets[r], zone_path = self._zones(seg, r, rules, n, drop)
            if guess is not None and r in guess and len(guess[r]) == n + 1:
                paths[r] = guess[r]
            elif via_home:
                paths[r] = _blend(seg.start[r], seg.end[r], zone_path, n, self.arms[r].home)
            else:
                # the straight line, or through the home configuration when that starts
                # less deep in the obstacles (Ipopt leaves a deep start slowly); a straight
                # line with no shortfall (most transits) is not compared
                straight = _blend(seg.start[r], seg.end[r], zone_path, n, None)
                depth = self._violation(seg, r, straight, rules, openings, clearance)
                paths[r] = straight
                if depth > 0.0:
                    home = _blend(seg.start[r], seg.end[r], zone_path, n, self.arms[r].home)
                    if self._violation(seg, r, home, rules, openings, clearance) < depth:
                        paths[r] = home
        statuses = []
        for r in seg.moving:
            Q, status = self._optimise_robot(seg, r, paths, rules, openings, n, clearance,
                                             targets[r])
            paths[r] = Q
            statuses.append(status)
        return paths, ", ".join(statuses)

    def _violation(self, seg: _Segment, robot: str, Q: np.ndarray, rules: dict[str, tuple],
                   openings: dict[str, float], clearance: float) -> float:
        """How deep a candidate path of ``robot`` (the others still) is in the obstacles: the
        summed shortfall of every sphere's gap below the clearance at the inner waypoints,
        beyond what the endpoints themselves have."""
        arm = self.arms[robot]
        still = {r: seg.start[r] for r in self.arms}
        tcps = {r: self.arms[r].tcp(q) for r, q in still.items()}
        Hc, Hr = self._held(robot, rules, tcps)
        radii = np.concatenate([arm.nlp_radii, Hr])
        total, ends = 0.0, []
        n = len(Q) - 1
        obstacles = [self._obstacles(robot, rules, still | {robot: Q[i]}, openings)
                     for i in range(n + 1)]
        gaps = _gaps_along(_centres_along(arm, Q, Hc), radii, obstacles)
        for i in (0, n, *range(1, n)):
            obs, g = obstacles[i], gaps[i]
            g[radii <= 0] = np.inf
            own_base = np.array([nm == f"{robot}/{BASE_LINK}" for nm in obs.names], bool)
            g[np.ix_(~arm.self_mask, own_base)] = np.inf
            low = np.min(g, axis=1, initial=np.inf)
            if i in (0, n):
                ends.append(low)
                continue
            total += float(np.sum(np.maximum(0.0, np.minimum(clearance, np.minimum(*ends))
                                              - low)))
        return total

    def _zones(self, seg: _Segment, robot: str, rules: dict[str, tuple], n: int,
               drop: set[str] = frozenset()
               ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """Grasp-frame targets of a transit's first and last ``approach`` fraction where the
        robot is in contact at that end: it leaves along its grasp frame's -z (lifting
        straight up when it carries something) and arrives along +z (from straight above when
        it carries something), over ``APPROACH_DISTANCE``. Returns the targets and their IK
        configurations; a zone whose IK fails within the joint limits, or whose configurations
        collide (coal) with what may not be touched there, is left free."""
        o = self.options
        arm = self.arms[robot]
        A = max(1, int(round(o.approach * n)))
        carried = bool(_Scene.carried_by(rules, robot))
        me = f"robot/{robot}"

        def touching(k: int) -> bool:
            return carried or any(me in pair and any(x.startswith("object/") for x in pair)
                                  for pair in _allowed_at(self.problem, self.plan, k))

        targets: dict[int, np.ndarray] = {}
        configs: dict[int, np.ndarray] = {}
        ends = []
        relations = self.scene.relations(seg.state_kf, seg.moving)
        if "start" not in drop and touching(self._last_action(robot, seg.action)):
            T0 = arm.tcp(seg.start[robot])
            up = np.array([0.0, 0.0, 1.0]) if carried else -T0[:3, 2]
            ends.append((seg.start[robot], [(i, homogeneous(np.eye(3), i / A * APPROACH_DISTANCE
                                                            * up) @ T0)
                                            for i in range(1, A + 1)],
                         relations | self._start_contacts(seg, robot),
                         self.scene.openings(seg.action - 1)))
        if "end" not in drop and touching(seg.action):
            T1 = arm.tcp(seg.end[robot])
            down = np.array([0.0, 0.0, -1.0]) if carried else T1[:3, 2]
            ends.append((seg.end[robot], [(n - i, homogeneous(
                np.eye(3), -i / A * APPROACH_DISTANCE * down) @ T1) for i in range(1, A + 1)],
                relations | _allowed_at(self.problem, self.plan, seg.action),
                self.scene.openings(seg.action - 1)))
        for q_end, zone, allowed, openings in ends:
            qs = _ik_path(arm, q_end, [T for _i, T in zone])
            if qs is None:
                continue  # out of reach within the joint limits: a free end
            blocked = False
            for q in qs:  # a zone through something it may not touch is no use
                config = dict(seg.start) | {robot: q}
                tcps = {r: self.arms[r].tcp(c) for r, c in config.items()}
                if self.checker.check(config, _Scene.place(rules, tcps), allowed, openings):
                    blocked = True
                    break
            if blocked:
                continue
            for (i, T), q in zip(zone, qs, strict=True):
                targets[i] = T
                configs[i] = q
        return targets, configs

    def _start_contacts(self, seg: _Segment, robot: str) -> set[frozenset[str]]:
        """What ``robot`` may touch at the start of transit ``seg``: the contacts of the
        keyframe before it and those of the robot's own last action (it is still there)."""
        pairs = set(_allowed_at(self.problem, self.plan, seg.action - 1))
        pairs |= {pair for pair in _allowed_at(self.problem, self.plan,
                                               self._last_action(robot, seg.action))
                  if f"robot/{robot}" in pair}
        return pairs

    def _last_action(self, robot: str, k: int) -> int:
        """The keyframe of ``robot``'s last action before keyframe ``k`` (0: none): where it
        still is at the start of transit ``k``, with that action's contacts."""
        for j in range(k - 1, 0, -1):
            if robot in _robot_args(self.problem, self.plan["skeleton"][j - 1]):
                return j
        return 0

    def _follow(self, seg: _Segment, robot: str, n: int) -> np.ndarray:
        """Initial guess of an operation: IK along the grasp-frame path."""
        arm = self.arms[robot]
        tcp0 = arm.tcp(seg.start[robot])
        targets = [_motion_at(seg.motion, i / n) @ tcp0 for i in range(1, n + 1)]
        qs = _ik_path(arm, seg.start[robot], targets, strict=False)
        return np.array([seg.start[robot], *qs])

    def _optimise_robot(self, seg: _Segment, robot: str, paths: dict[str, np.ndarray],
                        rules: dict[str, tuple], openings: dict[str, float], n: int,
                        clearance: float, targets: dict[int, np.ndarray]
                        ) -> tuple[np.ndarray, str]:
        """One robot's waypoints (the others along ``paths``): select the obstacle slots at the
        current path, solve, and again from the solution while a sphere is found too close to
        an obstacle that held no slot (at most ``ACTIVATION_ROUNDS`` solves)."""
        o = self.options
        arm = self.arms[robot]
        t0 = time.perf_counter()
        key_before = len(_SOLVERS)
        solver = _solver(arm.model_name, arm.opening, n, o)
        built = 0.0 if len(_SOLVERS) > key_before else solver.build_seconds
        m, s = solver.m, solver.s
        guess = np.clip(paths[robot], arm.lower, arm.upper)
        q0 = seg.start[robot]
        Hc, Hr = self._held(robot, rules, {r: self.arms[r].tcp(q) for r, q in seg.start.items()})
        load = self._load(seg, robot, rules)
        obstacles = [self._obstacles(robot, rules, {r: paths[r][i] for r in self.arms},
                                     openings) for i in range(n + 1)]
        radii = np.concatenate([arm.nlp_radii, Hr])

        top = self.floor_top[robot]

        def all_gaps(Q: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
            """The obstacle gaps at each waypoint, and the plane gaps ((n + 1, s): above the
            standing surface)."""
            Cs = _centres_along(arm, Q, Hc)
            plane = np.array([C[:, 2] - radii - (top if top is not None else -1e3)
                              for C in Cs])
            return _gaps_along(Cs, radii, obstacles), plane

        gaps0, plane0 = all_gaps(guess)
        A = max(1, int(round(o.approach * n)))
        zones = (seg.kind == "transit" and 1 in targets, seg.kind == "transit"
                 and (n - 1) in targets)
        carried = set(_Scene.carried_by(rules, robot))
        names = obstacles[0].names

        def required(g: list[np.ndarray], i: int) -> np.ndarray:
            """The gap a pair must keep at waypoint ``i`` (``g``: gaps along the guess).

            Along a prescribed grasp-frame path (an operation, a transit's contact zone) no
            closer than along the guess (which follows it; whether that is free is the coal
            check's verdict), next to a zone ramping from there to the clearance over ``A``
            waypoints; near a free end ramping from the endpoint's own gap; elsewhere the
            clearance."""
            if seg.kind == "operation":
                return np.minimum(clearance, g[i] - OP_SLACK)
            lb = np.full(g[i].shape, clearance)
            for zone, j, toward in ((zones[0], i, 0), (zones[1], n - i, n)):
                # j: waypoints from this end; toward: the end's index
                if zone:
                    edge = g[A if toward == 0 else n - A] - OP_SLACK
                    if j <= A:
                        lb = np.minimum(lb, g[i] - OP_SLACK)
                    elif j < 2 * A:
                        lb = np.minimum(lb, edge + (clearance - edge) * (j - A) / A)
                elif j < A:
                    lb = np.minimum(lb, g[toward] + (clearance - g[toward]) * j / A)
            return lb

        plane_lb = np.array([required(list(plane0), i) for i in range(n + 1)])
        plane_lb[:, radii <= 0] = -np.inf
        if top is None:
            plane_lb[:] = -np.inf
        allowed = (_allowed_at(self.problem, self.plan, seg.action)
                   if seg.kind == "operation" else set())
        free_names = self._allowed_obstacles(robot, allowed, names, carried)
        # the required gap of every (sphere, obstacle) pair at every waypoint, and the pairs
        # that may never bind
        bounds, masks = [], []
        for i in range(n + 1):
            obs = obstacles[i]
            lb = required(gaps0, i)
            if seg.kind == "operation":
                lb[:, free_names] = -np.inf  # the objects the operation touches are free
            skip = np.zeros(lb.shape, bool)
            skip[radii <= 0] = True
            own_base = np.array([nm == f"{robot}/{BASE_LINK}" for nm in obs.names], bool)
            skip[np.ix_(~arm.self_mask, own_base)] = True
            skip |= ~np.isfinite(lb)
            bounds.append(lb)
            masks.append(skip)
        far = np.zeros(18)
        far[[0, 4, 8]] = 1.0
        far[9:12] = 1e3
        far[16] = 1.0
        T = np.zeros((12, n))
        tracked = np.zeros(n, bool)
        for i, Ti in targets.items():
            T[:9, i - 1] = Ti[:3, :3].reshape(-1, order="F")
            T[9:12, i - 1] = Ti[:3, 3]
            tracked[i - 1] = True
        Rb = arm.base[:3, :3]
        # the swept margin applies where the motion is free (not along a prescribed path)
        sweep_w = np.array([0.0 if i in targets else SWEEP for i in range(1, n + 1)])
        head = np.concatenate([Rb.reshape(-1, order="F"), arm.base[:3, 3], Rb.T @ self.gravity,
                               Hc.reshape(-1, order="F"), Hr, load.vector(), arm.tau_limit,
                               [top if top is not None else -1e3], sweep_w])
        lbx = np.tile(arm.lower, n + 1)
        ubx = np.tile(arm.upper, n + 1)
        lbx[:7] = ubx[:7] = q0
        ng_gap, ng_tau, ng_track = solver.ng
        tau0 = ng_gap
        lbg = np.concatenate([np.zeros(ng_gap), -np.ones(ng_tau), np.zeros(ng_track)])
        ubg = np.concatenate([np.full(ng_gap, np.inf), np.ones(ng_tau), np.zeros(ng_track)])
        offz = np.where(np.isfinite(plane_lb[1:]), plane_lb[1:], -_OFF).T  # (s, n)
        if seg.kind == "transit":
            lbx[-7:] = ubx[-7:] = seg.end[robot]
            lbg[(n - 1) * s:n * s] = -np.inf  # the fixed end waypoint
            lbg[tau0 + (n - 1) * 7:tau0 + n * 7] = -np.inf
            ubg[tau0 + (n - 1) * 7:tau0 + n * 7] = np.inf
        free_rows = np.repeat(~tracked, 6)
        lbg[tau0 + ng_tau:][free_rows] = -np.inf
        ubg[tau0 + ng_tau:][free_rows] = np.inf
        Q, gaps, statuses = guess, gaps0, []
        for _round in range(ACTIVATION_ROUNDS):
            P = np.tile(far[:, None], (1, n * s * m))
            Off = np.full((s, n * m), -_OFF)
            for i in range(1, n + 1):
                if not len(obstacles[i]):
                    continue
                margin = gaps[i] - bounds[i]
                margin[masks[i] | (gaps[i] > SLOT_CUTOFF)] = np.inf
                order = np.argsort(margin, axis=1)[:, :m]
                params = obstacles[i].params()
                rows = np.arange(s)
                for slot in range(m):
                    idx = order[:, slot]
                    ok = np.isfinite(margin[rows, idx])
                    cols = (i - 1) * s * m + slot * s + rows
                    P[:, cols[ok]] = params[idx[ok]].T
                    Off[ok, (i - 1) * m + slot] = bounds[i][rows[ok], idx[ok]]
            p = np.concatenate([head, P.reshape(-1, order="F"),
                                np.maximum(Off, -_OFF).reshape(-1, order="F"),
                                np.maximum(offz, -_OFF).reshape(-1, order="F"),
                                T.reshape(-1, order="F")])
            if _round == 0 and solver.feasible(Q.reshape(-1), lbx, ubx, p, lbg, ubg):
                X, status = Q.copy(), GUESS_FEASIBLE
            else:
                X, status, _iters = solver.solve(Q.reshape(-1), lbx, ubx, p, lbg, ubg)
            X = np.clip(X, arm.lower, arm.upper)
            X[0] = q0
            if seg.kind == "transit":
                X[n] = seg.end[robot]
            statuses.append(status)
            Q = X
            if status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level", GUESS_FEASIBLE):
                break  # no better selection repairs a failed solve
            gaps, plane = all_gaps(Q)
            worst = min(float(np.min(np.where(masks[i], np.inf, gaps[i] - bounds[i]),
                                     initial=np.inf)) for i in range(1, n))
            worst = min(worst, float(np.min(plane[1:n] - plane_lb[1:n], initial=np.inf)))
            if worst > -ACTIVATION_TOL:
                break
        self.timing["build"] += solver.build_seconds - built  # (the Ipopt part on first use)
        self.timing["nlp"] += time.perf_counter() - t0
        return Q, statuses[-1] + (f" ({len(statuses)} solves)" if len(statuses) > 1 else "")

    @staticmethod
    def _allowed_obstacles(robot: str, allowed: set[frozenset[str]], names: list[str],
                           carried: set[str]) -> np.ndarray:
        """Obstacles (a mask) the robot or what it carries may touch throughout an operation."""
        mine = {f"robot/{robot}"} | {f"object/{c}" for c in carried}
        free = set()
        for pair in allowed:
            items = list(pair)
            if len(items) == 2:
                for a, b in (items, items[::-1]):
                    if a in mine:
                        free.add(b)
        return np.array([nm in free for nm in names], bool)

    # --- certification -------------------------------------------------------------------

    def _finish(self, seg: _Segment, path: dict[str, np.ndarray], rules: dict[str, tuple],
                open_a: dict[str, float], open_b: dict[str, float], n: int,
                ends_only: bool = False) -> dict[str, Any]:
        """Dense coal check, joint limits and torques of a segment's path."""
        o = self.options
        t0 = time.perf_counter()
        A = max(1, int(round(o.approach * n)))
        base_pairs = self.scene.relations(seg.state_kf, seg.moving)
        if seg.kind == "operation":
            start_pairs = end_pairs = mid_pairs = base_pairs | _allowed_at(
                self.problem, self.plan, seg.action)
        else:
            start_pairs = base_pairs | _allowed_at(self.problem, self.plan, seg.action - 1)
            for r in seg.moving:  # a robot still where its last action left it
                start_pairs |= self._start_contacts(seg, r)
            end_pairs = base_pairs | _allowed_at(self.problem, self.plan, seg.action)
            mid_pairs = base_pairs
        ts = [0.0, float(n)] if ends_only else [i / o.dense for i in range(n * o.dense + 1)]
        queries = []
        for t in ts:
            i = min(int(math.floor(t)), n - 1) if n > 0 else 0
            u = t - i
            qs = {r: (1 - u) * Q[i] + u * Q[min(i + 1, len(Q) - 1)] for r, Q in path.items()}
            tcps = {r: self.arms[r].tcp(q) for r, q in qs.items()}
            poses = _Scene.place(rules, tcps)
            if t <= A + 1e-9 and t >= n - A - 1e-9:
                allowed = start_pairs | end_pairs
            elif t <= A + 1e-9:
                allowed = start_pairs
            elif t >= n - A - 1e-9:
                allowed = end_pairs
            else:
                allowed = mid_pairs
            s = t / n if n else 1.0
            openings = {v: (1 - s) * open_a[v] + s * open_b[v] for v in open_a}
            if ends_only and t == 0.0:
                openings = dict(open_a)
            elif ends_only:
                openings = dict(open_b)
            queries.append((qs, poses, allowed, openings))
        collisions: dict[tuple[str, str], tuple[float, float]] = {}
        for t, found in zip(ts, self.checker.check_many(queries), strict=True):
            for c in found:
                key = (c.a, c.b)
                if key not in collisions or c.depth > collisions[key][0]:
                    collisions[key] = (c.depth, t)
        self.timing["coal"] += time.perf_counter() - t0

        def at(t: float) -> str:
            if ends_only:
                return "at its start" if t == 0.0 else "at its end"
            return f"at sample {t:.1f} of {n}"

        texts = [f"collision {a} - {b}, {1000 * d:.1f} mm deep {at(t)}"
                 for (a, b), (d, t) in sorted(collisions.items(), key=lambda kv: -kv[1][0])]
        limits: list[str] = []
        torque: dict[str, float] = {}
        for r in seg.moving:
            arm = self.arms[r]
            Q = path[r]
            if np.any(Q < arm.lower - JOINT_TOL) or np.any(Q > arm.upper + JOINT_TOL):
                limits.append(f"{r} outside its joint limits")
            tcp0 = arm.tcp(Q[0])
            load = self._load(seg, r, rules)
            values = [float(np.max(np.abs(arm.torques(q, load)) / arm.tau_limit)) for q in Q]
            torque[r] = max(values)
            inner = values[1:] if seg.kind == "operation" else values[1:-1]
            worst = 1 + int(np.argmax(inner)) if inner else 0
            if inner and values[worst] > 1.0 + TORQUE_TOL:
                limits.append(f"{r} joint torques exceed their limits at waypoint {worst} "
                              f"(value {values[worst]:.3f})")
            if seg.kind == "operation" and seg.motion is not None:
                err = max(float(np.linalg.norm(arm.tcp(Q[i])[:3, 3]
                                               - (_motion_at(seg.motion, i / n) @ tcp0)[:3, 3]))
                          for i in range(len(Q)))
                if err > 1e-4:
                    names = list(arm.model.names)[1:]
                    stuck = [names[j] for j in range(arm.model.nq)
                             if np.any(Q[:, j] <= arm.lower[j] + 1e-3)
                             or np.any(Q[:, j] >= arm.upper[j] - 1e-3)]
                    at = f"; at their limits: {', '.join(stuck)}" if stuck else ""
                    limits.append(f"{r} cannot follow the {seg.operation['operation']} motion "
                                  f"(grasp frame {1000 * err:.1f} mm off{at})")
        hits = set()  # collisions in a contact zone or its ramp
        for _d, t in collisions.values():
            if t <= 2 * A + 1e-9:
                hits.add("start")
            if t >= n - 2 * A - 1e-9:
                hits.add("end")
        return {"ok": not texts and not limits, "collisions": texts, "limits": limits,
                "checked_samples": len(ts), "max_torque_value": torque,
                "_deepest": max((d for d, _t in collisions.values()), default=0.0),
                "_zone_hits": sorted(hits)}


class _Lender:
    """Which segments of a plan the path worker (:mod:`lgpforce.path_worker`) plans: the last
    transits not yet planned, up to ``path_worker.DEPTH`` held at once (the next one waits in
    its queue while it plans one, so it is not idle while this process is inside a segment),
    while this process plans the others from the first. When this process has none left and
    the worker has not answered within twice this process's longest segment (the worker runs
    at the lowest priority: a busy machine may starve it), this process plans the lent ones
    itself."""

    def __init__(self, planner: _PathPlanner, key: str | None,
                 done: dict[int, tuple[dict[str, Any], dict[str, np.ndarray]]]):
        self.planner, self.key, self.done = planner, key, done
        self.lent: list[_Segment] = []  # in the order sent (the worker answers in it)
        self.worker: Any = None
        self.longest = 0.0
        self.early_seconds = 0.0  # building it and lending, by :func:`start_early`

    def holds(self, seg: _Segment) -> bool:
        """Whether ``seg`` (by its index in the plan) is lent."""
        return any(seg.index == lent.index for lent in self.lent)

    def timed(self, seg: _Segment) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Plan ``seg`` here."""
        t0 = time.perf_counter()
        out = self.planner._segment(seg)
        self.longest = max(self.longest, time.perf_counter() - t0)
        return out

    def offer(self, waiting: list[_Segment], at_least: int = 2, depth: int | None = None,
              balanced: bool = False) -> None:
        """Lend the last of ``waiting`` not yet lent while the worker takes tasks, fewer than
        ``depth`` are lent (default ``path_worker.DEPTH``) and at least ``at_least`` of them
        wait (one stays for this process); ``balanced``: only while this process keeps at
        least as many as the worker then holds (it plans them in turn, so a longer queue
        there would leave this process waiting at the end)."""
        from lgpforce import path_worker

        if self.key is None:
            return
        p = self.planner
        while len(self.lent) < (path_worker.DEPTH if depth is None else depth):
            free = [s for s in waiting if not self.holds(s)]
            # a transit in which no robot moves is planned here at once: not worth a trip
            moving = [s for s in free if s.moving]
            if len(free) < at_least or not moving or \
                    (balanced and len(free) - 1 < len(self.lent) + 1):
                return
            worker = path_worker.ready_worker()
            if worker is None or (self.lent and worker is not self.worker):
                return
            if not worker.submit(self.key, p.plan, p.problem, p.options, moving[-1]):
                return
            self.worker = worker
            self.lent.append(moving[-1])

    def collect(self, wait: bool) -> None:
        """Take the answers that have come for the lent segments, oldest first (or, with
        ``wait``, the oldest one waiting the bounded time; if it does not come, plan every
        lent segment here)."""
        while self.lent and (wait or self.worker.finished()):
            lent = self.lent.pop(0)
            answer = self.worker.result(timeout=max(1.0, 2.0 * self.longest))
            if answer is None:  # failed, or too slow: plan it (and any after it) here
                for seg in [lent, *self.lent]:
                    self.done[seg.index] = self.timed(seg)
                self.lent = []
                return
            record, path, timing = answer
            self.done[lent.index] = (record, path)
            for name, seconds in timing.items():
                self.planner.timing[name] = self.planner.timing.get(name, 0.0) + seconds
            self.planner.timing["worker_segments"] += 1
            if wait:
                return

    def transits(self, queue: list[_Segment]) -> None:
        """Plan the transits ``queue`` (and the lent ones): this process from the first, the
        worker those lent to it (which leave the queue: planned here only if the worker fails
        or is too slow, in :meth:`collect`)."""
        while True:
            queue = [s for s in queue if not self.holds(s)]
            if not (queue or self.lent):
                return
            self.offer(queue, balanced=True)
            queue = [s for s in queue if not self.holds(s)]
            if self.lent and (not queue or self.worker.finished()):
                self.collect(wait=True)
                continue
            if queue:
                seg = queue.pop(0)
                self.done[seg.index] = self.timed(seg)

    def abandon(self) -> None:
        """After an error or an interrupt: the lent segments' answers are not read."""
        if self.lent and self.worker is not None:
            self.worker.abandon()
        self.lent = []


def _public(check: dict[str, Any]) -> dict[str, Any]:
    """A check without its private (``_``) entries, for the segment record."""
    return {k: v for k, v in check.items() if not k.startswith("_")}


def _blend(a: np.ndarray, b: np.ndarray, fixed: dict[int, np.ndarray], n: int,
           via: np.ndarray | None = None) -> np.ndarray:
    """``n + 1`` waypoints from ``a`` to ``b``: the ``fixed`` ones (zone IK), the others on
    the joint-space polyline through the known ones (and ``via`` halfway, if given)."""
    known = {0: a, n: b, **fixed}
    if via is not None:
        lo = max(i for i in known if i <= n // 2)
        hi = min(i for i in known if i > n // 2)
        if hi - lo >= 2:
            known[(lo + hi) // 2] = via
    keys = sorted(known)
    out = np.empty((n + 1, len(a)))
    for i0, i1 in zip(keys[:-1], keys[1:], strict=True):
        for i in range(i0, i1 + 1):
            u = (i - i0) / (i1 - i0)
            out[i] = (1 - u) * known[i0] + u * known[i1]
    return out


def _ik_path(arm: _Arm, q: np.ndarray, targets: list[np.ndarray], strict: bool = True
             ) -> list[np.ndarray] | None:
    """Damped least-squares IK (:func:`lgpforce.ik.dls`: damping 1e-8, steps unclamped,
    residual norm to 1e-10) through grasp-frame ``targets`` in turn, each from the previous
    solution, within the joint limits; None (``strict``) when a target is missed by > 0.1 mm."""
    q = np.asarray(q, float).copy()
    to_model = np.linalg.inv(arm.base)
    out = []
    for target in targets:
        q, _norm, err = dls(arm.model, arm.frame, to_model @ target, q, iterations=40,
                            tol=1e-10, damping=1e-8, step_max=0.0)
        if strict and np.linalg.norm(err[:3]) > 1e-4:
            return None
        out.append(q.copy())
    return out


def _resample(Q: np.ndarray, n: int) -> np.ndarray:
    """``n + 1`` samples of the piecewise-linear path through ``Q``."""
    m = len(Q) - 1
    t = np.linspace(0.0, m, n + 1)
    i = np.minimum(np.floor(t).astype(int), m - 1)
    u = (t - i)[:, None]
    return (1 - u) * Q[i] + u * Q[i + 1]


def prepare(problem: Problem) -> None:
    """Build what the path level of every plan of ``problem`` shares, before a plan exists:
    the problem's collision checker (its meshes), each robot's model and sphere fits and the
    path program of each robot model (the path worker does it while the search solves
    keyframes, so the first segment it plans does not pay it)."""
    checker_for(problem)
    options = PathOptions()
    for robot in problem.robots:
        _ = _solver(robot.model, robot.finger_opening, options.waypoints, options).solver
        load_arm(robot.model, robot.finger_opening)
        _link_spheres(robot.model, robot.finger_opening)
        _all_link_spheres(robot.model, robot.finger_opening)
        fit_link_spheres(robot.model, robot.finger_opening, links=[BASE_LINK])


def plan_paths(plan: dict[str, Any], problem: Problem | None = None,
               waypoints: int = PathOptions.waypoints, dense: int = PathOptions.dense,
               options: PathOptions | None = None) -> PathResult:
    """Collision-free joint trajectories between every pair of consecutive keyframes.

    ``problem`` defaults to the plan's problem file; ``waypoints`` is the number of waypoint
    intervals per segment, ``dense`` the number of coal samples per interval (``options``
    overrides both). Returns a :class:`PathResult`; ``result.trajectory`` is the certificate's
    new ``trajectory`` field (``docs/path.md``).
    """
    if options is None:
        options = PathOptions(waypoints=waypoints, dense=dense)
    if options.waypoints < 2 or options.dense < 1:
        raise ValueError(f"waypoints must be >= 2 and dense >= 1, got {options.waypoints}, "
                         f"{options.dense}")
    start = time.perf_counter()
    if plan.get("status") != "solved" or not plan.get("keyframes"):
        reason = f"plan status is {plan.get('status')!r}, not 'solved': no keyframes to connect"
        return PathResult(False, [reason], {"method": "optimised", "ok": False,
                                            "reasons": [reason], "robots": {}, "segments": []},
                          time.perf_counter() - start)
    if problem is None:
        problem = load_problem(plan["problem"]["file"])
    key = _plan_key(plan, problem, options)
    early = _EARLY.pop(key, None)
    cancel_early()  # another plan's
    if key in _PLANNED:
        if early is not None:
            early.abandon()
        _PLANNED.move_to_end(key)
        result = copy.deepcopy(_PLANNED[key])
        result.trajectory["reused"] = True
    else:
        planner = early.planner if early is not None else _PathPlanner(plan, problem, options)
        result = planner.run(key, early)
        _PLANNED[key] = copy.deepcopy(result)
        while len(_PLANNED) > PLANNED_CACHE:
            _PLANNED.popitem(last=False)
    result.seconds = time.perf_counter() - start + (early.early_seconds if early else 0.0)
    result.trajectory["seconds"] = result.seconds
    result.timing["total"] = result.seconds
    return result


def start_early(plan: dict[str, Any], problem: Problem, options: PathOptions | None = None
                ) -> None:
    """Lend the path worker the transits of a solved ``plan`` whose starts are known (up to
    its first forceful operation) while this process still verifies and certifies it:
    :func:`plan_paths` of the same plan (and problem and options) takes them up, with the
    planner built here; any other plan's :func:`plan_paths` or :func:`cancel_early` drops
    them. Without a ready worker, or for a plan planned before, nothing is done. The same
    segments, the same trajectories: only where and when they are planned changes."""
    from lgpforce import path_worker

    cancel_early()
    options = options or PathOptions()
    if plan.get("status") != "solved" or len(plan.get("keyframes") or []) < 2 \
            or path_worker.ready_worker() is None:
        return
    key = _plan_key(plan, problem, options)
    if key in _PLANNED:
        return
    start = time.perf_counter()
    lender = _Lender(_PathPlanner(plan, problem, options), key, {})
    lender.offer(lender.planner.leading_transits(), at_least=1, depth=1)
    lender.early_seconds = time.perf_counter() - start
    if lender.lent:
        _EARLY[key] = lender


def cancel_early() -> None:
    """Drop the transits :func:`start_early` lent (their answers are read and dropped)."""
    for lender in _EARLY.values():
        lender.abandon()
    _EARLY.clear()


#: The plan whose transits :func:`start_early` lent, by its :func:`_plan_key` (at most one).
_EARLY: dict[str, _Lender] = {}

#: Path results by everything the path level reads (the same plan again, e.g. from another
#: seed of a sweep whose NLP converged to the same keyframes, is not planned twice).
_PLANNED: OrderedDict[str, PathResult] = OrderedDict()
PLANNED_CACHE = 32


def _plan_key(plan: dict[str, Any], problem: Problem, options: PathOptions) -> str:
    """A digest of the plan's robots, skeleton, keyframes and forceful operations, the
    problem and the options: the whole input of :class:`_PathPlanner`."""
    text = json.dumps([plan.get("robots"), plan.get("skeleton"), plan.get("keyframes"),
                       plan.get("forceful_operations"), problem.model_dump_json(),
                       repr(options)], sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()
