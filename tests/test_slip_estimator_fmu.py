"""The slip_estimator FMU (issue 4): parity with onnxruntime, sampling, validity, NaN inputs, FMU state.

References are independent of the C code: estimator.inversion / estimator.streaming (Python) for the
inversion and the window, onnxruntime for the network.
"""

from __future__ import annotations

import json
import math
import shutil
from ctypes import byref
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from optislip.estimator.inversion import ModelInversion, invert_signals
from optislip.common.vehicle import Vehicle

pytestmark = [pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler"),
              pytest.mark.slow]  # > 10 s (pytest --durations)

P = 50
TS = 1e-3
VEH = Vehicle()
RMG = VEH.radius * VEH.mass * VEH.g
ENVELOPE = {"lambda": [0.0, 1.0], "mu": [-0.05, 1.4]}
# no clamping, no low-pass, no hold: parity sees the raw network output
WIDE = {"slip_opt_min": 0.0, "slip_opt_max": 1.0, "output_tau": 0.0, "hold_slip_spread": 0.0}


# ---------------------------------------------------------------------------------------------- driver


class FmuDriver:
    """A co-simulation FMU (FMI 2 or 3) driven through fmpy, with captured log messages."""

    def __init__(self, fmu: Path, unzip_dir: Path, params: dict | None = None, name: str = "inst"):
        from fmpy import read_model_description

        self.md = read_model_description(str(fmu))
        self.version = int(self.md.fmiVersion[0])
        self.vars = {v.name: v for v in self.md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        ident = self.md.coSimulation.modelIdentifier
        if self.version == 2:
            from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                                   fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
            from fmpy.fmi1 import calloc, free
            from fmpy.logging import addLoggerProxy

            self.s = FMU2Slave(guid=self.md.guid, unzipDirectory=str(unzip_dir), modelIdentifier=ident,
                               instanceName=name)
            cb = fmi2CallbackFunctions()
            cb.logger = fmi2CallbackLoggerTYPE(lambda c, n, st, cat, msg: self.messages.append((st, msg.decode())))
            cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            addLoggerProxy(byref(cb))
            self._cb = cb
            self.s.instantiate(callbacks=cb, loggingOn=True)
            self.s.setupExperiment(startTime=0.0)
            self.s.enterInitializationMode()
        else:
            from fmpy.fmi3 import FMU3Slave

            self.s = FMU3Slave(guid=self.md.guid, unzipDirectory=str(unzip_dir), modelIdentifier=ident,
                               instanceName=name)
            self.s.instantiate(loggingOn=True,
                               logMessage=lambda env, st, cat, msg: self.messages.append((st, msg.decode())))
            self.s.enterInitializationMode(startTime=0.0)
        if params:
            self.set(**params)
        self.s.exitInitializationMode()

    def vr(self, name: str) -> int:
        return self.vars[name].valueReference

    def set(self, **values) -> None:
        for name, value in values.items():
            var = self.vars[name]
            if var.type in ("Real", "Float64"):
                (self.s.setReal if self.version == 2 else self.s.setFloat64)([var.valueReference], [float(value)])
            elif var.type == "Boolean":
                self.s.setBoolean([var.valueReference], [bool(value)])
            else:
                (self.s.setInteger if self.version == 2 else self.s.setInt32)([var.valueReference], [int(value)])

    def set_inputs(self, v: float, w: float, tw: float, fn: float | None = None) -> None:
        vrs = [self.vr("v_meas"), self.vr("omega_meas"), self.vr("brake_torque")]
        vals = [v, w, tw]
        if fn is not None:  # None: normal_force not connected (never set)
            vrs.append(self.vr("normal_force"))
            vals.append(fn)
        (self.s.setReal if self.version == 2 else self.s.setFloat64)(vrs, vals)

    def status(self) -> int:
        return int((self.s.getInteger if self.version == 2 else self.s.getInt32)([self.vr("status")])[0])

    def outputs(self) -> tuple[float, float, float, bool, int]:
        reals = (self.s.getReal if self.version == 2 else self.s.getFloat64)(
            [self.vr("slip_opt_hat"), self.vr("slip_meas"), self.vr("mu_meas")])
        valid = self.s.getBoolean([self.vr("valid")])[0]
        fill = (self.s.getInteger if self.version == 2 else self.s.getInt32)([self.vr("window_fill")])[0]
        return reals[0], reals[1], reals[2], bool(valid), int(fill)

    def raw_get_status(self, name: str) -> int:
        """The status code of one get call (fmpy's wrappers drop warnings)."""
        import ctypes

        vr = (ctypes.c_uint32 * 1)(self.vr(name))
        val = (ctypes.c_double * 1)()
        if self.version == 2:
            f = self.s.dll.fmi2GetReal
            f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
            f.restype = ctypes.c_int
            return f(self.s.component, vr, 1, val)
        f = self.s.dll.fmi3GetFloat64
        f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p, ctypes.c_size_t]
        f.restype = ctypes.c_int
        return f(self.s.component, vr, 1, val, 1)

    def step(self, t: float, h: float) -> None:
        self.s.doStep(t, h)

    def save_state(self):
        """(the FMU state, its serialization)."""
        state = (self.s.getFMUstate if self.version == 2 else self.s.getFMUState)()
        return state, (self.s.serializeFMUstate if self.version == 2 else self.s.serializeFMUState)(state)

    def restore_state(self, state) -> None:
        (self.s.setFMUstate if self.version == 2 else self.s.setFMUState)(state)

    def restore_serialized(self, blob) -> None:
        """Set a state serialized by any instance of the same FMU."""
        self.restore_state((self.s.deSerializeFMUstate if self.version == 2 else self.s.deserializeFMUState)(blob))

    def run(self, t, v, w, tw, fn=None) -> dict[str, np.ndarray]:
        """Master loop of docs/contracts.md: set v, omega (and the torque of [t_k, t_k+1]), read, step."""
        n = len(t)
        out = {k: np.empty(n) for k in ("slip_opt_hat", "slip_meas", "mu_meas", "valid", "window_fill")}
        out["status"] = np.empty(n, dtype=int)
        for k in range(n):
            self.set_inputs(float(v[k]), float(w[k]), float(tw[k]), None if fn is None else float(fn[k]))
            o = self.outputs()
            for key, val in zip(out, o):
                out[key][k] = val
            out["status"][k] = self.status()
            if k + 1 < n:
                self.step(float(t[k]), float(t[k + 1] - t[k]))
        out["valid"] = out["valid"].astype(bool)
        out["window_fill"] = out["window_fill"].astype(int)
        return out

    def close(self) -> None:
        self.s.terminate()
        self.s.freeInstance()


