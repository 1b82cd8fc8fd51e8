"""ONNX → C code generation (estimator/codegen.py): the generated C must equal onnxruntime.

The generated header is compiled here into a small shared library (gcc) and called through ctypes;
onnxruntime is the independent reference. Unsupported graphs must be refused naming node and operator.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from optislip.estimator import codegen

CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="needs a C compiler")


# ---------------------------------------------------------------------------------------------- helpers


def compile_networks(tmp_path: Path, models: dict[str, onnx.ModelProto | Path], extra_flags=()) -> dict:
    """Generate C for each model (prefix = dict key), compile them into one .so; return callables."""
    src = []
    for prefix, m in models.items():
        (tmp_path / f"{prefix}.h").write_text(codegen.generate_c(m, prefix=prefix))
        src.append(f'#include "{prefix}.h"\n')
        src.append(
            f"void {prefix}_batch(const {prefix}_real_t *x, {prefix}_real_t *y, int n) {{\n"
            f"    for (int j = 0; j < n; ++j) {prefix}_forward(x + (long)j * {prefix.upper()}_INPUTS, "
            f"y + (long)j * {prefix.upper()}_OUTPUTS);\n}}\n"
            f"int {prefix}_inputs(void) {{ return {prefix.upper()}_INPUTS; }}\n"
            f"int {prefix}_outputs(void) {{ return {prefix.upper()}_OUTPUTS; }}\n"
        )
    c_file = tmp_path / "harness.c"
    c_file.write_text("".join(src))
    so = tmp_path / "harness.so"
    cmd = [CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC", str(c_file), "-o", str(so),
           "-lm", *extra_flags]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-4000:]
    lib = ctypes.CDLL(str(so))
    out = {}
    for prefix, m in models.items():
        prog = codegen.lower_model(m)
        dt = prog.dtype
        fn = getattr(lib, f"{prefix}_batch")
        n_in, n_out = getattr(lib, f"{prefix}_inputs")(), getattr(lib, f"{prefix}_outputs")()

        def call(x, fn=fn, n_in=n_in, n_out=n_out, dt=dt):
            x = np.ascontiguousarray(x, dtype=dt).reshape(-1, n_in)
            y = np.zeros((x.shape[0], n_out), dtype=dt)
            fn(x.ctypes.data_as(ctypes.c_void_p), y.ctypes.data_as(ctypes.c_void_p), ctypes.c_int(x.shape[0]))
            return y

        call.n_in, call.n_out = n_in, n_out
        out[prefix] = call
    return out


def ort_run(model: onnx.ModelProto | Path, x: np.ndarray) -> np.ndarray:
    data = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    y = sess.run(None, {name: x})[0]
    return y.reshape(x.shape[0], -1)


def torch_mlp(path: Path, n_in: int, hidden: list[int], act: str, *, norm: tuple | None = None, seed: int = 0,
              out_act: str | None = None) -> Path:
    torch = pytest.importorskip("torch")
    torch.manual_seed(seed)
    acts = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "sigmoid": torch.nn.Sigmoid,
            "leaky": lambda: torch.nn.LeakyReLU(0.1)}
    layers: list = []
    width = n_in
    for h in hidden:
        layers += [torch.nn.Linear(width, h), acts[act]()]
        width = h
    layers.append(torch.nn.Linear(width, 1))
    if out_act:
        layers.append(acts[out_act]())
    net = torch.nn.Sequential(*layers)

    class Normalised(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net
            if norm is not None:
                self.register_buffer("mean", torch.tensor(norm[0], dtype=torch.float32))
                self.register_buffer("std", torch.tensor(norm[1], dtype=torch.float32))

        def forward(self, x):
            if norm is not None:
                x = (x - self.mean) / self.std
            return self.net(x)

    model = Normalised().eval()
    torch.onnx.export(model, torch.zeros(1, n_in), str(path), input_names=["x"], output_names=["y"],
                      dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}}, dynamo=False)
    return path


def make_graph(nodes, inits, *, in_shape=("N", 4), out_shape=None, elem=TensorProto.FLOAT, inputs=None,
               outputs=None, opset=17) -> onnx.ModelProto:
    check = out_shape is not None or outputs is not None  # the checker wants a shape on every output
    inputs = inputs or [helper.make_tensor_value_info("x", elem, list(in_shape))]
    outputs = outputs or [helper.make_tensor_value_info("y", elem, out_shape)]
    graph = helper.make_graph(nodes, "g", inputs, outputs,
                              [numpy_helper.from_array(np.asarray(v), k) for k, v in inits.items()])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    m.ir_version = 8
    if check:
        onnx.checker.check_model(m)
    return m


# ---------------------------------------------------------------------------------------------- parity


def test_paper_shaped_mlp_matches_onnxruntime_on_10000_windows(tmp_path):
    """P = 50, two hidden layers of 250 ReLU (the paper's network), random weights."""
    path = torch_mlp(tmp_path / "mlp.onnx", 100, [250, 250], "relu", seed=1)
    assert codegen.validate_model(path) == []
    f = compile_networks(tmp_path, {"network": path})["network"]
    assert (f.n_in, f.n_out) == (100, 1)
    rng = np.random.default_rng(0)
    x = np.empty((10_000, 100), np.float32)
    x[:, 0::2] = rng.uniform(0, 1, (10_000, 50))      # slip
    x[:, 1::2] = rng.uniform(0, 1.3, (10_000, 50))    # friction
    y_c, y_ort = f(x), ort_run(path, x)
    assert np.max(np.abs(y_c - y_ort)) <= 1e-5
    # the lowered program (NumPy) is a second, independent check of the lowering itself
    assert np.max(np.abs(codegen.run_program(codegen.lower_model(path), x) - y_ort)) <= 1e-5


def test_portable_and_avx2_paths_give_identical_results(tmp_path):
    """The generated header has a portable and (x86-64) an AVX2 version of the forward function; they add
    the same terms in the same order, so their results are bit-identical (and both match onnxruntime)."""
    path = torch_mlp(tmp_path / "mlp.onnx", 60, [70, 40], "tanh", seed=4)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    fast = compile_networks(tmp_path / "a", {"network": path})["network"]
    portable = compile_networks(tmp_path / "b", {"network": path}, extra_flags=["-DNETWORK_NO_DISPATCH"])["network"]
    x = np.random.default_rng(9).uniform(-1, 1.5, (3000, 60)).astype(np.float32)
    np.testing.assert_array_equal(fast(x), portable(x))
    assert np.max(np.abs(portable(x) - ort_run(path, x))) <= 1e-5


def _skipping_model(rng) -> onnx.ModelProto:
    """A front-end matrix whose tiles each read half the inputs, then two ReLU layers, then a 16-wide output
    with a -0.0 bias over a column of zero weights (where leaving out the +0 terms would flip the sign)."""
    w0 = np.zeros((40, 64), np.float32)
    w0[:20, :32] = rng.normal(size=(20, 32)) * (rng.uniform(size=(20, 32)) < 0.5)
    w0[20:, 32:] = rng.normal(size=(20, 32))
    w2 = rng.normal(scale=0.3, size=(48, 16)).astype(np.float32)
    w2[:, 5] = 0.0
    b2 = rng.normal(size=16).astype(np.float32)
    b2[5] = -0.0
    nodes = [helper.make_node("Gemm", ["x", "W0", "B0"], ["h0"], name="front"),
             helper.make_node("Relu", ["h0"], ["a0"], name="act0"),
             helper.make_node("Gemm", ["a0", "W1", "B1"], ["h1"], name="fc1"),
             helper.make_node("Relu", ["h1"], ["a1"], name="act1"),
             helper.make_node("Gemm", ["a1", "W2", "B2"], ["y"], name="fc2")]
    inits = {"W0": w0, "B0": rng.normal(scale=0.5, size=64).astype(np.float32),
             "W1": rng.normal(scale=0.2, size=(64, 48)).astype(np.float32),
             "B1": rng.normal(scale=0.5, size=48).astype(np.float32), "W2": w2, "B2": b2}
    return make_graph(nodes, inits, in_shape=("N", 40), out_shape=["N", 16])


def test_left_out_zero_terms_give_the_same_bits_as_every_term(tmp_path, monkeypatch):
    """Dense steps leave out inputs a ReLU made exactly 0, and per tile the inputs whose weights there are all
    0; the results must be the bits of visiting every input (signs of zero, infinities and NaN included), on
    both code paths, and match onnxruntime."""
    m = _skipping_model(np.random.default_rng(21))
    text = codegen.generate_c(m)
    assert "nz[64]" in text and "nz[48]" not in text  # fc1 skips ReLU zeros; fc2 (the -0.0 bias) does not
    assert "network_r0[" in text and "isfinite(" in text  # the front-end visits half its inputs per tile
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (2000, 40)).astype(np.float32)
    x[:100] = np.where(rng.uniform(size=(100, 40)) < 0.02, np.inf, x[:100])
    x[100:200] = np.where(rng.uniform(size=(100, 40)) < 0.02, np.nan, x[100:200])
    x[200:300] = np.where(rng.uniform(size=(100, 40)) < 0.02, -np.inf, x[200:300])
    x[300:400] = -np.abs(x[300:400])  # many front-end outputs <= 0: whole ReLU layers of zeros
    got = {}
    for name, flags in (("fast", []), ("portable", ["-DNETWORK_NO_DISPATCH"])):
        (tmp_path / name).mkdir()
        got[name] = compile_networks(tmp_path / name, {"network": m}, extra_flags=flags)["network"](x)
    monkeypatch.setattr(codegen, "_dense_modes", lambda p, tile: {j: "all" for j in range(len(p.steps))})
    (tmp_path / "every").mkdir()
    every = compile_networks(tmp_path / "every", {"network": m})["network"](x)
    assert "nz[" not in codegen.generate_c(m)
    for name, y in got.items():
        np.testing.assert_array_equal(y.view(np.uint32), every.view(np.uint32), err_msg=name)
    assert np.signbit(every[400:, 5]).sum() == 0  # the case the -0.0 guard is for did occur (+0 there)
    finite = np.isfinite(x).all(axis=1)
    assert np.isnan(every[~finite]).any()
    assert np.max(np.abs(every[finite] - ort_run(m, x[finite]))) <= 1e-5


