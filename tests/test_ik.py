"""The numeric IK of the initial guesses and the path level, checked against Pinocchio's
forward kinematics; its compiled loop (``ik.c``) against the Python one and Pinocchio."""

from __future__ import annotations

import ctypes

import numpy as np
import pinocchio as pin
import pytest

from lgpforce import ik, native
from lgpforce.jit import compiler
from lgpforce.robots import load_arm

FRAME = "panda_hand_tcp"


@pytest.fixture(scope="module")
def model() -> pin.Model:
    return load_arm("panda", 0.04)


def _use(monkeypatch, which: str) -> None:
    monkeypatch.setenv("LGPFORCE_IK", which)
    monkeypatch.setattr(ik, "_LIBRARY", [])
    monkeypatch.setattr(ik, "_CHAINS", type(ik._CHAINS)())
    if which == "native" and ik.library() is None:
        pytest.skip("no C compiler: the compiled IK loop cannot be built")


@pytest.fixture(params=["native", "python"])
def loop(request, monkeypatch) -> str:
    """Each test below with the compiled loop and with the Python one."""
    _use(monkeypatch, request.param)
    return request.param


def _pose(model: pin.Model, base: np.ndarray, q: np.ndarray, offset: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """World rotation of ``FRAME`` and world position of ``offset`` in it, by Pinocchio."""
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    M = data.oMf[model.getFrameId(FRAME)]
    R = base[:3, :3] @ M.rotation
    return R, base[:3, :3] @ (M.translation + M.rotation @ offset) + base[:3, 3]


def _base() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = pin.rpy.rpyToMatrix(0.1, -0.2, 0.7)
    T[:3, 3] = [0.3, -0.4, 0.6]
    return T


@pytest.mark.parametrize("axis_only", [False, True])
def test_reaches_poses_of_random_configurations(model: pin.Model, axis_only: bool,
                                                loop: str) -> None:
    """Targets placed by Pinocchio at random configurations (with a point offset in the
    frame) are reached from the neutral configuration: the returned residual is below the
    tolerance and the pose Pinocchio computes at the answer is the target's (the z axis
    only with ``axis_only``), within joint limits."""
    rng = np.random.default_rng(3)
    base = _base()
    offset = np.array([0.0, 0.01, 0.05])
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for _ in range(6):
        q_true = lo + (0.2 + 0.6 * rng.random(model.nq)) * (hi - lo)
        R, p = _pose(model, base, q_true, offset)
        target = np.eye(4)
        target[:3, :3], target[:3, 3] = R, p
        q, err = ik._solve(model, base, FRAME, target, pin.neutral(model), offset,
                           axis_only, 8, 200, 0, 1e-6)
        assert err < 1e-6
        assert np.all(q >= lo) and np.all(q <= hi)
        R_q, p_q = _pose(model, base, q, offset)
        assert np.linalg.norm(p_q - p) < 1e-6
        if axis_only:
            assert np.linalg.norm(R_q[:, 2] - R[:, 2]) < 1e-6
        else:
            assert np.linalg.norm(pin.log3(R_q.T @ R)) < 1e-6


def test_unreachable_target_reports_its_residual(model: pin.Model, loop: str) -> None:
    """A target 3 m from the base cannot be reached: the residual says so (about the
    distance beyond the arm's ~0.9 m reach), and the answer is the best of all restarts."""
    target = np.eye(4)
    target[:3, 3] = [3.0, 0.0, 0.5]
    q, err = ik._solve(model, np.eye(4), FRAME, target, pin.neutral(model), None, False,
                       3, 60, 0, 1e-4)
    R_q, p_q = _pose(model, np.eye(4), q, np.zeros(3))
    assert err > 1.5
    assert err >= np.linalg.norm(target[:3, 3] - p_q) - 1e-9


def test_answers_repeated_questions_from_the_cache(model: pin.Model) -> None:
    """The same question is answered from the cache (a copy: changing it does not change
    the next answer); a different seed is a different question."""
    ik._SOLVED.clear()
    target = np.eye(4)
    target[:3, 3] = [0.5, 0.1, 0.4]
    q0 = pin.neutral(model)
    q1, e1 = ik.solve_ik(model, np.eye(4), FRAME, target, q0)
    assert len(ik._SOLVED) == 1
    q1_copy = q1.copy()
    q1[:] = 0.0
    q2, e2 = ik.solve_ik(model, np.eye(4), FRAME, target, q0)
    assert np.array_equal(q2, q1_copy) and e2 == e1 and len(ik._SOLVED) == 1
    ik.solve_ik(model, np.eye(4), FRAME, target, q0, seed=1)
    assert len(ik._SOLVED) == 2


def test_cross_is_numpys_bit_for_bit() -> None:
    from lgpforce.spatial import cross3

    rng = np.random.default_rng(0)
    for _ in range(200):
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert np.array_equal(cross3(a, b), np.cross(a, b))


def test_solve_vector_is_numpys_solve_bit_for_bit() -> None:
    """The IK loops' damped 6 x 6 systems (and other sizes) solved by ``solve_vector`` give
    ``np.linalg.solve``'s answer exactly, and a wrong shape is still refused."""
    from lgpforce.spatial import solve_vector

    rng = np.random.default_rng(0)
    for n in (1, 3, 6, 7):
        for _ in range(100):
            J = rng.normal(size=(n, n + 1))
            A, b = J @ J.T + 1e-4 * np.eye(n), rng.normal(size=n)
            assert np.array_equal(solve_vector(A, b), np.linalg.solve(A, b))
    with pytest.raises(ValueError):
        solve_vector(np.eye(6), np.ones(5))


def _chain_model() -> pin.Model:
    """A chain of every joint kind the compiled loop takes: revolute about x, y, z and an
    unaligned axis, prismatic along z and an unaligned axis, with tilted placements."""
    model = pin.Model()
    rng = np.random.default_rng(5)
    joints = [pin.JointModelRX(), pin.JointModelRY(), pin.JointModelPZ(),
              pin.JointModelRevoluteUnaligned(*(np.array([1.0, 2.0, 2.0]) / 3.0)),
              pin.JointModelRZ(),
              pin.JointModelPrismaticUnaligned(*(np.array([0.0, 0.6, 0.8])))]
    parent = 0
    for k, joint in enumerate(joints):
        placement = pin.SE3(pin.rpy.rpyToMatrix(*rng.uniform(-1, 1, 3)), rng.uniform(-.2, .2, 3))
        parent = model.addJoint(parent, joint, placement, f"j{k}")
        model.lowerPositionLimit[k], model.upperPositionLimit[k] = -2.0, 2.0
    model.addFrame(pin.Frame("tip", parent, pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 0.1),
                                                    np.array([0.05, 0.0, 0.1])),
                             pin.FrameType.OP_FRAME))
    return model


