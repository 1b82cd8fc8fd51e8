"""Hostile values against the C FMUs (issue 12), black-box through the built FMUs, FMI 2 and 3.

Every value is either refused with an error status and a logged message naming the variable, the value and
the valid range, or run correctly: never an OK status with a NaN / infinite output, never a crash. Also: every
output is calculated (an initial unknown, never initial="exact"), negative friction curves are refused by the
plant and the runway with the criterion of common/friction_check.py, and the plant's substep count does not
depend on round-off in the step size.
"""

from __future__ import annotations

import math
import random
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from fmpy.fmi1 import FMICallException
from harness.slave import Slave
from optislip import fmu_sources
from optislip.common.friction_check import negative_friction_problems
from optislip.cosim import build
from optislip.common.friction import burckhardt_mu, magic_formula_mu
from harness.fixtures import MODELS, all_fmus

VERSIONS = (2, 3)
H = 1e-3
BURCKHARDT = ("c1", "c2", "c3")
MAGIC = ("mf_B", "mf_C", "mf_D", "mf_E")


def _rows(model: str) -> list[dict]:
    return fmu_sources.variable_table(model)


def _float_outputs(s: Slave) -> list[str]:
    return [v.name for v in s.md.modelVariables if v.causality == "output" and v.type in ("Real", "Float64")]


def _refused(s: Slave, call, *fragments: str) -> str:
    """call() raises (error status); the last logged error contains every fragment; the FMU is then in the
    error state (doStep refused) and a reset brings it back."""
    n = len(s.messages)
    with pytest.raises(FMICallException):
        call()
    msg = s.last_error()
    assert len(s.messages) > n and msg, s.messages
    for f in fragments:
        assert f in msg, (f, msg)
    with pytest.raises(FMICallException):
        s.step(0.0, H)
    assert "state Error" in s.last_error() or "not allowed" in s.last_error()
    s.reset()
    return msg


# ---- ranges: declared, in the model description, and enforced with a named message ----

@pytest.mark.parametrize("v", VERSIONS)
def test_every_float_parameter_and_checked_input_declares_a_range(built_fmus, v):
    """Every Float64 parameter / input the framework range-checks carries min and max in modelDescription.xml
    (or is unit-less segment data whose meaning depends on a kind flag)."""
    for name, path in all_fmus(built_fmus, v).items():
        rows = {r["name"]: r for r in _rows(name)}
        md = read_model_description(str(path))
        for var in md.modelVariables:
            row = rows.get(var.name)
            if row is None or var.type not in ("Real", "Float64") or var.causality not in ("parameter", "input"):
                continue
            if row.get("accept_invalid") or (name == "runway" and (var.name.endswith("_end") or var.name == "x")):
                continue  # the model handles them (estimator inputs; runway: segment ends, any finite distance)
            if not (name == "runway" and var.name[-3:] in ("_p1", "_p2", "_p3")):  # sign: checked per family
                assert var.min is not None and float(var.min) == float(row["min"]), (name, var.name)
            assert var.max is not None and float(var.max) == float(row["max"]), (name, var.name)


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("model,name,value,fragments", [
    ("quarter_car", "v0", 1e308, ["'v0'", "1e+308", "in [0, 1000]"]),
    ("quarter_car", "mass", -1.0, ["'mass'", "-1", "in [9.9999999999999995e-07, 1000000]"]),
    ("quarter_car", "mass", 1e300, ["'mass'", "1e+300", "1000000]"]),
    ("quarter_car", "inertia", 1e300, ["'inertia'", "1e+300", "10000]"]),
    ("quarter_car", "radius", -0.3, ["'radius'", "-0.29999", "10]"]),
    ("quarter_car", "radius", 1e300, ["'radius'", "1e+300", "10]"]),
    ("quarter_car", "g", math.inf, ["'g'", "inf", "100]"]),
    ("quarter_car", "brake_torque", math.nan, ["'brake_torque'", "nan", "in [0, 100000000]"]),
    ("quarter_car", "brake_torque", 1e9, ["'brake_torque'", "1000000000", "in [0, 100000000]"]),
    ("quarter_car", "c1", math.nan, ["'c1'", "nan", "in [0, 10]"]),
    ("quarter_car", "mf_E", -math.inf, ["'mf_E'", "-inf", "in [-1000, 1000]"]),
    ("slip_controller", "kp", 1e300, ["'kp'", "1e+300", "in [0, 1000000]"]),
    ("slip_controller", "slip", math.nan, ["'slip'", "nan", "in [-1000, 1000]"]),
    ("slip_controller", "brake_request", 1e300, ["'brake_request'", "1e+300", "100000000]"]),
    ("runway", "seg1_p1", 1e300, ["'seg1_p1'", "1e+300", "<= 10000"]),
    ("rls_estimator", "mass", 1e300, ["'mass'", "1e+300", "1000000]"]),
    ("rls_estimator", "theta0_1", math.nan, ["'theta0_1'", "nan", "in [-1000000, 1000000]"]),
    ("slip_estimator", "radius", 0.0, ["'radius'", "= 0:", "10]"]),
])
def test_out_of_range_value_is_refused_naming_variable_value_and_range(built_fmus, v, model, name, value, fragments):
    s = Slave(all_fmus(built_fmus, v)[model], model)
    if model == "quarter_car" and name in BURCKHARDT + MAGIC + ("brake_torque",):
        s.init()  # an input: refused in step mode too
    elif s.fmi_version == 2:
        s.fmu.setupExperiment(startTime=0.0)
        s.fmu.enterInitializationMode()
    else:
        s.fmu.enterInitializationMode(startTime=0.0)
    _refused(s, lambda: s.set(**{name: value}), "expected a finite value", *fragments)
    s.init()  # after the reset: a valid run again
    s.step(0.0, H)
    assert all(math.isfinite(x) for x in s.get(*_float_outputs(s)))
    s.close()


