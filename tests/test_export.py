"""`optislip export` (cosim/export.py): any MLP-shaped ONNX model → a self-contained estimator FMU."""

from __future__ import annotations

import hashlib
import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest

from optislip.cosim import export
from optislip.estimator import codegen

from test_codegen import _conv_model, _lstm_model, ort_run, torch_mlp  # noqa: E402
from test_slip_estimator_fmu import (ENVELOPE, WIDE, FmuDriver, random_paper_mlp, signals_for_pairs,  # noqa: E402
                                     unzip)

pytestmark = [pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler"),
              pytest.mark.slow]  # > 10 s (pytest --durations)



@pytest.fixture(scope="module")
def paper_model(tmp_path_factory) -> Path:
    return random_paper_mlp(tmp_path_factory.mktemp("m") / "mlp.onnx", seed=7)


@pytest.fixture(scope="module")
def p30_model(tmp_path_factory) -> Path:
    """P = 30, three hidden layers of 64 Tanh, input normalisation (x - mean) / std, sigmoid output."""
    rng = np.random.default_rng(30)
    mean = rng.uniform(0.0, 0.8, 60).astype(np.float32)
    std = rng.uniform(0.2, 1.5, 60).astype(np.float32)
    return torch_mlp(tmp_path_factory.mktemp("p30") / "p30.onnx", 60, [64, 64, 64], "tanh", norm=(mean, std),
                     seed=3, out_act="sigmoid")


@pytest.mark.parametrize("version", [2, 3])
def test_second_differently_shaped_mlp_exports_and_matches_onnxruntime(p30_model, tmp_path, version):
    ops = [n.op_type for n in onnx.load(str(p30_model)).graph.node]
    assert {"Sub", "Div", "Tanh", "Sigmoid"} <= set(ops)
    fmu_path = export.export_estimator_fmu(p30_model, tmp_path / "p30.fmu", version, "p30_estimator", log=None)
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu_path)) == []
    rng = np.random.default_rng(version)
    n = 2_030
    lam, mu = rng.uniform(0, 0.97, n), rng.uniform(0.01, 1.2, n)  # no locked wheel (lambda >= 0.98, issue 14)
    t, v, w, tw = signals_for_pairs(lam, mu)
    fmu = FmuDriver(fmu_path, unzip(fmu_path, tmp_path / "u"), {"inertia": 1e-6, **WIDE})
    assert fmu.md.coSimulation.modelIdentifier == "p30_estimator"
    out = fmu.run(t, v, w, tw)
    fmu.close()
    x = np.stack([lam[1:], mu[1:]], axis=1).reshape(-1)  # the pairs the signals encode (checked below)
    np.testing.assert_allclose(out["mu_meas"][1:], mu[1:], atol=1e-9)
    windows = np.lib.stride_tricks.sliding_window_view(x, 60)[::2].astype(np.float32)
    full = out["window_fill"] == 30
    assert full.sum() == windows.shape[0] == n - 30
    ref = ort_run(p30_model, windows).reshape(-1)
    # physical plausibility checks (estimator.inversion.classify_pair), all met here
    assert out["valid"][full].all()
    assert np.max(np.abs(out["slip_opt_hat"][full] - ref)) <= 1e-5


@pytest.mark.parametrize("factory, node, op", [(_conv_model, "my_conv", "Conv"), (_lstm_model, "the_lstm", "LSTM")])
def test_unsupported_graph_is_refused_with_the_node_name(factory, node, op, tmp_path):
    path = tmp_path / "bad.onnx"
    onnx.save(factory(), str(path))
    with pytest.raises(codegen.UnsupportedModelError) as info:
        export.export_estimator_fmu(path, tmp_path / "bad.fmu", 2, log=None)
    assert node in str(info.value) and op in str(info.value)
    assert not (tmp_path / "bad.fmu").exists()
    # the CLI turns it into a clear message and exit status 2
    from optislip.cosim.cli import main

    assert main(["export", str(path), "--out", str(tmp_path / "bad.fmu")]) == 2


