"""The keyframe NLP's solvers: the elastic twin's Lagrangian Hessian and constraint Jacobian,
shared from the exact program, equal the ones CasADi derives for the elastic program itself;
the iteration cap stops a solve where it is told to."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from lgpforce import load_problem
from lgpforce.nlp import Group, Report, SolveOptions
from lgpforce.planner import _compiled
from lgpforce.skeleton import load_skeleton

ROOT = Path(__file__).resolve().parents[1]


def _program(problem_file: str, skeleton: str, margin: float = 0.0):
    problem = load_problem(ROOT / "problems" / problem_file)
    return _compiled(problem, load_skeleton(str(ROOT / "skeletons" / skeleton)), margin,
                     SolveOptions())


@pytest.mark.parametrize(("problem_file", "skeleton", "margin"), [
    ("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt", 0.0),
    ("nut_weight_spanner.yaml", "nut_weight_spanner.txt", 0.0),
    ("bottle_robust_surfaces.yaml", "bottle_red_mat_palm.txt", 0.3),  # robust: a parameter
])
def test_shared_elastic_derivatives_equal_the_elastic_programs_own(problem_file: str,
                                                                   skeleton: str,
                                                                   margin: float) -> None:
    """The elastic twin's Hessian and constraint Jacobian, composed from the exact
    program's, against the ones CasADi derives from the elastic program's own rows."""
    from lgpforce.nlp import _Elastic

    c, program = _program(problem_file, skeleton, margin)
    lazy = program.lazy
    elastic = _Elastic(c, lazy.nlp, lazy.bounds, lazy.options, lazy.hessian,
                       program.solver.get_function("nlp_jac_g"))
    solver = elastic.solver
    assert solver.get_function("nlp_jac_g").name() == "elastic_jac_g"
    nx = solver.size1_in("x0")
    ng = solver.size1_in("lbg")
    npar = solver.size1_in("p")
    x, p = ca.SX.sym("x", nx), ca.SX.sym("p", npar)
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", ng)
    f = solver.get_function("nlp_f")(x, p)
    g = solver.get_function("nlp_g")(x, p)
    own = ca.Function("own", [x, p, lam_f, lam_g],
                      [ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), x)[0])])
    rng = np.random.default_rng(0)
    x0 = np.clip(np.concatenate([program.bounds["x0"], np.zeros(nx - len(program.bounds["x0"]))])
                 + rng.normal(0.0, 0.05, nx), -1e3, 1e3)
    for trial in range(3):
        args = (x0 + rng.normal(0.0, 0.05, nx), np.full(npar, margin), rng.uniform(0.5, 2.0),
                rng.normal(0.0, 1.0, ng))
        shared = np.array(ca.densify(elastic.hess_lag(*args)))
        reference = np.array(ca.densify(own(*args)))
        assert np.abs(reference).max() > 1e-3, trial  # the rows carry curvature
        np.testing.assert_allclose(shared, reference, rtol=1e-8,
                                   atol=1e-9 * np.abs(reference).max())
    own_jacobian = ca.Function("own_jac", [x, p], [g, ca.jacobian(g, x)])
    for trial in range(3):
        args = (x0 + rng.normal(0.0, 0.05, nx), np.full(npar, margin))
        shared_g, shared_j = solver.get_function("nlp_jac_g")(*args)
        own_g, own_j = own_jacobian(*args)
        assert shared_j.sparsity() == own_j.sparsity(), trial  # the same KKT structure
        np.testing.assert_array_equal(np.array(shared_g), np.array(own_g))
        np.testing.assert_allclose(np.array(ca.densify(shared_j)),
                                   np.array(ca.densify(own_j)), rtol=1e-12, atol=1e-12)


def test_the_iteration_cap_stops_a_solve_where_it_is_told() -> None:
    _c, program = _program("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt")
    solver, bounds = program.solver, program.bounds
    kw = {"x0": np.clip(bounds["x0"], bounds["lbx"], bounds["ubx"]), "lbx": bounds["lbx"],
          "ubx": bounds["ubx"], "lbg": bounds["lbg"], "ubg": bounds["ubg"]}
    program.cap.start(3)
    solver(**kw)
    assert solver.stats()["return_status"] == "User_Requested_Stop"
    assert solver.stats()["iter_count"] == 3
    program.cap.start(None)
    solver(**kw)
    assert solver.stats()["return_status"] != "User_Requested_Stop"
    assert solver.stats()["iter_count"] > 3


def test_a_tightened_level_starts_from_the_nominal_optimum() -> None:
    """The robust program shares the nominal program's variable blocks (same keyframe and
    name) and adds its own; from the nominal optimum a tightened level is settled by the
    exact program alone, in fewer iterations than solved cold (the whole program from its
    guess first)."""
    from lgpforce.nlp import solve_compiled, start_from

    problem = load_problem(ROOT / "problems" / "bottle_robust_surfaces.yaml")
    sk = load_skeleton(str(ROOT / "skeletons" / "bottle_red_mat_palm.txt"))
    nominal_c, nominal = _compiled(problem, sk, 0.0, SolveOptions())
    solved = solve_compiled(nominal_c, SolveOptions(), nominal)
    assert solved.success
    robust_c, robust = _compiled(problem, sk, 0.2, SolveOptions())
    x = start_from(nominal_c, solved.x, robust_c)
    shared = set(nominal_c._xkeys) & set(robust_c._xkeys)
    assert shared and set(robust_c._xkeys) - shared  # the robust program has blocks of its own
    offset = 0
    nominal_at = {}
    for key, block in zip(nominal_c._xkeys, nominal_c._x, strict=True):
        nominal_at[key] = solved.x[offset:offset + block.shape[0]]
        offset += block.shape[0]
    offset = 0
    initial = robust_c._initial()
    for key, block in zip(robust_c._xkeys, robust_c._x, strict=True):
        n = block.shape[0]
        np.testing.assert_array_equal(x[offset:offset + n], nominal_at[key] if key in shared
                                      else initial[offset:offset + n])
        offset += n
    options = SolveOptions(seeds=1)
    warm = solve_compiled(robust_c, options, robust, margin=0.2, x_start=x)
    cold = solve_compiled(robust_c, options, robust, margin=0.2)
    assert warm.success and cold.success
    assert warm.iterations < cold.iterations


@pytest.mark.parametrize("first_try", [True, False])
def test_a_skeleton_starts_from_its_solved_prefix_and_needs_fewer_iterations(
        monkeypatch, first_try: bool) -> None:
    """The two-arm bottle: the prefix up to the twist is solved on its own (the search's pose
    bound); the whole skeleton then starts from its optimum: the whole program's first try
    from there, or (that try switched off) the warm start for the keyframe after it only."""
    from lgpforce import nlp
    from lgpforce.nlp import solve_compiled
    from lgpforce.planner import _start, prefix_length

    if not first_try:
        monkeypatch.setattr(nlp, "DIRECT_MAX_ITER", 0)

    problem = load_problem(ROOT / "problems" / "bottle_fixturing_two_arms.yaml")
    sk = load_skeleton(str(ROOT / "skeletons" / "bottle_second_arm.txt"))
    assert prefix_length(sk) == 2
    c, program = _compiled(problem, sk, 0.0, SolveOptions())
    x_start, solved = _start(problem, sk, SolveOptions(), 0.0, c)
    assert solved == 2 and x_start is not None
    warm = solve_compiled(c, SolveOptions(), program, x_start=x_start, solved_keyframes=solved)
    cold = solve_compiled(c, SolveOptions(), program)
    assert warm.success and cold.success
    assert warm.iterations < cold.iterations



def _solve_twice(problem_file: str, skeleton: str, margin: float = 0.0):
    """Seeds 0 then 1 in one process (the program kept), then seed 1 in a fresh cache."""
    from lgpforce.bench import _cold
    from lgpforce.planner import solve_skeleton

    problem = load_problem(ROOT / "problems" / problem_file)
    sk = str(ROOT / "skeletons" / skeleton)

    def solve(seed: int):
        return solve_skeleton(problem, sk, SolveOptions(seed=seed, seeds=1 if margin else 2),
                              margin=margin).solve

    _cold()
    first, second = solve(0), solve(1)
    _cold()
    return first, second, solve(1)


@pytest.mark.parametrize(("problem_file", "skeleton", "margin"), [
    # from the solved prefix up to the twist (x_start and solved keyframes)
    ("bottle_fixturing_high_friction_table.yaml", "bottle_grasp.txt", 0.0),
    # a tightened level, from the nominal optimum (x_start, the whole program)
    ("bottle_robust_surfaces.yaml", "bottle_red_mat_palm.txt", 0.3),
])
def test_a_solve_that_drew_nothing_from_its_seed_is_what_another_seed_would_find(
        problem_file: str, skeleton: str, margin: float) -> None:
    first, second, fresh = _solve_twice(problem_file, skeleton, margin)
    assert first.success and not first.seeded and not first.reused
    assert second.reused and not fresh.reused
    # the kept result is the one seed 1 finds when it solves from scratch
    np.testing.assert_array_equal(second.x, fresh.x)
    assert (second.iterations, second.attempts, second.status) == (
        fresh.iterations, fresh.attempts, fresh.status)


def test_a_solve_that_ran_seeded_restarts_is_solved_again_for_another_seed() -> None:
    """Fingertips on the mat: infeasible, decided by the elastic restarts, which are drawn
    from the seed; the two seeds take different paths (iteration counts) to the verdict."""
    first, second, fresh = _solve_twice("bottle_pushtwist_mat.yaml", "bottle_fingertips.txt")
    assert not first.success and first.seeded and first.attempts > 1
    assert not second.reused
    assert second.iterations == fresh.iterations != first.iterations


def test_the_stability_bound_verdict_is_kept_per_seed_only_where_a_restart_decided_it() -> None:
    """A rejected skeleton's proof runs the seeded restart (kept per seed); a feasible
    bound that every closure passed at its first try holds for every seed."""
    from lgpforce.relax import stability_bound

    for problem_file, skeleton, rejected in (("cutting_knife_top_hard.yaml", "cutting_top.txt",
                                              True),
                                             ("cutting_knife_top_soft.yaml", "cutting_top.txt",
                                              False)):
        c, program = _program(problem_file, skeleton)
        program.bound_verdicts.clear()
        v0, _ = stability_bound(c, program, None, 0)
        v1, x1 = stability_bound(c, program, None, 1)
        assert bool(v0) == bool(v1) == rejected
        assert set(program.bound_verdicts) == ({(None, 0), (None, 1)} if rejected
                                               else {(None, None)})
        program.bound_verdicts.clear()
        fresh, x_fresh = stability_bound(c, program, None, 1)
        assert [str(v) for v in fresh] == [str(v) for v in v1]
        assert (x1 is None and x_fresh is None) or np.array_equal(x1, x_fresh)


def _pinocchio_sphere_centres(c, robot: str, q: np.ndarray) -> np.ndarray:
    """World centres (n, 3) of ``Compiler.robot_spheres(robot)`` at ``q``, by Pinocchio:
    the hand spheres in the hand frame, then the fitted spheres of links 7, 6, 5."""
    import pinocchio as pin

    from lgpforce.nlp import ARM_SPHERE_LINKS, HAND_FRAME
    from lgpforce.spheres import fit_link_spheres

    info = c.scene.robots[robot]
    model = info.kin.model
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    base = pin.SE3(info.base[:3, :3], info.base[:3, 3])
    hand = base * data.oMf[model.getFrameId(HAND_FRAME)]
    out = [hand.act(np.array(s[:3])) for s in c.hand_spheres(robot)]
    for link in fit_link_spheres(links=ARM_SPHERE_LINKS):
        frame = base * data.oMf[model.getFrameId(link.frame)]
        out += [frame.act(np.asarray(p, float)) for p, r in zip(link.centres, link.radii,
                                                                 strict=True) if r > 0.015]
    return np.array(out)


def test_the_arm_pair_rows_stand_on_centres_tied_to_pinocchios_sphere_centres() -> None:
    """The two arms' clearance rows are written on sphere centres lifted to variables: at
    random configurations with those variables set to Pinocchio's sphere centres, every
    tying equality row holds, and the pair rows are squared distances of those centres
    minus the squared radius sums; the pair rows depend on no configuration."""
    c, program = _program("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt")
    assert c.lifted, "the two-arm skeleton has arm pairs"
    x_sym = ca.vertcat(*c._x)
    offsets = np.concatenate([[0], np.cumsum([b.shape[0] for b in c._x])]).astype(int)
    block = {id(b): slice(offsets[i], offsets[i + 1]) for i, b in enumerate(c._x)}
    bounds = program.bounds
    rng = np.random.default_rng(3)
    ties = [g for g in c.groups if " sphere " in g.label and " centre at q_" in g.label]
    pairs = [g for g in c.groups if ": clear of " in g.label and g.label.split()[-1]
             in c.scene.robots]
    assert len(ties) == len(c.lifted) and len(pairs) == 3  # twist, turned twist, uncapping
    # each pair group's centres are tied to the configurations of its own keyframe: the
    # acting arm's (turned, for the turned twist), the other arm's latest
    latest = {}
    for b, name, k in zip(c._x, c._xnames, c._xk, strict=True):
        if name.startswith("q_"):
            latest.setdefault((name, k), b)

    def configuration(name: str, k: int):
        return latest[max((n, kk) for n, kk in latest if n == name and kk <= k)]

    for g in pairs:
        acting, other = g.label.split()[0], g.label.split()[-1]
        used = [lc for lc in c.lifted.values() if ca.depends_on(g.expr, lc.var)]
        assert {lc.robot for lc in used} == {acting, other}
        for lc in used:
            name = (f"q_{acting}_turned" if lc.robot == acting and " turned:" in g.label
                    else f"q_{lc.robot}")
            assert lc.q is configuration(name, g.keyframe), (g.label, lc)
    # the pair rows see the arms through the lifted centres only (no configuration): each
    # arm's kinematics enters the Hessian once per sphere, not once per pair
    configurations = [b for b, name in zip(c._x, c._xnames, strict=True)
                      if name.startswith("q_")]
    assert not any(ca.depends_on(g.expr, q) for g in pairs for q in configurations)

    def values(groups, x):
        return np.array(ca.Function("v", [x_sym], [ca.vertcat(*[g.expr for g in groups])])(x)
                        ).reshape(-1)

    radii = {r: c.robot_spheres(r)[1] for r in c.scene.robots}
    for _ in range(2):
        x = np.clip(bounds["x0"], bounds["lbx"], bounds["ubx"]).copy()
        lo, hi = bounds["lbx"], bounds["ubx"]
        for b, name in zip(c._x, c._xnames, strict=True):
            if name.startswith("q_"):
                s = block[id(b)]
                x[s] = rng.uniform(lo[s], hi[s])
        known = {}
        for lc in c.lifted.values():
            q = x[block[id(lc.q)]]
            known.setdefault(lc.robot, []).append(_pinocchio_sphere_centres(c, lc.robot, q)
                                                  [lc.sphere])
            x[block[id(lc.var)]] = known[lc.robot][-1]
        np.testing.assert_allclose(values(ties, x), 0.0, atol=1e-12)
        # every pair row is |c_a - c_b|^2 - (r_a + r_b)^2 of two of the lifted centres
        mine, theirs = (np.array(known[r]) for r in ("left", "right"))
        r_mine = np.array([radii["left"][lc.sphere] for lc in c.lifted.values()
                           if lc.robot == "left"])
        r_theirs = np.array([radii["right"][lc.sphere] for lc in c.lifted.values()
                             if lc.robot == "right"])
        table = (np.sum((mine[:, None] - theirs[None]) ** 2, axis=2)
                 - (r_mine[:, None] + r_theirs[None]) ** 2).reshape(-1)
        rows = values(pairs, x)
        assert np.min(np.abs(rows[:, None] - table[None]), axis=1).max() < 1e-12


def test_a_groups_default_report_is_its_rows_worst_excess_over_their_bounds() -> None:
    """``nlp.Report`` computes the default report values numerically: checked against hand
    values (an equality pair, a one-sided row, a free row, an empty group, a group with its own
    report expression, a row that is not a number) and, on a compiled robust program at random
    points, against each group's excess written symbolically (CasADi's ``mmax``)."""
    x = ca.SX.sym("x", 3)
    inf = np.inf

    def group(label: str, expr, lb, ub, value=None, limit=0.0):
        return Group(label, 1, "a", ca.vec(ca.SX(expr)), np.asarray(lb, float),
                     np.asarray(ub, float), value, limit, "geometry")

    groups = [group("pair", ca.vertcat(x[0] - 1, x[1]), [0, 0], [0, 0]),
              group("upper", x[2] ** 2, [-inf], [4]),
              group("free", x[0], [-inf], [inf]),
              group("empty", ca.SX(0, 1), [], []),
              group("own", x[0] + x[1], [-inf], [1], value=(x[0] + x[1]) / 1.0, limit=1.0),
              group("root", ca.sqrt(x[1]), [0.5], [inf])]
    report = Report(groups, [x])
    values = report(np.array([3.0, -2.0, 1.0]))
    np.testing.assert_array_equal(values[:5], [2.0, -3.0, 0.0, 0.0, 1.0])
    assert np.isnan(values[5])  # sqrt(-2): not a number, so violated
    np.testing.assert_allclose(report(np.array([1.0, 4.0, 3.0]))[[0, 1, 5]], [4.0, 5.0, -1.5])
    # a real program: every group against its excess as a CasADi expression
    c, program = _program("bottle_robust_surfaces.yaml", "bottle_red_mat_palm.txt", 0.3)
    nlp = program.nlp
    symbolic = []
    for g in c.groups:
        if g.value is not None:
            symbolic.append(ca.SX(g.value))
            continue
        up, low = np.flatnonzero(np.isfinite(g.ub)), np.flatnonzero(np.isfinite(g.lb))
        parts = [g.expr[up.tolist()] - ca.DM(g.ub[up])] if len(up) else []
        parts += [ca.DM(g.lb[low]) - g.expr[low.tolist()]] if len(low) else []
        symbolic.append(ca.mmax(ca.vertcat(*parts)) if parts else ca.SX(0))
    reference = ca.Function("reference", [nlp["x"], nlp["p"]], [ca.vertcat(*symbolic)])
    rng = np.random.default_rng(3)
    x0 = program.bounds["x0"]
    for _ in range(3):
        point = x0 + rng.normal(0.0, 0.05, x0.shape)
        want = np.array(reference(point, 0.3)).reshape(-1)
        got = program.report(point, 0.3)
        assert np.abs(want).max() > 1e-3  # not all at zero
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def _with_mumps(monkeypatch) -> None:
    """Ipopt with MUMPS, the linear solver these tests' iterates were found with (lgpforce's
    own rounds differently, and its stages take other paths: tests/test_linsolve.py)."""
    from lgpforce import linsolve

    monkeypatch.setattr(linsolve, "_LIBRARY", [None])


def test_a_stage_stopped_at_the_cap_is_repaired_from_where_it_stopped(monkeypatch,
                                                                       capsys) -> None:
    """Keyframe 3 of the weight-and-spanner nut (the left hand's top grasp on the spanner)
    converges in 28 staged iterations with MUMPS; with the cap lowered to 20 the stage is
    stopped. Its elastic repair then starts where the stage stopped, converges, and the
    skeleton solves. (Repaired from where the stage began, as before, it ended
    Infeasible_Problem_Detected and the skeleton failed on that grasp's orientation.)"""
    from lgpforce import bench, nlp, solve_skeleton

    _with_mumps(monkeypatch)
    bench._cold()  # no kept optimum: solve it here
    monkeypatch.setattr(nlp, "DIRECT_MAX_ITER", 0)  # straight to the warm start
    monkeypatch.setattr(nlp, "STAGE_MAX_ITER", 20)
    monkeypatch.setattr(nlp, "RESTAGE_PREFIX", False)  # straight to the elastic repair
    problem = load_problem(ROOT / "problems" / "nut_weight_spanner.yaml")
    result = solve_skeleton(problem, str(ROOT / "skeletons" / "nut_weight_spanner.txt"),
                            SolveOptions(verbose=True), paths=False)
    log = capsys.readouterr().out.splitlines()
    (stage,) = [line for line in log if line.startswith("warm start keyframe 3:")]
    assert "exact failed" in stage and "User_Requested_Stop" in stage
    assert stage.endswith("Solve_Succeeded")
    assert result.solved, result.reasons
    bench._cold()


@pytest.mark.parametrize("restage", [True, False])
def test_a_failed_stage_frees_the_earlier_keyframes_before_the_elastic_repair(
        monkeypatch, capsys, restage: bool) -> None:
    """In the two-arm bottle, keyframe 2 (the right hand twists the cap while the left holds
    the bottle) cannot be solved with keyframe 1 fixed: the left hand's grasp on the bottle,
    chosen at the pick, is what has to move. Solving keyframes 1-2 together with the exact
    program finds it, and the elastic twin is never built; without that step the elastic
    program repairs the stage (and is built). (The whole program's first try, which
    converges here, is switched off to reach the warm start; Ipopt with MUMPS.)"""
    from lgpforce import bench, nlp, planner

    _with_mumps(monkeypatch)
    bench._cold()
    monkeypatch.setattr(nlp, "RESTAGE_PREFIX", restage)
    monkeypatch.setattr(nlp, "DIRECT_MAX_ITER", 0)
    problem = load_problem(ROOT / "problems" / "bottle_fixturing_two_arms.yaml")
    skeleton = "pick left bottle side; grasp_twist right cap bottle top"
    result = planner.solve_skeleton(problem, skeleton, SolveOptions(verbose=True),
                                    require_goal=False, paths=False)
    log = capsys.readouterr().out.splitlines()
    (stage,) = [line for line in log if line.startswith("warm start keyframe 2:")]
    assert "exact failed" in stage
    assert result.solved, result.reasons
    _c, program = next(v for k, v in planner._PROGRAMS.items() if k[1] == skeleton)
    if restage:
        assert ", keyframes 1-2 " in stage and "elastic" not in stage
        assert program.lazy.program is None
    else:
        assert "elastic" in stage and program.lazy.program is not None
    bench._cold()


@pytest.mark.parametrize("problem_file, skeleton, direct", [
    ("bottle_fixturing_two_arms.yaml", "pick left bottle side; grasp_twist right cap bottle top",
     True),
    ("nut_second_arm.yaml", "pick left spanner top; pick right beam top; tool_twist left "
     "spanner nut bolt", False)])
def test_the_whole_program_is_tried_first_and_the_warm_start_takes_over(
        monkeypatch, capsys, problem_file: str, skeleton: str, direct: bool) -> None:
    """The whole program from the guess first: the two-arm bottle's prefix converges so, in
    fewer Ipopt iterations than keyframe by keyframe (whose second stage fails with the
    bottle's grasp held); the spanner's twist on the held beam does not converge within the
    cap, and the warm start solves it as before, from the same guess."""
    from lgpforce import bench, nlp, planner

    problem = load_problem(ROOT / "problems" / problem_file)

    def solve(cap: int) -> tuple[planner.PlanResult, list[str]]:
        bench._cold()
        monkeypatch.setattr(nlp, "DIRECT_MAX_ITER", cap)
        result = planner.solve_skeleton(problem, skeleton, SolveOptions(verbose=True),
                                        require_goal=False, paths=False)
        return result, capsys.readouterr().out.splitlines()

    first, log = solve(nlp.DIRECT_MAX_ITER)
    staged, staged_log = solve(0)
    assert first.solved and staged.solved, (first.reasons, staged.reasons)
    (tried,) = [line for line in log if line.startswith("whole program first:")]
    warm = [line for line in log if line.startswith("warm start keyframe")]
    if direct:
        assert "Solve_Succeeded" in tried and warm == []
        assert first.solve.iterations < staged.solve.iterations
    else:
        assert "Solve_Succeeded" not in tried and warm
        stages = [line for line in staged_log if line.startswith("warm start keyframe")]
        assert warm == stages  # the same warm start, from the same guess
    bench._cold()


def test_the_solvers_skip_the_lagrangian_gradient_and_solve_the_same(monkeypatch) -> None:
    """The exact solver is built without CasADi's ``nlp_grad`` (the Lagrangian's gradient for
    the parameters' multipliers, which nothing reads), here on a robust program whose margin
    level is a parameter; from the same start it takes the same iterations to the same point
    as the same solver built with it."""
    from lgpforce import nlp

    _c, program = _program("bottle_robust_surfaces.yaml", "bottle_red_mat_palm.txt", 0.3)
    with pytest.raises(RuntimeError):
        program.solver.get_function("nlp_grad")
    hessian = program.lazy.hessian.exact()
    lean = nlp._ipopt(program.lazy.nlp, program.options, hessian=hessian)
    monkeypatch.setattr(nlp, "NO_MULTIPLIER_GRADIENT", {})
    full = nlp._ipopt(program.lazy.nlp, program.options, hessian=hessian)
    full.get_function("nlp_grad")  # CasADi's default builds it
    b = program.bounds
    args = dict(x0=np.clip(b["x0"], b["lbx"], b["ubx"]), lbx=b["lbx"], ubx=b["ubx"],
                lbg=b["lbg"], ubg=b["ubg"], p=0.3)
    a, z = lean(**args), full(**args)
    assert lean.stats()["iter_count"] == full.stats()["iter_count"] > 5
    np.testing.assert_array_equal(np.array(a["x"]), np.array(z["x"]))


def test_the_joint_restage_holds_the_robust_margin(monkeypatch) -> None:
    """Solved cold at a margin level, the two-arm bottle's keyframe 2 fails alone and is
    solved jointly with keyframe 1. Every staged solve, the joint one included, keeps the
    robust margin ``t`` (a keyframe-0 variable, shared by all keyframes) at its guess: a stage
    may not spend the margin later keyframes need."""
    from lgpforce import bench, nlp
    from lgpforce.nlp import solve_compiled

    bench._cold()
    problem = load_problem(ROOT / "problems" / "bottle_fixturing_two_arms.yaml")
    sk = load_skeleton("pick left bottle side; grasp_twist right cap bottle top")
    c, program = _compiled(problem, sk, 0.2, SolveOptions())
    sizes = [b.shape[0] for b in c._x]
    t_index = int(np.cumsum([0, *sizes])[c._xnames.index("robust_slack")])
    assert c._xk[c._xnames.index("robust_slack")] == 0
    calls: list[tuple[int, bool]] = []
    solver = program.solver

    class Recording:
        def __call__(self, **kw):
            lbx, ubx = np.asarray(kw["lbx"]), np.asarray(kw["ubx"])
            free = lbx < ubx
            calls.append((int(free.sum()), bool(free[t_index])))
            return solver(**kw)

        def stats(self):
            return solver.stats()

    monkeypatch.setattr(program, "_solver", Recording())
    solve_compiled(c, SolveOptions(), program, 0.2)
    staged = [free_t for n_free, free_t in calls if n_free < len(program.bounds["lbx"])]
    assert len(staged) >= 3  # keyframe 1, keyframe 2 alone, keyframes 1-2
    assert not any(staged)
    assert nlp.RESTAGE_PREFIX
    bench._cold()


@pytest.mark.parametrize("margin", [0.0, 0.2], ids=["nominal", "robust"])
def test_a_program_extending_a_built_prefix_adds_to_its_derivatives(margin: float) -> None:
    """The one-arm bottle's whole program is compiled from its prefix up to the twist (the
    search's pose bound solves that first): its exact Hessian is the prefix's plus that of the
    rows and objective terms it adds, and its constraint Jacobian the prefix solver's with the
    added rows' below, equal to differentiating the whole program again at random points
    (multipliers and margin level random too)."""
    from lgpforce import planner
    from lgpforce.nlp import _Hessian
    from lgpforce.planner import check

    problem = load_problem(ROOT / "problems" / "bottle_fixturing_one_arm.yaml")
    whole = check(problem, str(ROOT / "skeletons" / "bottle_red_mat.txt"))
    planner.clear_programs()
    prefix_c, prefix = _compiled(problem, load_skeleton("; ".join(
        str(a) for a in whole.actions[:3])), margin, SolveOptions())
    _ = prefix.solver  # built, as the pose bound's solve builds it
    c, program = _compiled(problem, whole, margin, SolveOptions())
    hessian = program.lazy.hessian
    assert c.extends(prefix_c) and hessian.base is not None
    assert hessian.base.variables < program.nlp["x"].shape[0]
    extended = hessian.exact()
    direct = _Hessian(program.nlp, SolveOptions()).exact()
    # the prefix's functions called, not the whole differentiated again
    assert extended.class_name() == "MXFunction" and direct.class_name() == "SXFunction"
    rng = np.random.default_rng(1)
    nx, ng = program.nlp["x"].shape[0], program.nlp["g"].shape[0]
    npar = program.nlp["p"].shape[0] if "p" in program.nlp else 0
    x0 = np.clip(program.bounds["x0"], program.bounds["lbx"], program.bounds["ubx"])
    for _ in range(3):
        args = [x0 + rng.normal(0, 0.05, nx), rng.uniform(0, 1, npar), rng.uniform(0.5, 2),
                rng.normal(0, 1, ng)]
        a, b = (np.array(ca.densify(f(*args))) for f in (extended, direct))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(b).max()))
    jac_extended = program.solver.get_function("nlp_jac_g")
    assert jac_extended.name() == "extended_jac_g"
    assert hessian.base is None  # the prefix's program is no longer referenced
    jac_direct = ca.Function("direct_jac_g", [program.nlp["x"], program.nlp.get(
        "p", ca.SX(0, 1))], [program.nlp["g"], ca.jacobian(program.nlp["g"], program.nlp["x"])])
    for _ in range(3):
        args = [x0 + rng.normal(0, 0.05, nx), rng.uniform(0, 1, npar)]
        for a, b in zip(jac_extended(*args), jac_direct(*args), strict=True):
            np.testing.assert_allclose(np.array(ca.densify(a)), np.array(ca.densify(b)),
                                       rtol=1e-12, atol=1e-12)


