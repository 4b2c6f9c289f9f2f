"""Compiled skeletons kept on disk between processes (docs/design.md, *Caches*).

A search is deterministic, so a later ``lgpforce solve`` of the same problem file compiles
the same skeletons again. Compiling is building CasADi expressions from Python (30-90 us a
CasADi call), 0.06-0.25 s of a fresh search, so the compiled states
(:class:`lgpforce.nlp.Compiler`) of a problem are stored after a search that compiled
something new, in one entry per problem content (``compiled-*.bin``, named by lgpforce's
source, CasADi's version, the validated problem, its robots' model files and the settings a
compile reads: :func:`_settings`), and a later search of the same problem, in a process that
has compiled nothing of it, reads them instead of compiling. An edited problem file is
another entry, compiled afresh; a skeleton with an operator registered from outside lgpforce
(whose code the source digest does not cover) is never stored. Stored with the compilers are
the prefix states they were compiled from (:class:`lgpforce.nlp.Prefixes`) and the arms'
joint chains per configuration, so that a skeleton the entry does not hold is compiled from
them as it would have been from this process's own. An entry holds what its last search used
(read or compiled), so it does not grow with every search of the problem.

How they are stored: every SX expression reachable from the compilers (variable blocks,
constraint rows, poses, costs; shared between skeletons as their compiles shared them)
becomes an output of one CasADi function of their symbols, serialised; everything else is
pickled, an expression by the index of its output, the scene and the problem by reference
to the reading process's own. Reading calls the function once on new symbols of the same
names, which builds the same operations, shared where they were, so a read compiler
transcribes to the compiled program operation for operation (the same serialisation:
``tests/test_compile_cache.py``), with the same JIT libraries, iterates and plans. A
compiler's memo tables keyed by ``id()`` of a configuration (forward kinematics, sphere
centres, lifted centres) are stored by the configuration itself and keyed anew on reading.

Each compiler is stored with the initial guess its program was built with: a configuration
guess a lean compile leaves deferred (:class:`lgpforce.nlp.DeferredGuess`) may be solved
later through a prefix state sharing it, and a read program must start where the compiled
one did.

The cache is used inside :func:`session` (the search opens one per problem, where the process
has compiled nothing of it yet, and reads the entry then): outside it nothing is read or
kept. A file that does not read back (another format, truncated) is a
miss; compilers that do not pickle (an operator keeping an unpicklable object) are not
stored. ``LGPFORCE_COMPILE_CACHE=0`` (or the whole cache off, ``LGPFORCE_CACHE=off``)
switches it off.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import pickle
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from lgpforce.cache import cache_file, source_unchanged, write_atomically
from lgpforce.nlp import Compiler, Prefixes, prefix_keys
from lgpforce.scene import Scene

#: Environment variable that switches the stored compiles off (``0``).
ENV = "LGPFORCE_COMPILE_CACHE"
#: The entry's layout; a file of another is a miss.
FORMAT = 1
#: Entries kept per problem (other sources or settings; the oldest written are removed).
KEEP = 4
#: A compile's key: (skeleton text, robust, lean, each action's builder by qualified name).
Key = tuple[str, bool, bool, tuple[str, ...]]
#: A compiler's memo tables keyed by (robot, id(configuration), ...).
_ID_KEYED = ("_fk_cache", "_sphere_cache", "lifted")


@dataclass
class Stored:
    """What a problem's entry holds: the compilers per key with the initial guess of their
    programs, the prefix states (:class:`lgpforce.nlp.Prefixes`: mode, keys, state) and each
    robot's joint chains per symbolic configuration (``ArmKinematics``: (q, chain))."""

    compilers: dict[Key, tuple[Compiler, np.ndarray]] = field(default_factory=dict)
    prefixes: list[tuple[tuple, tuple, Compiler]] = field(default_factory=list)
    chains: dict[str, list[tuple[Any, Any]]] = field(default_factory=dict)