def test_wrong_input_width_or_layout_gives_a_clear_error(paper_model, tmp_path):
    meta = json.loads(paper_model.with_suffix(".json").read_text())
    bad = tmp_path / "m.onnx"
    shutil.copy(paper_model, bad)
    meta["input"]["window_pairs"] = 40
    bad.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"P = 40.*100 inputs"):
        export.export_estimator_fmu(bad, tmp_path / "x.fmu", log=None)
    meta["input"]["window_pairs"] = 50
    meta["input"]["layout"] = "blocked: x = (lambda_1..lambda_P, mu_1..mu_P)"
    bad.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="layout"):
        export.export_estimator_fmu(bad, tmp_path / "x.fmu", log=None)
    meta["input"]["layout"] = export.LAYOUT
    meta["onnx_sha256"] = "0" * 64
    bad.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="do not match"):
        export.export_estimator_fmu(bad, tmp_path / "x.fmu", log=None)
    # an odd input width cannot hold (lambda, mu) pairs
    from onnx import TensorProto, helper, numpy_helper

    odd = helper.make_model(helper.make_graph(
        [helper.make_node("Gemm", ["x", "W"], ["y"], name="fc", transB=1)], "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 7])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1])],
        [numpy_helper.from_array(np.ones((1, 7), np.float32), "W")]),
        opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(odd, str(tmp_path / "odd.onnx"))
    with pytest.raises(ValueError, match="7 inputs.*2P"):
        export.export_estimator_fmu(tmp_path / "odd.onnx", tmp_path / "x.fmu", log=None)
    # the ONNX file's own properties are checked too
    m = onnx.load(str(paper_model))
    for prop in m.metadata_props:
        if prop.key == "window":
            prop.value = "49"
    onnx.save(m, str(tmp_path / "props.onnx"))
    with pytest.raises(ValueError, match="window = '49'"):
        export.export_estimator_fmu(tmp_path / "props.onnx", tmp_path / "x.fmu", log=None)
    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        export.export_estimator_fmu(tmp_path / "missing.onnx", log=None)
    with pytest.raises(ValueError, match="identifier"):
        export.export_estimator_fmu(paper_model, tmp_path / "x.fmu", identifier="9 lives", log=None)


@pytest.mark.parametrize("version", [2, 3])
def test_fmu_carries_onnx_manifest_sha_and_documentation(paper_model, tmp_path, version):
    fmu = export.export_estimator_fmu(paper_model, tmp_path / "e.fmu", version, log=None)
    sha = hashlib.sha256(paper_model.read_bytes()).hexdigest()
    with zipfile.ZipFile(fmu) as z:
        names = set(z.namelist())
        assert z.read("resources/model.onnx") == paper_model.read_bytes()
        manifest = json.loads(z.read(f"resources/{export.MANIFEST_NAME}"))
        md = z.read("modelDescription.xml").decode()
        doc = z.read("documentation/index.html").decode()
        network_h = z.read("sources/network.h").decode()
    assert manifest["onnx_sha256"] == sha and manifest["window_pairs"] == 50
    assert manifest["input_layout"] == export.LAYOUT
    assert manifest["training_input_ranges"] == ENVELOPE and manifest["envelope"] == ENVELOPE
    assert manifest["training_summary"]["architecture"] == {"hidden": [250, 250], "activation": "relu"}
    assert manifest["optislip_version"] not in ("", "unknown")
    assert md.count(sha) >= 2  # the vendor annotation and the description
    assert sha in network_h and "malloc" not in network_h
    assert f"binaries/{'linux64' if version == 2 else 'x86_64-linux'}/slip_estimator.so" in names
    for needle in ("v_meas", "omega_meas", "brake_torque", "slip_opt_hat", "window_fill", "m/s", "rad/s",
                   "N.m", "sample_period", "min_speed", "fallback_slip_opt", "valid", sha, "oldest first"):
        assert needle in doc, needle


def test_ensure_estimator_fmu_caches_by_content(paper_model, p30_model, tmp_path):
    a = export.ensure_estimator_fmu(paper_model, 2, cache_dir=tmp_path)
    mtime = a.stat().st_mtime_ns
    b = export.ensure_estimator_fmu(paper_model, 2, cache_dir=tmp_path)
    assert a == b and b.stat().st_mtime_ns == mtime
    c = export.ensure_estimator_fmu(p30_model, 2, cache_dir=tmp_path)
    assert c != a and c.is_file()
    assert list(tmp_path.rglob("*.tmp")) == []


def test_cli_export_writes_the_fmu(paper_model, tmp_path, capsys):
    from optislip.cosim.cli import main

    out = tmp_path / "cli.fmu"
    assert main(["export", str(paper_model), "--out", str(out), "--fmi", "3", "--name", "cli_est"]) == 0
    from fmpy import read_model_description

    md = read_model_description(str(out))
    assert md.fmiVersion == "3.0" and md.coSimulation.modelIdentifier == "cli_est"
    assert "built" in capsys.readouterr().out


def test_shipped_model_builds_as_slip_estimator(tmp_path):
    from optislip.models import DEFAULT_MODEL

    if not Path(DEFAULT_MODEL).is_file():
        pytest.skip("the shipped model models/slip_mlp.onnx is not there yet")
    built = export.build_project_estimators(tmp_path, (2,), log=None)
    path = built[("slip_estimator", 2)]
    assert path == tmp_path / "fmi2" / "slip_estimator.fmu"
    with zipfile.ZipFile(path) as z:
        manifest = json.loads(z.read(f"resources/{export.MANIFEST_NAME}"))
    assert manifest["onnx_sha256"] == hashlib.sha256(Path(DEFAULT_MODEL).read_bytes()).hexdigest()
    assert manifest["envelope"] is not None  # the shipped metadata gives the training ranges


def _with_props(src: Path, dst: Path, props: dict[str, str]) -> Path:
    m = onnx.load(str(src))
    for k, v in props.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(m, str(dst))
    return dst


@pytest.mark.parametrize("version", [2, 3])
def test_model_declared_start_values_become_the_fmu_defaults(paper_model, tmp_path, version):
    """ONNX metadata ``fmu_start.min_speed = 5`` → the FMU's min_speed starts at 5 (model description,
    documentation, manifest, behaviour: no sample below 5 m/s) and the Python estimator defaults to it."""
    from fmpy import read_model_description

    from optislip.common.vehicle import Vehicle
    from optislip.estimator.streaming import MLPEstimator

    model = _with_props(paper_model, tmp_path / "slow.onnx", {"fmu_start.min_speed": "5.0"})
    fmu = export.export_estimator_fmu(model, tmp_path / "slow.fmu", version, log=None)
    md = read_model_description(str(fmu))
    assert {v.name: v.start for v in md.modelVariables}["min_speed"] in ("5.0", 5.0)
    with zipfile.ZipFile(fmu) as z:
        manifest = json.loads(z.read(f"resources/{export.MANIFEST_NAME}"))
        assert manifest["start_values"] == {"min_speed": 5.0}
    n = 120
    t = np.arange(n) * 1e-3
    v = np.linspace(6.0, 4.0, n)            # crosses 5 m/s half way
    w = v * 0.9 / 0.3
    tw = np.full(n, 500.0)
    drv = FmuDriver(fmu, unzip(fmu, tmp_path / "u"))
    out = drv.run(t, v, w, tw)
    drv.close()
    below = v < 5.0
    assert np.all(np.diff(out["window_fill"][below]) == 0)      # nothing sampled below 5 m/s
    assert np.any(np.diff(out["window_fill"][~below]) > 0)
    py = MLPEstimator(model, Vehicle())
    assert py.inversion.min_speed == 5.0
    np.testing.assert_array_equal(py.run_signals(t, v, w, tw)["window_fill"], out["window_fill"])


@pytest.mark.parametrize("props, match", [({"fmu_start.no_such": "1"}, "no_such: not a Float64 parameter"),
                                          ({"fmu_start.v_meas": "1"}, "v_meas: not a Float64 parameter"),
                                          ({"fmu_start.min_speed": "-1"}, r"min_speed = -1.0: outside"),
                                          ({"fmu_start.min_speed": "fast"}, "fmu_start.min_speed = 'fast'")])
def test_bad_declared_start_values_are_refused_by_name(paper_model, tmp_path, props, match):
    model = _with_props(paper_model, tmp_path / "bad.onnx", props)
    with pytest.raises(ValueError, match=match):
        export.export_estimator_fmu(model, tmp_path / "bad.fmu", 2, log=None)
