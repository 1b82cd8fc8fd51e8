"""The reader of measured friction curves: CSV files of ``slip,mu`` points (the ONE reader of them).

A measured curve is untrusted input: the reader refuses, with one ``CurveCsvError`` (a ``ValueError``)
listing every problem it found (line number, value, what was expected), a file that is missing, not a
regular file, over :data:`MAX_CSV_BYTES`, not UTF-8, with more than :data:`MAX_POINTS` or fewer than
:data:`MIN_POINTS` points, a non-numeric / non-finite value, a slip outside [0, 1] or not strictly
increasing, a negative or implausibly large mu, or a curve without an interior peak (the fitters
identify lambda* from the peak, so a curve that only rises, like ice, or only falls is refused).

Format: one ``slip,mu`` pair per line; an optional header line ``slip,mu``; blank lines and lines
starting with ``#`` are ignored.
"""

from __future__ import annotations

import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Optional

import numpy as np

__all__ = ["MeasuredCurve", "CurveCsvError", "read_curve_csv", "curve_problems", "curve_path", "MAX_CSV_BYTES",
           "MAX_POINTS", "MIN_POINTS", "MAX_MU", "MIN_PEAK_DROP", "MAX_PATH_CHARS"]

#: Largest CSV accepted (bytes): 5000 points of ``0.123456,1.234567`` are ~90 kB.
MAX_CSV_BYTES = 256 * 1024
#: Most points accepted: a slip sweep sampled every 0.0002 has 5000; more only slows the fit.
MAX_POINTS = 5000
#: Fewest points accepted: the Magic Formula has 4 parameters, and the peak needs points on both sides.
MIN_POINTS = 8
#: Largest friction coefficient accepted: racing tyres reach ~1.8; a larger value is a unit error.
MAX_MU = 3.0
#: The drop from the peak to either end, as a fraction of the peak mu, below which a curve has no peak
#: (1 %: ice, 1 - exp(-306 lam), is flat to 1e-13 after lam = 0.1; noise of ~1 % of mu is typical).
MIN_PEAK_DROP = 0.01
#: Longest CSV path text accepted in a domain or scenario file.
MAX_PATH_CHARS = 255
#: Problems listed in one error at most (a broken 5000-line file would give a 5000-line message).
MAX_PROBLEMS = 20


class CurveCsvError(ValueError):
    """A measured-curve CSV that was refused; ``problems`` lists every reason (each names line and value)."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = list(problems)
        shown = self.problems[:MAX_PROBLEMS]
        more = len(self.problems) - len(shown)
        text = "; ".join(shown) + (f"; ... and {more} more" if more > 0 else "")
        super().__init__(f"measured curve {source}: {text}")


@dataclass(frozen=True)
class MeasuredCurve:
    """A measured friction curve: strictly increasing slip in [0, 1] and mu >= 0, with an interior peak."""

    slip: np.ndarray
    mu: np.ndarray
    source: str = "<array>"

    def data_peak(self) -> tuple[float, float]:
        """The data's own peak: ``(slip, mu)`` of the largest measured mu (the first one on ties)."""
        i = int(np.argmax(self.mu))
        return float(self.slip[i]), float(self.mu[i])


def curve_problems(slip: np.ndarray, mu: np.ndarray, lines: list[int] | None = None) -> list[str]:
    """Every reason why ``(slip, mu)`` is not an acceptable measured curve; [] if none.

    ``lines`` gives the file line number of each point (for messages); point indices are used otherwise.
    """
    slip = np.asarray(slip, dtype=float)
    mu = np.asarray(mu, dtype=float)
    where = [f"line {n}" for n in lines] if lines is not None else [f"point {i}" for i in range(slip.size)]
    problems: list[str] = []
    if slip.shape != mu.shape or slip.ndim != 1:
        return [f"slip and mu have shapes {slip.shape} and {mu.shape}: expected two 1-D arrays of one length"]
    if slip.size < MIN_POINTS:
        problems.append(f"{slip.size} point(s): expected at least {MIN_POINTS} (slip,mu) points")
    if slip.size > MAX_POINTS:
        problems.append(f"{slip.size} points: expected at most {MAX_POINTS}")
    for i in range(slip.size):
        s, m = float(slip[i]), float(mu[i])
        if not math.isfinite(s):
            problems.append(f"{where[i]}: slip = {s!r}: expected a finite number")
        elif not 0.0 <= s <= 1.0:
            problems.append(f"{where[i]}: slip = {s!r}: expected 0 <= slip <= 1")
        if not math.isfinite(m):
            problems.append(f"{where[i]}: mu = {m!r}: expected a finite number")
        elif m < 0.0:
            problems.append(f"{where[i]}: mu = {m!r}: expected mu >= 0 (negative friction)")
        elif m > MAX_MU:
            problems.append(f"{where[i]}: mu = {m!r}: expected mu <= {MAX_MU}")
        if i > 0 and math.isfinite(s) and math.isfinite(slip[i - 1]) and not s > slip[i - 1]:
            problems.append(f"{where[i]}: slip = {s!r} after {float(slip[i - 1])!r}: expected strictly increasing slip")
    if problems or slip.size == 0:
        return problems
    i = int(np.argmax(mu))
    peak = float(mu[i])
    for end, label in ((0, "first"), (slip.size - 1, "last")):
        if peak - mu[end] <= MIN_PEAK_DROP * peak:
            problems.append(f"no peak: mu at the {label} point (slip = {float(slip[end])!r}, "
                            f"mu = {float(mu[end])!r}) is within {MIN_PEAK_DROP:g} x of the largest mu {peak!r} "
                            f"(slip = {float(slip[i])!r}): expected a curve "
                            "that rises to a peak and falls after it")
    return problems


