"""Hostile FMU and SSP archives (issue 12): size and entry caps checked before anything is written, nested
SSP->FMU bombs, entries lying about their size, duplicates, special files, and modelIdentifier used as a path.
Every case asserts the exact refusal (archive, entry/value, limit) and that nothing is left behind.
(Path traversal, absolute entries and links: tests/test_untrusted_input.py and tests/test_master.py.)"""

from __future__ import annotations

import os
import stat
import struct
import subprocess
import sys
import tracemalloc
import zipfile
from pathlib import Path

import pytest

from optislip.cosim.archives import MAX_ARCHIVE_BYTES, MAX_ARCHIVE_ENTRIES, UnsafeArchiveError, \
    model_identifier_path, safe_extract
from optislip.cosim.master import _tmp_root, load_fmu

ROOT = Path(__file__).resolve().parents[1]
CORE = ["quarter_car", "runway", "slip_controller"]
BOMB_BYTES = 300 * 1024 * 1024  # > MAX_ARCHIVE_BYTES (256 MiB); about 300 kB compressed


@pytest.fixture(scope="module")
def fmus2() -> dict[str, Path]:
    from optislip.cosim.fmus import ensure_fmus

    return {k: Path(v) for k, v in ensure_fmus(CORE, 2).items()}


@pytest.fixture(scope="module")
def bomb_fmu(fmus2, tmp_path_factory) -> Path:
    """The runway FMU plus one entry of 300 MiB of zeros (deflated)."""
    path = tmp_path_factory.mktemp("bomb") / "bomb.fmu"
    _copy_zip(fmus2["runway"], path)
    zi = zipfile.ZipInfo("resources/bomb.bin")
    zi.compress_type = zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(path, "a") as zf:
        with zf.open(zi, "w", force_zip64=True) as fh:
            block = bytes(1 << 20)
            for _ in range(BOMB_BYTES >> 20):
                fh.write(block)
    assert path.stat().st_size < 2 * 1024 * 1024
    return path


def _copy_zip(src: Path, dst: Path, *, replace: dict[str, bytes] | None = None, extra=()) -> Path:
    """``src`` rewritten to ``dst``, entries in ``replace`` swapped, ``extra`` (ZipInfo|name, data) appended."""
    replace = replace or {}
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info, replace.get(info.filename, zin.read(info.filename)))
        for zi, data in extra:
            zout.writestr(zi, data)
    return dst


def _tmp_listing() -> set[str]:
    return set(os.listdir(_tmp_root()))


def _refused(call, *expected: str) -> str:
    before = _tmp_listing()
    with pytest.raises(UnsafeArchiveError) as exc:
        call()
    msg = str(exc.value)
    for part in expected:
        assert part in msg, msg
    assert _tmp_listing() == before, "a refused archive left an extraction folder behind"
    return msg


# --------------------------------------------------------------------------------------------------------
# Size and entry caps


def test_fmu_bomb_is_refused_from_the_directory_before_writing(bomb_fmu):
    tracemalloc.start()
    try:
        _refused(lambda: load_fmu(bomb_fmu), str(bomb_fmu), "'resources/bomb.bin'", f"{BOMB_BYTES} bytes",
                 f"limit of {MAX_ARCHIVE_BYTES} bytes")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 1024 * 1024  # nothing was decompressed


def test_the_byte_limit_is_a_keyword_and_an_environment_variable(fmus2, tmp_path, monkeypatch):
    fmu = fmus2["runway"]
    with zipfile.ZipFile(fmu) as zf:
        total = sum(i.file_size for i in zf.infolist())
    assert total < 4 * 1024 * 1024  # the project's FMUs are far below the default cap
    safe_extract(fmu, tmp_path / "ok", max_bytes=total)  # exactly at the cap: accepted
    assert (tmp_path / "ok" / "modelDescription.xml").is_file()
    with pytest.raises(UnsafeArchiveError, match=f"more than the limit of {total - 1} bytes"):
        safe_extract(fmu, tmp_path / "no", max_bytes=total - 1)
    assert not (tmp_path / "no").exists()
    monkeypatch.setenv("OPTISLIP_MAX_ARCHIVE_BYTES", str(total - 1))
    with pytest.raises(UnsafeArchiveError, match=f"limit of {total - 1} bytes"):
        safe_extract(fmu, tmp_path / "no")
    monkeypatch.setenv("OPTISLIP_MAX_ARCHIVE_BYTES", "lots")
    with pytest.raises(ValueError, match="OPTISLIP_MAX_ARCHIVE_BYTES = 'lots': expected a positive integer"):
        safe_extract(fmu, tmp_path / "no")
    with pytest.raises(ValueError, match="expected a positive integer"):
        safe_extract(fmu, tmp_path / "no", max_bytes=0)
    assert not (tmp_path / "no").exists()


