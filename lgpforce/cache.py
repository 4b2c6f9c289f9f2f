"""The on-disk cache of results that are slow to recompute and never change for the same
input (link-sphere fits, parsed PDDL domains): ``$LGPFORCE_CACHE`` or ``~/.cache/lgpforce``;
``LGPFORCE_CACHE=off`` disables it. Entries are named by a digest of everything they depend
on, so a changed input is a miss, never a stale hit."""

from __future__ import annotations

import hashlib
import os
import pathlib


def cache_dir() -> pathlib.Path | None:
    """The cache directory, or None when caching is switched off."""
    root = os.environ.get("LGPFORCE_CACHE", os.path.join(os.path.expanduser("~"), ".cache",
                                                         "lgpforce"))
    if root.lower() in ("", "0", "off", "none"):
        return None
    return pathlib.Path(root)


def source_digest() -> str:
    """A digest of the bytes of every ``lgpforce/*.py`` file as they are on disk now."""
    digest = hashlib.sha256()
    for source in sorted(pathlib.Path(__file__).parent.glob("*.py")):
        digest.update(source.name.encode() + b"\0" + source.read_bytes())
    return digest.hexdigest()


def source_unchanged() -> bool:
    """Whether lgpforce's source files are still those this process imported: a result
    stored under ``lgpforce.SOURCE_DIGEST`` is then what the files on disk compute."""
    import lgpforce

    return source_digest() == lgpforce.SOURCE_DIGEST


def entry_name(kind: str, key: str, suffix: str) -> str:
    """The file name of the entry of ``kind`` for ``key`` (a text naming every input)."""
    return f"{kind}-{hashlib.sha256(key.encode()).hexdigest()[:24]}{suffix}"


def cache_file(kind: str, key: str, suffix: str) -> pathlib.Path | None:
    """The entry of ``kind`` for ``key`` (a text naming every input), or None."""
    root = cache_dir()
    if root is None:
        return None
    return root / entry_name(kind, key, suffix)


def write_atomically(path: pathlib.Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file (readers never see half a file);
    a read-only cache directory is silently skipped."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError:
        pass
