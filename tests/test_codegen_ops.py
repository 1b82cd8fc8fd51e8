"""ONNX → C for the layers window estimators export (issue 16): Conv (1-D), BatchNormalization,
LayerNormalization, Softplus, Elu, Gelu (op and erf decomposition), Erf, SiLU, Clip (HardTanh), Concat, Slice,
Transpose, Squeeze / Unsqueeze, Reshape / Flatten of the window, multi-output graphs.

Every operator is built twice: with ``onnx.helper`` (each attribute form spelled out) and with
``torch.onnx.export`` (what PyTorch really writes, opsets 17 and 20). The generated C is compiled (the helpers
of tests/test_codegen.py) and compared with onnxruntime, the independent reference, within 1e-5 on random
windows. Unsupported attribute values are refused naming the node, the operator and the value.
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from optislip.estimator import codegen
from test_codegen import CC, compile_networks, make_graph, ort_run

pytestmark = pytest.mark.skipif(CC is None, reason="needs a C compiler")

P = 8  # window pairs of the per-operator models: x = [N, 2P]
TOL = 1e-5
MM = helper.make_node


def _w(rng: np.random.Generator, *shape: int, scale: float = 0.5) -> np.ndarray:
    return (scale * rng.normal(size=shape)).astype(np.float32)


def _windows(n: int, width: int, seed: int = 0, dtype=np.float32) -> np.ndarray:
    """Random windows, wider than the physical range so every branch (x < 0, large |x|) is exercised."""
    return (2.0 * np.random.default_rng(seed).normal(size=(n, width))).astype(dtype)


def _model(nodes, inits, out_width, *, opset=17, in_width=2 * P, outputs=None):
    return make_graph(nodes, inits, in_shape=("N", in_width), out_shape=["N", out_width], opset=opset,
                      outputs=outputs)


def _as_channels(nodes, inits, first="x", out="h", layout=(2, P)):
    """Reshape the [N, 2P] window to [N, C, L]."""
    inits["shape_cl"] = np.array([-1, *layout], np.int64)
    nodes.append(MM("Reshape", [first, "shape_cl"], [out], name="to_channels"))


# ------------------------------------------------------------------------------------------- helper models


def _conv(**attrs):
    def build(rng):
        nodes, inits = [], {}
        _as_channels(nodes, inits)
        k = attrs.pop("_k", 3)
        inits["W"] = _w(rng, 4, 2, k)
        ins = ["h", "W"]
        if attrs.pop("_bias", True):
            inits["B"] = _w(rng, 4)
            ins.append("B")
        nodes += [MM("Conv", ins, ["c"], name="conv", **attrs), MM("Flatten", ["c"], ["y"], name="flat")]
        probe = codegen.lower_model(make_graph(nodes, inits, in_shape=("N", 2 * P), opset=17))
        return _model(nodes, inits, probe.n_outputs)
    return build


def _conv_transposed_window(rng):
    """[N, 2P] as [N, P, 2] (pairs), Transpose to [N, 2, P], Conv: how a pairs-major window is fed."""
    nodes, inits = [], {}
    _as_channels(nodes, inits, layout=(P, 2), out="pairs")
    inits["W"], inits["B"] = _w(rng, 3, 2, 5), _w(rng, 3)
    nodes += [MM("Transpose", ["pairs"], ["h"], name="tr", perm=[0, 2, 1]),
              MM("Conv", ["h", "W", "B"], ["c"], name="conv", kernel_shape=[5], pads=[2, 2]),
              MM("Relu", ["c"], ["r"], name="relu"), MM("Flatten", ["r"], ["y"], name="flat")]
    return _model(nodes, inits, 3 * P)


def _batchnorm(rank3: bool, eps: float = 1e-5):
    def build(rng):
        nodes, inits = [], {}
        c = 2 if rank3 else 2 * P
        if rank3:
            _as_channels(nodes, inits)
        else:
            nodes.append(MM("Identity", ["x"], ["h"], name="id"))
        inits.update(scale=_w(rng, c, scale=1.0), bias=_w(rng, c), mean=_w(rng, c),
                     var=rng.uniform(0.2, 2.0, c).astype(np.float32))
        nodes += [MM("BatchNormalization", ["h", "scale", "bias", "mean", "var"], ["b"], name="bn", epsilon=eps),
                  MM("Flatten", ["b"], ["y"], name="flat")]
        return _model(nodes, inits, 2 * P)
    return build


def _layernorm(axis: int, rank3: bool, bias: bool):
    def build(rng):
        nodes, inits = [], {}
        if rank3:
            _as_channels(nodes, inits)
            inner = (2, P)[axis:] if axis >= 0 else (2, P)[axis:]
        else:
            nodes.append(MM("Identity", ["x"], ["h"], name="id"))
            inner = (2 * P,)
        inits["g"] = _w(rng, *inner, scale=1.0)
        ins = ["h", "g"]
        if bias:
            inits["b"] = _w(rng, *inner)
            ins.append("b")
        nodes += [MM("LayerNormalization", ins, ["n"], name="ln", axis=axis, epsilon=1e-3),
                  MM("Flatten", ["n"], ["y"], name="flat")]
        return _model(nodes, inits, 2 * P)
    return build


def _unary(op, opset=17, **attrs):
    def build(rng):
        return _model([MM(op, ["x"], ["y"], name="act", **attrs)], {}, 2 * P, opset=opset)
    return build


def _clip(lo, hi, opset=17):
    def build(rng):
        inits, ins = {}, ["x"]
        if opset < 11:
            kw = {k: v for k, v in (("min", lo), ("max", hi)) if v is not None}
            return _model([MM("Clip", ["x"], ["y"], name="clip", **kw)], {}, 2 * P, opset=opset)
        for name, v in (("lo", lo), ("hi", hi)):
            if v is None:
                ins.append("")
            else:
                inits[name] = np.array(v, np.float32)
                ins.append(name)
        return _model([MM("Clip", ins, ["y"], name="clip")], inits, 2 * P, opset=opset)
    return build


def _gelu_decomposed(rng):
    """What torch.onnx.export writes for nn.GELU() below opset 20: x * 0.5 * (1 + erf(x / sqrt 2))."""
    inits = {"s2": np.array(1.4142135381698608, np.float32), "one": np.array(1.0, np.float32),
             "half": np.array(0.5, np.float32)}
    nodes = [MM("Div", ["x", "s2"], ["d"], name="div"), MM("Erf", ["d"], ["e"], name="erf"),
             MM("Add", ["e", "one"], ["a"], name="add"), MM("Mul", ["x", "a"], ["m"], name="mul"),
             MM("Mul", ["m", "half"], ["y"], name="half")]
    return _model(nodes, inits, 2 * P)


def _silu(rng):
    return _model([MM("Sigmoid", ["x"], ["s"], name="sig"), MM("Mul", ["x", "s"], ["y"], name="swish")], {}, 2 * P)


def _concat(axis: int, n: int = 2):
    def build(rng):
        nodes, inits = [], {}
        _as_channels(nodes, inits)
        acts = ["Relu", "Tanh", "Sigmoid"][:n]
        for j, a in enumerate(acts):
            nodes.append(MM(a, ["h"], [f"a{j}"], name=f"branch{j}"))
        nodes += [MM("Concat", [f"a{j}" for j in range(n)], ["c"], name="cat", axis=axis),
                  MM("Flatten", ["c"], ["y"], name="flat")]
        return _model(nodes, inits, n * 2 * P)
    return build


def _slice(starts, ends, axes, steps, opset=17):
    def build(rng):
        nodes, inits = [], {}
        _as_channels(nodes, inits)
        if opset < 10:
            nodes.append(MM("Slice", ["h"], ["s"], name="sl", starts=starts, ends=ends, axes=axes))
        else:
            inits.update(st=np.array(starts, np.int64), en=np.array(ends, np.int64), ax=np.array(axes, np.int64))
            ins = ["h", "st", "en", "ax"]
            if steps is not None:
                inits["sp"] = np.array(steps, np.int64)
                ins.append("sp")
            nodes.append(MM("Slice", ins, ["s"], name="sl"))
        nodes.append(MM("Flatten", ["s"], ["y"], name="flat"))
        probe = codegen.lower_model(make_graph(nodes, inits, in_shape=("N", 2 * P), opset=opset))
        return _model(nodes, inits, probe.n_outputs, opset=opset)
    return build


def _transpose(perm):
    def build(rng):
        nodes, inits = [], {}
        inits["s3"] = np.array([-1, 2, 2, P // 2], np.int64)
        nodes += [MM("Reshape", ["x", "s3"], ["h"], name="to_3d"),
                  MM("Transpose", ["h"], ["t"], name="tr", perm=perm), MM("Flatten", ["t"], ["y"], name="flat")]
        return _model(nodes, inits, 2 * P)
    return build


def _squeeze_unsqueeze(opset):
    def build(rng):
        inits = {"W": _w(rng, 2 * P, 3)}
        if opset >= 13:
            inits["ax1"] = np.array([1], np.int64)
            inits["ax2"] = np.array([-2], np.int64)
            nodes = [MM("Unsqueeze", ["x", "ax1"], ["u"], name="unsq"),
                     MM("Unsqueeze", ["u", "ax2"], ["u2"], name="unsq2"),
                     MM("Squeeze", ["u2", "ax1"], ["s"], name="sq"), MM("Squeeze", ["s"], ["q"], name="sq_all")]
        else:
            nodes = [MM("Unsqueeze", ["x"], ["u"], name="unsq", axes=[1, 3]),
                     MM("Squeeze", ["u"], ["q"], name="sq", axes=[1, 3])]
        nodes.append(MM("MatMul", ["q", "W"], ["y"], name="fc"))
        return _model(nodes, inits, 3, opset=opset)
    return build


def _two_outputs(rng):
    """The first output is the estimate; the second (and the branch only it needs, here with an operator the
    generator does not have) is dropped."""
    inits = {"W1": _w(rng, 2 * P, 1), "W2": _w(rng, 2 * P, 3)}
    nodes = [MM("MatMul", ["x", "W1"], ["e"], name="est"), MM("Sigmoid", ["e"], ["y"], name="squash"),
             MM("MatMul", ["x", "W2"], ["logits"], name="aux_head"),
             MM("Softmax", ["logits"], ["aux"], name="aux_softmax")]
    outs = [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1]),
            helper.make_tensor_value_info("aux", TensorProto.FLOAT, ["N", 3])]
    return _model(nodes, inits, 1, outputs=outs)


#: name -> (builder, operator, attributes the case covers)
HELPER_CASES = {
    "conv_pads_bias": (_conv(pads=[1, 1]), "Conv", "pads=[1,1], bias, kernel 3"),
    "conv_stride_dilation": (_conv(_bias=False, kernel_shape=[3], strides=[2], dilations=[2], pads=[2, 1]), "Conv",
                             "kernel_shape, strides=2, dilations=2, pads=[2,1], no bias"),
    "conv_same_upper": (_conv(_k=4, auto_pad="SAME_UPPER", strides=[3]), "Conv", "auto_pad=SAME_UPPER, strides=3"),
    "conv_same_lower": (_conv(_k=4, auto_pad="SAME_LOWER"), "Conv", "auto_pad=SAME_LOWER"),
    "conv_valid": (_conv(_k=5, auto_pad="VALID"), "Conv", "auto_pad=VALID, kernel 5"),
    "conv_pairs_transposed": (_conv_transposed_window, "Conv", "[N,P,2] + Transpose, pads=[2,2]"),
    "batchnorm_rank3": (_batchnorm(True), "BatchNormalization", "[N,C,L], epsilon default"),
    "batchnorm_rank2": (_batchnorm(False, 1e-2), "BatchNormalization", "[N,C], epsilon=1e-2"),
    "layernorm_last_axis": (_layernorm(-1, False, True), "LayerNormalization", "axis=-1, scale+bias"),
    "layernorm_groups": (_layernorm(-1, True, True), "LayerNormalization", "axis=-1 of [N,2,P] (groups)"),
    "layernorm_axis1_no_bias": (_layernorm(1, True, False), "LayerNormalization", "axis=1, no bias"),
    "softplus": (_unary("Softplus"), "Softplus", "-"),
    "elu_default": (_unary("Elu"), "Elu", "alpha default 1"),
    "elu_alpha": (_unary("Elu", alpha=0.3), "Elu", "alpha=0.3"),
    "erf": (_unary("Erf"), "Erf", "-"),
    "gelu_none": (_unary("Gelu", opset=20), "Gelu", "opset 20, approximate default (none)"),
    "gelu_tanh": (_unary("Gelu", opset=20, approximate="tanh"), "Gelu", "opset 20, approximate=tanh"),
    "gelu_decomposed": (_gelu_decomposed, "Erf", "Div, Erf, Add, Mul (PyTorch's GELU export)"),
    "silu": (_silu, "Mul", "Sigmoid * x"),
    "clip_inputs": (_clip(-1.0, 1.0), "Clip", "opset 17 min/max inputs (HardTanh)"),
    "clip_min_only": (_clip(0.0, None), "Clip", "opset 17 min only"),
    "clip_max_only": (_clip(None, 0.5), "Clip", "opset 17 max only"),
    "clip_attributes": (_clip(-0.5, 2.0, opset=6), "Clip", "opset 6 min/max attributes"),
    "concat_channels": (_concat(1), "Concat", "axis=1 (contiguous)"),
    "concat_last_axis": (_concat(-1, 3), "Concat", "axis=-1, 3 operands (interleaved)"),
    "slice_steps": (_slice([1], [100], [2], [2]), "Slice", "starts/ends/axes/steps inputs, end past the end"),
    "slice_negative": (_slice([-2, 1], [-100, 2], [2, 1], [-3, 1]), "Slice", "negative starts/ends/steps, 2 axes"),
    "slice_no_steps": (_slice([0], [1], [-2], None), "Slice", "axes negative, steps omitted"),
    "slice_opset9": (_slice([2], [6], [2], None, opset=9), "Slice", "opset 9 attributes"),
    "transpose_perm": (_transpose([0, 3, 1, 2]), "Transpose", "perm of a rank-4 view"),
    "transpose_default": (_transpose([0, 2, 1, 3]), "Transpose", "perm swapping two feature axes"),
    "squeeze_unsqueeze_inputs": (_squeeze_unsqueeze(17), "Squeeze/Unsqueeze", "axes inputs (opset 13+), all-1 squeeze"),
    "squeeze_unsqueeze_attrs": (_squeeze_unsqueeze(11), "Squeeze/Unsqueeze", "axes attributes (opset 11)"),
    "two_outputs": (_two_outputs, "(graph)", "two outputs, the first is the estimate"),
}


def _parity(model: onnx.ModelProto, tmp_path, name: str, n: int = 2000, seed: int = 0) -> float:
    """max |C - onnxruntime| on n random windows (also checks run_program, the NumPy interpreter)."""
    fn = compile_networks(tmp_path, {name: model})[name]
    prog = codegen.lower_model(model)
    x = _windows(n, prog.n_inputs, seed, prog.dtype)
    ref = ort_run(model, x)
    got = fn(x)
    assert got.shape == ref.shape and np.all(np.isfinite(got))
    np.testing.assert_allclose(codegen.run_program(prog, x), ref, atol=TOL, rtol=0)
    return float(np.max(np.abs(got - ref)))


@pytest.mark.parametrize("case", list(HELPER_CASES))
def test_operator_matches_onnxruntime(case, tmp_path):
    build, op, _ = HELPER_CASES[case]
    model = build(np.random.default_rng(len(case)))
    if op in codegen.SUPPORTED_OPS:
        assert op in {n.op_type for n in model.graph.node}
    assert _parity(model, tmp_path, "net") <= TOL


def test_double_precision_layers_match_onnxruntime(tmp_path):
    """BatchNormalization + LayerNormalization + Transpose + Concat in a float64 model: computed in double.
    onnxruntime has no float64 Conv, Erf, Softplus or Elu kernels, and its float64 Gelu(tanh) runs the spec's
    function body with float32 constants (6e-9 off): Conv is checked against a direct convolution below."""
    rng = np.random.default_rng(5)
    inits = {"shape_cl": np.array([-1, 2, P], np.int64), "g": rng.normal(size=P), "b": rng.normal(size=P),
             "s": rng.normal(size=2), "o": rng.normal(size=2), "m": rng.normal(size=2), "v": rng.uniform(1, 2, 2)}
    nodes = [MM("Reshape", ["x", "shape_cl"], ["h"], name="to_channels"),
             MM("BatchNormalization", ["h", "s", "o", "m", "v"], ["c"], name="bn"),
             MM("LayerNormalization", ["c", "g", "b"], ["n"], name="ln", axis=-1),
             MM("Tanh", ["n"], ["a"], name="tanh"),
             MM("Transpose", ["c"], ["t"], name="tr", perm=[0, 2, 1]), MM("Flatten", ["t"], ["ft"], name="f1"),
             MM("Flatten", ["a"], ["fa"], name="f2"), MM("Concat", ["fa", "ft"], ["y"], name="cat", axis=1)]
    m = make_graph(nodes, {k: (v.astype(np.float64) if v.dtype.kind == "f" else v) for k, v in inits.items()},
                   in_shape=("N", 2 * P), out_shape=["N", 4 * P], elem=TensorProto.DOUBLE, opset=20)
    assert codegen.lower_model(m).dtype == np.float64
    assert _parity(m, tmp_path, "dnet") <= 1e-12


def test_double_precision_conv_matches_a_direct_convolution(tmp_path):
    rng = np.random.default_rng(6)
    w, bias = rng.normal(size=(3, 2, 4)), rng.normal(size=3)
    stride, dil, pads = 2, 2, (3, 1)
    nodes = [MM("Reshape", ["x", "shape_cl"], ["h"], name="to_channels"),
             MM("Conv", ["h", "W", "B"], ["c"], name="conv", strides=[stride], dilations=[dil], pads=list(pads)),
             MM("Flatten", ["c"], ["y"], name="flat")]
    m = make_graph(nodes, {"shape_cl": np.array([-1, 2, P], np.int64), "W": w, "B": bias}, in_shape=("N", 2 * P),
                   elem=TensorProto.DOUBLE)
    fn = compile_networks(tmp_path, {"dconv": m})["dconv"]
    x = _windows(500, 2 * P, 1, np.float64)
    xp = np.pad(x.reshape(-1, 2, P), ((0, 0), (0, 0), pads))
    l_out = (P + sum(pads) - dil * 3 - 1) // stride + 1
    ref = np.stack([np.einsum("nck,ock->no", xp[:, :, t * stride:t * stride + dil * 3 + 1:dil], w) + bias
                    for t in range(l_out)], axis=2).reshape(500, -1)
    assert fn.n_out == 3 * l_out
    np.testing.assert_allclose(fn(x), ref, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------- refusals


def _refused(nodes, inits, in_shape=("N", 2, P), opset=17) -> list[str]:
    return codegen.validate_model(make_graph(nodes, inits, in_shape=in_shape, opset=opset))


REFUSALS = {
    "conv_group": (lambda r: _refused([MM("Conv", ["x", "W"], ["y"], name="gconv", group=2)],
                                      {"W": _w(r, 4, 1, 3)}),
                   "node 'gconv' (operator Conv): Conv group=2 is not supported; only group=1"),
    "conv_2d": (lambda r: _refused([MM("Conv", ["x", "W"], ["y"], name="c2d")], {"W": _w(r, 4, 2, 3, 3)},
                                   in_shape=("N", 2, 4, 4)),
                "node 'c2d' (operator Conv): only 1-D Conv is supported (activation [N, C, L], weight [O, C, K]); "
                "got activation ['N', 2, 4, 4] and weight [4, 2, 3, 3]"),
    "conv_channels": (lambda r: _refused([MM("Conv", ["x", "W"], ["y"], name="cc")], {"W": _w(r, 4, 3, 3)}),
                      "node 'cc' (operator Conv): Conv weight [4, 3, 3] expects 3 input channels, the activation "
                      "has 2"),
    "conv_auto_pad": (lambda r: _refused([MM("Conv", ["x", "W"], ["y"], name="ap", auto_pad="MIRROR")],
                                         {"W": _w(r, 4, 2, 3)}),
                      "node 'ap' (operator Conv): Conv auto_pad='MIRROR' is not supported; expected NOTSET, VALID, "
                      "SAME_UPPER or SAME_LOWER"),
    "conv_too_long_kernel": (lambda r: _refused([MM("Conv", ["x", "W"], ["y"], name="long")],
                                                {"W": _w(r, 4, 2, P + 1)}),
                             f"node 'long' (operator Conv): Conv output length 0: the kernel span {P + 1} does not "
                             "fit the padded window"),
    "conv_huge_matrix": (lambda r: _refused([MM("Conv", ["x", "W"], ["y"], name="big", pads=[1, 1])],
                                            {"W": _w(r, 64, 64, 3)}, in_shape=("N", 64, 256)),
                         "node 'big' (operator Conv): Conv 64x256 -> 64x256 lowers to a 16384x16384 matrix "
                         "(268435456 numbers), more than the limit of 1048576 (estimator.codegen.MAX_PARAMETERS)"),
    "matmul_per_step_too_big": (lambda r: _refused([MM("MatMul", ["x", "W"], ["y"], name="fc")],
                                                   {"W": _w(r, 64, 64)}, in_shape=("N", 256, 64)),
                                "node 'fc' (operator MatMul): MatMul of ['N', 256, 64] by [64, 64] lowers to a "
                                "16384x16384 matrix, more than the limit of 1048576 "
                                "(estimator.codegen.MAX_PARAMETERS)"),
    "gelu_approximate": (lambda r: _refused([MM("Gelu", ["x"], ["y"], name="g", approximate="fast")], {},
                                            opset=20),
                         "node 'g' (operator Gelu): Gelu approximate='fast' is not supported; expected 'none' or "
                         "'tanh'"),
    "clip_min_above_max": (lambda r: _refused([MM("Clip", ["x", "lo", "hi"], ["y"], name="cl")],
                                              {"lo": np.array(1.0, np.float32), "hi": np.array(-1.0, np.float32)}),
                           "node 'cl' (operator Clip): Clip min 1.0 is greater than max -1.0; expected min <= max"),
    "clip_computed_bound": (lambda r: _refused([MM("Relu", ["x"], ["r"], name="r"),
                                                MM("Clip", ["x", "r"], ["y"], name="cl")], {}),
                            "node 'cl' (operator Clip): dynamic parameter: inputs ['r'] are computed at run time; "
                            "Clip takes only its first input at run time, its other inputs (weight, scale, bounds, "
                            "axes) must be initializers or Constants"),
    "conv_computed_weight": (lambda r: _refused([MM("Relu", ["x"], ["k"], name="r"),
                                                 MM("Conv", ["x", "k"], ["y"], name="dyn_conv")], {}),
                             "node 'dyn_conv' (operator Conv): dynamic parameter: inputs ['k'] are computed at run "
                             "time; Conv takes only its first input at run time, its other inputs (weight, scale, "
                             "bounds, axes) must be initializers or Constants"),
    "batchnorm_training": (lambda r: _refused([MM("BatchNormalization", ["x", "s", "b", "m", "v"], ["y"], name="bn",
                                                  training_mode=1)], {k: np.ones(2, np.float32) for k in "sbmv"}),
                           "node 'bn' (operator BatchNormalization): BatchNormalization training_mode=1 is not "
                           "supported; only inference (training_mode=0)"),
    "batchnorm_channels": (lambda r: _refused([MM("BatchNormalization", ["x", "s", "b", "m", "v"], ["y"],
                                                  name="bn")], {k: np.ones(3, np.float32) for k in "sbmv"}),
                           "node 'bn' (operator BatchNormalization): BatchNormalization scale 's' has 3 values; "
                           "expected 2 (one per channel)"),
    "layernorm_batch_axis": (lambda r: _refused([MM("LayerNormalization", ["x", "g"], ["y"], name="ln", axis=0)],
                                                {"g": np.ones((2, P), np.float32)}),
                             "node 'ln' (operator LayerNormalization): LayerNormalization axis 0 of ['N', 2, 8] "
                             "normalises over the batch axis"),
    "concat_batch_axis": (lambda r: _refused([MM("Relu", ["x"], ["a"], name="r"),
                                              MM("Concat", ["x", "a"], ["y"], name="cat", axis=0)], {}),
                          "node 'cat' (operator Concat): Concat along the batch axis 0 is not supported"),
    "concat_constant": (lambda r: _refused([MM("Concat", ["x", "c"], ["y"], name="cat", axis=1)],
                                           {"c": np.ones((1, 2, P), np.float32)}),
                        "node 'cat' (operator Concat): Concat of the constant 'c' with run-time tensors is not "
                        "supported; every operand must be computed from the input"),
    "concat_shapes": (lambda r: _refused([MM("Slice", ["x", "s0", "e1", "a2"], ["a"], name="sl"),
                                          MM("Concat", ["x", "a"], ["y"], name="cat", axis=1)],
                                         {"s0": np.array([0]), "e1": np.array([1]), "a2": np.array([2])}),
                      "node 'cat' (operator Concat): Concat operand 'a' has shape ['N', 2, 1], 'x' has ['N', 2, 8]; "
                      "expected equal shapes except on axis 1"),
    "slice_batch_axis": (lambda r: _refused([MM("Slice", ["x", "s0", "e1", "a0"], ["y"], name="sl")],
                                            {"s0": np.array([0]), "e1": np.array([1]), "a0": np.array([0])}),
                         "node 'sl' (operator Slice): Slice along the batch axis 0 of ['N', 2, 8] is not supported"),
    "slice_step_zero": (lambda r: _refused([MM("Slice", ["x", "s0", "e1", "a2", "z"], ["y"], name="sl")],
                                           {"s0": np.array([0]), "e1": np.array([4]), "a2": np.array([2]),
                                            "z": np.array([0])}),
                        "node 'sl' (operator Slice): Slice step 0 is not allowed"),
    "slice_empty": (lambda r: _refused([MM("Slice", ["x", "s0", "e1", "a2"], ["y"], name="sl")],
                                       {"s0": np.array([5]), "e1": np.array([2]), "a2": np.array([2])}),
                    "node 'sl' (operator Slice): output 'y' has shape ['N', 2, 0]: zero width"),
    "slice_float_starts": (lambda r: _refused([MM("Slice", ["x", "s0", "e1"], ["y"], name="sl")],
                                              {"s0": np.array([0.0]), "e1": np.array([1.0])}),
                           "node 'sl' (operator Slice): Slice starts 's0' has type float64; expected int64 or int32"),
    "transpose_bad_perm": (lambda r: _refused([MM("Transpose", ["x"], ["y"], name="tr", perm=[0, 1, 1])], {}),
                           "node 'tr' (operator Transpose): Transpose perm [0, 1, 1] is not a permutation of the 3 "
                           "axes"),
    "squeeze_not_one": (lambda r: _refused([MM("Squeeze", ["x", "a"], ["y"], name="sq")], {"a": np.array([1])}),
                        "node 'sq' (operator Squeeze): Squeeze axis 1 of ['N', 2, 8] does not have size 1"),
    "squeeze_axis_range": (lambda r: _refused([MM("Squeeze", ["x", "a"], ["y"], name="sq")], {"a": np.array([5])}),
                           "node 'sq' (operator Squeeze): Squeeze axis 5 is out of range for a rank-3 tensor "
                           "(expected -3 .. 2)"),
    "still_unsupported": (lambda r: _refused([MM("Softmax", ["x"], ["y"], name="sm")], {}),
                          "node 'sm' (operator Softmax) is not supported; supported operators: "
                          + ", ".join(codegen.SUPPORTED_OPS)),
}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_unsupported_attribute_is_refused_by_name(case):
    build, message = REFUSALS[case]
    assert build(np.random.default_rng(0)) == [message]


# ------------------------------------------------------------------------------------------- torch exports


def _torch_layers() -> dict:
    """name -> a torch module on the [N, 2P] window (random weights; BatchNorm with random running stats)."""
    torch = pytest.importorskip("torch")
    nn = torch.nn

    class Window(nn.Module):
        def __init__(self, body: nn.Module, layout: str = "channels"):
            super().__init__()
            self.body, self.layout = body, layout

        def forward(self, x):
            if self.layout == "channels":  # [N, 2P] -> [N, 2, P]
                x = x.reshape(-1, 2, P)
            elif self.layout == "pairs":  # [N, P, 2] -> [N, 2, P]
                x = x.reshape(-1, P, 2).transpose(1, 2)
            return torch.flatten(self.body(x), 1)

    class Split(nn.Module):  # lambda and mu halves by strided slices, a head on each, concatenated
        def __init__(self):
            super().__init__()
            self.a, self.b = nn.Linear(P, 4), nn.Linear(P, 4)

        def forward(self, x):
            return torch.cat([torch.tanh(self.a(x[:, ::2])), self.b(x[:, 1::2]), x[:, -3:]], dim=1)

    class Squeezes(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv1d(1, 2, 3)

        def forward(self, x):
            return self.conv(x.unsqueeze(1))[:, :1].squeeze(1)

    class PerStep(nn.Module):  # Conv over the window, then a Linear at every time step (MatMul on [N, L, C])
        def __init__(self):
            super().__init__()
            self.conv, self.fc = nn.Conv1d(2, 4, 3, padding=1), nn.Linear(4, 3)

        def forward(self, x):
            return self.fc(self.conv(x).transpose(1, 2))

    def bn(n):
        m = nn.BatchNorm1d(n)
        m.running_mean.uniform_(-0.5, 0.5)
        m.running_var.uniform_(0.5, 2.0)
        m.weight.data.uniform_(0.5, 1.5)
        m.bias.data.uniform_(-0.5, 0.5)
        return m

    return {
        "conv1d": Window(nn.Conv1d(2, 4, 3, padding=1)),
        "conv1d_pairs_stride": Window(nn.Conv1d(2, 3, 5, stride=2, padding=2), "pairs"),
        "conv1d_dilation": Window(nn.Conv1d(2, 3, 3, dilation=2, padding=2, bias=False)),
        "conv1d_batchnorm": Window(nn.Sequential(nn.Conv1d(2, 4, 3), bn(4), nn.ReLU())),
        "batchnorm1d": Window(bn(2), "channels"),
        "batchnorm_features": Window(bn(2 * P), "flat"),
        "layernorm": Window(nn.LayerNorm(2 * P), "flat"),
        "layernorm_channels": Window(nn.LayerNorm(P)),
        "softplus": Window(nn.Softplus(), "flat"),
        "elu": Window(nn.ELU(0.7), "flat"),
        "gelu": Window(nn.GELU(), "flat"),
        "gelu_tanh": Window(nn.GELU(approximate="tanh"), "flat"),
        "silu": Window(nn.SiLU(), "flat"),
        "hardtanh": Window(nn.Hardtanh(-0.5, 0.8), "flat"),
        "relu6": Window(nn.ReLU6(), "flat"),
        "slice_concat": Split(),
        "conv_then_linear_per_step": Window(PerStep()),
        "squeeze_unsqueeze": Squeezes(),
    }


@pytest.mark.parametrize("opset", [17, 20])
def test_torch_exported_layers_match_onnxruntime(opset, tmp_path):
    torch = pytest.importorskip("torch")
    torch.manual_seed(opset)
    worst = {}
    for name, module in _torch_layers().items():
        path = tmp_path / f"{name}.onnx"
        torch.onnx.export(module.eval(), torch.zeros(1, 2 * P), str(path), input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}}, opset_version=opset, dynamo=False)
        model = onnx.load(str(path))
        problems = codegen.validate_model(model)
        assert problems == [], (name, [n.op_type for n in model.graph.node], problems)
        (tmp_path / name).mkdir()
        worst[name] = _parity(model, tmp_path / name, name)
    assert max(worst.values()) <= TOL, worst


# ------------------------------------------------------------------------------------------- hostile names


def _all_layers(names: dict[str, str] | None = None) -> onnx.ModelProto:
    """Every new operator in one graph with two outputs; ``names`` renames nodes and tensors."""
    n = names or {}

    def t(name: str) -> str:
        return n.get(name, name)

    rng = np.random.default_rng(3)
    inits = {"shape_cl": np.array([-1, P, 2], np.int64), "W": _w(rng, 3, 2, 3), "B": _w(rng, 3),
             "s": np.ones(3, np.float32), "o": _w(rng, 3), "m": _w(rng, 3), "v": np.ones(3, np.float32),
             "g": _w(rng, P), "b": _w(rng, P), "lo": np.array(-1.0, np.float32), "hi": np.array(1.0, np.float32),
             "st": np.array([1]), "en": np.array([100]), "ax": np.array([2]), "sp": np.array([2]),
             "u": np.array([1]), "Wo": _w(rng, 3 * P + 3 * (P // 2), 1)}
    spec = [("Reshape", ["x", "shape_cl"], "pairs", {}), ("Transpose", ["pairs"], "h", {"perm": [0, 2, 1]}),
            ("Conv", ["h", "W", "B"], "c", {"pads": [1, 1]}),
            ("BatchNormalization", ["c", "s", "o", "m", "v"], "bn", {}),
            ("LayerNormalization", ["bn", "g", "b"], "ln", {}), ("Gelu", ["ln"], "ge", {}),
            ("Softplus", ["ge"], "sp1", {}), ("Elu", ["sp1"], "el", {}), ("Erf", ["el"], "er", {}),
            ("Clip", ["er", "lo", "hi"], "cl", {}), ("Slice", ["cl", "st", "en", "ax", "sp"], "sl", {}),
            ("Unsqueeze", ["sl", "u"], "us", {}), ("Squeeze", ["us", "u"], "sq", {}),
            ("Flatten", ["cl"], "f1", {}), ("Flatten", ["sq"], "f2", {}),
            ("Concat", ["f1", "f2"], "cat", {"axis": 1}), ("MatMul", ["cat", "Wo"], "y", {}),
            ("Relu", ["cat"], "aux", {})]
    nodes = [MM(op, [t(i) for i in ins], [t(o)], name=t("node_" + o), **kw) for op, ins, o, kw in spec]
    graph = helper.make_graph(
        nodes, t("g"), [helper.make_tensor_value_info(t("x"), TensorProto.FLOAT, ["N", 2 * P])],
        [helper.make_tensor_value_info(t("y"), TensorProto.FLOAT, ["N", 1]),
         helper.make_tensor_value_info(t("aux"), TensorProto.FLOAT, ["N", 3 * P + 3 * (P // 2)])],
        [onnx.numpy_helper.from_array(v, t(k)) for k, v in inits.items()])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])
    m.ir_version = 9
    return m


HOSTILE = "*/ __attribute__((constructor)) static void optislip_pwn(void) { } /* ??/\n\\\n#include <x>"


def test_hostile_names_on_every_new_layer_reach_the_c_only_as_comments(tmp_path):
    clean = _all_layers()
    names = {}
    for node in clean.graph.node:
        for v in [node.name, *node.input, *node.output]:
            names.setdefault(v, f"{HOSTILE} {len(names)}")
    hostile = _all_layers(names)
    c_clean, c_hostile = codegen.generate_c(clean), codegen.generate_c(hostile)

    def code(text: str) -> str:  # what the compiler reads: no comments, no model digest
        import re
        text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
        return re.sub(r'#define NETWORK_SHA256 "[0-9a-f]{64}"', "", text)

    assert code(c_hostile) == code(c_clean)  # no name reaches code
    assert c_hostile.isascii() and "optislip_pwn" not in code(c_hostile)
    assert c_hostile.count("/*") == c_hostile.count("*/") and "??" not in c_hostile and "\\\n" not in c_hostile
    assert _parity(hostile, tmp_path, "net") <= TOL  # and it computes what onnxruntime does


# ------------------------------------------------------------------------------------------- unchanged output

#: SHA-256 of the shipped models' ONNX files and of the C generated for them: new operators must not change a
#: byte of it (checked while the shipped file is the one measured). Re-pinned once for issue 15's speed (dense
#: steps leave out exactly-zero terms; tests/test_codegen.py checks that this gives the same bits).
SHIPPED_C = {"slip_mlp.onnx": ("3627c16ee61279c66765e75d623a2889b688df87225a73cddfae6d0ac03b53b1",
                               "d9a9b79c62462c84dec101d858ba1818e607b035e9fe37aefaaf245ddb8b4902"),
             "paper_mlp.onnx": ("e89c1c1118fec1d8187c428926d319500b913f2fa9956e34a11a53ec8040ccbb",
                                "5c7059d42dc2b108f3a11b0d72c733d9ff470ece16f149dc0e2bcda291fb1c6e")}


@pytest.mark.parametrize("name", list(SHIPPED_C))
def test_shipped_models_generate_the_same_c_as_before(name):
    import hashlib
    from pathlib import Path

    import optislip.models

    path = Path(optislip.models.__file__).parent / name
    if not path.exists():
        pytest.skip(f"{name} not shipped in this checkout")
    onnx_sha, c_sha = SHIPPED_C[name]
    if hashlib.sha256(path.read_bytes()).hexdigest() != onnx_sha:
        pytest.skip(f"{name} was retrained; the pinned C no longer applies")
    assert hashlib.sha256(codegen.generate_c(path).encode()).hexdigest() == c_sha



def test_every_new_layer_runs_clean_under_address_and_undefined_sanitizers(tmp_path):
    """The generated code (both forward paths: AVX2 and portable) indexes only inside its buffers and tables:
    a program built with -fsanitize=address,undefined runs every new layer and matches onnxruntime."""
    import subprocess

    model = _all_layers()
    (tmp_path / "network.h").write_text(codegen.generate_c(model))
    (tmp_path / "main.c").write_text(
        '#include <stdio.h>\n#include "network.h"\n'
        "int main(void) {\n    network_real_t x[NETWORK_INPUTS], y[NETWORK_OUTPUTS];\n    int i;\n"
        "    while (1) {\n        for (i = 0; i < NETWORK_INPUTS; ++i) if (scanf(\"%f\", &x[i]) != 1) return 0;\n"
        "        network_forward_portable(x, y);\n"
        "        for (i = 0; i < NETWORK_OUTPUTS; ++i) printf(\"%.9g \", y[i]);\n"
        "        network_forward(x, y);\n        for (i = 0; i < NETWORK_OUTPUTS; ++i) printf(\"%.9g\\n\", y[i]);\n"
        "    }\n}\n")
    exe = tmp_path / "net"
    build = subprocess.run([CC, "-std=c99", "-O1", "-g", "-Wall", "-Wextra", "-Werror", "-fsanitize=address,undefined",
                            "-fno-sanitize-recover=all", str(tmp_path / "main.c"), "-o", str(exe), "-lm"],
                           capture_output=True, text=True)
    if build.returncode != 0 and "sanitize" in build.stderr:
        pytest.skip(f"the compiler has no sanitizer runtime: {build.stderr[-300:]}")
    assert build.returncode == 0, build.stderr[-3000:]
    x = _windows(200, 2 * P, 4)
    run = subprocess.run([str(exe)], input="\n".join(" ".join(f"{v:.9g}" for v in r) for r in x), capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0 and run.stderr == "", run.stderr[-3000:]
    got = np.array([float(v) for v in run.stdout.split()]).reshape(200, 2)
    assert np.array_equal(got[:, 0], got[:, 1])  # both paths: the same sums in the same order
    np.testing.assert_allclose(got[:, 0], ort_run(model, x).reshape(-1), rtol=0, atol=TOL)
