"""Path level: joint trajectories between keyframes, re-checked independently of the optimiser
(coal on the real meshes, Pinocchio forward kinematics, Jacobians and gravity)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from lgpforce import load_problem, path_worker, solve_skeleton
from lgpforce.collision import SceneCollisionChecker, jaw_width
from lgpforce.kinematics import numeric_frame_jacobian, numeric_frame_pose, numeric_gravity
from lgpforce.path import GUESS_FEASIBLE, PathOptions, plan_paths
from lgpforce.problem import Box, Object, Pose, world_pose
from lgpforce.robots import load_arm
from lgpforce.spatial import inverse, list_to_pose, pose_to_list
from lgpforce.verify import _allowed_contacts

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
SKELETONS = ROOT / "skeletons"
DENSE = 5
APPROACH = PathOptions().approach


def _solved(problem_file: str, skeleton: str):
    problem = load_problem(PROBLEMS / problem_file)
    result = solve_skeleton(problem, str(SKELETONS / skeleton))
    assert result.solved, result.summary()
    plan = json.loads(json.dumps(result.plan))
    paths = plan_paths(plan, problem, dense=DENSE)
    return problem, plan, paths


@pytest.fixture(scope="module")
def cutting():
    """Close the vise on the cucumber, pick the knife, press and slice: a carried tool and two
    forceful operations that move it."""
    return _solved("cutting_knife_top_soft.yaml", "cutting_top.txt")


@pytest.fixture(scope="module")
def second_arm():
    """The right arm holds the bottle, the left push-twists the cap: two robots."""
    return _solved("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt")


class _Robots:
    """Plain-Pinocchio models of a plan's robots (nothing from lgpforce.path)."""

    def __init__(self, plan: dict):
        self.entries = {r["name"]: r for r in plan["robots"]}
        self.models = {n: load_arm("panda", r["finger_opening"]) for n, r in self.entries.items()}
        self.bases = {}
        for n, r in self.entries.items():
            T = list_to_pose(r["base"])
            self.bases[n] = pin.SE3(T[:3, :3], T[:3, 3])

    def tcp(self, robot: str, q) -> np.ndarray:
        return numeric_frame_pose(self.models[robot], np.asarray(q, float),
                                  self.entries[robot]["grasp_frame"],
                                  self.bases[robot]).homogeneous


def _dense(path: np.ndarray, dense: int) -> list[tuple[float, np.ndarray]]:
    """(sample time in waypoint units, configuration) of the linear interpolation."""
    out = []
    n = len(path) - 1
    for j in range(n * dense + 1):
        t = j / dense
        i = min(int(math.floor(t)), n - 1)
        u = t - i
        out.append((t, (1 - u) * path[i] + u * path[i + 1]))
    return out


def _object_poses(robots: _Robots, rules: dict, qs: dict) -> dict[str, np.ndarray]:
    """World poses from a segment's object rules: held objects at FK(q) * relative pose."""
    out: dict[str, np.ndarray] = {}

    def pose(name: str) -> np.ndarray:
        if name not in out:
            rule = rules[name]
            if "held_by" in rule:
                out[name] = robots.tcp(rule["held_by"], qs[rule["held_by"]]) @ list_to_pose(
                    rule["relative_pose"])
            elif "attached_to" in rule:
                out[name] = pose(rule["attached_to"]) @ list_to_pose(rule["relative_pose"])
            else:
                out[name] = list_to_pose(rule["fixed"])
        return out[name]

    for name in rules:
        pose(name)
    return out


