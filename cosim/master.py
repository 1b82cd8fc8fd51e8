"""A fixed-step co-simulation master on fmpy's FMI 2 / FMI 3 slaves, built for per-step speed.

Coupling (``System.coupling``):

- ``gauss-seidel`` (default). At each communication point t_k = k·h the outputs of the instances are read
  in ``System.order``; an instance's inputs whose sources were already read at t_k are set just before its
  outputs are read, the remaining inputs (sources later in the order) after the last read; then every
  instance steps from t_k to t_k + h. For the braking system (order plant, runway, estimator, controller)
  this is exactly docs/contracts.md "The closed loop": runway x → friction; estimator v_meas, omega_meas →
  slip_opt_hat; controller slip, slip_ref, v → brake_torque; plant brake_torque + friction and estimator
  brake_torque; doStep.
- ``jacobi``: every instance steps, then every output is read, then every input is set from those
  outputs (libcosim's fixed-step algorithm). Before the first step the output→input transfer is repeated
  once per instance so that chains of direct feedthrough settle at t_0 (as libcosim's initialisation).

The run stops at the first communication point where the Boolean ``System.stop_signal`` is true (the
plant's ``stopped``), or at ``System.stop_time``.

Speed: the per-step loop is generated Python source that calls the FMUs' ctypes functions directly (not
fmpy's wrappers), one get per value type and one set per input group per instance per step, with value
references and values in preallocated ctypes arrays that alias one float64 "bus"; connections are element
copies within the bus; each step's bus is copied into a preallocated record array with one slice assignment.
Nothing is allocated per step beyond Python floats. A status above Warning raises ``FMUCallError`` naming
the instance, the FMU, the call and the time.

Backends (``Master(backend=...)``): ``python`` runs that generated loop; ``native`` runs the same plan, the
same calls in the same order, in a small C interpreter (``cosim.native``, compiled once with the machine's
C compiler), so no Python runs per step and the results are bit-identical; ``auto`` (default) is native
when the kernel builds, else python. Bare runs (benchmarks) always use the Python loop.

FMU archives are extracted by ``cosim.archives.safe_extract`` (absolute paths, ``..`` components, links,
duplicates refused; total size and entry count capped before anything is written), and the binary is
loaded only when the ``modelIdentifier`` is a plain C identifier whose library lies inside the extraction
folder.

Untrusted runs: the number of steps (stop_time / step) and the memory of the record are checked against
``MAX_STEPS`` / ``MAX_RECORD_BYTES`` before anything is instantiated (``RunLimitError``); a non-finite
recorded output ends the run with ``FMUCallError`` (instance, variable, time); a run whose stop signal is
not true by the stop time raises ``RunNotStoppedError`` unless ``Master(fixed_duration=True)``.
"""

from __future__ import annotations

import atexit
import ctypes
import itertools
import math
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from optislip.cosim.archives import UnsafeArchiveError, model_identifier_path, safe_extract
from optislip.cosim.plan import Block, InputGroup, Plan
from optislip.cosim.system import System

_STATUS = ["OK", "Warning", "Discard", "Error", "Fatal", "Pending"]
_REAL_TYPES = {"Real", "Float64"}
_INT_TYPES = {"Integer", "Enumeration", "Int32"}
_BOOL_TYPES = {"Boolean"}


class FMUCallError(RuntimeError):
    """An FMI call returned Discard, Error or Fatal (or failed otherwise) during a run."""


class RunLimitError(ValueError):
    """A run would take more communication steps, or record more bytes, than the limits allow."""


class RunNotStoppedError(ValueError):
    """The stop signal was not true by the stop time (docs/contracts.md: the scenario is too short).

    ``result`` holds the ``RunResult`` of the run as far as it went."""

    def __init__(self, message: str, result: "RunResult | None" = None) -> None:
        super().__init__(message)
        self.result = result


#: Default cap on the communication steps of one run (stop_time / step): 50 M steps. A paper scenario takes
#: 7-45 k steps; the braking system runs at about 0.04-0.3 M steps/s (native loop, MLP to oracle), so a run at
#: the cap would take minutes to tens of minutes. For the braking system (17-22 recorded slots) the record
#: cap below binds first, at about 12-16 M steps.
MAX_STEPS = 50_000_000
#: Default cap on the memory of one run's record ((steps + 1) x bus slots x 8 bytes, checked up front): 2 GiB.
MAX_RECORD_BYTES = 2 * 1024 ** 3
ENV_MAX_STEPS = "OPTISLIP_MAX_STEPS"
ENV_MAX_RECORD_BYTES = "OPTISLIP_MAX_RECORD_BYTES"


