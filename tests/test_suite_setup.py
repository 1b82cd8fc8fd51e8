"""How the suite itself runs: CI runs exactly the README's test command, whose tools the ``test`` extra
installs, and the xdist scheduling (tests/harness/scheduling.py) keeps each file on one worker, the longest
files first, without changing which tests run."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

from harness import scheduling
from harness.child import child_env

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


def readme_test_command() -> str:
    """The command of the README's "Tests" block (the line after the "Tests —" paragraph's fence)."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^Tests — .*?\n```bash\n(.+?)\n```", text, flags=re.M | re.S)
    assert m, "README: no ```bash block after the 'Tests —' paragraph"
    return m.group(1).strip()


def _inner_env() -> dict[str, str]:
    """The environment of an inner pytest run: the harness importable, none of this run's pytest settings."""
    return {k: v for k, v in child_env().items() if not k.startswith("PYTEST_")}


def test_ci_runs_exactly_the_readme_test_command():
    command = readme_test_command()
    assert "pytest" in command, command
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert lines[-1] == command, (lines[-1], command)
    assert sum(ln == command for ln in lines) == 1


def test_the_test_extra_installs_what_the_test_command_uses():
    command = readme_test_command()
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["test"]
    names = {re.split(r"[<>=!~\[ ;]", req, maxsplit=1)[0].lower() for req in extra}
    assert "pytest" in names
    if re.search(r"(^|\s)(-n|--numprocesses)(\s|=)", command):
        assert "pytest-xdist" in names, extra


def test_run_first_lists_existing_test_files_once():
    assert len(set(scheduling.RUN_FIRST)) == len(scheduling.RUN_FIRST)
    missing = [name for name in scheduling.RUN_FIRST if not (TESTS / name).is_file()]
    assert not missing, f"harness/scheduling.py RUN_FIRST names no test file: {missing}"


class _Item:
    def __init__(self, path: str, name: str) -> None:
        self.path = Path(path)
        self.name = name


def test_order_puts_the_long_files_first_and_keeps_every_other_order():
    first, second = scheduling.RUN_FIRST[:2]
    items = [_Item(f"/t/{f}", n) for f, n in [("test_a.py", "a1"), (second, "s1"), ("test_z.py", "z1"),
                                              (first, "f1"), ("test_a.py", "a2"), (second, "s2"),
                                              (first, "f2"), ("test_b.py", "b1")]]
    before = list(items)
    scheduling.order_items(items)
    assert [i.name for i in items] == ["f1", "f2", "s1", "s2", "a1", "z1", "a2", "b1"]
    assert sorted(map(id, items)) == sorted(map(id, before))  # the same tests, reordered only


def test_under_xdist_each_file_runs_on_one_worker_and_the_long_file_starts_first(tmp_path):
    """An inner ``pytest -n 2`` with this suite's conftest hooks: every test of a file on the same worker,
    the RUN_FIRST file's tests before the others on their worker, and all tests run."""
    first = scheduling.RUN_FIRST[0]
    log = tmp_path / "log.jsonl"
    body = textwrap.dedent(f"""
        import json, os, time
        import pytest

        @pytest.mark.parametrize("i", range(6))
        def test_record(i):
            with open({str(log)!r}, "a") as fh:
                fh.write(json.dumps([__name__, i, os.environ["PYTEST_XDIST_WORKER"], time.time()]) + "\\n")
    """)
    names = ["test_alpha.py", "test_beta.py", "test_gamma.py", first]
    for name in names:
        (tmp_path / name).write_text(body)
    (tmp_path / "conftest.py").write_text(textwrap.dedent("""
        import pytest
        from harness import scheduling

        def pytest_collection_modifyitems(items):
            scheduling.order_items(items)

        @pytest.hookimpl(optionalhook=True)
        def pytest_xdist_make_scheduler(config, log):
            return scheduling.make_scheduler(config, log)
    """))
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "2", "-p", "no:cacheprovider",
                           "--rootdir", str(tmp_path), str(tmp_path)], capture_output=True, text=True,
                          timeout=300, env=_inner_env(), cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "24 passed" in proc.stdout, proc.stdout[-2000:]
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(rows) == 24
    workers: dict[str, set[str]] = {}
    for module, _, worker, _ in rows:
        workers.setdefault(module, set()).add(worker)
    assert all(len(w) == 1 for w in workers.values()), workers  # loadfile: a file never splits
    assert len(set().union(*workers.values())) == 2, workers  # and both workers get work
    first_module = first.removesuffix(".py")
    mine = [r for r in rows if r[2] == next(iter(workers[first_module]))]
    assert min(mine, key=lambda r: r[3])[0] == first_module  # its worker started with it


def test_without_xdist_the_order_is_the_same_and_nothing_is_lost(tmp_path):
    first = scheduling.RUN_FIRST[0]
    for name in ("test_alpha.py", first):
        (tmp_path / name).write_text(f"def test_one():\n    print({name!r})\n")
    (tmp_path / "conftest.py").write_text("from harness import scheduling\n\n\n"
                                          "def pytest_collection_modifyitems(items):\n"
                                          "    scheduling.order_items(items)\n")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
                           "--collect-only", "--rootdir", str(tmp_path), str(tmp_path)], capture_output=True,
                          text=True, timeout=120, env=_inner_env(), cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    collected = [ln for ln in proc.stdout.splitlines() if "::test_one" in ln]
    assert collected == [f"{first}::test_one", "test_alpha.py::test_one"], proc.stdout
