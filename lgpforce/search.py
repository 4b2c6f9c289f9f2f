"""The LGP search: enumerate skeletons symbolically, evaluate them cheapest bound first, stop
at the first plan that passes verification.

Bounds, in order, for each candidate skeleton:

1. **cache**: a forceful action whose *sub-problem key* — the action with its arguments, how
   the acted-on object is held still (resting where, held by whom, clamped, weighted) and
   how any tool in play was grasped — was already found infeasible prunes the candidate: one
   infeasible fixturing method prunes every skeleton that relies on it; so does a prefix
   that an earlier candidate's reach or stability bound proved infeasible on its own
   (``SolveResult.infeasible_prefix``), a support situation it proved unable to hold the
   operation (``infeasible_support``, :func:`support_key`), and an action its robot's own
   grasp or wrist conditions proved infeasible (``infeasible_action``, :func:`actor_key`);
2. **pose bound**: the prefix up to and including the first forceful action, solved alone
   (its verdict is cached by the prefix; every longer skeleton contains its constraints);
3. **sequence bound**: the whole skeleton's keyframe NLP, then the independent verification;

   both NLP bounds start with the *reach bound*: a grasp on an object farther from the arm
   than the arm can stretch ("(reach bound: out of reach whatever the joints do)"), known
   from compiling; then the *stability bound* (:mod:`lgpforce.relax`): a stability condition
   that fails whatever the arms do rejects the candidate in milliseconds, before any
   whole-program work (its reason ends in "(stability bound: whatever the arms do)");
4. **path bound**: collision-free joint trajectories between the keyframes and along every
   forceful motion (:mod:`lgpforce.path`), run on whole skeletons only.

With a cost threshold (robust planning, docs/robustness.md) a candidate is solved at the
chance-constraint margin the threshold asks for (:func:`lgpforce.robust.margin_for`), and at
up to two more levels chosen by :class:`lgpforce.robust.MarginLadder` (lower when the
tightened program is infeasible, higher when the Monte Carlo cost is still above the
threshold); it is accepted only when its certified cost is at most the threshold. The pose
bound also prunes on the prefix's certified cost.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

from lgpforce.arguments import is_count, is_number
from lgpforce.logic import SymbolicTask, deepening_skeletons, shortest_length
from lgpforce.nlp import SolveOptions
from lgpforce.planner import (
    BOUND_STATUSES,
    FORCEFUL,
    PlanResult,
    as_skeleton,
    compile_session,
    prefix_length,
    solve_skeleton,
    time_by_phase,
)
from lgpforce.problem import Problem, root_object
from lgpforce.robust import MarginLadder, format_cost, plan_cost
from lgpforce.skeleton import Skeleton


@dataclass
class Attempt:
    """What happened to one candidate skeleton."""

    skeleton: str
    bound: str  # "cache", "pose", "sequence", "verified", "path", "cost"
    solved: bool
    seconds: float
    reason: str = ""
    cost: float | None = None  # certified cost of the best plan found for it
    margin: float = 0.0


@dataclass
class SearchResult:
    """The outcome of :func:`search`."""

    solved: bool
    plan: dict | None
    attempts: list[Attempt] = field(default_factory=list)
    seconds: float = 0.0
    candidates: int = 0
    stop: str = ""
    best_cost: float = math.inf  # lowest certified cost among solved candidates
    parallel: dict | None = None  # workers > 1: pool statistics (lgpforce.parallel)
    #: wall seconds of the serial search per phase of its skeleton solves (summed over every
    #: candidate and prefix solved), plus ``search`` for the rest (enumeration, caches); None
    #: with workers > 1, whose solves ran in other processes
    phases: dict[str, float] | None = None

    def time_by_phase(self) -> str:
        """One line for the terminal: where the search's time went (empty without
        :attr:`phases`), the phases in pipeline order with their shares."""
        return time_by_phase(self.phases or {})

    def counts(self) -> dict[str, int]:
        """How many candidates ended at each bound."""
        out: dict[str, int] = {}
        for a in self.attempts:
            out[a.bound] = out.get(a.bound, 0) + 1
        return out


def subproblem_key(problem: Problem, skeleton: Skeleton, index: int) -> tuple:
    """The key of forceful action ``index``: the action, the fixturing situation of its
    acted-on object and the grasps of the tools it uses, replayed from the skeleton."""
    action = skeleton.actions[index]
    objects = {o.name for o in problem.objects}
    acted = [a for a in action.args if a in objects]
    where, grasp, clamped, presses = _replay(problem, skeleton, index)
    tools = tuple(sorted((t, grasp.get(t, "")) for t in acted if where.get(t, ("",))[0] == "held"))
    return (str(action), _situation(problem, acted, where, clamped, presses), tools)


def support_key(problem: Problem, skeleton: Skeleton, index: int) -> tuple:
    """The support situation of forceful action ``index``: its operator, the objects it acts on
    (not the tools it holds) and how their roots are held still. Unlike
    :func:`subproblem_key` it leaves out the robot, the tools and the grasps: what a support
    proven infeasible by itself (``SolveResult.infeasible_support``) depends on."""
    action = skeleton.actions[index]
    objects = {o.name for o in problem.objects}
    where, _grasp, clamped, presses = _replay(problem, skeleton, index)
    acted = [a for a in action.args if a in objects and where.get(a, ("",))[0] != "held"]
    return ("support", action.name, tuple(acted),
            _situation(problem, acted, where, clamped, presses))


def actor_key(problem: Problem, skeleton: Skeleton, index: int) -> tuple:
    """What the own stability conditions of forceful action ``index`` depend on, once proven
    infeasible by themselves (``SolveResult.infeasible_action``): the action, where each
    object it acts on is and where that object's root rests, and what its robot (or vise)
    holds, with the grasps. Unlike :func:`subproblem_key` it leaves out what rests on,
    clamps or presses the roots: the support's conditions, which those rows do not hold."""
    action = skeleton.actions[index]
    objects = {o.name for o in problem.objects}
    where, grasp, _clamped, _presses = _replay(problem, skeleton, index)
    acted = []
    for a in action.args:
        if a in objects:
            root = root_object(problem, a)
            acted.append((a, where.get(a, ("",)), grasp.get(a, ""), root,
                          where.get(root, ("",))))
    holder = action.args[0] if action.args else ""
    holding = tuple(sorted((o, grasp.get(o, "")) for o, state in where.items()
                           if state == ("held", holder)))
    return ("actor", str(action), tuple(acted), holding)


