"""Independent numeric re-check of a plan certificate.

Nothing here uses the NLP or its CasADi kinematics: forward kinematics, Jacobians and
gravity come from plain Pinocchio, loads are re-assembled from masses and poses, stability
values from the numpy mechanics, collisions from coal on the real collision meshes. A plan
the planner reports as solved must pass; :func:`verify` says which check failed otherwise.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from lgpforce import mechanics as mech
from lgpforce.collision import checker_for, jaw_width
from lgpforce.kinematics import numeric_frame_jacobian, numeric_frame_pose, numeric_gravity
from lgpforce.problem import Box, Cylinder, Problem, load_problem, root_object, shape_height
from lgpforce.robots import load_arm
from lgpforce.spatial import homogeneous, inverse, list_to_pose, rot_z, rotation_angle

POSITION_TOL = 1e-3  # m: attachment consistency
ANGLE_TOL = 1e-3  # rad
WRENCH_TOL = 1e-6  # relative: reported vs recomputed wrenches
VALUE_TOL = 1e-5  # stability values may exceed their limit by this (solver tolerance)
JOINT_TOL = 1e-6  # rad: joint limits


@dataclass
class VerifyReport:
    """Outcome of :func:`verify`: ``ok`` iff no check failed."""

    failures: list[str] = field(default_factory=list)
    checks: int = 0

    @property
    def ok(self) -> bool:
        return not self.failures

    def expect(self, condition: bool, message: str) -> None:
        self.checks += 1
        if not condition:
            self.failures.append(message)

    def __str__(self) -> str:
        if self.ok:
            return f"plan verified: {self.checks} checks passed"
        return f"plan fails {len(self.failures)} of {self.checks} checks:\n  " + "\n  ".join(
            self.failures[:20])


#: The actions that exert a task wrench: each must come with its forceful operation in the
#: certificate (the checker's own list; ``tests/test_planner.py`` holds it equal to the
#: planner's ``lgpforce.planner.FORCEFUL``).
FORCEFUL_ACTIONS = frozenset({"grasp_twist", "contact_twist", "tool_twist", "hand_twist",
                              "slice_cut"})


def _close_pose(A: np.ndarray, B: np.ndarray) -> bool:
    return (np.linalg.norm(A[:3, 3] - B[:3, 3]) <= POSITION_TOL
            and rotation_angle(A[:3, :3], B[:3, :3]) <= ANGLE_TOL)


def _close_wrench(a: Any, b: Any) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return bool(np.linalg.norm(a - b) <= WRENCH_TOL * (1.0 + np.linalg.norm(b)) + 1e-9)


class PlanRobots:
    """Plain-Pinocchio models of the plan's robots."""

    def __init__(self, plan: dict[str, Any], problem: Problem):
        self.models: dict[str, pin.Model] = {}
        self.bases: dict[str, pin.SE3] = {}
        self.frames: dict[str, str] = {}
        self.limits: dict[str, np.ndarray] = {}
        for r in plan["robots"]:
            model = load_arm(problem.robot(r["name"]).model, r["finger_opening"])
            T = list_to_pose(r["base"])
            self.models[r["name"]] = model
            self.bases[r["name"]] = pin.SE3(T[:3, :3], T[:3, 3])
            self.frames[r["name"]] = r["grasp_frame"]
            self.limits[r["name"]] = np.array(r["torque_limits"], float)

    def tcp(self, robot: str, q: np.ndarray) -> np.ndarray:
        M = numeric_frame_pose(self.models[robot], q, self.frames[robot], self.bases[robot])
        return M.homogeneous

    def frame(self, robot: str, q: np.ndarray, frame: str) -> np.ndarray:
        return numeric_frame_pose(self.models[robot], q, frame, self.bases[robot]).homogeneous


def verify(plan: dict[str, Any], problem: Problem | None = None,
           collisions: bool = True) -> VerifyReport:
    """Re-check every keyframe and forceful operation of a solved plan certificate."""
    from lgpforce.plan import mismatch

    report = VerifyReport()
    if not isinstance(plan, dict):
        raise TypeError(f"verify: expected a plan certificate (a dict, lgpforce.load_plan), got "
                        f"{type(plan).__name__}")
    if isinstance(problem, str | os.PathLike):
        problem = load_problem(problem)  # its file
    if problem is not None and not isinstance(problem, Problem):
        raise TypeError(f"verify: problem: expected a Problem or its file, got "
                        f"{type(problem).__name__}")
    if plan.get("status") != "solved":
        report.expect(False, f"plan status is {plan.get('status')!r}, not 'solved'")
        return report
    if problem is None:
        file = (plan.get("problem") or {}).get("file")
        if not file:
            report.expect(False, "the certificate names no problem file (give the problem)")
            return report
        problem = load_problem(file)
    wrong = mismatch(plan, problem)
    report.expect(wrong is None, f"not a plan of problem {problem.name!r}: {wrong}")
    if wrong is not None:
        return report
    try:
        _verify(report, plan, problem, collisions)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        report.expect(False, f"the certificate is malformed ({type(exc).__name__}: {exc}); "
                      "expected the layout of docs/plan-format.md")
    return report


