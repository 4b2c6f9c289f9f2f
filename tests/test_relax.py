"""The stability bound (lgpforce.relax): it rejects exactly what the physics forbids whatever
the arms do, checked against an independent cvxpy/clarabel model, and never a shipped
strategy that solves."""

from __future__ import annotations

from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest

from lgpforce import load_problem, solve_skeleton
from lgpforce.bench import SKELETON_CASES
from lgpforce.nlp import SolveOptions, build_program, solve_compiled
from lgpforce.operators import MAX_LATERAL_FORCE
from lgpforce.planner import compile_skeleton
from lgpforce.relax import stability_bound

ROOT = Path(__file__).resolve().parents[1]


def beam_torque_capacity(problem) -> float:
    """The largest twist (N*m about the nut's vertical axis) the bare beam resting on the
    table resists: cvxpy + clarabel, corner forces in the 4-sided friction pyramid of the
    patch model, any lateral bolt force within the operator's bound, the beam assembly's
    weight at its centre."""
    beam = problem.object("beam")
    T = beam.pose.matrix()
    hx, hy = beam.shape.size[0] / 2, beam.shape.size[1] / 2
    corners = [T[:3, :3] @ np.array([sx * hx, sy * hy, 0.0]) + T[:3, 3]
               for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    nut_point = T[:3, 3] + np.array([0.0, 0.0, 0.04 + 0.03])  # bolt on the beam, nut on it
    mass = sum(problem.object(n).mass for n in ("beam", "bolt", "nut"))
    mu = next(s.mu for s in problem.surfaces if s.name == beam.on)
    n = np.array([0.0, 0.0, 1.0])
    t1, t2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])  # the model's tangents
    lam = cp.Variable((4, 4), nonneg=True)
    lateral = cp.Variable(2)
    tau = cp.Variable()
    dirs = [n + mu * t1, n - mu * t1, n + mu * t2, n - mu * t2]
    force = sum(lam[i, j] * dirs[j] for i in range(4) for j in range(4))
    moment = sum(lam[i, j] * np.cross(corners[i], dirs[j]) for i in range(4) for j in range(4))
    f_lat = cp.hstack([lateral[0], lateral[1], 0.0])
    weight = np.array([0.0, 0.0, -9.81 * mass])
    centre = T[:3, 3]
    # moments about the origin: lateral force at the nut, the twist, the weight
    m_ext = (cp.hstack([-nut_point[2] * lateral[1], nut_point[2] * lateral[0],
                        nut_point[0] * lateral[1] - nut_point[1] * lateral[0]])
             + cp.hstack([0.0, 0.0, tau]) + np.cross(centre, weight))
    prob = cp.Problem(cp.Maximize(tau), [force + f_lat + weight == 0, moment + m_ext == 0,
                                         cp.abs(lateral) <= MAX_LATERAL_FORCE])
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == cp.OPTIMAL
    return float(tau.value)


def with_twist(problem, torque: float):
    op = problem.task.operations["twist"]
    wrench = list(op.wrench[:5]) + [torque]
    task = problem.task.model_copy(update={"operations": {
        "twist": op.model_copy(update={"wrench": wrench})}})
    return problem.model_copy(update={"task": task})


def bound_of(problem, skeleton: str):
    c = compile_skeleton(problem, skeleton)
    return stability_bound(c, build_program(c, SolveOptions()))[0]


@pytest.mark.parametrize("problem_file", ["nut_fingers.yaml", "nut_second_arm.yaml",
                                          "nut_three_weights.yaml"])
def test_bare_beam_bound_agrees_with_its_torque_capacity(problem_file: str) -> None:
    problem = load_problem(ROOT / "problems" / problem_file)
    twist = abs(problem.task.operations["twist"].wrench[5])
    capacity = beam_torque_capacity(problem)
    violations = bound_of(problem, "hand_twist left nut bolt top")
    if twist < 0.98 * capacity:
        assert violations == []
    else:
        assert twist > 1.02 * capacity
        assert violations and violations[0].label.startswith("beam-table patch equilibrium")
        assert violations[0].keyframe == 1