def test_a_polish_stopped_at_its_cap_short_of_feasible_is_resumed(monkeypatch,
                                                                  capsys) -> None:
    """nut_three_weights' accepted plan is warm-started with elastic repairs and polished
    from the feasible point they reach. With the polish capped at 20 iterations it stops
    with groups violated; resumed from there it converges, violating nothing, to a lower
    objective than the point it started from, which is what an unresumed polish keeps."""
    from lgpforce import bench, nlp, planner

    problem = load_problem(ROOT / "problems" / "nut_three_weights.yaml")
    skeleton = ("pick left weight_heavy side; place left weight_heavy beam; "
                "pick left spanner top; tool_twist left spanner nut bolt")
    monkeypatch.setattr(nlp, "POLISH_MAX_ITER", 20)
    objective = {}
    for resumes in (1, 0):
        bench._cold()
        monkeypatch.setattr(nlp, "POLISH_RESUMES", resumes)
        result = planner.solve_skeleton(problem, skeleton, SolveOptions(verbose=True),
                                        paths=False)
        log = [line for line in capsys.readouterr().out.splitlines()
               if line.startswith("polish 0")]
        assert result.solved, result.reasons
        assert log[0].startswith("polish 0: 20 iterations, User_Requested_Stop")
        assert not log[0].endswith(" 0 groups violated")
        if resumes:
            assert len(log) == 2 and log[1].startswith("polish 0 resumed: ")
            assert "Solve_Succeeded, 0 groups violated" in log[1]
        else:
            assert len(log) == 1
        _c, program = next(v for k, v in planner._PROGRAMS.items() if k[1] == skeleton)
        objective[resumes] = float(result.solve.evaluate(program.nlp["f"]))
    assert objective[1] < objective[0] - 1e-3
    bench._cold()