def _relations(problem, kf: dict, moving: set[str]) -> set[frozenset[str]]:
    """Support, attachment and holding contacts of a keyframe's state (docs/path.md)."""
    kinds = {s.name: "surface" for s in problem.surfaces} | {v.name: "vise" for v in
                                                             problem.vises}
    pairs = set()
    for name, entry in kf["objects"].items():
        att = entry["attached"]
        if att["kind"] == "held":
            pairs.add(frozenset((f"object/{name}", f"robot/{att['robot']}")))
            if att.get("resting_on") and att["robot"] not in moving:
                support = att["resting_on"]
                pairs.add(frozenset((f"object/{name}",
                                     f"{kinds.get(support, 'object')}/{support}")))
        elif att["kind"] == "attached":
            pairs.add(frozenset((f"object/{name}", f"object/{att['to']}")))
            holder = kf["objects"][att["to"]]["attached"]
            if holder["kind"] == "held":
                pairs.add(frozenset((f"object/{name}", f"robot/{holder['robot']}")))
        else:
            support = att.get("on") or att.get("vise")
            pairs.add(frozenset((f"object/{name}", f"{kinds.get(support, 'object')}/{support}")))
    return pairs


def _openings(problem, plan: dict, k: int) -> dict[str, float]:
    kf = plan["keyframes"][k]
    out = {}
    for v in problem.vises:
        held = kf["vises"][v.name]["closed_on"]
        out[v.name] = (v.max_opening if held is None else
                       jaw_width(problem.object(held),
                                 list_to_pose(kf["objects"][held]["pose"])[:3, :3], v))
    return out


def _check_dense(problem, plan: dict, trajectory: dict) -> list[str]:
    """Every dense sample of every segment, with coal; the allowed contacts as docs/path.md
    states them. Returns the collisions found."""
    checker = SceneCollisionChecker(problem)
    robots = _Robots(plan)
    traj = {r: np.array(p) for r, p in trajectory["robots"].items()}
    found = []
    for seg in trajectory["segments"]:
        idx = seg["samples"]
        n = len(idx) - 1
        moving = set(seg["robots"])
        k = seg["to"]
        if seg["kind"] == "operation":
            state = plan["keyframes"][k]
            start = end = mid = _relations(problem, state, moving) | _allowed_contacts(
                problem, plan, k)
            openings = _openings(problem, plan, k)
        else:
            state = plan["keyframes"][k - 1]
            mid = _relations(problem, state, moving)
            start = mid | _allowed_contacts(problem, plan, k - 1)
            end = mid | _allowed_contacts(problem, plan, k)
            openings = _openings(problem, plan, k - 1)
            if not moving:  # nothing moves: the two keyframes, each with its own jaws
                continue
        A = max(1, round(APPROACH * n))
        dense = {r: _dense(traj[r][idx[0]:idx[-1] + 1], DENSE) for r in traj}
        for j in range(len(dense[next(iter(dense))])):
            t = dense[next(iter(dense))][j][0]
            qs = {r: dense[r][j][1] for r in dense}
            poses = _object_poses(robots, seg["objects"], qs)
            allowed = set(mid)
            if t <= A + 1e-9:
                allowed |= start
            if t >= n - A - 1e-9:
                allowed |= end
            for c in checker.check(qs, poses, allowed, openings):
                found.append(f"segment {seg['index']} sample {t}: {c}")
    return found


@pytest.mark.parametrize("case", ["cutting", "second_arm"])
def test_paths_are_collision_free_within_limits_and_meet_the_keyframes(case, request) -> None:
    problem, plan, paths = request.getfixturevalue(case)
    assert paths.ok, paths.reasons
    traj = paths.trajectory
    json.dumps(traj)  # the certificate field is plain JSON
    assert traj["method"] == "optimised"
    robots = _Robots(plan)
    samples = {r: np.array(p) for r, p in traj["robots"].items()}
    length = {len(p) for p in samples.values()}
    assert len(length) == 1, "every robot has one configuration per sample"
    # joint limits at every sample (the dense interpolation stays inside a box's limits)
    for r, Q in samples.items():
        model = robots.models[r]
        assert np.all(Q >= model.lowerPositionLimit - 1e-6)
        assert np.all(Q <= model.upperPositionLimit + 1e-6)
    # segments tile the timeline; endpoints are the keyframes (or the operation before)
    previous = None
    for seg in traj["segments"]:
        idx = seg["samples"]
        assert idx == list(range(idx[0], idx[-1] + 1))
        assert previous is None or idx[0] == previous["samples"][-1]
        start = {r: samples[r][idx[0]] for r in samples}
        end = {r: samples[r][idx[-1]] for r in samples}
        k = seg["to"]
        if seg["kind"] == "transit":
            for r in samples:
                assert np.abs(end[r] - plan["keyframes"][k]["q"][r]).max() <= 1e-6
                if previous is None or previous["kind"] == "transit":
                    assert np.abs(start[r] - plan["keyframes"][k - 1]["q"][r]).max() <= 1e-6
            assert traj["keyframe_samples"][k] == idx[-1]
        elif previous["kind"] == "transit":  # the first operation starts at its keyframe
            for r in samples:
                assert np.abs(start[r] - plan["keyframes"][k]["q"][r]).max() <= 1e-6
        previous = seg
    assert len(traj["keyframe_samples"]) == len(plan["keyframes"])
    # coal on the dense interpolation, placed and allowed as docs/path.md says
    assert _check_dense(problem, plan, traj) == []
    assert traj["segments"][-1]["samples"][-1] == len(next(iter(samples.values()))) - 1