def _hostile_value(rng: random.Random, row: dict) -> float:
    if row.get("accept_invalid"):
        return rng.choice([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 0.0, 50.0, row["start"]])
    lo, hi = row.get("min"), row.get("max")
    return rng.choice([x for x in (lo, hi, row.get("start")) if x is not None])


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("model", MODELS)
def test_range_corners_and_hostile_inputs_never_give_an_ok_non_finite_output(built_fmus, v, model):
    """Parameters and inputs at the corners of their ranges (estimators: NaN, inf, 1e308 too), steps up to 1 s:
    each call is OK with every Float64 output finite, or refused with a logged error (then reset)."""
    rng = random.Random(f"{model}-{v}")
    path = all_fmus(built_fmus, v)[model]
    rows = [r for r in _rows(model) if r["type"] == "Float64" and r["causality"] in ("parameter", "input")]
    inputs = [r for r in rows if r["causality"] == "input"]
    s = Slave(path, model)
    outputs = _float_outputs(s)
    outcomes = {"ok": 0, "refused": 0}
    for trial in range(16):
        params = {r["name"]: _hostile_value(rng, r) for r in rows if r["causality"] == "parameter"}
        if model == "runway":
            params["n_segments"] = rng.randint(1, 8)
            for i in range(1, 9):
                params[f"seg{i}_model"] = rng.randint(0, 1)
                params[f"seg{i}_end_kind"] = 1
                params[f"seg{i}_end"] = 0.05 * i
        # range-checked inputs: one corner per run (a curve must stay valid); accept_invalid ones: every step
        fixed = {r["name"]: _hostile_value(rng, r) for r in inputs if not r.get("accept_invalid")}
        try:
            s.init(params)
            t = 0.0
            for k in range(15):
                s.set(**fixed, **{r["name"]: _hostile_value(rng, r) for r in inputs if r.get("accept_invalid")})
                h = rng.choice([H, H, 0.01, 1.0])
                s.step(t, h)
                t += h
                values = s.get(*outputs)
                assert all(math.isfinite(x) for x in values), (trial, k, dict(zip(outputs, values)))
            outcomes["ok"] += 1
        except FMICallException:
            assert s.last_error(), s.messages[-3:]
            outcomes["refused"] += 1
        s.reset()
    s.close()
    assert sum(outcomes.values()) == 16
    if model != "runway":  # random corners of up to 8 segments are mostly refused; the others must run too
        assert outcomes["ok"] > 0, outcomes


# ---- outputs that overflow during a step: error state, not an OK NaN ----

OVERFLOW_TOML = """
[model]
identifier = "overflow_demo"
description = "y = exp(u); z integrates y"
instantiation_token = "{6b1f3c2a-0d4e-4f5a-9b8c-7e6d5c4b3a21}"
default_experiment = { start = 0.0, stop = 1e9, step = 0.001 }

[[variables]]
name = "u"
vr = 1
type = "Float64"
causality = "input"
variability = "continuous"
start = 0.0
unit = "1"
min = 0.0
max = 1000.0
description = "Exponent"

[[variables]]
name = "y"
vr = 2
type = "Float64"
causality = "output"
variability = "continuous"
unit = "1"
depends = ["u"]
description = "exp(u): infinite for u > 709.78"

[[variables]]
name = "z"
vr = 3
type = "Float64"
causality = "output"
variability = "continuous"
unit = "1"
depends = []
description = "Integral of y"

[[state]]
name = "z"
type = "Float64"
"""

