"""Benchmarks (``lgpforce bench``): timings are measured here, never asserted in tests.

``lgpforce bench skeletons [--repeat N] [--out docs/benchmarks.md]`` solves every hand-written
strategy of the reference paper ``N`` times and reports the median wall time of a whole
``solve_skeleton`` call (compile, warm start, Ipopt, certificate, verification) and the NLP size.
"""

from __future__ import annotations

import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lgpforce.nlp import SolveOptions
from lgpforce.path import compile_program
from lgpforce.planner import PHASES, clear_programs, solve_skeleton
from lgpforce.problem import load_problem

#: (problem file, skeleton file, expected verdict) of every paper strategy with a skeleton.
SKELETON_CASES: list[tuple[str, str, bool]] = [
    ("bottle_fixturing_two_arms.yaml", "bottle_second_arm.txt", True),
    ("bottle_fixturing_two_arms.yaml", "bottle_table.txt", False),
    ("bottle_fixturing_high_friction_table.yaml", "bottle_table.txt", True),
    ("bottle_fixturing_one_arm.yaml", "bottle_red_mat.txt", True),
    ("bottle_fixturing_one_arm.yaml", "bottle_vise.txt", True),
    ("bottle_pushtwist_mat.yaml", "bottle_grasp.txt", True),
    ("bottle_pushtwist_mat.yaml", "bottle_palm.txt", True),
    ("bottle_pushtwist_mat.yaml", "bottle_fingertips.txt", False),
    ("bottle_pushtwist_mat_tool.yaml", "bottle_pusher.txt", True),
    ("bottle_robust_surfaces.yaml", "bottle_red_mat_palm.txt", True),
    ("nut_fingers.yaml", "nut_fingers.txt", True),
    ("nut_weight_spanner.yaml", "nut_weight_spanner.txt", True),
    ("nut_second_arm.yaml", "nut_second_arm_spanner.txt", True),
    ("cutting_vise_block.yaml", "cutting_vise_side.txt", True),
    ("cutting_knife_top_soft.yaml", "cutting_top.txt", True),
    ("cutting_knife_top_hard.yaml", "cutting_top.txt", False),
]


def _cold() -> None:
    """Forget what a solve may reuse from an earlier identical one in this process: built
    programs, memoised IK guesses and path results (the path level's built solvers stay, as
    in any long-running process)."""
    from lgpforce import ik, path

    clear_programs()
    ik._SOLVED.clear()
    path._PLANNED.clear()


@dataclass
class SkeletonRow:
    problem: str
    skeleton: str
    actions: int
    verdict: str
    expected: bool
    median_s: float  # cold: a fresh compile and build (the program cache cleared)
    min_s: float
    variables: int
    constraints: int
    iterations: int
    reason: str
    warm_s: float = 0.0  # the same skeleton again, its built program reused
    phases: dict[str, float] | None = None  # of the last cold run


def bench_skeletons(root: Path, repeat: int = 3, progress: bool = True) -> list[SkeletonRow]:
    """Solve every case ``repeat`` times (seed 0); one row per case."""
    compile_program()  # the path program's compiled Jacobian in the cache before any run
    compile_programs([(f"{p} / {sk}", lambda p=p, sk=sk: solve_skeleton(
        load_problem(root / "problems" / p), str(root / "skeletons" / sk), SolveOptions(seed=0)))
        for p, sk, _ in SKELETON_CASES], progress)
    rows = []
    for problem_file, skeleton_file, expected in SKELETON_CASES:
        problem = load_problem(root / "problems" / problem_file)
        skeleton = str(root / "skeletons" / skeleton_file)
        times, warm, result = [], [], None
        for _ in range(repeat):
            _cold()
            start = time.perf_counter()
            result = solve_skeleton(problem, skeleton, SolveOptions(seed=0))
            times.append(time.perf_counter() - start)
            phases = dict(result.plan.get("timing", {}).get("phases", {}))
            start = time.perf_counter()
            solve_skeleton(problem, skeleton, SolveOptions(seed=0))
            warm.append(time.perf_counter() - start)
        assert result is not None
        solve = result.solve
        row = SkeletonRow(
            problem_file.removesuffix(".yaml"), skeleton_file.removesuffix(".txt"),
            len(result.plan.get("skeleton", [])) or skeleton_text_len(skeleton),
            "solved" if result.solved else "infeasible", expected, statistics.median(times),
            min(times), solve.n_variables if solve else 0, solve.n_constraints if solve else 0,
            solve.iterations if solve else 0, "" if result.solved else result.reasons[0],
            statistics.median(warm), phases)
        rows.append(row)
        if progress:
            mark = "" if (row.verdict == "solved") == expected else "  (UNEXPECTED)"
            print(f"{row.problem:38s} {row.skeleton:24s} {row.verdict:10s} "
                  f"{row.median_s:6.2f} s  {row.variables:3d} vars {row.constraints:4d} cons"
                  f"{mark}", flush=True)
    return rows


