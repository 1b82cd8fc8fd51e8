"""``optislip train``: one entry for a single training config or a multi-stage recipe.

torch is the optional ``train`` extra; without it the command ends in one line naming the extra to install.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Callable

from .extras import require_torch


def _is_improved_config(config_path: str | Path) -> bool:
    """Whether a TOML config describes the improved estimator (it has a ``[closed_loop]`` table)."""
    path = Path(config_path)
    if not path.is_file():
        return False  # load_config reports the missing file
    with open(path, "rb") as fh:
        try:
            return "closed_loop" in tomllib.load(fh)
        except tomllib.TOMLDecodeError:
            return False  # load_config reports the syntax error


def train(config: str | Path | None = None, recipe: str | Path | None = None, out: str | Path | None = None,
          work: str | Path | None = None, log: Callable[[str], None] = print, domain: str | Path | None = None,
          report: bool = True) -> Path:
    """Train per ``recipe`` (a shipped name such as ``default`` or ``quick``, or a recipe file) or per one
    ``config`` (the paper's by default; a config with a ``[closed_loop]`` table trains the improved estimator);
    returns the model's path. A recipe's stages go to ``work`` (default beside the window cache) and the
    result is copied to ``out`` if given; a config's model goes to ``out`` (default the paper model
    ``models/paper_mlp.onnx``, or ``models/candidates/improved.onnx`` for an improved config).

    ``domain``: a domain file (docs/domain.md) a recipe trains on; the recipe and the domain are validated
    before anything trains. Then (``report``) the result and the shipped model are scored on the domain
    (:func:`estimator.domain_report.domain_report`), written beside the model as ``<model>.domain_report.json``
    and ``.md``."""
    if config is not None and recipe is not None:
        raise ValueError("give either --config or --recipe, not both")
    if domain is not None and recipe is None:
        raise ValueError("--domain is for recipes (e.g. --recipe finetune or --recipe default)")
    if recipe is not None:
        from .recipe import check_domain_use, load_recipe

        rec = load_recipe(recipe)
        td = None
        if domain is not None:
            from .domain_data import load_training_domain

            td = load_training_domain(domain)
        check_domain_use(rec, td)
        require_torch()
        from .recipe import run_recipe, shipped_model

        result = run_recipe(rec, work_dir=work, out_path=out, log=log, domain=td)
        if td is not None and report:
            from .domain_report import domain_report

            domain_report({"shipped": shipped_model(), "trained": result}, td,
                          result.with_name(result.stem + ".domain_report"), log=log)
        return result
    require_torch()
    if work is not None:
        raise ValueError("--work is for recipes (their stages and window sets); a single config has none")
    if config is not None and _is_improved_config(config):
        from .improved import train_improved

        return train_improved(config, out if out is not None else "models/candidates/improved.onnx", log=log)
    from .train import train_from_config

    return train_from_config(config, out, log=log)
