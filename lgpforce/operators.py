"""Operators: the constraint builder of every symbolic action, registered by name.

A builder receives the :class:`~lgpforce.nlp.Compiler` and the action; it checks the
action's symbolic preconditions against the compiler's geometric state (raising
:class:`~lgpforce.nlp.CompileError`), declares the keyframe's variables, its kinematic and
geometric constraints and the joints of every forceful kinematic chain, and applies the
action's effects. Pieces are shared across domains the way the reference paper's
"modeling effort" section describes: a grasp, a push contact, a wrench exerted through a
tool, and fixturing of the acted-on object by whatever the scene provides.

Register your own with :func:`register_operator`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from lgpforce import mechanics as mech
from lgpforce.collision import jaw_width
from lgpforce.nlp import CompileError, Compiler, ForcefulOperation, Held, Load, Resting
from lgpforce.scene import Cylinder, footprint_discs, height
from lgpforce.skeleton import Action, Signature
from lgpforce.spatial import rot_z

ALL_DOMAINS = ("bottle", "nut", "cutting")
MAX_EXTRA_FORCE = 300.0  # N: upper bound of an extra downward push (the chain binds first)
MAX_LATERAL_FORCE = 100.0  # N: lateral force a bolt may take while its nut is twisted

Builder = Callable[[Compiler, Action], None]


@dataclass(frozen=True)
class Operator:
    """A symbolic action with its signature and constraint builder."""

    name: str
    signature: Signature
    builder: Builder
    domains: frozenset[str]
    doc: str = ""


_REGISTRY: dict[str, dict[str, Operator]] = {d: {} for d in ALL_DOMAINS}


def register_operator(name: str, params: Iterable[str], builder: Builder,
                      domains: Iterable[str] = ALL_DOMAINS, optional: Iterable[str] = (),
                      doc: str = "", replace: bool = False) -> Operator:
    """Register an operator ``name(params...)`` built by ``builder`` in ``domains``; raises
    ``ValueError`` (nothing registered) for a bad name, kind, domain or builder, or a name a
    domain has already (unless ``replace``)."""
    from lgpforce.skeleton import ARG_KINDS

    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"operator name: expected an identifier such as 'lift', got {name!r}")
    lists = {"params": params, "optional": optional, "domains": domains}
    for what, value in lists.items():
        if isinstance(value, str):
            raise ValueError(f"operator {name!r}: {what}: expected a list of names, got the "
                             f"text {value!r} (write [{value!r}])")
    params, optional, domains = tuple(params), tuple(optional), tuple(domains)
    for kind in params + optional:
        if kind not in ARG_KINDS:
            raise ValueError(f"operator {name!r}: unknown argument kind {kind!r}: expected one "
                             f"of {', '.join(ARG_KINDS)}")
    for d in domains:
        if d not in ALL_DOMAINS:
            raise ValueError(f"operator {name!r}: unknown domain {d!r}: expected one of "
                             f"{', '.join(ALL_DOMAINS)}")
    if not callable(builder):
        raise ValueError(f"operator {name!r}: the builder must be callable (compiler, action "
                         f"arguments...), got {type(builder).__name__}")
    taken = [d for d in domains if name in _REGISTRY.get(d, {})]
    if taken and not replace:
        raise ValueError(f"operator {name!r} already registered for domain {taken[0]} (give "
                         "replace=True to override it)")
    op = Operator(name, Signature(params, optional), builder, frozenset(domains),
                  doc or (builder.__doc__ or "").strip().split("\n")[0])
    for d in domains:
        _REGISTRY.setdefault(d, {})[name] = op
    return op


def operators(domain: str) -> dict[str, Operator]:
    """Every operator available in ``domain``."""
    return dict(_REGISTRY.get(domain, {}))


def operator(domain: str, name: str) -> Operator | None:
    return _REGISTRY.get(domain, {}).get(name)


# --- shared helpers -------------------------------------------------------------------------


def _fail(c: Compiler, message: str) -> CompileError:
    return CompileError(f"action {c.k} ({c.action}): {message}")


def _need_kind(c: Compiler, name: str, *kinds: str) -> None:
    kind = c.scene.object(name).kind
    if kind not in kinds:
        raise _fail(c, f"{name} is a {kind}, expected a {' or '.join(kinds)}")


def _hand_empty(c: Compiler, robot: str) -> None:
    rs = c.robots[robot]
    if rs.holding is not None:
        raise _fail(c, f"{robot} is holding {rs.holding}")
    if rs.pressing:
        raise _fail(c, f"{robot} is pressing {rs.pressing[0][0]}")


def _holding(c: Compiler, robot: str, obj: str) -> Held:
    st = c.state[obj]
    if not isinstance(st, Held) or st.robot != robot:
        raise _fail(c, f"{robot} is not holding {obj}")
    return st


def _family(c: Compiler, obj: str, given: str | None) -> str:
    allowed = c.scene.object(obj).grasps
    if given is not None:
        return given
    if len(allowed) == 1:
        return allowed[0]
    if not allowed:
        raise _fail(c, f"{obj} has no grasps")
    raise _fail(c, f"{obj} can be grasped {' or '.join(allowed)}: name one as the last "
                   "argument")


def _axis_down(c: Compiler, R: ca.SX, label: str, sign: float = -1.0) -> None:
    """Frame z axis along ``sign`` * world z (yaw free)."""
    c.equal(f"{label} axis vertical", ca.vertcat(R[0, 2], R[1, 2]))
    c.add(f"{label} axis sign", sign * R[2, 2], 0.9, np.inf, "kinematics")


#: Contact frame with y pointing down (into an object pressed from above), x = world x.
PRESS_FRAME = ca.DM([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _exerted(c: Compiler, op: ForcefulOperation, frame: tuple, wrench: np.ndarray,
             extra_down: ca.SX | None = None, lateral: ca.SX | None = None) -> Load:
    """World wrench exerted on the acted object: task wrench + optional extra push/lateral."""
    local = ca.DM(wrench)
    if extra_down is not None:
        local = local + ca.vertcat(0, 0, -extra_down, 0, 0, 0)
        op.decision["extra_down_force"] = extra_down
    if lateral is not None:
        local = local + ca.vertcat(lateral[0], lateral[1], 0, 0, 0, 0)
        op.decision["lateral_force"] = lateral
    op.exerted_local = local
    op.exerted = mech.transform_wrench_ca(frame[0], frame[1], local)
    return c.exerted_load(op)


def _tool_guess(c: Compiler, robot: str, tool: str, tip_target: ca.SX,
                yaw: float | None = None) -> None:
    """IK start for a keyframe where a held, upright tool puts its tip on ``tip_target``."""
    st = c.state[tool]
    t = c.scene.object(tool)
    R_now = np.array(c.guess(c.pose(tool)[0]))
    heading = float(np.arctan2(R_now[1, 0], R_now[0, 0])) if yaw is None else yaw
    R_tool = rot_z(heading)
    p_tool = np.array(c.guess(tip_target)).reshape(3) - R_tool @ np.array(t.tip.point)
    R_g, p_g = st.grasp.pose(c.guess(st.params).reshape(-1))
    c.ik_guess(robot, (ca.DM(R_tool @ R_g), ca.DM(R_tool @ p_g + p_tool)))


def _tool_on(c: Compiler, robot: str, tool: str, target: ca.SX, label: str) -> None:
    """A new keyframe where the held tool stands upright (its heading a variable) with its
    tip on ``target``."""
    t = c.scene.object(tool)
    R_now = np.array(c.guess(c.pose(tool)[0]))
    c.move(robot)
    _tool_guess(c, robot, tool, target)
    heading = c.var(f"heading_{tool}", 1, -2 * np.pi, 2 * np.pi,
                    float(np.arctan2(R_now[1, 0], R_now[0, 0])))
    R = rot_z(heading)
    c.pin(tool, (R, target - R @ ca.DM(t.tip.point)), label)


# --- kinematic operators --------------------------------------------------------------------


def pick(c: Compiler, a: Action) -> None:
    """Grasp an object resting somewhere; it then follows the hand rigidly."""
    robot, obj = a.args[0], a.args[1]
    _hand_empty(c, robot)
    o = c.scene.object(obj)
    st = c.state[obj]
    if not o.movable:
        raise _fail(c, f"{obj} is not movable")
    if not isinstance(st, Resting):
        raise _fail(c, f"{obj} is not resting anywhere ({type(st).__name__.lower()})")
    if obj in c.vise_closed.values():
        raise _fail(c, f"{obj} is clamped in a closed vise")
    family = _family(c, obj, a.args[2] if len(a.args) > 2 else None)
    c.move(robot)
    fam, params = c.new_grasp(robot, obj, family)
    c.hand_clear_of(robot, set(c.assembly(obj)), f"{robot} picking {obj}")
    c.state[obj] = Held(robot, fam, params, on=st.support)
    c.robots[robot].holding = obj
    # until the hand moves the object stays where it rests (the reach constraint says so):
    # its pose, and everything attached to it, free of the arm's joints
    c.pinned[obj] = (c.robots[robot].q, st.pose)


def _support_frame(c: Compiler, obj: str, support: str) -> tuple:
    """Placement frame on ``support`` and bounds of (x, y, yaw) in it."""
    o = c.scene.object(obj)
    centres, rad = footprint_discs(o)
    reach = float(np.max(np.abs(centres))) + rad if len(centres) else rad
    for s in c.problem.surfaces:
        if s.name == support:
            hx, hy = s.size[0] / 2 - reach, s.size[1] / 2 - reach
            if hx < 0 or hy < 0:
                raise _fail(c, f"{obj} does not fit on {support}")
            R = ca.DM(rot_z(s.yaw))
            return R, ca.DM(s.centre), (-hx, -hy, -np.pi), (hx, hy, np.pi)
    for v in c.problem.vises:
        if v.name == support:
            if c.vise_closed[v.name] is not None:
                raise _fail(c, f"vise {v.name} is closed")
            width = jaw_width(o, rot_z(v.yaw), v)  # a box goes in aligned with the jaws
            if width > v.max_opening:
                raise _fail(c, f"{obj} is {width * 100:.1f} cm wide; vise {v.name} opens "
                               f"{v.max_opening * 100:.1f} cm")
            floor = ca.DM([v.centre[0], v.centre[1], v.centre[2] - v.jaw_height / 2])
            yaw = np.pi if isinstance(o.shape, Cylinder) else 0.0
            return ca.DM(rot_z(v.yaw)), floor, (0.0, 0.0, -yaw), (0.0, 0.0, yaw)
    if support == obj:
        raise _fail(c, f"{obj} cannot be placed on itself")
    base = c.scene.object(support)
    if not isinstance(c.state[support], Resting):
        raise _fail(c, f"{support} is not resting anywhere, nothing can be placed on it")
    R, p = c.pose(support)
    top = R @ ca.DM([0.0, 0.0, height(base)]) + p
    if isinstance(base.shape, Cylinder):
        hx = hy = base.shape.radius / np.sqrt(2)
    else:
        hx, hy = base.shape.size[0] / 2, base.shape.size[1] / 2
    return R, top, (-hx, -hy, -np.pi), (hx, hy, np.pi)


def _free_spot(c: Compiler, obj: str, R_s: ca.DM, p_s: ca.DM, lo: tuple, hi: tuple,
               robot: str) -> list[float]:
    """A placement guess (x, y in the support frame): the candidate farthest from every other
    object, within comfortable reach (0.35-0.7 m) of the robot's base."""
    if hi[0] <= lo[0] and hi[1] <= lo[1]:
        return [lo[0], lo[1]]
    R, p = np.array(R_s), np.array(p_s).reshape(3)
    base = c.scene.robots[robot].base[:3, 3]
    others = [np.array(c.guess(c.pose(o)[1])).reshape(3) for o in c.state if o != obj]
    rng = np.random.default_rng(c.k * 7919 + len(obj))
    xy = rng.uniform(lo[:2], hi[:2], size=(200, 2))  # the candidates
    world = xy @ R[:, :2].T + p
    reach = np.linalg.norm(world[:, :2] - base[:2], axis=1)
    clearance = (np.min(np.linalg.norm(world[:, None, :2] - np.array(others)[None, :, :2],
                                       axis=2), axis=1) if others else np.ones(len(xy)))
    score = (np.minimum(clearance, 0.25) - 2.0 * np.maximum(0.0, reach - 0.7)
             - 2.0 * np.maximum(0.0, 0.35 - reach))
    best = int(np.argmax(score))  # the first best
    return [float(xy[best, 0]), float(xy[best, 1])]


