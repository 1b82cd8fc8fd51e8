"""Safe extraction of untrusted ZIP archives (FMUs, SSP packages) and the names they may carry.

Everything is checked from the archive's directory before anything is written:

- the entry count (read from the end-of-central-directory record, before the directory itself is parsed)
  and the total declared uncompressed size, against ``MAX_ARCHIVE_ENTRIES`` and ``MAX_ARCHIVE_BYTES``
  (environment ``OPTISLIP_MAX_ARCHIVE_ENTRIES`` / ``OPTISLIP_MAX_ARCHIVE_BYTES``, or the keywords);
- every ``.fmu`` entry of an SSP package (``nested``) is opened in place and its own entries are added to
  the same budget, so a package of many FMUs that each expand just under the limit is refused too;
- names: absolute paths, drive letters, ``..`` components, symbolic links and other non-regular entries,
  duplicate names (after normalisation), encrypted entries and names that resolve outside the folder.

While extracting, the bytes actually written are counted: an entry that expands beyond its declared size,
or the whole beyond the limit, stops the extraction at once and everything written is removed. Every
refusal is an ``UnsafeArchiveError`` (a ``ValueError``) naming the archive, the entry or value, and the limit.

``model_identifier_path`` is the one function through which a model description's ``modelIdentifier``
becomes a path (the shared library inside the extraction folder).
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import struct
import zipfile
import zlib
from pathlib import Path, PurePosixPath
from typing import IO

#: Default cap on the total uncompressed size of one archive (nested FMUs of an SSP included): 256 MiB.
#: The project's largest FMU (the MLP estimator, with its sources) expands to about 3.6 MB, an SSP of the
#: closed loop with its FMUs to about 4 MB: the cap leaves a margin of ~70x and stops a bomb early.
MAX_ARCHIVE_BYTES = 256 * 1024 * 1024
#: Default cap on the number of entries of one archive (nested FMUs of an SSP included).
MAX_ARCHIVE_ENTRIES = 10_000
#: Environment variables that override the defaults (a positive integer).
ENV_MAX_BYTES = "OPTISLIP_MAX_ARCHIVE_BYTES"
ENV_MAX_ENTRIES = "OPTISLIP_MAX_ARCHIVE_ENTRIES"
#: Longest accepted modelIdentifier (C identifiers of this length are accepted by every compiler).
MAX_IDENTIFIER_LENGTH = 128

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_CHUNK = 1 << 16


class UnsafeArchiveError(ValueError):
    """An FMU/SSP archive holds an entry that would be written outside the extraction folder, or is too big."""


def archive_limits(max_bytes: int | None = None, max_entries: int | None = None) -> tuple[int, int]:
    """The (bytes, entries) caps in force: the keyword, else the environment variable, else the default."""

    def pick(value: int | None, env: str, default: int) -> int:
        if value is None:
            raw = os.environ.get(env)
            if raw is None or raw.strip() == "":
                return default
            try:
                value = int(raw)
            except ValueError:
                raise ValueError(f"{env} = {raw!r}: expected a positive integer") from None
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"archive limit {value!r} ({env}): expected a positive integer")
        return value

    return pick(max_bytes, ENV_MAX_BYTES, MAX_ARCHIVE_BYTES), pick(max_entries, ENV_MAX_ENTRIES, MAX_ARCHIVE_ENTRIES)


def _declared_entries(fp: IO[bytes], archive: str) -> int | None:
    """The entry count of the end-of-central-directory record (None when it defers to ZIP64)."""
    fp.seek(0, os.SEEK_END)
    size = fp.tell()
    tail = min(size, 22 + 65535)
    fp.seek(size - tail)
    data = fp.read(tail)
    pos = data.rfind(b"PK\x05\x06")
    if pos < 0 or len(data) - pos < 22:
        return None  # zipfile reports the archive as unreadable
    total = struct.unpack("<H", data[pos + 10:pos + 12])[0]
    fp.seek(0)
    return None if total == 0xFFFF else total


def _open_zip(fp: IO[bytes], archive: str, max_entries: int, before: int = 0) -> zipfile.ZipFile:
    """``fp`` as a ZipFile, its entry count checked (``before`` entries already counted) before it is parsed."""
    n = _declared_entries(fp, archive)
    if n is not None and before + n > max_entries:
        counted = f" ({before} counted before it)" if before else ""
        raise UnsafeArchiveError(f"{archive}: {n} entries{counted}, more than the limit of {max_entries} entries")
    try:
        return zipfile.ZipFile(fp)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{archive}: not a readable ZIP archive ({exc})") from None


def _check_name(archive: str, info: zipfile.ZipInfo, root: Path, seen: set[tuple[str, ...]]) -> PurePosixPath:
    """The entry's relative path, or UnsafeArchiveError naming the entry and why."""
    name = info.filename
    pure = PurePosixPath(name.replace("\\", "/"))
    mode = info.external_attr >> 16
    if name.startswith(("/", "\\")) or pure.is_absolute() or (len(name) > 1 and name[1] == ":"):
        raise UnsafeArchiveError(f"{archive}: refused entry {name!r}: absolute path")
    if ".." in pure.parts:
        raise UnsafeArchiveError(f"{archive}: refused entry {name!r}: '..' component")
    if stat.S_ISLNK(mode):
        raise UnsafeArchiveError(f"{archive}: refused entry {name!r}: symbolic link")
    if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):  # FIFOs, devices, sockets
        raise UnsafeArchiveError(f"{archive}: refused entry {name!r}: not a regular file or folder (mode {mode:o})")
    if info.flag_bits & 0x1:
        raise UnsafeArchiveError(f"{archive}: refused entry {name!r}: encrypted")
    parts = tuple(p for p in pure.parts if p not in ("", "."))
    if not parts:
        raise UnsafeArchiveError(f"{archive}: refused entry {name!r}: empty name")
    if parts in seen:
        raise UnsafeArchiveError(f"{archive}: refused entry {name!r}: duplicate name")
    seen.add(parts)
    target = (root / PurePosixPath(*parts)).resolve()
    if target != root and root not in target.parents:
        raise UnsafeArchiveError(f"{archive}: refused entry {name!r}: resolves outside the folder")
    return PurePosixPath(*parts)


