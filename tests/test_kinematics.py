"""CasADi kinematics and robot loading checked against plain Pinocchio."""

from __future__ import annotations

import math
import os

import casadi as cs
import coal
import numpy as np
import pinocchio as pin
import pytest

from lgpforce.kinematics import (
    ArmKinematics,
    KinematicsError,
    Payload,
    numeric_frame_jacobian,
    numeric_frame_pose,
    numeric_gravity,
)
from lgpforce.robots import (
    RobotModelError,
    example_robot_data_share,
    load_arm,
    load_arm_with_geometry,
    load_urdf_model,
    robot_urdf,
)

TOL = 1e-9
FRAMES = ("panda_hand_tcp", "panda_link4", "panda_leftfinger")
N_CONFIGS = 120

BASES = {
    "identity": pin.SE3.Identity(),
    "rotated": pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.5, 1.2), np.array([0.4, -0.2, 0.75])),
}


def random_configs(model: pin.Model, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(model.lowerPositionLimit, model.upperPositionLimit, size=(n, model.nq))


def reference_model(model: pin.Model, base: pin.SE3) -> pin.Model:
    """Model copy whose universe is the world: the base composed into joint 1's placement."""
    children = [j for j in range(1, model.njoints) if model.parents[j] == 0]
    assert children == [1], "reference construction assumes a single root joint"
    ref = model.copy()
    ref.jointPlacements[1] = base * model.jointPlacements[1]
    ref.gravity = pin.Motion(np.array([0.0, 0.0, -9.81]), np.zeros(3))
    return ref


@pytest.fixture(scope="module")
def panda() -> pin.Model:
    return load_arm()


# ---------------------------------------------------------------- robots.py
def test_load_arm_panda_dimensions_and_limits(panda: pin.Model) -> None:
    assert panda.nq == 7 and panda.nv == 7
    assert list(panda.names)[1:] == [f"panda_joint{i}" for i in range(1, 8)]
    kin = ArmKinematics(panda)
    assert kin.nq == 7
    assert kin.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    np.testing.assert_allclose(kin.torque_limit, [87, 87, 87, 87, 12, 12, 12])
    assert np.all(kin.lower < kin.upper)
    np.testing.assert_allclose(kin.upper[3], -0.0698)
    for name in ("panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger"):
        assert panda.existFrame(name)


def test_load_arm_returns_independent_copies() -> None:
    a = load_arm()
    a.effortLimit[:] = 0.0
    a.jointPlacements[1] = pin.SE3(pin.exp3(np.array([0.1, 0.2, 0.3])), np.ones(3))
    b = load_arm()
    np.testing.assert_allclose(b.effortLimit, [87, 87, 87, 87, 12, 12, 12])
    assert not np.allclose(b.jointPlacements[1].homogeneous, a.jointPlacements[1].homogeneous)


@pytest.mark.parametrize("opening", [0.0, 0.03, 0.04])
def test_finger_locking_matches_unreduced_model(opening: float) -> None:
    reduced = load_arm(finger_opening=opening)
    full = load_urdf_model("panda")
    assert full.nq == 9
    rd, fd = reduced.createData(), full.createData()
    for q in random_configs(reduced, 5, seed=3):
        q_full = np.concatenate([q, [opening, opening]])
        pin.framesForwardKinematics(reduced, rd, q)
        pin.framesForwardKinematics(full, fd, q_full)
        for name in ("panda_leftfinger", "panda_rightfinger", "panda_hand_tcp"):
            got = rd.oMf[reduced.getFrameId(name)].homogeneous
            want = fd.oMf[full.getFrameId(name)].homogeneous
            np.testing.assert_allclose(got, want, atol=1e-12)
        hand = rd.oMf[reduced.getFrameId("panda_hand")]
        left = hand.actInv(rd.oMf[reduced.getFrameId("panda_leftfinger")])
        right = hand.actInv(rd.oMf[reduced.getFrameId("panda_rightfinger")])
        np.testing.assert_allclose(left.translation, [0.0, opening, 0.0584], atol=1e-12)
        np.testing.assert_allclose(right.translation, [0.0, -opening, 0.0584], atol=1e-12)
    # Locked finger masses stay in the model: reduced gravity equals full gravity.
    q = random_configs(reduced, 1, seed=4)[0]
    g_red = pin.computeGeneralizedGravity(reduced, rd, q)
    g_full = pin.computeGeneralizedGravity(full, fd, np.concatenate([q, [opening, opening]]))
    np.testing.assert_allclose(g_red, g_full[:7], atol=1e-10)


@pytest.mark.parametrize("opening", [-0.001, 0.041, math.nan, math.inf, "wide", None])
def test_bad_finger_opening_raises(opening: object) -> None:
    with pytest.raises(RobotModelError, match="finger_opening"):
        load_arm(finger_opening=opening)  # type: ignore[arg-type]


def test_robot_urdf_resolution(tmp_path: os.PathLike[str]) -> None:
    path = robot_urdf("panda")
    assert path.is_file() and path.name == "panda.urdf"
    assert (example_robot_data_share() / "example-robot-data" / "robots").is_dir()
    # where the wheel puts it is where its list of installed files says it is
    from lgpforce.robots import _share_from_files

    assert example_robot_data_share() == _share_from_files()
    assert robot_urdf(str(path)) == path.resolve()
    with pytest.raises(RobotModelError, match=r"unknown robot model 'ur99'.*panda"):
        robot_urdf("ur99")
    with pytest.raises(RobotModelError, match="URDF file not found"):
        robot_urdf(os.path.join(os.fspath(tmp_path), "missing.urdf"))
    with pytest.raises(RobotModelError, match="unknown robot model"):
        load_arm("ur99")


def test_load_arm_with_geometry_consistent(panda: pin.Model) -> None:
    model, collision, visual = load_arm_with_geometry(finger_opening=0.02)
    assert model.nq == 7
    assert collision.ngeoms > 0 and visual.ngeoms > 0
    for geom in list(collision.geometryObjects) + list(visual.geometryObjects):
        assert geom.parentJoint < model.njoints
        if isinstance(geom.geometry, coal.BVHModelBase):  # a mesh, not a primitive
            assert os.path.isfile(geom.meshPath), geom.meshPath
    meshes = [g for g in visual.geometryObjects if isinstance(g.geometry, coal.BVHModelBase)]
    assert len(meshes) == visual.ngeoms  # every visual of the Panda is a resolved mesh
    q = random_configs(model, 1, seed=5)[0]
    data, cdata = model.createData(), collision.createData()
    pin.framesForwardKinematics(model, data, q)
    pin.updateGeometryPlacements(model, data, collision, cdata, q)
    assert len(cdata.oMg) == collision.ngeoms
    # The same kinematics as load_arm at that opening.
    ref = load_arm(finger_opening=0.02)
    rd = ref.createData()
    pin.framesForwardKinematics(ref, rd, q)
    fid = ref.getFrameId("panda_leftfinger")
    np.testing.assert_allclose(data.oMf[fid].homogeneous, rd.oMf[fid].homogeneous, atol=1e-12)
    # A finger collision geometry moves with the locked opening: 0.02 m along the hand's y.
    closed, closed_collision, _ = load_arm_with_geometry(finger_opening=0.0)
    cd_closed = closed_collision.createData()
    pin.updateGeometryPlacements(closed, closed.createData(), closed_collision, cd_closed, q)
    left = [g.name for g in collision.geometryObjects if "leftfinger" in g.name]
    assert left, "expected a left-finger collision geometry"
    hand = data.oMf[model.getFrameId("panda_hand")]
    for name in left:
        shift = (
            cdata.oMg[collision.getGeometryId(name)].translation
            - cd_closed.oMg[closed_collision.getGeometryId(name)].translation
        )
        np.testing.assert_allclose(hand.rotation.T @ shift, [0.0, 0.02, 0.0], atol=1e-12)


# ---------------------------------------------------------------- kinematics vs Pinocchio
@pytest.mark.parametrize("base_name", list(BASES))
def test_fk_jacobian_gravity_match_pinocchio(panda: pin.Model, base_name: str) -> None:
    base = BASES[base_name]
    kin = ArmKinematics(panda, base)
    ref = reference_model(panda, base)
    data = ref.createData()
    fk = {f: kin.fk_function(f) for f in FRAMES}
    jac = {f: kin.jacobian_function(f) for f in FRAMES}
    grav = kin.gravity_function()
    worst = 0.0
    for q in random_configs(panda, N_CONFIGS, seed=11):
        pin.framesForwardKinematics(ref, data, q)
        pin.computeJointJacobians(ref, data, q)
        pin.updateFramePlacements(ref, data)
        g_ref = pin.computeGeneralizedGravity(ref, data, q)
        for frame in FRAMES:
            fid = ref.getFrameId(frame)
            want_T = data.oMf[fid].homogeneous
            want_J = pin.getFrameJacobian(ref, data, fid, pin.LOCAL_WORLD_ALIGNED)
            rot, pos = kin.frame_pose(q, frame)
            err = max(
                np.abs(np.array(fk[frame](q)) - want_T).max(),
                np.abs(np.array(rot) - want_T[:3, :3]).max(),
                np.abs(np.array(pos).ravel() - want_T[:3, 3]).max(),
                np.abs(np.array(jac[frame](q)) - want_J).max(),
                np.abs(np.array(kin.frame_jacobian(q, frame)) - want_J).max(),
            )
            worst = max(worst, err)
        g = np.array(kin.gravity_torque(q)).ravel()
        worst = max(worst, np.abs(g - g_ref).max(), np.abs(np.array(grav(q)).ravel() - g_ref).max())
    assert worst < TOL
    # Gravity is not trivially zero and depends on the base orientation.
    q0 = random_configs(panda, 1, seed=12)[0]
    assert np.abs(np.array(kin.gravity_torque(q0))).max() > 1.0


@pytest.mark.parametrize("base_name", list(BASES))
def test_numeric_helpers_match_reference(panda: pin.Model, base_name: str) -> None:
    base = BASES[base_name]
    ref = reference_model(panda, base)
    data = ref.createData()
    for q in random_configs(panda, 20, seed=21):
        pin.computeJointJacobians(ref, data, q)
        pin.updateFramePlacements(ref, data)
        for frame in FRAMES:
            fid = ref.getFrameId(frame)
            got = numeric_frame_pose(panda, q, frame, base)
            np.testing.assert_allclose(got.homogeneous, data.oMf[fid].homogeneous, atol=TOL)
            np.testing.assert_allclose(
                numeric_frame_jacobian(panda, q, frame, base),
                pin.getFrameJacobian(ref, data, fid, pin.LOCAL_WORLD_ALIGNED),
                atol=TOL,
            )
        np.testing.assert_allclose(
            numeric_gravity(panda, q, base), pin.computeGeneralizedGravity(ref, data, q), atol=TOL
        )


def test_numeric_helpers_reuse_nothing_stale(panda: pin.Model) -> None:
    """The numeric helpers keep each model's data, each validated base and each gravity-
    rotated model copy per thread: their values are those of Pinocchio on fresh data, bit for
    bit, with models, bases and frames interleaved, from two threads at once; a base that
    is not a rotation is still refused every time."""
    import concurrent.futures

    other = load_arm(finger_opening=0.01)

    def fresh(model: pin.Model, q: np.ndarray, frame: str, base: pin.SE3) -> tuple:
        data = model.createData()
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        fid = model.getFrameId(frame)
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        work = model.copy()
        work.gravity = pin.Motion(base.rotation.T @ np.array([0.0, 0.0, -9.81]), np.zeros(3))
        g = pin.computeGeneralizedGravity(work, work.createData(), q)
        pin.framesForwardKinematics(model, data, q)
        return ((base * data.oMf[fid]).homogeneous,
                np.vstack([base.rotation @ J[:3], base.rotation @ J[3:]]), g)

    def run(seed: int) -> int:
        checked = 0
        for i, q in enumerate(random_configs(panda, 30, seed=seed)):
            model = (panda, other)[i % 2]
            base = list(BASES.values())[(i // 2) % 2]
            frame = FRAMES[i % 3]
            pose, J, g = fresh(model, q, frame, base)
            assert np.array_equal(numeric_frame_pose(model, q, frame, base).homogeneous, pose)
            assert np.array_equal(numeric_frame_jacobian(model, q, frame, base), J)
            assert np.array_equal(numeric_gravity(model, q, base), g)
            assert np.array_equal(numeric_gravity(model, q, base.homogeneous), g)
            checked += 1
        return checked

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        assert sum(pool.map(run, [41, 42, 43, 44])) == 120
    skewed = np.eye(4)
    skewed[0, 1] = 0.1
    for _ in range(2):
        with pytest.raises(KinematicsError):
            numeric_frame_jacobian(panda, pin.neutral(panda), "panda_hand_tcp", skewed)


@pytest.mark.parametrize("base_name", list(BASES))
def test_payload_gravity_matches_appended_inertia(panda: pin.Model, base_name: str) -> None:
    base = BASES[base_name]
    kin = ArmKinematics(panda, base)
    rng = np.random.default_rng(31)
    for q in random_configs(panda, 25, seed=32):
        payloads = [
            Payload("panda_hand_tcp", float(rng.uniform(0.1, 3.0)), rng.uniform(-0.1, 0.1, 3)),
            Payload("panda_leftfinger", float(rng.uniform(0.0, 0.5)), rng.uniform(-0.02, 0.02, 3)),
        ]
        ref = reference_model(panda, base)
        for pl in payloads:
            frame = ref.frames[ref.getFrameId(pl.frame)]
            inertia = pin.Inertia(pl.mass, np.asarray(pl.com), np.zeros((3, 3)))
            ref.appendBodyToJoint(frame.parentJoint, inertia, frame.placement)
        want = pin.computeGeneralizedGravity(ref, ref.createData(), q)
        got = np.array(kin.gravity_torque(q, payloads)).ravel()
        np.testing.assert_allclose(got, want, atol=TOL)
        np.testing.assert_allclose(numeric_gravity(panda, q, base, payloads), want, atol=TOL)
        # The payload contribution is real (not absorbed in the tolerance).
        assert np.abs(got - np.array(kin.gravity_torque(q)).ravel()).max() > 1e-3

    # Symbolic mass and com as Function parameters give the same numbers.
    mass, com = cs.SX.sym("m"), cs.SX.sym("c", 3)
    fun = kin.gravity_function([Payload("panda_hand_tcp", mass, com)], params=[mass, com])
    q = random_configs(panda, 1, seed=33)[0]
    pl = Payload("panda_hand_tcp", 1.7, np.array([0.01, -0.02, 0.05]))
    np.testing.assert_allclose(
        np.array(fun(q, pl.mass, pl.com)).ravel(),
        np.array(kin.gravity_torque(q, [pl])).ravel(),
        atol=1e-12,
    )


def test_point_jacobian_matches_shifted_frame_jacobian(panda: pin.Model) -> None:
    base = BASES["rotated"]
    kin = ArmKinematics(panda, base)
    point = np.array([0.03, -0.01, 0.12])
    for q in random_configs(panda, 10, seed=41):
        rot, _ = kin.frame_pose(q, "panda_hand")
        jac = np.array(kin.frame_jacobian(q, "panda_hand"))
        offset = np.array(rot) @ point
        want = jac[:3] - np.cross(offset, jac[3:].T).T  # v_p = v_o + w x r
        got = np.array(kin.point_jacobian(q, "panda_hand", point))
        np.testing.assert_allclose(got, want, atol=TOL)


def test_two_robots_with_different_bases(panda: pin.Model) -> None:
    left = ArmKinematics(panda, BASES["identity"])
    right = ArmKinematics(panda, BASES["rotated"])
    q = random_configs(panda, 1, seed=51)[0]
    t_left = pin.SE3(np.array(left.fk_function("panda_hand_tcp")(q)))
    t_right = pin.SE3(np.array(right.fk_function("panda_hand_tcp")(q)))
    np.testing.assert_allclose(
        t_right.homogeneous, (BASES["rotated"] * t_left).homogeneous, atol=TOL
    )
    np.testing.assert_allclose(right.base.homogeneous, BASES["rotated"].homogeneous)
    assert not np.allclose(
        np.array(left.gravity_torque(q)), np.array(right.gravity_torque(q)), atol=1e-3
    )


def test_symbolic_derivative_equals_jacobian(panda: pin.Model) -> None:
    kin = ArmKinematics(panda, BASES["rotated"])
    q = cs.SX.sym("q", 7)
    rot, pos = kin.frame_pose(q, "panda_hand_tcp")
    jac = kin.frame_jacobian(q, "panda_hand_tcp")
    dpos = cs.Function("dpos", [q], [cs.jacobian(pos, q)])
    drot = cs.Function("drot", [q], [cs.jacobian(cs.vec(rot), q), rot])
    fjac = cs.Function("frame_jac", [q], [jac])
    for qv in random_configs(panda, 10, seed=61):
        jv = np.array(fjac(qv))
        np.testing.assert_allclose(np.array(dpos(qv)), jv[:3], atol=TOL)
        # Angular part: dR/dq_i R^T = skew(omega_i).
        dr, rv = (np.array(x) for x in drot(qv))
        for i in range(7):
            skew = dr[:, i].reshape(3, 3, order="F") @ np.array(rv).T
            omega = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
            np.testing.assert_allclose(omega, jv[3:, i], atol=TOL)


def test_frames_at_one_symbolic_configuration_share_one_chain(panda: pin.Model) -> None:
    """Poses, Jacobians and gravity at the same symbolic q are built on one joint chain (one
    cosine per joint in the whole graph, not one per frame), still equal Pinocchio's, and a
    new configuration symbol with the same name gets its own chain."""
    kin = ArmKinematics(panda, BASES["rotated"])
    ref = reference_model(panda, BASES["rotated"])
    data = ref.createData()

    def outputs(q: cs.SX) -> list[cs.SX]:
        out = []
        for frame in FRAMES:
            rot, pos = kin.frame_pose(q, frame)
            out += [rot, pos, kin.frame_jacobian(q, frame)]
        return [*out, kin.gravity_torque(q, [Payload("panda_hand_tcp", 1.5, [0.0, 0.0, 0.05])])]

    q = cs.SX.sym("q", 7)
    fun = cs.Function("all", [q], outputs(q))
    cosines = sum(fun.instruction_id(k) == cs.OP_COS for k in range(fun.n_instructions()))
    assert cosines == panda.nq
    # the same configuration symbol, again from scratch: its own chain, and the right values
    q_again = cs.SX.sym("q", 7)
    fun_again = cs.Function("again", [q_again], outputs(q_again))
    heavy = ref.copy()
    fid = heavy.getFrameId("panda_hand_tcp")
    frame = heavy.frames[fid]
    heavy.appendBodyToJoint(frame.parentJoint, pin.Inertia.FromSphere(1.5, 1e-9).se3Action(
        frame.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.05]))), pin.SE3.Identity())
    heavy_data = heavy.createData()
    for qv in random_configs(panda, 5, seed=81):
        values = [np.array(v) for v in fun_again(qv)]
        pin.framesForwardKinematics(ref, data, qv)
        pin.computeJointJacobians(ref, data, qv)
        pin.updateFramePlacements(ref, data)
        for i, name in enumerate(FRAMES):
            fid = ref.getFrameId(name)
            np.testing.assert_allclose(values[3 * i], data.oMf[fid].rotation, atol=TOL)
            np.testing.assert_allclose(values[3 * i + 1].ravel(), data.oMf[fid].translation,
                                       atol=TOL)
            np.testing.assert_allclose(values[3 * i + 2], pin.getFrameJacobian(
                ref, data, fid, pin.LOCAL_WORLD_ALIGNED), atol=TOL)
        np.testing.assert_allclose(values[-1].ravel(),
                                   pin.computeGeneralizedGravity(heavy, heavy_data, qv), atol=TOL)