def test_too_many_entries_are_refused_before_the_directory_is_parsed(tmp_path):
    path = tmp_path / "many.fmu"
    n = 2 * MAX_ARCHIVE_ENTRIES + 1
    with zipfile.ZipFile(path, "w") as zf:
        for i in range(n):
            zf.writestr(f"e{i}", b"")
    tracemalloc.start()
    try:
        _refused(lambda: load_fmu(path), str(path), f"{n} entries", f"limit of {MAX_ARCHIVE_ENTRIES} entries")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1024 * 1024  # the 20 001 ZipInfo objects were never built


def test_the_entry_limit_is_a_keyword_and_an_environment_variable(fmus2, tmp_path, monkeypatch):
    fmu = fmus2["runway"]
    with zipfile.ZipFile(fmu) as zf:
        n = len(zf.infolist())
    safe_extract(fmu, tmp_path / "ok", max_entries=n)
    with pytest.raises(UnsafeArchiveError, match=f"{n} entries, more than the limit of {n - 1} entries"):
        safe_extract(fmu, tmp_path / "no", max_entries=n - 1)
    monkeypatch.setenv("OPTISLIP_MAX_ARCHIVE_ENTRIES", str(n - 1))
    with pytest.raises(UnsafeArchiveError, match=f"limit of {n - 1} entries"):
        load_fmu(_copy_zip(fmu, tmp_path / "copy.fmu"))
    assert not (tmp_path / "no").exists()


def _ssp(fmus2, tmp_path: Path) -> Path:
    from optislip.cosim.ssp import write_ssp

    return write_ssp("D", estimator="oracle", out_path=tmp_path / "good.ssp", fmus=fmus2, log=None)


def test_nested_fmu_bomb_in_an_ssp_is_refused_before_writing(fmus2, bomb_fmu, tmp_path):
    from optislip import cosim
    from optislip.cosim.ssp import read_ssp

    good = _ssp(fmus2, tmp_path)
    bad = _copy_zip(good, tmp_path / "bad.ssp", replace={"resources/runway.fmu": bomb_fmu.read_bytes()})
    assert bad.stat().st_size < 4 * 1024 * 1024
    expected = (f"{bad}!resources/runway.fmu", "'resources/bomb.bin'", f"limit of {MAX_ARCHIVE_BYTES} bytes")
    _refused(lambda: read_ssp(bad), *expected)
    _refused(lambda: cosim.simulate(bad), *expected)
    out = tmp_path / "x"
    _refused(lambda: read_ssp(bad, extract_dir=out), *expected)
    assert not out.exists()


def test_the_fmus_of_an_ssp_share_its_budget(fmus2, tmp_path, monkeypatch):
    """Every FMU in the package counts: the package alone fits, the package with its FMUs must too."""
    from optislip.cosim.ssp import read_ssp

    good = _ssp(fmus2, tmp_path)
    with zipfile.ZipFile(good) as zf:
        outer = sum(i.file_size for i in zf.infolist())
        outer_n = len(zf.infolist())
        inner = inner_n = 0
        for info in zf.infolist():
            if info.filename.endswith(".fmu"):
                with zf.open(info) as fh, zipfile.ZipFile(fh) as izf:
                    inner += sum(i.file_size for i in izf.infolist())
                    inner_n += len(izf.infolist())
    monkeypatch.setenv("OPTISLIP_MAX_ARCHIVE_BYTES", str(outer + inner))
    monkeypatch.setenv("OPTISLIP_MAX_ARCHIVE_ENTRIES", str(outer_n + inner_n))
    assert {c.name for c in read_ssp(good).components} == {"plant", "runway", "controller"}
    monkeypatch.setenv("OPTISLIP_MAX_ARCHIVE_BYTES", str(outer + inner - 1))
    _refused(lambda: read_ssp(good), f"{good}!resources/", f"limit of {outer + inner - 1} bytes")
    monkeypatch.setenv("OPTISLIP_MAX_ARCHIVE_BYTES", str(outer + inner))
    monkeypatch.setenv("OPTISLIP_MAX_ARCHIVE_ENTRIES", str(outer_n + inner_n - 1))
    _refused(lambda: read_ssp(good), f"{good}!resources/", f"limit of {outer_n + inner_n - 1} entries")


