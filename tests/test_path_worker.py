"""The path level in two processes (``lgpforce.path_worker``): the trajectory is the one
planned in this process alone, bit for bit; a worker that dies leaves the same answer; the
worker is off where it is switched off."""

from __future__ import annotations

import copy
import json
import os
import signal
import time
from pathlib import Path

import pytest

from lgpforce import load_problem, path_worker, solve_skeleton
from lgpforce import path as P

ROOT = Path(__file__).resolve().parents[1]
# the worker needs a second CPU (it is off without one)
pytestmark = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one CPU")


@pytest.fixture(scope="module")
def plan_and_problem():
    """Close the vise, pick the knife, press and slice: transits on both sides of two forceful
    operations that move a carried tool."""
    problem = load_problem(ROOT / "problems" / "cutting_knife_top_soft.yaml")
    result = solve_skeleton(problem, str(ROOT / "skeletons" / "cutting_top.txt"), paths=False)
    assert result.solved, result.summary()
    return json.loads(json.dumps(result.plan)), problem


def _without_times(trajectory: dict) -> dict:
    out = copy.deepcopy(trajectory)
    out.pop("seconds", None)
    out.pop("reused", None)
    return out


def _plan(plan: dict, problem) -> P.PathResult:
    P._PLANNED.clear()
    return P.plan_paths(plan, problem)


def _ready_worker(monkeypatch) -> path_worker.PathWorker:
    """A new worker, once it has said it is ready."""
    monkeypatch.setattr(path_worker, "_DISABLED", [False])
    monkeypatch.setattr(path_worker, "_STARTS", [0])
    monkeypatch.delenv(path_worker.ENV, raising=False)
    if path_worker._WORKER[0] is not None:
        path_worker._WORKER[0].close()
    path_worker.prestart()
    worker = path_worker._WORKER[0]
    assert worker is not None
    deadline = time.monotonic() + 120.0
    while not worker.ready():
        assert not worker.dead and time.monotonic() < deadline, "the worker did not start"
        time.sleep(0.05)
    return worker


def test_two_processes_plan_the_serial_trajectory(plan_and_problem, monkeypatch) -> None:
    """The worker holds up to two segments at once (the second queued behind the first) and
    answers them in turn: the trajectory is the serial one. (Lent without the balance, which
    on this plan's three transits would lend one at a time.)"""
    plan, problem = plan_and_problem
    monkeypatch.setattr(path_worker, "_DISABLED", [True])
    serial = _plan(plan, problem)
    assert serial.ok and serial.timing["worker_segments"] == 0
    worker = _ready_worker(monkeypatch)
    held: list[int] = []
    submit, offer = path_worker.PathWorker.submit, P._Lender.offer
    monkeypatch.setattr(P._Lender, "offer", lambda self, waiting, at_least=2, depth=None,
                        balanced=False: offer(self, waiting, at_least, depth))

    def submit_counted(self, *args):
        sent = submit(self, *args)
        held.append(len(self.inflight))
        return sent

    monkeypatch.setattr(path_worker.PathWorker, "submit", submit_counted)
    both = _plan(plan, problem)
    assert max(held) == path_worker.DEPTH == 2
    segments = both.trajectory["segments"]
    transits = sum(s["kind"] == "transit" for s in segments)
    assert transits >= 3 and len(segments) > transits  # operations between the transits
    assert both.timing["worker_segments"] >= 1
    assert _without_times(both.trajectory) == _without_times(serial.trajectory)
    assert not worker.dead and not worker.busy
    worker.close()


