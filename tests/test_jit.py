"""lgpforce.jit: compiled CasADi functions reproduce the virtual machine bit for bit, the cache
refuses a library that does not, and every way of not compiling falls back to the function."""

from __future__ import annotations

import os
import time

import casadi as ca
import numpy as np
import pytest

from lgpforce import jit


def _branchy() -> ca.Function:
    """An SX function through the operations the path program uses (and some branches)."""
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2, 2)
    d = ca.sqrt(ca.fmax(x[0], 0) ** 2 + ca.fmin(x[1], 0) ** 2 + 1e-10) - 1e-5
    soft = -0.004 * ca.log(ca.exp(-x[2] / 0.004) + ca.exp(-ca.fabs(x[0]) / 0.004))
    return ca.Function("jit_probe_fn", [x, y], [ca.vertcat(d, soft, ca.sin(x[2]) * y[0, 1]),
                                                ca.mtimes(y, ca.vertcat(x[0], x[1]))])


def test_nans_compare_as_nans_whatever_their_sign_bit():
    """A NaN's sign bit depends on the operation that made it (here a negation), not on the
    value: the fingerprint compares NaNs as NaNs, so such a function is not refused."""
    x = ca.SX.sym("x", 3)
    nan = ca.sqrt(-1 - x * x)
    plus, minus = (ca.Function("jit_nan", [x], [ca.vertcat(x, sign * nan)]) for sign in (1, -1))
    probes = jit._Fingerprint.of(plus).probes
    raw = [np.array(f.call(probes[0])[0]).tobytes() for f in (plus, minus)]
    assert raw[0] != raw[1] and np.isnan(np.array(plus.call(probes[0])[0])[3:]).all()
    assert jit._outputs(plus, probes) == jit._outputs(minus, probes)


def _outputs(fn: ca.Function, args: list[np.ndarray]) -> list[np.ndarray]:
    return [np.array(out) for out in fn.call([ca.DM(a) for a in args])]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("LGPFORCE_CACHE", str(tmp_path))
    monkeypatch.delenv("LGPFORCE_JIT", raising=False)
    monkeypatch.setattr(jit, "_PENDING", [])
    monkeypatch.setattr(jit, "_PENDING_PROGRAMS", [])
    monkeypatch.setattr(jit, "_COMPILERS_STARTED", set())
    if jit.compiler() is None:
        pytest.skip("no C compiler on this machine")
    return tmp_path


def test_compiled_reproduces_the_virtual_machine_bit_for_bit(cache):
    fn = _branchy()
    fast = jit.compiled(fn, wait=True)
    assert fast.class_name() == "External"
    assert [p.name for p in cache.iterdir()] == [jit.library_path(fn, jit.compiler()).name]
    # the library declares the function's Jacobian sparsity (a bare one would be dense)
    for o in range(fn.n_out()):
        for i in range(fn.n_in()):
            assert fast.jac_sparsity(o, i) == fn.jac_sparsity(o, i)
    assert fn.jac_sparsity(0, 0).nnz() < fn.size1_out(0) * fn.nnz_in(0)
    rng = np.random.default_rng(1)
    for _ in range(200):
        args = [rng.normal(0, 1e-2 * 10 ** rng.integers(0, 4), 3), rng.normal(0, 3, (2, 2))]
        for a, b in zip(_outputs(fn, args), _outputs(fast, args), strict=True):
            assert a.tobytes() == b.tobytes()


def test_a_miss_compiles_in_the_background_for_the_next_process(cache):
    fn = _branchy()
    assert jit.compiled(fn).class_name() == "SXFunction"  # this process keeps the VM
    assert jit.pending() == [fn.name()]
    so = jit.library_path(fn, jit.compiler())
    assert so.with_suffix(".lock").exists()
    deadline = time.time() + 120
    while not so.exists() and time.time() < deadline:
        time.sleep(0.1)
    assert jit.compiled(fn).class_name() == "External"
    assert jit.pending() == [fn.name()]  # (only the miss)
    while so.with_suffix(".lock").exists() and time.time() < deadline:
        time.sleep(0.1)
    assert sorted(p.suffix for p in cache.iterdir()) == [".so"]  # source and lock removed


