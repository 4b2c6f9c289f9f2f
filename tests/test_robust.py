"""Robust planning: Monte Carlo estimates against closed forms, seeds, cost thresholds."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from lgpforce import load_problem, solve_skeleton
from lgpforce import mechanics as mech
from lgpforce.problem import Box, Cylinder
from lgpforce.robust import (
    MarginLadder,
    Perturbation,
    certify,
    cost_of,
    edge_distance,
    format_cost,
    margin_for,
    operator_estimate,
    plan_cost,
    wilson_interval,
)
from lgpforce.search import search
from lgpforce.spatial import homogeneous, pose_to_list

SURFACES = "problems/bottle_robust_surfaces.yaml"
TABLE = "contact_twist left palm cap bottle; remove_cap left cap bottle"


def _grasp_joint(twist: float, mu: float, N: float, r: float, edge: float | None = None,
                 kind: str = "grasp", force: float = 0.0) -> dict:
    """A synthetic two-pad grasp (frame = world, normal = y) loaded by a fixed twist about
    its normal and a tangential force along x."""
    params = {"mu": mu, "N": N, "r": r, "pads": mech.PADS[mech.JointKind(kind)]}
    if edge is not None:
        params["edge"] = edge
    w = [force, 0.0, 0.0, 0.0, twist, 0.0]
    return {"name": "grasp", "type": kind, "frame": pose_to_list(np.eye(4)),
            "parameters": params, "load_terms": [
                {"label": "load", "sign": 1.0, "wrench_world": w, "kind": "gravity"}]}


def _estimate(joint: dict, model: Perturbation, n: int, seed: int = 0):
    return operator_estimate([(joint, None)], [], 1, "test", model,
                             np.random.default_rng(seed), n)


def test_friction_only_matches_closed_form():
    # stable iff twist <= 0.6 r n mu' N, mu' = mu + U[-d, d]  =>  P = (mu + d - mu*) / 2d
    mu, d, N, r = 0.5, 0.1, 40.0, 0.01
    twist = 0.6 * r * 2 * N * 0.47  # needs mu' >= 0.47
    mu_star = twist / (0.6 * r * 2 * N)
    exact = (mu + d - mu_star) / (2 * d)
    assert 0.2 < exact < 0.8
    model = Perturbation(friction=d, wrench_scale=(1.0, 1.0), offset_grasp=0.0, samples=20000)
    joint = _grasp_joint(twist, mu, N, r)
    est = _estimate(joint, model, 20000)
    assert abs(est.probability - exact) < 4 * math.sqrt(exact * (1 - exact) / 20000)
    # the reported 95% interval covers the exact value in about 95% of seeds
    covered = [(lambda e: e.interval[0] <= exact <= e.interval[1])(
        _estimate(joint, model, 2000, seed)) for seed in range(300)]
    assert 0.92 <= np.mean(covered) <= 0.98


def test_frame_offset_shrinks_the_contact_as_a_disc_in_a_square():
    # a pure twist about the normal: the offset moves no moment onto the normal, but the
    # pad circle at the moved centre must stay on the face: r' = e - |delta| must exceed
    # r* = twist / (0.6 mu N n); P = area of the disc |delta| <= e - r* in the square [-a, a]^2
    mu, N, r, a, edge = 0.6, 40.0, 0.02, 0.01, 0.02
    twist = 0.6 * 0.012 * 2 * mu * N  # r* = 12 mm, so |delta| <= 8 mm
    rho = edge - 0.012
    exact = math.pi * rho ** 2 / (2 * a) ** 2
    model = Perturbation(friction=0.0, wrench_scale=(1.0, 1.0), offset_grasp=a)
    est = _estimate(_grasp_joint(twist, mu, N, r, edge=edge), model, 20000, seed=3)
    assert abs(est.probability - exact) < 4 * math.sqrt(exact * (1 - exact) / 20000)


def test_wrench_scale_only_and_extra_force_is_not_scaled():
    # an exerted wrench = task twist (scaled by s ~ U[0.5, 1.5]) + a tangential extra force
    # (a command, not scaled): stable iff fx^2/(2 mu N)^2 + (s t / (0.6 r 2 mu N))^2 <= 1
    mu, N, r, fx = 0.5, 40.0, 0.01, 20.0
    cap = 2 * mu * N
    t = 0.6 * r * cap * math.sqrt(1 - (fx / cap) ** 2)  # the largest twist at s = 1
    task = [0.0, 0.0, 0.0, 0.0, t, 0.0]
    op = {"task_frame": pose_to_list(np.eye(4)), "task_wrench": task}
    joint = _grasp_joint(0.0, mu, N, r)
    joint["load_terms"] = [{"label": "exerted", "sign": 1.0, "kind": "exerted", "operation": 0,
                            "wrench_world": [fx, 0.0, 0.0, 0.0, t, 0.0]}]
    model = Perturbation(friction=0.0, wrench_scale=(0.5, 1.5), offset_grasp=0.0)
    est = operator_estimate([(joint, 0)], [op], 1, "test", model, np.random.default_rng(1),
                            20000)
    # P[s <= 1] = 0.5 exactly; scaling the extra force too would give the same here, so check
    # a joint where only the extra force acts: it never fails under any scale
    assert est.interval[0] <= 0.5 <= est.interval[1]
    joint["load_terms"][0]["wrench_world"] = [0.9 * cap, 0.0, 0.0, 0.0, 0.0, 0.0]
    op["task_wrench"] = [0.0] * 6
    est = operator_estimate([(joint, 0)], [op], 1, "test", model, np.random.default_rng(1),
                            2000)
    assert est.probability == 1.0


def test_certain_failure_costs_infinity():
    model = Perturbation(friction=0.05, wrench_scale=(1.0, 1.0), offset_grasp=0.0)
    est = _estimate(_grasp_joint(5.0, 0.5, 40.0, 0.01), model, 500)
    assert est.probability == 0.0
    assert math.isinf(est.cost) and format_cost(est.cost) == "infinity"
    assert est.to_dict()["cost"] == "infinity"
    assert cost_of(1.0) == 0.0 and wilson_interval(500, 500)[1] == 1.0


def test_edge_distance_by_hand():
    cyl = Cylinder(type="cylinder", radius=0.03, height=0.1)
    T = homogeneous(np.eye(3), np.array([0.4, 0.1, 0.0]))
    # a contact frame under the bottle (y up): the base disc's rim is R away
    F = homogeneous(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float), T[:3, 3])
    assert edge_distance(cyl, T, F) == pytest.approx(0.03)
    # a side grasp 2 cm below the top (tcp x axis vertical): 2 cm to the top rim
    G = homogeneous(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float),
                    T[:3, 3] + [0.0, 0.0, 0.08])
    assert edge_distance(cyl, T, G) == pytest.approx(0.02)
    box = Box(type="box", size=[0.26, 0.02, 0.03])
    # a top grasp on a handle 1.5 cm from its butt (x axis along the handle)
    H = homogeneous(np.eye(3), np.array([-0.13 + 0.015, 0.0, 0.015]))
    assert edge_distance(box, np.eye(4), H) == pytest.approx(0.015)


def test_margin_level_from_threshold():
    assert margin_for(math.inf, 1) == 0.0
    assert margin_for(0.0, 1) == 1.0
    assert margin_for(0.5, 1) == pytest.approx(2 * math.exp(-0.5) - 1)
    assert margin_for(0.5, 2) > margin_for(0.5, 1)  # the budget is split between operations
    ladder = MarginLadder(0.3, 1)
    assert ladder.level == 0.0  # the nominal program first
    first = ladder.after(too_costly=True)  # its plan too costly: the threshold's level
    assert first == margin_for(0.3, 1)
    lower = ladder.after(too_costly=False)  # infeasible: ask less
    assert 0.0 < lower < first
    higher = ladder.after(too_costly=True)  # too costly: ask more, below the failed level
    assert lower < higher < first
    assert ladder.after(True) is None  # four tries
    # a nominal program that is infeasible ends the ladder: tightening only adds constraints
    assert MarginLadder(0.3, 1).after(too_costly=False) is None
    # a threshold whose level is ~0 (p = exp(-1) < 1/2) still tightens a too costly plan
    assert margin_for(1.0, 1) == 0.0 and MarginLadder(1.0, 1).after(too_costly=True) == 0.5


@pytest.fixture(scope="module")
def surfaces():
    return load_problem(SURFACES)


def test_same_seed_same_plan_and_numbers(surfaces):
    a = solve_skeleton(surfaces, TABLE)
    b = solve_skeleton(surfaces, TABLE)
    assert a.solved and b.solved
    assert a.plan["keyframes"] == b.plan["keyframes"]
    assert a.plan["robustness"]["operators"] == b.plan["robustness"]["operators"]
    again = certify(a.plan, surfaces, seed=0)
    assert again.to_dict()["operators"] == a.plan["robustness"]["operators"]
    other = certify(a.plan, surfaces, seed=7)
    assert other.operators[0].successes != again.operators[0].successes


def test_threshold_moves_the_bottle_to_the_mats(surfaces):
    """Paper Sec. 7.2.1: no threshold uses the (brittle) table; a threshold moves the bottle
    to a mat; the tightest threshold only to the high-friction red mat."""
    choices, plans = {}, {}
    for threshold in (math.inf, 0.3, 0.1):
        result = search(surfaces, max_length=5, cost_threshold=threshold)
        assert result.solved, result.stop
        fix = result.plan["forceful_operations"][0]["decision"]["fixturing"]
        choices[threshold] = fix
        plans[threshold] = result.plan
        assert plan_cost(result.plan) <= threshold
    assert choices[math.inf] == "surface on table"
    assert plan_cost(plans[math.inf]) > 0.5  # brittle: the threshold has to reject it
    assert choices[0.3] in ("surface on blue_mat", "surface on red_mat")
    assert choices[0.1] == "surface on red_mat"
    # the reported cost re-estimated with a fresh seed and 10x the samples
    for threshold in (0.3, 0.1):
        plan = plans[threshold]
        fresh = certify(plan, surfaces, samples=20000, seed=12345)
        lo, hi = plan["robustness"]["cost_interval"]
        lo, hi = float(lo), float(hi)
        # (1e-3 in cost = 0.1% in probability: the resolution of a 2,000-sample estimate
        # near P = 1, where one failure more or less moves the interval's end)
        assert lo - 1e-3 <= fresh.cost <= hi + 1e-3, (threshold, lo, fresh.cost, hi)


def test_cli_threshold_errors_and_best_cost():
    bad = subprocess.run([sys.executable, "-m", "lgpforce", "solve", SURFACES,
                          "--cost-threshold", "-1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--cost-threshold" in bad.stderr
    assert "Traceback" not in bad.stderr
    out = subprocess.run([sys.executable, "-m", "lgpforce", "solve", SURFACES, "--skeleton",
                          TABLE, "--cost-threshold", "0.2"], capture_output=True, text=True)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "best certified cost" in out.stdout or "infeasible" in out.stdout


def test_nut_weight_trade_off_directions():
    """Paper Fig. robustWeight: a heavier weight fixtures the beam more robustly but is harder
    to carry robustly (same draws for every mass)."""
    from pathlib import Path

    from lgpforce.bench_robust import weights_tradeoff

    t = weights_tradeoff(Path("."), masses=np.array([2.0, 5.5]), draws=8, samples=500)
    fix, grasp = np.median(t.fixture, axis=1), np.median(t.grasp, axis=1)
    assert fix[0] > fix[1] + 0.3
    assert grasp[0] < 0.05 < 0.5 < grasp[1]


def test_certify_command(tmp_path, surfaces):
    from lgpforce.plan import save

    result = solve_skeleton(surfaces, TABLE)
    path = tmp_path / "table.json"
    save(result.plan, path)
    out = subprocess.run([sys.executable, "-m", "lgpforce", "certify", str(path), "--samples",
                          "4000", "--seed", "3"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    printed = float(out.stdout.split("certified cost ")[1].split()[0])
    lo, hi = (float(x) for x in result.plan["robustness"]["cost_interval"])
    assert lo - 0.05 <= printed <= hi + 0.05
    bad = subprocess.run([sys.executable, "-m", "lgpforce", "certify", str(path), "--samples",
                          "0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--samples" in bad.stderr


def test_reused_program_gives_the_same_plans(surfaces):
    """A compiled skeleton is built once and reused (other seeds, other margin levels); the
    reuse must not leak state from one solve into the next."""
    from lgpforce.bench import _cold

    sk = "pick left bottle side; place left bottle blue_mat; " + TABLE

    def strip(plan: dict) -> dict:
        rob = {k: v for k, v in plan["robustness"].items() if k != "seconds"}
        return {"keyframes": plan["keyframes"], "ops": plan["forceful_operations"], "rob": rob}

    _cold()  # compiled and built from scratch
    fresh = solve_skeleton(surfaces, sk, margin=0.5)
    _cold()
    solve_skeleton(surfaces, sk, margin=0.2)  # builds the robust program at another level
    reused = solve_skeleton(surfaces, sk, margin=0.5)
    assert fresh.solved and reused.solved
    assert strip(fresh.plan) == strip(reused.plan)
    assert fresh.plan["timing"]["nlp"]["iterations"] == reused.plan["timing"]["nlp"]["iterations"]
    assert reused.plan["robustness"]["margin"] == 0.5
