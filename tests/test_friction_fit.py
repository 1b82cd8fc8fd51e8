"""The measured-curve fitter and reader: exact recovery from noiseless curves, honest reports on noisy ones,
hostile CSVs refused with a named reason (optislip.common.friction_fit, optislip.common.curve_csv)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from optislip.common.curve_csv import MAX_CSV_BYTES, MAX_POINTS, CurveCsvError, MeasuredCurve, read_curve_csv
from optislip.common.friction import SURFACES, Burckhardt, MagicFormula
from optislip.common.friction_check import negative_friction_problems
from optislip.common.friction_fit import PEAK_REGION_RMSES, POOR_RMSE_FRACTION, fit_curve

LAM40 = np.linspace(0.0, 1.0, 40)


def write_csv(path: Path, slip, mu, header: bool = True) -> Path:
    lines = (["slip,mu"] if header else []) + [f"{float(s)!r},{float(m)!r}" for s, m in zip(slip, mu)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("name", [n for n in SURFACES if n != "ice"])
def test_shipped_surfaces_at_40_points_give_back_their_peak(name):
    surface = SURFACES[name]
    report = fit_curve(MeasuredCurve(LAM40, surface.mu(LAM40), name))
    lam_true, mu_true = surface.peak()
    fit = report.burckhardt
    assert abs(fit.lam_star - lam_true) < 1e-3
    assert abs(fit.mu_star - mu_true) < 1e-3
    assert fit.rmse < 1e-9 and not fit.poor and report.best is fit
    assert report.points == 40


def test_ice_has_no_peak_and_is_refused():
    with pytest.raises(CurveCsvError, match=r"no peak: mu at the last point \(slip = 1.0"):
        fit_curve(MeasuredCurve(LAM40, SURFACES["ice"].mu(LAM40), "ice"))


def test_random_burckhardt_and_magic_formula_sets_are_recovered():
    rng = np.random.default_rng(2024)
    checked = 0
    while checked < 12:
        if checked % 2:
            curve = MagicFormula(rng.uniform(5, 30), rng.uniform(1.2, 2.0), rng.uniform(0.3, 1.2), rng.uniform(-1, 0.8))
        else:
            curve = Burckhardt(rng.uniform(0.3, 1.4), rng.uniform(8, 100), rng.uniform(0.05, 0.6))
        lam_true, mu_true = curve.peak()
        model = "burckhardt" if isinstance(curve, Burckhardt) else "magic_formula"
        # a physical curve (mu >= 0) with an interior peak that 40 points resolve
        if negative_friction_problems(model, vars(curve)) or not 0.03 < lam_true < 0.9:
            continue
        report = fit_curve(MeasuredCurve(LAM40, curve.mu(LAM40)))
        fit = report.burckhardt if isinstance(curve, Burckhardt) else report.magic_formula
        assert abs(fit.lam_star - lam_true) < 1e-3, (curve, fit)
        assert abs(fit.mu_star - mu_true) < 1e-3, (curve, fit)
        assert fit.rmse < 1e-6 and not fit.poor
        checked += 1


@pytest.mark.parametrize("name,noise", [("dry_asphalt", 0.01), ("wet_asphalt", 0.02), ("snow", 0.005)])
def test_noisy_curves_are_reported_with_their_true_errors(name, noise):
    surface = SURFACES[name]
    rng = np.random.default_rng(7)
    lam = np.linspace(0.01, 0.8, 80)
    mu = np.clip(surface.mu(lam) + rng.normal(0.0, noise, lam.size), 0.0, None)
    report = fit_curve(MeasuredCurve(lam, mu, name))
    i = int(np.argmax(mu))
    assert (report.data_lam_star, report.data_mu_star) == (lam[i], mu[i])
    for fit in report.fits:
        # every reported number is recomputed from the reported curve and the data
        assert fit.rmse == pytest.approx(float(np.sqrt(np.mean((fit.curve.mu(lam) - mu) ** 2))), rel=1e-12)
        assert (fit.lam_star, fit.mu_star) == pytest.approx(fit.curve.peak(), abs=1e-12)
        assert fit.lam_error == pytest.approx(fit.lam_star - lam[i], abs=1e-12)
        assert fit.mu_error == pytest.approx(fit.mu_star - mu[i], abs=1e-12)
    fit = report.burckhardt
    assert 0.6 * noise < fit.rmse < 1.3 * noise  # the residual is the noise, not a misfit
    assert not fit.poor
    lam_true, mu_true = surface.peak()
    assert abs(fit.lam_star - lam_true) < 0.03 and abs(fit.mu_star - mu_true) < 2 * noise
    assert "POOR" not in report.text().split("magic_formula")[0]


def test_a_curve_neither_family_can_follow_is_flagged_poor():
    lam = np.linspace(0.0, 1.0, 60)
    mu = 0.2 + 0.8 * np.exp(-(((lam - 0.5) / 0.04) ** 2))  # a narrow spike on a plateau
    report = fit_curve(MeasuredCurve(lam, mu, "spike"))
    for fit in report.fits:
        assert fit.poor
        assert any(f"> {POOR_RMSE_FRACTION:g} x data peak mu" in n or "outside the data's peak region" in n
                   for n in fit.notes)
    assert report.text().count("POOR FIT") == 2


def test_peak_region_uses_the_documented_width():
    lam = np.linspace(0.0, 1.0, 40)
    report = fit_curve(MeasuredCurve(lam, SURFACES["dry_asphalt"].mu(lam)))
    lo, hi = report.burckhardt.peak_region  # noiseless: the largest point and its two neighbours
    i = int(np.argmax(SURFACES["dry_asphalt"].mu(lam)))
    assert (lo, hi) == (lam[i - 1], lam[i + 1]) and PEAK_REGION_RMSES > 0


def test_csv_round_trip_and_module_entry_point(tmp_path):
    lam = np.linspace(0.0, 0.6, 31)
    path = write_csv(tmp_path / "wet.csv", lam, SURFACES["wet_asphalt"].mu(lam))
    curve = read_curve_csv(path)
    assert np.array_equal(curve.slip, lam) and np.array_equal(curve.mu, SURFACES["wet_asphalt"].mu(lam))
    proc = subprocess.run([sys.executable, "-m", "optislip.common.friction_fit", str(path)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "31 points" in proc.stdout and "best: burckhardt" in proc.stdout and "RMSE" in proc.stdout
    bad = write_csv(tmp_path / "bad.csv", [0.1, 0.2], [0.5, -0.1])
    proc = subprocess.run([sys.executable, "-m", "optislip.common.friction_fit", str(bad)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "line 3: mu = -0.1: expected mu >= 0" in proc.stderr and "2 point(s)" in proc.stderr


def test_odd_but_valid_curves_are_fitted_without_error():
    """Curves that pass the reader but follow no tyre model (noise, a spike, 1e-12 values, ripples) get a
    finite report flagged poor where the fit misses, never an exception (overflow, singular matrix)."""
    rng = np.random.default_rng(11)
    done = 0
    for k in range(200):
        lam = np.unique(np.sort(rng.uniform(0, 1, int(rng.integers(8, 60)))))
        mu = [rng.uniform(0, 3, lam.size), np.where(np.arange(lam.size) == lam.size // 2, 2.9, 1e-300),
              rng.uniform(0, 1e-12, lam.size), np.abs(np.sin(rng.uniform(1, 60) * lam)) * 2.0][k % 4]
        try:
            report = fit_curve(MeasuredCurve(lam, mu))
        except CurveCsvError as exc:
            assert "no peak" in str(exc) or "expected" in str(exc)
            continue
        for fit in report.fits:
            assert all(math.isfinite(x) for x in (fit.rmse, fit.lam_star, fit.mu_star, fit.lam_error, fit.mu_error))
            assert fit.poor or fit.rmse <= POOR_RMSE_FRACTION * report.data_mu_star
        done += 1
        if done == 24:
            break
    assert done == 24


GOOD = np.linspace(0.0, 0.6, 20), SURFACES["dry_asphalt"].mu(np.linspace(0.0, 0.6, 20))


def _case(kind: str, tmp_path: Path) -> Path:
    slip, mu = list(GOOD[0]), list(GOOD[1])
    p = tmp_path / "c.csv"
    if kind == "non_monotone":
        slip[5], slip[6] = slip[6], slip[5]
    elif kind == "negative_mu":
        mu[3] = -0.05
    elif kind == "nan":
        mu[4] = float("nan")
    elif kind == "single_point":
        slip, mu = [0.1], [0.5]
    elif kind == "no_peak":
        mu = list(np.linspace(0.1, 0.9, 20))
    elif kind == "slip_over_one":
        slip[-1] = 1.5
    elif kind == "text":
        p.write_text("slip,mu\n0.1,abc\n", encoding="utf-8")
        return p
    elif kind == "three_fields":
        p.write_text("slip,mu\n0.1,0.2,0.3\n", encoding="utf-8")
        return p
    elif kind == "not_utf8":
        p.write_bytes(b"slip,mu\n0.1,0.2\xff\n")
        return p
    elif kind == "too_big":
        p.write_bytes(b"#" * (MAX_CSV_BYTES + 1))
        return p
    elif kind == "too_many":
        n = MAX_POINTS + 1
        p.write_text("\n".join(f"{i / n:.6f},0.5" for i in range(n)), encoding="utf-8")
        return p
    elif kind == "directory":
        p.mkdir()
        return p
    elif kind == "missing":
        return p
    elif kind == "fifo":
        os.mkfifo(p)
        return p
    return write_csv(p, slip, mu)


HOSTILE = {
    "non_monotone": "expected strictly increasing slip",
    "negative_mu": "line 5: mu = -0.05: expected mu >= 0",
    "nan": "line 6: mu = nan: expected a finite number",
    "single_point": "1 point(s): expected at least 8",
    "no_peak": "no peak: mu at the last point",
    "slip_over_one": "line 21: slip = 1.5: expected 0 <= slip <= 1",
    "text": "line 2: mu 'abc': expected a number",
    "three_fields": "line 2: 3 field(s)",
    "not_utf8": "is not UTF-8 text (byte 0xff",
    "too_big": f"bytes: expected at most {MAX_CSV_BYTES}",
    "too_many": f"more than {MAX_POINTS} points",
    "directory": "is not a regular file",
    "missing": "does not exist",
    "fifo": "is not a regular file",
}


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_bad_csvs_are_refused_with_the_reason(kind, tmp_path):
    path = _case(kind, tmp_path)
    with pytest.raises(CurveCsvError) as info:
        read_curve_csv(path)
    assert HOSTILE[kind] in str(info.value)
    assert str(path) in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if kind == "missing" else ["c.csv"])
    assert math.isfinite(len(info.value.problems))