class _Session:
    """One problem's stored compiles while its search runs: those read from the entry when
    it opened (in a process that had compiled nothing of the problem) and those compiled
    here."""

    def __init__(self, scene: Scene, prefixes: Prefixes):
        self.scene, self.prefixes = scene, prefixes
        self.compiled: dict[Key, tuple[Compiler, np.ndarray]] = {}
        #: each compile's prefix-state keys (:func:`lgpforce.nlp.prefix_keys`)
        self.keys: dict[Key, list[tuple]] = {}
        try:
            self.path = _path(scene)
        except Exception:  # noqa: BLE001 - e.g. a model file gone: nothing stored or read
            self.path = None
        self.read = _read(self.path, scene) or Stored()
        # what it holds becomes this process's state: its prefix states kept, its
        # configurations' joint chains known to the robots
        for mode, keys, state in self.read.prefixes:
            self.prefixes.keep(scene, mode, keys, state)
        for robot, chains in self.read.chains.items():
            kin = scene.robots[robot].kin
            for q, chain in chains:
                kin._chains.setdefault(id(q), (q, chain))

    def write(self) -> None:
        """Store the entry as this session used it: its compiles (read or made here), the
        prefix states they extend and their configurations' joint chains, unless the entry
        held exactly those compiles already (nothing if it fails: they are compiled again
        next time). A search stores what it needed, so an entry does not grow with every
        other search of the problem, whose next run reads what it needs again."""
        if self.path is None or set(self.read.compilers) == set(self.compiled):
            return
        try:
            _write(self.path, self.scene, self._used())
        except Exception:  # noqa: BLE001 - a cache must not fail the search it served
            return

    def _used(self) -> Stored:
        wanted: set[tuple[tuple, tuple]] = set()  # (mode, keys) of the compiles and prefixes
        for key, (c, _x0) in self.compiled.items():
            keys = tuple(self.keys[key])
            wanted.update(((c.robust, c.lean), keys[:n]) for n in range(1, len(keys) + 1))
        prefixes = [(mode, keys, c) for mode, keys, c in self.prefixes.of(self.scene)
                    if (mode, keys) in wanted]
        blocks = {id(b) for c in [*(c for c, _ in self.compiled.values()),
                                  *(c for _m, _k, c in prefixes)] for b in c._x}
        chains = {name: [(q, chain) for q, chain in info.kin._chains.values()
                         if id(q) in blocks]
                  for name, info in self.scene.robots.items()}
        return Stored(dict(self.compiled), prefixes, chains)


_SESSIONS: dict[str, _Session] = {}


def enabled() -> bool:
    """Whether compiles are stored (the environment does not switch them off)."""
    return os.environ.get(ENV, "1") != "0"


@contextmanager
def session(problem_key: str, scene: Scene, prefixes: Prefixes) -> Iterator[None]:
    """Read and store ``scene``'s compiles while the block runs (``problem_key``: the
    problem's JSON, as :func:`lgpforce.planner._compiled` keys it; ``prefixes``: where the
    planner keeps its prefix states); on leaving, the entry is written if the compiles used
    were not those it held. (A search's profile counts reading and writing in its *search*
    phase: the caches.)"""
    if not enabled() or problem_key in _SESSIONS:
        yield
        return
    state = _SESSIONS[problem_key] = _Session(scene, prefixes)
    try:
        yield
    finally:
        del _SESSIONS[problem_key]
    state.write()  # (a search that raised stores nothing)


def take(problem_key: str, key: Key) -> tuple[Compiler, np.ndarray] | None:
    """The stored compiler of ``key`` and the initial guess of its program, if this
    problem's session has it."""
    state = _SESSIONS.get(problem_key)
    return None if state is None else state.read.compilers.get(key)


def record(problem_key: str, key: Key, c: Compiler, x0: np.ndarray, builders: list[Any]
           ) -> None:
    """Keep a compile of this problem's session (with its program's initial guess and the
    builders of its actions) for the entry written when the session ends."""
    state = _SESSIONS.get(problem_key)
    if state is not None and key not in state.compiled:
        state.compiled[key] = (c, np.array(x0, float))
        state.keys[key] = prefix_keys(c.skeleton, builders)


