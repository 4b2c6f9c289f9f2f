"""lgpforce's KKT solver (``lgpforce/kkt.c`` behind MA27's interface): its factorisations
against numpy's dense algebra, its inertia against the eigenvalues, its failures as Ipopt
reads them, and Ipopt's optima with it against clarabel's and MUMPS's."""

from __future__ import annotations

import ctypes
import os

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest

from lgpforce import linsolve, native
from lgpforce.jit import compiler

INT = ctypes.POINTER(ctypes.c_int)
REAL = ctypes.POINTER(ctypes.c_double)


@pytest.fixture(scope="module")
def lib() -> ctypes.CDLL:
    if compiler() is None:
        pytest.skip("no C compiler on the PATH: Ipopt keeps MUMPS")
    path = linsolve.library()
    assert path is not None, "the solver must build on a machine with a C compiler"
    return ctypes.CDLL(str(path))


def _ints(a: np.ndarray) -> INT:
    return a.ctypes.data_as(INT)


def _reals(a: np.ndarray) -> REAL:
    return a.ctypes.data_as(REAL)


class Factor:
    """One matrix through ma27id/ad/bd/cd as Ipopt calls them (1-based triplets, the
    workspaces sized from the analysis's INFO(5), INFO(6) times five)."""

    def __init__(self, lib: ctypes.CDLL, rows: list[int], cols: list[int], values: list[float],
                 n: int, pivtol: float = linsolve.PIVTOL, la: int | None = None):
        self.lib, self.n = lib, ctypes.c_int(n)
        self.irn = np.asarray(rows, np.int32) + 1
        self.icn = np.asarray(cols, np.int32) + 1
        self.nz = ctypes.c_int(len(rows))
        self.icntl, self.cntl = np.zeros(30, np.int32), np.zeros(5)
        lib.ma27id_(_ints(self.icntl), _reals(self.cntl))
        self.cntl[0] = pivtol
        self.ikeep, self.info = np.zeros(3 * n, np.int32), np.zeros(20, np.int32)
        self.nsteps, iflag, ops = ctypes.c_int(0), ctypes.c_int(0), ctypes.c_double(0)
        scratch = np.zeros(2 * n + 1, np.int32)
        lib.ma27ad_(ctypes.byref(self.n), ctypes.byref(self.nz), _ints(self.irn),
                    _ints(self.icn), _ints(scratch), ctypes.byref(ctypes.c_int(1)),
                    _ints(self.ikeep), _ints(scratch), ctypes.byref(self.nsteps),
                    ctypes.byref(iflag), _ints(self.icntl), _reals(self.cntl),
                    _ints(self.info), ctypes.byref(ops))
        self.analysis_flag = iflag.value
        self.la = la if la is not None else max(len(rows), 5 * int(self.info[4]))
        self.liw = 5 * int(self.info[5])
        self.values = np.asarray(values, float)

    def factorise(self, retry: bool = True) -> int:
        """MA27BD on the values; its INFO(1) (0, -5 singular, or -3/-4: too little room,
        which with ``retry`` makes the workspace twice what it asks for and calls again, as
        Ipopt does)."""
        flag = self._factorise()
        while retry and flag in (-3, -4):
            if flag == -3:
                self.liw = 2 * int(self.info[1])
            else:
                self.la = 2 * int(self.info[1])
            flag = self._factorise()
        return flag

    def _factorise(self) -> int:
        self.a = np.zeros(self.la)
        self.a[:len(self.values)] = self.values
        self.iw = np.zeros(self.liw, np.int32)
        self.maxfrt = ctypes.c_int(0)
        iw1 = np.zeros(2 * self.n.value, np.int32)
        self.lib.ma27bd_(ctypes.byref(self.n), ctypes.byref(self.nz), _ints(self.irn),
                         _ints(self.icn), _reals(self.a), ctypes.byref(ctypes.c_int(self.la)),
                         _ints(self.iw), ctypes.byref(ctypes.c_int(self.liw)),
                         _ints(self.ikeep), ctypes.byref(self.nsteps),
                         ctypes.byref(self.maxfrt), _ints(iw1), _ints(self.icntl),
                         _reals(self.cntl), _ints(self.info))
        return int(self.info[0])

    @property
    def negative(self) -> int:
        return int(self.info[14])

    @property
    def dense_rows(self) -> int:
        return int(self.iw[1])

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        x = np.array(rhs, float)
        w, iw1, info = np.zeros(1), np.zeros(1, np.int32), np.zeros(20, np.int32)
        self.lib.ma27cd_(ctypes.byref(self.n), _reals(self.a), ctypes.byref(ctypes.c_int(self.la)),
                         _ints(self.iw), ctypes.byref(ctypes.c_int(self.liw)), _reals(w),
                         ctypes.byref(self.maxfrt), _reals(x), _ints(iw1),
                         ctypes.byref(self.nsteps), _ints(self.icntl), _ints(info))
        return x


