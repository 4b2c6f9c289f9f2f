"""`lgpforce bench search --against DIR`: another checkout side by side, fresh processes."""

from __future__ import annotations

import shutil
from pathlib import Path

from lgpforce.bench import against_table, bench_against
from lgpforce.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_against_runs_both_checkouts_in_fresh_processes(tmp_path: Path) -> None:
    (tmp_path / "problems").mkdir()
    (tmp_path / "skeletons").mkdir()
    shutil.copy(ROOT / "problems" / "nut_fingers.yaml", tmp_path / "problems")
    rows = bench_against(tmp_path, ROOT, repeat=1, progress=False)
    assert [r.problem for r in rows] == ["nut_fingers"]
    row = rows[0]
    # the same code on both sides finds the same plan; a fresh process costs more than
    # its search (imports, model loading)
    assert row.same_plan and row.skeleton == "hand_twist left nut bolt top"
    assert 0 < row.search_now < row.process_now and 0 < row.search_then < row.process_then
    table = against_table(rows, 1, 7, ROOT)
    assert "| nut_fingers | `hand_twist left nut bolt top` | yes |" in table


def test_against_rejects_a_directory_without_lgpforce(tmp_path: Path, capsys) -> None:
    assert main(["bench", "search", "--against", str(tmp_path), "--root", str(ROOT)]) == 2
    assert "expected a checkout of lgpforce" in capsys.readouterr().err


def test_bound_cases_are_rejected_by_the_stability_or_reach_bound() -> None:
    from lgpforce.bench import bench_bound, bound_table

    rows = bench_bound(ROOT, repeat=1)
    by_skeleton = {r.skeleton: r for r in rows}
    # the fingertip push-twist fails in the arm's torques, which only the whole NLP sees
    assert "stability bound" not in by_skeleton["bottle_fingertips.txt"].reason
    # the right arm cannot stretch to the spanner
    reach = "pick left beam top; pick right spanner top; tool_twist right spanner nut bolt"
    assert "right hand at top grasp on spanner (reach bound" in by_skeleton[reach].reason
    assert all("stability bound" in r.reason for r in rows
               if r.skeleton not in ("bottle_fingertips.txt", reach)), [r.reason for r in rows]
    assert "| nut_second_arm | `hand_twist left nut bolt top` |" in bound_table(rows, 1, None)


def test_profile_table_totals_each_phase_over_the_problems() -> None:
    from lgpforce.bench import SearchRow, profile_table

    rows = [SearchRow("a", "x", 1, 1, 1, 4.0, 4.0, "-", {"compile": 1.0, "solve": 3.0}),
            SearchRow("b", "y", 1, 1, 1, 6.0, 6.0, "-", {"compile": 1.0, "paths": 5.0})]
    table = profile_table(rows)
    # compile, build, bound, solve, certificate, verify, monte carlo, paths, search
    assert ("| **all** | 2.00 (20%) | 0.00 (0%) | 0.00 (0%) | 3.00 (30%) | 0.00 (0%) | "
            "0.00 (0%) | 0.00 (0%) | 5.00 (50%) | 0.00 (0%) | 10.00 |") in table
    assert "| b | 1.00 | 0.00 | 0.00 | 0.00 | 0.00 | 0.00 | 0.00 | 5.00 | 0.00 | 6.00 |" in table


def test_both_checkouts_are_byte_compiled_before_a_comparison(tmp_path: Path) -> None:
    """``byte_compile`` writes every module's ``.pyc`` (neither side then compiles sources in
    each fresh process, as Python does under ``PYTHONDONTWRITEBYTECODE``); a checkout whose
    modules do not compile is refused with the error."""
    import importlib.util

    import pytest

    from lgpforce.bench import AgainstError, byte_compile

    package = tmp_path / "lgpforce"
    package.mkdir()
    (package / "__init__.py").write_text("X = 1\n")
    (package / "solver.py").write_text("def f():\n    return 2\n")
    byte_compile(tmp_path)
    for name in ("__init__.py", "solver.py"):
        assert Path(importlib.util.cache_from_source(str(package / name))).is_file()
    (package / "broken.py").write_text("def f(:\n")
    with pytest.raises(AgainstError, match="byte-compiling lgpforce failed"):
        byte_compile(tmp_path)


def test_a_benchmark_says_when_it_measures_another_checkout(tmp_path: Path, capsys) -> None:
    """Every benchmark measures the lgpforce this process imports as *now*: from this
    repository nothing is said; given another repository root (its problems), the command
    warns which checkout it measures and how to measure the other."""
    from lgpforce.bench import measured_checkout

    here, warning = measured_checkout(ROOT)
    assert here == ROOT and warning is None
    (tmp_path / "problems").mkdir()
    (tmp_path / "skeletons").mkdir()
    here, warning = measured_checkout(tmp_path)
    assert here == ROOT
    assert warning is not None and str(ROOT) in warning and str(tmp_path.resolve()) in warning
    shutil.copy(ROOT / "problems" / "nut_fingers.yaml", tmp_path / "problems")
    assert main(["bench", "search", "--root", str(tmp_path), "--quiet", "--repeat", "1"]) == 0
    captured = capsys.readouterr()
    assert "warning: the lgpforce this command runs" in captured.err
    assert f"pip install -e {tmp_path.resolve()}" in captured.err
    assert "| nut_fingers | `hand_twist left nut bolt top` |" in captured.out


def test_a_benchmark_without_its_problem_files_is_a_clean_error(tmp_path: Path,
                                                                capsys) -> None:
    """A root with no problem files (search) or without the files a suite's cases name
    (skeletons, robust, bound) exits 2 with the reason, no traceback."""
    (tmp_path / "problems").mkdir()
    (tmp_path / "skeletons").mkdir()
    assert main(["bench", "search", "--root", str(tmp_path), "--quiet"]) == 2
    assert "no problem files in" in capsys.readouterr().err
    for suite in ("skeletons", "robust"):
        assert main(["bench", suite, "--root", str(tmp_path), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "error:" in err and "file not found" in err and "Traceback" not in err
    assert main(["bench", "bound", "--root", str(tmp_path), "--quiet"]) == 2
    assert "the bound's cases need" in capsys.readouterr().err
