"""``lgpforce bench robust``: the reference paper's robustness experiments, reproduced.

1. **Bottle surfaces** (paper Fig. "robustMat", Table "timeRobustness"): the search on
   ``problems/bottle_robust_surfaces.yaml`` at each cost threshold, several seeds; which
   surface fixtures the bottle and how long planning takes.
2. **Nut weights** (paper Fig. "robustWeight"): for a range of masses, 100 random placements
   of the weight along the beam and random side grasps on it; the Monte Carlo cost of the
   weight fixturing the beam under the nut's twist, and of the grasp carrying the weight
   (median and 95% band). Then the planner on ``problems/nut_three_weights.yaml``: each
   weight's plan with its certified costs, and the weight the search picks with and without
   a threshold.
3. **Knife top grasps** (paper Fig. "robustKnife"): the top grasp's offset along the handle
   (0 = butt) chosen at each threshold for the soft (3 N) and hard (5 N) press.

Figures (matplotlib, PNG) go to ``docs/images/``, tables into ``docs/robustness.md`` between
the ``<!-- bench robust -->`` markers. Timings are measured here, never asserted in tests.
"""

from __future__ import annotations

import math
import platform
import statistics
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lgpforce import mechanics as mech
from lgpforce.grasps import PAD_MARGIN, grasp_family
from lgpforce.nlp import SolveOptions
from lgpforce.problem import Problem, load_problem, world_pose
from lgpforce.robust import Perturbation, edge_distance, format_cost, operator_estimate
from lgpforce.spatial import homogeneous, inverse, list_to_pose, pose_to_list

THRESHOLDS = (math.inf, 0.5, 0.4, 0.3, 0.2, 0.1)
#: Paper Table "timeRobustness": planning time (s) and standard error per threshold.
PAPER_SURFACE_TIMES = {math.inf: (6.9, 0.1), 0.5: (41, 14), 0.4: (69, 17), 0.3: (77, 10),
                       0.2: (94, 18), 0.1: (127, 29)}
BEGIN, END = "<!-- bench robust: begin -->", "<!-- bench robust: end -->"
STEEL = 7850.0  # kg/m^3: the weights' height follows from their mass


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _label(threshold: float) -> str:
    return "inf" if math.isinf(threshold) else f"{threshold:g}"


# --- 1. bottle surfaces ------------------------------------------------------------------


@dataclass
class SurfaceRow:
    threshold: float
    choices: Counter = field(default_factory=Counter)
    seconds: list[float] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)


def surfaces_experiment(root: Path, seeds: int = 10, thresholds=THRESHOLDS,
                        say: Callable[[str], None] = print) -> list[SurfaceRow]:
    """The search at each threshold and seed; the fixturing surface it ends up using."""
    from lgpforce.search import search

    problem = load_problem(root / "problems" / "bottle_robust_surfaces.yaml")
    rows = []
    for threshold in thresholds:
        row = SurfaceRow(threshold)
        for seed in range(seeds):
            start = time.perf_counter()
            result = search(problem, max_length=5, seed=seed, cost_threshold=threshold)
            row.seconds.append(time.perf_counter() - start)
            if result.solved:
                fix = result.plan["forceful_operations"][0]["decision"]["fixturing"]
                row.choices[fix.removeprefix("surface on ")] += 1
                row.costs.append(float(result.plan["robustness"]["cost"]))
            else:
                row.choices["no plan"] += 1
        say(f"surfaces, threshold {_label(threshold)}: {dict(row.choices)}, median "
            f"{statistics.median(row.seconds):.1f} s")
        rows.append(row)
    return rows