def test_second_mlp_tanh_with_input_normalisation(tmp_path):
    """P = 30, three hidden layers of 64 Tanh, (x - mean) / std in the graph: the exporter is general."""
    rng = np.random.default_rng(3)
    mean = rng.uniform(0, 1, 60).astype(np.float32)
    std = rng.uniform(0.2, 2, 60).astype(np.float32)
    path = torch_mlp(tmp_path / "p30.onnx", 60, [64, 64, 64], "tanh", norm=(mean, std), seed=2,
                     out_act="sigmoid")
    ops = [n.op_type for n in onnx.load(str(path)).graph.node]
    assert "Sub" in ops and "Div" in ops and ops.count("Tanh") == 3
    f = compile_networks(tmp_path, {"net30": path})["net30"]
    assert f.n_in == 60
    x = rng.uniform(0, 1.2, (5000, 60)).astype(np.float32)
    assert np.max(np.abs(f(x) - ort_run(path, x))) <= 1e-5


def _random_helper_models(rng: np.random.Generator) -> dict[str, onnx.ModelProto]:
    """Graphs an exporter other than torch could produce: MatMul + Add, Gemm attributes, reshapes."""
    f32 = np.float32
    models = {}
    # MatMul + Add, LeakyRelu, Sigmoid, a Flatten and a batch-preserving Reshape, Mul/Add normalisation
    k, h = 6, 9
    models["mm"] = make_graph(
        [helper.make_node("Mul", ["x", "scale"], ["a"], name="scale_in"),
         helper.make_node("Add", ["shift", "a"], ["b"], name="shift_in"),
         helper.make_node("MatMul", ["b", "W1"], ["c"], name="mm1"),
         helper.make_node("Add", ["c", "b1"], ["d"], name="bias1"),
         helper.make_node("LeakyRelu", ["d"], ["e"], name="lrelu", alpha=0.2),
         helper.make_node("Reshape", ["e", "shape"], ["f"], name="reshape"),
         helper.make_node("Flatten", ["f"], ["g"], name="flatten", axis=1),
         helper.make_node("MatMul", ["g", "W2"], ["p"], name="mm2"),
         helper.make_node("Sigmoid", ["p"], ["y"], name="sig")],
        {"scale": rng.uniform(0.5, 2, k).astype(f32), "shift": rng.normal(size=(1, k)).astype(f32),
         "W1": rng.normal(size=(k, h)).astype(f32), "b1": rng.normal(size=h).astype(f32),
         "shape": np.array([-1, 3, 3], np.int64), "W2": rng.normal(size=(h, 2)).astype(f32)},
        in_shape=("N", k), out_shape=["N", 2])
    # Gemm with transA on a (features, batch) activation, alpha, beta and a (1, N) bias; rsub / rdiv
    models["gemm_t"] = make_graph(
        [helper.make_node("Reshape", ["x", "col"], ["xc"], name="to_column"),
         helper.make_node("Gemm", ["xc", "W", "C"], ["a"], name="gemm_ta", transA=1, transB=1, alpha=0.5, beta=2.0),
         helper.make_node("Sub", ["one", "a"], ["b"], name="one_minus"),
         helper.make_node("Tanh", ["b"], ["c"], name="tanh"),
         helper.make_node("Div", ["two", "c"], ["d"], name="two_over"),
         helper.make_node("Identity", ["d"], ["y"], name="id")],
        {"col": np.array([5, 1], np.int64), "W": rng.normal(size=(7, 5)).astype(f32),
         "C": rng.normal(size=(1, 7)).astype(f32), "one": np.array(1.0, f32), "two": np.array([2.0], f32)},
        in_shape=(1, 5), out_shape=[1, 7])
    # constant on the left: y = (W x^T)^T style with Gemm(A=W const, B=x, transB=1) → (M, batch)
    models["gemm_left"] = make_graph(
        [helper.make_node("Gemm", ["W", "x", "C"], ["a"], name="gemm_left", transB=1),
         helper.make_node("Relu", ["a"], ["y"], name="relu")],
        {"W": rng.normal(size=(3, 4)).astype(f32), "C": rng.normal(size=(3, 1)).astype(f32)},
        in_shape=(1, 4), out_shape=[3, 1])
    # a Constant node and a constant computed from two constants (folded at generation time)
    models["folded"] = make_graph(
        [helper.make_node("Constant", [], ["m"], name="mean", value=numpy_helper.from_array(
            rng.normal(size=4).astype(f32))),
         helper.make_node("Mul", ["m", "half"], ["m2"], name="fold_me"),
         helper.make_node("Sub", ["x", "m2"], ["a"], name="center"),
         helper.make_node("Gemm", ["a", "W"], ["y"], name="gemm_nobias")],
        {"half": np.array(0.5, f32), "W": rng.normal(size=(4, 2)).astype(f32)}, out_shape=["N", 2])
    return models


