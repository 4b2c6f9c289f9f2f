"""A second process for the path level: it plans some of a plan's transits while this process
plans the others (docs/path.md, *Two processes*).

The transits of a plan are independent once the forceful operations before them are planned
(each starts where the one before ends, and a transit ends exactly at its keyframe), so
:meth:`lgpforce.path._PathPlanner.run` hands them out to both processes and assembles the
segments in order. Each segment is the same computation wherever it runs, so the trajectory
is the serial one, bit for bit; only the wall time changes.

The worker is a plain Python process (:data:`_BOOT`, at the lowest CPU priority) started in
the background when a search begins (:func:`prestart`; ``lgpforce solve`` calls it right after
parsing its arguments, before its own heavy imports), so its imports and its path program are
built while this process imports, compiles and solves keyframes. It is used only once it has
said it is ready; until then, and if it dies, fails or is too slow, this process plans the
segment itself. It reads numbered tasks from its standard input and answers on a pipe of its
own (length-prefixed pickles; its standard output goes nowhere, so no stray print can break a
message), runs the same lgpforce as this process (checked when it says it is ready), and exits
when its input closes.

It is off where it would only compete for the cores: with fewer than two CPUs, in the
worker processes of ``--workers`` and of Dask sweeps (:func:`disable`), and when the
environment sets ``LGPFORCE_PATH_WORKER=0``.
"""

from __future__ import annotations

import atexit
import os
import pickle
import select
import struct
import subprocess
import sys
import traceback
from typing import Any

#: Environment variable that switches the worker off (``0``).
ENV = "LGPFORCE_PATH_WORKER"
#: Workers started at most per process (one that fails is not restarted for ever).
MAX_STARTS = 3
#: Tasks the worker may hold at once (it plans them in turn): a second one queued behind the
#: first keeps it busy while this process is inside a segment of its own.
DEPTH = 2
_MAGIC = b"LGPW"
_HEADER = struct.Struct("<4sQ")
_MAX_MESSAGE = 1 << 30
#: The worker's command: at the lowest CPU priority before anything is imported (so every
#: thread it starts inherits it), answering on the pipe whose descriptor it is given.
_BOOT = ("import os, sys\n"
         "try:\n    os.nice(19)\nexcept (AttributeError, OSError):\n    pass\n"
         "from lgpforce.path_worker import _serve\n_serve(int(sys.argv[1]))\n")
_WORKER: list[PathWorker | None] = [None]
_DISABLED = [False]
_STARTS = [0]


def enabled() -> bool:
    """Whether this process may use a path worker (POSIX only: it needs ``select`` on
    pipes and an inherited descriptor)."""
    if _DISABLED[0] or os.environ.get(ENV, "1") == "0" or os.name != "posix":
        return False
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return cpus >= 2


def disable() -> None:
    """No path worker in this process (and stop one that runs)."""
    _DISABLED[0] = True
    worker = _WORKER[0]
    if worker is not None:
        worker.close()
        _WORKER[0] = None


def prestart() -> None:
    """Start the worker in the background if it is enabled and not running."""
    worker = _WORKER[0]
    if worker is not None and not worker.dead:
        return
    if enabled() and _STARTS[0] < MAX_STARTS:
        _STARTS[0] += 1
        _WORKER[0] = PathWorker()
    else:
        _WORKER[0] = None


def prepare(problem: Any) -> None:
    """Start the worker if it is enabled and not running, and have it prepare ``problem``'s
    path level (its collision models and robot models) before any plan of it exists."""
    prestart()
    worker = _WORKER[0]
    if worker is not None:
        worker.prepare(problem)


def ready_worker() -> PathWorker | None:
    """The running worker if it takes a task now (:meth:`PathWorker.accepts`; starting it if
    it is not running)."""
    if not enabled():
        return None
    prestart()
    worker = _WORKER[0]
    return worker if worker is not None and worker.accepts() else None


def _source() -> str:
    """Where this process's path level comes from (the worker must run the same code)."""
    from lgpforce import path

    return os.path.realpath(path.__file__)


def _write(stream: Any, message: Any) -> None:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(_HEADER.pack(_MAGIC, len(data)) + data)
    while view:
        written = stream.write(view)
        view = view[written:]