def _budget(zf: zipfile.ZipFile, archive: str, root: Path, limits: tuple[int, int], used: list[int],
            nested: tuple[str, ...]) -> list[tuple[zipfile.ZipInfo, PurePosixPath]]:
    """Check names and add the declared sizes (and nested archives') to ``used`` = [bytes, entries]."""
    max_bytes, max_entries = limits
    infos = zf.infolist()
    seen: set[tuple[str, ...]] = set()
    checked = []
    for info in infos:
        rel = _check_name(archive, info, root, seen)
        used[0] += info.file_size
        used[1] += 1
        if used[1] > max_entries:
            raise UnsafeArchiveError(f"{archive}: more than the limit of {max_entries} entries (at {info.filename!r})")
        if used[0] > max_bytes:
            raise UnsafeArchiveError(
                f"{archive}: entry {info.filename!r} ({info.file_size} bytes) brings the uncompressed size to"
                f" {used[0]} bytes, more than the limit of {max_bytes} bytes")
        checked.append((info, rel))
    for info, rel in checked:
        if nested and not info.is_dir() and rel.name.lower().endswith(nested):
            inner = f"{archive}!{info.filename}"
            try:
                with zf.open(info) as fh, _open_zip(fh, inner, max_entries, used[1]) as izf:  # type: ignore[arg-type]
                    _budget(izf, inner, root / "nested-check", limits, used, ())
            except UnsafeArchiveError:
                raise
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError) as exc:
                raise UnsafeArchiveError(f"{inner}: unreadable nested archive ({exc})") from None
    return checked


def safe_extract(archive: str | Path, dest: str | Path, *, max_bytes: int | None = None,
                 max_entries: int | None = None, nested: tuple[str, ...] = ()) -> Path:
    """Extract the ZIP ``archive`` into ``dest`` after checking every entry (see the module docstring).

    ``max_bytes`` / ``max_entries``: the caps (default: the environment variables, else
    ``MAX_ARCHIVE_BYTES`` / ``MAX_ARCHIVE_ENTRIES``). ``nested``: name endings (``(".fmu",)`` for SSP
    packages) of entries that are archives themselves and count, with their entries, against the same caps.
    Raises ``UnsafeArchiveError`` naming the archive, the entry and the limit; nothing is left behind then.
    """
    archive = Path(archive)
    dest = Path(dest)
    limits = archive_limits(max_bytes, max_entries)
    try:
        fp = open(archive, "rb")
    except OSError as exc:
        raise ValueError(f"{archive}: not a readable ZIP archive ({exc})") from None
    with fp, _open_zip(fp, str(archive), limits[1]) as zf:
        root = dest.resolve()
        checked = _budget(zf, str(archive), root, limits, [0, 0], tuple(n.lower() for n in nested))
        existed = dest.exists()
        dest.mkdir(parents=True, exist_ok=True)  # only once every entry passed
        created: list[Path] = []  # files and folders this extraction made, in creation order
        try:
            _write_all(zf, str(archive), root, checked, limits[0], created)
        except BaseException:
            for p in reversed(created):  # remove exactly what this extraction wrote
                try:
                    p.rmdir() if p.is_dir() and not p.is_symlink() else p.unlink()
                except OSError:
                    pass
            if not existed:
                shutil.rmtree(root, ignore_errors=True)
            raise
    return dest