def _replay(problem: Problem, skeleton: Skeleton, index: int
            ) -> tuple[dict[str, tuple], dict[str, str], set[str], dict[str, set[tuple]]]:
    """Where each object is after the actions before ``index`` (held by a robot, or on
    something: from the problem's initial state on), the grasp families of the picks, the
    clamped objects (those in a vise closed initially, too) and who presses each object
    (robot, contact or tool)."""
    where: dict[str, tuple] = {o.name: ("on", o.on) for o in problem.objects if o.on}
    grasp: dict[str, str] = {}
    closed = {v.name for v in problem.vises if v.closed}
    clamped = {o.name for o in problem.objects if o.on in closed}
    presses: dict[str, set[tuple]] = {}
    for a in skeleton.actions[:index]:
        if a.name == "pick":
            where[a.args[1]] = ("held", a.args[0])
            grasp[a.args[1]] = a.args[2] if len(a.args) > 2 else ""
        elif a.name == "place":
            where[a.args[1]] = ("on", a.args[2])
        elif a.name == "close_vise":
            clamped.add(a.args[1])
        elif a.name == "open_vise":
            clamped.discard(a.args[1])
        elif a.name.startswith("pushin"):
            presses.setdefault(a.args[2], set()).add((a.args[0], a.args[1]))
        elif a.name.startswith("pushout"):
            presses.get(a.args[2], set()).discard((a.args[0], a.args[1]))
    return where, grasp, clamped, presses


def _situation(problem: Problem, acted: list[str], where: dict[str, tuple], clamped: set[str],
               presses: dict[str, set[tuple]]) -> tuple:
    """How the roots of ``acted`` are held still: held or resting where, clamped, the objects
    resting on them, who presses them."""
    situation = []
    for r in sorted({root_object(problem, o) for o in acted}):
        o = problem.object(r)
        state = where.get(r, ("on", o.on or ""))
        weights = sorted(w for w, s in where.items() if s == ("on", r))
        situation.append((r, state, r in clamped, tuple(weights),
                          tuple(sorted(presses.get(r, ())))))
    return tuple(situation)