def test_every_optimised_segment_settles_before_the_iteration_cap(second_arm) -> None:
    """The path program's Ipopt stops at the first feasible iterate whose objective has
    settled, without second-order corrections (docs/path.md): the two-arm bottle's first
    transit, which with three settled iterates required, or with the corrections, cycled
    between two points until the cap, settles too."""
    _problem, _plan, paths = second_arm
    solved = [s for s in paths.segments if s["ipopt_status"] not in (None, GUESS_FEASIBLE)]
    assert solved, "the plan has a segment that needs the solver"
    for seg in solved:
        assert seg["ipopt_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level"), seg


def test_held_objects_follow_the_hand(cutting) -> None:
    problem, plan, paths = cutting
    traj = paths.trajectory
    robots = _Robots(plan)
    Q = np.array(traj["robots"]["left"])
    carried = 0
    for seg in traj["segments"]:
        rules = seg["objects"]
        k = seg["from"] if seg["kind"] == "transit" else seg["to"]
        kf = plan["keyframes"][k]
        for name, rule in rules.items():
            att = kf["objects"][name]["attached"]
            if att["kind"] == "held":
                # the grip of the keyframe, unchanged along the motion
                assert rule["held_by"] == att["robot"]
                assert np.allclose(list_to_pose(rule["relative_pose"]),
                                   list_to_pose(att["relative_pose"]), atol=1e-9)
            elif att["kind"] != "attached":
                assert "fixed" in rule
                assert np.allclose(list_to_pose(rule["fixed"]),
                                   list_to_pose(kf["objects"][name]["pose"]), atol=1e-9)
        if "knife" in rules and "held_by" in rules["knife"]:
            carried += 1
            rel = list_to_pose(rules["knife"]["relative_pose"])
            knife = [robots.tcp("left", Q[i]) @ rel for i in seg["samples"]]
            # the knife moves with the hand, continuously (no jump between samples)
            steps = [np.linalg.norm(b[:3, 3] - a[:3, 3])
                     for a, b in zip(knife[:-1], knife[1:], strict=True)]
            assert max(steps) < 0.1
            if seg["kind"] == "transit":
                # where the transit ends, the knife is where the keyframe says
                end = robots.tcp("left", Q[seg["samples"][-1]]) @ rel
                recorded = list_to_pose(plan["keyframes"][seg["to"]]["objects"]["knife"]["pose"])
                assert np.allclose(end, recorded, atol=1e-5)
            else:
                # the blade point moves as the operation says (press down, slice along)
                motion = seg["motion"]
                a = robots.tcp("left", Q[seg["samples"][0]])
                b = robots.tcp("left", Q[seg["samples"][-1]])
                shift = (b @ rel)[:3, 3] - (a @ rel)[:3, 3]
                expected = motion["distance"] * np.array(motion["direction"])
                assert np.allclose(shift, expected, atol=1e-4)
                assert np.allclose(a[:3, :3], b[:3, :3], atol=1e-4)  # a translation
    assert carried >= 3  # the transit to the cut and both operations carry the knife


