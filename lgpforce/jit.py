"""CasADi functions compiled to machine code, once per machine, through the on-disk cache.

The path program (``lgpforce.path``) evaluates the same few SX functions, the sphere centres
and one waypoint's constraint rows with their Jacobians, in every iteration of every segment
it plans. CasADi's virtual machine runs them about 7x slower than the same expressions
compiled by a C compiler, so :func:`compiled` swaps in a compiled copy where the cache holds
one:

- **Hit**: the library ``$LGPFORCE_CACHE/jit-<digest>.so`` is loaded with ``casadi.external``
  and used only if it reproduces the function's own outputs bit for bit at fixed probe inputs
  and its Jacobian sparsity. The library declares that sparsity itself
  (``jac_<name>_sparsity_out``, which ``casadi.external`` reads): CasADi propagates sparsity
  through it as through the SX function, so a program built on it has the same Jacobian
  pattern (without the declaration every block would be dense).
- **Miss**: the function itself is returned (this process runs it in CasADi's virtual
  machine), and its C source is written and compiled in a detached background process
  (``python -m lgpforce.jit``, niced), so later processes find the library. With
  ``wait=True`` (or ``LGPFORCE_JIT=wait``) the compilation runs to its end first.

The digest names the library layout, the CasADi version, the compiler and its flags, the
function's name, its sparsity (Jacobian included) and instruction count, and its outputs at
the probe inputs: a changed function is a miss. ``LGPFORCE_JIT=off`` (or
``LGPFORCE_CACHE=off``, or no compiler on the ``PATH``) keeps every function in the virtual
machine. The compiled code performs the same IEEE operations in the same order (no
fast-math), so results are identical either way (``tests/test_jit.py``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lgpforce.cache import cache_file, write_atomically

#: Compiler flags of every library (``-O1``: 30% less compile time than ``-O2``, as fast here;
#: ``-ffp-contract=off``: no fused multiply-adds, which C compilers form by default where the
#: machine has them, e.g. on aarch64, and which round differently from CasADi's VM).
FLAGS = ("-O1", "-ffp-contract=off", "-fPIC", "-shared")
#: A compilation lock older than this is taken to be left by a process that died, whatever
#: process it names [s].
STALE_LOCK = 900.0
#: The layout of a library (part of its digest): the function and its Jacobian sparsity.
FORMAT = "lgpforce.jit 3: function + jac sparsity, canonical NaN"
#: Probe inputs per function (their outputs are part of the digest and checked on load).
PROBES = 2


#: Names of the functions this process runs in the VM because their compilation was started
#: (by it or another process) and had not finished: :func:`pending`.
_PENDING: list[str] = []


def pending() -> list[str]:
    """The functions this process runs in CasADi's VM while their compilation runs in the
    background (empty once the cache holds them all: a later process loads them)."""
    return list(_PENDING)


def mode() -> str:
    """``"off"``, ``"wait"`` or ``"background"`` (the default), from ``LGPFORCE_JIT``."""
    value = os.environ.get("LGPFORCE_JIT", "").strip().lower()
    if value in ("0", "off", "no", "false"):
        return "off"
    return "wait" if value == "wait" else "background"


def compiler() -> str | None:
    """The C compiler (``$CC``, else ``cc`` / ``gcc``) found on the ``PATH``, or None."""
    for name in ([os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc"]):
        found = shutil.which(name)
        if found:
            return found
    return None


@dataclass
class _Fingerprint:
    """What a library of ``fn`` must reproduce: its outputs at fixed pseudo-random inputs
    (normal, spread 2, so branches of ``fmax`` and ``fabs`` go both ways) and its Jacobian
    sparsity (every output by every input, output-major: CasADi finds it by propagating
    through an SX function but cannot see into a compiled one)."""

    probes: list[list[Any]]
    outputs: bytes
    jacobian: list[Any]  # empty: not declared

    @classmethod
    def of(cls, fn: Any, sparsity: bool = True) -> _Fingerprint:
        import casadi as ca
        import numpy as np

        rng = np.random.default_rng(20261214)
        probes = [[ca.DM(fn.sparsity_in(i), rng.normal(0.0, 2.0, fn.nnz_in(i)))
                   for i in range(fn.n_in())] for _ in range(PROBES)]
        return cls(probes, _outputs(fn, probes), _jacobian_sparsity(fn) if sparsity else [])

    def matches(self, fn: Any) -> bool:
        return (_outputs(fn, self.probes) == self.outputs
                and all(a == b for a, b in zip(_jacobian_sparsity(fn) if self.jacobian else [],
                                               self.jacobian, strict=True)))


def _outputs(fn: Any, probes: list[list[Any]]) -> bytes:
    """The outputs at the probes as bytes, every NaN the same NaN (its sign and payload
    depend on the operation that made it, not on the value)."""
    import numpy as np

    values = [np.asarray(out.nonzeros(), dtype=float) for args in probes
              for out in fn.call(args)]
    return b"".join(np.where(np.isnan(v), np.nan, v).tobytes() for v in values)


def _jacobian_sparsity(fn: Any) -> list[Any]:
    return [fn.jac_sparsity(o, i) for o in range(fn.n_out()) for i in range(fn.n_in())]


def library_path(fn: Any, cc: str, print_: _Fingerprint | None = None) -> Path | None:
    """The cache entry of ``fn``'s compiled library (None with the cache off)."""
    import casadi as ca

    print_ = print_ or _Fingerprint.of(fn)
    sparsity = "|".join(s.serialize() for s in
                        [fn.sparsity_in(i) for i in range(fn.n_in())]
                        + [fn.sparsity_out(i) for i in range(fn.n_out())] + print_.jacobian)
    key = "\n".join([FORMAT, str(bool(print_.jacobian)), ca.__version__, cc, " ".join(FLAGS),
                     fn.name(), fn.class_name(), str(fn.n_instructions()),
                     hashlib.sha256(sparsity.encode()).hexdigest(),
                     hashlib.sha256(print_.outputs).hexdigest()])
    return cache_file("jit", key, ".so")


