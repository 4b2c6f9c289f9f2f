"""Joint stability models: numpy == CasADi, against Pinocchio, cvxpy/clarabel and by hand."""

from __future__ import annotations

import math
import sys

import casadi as ca
import cvxpy as cp
import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from lgpforce import mechanics as mech
from lgpforce.mechanics import (
    GRAVITY,
    TORSION_FACTOR,
    CircularPatch,
    JointKind,
    friction_cone_residual,
    gravity_wrench,
    gravity_wrench_ca,
    inverse_transform_wrench,
    inverse_transform_wrench_ca,
    joint_torques,
    joint_torques_ca,
    limit_surface_residual,
    limit_surface_residual_ca,
    limit_surface_value,
    limit_surface_value_ca,
    normal_force,
    normal_force_ca,
    patch_cone_residuals_soc_ca,
    patch_equilibrium,
    patch_equilibrium_residual_ca,
    patch_equilibrium_residual_soc_ca,
    patch_feasible_batch,
    patch_generator_matrix,
    patch_generator_matrix_ca,
    patch_scale_interval,
    patch_scale_margin,
    point_force_wrench,
    point_force_wrench_ca,
    torque_limit_residuals_ca,
    torque_limit_value,
    torque_limit_value_ca,
    transform_wrench,
    transform_wrench_ca,
)

TOL = 1e-9
UP = np.array([0.0, 0.0, 1.0])


def _dm(x: ca.DM) -> np.ndarray:
    return np.array(x, dtype=float)


def _mapped(fun: ca.Function, n: int, *args: np.ndarray) -> np.ndarray:
    """Evaluate ``fun`` on ``n`` samples (columns of each argument), return (n, out) array."""
    return _dm(fun.map(n)(*args)).T


# --------------------------------------------------------------------------------------
# 1. wrench transforms
# --------------------------------------------------------------------------------------
def _random_poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=rng).as_matrix()
    p = rng.uniform(-2.0, 2.0, size=(n, 3))
    w = rng.normal(size=(n, 6)) * rng.choice([0.1, 1.0, 30.0], size=(n, 1))
    return R, p, w


def test_transform_wrench_matches_pinocchio_and_casadi() -> None:
    n = 200
    R, p, w = _random_poses(n, seed=1)
    act = np.array([pin.SE3(R[i], p[i]).act(pin.Force(w[i])).vector for i in range(n)])
    act_inv = np.array([pin.SE3(R[i], p[i]).actInv(pin.Force(w[i])).vector for i in range(n)])
    np.testing.assert_allclose(transform_wrench(R, p, w), act, rtol=0, atol=TOL)
    np.testing.assert_allclose(inverse_transform_wrench(R, p, w), act_inv, rtol=0, atol=TOL)
    # round trip, and broadcasting one pose over many wrenches
    back = transform_wrench(R, p, inverse_transform_wrench(R, p, w))
    np.testing.assert_allclose(back, w, atol=TOL)
    one = transform_wrench(R[0], p[0], w)
    np.testing.assert_allclose(one[5], transform_wrench(R[0], p[0], w[5]), atol=TOL)

    Rs, ps, ws = ca.SX.sym("R", 3, 3), ca.SX.sym("p", 3), ca.SX.sym("w", 6)
    fwd = ca.Function("fwd", [Rs, ps, ws], [transform_wrench_ca(Rs, ps, ws)])
    inv = ca.Function("inv", [Rs, ps, ws], [inverse_transform_wrench_ca(Rs, ps, ws)])
    R_cols = np.hstack(list(R))  # 3 x 3n, one 3x3 block per sample
    np.testing.assert_allclose(_mapped(fwd, n, R_cols, p.T, w.T), act, rtol=0, atol=TOL)
    np.testing.assert_allclose(_mapped(inv, n, R_cols, p.T, w.T), act_inv, rtol=0, atol=TOL)

    # MX inputs and plain numpy inputs to the CasADi form
    Rm, pm, wm = ca.MX.sym("R", 3, 3), ca.MX.sym("p", 3), ca.MX.sym("w", 6)
    fwd_mx = ca.Function("fwd_mx", [Rm, pm, wm], [transform_wrench_ca(Rm, pm, wm)])
    inv_mx = ca.Function("inv_mx", [Rm, pm, wm], [inverse_transform_wrench_ca(Rm, pm, wm)])
    for i in range(5):
        np.testing.assert_allclose(_dm(fwd_mx(R[i], p[i], w[i])).ravel(), act[i], atol=TOL)
        np.testing.assert_allclose(_dm(inv_mx(R[i], p[i], w[i])).ravel(), act_inv[i], atol=TOL)
        direct = _dm(transform_wrench_ca(R[i], p[i], w[i])).ravel()
        np.testing.assert_allclose(direct, act[i], atol=TOL)