def _parse(text: str) -> tuple[list[float], list[float], list[int], list[str]]:
    slip: list[float] = []
    mu: list[float] = []
    lines: list[int] = []
    problems: list[str] = []
    header_allowed = True
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if header_allowed and [f.lower() for f in fields] == ["slip", "mu"]:
            header_allowed = False
            continue
        header_allowed = False
        if len(fields) != 2:
            problems.append(f"line {n}: {len(fields)} field(s) {line[:40]!r}: expected two numbers slip,mu")
            continue
        values = []
        for name, field in zip(("slip", "mu"), fields):
            try:
                values.append(float(field))
            except ValueError:
                problems.append(f"line {n}: {name} {field[:40]!r}: expected a number")
        if len(values) == 2:
            slip.append(values[0])
            mu.append(values[1])
            lines.append(n)
        if len(lines) > MAX_POINTS:
            problems.append(f"more than {MAX_POINTS} points: expected at most {MAX_POINTS}")
            break
    return slip, mu, lines, problems


def curve_path(text: Any, base: Path, key: str, folder: str, problems: list[str]) -> Optional[Path]:
    """The CSV file that the path text ``text`` of a file in folder ``base`` names, or None and a problem.

    The one rule for CSV paths in input files (domain, scenario): relative to ``base``, no absolute path,
    drive or backslash, no ``..``, ending in ``.csv``, and its resolved target (symlinks followed) inside
    ``base``. The result is resolved: :func:`read_curve_csv` opens it without following a final symlink, so
    a link swapped in after this check is refused. ``key`` and ``folder`` ("domain file") name the origin.
    """
    if not isinstance(text, str) or not text or len(text) > MAX_PATH_CHARS or "\0" in text:
        problems.append(f"{key} = {str(text)[:60]!r}: expected a relative path of 1..{MAX_PATH_CHARS} characters")
        return None
    shown = repr(text) if len(text) <= 80 else repr(text[:80]) + f"... ({len(text)} characters)"
    if PurePosixPath(text).is_absolute() or PureWindowsPath(text).is_absolute() or PureWindowsPath(text).drive \
            or "\\" in text:
        problems.append(f"{key} = {shown}: expected a path relative to the {folder}'s folder "
                        "(no absolute path, no drive, '/' as separator)")
        return None
    if ".." in PurePosixPath(text).parts:
        problems.append(f"{key} = {shown}: expected a path inside the {folder}'s folder (no '..')")
        return None
    root = Path(base).resolve()
    target = (root / text).resolve()
    if not target.is_relative_to(root):
        problems.append(f"{key} = {shown}: leads out of the {folder}'s folder (through a symlink) to "
                        f"{str(target)[:80]!r}: expected a file inside {str(root)[:80]!r}")
        return None
    if target.suffix.lower() != ".csv":
        problems.append(f"{key} = {shown}: expected a .csv file")
        return None
    return target


def read_curve_csv(path: str | os.PathLike) -> MeasuredCurve:
    """Read and check the measured curve ``path``; ``CurveCsvError`` listing every problem otherwise.

    The file is opened without following a symlink in its last component (pass a resolved path, as
    :func:`curve_path` gives) and without blocking (a FIFO is refused, never waited on); the checks of
    type and size are made on the opened file, so it cannot be swapped between check and read.
    """
    path = Path(path)
    source = repr(str(path))
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise CurveCsvError(source, ["does not exist"]) from None
    except OSError as exc:
        if os.path.islink(path):
            raise CurveCsvError(source, ["is a symbolic link: expected the CSV file itself"]) from None
        raise CurveCsvError(source, [f"cannot be read: {exc.strerror}"]) from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_CSV_BYTES:
        os.close(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CurveCsvError(source, ["is not a regular file: expected a CSV file of slip,mu points"])
        raise CurveCsvError(source, [f"has {st.st_size} bytes: expected at most {MAX_CSV_BYTES}"])
    with os.fdopen(fd, "rb") as fh:
        try:
            raw = fh.read(MAX_CSV_BYTES + 1)  # the file may grow after the stat
        except OSError as exc:
            raise CurveCsvError(source, [f"cannot be read: {exc.strerror}"]) from None
    if len(raw) > MAX_CSV_BYTES:
        raise CurveCsvError(source, [f"has more than {MAX_CSV_BYTES} bytes"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CurveCsvError(source, [f"is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})"]) \
            from None
    slip, mu, lines, problems = _parse(text)
    if len(lines) <= MAX_POINTS:
        problems += curve_problems(np.array(slip), np.array(mu), lines)
    if problems:
        raise CurveCsvError(source, problems)
    return MeasuredCurve(np.array(slip), np.array(mu), source)