@pytest.mark.parametrize("factor", [0.9, 1.1])
def test_the_bound_switches_at_the_independent_capacity(factor: float) -> None:
    problem = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    capacity = beam_torque_capacity(problem)
    violations = bound_of(with_twist(problem, factor * capacity), "hand_twist left nut bolt top")
    assert (violations != []) == (factor > 1)


def test_a_pruned_skeleton_never_runs_the_whole_program() -> None:
    problem = load_problem(ROOT / "problems" / "bottle_fixturing_two_arms.yaml")
    result = solve_skeleton(problem, str(ROOT / "skeletons" / "bottle_table.txt"))
    assert not result.solved
    assert "stability bound" in result.reasons[0]
    assert result.solve.iterations == 0 and result.solve.status.endswith("(stability bound)")
    assert "solve" not in result.plan["timing"]["phases"]
    # the same verdict from the whole program (warm start, elastic phase), keyframe and cause
    c = compile_skeleton(problem, str(ROOT / "skeletons" / "bottle_table.txt"))
    full = solve_compiled(c, SolveOptions())
    assert not full.success
    assert {v.keyframe for v in full.violations if v.kind != "binding"} == {1}
    assert any(v.label == "left grasp on cap limit surface" for v in full.violations)


@pytest.mark.parametrize("case", [c for c in SKELETON_CASES if c[2]],
                         ids=lambda c: f"{c[0].removesuffix('.yaml')}:{c[1]}")
def test_no_shipped_strategy_that_solves_is_pruned(case) -> None:
    problem_file, skeleton_file, _ = case
    problem = load_problem(ROOT / "problems" / problem_file)
    assert bound_of(problem, str(ROOT / "skeletons" / skeleton_file)) == []


def test_the_hard_cut_fails_in_the_knife_grasp_whatever_the_arm_does() -> None:
    problem = load_problem(ROOT / "problems" / "cutting_knife_top_hard.yaml")
    violations = bound_of(problem, str(ROOT / "skeletons" / "cutting_top.txt"))
    assert violations and violations[0].label.startswith("left grasp on knife limit surface")
    # the soft cut with the same skeleton passes the bound
    soft = load_problem(ROOT / "problems" / "cutting_knife_top_soft.yaml")
    assert bound_of(soft, str(ROOT / "skeletons" / "cutting_top.txt")) == []


def test_the_wrist_row_is_joint_7_torque_at_a_solved_twist() -> None:
    """At the finger twist of the loose nut the arm-free wrist row equals the last entry of
    the torque rows (J^T w + g, checked against Pinocchio in test_kinematics) up to the
    hand's weight, the most it is widened by."""
    problem = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    result = solve_skeleton(problem, "hand_twist left nut bolt top", paths=False)
    assert result.solved
    c = result.solve.compiler
    wrist = next(g for g in c.groups if g.label.endswith("wrist torque about the grasp axis"))
    joints = next(j for op in c.operations for j in op.joints if j.name == "left joints")
    tau = np.asarray(result.solve.evaluate(joints.extra["tau"])).reshape(-1)
    limit = float(c.scene.robots["left"].kin.torque_limit[-1])
    carried = c.scene.robots["left"].kin.last_joint_about("panda_hand_tcp")
    about_axis = float(result.solve.evaluate(wrist.expr)) * limit
    assert abs(abs(about_axis) - 3.0) < 1e-6  # the whole twist goes through the wrist
    assert abs(abs(tau[6]) - abs(about_axis)) <= carried + 1e-6
    assert 0.0 < carried < 0.1  # the Panda hand's centre of mass sits close to the axis