def _verify(report: VerifyReport, plan: dict[str, Any], problem: Problem,
            collisions: bool) -> None:
    """The checks of :func:`verify` on a certificate of ``problem``."""
    robots = PlanRobots(plan, problem)
    keyframes = plan["keyframes"]
    poses = [{o: list_to_pose(e["pose"]) for o, e in kf["objects"].items()} for kf in keyframes]
    qs = [{r: np.array(q, float) for r, q in kf["q"].items()} for kf in keyframes]
    for i, kf in enumerate(keyframes):
        _check_keyframe(report, problem, robots, kf, qs[i], poses[i],
                        keyframes[i - 1] if i else None, poses[i - 1] if i else None)
    if collisions:
        _check_collisions(report, problem, plan, qs, poses)
    operations = plan["forceful_operations"]
    for k, step in enumerate(plan["skeleton"], start=1):  # action k makes keyframe k
        if step["action"] in FORCEFUL_ACTIONS:  # its operation and chain are in the certificate
            ops = [op for op in operations if op["keyframe"] == k]
            report.expect(bool(ops) and all(op["chain"] for op in ops),
                          f"keyframe {k} {keyframes[k]['action']}: the forceful action has no "
                          "operation with its chain in the certificate")
    for op in operations:
        k = op["keyframe"]
        _check_operation(report, problem, robots, op, qs[k], poses[k], keyframes[k])
    for chain in plan.get("holding_chains", []):
        k = chain["keyframe"]
        _check_joint(report, problem, robots, chain, None, qs[k], poses[k], keyframes[k],
                     f"keyframe {k} holding chain")


# --- keyframes -------------------------------------------------------------------------------


def _check_keyframe(report: VerifyReport, problem: Problem, robots: PlanRobots, kf: dict,
                    q: dict[str, np.ndarray], poses: dict[str, np.ndarray],
                    prev: dict | None, prev_poses: dict[str, np.ndarray] | None) -> None:
    where = f"keyframe {kf['index']} ({kf['action']})"
    for r, qr in q.items():
        model = robots.models[r]
        report.expect(bool(np.all(qr >= model.lowerPositionLimit - JOINT_TOL)
                           and np.all(qr <= model.upperPositionLimit + JOINT_TOL)),
                      f"{where}: {r} outside its joint limits")
    for name, entry in kf["objects"].items():
        att = entry["attached"]
        T = poses[name]
        obj = problem.object(name)
        if att["kind"] == "held":
            expected = robots.tcp(att["robot"], q[att["robot"]]) @ list_to_pose(
                att["relative_pose"])
            report.expect(_close_pose(T, expected),
                          f"{where}: {name} is not where {att['robot']}'s hand holds it")
            if prev is not None:
                before = prev["objects"][name]["attached"]
                if before["kind"] == "held" and before["robot"] == att["robot"]:
                    report.expect(_close_pose(list_to_pose(before["relative_pose"]),
                                              list_to_pose(att["relative_pose"])),
                                  f"{where}: {name} slipped in {att['robot']}'s hand")
                elif before["kind"] != "held":
                    report.expect(_close_pose(T, prev_poses[name]),
                                  f"{where}: {name} moved while being grasped")
        elif att["kind"] == "attached":
            parent = poses[att["to"]]
            report.expect(_close_pose(T, parent @ obj.attached.pose.matrix()),
                          f"{where}: {name} left {att['to']}")
        else:
            support = att.get("on") or att.get("vise")
            _check_resting(report, problem, where, name, T, support, poses)
            if prev is not None and prev["objects"][name]["attached"]["kind"] != "held":
                report.expect(_close_pose(T, prev_poses[name]),
                              f"{where}: {name} moved without being held")


