"""Numeric collision checking of a scene with coal (re-verification of plan keyframes).

:class:`SceneCollisionChecker` builds coal collision geometry for a
:class:`~lgpforce.problem.Problem` once, then :meth:`SceneCollisionChecker.check` places it at
one keyframe (robot configurations, object poses, vise openings) and returns every pair of
bodies that penetrate deeper than a tolerance, with the penetration depth.

Bodies and their names
    ``"<robot>/<link>"``   one link of a robot (e.g. ``"left/panda_link5"``), made of the
                           geometries of the Pinocchio collision model attached to that link;
    ``"object/<name>"``    an object (``coal.Cylinder`` or ``coal.Box``; object frames sit at the
                           centre of the bottom face, so the centred coal shape is offset by half
                           the height along the object's z);
    ``"surface/<name>"``   a table or mat: a box whose top face is at ``centre.z``, ``thickness``
                           deep, ``size`` footprint, rotated by ``yaw``;
    ``"vise/<name>"``      a vise: two jaw boxes and a pedestal under its floor (see
                           :func:`vise_boxes`).

    Patterns (used in ``allowed`` and :meth:`SceneCollisionChecker.distance`) are body names or
    ``"robot/<robot>"`` for every link of a robot.

Geometry
    Robot meshes are replaced by their convex hulls (``BVHModel.buildConvexRepresentation``). The
    Panda collision meshes of example-robot-data are convex already (hull volume = mesh volume),
    so this is exact for the Panda and conservative for other robots; it gives coal's GJK/EPA a
    true penetration depth (mesh-mesh tests only see intersecting triangles).

Depth
    coal 3.0.3 reports ``Contact.penetration_depth`` as a *signed distance* (negative when the
    shapes overlap). :attr:`Collision.depth` is its negation: the penetration depth in metres,
    always ``> tolerance``. The collision request uses ``security_margin = -tolerance`` so coal
    itself reports only pairs that are deeper than the tolerance; contacts within the tolerance
    (an object standing on the table, a grasp pad touching an object) are never reported.

Pairs that are never checked (the exclusion rules)
    * two geometries of the same body, and two environment bodies (surfaces and vises: the
      static furniture of the scene, e.g. a mat lying on its table);
    * within one robot: geometries rigidly attached to the same joint (link7, hand and the locked
      fingers of the Panda) and every link pair that the robot's SRDF disables
      (``panda_description/srdf/panda.srdf`` for the Panda: adjacent links and pairs that can
      never collide within the joint limits), applied with ``pinocchio.removeCollisionPairs``. A
      robot without an SRDF next to its URDF (``<stem>.srdf`` or ``../srdf/<stem>.srdf``) has
      instead the links on consecutive joints (adjacent through one joint) excluded;
    * the links of a robot that do not move (``panda_link0``, on the universe joint) against
      the surface it stands on (:meth:`SceneCollisionChecker.standing_surface`: of the surfaces
      whose footprint contains the base and whose top is within 1 cm of the base height, the
      nearest in height). Against any other surface or body the base link is checked;
    * the pairs of ``allowed`` in the call to :meth:`~SceneCollisionChecker.check`. What an object
      rests on or is attached to at a keyframe is the caller's business: :func:`resting_pairs`
      builds those pairs from the problem file or from a keyframe's support relation.
"""

from __future__ import annotations

import itertools
import math
import pathlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from lgpforce.problem import Box, Cylinder, Object, Problem, Vise, rpy_to_matrix, world_pose
from lgpforce.robots import load_arm_with_collision, robot_urdf

__all__ = [
    "NEUTRAL_Q",
    "Collision",
    "SceneCollisionChecker",
    "body_name",
    "resting_pairs",
    "vise_boxes",
]

#: The planner's neutral Panda configuration (the SRDF "default" state, rounded).
NEUTRAL_Q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])

#: Categories of non-robot bodies; a robot may not use one of these (or "robot") as its name.
CATEGORIES = ("object", "surface", "vise")

#: A robot stands on a surface whose top is within this height of its base [m].
STANDING_TOLERANCE = 0.01
#: Robot configurations whose geometry placements a checker keeps (then it starts again).
PLACEMENT_MEMO = 4096

#: Vise jaw thickness along the closing (y) axis [m] and minimum jaw length along x [m].
VISE_JAW_THICKNESS = 0.02
VISE_MIN_JAW_LENGTH = 0.06
#: Pedestal thickness under the vise floor when no surface lies below it [m].
VISE_PEDESTAL_THICKNESS = 0.02