def test_a_changed_function_is_a_miss_and_a_wrong_library_is_refused(cache):
    fn = _branchy()
    x = ca.SX.sym("x", 3)
    other = ca.Function("jit_probe_fn", [x, ca.SX.sym("y", 2, 2)], [ca.vertcat(x[0], x[1], x[2]),
                                                                  ca.SX.zeros(2, 1)])
    assert jit.library_path(other, jit.compiler()) != jit.library_path(fn, jit.compiler())
    wrong = jit.compiled(other, wait=True)
    assert wrong.class_name() == "External"
    # the other function's library where fn's belongs: same name and sparsity, other values
    so = jit.library_path(fn, jit.compiler())
    jit.library_path(other, jit.compiler()).rename(so)
    assert jit.compiled(fn).class_name() == "SXFunction"
    assert so.with_suffix(".failed").exists()  # not loaded again by later processes
    assert not so.with_suffix(".lock").exists()  # nor compiled again


@pytest.mark.parametrize("setting", ["off", "no compiler", "cache off"])
def test_nothing_compiles_when_switched_off(cache, monkeypatch, setting):
    if setting == "off":
        monkeypatch.setenv("LGPFORCE_JIT", "off")
    elif setting == "no compiler":
        monkeypatch.setenv("CC", "lgpforce-no-such-compiler")
        assert jit.compiler() is None
    else:
        monkeypatch.setenv("LGPFORCE_CACHE", "off")
    assert jit.compiled(_branchy(), wait=True).class_name() == "SXFunction"
    assert list(cache.iterdir()) == []


def test_a_failed_compilation_is_not_tried_again(cache):
    """A compiler error leaves no library, no lock and no source, only the compiler's
    messages, after which that function stays in the virtual machine (no new attempt)."""
    fn = _branchy()
    so = jit.library_path(fn, jit.compiler())
    source = cache / "jit_broken_1.c"
    source.write_text("this is not C\n")
    so.with_suffix(".lock").write_text("")
    assert jit.build(jit.compiler(), source, so) != 0
    assert [p.suffix for p in cache.iterdir()] == [".failed"]
    assert b"error" in so.with_suffix(".failed").read_bytes()
    assert jit.compiled(fn, wait=True).class_name() == "SXFunction"
    assert [p.suffix for p in cache.iterdir()] == [".failed"]


def test_the_path_programs_jacobian_is_the_same_compiled(cache, monkeypatch):
    """The path program on its four compiled functions: the same constraint values,
    Jacobian sparsity (CasADi propagates it through the libraries' declared sparsity) and
    Jacobian values, bit for bit."""
    from lgpforce import path
    from lgpforce.robots import load_arm

    def program(setting: str) -> path._Solver:
        monkeypatch.setenv("LGPFORCE_JIT", setting)
        built = path._Solver(load_arm("panda", 0.04), path._link_spheres("panda", 0.04), 4, 2,
                             path.PathOptions())
        assert built.compiled == (2 if setting == "wait" else 0)  # the rows and centres
        _ = built.solver  # with the solver, the Jacobian's two functions
        return built

    slow, fast = program("off"), program("wait")
    assert (slow.compiled, fast.compiled) == (0, 4)
    # with all four compiled and verified, the functions are stamped: a later program is
    # assembled from the stamp without building any SX
    monkeypatch.setattr(path, "_built", lambda *args: pytest.fail("built from SX"))
    stamped = program("wait")
    rng = np.random.default_rng(3)
    x = rng.uniform(-1.5, 1.5, fast.solver.size_in("x0")[0])
    p = rng.normal(0, 0.3, fast.solver.size_in("p")[0])
    for other in (fast, stamped):
        # the guess check (built without the solver) gives the solver's constraints bit for bit
        check = other._check.call([ca.DM(x), ca.DM(p)])[0]
        nlp_g = slow.solver.get_function("nlp_g").call([ca.DM(x), ca.DM(p)])[0]
        assert np.array(check.nonzeros()).tobytes() == np.array(nlp_g.nonzeros()).tobytes()
        for name in ("nlp_g", "nlp_jac_g"):
            a = slow.solver.get_function(name).call([ca.DM(x), ca.DM(p)])
            b = other.solver.get_function(name).call([ca.DM(x), ca.DM(p)])
            for u, v in zip(a, b, strict=True):
                assert u.sparsity() == v.sparsity()
                assert np.array(u.nonzeros()).tobytes() == np.array(v.nonzeros()).tobytes()
    assert (stamped.s, stamped.radii.tobytes()) == (slow.s, slow.radii.tobytes())