def unzip(fmu: Path, where: Path) -> Path:
    from fmpy import extract

    where.mkdir(parents=True, exist_ok=True)
    return Path(extract(str(fmu), str(where)))


# ---------------------------------------------------------------------------------------------- fixtures


def random_paper_mlp(path: Path, seed: int = 0, window: int = P, envelope=ENVELOPE) -> Path:
    """A paper-shaped MLP (2P -> 250 -> 250 -> 1, ReLU) with random weights whose output varies within
    about [0, 0.4], plus a metadata JSON beside it (as estimator.train writes it)."""
    from optislip.estimator.onnx_model import mlp_to_onnx, sha256_file
    import onnx

    rng = np.random.default_rng(seed)
    shapes = [(250, 2 * window), (250, 250), (1, 250)]
    ws = [rng.normal(scale=1.0 / np.sqrt(s[1]), size=s).astype(np.float32) for s in shapes]
    bs = [rng.normal(scale=0.1, size=s[0]).astype(np.float32) for s in shapes]
    ws[-1] *= 0.1
    bs[-1][:] = 0.15
    onnx.save(mlp_to_onnx(ws, bs, "relu", window), str(path))
    meta = {"onnx_sha256": sha256_file(path),
            "input": {"window_pairs": window, "order": ["lambda", "mu"],
                      "layout": "interleaved: x = (lambda_1, mu_1, lambda_2, mu_2, ..., lambda_P, mu_P), oldest first"},
            "training_input_ranges": envelope,
            "config": {"model": {"hidden": [250, 250], "activation": "relu"}, "dataset": {"window": window}}}
    path.with_suffix(".json").write_text(json.dumps(meta))
    return path


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return random_paper_mlp(tmp_path_factory.mktemp("model") / "random_mlp.onnx")