def surfaces_table(rows: list[SurfaceRow], seeds: int) -> str:
    lines = ["| cost threshold | table | blue mat | red mat | no plan | median certified cost "
             "| median planning s (min-max) | paper: planning s (SE) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        paper = PAPER_SURFACE_TIMES.get(r.threshold)
        cost = statistics.median(r.costs) if r.costs else math.inf
        ref = f"{paper[0]} ({paper[1]})" if paper else "-"
        lines.append(
            f"| {_label(r.threshold)} | {r.choices['table']} | {r.choices['blue_mat']} | "
            f"{r.choices['red_mat']} | {r.choices['no plan']} | {format_cost(cost)} | "
            f"{statistics.median(r.seconds):.1f} ({min(r.seconds):.1f}-{max(r.seconds):.1f})"
            f" | {ref} |")
    lines += ["", f"{seeds} seeds per threshold (the seed drives the solver's restarts and "
              "the Monte Carlo samples)."]
    return "\n".join(lines)


def surfaces_figure(rows: list[SurfaceRow], path: Path) -> None:
    plt = _pyplot()
    labels = [_label(r.threshold) for r in rows]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 3.4))
    bottom = np.zeros(len(rows))
    for name, colour in (("table", "0.55"), ("blue_mat", "tab:blue"), ("red_mat", "tab:red"),
                         ("no plan", "white")):
        counts = np.array([r.choices[name] for r in rows], float)
        ax.bar(labels, counts, bottom=bottom, color=colour, edgecolor="k", label=name)
        bottom += counts
    ax.set_xlabel("cost threshold")
    ax.set_ylabel("plans (seeds)")
    ax.set_title("fixturing surface chosen")
    ax.set_ylim(0, bottom.max() * 1.35)
    ax.legend(fontsize=7, ncol=4, loc="upper center")
    med = [statistics.median(r.seconds) for r in rows]
    paper = [PAPER_SURFACE_TIMES[r.threshold][0] for r in rows]
    bx.plot(labels, med, "o-", label="lgpforce (median)")
    bx.plot(labels, paper, "s--", label="paper (PDDLStream, mean)")
    bx.set_yscale("log")
    bx.set_xlabel("cost threshold")
    bx.set_ylabel("planning time (s)")
    bx.legend(fontsize=8)
    _save(fig, path)


# --- 2. nut weights ------------------------------------------------------------------------


def _nut_scene(problem: Problem) -> dict[str, Any]:
    beam = problem.object("beam")
    T_beam = world_pose(problem, "beam")
    nut = problem.object("nut")
    T_nut = world_pose(problem, "nut")
    spec = problem.task.operations["twist"]
    task_frame = T_nut @ homogeneous(np.eye(3), np.array(spec.point, float))
    return {"beam": beam, "T_beam": T_beam, "task_frame": task_frame,
            "task_wrench": list(spec.wrench), "nut": nut}