def test_a_stamp_is_not_taken_after_its_library_or_the_source_changed(cache, monkeypatch):
    """The stamp of the path functions names their libraries as they were when verified
    (size and modification time) and is keyed by lgpforce's source as this process imported
    it: a touched or failed library is a miss, another source is another key, and a process
    whose source files changed on disk since it imported lgpforce records nothing (its
    functions may not be what the files now say)."""
    import json

    import lgpforce
    from lgpforce import cache as cache_module
    from lgpforce import path
    from lgpforce.cache import cache_file
    from lgpforce.robots import load_arm

    model, spheres = load_arm("panda", 0.04), path._link_spheres("panda", 0.04)
    key = path._stamp_key(model, spheres, 2)
    fn = _branchy()  # a small compiled function stands in for the four
    monkeypatch.setenv("LGPFORCE_JIT", "wait")
    ext = jit.compiled(fn, wait=True)
    loaded = jit.loaded_from(ext)
    assert loaded is not None and jit.loaded_from(fn) is None  # the VM function has none
    so = loaded[0]
    assert loaded[1:] == (so.stat().st_size, so.stat().st_mtime_ns)
    block = ca.Sparsity.dense(2, 3)
    monkeypatch.setattr(path, "_FUNCTION_NAMES", (fn.name(),) * 4)
    stamp = cache_file("path-functions", key, ".json")
    monkeypatch.setattr(cache_module, "source_digest", lambda: "edited since the import")
    path._stamp(key, (ext,) * 4, 9, np.arange(3.0), 7, block)
    assert not stamp.exists()  # the files changed since this process imported lgpforce
    monkeypatch.undo()
    monkeypatch.setenv("LGPFORCE_CACHE", str(cache))
    monkeypatch.setenv("LGPFORCE_JIT", "wait")
    monkeypatch.setattr(path, "_FUNCTION_NAMES", (fn.name(),) * 4)
    path._stamp(key, (ext,) * 4, 9, np.arange(3.0), 7, block)
    found = path._stamped(key)
    assert found is not None and (found.s, found.nq, found.radii.tolist()) == (9, 7, [0, 1, 2])
    assert found.jacobians()[2] == block
    assert json.loads(stamp.read_bytes())["s"] == 9
    so.with_suffix(".failed").write_text("")
    assert path._stamped(key) is None  # a library marked failed since
    so.with_suffix(".failed").unlink()
    info = so.stat()
    os.utime(so, ns=(info.st_atime_ns, info.st_mtime_ns + 1000))
    assert path._stamped(key) is None  # the library changed after the stamp
    monkeypatch.setattr(lgpforce, "SOURCE_DIGEST", "another source")
    assert path._stamp_key(model, spheres, 2) != key
    monkeypatch.undo()
    assert path._stamp_key(model, spheres, 3) != key


def test_without_the_sparsity_declaration_casadi_sees_a_dense_library(cache):
    """``sparsity=False`` (a function nothing differentiates): the same values, another
    cache entry, and CasADi takes every Jacobian block of the library as dense — why the
    declaration is needed wherever sparsity is propagated."""
    fn = _branchy()
    bare = jit.compiled(fn, wait=True, sparsity=False)
    assert bare.class_name() == "External"
    assert bare.jac_sparsity(0, 0).nnz() == fn.size1_out(0) * fn.nnz_in(0)
    assert fn.jac_sparsity(0, 0).nnz() < bare.jac_sparsity(0, 0).nnz()
    args = [np.array([0.3, -0.2, 0.01]), np.eye(2)]
    for a, b in zip(_outputs(fn, args), _outputs(bare, args), strict=True):
        assert a.tobytes() == b.tobytes()
    cc = jit.compiler()
    declared = jit.library_path(fn, cc)
    assert not declared.exists() and declared != jit.library_path(
        fn, cc, jit._Fingerprint.of(fn, sparsity=False))


