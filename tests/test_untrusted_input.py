"""Untrusted input: ONNX files handed to the exporter (estimator/onnx_guard.py), FMU and SSP archives opened
by our master (no entry may escape the extraction folder), and the campaign's local Dask cluster (loopback
only)."""

from __future__ import annotations

import ipaddress
import os
import stat
import subprocess
import sys
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from optislip.estimator.onnx_guard import check_onnx_file, load_onnx_untrusted
from harness.tiny_mlp import tiny_mlp_onnx



# --------------------------------------------------------------------------------------------------------
# ONNX


def _model(inits, nodes=None) -> onnx.ModelProto:
    nodes = nodes or [helper.make_node("Gemm", ["x", inits[0].name], ["y"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1])], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _save(model: onnx.ModelProto, path: Path) -> Path:
    path.write_bytes(model.SerializeToString())
    return path


def _external(name: str, location: str, dims=(4, 1)) -> TensorProto:
    t = TensorProto()
    t.name, t.data_type = name, TensorProto.FLOAT
    t.dims.extend(dims)
    t.data_location = TensorProto.EXTERNAL
    for k, v in (("location", location), ("offset", "0"), ("length", str(4 * int(np.prod(dims))))):
        e = t.external_data.add()
        e.key, e.value = k, v
    return t


def test_a_sound_model_passes_and_loads(tmp_path):
    path = tiny_mlp_onnx(tmp_path / "ok.onnx")
    assert check_onnx_file(path) == []
    model = load_onnx_untrusted(path)
    assert [n.op_type for n in model.graph.node] == ["Gemm", "Relu", "Gemm", "Sigmoid", "Mul"]


