"""Helpers traced into CasADi functions (``lgpforce.tracing``) build the expressions the
helpers build themselves, operation for operation: whole compiled programs serialise to the
same function with tracing on and off, and a traced helper falls back to itself where a trace
would not be the same."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from lgpforce import load_problem, nlp, tracing
from lgpforce import mechanics as mech
from lgpforce import operators as ops
from lgpforce.grasps import GraspFamily
from lgpforce.nlp import compile_skeleton
from lgpforce.planner import scene_of
from lgpforce.skeleton import load_skeleton
from lgpforce.spatial import orientation_residual
from lgpforce.tracing import traced

ROOT = Path(__file__).resolve().parents[1]


def _serialised(problem_file: str, skeleton: str, robust: bool) -> tuple[str, int]:
    """The compiled program (variables, margin -> cost, every constraint row and report
    value) of ``skeleton`` on ``problem_file``, serialised, and its instruction count."""
    problem = load_problem(ROOT / "problems" / problem_file)
    sk = load_skeleton(str(ROOT / "skeletons" / skeleton))
    c = compile_skeleton(scene_of(problem), sk,
                         lambda name: ops.operator(problem.domain, name).builder, robust)
    xs = ca.vertcat(*c._x)
    reports = [ca.SX(g.value) for g in c.groups if g.value is not None]
    out = [c.objective(0.3), *[g.expr for g in c.groups], *reports]
    f = ca.Function("program", [xs, c.kappa] if robust else [xs], out)
    return f.serialize(), f.n_instructions()


@pytest.mark.parametrize(("problem_file", "skeleton", "robust"), [
    ("nut_weight_spanner.yaml", "nut_weight_spanner.txt", True),  # place, spanner, patch
    ("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt", False),  # two arms, grasps
    ("bottle_pushtwist_mat_tool.yaml", "bottle_pusher.txt", False),  # tool, press
    ("cutting_vise_block.yaml", "cutting_vise_side.txt", False),  # vise, knife
])
def test_a_program_compiled_through_traces_is_the_one_compiled_directly(
        problem_file: str, skeleton: str, robust: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    traced_program = _serialised(problem_file, skeleton, robust)
    # the compile went through the traces (none fell back to building directly; the
    # helpers it calls itself: _solid_gap runs inside _gap_to_solid's trace only when that
    # trace is made, not when it is read from the on-disk cache)
    for helper in (orientation_residual, GraspFamily.pose, nlp._spheres_at, nlp._gap_to_solid,
                   mech.inverse_transform_wrench_ca):
        assert helper.traces and None not in helper.traces.values()
    monkeypatch.setattr(tracing, "ENABLED", False)
    direct_program = _serialised(problem_file, skeleton, robust)
    assert traced_program[1] == direct_program[1]
    assert traced_program[0] == direct_program[0]


def test_a_traced_helper_builds_its_own_expression_and_numbers_stay_numbers() -> None:
    q = ca.SX.sym("q", 2)
    c0, s0, c1, s1 = ca.cos(q[0]), ca.sin(q[0]), ca.cos(q[1]), ca.sin(q[1])
    R = ca.vertcat(ca.horzcat(c0, -s0, 0), ca.horzcat(s0, c0, 0), ca.horzcat(0, 0, 1)) @ \
        ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c1, -s1), ca.horzcat(0, s1, c1))
    target = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    direct = orientation_residual.__wrapped__(R, ca.DM(target))
    assert str(orientation_residual(R, ca.DM(target))) == str(direct)
    assert str(orientation_residual(R, ca.DM(target))) == str(direct)  # from the trace
    # a numeric call is the numeric helper: a numpy vector, the rotation vector of the error
    angle = 0.3
    Rz = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                   [0, 0, 1]])
    out = orientation_residual(Rz, np.eye(3))
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [0.0, 0.0, angle], atol=1e-12)


def test_constants_are_baked_into_the_trace_and_other_layouts_get_their_own() -> None:
    @traced
    def scaled_sum(a, b, k: float):
        return k * a + b

    x = ca.SX.sym("x", 3)
    y = ca.vertcat(ca.SX.sym("y"), 0.0, 2.0)  # partly constant: still an input
    assert str(scaled_sum(x, y, 2.0)) == str(scaled_sum.__wrapped__(x, y, 2.0))
    # the same layout: the same trace; another factor or shape: a new one
    scaled_sum(x * 2, y, 2.0)
    assert len(scaled_sum.traces) == 1
    scaled_sum(x, y, 3.0)
    scaled_sum(ca.SX.sym("z", 2), ca.SX.sym("w", 2), 3.0)
    assert len(scaled_sum.traces) == 3
    # an all-constant SX (as from ca.SX(numbers)) and a DM are values, folded as directly
    b = ca.SX(ca.DM([1.0, -2.0, 0.5]))
    assert str(scaled_sum(x, b, 2.0)) == str(scaled_sum.__wrapped__(x, b, 2.0))
    assert str(scaled_sum(x, ca.DM([1.0, 0.0, 4.0]), 2.0)) == \
        str(scaled_sum.__wrapped__(x, ca.DM([1.0, 0.0, 4.0]), 2.0))
    # no symbolic argument: the helper itself, numbers in, numbers out
    assert scaled_sum(np.ones(3), np.arange(3.0), 2.0).tolist() == [2.0, 3.0, 4.0]


def test_a_helper_reading_other_symbols_is_not_traced() -> None:
    outside = ca.SX.sym("outside")

    @traced
    def shifted(a):
        return a + outside

    x = ca.SX.sym("x")
    out = shifted(x)
    assert str(out) == "(x+outside)"
    assert list(shifted.traces.values()) == [None]  # remembered: no second attempt
    assert str(shifted(x)) == "(x+outside)"


def test_layouts_beyond_the_cap_run_the_helper_directly(monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    monkeypatch.setattr(tracing, "MAX_LAYOUTS", 2)

    @traced
    def offset(a, k: float):
        return a + k

    x = ca.SX.sym("x")
    for k in (1.0, 2.0, 3.0, 4.0):
        assert str(offset(x, k)) == f"(x+{k:g})"
    assert len(offset.traces) == 2


@traced
def _twice_plus(a, k: float):
    return 2 * a + k


def test_a_trace_is_stored_and_read_back_by_the_next_process(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LGPFORCE_CACHE", str(tmp_path))
    monkeypatch.setattr(tracing, "_SOURCE_UNCHANGED", True)
    x = ca.SX.sym("x", 2)
    first = str(_twice_plus(x, 1.5))
    assert len(list(tmp_path.glob("trace-*.casadi"))) == 1
    # a new process: nothing in memory, the stored trace read instead of traced again
    _twice_plus.traces.clear()

    def no_trace(*_args):
        raise AssertionError("traced again")

    monkeypatch.setattr(tracing, "_trace", no_trace)
    assert str(_twice_plus(x, 1.5)) == first == str(_twice_plus.__wrapped__(x, 1.5))
    # other lgpforce sources: another name, so a miss (traced, not read)
    _twice_plus.traces.clear()
    monkeypatch.setattr("lgpforce.SOURCE_DIGEST", "changed")
    with pytest.raises(AssertionError, match="traced again"):
        _twice_plus(x, 1.5)


def test_no_trace_is_stored_once_the_source_files_changed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LGPFORCE_CACHE", str(tmp_path))
    monkeypatch.setattr(tracing, "_SOURCE_UNCHANGED", False)
    _twice_plus.traces.clear()
    out = _twice_plus(ca.SX.sym("y", 3), 0.5)
    assert str(out) == str(_twice_plus.__wrapped__(ca.SX.sym("y", 3), 0.5))
    assert not list(tmp_path.glob("trace-*"))


def test_keywords_unkeyable_arguments_and_value_readers_run_the_helper_itself() -> None:
    @traced
    def scaled(a, k=2.0, table=None):
        return k * a + (table["shift"] if table else 0.0)

    x = ca.SX.sym("x")
    assert str(scaled(x, k=3.0)) == "(3*x)"  # a keyword: no trace
    assert str(scaled(x, 3.0, {"shift": 1.0})) == "((3*x)+1)"  # a dict: no key
    assert not scaled.traces

    @traced
    def clipped(a):
        return a if float(ca.evalf(a[0])) > 0 else -a  # reads a value: fails on a symbol

    y = ca.vertcat(ca.SX.sym("y"), ca.SX(2.0))
    with pytest.raises(RuntimeError):
        clipped.__wrapped__(y)  # directly, too: the helper's own error, not the trace's
    with pytest.raises(RuntimeError):
        clipped(y)
    assert list(clipped.traces.values()) == [None]
