"""ONNX graph → self-contained C inference code for MLP-shaped networks (and small DAGs feeding them).

The estimator FMU runs the network as generated C (no ONNX Runtime, no heap, no I/O): this module reads
an ONNX file with the ``onnx`` package, lowers its graph (a DAG: a tensor may feed several nodes) to a
short list of dense / element-wise steps and prints them as one header, ``network.h``, holding the
weights as ``static const`` arrays in the model's precision and the function ``network_forward(in, out)``.

Supported operators (what an MLP export, a small feature front-end or a window estimator produces):
Gemm (transA, transB, alpha, beta), MatMul, Add, Sub, Mul, Div (with a constant operand: input
normalisation, biases; or with two run-time operands of the same shape, or one of them a single element per
batch row), Relu, LeakyRelu, Tanh, Sigmoid, Identity, Flatten and Reshape (only when they keep the batch axis
apart); and (issue 16) MatMul of a [N, L, C] sequence by a [C, O] weight (a Linear at every step), 1-D
Conv over the window ([N, C, L]; kernel_shape, strides, pads, dilations, auto_pad, group=1; lowered to one
dense step with the convolution's matrix), BatchNormalization (inference; a per-channel scale and shift),
LayerNormalization (axis, epsilon, optional bias), Softplus, Elu, Gelu (approximate none /
tanh), Erf (so PyTorch's Div-Erf-Add-Mul GELU lowers too; SiLU is Sigmoid times x), Clip (attributes or
constant min / max inputs: HardTanh, ReLU6), Concat of run-time tensors along a feature axis, Slice,
Transpose (gather steps with a constant index table) and Squeeze / Unsqueeze (views); the batch axis is never
sliced, concatenated, normalised over or squeezed. A graph with several outputs computes the first (the
estimate); what only the others need is dropped. Anything else, a weight that is not an initializer /
Constant, more than one graph input, or a non-float type is refused with an error naming the node and its
operator (and the attribute value it cannot handle). Nodes the graph output does not depend on are dropped.
``validate_model`` returns the same findings as a list of readable problems instead of raising.

The ONNX file is untrusted input (``optislip export`` builds FMUs other people load). Before anything is
lowered the graph's structure is checked in one linear pass (at most :data:`MAX_NODES` nodes; every tensor
name written once; every node input defined by an earlier node, an initializer or the graph input: no
self-loops, cycles or dangling inputs; positive, bounded input dims), stored weights are counted from their
declared dims before any array is built (:data:`MAX_PARAMETERS`), every activation is at most
:data:`MAX_TENSOR_WIDTH` wide and the forward function's stack buffers together at most
:data:`MAX_STACK_BYTES`. Every refusal names the node or tensor and the limit. No string from the model
reaches the C code except through ``optislip.common.escape`` (comments hold only whitelisted labels; every C
identifier is ours).

The export path loads and checks a file once (``onnx_guard``), lowers it once (:func:`lower_model`) and
prints C from the lowered program (:func:`emit_c`); :func:`generate_c` does both for other callers.

Only ``onnx`` and ``numpy`` are imported (the estimator package never depends on the co-simulation side).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Union

import numpy as np
import onnx
from onnx import numpy_helper

from optislip.common import escape

__all__ = [
    "SUPPORTED_OPS",
    "UnsupportedModelError",
    "Step",
    "NetworkProgram",
    "lower_model",
    "validate_model",
    "generate_c",
    "emit_c",
    "run_program",
    "MAX_NODES",
    "MAX_TENSOR_WIDTH",
    "MAX_PARAMETERS",
    "MAX_STACK_BYTES",
]

_MAX_LISTED = 20  # structural problems listed in one message

#: Most nodes a graph may have (lowering and the generated C grow with it; a feature front-end plus an MLP
#: needs a few dozen; the shipped model has 30).
MAX_NODES = 1000
#: Widest activation vector (elements at batch 1) any tensor may have; the shipped model's widest is 256.
MAX_TENSOR_WIDTH = 16384
#: Most stored numbers (initializers and Constant values, counted from their declared dims before any
#: array is built; also the lowered program's weights + biases + constants). The shipped model has 148 315.
MAX_PARAMETERS = 1 << 20
#: Most bytes of stack the activation buffers of the forward function may take together (the FMU runs on
#: the importer's thread, whose stack may be as small as 512 KiB-1 MiB; the shipped model needs ~3 KiB).
MAX_STACK_BYTES = 256 * 1024

#: Operators the code generator understands.
SUPPORTED_OPS: tuple[str, ...] = (
    "Gemm", "MatMul", "Add", "Sub", "Mul", "Div", "Relu", "LeakyRelu", "Tanh", "Sigmoid",
    "Identity", "Flatten", "Reshape", "Constant",
    "Conv", "BatchNormalization", "LayerNormalization", "Softplus", "Elu", "Gelu", "Erf", "Clip",
    "Concat", "Slice", "Transpose", "Squeeze", "Unsqueeze",
)

_ELEMENTWISE_BINARY = ("Add", "Sub", "Mul", "Div")
_UNARY = ("Relu", "LeakyRelu", "Tanh", "Sigmoid", "Softplus", "Elu", "Gelu", "Erf", "Clip")
#: Operators that only move elements (no arithmetic): a view of their input or a gather step.
_LAYOUT = ("Flatten", "Reshape", "Transpose", "Slice", "Squeeze", "Unsqueeze")
#: Step kinds that read element i before writing element i, so they may overwrite their operand.
_IN_PLACE_KINDS = ("binary", "binary2", "relu", "leaky_relu", "tanh", "sigmoid", "softplus", "elu", "gelu",
                   "erf", "clip", "layernorm")
_FLOAT_TYPES = {onnx.TensorProto.FLOAT: np.float32, onnx.TensorProto.DOUBLE: np.float64}

#: Batch sizes used to tell the batch axis from feature axes: a dim that is 1 at batch 1 and 7 at
#: batch 7 is the batch axis, a dim that is the same at both is a feature axis, anything else mixes them.
_B1, _B7 = 1, 7

ModelLike = Union[str, Path, bytes, onnx.ModelProto]


class UnsupportedModelError(ValueError):
    """The ONNX graph cannot be turned into C code; the message lists every problem found."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        shown = self.problems[:_MAX_LISTED] + (
            [f"... and {len(self.problems) - _MAX_LISTED} more"] if len(self.problems) > _MAX_LISTED else [])
        super().__init__("unsupported ONNX model:\n  - " + "\n  - ".join(shown))


class _NodeError(Exception):
    """Internal: one problem found while lowering a node."""


@dataclass(frozen=True)
class Step:
    """One step of the lowered program, acting on flat batch-1 activation vectors ("tensors").

    Tensors are numbered: 0 is the graph input, every step writes a new tensor ``dst`` (each tensor is
    written once) from tensor ``src`` (and ``src2``). Steps are in an order that computes every operand
    before its use.

    kind: "dense" (y = x @ weight + bias, weight shaped (n_in, n_out)), "binary" (element-wise with a
    constant vector ``const``; ``op`` in add/sub/rsub/mul/div/rdiv, where rsub = c - x and rdiv = c / x),
    "binary2" (element-wise between two tensors, y = src op src2 with ``op`` in add/sub/mul/div;
    ``bcast`` is "" when both have ``n_out`` elements, "a" / "b" when ``src`` / ``src2`` has a single
    element used for all of them), "relu", "leaky_relu" (slope ``alpha``), "tanh", "sigmoid",
    "softplus", "elu" (``alpha``), "gelu" (``op`` "none": erf form, "tanh": tanh approximation), "erf",
    "clip" (bounds ``alpha`` .. ``beta``, an infinite bound is no bound), "layernorm" (each consecutive
    group of ``group`` elements normalised with epsilon ``alpha``, then times ``weight`` plus ``bias``, both
    ``group`` long), "gather" (y[i] = x[index[i]]: Transpose, Slice), "concat" (the tensors ``srcs``, of
    ``parts`` elements each, scattered to y[index[offset of the part + i]]).
    """

    kind: str
    n_in: int
    n_out: int
    node: str
    weight: np.ndarray | None = None
    bias: np.ndarray | None = None
    op: str = ""
    const: np.ndarray | None = None
    alpha: float = 0.0
    src: int = 0
    dst: int = 0
    src2: int = -1
    bcast: str = ""
    beta: float = 0.0
    group: int = 0
    index: np.ndarray | None = None  # int positions of a gather / concat step
    srcs: tuple[int, ...] = ()  # the operands of a concat step
    parts: tuple[int, ...] = ()  # their sizes

    @property
    def inputs(self) -> tuple[int, ...]:
        """The tensors this step reads."""
        if self.kind == "concat":
            return self.srcs
        return (self.src, self.src2) if self.kind == "binary2" else (self.src,)


@dataclass
class NetworkProgram:
    """A lowered network: steps (:class:`Step`) from the graph input (tensor 0) to ``output_tensor``."""

    dtype: type  # np.float32 or np.float64
    n_inputs: int
    n_outputs: int
    input_name: str
    output_name: str
    input_shape: tuple
    output_shape: tuple
    steps: list[Step] = field(default_factory=list)
    opset: int = 0
    producer: str = ""
    tensor_sizes: list[int] = field(default_factory=list)  # elements of each tensor (batch 1), by id
    output_tensor: int = 0
    sha256: str = ""  # of the serialized model the program was lowered from
    source_name: str = ""  # the file name it was read from ("" for an in-memory model)

    @property
    def max_width(self) -> int:
        """The widest activation vector."""
        return max([self.n_inputs, self.n_outputs] + [s.n_out for s in self.steps])

    @property
    def n_parameters(self) -> int:
        """Number of stored numbers (dense weights + biases + element-wise constants + gather indices)."""
        n = 0
        for s in self.steps:
            for a in (s.weight, s.bias, s.const, s.index):
                if a is not None:
                    n += int(a.size)
        return n

    @property
    def c_type(self) -> str:
        """The C type of every weight and activation."""
        return "double" if self.dtype == np.float64 else "float"

    @property
    def is_chain(self) -> bool:
        """True when every step reads only the previous step's result (a plain MLP-like chain)."""
        prev = 0
        for s in self.steps:
            if s.inputs != (prev,):
                return False
            prev = s.dst
        return prev == self.output_tensor

    def summary(self, name=escape.safe_label) -> list[str]:
        """One human-readable line per step (a DAG's lines also name the tensors, ``t<id>``); node names
        pass through ``name`` (default: the whitelisted :func:`optislip.common.escape.safe_label`)."""
        chain = self.is_chain
        lines = []
        for s in self.steps:
            label = name(s.node)
            if s.kind == "dense":
                line = f"dense {s.n_in}->{s.n_out} ({label})"
            elif s.kind == "binary":
                line = f"{s.op} const[{s.const.size}] ({label})"
            elif s.kind == "binary2":
                shape = {"": "", "a": " (first operand broadcast)", "b": " (second operand broadcast)"}[s.bcast]
                line = f"{s.op} [{s.n_out}]{shape} ({label})"
            else:
                line = f"{s.kind} [{s.n_out}] ({label})"
            if not chain:
                line += f" {','.join(f't{v}' for v in s.inputs)}->t{s.dst}"
            lines.append(line)
        return lines


# --------------------------------------------------------------------------------------------------
# Reading


def _load(model: ModelLike, digest: bool = True) -> tuple[onnx.ModelProto, str, str]:
    """(model, SHA-256 of its serialized bytes, source file name or ""): files and bytes go through the
    untrusted-input guard (size, external data, tensor sizes, protobuf and NaN/Inf checks), read once.
    ``digest`` False: a ``ModelProto`` is not serialized again to hash it (the caller knows its hash)."""
    from optislip.estimator.onnx_guard import parse_onnx_untrusted, read_onnx_bytes

    if isinstance(model, onnx.ModelProto):
        return model, hashlib.sha256(model.SerializeToString()).hexdigest() if digest else "", ""
    if isinstance(model, (bytes, bytearray)):
        data, name = bytes(model), ""
    else:
        data, name = read_onnx_bytes(model), Path(model).name
    proto = parse_onnx_untrusted(data, name or "<in-memory model>")
    return proto, hashlib.sha256(data).hexdigest(), name


def _show(text: str, max_len: int = 80) -> str:
    """A model string in an error message: repr (control characters escaped), capped."""
    return repr(text if len(text) <= max_len else text[:max_len - 3] + "...")


