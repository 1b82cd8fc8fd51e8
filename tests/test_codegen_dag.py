"""ONNX → C code generation for DAG-shaped graphs (estimator/codegen.py): fan-out, two run-time operands.

Like tests/test_codegen.py: the generated header is compiled with the system C compiler, called through
ctypes and compared with onnxruntime (the independent reference) and with ``run_program``.
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from optislip.estimator import codegen
from test_codegen import CC, compile_networks, make_graph, ort_run

pytestmark = pytest.mark.skipif(CC is None, reason="needs a C compiler")

P = 50  # window pairs: x = (lambda_1, mu_1, ..., lambda_P, mu_P)


def feature_graph(rng: np.random.Generator, *, elem=TensorProto.FLOAT, eps: float = 1e-4,
                  hidden: tuple[int, int] = (64, 48)) -> onnx.ModelProto:
    """A feature front-end (finite differences, a least-squares slope, an energy) in front of an MLP.

    A1 is random with every column summing to zero over the slip entries and over the friction entries,
    so a constant window maps to (nearly) zero differences: den = den0 + eps guards the slope there.
    """
    dt = np.float64 if elem == TensorProto.DOUBLE else np.float32
    n, h1, h2 = 2 * P, *hidden
    a1 = rng.normal(size=(n, n))
    a1[0::2] -= a1[0::2].mean(axis=0)
    a1[1::2] -= a1[1::2].mean(axis=0)
    inits = {
        "A1": a1 / np.sqrt(n), "A2l": rng.normal(size=(n, P)) / np.sqrt(n),
        "A2m": rng.normal(size=(n, P)) / np.sqrt(n), "ones": np.ones((P, 1)), "eps": np.array([eps]),
        "ks": rng.normal(size=(1, 8)), "ke": rng.normal(size=(1, 6)),
        "mean": rng.uniform(0, 1, n), "std": rng.uniform(0.3, 1.5, n),
        "W1": rng.normal(size=(h1, n)) / np.sqrt(n), "b1": rng.normal(scale=0.1, size=h1),
        "Ws": rng.normal(size=(8, h1)) / np.sqrt(8), "We": rng.normal(size=(6, h1)) / np.sqrt(6),
        "W2": rng.normal(size=(h2, h1)) / np.sqrt(h1), "b2": rng.normal(scale=0.1, size=h2),
        "W3": rng.normal(size=(1, h2)) / np.sqrt(h2), "b3": rng.normal(scale=0.1, size=1),
    }
    inits = {k: np.asarray(v, dtype=dt) for k, v in inits.items()}
    node = helper.make_node
    nodes = [
        node("MatMul", ["x", "A1"], ["diff"], name="diff"),
        node("MatMul", ["diff", "A2l"], ["dl"], name="dl"),
        node("MatMul", ["diff", "A2m"], ["dm"], name="dm"),
        node("Mul", ["dl", "dm"], ["pl"], name="pl"),
        node("MatMul", ["pl", "ones"], ["num"], name="num"),
        node("Mul", ["dl", "dl"], ["sq"], name="sq"),
        node("MatMul", ["sq", "ones"], ["den0"], name="den0"),
        node("Add", ["den0", "eps"], ["den"], name="den"),
        node("Div", ["num", "den"], ["slope"], name="slope"),
        node("MatMul", ["slope", "ks"], ["fs0"], name="fs0"),
        node("Tanh", ["fs0"], ["fs"], name="fs"),
        node("MatMul", ["den0", "ke"], ["fe0"], name="fe0"),
        node("Tanh", ["fe0"], ["fe"], name="fe"),
        node("Sub", ["x", "mean"], ["xc"], name="center"),
        node("Div", ["xc", "std"], ["xn"], name="scale"),
        node("Gemm", ["xn", "W1", "b1"], ["h1a"], name="fc1", transB=1),
        node("MatMul", ["fs", "Ws"], ["hs"], name="hs"),
        node("MatMul", ["fe", "We"], ["he"], name="he"),
        node("Add", ["h1a", "hs"], ["h1b"], name="h1b"),
        node("Add", ["h1b", "he"], ["h1"], name="h1"),
        node("Relu", ["h1"], ["z1"], name="relu1"),
        node("Gemm", ["z1", "W2", "b2"], ["h2"], name="fc2", transB=1),
        node("Relu", ["h2"], ["z2"], name="relu2"),
        node("Gemm", ["z2", "W3", "b3"], ["y"], name="fc3", transB=1),
    ]
    return make_graph(nodes, inits, in_shape=("N", 2 * P), out_shape=["N", 1], elem=elem)


def windows(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Random windows, nearly constant windows (base + 1e-6 noise) and exactly constant windows."""
    def constant(m: int) -> np.ndarray:
        x = np.empty((m, 2 * P), np.float32)
        x[:, 0::2] = rng.uniform(0, 1, (m, 1))
        x[:, 1::2] = rng.uniform(0, 1.3, (m, 1))
        return x

    rand = np.empty((n, 2 * P), np.float32)
    rand[:, 0::2] = rng.uniform(0, 1, (n, P))
    rand[:, 1::2] = rng.uniform(0, 1.3, (n, P))
    near = (constant(n) + 1e-6 * rng.normal(size=(n, 2 * P))).astype(np.float32)
    return {"random": rand, "nearly constant": near, "constant": constant(n)}


