"""Compiled skeletons stored on disk (``lgpforce.compile_cache``): read back, they transcribe
to the compiled programs operation for operation; a search that reads them compiles nothing
and finds the same candidates, verdicts and plan; a damaged entry is a miss; the entry is
named by everything a compile reads (the problem, lgpforce's settings, the environment), and
compiles with an operator from outside lgpforce are not stored."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from lgpforce import bench, compile_cache, load_problem, planner
from lgpforce.cache import entry_name
from lgpforce.search import search

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def store(tmp_path, monkeypatch):
    """The stored compiles in a directory of their own (the other caches as they are);
    every compile and every write counted."""
    monkeypatch.setattr(compile_cache, "cache_file",
                        lambda kind, key, suffix: tmp_path / entry_name(kind, key, suffix))
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    counts = {"compiles": 0, "writes": []}
    compile_ = planner._compile

    def counted_compile(*args, **kw):
        counts["compiles"] += 1
        return compile_(*args, **kw)

    write = compile_cache._write

    def counted_write(path, scene, entries):
        counts["writes"].append(entries)
        write(path, scene, entries)

    monkeypatch.setattr(planner, "_compile", counted_compile)
    monkeypatch.setattr(compile_cache, "_write", counted_write)
    bench._cold()
    yield tmp_path, counts
    bench._cold()


def _program(c) -> tuple[str, dict]:
    """The serialised program of a compiler (cost and rows) and its bounds."""
    nlp, bounds = c.transcribe(1e-2)
    inputs = [nlp["x"]] + ([nlp["p"]] if "p" in nlp else [])
    return ca.Function("program", inputs, [nlp["f"], nlp["g"]]).serialize(), bounds


def _attempts(result) -> list[tuple]:
    return [(a.skeleton, a.bound, a.solved, a.reason, a.cost, a.margin)
            for a in result.attempts]


def test_stored_compiles_read_back_as_the_same_programs(store) -> None:
    """The pusher's two compiles and four prefix states, written after its search and read
    into another session: each transcribes to the same serialised program, bounds and
    initial guess; the prefix states keep their keys; the compilers' id-keyed memo tables
    name objects of the read compiler; the read configurations' joint chains are known to
    the robot's kinematics."""
    _dir, counts = store
    problem = load_problem(ROOT / "problems" / "bottle_pushtwist_mat_tool.yaml")
    search(problem, 7)
    assert len(counts["writes"]) == 1
    written = counts["writes"][0]
    assert len(written.compilers) >= 2 and len(written.prefixes) >= 2
    scene = planner.scene_of(problem)
    read = compile_cache._read(compile_cache._path(scene), scene)
    assert read is not None and set(read.compilers) == set(written.compilers)
    for key, (c, x0) in written.compilers.items():
        c2, x02 = read.compilers[key]
        assert c2 is not c and c2.scene is scene
        (text, bounds), (text2, bounds2) = _program(c), _program(c2)
        assert text2 == text
        for name in bounds:
            np.testing.assert_array_equal(bounds2[name], bounds[name])
        np.testing.assert_array_equal(x02, x0)
        objects = {id(b) for b in c2._x} | {id(rs.q) for rs in c2.robots.values()}
        for table in compile_cache._ID_KEYED:
            assert all(k[1] in objects for k in getattr(c2, table)), table
        assert c2.extends(c2) and not c2.extends(c)
    assert [(m, k) for m, k, _c in read.prefixes] == [(m, k) for m, k, _c in written.prefixes]
    for (_m, _k, state), (_m2, _k2, state2) in zip(written.prefixes, read.prefixes, strict=True):
        assert _program(state2)[0] == _program(state)[0]
    # a prefix state and the skeleton compiled from it share their blocks, read as written
    whole = max(read.compilers.values(), key=lambda e: len(e[0].skeleton))[0]
    assert any(whole.extends(state) for _m, _k, state in read.prefixes
               if len(state.skeleton) < len(whole.skeleton))
    bench._cold()
    session = compile_cache._Session(planner.scene_of(problem), planner._PREFIXES)
    kin = scene.robots["left"].kin
    assert any(q is kin._chains[id(q)][0] for _key, (c2, _x0) in session.read.compilers.items()
               for q in c2._x if id(q) in kin._chains)