def _describe(node: onnx.NodeProto, index: int) -> str:
    if node.name:
        name = _show(node.name)
    elif node.output:
        name = f"#{index} (unnamed, output {_show(node.output[0])})"
    else:
        name = f"#{index} (unnamed)"
    return f"node {name!s} (operator {_show(node.op_type, 40)[1:-1]})"


def _shape_of(value_info: onnx.ValueInfoProto) -> tuple | None:
    """The declared shape: ints for fixed dims, "N" for a symbolic/unknown dim; None if unranked."""
    t = value_info.type.tensor_type
    if not t.HasField("shape"):
        return None
    dims: list = []
    for d in t.shape.dim:
        dims.append(int(d.dim_value) if d.HasField("dim_value") else "N")
    return tuple(dims)


def _at(shape: tuple, batch: int) -> tuple:
    return tuple(batch if d == "N" else d for d in shape)


def _symbolic(shape1: tuple, shape7: tuple, what: str) -> tuple:
    """Recombine the shapes seen at batch 1 and 7 into a symbolic shape, or fail if the batch mixes."""
    if len(shape1) != len(shape7):
        raise _NodeError(f"{what} changes rank with the batch size")
    out: list = []
    for a, b in zip(shape1, shape7):
        if a == b:
            out.append(int(a))
        elif a == _B1 and b == _B7:
            out.append("N")
        else:
            raise _NodeError(f"{what} merges the batch axis with feature axes (shape {shape1} at batch 1, "
                             f"{shape7} at batch 7); only batch-preserving reshapes are supported")
    if out.count("N") > 1:
        raise _NodeError(f"{what} has more than one batch axis")
    return tuple(out)


def _size(shape: tuple) -> int:
    return int(np.prod([d for d in shape if d != "N"], dtype=np.int64))


def _constant_from_node(node: onnx.NodeProto) -> np.ndarray:
    for attr in node.attribute:
        if attr.name == "value":
            return numpy_helper.to_array(attr.t)
        if attr.name == "value_float":
            return np.array(attr.f, dtype=np.float32)
        if attr.name == "value_floats":
            return np.array(list(attr.floats), dtype=np.float32)
        if attr.name == "value_int":
            return np.array(attr.i, dtype=np.int64)
        if attr.name == "value_ints":
            return np.array(list(attr.ints), dtype=np.int64)
    raise _NodeError("Constant without a supported value attribute (value, value_float(s), value_int(s))")


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


# --------------------------------------------------------------------------------------------------
# Lowering


def lower_model(model: ModelLike, *, sha256: str | None = None, source_name: str | None = None
                ) -> NetworkProgram:
    """Lower an ONNX model (a path, the file's bytes or a ``ModelProto`` already loaded and checked) to a
    :class:`NetworkProgram`; raise :class:`UnsupportedModelError` listing every problem otherwise.

    ``sha256`` / ``source_name``: recorded in the program (default: of the bytes / file read here).
    """
    proto, digest, name = _load(model, digest=sha256 is None)
    program, problems = _lower(proto)
    if problems:
        raise UnsupportedModelError(problems)
    assert program is not None
    return replace(program, sha256=sha256 or digest, source_name=source_name if source_name is not None else name)


def validate_model(model: ModelLike) -> list[str]:
    """All problems that keep the model from being turned into C code (an empty list: it can be)."""
    try:
        proto = _load(model, digest=False)[0]
    except (OSError, ValueError) as exc:
        return [str(exc)]
    return _lower(proto)[1]


def _graph_problems(graph: onnx.GraphProto, init_names: set[str]) -> list[str]:
    """Structural problems, found in one linear pass before anything is lowered: too many nodes, a tensor
    name written twice, a node input that no earlier node, initializer or graph input defines (its own
    output: a self-loop; a later node's: a cycle or nodes out of order; nobody's: dangling)."""
    if len(graph.node) > MAX_NODES:
        return [f"the graph has {len(graph.node)} nodes, more than the limit of {MAX_NODES} "
                "(estimator.codegen.MAX_NODES)"]
    problems: list[str] = []
    outs = [o.name for o in graph.output]
    if len(set(outs)) != len(outs):
        problems.append(f"duplicate graph output names {[_show(o) for o in outs]}")
    written: dict[str, str] = {}
    for t in graph.initializer:
        if t.name in written:
            problems.append(f"initializer {_show(t.name)} is defined twice")
        written[t.name] = "an initializer"
    for vi in graph.input:
        if vi.name not in init_names:
            if vi.name in written:
                problems.append(f"graph input {_show(vi.name)} is defined twice")
            written[vi.name] = "the graph input"
    made_by: dict[str, int] = {}
    for i, node in enumerate(graph.node):
        for o in node.output:
            if not o or len(problems) > _MAX_LISTED:
                continue
            if o in written or o in made_by:
                first = written.get(o) or _describe(graph.node[made_by[o]], made_by[o])
                problems.append(f"{_describe(node, i)} writes tensor {_show(o)}, which {first} already defines "
                                "(every tensor name must be written once)")
            else:
                made_by[o] = i
    for i, node in enumerate(graph.node):
        for n in node.input:
            if not n or n in written or len(problems) > _MAX_LISTED:
                continue
            j = made_by.get(n)
            if j is None:
                problems.append(f"{_describe(node, i)}: dangling input {_show(n)} (neither the graph input, "
                                "an initializer nor the output of any node)")
            elif j == i:
                problems.append(f"{_describe(node, i)} reads its own output {_show(n)} (a self-loop)")
            elif j > i:
                problems.append(f"{_describe(node, i)} reads {_show(n)}, written by the later "
                                f"{_describe(graph.node[j], j)}: a cycle, or nodes not in topological order")
    if len(problems) > _MAX_LISTED:  # enough to act on; the message stays short for a huge hostile graph
        problems[_MAX_LISTED:] = ["(further problems not listed)"]
    return problems


def _stored_elements(graph: onnx.GraphProto) -> tuple[int, list[str]]:
    """Numbers stored in initializers and Constant values, from their declared dims (no array built)."""
    total, problems = 0, []
    users: dict[str, str] = {}  # initializer name -> the first node that reads it (the "layer")
    for i, node in enumerate(graph.node):
        for n in node.input:
            users.setdefault(n, f" (read by {_describe(node, i)})")
    tensors = [(t, f"initializer {_show(t.name)}{users.get(t.name, '')}") for t in graph.initializer]
    for i, node in enumerate(graph.node):
        if node.op_type == "Constant":
            tensors += [(a.t, _describe(node, i)) for a in node.attribute if a.HasField("t")]
            total += sum(len(a.floats) + len(a.ints) for a in node.attribute)
    for t, where in tensors:
        n = 1
        for d in t.dims:
            n *= max(int(d), 0)
        if n > MAX_PARAMETERS:
            problems.append(f"{where} holds {n} numbers (dims {list(t.dims)}), more than the limit of "
                            f"{MAX_PARAMETERS} (estimator.codegen.MAX_PARAMETERS)")
        total += n
    if total > MAX_PARAMETERS and not problems:
        problems.append(f"the model stores {total} numbers in its initializers and constants, more than the "
                        f"limit of {MAX_PARAMETERS} (estimator.codegen.MAX_PARAMETERS)")
    return total, problems


def _lower(model: onnx.ModelProto) -> tuple[NetworkProgram | None, list[str]]:
    graph = model.graph
    problems: list[str] = []
    init_names = {t.name for t in graph.initializer}
    structural = _graph_problems(graph, init_names)
    if structural:
        return None, structural
    stored_problems = _stored_elements(graph)[1]
    if stored_problems:
        return None, stored_problems
    inputs = [i for i in graph.input if i.name not in init_names]  # IR < 4 lists initializers as inputs
    if len(inputs) != 1:
        problems.append(f"the graph must have exactly one input, it has {len(inputs)}: "
                        f"{[_show(i.name) for i in inputs[:10]]}")
    if not graph.output:
        problems.append("the graph has no output; expected at least one (the first output is the estimate)")
    # multi-output graphs: the first output is the estimate; the others (and what only they need) are dropped
    for vi, role in [(v, "input") for v in inputs] + [(v, "output") for v in graph.output[:1]]:
        et = vi.type.tensor_type.elem_type
        if et not in _FLOAT_TYPES:
            tname = onnx.TensorProto.DataType.Name(et) if et in onnx.TensorProto.DataType.values() else \
                (f"code {et}" if et else "unknown")
            problems.append(f"graph {role} {_show(vi.name)} has element type {tname}; "
                            "expected FLOAT (float32) or DOUBLE (float64)")
    # only what the first output (the estimate) depends on is lowered: an auxiliary head of a multi-output
    # graph, or a dead branch, may use operators the generator does not have
    writer = {o: i for i, node in enumerate(graph.node) for o in node.output if o}
    needed = _ancestors(graph, writer, graph.output[0].name) if graph.output else set()
    for i, node in enumerate(graph.node):
        if i not in needed:
            continue
        if node.domain not in ("", "ai.onnx"):
            problems.append(f"{_describe(node, i)} is in domain {_show(node.domain)}; only the default ONNX "
                            "domain is supported")
        elif node.op_type not in SUPPORTED_OPS:
            problems.append(f"{_describe(node, i)} is not supported; supported operators: "
                            f"{', '.join(SUPPORTED_OPS)}")
    if graph.sparse_initializer:
        problems.append("sparse initializers are not supported")
    if problems:
        return None, problems

    dtype = _FLOAT_TYPES[inputs[0].type.tensor_type.elem_type]
    out_dtype = _FLOAT_TYPES[graph.output[0].type.tensor_type.elem_type]
    if out_dtype != dtype:
        return None, [f"graph input is {np.dtype(dtype).name} but output is {np.dtype(out_dtype).name}; "
                      "mixed precision is not supported"]
    in_shape = _shape_of(inputs[0])
    in_name = _show(inputs[0].name)
    if in_shape is None or len(in_shape) == 0:
        return None, [f"graph input {in_name} has no ranked shape; expected e.g. [batch, features]"]
    if len(in_shape) > 8:
        return None, [f"graph input {in_name} has rank {len(in_shape)}; expected e.g. [batch, features]"]
    if in_shape.count("N") > 1:
        return None, [f"graph input {in_name} has shape {list(in_shape)} with more than one "
                      "symbolic axis; only the batch axis may be symbolic"]
    bad_dims = [d for d in in_shape if d != "N" and d <= 0]
    if bad_dims:
        return None, [f"graph input {in_name} has shape {list(in_shape)}: dimension {bad_dims[0]} is not "
                      "positive (zero-width or negative dims are refused)"]
    if _size(in_shape) > MAX_TENSOR_WIDTH:
        return None, [f"graph input {in_name} has shape {list(in_shape)} ({_size(in_shape)} features), more "
                      f"than the limit of {MAX_TENSOR_WIDTH} (estimator.codegen.MAX_TENSOR_WIDTH)"]

    opset = max([o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] or [0])
    consts: dict[str, np.ndarray] = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    st = _Lowering(dyn={inputs[0].name: in_shape}, tid={inputs[0].name: 0}, sizes=[_size(in_shape)])
    made_by: dict[str, int] = {}  # tensor name -> index of the node that writes it
    failed: dict[int, str] = {}  # node index -> problem
    poisoned: set[str] = set()  # outputs of failed nodes and of everything computed from them

    for i, node in enumerate(graph.node):
        for o in node.output:
            if o:
                made_by[o] = i
        if i not in needed:
            continue
        if any(n in poisoned for n in node.input):
            poisoned.update(o for o in node.output if o)
            continue
        where = _describe(node, i)
        try:
            _lower_node(node, where, consts, st, dtype, opset)
            _check_width(node, st)
        except _NodeError as exc:
            # only a problem if the graph output depends on this node (checked below)
            failed[i] = f"{where}: {exc}"
            poisoned.update(o for o in node.output if o)
        except (ValueError, TypeError, IndexError, KeyError, AttributeError, ArithmeticError) as exc:
            # a malformed attribute or operand the checks above did not anticipate: a refusal, not a crash
            failed[i] = f"{where}: malformed node ({type(exc).__name__}: {str(exc)[:200]})"
            poisoned.update(o for o in node.output if o)

    out_name = graph.output[0].name
    if out_name in poisoned:
        return None, [failed[j] for j in sorted(_ancestors(graph, made_by, out_name)) if j in failed]
    if out_name in consts:
        return None, [f"graph output {out_name!r} does not depend on the input"]
    if out_name not in st.dyn:
        return None, [failed[j] for j in sorted(failed)] + [f"graph output {out_name!r} is not produced by any node"]
    steps, sizes, out_tid = _prune(st.steps, st.sizes, st.tid[out_name])
    out_shape = st.dyn[out_name]
    declared = _shape_of(graph.output[0])
    if declared is not None and len(declared) == len(out_shape):
        for d, o in zip(declared, out_shape):
            if d != "N" and o != "N" and d != o and d != 0:
                return None, [f"graph output {out_name!r} is declared {list(declared)} but computes "
                              f"{list(out_shape)}"]
    program = NetworkProgram(
        dtype=dtype, n_inputs=_size(in_shape), n_outputs=_size(out_shape), input_name=inputs[0].name,
        output_name=out_name, input_shape=in_shape, output_shape=out_shape, steps=steps, opset=opset,
        producer=f"{model.producer_name} {model.producer_version}".strip(), tensor_sizes=sizes,
        output_tensor=out_tid,
    )
    problems = []
    for s in steps:
        for arr, what in ((s.weight, "weight"), (s.bias, "bias"), (s.const, "constant")):
            if arr is not None and not np.all(np.isfinite(arr)):
                problems.append(f"node {_show(s.node)}: {what} holds NaN or Inf values")
        if s.kind in ("leaky_relu", "elu") and not np.isfinite(s.alpha):
            op_name = "LeakyRelu" if s.kind == "leaky_relu" else "Elu"
            problems.append(f"node {_show(s.node)}: {op_name} alpha {s.alpha} is not finite")
    problems += _limit_problems(program)
    return (None, problems) if problems else (program, [])