def _read(stream: Any) -> Any:
    """One message; EOFError when the other side has gone, ValueError on a broken frame."""
    def exactly(n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = stream.read(n - len(out))
            if not chunk:
                raise EOFError
            out += chunk
        return out

    magic, n = _HEADER.unpack(exactly(_HEADER.size))
    if magic != _MAGIC or n > _MAX_MESSAGE:
        raise ValueError("not a path-worker message")
    return pickle.loads(exactly(n))


class PathWorker:
    """The worker process seen from this one: numbered tasks, up to :data:`DEPTH` at once,
    answered in the order they were sent."""

    def __init__(self) -> None:
        import lgpforce

        root = os.path.dirname(os.path.dirname(os.path.abspath(lgpforce.__file__)))
        env = dict(os.environ, **{ENV: "0"})
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        read_end, write_end = os.pipe()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, str(write_end)], stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, bufsize=0, env=env,
                pass_fds=(write_end,))
        finally:
            os.close(write_end)
        self.answers = os.fdopen(read_end, "rb", buffering=0)
        self.dead = False
        #: tasks sent whose answers are wanted, oldest first
        self.inflight: list[int] = []
        #: tasks sent whose answers nobody waits for: read and dropped when they come
        self.dropped: set[int] = set()
        self._ready = False
        self._task = 0
        self._plan: str | None = None  # the key of the plan the worker holds
        self._prepared: str | None = None  # the problem it was last asked to prepare

    def _readable(self, timeout: float) -> bool:
        try:
            return bool(select.select([self.answers], [], [], timeout)[0])
        except (OSError, ValueError):
            return True  # let the read find out

    def _receive(self) -> Any:
        try:
            return _read(self.answers)
        except Exception:  # gone, or not speaking the protocol
            self.close()
            return None

    @property
    def busy(self) -> bool:
        """A task was sent whose answer has not been read."""
        return bool(self.inflight or self.dropped)

    @property
    def abandoned(self) -> bool:
        """A task was sent whose answer nobody waits for (read and dropped when it comes)."""
        return bool(self.dropped)

    def _started(self) -> bool:
        """Whether it has said it is ready (without waiting), alive and this lgpforce."""
        if self.dead:
            return False
        if not self._ready:
            if not self._readable(0.0):
                return False
            message = self._receive()
            self._ready = message == ("ready", _source())
            if not self._ready:  # another version of lgpforce, or garbage
                self.close()
        return self._ready and not self.dead

    def _drop_late(self) -> None:
        """Read and drop the late answers that have come (tasks planned here instead)."""
        while self.dropped and not self.dead and self._readable(0.0):
            message = self._receive()
            if message is None or message[1] not in self.dropped:
                self.close()  # out of step
                return
            self.dropped.discard(message[1])

    def ready(self) -> bool:
        """Whether it has finished starting (without waiting) and is alive and idle."""
        if not self._started():
            return False
        self._drop_late()
        return not self.dead and not self.busy

    def accepts(self) -> bool:
        """Whether it takes another task now: started and alive, no late answer still to
        come, fewer than :data:`DEPTH` tasks held."""
        if not self._started():
            return False
        self._drop_late()
        return not self.dead and not self.dropped and len(self.inflight) < DEPTH

    def prepare(self, problem: Any) -> None:
        """Ask it to build what every plan of ``problem`` shares (``lgpforce.path.prepare``)
        while it has nothing else to do; no answer comes. Once per problem."""
        key = problem.model_dump_json()
        if self.dead or key == self._prepared:
            return
        try:
            _write(self.proc.stdin, ("prepare", 0, problem))
        except Exception:
            self.close()
            return
        self._prepared = key

    def submit(self, key: str, plan: dict[str, Any], problem: Any, options: Any,
               segment: Any) -> bool:
        """Send one segment of the plan ``key`` (the plan itself when it is a new one)."""
        self._task += 1
        payload = (key, None if key == self._plan else (plan, problem, options), segment)
        try:
            _write(self.proc.stdin, ("segment", self._task, payload))
        except Exception:
            self.close()
            return False
        self._plan = key
        self.inflight.append(self._task)
        return True

    def finished(self) -> bool:
        """Whether the oldest held segment's answer has arrived (without waiting)."""
        return bool(self.inflight) and not self.dead and self._readable(0.0)

    def result(self, timeout: float) -> tuple[Any, Any, dict[str, float]] | None:
        """The oldest held segment's ``(record, path, timing)``, waiting at most ``timeout``
        seconds; None if the worker failed, died or is too slow (the caller then plans the
        segment itself; when too slow, every held segment: their late answers are dropped)."""
        if not self.inflight:
            return None
        if not self._readable(timeout):
            self.abandon()
            return None
        task = self.inflight.pop(0)
        message = self._receive()  # None (and closed) if it has gone
        if message is None or message[0] != "done" or message[1] != task:
            self.close()  # its own error (the local run raises it), or out of step
            return None
        return message[2]

    def abandon(self) -> None:
        """Nobody waits for the held tasks' answers any more."""
        self.dropped.update(self.inflight)
        self.inflight.clear()

    def close(self) -> None:
        """Stop the worker (killed: nothing of it is kept)."""
        self.dead = True
        self.inflight.clear()
        self.dropped.clear()
        for stream in (self.proc.stdin, self.answers):
            try:
                if stream is not None:
                    stream.close()
            except OSError:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass


def shutdown() -> None:
    """Stop this process's path worker, if one runs (at exit; ``lgpforce.cli.console``)."""
    worker = _WORKER[0]
    if worker is not None and not worker.dead:
        worker.close()


atexit.register(shutdown)


def _serve(answer_fd: int) -> None:
    """The worker's loop: build the default path program, say ready (with where its path
    level comes from), plan segments; it ends when its input closes."""
    out = os.fdopen(answer_fd, "wb", buffering=0)
    inp = os.fdopen(os.dup(0), "rb", buffering=0)
    from lgpforce import path

    # the whole program, Ipopt included (the planning process builds that on first need)
    _ = path._solver(*path.DEFAULT_ARM, path.PathOptions().waypoints, path.PathOptions()).solver
    _write(out, ("ready", _source()))
    planners: dict[str, Any] = {}
    while True:
        try:
            kind, task, payload = _read(inp)
        except (EOFError, ValueError):
            return
        if kind == "prepare":
            try:
                path.prepare(payload)
            except Exception:  # the segment that needs it fails there and reports it
                pass
            continue
        if kind != "segment":
            continue
        key, context, segment = payload
        try:
            if context is not None:
                planners.clear()  # one plan at a time
                planners[key] = path._PathPlanner(*context)
            planner = planners[key]
            before = dict(planner.timing)
            record, q_path = planner._segment(segment)
            timing = {k: planner.timing[k] - before.get(k, 0.0) for k in planner.timing}
            _write(out, ("done", task, (record, q_path, timing)))
        except Exception:  # reported, and the caller plans the segment itself
            _write(out, ("error", task, traceback.format_exc()))
