"""Problem files: load, validate and type a task description.

A problem file is YAML data (format documented in ``docs/problem-format.md``).
:func:`load_problem` returns a :class:`Problem`; anything wrong with the file
raises :class:`ProblemError` whose message names the file, the field path and
what was expected. Field-level checks (types, ranges, unknown keys) come from
pydantic; cross-references (goal objects, supports, attachments) and geometric
consistency (an object said to rest on a surface actually touching it) are
checked here after parsing.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

FORMAT_VERSION = 1
SUPPORT_TOLERANCE = 1e-3  # m: how far an object resting on a support may float or sink

Domain = Literal["bottle", "nut", "cutting"]
ObjectKind = Literal[
    "bottle", "cap", "nut", "bolt", "beam", "weight", "knife", "pusher", "spanner",
    "vegetable", "block",
]
GraspFamily = Literal["side", "top"]

NonNeg = Annotated[float, Field(ge=0.0)]
Positive = Annotated[float, Field(gt=0.0)]
Friction = Annotated[float, Field(ge=0.0, le=3.0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
Wrench = Annotated[list[float], Field(min_length=6, max_length=6)]


class Strict(BaseModel):
    """Base for every section: unknown keys are errors, numbers stay numbers."""

    # strict: YAML `true` or "0.5" (a quoted string) is not silently taken as a number.
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Pose(Strict):
    """A rigid placement: translation ``xyz`` [m] and roll-pitch-yaw ``rpy`` [rad]."""

    xyz: Vec3
    rpy: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])

    @field_validator("xyz", "rpy")
    @classmethod
    def _finite(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("expected finite numbers")
        return v

    def rotation(self) -> np.ndarray:
        """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll)."""
        return rpy_to_matrix(*self.rpy)

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform."""
        T = np.eye(4)
        T[:3, :3] = self.rotation()
        T[:3, 3] = self.xyz
        return T


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix of roll-pitch-yaw angles (URDF convention, Rz Ry Rx)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


class PadContact(Strict):
    """Friction pads of a parallel-jaw grasp or vise: normal force per pad, pad radius, mu."""

    normal_force: Positive
    pad_radius: Positive
    mu: Friction


class RobotContact(Strict):
    """A robot surface used to push (fingertips, palm): a circular patch."""

    radius: Positive
    mu: Friction
    frame: str = "panda_hand"
    offset: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])


class Robot(Strict):
    """One arm: the model it is built from and where it stands."""

    name: str = Field(min_length=1)
    model: str = "panda"
    base: Pose
    finger_opening: Annotated[float, Field(ge=0.0, le=0.04)] = 0.04
    end_effector: str = "panda_hand"
    torque_limits: list[Positive] | None = None
    home: list[float] | None = None
    grasp: PadContact
    contacts: dict[Literal["fingertips", "palm"], RobotContact] = Field(default_factory=dict)


class Cylinder(Strict):
    type: Literal["cylinder"]
    radius: Positive
    height: Positive


class Box(Strict):
    type: Literal["box"]
    size: Annotated[list[Positive], Field(min_length=3, max_length=3)]


Shape = Annotated[Cylinder | Box, Field(discriminator="type")]


class Handle(Strict):
    """The graspable part of a tool, along the object's ``axis`` from ``start`` to ``end`` [m]."""

    axis: Literal["x", "z"] = "x"
    start: float
    end: float
    width: Positive = 0.025


class Tip(Strict):
    """Where a tool acts: a point in the object frame and the patch radius there."""

    point: Vec3
    radius: Positive = 0.01
    mu: Friction = 0.5


class Attachment(Strict):
    """An object rigidly part of another (a cap on its bottle, a bolt in its beam)."""

    to: str
    pose: Pose


class Object(Strict):
    """A rigid object. Its frame is at the centre of its bottom face, z up."""

    name: str = Field(min_length=1)
    kind: ObjectKind
    shape: Shape
    mass: NonNeg
    com: Vec3 | None = None
    pose: Pose | None = None
    on: str | None = None
    attached: Attachment | None = None
    grasps: list[GraspFamily] = Field(default_factory=list)
    handle: Handle | None = None
    tip: Tip | None = None
    movable: bool = True

    def centre_of_mass(self) -> np.ndarray:
        """Centre of mass in the object frame (default: the geometric centre)."""
        if self.com is not None:
            return np.array(self.com, dtype=float)
        return np.array([0.0, 0.0, 0.5 * shape_height(self.shape)])


def shape_height(shape: Cylinder | Box) -> float:
    """Extent of a shape along its z axis [m]."""
    return shape.height if isinstance(shape, Cylinder) else shape.size[2]