def compile_programs(runs: list[tuple[str, Any]], progress: bool = True) -> None:
    """Run each ``(label, run)`` once with ``LGPFORCE_JIT=wait``: every keyframe program and
    closure the runs build compiled into the cache first (``lgpforce.jit``, once per machine;
    nothing to do when it holds them), so that no timed run pays or misses a compilation."""
    import os

    if not _compiling():
        return
    before = os.environ.get("LGPFORCE_JIT")
    os.environ["LGPFORCE_JIT"] = "wait"
    try:
        for label, run in runs:
            _cold()
            start = time.perf_counter()
            run()
            if progress and time.perf_counter() - start > 5.0:
                print(f"compiled the programs of {label} in {time.perf_counter() - start:.0f} s "
                      "(once per machine)", flush=True)
    finally:
        if before is None:
            os.environ.pop("LGPFORCE_JIT", None)
        else:
            os.environ["LGPFORCE_JIT"] = before


def _compiling() -> bool:
    """Whether programs are compiled here (``lgpforce.jit``: not switched off, a compiler
    found): what the benchmarks' compile-first runs are for."""
    from lgpforce import jit

    return jit.mode() != "off" and jit.compiler() is not None


def skeleton_text_len(path: str) -> int:
    from lgpforce.skeleton import load_skeleton

    return len(load_skeleton(path))


def skeleton_table(rows: list[SkeletonRow], repeat: int) -> str:
    """Markdown table of :func:`bench_skeletons` rows."""
    lines = [f"Measured on {platform.machine()} / Python {platform.python_version()}, "
             f"median of {repeat} runs of `solve_skeleton` (compile + build + warm start + "
             "Ipopt + certificate + verification + Monte Carlo + path level, seed 0). "
             "*Cold*: the program and prefix caches cleared, everything compiled and "
             "built; *warm*: the same skeleton solved again in the same process, as another "
             "seed of a sweep would be: its built program reused, its result too where the "
             "solve drew nothing from its seed (a solve that ran seeded restarts, like the "
             "fingertips', runs again), and its path results. "
             "The phase columns split the last cold run.", "",
             "| problem | skeleton | actions | verdict | cold s | warm s | compile | build | "
             "solve | verify + MC | paths | variables | constraints | Ipopt iterations |",
             "|" + " --- |" * 14]
    for r in rows:
        expected = (r.verdict == "solved") == r.expected
        verdict = r.verdict if expected else f"**{r.verdict}** (unexpected)"
        ph = r.phases or {}
        check = ph.get("verify", 0.0) + ph.get("monte_carlo", 0.0) + ph.get("certificate", 0.0)
        lines.append(f"| {r.problem} | {r.skeleton} | {r.actions} | {verdict} | "
                     f"{r.median_s:.2f} | {r.warm_s:.2f} | {ph.get('compile', 0.0):.2f} | "
                     f"{ph.get('build', 0.0):.2f} | {ph.get('solve', 0.0):.2f} | {check:.2f} | "
                     f"{ph.get('paths', 0.0):.2f} | "
                     f"{r.variables} | {r.constraints} | {r.iterations} |")
    solved = [r.median_s for r in rows if r.verdict == "solved"]
    failed = [r.median_s for r in rows if r.verdict != "solved"]
    lines.append("")
    total = {k: sum((r.phases or {}).get(k, 0.0) for r in rows)
             for k in ("compile", "build", "solve", "certificate", "verify", "monte_carlo",
                       "paths")}
    whole = sum(total.values()) or 1.0
    lines.append("Where the cold time goes, over all cases: " + ", ".join(
        f"{k.replace('_', ' ')} {100 * v / whole:.0f}%" for k, v in total.items()) + ".")
    lines.append(f"Warm median: {statistics.median(r.warm_s for r in rows):.2f} s.")
    lines.append("")
    if solved:
        lines.append(f"Median over solved skeletons: {statistics.median(solved):.2f} s; "
                     f"over infeasible ones: {statistics.median(failed):.2f} s."
                     if failed else f"Median over solved skeletons: "
                     f"{statistics.median(solved):.2f} s.")
    return "\n".join(lines)


