"""Memory checking: every FMU through a full closed-loop run under valgrind memcheck, driven by a small C
master (tests/harness/cloop.c: dlopen, FMI 2 or 3, Jacobi) — zero errors, zero bytes definitely lost.

The loop is the braking system (plant, runway, SMC controller, RLS estimator feeding the set-point) plus
the MLP estimator FMU fed the same measurements, so all five models run in one process. Besides stepping,
the C master exercises every instance's state paths mid-run (get, serialize, a refused truncated
deserialize, deserialize, set, free) and, at the end, terminate, reset, re-initialisation and free.
The same plan without valgrind must reproduce our master's Jacobi run bit for bit (the state round trip
at step 1000 restores exactly).
"""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from optislip.cosim.master import Master
from harness.cloop import build_cloop, five_fmu_system, parse_output, write_plan
from harness.fixtures import all_fmus

pytestmark = pytest.mark.valgrind


@pytest.fixture(scope="module")
def cloop(tmp_path_factory):
    return build_cloop(tmp_path_factory.mktemp("cloop"))


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_c_master_reproduces_our_jacobi_run(built_fmus, cloop, tmp_path, fmi_version):
    system = five_fmu_system(all_fmus(built_fmus, fmi_version))
    plan = write_plan(system, tmp_path)
    p = subprocess.run([str(cloop), str(plan)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "truncated state accepted" not in p.stderr
    steps, finals = parse_output(p.stdout)
    ours = Master(system, jacobi_init_passes=1).run()
    assert steps == ours.steps > 5000
    # the plant's state outputs at the stop point (no direct feedthrough: the C master reads them after its
    # last input transfer, ours before it; fed-through outputs would differ by that order only)
    from fmpy import read_model_description

    vrs = {v.name: v.valueReference for v in read_model_description(str(system.component("plant").fmu)).modelVariables}
    plant = [c.name for c in system.components].index("plant")
    for var in ("x", "v", "slip", "v_meas", "omega_meas"):
        assert finals[(plant, vrs[var])] == ours.signals[f"plant.{var}"][-1], var


@pytest.mark.skipif(shutil.which("valgrind") is None, reason="valgrind not installed")
@pytest.mark.parametrize("fmi_version", [2, 3])
def test_valgrind_memcheck_full_closed_loop(built_fmus, cloop, tmp_path, fmi_version):
    system = five_fmu_system(all_fmus(built_fmus, fmi_version))
    plan = write_plan(system, tmp_path)
    p = subprocess.run(["valgrind", "--tool=memcheck", "--leak-check=full", "--show-leak-kinds=definite",
                        "--errors-for-leak-kinds=definite", "--error-exitcode=99",
                        str(cloop), str(plan)], capture_output=True, text=True, timeout=300)
    report = p.stderr
    assert p.returncode == 0, report[-4000:]
    m = re.search(r"ERROR SUMMARY: (\d+) errors", report)
    assert m and int(m.group(1)) == 0, report[-4000:]
    lost = re.search(r"definitely lost: ([\d,]+) bytes", report)
    assert lost is None or lost.group(1) == "0", report[-4000:]
    assert "All heap blocks were freed" in report or lost is not None
    steps, _ = parse_output(p.stdout)
    assert steps > 5000  # the whole braking, not a stub
