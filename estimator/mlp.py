"""The estimator's MLP: the torch network, its ONNX forms (plain, with constant input normalisation) and the
export checks every trainer shares (torch/onnxruntime parity, metadata format, library versions).

torch is imported only inside the functions here: it is the optional ``train`` extra.
"""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any

import numpy as np

from .onnx_model import INPUT_NAME, OnnxSlipModel, START_PREFIX, mlp_to_onnx

PARITY_TOLERANCE = 1e-5                # max |onnxruntime - torch| an exported model may show
METADATA_FORMAT = "optislip-slip-mlp/1"   # the "format" of the metadata JSON beside every model


def metadata_path(onnx_path: str | Path) -> Path:
    """The metadata JSON that belongs to an ONNX model: same name, ``.json``."""
    return Path(onnx_path).with_suffix(".json")


def build_mlp(window: int, hidden: list[int], activation: str):
    """The torch MLP: Linear(2P, h1) act ... Linear(hk, 1)."""
    import torch.nn as nn

    layers: list[Any] = []
    width = 2 * window
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU() if activation == "relu" else nn.Tanh()]
        width = h
    layers.append(nn.Linear(width, 1))
    return nn.Sequential(*layers)


def _weights(net) -> tuple[list[np.ndarray], list[np.ndarray]]:
    import torch.nn as nn

    lin = [m for m in net if isinstance(m, nn.Linear)]
    return ([m.weight.detach().cpu().numpy().astype(np.float32) for m in lin],
            [m.bias.detach().cpu().numpy().astype(np.float32) for m in lin])


def export_onnx(net, window: int, activation: str, path: Path, doc: str = "") -> None:
    """Write ``net`` as ONNX to ``path``."""
    import onnx

    weights, biases = _weights(net)
    model = mlp_to_onnx(weights, biases, activation, window, doc)
    onnx.save(model, str(path))


def onnx_parity(net, onnx_path: Path, x: np.ndarray) -> float:
    """Max |onnxruntime - torch| over the windows ``x``."""
    import torch

    if x.shape[0] == 0:
        return 0.0
    with torch.no_grad():
        ref = np.concatenate([net(torch.from_numpy(x[i:i + 65536])).numpy().reshape(-1)
                              for i in range(0, x.shape[0], 65536)])
    got = OnnxSlipModel(onnx_path).predict(x)
    return float(np.max(np.abs(got.astype(np.float64) - ref.astype(np.float64))))


def library_versions() -> dict[str, str]:
    """Python, NumPy, torch, onnx, onnxruntime and platform versions (recorded in the metadata JSON)."""
    import onnx
    import onnxruntime
    import torch

    return {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__,
            "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__, "platform": platform.platform()}


def normalised_mlp_onnx(weights, biases, activation: str, window: int, mean: np.ndarray, std: np.ndarray,
                        doc: str = "", min_window_pairs: int | None = None,
                        fmu_start_values: dict[str, float] | None = None):
    """``(x - mean) / std`` (constant Sub and Div nodes, shape [1, 2P]) in front of the Gemm MLP; a model
    trained on partial windows declares its minimum fill as the ``min_window_pairs`` metadata property."""
    import onnx
    from onnx import helper, numpy_helper

    core = mlp_to_onnx(weights, biases, activation, window, doc)
    g = core.graph
    for node in g.node:
        for i, name in enumerate(node.input):
            if name == INPUT_NAME:
                node.input[i] = "x_normalised"
    norm = [helper.make_node("Sub", [INPUT_NAME, "input_mean"], ["x_centred"], name="normalise_sub"),
            helper.make_node("Div", ["x_centred", "input_std"], ["x_normalised"], name="normalise_div")]
    nodes = norm + list(g.node)
    del g.node[:]
    g.node.extend(nodes)
    g.initializer.extend([numpy_helper.from_array(mean.reshape(1, -1).astype(np.float32), "input_mean"),
                          numpy_helper.from_array(std.reshape(1, -1).astype(np.float32), "input_std")])
    if min_window_pairs is not None and min_window_pairs < window:
        prop = core.metadata_props.add()
        prop.key, prop.value = "min_window_pairs", str(int(min_window_pairs))
    for name, value in (fmu_start_values or {}).items():
        prop = core.metadata_props.add()
        prop.key, prop.value = START_PREFIX + name, repr(float(value))
    onnx.checker.check_model(core)
    return core


def read_normalised_mlp(path: str | Path) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray, str]:
    """(weights, biases, mean, std, activation) of an ONNX file written by :func:`normalised_mlp_onnx`
    (or of a plain :func:`estimator.onnx_model.mlp_to_onnx` file: mean 0, std 1)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    P2 = None
    weights, biases, act = [], [], "relu"
    for node in m.graph.node:
        if node.op_type == "Gemm":
            attrs = {a.name: a for a in node.attribute}
            w = init[node.input[1]]
            if not ("transB" in attrs and attrs["transB"].i == 1):
                w = w.T
            weights.append(w.astype(np.float64))
            biases.append(init[node.input[2]].astype(np.float64).reshape(-1))
        elif node.op_type in ("Relu", "Tanh"):
            act = node.op_type.lower()
        elif node.op_type not in ("Sub", "Div"):
            raise ValueError(f"{path}: unexpected node {node.op_type} for a normalised MLP")
    P2 = weights[0].shape[1]
    mean = init.get("input_mean", np.zeros((1, P2))).reshape(-1).astype(np.float64)
    std = init.get("input_std", np.ones((1, P2))).reshape(-1).astype(np.float64)
    return weights, biases, mean, std, act