def _check_width(node: onnx.NodeProto, st: "_Lowering") -> None:
    """Every tensor a node writes is 1 .. MAX_TENSOR_WIDTH elements wide (at batch 1)."""
    for o in node.output:
        if o and o in st.dyn:
            n = _size(st.dyn[o])
            if n == 0:
                raise _NodeError(f"output {_show(o)} has shape {list(st.dyn[o])}: zero width")
            if n > MAX_TENSOR_WIDTH:
                raise _NodeError(f"output {_show(o)} has shape {list(st.dyn[o])} ({n} elements), more than "
                                 f"the limit of {MAX_TENSOR_WIDTH} (estimator.codegen.MAX_TENSOR_WIDTH)")


def _stack_bytes(p: NetworkProgram) -> int:
    """Bytes of stack one forward function takes for its buffers (+ one tile of accumulators, + the list of
    nonzero inputs of a dense step after a ReLU)."""
    is_double = p.dtype == np.float64
    item = 8 if is_double else 4
    modes = _dense_modes(p, _tile(is_double))
    index = max([p.steps[j].n_in for j, m in modes.items() if m == "zeros"], default=0) * 4  # int nz[n_in]
    return (sum(_buffers(p, _tile(is_double))[1]) + _tile(is_double)) * item + index


def _limit_problems(p: NetworkProgram) -> list[str]:
    """The lowered program's weights and stack use against MAX_PARAMETERS and MAX_STACK_BYTES."""
    problems = []
    if p.n_parameters > MAX_PARAMETERS:
        problems.append(f"the network has {p.n_parameters} parameters, more than the limit of {MAX_PARAMETERS} "
                        "(estimator.codegen.MAX_PARAMETERS)")
    stack = _stack_bytes(p)
    if stack > MAX_STACK_BYTES:
        widest = max(p.steps, key=lambda s: s.n_out) if p.steps else None
        at = f"; widest layer {_show(widest.node)} ({widest.n_out} wide)" if widest else ""
        problems.append(f"the network's activation buffers need {stack} bytes of stack{at}, more than the limit "
                        f"of {MAX_STACK_BYTES} bytes (estimator.codegen.MAX_STACK_BYTES)")
    return problems


@dataclass
class _Lowering:
    """Internal: the run-time tensors lowered so far."""

    dyn: dict  # tensor name -> symbolic shape
    tid: dict  # tensor name -> tensor id (Identity / Reshape / Flatten share their input's id)
    sizes: list  # tensor id -> elements at batch 1
    steps: list = field(default_factory=list)


def _ancestors(graph: onnx.GraphProto, made_by: dict[str, int], name: str) -> set[int]:
    """Indices of the nodes that ``name`` is computed from (itself included)."""
    seen: set[int] = set()
    todo = [name]
    while todo:
        j = made_by.get(todo.pop())
        if j is not None and j not in seen:
            seen.add(j)
            todo.extend(n for n in graph.node[j].input if n)
    return seen


def _prune(steps: list[Step], sizes: list[int], out: int) -> tuple[list[Step], list[int], int]:
    """Drop the steps the output does not depend on and renumber the tensors densely (input stays 0)."""
    live = {out}
    kept: list[Step] = []
    for s in reversed(steps):
        if s.dst in live:
            kept.append(s)
            live.update(s.inputs)
    kept.reverse()
    new_id = {0: 0}
    for s in kept:
        new_id[s.dst] = len(new_id)
    renumbered = [replace(s, src=new_id[s.src], dst=new_id[s.dst],
                          src2=new_id[s.src2] if s.kind == "binary2" else -1,
                          srcs=tuple(new_id[v] for v in s.srcs)) for s in kept]
    new_sizes = [0] * len(new_id)
    for old, new in new_id.items():
        new_sizes[new] = sizes[old]
    return renumbered, new_sizes, new_id[out]


def _symbolic_broadcast(sa: tuple, sb: tuple) -> tuple | None:
    """NumPy broadcasting of two symbolic shapes ("N" matches only "N"); None if they do not broadcast."""
    n = max(len(sa), len(sb))
    pa, pb = (1,) * (n - len(sa)) + tuple(sa), (1,) * (n - len(sb)) + tuple(sb)
    out: list = []
    for da, db in zip(pa, pb):
        if da == db or db == 1 and da != "N":
            out.append(da)
        elif da == 1 and db != "N":
            out.append(db)
        else:
            return None
    return tuple(out)


def _lower_dynamic_binary(op: str, ins: list[str], shapes: tuple[tuple, tuple], label: str) -> tuple[Step, tuple]:
    """Add / Sub / Mul / Div of two run-time tensors: same shape, or one with a single element per batch row."""
    (a, b), (sa, sb) = ins, shapes
    code = {"Add": "add", "Sub": "sub", "Mul": "mul", "Div": "div"}[op]
    out = _symbolic_broadcast(sa, sb)
    if tuple(sa) == tuple(sb):
        bcast, shape = "", tuple(sa)
    elif out == tuple(sa) and _size(sb) == 1:
        bcast, shape = "b", tuple(sa)
    elif out == tuple(sb) and _size(sa) == 1:
        bcast, shape = "a", tuple(sb)
    else:
        raise _NodeError(f"run-time operands {a!r} of shape {list(sa)} and {b!r} of shape {list(sb)} are not "
                         "supported: two computed operands must have the same shape, or one of them a single "
                         "element per batch row (e.g. [N, 1]) that broadcasts onto the other")
    n = _size(shape)
    return Step("binary2", n, n, label, op=code, bcast=bcast), shape


def _lower_node(node, where, consts, st: _Lowering, dtype, opset) -> None:
    dyn = st.dyn
    op = node.op_type
    outs = [o for o in node.output if o]
    if op == "Constant":
        consts[outs[0]] = _constant_from_node(node)
        return
    ins = list(node.input)
    dynamic = [n for n in ins if n and n in dyn]
    unknown = [n for n in ins if n and n not in dyn and n not in consts]
    if unknown:
        raise _NodeError(f"input(s) {unknown} are neither the graph input, a node output, an initializer "
                         "nor a Constant")
    attrs = _attrs(node)
    label = node.name or outs[0]

    if not dynamic:  # constant folding (e.g. a normalisation constant computed from two constants)
        consts[outs[0]] = _fold(op, node, ins, consts, attrs, where)
        return
    if len(dynamic) > 1 and op in _ELEMENTWISE_BINARY:
        if len(ins) != 2:
            raise _NodeError(f"expected 2 inputs, got {len(ins)}")
        step, new_shape = _lower_dynamic_binary(op, ins, (dyn[ins[0]], dyn[ins[1]]), label)
        if len(outs) > 1:
            raise _NodeError(f"{len(outs)} outputs; only single-output nodes are supported")
        dyn[outs[0]] = new_shape
        st.tid[outs[0]] = len(st.sizes)
        st.sizes.append(step.n_out)
        st.steps.append(replace(step, src=st.tid[ins[0]], src2=st.tid[ins[1]], dst=st.tid[outs[0]]))
        return
    if op == "Concat":
        if len(outs) > 1:
            raise _NodeError(f"{len(outs)} outputs; only single-output nodes are supported")
        _lower_concat(ins, outs[0], attrs, consts, st, label)
        return
    if op in _ONE_RUNTIME_OPERAND and ins[0] not in dyn:
        raise _NodeError(f"the first input {_show(ins[0])} must be the run-time tensor; {op} with a constant "
                         "data operand and a computed parameter is not supported")
    if len(dynamic) > 1 and op in _ONE_RUNTIME_OPERAND:
        raise _NodeError(f"dynamic parameter: inputs {dynamic[1:]} are computed at run time; {op} takes only its "
                         "first input at run time, its other inputs (weight, scale, bounds, axes) must be "
                         "initializers or Constants")
    if len(dynamic) > 1 and op not in ("Reshape",):
        if op in ("Gemm", "MatMul"):
            raise _NodeError(f"dynamic weight: inputs {dynamic} are all computed at run time; the weight "
                             "must be an initializer or a Constant")
        raise _NodeError(f"inputs {dynamic} are all computed at run time; element-wise operators "
                         "are supported only with a constant operand")
    x = dynamic[0]
    shape = dyn[x]
    steps: list[Step] = []

    def const_of(name: str, what: str) -> np.ndarray:
        if name in dyn:
            raise _NodeError(f"dynamic weight: {what} {name!r} is computed at run time; it must be an "
                             "initializer or a Constant")
        arr = consts[name]
        if arr.dtype.kind != "f":
            raise _NodeError(f"{what} {name!r} has type {arr.dtype}; expected a floating-point tensor")
        if arr.dtype != np.dtype(dtype):
            raise _NodeError(f"{what} {name!r} is {arr.dtype} in a {np.dtype(dtype).name} model; mixed "
                             "precision is not supported")
        return arr

    if op in ("Gemm", "MatMul"):
        steps, new_shape = _lower_linear(op, ins, x, shape, attrs, const_of, label)
    elif op in _ELEMENTWISE_BINARY:
        if len(ins) != 2:
            raise _NodeError(f"expected 2 inputs, got {len(ins)}")
        c_name = ins[1] if ins[0] == x else ins[0]
        c = const_of(c_name, "constant operand")
        try:
            s1 = np.broadcast_shapes(_at(shape, _B1), c.shape)
            s7 = np.broadcast_shapes(_at(shape, _B7), c.shape)
        except ValueError:
            raise _NodeError(f"constant {c_name!r} of shape {list(c.shape)} does not broadcast to the "
                             f"activation shape {list(shape)}") from None
        if s1 != _at(shape, _B1) or s7 != _at(shape, _B7):
            raise _NodeError(f"constant {c_name!r} of shape {list(c.shape)} would enlarge the activation "
                             f"of shape {list(shape)}; only broadcasting onto the activation is supported")
        vec = np.broadcast_to(c, _at(shape, _B1)).reshape(-1).astype(dtype)
        first_is_x = ins[0] == x
        code = {"Add": "add", "Mul": "mul", "Sub": "sub" if first_is_x else "rsub",
                "Div": "div" if first_is_x else "rdiv"}[op]
        n = _size(shape)
        steps = [Step("binary", n, n, label, op=code, const=np.ascontiguousarray(vec))]
        new_shape = shape
    elif op in _UNARY and op not in ("Relu", "LeakyRelu", "Tanh", "Sigmoid"):
        steps, new_shape = [_lower_activation(op, ins, attrs, consts, _size(shape), label, opset)], shape
    elif op in ("Conv", "BatchNormalization", "LayerNormalization"):
        steps, new_shape = _LAYERS[op](ins, shape, attrs, const_of, label, dtype)
    elif op in ("Transpose", "Slice", "Squeeze", "Unsqueeze"):
        steps, new_shape = _lower_layout(op, ins, shape, attrs, consts, label, opset)
    elif op in _UNARY or op == "Identity":
        n = _size(shape)
        if op == "Relu":
            steps = [Step("relu", n, n, label)]
        elif op == "LeakyRelu":
            steps = [Step("leaky_relu", n, n, label, alpha=float(attrs.get("alpha", 0.01)))]
        elif op == "Tanh":
            steps = [Step("tanh", n, n, label)]
        elif op == "Sigmoid":
            steps = [Step("sigmoid", n, n, label)]
        new_shape = shape
    elif op == "Flatten":
        axis = int(attrs.get("axis", 1))

        def flat(s: tuple) -> tuple:
            a = axis + len(s) if axis < 0 else axis
            if not 0 <= a <= len(s):
                raise _NodeError(f"axis {axis} out of range for rank {len(s)}")
            return (int(np.prod(s[:a], dtype=np.int64)), int(np.prod(s[a:], dtype=np.int64)))

        new_shape = _symbolic(flat(_at(shape, _B1)), flat(_at(shape, _B7)), "Flatten")
    elif op == "Reshape":
        if len(ins) < 2 or ins[1] in dyn or ins[1] not in consts:
            raise _NodeError("the target shape must be an initializer or a Constant")
        target = [int(v) for v in consts[ins[1]].astype(np.int64).reshape(-1)]
        allowzero = int(attrs.get("allowzero", 0))

        def reshaped(s: tuple) -> tuple:
            t = [int(v) for v in target]
            if not allowzero:
                for j, v in enumerate(t):
                    if v == 0:
                        if j >= len(s):
                            raise _NodeError(f"target shape {list(target)} copies axis {j} of a rank-{len(s)} "
                                             "tensor")
                        t[j] = s[j]
            try:
                return np.empty(s, dtype=np.uint8).reshape(t).shape
            except ValueError as exc:
                raise _NodeError(f"cannot reshape {list(s)} to {list(target)}: {exc}") from None

        new_shape = _symbolic(reshaped(_at(shape, _B1)), reshaped(_at(shape, _B7)), "Reshape")
    else:  # pragma: no cover - filtered by SUPPORTED_OPS before lowering
        raise _NodeError("operator not supported")

    for o in outs[:1]:
        dyn[o] = new_shape
        src = st.tid[x]
        for step in steps:  # a chain (BatchNormalization: scale, then shift)
            st.sizes.append(step.n_out)
            st.steps.append(replace(step, src=src, dst=len(st.sizes) - 1))
            src = len(st.sizes) - 1
        st.tid[o] = src  # no steps: a view of its input (Identity, Flatten, Reshape, Squeeze, ...)
    if len(outs) > 1:
        raise _NodeError(f"{len(outs)} outputs; only single-output nodes are supported")


