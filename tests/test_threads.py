"""Two FMU instances driven from two threads at once give the same results as sequential runs: no shared
mutable globals in the FMUs (ctypes releases the GIL during every FMI call, so the C code really runs
concurrently on the two cores)."""

from __future__ import annotations

import ctypes
import random
import threading

import numpy as np
import pytest

from optislip.cosim.master import Master
from optislip.cosim.scenarios import paper_scenario
from optislip.cosim.system import braking_system
from harness.fixtures import MODELS, all_fmus
from optislip.cosim.fuzz import Runner, load_info, plausible_inputs

STEPS = 3000


def drive_and_record(info, seed: int, barrier: threading.Barrier | None) -> np.ndarray:
    """One instance: 3000 steps of seeded plausible inputs; every Float64 variable recorded after each step."""
    r = Runner(info)
    for op in (("instantiate", 0, "ok", False), ("enter_init", 0, 0.0, False, 0.0), ("exit_init", 0)):
        r.do(op)
    inst = r.slots[0]
    rng = random.Random(seed)
    nin = len(info.real_inputs)
    vr_in = (ctypes.c_uint32 * max(1, nin))(*info.real_inputs)
    vr_out = (ctypes.c_uint32 * len(info.reals))(*info.reals)
    out = (ctypes.c_double * len(info.reals))()
    base, scale = plausible_inputs(info, rng, 10.0, 80.0)
    rows = np.empty((STEPS, len(info.reals)))
    extra_in = (nin,) if r.v3 else ()
    extra_out = (len(info.reals),) if r.v3 else ()
    if barrier is not None:
        barrier.wait()
    for k in range(STEPS):
        if nin:
            vals = (ctypes.c_double * nin)(*[b * (1 - 1e-4 * k) + sc * rng.random() for b, sc in zip(base, scale)])
            assert r.call("setr", inst, vr_in, nin, vals, *extra_in) <= 1
        r.do(("do_step", 0, r.clock[0], 1e-3))
        assert r.last is not None and r.last <= 1, f"doStep status {r.last} at step {k}"
        assert r.call("getr", inst, vr_out, len(info.reals), out, *extra_out) <= 1
        rows[k] = out[:]
    r.cleanup()
    return rows


@pytest.mark.parametrize("v", [2, 3])
@pytest.mark.parametrize("model", MODELS)
def test_two_instances_in_two_threads_equal_sequential_runs(built_fmus, model, v):
    info = load_info(all_fmus(built_fmus, v)[model])
    seq = [drive_and_record(info, seed, None) for seed in (1, 2)]
    assert not np.array_equal(seq[0], seq[1], equal_nan=True)  # different inputs, different runs
    results: dict[int, np.ndarray] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(2)

    def work(seed: int) -> None:
        try:
            results[seed] = drive_and_record(info, seed, barrier)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(seed,)) for seed in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    for seed, ref in zip((1, 2), seq):
        np.testing.assert_array_equal(results[seed], ref)


@pytest.mark.parametrize("v", [2, 3])
def test_two_closed_loops_in_two_threads_equal_sequential_runs(built_fmus, v):
    fmus = all_fmus(built_fmus, v)
    systems = [braking_system(paper_scenario("D-S-D"), controller="smc", estimator="rls", fmus=fmus),
               braking_system(paper_scenario("W-D-S"), controller="pi", estimator="mlp", fmus=fmus)]
    seq = [Master(s).run() for s in systems]
    out: dict[int, object] = {}
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            out[i] = Master(systems[i]).run()
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors
    for i, ref in enumerate(seq):
        got = out[i]
        assert got.steps == ref.steps > 1000
        for name, values in ref.signals.items():
            np.testing.assert_array_equal(got.signals[name], values, err_msg=name)