@pytest.mark.parametrize("which", ["panda", "chain"])
def test_compiled_kinematics_are_pinocchios(model: pin.Model, which: str, monkeypatch) -> None:
    """The compiled loop's forward kinematics and point Jacobian (world axes) at random
    configurations are Pinocchio's, on the Panda and on a chain of every joint kind."""
    _use(monkeypatch, "native")
    m, frame = (model, FRAME) if which == "panda" else (_chain_model(), "tip")
    n_joints, _arrays, ints, floats, _limits = ik._chain(m)
    fr = m.frames[m.getFrameId(frame)]
    place = ik._placement(fr.placement.rotation, fr.placement.translation)
    data = m.createData()
    rng = np.random.default_rng(1)
    d = ctypes.c_double
    for _ in range(20):
        q, offset = rng.uniform(-2, 2, m.nq), rng.uniform(-0.1, 0.1, 3)
        R, p, J = np.empty(9), np.empty(3), np.empty((6, m.nq))
        assert ik.library().lgp_ik_kinematics(
            n_joints, m.nq, *ints, *floats, int(fr.parentJoint), ik._ptr(place, d),
            ik._ptr(q, d), ik._ptr(offset, d), ik._ptr(R, d), ik._ptr(p, d),
            ik._ptr(J, d)) == 0
        J_pin = pin.computeFrameJacobian(m, data, q, m.getFrameId(frame),
                                         pin.LOCAL_WORLD_ALIGNED)
        M = data.oMf[m.getFrameId(frame)]
        arm = M.rotation @ offset
        np.testing.assert_allclose(R.reshape(3, 3), M.rotation, atol=1e-14)
        np.testing.assert_allclose(p, M.translation + arm, atol=1e-14)
        np.testing.assert_allclose(J[:3], J_pin[:3] - pin.skew(arm) @ J_pin[3:], atol=1e-14)
        np.testing.assert_allclose(J[3:], J_pin[3:], atol=1e-14)


