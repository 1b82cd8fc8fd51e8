"""Training recipes (estimator/recipe.py, `optislip train --recipe`): stage order, resume, invalidation by a
changed input, refusal of bad recipes, the shipped recipes, the one-line message without torch.

The recipes here are tiny (a 10-pair window, a few short closed-loop runs, 8 hidden units): seconds each."""

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("torch")

from optislip.estimator.onnx_model import OnnxSlipModel, sha256_file  # noqa: E402
from optislip.estimator.recipe import RecipeError, load_recipe, recipe_names, run_recipe  # noqa: E402

TINY_PAPER = """
[dataset]
seed = 3
points = 200
window = 10
stride = 20
n_diag = 12
n_hyp = 12
"""


def tiny_recipe(paper: str, b_epochs: int = 1, a_epochs: int = 2, extra: str = "") -> str:
    """Stage a, then b (a fine-tune of a on a's on-policy windows), then c (on-policy windows of a and b)."""
    return f"""
description = "tiny"
result = "c"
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
epochs = {a_epochs}
batch_size = 64
validation_runs = 4
[[stages]]
name = "a"
[[stages]]
name = "b"
training = {{ init = "a", epochs = {b_epochs} }}
[stages.dagger]
policy = ["a"]
runs = 4
[[stages]]
name = "c"
training = {{ epochs = 1 }}
[stages.dagger]
policy = ["a", "b"]
runs = 4
{extra}
"""


def write_recipe(tmp_path, name="tiny.toml", paper=None, **kw):
    if paper is None:
        paper = tmp_path / "tiny_paper.toml"
        paper.write_text(TINY_PAPER)
    path = tmp_path / name
    path.write_text(tiny_recipe(str(paper), **kw))
    return path


def trained_stages(lines):
    """The stage names trained (not skipped), in log order."""
    return [ln.split("[stage ")[1].split("]")[0].split()[1] for ln in lines if "] training (after" in ln]


def skipped_stages(lines):
    return [ln.split("[stage ")[1].split("]")[0].split()[1] for ln in lines if ": skipped" in ln]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("recipe")
    recipe = write_recipe(d)
    lines: list[str] = []
    out = run_recipe(recipe, work_dir=d / "work", log=lines.append)
    return d, recipe, out, lines


def test_stages_run_in_order_and_the_result_is_the_named_stage(first_run):
    d, _, out, lines = first_run
    assert trained_stages(lines) == ["a", "b", "c"]
    assert out == d / "work" / "stages" / "c.onnx"
    for name in ("a", "b", "c"):
        meta = json.loads((d / "work" / "stages" / f"{name}.json").read_text())
        stamp = json.loads((d / "work" / "stages" / f"{name}.stamp.json").read_text())
        assert meta["onnx_sha256"] == stamp["onnx_sha256"] == sha256_file(d / "work" / "stages" / f"{name}.onnx")
    # b and c ran their predecessors on-policy: the policies recorded are the work dir's stage models
    meta_c = json.loads((d / "work" / "stages" / "c.json").read_text())
    assert [p["sha256"] for p in meta_c["dagger_policies"]] == [
        sha256_file(d / "work" / "stages" / "a.onnx"), sha256_file(d / "work" / "stages" / "b.onnx")]
    # window sets are cached in the work dir, nothing in the recipe's folder or the repository
    assert list((d / "work" / "windows").glob("closed_loop_*.npz"))
    assert sorted(p.name for p in d.iterdir()) == ["tiny.toml", "tiny_paper.toml", "work"]
    assert OnnxSlipModel(out).predict(np.full((3, 20), 0.1, np.float32)).shape == (3,)


def test_a_rerun_skips_every_finished_stage(first_run):
    d, recipe, out, _ = first_run
    before = {p.name: p.stat().st_mtime_ns for p in (d / "work" / "stages").glob("*.onnx")}
    lines: list[str] = []
    t0 = time.perf_counter()
    again = run_recipe(recipe, work_dir=d / "work", log=lines.append)
    assert trained_stages(lines) == [] and skipped_stages(lines) == ["a", "b", "c"]
    assert again == out and time.perf_counter() - t0 < 10
    assert {p.name: p.stat().st_mtime_ns for p in (d / "work" / "stages").glob("*.onnx")} == before