def place(c: Compiler, a: Action) -> None:
    """Put a held object down upright on a surface, into a vise or on another object."""
    robot, obj, support = a.args
    st = _holding(c, robot, obj)
    R_s, p_s, lo, hi = _support_frame(c, obj, support)
    init = _free_spot(c, obj, R_s, p_s, lo, hi, robot)
    # start from the yaw that turns the hand the least
    R_grasp = c.guess(st.grasp.pose(st.params)[0])
    R_sup, at = np.array(R_s), np.array(p_s).reshape(3)
    yaws = np.linspace(lo[2], hi[2], 16) if hi[2] > lo[2] else np.array([lo[2]])
    turns = c.hand_turn(robot, np.array([R_sup @ rot_z(y) @ R_grasp for y in yaws]),
                        np.tile(at, (len(yaws), 1)))
    init.append(float(yaws[int(np.argmin(turns))]))
    xyyaw = c.var(f"place_{obj}", 3, lo, hi, init)
    R_o = R_s @ rot_z(xyyaw[2])
    p_o = R_s @ ca.vertcat(xyyaw[0], xyyaw[1], 0) + p_s
    c.move(robot)
    R_g, p_g = st.grasp.pose(st.params)
    c.reach(robot, (R_o @ R_g, R_o @ p_g + p_o), f"{robot} placing {obj} on {support}")
    ignore = set(c.assembly(obj)) | {support}
    c.apart(obj, (R_o, p_o), ignore, f"{obj} placed on {support}")
    c.hand_clear_of(robot, ignore, f"{robot} placing {obj}")
    # the grasp carried the object here: its weight in the hand, at the arrival pose
    c.carry_chain(robot, obj)
    c.state[obj] = Resting(support, (R_o, p_o))
    c.robots[robot].holding = None