@pytest.fixture(scope="module")
def fmus(model_path, tmp_path_factory) -> dict[int, Path]:
    from optislip.cosim.export import export_estimator_fmu

    d = tmp_path_factory.mktemp("fmus")
    return {v: export_estimator_fmu(model_path, d / f"est{v}.fmu", v, log=None) for v in (2, 3)}


@pytest.fixture(scope="module")
def unzipped(fmus, tmp_path_factory) -> dict[int, Path]:
    return {v: unzip(p, tmp_path_factory.mktemp(f"unz{v}")) for v, p in fmus.items()}


def ort_predict(model: Path, x: np.ndarray) -> np.ndarray:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
    return sess.run(None, {sess.get_inputs()[0].name: np.ascontiguousarray(x, np.float32)})[0].reshape(-1)


def signals_for_pairs(lam: np.ndarray, mu: np.ndarray, *, v: float = 40.0, inertia: float = 1e-6, h: float = TS):
    """(t, v, omega, Tw) whose inversion (one sample per point) gives the pairs (lam[k], mu[k]), k >= 1:
    omega_k = v (1 - lam_k) / r and the torque over [t_{k-1}, t_k] = mu_k r M g - J domega/dt."""
    n = lam.size
    t = np.arange(n) * h
    w = v * (1.0 - lam) / VEH.radius
    tw = np.zeros(n)
    # tw[k] is applied over [t_k, t_{k+1}], so it produces pair k + 1
    tw[:-1] = mu[1:] * RMG - inertia * np.diff(w) / h
    return t, np.full(n, v), w, tw


# ---------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("version", [2, 3])
def test_fmpy_validate_has_zero_problems(fmus, version):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmus[version])) == []


@pytest.mark.parametrize("version", [2, 3])
def test_parity_with_onnxruntime_on_10000_random_windows(fmus, unzipped, model_path, version):
    rng = np.random.default_rng(100 + version)
    n = 10_060  # 1 initialising sample + 10,059 pairs -> 10,010 full windows
    lam = rng.uniform(0.0, 0.97, n)   # below LOCK_SLIP: a locked-wheel pair is not entered (issue 14)
    mu = rng.uniform(0.01, 1.3, n)
    t, v, w, tw = signals_for_pairs(lam, mu)
    veh = Vehicle(inertia=1e-6)
    # the windows the FMU should see, from the Python inversion (an independent implementation)
    pairs = invert_signals(t, v, w, tw, vehicle=veh, sample_period=TS)
    assert pairs["lam"].size == n - 1
    assert np.max(np.abs(pairs["lam"] - lam[1:])) < 1e-12 and np.max(np.abs(pairs["mu"] - mu[1:])) < 1e-9
    x = np.stack([pairs["lam"], pairs["mu"]], axis=1).reshape(-1)
    windows = np.lib.stride_tricks.sliding_window_view(x, 2 * P)[::2]
    expected = ort_predict(model_path, windows)
    assert 0.0 < expected.min() and expected.max() < 1.0  # so that no clamping hides a difference

    fmu = FmuDriver(fmus[version], unzipped[version], {"inertia": 1e-6, **WIDE})
    out = fmu.run(t, v, w, tw)
    fmu.close()
    full = out["window_fill"] == P
    assert full.sum() == windows.shape[0] >= 10_000
    assert out["valid"][full].all() and not out["valid"][~full].any()
    assert np.all(out["slip_opt_hat"][~full] == 0.1)  # fallback_slip_opt until the window is full
    diff = np.abs(out["slip_opt_hat"][full] - expected)
    print(f"FMI {version}: {windows.shape[0]} random windows, max |FMU - onnxruntime| = {diff.max():.2e}")
    assert diff.max() <= 1e-5
    np.testing.assert_allclose(out["mu_meas"][1:], mu[1:], atol=1e-9)
    np.testing.assert_allclose(out["slip_meas"], lam, atol=1e-12)


@pytest.fixture(scope="module")
def closed_loop():
    from optislip.common.friction import get_surface
    from optislip.estimator.reference import simulate_reference

    return simulate_reference(get_surface("wet_asphalt"), controller="smc", step=TS)


