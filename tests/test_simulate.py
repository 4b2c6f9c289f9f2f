"""Open-loop validation in MuJoCo (lgpforce.simulate): a chain the plan certifies holds in the
simulation, the same plan slips when the surface friction is lowered below its margin (and the
MuJoCo contact model agrees with the limit surface at the boundary), perturbed runs give success
rates in the direction of the predicted probabilities, and the exported impedance program
delivers the planned wrench."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from lgpforce import mechanics as mech
from lgpforce import simulate as sim
from lgpforce.cli import add_simulate_parser
from lgpforce.nlp import SolveOptions
from lgpforce.problem import load_problem
from lgpforce.search import solve_within
from lgpforce.spatial import list_to_pose
from lgpforce.verify import PlanRobots

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "problems" / "bottle_robust_surfaces.yaml"
RED_MAT = ("pick left bottle side; place left bottle red_mat; contact_twist left palm cap bottle; "
           "remove_cap left cap bottle top")
TABLE = "contact_twist left palm cap bottle; remove_cap left cap bottle top"


def _solve(skeleton: str):
    problem = load_problem(PROBLEM)
    result = solve_within(problem, skeleton, SolveOptions(seed=0), math.inf)
    assert result.solved, result.reasons
    return result.plan, problem


@pytest.fixture(scope="module")
def red():
    return _solve(RED_MAT)


@pytest.fixture(scope="module")
def table():
    return _solve(TABLE)


def _twist_keyframe(plan) -> int:
    return plan["forceful_operations"][0]["keyframe"]


def _with_surface_mu(problem, name, mu):
    surfaces = [s.model_copy(update={"mu": mu}) if s.name == name else s
                for s in problem.surfaces]
    return problem.model_copy(update={"surfaces": surfaces})


def test_the_certified_chain_holds_on_the_red_mat(red):
    plan, problem = red
    k = _twist_keyframe(plan)
    r = sim.simulate_operator(plan, problem, k)
    assert r.held, r.failures
    dp, da = r.motion["bottle"]
    assert dp < 1e-3 and da < math.radians(0.2)  # far inside the 2 mm / 1 deg tolerance
    # the palm delivers the certificate's push-twist to the cap (measured at the contact)
    got = np.array(r.delivered[0]["delivered_local"])
    want = np.array(plan["forceful_operations"][0]["exerted_wrench_local"])
    assert np.allclose(got, want, rtol=0.02, atol=0.02)
    # the arm's torques from MuJoCo's own Panda equal the certificate's value
    cert = next(j for j in plan["forceful_operations"][0]["chain"] if j["type"] == "robot_joints")
    assert r.torque_ratio["left"] == pytest.approx(cert["value"], rel=0.02)


def test_low_mat_friction_makes_the_bottle_turn(red):
    plan, problem = red
    k = _twist_keyframe(plan)
    slippery = _with_surface_mu(problem, "red_mat", 0.05)  # certified at 0.8, needs ~0.24
    r = sim.simulate_operator(plan, slippery, k)
    assert not r.held
    assert r.motion["bottle"][1] > math.radians(5)
    assert any(f.startswith("bottle moved") for f in r.failures)


def test_mujoco_contact_agrees_with_the_limit_surface_at_the_boundary(red):
    """The bottle-mat joint: the certificate's normal load N and radius r give the friction mu*
    at which the twist reaches the limit surface; 10 % more holds, 10 % less turns."""
    plan, problem = red
    k = _twist_keyframe(plan)
    op = plan["forceful_operations"][0]
    joint = next(j for j in op["chain"] if j["type"] == "surface_round")
    N, r = joint["parameters"]["N"], joint["parameters"]["r"]
    twist = abs(joint["wrench"][4])  # m_y: about the contact normal
    mu_star = twist / (0.6 * r * N)
    assert mech.limit_surface_value(np.array(joint["wrench"]), mu_star, N, r, 1) == \
        pytest.approx(1.0)
    assert sim.simulate_operator(plan, _with_surface_mu(problem, "red_mat", 1.1 * mu_star),
                                 k).held
    below = sim.simulate_operator(plan, _with_surface_mu(problem, "red_mat", 0.9 * mu_star), k)
    # past the limit the bottle turns until the hand's weak residual stiffness takes the excess
    assert not below.held and below.motion["bottle"][1] > math.radians(2)


def test_perturbed_success_rates_follow_the_predictions(red, table):
    rates = {}
    for name, (plan, problem) in (("red", red), ("table", table)):
        k = _twist_keyframe(plan)
        report = sim.simulate(plan, problem, perturb=40, seed=3, keyframes=[k])
        (op,) = report.operators
        assert op.samples == 40 and op.nominal.held
        assert op.predicted is not None
        rates[name] = (op.rate, op.predicted)
        lo, hi = op.to_dict()["interval"]
        assert lo <= op.rate <= hi
    (red_rate, red_p), (table_rate, table_p) = rates["red"], rates["table"]
    assert red_p > 0.9 and table_p < 0.6  # the planner's view: robust mat, brittle table
    assert red_rate >= 0.9
    assert table_rate <= 0.7
    assert red_rate - table_rate >= 0.3
    # and not only the direction: each within 0.25 of its prediction
    assert abs(red_rate - red_p) < 0.25 and abs(table_rate - table_p) < 0.25


def test_same_seed_same_samples(table):
    plan, problem = table
    k = _twist_keyframe(plan)
    a = sim.simulate(plan, problem, perturb=6, seed=11, keyframes=[k]).operators[0]
    b = sim.simulate(plan, problem, perturb=6, seed=11, keyframes=[k]).operators[0]
    assert a.successes == b.successes and a.failure_counts == b.failure_counts


def test_the_exported_impedance_program_delivers_the_planned_wrench(red):
    plan, problem = red
    k = _twist_keyframe(plan)
    options = sim.SimOptions(drive="impedance", ramp=1.0, hold=2.0)
    r = sim.simulate_operator(plan, problem, k, options=options)
    assert r.held, r.failures
    entry = r.delivered[0]
    assert entry["relative_error_to_plan"] < 0.05
    got = np.array(entry["delivered_local"])
    want = np.array(plan["forceful_operations"][0]["exerted_wrench_local"])
    assert got[2] == pytest.approx(want[2], rel=0.05)  # the push
    assert got[5] == pytest.approx(want[5], rel=0.05)  # the twist


def test_mujoco_panda_statics_match_pinocchio(red):
    plan, problem = red
    op = plan["forceful_operations"][0]
    k = op["keyframe"]
    q = np.array(plan["keyframes"][k]["q"]["left"])
    joint = next(j for j in op["chain"] if j["type"] == "robot_joints")
    W = np.array(joint["transmitted_wrench_world"])
    robot = plan["robots"][0]
    tau = sim.arm_statics(robot["finger_opening"], q, list_to_pose(robot["base"]), W)
    assert np.allclose(tau, joint["tau"], atol=1e-8)
    # and Pinocchio's Jacobian and gravity directly, at a second base pose
    robots = PlanRobots(plan, problem)
    tcp = robots.tcp("left", q)
    from lgpforce.kinematics import numeric_frame_jacobian, numeric_gravity

    J = numeric_frame_jacobian(robots.models["left"], q, "panda_hand_tcp", robots.bases["left"])
    g = numeric_gravity(robots.models["left"], q, robots.bases["left"])
    w_tcp = mech.inverse_transform_wrench(np.eye(3), tcp[:3, 3], W)
    assert np.allclose(tau, mech.joint_torques(J, w_tcp, g), atol=1e-8)


def test_scene_xml_with_the_arms_loads(red):
    plan, problem = red
    xml = sim.scene_xml(plan, problem, _twist_keyframe(plan))
    m = mujoco.MjModel.from_xml_string(xml)
    names = {m.body(i).name for i in range(m.nbody)}
    assert {"obj/bottle", "effector/left", "left/panda_link7"} <= names
    assert m.nmesh >= 8  # the collision STL meshes of the URDF
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    q = plan["keyframes"][_twist_keyframe(plan)]["q"]["left"]
    # MJCF keeps 6 significant digits
    assert d.qpos[m.jnt_qposadr[m.joint("left/panda_joint4").id]] == pytest.approx(q[3], abs=1e-5)


def test_joint_trajectory_playback_tracks(red):
    plan, problem = red
    out = sim.track_trajectory(plan, problem)["left"]
    assert out["max_tracking_error_rad"] < 0.02
    assert 0.1 < out["max_torque_ratio"] < 1.0  # gravity alone loads the shoulder
    assert out["duration_s"] > 10


def test_cli_simulate(red, tmp_path, capsys):
    plan, _problem = red
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(plan))
    parser = argparse.ArgumentParser()
    add_simulate_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "report.json"
    args = parser.parse_args(["simulate", str(path), "--perturb", "3", "--json", str(out)])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "nominal run holds" in text and "predicted P" in text
    report = json.loads(out.read_text())
    assert report["nominal_held"] and len(report["operators"]) == 3
    args = parser.parse_args(["simulate", str(tmp_path / "missing.json")])
    assert args.func(args) == 2
