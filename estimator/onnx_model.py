"""The estimator's ONNX format: writing an MLP as an ONNX graph, loading and checking it, running it.

The graph is plain ``Gemm`` (+ ``Relu``/``Tanh``) layers: input ``x`` of shape ``[N, 2P]`` float32 (dynamic
batch axis ``N``, layout ``lam_1, mu_1, ..., lam_P, mu_P``), output ``slip_opt`` of shape ``[N, 1]``.
It is written directly from the trained weights (no exporter dependency; every consumer, including the
ONNX->C code generator, sees the same few operators).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Sequence

import numpy as np

INPUT_NAME = "x"
OUTPUT_NAME = "slip_opt"
OPSET = 17
IR_VERSION = 8


def mlp_to_onnx(weights: Sequence[np.ndarray], biases: Sequence[np.ndarray], activation: str,
                window: int, doc: str = "") -> "onnx.ModelProto":  # noqa: F821
    """An ONNX model of an MLP. ``weights[i]`` has torch's ``nn.Linear`` layout ``(out, in)``; the activation
    follows every layer but the last."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if activation not in ("relu", "tanh"):
        raise ValueError(f"activation must be 'relu' or 'tanh', got {activation!r}")
    if len(weights) != len(biases) or not weights:
        raise ValueError(f"need as many bias vectors as weight matrices (>= 1), got {len(weights)}, {len(biases)}")
    if weights[0].shape[1] != 2 * window or weights[-1].shape[0] != 1:
        raise ValueError(
            f"first layer must take 2P = {2 * window} inputs and the last give 1 output, "
            f"got shapes {weights[0].shape} ... {weights[-1].shape}"
        )
    nodes, inits = [], []
    cur = INPUT_NAME
    for i, (w, b) in enumerate(zip(weights, biases)):
        inits.append(numpy_helper.from_array(np.ascontiguousarray(w, dtype=np.float32), f"W{i}"))
        inits.append(numpy_helper.from_array(np.ascontiguousarray(b, dtype=np.float32), f"b{i}"))
        last = i == len(weights) - 1
        out = OUTPUT_NAME if last else f"h{i}"
        nodes.append(helper.make_node("Gemm", [cur, f"W{i}", f"b{i}"], [out if last else f"z{i}"], transB=1,
                                      name=f"gemm{i}"))
        if not last:
            nodes.append(helper.make_node("Relu" if activation == "relu" else "Tanh", [f"z{i}"], [out],
                                          name=f"act{i}"))
        cur = out
    graph = helper.make_graph(
        nodes, "slip_mlp",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", 2 * window])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", 1])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="optislip",
                              doc_string=doc)
    model.ir_version = IR_VERSION
    helper.set_model_props(model, {"window": str(window), "layout": "lam_1,mu_1,...,lam_P,mu_P"})
    onnx.checker.check_model(model)
    return model


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def input_width(path: str | Path) -> int:
    """The fixed input width (2P) of an estimator ONNX file; ``ValueError`` if it is not ``[N, width]``."""
    from optislip.estimator.onnx_guard import load_onnx_untrusted

    path = Path(path)
    # untrusted input: size cap, no external data, protobuf checked (OnnxFileError / OnnxFileNotFoundError)
    return _input_width_of(load_onnx_untrusted(path), path)


def _input_width_of(model: "onnx.ModelProto", path: str | Path) -> int:  # noqa: F821
    inputs = [i for i in model.graph.input if i.name not in {t.name for t in model.graph.initializer}]
    """The fixed input width of a loaded model (``path`` only names it in messages)."""
    if len(inputs) != 1:
        raise ValueError(f"ONNX model {str(path)!r} must have exactly one input, got "
                         f"{[i.name[:40] for i in inputs[:10]]}")
    dims = inputs[0].type.tensor_type.shape.dim
    if len(dims) != 2 or not dims[1].HasField("dim_value") or dims[1].dim_value <= 0:
        raise ValueError(f"ONNX model {str(path)!r}: input {inputs[0].name[:40]!r} must have shape [N, 2P] "
                         f"with a fixed positive width, got {len(dims)} dimensions")
    return int(dims[1].dim_value)


