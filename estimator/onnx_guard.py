"""Loading ONNX files from untrusted sources (``optislip export`` accepts a model from anyone).

:func:`check_onnx_file` inspects a file and returns the list of problems (empty: safe to load);
:func:`load_onnx_untrusted` returns the ``onnx.ModelProto`` or raises ``ValueError`` listing them. Refused,
each before anything large is allocated and before any other file is opened:

- a file larger than ``max_bytes`` (checked with ``stat`` before reading), or not a regular file;
- a malformed protobuf (parsed from the bytes in memory with protobuf's own decoder, never with
  ``onnx.load``, which would follow external-data references);
- external data of any kind (``data_location = EXTERNAL`` or ``external_data`` entries): the exporter
  needs self-contained models; references that point outside the model's folder (absolute paths,
  ``..``) are named as such. No referenced file is ever opened;
- tensors whose dimensions are negative or whose element count exceeds ``max_tensor_elements`` (the
  product of the declared dims, computed exactly with Python integers before any array is built), and a
  total over all tensors above ``max_total_elements``; data whose length disagrees with the dims;
- NaN or infinite values in floating-point weights (read zero-copy from the parsed buffers).

Every tensor is checked: graph initializers, sparse initializers, ``Constant`` node values and tensor
attributes, in the main graph and in every subgraph.
"""

from __future__ import annotations

import math
import os
import stat
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Iterator

import numpy as np

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
DEFAULT_MAX_TENSOR_ELEMENTS = 16 * 1024 * 1024
DEFAULT_MAX_TOTAL_ELEMENTS = 64 * 1024 * 1024

# onnx.TensorProto.DataType: numpy dtype of raw_data (the types whose values are checked for NaN/Inf
# are the floating ones)
_RAW_DTYPES = {1: np.float32, 2: np.uint8, 3: np.int8, 4: np.uint16, 5: np.int16, 6: np.int32, 7: np.int64,
               9: np.bool_, 10: np.float16, 11: np.float64, 12: np.uint32, 13: np.uint64, 16: np.uint16}
_FLOAT_TYPES = {1, 10, 11, 16}
_TYPED_FIELD = {1: "float_data", 11: "double_data", 6: "int32_data", 7: "int64_data", 12: "uint64_data",
                13: "uint64_data", 2: "int32_data", 3: "int32_data", 4: "int32_data", 5: "int32_data",
                9: "int32_data", 10: "int32_data", 16: "int32_data"}


def _tensors(graph, where: str) -> Iterator[tuple[object, str]]:
    """Every TensorProto of ``graph`` and its subgraphs, with a description of where it is."""
    for t in graph.initializer:
        yield t, f"{where}initializer {t.name[:80]!r}"
    for sp in graph.sparse_initializer:
        yield sp.values, f"{where}sparse initializer {sp.values.name[:80]!r} (values)"
        yield sp.indices, f"{where}sparse initializer {sp.values.name[:80]!r} (indices)"
    for i, node in enumerate(graph.node):
        label = f"{where}node {i} ({node.op_type[:40]} {node.name[:80]!r})"
        for a in node.attribute:
            if a.HasField("t"):
                yield a.t, f"{label} attribute {a.name[:40]!r}"
            for j, t in enumerate(a.tensors):
                yield t, f"{label} attribute {a.name[:40]!r}[{j}]"
            if a.HasField("sparse_tensor"):
                yield a.sparse_tensor.values, f"{label} attribute {a.name[:40]!r} (sparse values)"
            if a.HasField("g"):
                yield from _tensors(a.g, f"{label} subgraph {a.name[:40]!r}: ")
            for j, g in enumerate(a.graphs):
                yield from _tensors(g, f"{label} subgraph {a.name[:40]!r}[{j}]: ")


def _outside(location: str) -> bool:
    if not location:
        return False
    posix, win = PurePosixPath(location.replace("\\", "/")), PureWindowsPath(location)
    return posix.is_absolute() or win.is_absolute() or bool(win.drive) or ".." in posix.parts