def _tcp_wrench(problem, robots: _Robots, plan: dict, op: dict, robot: str,
                q: np.ndarray) -> np.ndarray:
    """The wrench (at the grasp-frame origin, world axes) the robot exerts at ``q`` during
    ``op``: the exerted wrench at its point, which moves with the hand, and the support of the
    weight of what the hand carries, at its centre of mass, which moves with the hand."""
    k = op["keyframe"]
    kf = plan["keyframes"][k]
    T = robots.tcp(robot, q)
    motion = T @ inverse(robots.tcp(robot, kf["q"][robot]))  # the hand's rigid displacement
    chain = next(j for j in op["chain"] if j["type"] == "robot_joints"
                 and j["parameters"]["robot"] == robot)
    force, moment = np.zeros(3), np.zeros(3)
    for term in chain["load_terms"]:
        w = term["sign"] * np.array(term["wrench_world"])
        if term["kind"] == "exerted":
            p0 = list_to_pose(op["task_frame"])[:3, 3]
            free = w[3:] - np.cross(p0, w[:3])  # the moment about the task point
        elif term["kind"] == "gravity":
            name = term["object"]
            held = kf["objects"][name]["attached"]
            assert held["kind"] == "held" and held["robot"] == robot
            pose0 = list_to_pose(kf["objects"][name]["pose"])
            p0 = pose0[:3, :3] @ problem.object(name).centre_of_mass() + pose0[:3, 3]
            assert np.allclose(w[3:], np.cross(p0, w[:3]), atol=1e-9)  # a pure force at p0
            free = np.zeros(3)
        else:
            raise AssertionError(f"unexpected load term {term['kind']}")
        p = (motion @ np.append(p0, 1.0))[:3]
        force += w[:3]
        moment += free + np.cross(p - T[:3, 3], w[:3])
    return np.concatenate([force, moment])


def test_torques_stay_within_limits_along_the_forceful_segments(cutting, second_arm) -> None:
    checked = 0
    for problem, plan, paths in (cutting, second_arm):
        robots = _Robots(plan)
        traj = paths.trajectory
        for seg in traj["segments"]:
            if not seg["forceful"]:
                continue
            op = next(o for o in plan["forceful_operations"] if o["keyframe"] == seg["to"]
                      and o["operation"] == seg["operation"])
            for robot in seg["robots"]:
                model, base = robots.models[robot], robots.bases[robot]
                limit = np.array(robots.entries[robot]["torque_limits"])
                Q = np.array(traj["robots"][robot])[seg["samples"]]
                cert = next(j for j in op["chain"] if j["type"] == "robot_joints"
                            and j["parameters"]["robot"] == robot)
                for i, q in enumerate(Q):
                    w = _tcp_wrench(problem, robots, plan, op, robot, q)
                    J = numeric_frame_jacobian(model, q, "panda_hand_tcp", base)
                    g = numeric_gravity(model, q, base)
                    tau = J.T @ w + g
                    assert np.all(np.abs(tau) <= limit * (1 + 1e-6)), (seg["index"], i, tau)
                    if i == 0 and seg["samples"][0] == traj["keyframe_samples"][seg["to"]]:
                        # the operation starts at the certified keyframe torques
                        assert np.allclose(tau, cert["tau"], atol=1e-6)
                    checked += 1
                assert seg["max_torque_value"][robot] <= 1 + 1e-6
    assert checked >= 3 * (PathOptions().waypoints + 1)  # press, slice and a push-twist


# --- constructed cases ---------------------------------------------------------------------


def _scene_with_block(xyz: list[float], size: list[float]):
    """The one-arm bottle scene with its objects replaced by one tall block."""
    problem = load_problem(PROBLEMS / "bottle_fixturing_one_arm.yaml")
    block = Object(name="block", kind="block", shape=Box(type="box", size=size), mass=1.0,
                   pose=Pose(xyz=xyz), on="table", movable=False)
    return problem.model_copy(update={"objects": [block]})


