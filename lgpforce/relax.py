"""The stability bound: a relaxation of a compiled skeleton that needs no robot geometry.

A forceful operation often fails for a reason no arm configuration can change: a beam resting
on the table by friction alone cannot take the nut's torque, a bottle on a slippery table
turns with its cap. Such a stability constraint depends only on variables like the extra push,
the lateral force or the corner-contact forces, never on a robot's joint angles. For every
keyframe this module takes the stability rows that involve no robot configuration, the
variables they depend on, and every other constraint row of the program that depends on
those variables alone (the *closure*). Dropping every other row relaxes the program, so if
the closure has no feasible point neither has the skeleton: it is rejected in milliseconds
instead of after a full elastic Ipopt solve.

A closure whose rows all hold at the skeleton's initial guess passes as it is. Any other is
solved as an elastic program (every row relaxed by a slack, the sum of the slacks minimised,
each slack starting at its row's excess so the start is feasible) from the initial guess and
from one perturbed start; only when both need slack, and a whole constraint group is violated
at the optimum, is the skeleton pruned. A closure's *core* (the closure without its geometry
rows, on the same variables) is solved first where it leaves rows out: it
relaxes the closure, so a core that needs slack proves the skeleton infeasible too, without
the footprint rows that make the elastic program nonconvex (the spanner's against the
weights: 60-140 iterations); a core that does not leaves the verdict to the whole closure.
The closures are built once per program and reused (other seeds, margin levels, sweeps).

A pruning closure also tells how many leading actions are infeasible whatever follows: those
up to the latest keyframe its violations lie in, when the closure's rows in those keyframes
need slack by themselves (the whole closure, or those rows solved alone). The search then
prunes every candidate that starts with them (:func:`bound_verdict`). Likewise, when it
violates the support that holds an operation's acted-on object still and that support's rows
alone need slack, the search prunes every candidate with the same support situation, whoever
exerts the operation (:func:`_infeasible_support`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lgpforce import jit, linsolve
from lgpforce.nlp import (
    NO_MULTIPLIER_GRADIENT,
    TOLERANCE,
    Compiler,
    Program,
    Violation,
    _AtLevel,
    _bound_excess,
    program_function,
)

#: Total slack above which a closure counts as infeasible (its rows are normalised: ratios
#: of limit surfaces, torques over limits, residuals over the load scale).
INFEASIBLE_SLACK = 1e-4
#: Each closure row's slack starts at the row's excess over its bounds at the start point plus
#: this, so the elastic program starts feasible (Ipopt would push a slack at 0 this far into
#: its bound anyway: its default ``bound_push``); it then only has to reduce the slacks
#: (docs/benchmarks.md: the 13 searches 20.4 -> 19.7 s, the nut problems x1.14, the same
#: verdicts).
SLACK_PAD = 1e-2
#: Variable blocks named like this are robot configurations: rows that depend on one are
#: left to the full program.
CONFIGURATION_PREFIX = "q_"


@dataclass
class Closure:
    """The configuration-free stability rows of one keyframe with their closure."""

    keyframe: int
    columns: np.ndarray  # indices into the program's x
    rows: np.ndarray  # indices into the program's g
    groups: list[int]  # indices of the compiler's groups whose rows all lie in ``rows``
    solver: Any
    #: the same closure without its geometry rows, on the same variables, solved first: None
    #: when it has none to leave out
    core: Closure | None = None


def closures(c: Compiler, program: Program) -> list[Closure]:
    """The closures of ``program`` (built on first use, then kept on the program)."""
    if program.closures is not None:
        return program.closures
    out: list[Closure] = []
    nlp = program.nlp
    x, g = nlp["x"], nlp["g"]
    if g.shape[0] == 0 or x.shape[0] == 0:
        program.closures = out
        return out
    rowptr, cols = ca.jacobian_sparsity(g, x).get_crs()
    support = [frozenset(cols[rowptr[r]:rowptr[r + 1]]) for r in range(g.shape[0])]
    sizes = [b.shape[0] for b in c._x]
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    configuration = frozenset(
        j for i, name in enumerate(c._xnames) if name.startswith(CONFIGURATION_PREFIX)
        for j in range(starts[i], starts[i + 1]))
    group_rows = c.group_rows()
    row_kind = c.row_kinds()
    for k in sorted({grp.keyframe for grp in c.groups if grp.kind == "stability"}):
        seeds = [r for gi, grp in enumerate(c.groups)
                 if grp.kind == "stability" and grp.keyframe == k
                 for r in group_rows[gi] if not support[r] & configuration]
        if not seeds:
            continue
        columns = frozenset().union(*(support[r] for r in seeds))
        # the seeds (constant ones too: a wrist torque fixed by the task) and every row that
        # depends on their variables alone
        rows = np.array(sorted(set(seeds) | {r for r in range(len(support))
                                             if support[r] and support[r] <= columns}))
        cols = np.array(sorted(columns), dtype=int)
        # (the seeds are stability rows: the core keeps them)
        core_rows = np.array([r for r in rows if row_kind[r] != "geometry"], dtype=int)
        core = (_closure(k, cols, core_rows, group_rows, nlp, program.bounds)
                if len(core_rows) < len(rows) else None)
        out.append(_closure(k, cols, rows, group_rows, nlp, program.bounds, core))
    program.closures = out
    return out


def _closure(k: int, columns: np.ndarray, rows: np.ndarray, group_rows: list,
             nlp: dict, bounds: dict, core: Closure | None = None) -> Closure:
    """The closure of keyframe ``k`` over ``columns`` and ``rows``, with the groups whose
    rows all lie in ``rows``."""
    inside = set(rows.tolist())
    # a group only partly inside (some of its rows on other variables) is not judged: its
    # value at the closure's point would read rows the closure did not solve
    groups = [gi for gi, rr in enumerate(group_rows) if len(rr) and all(r in inside for r in rr)]
    return Closure(k, columns, rows, groups,
                   _elastic_solver(nlp, nlp["x"], nlp["g"], columns, rows, bounds), core)


def _elastic_solver(nlp: dict, x: Any, g: Any, columns: np.ndarray, rows: np.ndarray,
                    bounds: dict) -> Any:
    """Ipopt over ``x[columns]`` and one slack per row: minimise the total slack. A row with
    a finite upper bound becomes ``g - s <= ub``, one with a finite lower bound ``g + s >= lb``
    (both, in that order, for a two-sided or equality row). ``solver.excess(y)`` is each
    row's excess over its bounds at ``y``, the least feasible slack."""
    y = x[columns.tolist()] if len(columns) else ca.SX(0, 1)
    sub = g[rows.tolist()]
    s = ca.SX.sym("s", len(rows))
    lbg, ubg = bounds["lbg"][rows], bounds["ubg"][rows]
    upper, lower = np.flatnonzero(np.isfinite(ubg)), np.flatnonzero(np.isfinite(lbg))
    # each row's upper part before its lower part
    order = np.lexsort((np.r_[np.zeros(len(upper)), np.ones(len(lower))],
                        np.r_[upper, lower])).tolist()
    parts = ca.vertcat(sub[upper.tolist()] - s[upper.tolist()],
                       sub[lower.tolist()] + s[lower.tolist()])[order]
    lo = np.r_[np.full(len(upper), -np.inf), lbg[lower]][order]
    hi = np.r_[ubg[upper], np.full(len(lower), np.inf)][order]
    problem = {"x": ca.vertcat(y, s), "f": ca.sum1(s), "g": parts}
    if "p" in nlp:
        problem["p"] = nlp["p"]
    # how far each row is outside its bounds (0 inside): the least slack it needs
    excess = ca.Function("closure_excess", [y, nlp["p"]] if "p" in nlp else [y],
                         [ca.fmax(_bound_excess(sub, lbg, ubg), 0)])
    return _ElasticSolver(problem, lo, hi, excess)


