"""Pipeline configuration: one TOML file, overlaid on the paper's defaults, strictly validated.

``load_config(path)`` reads ``estimator/configs/paper.toml`` (the paper's values, the default), overlays the
keys of ``path`` and validates the result. Every problem found (unknown key, wrong type, impossible value)
is collected and reported in one :class:`ConfigError` that names the file, each key, its value and what was
expected.
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any, Callable

from optislip.common.toml_input import TomlInputError, read_toml

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "paper.toml"


class ConfigError(ValueError):
    """A configuration file has one or more problems (all listed in the message)."""


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    """An int or float (not a bool) that converts to a float: TOML integers like 9**400 do not."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        float(v)
    except OverflowError:
        return False
    return True


def _int(min_value: int | None = None) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        if not _is_int(v):
            return "an integer"
        if min_value is not None and v < min_value:
            return f"an integer >= {min_value}"
        return None

    return check


def _float(min_value: float | None = None, *, strict: bool = False, max_value: float | None = None,
           allow_inf: bool = False) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        rel = ">" if strict else ">="
        bounds = []
        if min_value is not None:
            bounds.append(f"{rel} {min_value}")
        if max_value is not None:
            bounds.append(f"< {max_value}")
        expected = "a number" + (" " + " and ".join(bounds) if bounds else "")
        if not _is_num(v) or math.isnan(v) or (math.isinf(v) and not allow_inf):
            return expected
        if min_value is not None and (v <= min_value if strict else v < min_value):
            return expected
        if max_value is not None and v >= max_value:
            return expected
        return None

    return check


def _choice(*options: str) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if v in options else "one of " + ", ".join(repr(o) for o in options)

    return check


def _interval(positive: bool = False) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        expected = "[low, high] with finite low <= high" + (" and low > 0" if positive else "")
        if not isinstance(v, list) or len(v) != 2 or not all(_is_num(x) and math.isfinite(x) for x in v):
            return expected
        if v[0] > v[1]:
            return expected + " (this interval is empty)"
        if positive and v[0] <= 0:
            return expected
        return None

    return check


def _open_range(v: Any) -> str | None:
    expected = "[low, high] with 0 <= low < high <= 1"
    if not isinstance(v, list) or len(v) != 2 or not all(_is_num(x) for x in v):
        return expected
    if not (0.0 <= v[0] < v[1] <= 1.0):
        return expected
    return None


def _direction(v: Any) -> str | None:
    if not isinstance(v, list) or len(v) != 3 or not all(_is_int(x) and x in (-1, 1) for x in v):
        return "three entries, each 1 or -1"
    return None


def _split(v: Any) -> str | None:
    expected = "[train, validation, test] fractions >= 0 summing to 1, train > 0"
    if not isinstance(v, list) or len(v) != 3 or not all(_is_num(x) and math.isfinite(x) for x in v):
        return expected
    if any(x < 0 for x in v) or v[0] <= 0 or abs(sum(v) - 1.0) > 1e-9:
        return expected
    return None


def _hidden(v: Any) -> str | None:
    if not isinstance(v, list) or not all(_is_int(x) and x >= 1 for x in v):
        return "a list of layer widths, each an integer >= 1"
    return None