#: One keyframe to check (:meth:`SceneCollisionChecker.check_many`): robot configurations,
#: object poses, allowed pairs and vise openings, as :meth:`SceneCollisionChecker.check` takes
#: them.
KeyframeQuery = tuple[Mapping[str, np.ndarray] | None, Mapping[str, np.ndarray] | None,
                      Iterable[Iterable[str]], Mapping[str, float] | None]


@dataclass(frozen=True)
class Collision:
    """One unexpected contact between two bodies.

    ``a`` and ``b`` are body names (``"left/panda_link5"``, ``"object/bottle"``,
    ``"surface/table"``, ``"vise/vise"``), ``a`` the one built first (robots in problem order,
    then objects, surfaces, vises). ``depth`` is the penetration depth in metres (> tolerance),
    the largest over the geometries that make up the two bodies.
    """

    a: str
    b: str
    depth: float

    def __str__(self) -> str:
        return f"{self.a} <-> {self.b}: {1000 * self.depth:.1f} mm deep"


@dataclass
class _Geom:
    body: int  # index into SceneCollisionChecker.bodies
    shape: coal.CollisionGeometry
    aabb_centre: np.ndarray  # local AABB of the shape in its own frame
    aabb_half: np.ndarray
    offset: np.ndarray  # 4x4 placement of the shape in its owner's frame (objects, vises)


@dataclass
class _RobotGeometry:
    name: str
    base: np.ndarray  # 4x4 world pose of the base
    model: pin.Model
    data: pin.Data
    gmodel: pin.GeometryModel
    gdata: pin.GeometryData
    first_geom: int  # index of its first geometry in SceneCollisionChecker._geoms
    home: np.ndarray


def body_name(problem: Problem, name: str) -> str:
    """The body (or robot pattern) name of a problem entity: ``bottle`` -> ``object/bottle``.

    Surfaces, vises and objects get their category prefix; a robot name gives the pattern
    ``robot/<name>`` (all its links). Names that already contain a ``/`` are returned as is.
    """
    if "/" in name:
        return name
    if any(r.name == name for r in problem.robots):
        return f"robot/{name}"
    if any(o.name == name for o in problem.objects):
        return f"object/{name}"
    if any(s.name == name for s in problem.surfaces):
        return f"surface/{name}"
    if any(v.name == name for v in problem.vises):
        return f"vise/{name}"
    raise ValueError(f"unknown name {name!r}: expected a robot, object, surface or vise of "
                     f"problem {problem.name!r}")


def resting_pairs(problem: Problem, supports: Mapping[str, str] | None = None
                  ) -> set[frozenset[str]]:
    """Allowed pairs for objects touching what holds them: each object with its support.

    ``supports`` maps an object name to what it rests on, is attached to or is held by at a
    keyframe: a surface, vise, object or robot name (a robot gives ``robot/<robot>``). Objects
    not in ``supports`` use the problem's initial relation (``on`` or ``attached.to``); an empty
    string gives an object no allowed support (e.g. while it is carried in free space).
    """
    supports = dict(supports or {})
    pairs: set[frozenset[str]] = set()
    for obj in problem.objects:
        if obj.name in supports:
            support = supports[obj.name]
        elif obj.attached is not None:
            support = obj.attached.to
        else:
            support = obj.on or ""
        if support:
            pairs.add(frozenset((f"object/{obj.name}", body_name(problem, support))))
    return pairs


def jaw_width(obj: Object, rotation: np.ndarray, vise: Vise) -> float:
    """Width of ``obj`` (world rotation ``rotation``) across the jaws of ``vise``: the gap at
    which the closed vise clamps it."""
    if isinstance(obj.shape, Cylinder):
        return 2 * obj.shape.radius
    y = rpy_to_matrix(0.0, 0.0, vise.yaw)[:, 1]
    return float(np.abs(np.asarray(rotation, float).T @ y) @ np.array(obj.shape.size))