OVERFLOW_C = """
#include <math.h>
#include "model.h"
void model_reset(ModelInstance *inst) { model_state(inst)->z = 0.0; }
ModelStatus model_initialize(ModelInstance *inst) { (void)inst; return MODEL_OK; }
ModelStatus model_calculate_outputs(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    v->y = exp(v->u);
    v->z = model_state(inst)->z;
    return MODEL_OK;
}
ModelStatus model_do_step(ModelInstance *inst, double t, double h) {
    (void)t; model_state(inst)->z += exp(model_variables(inst)->u) * h; return MODEL_OK;
}
const char *model_state_problem(const Variables *v, const ModelState *s) { (void)v; (void)s; return NULL; }
"""


@pytest.mark.parametrize("v", VERSIONS)
def test_framework_refuses_non_finite_outputs_after_a_set_and_after_a_step(tmp_path, v):
    model = tmp_path / "overflow_demo"
    model.mkdir()
    (model / "model.toml").write_text(OVERFLOW_TOML)
    (model / "model.c").write_text(OVERFLOW_C)
    fmu = build.build_fmu(model, tmp_path / "overflow.fmu", v, log=None)
    assert validate_fmu(str(fmu)) == []
    s = Slave(fmu, "demo").init()
    s.set(u=800.0)  # in range, but exp(800) = inf
    msg = _refused(s, lambda: s.get("y"), "output 'y' = inf", "expected a finite value", "error state")
    assert "t = 0" in msg
    s.init()
    s.set(u=700.0)  # exp(700) = 1e304 is finite; z = 1e304 h overflows after a step of 1e5 s
    assert math.isfinite(s.get1("y"))
    s.step(0.0, 1.0)
    assert math.isfinite(s.get1("z"))
    _refused(s, lambda: s.step(1.0, 1e5), "doStep: output 'z' = inf")
    s.close()


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("mode", [1, 2])
def test_controller_refuses_an_integrator_overflow(built_fmus, v, mode):
    c = Slave(built_fmus[("slip_controller", v)], "c").init({"mode": mode, "kp": 0.0, "smc_eps": 1e3})
    c.set(slip=-1e3, slip_ref=1e3, brake_request=1e4, v=50.0)
    assert 0.0 <= c.get1("u") <= 1.0  # the command saturates: finite
    _refused(c, lambda: c.step(0.0, 1e306), "integrator state", "not finite", "h = 1e+306")
    c.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_estimator_drops_samples_whose_inversion_overflows(built_fmus, v):
    """Huge but finite inputs: omega_meas jumps by 1e308 between samples, so d omega / dt overflows; the
    sample is dropped with a warning and the outputs stay finite (OK / warning, never error)."""
    for name in ("rls_estimator", "slip_estimator"):
        e = Slave(all_fmus(built_fmus, v)[name], name, logging_on=True).init()
        t = 0.0
        for k, w in enumerate([100.0, 100.0, 1e308, 1e308, 100.0, 100.0]):
            e.set(v_meas=30.0, omega_meas=w, brake_torque=1000.0)
            outs = e.get("slip_opt_hat", "slip_meas", "mu_meas")
            assert all(math.isfinite(x) for x in outs), (name, k, outs)
            e.step(t, H)
            t += H
        warnings = [m for s, m in e.messages if s == 1]
        assert any("is not finite" in m and "sample dropped" in m for m in warnings), (name, e.messages[-5:])
        e.close()


# ---- negative friction ----