class Surface(Strict):
    """A horizontal support (table, mat). ``centre`` is the centre of its top face."""

    name: str = Field(min_length=1)
    kind: Literal["table", "mat"]
    centre: Vec3
    size: Annotated[list[Positive], Field(min_length=2, max_length=2)]
    thickness: Positive = 0.01
    yaw: float = 0.0
    mu: Friction


class Vise(Strict):
    """A table-mounted gripper. ``centre`` is the point midway between its jaws."""

    name: str = Field(min_length=1)
    centre: Vec3
    yaw: float = 0.0
    jaw: PadContact
    max_opening: Positive = 0.1
    jaw_height: Positive = 0.04
    closed: bool = False


class Operation(Strict):
    """A task wrench [fx, fy, fz, tx, ty, tz] in N and N*m, expressed in ``object``'s frame."""

    object: str
    wrench: Wrench
    point: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])


class Task(Strict):
    """What to achieve: goal facts and the forceful operations they need."""

    goal: Annotated[list[str], Field(min_length=1)]
    operations: dict[str, Operation]
    forbid: list[str] = Field(default_factory=list)


class Uncertainty(Strict):
    """Perturbation model for robustness (paper appendix)."""

    friction: NonNeg = 0.1
    wrench_scale: Vec2 = Field(default_factory=lambda: [0.5, 1.5])
    frame_offset_grasp: NonNeg = 0.005
    frame_offset_other: NonNeg = 0.010
    samples: Annotated[int, Field(ge=100, le=1_000_000)] = 2000


class Problem(Strict):
    """A whole problem file, typed."""

    format: Literal[1]
    name: str = Field(min_length=1)
    domain: Domain
    description: str = ""
    gravity: Positive = 9.81
    robots: Annotated[list[Robot], Field(min_length=1)]
    surfaces: Annotated[list[Surface], Field(min_length=1)]
    vises: list[Vise] = Field(default_factory=list)
    objects: Annotated[list[Object], Field(min_length=1)]
    task: Task
    uncertainty: Uncertainty = Field(default_factory=Uncertainty)
    source: str = ""

    def object(self, name: str) -> Object:
        """The object called ``name`` (KeyError if none)."""
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(name)

    def surface(self, name: str) -> Surface:
        for surf in self.surfaces:
            if surf.name == name:
                return surf
        raise KeyError(name)

    def robot(self, name: str) -> Robot:
        for robot in self.robots:
            if robot.name == name:
                return robot
        raise KeyError(name)


# --- domain vocabulary ---------------------------------------------------------------------

#: Goal predicates per domain: name -> kinds of its arguments.
GOAL_PREDICATES: dict[str, dict[str, tuple[str, ...]]] = {
    "bottle": {"Uncapped": ("cap", "bottle"), "Twisted": ("cap",)},
    "nut": {"Twisted": ("nut",)},
    "cutting": {"Sliced": ("vegetable",)},
}
#: Forceful operations each domain's task must define.
REQUIRED_OPERATIONS: dict[str, tuple[str, ...]] = {
    "bottle": ("push_twist",),
    "nut": ("twist",),
    "cutting": ("press", "slice"),
}


class ProblemError(Exception):
    """A problem file that cannot be used; the message names file, field and expectation."""

    def __init__(self, path: str | Path, issues: list[tuple[str, str]]):
        self.path = str(path)
        self.issues = issues
        lines = [f"{self.path}: {field}: {what}" if field else f"{self.path}: {what}"
                 for field, what in issues]
        super().__init__("\n".join(lines))


def _loc_to_path(loc: tuple[int | str, ...], data: object) -> str:
    """Turn a pydantic location into ``robots[0].grasp.mu``, naming list items when possible."""
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        elif item in ("cylinder", "box") and parts:
            continue  # discriminated-union tag, not a field the user wrote
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts)


