"""Structured corruption of a serialized FMU state: every field, extreme values, then keep simulating.

The FMU is driven for a while (plausible inputs, 1 ms steps), its state is serialized, and then for each
aligned word of the state body one corrupted copy is made: 32-bit words holding small integers now
(indices, counters, flags — the fields that address memory) get ``2**31-1``, ``-2**31``, ``-1``,
``65536``; every other ``stride``-th 32-bit word too; 64-bit words get NaN, ±Inf and ±1e308. Each copy is
deserialized, set, and driven for 20 more steps in a forked child: the FMU must either reject the state
(Error status) or keep running; a child killed by a signal is a crash (an out-of-bounds access).

CLI: ``python3 -m optislip.cosim.state_corruption FMU [--stride N]`` → one JSON line
``{"words": n, "cases": n, "crashes": [[offset, pattern, signal], ...], "state_bytes": n}``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import struct
import sys

from optislip.cosim.fuzz import HEADER_BYTES, Runner, load_info

INT_PATTERNS = (2**31 - 1, -(2**31), -1, 1 << 16)
DOUBLE_PATTERNS = (math.nan, math.inf, -math.inf, 1e308, -1e308)


def _drive(r: Runner, n: int) -> None:
    r.do(("drive", 0, n, 12345))


def corrupt_all(fmu: str, stride: int = 16) -> dict:
    info = load_info(fmu)
    r = Runner(info)
    for op in (("instantiate", 0, "ok", False), ("enter_init", 0, 0.0, False, 0.0), ("exit_init", 0)):
        r.do(op)
    _drive(r, 30)
    r.do(("get_state", 0, False))
    r.do(("serialize", 0, 0, "ok"))
    if r.blob is None:
        raise RuntimeError(f"{fmu}: could not serialize a state after driving it")
    blob0 = r.blob
    inst = r.slots[0]
    cases: list[tuple[int, bytes, str]] = []
    for q in range(HEADER_BYTES, len(blob0) - 3, 4):
        word = struct.unpack_from("<i", blob0, q)[0]
        if 0 < word < 4096 or (q // 4) % stride == 0:
            for p in INT_PATTERNS:
                cases.append((q, struct.pack("<i", p), hex(p & 0xFFFFFFFF)))
    for q in range(HEADER_BYTES, len(blob0) - 7, 8):
        if (q // 8) % max(1, stride // 4) == 0:
            for p in DOUBLE_PATTERNS:
                cases.append((q, struct.pack("<d", p), repr(p)))
    crashes = []
    for q, patch, label in cases:
        b = bytearray(blob0)
        b[q:q + len(patch)] = patch
        pid = os.fork()
        if pid == 0:  # the child: restore the corrupted state and keep simulating
            try:
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, 2)
                buf = (ctypes.c_ubyte * len(b)).from_buffer_copy(bytes(b))
                ptr = ctypes.c_void_p()
                if r.call("deser", inst, buf, len(b), ctypes.byref(ptr)) < 3 and r.call("sets", inst, ptr) < 3:
                    r.clock[0] = r.blob_time
                    _drive(r, 20)
            finally:
                os._exit(0)
        _, status = os.waitpid(pid, 0)
        if os.WIFSIGNALED(status):
            crashes.append([q, label, os.WTERMSIG(status)])
        elif os.WEXITSTATUS(status) != 0:
            crashes.append([q, label, f"exit {os.WEXITSTATUS(status)}"])
    return {"state_bytes": len(blob0), "cases": len(cases), "crashes": crashes}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("fmu")
    ap.add_argument("--stride", type=int, default=16)
    args = ap.parse_args(argv)
    print(json.dumps(corrupt_all(args.fmu, args.stride)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
