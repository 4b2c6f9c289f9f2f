"""The numeric IK of the initial guesses, checked against Pinocchio's forward kinematics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from lgpforce import ik
from lgpforce.robots import load_arm

FRAME = "panda_hand_tcp"


@pytest.fixture(scope="module")
def model() -> pin.Model:
    return load_arm("panda", 0.04)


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
def test_reaches_poses_of_random_configurations(model: pin.Model, axis_only: bool) -> None:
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
        q, err = ik._solve_ik(model, base, FRAME, target, pin.neutral(model), offset,
                              axis_only, 8, 200, 0, 1e-6)
        assert err < 1e-6
        assert np.all(q >= lo) and np.all(q <= hi)
        R_q, p_q = _pose(model, base, q, offset)
        assert np.linalg.norm(p_q - p) < 1e-6
        if axis_only:
            assert np.linalg.norm(R_q[:, 2] - R[:, 2]) < 1e-6
        else:
            assert np.linalg.norm(pin.log3(R_q.T @ R)) < 1e-6


def test_unreachable_target_reports_its_residual(model: pin.Model) -> None:
    """A target 3 m from the base cannot be reached: the residual says so (about the
    distance beyond the arm's ~0.9 m reach), and the answer is the best of all restarts."""
    target = np.eye(4)
    target[:3, 3] = [3.0, 0.0, 0.5]
    q, err = ik._solve_ik(model, np.eye(4), FRAME, target, pin.neutral(model), None, False,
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