def test_resume_after_an_interruption_trains_only_the_unfinished_stages_and_gives_the_same_model(first_run,
                                                                                                   tmp_path):
    d, recipe, out, _ = first_run
    work = tmp_path / "work"
    shutil.copytree(d / "work", work)
    # Interrupted in stage b: its model may be half-written, and it has no stamp yet.
    (work / "stages" / "b.stamp.json").unlink()
    (work / "stages" / "b.onnx").write_bytes(b"half-written")
    (work / "stages" / "c.stamp.json").unlink()
    (work / "stages" / "c.onnx").unlink()
    lines: list[str] = []
    run_recipe(recipe, work_dir=work, log=lines.append)
    assert skipped_stages(lines) == ["a"] and trained_stages(lines) == ["b", "c"]
    # deterministic: the resumed run makes the uninterrupted run's models byte for byte
    for name in ("b", "c"):
        assert sha256_file(work / "stages" / f"{name}.onnx") == sha256_file(d / "work" / "stages" / f"{name}.onnx")


def test_a_changed_stage_config_retrains_that_stage_and_the_stages_after_it(first_run, tmp_path):
    d, _, _, _ = first_run
    work = tmp_path / "work"
    shutil.copytree(d / "work", work)
    changed = write_recipe(tmp_path, "changed.toml", paper=d / "tiny_paper.toml", b_epochs=2)
    lines: list[str] = []
    run_recipe(changed, work_dir=work, log=lines.append)
    assert skipped_stages(lines) == ["a"] and trained_stages(lines) == ["b", "c"]
    assert sha256_file(work / "stages" / "b.onnx") != sha256_file(d / "work" / "stages" / "b.onnx")


def test_a_changed_default_retrains_everything(first_run, tmp_path):
    d, _, _, _ = first_run
    work = tmp_path / "work"
    shutil.copytree(d / "work", work)
    changed = write_recipe(tmp_path, "changed.toml", paper=d / "tiny_paper.toml", a_epochs=3)
    lines: list[str] = []
    run_recipe(changed, work_dir=work, log=lines.append)
    assert trained_stages(lines) == ["a", "b", "c"]


def test_a_changed_paper_dataset_config_retrains_everything(first_run, tmp_path):
    """The paper dataset config counts by its content: same path, other seed -> every stage again."""
    d, _, _, _ = first_run
    work = tmp_path / "work"
    shutil.copytree(d / "work", work)
    paper = tmp_path / "tiny_paper.toml"
    paper.write_text(TINY_PAPER.replace("seed = 3", "seed = 4"))
    recipe = tmp_path / "tiny.toml"
    recipe.write_text((d / "tiny.toml").read_text().replace(str(d / "tiny_paper.toml"), str(paper)))
    lines: list[str] = []
    run_recipe(recipe, work_dir=work, log=lines.append)
    assert trained_stages(lines) == ["a", "b", "c"]
    paper.write_text(TINY_PAPER)   # back to the first run's content: a's inputs match the first run's again
    recipe.write_text((d / "tiny.toml").read_text())
    lines = []
    run_recipe(recipe, work_dir=work, log=lines.append)
    assert trained_stages(lines) == ["a", "b", "c"]   # retrained: the stamps hold the other run's inputs now
    assert sha256_file(work / "stages" / "c.onnx") == sha256_file(d / "work" / "stages" / "c.onnx")


def test_a_tampered_stage_model_is_retrained(first_run, tmp_path):
    d, recipe, _, _ = first_run
    work = tmp_path / "work"
    shutil.copytree(d / "work", work)
    (work / "stages" / "c.onnx").write_bytes((work / "stages" / "a.onnx").read_bytes())
    lines: list[str] = []
    run_recipe(recipe, work_dir=work, log=lines.append)
    assert skipped_stages(lines) == ["a", "b"] and trained_stages(lines) == ["c"]
    assert sha256_file(work / "stages" / "c.onnx") == sha256_file(d / "work" / "stages" / "c.onnx")


