"""Binaries for every platform from this machine (issue 16): ``optislip build --platforms all``.

Black-box from outside, as an importer would see the FMUs:
- every FMU passes ``fmpy validate`` and carries exactly the FMI binaries folders of its version (FMI 2:
  linux64, win64, darwin64 -- one universal Mach-O; FMI 3: the five platform tuples);
- every binary (read with ``lief``) has the right format and architecture, exports every function its FMI
  header declares, and depends only on the platform's C runtime;
- the Windows DLLs run under wine64 and the aarch64 Linux binaries under qemu-user: the five-FMU closed loop
  of tests/harness/cloop.c (cross-compiled with ziglang) agrees with the same driver's linux64 run within
  1e-6 relative (other maths libraries: bit equality is impossible). macOS binaries cannot run here; they
  are checked statically only.
wine64 and qemu-user-static (+ libc6-arm64-cross) are Debian packages installed by .ci/run; without them
the run tests skip, except under CI=true where they must run.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from harness.cloop import build_cloop_for, five_fmu_system, host_path, parse_output, parse_trace, write_plan
from harness.fixtures import MODELS, tiny_slip_estimator
from optislip.cosim import build, platforms

pytestmark = pytest.mark.slow
lief = pytest.importorskip("lief")
lief.logging.disable()  # lief warns about zig's (valid) empty Mach-O export-trie offsets

RTOL = 1e-6
WATCH = (("shadow", "slip_opt_hat"), ("estimator", "slip_opt_hat"), ("plant", "slip"))
FMI2_FOLDERS = {"linux64": ("x86_64-linux",), "win64": ("x86_64-windows",),
                "darwin64": ("x86_64-darwin", "aarch64-darwin")}
ELF_MACHINE = {"x86_64": lief.ELF.ARCH.X86_64, "aarch64": lief.ELF.ARCH.AARCH64}
MACHO_CPU = {"x86_64": lief.MachO.Header.CPU_TYPE.X86_64, "aarch64": lief.MachO.Header.CPU_TYPE.ARM64}
# the platform's C runtime and nothing else
ALLOWED_DEPS = {
    "linux": lambda d: d in ("libc.so.6", "libm.so.6"),
    "windows": lambda d: d.lower() == "kernel32.dll" or re.fullmatch(r"api-ms-win-crt-[a-z]+-l1-1-0\.dll", d.lower()),
    "darwin": lambda d: d == "/usr/lib/libSystem.B.dylib",
}


def fmi_functions(fmi_version: int) -> set[str]:
    """Every function the FMI standard's header (fmpy's copy) declares."""
    text = (build.fmi_include_dir() / f"fmi{fmi_version}Functions.h").read_text()
    names = set(re.findall(rf"#define\s+(fmi{fmi_version}\w+)\s+fmi{fmi_version}FullName\(", text))
    assert len(names) > 30, names
    return names


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> dict:
    """``optislip build --platforms all`` into a fresh folder: {(name, version): fmu path}, unpacked copies,
    the build time."""
    out = tmp_path_factory.mktemp("release")
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "build", "--platforms", "all", "--out",
                           str(out / "fmus")], capture_output=True, text=True, timeout=900)
    seconds = time.perf_counter() - start
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    fmus = {(p.stem, int(p.parent.name[3:])): p for p in (out / "fmus").glob("fmi*/*.fmu")}
    assert set(fmus) == {(n, v) for n in MODELS for v in (2, 3)}, sorted(fmus)
    unpacked = {}
    for key, fmu in fmus.items():
        dest = out / "unpacked" / f"{key[0]}-{key[1]}"
        with zipfile.ZipFile(fmu) as zf:
            zf.extractall(dest)
        unpacked[key] = dest
    return {"fmus": fmus, "unpacked": unpacked, "seconds": seconds, "log": proc.stdout}


def test_every_fmu_validates_and_has_every_platform_folder(release):
    from fmpy.validation import validate_fmu

    for (name, v), fmu in release["fmus"].items():
        assert validate_fmu(str(fmu)) == [], (name, v)
        with zipfile.ZipFile(fmu) as zf:
            binaries = sorted(n for n in zf.namelist() if n.startswith("binaries/"))
        folders = FMI2_FOLDERS if v == 2 else {t: (t,) for t in platforms.TARGETS}
        expected = sorted(f"binaries/{folder}/{name}{platforms.TARGETS[ts[0]].suffix}"
                          for folder, ts in folders.items())
        assert binaries == expected, (name, v)   # one library per folder, no import library, no .pdb
    assert "no binaries folder for aarch64-linux" in release["log"]  # FMI 2 says what it left out


def _check_thin(binary, target: platforms.Target, fmi_version: int, name: str, where: str) -> None:
    arch = target.name.split("-")[0]
    if target.system == "linux":
        assert binary.format == lief.Binary.FORMATS.ELF, where
        assert binary.header.machine_type == ELF_MACHINE[arch], where
        deps = list(binary.libraries)
        exports = {f.name for f in binary.exported_functions}
    elif target.system == "windows":
        assert binary.format == lief.Binary.FORMATS.PE, where
        assert binary.header.machine == lief.PE.Header.MACHINE_TYPES.AMD64, where
        assert binary.header.has_characteristic(lief.PE.Header.CHARACTERISTICS.DLL), where
        deps = [lib.name for lib in binary.imports]
        exports = {e.name for e in binary.get_export().entries}
    else:
        assert binary.format == lief.Binary.FORMATS.MACHO, where
        assert binary.header.cpu_type == MACHO_CPU[arch], where
        assert binary.header.file_type == lief.MachO.Header.FILE_TYPE.DYLIB, where
        ids = [lib.name for lib in binary.libraries if lib.command == lief.MachO.LoadCommand.TYPE.ID_DYLIB]
        assert ids == [f"@rpath/{name}.dylib"], (where, ids)   # the install name an importer's dlopen expects
        deps = [lib.name for lib in binary.libraries if lib.command != lief.MachO.LoadCommand.TYPE.ID_DYLIB]
        exports = {f.name.removeprefix("_") for f in binary.exported_functions}
    missing = fmi_functions(fmi_version) - exports
    assert not missing, (where, sorted(missing))
    assert deps and all(ALLOWED_DEPS[target.system](d) for d in deps), (where, deps)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_every_binary_has_the_right_format_exports_and_only_c_runtime_dependencies(release, fmi_version):
    folders = FMI2_FOLDERS if fmi_version == 2 else {t: (t,) for t in platforms.TARGETS}
    for name in MODELS:
        root = release["unpacked"][(name, fmi_version)] / "binaries"
        for folder, target_names in folders.items():
            targets = [platforms.TARGETS[t] for t in target_names]
            path = root / folder / f"{name}{targets[0].suffix}"
            where = f"{name} FMI {fmi_version} {folder}"
            if len(targets) == 1:
                _check_thin(lief.parse(str(path)), targets[0], fmi_version, name, where)
                continue
            fat = lief.MachO.parse(str(path))   # darwin64: one universal Mach-O, x86_64 and arm64
            data = path.read_bytes()
            magic, count = struct.unpack_from(">II", data)
            assert (magic, count) == (0xCAFEBABE, 2) and fat.size == 2, where
            for i in range(count):   # each slice page-aligned (16 KiB, arm64) inside the file, as lipo lays it out
                _, _, offset, size, align = struct.unpack_from(">IIIII", data, 8 + 20 * i)
                assert align == 14 and offset % (1 << align) == 0 and offset + size <= len(data), where
            for binary, target in zip(fat, targets):
                _check_thin(binary, target, fmi_version, name, f"{where} {target.name}")


# ------------------------------------------------------------------------------------------ running

def _wine() -> list[str] | None:
    exe = shutil.which("wine64") or (Path("/usr/lib/wine/wine64") if Path("/usr/lib/wine/wine64").is_file()
                                    else None) or shutil.which("wine")
    return [str(exe)] if exe else None


def _qemu() -> list[str] | None:
    exe = shutil.which("qemu-aarch64-static") or shutil.which("qemu-aarch64")
    return [exe, "-L", "/usr/aarch64-linux-gnu"] if exe and Path("/usr/aarch64-linux-gnu/lib").is_dir() else None


def _runner(target: str) -> list[str]:
    runner = _wine() if target.endswith("-windows") else _qemu()
    if runner is None:
        tool = "wine64" if target.endswith("-windows") else "qemu-user-static and libc6-arm64-cross"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{tool} missing under CI=true (.ci/run installs it)")
        pytest.skip(f"{tool} not installed (Debian packages; .ci/run installs them): {target} binaries not run")
    return runner


@pytest.fixture(scope="module")
def wine_env(tmp_path_factory) -> dict[str, str]:
    """One private wine prefix per test session; no Mono/Gecko installers (nothing downloads)."""
    prefix = tmp_path_factory.mktemp("wineprefix")
    env = dict(os.environ, WINEDEBUG="-all", WINEPREFIX=str(prefix), WINEDLLOVERRIDES="mscoree=;mshtml=",
               WINEARCH="win64")
    env.pop("DISPLAY", None)
    wine, server = _wine(), shutil.which("wineserver")
    if wine and server:
        # boot the prefix before any test runs in it: a first run that also creates it sometimes fails with
        # "could not load kernel32.dll" (seen once in CI); a failed boot is wiped and tried again
        for _ in range(3):
            boot = subprocess.run([*wine, "wineboot", "--init"], capture_output=True, text=True, timeout=300, env=env)
            subprocess.run([server, "-w"], capture_output=True, timeout=300, env=env)
            if boot.returncode == 0:
                break
            shutil.rmtree(prefix)
            prefix.mkdir()
    return env


@pytest.fixture(scope="module")
def drivers(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("drivers")


def _run_loop(release, fmi_version: int, target: str, folder: Path, drivers: Path, prefix: list[str],
              env: dict | None) -> tuple[int, dict, dict]:
    fmus = {n: release["fmus"][(n, fmi_version)] for n in MODELS}
    # the MLP estimator's output (the shadow's: no connection reads it) is watched along the whole run
    plan = write_plan(five_fmu_system(fmus), folder, target=target, watch=WATCH)
    exe = drivers / f"cloop-{target}{'.exe' if target.endswith('-windows') else ''}"
    if not exe.exists():
        build_cloop_for(target, drivers)
    proc = subprocess.run([*prefix, str(exe), host_path(plan, target)], capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0, (target, proc.returncode, proc.stderr[-2000:])
    return (*parse_output(proc.stdout), parse_trace(proc.stdout))


@pytest.mark.parametrize("fmi_version,target", [(2, "x86_64-windows"), (3, "x86_64-windows"),
                                                (3, "aarch64-linux")])
def test_closed_loop_under_wine_and_qemu_agrees_with_linux64(release, drivers, wine_env, tmp_path, fmi_version,
                                                             target):
    prefix = _runner(target)
    env = wine_env if target.endswith("-windows") else None
    steps, finals, trace = _run_loop(release, fmi_version, target, tmp_path / "cross", drivers, prefix, env)
    ref_steps, ref, ref_trace = _run_loop(release, fmi_version, "x86_64-linux", tmp_path / "native", drivers, [],
                                          None)
    assert ref_steps > 5000  # the whole braking, not a stub
    assert steps == ref_steps
    assert set(finals) == set(ref) and len(ref) > 5
    assert set(trace) == set(ref_trace) and len(ref_trace) == len(WATCH) * (-(-ref_steps // 250))
    finals.update(trace)
    ref.update(ref_trace)
    worst = max(abs(finals[k] - ref[k]) / max(abs(ref[k]), 1e-300) if ref[k] != finals[k] else 0.0 for k in ref)
    print(f"{target} FMI {fmi_version}: {steps} steps, max relative deviation from linux64 {worst:.3g}")
    assert worst <= RTOL, worst


# ------------------------------------------------------------------------------------------ options

def test_platform_lists_are_checked_before_anything_is_built(tmp_path):
    assert platforms.parse_platforms("all") == tuple(platforms.TARGETS)
    assert platforms.parse_platforms("darwin64, win64") == ("x86_64-windows", "x86_64-darwin", "aarch64-darwin")
    assert platforms.parse_platforms(None) == platforms.parse_platforms("native") == ("x86_64-linux",)
    for bad in ("", "windows", "x86_64-linux,", "all;rm -rf /"):
        with pytest.raises(ValueError, match="is not a platform: expected a comma-separated list of"):
            platforms.parse_platforms(bad)
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "build", "--platforms", "x86_64-linux,win32",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "'win32' is not a platform" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match=r"none has an FMI 2.0 binaries folder"):
        build.build_fmu(build.SOURCES_ROOT / "runway", tmp_path / "r.fmu", 2, platforms="aarch64-linux")
    assert not (tmp_path / "r.fmu").exists()


def test_universal_mach_o_takes_only_thin_64_bit_mach_o_slices():
    with pytest.raises(ValueError, match=r"a slice starts with 0x464c457f: expected a thin 64-bit Mach-O"):
        platforms.fat_macho([b"\x7fELF" + bytes(12)])


def test_cache_key_covers_the_targets(tmp_path):
    native = build.source_hash("runway", 3)
    assert build.source_hash("runway", 3, "native") == native
    assert build.source_hash("runway", 3, "x86_64-linux,aarch64-linux") != native
    fmu = build.ensure_plain_fmu("runway", 3, tmp_path, platforms="aarch64-linux")
    assert fmu != build.ensure_plain_fmu("runway", 3, tmp_path)
    with zipfile.ZipFile(fmu) as zf:
        assert [n for n in zf.namelist() if n.startswith("binaries/")] == ["binaries/aarch64-linux/runway.so"]


def test_without_a_system_c_compiler_the_native_build_uses_ziglang_and_runs(tmp_path, monkeypatch):
    from fmpy import simulate_fmu

    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert platforms.system_cc() is None
    fmu = build.build_fmu(build.SOURCES_ROOT / "runway", tmp_path / "runway.fmu", 2)
    with zipfile.ZipFile(fmu) as zf:
        so = zf.read("binaries/linux64/runway.so")
    assert b"clang" in so.lower() and b"GCC:" not in so  # zig's clang wrote it (the .comment names the compiler)
    result = simulate_fmu(str(fmu), stop_time=0.01, step_size=1e-3)
    assert len(result) == 11 and result["time"][-1] == pytest.approx(0.01)


def test_tiny_estimator_exports_for_every_platform(tmp_path):
    """``optislip export --platforms all`` of another network: the estimator FMU gets all five binaries."""
    native = tiny_slip_estimator(3)  # exported natively from harness/tiny_mlp.py's network, saved beside it
    src = Path(native).parent.parent / "tiny.onnx"
    out = tmp_path / "est.fmu"
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "export", str(src), "--out", str(out),
                           "--fmi", "3", "--platforms", "all"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    with zipfile.ZipFile(out) as zf:
        names = {n for n in zf.namelist() if n.startswith("binaries/")}
    assert names == {f"binaries/{t.name}/slip_estimator{t.suffix}" for t in platforms.TARGETS.values()}