def _plant_friction(model: int, p: list[float]) -> dict:
    names = BURCKHARDT if model == 0 else MAGIC
    return dict(zip(names, p))


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("model,p,fragment", [
    (0, [0.3, 20.0, 0.5], "mu(slip = 1) = -0.2 < 0"),
    (0, [1.0, 0.0, 0.1], "mu(slip = 1) = -0.1 < 0"),
    (1, [10.0, 3.0, 1.0, 0.0], "> pi"),
    (1, [10.0, 1.9, 1.0, 1.5], "phi(slip = 1)"),
])
def test_plant_refuses_negative_friction_at_init_and_in_step_mode(built_fmus, v, model, p, fragment):
    assert negative_friction_problems(model, p)
    s = Slave(built_fmus[("quarter_car", v)], "plant")
    params = {"friction_model": model, "v0": 30.0, **_plant_friction(model, p)}
    _refused(s, lambda: s.init(params), "quarter_car: inputs", "negative friction accelerates", fragment)
    # valid at init, the bad curve arrives in step mode (as from a runway): refused before it is integrated
    s.init({"friction_model": model, "v0": 30.0})
    s.set(brake_torque=2000.0)
    s.step(0.0, H)
    v_before = s.get1("v")
    s.set(**_plant_friction(model, p))
    _refused(s, lambda: s.step(H, H), fragment)
    s.close()
    assert v_before < 30.0


def test_negative_friction_would_accelerate_the_car():
    """Why the check exists: the refused Burckhardt set has mu < 0 at high slip (the braked car speeds up)."""
    lam = np.linspace(0.0, 1.0, 1001)
    assert burckhardt_mu(lam, 0.3, 20.0, 0.5).min() < -0.19
    assert magic_formula_mu(lam, 10.0, 3.0, 1.0, 0.0).min() < -0.5


@pytest.mark.parametrize("v", VERSIONS)
def test_runway_refuses_a_negative_friction_segment(built_fmus, v):
    r = Slave(built_fmus[("runway", v)], "runway")
    params = {"n_segments": 2, "seg1_end_kind": 1, "seg1_end": 1.0, "seg2_model": 0,
              "seg2_p1": 0.3, "seg2_p2": 20.0, "seg2_p3": 0.5}
    _refused(r, lambda: r.init(params), "runway: segment 2", "mu(slip = 1)")
    r.close()


def _random_curve(rng: random.Random, model: int) -> list[float]:
    if model == 0:
        c1, c2 = rng.uniform(0.0, 2.0), rng.choice([rng.uniform(0.0, 100.0), rng.uniform(0.0, 2.0)])
        edge = c1 * (1.0 - math.exp(-c2))
        c3 = rng.choice([rng.uniform(0.0, 2.0), edge, edge * (1 + 1e-9), edge * (1 - 1e-9)])
        return [c1, c2, min(c3, 10.0)]
    return [rng.choice([rng.uniform(0.0, 30.0), 0.0]), rng.uniform(0.0, 4.0), rng.uniform(0.0, 2.0),
            rng.uniform(-3.0, 3.0)]


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("model", [0, 1])
def test_c_and_python_friction_criteria_agree_on_random_curves(built_fmus, v, model):
    rng = random.Random(1234 + 10 * model + v)
    s = Slave(built_fmus[("quarter_car", v)], "plant")
    counts = {True: 0, False: 0}
    s.init({"friction_model": model})
    for _ in range(250):
        p = _random_curve(rng, model)
        py_refuses = bool(negative_friction_problems(model, p))
        s.set(**_plant_friction(model, p))
        try:
            s.get("mu_opt_true")
            c_refuses = False
        except FMICallException:
            c_refuses = True
            assert "negative friction" in s.last_error() or "expected" in s.last_error()
            s.reset()
            s.init({"friction_model": model})
        assert c_refuses == py_refuses, (model, p, s.last_error())
        counts[py_refuses] += 1
    s.close()
    assert min(counts.values()) > 40, counts  # both outcomes well represented


def test_friction_criterion_is_exact_against_a_dense_grid():
    """The analytic criterion (common/friction_check.py) against mu on 200001 points of [0, 1]."""
    rng = np.random.default_rng(7)
    lam = np.linspace(0.0, 1.0, 200001)
    for _ in range(1500):
        B, C, D, E = rng.uniform(0, 50), rng.uniform(0, 4), rng.uniform(0, 2), rng.uniform(-3, 3)
        m = float(magic_formula_mu(lam, B, C, D, E).min())
        flagged = bool(negative_friction_problems(1, (B, C, D, E)))
        assert flagged == (m < -1e-12) or abs(m) < 1e-9, (B, C, D, E, m)
        c1, c2, c3 = rng.uniform(0, 2), rng.uniform(0, 100), rng.uniform(0, 2)
        m = float(burckhardt_mu(lam, c1, c2, c3).min())
        assert bool(negative_friction_problems("burckhardt", [c1, c2, c3])) == (m < -1e-12) or abs(m) < 1e-9


