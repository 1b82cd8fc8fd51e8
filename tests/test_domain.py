"""Domain files (optislip.common.domain): the example loads, every problem of a bad file is named in one
error, CSV paths cannot leave the domain file's folder, sampling stays in the domain."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from optislip.common.domain import MAX_SURFACES, DomainError, load_domain
from optislip.common.friction import Burckhardt, MagicFormula
from optislip.common.friction_check import negative_friction_problems

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "domain"

TOP = """
controllers = ["pi"]
speed = [5.0, 40.0]
"""
TABLES = """
[sampling]
samples_per_surface = 4
relative_spread = 0.1
[vehicle]
mass = [300.0, 500.0]
inertia = [1.0, 1.5]
radius = [0.3, 0.35]
[sensor]
speed_noise = 0.05
omega_noise = 0.1
"""


def domain_file(folder: Path, surfaces: str, top: str = TOP, tables: str = TABLES) -> Path:
    """A domain file: top-level keys, then the [[surfaces]] blocks, then the other tables."""
    path = folder / "domain.toml"
    path.write_text(top + surfaces + tables, encoding="utf-8")
    return path


def problems_of(path: Path) -> list[str]:
    with pytest.raises(DomainError) as info:
        load_domain(path)
    assert str(path) in str(info.value)
    assert f"{len(info.value.problems)} problem(s)" in str(info.value)
    return info.value.problems


def test_the_example_domain_loads_with_its_measured_curves_fitted():
    domain = load_domain(EXAMPLE / "example.toml")
    assert domain.name == "regional_jet" and domain.controllers == ("pi", "smc")
    names = [s.name for s in domain.surfaces]
    assert names == ["dry_measured", "wet_measured", "wet_grooved", "snow", "dry_textbook"]
    by_name = {s.name: s for s in domain.surfaces}
    assert isinstance(by_name["wet_grooved"].curve, Burckhardt)  # fit = "burckhardt"
    assert isinstance(by_name["wet_measured"].curve, MagicFormula)  # fit = "magic_formula"
    assert by_name["dry_measured"].curve == by_name["dry_measured"].fit.best.curve  # fit = "best" (default)
    assert by_name["snow"].fit is None and by_name["snow"].curve == Burckhardt(0.1946, 94.129, 0.0646)
    for s in domain.surfaces[:3]:
        assert s.measured.slip.size >= 40 and not any(f.poor for f in s.fit.fits)
    # the generator's true curves: the fits find their peaks to within the noise's reach
    true_peaks = {"dry_measured": MagicFormula(10.0, 1.9, 1.0, 0.97).peak(),
                  "wet_grooved": Burckhardt(0.857, 33.822, 0.347).peak()}
    for name, (lam, mu) in true_peaks.items():
        got = by_name[name].curve.peak()
        assert abs(got[0] - lam) < 0.02 and abs(got[1] - mu) < 0.03


def test_the_example_curves_are_what_make_curves_writes(tmp_path):
    proc = subprocess.run([sys.executable, str(EXAMPLE / "make_curves.py"), str(tmp_path)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    made = sorted(p.name for p in tmp_path.iterdir())
    assert made == sorted(p.name for p in (EXAMPLE / "curves").iterdir()) and len(made) == 3
    for name in made:
        assert (tmp_path / name).read_bytes() == (EXAMPLE / "curves" / name).read_bytes()


def test_sampling_stays_in_the_domain():
    domain = load_domain(EXAMPLE / "example.toml")
    rng = np.random.default_rng(3)
    drawn = domain.sample_surfaces(rng)
    assert len(drawn) == domain.samples_per_surface * len(domain.surfaces)
    bases = {s.name: s.curve for s in domain.surfaces}
    for name, curve in drawn:
        base = bases[name]
        assert type(curve) is type(base)
        ratio = np.array(list(vars(curve).values())) / np.array(list(vars(base).values()))
        assert np.all(np.abs(ratio - 1) <= domain.relative_spread + 1e-12)
        model = "burckhardt" if isinstance(curve, Burckhardt) else "magic_formula"
        assert negative_friction_problems(model, vars(curve)) == []
    for v in domain.sample_vehicles(50, rng):
        assert domain.mass[0] <= v.mass <= domain.mass[1]
        assert domain.inertia[0] <= v.inertia <= domain.inertia[1]
        assert domain.radius[0] <= v.radius <= domain.radius[1]


def test_every_problem_is_named_in_one_error(tmp_path):
    top = """
name = "my fleet"
colour = "red"
controllers = ["pi", "bang_bang", "pi"]
speed = [40.0, 5.0]
"""
    surfaces = """
[[surfaces]]
name = "a"
burckhardt = { c1 = 0.5, c2 = 20.0, c3 = 0.9 }
[[surfaces]]
name = "a"
magic_formula = { B = 10.0, C = 1.9, D = true, E = 0.9 }
[[surfaces]]
name = "b"
burckhardt = { c1 = 1.0, c2 = -3.0, c3 = 0.1 }
csv = "x.csv"
"""
    tables = """
