"""Training recipes: a model rebuilt from nothing by ordered training stages.

A recipe is a TOML file (the shipped ones are package data in ``estimator/configs/recipes/``)::

    description = "..."
    result = "v13"                 # the stage whose model the recipe makes (default: the last)
    [defaults]                     # improved-config tables every stage starts from
    [[stages]]
    name = "v4b"                   # lower-case letters, digits, "_"
    [[stages]]
    name = "v5"
    [stages.dagger]
    policy = ["v4b"]               # earlier stages' models, by name (also training.init)

Each stage is an improved-estimator config (:func:`estimator.improved.improved_config_from_raw`): the
``[defaults]`` tables with the stage's own tables merged over them. ``training.init`` and ``dagger.policy``
name earlier stages, never files, so a recipe runs the same from a clone or an installed package; the one
other name they may give is ``shipped``, the package's shipped model (``optislip.models.DEFAULT_MODEL``), for
recipes that fine-tune it (a stage cannot be called that).

:func:`run_recipe` trains the stages in order into a work dir: ``<work>/stages/<name>.onnx`` (+ ``.json``) and
``<name>.stamp.json``, a hash of everything the stage's result depends on (its resolved config, the SHA-256
of the models it starts from or runs on-policy, the paper dataset config, the window generator and library
versions). A stage whose stamp matches and whose model still has the recorded SHA-256 is skipped, so an
interrupted run resumes at the first unfinished stage; a changed input retrains that stage and, through the
models' hashes, every stage after it. Closed-loop window sets are cached in ``<work>/windows`` by content.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import shutil
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .config import CONFIG_DIR, deep_merge
from .onnx_model import sha256_file

RECIPE_DIR = CONFIG_DIR / "recipes"
STAMP_FORMAT = "optislip-recipe-stage/1"   # bump when the stamp's meaning changes
_NAME = re.compile(r"[a-z][a-z0-9_]{0,39}")
_STAGE_TABLES = ("paper", "closed_loop", "model", "training", "dagger", "fmu", "domain")
_TOP_KEYS = ("description", "result", "defaults", "stages")
SHIPPED = "shipped"   # the reference to the package's shipped model (models/slip_mlp.onnx)


class RecipeError(ValueError):
    """A recipe file has one or more problems (all listed in the message)."""


@dataclass(frozen=True)
class Stage:
    """One training stage: its name and its improved-config tables (model references are stage names)."""

    name: str
    raw: dict[str, Any]

    def inputs(self) -> list[str]:
        """The earlier stages this one needs: ``training.init`` first, then ``dagger.policy`` in order."""
        out = []
        init = self.raw.get("training", {}).get("init")
        if init is not None:
            out.append(init)
        out += [p for p in _policies(self.raw) if p not in out]
        return out


@dataclass(frozen=True)
class Recipe:
    """An ordered list of stages; ``result`` is the stage whose model the recipe makes."""

    name: str
    source: str
    description: str
    stages: tuple[Stage, ...]
    result: str


def _policies(raw: dict[str, Any]) -> list[str]:
    pol = raw.get("dagger", {}).get("policy", [])
    return pol if isinstance(pol, list) else [pol]


def recipe_names() -> list[str]:
    """The recipes shipped with the package (file stems in ``estimator/configs/recipes``)."""
    return sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))


def recipe_file(recipe: str | Path) -> Path:
    """The file of a recipe given by shipped name (``quick``, ``default``) or as a path to a TOML file."""
    text = str(recipe)
    if _NAME.fullmatch(text):
        path = RECIPE_DIR / f"{text}.toml"
        if path.is_file():
            return path
    path = Path(recipe)
    if text.endswith(".toml") and path.is_file():
        return path
    raise RecipeError(f"recipe {text!r}: expected a shipped recipe name ({', '.join(recipe_names())}) or the "
                      "path of an existing .toml recipe file")


def load_recipe(recipe: str | Path) -> Recipe:
    """Read and validate a recipe (shipped name or path); one :class:`RecipeError` lists every problem."""
    from .improved import improved_config_from_raw

    path = recipe_file(recipe)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"recipe {str(path)!r} is not valid TOML: {exc}") from None
    problems = [f"{k}: unknown key (known: {', '.join(_TOP_KEYS)})" for k in raw if k not in _TOP_KEYS]
    defaults = raw.get("defaults", {})
    if not isinstance(defaults, dict):
        problems.append(f"defaults = {defaults!r}: expected a table of improved-config tables")
        defaults = {}
    stages_raw = raw.get("stages")
    if not isinstance(stages_raw, list) or not stages_raw or not all(isinstance(s, dict) for s in stages_raw):
        problems.append("stages: expected one or more [[stages]] tables")
        stages_raw = []
    stages: list[Stage] = []
    seen: set[str] = set()
    for i, st in enumerate(stages_raw):
        name = st.get("name")
        where = f"stages[{i}]" + (f" ({name})" if isinstance(name, str) and _NAME.fullmatch(name) else "")
        if not (isinstance(name, str) and _NAME.fullmatch(name)):
            problems.append(f"{where}.name = {name!r}: expected lower-case letters, digits and '_' "
                            "(at most 40, starting with a letter)")
            continue
        if name in seen:
            problems.append(f"{where}.name = {name!r}: a stage of that name comes earlier")
            continue
        if name == SHIPPED:
            problems.append(f"{where}.name = {name!r}: reserved for the shipped model; choose another name")
            continue
        for k in st:
            if k != "name" and k not in _STAGE_TABLES:
                problems.append(f"{where}.{k}: unknown key (known: name, {', '.join(_STAGE_TABLES)})")
        cfg = deep_merge(defaults, {k: v for k, v in st.items() if k != "name"})
        not_tables = [k for k in _STAGE_TABLES if k in cfg and not isinstance(cfg[k], dict)]
        for k in not_tables:
            problems.append(f"{where}.{k} = {cfg[k]!r}: expected a table")
        if not_tables:
            seen.add(name)
            continue
        stage = Stage(name, cfg)
        init = cfg.get("training", {}).get("init")
        refs = ([("training.init", init)] if init is not None else []) + \
            [("dagger.policy", p) for p in _policies(cfg)]
        bad_refs = False
        for key, ref in refs:
            if not (isinstance(ref, str) and (ref in seen or ref == SHIPPED)):
                problems.append(f"{where}.{key} = {ref!r}: expected the name of an earlier stage "
                                f"({', '.join(sorted(seen)) or 'there is none'}) or {SHIPPED!r}")
                bad_refs = True
        if not bad_refs:
            # Validate the whole stage now, before hours of training (its input models do not exist yet).
            try:
                improved_config_from_raw(cfg, f"{path} {where}", check_files=False)
            except ValueError as exc:
                problems.append(str(exc))
        seen.add(name)
        stages.append(stage)
    result = raw.get("result", stages[-1].name if stages else None)
    if stages and result not in seen:
        problems.append(f"result = {result!r}: expected the name of a stage ({', '.join(s.name for s in stages)})")
    description = raw.get("description", "")
    if not isinstance(description, str):
        problems.append(f"description = {description!r}: expected a string")
    if problems:
        raise RecipeError(f"invalid recipe {str(path)!r}:\n  - " + "\n  - ".join(problems))
    # A stage after the result is never needed; keep only what the result depends on, in order.
    end = [s.name for s in stages].index(result) + 1
    return Recipe(path.stem, str(path), description, tuple(stages[:end]), result)


def _library_versions() -> dict[str, str]:
    import numpy
    import onnx
    import torch

    return {"numpy": numpy.__version__, "torch": torch.__version__, "onnx": onnx.__version__}


def stage_stamp(stage: Stage, model_of: Callable[[str], Path], domain: Any = None) -> str:
    """The hash of every input of ``stage``: its config with each referenced stage replaced by the SHA-256 of
    that stage's model (``model_of(name)``), the SHA-256 of the paper dataset config file's content, the window
    generator, trainer and library versions, and the training domain's digest (``domain``, a
    :class:`estimator.domain_data.TrainingDomain`; none: the stamp of a recipe without a domain)."""
    from .data_sources import GENERATOR_VERSION
    from .improved import TRAINER_VERSION

    cfg = copy.deepcopy(stage.raw)
    if cfg.get("training", {}).get("init") is not None:
        cfg["training"]["init"] = sha256_file(model_of(cfg["training"]["init"]))
    if "dagger" in cfg:
        cfg["dagger"]["policy"] = [sha256_file(model_of(p)) for p in _policies(cfg)]
    # the file improved_config_from_raw reads (absolute, from the working directory, else a shipped config)
    paper = Path(cfg.get("paper", {}).get("config", "paper.toml"))
    paper = paper if paper.is_absolute() or paper.is_file() else CONFIG_DIR / paper
    doc = {"format": STAMP_FORMAT, "config": cfg, "generator": GENERATOR_VERSION, "trainer": TRAINER_VERSION,
           "paper_config_sha256": sha256_file(paper) if paper.is_file() else None,
           "versions": _library_versions()}
    if domain is not None:
        doc["domain"] = domain.digest
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def default_work_dir(recipe: Recipe, domain: Any = None) -> Path:
    """``<window cache>/../recipes/<recipe name>``: beside the window cache, outside the repository (a recipe
    file whose name is not a stage-like name needs an explicit work dir); with a training domain
    ``<recipe name>_domain_<16 hex digits of its digest>`` (never the domain's own text)."""
    from .data_sources import window_cache_dir

    if not _NAME.fullmatch(recipe.name):
        raise RecipeError(f"recipe file name {recipe.name!r}: no default work dir for it (expected lower-case "
                          "letters, digits and '_'); give one (--work DIR)")
    name = recipe.name if domain is None else f"{recipe.name}_domain_{domain.digest[:16]}"
    return window_cache_dir().parent / "recipes" / name


def _stage_done(onnx: Path, stamp_path: Path, stamp: str) -> bool:
    if not (onnx.is_file() and stamp_path.is_file()):
        return False
    try:
        rec = json.loads(stamp_path.read_text())
    except (OSError, ValueError):
        return False
    return rec.get("stamp") == stamp and rec.get("onnx_sha256") == sha256_file(onnx)


def check_domain_use(rec: Recipe, domain: Any) -> None:
    """A recipe whose stages have a ``[domain]`` table needs a domain (``RecipeError`` otherwise)."""
    needs = [s.name for s in rec.stages if "domain" in s.raw]
    if needs and domain is None:
        raise RecipeError(f"recipe {rec.name!r}: stages {', '.join(needs)} train on a user's domain (a [domain] "
                          "table): give the domain file (optislip train --domain FILE)")


def run_recipe(recipe: str | Path | Recipe, work_dir: str | Path | None = None, out_path: str | Path | None = None,
               log: Callable[[str], None] = print, cache_dir: str | Path | None = None, domain: Any = None) -> Path:
    """Train every stage of ``recipe`` in order into ``work_dir`` (None: :func:`default_work_dir`), skipping
    the stages already done with the same inputs; copy the result model and its JSON to ``out_path`` if given.
    Window sets go to ``cache_dir`` (None: ``<work>/windows``). ``domain``: a domain file or a loaded
    :class:`estimator.domain_data.TrainingDomain` (its plants give the closed-loop and on-policy windows, see
    :func:`estimator.data_sources.build_training_data`). Returns the result model's path."""
    from .improved import improved_config_from_raw, train_improved

    rec = recipe if isinstance(recipe, Recipe) else load_recipe(recipe)
    if domain is not None and not hasattr(domain, "digest"):
        from .domain_data import load_training_domain

        domain = load_training_domain(domain)   # DomainError (every problem) before anything trains
    check_domain_use(rec, domain)
    outer = log

    def log(line: str) -> None:   # every progress line carries the wall-clock time
        outer(f"{time.strftime('%H:%M:%S')} {line}")

    if out_path is not None and Path(out_path).suffix != ".onnx":
        raise RecipeError(f"output path must end in .onnx, got {str(out_path)!r}")
    work = Path(work_dir) if work_dir is not None else default_work_dir(rec, domain)
    stages_dir = work / "stages"
    stages_dir.mkdir(parents=True, exist_ok=True)
    windows = Path(cache_dir) if cache_dir is not None else work / "windows"

    def model_of(name: str) -> Path:
        return shipped_model() if name == SHIPPED else stages_dir / f"{name}.onnx"

    n = len(rec.stages)
    t_recipe = time.perf_counter()
    log(f"recipe {rec.name} ({rec.source}): {n} stages -> {rec.result}; work dir {work}")
    if domain is not None:
        log(f"domain {domain.domain.name}, SHA-256 {domain.sha256}: {domain.summary()}")
    for i, stage in enumerate(rec.stages, 1):
        tag = f"[stage {i}/{n} {stage.name}]"
        onnx, stamp_path = model_of(stage.name), stages_dir / f"{stage.name}.stamp.json"
        stamp = stage_stamp(stage, model_of, domain)
        if _stage_done(onnx, stamp_path, stamp):
            log(f"{tag} done before with the same inputs ({sha256_file(onnx)[:16]}): skipped")
            continue
        stamp_path.unlink(missing_ok=True)   # the old result is no longer this stage's
        t0 = time.perf_counter()
        log(f"{tag} training (after {stage.inputs() or 'nothing'})")
        cfg = improved_config_from_raw(stage.raw, f"{rec.source} stage {stage.name}",
                                       model_path=lambda ref: str(model_of(ref)), domain=domain)

        def stage_log(line: str, tag: str = tag) -> None:
            log(f"{tag} {line}")

        train_improved(cfg, onnx, log=stage_log, cache_dir=windows)
        digest = sha256_file(onnx)
        _write_json(stamp_path, {"stage": stage.name, "stamp": stamp, "onnx_sha256": digest,
                                 "seconds": time.perf_counter() - t0})
        log(f"{tag} done in {time.perf_counter() - t0:.0f} s: {onnx.name} sha256 {digest}")
    result = model_of(rec.result)
    log(f"recipe {rec.name}: {rec.result} sha256 {sha256_file(result)} ({time.perf_counter() - t_recipe:.0f} s)")
    if out_path is not None:
        out = Path(out_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        _copy_atomic(result.with_suffix(".json"), out.with_suffix(".json"))
        _copy_atomic(result, out)
        log(f"wrote {out} and {out.with_suffix('.json')}")
        return out
    return result


def shipped_model() -> Path:
    """The shipped model a recipe's ``shipped`` stands for."""
    from optislip.models import DEFAULT_MODEL

    return Path(DEFAULT_MODEL)


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)


def _copy_atomic(src: Path, dst: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=dst.parent, suffix=dst.suffix)
    os.close(fd)
    try:
        shutil.copyfile(src, tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, dst)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
