"""The paper's Section IV as a campaign: every scenario open loop (MLP, RLS) and closed loop with PI and
SMC (MLP, RLS, oracle); Tables II and III with the paper's numbers beside ours, oracle and limit
distances, and plots shaped like Figs. 3-4.

Runs are independent tasks (``run_task``), executed serially, on local worker processes
(``workers=N``, at most the CPU cores available) or on a Dask distributed cluster
(``scheduler="tcp://HOST:PORT"``, probed for a Dask handshake within ``connect_timeout`` seconds;
``"local"`` starts a LocalCluster whose scheduler and workers bind to 127.0.0.1 only, with a dashboard
only when asked for; see docs/cluster.md for what that exposes). The FMUs are deterministic, so every way
gives identical numbers.

Results are written as ONE set: every file goes into a fresh temporary folder beside ``out_dir``, which
then takes the place of ``out_dir`` in one atomic step (``common.atomic.atomic_dir``, Linux
``renameat2(RENAME_EXCHANGE)``). A campaign killed or failing at any point leaves the previous set
complete; files in ``out_dir`` that are not campaign outputs are carried over. ``out_dir`` is checked
(a writable folder, or creatable) before anything runs.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from optislip.cosim.scenarios import PAPER_SCENARIOS, Scenario, load_scenario, scenario_from_file
from optislip.common.atomic import atomic_dir, replaceable_dir_problem, write_text_atomic
from optislip.common.output_paths import output_dir_problem

#: Scenarios of the paper's Fig. 3 (open loop) and Fig. 4 (closed loop, SMC).
FIG3_SCENARIOS: tuple[str, ...] = ("S", "D-W-S", "S-D-S")
FIG4_SCENARIOS: tuple[str, ...] = ("S-W-D", "D-S-D", "D-S-W")
#: Decimation of the time series sent back for plots (every n-th communication point).
PLOT_DECIMATION = 10
#: Seconds to reach a Dask scheduler and get its handshake (a silent listener would otherwise hang forever).
CONNECT_TIMEOUT_S = 10.0
#: The files of a campaign's result set (what ``write_results`` may write; everything else is carried over).
_RESULT_NAME = re.compile(r"runs\.csv|table[23]\.md|fig3_open_loop\.png|fig4_closed_loop_[a-z]+\.png")

RUN_COLUMNS: tuple[str, ...] = (
    "scenario", "controller", "estimator", "fmi_version", "v0", "brake_request_Nm", "stopped", "steps",
    "rmse_slip_opt", "stopping_distance_m", "braking_time_s", "oracle_distance_m", "oracle_time_s",
    "limit_distance_m", "limit_time_s", "paper_rmse", "paper_distance_m", "paper_time_s", "wall_s",
    "coupling")


@dataclass(frozen=True)
class Task:
    """One run of a campaign."""

    index: int
    scenario: Scenario
    controller: str
    estimator: str
    fmi_version: int
    fmus: Mapping[str, str]
    keep_series: bool
    observers: tuple[str, ...] = ()  # open loop: more estimators scored in the same run
    limit: tuple[float, float] | None = None  # the scenario's physics limit, computed once by the planner
    coupling: str = "gauss-seidel"   # the master's scheme: gauss-seidel, or jacobi (libcosim's, most masters')


@dataclass
class CampaignResult:
    """What a campaign produced: one metrics dict per run (in task order) and the files written."""

    runs: list[dict[str, Any]]
    files: list[Path] = field(default_factory=list)
    wall_s: float = 0.0


# --------------------------------------------------------------------------------------------------------
# Tasks


def resolve_scenarios(spec: "str | Path | Sequence[Any]") -> list[Scenario]:
    """``paper``, ``NAME,NAME,...`` (names or files), a folder of TOML files, or a sequence → scenarios.

    Every scenario is validated before anything runs (a broken one raises ``ScenarioError``).
    """
    if isinstance(spec, (str, Path)):
        text = str(spec)
        if not text.strip():  # Path("") is ".", which would load the current folder's TOML files
            raise ValueError("no scenarios given: expected paper, NAME,NAME,... or a folder of TOML files")
        if text == "paper":
            return [load_scenario(n) for n in PAPER_SCENARIOS]
        path = Path(text)
        if path.is_dir():
            files = sorted(path.glob("*.toml"))
            if not files:
                raise ValueError(f"scenario folder {path} holds no *.toml files")
            return [scenario_from_file(f) for f in files]
        items: list[Any] = [s.strip() for s in text.split(",") if s.strip()]
        if not items:
            raise ValueError(f"no scenarios in {text!r}")
    else:
        items = list(spec)
    scenarios = [load_scenario(s) for s in items]
    names = [s.name for s in scenarios]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"scenario names must be unique in a campaign, repeated: {', '.join(dupes)}")
    return scenarios


def _fmus_needed(estimators: Sequence[str]) -> list[str]:
    names = ["quarter_car", "runway", "slip_controller"]
    if "mlp" in estimators:
        names.append("slip_estimator")
    if "rls" in estimators:
        names.append("rls_estimator")
    return names


def run_task(task: Task) -> dict[str, Any]:
    """Run one task (in any process): one metrics dict per estimator scored (the estimator, then the
    observers), and decimated time series per estimator if ``keep_series``."""
    from optislip.cosim import metrics as M
    from optislip.cosim.simulation import _optional_record
    from optislip.cosim.master import Master
    from optislip.cosim.system import braking_system

    fmus = {k: Path(v) for k, v in task.fmus.items()}
    missing = [k for k, v in fmus.items() if not v.is_file()]
    if missing:  # a remote Dask worker without our files: build them there (cached)
        from optislip.cosim.fmus import ensure_fmus

        fmus.update({k: Path(v) for k, v in ensure_fmus(missing, task.fmi_version).items()})
    sc = task.scenario
    system = braking_system(sc, controller=task.controller, estimator=task.estimator, fmi_version=task.fmi_version,
                            fmus=fmus, observers=task.observers, coupling=task.coupling)
    record = ["plant.x", "plant.slip_opt_true"] + (["plant.slip", "plant.v"] if task.keep_series else [])
    record += [f"estimator_{o}.slip_opt_hat" for o in task.observers]
    run = Master(system, record=_optional_record(system, record)).run()
    scored = [(task.estimator, "controller.slip_ref")] + [(o, f"estimator_{o}.slip_opt_hat") for o in task.observers]
    out: dict[str, Any] = {"index": task.index, "metrics": [], "series": {}}
    for est, signal in scored:
        metrics = M.run_metrics(run, sc, controller=task.controller, estimator=est, fmi_version=task.fmi_version,
                                brake_request=sc.brake_torque_request(task.controller), estimate=signal,
                                limit_values=task.limit)
        metrics["wall_s"] = run.wall_s
        metrics["coupling"] = task.coupling
        out["metrics"].append(metrics)
        if task.keep_series:
            sl = slice(None, None, PLOT_DECIMATION)
            out["series"][est] = {
                "t": run.t[sl].copy(),
                "slip_opt_true": run.signals["plant.slip_opt_true"][sl].copy(),
                "slip_ref": run.signals[signal][sl].copy(),
                "slip": run.signals["plant.slip"][sl].copy(),
                "v": run.signals["plant.v"][sl].copy(),
            }
    return out


def plan_tasks(scenarios: Sequence[Scenario], *, controllers: Sequence[str], estimators: Sequence[str],
               open_loop: bool, fmi_version: int, fmus: Mapping[str, Path],
               plot_scenarios: Sequence[str], coupling: str = "gauss-seidel") -> list[Task]:
    """Every run of the campaign; an SMC oracle run is added where open loop needs it for its oracle.

    Open loop scores all estimators in one run (the first drives the unused set-point, the others observe):
    the open-loop plant does not depend on any estimate, so the numbers equal separate runs.
    """
    specs: list[tuple[Scenario, str, str, tuple[str, ...]]] = []
    for sc in scenarios:
        ol = [e for e in estimators if e != "oracle"]
        if open_loop and ol:
            specs.append((sc, "none", ol[0], tuple(ol[1:])))
        for c in controllers:
            specs += [(sc, c, e, ()) for e in estimators]
            if "oracle" not in estimators:
                specs.append((sc, c, "oracle", ()))
        if open_loop and "smc" not in controllers:
            specs.append((sc, "smc", "oracle", ()))
    from optislip.cosim.metrics import limit

    fm = {k: str(v) for k, v in fmus.items()}
    return [
        Task(i, sc, c, e, fmi_version, fm, keep_series=sc.name in plot_scenarios, observers=obs, limit=limit(sc),
             coupling=coupling)
        for i, (sc, c, e, obs) in enumerate(specs)
    ]


def _expected_cost(task: Task) -> float:
    """Rough run length (steps) to schedule long runs first (balances the workers)."""
    t = task.limit[1] if task.limit else 10.0
    # open loop often brakes far longer than the limit (torque set for the first surface); more instances
    return t * (3.0 if task.controller == "none" else 1.0) * (1 + 0.3 * len(task.observers)) / task.scenario.step


# --------------------------------------------------------------------------------------------------------
# Execution


def _progress(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc="campaign", unit="run", disable=not enabled, file=sys.stderr, dynamic_ncols=True)


def execute(tasks: Sequence[Task], *, workers: int = 1, scheduler: str | None = None,
            progress: bool = True, log: Callable[[str], None] | None = None, dashboard: bool = False,
            connect_timeout: float = CONNECT_TIMEOUT_S) -> list[dict[str, Any]]:
    """Run ``tasks`` serially, on ``workers`` local processes, or on a Dask scheduler; results in task order."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    order = sorted(tasks, key=_expected_cost, reverse=True)
    results: dict[int, dict[str, Any]] = {}
    bar = _progress(len(tasks), progress)
    try:
        if scheduler is not None:
            _execute_dask(order, scheduler, workers, results, bar, log, dashboard=dashboard,
                          connect_timeout=connect_timeout)
        elif workers == 1:
            for task in order:
                results[task.index] = run_task(task)
                bar.update(1)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            # spawn: fresh interpreters, no inherited FMU handles or threads.
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(run_task, t) for t in order]
                for fut in as_completed(futures):
                    r = fut.result()
                    results[r["index"]] = r
                    bar.update(1)
    finally:
        bar.close()
    return [results[t.index] for t in tasks]


