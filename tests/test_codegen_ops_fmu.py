"""Window estimators with the issue-16 layers, exported as estimator FMUs and run in FMI 2 and 3 (fmpy),
against onnxruntime within 1e-5: a small 1-D CNN (Conv, BatchNorm, ReLU, ELU, SiLU), an MLP with
LayerNorm + GELU (opset 20 Gelu op) + HardTanh, and a model with two outputs (strided Slice, Concat; the first
output is the estimate).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from optislip.cosim import export
from optislip.estimator import codegen
from test_codegen import ort_run
from test_slip_estimator_fmu import WIDE, FmuDriver, signals_for_pairs, unzip

pytestmark = [pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler"),
              pytest.mark.slow]  # six FMU builds

P = 30


def _modules() -> dict:
    torch = pytest.importorskip("torch")
    nn = torch.nn

    class Cnn(nn.Module):
        def __init__(self):
            super().__init__()
            self.features = nn.Sequential(nn.Conv1d(2, 8, 5, padding=2), nn.BatchNorm1d(8), nn.ReLU(),
                                          nn.Conv1d(8, 8, 3, stride=2, padding=1), nn.ELU())
            self.head = nn.Sequential(nn.Linear(8 * (P // 2), 16), nn.SiLU(), nn.Linear(16, 1), nn.Sigmoid())
            bn = self.features[1]
            bn.running_mean.uniform_(-0.3, 0.3)
            bn.running_var.uniform_(0.5, 2.0)

        def forward(self, x):
            h = x.reshape(-1, P, 2).transpose(1, 2)  # interleaved (lambda, mu) pairs -> 2 channels over time
            return self.head(torch.flatten(self.features(h), 1))

    class LayerNormGelu(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(2 * P, 64), nn.LayerNorm(64), nn.GELU(), nn.Linear(64, 32),
                                     nn.Hardtanh(), nn.Linear(32, 1), nn.Sigmoid())

        def forward(self, x):
            return self.net(x)

    class TwoOutputs(nn.Module):
        def __init__(self):
            super().__init__()
            self.lam, self.mu = nn.Linear(P, 16), nn.Linear(P, 16)
            self.est, self.aux = nn.Linear(32, 1), nn.Linear(32, 2)

        def forward(self, x):
            h = torch.cat([torch.tanh(self.lam(x[:, ::2])), torch.tanh(self.mu(x[:, 1::2]))], dim=1)
            return torch.sigmoid(self.est(h)), self.aux(h)

    return {"cnn": (Cnn(), 17, ["y"]), "ln_gelu": (LayerNormGelu(), 20, ["y"]),
            "two_outputs": (TwoOutputs(), 17, ["y", "aux"])}


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    torch = pytest.importorskip("torch")
    torch.manual_seed(16)
    d = tmp_path_factory.mktemp("window_models")
    out = {}
    for name, (module, opset, outputs) in _modules().items():
        out[name] = d / f"{name}.onnx"
        torch.onnx.export(module.eval(), torch.zeros(1, 2 * P), str(out[name]), input_names=["x"],
                          output_names=outputs, dynamic_axes={k: {0: "batch"} for k in ["x", *outputs]},
                          opset_version=opset, dynamo=False)
    return out


OPS = {"cnn": {"Conv", "Transpose", "Relu", "Elu", "Sigmoid", "Mul", "Flatten"},
       "ln_gelu": {"LayerNormalization", "Gelu", "Clip"},
       "two_outputs": {"Slice", "Concat", "Tanh"}}


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("name", list(OPS))
def test_window_estimator_fmu_matches_onnxruntime(models, name, version, tmp_path):
    model = onnx.load(str(models[name]))
    assert OPS[name] <= {n.op_type for n in model.graph.node}
    assert len(model.graph.output) == (2 if name == "two_outputs" else 1)
    fmu_path = export.export_estimator_fmu(models[name], tmp_path / f"{name}.fmu", version, f"{name}_est", log=None)
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu_path)) == []
    rng = np.random.default_rng(version)
    n = 1_030
    lam, mu = rng.uniform(0, 0.97, n), rng.uniform(0.01, 1.2, n)  # 0.98 and above: a locked wheel
    t, v, w, tw = signals_for_pairs(lam, mu)
    fmu = FmuDriver(fmu_path, unzip(fmu_path, tmp_path / "u"), {"inertia": 1e-6, **WIDE})
    out = fmu.run(t, v, w, tw)
    fmu.close()
    np.testing.assert_allclose(out["mu_meas"][1:], mu[1:], atol=1e-9)  # the FMU sees the pairs we meant
    x = np.stack([lam[1:], mu[1:]], axis=1).reshape(-1)
    windows = np.lib.stride_tricks.sliding_window_view(x, 2 * P)[::2].astype(np.float32)
    full = out["window_fill"] == P
    assert full.sum() == windows.shape[0] == n - P
    ref = ort_run(models[name], windows).reshape(-1)  # the first output: the estimate
    assert out["valid"][full].all()
    diff = np.max(np.abs(out["slip_opt_hat"][full] - ref))
    print(f"{name} FMI {version}: max |FMU - onnxruntime| = {diff:.2e} over {full.sum()} windows")
    assert diff <= 1e-5, diff
    assert codegen.lower_model(models[name]).n_outputs == 1
