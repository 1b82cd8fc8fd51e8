"""The bus layout of one master run (``Master._plan``), shared by the master's Python loop and the native kernel.

Every read output and every connected input has a slot in one array of doubles (the bus). Per instance, in
the coupling order, a :data:`Block` lists the outputs read after its step (Real ones contiguous, so a single
GetReal writes straight into the bus) and its two input groups: ``early`` (sources earlier in a Gauss-Seidel
order, set before its step from this step's values) and ``late`` (the rest).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, TypedDict

__all__ = ["InputGroup", "Block", "Plan"]


class InputGroup(TypedDict):
    """Inputs set with one call: their bus offset, variable names and (input slot, source slot) copies."""

    off: int
    vars: list[str]
    copies: list[tuple[int, int]]


# Functional form: the keys "int" and "bool" are not identifiers a class body could declare cleanly.
Block = TypedDict("Block", {
    "real": list[str],          # Real/Float64 outputs read, in bus order from real_off
    "int": list[str],           # Integer/Int32 outputs read
    "bool": list[str],          # Boolean outputs read
    "real_off": int,            # bus slot of the first Real output
    "int_slots": list[int],     # bus slots of the Integer then Boolean outputs
    "early": Optional[InputGroup],
    "late": Optional[InputGroup],
})


@dataclass(frozen=True)
class Plan:
    """The bus of one run: ``slots`` ('instance.variable' -> bus index), ``n`` bus size (>= 1), ``blocks``
    (instance name -> its :data:`Block`)."""

    slots: dict[str, int]
    n: int
    blocks: dict[str, Block]