#: The reference paper's planning times (Table "ablation": PDDLStream, another machine), s.
PAPER_TIMES = {
    "bottle_fixturing_high_friction_table": ("Surface(Table)*", 4, "177 (51)"),
    "bottle_fixturing_two_arms": ("Robot Grasp", 6, "60 (9.4)"),
    "bottle_fixturing_one_arm": ("Surface(Mat)** / Vise grasp**", "8 / 9", "142 (73) / 95 (35)"),
    "bottle_pushtwist_mat": ("Grasp / Palm / Fingertip*", 4, "37 (1.8) / 25 (3.1) / 63 (35)"),
    "bottle_pushtwist_mat_tool": ("Pusher Tool**", 8, "40 (5.1)"),
}


@dataclass
class SearchRow:
    problem: str
    skeleton: str
    actions: int
    tried: int
    candidates: int
    median_s: float
    min_s: float
    fixturing: str
    phases: dict[str, float] | None = None  # of the last run (SearchResult.phases)


def calibration_seconds() -> float:
    """Wall time of 10^7 pure-Python additions at module level (the same loop as
    ``python -c 'exec("s=0\\nfor i in range(10**7): s+=i")'``): how fast this machine runs
    right now (1.9-2.0 s on this project's machine with nothing else running, 2026-12-15; a
    shared machine slows it further), so that tables measured at different times can be
    compared."""
    start = time.perf_counter()
    exec("s = 0\nfor i in range(10**7): s += i", {})  # globals, as the documented command
    return time.perf_counter() - start


def _machine(calibration: tuple[float, float] | None) -> str:
    """The sentence of a table's header on the machine's speed during the runs."""
    if calibration is None:
        return ""
    return (f" The calibration loop (10^7 pure-Python additions, "
            f"`lgpforce.bench.calibration_seconds`) took {calibration[0]:.2f} s before and "
            f"{calibration[1]:.2f} s after the runs (lower is faster: compare tables taken "
            f"at similar values).")


def bench_search(root: Path, repeat: int = 5, max_length: int = 7,
                 progress: bool = True) -> list[SearchRow]:
    """Run the search on every problem file ``repeat`` times; one row per problem."""
    from lgpforce.search import search

    compile_program()
    compile_programs([(path.stem, lambda path=path: search(load_problem(path), max_length,
                                                           time_limit=600.0))
                      for path in sorted((root / "problems").glob("*.yaml"))], progress)
    rows = []
    for path in sorted((root / "problems").glob("*.yaml")):
        problem = load_problem(path)
        times, result = [], None
        for _ in range(repeat):
            _cold()  # every candidate compiled and built afresh
            start = time.perf_counter()
            result = search(problem, max_length, time_limit=600.0)
            times.append(time.perf_counter() - start)
        assert result is not None
        plan = result.plan
        row = SearchRow(
            path.stem, plan["skeleton_text"] if plan else f"no plan: {result.stop}",
            len(plan["skeleton"]) if plan else 0, len(result.attempts), result.candidates,
            statistics.median(times), min(times),
            ", ".join(sorted({op["decision"]["fixturing"]
                              for op in plan["forceful_operations"]})) if plan else "-",
            dict(result.phases or {}))
        rows.append(row)
        if progress:
            print(f"{row.problem:38s} {row.median_s:7.1f} s  {row.tried:3d} tried  "
                  f"{row.skeleton}", flush=True)
    return rows