def check_window(path: str | Path, window: int) -> None:
    """Raise ``ValueError`` unless the ONNX model takes 2 * ``window`` inputs (P = ``window`` pairs)."""
    width = input_width(path)
    if width != 2 * window:
        raise ValueError(
            f"ONNX model {str(path)!r} takes {width} inputs, but the configuration has P = {window} pairs, "
            f"i.e. {2 * window} inputs (2P); use the model trained with this P or the matching config"
        )


def min_window_pairs(props: dict[str, str], window: int, path: str | Path = "<model>") -> int:
    """The fewest pairs the model estimates from: its ``min_window_pairs`` metadata property (a model trained
    on partial windows at brake onset, the missing old positions holding the oldest pair), else P."""
    if "min_window_pairs" not in props:
        return window
    raw = str(props["min_window_pairs"]).strip()
    if not (raw.isdigit() and 1 <= int(raw) <= window):
        raise ValueError(f"ONNX model {str(path)!r} declares min_window_pairs = {raw[:40]!r}; expected an integer "
                         f"in 1 .. P = {window}")
    return int(raw)


#: ONNX metadata property prefix of the estimator FMU parameter defaults a model declares
START_PREFIX = "fmu_start."


def declared_start_values(props: dict[str, str], path: str | Path = "<model>") -> dict[str, float]:
    """FMU parameter defaults the model declares, metadata props ``fmu_start.<parameter> = value`` (e.g.
    ``fmu_start.min_speed = 5.0``: the speed down to which it was validated); names are checked against the
    estimator's variable table when an FMU is built."""
    import re

    out = {}
    for key, value in props.items():
        if key.startswith(START_PREFIX):
            name = key[len(START_PREFIX):]
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,63}", name):
                raise ValueError(f"ONNX model {str(path)!r} declares {key[:80]!r}; expected {START_PREFIX}<parameter "
                                 "name> (a plain identifier)")
            try:
                out[name] = float(value)
            except ValueError:
                raise ValueError(f"ONNX model {str(path)!r} declares {key} = {value[:40]!r}; expected a "
                                 "number") from None
    return out


def pad_partial_window(pairs: np.ndarray, window: int) -> np.ndarray:
    """``pairs`` (k, 2), oldest first, 1 <= k <= P, as a full window (P, 2): the P - k missing old positions
    hold copies of the oldest pair (what the estimator FMU feeds its network before the window is full)."""
    pairs = np.asarray(pairs)
    k = pairs.shape[0]
    if not 1 <= k <= window:
        raise ValueError(f"a partial window needs 1 .. {window} pairs, got {k}")
    return np.concatenate([np.repeat(pairs[:1], window - k, axis=0), pairs])


class OnnxSlipModel:
    """An estimator ONNX file on onnxruntime (single-threaded CPU session)."""

    def __init__(self, path: str | Path):
        import onnxruntime as ort

        from optislip.estimator.onnx_guard import read_onnx_bytes, parse_onnx_untrusted

        self.path = Path(path)
        data = read_onnx_bytes(self.path)  # read once; the session is built from these checked bytes, so
        proto = parse_onnx_untrusted(data, self.path.name)  # onnxruntime never resolves external data paths
        self.width = _input_width_of(proto, self.path)
        if self.width % 2:
            raise ValueError(f"ONNX model {str(self.path)!r} has odd input width {self.width}; expected 2P")
        self.window = self.width // 2
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        props = self.session.get_modelmeta().custom_metadata_map
        self.min_window_pairs = min_window_pairs(props, self.window, self.path)
        #: estimator FMU parameter defaults the model declares (metadata props ``fmu_start.<name>``)
        self.start_values = declared_start_values(props, self.path)

    def predict(self, x: np.ndarray, batch: int = 65536) -> np.ndarray:
        """lambda* for each row of ``x`` (N, 2P), as a float32 vector (N,)."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.width:
            raise ValueError(f"inputs must have shape (N, {self.width}), got {x.shape}")
        out = [self.session.run(None, {self.input_name: x[i:i + batch]})[0].reshape(-1)
               for i in range(0, x.shape[0], batch)]
        return np.concatenate(out) if out else np.zeros(0, np.float32)
