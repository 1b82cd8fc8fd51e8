"""The project's FMUs by name: the plain models compiled by ``cosim.build`` and the generated estimator FMUs
exported by ``cosim.export`` from the shipped ONNX model.

This module sits above both (``cosim.build`` never imports the exporter): :func:`ensure_fmus` gives cached
FMU files for the master, :func:`build_all` lays out every FMU for ``optislip build``.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterable

from optislip import fmu_sources
from optislip.cosim import build
from optislip.cosim.build import Log
from optislip.cosim.platforms import parse_platforms as platforms_of

__all__ = ["build_all", "ensure_fmus"]


def _is_generated(name: str) -> bool:
    return build.load_model(build.SOURCES_ROOT / name).generated


def build_all(out_dir: str | os.PathLike, fmi_versions: Iterable[int] = (2, 3), log: Log = print, *,
              estimators: bool = True, platforms: str | Iterable[str] | None = None) -> dict[tuple[str, int], Path]:
    """Build every FMU of the project into ``out_dir/fmi2/<name>.fmu`` and ``out_dir/fmi3/<name>.fmu``.

    The plain models of ``fmu_sources`` are compiled by ``cosim.build``; then, unless ``estimators`` is
    false, ``cosim.export.build_project_estimators`` adds the generated estimator FMUs. ``platforms``:
    ``native`` (default), ``all`` or target names (``cosim.platforms.parse_platforms``).
    Returns ``{(name, fmi_version): path}``.
    """
    out_dir = Path(out_dir)
    versions = tuple(fmi_versions)
    for v in versions:
        build.check_version(v)
    targets = platforms_of(platforms)  # checked before anything is built
    jobs = [(name, v) for v in versions for name in build.plain_model_names()]
    results: dict[tuple[str, int], Path] = {}

    def one(job: tuple[str, int]) -> Path:
        name, v = job
        return build.build_fmu(build.SOURCES_ROOT / name, out_dir / f"fmi{v}" / f"{name}.fmu", v, log=log,
                               platforms=targets)

    with ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        for job, path in zip(jobs, pool.map(one, jobs)):
            results[job] = path
    if estimators:
        from optislip.cosim import export

        results.update(export.build_project_estimators(out_dir, versions, log, platforms=targets) or {})
    return results


def ensure_fmus(names: Iterable[str] | str, fmi_version: int, cache_dir: str | os.PathLike | None = None,
                log: Log = None) -> dict[str, Path]:
    """Paths of the named FMUs for one FMI version, built on first use and cached by content hash.

    The cache (``cache_dir``, else ``$OPTISLIP_CACHE``, else ``~/.cache/optislip``) holds
    ``fmi<v>/<name>-<hash>.fmu``; any change of the sources, model.toml, generated sources or
    resources gives a new hash and a rebuild. Safe when several processes build at once (each
    builds into its own temporary file, then renames atomically). Generated models are exported from the
    shipped ONNX model by ``cosim.export.ensure_estimator_fmu``, which keys its own cache on the model.
    """
    build.check_version(fmi_version)
    names = [names] if isinstance(names, str) else list(names)
    known = fmu_sources.model_names()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown FMU name(s) {unknown}: expected some of {known}")
    cache = Path(cache_dir) if cache_dir is not None else build.default_cache_dir()
    out: dict[str, Path] = {}
    for name in names:
        if _is_generated(name):
            from optislip.cosim import export

            out[name] = Path(export.ensure_estimator_fmu(None, fmi_version, cache_dir=cache, identifier=name, log=log))
        else:
            out[name] = build.ensure_plain_fmu(name, fmi_version, cache, log=log)
    return out