@pytest.mark.parametrize("version", [2, 3])
def test_closed_loop_windows_match_python_reference_and_onnxruntime(fmus, unzipped, model_path, closed_loop,
                                                                    version):
    from optislip.estimator.streaming import MLPEstimator

    r = closed_loop
    fmu = FmuDriver(fmus[version], unzipped[version], WIDE)
    out = fmu.run(r["t"], r["v"], r["omega"], r["brake_torque"])
    fmu.close()
    py = MLPEstimator(model_path, **WIDE).run_signals(r["t"], r["v"], r["omega"], r["brake_torque"])
    np.testing.assert_array_equal(out["window_fill"], py["window_fill"])
    np.testing.assert_allclose(out["slip_meas"], py["slip_meas"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["mu_meas"], py["mu_meas"], rtol=0, atol=1e-12)
    # valid and status (issues 4, 14): window full, inputs usable, every pair of the window physically
    # plausible; the Python reference states the same rules (estimator.inversion.classify_pair)
    expected_valid = py["valid"]
    np.testing.assert_array_equal(out["valid"], expected_valid)
    np.testing.assert_array_equal(out["status"], py["status"])
    assert expected_valid.sum() > 5000
    diff = np.abs(out["slip_opt_hat"][expected_valid] - py["slip_opt_hat"][expected_valid])
    print(f"FMI {version}: {expected_valid.sum()} closed-loop windows, max |FMU - onnxruntime| = {diff.max():.2e}")
    assert diff.max() <= 1e-5
    assert np.all(out["slip_opt_hat"][~expected_valid] == 0.1)


def smooth_signals(h: float, duration: float = 0.4):
    n = int(round(duration / h)) + 1
    t = np.arange(n) * h
    v = 60.0 - 5.0 * t
    lam = 0.08 + 0.05 * np.sin(2 * np.pi * 3.0 * t)
    w = v * (1.0 - lam) / VEH.radius
    tw = 3000.0 + 1000.0 * np.cos(2 * np.pi * 2.0 * t)
    return t, v, w, tw


@pytest.mark.parametrize("h", [1e-4, 1e-3, 5e-3, 7e-4, 1.5e-3])
def test_sample_period_under_different_communication_steps(fmus, unzipped, model_path, h):
    """One sample at the first point at or after each n Ts; outputs held in between; same as Python."""
    from optislip.estimator.streaming import MLPEstimator

    t, v, w, tw = smooth_signals(h)
    fmu = FmuDriver(fmus[2], unzipped[2])
    out = fmu.run(t, v, w, tw)
    fmu.close()
    # independent statement of the schedule: a point samples iff it is the first one in a new period
    period_index = np.floor(t / TS + 1e-9)
    sampled = np.r_[True, period_index[1:] > period_index[:-1]]
    changes = np.r_[True, np.diff(out["slip_meas"]) != 0]
    np.testing.assert_array_equal(changes, sampled)
    n_samples = sampled.sum()
    if h <= TS:
        assert n_samples == int(np.floor(t[-1] / TS + 1e-9)) + 1  # one per period, no drift
    else:
        assert n_samples == t.size  # every point samples when the step exceeds the period
    np.testing.assert_array_equal(out["window_fill"], np.minimum(np.cumsum(sampled) - 1, P))
    py = MLPEstimator(model_path).run_signals(t, v, w, tw)
    np.testing.assert_allclose(out["slip_meas"], py["slip_meas"], atol=1e-12, rtol=0)
    np.testing.assert_allclose(out["mu_meas"], py["mu_meas"], atol=1e-12, rtol=0)
    ok = out["valid"]
    assert np.abs(out["slip_opt_hat"][ok] - py["slip_opt_hat"][ok]).max(initial=0.0) <= 1e-5


def test_no_sample_below_min_speed_and_outputs_held(fmus, unzipped):
    t, v, w, tw = smooth_signals(TS, 0.2)
    v = v.copy()
    v[100:150] = 2.0  # below min_speed (3 m/s)
    w = np.where(np.arange(t.size) >= 100, v * 0.9 / VEH.radius, w)
    fmu = FmuDriver(fmus[2], unzipped[2])
    out = fmu.run(t, v, w, tw)
    fmu.close()
    assert np.all(out["slip_meas"][100:150] == out["slip_meas"][99])
    assert np.all(out["window_fill"][100:150] == out["window_fill"][99])
    assert out["slip_meas"][150] != out["slip_meas"][149]


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("bad", [("v_meas", math.nan), ("omega_meas", math.inf), ("omega_meas", -1.0),
                                 ("v_meas", -5.0), ("brake_torque", math.nan), ("brake_torque", -10.0)])
def test_unusable_input_is_flagged_never_crashes_and_never_enters_the_window(fmus, unzipped, version, bad):
    name, value = bad
    t, v, w, tw = smooth_signals(TS, 0.2)
    fmu = FmuDriver(fmus[version], unzipped[version])
    k_bad = 120
    # a bad torque is applied over [t_k, t_k+1] and seen by the sample at t_k+1
    k_flag = k_bad + 1 if name == "brake_torque" else k_bad
    fill_before = None
    res = []
    statuses = []
    for k in range(t.size):
        inputs = {"v_meas": v[k], "omega_meas": w[k], "brake_torque": tw[k]}
        if k == k_bad:
            inputs[name] = value
        fmu.set_inputs(inputs["v_meas"], inputs["omega_meas"], inputs["brake_torque"])
        if k in (k_flag - 1, k_flag):
            statuses.append(fmu.raw_get_status("slip_opt_hat"))  # this get takes the sample
        o = fmu.outputs()
        res.append(o)
        if k == k_bad - 1:
            fill_before = o[4]
        fmu.step(t[k], TS)
    fmu.close()
    hat = np.array([r[0] for r in res])
    valid = np.array([r[3] for r in res])
    fill = np.array([r[4] for r in res])
    assert np.all(np.isfinite(hat)) and np.all(np.isfinite([r[1] for r in res] + [r[2] for r in res]))
    assert statuses == [0, 1]  # OK before, Warning for the sample with unusable inputs
    assert valid[k_flag - 1] and not valid[k_flag] and hat[k_flag] == 0.1
    assert fill[k_flag] == fill_before == P
    warnings = [m for st, m in fmu.messages if st == 1]
    assert len(warnings) == 1 and "not usable" in warnings[0]
    # recovery: the next sample re-initialises the inversion, the one after pushes a pair again
    assert not valid[k_flag + 1] and valid[k_flag + 2]
    assert fill[-1] == P


def test_nan_input_in_a_separate_process_keeps_the_process_alive(fmus, tmp_path):
    """The importing process survives NaN/Inf inputs from its first call (no crash, no abort)."""
    import subprocess
    import sys

    from harness.child import child_env

    script = f"""
import math
from pathlib import Path
from test_slip_estimator_fmu import FmuDriver, unzip
fmu = FmuDriver(Path({str(fmus[2])!r}), unzip(Path({str(fmus[2])!r}), Path({str(tmp_path / 'u')!r})))
for k in range(200):
    fmu.set_inputs(math.nan if k % 3 == 0 else 50.0, math.inf if k % 5 == 0 else 150.0, -1.0 if k % 7 == 0 else 2000.0)
    o = fmu.outputs()
    assert all(math.isfinite(x) for x in o[:3]), o
    fmu.step(k * 1e-3, 1e-3)
fmu.close()
print("alive", o)
"""
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         env=child_env())
    assert res.returncode == 0, res.stderr[-3000:]
    assert "alive" in res.stdout