def fixture_joint(problem: Problem, mass: float, along: float, radius: float = 0.035
                  ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The beam's corner patch on the table under the nut's twist, with a steel weight of
    ``mass`` standing on the beam ``along`` metres from its centre (certificate layout)."""
    sc = _nut_scene(problem)
    beam, T_beam = sc["beam"], sc["T_beam"]
    sx, sy, sz = beam.shape.size
    local = np.array([[sx / 2, sy / 2, 0], [-sx / 2, sy / 2, 0], [-sx / 2, -sy / 2, 0],
                      [sx / 2, -sy / 2, 0]], float)
    corners = (T_beam[:3, :3] @ local.T).T + T_beam[:3, 3]
    height = mass / (STEEL * math.pi * radius ** 2)
    com = T_beam[:3, :3] @ np.array([along, 0.0, sz + height / 2]) + T_beam[:3, 3]
    g = problem.gravity
    terms = []
    for name in ("beam", "bolt", "nut"):
        T = world_pose(problem, name)
        o = problem.object(name)
        c = T[:3, :3] @ o.centre_of_mass() + T[:3, 3]
        terms.append({"label": f"weight of {name}", "sign": -1.0, "kind": "gravity",
                      "wrench_world": mech.gravity_wrench(o.mass, c, g).tolist()})
    terms.append({"label": "weight on the beam", "sign": -1.0, "kind": "gravity",
                  "wrench_world": mech.gravity_wrench(mass, com, g).tolist()})
    F = sc["task_frame"]
    op = {"task_frame": pose_to_list(F), "task_wrench": sc["task_wrench"]}
    exerted = mech.transform_wrench(F[:3, :3], F[:3, 3], np.array(sc["task_wrench"], float))
    terms.append({"label": "exerted twist", "sign": -1.0, "kind": "exerted", "operation": 0,
                  "wrench_world": exerted.tolist()})
    table_mu = next(s.mu for s in problem.surfaces if s.name == beam.on)
    joint = {"name": "beam-table", "type": "patch", "frame": pose_to_list(T_beam),
             "parameters": {"mu": table_mu, "corners": corners.tolist()}, "load_terms": terms}
    return joint, op


def carry_joint(problem: Problem, mass: float, yaw: float, height_frac: float,
                radius: float = 0.035) -> dict[str, Any]:
    """The robot's side grasp holding a steel weight of ``mass`` up (certificate layout)."""
    robot = problem.robots[0]
    height = mass / (STEEL * math.pi * radius ** 2)
    weight = problem.object("weight_medium").model_copy(
        update={"mass": mass, "shape": problem.object("weight_medium").shape.model_copy(
            update={"height": height, "radius": radius})})
    family = grasp_family(weight, "side", 2 * robot.finger_opening)
    lo, hi = PAD_MARGIN, height - PAD_MARGIN
    R_g, p_g = family.pose(np.array([yaw, lo + height_frac * (hi - lo)]))
    T_obj = homogeneous(np.eye(3), np.array([0.4, 0.3, 0.0]))
    F = T_obj @ homogeneous(R_g, p_g)
    com = T_obj[:3, :3] @ weight.centre_of_mass() + T_obj[:3, 3]
    w = mech.gravity_wrench(mass, com, problem.gravity)
    return {"name": "grasp on weight", "type": "grasp", "frame": pose_to_list(F),
            "parameters": {"mu": robot.grasp.mu, "N": robot.grasp.normal_force,
                           "r": robot.grasp.pad_radius, "pads": 2,
                           "edge": edge_distance(weight.shape, T_obj, F)},
            "load_terms": [{"label": "weight held up", "sign": -1.0, "kind": "gravity",
                            "wrench_world": w.tolist()}]}


@dataclass
class TradeOff:
    masses: np.ndarray
    fixture: np.ndarray  # (masses, draws) costs
    grasp: np.ndarray


def weights_tradeoff(root: Path, masses: np.ndarray | None = None, draws: int = 100,
                     samples: int = 1000, seed: int = 0) -> TradeOff:
    """Monte Carlo costs of fixturing (weight on the beam) and of grasping (carrying the
    weight) for each mass, over ``draws`` random placements and grasps."""
    problem = load_problem(root / "problems" / "nut_three_weights.yaml")
    model = Perturbation.of(problem)
    if masses is None:  # a grid through the problem file's three weights
        masses = np.unique(np.round(np.concatenate([np.arange(1.0, 6.01, 0.25),
                                                    [2.6, 3.5, 4.4]]), 6))
    rng = np.random.default_rng(seed)
    half = problem.object("beam").shape.size[0] / 2
    fix = np.zeros((len(masses), draws))
    grasp = np.zeros((len(masses), draws))
    for i, m in enumerate(masses):
        for j in range(draws):
            along = rng.uniform(0.08, half - 0.04) * rng.choice([-1.0, 1.0])
            joint, op = fixture_joint(problem, float(m), along)
            fix[i, j] = operator_estimate([(joint, 0)], [op], 0, "fixture", model, rng,
                                          samples).cost
            cj = carry_joint(problem, float(m), rng.uniform(-math.pi, math.pi), rng.random())
            grasp[i, j] = operator_estimate([(cj, None)], [], 0, "carry", model, rng,
                                            samples).cost
    return TradeOff(masses, fix, grasp)


def tradeoff_figure(t: TradeOff, path: Path, marks=(2.6, 3.5, 4.4), cap: float = 6.0) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for data, label, colour in ((t.fixture, "fixturing (weight on beam)", "tab:green"),
                                (t.grasp, "grasp (carrying the weight)", "tab:purple"),
                                (t.fixture + t.grasp, "sum", "k")):
        d = np.minimum(data, cap)
        med = np.median(d, axis=1)
        lo, hi = np.percentile(d, 2.5, axis=1), np.percentile(d, 97.5, axis=1)
        ax.plot(t.masses, med, color=colour, label=label)
        ax.fill_between(t.masses, lo, hi, color=colour, alpha=0.15)
    for m in marks:
        ax.axvline(m, color="0.6", ls=":", lw=1)
    ax.set_xlabel("mass of the weight (kg)")
    ax.set_ylabel(f"cost -log P (capped at {cap:g})")
    ax.set_ylim(0, cap)
    ax.legend(fontsize=8)
    ax.set_title("nut: fixturing vs grasp robustness (median, 95% band, 100 draws)")
    _save(fig, path)


def tradeoff_table(t: TradeOff, marks=(2.6, 3.5, 4.4)) -> str:
    lines = ["| mass kg | fixturing cost median (95%) | grasp cost median (95%) | "
             "sum median |", "| --- | --- | --- | --- |"]
    for m in marks:
        i = int(np.argmin(np.abs(t.masses - m)))

        def band(d: np.ndarray) -> str:
            return (f"{format_cost(float(np.median(d)))} "
                    f"({format_cost(float(np.percentile(d, 2.5)))}-"
                    f"{format_cost(float(np.percentile(d, 97.5)))})")

        lines.append(f"| {t.masses[i]:.2f} | {band(t.fixture[i])} | {band(t.grasp[i])} | "
                     f"{format_cost(float(np.median(t.fixture[i] + t.grasp[i])))} |")
    return "\n".join(lines)


@dataclass
class WeightPlan:
    weight: str
    solved: bool
    cost: float
    carry: float
    twist: float
    seconds: float
    reason: str = ""


def weights_planner(root: Path, say: Callable[[str], None] = print
                    ) -> tuple[list[WeightPlan], list[tuple[str, str, float, float]]]:
    """Each weight's plan with its certified costs, then the search with and without a
    threshold between the best and the others."""
    from lgpforce.planner import solve_skeleton
    from lgpforce.search import search

    problem = load_problem(root / "problems" / "nut_three_weights.yaml")
    plans = []
    for w in ("weight_light", "weight_medium", "weight_heavy"):
        sk = (f"pick left {w} side; place left {w} beam; pick left spanner top; "
              f"tool_twist left spanner nut bolt")
        r = solve_skeleton(problem, sk, SolveOptions())
        if r.solved:
            ops = {op.action.split()[0]: op.cost for op in r.estimate.operators}
            plans.append(WeightPlan(w, True, r.estimate.cost, ops.get("place", 0.0),
                                    ops.get("tool_twist", 0.0), r.seconds))
        else:
            plans.append(WeightPlan(w, False, math.inf, math.inf, math.inf, r.seconds,
                                    r.reasons[0] if r.reasons else ""))
        say(f"nut, {w}: cost {format_cost(plans[-1].cost)}")
    finite = sorted(p.cost for p in plans if p.solved)
    searches = []
    thresholds = [math.inf]
    if len(finite) >= 2:
        thresholds.append(round(0.5 * (finite[0] + finite[1]), 2))
    for threshold in thresholds:
        start = time.perf_counter()
        result = search(problem, max_length=4, cost_threshold=threshold)
        dt = time.perf_counter() - start
        chosen = "-"
        if result.solved:
            chosen = next(a["args"]["object"] for a in result.plan["skeleton"]
                          if a["action"] == "place")
        cost = float(result.plan["robustness"]["cost"]) if result.solved else math.inf
        searches.append((_label(threshold), chosen, cost, dt))
        say(f"nut search, threshold {_label(threshold)}: {chosen} ({dt:.1f} s)")
    return plans, searches


def weights_planner_tables(plans: list[WeightPlan], searches) -> str:
    lines = ["| weight | solved | cost: carry (place) | cost: twist (beam, spanner grasp, arm) "
             "| plan cost |", "| --- | --- | --- | --- | --- |"]
    for p in plans:
        lines.append(f"| {p.weight} | {'yes' if p.solved else 'no: ' + p.reason} | "
                     f"{format_cost(p.carry)} | {format_cost(p.twist)} | "
                     f"{format_cost(p.cost)} |")
    lines += ["", "| search threshold | weight chosen | certified cost | seconds |",
              "| --- | --- | --- | --- |"]
    for label, chosen, cost, dt in searches:
        lines.append(f"| {label} | {chosen} | {format_cost(cost)} | {dt:.1f} |")
    return "\n".join(lines)


# --- 3. knife grasps ------------------------------------------------------------------------


@dataclass
class KnifeRow:
    setting: str
    threshold: float
    offsets: list[float] = field(default_factory=list)  # m from the butt
    costs: list[float] = field(default_factory=list)
    failures: int = 0
    reason: str = ""


def knife_offset(plan: dict[str, Any], problem: Problem) -> float:
    """The top grasp's position along the knife handle, measured from the butt (m)."""
    knife = problem.object("knife")
    k = plan["forceful_operations"][0]["keyframe"]
    rel = list_to_pose(plan["keyframes"][k]["objects"]["knife"]["attached"]["relative_pose"])
    return float(inverse(rel)[0, 3] - knife.handle.start)


def knife_experiment(root: Path, seeds: int = 3, thresholds=(math.inf, 1.0, 0.5, 0.3),
                     say: Callable[[str], None] = print) -> list[KnifeRow]:
    from lgpforce.search import solve_within

    rows = []
    for setting, name in (("soft (3 N)", "cutting_knife_top_soft.yaml"),
                          ("hard (5 N)", "cutting_knife_top_hard.yaml")):
        problem = load_problem(root / "problems" / name)
        for threshold in thresholds:
            row = KnifeRow(setting, threshold)
            for seed in range(seeds):
                r = solve_within(problem, str(root / "skeletons" / "cutting_top.txt"),
                               SolveOptions(seed=seed), threshold)
                if r.solved:
                    row.offsets.append(knife_offset(r.plan, problem))
                    row.costs.append(r.estimate.cost)
                else:
                    row.failures += 1
                    row.reason = r.reasons[0] if r.reasons else ""
            say(f"knife {setting}, threshold {_label(threshold)}: offsets "
                f"{[round(o, 3) for o in row.offsets]}")
            rows.append(row)
    return rows


def knife_table(rows: list[KnifeRow]) -> str:
    lines = ["| press | cost threshold | grasp offset from the butt, mm (median, min-max) | "
             "median certified cost | no plan |", "| --- | --- | --- | --- | --- |"]
    for r in rows:
        if r.offsets:
            off = (f"{1000 * statistics.median(r.offsets):.0f} "
                   f"({1000 * min(r.offsets):.0f}-{1000 * max(r.offsets):.0f})")
            cost = format_cost(statistics.median(r.costs))
        else:
            off, cost = "-", "-"
        none = f"{r.failures}" + (f": {r.reason}" if r.failures and r.reason else "")
        lines.append(f"| {r.setting} | {_label(r.threshold)} | {off} | {cost} | {none} |")
    return "\n".join(lines)


def knife_figure(rows: list[KnifeRow], path: Path, handle_mm: float = 100.0) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.2))
    settings = sorted({r.setting for r in rows})
    for k, setting in enumerate(settings):
        sub = [r for r in rows if r.setting == setting]
        colour = ("tab:red", "tab:green")[k % 2]
        for i, r in enumerate(sub):
            y = i + 0.2 * (k - 0.5)
            if r.offsets:
                ax.scatter(1000 * np.array(r.offsets), np.full(len(r.offsets), y), s=40,
                           color=colour, label=setting if not ax.get_legend_handles_labels()[1]
                           or setting not in ax.get_legend_handles_labels()[1] else None)
            else:
                ax.text(2, y, f"{setting}: no plan", fontsize=7, color=colour, va="center")
        ax.set_yticks(range(len(sub)), [_label(r.threshold) for r in sub])
    ax.axvline(handle_mm, color="0.5", ls=":", lw=1)
    ax.text(handle_mm, -0.6, " blade", fontsize=8, color="0.4")
    ax.set_xlim(0, handle_mm + 10)
    ax.set_xlabel("top grasp offset along the handle from the butt (mm)")
    ax.set_ylabel("cost threshold")
    ax.legend(fontsize=8)
    _save(fig, path)