def _check_resting(report: VerifyReport, problem: Problem, where: str, name: str,
                   T: np.ndarray, support: str, poses: dict[str, np.ndarray]) -> None:
    report.expect(abs(T[2, 2] - 1.0) <= 1e-6, f"{where}: {name} is not upright")
    for s in problem.surfaces:
        if s.name == support:
            report.expect(abs(T[2, 3] - s.centre[2]) <= POSITION_TOL,
                          f"{where}: {name} does not rest on {support}")
            local = rot_z(s.yaw).T @ (T[:3, 3] - np.array(s.centre))
            report.expect(bool(np.all(np.abs(local[:2]) <= np.array(s.size) / 2 + 1e-6)),
                          f"{where}: {name} is off the footprint of {support}")
            return
    for v in problem.vises:
        if v.name == support:
            floor = v.centre[2] - v.jaw_height / 2
            report.expect(abs(T[2, 3] - floor) <= POSITION_TOL
                          and np.linalg.norm(T[:2, 3] - np.array(v.centre[:2])) <= POSITION_TOL,
                          f"{where}: {name} is not in vise {support}")
            return
    base = problem.object(support)
    top = poses[support][2, 3] + shape_height(base.shape)
    report.expect(abs(T[2, 3] - top) <= POSITION_TOL,
                  f"{where}: {name} does not rest on {support}")
    com = T[:3, :3] @ problem.object(name).centre_of_mass() + T[:3, 3]
    local = inverse(poses[support]) @ np.append(com, 1.0)
    inside = (np.hypot(local[0], local[1]) <= base.shape.radius + 1e-6
              if isinstance(base.shape, Cylinder)
              else bool(np.all(np.abs(local[:2]) <= np.array(base.shape.size[:2]) / 2 + 1e-6)))
    report.expect(inside, f"{where}: the centre of mass of {name} is not over {support}")


def _check_collisions(report: VerifyReport, problem: Problem, plan: dict,
                      qs: list[dict[str, np.ndarray]], poses: list[dict[str, np.ndarray]]) -> None:
    checker = checker_for(problem)
    for i, kf in enumerate(plan["keyframes"]):
        allowed = _allowed_contacts(problem, plan, i)
        openings = {}
        for v in problem.vises:
            held = kf["vises"][v.name]["closed_on"]
            if held is not None:
                openings[v.name] = jaw_width(problem.object(held), poses[i][held][:3, :3], v)
        found = checker.check(qs[i], poses[i], allowed, openings or None)
        for col in found:
            report.failures.append(f"keyframe {i} ({kf['action']}): collision {col.a} - "
                                   f"{col.b}, {col.depth * 1000:.1f} mm deep")
        report.checks += 1


def _allowed_contacts(problem: Problem, plan: dict, i: int) -> set[frozenset[str]]:
    """Contacts a keyframe is expected to have: supports, attachments, grasps, and the
    acting robot with the objects its action names."""
    kf = plan["keyframes"][i]
    allowed: set[frozenset[str]] = set()
    names = {o.name for o in problem.objects}

    def assembly(name: str) -> set[str]:
        out = {name}
        for o in problem.objects:
            if o.attached is not None and o.attached.to == name:
                out |= assembly(o.name)
        return out

    for name, entry in kf["objects"].items():
        att = entry["attached"]
        if att["kind"] == "held":
            for part in assembly(name):
                allowed.add(frozenset((f"object/{part}", f"robot/{att['robot']}")))
            support = att.get("resting_on")
            if support:
                prefix = ("surface" if any(s.name == support for s in problem.surfaces) else
                          "vise" if any(v.name == support for v in problem.vises) else "object")
                allowed.add(frozenset((f"object/{name}", f"{prefix}/{support}")))
        elif att["kind"] == "attached":
            allowed.add(frozenset((f"object/{name}", f"object/{att['to']}")))
        else:
            support = att.get("on") or att.get("vise")
            prefix = ("surface" if any(s.name == support for s in problem.surfaces) else
                      "vise" if any(v.name == support for v in problem.vises) else "object")
            allowed.add(frozenset((f"object/{name}", f"{prefix}/{support}")))
    if i > 0:
        action = plan["skeleton"][i - 1]
        args = list(action["args"].values())
        acting = [a for a in args if any(r.name == a for r in problem.robots)]
        touched = set()
        for a in args:
            if a in names:
                touched |= assembly(a) | assembly(root_object(problem, a))
        held = {n for n, e in kf["objects"].items() if e["attached"]["kind"] == "held"}
        for r in acting:
            for o in touched:
                allowed.add(frozenset((f"robot/{r}", f"object/{o}")))
        for tool in held & touched:
            for o in touched:
                if o != tool:
                    allowed.add(frozenset((f"object/{tool}", f"object/{o}")))
    return allowed


