"""Parallel skeleton search: ``search(problem, workers=N)`` and ``lgpforce solve FILE --workers N``.

The serial search (:func:`lgpforce.search.search`) evaluates candidates one after the other
and stops at the first one accepted; its caches (infeasible sub-problem keys, prefix verdicts)
let earlier candidates prune later ones. Here a pool of worker processes (``spawn`` context:
CasADi and Pinocchio objects do not pickle, so each worker gets the validated
:class:`~lgpforce.problem.Problem` once and builds its own scene) evaluates a look-ahead
window of candidates speculatively, and the main process **replays** the serial evaluator in
search order on what the workers computed. The answer is therefore the serial one:

* a worker runs the candidate's whole margin ladder (:func:`~lgpforce.search.evaluate_candidate`)
  with a snapshot of the main process's caches taken at dispatch, and sends back every
  ``solve_skeleton`` result it needed (slim, picklable records), not a verdict;
* candidate ``n`` is accepted only after candidates ``1..n-1`` were accepted as failures;
  accepting it runs the serial evaluator on the main process's caches as they are *now*,
  with each NLP solve answered from the worker's records. Where the caches prune more than
  they did at dispatch the replay simply uses fewer records; where it needs a solve the worker
  did not make (a cache hit changed the margin ladder's path) the candidate is dispatched
  again with the current caches, which then are exactly the serial ones;
* the first candidate accepted as solved ends the search; results of later candidates are
  discarded and the pool is stopped.

The solves are deterministic given the seed, so the plan, the attempts list (skeleton, bound,
reason, cost, margin of each) and the stop reason equal the serial ones. Differences: an
attempt's ``seconds`` is the sum of the wall times of the solves the replay used (measured in
the worker), and the time limit is checked when a candidate is *dispatched* rather than when it
is reached in order (docs/parallel.md).
"""

from __future__ import annotations

import math
import multiprocessing
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

from lgpforce.nlp import SolveOptions, Violation
from lgpforce.planner import PlanResult, prefix_length, scene_of
from lgpforce.problem import Problem
from lgpforce.robust import MarginLadder, PlanEstimate
from lgpforce.search import (
    FORCEFUL,
    Attempt,
    SearchResult,
    _describe,
    _Evaluator,
    _time_stop,
    evaluate_candidate,
    subproblem_key,
    support_key,
)
from lgpforce.skeleton import Skeleton

#: One solve: (skeleton text, require_goal, margin).
SolveKey = tuple[str, bool, float]

#: Solve results each worker process keeps (the same prefix is solved for many candidates).
WORKER_MEMO = 64


class WorkerError(RuntimeError):
    """A worker process died, or raised, while evaluating a candidate skeleton."""


@dataclass
class SolveRecord:
    """What the search needs of one :func:`~lgpforce.planner.solve_skeleton` call, picklable
    (the certificate, the reasons, the violations and the Monte Carlo estimate; not the
    compiled program)."""

    solved: bool
    plan: dict[str, Any] | None  # None: a failed solve's certificate, never read (not written)
    reasons: list[str]
    violations: list[Violation] | None
    estimate: PlanEstimate | None
    seconds: float
    infeasible_prefix: int | None = None  # SolveResult.infeasible_prefix
    infeasible_support: int | None = None  # SolveResult.infeasible_support
    infeasible_action: int | None = None  # SolveResult.infeasible_action

    @classmethod
    def of(cls, r: PlanResult) -> SolveRecord:
        violations = None if r.solve is None else list(r.solve.violations)
        prefix = None if r.solve is None else r.solve.infeasible_prefix
        support = None if r.solve is None else r.solve.infeasible_support
        action = None if r.solve is None else getattr(r.solve, "infeasible_action", None)
        # a failed solve's certificate is written when read, and the search reads only a
        # solved one's: writing it here would compile a pruned lean candidate whole
        plan = r.plan if r.solved else r.written
        return cls(r.solved, plan, list(r.reasons), violations, r.estimate, r.seconds, prefix,
                   support, action)

    def result(self) -> PlanResult:
        solve = None if self.violations is None else SimpleNamespace(
            violations=self.violations, infeasible_prefix=self.infeasible_prefix,
            infeasible_support=self.infeasible_support,
            infeasible_action=self.infeasible_action)
        return PlanResult(self.solved, self.plan, list(self.reasons), solve,  # type: ignore[arg-type]
                          None, self.seconds, self.estimate)


#: The evaluator's caches (``_Evaluator.caches``): infeasible sub-problem keys, prefix verdicts,
#: infeasible prefixes.
Snapshot = tuple[dict[tuple, str], dict[tuple[str, float], tuple[bool, str, float | None]],
                 dict[tuple[str, float], str]]


# --- worker side ---------------------------------------------------------------------------