def test_a_lock_left_by_a_dead_compilation_is_taken_over(cache):
    """A compilation killed midway leaves its lock (naming its process) and its source: a
    process that waits for the library notices that the process is gone, compiles it itself
    and removes the leftovers; a lock of a live process is waited for."""
    import subprocess

    fn = _branchy()
    so = jit.library_path(fn, jit.compiler())
    gone = subprocess.Popen(["true"])
    gone.wait()
    so.with_suffix(".lock").write_text(str(gone.pid))
    (cache / f"{so.stem.replace('-', '_')}_{gone.pid}.c").write_text("half a source")
    assert jit._stale(so.with_suffix(".lock"))
    assert jit.compiled(fn, wait=True).class_name() == "External"
    assert [p.suffix for p in cache.iterdir()] == [".so"]
    alive = cache / "jit-other.lock"
    alive.write_text(str(os.getpid()))
    assert not jit._stale(alive)


@pytest.mark.parametrize("compiling", ["nothing", "path", "programs"])
def test_lgpforce_solve_says_when_it_ran_while_compiling(cache, monkeypatch, capsys, compiling):
    """``lgpforce solve`` ends with a note on stderr when it planned paths (or solved
    keyframe programs) in the VM while their compiled functions were being built (a first
    run on a machine, or of a problem), and says nothing once they are in the cache or with
    --quiet / --json."""
    from lgpforce import cli

    def solve(args):  # what a solve leaves behind, without solving
        if compiling == "path":
            jit._PENDING.append("path_rows")
        elif compiling == "programs":
            jit._PENDING_PROGRAMS.extend(["nlp", "nlp"])
        return 0

    from lgpforce import path_worker

    monkeypatch.setattr(cli, "_cmd_solve", solve)
    monkeypatch.setattr(path_worker, "prestart", lambda: None)
    monkeypatch.setattr(jit, "_PENDING_PROGRAMS", [])
    for flags in ([], ["--quiet"], ["--json"]):
        jit._PENDING.clear()
        jit._PENDING_PROGRAMS.clear()
        assert cli.main(["solve", "problems/nut_fingers.yaml", *flags]) == 0
        err = capsys.readouterr().err
        noted = compiling != "nothing" and not flags
        assert ("compiled in the background" in err) == noted
        assert ("2 of this run's programs" in err) == (noted and compiling == "programs")
        assert str(cache) in err or not noted


# -- keyframe programs -----------------------------------------------------------------------

def _toy_program(offset: float = 0.0) -> dict:
    """A small constrained program (a parameter, branches, products of variables; ``offset``
    changes its second row and its Hessian)."""
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 1)
    f = (x[0] - 1) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2 + ca.fmax(x[2], 0) ** 2
    g = ca.vertcat(x[0] ** 2 + x[1] ** 2 + x[2] ** 2 - 2 - p, ca.sin(x[0] * x[2]) * (1 + offset))
    return {"x": x, "p": p, "f": f, "g": g}


def _nlp_function(nlp: dict) -> ca.Function:
    from lgpforce.nlp import program_function

    return program_function(nlp)


