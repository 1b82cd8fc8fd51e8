"""``NAME=VALUE`` texts from a command line as FMU start values, checked against the FMU's parameters.

The benchmarks' ``--set`` / ``--param`` options use this one parser, so a name that is no parameter, a value that
is not a finite number, or a Boolean given as a number is refused the same way everywhere, naming the text.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

__all__ = ["parse_start_values"]


def parse_start_values(texts: Sequence[str], parameters: Mapping[str, str], *, option: str = "--set",
                       reserved: Iterable[str] = ()) -> tuple[dict[str, float | bool], list[str]]:
    """``NAME=VALUE`` texts as start values: (the values, the problems; both in the order given).

    ``parameters`` maps each settable name to its FMI type (``"Boolean"`` takes true / false, any other type a
    finite number); ``reserved`` names are parameters the caller sets itself and refuses. ``option`` names the
    command-line option in the problems."""
    reserved = set(reserved)
    allowed = sorted(n for n in parameters if n not in reserved)
    values: dict[str, float | bool] = {}
    problems = []
    for text in texts:
        name, sep, value = text.partition("=")
        if not sep:
            problems.append(f"{option} {text!r}: expected NAME=VALUE")
        elif name in reserved or name not in parameters:
            problems.append(f"{option} {text!r}: {name!r} is not a parameter the bench leaves to you (expected one of "
                            f"{', '.join(allowed)})")
        elif parameters[name] == "Boolean":
            if value.lower() not in ("true", "false"):
                problems.append(f"{option} {text!r}: {name} is a Boolean: expected true or false")
            else:
                values[name] = value.lower() == "true"
        else:
            try:
                number = float(value)
            except ValueError:
                number = math.nan
            if not math.isfinite(number):
                problems.append(f"{option} {text!r}: expected a finite number for {name}")
            else:
                values[name] = number
    return values, problems