def test_hand_built_graphs_match_onnxruntime(tmp_path):
    rng = np.random.default_rng(11)
    models = _random_helper_models(rng)
    fns = compile_networks(tmp_path, models)
    for name, m in models.items():
        f = fns[name]
        batch = 1 if name in ("gemm_t", "gemm_left") else 64
        x = rng.normal(size=(batch, f.n_in)).astype(np.float32)
        ref = ort_run(m, x.reshape([batch] + [d.dim_value or batch for d in
                                              m.graph.input[0].type.tensor_type.shape.dim][1:]))
        assert np.max(np.abs(f(x) - ref)) <= 1e-5, name
        assert np.max(np.abs(codegen.run_program(codegen.lower_model(m), x) - ref)) <= 1e-5, name


def test_many_random_mlps_in_one_translation_unit(tmp_path):
    """Random depth / widths / activations; prefixes let several networks share one C file."""
    rng = np.random.default_rng(5)
    acts = ["Relu", "Tanh", "Sigmoid", "LeakyRelu"]
    models = {}
    for j in range(10):
        n_in = int(rng.integers(1, 40))
        widths = [int(rng.integers(1, 70)) for _ in range(int(rng.integers(0, 4)))] + [int(rng.integers(1, 4))]
        nodes, inits, cur, w_in = [], {}, "x", n_in
        for li, w in enumerate(widths):
            inits[f"W{li}"] = rng.normal(scale=1 / np.sqrt(w_in), size=(w, w_in)).astype(np.float32)
            inits[f"B{li}"] = rng.normal(size=w).astype(np.float32)
            nodes.append(helper.make_node("Gemm", [cur, f"W{li}", f"B{li}"], [f"h{li}"], name=f"fc{li}", transB=1))
            cur = f"h{li}"
            if li < len(widths) - 1:
                nodes.append(helper.make_node(acts[int(rng.integers(4))], [cur], [f"a{li}"], name=f"act{li}"))
                cur = f"a{li}"
            w_in = w
        nodes.append(helper.make_node("Identity", [cur], ["y"], name="out"))
        models[f"r{j}"] = make_graph(nodes, inits, in_shape=("N", n_in), out_shape=["N", widths[-1]])
    fns = compile_networks(tmp_path, models)
    for name, m in models.items():
        x = rng.uniform(-2, 2, (200, fns[name].n_in)).astype(np.float32)
        assert np.max(np.abs(fns[name](x) - ort_run(m, x))) <= 1e-5, name