def test_point_force_and_gravity_wrench() -> None:
    rng = np.random.default_rng(2)
    pts, forces = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    wr = point_force_wrench(pts, forces)
    # a force at a point == the wrench (f, 0) at that point moved to the origin
    expected = transform_wrench(np.eye(3), pts, np.hstack([forces, np.zeros((50, 3))]))
    np.testing.assert_allclose(wr, expected, atol=TOL)
    for i in range(3):
        np.testing.assert_allclose(
            _dm(point_force_wrench_ca(pts[i], forces[i])).ravel(), wr[i], atol=TOL
        )
    m = ca.SX.sym("m")
    c = ca.SX.sym("c", 3)
    grav = ca.Function("grav", [m, c], [gravity_wrench_ca(m, c)])
    masses = rng.uniform(0.1, 5.0, 50)
    np.testing.assert_allclose(
        _mapped(grav, 50, masses[None, :], pts.T), gravity_wrench(masses, pts), atol=TOL
    )
    g = gravity_wrench(2.0, [1.0, 0.0, 0.3])
    np.testing.assert_allclose(g, [0, 0, -2 * GRAVITY, 0, 2 * GRAVITY, 0], atol=TOL)


# --------------------------------------------------------------------------------------
# 2. limit surface: numpy == CasADi, residual sign == value verdict
# --------------------------------------------------------------------------------------
def test_limit_surface_numpy_equals_casadi() -> None:
    n = 500
    rng = np.random.default_rng(3)
    mu = rng.uniform(0.1, 1.0, n)
    N = rng.uniform(1.0, 100.0, n)
    r = rng.uniform(0.005, 0.05, n)
    pads = rng.choice([1, 2], n).astype(float)
    direction = rng.normal(size=(n, 6))
    direction[:, 4] *= TORSION_FACTOR * r  # torques on the scale of k * force
    unit = limit_surface_value(direction, mu, N, r, pads)
    w = direction / np.sqrt(unit)[:, None] * np.sqrt(10 ** rng.uniform(-1, 1, n))[:, None]
    value = limit_surface_value(w, mu, N, r, pads)
    residual = limit_surface_residual(w, mu, N, r, pads)
    assert 0.3 < np.mean(value <= 1.0) < 0.7

    ws, mus, Ns, rs, ps = (ca.SX.sym(s) for s in "wmNrp")
    ws = ca.SX.sym("w", 6)
    val_ca = ca.Function("v", [ws, mus, Ns, rs, ps], [limit_surface_value_ca(ws, mus, Ns, rs, ps)])
    res_ca = ca.Function(
        "r", [ws, mus, Ns, rs, ps], [limit_surface_residual_ca(ws, mus, Ns, rs, ps)]
    )
    args = (w.T, mu[None], N[None], r[None], pads[None])
    np.testing.assert_allclose(_mapped(val_ca, n, *args).ravel(), value, rtol=TOL)
    np.testing.assert_allclose(
        _mapped(res_ca, n, *args).ravel(), residual, rtol=TOL, atol=TOL * np.abs(residual).max()
    )
    np.testing.assert_array_equal(residual <= 0.0, value <= 1.0)

    # hand formula, and the components resisted by geometry do not matter
    fx, fz, my = w[:, 0], w[:, 2], w[:, 4]
    k = 0.6 * r
    hand = (fx**2 + fz**2) / (pads * mu * N) ** 2 + my**2 / (k * pads * mu * N) ** 2
    np.testing.assert_allclose(value, hand, rtol=1e-12)
    w_geo = w.copy()
    w_geo[:, [1, 3, 5]] = rng.normal(size=(n, 3)) * 1e3
    np.testing.assert_allclose(limit_surface_value(w_geo, mu, N, r, pads), value, rtol=1e-12)


def test_limit_surface_degenerate_normal_force() -> None:
    load = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    zero = np.zeros(6)
    cases = [(load, 0.0, np.inf), (zero, 0.0, 0.0), (zero, -1.0, np.inf), (load, -3.0, np.inf)]
    for w, N, expected in cases:
        assert limit_surface_value(w, 0.5, N, 0.01) == expected
        assert float(limit_surface_value_ca(w, 0.5, N, 0.01)) == expected
    batch = limit_surface_value(np.stack([c[0] for c in cases]), 0.5, [c[1] for c in cases], 0.01)
    np.testing.assert_array_equal(batch, [c[2] for c in cases])
    # normal force from the load: compressive load along -y
    w = np.array([0.0, -7.0, 0.0, 0.0, 0.0, 0.0])
    assert normal_force(w) == 7.0
    assert float(normal_force_ca(w)) == 7.0
    assert mech.PADS[JointKind.GRASP] == 2 and mech.PADS[JointKind.SURFACE_ROUND] == 1
    with pytest.raises(ValueError):
        CircularPatch.of_kind("grasp", 0.5, 0.01)  # a grasp needs its clamping force