def _max_rel_err(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))


# ---------------------------------------------------------------------------------------------- parity


def test_feature_graph_matches_onnxruntime(tmp_path):
    m = feature_graph(np.random.default_rng(21))
    assert codegen.validate_model(m) == []
    prog = codegen.lower_model(m)
    assert not prog.is_chain and any(s.kind == "binary2" for s in prog.steps)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    fast = compile_networks(tmp_path / "a", {"feat": m})["feat"]
    portable = compile_networks(tmp_path / "b", {"feat": m}, extra_flags=["-DFEAT_NO_DISPATCH"])["feat"]
    assert (fast.n_in, fast.n_out) == (2 * P, 1)
    for what, x in windows(np.random.default_rng(5), 2000).items():
        ref = ort_run(m, x)
        y = fast(x)
        np.testing.assert_array_equal(y, portable(x), err_msg=what)
        assert _max_rel_err(y, ref) <= 1e-5, what
        assert _max_rel_err(codegen.run_program(prog, x), ref) <= 1e-5, what


def test_feature_graph_in_double_matches_numpy(tmp_path):
    m = feature_graph(np.random.default_rng(22), elem=TensorProto.DOUBLE)
    f = compile_networks(tmp_path, {"dfeat": m})["dfeat"]
    prog = codegen.lower_model(m)
    for what, x in windows(np.random.default_rng(6), 500).items():
        x = x.astype(np.float64)
        exact = codegen.run_program(prog, x)
        assert _max_rel_err(f(x), exact) <= 1e-12, what
        assert _max_rel_err(f(x), ort_run(m, x)) <= 1e-5, what


def _row_scalar_model(op: str, scalar_first: bool, rng: np.random.Generator) -> onnx.ModelProto:
    """u [N, 5] and s [N, 1], both computed (positive: Sigmoid + 0.5); y = op(s, u) or op(u, s)."""
    node = helper.make_node
    ins = ["s", "u"] if scalar_first else ["u", "s"]
    return make_graph(
        [node("MatMul", ["x", "Wu"], ["u0"], name="mm_u"),
         node("Sigmoid", ["u0"], ["u1"], name="sig_u"),
         node("Add", ["u1", "half"], ["u"], name="pos_u"),
         node("MatMul", ["x", "Ws"], ["s0"], name="mm_s"),
         node("Sigmoid", ["s0"], ["s1"], name="sig_s"),
         node("Add", ["s1", "half"], ["s"], name="pos_s"),
         node(op, ins, ["y"], name="the_op")],
        {"Wu": rng.normal(size=(6, 5)).astype(np.float32), "Ws": rng.normal(size=(6, 1)).astype(np.float32),
         "half": np.array(0.5, np.float32)},
        in_shape=("N", 6), out_shape=["N", 5])


