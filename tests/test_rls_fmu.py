"""The rls_estimator FMU: the C RLS matches the Python RLS (estimator/rls.py) on the same input sequence."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from optislip.estimator import rls
from optislip.estimator.rls import RLSEstimator

from test_slip_estimator_fmu import FmuDriver, smooth_signals, unzip  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")

TS = 1e-3


@pytest.fixture(scope="module")
def rls_fmus(tmp_path_factory) -> dict[int, tuple[Path, Path]]:
    from optislip.cosim.build import build_fmu
    from optislip.fmu_sources import model_dir

    d = tmp_path_factory.mktemp("rls")
    out = {}
    for v in (2, 3):
        fmu = build_fmu(model_dir("rls_estimator"), d / f"rls{v}.fmu", v)
        out[v] = (fmu, unzip(fmu, d / f"u{v}"))
    return out


@pytest.fixture(scope="module")
def runs():
    from optislip.common.friction import get_surface
    from optislip.estimator.reference import simulate_reference

    return {"dry": simulate_reference(get_surface("dry_asphalt"), controller="smc", step=TS),
            "snow_open_loop": {k: v[:12_000] for k, v in simulate_reference(  # first 12 s are plenty
                get_surface("snow"), controller="none", brake_request=1500.0, step=TS).items()}}


def test_model_toml_defaults_are_the_python_constants():
    from optislip.fmu_sources import start_values

    sv = start_values("rls_estimator")
    pairs = {"forgetting": rls.FORGETTING, "rate_a1": rls.A1, "rate_a2": rls.A2, "p0": rls.P0,
             "trace_max": rls.TRACE_MAX, "lambda_min": rls.LAMBDA_MIN, "rate_limit": rls.RATE_LIMIT,
             "initial_slip_opt": rls.INITIAL_SLIP_OPT, "dither_amplitude": rls.DITHER_AMPLITUDE,
             "dither_frequency": rls.DITHER_FREQUENCY}
    for name, value in pairs.items():
        assert sv[name] == value, name
    np.testing.assert_allclose([sv["theta0_1"], sv["theta0_2"], sv["theta0_3"]], rls.THETA0, rtol=0, atol=1e-12)
    assert sv["dither"] is False
    # the common estimator interface is the same as slip_estimator's (less the MLP's own output low-pass,
    # static-window hold and peak tracking, docs/contracts.md)
    own = ("output_tau", "hold_slip_spread", "peak_tracking", "probe_amplitude", "probe_frequency", "tracking_tau",
           "onset_slip")
    est = {v["name"]: (v["vr"], v["causality"], v.get("unit")) for v in __import__("fmu_sources").variable_table(
        "slip_estimator") if v["name"] not in own}
    mine = {v["name"]: (v["vr"], v["causality"], v.get("unit")) for v in __import__("fmu_sources").variable_table(
        "rls_estimator")}
    assert all(mine[name] == spec for name, spec in est.items())


def _compare(out: dict, py: dict, label: str) -> None:
    np.testing.assert_array_equal(out["valid"], py["valid"])
    np.testing.assert_array_equal(out["window_fill"], py["window_fill"])
    np.testing.assert_allclose(out["slip_meas"], py["slip_meas"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["mu_meas"], py["mu_meas"], rtol=0, atol=1e-12)
    diff = np.abs(out["slip_opt_hat"] - py["slip_opt_hat"])
    print(f"{label}: {len(diff)} points, {py['window_fill'][-1]} RLS updates, max |C - Python| slip_opt_hat = "
          f"{diff.max():.2e}")
    assert diff.max() <= 1e-9


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("dither", [False, True])
def test_c_rls_matches_python_rls_on_a_closed_loop_run(rls_fmus, runs, version, dither):
    r = runs["dry"]
    fmu = FmuDriver(*rls_fmus[version], {"dither": dither})
    out = fmu.run(r["t"], r["v"], r["omega"], r["brake_torque"])
    fmu.close()
    py = RLSEstimator(dither=dither).run_signals(r["t"], r["v"], r["omega"], r["brake_torque"])
    _compare(out, py, f"FMI {version} dry closed loop, dither {dither}")
    assert py["window_fill"][-1] > 5000  # the RLS really ran
    if dither:  # the dither is visible in the output
        assert np.ptp(np.diff(out["slip_opt_hat"])) > 0


def test_c_rls_matches_python_with_non_default_parameters(rls_fmus, runs):
    r = runs["snow_open_loop"]
    params = {"forgetting": 0.98, "rate_a1": 20.0, "rate_a2": 90.0, "p0": 3.0, "trace_max": 50.0,
              "lambda_min": 0.01, "rate_limit": 2.5, "initial_slip_opt": 0.2, "theta0_1": 0.3, "theta0_2": 0.1,
              "theta0_3": -0.2, "dither": True, "dither_amplitude": 0.02, "dither_frequency": 7.0,
              "derivative_tau": 0.01, "sample_period": 2e-3, "min_speed": 5.0, "slip_opt_min": 0.03,
              "slip_opt_max": 0.35, "fallback_slip_opt": 0.15}
    fmu = FmuDriver(*rls_fmus[2], params)
    out = fmu.run(r["t"], r["v"], r["omega"], r["brake_torque"])
    fmu.close()
    py = RLSEstimator(forgetting=0.98, a1=20.0, a2=90.0, p0=3.0, trace_max=50.0, lambda_min=0.01, rate_limit=2.5,
                      initial_slip_opt=0.2, theta0=np.array([0.3, 0.1, -0.2]), dither=True, dither_amplitude=0.02,
                      dither_frequency=7.0, derivative_tau=0.01, sample_period=2e-3, min_speed=5.0,
                      slip_opt_min=0.03, slip_opt_max=0.35, fallback_slip_opt=0.15
                      ).run_signals(r["t"], r["v"], r["omega"], r["brake_torque"])
    _compare(out, py, "FMI 2 snow open loop, non-default parameters")


@pytest.mark.parametrize("version", [2, 3])
def test_rls_fmu_flags_nan_and_recovers(rls_fmus, version):
    t, v, w, tw = smooth_signals(TS, 0.2)
    v = v.copy()
    v[80] = math.nan
    tw = tw.copy()
    tw[140] = math.inf
    fmu = FmuDriver(*rls_fmus[version])
    out = fmu.run(t, v, w, tw)
    fmu.close()
    py = RLSEstimator().run_signals(t, v, w, tw)
    _compare(out, py, f"FMI {version} NaN inputs")
    assert not out["valid"][80] and not out["valid"][141] and out["valid"][-1]
    assert out["slip_opt_hat"][80] == 0.1 and np.all(np.isfinite(out["slip_opt_hat"]))
    assert sum(1 for st, m in fmu.messages if st == 1 and "not usable" in m) == 2


@pytest.mark.parametrize("version", [2, 3])
def test_rls_fmu_validates(rls_fmus, version):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(rls_fmus[version][0])) == []


def test_rls_state_round_trip(rls_fmus):
    t, v, w, tw = smooth_signals(TS, 0.2)
    fmu = FmuDriver(*rls_fmus[2], {"dither": True})

    def run(ks):
        res = []
        for k in ks:
            fmu.set_inputs(v[k], w[k], tw[k])
            res.append(fmu.outputs())
            fmu.step(t[k], TS)
        return res

    run(range(100))
    state = fmu.s.getFMUstate()
    blob = fmu.s.serializeFMUstate(state)
    first = run(range(100, 190))
    fmu.s.setFMUstate(fmu.s.deSerializeFMUstate(blob))
    assert run(range(100, 190)) == first
    fmu.close()