@pytest.mark.parametrize("name", ["bottle_pushtwist_mat", "nut_fingers"])
def test_a_search_reading_its_stored_compiles_compiles_nothing_and_finds_the_same(store,
                                                                                  name) -> None:
    """Searched again in a process that has compiled nothing of the problem, the stored
    compiles are read: no skeleton is compiled, nothing is written again, and the
    candidates, their verdicts and reasons, and the plan (keyframes, forces, trajectory)
    are those of the search that compiled them."""
    _dir, counts = store
    problem = load_problem(ROOT / "problems" / f"{name}.yaml")
    first = search(problem, 7)
    compiled = counts["compiles"]
    assert compiled > 0 and len(counts["writes"]) == 1
    bench._cold()
    second = search(problem, 7)
    assert counts["compiles"] == compiled  # none more
    assert len(counts["writes"]) == 1
    assert first.solved and second.solved
    assert _attempts(second) == _attempts(first)
    for field in ("keyframes", "forceful_operations", "cost"):
        assert second.plan[field] == first.plan[field], field
    assert ({k: v for k, v in second.plan["trajectory"].items() if k != "seconds"}
            == {k: v for k, v in first.plan["trajectory"].items() if k != "seconds"})


def test_a_damaged_entry_is_a_miss_and_is_written_again(store) -> None:
    """A truncated entry does not read back: the search compiles as without it, finds the
    same plan, and writes the entry again, which then reads back."""
    directory, counts = store
    problem = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    first = search(problem, 7)
    (entry,) = directory.glob("compiled-*.bin")
    entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])
    scene = planner.scene_of(problem)
    assert compile_cache._read(compile_cache._path(scene), scene) is None
    compiled = counts["compiles"]
    bench._cold()
    second = search(problem, 7)
    assert counts["compiles"] > compiled and len(counts["writes"]) == 2
    assert _attempts(second) == _attempts(first)
    assert second.plan["keyframes"] == first.plan["keyframes"]
    assert compile_cache._read(compile_cache._path(scene), scene) is not None


def test_the_entry_is_named_by_what_a_compile_reads(store, monkeypatch) -> None:
    """Another number in the problem, another value of a module constant a compile reads
    (``nlp.PAIR_CUTOFF``) or another ``LGPFORCE_IK`` each name another entry; the cache
    switched off stores nothing."""
    _dir, counts = store
    problem = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    scene = planner.scene_of(problem)
    base = compile_cache._path(scene)
    data = problem.model_dump()
    data["objects"][0]["mass"] = data["objects"][0]["mass"] * 1.5
    other = type(problem).model_validate(data)
    assert compile_cache._path(planner.scene_of(other)) != base
    from lgpforce import nlp

    monkeypatch.setattr(nlp, "PAIR_CUTOFF", nlp.PAIR_CUTOFF + 0.01)
    assert compile_cache._path(scene) != base
    monkeypatch.undo()
    monkeypatch.setattr(compile_cache, "cache_file",
                        lambda kind, key, suffix: _dir / entry_name(kind, key, suffix))
    assert compile_cache._path(scene) == base
    monkeypatch.setenv("LGPFORCE_IK", "python")
    assert compile_cache._path(scene) != base
    monkeypatch.delenv("LGPFORCE_IK")
    monkeypatch.setenv(compile_cache.ENV, "0")
    monkeypatch.setattr(compile_cache, "_write", lambda *a: counts["writes"].append(a))
    search(problem, 7)
    assert counts["writes"] == []


def test_a_failing_write_does_not_fail_the_search(store, monkeypatch) -> None:
    """The cache serves the search: an error while storing its compiles is dropped (the next
    search compiles again), and the search's result is whole."""
    def broken(*_args):
        raise OSError("disk full")

    monkeypatch.setattr(compile_cache, "_write", broken)
    result = search(load_problem(ROOT / "problems" / "nut_fingers.yaml"), 7)
    assert result.solved and result.plan["skeleton_text"] == "hand_twist left nut bolt top"