def close_vise(c: Compiler, a: Action) -> None:
    """Clamp the object resting in the vise between its jaws."""
    vise, obj = a.args
    st = c.state[obj]
    if not isinstance(st, Resting) or st.support != vise:
        raise _fail(c, f"{obj} is not in vise {vise}")
    if c.vise_closed[vise] is not None:
        raise _fail(c, f"vise {vise} is already closed")
    v = next(x for x in c.problem.vises if x.name == vise)
    if height(c.scene.object(obj)) < v.jaw_height / 2:
        raise _fail(c, f"{obj} is too low for the jaws of {vise}")
    c.vise_closed[vise] = obj


def open_vise(c: Compiler, a: Action) -> None:
    """Release the object clamped in the vise (it stays resting there)."""
    vise, obj = a.args
    if c.vise_closed[vise] != obj:
        raise _fail(c, f"vise {vise} is not clamping {obj}")
    c.vise_closed[vise] = None


# --- making and breaking contact with a downward force ----------------------------------------


def _press(c: Compiler, a: Action, robot: str, point_frame: tuple, label: str, obj: str,
           contact: str) -> None:
    R, p = point_frame
    _axis_down(c, R, label)
    st = c.state[obj]
    if not isinstance(st, Resting):
        raise _fail(c, f"{obj} is not resting on anything to be pressed against")
    o = c.scene.object(obj)
    centres, rad = footprint_discs(o)
    span = float(np.max(np.abs(centres[:, 0]))) if len(centres) else 0.0
    xy = c.var(f"press_at_{obj}", 2, [-span, -0.005], [span, 0.005], 0.0)
    R_o, p_o = c.pose(obj)
    target = R_o @ ca.vertcat(xy[0], xy[1], height(o)) + p_o
    c.equal(f"{label} on top of {obj}", p - target)
    force = c.var(f"press_force_{obj}", 1, 1.0, MAX_EXTRA_FORCE, 20.0)
    c.robots[robot].pressing.append((obj, contact, force))
    c.robots[robot].press_points[(obj, contact)] = p
    press = c._press_wrench(robot, obj)
    if contact in c.state:  # a tool: the hand also holds the tool up
        press = press - c.gravity([contact])
    c.robot_joints(None, robot, press, f"{robot} pressing {obj}:")