def test_row_scalar_broadcast_both_operand_orders(tmp_path):
    rng = np.random.default_rng(7)
    models = {f"{op.lower()}_{'sf' if first else 'sl'}": _row_scalar_model(op, first, rng)
              for op in ("Add", "Sub", "Mul", "Div") for first in (False, True)}
    fns = compile_networks(tmp_path, models)
    x = rng.normal(size=(300, 6)).astype(np.float32)
    for name, m in models.items():
        prog = codegen.lower_model(m)
        (last,) = [s for s in prog.steps if s.kind == "binary2"]
        assert last.bcast == ("a" if name.endswith("_sf") else "b"), name
        ref = ort_run(m, x)
        assert np.max(np.abs(fns[name](x) - ref)) <= 1e-6, name
        assert np.max(np.abs(codegen.run_program(prog, x) - ref)) <= 1e-6, name


def test_fan_out_and_in_place_steps_do_not_clobber_live_tensors(tmp_path):
    """Tensors read again later (x, a, r) must survive element-wise steps that could work in place."""
    rng = np.random.default_rng(8)
    node = helper.make_node
    m = make_graph(
        [node("Relu", ["x"], ["r"], name="relu_x"),          # x is read again below: not in place
         node("Mul", ["x", "r"], ["a"], name="x_times_r"),
         node("Tanh", ["a"], ["t"], name="tanh_a"),          # a is read again below
         node("Sub", ["t", "a"], ["d"], name="t_minus_a"),   # a dies here: written in place
         node("Mul", ["d", "d"], ["d2"], name="square"),     # one tensor as both operands
         node("Div", ["r", "two"], ["rh"], name="r_half"),
         node("Add", ["d2", "rh"], ["e"], name="plus_r"),
         node("Sub", ["e", "x"], ["y"], name="minus_x"),
         node("Tanh", ["e"], ["unused"], name="dead_branch")],
        {"two": np.array(2.0, np.float32)}, in_shape=("N", 7), out_shape=["N", 7])
    prog = codegen.lower_model(m)
    assert "dead_branch" not in " ".join(prog.summary())
    f = compile_networks(tmp_path, {"fan": m})["fan"]
    x = rng.normal(size=(200, 7)).astype(np.float32)
    ref = ort_run(m, x)
    # relative: values reach ~90, where one float32 rounding of tanh (squared) is a few 1e-6
    assert _max_rel_err(f(x), ref) <= 1e-6
    assert _max_rel_err(codegen.run_program(prog, x), ref) <= 1e-6


def test_output_read_by_a_later_node_is_kept(tmp_path):
    rng = np.random.default_rng(9)
    node = helper.make_node
    m = make_graph(
        [node("Gemm", ["x", "W", "b"], ["y"], name="fc", transB=1),
         node("Relu", ["y"], ["r"], name="relu_after_output")],
        {"W": rng.normal(size=(3, 4)).astype(np.float32), "b": rng.normal(size=3).astype(np.float32)},
        out_shape=["N", 3])
    x = rng.normal(size=(50, 4)).astype(np.float32)
    f = compile_networks(tmp_path, {"keep": m})["keep"]
    assert np.max(np.abs(f(x) - ort_run(m, x))) <= 1e-6