def run_limits(step_limit: int | None = None, record_limit: int | None = None) -> tuple[int, int]:
    """The (steps, record bytes) caps in force: the keyword, else the environment variable, else the default."""
    out = []
    for value, env, default in ((step_limit, ENV_MAX_STEPS, MAX_STEPS),
                                (record_limit, ENV_MAX_RECORD_BYTES, MAX_RECORD_BYTES)):
        if value is None:
            raw = os.environ.get(env, "").strip()
            try:
                value = int(raw) if raw else default
            except ValueError:
                raise ValueError(f"{env} = {raw!r}: expected a positive integer") from None
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"run limit {value!r} ({env}): expected a positive integer")
        out.append(value)
    return out[0], out[1]


# --------------------------------------------------------------------------------------------------------
# Safe extraction and loading (the checks live in cosim.archives)


_EXTRACTED: dict[tuple[str, int, int], tuple[Path, Any]] = {}
_EXTRACT_LOCK = threading.Lock()
_TMP_ROOT: list[Path] = []


def _tmp_root() -> Path:
    if not _TMP_ROOT:
        path = Path(tempfile.mkdtemp(prefix="optislip-fmus-"))
        _TMP_ROOT.append(path)
        atexit.register(shutil.rmtree, path, True)
    return _TMP_ROOT[0]


def load_fmu(path: str | Path) -> tuple[Path, Any]:
    """Extract an FMU once per process (cached by path, size and mtime) → (folder, model description)."""
    from fmpy import read_model_description

    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        raise FileNotFoundError(f"FMU not found: {path}") from None
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    with _EXTRACT_LOCK:
        if key not in _EXTRACTED:
            dest = Path(tempfile.mkdtemp(prefix="fmu-", dir=_tmp_root()))
            try:
                safe_extract(path, dest)
                _refuse_dtd(dest / "modelDescription.xml", path)
                try:
                    md = read_model_description(str(dest))
                except Exception as exc:  # noqa: BLE001 - fmpy raises plain Exceptions
                    raise ValueError(f"{path}: cannot read modelDescription.xml ({exc})") from None
                if md.coSimulation is None:
                    raise ValueError(f"{path}: not a co-simulation FMU")
                binary_path(dest, md, str(path))  # refuses a modelIdentifier that is not a plain name
            except BaseException:
                shutil.rmtree(dest, ignore_errors=True)
                raise
            _EXTRACTED[key] = (dest, md)
        return _EXTRACTED[key]


def _refuse_dtd(md_path: Path, fmu: Path) -> None:
    """Refuse a modelDescription.xml with a DTD (entity expansion bombs), as SSP files (cosim.ssp)."""
    try:
        head = md_path.read_bytes()
    except OSError:
        return  # fmpy names the missing file
    if b"<!DOCTYPE" in head or b"<!ENTITY" in head:
        raise ValueError(f"{fmu}: modelDescription.xml: DTDs and entity declarations are not accepted")


def binary_path(folder: Path, md: Any, what: str) -> Path:
    """The co-simulation binary of the FMU extracted in ``folder``: ``cosim.archives.model_identifier_path``
    (a plain C identifier whose library lies inside ``folder``), the platform folder as fmpy loads it."""
    from fmpy import platform, platform_tuple, sharedLibraryExtension

    plat = platform_tuple if str(md.fmiVersion).startswith("3") else platform
    return model_identifier_path(folder, md.coSimulation.modelIdentifier, plat, sharedLibraryExtension, what)


# --------------------------------------------------------------------------------------------------------
# Results


@dataclass
class RunResult:
    """Recorded signals of one run: ``t`` (s) and ``signals['instance.variable']`` arrays, one row per point.

    The last row is the stop point (only the stop instance's outputs are fresh there under Gauss-Seidel:
    the run ends before the others are read).
    """

    system: str
    t: np.ndarray
    signals: dict[str, np.ndarray]
    stopped: bool
    steps: int  # communication steps taken
    wall_s: float  # whole run: loading, instantiation, initialisation, the loop, freeing
    loop_s: float = 0.0  # the step loop alone
    messages: list[tuple[str, str, str, str]] = field(default_factory=list)  # (instance, status, category, text)
    backend: str = "python"  # the step loop that ran: "python" or "native"

    def __getitem__(self, key: str) -> np.ndarray:
        return self.signals[key]


# --------------------------------------------------------------------------------------------------------
# Instances


_LOG_ROUTES: dict[int, "_Instance"] = {}  # componentEnvironment key -> instance (FMI 2 logging)
_LOG_KEYS = itertools.count(1)
_FMI2_LOGGER: list[Any] = []  # the one FMI 2 logger callback, created on first use and never freed