def search_table(rows: list[SearchRow], repeat: int, max_length: int,
                 calibration: tuple[float, float] | None = None) -> str:
    """Markdown tables of :func:`bench_search` rows: the strategies beside the paper's
    published times, then the profile (seconds per phase of each problem's last run);
    ``calibration``: :func:`calibration_seconds` before and after the runs."""
    machine = _machine(calibration)
    lines = [f"`lgpforce bench search --repeat {repeat}` (max length {max_length}), measured on "
             f"{platform.machine()} / Python {platform.python_version()}: median and minimum of "
             f"{repeat} runs of the whole search (enumeration, bounds, NLPs, certificate, "
             "verification), each cold (built programs and memoised results cleared) in one "
             "process. The paper's column is PDDLStream on another machine (mean (SE) "
             f"over five runs, its step counts include move actions).{machine}", "",
             "| problem | strategy found | actions | skeletons evaluated / enumerated | "
             "fixturing | median s | min s | paper: strategy, steps, s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        paper = PAPER_TIMES.get(r.problem)
        ref = f"{paper[0]}, {paper[1]}, {paper[2]}" if paper else "-"
        lines.append(f"| {r.problem} | `{r.skeleton}` | {r.actions} | {r.tried} / "
                     f"{r.candidates} | {r.fixturing} | {r.median_s:.1f} | {r.min_s:.1f} | "
                     f"{ref} |")
    times = [r.median_s for r in rows]
    lines += ["", f"Median over problems: {statistics.median(times):.2f} s; "
              f"{sum(t < 1.0 for t in times)} of {len(rows)} under 1 s; slowest "
              f"{max(times):.1f} s."]
    return "\n".join(lines + ["", profile_table(rows)])


def profile_table(rows: list[SearchRow]) -> str:
    """Where each search's time goes: seconds per phase of its last run
    (:attr:`lgpforce.search.SearchResult.phases`), and each phase's share of them all."""
    names = [n.replace("_", " ") for n in PHASES]
    lines = ["Profile: wall seconds per phase of each problem's last run, summed over its "
             "skeleton solves (`SearchResult.phases`; *search* is the rest: enumeration and "
             "the caches). The path level runs partly in the path worker process, so its "
             "column is the time the search waited for it.", "",
             "| problem | " + " | ".join(names) + " | total s |",
             "|" + " --- |" * (len(names) + 2)]
    totals = dict.fromkeys(PHASES, 0.0)
    for r in rows:
        ph = r.phases or {}
        for n in PHASES:
            totals[n] += ph.get(n, 0.0)
        lines.append(f"| {r.problem} | " + " | ".join(f"{ph.get(n, 0.0):.2f}"
                                                      for n in PHASES)
                     + f" | {sum(ph.values()):.2f} |")
    whole = sum(totals.values()) or 1.0
    lines.append("| **all** | " + " | ".join(f"{totals[n]:.2f} ({100 * totals[n] / whole:.0f}%)"
                                            for n in PHASES) + f" | {whole:.2f} |")
    return "\n".join(lines)


class AgainstError(ValueError):
    """``--against`` does not name a checkout of lgpforce."""


@dataclass
class CompareRow:
    """One problem file searched by two versions of lgpforce, each in fresh processes."""

    problem: str
    skeleton: str  # found by this version
    same_plan: bool  # the other version found the same skeleton
    search_then: float  # median seconds of the search (as the process reports it)
    search_now: float
    process_then: float  # median wall seconds of the whole `lgpforce solve` process
    process_now: float


def _checkout(path: Path) -> Path:
    """``path`` resolved, if it is a checkout of lgpforce (raises :class:`AgainstError`)."""
    path = Path(path).resolve()
    if not (path / "lgpforce" / "__init__.py").is_file():
        raise AgainstError(f"--against {path}: expected a checkout of lgpforce (a "
                           "directory with lgpforce/__init__.py), e.g. `git worktree add "
                           "/tmp/prev v0.2`")
    return path


def measured_checkout(root: Path) -> tuple[Path, str | None]:
    """The lgpforce checkout this process imports, which is what every benchmark measures as
    *now*, and a warning when it is not the repository ``root`` the problems come from (an
    editable install of another clone, say); None when it is."""
    import lgpforce

    here = Path(lgpforce.__file__).resolve().parents[1]
    root = Path(root).resolve()
    if here == root:
        return here, None
    return here, (f"warning: the lgpforce this command runs (and measures as *now*) is the one "
                  f"at {here}, not the checkout at {root} the problems come from; to measure "
                  f"that one: pip install -e {root} (or PYTHONPATH={root})")


def byte_compile(package_root: Path) -> None:
    """Write the ``.pyc`` files of ``package_root/lgpforce`` (``python -m compileall``), so
    that neither side of a comparison compiles its modules from source in every fresh process
    (which a Python started with ``PYTHONDONTWRITEBYTECODE`` does, about 0.2 s here, and an
    installed package does not)."""
    import subprocess
    import sys

    command = [sys.executable, "-m", "compileall", "-q", str(package_root / "lgpforce")]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise AgainstError(f"{package_root}: byte-compiling lgpforce failed: "
                           f"{(proc.stdout + proc.stderr).strip()[-500:]}")


def _solve_in_process(package_root: Path, problem: Path, max_length: int,
                      timeout: float, **env_: str) -> tuple[dict, float]:
    """``python -m lgpforce solve PROBLEM --json`` with ``package_root`` first on the path
    (``env_``: more environment): the JSON line it prints and its wall time."""
    import json
    import subprocess
    import sys

    from lgpforce.cli import started_environment

    # as a user starts it: each checkout's command sets its own defaults
    env = started_environment() | {"PYTHONPATH": str(package_root)} | env_
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "lgpforce", "solve", str(problem), "--json",
                           "--max-length", str(max_length)], env=env, capture_output=True,
                          text=True, timeout=timeout, cwd=package_root)
    wall = time.perf_counter() - start
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode not in (0, 1) or not lines:
        raise AgainstError(f"{package_root}: `lgpforce solve {problem.name}` exited "
                           f"{proc.returncode}: {proc.stderr.strip()[-500:]}")
    return json.loads(lines[-1]), wall