def _describe(err: dict) -> str:
    """A 'what was expected' sentence for one pydantic error."""
    kind = err["type"]
    ctx = err.get("ctx", {}) or {}
    got = err.get("input")
    shown = "" if kind in ("missing",) else f", got {got!r}"
    if isinstance(got, dict | list) and len(repr(got)) > 60:
        shown = f", got a {type(got).__name__}"
    if kind == "missing":
        return "required field is missing"
    if kind == "extra_forbidden":
        return "unknown field (check the spelling; see docs/problem-format.md)"
    if kind in ("greater_than_equal", "greater_than", "less_than_equal", "less_than"):
        bounds = {"greater_than_equal": ">=", "greater_than": ">", "less_than_equal": "<=",
                  "less_than": "<"}[kind]
        limit = next(iter(ctx.values())) if ctx else "?"
        limit = f"{limit:g}" if isinstance(limit, float | int) else limit
        return f"expected a number {bounds} {limit}{shown}"
    if kind in ("float_type", "float_parsing", "int_type", "int_parsing"):
        return f"expected a number{shown}"
    if kind in ("too_short", "too_long"):
        most = "at least" if kind == "too_short" else "at most"
        limit = ctx.get("min_length" if kind == "too_short" else "max_length", "?")
        count = ctx.get("actual_length")
        return f"expected {most} {limit} values" + (f", got {count}" if count is not None
                                                    else shown)
    if kind == "literal_error":
        return f"expected {ctx.get('expected', 'one of the allowed values')}{shown}"
    if kind in ("list_type",):
        return f"expected a list{shown}"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"expected a mapping of fields{shown}"
    if kind in ("string_type",):
        return f"expected a text string{shown}"
    if kind in ("bool_type", "bool_parsing"):
        return f"expected true or false{shown}"
    if kind == "union_tag_not_found":
        return "expected a 'type' field: cylinder or box"
    if kind == "union_tag_invalid":
        return f"expected type cylinder or box, got {ctx.get('tag')!r}"
    return f"{err['msg']}{shown}"


#: libyaml's parser when PyYAML was built with it (about 8x faster than the pure-Python one)
_SafeLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _DuplicateKey(yaml.constructor.ConstructorError):
    """A mapping names the same key twice (YAML would keep the last one silently)."""