def test_a_program_miss_is_requested_and_compiled_once_for_later_processes(cache, monkeypatch):
    """A miss asks the cache's one compiling process for the library and this process keeps
    the VM; once compiled, the library is loaded (every function Ipopt calls compiled), and a
    live compiling process's lock keeps a second one from starting."""
    from lgpforce.nlp import SolveOptions, _ipopt_options

    started = []
    monkeypatch.setattr(jit, "_start_program_compiler", lambda cc, d: started.append(d))
    fn = _nlp_function(_toy_program())
    options = _ipopt_options(SolveOptions())
    assert jit.program(fn, options) is None
    assert started == [cache] and jit.pending_programs() == ["nlp"]
    so = jit.program_path(fn, jit.compiler())
    assert [p.name for p in cache.iterdir()] == [so.with_suffix(".lagrangian.request").name]
    (cache / jit.PROGRAM_LOCK).write_text(str(os.getpid()))  # a live process compiles
    assert jit.compile_program_requests(jit.compiler(), cache) == 0
    import subprocess

    gone = subprocess.Popen(["true"])
    gone.wait()
    (cache / jit.PROGRAM_LOCK).write_text(str(gone.pid))  # one killed midway left these:
    stem = so.stem.replace("-", "_")
    (cache / f"{stem}_{gone.pid}.c").write_text("half a source")
    (cache / f"{so.stem}.{gone.pid}.tmp.so").write_text("half a library")
    (cache / f"{stem}_1.c").write_text("a live compilation's source")  # (process 1 lives)
    assert jit.compile_program_requests(jit.compiler(), cache) == 1
    (cache / f"{stem}_1.c").unlink()  # (kept: its process is alive)
    assert [p.name for p in cache.iterdir()] == [so.name]  # request, leftovers and lock gone
    solver = jit.program(fn, options)
    for name in ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l"):
        assert solver.get_function(name).class_name() == "External"
    sol = solver(x0=[0.5, 0.5, 0.5], p=0.1, lbg=[-np.inf, -0.5], ubg=[0.0, 0.5])
    assert solver.stats()["success"] and float(sol["g"][0]) <= 1e-7


def test_a_changed_program_is_a_miss_and_a_wrong_program_library_is_refused(cache):
    """Another program (one constant changed) has another library; a library in the place
    of the wrong program is refused, marked, and neither loaded nor compiled again."""
    from lgpforce.nlp import SolveOptions, _ipopt_options

    options = _ipopt_options(SolveOptions())
    fn, other = _nlp_function(_toy_program()), _nlp_function(_toy_program(offset=0.25))
    cc = jit.compiler()
    assert jit.program_path(fn, cc) != jit.program_path(other, cc)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LGPFORCE_JIT", "wait")
        assert jit.program(other, options) is not None
    jit.program_path(other, cc).rename(jit.program_path(fn, cc))
    assert jit.program(fn, options) is None
    assert jit.program_path(fn, cc).with_suffix(".failed").exists()
    assert not jit.program_path(fn, cc).with_suffix(".lagrangian.request").exists()


def test_a_program_whose_compiled_functions_differ_is_not_installed(cache, monkeypatch):
    """The compiling process checks every function of a library against the VM before
    installing it: a library whose Hessian differs (here: another program's) is not
    installed but marked, and the request is gone."""
    fn = _nlp_function(_toy_program())
    so = jit.program_path(fn, jit.compiler())
    request = so.with_suffix(".lagrangian.request")
    fn.save(str(request))
    other = _nlp_function(_toy_program(offset=0.25))
    other.save(str(cache / "other.lagrangian.request"))
    assert jit.compile_program_request(jit.compiler(), cache / "other.lagrangian.request") == 0
    real = ca.external

    def swapped(name, path):  # this library, but the other program's Hessian in it
        return real(name, str(cache / "other.so") if name == "nlp_hess_l" else path)

    monkeypatch.setattr(ca, "external", swapped)
    assert jit.compile_program_request(jit.compiler(), request) == 1
    assert not so.exists() and so.with_suffix(".failed").exists() and not request.exists()


def _in_the_vm_then_compiled(monkeypatch, problem_file: str, skeleton: str, margin: float):
    """The skeleton's compiler and program, built afresh with ``LGPFORCE_JIT=off``, then
    again with ``wait`` (every library compiled first, then loaded)."""
    from lgpforce import load_problem
    from lgpforce.bench import _cold
    from lgpforce.nlp import SolveOptions
    from lgpforce.planner import _compiled
    from lgpforce.skeleton import load_skeleton

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    problem = load_problem(os.path.join(root, "problems", problem_file))
    sk = load_skeleton(os.path.join(root, "skeletons", skeleton))
    for setting in ("off", "wait"):
        monkeypatch.setenv("LGPFORCE_JIT", setting)
        _cold()
        yield _compiled(problem, sk, margin, SolveOptions())


