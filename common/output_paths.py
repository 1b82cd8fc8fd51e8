"""Checks of output locations before any work starts: a campaign must not run for minutes and then find
that its ``--out`` is a file, read-only or under a file. Nothing is created by these checks."""

from __future__ import annotations

import os
from pathlib import Path


def _nearest_existing(path: Path) -> Path:
    """``path`` or its closest existing ancestor (the folder that a ``mkdir -p`` would write into)."""
    p = Path(os.path.abspath(path))
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


def _writable_dir_problem(folder: Path, shown: str) -> str | None:
    if not folder.is_dir():
        return f"{shown}: {str(folder)!r} is a file, expected a folder"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{shown}: folder {str(folder)!r} is not writable"
    return None


def output_dir_problem(path: str | os.PathLike, option: str = "output folder") -> str | None:
    """Why ``path`` cannot become (or be written into as) an output folder, or None when it can.

    Refused: an existing non-folder (file, FIFO, ...), a missing folder under a file, and a folder
    (itself or its nearest existing ancestor) without write permission.
    """
    path = Path(path)
    shown = f"{option} {str(path)!r}"
    if os.path.lexists(path) and not path.is_dir():
        return f"{shown} is a file, expected a folder"
    base = _nearest_existing(path)
    return _writable_dir_problem(base, shown)


def output_file_problem(path: str | os.PathLike, option: str = "output file") -> str | None:
    """Why ``path`` cannot be written as an output file (replaced atomically), or None when it can.

    Refused: an existing folder or non-regular file, and a parent that is a file or is not writable.
    """
    path = Path(path)
    shown = f"{option} {str(path)!r}"
    if path.is_dir():
        return f"{shown} is a folder, expected a file path"
    if path.exists() and not path.is_file():
        return f"{shown} is not a regular file"
    return _writable_dir_problem(_nearest_existing(path.parent if str(path.parent) else Path(".")), shown)