def search(problem: Problem, max_length: int = 8, time_limit: float = 300.0, seed: int = 0,
           progress: Callable[[str], None] | None = None,
           cost_threshold: float = math.inf, workers: int = 1) -> SearchResult:
    """Find the first skeleton, in breadth-first order, whose plan passes verification and
    whose certified cost (``-log P[success]``, Monte Carlo) is at most ``cost_threshold``.

    ``workers`` > 1 evaluates a look-ahead window of candidates in that many worker processes
    (:mod:`lgpforce.parallel`, docs/parallel.md) and returns the same plan and attempts as the
    serial search; ``workers=1`` is the serial loop below."""
    if not isinstance(problem, Problem):
        raise TypeError(f"search: expected a Problem (lgpforce.load_problem), got "
                        f"{type(problem).__name__}")
    if not is_count(workers, 1):
        raise ValueError(f"workers: expected a positive integer, got {workers!r}")
    if not is_count(max_length, 1):
        raise ValueError(f"max_length: expected a positive number of actions, got "
                         f"{max_length!r}")
    if not (is_number(time_limit) and time_limit > 0):
        raise ValueError(f"time_limit: expected seconds > 0, got {time_limit!r}")
    if not is_count(seed, 0):
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    if not (is_number(cost_threshold) and cost_threshold >= 0):  # NaN fails this too
        raise ValueError(f"cost_threshold: expected a cost >= 0 (or inf: none), got "
                         f"{cost_threshold!r}")
    start = time.perf_counter()
    say = progress or (lambda _msg: None)
    task = SymbolicTask.from_problem(problem)
    shortest = shortest_length(task, max_length)
    result = SearchResult(False, None)
    robust = math.isfinite(cost_threshold)
    say(f"searching skeletons up to length {max_length}"
        + (f" (the shortest has {shortest} actions)" if shortest is not None else "")
        + (f", cost threshold {cost_threshold:g}" if robust else "")
        + (f", {workers} worker processes" if workers > 1 else ""))
    if shortest is None:
        result.stop = (f"no skeleton of length <= {max_length} reaches the goal symbolically")
        result.seconds = time.perf_counter() - start
        return result
    if workers > 1:
        from lgpforce.parallel import run_candidates

        run_candidates(problem, deepening_skeletons(task, shortest, max_length), result,
                       start=start, time_limit=time_limit, seed=seed, cost_threshold=cost_threshold,
                       workers=workers, say=say)
        n = result.candidates
        if not result.solved and not result.stop:
            result.stop = _exhausted(n, max_length, cost_threshold, result.best_cost)
    else:
        from lgpforce import path_worker

        # warm while the keyframes are solved, this problem's collision models included
        path_worker.prepare(problem)  # (docs/path.md)
        evaluate = _Evaluator(problem, SolveOptions(seed=seed), cost_threshold)
        # the compiles a search of this problem made before are read, not made again
        with compile_session(problem):
            _serial(evaluate, deepening_skeletons(task, shortest, max_length), result,
                    start, time_limit, cost_threshold, max_length, say)
        result.phases = evaluate.phases
    if robust and not result.solved and result.stop.startswith("time limit"):
        result.stop += f"; best certified cost {format_cost(result.best_cost)}"
    result.seconds = time.perf_counter() - start
    if result.phases is not None:
        result.phases["search"] = max(0.0, result.seconds - sum(result.phases.values()))
    if result.plan is not None:
        result.plan["timing"]["total_seconds"] = result.seconds
        if result.phases is not None:
            result.plan["timing"]["search_phases"] = dict(result.phases)
        result.plan["timing"]["skeletons_tried"] = len(result.attempts)
        result.plan["timing"]["bounds"] = result.counts()
        result.plan["search"] = {
            "candidates": result.candidates,
            "cost_threshold": cost_threshold if robust else None,
            "tried": [{"skeleton": a.skeleton, "bound": a.bound, "solved": a.solved,
                       "seconds": round(a.seconds, 3), "reason": a.reason,
                       "cost": None if a.cost is None else
                       (a.cost if math.isfinite(a.cost) else "infinity"),
                       "margin": a.margin} for a in result.attempts]}
        if result.parallel is not None:
            result.plan["search"]["parallel"] = result.parallel
    return result