# --------------------------------------------------------------------------------------
# 3. cylinder on a surface under push + twist: full path
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("radius", "mu", "mass", "push"),
    [(0.03, 0.3, 0.5, 10.0), (0.05, 0.1, 1.2, 0.0), (0.02, 0.8, 0.2, 40.0)],
)
def test_cylinder_twist_threshold(radius: float, mu: float, mass: float, push: float) -> None:
    height = 0.12
    base = np.array([0.4, -0.2, 0.75])  # bottom centre on a table at z = 0.75
    cap = base + [0.0, 0.0, height]
    com = base + [0.0, 0.0, height / 2]
    R_contact = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    assert np.isclose(np.linalg.det(R_contact), 1.0)
    N_expected = mass * GRAVITY + push
    bound = TORSION_FACTOR * radius * mu * N_expected
    patch = CircularPatch.of_kind(JointKind.SURFACE_ROUND, mu=mu, radius=radius)
    for factor, stable in [(1 - 1e-6, True), (1 + 1e-6, False), (0.5, True), (2.0, False)]:
        tz = factor * bound
        w_cap = np.array([0.0, 0.0, -push, 0.0, 0.0, tz])  # world-aligned, about the cap
        w_world = transform_wrench(np.eye(3), cap, w_cap) + gravity_wrench(mass, com)
        w_contact = inverse_transform_wrench(R_contact, base, w_world)
        N = normal_force(w_contact)
        assert N == pytest.approx(N_expected, rel=1e-12)
        v = limit_surface_value(w_contact, mu, N, radius)
        assert bool(v <= 1.0) is stable
        assert v == pytest.approx(factor**2, rel=1e-9)
        assert patch.value(w_contact) == v
        # a twist of either sign
        w_neg = inverse_transform_wrench(R_contact, base, w_world - [0, 0, 0, 0, 0, 2 * tz])
        assert bool(limit_surface_value(w_neg, mu, N, radius) <= 1.0) is stable
        # the CasADi path agrees, with the normal force taken from the load
        residual = float(patch.residual_ca(inverse_transform_wrench_ca(R_contact, base, w_world)))
        assert (residual <= 0.0) is stable


# --------------------------------------------------------------------------------------
# 4. patch equilibrium vs an independent cvxpy + clarabel model
# --------------------------------------------------------------------------------------
def _random_patch_instance(rng: np.random.Generator) -> dict:
    a, b = rng.uniform(0.05, 0.3, 2)
    theta = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    centre = rng.uniform(-0.5, 0.5, 2)
    local = np.array([[a, b], [-a, b], [-a, -b], [a, -b]])
    points = np.column_stack([centre + local @ rot.T, np.zeros(4)])
    mu = rng.uniform(0.1, 1.0)
    weight = rng.uniform(5.0, 50.0)
    inside = centre + rot @ (rng.uniform(-0.8, 0.8, 2) * [a, b])
    w_fixed = gravity_wrench(weight / GRAVITY, [*inside, rng.uniform(0, 0.2)])
    where = np.array([*(centre + rng.uniform(-0.3, 0.3, 2)), rng.uniform(0, 0.3)])
    force = np.array([*(mu * weight * rng.uniform(-1, 1, 2)), weight * rng.uniform(-0.5, 0.5)])
    moment = weight * rng.uniform(-1, 1, 3) * [min(a, b), min(a, b), mu * max(a, b)]
    scale = 10 ** rng.uniform(-0.7, 0.3)  # mixed magnitudes: about half are feasible
    w_task = (point_force_wrench(where, force) + np.r_[0, 0, 0, moment]) * scale
    return dict(points=points, mu=mu, w_fixed=w_fixed, w_task=w_task, w_ext=w_fixed + w_task)


