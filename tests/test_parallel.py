"""Parallel search (``search(..., workers=N)``, ``lgpforce solve --workers N``) and Dask sweeps
(``lgpforce bench sweep``) give the serial answers; failures surface as clean errors.

The problem: ``bottle_robust_surfaces.yaml`` at cost threshold 0.3 (max length 5). The first
three candidates fail (the palm on the low-friction table costs 1.08 > 0.3: pose bound, then
pruned by the cached prefix verdict), the fourth (the blue mat) is accepted.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
import os
from pathlib import Path

import pytest

from lgpforce import sweep
from lgpforce.cli import main
from lgpforce.parallel import WorkerError
from lgpforce.problem import Problem, load_problem
from lgpforce.search import search
from lgpforce.sweep import SweepError, run_sweep

ROOT = Path(__file__).resolve().parents[1]
SURFACES = ROOT / "problems" / "bottle_robust_surfaces.yaml"
THRESHOLD = 0.3
LENGTH = 5


def _attempts(result) -> list[tuple]:
    return [(a.skeleton, a.bound, a.solved, a.reason, a.cost, a.margin) for a in result.attempts]


def _fixturing(plan: dict) -> list[str]:
    return [op["decision"]["fixturing"] for op in plan["forceful_operations"]]


@pytest.fixture(scope="module")
def surfaces() -> Problem:
    return load_problem(SURFACES)


@pytest.fixture(scope="module")
def serial(surfaces):
    lines: list[str] = []
    result = search(surfaces, max_length=LENGTH, seed=0, cost_threshold=THRESHOLD,
                    progress=lines.append)
    return result, lines


def test_two_workers_find_the_serial_plan(surfaces, serial):
    ref, ref_lines = serial
    lines: list[str] = []
    par = search(surfaces, max_length=LENGTH, seed=0, cost_threshold=THRESHOLD, workers=2,
                 progress=lines.append)
    # the case is the intended one: failures first, then a later candidate is accepted
    assert ref.solved and len(ref.attempts) >= 2
    assert not any(a.solved for a in ref.attempts[:-1])
    assert par.solved
    assert par.plan["skeleton_text"] == ref.plan["skeleton_text"]
    assert _fixturing(par.plan) == _fixturing(ref.plan) == ["surface on blue_mat"]
    assert par.plan["robustness"]["cost"] == ref.plan["robustness"]["cost"] <= THRESHOLD
    assert par.plan["keyframes"] == ref.plan["keyframes"]
    # the same attempts (bound, reason, cost, margin of each), candidates and stop
    assert _attempts(par) == _attempts(ref)
    assert (par.candidates, par.stop, par.best_cost) == (ref.candidates, ref.stop, ref.best_cost)
    assert par.counts() == ref.counts()
    # progress: the serial lines (the accepted one differs only in its seconds)
    assert lines[0] == ref_lines[0] + ", 2 worker processes"
    assert lines[1:-1] == ref_lines[1:-1]
    assert lines[-1].split(" (")[0] == ref_lines[-1].split(" (")[0]
    stats = par.plan["search"]["parallel"]
    assert stats["workers"] == 2 and stats["dispatched"] >= 1
    assert not multiprocessing.active_children()  # the pool is gone


class _DiesInWorker(Problem):
    """A problem that kills the process that unpickles it (a worker crash at start-up)."""

    def __reduce__(self):
        return (os._exit, (3,))


def test_worker_crash_is_a_clean_error(surfaces):
    doomed = _DiesInWorker.model_validate(surfaces.model_dump())
    with pytest.raises(WorkerError, match="worker process died while evaluating candidate 1"):
        search(doomed, max_length=LENGTH, seed=0, cost_threshold=THRESHOLD, workers=2)
    assert not multiprocessing.active_children()


@pytest.mark.parametrize("workers", [0, -2, 1.5, True])
def test_bad_worker_count(surfaces, workers):
    with pytest.raises(ValueError, match="workers: expected a positive integer"):
        search(surfaces, max_length=LENGTH, workers=workers)


def test_cli_solve_with_workers(surfaces, capsys):
    ref = search(surfaces, max_length=LENGTH, seed=1)
    code = main(["solve", str(SURFACES), "--max-length", str(LENGTH), "--seed", "1",
                 "--workers", "2", "--json"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0
    assert out["skeleton"] == ref.plan["skeleton_text"]
    assert out["cost"] == ref.plan["cost"]
    assert [t["bound"] for t in out["tried"]] == [a.bound for a in ref.attempts]

    assert main(["solve", str(SURFACES), "--workers", "0"]) == 2
    assert "--workers: expected a positive count, got 0" in capsys.readouterr().err


def test_sweep_on_a_local_dask_cluster_equals_serial():
    from distributed import LocalCluster

    grid = dict(thresholds=[math.inf, THRESHOLD], seeds=2, max_length=LENGTH)
    ref = run_sweep([SURFACES], workers=1, **grid)
    lines: list[str] = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        dask = run_sweep([SURFACES], address=address, say=lines.append, **grid)

    def cells(rows):
        return [(r.problem, r.threshold, r.seed, r.solved, r.skeleton, r.fixturing, r.cost)
                for r in rows]

    assert cells(dask) == cells(ref)
    assert [(r.threshold, r.seed) for r in dask] == [(math.inf, 0), (math.inf, 1),
                                                    (THRESHOLD, 0), (THRESHOLD, 1)]
    assert all(r.solved for r in dask)
    assert {r.fixturing for r in dask if r.threshold == math.inf} == {"surface on table"}
    assert all(r.cost <= THRESHOLD for r in dask if r.threshold == THRESHOLD)
    assert lines[0] == f"sweep: 4 searches on 2 Dask workers ({address})"
    assert len(lines) == 5


def test_cli_sweep_on_its_own_local_cluster(tmp_path, capsys):
    out = tmp_path / "rows.md"
    code = main(["bench", "sweep", "--problems", str(SURFACES), "--thresholds", "inf",
                 "--seeds", "2", "--workers", "2", "--max-length", str(LENGTH), "--out",
                 str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "sweep: 2 searches on 2 Dask workers (local cluster)" in printed
    assert "2 searches a local Dask cluster of 2 worker processes" in printed
    rows = [line for line in out.read_text().splitlines() if line.startswith("| bottle")]
    assert len(rows) == 2 and all("| surface on table |" in r for r in rows)


def test_cli_sweep_writes_rows(tmp_path, capsys):
    out = tmp_path / "rows.csv"
    code = main(["bench", "sweep", "--problems", str(SURFACES), "--thresholds", "inf",
                 "--seeds", "1", "--workers", "1", "--max-length", str(LENGTH), "--out",
                 str(out), "--quiet"])
    assert code == 0
    rows = list(csv.DictReader(out.open()))
    assert [(r["problem"], r["threshold"], r["seed"], r["solved"], r["fixturing"])
            for r in rows] == [("bottle_robust_surfaces", "inf", "0", "True",
                                "surface on table")]
    assert float(rows[0]["cost"]) > 0 and float(rows[0]["seconds"]) > 0
    assert "1 searches serially in one process" in capsys.readouterr().out

    md = tmp_path / "rows.md"
    sweep.write_rows([sweep.SweepRow("p", 0.5, 0, False, "", "", None, 1.0)], md, "title")
    assert md.read_text().splitlines()[0] == "title"
    assert "| p | 0.5 | 0 | no | `` | - | - | 1.0 |" in md.read_text()


@pytest.mark.parametrize("argv, message", [
    (["--thresholds", "inf,abc"], "--thresholds: expected comma-separated numbers"),
    (["--thresholds", "-1"], "--thresholds: expected comma-separated numbers"),
    (["--seeds", "0"], "expected positive counts"),
    (["--workers", "0"], "expected positive counts"),
])
def test_cli_sweep_bad_input(argv, message, capsys):
    assert main(["bench", "sweep", "--problems", str(SURFACES), *argv]) == 2
    assert message in capsys.readouterr().err


def test_cli_sweep_missing_problem_and_unreachable_cluster(tmp_path, capsys, monkeypatch):
    assert main(["bench", "sweep", "--problems", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    assert main(["bench", "sweep"]) == 2
    assert "--problems" in capsys.readouterr().err
    monkeypatch.setattr(sweep, "CONNECT_TIMEOUT", "1s")
    with pytest.raises(SweepError, match="could not reach the Dask scheduler"):
        run_sweep([SURFACES], [math.inf], 1, address="tcp://127.0.0.1:9")


def test_a_replayed_solve_carries_its_infeasible_prefix() -> None:
    """A worker's record of a solve whose bound proved a prefix infeasible carries it, and the
    main process's replay of that record prunes a later candidate with the same prefix
    without any record (as the serial search does)."""
    from lgpforce.nlp import SolveOptions
    from lgpforce.parallel import _Recorder, _Replayer
    from lgpforce.search import evaluate_candidate
    from lgpforce.skeleton import parse_skeleton

    problem = load_problem(ROOT / "problems" / "cutting_vise_block.yaml")
    first = parse_skeleton("pick left cucumber top; place left cucumber vise; close_vise vise "
                           "cucumber; pick left knife side; slice_cut left knife cucumber")
    later = parse_skeleton("pick left cucumber top; place left cucumber vise; pick left knife "
                           "top; close_vise vise cucumber; slice_cut left knife cucumber")
    worker = _Recorder(problem, SolveOptions(), math.inf)
    evaluate_candidate(worker, first, math.inf)
    assert [r.infeasible_prefix for r in worker.records.values()] == [2]
    main_process = _Replayer(problem, SolveOptions(), math.inf)
    attempt, verdict, _best = main_process.replay(first, worker.records, commit=True)
    assert verdict is None and attempt.bound == "sequence"
    pruned, verdict, _best = main_process.replay(later, {}, commit=True)
    assert verdict is None and (pruned.bound, pruned.reason) == ("cache", attempt.reason)


def test_a_workers_record_of_a_pruned_lean_candidate_compiles_nothing_whole() -> None:
    """A worker records what the search reads of a solve; the certificate of a candidate the
    bounds pruned on its lean compile is written only when read, from the whole compile, and
    the search never reads it: recording it must not compile the candidate whole."""
    from lgpforce import load_problem, planner, solve_skeleton
    from lgpforce.parallel import SolveRecord

    problem = load_problem(ROOT / "problems" / "nut_second_arm.yaml")
    planner.clear_programs()
    result = solve_skeleton(problem, "hand_twist left nut bolt top", bound_first=True)
    record = SolveRecord.of(result)
    assert record.plan is None and not planner._PROGRAMS  # nothing compiled whole
    replayed = record.result()
    assert replayed.reasons == result.reasons and not replayed.solved
    assert replayed.solve.infeasible_support == 1