def _jacobian_sparsity_source(fn: Any, jacobian: list[Any]) -> str:
    """C declaring ``fn``'s Jacobian sparsity the way ``casadi.external`` reads it (the
    function ``jac_<name>_sparsity_out``, block ``o * n_in + i``), so that CasADi propagates
    sparsity through the library as through the function itself."""
    blocks = [sp.compress() for sp in jacobian]
    lines = [f"static const casadi_int jit_jac_sp{k}[{len(c)}] = {{{', '.join(map(str, c))}}};"
             for k, c in enumerate(blocks)]
    lines.append(f"CASADI_SYMBOL_EXPORT const casadi_int* jac_{fn.name()}_sparsity_out"
                 "(casadi_int i) {\n  switch (i) {")
    lines += [f"    case {k}: return jit_jac_sp{k};" for k in range(len(blocks))]
    lines.append("    default: return 0;\n  }\n}\n")
    return "\n".join(lines)


def compiled(fn: Any, wait: bool = False, sparsity: bool = True) -> Any:
    """``fn`` (an SX function) as compiled code where the cache holds it, else ``fn`` itself
    (its compilation started in the background, or run first with ``wait``). ``sparsity``:
    declare its Jacobian sparsity (without, CasADi takes every block of the library as dense:
    enough for a function nothing differentiates, and 10 ms less per process for a large
    one)."""
    how = mode()
    cc = compiler()
    if how == "off" or cc is None or fn.class_name() != "SXFunction":
        return fn
    print_ = _Fingerprint.of(fn, sparsity)
    so = library_path(fn, cc, print_)
    if so is None or so.with_suffix(".failed").exists():
        return fn
    if not so.exists():
        started = _start(fn, so, cc, print_)
        if not (wait or how == "wait"):
            if started is not None or so.with_suffix(".lock").exists():
                _PENDING.append(fn.name())
            return fn
        lock = so.with_suffix(".lock")
        while started is None and lock.exists() and not so.exists():  # another process's
            if _stale(lock):  # it died compiling: compile it here (one attempt)
                started = _start(fn, so, cc, print_)
                break
            time.sleep(0.1)
        if started is not None:
            started.wait()
    return _load(fn, so, print_) if so.exists() else fn