SCHEMA: dict[str, dict[str, Any]] = {
    "dataset": {
        "seed": _int(0),
        "points": _int(2),
        "window": _int(1),
        "stride": _int(1),
        "reference_stride": _int(1),
        "noise_std": _float(0.0),
        "n_diag": _int(0),
        "n_hyp": _int(0),
        "split": _split,
        "cube": {
            "c1": _interval(),
            "c2": _interval(positive=True),
            "c3": _interval(),
            "diagonal": _direction,
        },
        "filter": {
            "min_mu_at_1": _float(allow_inf=True),
            "lambda_star_range": _open_range,
        },
    },
    "model": {
        "hidden": _hidden,
        "activation": _choice("relu", "tanh"),
    },
    "training": {
        "seed": _int(0),
        "optimizer": _choice("sgd", "adam"),
        "lr": _float(0.0, strict=True),
        "lr_schedule": _choice("constant", "cosine"),
        "momentum": _float(0.0, max_value=1.0),
        "weight_decay": _float(0.0),
        "loss": _choice("mse"),
        "batch_size": _int(1),
        "epochs": _int(1),
        "patience": _int(0),
        "threads": _int(1),
    },
}


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` laid on top, tables merged key by key (neither argument is modified)."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _check(schema: dict[str, Any], data: Any, prefix: str, problems: list[str]) -> None:
    if not isinstance(data, dict):
        problems.append(f"{prefix or 'top level'}: expected a table, got {data!r}")
        return
    for key in data:
        if key not in schema:
            where = f"[{prefix}]" if prefix else "the top level"
            problems.append(
                f"{prefix + '.' if prefix else ''}{key}: unknown key in {where}; known keys: {', '.join(schema)}"
            )
    for key, rule in schema.items():
        name = f"{prefix}.{key}" if prefix else key
        if key not in data:
            problems.append(f"{name}: missing")
            continue
        if isinstance(rule, dict):
            _check(rule, data[key], name, problems)
        else:
            expected = rule(data[key])
            if expected is not None:
                problems.append(f"{name} = {data[key]!r}: expected {expected}")


def _cross_checks(cfg: dict[str, Any], problems: list[str]) -> None:
    ds = cfg.get("dataset", {}) if isinstance(cfg, dict) else {}
    if not isinstance(ds, dict):
        return
    if _is_int(ds.get("window")) and _is_int(ds.get("points")) and ds["window"] > ds["points"]:
        problems.append(
            f"dataset.window = {ds['window']!r}: expected at most dataset.points = {ds['points']!r} "
            "(a window must fit on one curve)"
        )
    if _is_int(ds.get("n_diag")) and _is_int(ds.get("n_hyp")) and ds["n_diag"] + ds["n_hyp"] < 1:
        problems.append("dataset.n_diag + dataset.n_hyp = 0: expected at least one generated curve")


def validate_config(cfg: dict[str, Any], source: str = "<config>") -> dict[str, Any]:
    """Validate a full configuration dict; raise :class:`ConfigError` listing every problem."""
    problems: list[str] = []
    _check(SCHEMA, cfg, "", problems)
    _cross_checks(cfg, problems)
    if problems:
        raise ConfigError(f"invalid configuration {source}:\n  - " + "\n  - ".join(problems))
    return cfg


def load_config(path: str | Path | None = None) -> dict[str, Any]:
    """The paper's configuration overlaid with the TOML file ``path`` (None: the paper's), validated."""
    with open(DEFAULT_CONFIG, "rb") as fh:
        base = tomllib.load(fh)
    if path is None:
        return validate_config(base, str(DEFAULT_CONFIG))
    path = Path(path)
    try:  # the one safe reader: missing, directory, non-UTF-8, too deep or too large → one named error
        user = read_toml(path, "configuration file")
    except TomlInputError as exc:
        raise ConfigError(str(exc)) from None
    problems: list[str] = []
    # Unknown keys are checked on the user's file itself so the message points at what they wrote.
    _unknown_only(SCHEMA, user, "", problems)
    merged = deep_merge(base, user)
    try:
        validate_config(merged, str(path))
    except ConfigError as exc:
        problems.extend(p for p in str(exc).split("\n  - ")[1:] if p not in problems)
    if problems:
        raise ConfigError(f"invalid configuration {str(path)!r}:\n  - " + "\n  - ".join(problems))
    return merged


def _unknown_only(schema: dict[str, Any], data: dict[str, Any], prefix: str, problems: list[str]) -> None:
    for key, value in data.items():
        name = f"{prefix}.{key}" if prefix else key
        if key not in schema:
            where = f"[{prefix}]" if prefix else "the top level"
            problems.append(f"{name}: unknown key in {where}; known keys: {', '.join(schema)}")
        elif isinstance(schema[key], dict) and isinstance(value, dict):
            _unknown_only(schema[key], value, name, problems)


def config_from_dict(overrides: dict[str, Any]) -> dict[str, Any]:
    """The paper's configuration overlaid with ``overrides`` (a nested dict), validated (for tests, scripts)."""
    with open(DEFAULT_CONFIG, "rb") as fh:
        base = tomllib.load(fh)
    problems: list[str] = []
    _unknown_only(SCHEMA, overrides, "", problems)
    merged = deep_merge(base, overrides)
    try:
        validate_config(merged, "<dict>")
    except ConfigError as exc:
        problems.extend(p for p in str(exc).split("\n  - ")[1:] if p not in problems)
    if problems:
        raise ConfigError("invalid configuration <dict>:\n  - " + "\n  - ".join(problems))
    return merged
