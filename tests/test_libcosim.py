"""The closed-loop system in libcosim (Open Simulation Platform, C++, via libcosimpy), software nobody here
wrote, from our SSP package unchanged, against our master in Jacobi mode (libcosim's fixed-step algorithm).

How the schemes are matched (docs/interoperability.md): libcosim's fixed-step algorithm steps every slave
from t_k, then copies every connected output to its input (used from t_{k+1}); our ``jacobi`` coupling does
the same. At t_0 libcosim runs its initial-value iterations in initialization mode (where our FMUs return stored
values), then exits initialization and transfers outputs once. Our master's Jacobi start is matched with
``jacobi_init_passes=1`` (one output→input transfer after initialisation) and with consistent input start
values (each connected input starts at its source's initialization-mode value, so libcosim's iterations
change nothing). libcosim's time is integer
nanoseconds (1 ms = 1 000 000 ns). With that the signals agree to round-off: the tolerance below is
1e-9 relative to each signal's range (the observed difference is ~1e-13 relative).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libcosimpy")

pytestmark = pytest.mark.libcosim

from optislip.cosim.master import Master  # noqa: E402
from optislip.cosim.scenarios import paper_scenario  # noqa: E402
from optislip.cosim.ssp import read_ssp, system_to_ssp, write_ssp  # noqa: E402
from optislip.cosim.system import braking_system  # noqa: E402
from optislip.cosim.libcosim import run_libcosim, to_ns, with_consistent_inputs  # noqa: E402

REL_TOL = 1e-9


def _fmus(built_fmus) -> dict[str, Path]:
    return {n: p for (n, v), p in built_fmus.items() if v == 2}


@pytest.mark.parametrize("scenario,controller,estimator", [
    ("D-W-S", "smc", "rls"),   # the full four-FMU closed loop with surface switches
    ("S-D-W", "pi", "oracle"),
    ("W", "smc", "mlp"),       # the MLP estimator FMU (needs the shipped model)
])
def test_libcosim_matches_our_jacobi_master(built_fmus, tmp_path, scenario, controller, estimator):
    fmus = _fmus(built_fmus)
    if estimator == "mlp" and "slip_estimator" not in fmus:
        pytest.skip("slip_estimator FMU not built (models/slip_mlp.onnx missing)")
    system = with_consistent_inputs(braking_system(paper_scenario(scenario), controller=controller,
                                                   estimator=estimator, fmus=fmus, coupling="jacobi"))
    ssp = system_to_ssp(system, tmp_path / "sys.ssp")
    system = read_ssp(ssp)
    assert system.coupling == "jacobi"
    ours = Master(system, jacobi_init_passes=1).run()
    assert ours.stopped
    n = ours.steps
    inputs = {".".join(c.target) for c in system.connections}
    reals = sorted(s for s in ours.signals if s != "plant.stopped")
    assert len(reals) >= len(system.connections) >= 8
    t_ns, theirs, _ = run_libcosim(ssp, n, reals)
    np.testing.assert_array_equal(t_ns, np.arange(n + 1) * to_ns(system.step))
    for s in reals:
        a, b = ours.signals[s], theirs[s]
        if s in inputs:
            # libcosim observes an input as the value held over the step just taken ([t_k-1, t_k]); ours
            # records the value set at t_k for [t_k, t_k+1]
            a, b = a[:-1], b[1:]
        scale = max(1.0, float(np.max(np.abs(a))))
        dev = float(np.max(np.abs(a - b)))
        assert dev <= REL_TOL * scale, f"{s}: max |ours - libcosim| = {dev:.3g} (scale {scale:.3g})"
    # the comparison is not vacuous: the loop brakes to a stop through the surface switches
    v = ours.signals["plant.v"]
    assert v[0] == paper_scenario(scenario).v0 and v[-1] < 1.0
    assert len(set(ours.signals["plant.c1"])) == len(set(scenario.split("-")))


def test_libcosim_runs_the_written_package_unchanged(built_fmus, tmp_path):
    """``write_ssp`` output as is (default start values): libcosim's initial iterations in initialization
    mode start the loop from slightly different inputs at t = 0; the stopping distance still agrees."""
    fmus = _fmus(built_fmus)
    ssp = write_ssp("D-W-S", controller="smc", estimator="rls", out_path=tmp_path / "p.ssp", fmus=fmus,
                    coupling="jacobi", log=None)
    ours = Master(read_ssp(ssp), jacobi_init_passes=1).run()
    _, theirs, _ = run_libcosim(ssp, ours.steps + 500, ["plant.x", "plant.v"])
    k = int(np.argmax(theirs["plant.v"] < paper_scenario("D-W-S").stop_speed))
    assert k > 0
    assert abs(k - ours.steps) <= 5
    assert abs(theirs["plant.x"][k] - ours.signals["plant.x"][-1]) <= 1e-3 * ours.signals["plant.x"][-1]


def test_libcosim_differs_from_gauss_seidel_by_the_coupling_only(built_fmus, tmp_path):
    """Our Gauss-Seidel run is a different scheme: close to libcosim (same physics) but not equal."""
    fmus = _fmus(built_fmus)
    ssp = write_ssp("D", controller="smc", estimator="oracle", out_path=tmp_path / "d.ssp", fmus=fmus, log=None)
    gs = Master(read_ssp(ssp)).run()
    _, theirs, _ = run_libcosim(ssp, gs.steps, ["plant.x", "plant.v"])
    dx = abs(gs.signals["plant.x"][-1] - theirs["plant.x"][-1])
    assert 0 < dx < 0.01 * gs.signals["plant.x"][-1]  # a one-step input delay changes the distance a little