def test_out_gets_a_copy_of_the_result_and_its_metadata(first_run, tmp_path):
    d, recipe, out, _ = first_run
    got = run_recipe(recipe, work_dir=d / "work", out_path=tmp_path / "m.onnx", log=lambda s: None)
    assert got == tmp_path / "m.onnx"
    assert got.read_bytes() == out.read_bytes()
    assert json.loads((tmp_path / "m.json").read_text())["onnx_sha256"] == sha256_file(out)
    with pytest.raises(RecipeError, match=r"output path must end in \.onnx, got '.*m\.pt'"):
        run_recipe(recipe, work_dir=d / "work", out_path=tmp_path / "m.pt", log=lambda s: None)


@pytest.mark.parametrize("extra, message", [
    ('[[stages]]\nname = "d"\ntraining = { init = "e" }\n',
     r"stages\[3\] \(d\)\.training\.init = 'e': expected the name of an earlier stage \(a, b, c\)"),
    ('[[stages]]\nname = "a"\n', r"stages\[3\] \(a\)\.name = 'a': a stage of that name comes earlier"),
    ('[[stages]]\nname = "../x"\n', r"stages\[3\]\.name = '\.\./x': expected lower-case letters"),
    ('[[stages]]\nname = "d"\n[stages.dagger]\npolicy = ["/etc/passwd"]\n',
     r"dagger\.policy = '/etc/passwd': expected the name of an earlier stage"),
    ('[[stages]]\nname = "d"\nlr = 1\n', r"stages\[3\] \(d\)\.lr: unknown key"),
    ('[[stages]]\nname = "d"\ntraining = { epochs = 0 }\n', r"training\.epochs = 0: expected an integer >= 1"),
    ('[[stages]]\nname = "d"\ntraining = 3\n', r"stages\[3\] \(d\)\.training = 3: expected a table"),
    ('[[stages]]\nname = "d"\ndagger = "v4b"\n', r"stages\[3\] \(d\)\.dagger = 'v4b': expected a table"),
    ('[[stages]]\nname = "d"\n[stages.dagger]\nruns = 4\n', r"dagger\.policy = \[\]: expected an ONNX path"),
])
def test_bad_recipes_are_refused_before_any_training_with_the_value_named(tmp_path, extra, message):
    recipe = write_recipe(tmp_path, extra=extra)
    with pytest.raises(RecipeError, match=message):
        run_recipe(recipe, work_dir=tmp_path / "work", log=lambda s: None)
    assert not (tmp_path / "work").exists() or not list((tmp_path / "work").rglob("*.onnx"))


def test_too_few_optimiser_steps_are_refused_with_the_numbers(tmp_path):
    """torch's one-cycle schedule divides by zero at exactly 10 steps: refused (< 20), not a traceback."""
    recipe = write_recipe(tmp_path, extra='[[stages]]\nname = "d"\ntraining = { epochs = 1, batch_size = 4096 }\n')
    recipe.write_text(recipe.read_text().replace('result = "c"', 'result = "d"'))
    with pytest.raises(ValueError, match=r"training: 1 optimiser steps \(training\.epochs = 1 x 1 batches of "
                                         r"training\.batch_size = 4096 over \d+ windows\); the one-cycle schedule "
                                         r"needs at least 20: raise epochs or lower batch_size"):
        run_recipe(recipe, work_dir=tmp_path / "work", log=lambda s: None)
    assert not (tmp_path / "work" / "stages" / "d.onnx").exists()
    assert not (tmp_path / "work" / "stages" / "d.stamp.json").exists()


def test_a_result_that_is_no_stage_is_refused(tmp_path):
    recipe = write_recipe(tmp_path)
    recipe.write_text(recipe.read_text().replace('result = "c"', 'result = "zz"'))
    with pytest.raises(RecipeError, match=r"result = 'zz': expected the name of a stage \(a, b, c\)"):
        load_recipe(recipe)