class _ElasticSolver:
    """An elastic closure's Ipopt solver, built on its first call (a closure its guess
    satisfies is never solved: a third of them), with the rows' bounds ``lo``/``hi`` and their
    ``excess`` function."""

    def __init__(self, problem: dict, lo: np.ndarray, hi: np.ndarray, excess: Any):
        self.problem, self.lo, self.hi, self.excess = problem, lo, hi, excess
        self._solver: Any = None

    def __call__(self, **kw: Any) -> dict:
        if self._solver is None:
            options = {"ipopt": {"print_level": 0, "sb": "yes", "max_iter": 200, "tol": 1e-9,
                                 "mu_strategy": "adaptive"} | linsolve.ipopt_options(),
                       "print_time": False, "error_on_fail": False} | NO_MULTIPLIER_GRADIENT
            # from its compiled library where one is cached (the same functions bit for bit)
            self._solver = jit.program(program_function(self.problem), options, "nlpsol",
                                       "stability_bound")
            if self._solver is None:
                self._solver = ca.nlpsol("stability_bound", "ipopt", self.problem, options)
        return self._solver(**kw)

    def stats(self) -> dict:
        return self._solver.stats() if self._solver is not None else {}


def stability_bound(c: Compiler, program: Program, level: float | None = None,
                    seed: int = 0) -> tuple[list[Violation], np.ndarray | None]:
    """The violations that prove the skeleton infeasible without its robot geometry, and the
    point (the initial guess with the closure's optimum) they were found at; ``[]`` if every
    closure is feasible. The verdict is kept on the program per level, and per seed only
    when a seeded restart decided it (else it holds for every seed)."""
    violations, x, _prefix, _support, _action = bound_verdict(c, program, level, seed)
    return violations, x