def test_an_entry_lying_about_its_size_is_refused_and_nothing_is_left(fmus2, tmp_path):
    """The directory says 1000 bytes, the data inflates to 1 MiB: extraction stops at the declared size, the
    CRC fails, the entry is named, and every file already written is removed."""
    path = _copy_zip(fmus2["runway"], tmp_path / "liar.fmu", extra=[("resources/zlie.bin", bytes(1 << 20))])
    _patch(path, "resources/zlie.bin", local=22, central=24, value=1000)  # the uncompressed size fields
    with zipfile.ZipFile(path) as zf:
        assert zf.getinfo("resources/zlie.bin").file_size == 1000
    dest = tmp_path / "out"
    with pytest.raises(UnsafeArchiveError, match=r"refused entry 'resources/zlie.bin': corrupt data \(Bad CRC"):
        safe_extract(path, dest)
    assert not dest.exists()  # modelDescription.xml, binaries/... were written first, then removed
    _refused(lambda: load_fmu(path), str(path), "'resources/zlie.bin'")


def _patch(path: Path, entry: str, *, local: int, central: int, value: int) -> None:
    """Overwrite a 32-bit field (offset ``local`` in the local header, ``central`` in the central directory
    record) of ``entry``; with ``value`` < 0x10000 and a 16-bit field, pass its offset in both."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(entry)
    fmt = "<I" if local in (18, 22) else "<H"
    struct.pack_into(fmt, raw, info.header_offset + local, value)
    name = entry.encode()
    cd = len(raw)
    while True:
        cd = raw.rfind(b"PK\x01\x02", 0, cd)
        assert cd >= 0
        if raw[cd + 46:cd + 46 + len(name)] == name:
            break
    struct.pack_into(fmt, raw, cd + central, value)
    path.write_bytes(bytes(raw))


# --------------------------------------------------------------------------------------------------------
# Names and entry types


@pytest.mark.parametrize("first,second", [("modelDescription.xml", "modelDescription.xml"),
                                          ("resources/a.txt", "resources//a.txt"),
                                          ("resources/a.txt", "./resources/a.txt"),
                                          ("resources/a.txt", "resources\\a.txt")])
def test_duplicate_names_are_refused(fmus2, tmp_path, first, second):
    extra = [(second, b"second")] if first == "modelDescription.xml" else [(first, b"1"), (second, b"2")]
    with pytest.warns(UserWarning) if first == second else _nothing():
        path = _copy_zip(fmus2["runway"], tmp_path / "dup.fmu", extra=extra)
    _refused(lambda: load_fmu(path), str(path), f"refused entry {second!r}: duplicate name")


class _nothing:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> bool:
        return False


@pytest.mark.parametrize("kind,mode", [("fifo", stat.S_IFIFO), ("device", stat.S_IFCHR), ("socket", stat.S_IFSOCK)])
def test_special_file_entries_are_refused(fmus2, tmp_path, kind, mode):
    zi = zipfile.ZipInfo(f"resources/{kind}")
    zi.external_attr = (mode | 0o644) << 16
    path = _copy_zip(fmus2["runway"], tmp_path / f"{kind}.fmu", extra=[(zi, b"x")])
    _refused(lambda: load_fmu(path), f"refused entry 'resources/{kind}': not a regular file or folder")


def test_encrypted_entries_are_refused(fmus2, tmp_path):
    path = _copy_zip(fmus2["runway"], tmp_path / "enc.fmu", extra=[("resources/secret.bin", b"x" * 12)])
    _patch(path, "resources/secret.bin", local=6, central=8, value=0x1)  # general purpose flags: encrypted
    with zipfile.ZipFile(path) as zf:
        assert zf.getinfo("resources/secret.bin").flag_bits & 0x1
    _refused(lambda: load_fmu(path), "refused entry 'resources/secret.bin': encrypted")


# --------------------------------------------------------------------------------------------------------
# modelIdentifier


@pytest.fixture(scope="module")
def planted_library(tmp_path_factory) -> tuple[Path, Path]:
    """A shared library outside any FMU whose constructor writes a marker file: (library stem, marker)."""
    d = tmp_path_factory.mktemp("planted")
    marker = d / "LOADED"
    src = d / "evil.c"
    src.write_text(f'#include <stdio.h>\n__attribute__((constructor)) static void hit(void) {{\n'
                   f'    FILE *f = fopen("{marker}", "w"); if (f) fclose(f);\n}}\n')
    subprocess.run(["cc", "-shared", "-fPIC", "-o", str(d / "evil.so"), str(src)], check=True)
    return d / "evil", marker


def _with_identifier(fmu: Path, out: Path, identifier: str) -> Path:
    from xml.sax.saxutils import quoteattr

    with zipfile.ZipFile(fmu) as zf:
        md = zf.read("modelDescription.xml").decode()
    assert 'modelIdentifier="runway"' in md
    md = md.replace('modelIdentifier="runway"', f"modelIdentifier={quoteattr(identifier)}")
    return _copy_zip(fmu, out, replace={"modelDescription.xml": md.encode()})


@pytest.mark.parametrize("v", [2, 3])
@pytest.mark.parametrize("identifier", ["ABSOLUTE", "../../../../tmp/evil", "binaries/linux64/runway", "run-way",
                                        "", "1runway", "run way", "runway\u00e9", "r" * 129, "runway.so"])
def test_model_identifiers_that_are_not_plain_names_are_refused(tmp_path, planted_library, v, identifier):
    from optislip.cosim.fmus import ensure_fmus

    stem, marker = planted_library
    fmu = Path(ensure_fmus(["runway"], v)["runway"])
    ident = str(stem) if identifier == "ABSOLUTE" else identifier
    bad = _with_identifier(fmu, tmp_path / "bad.fmu", ident)
    shown = repr(ident[:200])
    _refused(lambda: load_fmu(bad), str(bad), f"modelIdentifier {shown}: expected a C identifier",
             "at most 128 characters")
    assert not marker.exists(), "the planted library was loaded"


def test_an_absolute_model_identifier_never_loads_a_library_in_a_run(fmus2, tmp_path, planted_library):
    """End to end (as an importer): a system whose runway FMU names a library outside the FMU."""
    from optislip import cosim
    from optislip.cosim.ssp import write_ssp

    stem, marker = planted_library
    bad = _with_identifier(fmus2["runway"], tmp_path / "runway.fmu", str(stem))
    fmus = dict(fmus2, runway=bad)
    with pytest.raises(UnsafeArchiveError, match="modelIdentifier .*expected a C identifier"):
        cosim.simulate("D", estimator="oracle", fmus=fmus)
    with pytest.raises(UnsafeArchiveError, match="modelIdentifier"):
        write_ssp("D", estimator="oracle", out_path=tmp_path / "o.ssp", fmus=fmus, log=None)
    assert not (tmp_path / "o.ssp").exists()
    good = write_ssp("D", estimator="oracle", out_path=tmp_path / "g.ssp", fmus=fmus2, log=None)
    ssp = _copy_zip(good, tmp_path / "bad.ssp", replace={"resources/runway.fmu": bad.read_bytes()})
    proc = subprocess.run([sys.executable, "-m", "optislip.cosim.cli", "simulate", str(ssp)], capture_output=True,
                          text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "modelIdentifier" in proc.stderr and "expected a C identifier" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not marker.exists()


def test_a_valid_identifier_without_a_binary_is_refused(fmus2, tmp_path):
    bad = _with_identifier(fmus2["runway"], tmp_path / "nobin.fmu", "other_model")
    with pytest.raises(ValueError, match=r"no binary for this platform: binaries/\w+/other_model\.so is missing"):
        load_fmu(bad)


def test_a_binary_that_links_out_of_the_folder_is_refused(tmp_path):
    """Extraction never writes links; a folder handed over already extracted may hold one."""
    outside = tmp_path / "outside.so"
    outside.write_bytes(b"\x7fELF")
    lib = tmp_path / "fmu" / "binaries" / "linux64"
    lib.mkdir(parents=True)
    (lib / "m.so").symlink_to(outside)
    with pytest.raises(UnsafeArchiveError, match="binary of modelIdentifier 'm' resolves outside the FMU"):
        model_identifier_path(tmp_path / "fmu", "m", "linux64", ".so", "x.fmu")
    (lib / "n.so").write_bytes(b"\x7fELF")
    assert model_identifier_path(tmp_path / "fmu", "n", "linux64", ".so", "x.fmu") == (lib / "n.so").resolve()


def test_component_names_that_are_not_file_names_are_refused_when_writing_an_ssp(fmus2, tmp_path):
    """A System read from elsewhere may name a component '../x': it must not become a package entry."""
    from dataclasses import replace

    from optislip.cosim.scenarios import load_scenario
    from optislip.cosim.ssp import system_to_ssp
    from optislip.cosim.system import braking_system

    system = braking_system(load_scenario("D"), controller="smc", estimator="oracle", fmus=fmus2)
    comps = tuple(replace(c, name="../../evil") if c.name == "plant" else c for c in system.components)
    conns = tuple(replace(c, source=("../../evil", c.source[1]) if c.source[0] == "plant" else c.source,
                          target=("../../evil", c.target[1]) if c.target[0] == "plant" else c.target)
                  for c in system.connections)
    evil = replace(system, components=comps, connections=conns, order=(), stop_signal=None)
    with pytest.raises(ValueError, match=r"component name '\.\./\.\./evil': expected 1-128 ASCII letters"):
        system_to_ssp(evil, tmp_path / "e.ssp")
    assert not (tmp_path / "e.ssp").exists() and list(tmp_path.iterdir()) == []


def test_a_model_description_with_entities_is_refused(fmus2, tmp_path):
    """An entity-expansion bomb in modelDescription.xml is refused before the XML parser sees it."""
    with zipfile.ZipFile(fmus2["runway"]) as zf:
        md = zf.read("modelDescription.xml").decode()
    ents = '<!DOCTYPE fmiModelDescription [<!ENTITY a0 "xxxxxxxxxx">' + "".join(
        f'<!ENTITY a{i} "' + f"&a{i - 1};" * 10 + '">' for i in range(1, 10)) + "]>"
    bomb = md.replace("?>", "?>" + ents, 1).replace('description="', 'description="&a9;', 1)
    path = _copy_zip(fmus2["runway"], tmp_path / "laughs.fmu", replace={"modelDescription.xml": bomb.encode()})
    before = _tmp_listing()
    with pytest.raises(ValueError, match=r"laughs.fmu: modelDescription.xml: DTDs and entity declarations are not"):
        load_fmu(path)
    assert _tmp_listing() == before


def test_a_refused_extraction_into_an_existing_folder_removes_only_what_it_wrote(fmus2, tmp_path):
    """The user's files stay; the refused archive's files (even inside the user's folders) are removed."""
    path = _copy_zip(fmus2["runway"], tmp_path / "liar.fmu", extra=[("resources/zlie.bin", bytes(1 << 20))])
    _patch(path, "resources/zlie.bin", local=22, central=24, value=1000)
    dest = tmp_path / "mine"
    (dest / "resources").mkdir(parents=True)
    (dest / "resources" / "keep.txt").write_text("mine")
    with pytest.raises(UnsafeArchiveError, match="'resources/zlie.bin': corrupt data"):
        safe_extract(path, dest)
    assert sorted(str(p.relative_to(dest)) for p in dest.rglob("*")) == ["resources", "resources/keep.txt"]
