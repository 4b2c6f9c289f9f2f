"""One skeleton, one NLP: the paper's main strategies solve and verify; impossible ones fail
for the physical reason; one physical number flips a verdict."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lgpforce import SkeletonError, load_problem, solve_skeleton, verify
from lgpforce.problem import Handle

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
SKELETONS = ROOT / "skeletons"


def solve(problem_file: str, skeleton: str, **kw):
    problem = load_problem(PROBLEMS / problem_file)
    sk = str(SKELETONS / skeleton) if skeleton.endswith(".txt") else skeleton
    return problem, solve_skeleton(problem, sk, **kw)


def fixturing(result) -> list[str]:
    return [op["decision"]["fixturing"] for op in result.plan["forceful_operations"]]


@pytest.mark.parametrize(("problem_file", "skeleton", "fixture"), [
    ("bottle_fixturing_one_arm.yaml", "bottle_vise.txt", "vise vise"),
    ("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt", "held by left on table"),
    ("bottle_robust_surfaces.yaml", "bottle_red_mat_palm.txt", "surface on red_mat"),
    ("nut_weight_spanner.yaml", "nut_weight_spanner.txt", "weight on table"),
    ("cutting_vise_block.yaml", "cutting_vise_side.txt", "vise vise"),
], ids=["bottle-vise", "bottle-second-arm", "bottle-red-mat-palm", "nut-spanner-weight",
        "cutting-block-vise-side-grasp"])
def test_main_strategies_solve_and_verify(problem_file: str, skeleton: str, fixture: str) -> None:
    problem, result = solve(problem_file, skeleton)
    assert result.solved, result.summary()
    assert set(fixturing(result)) == {fixture}
    # the certificate alone re-verifies, after a JSON round trip
    plan = json.loads(json.dumps(result.plan))
    report = verify(plan, problem)
    assert report.ok, str(report)
    assert report.checks > 20
    for op in plan["forceful_operations"]:
        assert all(joint["value"] <= joint["limit"] * (1 + 1e-5) + 1e-9 for joint in op["chain"])


def test_second_arm_and_table_share_the_load_in_static_equilibrium() -> None:
    _problem, result = solve("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt")
    op = result.plan["forceful_operations"][0]
    names = [j["name"] for j in op["chain"]]
    assert names == ["right grasp on cap", "right joints", "left grasp on bottle", "left joints",
                     "bottle-table"]
    # the bottle (with its cap) is in equilibrium: what the grasp and the table transmit to it
    # balances the exerted push-twist and its weight
    held = next(j for j in op["chain"] if j["name"] == "left grasp on bottle")
    table = next(j for j in op["chain"] if j["name"] == "bottle-table")
    weight = np.array([0.0, 0.0, -0.21 * 9.81])
    exerted = np.array(op["exerted_wrench_world"])
    forces = (np.array(held["transmitted_wrench_world"][:3])
              + np.array(table["transmitted_wrench_world"][:3]) + exerted[:3] + weight)
    assert np.abs(forces).max() < 1e-6
    # the low-friction table alone could not resist the 0.4 N*m twist: the grasp takes part
    # of the twist (about the vertical)
    assert abs(held["transmitted_wrench_world"][5]) > 0.05


def test_surface_fixturing_on_the_low_friction_table_is_infeasible() -> None:
    _problem, result = solve("bottle_fixturing_two_arms.yaml", "bottle_table.txt")
    assert not result.solved
    assert any("bottle-table limit surface" in r for r in result.reasons), result.reasons


def test_the_certificate_of_a_failed_solve_is_written_when_first_read() -> None:
    """A failed solve's certificate (the point where it failed, its violations) is written
    on first access of ``plan``, and is then what writing it at once gives: for a skeleton
    the stability bound prunes (on its lean compile), the certificate of the bound's verdict
    on the whole program."""
    from lgpforce.nlp import SolveOptions, build_program
    from lgpforce.plan import certificate
    from lgpforce.planner import bounded, compile_skeleton

    problem, result = solve("bottle_fixturing_two_arms.yaml", "bottle_table.txt")
    assert not result.solved and callable(result._plan)
    plan = result.plan
    assert result.plan is plan and not callable(result._plan)
    c = compile_skeleton(problem, str(SKELETONS / "bottle_table.txt"))
    eager = certificate(bounded(c, build_program(c, SolveOptions()), SolveOptions(), 0.0))
    assert plan["violations"] == eager["violations"] and plan["status"] == "infeasible"
    assert plan["keyframes"] == eager["keyframes"] and len(plan["keyframes"]) == 3  # + start
    assert "certificate" in plan["timing"]["phases"]


def test_raising_the_table_friction_makes_table_fixturing_feasible() -> None:
    problem = load_problem(PROBLEMS / "bottle_fixturing_two_arms.yaml")
    table = problem.surfaces[0].model_copy(update={"mu": 0.5})
    raised = problem.model_copy(update={"surfaces": [table, *problem.surfaces[1:]]})
    result = solve_skeleton(raised, str(SKELETONS / "bottle_table.txt"))
    assert result.solved, result.summary()
    assert fixturing(result) == ["surface on table"]
    push = result.plan["forceful_operations"][0]["decision"]["extra_down_force"]
    # mu N >= t_z / (0.6 R): N >= 0.4 / (0.6 * 0.03 * 0.5) = 44.4 N, of which 10 N is the task
    # push and 2.06 N the weight of bottle and cap
    assert push >= 44.4 - 10.0 - 0.21 * 9.81 - 1e-3


def test_knife_top_grasp_far_from_the_blade_under_5N_is_infeasible() -> None:
    problem = load_problem(PROBLEMS / "cutting_knife_top_hard.yaml")
    knife = problem.object("knife")
    far = knife.model_copy(update={"handle": Handle(axis="x", start=-0.13, end=-0.09,
                                                    width=0.02)})
    objects = [far if o.name == "knife" else o for o in problem.objects]
    result = solve_skeleton(problem.model_copy(update={"objects": objects}),
                            str(SKELETONS / "cutting_top.txt"))
    assert not result.solved
    assert any("left grasp on knife limit surface" in r for r in result.reasons), result.reasons


def test_placing_into_the_occupied_vise_is_infeasible() -> None:
    _problem, result = solve("cutting_vise_block.yaml", "pick left cucumber; place left "
                             "cucumber vise", require_goal=False)
    assert not result.solved
    assert any("cucumber clear of block" in r for r in result.reasons), result.reasons


def test_twisting_beyond_the_wrist_torque_limit_is_infeasible() -> None:
    # 12.5 N*m about the vertical through the hand loads panda_joint7 (12 N*m) fully
    _problem, result = solve("nut_weight_spanner.yaml",
                             "pick left weight; place left weight beam; hand_twist left nut bolt")
    assert not result.solved
    # found by the stability bound: the moment about the grasp axis is joint 7's torque
    assert "left twisting nut: wrist torque about the grasp axis" in result.reasons[0]
    assert "value 1.04 > 1" in result.reasons[0]  # 12.5 / 12


def test_a_grasp_out_of_reach_is_rejected_before_the_nlp() -> None:
    """The spanner lies 1.4 m from the right arm's shoulder: no top grasp on it is within
    the arm's reach, whatever its joints do. The reach bound says so with the distance
    computed here by hand (the problem's base and spanner poses, the Panda's link offsets
    from Pinocchio's model, the grasp offsets at the corners of the family's box), and no
    Ipopt iteration runs, no guess after it asks for numeric IK (an unreachable target
    costs a failed IK of every restart), and none is solved (the bound judges the lean
    compile, which needs no configuration's guess here); the same pick by the left arm,
    0.5 m away, is not rejected by it."""
    import itertools

    from lgpforce import ik, planner
    from lgpforce.grasps import grasp_family
    from lgpforce.nlp import Compiler
    from lgpforce.robots import load_arm

    asked = []
    ik_guess = Compiler.ik_guess

    def counted(self, robot, *args, **kwargs):
        before = self.robots[robot].q_guess
        ik_guess(self, robot, *args, **kwargs)
        asked.append((self.k, bool(self.unreachable), self.robots[robot].q_guess is not before))

    skeleton = "pick left beam top; pick right spanner top; tool_twist right spanner nut bolt"
    ik._SOLVED.clear()
    Compiler.ik_guess = counted
    try:
        problem, result = solve("nut_second_arm.yaml", skeleton)
        assert len(ik._SOLVED) == 1  # the whole program's initial point: the left pick's
        planner.clear_programs()
        ik._SOLVED.clear()
        asked.clear()
        lean = solve_skeleton(problem, skeleton, bound_first=True)
        assert len(ik._SOLVED) == 0  # the lean compile needs no configuration's guess
        assert lean.reasons == result.reasons
    finally:
        Compiler.ik_guess = ik_guess
    assert [k for k, _, deferred in asked if deferred] == [1]  # the left pick's only
    # the right pick and its twist (keyframe and turned configuration) asked, and skipped
    assert {k for k, out, _ in asked if out} == {2, 3}
    assert all(out for k, out, _ in asked if k >= 2)
    assert not result.solved and result.solve.iterations == 0
    assert result.solve.status == "infeasible (reach bound)"
    (violation,) = result.solve.violations
    assert violation.label.startswith("right hand at top grasp on spanner (reach bound")
    assert violation.keyframe == 2 and violation.kind == "kinematics"
    model = load_arm("panda", problem.robot("right").finger_opening)
    tcp = model.frames[model.getFrameId("panda_hand_tcp")]
    radius = (sum(np.linalg.norm(model.jointPlacements[j].translation) for j in range(2, 8))
              + np.linalg.norm(tcp.placement.translation))
    base = problem.robot("right").base.matrix()
    shoulder = base[:3, :3] @ model.jointPlacements[1].translation + base[:3, 3]
    spanner = problem.object("spanner")
    family = grasp_family(spanner, "top", 0.08)
    offset = max(np.linalg.norm(family.pose(np.array(c))[1])
                 for c in itertools.product(*zip(family.lower, family.upper, strict=True)))
    expected = np.linalg.norm(spanner.pose.matrix()[:3, 3] - shoulder) - offset
    assert violation.limit == pytest.approx(radius, abs=1e-12)
    assert violation.value == pytest.approx(expected, abs=1e-9)
    assert violation.value > violation.limit
    _problem, left = solve("nut_second_arm.yaml", "pick left spanner top", require_goal=False)
    assert left.solved


def _grasp_families() -> list:
    """Every grasp family (at the Panda's 8 cm opening) of every object of every problem."""
    from lgpforce.grasps import GraspError, grasp_family

    out = []
    for path in sorted(PROBLEMS.glob("*.yaml")):
        for obj in load_problem(path).objects:
            for family in obj.grasps:
                try:
                    out.append(grasp_family(obj, family, 0.08))
                except GraspError:
                    continue
    assert len(out) >= 20
    return out


def test_no_grasp_lies_farther_from_its_object_than_the_reach_bound_assumes() -> None:
    """``GraspFamily.max_offset`` (from the corners of the parameter box) bounds the grasp
    frame's distance from the object's origin at 2,000 random parameters of every family on
    every object of every problem, and is reached at a corner."""
    rng = np.random.default_rng(2)
    for fam in _grasp_families():
        bound = fam.max_offset()
        params = rng.uniform(fam.lower, fam.upper, size=(2000, len(fam.names)))
        far = max(np.linalg.norm(fam.pose(p)[1]) for p in params)
        assert far <= bound + 1e-12
        assert far >= bound - 0.05  # the corners are where it is attained


def test_grasp_poses_at_once_are_each_pose() -> None:
    """``GraspFamily.poses`` (the grasp guess's grid at once) gives each row's ``pose`` bit
    for bit, proper rotations, at 200 random parameters of every family on every object of
    every problem."""
    rng = np.random.default_rng(5)
    for fam in _grasp_families():
        params = rng.uniform(fam.lower, fam.upper, size=(200, len(fam.names)))
        R, p = fam.poses(params)
        assert R.shape == (200, 3, 3) and p.shape == (200, 3)
        for i, row in enumerate(params):
            R_i, p_i = fam.pose(row)
            assert np.array_equal(R[i], R_i) and np.array_equal(p[i], p_i)
        np.testing.assert_allclose(R.transpose(0, 2, 1) @ R,
                                   np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize(("skeleton", "message"), [
    ("pick left bottle; fly left", "unknown action 'fly'"),
    ("pick left", "expected pick <robot> <object> [<grasp>]"),
    ("pick left teapot", "'teapot' is not a known object"),
    ("grasp_twist left cap bottle; remove_cap left cap bottle; contact_twist left palm cap "
     "bottle", "the problem forbids 'contact_twist'"),
])
def test_bad_skeletons_are_rejected(skeleton: str, message: str) -> None:
    problem = load_problem(PROBLEMS / "bottle_fixturing_two_arms.yaml")
    with pytest.raises(SkeletonError, match=re.escape(message)):
        solve_skeleton(problem, skeleton)


def test_skeleton_that_misses_the_goal_is_reported() -> None:
    _problem, result = solve("bottle_fixturing_two_arms.yaml", "pick right bottle")
    assert not result.solved
    assert result.reasons == ["the skeleton does not reach the goal: Uncapped cap bottle"]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lgpforce.cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_cli_solve_writes_a_plan_that_verify_accepts(tmp_path: Path) -> None:
    out = tmp_path / "plan.json"
    result = _cli("solve", str(PROBLEMS / "bottle_fixturing_one_arm.yaml"), "--skeleton",
                  str(SKELETONS / "bottle_vise.txt"), "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    assert json.loads(out.read_text())["status"] == "solved"
    check = _cli("verify", str(out))
    assert check.returncode == 0 and "plan verified" in check.stdout


def test_cli_solve_exit_codes(tmp_path: Path) -> None:
    problem = str(PROBLEMS / "bottle_fixturing_two_arms.yaml")
    bad = _cli("solve", problem, "--skeleton", "pick left teapot")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "'teapot' is not a known object" in bad.stderr
    infeasible = _cli("solve", problem, "--skeleton", str(SKELETONS / "bottle_table.txt"))
    assert infeasible.returncode == 1
    assert "bottle-table limit surface" in infeasible.stdout


def test_cli_bad_outputs_and_limits_exit_2_before_any_work(tmp_path: Path) -> None:
    """Outputs that cannot be written and limits that allow nothing are refused before the
    search runs (no plan is computed and then lost); a missing directory is created."""
    from lgpforce.cli import main

    problem = str(PROBLEMS / "nut_fingers.yaml")
    blocker = tmp_path / "file"
    blocker.write_text("")
    cases = [(["solve", problem, "--out", str(tmp_path)], "is a directory; expected a file"),
             (["solve", problem, "--out", str(blocker / "plan.json")], "is a file, so"),
             (["solve", problem, "--html", str(tmp_path)], "--html:"),
             (["solve", problem, "--max-length", "0"], "--max-length: expected a positive"),
             (["skeletons", problem, "--max-length", "-2"], "--max-length:"),
             (["solve", problem, "--time-limit", "-5"], "--time-limit: expected seconds > 0"),
             (["simulate", "plan.json", "--mjcf", str(blocker)], "is a file; expected a dir"),
             (["export", "plan.json", "--out", "x.txt"], "expected a .json or .csv file")]
    for argv, message in cases:
        result = _cli(*argv)
        assert result.returncode == 2 and "Traceback" not in result.stderr, argv
        assert message in result.stderr and "searching" not in result.stderr, argv
    out = tmp_path / "new" / "dir" / "plan.json"
    assert main(["solve", problem, "--quiet", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["status"] == "solved"


def test_cli_a_plan_checked_against_another_problem(tmp_path: Path) -> None:
    """A plan read with ``--problem`` of another domain, or naming objects the problem lacks,
    is refused (exit 2); of a problem with the same scene but another task, verify fails on
    the task wrench (the loose nut's 3 N*m plan is not a plan for the 12.5 N*m nut)."""
    out = tmp_path / "plan.json"
    assert _cli("solve", str(PROBLEMS / "nut_fingers.yaml"), "--quiet", "--out",
                str(out)).returncode == 0
    other = _cli("verify", str(out), "--problem", str(PROBLEMS / "bottle_fixturing_two_arms.yaml"))
    assert other.returncode == 2 and "Traceback" not in other.stderr
    assert "the plan is for the nut domain" in other.stderr
    plan = json.loads(out.read_text())
    plan["keyframes"][1]["objects"]["teapot"] = plan["keyframes"][1]["objects"]["nut"]
    (tmp_path / "teapot.json").write_text(json.dumps(plan))
    teapot = _cli("view", str(tmp_path / "teapot.json"), "--html", str(tmp_path / "a.html"))
    assert teapot.returncode == 2 and "names the object 'teapot'" in teapot.stderr
    assert not (tmp_path / "a.html").exists()
    tight = _cli("verify", str(out), "--problem", str(PROBLEMS / "nut_weight_spanner.yaml"))
    assert tight.returncode == 1
    assert "the plan's task wrench [0.0, 0.0, 0.0, 0.0, 0.0, 3.0] is not the problem's [0.0, " \
           "0.0, 0.0, 0.0, 0.0, 12.5]" in tight.stdout
    (tmp_path / "list.json").write_text("[]")
    listed = _cli("verify", str(tmp_path / "list.json"))
    assert listed.returncode == 2 and "expected a JSON object" in listed.stderr


def test_a_rejected_skeleton_reports_the_whole_call_as_its_time() -> None:
    """A skeleton the stability bound rejects: its certificate's total time is the whole
    solve_skeleton call (compile, build, bound), not the bound's few milliseconds alone."""
    problem = load_problem(PROBLEMS / "bottle_fixturing_two_arms.yaml")
    result = solve_skeleton(problem, str(SKELETONS / "bottle_table.txt"))
    assert not result.solved and result.solve.status == "infeasible (stability bound)"
    timing = result.plan["timing"]
    before = sum(v for k, v in timing["phases"].items() if k != "certificate")
    assert timing["total_seconds"] == result.seconds
    assert before <= timing["total_seconds"] + 1e-9
    assert timing["total_seconds"] > result.solve.seconds  # more than the bound's own time


def test_time_by_phase_lists_the_phases_in_pipeline_order_with_their_shares() -> None:
    from lgpforce.planner import time_by_phase

    line = time_by_phase({"paths": 1.0, "solve": 2.5, "compile": 0.5, "search": 0.001,
                          "custom": 1.0})
    # pipeline order, unknown phases last, phases under 5 ms left out; shares of the total
    assert line == ("time by phase: compile 0.50 s (10%), solve 2.50 s (50%), "
                    "paths 1.00 s (20%), custom 1.00 s (20%)")
    assert time_by_phase({}) == ""


def test_the_quick_exit_stops_a_live_viewer_and_reports_a_failed_flush(monkeypatch) -> None:
    """``cli.console`` after a quick-exit command: a live viewer that a closed pipe kept from
    being stopped is stopped, the path worker too, and a final flush that fails gives 120
    (as Python's own exit) instead of the command's code; other commands exit normally."""
    import types

    from lgpforce import cli, path_worker

    calls: list[str] = []
    viewer = types.SimpleNamespace(stop_live_viewers=lambda: calls.append("viewer"))
    monkeypatch.setitem(sys.modules, "lgpforce.viewer", viewer)
    monkeypatch.setattr(path_worker, "shutdown", lambda: calls.append("worker"))
    monkeypatch.setattr(cli, "main", lambda argv: 0)
    monkeypatch.setattr(cli, "_SET_BLAS_THREADS", False)  # what console() sets is undone after
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS")

    def exit_(code: int) -> None:
        raise SystemExit(("os._exit", code))

    monkeypatch.setattr("os._exit", exit_)

    class Broken:
        def flush(self) -> None:
            raise OSError(28, "No space left on device")

    def run(argv: list[str]) -> object:
        monkeypatch.setattr(sys, "argv", ["lgpforce", *argv])
        with pytest.raises(SystemExit) as info:
            cli.console()
        return info.value.code

    assert run(["solve", "p.yaml"]) == ("os._exit", 0) and calls == ["worker", "viewer"]
    monkeypatch.setattr(sys, "stdout", Broken())
    assert run(["verify", "plan.json"]) == ("os._exit", 120)
    calls.clear()
    assert run(["view", "plan.json"]) == 0 and calls == []  # a normal exit


def test_the_command_runs_one_blas_thread_unless_told(monkeypatch) -> None:
    """``cli.console`` sets ``OPENBLAS_NUM_THREADS=1`` where it is unset (before numpy and
    CasADi load their BLAS; the processes it starts inherit it) and keeps a value the user set,
    also one given through ``OMP_NUM_THREADS`` (which OpenBLAS reads when its own variable is
    unset); the environment ``lgpforce bench`` starts the commands it compares with leaves out
    only the default it set (each command sets its own)."""
    import os

    from lgpforce import cli

    seen: list[str | None] = []
    monkeypatch.setattr(cli, "main", lambda argv: seen.append(
        os.environ.get("OPENBLAS_NUM_THREADS")) or 0)
    monkeypatch.setattr(cli, "_SET_BLAS_THREADS", False)
    for name in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS"):
        monkeypatch.setenv(name, "")  # (so that the teardown restores it)
        monkeypatch.delenv(name)
    monkeypatch.setattr(sys, "argv", ["lgpforce", "view", "plan.json"])  # a normal exit
    with pytest.raises(SystemExit):
        cli.console()
    assert seen == ["1"] and os.environ["OPENBLAS_NUM_THREADS"] == "1"
    assert "OPENBLAS_NUM_THREADS" not in cli.started_environment()
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    cli._SET_BLAS_THREADS = False
    with pytest.raises(SystemExit):
        cli.console()
    assert seen == ["1", "3"] and cli.started_environment()["OPENBLAS_NUM_THREADS"] == "3"
    monkeypatch.delenv("OPENBLAS_NUM_THREADS")
    monkeypatch.setenv("OMP_NUM_THREADS", "4")  # the user's choice for OpenBLAS too
    cli._SET_BLAS_THREADS = False
    with pytest.raises(SystemExit):
        cli.console()
    assert seen == ["1", "3", None] and "OPENBLAS_NUM_THREADS" not in os.environ


def test_two_objects_footprints_are_one_group_of_disc_pair_gaps() -> None:
    """Placing the cucumber into the vise where the block stands: one group keeps the two
    footprints apart, a row per pair of discs (the cucumber's outer), each the squared
    distance of the disc centres less the squared sum of their radii and the clearance,
    computed here from the objects' shapes and poses at the guess."""
    import casadi as ca

    from lgpforce.nlp import CLEARANCE
    from lgpforce.planner import compile_skeleton
    from lgpforce.problem import world_pose
    from lgpforce.scene import footprint_discs

    problem = load_problem(ROOT / "problems" / "cutting_vise_block.yaml")
    c = compile_skeleton(problem, "pick left cucumber top; place left cucumber vise")
    (group,) = [g for g in c.groups if g.label.endswith("cucumber clear of block")]
    x0 = c._initial()
    rows = np.array(ca.Function("rows", [ca.vertcat(*c._x)], [group.expr])(x0)).reshape(-1)
    cucumber, block = problem.object("cucumber"), problem.object("block")
    (c1, r1), (c2, r2) = footprint_discs(cucumber), footprint_discs(block)
    R_c, p_c = (np.array(c.guess(v)) for v in c.pose("cucumber"))
    T_b = world_pose(problem, "block")
    mine = [R_c @ np.array([d[0], d[1], 0.0]) + p_c.reshape(3) for d in c1]
    theirs = [T_b[:3, :3] @ np.array([d[0], d[1], 0.0]) + T_b[:3, 3] for d in c2]
    expected = [float(np.sum((a[:2] - b[:2]) ** 2)) - (r1 + r2 + CLEARANCE) ** 2
                for a in mine for b in theirs]
    assert len(expected) == len(c1) * len(c2) > 1
    np.testing.assert_allclose(rows, expected, atol=1e-12)
