"""The Python API refuses bad input with an exception that names the argument and what was
expected (never a deep KeyError or a silently wrong answer), and accepts what the docs say it
takes (a skeleton file as a ``Path``)."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest

import lgpforce
from lgpforce import SolveOptions, load_plan, load_problem, register_operator, solve_skeleton
from lgpforce import verify as verify_plan
from lgpforce.operators import operators
from lgpforce.search import search

ROOT = Path(__file__).resolve().parents[1]
NUT = ROOT / "problems" / "nut_fingers.yaml"


@pytest.fixture(scope="module")
def nut():
    problem = load_problem(NUT)
    # a skeleton file given as a Path, as the docs allow
    result = solve_skeleton(problem, ROOT / "skeletons" / "nut_fingers.txt", paths=False)
    assert result.solved, result.reasons
    return problem, result.plan


@pytest.mark.parametrize("margin", [1.5, -0.5, math.nan, math.inf, True, "0.5", None])
def test_a_margin_outside_the_chance_levels_is_refused(nut, margin) -> None:
    with pytest.raises(ValueError, match=r"margin: expected a chance-constraint level in \[0, 1\]"):
        solve_skeleton(nut[0], "hand_twist left nut bolt top", margin=margin)


def test_wrong_argument_types_name_what_was_expected(nut) -> None:
    problem, _plan = nut
    with pytest.raises(TypeError, match="options: expected SolveOptions, got dict"):
        solve_skeleton(problem, "hand_twist left nut bolt top", options={"seed": 1})
    with pytest.raises(TypeError, match="expected a Problem"):
        solve_skeleton(str(NUT), "hand_twist left nut bolt top")
    with pytest.raises(lgpforce.SkeletonError, match="expected a skeleton"):
        solve_skeleton(problem, 3)
    with pytest.raises(TypeError, match="expected a plan certificate"):
        verify_plan(None)
    with pytest.raises(TypeError, match="search: expected a Problem"):
        search(str(NUT))
    with pytest.raises(lgpforce.SkeletonError, match="expected the skeleton's text, got NoneType"):
        lgpforce.parse_skeleton(None)


@pytest.mark.parametrize("field, value", [("hessian", "bogus"), ("tol", -1.0), ("seeds", 0),
                                          ("seed", -1), ("seed", "a"), ("max_iter", 1.5)])
def test_bad_solve_options_are_refused(field, value) -> None:
    with pytest.raises(ValueError, match=f"SolveOptions.{field}: expected"):
        SolveOptions(**{field: value})


@pytest.mark.parametrize("kw, message", [
    ({"max_length": 0}, "max_length: expected a positive"), ({"max_length": 2.5}, "max_length"),
    ({"time_limit": -1}, "time_limit: expected seconds > 0"), ({"seed": "a"}, "seed:"),
    ({"cost_threshold": math.nan}, "cost_threshold: expected a cost >= 0"),
    ({"cost_threshold": -1}, "cost_threshold")])
def test_bad_search_arguments_are_refused_before_searching(nut, kw, message) -> None:
    with pytest.raises(ValueError, match=message):
        search(nut[0], **kw)


def test_verify_reports_another_problems_plan_and_a_gutted_or_broken_certificate(nut) -> None:
    """A plan checked against another problem, one with its forceful operation removed (a
    twist nothing checks), and one with a keyframe's configuration missing all fail
    verification with a reason instead of passing or raising."""
    problem, plan = nut
    assert verify_plan(plan, problem).ok
    assert verify_plan(plan, NUT).ok  # the problem's file will do
    other = verify_plan(plan, load_problem(ROOT / "problems" / "bottle_fixturing_two_arms.yaml"))
    assert not other.ok and "not a plan of problem 'bottle-fixturing-two-arms'" in str(other)
    gutted = copy.deepcopy(plan)
    gutted["forceful_operations"] = []
    report = verify_plan(gutted, problem)
    assert not report.ok
    assert "keyframe 1 hand_twist left nut bolt: the forceful action has no operation" \
        in str(report)
    broken = copy.deepcopy(plan)
    del broken["keyframes"][1]["q"]
    report = verify_plan(broken, problem)
    assert not report.ok and "the certificate is malformed (KeyError: 'q')" in str(report)


def test_the_checkers_forceful_actions_are_the_planners() -> None:
    from lgpforce.planner import FORCEFUL
    from lgpforce.verify import FORCEFUL_ACTIONS

    assert FORCEFUL_ACTIONS == FORCEFUL


def test_load_plan_names_a_file_that_is_not_json(tmp_path) -> None:
    bad = tmp_path / "plan.json"
    bad.write_text("format: 1\n")
    with pytest.raises(ValueError, match=f"{bad}: not JSON"):
        load_plan(bad)


@pytest.mark.parametrize("kw, message", [
    ({"name": "lift", "params": "robot"}, "params: expected a list of names"),
    ({"name": "lift", "params": ("robot", "thing")}, "unknown argument kind 'thing'"),
    ({"name": "lift", "params": ("robot",), "domains": "nut"}, "domains: expected a list"),
    ({"name": "lift", "params": ("robot",), "domains": ["nutz"]}, "unknown domain 'nutz'"),
    ({"name": "lift", "params": ("robot",), "builder": 42}, "the builder must be callable"),
    ({"name": "", "params": ("robot",)}, "expected an identifier"),
    ({"name": "pick", "params": ("robot",), "domains": ["nut", "bottle"]}, "already registered")])
def test_register_operator_refuses_bad_input_and_registers_nothing(kw, message) -> None:
    before = {d: dict(operators(d)) for d in ("bottle", "nut", "cutting")}
    args = {"builder": lambda c, robot: None} | kw
    with pytest.raises(ValueError, match=message):
        register_operator(args.pop("name"), args.pop("params"), args.pop("builder"), **args)
    assert {d: dict(operators(d)) for d in ("bottle", "nut", "cutting")} == before


def test_skeletons_built_by_hand_name_a_wrong_part(nut) -> None:
    """Actions and skeletons written as Python objects: text where a list goes, text where an
    Action goes, or nothing at all is refused with what to write instead."""
    from lgpforce import Action, Skeleton, SkeletonError

    with pytest.raises(SkeletonError, match=r"args: expected a list of names, got the text "
                                            r"'left nut bolt' \(write \('left', 'nut', 'bolt'\)\)"):
        Action("hand_twist", "left nut bolt")
    with pytest.raises(SkeletonError, match="expected Action objects, got 'hand_twist left"):
        Skeleton(("hand_twist left nut bolt top",))
    with pytest.raises(SkeletonError, match="got 5"):
        Skeleton.of("pick left weight side", 5)
    with pytest.raises(SkeletonError, match="action name: expected an operator name"):
        Action(None, ())
    with pytest.raises(SkeletonError, match="empty skeleton"):
        solve_skeleton(nut[0], Skeleton(()), require_goal=False)
    # a list of arguments is taken as the tuple it stands for
    assert Action("hand_twist", ["left", "nut", "bolt", "top"]) == \
        Skeleton.of("hand_twist left nut bolt top").actions[0]
