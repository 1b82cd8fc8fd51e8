"""Friction curves: closed-form peak vs numeric argmax, clamping, derivatives, the named surfaces."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from optislip.common.friction import (REFERENCE_ROADS, SURFACES, Burckhardt, MagicFormula, burckhardt_mu,
                                burckhardt_peak, get_surface, magic_formula_mu, magic_formula_peak)

FINE = np.linspace(0.0, 1.0, 200_001)  # 5e-6 spacing


def _grid_argmax(mu: np.ndarray) -> tuple[float, float]:
    i = int(np.argmax(mu))
    return float(FINE[i]), float(mu[i])


@pytest.mark.parametrize("name", [n for n in SURFACES if n != "ice"])
def test_closed_form_peak_equals_numeric_argmax_on_surfaces(name):
    s = get_surface(name)
    lam, mu = s.peak()
    lam_n, mu_n = _grid_argmax(s.mu(FINE))
    assert abs(lam - lam_n) < 1e-4
    assert abs(mu - mu_n) < 1e-8


@settings(max_examples=60, deadline=None)
@given(c1=st.floats(0.05, 1.5), c2=st.floats(5.0, 150.0), c3=st.floats(0.01, 0.7))
def test_closed_form_peak_equals_numeric_argmax_random(c1, c2, c3):
    lam, mu = burckhardt_peak(c1, c2, c3)
    lam_n, mu_n = _grid_argmax(burckhardt_mu(FINE, c1, c2, c3))
    assert mu >= mu_n - 1e-12           # the closed form is never beaten by a grid point
    assert mu - mu_n < 1e-7
    if 0.0 < lam < 1.0 and 0.0 < lam_n < 1.0:
        assert abs(lam - lam_n) < 2e-3  # flat tops allow a small argmax spread


def test_peak_clamped():
    assert SURFACES["ice"].peak()[0] == 1.0          # c3 = 0: monotone
    assert burckhardt_peak(0.1, 2.0, 0.5)[0] == 0.0  # c1 c2 <= c3: falls from 0
    lam, mu = burckhardt_peak(np.array([0.1, 1.2801]), np.array([2.0, 23.99]), np.array([0.5, 0.52]))
    assert lam[0] == 0.0 and abs(lam[1] - 0.17) < 1e-3


def test_reference_roads_peaks_match_table():
    # algorithms.md §5.1: the round peaks the Kiencke & Nielsen sets were built to give
    expected = {"dry_asphalt": (0.170, 1.170), "wet_asphalt": (0.131, 0.801), "snow": (0.060, 0.190),
                "dry_concrete": (0.160, 1.090), "wet_cobblestone": (0.140, 0.380), "dry_cobblestone": (0.400, 1.000)}
    for name, (lam, mu) in expected.items():
        got = get_surface(name).peak()
        assert abs(got[0] - lam) < 1.5e-3 and abs(got[1] - mu) < 1.5e-3, name
    assert REFERENCE_ROADS == ("dry_asphalt", "wet_asphalt", "snow")


def test_magic_formula_peak_equals_numeric_argmax():
    for B, C, D, E in [(10.0, 1.9, 1.0, 0.97), (12.0, 2.3, 0.82, 1.0), (5.0, 2.0, 0.3, 1.0), (4.0, 1.0, 0.1, 0.0)]:
        lam, mu = magic_formula_peak(B, C, D, E)
        lam_n, mu_n = _grid_argmax(magic_formula_mu(FINE, B, C, D, E))
        assert abs(mu - mu_n) < 1e-9 and abs(lam - lam_n) < 1e-4
        assert MagicFormula(B, C, D, E).peak() == (lam, mu)


def test_derivatives_match_finite_differences():
    lam = np.linspace(0.01, 0.99, 50)
    h = 1e-6
    for curve in (SURFACES["snow"], SURFACES["dry_cobblestone"], MagicFormula(10.0, 1.9, 1.0, 0.97)):
        fd = (curve.mu(lam + h) - curve.mu(lam - h)) / (2 * h)
        assert np.allclose(curve.dmu(lam), fd, rtol=1e-5, atol=1e-6)


def test_model_codes_and_params():
    assert Burckhardt(1.0, 20.0, 0.3).model == 0 and MagicFormula(1, 2, 3, 4).model == 1
    assert SURFACES["snow"].params == (0.1946, 94.129, 0.0646, 0.0)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="gravel.*dry_asphalt"):
        get_surface("gravel")
    with pytest.raises(ValueError, match="c2"):
        Burckhardt(1.0, 0.0, 0.3)
    with pytest.raises(ValueError, match="c1"):
        Burckhardt(float("nan"), 20.0, 0.3)
    with pytest.raises(ValueError, match="E"):
        MagicFormula(1.0, 2.0, 1.0, float("inf"))
