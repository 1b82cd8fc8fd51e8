"""One simulated scenario: run a braking system (or an SSP package), score it, write its outputs.

``simulate(scenario, controller=, estimator=, fmi_version=, out_dir=, log=)`` runs one scenario and
returns a ``Simulation`` (``.metrics`` a JSON-able dict, ``.t`` and ``.signals`` the time series).
Heavy imports are made inside the functions, so that importing this module stays light.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from optislip.common import components as registry
from optislip.common.atomic import atomic_path

if TYPE_CHECKING:  # pragma: no cover
    from optislip.cosim.master import RunResult
    from optislip.cosim.scenarios import Scenario
    from optislip.cosim.system import System

__all__ = ["simulate", "simulate_ssp", "run_and_score", "Simulation"]

#: Real outputs recorded besides the connected ones (free: same get call as the connected outputs).
DEFAULT_RECORD: tuple[str, ...] = registry.default_record()  # the registries, common/components.py
ESTIMATOR_RECORD: tuple[str, ...] = tuple(
    f"estimator.{v}" for v in registry.ESTIMATORS[registry.DEFAULT_ESTIMATOR].record)


@dataclass
class Simulation:
    """One simulated scenario: ``metrics`` (JSON-able), the run's time series, and the oracle run if made."""

    scenario: "Scenario"
    system: "System"
    metrics: dict[str, Any]
    run: "RunResult"
    oracle_run: "RunResult | None" = None
    files: list[Path] = field(default_factory=list)

    @property
    def t(self) -> Any:
        """Communication points (s)."""
        return self.run.t

    @property
    def signals(self) -> dict[str, Any]:
        """Recorded signals ``'instance.variable'`` → array (one value per communication point)."""
        return self.run.signals


def _record_for(system: "System", extra: Sequence[str] = ()) -> list[str]:
    names = {c.name for c in system.components}
    out = [s for s in DEFAULT_RECORD if s.split(".")[0] in names]
    if "estimator" in names:
        out += list(ESTIMATOR_RECORD)
    out += [s for s in extra if s not in out]
    return out


def _optional_record(system: "System", record: list[str]) -> list[str]:
    """Keep only the recorded names the FMUs have (a drop-in estimator may lack slip_meas, ...)."""
    from optislip.cosim.master import load_fmu

    have: dict[str, set[str]] = {}
    for comp in system.components:
        _, md = load_fmu(comp.fmu)
        have[comp.name] = {v.name for v in md.modelVariables}
    return [s for s in record if s.split(".", 1)[1] in have.get(s.split(".", 1)[0], set())]