def test_compiled_log3_is_pinocchios(monkeypatch) -> None:
    """The compiled loop's log3 is Pinocchio's on random rotations and near its two special
    cases, the identity and a half turn (where the axis comes from the diagonal)."""
    _use(monkeypatch, "native")
    rng = np.random.default_rng(2)
    cases = [pin.exp3(rng.normal(size=3)) for _ in range(200)]
    for angle in (0.0, 1e-9, 1e-5, np.pi - 1e-3, np.pi - 1e-6, np.pi):
        for _ in range(10):
            axis = rng.normal(size=3)
            cases.append(pin.exp3(angle * axis / np.linalg.norm(axis)))
    out = np.empty(3)
    for R in cases:
        Rc = np.ascontiguousarray(R)
        ik.library().lgp_log3(ik._ptr(Rc, ctypes.c_double), ik._ptr(out, ctypes.c_double))
        np.testing.assert_allclose(out, pin.log3(R), atol=1e-12)


def test_compiled_loop_takes_the_python_loops_steps(model: pin.Model, monkeypatch) -> None:
    """From the same starts to the same targets (reachable, with the z axis only, out of
    reach) the compiled loop ends where the Python one does, to rounding, with the same
    residual; and so in the path level's form (damping 1e-8, unclamped steps) from nearby
    starts, as the path level takes them. (From far starts that form's large steps on a
    redundant arm carry rounding to other points of the same self-motion.)"""
    rng = np.random.default_rng(4)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    cases = []
    for k in range(24):
        goal = np.eye(4)
        q_true = lo + (0.1 + 0.8 * rng.random(model.nq)) * (hi - lo)
        data = model.createData()
        pin.framesForwardKinematics(model, data, q_true)
        goal[:3, :3] = data.oMf[model.getFrameId(FRAME)].rotation
        goal[:3, 3] = data.oMf[model.getFrameId(FRAME)].translation
        if k % 3 == 2:
            starts = q_true + 0.05 * rng.normal(size=model.nq)
            kwargs = {"iterations": 40, "tol": 1e-10, "damping": 1e-8, "step_max": 0.0}
        else:
            goal[:3, 3] *= 1.0 if k % 4 else 3.0
            starts = lo + rng.random((3, model.nq)) * (hi - lo)
            kwargs = {"axis_only": k % 3 == 1}
        cases.append((goal, starts, kwargs))
    results = {}
    for which in ("native", "python"):
        _use(monkeypatch, which)
        results[which] = [ik.dls(model, FRAME, goal, starts, **kw) for goal, starts, kw in cases]
    converged = 0
    for (qn, en, vn), (qp, ep, vp) in zip(results["native"], results["python"], strict=True):
        np.testing.assert_allclose(qn, qp, atol=1e-8)
        assert en == pytest.approx(ep, rel=1e-6, abs=1e-12)
        np.testing.assert_allclose(vn, vp, atol=1e-8)
        converged += en < 1e-4
    assert 12 <= converged < len(cases)  # most reached, the far ones not


def test_the_loop_is_chosen_by_lgpforce_ik(model: pin.Model, monkeypatch, tmp_path) -> None:
    """``LGPFORCE_IK=python`` runs the Python loop and a bad value is refused; a source that
    does not compile leaves the Python loop with a warning; a joint the compiled loop does
    not take (spherical) runs the Python loop."""
    calls = []
    python = ik._dls_python
    monkeypatch.setattr(ik, "_dls_python", lambda *a: calls.append(1) or python(*a))
    _use(monkeypatch, "python")
    ik.dls(model, FRAME, np.eye(4), pin.neutral(model))
    assert calls == [1] and ik.library() is None
    _use(monkeypatch, "fast")
    with pytest.raises(ValueError, match="LGPFORCE_IK"):
        ik.library()
    if compiler() is None:
        return
    broken = tmp_path / "ik.c"
    broken.write_text("this is not C\n")
    monkeypatch.setattr(ik, "SOURCE", broken)
    monkeypatch.setattr(native, "cache_dir", lambda: tmp_path / "cache")
    monkeypatch.setenv("LGPFORCE_IK", "native")
    monkeypatch.setattr(ik, "_LIBRARY", [])
    with pytest.warns(RuntimeWarning, match="compiled IK loop could not be built"):
        assert ik.library() is None
    monkeypatch.undo()
    monkeypatch.setattr(ik, "_dls_python", lambda *a: calls.append(2) or python(*a))
    _use(monkeypatch, "native")
    ball = pin.Model()
    ball.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    assert ik._chain(ball) is None and ik._chain(model) is not None