def _numbers(tree) -> list[float]:
    """Every number of a JSON-like tree, in order."""
    if isinstance(tree, dict):
        return [v for key in sorted(tree) for v in _numbers(tree[key])]
    if isinstance(tree, list | tuple):
        return [v for item in tree for v in _numbers(item)]
    return [float(tree)] if isinstance(tree, int | float) and not isinstance(tree, bool) else []


def test_after_an_elastic_stage_the_later_stages_go_straight_to_it(monkeypatch,
                                                                   capsys) -> None:
    """nut_three_weights' accepted plan: keyframe 2 (the heavy weight placed on the beam)
    needs the elastic repair. Tried anyway, the exact stages of keyframes 3 and 4 from the
    repaired point and their joint restages all stop at their caps; going straight to the
    elastic repair skips those iterations and reaches the same plan (its keyframes to 1e-6)."""
    from lgpforce import bench, nlp, planner

    problem = load_problem(ROOT / "problems" / "nut_three_weights.yaml")
    skeleton = ("pick left weight_heavy side; place left weight_heavy beam; "
                "pick left spanner top; tool_twist left spanner nut bolt")
    runs = {}
    for straight in (False, True):
        bench._cold()
        monkeypatch.setattr(nlp, "STRAIGHT_TO_ELASTIC", straight)
        result = planner.solve_skeleton(problem, skeleton, SolveOptions(verbose=True),
                                        paths=False)
        log = capsys.readouterr().out.splitlines()
        stages = {k: next(line for line in log if line.startswith(f"warm start keyframe {k}:"))
                  for k in (2, 3, 4)}
        assert result.solved, result.reasons
        assert "exact failed" in stages[2] and ", elastic " in stages[2]
        runs[straight] = (result.solve, stages, result.plan["keyframes"])
    for k in (3, 4):
        assert runs[False][1][k].count("User_Requested_Stop") == 2  # exact, then keyframes 1-k
        assert runs[True][1][k].startswith(f"warm start keyframe {k}: elastic ")
    assert runs[True][0].iterations < runs[False][0].iterations - 100
    # the same configurations and poses (the beam's corner forces, which statics leaves
    # undetermined, may be shared out otherwise)
    np.testing.assert_allclose(_numbers(runs[True][2]), _numbers(runs[False][2]), atol=1e-6)
    bench._cold()


