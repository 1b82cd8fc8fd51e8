"""optislip: FMI co-simulation of aircraft/vehicle braking with a data-driven optimal-slip estimator.

The command line is a thin shell over the library (docs/contracts.md); the main job is
"optislip campaign" (the paper's Tables II and III into results/)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import traceback
import unicodedata
from pathlib import Path
from typing import Callable, NoReturn

#: Exit codes (also in ``--help``): every failure ends in ONE line on stderr, never a traceback
#: (``--debug`` adds the traceback of an internal error).
EXIT_OK = 0
EXIT_RUN_FAILED = 1  # the input was fine, the work failed: an FMU error, an unreachable scheduler, a full disk
EXIT_BAD_INPUT = 2  # a user mistake: option value, file, scenario/config content, --out (nothing was run)
EXIT_INTERNAL = 3  # a bug in optislip (an unexpected exception)

EPILOG = """exit codes:
  0  success
  1  the run failed (FMU error, Dask scheduler unreachable or not answering, I/O error)
  2  bad input: an option value, a missing/wrong-kind file or --out, an invalid scenario or config
     (nothing was run or written)
  3  internal error (a bug; run with --debug for the traceback)
every error is one line on stderr: "optislip COMMAND: error: ..." naming the value and what was expected."""

#: Longest error line printed (a hostile file can make a message of megabytes).
MAX_MESSAGE_CHARS = 2000


class UsageError(ValueError):
    """A user mistake found by the command line itself (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) instead of the usage block."""

    def error(self, message: str) -> NoReturn:
        print(one_line(f"{self.prog}: error: {message} (see {self.prog} --help)"), file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)


def one_line(text: str) -> str:
    """``text`` as one printable line: problem lists joined by '; ', control characters escaped, capped.

    The ONE function every error message passes through on its way to the terminal: file contents
    (scenario text, names) must not move the cursor or fake extra lines.
    """
    text = text.replace(":\n  - ", ": ").replace("\n  - ", "; ")
    out = []
    for ch in text:
        if ch in "\n\r\t":
            out.append(" ")
        elif unicodedata.category(ch) in ("Cc", "Cf", "Zl", "Zp"):
            out.append(ch.encode("unicode_escape").decode("ascii"))
        else:
            out.append(ch)
    line = "".join(out)
    if len(line) > MAX_MESSAGE_CHARS:
        line = line[:MAX_MESSAGE_CHARS] + f"... ({len(line) - MAX_MESSAGE_CHARS} more characters)"
    return line


# --------------------------------------------------------------------------------------------------------
# Option values and paths, checked before any work starts


def _positive_int(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value!r}")
    return n


def _seconds(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        x = math.nan
    if not (math.isfinite(x) and 0 < x <= 3600):
        raise argparse.ArgumentTypeError(f"expected seconds in (0, 3600], got {value!r}")
    return x


def _scheduler(value: str) -> str:
    if value == "local":
        return value
    from optislip.cosim.campaign import parse_scheduler

    try:
        parse_scheduler(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


def _out_dir(value: str | None, option: str = "--out") -> None:
    from optislip.common.output_paths import output_dir_problem

    problem = None if value is None else output_dir_problem(value, option)
    if problem:
        raise UsageError(problem)


def _out_file(value: str | None, option: str = "--out") -> None:
    from optislip.common.output_paths import output_file_problem

    problem = None if value is None else output_file_problem(value, option)
    if problem:
        raise UsageError(problem)


def _in_file(value: str | None, option: str, what: str) -> None:
    """An input file given on the command line must exist and be a regular file."""
    if value is None:
        return
    path = Path(value)
    if path.is_dir():
        raise UsageError(f"{option} {value!r} is a folder, expected {what}")
    if not path.exists():
        raise UsageError(f"{option} {value!r} does not exist, expected {what}")
    if not path.is_file():
        raise UsageError(f"{option} {value!r} is not a regular file, expected {what}")


def _toml_file(value: str | None, option: str) -> None:
    """A TOML input read through the one safe reader before the library sees it (names file and reason)."""
    if value is None:
        return
    from optislip.common.toml_input import read_toml

    read_toml(value, f"{option} file")

from optislip.common import components as registry


def _fmi_versions(value: str) -> tuple[int, ...]:
    if value == "all":
        return (2, 3)
    if value in ("2", "3"):
        return (int(value),)
    raise argparse.ArgumentTypeError(f"--fmi must be 2, 3 or all, got {value!r}")


def _fmi_version(value: str) -> int:
    if value in ("2", "3"):
        return int(value)
    raise argparse.ArgumentTypeError(f"--fmi must be 2 or 3, got {value!r}")


def _console_log(args: argparse.Namespace) -> Callable[[str], None]:
    """The progress printer of a command: every line with ``-v``; without it, the estimator export's
    code-generation detail (``export: ...``, one line of up to ~1,500 characters per network) is left out."""
    if getattr(args, "verbose", False):
        return print

    def quiet(message: str) -> None:
        if not message.startswith("export: "):
            print(message)

    return quiet


def _platforms(value: str) -> tuple[str, ...]:
    """--platforms: native, all or a comma-separated list of targets (cosim.platforms.parse_platforms)."""
    from optislip.cosim.platforms import parse_platforms

    try:
        return parse_platforms(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("platforms: ")) from None


PLATFORMS_HELP = ("native (default: this machine), all (what a release ships) or a comma-separated list of "
                  "x86_64-linux, aarch64-linux, x86_64-windows, x86_64-darwin, aarch64-darwin "
                  "(or the FMI 2 folders linux64, win64, darwin64)")


def _cmd_build(args: argparse.Namespace) -> int:
    from optislip.cosim.fmus import build_all

    _out_dir(args.out)
    build_all(Path(args.out), args.fmi, log=_console_log(args), platforms=args.platforms)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from optislip.estimator.train_command import train

    _toml_file(args.config, "--config")
    _out_file(args.out)
    train(config=args.config, recipe=args.recipe, out=args.out, work=args.work, log=lambda s: print(s, flush=True),
          domain=args.domain, report=not args.no_report)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from optislip.estimator.evaluate import evaluate_model

    _in_file(args.model, "--model", "an ONNX file")
    _toml_file(args.config, "--config")
    _out_dir(args.out)
    evaluate_model(args.model, args.config, Path(args.out), log=print)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from optislip.cosim.export import export_estimator_fmu

    _in_file(args.model, "model", "an ONNX file")
    _out_file(args.out if args.out is not None else f"{args.name}.fmu")
    export_estimator_fmu(Path(args.model), args.out, fmi_version=args.fmi, identifier=args.name,
                         log=_console_log(args), platforms=args.platforms)
    return 0


#: simulate's defaults, applied after the SSP check (the options' argparse default is None: "not given").
SIMULATE_DEFAULTS = {"controller": registry.DEFAULT_CONTROLLER, "estimator": "mlp", "fmi": 2}


def _cmd_simulate(args: argparse.Namespace) -> int:
    from optislip.cosim import simulate
    from optislip.cosim.ssp import is_ssp

    _out_dir(args.out)
    given = {k: getattr(args, k) for k in SIMULATE_DEFAULTS if getattr(args, k) is not None}
    if is_ssp(args.scenario) and given:
        shown = " ".join(f"--{k} {v}" for k, v in given.items())
        raise UsageError(f"{shown}: the SSP package {args.scenario!r} fixes its own controller, estimator and FMI "
                         "version; run it without these options (or write another package with optislip ssp)")
    opts = {**SIMULATE_DEFAULTS, **given}
    from optislip.cosim.aircraft_campaign import is_aircraft_scenario, simulate_aircraft

    if is_aircraft_scenario(args.scenario):
        if opts["controller"] not in ("pi", "smc") or args.coupling or args.fixed_duration:
            raise UsageError("an aircraft scenario runs with --controller pi or smc (no --coupling, no"
                             " --fixed-duration)")
        run = simulate_aircraft(args.scenario, controller=opts["controller"], estimator=opts["estimator"],
                                fmi_version=opts["fmi"], out_dir=Path(args.out) if args.out else None,
                                log=None if args.json else _console_log(args))
        if args.json:
            print(json.dumps(run.metrics, indent=2, sort_keys=True, default=str))
        else:
            for key, value in run.metrics.items():
                print(f"{key:>24}: {value}")
        return 0
    result = simulate(
        args.scenario,
        controller=opts["controller"],
        estimator=opts["estimator"],
        fmi_version=opts["fmi"],
        out_dir=args.out,
        log=None if args.json else _console_log(args),
        coupling=args.coupling,
        fixed_duration=args.fixed_duration,
    )
    if args.json:
        print(json.dumps(result.metrics, indent=2, sort_keys=True))
    else:
        for key, value in result.metrics.items():
            print(f"{key:>24}: {value}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from optislip.cosim import run_campaign
    from optislip.cosim.campaign import cap_workers

    _out_dir(args.out)
    workers, warning = cap_workers(args.workers)
    if warning:
        print(f"optislip campaign: {warning}", file=sys.stderr)
    if args.dashboard and args.scheduler != "local":
        raise UsageError("--dashboard needs --scheduler local (a remote scheduler has its own dashboard)")
    timeout = {} if args.scheduler_timeout is None else {"connect_timeout": args.scheduler_timeout}
    from optislip.cosim.scenarios.aircraft import aircraft_scenario_names

    names = args.scenarios.split(",")
    if args.scenarios in ("paper", "aircraft") and Path(args.scenarios).is_dir():
        print(f"optislip campaign: --scenarios {args.scenarios} runs the built-in {args.scenarios} scenarios, not the "
              f"folder ./{args.scenarios} here; pass --scenarios ./{args.scenarios} for the folder", file=sys.stderr)
    if args.scenarios == "aircraft" or all(n in aircraft_scenario_names() for n in names):
        from optislip.cosim.aircraft_campaign import run_aircraft_campaign

        given = [o for o, v in (("--coupling", args.coupling), ("--scheduler", args.scheduler),
                                ("--dashboard", args.dashboard or None)) if v is not None]
        if given:  # one fixed loop steps every FMU of a rollout (the estimate reaches the controller a step late)
            raise UsageError(f"{', '.join(given)}: not for aircraft rollouts (one fixed-step loop per rollout, "
                             "docs/aircraft.md); run them without")
        run_aircraft_campaign(None if args.scenarios == "aircraft" else names, out_dir=Path(args.out),
                              fmi_version=args.fmi, log=_console_log(args))
        return 0
    run_campaign(
        args.scenarios,
        workers=workers,
        scheduler=args.scheduler,
        out_dir=Path(args.out),
        fmi_version=args.fmi,
        log=_console_log(args),
        dashboard=args.dashboard,
        coupling=args.coupling or "gauss-seidel",
        **timeout,
    )
    return 0


def _cmd_ssp(args: argparse.Namespace) -> int:
    from optislip.cosim.ssp import write_ssp

    _out_file(args.out)
    # write_ssp reports "wrote PATH (...)" itself
    write_ssp(args.scenario, controller=args.controller, estimator=args.estimator, out_path=args.out,
              fmi_version=args.fmi, log=_console_log(args))
    return 0


FMI_HELP = "2 (FMI 2.0 co-simulation, the most widely imported) or 3 (FMI 3.0)"


def _builtin_names() -> str:
    from optislip.cosim.scenarios import builtin_names

    return ", ".join(builtin_names())


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``optislip`` command."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of an error")
    common.add_argument("--verbose", "-v", action="store_true", default=argparse.SUPPRESS,
                        help="print every progress detail (e.g. the estimator export's network summary)")
    parser = _Parser(prog="optislip", description=__doc__, epilog=EPILOG, parents=[common],
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def add(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, parents=[common], epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)

    p = add("build", help="compile every FMU of the project")
    p.add_argument("--out", default="build/fmus", help="output folder (default build/fmus)")
    p.add_argument("--fmi", type=_fmi_versions, default=(2, 3), metavar="{2,3,all}", help=f"FMI version of the FMUs: {FMI_HELP}, or all "
                   "(default all)")
    p.add_argument("--platforms", type=_platforms, default="native", help=PLATFORMS_HELP)
    p.set_defaults(func=_cmd_build)

    p = add("train", help="generate the dataset and train the MLP estimator")
    p.add_argument("--recipe", default=None,
                   help="a recipe: 'default' rebuilds the shipped default estimator from nothing (all stages), "
                        "'quick' a small model in about two minutes, or a recipe TOML file")
    p.add_argument("--config", default=None,
                   help="one TOML training config (default: the paper's, estimator/configs/paper.toml)")
    p.add_argument("--work", default=None,
                   help="a recipe's work dir: stage models, stamps, window sets; a rerun resumes there "
                        "(default $OPTISLIP_DATA_CACHE/../recipes/<recipe>)")
    p.add_argument("--out", default=None,
                   help="output ONNX path (a config: default models/paper_mlp.onnx, or "
                        "models/candidates/improved.onnx for an improved config; a recipe: a copy of its result)")
    p.add_argument("--domain", default=None,
                   help="a domain file (docs/domain.md) the recipe trains on: 'finetune' fine-tunes the shipped "
                        "model on it, 'default' trains from scratch on it; a report (shipped vs trained, on the "
                        "domain's held-out curves and scenarios) is written beside the model")
    p.add_argument("--no-report", action="store_true", help="with --domain: skip that report")
    p.set_defaults(func=_cmd_train)

    p = add("evaluate", help="Table I: RMSE of a model on the dataset splits")
    p.add_argument("--model", default=None, help="ONNX model (default: the shipped model)")
    p.add_argument("--config", default=None, help="dataset config (default: the model's own)")
    p.add_argument("--out", default="results", help="output folder (default results/)")
    p.set_defaults(func=_cmd_evaluate)

    p = add("export", help="wrap an MLP-shaped ONNX model as a co-simulation FMU")
    p.add_argument("model", help="ONNX file")
    p.add_argument("--out", default=None, help="FMU path (default <name>.fmu)")
    p.add_argument("--fmi", type=_fmi_version, default=2, metavar="{2,3}", help=f"FMI version of the FMU: {FMI_HELP} (default 2)")
    p.add_argument("--name", default="slip_estimator", help="model identifier (default slip_estimator)")
    p.add_argument("--platforms", type=_platforms, default="native", help=PLATFORMS_HELP)
    p.set_defaults(func=_cmd_export)

    p = add("simulate", help="run one scenario")
    p.add_argument("scenario", help=f"a built-in scenario ({_builtin_names()}), a built-in aircraft rollout"
                   " (737-D, A320-split, ...: docs/aircraft.md), a scenario TOML file, or an SSP "
                   "package from optislip ssp (which fixes controller, estimator and FMI version)")
    p.add_argument("--controller", choices=list(registry.CONTROLLERS), default=None,
                   help=f"slip controller; none: open loop, the pilot's torque (default {registry.DEFAULT_CONTROLLER})")
    p.add_argument("--estimator", default=None,
                   help="mlp (the shipped network), rls, oracle (the true optimal slip) or the path of an "
                        "estimator FMU (default mlp)")
    p.add_argument("--fmi", type=_fmi_version, default=None, metavar="{2,3}",
                   help=f"FMI version of the project's FMUs: {FMI_HELP} (default 2)")
    p.add_argument("--out", default=None, help="folder for the time series (CSV) and a plot")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--coupling", choices=["gauss-seidel", "jacobi"], default=None,
                   help="master coupling scheme (default gauss-seidel, or the SSP package's)")
    p.add_argument("--fixed-duration", action="store_true",
                   help="accept a run that reaches t_max without stopping (default: that is an error)")
    p.set_defaults(func=_cmd_simulate)

    p = add("campaign", help="run the paper's experiments (Tables II and III)")
    p.add_argument("--scenarios", default="paper",
                   help="paper (the 15 built-ins), aircraft (the JSBSim landing rollouts, docs/aircraft.md), "
                        "NAME,NAME,... of built-ins (all of the paper's or all aircraft ones), or a folder of "
                        "scenario TOML files (default paper)")
    p.add_argument("--workers", type=_positive_int, default=1,
                   help="local worker processes (default 1; more than the CPU cores is capped, with a warning)")
    p.add_argument("--scheduler", type=_scheduler, default=None,
                   help="tcp://HOST:PORT of a Dask scheduler, or local (a loopback-only LocalCluster of --workers "
                        "processes; no authentication: see docs/cluster.md)")
    p.add_argument("--scheduler-timeout", type=_seconds, default=None, metavar="SECONDS",
                   help="give up reaching the scheduler after this long (default 10 s)")
    p.add_argument("--dashboard", action="store_true",
                   help="with --scheduler local: open the Dask dashboard on 127.0.0.1 (no authentication)")
    p.add_argument("--out", default="results", help="output folder (default results/)")
    p.add_argument("--fmi", type=_fmi_version, default=2, metavar="{2,3}", help=f"FMI version of the FMUs: {FMI_HELP} (default 2)")
    p.add_argument("--coupling", choices=["gauss-seidel", "jacobi"], default=None,
                   help="master coupling scheme: gauss-seidel, or jacobi (every input one step late, as libcosim and "
                        "most third-party masters) (default gauss-seidel; not for aircraft rollouts)")
    p.set_defaults(func=_cmd_campaign)

    p = add("ssp", help="write an SSP 1.0 package of the closed-loop system")
    p.add_argument("scenario", help=f"the scenario the package runs: a built-in name ({_builtin_names()}) or a "
                   "scenario TOML file")
    p.add_argument("--controller", choices=list(registry.closed_loop_controllers()),
                   default=registry.DEFAULT_CONTROLLER, help=f"slip controller (default {registry.DEFAULT_CONTROLLER})")
    p.add_argument("--estimator", default="mlp", help="mlp, rls or the path of an estimator FMU (default mlp)")
    p.add_argument("--fmi", type=_fmi_version, default=2, metavar="{2,3}", help=f"FMI version of the FMUs: {FMI_HELP} (default 2)")
    p.add_argument("--out", default=None, help="SSP path (default <scenario name>.ssp in the current folder)")
    p.set_defaults(func=_cmd_ssp)
    return parser


def _classify(exc: BaseException) -> tuple[int, str] | None:
    """The ONE mapping from a library exception to ``(exit code, label)``; None: an internal error.

    Order matters: specific run failures first, then bad input (``ValueError`` covers ScenarioError,
    ConfigError, TomlInputError, UsageError and the library's argument checks), then the environment.
    """
    from optislip.cosim.campaign import SchedulerError
    from optislip.cosim.master import FMUCallError

    if isinstance(exc, FMUCallError):
        return EXIT_RUN_FAILED, "FMU error"
    if isinstance(exc, SchedulerError):
        return EXIT_RUN_FAILED, "scheduler error"
    if isinstance(exc, (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError)):
        return EXIT_BAD_INPUT, "error"
    if isinstance(exc, OSError):  # permission, disk full, ...: the input was fine
        return EXIT_RUN_FAILED, "error"
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``optislip`` console script; returns the exit code (see ``EPILOG``)."""
    args = build_parser().parse_args(argv)
    debug = getattr(args, "debug", False)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"optislip {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place errors become exit codes
        kind = _classify(exc)
        if kind is None:
            if debug:
                traceback.print_exc()
            print(one_line(f"optislip {args.command}: internal error: {type(exc).__name__}: {exc}"
                           " (run with --debug for the traceback)"), file=sys.stderr)
            return EXIT_INTERNAL
        code, label = kind
        if debug:
            traceback.print_exc()
        print(one_line(f"optislip {args.command}: {label}: {exc}"), file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