class _Recorder(_Evaluator):
    """The serial evaluator in a worker: solves for real (memoised per process) and records
    every solve the candidate needed."""

    def __init__(self, problem: Problem, options: SolveOptions, threshold: float):
        super().__init__(problem, options, threshold)
        self.memo: OrderedDict[SolveKey, SolveRecord] = OrderedDict()
        self.records: dict[SolveKey, SolveRecord] = {}

    def _solve(self, sk: Skeleton, require_goal: bool, margin: float) -> PlanResult:
        key = (str(sk), require_goal, margin)
        record = self.memo.get(key)
        if record is None:
            record = SolveRecord.of(super()._solve(sk, require_goal, margin))
            self.memo[key] = record
            while len(self.memo) > WORKER_MEMO:
                self.memo.popitem(last=False)
        else:
            self.memo.move_to_end(key)
        self.records[key] = record
        return record.result()


_WORKER: dict[str, _Recorder] = {}


def _init_worker(problem: Problem, seed: int, threshold: float) -> None:
    """Pool initializer: one evaluator per process; build the scene (robot models, meshes,
    collision spheres) before the first candidate arrives. No path worker: the pool's
    processes already use the cores."""
    from lgpforce import path_worker

    path_worker.disable()
    _WORKER["evaluator"] = _Recorder(problem, SolveOptions(seed=seed), threshold)
    scene_of(problem)


def _evaluate(sk: Skeleton, snapshot: Snapshot) -> tuple[dict[SolveKey, SolveRecord], float]:
    """Task: the candidate's margin ladder on the given caches; the solves it needed."""
    ev = _WORKER["evaluator"]
    ev.restore(snapshot)
    ev.records = {}
    t0 = time.perf_counter()
    evaluate_candidate(ev, sk, ev.threshold)
    return ev.records, time.perf_counter() - t0


# --- main process --------------------------------------------------------------------------


class _Missing(Exception):
    """The replay needs a solve that the worker did not record."""


class _Replayer(_Evaluator):
    """The serial evaluator in the main process, answering solves from worker records."""

    def __init__(self, problem: Problem, options: SolveOptions, threshold: float):
        super().__init__(problem, options, threshold)
        self.records: dict[SolveKey, SolveRecord] = {}
        self.used: list[SolveRecord] = []

    def _solve(self, sk: Skeleton, require_goal: bool, margin: float) -> PlanResult:
        record = self.records.get((str(sk), require_goal, margin))
        if record is None:
            raise _Missing
        self.used.append(record)
        return record.result()

    def snapshot(self) -> Snapshot:
        return self.caches()

    def replay(self, sk: Skeleton, records: dict[SolveKey, SolveRecord], commit: bool
               ) -> tuple[Attempt, PlanResult | None, float] | None:
        """The serial evaluation of ``sk`` from ``records``; None if it needs another solve.
        The caches keep the replay's entries only when ``commit`` and it completed."""
        saved = self.snapshot()
        self.records, self.used = records, []
        try:
            outcome, verdict, best = evaluate_candidate(self, sk, self.threshold)
        except _Missing:
            self.restore(saved)
            return None
        finally:
            self.records = {}
        if not commit:
            self.restore(saved)
        outcome.seconds = sum(r.seconds for r in self.used)
        return outcome, verdict, best

    def first_keys(self, sk: Skeleton) -> set[tuple]:
        """The cache keys the candidate looks up first (prefix verdict, sub-problem and support
        keys at its first margin level): candidates sharing one are usually pruned by each
        other."""
        forceful = [i for i, a in enumerate(sk.actions) if a.name in FORCEFUL]
        margin = (MarginLadder(self.threshold, len(forceful)).level
                  if math.isfinite(self.threshold) else 0.0)
        keys: set[tuple] = {("key", margin, key(self.problem, sk, i))
                            for i in forceful for key in (subproblem_key, support_key)}
        n_prefix = prefix_length(sk)
        if n_prefix is not None:
            keys.add(("prefix", str(Skeleton(sk.actions[:n_prefix])), margin))
        return keys