def _refuses_without_opening(tmp_path: Path, location: str, fifo: Path, expect: str) -> None:
    """The guard must answer without opening ``fifo`` (opening a FIFO for reading blocks: a timeout)."""
    os.mkfifo(fifo)
    model_dir = tmp_path / "model"
    model_dir.mkdir(exist_ok=True)
    path = _save(_model([_external("w", location)]), model_dir / "m.onnx")
    code = ("import sys; from optislip.estimator.onnx_guard import check_onnx_file; "
            f"p = check_onnx_file({str(path)!r}); print(p); sys.exit(0 if p else 1)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert expect in proc.stdout, proc.stdout


def test_external_data_outside_the_folder_is_refused_without_reading_it(tmp_path):
    _refuses_without_opening(tmp_path, "../secret.bin", tmp_path / "secret.bin", "points outside the model's folder")


def test_external_data_at_an_absolute_path_is_refused_without_reading_it(tmp_path):
    fifo = tmp_path / "abs.bin"
    _refuses_without_opening(tmp_path, str(fifo), fifo, "points outside the model's folder")


def test_any_external_data_is_refused(tmp_path):
    (tmp_path / "weights.bin").write_bytes(np.zeros(4, np.float32).tobytes())
    path = _save(_model([_external("w", "weights.bin")]), tmp_path / "m.onnx")
    problems = check_onnx_file(path)
    assert len(problems) == 1 and "external data" in problems[0] and "'w'" in problems[0]
    with pytest.raises(ValueError, match="refusing ONNX model .*external data"):
        load_onnx_untrusted(path)


@pytest.mark.parametrize("dims", [(100000, 100000, 100000), (2**40, 2**40), (2**62,), (4, -1)])
def test_absurd_tensor_sizes_are_refused_before_allocation(tmp_path, dims):
    t = TensorProto()
    t.name, t.data_type = "w", TensorProto.FLOAT
    t.dims.extend(dims)
    path = _save(_model([t]), tmp_path / "huge.onnx")
    tracemalloc.start()
    try:
        problems = check_onnx_file(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert problems and ("elements, more than the limit" in problems[0] or "negative dimension" in problems[0])
    assert str(list(dims)) in problems[0]
    assert peak < 8 * 1024 * 1024  # nothing of the declared size was allocated


def test_tensor_element_limit_is_a_parameter(tmp_path):
    path = tiny_mlp_onnx(tmp_path / "ok.onnx", pairs=4, hidden=8)
    assert check_onnx_file(path, max_tensor_elements=64) == []      # w1 is 8 x 8 = 64 elements
    problems = check_onnx_file(path, max_tensor_elements=63)
    assert any("'w1'" in p and "64 elements" in p for p in problems)


def test_raw_data_that_disagrees_with_the_dims_is_refused(tmp_path):
    t = numpy_helper.from_array(np.ones((4, 1), np.float32), "w")
    t.raw_data = t.raw_data[:-4]
    problems = check_onnx_file(_save(_model([t]), tmp_path / "m.onnx"))
    assert problems and "12 bytes of raw data for dims [4, 1]" in problems[0]


@pytest.mark.parametrize("data", [b"", b"\x00" * 3, os.urandom(4096), b"\x0a\xff\xff\xff\xff\x0f" + b"x" * 10])
def test_malformed_protobuf_is_refused(tmp_path, data):
    path = tmp_path / "bad.onnx"
    path.write_bytes(data)
    problems = check_onnx_file(path)
    assert problems and ("malformed" in problems[0] or "empty" in problems[0] or "no graph" in problems[0])
    with pytest.raises(ValueError):
        load_onnx_untrusted(path)


def test_truncated_model_is_refused(tmp_path):
    good = tiny_mlp_onnx(tmp_path / "ok.onnx").read_bytes()
    path = tmp_path / "cut.onnx"
    path.write_bytes(good[: len(good) // 2])
    assert check_onnx_file(path)


def test_oversized_file_is_refused_before_reading(tmp_path):
    path = tiny_mlp_onnx(tmp_path / "ok.onnx")
    size = path.stat().st_size
    problems = check_onnx_file(path, max_bytes=size - 1)
    assert problems == [f"{path}: {size} bytes, more than the limit of {size - 1} bytes"]


@pytest.mark.parametrize("where", ["raw", "float_data", "double", "constant", "subgraph"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_infinite_weights_are_refused(tmp_path, where, bad):
    w = np.ones((4, 1), np.float32)
    w[2, 0] = bad
    if where == "raw":
        model = _model([numpy_helper.from_array(w, "w")])
    elif where == "float_data":
        model = _model([helper.make_tensor("w", TensorProto.FLOAT, [4, 1], w.ravel().tolist())])
    elif where == "double":
        model = _model([helper.make_tensor("w", TensorProto.DOUBLE, [4, 1], w.astype(np.float64).ravel().tolist())])
    elif where == "constant":
        const = helper.make_node("Constant", [], ["w"], value=numpy_helper.from_array(w, "wc"))
        model = _model([], nodes=[const, helper.make_node("Gemm", ["x", "w"], ["y"])])
    else:
        inner = helper.make_graph([helper.make_node("Constant", [], ["z"], value=numpy_helper.from_array(w, "wz"))],
                                  "then", [], [helper.make_tensor_value_info("z", TensorProto.FLOAT, [4, 1])])
        cond = helper.make_node("If", ["c"], ["w"], then_branch=inner, else_branch=inner)
        model = _model([numpy_helper.from_array(np.array(True), "c")],
                       nodes=[cond, helper.make_node("Gemm", ["x", "w"], ["y"])])
    problems = check_onnx_file(_save(model, tmp_path / "nan.onnx"))
    expected = 2 if where == "subgraph" else 1  # the If's then and else branches both hold the tensor
    assert len(problems) == expected and all("1 NaN or infinite value" in p for p in problems), problems


def test_export_refuses_untrusted_models_and_writes_nothing(tmp_path):
    from optislip.cosim.export import export_estimator_fmu

    cases = {
        "external": _model([_external("w", "../w.bin", dims=(8, 1))]),
        "nan": _model([numpy_helper.from_array(np.full((8, 1), np.nan, np.float32), "w")]),
    }
    for name, model in cases.items():
        path = _save(model, tmp_path / f"{name}.onnx")
        out = tmp_path / f"{name}.fmu"
        with pytest.raises(ValueError, match="refusing ONNX model"):
            export_estimator_fmu(path, out, 2, log=None)
        assert not out.exists()
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(os.urandom(1000))
    with pytest.raises(ValueError, match="refusing ONNX model|malformed"):
        export_estimator_fmu(junk, tmp_path / "junk.fmu", 2, log=None)


# --------------------------------------------------------------------------------------------------------
# FMU and SSP archives


def _evil_zip(path: Path, base: Path, entry: str, *, symlink: bool = False) -> Path:
    with zipfile.ZipFile(base) as zin, zipfile.ZipFile(path, "w") as zout:
        for info in zin.infolist():
            zout.writestr(info, zin.read(info.filename))
        zi = zipfile.ZipInfo(entry)
        if symlink:
            zi.external_attr = (stat.S_IFLNK | 0o777) << 16
            zout.writestr(zi, "/etc/passwd")
        else:
            zout.writestr(zi, b"pwned")
    return path


EVIL = ["../../escaped.txt", "/tmp/optislip-escaped-abs.txt", "resources/../../escaped2.txt", "C:/escaped.txt",
        "..\\..\\escaped3.txt"]


@pytest.mark.parametrize("entry", EVIL + ["link"])
def test_fmu_archives_with_escaping_entries_are_refused(built_fmus, tmp_path, entry):
    from optislip.cosim.master import UnsafeArchiveError, load_fmu

    base = built_fmus[("runway", 2)]
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    evil = _evil_zip(work / "evil.fmu", base, entry if entry != "link" else "resources/link", symlink=entry == "link")
    before = set(tmp_path.rglob("*"))
    with pytest.raises(UnsafeArchiveError, match="refused entry"):
        load_fmu(evil)
    assert set(tmp_path.rglob("*")) == before
    assert not Path("/tmp/optislip-escaped-abs.txt").exists()


@pytest.mark.parametrize("entry", EVIL)
def test_ssp_archives_with_escaping_entries_are_refused(built_fmus, tmp_path, entry):
    from optislip.cosim.master import UnsafeArchiveError
    from optislip.cosim.ssp import read_ssp, write_ssp

    fmus = {n: p for (n, v), p in built_fmus.items() if v == 2}
    good = write_ssp("D", estimator="oracle", out_path=tmp_path / "g.ssp", fmus=fmus, log=None)
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    evil = _evil_zip(work / "evil.ssp", good, entry)
    before = set(tmp_path.rglob("*"))
    with pytest.raises(UnsafeArchiveError, match="refused entry"):
        read_ssp(evil)
    from optislip import cosim

    with pytest.raises(UnsafeArchiveError):
        cosim.simulate(evil)
    assert set(tmp_path.rglob("*")) == before
    assert not Path("/tmp/optislip-escaped-abs.txt").exists()


# --------------------------------------------------------------------------------------------------------
# Dask


@pytest.mark.cluster
def test_local_dask_cluster_listens_on_loopback_only():
    pytest.importorskip("distributed")
    psutil = pytest.importorskip("psutil")
    from optislip.cosim.campaign import local_cluster

    me = psutil.Process()

    def listening() -> set[tuple[int, str, int]]:
        procs = [me] + me.children(recursive=True)
        out = set()
        for p in procs:
            try:
                conns = p.net_connections(kind="inet")
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            out |= {(p.pid, c.laddr.ip, c.laddr.port) for c in conns if c.status == psutil.CONN_LISTEN}
        return out

    before = listening()
    cluster = local_cluster(2)
    try:
        from distributed import Client

        with Client(cluster) as client:
            assert client.submit(sum, [1, 2]).result(timeout=60) == 3
            new = listening() - before
            workers = {p.pid for p in me.children(recursive=True)}
            assert new, "the cluster opened no listening socket?"
            assert any(pid in workers for pid, _, _ in new), "no worker process listens (expected its server)"
            for pid, ip, port in new:
                assert ipaddress.ip_address(ip).is_loopback, f"process {pid} listens on {ip}:{port}"
    finally:
        cluster.close()