def test_mx_input_gives_same_values(panda: pin.Model) -> None:
    kin = ArmKinematics(panda, BASES["rotated"])
    q = cs.MX.sym("q", 7)
    rot, pos = kin.frame_pose(q, "panda_link4")
    assert isinstance(pos, cs.MX)
    fun = cs.Function(
        "mx", [q], [rot, pos, kin.frame_jacobian(q, "panda_link4"), kin.gravity_torque(q)]
    )
    qv = random_configs(panda, 1, seed=71)[0]
    rv, pv, jv, gv = (np.array(x) for x in fun(qv))
    ref = numeric_frame_pose(panda, qv, "panda_link4", BASES["rotated"])
    np.testing.assert_allclose(rv, ref.rotation, atol=TOL)
    np.testing.assert_allclose(pv.ravel(), ref.translation, atol=TOL)
    np.testing.assert_allclose(
        jv, numeric_frame_jacobian(panda, qv, "panda_link4", BASES["rotated"]), atol=TOL
    )
    np.testing.assert_allclose(gv.ravel(), numeric_gravity(panda, qv, BASES["rotated"]), atol=TOL)


def test_unreduced_panda_with_unaligned_prismatic_joint() -> None:
    """The full Panda has PY and PrismaticUnaligned finger joints; check them too."""
    full = load_urdf_model("panda")
    kinds = [full.joints[j].shortname() for j in range(1, full.njoints)]
    assert kinds == ["JointModelRZ"] * 7 + ["JointModelPY", "JointModelPrismaticUnaligned"]
    kin = ArmKinematics(full, BASES["rotated"])
    ref = reference_model(full, BASES["rotated"])
    data = ref.createData()
    for q in random_configs(full, 20, seed=81):
        pin.computeJointJacobians(ref, data, q)
        pin.updateFramePlacements(ref, data)
        for frame in ("panda_leftfinger", "panda_rightfinger"):
            fid = ref.getFrameId(frame)
            np.testing.assert_allclose(
                np.array(kin.fk_function(frame)(q)), data.oMf[fid].homogeneous, atol=TOL
            )
            np.testing.assert_allclose(
                np.array(kin.frame_jacobian(q, frame)),
                pin.getFrameJacobian(ref, data, fid, pin.LOCAL_WORLD_ALIGNED),
                atol=TOL,
            )
        np.testing.assert_allclose(
            np.array(kin.gravity_torque(q)).ravel(),
            pin.computeGeneralizedGravity(ref, data, q),
            atol=TOL,
        )


