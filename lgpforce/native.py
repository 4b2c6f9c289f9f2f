"""lgpforce's own C sources (``kkt.c``, ``ik.c``), compiled once per machine.

A library is named by its source's digest, the compiler, its flags and what it links
(:func:`lgpforce.cache.entry_name`), and kept in the on-disk cache; when the cache is off or
cannot be written, in ``$TMPDIR/lgpforce-native-<uid>``. Callers fall back to their Python
or library path (with a warning) when :func:`build` raises :class:`NativeBuildError`.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

from lgpforce.cache import cache_dir, entry_name


class NativeBuildError(RuntimeError):
    """A C source could not be compiled here (no compiler, a compile error, nowhere to
    write): the message says which."""


def build(kind: str, source: Path, flags: tuple[str, ...], link: tuple[str, ...] = ()) -> Path:
    """The shared library compiled from ``source`` with ``flags`` (``link``: libraries and
    linker options after the source), built on first use, then found by its name."""
    from lgpforce.jit import compiler

    cc = compiler()
    if cc is None:
        raise NativeBuildError("no C compiler on the PATH")
    name = entry_name(kind, repr((hashlib.sha256(source.read_bytes()).hexdigest(), cc, flags,
                                  link)), ".so")
    cache = cache_dir()
    roots = [cache] if cache is not None else []
    roots.append(Path(tempfile.gettempdir()) / f"lgpforce-native-{os.getuid()}")
    reason = "nowhere to write it"
    for root in roots:  # the cache, else (off or not writable) the temporary directory
        so = root / name
        if so.exists():
            return so
        try:
            root.mkdir(parents=True, exist_ok=True)
            return _compile(cc, source, flags, link, so)
        except OSError as error:
            reason = str(error)
        except subprocess.CalledProcessError as error:
            raise NativeBuildError(f"{source.name} does not compile: "
                                   f"{error.stderr[-500:]}") from error
    raise NativeBuildError(reason)


def _compile(cc: str, source: Path, flags: tuple[str, ...], link: tuple[str, ...],
             so: Path) -> Path:
    tmp = so.with_suffix(f".{os.getpid()}.tmp.so")
    try:
        subprocess.run([cc, *flags, str(source), "-o", str(tmp), *link], check=True,
                       stdin=subprocess.DEVNULL, capture_output=True, text=True)
        os.replace(tmp, so)  # atomic: a process never loads half a library
    finally:
        tmp.unlink(missing_ok=True)
    return so
