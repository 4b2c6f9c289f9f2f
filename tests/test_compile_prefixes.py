"""Compiling a skeleton from a kept prefix state (``nlp.Prefixes``, what the search does for
candidates sharing their first actions) builds the same program as a compile from scratch:
the same variables, bounds, initial guess, constraint groups, and the same numbers for every
constraint and the cost at random points; extending a kept state does not change it."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from lgpforce import load_problem
from lgpforce import operators as ops
from lgpforce.nlp import Compiler, Prefixes, compile_skeleton
from lgpforce.planner import scene_of
from lgpforce.skeleton import Skeleton, load_skeleton

ROOT = Path(__file__).resolve().parents[1]


def _values(c: Compiler, x: np.ndarray, kappa: float) -> np.ndarray:
    """Every group's rows, every report value and the cost at ``x`` (and margin ``kappa``)."""
    xs = ca.vertcat(*c._x)
    custom = [ca.SX(g.value) for g in c.groups if g.value is not None]
    out = ca.vertcat(*[g.expr for g in c.groups], *custom, c.objective(0.0))
    args = [xs, c.kappa] if c.robust else [xs]
    f = ca.Function("values", args, [out])
    return np.array(f(x, kappa) if c.robust else f(x)).reshape(-1)


def _assert_same(a: Compiler, b: Compiler) -> None:
    assert a._xkeys == b._xkeys and a._xk == b._xk
    for field in ("_lbx", "_ubx"):
        np.testing.assert_array_equal(np.concatenate(getattr(a, field)),
                                      np.concatenate(getattr(b, field)))
    np.testing.assert_array_equal(a._initial(), b._initial())
    assert [(g.label, g.keyframe, g.kind, g.limit) for g in a.groups] == \
        [(g.label, g.keyframe, g.kind, g.limit) for g in b.groups]
    for ga, gb in zip(a.groups, b.groups, strict=True):
        np.testing.assert_array_equal(ga.lb, gb.lb)
        np.testing.assert_array_equal(ga.ub, gb.ub)
    def where(c: Compiler) -> list:
        return [{o: {k: v for k, v in att.items() if isinstance(v, str | type(None))}
                 for o, att in kf.attachments.items()} for kf in c.keyframes]

    assert where(a) == where(b)
    assert [(o.name, o.keyframe, sorted(o.decision)) for o in a.operations] == \
        [(o.name, o.keyframe, sorted(o.decision)) for o in b.operations]
    rng = np.random.default_rng(0)
    x0 = a._initial()
    for _ in range(3):
        x = x0 + rng.normal(0.0, 0.05, x0.shape)
        np.testing.assert_array_equal(_values(a, x, 0.3), _values(b, x, 0.3))


def _guess(c: Compiler, q) -> np.ndarray:
    """A configuration guess, solved if it was deferred (``nlp.DeferredGuess``)."""
    return q if isinstance(q, np.ndarray) else q.resolve(c)


def _summary(c: Compiler) -> tuple:
    """The symbolic state of a compiler without its expressions."""
    state = sorted((name, type(st).__name__, *(str(getattr(st, f, "")) for f in
                                               ("robot", "on", "support", "parent")))
                   for name, st in c.state.items())
    robots = sorted((name, rs.holding, len(rs.pressing), sorted(map(str, rs.press_points)),
                     tuple(np.round(_guess(c, rs.q_guess), 12))) for name, rs in c.robots.items())
    lists = {name: len(v) for name, v in vars(c).items() if isinstance(v, list | dict | set)}
    return (state, robots, sorted(c.vise_closed.items()), sorted(c.twisted), sorted(c.removed),
            sorted(c.pinned), lists, c.k)


@pytest.mark.parametrize(("problem_file", "skeleton", "robust"), [
    ("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt", False),
    ("nut_weight_spanner.yaml", "nut_weight_spanner.txt", True),
    ("bottle_pushtwist_mat_tool.yaml", "bottle_pusher.txt", False),
    ("bottle_fixturing_two_arms.yaml", "pushin_rcontact left palm bottle; grasp_twist right cap "
     "bottle top; pushout_rcontact left palm bottle; remove_cap right cap bottle top", False),
    ("cutting_vise_block.yaml", "cutting_vise_side.txt", False),  # vise, place, slice
])
def test_a_skeleton_compiled_from_a_kept_prefix_is_the_one_compiled_from_scratch(
        problem_file: str, skeleton: str, robust: bool) -> None:
    problem = load_problem(ROOT / "problems" / problem_file)
    scene = scene_of(problem)
    sk = load_skeleton(str(ROOT / "skeletons" / skeleton) if skeleton.endswith(".txt")
                       else skeleton)
    assert len(sk) >= 3

    def builder(name: str):
        return ops.operator(problem.domain, name).builder

    def fresh(s: Skeleton) -> Compiler:
        return compile_skeleton(scene, s, builder, robust)

    whole = fresh(sk)
    for n in range(1, len(sk)):
        head = Skeleton(sk.actions[:n])
        store = Prefixes()
        compile_skeleton(scene, head, builder, robust, store)
        done, kept = store.longest(scene, (robust, False), [(str(a), builder(a.name))
                                                   for a in sk.actions])
        assert done == n
        before = _summary(kept)
        _assert_same(compile_skeleton(scene, sk, builder, robust, store), whole)
        assert _summary(kept) == before
        # extending the kept states left them as they were
        _assert_same(compile_skeleton(scene, head, builder, robust, store), fresh(head))