def own_builders(builders: Iterable[Any]) -> bool:
    """Whether every builder is one of lgpforce's own operators, a function of an lgpforce
    module under its own name (code the source digest covers): a compile with an operator
    registered from elsewhere, or wrapped, is not stored."""
    for b in builders:
        module = getattr(b, "__module__", None) or ""
        if module.split(".")[0] != "lgpforce" or \
                getattr(sys.modules.get(module), getattr(b, "__qualname__", ""), None) is not b:
            return False
    return True


def builder_names(builders: Iterable[Any]) -> tuple[str, ...]:
    """The builders' qualified names (part of a stored compile's key)."""
    return tuple(f"{b.__module__}.{b.__qualname__}" for b in builders)


#: The modules whose settings a compile reads (module-level constants such as
#: ``nlp.PAIR_CUTOFF``): their values name the entry too, so a constant changed at run time
#: is a miss.
SETTINGS_MODULES = ("collision", "grasps", "ik", "kinematics", "mechanics", "nlp", "operators",
                    "robust", "scene", "spatial", "spheres", "tracing")


#: The environment variables a compile reads (the IK loop of the initial guesses: the
#: compiled or the Pinocchio one, whose answers differ in the last digits).
COMPILE_ENVIRONMENT = ("LGPFORCE_IK",)


def _settings() -> list[tuple[str, str, str]]:
    """The simple-valued upper-case constants of :data:`SETTINGS_MODULES`, and the
    environment of :data:`COMPILE_ENVIRONMENT`."""
    import importlib

    import pinocchio

    from lgpforce import ik

    out = []
    for name in SETTINGS_MODULES:
        module = importlib.import_module(f"lgpforce.{name}")
        for attr, value in sorted(vars(module).items()):
            if attr.startswith("_") or not attr.isupper():
                continue
            if isinstance(value, frozenset | set):  # in an order of their own
                out.append((name, attr, repr(sorted(map(repr, value)))))
            elif isinstance(value, np.ndarray):
                out.append((name, attr, repr((value.dtype.str, value.shape,
                                              hashlib.sha256(value.tobytes()).hexdigest()))))
            elif isinstance(value, int | float | str | bool | tuple | dict | type(None)):
                out.append((name, attr, repr(value)))
    out.extend(("env", k, os.environ.get(k, "")) for k in COMPILE_ENVIRONMENT)
    # the IK loop that answers the initial guesses: its C source, and whether it runs
    loop = "native" if ik.library() is not None else "python"
    out.append(("ik", "loop", f"{loop} {hashlib.sha256(ik.SOURCE.read_bytes()).hexdigest()}"))
    out.append(("versions", "numpy pinocchio", f"{np.__version__} {pinocchio.__version__}"))
    return out


def _path(scene: Scene) -> Any:
    """The entry of this problem (``compiled-<problem>-<the rest>.bin``): named by the
    problem and its robots' model files (path, size, modification time), then by lgpforce's
    source, CasADi's version and the settings a compile reads (:func:`_settings`)."""
    import lgpforce
    from lgpforce.robots import robot_urdf

    models = []
    for robot in scene.problem.robots:
        urdf = robot_urdf(robot.model).resolve()
        st = urdf.stat()
        models.append((str(urdf), st.st_size, st.st_mtime_ns))
    problem = repr((scene.problem.model_dump_json(), models))
    kind = f"compiled-{hashlib.sha256(problem.encode()).hexdigest()[:16]}"
    return cache_file(kind, repr((lgpforce.SOURCE_DIGEST, ca.__version__, FORMAT, problem,
                                  _settings())), ".bin")


def _drop_others(path: Path) -> None:
    """Remove the problem's entries beyond the :data:`KEEP` most recently written (those
    of other sources or settings: two checkouts benchmarked side by side keep theirs)."""
    family = path.name.rsplit("-", 1)[0]
    entries = []
    for other in path.parent.glob(f"{family}-*.bin"):
        with contextlib.suppress(OSError):
            entries.append((other.stat().st_mtime_ns, other))
    for _mtime, other in sorted(entries, reverse=True)[KEEP:]:
        if other != path:
            with contextlib.suppress(OSError):
                other.unlink()


