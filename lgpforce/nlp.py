"""Compile one skeleton into one CasADi NLP over its keyframes, and solve it with Ipopt.

Declare, then transcribe: operator builders (``lgpforce.operators``) declare variables,
named constraint groups and the joints of forceful kinematic chains through a
:class:`Compiler`; the compiler tracks the geometric state (what rests where, who holds
what) and the keyframes, and finally hands the whole program to Ipopt. Every constraint
belongs to a named group with a report value, so a failed solve says which physics stopped
it ("bottle-table limit surface at keyframe 3: value 2.7 > 1").

Keyframe ``0`` is the initial scene; action ``k`` of the skeleton produces keyframe ``k``,
the moment it grasps, places or exerts its wrench, recorded with the state after it.
"""

from __future__ import annotations

import copy
import math
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from lgpforce import jit, linsolve
from lgpforce import mechanics as mech
from lgpforce.arguments import is_count, is_number
from lgpforce.grasps import GraspFamily, grasp_family
from lgpforce.kinematics import reach_sphere
from lgpforce.robust import Perturbation, edge_distance
from lgpforce.scene import GRASP_FRAME, HAND_FRAME, Scene, box_corners, footprint_discs, height
from lgpforce.skeleton import Action, Skeleton
from lgpforce.spatial import homogeneous, orientation_residual, rot_z
from lgpforce.tracing import traced

Pose = tuple[Any, Any]  # (R 3x3, p 3x1), CasADi SX or numpy

#: Penalty weight of the stability-margin term in the objective.
MARGIN_WEIGHT = 1e-2
#: How far the hand turns in a twist operation (rad): the keyframe NLP checks the turned
#: configuration, the path level follows the turn.
TWIST_ANGLE = math.radians(30.0)
#: Weight of the common margin-level slack in the objective (robust mode): pushes the plan
#: toward larger certified success, well above the nominal margin term.
ROBUST_WEIGHT = 1.0
#: Keyframe objects must stay this far apart (m) beyond their footprint discs.
CLEARANCE = 0.005
#: Links whose fitted spheres join the hand spheres in keyframe collision avoidance.
ARM_SPHERE_LINKS = ("panda_link7", "panda_link6", "panda_link5")
#: Sphere pairs farther apart than this at the initial guess get no constraint (m).
PAIR_CUTOFF = 0.15
#: Sphere-object and sphere-vise pairs farther apart than this at the initial guess get no
#: constraint (m): far pairs cost compile and solve time and never bind; coal catches a miss.
OBJECT_CUTOFF = 0.25
#: The first spheres of :meth:`Compiler.robot_spheres` (hand, fingers, link 7) used between
#: two robots.
ROBOT_PAIR_SPHERES = 12
#: Links whose fitted spheres make up the hand.
HAND_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
_HAND_SPHERES: dict[tuple[str, float], list[tuple[float, float, float, float]]] = {}
#: Distance from the Panda hand frame to its grasp frame (panda_hand_tcp), m.
TCP_OFFSET = 0.1034
#: Capacity scale (N) of load-dependent limit surfaces in the NLP (residual normalisation).
LOAD_SCALE = 20.0


class CompileError(ValueError):
    """A skeleton that cannot be turned into an NLP (symbolic precondition broken)."""


# --- geometric state --------------------------------------------------------------------


@dataclass
class Resting:
    support: str
    pose: Pose


@dataclass
class Held:
    robot: str
    grasp: GraspFamily
    params: Any  # SX grasp parameters
    #: grasped where it rests (picked, the hand not moved since): its support still carries
    #: its weight and shares any load with the grasp
    on: str | None = None


@dataclass
class Attached:
    parent: str
    rel: np.ndarray  # 4x4 in the parent's frame


class DeferredGuess:
    """A configuration guess from numeric IK (:func:`lgpforce.ik.solve_ik`) computed when a
    guess first needs it: an expression's value at the guess, the program's initial point.
    Its inputs are those the IK would have had when asked (the target's value at the guess,
    the start, the seed), so it is the same configuration as solving at once; a program
    that never needs it (the stability bound's, :attr:`Compiler.lean`) never solves it.
    Shared by the compilers forked from the one that asked, which have the same guesses."""

    __slots__ = ("robot", "target", "frame", "offset", "axis_only", "seed", "start", "value",
                 "at", "_joined")

    def __init__(self, robot: str, target: Pose, frame: str, offset: Any, axis_only: bool,
                 seed: int, start: np.ndarray | DeferredGuess, at: np.ndarray | None = None):
        self.robot, self.target, self.frame, self.offset = robot, target, frame, offset
        self.axis_only, self.seed, self.start = axis_only, seed, start
        #: the target's value, where it was taken when asked (a target on the configuration
        #: being guessed); else taken when solved
        self.at = at
        self.value: np.ndarray | None = None
        self._joined: Any = None  # the target as one column (built on first need)

    def depends_on(self, x: Any) -> bool:
        """Whether the target's value still to be taken depends on variable block ``x``."""
        if self.at is not None:
            return False
        if self._joined is None:
            self._joined = ca.vertcat(ca.vec(self.target[0]), self.target[1])
        return bool(ca.depends_on(self._joined, x))

    def resolve(self, c: Compiler) -> np.ndarray:
        """The configuration (solved on first use; ``c``: a compiler holding the blocks the
        target depends on, with their guesses)."""
        if self.value is None:
            from lgpforce.ik import solve_ik

            T = self.at if self.at is not None else c.target_value(self.target)
            start = self.start if isinstance(self.start, np.ndarray) else self.start.resolve(c)
            info = c.scene.robots[self.robot]
            self.value, _err = solve_ik(info.kin.model, info.base, self.frame, T, start,
                                        self.offset, axis_only=self.axis_only, seed=self.seed)
        return self.value


@dataclass
class RobotState:
    q: Any  # SX or numpy
    q_guess: np.ndarray | DeferredGuess
    holding: str | None = None
    pressing: list[tuple[str, str, Any]] = field(default_factory=list)  # (object, contact, force)
    press_points: dict[tuple[str, str], Any] = field(default_factory=dict)
    #: (configuration, pose): the grasp frame at that configuration equals this pose of the
    #: grasped object's frame (set where the hand reaches a grasp; the stability bound can
    #: then judge the grasp without the arm's kinematics)
    grasp_pose: tuple[Any, Pose] | None = None


@dataclass
class Group:
    """A named constraint group (one physical condition at one keyframe)."""

    label: str
    keyframe: int
    action: str
    expr: Any
    lb: np.ndarray
    ub: np.ndarray
    #: scalar report expression, or None for the default: the rows' worst excess over their
    #: bounds, computed numerically from the rows (:class:`Report`)
    value: Any
    limit: float  # the condition holds iff value <= limit (+ tolerance)
    kind: str  # "geometry", "kinematics", "stability", "limits"


@dataclass(frozen=True)
class LiftedCentre:
    """A sphere centre of ``robot`` that is a variable ``var`` (3), tied by an equality row
    to sphere ``sphere`` of :meth:`Compiler.robot_spheres` at configuration ``q``."""

    robot: str
    q: Any
    sphere: int
    var: Any


@dataclass
class Load:
    """A world wrench (about the origin) as a signed sum of named terms.

    Terms are ``(label, sign, wrench, meta)``; ``meta`` says how an independent checker
    recomputes the wrench (``{"kind": "gravity", "object": ...}``, ``{"kind": "exerted",
    "operation": i}``, ``{"kind": "press", ...}``).
    """

    terms: list[tuple[str, float, Any, dict]] = field(default_factory=list)

    def expr(self) -> Any:
        total = ca.SX.zeros(6)
        for _label, sign, w, _meta in self.terms:
            total = total + sign * w
        return total

    def __add__(self, other: Load) -> Load:
        return Load(self.terms + other.terms)

    def __neg__(self) -> Load:
        return Load([(lbl, -sign, w, meta) for lbl, sign, w, meta in self.terms])

    def __sub__(self, other: Load) -> Load:
        return self + (-other)


@dataclass
class ChainJoint:
    """One joint of a forceful kinematic chain, as symbolic expressions (filled after solve)."""

    name: str
    kind: str  # mechanics.JointKind value
    frame: Pose
    transmitted: Load  # world wrench (about the world origin) through the joint to the body
    params: dict[str, Any]
    value: Any
    wrench_local: Any
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class ForcefulOperation:
    """A wrench exerted at a keyframe and every chain joint it loads."""

    keyframe: int
    action: str
    name: str
    task_wrench: list[float]
    task_frame: Pose
    exerted: Any  # world wrench about the origin, exerted on the acted object (SX)
    exerted_local: Any  # the same in the task frame
    decision: dict[str, Any]
    joints: list[ChainJoint] = field(default_factory=list)
    #: the task frame :meth:`Compiler.operation` gave it (on the acted-on object); an operator
    #: that sets another (the cut, across the blade's heading) makes its support conditions
    #: depend on how it acts (:attr:`Compiler.support_groups` then leaves them out)
    given_frame: Pose | None = None


@dataclass
class Keyframe:
    index: int
    action: str
    q: dict[str, Any]
    poses: dict[str, Pose]
    attachments: dict[str, dict[str, Any]]
    vise_closed: dict[str, str | None]


@dataclass
class SolveOptions:
    """Numerical options of one skeleton solve."""

    seeds: int = 2
    seed: int = 0
    max_iter: int = 150
    tol: float = 1e-6
    verbose: bool = False
    margin_weight: float = MARGIN_WEIGHT
    hessian: str = "exact"  # or "limited-memory": cheaper to build, more iterations

    def __post_init__(self) -> None:
        for name, least in (("seeds", 1), ("seed", 0), ("max_iter", 1)):
            if not is_count(getattr(self, name), least):
                raise ValueError(f"SolveOptions.{name}: expected an integer >= {least}, got "
                                 f"{getattr(self, name)!r}")
        if not (is_number(self.tol) and self.tol > 0):
            raise ValueError(f"SolveOptions.tol: expected a number > 0, got {self.tol!r}")
        if self.hessian not in ("exact", "limited-memory"):
            raise ValueError(f"SolveOptions.hessian: expected 'exact' or 'limited-memory', got "
                             f"{self.hessian!r}")


