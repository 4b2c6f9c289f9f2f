"""Controller export (lgpforce.execution): the exported impedance setpoints reproduce the planned
wrench through the documented offset-force model (linear and a calibration table, each checked
against an independent computation), bad calibration files are rejected clearly, and the JSON /
CSV files carry what docs/execution.md promises."""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from lgpforce import execution as ex
from lgpforce.cli import add_export_parser
from lgpforce.kinematics import numeric_frame_pose
from lgpforce.nlp import SolveOptions
from lgpforce.problem import load_problem
from lgpforce.robots import load_arm
from lgpforce.search import solve_within

ROOT = Path(__file__).resolve().parents[1]
RED_MAT = ("pick left bottle side; place left bottle red_mat; contact_twist left palm cap bottle; "
           "remove_cap left cap bottle top")


@pytest.fixture(scope="module")
def red_plan():
    problem = load_problem(ROOT / "problems" / "bottle_robust_surfaces.yaml")
    result = solve_within(problem, RED_MAT, SolveOptions(seed=0), math.inf)
    assert result.solved, result.reasons
    return result.plan, problem


def _pose(v):
    """[x, y, z, qx, qy, qz, qw] -> 4x4 with scipy (independent of the package's helpers)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(v[3:]).as_matrix()
    T[:3, 3] = v[:3]
    return T


def _spring_error(T_K, T_target):
    """A linear spring of the K frame: translation and rotation vector from K to the target, in
    K's axes (scipy's rotation vector)."""
    dp = T_K[:3, :3].T @ (T_target[:3, 3] - T_K[:3, 3])
    dr = Rotation.from_matrix(T_K[:3, :3].T @ T_target[:3, :3]).as_rotvec()
    return np.concatenate([dp, dr])


# --- the offset-force relation ----------------------------------------------------------------


def test_linear_setpoints_reproduce_the_planned_wrench(red_plan):
    plan, problem = red_plan
    doc = ex.export(plan, problem, "json", model=ex.ExecutionModel())
    assert len(doc["operations"]) == len(plan["forceful_operations"]) == 1
    for op, planned in zip(doc["operations"], plan["forceful_operations"], strict=True):
        w = np.array(planned["exerted_wrench_local"])
        assert np.allclose(op["expected_wrench_K"], w, atol=1e-12)
        # the K frame is the certificate's task frame
        assert np.allclose(_pose(op["frames"]["K_world"]), _pose(planned["task_frame"]),
                           atol=1e-9)
        K = np.array(op["stiffness_K"])
        assert np.all(K > 0)
        assert np.allclose(op["damping_K"], 2 * np.sqrt(K))
        # a linear spring blocked at the contact, pulled to the exported target, pushes with w
        hold = next(ph for ph in op["phases"] if ph["phase"] == "hold")
        e = _spring_error(_pose(op["frames"]["K_world"]), _pose(hold["target_K_world"]))
        assert np.allclose(K * e, w, rtol=1e-9, atol=1e-9)
        assert np.allclose(op["offset_K"], w / K, atol=1e-12)
        assert np.allclose(op["reproduced_wrench_K"], w, atol=1e-9)
        # the TCP target is the K target carried back through the hand's fixed ee_T_K
        T_tcp = _pose(hold["target_K_world"]) @ np.linalg.inv(_pose(op["frames"]["ee_T_K"]))
        assert np.allclose(_pose(hold["target_tcp_world"]), T_tcp, atol=1e-9)


def test_sign_conventions_of_a_push_twist(red_plan):
    plan, problem = red_plan
    op = ex.setpoints(plan, problem)[0]
    w = op.wrench_K
    assert w[2] < 0 and w[5] > 0  # the palm pushes down (-z of the cap frame) and twists +z
    T_target = op.target
    # the target lies below the contact (inside the cap) and is turned the way of the twist
    assert T_target[2, 3] < op.T_K[2, 3] - 0.01
    turn = Rotation.from_matrix(op.T_K[:3, :3].T @ T_target[:3, :3]).as_rotvec()
    assert turn[2] > 0 and abs(turn[0]) < 1e-12 and abs(turn[1]) < 1e-12
    # base-frame matrices: R diag(K) R^T, symmetric positive definite
    Kb, Db = op.matrices_base()
    R = op.base[:3, :3].T @ op.T_K[:3, :3]
    assert np.allclose(Kb[:3, :3], R @ np.diag(op.stiffness[:3]) @ R.T)
    assert np.allclose(Kb, Kb.T) and np.all(np.linalg.eigvalsh(Kb) > 0)
    assert np.allclose(Db[3:, 3:], R @ np.diag(2 * np.sqrt(op.stiffness[3:])) @ R.T)
    names = [ph.name for ph in op.phases]
    assert names == ["approach", "make_contact", "ramp", "hold", "unload", "retreat"]
    guard = op.phases[1].guard
    assert guard["type"] == "force_above" and 0 < guard["threshold"] <= 0.5 * -w[2]


def _table_force(rows, k, d):
    """Independent forward model of a table: interpolate each stiffness level's curve (through
    the origin) and blend linearly in stiffness."""
    levels = sorted({r[0] for r in rows})
    lo = max(x for x in levels if x <= k)
    hi = min(x for x in levels if x >= k)

    def curve(level):
        pts = sorted([(0.0, 0.0)] + [(o, f) for s, o, f in rows if s == level])
        return np.interp(abs(d), [p[0] for p in pts], [p[1] for p in pts])

    t = 0.0 if hi == lo else (k - lo) / (hi - lo)
    return math.copysign((1 - t) * curve(lo) + t * curve(hi), d)


def test_calibration_table_setpoints_reproduce_the_planned_wrench(red_plan, tmp_path):
    plan, problem = red_plan
    # a stiffening spring measured at two stiffness levels, translational and rotational rows
    trans = [(k, d, k * d * (1 + 8 * d)) for k in (1000.0, 3000.0)
             for d in (0.005, 0.01, 0.02, 0.04, 0.08, 0.12)]
    rot = [(k, d, k * d * (1 + 2 * d)) for k in (5.0, 40.0) for d in (0.02, 0.05, 0.1, 0.2)]
    path = tmp_path / "offsets.csv"
    with path.open("w") as fh:
        fh.write("# measured on the bench, 5 runs averaged\nstiffness,offset,force,axis\n")
        for k, d, f in trans:
            fh.write(f"{k},{d},{f},translational\n")
        for k, d, f in rot:
            fh.write(f"{k},{d},{f},rotational\n")
    table = ex.CalibrationTable.from_csv(path)
    stiff = (1500.0, 1500.0, 2500.0, 10.0, 10.0, 20.0)  # between the calibrated levels
    model = ex.ExecutionModel(offsets=table, stiffness=ex.StiffnessPolicy(fixed=stiff))
    doc = ex.export(plan, problem, "json", model=model)
    linear = ex.export(plan, problem, "json", model=replace(model, offsets=ex.LinearOffsetModel()))
    for op, lin in zip(doc["operations"], linear["operations"], strict=True):
        w = np.array(op["expected_wrench_K"])
        hold = next(ph for ph in op["phases"] if ph["phase"] == "hold")
        e = _spring_error(_pose(op["frames"]["K_world"]), _pose(hold["target_K_world"]))
        for i in range(6):
            rows = trans if i < 3 else rot
            assert _table_force(rows, stiff[i], e[i]) == pytest.approx(w[i], rel=1e-9, abs=1e-9)
        assert op["offset_model"] == ["calibration"] * 6
        # the stiffening spring needs less offset than the linear model for the same push
        assert abs(op["offset_K"][2]) < abs(lin["offset_K"][2]) - 1e-3
        assert np.allclose(op["reproduced_wrench_K"], w, atol=1e-9)


def test_calibration_table_interpolates_and_inverts():
    rows = [{"stiffness": 100, "offset": 0.1, "force": 10}, {"stiffness": 100, "offset": 0.2,
                                                              "force": 30},
            {"stiffness": 300, "offset": 0.1, "force": 30}, {"stiffness": 300, "offset": 0.2,
                                                              "force": 90}]
    t = ex.CalibrationTable.from_rows(rows)
    # at a calibrated level: piecewise linear through the origin
    assert t.wrench(2, 100, 0.05) == pytest.approx(5.0)
    assert t.wrench(2, 100, 0.15) == pytest.approx(20.0)
    # halfway in stiffness: the mean of both curves; odd in the sign
    assert t.wrench(0, 200, 0.15) == pytest.approx(0.5 * (20 + 60))
    assert t.wrench(0, 200, -0.15) == pytest.approx(-40.0)
    for k, f in ((100, 25.0), (150, 33.0), (300, -60.0)):
        assert t.wrench(1, k, t.offset(1, k, f)) == pytest.approx(f)
    # no rotational rows: rotational axes use the linear fallback
    assert not t.covers(5)
    assert t.offset(5, 10.0, 0.5) == pytest.approx(0.05)
    with pytest.raises(ex.CalibrationError, match="outside the calibrated range"):
        t.offset(2, 50, 5.0)
    with pytest.raises(ex.CalibrationError, match="exceeds the calibrated range"):
        t.offset(2, 100, 31.0)
    ext = ex.CalibrationTable.from_rows(rows, extrapolate=True)
    assert ext.wrench(2, 100, ext.offset(2, 100, 50.0)) == pytest.approx(50.0)


@pytest.mark.parametrize(("text", "message"), [
    ("", "empty table"),
    ("stiffness,offset\n100,0.1\n", "lacks column(s) force"),
    ("stiffness,offset,force,note\n100,0.1,10,x\n", "unknown column(s) 'note'"),
    ("stiffness,offset,force\n", "no data rows"),
    ("stiffness,offset,force\n100,0.1,10\n100,abc,20\n", "line 3: offset: expected a number"),
    ("stiffness,offset,force\n100,0.1\n", "line 2: expected 3 values"),
    ("stiffness,offset,force\n-5,0.1,10\n-5,0.2,20\n", "stiffness: expected a number > 0"),
    ("stiffness,offset,force\n100,0.1,nan\n100,0.2,20\n", "expected a finite number"),
    ("stiffness,offset,force\n100,-0.1,10\n100,0.2,20\n", "offset: expected a magnitude >= 0"),
    ("stiffness,offset,force\n100,0.1,10\n100,0.2,5\n", "force must increase"),
    ("stiffness,offset,force\n100,0.1,10\n100,0.1,12\n", "appears twice"),
    ("stiffness,offset,force\n100,0,2\n100,0.1,10\n", "force at offset 0 must be 0"),
    ("stiffness,offset,force\n100,0.1,10\n", "at least two measurements"),
    ("stiffness,offset,force,axis\n100,0.1,10,w\n100,0.2,20,w\n", "axis: expected one of"),
])
def test_bad_calibration_files_are_rejected(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ex.CalibrationError) as err:
        ex.CalibrationTable.from_csv(path)
    assert message in str(err.value)
    assert str(path) in str(err.value)


def test_missing_calibration_file_and_cli_error(red_plan, tmp_path, capsys):
    with pytest.raises(ex.CalibrationError, match="file not found"):
        ex.CalibrationTable.from_csv(tmp_path / "nope.csv")
    plan, _problem = red_plan
    plan_path = tmp_path / "plan.json"
    plan_path.write_text(json.dumps(plan))
    bad = tmp_path / "bad.csv"
    bad.write_text("stiffness,offset,force\n100,0.1,10\n100,0.2,5\n")
    parser = argparse.ArgumentParser()
    add_export_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["export", str(plan_path), "--out", str(tmp_path / "x.json"),
                              "--calibration", str(bad)])
    assert args.func(args) == 2
    assert "force must increase" in capsys.readouterr().err
    args = parser.parse_args(["export", str(plan_path), "--out", str(tmp_path / "x.json")])
    assert args.func(args) == 0
    assert (tmp_path / "x.json").is_file()


# --- the files --------------------------------------------------------------------------------


def test_json_export_has_the_documented_layout(red_plan, tmp_path):
    plan, problem = red_plan
    out = tmp_path / "exec.json"
    doc = ex.export(plan, problem, "json", out)
    assert json.loads(out.read_text()) == json.loads(json.dumps(doc))
    assert doc["format"] == "lgpforce-execution" and doc["version"] == 1
    for key in ("source", "conventions", "model", "robots", "duration", "segments",
                "joint_trajectories", "operations"):
        assert key in doc
    kinds = [s["kind"] for s in doc["segments"]]
    assert kinds.count("cartesian_impedance") == 1 and "gripper" in kinds
    starts = [s["t_start"] for s in doc["segments"]]
    assert starts == sorted(starts)
    for s in doc["segments"]:
        assert s["t_end"] >= s["t_start"]
    # the joint trajectory starts at keyframe 0, is time-ordered, and ends at the plan's end
    pts = doc["joint_trajectories"]["left"]["points"]
    times = [p["time_from_start"] for p in pts]
    assert times == sorted(times) and times[-1] == pytest.approx(doc["duration"])
    assert np.allclose(pts[0]["positions"], plan["keyframes"][0]["q"]["left"])
    assert np.allclose(pts[-1]["positions"], plan["keyframes"][-1]["q"]["left"], atol=1e-9)
    # the joint motion into the forceful keyframe stops at the approach pose: the TCP 3 cm above
    # the contact along the task frame's z (Pinocchio forward kinematics)
    op = doc["operations"][0]
    model = load_arm("panda", plan["robots"][0]["finger_opening"])
    T_app = numeric_frame_pose(model, np.array(op["q_approach"]), "panda_hand_tcp",
                               pin.SE3.Identity()).homogeneous
    T_contact = numeric_frame_pose(model, np.array(op["q_contact"]), "panda_hand_tcp",
                                   pin.SE3.Identity()).homogeneous
    T_K = _pose(op["frames"]["K_world"])
    assert np.allclose(T_app[:3, 3] - T_contact[:3, 3], 0.03 * T_K[:3, 2], atol=1e-5)
    assert np.allclose(T_app[:3, :3], T_contact[:3, :3], atol=1e-5)
    approach = next(ph for ph in op["phases"] if ph["phase"] == "approach")
    assert np.allclose(_pose(approach["target_tcp_base"]), T_app, atol=1e-5)
    assert any(np.allclose(p["positions"], op["q_approach"]) for p in pts)


def test_csv_export_writes_loadable_tables(red_plan, tmp_path):
    plan, problem = red_plan
    files = ex.export(plan, problem, "csv", tmp_path / "exec.csv")
    assert set(files) == {"joints.csv", "setpoints.csv", "segments.csv"}
    for name in files:
        assert (tmp_path / f"exec_{name}").read_text() == files[name]
    joints = list(csv.DictReader(io.StringIO(files["joints.csv"])))
    assert {"robot", "time_from_start", "q1", "q7", "qd7"} <= set(joints[0])
    setpoints = list(csv.DictReader(io.StringIO(files["setpoints.csv"])))
    hold = next(r for r in setpoints if r["phase"] == "hold")
    doc = ex.export(plan, problem, "json")
    op = doc["operations"][0]
    assert float(hold["wrench_K_fz"]) == pytest.approx(op["expected_wrench_K"][2])
    assert float(hold["K_z"]) == pytest.approx(op["stiffness_K"][2], rel=1e-5)
    ph = next(p for p in op["phases"] if p["phase"] == "hold")
    got = [float(hold[f"tcp_base_{c}"]) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    assert np.allclose(got, ph["target_tcp_base"], atol=1e-8)


def test_stiffness_policy_and_problem_sidecar(red_plan, tmp_path):
    policy = ex.StiffnessPolicy()
    K = policy.choose([0.0, 0.0, -91.4, 0.0, 0.0, 0.4], ex.LinearOffsetModel())
    assert K[2] == pytest.approx(3000.0)  # 91.4 / 0.02 clipped at the stiffest setting
    assert K[5] == pytest.approx(5.0)  # 0.4 / 0.1 raised to the softest setting
    assert K[0] == pytest.approx(200.0) and K[3] == pytest.approx(10.0)  # unloaded: hold
    with pytest.raises(ValueError, match="6 positive numbers"):
        ex.StiffnessPolicy(fixed=(1.0, 2.0))
    _plan, problem = red_plan
    side = tmp_path / "p.offsets.csv"
    side.write_text("stiffness,offset,force\n100,0.1,10\n100,0.2,20\n300,0.1,30\n300,0.2,60\n")
    model = ex.model_for_problem(problem.model_copy(update={"source": str(tmp_path / "p.yaml")}))
    assert isinstance(model.offsets, ex.CalibrationTable)
    assert isinstance(ex.model_for_problem(problem, "linear").offsets, ex.LinearOffsetModel)