def _lower_linear(op, ins, x, shape, attrs, const_of, label):
    """Gemm / MatMul with exactly one run-time operand → one dense step (weights laid out (n_in, n_out))."""
    if len(ins) < 2:
        raise _NodeError(f"expected at least 2 inputs, got {len(ins)}")
    a_name, b_name = ins[0], ins[1]
    x_first = a_name == x
    w = const_of(b_name if x_first else a_name, "weight")
    n_feat = _size(shape)
    bias = None
    if op == "Gemm":
        alpha = float(attrs.get("alpha", 1.0))
        beta = float(attrs.get("beta", 1.0))
        trans_a = int(attrs.get("transA", 0))
        trans_b = int(attrs.get("transB", 0))
        if len(shape) != 2 or w.ndim != 2:
            raise _NodeError(f"Gemm needs 2-D operands, got activation {list(shape)} and weight "
                             f"{list(w.shape)}")
        if x_first:
            # A is the activation: A' = (batch, K); B' = (K, N) is the weight.
            a1 = _at(shape, _B1)[::-1] if trans_a else _at(shape, _B1)
            sa = shape[::-1] if trans_a else shape
            if sa[0] not in ("N", 1):
                raise _NodeError(f"activation {list(shape)} (transA={trans_a}) has no batch axis in front")
            wk = w.T if trans_b else w
            if wk.shape[0] != a1[1]:
                raise _NodeError(f"inner dimensions differ: activation {list(shape)} (transA={trans_a}), "
                                 f"weight {list(w.shape)} (transB={trans_b})")
            weight = alpha * wk
            out_shape = (sa[0], wk.shape[1])
        else:
            # B is the activation: B' = (K, batch); A' = (M, K) is the weight; y = (M, batch).
            sb = shape[::-1] if trans_b else shape
            if sb[1] not in ("N", 1):
                raise _NodeError(f"activation {list(shape)} (transB={trans_b}) has no batch axis behind")
            wm = w.T if trans_a else w
            if wm.shape[1] != sb[0]:
                raise _NodeError(f"inner dimensions differ: weight {list(w.shape)} (transA={trans_a}), "
                                 f"activation {list(shape)} (transB={trans_b})")
            weight = (alpha * wm).T
            out_shape = (wm.shape[0], sb[1])
        if len(ins) > 2 and ins[2]:
            c = const_of(ins[2], "bias")
            for b in (_B1, _B7):
                o = _at(out_shape, b)
                try:
                    ok = np.broadcast_shapes(c.shape, o) == o
                except ValueError:
                    ok = False
                if not ok:
                    raise _NodeError(f"bias {ins[2]!r} of shape {list(c.shape)} does not broadcast to the "
                                     f"output shape {list(out_shape)}")
            bias = (beta * np.broadcast_to(c, _at(out_shape, _B1))).reshape(-1)
    elif (len(shape) == 3 and x_first and w.ndim == 2 and shape[0] in ("N", 1) and "N" not in shape[1:]
          and w.shape[0] == shape[2]):
        # a Linear applied at every step of a [N, L, C] sequence (e.g. after a Conv and a Transpose): one
        # block-diagonal dense step, L copies of the [C, O] weight, size checked before it is built
        steps_l, c_in, c_out = shape[1], shape[2], w.shape[1]
        if steps_l * c_in * steps_l * c_out > MAX_PARAMETERS:
            raise _NodeError(f"MatMul of {list(shape)} by {list(w.shape)} lowers to a {steps_l * c_in}x"
                             f"{steps_l * c_out} matrix, more than the limit of {MAX_PARAMETERS} "
                             "(estimator.codegen.MAX_PARAMETERS)")
        weight = np.kron(np.eye(steps_l, dtype=w.dtype), w)
        out_shape = (shape[0], steps_l, c_out)
    else:  # MatMul with rank 1 or 2 operands (numpy semantics)
        if len(shape) > 2 or w.ndim > 2 or w.ndim == 0:
            raise _NodeError(f"MatMul supported for rank-1/2 operands (or a [N, L, C] activation times a [C, O] "
                             f"weight) only, got activation {list(shape)} and weight {list(w.shape)}")
        if x_first:
            k = shape[-1]
            if w.shape[0] != k or (len(shape) == 2 and shape[0] not in ("N", 1)):
                raise _NodeError(f"cannot multiply activation {list(shape)} by weight {list(w.shape)}")
            weight = w if w.ndim == 2 else w[:, None]
            out_shape = (shape[:-1] if len(shape) == 2 else ()) + ((w.shape[1],) if w.ndim == 2 else ())
        else:
            k = shape[0]
            if w.shape[-1] != k or (len(shape) == 2 and shape[1] not in ("N", 1)):
                raise _NodeError(f"cannot multiply weight {list(w.shape)} by activation {list(shape)}")
            weight = w.T if w.ndim == 2 else w[:, None]
            out_shape = ((w.shape[0],) if w.ndim == 2 else ()) + (shape[1:] if len(shape) == 2 else ())
    if weight.shape[0] != n_feat:
        raise _NodeError(f"weight maps {weight.shape[0]} features but the activation has {n_feat}")
    weight = np.ascontiguousarray(weight, dtype=w.dtype)
    if bias is not None:
        bias = np.ascontiguousarray(bias, dtype=w.dtype)
    step = Step("dense", int(weight.shape[0]), int(weight.shape[1]), label, weight=weight, bias=bias)
    return [step], tuple(out_shape)


# --------------------------------------------------------------------------------------------------
# Lowering of the window-estimator layers (Conv, normalisations, activations, layout operators)

#: Operators whose first input is the run-time tensor and whose other inputs are parameters.
_ONE_RUNTIME_OPERAND = ("Conv", "BatchNormalization", "LayerNormalization", "Clip", "Slice", "Squeeze",
                        "Unsqueeze", "Transpose", "Softplus", "Elu", "Gelu", "Erf")
_GELU_APPROXIMATIONS = ("none", "tanh")
_MAX_RANK = 8  # as for the graph input
#: ONNX float attributes are float32: the default epsilon (1e-5) is the float32 nearest to it, as in runtimes.
_DEFAULT_EPSILON = float(np.float32(1e-5))


def _int_list(name: str, consts: dict, what: str) -> list[int]:
    """A constant integer vector given as a node input (Slice starts, Squeeze axes, ...)."""
    if name not in consts:
        raise _NodeError(f"{what} {_show(name)} must be an initializer or a Constant")
    arr = consts[name]
    if arr.dtype.kind not in "iu":
        raise _NodeError(f"{what} {_show(name)} has type {arr.dtype}; expected int64 or int32")
    if arr.size > 64:
        raise _NodeError(f"{what} {_show(name)} has {arr.size} entries; expected at most 64")
    return [int(v) for v in arr.reshape(-1)]


def _scalar_input(ins: list[str], k: int, consts: dict, default: float, what: str) -> float:
    """An optional constant scalar node input (Clip min / max)."""
    if len(ins) <= k or not ins[k]:
        return default
    if ins[k] not in consts:
        raise _NodeError(f"{what} {_show(ins[k])} must be an initializer or a Constant")
    arr = consts[ins[k]]
    if arr.size != 1 or arr.dtype.kind != "f":
        raise _NodeError(f"{what} {_show(ins[k])} has shape {list(arr.shape)} and type {arr.dtype}; expected "
                         "a single floating-point number")
    return float(arr.reshape(-1)[0])


def _axis(a: int, rank: int, what: str) -> int:
    """An ONNX axis (negative counts from the end) checked against the rank."""
    if not -rank <= a < rank:
        raise _NodeError(f"{what} {a} is out of range for a rank-{rank} tensor (expected {-rank} .. {rank - 1})")
    return a + rank if a < 0 else a


def _lower_activation(op: str, ins: list[str], attrs: dict, consts: dict, n: int, label: str, opset: int) -> Step:
    """Softplus / Elu / Gelu / Erf / Clip → one element-wise step."""
    if op == "Softplus":
        return Step("softplus", n, n, label)
    if op == "Erf":
        return Step("erf", n, n, label)
    if op == "Elu":
        return Step("elu", n, n, label, alpha=float(attrs.get("alpha", 1.0)))
    if op == "Gelu":
        approx = attrs.get("approximate", b"none")
        approx = approx.decode("utf-8", "replace") if isinstance(approx, bytes) else str(approx)
        if approx not in _GELU_APPROXIMATIONS:
            raise _NodeError(f"Gelu approximate={_show(approx)} is not supported; expected 'none' or 'tanh'")
        return Step("gelu", n, n, label, op={"none": "none", "tanh": "tanh"}[approx])  # our literal, not the model's
    # Clip: bounds as attributes before opset 11, as optional constant inputs from opset 11 on
    if opset < 11 and ("min" in attrs or "max" in attrs):
        lo, hi = float(attrs.get("min", -math.inf)), float(attrs.get("max", math.inf))
    else:
        lo = _scalar_input(ins, 1, consts, -math.inf, "Clip min")
        hi = _scalar_input(ins, 2, consts, math.inf, "Clip max")
    if math.isnan(lo) or math.isnan(hi):
        raise _NodeError(f"Clip bounds min={lo} max={hi}: NaN is not a bound")
    if lo > hi:
        raise _NodeError(f"Clip min {lo} is greater than max {hi}; expected min <= max")
    return Step("clip", n, n, label, alpha=lo, beta=hi)