# --- forceful operations ---------------------------------------------------------------------


def _check_operation(report: VerifyReport, problem: Problem, robots: PlanRobots, op: dict,
                     q: dict[str, np.ndarray], poses: dict[str, np.ndarray], kf: dict) -> None:
    where = f"keyframe {op['keyframe']} {op['operation']}"
    task = np.array(op["task_wrench"], float)
    spec = problem.task.operations[op["operation"]]
    report.expect(np.array_equal(task, np.array(spec.wrench, float)),
                  f"{where}: the plan's task wrench {task.tolist()} is not the problem's "
                  f"{list(spec.wrench)}")
    local = np.array(op["exerted_wrench_local"], float)
    extra = local - task
    decision = op["decision"]
    down = decision.get("extra_down_force", 0.0)
    lateral = decision.get("lateral_force", [0.0, 0.0])
    expected = np.array([lateral[0], lateral[1], -down, 0.0, 0.0, 0.0])
    report.expect(down >= -1e-6, f"{where}: negative extra downward force {down}")
    report.expect(_close_wrench(extra, expected),
                  f"{where}: the exerted wrench {local.round(4).tolist()} is not the task "
                  f"wrench plus the declared extra force")
    F = list_to_pose(op["task_frame"])
    report.expect(_close_wrench(mech.transform_wrench(F[:3, :3], F[:3, 3], local),
                                op["exerted_wrench_world"]),
                  f"{where}: exerted wrench in world does not match its task frame")
    obj = problem.object(spec.object)
    T = poses[obj.name]
    if problem.domain == "cutting":  # the cut point is chosen along the vegetable's top
        p_local = inverse(T) @ np.append(F[:3, 3], 1.0)
        report.expect(abs(p_local[2] - shape_height(obj.shape)) <= POSITION_TOL,
                      f"{where}: the cut point is not on top of {obj.name}")
    else:
        expected = T @ homogeneous(np.eye(3), np.array(spec.point, float))
        report.expect(_close_pose(F, expected),
                      f"{where}: the task frame is not at {obj.name}'s operation point")
    for joint in op["chain"]:
        _check_joint(report, problem, robots, joint, op, q, poses, kf, where)


def _gravity(problem: Problem, name: str, T: np.ndarray) -> np.ndarray:
    obj = problem.object(name)
    com = T[:3, :3] @ obj.centre_of_mass() + T[:3, 3]
    return mech.gravity_wrench(obj.mass, com, problem.gravity)