[sampling]
samples_per_surface = 0
relative_spread = 0.9
[vehicle]
mass = [300.0]
inertia = [1.0, 1.5]
radius = [0.3, 30.0]
wheels = 4
[sensor]
speed_noise = -1.0
omega_noise = nan
"""
    problems = problems_of(domain_file(tmp_path, surfaces, top, tables))
    expected = [
        "name = 'my fleet': expected 1..40 letters",
        "colour: unknown key",
        "surfaces[0].burckhardt: Burckhardt c1 = 0.5, c2 = 20.0, c3 = 0.9 give mu(slip = 1)",
        "surfaces[1].magic_formula.D = True: expected a finite number",
        "surfaces[1].name = 'a': expected a name not used by an earlier surface",
        "surfaces[2]: has ['burckhardt', 'csv'] of burckhardt, magic_formula, csv: expected exactly one",
        "controllers: 'bang_bang' is not a controller: expected one of ['none', 'pi', 'smc']",
        "controllers = ['pi', 'bang_bang', 'pi']: expected each controller once",
        "speed = [40.0, 5.0]: expected 0 < min <= max <= 150 (m/s)",
        "sampling.samples_per_surface = 0: expected an integer 1..100000",
        "sampling.relative_spread = 0.9: expected a number 0..0.5",
        "vehicle.mass = [300.0]: expected [min, max]",
        "vehicle.radius = [0.3, 30.0]: expected 0 < min <= max <= 3 (m)",
        "vehicle.wheels: unknown key",
        "sensor.speed_noise = -1.0: expected a standard deviation 0..10 m/s",
        "sensor.omega_noise = nan: expected a standard deviation 0..100 rad/s",
    ]
    for fragment in expected:
        assert any(fragment in p for p in problems), (fragment, problems)
    assert len(problems) == len(expected), problems


def test_missing_tables_and_bad_toml_are_named(tmp_path):
    path = tmp_path / "domain.toml"
    path.write_text('name = "x"\n', encoding="utf-8")
    problems = problems_of(path)
    for fragment in ("surfaces = None: expected 1..64 [[surfaces]] tables", "[sampling] = None", "[vehicle] = None",
                     "speed = None: expected [min, max]", "[sensor] = None", "controllers = None"):
        assert any(fragment in p for p in problems), (fragment, problems)
    path.write_text("name = [\n", encoding="utf-8")
    assert "is not valid TOML" in problems_of(path)[0]
    path.write_text("[[surfaces]]\nname = 'a'\nsnow = 1\n" * (MAX_SURFACES + 1), encoding="utf-8")
    assert any(f"expected 1..{MAX_SURFACES} [[surfaces]]" in p for p in problems_of(path))


def _csv_surface(text: str) -> str:
    return f'[[surfaces]]\nname = "m"\ncsv = {text}\n'


@pytest.mark.parametrize("path_text,reason", [
    ("'/etc/passwd'", "expected a path relative to the domain file's folder"),
    ("'C:/curves/x.csv'", "expected a path relative to the domain file's folder"),
    ("'curves\\\\x.csv'", "expected a path relative to the domain file's folder"),
    ("'../outside.csv'", "expected a path inside the domain file's folder (no '..')"),
    ("'curves/../../outside.csv'", "(no '..')"),
    ("'link/outside.csv'", "leads out of the domain file's folder (through a symlink)"),
    ("'notes.txt'", "expected a .csv file"),
    ("''", "expected a relative path of 1..255 characters"),
    ("3", "expected a relative path of 1..255 characters"),
    ("'missing.csv'", "does not exist"),
])
def test_csv_paths_stay_inside_the_domain_folder(tmp_path, path_text, reason):
    folder = tmp_path / "domain"
    folder.mkdir()
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(EXAMPLE / "curves" / "dry_mf.csv", outside / "outside.csv")
    shutil.copy(EXAMPLE / "curves" / "dry_mf.csv", tmp_path / "outside.csv")
    os.symlink(outside, folder / "link")
    (folder / "notes.txt").write_text("0.1,0.2\n", encoding="utf-8")
    problems = problems_of(domain_file(folder, _csv_surface(path_text)))
    assert len(problems) == 1 and problems[0].startswith("surfaces[0].csv = ") and reason in problems[0], problems


def test_a_symlink_inside_the_folder_is_allowed_and_bad_curves_name_their_key(tmp_path):
    (tmp_path / "curves").mkdir()
    shutil.copy(EXAMPLE / "curves" / "wet_mf.csv", tmp_path / "curves" / "real.csv")
    os.symlink(tmp_path / "curves" / "real.csv", tmp_path / "alias.csv")
    domain = load_domain(domain_file(tmp_path, _csv_surface("'alias.csv'")))
    assert domain.surfaces[0].source == "alias.csv" and domain.surfaces[0].fit is not None
    (tmp_path / "curves" / "bad.csv").write_text("slip,mu\n0.1,0.2\n0.05,-0.3\n", encoding="utf-8")
    problems = problems_of(domain_file(tmp_path, _csv_surface("'curves/bad.csv'")))
    assert "surfaces[0].csv = 'curves/bad.csv': 2 point(s): expected at least 8 (slip,mu) points" in problems
    assert "surfaces[0].csv = 'curves/bad.csv': line 3: mu = -0.3: expected mu >= 0 (negative friction)" in problems
    assert any("line 3: slip = 0.05 after 0.1: expected strictly increasing slip" in p for p in problems)


def test_huge_values_are_named_but_not_repeated_in_full(tmp_path):
    long = "x" * 100_000
    top = f'name = "{long}"\n{long} = 1\n' + TOP
    problems = problems_of(domain_file(tmp_path, '[[surfaces]]\nname = "s"\nburckhardt = { c1 = 1.0, c2 = 20.0, '
                                                 'c3 = 0.3 }\n', top))
    assert len(problems) == 2 and all(len(p) < 200 for p in problems), problems
    assert problems[0].startswith(f"{'x' * 40}: unknown key") and "name = 'xxxxx" in problems[1]