def kkt(rng: np.random.Generator, nx: int, mc: int, md: int, sigma_decades: float,
        delta: float = 0.0) -> np.ndarray:
    """Ipopt's augmented system [W, 0, Jc', Jd'; 0, S, 0, -I; Jc, 0, -d, 0; Jd, -I, 0, -d]
    with the slacks' barrier terms S spread over 10^+-sigma_decades."""
    n = nx + md + mc + md
    W = rng.normal(size=(nx, nx))
    Jc = rng.normal(size=(mc, nx)) * (rng.random((mc, nx)) < 0.3)
    Jc[np.arange(mc), rng.integers(0, nx, mc)] = 1.0 + rng.random(mc)
    Jd = rng.normal(size=(md, nx)) * (rng.random((md, nx)) < 0.15)
    K = np.zeros((n, n))
    K[:nx, :nx] = W + W.T
    s, c, d = nx, nx + md, nx + md + mc
    K[s:c, s:c] = np.diag(10.0 ** rng.uniform(-sigma_decades, sigma_decades, md))
    K[c:d, :nx], K[:nx, c:d] = Jc, Jc.T
    K[d:, :nx], K[:nx, d:] = Jd, Jd.T
    K[d:, s:c], K[s:c, d:] = -np.eye(md), -np.eye(md)
    K[c:, c:] -= delta * np.eye(mc + md)
    return K


def triplets(K: np.ndarray, rng: np.random.Generator) -> tuple[list, list, list]:
    """The lower triangle in shuffled order, some diagonal entries split in two (as Ipopt
    adds its perturbations) and some entries given in the upper triangle."""
    rows, cols = np.nonzero(np.tril(K))
    rows, cols, values = list(rows), list(cols), list(K[rows, cols])
    for k in range(0, len(rows), 5):
        if rows[k] == cols[k]:
            values[k] -= 0.25
            rows.append(rows[k]), cols.append(cols[k]), values.append(0.25)
        else:
            rows[k], cols[k] = cols[k], rows[k]
    order = rng.permutation(len(rows))
    return [rows[k] for k in order], [cols[k] for k in order], [values[k] for k in order]


def test_solves_kkt_systems_to_rounding(lib):
    rng = np.random.default_rng(7)
    errors, dense = [], []
    for _ in range(120):
        nx = int(rng.integers(3, 30))
        K = kkt(rng, nx, int(rng.integers(0, nx)), int(rng.integers(0, 60)),
                float(rng.choice([0.0, 4.0, 10.0])), float(rng.choice([0.0, 1e-8])))
        f = Factor(lib, *triplets(K, rng), K.shape[0])
        flag = f.factorise()
        if flag == -5:  # singular: only where the matrix is, to rounding
            eig = np.abs(np.linalg.eigvalsh(K))
            assert eig.min() < 1e-13 * eig.max()
            continue
        assert flag == 0
        b = rng.normal(size=K.shape[0])
        x = f.solve(b)
        errors.append(np.linalg.norm(K @ x - b) /
                      (np.linalg.norm(K, np.inf) * np.linalg.norm(x) + np.linalg.norm(b)))
        dense.append(f.dense_rows / K.shape[0])
    assert len(errors) > 110 and max(errors) < 1e-13
    assert np.median(dense) < 0.6  # the slacks' rows are eliminated, not factorised densely


def test_inertia_is_the_count_of_negative_eigenvalues(lib):
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(150):
        nx = int(rng.integers(2, 25))
        K = kkt(rng, nx, int(rng.integers(0, nx)), int(rng.integers(0, 40)), 3.0)
        eig = np.linalg.eigvalsh(K)
        if np.abs(eig).min() < 1e-6 * np.abs(eig).max():
            continue  # the sign of a near-zero eigenvalue is not well defined
        f = Factor(lib, *triplets(K, rng), K.shape[0])
        assert f.factorise() == 0
        assert f.negative == int((eig < 0).sum())
        checked += 1
    assert checked > 100