def _route_log(inst: "_Instance") -> int:
    key = next(_LOG_KEYS)
    _LOG_ROUTES[key] = inst
    return key


def _fmi2_logger() -> Any:
    """The process-wide FMI 2 logger: forwards a message to the instance registered under its env key."""
    with _EXTRACT_LOCK:
        if not _FMI2_LOGGER:
            from fmpy.fmi2 import fmi2CallbackLoggerTYPE

            def route(env, instance, status, category, message):  # noqa: ANN001
                inst = _LOG_ROUTES.get(env or 0)
                if inst is not None:
                    inst._record(status, category, message)

            _FMI2_LOGGER.append(fmi2CallbackLoggerTYPE(route))
        return _FMI2_LOGGER[0]


@dataclass
class _Var:
    name: str
    vr: int
    kind: str  # "real", "int", "bool"
    causality: str


class _Instance:
    """One FMU instance driven through its raw ctypes functions."""

    def __init__(self, name: str, fmu: Path, messages: list, log: Callable[[str], None] | None) -> None:
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        self.name = name
        self.fmu = Path(fmu)
        folder, md = load_fmu(fmu)
        self.md = md
        self.version = 3 if md.fmiVersion.startswith("3") else 2
        self.vars: dict[str, _Var] = {}
        for v in md.modelVariables:
            kind = "real" if v.type in _REAL_TYPES else "int" if v.type in _INT_TYPES else "bool" if v.type in _BOOL_TYPES else None
            if kind is not None:
                self.vars[v.name] = _Var(v.name, v.valueReference, kind, v.causality)
        self._messages = messages
        self._log = log
        cls = FMU3Slave if self.version == 3 else FMU2Slave
        try:
            self.slave = cls(
                guid=md.guid,
                unzipDirectory=str(folder),
                modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName=name,
            )
        except Exception as exc:  # noqa: BLE001
            raise FMUCallError(f"{name} ({self.fmu.name}): cannot load the binary ({exc})") from None
        self.f = self.slave._functions  # the raw ctypes functions with argtypes set by fmpy
        self.instantiated = False
        self.failed = 0  # worst status a step-loop call returned (3 Error, 4 Fatal)
        self.initialized = False
        self._log_key = 0

    # logging ------------------------------------------------------------------------------------------
    def _record(self, status: int, category: bytes | None, message: bytes | None) -> None:
        label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
        text = (message or b"").decode("utf-8", "replace")
        cat = (category or b"").decode("utf-8", "replace")
        self._messages.append((self.name, label, cat, text))
        if self._log is not None:
            self._log(f"[{self.name} {label}] {text}")

    def instantiate(self) -> None:
        """Instantiate with a logger that collects the FMU's messages."""
        try:
            if self.version == 2:
                from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
                from fmpy import calloc, free
                from fmpy.logging import addLoggerProxy

                cb = fmi2CallbackFunctions()
                cb.logger = _fmi2_logger()
                cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
                cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
                # fmpy's native proxy keeps one global logger (the last added): every FMI 2 instance shares
                # one never-freed logger that routes each message by its componentEnvironment key.
                self._log_key = _route_log(self)
                cb.componentEnvironment = self._log_key
                addLoggerProxy(ctypes.byref(cb))
                self._callbacks = (cb,)
                self.slave.instantiate(callbacks=cb, loggingOn=False)
            else:

                def log_message(env, status, category, message):  # noqa: ANN001
                    self._record(status, category, message)

                self._callbacks = (log_message,)
                self.slave.instantiate(loggingOn=False, logMessage=log_message)
        except Exception as exc:  # noqa: BLE001
            raise FMUCallError(f"{self.name} ({self.fmu.name}): instantiation failed ({exc}){self.last_messages()}") from None
        if not self.slave.component:
            raise FMUCallError(f"{self.name} ({self.fmu.name}): instantiation returned NULL{self.last_messages()}")
        self.instantiated = True
        self.handle = self.slave.component

    def last_messages(self, n: int = 3) -> str:
        mine = [m for m in self._messages if m[0] == self.name][-n:]
        return "".join(f"\n    FMU log [{m[1]}] {m[3]}" for m in mine)

    def var(self, name: str) -> _Var:
        try:
            return self.vars[name]
        except KeyError:
            raise ValueError(
                f"{self.name} ({self.fmu.name}) has no variable {name!r}; variables: {', '.join(sorted(self.vars))}"
            ) from None

    def set_start_values(self, values: dict[str, Any]) -> None:
        """Set parameters and input start values (before initialisation) with fmpy's checked wrappers."""
        s = self.slave
        for name, value in values.items():
            v = self.var(name)
            try:
                if v.kind == "real":
                    (s.setFloat64 if self.version == 3 else s.setReal)([v.vr], [float(value)])
                elif v.kind == "int":
                    (s.setInt32 if self.version == 3 else s.setInteger)([v.vr], [int(value)])
                else:
                    s.setBoolean([v.vr], [bool(value)])
            except Exception as exc:  # noqa: BLE001
                raise FMUCallError(
                    f"{self.name} ({self.fmu.name}): setting {name} = {value!r} failed ({exc}){self.last_messages()}"
                ) from None

    def initialize(self, start_time: float, stop_time: float) -> None:
        s = self.slave
        try:
            if self.version == 2:
                s.setupExperiment(startTime=start_time)
                s.enterInitializationMode()
                s.exitInitializationMode()
            else:
                s.enterInitializationMode(startTime=start_time)
                s.exitInitializationMode()
        except Exception as exc:  # noqa: BLE001
            self.failed = 3
            raise FMUCallError(
                f"{self.name} ({self.fmu.name}): initialisation failed ({exc}){self.last_messages()}"
            ) from None
        self.initialized = True

    def free(self) -> None:
        if not self.instantiated:
            return
        self.instantiated = False
        if self.failed >= 4:
            return  # FMI: after Fatal no function of the FMU may be called (the instance is leaked, not freed)
        try:
            # terminate only what was initialised and is not in the Error state (there only freeInstance)
            if self.initialized and self.failed < 3:
                self.slave.terminate()
        except Exception:  # noqa: BLE001 - an instance in the error state may refuse terminate
            pass
        try:
            self.slave.freeInstance()
        except Exception:  # noqa: BLE001
            pass
        finally:
            _LOG_ROUTES.pop(self._log_key, None)