def _mkdirs(folder: Path, root: Path, created: list[Path]) -> None:
    """Create ``folder`` (under ``root``) and its missing parents, recording each one made."""
    missing = []
    while folder != root and not folder.exists():
        missing.append(folder)
        folder = folder.parent
    for d in reversed(missing):
        d.mkdir()
        created.append(d)


def _write_all(zf: zipfile.ZipFile, archive: str, root: Path, checked: list[tuple[zipfile.ZipInfo, PurePosixPath]],
               max_bytes: int, created: list[Path]) -> None:
    """Write the checked entries, counting the bytes really produced. (CPython's zipfile already stops an
    entry at its declared size and then fails its CRC; the count keeps the cap whatever the reader does.)"""
    total = 0
    for info, rel in checked:
        target = root / rel
        try:
            if info.is_dir():
                _mkdirs(target, root, created)
                continue
            _mkdirs(target.parent, root, created)
            if root not in target.parent.resolve().parents and target.parent.resolve() != root:
                raise UnsafeArchiveError(f"{archive}: refused entry {info.filename!r}: resolves outside the folder")
            written = 0
            with zf.open(info) as src, open(target, "xb") as out:
                created.append(target)
                while True:
                    chunk = src.read(_CHUNK)
                    if not chunk:
                        break
                    written += len(chunk)
                    total += len(chunk)
                    if written > info.file_size:
                        raise UnsafeArchiveError(
                            f"{archive}: refused entry {info.filename!r}: expands beyond its declared size of"
                            f" {info.file_size} bytes")
                    if total > max_bytes:
                        raise UnsafeArchiveError(
                            f"{archive}: entry {info.filename!r}: the uncompressed size exceeds the limit of"
                            f" {max_bytes} bytes")
                    out.write(chunk)
        except UnsafeArchiveError:
            raise
        except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
            raise UnsafeArchiveError(f"{archive}: refused entry {info.filename!r}: corrupt data ({exc})") from None
        except OSError as exc:
            raise UnsafeArchiveError(f"{archive}: refused entry {info.filename!r}: cannot be written ({exc})") from None


def model_identifier_path(folder: str | Path, identifier: object, platform: str, suffix: str,
                          what: str) -> Path:
    """The shared library ``binaries/<platform>/<identifier><suffix>`` inside the extracted FMU ``folder``.

    ``identifier`` (the model description's ``modelIdentifier``) must be a plain C identifier of at most
    ``MAX_IDENTIFIER_LENGTH`` characters, and the library a regular file that resolves inside ``folder``
    (no symbolic link out). ``what`` names the FMU in the ``UnsafeArchiveError``.
    """
    if not isinstance(identifier, str) or not _IDENTIFIER.fullmatch(identifier) \
            or len(identifier) > MAX_IDENTIFIER_LENGTH:
        shown = identifier if not isinstance(identifier, str) else identifier[:200]
        raise UnsafeArchiveError(
            f"{what}: modelIdentifier {shown!r}: expected a C identifier ([A-Za-z_][A-Za-z0-9_]*, at most"
            f" {MAX_IDENTIFIER_LENGTH} characters)")
    root = Path(folder).resolve()
    lib = root / "binaries" / platform / (identifier + suffix)
    resolved = lib.resolve()
    if root not in resolved.parents or lib.is_symlink():
        raise UnsafeArchiveError(f"{what}: the binary of modelIdentifier {identifier!r} resolves outside the FMU")
    if not resolved.is_file():
        raise ValueError(f"{what}: no binary for this platform: binaries/{platform}/{identifier}{suffix} is missing")
    return resolved


__all__ = ["safe_extract", "UnsafeArchiveError", "archive_limits", "model_identifier_path", "MAX_ARCHIVE_BYTES",
           "MAX_ARCHIVE_ENTRIES", "MAX_IDENTIFIER_LENGTH"]
