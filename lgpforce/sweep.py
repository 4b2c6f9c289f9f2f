"""Sweeps: a grid of (problem file, cost threshold, seed) searches as tasks on Dask distributed.

``lgpforce bench sweep --problems problems/bottle_robust_surfaces.yaml --thresholds
inf,0.5,0.3,0.1 --seeds 3 [--address tcp://host:8786] [--workers N] [--out results.md|.csv]``

Each cell is one serial :func:`lgpforce.search.search`; cells are independent, so they are
spread over the workers of a Dask cluster: a :class:`distributed.LocalCluster` with ``workers``
single-threaded worker processes by default, or the cluster whose scheduler is at ``address``
(``dask scheduler`` + ``dask worker`` on other machines, docs/parallel.md). ``workers=1``
without an address runs the cells one after the other in this process (the baseline). The
problem files are read and validated here and the :class:`~lgpforce.problem.Problem` objects
are sent with the tasks, so remote workers need lgpforce installed but not the files.

The rows come back in grid order whatever the order the cells finish in; a cell's numbers do
not depend on where it ran (the NLP and the Monte Carlo are deterministic given the seed).
"""

from __future__ import annotations

import csv
import io
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from lgpforce.outputs import write_text
from lgpforce.problem import Problem, load_problem

#: How long to wait for the scheduler of an existing cluster (``--address``).
CONNECT_TIMEOUT = "20s"


class SweepError(RuntimeError):
    """The sweep could not run: bad grid, unreachable cluster, a task that failed."""


@dataclass
class SweepRow:
    """One cell of the grid and what its search found."""

    problem: str
    threshold: float
    seed: int
    solved: bool
    skeleton: str
    fixturing: str
    cost: float | None
    seconds: float
    candidates: int = 0
    stop: str = ""


