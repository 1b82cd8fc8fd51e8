"""The FMU hardening suite (CI size): call-sequence fuzzing of every FMU, FMI 2 and 3, in child processes;
structured corruption of serialized states; explicit deserialization refusals; a state written by one
process and continued by another. The long run is ``python benchmarks/fuzz_fmus.py --sequences 10000``."""

from __future__ import annotations

import ctypes
import json
import os
import random
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from harness.child import child_env
from harness.fixtures import MODELS, all_fmus
from optislip.cosim.fuzz import HEADER_BYTES, Runner, load_info, run_campaign

pytestmark = pytest.mark.slow  # call-sequence fuzzing and state corruption in child processes

ROOT = Path(__file__).resolve().parents[1]
CI_SEQUENCES = int(os.environ.get("OPTISLIP_FUZZ_SEQUENCES", "120"))
CASES = [(m, v) for v in (2, 3) for m in MODELS]


def _fmu(built_fmus, model, v) -> Path:
    return all_fmus(built_fmus, v)[model]


def _child(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout,
                          env=child_env())


@pytest.mark.parametrize("model,v", CASES)
def test_call_sequence_fuzzing(built_fmus, model, v):
    res = run_campaign(_fmu(built_fmus, model, v), range(0, CI_SEQUENCES), calls=60, chunk=CI_SEQUENCES)
    report = "\n".join(f"seed {c['seed']} (returncode {c['returncode']}):\n{c['sequence'][-3000:]}"
                       for c in res.crashes + res.hangs)
    assert not res.crashes, f"{len(res.crashes)} crashing sequence(s):\n{report}"
    assert not res.hangs, f"{len(res.hangs)} hanging sequence(s):\n{report}"
    assert not res.violations, res.violations[:10]
    # the sequences reach deep: many calls succeed, many are refused
    assert res.sequences == CI_SEQUENCES and res.calls >= 60 * CI_SEQUENCES
    assert res.statuses.get("0", 0) > 20 * CI_SEQUENCES and res.statuses.get("3", 0) > 5 * CI_SEQUENCES


def test_the_fuzzer_catches_and_reports_a_crash(tmp_path):
    """A copy of the runway model that writes through NULL on a step of 0.1 s or more: the campaign finds it
    and names the crashing sequence."""
    from optislip.cosim.build import build_fmu

    src = ROOT / "fmu_sources" / "runway"
    model = tmp_path / "runway"
    shutil.copytree(src, model)
    c = (model / "model.c").read_text()
    marker = "ModelStatus model_do_step(ModelInstance *inst, double t, double h) {"
    assert marker in c
    (model / "model.c").write_text(c.replace(marker, marker + "\n    if (h >= 0.1) *(volatile int *)0 = 1;"))
    fmu = build_fmu(model, tmp_path / "crashy.fmu", 2)
    res = run_campaign(fmu, range(0, 20), calls=60, chunk=20)
    assert res.crashes, "the planted crash was not found"
    first = res.crashes[0]
    assert first["returncode"] not in (0, None)
    last_step = [line for line in first["sequence"].splitlines() if "'do_step'" in line or "'drive'" in line][-1]
    assert "'drive'" not in last_step and float(last_step.rstrip(")").split(",")[-1]) >= 0.1, last_step
    assert res.sequences == 20 and len(res.crashes) < 20  # the crash-free sequences were counted too


@pytest.mark.parametrize("model,v", CASES)
def test_corrupted_state_fields_never_crash(built_fmus, model, v):
    """Every small-integer field (indices, counters) and a sample of the others set to extreme values in a
    serialized state: deserialize + set + simulate must refuse it or run on, never access out of bounds."""
    p = _child("optislip.cosim.state_corruption", str(_fmu(built_fmus, model, v)), "--stride", "64")
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["cases"] > 10
    assert out["crashes"] == [], (
        f"{model} (FMI {v}): restoring a state with a corrupted field crashed the process "
        f"(offset in the {out['state_bytes']}-byte state, value, signal): {out['crashes']}")


def _serialized(r: Runner) -> bytes:
    for op in (("instantiate", 0, "ok", False), ("enter_init", 0, 0.0, False, 0.0), ("exit_init", 0),
               ("drive", 0, 20, 1), ("get_state", 0, False), ("serialize", 0, 0, "ok")):
        r.do(op)
    assert r.blob is not None
    return r.blob


def _deserialize(r: Runner, data: bytes) -> int:
    buf = (ctypes.c_ubyte * max(1, len(data))).from_buffer_copy(data or b"\0")
    ptr = ctypes.c_void_p()
    st = r.call("deser", r.slots[0], buf, len(data), ctypes.byref(ptr))
    if ptr.value:
        r.call("frees", r.slots[0], ctypes.byref(ptr))
    return st


@pytest.mark.parametrize("v", [2, 3])
def test_deserialize_refuses_bad_bytes(built_fmus, v):
    fmus = all_fmus(built_fmus, v)
    rng = random.Random(1)
    blobs = {}
    for model in MODELS:
        r = Runner(load_info(fmus[model]))
        good = _serialized(r)
        blobs[model] = good
        assert _deserialize(r, good) == 0
        bad = {
            "empty": b"",
            "truncated by one byte": good[:-1],
            "truncated to the header": good[:HEADER_BYTES],
            "one extra byte": good + b"\0",
            "random bytes": bytes(rng.randrange(256) for _ in range(len(good))),
            "zeros": bytes(len(good)),
            "wrong magic": b"XXXX" + good[4:],
            "wrong version": good[:4] + struct.pack("<I", 99) + good[8:],
            "wrong size field": good[:8] + struct.pack("<I", len(good) + 8) + good[12:],
            "invalid call state": good[:16] + struct.pack("<I", 0x3) + good[20:],
        }
        for what, data in bad.items():
            assert _deserialize(r, data) == 3, f"{model} FMI {v}: {what} accepted"
        r.cleanup()
    # a state of one model is refused by another (the model hash in the header)
    r = Runner(load_info(fmus["runway"]))
    _serialized(r)
    for model, blob in blobs.items():
        if model != "runway" and len(blob) == len(r.blob):
            assert _deserialize(r, blob) == 3, f"runway accepted a {model} state"
    other = blobs["quarter_car"][:len(r.blob)]
    assert _deserialize(r, other) == 3
    r.cleanup()


@pytest.mark.parametrize("model,v", CASES)
def test_state_restored_in_another_process_continues_bit_identically(built_fmus, tmp_path, model, v):
    fmu = str(_fmu(built_fmus, model, v))
    state, a, b = tmp_path / "state.bin", tmp_path / "a.json", tmp_path / "b.json"
    p = _child("harness.state_transfer", "write", fmu, str(state), str(a))
    assert p.returncode == 0, p.stderr[-2000:]
    p = _child("harness.state_transfer", "continue", fmu, str(state), str(b))
    assert p.returncode == 0, p.stderr[-2000:]
    rows_a, rows_b = json.loads(a.read_text()), json.loads(b.read_text())
    assert len(rows_a) == 200 and len({tuple(r) for r in rows_a}) > 1  # the outputs move
    assert rows_a == rows_b