def test_friction_check_api():
    assert negative_friction_problems("magic_formula", {"B": 10.0, "C": 1.9, "D": 1.0, "E": 0.97}) == []
    assert "> pi" in negative_friction_problems(1, {"mf_B": 10.0, "mf_C": 3.0, "mf_D": 1.0, "mf_E": 0.0})[0]
    assert negative_friction_problems(0, (1.2801, 23.99, 0.52, 0.0)) == []  # the plant's 4-slot layout
    assert "c1 = nan" in negative_friction_problems(0, (math.nan, 1.0, 0.0))[0]
    assert "expected B, C, D >= 0" in negative_friction_problems(1, (-1.0, 1.9, 1.0, 0.0))[0]
    for bad_model in (2, "pacejka", True):
        with pytest.raises(ValueError, match="friction model"):
            negative_friction_problems(bad_model, (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="expected 3 values"):
        negative_friction_problems(0, (1.0, 1.0))
    with pytest.raises(ValueError, match="missing"):
        negative_friction_problems(1, {"B": 1.0})


# ---- outputs are calculated: initial unknowns, never initial="exact" ----

@pytest.mark.parametrize("v", VERSIONS)
def test_every_output_is_a_calculated_initial_unknown(built_fmus, v):
    for name, path in all_fmus(built_fmus, v).items():
        md = read_model_description(str(path))
        outputs = [x for x in md.modelVariables if x.causality == "output"]
        assert outputs, name
        for x in outputs:
            assert x.initial in (None, "calculated") and x.start is None, (name, x.name, x.initial, x.start)
        assert {u.variable.name for u in md.initialUnknowns} == {x.name for x in outputs}, name
        root = ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))
        exact = [e.get("name") for e in root.iter() if e.get("causality") == "output" and e.get("initial")]
        assert exact == [], (name, exact)
        assert validate_fmu(str(path)) == [], name


@pytest.mark.parametrize("v", VERSIONS)
def test_runway_outputs_after_initialization_are_the_first_segment(built_fmus, v):
    """What a master reads after initialization is the segment's value, not the (old) declared start."""
    r = Slave(built_fmus[("runway", v)], "runway").init(
        {"seg1_model": 1, "seg1_p1": 4.0, "seg1_p2": 2.0, "seg1_p3": 0.3, "seg1_p4": 0.9})
    assert r.get("mf_B", "mf_C", "mf_D", "mf_E") == [4.0, 2.0, 0.3, 0.9]
    assert r.get1("segment") == 1
    r.close()


# ---- the substep count does not depend on round-off in h ----

def _one_step(built_fmus, v: int, steps: list[float]) -> list[float]:
    p = Slave(built_fmus[("quarter_car", v)], "plant").init({"v0": 30.0})
    p.set(brake_torque=2500.0)
    t = 0.0
    for h in steps:
        p.step(t, h)
        t += h
    out = p.get("v", "omega", "x", "slip")
    p.close()
    return out


@pytest.mark.parametrize("v", VERSIONS)
def test_substep_count_ignores_roundoff_in_the_step(built_fmus, v):
    ref = _one_step(built_fmus, v, [H])
    eleven = _one_step(built_fmus, v, [H / 11] * 11)  # what 11 substeps gave: the old jump
    jump = max(abs(a - b) / max(1.0, abs(b)) for a, b in zip(eleven, ref))
    for h in (H + 2e-10, H - 2e-10):
        got = _one_step(built_fmus, v, [h])
        dev = max(abs(a - b) / max(1.0, abs(b)) for a, b in zip(got, ref))
        assert dev < 3e-8 < jump / 100, (h, dev, jump)  # a 2e-10 s longer step: ~6e-9 m further
    # 200 steps on a grid built by repeated addition (as fmuCheck does): no jumps against k * h
    grid = [0.0]
    for _ in range(200):
        grid.append(grid[-1] + H)
    added = _one_step(built_fmus, v, [b - a for a, b in zip(grid, grid[1:])])
    exact = _one_step(built_fmus, v, [H] * 200)
    assert max(abs(a - b) / max(1.0, abs(b)) for a, b in zip(added, exact)) < 1e-9


def test_reference_substep_rule_matches_the_plant():
    """estimator/reference.py uses the plant's rule (docs/contracts.md "The plant integration scheme")."""
    from optislip.estimator.reference import substeps

    assert [substeps(h) for h in (H, H + 2e-10, H - 2e-10, 1.00001e-3, 5e-5, 0.0333)] == [10, 10, 10, 11, 1, 333]