def _check_joint(report: VerifyReport, problem: Problem, robots: PlanRobots, joint: dict,
                 op: dict | None, q: dict[str, np.ndarray], poses: dict[str, np.ndarray],
                 kf: dict, where: str) -> None:
    where = f"{where}, {joint['name']}"
    total = np.zeros(6)
    for term in joint["load_terms"]:
        kind = term["kind"]
        if kind == "gravity":
            w = _gravity(problem, term["object"], poses[term["object"]])
            report.expect(abs(term["mass"] - problem.object(term["object"]).mass) < 1e-12,
                          f"{where}: wrong mass for {term['object']}")
        elif kind == "exerted":
            w = np.array(op["exerted_wrench_world"] if op is not None else term["wrench_world"])
        elif kind == "shared":  # a load split between a grasp and a support: a decision
            w = np.array(term["wrench_world"], float)
        else:  # a press by a robot contact: the point must be that contact's point
            w = mech.point_force_wrench(np.array(term["point"]),
                                        np.array([0.0, 0.0, -term["force"]]))
        report.expect(_close_wrench(w, term["wrench_world"]),
                      f"{where}: load term '{term['label']}' does not recompute")
        total += term["sign"] * w
    report.expect(_close_wrench(total, joint["transmitted_wrench_world"]),
                  f"{where}: transmitted wrench does not add up from its load terms")
    F = list_to_pose(joint["frame"])
    kind = joint["type"]
    params = joint["parameters"]
    if kind == mech.JointKind.ROBOT_JOINTS.value:
        robot = params["robot"]
        tcp = robots.tcp(robot, q[robot])
        report.expect(_close_pose(F, tcp), f"{where}: frame is not {robot}'s grasp frame")
        w_tcp = mech.inverse_transform_wrench(np.eye(3), tcp[:3, 3], total)
        J = numeric_frame_jacobian(robots.models[robot], q[robot], robots.frames[robot],
                                   robots.bases[robot])
        g = numeric_gravity(robots.models[robot], q[robot], robots.bases[robot])
        tau = mech.joint_torques(J, w_tcp, g)
        value = float(np.max(np.abs(tau) / robots.limits[robot]))
        report.expect(value <= 1.0 + VALUE_TOL,
                      f"{where}: joint torques {np.round(tau, 2).tolist()} exceed the limits "
                      f"(value {value:.3f})")
        report.expect(abs(value - joint["value"]) <= 1e-6 * max(1.0, value),
                      f"{where}: reported torque value {joint['value']:.4f} != {value:.4f}")
        return
    if kind == mech.JointKind.PATCH.value:
        corners = np.array(params["corners"], float).reshape(-1, 3)
        body = _patch_body(kf, joint)
        box = problem.object(body).shape
        assert isinstance(box, Box)
        hx, hy = box.size[0] / 2, box.size[1] / 2
        local = np.array([[hx, hy, 0], [-hx, hy, 0], [-hx, -hy, 0], [hx, -hy, 0]], float)
        expected = (poses[body][:3, :3] @ local.T).T + poses[body][:3, 3]
        report.expect(np.allclose(corners, expected, atol=POSITION_TOL),
                      f"{where}: patch corners are not the corners of {body}")
        normals = np.tile([0.0, 0.0, 1.0], (len(corners), 1))
        result = mech.patch_equilibrium(corners, normals, params["mu"], -total)
        report.expect(result.feasible, f"{where}: no contact forces hold {body} still "
                                       f"(residual {result.residual:.3g})")
        return
    # circular patches: the limit surface, recomputed from the frame and the load
    w_local = mech.inverse_transform_wrench(F[:3, :3], F[:3, 3], total)
    report.expect(_close_wrench(w_local, joint["wrench"]),
                  f"{where}: wrench in the joint frame does not match")
    _check_frame(report, problem, robots, joint, F, q, poses, kf, op, where)
    prescribed = kind in (mech.JointKind.GRASP.value, mech.JointKind.VISE.value)
    N = params["N"] if prescribed else w_local[1]
    if prescribed:
        expected_n = _prescribed_normal(problem, joint)
        report.expect(abs(N - expected_n) < 1e-9, f"{where}: normal force {N} != {expected_n}")
    value = float(mech.limit_surface_value(w_local, params["mu"], N, params["r"],
                                           mech.PADS[mech.JointKind(kind)]))
    report.expect(value <= 1.0 + VALUE_TOL,
                  f"{where}: outside its limit surface (value {value:.3f} > 1)")


def _patch_body(kf: dict, joint: dict) -> str:
    return joint["name"].split("-")[0]


def _prescribed_normal(problem: Problem, joint: dict) -> float:
    if joint["type"] == mech.JointKind.VISE.value:
        vise = joint["name"].rsplit("-", 1)[1].split()[0]
        return next(v.jaw.normal_force for v in problem.vises if v.name == vise)
    robot = joint["name"].split()[0]
    return problem.robot(robot).grasp.normal_force


def _check_frame(report: VerifyReport, problem: Problem, robots: PlanRobots, joint: dict,
                 F: np.ndarray, q: dict[str, np.ndarray], poses: dict[str, np.ndarray],
                 kf: dict, op: dict | None, where: str) -> None:
    """Each circular joint frame must sit where the scene says it is."""
    kind = joint["type"]
    name = joint["name"]
    if kind == mech.JointKind.GRASP.value:
        robot = name.split()[0]
        report.expect(_close_pose(F, robots.tcp(robot, q[robot])),
                      f"{where}: grasp frame is not {robot}'s grasp frame")
    elif kind == mech.JointKind.SURFACE_ROUND.value:
        body = name.split("-")[0]
        T = poses[body]
        expected = T @ homogeneous(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float),
                                   np.zeros(3))
        report.expect(_close_pose(F, expected), f"{where}: contact frame is not under {body}")
    elif kind == mech.JointKind.VISE.value:
        vise = next(v for v in problem.vises if v.name == name.rsplit("-", 1)[1].split()[0])
        report.expect(_close_pose(F, homogeneous(rot_z(vise.yaw), np.array(vise.centre))),
                      f"{where}: vise frame is not the vise centre")
    elif kind == mech.JointKind.ROBOT_CONTACT.value and op is not None:
        T_task = list_to_pose(op["task_frame"])
        report.expect(np.linalg.norm(F[:3, 3] - T_task[:3, 3]) <= POSITION_TOL
                      and abs(F[2, 1] + 1.0) <= 1e-6,
                      f"{where}: contact frame is not at the pressed point facing down")