def parse_thresholds(text: str) -> list[float]:
    """``"inf,0.5,0.3"`` -> ``[inf, 0.5, 0.3]``; raises ValueError naming the bad item."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        try:
            value = float(item)
        except ValueError:
            value = math.nan
        if not value >= 0:
            raise ValueError(f"expected comma-separated numbers >= 0 or inf, got {item!r}")
        out.append(value)
    if not out:
        raise ValueError("expected at least one threshold")
    return out


def run_cell(problem: Problem, threshold: float, seed: int, max_length: int = 7,
             time_limit: float = 300.0, on_cluster: bool = False) -> SweepRow:
    """One search of the grid (the task each Dask worker runs, ``on_cluster``: then
    without a path worker, as the Dask workers already use the cores)."""
    from lgpforce import path_worker
    from lgpforce.search import search

    if on_cluster:
        path_worker.disable()

    start = time.perf_counter()
    result = search(problem, max_length, time_limit, seed, cost_threshold=threshold)
    seconds = time.perf_counter() - start
    plan = result.plan
    cost = None
    fixturing = ""
    if plan is not None:
        fixturing = ", ".join(op["decision"].get("fixturing", "-")
                              for op in plan["forceful_operations"])
        rob = plan.get("robustness") or {}
        raw = rob.get("cost", plan.get("cost"))
        cost = math.inf if raw == "infinity" else (None if raw is None else float(raw))
    return SweepRow(Path(problem.source).stem if problem.source else problem.name, threshold,
                    seed, result.solved, plan["skeleton_text"] if plan else "", fixturing, cost,
                    seconds, result.candidates, result.stop)


def run_sweep(problems: Sequence[str | Path], thresholds: Sequence[float],
              seeds: int | Sequence[int], *, address: str | None = None, workers: int = 1,
              max_length: int = 7, time_limit: float = 300.0,
              say: Callable[[str], None] | None = None) -> list[SweepRow]:
    """Every (problem, threshold, seed) cell, in that nesting order. ``seeds``: a count (seeds
    0..N-1) or the seeds themselves. Raises :class:`~lgpforce.problem.ProblemError` for a bad
    problem file and :class:`SweepError` when the cluster or a task fails."""
    say = say or (lambda _m: None)
    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    if not problems or not thresholds or not seed_list:
        raise SweepError("empty grid: give at least one problem, threshold and seed")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepError(f"workers: expected a positive integer, got {workers!r}")
    loaded = {str(p): load_problem(p) for p in problems}
    cells = [(path, th, seed) for path in loaded for th in thresholds for seed in seed_list]
    if address is None and workers == 1:
        rows = []
        for path, th, seed in cells:
            rows.append(run_cell(loaded[path], th, seed, max_length, time_limit))
            say(_line(rows[-1], len(rows), len(cells)))
        return rows
    return _run_dask(loaded, cells, address, workers, max_length, time_limit, say)


def _run_dask(loaded: dict[str, Problem], cells: list[tuple[str, float, int]],
              address: str | None, workers: int, max_length: int, time_limit: float,
              say: Callable[[str], None]) -> list[SweepRow]:
    import logging

    from distributed import Client, LocalCluster, as_completed

    cluster = None
    try:
        if address is None:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
            client = Client(cluster)
        else:
            client = Client(address, timeout=CONNECT_TIMEOUT)
    except OSError as exc:
        if cluster is not None:
            cluster.close()
        raise SweepError(f"could not reach the Dask scheduler at {address or 'local'}: "
                         f"{exc}") from exc
    try:
        n_workers = len(client.nthreads())
        say(f"sweep: {len(cells)} searches on {n_workers} Dask workers "
            f"({'local cluster' if address is None else address})")
        futures = {}
        for i, (path, th, seed) in enumerate(cells):
            f = client.submit(run_cell, loaded[path], th, seed, max_length, time_limit, True,
                              pure=False, key=f"lgpforce-sweep-{i}-{time.time_ns()}")
            futures[f] = i
        rows: list[SweepRow | None] = [None] * len(cells)
        finished = 0
        for f in as_completed(list(futures)):
            i = futures[f]
            try:
                rows[i] = f.result()
            except Exception as exc:
                path, th, seed = cells[i]
                raise SweepError(f"cell {path} threshold {th:g} seed {seed} failed on the "
                                 f"cluster: {type(exc).__name__}: {exc}") from exc
            finished += 1
            say(_line(rows[i], finished, len(cells)))
        return [r for r in rows if r is not None]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _line(r: SweepRow, k: int, n: int) -> str:
    what = f"{r.fixturing}, cost {_fmt_cost(r.cost)}" if r.solved else f"no plan ({r.stop})"
    return (f"[{k}/{n}] {r.problem} threshold {_fmt_threshold(r.threshold)} seed {r.seed}: "
            f"{what} ({r.seconds:.1f} s)")


def _fmt_threshold(t: float) -> str:
    return "inf" if math.isinf(t) else f"{t:g}"


def _fmt_cost(c: float | None) -> str:
    if c is None:
        return "-"
    return "infinity" if math.isinf(c) else f"{c:.3f}"


def rows_markdown(rows: Sequence[SweepRow], title: str = "") -> str:
    """The rows as a markdown table (plus a title line when given)."""
    lines = [title, ""] if title else []
    lines += ["| problem | threshold | seed | solved | skeleton | fixturing | cost | seconds |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r.problem} | {_fmt_threshold(r.threshold)} | {r.seed} | "
                     f"{'yes' if r.solved else 'no'} | `{r.skeleton}` | {r.fixturing or '-'} | "
                     f"{_fmt_cost(r.cost)} | {r.seconds:.1f} |")
    return "\n".join(lines)


def rows_csv(rows: Sequence[SweepRow]) -> str:
    """The rows as CSV, one column per :class:`SweepRow` field."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, [f.name for f in fields(SweepRow)], lineterminator="\n")
    w.writeheader()
    for r in rows:
        d = asdict(r)
        d["threshold"] = _fmt_threshold(r.threshold)
        d["cost"] = "" if r.cost is None else _fmt_cost(r.cost)
        d["seconds"] = f"{r.seconds:.3f}"
        w.writerow(d)
    return buf.getvalue()


def write_rows(rows: Sequence[SweepRow], out: str | Path, title: str = "") -> Path:
    """Write ``.csv`` as CSV, anything else as markdown."""
    path = Path(out)
    text = rows_csv(rows) if path.suffix.lower() == ".csv" else rows_markdown(rows, title) + "\n"
    return write_text(path, text)


def describe_run(workers: int, address: str | None, seconds: float, cells: int) -> str:
    """One line on how a sweep ran (engine, workers, machine, wall time)."""
    where = (f"Dask cluster at {address}" if address else
             "serially in one process" if workers == 1 else
             f"a local Dask cluster of {workers} worker processes")
    return (f"{cells} searches {where} on {platform.machine()} / {os.cpu_count()} cores / "
            f"Python {platform.python_version()}: {seconds:.1f} s wall time.")


__all__ = ["SweepError", "SweepRow", "describe_run", "parse_thresholds", "rows_csv",
           "rows_markdown", "run_cell", "run_sweep", "write_rows"]
