"""The paper's strategy results, found by the search from the problem files alone."""

from __future__ import annotations

from pathlib import Path

import pytest

from lgpforce import load_problem, solve_skeleton
from lgpforce.search import search

ROOT = Path(__file__).resolve().parents[1]


def found(problem_file: str, max_length: int, problem=None):
    problem = problem or load_problem(ROOT / "problems" / problem_file)
    result = search(problem, max_length, time_limit=600)
    assert result.solved, result.stop
    plan = result.plan
    return result, plan["skeleton_text"], [op["decision"]["fixturing"]
                                           for op in plan["forceful_operations"]]


def test_low_friction_table_with_second_arm_fixtures_with_the_other_arm() -> None:
    result, skeleton, fixing = found("bottle_fixturing_two_arms.yaml", 5)
    assert fixing[0].startswith("held by")
    assert skeleton.startswith("pick ")
    # the two-action table strategy was tried first and failed on the physics
    assert "grasp_twist" in result.attempts[0].skeleton and not result.attempts[0].solved


def test_without_the_second_arm_the_bottle_goes_to_the_mat_or_the_vise() -> None:
    _result, skeleton, fixing = found("bottle_fixturing_one_arm.yaml", 6)
    assert fixing[0] in ("surface on red_mat", "vise vise")
    assert "place left bottle" in skeleton


def test_raised_table_friction_gives_the_shortest_table_strategy() -> None:
    _result, skeleton, fixing = found("bottle_fixturing_high_friction_table.yaml", 5)
    assert fixing == ["surface on table"]
    assert len(skeleton.split("; ")) == 2


def test_push_twist_on_the_mat_uses_palm_or_grasp_not_fingertips() -> None:
    result, skeleton, _fixing = found("bottle_pushtwist_mat.yaml", 4)
    assert "fingertips" not in skeleton
    assert "palm" in skeleton or "grasp_twist" in skeleton
    tried = {a.skeleton: a.solved for a in result.attempts}
    assert not any(ok for sk, ok in tried.items() if "fingertips" in sk)


def test_fingertips_become_feasible_with_a_smaller_twist() -> None:
    problem = load_problem(ROOT / "problems" / "bottle_pushtwist_mat.yaml")
    op = problem.task.operations["push_twist"]
    gentle = op.model_copy(update={"wrench": [0, 0, -10, 0, 0, 0.1]})
    task = problem.task.model_copy(update={"operations": {"push_twist": gentle}})
    easy = problem.model_copy(update={"task": task})
    result = solve_skeleton(easy, str(ROOT / "skeletons" / "bottle_fingertips.txt"))
    assert result.solved, result.summary()


def test_with_grasp_palm_and_fingertips_forbidden_the_pusher_is_used() -> None:
    _result, skeleton, _fixing = found("bottle_pushtwist_mat_tool.yaml", 5)
    assert "tool_twist left pusher" in skeleton


def test_loose_nut_is_twisted_with_the_fingers() -> None:
    _result, skeleton, _fixing = found("nut_fingers.yaml", 3)
    assert skeleton == "hand_twist left nut bolt top"


def test_tight_nut_needs_the_spanner_and_a_weight_carried_onto_the_beam() -> None:
    result, skeleton, fixing = found("nut_weight_spanner.yaml", 4)
    assert "tool_twist left spanner" in skeleton
    assert "place left weight beam" in skeleton
    assert fixing == ["weight on table"]
    assert any("hand_twist" in a.skeleton and not a.solved for a in result.attempts)
    # the bare beam's support cannot hold the twist by itself (proven with the side grasp on
    # the spanner), so the twist with the top grasp is pruned without a compile; with the
    # weight on the beam the side grasp fails too, but not the support alone: the top grasp
    # is the plan
    tried = {a.skeleton: a for a in result.attempts}
    side, top = (f"pick left spanner {g}; tool_twist left spanner nut bolt"
                 for g in ("side", "top"))
    assert tried[side].bound == "sequence" and tried[top].bound == "cache"
    assert tried[top].reason == tried[side].reason
    assert tried[top].reason.startswith("beam-table patch equilibrium")
    weighted = "pick left weight side; place left weight beam; "
    assert tried[weighted + side].reason.startswith("beam-table patch equilibrium")
    assert tried[weighted + top].solved


def test_judging_every_candidates_bounds_on_its_lean_compile_changes_no_attempt(
        monkeypatch) -> None:
    """The search judges a candidate's bounds on its lean compile once a bound has pruned
    one (``solve_skeleton(bound_first=True)``); doing so for every candidate, or for none,
    gives the same attempts, reasons and plan: the lean compile's verdict is the whole
    program's."""
    from lgpforce import planner
    from lgpforce import search as search_module

    problem = load_problem(ROOT / "problems" / "nut_weight_spanner.yaml")
    runs = []
    for always in (True, False):
        planner.clear_programs()

        def fixed(self, sk, require_goal, margin, _always=always):
            return solve_skeleton(self.problem, sk,
                                  search_module.level_options(self.options, margin),
                                  require_goal=require_goal, margin=margin,
                                  bound_first=_always)

        monkeypatch.setattr(search_module._Evaluator, "_solve", fixed)
        result = search(problem, max_length=4)
        runs.append(([(a.skeleton, a.bound, a.solved, a.reason) for a in result.attempts],
                     result.plan["skeleton_text"]))
    assert runs[0] == runs[1]
    assert sum(1 for a in runs[0][0] if "stability bound" in a[3]) >= 5