class Compiler:
    """Builds the NLP of one skeleton; operator builders call its methods."""

    def __init__(self, scene: Scene, skeleton: Skeleton, robust: bool = False,
                 lean: bool = False):
        self.scene = scene
        #: lean: only what the stability and reach bounds read (:mod:`lgpforce.relax`): no
        #: rows keeping the hand and arm clear of obstacles and no reach rows (each depends on
        #: the arm's joints), and no configuration guesses nothing else needs (those of the
        #: program's initial point are then the robots' home)
        self.lean = bool(lean)
        #: robust mode: tightened stability constraints at the margin level ``kappa``, a
        #: parameter of the program (set per solve) so one build serves every level
        self.robust = bool(robust)
        self.kappa: Any = ca.SX.sym("kappa") if self.robust else 0.0
        self.uncertainty = Perturbation.of(scene.problem)
        self._robust_t: Any = None
        self.problem = scene.problem
        self.skeleton = skeleton
        self._x: list[Any] = []
        self._lbx: list[np.ndarray] = []
        self._ubx: list[np.ndarray] = []
        self._x0: list[np.ndarray | DeferredGuess] = []
        self._xnames: list[str] = []
        self._xkeys: list[str] = []  # the blocks' symbol names ("k<keyframe>_<name>")
        self._xk: list[int] = []
        self.groups: list[Group] = []
        #: the objective's terms (summed in order) and the stability-margin terms (weighted)
        self.cost_terms: list[Any] = []
        self.margin_terms: list[Any] = []
        self.operations: list[ForcefulOperation] = []
        self.keyframes: list[Keyframe] = []
        self.k = 0
        self.action: Action | None = None
        self.state: dict[str, Resting | Held | Attached] = {}
        self.robots: dict[str, RobotState] = {}
        self.vise_closed: dict[str, str | None] = {v.name: None for v in self.problem.vises}
        self.twisted: set[str] = set()
        self.removed: set[str] = set()
        self.loaded_robots: set[str] = set()
        self.carry_joints: list[tuple[int, ChainJoint]] = []
        self._fk_cache: dict[tuple[str, int, str], tuple[Pose, Any]] = {}
        self._sphere_cache: dict[tuple[str, int], list[tuple[Any, float]]] = {}
        #: sphere centres lifted to variables (:meth:`_lifted_centres`), per (robot,
        #: configuration, sphere)
        self.lifted: dict[tuple[str, int, int], LiftedCentre] = {}
        #: every variable block joined, with the block count it was joined at
        self._x_joined: tuple[int, Any] = (0, ca.SX(0, 1))
        #: grasps no configuration reaches (:meth:`_reach_bound`): the reach bound
        self.unreachable: list[Violation] = []
        #: held objects whose pose at a configuration is pinned to an expression free of the
        #: arm's joints (:meth:`pin`): name -> (configuration, pose)
        self.pinned: dict[str, tuple[Any, Pose]] = {}
        self._home_grasp: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        #: a patch joint was compiled (its plan's numeric checks need NNLS)
        self.patched = False
        #: per keyframe, the groups of the support that keeps an operation's acted-on object
        #: still (:meth:`fixture`: its limit surface or corner patch on what it rests on, or
        #: its vise grasp), as indices into :attr:`groups`
        self.support_groups: dict[int, tuple[int, ...]] = {}
        #: per keyframe, the groups of its acting robot's own conditions (its grasp on what
        #: it acts with, its joint torques and wrist: :meth:`acting_robot`), which depend on
        #: the action's wrench and its robot, not on what holds the acted-on object still
        self.actor_groups: dict[int, tuple[int, ...]] = {}
        self._init_state()

    def fork(self, skeleton: Skeleton) -> Compiler:
        """An independent copy of this state, to be extended with more actions of
        ``skeleton``: containers and state records copied, the symbolic expressions (which
        CasADi never changes) shared."""
        new = copy.copy(self)
        for name, value in vars(self).items():
            if isinstance(value, list | dict | set):
                setattr(new, name, copy.copy(value))
        new.state = {name: copy.copy(st) for name, st in self.state.items()}
        new.robots = {name: replace(rs, pressing=list(rs.pressing),
                                    press_points=dict(rs.press_points))
                      for name, rs in self.robots.items()}
        new.skeleton = skeleton
        return new

    # --- variables and constraints ------------------------------------------------------

    def var(self, name: str, n: int, lb: Any, ub: Any, init: Any,
            keyframe: int | None = None) -> Any:
        """A decision-variable block of size ``n`` with bounds and an initial guess; it
        belongs to the current keyframe (free in that stage of the warm start) unless
        ``keyframe`` says otherwise (0: fixed at its guess until the whole program runs)."""
        x = ca.SX.sym(f"k{self.k}_{name}", n)
        self._x.append(x)
        self._lbx.append(np.broadcast_to(np.asarray(lb, float), (n,)).copy())
        self._ubx.append(np.broadcast_to(np.asarray(ub, float), (n,)).copy())
        self._x0.append(init if isinstance(init, DeferredGuess)
                        else np.broadcast_to(np.asarray(init, float), (n,)).copy())
        self._xnames.append(name)
        self._xkeys.append(f"k{self.k}_{name}")
        self._xk.append(self.k if keyframe is None else keyframe)
        return x

    def add(self, label: str, expr: Any, lb: Any, ub: Any, kind: str,
            value: Any = None, limit: float = 0.0) -> None:
        """Constraint ``lb <= expr <= ub``; ``value <= limit`` is what a report shows (by
        default the rows' worst excess over their bounds, and ``limit`` 0)."""
        expr = ca.SX(expr)  # a copy: the group's rows stay what they were added as
        if expr.size2() != 1:  # (a column is its own vec)
            expr = ca.vec(expr)
        n = expr.size1()
        lb = np.broadcast_to(np.asarray(lb, float).reshape(-1), (n,)).copy()
        ub = np.broadcast_to(np.asarray(ub, float).reshape(-1), (n,)).copy()
        if value is None:
            limit = 0.0
        self.groups.append(Group(label, self.k, str(self.action) if self.action else "initial",
                                 expr, lb, ub, value, limit, kind))

    def guess(self, expr: Any) -> np.ndarray:
        """Value of ``expr`` at the current initial guess (for choosing good guesses)."""
        if isinstance(expr, np.ndarray):
            return expr
        if self._x_joined[0] != len(self._x):  # blocks are only ever appended
            self._x_joined = (len(self._x), ca.vertcat(*self._x))
        x = self._x_joined[1]
        if not isinstance(expr, ca.SX):
            expr = ca.SX(expr)
        f = ca.Function("guess", [x], [expr], {"allow_free": True})
        return np.array(f(self._initial(expr)))

    def _initial(self, needed: Any = None) -> np.ndarray:
        """The initial guess of every variable: deferred configuration guesses solved where
        ``needed`` (an expression) depends on them, else all of them, except in a lean
        compiler (those not solved: the robot's home)."""
        pending = [i for i, v in enumerate(self._x0)
                   if isinstance(v, DeferredGuess) and v.value is None]
        if needed is None and self.lean:
            pending = []
        if pending and needed is not None:
            blocks = [self._x[i] for i in pending]
            if not ca.depends_on(needed, ca.vertcat(*blocks)):
                pending = []
            else:
                pending = [i for i, b in zip(pending, blocks, strict=True)
                           if ca.depends_on(needed, b)]
        for i in pending:
            self._x0[i].resolve(self)
        out = []
        for v in self._x0:
            if isinstance(v, DeferredGuess):
                v = v.value if v.value is not None else self.scene.robots[v.robot].home
            out.append(np.asarray(v, float))
        return np.concatenate(out) if out else np.zeros(0)

    def set_guess(self, x: Any, value: Any) -> None:
        """Replace the initial guess of variable block ``x``."""
        self._put_guess(x, np.broadcast_to(np.asarray(value, float), x.shape[0]).copy())

    def _put_guess(self, x: Any, value: np.ndarray | DeferredGuess) -> None:
        """Replace the guess of block ``x``, solving first the deferred configuration guesses
        whose target depends on it (with its guess as it was)."""
        for d in self._x0:
            if isinstance(d, DeferredGuess) and d.value is None and d.depends_on(x):
                d.resolve(self)
        for i, block in enumerate(self._x):
            if block is x:
                self._x0[i] = value
                return
        raise KeyError("unknown variable block")

    def target_value(self, target: Pose) -> np.ndarray:
        """A pose's value at the guess, as a 4x4 transform."""
        return homogeneous(np.array(self.guess(target[0])), np.array(self.guess(target[1])))

    def guess_of(self, q: Any) -> np.ndarray | DeferredGuess:
        """The initial guess of the variable block ``q`` (a numeric ``q``: itself)."""
        if isinstance(q, np.ndarray):
            return q.copy()
        return next(v for b, v in zip(self._x, self._x0, strict=True) if b is q)

    def hand_turn(self, robot: str, R_targets: np.ndarray, at: np.ndarray) -> np.ndarray:
        """How unnatural hand orientations are for ``robot`` (``R_targets``: n x 3 x 3 grasp
        frames, reaching the points ``at``, n x 3): the angle from its home hand orientation
        turned to face the point, plus a penalty for approaching towards the robot instead of
        away from it; one value per orientation."""
        info = self.scene.robots[robot]
        base = info.base[:3, 3]
        R_targets = np.asarray(R_targets, float).reshape(-1, 3, 3)
        at = np.asarray(at, float).reshape(-1, 3)
        az = np.arctan2(at[:, 1] - base[1], at[:, 0] - base[0])
        if robot not in self._home_grasp:
            R, p = info.kin.frame_pose(ca.DM(info.home), GRASP_FRAME)
            self._home_grasp[robot] = (np.array(R), np.array(p).reshape(3))
        R_home, p_home = self._home_grasp[robot]
        az_home = float(np.arctan2(*(p_home[:2] - base[:2])[::-1]))
        c, s = np.cos(az - az_home), np.sin(az - az_home)
        turn = np.zeros((len(az), 3, 3))
        turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1] = c, -s, s, c
        turn[:, 2, 2] = 1.0
        R_ref = turn @ R_home
        # the angle of R_ref^T R_target: its trace is the sum of the elementwise product
        cos_angle = (np.einsum("nij,nij->n", R_ref, R_targets) - 1.0) / 2.0
        angle = np.arccos(np.clip(cos_angle, -1.0, 1.0))
        away = R_targets[:, 0, 2] * np.cos(az) + R_targets[:, 1, 2] * np.sin(az)
        return angle + 0.5 * (1.0 - away)

    def equal(self, label: str, expr: Any, kind: str = "kinematics") -> None:
        """Equality constraint ``expr == 0``."""
        self.add(label, expr, 0.0, 0.0, kind)

    def minimize(self, expr: Any) -> None:
        self.cost_terms.append(expr)

    # --- state --------------------------------------------------------------------------

    def _init_state(self) -> None:
        for obj in self.problem.objects:
            if obj.attached is not None:
                self.state[obj.name] = Attached(obj.attached.to, obj.attached.pose.matrix())
            else:
                T = self.scene.initial_poses[obj.name]
                self.state[obj.name] = Resting(obj.on or "", (T[:3, :3], T[:3, 3]))
        for v in self.problem.vises:
            if v.closed:
                inside = [o for o, s in self.state.items()
                          if isinstance(s, Resting) and s.support == v.name]
                self.vise_closed[v.name] = inside[0] if inside else None
        for name, info in self.scene.robots.items():
            self.robots[name] = RobotState(q=info.home.copy(), q_guess=info.home.copy())
        self._record_keyframe("initial")

    def pose(self, name: str) -> Pose:
        """Current world pose of an object (follows holding and attachments)."""
        st = self.state[name]
        if isinstance(st, Resting):
            return st.pose
        if isinstance(st, Attached):
            Rp, pp = self.pose(st.parent)
            return Rp @ st.rel[:3, :3], Rp @ st.rel[:3, 3] + pp
        pinned = self.pinned.get(name)
        if pinned is not None and pinned[0] is self.robots[st.robot].q:
            return pinned[1]
        R_t, p_t = self.tcp(st.robot)
        R_g, p_g = st.grasp.pose(st.params)
        R_o = R_t @ R_g.T
        return R_o, p_t - R_o @ p_g

    def tcp(self, robot: str) -> Pose:
        """World pose of a robot's grasp frame at its current configuration."""
        return self.fk(robot, GRASP_FRAME)

    def fk(self, robot: str, frame: str) -> Pose:
        """World pose of a robot frame at its current configuration (shared expressions:
        SX graphs do not merge repeated subexpressions, so each is built once)."""
        q = self.robots[robot].q
        key = (robot, id(q), frame)
        if key not in self._fk_cache:
            self._fk_cache[key] = (self.scene.robots[robot].kin.frame_pose(self._q_sx(robot),
                                                                           frame), q)
        return self._fk_cache[key][0]

    def _q_sx(self, robot: str) -> Any:
        q = self.robots[robot].q
        return ca.DM(q) if isinstance(q, np.ndarray) else q

    def frame_of(self, robot: str, frame: str, offset: Any) -> Pose:
        """World pose of a point ``offset`` in a robot frame (orientation of that frame)."""
        R, p = self.fk(robot, frame)
        return R, p + R @ ca.DM(offset)

    def supported_by(self, name: str) -> list[str]:
        """Objects resting (transitively) on ``name``."""
        out = []
        for o, st in self.state.items():
            if isinstance(st, Resting) and st.support == name:
                out += [o, *self.supported_by(o)]
        return out

    def assembly(self, name: str) -> list[str]:
        """``name`` with everything attached to it."""
        return [name, *self.scene.attached_children(name)]

    # --- actions and keyframes ----------------------------------------------------------

    def begin(self, action: Action) -> None:
        self.k += 1
        self.action = action
        self.loaded_robots = set()

    def move(self, robot: str, guess: np.ndarray | None = None) -> Any:
        """Give ``robot`` a new configuration variable at this keyframe."""
        info = self.scene.robots[robot]
        rs = self.robots[robot]
        margin = 1e-3
        init = rs.q_guess if guess is None else guess
        q = self.var(f"q_{robot}", info.kin.nq, info.kin.lower + margin,
                     info.kin.upper - margin, init)
        prev = rs.q if not isinstance(rs.q, np.ndarray) else ca.DM(rs.q)
        self.minimize(ca.sumsqr(q - prev))
        rs.q = q
        held = self.state.get(rs.holding) if rs.holding else None
        if isinstance(held, Held) and held.on is not None:
            held.on = None  # the hand moves: the object leaves its support
        return q

    def end(self) -> None:
        assert self.action is not None
        for robot, rs in self.robots.items():
            held = self.state.get(rs.holding) if rs.holding else None
            if (isinstance(held, Held) and held.on is None
                    and robot not in self.loaded_robots):
                self.carry_chain(robot, rs.holding)
        self._record_keyframe(str(self.action))

    def _record_keyframe(self, label: str) -> None:
        attachments: dict[str, dict[str, Any]] = {}
        for name, st in self.state.items():
            if isinstance(st, Resting):
                attachments[name] = {"kind": "resting", "on": st.support}
            elif isinstance(st, Held):
                attachments[name] = {"kind": "held", "robot": st.robot, "frame": GRASP_FRAME,
                                     "grasp": st.grasp.family, "params": st.params,
                                     "on": st.on}
            else:
                attachments[name] = {"kind": "attached", "to": st.parent, "rel": st.rel}
            for v, held in self.vise_closed.items():
                if held == name:
                    attachments[name] = {"kind": "vise", "vise": v, "on": v}
        self.keyframes.append(Keyframe(
            index=self.k, action=label,
            q={r: rs.q for r, rs in self.robots.items()},
            poses={o: self.pose(o) for o in self.state},
            attachments=attachments, vise_closed=dict(self.vise_closed)))

    # --- geometry helpers ---------------------------------------------------------------

    def ik_guess(self, robot: str, target: Pose, frame: str = GRASP_FRAME,
                 offset: Any = None, axis_only: bool = False) -> None:
        """Start this keyframe's configuration from numeric IK towards ``target`` (evaluated
        at the current guess), so Ipopt begins kinematically consistent. Not once a grasp
        is known to be out of reach: that skeleton's NLP never runs."""
        if self.unreachable:
            return
        rs = self.robots[robot]
        target = (ca.SX(target[0]), ca.SX(target[1]))
        q = DeferredGuess(robot, target, frame, offset, axis_only, self.k, rs.q_guess)
        if isinstance(rs.q, ca.SX) and q.depends_on(rs.q):
            # a target on the configuration being guessed is taken at its guess now, as
            # solving at once would (its guess is about to be this one)
            q.at = self.target_value(target)
        if not isinstance(rs.q, np.ndarray):
            self._put_guess(rs.q, q)
        rs.q_guess = q

    def reach(self, robot: str, target: Pose, label: str) -> None:
        """The robot's grasp frame must coincide with ``target`` (position + orientation);
        in a lean compiler only the configuration's guess (the rows depend on the joints)."""
        self.ik_guess(robot, target)
        if self.lean:
            return
        R, p = self.tcp(robot)
        R_t, p_t = target
        self.equal(f"{label} position", p - p_t)
        self.equal(f"{label} orientation", orientation_residual(R, R_t))

    def pin(self, obj: str, pose: Pose, label: str) -> None:
        """The held ``obj`` is at ``pose`` (an expression free of the arm's joints) in its
        robot's current configuration. Adds the equality, and from here on, while the robot
        stays in this configuration, ``pose`` stands for the object's pose and, through the
        grasp, for the robot's grasp frame: the same values at a feasible point, but the
        stability conditions of the tool's chain no longer depend on the arm, so the
        stability bound (:mod:`lgpforce.relax`) can judge them."""
        st = self.state[obj]
        if not isinstance(st, Held):
            raise CompileError(f"action {self.k} ({self.action}): {obj} is not held")
        R_o, p_o = self.pose(obj)
        R, p = pose
        self.equal(f"{label} orientation", orientation_residual(R_o, R))
        self.equal(f"{label} position", p_o - p)
        rs = self.robots[st.robot]
        R_g, p_g = st.grasp.pose(st.params)
        self.pinned[obj] = (rs.q, pose)
        rs.grasp_pose = (rs.q, (R @ R_g, R @ p_g + p))

    def turn(self, op: ForcefulOperation, robot: str, load: Load, ignore: set[str],
             label: str, tool: str | None = None) -> None:
        """A twist must be performable, not only started: a second configuration of
        ``robot`` at this keyframe with its grasp frame turned by ``TWIST_ANGLE`` about the
        task axis (in the sense of the twist), within joint limits, with the same load
        within the torque limits and the hand clear of obstacles; a held ``tool`` sweeps
        clear of the other objects (halfway and at the end). The path level follows the
        same motion (docs/path.md)."""
        rs = self.robots[robot]
        info = self.scene.robots[robot]
        q0 = rs.q
        R_t, p_t = self.tcp(robot)
        F_R, F_p = op.task_frame
        sense = 1.0 if op.task_wrench[5] >= 0 else -1.0
        axis = F_R[:, 2]
        K = ca.skew(axis)

        def about_axis(angle: float) -> Any:
            return ca.SX.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)

        Rz = about_axis(sense * TWIST_ANGLE)
        target = (Rz @ R_t, Rz @ (p_t - F_p) + F_p)
        q_end = self.var(f"q_{robot}_turned", info.kin.nq, info.kin.lower + 1e-3,
                         info.kin.upper - 1e-3, self.guess_of(rs.q))
        self.minimize(ca.sumsqr(q_end - self._q_sx(robot)))
        rs.q = q_end
        try:
            self.reach(robot, target, f"{label} turned {math.degrees(TWIST_ANGLE):.0f} deg")
            self.robot_joints(None, robot, load, f"{label} turned:")
            # no pair dropped: the turned configuration's guess is only an IK estimate
            self.hand_clear_of(robot, ignore, f"{label} turned", cutoff=np.inf)
        finally:
            rs.q = q0
        if tool is not None:
            R_o, p_o = self.pose(tool)
            root = self.scene.root(op_object(op, self))
            for frac in (0.5, 1.0):
                Rf = about_axis(sense * TWIST_ANGLE * frac)
                self.apart(tool, (Rf @ R_o, Rf @ (p_o - F_p) + F_p),
                           set(self.assembly(root)) | {root, tool},
                           f"{tool} sweeping {frac:.0%} of the twist")

    def new_grasp(self, robot: str, obj: str, family: str) -> tuple[GraspFamily, Any]:
        """Grasp parameters on ``obj`` and the constraint that the hand is there now."""
        info = self.scene.robots[robot]
        try:
            fam = grasp_family(self.scene.object(obj), family, info.max_opening)
        except ValueError as exc:
            raise CompileError(f"action {self.k} ({self.action}): {exc}") from None
        R_o, p_o = self.pose(obj)
        init = self._grasp_guess(robot, obj, fam, self.guess(R_o), self.guess(p_o).reshape(3))
        params = self.var(f"grasp_{obj}", len(fam.names), fam.lower, fam.upper, init)
        R_g, p_g = fam.pose(params)
        target = (R_o @ R_g, R_o @ p_g + p_o)
        label = f"{robot} hand at {family} grasp on {obj}"
        self._reach_bound(robot, fam, p_o, label)
        self.reach(robot, target, label)
        self.robots[robot].grasp_pose = (self.robots[robot].q, target)
        return fam, params

    def _reach_bound(self, robot: str, fam: GraspFamily, p_obj: Any, label: str) -> None:
        """Record the grasp as unreachable when every grasp of the family on the object (at
        its numeric position ``p_obj``) lies outside the sphere the robot's grasp frame
        never leaves (:func:`lgpforce.kinematics.reach_sphere`): farther from its centre
        than the radius by more than the object's largest grasp offset."""
        if not isinstance(p_obj, np.ndarray):
            return  # an object placed or carried earlier: its position is a variable
        info = self.scene.robots[robot]
        sphere = reach_sphere(info.kin.model, GRASP_FRAME)
        if sphere is None:
            return
        centre = info.base[:3, :3] @ sphere[0] + info.base[:3, 3]
        nearest = float(np.linalg.norm(p_obj.reshape(3) - centre)) - fam.max_offset()
        if nearest > sphere[1] + 1e-9:
            self.unreachable.append(Violation(
                f"{label} (reach bound: out of reach whatever the joints do)", self.k,
                str(self.action), nearest, sphere[1], "kinematics"))

    def _grasp_guess(self, robot: str, obj: str, fam: GraspFamily, R_obj: np.ndarray,
                     p_obj: np.ndarray) -> np.ndarray:
        """Initial grasp parameters: among a grid, the one whose hand (at the grasp) clears
        the other objects and vises best, then the most natural hand orientation."""
        axes = []
        for name, lo, hi in zip(fam.names, fam.lower, fam.upper, strict=True):
            if name == "yaw":
                axes.append(np.linspace(-np.pi, np.pi, 16, endpoint=False))
            else:
                axes.append(np.linspace(lo, hi, 5) if hi > lo else np.array([lo]))
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
        ignore = set(self.assembly(self.scene.root(obj))) | set(self.assembly(obj))
        obstacles = self._obstacles_numeric(ignore)
        R_gs, p_gs = fam.poses(grid)
        R_ts = R_obj @ R_gs
        p_ts = (R_obj @ p_gs[:, :, None])[:, :, 0] + p_obj
        gaps = self._hand_gaps_numeric(robot, R_ts, p_ts, obstacles)
        scores = 5.0 * np.minimum(gaps, 0.02) - self.hand_turn(robot, R_ts, p_ts)
        scores = np.where(np.isnan(scores), -np.inf, scores)
        if not np.isfinite(scores).any():
            return fam.initial()
        return np.asarray(grid[int(np.argmax(scores))], float)  # the first best

    def _guess_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """An object's pose (R, p) at the initial guess."""
        return self._pose_guess(self.pose(name))

    def _pose_guess(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """A pose (R, p) at the initial guess."""
        R, p = pose
        if isinstance(R, np.ndarray):
            return R, np.asarray(p, float).reshape(3)
        return np.array(self.guess(R)), np.array(self.guess(p)).reshape(3)

    def _obstacles_numeric(self, ignore: set[str]) -> tuple[float, list[tuple]]:
        """The table top's height and the solids (pose, height, half sizes or radius) of the
        vises and every object not in ``ignore``, at their guessed poses."""
        table_top = min(s.centre[2] for s in self.problem.surfaces)
        solids = []
        for o in self.state:
            if o in ignore:
                continue
            R_o, p_o = self._guess_pose(o)
            info = self.scene.object(o)
            half = None if info.shape.type == "cylinder" else (info.shape.size[0] / 2,
                                                              info.shape.size[1] / 2)
            solids.append((R_o, p_o.reshape(3), height(info), half,
                           info.shape.radius if half is None else 0.0))
        for _part, T, size in self.vise_segments(ignore):
            solids.append((T[:3, :3], T[:3, 3] - T[:3, :3] @ [0, 0, size[2] / 2], size[2],
                           (size[0] / 2, size[1] / 2), 0.0))
        return table_top, solids

    def _hand_gaps_numeric(self, robot: str, R_ts: np.ndarray, p_ts: np.ndarray,
                           obstacles: tuple[float, list[tuple]]) -> np.ndarray:
        """Smallest clearance of the hand spheres to the ``obstacles`` of
        :meth:`_obstacles_numeric`, for each grasp-frame pose (``R_ts[i]``, ``p_ts[i]``)."""
        table_top, solids = obstacles
        spheres = np.array(self.hand_spheres(robot))
        hand = (spheres[:, :3] - [0.0, 0.0, TCP_OFFSET]).T
        centres = np.transpose(R_ts @ hand, (0, 2, 1)) + p_ts[:, None, :]  # poses x spheres x 3
        radii = spheres[:, 3]
        worst = np.min(centres[:, :, 2] - table_top - radii, axis=1)
        poses, n = centres.shape[:2]
        for R_o, p_o, h, half, rad in solids:
            local = ((centres - p_o) @ R_o).reshape(poses * n, 3)
            radial = None if half is not None else np.hypot(local[:, 0], local[:, 1]) - rad
            gap = _solid_gap(local.T, np.tile(radii, poses), h, half, radial)
            worst = np.minimum(worst, np.min(gap.reshape(poses, n), axis=1))
        return worst

    def robot_spheres(self, robot: str) -> tuple[Any, np.ndarray]:
        """World spheres covering the distal arm and the hand at the robot's current
        configuration: their centres (3 x n expression, one column each) and radii; the hand
        spheres first, then spheres fitted to the collision meshes of links 5-7
        (:mod:`lgpforce.spheres`)."""
        from lgpforce.spheres import fit_link_spheres

        key = (robot, id(self.robots[robot].q))
        if key in self._sphere_cache:
            return self._sphere_cache[key]
        R, p = self.fk(robot, HAND_FRAME)
        hand = np.array(self.hand_spheres(robot))
        centres, radii = [_spheres_at(R, p, hand[:, :3])], [hand[:, 3]]
        for link in fit_link_spheres(links=ARM_SPHERE_LINKS):
            R_l, p_l = self.fk(robot, link.frame)
            big = np.asarray(link.radii) > 0.015
            if big.any():
                centres.append(_spheres_at(R_l, p_l, np.asarray(link.centres)[big]))
                radii.append(np.asarray(link.radii, float)[big])
        out = (ca.horzcat(*centres), np.concatenate(radii))
        self._sphere_cache[key] = out
        return out

    def hand_spheres(self, robot: str) -> list[tuple[float, float, float, float]]:
        """Spheres (x, y, z, r) in the hand frame covering the hand and the locked fingers,
        fitted to their collision meshes (:mod:`lgpforce.spheres`)."""
        info = self.scene.robots[robot]
        key = (robot, info.finger_opening)
        if key not in _HAND_SPHERES:
            import pinocchio as pin

            from lgpforce.spheres import fit_link_spheres

            model = info.kin.model
            data = model.createData()
            pin.framesForwardKinematics(model, data, info.home)
            hand = data.oMf[model.getFrameId(HAND_FRAME)]
            out = []
            for link in fit_link_spheres(finger_opening=info.finger_opening, links=HAND_LINKS):
                rel = hand.actInv(data.oMf[model.getFrameId(link.frame)])
                for centre, radius in zip(link.centres, link.radii, strict=True):
                    x, y, z = rel.act(np.asarray(centre, float))
                    out.append((float(x), float(y), float(z), float(radius)))
            _HAND_SPHERES[key] = out
        return _HAND_SPHERES[key]

    def hand_clear_of(self, robot: str, ignore: set[str], label: str,
                      cutoff: float = OBJECT_CUTOFF) -> None:
        """The hand and distal arm (spheres) stay off every object not in ``ignore``, the
        vises, the table and the other robots. Pairs farther apart than ``PAIR_CUTOFF``
        (robots) or ``OBJECT_CUTOFF`` (objects, vise jaws) at the initial guess are left out;
        the coal check of every plan catches a miss. One vectorised group per obstacle.
        None in a lean compiler: every row depends on the arm's joints."""
        if self.lean:
            return
        table_top = min(s.centre[2] for s in self.problem.surfaces)
        vise_parts = self.vise_segments(ignore)
        C, radii = self.robot_spheres(robot)  # 3 x n sphere centres, n radii
        centres = np.array(self.guess(C)).T  # (n, 3) at the guess
        for other in self.robots:
            if other == robot:
                continue
            theirs, their_radii = self.robot_spheres(other)
            # robot against robot: the hands and wrists only (where arms meet in these tasks)
            k = ROBOT_PAIR_SPHERES
            C2, r2 = theirs[:, :k], their_radii[:k]
            guess2 = np.array(self.guess(C2)).T
            dist = np.linalg.norm(centres[:k, None, :] - guess2[None, :, :], axis=2)
            ii, jj = np.nonzero(dist <= radii[:k, None] + r2[None, :] + PAIR_CUTOFF)
            if ii.size:
                # the pair rows on lifted centres: quadratic in them, so each arm's
                # kinematics is differentiated once per sphere instead of once per pair
                # (the spheres used, as np.unique gives them, without its first call's
                # import of numpy.ma: 10-24 ms of a fresh process)
                Ci = self._lifted_centres(robot, C, np.flatnonzero(np.bincount(ii)), centres)
                Cj = self._lifted_centres(other, C2, np.flatnonzero(np.bincount(jj)), guess2)
                D = Ci[:, ii.tolist()] - Cj[:, jj.tolist()]
                self.add(f"{label}: clear of {other}",
                         ca.sum1(D ** 2).T - (radii[ii] + r2[jj]) ** 2, 0.0, np.inf, "geometry")
        self.add(f"{label}: hand above the table", C[2, :].T - table_top, radii, np.inf,
                 "geometry")
        for obj in self.state:
            if obj in ignore or obj in self.removed:
                continue
            near = np.flatnonzero(self._numeric_object_gap(obj, centres, radii) <= cutoff)
            if near.size:
                self._spheres_off_object(C[:, near.tolist()], radii[near], obj,
                                         f"{label}: hand clear of {obj}")
        for part, T, size in vise_parts:
            half = (size[0] / 2, size[1] / 2)
            shift = np.array([0.0, 0.0, size[2] / 2])
            local_guess = ((centres - T[:3, 3]) @ T[:3, :3] + shift).T
            near = np.flatnonzero(_solid_gap(local_guess, radii, size[2], half, None)
                                  <= cutoff)
            if not near.size:
                continue
            Ck = C[:, near.tolist()]
            local = (ca.DM(T[:3, :3]).T @ (Ck - ca.repmat(ca.DM(T[:3, 3]), 1, near.size))
                     + ca.repmat(ca.DM(shift), 1, near.size))
            gap = _solid_gap(local, radii[near], size[2], half, None)
            self.add(f"{label}: hand clear of {part}", gap.T, 0.0, np.inf, "geometry")

    def _lifted_centres(self, robot: str, C: Any, used: np.ndarray, start: np.ndarray
                        ) -> Any:
        """``C`` (3 x n sphere centres of ``robot`` at its current configuration; ``start``
        (n, 3) their values at the initial guess) with the columns ``used`` replaced by
        variables tied to them by equality rows (one block per sphere and configuration,
        shared by every pair row there); constant centres stay."""
        q = self.robots[robot].q
        if not isinstance(q, ca.SX):
            return C
        at = self._xnames[next(i for i, b in enumerate(self._x) if b is q)]  # "q_right_turned"
        cols = [C[:, j] for j in range(C.shape[1])]
        for j in used.tolist():
            key = (robot, id(q), j)
            if key not in self.lifted:
                v = self.var(f"centre{j}_{at}", 3, -np.inf, np.inf, start[j])
                self.equal(f"{robot} sphere {j} centre at {at}", v - cols[j])
                self.lifted[key] = LiftedCentre(robot, q, j, v)
            cols[j] = self.lifted[key].var
        return ca.horzcat(*cols)

    def _numeric_object_gap(self, obj: str, centres: np.ndarray, radii: np.ndarray
                            ) -> np.ndarray:
        """Gaps of spheres (numeric centres) to an object at its guessed pose."""
        shape = self.scene.object(obj).shape
        R_o, p_o = self._guess_pose(obj)
        local = ((centres - p_o) @ R_o).T
        if shape.type == "cylinder":
            return _solid_gap(local, radii, height(self.scene.object(obj)), None,
                              np.hypot(local[0], local[1]) - shape.radius)
        return _solid_gap(local, radii, height(self.scene.object(obj)),
                          (shape.size[0] / 2, shape.size[1] / 2), None)

    def vise_segments(self, ignore: set[str]) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Boxes (label, centre pose 4x4, size) of every vise's jaws at their current opening
        (closed on an object, or fully open) — the same geometry the coal check uses."""
        from lgpforce.collision import jaw_width, vise_boxes

        out = []
        for v in self.problem.vises:
            if v.name in ignore:
                continue
            held = self.vise_closed[v.name]
            opening = v.max_opening
            if held is not None:
                R_held, _ = self._guess_pose(held)
                opening = jaw_width(self.scene.object(held), R_held, v)
            for part, size, T in vise_boxes(self.problem, v, opening):
                out.append((f"{v.name} {part}", T, size))
        return out

    def _spheres_off_object(self, C: Any, r: np.ndarray, obj: str, label: str) -> None:
        """Spheres (centres: the columns of ``C``, radii ``r``) stay off object ``obj``."""
        obj_info = self.scene.object(obj)
        R_o, p_o = self.pose(obj)
        shape = obj_info.shape
        cylinder = shape.type == "cylinder"
        half = None if cylinder else (shape.size[0] / 2, shape.size[1] / 2)
        gap = _gap_to_solid(ca.SX(R_o), ca.SX(p_o), C, r, height(obj_info), half,
                            shape.radius if cylinder else None)
        self.add(label, gap.T, 0.0, np.inf, "geometry")

    def apart(self, obj: str, pose: Pose, ignore: set[str], label: str) -> None:
        """Footprint discs of ``obj`` at ``pose`` stay off every other object they overlap
        in height with (keyframe non-overlap)."""
        mine = self.scene.object(obj)
        c1, r1 = footprint_discs(mine)
        z1 = self._numeric_z(pose)
        h1 = height(mine)
        mine_centres = _disc_centres(pose, c1)
        for other in self.state:
            if other == obj or other in ignore or other in self.removed:
                continue
            o2 = self.scene.object(other)
            pose2 = self.pose(other)
            z2 = self._numeric_z(pose2)
            if z1 is not None and z2 is not None and (z1 + h1 <= z2 + 1e-6
                                                      or z2 + height(o2) <= z1 + 1e-6):
                continue
            c2, r2 = footprint_discs(o2)
            theirs = _disc_centres(pose2, c2)
            # one group per object pair: a row per pair of discs (the first's discs outer)
            n1, n2 = mine_centres.shape[1], theirs.shape[1]
            D = (mine_centres[:2, np.repeat(np.arange(n1), n2).tolist()]
                 - theirs[:2, np.tile(np.arange(n2), n1).tolist()])
            gaps = ca.sum1(D * D).T - (r1 + r2 + CLEARANCE) ** 2
            self.add(f"{label}: {obj} clear of {other}", gaps, 0.0, np.inf, "geometry")

    @staticmethod
    def _numeric_z(pose: Pose) -> float | None:
        p = pose[1]
        try:
            return float(ca.DM(p)[2]) if not isinstance(p, np.ndarray) else float(p[2])
        except (RuntimeError, NotImplementedError):
            return None

    # --- chains -------------------------------------------------------------------------

    # --- chance-constraint margins (robust mode) ---------------------------------------

    def tightened(self, load: Load) -> Any:
        """A load with every task wrench scaled to the margin level's harmful end
        ``1 + kappa (hi - 1)`` (a grasp's shared part with it); weights and extra forces as
        they are."""
        s = 1.0 + self.kappa * (self.uncertainty.wrench_scale[1] - 1.0)
        total = ca.SX.zeros(6)
        for _label, sign, w, meta in load.terms:
            kind = meta.get("kind")
            if kind == "exerted":
                op = self.operations[meta["operation"]]
                task = mech.transform_wrench_ca(op.task_frame[0], op.task_frame[1],
                                                ca.DM(op.task_wrench))
                total = total + sign * (w + (s - 1.0) * task)
            elif kind == "shared":
                total = total + sign * s * w
            else:
                total = total + sign * w
        return total

    def robust_slack(self) -> Any:
        """The common margin ``t`` in [0, 1) every margin-level stability value must keep
        below its limit (``value <= 1 - t``); robust mode maximises it, so the plan's weakest
        joint is as far from its tightened limit as the skeleton allows."""
        if self._robust_t is None:
            # shared by every keyframe: held at 0 through the staged warm start, so one
            # stage cannot spend the margin the later ones need
            self._robust_t = self.var("robust_slack", 1, 0.0, 0.9, 0.0, keyframe=0)
            self.cost_terms.append(-ROBUST_WEIGHT * self._robust_t)
        return self._robust_t

    def _guess_pose_h(self, pose: Pose) -> np.ndarray:
        """A pose's 4x4 matrix at the initial guess."""
        R, p = self._pose_guess(pose)
        return homogeneous(np.asarray(R, float).reshape(3, 3), p)

    def _tight_mu(self, mu: float) -> Any:
        return ca.fmax(mu - self.kappa * self.uncertainty.friction, 0.02)

    def _tightened_circular(self, name: str, kind: mech.JointKind, frame: Pose,
                            transmitted: Load, mu: float, radius: float,
                            normal: float | None, body: str | None) -> None:
        """The limit surface at the margin level: friction lowered, task wrench scaled, the
        twist raised by the worst moment a frame offset of ``kappa a`` adds, and a contact
        centred on a round body's axis shrunk by the offset."""
        w = mech.inverse_transform_wrench_ca(frame[0], frame[1], self.tightened(transmitted))
        a = self.kappa * self.uncertainty.offset(kind.value)
        eps = 1e-10
        twist = (ca.sqrt(w[4] ** 2 + eps) + a * (ca.sqrt(w[0] ** 2 + eps)
                                                 + ca.sqrt(w[2] ** 2 + eps)))
        r = radius
        if body is not None:
            # the pad's room on the contacted face, at the initial guess (a constant here;
            # the Monte Carlo estimate recomputes it at the solution)
            edge = edge_distance(self.scene.object(body).shape, self._guess_pose_h(
                self.pose(body)), self._guess_pose_h(frame))
            r = ca.fmin(radius, max(edge, radius) - a * math.sqrt(2.0))
        r = ca.fmax(r, 1e-3)
        mu_t = self._tight_mu(mu)
        pads = mech.PADS[kind]
        w_t = ca.vertcat(w[0], w[1], w[2], 0, twist, 0)
        N = w[1] if normal is None else normal
        residual = mech.limit_surface_residual_ca(w_t, mu_t, N, r, pads)
        value = mech.limit_surface_value_ca(w_t, mu_t, N, r, pads)
        label = f"{name} limit surface robust margin"
        t = self.robust_slack()
        cap2 = (pads * mu_t * N) ** 2
        if normal is None:
            # value <= 1 - t, as the smooth squared cone: load - (1 - t) cap^2 <= 0
            scaled = (residual + t * cap2) / (pads * mu_t * LOAD_SCALE) ** 2
            self.add(f"{name} normal force robust margin", N, 0.0, np.inf, "stability")
            self.add(label, scaled, -np.inf, 0.0, "stability", value, 1.0)
        else:
            self.add(label, residual / cap2 + 1.0 + t, -np.inf, 1.0, "stability", value, 1.0)

    def gravity(self, names: list[str]) -> Load:
        """The weight of ``names`` as a world wrench about the origin."""
        g = self.problem.gravity
        terms = []
        for name in names:
            obj = self.scene.object(name)
            R, p = self.pose(name)
            com = R @ ca.DM(obj.centre_of_mass()) + p
            terms.append((f"weight of {name}", 1.0, mech.gravity_wrench_ca(obj.mass, com, g),
                          {"kind": "gravity", "object": name, "mass": obj.mass}))
        return Load(terms)

    def exerted_load(self, op: ForcefulOperation) -> Load:
        """The wrench exerted by operation ``op`` on its object, as a load term."""
        index = self.operations.index(op)
        return Load([(f"exerted {op.name}", 1.0, op.exerted,
                      {"kind": "exerted", "operation": index})])

    def circular_joint(self, op: ForcefulOperation | None, name: str, kind: mech.JointKind,
                       frame: Pose, transmitted: Load, mu: float, radius: float,
                       normal: float | None = None, body: str | None = None) -> ChainJoint:
        """Limit-surface joint: ``transmitted`` (world) must lie in the ellipsoid at ``frame``;
        ``body`` is the object whose face the contact patch lies on."""
        w_local = mech.inverse_transform_wrench_ca(frame[0], frame[1], transmitted.expr())
        pads = mech.PADS[kind]
        N = w_local[1] if normal is None else normal
        residual = mech.limit_surface_residual_ca(w_local, mu, N, radius, pads)
        value = mech.limit_surface_value_ca(w_local, mu, N, radius, pads)
        if normal is None:
            # the normal force comes from the load: the squared cone, scaled by a fixed
            # capacity, stays smooth as N -> 0 (the ratio would not)
            self.add(f"{name} normal force", N, 0.0, np.inf, "stability")
            scaled = residual / (pads * mu * LOAD_SCALE) ** 2
            self.add(f"{name} limit surface", scaled, -np.inf, 0.0, "stability", value, 1.0)
            # the objective's margin term: the ratio, kept finite as N -> 0 (a residual term
            # would reward pushing ever harder until the arm's torques saturate)
            cap2 = (pads * mu * N) ** 2
            self.margin_terms.append((residual + cap2) / (cap2 + (pads * mu * LOAD_SCALE) ** 2))
        else:
            # a prescribed normal force: residual / capacity^2 + 1 is exactly the ratio
            ratio = residual / (pads * mu * N) ** 2 + 1.0
            self.add(f"{name} limit surface", ratio, -np.inf, 1.0, "stability", value, 1.0)
            self.margin_terms.append(ratio)
        if self.robust:
            self._tightened_circular(name, kind, frame, transmitted, mu, radius, normal, body)
        params = {"mu": mu, "r": radius, "pads": pads, "N": N}
        if body is not None:
            params["body"] = body
        joint = ChainJoint(name, kind.value, frame, transmitted, params, value, w_local)
        if op is not None:
            op.joints.append(joint)
        return joint

    def patch_joint(self, op: ForcefulOperation | None, name: str, body: str,
                    transmitted: Load, mu: float) -> ChainJoint:
        """Corner-contact patch under a box: equilibrium with polyhedral friction cones."""
        self.patched = True
        R, p = self.pose(body)
        corners = box_corners(self.scene.object(body))
        pts = [R @ ca.DM(c) + p for c in corners]
        points = ca.horzcat(*pts).T
        normals = np.tile([0.0, 0.0, 1.0], (4, 1))
        lam = self.var(f"lambda_{body}", 16, 0.0, np.inf, 1.0)
        w_ext = -transmitted.expr()
        residual = mech.patch_equilibrium_residual_ca(points, normals, mu, lam, w_ext)
        scale = 1.0 + ca.norm_2(w_ext[:3])
        value = ca.norm_2(residual) / scale
        self.add(f"{name} patch equilibrium", residual / scale, 0.0, 0.0, "stability", value,
                 1e-6)
        if self.robust:
            lam_t = self.var(f"lambda_robust_{body}", 16, 0.0, np.inf, 1.0)
            w_t = -self.tightened(transmitted)
            # equilibrium with friction further reduced by the common margin t
            mu_t = self._tight_mu(mu) * (1.0 - self.robust_slack())
            res_t = mech.patch_equilibrium_residual_ca(points, normals, mu_t, lam_t, w_t)
            scale_t = 1.0 + ca.norm_2(w_t[:3])
            self.add(f"{name} patch equilibrium robust margin", res_t / scale_t, 0.0, 0.0,
                     "stability", ca.norm_2(res_t) / scale_t, 1e-6)
        joint = ChainJoint(name, mech.JointKind.PATCH.value, (R, p), transmitted,
                           {"mu": mu, "corners": points, "normals": normals, "body": body},
                           value,
                           mech.inverse_transform_wrench_ca(R, p, -w_ext),
                           extra={"lambda": lam})
        if op is not None:
            op.joints.append(joint)
        return joint

    def robot_joints(self, op: ForcefulOperation | None, robot: str, exerted: Load,
                     label: str) -> ChainJoint:
        """Torque limits of ``robot`` exerting ``exerted`` (world wrench about the origin)."""
        info = self.scene.robots[robot]
        q = self._q_sx(robot)
        R_t, p_t = self.tcp(robot)
        w_tcp = mech.inverse_transform_wrench_ca(ca.DM.eye(3), p_t, exerted.expr())
        J = info.kin.frame_jacobian(q, GRASP_FRAME)
        g = info.kin.gravity_torque(q)
        tau = mech.joint_torques_ca(J, w_tcp, g)
        lim = ca.DM(info.torque_limit)
        self.add(f"{label} joint torques", tau / lim, -1.0, 1.0, "stability",
                 ca.mmax(ca.fabs(tau) / lim), 1.0)
        self.margin_terms.append(ca.sumsqr(tau / lim))
        if self.robust:
            w_t = mech.inverse_transform_wrench_ca(ca.DM.eye(3), p_t, self.tightened(exerted))
            tau_t = mech.joint_torques_ca(J, w_t, g)
            t = self.robust_slack()
            self.add(f"{label} joint torques robust margin",
                     ca.vertcat(tau_t / lim + t, tau_t / lim - t), ca.vertcat(*[-np.inf] * 7,
                                                                         *[-1.0] * 7),
                     ca.vertcat(*[1.0] * 7, *[np.inf] * 7), "stability",
                     ca.mmax(ca.fabs(tau_t) / lim), 1.0)
        self._wrist_row(robot, exerted, label)
        self.loaded_robots.add(robot)
        joint = ChainJoint(f"{robot} joints", mech.JointKind.ROBOT_JOINTS.value, (R_t, p_t),
                           exerted, {"tau_limit": info.torque_limit.tolist(), "robot": robot},
                           ca.mmax(ca.fabs(tau) / lim), w_tcp, extra={"tau": tau})
        if op is not None:
            op.joints.append(joint)
        return joint

    def _wrist_row(self, robot: str, exerted: Load, label: str) -> None:
        """Where the grasp frame is pinned to an arm-free pose and the arm's last joint turns
        about its approach axis (the Panda's joint 7), that joint's torque is the moment
        about the axis whatever the other joints do: the same limit (widened by the most
        the hand's weight can add) written without the arm's kinematics. Implied by the
        torque rows, so it changes no solution; it lets the stability bound see that a hand
        twist is beyond the wrist."""
        info = self.scene.robots[robot]
        carried = info.kin.last_joint_about(GRASP_FRAME)
        reached = self._reached_grasp(robot)
        if carried is None or reached is None:
            return
        R_g, p_g = reached
        moment = mech.inverse_transform_wrench_ca(ca.DM.eye(3), p_g, exerted.expr())[3:]
        limit = float(info.torque_limit[-1])
        about_axis = ca.dot(R_g[:, 2], moment) / limit
        bound = 1.0 + carried / limit
        self.add(f"{label} wrist torque about the grasp axis", about_axis, -bound, bound,
                 "stability", ca.fabs(about_axis), bound)

    def _reached_grasp(self, robot: str) -> Pose | None:
        """Where the hand reached a grasp in its current configuration: the grasp frame as
        the object's pose times the grasp (equal to the arm's by the reach or pin
        constraint, and free of the arm's joints); None otherwise."""
        rs = self.robots[robot]
        if rs.grasp_pose is None or rs.grasp_pose[0] is not rs.q:
            return None
        return rs.grasp_pose[1]

    def grasp_joint(self, op: ForcefulOperation | None, robot: str, transmitted: Load,
                    body: str) -> ChainJoint:
        """The limit surface of ``robot``'s two-pad grasp (frame = its grasp frame)."""
        grasp = next(r.grasp for r in self.problem.robots if r.name == robot)
        frame = self._reached_grasp(robot) or self.tcp(robot)
        return self.circular_joint(op, f"{robot} grasp on {body}", mech.JointKind.GRASP,
                                   frame, transmitted, grasp.mu, grasp.pad_radius,
                                   grasp.normal_force, body)

    def acting_robot(self, op: ForcefulOperation, robot: str, exerted: Load, body: str | None,
                     label: str) -> None:
        """The acting robot's own chain joints: its grasp on ``body`` (None: it acts through
        a contact, no grasp) and its joints, exerting ``exerted``; recorded as the action's
        own conditions (:attr:`actor_groups`)."""
        first = len(self.groups)
        if body is not None:
            self.grasp_joint(op, robot, exerted, body)
        self.robot_joints(op, robot, exerted, label)
        self._groups_since(self.actor_groups, first)

    def carry_chain(self, robot: str, obj: str) -> None:
        """A held object must stay in the hand under its weight, and the arm hold it."""
        names = self.assembly(obj)
        support = -self.gravity(names)  # the hand holds the weight up
        self.carry_joints.append((self.k, self.grasp_joint(None, robot, support, obj)))
        self.carry_joints.append((self.k, self.robot_joints(None, robot, support,
                                                            f"{robot} carrying {obj}:")))

    def fixture(self, op: ForcefulOperation, acted: str) -> str:
        """Add the chain that keeps the root of ``acted`` still under the operation's exerted
        wrench; returns the fixturing method used."""
        root = self.scene.root(acted)
        load = self.exerted_load(op) + self.gravity(self.assembly(root))
        st = self.state[root]
        closed_in = [v for v, held in self.vise_closed.items() if held == root]
        if isinstance(st, Held) and st.on is None:
            transmitted = -load
            self.grasp_joint(op, st.robot, transmitted, root)
            self.robot_joints(op, st.robot, transmitted, f"{st.robot} holding {root}:")
            return f"held by {st.robot}"
        shared = Load()
        if isinstance(st, Held):
            # held where it rests: the grasp and the support share the load (a wrench variable
            # the grasp transmits, the rest through the support)
            w = self.var(f"grasp_share_{root}", 6, -200.0, 200.0, 0.0)
            shared = Load([(f"{st.robot} grasp share", 1.0, w,
                            {"kind": "shared", "robot": st.robot, "object": root})])
            self.grasp_joint(op, st.robot, shared, root)
            self.robot_joints(op, st.robot, shared, f"{st.robot} holding {root}:")
            load = load + shared
            st = Resting(st.on, self.pose(root))
        first = len(self.groups)
        if closed_in:
            vise = next(v for v in self.problem.vises if v.name == closed_in[0])
            R_v = rot_z(vise.yaw)
            frame = (ca.DM(R_v), ca.DM(vise.centre))
            self.circular_joint(op, f"{root}-{vise.name} vise grasp", mech.JointKind.VISE, frame,
                                -load, vise.jaw.mu, vise.jaw.pad_radius, vise.jaw.normal_force,
                                root)
            self._support_since(op, first)
            return f"vise {vise.name}"
        if not isinstance(st, Resting):
            raise CompileError(f"action {self.k} ({self.action}): {root} is not fixtured")
        on_top = self.supported_by(root)
        load = load + self.gravity([n for o in on_top for n in self.assembly(o)])
        pushes = [(r, c, f) for r, rs in self.robots.items() for (o, c, f) in rs.pressing
                  if self.scene.root(o) == root]
        for robot, _contact, _force in pushes:
            load = load + self._press_wrench(robot, root)
        mu = self._support_mu(st.support)
        shape = self.scene.object(root).shape
        first = len(self.groups)
        if shape.type == "cylinder":
            R, p = self.pose(root)
            frame = (R @ ca.DM([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), p)
            self.circular_joint(op, f"{root}-{st.support} limit surface"
                                .replace(" limit surface", ""), mech.JointKind.SURFACE_ROUND,
                                frame, -load, mu, shape.radius, body=root)
        else:
            self.patch_joint(op, f"{root}-{st.support}", root, -load, mu)
        self._support_since(op, first)
        method = "weight" if on_top else ("pressed" if pushes else "surface")
        if shared.terms:
            return f"held by {shared.terms[0][3]['robot']} on {st.support}"
        return f"{method} on {st.support}"

    def _support_since(self, op: ForcefulOperation, first: int) -> None:
        """The groups from ``first`` on are this keyframe's support conditions, if ``op``
        acts in the task frame it was given (they then depend on no robot, tool or grasp)."""
        if op.task_frame is op.given_frame:
            self._groups_since(self.support_groups, first)

    def _groups_since(self, table: dict[int, tuple[int, ...]], first: int) -> None:
        """Record the groups from ``first`` on in ``table`` under this keyframe."""
        table[self.k] = table.get(self.k, ()) + tuple(range(first, len(self.groups)))

    def _press_wrench(self, robot: str, obj: str) -> Load:
        terms = []
        for o, contact, force in self.robots[robot].pressing:
            if o == obj:
                point = self.robots[robot].press_points[(o, contact)]
                w = mech.point_force_wrench_ca(point, ca.vertcat(0, 0, -force))
                terms.append((f"press by {robot} {contact}", 1.0, w,
                              {"kind": "press", "robot": robot, "contact": contact,
                               "force": force, "point": point}))
        return Load(terms)

    def contact_frame(self, robot: str, contact: str) -> Pose:
        rc = next(r for r in self.problem.robots if r.name == robot).contacts[contact]
        return self.frame_of(robot, rc.frame, rc.offset)

    def _support_mu(self, support: str) -> float:
        for s in self.problem.surfaces:
            if s.name == support:
                return s.mu
        for v in self.problem.vises:
            if v.name == support:
                return v.jaw.mu
        return 0.5  # object on object: a generic dry contact

    def operation(self, name: str, acted: str, extra: dict[str, Any] | None = None
                  ) -> tuple[ForcefulOperation, Pose, np.ndarray]:
        """Start a forceful operation from the task's ``name`` wrench on ``acted``."""
        spec = self.problem.task.operations[name]
        if spec.object != acted:
            raise CompileError(f"action {self.k} ({self.action}): the task's {name} acts on "
                               f"{spec.object}, not {acted}")
        R_o, p_o = self.pose(acted)
        frame = (R_o, R_o @ ca.DM(spec.point) + p_o)
        op = ForcefulOperation(self.k, str(self.action), name, list(spec.wrench), frame,
                               None, None, dict(extra or {}), given_frame=frame)
        self.operations.append(op)
        return op, frame, np.array(spec.wrench, dtype=float)

    # --- transcription ------------------------------------------------------------------

    def transcribe(self, margin_weight: float) -> tuple[dict, dict]:
        """The NLP (``x``, ``f``, ``g``, and the margin parameter ``p`` in robust mode) and
        its bounds and initial guess."""
        x = ca.vertcat(*self._x)
        g = ca.vertcat(*[grp.expr for grp in self.groups]) if self.groups else ca.SX(0, 1)
        f = self.objective(margin_weight)
        nlp = {"x": x, "f": f, "g": g}
        if self.robust:
            nlp["p"] = self.kappa
        bounds = {
            "lbx": np.concatenate(self._lbx) if self._lbx else np.zeros(0),
            "ubx": np.concatenate(self._ubx) if self._ubx else np.zeros(0),
            "x0": self._initial(),
            "lbg": np.concatenate([grp.lb for grp in self.groups]) if self.groups else [],
            "ubg": np.concatenate([grp.ub for grp in self.groups]) if self.groups else [],
        }
        return nlp, bounds

    def objective(self, margin_weight: float, after: tuple[int, int] = (0, 0)) -> Any:
        """The objective: the cost terms plus ``margin_weight`` times the margin terms (with
        ``after``, only those after the first ``after[0]`` cost and ``after[1]`` margin terms:
        what this program's objective adds to a prefix's)."""
        return (sum(self.cost_terms[after[0]:], ca.SX(0))
                + margin_weight * sum(self.margin_terms[after[1]:], ca.SX(0)))

    def extends(self, prefix: Compiler) -> bool:
        """Whether this compiler continues ``prefix``'s state (compiled from it: the same
        variable blocks, groups and objective terms first, the very same expressions)."""
        def leads(mine: list, theirs: list) -> bool:
            return len(theirs) <= len(mine) and all(
                a is b for a, b in zip(mine, theirs, strict=False))

        return (self.robust == prefix.robust and leads(self._x, prefix._x)
                and leads(self.groups, prefix.groups)
                and leads(self.cost_terms, prefix.cost_terms)
                and leads(self.margin_terms, prefix.margin_terms))

    @property
    def x(self) -> Any:
        return ca.vertcat(*self._x)

    def group_rows(self) -> list[range]:
        """The rows of every group, in the program's order (``g``)."""
        ends = np.cumsum([grp.expr.shape[0] for grp in self.groups]).astype(int)
        return [range(end - grp.expr.shape[0], end)
                for grp, end in zip(self.groups, ends, strict=True)]

    def row_kinds(self) -> np.ndarray:
        """The kind of every constraint row ("geometry", "kinematics", ...), in the program's
        order (``g``)."""
        return np.repeat(np.array([grp.kind for grp in self.groups], dtype=object),
                         [grp.expr.shape[0] for grp in self.groups])

    def row_keyframes(self) -> np.ndarray:
        """The keyframe of every constraint row, in the program's order (``g``)."""
        return np.repeat([grp.keyframe for grp in self.groups],
                         [grp.expr.shape[0] for grp in self.groups]).astype(int)

    def variable_keyframes(self) -> np.ndarray:
        """The keyframe of every variable, in the program's order (``x``)."""
        return np.repeat(self._xk, [b.shape[0] for b in self._x]).astype(int)


def op_object(op: ForcefulOperation, c: Compiler) -> str:
    """The object a forceful operation acts on (from the task spec)."""
    return c.problem.task.operations[op.name].object


def _disc_centres(pose: Pose, discs: Any) -> Any:
    """World centres (3 x n, one column each) of footprint discs (their local x, y, an
    n x 2 array) of a solid at ``pose``: one matrix product for all."""
    local = np.zeros((len(discs), 3))
    local[:, :2] = np.asarray(discs, float).reshape(-1, 2)
    return _spheres_at(ca.SX(pose[0]), ca.SX(pose[1]).reshape((3, 1)), local)


@traced
def _spheres_at(R: Any, p: Any, centres: np.ndarray) -> Any:
    """World centres (3 x n, one column each) of spheres with ``centres`` (n x 3) in the
    frame at (``R``, ``p``): one matrix product for all."""
    return R @ ca.DM(np.asarray(centres, float).T) + ca.repmat(p, 1, len(centres))


@traced
def _solid_gap(local: Any, r: Any, h: float, half: tuple[float, float] | None,
               radial: Any) -> Any:
    """Separation of spheres (centres: the columns of ``local``, 3 x k, in a solid's
    bottom-centre frame; radii ``r``) from an upright box (``half`` extents) or cylinder
    (``radial`` = distance from the axis minus the radius), one entry per sphere: the
    largest face-plane gap, ``>= 0`` implies apart (conservative at edges and corners,
    exact on faces). A 3-vector is one sphere."""
    numeric = isinstance(local, np.ndarray)
    if numeric and local.ndim == 1:
        local = local.reshape(3, 1)
    fmax, fabs = (np.maximum, np.abs) if numeric else (ca.fmax, ca.fabs)
    r = np.asarray(r, float).reshape(1, -1) if numeric else ca.DM(np.asarray(r, float)).T
    above = local[2, :] - h - r
    below = -local[2, :] - r
    if half is not None:
        side = fmax(fabs(local[0, :]) - half[0], fabs(local[1, :]) - half[1]) - r
    else:
        side = radial - r
    out = fmax(side, fmax(above, below))
    return out.reshape(-1) if numeric else out


@traced
def _gap_to_solid(R_o: Any, p_o: Any, C: Any, r: Any, h: float,
                  half: tuple[float, float] | None, radius: float | None) -> Any:
    """:func:`_solid_gap` of spheres (world centres: the columns of ``C``, radii ``r``) from
    an upright box (``half`` extents) or cylinder (``radius``) of height ``h`` whose bottom
    centre is at (``R_o``, ``p_o``)."""
    local = R_o.T @ (C - ca.repmat(p_o, 1, C.shape[1]))
    radial = (None if radius is None
              else ca.sqrt(local[0, :] ** 2 + local[1, :] ** 2 + 1e-12) - radius)
    return _solid_gap(local, r, h, half, radial)


# --- solving ------------------------------------------------------------------------------


@dataclass
class Violation:
    label: str
    keyframe: int
    action: str
    value: float
    limit: float
    kind: str

    def __str__(self) -> str:
        if self.kind == "binding":
            return (f"{self.label} at keyframe {self.keyframe} ({self.action}): at its limit "
                    f"({self.value:.3g} of {self.limit:.3g})")
        return (f"{self.label} at keyframe {self.keyframe} ({self.action}): value "
                f"{self.value:.3g} > {self.limit:.3g}")


@dataclass
class SolveResult:
    """Outcome of one skeleton solve: the compiled program, the optimum or the violations."""

    success: bool
    compiler: Compiler
    x: np.ndarray | None
    violations: list[Violation]
    seconds: float
    iterations: int
    attempts: int
    n_variables: int
    n_constraints: int
    status: str
    #: a restart drawn from the seed ran (else the result is the same for every seed)
    seeded: bool = False
    #: taken from an identical earlier solve of the same program (``lgpforce.planner``)
    reused: bool = False
    #: how many leading actions (all of them, or fewer) the reach or stability bound proved
    #: infeasible on their own: every skeleton starting with them is infeasible too
    infeasible_prefix: int | None = None
    #: the keyframe whose support conditions (:attr:`Compiler.support_groups`) the stability
    #: bound proved infeasible by themselves: the acted-on object's support cannot hold the
    #: operation, whoever exerts it
    infeasible_support: int | None = None
    #: the keyframe whose action's own stability conditions (not its support's) the stability
    #: bound proved infeasible by themselves: that action fails after any actions that leave
    #: the objects it acts on where they are and its robot holding the same
    infeasible_action: int | None = None

    def evaluate(self, expr: Any) -> Any:
        """Numeric value of a compiled expression at the solution."""
        f = ca.Function("ev", [self.compiler.x], [ca.SX(expr) if not isinstance(expr, ca.SX)
                                                  else expr])
        return np.array(f(self.x)).squeeze()


Builder = Callable[[Compiler, Action], None]


class Prefixes:
    """Compiler states after each action of the skeletons compiled so far, per scene, mode
    and (action, builder) sequence: a skeleton sharing a prefix with an earlier one (the
    search's candidates, and the prefix each is first solved to) is compiled from a fork
    of that state, only its remaining actions built. Builders see only the state the
    actions before them left, so the result is the program a compile from scratch builds."""

    def __init__(self, size: int = 512):
        self.size = size
        #: (id of the scene, mode, keys) -> the state (which holds the scene, so the id stays
        #: its own while the entry lives)
        self._states: OrderedDict[tuple, Compiler] = OrderedDict()

    def longest(self, scene: Scene, mode: tuple, keys: list[tuple]
                ) -> tuple[int, Compiler | None]:
        """The longest kept prefix of ``keys``: its length and its state (not to be changed:
        fork it)."""
        for n in range(len(keys), 0, -1):
            key = (id(scene), mode, tuple(keys[:n]))
            if key in self._states and self._states[key].scene is scene:
                self._states.move_to_end(key)
                return n, self._states[key]
        return 0, None

    def of(self, scene: Scene) -> list[tuple[tuple, tuple, Compiler]]:
        """The states kept for ``scene``, least recently used first: (mode, keys, state)."""
        return [(mode, keys, c) for (sid, mode, keys), c in self._states.items()
                if sid == id(scene) and c.scene is scene]

    def keep(self, scene: Scene, mode: tuple, keys: list[tuple] | tuple, c: Compiler) -> None:
        key = (id(scene), mode, tuple(keys))
        self._states[key] = c
        self._states.move_to_end(key)
        while len(self._states) > self.size:
            self._states.popitem(last=False)

    def clear(self) -> None:
        self._states.clear()


def prefix_keys(skeleton: Skeleton, builders: list[Builder]) -> list[tuple[str, Builder]]:
    """What names the state after each action in :class:`Prefixes`: (action, builder)."""
    return [(str(a), b) for a, b in zip(skeleton.actions, builders, strict=True)]


def compile_skeleton(scene: Scene, skeleton: Skeleton,
                     builder_of: Callable[[str], Builder], robust: bool = False,
                     prefixes: Prefixes | None = None, lean: bool = False) -> Compiler:
    """Run every action's builder in order; raises :class:`CompileError` on a broken
    symbolic precondition. ``robust``: add the tightened constraints of robust mode, at a
    margin level given per solve. ``prefixes``: start from the longest prefix compiled
    before, and keep the state after each action built here. ``lean``: only what the
    bounds read (:attr:`Compiler.lean`)."""
    builders = [builder_of(a.name) for a in skeleton.actions]
    keys = prefix_keys(skeleton, builders)
    mode = (robust, lean)
    done, kept = prefixes.longest(scene, mode, keys) if prefixes else (0, None)
    c = Compiler(scene, skeleton, robust, lean) if kept is None else kept.fork(skeleton)
    for i in range(done, len(keys)):
        action = skeleton.actions[i]
        c.begin(action)
        builders[i](c, action)
        c.end()
        if prefixes is not None:
            prefixes.keep(scene, mode, keys[:i + 1], c.fork(Skeleton(skeleton.actions[:i + 1])))
    return c


@dataclass
class Program:
    """The solvers built from one compiled skeleton: the exact program, its report function
    and the (lazily built) elastic twin. Building them costs as much as solving, so a
    program is reused for every solve of the same skeleton (other seeds, repeated sweeps);
    the exact solver itself is built on first use (a skeleton the stability bound rejects
    never needs it)."""

    nlp: dict
    bounds: dict
    options: SolveOptions
    report: Report
    lazy: _LazyElastic
    closures: list | None = None  # the stability bound's sub-programs (lgpforce.relax)
    #: the stability bound's verdict per (margin level, seed), the seed None when no restart
    #: drawn from it ran: deterministic, so a warm solve of the same program does not run it
    #: again
    bound_verdicts: dict = field(default_factory=dict)
    #: feasible optima per (margin level, seed, restarts), None if infeasible: where the tightened
    #: levels of the same skeleton, and skeletons extending it, start
    solutions: dict = field(default_factory=dict)
    #: solve results that drew nothing from their seed, per (margin level, restarts, start):
    #: the same for every seed, so another seed takes them (``lgpforce.planner``)
    unseeded: dict = field(default_factory=dict)
    _solver: Any = None
    cap: _IterationCap | None = None  # stops the exact solver early (set per call)

    @property
    def solver(self) -> Any:
        if self._solver is None:
            self.cap = _IterationCap(self.nlp)
            hessian = self.lazy.hessian
            # from its compiled library where one is cached (the same functions bit for bit;
            # never for a program extending a built prefix, which takes the prefix's Jacobian)
            self._solver = hessian.compiled(self.options, self.cap)
            if self._solver is None:
                jacobian = (None if hessian.base is None
                            else hessian.base.jacobian(self.nlp, hessian))
                self._solver = _ipopt(self.lazy.nlp, self.options, callback=self.cap,
                                      hessian=hessian.exact(), jacobian=jacobian)
            # the derivatives hold the prefix's functions they call, not its program: let the
            # program go with its cache entry
            self.lazy.hessian.base = None
            self.lazy.exact_solver = self._solver
        return self._solver


class _Hessian:
    """The Hessian of the exact program's Lagrangian (upper triangle), generated once and
    shared: the exact solver takes it as is, the elastic twin through a map of its rows
    onto the exact ones (its slacks enter linearly). Generating it is most of a solver's
    build time: a program compiled from a prefix whose Hessian is built (``base``) adds to
    that one only the Hessian of what it adds."""

    def __init__(self, nlp: dict, options: SolveOptions, base: _BuiltPrefix | None = None):
        self.nlp, self.options, self.base = nlp, options, base
        self._fn: Any = None
        #: what it adds to its prefix's (:meth:`added`; None: not looked up yet)
        self._added: dict[str, Any] | None = None

    @property
    def built(self) -> bool:
        return self._fn is not None

    def exact(self) -> Any:
        """``hess_lag`` of the exact program, or None when Ipopt approximates it."""
        if self.options.hessian != "exact":
            return None
        if self._fn is None and self.base is not None and self.base.hessian.built:
            self._fn = self._extended(self.base)
        if self._fn is None:
            nlp = self.nlp
            self._fn = lagrangian_hessian(nlp["x"], _parameters(nlp), nlp["f"], nlp["g"])
        return self._fn

    def compiled(self, options: SolveOptions, callback: ca.Callback) -> Any:
        """The exact solver from the program's compiled library (``lgpforce.jit.program``)
        where the cache holds it, else None (requested). A program whose Hessian extends a
        built prefix's is not one library: what it adds is (:meth:`added`). The library's
        own Hessian is then this one's, so the elastic twin and programs extending this one
        take it as they would the VM's."""
        if (options.hessian != "exact" or self._fn is not None
                or (self.base is not None and self.base.hessian.built)):
            return None
        solver = jit.program(program_function(self.nlp), _ipopt_options(options,
                                                                         callback=callback))
        if solver is not None:
            self._fn = solver.get_function("nlp_hess_l")
        return solver

    def _extended(self, base: _BuiltPrefix) -> Any:
        """The prefix's Hessian (on the leading variables and rows) plus that of the rows and
        objective terms this program adds: the same values, without differentiating the
        prefix's expressions again."""
        nlp = self.nlp
        x, g = nlp["x"], nlp["g"]
        nx, ng = x.shape[0], g.shape[0]
        n_p = base.variables
        p = _parameters(nlp)
        rest = self.added(base, "added_hessian")
        X, P = ca.MX.sym("x", nx), ca.MX.sym("p", p.shape[0])
        LF, LG = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
        H_prefix = base.hessian.exact()(X[:n_p], P, LF, LG[:base.rows])
        H = rest(X, P, LF, LG[base.rows:]) + ca.diagcat(H_prefix, ca.MX(nx - n_p, nx - n_p))
        return ca.Function("exact_hessian", [X, P, LF, LG], [H],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])

    def added(self, base: _BuiltPrefix, name: str) -> Any:
        """``added_hessian`` or ``added_jac_g`` (:func:`added_hessian`,
        :func:`added_jacobian`) of what this program adds to ``base``: both from their
        compiled library where the cache holds it (``lgpforce.jit.derivatives``, the same
        values bit for bit), else generated here (and the library requested)."""
        nlp = self.nlp
        p = _parameters(nlp)
        g_rest = nlp["g"][base.rows:]
        if self._added is None:  # looked up once
            fn = ca.Function("added", [nlp["x"], p], [base.objective, g_rest], ["x", "p"],
                             ["f", "g"])
            self._added = (jit.derivatives(fn, "added", ("added_hessian", "added_jac_g"))
                           if self.options.hessian == "exact" else None) or {}
        if name not in self._added:
            self._added[name] = (
                added_hessian(nlp["x"], p, base.objective, g_rest) if name == "added_hessian"
                else added_jacobian(nlp["x"], p, g_rest))
        return self._added[name]

    def elastic(self, rows: np.ndarray, n_slack: int, f_scale: float) -> Any:
        """``hess_lag`` of an elastic program whose constraint ``r`` is exact row
        ``rows[r]`` plus slacks, its objective ``f_scale * f`` plus slacks, its variables
        the exact ones followed by ``n_slack`` slacks."""
        exact = self.exact()
        if exact is None:
            return None
        nx, ng = self.nlp["x"].shape[0], self.nlp["g"].shape[0]
        npar = _parameters(self.nlp).shape[0]
        x, p = ca.MX.sym("x", nx + n_slack), ca.MX.sym("p", npar)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", len(rows))
        fold = ca.DM(ca.Sparsity.triplet(ng, len(rows), [int(r) for r in rows],
                                         list(range(len(rows)))), 1.0)
        H = exact(x[:nx], p, f_scale * lam_f, ca.mtimes(fold, lam_g))
        return ca.Function("elastic_hessian", [x, p, lam_f, lam_g],
                           [ca.diagcat(H, ca.MX(n_slack, n_slack))],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])


@dataclass
class _BuiltPrefix:
    """A prefix's built program whose exact Hessian and constraint Jacobian a program
    extending it adds to: its variables and rows lead the program's, ``objective`` is what the
    program's objective adds."""

    program: Program
    variables: int
    rows: int
    objective: Any

    @property
    def hessian(self) -> _Hessian:
        return self.program.lazy.hessian

    def jacobian(self, nlp: dict, hessian: _Hessian) -> Any:
        """``jac_g`` of ``nlp`` (the extending program, whose Hessian is ``hessian``): the
        prefix solver's own for the leading rows (on the leading variables), the added rows'
        (:meth:`_Hessian.added`); None before the prefix's solver is built."""
        if self.program._solver is None:
            return None
        prefix = self.program._solver.get_function("nlp_jac_g")
        nx = nlp["x"].shape[0]
        p = _parameters(nlp)
        rest = hessian.added(self, "added_jac_g")
        X, P = ca.MX.sym("x", nx), ca.MX.sym("p", p.shape[0])
        g_prefix, J_prefix = prefix(X[:self.variables], P)
        g_rest, J_rest = rest(X, P)
        J = ca.vertcat(ca.horzcat(J_prefix, ca.MX(self.rows, nx - self.variables)), J_rest)
        return ca.Function("extended_jac_g", [X, P], [ca.vertcat(g_prefix, g_rest), J],
                           ["x", "p"], ["g", "jac_g_x"])


class _IterationCap(ca.Callback):
    """Ipopt's iteration callback that stops a solve after ``limit`` iterations (set before
    each call: a staged warm start that has not converged in a few dozen iterations is
    infeasible with the other keyframes held, and the elastic program repairs it faster)."""

    def __init__(self, nlp: dict):
        ca.Callback.__init__(self)
        self.sizes = {"x": nlp["x"].shape[0], "lam_x": nlp["x"].shape[0],
                      "g": nlp["g"].shape[0], "lam_g": nlp["g"].shape[0], "f": 1,
                      "lam_p": _parameters(nlp).shape[0]}
        self.limit: int | None = None
        self.count = 0
        self.construct("iteration_cap", {})

    def start(self, limit: int | None) -> None:
        """Before a solve: stop it after ``limit`` iterations (``None``: never)."""
        self.limit, self.count = limit, 0

    def stopped(self) -> bool:
        """Whether the last solve was stopped here (at its limit)."""
        return self.limit is not None and self.count > self.limit

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self.sizes.get(ca.nlpsol_out(i), 0), 1)

    def eval(self, arg: list) -> list:
        self.count += 1
        return [1 if self.limit is not None and self.count > self.limit else 0]


