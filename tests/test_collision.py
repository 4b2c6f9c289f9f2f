"""The coal scene collision checker: primitives, robot links, exclusions, shipped problems."""

from __future__ import annotations

import copy
import itertools
import math
import pathlib

import coal
import numpy as np
import pinocchio as pin
import pytest

from lgpforce.collision import (
    NEUTRAL_Q,
    Collision,
    SceneCollisionChecker,
    resting_pairs,
    vise_boxes,
)
from lgpforce.problem import Problem, load_problem, parse_problem, world_pose
from lgpforce.robots import (
    example_robot_data_share,
    load_arm,
    load_arm_with_collision,
    load_arm_with_geometry,
)

PROBLEMS = sorted((pathlib.Path(__file__).parent.parent / "problems").glob("*.yaml"))

#: Initial-scene collisions known in shipped problem files (none: every scene starts clear).
KNOWN_INITIAL_COLLISIONS: dict[str, set[frozenset[str]]] = {}

ROBOT = {
    "name": "left",
    "model": "panda",
    "base": {"xyz": [0.0, 0.0, 0.0]},
    "grasp": {"normal_force": 45, "pad_radius": 0.01, "mu": 0.6},
}
BASE_SCENE = {
    "format": 1,
    "name": "collision-test",
    "domain": "bottle",
    "robots": [ROBOT],
    "surfaces": [{"name": "table", "kind": "table", "centre": [0.5, 0.0, 0.0],
                  "size": [1.4, 1.4], "thickness": 0.05, "mu": 0.5}],
    "objects": [
        {"name": "bottle", "kind": "bottle", "shape": {"type": "cylinder", "radius": 0.03,
                                                       "height": 0.1},
         "mass": 0.2, "pose": {"xyz": [0.5, 0.4, 0.0]}, "on": "table"},
        {"name": "cap", "kind": "cap", "shape": {"type": "cylinder", "radius": 0.032,
                                                 "height": 0.025},
         "mass": 0.01, "attached": {"to": "bottle", "pose": {"xyz": [0.0, 0.0, 0.1]}}},
        {"name": "other", "kind": "weight", "shape": {"type": "cylinder", "radius": 0.03,
                                                      "height": 0.1},
         "mass": 0.2, "pose": {"xyz": [0.7, 0.4, 0.0]}, "on": "table"},
    ],
    "task": {"goal": ["Uncapped cap bottle"],
             "operations": {"push_twist": {"object": "cap", "wrench": [0, 0, -10, 0, 0, 0.4]}}},
}


def make_problem(**changes: object) -> Problem:
    data = copy.deepcopy(BASE_SCENE)
    data.update(copy.deepcopy(changes))
    return parse_problem(data)


def translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def pairs(found: list[Collision]) -> set[frozenset[str]]:
    return {frozenset((c.a, c.b)) for c in found}