def test_elastic_closure_relaxes_each_bound_by_its_slack() -> None:
    """The closure program: rows ``x >= 1``, ``x <= 0`` and ``2 x == 1`` need a total slack of
    min_x max(0, 1 - x) + max(0, x) + |2 x - 1| = 1, reached only at x = 0.5 (by hand); a
    slack entering a lower bound with the wrong sign would make it 2. Each row's upper part
    comes before its lower part."""
    import casadi as ca

    from lgpforce.relax import _elastic_solver

    x = ca.SX.sym("x")
    g = ca.vertcat(x, x, 2 * x)
    bounds = {"lbg": np.array([1.0, -np.inf, 1.0]), "ubg": np.array([np.inf, 0.0, 1.0])}
    solver = _elastic_solver({"x": x, "g": g}, x, g, np.array([0]), np.array([0, 1, 2]),
                             bounds)
    assert solver.lo.tolist() == [1.0, -np.inf, -np.inf, 1.0]
    assert solver.hi.tolist() == [np.inf, 0.0, 1.0, np.inf]
    sol = solver(x0=np.array([3.0, 1.0, 1.0, 1.0]), lbx=np.r_[-np.inf, np.zeros(3)],
                 ubx=np.full(4, np.inf), lbg=solver.lo, ubg=solver.hi)
    assert float(sol["f"]) == pytest.approx(1.0, abs=1e-6)
    assert float(sol["x"][0]) == pytest.approx(0.5, abs=1e-4)
    # the least slack each row needs at x = 3 (by hand: 0, 3, 5): where its solve starts
    np.testing.assert_allclose(np.array(solver.excess(3.0)).reshape(-1), [0.0, 3.0, 5.0])
    np.testing.assert_allclose(np.array(solver.excess(0.5)).reshape(-1), [0.5, 0.5, 0.0])


def test_the_closures_start_feasible_for_their_slacks() -> None:
    """Every closure of a bound-rejected nut skeleton, at the start point the bound solves it
    from (the guess and its slacks at each row's excess plus ``SLACK_PAD``), satisfies all of
    its elastic rows: the solve only has to reduce the slacks."""
    import casadi as ca

    from lgpforce import relax

    problem = load_problem(ROOT / "problems" / "nut_second_arm.yaml")
    c = compile_skeleton(problem, "pick left spanner side; tool_twist left spanner nut bolt")
    program = build_program(c, SolveOptions())
    assert stability_bound(c, program)[0]  # rejected
    bounds = program.bounds
    x0 = np.clip(bounds["x0"], bounds["lbx"], bounds["ubx"])
    g = ca.Function("g", [program.nlp["x"]], [program.nlp["g"]])
    checked = 0
    for cl in relax.closures(c, program):
        y0 = x0[cl.columns]
        s0 = np.array(cl.solver.excess(y0)).reshape(-1) + relax.SLACK_PAD
        rows = np.array(g(x0)).reshape(-1)[cl.rows]
        lb, ub = bounds["lbg"][cl.rows], bounds["ubg"][cl.rows]
        assert np.all(rows - s0 <= ub) and np.all(rows + s0 >= lb)
        # and each slack is the least its row needs, plus the pad
        need = np.maximum(np.maximum(rows - ub, lb - rows), 0.0)
        np.testing.assert_allclose(s0 - relax.SLACK_PAD, need, rtol=1e-12, atol=1e-12)
        checked += int(np.any(s0 > relax.SLACK_PAD))
    assert checked  # some closure starts outside its bounds