@pytest.mark.slow
def test_second_arm_or_weight_fixtures_the_beam() -> None:
    _result, skeleton, fixing = found("nut_second_arm.yaml", 4)
    assert "tool_twist left spanner" in skeleton
    assert fixing[0].startswith("held by right") or fixing[0] == "weight on table"


@pytest.fixture(scope="module")
def vise_block():
    return found("cutting_vise_block.yaml", 7)


def test_cutting_moves_the_block_then_vises_the_vegetable(vise_block) -> None:
    _result, skeleton, fixing = vise_block
    actions = skeleton.split("; ")
    assert actions[0] == "pick left block top" and actions[1].startswith("place left block")
    assert "place left cucumber vise" in skeleton and "close_vise vise cucumber" in skeleton
    assert actions[-1] == "slice_cut left knife cucumber"
    assert fixing == ["vise vise", "vise vise"]


def test_a_prefix_infeasible_on_its_own_prunes_the_candidates_that_start_with_it(
        vise_block) -> None:
    """The block fills the vise: once a candidate's stability bound shows that its first two
    actions (the cucumber into the vise) are infeasible by themselves, every later candidate
    starting with them is pruned by that reason, without a compile. The whole keyframe NLP of
    the two actions (not the bound) agrees that they are infeasible."""
    result, _skeleton, _fixing = vise_block
    start = "pick left cucumber top; place left cucumber vise"
    tried = [a for a in result.attempts if a.skeleton.startswith(start + "; ")]
    assert len(tried) >= 3
    first, rest = tried[0], tried[1:]
    assert first.bound == "sequence" and "cucumber clear of block" in first.reason
    assert "at keyframe 2" in first.reason
    assert all(a.bound == "cache" and a.reason == first.reason for a in rest)
    problem = load_problem(ROOT / "problems" / "cutting_vise_block.yaml")
    prefix = solve_skeleton(problem, start, require_goal=False)
    assert not prefix.solved and prefix.solve.status == "infeasible"  # the NLP's verdict


def _cli(*args: str):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "lgpforce.cli", *args], capture_output=True,
                          text=True, timeout=600)


def test_cli_solve_searches_and_reports_json(tmp_path: Path) -> None:
    import json

    out, html = tmp_path / "plan.json", tmp_path / "plan.html"
    run = _cli("solve", str(ROOT / "problems" / "nut_fingers.yaml"), "--json", "--out", str(out),
               "--html", str(html))
    assert run.returncode == 0, run.stderr
    assert len(run.stdout.splitlines()) == 1 and html.stat().st_size > 0  # one line, still
    line = json.loads(run.stdout)
    assert line["status"] == "solved" and line["skeleton"] == "hand_twist left nut bolt top"
    plan = json.loads(out.read_text())
    assert plan["status"] == "solved" and plan["search"]["tried"][0]["bound"] == "verified"


def test_cli_no_plan_lists_what_was_tried() -> None:
    run = _cli("solve", str(ROOT / "problems" / "cutting_knife_top_hard.yaml"), "--max-length",
               "3", "--quiet")
    assert run.returncode == 1 and run.stdout == ""
    run = _cli("solve", str(ROOT / "problems" / "cutting_knife_top_hard.yaml"), "--max-length",
               "3")
    assert run.returncode == 1
    assert "no plan" in run.stdout and "left grasp on knife limit surface" in run.stdout


def test_cli_skeletons_lists_candidates_in_order() -> None:
    run = _cli("skeletons", str(ROOT / "problems" / "bottle_fixturing_one_arm.yaml"),
               "--max-length", "5")
    assert run.returncode == 0
    lines = [ln for ln in run.stdout.splitlines() if ". [" in ln]
    assert lines[0].split("] ", 1)[1] == ("grasp_twist left cap bottle top; remove_cap left cap "
                                         "bottle top")
    assert "actions forbidden by the problem: contact_twist, tool_twist" in run.stdout


def test_the_search_profile_adds_up_its_solves_phases() -> None:
    from lgpforce import bench

    bench._cold()  # nothing compiled or solved before: every phase runs
    # every candidate of the hard cut fails in the stability bound: compiled and bounded,
    # never solved, so no NLP, verification or path phase
    hard = search(load_problem(ROOT / "problems" / "cutting_knife_top_hard.yaml"), 3)
    assert not hard.solved and hard.phases is not None
    assert hard.phases["compile"] > 0 and hard.phases["bound"] > 0
    assert not {"solve", "verify", "monte_carlo", "paths"} & set(hard.phases)
    assert abs(sum(hard.phases.values()) - hard.seconds) < 1e-9 and hard.phases["search"] >= 0
    # one candidate, no prefix: the search's phases are that solve's own, paths included
    result, _skeleton, _fixing = found("nut_fingers.yaml", 3)
    plan = result.plan
    assert plan["timing"]["search_phases"] == result.phases
    own = plan["timing"]["phases"]
    assert {"compile", "build", "bound", "solve", "verify", "monte_carlo", "paths"} <= set(own)
    assert all(result.phases[k] == v for k, v in own.items()), (own, result.phases)