class _Pickler(pickle.Pickler):
    """Pickles compilers with their expressions set aside (:attr:`expressions`) and the
    scene and problem by reference."""

    def __init__(self, file: io.BytesIO, scene: Scene):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.shared = {id(scene): "scene", id(scene.problem): "problem"}
        self.expressions: list[ca.SX] = []
        self._index: dict[int, int] = {}
        self._keep: list[Any] = []  # the objects indexed, alive while their ids are keys

    def persistent_id(self, obj: Any) -> Any:
        name = self.shared.get(id(obj))
        if name is not None:
            return name
        if isinstance(obj, ca.SX):
            i = self._index.get(id(obj))
            if i is None:
                i = self._index[id(obj)] = len(self.expressions)
                self.expressions.append(obj)
                self._keep.append(obj)
            return i
        if isinstance(obj, ca.MX | ca.Function):
            raise pickle.PicklingError(f"a compiler holds a {type(obj).__name__}")
        return None

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, Compiler):
            return _rebuild, (type(obj), _state_of(obj))
        if isinstance(obj, ca.DM):  # a constant: its sparsity and nonzeros
            return _rebuild_dm, (obj.sparsity().serialize(), obj.nonzeros())
        return NotImplemented


class _Unpickler(pickle.Unpickler):
    def __init__(self, file: io.BytesIO, scene: Scene, expressions: list[ca.SX]):
        super().__init__(file)
        self.shared = {"scene": scene, "problem": scene.problem}
        self.expressions = expressions

    def persistent_load(self, pid: Any) -> Any:
        return self.shared[pid] if isinstance(pid, str) else self.expressions[pid]


def _state_of(c: Compiler) -> dict[str, Any]:
    """``c``'s attributes, its id-keyed memo tables as (key with the object, value) pairs
    (an entry whose configuration is no longer among its blocks or robots is left out)."""
    state = dict(vars(c))
    objects = {id(b): b for b in c._x}
    objects.update({id(rs.q): rs.q for rs in c.robots.values()})
    objects.update({id(lc.q): lc.q for lc in c.lifted.values()})
    for name in _ID_KEYED:
        state[name] = [((key[0], objects[key[1]], *key[2:]), value)
                       for key, value in state[name].items() if key[1] in objects]
    return state


def _rebuild(cls: type[Compiler], state: dict[str, Any]) -> Compiler:
    c = cls.__new__(cls)
    for name in _ID_KEYED:
        state[name] = {(key[0], id(key[1]), *key[2:]): value for key, value in state[name]}
    vars(c).update(state)
    return c


def _rebuild_dm(sparsity: str, nonzeros: list[float]) -> ca.DM:
    return ca.DM(ca.Sparsity.deserialize(sparsity), nonzeros)


def _write(path: Path, scene: Scene, entries: Stored) -> None:
    """Store ``entries`` at ``path`` (nothing if lgpforce's source changed since it was
    imported, or a compiler does not pickle)."""
    if not source_unchanged():
        return
    buffer = io.BytesIO()
    pickler = _Pickler(buffer, scene)
    try:
        pickler.dump(entries)
        symbols = ca.symvar(ca.veccat(*[ca.vec(e) for e in pickler.expressions]))
        world = ca.Function("stored_compiles", symbols, pickler.expressions)
        data = pickle.dumps((FORMAT, [s.name() for s in symbols], world.serialize(),
                             buffer.getvalue()), protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:  # noqa: BLE001 - whatever does not store is compiled next time
        return
    write_atomically(path, data)
    if path.exists():
        _drop_others(path)


def _read(path: Path | None, scene: Scene) -> Stored | None:
    """The stored compiles at ``path``, or None (no entry, or one that does not read
    back)."""
    if path is None:
        return None
    try:
        data = path.read_bytes()
    except OSError:
        return None
    try:
        version, names, text, payload = pickle.loads(data)
        if version != FORMAT:
            return None
        world = ca.Function.deserialize(text)
        expressions = world.call([ca.SX.sym(name) for name in names])
        entries = _Unpickler(io.BytesIO(payload), scene, expressions).load()
    except Exception:  # noqa: BLE001 - a damaged or foreign entry is a miss
        return None
    return entries if isinstance(entries, Stored) else None