def test_a_closure_its_guess_satisfies_is_not_solved() -> None:
    """A closure whose rows all hold at the guess proves nothing: the bound passes it without
    an elastic solve (the push-twist with the pusher: every closure of its plan starts
    inside its bounds), and solves the ones that start outside (the nut beam's)."""
    from lgpforce import relax

    def solves(problem_file: str, skeleton: str) -> tuple[list, int, int]:
        c = compile_skeleton(load_problem(ROOT / "problems" / problem_file), skeleton)
        program = build_program(c, SolveOptions())
        x0 = np.clip(program.bounds["x0"], program.bounds["lbx"], program.bounds["ubx"])
        calls, inside = [], 0
        for whole in relax.closures(c, program):
            inside += int(np.all(np.array(whole.solver.excess(x0[whole.columns])) == 0.0))
            for cl in [whole] + ([whole.core] if whole.core is not None else []):
                solver = cl.solver

                class Counted:
                    lo, hi, excess = solver.lo, solver.hi, solver.excess

                    def __call__(self, *args, _solver=solver, **kw):
                        calls.append(1)
                        return _solver(*args, **kw)

                    def stats(self, _solver=solver):
                        return _solver.stats()

                cl.solver = Counted()
        return stability_bound(c, program)[0], len(calls), inside

    violations, calls, inside = solves(
        "bottle_pushtwist_mat_tool.yaml", "pick left pusher side; tool_twist left pusher cap "
        "bottle; place left pusher red_mat; remove_cap left cap bottle top")
    assert violations == [] and inside >= 1 and calls == 0
    violations, calls, inside = solves("nut_second_arm.yaml",
                                       "pick left spanner side; tool_twist left spanner nut bolt")
    # the beam's closure (its stability core first), and its restart
    assert violations and inside == 0 and calls >= 2


def test_the_bounds_name_the_prefix_that_is_infeasible_on_its_own() -> None:
    """The reach bound's grasp and the stability bound's closure rows fix how many leading
    actions are infeasible whatever follows: the cucumber into the occupied vise (the
    closure's rows of keyframes 1-2 need slack alone, not those of the slice at 5), the
    right arm's grasp on the far spanner (action 2, the first out of reach), the whole
    spanner twist on the bare beam (its closure lies in its two keyframes)."""
    from lgpforce.planner import _compiled, bounded

    def prefix(problem_file: str, skeleton: str) -> int | None:
        problem = load_problem(ROOT / "problems" / problem_file)
        from lgpforce.planner import check

        c, program = _compiled(problem, check(problem, skeleton), 0.0, SolveOptions())
        result = bounded(c, program, SolveOptions(), 0.0)
        assert result is not None and not result.success
        return result.infeasible_prefix

    assert prefix("cutting_vise_block.yaml",
                  "pick left cucumber top; place left cucumber vise; close_vise vise cucumber; "
                  "pick left knife side; slice_cut left knife cucumber") == 2
    assert prefix("nut_second_arm.yaml",
                  "pick left beam top; pick right spanner side; tool_twist right spanner nut "
                  "bolt") == 2
    assert prefix("nut_second_arm.yaml",
                  "pick left spanner side; tool_twist left spanner nut bolt") == 2


# --- the lean compile the bounds judge (Compiler.lean) ------------------------------------

LEAN_CASES = [
    ("nut_second_arm.yaml", "pick left spanner top; pick right beam top; tool_twist left "
                            "spanner nut bolt"),
    ("nut_second_arm.yaml", "pick right beam top; hand_twist left nut bolt top"),
    ("nut_three_weights.yaml", "pick left weight_heavy side; place left weight_heavy beam; "
                               "pick left spanner side; tool_twist left spanner nut bolt"),
    ("bottle_fixturing_two_arms.yaml", "pick left bottle side; grasp_twist right cap bottle "
                                       "top; remove_cap right cap bottle top"),
    ("cutting_vise_block.yaml", "pick left cucumber top; place left cucumber vise; close_vise "
                                "vise cucumber; pick left knife side; slice_cut left knife "
                                "cucumber"),
    ("bottle_pushtwist_mat_tool.yaml", "pick left pusher side; tool_twist left pusher cap "
                                       "bottle; place left pusher red_mat; remove_cap left cap "
                                       "bottle top"),
]


