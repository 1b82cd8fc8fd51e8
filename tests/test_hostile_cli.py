"""Hostile input to the ``optislip`` command line, scenario files, campaign result sets and the Dask cluster.

Every case asserts the exact outcome: refused with a named reason in ONE stderr line and the documented
exit code (1 run failed, 2 bad input, 3 internal error), no traceback, no file outside the output folder,
bounded time; or run correctly.
"""

from __future__ import annotations

import http.server
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import pytest

from optislip.common.atomic import atomic_dir, replaceable_dir_problem
from optislip.common.friction_check import negative_friction_problems
from optislip.common.toml_input import MAX_TOML_BYTES, TomlInputError, read_toml
from optislip.cosim.campaign import SchedulerError, cap_workers, parse_scheduler, probe_scheduler
from optislip.cosim.cli import one_line
from optislip.cosim.scenarios import ScenarioError, paper_scenario, scenario_from_file
from optislip.estimator.config import ConfigError, load_config

TINY = 'name = "tiny"\nv0 = 8.0\n[[segments]]\nsurface = "dry_asphalt"\n'


def cli(*args: str, cwd: Path, timeout: float = 120, prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """Run ``optislip ARGS`` in a subprocess (behind ``prefix``, e.g. a mount namespace)."""
    env = dict(os.environ, OPTISLIP_CACHE=os.environ.get("OPTISLIP_CACHE", str(Path(tempfile.gettempdir(), "oc"))))
    return subprocess.run([*prefix, sys.executable, "-m", "optislip.cosim.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def refused(proc: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    """Assert ONE stderr line, exit ``code``, no traceback, every needle in the line; return the line."""
    err = proc.stderr
    assert proc.returncode == code, (proc.returncode, err, proc.stdout[-500:])
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip() and "warning:" not in ln]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def files_under(d: Path) -> set[Path]:
    return set(d.rglob("*"))


# --------------------------------------------------------------------------------------------------------
# The one TOML reader


def test_toml_reader_refuses_each_hostile_file_by_name(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'name = "caf\xe9"\n')
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * MAX_TOML_BYTES + "\n")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # opening it would block forever
    cases = {deep: "nested too deeply", latin: "not UTF-8 text (byte 0xe9 at offset 11)",
             big: f"expected at most {MAX_TOML_BYTES}", tmp_path: "is a directory",
             tmp_path / "missing.toml": "does not exist", fifo: "not a regular file"}
    for path, reason in cases.items():
        with pytest.raises(TomlInputError) as info:
            read_toml(path, "scenario file")
        assert str(path) in str(info.value) and reason in str(info.value), str(info.value)
    # 32 levels pass, 33 do not (tomllib itself would take a few hundred)
    ok = tmp_path / "ok.toml"
    ok.write_text("a = " + "[" * 32 + "]" * 32 + "\n")
    assert read_toml(ok)["a"]
    ok.write_text("a = " + "[" * 33 + "]" * 33 + "\n")
    with pytest.raises(TomlInputError, match="nested too deeply"):
        read_toml(ok)


def test_training_config_reader_uses_it(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("[dataset]\nsplit = " + "[" * 5000 + "]" * 5000 + "\n")
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b"[model]\nactivation = \"r\xffelu\"\n")
    for path, reason in ((deep, "nested too deeply"), (latin, "not UTF-8"), (tmp_path, "is a directory")):
        with pytest.raises(ConfigError, match=reason) as info:
            load_config(path)
        assert str(path) in str(info.value)


# --------------------------------------------------------------------------------------------------------
# Scenario files


def scenario(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.parametrize("text, needle", [
    # the case that accelerated the car to 1845 m/s while braking: mu < 0 beyond the peak
    ('[[segments]]\nburckhardt = [0.2, 30.0, 1.5]\n', "segments[0].burckhardt: Burckhardt c1 = 0.2, c2 = 30.0, c3 = 1.5 give mu(slip = 1) = -1.3 < 0"),
    ('[[segments]]\nburckhardt = [-1.0, 30.0, 0.0]\n', "Burckhardt c1 = -1.0, c2 = 30.0: expected c1 >= 0 and c2 >= 0"),
    ('[[segments]]\nmagic_formula = { B = 10.0, C = 1.9, D = -1.0, E = 0.97 }\n', "segments[0].magic_formula"),
    # C > 2 drives sin() below 0 for large slip although mu(0) = 0 and mu is positive at first
    ('[[segments]]\nmagic_formula = { B = 10.0, C = 3.5, D = 1.0, E = 0.0 }\n', "mu = D sin(C atan(phi)) < 0 there"),
    ('v0 = 1000.5\n[[segments]]\nsurface = "snow"\n', "v0: must be at most 1000 m/s, got 1000.5"),
    ('v0 = inf\n[[segments]]\nsurface = "snow"\n', "v0: must be a positive finite number, got inf"),
    ('step = nan\n[[segments]]\nsurface = "snow"\n', "step: must be a positive finite number, got nan"),
    ('step = 0.0\n[[segments]]\nsurface = "snow"\n', "step: must be a positive finite number, got 0.0"),
    ('step = 2.0\n[[segments]]\nsurface = "snow"\n', "step: must be at most 1 s, got 2.0"),
    ('colour = "red"\n[[segments]]\nsurface = "snow"\n', "colour: unknown key"),
    ('name = "../../etc/passwd"\n[[segments]]\nsurface = "snow"\n', "got '../../etc/passwd'"),
    ('name = "-rf"\n[[segments]]\nsurface = "snow"\n', "got '-rf'"),
    ('name = "a|b"\n[[segments]]\nsurface = "snow"\n', "got 'a|b'"),
    ('name = "x\\u001b[2J"\n[[segments]]\nsurface = "snow"\n', "got 'x\\x1b[2J'"),
    # a TOML integer too large for a float: refused by key, not an OverflowError
    ("v0 = " + "9" * 400 + '\n[[segments]]\nsurface = "snow"\n', "v0: must be a positive finite number, got 99999"),
    ('[vehicle]\nmass = ' + "9" * 400 + '\n[[segments]]\nsurface = "snow"\n', "... (400 characters)"),
    ('name = "' + "n" * 100_000 + '"\n[[segments]]\nsurface = "snow"\n', "... (100002 characters)"),
])
def test_bad_scenario_values_are_refused_by_key(tmp_path, text, needle):
    with pytest.raises(ScenarioError) as info:
        scenario_from_file(scenario(tmp_path, text))
    assert needle in str(info.value), str(info.value)


def test_many_problems_are_counted_and_the_message_stays_short(tmp_path):
    text = "".join(f"k{i} = {i}\n" for i in range(5000)) + '[[segments]]\nsurface = "snow"\n'
    with pytest.raises(ScenarioError) as info:
        scenario_from_file(scenario(tmp_path, text))
    assert len(info.value.problems) == 5000
    assert "5000 problem(s)" in str(info.value) and "... and 4980 more" in str(info.value)
    assert len(str(info.value)) < 5000


def test_friction_check_accepts_every_shipped_surface_and_the_paper_scenarios():
    from optislip.common.friction import SURFACES

    for name, curve in SURFACES.items():
        assert negative_friction_problems(curve.model, curve.params) == [], name
    assert negative_friction_problems(1, (10.0, 1.9, 1.0, 0.97)) == []
    assert negative_friction_problems(1, (12.0, 2.3, 0.82, 1.0)) == []
    # mu(1) = 0 exactly is allowed (non-negative), just below is not
    c1, c2 = 1.0, 20.0
    c3 = c1 * (1 - __import__("math").exp(-c2))
    assert negative_friction_problems(0, (c1, c2, c3)) == []
    assert negative_friction_problems(0, (c1, c2, c3 + 1e-6)) != []
    with pytest.raises(ValueError, match="friction model 2: expected 0 / 'burckhardt' or 1 / 'magic_formula'"):
        negative_friction_problems(2, (1, 2, 3))
    for name in ("D", "D-S-D"):
        paper_scenario(name)  # built-ins pass __post_init__'s checks


def test_a_scenario_name_used_as_a_path_is_refused_in_code_too():
    sc = paper_scenario("D")
    for bad in ("../x", "a/b", "", ".", "..", " lead", "x" * 65, "tab\there"):
        with pytest.raises(ScenarioError, match="name: must be 1-64"):
            sc.with_(name=bad)
    assert sc.with_(name="D-S@100m ok").name == "D-S@100m ok"


# --------------------------------------------------------------------------------------------------------
# The command line: one line, documented exit code, nothing written


def test_help_documents_the_exit_codes(tmp_path):
    proc = cli("campaign", "--help", cwd=tmp_path)
    assert proc.returncode == 0
    for line in ("0  success", "1  the run failed", "2  bad input", "3  internal error", "--dashboard",
                 "--scheduler-timeout"):
        assert line in proc.stdout


def test_user_mistakes_end_in_one_line_and_exit_2(tmp_path):
    scen_dir = tmp_path / "scen"
    scen_dir.mkdir()
    deep = scenario(tmp_path, "a = " + "[" * 5000 + "]" * 5000 + "\n", "deep.toml")
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'name = "\xff"\n[[segments]]\nsurface = "snow"\n')
    neg = scenario(tmp_path, '[[segments]]\nburckhardt = [0.2, 30.0, 1.5]\n', "neg.toml")
    a_file = scenario(tmp_path, TINY, "tiny.toml")
    out = tmp_path / "out"
    cases = [
        (("simulate", str(deep)), ("deep.toml", "nested too deeply")),
        (("simulate", str(latin)), ("latin.toml", "not UTF-8")),
        (("simulate", str(neg)), ("neg.toml", "segments[0].burckhardt", "< 0")),
        (("simulate", str(scen_dir)), ("scen", "is a directory, expected a TOML file")),
        (("simulate", "D-X-D"), ("'D-X-D'", "neither a built-in name")),
        (("simulate", str(tmp_path / "nope.toml")), ("nope.toml", "neither a built-in name")),
        (("simulate", "D", "--out", str(a_file)), ("--out", "tiny.toml", "is a file, expected a folder")),
        (("simulate", "D", "--out", str(a_file / "sub")), ("tiny.toml", "is a file, expected a folder")),
        (("simulate", "D", "--controller", "bang"), ("--controller", "'bang'")),
        (("simulate", "D", "--fmi", "4"), ("--fmi must be 2 or 3, got '4'",)),
        (("campaign", "--scenarios", f"D,{deep}"), ("deep.toml", "nested too deeply")),
        (("campaign", "--scenarios", "D,Q"), ("'Q'", "neither a built-in name")),
        (("campaign", "--scenarios", ""), ("no scenarios given",)),  # Path("") is the current folder
        (("campaign", "--workers", "0"), ("--workers", "expected an integer >= 1, got '0'")),
        (("campaign", "--workers", "-3"), ("--workers", "got '-3'")),
        (("campaign", "--workers", "two"), ("--workers", "got 'two'")),
        (("campaign", "--scheduler", "http://127.0.0.1:8787"), ("'http://127.0.0.1:8787'", "scheme 'http://'",
                                                                "expected tcp://HOST:PORT")),
        (("campaign", "--scheduler", "tls://127.0.0.1:8786"), ("scheme 'tls://' is not supported",)),
        (("campaign", "--scheduler", "tcp://127.0.0.1:99999"), ("malformed",)),
        (("campaign", "--scheduler", "127.0.0.1:8786"), ("malformed", "expected tcp://HOST:PORT")),
        (("campaign", "--scheduler-timeout", "inf"), ("--scheduler-timeout", "got 'inf'")),
        (("campaign", "--dashboard", "--out", str(out)), ("--dashboard needs --scheduler local",)),
        (("campaign", "--out", str(a_file)), ("--out", "is a file, expected a folder")),
        (("campaign", "--out", "."), ("is the current folder",)),
        (("build", "--out", str(a_file)), ("--out", "is a file, expected a folder")),
        (("evaluate", "--model", str(scen_dir)), ("--model", "is a folder, expected an ONNX file")),
        (("evaluate", "--model", str(tmp_path / "m.onnx")), ("m.onnx", "does not exist")),
        (("evaluate", "--config", str(latin), "--out", str(out)), ("latin.toml", "not UTF-8")),
        (("train", "--config", str(deep), "--out", str(out / "m.onnx")), ("deep.toml", "nested too deeply")),
        (("train", "--config", str(scen_dir)), ("scen", "is a directory")),
        (("train", "--out", str(scen_dir)), ("--out", "is a folder, expected a file path")),
        (("export", str(scen_dir)), ("model", "is a folder, expected an ONNX file")),
        (("export", str(tmp_path / "gone.onnx")), ("gone.onnx", "does not exist")),
        (("ssp", "D", "--out", str(scen_dir)), ("--out", "is a folder, expected a file path")),
        (("ssp", str(neg)), ("neg.toml", "< 0")),
    ]
    before = files_under(tmp_path)
    for args, needles in cases:
        t0 = time.monotonic()
        refused(cli(*args, cwd=tmp_path), 2, *needles)
        assert time.monotonic() - t0 < 60, args
    assert files_under(tmp_path) == before  # nothing written anywhere, not even an empty --out


def _read_only_folder(folder: Path) -> tuple[str, ...]:
    """A command prefix under which ``folder`` is read-only: permission bits for a normal user; for root
    (which ignores them) a read-only tmpfs mounted on it in a private mount namespace."""
    if os.geteuid() != 0:
        os.chmod(folder, 0o555)
        return ()
    prefix = ("unshare", "-m", "sh", "-c", 'mount -t tmpfs -o ro,size=64k tmpfs "$0" && exec "$@"', str(folder))
    try:
        ok = subprocess.run([*prefix, "sh", "-c", 'test ! -w "$0"', str(folder)], capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        ok = None
    if ok is None or ok.returncode != 0:
        pytest.skip("running as root without mount namespaces: no way to make a folder read-only for root")
    return prefix


def test_read_only_out_is_refused_before_any_work(tmp_path):
    """A read-only --out (or one under a read-only folder) for every command, checked up front."""
    ro = tmp_path / "ro"
    ro.mkdir()
    prefix = _read_only_folder(ro)
    try:
        cases = [("build", "--out", str(ro)), ("evaluate", "--out", str(ro / "r")),
                 ("simulate", "D", "--out", str(ro / "sim")), ("campaign", "--scenarios", "D", "--out", str(ro)),
                 ("campaign", "--out", str(ro / "new" / "deeper")), ("train", "--out", str(ro / "m.onnx")),
                 ("export", __file__, "--out", str(ro / "e.fmu")), ("ssp", "D", "--out", str(ro / "d.ssp"))]
        for args in cases:
            t0 = time.monotonic()
            refused(cli(*args, cwd=tmp_path, prefix=prefix), 2, str(ro), "is not writable")
            assert time.monotonic() - t0 < 30, args  # refused before a campaign/build/training starts
        assert list(ro.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["ro"]
    finally:
        os.chmod(ro, 0o755)


def test_one_line_escapes_control_characters_and_caps_length():
    assert one_line("a\n  - b\n  - c") == "a; b; c"
    assert one_line("x: 2 problem(s):\n  - p\n  - q") == "x: 2 problem(s): p; q"
    assert one_line("evil \x1b[2J\u202e name") == "evil \\x1b[2J\\u202e name"
    long = one_line("y" * 10_000)
    assert len(long) < 2100 and long.endswith("(8000 more characters)")


def test_an_internal_error_is_one_line_exit_3_and_a_traceback_only_with_debug(tmp_path):
    """A bug (an unexpected exception) in a command: exit 3, one line; --debug adds the traceback."""
    code = textwrap.dedent("""
        import sys
        import optislip.cosim
        from optislip.cosim import cli
        def boom(*args, **kwargs):
            raise KeyError("surprise")
        optislip.cosim.simulate = boom  # what _cmd_simulate calls
        sys.exit(cli.main(sys.argv[1:]))
    """)
    run = lambda *a: subprocess.run([sys.executable, "-c", code, *a], cwd=tmp_path, capture_output=True,  # noqa: E731
                                    text=True, timeout=60)
    line = refused(run("simulate", "D"), 3, "internal error: KeyError: 'surprise'", "--debug")
    assert line.startswith("optislip simulate: internal error")
    dbg = run("simulate", "D", "--debug")
    assert dbg.returncode == 3 and "Traceback" in dbg.stderr and "KeyError: 'surprise'" in dbg.stderr


def test_workers_beyond_the_cores_are_capped_with_a_warning():
    from optislip.cosim.campaign import available_cores

    n = available_cores()
    assert cap_workers(n) == (n, None)
    used, warning = cap_workers(n + 7)
    assert used == n and warning == f"warning: {n + 7} workers exceed the {n} available CPU core(s); using {n}"
    for bad in (0, -1, True, 2.5):
        with pytest.raises(ValueError, match="workers must be an integer >= 1"):
            cap_workers(bad)


# --------------------------------------------------------------------------------------------------------
# --scheduler: refused port, silent listener, HTTP server (127.0.0.1, servers started and stopped here)


class SilentListener:
    """A TCP server on 127.0.0.1 that accepts every connection and never sends a byte."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.conns: list[socket.socket] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while not self.stop.is_set():  # bounded by stop(): accept times out every 0.2 s
            try:
                self.conns.append(self.sock.accept()[0])
            except (socket.timeout, OSError):
                continue

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for c in self.conns:
            c.close()
        self.sock.close()


@pytest.fixture
def silent():
    s = SilentListener()
    yield f"tcp://127.0.0.1:{s.port}"
    s.close()


@pytest.fixture
def http_server():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    t.start()
    yield f"tcp://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()
    t.join(5)


@pytest.fixture
def refused_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # bound, never listening, now closed: connecting is refused
    return f"tcp://127.0.0.1:{port}"


@pytest.mark.parametrize("server, reason", [
    ("refused_port", "cannot connect (Connection refused)"),
    ("silent", "connected but no Dask handshake within 1.5 s"),
    ("http_server", "connected but no Dask handshake within 1.5 s"),
])
def test_unreachable_scheduler_fails_within_the_timeout(request, tmp_path, server, reason):
    address = request.getfixturevalue(server)
    t0 = time.monotonic()
    with pytest.raises(SchedulerError, match=re.escape(reason)):
        probe_scheduler(address, timeout=1.5)
    assert time.monotonic() - t0 < 3.0
    # and through the command line: one line, exit 1, nothing written, before any FMU is built
    t0 = time.monotonic()
    proc = cli("campaign", "--scenarios", "D", "--scheduler", address, "--scheduler-timeout", "1.5",
               "--out", str(tmp_path / "res"), cwd=tmp_path, timeout=60)
    wall = time.monotonic() - t0
    refused(proc, 1, f"scheduler error: scheduler {address}", reason)
    assert wall < 20, wall  # interpreter start + 1.5 s; the silent listener hung forever before
    assert not (tmp_path / "res").exists()


def test_scheduler_address_format():
    assert parse_scheduler("tcp://127.0.0.1:8786") == ("127.0.0.1", 8786)
    assert parse_scheduler("tcp://[::1]:8786") == ("::1", 8786)
    assert parse_scheduler("tcp://sched.example.org:1") == ("sched.example.org", 1)
    for bad in ("tcp://127.0.0.1", "tcp://127.0.0.1:0", "tcp://:8786", "ws://h:1", "inproc://x", "tcp://h:1/x",
                "tcp://h;rm -rf:1", ""):
        with pytest.raises(ValueError, match="expected tcp://HOST:PORT"):
            parse_scheduler(bad)


def _http_status(port: int, path: str) -> int:
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
            return r.status
    except urllib.error.HTTPError as exc:
        return exc.code


def test_local_cluster_has_no_dashboard_unless_asked():
    pytest.importorskip("distributed")
    from optislip.cosim.campaign import local_cluster

    with local_cluster(1) as cluster:
        port = cluster.scheduler.http_server.port
        # Dask always opens the scheduler's HTTP port: loopback, a free port, and nothing behind it
        assert port != 8787
        for path in ("/status", "/info/main/workers.html", "/json/identity.json", "/health", "/metrics"):
            assert _http_status(port, path) == 404, path
        for worker in cluster.scheduler_info["workers"].values():  # the workers' HTTP ports: no routes either
            for wport in (worker.get("services") or {}).values():
                assert _http_status(wport, "/health") == 404 and _http_status(wport, "/metrics") == 404
        probe_scheduler(cluster.scheduler_address, timeout=5)  # a real scheduler passes the probe
    with local_cluster(1, dashboard=True) as cluster:
        port = cluster.scheduler.http_server.port
        assert cluster.dashboard_link.startswith(f"http://127.0.0.1:{port}")
        assert _http_status(port, "/health") == 200 and _http_status(port, "/info/main/workers.html") == 200


# --------------------------------------------------------------------------------------------------------
# Campaign results as one set


OLD_SET = {"runs.csv": "old runs\n", "table2.md": "old table 2\n", "table3.md": "old table 3\n",
           "fig4_closed_loop_smc.png": "old figure\n", "fig4_closed_loop_pi.png": "old pi figure\n"}


def old_results(out: Path) -> dict[str, str]:
    out.mkdir()
    for name, text in OLD_SET.items():
        (out / name).write_text(text)
    (out / "table1.md").write_text("evaluate's table, not a campaign file\n")
    return {p.name: p.read_text() for p in out.iterdir()}


def snapshot(out: Path) -> dict[str, str | bytes]:
    return {p.name: p.read_bytes() for p in out.iterdir()}


CAMPAIGN = dict(estimators=("oracle",), controllers=("smc",), open_loop=False, progress=False)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("tiny")
    (d / "tiny.toml").write_text(TINY)
    return d


def test_a_failure_between_writes_leaves_the_old_set(tmp_path, tiny_dir, monkeypatch):
    from optislip import cosim
    from optislip.cosim import plots

    out = tmp_path / "results"
    old = old_results(out)
    before = snapshot(out)
    written = []

    def fail(series, scenarios, title, path):  # runs.csv and table3.md are written by now
        written.extend(p.name for p in path.parent.iterdir())
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plots, "plot_figure", fail)
    with pytest.raises(OSError, match="No space left"):
        cosim.run_campaign(str(tiny_dir), out_dir=out, **CAMPAIGN)
    assert sorted(written) == ["runs.csv", "table3.md"]  # the failure did come between writes
    assert snapshot(out) == before and set(old) == set(before)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]  # the temporary set is gone

    monkeypatch.undo()
    res = cosim.run_campaign(str(tiny_dir), out_dir=out, **CAMPAIGN)
    now = snapshot(out)
    # the new set whole: owned files of the old set that the new one lacks are gone, table1.md stays
    assert set(now) == {"runs.csv", "table3.md", "fig4_closed_loop_smc.png", "table1.md"}
    assert now["table1.md"] == before["table1.md"]
    assert b"tiny,smc,oracle" in now["runs.csv"] and now["fig4_closed_loop_smc.png"][:4] == b"\x89PNG"
    assert [f.name for f in res.files] == ["runs.csv", "table3.md", "fig4_closed_loop_smc.png"]
    assert all(f.parent == out for f in res.files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_a_campaign_killed_mid_write_leaves_the_old_set(tmp_path, tiny_dir):
    out = tmp_path / "results"
    old_results(out)
    before = snapshot(out)
    code = textwrap.dedent(f"""
        import os, signal
        from optislip import cosim
        from optislip.cosim import plots
        def die(*a, **k):  # killed after runs.csv and table3.md of the new set are written
            os.kill(os.getpid(), signal.SIGKILL)
        plots.plot_figure = die
        cosim.run_campaign({str(tiny_dir)!r}, out_dir={str(out)!r}, **{CAMPAIGN!r})
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert snapshot(out) == before
    # the killed run's half-written set is a hidden sibling, never inside the results folder
    leftovers = [p for p in tmp_path.iterdir() if p.name != "results"]
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".results.") and leftovers[0].name.endswith(".new")
    assert sorted(p.name for p in leftovers[0].iterdir()) == ["runs.csv", "table3.md"]


def test_atomic_dir_swaps_whole_sets_and_refuses_unsafe_folders(tmp_path, monkeypatch):
    out = tmp_path / "set"
    for generation in ("one", "two"):
        with atomic_dir(out, owned=lambda n: n.endswith(".txt")) as tmp:
            (tmp / "a.txt").write_text(generation)
            if generation == "one":
                (tmp / "b.txt").write_text(generation)
        assert out.is_dir() and (out / "a.txt").read_text() == generation
    assert not (out / "b.txt").exists()  # the second set has no b.txt
    # a symlinked folder: the link stays, its target takes the new set
    target = tmp_path / "target"
    target.mkdir()
    link = tmp_path / "link"
    link.symlink_to(target)
    with atomic_dir(link) as tmp:
        (tmp / "x.txt").write_text("x")
    assert link.is_symlink() and (target / "x.txt").read_text() == "x"
    # the fallback without renameat2 gives the same result
    import optislip.common.atomic as atomic

    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("three")
    assert (out / "a.txt").read_text() == "three"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "set", "target"]
    (out / "sub").mkdir()
    monkeypatch.chdir(tmp_path)
    txt = lambda n: n.endswith(".txt")  # noqa: E731
    assert "holds folder(s) 'sub'" in replaceable_dir_problem(out, txt)
    assert replaceable_dir_problem(out) is None  # a set that owns every entry replaces folders too
    assert "is the current folder or holds it" in replaceable_dir_problem(tmp_path)
    assert "is the root folder" in replaceable_dir_problem("/")
    (tmp_path / "plain").write_text("not a folder")
    assert "is a file, expected a folder" in replaceable_dir_problem(tmp_path / "plain")
    with pytest.raises(ValueError, match="holds folder"):
        with atomic_dir(out, owned=txt):
            pass