@pytest.mark.parametrize("version", [2, 3])
def test_state_get_set_and_serialize_carry_the_window(fmus, unzipped, version):
    t, v, w, tw = smooth_signals(TS, 0.3)
    fmu = FmuDriver(fmus[version], unzipped[version])
    k0 = 120

    def run(fmu_, ks):
        res = []
        for k in ks:
            fmu_.set_inputs(v[k], w[k], tw[k])
            res.append(fmu_.outputs())
            fmu_.step(t[k], TS)
        return res

    run(fmu, range(k0))
    state, blob = fmu.save_state()
    first = run(fmu, range(k0, t.size - 1))
    assert first[0][4] == P and first[0][3]  # the window is full, so the state must carry it
    fmu.restore_state(state)
    again = run(fmu, range(k0, t.size - 1))
    assert again == first
    fmu.close()

    other = FmuDriver(fmus[version], unzipped[version], name="restored")
    other.restore_serialized(blob)
    restored = run(other, range(k0, t.size - 1))
    other.close()
    assert restored == first


def test_inversion_reference_agrees_with_sampling_rule():
    """The Python inversion takes exactly the samples the schedule says (guards the reference itself)."""
    inv = ModelInversion(sample_period=TS)
    taken = []
    for k in range(50):
        tk = k * 7e-4
        if inv.communication_point(tk, 50.0, 150.0) is not None:
            taken.append(k)
        inv.do_step(7e-4, 1000.0)
    idx = np.floor(np.arange(50) * 7e-4 / TS + 1e-9)
    expect = [0] + [k for k in range(1, 50) if idx[k] > idx[k - 1]]
    assert taken == expect