def _compile_mode(problem, skeleton: str, lean: bool, robust: bool = False):
    from lgpforce import operators as ops
    from lgpforce.nlp import compile_skeleton as compile_in_mode
    from lgpforce.planner import check, scene_of

    return compile_in_mode(scene_of(problem), check(problem, skeleton),
                           lambda n: ops.operator(problem.domain, n).builder, robust,
                           lean=lean)


def _element_names(c) -> list[str]:
    return [f"{key}[{i}]" for key, block in zip(c._xkeys, c._x, strict=True)
            for i in range(block.shape[0])]


@pytest.mark.parametrize("robust", [False, True], ids=["nominal", "robust"])
@pytest.mark.parametrize("case", LEAN_CASES, ids=lambda c: c[0].removesuffix(".yaml"))
def test_the_lean_compile_has_the_whole_programs_closures(case, robust: bool) -> None:
    """Without the rows keeping the arms clear (every one on a configuration) and without
    the configuration guesses nothing else needs, the lean compile has the same closures as
    the whole program: the same rows (values at random points of their variables), bounds,
    variables and starting values, so the same verdict. Its rows are a subset of the whole
    program's, which has the clearance rows besides."""
    import casadi as ca

    from lgpforce import relax

    problem = load_problem(ROOT / "problems" / case[0])
    level = 0.3 if robust else None
    sides = []
    for lean in (False, True):
        c = _compile_mode(problem, case[1], lean, robust)
        program = build_program(c, SolveOptions())
        sides.append((c, program, relax.closures(c, program)))
    (cw, pw, whole), (cl_, pl, lean_closures) = sides
    assert cl_.lean and not cw.lean
    assert pl.nlp["g"].shape[0] < pw.nlp["g"].shape[0]
    assert not any("clear of" in g.label and "hand" in g.label for g in cl_.groups)
    assert len(whole) == len(lean_closures) >= 1
    rng = np.random.default_rng(0)
    for a, b in zip(whole, lean_closures, strict=True):
        assert a.keyframe == b.keyframe and len(a.rows) == len(b.rows)
        assert ([cw.groups[g].label for g in a.groups] == [cl_.groups[g].label for g in b.groups])
        names_w, names_l = _element_names(cw), _element_names(cl_)
        assert [names_w[j] for j in a.columns] == [names_l[j] for j in b.columns]
        for key in ("x0", "lbx", "ubx"):
            assert np.array_equal(pw.bounds[key][a.columns], pl.bounds[key][b.columns])
        for key in ("lbg", "ubg"):
            assert np.array_equal(np.asarray(pw.bounds[key])[a.rows],
                                  np.asarray(pl.bounds[key])[b.rows])
        values = []
        for program, cl in ((pw, a), (pl, b)):
            y = program.nlp["x"][cl.columns.tolist()]
            inputs = [y] + ([program.nlp["p"]] if robust else [])
            values.append(ca.Function("rows", inputs, [program.nlp["g"][cl.rows.tolist()]]))
        lo, hi = pw.bounds["lbx"][a.columns], pw.bounds["ubx"][a.columns]
        for _ in range(3):
            y = np.clip(pw.bounds["x0"][a.columns] + rng.normal(0, 0.1, len(a.columns)), lo, hi)
            args = [y] + ([level] if robust else [])
            np.testing.assert_allclose(np.array(values[0](*args)), np.array(values[1](*args)),
                                       rtol=1e-12, atol=1e-12)
    verdicts = [relax.bound_verdict(c, program, level) for c, program, _ in sides]
    assert ([(v.label, v.keyframe, v.kind) for v in verdicts[0][0]]
            == [(v.label, v.keyframe, v.kind) for v in verdicts[1][0]])
    np.testing.assert_allclose([v.value for v in verdicts[0][0]],
                               [v.value for v in verdicts[1][0]], rtol=1e-9, atol=1e-12)
    assert verdicts[0][2] == verdicts[1][2]


