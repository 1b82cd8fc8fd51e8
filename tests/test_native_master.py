"""The native stepping backend (cosim/native.py + cosim/native/stepper.c) against the Python loop.

Both backends run the same plan with the same FMI calls in the same order, so every RunResult must be
bit-identical: all signals, time grid, step count, stop flag and FMU messages. Also: an FMU error mid-run
raises the same FMUCallError, the record grows across its buffer boundary, the kernel cache is atomic.
"""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from optislip.cosim import native
from optislip.cosim.master import FMUCallError, Master, RunResult
from optislip.cosim.scenarios import scenario_from_dict
from optislip.cosim.system import Component, Connection, System, braking_system, runway_start_values

# The run tests need the kernel (a C compiler); the error-path tests of the build do not.
needs_kernel = pytest.mark.skipif(not native.available(),
                                  reason=f"native kernel unavailable: {native.unavailable_reason()}")


def short(v0: float = 20.0, segments: list | None = None):
    """A 20 m/s scenario with a time switch and a distance switch (about 2.5-3.5 k steps)."""
    segs = segments or [{"surface": "dry_asphalt", "until_time": 0.3}, {"surface": "snow", "until_distance": 12.0},
                        {"surface": "wet_asphalt"}]
    return scenario_from_dict({"name": "native-short", "v0": v0, "segments": segs})


def fmus_of(built_fmus: dict, v: int) -> dict[str, Path]:
    """{model name: FMU path} of one FMI version from the session's ``built_fmus``."""
    return {name: Path(p) for (name, ver), p in built_fmus.items() if ver == v}


def assert_identical(a: RunResult, b: RunResult) -> None:
    """Bit-identical runs: every field but the timings and the backend label."""
    assert (a.steps, a.stopped, a.system) == (b.steps, b.stopped, b.system)
    np.testing.assert_array_equal(a.t, b.t)
    assert list(a.signals) == list(b.signals)
    for key in a.signals:
        # bytes, not values: NaN equals NaN bit for bit, and -0.0 differs from 0.0
        assert a.signals[key].tobytes() == b.signals[key].tobytes(), key
    assert a.messages == b.messages


def both(system: System, max_steps: int | None = None, **kw) -> tuple[RunResult, RunResult]:
    """The same system run by the Python loop and by the native kernel (``kw``: Master options)."""
    py = Master(system, backend="python", **kw).run(max_steps=max_steps)
    nat = Master(system, backend="native", **kw).run(max_steps=max_steps)
    assert (py.backend, nat.backend) == ("python", "native")
    return py, nat


@needs_kernel
@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("v", [2, 3])
@pytest.mark.parametrize("controller,estimator", [("smc", "oracle"), ("pi", "rls"), ("smc", "mlp"), ("none", "rls")])
def test_native_equals_python_bit_for_bit(built_fmus, v, coupling, controller, estimator):
    fmus = fmus_of(built_fmus, v)
    if estimator == "mlp" and "slip_estimator" not in fmus:
        pytest.skip("slip_estimator FMU not built (no trained model)")
    system = braking_system(short(), controller=controller, estimator=estimator, fmi_version=v, fmus=fmus,
                            coupling=coupling)
    py, nat = both(system, record=["plant.mu", "plant.stopped"])
    assert py.stopped and py.steps > 1000
    assert_identical(py, nat)


@needs_kernel
@pytest.mark.parametrize("v", [2, 3])
def test_open_loop_with_observers_and_record_of_ints(built_fmus, v):
    """Open loop with two estimators side by side; Int32 (window_fill, segment) and Boolean outputs recorded."""
    fmus = fmus_of(built_fmus, v)
    if "slip_estimator" not in fmus:
        pytest.skip("slip_estimator FMU not built (no trained model)")
    system = braking_system(short(), controller="none", estimator="mlp", observers=("rls",), fmi_version=v,
                            fmus=fmus)
    rec = ["runway.segment", "estimator.window_fill", "estimator.valid", "estimator_rls.window_fill"]
    py, nat = both(system, record=rec)
    assert_identical(py, nat)
    assert py.signals["runway.segment"][-1] == 3.0 and py.signals["estimator_rls.window_fill"][-1] > 0


@needs_kernel
@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("v", [2, 3])
def test_record_growth_across_the_buffer_boundary(built_fmus, v, coupling):
    """A 7-row initial record grows ~9 times; under Gauss-Seidel the loop resumes mid-step each time."""
    fmus = fmus_of(built_fmus, v)
    system = braking_system(short(), controller="smc", estimator="rls", fmi_version=v, fmus=fmus, coupling=coupling)
    py, nat = both(system, capacity=7)
    assert_identical(py, nat)
    full = Master(system, backend="native").run()  # no growth (60 s of rows preallocated)
    np.testing.assert_array_equal(full.signals["plant.v"], nat.signals["plant.v"])
    np.testing.assert_array_equal(full.signals["plant.x"], nat.signals["plant.x"])