def bound_verdict(c: Compiler, program: Program, level: float | None = None, seed: int = 0
                  ) -> tuple[list[Violation], np.ndarray | None, int | None, int | None,
                             int | None]:
    """:func:`stability_bound`'s violations and point; how many leading actions of the
    skeleton (all of them, or fewer; None if none are proven) are infeasible on their own:
    the rows of the violating closure that those actions' keyframes hold need slack by
    themselves, so every skeleton starting with these actions is infeasible; and the keyframe
    whose support conditions (``Compiler.support_groups``) are infeasible by themselves
    (:func:`_infeasible_support`; None if not proven); and the keyframe whose action's own
    stability conditions are (:func:`_infeasible_action`; None if not proven)."""
    for key in ((level, None), (level, seed)):
        if key in program.bound_verdicts:
            break
    else:
        violations, x, prefix, support, action, seeded = _stability_bound(c, program, level,
                                                                          seed)
        key = (level, seed if seeded else None)
        program.bound_verdicts[key] = (violations, x, prefix, support, action)
    violations, x, prefix, support, action = program.bound_verdicts[key]
    return list(violations), None if x is None else x.copy(), prefix, support, action


def _stability_bound(c: Compiler, program: Program, level: float | None, seed: int
                     ) -> tuple[list[Violation], np.ndarray | None, int | None, int | None,
                                int | None, bool]:
    """The verdict, its point, its infeasible prefix, support and action
    (:func:`bound_verdict`), and whether a restart drawn from ``seed`` ran."""
    bounds = program.bounds
    x0 = np.clip(bounds["x0"], bounds["lbx"], bounds["ubx"])
    rng = np.random.default_rng(seed)
    report = _AtLevel(program.report, level)
    seeded = False
    for whole in closures(c, program):
        # the closure without its geometry rows first: infeasible, it proves the whole one
        # infeasible (it has fewer rows on the same variables) at a fraction of the cost
        x, out = None, []
        for cl in ([whole.core] if whole.core is not None else []) + [whole]:
            x, restarted = _needs_slack(cl.solver, cl.columns, x0, bounds, level, rng)
            seeded |= restarted
            if x is None:
                continue
            values = np.array(report(x)).reshape(-1)
            out = _violated(c, cl.groups, values)
            if out:
                break
        if out:
            out.sort(key=lambda vi: -(vi.value - vi.limit))
            prefix = _infeasible_prefix(c, program, cl, max(v.keyframe for v in out), x0,
                                        level, rng)
            support = _infeasible_support(c, program, cl, values, x0, level, rng)
            action = (None if support is not None
                      else _infeasible_action(c, program, cl, values, x0, level, rng))
            # the other side of the conflict: stability groups of the closure at their limits
            for gi in cl.groups:
                grp, v = c.groups[gi], float(values[gi])
                if (grp.kind == "stability" and grp.limit > 0
                        and grp.limit * 0.98 <= v <= grp.limit * (1 + 1e-5)):
                    out.append(Violation(grp.label, grp.keyframe, grp.action, v, grp.limit,
                                         "binding"))
            return out, x, prefix, support, action, seeded
    return [], None, None, None, None, seeded


