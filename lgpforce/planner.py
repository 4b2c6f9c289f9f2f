"""Solve one hand-written skeleton against a problem: compile, optimise, certify, verify.

This is the Python entry point for users who write skeletons by hand::

    from lgpforce import load_problem, solve_skeleton
    problem = load_problem("problems/bottle_fixturing_two_arms.yaml")
    result = solve_skeleton(problem, "pick left bottle; grasp_twist right cap bottle; "
                                     "remove_cap right cap bottle")
    result.solved, result.plan["forceful_operations"][0]["decision"]["fixturing"]
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from lgpforce import compile_cache, path_worker
from lgpforce import operators as ops
from lgpforce.arguments import is_number
from lgpforce.nlp import (
    CompileError,
    Compiler,
    Held,
    Prefixes,
    Program,
    SolveOptions,
    SolveResult,
    build_program,
    program_key,
    solve_compiled,
    start_from,
)
from lgpforce.nlp import compile_skeleton as _compile
from lgpforce.plan import certificate
from lgpforce.problem import Problem
from lgpforce.relax import bound_verdict
from lgpforce.robust import PlanEstimate, attach, certify, format_cost
from lgpforce.scene import Scene
from lgpforce.skeleton import Skeleton, SkeletonError, check_skeleton, load_skeleton
from lgpforce.verify import VerifyReport, verify


@dataclass
class PlanResult:
    """What a skeleton solve produced: the certificate, and why it failed if it did.

    The certificate of a failed NLP solve is written on first access of :attr:`plan` (a
    search reads only the reasons of most of its candidates); pass a function returning the
    certificate to defer it."""

    solved: bool
    _plan: dict[str, Any] | Callable[[], dict[str, Any]]
    reasons: list[str] = field(default_factory=list)
    solve: SolveResult | None = None
    verification: VerifyReport | None = None
    seconds: float = 0.0
    estimate: PlanEstimate | None = None
    #: wall seconds of this solve per phase (``compile``, ``build``, ``bound``, ``solve``,
    #: ``certificate``, ``verify``, ``monte_carlo``, ``paths``): the certificate's
    #: ``timing.phases``, readable without writing a deferred certificate
    phases: dict[str, float] = field(default_factory=dict)

    @property
    def plan(self) -> dict[str, Any]:
        """The plan certificate (docs/plan-format.md)."""
        if callable(self._plan):
            self._plan = self._plan()
        return self._plan

    @plan.setter
    def plan(self, value: dict[str, Any]) -> None:
        self._plan = value

    @property
    def written(self) -> dict[str, Any] | None:
        """The certificate if it is written already (a failed solve's is written when first
        read), else None."""
        return None if callable(self._plan) else self._plan

    def summary(self) -> str:
        """A few lines for the terminal."""
        head = self.plan.get("skeleton_text", "")
        if self.solved:
            lines = [f"solved in {self.seconds:.2f} s: {head}"]
            if self.estimate is not None:
                lo, hi = self.estimate.cost_interval
                lines.append(f"  certified cost {format_cost(self.estimate.cost)} "
                             f"(95% {format_cost(lo)}-{format_cost(hi)}), P[success] "
                             f"{self.estimate.probability:.3f} over "
                             f"{self.estimate.samples} samples per operator")
            for op in self.plan["forceful_operations"]:
                worst = max(op["chain"], key=lambda j: j["value"] / j["limit"])
                lines.append(f"  {op['operation']} at keyframe {op['keyframe']}: fixturing "
                             f"{op['decision'].get('fixturing', '-')}; tightest joint "
                             f"{worst['name']} ({worst['value']:.2f} of {worst['limit']:g})")
        else:
            lines = [f"infeasible ({self.seconds:.2f} s): {head}",
                     *[f"  {r}" for r in self.reasons]]
        if self.phases:
            lines.append(f"  {time_by_phase(self.phases)}")
        return "\n".join(lines)


#: The phases of a solve's timing (``PlanResult.phases``) and of a search's
#: (``SearchResult.phases``) in pipeline order; ``search`` is a search's rest (enumeration,
#: caches).
PHASES = ("compile", "build", "bound", "solve", "certificate", "verify", "monte_carlo", "paths",
          "search")


def time_by_phase(phases: dict[str, float]) -> str:
    """One line for the terminal: where the time went, the phases in pipeline order with
    their shares (empty without phases)."""
    if not phases:
        return ""
    total = sum(phases.values()) or 1.0
    order = sorted(phases.items(),
                   key=lambda kv: PHASES.index(kv[0]) if kv[0] in PHASES else len(PHASES))
    return "time by phase: " + ", ".join(
        f"{name.replace('_', ' ')} {secs:.2f} s ({100 * secs / total:.0f}%)"
        for name, secs in order if secs >= 0.005)


_SCENES: dict[str, Scene] = {}


def scene_of(problem: Problem) -> Scene:
    """The scene of a problem (cached by the problem's content)."""
    key = problem.model_dump_json()
    if key not in _SCENES:
        if len(_SCENES) > 32:
            _SCENES.clear()
        _SCENES[key] = Scene.from_problem(problem)
    return _SCENES[key]


def as_skeleton(skeleton: Skeleton | str) -> Skeleton:
    """A skeleton from a :class:`Skeleton`, its text, or a ``skeletons/*.txt`` path."""
    return skeleton if isinstance(skeleton, Skeleton) else load_skeleton(skeleton)


def check(problem: Problem, skeleton: Skeleton | str) -> Skeleton:
    """Parse and check a skeleton against the problem's operators and scene."""
    sk = as_skeleton(skeleton)
    if not sk.actions:
        raise SkeletonError("empty skeleton: expected actions like 'pick left bottle'")
    known = ops.operators(problem.domain)

    def signature(name: str):
        op = known.get(name)
        return op.signature if op else None

    check_skeleton(sk, problem, signature, list(known))
    return sk


def compile_skeleton(problem: Problem, skeleton: Skeleton | str) -> Compiler:
    """Check and compile a skeleton (raises SkeletonError / CompileError)."""
    sk = check(problem, skeleton)
    return _compile(scene_of(problem), sk, lambda n: ops.operator(problem.domain, n).builder)


_PROGRAMS: OrderedDict[tuple, tuple[Compiler, Program]] = OrderedDict()
#: The lean compiles the bounds judge (:attr:`lgpforce.nlp.Compiler.lean`), kept apart: a
#: search's many rejected candidates do not push out the programs it solves.
_LEAN_PROGRAMS: OrderedDict[tuple, tuple[Compiler, Program]] = OrderedDict()
#: Compiled skeletons kept for reuse, per cache (least recently used dropped first).
PROGRAM_CACHE = 16
#: Compiler states after each action compiled so far: a candidate sharing a prefix with an
#: earlier one builds only its remaining actions.
_PREFIXES = Prefixes()


@contextmanager
def _phase(phases: dict[str, float], name: str):
    """Add the wall time of the block to ``phases[name]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        phases[name] = phases.get(name, 0.0) + time.perf_counter() - t0


def _compiled(problem: Problem, sk: Skeleton, margin: float, options: SolveOptions,
              phases: dict[str, float] | None = None, lean: bool = False
              ) -> tuple[Compiler, Program]:
    """The compiled skeleton and its built solvers, from the cache when this problem,
    skeleton, mode (nominal or robust: the margin level is a parameter) and build options
    were seen before (raises CompileError). ``lean``: the compile the bounds judge."""
    robust = margin > 0
    cache = _LEAN_PROGRAMS if lean else _PROGRAMS
    key = (problem.model_dump_json(), str(sk), robust, program_key(options))
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    phases = {} if phases is None else phases

    def builder(name: str) -> Any:
        return ops.operator(problem.domain, name).builder

    # lgpforce's own operators only: a stored compile is named by lgpforce's source
    builders = [builder(a.name) for a in sk.actions]
    stored_key = ((key[1], robust, lean, compile_cache.builder_names(builders))
                  if compile_cache.own_builders(builders) else None)
    with _phase(phases, "compile"):
        stored = None if stored_key is None else compile_cache.take(key[0], stored_key)
        c = stored[0] if stored is not None else _compile(
            scene_of(problem), sk, builder, robust, _PREFIXES, lean=lean)
    with _phase(phases, "build"):
        entry = (c, build_program(c, options, None if lean else _built_prefix(c, key),
                                  x0=None if stored is None else stored[1]))
    if stored_key is not None:
        compile_cache.record(key[0], stored_key, c, entry[1].bounds["x0"], builders)
    cache[key] = entry
    while len(cache) > PROGRAM_CACHE:
        cache.popitem(last=False)
    return entry


def compile_session(problem: Problem) -> Any:
    """A context in which this problem's compiles are read from, and stored to, the on-disk
    cache (:mod:`lgpforce.compile_cache`; a search runs in one). Only where this process
    has compiled nothing of the problem yet: stored compiles then take the place of the
    whole compiled state, never of a part of it."""
    key, scene = problem.model_dump_json(), scene_of(problem)
    fresh = not (_PREFIXES.of(scene) or any(k[0] == key for cache in (_PROGRAMS, _LEAN_PROGRAMS)
                                            for k in cache))
    return compile_cache.session(key, scene, _PREFIXES) if fresh else nullcontext()


def _built_prefix(c: Compiler, key: tuple) -> tuple[Compiler, Program] | None:
    """The longest kept whole program of a proper prefix of ``c``'s skeleton that ``c`` was
    compiled from (:meth:`Compiler.extends`) and whose exact Hessian is built: ``c``'s
    Hessian and constraint Jacobian add to its (the search's pose bound solves a candidate's
    prefix first)."""
    best = None
    for (problem_key, _text, robust, built_with), (pc, program) in _PROGRAMS.items():
        if ((problem_key, robust, built_with) == (key[0], key[2], key[3])
                and len(pc.skeleton) < len(c.skeleton) and program.lazy.hessian.built
                and (best is None or len(pc.skeleton) > len(best[0].skeleton))
                and c.extends(pc)):
            best = (pc, program)
    return best


def clear_programs() -> None:
    """Forget every compiled skeleton and prefix (the next solve compiles from scratch)."""
    _PROGRAMS.clear()
    _LEAN_PROGRAMS.clear()
    _PREFIXES.clear()


#: The forceful operators: the search solves a skeleton's prefix up to the first of them on
#: its own (its pose bound), and the whole skeleton starts from that prefix's optimum.
FORCEFUL = frozenset({"grasp_twist", "contact_twist", "tool_twist", "hand_twist", "slice_cut"})


def prefix_length(sk: Skeleton) -> int | None:
    """The length of ``sk``'s prefix up to its first forceful action, if a proper prefix."""
    first = next((i for i, a in enumerate(sk.actions) if a.name in FORCEFUL), None)
    return first + 1 if first is not None and first + 1 < len(sk) else None


def _solve_program(problem: Problem, sk: Skeleton, c: Compiler, program: Program,
                   options: SolveOptions, margin: float) -> SolveResult:
    """The NLP solve of a compiled skeleton that passed its stability bound, from its start
    (:func:`_start`); the optimum is kept on the program for skeletons starting from it. A
    solve that drew nothing from its seed is kept too, and another seed starting from the
    same point takes it instead of solving again (the same result, ``reused`` set)."""
    x_start, solved_keyframes = _start(problem, sk, options, margin, c)
    t0 = time.perf_counter()
    key = (margin, options.seeds, solved_keyframes,
           None if x_start is None else np.asarray(x_start, float).tobytes())
    kept = program.unseeded.get(key)
    if kept is not None:
        result = _copy(kept, reused=True, seconds=time.perf_counter() - t0)
        if options.verbose:
            print(f"the result of an identical solve that drew nothing from its seed, "
                  f"{kept.iterations} iterations")
    else:
        result = solve_compiled(c, options, program, margin, x_start=x_start,
                                solved_keyframes=solved_keyframes)
        if not result.seeded:
            program.unseeded[key] = _copy(result)
    program.solutions.setdefault((margin, options.seed, options.seeds),
                                 result.x if result.success else None)
    return result


def _copy(result: SolveResult, **changes: Any) -> SolveResult:
    """A copy of ``result`` whose point and violations a caller may change."""
    return replace(result, x=None if result.x is None else result.x.copy(),
                   violations=list(result.violations), **changes)


def _solution(problem: Problem, sk: Skeleton, options: SolveOptions, margin: float
              ) -> tuple[Compiler, Any] | None:
    """The compiled ``sk`` and its optimum at this margin level and seed (solved on first
    use, then kept on its program: the same point whoever asks first); None if it has no
    feasible point."""
    c, program = _compiled(problem, sk, margin, options)
    key = (margin, options.seed, options.seeds)
    if key not in program.solutions:
        if bounded(c, program, options, margin) is not None:
            program.solutions[key] = None
        else:
            _solve_program(problem, sk, c, program, options, margin)
    x = program.solutions[key]
    return None if x is None else (c, x)


def _start(problem: Problem, sk: Skeleton, options: SolveOptions, margin: float, c: Compiler
           ) -> tuple[Any, int | None]:
    """Where the solve of ``sk`` starts (``x_start``, ``solved_keyframes`` of
    :func:`solve_compiled`): a tightened level from the nominal optimum of the same skeleton
    and seed (with the default restarts, as the margin ladder solves it first); a nominal
    program with a forceful action before its end from the optimum of the prefix up to that
    action (which the search has just solved for its pose bound); else cold."""
    if margin > 0:
        found = _solution(problem, sk, replace(options, seeds=SolveOptions().seeds), 0.0)
        return (None, None) if found is None else (start_from(*found, c), None)
    prefix = prefix_length(sk)
    if prefix is not None:
        found = _solution(problem, Skeleton(sk.actions[:prefix]), options, 0.0)
        return (None, None) if found is None else (start_from(*found, c), prefix)
    return None, None


#: The statuses of a solve the reach or stability bound ended (:func:`bounded`).
BOUND_STATUSES = ("infeasible (reach bound)", "infeasible (stability bound)")


def bounded(c: Compiler, program: Program, options: SolveOptions, margin: float
            ) -> SolveResult | None:
    """The bounds before the NLP: an infeasible result when a grasp lies out of its robot's
    reach whatever the joints do (``Compiler.unreachable``, known from compiling), or else when
    a stability condition fails whatever the arms do (:func:`lgpforce.relax.stability_bound`,
    a few small solves); None when neither proves the skeleton infeasible."""
    start = time.perf_counter()
    if c.unreachable:
        bounds = program.bounds
        violations, x = list(c.unreachable), np.clip(bounds["x0"], bounds["lbx"], bounds["ubx"])
        status = BOUND_STATUSES[0]
        # a grasp out of reach after the actions before it, whatever comes next
        prefix, support, action = min(v.keyframe for v in violations), None, None
    else:
        violations, x, prefix, support, action = bound_verdict(c, program,
                                                               margin if c.robust else None,
                                                               options.seed)
        status = BOUND_STATUSES[1]
    if not violations:
        return None
    nlp = program.nlp
    return SolveResult(success=False, compiler=c, x=x, violations=violations,
                       seconds=time.perf_counter() - start, iterations=0, attempts=0,
                       n_variables=int(nlp["x"].shape[0]), n_constraints=int(nlp["g"].shape[0]),
                       status=status, infeasible_prefix=prefix, infeasible_support=support,
                       infeasible_action=action)


def _whole(problem: Problem, sk: Skeleton, options: SolveOptions, margin: float,
           result: SolveResult) -> SolveResult:
    """``result``, or for a skeleton the bounds pruned on its lean compile, the same bounds'
    result on the whole program: a certificate shows every configuration's guess and the
    whole program's groups (should the whole program's bounds not prune, which the lean
    compile's rows being a subset of its rows rules out but for a start of a different
    guess, the lean violations at the whole program's initial point)."""
    if not result.compiler.lean:
        return result
    c, program = _compiled(problem, sk, margin, options)
    whole = bounded(c, program, options, margin)
    if whole is not None:
        return whole
    bounds = program.bounds
    return replace(result, compiler=c, x=np.clip(bounds["x0"], bounds["lbx"], bounds["ubx"]))


def goal_reached(c: Compiler) -> list[str]:
    """The goal facts of the problem that the compiled skeleton does not achieve."""
    missing = []
    for fact in c.problem.task.goal:
        words = fact.split()
        pred, args = words[0], words[1:]
        if pred == "Uncapped":
            ok = isinstance(c.state[args[0]], Held)
        else:  # Twisted / Sliced
            ok = args[0] in c.twisted
        if not ok:
            missing.append(fact)
    return missing


def solve_skeleton(problem: Problem, skeleton: Skeleton | str,
                   options: SolveOptions | None = None, require_goal: bool = True,
                   check_collisions: bool = True, margin: float = 0.0,
                   paths: bool | None = None, bound_first: bool = False) -> PlanResult:
    """Solve exactly this skeleton; the plan is 'solved' only if it also passes verify, and
    a solved plan carries its Monte Carlo cost (:func:`lgpforce.robust.certify`, seeded with
    ``options.seed``). ``margin`` in [0, 1] tightens every stability constraint to that
    chance-constraint level (robust mode, docs/robustness.md). With ``paths`` (default: when
    the goal is required, i.e. not for the search's prefixes) the plan must also pass the
    path bound (:func:`add_paths`). The NLP starts from the optimum of the skeleton's prefix
    up to its first forceful action (when that is not the last action), a tightened level
    from the nominal optimum (:func:`_start`). With ``bound_first`` the reach and stability
    bounds judge the skeleton's lean compile (:attr:`lgpforce.nlp.Compiler.lean`, the same
    verdict) and the whole program is compiled only if they pass: faster when they prune,
    a partial compile more when they do not (the search sets it once a bound has pruned one
    of its candidates).

    Raises :class:`SkeletonError` for a skeleton that does not fit the problem (unknown
    action, wrong arguments); a skeleton whose symbolic preconditions break or whose NLP is
    infeasible gives an unsolved result with the reasons.
    """
    start = time.perf_counter()
    if not isinstance(problem, Problem):
        raise TypeError(f"solve_skeleton: expected a Problem (lgpforce.load_problem), got "
                        f"{type(problem).__name__}")
    if options is not None and not isinstance(options, SolveOptions):
        raise TypeError(f"solve_skeleton: options: expected SolveOptions, got "
                        f"{type(options).__name__}")
    if not (is_number(margin) and 0.0 <= margin <= 1.0):
        raise ValueError(f"solve_skeleton: margin: expected a chance-constraint level in [0, 1] "
                         f"(0: nominal), got {margin!r}")
    sk = check(problem, skeleton)
    options = options or SolveOptions()
    paths = require_goal if paths is None else paths
    if paths:
        path_worker.prepare(problem)  # warm while the keyframes are solved (docs/path.md)
    phases: dict[str, float] = {}
    try:
        # with bound_first the bounds judge the lean compile, and the whole program is
        # compiled only if they pass
        c, program = _compiled(problem, sk, margin, options, phases, lean=bound_first)
    except CompileError as exc:
        plan = {"format": 1, "status": "infeasible", "skeleton_text": str(sk),
                "problem": {"name": problem.name, "file": problem.source},
                "violations": [str(exc)]}
        return PlanResult(False, plan, [str(exc)], seconds=time.perf_counter() - start,
                          phases=phases)
    missing = goal_reached(c) if require_goal else []
    if missing:
        reason = f"the skeleton does not reach the goal: {', '.join(missing)}"
        plan = {"format": 1, "status": "infeasible", "skeleton_text": str(sk),
                "problem": {"name": problem.name, "file": problem.source},
                "violations": [reason]}
        return PlanResult(False, plan, [reason], seconds=time.perf_counter() - start,
                          phases=phases)
    with _phase(phases, "bound"):
        pruned = bounded(c, program, options, margin)
    if pruned is not None:
        result = pruned
    else:
        if c.lean:
            c, program = _compiled(problem, sk, margin, options, phases)
        with _phase(phases, "build"):
            _ = program.solver  # built on first use
        with _phase(phases, "solve"):
            result = _solve_program(problem, sk, c, program, options, margin)
    def certified(seconds: float | None = None) -> dict[str, Any]:
        with _phase(phases, "certificate"):
            plan = certificate(_whole(problem, sk, options, margin, result))
        plan["timing"]["phases"] = phases
        if seconds is not None:  # the whole call's, not the bound's or the NLP's alone
            plan["timing"]["total_seconds"] = seconds
        return plan

    if not result.success:
        elapsed = time.perf_counter() - start
        return PlanResult(False, lambda: certified(elapsed),
                          [str(v) for v in result.violations[:8]], result, seconds=elapsed,
                          phases=phases)
    plan = certified()
    if paths:
        from lgpforce.path import cancel_early, start_early

        with _phase(phases, "paths"):
            # the path worker plans the first transits while this process verifies and
            # certifies the plan (the same trajectories; docs/path.md, *Two processes*)
            start_early(plan, problem)
    try:
        with _phase(phases, "verify"):
            report = verify(plan, problem, collisions=check_collisions)
        if not report.ok:
            plan["status"] = "infeasible"
            plan["violations"] = [f"verification: {f}" for f in report.failures]
            return PlanResult(False, plan, plan["violations"][:8], result, report,
                              seconds=time.perf_counter() - start, phases=phases)
        plan["verification"] = {"checks": report.checks, "passed": True}
        with _phase(phases, "monte_carlo"):
            estimate = certify(plan, problem, seed=options.seed)
        attach(plan, estimate, margin)
        plan["timing"]["total_seconds"] = time.perf_counter() - start
        out = PlanResult(True, plan, [], result, report, seconds=time.perf_counter() - start,
                         estimate=estimate, phases=phases)
        return add_paths(out, problem) if paths else out
    finally:
        if paths:
            cancel_early()  # lent and not taken up: the plan failed on the way


def add_paths(result: PlanResult, problem: Problem) -> PlanResult:
    """The path bound: collision-free joint trajectories between the keyframes of a solved
    plan and along its forceful motions (:func:`lgpforce.path.plan_paths`), checked with coal
    on a dense interpolation; the plan stays solved only if they exist."""
    from lgpforce.path import plan_paths

    if not result.solved:
        return result
    plan = result.plan
    t0 = time.perf_counter()
    paths = plan_paths(plan, problem)
    plan["trajectory"] = paths.trajectory
    # (plus what lending the first transits early took, :func:`lgpforce.path.start_early`)
    result.phases["paths"] = result.phases.get("paths", 0.0) + time.perf_counter() - t0
    plan["timing"].setdefault("phases", {})["paths"] = result.phases["paths"]
    plan["timing"]["total_seconds"] = plan["timing"].get("total_seconds", 0.0) + paths.seconds
    result.seconds += time.perf_counter() - t0
    if not paths.ok:
        result.solved = False
        plan["status"] = "infeasible"
        plan["violations"] = [f"path: {r}" for r in paths.reasons]
        result.reasons = plan["violations"][:8]
    return result


__all__ = ["PHASES", "PlanResult", "SkeletonError", "add_paths", "check", "compile_skeleton",
           "solve_skeleton", "time_by_phase"]