def local_cluster(n_workers: int = 2, *, dashboard: bool = False) -> Any:
    """A Dask LocalCluster bound to loopback only (scheduler and workers on 127.0.0.1).

    No dashboard unless ``dashboard`` (then on 127.0.0.1, a free port): it answers without authentication.
    Dask's scheduler opens its HTTP port in any case: without ``dashboard`` it gets a free loopback port
    and no routes (every request is a 404). The scheduler port has no authentication either: any local
    user can submit code (docs/cluster.md).
    """
    import dask
    from distributed import LocalCluster

    config = {} if dashboard else {"distributed.scheduler.http.routes": [], "distributed.worker.http.routes": []}
    with dask.config.set(config):
        return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address="127.0.0.1:0",  # never Dask's default 8787 on all interfaces
                            worker_dashboard_address="127.0.0.1:0" if dashboard else None,
                            scheduler_kwargs={"dashboard": dashboard}, silence_logs=40)


_ADDRESS = re.compile(r"tcp://(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252}))"
                      r":(?P<port>[0-9]{1,5})")


class SchedulerError(RuntimeError):
    """A Dask scheduler that cannot be reached, does not answer, or is not a Dask scheduler."""


def parse_scheduler(address: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` → ``(host, port)``; ``ValueError`` naming the address otherwise.

    Only plain TCP: ``tls://`` needs security objects this command does not take, other schemes
    (``ws://``, ``inproc://``, ``http://``, a bare ``host:port``) are refused by name.
    """
    if not isinstance(address, str):
        raise ValueError(f"scheduler address must be a string, got {address!r}")
    m = _ADDRESS.fullmatch(address)
    if m is None or not 1 <= int(m["port"]) <= 65535:
        scheme = address.split("://", 1)[0] + "://" if "://" in address else None
        why = f"scheme {scheme!r} is not supported" if scheme and scheme != "tcp://" else "malformed"
        raise ValueError(f"scheduler address {address!r}: {why}; expected tcp://HOST:PORT (port 1-65535) or local")
    return m["host"].strip("[]"), int(m["port"])


def probe_scheduler(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Check within ``timeout`` seconds that ``address`` is a Dask scheduler; ``SchedulerError`` otherwise.

    A Dask server speaks first: right after the TCP accept it sends its handshake frame (an 8-byte
    little-endian length, then msgpack naming ``compression``). A refused port, a listener that never
    answers (or an HTTP server waiting for a request) and a server sending anything else are refused.
    """
    host, port = parse_scheduler(address)
    if not (math.isfinite(timeout) and timeout > 0):
        raise ValueError(f"scheduler connect timeout must be a positive number of seconds, got {timeout!r}")
    deadline = time.monotonic() + timeout
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except socket.timeout:
        raise SchedulerError(f"scheduler {address}: no TCP connection within {timeout:g} s") from None
    except OSError as exc:
        raise SchedulerError(f"scheduler {address}: cannot connect ({exc.strerror or exc})") from None
    data = b""
    try:
        while len(data) < 64 and b"compression" not in data:
            left = deadline - time.monotonic()
            if left <= 0:
                raise socket.timeout
            sock.settimeout(left)
            chunk = sock.recv(256)
            if not chunk:
                break
            data += chunk
    except socket.timeout:
        raise SchedulerError(
            f"scheduler {address}: connected but no Dask handshake within {timeout:g} s (is it a Dask scheduler?)"
        ) from None
    except OSError as exc:
        raise SchedulerError(f"scheduler {address}: connection failed ({exc.strerror or exc})") from None
    finally:
        sock.close()
    total = struct.unpack("<Q", data[:8])[0] if len(data) >= 8 else 0
    if not (0 < total < 1 << 20 and b"compression" in data):
        raise SchedulerError(f"scheduler {address}: the server answered, but not as a Dask scheduler does")


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def cap_workers(workers: int) -> tuple[int, str | None]:
    """``(workers to use, warning or None)``: more local processes than cores only slow a campaign down."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    cores = available_cores()
    if workers > cores:
        return cores, f"warning: {workers} workers exceed the {cores} available CPU core(s); using {cores}"
    return workers, None


def _execute_dask(order: Sequence[Task], scheduler: str, workers: int, results: dict, bar: Any,
                  log: Callable[[str], None] | None, *, dashboard: bool = False,
                  connect_timeout: float = CONNECT_TIMEOUT_S) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - the cluster extra
        raise ValueError("--scheduler needs dask[distributed] (pip install optislip[cluster])") from None
    cluster = local_cluster(workers, dashboard=dashboard) if scheduler == "local" else None
    address = cluster.scheduler_address if cluster is not None else scheduler
    if cluster is None:
        probe_scheduler(address, connect_timeout)  # Client's own timeout does not cover a silent listener
    elif dashboard and log:
        log(f"dask dashboard (no authentication, loopback only): {cluster.dashboard_link}")
    try:
        with Client(address, timeout=f"{connect_timeout}s") as client:
            if log:
                log(f"dask scheduler {address}: {len(client.scheduler_info().get('workers', {}))} worker(s)")
            futures = client.map(run_task, list(order), pure=False)
            for fut in as_completed(futures):
                r = fut.result()
                results[r["index"]] = r
                bar.update(1)
    finally:
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------------------------------------------
# Entry point


def run_campaign(
    scenarios: "str | Path | Sequence[Any]" = "paper",
    *,
    workers: int = 1,
    scheduler: str | None = None,
    out_dir: str | Path = "results",
    fmi_version: int = 2,
    log: Callable[[str], None] | None = None,
    controllers: Sequence[str] = ("pi", "smc"),
    estimators: Sequence[str] = ("mlp", "rls", "oracle"),
    open_loop: bool = True,
    progress: bool = True,
    plot_scenarios: Sequence[str] | None = None,
    fmus: Mapping[str, Path] | None = None,
    cache_dir: Path | None = None,
    dashboard: bool = False,
    connect_timeout: float = CONNECT_TIMEOUT_S,
    coupling: str = "gauss-seidel",
) -> CampaignResult:
    """Run the campaign and write ``runs.csv``, ``table2.md``, ``table3.md`` and the figures into ``out_dir``.

    See the module docstring; ``cosim.run_campaign`` is the same function. ``plot_scenarios`` defaults to
    the paper's Fig. 3 (open loop) and Fig. 4 (closed loop) scenarios present in the set, or to the first
    three scenarios when none is. ``workers`` beyond the available cores is capped (logged as a warning);
    ``dashboard`` opens the Dask dashboard of ``scheduler="local"``; ``connect_timeout`` (s) bounds reaching
    a scheduler; ``coupling``: the master's scheme, ``gauss-seidel`` (default) or ``jacobi`` (every input one
    step late, as libcosim and most third-party masters). ``out_dir``, the scheduler address and every scenario
    are checked before anything runs.
    """
    problem = output_dir_problem(out_dir, "output folder") or replaceable_dir_problem(out_dir, _owned)
    if problem:
        raise ValueError(problem)
    workers, warning = cap_workers(workers)
    if warning and log:
        log(warning)
    if scheduler is not None and scheduler != "local":
        probe_scheduler(scheduler, connect_timeout)  # before the FMU build and the planning
    for c in controllers:
        if c not in ("pi", "smc"):
            raise ValueError(f"campaign controllers must be pi or smc, got {c!r}")
    for e in estimators:
        if e not in ("mlp", "rls", "oracle"):
            raise ValueError(f"campaign estimators must be mlp, rls or oracle, got {e!r}")
    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    if coupling not in ("gauss-seidel", "jacobi"):
        raise ValueError(f"coupling must be 'gauss-seidel' or 'jacobi', got {coupling!r}")
    t0 = time.perf_counter()
    scs = resolve_scenarios(scenarios)  # validates every scenario before anything runs or is written
    names = [s.name for s in scs]
    if plot_scenarios is None:  # the paper's figure scenarios: Fig. 3 open loop, Fig. 4 closed loop
        fig3 = [n for n in FIG3_SCENARIOS if n in names] or names[:3]
        fig4 = [n for n in FIG4_SCENARIOS if n in names] or names[:3]
    else:
        fig3 = fig4 = list(plot_scenarios)
    plot_scenarios = list(dict.fromkeys(fig3 + fig4))
    paths = dict(fmus or {})
    missing = [n for n in _fmus_needed(estimators) if n not in paths]
    if missing:
        from optislip.cosim.fmus import ensure_fmus

        paths.update({k: Path(v) for k, v in ensure_fmus(missing, fmi_version, cache_dir=cache_dir, log=log).items()})
    tasks = plan_tasks(scs, controllers=controllers, estimators=estimators, open_loop=open_loop,
                       fmi_version=fmi_version, fmus=paths, plot_scenarios=plot_scenarios, coupling=coupling)
    if log:
        where = f"Dask scheduler {scheduler}" if scheduler else f"{workers} local process(es)"
        log(f"campaign: {len(scs)} scenario(s), {len(tasks)} runs, FMI {fmi_version}, {coupling} coupling, "
            f"on {where}")
    raw = execute(tasks, workers=workers, scheduler=scheduler, progress=progress, log=log, dashboard=dashboard,
                  connect_timeout=connect_timeout)
    runs = _with_oracles([m for r in raw for m in r["metrics"]])
    _add_paper(runs)
    out = Path(out_dir)
    files = write_results(out, runs, raw, tasks, scs, (fig3, fig4), estimators, controllers, open_loop)
    wall = time.perf_counter() - t0
    if log:
        for f in files:
            log(f"wrote {f}")
        log(f"campaign done in {wall:.1f} s")
    return CampaignResult(runs=runs, files=files, wall_s=wall)


def _with_oracles(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Fill oracle_distance_m / oracle_time_s from the oracle runs (open loop: the SMC oracle)."""
    oracle = {(r["scenario"], r["controller"]): r for r in runs if r["estimator"] == "oracle"}
    out = []
    for r in runs:
        r = dict(r)
        o = oracle.get((r["scenario"], "smc" if r["controller"] == "none" else r["controller"]))
        if o is not None:
            r["oracle_distance_m"] = o["stopping_distance_m"]
            r["oracle_time_s"] = o["braking_time_s"]
        out.append(r)
    return out


def _add_paper(runs: list[dict[str, Any]]) -> None:
    from optislip.estimator.paper import TABLE2_OPEN_LOOP, TABLE3_CLOSED_LOOP

    for r in runs:
        r["paper_rmse"] = r["paper_distance_m"] = r["paper_time_s"] = float("nan")
        if r["controller"] == "none":
            p = TABLE2_OPEN_LOOP.get(r["scenario"], {}).get(r["estimator"])
            if p is not None:
                r["paper_rmse"] = p
        else:
            p3 = TABLE3_CLOSED_LOOP.get(r["scenario"], {}).get((r["estimator"], r["controller"]))
            if p3 is not None:
                r["paper_rmse"], r["paper_distance_m"], r["paper_time_s"] = p3["rmse"], p3["distance_m"], p3["time_s"]


# --------------------------------------------------------------------------------------------------------
# Output


def _f(x: Any, digits: int) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}f}"


def runs_csv(runs: Sequence[Mapping[str, Any]]) -> str:
    """The runs as CSV text, one row per run (columns ``RUN_COLUMNS``)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(RUN_COLUMNS)
    for r in runs:
        w.writerow(["" if r.get(c) is None else (repr(r[c]) if isinstance(r.get(c), float) else r.get(c))
                    for c in RUN_COLUMNS])
    return buf.getvalue()


def table2_md(runs: Sequence[Mapping[str, Any]], scenarios: Sequence[str]) -> str:
    """Table II (open loop): RMSE of λ̂* for MLP and RLS, ours beside the paper's, with distances."""
    by = {(r["scenario"], r["controller"], r["estimator"]): r for r in runs}
    lines = [
        "# Table II: open loop (the pilot's torque applied directly)",
        "",
        "RMSE of the optimal-slip estimate against the plant's λ*, over the whole braking. Distances in m:",
        "the open-loop run (the same for both estimators), the oracle (SMC closed loop fed the true λ*)",
        "and the physics limit (braking at μ* of the surface in force).",
        "",
        "| Scenario | MLP | MLP (paper) | RLS | RLS (paper) | distance | oracle (SMC) | limit |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in scenarios:
        m, r = by.get((name, "none", "mlp")), by.get((name, "none", "rls"))
        any_run = m or r
        if any_run is None:
            continue
        lines.append(
            f"| {name} | {_f(m and m['rmse_slip_opt'], 4)} | {_f(m and m['paper_rmse'], 4)} "
            f"| {_f(r and r['rmse_slip_opt'], 4)} | {_f(r and r['paper_rmse'], 4)} "
            f"| {_f(any_run['stopping_distance_m'], 1)} | {_f(any_run['oracle_distance_m'], 1)} "
            f"| {_f(any_run['limit_distance_m'], 1)} |"
        )
    return "\n".join(lines) + "\n"


def table3_md(runs: Sequence[Mapping[str, Any]], scenarios: Sequence[str], controllers: Sequence[str]) -> str:
    """Table III (closed loop): RMSE, distance and braking time per estimator and controller, ours and paper's."""
    by = {(r["scenario"], r["controller"], r["estimator"]): r for r in runs}
    cols = [(e, c) for e in ("mlp", "rls") for c in controllers]
    head = " | ".join(f"{e.upper()} {c.upper()} | (paper)" for e, c in cols)
    out = [
        "# Table III: closed loop",
        "",
        "Ours beside the paper's numbers. Distance and braking time from v0 = 80 m/s to the stop speed (1 m/s).",
        "",
    ]
    coupling = next((r.get("coupling") for r in runs if r.get("coupling")), "gauss-seidel")
    if coupling != "gauss-seidel":   # the paper's numbers are Gauss-Seidel's (no delay); say what ours are
        out[4:4] = [f"Our runs: {coupling} coupling (every input one communication step late).", ""]
    for title, key, pkey, digits in (("RMSE of λ̂*", "rmse_slip_opt", "paper_rmse", 4),
                                     ("Distance (m)", "stopping_distance_m", "paper_distance_m", 1),
                                     ("Braking time (s)", "braking_time_s", "paper_time_s", 3)):
        extra = ""
        if key != "rmse_slip_opt":
            extra = " | " + " | ".join(f"oracle {c.upper()}" for c in controllers) + " | limit"
        ncols = 1 + 2 * len(cols) + (len(controllers) + 1 if extra else 0)
        out += [f"## {title}", "", f"| Scenario | {head}{extra} |", "|---" * ncols + "|"]
        for name in scenarios:
            cells = []
            for e, c in cols:
                r = by.get((name, c, e))
                cells += [_f(r and r[key], digits), _f(r and r[pkey], digits)]
            if extra:
                okey = "stopping_distance_m" if key == "stopping_distance_m" else "braking_time_s"
                lkey = "limit_distance_m" if key == "stopping_distance_m" else "limit_time_s"
                for c in controllers:
                    o = by.get((name, c, "oracle"))
                    cells.append(_f(o and o[okey], digits))
                anyr = next((r for (n, _, _), r in by.items() if n == name), None)
                cells.append(_f(anyr and anyr[lkey], digits))
            out.append(f"| {name} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def write_results(out: Path, runs: list[dict[str, Any]], raw: list[dict[str, Any]], tasks: Sequence[Task],
                  scenarios: Sequence[Scenario], figures: tuple[Sequence[str], Sequence[str]],
                  estimators: Sequence[str], controllers: Sequence[str], open_loop: bool) -> list[Path]:
    """Write runs.csv, table2.md, table3.md and the figures into ``out`` as one set (``atomic_dir``: a
    reader sees the previous complete set or this one); ``figures`` = (scenarios of the open-loop figure,
    scenarios of the closed-loop figures). Returns the paths in ``out``."""
    with atomic_dir(out, owned=_owned) as tmp:
        written = _write_set(tmp, runs, raw, tasks, scenarios, figures, estimators, controllers, open_loop)
    return [out / p.name for p in written]


def _owned(name: str) -> bool:
    """Whether ``name`` is a file of the campaign's result set."""
    return _RESULT_NAME.fullmatch(name) is not None


def _write_set(out: Path, runs: list[dict[str, Any]], raw: list[dict[str, Any]], tasks: Sequence[Task],
               scenarios: Sequence[Scenario], figures: tuple[Sequence[str], Sequence[str]],
               estimators: Sequence[str], controllers: Sequence[str], open_loop: bool) -> list[Path]:
    from optislip.cosim.plots import plot_figure

    names = [s.name for s in scenarios]
    files = [write_text_atomic(out / "runs.csv", runs_csv(runs))]
    if open_loop:
        files.append(write_text_atomic(out / "table2.md", table2_md(runs, names)))
    files.append(write_text_atomic(out / "table3.md", table3_md(runs, names, controllers)))
    series: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for task, r in zip(tasks, raw):
        for est, data in r["series"].items():
            series.setdefault((task.controller, est), {})[task.scenario.name] = data
    if open_loop:
        ol = {e: series.get(("none", e), {}) for e in ("mlp", "rls") if e in estimators}
        sel = [n for n in figures[0] if any(n in v for v in ol.values())]
        if sel:
            files.append(plot_figure(ol, sel, "Open loop: true and estimated optimal slip (cf. paper Fig. 3)",
                                     out / "fig3_open_loop.png"))
    for c in controllers:
        cl = {e: series.get((c, e), {}) for e in ("mlp", "rls", "oracle") if (c, e) in series}
        sel = [n for n in figures[1] if any(n in v for v in cl.values())]
        if sel:
            files.append(plot_figure(cl, sel, f"Closed loop, {c.upper()} (cf. paper Fig. 4)",
                                     out / f"fig4_closed_loop_{c}.png"))
    return files
