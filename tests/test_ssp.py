"""SSP 1.0 packages (cosim/ssp.py): schema-valid, read back into the same system, and run by our master
(``cosim.simulate(FILE.ssp)``) with exactly the result of the run built from the scenario."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from optislip import cosim
from optislip.cosim.scenarios import scenario_from_dict
from optislip.cosim.ssp import read_ssp, scenario_from_annotation, scenario_to_dict, write_ssp
from optislip.cosim.system import braking_system

MODELS = ("quarter_car", "runway", "slip_controller", "rls_estimator", "slip_estimator")


def fmus_for(built_fmus, v: int) -> dict[str, Path]:
    return {n: p for (n, ver), p in built_fmus.items() if ver == v and n in MODELS}


def short_scenario():
    """Two surfaces switched by distance, a heavier wheel and sensor noise: every kind of start value."""
    return scenario_from_dict({
        "name": "ssp-short", "v0": 30.0, "vehicle": {"mass": 1700.0, "inertia": 0.5},
        "sensors": {"speed_noise_std": 0.01, "wheel_speed_noise_std": 0.02, "seed": 7},
        "segments": [{"surface": "wet_asphalt", "until_distance": 25.0}, {"burckhardt": [0.9, 30.0, 0.3]}],
    })


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_simulate_ssp_equals_the_scenario_run(built_fmus, tmp_path, fmi_version):
    fmus = fmus_for(built_fmus, fmi_version)
    sc = short_scenario()
    path = write_ssp(sc, controller="smc", estimator="rls", out_path=tmp_path / "x.ssp", fmi_version=fmi_version,
                     fmus=fmus, log=None)
    direct = cosim.simulate(sc, controller="smc", estimator="rls", fmi_version=fmi_version, fmus=fmus)
    from_ssp = cosim.simulate(path)  # controller, estimator, FMI version: the package's
    assert from_ssp.metrics == direct.metrics
    assert direct.metrics["stopped"] and direct.metrics["steps"] > 1000
    assert sorted(from_ssp.signals) == sorted(direct.signals)
    for name, values in direct.signals.items():
        np.testing.assert_array_equal(from_ssp.signals[name], values, err_msg=name)
    # the FMUs that ran are the package's copies, not the originals
    assert all(Path(c.fmu).parent.name == "resources" for c in from_ssp.system.components)


def test_read_ssp_gives_back_the_system(built_fmus, tmp_path):
    fmus = fmus_for(built_fmus, 2)
    sc = short_scenario()
    original = braking_system(sc, controller="pi", estimator="rls", fmus=fmus, coupling="jacobi",
                              controller_params={"kp": 7.5, "gain_scheduling": False})
    path = write_ssp(sc, controller="pi", estimator="rls", out_path=tmp_path / "y.ssp", fmus=fmus, log=None,
                     coupling="jacobi", controller_params={"kp": 7.5, "gain_scheduling": False})
    back = read_ssp(path)
    assert back.name == original.name
    assert (back.step, back.stop_time, back.order, back.coupling, back.stop_signal) == (
        original.step, original.stop_time, original.order, original.coupling, original.stop_signal)
    assert sorted(back.connections, key=repr) == sorted(original.connections, key=repr)
    for comp in original.components:
        got = back.component(comp.name)
        assert dict(got.start_values) == dict(comp.start_values), comp.name
        for name, value in comp.start_values.items():  # types survive (Integer stays int, Boolean bool)
            assert type(got.start_values[name]) is type(value) or isinstance(value, float), (comp.name, name)
        assert Path(got.fmu).read_bytes() == Path(comp.fmu).read_bytes()


def test_scenario_annotation_round_trip():
    sc = scenario_from_dict({"name": "mf", "v0": 40.0, "brake_request": 9000.0, "step": 0.002,
                             "segments": [{"magic_formula": {"B": 10.0, "C": 1.9, "D": 1.0, "E": 0.97},
                                           "until_time": 1.5},
                                          {"magic_formula": {"B": 5.0, "C": 2.0, "D": 0.3, "E": 1.0}}]})
    assert scenario_from_annotation(scenario_to_dict(sc)) == sc
    named = cosim.scenarios.paper_scenario("D-W-S")
    assert scenario_from_annotation(scenario_to_dict(named)) == named


def test_package_is_schema_valid_ssp_1_0(built_fmus, tmp_path):
    lxml = pytest.importorskip("lxml.etree")
    import fmpy.ssp

    schema_dir = Path(fmpy.ssp.__file__).parent / "schema"
    path = write_ssp("D-S-D", estimator="rls", out_path=tmp_path / "d.ssp", fmus=fmus_for(built_fmus, 2), log=None)
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        assert "SystemStructure.ssd" in names
        assert {"resources/quarter_car.fmu", "resources/runway.fmu", "resources/slip_controller.fmu",
                "resources/rls_estimator.fmu"} <= set(names)
        ssvs = [n for n in names if n.endswith(".ssv")]
        assert len(ssvs) == 4
        checks = [("SystemStructure.ssd", "SystemStructureDescription.xsd")] + [
            (n, "SystemStructureParameterValues.xsd") for n in ssvs]
        for member, xsd in checks:
            schema = lxml.XMLSchema(file=str(schema_dir / xsd))
            doc = lxml.fromstring(zf.read(member))
            assert schema.validate(doc), (member, [str(e) for e in schema.error_log])
        ssd = lxml.fromstring(zf.read("SystemStructure.ssd"))
    ns = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
          "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
          "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations"}
    de = ssd.find("ssd:DefaultExperiment", ns)
    assert float(de.get("stopTime")) == cosim.scenarios.paper_scenario("D-S-D").t_max
    assert float(de.find(".//osp:FixedStepAlgorithm", ns).get("baseStepSize")) == 1e-3
    # every connection joins an output connector to an input connector of the named components
    kinds = {(c.getparent().getparent().get("name"), c.get("name")): c.get("kind")
             for c in ssd.iterfind(".//ssd:Connector", ns)}
    conns = ssd.findall(".//ssd:Connection", ns)
    system = braking_system(cosim.scenarios.paper_scenario("D-S-D"), estimator="rls", fmus=fmus_for(built_fmus, 2))
    assert len(conns) == len(system.connections) > 10
    for c in conns:
        assert kinds[(c.get("startElement"), c.get("startConnector"))] == "output"
        assert kinds[(c.get("endElement"), c.get("endConnector"))] == "input"


def test_drop_in_estimator_by_path(built_fmus, tmp_path):
    fmus = fmus_for(built_fmus, 2)
    sc = short_scenario()
    path = write_ssp(sc, estimator=fmus["rls_estimator"], out_path=tmp_path / "z.ssp", fmus=fmus, log=None)
    sim = cosim.simulate(path, oracle=False)
    assert sim.metrics["estimator"] == Path(fmus["rls_estimator"]).name
    ref = cosim.simulate(sc, estimator=fmus["rls_estimator"], fmus=fmus, oracle=False)
    assert sim.metrics == ref.metrics


def _rewrite(src: Path, dst: Path, edit) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "SystemStructure.ssd":
                data = edit(data.decode()).encode()
            zout.writestr(info.filename, data)
    return dst


@pytest.mark.parametrize("bad_source", ["../quarter_car.fmu", "/etc/passwd", "resources/../../x.fmu",
                                        "file:///etc/passwd", "https://example.com/x.fmu", "resources/missing.fmu"])
def test_component_sources_outside_the_package_are_refused(built_fmus, tmp_path, bad_source):
    good = write_ssp("D", estimator="oracle", out_path=tmp_path / "g.ssp", fmus=fmus_for(built_fmus, 2), log=None)
    bad = _rewrite(good, tmp_path / "b.ssp",
                   lambda s: s.replace('source="resources/quarter_car.fmu"', f'source="{bad_source}"'))
    with pytest.raises(ValueError, match="component 'plant'"):
        read_ssp(bad)
    bad2 = _rewrite(good, tmp_path / "b2.ssp",
                    lambda s: s.replace('source="resources/plant.ssv"', f'source="{bad_source}"'))
    with pytest.raises(ValueError, match="parameter binding"):
        read_ssp(bad2)


def test_xml_entities_and_broken_packages_are_refused(built_fmus, tmp_path):
    good = write_ssp("D", estimator="oracle", out_path=tmp_path / "g.ssp", fmus=fmus_for(built_fmus, 2), log=None)
    bomb = _rewrite(good, tmp_path / "e.ssp", lambda s: s.replace(
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<?xml version="1.0" encoding="UTF-8"?>\n<!DOCTYPE x [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;">]>'))
    with pytest.raises(ValueError, match="DTD"):
        read_ssp(bomb)
    broken = _rewrite(good, tmp_path / "t.ssp", lambda s: s[: len(s) // 2])
    with pytest.raises(ValueError, match="not well-formed"):
        read_ssp(broken)
    not_zip = tmp_path / "n.ssp"
    not_zip.write_bytes(os.urandom(256))
    with pytest.raises(ValueError, match="not a readable ZIP"):
        read_ssp(not_zip)
    with pytest.raises(ValueError, match=r"\.ssp"):
        write_ssp("D", estimator="oracle", out_path=tmp_path / "x.zip", fmus=fmus_for(built_fmus, 2), log=None)
