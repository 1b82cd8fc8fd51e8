"""A small random MLP estimator model (ONNX, input [N, 2P] interleaved (lambda, mu) pairs, one output),
for building a slip_estimator FMU in tests when the shipped model (models/slip_mlp.onnx) is absent."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def tiny_mlp_onnx(path: str | Path, pairs: int = 4, hidden: int = 8, seed: int = 0) -> Path:
    """Write Gemm → Relu → Gemm → Sigmoid·0.4 (output in (0, 0.4)) with seeded weights to ``path``."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    w1 = rng.normal(0, 0.5, (2 * pairs, hidden)).astype(np.float32)
    b1 = rng.normal(0, 0.1, hidden).astype(np.float32)
    w2 = rng.normal(0, 0.5, (hidden, 1)).astype(np.float32)
    b2 = np.zeros(1, np.float32)
    scale = np.array([0.4], np.float32)
    inits = [numpy_helper.from_array(a, n) for a, n in ((w1, "w1"), (b1, "b1"), (w2, "w2"), (b2, "b2"),
                                                         (scale, "scale"))]
    nodes = [helper.make_node("Gemm", ["x", "w1", "b1"], ["h"]), helper.make_node("Relu", ["h"], ["r"]),
             helper.make_node("Gemm", ["r", "w2", "b2"], ["z"]), helper.make_node("Sigmoid", ["z"], ["s"]),
             helper.make_node("Mul", ["s", "scale"], ["y"])]
    graph = helper.make_graph(nodes, "tiny_mlp", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 2 * pairs])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    path = Path(path)
    onnx.save(model, str(path))
    return path