class _AtLevel:
    """A CasADi function or solver called with the margin parameter fixed (robust mode);
    a plain pass-through for nominal programs."""

    def __init__(self, fn: Any, p: float | None):
        self.fn, self.p = fn, p

    def __call__(self, *args: Any, **kw: Any) -> Any:
        if self.p is None:
            return self.fn(*args, **kw)
        return self.fn(*args, self.p) if args else self.fn(p=self.p, **kw)

    def stats(self) -> dict:
        return self.fn.stats()


def build_program(c: Compiler, options: SolveOptions,
                  prefix: tuple[Compiler, Program] | None = None,
                  x0: np.ndarray | None = None) -> Program:
    """Transcribe ``c`` and prepare its solvers (built on first use). ``prefix``: a compiled
    prefix ``c`` extends (:meth:`Compiler.extends`) whose exact Hessian is built: this
    program's Hessian and constraint Jacobian are the prefix's plus those of the rows and
    objective terms ``c`` adds (:class:`_BuiltPrefix`). ``x0``: the initial guess, instead
    of the compiler's own (a stored compile's: :mod:`lgpforce.compile_cache`)."""
    nlp, bounds = c.transcribe(options.margin_weight)
    if x0 is not None:
        if x0.shape != bounds["x0"].shape:
            raise ValueError(f"initial guess of {x0.shape[0]} values for "
                             f"{bounds['x0'].shape[0]} variables")
        bounds["x0"] = np.array(x0, float)
    inputs = [nlp["x"], nlp["p"]] if "p" in nlp else [nlp["x"]]
    base = None
    if prefix is not None:
        pc, pp = prefix
        base = _BuiltPrefix(pp, int(pp.nlp["x"].shape[0]),
                            int(pp.nlp["g"].shape[0]),
                            c.objective(options.margin_weight,
                                        (len(pc.cost_terms), len(pc.margin_terms))))
    return Program(nlp, bounds, options, Report(c.groups, inputs),
                   _LazyElastic(c, nlp, bounds, options, base))