def test_a_failed_leaf_pivot_is_taken_with_its_row(lib):
    """A slack whose barrier term is tiny (an inactive inequality: 1e-12) fails the 1x1 test
    against its coupling (1); with its multiplier's row as a 2x2 pivot it is still
    eliminated, and the solve stays accurate where a 1x1 pivot would lose 1e-4 of it."""
    rng = np.random.default_rng(3)
    K = kkt(rng, 6, 2, 10, 0.0)
    s = 6
    K[s, s] = 1e-12
    f = Factor(lib, *triplets(K, rng), K.shape[0])
    assert f.factorise() == 0
    assert f.dense_rows == 6 + 2  # the primal variables and the equalities only
    b = rng.normal(size=K.shape[0])
    assert np.allclose(f.solve(b), np.linalg.solve(K, b), rtol=1e-9, atol=1e-9)


def restoration_kkt(rng: np.random.Generator, nx: int, m: int) -> np.ndarray:
    """The shape of Ipopt's restoration phase: each constraint row c_i carries two leaves,
    its slacks p_i and n_i ([W, Jt, 0, 0; J, -d, -I, I; 0, -I, Sp, 0; 0, I, 0, Sn]), whose
    barrier terms span 10^+-12, so that none, one or both of a row's leaves fail the test."""
    n = nx + 3 * m
    K = np.zeros((n, n))
    W = rng.normal(size=(nx, nx))
    K[:nx, :nx] = W + W.T + nx * np.eye(nx)
    J = rng.normal(size=(m, nx)) * (rng.random((m, nx)) < 0.4)
    c, pp, nn = nx, nx + m, nx + 2 * m
    K[c:pp, :nx], K[:nx, c:pp] = J, J.T
    K[c:pp, c:pp] = -1e-9 * np.eye(m)
    K[pp:nn, c:pp], K[c:pp, pp:nn] = -np.eye(m), -np.eye(m)
    K[nn:, c:pp], K[c:pp, nn:] = np.eye(m), np.eye(m)
    K[pp:nn, pp:nn] = np.diag(10.0 ** rng.uniform(-12, 12, m))
    K[nn:, nn:] = np.diag(10.0 ** rng.uniform(-12, 12, m))
    return K


def test_rows_with_two_leaves_as_in_the_restoration_phase(lib):
    rng = np.random.default_rng(13)
    for _ in range(40):
        K = restoration_kkt(rng, int(rng.integers(2, 15)), int(rng.integers(1, 25)))
        eig = np.linalg.eigvalsh(K)
        f = Factor(lib, *triplets(K, rng), K.shape[0])
        assert f.factorise() == 0
        if np.abs(eig).min() > 1e-8 * np.abs(eig).max():
            assert f.negative == int((eig < 0).sum())
        b = rng.normal(size=K.shape[0])
        x = f.solve(b)
        assert np.linalg.norm(K @ x - b) <= 1e-13 * (
            np.linalg.norm(K, np.inf) * np.linalg.norm(x) + np.linalg.norm(b))


def test_singular_and_short_workspace_are_reported_as_ma27_does(lib):
    rng = np.random.default_rng(5)
    K = kkt(rng, 5, 2, 4, 0.0)
    K[5 + 4, :], K[:, 5 + 4] = 0.0, 0.0  # an equality row of zeros (and no perturbation)
    K[0, 0] += 1.0
    rows, cols = np.nonzero(np.tril(K))
    rows, cols = list(rows) + [9], list(cols) + [9]  # the row is there, all zero
    f = Factor(lib, rows, cols, list(K[rows[:-1], cols[:-1]]) + [0.0], K.shape[0])
    assert f.factorise() == -5
    K = kkt(rng, 6, 3, 5, 1.0)  # two equalities' rows equal to 1e-17 (dependent): singular
    K[6 + 5 + 1, :6] = K[6 + 5, :6] * (1 + 1e-17)
    K[:6, 6 + 5 + 1] = K[6 + 5 + 1, :6]
    assert Factor(lib, *triplets(K, rng), K.shape[0]).factorise() == -5
    K = kkt(rng, 8, 3, 6, 1.0)
    rows, cols, values = triplets(K, rng)
    small = Factor(lib, rows, cols, values, K.shape[0], la=len(values) + 10)
    assert small.factorise(retry=False) == -4 and small.info[1] > len(values) + 10
    small.la = int(small.info[1])
    assert small.factorise(retry=False) == 0
    bad = Factor(lib, [0, 7], [0, 0], [1.0, 1.0], 3)
    assert bad.analysis_flag == 1  # an index out of range