def test_a_lean_compile_solves_no_configuration_it_does_not_need(monkeypatch) -> None:
    """The right arm holding the beam while the left twists the nut by hand: the lean compile
    runs no inverse kinematics (its configurations start at home), the whole program one per
    configuration of the arms that move."""
    from lgpforce import ik

    problem = load_problem(ROOT / "problems" / "nut_second_arm.yaml")
    skeleton = "pick right beam top; hand_twist left nut bolt top"
    calls = []
    solve = ik._solve
    monkeypatch.setattr(ik, "_solve", lambda *a, **k: calls.append(1) or solve(*a, **k))
    ik._SOLVED.clear()
    lean = _compile_mode(problem, skeleton, lean=True)
    x0 = build_program(lean, SolveOptions()).bounds["x0"]
    assert calls == []
    names = _element_names(lean)
    q_left = np.array([x0[i] for i, n in enumerate(names) if n.startswith("k2_q_left[")])
    assert len(q_left) == 7
    np.testing.assert_array_equal(q_left, lean.scene.robots["left"].home)
    _compile_mode(problem, skeleton, lean=False).transcribe(0.0)
    assert len(calls) == 3  # the right arm at the beam, the left at the nut and turned


@pytest.mark.parametrize("case", LEAN_CASES, ids=lambda c: c[0].removesuffix(".yaml"))
def test_deferred_configuration_guesses_are_the_ones_solved_at_once(case, monkeypatch) -> None:
    """A configuration guess is solved when first needed, from the inputs it had when asked:
    the whole program's initial point is the one solving each at once gives, bit for bit."""
    from lgpforce import ik
    from lgpforce.nlp import Compiler

    problem = load_problem(ROOT / "problems" / case[0])
    ik._SOLVED.clear()
    deferred = build_program(_compile_mode(problem, case[1], lean=False),
                             SolveOptions()).bounds["x0"]
    ik_guess = Compiler.ik_guess

    def at_once(self, robot, *args, **kw):
        ik_guess(self, robot, *args, **kw)
        guess = self.robots[robot].q_guess
        if not isinstance(guess, np.ndarray):
            guess.resolve(self)

    monkeypatch.setattr(Compiler, "ik_guess", at_once)
    ik._SOLVED.clear()
    eager = build_program(_compile_mode(problem, case[1], lean=False),
                          SolveOptions()).bounds["x0"]
    np.testing.assert_array_equal(deferred, eager)


def test_a_pruned_skeletons_certificate_is_the_whole_programs() -> None:
    """The bounds judge the lean compile; the certificate of a skeleton they prune shows the
    whole program (its size, every configuration's guess)."""
    problem = load_problem(ROOT / "problems" / "nut_second_arm.yaml")
    skeleton = "pick right beam top; hand_twist left nut bolt top"
    result = solve_skeleton(problem, skeleton, bound_first=True)
    assert not result.solved and result.solve.compiler.lean
    assert "wrist torque about the grasp axis" in result.reasons[0]
    whole = build_program(_compile_mode(problem, skeleton, lean=False), SolveOptions())
    plan = result.plan
    assert plan["timing"]["nlp"]["variables"] == whole.nlp["x"].shape[0]
    assert plan["timing"]["nlp"]["constraints"] == whole.nlp["g"].shape[0]
    assert plan["violations"][0] == result.reasons[0]
    home = result.solve.compiler.scene.robots["left"].home
    twist = plan["keyframes"][2]
    assert not np.allclose(twist["q"]["left"], home)  # its IK guess, not the lean home