def test_the_stages_after_the_result_are_not_trained(tmp_path):
    recipe = write_recipe(tmp_path)
    recipe.write_text(recipe.read_text().replace('result = "c"', 'result = "b"'))
    assert [s.name for s in load_recipe(recipe).stages] == ["a", "b"]


def test_a_recipe_file_name_unfit_for_a_path_needs_an_explicit_work_dir(tmp_path):
    recipe = write_recipe(tmp_path, name="My Recipe.toml")
    with pytest.raises(RecipeError, match=r"recipe file name 'My Recipe': no default work dir for it"):
        run_recipe(recipe, log=lambda s: None)


def test_a_stage_referring_to_a_later_stage_is_refused(tmp_path):
    paper = tmp_path / "p.toml"
    paper.write_text(TINY_PAPER)
    text = tiny_recipe(str(paper)).replace('training = { init = "a", epochs = 1 }', 'training = { init = "c" }')
    (tmp_path / "r.toml").write_text(text)
    with pytest.raises(RecipeError, match=r"stages\[1\] \(b\)\.training\.init = 'c': expected the name of an "
                                          r"earlier stage \(a\)"):
        load_recipe(tmp_path / "r.toml")


@pytest.mark.parametrize("name", ["nosuch", "../configs/paper", "/etc/passwd", "quick;rm -rf x"])
def test_unknown_recipe_names_are_refused(name):
    with pytest.raises(RecipeError, match=r"expected a shipped recipe name \(default, finetune, quick\) or the path of an "
                                          r"existing \.toml recipe file"):
        load_recipe(name)


def test_the_shipped_recipes_load_and_the_default_chain_is_the_models_history():
    assert recipe_names() == ["default", "finetune", "quick"]
    default = load_recipe("default")
    assert [s.name for s in default.stages] == ["v4b", "v5", "v6", "v7", "v8", "slope_v1", "v11", "v13"]
    assert default.result == "v13"
    by = {s.name: s for s in default.stages}
    assert by["v13"].inputs() == ["v11", "v4b", "v5", "v6", "v7", "slope_v1"]
    assert by["v11"].raw["training"]["init"] == "v8"
    quick = load_recipe("quick")
    assert [s.name for s in quick.stages] == ["quick"]
    finetune = load_recipe("finetune")   # the shipped model fine-tuned on a domain (tests/test_domain_training.py)
    assert [s.inputs() for s in finetune.stages] == [["shipped"]] and "domain" in finetune.stages[0].raw