@pytest.mark.parametrize(("problem_file", "skeleton", "margin"), [
    ("cutting_knife_top_soft.yaml", "cutting_top.txt", 0.0),
    ("bottle_robust_surfaces.yaml", "bottle_red_mat_palm.txt", 0.3),  # robust: a parameter
])
def test_a_compiled_keyframe_program_solves_as_the_virtual_machine_bit_for_bit(
        cache, monkeypatch, problem_file, skeleton, margin):
    """A skeleton's exact program from its compiled library: every function Ipopt calls
    gives the VM's values at random points, and the solve (warm start, elastic repairs,
    polish) ends at the same point bit for bit."""
    from lgpforce.nlp import solve_compiled

    results, solvers = [], []
    for c, program in _in_the_vm_then_compiled(monkeypatch, problem_file, skeleton, margin):
        solvers.append(program.solver)
        results.append(solve_compiled(c, program=program, margin=margin))
    vm, fast = solvers
    assert fast.get_function("nlp_hess_l").class_name() == "External"
    assert vm.get_function("nlp_hess_l").class_name() != "External"
    rng = np.random.default_rng(3)
    nx, ng, npar = vm.size1_in("x0"), vm.size1_in("lbg"), vm.size1_in("p")
    for _ in range(3):
        x, p = rng.normal(0.0, 0.5, nx), np.full(npar, margin)
        lam = [rng.uniform(0.5, 2.0), rng.normal(0.0, 1.0, ng)]
        for name, args in (("nlp_jac_g", [x, p]), ("nlp_grad_f", [x, p]),
                           ("nlp_hess_l", [x, p, *lam])):
            a, b = (s.get_function(name).call([ca.DM(v) for v in args]) for s in solvers)
            for u, v in zip(a, b, strict=True):
                assert u.sparsity() == v.sparsity()
                assert np.array(u.nonzeros()).tobytes() == np.array(v.nonzeros()).tobytes()
    a, b = results
    assert a.success and b.success
    assert a.x.tobytes() == b.x.tobytes() and a.iterations == b.iterations


@pytest.mark.parametrize(("problem_file", "skeleton"), [
    ("cutting_knife_top_hard.yaml", "cutting_top.txt"),  # rejected by its closures
    ("bottle_fixturing_high_friction_table.yaml", "bottle_table.txt"),  # passed by them
])
def test_compiled_stability_bound_closures_give_the_virtual_machines_verdict(
        cache, monkeypatch, problem_file, skeleton):
    """The stability bound's closures (nlpsol's own Hessian) from their compiled libraries:
    the same verdict, violated values and point bit for bit as in the VM."""
    from lgpforce.relax import bound_verdict

    verdicts, solvers = [], []
    for c, program in _in_the_vm_then_compiled(monkeypatch, problem_file, skeleton, 0.0):
        violations, x, prefix, support, _action = bound_verdict(c, program)
        verdicts.append(([(v.label, v.keyframe, float(v.value).hex(), v.limit) for v in violations],
                         None if x is None else x.tobytes(), prefix, support))
        solvers.append([cl.solver._solver for whole in program.closures
                        for cl in (whole, whole.core) if cl is not None
                        and cl.solver._solver is not None])
    assert verdicts[0] == verdicts[1]
    assert bool(verdicts[0][0]) == ("hard" in problem_file)
    assert solvers[1] and all(s.get_function("nlp_hess_l").class_name() == "External"
                              for s in solvers[1])
    assert all(s.get_function("nlp_hess_l").class_name() != "External" for s in solvers[0])