def test_a_prepared_worker_plans_the_serial_trajectory(plan_and_problem, monkeypatch) -> None:
    """A worker asked to prepare the problem first (its collision models and robot models,
    while the search solves keyframes; no answer comes) still answers every segment in step:
    the serial trajectory, bit for bit. A problem is sent once; another one again."""
    plan, problem = plan_and_problem
    monkeypatch.setattr(path_worker, "_DISABLED", [True])
    serial = _plan(plan, problem)
    worker = _ready_worker(monkeypatch)
    sent = []
    write = path_worker._write
    monkeypatch.setattr(path_worker, "_write",
                        lambda stream, message: (sent.append(message[0]), write(stream, message)))
    path_worker.prepare(problem)
    path_worker.prepare(problem)
    assert sent == ["prepare"]
    both = _plan(plan, problem)
    assert both.timing["worker_segments"] >= 1
    assert _without_times(both.trajectory) == _without_times(serial.trajectory)
    other = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    path_worker.prepare(other)
    assert sent.count("prepare") == 2 and not worker.dead
    worker.close()


def test_prepare_builds_what_the_plans_path_levels_share(plan_and_problem, monkeypatch) -> None:
    """After ``path.prepare`` the path level of a plan of that problem builds no collision
    checker of its own."""
    from lgpforce import collision

    plan, problem = plan_and_problem
    monkeypatch.setattr(collision, "_CHECKERS", {})
    built = []
    init = collision.SceneCollisionChecker.__init__

    def counting(self, *args, **kwargs):
        built.append(1)
        init(self, *args, **kwargs)

    monkeypatch.setattr(collision.SceneCollisionChecker, "__init__", counting)
    P.prepare(problem)
    assert len(built) == 1
    P._PathPlanner(plan, problem, P.PathOptions())
    assert len(built) == 1


def test_no_segment_is_planned_twice(monkeypatch) -> None:
    """A plan with more transits than the worker takes at once (the pusher's four), this
    process slowed down so that the worker finishes first: every segment is planned once, here
    or in the worker (a lent segment leaves this process's queue), and the trajectory is the
    serial one."""
    problem = load_problem(ROOT / "problems" / "bottle_pushtwist_mat_tool.yaml")
    result = solve_skeleton(problem, str(ROOT / "skeletons" / "bottle_pusher.txt"), paths=False)
    assert result.solved, result.summary()
    plan = json.loads(json.dumps(result.plan))
    monkeypatch.setattr(path_worker, "_DISABLED", [True])
    serial = _plan(plan, problem)
    worker = _ready_worker(monkeypatch)
    here: list[int] = []
    sent: list[int] = []
    timed, submit = P._Lender.timed, path_worker.PathWorker.submit

    def timed_slowly(self, seg):
        here.append(seg.index)
        out = timed(self, seg)
        time.sleep(0.3)
        return out

    def submit_counted(self, *args):
        sent.append(args[-1].index)
        return submit(self, *args)

    monkeypatch.setattr(P._Lender, "timed", timed_slowly)
    monkeypatch.setattr(path_worker.PathWorker, "submit", submit_counted)
    both = _plan(plan, problem)
    assert sum(s["kind"] == "transit" for s in both.segments) >= 4
    assert len(sent) >= 2 and len(set(sent)) == len(sent)  # the worker took two, once each
    assert not set(sent) & set(here) and len(set(here)) == len(here)
    assert sorted(here + sent) == list(range(len(both.segments)))
    assert both.timing["worker_segments"] == len(sent)
    assert _without_times(both.trajectory) == _without_times(serial.trajectory)
    worker.close()


def _serial_and_worker(plan_and_problem, monkeypatch, after_submit):
    """The serial trajectory, and a ready worker whose every task is followed by
    ``after_submit(worker)``."""
    plan, problem = plan_and_problem
    monkeypatch.setattr(path_worker, "_DISABLED", [True])
    serial = _plan(plan, problem)
    worker = _ready_worker(monkeypatch)
    submit = path_worker.PathWorker.submit

    def submit_then(self, *args):
        sent = submit(self, *args)
        after_submit(self)
        return sent

    monkeypatch.setattr(path_worker.PathWorker, "submit", submit_then)
    return serial, worker