def test_a_single_stage_that_is_the_whole_program_is_not_tried_exact_twice(monkeypatch,
                                                                          capsys) -> None:
    """The palm push-twist problem's fingertip twist: one keyframe, every variable and row in
    it, so its only warm-start stage is the whole program from the start step 1 tried.
    Without the rule it is tried exact twice from that start (step 1 stopped at 25
    iterations, the stage at 30) and attempt 0 solves the stage's elastic program again from
    its own optimum. With it, step 1 runs to the stage's cap and is the stage's exact try, and
    the stage's repair is attempt 0's: the same iterates after that (the same elastic repair,
    the same restart), the same verdict, 44 Ipopt iterations fewer."""
    import re

    from lgpforce import bench, nlp, planner

    problem = load_problem(ROOT / "problems" / "bottle_pushtwist_mat.yaml")
    runs = {}
    for single in (False, True):
        bench._cold()
        monkeypatch.setattr(nlp, "SINGLE_STAGE_REPAIR", single)
        result = planner.solve_skeleton(problem, "contact_twist left fingertips cap bottle",
                                        SolveOptions(verbose=True), require_goal=False,
                                        paths=False)
        log = capsys.readouterr().out.splitlines()
        c = result.solve.compiler
        assert c.k == 1 and (c.variable_keyframes() == 1).all()
        assert (c.row_keyframes() == 1).all()
        assert not result.solved
        runs[single] = (result.solve, {line.split(":")[0]: line for line in log})
    (off, off_log), (on, on_log) = runs[False], runs[True]

    def iterations(text: str) -> list[int]:
        return [int(n) for n in re.findall(r"(\d+) iterations", text)]

    whole_off, whole_on = (iterations(lg["whole program first"])[0] for lg in (off_log, on_log))
    stage_off, stage_on = (iterations(lg["warm start keyframe 1"]) for lg in (off_log, on_log))
    assert whole_off < whole_on == stage_off[0]  # the stage's cap, and its very iterates
    assert "the whole program's first try, exact failed" in on_log["warm start keyframe 1"]
    assert stage_on == stage_off  # the same exact try, the same elastic repair after it
    assert on_log["elastic attempt 0"].startswith("elastic attempt 0: the warm start's")
    assert "iterations" in off_log["elastic attempt 0"]
    assert iterations(on_log["elastic attempt 1"]) == iterations(off_log["elastic attempt 1"])
    assert sorted(v.label for v in on.violations) == sorted(v.label for v in off.violations)
    assert any("joint torques" in v.label for v in on.violations)
    assert on.iterations == off.iterations - whole_off - iterations(off_log["elastic attempt 0"])[0]
    bench._cold()