@needs_kernel
@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
def test_no_stop_signal_and_max_steps(built_fmus, coupling):
    """Without a stop signal the run ends at stop_time / max_steps; both backends end alike."""
    fmus = fmus_of(built_fmus, 2)
    system = braking_system(short(), controller="smc", estimator="oracle", fmus=fmus, coupling=coupling)
    system = replace(system, stop_signal=None, stop_time=0.25)
    py, nat = both(system, capacity=10)
    assert_identical(py, nat)
    assert (py.steps, py.stopped) == (250, False)
    py, nat = both(system, capacity=10, max_steps=37)
    assert_identical(py, nat)
    assert nat.steps == 37


@needs_kernel
def test_jacobi_init_passes_are_kept(built_fmus):
    fmus = fmus_of(built_fmus, 2)
    system = braking_system(short(), controller="smc", estimator="rls", fmus=fmus, coupling="jacobi")
    one_py, one_nat = both(system, jacobi_init_passes=1)
    assert_identical(one_py, one_nat)
    many_py, many_nat = both(system)  # default: one pass per instance
    assert_identical(many_py, many_nat)
    # the number of passes matters (the torque at t = 0 settles only after the second pass), so a kernel
    # that ignored it would fail the comparisons above
    assert one_nat.signals["controller.brake_torque"][0] != many_nat.signals["controller.brake_torque"][0]


@needs_kernel
@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("v", [2, 3])
def test_fmu_error_mid_run_raises_the_same_error(built_fmus, v, coupling):
    """The runway's mf_E (negative from t = 0.05 s) wired to the plant's torque: the plant's SetReal fails."""
    fmus = fmus_of(built_fmus, v)
    sc = short(segments=[{"magic_formula": {"B": 10.0, "C": 1.9, "D": 1.0, "E": 0.5}, "until_time": 0.05},
                         {"magic_formula": {"B": 10.0, "C": 1.9, "D": 1.0, "E": -2.0}}])
    system = System("miswired", (Component("plant", fmus["quarter_car"], {"v0": 20.0}),
                                 Component("runway", fmus["runway"], runway_start_values(sc))),
                    (Connection(("plant", "x"), ("runway", "x")),
                     Connection(("runway", "mf_E"), ("plant", "brake_torque"))),
                    order=("plant", "runway"), coupling=coupling)
    errors = {}
    for backend in ("python", "native"):
        with pytest.raises(FMUCallError) as info:
            Master(system, backend=backend, capacity=20).run()
        errors[backend] = str(info.value)
    call = "fmi3SetFloat64" if v == 3 else "fmi2SetReal"
    msg = errors["native"]
    assert "plant (quarter_car" in msg and f"{call} returned Error" in msg and "t = 0.05" in msg, msg
    assert errors["native"] == errors["python"]
    # the process and the kernel are fine afterwards
    ok = braking_system(short(), controller="smc", estimator="oracle", fmi_version=v, fmus=fmus)
    assert Master(ok, backend="native").run().stopped


@needs_kernel
def test_backend_option(built_fmus):
    fmus = fmus_of(built_fmus, 2)
    system = braking_system(short(), controller="smc", estimator="oracle", fmus=fmus)
    with pytest.raises(ValueError, match="backend must be one of auto, python, native"):
        Master(system, backend="fortran")
    m = Master(system)  # auto: native here (the module is skipped when the kernel is unavailable)
    r = m.run()
    assert (r.backend, m.backend_used) == ("native", "native")
    assert Master(system).run(bare=True).backend == "python"  # bare runs stay on the Python loop


@needs_kernel
def test_two_native_runs_in_two_threads(built_fmus):
    """The kernel holds no state: two runs at once (ctypes releases the GIL) equal the sequential runs."""
    fmus = fmus_of(built_fmus, 2)
    systems = [braking_system(short(v0=v0), controller="smc", estimator="rls", fmus=fmus) for v0 in (18.0, 22.0)]
    seq = [Master(s, backend="native").run() for s in systems]
    out: dict[int, RunResult] = {}
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            out[i] = Master(systems[i], backend="native").run()
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    for i in range(2):
        assert_identical(seq[i], out[i])


@needs_kernel
def test_kernel_cache_is_built_once_and_atomically(tmp_path):
    """Two builders at once into an empty cache: one library, no temporary folder left behind."""
    paths: list[Path] = []
    errors: list[BaseException] = []

    def build() -> None:
        try:
            paths.append(native.build_kernel(tmp_path))
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=build) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors
    assert paths[0] == paths[1] == tmp_path / native.kernel_hash() / "stepper.so"
    assert paths[0].is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [native.kernel_hash()]
    mtime = paths[0].stat().st_mtime_ns
    assert native.build_kernel(tmp_path) == paths[0] and paths[0].stat().st_mtime_ns == mtime  # cached


def test_missing_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "no-such-cc-optislip")
    with pytest.raises(native.NativeBackendError, match="no C compiler 'no-such-cc-optislip'"):
        native.build_kernel(tmp_path)


def test_compiler_error_is_reported(tmp_path, monkeypatch):
    """A compiler that fails (here: `false`) gives the command and its exit status."""
    monkeypatch.setenv("CC", "false")
    with pytest.raises(native.NativeBackendError, match=r"exited with 1"):
        native.build_kernel(tmp_path)
    assert list(tmp_path.iterdir()) == []  # the temporary build folder is gone
