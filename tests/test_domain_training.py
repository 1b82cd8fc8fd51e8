"""Training on a user's domain (issue 17): the domain reaches the window generator, earlier configs keep their
windows, `optislip train --domain` validates recipe and domain before training, the domain's SHA-256 and summary
reach the ONNX metadata and the exported FMU's provenance, the domain report.

Tiny configs (a 10-pair window, a few short runs, 8 hidden units): seconds each."""

import hashlib
import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from optislip.common.domain import DomainError, load_domain
from optislip.common.friction import Burckhardt, MagicFormula
from optislip.estimator.closed_loop_data import ClosedLoopConfig, build_closed_loop_windows, simulate_runs
from optislip.estimator.data_sources import cached_closed_loop_windows
from optislip.estimator.domain_data import SurfaceSampler, load_training_domain

TINY_DOMAIN = """
name = "tiny"
controllers = ["pi", "smc"]
speed = [8.0, 12.0]
[[surfaces]]
name = "soft"
magic_formula = {{ B = 5.0, C = 1.7, D = 0.8, E = 0.0 }}
[[surfaces]]
name = "wet"
burckhardt = {{ c1 = 0.857, c2 = 33.822, c3 = 0.347 }}
[sampling]
samples_per_surface = 3
relative_spread = {spread}
[vehicle]
mass = [300.0, 400.0]
inertia = [0.8, 1.0]
radius = [0.3, 0.32]
[sensor]
speed_noise = {noise}
omega_noise = 0.02
"""

TINY_PAPER = """
[dataset]
seed = 3
points = 200
window = 10
stride = 20
n_diag = 12
n_hyp = 12
"""

TINY_RECIPE = """
description = "tiny domain recipe"
[defaults.paper]
config = "{paper}"
[defaults.closed_loop]
seed = 7
window = 10
runs = 8
batch = 8
t_max = 0.5
stride = 20
[defaults.model]
hidden = [8]
[defaults.training]
epochs = 2
batch_size = 64
validation_runs = 4
[[stages]]
name = "a"
[[stages]]
name = "b"
training = {{ init = "a", epochs = 1 }}
[stages.domain]
runs = 8
validation_runs = 4
policy_runs = 8
sweep_curves = 2
{domain_extra}
[stages.dagger]
policy = ["a"]
runs = 4
"""


def _hash(ws) -> str:
    d = hashlib.sha256()
    for a in (ws.x, ws.y, ws.curve):
        d.update(a.tobytes())
    return d.hexdigest()


def write_domain(path, spread=0.05, noise=0.01):
    path.write_text(TINY_DOMAIN.format(spread=spread, noise=noise))
    return path


def write_recipe(tmp_path, domain_extra=""):
    paper = tmp_path / "tiny_paper.toml"
    paper.write_text(TINY_PAPER)
    path = tmp_path / "tiny_domain_recipe.toml"
    path.write_text(TINY_RECIPE.format(paper=paper, domain_extra=domain_extra))
    return path


# ------------------------------------------------------------------------------------------ earlier configs


# Recorded with the generator before the domain sampler was added (commit 01f0115): every existing config,
# the foreign-loop knobs and on-policy runs included, must keep its windows bit for bit and its cache key.
BEFORE = {"plain": "56529a0417850eef0b6eea2f32b6b4f21836c99221ba143d6ae57a59af06dac7",
          "foreign": "0d450d84c8068776ce7fa8b5aee06919cbfdeea9f05afdbf2fb34c8fb5123f98",
          "policy": "3d57d616090cd819679291e26f0ff0c55e74f237714f4962b4dddf1d99c2754d"}