class _Reference:
    """cvxpy model: forces f_i, L1 pyramid |f_x| + |f_y| <= mu f_z (= the 4 axis-aligned
    generators) or the exact cone, equilibrium written out by hand; clarabel solves it."""

    def __init__(self, cone: str) -> None:
        self.C = cp.Parameter((4, 3))
        self.mu = cp.Parameter(nonneg=True)
        self.w_fixed = cp.Parameter(6)
        self.w_task = cp.Parameter(6)
        F = cp.Variable((4, 3))
        s = cp.Variable()
        C = self.C
        moment = sum(
            cp.hstack(
                [
                    C[i, 1] * F[i, 2] - C[i, 2] * F[i, 1],
                    C[i, 2] * F[i, 0] - C[i, 0] * F[i, 2],
                    C[i, 0] * F[i, 1] - C[i, 1] * F[i, 0],
                ]
            )
            for i in range(4)
        )
        if cone == "polyhedral":
            cones = [cp.abs(F[i, 0]) + cp.abs(F[i, 1]) <= self.mu * F[i, 2] for i in range(4)]
        else:
            cones = [cp.SOC(self.mu * F[i, 2], F[i, :2]) for i in range(4)]

        def balance(scale):
            total = self.w_fixed + scale * self.w_task
            return [cp.sum(F, axis=0) + total[:3] == 0, moment + total[3:] == 0]

        self.feasibility = cp.Problem(cp.Minimize(0), balance(1.0) + cones)
        self.scale = cp.Problem(cp.Maximize(s), balance(s) + cones + [s <= 10.0])

    def _set(self, inst: dict) -> None:
        self.C.value = inst["points"]
        self.mu.value = inst["mu"]
        self.w_fixed.value = inst["w_fixed"]
        self.w_task.value = inst["w_task"]

    def feasible(self, inst: dict) -> bool:
        self._set(inst)
        self.feasibility.solve(solver=cp.CLARABEL)
        assert self.feasibility.status in ("optimal", "infeasible"), self.feasibility.status
        return self.feasibility.status == "optimal"

    def max_scale(self, inst: dict) -> float:
        self._set(inst)
        self.scale.solve(solver=cp.CLARABEL)
        assert self.scale.status == "optimal", self.scale.status
        return float(self.scale.value)


@pytest.fixture(scope="module")
def patch_instances() -> list[dict]:
    rng = np.random.default_rng(4)
    return [_random_patch_instance(rng) for _ in range(200)]


@pytest.mark.parametrize("cone", ["polyhedral", "soc"])
def test_patch_equilibrium_matches_cvxpy(cone: str, patch_instances: list[dict]) -> None:
    ref = _Reference(cone)
    agree, excluded, feasible_count = 0, 0, 0
    for inst in patch_instances:
        s_ref = ref.max_scale(inst)  # scale 1 is feasible iff s_ref >= 1 (w_fixed feasible)
        if abs(s_ref - 1.0) < 1e-4:
            excluded += 1
            continue
        res = patch_equilibrium(inst["points"], UP, inst["mu"], inst["w_ext"], cone)
        expected = ref.feasible(inst)
        assert expected == (s_ref > 1.0)
        agree += res.feasible == expected
        feasible_count += expected
        if res.feasible:  # the returned forces are a valid certificate
            total = point_force_wrench(inst["points"], res.forces).sum(axis=0) + inst["w_ext"]
            assert np.linalg.norm(total) <= 1e-8 * np.linalg.norm(inst["w_ext"])
            cone_res, f_n = friction_cone_residual(UP, inst["mu"], res.forces)
            assert np.all(f_n >= -1e-9) and np.all(cone_res <= 1e-9 * f_n.max() ** 2)
    print(f"{cone}: {agree}/{200 - excluded} agree, {excluded} excluded, {feasible_count} feas")
    assert excluded <= 4
    assert 0.3 * 200 < feasible_count < 0.7 * 200
    assert agree == 200 - excluded


def test_patch_equilibrium_tilted_normals_matches_cvxpy() -> None:
    """Non-coplanar contacts with tilted normals (e.g. an object in a groove)."""
    rng = np.random.default_rng(7)
    counts = {"polyhedral": [0, 0], "soc": [0, 0]}
    for _ in range(25):
        pts = rng.uniform(-0.2, 0.2, (5, 3))
        nrm = rng.normal(size=(5, 3))
        nrm[:, 2] = np.abs(nrm[:, 2]) + 1.0
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        mu = rng.uniform(0.2, 0.8)
        w = np.r_[rng.normal(size=2) * 3, -20 + 5 * rng.normal(), 1.5 * rng.normal(size=3)]
        t1, t2 = mech.tangent_basis(nrm)
        for cone in counts:
            F = cp.Variable((5, 3))
            fn = [F[i] @ nrm[i] for i in range(5)]
            moment = sum(
                cp.hstack(
                    [
                        pts[i, 1] * F[i, 2] - pts[i, 2] * F[i, 1],
                        pts[i, 2] * F[i, 0] - pts[i, 0] * F[i, 2],
                        pts[i, 0] * F[i, 1] - pts[i, 1] * F[i, 0],
                    ]
                )
                for i in range(5)
            )
            cons = [cp.sum(F, axis=0) + w[:3] == 0, moment + w[3:] == 0]
            if cone == "soc":
                cons += [cp.SOC(mu * fn[i], F[i] - fn[i] * nrm[i]) for i in range(5)]
            else:
                cons += [
                    cp.abs(F[i] @ t1[i]) + cp.abs(F[i] @ t2[i]) <= mu * fn[i] for i in range(5)
                ]
            problem = cp.Problem(cp.Minimize(0), cons)
            problem.solve(solver=cp.CLARABEL)
            assert problem.status in ("optimal", "infeasible")
            verdict = patch_equilibrium(pts, nrm, mu, w, cone).feasible
            counts[cone][0] += verdict == (problem.status == "optimal")
            counts[cone][1] += verdict
    for cone, (agree, feasible) in counts.items():
        assert agree == 25, cone
        assert 3 <= feasible <= 22, cone


