"""A serialized FMU state written by one process and restored by another (``python3 -m`` this module).

``write FMU STATE_FILE OUT_JSON``: instantiate, initialise, drive ``n1`` steps, serialize the state into
STATE_FILE, then drive ``n2`` more steps recording every Float64 output → OUT_JSON (hex floats).
``continue FMU STATE_FILE OUT_JSON``: a fresh process and instance: deserialize STATE_FILE, set it, drive
the same ``n2`` steps with the same inputs recording the outputs → OUT_JSON. The two recordings must be
bit-identical.
"""

from __future__ import annotations

import ctypes
import json
import random
import sys
from pathlib import Path

from optislip.cosim.fuzz import Runner, load_info, plausible_inputs

N1, N2 = 200, 200


def inputs(info, k: int, seed: int = 7) -> list[float]:
    """Plausible, varying inputs at step k (v_meas/omega_meas/torque-like magnitudes, all > 0)."""
    rng = random.Random(seed)
    base, scale = plausible_inputs(info, rng, 5.0, 80.0)
    return [b * (1.0 - 0.001 * k) + 0.5 * scale[i] * ((k * 7 + i) % 5) for i, b in enumerate(base)]


def drive(r: Runner, k0: int, n: int, record: bool) -> list[list[str]]:
    info = r.info
    inst = r.slots[0]
    vr_in = (ctypes.c_uint32 * max(1, len(info.real_inputs)))(*info.real_inputs)
    vr_out = (ctypes.c_uint32 * len(info.reals))(*info.reals)
    rows = []
    for k in range(k0, k0 + n):
        vals = inputs(info, k)
        if vals:
            arr = (ctypes.c_double * len(vals))(*vals)
            extra = (len(vals),) if r.v3 else ()
            st = r.call("setr", inst, vr_in, len(vals), arr, *extra)
            if st > 1:
                raise RuntimeError(f"set inputs at step {k}: status {st}")
        r.do(("do_step", 0, r.clock[0], 1e-3))
        if r.last is not None and r.last > 1:
            raise RuntimeError(f"doStep at step {k}: status {r.last}")
        if record:
            out = (ctypes.c_double * len(info.reals))()
            extra = (len(info.reals),) if r.v3 else ()
            r.call("getr", inst, vr_out, len(info.reals), out, *extra)
            rows.append([float(x).hex() for x in out])
    return rows


def main(argv: list[str]) -> int:
    mode, fmu, state_file, out_json = argv
    info = load_info(fmu)
    r = Runner(info)
    r.do(("instantiate", 0, "ok", False))
    if mode == "write":
        r.do(("enter_init", 0, 0.0, False, 0.0))
        r.do(("exit_init", 0))
        drive(r, 0, N1, record=False)
        r.do(("get_state", 0, False))
        r.do(("serialize", 0, 0, "ok"))
        if r.blob is None:
            raise RuntimeError("serialization failed")
        Path(state_file).write_bytes(r.blob)
        rows = drive(r, N1, N2, record=True)
    else:
        data = Path(state_file).read_bytes()
        buf = (ctypes.c_ubyte * len(data)).from_buffer_copy(data)
        ptr = ctypes.c_void_p()
        if r.call("deser", r.slots[0], buf, len(data), ctypes.byref(ptr)) > 1:
            raise RuntimeError("deserialize failed")
        if r.call("sets", r.slots[0], ptr) > 1:
            raise RuntimeError("setFMUState failed")
        r.clock[0] = _time_after(N1)
        rows = drive(r, N1, N2, record=True)
        r.call("frees", r.slots[0], ctypes.byref(ptr))
    Path(out_json).write_text(json.dumps(rows))
    r.cleanup()
    return 0


def _time_after(n: int) -> float:
    t = 0.0
    for _ in range(n):
        t = t + 1e-3  # exactly the clock the writer's runner accumulated
    return t


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