class _Loader(_SafeLoader):  # type: ignore[misc, valid-type]
    """YAML 1.2 booleans: only true/false. YAML 1.1 would read the key ``on:`` as True. A key
    given twice in one mapping is an error, not the last one winning."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        lines: dict[object, int] = {}
        for key_node, _value in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # ``<<: *anchor``: its keys may be overridden here
            key = self.construct_object(key_node, deep=deep)
            try:
                first = lines.setdefault(key, key_node.start_mark.line)
            except TypeError:  # an unhashable key: the constructor names it
                break
            if first != key_node.start_mark.line:
                raise _DuplicateKey(None, None, f"key {key!r} given twice (lines {first + 1} "
                                    f"and {key_node.start_mark.line + 1})", key_node.start_mark)
        return super().construct_mapping(node, deep)


_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:bool"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"),
    list("tTfF"))


def _read_yaml(path: Path) -> object:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProblemError(path, [("", "file not found")]) from None
    except IsADirectoryError:
        raise ProblemError(path, [("", "expected a file, got a directory")]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(path, [("", f"cannot read the file ({exc})")]) from None
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except _DuplicateKey as exc:
        raise ProblemError(path, [("", f"{exc.problem}: remove one")]) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ProblemError(path, [("", f"YAML syntax error{where}: {problem}")]) from None


def parse_problem(data: object, path: str | Path = "<problem>") -> Problem:
    """Validate already-parsed YAML data into a :class:`Problem`."""
    if not isinstance(data, dict):
        raise ProblemError(path, [("", "expected a mapping of top-level fields (format, name, "
                                       f"domain, robots, ...), got {type(data).__name__}")])
    try:
        problem = Problem.model_validate(data)
    except ValidationError as exc:
        issues = [(_loc_to_path(e["loc"], data), _describe(e)) for e in exc.errors()]
        raise ProblemError(path, issues) from None
    issues = _cross_check(problem)
    if issues:
        raise ProblemError(path, issues)
    return problem


def load_problem(path: str | Path) -> Problem:
    """Load and validate a problem file; raise :class:`ProblemError` on any defect."""
    path = Path(path)
    problem = parse_problem(_read_yaml(path), path)
    robots = []
    for i, robot in enumerate(problem.robots):
        if robot.model.endswith(".urdf"):
            urdf = (path.parent / robot.model).resolve()
            if not urdf.is_file():
                raise ProblemError(path, [(f"robots[{i}].model", f"URDF file {robot.model!r} "
                                           f"not found (looked at {urdf})")])
            robot = robot.model_copy(update={"model": str(urdf)})
        robots.append(robot)
    return problem.model_copy(update={"source": str(path), "robots": robots})


# --- cross-reference and geometry checks -----------------------------------------------------


def _cross_check(p: Problem) -> list[tuple[str, str]]:
    issues: list[tuple[str, str]] = []
    names: dict[str, str] = {}
    for section, items in (("robots", p.robots), ("surfaces", p.surfaces), ("vises", p.vises),
                           ("objects", p.objects)):
        for i, item in enumerate(items):
            if item.name in names:
                issues.append((f"{section}[{i}].name",
                               f"name {item.name!r} is already used by {names[item.name]}"))
            names.setdefault(item.name, f"{section}[{i}]")

    from lgpforce.robots import ROBOT_MODELS  # deferred: pinocchio is only needed here

    objects = {o.name: o for o in p.objects}
    supports = {s.name for s in p.surfaces} | {v.name for v in p.vises} | set(objects)

    for i, robot in enumerate(p.robots):
        where = f"robots[{i}]"
        if robot.model not in ROBOT_MODELS and not robot.model.endswith(".urdf"):
            issues.append((f"{where}.model", f"unknown robot model {robot.model!r}: expected "
                           f"one of {', '.join(sorted(ROBOT_MODELS))} or a path to a .urdf file"))
        if robot.torque_limits is not None and len(robot.torque_limits) != 7:
            issues.append((f"{where}.torque_limits",
                           "expected 7 values (one per arm joint), got "
                           f"{len(robot.torque_limits)}"))
        if robot.home is not None and len(robot.home) != 7:
            issues.append((f"{where}.home", f"expected 7 joint angles, got {len(robot.home)}"))

    for i, obj in enumerate(p.objects):
        where = f"objects[{i}]"
        placed = [k for k in ("pose", "attached") if getattr(obj, k) is not None]
        if len(placed) != 1:
            issues.append((where, "expected exactly one of 'pose' (with 'on') or 'attached'"))
            continue
        if obj.pose is not None:
            if obj.on is None:
                issues.append((f"{where}.on", "required with 'pose': the surface, vise or "
                               "object this one rests on"))
            elif obj.on not in supports or obj.on == obj.name:
                issues.append((f"{where}.on", f"unknown support {obj.on!r}: expected one of "
                               f"{', '.join(sorted(supports - {obj.name}))}"))
        if obj.attached is not None:
            if obj.on is not None:
                issues.append((f"{where}.on", "not allowed together with 'attached'"))
            if obj.attached.to not in objects or obj.attached.to == obj.name:
                issues.append((f"{where}.attached.to", f"unknown object {obj.attached.to!r}"))
        if obj.handle is not None and not obj.handle.start < obj.handle.end:
            issues.append((f"{where}.handle", "expected start < end"))
        if obj.kind in ("knife", "pusher", "spanner"):
            for field in ("handle", "tip"):
                if getattr(obj, field) is None:
                    issues.append((f"{where}.{field}", f"a {obj.kind} needs a {field}"))
        if obj.com is not None and not _inside(obj.shape, np.array(obj.com)):
            issues.append((f"{where}.com", f"centre of mass {obj.com} lies outside the shape"))
        if obj.tip is not None and not _inside(obj.shape, np.array(obj.tip.point)):
            issues.append((f"{where}.tip.point", f"{obj.tip.point} lies outside the shape"))
        if obj.handle is not None:
            axis = 0 if obj.handle.axis == "x" else 2
            for end in ("start", "end"):
                point = np.zeros(3)
                point[axis] = getattr(obj.handle, end)
                if axis == 2 or isinstance(obj.shape, Box):
                    if not _inside(obj.shape, point):
                        issues.append((f"{where}.handle.{end}",
                                       f"{point[axis]} m along {obj.handle.axis} lies outside "
                                       "the shape"))
    issues += _attachment_cycles(p)
    if not issues:
        issues += _support_geometry(p)
    issues += _task_checks(p, objects)
    return issues


def _inside(shape: Cylinder | Box, point: np.ndarray) -> bool:
    if isinstance(shape, Cylinder):
        return bool(np.hypot(point[0], point[1]) <= shape.radius + 1e-9
                    and -1e-9 <= point[2] <= shape.height + 1e-9)
    half = np.array(shape.size[:2]) / 2
    return bool(np.all(np.abs(point[:2]) <= half + 1e-9) and -1e-9 <= point[2] <= shape.size[2])


def _attachment_cycles(p: Problem) -> list[tuple[str, str]]:
    parent = {o.name: o.attached.to for o in p.objects if o.attached is not None}
    for i, obj in enumerate(p.objects):
        seen, cur = {obj.name}, obj.name
        while cur in parent:
            cur = parent[cur]
            if cur in seen:
                return [(f"objects[{i}].attached.to", f"attachment cycle through {cur!r}")]
            seen.add(cur)
    return []


def root_object(p: Problem, name: str) -> str:
    """The object at the root of ``name``'s attachment chain (a cap's bottle, a nut's beam)."""
    obj = p.object(name)
    while obj.attached is not None:
        obj = p.object(obj.attached.to)
    return obj.name