def pushin_rcontact(c: Compiler, a: Action) -> None:
    """Press a robot contact (fingertips, palm) down on an object with a chosen force."""
    robot, contact, obj = a.args
    _hand_empty(c, robot)
    rc = next(r for r in c.problem.robots if r.name == robot).contacts.get(contact)
    if rc is None:
        raise _fail(c, f"{robot} has no {contact} contact in this problem")
    c.move(robot)
    frame = c.contact_frame(robot, contact)
    _press(c, a, robot, frame, f"{robot} {contact}", obj, contact)
    c.hand_clear_of(robot, set(c.assembly(obj)), f"{robot} pressing {obj}")


def pushin_tool(c: Compiler, a: Action) -> None:
    """Press a held tool's tip down on an object with a chosen force."""
    robot, tool, obj = a.args
    _holding(c, robot, tool)
    t = c.scene.object(tool)
    if t.tip is None:
        raise _fail(c, f"{tool} has no tip to press with")
    c.move(robot)
    R_t, p_t = c.pose(tool)
    tip = R_t @ ca.DM(t.tip.point) + p_t
    _press(c, a, robot, (R_t @ ca.DM(np.diag([1.0, -1.0, -1.0])), tip), f"{tool} tip", obj,
           tool)


def _pushout(c: Compiler, robot: str, obj: str, contact: str) -> None:
    rs = c.robots[robot]
    match = [x for x in rs.pressing if x[0] == obj and x[1] == contact]
    if not match:
        raise _fail(c, f"{robot} is not pressing {obj} with {contact}")
    rs.pressing.remove(match[0])
    c.move(robot)
    c.hand_clear_of(robot, {obj} | ({contact} if contact in c.state else set()),
                    f"{robot} leaving {obj}")


