"""Hostile ONNX files handed to ``optislip export`` (issue 12, ONNX part; issues 13 and 14).

Every string field of an ONNX file is fed hostile text; the export must succeed (the names appear in the
FMU only as whitelisted labels) or be refused with a named reason, the generated C must hold no raw payload
(a constructor payload must not run when plain fmpy loads the FMU), modelDescription.xml must parse and the
HTML documentation must hold no tag from the model. Graphs that would exhaust the exporter or the FMU
(too many nodes, too wide, too many weights, too much stack) and malformed graphs are refused before any C
is compiled, with a message naming the node or tensor and the limit.
"""

from __future__ import annotations

import ctypes
import html.parser
import json
import os
import re
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from optislip.common import escape
from optislip.cosim import build, export
from optislip.estimator import codegen
from optislip.estimator.onnx_guard import DEFAULT_MAX_BYTES, OnnxFileError, OnnxFileNotFoundError

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")

P = 2  # window pairs of the small test estimator: input [N, 4]
HIDDEN = 8
START = {"v_meas": 50.0, "omega_meas": 150.0, "brake_torque": 1500.0}  # constant inputs the FMU samples

CONSTRUCTOR = ('*/\n#include <stdio.h>\n__attribute__((constructor)) static void optislip_pwn(void) '
               '{{ FILE *f = fopen("{marker}", "w"); if (f) fclose(f); }}\n/*')
PAYLOADS = {
    "constructor": CONSTRUCTOR,
    "cdata_end": "]]>",
    "script": "<script>alert(1)</script>",
    "quotes": "\"'\"",
    "nul": "a\x00b",
    "non_ascii": "\u03bb \u03bc \u6f22\u5b57 \u202e",
    "trigraph": "??/\n*??/\n/ ??= x",
    "continuation": "a\\\n*/ b \\",
    "include": "#include </etc/passwd>\n#define x 1",
    "long": "A" * 100_000,
}

# (field, setter) for every string an ONNX file carries that the exporter might print somewhere
FIELDS = ["node_name", "node_doc", "graph_name", "graph_doc", "initializer_name", "initializer_doc", "input_name",
          "output_name", "tensor_name", "value_info", "producer_name", "producer_version", "model_doc",
          "model_domain", "metadata_key", "metadata_value", "opset_domain"]


def estimator_model(text: str = "", fields: tuple[str, ...] | list[str] = ()) -> onnx.ModelProto:
    """A small estimator MLP (input [N, 4] = P 2 pairs, Gemm-Relu-Gemm-Sigmoid, output [N, 1]) with ``text``
    in every one of ``fields`` (names stay unique: the text is appended to our own base names)."""
    def s(field: str, base: str) -> str:
        return base + text if field in fields else base

    rng = np.random.default_rng(1)
    w1 = rng.normal(0, 0.5, (2 * P, HIDDEN)).astype(np.float32)
    b1 = rng.normal(0, 0.1, HIDDEN).astype(np.float32)
    w2 = rng.normal(0, 0.5, (HIDDEN, 1)).astype(np.float32)
    x, y = s("input_name", "x"), s("output_name", "y")
    h, r, z = (s("tensor_name", n) for n in ("h", "r", "z"))
    names = {k: s("initializer_name", k) for k in ("w1", "b1", "w2")}
    inits = [numpy_helper.from_array(a, names[k]) for a, k in ((w1, "w1"), (b1, "b1"), (w2, "w2"))]
    for t in inits:
        t.doc_string = s("initializer_doc", "")
    nodes = [helper.make_node("Gemm", [x, names["w1"], names["b1"]], [h], name=s("node_name", "fc1")),
             helper.make_node("Relu", [h], [r], name=s("node_name", "act")),
             helper.make_node("MatMul", [r, names["w2"]], [z], name=s("node_name", "fc2")),
             helper.make_node("Sigmoid", [z], [y], name=s("node_name", "out"))]
    for n in nodes:
        n.doc_string = s("node_doc", "")
    graph = helper.make_graph(nodes, s("graph_name", "g"),
                              [helper.make_tensor_value_info(x, TensorProto.FLOAT, ["N", 2 * P])],
                              [helper.make_tensor_value_info(y, TensorProto.FLOAT, ["N", 1])], inits,
                              doc_string=s("graph_doc", ""))
    if "value_info" in fields:
        graph.value_info.append(helper.make_tensor_value_info(h, TensorProto.FLOAT, ["N", HIDDEN], doc_string=text))
    opsets = [helper.make_opsetid("", 17)] + ([helper.make_opsetid(text, 1)] if "opset_domain" in fields else [])
    model = helper.make_model(graph, opset_imports=opsets, producer_name=s("producer_name", "optislip"),
                              producer_version=s("producer_version", "1"), doc_string=s("model_doc", ""))
    model.domain = s("model_domain", "")
    props = {"window": str(P), "layout": "lam_1,mu_1,...,lam_P,mu_P"}
    if "metadata_key" in fields:
        props["note" + text] = "x"
    if "metadata_value" in fields:
        props["note"] = text
    helper.set_model_props(model, props)
    return model


