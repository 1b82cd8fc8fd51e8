"""Call-sequence fuzzing of a co-simulation FMU (FMI 2.0 or 3.0) through raw ctypes calls to its binary.

A *sequence* is a list of operations chosen from a seed (``Generator``, steered by the statuses the
FMU returns, so a seed always gives the same sequence of the deterministic FMU): instantiate
(valid or wrong token, empty name), setup / enter / exit initialisation, set and get with valid, wrongly
typed and unknown value references and values (NaN, ±Inf, huge, negative, subnormal), doStep with exact,
round-off, mismatched, zero, negative, huge, NaN steps, reset, terminate, free, setDebugLogging with bad
categories (including printf conversions), get / set / free FMU state, serialize, and deserialize of
valid, truncated, extended, random and bit-flipped bytes; two instance slots, so calls after free go to
a NULL instance and states cross instances. ``execute`` runs one sequence in this process and checks:

- every call returns a valid status (0..4 for fmi2Status / fmi3Status);
- deserializing truncated, extended or random bytes, or bytes whose header (magic, version, size, model
  hash) is bit-flipped, returns Error (never OK) — the size, magic and version checks;
- FMI 2 log messages are safe printf formats (every '%' doubled: the logger treats them as formats);
- no single call takes longer than ``SLOW_CALL_S`` (a hang).

Crashes are caught by running sequences in child processes (``run_campaign``): a child runs a chunk of
seeds (announcing each on stderr) and prints a JSON summary; if it dies (signal, abort) or times out, the
seed it had started last is rerun alone with tracing on, which prints the crashing sequence (every
operation up to the crash), and the rest of the chunk is run again around it.

CLI (the child): ``python3 -m optislip.cosim.fuzz --fmu PATH --seeds A:B --calls N`` → one JSON line.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import random
import re
import struct
import subprocess
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SLOW_CALL_S = 5.0
FLOATS = [0.0, -0.0, 1.0, -1.0, 0.5, 3.0, 80.0, 1e-3, 1e4, 1e-300, 5e-324, 1e300, -1e300, 1.7976931348623157e308,
          math.nan, math.inf, -math.inf]
INTS = [0, 1, -1, 2, 3, 8, 9, 100, 2**31 - 1, -(2**31)]
BOOLS2 = [0, 1, 2, -1, 255]  # fmi2Boolean is an int
STEPS = [1e-3, 1e-3, 1e-3, 2e-3, 1e-2, 0.1, 1.0, 0.0, -1e-3, -1.0, 1e-300, 5e-324, 1e300, math.nan, math.inf,
         -math.inf]
BAD_VRS = [0, 9999, 2**32 - 1, 12345678]
CATEGORIES = [b"logEvents", b"logStatusWarning", b"logStatusError", b"logAll", b"unknown",
              b"%s%s%s%s%s%s%s%s%s%s%s%s%s%s%s%s", b"%n%n%n%n", b"%999999999s", b""]
HEADER_BYTES = 16  # magic, version, size, model hash (framework.h FmuCore)


# --------------------------------------------------------------------------------------------------------
# The FMU under test


@dataclass
class FMUInfo:
    path: str
    version: int
    identifier: str
    token: str
    so: str  # extracted shared library
    resource_uri: str
    reals: list[int] = field(default_factory=list)
    ints: list[int] = field(default_factory=list)
    bools: list[int] = field(default_factory=list)
    inputs: list[int] = field(default_factory=list)  # settable reals (inputs and tunable parameters)
    real_inputs: list[int] = field(default_factory=list)  # Float64 inputs only
    real_input_starts: list[float] = field(default_factory=list)  # their declared start values


def plausible_inputs(info: FMUInfo, rng: random.Random, lo: float, hi: float) -> tuple[list[float], list[float]]:
    """(base values, variation scales) of the Float64 inputs for a plausible drive: within 10 % of the declared
    start where it is non-zero (friction coefficients must keep a non-negative curve, which the plant checks),
    else uniform in [lo, hi]; the scale (1 % of the start, else 1) sizes any additive variation."""
    base, scale = [], []
    for start in info.real_input_starts:
        u = rng.uniform(lo, hi)  # one draw per input, whatever the kind
        nonzero = start != 0.0
        base.append(start * (0.9 + 0.2 * (u - lo) / (hi - lo)) if nonzero else u)
        scale.append(0.01 * abs(start) if nonzero else 1.0)
    return base, scale


def load_info(fmu: str | Path, workdir: str | Path | None = None) -> FMUInfo:
    """Read the model description and extract the FMU (into ``workdir`` or a temporary folder)."""
    from fmpy import read_model_description

    fmu = str(fmu)
    md = read_model_description(fmu)
    version = 3 if md.fmiVersion.startswith("3") else 2
    dest = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="fuzz-"))
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(dest)
    ident = md.coSimulation.modelIdentifier
    plat = "linux64" if version == 2 else "x86_64-linux"
    so = dest / "binaries" / plat / f"{ident}.so"
    info = FMUInfo(fmu, version, ident, md.guid if version == 2 else md.instantiationToken, str(so),
                   (dest / "resources").as_uri() + "/")
    for v in md.modelVariables:
        if v.type in ("Real", "Float64"):
            info.reals.append(v.valueReference)
            if v.causality in ("input", "parameter"):
                info.inputs.append(v.valueReference)
            if v.causality == "input":
                info.real_inputs.append(v.valueReference)
                info.real_input_starts.append(float(v.start) if v.start is not None else 0.0)
        elif v.type in ("Integer", "Int32", "Enumeration"):
            info.ints.append(v.valueReference)
        elif v.type == "Boolean":
            info.bools.append(v.valueReference)
    return info


# --------------------------------------------------------------------------------------------------------
# Generation


class Generator:
    """The operations of sequence ``seed``, chosen with feedback from the statuses the FMU returned (the
    FMU is deterministic, so a seed always gives the same sequence; ``Runner.trace`` records it)."""

    def __init__(self, seed: int, info: FMUInfo, clock: list[float] | None = None) -> None:
        self.rng = random.Random(seed * 1_000_003 + info.version)
        self.info = info
        self.phase = ["none", "none"]  # what each slot is in, from the statuses seen
        self.t = clock if clock is not None else [0.0, 0.0]  # each slot's FMU time (kept by the Runner)

    def _vrs(self, kind: str) -> list[int]:
        rng, info = self.rng, self.info
        pool = {"real": info.reals, "int": info.ints, "bool": info.bools}[kind]
        out = []
        for _ in range(rng.choice([0, 1, 1, 2, 3, 5])):
            r = rng.random()
            if r < 0.8 and pool:
                out.append(rng.choice(pool))
            elif r < 0.9:
                other = info.reals + info.ints + info.bools
                out.append(rng.choice(other) if other else 0)
            else:
                out.append(rng.choice(BAD_VRS))
        return out

    def _value(self, kind: str) -> Any:
        rng = self.rng
        if kind == "real":
            r = rng.random()
            return rng.choice(FLOATS) if r < 0.4 else rng.uniform(-1e3, 1e3) if r < 0.6 else rng.uniform(0, 2)
        if kind == "int":
            return rng.choice(INTS) if rng.random() < 0.6 else rng.randint(-2, 9)
        return rng.choice(BOOLS2)

    def next(self) -> tuple:  # noqa: C901 - one branch per operation
        rng, info = self.rng, self.info
        s = rng.choice([0, 0, 0, 1])
        ph = self.phase[s]
        r = rng.random()
        if ph == "none" and r < 0.8:
            return ("instantiate", s, rng.choices(["ok", "ok", "ok", "ok", "token", "name"], k=1)[0],
                    rng.random() < 0.3)
        if ph == "error" and r < 0.6:
            return ("reset", s) if rng.random() < 0.8 else ("free", s)
        if ph in ("unknown", "step") and r < 0.15:
            # a stretch of plausible driving: inputs in (1, 100), steps of 1 ms (reaches the model's depth)
            return ("drive", s, rng.randint(1, 30), rng.randrange(1 << 30))
        if ph == "unknown" and r < 0.5:
            return ("do_step", s, self.t[s], rng.choice(STEPS[:5]))
        if ph == "instantiated" and r < 0.6:
            start = 0.0 if rng.random() < 0.85 else rng.choice(FLOATS)
            return ("enter_init", s, start, rng.random() < 0.2, rng.choice([10.0, 1e300, -1.0, math.nan, 0.5]))
        if ph == "init" and r < 0.5:
            return ("exit_init", s)
        if ph == "step" and r < 0.45:
            tc = self.t[s]
            tv = rng.random()
            t_arg = tc if tv < 0.85 else tc * (1 + 1e-12) if tv < 0.9 else rng.choice([tc + 1.0, tc - 1e-3, math.nan,
                                                                                         -1.0])
            return ("do_step", s, t_arg, rng.choice(STEPS))
        kind = rng.choice(["real", "real", "int", "bool"])
        op = rng.choices(
            ["set", "get", "get_state", "set_state", "free_state", "serialize", "deserialize", "reset", "terminate",
             "free", "debug", "do_step", "exit_init", "enter_init", "null_array", "status", "enter_step_mode"],
            weights=[22, 18, 5, 4, 3, 5, 8, 2, 1.5, 1, 2, 6, 1, 1, 1, 1, 1], k=1)[0]
        if op == "set":
            v = self._vrs(kind)
            if kind == "real" and info.inputs and rng.random() < 0.5:
                v = [rng.choice(info.inputs) for _ in range(rng.randint(1, 3))]
            return ("set", s, kind, v, [self._value(kind) for _ in v])
        if op == "get":
            return ("get", s, kind, self._vrs(kind))
        if op == "get_state":
            return ("get_state", s, rng.random() < 0.3)
        if op in ("set_state", "free_state"):
            return (op, s, rng.randint(0, 3))
        if op == "serialize":
            return ("serialize", s, rng.randint(0, 3), rng.choice(["ok", "ok", "small", "large", "zero"]))
        if op == "deserialize":
            mut = rng.choice(["valid", "valid", "truncated", "extended", "random", "random_len", "flip_header",
                              "flip_body", "flip_body", "empty", "zeros", "poke32", "poke32", "poke64"])
            return ("deserialize", s, mut, rng.randrange(1 << 30), rng.random() < 0.7)
        if op == "debug":
            return ("debug", s, rng.random() < 0.5, rng.sample(range(len(CATEGORIES)), rng.randint(0, 3)))
        if op == "do_step":
            return ("do_step", s, self.t[s] if rng.random() < 0.5 else rng.choice(FLOATS), rng.choice(STEPS))
        if op == "enter_init":
            return ("enter_init", s, 0.0, False, 0.0)
        if op == "null_array":
            return ("null_array", s, kind, rng.choice(["get", "set"]), rng.randint(1, 3))
        return (op, s)

    def feedback(self, op: tuple, status: int | None, ok_instance: bool) -> None:
        """Update the slot's phase from the outcome of ``op``."""
        name, s = op[0], op[1]
        good = status is not None and status < 3
        if name == "instantiate":
            if ok_instance:
                self.phase[s] = "instantiated"
        elif name == "free":
            self.phase[s] = "none"
        elif status is not None and status >= 3 and self.phase[s] != "none":
            self.phase[s] = "error"
        elif name == "reset" and good:
            self.phase[s] = "instantiated"
        elif name == "enter_init" and good:
            self.phase[s] = "init"
        elif name == "exit_init" and good:
            self.phase[s] = "step"
        elif name == "terminate" and good:
            self.phase[s] = "terminated"
        elif name in ("set_state", "deserialize") and good:
            self.phase[s] = "unknown"  # a restored state may be in any mode