def _two_keyframe_plan(problem, q_a: np.ndarray, q_b: np.ndarray) -> dict:
    """A minimal solved certificate: one robot moves from q_a to q_b, nothing else happens."""
    robot = problem.robots[0]
    model = load_arm(robot.model, robot.finger_opening)
    objects = {o.name: {"pose": pose_to_list(world_pose(problem, o.name)),
                        "attached": {"kind": "resting", "on": o.on}} for o in problem.objects}

    def keyframe(i: int, q: np.ndarray, action: str) -> dict:
        return {"index": i, "action": action, "q": {robot.name: [float(v) for v in q]},
                "objects": objects, "vises": {v.name: {"closed_on": None}
                                              for v in problem.vises}}

    return {
        "format": 1, "status": "solved",
        "problem": {"name": problem.name, "file": problem.source, "domain": problem.domain},
        "skeleton": [{"action": "move", "args": {"robot": robot.name}}],
        "robots": [{"name": robot.name, "model": robot.model,
                    "base": pose_to_list(robot.base.matrix()),
                    "finger_opening": robot.finger_opening, "grasp_frame": "panda_hand_tcp",
                    "joint_names": list(model.names)[1:],
                    "torque_limits": [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]}],
        "keyframes": [keyframe(0, q_a, "initial"), keyframe(1, q_b, f"move {robot.name}")],
        "forceful_operations": [],
    }


def _sweep(j1: float) -> np.ndarray:
    """A low hand (TCP about 13 cm above the table) swung about the base by joint 1."""
    return np.array([j1, 0.45, 0.0, -2.0, 0.0, 2.45, 0.785])


def test_the_optimised_path_avoids_an_obstacle_the_straight_line_hits() -> None:
    problem = _scene_with_block([0.6, 0.0, 0.0], [0.08, 0.08, 0.25])
    plan = _two_keyframe_plan(problem, _sweep(-0.6), _sweep(0.6))
    checker = SceneCollisionChecker(problem)
    pose = {"block": world_pose(problem, "block")}
    straight = [checker.check({"left": q}, pose) for _t, q in
                _dense(np.linspace(_sweep(-0.6), _sweep(0.6), 11), DENSE)]
    hits = [c for found in straight for c in found]
    assert any(c.b == "object/block" and c.a.startswith("left/") for c in hits), hits
    result = plan_paths(plan, problem, dense=DENSE)
    assert result.ok, result.reasons
    Q = np.array(result.trajectory["robots"]["left"])
    assert np.allclose(Q[0], _sweep(-0.6), atol=1e-9) and np.allclose(Q[-1], _sweep(0.6),
                                                                        atol=1e-9)
    optimised = [checker.check({"left": q}, pose) for _t, q in _dense(Q, DENSE)]
    assert all(found == [] for found in optimised), [f for f in optimised if f]
    segment = result.trajectory["segments"][0]
    assert segment["ok"] and segment["attempts"] == 1  # the NLP itself, no retry


def test_a_clear_straight_line_is_kept_without_ipopt() -> None:
    """Away from every obstacle the straight line in joint space meets every constraint of
    the path program and is the optimum of its smoothness objective: it is kept as is (the
    coal check still judges it)."""
    problem = _scene_with_block([-0.6, 0.0, 0.0], [0.08, 0.08, 0.25])  # behind the robot
    a, b = (np.array([j1, -0.3, 0.0, -1.8, 0.0, 1.6, 0.785]) for j1 in (-0.6, 0.6))  # hand high
    plan = _two_keyframe_plan(problem, a, b)
    result = plan_paths(plan, problem, dense=DENSE)
    assert result.ok, result.reasons
    segment = result.trajectory["segments"][0]
    assert segment["ipopt_status"] == GUESS_FEASIBLE
    Q = np.array(result.trajectory["robots"]["left"])
    np.testing.assert_allclose(Q, np.linspace(a, b, len(Q)), atol=1e-12)
    checker = SceneCollisionChecker(problem)
    pose = {"block": world_pose(problem, "block")}
    assert all(checker.check({"left": q}, pose) == [] for _t, q in _dense(Q, DENSE))