def simulate(
    scenario: "str | Path | Scenario",
    *,
    controller: str = "smc",
    estimator: str | Path = "mlp",
    fmi_version: int = 2,
    out_dir: str | Path | None = None,
    log: Callable[[str], None] | None = None,
    coupling: str | None = None,
    oracle: bool = True,
    fmus: Mapping[str, Path] | None = None,
    cache_dir: Path | None = None,
    record: Sequence[str] = (),
    controller_params: Mapping[str, Any] | None = None,
    estimator_params: Mapping[str, Any] | None = None,
    fixed_duration: bool = False,
) -> Simulation:
    """Run one scenario with our master and return its metrics and time series.

    ``scenario``: a built-in name (``D``, ``D-S-D``, ... see ``cosim.scenarios``), a TOML file, a
    ``Scenario``, or an SSP package (``.ssp`` from ``cosim.ssp.write_ssp``: its system, controller,
    estimator and FMI version are used; ``controller``, ``estimator``, ``fmi_version`` are then ignored). ``controller``: ``none`` (open loop), ``pi`` or ``smc``. ``estimator``: ``mlp``, ``rls``,
    ``oracle`` (set-point = the plant's slip_opt_true) or the path of an estimator FMU (drop-in).
    ``fmi_version``: 2 or 3 (the project's FMUs are built on first use, cached). ``oracle``: also run the
    same system with the oracle set-point for ``oracle_distance_m`` (for open loop: the SMC closed loop,
    see ``cosim.metrics``). ``out_dir``: write ``<scenario>_<controller>_<estimator>.csv`` (time series)
    and ``.png`` (plot) there; created only once the run succeeded. ``coupling``: ``gauss-seidel``
    (default) or ``jacobi``. ``fixed_duration``: accept a run that reaches ``t_max`` without stopping
    (metrics ``stopped`` false, distance and time null); by default that raises
    ``cosim.master.RunNotStoppedError`` (docs/contracts.md: a scenario run must stop). Returns a
    ``Simulation`` whose ``metrics`` hold at least scenario, controller, estimator, rmse_slip_opt,
    stopping_distance_m, braking_time_s, oracle_distance_m, limit_distance_m.
    """
    from optislip.cosim.scenarios import load_scenario
    from optislip.cosim.ssp import is_ssp
    from optislip.cosim.system import braking_system

    if is_ssp(scenario):  # an SSP package defines its own system (controller, estimator, FMI version)
        return simulate_ssp(scenario, out_dir=out_dir, log=log, oracle=oracle, record=record, coupling=coupling,
                            fixed_duration=fixed_duration)
    coupling = coupling or "gauss-seidel"
    sc = load_scenario(scenario)  # validates before anything is built, run or written
    est_label = str(estimator) if str(estimator) in ("mlp", "rls", "oracle") else Path(estimator).name
    system = braking_system(sc, controller=controller, estimator=estimator, fmi_version=fmi_version, fmus=fmus,
                            coupling=coupling, controller_params=controller_params,
                            estimator_params=estimator_params, cache_dir=cache_dir, log=log)
    if log:
        log(f"simulating {sc.name}: controller {controller}, estimator {est_label}, {_fmi_label(system)}, "
            f"Tb = {sc.brake_torque_request(controller):.1f} N m, step {sc.step:g} s")
    return run_and_score(system, sc, controller=controller, estimator_label=est_label, fmi_version=fmi_version,
                         record=record, oracle=oracle, controller_params=controller_params, cache_dir=cache_dir,
                         out_dir=out_dir, log=log, fixed_duration=fixed_duration)


def _fmi_label(system: "System") -> str:
    """The FMI version(s) of the run's FMUs as read from the FMUs themselves ("FMI 2", or "FMI 2 (estimator
    FMI 3)" when a drop-in differs): the --fmi option only chooses the project's own FMUs."""
    from optislip.cosim.master import load_fmu

    versions = {c.name: str(load_fmu(c.fmu)[1].fmiVersion).split(".")[0] for c in system.components}
    common = max(set(versions.values()), key=list(versions.values()).count)
    others = ", ".join(f"{name} FMI {v}" for name, v in versions.items() if v != common)
    return f"FMI {common}" + (f" ({others})" if others else "")


def simulate_ssp(path: str | Path, *, out_dir: str | Path | None = None, log: Callable[[str], None] | None = None,
                 oracle: bool = True, record: Any = (), coupling: str | None = None,
                 fixed_duration: bool = False) -> Any:
    """Run an SSP package written by :func:`write_ssp` with our master → ``cosim.Simulation``.

    The system (FMUs, start values, connections, step, coupling) is the package's; the scenario, the
    controller and the estimator label come from its ``org.optislip`` annotation, so the metrics are the
    same as ``cosim.simulate`` of that scenario. ``coupling`` overrides the package's coupling scheme;
    ``fixed_duration`` as in ``cosim.simulate``.
    """
    from optislip.cosim.ssp import OPTISLIP_ANNOTATION, read_ssp, scenario_from_annotation

    system = read_ssp(path)
    info = system.metadata.get("ssp", {})
    if "scenario" not in info:
        raise ValueError(f"{path}: no optislip scenario annotation ({OPTISLIP_ANNOTATION}); run it with "
                         "cosim.master.Master(cosim.ssp.read_ssp(path)).run()")
    if coupling is not None:
        system = system.with_coupling(coupling)
    sc = scenario_from_annotation(info["scenario"])
    controller = str(info.get("controller", "smc"))
    est_label = str(info.get("estimator", "mlp"))
    fmi_version = int(info.get("fmi_version", 2))
    if log:
        log(f"simulating {path}: scenario {sc.name}, controller {controller}, estimator {est_label}, "
            f"{_fmi_label(system)}, step {system.step:g} s")
    return run_and_score(system, sc, controller=controller, estimator_label=est_label,
                         fmi_version=fmi_version, record=record, oracle=oracle,
                         controller_params=info.get("controller_params") or None, out_dir=out_dir, log=log,
                         fixed_duration=fixed_duration)


