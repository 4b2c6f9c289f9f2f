"""Command line: ``lgpforce check FILE`` (and, as they land, solve / skeletons / view / bench).

Exit codes: 0 success, 1 no plan within the limits, 2 bad input (file, field, expectation;
never a traceback).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from lgpforce import __version__
from lgpforce.outputs import unwritable, write_text

if TYPE_CHECKING:
    from lgpforce.problem import Problem

EXIT_OK, EXIT_NO_PLAN, EXIT_BAD_INPUT = 0, 1, 2


def _shape_text(obj) -> str:
    s = obj.shape
    if s.type == "cylinder":
        return f"cylinder r={s.radius * 100:.1f} h={s.height * 100:.1f} cm"
    return "box " + "x".join(f"{v * 100:.1f}" for v in s.size) + " cm"


def summarize(problem: Problem) -> str:
    """A one-screen text summary of a problem's scene and task."""
    from lgpforce.problem import shape_height, world_pose

    lines = [f"{problem.name}  (domain {problem.domain}, format {problem.format})"]
    if problem.description:
        lines.append(f"  {problem.description}")
    lines.append(f"robots ({len(problem.robots)}):")
    for r in problem.robots:
        contacts = ", ".join(f"{k} r={c.radius * 100:.1f} cm mu={c.mu}"
                             for k, c in r.contacts.items()) or "none"
        lines.append(f"  {r.name:<8} {r.model} at {_xyz(r.base.xyz)}  grasp "
                     f"N={r.grasp.normal_force} N/pad mu={r.grasp.mu}  contacts: {contacts}")
    lines.append(f"surfaces ({len(problem.surfaces)}):")
    for s in problem.surfaces:
        lines.append(f"  {s.name:<8} {s.kind:<5} top z={s.centre[2]:.3f} m  "
                     f"{s.size[0]:.2f}x{s.size[1]:.2f} m  mu={s.mu}")
    for v in problem.vises:
        lines.append(f"vise {v.name}: at {_xyz(v.centre)}  jaw N={v.jaw.normal_force} N "
                     f"mu={v.jaw.mu}  opening <= {v.max_opening * 100:.0f} cm")
    lines.append(f"objects ({len(problem.objects)}):")
    for o in problem.objects:
        where = (f"on {o.on}" if o.on else f"attached to {o.attached.to}")
        T = world_pose(problem, o.name)
        grasps = "/".join(o.grasps) or "-"
        lines.append(f"  {o.name:<10} {o.kind:<9} {o.mass:6.3f} kg  {_shape_text(o):<28} "
                     f"{where:<18} at {_xyz(T[:3, 3])} top {T[2, 3] + shape_height(o.shape):.3f}"
                     f"  grasps {grasps}")
    lines.append("task:")
    lines.append("  goal: " + "; ".join(problem.task.goal))
    for name, op in problem.task.operations.items():
        lines.append(f"  {name}: wrench {op.wrench} on {op.object}")
    if problem.task.forbid:
        lines.append("  forbidden actions: " + ", ".join(problem.task.forbid))
    u = problem.uncertainty
    lines.append(f"uncertainty: mu +-{u.friction}, wrench x{u.wrench_scale}, frame +-"
                 f"{u.frame_offset_grasp * 1000:.0f} mm (grasps) / "
                 f"{u.frame_offset_other * 1000:.0f} mm (other), {u.samples} samples")
    return "\n".join(lines)


def _xyz(v) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in v) + ")"


def _cmd_check(args: argparse.Namespace) -> int:
    from lgpforce.problem import ProblemError, load_problem

    status = EXIT_OK
    for path in args.files:
        try:
            problem = load_problem(path)
        except ProblemError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = EXIT_BAD_INPUT
            continue
        if args.quiet:
            print(f"{path}: ok")
        else:
            print(summarize(problem))
    return status