def _random_inertia(rng: np.random.Generator) -> pin.Inertia:
    return pin.Inertia(float(rng.uniform(0.2, 2.0)), rng.uniform(-0.1, 0.1, 3), np.eye(3) * 0.01)


def _random_se3(rng: np.random.Generator) -> pin.SE3:
    return pin.SE3(pin.exp3(rng.normal(size=3)), rng.uniform(-0.3, 0.3, 3))


def test_hand_built_chain_with_all_supported_joint_types() -> None:
    rng = np.random.default_rng(91)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    paxis = rng.normal(size=3)
    paxis /= np.linalg.norm(paxis)
    joint_models = [
        pin.JointModelRX(),
        pin.JointModelRY(),
        pin.JointModelRZ(),
        pin.JointModelRevoluteUnaligned(*axis),
        pin.JointModelPX(),
        pin.JointModelPY(),
        pin.JointModelPZ(),
        pin.JointModelPrismaticUnaligned(*paxis),
    ]
    model = pin.Model()
    parent = 0
    for i, jm in enumerate(joint_models):
        parent = model.addJoint(parent, jm, _random_se3(rng), f"j{i}")
        model.appendBodyToJoint(parent, _random_inertia(rng), pin.SE3.Identity())
        model.addFrame(pin.Frame(f"link{i}", parent, _random_se3(rng), pin.FrameType.BODY))
    model.lowerPositionLimit = -np.ones(model.nq)
    model.upperPositionLimit = np.ones(model.nq)
    kin = ArmKinematics(model, BASES["rotated"])
    ref = reference_model(model, BASES["rotated"])
    data = ref.createData()
    for q in random_configs(model, 20, seed=92):
        pin.computeJointJacobians(ref, data, q)
        pin.updateFramePlacements(ref, data)
        for frame in ("link3", "link7"):
            fid = ref.getFrameId(frame)
            np.testing.assert_allclose(
                np.array(kin.fk_function(frame)(q)), data.oMf[fid].homogeneous, atol=TOL
            )
            np.testing.assert_allclose(
                np.array(kin.frame_jacobian(q, frame)),
                pin.getFrameJacobian(ref, data, fid, pin.LOCAL_WORLD_ALIGNED),
                atol=TOL,
            )
        np.testing.assert_allclose(
            np.array(kin.gravity_torque(q)).ravel(),
            pin.computeGeneralizedGravity(ref, data, q),
            atol=TOL,
        )


