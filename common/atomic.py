"""Atomic output: a reader sees the old file (or folder of files) or the complete new one, never a half-written
one or a mix (``atomic_path``/``write_text_atomic`` for one file, ``atomic_dir`` for a set of files)."""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator


@contextmanager
def atomic_path(path: str | os.PathLike, *, mode: int = 0o644) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed.

    The file gets permission ``mode`` (``mkstemp`` would leave 0600, but results, models and FMUs are
    read by other users and tools). The folder of ``path`` is created if needed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
    return Path(path)


# --------------------------------------------------------------------------------------------------------
# A folder of files as one set


_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap the two paths atomically with Linux ``renameat2(RENAME_EXCHANGE)``; False where unsupported."""
    import ctypes
    import errno

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):  # not glibc >= 2.28 / not Linux
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    renameat2.restype = ctypes.c_int
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):  # old kernel / filesystem
        return False
    raise OSError(err, f"cannot swap {a} and {b}: {os.strerror(err)}")


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError:
        shutil.copy2(src, dst, follow_symlinks=False)


def swap_in_dir(new: Path, path: Path) -> None:
    """Make the folder ``new`` take the place of ``path`` in one step; ``new`` then holds the old folder.

    Linux: ``renameat2(RENAME_EXCHANGE)``, one atomic step (a reader sees the old or the new folder).
    Fallback (other systems, filesystems without it): rename ``path`` aside, rename ``new`` in; between
    the two renames ``path`` is briefly missing, never a mix of old and new files.
    """
    if not os.path.lexists(path):
        os.rename(new, path)
        return
    if _exchange(new, path):
        return
    aside = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".old"))
    os.rmdir(aside)
    os.rename(path, aside)
    os.rename(new, path)
    os.rename(aside, new)


def replaceable_dir_problem(path: str | os.PathLike, owned: Callable[[str], bool] = lambda name: True) -> str | None:
    """Why ``atomic_dir`` must not replace the folder ``path``, or None.

    Refused: the root folder, the current folder or one of its ancestors (the process, or the user's
    shell, would be left in a deleted folder), and a folder holding sub-folders that the set does not own
    (only files are carried over: a campaign's ``--out`` is a results folder, not a home directory).
    """
    shown = f"output folder {str(path)!r}"
    real = Path(os.path.realpath(path))
    if real.parent == real:
        return f"{shown} is the root folder, expected a folder of its own"
    cwd = Path(os.path.realpath(os.getcwd()))
    if real == cwd or real in cwd.parents:
        return f"{shown} is the current folder or holds it, expected a folder of its own (e.g. results/)"
    if os.path.lexists(real) and not real.is_dir():
        return f"{shown} is a file, expected a folder"
    if real.is_dir():
        dirs = sorted(e.name for e in os.scandir(real)
                      if e.is_dir(follow_symlinks=False) and not owned(e.name) and not e.name.startswith("."))
        if dirs:
            return (f"{shown} holds folder(s) {', '.join(repr(d) for d in dirs[:5])}; it is replaced as a set of"
                    " result files, expected a folder of files only")
    return None


@contextmanager
def atomic_dir(path: str | os.PathLike, *, owned: Callable[[str], bool] = lambda name: True) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``path``; on success it replaces ``path`` as a whole.

    A reader of ``path`` sees the complete old set of files or the complete new one, never a mix; on an
    error (or a kill) before the swap, ``path`` is untouched. Entries of the old folder for which
    ``owned(name)`` is false (files the set does not own, e.g. another command's output) are carried over
    into the new folder by hard links (copies where links fail) just before the swap; owned entries
    of the old set that the new one lacks disappear with it. A symlinked ``path`` is resolved first, so
    the link stays and its target is replaced. ``replaceable_dir_problem`` lists the folders refused.
    The temporary folder is removed in every case but a kill (a killed run leaves ``.NAME.*.new`` beside
    ``path``, never a change in it).
    """
    problem = replaceable_dir_problem(path, owned)
    if problem:
        raise ValueError(problem)
    path = Path(os.path.realpath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".new"))
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        if path.is_dir():
            for entry in os.scandir(path):
                # hidden entries: temporary files of concurrent atomic writes; folders: refused above
                if owned(entry.name) or entry.name.startswith(".") or entry.is_dir(follow_symlinks=False):
                    continue
                if not os.path.lexists(tmp / entry.name):
                    _link_or_copy(entry.path, str(tmp / entry.name))
        swap_in_dir(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
