"""Slope features: the local slope dmu/dlambda of the window, computed inside the ONNX graph.

A window taken while a controller holds the slip (or while an open-loop wheel creeps towards its
equilibrium) is nearly constant: its (lambda, mu) point alone does not tell on which side of the peak it
lies, so a plain MLP answers with a prior and settles at a biased fixed point (snow/PI: +0.006 for the
whole run). The least-squares slope of mu over lambda inside the window does tell, and in measured windows
it follows the curve's slope closely even when lambda moves by 1e-5 (docs/history/improved_estimator.md). An MLP
cannot learn that ratio from raw inputs (it would need weights of order 1e5), so it is given as features:

    d_i      = (lambda_i - lambda_P, mu_i - mu_P)           differences to the newest pair (exact in float)
    dl, dm   = d - mean(d)                                  centred, per kind
    den      = sum dl^2,  slope = sum dl dm / (den + eps)   (-> 0 for a (nearly) constant window)
    f_slope  = tanh(slope / s_k)   for the scales s_k of SLOPE_SCALES
    f_excite = tanh(den / e_k)     for the scales e_k of EXCITATION_SCALES (how far to trust the slope)

and the first layer is ``W1 x_normalised + Ws f_slope + We f_excite + b1``. Every step is a MatMul with a
constant, an element-wise op or Tanh (estimator.codegen lowers the graph; the FMU matches onnxruntime).
Differences to the newest pair first keep the centring well conditioned: the centred values are computed
from small numbers, not as a difference of two sums of ~0.1-sized slips.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .onnx_model import INPUT_NAME, IR_VERSION, OPSET, OUTPUT_NAME

#: Slope scales (friction per unit slip): steady closed-loop windows sit at |slope| ~ 0.003 .. 0.1, windows
#: on the rising part of a curve reach c1 c2 ~ 30.
SLOPE_SCALES: tuple[float, ...] = (0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
#: Excitation scales (sum of squared centred slips): a swept window ~1e-2, a chattering controller ~1e-3,
#: a creeping open-loop wheel ~1e-9 and less.
EXCITATION_SCALES: tuple[float, ...] = (1e-1, 1e-3, 1e-5, 1e-7, 1e-9)
#: Floor of the slope's denominator: a window whose slips move less than ~1e-6 (a wheel creeping for tens of
#: seconds, never seen in training) gives slope -> 0, i.e. "no information", instead of an extrapolation.
SLOPE_EPS = 1e-10
KIND = "slope-features/1"     # ONNX metadata "features" of a model with this front-end


def feature_constants(window: int, eps: float = SLOPE_EPS,
                      excitation_scales: Sequence[float] = EXCITATION_SCALES) -> dict[str, np.ndarray]:
    """The constant matrices of the front-end for P = ``window`` pairs (float32, interleaved input); ``eps`` and
    ``excitation_scales``: the denominator floor and excitation scales (defaults: today's constants; a model
    trained with others keeps them, e.g. slope_v1 of the default recipe)."""
    P = window
    a1 = np.zeros((2 * P, 2 * P), np.float32)       # x -> (lambda_i - lambda_P ..., mu_i - mu_P ...)
    for i in range(P):
        for k in (0, 1):
            a1[2 * i + k, k * P + i] += 1.0
            a1[2 * (P - 1) + k, k * P + i] -= 1.0
    centre = (np.eye(P) - 1.0 / P).astype(np.float32)
    a2l = np.zeros((2 * P, P), np.float32)
    a2m = np.zeros((2 * P, P), np.float32)
    a2l[:P] = centre
    a2m[P:] = centre
    return {"A1": a1, "A2l": a2l, "A2m": a2m, "ones": np.ones((P, 1), np.float32),
            "eps": np.array([[eps]], np.float32),
            "ks": (1.0 / np.array(SLOPE_SCALES, np.float32)).reshape(1, -1),
            "ke": (1.0 / np.array(excitation_scales, np.float32)).reshape(1, -1)}


def window_slope(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(slope, den) of windows ``x`` (N, 2P) in float64: the quantities the features are made of."""
    x = np.asarray(x, np.float64)
    lam, mu = x[:, 0::2], x[:, 1::2]
    dl = lam - lam[:, -1:]
    dm = mu - mu[:, -1:]
    dl -= dl.mean(axis=1, keepdims=True)
    dm -= dm.mean(axis=1, keepdims=True)
    den = (dl * dl).sum(axis=1)
    return (dl * dm).sum(axis=1) / (den + SLOPE_EPS), den