def test_a_feasible_guess_needs_no_solver(cutting, monkeypatch) -> None:
    """The guess check evaluates the constraints without the solver: planning a straight line
    that is kept as is builds the program's constraints but not its derivatives and Ipopt,
    which the first segment that needs Ipopt then builds (its build time counted), with the
    trajectory planned before."""
    from lgpforce import path

    monkeypatch.setattr(path, "_SOLVERS", {})
    monkeypatch.setattr(path, "_PLANNED", path._PLANNED.__class__())
    monkeypatch.setattr(path_worker, "_DISABLED", [True])
    problem = _scene_with_block([-0.6, 0.0, 0.0], [0.08, 0.08, 0.25])
    a, b = (np.array([j1, -0.3, 0.0, -1.8, 0.0, 1.6, 0.785]) for j1 in (-0.6, 0.6))
    kept = plan_paths(_two_keyframe_plan(problem, a, b), problem, dense=DENSE)
    assert kept.trajectory["segments"][0]["ipopt_status"] == GUESS_FEASIBLE
    (program,) = path._SOLVERS.values()
    assert program._solver is None and kept.timing["build"] == program.build_seconds
    problem, plan, before = cutting
    again = plan_paths(plan, problem, dense=DENSE)
    assert any(s["ipopt_status"] != GUESS_FEASIBLE for s in again.segments)
    assert program._solver is not None and again.timing["build"] > 0
    assert program.build_seconds == pytest.approx(kept.timing["build"] + again.timing["build"])
    assert again.trajectory["robots"] == before.trajectory["robots"]


def test_an_endpoint_in_collision_is_reported_with_the_colliding_pair() -> None:
    problem = _scene_with_block([0.6, 0.0, 0.0], [0.08, 0.08, 0.25])
    inside = _sweep(0.0)  # the hand inside the block
    plan = _two_keyframe_plan(problem, _sweep(-0.6), inside)
    result = plan_paths(plan, problem)
    assert not result.ok
    assert len(result.reasons) == 1
    reason = result.reasons[0]
    assert reason.startswith("segment 0 (move left): collision left/panda_")
    assert "object/block" in reason and "mm deep" in reason and "keyframe configuration" in reason
    assert result.trajectory["segments"][0]["ok"] is False


def test_an_unsolved_plan_has_no_paths() -> None:
    result = plan_paths({"status": "infeasible", "keyframes": []}, None)
    assert not result.ok and "not 'solved'" in result.reasons[0]


def test_the_same_plan_is_planned_once_and_a_changed_one_again() -> None:
    problem = _scene_with_block([0.6, 0.0, 0.0], [0.08, 0.08, 0.25])
    plan = _two_keyframe_plan(problem, _sweep(-0.55), _sweep(0.55))
    first = plan_paths(plan, problem, dense=DENSE)
    again = plan_paths(json.loads(json.dumps(plan)), problem, dense=DENSE)
    assert "reused" not in first.trajectory and again.trajectory["reused"] is True
    assert again.ok == first.ok and again.trajectory["robots"] == first.trajectory["robots"]
    moved = json.loads(json.dumps(plan))
    moved["keyframes"][1]["q"]["left"] = _sweep(0.5).tolist()
    third = plan_paths(moved, problem, dense=DENSE)
    assert "reused" not in third.trajectory
    assert np.allclose(third.trajectory["robots"]["left"][-1], _sweep(0.5), atol=1e-9)