@pytest.mark.parametrize("version", [2, 3])
def test_shipped_model_closed_loop_parity(closed_loop, tmp_path, version):
    """The shipped model (when present) through the FMU equals MLPEstimator (onnxruntime) in closed loop."""
    from optislip.cosim.export import ensure_estimator_fmu
    from optislip.estimator.streaming import MLPEstimator
    from optislip.models import DEFAULT_MODEL

    if not Path(DEFAULT_MODEL).is_file():
        pytest.skip("the shipped model models/slip_mlp.onnx is not there yet")
    meta = json.loads(Path(DEFAULT_MODEL).with_suffix(".json").read_text())
    env = meta["training_input_ranges"]
    window = int(meta["input"]["window_pairs"])
    first = int(meta["input"].get("min_window_pairs", window))   # estimates from this many pairs on
    min_speed = meta.get("fmu_start_values", {}).get("min_speed", 3.0)  # the model's FMU default
    fmu_path = ensure_estimator_fmu(DEFAULT_MODEL, version, cache_dir=tmp_path)
    r = closed_loop
    fmu = FmuDriver(fmu_path, unzip(fmu_path, tmp_path / "u"))
    out = fmu.run(r["t"], r["v"], r["omega"], r["brake_torque"])
    fmu.close()
    py = MLPEstimator(DEFAULT_MODEL).run_signals(r["t"], r["v"], r["omega"], r["brake_torque"])
    pairs = invert_signals(r["t"], r["v"], r["omega"], r["brake_torque"], min_speed=min_speed)
    inside = ((pairs["lam"] >= env["lambda"][0]) & (pairs["lam"] <= env["lambda"][1])
              & (pairs["mu"] >= env["mu"][0]) & (pairs["mu"] <= env["mu"][1]))
    n_pairs = np.cumsum(np.isin(r["t"], pairs["t"]))
    expected_valid = np.array([bool(k >= first and inside[max(0, k - window):k].all()) for k in n_pairs]) \
        & py["valid"]
    np.testing.assert_array_equal(out["valid"], expected_valid)
    ok = expected_valid
    assert ok.sum() > 1000
    diff = np.abs(out["slip_opt_hat"][ok] - py["slip_opt_hat"][ok])
    print(f"shipped model, FMI {version}: {ok.sum()} closed-loop windows, max |FMU - onnxruntime| = {diff.max():.2e}")
    assert diff.max() <= 1e-5