# --------------------------------------------------------------------------------------------------------
# Execution


class Violation(AssertionError):
    """A checked property failed (the message names the operation)."""


_SAFE_FMT = re.compile(r"%%")


class Runner:
    """Executes operations on one loaded binary; counts calls; collects violations."""

    def __init__(self, info: FMUInfo) -> None:
        self.info = info
        self.lib = ctypes.CDLL(info.so)
        self.v3 = info.version == 3
        self.calls = 0
        self.statuses: dict[int, int] = {}
        self.violations: list[str] = []
        self.slots: list[Any] = [None, None]
        self.states: list[Any] = [None, None, None, None]  # live FMU state pointers
        self.blob: bytes | None = None  # last serialized state
        self.messages = 0
        self.last: int | None = None
        self.clock = [0.0, 0.0]  # each slot's FMU time as the FMU should see it
        self.state_time: dict[int, float] = {}  # FMU state pointer -> its time
        self.blob_time = 0.0
        self._declare()

    # ---- ctypes declarations ----
    def _fn(self, name: str, restype: Any, *argtypes: Any) -> Any:
        f = getattr(self.lib, name)
        f.restype = restype
        f.argtypes = list(argtypes)
        return f

    def _declare(self) -> None:
        P, I, D, S, B = ctypes.c_void_p, ctypes.c_int, ctypes.c_double, ctypes.c_size_t, ctypes.c_char_p
        U = ctypes.POINTER(ctypes.c_uint32)
        if not self.v3:
            self.LOGGER = ctypes.CFUNCTYPE(None, P, B, I, B, B)
            self.ALLOC = ctypes.CFUNCTYPE(P, S, S)
            self.FREE = ctypes.CFUNCTYPE(None, P)

            class Callbacks(ctypes.Structure):
                _fields_ = [("logger", self.LOGGER), ("allocateMemory", self.ALLOC), ("freeMemory", self.FREE),
                            ("stepFinished", P), ("componentEnvironment", P)]

            self.Callbacks = Callbacks
            libc = ctypes.CDLL(None)
            libc.calloc.restype, libc.calloc.argtypes = P, [S, S]
            libc.free.restype, libc.free.argtypes = None, [P]
            self._calloc = self.ALLOC(lambda n, s: libc.calloc(n, s))
            self._free = self.FREE(lambda p: libc.free(p))
            self._logger = self.LOGGER(self._log2)
            self.cb = Callbacks(self._logger, self._calloc, self._free, None, None)
            f = self._fn
            self.f = {
                "inst": f("fmi2Instantiate", P, B, I, B, B, ctypes.POINTER(Callbacks), I, I),
                "free": f("fmi2FreeInstance", None, P),
                "setup": f("fmi2SetupExperiment", I, P, I, D, D, I, D),
                "enter": f("fmi2EnterInitializationMode", I, P),
                "exit": f("fmi2ExitInitializationMode", I, P),
                "term": f("fmi2Terminate", I, P),
                "reset": f("fmi2Reset", I, P),
                "getr": f("fmi2GetReal", I, P, U, S, P), "geti": f("fmi2GetInteger", I, P, U, S, P),
                "getb": f("fmi2GetBoolean", I, P, U, S, P),
                "setr": f("fmi2SetReal", I, P, U, S, P), "seti": f("fmi2SetInteger", I, P, U, S, P),
                "setb": f("fmi2SetBoolean", I, P, U, S, P),
                "step": f("fmi2DoStep", I, P, D, D, I),
                "gets": f("fmi2GetFMUstate", I, P, ctypes.POINTER(P)),
                "sets": f("fmi2SetFMUstate", I, P, P),
                "frees": f("fmi2FreeFMUstate", I, P, ctypes.POINTER(P)),
                "size": f("fmi2SerializedFMUstateSize", I, P, P, ctypes.POINTER(S)),
                "ser": f("fmi2SerializeFMUstate", I, P, P, P, S),
                "deser": f("fmi2DeSerializeFMUstate", I, P, P, S, ctypes.POINTER(P)),
                "debug": f("fmi2SetDebugLogging", I, P, I, S, ctypes.POINTER(B)),
                "status": f("fmi2GetRealStatus", I, P, I, ctypes.POINTER(D)),
            }
        else:
            self.LOG3 = ctypes.CFUNCTYPE(None, P, I, B, B)
            self._logger = self.LOG3(self._log3)
            f = self._fn
            BP = ctypes.POINTER(ctypes.c_bool)
            self.f = {
                "inst": f("fmi3InstantiateCoSimulation", P, B, B, B, ctypes.c_bool, ctypes.c_bool, ctypes.c_bool,
                          ctypes.c_bool, U, S, P, self.LOG3, P),
                "free": f("fmi3FreeInstance", None, P),
                "enter": f("fmi3EnterInitializationMode", I, P, ctypes.c_bool, D, D, ctypes.c_bool, D),
                "exit": f("fmi3ExitInitializationMode", I, P),
                "term": f("fmi3Terminate", I, P),
                "reset": f("fmi3Reset", I, P),
                "getr": f("fmi3GetFloat64", I, P, U, S, P, S), "geti": f("fmi3GetInt32", I, P, U, S, P, S),
                "getb": f("fmi3GetBoolean", I, P, U, S, P, S),
                "setr": f("fmi3SetFloat64", I, P, U, S, P, S), "seti": f("fmi3SetInt32", I, P, U, S, P, S),
                "setb": f("fmi3SetBoolean", I, P, U, S, P, S),
                "step": f("fmi3DoStep", I, P, D, D, ctypes.c_bool, BP, BP, BP, ctypes.POINTER(D)),
                "gets": f("fmi3GetFMUState", I, P, ctypes.POINTER(P)),
                "sets": f("fmi3SetFMUState", I, P, P),
                "frees": f("fmi3FreeFMUState", I, P, ctypes.POINTER(P)),
                "size": f("fmi3SerializedFMUStateSize", I, P, P, ctypes.POINTER(S)),
                "ser": f("fmi3SerializeFMUState", I, P, P, P, S),
                "deser": f("fmi3DeserializeFMUState", I, P, P, S, ctypes.POINTER(P)),
                "debug": f("fmi3SetDebugLogging", I, P, ctypes.c_bool, S, ctypes.POINTER(B)),
                "stepmode": f("fmi3EnterStepMode", I, P),
            }

    # ---- logging checks ----
    def _log2(self, env: Any, name: bytes, status: int, category: bytes, message: bytes) -> None:
        self.messages += 1
        text = (message or b"").decode("latin-1")
        if "%" in _SAFE_FMT.sub("", text):
            self.violations.append(f"FMI 2 log message is not a safe printf format (unescaped '%'): {text[:120]!r}")

    def _log3(self, env: Any, status: int, category: bytes, message: bytes) -> None:
        self.messages += 1

    # ---- calling ----
    def call(self, key: str, *args: Any) -> int:
        self.calls += 1
        t0 = time.perf_counter()
        st = self.f[key](*args)
        dt = time.perf_counter() - t0
        if dt > SLOW_CALL_S:
            self.violations.append(f"{key} took {dt:.1f} s (> {SLOW_CALL_S} s): a hang")
        if st is not None and key != "inst":
            if not 0 <= st <= 4:
                self.violations.append(f"{key} returned status {st}, not an fmiStatus")
            self.statuses[st] = self.statuses.get(st, 0) + 1
            self.last = st
        return st

    def _arr(self, kind: str, values: list[Any] | int):
        if kind == "real":
            typ = ctypes.c_double
        elif kind == "int":
            typ = ctypes.c_int32 if self.v3 else ctypes.c_int
        else:
            typ = ctypes.c_bool if self.v3 else ctypes.c_int
        if isinstance(values, int):
            return (typ * max(1, values))()
        if kind == "bool" and self.v3:
            values = [bool(v) for v in values]
        return (typ * max(1, len(values)))(*values)

    def run(self, seed: int, n_calls: int, trace: Any = None) -> list[tuple]:
        """Run sequence ``seed`` until ``n_calls`` calls; → its operations (each also sent to ``trace``)."""
        gen = Generator(seed, self.info, self.clock)
        ops: list[tuple] = []
        start = self.calls
        while self.calls - start < n_calls:
            op = gen.next()
            ops.append(op)
            if trace is not None:
                print(f"  {len(ops) - 1:3d} {op!r}", file=trace, flush=True)
            n_before = len(self.violations)
            self.last = None
            self.do(op)
            gen.feedback(op, self.last, bool(self.slots[op[1]]))
            if len(self.violations) > n_before:
                self.violations[n_before:] = [f"op {len(ops) - 1} {op!r}: {v}" for v in self.violations[n_before:]]
            if len(ops) > 20 * n_calls:
                break
        self.cleanup()
        return ops

    def cleanup(self) -> None:
        for j, st in enumerate(self.states):
            if st is not None:
                inst = next((x for x in self.slots if x), None)
                if inst is not None:
                    ptr = ctypes.c_void_p(st)
                    self.call("frees", inst, ctypes.byref(ptr))
                self.states[j] = None
        for s, inst in enumerate(self.slots):
            if inst:
                self.call("free", inst)
                self.slots[s] = None

    def do(self, op: tuple) -> None:  # noqa: C901 - one branch per operation
        name, s = op[0], op[1]
        inst = self.slots[s]
        if name == "instantiate":
            _, _, variant, logging_on = op
            if inst:
                return  # keep one live instance per slot (freeing is its own operation)
            token = self.info.token.encode() if variant != "token" else b"{00000000-0000-0000-0000-000000000000}"
            nm = b"fuzz%d" % s if variant != "name" else b""
            if self.v3:
                h = self.call("inst", nm, token, self.info.resource_uri.encode(), False, logging_on, False, False,
                              None, 0, None, self._logger, None)
            else:
                h = self.call("inst", nm, 1, token, self.info.resource_uri.encode(), ctypes.byref(self.cb), 0,
                              int(logging_on))
            if variant != "ok" and h:
                self.violations.append(f"instantiate with a bad {variant} returned an instance")
            self.slots[s] = h or None
            self.clock[s] = 0.0
        elif name == "enter_init":
            _, _, start, stop_def, stop = op
            if self.v3:
                st = self.call("enter", inst, False, 0.0, start, stop_def, stop)
            else:
                st = self.call("setup", inst, 0, 0.0, start, int(stop_def), stop)
                if st < 3:
                    st = self.call("enter", inst)
            if st < 3:
                self.clock[s] = start
        elif name == "exit_init":
            self.call("exit", inst)
        elif name == "do_step":
            _, _, t, h = op
            if self.v3:
                b1, b2, b3, d = ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double()
                st = self.call("step", inst, t, h, True, ctypes.byref(b1), ctypes.byref(b2), ctypes.byref(b3),
                               ctypes.byref(d))
            else:
                st = self.call("step", inst, t, h, 1)
            if st < 3:
                self.clock[s] = t + h
        elif name in ("set", "get"):
            _, _, kind, vr_list = op[:4]
            vr = (ctypes.c_uint32 * max(1, len(vr_list)))(*vr_list)
            key = ("set" if name == "set" else "get") + {"real": "r", "int": "i", "bool": "b"}[kind]
            buf = self._arr(kind, op[4]) if name == "set" else self._arr(kind, len(vr_list))
            extra = (len(vr_list),) if self.v3 else ()
            self.call(key, inst, vr, len(vr_list), buf, *extra)
        elif name == "null_array":
            _, _, kind, which, n = op
            key = ("set" if which == "set" else "get") + {"real": "r", "int": "i", "bool": "b"}[kind]
            vr = (ctypes.c_uint32 * n)(*([self.info.reals[0]] * n if self.info.reals else [0] * n))
            extra = (n,) if self.v3 else ()
            st = self.call(key, inst, vr, n, None, *extra)
            if st is not None and st < 3:
                self.violations.append(f"{key} with a NULL value array and n = {n} returned {st}, expected Error")
        elif name == "get_state":
            _, _, reuse = op
            j = next((k for k, x in enumerate(self.states) if x is None), None)
            if reuse:
                j = next((k for k, x in enumerate(self.states) if x is not None), j)
            if j is None:
                return
            ptr = ctypes.c_void_p(self.states[j])
            if self.call("gets", inst, ctypes.byref(ptr)) < 3 and ptr.value:
                self.state_time[ptr.value] = self.clock[s]
            self.states[j] = ptr.value
        elif name == "set_state":
            st = self.states[op[2]]
            if st is None and inst is not None and op[2] % 2:
                return  # NULL states are tried half the time
            if self.call("sets", inst, st) < 3:
                self.clock[s] = self.state_time.get(st, self.clock[s])
        elif name == "free_state":
            j = op[2]
            ptr = ctypes.c_void_p(self.states[j])
            owner = inst
            if owner is None and self.states[j] is not None:
                return  # a live state needs a live instance to free it (cleanup does)
            self.call("frees", owner, ctypes.byref(ptr))
            if owner is not None:
                self.states[j] = ptr.value
        elif name == "serialize":
            _, _, j, how = op
            st = self.states[j]
            size = ctypes.c_size_t(0)
            r = self.call("size", inst, st, ctypes.byref(size))
            if r is None or r >= 3 or st is None or inst is None:
                return
            n = size.value
            if n > 1 << 24:
                self.violations.append(f"serialized state size {n} bytes is absurd")
                return
            alloc = {"ok": n, "small": max(0, n - 8), "large": n + 8, "zero": 0}[how]
            buf = (ctypes.c_ubyte * max(1, alloc))()
            r = self.call("ser", inst, st, buf, alloc)
            if how != "ok" and r is not None and r < 3:
                self.violations.append(f"serialize into {alloc} bytes (state is {n}) returned {r}, expected Error")
            if how == "ok" and r is not None and r < 3:
                self.blob = bytes(buf)[:n]
                self.blob_time = self.state_time.get(st, 0.0)
        elif name == "deserialize":
            _, _, mut, rseed, then_set = op
            rng = random.Random(rseed)
            base = self.blob
            if base is None:
                base = bytes(rng.randrange(256) for _ in range(rng.choice([0, 16, 64, 512])))
                mut = "random_len" if mut not in ("empty",) else mut
            if mut == "valid":
                data = base
            elif mut == "truncated":
                data = base[: rng.randrange(len(base))] if base else b""
            elif mut == "extended":
                data = base + bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
            elif mut == "random":
                data = bytes(rng.randrange(256) for _ in range(len(base)))
            elif mut == "random_len":
                data = bytes(rng.randrange(256) for _ in range(rng.randint(1, 4096)))
            elif mut == "flip_header":
                b = bytearray(base)
                if b:
                    pos = rng.randrange(min(HEADER_BYTES, len(b)))
                    b[pos] ^= 1 << rng.randrange(8)
                data = bytes(b)
            elif mut == "flip_body":
                b = bytearray(base)
                for _ in range(rng.randint(1, 8)):
                    if len(b) > HEADER_BYTES:
                        pos = rng.randrange(HEADER_BYTES, len(b))
                        b[pos] = rng.randrange(256) if rng.random() < 0.5 else b[pos] ^ (1 << rng.randrange(8))
                data = bytes(b)
            elif mut == "poke32":  # one aligned int32 field set to an extreme value (indices, counters)
                b = bytearray(base)
                if len(b) >= HEADER_BYTES + 4:
                    # mostly fields that hold small integers now (indices, counters, flags: the fields
                    # that address memory), else any aligned word
                    small = [q for q in range(HEADER_BYTES, len(b) - 3, 4)
                             if 0 < struct.unpack_from("<i", b, q)[0] < 4096]
                    pos = rng.choice(small) if small and rng.random() < 0.8 else (
                        HEADER_BYTES + 4 * rng.randrange((len(b) - HEADER_BYTES) // 4))
                    b[pos:pos + 4] = struct.pack("<i", rng.choice([2**31 - 1, -(2**31), -1, 1 << 16, 513]))
                data = bytes(b)
            elif mut == "poke64":  # one aligned double field set to NaN, Inf or a huge value
                b = bytearray(base)
                if len(b) >= HEADER_BYTES + 8:
                    pos = HEADER_BYTES + 8 * rng.randrange((len(b) - HEADER_BYTES) // 8)
                    b[pos:pos + 8] = struct.pack("<d", rng.choice([math.nan, math.inf, -math.inf, 1e308, -1e308]))
                data = bytes(b)
            elif mut == "zeros":
                data = bytes(len(base))
            else:
                data = b""
            buf = (ctypes.c_ubyte * max(1, len(data))).from_buffer_copy(data or b"\0")
            j = next((k for k, x in enumerate(self.states) if x is None), 0)
            ptr = ctypes.c_void_p(self.states[j])
            r = self.call("deser", inst, buf, len(data), ctypes.byref(ptr))
            if inst is not None:
                self.states[j] = ptr.value
                if r is not None and r < 3 and ptr.value:
                    self.state_time[ptr.value] = self.blob_time
            must_fail = mut in ("truncated", "extended", "random_len", "flip_header", "empty", "zeros") or (
                mut == "random" and data[:HEADER_BYTES] != base[:HEADER_BYTES])
            if must_fail and self.blob is not None and r is not None and r < 3 and data != self.blob:
                self.violations.append(f"deserialize of {mut} bytes ({len(data)} B) returned {r}, expected Error")
            if then_set and r is not None and r < 3:
                if self.call("sets", inst, self.states[j]) < 3:
                    self.clock[s] = self.blob_time
        elif name == "reset":
            if self.call("reset", inst) < 3:
                self.clock[s] = 0.0
        elif name == "terminate":
            self.call("term", inst)
        elif name == "free":
            if inst is not None:
                # states belong to the importer in our framework (calloc'd); free them while an instance lives
                for j, st in enumerate(self.states):
                    if st is not None and not any(x for k, x in enumerate(self.slots) if k != s and x):
                        ptr = ctypes.c_void_p(st)
                        self.call("frees", inst, ctypes.byref(ptr))
                        self.states[j] = None
                self.call("free", inst)
                self.slots[s] = None
        elif name == "debug":
            _, _, on, cats = op
            arr = (ctypes.c_char_p * max(1, len(cats)))(*[CATEGORIES[c] for c in cats])
            if self.v3:
                self.call("debug", inst, on, len(cats), arr)
            else:
                self.call("debug", inst, int(on), len(cats), arr)
        elif name == "drive":
            _, _, n, rseed = op
            rng = random.Random(rseed)
            vr = (ctypes.c_uint32 * max(1, len(self.info.real_inputs)))(*self.info.real_inputs)
            nin = len(self.info.real_inputs)
            base, _ = plausible_inputs(self.info, rng, 1.0, 100.0)
            for k in range(n):
                vals = (ctypes.c_double * max(1, nin))(*[b * (1 - 0.002 * k) for b in base])
                extra = (nin,) if self.v3 else ()
                if nin and self.call("setr", inst, vr, nin, vals, *extra) >= 3:
                    return
                if self.do(("do_step", s, self.clock[s], 1e-3)) is False:
                    return
                if self.last is not None and self.last >= 3:
                    return
        elif name == "status":
            if not self.v3:
                d = ctypes.c_double()
                self.call("status", inst, 2, ctypes.byref(d))  # fmi2LastSuccessfulTime
        elif name == "enter_step_mode":
            if self.v3:
                self.call("stepmode", inst)


def execute(info: FMUInfo, seed: int, n_calls: int, trace: Any = None) -> Runner:
    """Run sequence ``seed`` in this process; → the runner (calls, statuses, violations, ``ops``)."""
    r = Runner(info)
    r.ops = r.run(seed, n_calls, trace)
    return r


# --------------------------------------------------------------------------------------------------------
# Child processes


def _child_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fmu", required=True)
    ap.add_argument("--seeds", required=True, help="A:B (half-open) or a comma list")
    ap.add_argument("--calls", type=int, default=60)
    ap.add_argument("--trace", action="store_true", help="print every operation to stderr before it runs")
    args = ap.parse_args(argv)
    if ":" in args.seeds:
        a, b = (int(x) for x in args.seeds.split(":"))
        seeds = list(range(a, b))
    else:
        seeds = [int(x) for x in args.seeds.split(",") if x]
    info = load_info(args.fmu)
    out = {"sequences": 0, "calls": 0, "statuses": {}, "violations": [], "messages": 0}
    for seed in seeds:
        print(f"SEED {seed}", file=sys.stderr, flush=True)  # the last seed started, if this child dies
        r = execute(info, seed, args.calls, sys.stderr if args.trace else None)
        out["sequences"] += 1
        out["calls"] += r.calls
        out["messages"] += r.messages
        for k, v in r.statuses.items():
            out["statuses"][str(k)] = out["statuses"].get(str(k), 0) + v
        out["violations"] += [{"seed": seed, "what": v} for v in r.violations[:5]]
    print(json.dumps(out))
    return 0


@dataclass
class CampaignResult:
    fmu: str
    sequences: int = 0
    calls: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    crashes: list[dict] = field(default_factory=list)  # {"seed", "returncode", "sequence"}
    hangs: list[dict] = field(default_factory=list)
    violations: list[dict] = field(default_factory=list)
    wall_s: float = 0.0


def _spawn(fmu: str, seeds: str, calls: int, timeout: float, trace: bool = False) -> tuple[int | None, str, str]:
    # the child is this module of the installed package: no PYTHONPATH or working directory needed
    try:
        p = subprocess.run([sys.executable, "-m", "optislip.cosim.fuzz", "--fmu", fmu, "--seeds", seeds,
                            "--calls", str(calls)] + (["--trace"] if trace else []), capture_output=True, text=True,
                           timeout=timeout)
        return p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        return None, exc.stdout or "", exc.stderr or ""


def run_campaign(fmu: str | Path, seeds: range, calls: int = 60, chunk: int = 200, timeout: float = 120.0,
                 jobs: int = 1) -> CampaignResult:
    """Fuzz ``fmu`` with the sequences of ``seeds`` in child processes (``jobs`` at a time)."""
    from concurrent.futures import ThreadPoolExecutor

    fmu = str(fmu)
    res = CampaignResult(fmu)
    t0 = time.perf_counter()
    chunks = [range(a, min(a + chunk, seeds.stop)) for a in range(seeds.start, seeds.stop, chunk)]

    def one(rg: range) -> tuple[range, tuple]:
        return rg, _spawn(fmu, f"{rg.start}:{rg.stop}", calls, timeout)

    def settle(rg: range, rc: int | None, out: str, err: str) -> None:
        """Account for one child's chunk; if it died or hung, the seed it had started last is the culprit:
        rerun that seed traced (its sequence), the seeds before it and after it in new children."""
        while True:
            if rc == 0:
                _merge(res, json.loads(out.strip().splitlines()[-1]))
                return
            started = [int(line.split()[1]) for line in (err or "").splitlines() if line.startswith("SEED ")]
            bad = started[-1] if started else rg.start
            rc1, _, err1 = _spawn(fmu, str(bad), calls, timeout, trace=True)
            lines = (err1 or "").splitlines()
            entry = {"seed": bad, "returncode": rc1 if rc1 != 0 else rc,
                     "sequence": "\n".join(line for line in lines if line.startswith("  "))[-20000:],
                     "stderr": "\n".join(line for line in lines if not line.startswith(("  ", "SEED")))[-2000:]}
            (res.hangs if entry["returncode"] is None else res.crashes).append(entry)
            res.sequences += 1
            if bad > rg.start:  # the seeds that ran before the culprit: their statistics were lost
                before = range(rg.start, bad)
                settle(before, *_spawn(fmu, f"{before.start}:{before.stop}", calls, timeout))
            rg = range(bad + 1, rg.stop)
            if not rg:
                return
            rc, out, err = _spawn(fmu, f"{rg.start}:{rg.stop}", calls, timeout)

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for rg, (rc, out, err) in pool.map(one, chunks):
            settle(rg, rc, out, err)
    res.wall_s = time.perf_counter() - t0
    return res


def _merge(res: CampaignResult, out: dict) -> None:
    res.sequences += out["sequences"]
    res.calls += out["calls"]
    for k, v in out["statuses"].items():
        res.statuses[k] = res.statuses.get(k, 0) + v
    res.violations += out["violations"]


if __name__ == "__main__":
    raise SystemExit(_child_main(sys.argv[1:]))