def run_candidates(problem: Problem, candidates: Iterable[Skeleton], result: SearchResult, *,
                   start: float, time_limit: float, seed: int, cost_threshold: float,
                   workers: int, say: Callable[[str], None],
                   lookahead: int | None = None) -> None:
    """Evaluate ``candidates`` (in search order) with ``workers`` processes and fill
    ``result`` (attempts, candidates, best cost, plan, time-limit stop) exactly as the serial
    loop of :func:`lgpforce.search.search` does. Raises :class:`WorkerError` if a worker
    dies or raises."""
    if workers < 2:
        raise ValueError(f"workers: expected at least 2 for a pool, got {workers}")
    window = lookahead or 4 * workers
    replayer = _Replayer(problem, SolveOptions(seed=seed), cost_threshold)
    source = iter(candidates)
    queue: list[Skeleton] = []  # candidates read so far; candidate j is queue[j - 1]
    exhausted = False
    futures: dict[int, Future] = {}
    done: dict[int, dict[SolveKey, SolveRecord]] = {}
    keys: dict[int, set[tuple]] = {}
    stats = {"workers": workers, "dispatched": 0, "redispatched": 0, "resolved_by_cache": 0,
             "discarded": 0, "worker_seconds": 0.0}
    result.parallel = stats

    def candidate(j: int) -> Skeleton | None:
        nonlocal exhausted
        while len(queue) < j and not exhausted:
            try:
                queue.append(next(source))
            except StopIteration:
                exhausted = True
        return queue[j - 1] if j <= len(queue) else None

    def dispatch(j: int, sk: Skeleton) -> None:
        try:
            futures[j] = pool.submit(_evaluate, sk, replayer.snapshot())
        except BrokenProcessPool as exc:
            raise _crash(j, sk, exc) from exc
        stats["dispatched"] += 1

    def fill(n: int) -> None:
        """Dispatch candidates n, n+1, ... (within the window) to idle workers. One the caches
        already settle needs no worker; one whose first cache keys an earlier unfinished
        candidate shares waits for it (it is usually pruned by that candidate's verdict)."""
        for j in range(n, n + window):
            if time.perf_counter() - start > time_limit:
                return
            sk = candidate(j)
            if sk is None:
                return
            if j in futures or j in done:
                continue
            if replayer.replay(sk, {}, commit=False) is not None:
                done[j] = {}
                stats["resolved_by_cache"] += 1
                continue
            if len(futures) >= workers:
                return
            keys[j] = keys.get(j) or replayer.first_keys(sk)
            pending = [k for k in range(n, j) if done.get(k) != {}]
            if j > n and any(keys[j] & keys.get(k, set()) for k in pending):
                continue
            dispatch(j, sk)

    def collect() -> None:
        wait(list(futures.values()), return_when=FIRST_COMPLETED)
        for j in [j for j, f in futures.items() if f.done()]:
            f = futures.pop(j)
            try:
                records, seconds = f.result()
            except BrokenProcessPool as exc:
                raise _crash(j, queue[j - 1], exc) from exc
            except Exception as exc:
                raise WorkerError(f"candidate {j} ({queue[j - 1]}) failed in a worker process: "
                                  f"{type(exc).__name__}: {exc}") from exc
            done[j] = records
            stats["worker_seconds"] += seconds

    children_before = {c.pid for c in multiprocessing.active_children()}
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(problem, seed, cost_threshold))
    n = 1
    try:
        while True:
            fill(n)
            sk = candidate(n)
            if sk is None:  # every candidate evaluated
                result.candidates = n - 1
                break
            if n in done:
                replayed = replayer.replay(sk, done.pop(n), commit=True)
                if replayed is None:  # the caches took the ladder elsewhere: evaluate again
                    if time.perf_counter() - start > time_limit:
                        _stop_at_time_limit(result, time_limit, n)
                        break
                    stats["redispatched"] += 1
                    dispatch(n, sk)
                    continue
                outcome, verdict, best = replayed
                result.candidates = n
                result.best_cost = min(result.best_cost, best)
                result.attempts.append(outcome)
                if verdict is not None:
                    result.solved, result.plan = True, verdict.plan
                say(f"[{n}] {sk}: {_describe(outcome)}")
                if result.solved:
                    break
                n += 1
            elif n in futures:
                collect()
            elif time.perf_counter() - start > time_limit:  # not dispatched in time
                _stop_at_time_limit(result, time_limit, n)
                break
            elif futures:  # every worker busy with later candidates
                collect()
            else:
                dispatch(n, sk)
    finally:
        stats["discarded"] = len(futures) + len(done)
        stats["worker_seconds"] = round(stats["worker_seconds"], 3)
        _stop(pool, children_before)


def _stop_at_time_limit(result: SearchResult, time_limit: float, n: int) -> None:
    result.stop = _time_stop(time_limit, n - 1)
    result.candidates = n - 1


def _crash(j: int, sk: Skeleton, exc: BaseException) -> WorkerError:
    return WorkerError(f"a worker process died while evaluating candidate {j} ({sk}): {exc}")


def _stop(pool: ProcessPoolExecutor, children_before: set[int] | None = None) -> None:
    """Cancel what is queued and end the pool's processes now: a speculative candidate still
    running would otherwise delay the answer by its whole solve."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=10)
        if p.is_alive():  # a worker busy in native code can ignore SIGTERM for a while
            p.kill()
            p.join(timeout=5)
    if manager is not None:  # it may still start a replacement for a dead worker
        manager.join(timeout=10)
    # a broken pool (a worker died) may have started a replacement after the snapshot:
    # every child process started during this search is the pool's
    if children_before is not None:
        for c in multiprocessing.active_children():
            if c.pid not in children_before:
                c.terminate()
                c.join(timeout=10)
                if c.is_alive():
                    c.kill()
                    c.join(timeout=5)


__all__ = ["SolveRecord", "WorkerError", "run_candidates"]