def bench_against(root: Path, against: Path, repeat: int = 3, max_length: int = 7,
                  progress: bool = True, timeout: float = 900.0) -> list[CompareRow]:
    """Every problem file of ``root`` searched by the lgpforce checkout at ``against`` and by
    this one, alternately, each run a fresh ``lgpforce solve`` process (imports, mesh loading
    and solver builds included), after an untimed warm-up run of each (which stores what a
    checkout keeps from one run to the next: its compiled skeletons); medians of ``repeat``
    runs."""
    against = _checkout(against)
    here, _warning = measured_checkout(root)
    for package in (against, here):
        byte_compile(package)
    compile_program()  # (a previous release without lgpforce.jit ignores the cache entry)
    if _compiling():  # this version's programs compiled first where the cache lacks them
        if progress:
            print("compiling this version's keyframe programs where the cache lacks them "
                  "(once per machine)", flush=True)
        for path in sorted((root / "problems").glob("*.yaml")):
            _solve_in_process(here, path.resolve(), max_length, timeout, LGPFORCE_JIT="wait")
    rows = []
    for path in sorted((root / "problems").glob("*.yaml")):
        runs: dict[str, list[tuple[dict, float]]] = {"then": [], "now": []}
        for package in (against, here):  # untimed: what a checkout stores on a first run
            _solve_in_process(package, path.resolve(), max_length, timeout)
        for _ in range(repeat):
            for label, package in (("then", against), ("now", here)):
                runs[label].append(_solve_in_process(package, path.resolve(), max_length,
                                                     timeout))
        now, then = runs["now"][-1][0], runs["then"][-1][0]
        row = CompareRow(
            path.stem, now.get("skeleton") or f"no plan: {now.get('stop', '')}",
            now.get("skeleton") == then.get("skeleton"),
            statistics.median(d["seconds"] for d, _ in runs["then"]),
            statistics.median(d["seconds"] for d, _ in runs["now"]),
            statistics.median(w for _, w in runs["then"]),
            statistics.median(w for _, w in runs["now"]))
        rows.append(row)
        if progress:
            print(f"{row.problem:38s} search {row.search_then:6.1f} -> {row.search_now:6.1f} s"
                  f"  process {row.process_then:6.1f} -> {row.process_now:6.1f} s"
                  f"{'' if row.same_plan else '  (different plan)'}", flush=True)
    return rows


