"""A second process for the path level: it plans some of a plan's transits while this process
plans the others (docs/path.md, *Two processes*).

The transits of a plan are independent once the forceful operations before them are planned
(each starts where the one before ends, and a transit ends exactly at its keyframe), so
:meth:`lgpforce.path._PathPlanner.run` hands them out to both processes and assembles the
segments in order. Each segment is the same computation wherever it runs, so the trajectory
is the serial one, bit for bit; only the wall time changes.

The worker is a plain ``python -m lgpforce.path_worker`` started in the background when a
search begins (:func:`prestart`), so its imports and its path program are built while this
process compiles and solves keyframes. It is used only once it has said it is ready; until
then, and if it dies or fails, this process plans every segment itself. It talks over its
standard input and output in length-prefixed pickles, and exits when its input closes.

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
_HEADER = struct.Struct("<Q")
#: Workers started at most per process (one that fails is not restarted for ever).
MAX_STARTS = 3
_WORKER: list[PathWorker | None] = [None]
_DISABLED = [False]
_STARTS = [0]


def enabled() -> bool:
    """Whether this process may use a path worker."""
    if _DISABLED[0] or os.environ.get(ENV, "1") == "0":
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


def ready_worker() -> PathWorker | None:
    """The running worker if it is ready for a task (starting it if it is not running)."""
    if not enabled():
        return None
    prestart()
    worker = _WORKER[0]
    return worker if worker is not None and worker.ready() else None


def _write(stream: Any, message: Any) -> None:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _read(stream: Any) -> Any:
    """One message, or EOFError when the other side has gone."""
    def exactly(n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = stream.read(n - len(out))
            if not chunk:
                raise EOFError
            out += chunk
        return out

    (n,) = _HEADER.unpack(exactly(_HEADER.size))
    return pickle.loads(exactly(n))


class PathWorker:
    """The worker process seen from this one: one task at a time."""

    def __init__(self) -> None:
        env = dict(os.environ, **{ENV: "0"})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "lgpforce.path_worker"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, bufsize=0, env=env)
        self.dead = False
        self.busy = False
        self._ready = False
        self._plan: str | None = None  # the key of the plan the worker holds

    def _readable(self, timeout: float) -> bool:
        return bool(select.select([self.proc.stdout], [], [], timeout)[0])

    def _receive(self) -> Any:
        try:
            return _read(self.proc.stdout)
        except (EOFError, OSError, pickle.UnpicklingError):
            self.close()
            return None

    def ready(self) -> bool:
        """Whether it has finished starting (without waiting) and is alive and idle."""
        if self.dead:
            return False
        if not self._ready and self._readable(0.0):
            self._ready = self._receive() == ("ready",)
            if not self._ready:
                self.close()
        return self._ready and not self.busy

    def submit(self, key: str, plan: dict[str, Any], problem: Any, options: Any,
               segment: Any) -> bool:
        """Send one segment of the plan ``key`` (the plan itself when it is a new one)."""
        payload = (key, None if key == self._plan else (plan, problem, options), segment)
        try:
            _write(self.proc.stdin, ("segment", payload))
        except (OSError, pickle.PicklingError):
            self.close()
            return False
        self._plan = key
        self.busy = True
        return True

    def finished(self) -> bool:
        """Whether the submitted segment's answer has arrived (without waiting)."""
        return self.busy and not self.dead and self._readable(0.0)

    def result(self) -> tuple[Any, Any, dict[str, float]] | None:
        """The submitted segment's ``(record, path, timing)`` (waiting for it); None if the
        worker failed or died (the caller then plans the segment itself)."""
        message = self._receive()
        self.busy = False
        if message is None or message[0] != "done":
            if message is not None:  # the worker's own error: the local run will raise it
                self.close()
            return None
        return message[1]

    def close(self) -> None:
        """Stop the worker, without waiting for it (nothing of it is kept)."""
        self.dead, self.busy = True, False
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.kill()


def _shutdown() -> None:
    worker = _WORKER[0]
    if worker is not None and not worker.dead:
        worker.close()


atexit.register(_shutdown)


def _serve() -> None:
    """The worker's loop: build the default path program, say ready, plan segments. At
    the lowest CPU priority: it takes only the time the other process leaves (whose linear
    algebra runs on both cores while the keyframes are solved)."""
    try:
        os.nice(19)
    except (AttributeError, OSError):
        pass
    out = os.fdopen(os.dup(1), "wb", buffering=0)  # the answers; stray prints go nowhere
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    inp = os.fdopen(os.dup(0), "rb", buffering=0)
    from lgpforce import path

    path._solver("panda", 0.04, path.PathOptions().waypoints, path.PathOptions())
    _write(out, ("ready",))
    planners: dict[str, Any] = {}
    while True:
        try:
            kind, payload = _read(inp)
        except EOFError:
            return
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
            _write(out, ("done", (record, q_path, timing)))
        except Exception:  # reported, and the caller plans the segment itself
            _write(out, ("error", traceback.format_exc()))


if __name__ == "__main__":
    _serve()