def _violated(c: Compiler, groups: list[int], values: np.ndarray) -> list[Violation]:
    """The groups among ``groups`` (indices into ``c.groups``) that ``values`` (the report
    at a closure's optimum) violate beyond their tolerance, as bound violations."""
    return [Violation(f"{c.groups[gi].label} (stability bound: whatever the arms do)",
                      c.groups[gi].keyframe, c.groups[gi].action, float(values[gi]),
                      c.groups[gi].limit, c.groups[gi].kind)
            for gi in _violated_groups(c, groups, values)]


def _violated_groups(c: Compiler, groups: list[int] | tuple[int, ...], values: np.ndarray
                     ) -> list[int]:
    """The groups among ``groups`` that ``values`` violate beyond their tolerance."""
    out = []
    for gi in groups:
        grp = c.groups[gi]
        tol = TOLERANCE[grp.kind] * max(1.0, abs(grp.limit))
        v = float(values[gi])
        if not np.isfinite(v) or v > grp.limit + tol:
            out.append(gi)
    return out


def _needs_slack(solver: Any, columns: np.ndarray, x0: np.ndarray, bounds: dict,
                 level: float | None, rng: np.random.Generator, converged: bool = False
                 ) -> tuple[np.ndarray | None, bool]:
    """The elastic closure ``solver`` (over ``x[columns]``) from the guess ``x0`` and, if
    that needs slack, from one perturbed start: the point of the second optimum (``x0``
    with the closure's variables set) when both need slack, else None; and whether the
    perturbed start was drawn from ``rng``. With ``converged`` a solve that Ipopt does not
    report as converged proves nothing either."""
    lo, hi = bounds["lbx"][columns], bounds["ubx"][columns]
    for attempt in range(2):
        y0 = x0[columns]
        if attempt:
            span = np.where(np.isfinite(hi - lo), hi - lo, 2.0)
            y0 = np.clip(y0 + rng.normal(0.0, 0.25, y0.shape) * np.minimum(span, 2.0), lo, hi)
        excess = np.array(_AtLevel(solver.excess, level)(y0)).reshape(-1)  # one per row
        n = len(excess)
        if not attempt and np.all(excess == 0.0):
            # the guess satisfies every row of the closure (or a row is NaN there, which
            # fmax reads as 0): it proves nothing, and passing a closure never prunes
            return None, False
        sol = _AtLevel(solver, level)(
            x0=np.concatenate([y0, excess + SLACK_PAD]),
            lbx=np.concatenate([lo, np.zeros(n)]), ubx=np.concatenate([hi, np.full(n, np.inf)]),
            lbg=solver.lo, ubg=solver.hi)
        z = np.array(sol["x"]).reshape(-1)
        if (float(np.sum(z[len(columns):])) <= INFEASIBLE_SLACK
                or (converged and not solver.stats().get("success", False))):
            return None, bool(attempt)
    x = x0.copy()
    x[columns] = np.clip(z[: len(columns)], lo, hi)
    return x, True


def _infeasible_prefix(c: Compiler, program: Program, cl: Closure, last: int,
                       x0: np.ndarray, level: float | None, rng: np.random.Generator
                       ) -> int | None:
    """``last`` (the latest keyframe the violations of ``cl`` lie in) when the rows of ``cl``
    in keyframes ``1..last`` are infeasible without the later ones: the whole closure when it
    lies in those keyframes, else those rows solved alone as the closure was (from the guess
    and a perturbed start, both converged, a whole group violated at the optimum). Those
    rows, their variables and bounds are compiled from the first ``last`` actions alone, the
    same in every skeleton starting with them; else None."""
    if not 1 <= last <= c.k:
        return None
    rows = cl.rows[c.row_keyframes()[cl.rows] <= last]
    if len(rows) == len(cl.rows):
        return last  # the closure itself lies in those keyframes
    groups = [gi for gi in cl.groups if c.groups[gi].keyframe <= last]
    if not len(rows) or not groups:
        return None
    return last if _infeasible_alone(c, program, rows, groups, x0, level, rng) else None