def test_train_without_torch_ends_in_one_line_naming_the_extra(tmp_path):
    fake = tmp_path / "no_torch" / "torch"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'torch'\", name='torch')\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "no_torch"))
    for args in (["--recipe", "quick"], []):
        r = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "train", *args, "--out",
                            str(tmp_path / "m.onnx")], capture_output=True, text=True, env=env, timeout=120,
                           cwd=tmp_path)
        assert r.returncode == 2
        assert r.stdout == ""
        assert r.stderr == ("optislip train: error: training needs PyTorch, which is not installed; install the "
                            "train extra: pip install 'optislip[train]'\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["no_torch"]


@pytest.mark.slow
@pytest.mark.train
@pytest.mark.skipif(os.environ.get("OPTISLIP_TRAIN_SLOW") != "1",
                    reason="the full quick recipe (~2 min); OPTISLIP_TRAIN_SLOW=1 runs it")
def test_the_quick_recipe_beats_the_papers_table1_test_rmse(tmp_path):
    from optislip.estimator.paper import TABLE1

    t0 = time.perf_counter()
    out = run_recipe("quick", work_dir=tmp_path / "work", out_path=tmp_path / "quick.onnx", log=print)
    seconds = time.perf_counter() - t0
    rmse = json.loads((tmp_path / "quick.json").read_text())["metrics"]["rmse"]
    print(f"quick recipe: {seconds:.0f} s, Table I {rmse}")
    assert out.is_file() and rmse["test"] < TABLE1["test"]


def test_the_recipes_ship_as_package_data_and_load_from_an_installed_tree(tmp_path):
    """The package as setuptools builds it (pyproject's package data), imported from outside the repository:
    both recipes are there and load (their stages name no repository path)."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    lib = tmp_path / "lib"
    subprocess.run([sys.executable, "-c", "import setuptools; setuptools.setup()", "-q", "build_py",
                    "--build-lib", str(lib)], cwd=root, check=True, capture_output=True, timeout=120)
    code = ("import optislip.estimator.recipe as r; "
            "print(r.__file__); print(r.recipe_names()); "
            "print([s.name for s in r.load_recipe('default').stages], r.load_recipe('quick').result)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(lib)),
                         capture_output=True, text=True, check=True, timeout=120).stdout.splitlines()
    assert out[0] == str(lib / "optislip" / "estimator" / "recipe.py")
    assert out[1] == "['default', 'finetune', 'quick']"
    assert out[2] == "['v4b', 'v5', 'v6', 'v7', 'v8', 'slope_v1', 'v11', 'v13'] quick"


def test_the_cli_trains_a_recipe_resumes_it_and_refuses_mixed_options(tmp_path):
    recipe = write_recipe(tmp_path)
    cmd = [sys.executable, "-m", "optislip.cosim.cli", "train", "--recipe", str(recipe), "--work",
           str(tmp_path / "work"), "--out", str(tmp_path / "out" / "m.onnx")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert [ln.split("] ")[0].split("[stage ")[1] for ln in r.stdout.splitlines() if "] training (after" in ln] == \
        ["1/3 a", "2/3 b", "3/3 c"]
    assert (tmp_path / "out" / "m.onnx").read_bytes() == (tmp_path / "work" / "stages" / "c.onnx").read_bytes()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.count(": skipped") == 3
    for extra, message in ((["--config", str(recipe)], "give either --config or --recipe, not both"),):
        r = subprocess.run(cmd + extra, capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert (r.returncode, r.stdout, r.stderr) == (2, "", f"optislip train: error: {message}\n")
    r = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "train", "--work", str(tmp_path / "w2")],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert (r.returncode, r.stderr) == (2, "optislip train: error: --work is for recipes (their stages and window "
                                           "sets); a single config has none\n")
    assert not (tmp_path / "w2").exists()


def test_shipped_names_the_shipped_model_and_stamps_like_a_stage_with_its_bytes(tmp_path):
    """``shipped`` (a fine-tune of the package's model) is a valid reference, not a stage name; its stamp is
    that of the same stage referring to an earlier stage whose model has the shipped bytes (so a stage of the
    default recipe started from v13 and the same stage started from the shipped v13 are one stage)."""
    from optislip.estimator.recipe import SHIPPED, Stage, shipped_model, stage_stamp

    recipe = write_recipe(tmp_path, extra='[[stages]]\nname = "d"\ntraining = { init = "shipped" }\n'
                                          '[stages.dagger]\npolicy = ["shipped"]\nruns = 4\n')
    recipe.write_text(recipe.read_text().replace('result = "c"', 'result = "d"'))
    stage = load_recipe(recipe).stages[-1]
    assert stage.inputs() == [SHIPPED]
    same = Stage("d", {**stage.raw, "training": {**stage.raw["training"], "init": "c"},
                       "dagger": {**stage.raw["dagger"], "policy": ["c"]}})
    copy = tmp_path / "c.onnx"
    shutil.copyfile(shipped_model(), copy)
    assert stage_stamp(stage, lambda n: shipped_model() if n == SHIPPED else copy) == stage_stamp(
        same, lambda n: copy)
    bad = write_recipe(tmp_path, name="bad.toml", extra='[[stages]]\nname = "shipped"\n')
    with pytest.raises(RecipeError, match=r"name = 'shipped': reserved for the shipped model"):
        load_recipe(bad)