def build_slope_net(window: int, hidden: Sequence[int], activation: str, mean: np.ndarray, std: np.ndarray,
                    eps: float = SLOPE_EPS, excitation_scales: Sequence[float] = EXCITATION_SCALES):
    """The torch module: raw windows (N, 2P) in, lambda* (N, 1) out (normalisation and features inside);
    ``eps``, ``excitation_scales``: the front-end's constants (:func:`feature_constants`)."""
    import torch
    import torch.nn as nn

    c = feature_constants(window, eps, excitation_scales)
    n_s, n_e = c["ks"].shape[1], c["ke"].shape[1]

    class SlopeFeatureMLP(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            # plain attributes, not buffers: the state dict (warm starts, best-epoch copies) stays as it was
            self.eps = float(eps)
            self.excitation_scales = tuple(float(e) for e in excitation_scales)
            for name in ("A1", "A2l", "A2m", "ks", "ke"):
                self.register_buffer(name, torch.from_numpy(c[name]))
            self.register_buffer("mean", torch.from_numpy(np.asarray(mean, np.float32).reshape(1, -1)))
            self.register_buffer("std", torch.from_numpy(np.asarray(std, np.float32).reshape(1, -1)))
            self.first = nn.Linear(2 * window, hidden[0])
            self.first_slope = nn.Linear(n_s, hidden[0], bias=False)
            self.first_excite = nn.Linear(n_e, hidden[0], bias=False)
            layers: list[Any] = []
            width = hidden[0]
            for h in list(hidden[1:]) + [1]:
                layers += [nn.ReLU() if activation == "relu" else nn.Tanh(), nn.Linear(width, h)]
                width = h
            self.rest = nn.Sequential(*layers)

        def features(self, x):
            d = x @ self.A1
            dl, dm = d @ self.A2l, d @ self.A2m
            den0 = (dl * dl).sum(dim=1, keepdim=True)
            slope = (dl * dm).sum(dim=1, keepdim=True) / (den0 + self.eps)
            return torch.tanh(slope @ self.ks), torch.tanh(den0 @ self.ke)

        def forward(self, x):
            fs, fe = self.features(x)
            h = self.first((x - self.mean) / self.std) + self.first_slope(fs) + self.first_excite(fe)
            return self.rest(h)

    return SlopeFeatureMLP()


def slope_net_onnx(net, window: int, activation: str, doc: str = "", metadata: dict[str, str] | None = None):
    """The ONNX graph of a :func:`build_slope_net` module (float32, input ``[N, 2P]``, output ``[N, 1]``)."""
    import onnx
    import torch.nn as nn
    from onnx import TensorProto, helper, numpy_helper

    c = feature_constants(window, net.eps, net.excitation_scales)
    inits = dict(c)
    sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in net.state_dict().items()}
    inits["input_mean"], inits["input_std"] = sd["mean"], sd["std"]
    inits["W0"], inits["b0"] = sd["first.weight"], sd["first.bias"]
    inits["Ws"], inits["We"] = sd["first_slope.weight"].T.copy(), sd["first_excite.weight"].T.copy()
    act = "Relu" if activation == "relu" else "Tanh"
    mk = helper.make_node
    nodes = [
        mk("MatMul", [INPUT_NAME, "A1"], ["diff"], name="diff_to_newest"),
        mk("MatMul", ["diff", "A2l"], ["dl"], name="centre_lambda"),
        mk("MatMul", ["diff", "A2m"], ["dm"], name="centre_mu"),
        mk("Mul", ["dl", "dm"], ["dl_dm"], name="cross"),
        mk("MatMul", ["dl_dm", "ones"], ["num"], name="sum_cross"),
        mk("Mul", ["dl", "dl"], ["dl_sq"], name="square"),
        mk("MatMul", ["dl_sq", "ones"], ["den0"], name="sum_square"),
        mk("Add", ["den0", "eps"], ["den"], name="den_eps"),
        mk("Div", ["num", "den"], ["slope"], name="slope"),
        mk("MatMul", ["slope", "ks"], ["slope_scaled"], name="slope_scales"),
        mk("Tanh", ["slope_scaled"], ["f_slope"], name="slope_squash"),
        mk("MatMul", ["den0", "ke"], ["den_scaled"], name="excitation_scales"),
        mk("Tanh", ["den_scaled"], ["f_excite"], name="excitation_squash"),
        mk("Sub", [INPUT_NAME, "input_mean"], ["x_centred"], name="normalise_sub"),
        mk("Div", ["x_centred", "input_std"], ["x_normalised"], name="normalise_div"),
        mk("Gemm", ["x_normalised", "W0", "b0"], ["z0_window"], transB=1, name="gemm0"),
        mk("MatMul", ["f_slope", "Ws"], ["z0_slope"], name="gemm0_slope"),
        mk("MatMul", ["f_excite", "We"], ["z0_excite"], name="gemm0_excite"),
        mk("Add", ["z0_window", "z0_slope"], ["z0_ws"], name="add_slope"),
        mk("Add", ["z0_ws", "z0_excite"], ["z0"], name="add_excite"),
    ]
    lin = [m for m in net.rest if isinstance(m, nn.Linear)]
    cur = "z0"
    for i, m in enumerate(lin, start=1):
        nodes.append(mk(act, [cur], [f"h{i - 1}"], name=f"act{i - 1}"))
        inits[f"W{i}"] = m.weight.detach().cpu().numpy().astype(np.float32)
        inits[f"b{i}"] = m.bias.detach().cpu().numpy().astype(np.float32)
        last = i == len(lin)
        out = OUTPUT_NAME if last else f"z{i}"
        nodes.append(mk("Gemm", [f"h{i - 1}", f"W{i}", f"b{i}"], [out], transB=1, name=f"gemm{i}"))
        cur = out
    graph = helper.make_graph(
        nodes, "slip_mlp_slope_features",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", 2 * window])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", 1])],
        initializer=[numpy_helper.from_array(np.ascontiguousarray(v, np.float32), k) for k, v in inits.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="optislip",
                              doc_string=doc)
    model.ir_version = IR_VERSION
    helper.set_model_props(model, {"window": str(window), "layout": "lam_1,mu_1,...,lam_P,mu_P", "features": KIND,
                                   **(metadata or {})})
    onnx.checker.check_model(model)
    return model


def read_slope_net(path) -> dict[str, np.ndarray] | None:
    """The trained weights of a :func:`slope_net_onnx` file (None if the file has no slope front-end): ``mean``,
    ``std``, ``W0``/``b0`` (window part of the first layer, torch layout (out, in)), ``Ws``/``We`` (front-end
    part, (features, out)) and ``W1``, ``b1``, ... of the later layers."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    if {p.key: p.value for p in m.metadata_props}.get("features") != KIND:
        return None
    init = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    out = {"mean": init["input_mean"].reshape(-1), "std": init["input_std"].reshape(-1)}
    out.update({k: v for k, v in init.items() if k[0] in "Wb" and k[1:].isdigit() or k in ("Ws", "We")})
    return out