# ---------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("joint", "type_name"),
    [
        (pin.JointModelSpherical(), "JointModelSpherical"),
        (pin.JointModelFreeFlyer(), "JointModelFreeFlyer"),
        (pin.JointModelRUBZ(), "JointModelRUBZ"),
        (pin.JointModelPlanar(), "JointModelPlanar"),
    ],
)
def test_unsupported_joint_type_raises(joint: pin.JointModel, type_name: str) -> None:
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "shoulder")
    model.addJoint(jid, joint, pin.SE3.Identity(), "wrist")
    with pytest.raises(KinematicsError) as info:
        ArmKinematics(model)
    message = str(info.value)
    assert "'wrist'" in message and type_name in message
    assert "supported joint types are" in message and "RevoluteUnaligned" in message


def test_free_flyer_panda_raises() -> None:
    model = pin.buildModelFromUrdf(str(robot_urdf("panda")), pin.JointModelFreeFlyer())
    with pytest.raises(KinematicsError, match="JointModelFreeFlyer"):
        ArmKinematics(model)


def test_unknown_frame_and_bad_inputs_raise(panda: pin.Model) -> None:
    kin = ArmKinematics(panda)
    q = np.zeros(7)
    with pytest.raises(KinematicsError, match=r"unknown frame 'panda_hnd'.*panda_hand"):
        kin.frame_pose(q, "panda_hnd")
    with pytest.raises(KinematicsError, match="unknown frame"):
        kin.frame_jacobian(q, "nope")
    with pytest.raises(KinematicsError, match="unknown frame"):
        kin.gravity_torque(q, [Payload("nope", 1.0)])
    with pytest.raises(KinematicsError, match="unknown frame"):
        numeric_frame_pose(panda, q, "nope")
    with pytest.raises(KinematicsError, match="nq=7"):
        kin.frame_pose(np.zeros(6), "panda_hand")
    with pytest.raises(KinematicsError, match="nq=7"):
        kin.frame_pose(cs.SX.sym("q", 8), "panda_hand")
    with pytest.raises(KinematicsError, match="mass"):
        kin.gravity_torque(q, [Payload("panda_hand", -1.0)])
    with pytest.raises(KinematicsError, match="3"):
        kin.point_jacobian(q, "panda_hand", [0.0, 1.0])
    with pytest.raises(KinematicsError, match="rotation"):
        ArmKinematics(panda, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(KinematicsError, match="params"):
        kin.gravity_function([Payload("panda_hand", cs.SX.sym("m"))])


def test_reach_sphere_holds_every_configuration(panda: pin.Model) -> None:
    """No configuration takes the grasp frame out of the reach sphere (Pinocchio's forward
    kinematics at 5,000 random configurations within the joint limits, and at the zero
    configuration, outside joint 4's limits: the sphere holds for any angles), and the sphere
    is not loose: the farthest sampled point is within 15 % of its radius. A chain with a
    prismatic joint has no such sphere."""
    from lgpforce.kinematics import reach_sphere

    centre, radius = reach_sphere(panda, "panda_hand_tcp")
    data = panda.createData()
    fid = panda.getFrameId("panda_hand_tcp")
    far = 0.0
    for q in [*random_configs(panda, 5000, seed=5), np.zeros(panda.nq)]:
        pin.framesForwardKinematics(panda, data, q)
        far = max(far, float(np.linalg.norm(data.oMf[fid].translation - centre)))
    assert far <= radius
    assert far >= 0.85 * radius
    # the Panda's first joint sits 0.333 m above its base, on the base's z axis
    np.testing.assert_allclose(centre, [0.0, 0.0, 0.333], atol=1e-12)
    assert reach_sphere(load_urdf_model("panda"), "panda_leftfinger") is None


def test_base_pose_check_is_allclose_of_the_rotation():
    """A base pose is accepted exactly when ``np.allclose(R^T R, I, atol=1e-9)`` holds, its
    determinant is positive and it is finite (the check written out for speed)."""
    from lgpforce.kinematics import KinematicsError, _as_base

    rng = np.random.default_rng(5)
    for scale in (1e-12, 3e-10, 1e-9, 3e-9, 1e-6, 1e-5, 3e-5):
        for _ in range(40):
            T = np.eye(4)
            T[:3, :3] = pin.utils.rpyToMatrix(*rng.uniform(-3, 3, 3)) + rng.normal(0, scale,
                                                                                   (3, 3))
            R = T[:3, :3]
            want = np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
            try:
                _as_base(T)
                got = True
            except KinematicsError:
                got = False
            assert got == want
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    broken = np.eye(4)
    broken[0, 3] = np.nan
    for bad in (mirrored, broken):
        with pytest.raises(KinematicsError, match="proper rotation"):
            _as_base(bad)


def test_kinematics_functions_are_read_back_from_the_cache(panda: pin.Model, monkeypatch,
                                                          tmp_path) -> None:
    """A second arm of the same model, base and gravity reads its chain, pose, Jacobian and
    gravity functions from the on-disk cache instead of building them: the same functions,
    serialised alike, so the programs built on them are the same operation for operation.
    Another base or another gravity is another entry (its own values, Pinocchio's)."""
    monkeypatch.setenv("LGPFORCE_CACHE", str(tmp_path))

    def functions(k: ArmKinematics) -> list[str]:
        fid = k.frame_id("panda_hand_tcp")
        return [f.serialize() for f in (k._chain_fun, k._pose_fun(fid), k._jac_fun(fid),
                                        k._point_jac_fun(fid), k._robot_gravity_fun())]

    built = functions(ArmKinematics(panda, BASES["rotated"]))
    assert len(list(tmp_path.glob("function-*.casadi"))) == 5
    builds = []
    monkeypatch.setattr(ArmKinematics, "_build_chain_fun",
                        lambda self: builds.append(1) or pytest.fail("built again"))
    read = ArmKinematics(panda, BASES["rotated"])
    assert functions(read) == built and builds == []
    assert "_chain_parts" not in read.__dict__  # nothing was built on the chain symbols
    monkeypatch.undo()
    monkeypatch.setenv("LGPFORCE_CACHE", str(tmp_path))
    q = random_configs(panda, 1, seed=7)[0]
    for base, gravity in ((BASES["identity"], (0.0, 0.0, -9.81)),
                          (BASES["rotated"], (0.0, -9.81, 0.0))):
        other = ArmKinematics(panda, base, gravity)
        R, p = other.frame_pose(q, "panda_hand_tcp")
        M = numeric_frame_pose(panda, q, "panda_hand_tcp", base)
        np.testing.assert_allclose(np.array(R), M.rotation, atol=TOL)
        np.testing.assert_allclose(np.array(p).ravel(), M.translation, atol=TOL)
        np.testing.assert_allclose(np.array(other.gravity_torque(q)).ravel(),
                                   numeric_gravity(panda, q, base, gravity=gravity), atol=TOL)
    assert len(list(tmp_path.glob("function-*.casadi"))) == 5 + 2 * 3