@pytest.mark.parametrize("version", [2, 3])
def test_shipped_model_parity_on_10000_random_windows(tmp_path, version):
    """The shipped model: >= 10,000 random windows inside its training envelope, FMU vs onnxruntime."""
    from optislip.cosim.export import ensure_estimator_fmu
    from optislip.models import DEFAULT_MODEL

    if not Path(DEFAULT_MODEL).is_file():
        pytest.skip("the shipped model models/slip_mlp.onnx is not there yet")
    meta = json.loads(Path(DEFAULT_MODEL).with_suffix(".json").read_text())
    env = meta["training_input_ranges"]
    window = int(meta["input"]["window_pairs"])
    rng = np.random.default_rng(7 + version)
    n = 10_001 + window
    # inside the training envelope and physically plausible (issue 14: no lock, mu <= 1.3)
    lam = rng.uniform(max(env["lambda"][0], 0.0), min(env["lambda"][1], 0.97), n)
    mu = rng.uniform(max(env["mu"][0], 0.01), min(env["mu"][1], 1.3), n)
    t, v, w, tw = signals_for_pairs(lam, mu)
    pairs = invert_signals(t, v, w, tw, vehicle=Vehicle(inertia=1e-6), sample_period=TS)
    x = np.stack([pairs["lam"], pairs["mu"]], axis=1).reshape(-1)
    windows = np.lib.stride_tricks.sliding_window_view(x, 2 * window)[::2]
    inside = np.all((windows[:, 0::2] >= env["lambda"][0]) & (windows[:, 0::2] <= env["lambda"][1])
                    & (windows[:, 1::2] >= env["mu"][0]) & (windows[:, 1::2] <= env["mu"][1]), axis=1)
    expected = np.clip(ort_predict(Path(DEFAULT_MODEL), windows), 0.0, 1.0)
    fmu_path = ensure_estimator_fmu(DEFAULT_MODEL, version, cache_dir=tmp_path)
    fmu = FmuDriver(fmu_path, unzip(fmu_path, tmp_path / "u"), {"inertia": 1e-6, **WIDE})
    out = fmu.run(t, v, w, tw)
    fmu.close()
    full = out["window_fill"] == window
    assert full.sum() == windows.shape[0] >= 10_000
    np.testing.assert_array_equal(out["valid"][full], inside)
    assert inside.sum() >= 10_000 * 0.99  # the inverted pairs differ from the drawn ones by < 1e-9
    diff = np.abs(out["slip_opt_hat"][full][inside] - expected[inside])
    print(f"shipped model, FMI {version}: {inside.sum()} random windows, max |FMU - onnxruntime| = {diff.max():.2e}")
    assert diff.max() <= 1e-5


# ---------------------------------------------------------------------------------- partial windows at onset


def partial_window_mlp(path: Path, window: int, min_pairs: int) -> Path:
    """A random paper-shaped MLP declaring ``min_window_pairs`` (estimates from a partial window)."""
    import onnx

    random_paper_mlp(path, seed=7, window=window)
    model = onnx.load(str(path))
    prop = model.metadata_props.add()
    prop.key, prop.value = "min_window_pairs", str(min_pairs)
    onnx.save(model, str(path))
    path.with_suffix(".json").unlink()  # the SHA in it no longer matches; the ONNX property is what counts
    return path


@pytest.mark.parametrize("version", [2, 3])
def test_partial_window_estimates_equal_onnxruntime_on_padded_windows(tmp_path, version):
    """A model with min_window_pairs = k estimates from k pairs on; until the window is full its missing old
    positions hold the oldest pair. FMU = onnxruntime on windows padded in Python = the streaming estimator."""
    from optislip.cosim.export import export_estimator_fmu
    from optislip.estimator.onnx_model import pad_partial_window
    from optislip.estimator.streaming import MLPEstimator

    Pw, k = 12, 4
    model = partial_window_mlp(tmp_path / "partial.onnx", Pw, k)
    fmu_path = export_estimator_fmu(model, tmp_path / f"partial{version}.fmu", version, log=None)
    rng = np.random.default_rng(11)
    n = 40
    lam, mu = rng.uniform(0.0, 0.97, n), rng.uniform(0.01, 1.3, n)  # below LOCK_SLIP (issue 14)
    t, v, w, tw = signals_for_pairs(lam, mu)
    fmu = FmuDriver(fmu_path, unzip(fmu_path, tmp_path / f"u{version}"), {"inertia": 1e-6, **WIDE})
    out = fmu.run(t, v, w, tw)
    fmu.close()
    pairs = np.stack([lam[1:], mu[1:]], axis=1)   # pair j arrives at point j + 1
    windows = np.stack([pad_partial_window(pairs[max(0, j - Pw + 1):j + 1], Pw).reshape(-1)
                        for j in range(n - 1)])
    expected = ort_predict(model, windows)
    fill = out["window_fill"][1:]
    np.testing.assert_array_equal(fill, np.minimum(np.arange(1, n), Pw))
    est = fill >= k
    np.testing.assert_array_equal(out["valid"][1:], est)
    assert np.all(out["slip_opt_hat"][1:][~est] == 0.1) and out["slip_opt_hat"][0] == 0.1
    assert np.abs(out["slip_opt_hat"][1:][est] - expected[est]).max() <= 1e-5
    assert np.any(est & (fill < Pw))   # partial windows were exercised
    py = MLPEstimator(model, Vehicle(inertia=1e-6), **WIDE).run_signals(t, v, w, tw)
    np.testing.assert_allclose(out["slip_opt_hat"], py["slip_opt_hat"], rtol=0, atol=1e-5)