def world_pose(p: Problem, name: str) -> np.ndarray:
    """World placement (4x4) of an object, following attachments."""
    obj = p.object(name)
    if obj.attached is not None:
        return world_pose(p, obj.attached.to) @ obj.attached.pose.matrix()
    assert obj.pose is not None
    return obj.pose.matrix()


def support_height(p: Problem, support: str) -> float:
    """World height [m] of the top of a support (surface top, vise jaw bottom, object top)."""
    for s in p.surfaces:
        if s.name == support:
            return s.centre[2]
    for v in p.vises:
        if v.name == support:
            return v.centre[2] - v.jaw_height / 2
    obj = p.object(support)
    return float(world_pose(p, support)[2, 3] + shape_height(obj.shape))


def _support_geometry(p: Problem) -> list[tuple[str, str]]:
    issues = []
    for i, obj in enumerate(p.objects):
        if obj.pose is None or obj.on is None:
            continue
        T = obj.pose.matrix()
        if abs(T[2, 2] - 1.0) > 1e-6:
            issues.append((f"objects[{i}].pose.rpy", "an object resting on a support must stand "
                           "upright (roll = pitch = 0)"))
            continue
        top = support_height(p, obj.on)
        if abs(T[2, 3] - top) > SUPPORT_TOLERANCE:
            issues.append((f"objects[{i}].pose.xyz", f"z = {T[2, 3]:.4f} m but the top of "
                           f"{obj.on!r} is at {top:.4f} m: the bottom of {obj.name!r} must rest "
                           "on it"))
            continue
        surf = next((s for s in p.surfaces if s.name == obj.on), None)
        if surf is not None:
            local = rpy_to_matrix(0, 0, surf.yaw).T @ (T[:3, 3] - np.array(surf.centre))
            if np.any(np.abs(local[:2]) > np.array(surf.size) / 2):
                issues.append((f"objects[{i}].pose.xyz",
                               f"({T[0, 3]:.3f}, {T[1, 3]:.3f}) is outside the footprint of "
                               f"{surf.name!r}"))
    for j, surf in enumerate(p.surfaces):
        if surf.kind == "mat":
            below = [s for s in p.surfaces if s.kind == "table"
                     and abs(s.centre[2] + surf.thickness - surf.centre[2]) <= SUPPORT_TOLERANCE]
            if not below:
                issues.append((f"surfaces[{j}].centre", "a mat must lie on a table: expected "
                               "its top z = table top + mat thickness"))
    return issues


def _task_checks(p: Problem, objects: dict[str, Object]) -> list[tuple[str, str]]:
    issues = []
    preds = GOAL_PREDICATES[p.domain]
    for i, fact in enumerate(p.task.goal):
        words = fact.split()
        if not words or words[0] not in preds:
            issues.append((f"task.goal[{i}]", f"unknown goal {fact!r} for domain {p.domain}: "
                           "expected one of " + ", ".join(
                               f"'{k} {' '.join('<' + a + '>' for a in v)}'"
                               for k, v in preds.items())))
            continue
        kinds = preds[words[0]]
        args = words[1:]
        if len(args) != len(kinds):
            issues.append((f"task.goal[{i}]", f"{words[0]} takes {len(kinds)} argument(s) "
                           f"({', '.join(kinds)}), got {len(args)}"))
            continue
        for arg, kind in zip(args, kinds, strict=True):
            if arg not in objects:
                issues.append((f"task.goal[{i}]", f"unknown object {arg!r}"))
            elif objects[arg].kind != kind:
                issues.append((f"task.goal[{i}]", f"{arg!r} is a {objects[arg].kind}, "
                               f"expected a {kind}"))
    for name in REQUIRED_OPERATIONS[p.domain]:
        if name not in p.task.operations:
            issues.append((f"task.operations.{name}", f"required for the {p.domain} domain"))
    for name, op in p.task.operations.items():
        if op.object not in objects:
            issues.append((f"task.operations.{name}.object", f"unknown object {op.object!r}"))
        if not all(math.isfinite(x) for x in op.wrench):
            issues.append((f"task.operations.{name}.wrench", "expected finite numbers"))
    if p.task.forbid:
        from lgpforce.logic import load_domain  # deferred: the symbolic layer, only here

        actions = load_domain(p.domain).actions
        for i, name in enumerate(p.task.forbid):
            if name not in actions:
                issues.append((f"task.forbid[{i}]", f"unknown action {name!r} for domain "
                               f"{p.domain}: expected one of {', '.join(sorted(actions))}"))
    return issues