class Report:
    """Every group's report value at a point (``report(x)`` or ``report(x, p)``, like a
    CasADi function): a group's own report expression, else the worst excess of its rows over
    their finite bounds (0 with none), computed numerically from the rows, so compiling adds
    no report expressions. A row that is not a number gives its group a NaN value, which
    counts as violated."""

    def __init__(self, groups: list[Group], inputs: list[Any]):
        custom = [g.value for g in groups if g.value is not None]
        rows = [g.expr for g in groups]
        self.fn = ca.Function("report", inputs, [
            ca.vertcat(*rows) if rows else ca.SX(0, 1),
            ca.vertcat(*[ca.SX(v) for v in custom]) if custom else ca.SX(0, 1)])
        lb = np.concatenate([g.lb for g in groups]) if groups else np.zeros(0)
        ub = np.concatenate([g.ub for g in groups]) if groups else np.zeros(0)
        self.lb = np.where(np.isfinite(lb), lb, np.nan)  # NaN: no bound on that side
        self.ub = np.where(np.isfinite(ub), ub, np.nan)
        sizes = np.array([g.expr.shape[0] for g in groups], int)
        self.custom = np.array([g.value is not None for g in groups], bool)
        default = ~self.custom & (sizes > 0)
        self.default = np.flatnonzero(default)
        # the rows of those groups, and where each group starts among them
        self.rows = np.repeat(default, sizes)
        self.starts = (np.cumsum(sizes[default]) - sizes[default]).astype(int)
        self.n = len(groups)

    def __call__(self, *args: Any) -> np.ndarray:
        rows, custom = self.fn(*args)
        r = np.array(rows, float).reshape(-1)
        # per row the larger of (r - ub) and (lb - r) over the finite bounds; -inf with none
        r, lb, ub = r[self.rows], self.lb[self.rows], self.ub[self.rows]
        excess = np.fmax(r - ub, lb - r)
        excess = np.where(np.isnan(excess) & ~np.isnan(r), -np.inf, excess)
        values = np.zeros(self.n)
        values[self.custom] = np.array(custom, float).reshape(-1)
        if self.default.size:
            worst = np.maximum.reduceat(excess, self.starts)
            values[self.default] = np.where(np.isneginf(worst), 0.0, worst)
        return values

    def stats(self) -> dict:
        return self.fn.stats()