def test_a_worker_that_dies_mid_segment_leaves_the_serial_answer(plan_and_problem,
                                                                  monkeypatch) -> None:
    serial, worker = _serial_and_worker(plan_and_problem, monkeypatch,
                                        lambda w: w.proc.kill())
    monkeypatch.setattr(path_worker, "MAX_STARTS", 1)  # no second worker
    both = _plan(*plan_and_problem)
    assert worker.dead and both.timing["worker_segments"] == 0
    assert _without_times(both.trajectory) == _without_times(serial.trajectory)


def test_a_worker_that_gets_no_cpu_does_not_hold_up_the_plan(plan_and_problem,
                                                              monkeypatch) -> None:
    """The worker is stopped (SIGSTOP) as soon as it has a segment: this process plans its
    own, waits a bounded time, plans the lent one itself, and the trajectory is the serial
    one; the late answer is dropped when the worker comes back."""
    serial, worker = _serial_and_worker(plan_and_problem, monkeypatch,
                                        lambda w: os.kill(w.proc.pid, signal.SIGSTOP))
    start = time.monotonic()
    both = _plan(*plan_and_problem)
    assert time.monotonic() - start < 60.0
    assert both.timing["worker_segments"] == 0
    assert _without_times(both.trajectory) == _without_times(serial.trajectory)
    assert worker.busy and worker.abandoned and not worker.dead
    assert not worker.accepts()  # no new task while a late answer is still to come
    os.kill(worker.proc.pid, signal.SIGCONT)
    deadline = time.monotonic() + 60.0
    while not worker.ready():  # its answer arrives, is dropped, and it is idle again
        assert not worker.dead and time.monotonic() < deadline
        time.sleep(0.05)
    worker.close()


def test_the_worker_is_off_by_environment_and_in_pool_processes(monkeypatch) -> None:
    monkeypatch.setattr(path_worker, "_DISABLED", [False])
    monkeypatch.setenv(path_worker.ENV, "0")
    assert not path_worker.enabled() and path_worker.ready_worker() is None
    monkeypatch.delenv(path_worker.ENV)
    assert path_worker.enabled() == (len(__import__("os").sched_getaffinity(0)) >= 2)
    path_worker.disable()  # what the --workers pool and the Dask tasks call
    assert not path_worker.enabled() and path_worker._WORKER[0] is None


def test_lgpforce_solve_starts_the_worker_before_the_heavy_imports() -> None:
    """``lgpforce solve`` starts its path worker right after parsing its arguments, before
    this process imports CasADi (the package's public names are imported on first use), so
    the worker's start-up runs beside this process's; other commands start none. The public
    names still resolve to their modules' objects (``verify`` to the function, also once
    its submodule is imported)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from lgpforce import cli, path_worker\n"
        "assert 'casadi' not in sys.modules and 'pinocchio' not in sys.modules\n"
        "seen = []\n"
        "path_worker.prestart = lambda: seen.append('casadi' in sys.modules)\n"
        "assert cli.main(['solve', 'no/such/file.yaml']) == 2\n"
        "assert seen == [False], seen\n"
        "assert cli.main(['check', 'problems/nut_fingers.yaml']) == 0 and seen == [False]\n"
        "import lgpforce, lgpforce.planner, lgpforce.plan\n"
        "assert lgpforce.solve_skeleton is lgpforce.planner.solve_skeleton\n"
        "assert lgpforce.load_plan is lgpforce.plan.load\n"
        "import lgpforce.verify  # a submodule of the same name as the function\n"
        "assert lgpforce.verify is sys.modules['lgpforce.verify'].verify\n"
        "from lgpforce import *  # noqa\n"
        "assert all(hasattr(lgpforce, name) for name in lgpforce.__all__)\n"
        "try:\n    lgpforce.no_such_name\nexcept AttributeError:\n    pass\n"
        "else:\n    raise AssertionError('no AttributeError')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env=dict(os.environ, **{path_worker.ENV: "0"}))
    assert proc.returncode == 0, proc.stderr[-2000:]


def _processes_with(marker: str) -> list[int]:
    """PIDs of the processes whose environment holds ``marker`` (Linux ``/proc``)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if marker.encode() in (entry / "environ").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs Linux /proc")