def pushout_rcontact(c: Compiler, a: Action) -> None:
    """Lift a robot contact off an object."""
    robot, contact, obj = a.args
    _pushout(c, robot, obj, contact)


def pushout_tool(c: Compiler, a: Action) -> None:
    """Lift a held tool's tip off an object."""
    robot, tool, obj = a.args
    _pushout(c, robot, obj, tool)


# --- bottle domain -----------------------------------------------------------------------------


def _cap_and_bottle(c: Compiler, cap: str, bottle: str) -> None:
    _need_kind(c, cap, "cap")
    _need_kind(c, bottle, "bottle")
    if c.scene.root(cap) != c.scene.root(bottle) or cap in c.twisted:
        raise _fail(c, f"{cap} is not a closed cap on {bottle}")


def _grasp_and_twist(c: Compiler, robot: str, obj: str, family: str, operation: str,
                     verb: str, ignore: set[str], extra_down: bool = False,
                     lateral: bool = False) -> None:
    """Grasp ``obj`` and exert the task's ``operation`` wrench through the grasp (with an
    extra downward push or a lateral force as decision variables), the object's root fixtured
    by whatever holds it."""
    c.move(robot)
    c.new_grasp(robot, obj, family)
    op, frame, w = c.operation(operation, obj)
    extra = c.var("extra_push", 1, 0.0, MAX_EXTRA_FORCE, 5.0) if extra_down else None
    side = c.var("lateral", 2, -MAX_LATERAL_FORCE, MAX_LATERAL_FORCE, 0.0) if lateral else None
    exerted = _exerted(c, op, frame, w, extra_down=extra, lateral=side)
    c.acting_robot(op, robot, exerted, obj, f"{robot} {verb} {obj}:")
    op.decision["fixturing"] = c.fixture(op, obj)
    c.hand_clear_of(robot, ignore, f"{robot} twisting {obj}")
    c.turn(op, robot, exerted, ignore, f"{robot} twisting {obj}")
    c.twisted.add(obj)