# --------------------------------------------------------------------------------------------------------
# The master


class Master:
    """Runs a ``System`` (see the module docstring). One ``Master`` can run its system many times.

    ``record``: extra signals ``"instance.variable"`` to record besides every connected output and the
    stop signal (all real-valued outputs connected in the system are always recorded).

    ``backend``: ``"auto"`` (native when the C kernel builds, else python), ``"python"`` or ``"native"``
    (required: ``cosim.native.NativeBackendError`` when the kernel cannot be built). See the module docstring.

    ``fixed_duration``: a run of a system with a stop signal that reaches ``stop_time`` without it raises
    ``RunNotStoppedError`` (docs/contracts.md: the run must stop), unless ``fixed_duration`` is true (the
    result then has ``stopped`` false) or ``run(max_steps=...)`` cut the run short on purpose.

    ``step_limit`` / ``record_limit`` (bytes): caps checked before anything is instantiated (``RunLimitError``):
    the steps ``stop_time / step`` and the record ``(steps + 1) x bus slots x 8`` bytes (default
    ``MAX_STEPS``, ``MAX_RECORD_BYTES``, or the environment variables ``OPTISLIP_MAX_STEPS``,
    ``OPTISLIP_MAX_RECORD_BYTES``). A non-finite recorded output ends the run with ``FMUCallError``
    naming the instance, the variable and the time.
    """

    BACKENDS = ("auto", "python", "native")

    def __init__(self, system: System, *, record: Iterable[str] = (), log: Callable[[str], None] | None = None,
                 jacobi_init_passes: int | None = None, capacity: int | None = None, backend: str = "auto",
                 fixed_duration: bool = False, step_limit: int | None = None,
                 record_limit: int | None = None) -> None:
        if backend not in self.BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(self.BACKENDS)}, got {backend!r}")
        self.backend = backend
        self.fixed_duration = bool(fixed_duration)
        self.step_limit, self.record_limit = run_limits(step_limit, record_limit)
        self.backend_used = ""  # the backend of the last run
        self.system = system
        self.capacity = capacity  # initial record rows (default: 60 s of steps); grows by doubling
        self.source = ""  # the generated loop of the last run (for inspection)
        self.record = tuple(record)
        self.log = log
        self.jacobi_init_passes = len(system.components) if jacobi_init_passes is None else int(jacobi_init_passes)
        for sig in self.record:
            if sig.count(".") < 1:
                raise ValueError(f"record entries must be 'instance.variable', got {sig!r}")

    # ------------------------------------------------------------------------------------------------
    def run(self, *, bare: bool = False, max_steps: int | None = None) -> RunResult:
        """Instantiate, initialise, run to the stop signal (or stop_time, or ``max_steps``), free.

        ``bare`` is for benchmarks: the same FMU calls and the same value transfers (so that every FMU
        does the same work), without status checks, without reading the other Integer/Boolean outputs
        into the bus and without recording (nothing is returned but the step count)."""
        sysm = self.system
        messages: list = []
        insts: dict[str, _Instance] = {}
        t0 = time.perf_counter()
        if max_steps is not None and (isinstance(max_steps, bool) or int(max_steps) < 0):
            raise ValueError(f"max_steps must be a non-negative integer, got {max_steps!r}")
        kmax = self._steps(max_steps)
        try:
            for comp in sysm.components:
                inst = _Instance(comp.name, comp.fmu, messages, self.log)
                insts[comp.name] = inst
            plan = self._plan(insts)
            if not bare:
                self._check_record(kmax, plan.n)
            for comp in sysm.components:
                inst = insts[comp.name]
                inst.instantiate()
                inst.set_start_values(dict(comp.start_values))
            for comp in sysm.components:
                insts[comp.name].initialize(0.0, sysm.stop_time)
            result = self._execute(insts, plan, messages, bare, kmax)
        finally:
            for inst in insts.values():
                inst.free()
        result.wall_s = time.perf_counter() - t0
        if (not result.stopped and sysm.stop_signal is not None and not bare and not self.fixed_duration
                and max_steps is None):
            what = ", ".join(f"{k} {sysm.metadata[k]}" for k in ("controller", "estimator") if k in sysm.metadata)
            label = f"system {sysm.name!r}" + (f" ({what})" if what else "")
            raise RunNotStoppedError(
                f"{label}: the stop signal {'.'.join(sysm.stop_signal)} was not true by stop_time ="
                f" {sysm.stop_time:g} s ({result.steps} steps of {sysm.step:g} s); the scenario's t_max is too"
                " short for it to stop (ask for a fixed-duration run to accept this: fixed_duration=True,"
                " CLI --fixed-duration)", result)
        return result

    def _steps(self, max_steps: int | None) -> int:
        """The steps of the run (stop_time / step, or ``max_steps``), refused beyond the step limit."""
        sysm = self.system
        ratio = sysm.stop_time / sysm.step
        if max_steps is not None:
            ratio = min(ratio, float(max_steps))
        if not math.isfinite(ratio) or round(ratio) > self.step_limit:
            raise RunLimitError(
                f"system {sysm.name!r}: stop_time = {sysm.stop_time:g} s / step = {sysm.step:g} s = {ratio:.4g}"
                f" communication steps, more than the limit of {self.step_limit} steps ({ENV_MAX_STEPS})")
        return int(round(ratio))

    def _check_record(self, kmax: int, n_bus: int) -> None:
        """Refuse a run whose record ((kmax + 1) rows of the bus) would exceed the record limit."""
        need = (kmax + 1) * n_bus * 8
        if need > self.record_limit:
            raise RunLimitError(
                f"system {self.system.name!r}: recording {n_bus} signals x {kmax + 1} points x 8 bytes ="
                f" {need} bytes ({need / 2**20:.1f} MiB), more than the limit of {self.record_limit} bytes"
                f" ({ENV_MAX_RECORD_BYTES}); use a larger step or a shorter stop_time")

    # ------------------------------------------------------------------------------------------------
    def _plan(self, insts: dict[str, _Instance]) -> Plan:
        """Bus layout: slots for every read output and every connected input; per-instance blocks."""
        sysm = self.system
        reads: dict[str, list[str]] = {n: [] for n in insts}  # outputs read per instance (ordered, unique)

        def want(inst: str, var: str) -> None:
            if inst not in insts:
                raise ValueError(f"unknown instance {inst!r} in {inst}.{var}; instances: {', '.join(insts)}")
            insts[inst].var(var)
            if var not in reads[inst]:
                reads[inst].append(var)

        for conn in sysm.connections:
            want(*conn.source)
            src = insts[conn.source[0]].var(conn.source[1])
            dst = insts[conn.target[0]].var(conn.target[1])
            if src.kind != "real" or dst.kind != "real":
                raise ValueError(
                    f"connection {'.'.join(conn.source)} -> {'.'.join(conn.target)}: only real-valued connections"
                    f" are supported (got {src.kind} -> {dst.kind})"
                )
            if dst.causality != "input":
                raise ValueError(f"connection target {'.'.join(conn.target)} is not an input (causality {dst.causality})")
        if sysm.stop_signal is not None:
            want(*sysm.stop_signal)
            if insts[sysm.stop_signal[0]].var(sysm.stop_signal[1]).kind != "bool":
                raise ValueError(f"stop signal {'.'.join(sysm.stop_signal)} must be a Boolean output")
        for sig in self.record:
            inst, var = sig.split(".", 1)
            want(inst, var)

        slots: dict[str, int] = {}
        n = 0
        blocks: dict[str, Block] = {}
        for name in sysm.order:
            inst = insts[name]
            b: Block = {"real": [], "int": [], "bool": [], "real_off": 0, "int_slots": [], "early": None,
                        "late": None}
            for var in reads[name]:
                b[inst.var(var).kind].append(var)
            # Real outputs are contiguous in the bus: GetReal writes straight into it.
            b["real_off"] = n
            for var in b["real"]:
                slots[f"{name}.{var}"] = n
                n += 1
            b["int_slots"] = []
            for var in b["int"] + b["bool"]:
                slots[f"{name}.{var}"] = n
                b["int_slots"].append(n)
                n += 1
            blocks[name] = b
        # Input groups: early (source read before this instance in the order) and late.
        pos = {name: i for i, name in enumerate(sysm.order)}
        for name in sysm.order:
            early, late = [], []
            for conn in sysm.connections:
                if conn.target[0] != name:
                    continue
                src_pos = pos[conn.source[0]]
                if sysm.coupling == "gauss-seidel" and src_pos < pos[name]:
                    early.append(conn)
                else:
                    late.append(conn)
            groups: list[InputGroup | None] = []
            for group in (early, late):
                if not group:
                    groups.append(None)
                    continue
                off = n
                copies = []
                for conn in group:
                    copies.append((n, slots[".".join(conn.source)]))
                    slots.setdefault(".".join(conn.target), n)
                    n += 1
                groups.append(InputGroup(off=off, vars=[c.target[1] for c in group], copies=copies))
            blocks[name]["early"], blocks[name]["late"] = groups
        return Plan(slots=slots, n=max(n, 1), blocks=blocks)

    # ------------------------------------------------------------------------------------------------
    def _execute(self, insts: dict[str, _Instance], plan: Plan, messages: list, bare: bool,
                 kmax: int) -> RunResult:
        sysm = self.system
        h = float(sysm.step)
        n_bus = plan.n
        bus = (ctypes.c_double * n_bus)()
        row_bytes = 8 * n_bus
        # The step loop calls the FMI functions through prototype-less function pointers with ctypes objects
        # as arguments (handle, value-reference and value arrays, counts, the time): ctypes then skips the
        # per-argument conversion of declared argtypes, about half the cost of a call through fmpy's
        # declared functions. Every argument is a ctypes object of the exact C type, so the call is exact.
        tt = ctypes.c_double(0.0)
        ns: dict[str, Any] = {"bus": bus, "h": h, "tt": tt, "bus_mv": memoryview(bus).cast("B"), "RB": row_bytes}
        lines_get: dict[str, list[str]] = {}
        lines_set: dict[str, dict[str, list[str]]] = {}
        lines_step: list[str] = []
        stop_line: dict[str, str] = {}
        sizes: dict[int, str] = {}

        def size(n: int) -> str:
            if n not in sizes:
                sizes[n] = f"N{n}"
                ns[f"N{n}"] = ctypes.c_size_t(n)
            return sizes[n]

        def raw(inst: _Instance, fname: str) -> Any:
            fn = ctypes.CFUNCTYPE(ctypes.c_int)(ctypes.cast(inst.f[fname], ctypes.c_void_p).value)
            fn.argtypes = None
            return fn

        def check(call: str, inst: str) -> list[str]:
            return [] if bare else [f"if st > 1: fail(st, {inst!r}, {call!r}, k)"]

        ns["TRUE2"] = ctypes.c_int(1)
        ns["TRUE3"] = ctypes.c_bool(True)
        for idx, name in enumerate(sysm.order):
            inst = insts[name]
            b = plan.blocks[name]
            p = f"i{idx}_"
            ns[p + "H"] = ctypes.c_void_p(inst.handle)
            v3 = inst.version == 3
            gname = "fmi3GetFloat64" if v3 else "fmi2GetReal"
            sname = "fmi3SetFloat64" if v3 else "fmi2SetReal"
            L: list[str] = []
            nr = len(b["real"])
            if nr:
                ns[p + "GR"] = raw(inst, gname)
                ns[p + "VRo"] = (ctypes.c_uint * nr)(*[inst.var(v).vr for v in b["real"]])
                ns[p + "O"] = (ctypes.c_double * nr).from_buffer(bus, 8 * b["real_off"])
                extra = f", {size(nr)}" if v3 else ""
                L.append(f"st = {p}GR({p}H, {p}VRo, {size(nr)}, {p}O{extra})")
                L += check(gname, name)
            slot_iter = iter(b["int_slots"])
            for kind, cname in (("int", "fmi3GetInt32" if v3 else "fmi2GetInteger"),
                                ("bool", "fmi3GetBoolean" if v3 else "fmi2GetBoolean")):
                vars_ = b[kind]
                if not vars_:
                    continue
                ctype = ctypes.c_int32 if (v3 and kind == "int") else ctypes.c_bool if (v3 and kind == "bool") else ctypes.c_int
                pk = p + kind
                m = len(vars_)
                ns[pk + "F"] = raw(inst, cname)
                ns[pk + "VR"] = (ctypes.c_uint * m)(*[inst.var(v).vr for v in vars_])
                ns[pk + "B"] = (ctype * m)()
                extra = f", {size(m)}" if v3 else ""
                L.append(f"st = {pk}F({p}H, {pk}VR, {size(m)}, {pk}B{extra})")
                L += check(cname, name)
                for j, var in enumerate(vars_):
                    slot = next(slot_iter)
                    if not bare:
                        L.append(f"bus[{slot}] = {pk}B[{j}]")
                    if sysm.stop_signal == (name, var):
                        stop_line[name] = f"{pk}B[{j}]"
            lines_get[name] = L
            lines_set[name] = {}
            for gkey in ("early", "late"):
                g = b[gkey]
                if g is None:
                    lines_set[name][gkey] = []
                    continue
                m = len(g["vars"])
                ns[p + "SR"] = raw(inst, sname)
                ns[f"{p}VR{gkey}"] = (ctypes.c_uint * m)(*[inst.var(v).vr for v in g["vars"]])
                ns[f"{p}I{gkey}"] = (ctypes.c_double * m).from_buffer(bus, 8 * g["off"])
                S = [f"bus[{d}] = bus[{s}]" for d, s in g["copies"]]
                extra = f", {size(m)}" if v3 else ""
                S.append(f"st = {p}SR({p}H, {p}VR{gkey}, {size(m)}, {p}I{gkey}{extra})")
                S += check(sname, name)
                lines_set[name][gkey] = S
            if v3:
                ns[p + "DS"] = raw(inst, "fmi3DoStep")
                for flag in ("EH", "TS", "ER"):
                    ns[p + flag] = ctypes.pointer(ctypes.c_bool(False))
                ns[p + "LT"] = ctypes.pointer(ctypes.c_double(0.0))
                lines_step.append(f"st = {p}DS({p}H, tt, HH, TRUE3, {p}EH, {p}TS, {p}ER, {p}LT)")
                lines_step += check("fmi3DoStep", name)
            else:
                ns[p + "DS"] = raw(inst, "fmi2DoStep")
                lines_step.append(f"st = {p}DS({p}H, tt, HH, TRUE2)")
                lines_step += check("fmi2DoStep", name)
        ns["HH"] = ctypes.c_double(h)
        # slot -> 'instance.variable' (outputs come first, so an input copy is named by its source)
        slot_names = {slot: name for name, slot in reversed(list(plan.slots.items()))}

        def failer(st: int, inst: str, call: str, k: int) -> None:
            label = _STATUS[st] if 0 <= st < len(_STATUS) else str(st)
            i = insts[inst]
            i.failed = max(i.failed, st)  # Error/Fatal restrict what may still be called (free)
            # A set refused for a non-finite value: name the output it came from (the bus holds it).
            bad = [j for j in range(n_bus) if not math.isfinite(bus[j])]
            cause = f"; non-finite value {bus[bad[0]]} from {slot_names.get(bad[0], f'slot {bad[0]}')}" if bad else ""
            raise FMUCallError(
                f"{inst} ({i.fmu.name}): {call} returned {label} at t = {k * h:.6g} s (step {k}) in system"
                f" {sysm.name!r}{cause}{i.last_messages()}"
            )

        ns["fail"] = failer
        # One slice assignment of the bus's bytes into row k of the record (no call, no allocation).
        record_line = "" if bare else "o = k * RB; rec_mv[o:o + RB] = bus_mv"
        stop_inst = sysm.stop_signal[0] if sysm.stop_signal else None

        def stop_check(ind: str, record: bool = True) -> list[str]:
            # Record the (partial) row before leaving, unless the caller recorded it already.
            out = []
            if stop_inst is not None and stop_inst in stop_line:
                out.append(f"{ind}if {stop_line[stop_inst]}:")
                if record_line and record:
                    out.append(f"{ind}    {record_line}")
                out.append(f"{ind}    return k, 1")
            out.append(f"{ind}if k >= kend:")
            if record_line and record:
                out.append(f"{ind}    {record_line}")
            out.append(f"{ind}    return k, 0")
            return out

        body: list[str] = ["def loop(k, kend, rec_mv):", "    while True:"]
        ind = "        "
        if sysm.coupling == "gauss-seidel":
            for name in sysm.order:
                body += [ind + s for s in lines_set[name]["early"]]
                body += [ind + s for s in lines_get[name]]
                if name == stop_inst:
                    body += stop_check(ind)
            for name in sysm.order:
                body += [ind + s for s in lines_set[name]["late"]]
            if record_line:
                body.append(ind + record_line)
            body.append(ind + "tt.value = k * h")  # t_k = k h, never accumulated
            body += [ind + s for s in lines_step]
            body.append(ind + "k += 1")
            if stop_inst is None:
                body += stop_check(ind)
        else:
            if record_line:
                body.append(ind + record_line)
            body += stop_check(ind, record=False)
            body.append(ind + "tt.value = k * h")
            body += [ind + s for s in lines_step]
            body.append(ind + "k += 1")
            for name in sysm.order:
                body += [ind + s for s in lines_get[name]]
            for name in sysm.order:
                body += [ind + s for s in lines_set[name]["late"]]
            # Jacobi initial transfer (before the loop): outputs → inputs, repeated.
            init = ["def init():", "    k = 0"]
            for _ in range(max(1, self.jacobi_init_passes)):
                for name in sysm.order:
                    init += ["    " + s for s in lines_get[name]]
                for name in sysm.order:
                    init += ["    " + s for s in lines_set[name]["late"]]
            body = init + body
        src = "\n".join(body) + "\n"
        self.source = src
        backend = self._resolve_backend(bare)
        if backend == "native":
            from optislip.cosim.native import NativeProgram

            prog = NativeProgram(sysm, insts, plan, bus, h, self.jacobi_init_passes, failer)
            loop, init = prog.loop, prog.init
        else:
            exec(compile(src, f"<master loop {sysm.name}>", "exec"), ns)  # noqa: S102 - generated from our own plan
            loop, init = ns["loop"], ns.get("init")
        self.backend_used = backend

        # Preallocate the record for the expected duration, grow geometrically if needed.
        cap = min(kmax, self.capacity if self.capacity else max(1000, int(60.0 / h))) + 1
        rec = np.zeros((cap, n_bus))
        t_loop = time.perf_counter()
        if sysm.coupling == "jacobi":
            init()
        k = 0
        while True:
            kend = min(kmax, rec.shape[0] - 1)
            k0 = k
            k, code = loop(k, kend, memoryview(rec).cast("B"))
            if not bare:
                self._check_finite(rec, k0, k, slot_names, h)
            if code == 1 or k >= kmax:
                break
            grown = np.zeros((min(kmax, 2 * max(1, rec.shape[0] - 1)) + 1, n_bus))
            grown[: rec.shape[0]] = rec
            rec = grown
        t_loop = time.perf_counter() - t_loop
        stopped = code == 1
        rows = rec[: k + 1].copy()
        t = np.arange(k + 1) * h
        signals = {name: rows[:, slot] for name, slot in plan.slots.items()}
        return RunResult(system=sysm.name, t=t, signals=signals, stopped=stopped, steps=k, wall_s=0.0, messages=messages,
                         loop_s=t_loop, backend=backend)

    def _check_finite(self, rec: np.ndarray, k0: int, k: int, names: dict[int, str], h: float) -> None:
        """FMUCallError naming the first recorded value in rows k0..k that is NaN or infinite."""
        chunk = rec[k0:k + 1]
        bad = ~np.isfinite(chunk)
        if not bad.any():
            return
        row, col = np.argwhere(bad)[0]  # rows in time order, outputs before input copies within a row
        name = names.get(int(col), f"slot {col}")
        inst = name.split(".", 1)[0]
        fmu = self.system.component(inst).fmu.name if inst in {c.name for c in self.system.components} else "?"
        kk = k0 + int(row)
        raise FMUCallError(
            f"{name} ({fmu}) is {chunk[row, col]} at t = {kk * h:.6g} s (step {kk}) in system {self.system.name!r}:"
            " an FMU output must be finite")

    def _resolve_backend(self, bare: bool) -> str:
        """The backend of this run: bare runs are Python-only; ``auto`` falls back to python quietly."""
        if bare or self.backend == "python":
            return "python"
        from optislip.cosim import native

        if self.backend == "native":
            native.load_kernel()  # raises NativeBackendError with the reason
            return "native"
        return "native" if native.available() else "python"


def run_system(system: System, *, record: Sequence[str] = (), log: Callable[[str], None] | None = None) -> RunResult:
    """Run ``system`` once with our master (see ``Master``)."""
    return Master(system, record=record, log=log).run()

