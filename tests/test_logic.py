"""The symbolic layer: domain files match the constraint builders, the symbolic task follows
from the scene, enumeration is breadth-first and prunes dead ends."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from lgpforce.logic import DomainError, SymbolicTask, enumerate_skeletons, load_domain
from lgpforce.operators import operators
from lgpforce.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
DOMAINS = ROOT / "skeletons" / "domains"


@pytest.mark.parametrize("domain", ["bottle", "nut", "cutting"])
def test_every_builder_has_a_symbolic_action_and_back(domain: str) -> None:
    sym = load_domain(domain)
    assert set(sym.actions) == set(operators(domain))


def test_a_symbolic_action_without_a_builder_is_an_error(tmp_path: Path) -> None:
    shutil.copy(DOMAINS / "core.pddl", tmp_path / "core.pddl")
    text = (DOMAINS / "nut.pddl").read_text().replace("hand_twist", "finger_twist")
    (tmp_path / "nut.pddl").write_text(text)
    with pytest.raises(DomainError, match="'finger_twist' has no constraint builder"):
        load_domain("nut", tmp_path)


def test_a_builder_without_a_symbolic_action_is_an_error(tmp_path: Path) -> None:
    shutil.copy(DOMAINS / "core.pddl", tmp_path / "core.pddl")
    text = (DOMAINS / "cutting.pddl").read_text()
    start = text.index("  (:action slice_cut")
    (tmp_path / "cutting.pddl").write_text(text[:start] + ")\n")
    with pytest.raises(DomainError, match="builders without a symbolic action: slice_cut"):
        load_domain("cutting", tmp_path)


def test_initial_state_and_goal_come_from_the_scene() -> None:
    task = SymbolicTask.from_problem(load_problem(ROOT / "problems" /
                                                  "bottle_fixturing_two_arms.yaml"))
    assert ("on", "bottle", "table") in task.init
    assert ("attached", "cap", "bottle") in task.init
    assert ("handempty", "right") in task.init
    assert task.goal == {("uncapped", "cap", "bottle")}
    closure = task.closure(task.init)
    assert ("fixtured", "bottle") in closure  # SurfaceFixtured: resting on the table
    assert ("secured", "cap") in closure      # through its attachment to the bottle


def test_enumeration_is_breadth_first_and_reaches_the_goal() -> None:
    task = SymbolicTask.from_problem(load_problem(ROOT / "problems" /
                                                  "bottle_fixturing_one_arm.yaml"))
    enum = enumerate_skeletons(task, 6)
    lengths = [len(s) for s in enum.candidates]
    assert lengths == sorted(lengths) and lengths[0] == 2
    texts = [str(s) for s in enum.candidates]
    assert ("pick left bottle side; place left bottle vise; close_vise vise bottle; "
            "grasp_twist left cap bottle top; remove_cap left cap bottle top") in texts
    # forbidden actions never appear; every candidate ends with the cap removed
    assert not any("contact_twist" in t or "tool_twist" in t for t in texts)
    assert all(t.split("; ")[-1].startswith("remove_cap") for t in texts)


def test_dead_ends_are_pruned() -> None:
    # on the push-twist mat problem, twisting with the pusher needs it in the hand first:
    # states where the hand holds the cap can never lead on to a twist, and are pruned
    task = SymbolicTask.from_problem(load_problem(ROOT / "problems" / "bottle_pushtwist_mat.yaml"))
    enum = enumerate_skeletons(task, 5)
    assert enum.dead_ends > 0
    assert all(len(s) <= 5 for s in enum.candidates)


def _reference_holds(task: SymbolicTask, f: object, facts: frozenset, b: dict) -> bool:
    """A plain recursive reading of a PDDL formula (the semantics the compiled formulas of
    ``SymbolicTask`` must keep)."""
    import itertools

    from pddl.logic.base import And, ExistsCondition, ForallCondition, Imply, Not, Or
    from pddl.logic.predicates import EqualTo, Predicate

    def holds(f: object, b: dict) -> bool:
        if isinstance(f, Predicate):
            return (f.name, *(b.get(str(t.name), str(t.name)) for t in f.terms)) in facts
        if isinstance(f, And):
            return all(holds(o, b) for o in f.operands)
        if isinstance(f, Or):
            return any(holds(o, b) for o in f.operands)
        if isinstance(f, Not):
            return not holds(f.argument, b)
        if isinstance(f, Imply):
            return not holds(f.operands[0], b) or holds(f.operands[1], b)
        if isinstance(f, EqualTo):
            return b.get(str(f.left.name), str(f.left)) == b.get(str(f.right.name), str(f.right))
        names = [(str(v.name), next(iter(v.type_tags))) for v in f.variables]
        combos = itertools.product(*(sorted(task.objects.get(t, ())) for _n, t in names))
        test = (holds(f.condition, b | {n: c for (n, _t), c in zip(names, combo, strict=True)})
                for combo in combos)
        assert isinstance(f, ExistsCondition | ForallCondition)
        return any(test) if isinstance(f, ExistsCondition) else all(test)

    return holds(f, b)


@pytest.mark.parametrize("problem_file", ["nut_three_weights.yaml", "bottle_pushtwist_mat.yaml",
                                          "cutting_vise_block.yaml"])
def test_compiled_formulas_agree_with_a_plain_reading(problem_file: str) -> None:
    """On every reachable state of a domain: the derived facts are the fixpoint of the plain
    reading of their conditions, and the applicable actions are those whose preconditions
    hold in that reading, in search order."""
    import itertools

    from lgpforce.logic import state_graph

    task = SymbolicTask.from_problem(load_problem(ROOT / "problems" / problem_file))
    graph = state_graph(task, 3)
    assert len(graph.edges) > 10
    for state in list(graph.edges)[:25]:
        facts = task.closure(state)
        assert state <= facts
        for dp in task.domain.derived:
            terms = [(str(t.name), next(iter(t.type_tags))) for t in dp.predicate.terms]
            for values in itertools.product(*(sorted(task.objects.get(t, ())) for _v, t in terms)):
                b = {v: val for (v, _t), val in zip(terms, values, strict=True)}
                atom = (dp.predicate.name, *values)
                assert (atom in facts) == _reference_holds(task, dp.condition, facts, b), atom
        # the same ground actions in the same order (actions by name, then their groundings
        # in product order: the search order of the skeletons)
        applicable = [a for a, _t in task.successors(state)]
        expected = []
        for name in sorted(task.domain.actions):
            if name in task.forbid:
                continue
            action = task.domain.actions[name]
            for values in itertools.product(*(sorted(task.objects.get(t, ()))
                                              for _v, t in action.params)):
                b = {v: val for (v, _t), val in zip(action.params, values, strict=True)}
                if _reference_holds(task, action.precondition, facts, b):
                    expected.append((name, *values))
        assert applicable == expected


def test_derived_facts_are_evaluated_in_strata() -> None:
    """The closure evaluates each derived predicate after those it depends on, once per set
    of static facts for a static one (``placeable`` reads only ``weight`` and ``beam``), and
    a recursive one (``secured``, through attachments) to its fixpoint: here a chain whose
    links come against the groundings' order, so one pass over them is not enough."""
    from dataclasses import replace

    task = SymbolicTask.from_problem(load_problem(ROOT / "problems" / "nut_three_weights.yaml"))
    compiled = task._compiled()
    assert compiled.static_inputs == {"weight", "beam"}
    assert [[g[0][0][0] for g, _h in rules] for _r, rules in compiled.static] == [["placeable"]]
    order = [(rules[0][0][0][0][0], recursive) for recursive, rules in compiled.fluent]
    assert order.index(("fixtured", False)) < order.index(("secured", True))
    # beam -> bolt -> nut -> table: secured(beam) needs secured(bolt) needs secured(nut)
    chain = frozenset(a for a in task.init if a[0] not in ("attached", "on")
                      or a[1] in ("spanner", "stand"))
    chain |= {("attached", "beam", "bolt"), ("attached", "bolt", "nut"), ("on", "nut", "table")}
    closure = replace(task).closure(chain)
    assert {("secured", o) for o in ("beam", "bolt", "nut")} <= closure
    assert ("fixtured", "beam") not in closure and ("fixtured", "nut") in closure
    # and the static facts are the same however many states share them
    assert {a for a in closure if a[0] == "placeable"} == {
        a for a in task.closure(task.init) if a[0] == "placeable"}


@pytest.mark.parametrize("problem_file", ["nut_three_weights.yaml", "cutting_vise_block.yaml",
                                          "bottle_pushtwist_mat_tool.yaml"])
def test_deepening_gives_the_skeletons_of_the_deepest_graph(problem_file: str) -> None:
    """The search's state graph, deepened one length at a time, gives the same skeletons
    in the same order as the graph explored to the full length at once, and the same
    shortest length (the pusher problem's goal is 4 actions away)."""
    from lgpforce.logic import (
        deepening_skeletons,
        iter_skeletons,
        shortest_length,
        state_graph,
    )

    problem = load_problem(ROOT / "problems" / problem_file)
    full_task, task = SymbolicTask.from_problem(problem), SymbolicTask.from_problem(problem)
    graph = state_graph(full_task, 6)
    shortest = shortest_length(task, 6)
    assert shortest == graph.dist[graph.init]
    expected = [str(s) for s in iter_skeletons(full_task, graph, 6)]
    assert len(expected) > 10
    assert [str(s) for s in deepening_skeletons(task, shortest, 6)] == expected
    assert shortest_length(task, shortest - 1) is None