def test_compiles_with_an_operator_from_elsewhere_and_warm_processes_are_not_stored(
        store) -> None:
    """A builder from outside lgpforce (whose code the source digest does not cover) is not
    lgpforce's own, and a search of a problem this process has compiled already neither
    reads nor records."""
    import functools

    from lgpforce import operators

    assert compile_cache.own_builders([operators.pick, operators.place])
    assert not compile_cache.own_builders([operators.pick, lambda c, a: None])

    @functools.wraps(operators.pick)
    def wrapped(c, a):  # lgpforce's module and name, but not lgpforce's function
        return operators.pick(c, a)

    assert not compile_cache.own_builders([wrapped])
    assert compile_cache.builder_names([operators.pick]) == ("lgpforce.operators.pick",)
    _dir, counts = store
    problem = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    search(problem, 7)
    assert len(counts["writes"]) == 1
    taken = []
    original = compile_cache.take

    def take(*args):
        taken.append(args)
        return original(*args)

    compile_cache.take = take
    try:
        search(problem, 7)  # warm: its programs are in memory
    finally:
        compile_cache.take = original
    assert taken == [] and len(counts["writes"]) == 1


def test_stored_entries_hold_the_initial_guess_the_program_was_built_with(store) -> None:
    """A compiler's program starts from the guess stored with it, not from what its deferred
    configuration guesses hold now; one of another length is refused."""
    from lgpforce.nlp import SolveOptions, build_program

    problem = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    c = planner.compile_skeleton(problem, "hand_twist left nut bolt top")
    x0 = c.transcribe(1e-2)[1]["x0"]
    shifted = x0 + 0.25
    program = build_program(c, SolveOptions(), x0=shifted)
    np.testing.assert_array_equal(program.bounds["x0"], shifted)
    with pytest.raises(ValueError, match="initial guess"):
        build_program(c, SolveOptions(), x0=x0[:-1])
    assert dataclasses.is_dataclass(compile_cache.Stored)


def test_a_problem_keeps_its_most_recent_entries_only(store, monkeypatch) -> None:
    """Entries of the same problem under other settings are removed beyond the most
    recently written :data:`~lgpforce.compile_cache.KEEP`; another problem's stay."""
    from lgpforce import nlp

    directory, _counts = store
    monkeypatch.setattr(compile_cache, "KEEP", 2)
    problem = load_problem(ROOT / "problems" / "nut_fingers.yaml")
    search(problem, 7)
    other = load_problem(ROOT / "problems" / "bottle_robust_surfaces.yaml")
    bench._cold()
    search(other, 7)
    kept_other = compile_cache._path(planner.scene_of(other))
    paths = []
    for step in range(3):
        monkeypatch.setattr(nlp, "PAIR_CUTOFF", 0.15 + 0.01 * (step + 1))
        bench._cold()
        search(problem, 7)
        paths.append(compile_cache._path(planner.scene_of(problem)))
    assert len(set(paths)) == 3
    family = paths[0].name.rsplit("-", 1)[0]
    assert sorted(directory.glob(f"{family}-*.bin")) == sorted(paths[1:])
    assert kept_other.exists()


def test_an_entry_holds_what_its_last_search_used(store) -> None:
    """A search with a cost threshold also compiles robust programs; a search without one
    reads the entry, uses only the nominal compiles and stores just those (with their prefix
    states), so that the next such search reads no more than it needs and compiles
    nothing."""
    _dir, counts = store
    problem = load_problem(ROOT / "problems" / "bottle_robust_surfaces.yaml")
    search(problem, 5, cost_threshold=0.3)
    robust = counts["writes"][-1]
    assert any(key[1] for key in robust.compilers)  # robust programs among them
    bench._cold()
    compiled = counts["compiles"]
    search(problem, 5)
    lean = counts["writes"][-1]
    assert lean is not robust and not any(key[1] for key in lean.compilers)
    # what it read of the entry, and what it compiled beyond it
    assert len(set(lean.compilers) & set(robust.compilers)) > 0
    assert len(set(lean.compilers) - set(robust.compilers)) == counts["compiles"] - compiled
    assert all(not mode[0] for mode, _keys, _c in lean.prefixes)
    compiled, writes = counts["compiles"], len(counts["writes"])
    bench._cold()
    search(problem, 5)
    assert counts["compiles"] == compiled and len(counts["writes"]) == writes