@pytest.mark.parametrize("bad", ["0", "13", "four", "-2"])
def test_export_refuses_a_minimum_fill_outside_one_to_p(tmp_path, bad):
    import onnx

    from optislip.cosim.export import export_estimator_fmu

    model = random_paper_mlp(tmp_path / "m.onnx", window=12)
    m = onnx.load(str(model))
    prop = m.metadata_props.add()
    prop.key, prop.value = "min_window_pairs", bad
    onnx.save(m, str(model))
    model.with_suffix(".json").unlink()
    with pytest.raises(ValueError, match=rf"min_window_pairs = '{bad}'.*1 \.\. P = 12"):
        export_estimator_fmu(model, tmp_path / "m.fmu", 2, log=None)


# ---------------------------------------------------------------------------------- window-slope front-end


@pytest.mark.parametrize("version", [2, 3])
def test_slope_feature_model_fmu_equals_onnxruntime_on_moving_and_creeping_windows(tmp_path, version):
    """A model with the estimator.features front-end (a DAG: fan-out, tensor x tensor products, a division)
    runs in the FMU as generated C and equals onnxruntime, also on windows whose slip moves by 1e-6 per
    sample, where the slope is a ratio of tiny numbers."""
    torch = pytest.importorskip("torch")
    import onnx

    from optislip.cosim.export import export_estimator_fmu
    from optislip.estimator.features import build_slope_net, slope_net_onnx

    torch.manual_seed(3)
    mean = np.tile(np.array([0.15, 0.6], np.float32), P)
    std = np.tile(np.array([0.2, 0.3], np.float32), P)
    net = build_slope_net(P, [64, 32], "relu", mean, std).eval()
    with torch.no_grad():
        net.rest[-1].bias.fill_(0.15)
        net.rest[-1].weight.mul_(0.1)
    model = tmp_path / "slope.onnx"
    onnx.save(slope_net_onnx(net, P, "relu"), str(model))
    rng = np.random.default_rng(21 + version)
    n = 600
    lam = np.concatenate([rng.uniform(0.02, 0.9, n),                                 # jumping
                          0.13 + np.cumsum(rng.normal(0.0, 1e-6, n)),                # creeping
                          np.full(n // 2, 0.9)])  # constant (zero slip variance; 1.0 is now a locked wheel, held)
    mu = np.concatenate([rng.uniform(0.05, 1.2, n), 0.8 + 0.3 * (lam[n:2 * n] - 0.13), np.full(n // 2, 1.17)])
    t, v, w, tw = signals_for_pairs(lam, mu)
    pairs = invert_signals(t, v, w, tw, vehicle=Vehicle(inertia=1e-6), sample_period=TS)
    x = np.stack([pairs["lam"], pairs["mu"]], axis=1).reshape(-1)
    windows = np.lib.stride_tricks.sliding_window_view(x, 2 * P)[::2]
    fmu_path = export_estimator_fmu(model, tmp_path / f"slope{version}.fmu", version, log=None)
    fmu = FmuDriver(fmu_path, unzip(fmu_path, tmp_path / f"u{version}"), {"inertia": 1e-6, **WIDE})
    out = fmu.run(t, v, w, tw)
    fmu.close()
    full = out["window_fill"] == P
    assert full.sum() == windows.shape[0]
    diff = np.abs(out["slip_opt_hat"][full] - np.clip(ort_predict(model, windows), 0.0, 1.0))
    print(f"slope-feature model, FMI {version}: {full.sum()} windows, max |FMU - onnxruntime| = {diff.max():.2e}")
    assert diff.max() <= 1e-5
