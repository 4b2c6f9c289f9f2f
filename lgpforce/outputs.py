"""Output files of the command line: checked before the work that fills them (a search, a
simulation, a benchmark), their missing directories created when they are written."""

from __future__ import annotations

import os
from pathlib import Path


def unwritable(path: str | Path, option: str, directory: bool = False) -> str | None:
    """Why ``path`` cannot take the output of ``option`` (None if it can): a directory where
    a file goes, a file where a directory goes, a file on the way, or a directory that is
    not writable. Missing directories are fine: they are created on writing."""
    p = Path(path)
    if directory:
        if p.exists() and not p.is_dir():
            return f"{option}: {path} is a file; expected a directory"
    elif p.is_dir():
        return f"{option}: {path} is a directory; expected a file name"
    for parent in p.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                return f"{option}: {parent} is a file, so {path} cannot be created"
            if not os.access(parent, os.W_OK | os.X_OK):
                return f"{option}: cannot write in {parent}"
            break
    return None


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path``, creating its missing directories; the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p