# --- the report --------------------------------------------------------------------------


def run(root: Path, docs: Path | None, seeds: int = 10, knife_seeds: int = 3,
        draws: int = 100, say: Callable[[str], None] = print) -> str:
    """All three experiments; writes figures and the markdown section when ``docs`` is set
    and returns the markdown."""
    start = time.perf_counter()
    surf = surfaces_experiment(root, seeds, say=say)
    trade = weights_tradeoff(root, draws=draws)
    say("nut trade-off computed")
    plans, searches = weights_planner(root, say=say)
    knife = knife_experiment(root, knife_seeds, say=say)
    total = time.perf_counter() - start
    text = "\n".join([
        BEGIN,
        f"Written by `lgpforce bench robust --seeds {seeds}` on {platform.machine()} / "
        f"Python {platform.python_version()} in {total:.0f} s.", "",
        "### Bottle: fixturing surface against the cost threshold", "",
        "![surfaces](images/robust_surfaces.png)", "", surfaces_table(surf, seeds), "",
        "### Nut: weight fixturing against grasp robustness", "",
        "![weights](images/robust_weights.png)", "", tradeoff_table(trade), "",
        "The planner on `problems/nut_three_weights.yaml` (each weight's plan, nominal "
        "solve, and the search):", "", weights_planner_tables(plans, searches), "",
        "### Knife: top-grasp offset against the cost threshold", "",
        "![knife](images/robust_knife.png)", "", knife_table(knife), "",
        END])
    if docs is not None:
        images = docs / "images"
        images.mkdir(parents=True, exist_ok=True)
        surfaces_figure(surf, images / "robust_surfaces.png")
        tradeoff_figure(trade, images / "robust_weights.png")
        knife_figure(knife, images / "robust_knife.png")
        page = docs / "robustness.md"
        old = page.read_text() if page.exists() else f"# Robust planning\n\n{BEGIN}\n{END}\n"
        if BEGIN in old and END in old:
            head, rest = old.split(BEGIN, 1)
            tail = rest.split(END, 1)[1]
            page.write_text(head + text + tail)
        else:
            page.write_text(old.rstrip() + "\n\n" + text + "\n")
    return text