def _infeasible_alone(c: Compiler, program: Program, rows: np.ndarray, groups: Any,
                      x0: np.ndarray, level: float | None, rng: np.random.Generator) -> bool:
    """Whether ``rows`` of the program, solved alone as a closure is (from the guess and a
    perturbed start, both converged), need slack with one of ``groups`` violated at the
    optimum."""
    nlp = program.nlp
    _rowptr, cols = ca.jacobian_sparsity(nlp["g"][rows.tolist()], nlp["x"]).get_crs()
    columns = np.array(sorted(set(cols)), dtype=int)
    solver = _elastic_solver(nlp, nlp["x"], nlp["g"], columns, rows, program.bounds)
    x, _restarted = _needs_slack(solver, columns, x0, program.bounds, level, rng,
                                 converged=True)
    if x is None:
        return False
    values = np.array(_AtLevel(program.report, level)(x)).reshape(-1)
    return bool(_violated_groups(c, groups, values))


def _infeasible_support(c: Compiler, program: Program, cl: Closure, values: np.ndarray,
                        x0: np.ndarray, level: float | None, rng: np.random.Generator
                        ) -> int | None:
    """The keyframe ``k`` of a support condition (``Compiler.support_groups``: the acted-on
    object's limit surface or patch on its support, or its vise grasp) that ``values`` (the
    report at the optimum of ``cl``) violates, when the rows of ``k``'s support conditions
    alone are infeasible: solved as the closure was (from the guess and a perturbed start,
    both converged, a support group violated at the optimum). They depend on the operation's
    wrench and the forces its action may add, the object's support, what rests on it or
    presses it, not on which robot or tool exerts it or how it was grasped; else None."""
    violated = set(_violated_groups(c, cl.groups, values))
    k = next((k for k, groups in c.support_groups.items() if violated & set(groups)), None)
    if k is None:
        return None
    support = c.support_groups[k]
    group_rows = c.group_rows()
    rows = np.concatenate([np.array(group_rows[gi]) for gi in support])
    return k if _infeasible_alone(c, program, rows, support, x0, level, rng) else None


def _infeasible_action(c: Compiler, program: Program, cl: Closure, values: np.ndarray,
                       x0: np.ndarray, level: float | None, rng: np.random.Generator
                       ) -> int | None:
    """The keyframe ``k`` of the first of its acting robot's own conditions
    (``Compiler.actor_groups``: its grasp, joint torques and wrist) that ``values`` (the
    report at the optimum of ``cl``) violates, when the rows of ``k``'s violated such
    conditions are constant (the task torque against the wrist's limit), or lie
    on keyframe ``k``'s variables alone and are infeasible by themselves (solved as the
    closure was: from the guess and a perturbed start, both converged, one of them violated
    at the optimum). They depend on the action, where the objects it acts on are and what its
    robot holds, not on the actions before it or on what rests on, clamps or presses the
    acted-on object's support; else None."""
    actor = {gi for groups in c.actor_groups.values() for gi in groups}
    own = [gi for gi in _violated_groups(c, cl.groups, values) if gi in actor]
    if not own:
        return None
    k = c.groups[own[0]].keyframe
    if not 1 <= k <= c.k:
        return None
    groups = [gi for gi in own if c.groups[gi].keyframe == k]
    group_rows = c.group_rows()
    rows = np.concatenate([np.array(group_rows[gi]) for gi in groups])
    nlp = program.nlp
    _rowptr, cols = ca.jacobian_sparsity(nlp["g"][rows.tolist()], nlp["x"]).get_crs()
    if not cols:  # constant rows (the task torque against the wrist's limit), violated
        return k
    if np.any(c.variable_keyframes()[sorted(set(cols))] != k):
        return None
    return k if _infeasible_alone(c, program, rows, groups, x0, level, rng) else None
