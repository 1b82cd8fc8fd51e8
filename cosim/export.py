"""ONNX → co-simulation FMU: the trained slip MLP as a self-contained estimator FMU (no Python, no runtime).

:func:`export_estimator_fmu` reads the ONNX graph (``estimator.codegen``), generates ``network.h`` (the
network as C with its weights) and ``estimator_config.h`` (window length P and training envelope), and
builds ``fmu_sources/slip_estimator`` around them with :func:`cosim.build.build_fmu`. The FMU carries the
ONNX file itself and a manifest (ONNX SHA-256, P and input layout, training input ranges, training
summary, optislip version) in ``resources/``, the SHA-256 also in the model description, and an
integrator's guide in ``documentation/index.html``.

The ONNX file is untrusted: it is read once (``onnx_guard.read_onnx_bytes``, size-capped), checked once,
lowered once; the C, the SHA-256 and the FMU's copy of the model all come from those bytes. Strings from the
model reach C, XML and HTML only through ``optislip.common.escape``. The guid / instantiationToken is
:func:`instantiation_token` of the ONNX SHA-256 and the interface, so different networks never share one.

:func:`build_project_estimators` is what ``optislip build`` (``cosim.fmus.build_all``) calls: it exports the
shipped model (``models.DEFAULT_MODEL``) as ``slip_estimator.fmu``. :func:`ensure_estimator_fmu` gives a
cached build for any ONNX file (``cosim.fmus.ensure_fmus`` uses the same route for the shipped model).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from optislip.common import escape
from optislip.estimator import codegen
from optislip.estimator.onnx_guard import parse_onnx_untrusted, read_onnx_bytes
from optislip.estimator.inversion import (LOCK_SLIP, MU_BRAKING_MIN, MU_FREE, MU_MAX, MU_TORQUE_BRAKING,
                                          PLAUSIBILITY_PAIRS, SLIP_NOISE, STATUS_LOG_INTERVAL, STATUS_TEXT)
from optislip.estimator.onnx_model import declared_start_values, min_window_pairs

Log = Callable[[str], None] | None

#: The status enumeration as documented (estimator.inversion.STATUS_TEXT, the FMU's own log texts).
STATUS_DOC = dict(STATUS_TEXT)

ESTIMATOR_DIR_NAME = "slip_estimator"
MANIFEST_NAME = "estimator_manifest.json"
MANIFEST_FORMAT = "optislip-estimator-fmu/1"
ONNX_RESOURCE = "model.onnx"
LAYOUT = "interleaved: x = (lambda_1, mu_1, lambda_2, mu_2, ..., lambda_P, mu_P), oldest first"

__all__ = [
    "export_estimator_fmu",
    "build_project_estimators",
    "ensure_estimator_fmu",
    "read_estimator_metadata",
    "estimator_config_h",
    "instantiation_token",
    "MANIFEST_NAME",
]


def _log(log: Log, msg: str) -> None:
    if log is not None:
        log(msg)


def optislip_version() -> str:
    """The optislip version (the one source: ``optislip.common.metadata.__version__``)."""
    from optislip.common.metadata import __version__

    return __version__


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ------------------------------------------------------------------------------------------- metadata


#: Most characters of a domain summary carried into the FMU (manifest, documentation, annotation).
DOMAIN_SUMMARY_MAX = 2000


def domain_provenance(props: Mapping[str, str], onnx_path: Path) -> dict[str, str] | None:
    """The training domain a model declares (metadata props ``domain_sha256``, ``domain_summary``; written by
    ``estimator.improved`` for ``optislip train --domain``), or None. The SHA-256 must be 64 lower-case hex
    digits (ValueError otherwise); the summary is untrusted text: capped here, escaped by each target."""
    sha = props.get("domain_sha256")
    if sha is None:
        if "domain_summary" in props:
            raise ValueError(f"ONNX model {escape.safe_label(onnx_path.name)!r} declares domain_summary without "
                             "domain_sha256")
        return None
    if not re.fullmatch(r"[0-9a-f]{64}", sha):
        raise ValueError(f"ONNX model {escape.safe_label(onnx_path.name)!r} declares domain_sha256 = "
                         f"{escape.safe_label(sha, 72)!r}: expected 64 lower-case hexadecimal digits")
    return {"sha256": sha, "summary": str(props.get("domain_summary", ""))[:DOMAIN_SUMMARY_MAX]}


def read_estimator_metadata(onnx_path: str | os.PathLike, metadata_path: str | os.PathLike | None = None,
                            *, onnx_sha256: str | None = None) -> dict[str, Any] | None:
    """The training metadata JSON of an ONNX model (``<name>.json`` beside it unless given), or None.

    ``onnx_sha256``: the model's SHA-256 when the caller has already read it (the file is not read again).
    Raises ValueError when the JSON exists but contradicts the ONNX file (SHA-256, window length, layout).
    """
    onnx_path = Path(onnx_path)
    mpath = Path(metadata_path) if metadata_path is not None else onnx_path.with_suffix(".json")
    if not mpath.is_file():
        if metadata_path is not None:
            raise FileNotFoundError(f"metadata file {str(mpath)!r} does not exist")
        return None
    try:
        meta = json.loads(mpath.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"metadata {str(mpath)!r} is not readable JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"metadata {str(mpath)!r}: expected a JSON object, got {type(meta).__name__}")
    sha = meta.get("onnx_sha256")
    actual = onnx_sha256 or (_sha256(onnx_path) if sha is not None else None)
    if sha is not None and sha != actual:
        raise ValueError(f"metadata {str(mpath)!r} describes an ONNX file with SHA-256 {str(sha)[:80]!r}, but "
                         f"{str(onnx_path)!r} has {actual}: the model and its metadata do not match")
    return meta


def _window_and_envelope(program: codegen.NetworkProgram, meta: dict | None, onnx_path: Path,
                         props: Mapping[str, str]) -> tuple[int, dict[str, list[float]] | None, int]:
    """P from the ONNX input width (checked against the metadata and the model's metadata_props ``props``),
    the training envelope (or None) and the minimum window fill the model estimates from
    (``estimator.onnx_model.min_window_pairs``)."""
    width = program.n_inputs
    shape = list(program.input_shape)
    if width % 2 or width < 2:
        raise ValueError(f"ONNX model {str(onnx_path)!r} takes {width} inputs (input shape {shape}); an estimator "
                         "takes 2P inputs (lambda_1, mu_1, ..., lambda_P, mu_P), an even number >= 2: expected "
                         "shape [N, 2P]")
    if len(shape) != 2 or shape[0] not in ("N", 1):
        raise ValueError(f"ONNX model {str(onnx_path)!r} has input shape {shape}; expected [N, {width}] "
                         f"(batch, 2P features: P = {width // 2} interleaved (lambda, mu) pairs)")
    if program.n_outputs != 1:
        raise ValueError(f"ONNX model {str(onnx_path)!r} gives {program.n_outputs} outputs (output shape "
                         f"{list(program.output_shape)}); an estimator gives exactly one (the optimal slip): "
                         "expected shape [N, 1]")
    window = width // 2
    if "window" in props and props["window"].strip() != str(window):
        raise ValueError(f"ONNX model {str(onnx_path)!r} declares window = {props['window'][:40]!r} pairs in its "
                         f"metadata_props but takes {width} inputs (input shape {shape}, P = {window}); "
                         "expected 2P inputs")
    if "layout" in props and not props["layout"].replace(" ", "").startswith("lam_1,mu_1"):
        raise ValueError(f"ONNX model {str(onnx_path)!r} declares input layout {props['layout'][:80]!r}; the FMU "
                         f"feeds {LAYOUT!r}")
    min_pairs = min_window_pairs(props, window, onnx_path)
    if window > 512:
        raise ValueError(f"ONNX model {str(onnx_path)!r} needs a window of P = {window} pairs; the estimator FMU "
                         "holds at most 512 (fmu_sources/slip_estimator/model.toml, window_lam size)")
    envelope = None
    if meta is not None:
        inp = meta.get("input", {})
        pairs = inp.get("window_pairs")
        if pairs is not None and pairs != window:
            raise ValueError(f"metadata says P = {pairs} pairs but ONNX model {str(onnx_path)!r} takes {width} "
                             f"inputs (P = {window}); expected 2P inputs")
        meta_min = inp.get("min_window_pairs")
        if meta_min is not None and meta_min != min_pairs:
            raise ValueError(f"metadata says min_window_pairs = {meta_min!r} but ONNX model {str(onnx_path)!r} "
                             f"declares {min_pairs} (its metadata_props; P = {window} when absent)")
        layout = inp.get("layout")
        if layout is not None and not ("interleaved" in layout and "oldest first" in layout):
            raise ValueError(f"metadata input layout {layout!r} is not supported; the FMU feeds {LAYOUT!r}")
        order = inp.get("order")
        if order is not None and list(order) != ["lambda", "mu"]:
            raise ValueError(f"metadata input order {order!r} is not supported; expected ['lambda', 'mu']")
        ranges = meta.get("training_input_ranges")
        if ranges is not None:
            try:
                envelope = {k: [float(ranges[k][0]), float(ranges[k][1])] for k in ("lambda", "mu")}
            except (KeyError, TypeError, IndexError, ValueError) as exc:
                raise ValueError(f"metadata training_input_ranges = {ranges!r}: expected "
                                 "{'lambda': [min, max], 'mu': [min, max]}") from exc
            for k, (lo, hi) in envelope.items():
                if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                    raise ValueError(f"metadata training_input_ranges[{k!r}] = {[lo, hi]}: expected finite "
                                     "min <= max")
    return window, envelope, min_pairs


def estimator_config_h(window: int, envelope: Mapping[str, list[float]] | None,
                       min_window_pairs: int | None = None) -> str:
    """``estimator_config.h``: P, the minimum window fill (default P) and the training input ranges
    (``EST_HAS_ENVELOPE`` 0: none; kept for reference: validity uses the physical checks of model.c)."""
    lines = ["/* estimator_config.h: generated by optislip cosim/export.py; do not edit. */",
             "#ifndef OPTISLIP_ESTIMATOR_CONFIG_H", "#define OPTISLIP_ESTIMATOR_CONFIG_H", "",
             f"#define EST_WINDOW_PAIRS {int(window)}",
             f"#define EST_MIN_WINDOW_PAIRS {int(window if min_window_pairs is None else min_window_pairs)}"]
    if envelope is None:
        lines.append("#define EST_HAS_ENVELOPE 0 /* no training ranges given */")
    else:
        lines.append("#define EST_HAS_ENVELOPE 1 /* training input ranges of the metadata JSON (not enforced) */")
        lines.append(f"#define EST_LAMBDA_MIN {float(envelope['lambda'][0])!r}")
        lines.append(f"#define EST_LAMBDA_MAX {float(envelope['lambda'][1])!r}")
        lines.append(f"#define EST_MU_MIN {float(envelope['mu'][0])!r}")
        lines.append(f"#define EST_MU_MAX {float(envelope['mu'][1])!r}")
    lines += ["", "#endif", ""]
    return "\n".join(lines)


#: Training-envelope keys of the closed-loop data set configuration, with their meaning and unit.
_ENVELOPE_KEYS = (("mass", "mass carried by the braked wheel", "kg"), ("inertia", "wheel inertia", "kg m2"),
                  ("radius", "wheel radius", "m"), ("v0", "initial speed", "m/s"),
                  ("lambda_star_range", "optimal slip of the surfaces", "1"),
                  ("c1", "Burckhardt c1", "1"), ("c2", "Burckhardt c2", "1"), ("c3", "Burckhardt c3", "1"),
                  ("mf_B", "Magic Formula B", "1"), ("mf_C", "Magic Formula C", "1"), ("mf_D", "Magic Formula D", "1"),
                  ("mf_E", "Magic Formula E", "1"), ("max_segments", "surface segments per run, at most", ""),
                  ("speed_noise_std", "speed sensor noise (std)", "m/s"),
                  ("wheel_speed_noise_std", "wheel-speed sensor noise (std)", "rad/s"))


def _training_config(meta: dict | None) -> dict:
    """The configuration the model was trained with: ``improved_config`` (the closed-loop retraining) when
    the metadata has one, else ``config``."""
    if not isinstance(meta, dict):
        return {}
    cfg = meta.get("improved_config") or meta.get("config") or {}
    return cfg if isinstance(cfg, dict) else {}


def training_envelope_rows(meta: dict | None) -> list[tuple[str, str]]:
    """(quantity, range) rows of the training envelope (vehicle, speeds, surfaces) from the metadata; [] when
    it gives none. Values are JSON text; the caller escapes them for its target."""
    cfg = _training_config(meta)
    data = cfg.get("closed_loop") or cfg.get("dataset") or {}
    if not isinstance(data, dict):
        return []
    rows = []
    for key, what, unit in _ENVELOPE_KEYS:
        if key in data:
            rows.append((f"{what} ({key}{', ' + unit if unit else ''})", json.dumps(data[key])[:200]))
    return rows


def network_layers_text(program: codegen.NetworkProgram) -> str:
    """The network as compiled, from the graph: its input and output widths and its dense layers in order."""
    dense = [f"{st.n_in}->{st.n_out}" for st in program.steps if st.kind == "dense"]
    ops = sorted({st.op or st.kind for st in program.steps if st.kind != "dense"})
    return (f"{program.n_inputs} inputs, {program.n_outputs} output; dense layers {', '.join(dense)}"
            + (f"; other operations: {', '.join(ops)}" if ops else ""))


def _training_summary(meta: dict | None) -> dict[str, Any] | None:
    if meta is None:
        return None
    cfg = _training_config(meta)
    ds, mdl, tr = cfg.get("dataset", {}) or {}, cfg.get("model", {}) or {}, cfg.get("training", {}) or {}
    summary = {
        "config_file": meta.get("config_file"),
        "architecture": {"hidden": mdl.get("hidden"), "activation": mdl.get("activation")},
        "dataset": {k: ds.get(k) for k in ("seed", "points", "window", "noise_std", "n_diag", "n_hyp", "split")
                    if k in ds},
        "training": {k: tr.get(k) for k in ("optimizer", "lr", "momentum", "loss", "batch_size", "epochs",
                                            "patience", "seed") if k in tr},
        "rmse": (meta.get("metrics") or {}).get("rmse"),
        "onnx_parity": meta.get("onnx_parity"),
        "versions": meta.get("versions"),
    }
    return summary


# ------------------------------------------------------------------------------------------- documentation


def _documentation(identifier: str, fmi_version: int, manifest: dict, model: Any, program: codegen.NetworkProgram
                   ) -> str:
    from optislip.cosim.build import variables_table_html

    esc = escape.html_text  # every string from the model or its metadata is cleaned and escaped here
    env = manifest["envelope"]
    if env is None:
        env_text = "No training input ranges were given with the model."
    else:  # documented, not enforced: the physical checks above decide validity
        env_text = (f"The measured pairs of the training data lay in {env['lambda'][0]:.6g} &le; &lambda; &le; "
                    f"{env['lambda'][1]:.6g} and {env['mu'][0]:.6g} &le; &mu; &le; {env['mu'][1]:.6g}.")
    ts = manifest.get("training_summary") or {}
    prov_rows = [("ONNX file", f"resources/{ONNX_RESOURCE} (original name {manifest['onnx_source_name']})"),
                 ("ONNX SHA-256", manifest["onnx_sha256"]),
                 ("network", "; ".join(program.summary(name=escape.safe_label))),
                 ("precision", f"{program.c_type} ({manifest['network']['parameters']} parameters)"),
                 ("optislip version", manifest["optislip_version"]),
                 ("manifest", f"resources/{MANIFEST_NAME}")]
    prov_rows.insert(3, ("network layers (from the compiled graph)", network_layers_text(program)))
    if ts:
        prov_rows += [("training config", str(ts.get("config_file"))),
                      ("architecture (training configuration)", json.dumps(ts.get("architecture"))),
                      ("dataset", json.dumps(ts.get("dataset"))),
                      ("training", json.dumps(ts.get("training"))),
                      ("RMSE (from the training run)", json.dumps(ts.get("rmse")))]
    else:
        prov_rows.append(("training", "no metadata JSON was found beside the ONNX file"))
    if manifest.get("training_domain"):
        prov_rows += [("training domain file SHA-256", manifest["training_domain"]["sha256"]),
                      ("training domain", manifest["training_domain"]["summary"])]
    prov = "\n".join(f"<tr><th>{esc(k)}</th><td><code>{esc(str(v), DOMAIN_SUMMARY_MAX)}</code></td></tr>"
                      for k, v in prov_rows)
    P = manifest["window_pairs"]
    Pmin = manifest.get("min_window_pairs", P)
    env_rows = manifest.get("training_envelope") or []
    if env_rows:
        env_table = ("<table>" + "".join(f"<tr><th>{esc(k)}</th><td><code>{esc(v)}</code></td></tr>"
                                         for k, v in env_rows) + "</table>")
    else:
        env_table = "<p>The metadata gives no training envelope.</p>"
    status_rows = "\n".join(f"<tr><td>{code}</td><td>{esc(text)}</td><td>{valid}</td></tr>" for code, text, valid in (
        (0, STATUS_DOC[0], "true"), (1, STATUS_DOC[1], "false"), (2, STATUS_DOC[2], "held"),
        (3, STATUS_DOC[3], "false"), (4, STATUS_DOC[4], "false"), (5, STATUS_DOC[5], "false"),
        (6, STATUS_DOC[6], "false"), (7, STATUS_DOC[7], "true")))
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{esc(identifier)}: optimal-slip estimator FMU</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:75em}}table{{border-collapse:collapse}}
td,th{{border:1px solid #999;padding:2px 6px;text-align:left;vertical-align:top}}code{{word-break:break-all}}</style>
</head><body>
<h1>{esc(identifier)}: optimal-slip estimator (FMI {fmi_version}.0 co-simulation)</h1>
<p>{esc(model.description)}</p>
<p>The neural network runs as C code generated from the ONNX file (its weights compiled in, {program.c_type}
precision): the FMU needs no Python, no ONNX Runtime and no other library; it allocates no memory and does
no I/O while stepping. The C sources are in <code>sources/</code>; the ONNX file itself and a manifest are in
<code>resources/</code>.</p>

<h2>Signals and conventions</h2>
<ul>
<li>SI units throughout; slip and friction are dimensionless (unit "1").</li>
<li><code>v_meas</code>: vehicle (ground) speed &ge; 0, m/s (aircraft: INS/GPS or an unbraked wheel).</li>
<li><code>omega_meas</code>: angular speed of the braked wheel &ge; 0, rad/s.</li>
<li><code>brake_torque</code>: the brake torque T<sub>w</sub> &ge; 0 actually applied to the wheel, N.m,
positive when braking, set at each communication point and held over the following step.</li>
<li><code>brake_torque_continuous</code> (parameter, default false): set it to true when
<code>brake_torque</code> is a sampled continuous signal &mdash; a measured brake torque, or the state of a brake
actuator (most aircraft brakes) &mdash; rather than a command held over the step. The torque between two points is
then the straight line between its values there, and the sample of a point is taken in its <code>doStep</code>
(its estimate is read at the next point, whatever order the inputs are set in). Read as held, a torque that
changes along the step is off by about (dT/dt)&middot;h/2 in every (slip, friction) pair, an error that moves
with the slip and tilts the friction slope the network reads: behind a 20 ms actuator on snow it cost 3.6 % of
stopping distance.</li>
<li>Slip &lambda; = (v &minus; r&omega;)/v (0 = free rolling, 1 = locked wheel).</li>
<li><code>normal_force</code>: the wheel's load on the ground N, in newtons. On an aircraft it runs between
about 0.5 and 0.9 of the static load during a rollout; connect it when it is known (strut sensors, the
aircraft model). Its start value 0 means "not connected": the inversion then uses <code>mass</code> &middot;
<code>g</code>. NaN, Inf or a negative value makes the sample unusable (status 3).</li>
<li>Friction from the wheel equation: &mu; = (J d&omega;/dt + T&#772;<sub>w</sub>) / (r N), N =
<code>normal_force</code> if &gt; 0, else M g, with
d&omega;/dt the backward difference of &omega; between samples (low-passed with time constant
<code>derivative_tau</code> if &gt; 0) and T&#772;<sub>w</sub> the mean applied torque since the previous sample.
<code>mass</code>, <code>inertia</code>, <code>radius</code> and <code>g</code> must describe the braked wheel.</li>
<li>Network input: the last P = {P} pairs, {esc(LAYOUT)}; output: the optimal slip &lambda;*.</li>
</ul>

<h2>Call order at each communication point t</h2>
<ol><li>set <code>v_meas</code>, <code>omega_meas</code> (and <code>normal_force</code> if connected) to their
values at t;</li>
<li>read the outputs (<code>slip_opt_hat</code>, <code>valid</code>, <code>status</code>): a due sample is taken
here, from the inputs just set;</li>
<li>set <code>brake_torque</code> to the torque that will actually be applied to the wheel over [t, t + h] (held
constant over the step; the FMU integrates it, so the mean torque between two samples enters &mu;);</li>
<li>call <code>doStep(t, h)</code> with h &le; <code>sample_period</code>.</li></ol>
<p>A master that sets all inputs first and then steps (no read in between) gets the same samples: a due sample is
also taken at the start of <code>doStep</code>. With fmpy, pass the output interval explicitly:
<code>fmpy.simulate_fmu(path, stop_time=T, input=signals, output_interval=0.001)</code> (= sample_period).
Without it fmpy doubles its interval until at most 1000 output points remain (64 ms for the 60 s default
experiment), the FMU is then stepped at that interval and the estimate degrades (status 7, one warning).</p>

<h2>Sampling (<code>sample_period</code>)</h2>
<p>Samples are due at the instants n&middot;T<sub>s</sub> (n = 0, 1, 2, &hellip;; T<sub>s</sub> =
<code>sample_period</code>). A sample is taken at the first communication point t &ge; n&middot;T<sub>s</sub>
(within 10<sup>&minus;9</sup> T<sub>s</sub>), at most one per communication point; the schedule stays anchored to
n&middot;T<sub>s</sub>, so it never drifts. At that point the sample uses the inputs set there: it is taken when the
outputs are first read after the inputs were set, or at the start of <code>doStep</code>, whichever comes
first. Between samples all outputs hold their values.</p>
<ul>
<li>Communication step smaller than T<sub>s</sub> (e.g. 0.1 ms with T<sub>s</sub> = 1 ms): one sample every
T<sub>s</sub>, outputs held in between.</li>
<li>Step equal to T<sub>s</sub>: one sample per communication point.</li>
<li>Step larger than T<sub>s</sub> (e.g. 5 ms): one sample per communication point (the instants in between
are skipped; the derivative and the mean torque use the actual time between samples). The window then spans
P communication steps, not P&middot;T<sub>s</sub>, which is not what the network was trained on (2 ms steps at
T<sub>s</sub> = 1 ms lengthened a stop by 3.4 %): the FMU logs one warning and reports status 7 while the
estimate is otherwise valid. Use a step &le; T<sub>s</sub>.</li>
<li>Step not dividing T<sub>s</sub> (e.g. 0.7 ms): the sample is taken at the first point after each instant;
the time between samples varies (0.7 or 1.4 ms here) and is used exactly.</li>
</ul>
<p>No sample is taken while <code>v_meas</code> &lt; <code>min_speed</code> (the outputs hold). The first sample
(and the first after unusable inputs) only initialises the derivative: P + 1 samples fill the window.</p>

<h2>Validity, status and fallback</h2>
<p><code>valid</code> is true when <code>slip_opt_hat</code> is the network's estimate, i.e. all of:</p>
<ol><li>the window holds {"P pairs (<code>window_fill</code> = P)" if Pmin == P else
f"at least {Pmin} pairs (<code>window_fill</code> &ge; {Pmin}: the model was trained on partial windows at brake "
"onset; until the window is full its missing old positions hold copies of its oldest pair)"};</li>
<li>the latest sample had usable inputs (finite, v &ge; 0, &omega; &ge; 0, mean T<sub>w</sub> &ge; 0,
<code>normal_force</code> &ge; 0);</li>
<li>every pair of the window is physically plausible, judged on the medians over the pair and the
{PLAUSIBILITY_PAIRS - 1} pairs before it (one pair's &mu; carries the differentiated wheel-speed noise, and a
single glitch gives one huge value; a wrong parameter moves every pair): &mu; &le;
{MU_MAX} (no tyre reaches more), &mu; &ge; {MU_BRAKING_MIN} while braking (T&#772;<sub>w</sub>/(r N) &gt;
{MU_TORQUE_BRAKING}), &lambda; &ge; &minus;{SLIP_NOISE} (an unpowered wheel never turns faster than the ground),
and not &lambda; &gt; {SLIP_NOISE} with |&mu;| &lt; {MU_FREE} (a wheel that transmits no force rolls freely);</li>
<li>no parameter fault is latched: implausible pairs that persist (5 in a row, or more than about 1 in 11
over a longer time) mean that <code>mass</code>, <code>inertia</code>, <code>radius</code> or
<code>normal_force</code> does not describe the wheel; the reason is latched until reset, a warning is logged
and the output stays at the fallback (a 1600 kg car mass on a 13.5 t wheel, a radius off by 10 % or an inertia
&times;10 are reported within the first second of braking, before it when the wheel rolls freely first);</li>
<li>the wheel is not locked (&lambda; &ge; {LOCK_SLIP}): every locked pair is (1, T<sub>w</sub>/(r N)) whatever
the surface, so &lambda;* cannot be identified; locked pairs are not entered and the last valid estimate is
held.</li></ol>
<p>Otherwise <code>slip_opt_hat</code> = <code>fallback_slip_opt</code> (the held estimate while locked). A valid
estimate is clamped to [<code>slip_opt_min</code>, <code>slip_opt_max</code>]. <code>status</code> says why:</p>
<table><tr><th>status</th><th>meaning</th><th>valid</th></tr>
{status_rows}
</table>
<p>Each change of <code>valid</code> is logged with its status (category logStatusOK / info), at most one message
per {STATUS_LOG_INTERVAL:g} s of simulated time (the number of changes not logged is given with the next one).
Unusable inputs (NaN, Inf, negative) never enter the window: the sample is dropped, a warning is logged
(category logStatusWarning), the call returns Warning, and the inversion restarts from the next usable sample;
the window itself is kept. The FMU never crashes on such inputs.</p>

<h2>Peak tracking (<code>peak_tracking</code>)</h2>
<p>Set <code>peak_tracking</code> to true when <code>slip_opt_hat</code> is the set-point of a slip controller
and the tyres lie outside the training family below (Magic-Formula aircraft tyres above all). A controller that
tracks the estimate holds the slip still, and a window of pairs at one slip cannot show where the peak of an
unfamiliar curve lies: the network alone then settles at 0.6&ndash;0.9 of the optimal slip. With tracking, the
output is a centre c times (1 + <code>probe_amplitude</code> sin(2&pi; <code>probe_frequency</code> t)), so the
slip sweeps a few per cent either side of c; the pairs are fitted locally by a cubic in the logarithm of the slip
(forgetting time constant <code>tracking_tau</code>; while a maximum is tracked, a prior holds the fit's
curvature near that of a tyre's peak, since the probe alone shows it below the friction's noise), and c moves
(at most 2 per second) to the fitted maximum.
Until a first maximum is found c is at least <code>onset_slip</code> (a low set-point builds the brake torque
slowly), but neither that floor nor the network's estimate lies above 3 / k0, with k0 the initial stiffness of the curve (the steepest friction / slip seen below
slip 0.03: a stiff tyre peaks early, and a set-point far above its peak winds the slip controller up), and a
maximum fitted above the slips seen so far (an extrapolation of the rising side) does not end that onset; after a surface change (the friction leaves the fit, by a jump or a persistent small offset) the fit
restarts and c follows the network until a new maximum is fitted; when the slip runs away beyond twice c, or the
wheel locks, c drops at once to 0.8 c (the set-point was past the peak, where a slip loop rings) and then only
follows the network down until a new maximum is fitted. Below <code>min_speed</code> the output holds the
lower of c and its mean over the last 0.5 s, without the probe (a slip loop rings as the speed falls, and the fit
drifts up the flat side of the peak just before the hold). Keep <code>probe_frequency</code> well below the frequency
at which the slip loop rings (aircraft wheel loops: 4&ndash;7 Hz). On the foreign aircraft-plant bench of the
project (<code>benchmarks/foreign_plant.py</code>, 24 wheels) it brings the stopping distance from +4.2 % behind
the same loop with the true optimal slip to &minus;0.18 % on average under Gauss-Seidel coupling
(worst wheel +0.42 %; +0.43 % under Jacobi); on curves like the
training ones it costs a little (probing), so it is off by default. The probing sinusoid is part of <code>slip_opt_hat</code> by design. Tracking needs
<code>normal_force</code> connected: while it is 0 (not connected) the network's estimate is output untracked and
one warning is logged, because a load that varies during the rollout, read as <code>mass</code> &middot;
<code>g</code>, looks like friction that moves with the slip.</p>

<h2>Training envelope</h2>
<p>The network was trained on simulated braking runs within these ranges (from the training metadata); outside
them (e.g. aircraft wheels, far heavier than the training vehicles) the estimate is an extrapolation.
{env_text}</p>
{env_table}

<h2>State</h2>
<p>The whole state, the window included, is one pointer-free block: get/set FMU state and serialization work,
also across processes.</p>

<h2>Variables</h2>
{variables_table_html(model)}

<h2>Provenance</h2>
<table>
{prov}
</table>
</body></html>
"""


# ------------------------------------------------------------------------------------------- export


def export_estimator_fmu(onnx_path: str | os.PathLike, out_path: str | os.PathLike | None = None,
                         fmi_version: int = 2, identifier: str | None = "slip_estimator", log: Log = print,
                         *, metadata_path: str | os.PathLike | None = None, onnx_bytes: bytes | None = None,
                         platforms: str | Iterable[str] | None = None) -> Path:
    """Export an MLP-shaped ONNX model as a self-contained estimator FMU; return the FMU path.

    Parameters:
        onnx_path: the model; input ``[N, 2P]`` (interleaved lambda/mu pairs, oldest first), one output.
        out_path: the ``.fmu`` to write (default ``./<identifier>.fmu``).
        fmi_version: 2 or 3.
        identifier: the FMU's model identifier (a C identifier; default ``slip_estimator``).
        log: progress lines (None: silent).
        metadata_path: the training metadata JSON (default: ``<onnx name>.json`` beside the model, if any);
            it gives the training input ranges (the validity envelope) and the provenance.
        onnx_bytes: the content of ``onnx_path`` when the caller has read it already (the file is then not
            read again; the bytes are checked like the file's).
        platforms: the binaries' targets (``native``, the default, ``all`` or names; ``cosim.platforms``).

    Raises ``codegen.UnsupportedModelError`` (naming node and operator) for graphs the generator cannot lower
    (operators outside ``codegen.SUPPORTED_OPS``, computed weights, unsupported broadcasts, malformed graphs,
    sizes above the ``codegen.MAX_*`` limits), ``onnx_guard.OnnxFileError`` for a path that is not a readable,
    safe ONNX file (``OnnxFileNotFoundError``, also a ``FileNotFoundError``, when it is missing), ``ValueError``
    for a wrong input shape or metadata that contradicts the model. All are ``ValueError``s; nothing is
    compiled for a refused model.
    """
    from optislip.cosim import build

    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version = {fmi_version!r}: expected 2 or 3")
    identifier = identifier or "slip_estimator"
    if not identifier.isidentifier() or not identifier.isascii():
        raise ValueError(f"identifier = {identifier!r}: expected a C identifier (letters, digits, underscores)")
    onnx_path = Path(onnx_path)
    out_path = Path(out_path) if out_path is not None else Path.cwd() / f"{identifier}.fmu"
    if out_path.suffix != ".fmu":
        raise ValueError(f"out_path = {str(out_path)!r}: expected a file name ending in .fmu")

    _log(log, f"export: reading {str(onnx_path)[:300]!r}")
    # read once (size-capped), check once, lower once; the C, the SHA-256 and the FMU's copy of the model
    # all come from these bytes, so a file changed during the export cannot slip in unchecked
    data = bytes(onnx_bytes) if onnx_bytes is not None else read_onnx_bytes(onnx_path)
    sha = hashlib.sha256(data).hexdigest()
    proto = parse_onnx_untrusted(data, str(onnx_path))
    source_name = escape.file_name_component(onnx_path.name)  # the only form the file name takes in the FMU
    program = codegen.lower_model(proto, sha256=sha, source_name=source_name)
    meta = read_estimator_metadata(onnx_path, metadata_path, onnx_sha256=sha)
    props = {p.key: p.value for p in proto.metadata_props}  # "window", "layout", ...
    window, envelope, min_pairs = _window_and_envelope(program, meta, onnx_path, props)
    start_values = declared_start_values(props, onnx_path)
    domain = domain_provenance(props, onnx_path)
    network_h = codegen.emit_c(program, prefix="network")
    _log(log, f"export: {'; '.join(program.summary())}; P = {window}, {program.c_type}, "
              f"{program.n_parameters} parameters, envelope {'from metadata' if envelope else 'physical only'}")

    model_dir = Path(__file__).resolve().parent.parent / "fmu_sources" / ESTIMATOR_DIR_NAME
    model = build.load_model(model_dir)
    if start_values:
        model = build.with_start_values(model, start_values)   # checked here, before anything is built
    config_h = estimator_config_h(window, envelope, min_pairs)
    token = instantiation_token(sha, identifier, fmi_version, model, config_h)
    manifest = {
        "format": MANIFEST_FORMAT,
        "identifier": identifier,
        "fmi_version": f"{fmi_version}.0",
        "instantiation_token": token,
        "onnx_file": f"resources/{ONNX_RESOURCE}",
        "onnx_source_name": source_name,
        "onnx_sha256": sha,
        "window_pairs": window,
        "min_window_pairs": min_pairs,
        "start_values": start_values,
        "input_width": program.n_inputs,
        "input_layout": LAYOUT,
        "input_order": ["lambda", "mu"],
        "training_input_ranges": (meta or {}).get("training_input_ranges"),
        "envelope": envelope,
        "training_summary": _training_summary(meta),
        "network": {"steps": program.summary(name=escape.safe_label), "precision": program.c_type,
                    "parameters": program.n_parameters, "opset": program.opset,
                    "producer": escape.safe_label(program.producer), "generator": "optislip estimator.codegen"},
        "optislip_version": optislip_version(),
        "training_domain": domain,
    }
    manifest["training_envelope"] = training_envelope_rows(meta)
    docs = {"index.html": _documentation(identifier, fmi_version, manifest, model, program)}
    resources: dict[str, Any] = {ONNX_RESOURCE: data,
                                 MANIFEST_NAME: json.dumps(manifest, indent=2, allow_nan=False) + "\n"}
    if meta is not None:
        resources["model_metadata.json"] = json.dumps(meta, indent=2) + "\n"
    attr = escape.xml_attribute
    annotation = (f'<Estimator onnxSha256={attr(sha)} windowPairs="{int(window)}" minWindowPairs="{int(min_pairs)}" '
                  f'inputWidth="{int(program.n_inputs)}" layout="lambda_1,mu_1,...,lambda_P,mu_P oldest first" '
                  f'precision={attr(program.c_type)} manifest="resources/{MANIFEST_NAME}" '
                  f'optislipVersion={attr(optislip_version())}'
                  + (f' domainSha256={attr(domain["sha256"])} domainSummary={attr(domain["summary"])}'
                     if domain else "")
                  + '/>')
    description = f"{model.description}. ONNX model {source_name}, SHA-256 {sha}, P = {window}" + (
        f", estimates from {min_pairs} pairs on (partial windows padded with their oldest pair)." if min_pairs < window
        else ".") + (f" Trained on the domain file with SHA-256 {domain['sha256']}." if domain else "")
    path = build.build_fmu(model_dir, out_path, fmi_version, identifier=identifier,
                           generated_sources={"network.h": network_h, "estimator_config.h": config_h},
                           resources=resources, documentation=docs, annotations={"optislip": annotation},
                           description=description, start_values=start_values, token=token, log=log,
                           platforms=platforms)
    return path


def instantiation_token(onnx_sha256: str, identifier: str, fmi_version: int, model: Any, config_h: str) -> str:
    """The FMU's guid / instantiationToken: a UUID-shaped digest of the ONNX bytes' SHA-256 and the interface
    (identifier, FMI version, the variable table with its start values, the estimator configuration), so the
    same export is reproducible and different networks or interfaces never share a token (the token also
    guards FMU states: a state saved by one network is refused by another)."""
    table = [[v["name"], v["vr"], v["type"], v["causality"], v["variability"], v.get("start")]
             for v in model.variables]
    blob = json.dumps(["optislip-estimator-token/1", onnx_sha256, identifier, int(fmi_version), table, config_h],
                      sort_keys=True, allow_nan=False)
    h = hashlib.sha256(blob.encode()).hexdigest()
    return f"{{{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:32]}}}"


def build_project_estimators(out_dir: str | os.PathLike, fmi_versions: Iterable[int] = (2, 3), log: Log = print,
                             platforms: str | Iterable[str] | None = None) -> dict[tuple[str, int], Path]:
    """Export the shipped model (``models.DEFAULT_MODEL``) as ``<out_dir>/fmi<v>/slip_estimator.fmu`` with
    binaries for ``platforms`` (default native)."""
    from optislip.models import DEFAULT_MODEL

    if not Path(DEFAULT_MODEL).is_file():
        raise FileNotFoundError(f"the shipped estimator model {str(DEFAULT_MODEL)!r} does not exist; train it with "
                                "`optislip train` (see README)")
    out: dict[tuple[str, int], Path] = {}
    for v in fmi_versions:
        out[(ESTIMATOR_DIR_NAME, v)] = export_estimator_fmu(
            DEFAULT_MODEL, Path(out_dir) / f"fmi{v}" / f"{ESTIMATOR_DIR_NAME}.fmu", v, ESTIMATOR_DIR_NAME, log,
            platforms=platforms)
    return out


def _generator_hash(fmi_version: int) -> str:
    """Hash of everything but the model that goes into an exported FMU: the C sources (framework and
    estimator folder), the builder, this exporter, the code generator, the compiler. (Not the whole
    ``estimator`` package: unrelated edits there must not invalidate the cache.)"""
    from optislip.cosim import build

    root = Path(__file__).resolve().parent.parent
    model_dir = root / "fmu_sources" / ESTIMATOR_DIR_NAME
    files = sorted(list(build.FRAMEWORK_DIR.glob("*")) + list(model_dir.glob("*"))
                   + [f for d in build.load_model(model_dir).include for f in d.glob("*")])
    files += [root / "cosim" / "build.py", root / "cosim" / "platforms.py", Path(__file__).resolve(),
              Path(codegen.__file__).resolve()]
    # the version: written into the model description and the manifest
    h = hashlib.sha256(f"{fmi_version}\0{build.compiler_id()}\0{optislip_version()}\0".encode())
    for f in files:
        if f.is_file() and f.suffix not in (".pyc",):
            h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def ensure_estimator_fmu(onnx_path: str | os.PathLike | None = None, fmi_version: int = 2,
                         cache_dir: str | os.PathLike | None = None, *, identifier: str = "slip_estimator",
                         log: Log = None) -> Path:
    """A cached export of ``onnx_path`` (default: the shipped model), rebuilt when anything it depends on
    changes (ONNX file, its metadata, the estimator sources, framework, generator, compiler)."""
    from optislip.cosim import build

    if onnx_path is None:
        from optislip.models import DEFAULT_MODEL

        onnx_path = DEFAULT_MODEL
    onnx_path = Path(onnx_path)
    data = read_onnx_bytes(onnx_path)  # read once: the cache key and the export use the same bytes
    h = hashlib.sha256()
    h.update(_generator_hash(fmi_version).encode())
    h.update(identifier.encode() + b"\0" + hashlib.sha256(data).hexdigest().encode())
    meta = onnx_path.with_suffix(".json")
    if meta.is_file():
        h.update(meta.read_bytes())
    cache = Path(cache_dir) if cache_dir is not None else build.default_cache_dir()
    target = cache / f"fmi{fmi_version}" / f"{identifier}-{h.hexdigest()[:20]}.fmu"
    if not target.is_file():
        target.parent.mkdir(parents=True, exist_ok=True)
        # build beside the target and rename: concurrent callers never see a partial file
        with tempfile.TemporaryDirectory(prefix="optislip-export-", dir=target.parent) as tmp:
            built = export_estimator_fmu(onnx_path, Path(tmp) / f"{identifier}.fmu", fmi_version, identifier, log,
                                         onnx_bytes=data)
            os.replace(built, target)
    return target