def test_double_precision_model_computes_in_double(tmp_path):
    rng = np.random.default_rng(2)
    d = TensorProto.DOUBLE
    m = make_graph(
        [helper.make_node("Gemm", ["x", "W", "B"], ["a"], name="fc", transB=1),
         helper.make_node("Tanh", ["a"], ["b"], name="t"),
         helper.make_node("MatMul", ["b", "W2"], ["y"], name="fc2")],
        {"W": rng.normal(size=(20, 8)), "B": rng.normal(size=20), "W2": rng.normal(size=(20, 1))},
        in_shape=("N", 8), out_shape=["N", 1], elem=d)
    text = codegen.generate_c(m, prefix="dnet")
    assert "typedef double dnet_real_t;" in text and "DNET_IS_DOUBLE 1" in text
    f = compile_networks(tmp_path, {"dnet": m})["dnet"]
    x = rng.normal(size=(500, 8))
    W, B, W2 = (numpy_helper.to_array(t) for t in m.graph.initializer)
    exact = np.tanh(x @ W.T + B) @ W2  # NumPy in double: C must agree to double rounding
    assert np.max(np.abs(f(x) - exact)) <= 1e-12
    # onnxruntime's double Tanh is a faster approximation (~1e-7 here), so only a loose check against it
    assert np.max(np.abs(f(x) - ort_run(m, x))) <= 1e-5