def vise_boxes(problem: Problem, vise: Vise, opening: float
               ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The boxes of a vise at a jaw gap ``opening`` [m]: ``(part, size (3,), world pose 4x4)``.

    Dimensions chosen from the :class:`~lgpforce.problem.Vise` fields: the jaws are
    ``max(4 * jaw.pad_radius, 6 cm)`` long along the vise x axis, 2 cm thick along y (the closing
    axis, rotated by ``yaw``), ``jaw_height`` tall from the floor (``centre.z - jaw_height / 2``)
    up, with their inner faces ``opening / 2`` either side of ``centre``. The pedestal is a box
    under the floor spanning both jaws at the widest opening; it reaches down to the highest
    surface top below the vise centre (or is 2 cm thick when there is none), and is left out
    when the floor lies on that surface.
    """
    if not (0.0 <= opening <= vise.max_opening + 1e-9):
        raise ValueError(f"vise {vise.name!r}: opening {opening} outside [0, {vise.max_opening}]")
    R = rpy_to_matrix(0.0, 0.0, vise.yaw)
    centre = np.array(vise.centre, dtype=float)
    floor = centre[2] - vise.jaw_height / 2
    length = max(4 * vise.jaw.pad_radius, VISE_MIN_JAW_LENGTH)
    t = VISE_JAW_THICKNESS

    def pose(local: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre + R @ local
        return T

    boxes = []
    for part, sign in (("jaw+y", 1.0), ("jaw-y", -1.0)):
        boxes.append((part, np.array([length, t, vise.jaw_height]),
                      pose(np.array([0.0, sign * (opening / 2 + t / 2), 0.0]))))
    below = [s.centre[2] for s in problem.surfaces
             if s.centre[2] <= floor + 1e-9 and _in_footprint(s, centre)]
    bottom = max(below) if below else floor - VISE_PEDESTAL_THICKNESS
    depth = floor - bottom
    if depth > 1e-6:
        boxes.append(("pedestal", np.array([length, vise.max_opening + 2 * t, depth]),
                      pose(np.array([0.0, 0.0, -vise.jaw_height / 2 - depth / 2]))))
    return boxes


def _in_footprint(surface, point: np.ndarray, margin: float = 1e-9) -> bool:
    local = rpy_to_matrix(0, 0, surface.yaw).T @ (np.asarray(point[:3]) - np.array(surface.centre))
    return bool(np.all(np.abs(local[:2]) <= np.array(surface.size) / 2 + margin))


def _find_srdf(urdf: pathlib.Path) -> pathlib.Path | None:
    for cand in (urdf.with_suffix(".srdf"), urdf.parent.parent / "srdf" / f"{urdf.stem}.srdf"):
        if cand.is_file():
            return cand
    return None


def _local_aabb(shape: coal.CollisionGeometry) -> tuple[np.ndarray, np.ndarray]:
    shape.computeLocalAABB()
    lo = np.array(shape.aabb_local.min_, dtype=float)
    hi = np.array(shape.aabb_local.max_, dtype=float)
    return (lo + hi) / 2, (hi - lo) / 2


def _transform(T: np.ndarray) -> coal.Transform3s:
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


class SceneCollisionChecker:
    """Coal collision geometry of a problem's scene, checked keyframe by keyframe.

    The geometry is built once in the constructor; :meth:`check` only places it. ``tolerance``
    [m] is the deepest penetration that is still taken as touching (not reported).
    """

    def __init__(self, problem: Problem, tolerance: float = 1e-3):
        if not (math.isfinite(tolerance) and tolerance >= 0.0):
            raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
        self.problem = problem
        self.tolerance = float(tolerance)
        self.bodies: list[str] = []
        self._body_index: dict[str, int] = {}
        self._geoms: list[_Geom] = []
        self._robots: list[_RobotGeometry] = []
        self._robot_bodies: dict[str, list[int]] = {}  # robot name -> its body indices
        self._object_geom: dict[str, int] = {}
        self._surface_geom: dict[str, int] = {}
        self._vise_geoms: dict[str, list[int]] = {}
        self._keep: list[tuple[int, int]] = []  # robot self pairs (global geometry indices)
        self._static: set[int] = set()  # geometries that never move (furniture, robot roots)

        for robot in problem.robots:
            self._add_robot(robot)
        for obj in problem.objects:
            if isinstance(obj.shape, Box):
                shape = coal.Box(*obj.shape.size)
                h = obj.shape.size[2]
            else:
                shape = coal.Cylinder(obj.shape.radius, obj.shape.height)
                h = obj.shape.height
            offset = np.eye(4)
            offset[2, 3] = h / 2
            self._object_geom[obj.name] = self._add_geom(f"object/{obj.name}", shape, offset)
        for surf in problem.surfaces:
            T = np.eye(4)
            T[:3, :3] = rpy_to_matrix(0.0, 0.0, surf.yaw)
            T[:3, 3] = np.array(surf.centre) - np.array([0.0, 0.0, surf.thickness / 2])
            shape = coal.Box(surf.size[0], surf.size[1], surf.thickness)
            g = self._add_geom(f"surface/{surf.name}", shape, T)
            self._surface_geom[surf.name] = g
            self._static.add(g)
        for vise in problem.vises:
            ids = []
            # Pedestal and jaw sizes do not depend on the opening; only the jaw poses do.
            for _part, size, T in vise_boxes(problem, vise, vise.max_opening):
                ids.append(self._add_geom(f"vise/{vise.name}", coal.Box(*size), T))
            self._vise_geoms[vise.name] = ids
            self._static.update(ids)

        self._body_of = np.array([g.body for g in self._geoms], dtype=int)
        self._aabb_c = np.array([g.aabb_centre for g in self._geoms]).reshape(-1, 3)
        self._aabb_h = np.array([g.aabb_half for g in self._geoms]).reshape(-1, 3)
        self._pairs_i, self._pairs_j = self._candidate_pairs()
        self._request = coal.CollisionRequest()
        self._request.enable_contact = True
        self._request.num_max_contacts = 1
        self._request.security_margin = -self.tolerance
        # what a query recomputed each time from the (fixed) problem: objects at their
        # initial poses, vise jaws per opening, the allowed-pair masks, robot placements
        # per configuration
        self._initial: dict[str, np.ndarray] = {}
        self._jaws: dict[tuple[str, float], list[np.ndarray]] = {}
        self._placed: dict[tuple[str, bytes], np.ndarray] = {}
        self._allowed: dict[tuple, np.ndarray] = {}

    # --- construction -------------------------------------------------------------------

    def _add_body(self, name: str) -> int:
        if name not in self._body_index:
            self._body_index[name] = len(self.bodies)
            self.bodies.append(name)
        return self._body_index[name]

    def _add_geom(self, body: str, shape: coal.CollisionGeometry,
                  offset: np.ndarray | None = None) -> int:
        centre, half = _local_aabb(shape)
        self._geoms.append(_Geom(self._add_body(body), shape, centre, half,
                                 np.eye(4) if offset is None else offset))
        return len(self._geoms) - 1

    def _add_robot(self, robot) -> None:
        if robot.name in (*CATEGORIES, "robot"):
            raise ValueError(f"robot name {robot.name!r} clashes with a body category: rename it")
        model, gmodel = load_arm_with_collision(robot.model, robot.finger_opening)
        first = len(self._geoms)
        bodies: list[int] = []
        for go in gmodel.geometryObjects:
            link = model.frames[go.parentFrame].name
            shape = go.geometry
            if isinstance(shape, coal.BVHModelBase):
                shape.buildConvexRepresentation(False)
                shape = shape.convex
            g = self._add_geom(f"{robot.name}/{link}", shape)
            if go.parentJoint == 0:
                self._static.add(g)
            if self._geoms[g].body not in bodies:
                bodies.append(self._geoms[g].body)
        self._robot_bodies[robot.name] = bodies

        # Self-collision pairs: pinocchio's all-pairs (distinct joints) minus the SRDF.
        gmodel.addAllCollisionPairs()
        srdf = _find_srdf(robot_urdf(robot.model))
        if srdf is not None:
            pin.removeCollisionPairs(model, gmodel, str(srdf))
        for pair in gmodel.collisionPairs:
            a, b = int(pair.first), int(pair.second)
            ja = gmodel.geometryObjects[a].parentJoint
            jb = gmodel.geometryObjects[b].parentJoint
            if srdf is None and (model.parents[ja] == jb or model.parents[jb] == ja):
                continue  # no SRDF: links on consecutive joints count as adjacent
            self._keep.append((first + a, first + b))

        home = np.array(robot.home if robot.home is not None else NEUTRAL_Q, dtype=float)
        self._robots.append(_RobotGeometry(robot.name, robot.base.matrix(), model,
                                           model.createData(), gmodel, pin.GeometryData(gmodel),
                                           first, home))

    def _candidate_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Geometry pairs that check() may test, before the AABB and ``allowed`` filters."""
        n = len(self._geoms)
        robot_of = np.full(n, -1)
        for r, rg in enumerate(self._robots):
            robot_of[rg.first_geom:rg.first_geom + rg.gmodel.ngeoms] = r
        keep_self = {tuple(sorted(p)) for p in self._keep}
        env = set(self._static) - {g for g in range(n) if robot_of[g] >= 0}
        standing: set[tuple[int, int]] = set()
        for r, rg in enumerate(self._robots):
            surf = self.standing_surface(rg.name)
            if surf is None:
                continue
            s = self._surface_geom[surf]
            for g in self._static:
                if robot_of[g] == r:
                    standing.add((min(g, s), max(g, s)))
        pi, pj = [], []
        for i, j in itertools.combinations(range(n), 2):
            if self._body_of[i] == self._body_of[j] or (i in env and j in env):
                continue
            if robot_of[i] >= 0 and robot_of[i] == robot_of[j] and (i, j) not in keep_self:
                continue
            if (i, j) in standing:
                continue
            pi.append(i)
            pj.append(j)
        return np.array(pi, dtype=int), np.array(pj, dtype=int)

    def standing_surface(self, robot: str) -> str | None:
        """The surface a robot stands on: of the surfaces whose footprint contains its base and
        whose top is within 1 cm of the base height, the one nearest in height (None if none)."""
        base = self.problem.robot(robot).base.matrix()[:3, 3]
        near = [(abs(s.centre[2] - base[2]), s.name) for s in self.problem.surfaces
                if abs(s.centre[2] - base[2]) <= STANDING_TOLERANCE and _in_footprint(s, base)]
        return min(near)[1] if near else None

    # --- naming -------------------------------------------------------------------------

    def resolve(self, pattern: str) -> set[str]:
        """Body names matched by a pattern: a body name, or ``robot/<robot>`` (all its links)."""
        if pattern in self._body_index:
            return {pattern}
        if pattern.startswith("robot/") and pattern[6:] in self._robot_bodies:
            return {self.bodies[b] for b in self._robot_bodies[pattern[6:]]}
        raise ValueError(f"unknown body {pattern!r}: expected one of 'robot/<robot>' "
                         f"({', '.join(self._robot_bodies)}) or a body name such as "
                         f"{', '.join(self.bodies[-3:])}")

    def _resolve_ids(self, pattern: str) -> list[int]:
        return sorted(self._body_index[b] for b in self.resolve(pattern))

    # --- placement ----------------------------------------------------------------------

    def _place(self, configurations: Mapping[str, np.ndarray] | None,
               object_poses: Mapping[str, np.ndarray] | None,
               vise_openings: Mapping[str, float] | None) -> np.ndarray:
        """World placements (n, 4, 4) of every geometry at a keyframe."""
        configurations = dict(configurations or {})
        object_poses = dict(object_poses or {})
        vise_openings = dict(vise_openings or {})
        for what, given, known in (("robot", configurations, {r.name for r in self._robots}),
                                   ("object", object_poses, set(self._object_geom)),
                                   ("vise", vise_openings, set(self._vise_geoms))):
            unknown = set(given) - known
            if unknown:
                raise ValueError(f"unknown {what} name(s) {sorted(unknown)}: expected one of "
                                 f"{sorted(known)}")
        T = np.empty((len(self._geoms), 4, 4))
        for rg in self._robots:
            q = np.asarray(configurations.get(rg.name, rg.home), dtype=float)
            if q.shape != (rg.model.nq,):
                raise ValueError(f"robot {rg.name!r}: expected a configuration of shape "
                                 f"({rg.model.nq},), got {q.shape}")
            block = self._robot_placements(rg, q)
            T[rg.first_geom:rg.first_geom + len(block)] = block
        for name, g in self._object_geom.items():
            pose = object_poses.get(name)
            if pose is None:
                if name not in self._initial:
                    self._initial[name] = world_pose(self.problem, name) @ self._geoms[g].offset
                T[g] = self._initial[name]
                continue
            pose = np.asarray(pose, float)
            if pose.shape != (4, 4):
                raise ValueError(f"object {name!r}: expected a 4x4 pose, got shape {pose.shape}")
            T[g] = pose @ self._geoms[g].offset
        for g in self._surface_geom.values():
            T[g] = self._geoms[g].offset
        for vise in self.problem.vises:
            opening = vise_openings.get(vise.name)
            key = (vise.name, None if opening is None else float(opening))
            if key not in self._jaws:
                if len(self._jaws) > 256:
                    self._jaws.clear()
                gap = self._default_opening(vise) if opening is None else float(opening)
                self._jaws[key] = [pose for _part, _size, pose
                                   in vise_boxes(self.problem, vise, gap)]
            for g, pose in zip(self._vise_geoms[vise.name], self._jaws[key], strict=True):
                T[g] = pose
        return T

    def _robot_placements(self, rg: _RobotGeometry, q: np.ndarray) -> np.ndarray:
        """World placements (k, 4, 4) of a robot's geometries at ``q``, computed once per
        configuration (a dense path check places every still robot at every sample)."""
        key = (rg.name, q.tobytes())
        block = self._placed.get(key)
        if block is None:
            if len(self._placed) > PLACEMENT_MEMO:
                self._placed.clear()
            pin.updateGeometryPlacements(rg.model, rg.data, rg.gmodel, rg.gdata, q)
            block = rg.base @ np.array([oMg.homogeneous for oMg in rg.gdata.oMg]
                                       ).reshape(-1, 4, 4)
            block.flags.writeable = False
            self._placed[key] = block
        return block

    def _default_opening(self, vise: Vise) -> float:
        """Initial jaw gap: open, or closed on the object resting in it (0 if none)."""
        if not vise.closed:
            return vise.max_opening
        widths = [jaw_width(obj, world_pose(self.problem, obj.name)[:3, :3], vise)
                  for obj in self.problem.objects if obj.on == vise.name]
        return min(max(widths, default=0.0), vise.max_opening)

    # --- queries ------------------------------------------------------------------------

    def check(self, configurations: Mapping[str, np.ndarray] | None = None,
              object_poses: Mapping[str, np.ndarray] | None = None,
              allowed: Iterable[Iterable[str]] = frozenset(),
              vise_openings: Mapping[str, float] | None = None) -> list[Collision]:
        """Every pair of bodies penetrating deeper than ``tolerance`` at one keyframe.

        ``configurations`` maps a robot name to its joint vector (robots left out are at their
        ``home``, default :data:`NEUTRAL_Q`); ``object_poses`` maps an object name to its 4x4
        world pose (objects left out are at their initial pose from the problem file);
        ``vise_openings`` maps a vise name to its jaw gap [m] (default: fully open, or closed on
        the object it initially holds when the vise is ``closed``). ``allowed`` holds pairs of
        patterns (body names or ``robot/<robot>``) whose contacts are expected, e.g.
        ``{frozenset({"object/bottle", "robot/left"})}`` (a one-element set such as
        ``frozenset({"robot/left"})`` allows contacts within that pattern, here the arm's
        self-collisions). Unknown names raise ``ValueError``.
        Returns the collisions sorted by decreasing depth, one per body pair (the deepest of
        its geometry pairs); the exclusion rules are in the module docstring.
        """
        return self.check_many([(configurations, object_poses, allowed, vise_openings)])[0]

    def check_many(self, queries: Iterable[KeyframeQuery]) -> list[list[Collision]]:
        """:meth:`check` for many keyframes (a dense path check's samples), each a
        ``(configurations, object_poses, allowed, vise_openings)`` tuple: the same answers,
        one list per query, with the bounding-box test of every sample done at once."""
        queries = list(queries)
        if not queries:
            return []
        T = np.stack([self._place(q, p, v) for q, p, _a, v in queries])
        overlap = self._aabb_overlap(T)
        exempt: dict[int, np.ndarray] = {}  # per allowed-pairs object of this batch
        out = []
        for k, (_q, _p, allowed, _v) in enumerate(queries):
            mask = overlap[k]
            if allowed:
                if id(allowed) not in exempt:
                    exempt[id(allowed)] = ~self._allowed_mask(allowed)
                mask = mask & exempt[id(allowed)]
            out.append(self._collisions(T[k], mask))
        return out

    def _collisions(self, T: np.ndarray, mask: np.ndarray) -> list[Collision]:
        """The collisions of :meth:`check` under placements ``T`` among the candidate
        geometry pairs ``mask`` selects (bounding boxes overlapping, contact not allowed)."""
        i, j = self._pairs_i[mask], self._pairs_j[mask]
        tfs: dict[int, coal.Transform3s] = {}
        deepest: dict[tuple[int, int], float] = {}
        result = coal.CollisionResult()
        for gi, gj in zip(i.tolist(), j.tolist(), strict=True):
            for g in (gi, gj):
                if g not in tfs:
                    tfs[g] = _transform(T[g])
            result.clear()
            if coal.collide(self._geoms[gi].shape, tfs[gi], self._geoms[gj].shape, tfs[gj],
                            self._request, result):
                depth = -float(result.getContact(0).penetration_depth)
                if depth > self.tolerance:
                    key = (int(self._body_of[gi]), int(self._body_of[gj]))
                    deepest[key] = max(depth, deepest.get(key, 0.0))
        found = [Collision(self.bodies[a], self.bodies[b], d) for (a, b), d in deepest.items()]
        return sorted(found, key=lambda c: (-c.depth, c.a, c.b))

    def _allowed_mask(self, allowed: Iterable[Iterable[str]]) -> np.ndarray:
        """Which candidate geometry pairs ``allowed`` (see :meth:`check`) exempts."""
        allowed = list(allowed)
        pairs = [tuple(pair) for pair in allowed]
        key = tuple(sorted(tuple(sorted(p)) for p in pairs))
        if key not in self._allowed:
            if len(self._allowed) > 256:
                self._allowed.clear()
            ok = np.zeros((len(self.bodies), len(self.bodies)), dtype=bool)
            for pair, names in zip(allowed, pairs, strict=True):
                names = list(names)
                if len(names) == 1:
                    names = names * 2
                if len(names) != 2:
                    raise ValueError(f"allowed pair {pair!r}: expected two names")
                a, b = self._resolve_ids(names[0]), self._resolve_ids(names[1])
                ok[np.ix_(a, b)] = True
                ok[np.ix_(b, a)] = True
            self._allowed[key] = ok[self._body_of[self._pairs_i], self._body_of[self._pairs_j]]
        return self._allowed[key]

    def distance(self, a: str, b: str, configurations: Mapping[str, np.ndarray] | None = None,
                 object_poses: Mapping[str, np.ndarray] | None = None,
                 vise_openings: Mapping[str, float] | None = None) -> float:
        """Signed distance [m] between two bodies or patterns (negative = penetration depth).

        ``a`` and ``b`` are body names or ``robot/<robot>``; the result is the minimum over all
        their geometry pairs (exclusion rules do not apply). The keyframe arguments are as in
        :meth:`check`.
        """
        T = self._place(configurations, object_poses, vise_openings)
        ga = [g for g in range(len(self._geoms)) if self._body_of[g] in set(self._resolve_ids(a))]
        gb = [g for g in range(len(self._geoms)) if self._body_of[g] in set(self._resolve_ids(b))]
        if set(ga) & set(gb):
            raise ValueError(f"{a!r} and {b!r} share bodies: expected two distinct bodies")
        request = coal.DistanceRequest()
        request.enable_signed_distance = True
        best = math.inf
        for gi, gj in itertools.product(ga, gb):
            result = coal.DistanceResult()
            d = coal.distance(self._geoms[gi].shape, _transform(T[gi]),
                              self._geoms[gj].shape, _transform(T[gj]), request, result)
            best = min(best, float(d))
        return best

    def _aabb_overlap(self, T: np.ndarray) -> np.ndarray:
        """World AABB overlap test of the candidate geometry pairs under placements ``T``
        (``(..., n, 4, 4)``, leading axes for several keyframes): ``(..., pairs)``."""
        R = T[..., :3, :3]
        centre = np.einsum("...nab,nb->...na", R, self._aabb_c) + T[..., :3, 3]
        half = np.einsum("...nab,nb->...na", np.abs(R), self._aabb_h)
        i, j = self._pairs_i, self._pairs_j
        gap = np.abs(centre[..., i, :] - centre[..., j, :]) - half[..., i, :] - half[..., j, :]
        return np.all(gap <= 0.0, axis=-1)


_CHECKERS: dict[str, SceneCollisionChecker] = {}


def checker_for(problem: Problem) -> SceneCollisionChecker:
    """The collision checker of a problem, built once (loading the meshes takes ~1 s) and
    shared by every check: its queries place the geometry from their arguments alone (what it
    keeps, robot placements per configuration among it, depends on nothing else)."""
    key = problem.model_dump_json()
    if key not in _CHECKERS:
        if len(_CHECKERS) > 8:
            _CHECKERS.clear()
        _CHECKERS[key] = SceneCollisionChecker(problem)
    return _CHECKERS[key]