@pytest.mark.parametrize("margin", [0.0, 0.2], ids=["nominal", "robust"])
def test_what_a_program_adds_to_its_prefix_is_compiled_bit_for_bit(cache, monkeypatch, margin):
    """The one-arm bottle's whole program extends its solved prefix (the pose bound's): the
    Hessian and constraint Jacobian of the rows and objective terms it adds come from their
    compiled library, and the program's Hessian and Jacobian built on them give the VM's
    values bit for bit, as does its solve."""
    from lgpforce import load_problem, planner
    from lgpforce.nlp import SolveOptions, solve_compiled
    from lgpforce.planner import _compiled, check
    from lgpforce.skeleton import load_skeleton

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    problem = load_problem(os.path.join(root, "problems", "bottle_fixturing_one_arm.yaml"))
    whole = check(problem, os.path.join(root, "skeletons", "bottle_red_mat.txt"))
    functions, results = [], []
    for setting in ("off", "wait"):
        monkeypatch.setenv("LGPFORCE_JIT", setting)
        planner.clear_programs()
        _, prefix = _compiled(problem, load_skeleton("; ".join(
            str(a) for a in whole.actions[:3])), margin, SolveOptions())
        _ = prefix.solver  # built, as the pose bound's solve builds it
        c, program = _compiled(problem, whole, margin, SolveOptions())
        hessian = program.lazy.hessian
        assert hessian.base is not None
        functions.append((hessian.exact(), program.solver.get_function("nlp_jac_g")))
        kinds = {f.class_name() for f in hessian._added.values()}
        assert kinds == ({"External"} if setting == "wait" else {"SXFunction"})
        results.append(solve_compiled(c, program=program, margin=margin))
    rng = np.random.default_rng(5)
    nlp = program.nlp
    nx, ng = nlp["x"].shape[0], nlp["g"].shape[0]
    npar = nlp["p"].shape[0] if "p" in nlp else 0
    for _ in range(3):
        x, p = rng.normal(0.0, 0.5, nx), rng.uniform(0.0, 1.0, npar)
        for k, args in enumerate(([x, p, rng.uniform(0.5, 2.0), rng.normal(0.0, 1.0, ng)],
                                  [x, p])):
            a, b = (fns[k].call([ca.DM(v) for v in args]) for fns in functions)
            for u, v in zip(a, b, strict=True):
                assert u.sparsity() == v.sparsity()
                assert np.array(u.nonzeros()).tobytes() == np.array(v.nonzeros()).tobytes()
    a, b = results
    assert a.success and b.success and a.x.tobytes() == b.x.tobytes()


def test_the_program_compiler_waits_for_the_process_that_asked():
    """The compiling process starts once the requesting process has exited or sits idle (so
    that it does not slow the search that asked), or after a delay at most."""
    import subprocess
    import sys

    busy = [sys.executable, "-c", "import time\nend = time.time() + {}\n"
            "while time.time() < end: pass"]
    short = subprocess.Popen([*busy[:2], busy[2].format(0.6)])
    jit.wait_for_exit(short.pid, 60.0)
    assert short.poll() is not None or short.wait(timeout=1) == 0  # it ran to its end
    long = subprocess.Popen([*busy[:2], busy[2].format(30)])
    try:
        jit.wait_for_exit(long.pid, 0.5)
        assert long.poll() is None  # returned on the delay, the process still busy
    finally:
        long.kill()
        long.wait()
    if jit._cpu_ticks(os.getpid()) is not None:  # idle: where /proc tells
        sleeping = subprocess.Popen(["sleep", "30"])
        try:
            jit.wait_for_exit(sleeping.pid, 60.0, idle=0.5)
            assert sleeping.poll() is None  # returned once it sat idle, long before the delay
        finally:
            sleeping.kill()
            sleeping.wait()


def test_a_process_starts_one_program_compiler_per_cache(cache, monkeypatch):
    """Misses in a burst (a candidate's closures) start one compiling process, not one each
    (it takes every request there once this process has exited); none while another lives."""
    started = []
    monkeypatch.setattr(jit.subprocess, "Popen", lambda args, **kw: started.append(args))
    (cache / jit.PROGRAM_LOCK).write_text(str(os.getpid()))  # a live compiler
    jit._start_program_compiler(jit.compiler(), cache)
    assert started == []
    (cache / jit.PROGRAM_LOCK).unlink()
    for _ in range(3):
        jit._start_program_compiler(jit.compiler(), cache)
    assert len(started) == 1 and started[0][-1] == str(os.getpid())