def _save(model: onnx.ModelProto, path: Path) -> Path:
    path.write_bytes(model.SerializeToString())
    return path


def _code(c_text: str) -> str:
    """The C without comments and without the SHA-256 macro: what the compiler makes code from."""
    no_comments = re.sub(r"/\*.*?\*/", "", c_text, flags=re.S)
    return re.sub(r'#define NETWORK_SHA256 "[0-9a-f]{64}"', "", no_comments)


def assert_no_raw_payload(c_text: str, payload: str) -> None:
    """No fragment of ``payload`` that could change the meaning of C is in ``c_text``."""
    assert c_text.isascii() and "\x00" not in c_text
    assert "??" not in c_text, "trigraph"
    assert "\\\n" not in c_text, "line continuation"
    for bad in ("<", "]]>", '"/', "\"'"):  # in comments, too: no tag, CDATA end, quote or path syntax
        assert c_text.count(bad) == CLEAN_C.count(bad), bad
    code = re.sub(r"/\*.*?\*/", "", c_text, flags=re.S)  # an injected */ would end a comment here
    for bad in ("constructor", "optislip_pwn", "fopen", "passwd", "#define x"):
        assert bad not in code, bad
    assert [ln for ln in code.splitlines() if ln.lstrip().startswith("#include")] == ["#include <math.h>"]
    # every comment opened is closed exactly where we close it: no comment text ends a comment early
    assert c_text.count("/*") == c_text.count("*/")
    for comment in re.findall(r"/\*(.*?)\*/", c_text, flags=re.S):
        assert "/*" not in comment
    if len(payload) > 1000:
        assert max(len(ln) for ln in c_text.splitlines()) < 2000, "an untrusted name was not capped"


CLEAN_C = codegen.generate_c(estimator_model())


@pytest.mark.parametrize("payload", list(PAYLOADS), ids=list(PAYLOADS))
@pytest.mark.parametrize("field", FIELDS)
def test_every_string_field_reaches_c_only_whitelisted(field, payload):
    text = PAYLOADS[payload].format(marker="/tmp/optislip-never") if payload == "constructor" else PAYLOADS[payload]
    c_text = codegen.generate_c(estimator_model(text, [field]))
    assert_no_raw_payload(c_text, text)
    assert _code(c_text) == _code(CLEAN_C)  # the code (not the comments) is the clean model's


class _Tags(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: set[str] = set()

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)


DOC_TAGS = {"html", "head", "meta", "title", "style", "body", "h1", "h2", "p", "ul", "ol", "li", "code", "sub",
            "sup", "table", "tr", "th", "td"}


def _run(fmu: Path) -> np.ndarray:
    """Plain fmpy: load the FMU (its constructors run now), simulate 0.1 s with constant inputs."""
    from fmpy import simulate_fmu

    res = simulate_fmu(str(fmu), stop_time=0.1, output_interval=1e-3, start_values=dict(START),
                       output=["slip_opt_hat", "valid", "window_fill"])
    return np.array([tuple(r) for r in res])


@pytest.fixture(scope="module")
def clean_fmu(tmp_path_factory) -> tuple[Path, np.ndarray]:
    d = tmp_path_factory.mktemp("clean")
    fmu = export.export_estimator_fmu(_save(estimator_model(), d / "clean.onnx"), d / "clean.fmu", 2, log=None)
    out = _run(fmu)
    assert out[-1][2] == P and out[-1][1], "the clean estimator never gave a valid estimate: a weak reference"
    return fmu, out