def test_the_path_programs_jacobian_is_the_derivative_of_its_constraints() -> None:
    """The path program's constraint Jacobian is assembled by hand from per-waypoint blocks
    (the neighbours enter through their sphere centres): Ipopt's ``nlp_jac_g`` against central
    differences of ``nlp_g``, every column, at random waypoints and parameters."""
    from lgpforce.path import _solver

    n = 3
    solver = _solver("panda", 0.04, n, PathOptions()).solver
    g, jac_g = solver.get_function("nlp_g"), solver.get_function("nlp_jac_g")
    rng = np.random.default_rng(7)
    nx, n_p = solver.size1_in(0), solver.size1_in(1)
    for _ in range(2):
        x = rng.uniform(-1.5, 1.5, nx)
        p = rng.uniform(0.2, 1.0, n_p)
        J = np.array(jac_g(x, p)[1].full())
        h = 1e-6
        fd = np.column_stack([(np.array(g(x + h * e, p)) - np.array(g(x - h * e, p))).ravel()
                              / (2 * h) for e in np.eye(nx)])
        assert J.shape == fd.shape == (solver.size1_out(2), nx)  # out 2: g
        np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-6)
        # the last waypoint's clearance rows depend on its predecessor and on itself
        last_clear = slice((n - 1) * 32, n * 32)
        assert np.abs(J[last_clear, 7 * (n - 1):7 * n]).max() > 1e-3
        assert np.abs(J[last_clear, 7 * n:]).max() > 1e-3


def test_the_path_programs_clearances_against_pinocchio() -> None:
    """With every obstacle slot far away, a waypoint's clearance row is its floor term: the
    sphere centre's height (Pinocchio forward kinematics of the fitted link spheres) minus
    its radius and half its swept chord to both neighbouring waypoints (the next one is the
    waypoint itself at the end)."""
    from lgpforce.path import HELD_SPHERES, _link_spheres, _solver

    n, nq = 3, 7
    path_solver = _solver("panda", 0.04, n, PathOptions())
    s, m = path_solver.s, path_solver.m
    model = load_arm("panda", 0.04)
    data = model.createData()
    spheres = _link_spheres("panda", 0.04)

    def centres(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pin.framesForwardKinematics(model, data, q)
        cs, rs = [], []
        for frame, cents, radii in spheres:
            M = data.oMf[model.getFrameId(frame)]
            cs.extend(M.rotation @ c + M.translation for c in cents)
            rs.extend(radii)
        return np.array(cs), np.array(rs)

    rng = np.random.default_rng(3)
    Q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit, (n + 1, nq))
    far = np.zeros(18)
    far[[0, 4, 8]] = 1.0  # axes
    far[9:12] = 1e3  # a box a kilometre away
    far[12:15] = 0.01
    far[16] = 1.0
    p = np.concatenate([np.eye(3).ravel(), np.zeros(3), [0.0, 0.0, -9.81],
                        np.zeros(3 * HELD_SPHERES), np.zeros(HELD_SPHERES), np.zeros(21),
                        np.ones(nq), [0.0], np.ones(n), np.tile(far, n * s * m),
                        np.zeros(s * n * m), np.zeros(s * n), np.zeros(12 * n)])
    g = np.array(path_solver.solver.get_function("nlp_g")(Q.reshape(-1), p)).ravel()
    C = [centres(q) for q in Q]
    n_link = len(C[0][1])
    for i in range(1, n + 1):
        c, r = C[i]
        before, after = C[i - 1][0], C[min(i + 1, n)][0]
        chord = np.sqrt(np.sum((c - before) ** 2, axis=1) + np.sum((after - c) ** 2, axis=1)
                        + 1e-12)
        expected = c[:, 2] - r - 0.5 * chord
        np.testing.assert_allclose(g[(i - 1) * s:(i - 1) * s + n_link], expected, atol=1e-9)


def test_an_arms_kinematics_are_pinocchios_at_every_query(second_arm) -> None:
    """The path planner's arms keep the grasp frame and sphere centres per configuration:
    repeated queries, in any order and for either robot, give Pinocchio's values, and the
    kept arrays cannot be changed by a caller."""
    from lgpforce.path import _Arm, _link_spheres

    problem, plan, _paths = second_arm
    arms = {r["name"]: _Arm(r, problem) for r in plan["robots"]}
    ref = _Robots(plan)
    rng = np.random.default_rng(5)
    model = ref.models["left"]
    qs = [rng.uniform(model.lowerPositionLimit, model.upperPositionLimit) for _ in range(3)]
    for robot, i in [("left", 0), ("right", 0), ("left", 1), ("left", 0), ("right", 2),
                     ("right", 0)]:
        arm, m, base = arms[robot], ref.models[robot], ref.bases[robot].homogeneous
        data = m.createData()
        pin.framesForwardKinematics(m, data, qs[i])
        np.testing.assert_allclose(arm.tcp(qs[i]), ref.tcp(robot, qs[i]), atol=1e-12)
        expected = np.vstack([
            np.asarray(c) @ data.oMf[m.getFrameId(f)].rotation.T
            + data.oMf[m.getFrameId(f)].translation
            for f, c, _r in _link_spheres("panda", ref.entries[robot]["finger_opening"])])
        np.testing.assert_allclose(arm.centres(qs[i]),
                                   expected @ base[:3, :3].T + base[:3, 3], atol=1e-12)
        with pytest.raises(ValueError):
            arm.tcp(qs[i])[0, 3] = 0.0


