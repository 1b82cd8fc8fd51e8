"""The runway FMU: segment schedule by time and distance, outputs, validation; runway + plant vs reference."""

from __future__ import annotations

import numpy as np
import pytest

from optislip import fmu_sources
from harness.slave import FMICallException, Slave, braking_loop
from optislip.common.friction import SURFACES, Burckhardt, MagicFormula
from optislip.estimator.reference import simulate_reference

VERSIONS = (2, 3)
FRICTION = ("c1", "c2", "c3", "mf_B", "mf_C", "mf_D", "mf_E")


def runway_params(segments: list[tuple[object, int, float]]) -> dict:
    """[(curve, end_kind, end)] -> runway parameters (docs/contracts.md "runway FMU")."""
    params: dict = {"n_segments": len(segments)}
    for i, (curve, kind, end) in enumerate(segments, start=1):
        params[f"seg{i}_model"] = curve.model
        p = list(curve.params) + [0.0] * (4 - len(curve.params))
        for j in range(4):
            params[f"seg{i}_p{j + 1}"] = float(p[j])
        params[f"seg{i}_end_kind"] = kind
        params[f"seg{i}_end"] = float(end)
    return params


def expected_segment(segments, t: float, x: float, current: int) -> int:
    """Independent rule: the index only moves forward; segment i ends once t >= end or x >= end."""
    i = current
    while i < len(segments):
        _, kind, end = segments[i - 1]
        if (kind == 1 and t >= end) or (kind == 2 and x >= end):
            i += 1
        else:
            break
    return i


@pytest.mark.parametrize("v", VERSIONS)
def test_schedule_by_time_and_distance(built_fmus, v):
    dry, wet, snow = SURFACES["dry_asphalt"], SURFACES["wet_asphalt"], SURFACES["snow"]
    segs = [(dry, 1, 0.5), (wet, 2, 30.0), (snow, 1, 2.0), (dry, 0, 0.0)]
    r = Slave(built_fmus[("runway", v)], "runway").init(runway_params(segs))
    h, seg = 1e-3, 1
    xs = np.concatenate([np.linspace(0, 40, 1500), np.full(1500, 10.0)])  # x falls back: the index must not
    for k, x in enumerate(xs):
        t = k * h
        r.set(x=float(x))
        seg = expected_segment(segs, t, x, seg)
        got_seg = r.get1("segment")
        assert got_seg == seg, (t, x)
        curve = segs[seg - 1][0]
        assert r.get("c1", "c2", "c3") == [curve.c1, curve.c2, curve.c3]
        r.step(t, h)
    assert seg == 4
    r.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_time_switch_on_the_master_grid(built_fmus, v):
    """A segment ending at t = 2 s switches at k = 2000 with h = 1 ms (t = k h), despite roundoff."""
    segs = [(SURFACES["dry_asphalt"], 1, 2.0), (SURFACES["snow"], 0, 0.0)]
    r = Slave(built_fmus[("runway", v)], "runway").init(runway_params(segs))
    first = None
    for k in range(2100):
        if r.get1("segment") == 2 and first is None:
            first = k
        r.step(k * 1e-3, 1e-3)
    r.close()
    assert first == 2000


@pytest.mark.parametrize("v", VERSIONS)
def test_magic_formula_segments_and_other_family_start_values(built_fmus, v):
    a, b = MagicFormula(10.0, 1.9, 1.0, 0.97), MagicFormula(4.0, 2.0, 0.3, 0.9)
    r = Slave(built_fmus[("runway", v)], "runway").init(runway_params([(a, 2, 5.0), (b, 0, 0.0)]))
    starts = fmu_sources.start_values("runway")
    r.set(x=6.0)
    assert r.get("mf_B", "mf_C", "mf_D", "mf_E") == [4.0, 2.0, 0.3, 0.9]
    assert r.get("c1", "c2", "c3") == [starts["c1"], starts["c2"], starts["c3"]]
    r.close()


def test_output_start_values_are_the_plants_defaults_and_dry_asphalt():
    """One set of numbers: runway output starts = plant input starts = common.friction dry asphalt."""
    runway, plant = fmu_sources.start_values("runway"), fmu_sources.start_values("quarter_car")
    for name in FRICTION:
        assert runway[name] == plant[name], name
    dry = SURFACES["dry_asphalt"]
    assert (plant["c1"], plant["c2"], plant["c3"]) == (dry.c1, dry.c2, dry.c3)


@pytest.mark.parametrize("v", VERSIONS)
@pytest.mark.parametrize("params,name", [
    ({"n_segments": 2, "seg1_end_kind": 0}, "seg1_end_kind"),
    ({"n_segments": 9}, "n_segments"),
    ({"seg1_model": 3}, "seg1_model"),
    ({"n_segments": 2, "seg1_end_kind": 1, "seg1_end": -1.0}, "seg1_end"),
    ({"seg1_p2": -3.0}, "segment 1"),
])
def test_invalid_schedule_rejected(built_fmus, v, params, name):
    r = Slave(built_fmus[("runway", v)], "runway")
    with pytest.raises(FMICallException):
        r.init(params)
    assert name in r.last_error(), r.messages
    r.close()


@pytest.mark.parametrize("v", VERSIONS)
def test_runway_drives_plant_like_reference_schedule(built_fmus, v):
    """Runway + plant (open loop) equal simulate_reference with the same (t, x) schedule."""
    dry, snow, wet = SURFACES["dry_asphalt"], SURFACES["snow"], SURFACES["wet_asphalt"]
    segs = [(dry, 1, 1.0), (snow, 2, 60.0), (wet, 0, 0.0)]
    r = Slave(built_fmus[("runway", v)], "runway").init(runway_params(segs))
    p = Slave(built_fmus[("quarter_car", v)], "plant").init({"v0": 40.0})
    out = braking_loop(p, None, brake_request=800.0, runway=r)
    p.close()
    r.close()

    def schedule(t: float, x: float) -> Burckhardt:
        for curve, kind, end in segs:
            if (kind == 1 and t >= end) or (kind == 2 and x >= end):
                continue
            return curve
        return segs[-1][0]

    ref = simulate_reference(schedule, controller="none", brake_request=800.0, v0=40.0)
    assert len(out["t"]) == len(ref["t"])
    for k in ("v", "omega", "x", "slip", "slip_opt_true"):
        assert np.max(np.abs(out[k] - ref[k])) <= 1e-9 * max(1.0, np.max(np.abs(ref[k]))), k
    assert set(np.round(out["slip_opt_true"], 6)) == {round(s.peak()[0], 6) for s in (dry, snow, wet)}
