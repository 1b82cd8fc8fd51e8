"""The native stepping backend of ``cosim.master.Master``: the step loop in C, no Python per step.

``cosim/native/stepper.c`` is a small interpreter of a flat op list (get outputs into the bus, bus copies,
set inputs from the bus, doStep, stop check, record the bus row). It is compiled once per machine with the
C compiler (``$CC`` or ``cc``; ``-O2 -std=c99 -fPIC -shared``, warnings as errors) and cached under
``$OPTISLIP_CACHE`` (else ``~/.cache/optislip``) ``/native/<hash>/stepper.so``, where the hash covers the C
source and the compiler command. The build goes to a temporary folder that is renamed into place, so two
processes building at once both end with one complete library.

``NativeProgram`` translates the plan of ``Master._plan`` into that op list with exactly the call order of
the Python loop ``Master._execute`` generates (Gauss-Seidel and Jacobi, the Jacobi initial transfer passes
included), calling the same FMI function pointers on the same instance handles with the same bus layout:
the two backends give bit-identical results. A status above Warning comes back as (op, step, status) and
is raised through the master's own error function, so the ``FMUCallError`` message is the same.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable

from optislip.cosim.plan import Plan

SOURCE = Path(__file__).resolve().parent / "stepper.c"
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror")

# Op codes and return codes: the enums of stepper.c.
GET_REAL2, GET_REAL3, GET_INT2, GET_INT3, GET_BOOL2, GET_BOOL3 = 1, 2, 3, 4, 5, 6
COPY, SET_REAL2, SET_REAL3, DOSTEP2, DOSTEP3, STOP, END, RECORD, INC = 7, 8, 9, 10, 11, 12, 13, 14, 15
RUN_END, RUN_STOPPED, RUN_FAILED, RUN_OVERFLOW, RUN_BAD_OP = 0, 1, 2, 3, 4


class NativeBackendError(RuntimeError):
    """The native kernel cannot be built or loaded (no compiler, compiler error, layout mismatch)."""


class Op(ctypes.Structure):
    """One op of the kernel (the C struct ``optislip_op``)."""

    _fields_ = [
        ("code", ctypes.c_int32),
        ("n", ctypes.c_int32),
        ("off", ctypes.c_int64),
        ("src", ctypes.c_int64),
        ("fn", ctypes.c_void_p),
        ("handle", ctypes.c_void_p),
        ("vr", ctypes.c_void_p),
        ("buf", ctypes.c_void_p),
        ("slots", ctypes.c_void_p),
    ]


class RunArgs(ctypes.Structure):
    """The arguments of ``optislip_run`` in one block (the C struct ``optislip_args``, for
    ``optislip_run_args``: one pointer per call instead of 12 ctypes conversions)."""

    _fields_ = [
        ("ops", ctypes.c_void_p),
        ("n_ops", ctypes.c_int64),
        ("loop", ctypes.c_int64),
        ("bus", ctypes.c_void_p),
        ("n_bus", ctypes.c_int64),
        ("h", ctypes.c_double),
        ("rec", ctypes.c_void_p),
        ("rec_rows", ctypes.c_int64),
        ("k_io", ctypes.c_void_p),
        ("kend", ctypes.c_int64),
        ("fail_op", ctypes.c_void_p),
        ("fail_status", ctypes.c_void_p),
    ]


# --------------------------------------------------------------------------------------------------------
# Building and loading the kernel (once per process)

_LOCK = threading.Lock()
_KERNEL: list[ctypes.CDLL] = []
_FAILURE: list[str] = []


def _compiler() -> str:
    return os.environ.get("CC", "cc")


def _cache_root() -> Path:
    env = os.environ.get("OPTISLIP_CACHE")
    return (Path(env) if env else Path.home() / ".cache" / "optislip") / "native"


def kernel_hash() -> str:
    """Hash of the C source and the compile command (the cache folder name)."""
    h = hashlib.sha256(SOURCE.read_bytes())
    h.update("\0".join((_compiler(), *CFLAGS)).encode())
    return h.hexdigest()[:20]


def build_kernel(cache_root: Path | None = None) -> Path:
    """Compile stepper.c into the cache (unless it is there already) → path of the shared library.

    Raises ``NativeBackendError`` with the compiler's output when it fails.
    """
    root = Path(cache_root) if cache_root is not None else _cache_root()
    final = root / kernel_hash()
    lib = final / "stepper.so"
    if lib.is_file():
        return lib
    cc = shutil.which(_compiler())
    if cc is None:
        raise NativeBackendError(f"native backend: no C compiler {_compiler()!r} on PATH (set CC or install cc)")
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=root))
    try:
        out = tmp / "stepper.so"
        cmd = [cc, *CFLAGS, "-o", str(out), str(SOURCE)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise NativeBackendError(f"native backend: running {' '.join(cmd)} failed ({exc})") from None
        if proc.returncode != 0 or not out.is_file():
            raise NativeBackendError(
                f"native backend: {' '.join(cmd)} exited with {proc.returncode}:\n{proc.stderr.strip()}")
        os.chmod(out, 0o755)
        try:
            os.rename(tmp, final)  # atomic: the folder appears complete or not at all
        except OSError:
            if not lib.is_file():  # a stale, incomplete folder (not ours): replace the library file alone
                final.mkdir(parents=True, exist_ok=True)
                os.replace(out, lib)
            # else another process won the race with the same source: use its library
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return lib


def load_kernel() -> ctypes.CDLL:
    """The kernel library, built on first use; ``NativeBackendError`` when it cannot be built or loaded.

    The outcome (success or the failure's message) is kept for the process: a failed build is not retried.
    """
    with _LOCK:
        if _KERNEL:
            return _KERNEL[0]
        if _FAILURE:
            raise NativeBackendError(_FAILURE[0])
        try:
            path = build_kernel()
            try:
                dll = ctypes.CDLL(str(path))
            except OSError as exc:
                raise NativeBackendError(f"native backend: cannot load {path} ({exc})") from None
            dll.optislip_op_size.restype = ctypes.c_int64
            dll.optislip_op_size.argtypes = []
            if dll.optislip_op_size() != ctypes.sizeof(Op):
                raise NativeBackendError(
                    f"native backend: {path}: op size {dll.optislip_op_size()} != {ctypes.sizeof(Op)} (layout mismatch)")
            dll.optislip_args_size.restype = ctypes.c_int64
            dll.optislip_args_size.argtypes = []
            if dll.optislip_args_size() != ctypes.sizeof(RunArgs):
                raise NativeBackendError(f"native backend: {path}: argument block size {dll.optislip_args_size()}"
                                         f" != {ctypes.sizeof(RunArgs)} (layout mismatch)")
            dll.optislip_run_args.restype = ctypes.c_int
            dll.optislip_run_args.argtypes = [ctypes.POINTER(RunArgs)]
            dll.optislip_run.restype = ctypes.c_int
            dll.optislip_run.argtypes = [
                ctypes.POINTER(Op), ctypes.c_int64, ctypes.c_int, ctypes.c_void_p, ctypes.c_int64, ctypes.c_double,
                ctypes.c_void_p, ctypes.c_int64, ctypes.POINTER(ctypes.c_int64), ctypes.c_int64,
                ctypes.POINTER(ctypes.c_int64), ctypes.POINTER(ctypes.c_int),
            ]
        except NativeBackendError as exc:
            _FAILURE.append(str(exc))
            raise
        _KERNEL.append(dll)
        return dll


def available() -> bool:
    """True when the kernel builds and loads on this machine (builds it on first call)."""
    try:
        load_kernel()
    except NativeBackendError:
        return False
    return True


def unavailable_reason() -> str | None:
    """Why the kernel could not be built (None when it was built, or not tried yet)."""
    return _FAILURE[0] if _FAILURE else None


# --------------------------------------------------------------------------------------------------------
# The program of one run


def _fn_address(inst: Any, fname: str) -> int:
    return ctypes.cast(inst.f[fname], ctypes.c_void_p).value


class NativeProgram:
    """The op lists (Jacobi initial transfer, step loop) of one run of ``Master``'s plan on live instances.

    ``insts`` are the master's initialised ``_Instance`` objects, ``plan`` is ``Master._plan(insts)``,
    ``bus`` the ctypes double array of ``plan.n`` slots, ``fail(status, instance, call, k)`` the master's
    error function (it raises). ``loop`` and ``init`` are drop-in replacements for the generated Python
    ``loop(k, kend, rec_mv) -> (k, code)`` and ``init()``.
    """

    def __init__(self, system: Any, insts: dict[str, Any], plan: Plan, bus: Any, h: float,
                 jacobi_init_passes: int, fail: Callable[[int, str, str, int], None]) -> None:
        self.dll = load_kernel()
        self.system = system
        self.bus = bus
        self.n_bus = int(plan.n)
        self.h = float(h)
        self._fail = fail
        self._keep: list[Any] = []  # ctypes arrays the ops point into (alive as long as the program)
        def op(code: int, label: tuple[str, str] = ("", ""), **fields: Any) -> dict[str, Any]:
            return {"code": code, "label": label, **fields}

        def u32(values: list[int]) -> int:
            arr = (ctypes.c_uint32 * len(values))(*values)
            self._keep.append(arr)
            return ctypes.addressof(arr)

        gets: dict[str, list[dict]] = {}
        sets: dict[str, dict[str, list[dict]]] = {}
        steps: list[dict] = []
        stop_buf: dict[str, tuple[int, int]] = {}  # instance -> (address, width) of the stop Boolean
        for name in system.order:
            inst = insts[name]
            b = plan.blocks[name]
            v3 = inst.version == 3
            handle = inst.handle
            G: list[dict] = []
            if b["real"]:
                gname = "fmi3GetFloat64" if v3 else "fmi2GetReal"
                G.append(op(GET_REAL3 if v3 else GET_REAL2, (name, gname), n=len(b["real"]), off=b["real_off"],
                            fn=_fn_address(inst, gname), handle=handle, vr=u32([inst.var(v).vr for v in b["real"]])))
            slot_iter = iter(b["int_slots"])
            for kind, cname in (("int", "fmi3GetInt32" if v3 else "fmi2GetInteger"),
                                ("bool", "fmi3GetBoolean" if v3 else "fmi2GetBoolean")):
                vars_ = b[kind]
                if not vars_:
                    continue
                # the value types of the Python loop: FMI 2 int for both, FMI 3 int32 / bool
                ctype = ctypes.c_int32 if (v3 and kind == "int") else ctypes.c_bool if v3 else ctypes.c_int
                buf = (ctype * len(vars_))()
                slots = (ctypes.c_int64 * len(vars_))(*[next(slot_iter) for _ in vars_])
                self._keep += [buf, slots]
                code = {("int", False): GET_INT2, ("int", True): GET_INT3,
                        ("bool", False): GET_BOOL2, ("bool", True): GET_BOOL3}[(kind, v3)]
                G.append(op(code, (name, cname), n=len(vars_), fn=_fn_address(inst, cname), handle=handle,
                            vr=u32([inst.var(v).vr for v in vars_]), buf=ctypes.addressof(buf),
                            slots=ctypes.addressof(slots)))
                for j, var in enumerate(vars_):
                    if system.stop_signal == (name, var):
                        stop_buf[name] = (ctypes.addressof(buf) + j * ctypes.sizeof(ctype), ctypes.sizeof(ctype))
            gets[name] = G
            sets[name] = {}
            sname = "fmi3SetFloat64" if v3 else "fmi2SetReal"
            for gkey in ("early", "late"):
                g = b[gkey]
                S: list[dict] = []
                if g is not None:
                    S += [op(COPY, off=d, src=s) for d, s in g["copies"]]
                    S.append(op(SET_REAL3 if v3 else SET_REAL2, (name, sname), n=len(g["vars"]), off=g["off"],
                                fn=_fn_address(inst, sname), handle=handle,
                                vr=u32([inst.var(v).vr for v in g["vars"]])))
                sets[name][gkey] = S
            dname = "fmi3DoStep" if v3 else "fmi2DoStep"
            steps.append(op(DOSTEP3 if v3 else DOSTEP2, (name, dname), fn=_fn_address(inst, dname), handle=handle))

        stop_inst = system.stop_signal[0] if system.stop_signal else None

        def stop_check(record: bool = True) -> list[dict]:
            # as Master's stop_check: the stop Boolean (record, stop), then the end of the buffer / run
            out = []
            if stop_inst is not None and stop_inst in stop_buf:
                addr, width = stop_buf[stop_inst]
                out.append(op(STOP, n=width, buf=addr, src=int(record)))
            out.append(op(END, src=int(record)))
            return out

        body: list[dict] = []
        init: list[dict] = []
        if system.coupling == "gauss-seidel":
            for name in system.order:
                body += sets[name]["early"] + gets[name]
                if name == stop_inst:
                    body += stop_check()
            for name in system.order:
                body += sets[name]["late"]
            body.append(op(RECORD))
            body += steps
            body.append(op(INC))
            if stop_inst is None:
                body += stop_check()
        else:
            body.append(op(RECORD))
            body += stop_check(record=False)
            body += steps
            body.append(op(INC))
            for name in system.order:
                body += gets[name]
            for name in system.order:
                body += sets[name]["late"]
            for _ in range(max(1, jacobi_init_passes)):
                for name in system.order:
                    init += gets[name]
                for name in system.order:
                    init += sets[name]["late"]
        self.body, self.body_labels = self._pack(body)
        self.init_ops, self.init_labels = self._pack(init)

    def _pack(self, ops: list[dict]) -> tuple[Any, list[tuple[str, str]]]:
        arr = (Op * max(1, len(ops)))()
        for i, o in enumerate(ops):
            for key, value in o.items():
                if key != "label":
                    setattr(arr[i], key, value)
        return (arr, len(ops)), [o["label"] for o in ops]

    def _call(self, ops: tuple[Any, int], labels: list[tuple[str, str]], loop: bool, k: int, kend: int,
              rec: int, rec_rows: int) -> tuple[int, int]:
        arr, n_ops = ops
        kk = ctypes.c_int64(k)
        fail_op = ctypes.c_int64(-1)
        fail_status = ctypes.c_int(0)
        code = self.dll.optislip_run(arr, n_ops, int(loop), ctypes.addressof(self.bus), self.n_bus, self.h,
                                     rec, rec_rows, ctypes.byref(kk), kend, ctypes.byref(fail_op),
                                     ctypes.byref(fail_status))
        k = kk.value
        if code == RUN_FAILED:
            inst, call = labels[fail_op.value]
            self._fail(fail_status.value, inst, call, k)
            raise AssertionError("the master's fail() must raise")  # pragma: no cover
        if code == RUN_OVERFLOW:
            raise RuntimeError(f"native backend: record row {k} outside the record of {rec_rows} rows"
                               f" (system {self.system.name!r})")
        if code == RUN_BAD_OP:
            raise RuntimeError(f"native backend: unknown op at index {fail_op.value}")
        return k, code

    def init(self) -> None:
        """The Jacobi initial output→input transfer passes (at k = 0), as the Python ``init()``."""
        self._call(self.init_ops, self.init_labels, False, 0, 0, 0, 0)

    def loop(self, k: int, kend: int, rec_mv: memoryview) -> tuple[int, int]:
        """Steps from ``k`` until the stop signal (code 1) or ``k == kend`` (code 0), recording into
        ``rec_mv`` (the bytes of a C-contiguous float64 array of rows of ``plan.n`` values)."""
        if rec_mv.readonly or not rec_mv.c_contiguous:
            raise ValueError("native backend: the record must be a writable C-contiguous buffer")
        rows = rec_mv.nbytes // (8 * self.n_bus)
        addr = ctypes.addressof(ctypes.c_char.from_buffer(rec_mv)) if rows else 0
        return self._call(self.body, self.body_labels, True, k, kend, addr, rows)
