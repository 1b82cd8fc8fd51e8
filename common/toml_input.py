"""The ONE reader of user-supplied TOML files (scenarios, training configs).

``tomllib`` on an untrusted file can raise ``RecursionError`` (a 5000-deep array), ``UnicodeDecodeError``
(non-UTF-8 bytes), block on a FIFO or read a device forever. ``read_toml`` turns every such case into one
``TomlInputError`` (a ``ValueError``) that names the file and what was expected; nothing else escapes.
"""

from __future__ import annotations

import os
import stat
import tomllib
from pathlib import Path
from typing import Any

#: Largest TOML file accepted (bytes): our scenarios and configs are a few kB.
MAX_TOML_BYTES = 1 << 20
#: Deepest nesting of arrays/tables accepted: ours need 3; tomllib recurses once per level.
MAX_TOML_DEPTH = 32


class TomlInputError(ValueError):
    """A TOML input file that cannot be read or parsed; the message names the file and the reason."""


def _depth(value: Any, limit: int) -> int:
    """Nesting depth of parsed TOML data, stopping once ``limit`` is exceeded (iterative: no recursion)."""
    deepest = 0
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        item, d = stack.pop()
        deepest = max(deepest, d)
        if deepest > limit:
            return deepest
        if isinstance(item, dict):
            stack.extend((v, d + 1) for v in item.values())
        elif isinstance(item, list):
            stack.extend((v, d + 1) for v in item)
    return deepest


def parse_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML ``text`` (from ``source``, named in errors) with the depth limit; raise ``TomlInputError``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TomlInputError(f"{source} is not valid TOML: {exc}") from None
    except RecursionError:
        raise TomlInputError(f"{source} is nested too deeply (expected at most {MAX_TOML_DEPTH} levels)") from None
    if _depth(data, MAX_TOML_DEPTH) > MAX_TOML_DEPTH:
        raise TomlInputError(f"{source} is nested too deeply (expected at most {MAX_TOML_DEPTH} levels)")
    return data


def read_toml(path: str | os.PathLike, what: str = "TOML file") -> dict[str, Any]:
    """Read and parse the TOML file ``path``; ``what`` names its role in errors (e.g. "scenario file").

    Refuses, with a ``TomlInputError`` naming the path: a missing path, a directory or any non-regular
    file (FIFO, device), a file over ``MAX_TOML_BYTES``, bytes that are not UTF-8, invalid TOML and
    nesting deeper than ``MAX_TOML_DEPTH``.
    """
    path = Path(path)
    name = f"{what} {str(path)!r}"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise TomlInputError(f"{name} does not exist") from None
    except OSError as exc:
        raise TomlInputError(f"{name} cannot be read: {exc.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise TomlInputError(f"{name} is a directory, expected a TOML file")
    if not stat.S_ISREG(st.st_mode):
        raise TomlInputError(f"{name} is not a regular file, expected a TOML file")
    if st.st_size > MAX_TOML_BYTES:
        raise TomlInputError(f"{name} has {st.st_size} bytes, expected at most {MAX_TOML_BYTES}")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_TOML_BYTES + 1)  # the file may grow after the stat
    except OSError as exc:
        raise TomlInputError(f"{name} cannot be read: {exc.strerror}") from None
    if len(raw) > MAX_TOML_BYTES:
        raise TomlInputError(f"{name} has more than {MAX_TOML_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TomlInputError(
            f"{name} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); expected a UTF-8 TOML file"
        ) from None
    return parse_toml(text, name)