def _serial(evaluate: _Evaluator, candidates: Iterable[Skeleton], result: SearchResult,
            start: float, time_limit: float, cost_threshold: float, max_length: int,
            say: Callable[[str], None]) -> None:
    """The serial search loop: each candidate in order until one is accepted (``result``
    filled in)."""
    n = 0
    for n, sk in enumerate(candidates, start=1):
        result.candidates = n
        elapsed = time.perf_counter() - start
        if elapsed > time_limit:
            result.stop = _time_stop(time_limit, n - 1)
            result.candidates = n - 1
            break
        t0 = time.perf_counter()
        outcome, verdict, best = evaluate_candidate(evaluate, sk, cost_threshold)
        result.best_cost = min(result.best_cost, best)
        if verdict is not None:
            result.solved, result.plan = True, verdict.plan
        outcome.seconds = time.perf_counter() - t0
        result.attempts.append(outcome)
        say(f"[{n}] {sk}: {_describe(outcome)}")
        if result.solved:
            break
    else:
        if not result.solved:
            result.stop = _exhausted(n, max_length, cost_threshold, result.best_cost)


def evaluate_candidate(evaluate: _Evaluator, sk: Skeleton, cost_threshold: float
                       ) -> tuple[Attempt, PlanResult | None, float]:
    """One candidate at the margin levels of its :class:`~lgpforce.robust.MarginLadder` (only
    level 0 without a threshold): the attempt to report, the accepted verdict (None if the
    candidate is not accepted) and the lowest certified cost seen on the way."""
    robust = math.isfinite(cost_threshold)
    forceful = [i for i, a in enumerate(sk.actions) if a.name in FORCEFUL]
    ladder = MarginLadder(cost_threshold, len(forceful)) if robust else None
    margin: float | None = ladder.level if ladder else 0.0
    outcome: Attempt | None = None
    best = math.inf
    while margin is not None:
        verdict, attempt = evaluate(sk, forceful, margin)
        outcome = attempt if outcome is None or _better(attempt, outcome) else outcome
        if attempt.cost is not None:
            best = min(best, attempt.cost)
        if verdict is not None and attempt.solved:
            return outcome, verdict, best
        margin = ladder.after(attempt.cost is not None) if ladder else None
    assert outcome is not None
    return outcome, None, best


def _time_stop(time_limit: float, candidates: int) -> str:
    return f"time limit of {time_limit:g} s reached after {candidates} candidates"


def _exhausted(n: int, max_length: int, cost_threshold: float, best_cost: float) -> str:
    """The stop reason when every candidate was evaluated and none was accepted."""
    if math.isfinite(cost_threshold):
        return (f"no plan within cost threshold {cost_threshold:g} among {n} candidates up to "
                f"length {max_length}; best certified cost {format_cost(best_cost)}")
    return f"all {n} candidates up to length {max_length} infeasible"


def _better(a: Attempt, b: Attempt) -> bool:
    """Which of two evaluations of one candidate to report: solved, then lower cost, then the
    one that got further."""
    order = ("cache", "pose", "sequence", "verified", "path", "cost")
    if a.solved != b.solved:
        return a.solved
    if a.cost is not None and b.cost is not None and a.cost != b.cost:
        return a.cost < b.cost
    if (a.cost is None) != (b.cost is None):  # a certified cost says more than none
        return a.cost is not None
    return order.index(a.bound) >= order.index(b.bound)


def _describe(a: Attempt) -> str:
    if a.solved:
        cost = "" if a.cost is None else f", certified cost {format_cost(a.cost)}"
        return f"solved and verified ({a.seconds:.1f} s{cost})"
    return f"{a.bound} bound: {a.reason}"


