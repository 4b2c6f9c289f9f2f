"""The LGP search: enumerate skeletons symbolically, evaluate them cheapest bound first, stop
at the first plan that passes verification.

Bounds, in order, for each candidate skeleton:

1. **cache**: a forceful action whose *sub-problem key* — the action with its arguments, how
   the acted-on object is held still (resting where, held by whom, clamped, weighted) and
   how any tool in play was grasped — was already found infeasible prunes the candidate: one
   infeasible fixturing method prunes every skeleton that relies on it;
2. **pose bound**: the prefix up to and including the first forceful action, solved alone
   (its verdict is cached by the prefix; every longer skeleton contains its constraints);
3. **sequence bound**: the whole skeleton's keyframe NLP, then the independent verification.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from lgpforce.logic import SymbolicTask, iter_skeletons, state_graph
from lgpforce.nlp import SolveOptions
from lgpforce.planner import PlanResult, solve_skeleton
from lgpforce.problem import Problem, root_object
from lgpforce.skeleton import Skeleton

#: Actions that exert a task wrench (their keyframes carry forceful kinematic chains).
FORCEFUL = frozenset({"grasp_twist", "contact_twist", "tool_twist", "hand_twist", "slice_cut"})


@dataclass
class Attempt:
    """What happened to one candidate skeleton."""

    skeleton: str
    bound: str  # "cache", "pose", "sequence", "verified"
    solved: bool
    seconds: float
    reason: str = ""


@dataclass
class SearchResult:
    """The outcome of :func:`search`."""

    solved: bool
    plan: dict | None
    attempts: list[Attempt] = field(default_factory=list)
    seconds: float = 0.0
    candidates: int = 0
    stop: str = ""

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
    where: dict[str, tuple] = {}
    grasp: dict[str, str] = {}
    clamped: set[str] = set()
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
            where.setdefault(f"press:{a.args[2]}", ("pressed", a.args[0], a.args[1]))
    roots = sorted({root_object(problem, o) for o in acted})
    situation = []
    for r in roots:
        o = problem.object(r)
        state = where.get(r, ("on", o.on or ""))
        weights = sorted(w for w, s in where.items() if s == ("on", r))
        situation.append((r, state, r in clamped, tuple(weights), where.get(f"press:{r}")))
    tools = tuple(sorted((t, grasp.get(t, "")) for t in acted if where.get(t, ("",))[0] == "held"))
    return (str(action), tuple(situation), tools)


def search(problem: Problem, max_length: int = 8, time_limit: float = 300.0, seed: int = 0,
           progress: Callable[[str], None] | None = None) -> SearchResult:
    """Find the first skeleton, in breadth-first order, whose plan passes verification."""
    start = time.perf_counter()
    say = progress or (lambda _msg: None)
    task = SymbolicTask.from_problem(problem)
    graph = state_graph(task, max_length)
    result = SearchResult(False, None)
    say(f"searching skeletons up to length {max_length} ({len(graph.edges)} symbolic states, "
        f"{graph.dead_ends} dead ends pruned)")
    if graph.dist.get(graph.init) is None:
        result.stop = (f"no skeleton of length <= {max_length} reaches the goal symbolically")
        result.seconds = time.perf_counter() - start
        return result
    infeasible_keys: dict[tuple, str] = {}
    prefix_verdict: dict[str, tuple[bool, str]] = {}
    options = SolveOptions(seed=seed)
    n = 0
    for n, sk in enumerate(iter_skeletons(task, graph, max_length), start=1):
        result.candidates = n
        elapsed = time.perf_counter() - start
        if elapsed > time_limit:
            result.stop = f"time limit of {time_limit:g} s reached after {n - 1} candidates"
            result.candidates = n - 1
            break
        t0 = time.perf_counter()
        forceful = [i for i, a in enumerate(sk.actions) if a.name in FORCEFUL]
        keys = {i: subproblem_key(problem, sk, i) for i in forceful}
        cached = next((infeasible_keys[k] for k in keys.values() if k in infeasible_keys), None)
        if cached is not None:
            result.attempts.append(Attempt(str(sk), "cache", False, 0.0, cached))
            continue
        verdict: PlanResult | None = None
        if forceful and forceful[0] + 1 < len(sk):
            prefix = Skeleton(sk.actions[: forceful[0] + 1])
            key = str(prefix)
            if key not in prefix_verdict:
                pre = solve_skeleton(problem, prefix, options, require_goal=False)
                prefix_verdict[key] = (pre.solved, pre.reasons[0] if pre.reasons else "")
                if not pre.solved and _only_at(pre, forceful[0] + 1):
                    infeasible_keys[keys[forceful[0]]] = pre.reasons[0]
            ok, why = prefix_verdict[key]
            if not ok:
                result.attempts.append(Attempt(str(sk), "pose", False,
                                               time.perf_counter() - t0, why))
                say(f"[{n}] {sk}: pose bound infeasible: {why}")
                continue
        verdict = solve_skeleton(problem, sk, options)
        dt = time.perf_counter() - t0
        if verdict.solved:
            result.attempts.append(Attempt(str(sk), "verified", True, dt))
            result.solved, result.plan = True, verdict.plan
            say(f"[{n}] {sk}: solved and verified ({dt:.1f} s)")
            break
        why = verdict.reasons[0] if verdict.reasons else "infeasible"
        bound = "verified" if why.startswith("verification") else "sequence"
        result.attempts.append(Attempt(str(sk), bound, False, dt, why))
        for i in forceful:
            if _only_at(verdict, i + 1) and bound == "sequence":
                infeasible_keys[keys[i]] = why
        say(f"[{n}] {sk}: {bound} bound infeasible: {why}")
    else:
        if not result.solved:
            result.stop = f"all {n} candidates up to length {max_length} infeasible"
    result.seconds = time.perf_counter() - start
    if result.plan is not None:
        result.plan["timing"]["total_seconds"] = result.seconds
        result.plan["timing"]["skeletons_tried"] = len(result.attempts)
        result.plan["timing"]["bounds"] = result.counts()
        result.plan["search"] = {"candidates": result.candidates, "tried": [
            {"skeleton": a.skeleton, "bound": a.bound, "solved": a.solved,
             "seconds": round(a.seconds, 3), "reason": a.reason} for a in result.attempts]}
    return result


def _only_at(result: PlanResult, keyframe: int) -> bool:
    """Whether every violation of a failed solve is a stability or geometry condition of one
    keyframe (so the forceful action there, in its situation, is what failed)."""
    solve = result.solve
    if solve is None or not solve.violations:
        return False
    hard = [v for v in solve.violations if v.kind != "binding"]
    return bool(hard) and all(v.keyframe == keyframe and v.kind in ("stability", "geometry")
                              for v in hard)