def test_generated_code_has_no_heap_and_no_io(tmp_path):
    path = torch_mlp(tmp_path / "m.onnx", 10, [16], "relu")
    text = codegen.generate_c(path)
    for forbidden in ("malloc", "calloc", "free(", "printf", "fopen", "stdio.h", "stdlib.h"):
        assert forbidden not in text
    assert "#define NETWORK_INPUTS 10" in text and "#define NETWORK_OUTPUTS 1" in text
    import hashlib
    assert hashlib.sha256(path.read_bytes()).hexdigest() in text


# ---------------------------------------------------------------------------------------------- refusals


def _conv_model() -> onnx.ModelProto:
    """A 2-D Conv (only 1-D Conv over the window is supported, issue 16)."""
    rng = np.random.default_rng(0)
    return make_graph(
        [helper.make_node("Conv", ["x", "K"], ["c"], name="my_conv"),
         helper.make_node("Flatten", ["c"], ["y"], name="flat")],
        {"K": rng.normal(size=(1, 1, 3, 3)).astype(np.float32)}, in_shape=("N", 1, 4, 4), out_shape=None)


def _lstm_model() -> onnx.ModelProto:
    rng = np.random.default_rng(0)
    hs = 4
    return make_graph(
        [helper.make_node("LSTM", ["x", "W", "R"], ["y"], name="the_lstm", hidden_size=hs)],
        {"W": rng.normal(size=(1, 4 * hs, 2)).astype(np.float32),
         "R": rng.normal(size=(1, 4 * hs, hs)).astype(np.float32)},
        in_shape=(5, 1, 2), out_shape=None)


@pytest.mark.parametrize("factory, node, op", [(_conv_model, "my_conv", "Conv"), (_lstm_model, "the_lstm", "LSTM")])
def test_unsupported_operator_is_refused_naming_node_and_operator(factory, node, op, tmp_path):
    m = factory()
    with pytest.raises(codegen.UnsupportedModelError) as info:
        codegen.generate_c(m)
    assert node in str(info.value) and op in str(info.value)
    problems = codegen.validate_model(m)
    assert len(problems) == 1 and node in problems[0] and op in problems[0]
    # also when read from a file
    p = tmp_path / "bad.onnx"
    onnx.save(m, str(p))
    with pytest.raises(codegen.UnsupportedModelError, match=node):
        codegen.lower_model(p)