def _check_tensor(t, where: str, max_elements: int, problems: list[str]) -> int:
    """Problems of one tensor (appended); → its declared element count (0 if unusable)."""
    dims = list(t.dims)
    if any(d < 0 for d in dims):
        problems.append(f"{where}: negative dimension in dims {dims}")
        return 0
    n = math.prod(dims) if dims else 1
    if n > max_elements:
        problems.append(f"{where}: dims {dims} give {n} elements, more than the limit of {max_elements}")
        return 0
    external = t.data_location == 1 or len(t.external_data) > 0
    if external:
        loc = next((e.value for e in t.external_data if e.key == "location"), "")
        if _outside(loc):
            problems.append(f"{where}: external data location {loc[:200]!r} points outside the model's folder "
                            "(absolute path or '..'); external data is refused")
        else:
            problems.append(f"{where}: external data (location {loc[:200]!r}) is refused: the model must be "
                            "self-contained")
        return n
    dtype = _RAW_DTYPES.get(t.data_type)
    if t.raw_data:
        if dtype is None:
            problems.append(f"{where}: raw data of unsupported element type {t.data_type}")
            return n
        item = np.dtype(dtype).itemsize
        if len(t.raw_data) != n * item:
            problems.append(f"{where}: {len(t.raw_data)} bytes of raw data for dims {dims} ({n} elements of "
                            f"{item} bytes, expected {n * item})")
            return n
        values = np.frombuffer(t.raw_data, dtype=dtype)  # zero-copy view of the parsed bytes
    else:
        field = _TYPED_FIELD.get(t.data_type)
        if field is None:
            return n  # strings and other types: nothing numeric to check
        data = getattr(t, field)
        if len(data) not in (0, n):
            problems.append(f"{where}: {len(data)} values in {field} for dims {dims} ({n} elements)")
            return n
        if t.data_type in (1, 11) and len(data):
            values = np.asarray(data, dtype=np.float64)
        elif t.data_type == 10 and len(data):
            values = np.asarray(data, dtype=np.uint16).view(np.float16)
        elif t.data_type == 16 and len(data):
            values = np.asarray(data, dtype=np.uint16)
        else:
            return n
    if t.data_type in _FLOAT_TYPES:
        if t.data_type == 16:  # bfloat16: exponent bits all ones = NaN or Inf
            bad = int(np.count_nonzero((values.view(np.uint16) & 0x7F80) == 0x7F80))
        else:
            bad = int(np.count_nonzero(~np.isfinite(values)))
        if bad:
            problems.append(f"{where}: {bad} NaN or infinite value(s) among the weights")
    return n


class OnnxFileError(ValueError):
    """An ONNX file that cannot be used: unreadable, not a regular file, too large, malformed or unsafe.
    The message names the file and every problem found."""


class OnnxFileNotFoundError(OnnxFileError, FileNotFoundError):
    """The ONNX path does not exist (a ValueError like every refusal, and a FileNotFoundError)."""


def read_onnx_bytes(path: str | os.PathLike, max_bytes: int = DEFAULT_MAX_BYTES) -> bytes:
    """The bytes of the ONNX file ``path``, read once, at most ``max_bytes`` (checked with ``stat`` before
    reading and again while reading). Raises :class:`OnnxFileNotFoundError` for a missing path and
    :class:`OnnxFileError` for a directory, a special file (FIFO, device), an empty or too large file."""
    data, problem = _read(Path(path), max_bytes)
    if problem:
        if not Path(path).exists() and not Path(path).is_symlink():
            raise OnnxFileNotFoundError(f"ONNX model {str(path)!r} does not exist (expected a .onnx file)")
        raise OnnxFileError(f"refusing ONNX model {str(path)!r}: {problem}")
    return data