#: The libraries this process loaded and verified: id of the function -> (function, library,
#: its size and modification time when loaded).
_LOADED: dict[int, tuple[Any, Path, int, int]] = {}


def loaded_from(fn: Any) -> tuple[Path, int, int] | None:
    """The library ``fn`` was loaded from by :func:`compiled` (verified against its SX
    function), with its size and modification time [ns] then; None if ``fn`` runs in the
    VM."""
    entry = _LOADED.get(id(fn))
    return entry[1:] if entry is not None and entry[0] is fn else None


def _load(fn: Any, so: Path, print_: _Fingerprint) -> Any:
    """The library's function, if it reproduces ``fn``'s fingerprint; else ``fn``, and the
    library is marked ``.failed`` so that later processes do not load it again."""
    import casadi as ca

    try:
        info = so.stat()
        ext = ca.external(fn.name(), str(so))
        if print_.matches(ext):
            _LOADED[id(ext)] = (ext, so, info.st_size, info.st_mtime_ns)
            return ext
    except OSError:  # gone since it was found (the cache cleared): nothing to mark
        return fn
    except RuntimeError:
        pass
    write_atomically(so.with_suffix(".failed"), b"the library does not reproduce the function "
                     b"at the probe inputs (values or Jacobian sparsity)\n")
    return fn