def _random_dag(rng: np.random.Generator, n_in: int) -> onnx.ModelProto:
    """Dense, unary and element-wise nodes reading random earlier tensors (fan-out, [N, 1] broadcasts)."""
    node = helper.make_node
    widths = {"x": n_in}
    nodes, inits = [], {}
    for j in range(int(rng.integers(6, 16))):
        names = list(widths)
        a = names[int(rng.integers(len(names)))]
        kind = rng.choice(["dense", "unary", "const", "dyn", "dyn", "dyn"])
        out = f"t{j}"
        if kind == "dense":
            w = int(rng.choice([1, 3, 8, 33]))
            inits[f"W{j}"] = rng.normal(scale=1 / np.sqrt(widths[a]), size=(widths[a], w)).astype(np.float32)
            nodes.append(node("MatMul", [a, f"W{j}"], [f"m{j}"], name=f"mm{j}"))
            nodes.append(node("Tanh", [f"m{j}"], [out], name=f"tanh{j}"))
            widths[out] = w
            continue
        if kind == "unary":
            nodes.append(node(str(rng.choice(["Relu", "Tanh", "Sigmoid"])), [a], [out], name=f"u{j}"))
        elif kind == "const":
            inits[f"c{j}"] = rng.uniform(0.5, 1.5, widths[a]).astype(np.float32)
            op = str(rng.choice(["Add", "Sub", "Mul", "Div"]))
            ins = [a, f"c{j}"] if op == "Div" or rng.random() < 0.5 else [f"c{j}", a]
            nodes.append(node(op, ins, [out], name=f"c{j}"))
        else:
            partners = [n for n in names if widths[n] == widths[a] or widths[n] == 1 or widths[a] == 1]
            b = partners[int(rng.integers(len(partners)))]
            width = max(widths[a], widths[b])
            op = str(rng.choice(["Add", "Sub", "Mul", "Div"]))
            if op == "Div":  # a divisor in [1, 2]
                nodes.append(node("Sigmoid", [b], [f"s{j}"], name=f"sig{j}"))
                nodes.append(node("Add", [f"s{j}", "one"], [f"p{j}"], name=f"pos{j}"))
                b = f"p{j}"
                inits["one"] = np.array(1.0, np.float32)
            ins = [a, b] if rng.random() < 0.5 or op == "Div" else [b, a]
            nodes.append(node(op, ins, [out], name=f"d{j}"))
            widths[out] = width
            continue
        widths[out] = widths[a]
    last = list(widths)[-1]
    nodes.append(node("Identity", [last], ["y"], name="out"))
    return make_graph(nodes, inits, in_shape=("N", n_in), out_shape=["N", widths[last]])


def test_random_dags_match_onnxruntime(tmp_path):
    rng = np.random.default_rng(12)
    models = {f"g{j}": _random_dag(rng, int(rng.integers(1, 12))) for j in range(12)}
    fns = compile_networks(tmp_path, models)
    for name, m in models.items():
        x = rng.normal(size=(100, fns[name].n_in)).astype(np.float32)
        ref = ort_run(m, x)
        scale = max(1.0, float(np.max(np.abs(ref))))
        assert np.max(np.abs(fns[name](x) - ref)) <= 1e-5 * scale, name
        assert np.max(np.abs(codegen.run_program(codegen.lower_model(m), x) - ref)) <= 1e-5 * scale, name


def test_plain_mlp_keeps_two_buffers_and_chain_summary():
    rng = np.random.default_rng(10)
    m = make_graph(
        [helper.make_node("Sub", ["x", "mu"], ["a"], name="center"),
         helper.make_node("Gemm", ["a", "W1", "b1"], ["h"], name="fc1", transB=1),
         helper.make_node("Relu", ["h"], ["z"], name="relu"),
         helper.make_node("Gemm", ["z", "W2", "b2"], ["y"], name="fc2", transB=1)],
        {"mu": rng.normal(size=4).astype(np.float32), "W1": rng.normal(size=(40, 4)).astype(np.float32),
         "b1": rng.normal(size=40).astype(np.float32), "W2": rng.normal(size=(1, 40)).astype(np.float32),
         "b2": rng.normal(size=1).astype(np.float32)}, out_shape=["N", 1])
    prog = codegen.lower_model(m)
    assert prog.is_chain
    assert prog.summary() == ["sub const[4] (center)", "dense 4->40 (fc1)", "relu [40] (relu)", "dense 40->1 (fc2)"]
    text = codegen.generate_c(m)
    assert "buf0[4], buf1[64];" in text and "buf2" not in text  # ping-pong; fc1 writes 2 tiles of 32


