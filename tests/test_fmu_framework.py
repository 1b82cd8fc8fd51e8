"""The FMI framework (fmu_sources/framework), black-box through the built FMUs, FMI 2 and 3:
state machine, argument checks, logging, FMU state get/set/serialize, reset, independent instances."""

from __future__ import annotations

import ctypes
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from optislip import fmu_sources
from harness.child import child_env
from harness.slave import FMICallException, Slave

VERSIONS = (2, 3)
MODELS = ("quarter_car", "slip_controller", "runway", "wheel")
H = 1e-3


def plant(built_fmus, v: int, name: str = "plant", **params) -> Slave:
    return Slave(built_fmus[("quarter_car", v)], name).init(params)


def run_plant(p: Slave, k0: int, n: int, torque=lambda k: 3000.0 + 2000.0 * ((k // 100) % 2)) -> list[tuple]:
    """n communication steps from k0 with a torque schedule; returns the outputs after each step (exact)."""
    rows = []
    for k in range(k0, k0 + n):
        p.set(brake_torque=torque(k))
        p.step(k * H, H)
        rows.append(tuple(p.get("v", "omega", "x", "slip", "mu", "v_meas", "omega_meas")))
    return rows


# ---- state machine ----

@pytest.mark.parametrize("v", VERSIONS)
def test_do_step_before_initialization_is_an_error(built_fmus, v):
    p = Slave(built_fmus[("quarter_car", v)], "plant")
    with pytest.raises(FMICallException):
        p.step(0.0, H)
    assert "not allowed in state Instantiated" in p.last_error()
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_calls_after_an_error_are_rejected_until_reset(built_fmus, v):
    p = plant(built_fmus, v)
    with pytest.raises(FMICallException):
        p.step(0.0, -H)
    assert "step size > 0" in p.last_error()
    with pytest.raises(FMICallException):
        p.step(0.0, H)
    assert "state Error" in p.last_error()
    with pytest.raises(FMICallException):
        p.set(brake_torque=1.0)
    p.reset()
    p.init()
    p.step(0.0, H)  # usable again
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("t,ok", [(0.0, True), (1e-13, True), (-1e-13, True), (1e-6, False), (H, False)])
def test_communication_point_check(built_fmus, v, t, ok):
    p = plant(built_fmus, v)
    if ok:
        p.step(t, H)
        p.step(t + H + 1e-15, H)  # roundoff of an accumulating master is accepted
    else:
        with pytest.raises(FMICallException):
            p.step(t, H)
        assert "does not match" in p.last_error()
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_setting_outputs_and_fixed_parameters(built_fmus, v):
    p = plant(built_fmus, v)
    with pytest.raises(FMICallException):
        p.set(v=3.0)
    assert "'v' is an output" in p.last_error()
    p.close()
    p = plant(built_fmus, v)
    with pytest.raises(FMICallException):
        p.set(mass=1000.0)
    assert "fixed parameter 'mass'" in p.last_error()
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_unknown_value_reference_and_wrong_type(built_fmus, v):
    p = plant(built_fmus, v)
    get = p.fmu.getReal if v == 2 else p.fmu.getFloat64
    with pytest.raises(FMICallException):
        get([9999])
    assert "unknown value reference 9999" in p.last_error()
    p.close()
    p = plant(built_fmus, v)
    get = p.fmu.getReal if v == 2 else p.fmu.getFloat64
    with pytest.raises(FMICallException):
        get([p.vars["friction_model"].valueReference])  # an Int32 read as a Float64
    assert "friction_model" in p.last_error()
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_stop_time_enforced(built_fmus, v):
    p = Slave(built_fmus[("quarter_car", v)], "plant")
    if v == 2:
        p.fmu.setupExperiment(startTime=0.0, stopTime=2 * H)
        p.fmu.enterInitializationMode()
    else:
        p.fmu.enterInitializationMode(startTime=0.0, stopTime=2 * H)
    p.fmu.exitInitializationMode()
    p.step(0.0, H)
    p.step(H, H)
    with pytest.raises(FMICallException):
        p.step(2 * H, H)
    assert "stop time" in p.last_error()
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_null_pointers_and_null_instances(built_fmus, v):
    """The C API never dereferences NULL: error status, the process stays alive."""
    p = plant(built_fmus, v)
    dll, c = p.dll, p.component
    dbl = ctypes.c_double
    if v == 2:
        assert dll.fmi2DoStep(None, dbl(0.0), dbl(H), 1) == 3
        assert dll.fmi2GetReal(None, None, ctypes.c_size_t(1), None) == 3
        assert dll.fmi2GetReal(c, None, ctypes.c_size_t(1), None) == 3
        assert dll.fmi2SetReal(c, None, ctypes.c_size_t(2), None) == 3
        assert dll.fmi2GetFMUstate(c, None) == 3
        assert dll.fmi2DeSerializeFMUstate(c, None, ctypes.c_size_t(10), None) == 3
        assert dll.fmi2Terminate(None) == 3
        dll.fmi2FreeInstance(None)
    else:
        assert dll.fmi3DoStep(None, dbl(0.0), dbl(H), True, None, None, None, None) == 3
        assert dll.fmi3GetFloat64(None, None, ctypes.c_size_t(1), None, ctypes.c_size_t(1)) == 3
        assert dll.fmi3GetFloat64(c, None, ctypes.c_size_t(1), None, ctypes.c_size_t(1)) == 3
        assert dll.fmi3DoStep(c, dbl(0.0), dbl(H), True, None, None, None, None) == 3
        assert dll.fmi3Terminate(None) == 3
        dll.fmi3FreeInstance(None)
    assert p.messages, "the errors on a live instance were logged"
    p.close()


def test_fmi3_value_count_must_match(built_fmus):
    p = plant(built_fmus, 3)
    vr = (ctypes.c_uint32 * 1)(p.vars["v"].valueReference)
    out = (ctypes.c_double * 2)()
    assert p.dll.fmi3GetFloat64(p.component, vr, ctypes.c_size_t(1), out, ctypes.c_size_t(2)) == 3
    assert "nValues = 2" in p.last_error()
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_wrong_instantiation_token(built_fmus, v):
    with pytest.raises(Exception, match="instantiate"):
        Slave(built_fmus[("quarter_car", v)], "plant", token="{00000000-0000-0000-0000-000000000000}")


@pytest.mark.parametrize("v", VERSIONS)
def test_logging_only_when_on_but_errors_always(built_fmus, v):
    """Info messages (the plant reports its stop) need loggingOn; errors are logged regardless."""
    path = built_fmus[("quarter_car", v)]
    for logging_on in (True, False):
        p = Slave(path, "plant", logging_on=logging_on).init({"v0": 1.5})
        p.set(brake_torque=3000.0)
        for k in range(200):
            p.step(k * H, H)
        infos = [m for s, m in p.messages if s == 0]
        assert bool(infos) == logging_on and all("stopped at" in m for m in infos)
        with pytest.raises(FMICallException):
            p.set(brake_torque=float("nan"))
        assert [s for s, _ in p.messages if s != 0] == [3]
        p.close()
    p = Slave(path, "plant", logging_on=True)
    p.fmu.setDebugLogging(True, ["logStatusError"])  # categories filter the info messages out
    p.init({"v0": 1.5})
    p.set(brake_torque=3000.0)
    for k in range(200):
        p.step(k * H, H)
    assert p.get1("stopped")
    assert not [m for s, m in p.messages if s == 0]
    with pytest.raises(FMICallException):
        p.fmu.setDebugLogging(True, ["noSuchCategory"])
    assert "noSuchCategory" in p.last_error()
    p.close()


# ---- FMU state ----

@pytest.mark.parametrize("v", VERSIONS)
def test_get_set_state_is_bit_identical(built_fmus, v):
    p = plant(built_fmus, v, speed_noise_std=0.1, wheel_speed_noise_std=0.3, noise_seed=5)
    run_plant(p, 0, 300)
    state = p.fmu.getFMUState()
    first = run_plant(p, 300, 400)
    p.fmu.setFMUState(state)
    second = run_plant(p, 300, 400)
    p.fmu.freeFMUState(state)
    p.close()
    assert first == second  # exact equality of every double


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("model", MODELS)
def test_state_round_trip_every_model(built_fmus, v, model):
    s = Slave(built_fmus[(model, v)], model).init()
    state = s.fmu.getFMUState()
    data = s.fmu.serializeFMUState(state)
    restored = s.fmu.deserializeFMUState(data)
    s.fmu.setFMUState(restored)
    assert s.fmu.serializeFMUState(restored) == data
    s.close()


CHILD = textwrap.dedent("""
    import json, sys
    from harness.slave import Slave
    from test_fmu_framework import run_plant
    path, state_file, k0, n = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    p = Slave(path, "fresh")
    state = p.fmu.deserializeFMUState(open(state_file, "rb").read())
    p.fmu.setFMUState(state)
    rows = run_plant(p, k0, n)
    p.close()
    print(json.dumps([[x.hex() for x in r] for r in rows]))
""")


@pytest.mark.parametrize("v", VERSIONS)
def test_serialized_state_continues_in_a_fresh_process(built_fmus, v, tmp_path):
    p = plant(built_fmus, v, speed_noise_std=0.2, noise_seed=11)
    run_plant(p, 0, 500)
    state_file = tmp_path / "state.bin"
    state_file.write_bytes(p.fmu.serializeFMUState(p.fmu.getFMUState()))
    uninterrupted = run_plant(p, 500, 300)
    p.close()
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    proc = subprocess.run([sys.executable, str(script), str(built_fmus[("quarter_car", v)]),
                           str(state_file), "500", "300"], capture_output=True, text=True, timeout=120, env=child_env())
    assert proc.returncode == 0, proc.stderr
    child = [tuple(float.fromhex(x) for x in r) for r in json.loads(proc.stdout.strip().splitlines()[-1])]
    assert child == uninterrupted


@pytest.mark.parametrize("v", VERSIONS)
def test_bad_serialized_states_are_rejected(built_fmus, v):
    p = plant(built_fmus, v)
    data = p.fmu.serializeFMUState(p.fmu.getFMUState())
    c = Slave(built_fmus[("slip_controller", v)], "controller").init()
    other = c.fmu.serializeFMUState(c.fmu.getFMUState())
    c.close()
    cases = {
        "truncated": (data[:-8], "expected"),
        "magic": (b"XXXX" + data[4:], "magic"),
        "version": (data[:4] + b"\x09\x00\x00\x00" + data[8:], "version"),
    }
    if len(other) == len(data):
        cases["other model"] = (other, "another model")
    else:
        cases["other model"] = (other, "expected")
    for what, (blob, msg) in cases.items():
        q = plant(built_fmus, v, "q")
        with pytest.raises(FMICallException):
            q.fmu.deserializeFMUState(blob)
        assert msg in q.last_error(), (what, q.messages)
        q.close()
    # a token mismatch with the right size: patch the token hash (offset 12)
    q = plant(built_fmus, v, "q")
    with pytest.raises(FMICallException):
        q.fmu.deserializeFMUState(data[:12] + bytes(b ^ 0xFF for b in data[12:16]) + data[16:])
    assert "another model" in q.last_error()
    q.close()
    p.close()


# ---- instances and reset ----

@pytest.mark.parametrize("v", VERSIONS)
def test_two_instances_are_independent(built_fmus, v):
    solo_a = run_plant(plant(built_fmus, v, "a"), 0, 300, torque=lambda k: 3000.0)
    solo_b = run_plant(plant(built_fmus, v, "b", v0=50.0), 0, 300, torque=lambda k: 5000.0)
    a, b = plant(built_fmus, v, "a"), plant(built_fmus, v, "b", v0=50.0)
    rows_a, rows_b = [], []
    for k in range(300):  # interleaved
        rows_a += run_plant(a, k, 1, torque=lambda k: 3000.0)
        rows_b += run_plant(b, k, 1, torque=lambda k: 5000.0)
    a.close()
    b.close()
    assert rows_a == solo_a and rows_b == solo_b


@pytest.mark.parametrize("v", VERSIONS)
def test_reset_and_reinitialize(built_fmus, v):
    p = plant(built_fmus, v, v0=60.0, noise_seed=3, speed_noise_std=0.1)
    first = run_plant(p, 0, 200)
    p.reset()
    assert p.get1("v0") == 80.0  # start values are back
    p.init({"v0": 60.0, "noise_seed": 3, "speed_noise_std": 0.1})
    assert run_plant(p, 0, 200) == first
    p.close()


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("model", MODELS)
def test_every_model_runs_the_default_experiment_life_cycle(built_fmus, v, model):
    """instantiate -> init -> doStep -> terminate -> free, then a second instantiation (compliance checklist)."""
    for _ in range(2):
        s = Slave(built_fmus[(model, v)], model).init()
        for k in range(10):
            s.step(k * H, H)
        s.close()


def test_fmi3_time_is_value_reference_zero(built_fmus):
    p = plant(built_fmus, 3)
    for k in range(3):
        p.step(k * H, H)
    assert p.fmu.getFloat64([0]) == [pytest.approx(3 * H)]
    with pytest.raises(FMICallException):
        p.fmu.setFloat64([0], [1.0])
    assert "'time' cannot be set" in p.last_error()
    p.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1.0, 2.0)),
       name=st.sampled_from(["smc_beta", "schedule_min_ratio", "kp", "brake_request", "slip"]))
def test_set_accepts_exactly_the_finite_in_range_values(built_fmus, value, name):
    """Property: a set succeeds iff the value is finite and inside model.toml's [min, max]; else nothing changes."""
    import math

    row = {r["name"]: r for r in fmu_sources.variable_table("slip_controller")}[name]
    ok = math.isfinite(value) and row.get("min", -math.inf) <= value <= row.get("max", math.inf)
    c = Slave(built_fmus[("slip_controller", 2)], "c").init()
    before = c.get1(name)
    if ok:
        c.set(**{name: value})
        assert c.get1(name) == value
    else:
        with pytest.raises(FMICallException):
            c.set(**{name: value})
        assert name in c.last_error()
        assert c.get1(name) == before
    c.close()