def _lower_conv(ins, shape, attrs, const_of, label, dtype) -> tuple[list[Step], tuple]:
    """1-D Conv over the window ([N, C, L] → [N, O, L_out]) as one dense step with the convolution's
    (Toeplitz) matrix: the window is short, so the matrix stays small and the tiled dense code is reused."""
    if len(ins) < 2 or not ins[1]:
        raise _NodeError("Conv needs a weight input")
    w = const_of(ins[1], "weight")
    if len(shape) != 3 or w.ndim != 3:
        raise _NodeError(f"only 1-D Conv is supported (activation [N, C, L], weight [O, C, K]); got activation "
                         f"{list(shape)} and weight {list(w.shape)}")
    if shape[0] not in ("N", 1) or "N" in shape[1:]:
        raise _NodeError(f"Conv activation {list(shape)} must have the batch axis first")
    group = int(attrs.get("group", 1))
    if group != 1:
        raise _NodeError(f"Conv group={group} is not supported; only group=1")
    _, c_in, length = shape
    o_ch, c_w, k = w.shape
    if c_w != c_in:
        raise _NodeError(f"Conv weight {list(w.shape)} expects {c_w} input channels, the activation has {c_in}")
    if "kernel_shape" in attrs and list(attrs["kernel_shape"]) != [k]:
        raise _NodeError(f"Conv kernel_shape {list(attrs['kernel_shape'])} does not match the weight {list(w.shape)}")
    strides = list(attrs.get("strides", [1]))
    dilations = list(attrs.get("dilations", [1]))
    if len(strides) != 1 or len(dilations) != 1 or strides[0] < 1 or dilations[0] < 1:
        raise _NodeError(f"Conv strides {strides} / dilations {dilations}: expected one positive value each")
    stride, dil = int(strides[0]), int(dilations[0])
    span = (k - 1) * dil + 1
    auto_pad = attrs.get("auto_pad", b"NOTSET")
    auto_pad = auto_pad.decode("utf-8", "replace") if isinstance(auto_pad, bytes) else str(auto_pad)
    if auto_pad == "NOTSET":
        pads = list(attrs.get("pads", [0, 0]))
        if len(pads) != 2 or min(pads) < 0:
            raise _NodeError(f"Conv pads {pads}: expected [begin, end], both >= 0")
        pad_begin = int(pads[0])
        l_out = (length + pads[0] + pads[1] - span) // stride + 1
    elif auto_pad == "VALID":
        pad_begin, l_out = 0, (length - span) // stride + 1
    elif auto_pad in ("SAME_UPPER", "SAME_LOWER"):
        l_out = -(-length // stride)
        total = max(0, (l_out - 1) * stride + span - length)
        pad_begin = total // 2 if auto_pad == "SAME_UPPER" else total - total // 2
    else:
        raise _NodeError(f"Conv auto_pad={_show(auto_pad)} is not supported; expected NOTSET, VALID, SAME_UPPER "
                         "or SAME_LOWER")
    if l_out < 1:
        raise _NodeError(f"Conv output length {l_out}: the kernel span {span} does not fit the padded window")
    n_in, n_out = c_in * length, o_ch * l_out
    if n_out > MAX_TENSOR_WIDTH:
        raise _NodeError(f"Conv output [{o_ch}, {l_out}] has {n_out} elements, more than the limit of "
                         f"{MAX_TENSOR_WIDTH} (estimator.codegen.MAX_TENSOR_WIDTH)")
    if n_in * n_out > MAX_PARAMETERS:  # before the matrix is built
        raise _NodeError(f"Conv {c_in}x{length} -> {o_ch}x{l_out} lowers to a {n_in}x{n_out} matrix "
                         f"({n_in * n_out} numbers), more than the limit of {MAX_PARAMETERS} "
                         "(estimator.codegen.MAX_PARAMETERS)")
    matrix = np.zeros((c_in, length, o_ch, l_out), dtype=w.dtype)
    for t in range(l_out):
        # the kernel taps that land inside the window for output t (never a loop over a huge kernel)
        first = t * stride - pad_begin
        j0 = max(0, -(first // dil) if first < 0 else 0)
        j1 = min(k - 1, (length - 1 - first) // dil) if length - 1 - first >= 0 else -1
        if j1 >= j0:
            taps = np.arange(j0, j1 + 1)
            # (advanced indices apart: NumPy puts the taps axis first, so the value is [tap, c, o])
            matrix[:, first + taps * dil, :, t] = w[:, :, taps].transpose(2, 1, 0)
    bias = None
    if len(ins) > 2 and ins[2]:
        b = const_of(ins[2], "bias")
        if b.size != o_ch:
            raise _NodeError(f"Conv bias {_show(ins[2])} has {b.size} values; expected {o_ch} (one per output channel)")
        bias = np.ascontiguousarray(np.repeat(b.reshape(-1), l_out), dtype=w.dtype)
    step = Step("dense", n_in, n_out, label, weight=np.ascontiguousarray(matrix.reshape(n_in, n_out)), bias=bias)
    return [step], (shape[0], o_ch, l_out)


def _lower_batchnorm(ins, shape, attrs, const_of, label, dtype) -> tuple[list[Step], tuple]:
    """BatchNormalization in inference mode: y = x * a + b per channel (axis 1), a = scale / sqrt(var + eps),
    b = B - mean * a, folded in double precision and stored in the model's: a multiply and an add step."""
    if len(ins) != 5 or not all(ins):
        raise _NodeError(f"BatchNormalization needs 5 inputs (X, scale, B, mean, var), got {len(ins)}")
    if int(attrs.get("training_mode", 0)) != 0:
        raise _NodeError("BatchNormalization training_mode=1 is not supported; only inference (training_mode=0)")
    if len(shape) < 2 or shape[0] not in ("N", 1) or "N" in shape[1:]:
        raise _NodeError(f"BatchNormalization activation {list(shape)} must be [N, C, ...] with the batch first")
    eps = float(attrs.get("epsilon", _DEFAULT_EPSILON))
    if not np.isfinite(eps) or eps < 0:
        raise _NodeError(f"BatchNormalization epsilon {eps}: expected a finite number >= 0")
    c = shape[1]
    params = []
    for name, what in zip(ins[1:], ("scale", "B", "mean", "var")):
        v = const_of(name, what)
        if v.size != c:
            raise _NodeError(f"BatchNormalization {what} {_show(name)} has {v.size} values; expected {c} "
                             "(one per channel)")
        params.append(v.reshape(-1).astype(np.float64))
    scale, shift, mean, var = params
    if np.any(var + eps <= 0):
        raise _NodeError("BatchNormalization var + epsilon is not positive for every channel")
    a = scale / np.sqrt(var + eps)
    b = shift - mean * a
    inner = _size(shape[2:])
    n = _size(shape)
    mul = np.ascontiguousarray(np.repeat(a, inner).astype(dtype))
    add = np.ascontiguousarray(np.repeat(b, inner).astype(dtype))
    return [Step("binary", n, n, label, op="mul", const=mul), Step("binary", n, n, label, op="add", const=add)], shape


def _lower_layernorm(ins, shape, attrs, const_of, label, dtype) -> tuple[list[Step], tuple]:
    """LayerNormalization over the axes from ``axis`` on (they must not include the batch axis)."""
    if len(ins) < 2 or not ins[1]:
        raise _NodeError("LayerNormalization needs a Scale input")
    axis = _axis(int(attrs.get("axis", -1)), len(shape), "LayerNormalization axis")
    if "N" in shape[axis:]:
        raise _NodeError(f"LayerNormalization axis {axis} of {list(shape)} normalises over the batch axis")
    eps = float(attrs.get("epsilon", _DEFAULT_EPSILON))
    if not np.isfinite(eps) or eps < 0:
        raise _NodeError(f"LayerNormalization epsilon {eps}: expected a finite number >= 0")
    inner = tuple(shape[axis:])
    group = _size(inner)

    def param(name: str, what: str) -> np.ndarray:
        v = const_of(name, what)
        try:
            ok = np.broadcast_shapes(v.shape, inner) == inner
        except ValueError:
            ok = False
        if not ok:
            raise _NodeError(f"LayerNormalization {what} {_show(name)} of shape {list(v.shape)} does not broadcast "
                             f"to the normalised shape {list(inner)}")
        return np.ascontiguousarray(np.broadcast_to(v, inner).reshape(-1), dtype=dtype)

    gamma = param(ins[1], "Scale")
    beta = param(ins[2], "B") if len(ins) > 2 and ins[2] else None
    n = _size(shape)
    return [Step("layernorm", n, n, label, weight=gamma, bias=beta, alpha=eps, group=group)], shape


_LAYERS = {"Conv": _lower_conv, "BatchNormalization": _lower_batchnorm, "LayerNormalization": _lower_layernorm}


def _batch_axis(shape: tuple) -> int:
    return shape.index("N") if "N" in shape else -1


def _lower_layout(op, ins, shape, attrs, consts, label, opset) -> tuple[list[Step], tuple]:
    """Transpose / Slice (a gather step, or a view when nothing moves) and Squeeze / Unsqueeze (views).

    The element order is worked out on an array of positions at batch 1; the batch axis must stay whole
    (it is never sliced, squeezed or merged), so the same gather is right for every batch row."""
    rank = len(shape)
    nb = _batch_axis(shape)
    pos = np.arange(_size(shape), dtype=np.int64).reshape(_at(shape, 1))
    if op == "Transpose":
        perm = [int(v) for v in attrs.get("perm", list(range(rank))[::-1])]
        if sorted(perm) != list(range(rank)):
            raise _NodeError(f"Transpose perm {perm} is not a permutation of the {rank} axes")
        moved = pos.transpose(perm)
        new_shape = tuple(shape[p] for p in perm)
    elif op == "Slice":
        if opset < 10:
            starts, ends = list(attrs.get("starts", [])), list(attrs.get("ends", []))
            axes = list(attrs.get("axes", range(len(starts))))
            steps = [1] * len(starts)
        else:
            if len(ins) < 3:
                raise _NodeError(f"Slice needs data, starts and ends inputs, got {len(ins)}")
            starts = _int_list(ins[1], consts, "Slice starts")
            ends = _int_list(ins[2], consts, "Slice ends")
            axes = _int_list(ins[3], consts, "Slice axes") if len(ins) > 3 and ins[3] else list(range(len(starts)))
            steps = _int_list(ins[4], consts, "Slice steps") if len(ins) > 4 and ins[4] else [1] * len(starts)
        if not len(starts) == len(ends) == len(axes) == len(steps):
            raise _NodeError(f"Slice starts {starts}, ends {ends}, axes {axes} and steps {steps} differ in length")
        index: list = [slice(None)] * rank
        for a, b, e, stp in zip(axes, starts, ends, steps):
            ax = _axis(a, rank, "Slice axis")
            if ax == nb:
                raise _NodeError(f"Slice along the batch axis {ax} of {list(shape)} is not supported")
            if stp == 0:
                raise _NodeError("Slice step 0 is not allowed")
            if index[ax] != slice(None):
                raise _NodeError(f"Slice axis {a} is given twice")
            index[ax] = slice(b, e, stp)  # Python slicing clamps starts / ends as ONNX specifies
        moved = pos[tuple(index)]
        new_shape = tuple("N" if d == nb else int(moved.shape[d]) for d in range(rank))
    elif op == "Squeeze":
        if opset < 13:
            axes = [int(v) for v in attrs.get("axes", [])]
        else:
            axes = _int_list(ins[1], consts, "Squeeze axes") if len(ins) > 1 and ins[1] else []
        if not axes:  # every axis of size 1 (the batch axis is not: it is 1 only at batch 1)
            axes = [d for d in range(rank) if shape[d] == 1]
        axes = sorted({_axis(a, rank, "Squeeze axis") for a in axes})
        for a in axes:
            if shape[a] != 1:
                raise _NodeError(f"Squeeze axis {a} of {list(shape)} does not have size 1")
        return [], tuple(d for j, d in enumerate(shape) if j not in axes)
    else:  # Unsqueeze
        if opset < 13:
            axes = [int(v) for v in attrs.get("axes", [])]
        else:
            axes = _int_list(ins[1], consts, "Unsqueeze axes") if len(ins) > 1 and ins[1] else []
        out_rank = rank + len(axes)
        if out_rank > _MAX_RANK:
            raise _NodeError(f"Unsqueeze to rank {out_rank}: expected at most {_MAX_RANK}")
        norm = sorted({_axis(a, out_rank, "Unsqueeze axis") for a in axes})
        if not axes or len(norm) != len(axes):
            raise _NodeError(f"Unsqueeze axes {axes}: expected distinct axes, at least one")
        rest = iter(shape)
        return [], tuple(1 if j in norm else next(rest) for j in range(out_rank))
    flat = np.ascontiguousarray(moved.reshape(-1))
    if flat.size == _size(shape) and np.array_equal(flat, np.arange(flat.size)):  # nothing moves
        return [], new_shape
    return [Step("gather", _size(shape), int(flat.size), label, index=flat.astype(np.int32))], new_shape


def _lower_concat(ins: list[str], out: str, attrs: dict, consts: dict, st: _Lowering, label: str) -> None:
    """Concat of run-time tensors along a feature axis: one step scattering each operand into place."""
    if not ins or any(not n for n in ins):
        raise _NodeError("Concat needs at least one named input")
    const_in = [n for n in ins if n not in st.dyn]
    if const_in:
        raise _NodeError(f"Concat of the constant {_show(const_in[0])} with run-time tensors is not supported; "
                         "every operand must be computed from the input")
    shapes = [st.dyn[n] for n in ins]
    rank = len(shapes[0])
    if "axis" not in attrs:
        raise _NodeError("Concat needs an axis attribute")
    axis = _axis(int(attrs["axis"]), rank, "Concat axis")
    for n, sh in zip(ins, shapes):
        if len(sh) != rank or any(a != b for j, (a, b) in enumerate(zip(sh, shapes[0])) if j != axis):
            raise _NodeError(f"Concat operand {_show(n)} has shape {list(sh)}, {_show(ins[0])} has "
                             f"{list(shapes[0])}; expected equal shapes except on axis {axis}")
    if shapes[0][axis] == "N":
        raise _NodeError(f"Concat along the batch axis {axis} is not supported")
    new_shape = tuple(sum(sh[axis] for sh in shapes) if j == axis else d for j, d in enumerate(shapes[0]))
    n_out = _size(new_shape)
    if n_out > MAX_TENSOR_WIDTH:
        raise _NodeError(f"output {_show(out)} has shape {list(new_shape)} ({n_out} elements), more than the "
                         f"limit of {MAX_TENSOR_WIDTH} (estimator.codegen.MAX_TENSOR_WIDTH)")
    pos = np.arange(n_out, dtype=np.int64).reshape(_at(new_shape, 1))
    cuts = np.cumsum([sh[axis] for sh in shapes])[:-1]
    pieces = np.split(pos, cuts, axis=axis)
    index = np.concatenate([p.reshape(-1) for p in pieces]).astype(np.int32)
    srcs = tuple(st.tid[n] for n in ins)
    parts = tuple(_size(sh) for sh in shapes)
    st.dyn[out] = new_shape
    st.sizes.append(n_out)
    st.tid[out] = len(st.sizes) - 1
    st.steps.append(Step("concat", sum(parts), n_out, label, index=index, srcs=srcs, parts=parts, src=srcs[0],
                         dst=st.tid[out]))


def _fold(op, node, ins, consts, attrs, where) -> np.ndarray:
    """Evaluate a node whose inputs are all constants (NumPy semantics of the supported operators)."""
    vals = [consts[n] for n in ins if n]
    if op == "Identity":
        return vals[0]
    if op in _ELEMENTWISE_BINARY:
        a, b = vals
        try:
            n = math.prod(np.broadcast_shapes(a.shape, b.shape))
        except ValueError:
            raise _NodeError(f"constants of shapes {list(a.shape)} and {list(b.shape)} do not broadcast") from None
        if n > MAX_PARAMETERS:
            raise _NodeError(f"folding constants of shapes {list(a.shape)} and {list(b.shape)} gives {n} numbers, "
                             f"more than the limit of {MAX_PARAMETERS} (estimator.codegen.MAX_PARAMETERS)")
        return {"Add": np.add, "Sub": np.subtract, "Mul": np.multiply, "Div": np.divide}[op](a, b)
    if op == "Reshape":
        t = [int(v) for v in vals[1].reshape(-1)]
        if not int(attrs.get("allowzero", 0)):
            t = [vals[0].shape[j] if v == 0 else v for j, v in enumerate(t)]
        return vals[0].reshape(t)
    if op == "Flatten":
        axis = int(attrs.get("axis", 1))
        a = vals[0]
        ax = axis + a.ndim if axis < 0 else axis
        return a.reshape(int(np.prod(a.shape[:ax])), -1)
    if op == "Relu":
        return np.maximum(vals[0], 0)
    if op == "Tanh":
        return np.tanh(vals[0])
    if op == "Sigmoid":
        return 1 / (1 + np.exp(-vals[0]))
    if op == "LeakyRelu":
        al = float(attrs.get("alpha", 0.01))
        return np.where(vals[0] >= 0, vals[0], al * vals[0]).astype(vals[0].dtype)
    if op == "Transpose":
        perm = attrs.get("perm")
        return np.transpose(vals[0], None if perm is None else [int(v) for v in perm])
    if op in ("Squeeze", "Unsqueeze"):
        axes = [int(v) for v in attrs["axes"]] if "axes" in attrs else (
            [int(v) for v in vals[1].reshape(-1)] if len(vals) > 1 else [])
        if op == "Squeeze":
            return np.squeeze(vals[0], axis=tuple(axes) if axes else None)
        return np.expand_dims(vals[0], tuple(axes))
    if op == "Concat":
        n = sum(v.size for v in vals)
        if n > MAX_PARAMETERS:
            raise _NodeError(f"folding Concat gives {n} numbers, more than the limit of {MAX_PARAMETERS} "
                             "(estimator.codegen.MAX_PARAMETERS)")
        return np.concatenate(vals, axis=int(attrs["axis"]))
    if op == "Slice" and len(vals) >= 3:
        a = vals[0]
        starts, ends = vals[1].reshape(-1), vals[2].reshape(-1)
        axes = vals[3].reshape(-1) if len(vals) > 3 else range(len(starts))
        steps = vals[4].reshape(-1) if len(vals) > 4 else [1] * len(starts)
        index: list = [slice(None)] * a.ndim
        for ax, b, e, stp in zip(axes, starts, ends, steps):
            if int(stp) == 0:
                raise _NodeError("Slice step 0 is not allowed")
            index[int(ax)] = slice(int(b), int(e), int(stp))
        return a[tuple(index)]
    raise _NodeError("cannot fold this operator on constants")


# --------------------------------------------------------------------------------------------------
# A NumPy interpreter of the lowered program (used to cross-check the lowering, not the C code)


def run_program(program: NetworkProgram, x: np.ndarray) -> np.ndarray:
    """Evaluate the lowered program on a batch ``x`` of shape (n, n_inputs) with NumPy."""
    t = {0: np.asarray(x, dtype=program.dtype).reshape(-1, program.n_inputs)}
    for s in program.steps:
        h = t[s.src]
        if s.kind == "dense":
            h = h @ s.weight + (s.bias if s.bias is not None else 0)
        elif s.kind == "binary":
            c = s.const
            h = {"add": lambda: h + c, "sub": lambda: h - c, "rsub": lambda: c - h, "mul": lambda: h * c,
                 "div": lambda: h / c, "rdiv": lambda: c / h}[s.op]()
        elif s.kind == "binary2":  # a single-element operand is (n, 1): NumPy broadcasts it per row
            a, b = h, t[s.src2]
            h = {"add": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.divide}[s.op](a, b)
        elif s.kind == "relu":
            h = np.maximum(h, 0)
        elif s.kind == "leaky_relu":
            h = np.where(h >= 0, h, s.alpha * h)
        elif s.kind == "tanh":
            h = np.tanh(h)
        elif s.kind == "sigmoid":
            h = 1 / (1 + np.exp(-h))
        elif s.kind == "softplus":
            h = np.logaddexp(0, h)
        elif s.kind == "elu":
            h = np.where(h >= 0, h, s.alpha * np.expm1(np.minimum(h, 0)))
        elif s.kind in ("erf", "gelu"):
            erf = np.vectorize(math.erf, otypes=[np.float64])
            if s.kind == "erf":
                h = erf(h)
            elif s.op == "tanh":
                h = 0.5 * h * (1 + np.tanh(math.sqrt(2 / math.pi) * (h + 0.044715 * h ** 3)))
            else:
                h = 0.5 * h * (1 + erf(h / math.sqrt(2)))
        elif s.kind == "clip":
            h = np.minimum(np.maximum(h, s.alpha), s.beta)
        elif s.kind == "layernorm":
            g = h.reshape(h.shape[0], -1, s.group)
            d = g - g.mean(axis=-1, keepdims=True)
            g = d / np.sqrt((d * d).mean(axis=-1, keepdims=True) + s.alpha) * s.weight
            h = (g + (s.bias if s.bias is not None else 0)).reshape(h.shape[0], -1)
        elif s.kind == "gather":
            h = h[:, s.index]
        elif s.kind == "concat":
            h = np.zeros((h.shape[0], s.n_out), dtype=program.dtype)
            h[:, s.index] = np.concatenate([t[v] for v in s.srcs], axis=1)
        t[s.dst] = h.astype(program.dtype)
    return t[program.output_tensor]


# --------------------------------------------------------------------------------------------------
# C emission


def _c_literal(v: float, is_double: bool) -> str:
    if is_double:
        return repr(float(v))  # repr round-trips a double exactly
    s = f"{float(np.float32(v)):.9g}"  # 9 significant digits round-trip a float32
    if "e" not in s and "." not in s and "inf" not in s and "nan" not in s:
        s += ".0"
    return s + "f"


def _c_array(name: str, arr: np.ndarray, c_type: str, is_double: bool, per_line: int = 8) -> str:
    flat = np.asarray(arr).reshape(-1)
    items = [_c_literal(v, is_double) for v in flat]
    lines = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    body = ",\n    ".join(lines)
    return f"static const {c_type} {name}[{flat.size}] = {{\n    {body}\n}};\n"


def generate_c(model: ModelLike | NetworkProgram, *, prefix: str = "network", source_name: str | None = None
               ) -> str:
    """C source text of ``<prefix>.h``: weights + ``void <prefix>_forward(const T *in, T *out)``.

    ``model``: a path, bytes or ``ModelProto`` (loaded, checked and lowered once here) or a program
    :func:`lower_model` returned. T is ``float`` for float32 models and ``double`` for float64 models
    (typedef ``<prefix>_real_t``). Macros: ``<PREFIX>_INPUTS``, ``<PREFIX>_OUTPUTS``, ``<PREFIX>_MAX_WIDTH``,
    ``<PREFIX>_IS_DOUBLE``, ``<PREFIX>_SHA256`` (of the serialized model). The function uses fixed-size stack
    buffers (one per tensor alive at the same time, together at most :data:`MAX_STACK_BYTES`), no heap and no
    I/O; it includes only <math.h>.
    """
    escape.c_identifier(prefix)  # before any work: a bad prefix is the caller's error
    program = model if isinstance(model, NetworkProgram) else lower_model(model)
    return emit_c(program, prefix=prefix, source_name=source_name)


def emit_c(program: NetworkProgram, *, prefix: str = "network", source_name: str | None = None) -> str:
    """The C text of ``<prefix>.h`` for a lowered program (see :func:`generate_c`); no file is read.

    ``prefix`` must be a C identifier (it names every generated symbol); ``source_name`` (default: the
    program's) appears in a comment only as a whitelisted label. The program's limits are checked again
    (a caller may have built or changed it).
    """
    escape.c_identifier(prefix)
    problems = _limit_problems(program)
    if problems:
        raise UnsupportedModelError(problems)
    name = source_name if source_name is not None else (program.source_name or "<in-memory model>")
    digest = program.sha256 if all(c in "0123456789abcdef" for c in program.sha256) else ""
    return _emit(program, prefix, name, digest or "unknown")


def _c_int_array(name: str, arr: np.ndarray, per_line: int = 16) -> str:
    items = [str(int(v)) for v in np.asarray(arr).reshape(-1)]
    lines = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    return f"static const int {name}[{len(items)}] = {{\n    " + ",\n    ".join(lines) + "\n};\n"


def _part_offsets(s: Step) -> list[int]:
    """Where each operand's positions start in a gather / concat step's index (a gather has one part)."""
    parts = s.parts if s.kind == "concat" else (s.n_out,)
    return [int(v) for v in np.cumsum((0,) + tuple(parts))[:-1]]


def _index_is_runs(s: Step) -> bool:
    """True when every part of the index is one contiguous run (a copy with an offset, no table needed)."""
    parts = s.parts if s.kind == "concat" else (s.n_out,)
    for off, m in zip(_part_offsets(s), parts):
        seg = s.index[off:off + m]
        if not np.array_equal(seg, seg[0] + np.arange(m)):
            return False
    return True


def _dot_form(s: Step) -> bool:
    """Dense steps with few outputs are emitted as dot products (a tile of outputs would be mostly empty)."""
    return s.n_out < 8


def _tile(is_double: bool) -> int:
    """Outputs per register tile of a dense step (8 AVX / 16 SSE registers of accumulators)."""
    return 16 if is_double else 32


def _skip_exact(s: Step) -> bool:
    """Whether terms x[k] * w[k, i] that are exactly zero may be left out of a dense step's sums bit-exactly.

    With finite weights such a term is +-0. An accumulator that starts at a bias other than -0.0 is never
    -0.0 (x + y rounds an exact zero to +0), and adding +-0 to anything else changes nothing (NaN and
    infinities included), so leaving the term out gives the same bits.
    """
    if s.weight is None or not np.all(np.isfinite(s.weight)):
        return False
    return s.bias is None or not np.any((s.bias == 0) & np.signbit(s.bias))


def _tile_rows(s: Step, tile: int) -> list[np.ndarray] | None:
    """Per tile of a tiled dense step, the inputs with a nonzero weight in it, when that leaves out at least
    1/8 of the (tile, input) pairs (structured front-end matrices, convolutions); else None."""
    if not _skip_exact(s):
        return None
    nt = -(-s.n_out // tile)
    rows = [np.flatnonzero(np.any(s.weight[:, j * tile:(j + 1) * tile] != 0, axis=1)) for j in range(nt)]
    kept = sum(len(r) for r in rows)
    return rows if 0 < kept and kept * 8 <= 7 * nt * s.n_in else None  # no weights at all: the plain loop


def _dense_modes(p: NetworkProgram, tile: int) -> dict[int, str]:
    """How each tiled dense step visits its inputs: ``zeros`` (its input comes from a ReLU: the inputs that
    are exactly 0 are left out, found at run time; weights laid out [in][out]), ``rows`` (per tile, only the
    inputs with a nonzero weight there, unless an input is not finite) or ``all``. Both skips are bit-exact
    (:func:`_skip_exact`)."""
    made_by = {s.dst: s.kind for s in p.steps}
    modes = {}
    for j, s in enumerate(p.steps):
        if s.kind != "dense" or _dot_form(s):
            continue
        if made_by.get(s.src) == "relu" and _skip_exact(s):
            modes[j] = "zeros"
        elif _tile_rows(s, tile) is not None:
            modes[j] = "rows"
        else:
            modes[j] = "all"
    return modes


def _packed(w: np.ndarray, tile: int) -> np.ndarray:
    """Weights (n_in, n_out) re-laid out [tile][in][lane], the last tile padded with zeros."""
    n_in, n_out = w.shape
    nt = -(-n_out // tile)
    padded = np.zeros((n_in, nt * tile), dtype=w.dtype)
    padded[:, :n_out] = w
    return np.ascontiguousarray(padded.reshape(n_in, nt, tile).transpose(1, 0, 2))


def _emit(p: NetworkProgram, prefix: str, source_name: str, digest: str) -> str:
    P = prefix.upper()
    T = f"{prefix}_real_t"
    ct = p.c_type
    is_double = ct == "double"
    tile = _tile(is_double)
    # model text (file name, producer, node names) enters the C only as whitelisted comment labels
    safe_name = escape.c_comment_text(source_name)
    producer = escape.c_comment_text(p.producer or "unknown")
    buffers = _buffers(p, tile)
    modes = _dense_modes(p, tile)
    out: list[str] = [
        f"/* {prefix}.h: generated by optislip estimator.codegen from {safe_name}; do not edit.\n"
        f" * ONNX SHA-256 {digest}, opset {int(p.opset)}, producer {producer}.\n"
        f" * {p.n_inputs} inputs -> {p.n_outputs} outputs, {ct} precision, {p.n_parameters} parameters.\n"
        " * Steps:\n" + "".join(f" *   {line}\n" for line in p.summary(name=escape.c_comment_text)) +
        " * No heap allocation and no I/O: weights are static const, scratch buffers live on the stack.\n"
        " * Every sum is accumulated in input order (no reassociation), in the model's precision.\n"
        " */\n",
        f"#ifndef {P}_H\n#define {P}_H\n\n#include <math.h>\n\n",
        f"#define {P}_INPUTS {p.n_inputs}\n#define {P}_OUTPUTS {p.n_outputs}\n",
        f"#define {P}_MAX_WIDTH {p.max_width}\n#define {P}_IS_DOUBLE {int(is_double)}\n",
        f"#define {P}_N_PARAMETERS {p.n_parameters}\n#define {P}_SHA256 \"{digest}\"\n\n",
        f"typedef {ct} {T};\n\n",
    ]
    for j, s in enumerate(p.steps):
        if s.kind == "dense":
            if _dot_form(s):
                out.append(f"/* step {j}: dense {s.n_in}->{s.n_out} ({escape.c_comment_text(s.node)}); "
                           "weight laid out [out][in] */\n")
                out.append(_c_array(f"{prefix}_w{j}", s.weight.T, T, is_double))
                if s.bias is not None:
                    out.append(_c_array(f"{prefix}_b{j}", s.bias, T, is_double))
            else:
                nt = -(-s.n_out // tile)
                layout = (f"[{s.n_in} in][{nt * tile} out]" if modes[j] == "zeros" else
                          f"[{nt} tiles][{s.n_in} in][{tile} out]")
                out.append(f"/* step {j}: dense {s.n_in}->{s.n_out} ({escape.c_comment_text(s.node)}); weight laid out "
                           f"{layout}, zero-padded */\n")
                if modes[j] == "zeros":  # one input's weights to every output, contiguous
                    padded = np.zeros((s.n_in, nt * tile), dtype=s.weight.dtype)
                    padded[:, :s.n_out] = s.weight
                    out.append(_c_array(f"{prefix}_w{j}", padded, T, is_double))
                else:
                    out.append(_c_array(f"{prefix}_w{j}", _packed(s.weight, tile), T, is_double))
                bias = np.zeros(nt * tile, dtype=s.weight.dtype)
                if s.bias is not None:
                    bias[:s.n_out] = s.bias
                out.append(_c_array(f"{prefix}_b{j}", bias, T, is_double))
                if modes[j] == "rows":
                    rows = _tile_rows(s, tile)
                    out.append(f"/* step {j}: per tile, the inputs with a nonzero weight (tile t: rows "
                               f"{prefix}_r{j}[{prefix}_ro{j}[t] .. {prefix}_ro{j}[t + 1] - 1]) */\n")
                    out.append(_c_int_array(f"{prefix}_r{j}", np.concatenate(rows)))
                    out.append(_c_int_array(f"{prefix}_ro{j}", np.cumsum([0] + [len(r) for r in rows])))
        elif s.kind == "binary":
            if not np.all(s.const == s.const[0]):
                out.append(f"/* step {j}: {s.op} with a constant vector ({escape.c_comment_text(s.node)}) */\n")
                out.append(_c_array(f"{prefix}_c{j}", s.const, T, is_double))
        elif s.kind == "layernorm":
            out.append(f"/* step {j}: layer normalisation scale / shift ({escape.c_comment_text(s.node)}) */\n")
            out.append(_c_array(f"{prefix}_w{j}", s.weight, T, is_double))
            if s.bias is not None:
                out.append(_c_array(f"{prefix}_b{j}", s.bias, T, is_double))
        elif s.kind in ("gather", "concat") and not _index_is_runs(s):
            out.append(f"/* step {j}: {s.kind} positions ({escape.c_comment_text(s.node)}) */\n")
            out.append(_c_int_array(f"{prefix}_g{j}", s.index))
    out.append("\n")
    # Two versions of the same function: a portable one (plain C, auto-vectorised) and, on x86-64 with
    # GCC/clang, an AVX2 one with explicit 32-byte vectors, chosen at run time from the CPU's features, so
    # the binary runs on any x86-64 CPU. Both add the terms of every sum in input order; compiled in ISO C
    # mode (no FMA contraction) they give bit-identical results.
    # GCC's unroll-and-jam fuses two inputs of a skipping loop and then leaves the tile scalar
    out.append("#if defined(__GNUC__) && !defined(__clang__)\n"
               f"#define {P}_O3 __attribute__((optimize(\"O3\", \"no-loop-unroll-and-jam\")))\n#else\n"
               f"#define {P}_O3\n#endif\n")
    out.append("#if (defined(__GNUC__) || defined(__clang__)) && defined(__x86_64__) && "
               f"!defined({P}_NO_DISPATCH)\n#define {P}_AVX2 1\n"
               f"typedef {T} {prefix}_vec_t __attribute__((vector_size(32), aligned(sizeof({T}))));\n"
               f"static {P}_O3 __attribute__((target(\"avx2\"))) void {prefix}_forward_avx2(const {T} *in, {T} *out)\n"
               "{\n" + _forward_body(p, prefix, buffers, tile, modes, vector=True) + "}\n"
               f"#else\n#define {P}_AVX2 0\n#endif\n\n")
    out.append(f"static {P}_O3 void {prefix}_forward_portable(const {T} *in, {T} *out)\n{{\n"
               + _forward_body(p, prefix, buffers, tile, modes, vector=False) + "}\n\n")
    out.append(f"/* Evaluate the network on one input vector (batch 1). in: {P}_INPUTS values, "
               f"out: {P}_OUTPUTS values. */\n")
    out.append(f"static void {prefix}_forward(const {T} *in, {T} *out)\n{{\n"
               f"#if {P}_AVX2\n"
               f"    if (__builtin_cpu_supports(\"avx2\")) {{\n        {prefix}_forward_avx2(in, out);\n"
               "        return;\n    }\n#endif\n"
               f"    {prefix}_forward_portable(in, out);\n}}\n\n#endif /* {P}_H */\n")
    return "".join(out)


def _buffers(p: NetworkProgram, tile: int) -> tuple[dict[int, int], list[int]]:
    """Stack buffer of every tensor and the size of every buffer.

    A buffer is reused once the tensor in it has no later reader; an element-wise step writes over an
    operand of its own size that it reads last (for a chain this gives the two ping-pong buffers).
    A tiled dense step writes whole tiles, so its buffer is rounded up to whole tiles.
    """
    end = len(p.steps)
    last: dict[int, int] = {p.output_tensor: end}  # tensor -> index of its last reader
    for j, s in enumerate(p.steps):
        for v in s.inputs:
            if last.get(v, -1) < end:
                last[v] = j
    need = {0: p.n_inputs}
    for s in p.steps:
        tiled = s.kind == "dense" and not _dot_form(s)
        need[s.dst] = -(-s.n_out // tile) * tile if tiled else s.n_out
    buf = {0: 0}
    sizes = [need[0]]
    free: list[int] = []
    for j, s in enumerate(p.steps):
        dying = [v for v in dict.fromkeys(s.inputs) if last.get(v) == j]
        target = None
        if s.kind in _IN_PLACE_KINDS:  # same-index read then write: safe in place
            full = [v for v, scalar in zip(s.inputs, ("a", "b")) if s.bcast != scalar]
            target = next((v for v in full if v in dying), None)
        if target is not None:
            buf[s.dst] = buf[target]
        else:  # never an input's buffer: a dense step reads all of its input while writing
            fits = sorted((b for b in free if sizes[b] >= need[s.dst]), key=lambda b: sizes[b])
            b = fits[0] if fits else (max(free, key=lambda b: sizes[b]) if free else len(sizes))
            if b == len(sizes):
                sizes.append(0)
            else:
                free.remove(b)
            sizes[b] = max(sizes[b], need[s.dst])
            buf[s.dst] = b
        free.extend(buf[v] for v in dying if buf[v] != buf[s.dst])
    return buf, sizes


def _tile_loop(s: Step, j: int, x: str, y: str, prefix: str, tile: int, visit: str, *, vector: bool) -> str:
    """The register-tile loop of dense step ``j``; ``visit``: the header of the loop over the inputs (it sets
    k, and opens a brace). Each tile streams its weights contiguously; every output's terms in input order."""
    T, w, b = f"{prefix}_real_t", f"{prefix}_w{j}", f"{prefix}_b{j}"
    nt = -(-s.n_out // tile)
    if vector:  # 4 accumulator vectors per tile of outputs
        vec = f"{prefix}_vec_t"
        bcast = ", ".join(["xk"] * (tile // 4))
        return (f"    for (j = 0; j < {nt}; ++j) {{\n"
                f"        const {vec} *wt = (const {vec} *)({w} + (long)j * {s.n_in * tile});\n"
                f"        const {vec} *b = (const {vec} *)({b} + j * {tile});\n"
                f"        {vec} a0 = b[0], a1 = b[1], a2 = b[2], a3 = b[3];\n"
                f"        {vec} *yt = ({vec} *)({y} + j * {tile});\n"
                f"        {visit}\n"
                f"            const {T} xk = {x}[k];\n"
                f"            const {vec} xv = {{{bcast}}};\n"
                f"            const {vec} *wk = wt + 4 * k;\n"
                f"            a0 += xv * wk[0]; a1 += xv * wk[1]; a2 += xv * wk[2]; a3 += xv * wk[3];\n"
                f"        }}\n"
                f"        yt[0] = a0; yt[1] = a1; yt[2] = a2; yt[3] = a3;\n    }}\n")
    return (f"    for (j = 0; j < {nt}; ++j) {{\n"
            f"        const {T} *wt = {w} + (long)j * {s.n_in * tile};\n"
            f"        {T} acc[{tile}];\n"
            f"        for (i = 0; i < {tile}; ++i) acc[i] = {b}[j * {tile} + i];\n"
            f"        {visit}\n"
            f"            const {T} xk = {x}[k];\n"
            f"            const {T} *wk = wt + (long)k * {tile};\n"
            f"            for (i = 0; i < {tile}; ++i) acc[i] += xk * wk[i];\n"
            f"        }}\n"
            f"        for (i = 0; i < {tile}; ++i) {y}[j * {tile} + i] = acc[i];\n    }}\n")


def _sparse_input_dense(s: Step, j: int, x: str, y: str, prefix: str, tile: int, *, vector: bool) -> str:
    """A dense step after a ReLU: y = bias, then y += x[k] * row k for each input k that is not exactly 0, in
    input order (rows of every output contiguous: whole rows stream from memory, y stays in L1)."""
    T, w, b = f"{prefix}_real_t", f"{prefix}_w{j}", f"{prefix}_b{j}"
    zero = "0.0" if s.weight.dtype == np.float64 else "0.0f"
    n_pad = -(-s.n_out // tile) * tile
    if vector:
        vec, nv = f"{prefix}_vec_t", n_pad // (tile // 4)
        bcast = ", ".join(["xk"] * (tile // 4))
        body = (f"    {{\n        {vec} *yv = ({vec} *){y};\n        const {vec} *bv = (const {vec} *){b};\n"
                f"        for (j = 0; j < {nv}; ++j) yv[j] = bv[j];\n"
                "        for (m = 0; m < cnt; ++m) {\n"
                f"            const {T} xk = {x}[nz[m]];\n            const {vec} xv = {{{bcast}}};\n"
                f"            const {vec} *wk = (const {vec} *)({w} + (long)nz[m] * {n_pad});\n"
                f"            for (j = 0; j < {nv}; ++j) yv[j] += xv * wk[j];\n        }}\n    }}\n")
    else:
        body = (f"    for (i = 0; i < {n_pad}; ++i) {y}[i] = {b}[i];\n"
                "    for (m = 0; m < cnt; ++m) {\n"
                f"        const {T} xk = {x}[nz[m]];\n"
                f"        const {T} *wk = {w} + (long)nz[m] * {n_pad};\n"
                f"        for (i = 0; i < {n_pad}; ++i) {y}[i] += xk * wk[i];\n    }}\n")
    return (f"    {{\n    int nz[{s.n_in}], cnt = 0, m;\n"  # the nonzero inputs, listed without branches
            f"    for (k = 0; k < {s.n_in}; ++k) {{ nz[cnt] = k; cnt += {x}[k] != {zero}; }}\n" + body + "    }\n")


def _tiled_dense(s: Step, j: int, x: str, y: str, prefix: str, tile: int, mode: str, *, vector: bool) -> str:
    """A dense step of more than a few outputs in its mode (:func:`_dense_modes`)."""
    every = f"for (k = 0; k < {s.n_in}; ++k) {{"
    if mode == "zeros":
        return _sparse_input_dense(s, j, x, y, prefix, tile, vector=vector)
    if mode == "rows":  # x * 0 is NaN for an infinite or NaN input: then every term is added, as before
        r, ro = f"{prefix}_r{j}", f"{prefix}_ro{j}"
        return (f"    {{\n    int finite = 1, m;\n"
                f"    for (k = 0; k < {s.n_in}; ++k) finite &= isfinite({x}[k]) != 0;\n"
                "    if (finite) {\n"
                + _tile_loop(s, j, x, y, prefix, tile, f"for (m = {ro}[j]; m < {ro}[j + 1]; ++m) {{ k = {r}[m];",
                             vector=vector)
                + "    } else {\n" + _tile_loop(s, j, x, y, prefix, tile, every, vector=vector) + "    }\n    }\n")
    return _tile_loop(s, j, x, y, prefix, tile, every, vector=vector)


def _forward_body(p: NetworkProgram, prefix: str, buffers: tuple[dict[int, int], list[int]], tile: int,
                  modes: dict[int, str], *, vector: bool) -> str:
    """The statements of one forward function (``vector``: GNU vector extension for the dense tiles)."""
    T = f"{prefix}_real_t"
    is_double = p.c_type == "double"
    fn = {f: f if is_double else f + "f" for f in ("tanh", "exp", "erf", "log1p", "expm1", "sqrt")}
    lit = lambda v: _c_literal(v, is_double)  # noqa: E731 - a literal in the model's precision
    one = "1.0" if is_double else "1.0f"
    zero = "0.0" if is_double else "0.0f"
    buf, sizes = buffers
    out: list[str] = []
    out.append(f"    {T} " + ", ".join(f"buf{b}[{n}]" for b, n in enumerate(sizes)) + ";\n")
    out.append("    int i, k, j;\n")
    out.append(f"    for (i = 0; i < {p.n_inputs}; ++i) buf0[i] = in[i];\n")
    out.append("    (void)k; (void)j;\n")
    for j, s in enumerate(p.steps):
        out.append(f"    /* step {j}: {s.kind}{' ' + s.op if s.op else ''} ({escape.c_comment_text(s.node)}) */\n")
        n = s.n_out
        x, y = f"buf{buf[s.src]}", f"buf{buf[s.dst]}"
        if s.kind == "dense":
            w = f"{prefix}_w{j}"
            if _dot_form(s):  # few outputs: one contiguous dot product per output
                init = f"{prefix}_b{j}[i]" if s.bias is not None else zero
                out.append(f"    for (i = 0; i < {n}; ++i) {{\n"
                           f"        const {T} *wi = {w} + (long)i * {s.n_in};\n"
                           f"        {T} acc = {init};\n"
                           f"        for (k = 0; k < {s.n_in}; ++k) acc += wi[k] * {x}[k];\n"
                           f"        {y}[i] = acc;\n    }}\n")
            else:
                out.append(_tiled_dense(s, j, x, y, prefix, tile, modes[j], vector=vector))
        elif s.kind == "binary":
            scalar = bool(np.all(s.const == s.const[0]))
            c = _c_literal(s.const[0], is_double) if scalar else f"{prefix}_c{j}[i]"
            expr = {"add": f"{x}[i] + {c}", "sub": f"{x}[i] - {c}", "rsub": f"{c} - {x}[i]",
                    "mul": f"{x}[i] * {c}", "div": f"{x}[i] / {c}", "rdiv": f"{c} / {x}[i]"}[s.op]
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {expr};\n")
        elif s.kind == "binary2":
            a = f"{x}[0]" if s.bcast == "a" else f"{x}[i]"
            b = f"buf{buf[s.src2]}[0]" if s.bcast == "b" else f"buf{buf[s.src2]}[i]"
            sym = {"add": "+", "sub": "-", "mul": "*", "div": "/"}[s.op]
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {a} {sym} {b};\n")
        elif s.kind == "relu":
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {x}[i] > {zero} ? {x}[i] : {zero};\n")
        elif s.kind == "leaky_relu":
            a = _c_literal(s.alpha, is_double)
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {x}[i] >= {zero} ? {x}[i] : {a} * {x}[i];\n")
        elif s.kind == "tanh":
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {fn['tanh']}({x}[i]);\n")
        elif s.kind == "sigmoid":
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {one} / ({one} + {fn['exp']}(-{x}[i]));\n")
        elif s.kind == "softplus":  # log(1 + e^x) without overflow for large x
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {x}[i] > {zero} ? "
                       f"{x}[i] + {fn['log1p']}({fn['exp']}(-{x}[i])) : {fn['log1p']}({fn['exp']}({x}[i]));\n")
        elif s.kind == "elu":
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {x}[i] >= {zero} ? {x}[i] : "
                       f"{lit(s.alpha)} * {fn['expm1']}({x}[i]);\n")
        elif s.kind == "erf":
            out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {fn['erf']}({x}[i]);\n")
        elif s.kind == "gelu":
            if s.op == "tanh":
                inner = (f"{fn['tanh']}({lit(math.sqrt(2 / math.pi))} * (v + {lit(0.044715)} * v * v * v))")
            else:
                inner = f"{fn['erf']}(v * {lit(math.sqrt(0.5))})"
            out.append(f"    for (i = 0; i < {n}; ++i) {{\n        const {T} v = {x}[i];\n"
                       f"        {y}[i] = {lit(0.5)} * v * ({one} + {inner});\n    }}\n")
        elif s.kind == "clip":  # an infinite bound is no bound (and no literal)
            lo = f" if (v < {lit(s.alpha)}) v = {lit(s.alpha)};" if math.isfinite(s.alpha) else ""
            hi = f" if (v > {lit(s.beta)}) v = {lit(s.beta)};" if math.isfinite(s.beta) else ""
            out.append(f"    for (i = 0; i < {n}; ++i) {{\n        {T} v = {x}[i];{lo}{hi}\n"
                       f"        {y}[i] = v;\n    }}\n")
        elif s.kind == "layernorm":  # two passes (mean, then the mean square deviation), input order
            d = s.group
            shift = f" + {prefix}_b{j}[k]" if s.bias is not None else ""
            out.append(f"    for (j = 0; j < {n // d}; ++j) {{\n"
                       f"        const {T} *xg = {x} + (long)j * {d};\n        {T} *yg = {y} + (long)j * {d};\n"
                       f"        {T} mean = {zero}, var = {zero}, inv;\n"
                       f"        for (k = 0; k < {d}; ++k) mean += xg[k];\n"
                       f"        mean /= {lit(d)};\n"
                       f"        for (k = 0; k < {d}; ++k) var += (xg[k] - mean) * (xg[k] - mean);\n"
                       f"        var /= {lit(d)};\n"
                       f"        inv = {one} / {fn['sqrt']}(var + {lit(s.alpha)});\n"
                       f"        for (k = 0; k < {d}; ++k) yg[k] = (xg[k] - mean) * inv * {prefix}_w{j}[k]{shift};\n"
                       f"    }}\n")
        elif s.kind == "gather":
            if _index_is_runs(s):
                out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {x}[i + {int(s.index[0])}];\n")
            else:
                out.append(f"    for (i = 0; i < {n}; ++i) {y}[i] = {x}[{prefix}_g{j}[i]];\n")
        elif s.kind == "concat":
            runs = _index_is_runs(s)
            for v, off, m in zip(s.srcs, _part_offsets(s), s.parts):
                xs = f"buf{buf[v]}"
                dst = f"{int(s.index[off])} + i" if runs else f"{prefix}_g{j}[{off} + i]"
                out.append(f"    for (i = 0; i < {m}; ++i) {y}[{dst}] = {xs}[i];\n")
    out.append(f"    for (i = 0; i < {p.n_outputs}; ++i) out[i] = buf{buf[p.output_tensor]}[i];\n")
    return "".join(out)