def _qp(solver_options: dict) -> np.ndarray:
    rng = np.random.default_rng(2)
    n, m = 12, 30
    M = rng.normal(size=(n, n))
    Q, q = M @ M.T + np.eye(n), rng.normal(size=n)
    A, b = rng.normal(size=(m, n)), rng.random(m)
    x = ca.SX.sym("x", n)
    nlp = {"x": x, "f": 0.5 * ca.mtimes([x.T, Q, x]) + ca.dot(q, x),
           "g": ca.vertcat(ca.mtimes(A, x) - b, ca.sum1(x))}
    solver = ca.nlpsol("qp", "ipopt", nlp, {"ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-10}
                                            | solver_options, "print_time": False})
    result = solver(x0=np.zeros(n), lbg=np.r_[-np.inf * np.ones(m), 1.0],
                    ubg=np.r_[np.zeros(m), 1.0])
    assert solver.stats()["success"]
    xc = cp.Variable(n)
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(xc, Q) + q @ xc),
               [A @ xc <= b, cp.sum(xc) == 1.0]).solve(solver=cp.CLARABEL)
    return np.array(result["x"]).ravel(), xc.value


def test_ipopt_with_it_finds_clarabels_optimum(lib):
    ours, clarabel = _qp(linsolve.ipopt_options())
    assert linsolve.ipopt_options()["linear_solver"] == "ma27"
    assert np.allclose(ours, clarabel, atol=1e-6)


def test_ipopt_with_it_matches_mumps_on_a_nonconvex_program(lib):
    x = ca.SX.sym("x", 4)
    f = 100 * (x[1] - x[0] ** 2) ** 2 + (1 - x[0]) ** 2 + (x[2] - x[3]) ** 4 + x[3] ** 2
    g = ca.vertcat(ca.sumsqr(x) - 3.0, x[0] * x[2] + x[1], x[0] + x[1] + x[2] + x[3])
    nlp = {"x": x, "f": f, "g": g}
    answers = []
    for options in (linsolve.ipopt_options(), {}):
        solver = ca.nlpsol("r", "ipopt", nlp, {"ipopt": {"print_level": 0, "sb": "yes"}
                                               | options, "print_time": False})
        r = solver(x0=[0.5, 0.5, 0.5, 0.5], lbg=[-np.inf, 0.1, 1.0], ubg=[0.0, np.inf, 1.0])
        assert solver.stats()["success"]
        answers.append(np.array(r["x"]).ravel())
    assert np.allclose(answers[0], answers[1], atol=1e-7)


def test_mumps_can_be_asked_for(monkeypatch):
    monkeypatch.setattr(linsolve, "_LIBRARY", [])
    monkeypatch.setenv("LGPFORCE_LINEAR_SOLVER", "mumps")
    assert linsolve.ipopt_options() == {} and linsolve.name() == "mumps"
    monkeypatch.setattr(linsolve, "_LIBRARY", [])
    monkeypatch.setenv("LGPFORCE_LINEAR_SOLVER", "ma57")
    with pytest.raises(ValueError, match="LGPFORCE_LINEAR_SOLVER"):
        linsolve.library()


def test_an_unwritable_cache_builds_it_in_the_temporary_directory(lib, monkeypatch,
                                                                 tmp_path):
    blocked = tmp_path / "a-file"
    blocked.write_text("not a directory")
    monkeypatch.setattr(native, "cache_dir", lambda: blocked / "cache")
    monkeypatch.setattr(native.tempfile, "gettempdir", lambda: str(tmp_path / "tmp"))
    monkeypatch.setattr(linsolve, "_LIBRARY", [])
    built = linsolve.library()
    assert built is not None and built.parent == tmp_path / "tmp" / f"lgpforce-native-{os.getuid()}"
    assert linsolve.ipopt_options()["hsllib"] == str(built)


def test_a_solver_that_does_not_compile_leaves_mumps_with_a_warning(lib, monkeypatch,
                                                                   tmp_path):
    broken = tmp_path / "kkt.c"
    broken.write_text("this is not C\n")
    monkeypatch.setattr(linsolve, "SOURCE", broken)
    monkeypatch.setattr(native, "cache_dir", lambda: tmp_path / "cache")
    monkeypatch.setattr(linsolve, "_LIBRARY", [])
    with pytest.warns(RuntimeWarning, match="could not be built"):
        assert linsolve.ipopt_options() == {}
    assert linsolve.name() == "mumps"


def test_a_plan_names_the_linear_solver_it_was_solved_with(lib):
    from pathlib import Path

    from lgpforce import load_problem, solve_skeleton

    root = Path(__file__).resolve().parents[1]
    problem = load_problem(root / "problems" / "nut_fingers.yaml")
    result = solve_skeleton(problem, "hand_twist left nut bolt top", paths=False)
    assert result.solved
    assert result.plan["timing"]["nlp"]["linear_solver"] == "lgpforce kkt"