def against_table(rows: list[CompareRow], repeat: int, max_length: int, against: Path,
                  calibration: tuple[float, float] | None = None) -> str:
    """Markdown table of :func:`bench_against` rows (``calibration``: as
    :func:`search_table`'s)."""
    lines = [f"`lgpforce bench search --against {against} --repeat {repeat}` (max length "
             f"{max_length}), measured on {platform.machine()} / Python "
             f"{platform.python_version()}: every problem file solved by the previous "
             "release (*then*) and this version (*now*), alternately, each run a fresh "
             "`lgpforce solve --json` process (both checkouts byte-compiled first, each "
             f"problem first solved once untimed by each); medians of {repeat} runs. "
             "*search*: the search's own time (enumeration, bounds, NLPs, certificate, "
             "verification, paths); *process*: the whole command (imports, mesh loading, "
             "solver builds, writing)." + _machine(calibration), "",
             "| problem | plan found now | same as then | search then s | search now s | "
             "speed-up | process then s | process now s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r.problem} | `{r.skeleton}` | {'yes' if r.same_plan else '**no**'} "
                     f"| {r.search_then:.2f} | {r.search_now:.2f} | "
                     f"×{r.search_then / max(r.search_now, 1e-9):.1f} | {r.process_then:.1f} | "
                     f"{r.process_now:.1f} |")
    med = {k: statistics.median(getattr(r, k) for r in rows)
           for k in ("search_then", "search_now", "process_then", "process_now")}
    under = sum(r.search_now < 1.0 for r in rows)
    lines += ["", f"Median over problems: search {med['search_then']:.2f} s then, "
              f"{med['search_now']:.2f} s now; process {med['process_then']:.1f} s then, "
              f"{med['process_now']:.1f} s now. Searches under 1 s now: {under} of "
              f"{len(rows)}; slowest now {max(r.search_now for r in rows):.1f} s."]
    return "\n".join(lines)


#: Skeletons the previous release rejected only after the whole NLP: (problem, skeleton file
#: under skeletons/ or skeleton text).
BOUND_CASES: list[tuple[str, str]] = [
    ("bottle_fixturing_two_arms", "bottle_table.txt"),
    ("bottle_pushtwist_mat", "bottle_fingertips.txt"),
    ("nut_second_arm", "hand_twist left nut bolt top"),
    ("nut_second_arm", "pick left spanner top; tool_twist left spanner nut bolt"),
    ("nut_second_arm", "pick right beam top; hand_twist left nut bolt top"),
    ("nut_second_arm", "pick left beam top; pick right spanner top; "
                       "tool_twist right spanner nut bolt"),  # the reach bound
    ("nut_three_weights", "pick left weight_heavy side; place left weight_heavy beam; "
                          "hand_twist left nut bolt top"),
    ("cutting_vise_block", "pick left knife side; slice_cut left knife cucumber"),
    ("cutting_knife_top_hard", "cutting_top.txt"),
]