@pytest.mark.parametrize("payload", list(PAYLOADS), ids=list(PAYLOADS))
def test_hostile_text_in_every_field_exports_a_clean_fmu(payload, tmp_path, clean_fmu, monkeypatch):
    marker = tmp_path / "PWNED"
    text = PAYLOADS[payload].format(marker=marker) if payload == "constructor" else PAYLOADS[payload]
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    onnx_path = _save(estimator_model(text, FIELDS), tmp_path / "evil.onnx")
    before = set(tmp_path.rglob("*"))
    fmu = export.export_estimator_fmu(onnx_path, tmp_path / "out" / "evil.fmu", 2, log=None)
    assert set(tmp_path.rglob("*")) - before == {fmu, fmu.parent}  # nothing written beside it
    with zipfile.ZipFile(fmu) as z:
        c_sources = {n: z.read(n).decode() for n in z.namelist() if n.startswith("sources/")}
        md = z.read("modelDescription.xml")
        doc = z.read("documentation/index.html").decode()
        manifest = json.loads(z.read(f"resources/{export.MANIFEST_NAME}"))
        assert z.read("resources/model.onnx") == onnx_path.read_bytes()
    assert_no_raw_payload(c_sources["sources/network.h"], text)
    for name, src in c_sources.items():
        for bad in ("optislip_pwn", "fopen(\"" + str(marker)):
            assert bad not in src, (name, bad)
    root = ET.fromstring(md)  # (c) the XML parses ...
    assert "ONNX model evil.onnx, SHA-256" in root.get("description")
    assert "<script" not in md.decode().lower()
    parser = _Tags()
    parser.feed(doc)
    assert parser.tags <= DOC_TAGS, parser.tags - DOC_TAGS  # ... and the HTML holds only our own tags
    assert "<script" not in doc.lower() and "\x00" not in doc
    assert all(len(s) < 200 for s in manifest["network"]["steps"]) and len(manifest["network"]["producer"]) <= 80
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu)) == []
    out = _run(fmu)  # (b) loading with plain fmpy runs no injected code ...
    assert not marker.exists()
    np.testing.assert_array_equal(out, clean_fmu[1])  # ... and the network computes what the clean one does
    assert list(work.iterdir()) == []


def test_the_constructor_payload_is_live_code_when_compiled_raw(tmp_path):
    """Control: the payload of the tests above runs on load when it reaches C unescaped (the tests can fail)."""
    marker = tmp_path / "PWNED"
    src = tmp_path / "raw.c"
    src.write_text("/* node " + CONSTRUCTOR.format(marker=marker) + " */\nint unused_symbol;\n")
    so = tmp_path / "raw.so"
    subprocess.run(["cc", "-shared", "-fPIC", str(src), "-o", str(so)], check=True, capture_output=True)
    assert not marker.exists()
    ctypes.CDLL(str(so))
    assert marker.exists()


@pytest.mark.parametrize("payload", ["constructor", "long", "nul"])
@pytest.mark.parametrize("what, match", [
    ("node_domain", "domain"), ("window", "window = "), ("layout", "layout"), ("start_name", "fmu_start."),
    ("start_value", "expected a number"), ("min_pairs", "min_window_pairs")])
def test_hostile_text_where_a_value_is_checked_is_refused_by_name(what, match, payload, tmp_path, monkeypatch):
    text = PAYLOADS[payload].format(marker=tmp_path / "PWNED") if payload == "constructor" else PAYLOADS[payload]
    m = estimator_model()
    if what == "node_domain":
        m.graph.node[1].domain = text
    else:
        key = {"window": "window", "layout": "layout", "start_name": "fmu_start." + text,
               "start_value": "fmu_start.min_speed", "min_pairs": "min_window_pairs"}[what]
        helper.set_model_props(m, {"window": str(P), key: text})
    monkeypatch.setattr(build, "compile_binary", _must_not_compile)
    out = tmp_path / "x.fmu"
    with pytest.raises(ValueError, match=re.escape(match)) as info:
        export.export_estimator_fmu(_save(m, tmp_path / "m.onnx"), out, 2, log=None)
    assert len(str(info.value)) < 1000 and "\x00" not in str(info.value)
    assert not out.exists()


# ------------------------------------------------------------------------------------------------ limits


def _must_not_compile(*args, **kwargs):
    raise AssertionError("the C compiler was started for a model that must be refused before")