def test_patch_scale_interval_matches_cvxpy(patch_instances: list[dict]) -> None:
    for cone, count in [("polyhedral", 60), ("soc", 8)]:
        ref = _Reference(cone)
        for inst in patch_instances[:count]:
            s_ref = ref.max_scale(inst)
            iv = patch_scale_interval(
                inst["points"], UP, inst["mu"], inst["w_fixed"], inst["w_task"], cone
            )
            assert iv.lo <= 0.0 <= iv.hi  # w_fixed alone is in equilibrium
            if s_ref < 9.99:
                assert iv.hi == pytest.approx(s_ref, rel=1e-5)
            else:
                assert iv.hi >= 9.99
            margin = patch_scale_margin(
                inst["points"], UP, inst["mu"], inst["w_fixed"], inst["w_task"], cone
            )
            assert margin == pytest.approx(min(iv.hi - 1.0, 1.0 - iv.lo))
            assert (margin >= 0) == patch_equilibrium(
                inst["points"], UP, inst["mu"], inst["w_ext"], cone
            ).feasible or abs(margin) < 1e-5


def test_patch_casadi_forms(patch_instances: list[dict]) -> None:
    P = ca.SX.sym("P", 4, 3)
    mu = ca.SX.sym("mu")
    lam = ca.SX.sym("lam", 16)
    w = ca.SX.sym("w", 6)
    G_fun = ca.Function("G", [P, mu], [patch_generator_matrix_ca(P, UP, mu)])
    res_fun = ca.Function(
        "res", [P, mu, lam, w], [patch_equilibrium_residual_ca(P, UP, mu, lam, w)]
    )
    f = ca.SX.sym("f", 4, 3)
    soc_res = ca.Function("soc", [P, f, w], [patch_equilibrium_residual_soc_ca(P, f, w)])
    cone_res, f_n = patch_cone_residuals_soc_ca(UP, mu, f)
    cone_fun = ca.Function("cone", [mu, f], [cone_res, f_n])
    # symbolic normals (given as an expression) reproduce the numeric tangent rule for +z
    n_sym = ca.SX.sym("n", 3)
    G_sym_n = ca.Function("Gn", [P, mu, n_sym], [patch_generator_matrix_ca(P, n_sym, mu)])
    for inst in patch_instances[:40]:
        pts, m_, w_ext = inst["points"], inst["mu"], inst["w_ext"]
        G = patch_generator_matrix(pts, UP, m_)
        np.testing.assert_allclose(_dm(G_fun(pts, m_)), G, atol=TOL)
        np.testing.assert_allclose(_dm(G_sym_n(pts, m_, UP)), G, atol=TOL)
        res = patch_equilibrium(pts, UP, m_, w_ext)
        r_ca = _dm(res_fun(pts, m_, res.lam, w_ext)).ravel()
        np.testing.assert_allclose(r_ca, G @ res.lam + w_ext, atol=TOL)
        if res.feasible:
            assert np.linalg.norm(r_ca) <= 1e-9 * np.linalg.norm(w_ext)
        soc = patch_equilibrium(pts, UP, m_, w_ext, "soc")
        r_soc = _dm(soc_res(pts, soc.forces, w_ext)).ravel()
        total = point_force_wrench(pts, soc.forces).sum(axis=0) + w_ext
        np.testing.assert_allclose(r_soc, total, atol=TOL)
        assert np.linalg.norm(r_soc) == pytest.approx(soc.residual, rel=1e-6, abs=1e-9)
        c_ca, fn_ca = (_dm(x).ravel() for x in cone_fun(m_, soc.forces))
        c_np, fn_np = friction_cone_residual(UP, m_, soc.forces)
        np.testing.assert_allclose(c_ca, c_np, atol=TOL * max(1.0, np.abs(c_np).max()))
        np.testing.assert_allclose(fn_ca, fn_np, atol=TOL)
    # batch verdicts == single verdicts
    batch = [patch_instances[i] for i in range(10)]
    got = patch_feasible_batch(
        np.stack([b["points"] for b in batch]),
        UP,
        np.array([b["mu"] for b in batch]),
        np.stack([b["w_ext"] for b in batch]),
    )
    want = [patch_equilibrium(b["points"], UP, b["mu"], b["w_ext"]).feasible for b in batch]
    np.testing.assert_array_equal(got, want)