#: The timing loop of :func:`bench_bound`, run in a fresh process against either checkout: only
#: the public API that both releases have (load_problem, solve_skeleton, the program cache).
_BOUND_LOOP = """
import json, statistics, sys, time
from pathlib import Path
from lgpforce import load_problem, solve_skeleton
from lgpforce import planner
root, repeat, cases = Path(sys.argv[1]), int(sys.argv[2]), json.loads(sys.argv[3])
solve_skeleton(load_problem(root / "problems" / "nut_fingers.yaml"),
               "hand_twist left nut bolt top")  # first-use costs out of the way
for problem, skeleton in cases:
    p = load_problem(root / "problems" / f"{problem}.yaml")
    sk = str(root / "skeletons" / skeleton) if skeleton.endswith(".txt") else skeleton
    times = []
    for _ in range(repeat):
        planner._PROGRAMS.clear()
        if hasattr(planner, "_PREFIXES"):  # compiled prefixes (since 2026-12-13)
            planner._PREFIXES.clear()
        if hasattr(planner, "_LEAN_PROGRAMS"):  # the bounds' lean compiles (2026-12-14)
            planner._LEAN_PROGRAMS.clear()
        start = time.perf_counter()
        result = solve_skeleton(p, sk)
        times.append(time.perf_counter() - start)
    print(json.dumps({"median": statistics.median(times), "solved": result.solved,
                      "reason": result.reasons[0] if result.reasons else ""}), flush=True)
"""


@dataclass
class BoundRow:
    problem: str
    skeleton: str
    now_s: float
    reason: str
    then_s: float | None = None


def bench_bound(root: Path, repeat: int = 3, against: Path | None = None) -> list[BoundRow]:
    """Every :data:`BOUND_CASES` skeleton solved cold (median of ``repeat``) by this checkout
    and, with ``against``, by that one, each in one fresh process."""
    import json
    import subprocess
    import sys

    from lgpforce.cli import started_environment

    def run(package: Path, repeat: int = repeat, **env_: str) -> list[dict]:
        proc = subprocess.run([sys.executable, "-c", _BOUND_LOOP, str(root.resolve()),
                               str(repeat), json.dumps(BOUND_CASES)], capture_output=True,
                              text=True,
                              env=started_environment() | {"PYTHONPATH": str(package)} | env_,
                              cwd=package, timeout=1800)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
        if proc.returncode != 0 or len(lines) != len(BOUND_CASES):
            raise AgainstError(f"{package}: the bound benchmark failed: "
                               f"{proc.stderr.strip()[-500:]}")
        return [json.loads(ln) for ln in lines]

    here, _warning = measured_checkout(root)
    then = None
    if against is not None:
        against = _checkout(against)
        for package in (against, here):
            byte_compile(package)
        then = run(against)
    if _compiling():
        run(here, 1, LGPFORCE_JIT="wait")  # its closures compiled first (lgpforce.jit)
    now = run(here)
    return [BoundRow(p, sk, n["median"], n["reason"], t["median"] if then else None)
            for (p, sk), n, t in zip(BOUND_CASES, now, then or now, strict=True)]


def bound_table(rows: list[BoundRow], repeat: int, against: Path | None) -> str:
    """Markdown table of :func:`bench_bound` rows."""
    cmd = f"lgpforce bench bound --repeat {repeat}" + (f" --against {against}" if against
                                                        else "")
    lines = [f"`{cmd}`, measured on {platform.machine()} / Python "
             f"{platform.python_version()}: each skeleton solved cold (program cache cleared), "
             f"median of {repeat}, one fresh process per checkout after a warm-up solve.", ""]
    if against:
        lines += ["| problem | skeleton | then s | now s | speed-up | reason now |",
                  "| --- | --- | --- | --- | --- | --- |"]
    else:
        lines += ["| problem | skeleton | s | reason |", "| --- | --- | --- | --- |"]
    for r in rows:
        reason = r.reason if len(r.reason) <= 110 else r.reason[:110] + "…"
        if r.then_s is not None:
            lines.append(f"| {r.problem} | `{r.skeleton}` | {r.then_s:.2f} | {r.now_s:.2f} | "
                         f"×{r.then_s / max(r.now_s, 1e-9):.1f} | {reason} |")
        else:
            lines.append(f"| {r.problem} | `{r.skeleton}` | {r.now_s:.2f} | {reason} |")
    return "\n".join(lines)