def tcp(q: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    model = load_arm()
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
    T = data.oMf[model.getFrameId("panda_hand_tcp")].homogeneous
    return (np.eye(4) if base is None else base) @ T


@pytest.fixture(scope="module")
def scene() -> SceneCollisionChecker:
    return SceneCollisionChecker(make_problem())


# --- primitives ----------------------------------------------------------------------------


@pytest.mark.parametrize(("gap", "reported"), [(-0.01, True), (0.01, False), (-0.0005, False),
                                               (0.0, False)])
def test_cylinders_overlap_depth(scene: SceneCollisionChecker, gap: float, reported: bool) -> None:
    x = 0.5 + 2 * 0.03 + gap  # centre distance for a surface gap `gap` (negative: overlap)
    poses = {"bottle": translation(0.5, 0.4, 0.0), "other": translation(x, 0.4, 0.0),
             "cap": translation(0.5, 0.4, 0.1)}
    found = scene.check({"left": NEUTRAL_Q}, poses,
                        allowed={frozenset({"object/cap", "object/bottle"})})
    if reported:
        assert len(found) == 1, found
        assert {found[0].a, found[0].b} == {"object/bottle", "object/other"}
        assert found[0].depth == pytest.approx(-gap, abs=2e-3)
    else:
        assert found == []
    d = scene.distance("object/bottle", "object/other", object_poses=poses)
    assert d == pytest.approx(gap, abs=1e-4)


def test_object_on_table_and_sunk(scene: SceneCollisionChecker) -> None:
    cap_ok = {frozenset({"object/cap", "object/bottle"})}
    for z, deep in ((0.0, None), (0.0005, None), (-0.01, 0.01)):
        poses = {"bottle": translation(0.5, 0.4, z), "cap": translation(0.5, 0.4, z + 0.1)}
        found = scene.check(object_poses=poses, allowed=cap_ok)
        if deep is None:
            assert found == []
        else:
            assert pairs(found) == {frozenset({"object/bottle", "surface/table"})}
            assert found[0].depth == pytest.approx(deep, abs=2e-3)
            # the same contact, allowed, is not reported
            allowed = cap_ok | {frozenset({"object/bottle", "surface/table"})}
            assert scene.check(object_poses=poses, allowed=allowed) == []
            # nor with the helper's resting pairs
            assert scene.check(object_poses=poses,
                               allowed=resting_pairs(scene.problem)) == []


def test_box_object_yaw_and_offset() -> None:
    """A box object (frame at its bottom face) placed with yaw against a cylinder."""
    objects = copy.deepcopy(BASE_SCENE["objects"])
    objects[2]["shape"] = {"type": "box", "size": [0.2, 0.04, 0.05]}
    checker = SceneCollisionChecker(make_problem(objects=objects))
    yaw = np.eye(4)
    yaw[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # the box's long x axis along world y
    box = translation(0.5, 0.4 + 0.13, 0.0) @ yaw  # box spans y 0.43..0.63: 0 gap to bottle
    assert checker.check(object_poses={"other": box}, allowed=resting_pairs(checker.problem)) == []
    box = translation(0.5, 0.4 + 0.11, 0.0) @ yaw  # 2 cm into the bottle
    found = checker.check(object_poses={"other": box}, allowed=resting_pairs(checker.problem))
    assert pairs(found) == {frozenset({"object/bottle", "object/other"})}
    assert found[0].depth == pytest.approx(0.02, abs=2e-3)
    # lifted just above the 10 cm bottle it hits only the cap: its bottom face is at its frame
    box_up = translation(0.5, 0.4 + 0.11, 0.101) @ yaw
    found = checker.check(object_poses={"other": box_up}, allowed={
        frozenset({"object/cap", "object/bottle"}), frozenset({"object/bottle", "surface/table"})})
    assert pairs(found) == {frozenset({"object/cap", "object/other"})}


# --- robots --------------------------------------------------------------------------------


def test_neutral_configuration_is_free(scene: SceneCollisionChecker) -> None:
    assert scene.check({"left": NEUTRAL_Q}, allowed=resting_pairs(scene.problem)) == []


def test_hand_into_table_is_reported(scene: SceneCollisionChecker) -> None:
    q = np.array([0.0, 0.5, 0.0, -2.8, 0.0, 3.3, 0.785])
    T = tcp(q)
    assert T[2, 3] < -0.02 and T[2, 2] < -0.9  # the hand points down, its TCP below the top
    found = scene.check({"left": q}, allowed=resting_pairs(scene.problem))
    table_hits = [c for c in found if "surface/table" in (c.a, c.b)]
    assert table_hits, found
    assert all(c.a.startswith("left/") for c in table_hits)
    assert any(c.a in ("left/panda_hand", "left/panda_leftfinger", "left/panda_rightfinger")
               for c in table_hits)
    # the base link standing on the table is never reported
    assert scene.check({"left": NEUTRAL_Q}, allowed=resting_pairs(scene.problem)) == []
    assert all(c.a != "left/panda_link0" for c in found)


@pytest.fixture(scope="module")
def pinocchio_reference() -> tuple[pin.Model, pin.Data, pin.GeometryModel, pin.GeometryData]:
    model, gmodel, _ = load_arm_with_geometry("panda", 0.04)
    gmodel.addAllCollisionPairs()
    srdf = (example_robot_data_share()
            / "example-robot-data/robots/panda_description/srdf/panda.srdf")
    pin.removeCollisionPairs(model, gmodel, str(srdf))
    assert 0 < len(gmodel.collisionPairs) < 91  # the SRDF removed pairs, some remain
    return model, model.createData(), gmodel, pin.GeometryData(gmodel)


def test_base_link_against_the_surface_it_stands_on() -> None:
    # mounted 5 mm into the table top: the table is its standing surface, not a collision
    sunk = dict(ROBOT, base={"xyz": [0.0, 0.0, -0.005]})
    checker = SceneCollisionChecker(make_problem(robots=[sunk]))
    assert checker.standing_surface("left") == "table"
    assert checker.distance("left/panda_link0", "surface/table") < -0.004
    assert checker.check(allowed=resting_pairs(checker.problem)) == []
    # a mat lying on the table under the base: the robot stands on the table, the mat is hit
    mat = {"name": "mat", "kind": "mat", "centre": [0.0, 0.0, 0.005], "size": [0.3, 0.3],
           "thickness": 0.005, "mu": 0.8}
    checker = SceneCollisionChecker(make_problem(surfaces=[*BASE_SCENE["surfaces"], mat]))
    assert checker.standing_surface("left") == "table"
    found = checker.check(allowed=resting_pairs(checker.problem))
    assert pairs(found) == {frozenset({"left/panda_link0", "surface/mat"})}
    assert found[0].depth == pytest.approx(0.005, abs=1e-3)


def _finger_box_inside_link(gmodel: pin.GeometryModel, gdata: pin.GeometryData, a: str,
                            b: str) -> bool:
    """Whether every corner of some box of one body lies inside the other body's mesh hull."""
    names = {g.name.rsplit("_", 1)[0] for g in gmodel.geometryObjects}
    a, b = a.split("/")[1], b.split("/")[1]
    assert {a, b} <= names
    for box_link, mesh_link in ((a, b), (b, a)):
        meshes = [k for k, g in enumerate(gmodel.geometryObjects)
                  if g.name.startswith(mesh_link + "_") and not isinstance(g.geometry, coal.Box)]
        boxes = [k for k, g in enumerate(gmodel.geometryObjects)
                 if g.name.startswith(box_link + "_") and isinstance(g.geometry, coal.Box)]
        for m in meshes:
            hull = gmodel.geometryObjects[m].geometry
            hull.buildConvexRepresentation(False)
            M = gdata.oMg[m]
            for k in boxes:
                B = gdata.oMg[k]
                half = gmodel.geometryObjects[k].geometry.halfSide
                corners = [B.act(np.array(s) * half) for s in itertools.product((-1, 1), repeat=3)]
                point = coal.Sphere(1e-6)
                if all(coal.distance(hull.convex, coal.Transform3s(M.rotation, M.translation),
                                     point, coal.Transform3s(np.eye(3), c),
                                     _signed_request(), coal.DistanceResult()) < 0
                       for c in corners):
                    return True
    return False


def _signed_request() -> coal.DistanceRequest:
    request = coal.DistanceRequest()
    request.enable_signed_distance = True
    return request


def test_self_collisions_match_pinocchio(pinocchio_reference) -> None:
    """coal on convex hulls + SRDF exclusions agrees with pinocchio's computeCollisions."""
    model, data, gmodel, gdata = pinocchio_reference
    checker = SceneCollisionChecker(make_problem(), tolerance=0.0)
    default = SceneCollisionChecker(make_problem())
    rng = np.random.default_rng(7)
    n_colliding = n_free = 0
    for _ in range(600):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        pin.computeCollisions(model, data, gmodel, gdata, q, False)
        ref = set()
        for k, pair in enumerate(gmodel.collisionPairs):
            if gdata.collisionResults[k].isCollision():
                la = model.frames[gmodel.geometryObjects[pair.first].parentFrame].name
                lb = model.frames[gmodel.geometryObjects[pair.second].parentFrame].name
                ref.add(frozenset((f"left/{la}", f"left/{lb}")))
        ours = {p for p in pairs(checker.check({"left": q}))
                if all(n.startswith("left/") for n in p)}
        swallowed = set()
        for p in ref ^ ours:
            a, b = sorted(p)
            d = checker.distance(a, b, {"left": q})
            if abs(d) < 1e-3:
                continue  # grazing contact: either verdict is right
            # pinocchio tests mesh *surfaces*: a finger box swallowed whole by a link mesh has
            # no intersecting triangle. That is the only deep disagreement allowed.
            assert p in ours and _finger_box_inside_link(gmodel, gdata, a, b), (q, p, d)
            swallowed.add(p)
        if ref:
            n_colliding += 1
        else:
            n_free += 1
            spurious = [c for c in default.check({"left": q})
                        if c.a.startswith("left/") and c.b.startswith("left/")
                        and frozenset((c.a, c.b)) not in swallowed]
            assert spurious == [], (q, spurious)
    assert n_colliding >= 30 and n_free >= 30, (n_colliding, n_free)


def test_two_robots_reaching_the_same_point() -> None:
    right = dict(ROBOT, name="right", base={"xyz": [1.0, 0.0, 0.0], "rpy": [0, 0, math.pi]})
    problem = make_problem(robots=[ROBOT, right])
    checker = SceneCollisionChecker(problem)
    q = np.array([0.0, -0.15, 0.0, -2.85, 0.0, 3.7, 0.785])
    p_left = tcp(q)[:3, 3]
    p_right = tcp(q, problem.robot("right").base.matrix())[:3, 3]
    assert np.linalg.norm(p_left - p_right) < 0.03 and p_left[2] > 0.2
    found = checker.check({"left": q, "right": q}, allowed=resting_pairs(problem))
    between = [c for c in found if c.a.startswith("left/") and c.b.startswith("right/")]
    assert between, found
    assert any("panda_hand" in c.a or "finger" in c.a for c in between)
    assert all(c.depth > checker.tolerance for c in found)
    # reaching 4.6 cm past the midpoint: hands into hands and fingers of the other arm
    q = np.array([0.0, 0.0, 0.0, -2.7, 0.0, 3.7, 0.785])
    found = checker.check({"left": q, "right": q}, allowed=resting_pairs(problem))
    between = {(c.a, c.b) for c in found if c.a.startswith("left/") and c.b.startswith("right/")}
    assert ("left/panda_hand", "right/panda_hand") in between
    assert ("left/panda_hand", "right/panda_leftfinger") in between
    allowed = resting_pairs(problem) | {frozenset({"robot/left", "robot/right"})}
    assert not [c for c in checker.check({"left": q, "right": q}, allowed=allowed)
                if c.a.startswith("left/") and c.b.startswith("right/")]
    # at their neutral poses, the two robots are apart
    assert checker.check({"left": NEUTRAL_Q, "right": NEUTRAL_Q},
                         allowed=resting_pairs(problem)) == []


def _random_object_poses(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The bottle, the cap and the other object anywhere above the table, turned anyhow."""
    poses = {}
    for name in ("bottle", "cap", "other"):
        T = translation(*rng.uniform([0.2, -0.3, -0.02], [0.8, 0.3, 0.5]))
        T[:3, :3] = pin.rpy.rpyToMatrix(*rng.uniform(-math.pi, math.pi, 3))
        poses[name] = T
    return poses


def test_check_matches_brute_force_distances() -> None:
    """Every body pair no rule excludes: reported iff coal's signed distance < -tolerance."""
    right = dict(ROBOT, name="right", base={"xyz": [1.0, 0.0, 0.0], "rpy": [0, 0, math.pi]})
    problem = make_problem(robots=[ROBOT, right])
    checker = SceneCollisionChecker(problem)
    model = load_arm()
    rng = np.random.default_rng(11)
    bodies = [b for b in checker.bodies if b != "surface/table"]
    left = [b for b in bodies if b.startswith("left/")]
    right_links = [b for b in bodies if b.startswith("right/")]
    objects = [b for b in bodies if b.startswith("object/")]
    links = [b for b in left + right_links if not b.endswith("panda_link0")]
    checked = [*itertools.product(left, right_links), *itertools.product(left + right_links,
                                                                         objects),
               *itertools.combinations(objects, 2), *((b, "surface/table") for b in links)]
    hits = 0
    for _ in range(40):
        q0 = NEUTRAL_Q + rng.normal(0.0, 0.5, 7)
        configurations = {"left": np.clip(q0, model.lowerPositionLimit, model.upperPositionLimit),
                          "right": rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)}
        poses = _random_object_poses(rng)
        found = {frozenset((c.a, c.b)): c.depth for c in checker.check(configurations, poses)}
        for a, b in checked:
            d = checker.distance(a, b, configurations, poses)
            reported = frozenset((a, b)) in found
            if abs(d + checker.tolerance) > 2e-4:  # not at the threshold
                assert reported == (d < -checker.tolerance), (a, b, d)
            if reported:
                hits += 1
                assert found[frozenset((a, b))] == pytest.approx(-d, abs=2e-4)
    assert hits >= 10


def test_check_many_answers_each_query_as_check_does() -> None:
    """The batched check (a dense path check's samples at once) gives every query the very
    collisions ``check`` gives it alone, whatever pairs each query allows."""
    right = dict(ROBOT, name="right", base={"xyz": [1.0, 0.0, 0.0], "rpy": [0, 0, math.pi]})
    checker = SceneCollisionChecker(make_problem(robots=[ROBOT, right]))
    model = load_arm()
    rng = np.random.default_rng(5)
    hand = {frozenset({"object/bottle", "robot/left"})}
    stack = {frozenset({"object/cap", "object/bottle"})}
    queries = []
    for k in range(30):
        configurations = {"left": rng.uniform(model.lowerPositionLimit, model.upperPositionLimit),
                          "right": rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)}
        poses = _random_object_poses(rng)
        if k % 2:  # the bottle through the left hand, the cap on it: contacts to allow
            bottle = translation(*(tcp(configurations["left"])[:3, 3] - [0.0, 0.0, 0.05]))
            poses |= {"bottle": bottle, "cap": bottle @ translation(0, 0, 0.1)}
        queries.append((configurations, poses, [frozenset(), hand, stack, hand | stack][k % 4],
                        None))
    one_by_one = [checker.check(q, p, a, v) for q, p, a, v in queries]
    assert checker.check_many(queries) == one_by_one
    assert sum(bool(found) for found in one_by_one) >= 10  # the queries do collide
    assert checker.check_many([]) == []


def test_allowed_robot_object_contacts(scene: SceneCollisionChecker) -> None:
    hand = tcp(NEUTRAL_Q)
    bottle = translation(*(hand[:3, 3] - [0.0, 0.0, 0.05]))  # the bottle through the fingers
    poses = {"bottle": bottle, "cap": bottle @ translation(0, 0, 0.1)}
    base_allowed = {frozenset({"object/cap", "object/bottle"})}
    found = scene.check({"left": NEUTRAL_Q}, poses, allowed=base_allowed)
    with_hand = {c.a for c in found if c.b == "object/bottle"}
    assert with_hand and all(a.startswith("left/") for a in with_hand), found
    # any link of the robot
    allowed = base_allowed | {frozenset({"object/bottle", "robot/left"})}
    found = scene.check({"left": NEUTRAL_Q}, poses, allowed=allowed)
    assert not [c for c in found if "object/bottle" in (c.a, c.b)]
    # one specific link only
    link = sorted(with_hand)[0]
    found = scene.check({"left": NEUTRAL_Q}, poses,
                        allowed=base_allowed | {frozenset({"object/bottle", link})})
    assert {c.a for c in found if c.b == "object/bottle"} == with_hand - {link}
    # resting_pairs with a robot as the support
    found = scene.check({"left": NEUTRAL_Q}, poses,
                        allowed=resting_pairs(scene.problem, {"bottle": "left"}))
    assert not [c for c in found if "object/bottle" in (c.a, c.b)]
    # the masks of allowed pairs are kept per set: a generator of the same pairs, a repeated
    # query and a fresh checker agree
    kept = scene.check({"left": NEUTRAL_Q}, poses, allowed=base_allowed)
    again = scene.check({"left": NEUTRAL_Q}, poses, allowed=(p for p in base_allowed))
    fresh = SceneCollisionChecker(scene.problem).check({"left": NEUTRAL_Q}, poses,
                                                       allowed=base_allowed)
    assert kept == again == fresh and {c.a for c in fresh if c.b == "object/bottle"} == with_hand


def test_unknown_names_are_errors(scene: SceneCollisionChecker) -> None:
    for _ in range(2):  # a bad pair is not kept as a mask
        with pytest.raises(ValueError, match="unknown body"):
            scene.check(allowed={frozenset({"object/botle", "robot/left"})})
    with pytest.raises(ValueError, match="unknown robot"):
        scene.check({"lfet": NEUTRAL_Q})
    with pytest.raises(ValueError, match="shape"):
        scene.check({"left": np.zeros(6)})
    with pytest.raises(ValueError, match="unknown object"):
        scene.check(object_poses={"bottel": np.eye(4)})


# --- vise ----------------------------------------------------------------------------------


def test_vise_jaws_close_on_the_block() -> None:
    problem = load_problem(next(p for p in PROBLEMS if p.stem == "cutting_vise_block"))
    checker = SceneCollisionChecker(problem)
    vise = problem.vises[0]
    sizes = {part: size for part, size, _ in vise_boxes(problem, vise, 0.05)}
    assert set(sizes) == {"jaw+y", "jaw-y", "pedestal"}
    allowed = {frozenset({"object/block", "vise/vise"})}
    others = resting_pairs(problem) - allowed
    # the 5 cm block: free at 5 cm (touching), squeezed 1 cm per jaw at 3 cm
    assert checker.check(allowed=others, vise_openings={"vise": 0.05}) == []
    found = checker.check(allowed=others, vise_openings={"vise": 0.03})
    assert pairs(found) == {frozenset({"object/block", "vise/vise"})}
    assert found[0].depth == pytest.approx(0.01, abs=2e-3)
    # the block rests on the vise floor (pedestal top): sunk 1 cm, it is reported
    sunk = world_pose(problem, "block") @ translation(0, 0, -0.01)
    found = checker.check(object_poses={"block": sunk}, allowed=others)
    assert pairs(found) == {frozenset({"object/block", "vise/vise"})}
    with pytest.raises(ValueError, match="opening"):
        checker.check(vise_openings={"vise": 0.2})


# --- shipped problems ----------------------------------------------------------------------


@pytest.mark.parametrize("path", PROBLEMS, ids=[p.stem for p in PROBLEMS])
def test_shipped_initial_scene_is_collision_free(path: pathlib.Path) -> None:
    problem = load_problem(path)
    checker = SceneCollisionChecker(problem)
    configurations = {r.name: NEUTRAL_Q for r in problem.robots}
    poses = {o.name: world_pose(problem, o.name) for o in problem.objects}
    found = checker.check(configurations, poses, allowed=resting_pairs(problem))
    assert pairs(found) == KNOWN_INITIAL_COLLISIONS.get(path.stem, set()), [str(c) for c in found]


def test_the_bounding_box_prefilter_drops_no_collision_and_most_pairs() -> None:
    """What keeps a check cheap without a timing: the world bounding-box test sends coal a
    small share of the candidate pairs, and never drops one coal finds colliding (every pair
    sent to coal gives the same collisions), for random configurations of two robots."""
    problem = load_problem(next(p for p in PROBLEMS if p.stem == "bottle_fixturing_two_arms"))
    checker = SceneCollisionChecker(problem)
    model = load_arm()
    rng = np.random.default_rng(3)
    allowed = ~checker._allowed_mask(resting_pairs(problem))
    passed, hits = 0, 0
    for _ in range(100):
        configurations = {r.name: rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
                          for r in problem.robots}
        T = checker._place(configurations, None, None)
        overlap = checker._aabb_overlap(T)
        found = checker._collisions(T, overlap & allowed)
        assert found == checker._collisions(T, allowed)
        assert found == checker.check(configurations, allowed=resting_pairs(problem))
        passed += int(overlap.sum())
        hits += bool(found)
    assert passed < 0.2 * 100 * len(checker._pairs_i)
    assert hits >= 10  # some configurations do collide


def test_robot_placements_are_pinocchios_at_every_query() -> None:
    """A checker keeps each robot's geometry placements per configuration: queries that
    repeat configurations, in any order and for either robot, give Pinocchio's placements."""
    right = dict(ROBOT, name="right", base={"xyz": [1.0, 0.0, 0.0], "rpy": [0, 0, math.pi]})
    problem = make_problem(robots=[ROBOT, right])
    checker = SceneCollisionChecker(problem)
    model, gmodel = load_arm_with_collision("panda", problem.robot("left").finger_opening)
    data, gdata = model.createData(), gmodel.createData()
    rng = np.random.default_rng(3)
    qs = [rng.uniform(model.lowerPositionLimit, model.upperPositionLimit) for _ in range(3)]
    for a, b in [(0, 0), (1, 0), (0, 1), (2, 2), (0, 0), (1, 2)]:
        T = checker._place({"left": qs[a], "right": qs[b]}, None, None)
        for robot, q in (("left", qs[a]), ("right", qs[b])):
            rg = next(r for r in checker._robots if r.name == robot)
            pin.updateGeometryPlacements(model, data, gmodel, gdata, q)
            base = problem.robot(robot).base.matrix()
            expected = np.array([base @ m.homogeneous for m in gdata.oMg])
            assert np.allclose(T[rg.first_geom:rg.first_geom + len(expected)], expected,
                               atol=1e-12), (robot, a, b)