def test_patch_ipopt_reaches_same_verdict(patch_instances: list[dict]) -> None:
    P = ca.SX.sym("P", 4, 3)
    mu = ca.SX.sym("mu")
    w = ca.SX.sym("w", 6)
    lam = ca.SX.sym("lam", 16)
    nlp = {
        "x": lam,
        "p": ca.vertcat(ca.vec(P), mu, w),
        "f": ca.sumsqr(lam),
        "g": patch_equilibrium_residual_ca(P, UP, mu, lam, w),
    }
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}
    solver = ca.nlpsol("patch", "ipopt", nlp, opts)
    chosen = {True: 0, False: 0}
    for inst in patch_instances:
        iv = patch_scale_interval(inst["points"], UP, inst["mu"], inst["w_fixed"], inst["w_task"])
        if abs(iv.hi - 1.0) < 0.05:
            continue
        verdict = patch_equilibrium(inst["points"], UP, inst["mu"], inst["w_ext"]).feasible
        if chosen[verdict] >= 10:
            continue
        chosen[verdict] += 1
        p = np.concatenate([inst["points"].T.ravel(), [inst["mu"]], inst["w_ext"]])
        sol = solver(x0=np.ones(16), p=p, lbx=0.0, lbg=0.0, ubg=0.0)
        violation = np.abs(_dm(sol["g"])).max()
        ipopt_feasible = solver.stats()["success"] and violation < 1e-6
        assert ipopt_feasible == verdict, solver.stats()["return_status"]
        if chosen[True] == chosen[False] == 10:
            break
    assert chosen[True] == chosen[False] == 10


def _square(a: float) -> np.ndarray:
    return np.array([[a, a, 0.0], [-a, a, 0.0], [-a, -a, 0.0], [a, -a, 0.0]])


def test_square_patch_max_twist_by_hand() -> None:
    a, mu, mass = 0.1, 0.5, 2.0
    N = mass * GRAVITY
    w_fixed = gravity_wrench(mass, [0.0, 0.0, 0.05])
    twist = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    # polyhedral, axis-aligned generators: every corner gives at most a * mu f_n
    # exact cone: tangential force perpendicular to the radius a*sqrt(2)
    for cone, max_twist in [("polyhedral", mu * N * a), ("soc", mu * N * a * math.sqrt(2))]:
        iv = patch_scale_interval(_square(a), UP, mu, w_fixed, twist, cone)
        assert iv.hi == pytest.approx(max_twist, rel=1e-6)
        assert iv.lo == pytest.approx(-max_twist, rel=1e-6)
        for factor, ok in [(0.999, True), (1.001, False)]:
            w_ext = w_fixed + factor * max_twist * twist
            assert patch_equilibrium(_square(a), UP, mu, w_ext, cone).feasible is ok
    # the polyhedral cone is conservative: slightly above its limit the exact cone still holds
    w_ext = w_fixed + 1.2 * mu * N * a * twist
    assert not patch_equilibrium(_square(a), UP, mu, w_ext).feasible
    assert patch_equilibrium(_square(a), UP, mu, w_ext, "soc").feasible


def test_weight_fixturing_beam() -> None:
    a, b, mu = 0.3, 0.05, 0.3  # beam half-length along x, half-width along y
    beam_mass, weight_mass, tz = 1.0, 2.0, 1.5
    corners = np.array([[a, b, 0.0], [-a, b, 0.0], [-a, -b, 0.0], [a, -b, 0.0]])
    task = np.array([0.0, 0.0, 0.0, 0.0, 0.0, tz])  # twist about the beam centre
    beam = gravity_wrench(beam_mass, [0.0, 0.0, 0.02])

    def capacity(x_weight: float | None) -> float:
        """Hand derivation (polyhedral, a >= b): corner moments x f_y - y f_x with
        |f_x| + |f_y| <= mu f_n and sum f_y = 0 give max twist = mu (b N + 2 (a - b) f_L),
        f_L the normal load of the less loaded end."""
        if x_weight is None:
            return mu * beam_mass * GRAVITY * a
        N = (beam_mass + weight_mass) * GRAVITY
        f_light = 0.5 * (N - weight_mass * GRAVITY * abs(x_weight) / a)
        return mu * (b * N + 2 * (a - b) * f_light)

    def interval(x_weight: float | None, cone: str = "polyhedral") -> mech.ScaleInterval:
        fixed = beam if x_weight is None else beam + gravity_wrench(weight_mass, [x_weight, 0, 0.1])
        return patch_scale_interval(corners, UP, mu, fixed, task, cone)

    light = interval(None)
    assert light.hi * tz == pytest.approx(capacity(None), rel=1e-6)
    assert light.hi < 1.0  # the bare beam slips
    assert not patch_equilibrium(corners, UP, mu, beam + task).feasible
    centred = interval(0.0)
    assert centred.hi * tz == pytest.approx(capacity(0.0), rel=1e-6)
    assert capacity(0.0) == pytest.approx(mu * (beam_mass + weight_mass) * GRAVITY * a)
    assert centred.hi > 1.0  # the weight fixtures it
    fixed = beam + gravity_wrench(weight_mass, [0.0, 0.0, 0.1])
    assert patch_equilibrium(corners, UP, mu, fixed + task).feasible
    # the same weight near one end: the light end's friction limits the twist
    at_end = interval(0.25)
    assert at_end.hi * tz == pytest.approx(capacity(0.25), rel=1e-6)
    assert at_end.hi < 1.0 < centred.hi
    assert (
        patch_scale_margin(
            corners, UP, mu, beam + gravity_wrench(weight_mass, [0.25, 0, 0.1]), task
        )
        < 0
        < patch_scale_margin(corners, UP, mu, fixed, task)
    )
    # the exact cone shows the same direction
    assert interval(0.25, "soc").hi < interval(0.0, "soc").hi
    # the combined centre of mass (2 * 0.5 / 3 = 0.33 > a) beyond the support: it tips over
    assert interval(0.5).empty
    assert interval(0.4).hi > 0  # (combined COM at 0.27: still standing)


