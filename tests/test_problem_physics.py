"""The numbers in the shipped problem files produce the paper's qualitative outcomes, checked
with the stability models directly (no NLP): each assertion is a hand derivation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from lgpforce import mechanics as mech
from lgpforce.kinematics import numeric_frame_jacobian, numeric_frame_pose, numeric_gravity
from lgpforce.problem import load_problem
from lgpforce.robots import load_arm

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
G = 9.81
#: Contact frame under a round object: y = world z (into the object).
UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def max_push_down(model: pin.Model, q: np.ndarray) -> float:
    """Largest vertical push (N) the arm exerts at its grasp frame at ``q`` within its
    torque limits, including its own gravity: tau = J^T [0,0,-f,0,0,0] + g."""
    J = numeric_frame_jacobian(model, q, "panda_hand_tcp")
    g = numeric_gravity(model, q)
    lim = model.effortLimit
    per_unit = -J[2]  # torque per newton of downward push
    bounds = []
    for a, b, L in zip(per_unit, g, lim, strict=True):
        if abs(a) > 1e-9:  # |a f + b| <= L
            bounds.append(max((L - b) / a, (-L - b) / a))
    return float(min(bounds))


def bottle_surface_value(problem_file: str, surface: str, push: float) -> float:
    problem = load_problem(PROBLEMS / problem_file)
    bottle, cap = problem.object("bottle"), problem.object("cap")
    mu = next(s.mu for s in problem.surfaces if s.name == surface)
    wrench = np.array(problem.task.operations["push_twist"].wrench, float)
    # at the cap top: task wrench plus the extra push, all the way down to the bottle base
    top = np.array([0.0, 0.0, bottle.shape.height + cap.shape.height])
    w_cap = wrench + np.array([0, 0, -push, 0, 0, 0])
    load = mech.transform_wrench(np.eye(3), top, w_cap)
    load += mech.gravity_wrench(bottle.mass + cap.mass, [0.0, 0.0, 0.05])
    w_contact = mech.inverse_transform_wrench(UP, np.zeros(3), load)
    N = mech.normal_force(w_contact)
    return float(mech.limit_surface_value(w_contact, mu, N, bottle.shape.radius))


@pytest.fixture(scope="module")
def panda() -> pin.Model:
    return load_arm()


def test_panda_pushes_on_the_order_of_100N_down(panda: pin.Model) -> None:
    # a palm-down pose over the table in front of the robot
    q = np.array([0.0, 0.35, 0.0, -2.2, 0.0, 2.55, 0.785])
    R = numeric_frame_pose(panda, q, "panda_hand_tcp").rotation
    assert R[2, 2] == pytest.approx(-1.0, abs=0.02)
    assert 60.0 < max_push_down(panda, q) < 250.0  # of the order of 100 N, as DESIGN says


def test_stretched_out_panda_cannot_hold_a_load_it_holds_near_its_base(panda: pin.Model) -> None:
    close = np.array([0.0, -0.3, 0.0, -2.6, 0.0, 2.3, 0.785])
    stretched = np.array([0.0, 1.2, 0.0, -0.3, 0.0, 1.5, 0.785])
    reach = [np.linalg.norm(numeric_frame_pose(panda, q, "panda_hand_tcp").translation[:2])
             for q in (close, stretched)]
    assert reach[0] < 0.45 < 0.75 < reach[1]
    load = 6.0  # kg hanging at the grasp frame
    for q, holds in ((close, True), (stretched, False)):
        J = numeric_frame_jacobian(panda, q, "panda_hand_tcp")
        g = numeric_gravity(panda, q)
        w = np.array([0.0, 0.0, load * G, 0.0, 0.0, 0.0])  # the hand holds the weight up
        value = mech.torque_limit_value(J, w, g, panda.effortLimit)
        assert (value <= 1.0) == holds, (reach, value)


def test_low_friction_table_cannot_fixture_the_bottle_at_the_arms_largest_push() -> None:
    assert bottle_surface_value("bottle_fixturing_two_arms.yaml", "table", 150.0) > 1.0
    # the rubber mat does at a modest push, the table with raised friction at a larger one
    assert bottle_surface_value("bottle_fixturing_two_arms.yaml", "red_mat", 30.0) < 1.0
    assert bottle_surface_value("bottle_fixturing_high_friction_table.yaml", "table",
                                40.0) < 1.0
    assert bottle_surface_value("bottle_fixturing_high_friction_table.yaml", "table", 0.0) > 1.0


def test_robust_setting_table_is_feasible_but_brittle() -> None:
    f = "bottle_robust_surfaces.yaml"
    # feasible on the table only near the arm's push limit (~100 N of its ~150 N); the blue
    # mat needs two thirds of that, the red mat a fifth
    assert bottle_surface_value(f, "table", 100.0) < 1.0 < bottle_surface_value(f, "table", 90.0)
    assert bottle_surface_value(f, "blue_mat", 70.0) < 1.0 < bottle_surface_value(f, "blue_mat",
                                                                                   60.0)
    assert bottle_surface_value(f, "red_mat", 20.0) < 1.0


def test_fingertips_need_four_times_the_push_of_the_palm() -> None:
    problem = load_problem(PROBLEMS / "bottle_pushtwist_mat.yaml")
    tz = problem.task.operations["push_twist"].wrench[5]
    contacts = problem.robot("left").contacts
    need = {name: tz / (mech.TORSION_FACTOR * c.radius * c.mu) for name, c in contacts.items()}
    assert need["fingertips"] == pytest.approx(4 * need["palm"])
    assert need["palm"] < 80.0 < 150.0 < need["fingertips"]


def test_nut_twist_exceeds_the_wrist_but_not_the_spanner_lever(panda: pin.Model) -> None:
    problem = load_problem(PROBLEMS / "nut_weight_spanner.yaml")
    tz = problem.task.operations["twist"].wrench[5]
    assert tz > panda.effortLimit[6]  # a pure twist about the hand axis loads joint 7 fully
    fingers = load_problem(PROBLEMS / "nut_fingers.yaml").task.operations["twist"].wrench[5]
    assert fingers < panda.effortLimit[6]
    spanner = problem.object("spanner")
    lever = spanner.handle.end - spanner.tip.point[0]
    grasp = problem.robot("left").grasp
    # through the spanner the hand pushes sideways: tz / lever, within the pads' friction
    assert tz / lever < 2 * grasp.mu * grasp.normal_force


def _beam_patch(problem_file: str, weight: str | None, offset: float):
    problem = load_problem(PROBLEMS / problem_file)
    beam = problem.object("beam")
    hx, hy = beam.shape.size[0] / 2, beam.shape.size[1] / 2
    corners = np.array([[hx, hy, 0], [-hx, hy, 0], [-hx, -hy, 0], [hx, -hy, 0]], float)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    mu = problem.surfaces[0].mu
    tz = problem.task.operations["twist"].wrench[5]
    fixed = mech.gravity_wrench(beam.mass, [0.0, 0.0, 0.02])
    if weight is not None:
        fixed += mech.gravity_wrench(problem.object(weight).mass, [offset, 0.0, 0.1])
    task = np.array([0, 0, 0, 0, 0, tz], float)
    return corners, normals, mu, fixed, task


def test_bare_beam_slips_under_the_nut_twist_but_holds_a_loose_nut() -> None:
    corners, normals, mu, fixed, task = _beam_patch("nut_weight_spanner.yaml", None, 0.0)
    assert not mech.patch_equilibrium(corners, normals, mu, fixed + task).feasible
    loose = load_problem(PROBLEMS / "nut_fingers.yaml").task.operations["twist"].wrench[5]
    assert mech.patch_equilibrium(corners, normals, mu,
                                  fixed + task * loose / task[5]).feasible


@pytest.mark.parametrize("weight", ["weight_light", "weight_medium", "weight_heavy"])
def test_every_weight_fixtures_the_beam_somewhere(weight: str) -> None:
    corners, normals, mu, fixed, task = _beam_patch("nut_three_weights.yaml", weight, 0.08)
    assert mech.patch_equilibrium(corners, normals, mu, fixed + task).feasible


def test_heavier_weight_fixtures_with_more_margin_but_strains_the_grasp_more() -> None:
    margins, grasp_values = [], []
    problem = load_problem(PROBLEMS / "nut_three_weights.yaml")
    grasp = problem.robot("left").grasp
    for weight in ("weight_light", "weight_medium", "weight_heavy"):
        corners, normals, mu, fixed, task = _beam_patch("nut_three_weights.yaml", weight, 0.08)
        margins.append(mech.patch_scale_margin(corners, normals, mu, fixed, task))
        # side grasp: the weight pulls along the pads (tangential), resisted by friction
        w = np.array([problem.object(weight).mass * G, 0, 0, 0, 0, 0])
        grasp_values.append(float(mech.limit_surface_value(w, grasp.mu, grasp.normal_force,
                                                           grasp.pad_radius, 2)))
    assert margins[0] < margins[1] < margins[2]
    assert grasp_values[0] < grasp_values[1] < grasp_values[2] < 1.0


def test_knife_top_grasp_holds_the_soft_press_only_near_the_blade() -> None:
    problem = load_problem(PROBLEMS / "cutting_knife_top_soft.yaml")
    knife = problem.object("knife")
    grasp = problem.robot("left").grasp
    press = -problem.task.operations["press"].wrench[2]
    values = []
    for x in (knife.handle.end - 0.012, knife.handle.start + 0.012):
        lever = knife.tip.point[0] - x
        # contact normal = knife y; the press's moment about it is torsion on the pads
        w = np.array([press, 0.0, 0.0, 0.0, press * lever, 0.0])
        values.append(float(mech.limit_surface_value(w, grasp.mu, grasp.normal_force,
                                                     grasp.pad_radius, 2)))
    assert values[0] < 1.0 < values[1]