def test_existing_configs_give_the_windows_and_cache_keys_they_gave_before(tmp_path):
    from optislip.models import DEFAULT_MODEL

    plain = ClosedLoopConfig(runs=6, batch=3, t_max=0.4)
    foreign = ClosedLoopConfig(runs=6, batch=3, t_max=0.4, min_window_pairs=10, delay_share=0.5, actuator_share=0.5,
                               load_share=0.5, gain_share=0.5, quantum_share=0.5, aircraft_vehicle_share=0.5,
                               mf_share=0.5)
    policy = ClosedLoopConfig(runs=4, batch=4, t_max=0.4, seed=3, controller_shares=(0, 1, 0))
    assert _hash(build_closed_loop_windows(plain)) == BEFORE["plain"]
    assert _hash(build_closed_loop_windows(foreign)) == BEFORE["foreign"]
    assert _hash(build_closed_loop_windows(policy, policy=DEFAULT_MODEL, policy_share=0.8)) == BEFORE["policy"]
    cached_closed_loop_windows(plain, cache_dir=tmp_path)
    cached_closed_loop_windows(replace(plain, min_window_pairs=10, delay_share=0.5), cache_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["closed_loop_70d9bce4a679639ca5cc.npz",
                                                          "closed_loop_9b13d675deb2c386a5fa.npz"]


# ------------------------------------------------------------------------------------------ the mapping


def test_the_domain_maps_onto_the_generator_surfaces_vehicles_speeds_noise_controllers(tmp_path):
    td = load_training_domain(write_domain(tmp_path / "d.toml", spread=0.05, noise=0.03))
    cfg = td.closed_loop(ClosedLoopConfig(runs=8, batch=4, t_max=0.3))
    assert (cfg.mass, cfg.inertia, cfg.radius, cfg.v0) == ((300.0, 400.0), (0.8, 1.0), (0.3, 0.32), (8.0, 12.0))
    assert cfg.controller_shares == (0.0, 0.5, 0.5) and cfg.nominal_vehicle_share == 0.0
    rng = np.random.default_rng(5)
    from optislip.estimator.closed_loop_data import random_vehicle

    veh = random_vehicle(rng, cfg)
    assert 300 <= veh.mass <= 400 and 0.8 <= veh.inertia <= 1.0 and 0.3 <= veh.radius <= 0.32
    out = simulate_runs(rng, cfg, "pi", 6, veh, surfaces=td.sampler)
    bases = [s.curve for s in td.domain.surfaces]
    for rw in out["runways"]:
        for c in rw.curves:   # each segment is a domain surface, every parameter within the spread
            def within(b, c=c):
                p, q = np.array(list(vars(c).values())), np.array(list(vars(b).values()))
                return np.all(np.abs(p - q) <= 0.05 * np.abs(q) + 1e-12)   # a zero parameter stays zero
            assert any(within(b) for b in bases if type(b) is type(c)), c
    assert np.all((out["v"][0] >= 8.0) & (out["v"][0] <= 12.0))
    noise = (out["v_meas"] - out["v"])[: int(out["n_rows"].min()) - 1]
    assert abs(float(noise.std()) - 0.03) < 0.003        # every run noisy, the domain's standard deviation


def test_the_sampler_draws_both_families_and_never_negative_friction():
    sampler = SurfaceSampler((Burckhardt(0.2, 90.0, 0.06), MagicFormula(5.0, 1.7, 0.8, 0.0)), 0.5, "x")
    rng = np.random.default_rng(0)
    draws = [sampler.draw(rng) for _ in range(300)]
    assert {type(d) for d in draws} == {Burckhardt, MagicFormula}
    lam = np.linspace(0, 1, 201)
    assert min(float(np.min(d.mu(lam))) for d in draws) >= 0.0
    assert SurfaceSampler(sampler.curves, 0.5, "y").digest() != sampler.digest()


def test_domain_windows_are_cached_by_the_domain_and_differ_from_the_default(tmp_path):
    a = load_training_domain(write_domain(tmp_path / "a.toml", noise=0.01))
    (tmp_path / "b").mkdir()
    b = load_training_domain(write_domain(tmp_path / "b" / "a.toml", noise=0.01))
    (tmp_path / "b" / "a.toml").write_text((tmp_path / "b" / "a.toml").read_text() + "# another file\n")
    c = load_training_domain(tmp_path / "b" / "a.toml")
    assert a.sha256 == b.sha256 != c.sha256   # the file's bytes, not its path
    cfg = ClosedLoopConfig(runs=4, batch=4, t_max=0.3)
    cache = tmp_path / "cache"
    w_default = cached_closed_loop_windows(cfg, cache_dir=cache)
    w_a = cached_closed_loop_windows(a.closed_loop(cfg), cache_dir=cache, surfaces=a.sampler)
    cached_closed_loop_windows(c.closed_loop(cfg), cache_dir=cache, surfaces=c.sampler)
    assert len(list(cache.iterdir())) == 3 and _hash(w_a) != _hash(w_default)
    again = cached_closed_loop_windows(a.closed_loop(cfg), cache_dir=cache, surfaces=b.sampler)
    assert _hash(again) == _hash(w_a) and len(list(cache.iterdir())) == 3


# ------------------------------------------------------------------------------------------ train --domain


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "train", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def test_a_bad_domain_is_refused_with_the_loaders_one_message_before_training(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY_DOMAIN.format(spread=0.9, noise=-1.0).replace('"pi", "smc"', '"pi", "abs"'))
    with pytest.raises(DomainError) as exc:
        load_domain(bad)
    assert len(exc.value.problems) == 3
    r = _cli("--recipe", "finetune", "--domain", str(bad), "--work", str(tmp_path / "w"), cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == ""
    from optislip.cosim.cli import one_line

    assert r.stderr == one_line(f"optislip train: error: {exc.value}") + "\n"
    assert not (tmp_path / "w").exists()


def test_a_domain_recipe_without_domain_and_a_bad_domain_table_are_refused_before_training(tmp_path):
    r = _cli("--recipe", "finetune", "--work", str(tmp_path / "w"), cwd=tmp_path)
    assert r.returncode == 2 and "give the domain file (optislip train --domain FILE)" in r.stderr
    assert "finetune" in r.stderr and not (tmp_path / "w").exists()
    recipe = write_recipe(tmp_path, domain_extra="runz = 3")
    r = _cli("--recipe", str(recipe), "--domain", str(write_domain(tmp_path / "d.toml")), "--work",
             str(tmp_path / "w"), cwd=tmp_path)
    assert r.returncode == 2 and "domain.runz: unknown key" in r.stderr and not (tmp_path / "w").exists()
    r = _cli("--config", str(recipe), "--domain", str(tmp_path / "d.toml"), cwd=tmp_path)
    assert r.returncode == 2 and "--domain is for recipes" in r.stderr


@pytest.mark.train
@pytest.mark.skipif(os.environ.get("OPTISLIP_TRAIN_SLOW") != "1",
                    reason="a domain recipe trained with its report (~80 s; tests/test_examples.py trains a tiny one "
                           "end to end in every run); OPTISLIP_TRAIN_SLOW=1 runs it")
def test_a_domain_recipe_trains_records_the_domain_and_the_stamp_follows_it(tmp_path):
    pytest.importorskip("torch")
    import onnx

    from optislip.estimator.domain_report import domain_report
    from optislip.estimator.recipe import run_recipe

    recipe = write_recipe(tmp_path)
    dom = write_domain(tmp_path / "d.toml")
    td = load_training_domain(dom)
    lines: list[str] = []
    out = run_recipe(recipe, work_dir=tmp_path / "w", out_path=tmp_path / "m.onnx", log=lines.append, domain=dom)
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["domain_sha256"] == hashlib.sha256(dom.read_bytes()).hexdigest()
    assert props["domain_summary"] == td.summary() and "soft (magic_formula" in td.summary()
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["domain"]["sha256"] == td.sha256 and meta["domain"]["table"]["runs"] == 8
    # stage a has no [domain] table: with a domain all its closed-loop windows are the domain's; stage b keeps
    # its own (default plants) and adds the domain's, also for its on-policy runs (domain.policy_runs)
    def masses(stage, after, before):
        sel = [ln for ln in lines if stage in ln]
        i = next(k for k, ln in enumerate(sel) if after in ln)
        j = next(k for k, ln in enumerate(sel) if before in ln and k > i)
        return [(ln.split(": ")[1].split(",")[0], float(ln.split("M = ")[1].split(" kg")[0]))
                for ln in sel[i:j] if "closed-loop batch" in ln]
    assert any("domain tiny" in ln and "[stage 1/2 a]" in ln for ln in lines)
    # 2 curves per surface, 2 surfaces, (1000 - 10) // 8 + 1 windows each: stage b only
    assert [ln.split("] ")[1] for ln in lines if "sweep windows" in ln] == [f"domain tiny: {4 * 124} sweep windows"]
    def on_domain(c, m):
        return c in ("pi", "smc") and 300 <= m <= 400   # the default plants carry 600..4000 kg

    found = masses("[stage 1/2 a]", "dataset:", "domain tiny")
    assert found and all(on_domain(c, m) for c, m in found), found
    own = masses("[stage 2/2 b]", "dataset:", "domain tiny")
    assert [on_domain(c, m) for c, m in own] == [False] * (len(own) - 1) + [True], own
    policy = masses("[stage 2/2 b]", "training data:", "on-policy windows")
    assert [on_domain(c, m) for c, m in policy] == [False, True], policy
    # the same recipe on another domain retrains both stages; the same domain again skips both
    lines.clear()
    run_recipe(recipe, work_dir=tmp_path / "w", log=lines.append, domain=dom)
    assert sum(": skipped" in ln for ln in lines) == 2
    lines.clear()
    run_recipe(recipe, work_dir=tmp_path / "w", log=lines.append, domain=write_domain(tmp_path / "e.toml", noise=0.02))
    assert sum(": skipped" in ln for ln in lines) == 0
    # the report: both models, every measure, JSON and Markdown beside the stem
    a = tmp_path / "w" / "stages" / "a.onnx"
    doc = domain_report({"a": a, "b": out}, td, tmp_path / "m.domain_report", per_vehicle=2, per_surface=2,
                        log=lambda s: None)
    saved = json.loads((tmp_path / "m.domain_report.json").read_text())
    assert saved["models"].keys() == {"a", "b"} and saved["domain"]["sha256"] == td.sha256
    for m in doc["models"].values():
        assert set(m["held_out_rmse_per_surface"]) == {"soft", "wet"} and 0 < m["held_out_rmse"] < 1
        assert {"gap_pi_mean_pct", "gap_smc_max_pct", "paper_test_rmse"} <= set(m)
    assert "| held-out RMSE, soft |" in (tmp_path / "m.domain_report.md").read_text()


# ------------------------------------------------------------------------------------------ provenance


def _with_props(src, dst, props):
    import onnx

    m = onnx.load(str(src))
    for k, v in props.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(m, str(dst))
    return dst


def test_the_domain_reaches_the_fmus_provenance_escaped(tmp_path):
    import zipfile

    from fmpy.validation import validate_fmu
    from harness.tiny_mlp import tiny_mlp_onnx

    from optislip.cosim.export import export_estimator_fmu

    sha = hashlib.sha256(b"domain").hexdigest()
    hostile = 'domain x: soft (csv) "/><script>alert(1)</script>& \x01 end'
    model = _with_props(tiny_mlp_onnx(tmp_path / "t.onnx"), tmp_path / "m.onnx",
                        {"domain_sha256": sha, "domain_summary": hostile})
    fmu = export_estimator_fmu(model, tmp_path / "m.fmu", log=None)
    assert validate_fmu(str(fmu)) == []
    with zipfile.ZipFile(fmu) as z:
        md = z.read("modelDescription.xml").decode()
        doc = z.read("documentation/index.html").decode()
        manifest = json.loads(z.read("resources/estimator_manifest.json")) if \
            "resources/estimator_manifest.json" in z.namelist() else None
    assert f'domainSha256="{sha}"' in md and f"SHA-256 {sha}." in md
    assert "<script>" not in md and "&lt;script&gt;" in md and "\x01" not in md
    assert sha in doc and "&lt;script&gt;alert(1)&lt;/script&gt;&amp;" in doc and "<script>" not in doc
    if manifest is not None:
        assert manifest["training_domain"] == {"sha256": sha, "summary": hostile}


@pytest.mark.parametrize("props, match", [({"domain_sha256": "abc"}, "expected 64 lower-case hexadecimal"),
                                          ({"domain_sha256": "A" * 64}, "expected 64 lower-case hexadecimal"),
                                          ({"domain_summary": "x"}, "without domain_sha256")])
def test_a_bad_domain_declaration_is_refused_before_anything_is_built(tmp_path, props, match):
    from harness.tiny_mlp import tiny_mlp_onnx

    from optislip.cosim.export import export_estimator_fmu

    model = _with_props(tiny_mlp_onnx(tmp_path / "t.onnx"), tmp_path / "m.onnx", props)
    with pytest.raises(ValueError, match=match):
        export_estimator_fmu(model, tmp_path / "m.fmu", log=None)
    assert not (tmp_path / "m.fmu").exists()