# --------------------------------------------------------------------------------------
# 5. the paper's knife grasps
# --------------------------------------------------------------------------------------
KNIFE = dict(N=45.0, r=0.01, mu=0.6)


def _knife_grasp_value(x_grasp: float, normal_axis: str, force: float, z_sign: float) -> float:
    blade = np.array([0.16, 0.0, 0.0])
    w_world = point_force_wrench(blade, [0.0, 0.0, force])  # the vegetable pushes back up
    y = {"top": np.array([0.0, 1.0, 0.0]), "side": np.array([0.0, 0.0, 1.0])}[normal_axis]
    z = z_sign * np.array([1.0, 0.0, 0.0])
    R = np.column_stack([np.cross(y, z), y, z])
    assert np.isclose(np.linalg.det(R), 1.0)
    w_contact = inverse_transform_wrench(R, [x_grasp, 0.0, 0.0], w_world)
    grasp = CircularPatch.of_kind(JointKind.GRASP, KNIFE["mu"], KNIFE["r"], KNIFE["N"])
    value = float(grasp.value(w_contact))
    assert value == pytest.approx(
        float(limit_surface_value_ca(w_contact, KNIFE["mu"], KNIFE["N"], KNIFE["r"], 2))
    )
    return value


def _knife_hand_value(lever: float, force: float) -> float:
    k = TORSION_FACTOR * KNIFE["r"]
    cap = 2 * KNIFE["mu"] * KNIFE["N"]
    return (force * lever) ** 2 / (k * cap) ** 2 + force**2 / cap**2


@pytest.mark.parametrize("z_sign", [1.0, -1.0])
def test_knife_grasps(z_sign: float) -> None:
    top_far = _knife_grasp_value(0.02, "top", 5.0, z_sign)
    assert top_far > 1.0
    assert top_far == pytest.approx(_knife_hand_value(0.14, 5.0), rel=1e-12)
    side_far = _knife_grasp_value(0.02, "side", 5.0, z_sign)
    assert side_far < 1.0
    assert side_far == pytest.approx(0.0, abs=1e-20)  # everything resisted by geometry
    top_near = _knife_grasp_value(0.095, "top", 3.0, z_sign)
    assert top_near < 1.0
    assert top_near == pytest.approx(_knife_hand_value(0.065, 3.0), rel=1e-12)


# --------------------------------------------------------------------------------------
# 6. torque limits
# --------------------------------------------------------------------------------------
def test_torque_limits() -> None:
    rng = np.random.default_rng(6)
    batch, nq = 100, 7
    J = rng.normal(size=(batch, 6, nq))
    w = rng.normal(size=(batch, 6)) * 20
    g = rng.normal(size=(batch, nq)) * 10
    tau_lim = np.array([87.0, 87, 87, 87, 12, 12, 12])
    tau = joint_torques(J, w, g)
    value = torque_limit_value(J, w, g, tau_lim)
    for i in range(batch):
        independent = J[i].T @ w[i] + g[i]
        np.testing.assert_allclose(tau[i], independent, atol=TOL)
        assert value[i] == pytest.approx(max(abs(independent[j]) / tau_lim[j] for j in range(nq)))
    assert 0 < np.sum(value <= 1.0) < batch

    Js, ws, gs = ca.SX.sym("J", 6, nq), ca.SX.sym("w", 6), ca.SX.sym("g", nq)
    fun = ca.Function(
        "tau",
        [Js, ws, gs],
        [
            joint_torques_ca(Js, ws, gs),
            torque_limit_value_ca(Js, ws, gs, tau_lim),
            torque_limit_residuals_ca(Js, ws, gs, tau_lim),
        ],
    )
    for i in range(batch):
        tau_ca, val_ca, res_ca = (_dm(x).ravel() for x in fun(J[i], w[i], g[i]))
        np.testing.assert_allclose(tau_ca, tau[i], atol=TOL)
        assert val_ca[0] == pytest.approx(value[i], rel=TOL)
        assert bool(np.all(res_ca <= 0.0)) == bool(value[i] <= 1.0)
    Jm, wm, gm = ca.MX.sym("J", 6, nq), ca.MX.sym("w", 6), ca.MX.sym("g", nq)
    mx = ca.Function("tau_mx", [Jm, wm, gm], [joint_torques_ca(Jm, wm, gm)])
    np.testing.assert_allclose(_dm(mx(J[0], w[0], g[0])).ravel(), tau[0], atol=TOL)