# ---------------------------------------------------------------------------------------------- refusals


def _mismatch_model(a_width: int, b_width: int) -> onnx.ModelProto:
    rng = np.random.default_rng(0)
    node = helper.make_node
    return make_graph([node("MatMul", ["x", "Wa"], ["a"], name="mm_a"),
                       node("MatMul", ["x", "Wb"], ["b"], name="mm_b"),
                       node("Add", ["a", "b"], ["bad"], name="bad_add"),
                       node("Identity", ["bad"], ["y"], name="out")],
                      {"Wa": rng.normal(size=(4, a_width)).astype(np.float32),
                       "Wb": rng.normal(size=(4, b_width)).astype(np.float32)}, out_shape=None)


@pytest.mark.parametrize("wa, wb", [(3, 2), (2, 3)])
def test_unsupported_dynamic_broadcast_names_node_and_shapes(wa, wb):
    m = _mismatch_model(wa, wb)
    with pytest.raises(codegen.UnsupportedModelError) as info:
        codegen.lower_model(m)
    msg = str(info.value)
    assert "bad_add" in msg and "Add" in msg and f"['N', {wa}]" in msg and f"['N', {wb}]" in msg
    problems = codegen.validate_model(m)
    assert len(problems) == 1 and "bad_add" in problems[0]


def test_rank_changing_dynamic_broadcast_is_refused():
    """[N, 1] onto [N] would broadcast to [N, N] in ONNX: not one element per row, so refused."""
    rng = np.random.default_rng(0)
    node = helper.make_node
    m = make_graph([node("MatMul", ["x", "W"], ["a"], name="mm"),              # [N, 1]
                    node("MatMul", ["x", "v"], ["b"], name="mv"),              # [N]
                    node("Mul", ["a", "b"], ["y"], name="rank_grow")],
                   {"W": rng.normal(size=(4, 1)).astype(np.float32), "v": rng.normal(size=4).astype(np.float32)},
                   out_shape=None)
    problems = codegen.validate_model(m)
    assert len(problems) == 1 and "rank_grow" in problems[0] and "['N', 1]" in problems[0] and "['N']" in problems[0]


def test_unsupported_node_the_output_does_not_need_is_ignored(tmp_path):
    """A dead branch (here a Gemm of two computed tensors and a node after it) is dropped, not refused."""
    rng = np.random.default_rng(1)
    node = helper.make_node
    m = make_graph([node("MatMul", ["x", "Wa"], ["a"], name="mm_a"),
                    node("MatMul", ["x", "Wb"], ["b"], name="mm_b"),
                    node("Gemm", ["a", "b"], ["g"], name="dyn_gemm", transB=1),
                    node("Tanh", ["g"], ["g2"], name="after_dyn_gemm"),
                    node("Relu", ["a"], ["y"], name="out")],
                   {"Wa": rng.normal(size=(4, 3)).astype(np.float32),
                    "Wb": rng.normal(size=(4, 3)).astype(np.float32)}, out_shape=["N", 3])
    assert codegen.validate_model(m) == []
    prog = codegen.lower_model(m)
    assert [s.node for s in prog.steps] == ["mm_a", "out"] and prog.is_chain
    f = compile_networks(tmp_path, {"dead": m})["dead"]
    x = rng.normal(size=(20, 4)).astype(np.float32)
    assert np.max(np.abs(f(x) - ort_run(m, x))) <= 1e-6
    # the same node on the output's path is refused as before
    m.graph.node[-1].input[0] = "g2"
    m.graph.output[0].type.tensor_type.shape.dim[1].dim_param = "N"
    problems = codegen.validate_model(m)
    assert len(problems) == 1 and "dyn_gemm" in problems[0] and "dynamic weight" in problems[0]