class _Evaluator:
    """Evaluates candidates bound by bound, caching infeasible sub-problems and prefix
    verdicts per margin level."""

    def __init__(self, problem: Problem, options: SolveOptions, threshold: float):
        self.problem = problem
        self.options = options
        self.threshold = threshold
        self.infeasible_keys: dict[tuple, str] = {}
        self.prefix_verdict: dict[tuple[str, float], tuple[bool, str, float | None]] = {}
        #: (leading actions, margin) proven infeasible on their own -> the reason
        self.infeasible_prefixes: dict[tuple[str, float], str] = {}
        self.phases: dict[str, float] = {}  # summed over the solves (SearchResult.phases)
        #: a bound has pruned a candidate: later ones are likely pruned too, so their bounds
        #: judge their lean compile first (``solve_skeleton(bound_first=True)``)
        self.pruned = False

    def __call__(self, sk: Skeleton, forceful: list[int], margin: float
                 ) -> tuple[PlanResult | None, Attempt]:
        text = str(sk)
        keys = {i: (margin, subproblem_key(self.problem, sk, i)) for i in forceful}
        supports = [(margin, support_key(self.problem, sk, i)) for i in forceful]
        actors = [(margin, actor_key(self.problem, sk, i)) for i in forceful]
        cached = next((self.infeasible_keys[k] for k in [*keys.values(), *supports, *actors]
                       if k in self.infeasible_keys), None)
        if cached is None:
            cached = next((self.infeasible_prefixes[k] for k in _prefix_keys(sk, margin)
                           if k in self.infeasible_prefixes), None)
        if cached is not None:
            return None, Attempt(text, "cache", False, 0.0, cached, margin=margin)
        n_prefix = prefix_length(sk)
        if n_prefix is not None:
            prefix = Skeleton(sk.actions[:n_prefix])
            key = (str(prefix), margin)
            if key not in self.prefix_verdict:
                pre = self._timed(prefix, False, margin)
                self._note_proofs(prefix, pre, margin)
                cost = plan_cost(pre.plan) if pre.solved else None
                why = pre.reasons[0] if pre.reasons else ""
                if pre.solved and cost is not None and cost > self.threshold:
                    why = (f"certified cost {format_cost(cost)} of the prefix exceeds the "
                           f"threshold {self.threshold:g} (weakest: "
                           f"{pre.estimate.weakest if pre.estimate else '?'})")
                ok = pre.solved and (cost is None or cost <= self.threshold)
                self.prefix_verdict[key] = (ok, why, cost)
                if not pre.solved and _only_at(pre, forceful[0] + 1):
                    self.infeasible_keys[keys[forceful[0]]] = why
            ok, why, cost = self.prefix_verdict[key]
            if not ok:
                return None, Attempt(text, "pose", False, 0.0, why, cost, margin)
        verdict = self._timed(sk, True, margin)
        self._note_proofs(sk, verdict, margin)
        if verdict.solved:
            cost = plan_cost(verdict.plan)
            if cost <= self.threshold:
                return verdict, Attempt(text, "verified", True, 0.0, "", cost, margin)
            weakest = verdict.estimate.weakest if verdict.estimate else None
            why = (f"certified cost {format_cost(cost)} > threshold {self.threshold:g} at "
                   f"margin {margin:.2f} (weakest: {weakest})")
            return verdict, Attempt(text, "cost", False, 0.0, why, cost, margin)
        why = verdict.reasons[0] if verdict.reasons else "infeasible"
        bound = ("verified" if why.startswith("verification") else
                 "path" if why.startswith("path:") else "sequence")
        for i in forceful:
            if _only_at(verdict, i + 1) and bound == "sequence":
                self.infeasible_keys[keys[i]] = why
        return None, Attempt(text, bound, False, 0.0, why, margin=margin)

    def caches(self) -> tuple[dict, dict, dict]:
        """Copies of the caches (the parallel search snapshots and restores them)."""
        return dict(self.infeasible_keys), dict(self.prefix_verdict), dict(self.infeasible_prefixes)

    def restore(self, caches: tuple[dict, dict, dict]) -> None:
        """Set the caches to copies of ``caches`` (from :meth:`caches`)."""
        self.infeasible_keys, self.prefix_verdict, self.infeasible_prefixes = (
            dict(cache) for cache in caches)

    def _note_proofs(self, sk: Skeleton, result: PlanResult, margin: float) -> None:
        """Keep the leading actions of ``sk`` that ``result``'s bounds proved infeasible on
        their own (``SolveResult.infeasible_prefix``), and the support situation and the
        action's own conditions they proved infeasible by themselves
        (``SolveResult.infeasible_support``, ``infeasible_action``), with its reason."""
        if result.solved or not result.reasons:
            return
        n = getattr(result.solve, "infeasible_prefix", None)
        if n is not None:
            self.infeasible_prefixes[(str(Skeleton(sk.actions[:n])), margin)] = result.reasons[0]
        for proof, key_of in (("infeasible_support", support_key),
                              ("infeasible_action", actor_key)):
            k = getattr(result.solve, proof, None)
            if k is not None and 1 <= k <= len(sk) and sk.actions[k - 1].name in FORCEFUL:
                self.infeasible_keys[(margin, key_of(self.problem, sk, k - 1))] = \
                    result.reasons[0]

    def _timed(self, sk: Skeleton, require_goal: bool, margin: float) -> PlanResult:
        """:meth:`_solve`, its phases added to :attr:`phases`."""
        result = self._solve(sk, require_goal, margin)
        for name, seconds in result.phases.items():
            self.phases[name] = self.phases.get(name, 0.0) + seconds
        return result

    def _solve(self, sk: Skeleton, require_goal: bool, margin: float) -> PlanResult:
        """One NLP solve (the parallel search replays recorded ones through this hook)."""
        result = solve_skeleton(self.problem, sk, level_options(self.options, margin),
                                require_goal=require_goal, margin=margin,
                                bound_first=self.pruned)
        self.pruned |= result.solve is not None and result.solve.status in BOUND_STATUSES
        return result