def _start(fn: Any, so: Path, cc: str, print_: _Fingerprint) -> subprocess.Popen | None:
    """Write ``fn``'s C source beside ``so`` and start compiling it in a detached process;
    None when another process holds the lock (or the cache is not writable)."""
    import casadi as ca

    lock = so.with_suffix(".lock")
    stem = so.stem.replace("-", "_")  # of the sources (the generator's name: a C identifier)
    try:
        so.parent.mkdir(parents=True, exist_ok=True)
        if lock.exists() and _stale(lock):
            lock.unlink(missing_ok=True)
            for left in so.parent.glob(f"{stem}_*.c"):
                left.unlink(missing_ok=True)  # the source a dead compilation left
        if not _create_lock(lock):
            return None
    except OSError:
        return None
    source = so.with_name(f"{stem}_{os.getpid()}.c")
    try:
        generator = ca.CodeGenerator(source.name, {})
        generator.add(fn)
        generator.generate(str(source.parent) + os.sep)
        text = source.read_text()
        end = text.rfind("#ifdef __cplusplus")  # the end of the generated extern "C" block
        end = len(text) if end < 0 else end
        if print_.jacobian:
            source.write_text(text[:end] + _jacobian_sparsity_source(fn, print_.jacobian)
                              + text[end:])
    except (RuntimeError, OSError):
        lock.unlink(missing_ok=True)
        return None
    try:
        child = subprocess.Popen([sys.executable, "-m", "lgpforce.jit", cc, str(source),
                                  str(so)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL, start_new_session=True)
        lock.write_text(str(child.pid))  # the compiling process owns the lock now
        return child
    except OSError:
        source.unlink(missing_ok=True)
        lock.unlink(missing_ok=True)
        return None


def _stale(lock: Path) -> bool:
    """Whether ``lock`` was left by a compilation that is not running any more: the process it
    names has exited (or it names none and is older than :data:`STALE_LOCK`)."""
    try:
        text = lock.read_text().strip()
        age = time.time() - lock.stat().st_mtime
    except OSError:
        return False  # gone meanwhile: not stale, just done
    if not text.isdigit():
        return age > STALE_LOCK
    try:
        os.kill(int(text), 0)
    except ProcessLookupError:
        return True
    except OSError:  # alive, another user's
        return False
    return age > STALE_LOCK


def build(cc: str, source: Path, so: Path) -> int:
    """Compile ``source`` into ``so`` (through a temporary name, so readers never load half
    a library), then remove the source and the lock; the compiler's exit code. A failure
    leaves ``<digest>.failed`` with the compiler's messages, so that no later process tries
    that function again (delete the file to retry)."""
    tmp = so.with_suffix(f".{os.getpid()}.tmp.so")
    try:
        code = _compile(cc, source, tmp, so.with_suffix(".failed"))
        if code == 0:
            os.replace(tmp, so)
        return code
    finally:
        for left in (tmp, source, so.with_suffix(".lock")):
            left.unlink(missing_ok=True)


def _compile(cc: str, source: Path, out: Path, failed: Path) -> int:
    """Compile ``source`` into the library ``out``; the compiler's exit code, its messages
    left in ``failed`` when it is not 0."""
    done = subprocess.run([cc, *FLAGS, str(source), "-o", str(out)],
                          stdin=subprocess.DEVNULL, capture_output=True)
    if done.returncode != 0:
        write_atomically(failed, done.stderr[-4000:])
    return done.returncode


def _create_lock(lock: Path) -> bool:
    """Create ``lock`` holding this process's id, unless it exists (another process holds
    it) or cannot be written: whether this process holds it now."""
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except OSError:
        return False
    try:
        os.write(fd, str(os.getpid()).encode())
    except OSError:
        lock.unlink(missing_ok=True)
        return False
    finally:
        os.close(fd)
    return True


# -- keyframe programs -----------------------------------------------------------------------

#: The layout of a keyframe program's library (part of its digest): the program itself
#: (``nlp``), the functions Ipopt's nlpsol generates for it and the Hessian of its Lagrangian;
#: or what a program adds to its prefix's derivatives (``added``, ``added_hessian``,
#: ``added_jac_g``).
PROGRAM_FORMAT = ("lgpforce.jit program 2: nlp, nlp_f, nlp_g, nlp_grad_f, nlp_jac_g, nlp_hess_l"
                  " | added, added_hessian, added_jac_g")
#: What a library holds (``lgpforce.nlp.library_functions``): a program with the Hessian of
#: ``lgpforce.nlp.lagrangian_hessian`` (the keyframe programs give it to Ipopt) or nlpsol's
#: own (the stability bound's closures), or what a program adds to its built prefix's.
KINDS = ("lagrangian", "nlpsol", "added")
#: The one process per cache that compiles requested programs, one after another.
PROGRAM_LOCK = "jitnlp.lock"
#: The compiling process starts once the process that requested its first program has
#: exited or sat idle for :data:`PROGRAM_IDLE` seconds (no CPU time; Linux), or after this
#: long [s] at most: on two cores, compiling beside the search that asked (and its path
#: worker) slowed a one-arm bottle search 0.78 -> 1.04 s.
PROGRAM_COMPILE_DELAY = 600.0
PROGRAM_IDLE = 2.0

#: Names of the programs this process built in the VM because their library was not (yet)
#: in the cache: :func:`pending_programs`.
_PENDING_PROGRAMS: list[str] = []


def pending_programs() -> list[str]:
    """The keyframe programs this process solved in CasADi's VM while their libraries were
    missing (requested: a later process loads them)."""
    return list(_PENDING_PROGRAMS)


def program_path(fn: Any, cc: str, print_: _Fingerprint | None = None,
                 kind: str = "lagrangian") -> Path | None:
    """The cache entry of the library of kind ``kind`` (:data:`KINDS`) of ``fn`` (``x, p ->
    f, g``, an SX function), None with the cache off. Its digest names the layout, the kind,
    the CasADi version, the compiler and flags, ``fn``'s sparsity and instruction count and
    its outputs at the probe inputs: the library's derivatives follow from those."""
    import casadi as ca

    print_ = print_ or _Fingerprint.of(fn, sparsity=False)
    sparsity = "|".join(s.serialize() for s in
                        [fn.sparsity_in(i) for i in range(fn.n_in())]
                        + [fn.sparsity_out(i) for i in range(fn.n_out())])
    key = "\n".join([PROGRAM_FORMAT, kind, ca.__version__, cc, " ".join(FLAGS),
                     str(fn.n_instructions()), hashlib.sha256(sparsity.encode()).hexdigest(),
                     hashlib.sha256(print_.outputs).hexdigest()])
    return cache_file("jitnlp", key, ".so")


def program(fn: Any, options: dict, hessian: str = "lagrangian", name: str = "lgp") -> Any:
    """Ipopt on the program ``fn`` (``x, p -> f, g``) with its ``hessian`` (a kind of
    :data:`KINDS`) from its compiled library (``nlpsol`` ``name`` with ``options``, every
    function compiled), or None where the cache does not hold it: then it is requested, and
    compiled in the background by the cache's one compiling process (or here and now with
    ``LGPFORCE_JIT=wait``)."""
    import casadi as ca

    so = _library(fn, hessian)
    try:
        return None if so is None else ca.nlpsol(name, "ipopt", str(so), options)
    except (OSError, RuntimeError):  # gone since it was found (the cache cleared)
        return None


def derivatives(fn: Any, kind: str, names: tuple[str, ...]) -> dict[str, Any] | None:
    """The functions ``names`` of ``fn``'s compiled library of kind ``kind`` (as
    :func:`program`), or None where the cache does not hold it (requested)."""
    import casadi as ca

    so = _library(fn, kind)
    try:
        return None if so is None else {n: ca.external(n, str(so)) for n in names}
    except (OSError, RuntimeError):
        return None


def _library(fn: Any, kind: str) -> Path | None:
    """The library of kind ``kind`` of ``fn`` where the cache holds one that reproduces
    ``fn`` at the probe inputs; else None, and a missing one is requested (compiled first with
    ``LGPFORCE_JIT=wait``), a wrong one marked ``.failed``."""
    import casadi as ca

    how, cc = mode(), compiler()
    if how == "off" or cc is None or fn.class_name() != "SXFunction":
        return None
    print_ = _Fingerprint.of(fn, sparsity=False)
    so = program_path(fn, cc, print_, kind)
    if so is None or so.with_suffix(".failed").exists():
        return None
    if not so.exists():
        request = so.with_suffix(f".{kind}.request")
        try:
            so.parent.mkdir(parents=True, exist_ok=True)
            if not request.exists():
                fn.save(str(request.with_suffix(f".{os.getpid()}.tmp")))
                os.replace(request.with_suffix(f".{os.getpid()}.tmp"), request)
        except (OSError, RuntimeError):
            return None
        if how == "wait":
            compile_program_request(cc, request)
        else:
            _start_program_compiler(cc, so.parent)
        if not so.exists():
            _PENDING_PROGRAMS.append(fn.name())
            return None
    try:
        if print_.matches(ca.external(fn.name(), str(so))):
            return so
    except OSError:  # gone since it was found (the cache cleared)
        return None
    except RuntimeError:
        pass
    write_atomically(so.with_suffix(".failed"), b"the library does not reproduce the program "
                     b"at the probe inputs\n")
    return None


#: The caches for which this process has started a compiling process (once: it takes every
#: request there once this process has exited, later ones included).
_COMPILERS_STARTED: set[Path] = set()


def _start_program_compiler(cc: str, directory: Path) -> None:
    """Start the cache's compiling process unless one is running or this process started one
    (it takes every request, once this process has exited: :data:`PROGRAM_COMPILE_DELAY`)."""
    lock = directory / PROGRAM_LOCK
    if directory in _COMPILERS_STARTED or (lock.exists() and not _stale(lock)):
        return
    _COMPILERS_STARTED.add(directory)
    try:
        subprocess.Popen([sys.executable, "-m", "lgpforce.jit", "programs", cc, str(directory),
                          str(os.getpid())], stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    except OSError:
        pass


def compile_program_requests(cc: str, directory: Path, after: int | None = None) -> int:
    """Compile every program requested in ``directory``, oldest first, until none is left,
    holding the cache's program lock (returns at once if another live process holds it), once
    process ``after`` has exited or sits idle (:func:`wait_for_exit`); how many were
    compiled."""
    lock = directory / PROGRAM_LOCK
    if lock.exists() and _stale(lock):
        lock.unlink(missing_ok=True)
    if not _create_lock(lock):
        return 0
    if after is not None:
        wait_for_exit(after, PROGRAM_COMPILE_DELAY)
    _remove_leftovers(directory)
    done, tried = 0, set()
    try:
        while True:
            requests = sorted((r for r in directory.glob("jitnlp-*.*.request") if r not in tried),
                              key=_mtime)
            if not requests:
                return done
            tried.add(requests[0])  # (once each, even if it could not be removed)
            done += compile_program_request(cc, requests[0]) == 0
    finally:
        lock.unlink(missing_ok=True)


def _remove_leftovers(directory: Path) -> None:
    """Remove the sources and half-built libraries of program compilations whose process has
    died (killed midway): their names end in that process's id."""
    for left in [*directory.glob("jitnlp_*_*.c"), *directory.glob("jitnlp-*.*.tmp.so")]:
        pid = (left.stem.rsplit("_", 1)[-1] if left.suffix == ".c"
               else left.name.split(".")[1])
        if pid.isdigit() and not _alive(int(pid)):
            left.unlink(missing_ok=True)


def wait_for_exit(pid: int, timeout: float, idle: float = PROGRAM_IDLE) -> None:
    """Return once process ``pid`` has exited or used no CPU time for ``idle`` seconds (where
    ``/proc`` tells), or after ``timeout`` seconds."""
    end = time.monotonic() + timeout
    ticks, since = _cpu_ticks(pid), time.monotonic()
    while _alive(pid) and time.monotonic() < end:
        time.sleep(0.2)
        now = _cpu_ticks(pid)
        if now is None or now != ticks:
            ticks, since = now, time.monotonic()
        elif time.monotonic() - since >= idle:
            return


def _stat_fields(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (state first), None where
    ``/proc`` does not tell (not Linux, or no such process)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[-1].split()
    except OSError:
        return None


def _cpu_ticks(pid: int) -> int | None:
    """The CPU time process ``pid`` has used (user + system, in clock ticks), None where
    ``/proc`` does not tell."""
    fields = _stat_fields(pid)
    try:
        return None if fields is None else int(fields[11]) + int(fields[12])
    except (IndexError, ValueError):
        return None


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (an exited one not yet reaped by its parent does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's
        return True
    fields = _stat_fields(pid)  # (Linux) a zombie: exited
    return not fields or fields[0] != "Z"


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:  # taken meanwhile
        return 0.0


def compile_program_request(cc: str, request: Path) -> int:
    """Build the library of one requested program: the program's functions as
    ``lgpforce.nlp`` builds them for Ipopt, compiled, installed only if every one of them
    reproduces the virtual machine bit for bit at the probe inputs (else ``.failed``, never
    tried again); the request is removed. The compiler's exit code (1: refused)."""
    import casadi as ca

    from lgpforce.nlp import library_functions

    kind = request.suffixes[-2].lstrip(".")  # <digest>.<kind>.request
    so = request.with_suffix("").with_suffix(".so")
    stem = so.stem.replace("-", "_")
    source = so.with_name(f"{stem}_{os.getpid()}.c")
    tmp = so.with_suffix(f".{os.getpid()}.tmp.so")
    try:
        if so.exists() or so.with_suffix(".failed").exists():
            return 0
        functions = library_functions(ca.Function.load(str(request)), kind)
        generator = ca.CodeGenerator(source.name, {})
        for fn in functions:
            generator.add(fn)
        generator.generate(str(source.parent) + os.sep)
        code = _compile(cc, source, tmp, so.with_suffix(".failed"))
        if code != 0:
            return code
        same = all(_Fingerprint.of(fn, sparsity=False).matches(ca.external(fn.name(), str(tmp)))
                   for fn in functions)
        if not same:
            write_atomically(so.with_suffix(".failed"), b"a compiled function does not "
                             b"reproduce the virtual machine at the probe inputs\n")
            return 1
        os.replace(tmp, so)
        return 0
    except (OSError, RuntimeError) as error:
        write_atomically(so.with_suffix(".failed"), str(error).encode()[-4000:])
        return 1
    finally:
        for left in (tmp, source, request):
            left.unlink(missing_ok=True)


if __name__ == "__main__":  # a background compilation started by _start or a program miss
    if hasattr(os, "nice"):
        os.nice(10)
    if sys.argv[1] == "programs":
        compile_program_requests(sys.argv[2], Path(sys.argv[3]),
                                 int(sys.argv[4]) if len(sys.argv) > 4 else None)
        sys.exit(0)
    sys.exit(build(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])))