def test_a_support_proven_infeasible_by_itself_holds_whoever_twists() -> None:
    """The bare beam's patch on the table cannot take the tight nut's twist: its rows alone
    (the corner forces, the bolt's lateral force) need slack, whether a hand or the spanner
    twists (``infeasible_support`` is the twist's keyframe). With the weight on the beam the
    side-grasped spanner's twist fails at the patch too, but only with the spanner's sweep
    pinning where the weight may stand: the support alone holds, and the top grasp solves
    (test_search). On the loose-nut problem the proof switches at the beam's capacity from
    cvxpy/clarabel."""
    from lgpforce import relax

    def support(problem, skeleton: str):
        c = compile_skeleton(problem, skeleton)
        violations, _x, _prefix, k, _action = relax.bound_verdict(
            c, build_program(c, SolveOptions()))
        return [v.label.split(" (")[0] for v in violations], k

    tight = load_problem(ROOT / "problems" / "nut_weight_spanner.yaml")
    labels, k = support(tight, "hand_twist left nut bolt top")
    assert "beam-table patch equilibrium" in labels and k == 1
    labels, k = support(tight, "pick left spanner side; tool_twist left spanner nut bolt")
    assert "beam-table patch equilibrium" in labels and k == 2
    labels, k = support(tight, "pick left weight side; place left weight beam; pick left "
                               "spanner side; tool_twist left spanner nut bolt")
    assert "beam-table patch equilibrium" in labels and k is None
    loose = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    capacity = beam_torque_capacity(loose)
    assert support(with_twist(loose, 1.1 * capacity), "hand_twist left nut bolt top")[1] == 1
    assert support(with_twist(loose, 0.9 * capacity), "hand_twist left nut bolt top") == ([], None)


def test_a_guess_towards_a_target_on_its_own_configuration_takes_the_target_when_asked() -> None:
    """A target that depends on the configuration being guessed (the hand 5 cm above where
    the new configuration puts it) is taken at that configuration's guess when asked, as
    solving at once does, not when the guess is solved (which would need itself)."""
    import casadi as ca

    from lgpforce.ik import solve_ik
    from lgpforce.nlp import Compiler
    from lgpforce.planner import scene_of
    from lgpforce.scene import GRASP_FRAME
    from lgpforce.skeleton import Skeleton
    from lgpforce.spatial import homogeneous

    problem = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    c = Compiler(scene_of(problem), Skeleton([]))
    info = c.scene.robots["left"]
    q = c.move("left")
    R, p = c.tcp("left")
    c.ik_guess("left", (R, p + ca.DM([0.0, 0.0, 0.05])))
    x0 = c._initial()
    start = len(x0) - q.shape[0]
    R_home, p_home = info.kin.frame_pose(ca.DM(info.home), GRASP_FRAME)
    T = homogeneous(np.array(R_home), np.array(p_home).reshape(3) + [0.0, 0.0, 0.05])
    expected, _err = solve_ik(info.kin.model, info.base, GRASP_FRAME, T, info.home, None,
                              seed=c.k)
    np.testing.assert_array_equal(x0[start:], expected)


def _closure_needs_slack(cl, program) -> bool:
    """Whether ``cl`` needs slack from the program's guess and a perturbed start."""
    from lgpforce.relax import _needs_slack

    x0 = np.clip(program.bounds["x0"], program.bounds["lbx"], program.bounds["ubx"])
    x, _ = _needs_slack(cl.solver, cl.columns, x0, program.bounds, None,
                        np.random.default_rng(0))
    return x is not None