def test_the_support_key_tells_apart_what_the_support_rows_depend_on() -> None:
    """The support key leaves out robots, tools and grasps but keeps everything the support
    rows depend on: who still presses the object (a press released by ``pushout`` no longer
    counts), what rests on it (from the problem's initial state on, so a weight picked off is
    gone), and whether it is clamped (a vise closed in the problem file, until opened)."""
    from lgpforce.search import support_key
    from lgpforce.skeleton import load_skeleton

    def key(problem, skeleton: str) -> tuple:
        sk = load_skeleton(skeleton)
        return support_key(problem, sk, len(sk) - 1)

    bottle = load_problem(ROOT / "problems" / "bottle_fixturing_two_arms.yaml")
    twist = "grasp_twist left cap bottle top"
    press = "pushin_rcontact right fingertips bottle; "
    released = press + "pushout_rcontact right fingertips bottle; "
    assert key(bottle, press + twist) != key(bottle, twist)
    assert key(bottle, released + twist) == key(bottle, twist)
    assert key(bottle, "grasp_twist right cap bottle top") == key(bottle, twist)  # any robot

    nut = load_problem(ROOT / "problems" / "nut_weight_spanner.yaml")
    weight = nut.object("weight").model_copy(update={"on": "beam"})
    on_beam = nut.model_copy(update={"objects": [weight if o.name == "weight" else o
                                                 for o in nut.objects]})
    hand = "hand_twist left nut bolt top"
    assert key(on_beam, hand) != key(nut, hand)
    assert key(on_beam, "pick left weight side; " + hand) == key(nut, hand)
    assert key(nut, "pick left weight side; place left weight beam; " + hand) == \
        key(on_beam, hand)

    cutting = load_problem(ROOT / "problems" / "cutting_vise_block.yaml")
    closed = cutting.model_copy(update={"vises": [v.model_copy(update={"closed": True})
                                                  for v in cutting.vises]})
    probe = "pick left knife side; slice_cut left knife block"
    assert key(closed, probe) != key(cutting, probe)
    assert key(closed, "open_vise vise block; " + probe) == key(cutting, probe)


def test_the_actor_key_leaves_out_the_support_and_keeps_the_actors_own_state() -> None:
    """The actor key of a forceful action keeps the action, where its objects and their
    roots are and what its robot holds, and leaves out what rests on the support: the hand
    twist after any weight is placed on the beam has one key, after the other arm picked the
    beam (the root held) another, and holding the spanner another."""
    from lgpforce.search import actor_key
    from lgpforce.skeleton import load_skeleton

    def key(problem, skeleton: str) -> tuple:
        sk = load_skeleton(skeleton)
        return actor_key(problem, sk, len(sk) - 1)

    nut = load_problem(ROOT / "problems" / "nut_three_weights.yaml")
    hand = "hand_twist left nut bolt top"
    placed = [key(nut, f"pick left {w} side; place left {w} beam; {hand}")
              for w in ("weight_light", "weight_medium", "weight_heavy")]
    assert placed[0] == placed[1] == placed[2] == key(nut, hand)
    two_arms = load_problem(ROOT / "problems" / "nut_second_arm.yaml")
    assert key(two_arms, "pick right beam top; " + hand) != key(two_arms, hand)
    assert key(nut, "pick left spanner top; " + hand) != key(nut, hand)


def test_a_hand_twist_beyond_the_wrist_is_pruned_after_any_weight() -> None:
    """nut_three_weights: with the heavy weight on the beam, the hand twist fails at the
    wrist whatever the arms do (the bound's infeasible action); the same twist after the light
    and the medium weight is then decided from that proof without compiling, and the search
    still finds the spanner's top-grasp twist with the heavy weight."""
    result, skeleton, fixing = found("nut_three_weights.yaml", 7)
    hand = "hand_twist left nut bolt top"
    after = {a.skeleton.split(";")[0].split()[2]: a for a in result.attempts
             if a.skeleton.endswith(hand) and "place" in a.skeleton}
    assert after["weight_heavy"].bound == "sequence"
    assert "wrist torque about the grasp axis" in after["weight_heavy"].reason
    for weight in ("weight_light", "weight_medium"):
        assert after[weight].bound == "cache"
        assert after[weight].reason == after["weight_heavy"].reason
    assert skeleton == ("pick left weight_heavy side; place left weight_heavy beam; pick left "
                        "spanner top; tool_twist left spanner nut bolt")
    assert fixing == ["weight on table"]