def test_a_robots_obstacles_are_kept_per_the_other_robots_configuration(second_arm) -> None:
    """The obstacles of one robot are kept per the rules, the vise openings and the other
    robots' configurations: the same arrays whatever its own configuration (what it carries
    is not among them), new ones when the other robot moves, each equal to a fresh build."""
    from lgpforce.path import _PathPlanner

    problem, plan, _paths = second_arm
    planner = _PathPlanner(plan, problem, PathOptions())
    k = 2
    kf = plan["keyframes"][k]
    q = {r: np.asarray(v, float) for r, v in kf["q"].items()}
    rules = planner.scene.rules(k - 1, ["left"])  # while the left arm moves to keyframe k
    openings = {v.name: v.max_opening for v in problem.vises}
    rng = np.random.default_rng(3)
    limits = planner.arms["left"].lower, planner.arms["left"].upper
    own = [rng.uniform(*limits) for _ in range(3)]
    kept = [planner._obstacles("left", rules, {"left": o, "right": q["right"]}, openings)
            for o in own]
    assert kept[0] is kept[1] is kept[2]
    moved = q["right"] + 0.2
    other = planner._obstacles("left", rules, {"left": own[0], "right": moved}, openings)
    assert other is not kept[0]
    for obs, right in ((kept[0], q["right"]), (other, moved)):
        fresh = planner._obstacles_now("left", rules, {"left": own[1], "right": right}, openings)
        assert obs.names == fresh.names
        for field in ("R", "c", "half", "ro", "box", "rnd"):
            assert np.array_equal(getattr(obs, field), getattr(fresh, field))
    robot_rows = [i for i, n in enumerate(other.names) if n == "robot/right"]
    assert robot_rows and not np.array_equal(other.c[robot_rows], kept[0].c[robot_rows])


def test_the_gaps_of_a_whole_path_in_one_call_are_those_waypoint_by_waypoint(second_arm
                                                                          ) -> None:
    """With the other robots still every waypoint has the same obstacles, and a path's gaps
    come from one call: the same numbers, bit for bit, as each waypoint's own call, and
    waypoints with different obstacles are still taken one by one."""
    from lgpforce.path import _centres_along, _gaps, _gaps_along, _PathPlanner

    problem, plan, _paths = second_arm
    planner = _PathPlanner(plan, problem, PathOptions())
    kf = plan["keyframes"][2]
    q = {r: np.asarray(v, float) for r, v in kf["q"].items()}
    rules = planner.scene.rules(1, ["left"])  # while the left arm moves to keyframe 2
    openings = {v.name: v.max_opening for v in problem.vises}
    arm = planner.arms["left"]
    rng = np.random.default_rng(4)
    Q = np.array([rng.uniform(arm.lower, arm.upper) for _ in range(6)])
    Hc, radii = np.zeros((3, 0)), arm.nlp_radii
    for right in ([q["right"]] * 6, [q["right"] + 0.05 * i for i in range(6)]):
        obstacles = [planner._obstacles("left", rules, {"left": Q[i], "right": right[i]},
                                        openings) for i in range(6)]
        along = _gaps_along(_centres_along(arm, Q, Hc), radii, obstacles)
        for i in range(6):
            assert np.array_equal(along[i], _gaps(arm.centres(Q[i]), radii, obstacles[i]))