#: Starts of a solve at a tightened margin level: an infeasible level only sends the margin
#: ladder lower (the nominal program has been tried first), so one elastic attempt decides it
#: instead of a second, randomly restarted one.
LEVEL_SEEDS = 1


def level_options(options: SolveOptions, margin: float) -> SolveOptions:
    """The solve options at margin level ``margin`` (fewer restarts above the nominal)."""
    return replace(options, seeds=min(options.seeds, LEVEL_SEEDS)) if margin > 0 else options


def _prefix_keys(sk: Skeleton, margin: float) -> list[tuple[str, float]]:
    """The keys of ``sk``'s proper prefixes in :attr:`_Evaluator.infeasible_prefixes`."""
    return [(str(Skeleton(sk.actions[:n])), margin) for n in range(1, len(sk))]


def _only_at(result: PlanResult, keyframe: int) -> bool:
    """Whether every violation of a failed solve is a stability or geometry condition of one
    keyframe (so the forceful action there, in its situation, is what failed)."""
    solve = result.solve
    if solve is None or not solve.violations:
        return False
    hard = [v for v in solve.violations if v.kind != "binding"]
    return bool(hard) and all(v.keyframe == keyframe and v.kind in ("stability", "geometry")
                              for v in hard)


def solve_within(problem: Problem, skeleton: Skeleton | str, options: SolveOptions | None,
                 threshold: float) -> PlanResult:
    """One skeleton under a cost threshold, at the margin levels the search uses; unsolved,
    with the best certified cost as the reason, if no level gets the cost down."""
    options = options or SolveOptions()
    if not math.isfinite(threshold):
        return solve_skeleton(problem, skeleton, options)
    sk = as_skeleton(skeleton)
    ladder = MarginLadder(threshold, sum(a.name in FORCEFUL for a in sk.actions))
    margin: float | None = ladder.level
    best: PlanResult | None = None
    while margin is not None:
        result = solve_skeleton(problem, sk, level_options(options, margin), margin=margin)
        if result.solved and plan_cost(result.plan) <= threshold:
            return result
        if best is None or (result.solved and (not best.solved or plan_cost(result.plan)
                                               < plan_cost(best.plan))):
            best = result
        margin = ladder.after(result.solved)
    assert best is not None
    if best.solved:
        cost = plan_cost(best.plan)
        best.solved = False
        best.plan["status"] = "infeasible"
        best.reasons = [f"best certified cost {format_cost(cost)} > threshold {threshold:g}"
                        f" (weakest: {best.estimate.weakest if best.estimate else '?'})"]
        best.plan["violations"] = best.reasons
    return best