def grasp_twist(c: Compiler, a: Action) -> None:
    """Grasp the cap and push-twist it (extra downward push allowed)."""
    robot, cap, bottle = a.args[:3]
    _hand_empty(c, robot)
    _cap_and_bottle(c, cap, bottle)
    family = _family(c, cap, a.args[3] if len(a.args) > 3 else None)
    _grasp_and_twist(c, robot, cap, family, "push_twist", "push-twisting",
                     set(c.assembly(c.scene.root(cap))), extra_down=True)


def contact_twist(c: Compiler, a: Action) -> None:
    """Push-twist the cap through a robot contact (palm or fingertips) pressing on it."""
    robot, contact, cap, bottle = a.args
    _hand_empty(c, robot)
    _cap_and_bottle(c, cap, bottle)
    rc = next(r for r in c.problem.robots if r.name == robot).contacts.get(contact)
    if rc is None:
        raise _fail(c, f"{robot} has no {contact} contact in this problem")
    c.move(robot)
    R_c, p_c = c.contact_frame(robot, contact)
    op, frame, w = c.operation("push_twist", cap)
    c.ik_guess(robot, (PRESS_FRAME @ ca.DM([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), frame[1]),
               frame=rc.frame, offset=np.array(rc.offset), axis_only=True)
    _axis_down(c, R_c, f"{robot} {contact}")
    c.equal(f"{robot} {contact} on {cap}", p_c - frame[1])
    extra = c.var("extra_push", 1, 0.0, MAX_EXTRA_FORCE, 30.0)
    exerted = _exerted(c, op, frame, w, extra_down=extra)
    c.circular_joint(op, f"{robot} {contact}-{cap}", mech.JointKind.ROBOT_CONTACT,
                     (PRESS_FRAME, frame[1]), exerted, rc.mu, rc.radius, body=cap)
    c.acting_robot(op, robot, exerted, None, f"{robot} push-twisting {cap}:")
    op.decision["fixturing"] = c.fixture(op, cap)
    c.hand_clear_of(robot, set(c.assembly(c.scene.root(cap))), f"{robot} twisting {cap}")
    c.turn(op, robot, exerted, set(c.assembly(c.scene.root(cap))), f"{robot} twisting {cap}")
    c.twisted.add(cap)


def tool_twist_bottle(c: Compiler, a: Action) -> None:
    """Push-twist the cap through the tip of a held pusher tool."""
    robot, tool, cap, bottle = a.args
    _need_kind(c, tool, "pusher")
    _holding(c, robot, tool)
    _cap_and_bottle(c, cap, bottle)
    t = c.scene.object(tool)
    op, frame, w = c.operation("push_twist", cap)
    _tool_on(c, robot, tool, frame[1], f"{tool} tip on {cap}")
    extra = c.var("extra_push", 1, 0.0, MAX_EXTRA_FORCE, 30.0)
    exerted = _exerted(c, op, frame, w, extra_down=extra)
    c.circular_joint(op, f"{tool}-{cap}", mech.JointKind.ROBOT_CONTACT,
                     (PRESS_FRAME, frame[1]), exerted, t.tip.mu, t.tip.radius, body=cap)
    through_hand = exerted - c.gravity([tool])
    c.acting_robot(op, robot, through_hand, tool, f"{robot} push-twisting {cap}:")
    op.decision["fixturing"] = c.fixture(op, cap)
    ignore = {tool, *c.assembly(c.scene.root(cap))}
    c.hand_clear_of(robot, ignore, f"{robot} twisting {cap}")
    c.turn(op, robot, through_hand, ignore, f"{robot} twisting {cap}", tool=tool)
    c.twisted.add(cap)


def remove_cap(c: Compiler, a: Action) -> None:
    """Grasp the twisted cap and lift it off the bottle."""
    robot, cap, bottle = a.args[:3]
    _hand_empty(c, robot)
    _need_kind(c, cap, "cap")
    if cap not in c.twisted:
        raise _fail(c, f"{cap} has not been push-twisted yet")
    family = _family(c, cap, a.args[3] if len(a.args) > 3 else None)
    c.move(robot)
    fam, params = c.new_grasp(robot, cap, family)
    c.hand_clear_of(robot, set(c.assembly(c.scene.root(cap))), f"{robot} uncapping")
    c.state[cap] = Held(robot, fam, params)
    c.robots[robot].holding = cap


# --- nut domain --------------------------------------------------------------------------------


def _nut_and_bolt(c: Compiler, nut: str, bolt: str) -> None:
    _need_kind(c, nut, "nut")
    _need_kind(c, bolt, "bolt")
    if c.scene.root(nut) != c.scene.root(bolt):
        raise _fail(c, f"{nut} is not on {bolt}")


def hand_twist(c: Compiler, a: Action) -> None:
    """Grasp the nut and twist it (the bolt takes any lateral force)."""
    robot, nut, bolt = a.args[:3]
    _hand_empty(c, robot)
    _nut_and_bolt(c, nut, bolt)
    family = _family(c, nut, a.args[3] if len(a.args) > 3 else None)
    root = c.scene.root(nut)
    _grasp_and_twist(c, robot, nut, family, "twist", "twisting",
                     set(c.assembly(root)) - {root}, lateral=True)


def tool_twist_nut(c: Compiler, a: Action) -> None:
    """Twist the nut through a held spanner whose ring head sits on it."""
    robot, tool, nut, bolt = a.args
    _need_kind(c, tool, "spanner")
    _holding(c, robot, tool)
    _nut_and_bolt(c, nut, bolt)
    R_n, p_n = c.pose(nut)
    mid = R_n @ ca.DM([0.0, 0.0, height(c.scene.object(nut)) / 2]) + p_n
    _tool_on(c, robot, tool, mid, f"{tool} head on {nut}")
    R_t, p_t = c.pose(tool)
    op, frame, w = c.operation("twist", nut)
    lateral = c.var("lateral", 2, -MAX_LATERAL_FORCE, MAX_LATERAL_FORCE, 0.0)
    exerted = _exerted(c, op, frame, w, lateral=lateral)
    through_hand = exerted - c.gravity([tool])
    c.acting_robot(op, robot, through_hand, tool, f"{robot} twisting {nut}:")
    op.decision["fixturing"] = c.fixture(op, nut)
    root = c.scene.root(nut)
    c.apart(tool, (R_t, p_t), set(c.assembly(root)) | {root}, f"{tool} on {nut}")
    c.hand_clear_of(robot, {tool, *c.assembly(root)} - {root}, f"{robot} twisting {nut}")
    c.turn(op, robot, through_hand, {tool, *c.assembly(root)} - {root},
           f"{robot} twisting {nut}", tool=tool)
    c.twisted.add(nut)


# --- cutting domain ----------------------------------------------------------------------------


def slice_cut(c: Compiler, a: Action) -> None:
    """Press the held knife down into the vegetable, then slice along the blade."""
    robot, knife, veg = a.args
    _need_kind(c, knife, "knife")
    _need_kind(c, veg, "vegetable")
    _holding(c, robot, knife)
    k = c.scene.object(knife)
    v = c.scene.object(veg)
    c.move(robot)
    R_k = c.pose(knife)[0]
    R_v, p_v = c.pose(veg)
    half = (v.shape.size[0] / 2 if not isinstance(v.shape, Cylinder) else v.shape.radius) - 0.02
    s = c.var(f"cut_at_{veg}", 1, -half, half, 0.0)
    cut = R_v @ ca.vertcat(s, 0, height(v)) + p_v
    _cut_beside_jaws(c, veg, knife, s, cut, half)
    R_veg = np.array(c.guess(R_v))
    veg_yaw = float(np.arctan2(R_veg[1, 0], R_veg[0, 0]))
    candidates = [veg_yaw + np.pi / 2, veg_yaw - np.pi / 2]
    R_now = np.array(c.guess(R_k))
    now = float(np.arctan2(R_now[1, 0], R_now[0, 0]))
    yaw = min(candidates, key=lambda y: abs(np.angle(np.exp(1j * (y - now)))))
    _tool_guess(c, robot, knife, cut, yaw=yaw)
    # upright, blade across the vegetable: the knife's frame is the vegetable's turned by a
    # quarter turn (the side the guess faces), so the task frame needs no arm kinematics
    R_across = (ca.DM(R_v) if isinstance(R_v, np.ndarray) else R_v) @ ca.DM(
        rot_z(yaw - veg_yaw))
    c.pin(knife, (R_across, cut - R_across @ ca.DM(k.tip.point)),
          f"{knife} blade across {veg}")
    fixings = []
    for name in ("press", "slice"):
        op, _frame, w = c.operation(name, veg)
        op.task_frame = (R_across, cut)
        exerted = _exerted(c, op, op.task_frame, w)
        through_hand = exerted - c.gravity([knife])
        c.acting_robot(op, robot, through_hand, knife, f"{robot} {name}:")
        fixings.append(c.fixture(op, veg))
        op.decision["fixturing"] = fixings[-1]
        op.decision["cut_position"] = s
    c.hand_clear_of(robot, {knife}, f"{robot} cutting {veg}")
    c.twisted.add(veg)


def _cut_beside_jaws(c: Compiler, veg: str, knife: str, s: ca.SX, cut: ca.SX,
                     half: float) -> None:
    """A vegetable held by a vise is cut where it sticks out of the jaws: the blade pressed
    into it would otherwise go into the jaws (their tops are level with a clamped object's)."""
    from lgpforce.collision import vise_boxes

    st = c.state[veg]
    for vise in c.problem.vises:
        if c.vise_closed.get(vise.name) != veg and not (
                isinstance(st, Resting) and st.support == vise.name):
            continue
        jaw_length = max(size[0] for part, size, _T in vise_boxes(c.problem, vise, 0.0)
                         if part.startswith("jaw"))
        clear = jaw_length / 2 + c.scene.object(knife).shape.size[1] / 2 + 0.005
        along = (ca.DM(rot_z(vise.yaw)).T @ (cut - ca.DM(vise.centre)))[0]
        c.add(f"{knife} cuts beside the jaws of {vise.name}", along ** 2 - clear ** 2,
              0.0, np.inf, "geometry")
        if clear + 0.005 <= half:  # start on one side (the gradient vanishes in the middle)
            c.set_guess(s, clear + 0.005)


# --- the registry ----------------------------------------------------------------------------

register_operator("pick", ("robot", "object"), pick, optional=("grasp",))
register_operator("place", ("robot", "object", "support"), place)
register_operator("close_vise", ("vise", "object"), close_vise)
register_operator("open_vise", ("vise", "object"), open_vise)
register_operator("pushin_rcontact", ("robot", "contact", "object"), pushin_rcontact)
register_operator("pushout_rcontact", ("robot", "contact", "object"), pushout_rcontact)
register_operator("pushin_tool", ("robot", "object", "object"), pushin_tool)
register_operator("pushout_tool", ("robot", "object", "object"), pushout_tool)
register_operator("grasp_twist", ("robot", "object", "object"), grasp_twist, ("bottle",),
                  optional=("grasp",))
register_operator("contact_twist", ("robot", "contact", "object", "object"), contact_twist,
                  ("bottle",))
register_operator("tool_twist", ("robot", "object", "object", "object"), tool_twist_bottle,
                  ("bottle",))
register_operator("remove_cap", ("robot", "object", "object"), remove_cap, ("bottle",),
                  optional=("grasp",))
register_operator("hand_twist", ("robot", "object", "object"), hand_twist, ("nut",),
                  optional=("grasp",))
register_operator("tool_twist", ("robot", "object", "object", "object"), tool_twist_nut,
                  ("nut",))
register_operator("slice_cut", ("robot", "object", "object"), slice_cut, ("cutting",))