def test_a_closures_core_is_it_without_its_geometry_rows() -> None:
    """The spanner's twist on the weighted beam: the keyframe's closure holds the spanner's
    footprint rows against the weights; its core drops them (and only them) on the same
    variables. The core already needs slack (the beam slides whatever the heading), and so
    does the whole closure, which it relaxes."""
    from lgpforce.relax import closures

    problem = load_problem(ROOT / "problems" / "nut_three_weights.yaml")
    sk = ("pick left weight_heavy side; place left weight_heavy beam; pick left spanner side; "
          "tool_twist left spanner nut bolt")
    c = compile_skeleton(problem, sk)
    program = build_program(c, SolveOptions())
    whole = next(cl for cl in closures(c, program) if cl.core is not None)
    core = whole.core
    kind = {r: grp.kind for grp, rows in zip(c.groups, c.group_rows(), strict=True)
            for r in rows}
    dropped = sorted(set(whole.rows.tolist()) - set(core.rows.tolist()))
    assert set(core.rows.tolist()) < set(whole.rows.tolist())
    assert dropped and all(kind[r] == "geometry" for r in dropped)
    assert all(kind[r] != "geometry" for r in core.rows.tolist())
    np.testing.assert_array_equal(core.columns, whole.columns)
    assert _closure_needs_slack(core, program) and _closure_needs_slack(whole, program)

    class NotCalled:
        def __call__(self, *args, **kw):
            raise AssertionError("the whole closure was solved after its core had pruned")

    solver = whole.solver
    whole.solver = NotCalled()
    whole.solver.excess = solver.excess
    violations, _x = stability_bound(c, program)
    assert violations and violations[0].label.startswith("beam-table patch equilibrium")


def test_a_geometric_conflict_is_still_found_by_the_whole_closure() -> None:
    """The cucumber placed in the vise where the block stands: the closure's stability core
    is feasible, and only its footprint rows prove the skeleton infeasible, which the bound
    still reports (a geometry group, whatever the arms do)."""
    from lgpforce.relax import closures

    problem = load_problem(ROOT / "problems" / "cutting_vise_block.yaml")
    sk = ("pick left cucumber top; place left cucumber vise; close_vise vise cucumber; "
          "pick left knife side; slice_cut left knife cucumber")
    c = compile_skeleton(problem, sk)
    program = build_program(c, SolveOptions())
    violations, _x = stability_bound(c, program)
    assert violations and "cucumber clear of block" in violations[0].label
    assert violations[0].kind == "geometry"
    tiered = [cl for cl in closures(c, program) if cl.core is not None]
    assert tiered and not any(_closure_needs_slack(cl.core, program) for cl in tiered)


def test_an_action_proven_infeasible_by_itself_is_its_robots_own_condition() -> None:
    """With the heavy weight on the beam the support holds, and what fails is the hand twist
    itself: the whole nut torque goes through the Panda's joint 7, whose effort limit
    (Pinocchio's model) is below it even widened by the hand's weight. That row is constant,
    the acting robot's own (``Compiler.actor_groups``), so ``infeasible_action`` is the
    twist's keyframe; with the torque at 0.9 of the wrist's limit it is not. A failing patch
    under the cucumber is the support's, though the cut sets its frame: not the action's."""
    from lgpforce import relax
    from lgpforce.robots import load_arm

    def verdict(problem, skeleton: str):
        c = compile_skeleton(problem, skeleton)
        violations, _x, _prefix, support, action = relax.bound_verdict(
            c, build_program(c, SolveOptions()))
        return [v.label.split(" (")[0] for v in violations], support, action

    nut = load_problem(ROOT / "problems" / "nut_three_weights.yaml")
    twist = ("pick left weight_heavy side; place left weight_heavy beam; "
             "hand_twist left nut bolt top")
    limit = float(load_arm("panda", 0.04).effortLimit[6])
    torque = abs(nut.task.operations["twist"].wrench[5])
    assert torque > 1.03 * limit
    labels, support, action = verdict(nut, twist)
    assert labels == ["left twisting nut: wrist torque about the grasp axis"]
    assert support is None and action == 3
    labels, _support, action = verdict(with_twist(nut, 0.9 * limit), twist)
    assert "left twisting nut: wrist torque about the grasp axis" not in labels
    assert action is None
    labels, support, action = verdict(nut, "hand_twist left nut bolt top")
    assert "beam-table patch equilibrium" in labels and support == 1 and action is None
    cutting = load_problem(ROOT / "problems" / "cutting_vise_block.yaml")
    labels, support, action = verdict(cutting, "pick left knife side; slice_cut left knife "
                                               "cucumber")
    assert labels[0] == "cucumber-table patch equilibrium" and action is None
