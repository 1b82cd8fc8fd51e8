"""The ``optislip`` command line: a thin shell over the library (see docs/contracts.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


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


def _cmd_build(args: argparse.Namespace) -> int:
    from optislip.cosim.build import build_all

    build_all(Path(args.out), args.fmi, log=print)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from optislip.estimator.train_command import train

    train(config=args.config, recipe=args.recipe, out=args.out, work=args.work, log=lambda s: print(s, flush=True))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from optislip.estimator.evaluate import evaluate_model

    evaluate_model(args.model, args.config, Path(args.out), log=print)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from optislip.cosim.export import export_estimator_fmu

    export_estimator_fmu(Path(args.model), args.out, fmi_version=args.fmi, identifier=args.name, log=print)
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from optislip.cosim import simulate

    result = simulate(
        args.scenario,
        controller=args.controller,
        estimator=args.estimator,
        fmi_version=args.fmi,
        out_dir=args.out,
        log=None if args.json else print,
        coupling=args.coupling,
    )
    if args.json:
        print(json.dumps(result.metrics, indent=2, sort_keys=True))
    else:
        for key, value in result.metrics.items():
            print(f"{key:>24}: {value}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from optislip.cosim import run_campaign

    run_campaign(
        args.scenarios,
        workers=args.workers,
        scheduler=args.scheduler,
        out_dir=Path(args.out),
        fmi_version=args.fmi,
        log=print,
    )
    return 0


def _cmd_ssp(args: argparse.Namespace) -> int:
    from optislip.cosim.ssp import write_ssp

    path = write_ssp(args.scenario, controller=args.controller, estimator=args.estimator, out_path=args.out, log=print)
    print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``optislip`` command."""
    parser = argparse.ArgumentParser(prog="optislip", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("build", help="compile every FMU of the project")
    p.add_argument("--out", default="build/fmus", help="output folder (default build/fmus)")
    p.add_argument("--fmi", type=_fmi_versions, default=(2, 3), help="2, 3 or all (default all)")
    p.set_defaults(func=_cmd_build)

    p = sub.add_parser("train", help="generate the dataset and train the MLP estimator")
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
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate", help="Table I: RMSE of a model on the dataset splits")
    p.add_argument("--model", default=None, help="ONNX model (default: the shipped model)")
    p.add_argument("--config", default=None, help="dataset config (default: the model's own)")
    p.add_argument("--out", default="results", help="output folder (default results/)")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("export", help="wrap an MLP-shaped ONNX model as a co-simulation FMU")
    p.add_argument("model", help="ONNX file")
    p.add_argument("--out", default=None, help="FMU path (default <name>.fmu)")
    p.add_argument("--fmi", type=_fmi_version, default=2, help="2 or 3 (default 2)")
    p.add_argument("--name", default="slip_estimator", help="model identifier (default slip_estimator)")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("simulate", help="run one scenario")
    p.add_argument("scenario", help="built-in scenario name, TOML file or SSP file")
    p.add_argument("--controller", choices=["none", "pi", "smc"], default="smc")
    p.add_argument("--estimator", default="mlp", help="mlp, rls, oracle or the path of an estimator FMU")
    p.add_argument("--fmi", type=_fmi_version, default=2)
    p.add_argument("--out", default=None, help="folder for the time series (CSV) and a plot")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--coupling", choices=["gauss-seidel", "jacobi"], default=None,
                   help="master coupling scheme (default gauss-seidel, or the SSP package's)")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("campaign", help="run the paper's experiments (Tables II and III)")
    p.add_argument("--scenarios", default="paper", help="paper, NAME,NAME,... or a folder of TOML files")
    p.add_argument("--workers", type=int, default=1, help="local worker processes")
    p.add_argument("--scheduler", default=None,
                   help="address of a Dask scheduler, or local (a loopback-only LocalCluster of --workers processes)")
    p.add_argument("--out", default="results", help="output folder (default results/)")
    p.add_argument("--fmi", type=_fmi_version, default=2)
    p.set_defaults(func=_cmd_campaign)

    p = sub.add_parser("ssp", help="write an SSP 1.0 package of the closed-loop system")
    p.add_argument("scenario")
    p.add_argument("--controller", choices=["pi", "smc"], default="smc")
    p.add_argument("--estimator", default="mlp", help="mlp, rls or the path of an estimator FMU")
    p.add_argument("--out", default=None, help="SSP path (default <scenario>.ssp)")
    p.set_defaults(func=_cmd_ssp)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``optislip`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"optislip {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        from optislip.cosim.master import FMUCallError

        if not isinstance(exc, FMUCallError):
            raise
        print(f"optislip {args.command}: FMU error: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