def test_patch_checks_use_scipys_nnls_core_without_importing_scipy_optimize() -> None:
    """A solve with a patch joint verifies and certifies with scipy's compiled NNLS but never
    imports the ``scipy.optimize`` package (0.4-0.6 s), nor ``scipy`` itself (20-25 ms); once
    the package is imported it reuses the same core, and both functions give the same
    numbers bit for bit."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    code = (
        "import sys\n"
        "import numpy as np\n"
        "from lgpforce import mechanics as mech, planner\n"
        "from lgpforce.problem import load_problem\n"
        "problem = load_problem('problems/nut_fingers.yaml')\n"
        "result = planner.solve_skeleton(problem, 'hand_twist left nut bolt top', paths=False)\n"
        "assert result.solved, result.reasons\n"
        "assert 'scipy.optimize' not in sys.modules and 'scipy' not in sys.modules\n"
        "core = sys.modules['scipy.optimize._slsqplib']\n"
        "import scipy.optimize\n"
        "assert scipy.optimize._nnls._nnls is core.nnls\n"
        "rng = np.random.default_rng(3)\n"
        "for _ in range(300):\n"
        "    A, b = rng.normal(size=(6, 24)), rng.normal(size=6)\n"
        "    x1, r1 = mech._nnls()(A, b, maxiter=200)\n"
        "    x2, r2 = scipy.optimize.nnls(A, b, maxiter=200)\n"
        "    assert np.array_equal(x1, x2) and r1 == r2\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_nnls_falls_back_to_scipy_optimize_and_keeps_its_iteration_error(monkeypatch) -> None:
    """With ``scipy.optimize`` imported, or no compiled core to load, ``_nnls`` is the
    package's own function; the core's wrapper raises scipy's error at the iteration limit
    (a problem Lawson-Hanson needs three steps for, given one)."""
    import scipy.optimize

    monkeypatch.setattr(mech, "_NNLS", None)
    assert mech._nnls() is scipy.optimize.nnls
    monkeypatch.setattr(mech, "_NNLS", None)
    monkeypatch.delitem(sys.modules, "scipy.optimize")
    monkeypatch.setattr(mech, "_load_nnls_core", lambda: None)
    assert mech._nnls().__module__ == "scipy.optimize._nnls"
    monkeypatch.undo()
    monkeypatch.setattr(mech, "_NNLS_CORE", "scipy.optimize._no_such_core")
    assert mech._load_nnls_core() is None  # a scipy without the core: the package
    monkeypatch.undo()
    core = mech._load_nnls_core()  # the module scipy.optimize loaded: it passes the probe
    assert core is sys.modules["scipy.optimize._slsqplib"].nnls
    wrapped = mech._core_nnls(core)
    A, b = np.eye(3), np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(wrapped(A, b)[0], b)
    for nnls in (wrapped, scipy.optimize.nnls):
        with pytest.raises(RuntimeError, match="Maximum number of iterations"):
            nnls(A, b, maxiter=1)


@pytest.mark.parametrize("package", [False, True])
def test_nnls_batch_is_the_case_by_case_nnls_bit_for_bit(monkeypatch, package: bool) -> None:
    """``_nnls_batch`` (the Monte Carlo batches' NNLS, inputs checked once) gives what
    ``_nnls`` gives case by case, through the compiled core or scipy's own function; a NaN
    anywhere in the batch and the iteration limit raise as scipy does."""
    import scipy.optimize

    monkeypatch.setattr(mech, "_NNLS", scipy.optimize.nnls if package
                        else mech._core_nnls(mech._load_nnls_core()))
    rng = np.random.default_rng(7)
    A = np.swapaxes(rng.normal(size=(300, 24, 6)), 1, 2)  # (300, 6, 24), not C-ordered
    b = rng.normal(size=(300, 6))
    got = mech._nnls_batch(A, b, 50 * 24)
    for i in range(300):
        assert got[i].tobytes() == mech._nnls()(A[i], b[i], maxiter=50 * 24)[0].tobytes()
    bad = b.copy()
    bad[123, 4] = np.nan
    with pytest.raises(ValueError, match="infs or NaNs"):
        mech._nnls_batch(A, bad, 50 * 24)
    with pytest.raises(RuntimeError, match="Maximum number of iterations"):
        mech._nnls_batch(np.eye(3)[None], np.array([[1.0, 2.0, 3.0]]), 1)