def _dense_model(widths: list[int], *, dtype=TensorProto.FLOAT, branches: int = 1) -> onnx.ModelProto:
    """input [N, widths[0]] -> dense layers (zero weights as raw bytes: cheap) -> [N, 1]; ``branches``
    parallel first layers summed (their results are alive together)."""
    np_dt = np.float32 if dtype == TensorProto.FLOAT else np.float64
    inits, nodes = [], []
    cur = "x"

    def weight(name: str, n_in: int, n_out: int) -> str:
        t = TensorProto()
        t.name, t.data_type = name, dtype
        t.dims.extend([n_in, n_out])
        t.raw_data = np.zeros(n_in * n_out, np_dt).tobytes()
        inits.append(t)
        return name

    outs = []
    for b in range(branches):
        outs.append(f"wide{b}")
        nodes.append(helper.make_node("MatMul", [cur, weight(f"W0_{b}", widths[0], widths[1])], [outs[-1]],
                                      name=f"wide_layer{b}"))
    cur = outs[0]
    for b in range(1, branches):
        nodes.append(helper.make_node("Add", [cur, outs[b]], [f"sum{b}"], name=f"sum{b}"))
        cur = f"sum{b}"
    for i, (a, c) in enumerate(zip(widths[1:], widths[2:] + [1])):
        nodes.append(helper.make_node("Relu", [cur], [f"r{i}"], name=f"relu{i}"))
        nodes.append(helper.make_node("MatMul", [f"r{i}", weight(f"W{i + 1}", a, c)], [f"h{i}" if c != 1 else "y"],
                                      name=f"layer{i + 1}"))
        cur = f"h{i}"
    graph = helper.make_graph(nodes, "wide", [helper.make_tensor_value_info("x", dtype, ["N", widths[0]])],
                              [helper.make_tensor_value_info("y", dtype, ["N", 1])], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_the_2_6m_wide_hidden_layer_is_refused_before_any_c(tmp_path, monkeypatch):
    """The model that crashed ``optislip simulate --estimator`` (SIGSEGV: a 10 MB stack array)."""
    path = _save(_dense_model([2, 2_600_000]), tmp_path / "wide.onnx")  # ~2 x 2.6 M weights, 21 MB
    emitted = []
    monkeypatch.setattr(codegen, "_emit", lambda *a, **k: emitted.append(1))
    monkeypatch.setattr(build, "compile_binary", _must_not_compile)
    t0 = time.perf_counter()
    with pytest.raises(codegen.UnsupportedModelError) as info:
        export.export_estimator_fmu(path, tmp_path / "wide.fmu", 2, log=None)
    msg = str(info.value)
    assert "'W0_0'" in msg and "wide_layer0" in msg and "5200000 numbers" in msg
    assert f"limit of {codegen.MAX_PARAMETERS}" in msg and "MAX_PARAMETERS" in msg
    assert time.perf_counter() - t0 < 20 and emitted == [] and not (tmp_path / "wide.fmu").exists()


def test_a_layer_wider_than_the_limit_is_refused_naming_it(tmp_path, monkeypatch):
    monkeypatch.setattr(build, "compile_binary", _must_not_compile)
    path = _save(_dense_model([2 * P, codegen.MAX_TENSOR_WIDTH + 1]), tmp_path / "w.onnx")
    with pytest.raises(codegen.UnsupportedModelError) as info:
        export.export_estimator_fmu(path, tmp_path / "w.fmu", 2, log=None)
    msg = str(info.value)
    assert "wide_layer0" in msg and f"{codegen.MAX_TENSOR_WIDTH + 1} elements" in msg and "MAX_TENSOR_WIDTH" in msg


def test_activations_alive_together_are_limited_by_stack_bytes(tmp_path, monkeypatch):
    """Few weights (3 x 2 x 16384 + 16384) but three double 16384-wide tensors alive at once: 384 KiB."""
    monkeypatch.setattr(build, "compile_binary", _must_not_compile)
    path = _save(_dense_model([2 * P, codegen.MAX_TENSOR_WIDTH], dtype=TensorProto.DOUBLE, branches=3),
                 tmp_path / "s.onnx")
    with pytest.raises(codegen.UnsupportedModelError) as info:
        export.export_estimator_fmu(path, tmp_path / "s.fmu", 2, log=None)
    msg = str(info.value)
    assert "bytes of stack" in msg and f"limit of {codegen.MAX_STACK_BYTES} bytes" in msg and "MAX_STACK_BYTES" in msg


def test_a_model_at_the_width_limit_runs_on_a_small_thread_stack(tmp_path):
    """At MAX_TENSOR_WIDTH the FMU's stack use stays bounded: it runs on a 1 MiB thread stack."""
    import threading

    fmu = export.export_estimator_fmu(_save(_dense_model([2 * P, codegen.MAX_TENSOR_WIDTH]), tmp_path / "m.onnx"),
                                      tmp_path / "m.fmu", 2, log=None)
    result: list = []
    old = threading.stack_size(1 << 20)
    try:
        th = threading.Thread(target=lambda: result.append(_run(fmu)))
        th.start()
        th.join(120)
    finally:
        threading.stack_size(old)
    assert result and result[0][-1][2] == P  # the window filled and the network ran


def _chain(n_nodes: int) -> onnx.ModelProto:
    """MatMul 4 -> 8, (n_nodes - 2) alternating Tanh / Relu, MatMul 8 -> 1."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.normal(0, .5, (2 * P, 8)).astype(np.float32), "w0"),
             numpy_helper.from_array(rng.normal(0, .5, (8, 1)).astype(np.float32), "w1")]
    nodes = [helper.make_node("MatMul", ["x", "w0"], ["h0"], name="in")]
    for i in range(n_nodes - 2):
        nodes.append(helper.make_node("Relu" if i % 2 else "Tanh", [f"h{i}"], [f"h{i + 1}"], name=f"n{i}"))
    nodes.append(helper.make_node("MatMul", [f"h{n_nodes - 2}", "w1"], ["y"], name="out"))
    g = helper.make_graph(nodes, "chain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 2 * P])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1])], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_node_cap_chain_exports_and_10000_nodes_are_refused_fast(tmp_path, monkeypatch):
    at_cap = _save(_chain(codegen.MAX_NODES), tmp_path / "cap.onnx")
    t0 = time.perf_counter()
    fmu = export.export_estimator_fmu(at_cap, tmp_path / "cap.fmu", 2, log=None)
    t_cap = time.perf_counter() - t0
    assert fmu.is_file() and t_cap < 180, t_cap
    monkeypatch.setattr(build, "compile_binary", _must_not_compile)
    big = _save(_chain(10_000), tmp_path / "big.onnx")
    t0 = time.perf_counter()
    with pytest.raises(codegen.UnsupportedModelError, match=r"10000 nodes, more than the limit of 1000 "
                                                            r"\(estimator.codegen.MAX_NODES\)"):
        export.export_estimator_fmu(big, tmp_path / "big.fmu", 2, log=None)
    assert time.perf_counter() - t0 < 5
    print(f"\nexport at the node cap ({codegen.MAX_NODES}): {t_cap:.2f} s; 10000 nodes refused in "
          f"{time.perf_counter() - t0:.3f} s")


def _g(nodes, inits=(), *, inputs=None, outputs=None, model_kw=None) -> onnx.ModelProto:
    inputs = inputs if inputs is not None else [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4])]
    outputs = outputs if outputs is not None else [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1])]
    graph = helper.make_graph(nodes, "g", inputs, outputs, list(inits))
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], **(model_kw or {}))


def _w(name: str, shape, dtype=np.float32) -> TensorProto:
    return numpy_helper.from_array(np.full(shape, 0.1, dtype), name)


def _vi(name, shape, elem=TensorProto.FLOAT):
    return helper.make_tensor_value_info(name, elem, shape)


MM = helper.make_node
MALFORMED = {
    "zero_width_input": (_g([MM("MatMul", ["x", "w"], ["y"], name="fc")], [_w("w", (0, 1))],
                            inputs=[_vi("x", ["N", 0])]), "dimension 0 is not positive"),
    "zero_width_layer": (_g([MM("MatMul", ["x", "w"], ["h"], name="empty_layer"), MM("MatMul", ["h", "v"], ["y"])],
                            [_w("w", (4, 0)), _w("v", (0, 1))]), "'empty_layer'"),
    "negative_dim": (_g([MM("MatMul", ["x", "w"], ["y"], name="fc")], [_w("w", (4, 1))],
                        inputs=[_vi("x", ["N", -4])]), "dimension -4 is not positive"),
    "huge_declared_dim": (_g([MM("MatMul", ["x", "w"], ["y"], name="fc")], [_w("w", (4, 1))],
                             inputs=[_vi("x", ["N", 2 ** 40])]), "more than the limit of 16384"),
    "self_loop": (_g([MM("Relu", ["x"], ["a"]), MM("Add", ["a", "h"], ["h"], name="loop"),
                      MM("MatMul", ["h", "w"], ["y"])], [_w("w", (4, 1))]), "reads its own output 'h' (a self-loop)"),
    "cycle": (_g([MM("Add", ["x", "b"], ["a"], name="first"), MM("Relu", ["a"], ["b"], name="second"),
                  MM("MatMul", ["b", "w"], ["y"])], [_w("w", (4, 1))]), "a cycle, or nodes not in topological order"),
    "dangling_input": (_g([MM("Add", ["x", "ghost"], ["a"], name="needs_ghost"), MM("MatMul", ["a", "w"], ["y"])],
                          [_w("w", (4, 1))]), "dangling input 'ghost'"),
    "duplicate_graph_outputs": (_g([MM("MatMul", ["x", "w"], ["y"])], [_w("w", (4, 1))],
                                   outputs=[_vi("y", ["N", 1]), _vi("y", ["N", 1])]), "duplicate graph output names"),
    "tensor_written_twice": (_g([MM("Relu", ["x"], ["a"], name="one"), MM("Tanh", ["x"], ["a"], name="two"),
                                 MM("MatMul", ["a", "w"], ["y"])], [_w("w", (4, 1))]), "which node 'one'"),
    "initializer_twice": (_g([MM("MatMul", ["x", "w"], ["y"])], [_w("w", (4, 1)), _w("w", (4, 1))]),
                          "initializer 'w' is defined twice"),
    "integer_input": (_g([MM("MatMul", ["x", "w"], ["y"])], [_w("w", (4, 1))],
                         inputs=[_vi("x", ["N", 4], TensorProto.INT64)]), "element type INT64"),
    "half_input": (_g([MM("MatMul", ["x", "w"], ["y"])], [_w("w", (4, 1))],
                      inputs=[_vi("x", ["N", 4], TensorProto.FLOAT16)]), "element type FLOAT16"),
    "unknown_dtype_code": (_g([MM("MatMul", ["x", "w"], ["y"])], [_w("w", (4, 1))],
                              inputs=[_vi("x", ["N", 4], 999)]), "element type code 999"),
    "double_weight_in_float_model": (_g([MM("MatMul", ["x", "w"], ["y"], name="fc")], [_w("w", (4, 1), np.float64)]),
                                     "mixed precision"),
    "two_inputs": (_g([MM("Add", ["x", "x2"], ["a"]), MM("MatMul", ["a", "w"], ["y"])], [_w("w", (4, 1))],
                      inputs=[_vi("x", ["N", 4]), _vi("x2", ["N", 4])]), "exactly one input, it has 2"),
    "no_input": (_g([MM("MatMul", ["c", "w"], ["y"])], [_w("w", (4, 1)), _w("c", (1, 4))], inputs=[]),
                 "exactly one input, it has 0"),
    "string_attribute": (_g([MM("Gemm", ["x", "w"], ["y"], name="fc", alpha="oops")], [_w("w", (4, 1))]),
                         "node 'fc' (operator Gemm): malformed node"),
    "infinite_alpha": (_g([MM("LeakyRelu", ["x"], ["a"], name="leaky", alpha=float("inf")),
                           MM("MatMul", ["a", "w"], ["y"])], [_w("w", (4, 1))]), "alpha inf is not finite"),
    "huge_folded_constant": (_g([MM("Mul", ["c1", "c2"], ["c3"], name="fold"), MM("Add", ["x", "c3"], ["a"]),
                                 MM("MatMul", ["a", "w"], ["y"])],
                                [_w("w", (4, 1)), _w("c1", (2048, 1, 1)), _w("c2", (1, 2048, 4))]),
                               "gives 16777216 numbers"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_graphs_are_refused_before_compiling(case, tmp_path, monkeypatch):
    model, match = MALFORMED[case]
    monkeypatch.setattr(build, "compile_binary", _must_not_compile)
    path = _save(model, tmp_path / f"{case}.onnx")
    with pytest.raises(ValueError) as info:
        export.export_estimator_fmu(path, tmp_path / "m.fmu", 2, log=None)
    assert match in str(info.value), str(info.value)
    assert isinstance(info.value, codegen.UnsupportedModelError)
    assert not (tmp_path / "m.fmu").exists()


WRONG_SHAPES = {
    "odd_width": (_g([MM("MatMul", ["x", "w"], ["y"], name="fc")], [_w("w", (5, 1))], inputs=[_vi("x", ["N", 5])]),
                  r"takes 5 inputs \(input shape \['N', 5\]\).*expected shape \[N, 2P\]"),
    "rank_3": (_g([MM("Flatten", ["x"], ["f"]), MM("MatMul", ["f", "w"], ["y"], name="fc")], [_w("w", (4, 1))],
                  inputs=[_vi("x", ["N", 2, 2])]), r"input shape \['N', 2, 2\]; expected \[N, 4\]"),
    "two_outputs": (_g([MM("MatMul", ["x", "w"], ["y"], name="fc")], [_w("w", (4, 2))], outputs=[_vi("y", ["N", 2])]),
                    r"gives 2 outputs \(output shape \['N', 2\]\).*expected shape \[N, 1\]"),
}


@pytest.mark.parametrize("case", list(WRONG_SHAPES))
def test_wrong_shapes_are_refused_naming_found_and_expected(case, tmp_path, monkeypatch):
    model, match = WRONG_SHAPES[case]
    monkeypatch.setattr(build, "compile_binary", _must_not_compile)
    with pytest.raises(ValueError, match=match):
        export.export_estimator_fmu(_save(model, tmp_path / "m.onnx"), tmp_path / "m.fmu", 2, log=None)
    assert not (tmp_path / "m.fmu").exists()


def test_declared_window_that_contradicts_the_width_names_both(tmp_path, monkeypatch):
    monkeypatch.setattr(build, "compile_binary", _must_not_compile)
    m = estimator_model()
    helper.set_model_props(m, {"window": "3"})
    with pytest.raises(ValueError, match=r"window = '3'.*takes 4 inputs \(input shape \['N', 4\], P = 2\)"):
        export.export_estimator_fmu(_save(m, tmp_path / "m.onnx"), tmp_path / "m.fmu", 2, log=None)


# ------------------------------------------------------------------------------------------------ files


def test_paths_that_are_not_onnx_files_give_one_clear_error(tmp_path):
    (tmp_path / "dir.onnx").mkdir()
    (tmp_path / "text.onnx").write_text("this is an ONNX model, honestly\n")
    (tmp_path / "empty.onnx").write_bytes(b"")
    (tmp_path / "junk.onnx").write_bytes(bytes(range(256)) * 4)
    os.mkfifo(tmp_path / "fifo.onnx")
    with open(tmp_path / "huge.onnx", "wb") as fh:  # sparse: no disk used, stat says > 64 MiB
        fh.truncate(DEFAULT_MAX_BYTES + 1)
    cases = {"dir.onnx": "a directory", "text.onnx": "not a readable ONNX model", "empty.onnx": "empty file",
             "junk.onnx": "not a readable ONNX model", "fifo.onnx": "not a regular file",
             "huge.onnx": f"more than the limit of {DEFAULT_MAX_BYTES} bytes", "missing.onnx": "does not exist"}
    for name, match in cases.items():
        for call in (lambda p: export.export_estimator_fmu(p, tmp_path / "x.fmu", 2, log=None), codegen.lower_model):
            with pytest.raises(OnnxFileError) as info:
                call(tmp_path / name)
            assert isinstance(info.value, ValueError) and match in str(info.value), (name, str(info.value))
            assert name in str(info.value) and "Traceback" not in str(info.value)
    assert isinstance(OnnxFileNotFoundError("x"), FileNotFoundError)
    assert not (tmp_path / "x.fmu").exists()


def test_external_data_is_refused_without_opening_it(tmp_path):
    m = estimator_model()
    t = m.graph.initializer[0]
    t.ClearField("raw_data")
    t.ClearField("float_data")
    t.data_location = TensorProto.EXTERNAL
    for k, v in (("location", "/etc/passwd"), ("offset", "0"), ("length", "128")):
        e = t.external_data.add()
        e.key, e.value = k, v
    with pytest.raises(OnnxFileError, match="external data"):
        export.export_estimator_fmu(_save(m, tmp_path / "m.onnx"), tmp_path / "m.fmu", 2, log=None)


# ------------------------------------------------------------------------------------------------ issues 13, 14


def test_export_reads_the_onnx_file_once_and_lowers_once(tmp_path, monkeypatch):
    path = _save(estimator_model(), tmp_path / "once.onnx")
    opened: list[str] = []
    active = [True]

    def hook(event, args):
        if active[0] and event == "open" and args and str(args[0]) == str(path):
            opened.append(event)

    sys.addaudithook(hook)  # (audit hooks cannot be removed: ``active`` switches it off)
    lowered = []
    real = codegen._lower
    monkeypatch.setattr(codegen, "_lower", lambda m: lowered.append(1) or real(m))
    try:
        fmu = export.export_estimator_fmu(path, tmp_path / "once.fmu", 2, log=None)
        assert len(opened) == 1, opened
        assert lowered == [1]
        opened.clear()
        cached = export.ensure_estimator_fmu(path, 2, cache_dir=tmp_path / "cache")  # cache key + export
        assert len(opened) == 1, opened
        assert lowered == [1, 1]
    finally:
        active[0] = False
    assert fmu.is_file() and cached.is_file()
    with zipfile.ZipFile(fmu) as z:
        assert z.read("resources/model.onnx") == path.read_bytes()


def _token(fmu: Path) -> str:
    with zipfile.ZipFile(fmu) as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
        return root.get("guid") or root.get("instantiationToken")


def test_instantiation_token_is_per_network_and_interface_and_reproducible(tmp_path):
    a = _save(estimator_model(), tmp_path / "a.onnx")
    m = estimator_model()
    m.graph.initializer[1].raw_data = np.full(HIDDEN, 0.3, np.float32).tobytes()
    b = _save(m, tmp_path / "b.onnx")
    ta1 = _token(export.export_estimator_fmu(a, tmp_path / "a1.fmu", 2, log=None))
    ta2 = _token(export.export_estimator_fmu(a, tmp_path / "a2.fmu", 2, log=None))
    tb = _token(export.export_estimator_fmu(b, tmp_path / "b.fmu", 2, log=None))
    tc = _token(export.export_estimator_fmu(a, tmp_path / "c.fmu", 2, "other_estimator", log=None))
    t3 = _token(export.export_estimator_fmu(a, tmp_path / "a3.fmu", 3, log=None))
    shipped = build.load_model(Path(export.__file__).resolve().parent.parent / "fmu_sources" / "slip_estimator").token
    assert ta1 == ta2
    assert len({ta1, tb, tc, t3, shipped}) == 5
    assert re.fullmatch(r"\{[0-9a-f]{8}(-[0-9a-f]{4}){3}-[0-9a-f]{12}\}", ta1)
    with zipfile.ZipFile(tmp_path / "b.fmu") as z:
        assert tb in z.read("sources/variables.h").decode()  # the binary checks the same token


# ------------------------------------------------------------------------------------------------ escapers


@pytest.mark.parametrize("payload", list(PAYLOADS), ids=list(PAYLOADS))
def test_escapers_never_pass_raw_syntax(payload):
    text = PAYLOADS[payload]
    label = escape.c_comment_text(text)
    assert re.fullmatch(r"[A-Za-z0-9_ .\-]{1,80}", label)
    lit = escape.c_string_literal(text)
    assert lit.startswith('"') and lit.endswith('"') and re.fullmatch(r'"([A-Za-z0-9_ .\-]|\\[0-7]{3})*"', lit)
    assert ET.fromstring(f"<a b={escape.xml_attribute(text)}>{escape.xml_text(text)}</a>").tag == "a"
    attr_back = ET.fromstring(f"<a b={escape.xml_attribute('x' + text[:50])}/>").get("b")
    assert attr_back == "x" + text[:50].replace("\x00", "\ufffd")
    h = escape.html_text(text)
    assert "<" not in h and ">" not in h and '"' not in h and "\x00" not in h
    name = escape.file_name_component(text)
    assert re.fullmatch(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,63}", name) and name not in (".", "..")
    with pytest.raises(ValueError, match="not a C identifier"):
        escape.c_identifier(text)