def test_the_command_exits_quickly_with_its_output_whole_and_no_worker_left(tmp_path) -> None:
    """``lgpforce solve`` leaves without the interpreter's teardown (``cli.console``): its
    JSON line and plan file are complete, and the path worker it started is gone with it."""
    import subprocess
    import sys
    import uuid

    marker = f"LGPFORCE_TEST_{uuid.uuid4().hex}"
    env = {**os.environ, marker: "1"}  # the worker inherits it (``PathWorker`` copies environ)
    probe = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"], env=env)
    try:
        assert _processes_with(marker) == [probe.pid]  # the scan sees a marked process
    finally:
        probe.kill()
        probe.wait()
    out = tmp_path / "plan.json"
    result = subprocess.run(
        [sys.executable, "-m", "lgpforce", "solve", str(ROOT / "problems" / "nut_fingers.yaml"),
         "--json", "--out", str(out)], capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    line = json.loads(result.stdout)
    assert line["status"] == "solved" and line["out"] == str(out)
    assert json.loads(out.read_text())["status"] == "solved"
    deadline = time.monotonic() + 5.0
    while _processes_with(marker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _processes_with(marker) == []


def test_the_worker_is_lent_the_last_moving_transits(monkeypatch) -> None:
    """The lender gives the worker the last transits not yet lent, up to ``DEPTH`` held at
    once and one at a time while an operation is planned, always leaving ``at_least - 1``
    for this process, and never one in which no robot moves (planned here at once)."""
    from types import SimpleNamespace

    class FakeWorker:
        def __init__(self) -> None:
            self.inflight: list[int] = []

        def accepts(self) -> bool:
            return len(self.inflight) < path_worker.DEPTH

        def submit(self, key, plan, problem, options, segment) -> bool:
            self.inflight.append(segment.index)
            return True

    fake = FakeWorker()
    monkeypatch.setattr(path_worker, "ready_worker",
                        lambda: fake if fake.accepts() else None)
    planner = SimpleNamespace(plan={}, problem=None, options=None)
    segs = [SimpleNamespace(index=i, moving=[] if i == 3 else ["left"]) for i in range(5)]
    lender = P._Lender(planner, "plan", {})
    lender.offer(segs[:3], at_least=1, depth=1)  # while an operation is planned
    assert fake.inflight == [2]
    lender.offer([segs[0], segs[1], segs[3], segs[4]])
    assert fake.inflight == [2, 4]  # full: two held
    fake.inflight.pop(0)
    lender.lent.pop(0)
    lender.offer([segs[0], segs[1], segs[3]])
    assert fake.inflight == [4, 1]  # segment 3 moves no robot: the one before it
    fake.inflight.clear()
    lender.lent.clear()
    lender.offer([segs[0]])
    assert fake.inflight == []  # the last one stays here


def test_the_balanced_lender_keeps_as_many_transits_here(monkeypatch) -> None:
    """Once the operations are planned the lender lends only while this process keeps at
    least as many of the waiting transits as the worker then holds (it plans its own in turn:
    a longer queue there would leave this process waiting at the end)."""
    from types import SimpleNamespace

    inflight: list[int] = []
    fake = SimpleNamespace(
        accepts=lambda: len(inflight) < path_worker.DEPTH,
        submit=lambda key, plan, problem, options, segment: inflight.append(segment.index)
        or True)
    monkeypatch.setattr(path_worker, "ready_worker", lambda: fake if fake.accepts() else None)
    planner = SimpleNamespace(plan={}, problem=None, options=None)
    segs = [SimpleNamespace(index=i, moving=["left"]) for i in range(5)]
    lender = P._Lender(planner, "plan", {})
    lender.offer(segs[:3], balanced=True)
    assert inflight == [2]  # two stay here: lending the second would leave one against two
    lender.offer(segs[:2], balanced=True)
    assert inflight == [2]  # one held there: lending another would leave one here for two
    inflight.clear()
    lender.lent.clear()
    lender.offer(segs[:4], balanced=True)
    assert inflight == [3, 2]  # four waiting: two each
    inflight.clear()
    lender.lent.clear()
    lender.offer(segs[:3])
    assert inflight == [2, 1]  # unbalanced (while operations are planned): only one stays


def test_transits_lent_early_give_the_serial_trajectory(plan_and_problem, monkeypatch) -> None:
    """``start_early`` lends the worker a transit whose start is known (before the plan's
    first forceful operation) while this process still verifies the plan; ``plan_paths`` of
    the same plan takes its answer up: the serial trajectory, bit for bit. A plan that is
    dropped instead (``cancel_early``, or another plan planned) leaves the worker's answer
    read and dropped and the next trajectory serial too."""
    plan, problem = plan_and_problem
    monkeypatch.setattr(path_worker, "_DISABLED", [True])
    serial = _plan(plan, problem)
    worker = _ready_worker(monkeypatch)
    sent: list[int] = []
    submit = path_worker.PathWorker.submit

    def submit_counted(self, *args):
        sent.append(args[-1].index)
        return submit(self, *args)

    monkeypatch.setattr(path_worker.PathWorker, "submit", submit_counted)
    P._PLANNED.clear()
    P.start_early(plan, problem)
    leading = P._PathPlanner(plan, problem, P.PathOptions()).leading_transits()
    assert len(leading) >= 1 and sent == [leading[-1].index]  # lent before any operation
    assert list(P._EARLY) == [P._plan_key(plan, problem, P.PathOptions())]
    early = P.plan_paths(plan, problem)
    assert not P._EARLY and sent[0] == leading[-1].index and len(set(sent)) == len(sent)
    assert early.timing["worker_segments"] == len(sent)
    assert _without_times(early.trajectory) == _without_times(serial.trajectory)
    P.start_early(plan, problem)  # planned already: nothing is lent, the result is reused
    assert not P._EARLY and len(sent) == early.timing["worker_segments"]
    again = P.plan_paths(plan, problem)
    assert again.trajectory.get("reused") is True
    assert _without_times(again.trajectory) == _without_times(serial.trajectory)

    P._PLANNED.clear()
    P.start_early(plan, problem)
    assert P._EARLY and worker.busy
    P.cancel_early()  # e.g. the plan failed its verification
    assert not P._EARLY and worker.abandoned
    assert _without_times(_plan(plan, problem).trajectory) == \
        _without_times(serial.trajectory)

    P._PLANNED.clear()
    P.start_early(plan, problem)
    other = copy.deepcopy(plan)
    other["keyframes"][-1]["q"] = {r: [v + 1e-3 for v in q]
                                   for r, q in other["keyframes"][-1]["q"].items()}
    P.plan_paths(other, problem)  # another plan: the early one is dropped
    assert not P._EARLY and not worker.dead
    assert _without_times(_plan(plan, problem).trajectory) == \
        _without_times(serial.trajectory)
    worker.close()


def test_a_plan_that_fails_verification_leaves_nothing_lent(monkeypatch) -> None:
    """``solve_skeleton`` lends the first transits before it verifies the plan; when the
    verification fails, they are dropped (no plan waits for them)."""
    from lgpforce import planner
    from lgpforce.verify import VerifyReport

    problem = load_problem(ROOT / "problems" / "cutting_knife_top_soft.yaml")
    _ready_worker(monkeypatch)
    lent: list[str] = []  # the keys of the plans lent early
    start_early = P.start_early

    def start_counted(plan, problem_, options=None):
        start_early(plan, problem_, options)
        lent.extend(P._EARLY)

    monkeypatch.setattr(P, "start_early", start_counted)
    monkeypatch.setattr(planner, "verify", lambda plan, problem_, collisions=True:
                        VerifyReport(failures=["made to fail"]))
    P._PLANNED.clear()
    result = planner.solve_skeleton(problem, str(ROOT / "skeletons" / "cutting_top.txt"))
    assert not result.solved and result.reasons == ["verification: made to fail"]
    assert lent and not P._EARLY
    path_worker._WORKER[0].close()