def run_and_score(
    system: "System",
    scenario: "Scenario",
    *,
    controller: str,
    estimator_label: str,
    fmi_version: int,
    record: Sequence[str] = (),
    oracle: bool = True,
    controller_params: Mapping[str, Any] | None = None,
    cache_dir: Path | None = None,
    out_dir: str | Path | None = None,
    log: Callable[[str], None] | None = None,
    fixed_duration: bool = False,
) -> Simulation:
    """Run the braking ``system`` of ``scenario`` with our master, score it, and write its files.

    The shared back end of :func:`simulate` and :func:`simulate_ssp`: the metrics of
    ``cosim.metrics.run_metrics``, plus ``oracle_distance_m`` from the same system with the oracle
    set-point when ``oracle`` (for open loop, the SMC closed loop), and the CSV + plot in ``out_dir``.
    A run (or its oracle run) that does not stop by ``t_max`` raises ``RunNotStoppedError`` unless
    ``fixed_duration``; nothing is written then.
    """
    from optislip.cosim import metrics as M
    from optislip.cosim.master import Master
    from optislip.cosim.system import braking_system

    sc = scenario
    rec = _optional_record(system, _record_for(system, record))
    run = Master(system, record=rec, log=log, fixed_duration=fixed_duration).run()
    if not run.stopped and log:  # a fixed-duration run (else Master raised RunNotStoppedError)
        log(f"{sc.name}: fixed-duration run, did not stop within t_max = {sc.t_max:g} s")
    metrics = M.run_metrics(run, sc, controller=controller, estimator=estimator_label, fmi_version=fmi_version,
                            brake_request=sc.brake_torque_request(controller))
    oracle_run = None
    if oracle:
        if controller != "none" and estimator_label == "oracle":
            metrics = M.with_oracle(metrics, run)
        else:
            o_ctrl = "smc" if controller == "none" else controller
            o_sys = braking_system(sc, controller=o_ctrl, estimator="oracle", fmi_version=fmi_version,
                                   fmus=_core_fmus(system), coupling=system.coupling,
                                   controller_params=controller_params, cache_dir=cache_dir, log=log)
            oracle_run = Master(o_sys, record=_optional_record(o_sys, _record_for(o_sys)), log=log,
                                fixed_duration=fixed_duration).run()
            metrics = M.with_oracle(metrics, oracle_run)
    sim = Simulation(scenario=sc, system=system, metrics=M.json_safe(metrics), run=run, oracle_run=oracle_run)
    if log:
        log(f"{sc.name}: distance {metrics['stopping_distance_m']:.2f} m, time {metrics['braking_time_s']:.3f} s, "
            f"RMSE {metrics['rmse_slip_opt']:.4f}, oracle {metrics['oracle_distance_m']:.2f} m, "
            f"limit {metrics['limit_distance_m']:.2f} m ({run.steps} steps in {run.wall_s:.2f} s)")
    if out_dir is not None:
        sim.files = write_outputs(sim, Path(out_dir))
        if log:
            for f in sim.files:
                log(f"wrote {f}")
    return sim


def write_outputs(sim: Simulation, out_dir: Path) -> list[Path]:
    """Write the run's time series (CSV) and a plot (PNG) into ``out_dir`` atomically."""
    import numpy as np

    from optislip.cosim.plots import plot_simulation

    out_dir.mkdir(parents=True, exist_ok=True)
    m = sim.metrics
    stem = f"{_safe(m['scenario'])}_{m['controller']}_{_safe(m['estimator'])}"
    names = ["t"] + sorted(sim.signals)
    data = np.column_stack([sim.t] + [sim.signals[n] for n in names[1:]])
    csv_path = out_dir / f"{stem}.csv"
    with atomic_path(csv_path) as tmp, open(tmp, "w") as fh:
        fh.write(",".join(names) + "\n")
        np.savetxt(fh, data, delimiter=",", fmt="%.10g")
    png_path = out_dir / f"{stem}.png"
    plot_simulation(sim, png_path)
    return [csv_path, png_path]


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(name))


def _core_fmus(system: "System") -> dict[str, Path]:
    """The plant, runway and controller FMU files of a braking system, by model name."""
    return {model: system.component(instance).fmu for instance, model in registry.core_models().items()}