def program_key(options: SolveOptions) -> tuple:
    """The solve options a built program depends on (not the seed)."""
    return (options.max_iter, options.tol, options.margin_weight, options.hessian)


def solve_compiled(c: Compiler, options: SolveOptions | None = None,
                   program: Program | None = None, margin: float = 0.0,
                   x_start: np.ndarray | None = None, solved_keyframes: int | None = None
                   ) -> SolveResult:
    """Solve the compiled NLP.

    With ``x_start`` (a point of the same variables) and no ``solved_keyframes`` (the nominal
    optimum, for a tightened margin level) steps 1-2 are skipped: the whole program is tried
    from there (capped at ``POLISH_MAX_ITER``), the exact one first and the elastic one if
    that fails. With ``solved_keyframes = p`` (keyframes ``1..p`` of ``x_start`` are a solved
    prefix of this skeleton) step 1 starts from ``x_start`` and step 2 runs for the keyframes
    after ``p`` only.

    1. The whole exact program from the start (capped at ``DIRECT_MAX_ITER``): converged
       and violating nothing, that is the solution. Otherwise, from the same start:
    2. Warm start, keyframe by keyframe: only that keyframe's variables free and its
       constraints active, the exact program first (capped at ``STAGE_MAX_ITER``); if it
       fails, keyframes 1..k together (``RESTAGE_PREFIX``); if that fails too, keyframe k
       as an *elastic* program (geometry and stability groups relaxed by weighted slacks,
       kinematics hard) so every stage converges. After one elastic stage, the later ones
       are elastic straight away (``STRAIGHT_TO_ELASTIC``). A single stage that is the whole
       program is not tried twice from the same start: step 1 runs to the stage's cap and is
       its exact try, and its elastic repair is step 4's first attempt
       (``SINGLE_STAGE_REPAIR``).
    3. If the warm start needed no slack, polish with the real program from there.
    4. Otherwise the whole elastic program (all keyframes free, a few seeded starts): zero
       slack means a feasible point, polished by the real program; positive slack means the
       skeleton is infeasible, and the groups that had to give are the reasons, with the
       stability groups at their limits in the same keyframes (the other side of the
       conflict).
    """
    options = options or SolveOptions()
    start = time.perf_counter()
    program = program or build_program(c, options)
    level = float(margin) if c.robust else None
    if not c.robust and margin:
        raise ValueError("a margin level needs a program compiled in robust mode")
    nlp, bounds, lazy = program.nlp, program.bounds, program.lazy
    solver, report = _AtLevel(program.solver, level), _AtLevel(program.report, level)
    lazy.reset(level)
    lbx, ubx, lbg, ubg = bounds["lbx"], bounds["ubx"], bounds["lbg"], bounds["ubg"]
    x = np.clip(bounds["x0"], lbx, ubx)
    stats_log: list[str] = []
    block_k, group_k = c.variable_keyframes(), c.row_keyframes()
    exact_iterations = 0

    def exact(x0: np.ndarray, limit: int | None, **bounds_: np.ndarray
              ) -> tuple[np.ndarray, dict]:
        """The exact program from ``x0`` (``bounds_``: the staged ones, else the whole
        program's), stopped after ``limit`` iterations: its point and Ipopt's stats."""
        nonlocal exact_iterations
        program.cap.start(limit)
        sol = solver(x0=x0, **({"lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg} | bounds_))
        stats = solver.stats()
        exact_iterations += int(stats.get("iter_count", 0))
        return np.array(sol["x"]).reshape(-1), stats

    status = "not run"
    settled: np.ndarray | None = None
    first_stage = 1
    if x_start is not None:
        x = np.clip(np.asarray(x_start, float), lbx, ubx)
        first_stage = c.k + 1 if solved_keyframes is None else solved_keyframes + 1

    # the whole program's last try: its point, Ipopt's stats and whether the cap stopped it
    whole_try: list[tuple[np.ndarray, dict, bool]] = []

    def whole(limit: int, label: str) -> tuple[np.ndarray, str] | None:
        """The whole exact program from ``x``, stopped after ``limit`` iterations (logged as
        ``label``): its point and status if it converged violating nothing, else None."""
        x_sol, stats = exact(x, limit)
        x_sol = np.clip(x_sol, lbx, ubx)
        whole_try[:] = [(x_sol, stats, program.cap.stopped())]
        stats_log.append(f"{label}: {stats.get('iter_count')} iterations, "
                         f"{stats.get('return_status')}")
        if stats.get("success", False) and not _violations(c, report(x_sol)):
            return x_sol, str(stats.get("return_status", ""))
        return None

    if x_start is not None and solved_keyframes is None:
        # from a neighbouring optimum: the exact program alone settles a tightened level
        # that is feasible nearby within a few dozen iterations; else the elastic program
        # from the start decides (step 4)
        done = whole(POLISH_MAX_ITER, "from the start")
        if done is not None:
            settled, status = done
    elastic_used = False
    # one stage, the whole program (every variable and row in its one keyframe, tried from the
    # same start): the whole program's first try runs to the stage's cap and is the stage's
    # exact try, and the stage's elastic repair, the whole elastic program's optimum from
    # there, is attempt 0's (SINGLE_STAGE_REPAIR)
    single = (SINGLE_STAGE_REPAIR and settled is None and first_stage == c.k
              and bool((block_k == c.k).all()) and bool((group_k == c.k).all()))
    repaired: tuple[np.ndarray, float] | None = None
    if settled is None and first_stage <= c.k:
        # the whole program from its start (the guess, or a solved prefix's optimum) first:
        # most converge from there faster than keyframe by keyframe; one that does not
        # within DIRECT_MAX_ITER iterations is warm-started from the same start
        done = whole(STAGE_MAX_ITER if single else DIRECT_MAX_ITER, "whole program first")
        if done is not None:
            (settled, status), first_stage = done, c.k + 1
    for k in range(first_stage, c.k + 1):
        free = block_k == k
        if not free.any():
            continue
        active = group_k == k
        if elastic_used and STRAIGHT_TO_ELASTIC:
            # an earlier stage needed the elastic repair: so does this one, as a rule
            x, _slack = lazy.get().solve(x, keyframe=k)
            stats_log.append(f"warm start keyframe {k}: elastic {lazy.get().last}")
            continue
        # the exact program first, staged through bounds; the elastic one (built only when
        # needed) when a stage fails
        if single and whole_try:  # the same program, start and cap: tried already
            x_stage, stats, capped = whole_try.pop()
            tried = "the whole program's first try, "
        else:
            x_stage, stats = exact(x, STAGE_MAX_ITER, lbx=np.where(free, lbx, x),
                                   ubx=np.where(free, ubx, x),
                                   lbg=np.where(active, lbg, -np.inf),
                                   ubg=np.where(active, ubg, np.inf))
            capped, tried = program.cap.stopped(), ""
        if stats.get("success", False):
            x = np.clip(x_stage, lbx, ubx)
            stats_log.append(f"warm start keyframe {k}: {tried}"
                             f"{stats.get('iter_count')} iterations")
            continue
        # a stage stopped at the cap has come nearer than where it began: repair from there
        if capped and np.all(np.isfinite(x_stage)):
            x = np.clip(x_stage, lbx, ubx)
        failed = (f"warm start keyframe {k}: {tried}exact failed "
                  f"({stats.get('iter_count')} iterations, {stats.get('return_status')})")
        # keyframes 1..k (the robust margin, keyframe 0, stays held as in every stage)
        upto = (block_k >= 1) & (block_k <= k)
        if RESTAGE_PREFIX and (upto & ~free).any():
            # an earlier keyframe's choice (a grasp, a placement) often makes this one
            # infeasible: the exact program on keyframes 1..k may move it
            rows_upto = group_k <= k
            x_joint, stats = exact(x, STAGE_MAX_ITER, lbx=np.where(upto, lbx, x),
                                   ubx=np.where(upto, ubx, x),
                                   lbg=np.where(rows_upto, lbg, -np.inf),
                                   ubg=np.where(rows_upto, ubg, np.inf))
            joint = f"keyframes 1-{k} {stats.get('iter_count')} iterations"
            if stats.get("success", False):
                x = np.clip(x_joint, lbx, ubx)
                stats_log.append(f"{failed}, {joint}")
                continue
            failed += f", {joint}, {stats.get('return_status')}"
        x, slack = lazy.get().solve(x, keyframe=k)
        elastic_used = True
        if single and lazy.get().succeeded:
            repaired = (x, slack)
        stats_log.append(f"{failed}, elastic {lazy.get().last}")
    rng = np.random.default_rng(options.seed)
    attempts, best = (1, (settled, 0.0)) if settled is not None else (0, None)
    for attempt in range(max(1, options.seeds) if settled is None else 0):
        attempts += 1
        # (whether an earlier solve of this program built the elastic twin does not matter)
        elastic = lazy.get() if elastic_used or attempt > 0 else None
        reused = attempt == 0 and repaired is not None
        if reused:
            # the whole elastic program's optimum from this start already: a second solve
            # from it would only re-converge
            x0, total = repaired
            stats_log.append(f"elastic attempt 0: the warm start's, slack {total:.3g}")
        elif attempt == 0:
            x0 = x
            total = elastic.total_slack(x) if elastic else lazy.exact_slack(x, report)
        else:
            span = np.where(np.isfinite(ubx - lbx), ubx - lbx, 2.0)
            x0 = np.clip(x + rng.normal(0.0, 0.15, x.shape) * np.minimum(span, 2.0), lbx, ubx)
            total = np.inf
        if total > SLACK_TOL and not reused:
            elastic = lazy.get()
            x0, total = elastic.solve(x0)
            stats_log.append(f"elastic attempt {attempt}: {elastic.last}, slack {total:.3g}")
        if best is None or total < best[1]:
            best = (x0, total)
        if total > POLISH_SLACK:
            continue
        # feasible, or so nearly that the exact program is worth a try from here; from a
        # feasible point the polish only improves the objective, and one that has not
        # settled within a few dozen iterations (and as many again, resumed) keeps the point
        # it started from
        start_feasible = not _violations(c, report(x0))
        capped = total <= SLACK_TOL and start_feasible
        x_sol, stats = exact(x0, POLISH_MAX_ITER if capped else None)
        status = str(stats.get("return_status", ""))
        viol = _violations(c, report(x_sol))
        stats_log.append(f"polish {attempt}: {stats.get('iter_count')} iterations, {status}, "
                         f"{len(viol)} groups violated")
        for _resume in range(POLISH_RESUMES if capped else 0):
            if not viol or not program.cap.stopped():
                break
            # stopped at its cap on the way between two feasible points: finished from
            # where it stopped, rather than the unpolished start kept
            x_sol, stats = exact(np.clip(x_sol, lbx, ubx), POLISH_MAX_ITER)
            status = str(stats.get("return_status", ""))
            viol = _violations(c, report(x_sol))
            stats_log.append(f"polish {attempt} resumed: {stats.get('iter_count')} "
                             f"iterations, {status}, {len(viol)} groups violated")
        if not viol:
            best = (x_sol, 0.0)
            break
        if start_feasible:  # the elastic point itself is feasible
            best = (x0, 0.0)
            break
    if options.verbose:
        print("\n".join(stats_log))
    x_best, slack = best
    violations = [] if slack <= SLACK_TOL else lazy.get().reasons(x_best, report)
    if slack <= SLACK_TOL:
        violations = _violations(c, report(x_best))
    ng = int(nlp["g"].shape[0])
    return SolveResult(success=not violations, compiler=c, x=x_best, violations=violations,
                       seconds=time.perf_counter() - start,
                       iterations=exact_iterations + lazy.iterations,
                       attempts=attempts, n_variables=int(nlp["x"].shape[0]),
                       n_constraints=ng, status=status if not violations else "infeasible",
                       seeded=attempts > 1)


def start_from(source: Compiler, x: np.ndarray, target: Compiler) -> np.ndarray:
    """A starting point for ``target`` from a solution ``x`` of ``source`` (the same
    skeleton compiled in another mode): every variable block the two share (same keyframe and
    name, same size) takes its value from ``x``, the others their initial guess."""
    values: dict[str, list[np.ndarray]] = {}
    offset = 0
    for key, block in zip(source._xkeys, source._x, strict=True):
        n = block.shape[0]
        values.setdefault(key, []).append(np.asarray(x[offset:offset + n], float))
        offset += n
    out, used = [], {}
    initial = target._initial()
    starts = np.concatenate([[0], np.cumsum([b.shape[0] for b in target._x])]).astype(int)
    for key, block, a, b in zip(target._xkeys, target._x, starts[:-1], starts[1:], strict=True):
        init = initial[a:b]
        i = used.get(key, 0)
        used[key] = i + 1
        known = values.get(key, [])
        out.append(known[i] if i < len(known) and len(known[i]) == block.shape[0] else init)
    return np.concatenate(out) if out else np.zeros(0)


def _ipopt(nlp: dict, options: SolveOptions, max_iter: int | None = None,
           callback: ca.Callback | None = None, hessian: Any = None, jacobian: Any = None
           ) -> Any:
    """Ipopt on ``nlp`` (``hessian``, ``jacobian``: the ``hess_lag`` and ``jac_g``
    functions to use instead of generating them)."""
    extra = {}
    if hessian is not None:
        extra["hess_lag"] = hessian
    if jacobian is not None:
        extra["jac_g"] = jacobian
    return ca.nlpsol("lgp", "ipopt", nlp, _ipopt_options(options, max_iter, callback) | extra)


def _ipopt_options(options: SolveOptions, max_iter: int | None = None,
                   callback: ca.Callback | None = None) -> dict:
    """nlpsol's options of a keyframe program's Ipopt (its derivatives aside)."""
    ipopt = {"print_level": 0, "max_iter": max_iter or options.max_iter,
             "tol": options.tol, "constr_viol_tol": 1e-7, "mu_strategy": "adaptive",
             "fixed_mu_oracle": FIXED_MU_ORACLE, "sb": "yes",
             "hessian_approximation": options.hessian} | linsolve.ipopt_options()
    extra = {"iteration_callback": callback} if callback is not None else {}
    return {"ipopt": ipopt, "print_time": False, "error_on_fail": False} | \
        NO_MULTIPLIER_GRADIENT | extra


def lagrangian_hessian(x: Any, p: Any, f: Any, g: Any, name: str = "exact_hessian") -> Any:
    """The upper triangle of the Hessian of ``lam_f * f + lam_g . g`` in ``x``, Ipopt's
    ``hess_lag`` (inputs x, p, lam_f, lam_g)."""
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
    lagrangian = lam_f * f + (ca.dot(lam_g, g) if g.shape[0] else 0)
    return ca.Function(name, [x, p, lam_f, lam_g], [ca.triu(ca.hessian(lagrangian, x)[0])],
                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])


def added_hessian(x: Any, p: Any, objective: Any, g_rest: Any) -> Any:
    """The upper triangle of the Hessian in ``x`` of ``lam_f * objective + lam_g . g_rest``:
    what a program's rows ``g_rest`` and objective terms add to its prefix's (inputs x, p,
    lam_f, lam_g)."""
    lam_f, lam_rest = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g_rest.shape[0])
    added = lam_f * objective + (ca.dot(lam_rest, g_rest) if g_rest.shape[0] else 0)
    return ca.Function("added_hessian", [x, p, lam_f, lam_rest],
                       [ca.triu(ca.hessian(added, x)[0])])


def added_jacobian(x: Any, p: Any, g_rest: Any) -> Any:
    """The rows ``g_rest`` and their Jacobian in ``x`` (inputs x, p)."""
    return ca.Function("added_jac_g", [x, p], [g_rest, ca.jacobian(g_rest, x)])


def library_functions(fn: Any, kind: str) -> list:
    """The functions of a compiled library of ``fn`` (``lgpforce.jit``), led by ``fn``: a
    program's (:func:`program_functions`, ``kind`` its Hessian's origin) or, with ``kind``
    ``"added"`` and ``fn: x, p -> objective terms, rows`` what a program adds to its prefix's
    (:func:`added_hessian`, :func:`added_jacobian`)."""
    if kind != "added":
        return program_functions(fn, kind)
    x, p = _fresh_inputs(fn)
    objective, g_rest = fn(x, p)
    return [fn, added_hessian(x, p, objective, g_rest), added_jacobian(x, p, g_rest)]


def _fresh_inputs(fn: Any) -> tuple[Any, Any]:
    """New symbols for the inputs ``x, p`` of a :func:`program_function` (``p`` empty for a
    nominal program)."""
    x = ca.SX.sym("x", fn.nnz_in(0))
    return x, ca.SX.sym("p", fn.nnz_in(1)) if fn.nnz_in(1) else ca.SX(0, 1)


def _parameters(nlp: dict) -> Any:
    """A program's parameters (a robust program's margin level), or none (an empty SX)."""
    return nlp["p"] if "p" in nlp else ca.SX(0, 1)


def program_function(nlp: dict) -> Any:
    """The keyframe program ``nlp`` as one SX function ``nlp: x, p -> f, g`` (``p`` empty
    for a nominal program): what ``lgpforce.jit`` compiles and keys a library by."""
    p = _parameters(nlp)
    return ca.Function("nlp", [nlp["x"], p], [nlp["f"], nlp["g"]], ["x", "p"], ["f", "g"])


def program_functions(fn: Any, hessian: str = "lagrangian") -> list:
    """Every function of the program ``fn`` (:func:`program_function`) that Ipopt calls, as
    its solver builds them (nlpsol's ``nlp_f``, ``nlp_g``, ``nlp_grad_f``, ``nlp_jac_g`` and
    the Hessian ``nlp_hess_l``: :func:`lagrangian_hessian` for a keyframe program, nlpsol's
    own with ``hessian="nlpsol"``), led by ``fn``: what a compiled program library holds
    (``lgpforce.jit``)."""
    x, p = _fresh_inputs(fn)
    f, g = fn(x, p)
    nlp = {"x": x, "f": f, "g": g} | ({"p": p} if fn.nnz_in(1) else {})
    own = hessian == "lagrangian"
    hess = lagrangian_hessian(x, p, f, g, "nlp_hess_l") if own else None
    solver = ca.nlpsol("lgp", "ipopt", nlp, NO_MULTIPLIER_GRADIENT
                       | ({"hess_lag": hess} if own else {}))
    return [program_function(nlp)] + [solver.get_function(name) for name in (
        "nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g")] + [hess if own else
                                                         solver.get_function("nlp_hess_l")]


#: nlpsol options that skip building ``nlp_grad``, the gradient of the Lagrangian CasADi would
#: generate eagerly for the multipliers of the parameters (``lam_p``) after a solve: nothing
#: here reads them, and for an SX program the gradient is built from the whole expression
#: graph (about 50 ms of the two-arm bottle program's 120 ms ``nlpsol``; docs/benchmarks.md).
#: The solve itself is the same.
NO_MULTIPLIER_GRADIENT = {"no_nlp_grad": True, "calc_lam_p": False}

#: How Ipopt's adaptive barrier strategy picks the barrier parameter once it falls back to its
#: monotone mode (no sufficient progress): Mehrotra's probing heuristic instead of the average
#: complementarity (docs/benchmarks.md: the 13 searches 21.7 -> 20.9 s in one process, the
#: same candidates and verdicts, the nut plans at better optima).
FIXED_MU_ORACLE = "probing"
#: When keyframe k's staged solve fails, solve keyframes 1..k together (the exact program,
#: capped like a stage) before repairing keyframe k with the elastic program: the choice that
#: makes keyframe k infeasible is often an earlier keyframe's (the bottle's grasp before the
#: other arm twists its cap), and the exact program can move it without building the elastic
#: twin (docs/benchmarks.md: the 13 searches 20.9 -> 20.3 s in one process, the same
#: candidates, verdicts and reasons).
RESTAGE_PREFIX = True

#: Iterations after which a staged warm-start solve (a keyframe, or keyframes 1..k) is
#: stopped as infeasible with the other keyframes held: one that has not converged in 30 is
#: usually infeasible so, and the next step (the joint restage, then the elastic repair)
#: repairs it faster; one that would have converged a little later is repaired too
#: (docs/benchmarks.md: 40 before, the 13 searches 14.4 -> 13.6 s, every verdict the same).
STAGE_MAX_ITER = 30
#: A warm start whose one stage is the whole program (every variable and row in the one
#: keyframe, from the start step 1 tried): step 1 runs to STAGE_MAX_ITER and is that stage's
#: exact try (the same program, start and cap), and the stage's elastic repair, converged,
#: is attempt 0's (step 4 of :func:`solve_compiled`): the palm push-twist search's fingertip
#: candidate, the one such solve in the 13 searches, 174 -> 130 Ipopt iterations, every
#: other one the same.
SINGLE_STAGE_REPAIR = True
#: Iterations after which the whole program's first try from its start is stopped (step 1 of
#: :func:`solve_compiled`): in the 13 searches those that converged took 7-22 (the two-arm
#: bottle the 22); the spanner twists, which do not converge from the guess, stop here and
#: are warm-started keyframe by keyframe (docs/benchmarks.md). Like every cap here it counts
#: Ipopt's iteration callbacks (:class:`_IterationCap`): about its iterations, a few more
#: when Ipopt calls back twice at a point or in its restoration phase.
DIRECT_MAX_ITER = 25
#: Iterations after which a polish from a feasible point, or the solve of a tightened margin
#: level from the nominal optimum, is stopped: its last point is kept if it violates nothing,
#: else the point it started from.
POLISH_MAX_ITER = 40
#: Times a polish from a feasible point that its cap stopped at an infeasible one is resumed
#: from there (each for ``POLISH_MAX_ITER`` more): nut_three_weights' accepted plan stops at
#: 40 iterations with 8 groups violated or converges in 39, as rounding has it, and its
#: unpolished start certifies at P = 0.0045 instead of 0.17 (docs/benchmarks.md).
POLISH_RESUMES = 1
#: Once a warm-start stage has needed the elastic repair, the later stages go straight to it
#: (the exact stage and the joint restage are not tried): their keyframes start from a
#: repaired point the exact program rarely converges from with the others held.
#: nut_three_weights' accepted plan repaired keyframe 2, and keyframes 3 and 4 then stopped
#: at their caps twice each (117 iterations) before the same repair; an elastic stage that
#: needs no slack is feasible, and the polish optimises from there (docs/benchmarks.md).
STRAIGHT_TO_ELASTIC = True
#: Weight of the exact program's objective in the elastic one (beside the slacks).
ELASTIC_F_SCALE = 1e-4
#: Slack weights of the elastic program: give way on physics before geometry.
ELASTIC_WEIGHT = {"stability": 1.0, "limits": 1.0, "geometry": 30.0}
#: Total weighted slack below which an elastic solution counts as feasible.
SLACK_TOL = 1e-6
#: Below this total slack the exact program is still tried from the elastic point (a
#: nearly feasible elastic optimum is often an elastic solve that stopped short).
POLISH_SLACK = 1e-2


class _LazyElastic:
    """Builds the elastic program on first use (most solves never need it)."""

    def __init__(self, c: Compiler, nlp: dict, bounds: dict, options: SolveOptions,
                 base: _BuiltPrefix | None = None):
        self.nlp = nlp
        self.hessian = _Hessian(nlp, options, base)
        self.c, self.bounds, self.options = c, bounds, options
        self.program: _Elastic | None = None
        self.level: float | None = None  # the margin level of the current solve
        #: the exact solver once built: the elastic program takes its constraint Jacobian
        self.exact_solver: Any = None

    @property
    def iterations(self) -> int:
        return self.program.iterations if self.program else 0

    def reset(self, level: float | None = None) -> None:
        """Before a new solve with the same program: zero the iteration count and set the
        margin level (robust mode)."""
        self.level = level
        if self.program is not None:
            self.program.iterations, self.program.last = 0, ""
            self.program.level = level

    def get(self) -> _Elastic:
        if self.program is None:
            exact = (None if self.exact_solver is None
                     else self.exact_solver.get_function("nlp_jac_g"))
            self.program = _Elastic(self.c, self.nlp, self.bounds, self.options,
                                    self.hessian, exact)
            self.program.level = self.level
        return self.program

    def exact_slack(self, x: np.ndarray, report: Any) -> float:
        """0 if every group holds at ``x`` (checked without building the elastic program)."""
        return 0.0 if not _violations(self.c, report(x)) else np.inf


def _elastic_jacobian(exact: Any, rows: np.ndarray, slack_of: np.ndarray, n_hard: int,
                      above: np.ndarray, below: np.ndarray, n_slack: int) -> Any:
    """``jac_g`` of the elastic program (rows ``rows`` of the exact program, the soft ones
    with a slack of coefficient -1 above and +1 below) from the exact solver's own
    ``exact``: the same values and sparsity CasADi would generate, so the same iterates,
    without differentiating the constraints again."""
    nx = exact.size1_in(0)
    x, p = ca.MX.sym("x", nx + n_slack), ca.MX.sym("p", exact.size1_in(1))
    g, jac = exact(x[:nx], p)
    soft = np.r_[above, below].astype(int)
    sign = ca.DM.triplet(list(range(n_hard, len(rows))), [int(j) for j in slack_of[soft]],
                         np.r_[-np.ones(len(above)), np.ones(len(below))].tolist(),
                         len(rows), n_slack)
    rows_ = [int(r) for r in rows]
    g_el = g[rows_] + ca.mtimes(sign, x[nx:])
    return ca.Function("elastic_jac_g", [x, p], [g_el, ca.horzcat(jac[rows_, :], sign)],
                       ["x", "p"], ["g", "jac_g_x"])


def _bound_excess(g: Any, lb: np.ndarray, ub: np.ndarray) -> Any:
    """How far each row of ``g`` lies beyond its bounds ``[lb, ub]``: positive outside,
    negative inside, -inf where both bounds are infinite."""
    return ca.fmax(g - ca.DM(ub), ca.DM(lb) - g)


class _Elastic:
    """The elastic twin of the NLP: every row of the geometry and stability groups gets a
    slack (kinematics stay hard). Built once; solved whole or one keyframe at a time."""

    def __init__(self, c: Compiler, nlp: dict, bounds: dict, options: SolveOptions,
                 hessian: _Hessian, exact_jacobian: Any = None):
        self.c = c
        g = nlp["g"]
        kind = c.row_kinds()
        keyframe = c.row_keyframes()
        lb = np.asarray(bounds["lbg"], float).reshape(-1)
        ub = np.asarray(bounds["ubg"], float).reshape(-1)
        soft = kind != "kinematics"
        # one slack per soft row (a group of spheres gives way sphere by sphere); a soft row
        # becomes e - s <= ub and / or e + s >= lb, a kinematic row stays lb <= e <= ub
        slack_of = np.cumsum(soft) - 1
        self.n = n = int(soft.sum())
        self.weights = np.array([ELASTIC_WEIGHT[k] for k in kind[soft]], float)
        svec = ca.SX.sym("s", n)
        hard = np.flatnonzero(~soft)
        above = np.flatnonzero(soft & np.isfinite(ub))
        below = np.flatnonzero(soft & np.isfinite(lb))
        rows = np.concatenate([hard, above, below]).astype(int)

        def pick(m: Any, idx: np.ndarray) -> Any:
            return m[idx.tolist()] if len(idx) else ca.SX(0, 1)

        program_g = ca.vertcat(pick(g, hard), pick(g, above) - pick(svec, slack_of[above]),
                               pick(g, below) + pick(svec, slack_of[below]))
        f = (ca.dot(ca.DM(self.weights), svec) if n else 0) + ELASTIC_F_SCALE * nlp["f"]
        program = {"x": ca.vertcat(nlp["x"], svec), "f": f, "g": program_g}
        if "p" in nlp:
            program["p"] = nlp["p"]
        self.level: float | None = None  # the margin parameter's value (robust mode)
        # the elastic program starts far from feasibility more often: twice the iterations
        self.hess_lag = hessian.elastic(rows, n, ELASTIC_F_SCALE)
        jacobian = None if exact_jacobian is None else _elastic_jacobian(
            exact_jacobian, rows, slack_of, len(hard), above, below, n)
        self.solver = _ipopt(program, options, max_iter=2 * options.max_iter,
                             hessian=self.hess_lag, jacobian=jacobian)
        self.lbx, self.ubx = bounds["lbx"], bounds["ubx"]
        self.lbg = np.concatenate([lb[hard], np.full(len(above), -np.inf), lb[below]])
        self.ubg = np.concatenate([ub[hard], ub[above], np.full(len(below), np.inf)])
        self.row_k = keyframe[rows]
        self.block_k = c.variable_keyframes()
        # how far each soft row exceeds its bounds (an infinite bound never binds)
        g_soft = pick(g, np.flatnonzero(soft))
        excess = _bound_excess(g_soft, lb[soft], ub[soft])
        inputs = [nlp["x"], nlp["p"]] if "p" in nlp else [nlp["x"]]
        self._residual = ca.Function("soft", inputs, [excess if n else ca.SX(0, 1)])
        self.iterations = 0
        self.last = ""
        self.succeeded = False  # whether the last solve converged

    def residual(self, x: np.ndarray) -> Any:
        return _AtLevel(self._residual, self.level)(x)

    def total_slack(self, x: np.ndarray) -> float:
        """Weighted slack the point ``x`` needs (0 iff every soft group holds)."""
        if not self.n:
            return 0.0
        excess = np.maximum(np.array(self.residual(x)).reshape(-1), 0.0)
        return float(self.weights @ excess)

    def solve(self, x0: np.ndarray, keyframe: int | None = None) -> tuple[np.ndarray, float]:
        """Minimise the weighted slack from ``x0`` (one keyframe free, or all)."""
        free = np.ones_like(self.lbx, bool) if keyframe is None else self.block_k == keyframe
        rows = np.ones_like(self.lbg, bool) if keyframe is None else self.row_k == keyframe
        if not free.any():
            return x0, self.total_slack(x0)
        s0 = np.maximum(np.array(self.residual(x0)).reshape(-1), 0.0) if self.n else np.zeros(0)
        sol = _AtLevel(self.solver, self.level)(
            x0=np.concatenate([x0, s0 + 1e-3]),
            lbx=np.concatenate([np.where(free, self.lbx, x0), np.zeros(self.n)]),
            ubx=np.concatenate([np.where(free, self.ubx, x0), np.full(self.n, np.inf)]),
            lbg=np.where(rows, self.lbg, -np.inf), ubg=np.where(rows, self.ubg, np.inf))
        stats = self.solver.stats()
        self.iterations += int(stats.get("iter_count", 0))
        self.last = f"{stats.get('iter_count')} iterations, {stats.get('return_status')}"
        self.succeeded = bool(stats.get("success", False))
        x = np.clip(np.array(sol["x"]).reshape(-1)[: len(x0)], self.lbx, self.ubx)
        return x, self.total_slack(x)

    def reasons(self, x: np.ndarray, report: Any) -> list[Violation]:
        """The violated groups at an elastic optimum, then the binding stability groups of the
        same keyframes (the other side of the conflict)."""
        values = np.array(report(x)).reshape(-1)
        out = list(_violations(self.c, values))
        frames = {v.keyframe for v in out}
        for grp, v in zip(self.c.groups, values, strict=True):
            if (grp.kind == "stability" and grp.keyframe in frames and grp.limit > 0
                    and grp.limit * 0.98 <= v <= grp.limit * (1 + 1e-5)):
                out.append(Violation(grp.label, grp.keyframe, grp.action, float(v),
                                     grp.limit, "binding"))
        return out


#: Tolerances when judging a constraint group at a returned point.
TOLERANCE = {"geometry": 1e-5, "kinematics": 1e-5, "stability": 1e-5, "limits": 1e-6,
             "binding": 1e-5}


def _violations(c: Compiler, values: Any) -> list[Violation]:
    values = np.array(values).reshape(-1)
    out = []
    for grp, v in zip(c.groups, values, strict=True):
        tol = TOLERANCE[grp.kind] * max(1.0, abs(grp.limit))
        if not np.isfinite(v) or v > grp.limit + tol:
            out.append(Violation(grp.label, grp.keyframe, grp.action, float(v), grp.limit,
                                 grp.kind))
    out.sort(key=lambda vi: -(vi.value - vi.limit))
    return out