def _cmd_solve(args: argparse.Namespace) -> int:
    from lgpforce.nlp import SolveOptions
    from lgpforce.plan import save
    from lgpforce.problem import ProblemError, load_problem
    from lgpforce.search import solve_within
    from lgpforce.skeleton import SkeletonError

    try:
        problem = load_problem(args.file)
    except ProblemError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not args.cost_threshold >= 0:
        print(f"error: --cost-threshold: expected a number >= 0 (or inf), got "
              f"{args.cost_threshold}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.workers < 1:
        print(f"error: --workers: expected a positive count, got {args.workers}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.skeleton is None:
        return _search_and_report(problem, args)
    try:
        result = solve_within(problem, args.skeleton, SolveOptions(seed=args.seed),
                              args.cost_threshold)
    except SkeletonError as exc:
        print(f"error: --skeleton: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.out:
        save(result.plan, args.out)
    _present(result.plan, problem, args)
    if args.json:
        import json

        print(json.dumps({"status": result.plan["status"], "seconds": result.seconds,
                          "skeleton": result.plan.get("skeleton_text"),
                          "cost": result.plan.get("cost"),
                          "reasons": result.reasons, "out": args.out}))
    elif not args.quiet:
        print(result.summary())
        if args.out:
            print(f"plan written to {args.out}")
    return EXIT_OK if result.solved else EXIT_NO_PLAN


def _present(plan: dict, problem: Problem, args: argparse.Namespace) -> None:
    """``--html FILE`` writes the animation; ``--view`` serves it live and waits."""
    if plan.get("status") != "solved" or not (args.html or args.view):
        return
    from lgpforce import viewer

    # ``solve --quiet`` prints nothing and ``--json`` one line on stdout
    quiet = getattr(args, "quiet", False) or getattr(args, "json", False) is True
    if args.html:
        path = viewer.write_html(plan, problem, args.html)
        if not quiet:
            print(f"animation written to {path} (self-contained, opens without a network)")
    if args.view:
        try:
            url = viewer.show(plan, problem)
            # the URL is what --view is for: on stderr when stdout is kept quiet
            print(f"live viewer at {url} — press Enter to stop", flush=True,
                  file=sys.stderr if quiet else sys.stdout)
            input()
        except EOFError:
            pass
        finally:
            viewer.stop_live_viewers()


def _search_and_report(problem: Problem, args: argparse.Namespace) -> int:
    import json

    from lgpforce.logic import DomainError
    from lgpforce.parallel import WorkerError
    from lgpforce.plan import save
    from lgpforce.search import search

    def progress(message: str) -> None:
        if not (args.quiet or args.json):
            print(message, file=sys.stderr, flush=True)

    try:
        result = search(problem, args.max_length, args.time_limit, args.seed, progress,
                        cost_threshold=args.cost_threshold, workers=args.workers)
    except DomainError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except WorkerError as exc:  # a worker process died or raised (--workers > 1)
        print(f"error: --workers {args.workers}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if result.solved and args.out:
        save(result.plan, args.out)
    if result.solved:
        _present(result.plan, problem, args)
    if args.json:
        print(json.dumps({"status": "solved" if result.solved else "no plan",
                          "seconds": result.seconds, "candidates": result.candidates,
                          "bounds": result.counts(), "stop": result.stop,
                          "phases": result.phases,
                          "cost": result.plan.get("cost") if result.plan else None,
                          "skeleton": result.plan["skeleton_text"] if result.plan else None,
                          "tried": [_attempt_json(a) for a in result.attempts],
                          "out": args.out}))
    elif not args.quiet:
        if result.solved:
            plan = result.plan
            fix = ", ".join(op["decision"].get("fixturing", "-")
                            for op in plan["forceful_operations"])
            print(f"solved in {result.seconds:.1f} s, candidate {result.candidates} in search "
                  f"order: {plan['skeleton_text']}")
            print(f"  fixturing: {fix}; bounds used: {result.counts()}")
            if result.phases:
                print(f"  {result.time_by_phase()}")
            rob = plan.get("robustness")
            if rob:
                lo, hi = rob["cost_interval"]
                print(f"  certified cost {_cost(rob['cost'])} (95% {_cost(lo)}-{_cost(hi)}), "
                      f"P[success] {rob['success_probability']:.3f}"
                      + (f", margin {rob['margin']:.2f}" if rob.get("margin") else ""))
            if args.out:
                print(f"plan written to {args.out}")
        else:
            print(f"no plan ({result.stop}); tried {len(result.attempts)} skeletons:")
            for a in result.attempts[:25]:
                print(f"  [{a.bound}] {a.skeleton}: {a.reason}")
            if result.phases:
                print(result.time_by_phase())
    return EXIT_OK if result.solved else EXIT_NO_PLAN


def _attempt_json(a) -> dict:
    out = dict(a.__dict__)
    if out.get("cost") is not None and out["cost"] == float("inf"):
        out["cost"] = "infinity"
    return out


def _cost(c) -> str:
    return "infinity" if c == "infinity" else f"{float(c):.3f}"


def _cmd_skeletons(args: argparse.Namespace) -> int:
    from lgpforce.logic import DomainError, SymbolicTask, enumerate_skeletons
    from lgpforce.problem import ProblemError, load_problem

    try:
        problem = load_problem(args.file)
        task = SymbolicTask.from_problem(problem)
        enum = enumerate_skeletons(task, args.max_length)
    except ProblemError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except DomainError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"{len(enum.candidates)} candidate skeletons up to length {args.max_length}, in "
          f"search order ({enum.states} symbolic states explored; {enum.dead_ends} dead-end "
          "states pruned: the goal is unreachable from them within the length budget"
          f"{'; list truncated' if enum.truncated else ''})")
    if task.forbid:
        print(f"actions forbidden by the problem: {', '.join(sorted(task.forbid))}")
    for i, sk in enumerate(enum.candidates[: args.limit], start=1):
        print(f"{i:4d}. [{len(sk)}] {sk}")
    if len(enum.candidates) > args.limit:
        print(f"... {len(enum.candidates) - args.limit} more (--limit)")
    return EXIT_OK if enum.candidates else EXIT_NO_PLAN


def _load_plan(args: argparse.Namespace) -> tuple[dict, Problem] | None:
    """The plan certificate ``args.plan`` and its problem, or None after printing why not."""
    from lgpforce.plan import load, mismatch
    from lgpforce.problem import ProblemError, load_problem

    try:
        plan = load(args.plan)
        problem = load_problem(args.problem or plan["problem"]["file"])
    except ProblemError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"error: {args.plan}: not a readable plan certificate ({exc})", file=sys.stderr)
        return None
    wrong = mismatch(plan, problem)
    if wrong:
        given = f"--problem {args.problem}" if args.problem else str(problem.source)
        print(f"error: {args.plan}: not a plan of {given}: {wrong}", file=sys.stderr)
        return None
    return plan, problem


def load_solved_plan(args: argparse.Namespace, verb: str):
    """The plan and its problem, or None (after a message) if unreadable or not solved."""
    loaded = _load_plan(args)
    if loaded is not None and loaded[0].get("status") != "solved":
        print(f"error: {args.plan}: the plan is {loaded[0].get('status')!r}; only solved plans "
              f"are {verb}", file=sys.stderr)
        return None
    return loaded


def _cmd_view(args: argparse.Namespace) -> int:
    loaded = load_solved_plan(args, "shown")
    if loaded is None:
        return EXIT_BAD_INPUT
    plan, problem = loaded
    args.view = not args.html
    _present(plan, problem, args)
    return EXIT_OK


def _cmd_verify(args: argparse.Namespace) -> int:
    from lgpforce.verify import verify

    loaded = _load_plan(args)
    if loaded is None:
        return EXIT_BAD_INPUT
    plan, problem = loaded
    report = verify(plan, problem)
    print(report)
    return EXIT_OK if report.ok else EXIT_NO_PLAN


def _cmd_certify(args: argparse.Namespace) -> int:
    from lgpforce.robust import certify, format_cost

    loaded = load_solved_plan(args, "certified")
    if loaded is None:
        return EXIT_BAD_INPUT
    plan, problem = loaded
    if args.samples is not None and args.samples < 1:
        print(f"error: --samples: expected a positive count, got {args.samples}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    est = certify(plan, problem, samples=args.samples, seed=args.seed)
    lo, hi = est.cost_interval
    print(f"certified cost {format_cost(est.cost)} (95% {format_cost(lo)}-{format_cost(hi)}), "
          f"P[success] {est.probability:.4f}; {est.samples} samples per operator, seed "
          f"{args.seed}, {est.seconds * 1000:.0f} ms")
    for op in est.operators:
        a, b = op.interval
        weak = f"; weakest {op.weakest}" if op.weakest else ""
        print(f"  keyframe {op.keyframe} {op.action}: P {op.probability:.4f} "
              f"({a:.4f}-{b:.4f}), cost {format_cost(op.cost)}{weak}")
    return EXIT_OK


def _cmd_sweep(args: argparse.Namespace) -> int:
    """``lgpforce bench sweep``: a (problem, threshold, seed) grid of searches on Dask."""
    import os
    import time

    from lgpforce.problem import ProblemError
    from lgpforce.sweep import (
        SweepError,
        describe_run,
        parse_thresholds,
        rows_markdown,
        run_sweep,
        write_rows,
    )

    if not args.problems:
        print("error: --problems: give at least one problem file", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        thresholds = parse_thresholds(args.thresholds)
    except ValueError as exc:
        print(f"error: --thresholds: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1 or args.seeds < 1:
        print(f"error: --workers / --seeds: expected positive counts, got {workers} / "
              f"{args.seeds}", file=sys.stderr)
        return EXIT_BAD_INPUT
    say = (lambda _m: None) if args.quiet else (lambda m: print(m, flush=True))
    start = time.perf_counter()
    try:
        rows = run_sweep(args.problems, thresholds, args.seeds, address=args.address,
                         workers=workers, max_length=args.max_length, say=say)
    except (ProblemError, SweepError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    title = describe_run(workers, args.address, time.perf_counter() - start, len(rows))
    if args.out:
        path = write_rows(rows, args.out, title)
        print(f"{title}\nresults written to {path}")
    else:
        print(rows_markdown(rows, title))
    return EXIT_OK


def _cmd_bench(args: argparse.Namespace) -> int:
    from pathlib import Path

    from lgpforce.bench import (
        BOUND_CASES,
        AgainstError,
        against_table,
        bench_against,
        bench_bound,
        bench_search,
        bench_skeletons,
        bound_table,
        calibration_seconds,
        measured_checkout,
        search_table,
        skeleton_table,
    )
    from lgpforce.problem import ProblemError

    if args.suite == "sweep":
        return _cmd_sweep(args)
    root = Path(args.root)
    if not (root / "problems").is_dir() or not (root / "skeletons").is_dir():
        print(f"error: --root {root}: expected the repository root (with problems/ and "
              "skeletons/)", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.suite == "search" and not any((root / "problems").glob("*.yaml")):
        print(f"error: --root {root}: no problem files in {root / 'problems'}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    _here, warning = measured_checkout(root)
    if warning:
        print(warning, file=sys.stderr)
    if args.suite == "robust":
        from lgpforce.bench_robust import run

        docs = Path(args.out).parent if args.out else None
        say = (lambda _m: None) if args.quiet else (lambda m: print(m, flush=True))
        try:
            run(root, docs, seeds=args.seeds, say=say)
        except ProblemError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(f"figures in {docs / 'images'} and tables in {docs / 'robustness.md'}" if docs
              else "(give --out docs/robustness.md to write the figures and tables)")
        return EXIT_OK
    against = Path(args.against) if args.against else None
    if args.suite == "bound":
        missing = sorted({f"{root / 'problems' / name}.yaml" for name, _sk in BOUND_CASES
                          if not (root / "problems" / f"{name}.yaml").is_file()})
        if missing:
            print(f"error: --root {root}: the bound's cases need {', '.join(missing)}",
                  file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        if args.suite == "bound":
            table = bound_table(bench_bound(root, args.repeat, against), args.repeat,
                                against)
        elif args.suite == "search" and against is not None:
            before = calibration_seconds()
            rows = bench_against(root, against, args.repeat, args.max_length,
                                 progress=not args.quiet)
            table = against_table(rows, args.repeat, args.max_length, against,
                                  (before, calibration_seconds()))
        elif args.suite == "search":
            before = calibration_seconds()
            rows = bench_search(root, args.repeat, args.max_length, progress=not args.quiet)
            table = search_table(rows, args.repeat, args.max_length,
                                 (before, calibration_seconds()))
        else:
            rows = bench_skeletons(root, args.repeat, progress=not args.quiet)
            table = skeleton_table(rows, args.repeat)
    except (AgainstError, ProblemError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.out:
        write_text(args.out, table + "\n")
        print(f"table written to {args.out}")
    else:
        print(table)
    return EXIT_OK


def _plan_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of a command that reads a plan certificate: the plan, its problem."""
    p.add_argument("plan", metavar="PLAN.json")
    p.add_argument("--problem", metavar="FILE", help="problem file (default: the plan's)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation and tests)."""
    parser = argparse.ArgumentParser(
        prog="lgpforce",
        description="Plan multi-stage forceful manipulation (bottle opening, nut twisting, "
                    "cutting) by Logic-Geometric Programming.",
        epilog="Exit codes: 0 ok, 1 no plan within the limits, 2 bad input.",
    )
    parser.add_argument("--version", action="version", version=f"lgpforce {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    check = sub.add_parser("check", help="validate problem files and summarise their scenes")
    check.add_argument("files", nargs="+", metavar="FILE", help="problem file(s), YAML")
    check.add_argument("-q", "--quiet", action="store_true", help="print only 'ok' per file")
    check.set_defaults(func=_cmd_check)

    solve = sub.add_parser("solve", help="find a verified plan (search), or solve one skeleton")
    solve.add_argument("file", metavar="FILE", help="problem file, YAML")
    solve.add_argument("--skeleton", metavar="TEXT|FILE",
                       help="solve only this strategy: 'pick left bottle; place left bottle "
                            "vise; ...' or a skeletons/*.txt file (default: search)")
    solve.add_argument("--max-length", type=int, default=7, metavar="K",
                       help="longest skeleton the search considers (default 7)")
    solve.add_argument("--time-limit", type=float, default=300.0, metavar="S",
                       help="stop searching after S seconds (default 300)")
    solve.add_argument("--out", metavar="PLAN.json", help="write the plan certificate here")
    solve.add_argument("--seed", type=int, default=0,
                       help="seed of the initial guesses and of the Monte Carlo certification")
    solve.add_argument("--cost-threshold", type=float, default=float("inf"), metavar="C",
                       help="accept only plans whose certified cost -log P[success] is at "
                            "most C (robust planning; default: no threshold)")
    solve.add_argument("--html", metavar="FILE.html",
                       help="write the plan's animation as a self-contained HTML page")
    solve.add_argument("--view", action="store_true",
                       help="show the plan in a live meshcat viewer (loopback; prints its URL)")
    solve.add_argument("--workers", type=int, default=1, metavar="N",
                       help="evaluate candidate skeletons in N worker processes; same plan as "
                            "the serial search (default 1: serial; docs/parallel.md)")
    solve.add_argument("--quiet", action="store_true", help="print nothing; use the exit code")
    solve.add_argument("--json", action="store_true", help="print one JSON line")
    solve.set_defaults(func=_cmd_solve)

    sks = sub.add_parser("skeletons", help="list the candidate skeletons in search order")
    sks.add_argument("file", metavar="FILE", help="problem file, YAML")
    sks.add_argument("--max-length", type=int, default=7, metavar="K")
    sks.add_argument("--limit", type=int, default=50, help="print at most this many")
    sks.set_defaults(func=_cmd_skeletons)

    view = sub.add_parser("view", help="show a saved plan: live viewer, or --html FILE")
    _plan_arguments(view)
    view.add_argument("--html", metavar="FILE.html", help="write a self-contained animation")
    view.set_defaults(func=_cmd_view)

    ver = sub.add_parser("verify", help="re-check a plan certificate with plain Pinocchio + coal")
    _plan_arguments(ver)
    ver.set_defaults(func=_cmd_verify)

    cert = sub.add_parser("certify", help="Monte Carlo success probability of a saved plan")
    _plan_arguments(cert)
    cert.add_argument("--samples", type=int, default=None,
                      help="samples per operator (default: the problem's uncertainty.samples)")
    cert.add_argument("--seed", type=int, default=0)
    cert.set_defaults(func=_cmd_certify)

    add_export_parser(sub)  # lgpforce export PLAN: impedance setpoints + joint trajectory
    add_simulate_parser(sub)  # lgpforce simulate PLAN: open-loop validation in MuJoCo

    bench = sub.add_parser("bench", help="benchmarks (timings are reported, never asserted)")
    bench.add_argument("suite", choices=["skeletons", "search", "robust", "sweep", "bound"],
                       help="skeletons: every hand-written paper strategy, median solve time; "
                            "search: every problem file, the strategy found and the time; "
                            "robust: the paper's robustness experiments (figures + tables); "
                            "sweep: a problem x threshold x seed grid of searches on Dask "
                            "(docs/parallel.md); bound: skeletons the stability bound rejects, "
                            "cold solve times")
    bench.add_argument("--seeds", type=int, default=10,
                       help="robust, sweep: seeds per cost threshold (default 10, as the "
                            "paper; a sweep uses seeds 0..N-1)")
    bench.add_argument("--max-length", type=int, default=7, metavar="K")
    bench.add_argument("--repeat", type=int, default=3, help="runs per case (median)")
    bench.add_argument("--root", default=".", help="repository root (problems/, skeletons/)")
    bench.add_argument("--out", metavar="FILE.md", help="write the markdown table here")
    bench.add_argument("--problems", nargs="+", metavar="FILE",
                       help="sweep: problem files of the grid")
    bench.add_argument("--thresholds", default="inf", metavar="C,C,...",
                       help="sweep: cost thresholds of the grid, e.g. inf,0.5,0.3 (default inf)")
    bench.add_argument("--address", metavar="ADDR",
                       help="sweep: Dask scheduler of an existing cluster, e.g. "
                            "tcp://host:8786 (default: a local cluster)")
    bench.add_argument("--workers", type=int, default=None, metavar="N",
                       help="sweep: worker processes of the local cluster (default: one per "
                            "core; 1 runs the grid serially in this process)")
    bench.add_argument("--against", metavar="DIR",
                       help="search, bound: compare with the lgpforce checkout in DIR (e.g. "
                            "the previous release: git worktree add DIR TAG), fresh processes")
    bench.add_argument("--quiet", action="store_true")
    bench.set_defaults(func=_cmd_bench)
    return parser


def add_export_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``lgpforce export`` on an ``argparse`` sub-parser collection (Pinocchio is
    imported only when the command runs)."""
    p = sub.add_parser("export", help="controller export: joint trajectories and Cartesian "
                                      "impedance setpoints of a solved plan (JSON or CSV)")
    _plan_arguments(p)
    p.add_argument("--out", metavar="FILE", required=True,
                   help="output: FILE.json, or FILE.csv (writes FILE_joints.csv, "
                        "FILE_setpoints.csv, FILE_segments.csv)")
    p.add_argument("--format", choices=["json", "csv"], default=None,
                   help="default: from the --out suffix")
    p.add_argument("--calibration", metavar="CSV|linear",
                   help="offset-force calibration table (default: <problem>.offsets.csv next "
                        "to the problem file, else the linear model)")
    p.add_argument("--stiffness", type=float, nargs=6, metavar=("KX", "KY", "KZ", "KRX", "KRY",
                                                                "KRZ"),
                   help="fixed stiffness per K-frame axis (N/m, N*m/rad) instead of the policy")
    p.add_argument("--hold-time", type=float, default=None, help="seconds at the offset target")
    p.set_defaults(func=_cmd_export)
    return p


def _cmd_export(args: argparse.Namespace) -> int:
    from lgpforce.execution import cmd_export

    return cmd_export(args)


def add_simulate_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``lgpforce simulate`` on an ``argparse`` sub-parser collection (MuJoCo is
    imported only when the command runs)."""
    p = sub.add_parser("simulate", help="open-loop MuJoCo validation of a solved plan: does each "
                                        "fixturing chain hold (nominal and perturbed)")
    _plan_arguments(p)
    p.add_argument("--perturb", type=int, default=0, metavar="N",
                   help="also simulate N parameter sets of the robustness model per operator")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--drive", choices=["wrench", "impedance"], default="wrench",
                   help="nominal run: apply the planned wrench (default) or run the exported "
                        "Cartesian impedance program")
    p.add_argument("--mjcf", metavar="DIR", help="also write each operator's scene as MJCF here")
    p.add_argument("--track", action="store_true",
                   help="also play the exported joint trajectories on MuJoCo's Panda")
    p.add_argument("--json", metavar="FILE", help="write the report as JSON")
    p.set_defaults(func=_cmd_simulate)
    return p


def _cmd_simulate(args: argparse.Namespace) -> int:
    from lgpforce.simulate import cmd_simulate

    return cmd_simulate(args)


#: The output options of the commands: option, attribute, whether it names a directory
#: (``solve --json`` is a flag, ``simulate --json FILE`` a file: only text values are paths).
OUTPUT_OPTIONS = (("--out", "out", False), ("--html", "html", False), ("--json", "json", False),
                  ("--mjcf", "mjcf", True))


def bad_arguments(args: argparse.Namespace) -> str | None:
    """What is wrong with arguments that argparse cannot check, before any work is done: an
    output that cannot be written, a length or time limit that allows nothing."""
    for option, attr, directory in OUTPUT_OPTIONS:
        value = getattr(args, attr, None)
        if isinstance(value, str):
            why = unwritable(value, option, directory)
            if why:
                return why
    if args.command == "export" and args.format is None and not str(args.out).lower(
            ).endswith((".json", ".csv")):
        return f"--out: expected a .json or .csv file name (or give --format), got {args.out}"
    max_length = getattr(args, "max_length", None)
    if max_length is not None and max_length < 1:
        return f"--max-length: expected a positive number of actions, got {max_length}"
    time_limit = getattr(args, "time_limit", None)
    if time_limit is not None and not time_limit > 0:
        return f"--time-limit: expected seconds > 0, got {time_limit}"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``lgpforce`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    wrong = bad_arguments(args)
    if wrong:
        print(f"error: {wrong}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.func is _cmd_solve and args.workers == 1:
        from lgpforce import path_worker

        # the path worker's imports run beside this process's own (docs/path.md)
        path_worker.prestart()
    try:
        code = int(args.func(args))
    except BrokenPipeError:  # the reader of the output went away (``| head``): stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_NO_PLAN
    if args.func is _cmd_solve and not (args.quiet or args.json):
        _note_compiling()
    return code


def _note_compiling() -> None:
    """Say so when this run planned paths, or solved keyframe programs, in CasADi's VM while
    their compiled functions were being built in the background (once per machine for the
    path level, once per program for the keyframes; ``lgpforce.jit``)."""
    jit = sys.modules.get("lgpforce.jit")
    if jit is None:
        return
    from lgpforce.cache import cache_dir

    if jit.pending():
        print("note: the path level's CasADi functions are being compiled in the background "
              f"(once per machine, about 10 s); later runs load them from {cache_dir()} and "
              "plan paths faster", file=sys.stderr)
    if jit.pending_programs():
        n = len(jit.pending_programs())
        print(f"note: {n} of this run's programs (keyframe programs and the bound's "
              "closures) will be compiled in the background once it has ended (seconds to "
              f"half a minute each); later runs of this problem load them from {cache_dir()} "
              "and solve faster", file=sys.stderr)


#: OpenBLAS's thread count for the ``lgpforce`` command and the processes it starts, where the
#: user set none of :data:`BLAS_THREAD_VARIABLES` (:func:`console`). Its programs are small
#: (tens to hundreds of variables); a second thread in numpy's and MUMPS's BLAS only competes
#: with the path worker for the two cores (docs/benchmarks.md: in fresh processes nothing
#: slower beyond the noise, nut_fingers 0.33 -> 0.26 s; the same answers bit for bit).
BLAS_THREADS = "1"
#: The variables OpenBLAS reads its thread count from, in its order: the user's choice.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")
#: Whether :func:`console` set ``OPENBLAS_NUM_THREADS`` in this process.
_SET_BLAS_THREADS = False


def started_environment() -> dict[str, str]:
    """This process's environment without the thread count :func:`console` set in it: what
    ``lgpforce bench`` starts the ``lgpforce`` commands it compares with (each sets its own)."""
    import os

    env = dict(os.environ)
    if _SET_BLAS_THREADS and env.get("OPENBLAS_NUM_THREADS") == BLAS_THREADS:
        del env["OPENBLAS_NUM_THREADS"]
    return env


#: Commands that end without tearing the interpreter down (:func:`console`): they leave no
#: server, thread or cluster behind.
QUICK_EXIT = frozenset({"check", "solve", "skeletons", "verify", "certify", "export"})


def console() -> None:
    """The ``lgpforce`` command: :data:`BLAS_THREADS` unless the user chose, :func:`main`,
    then, after the commands of :data:`QUICK_EXIT`, an exit that skips the interpreter's
    teardown. Freeing a run's CasADi graphs, solvers and Pinocchio models one by one takes
    0.1-0.13 s a command (a fourteenth of a search's); by then the outputs are written and
    closed, and the path worker is stopped here, as the exit handlers would."""
    import os

    global _SET_BLAS_THREADS
    if not any(name in os.environ for name in BLAS_THREAD_VARIABLES):
        os.environ["OPENBLAS_NUM_THREADS"] = BLAS_THREADS  # before numpy and CasADi load BLAS
        _SET_BLAS_THREADS = True
    argv = sys.argv[1:]
    code = main(argv)
    if argv and argv[0] in QUICK_EXIT:
        from lgpforce import path_worker

        path_worker.shutdown()
        viewer = sys.modules.get("lgpforce.viewer")
        if viewer is not None:  # a live viewer a closed pipe kept from being stopped
            viewer.stop_live_viewers()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except BrokenPipeError:  # the reader went away: nothing more to say
                pass
            except (OSError, ValueError):
                code = 120  # what Python's own exit gives when its final flush fails
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    console()