def _read(path: Path, max_bytes: int) -> tuple[bytes, str]:
    """(bytes, "") or (b"", the problem)."""
    try:
        st = path.stat()
    except OSError as exc:
        return b"", f"{path}: cannot be read ({exc.strerror or exc})"
    if not stat.S_ISREG(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        return b"", f"{path}: {kind}, expected an ONNX file"
    if st.st_size > max_bytes:
        return b"", f"{path}: {st.st_size} bytes, more than the limit of {max_bytes} bytes"
    if st.st_size == 0:
        return b"", f"{path}: empty file, not an ONNX model"
    try:
        # O_NONBLOCK: a file swapped for a FIFO after the stat cannot block the open
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                return b"", f"{path}: not a regular file, expected an ONNX file"
            data = fh.read(min(st.st_size, max_bytes) + 1)  # never a buffer larger than the file
    except OSError as exc:
        return b"", f"{path}: cannot be read ({exc.strerror or exc})"
    if len(data) > max_bytes:  # the file grew between stat and read
        return b"", f"{path}: more than the limit of {max_bytes} bytes"
    if len(data) != st.st_size:
        return b"", f"{path}: the file changed while it was read"
    return data, ""


def check_onnx_file(path: str | os.PathLike, max_bytes: int = DEFAULT_MAX_BYTES,
                    max_tensor_elements: int = DEFAULT_MAX_TENSOR_ELEMENTS,
                    max_total_elements: int = DEFAULT_MAX_TOTAL_ELEMENTS) -> list[str]:
    """The problems that make ``path`` unsafe to load (empty list: none). Never raises for a bad file."""
    data, problem = _read(Path(path), max_bytes)
    if problem:
        return [problem]
    return _parse(data, Path(path).name, max_tensor_elements, max_total_elements)[1]


def _parse(data: bytes, name: str, max_tensor_elements: int, max_total_elements: int
           ) -> tuple[object | None, list[str]]:
    """(the parsed model or None, problems) of the bytes of an ONNX file called ``name``."""
    import onnx
    from google.protobuf.message import DecodeError

    problems: list[str] = []
    model = onnx.ModelProto()
    try:
        model.ParseFromString(data)
    except (DecodeError, RecursionError, ValueError) as exc:
        return None, [f"{name}: not a readable ONNX model (malformed protobuf; {type(exc).__name__}: "
                      f"{str(exc)[:200]})"]
    if not model.HasField("graph"):
        return None, [f"{name}: the protobuf has no graph: not an ONNX model"]
    total = 0
    for t, where in _tensors(model.graph, ""):
        total += _check_tensor(t, f"{name}: {where}", max_tensor_elements, problems)
    if total > max_total_elements:
        problems.append(f"{name}: {total} tensor elements in all, more than the limit of {max_total_elements}")
    if len(problems) > 20:  # a hostile file can hold a million bad tensors: keep the message readable
        problems[20:] = [f"{name}: ... and {len(problems) - 20} more problems"]
    return model, problems


def parse_onnx_untrusted(data: bytes, name: str = "<in-memory model>",
                         max_tensor_elements: int = DEFAULT_MAX_TENSOR_ELEMENTS,
                         max_total_elements: int = DEFAULT_MAX_TOTAL_ELEMENTS, *,
                         max_bytes: int = DEFAULT_MAX_BYTES):
    """The ``onnx.ModelProto`` of the bytes ``data`` (an ONNX file called ``name``), after the checks of
    :func:`check_onnx_file`; :class:`OnnxFileError` listing every problem otherwise."""
    if len(data) > max_bytes:
        raise OnnxFileError(f"refusing ONNX model {name!r}: {len(data)} bytes, more than the limit of "
                            f"{max_bytes} bytes")
    model, problems = _parse(bytes(data), name, max_tensor_elements, max_total_elements)
    if problems or model is None:
        raise OnnxFileError(f"refusing ONNX model {name!r}: " + "; ".join(problems or ["unreadable"]))
    return model


def load_onnx_untrusted(path: str | os.PathLike, max_bytes: int = DEFAULT_MAX_BYTES,
                        max_tensor_elements: int = DEFAULT_MAX_TENSOR_ELEMENTS,
                        max_total_elements: int = DEFAULT_MAX_TOTAL_ELEMENTS):
    """The model in ``path`` as an ``onnx.ModelProto``, after :func:`check_onnx_file` found no problem.

    Raises :class:`OnnxFileNotFoundError` (a ``FileNotFoundError``) for a missing file,
    :class:`OnnxFileError` (a ``ValueError``) listing every problem otherwise. External data is never
    loaded (it is refused). The file is read once.
    """
    data = read_onnx_bytes(path, max_bytes)
    try:
        return parse_onnx_untrusted(data, Path(path).name, max_tensor_elements, max_total_elements,
                                    max_bytes=max_bytes)
    except OnnxFileError as exc:  # name the path as given, not only the file name
        raise OnnxFileError(str(exc).replace(repr(Path(path).name), repr(str(path)), 1)) from None


__all__ = ["check_onnx_file", "load_onnx_untrusted", "read_onnx_bytes", "parse_onnx_untrusted", "OnnxFileError",
           "OnnxFileNotFoundError", "DEFAULT_MAX_BYTES", "DEFAULT_MAX_TENSOR_ELEMENTS",
           "DEFAULT_MAX_TOTAL_ELEMENTS"]