def test_every_unsupported_node_is_listed():
    rng = np.random.default_rng(0)
    m = make_graph(
        [helper.make_node("Relu", ["x"], ["a"], name="ok"),
         helper.make_node("Softmax", ["a"], ["b"], name="sm"),
         helper.make_node("Dropout", ["b"], ["y"], name="drop")],
        {}, out_shape=["N", 4])
    problems = codegen.validate_model(m)
    assert len(problems) == 2
    assert "sm" in problems[0] and "Softmax" in problems[0] and "drop" in problems[1] and "Dropout" in problems[1]
    del rng


def test_dynamic_weight_is_refused():
    m = make_graph(
        [helper.make_node("Relu", ["x"], ["w"], name="weights_from_input"),
         helper.make_node("Reshape", ["w", "s"], ["w2"], name="as_matrix"),
         helper.make_node("MatMul", ["x", "w2"], ["y"], name="dyn_mm")],
        {"s": np.array([4, 1], np.int64)}, in_shape=(1, 4), out_shape=[1, 1])
    problems = codegen.validate_model(m)
    assert len(problems) == 1 and "dyn_mm" in problems[0] and "MatMul" in problems[0]
    assert "dynamic weight" in problems[0]


def test_weight_given_as_graph_input_is_a_second_input():
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3])
    w = helper.make_tensor_value_info("W", TensorProto.FLOAT, [3, 1])
    m = make_graph([helper.make_node("MatMul", ["x", "W"], ["y"], name="mm")], {}, inputs=[x, w],
                   out_shape=["N", 1])
    problems = codegen.validate_model(m)
    assert any("exactly one input" in p and "'W'" in p for p in problems)


def test_two_outputs_use_the_first_and_integer_types_are_refused():
    y1 = helper.make_tensor_value_info("y1", TensorProto.FLOAT, ["N", 4])
    y2 = helper.make_tensor_value_info("y2", TensorProto.FLOAT, ["N", 4])
    m = make_graph([helper.make_node("Relu", ["x"], ["y1"], name="r1"),
                    helper.make_node("Tanh", ["x"], ["y2"], name="r2")], {}, outputs=[y1, y2])
    prog = codegen.lower_model(m)  # multi-output graphs (issue 16): the first output is the estimate
    assert prog.output_name == "y1" and [s.kind for s in prog.steps] == ["relu"]
    none = make_graph([helper.make_node("Relu", ["x"], ["y1"], name="r1")], {}, outputs=[y1])
    del none.graph.output[:]
    assert codegen.validate_model(none) == [
        "the graph has no output; expected at least one (the first output is the estimate)"]
    mi = make_graph([helper.make_node("Identity", ["x"], ["y"], name="i")], {}, elem=TensorProto.INT32,
                    out_shape=["N", 4])
    problems = codegen.validate_model(mi)
    assert any("INT32" in p and "'x'" in p for p in problems)


def test_batch_mixing_reshape_is_refused():
    m = make_graph([helper.make_node("Reshape", ["x", "s"], ["y"], name="merge_batch")],
                   {"s": np.array([1, -1], np.int64)}, out_shape=None)
    problems = codegen.validate_model(m)
    assert len(problems) == 1 and "merge_batch" in problems[0] and "batch" in problems[0]


def test_broadcast_that_enlarges_the_activation_is_refused():
    m = make_graph([helper.make_node("Add", ["x", "c"], ["y"], name="grow")],
                   {"c": np.zeros((3, 1), np.float32)}, in_shape=("N", 1), out_shape=None)
    problems = codegen.validate_model(m)
    assert len(problems) == 1 and "grow" in problems[0] and "Add" in problems[0]


def test_bad_paths_and_files_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.onnx"):
        codegen.lower_model(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00\x01 this is not protobuf \xff" * 10)
    problems = codegen.validate_model(junk)
    assert len(problems) == 1 and "junk.onnx" in problems[0]
    with pytest.raises(ValueError, match="not a C identifier"):
        codegen.generate_c(_conv_model(), prefix="1bad")
