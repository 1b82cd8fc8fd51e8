"""Platform targets of the FMU binaries and the C toolchain that builds each one.

The FMU sources build unchanged for five targets (the FMI 3 platform tuples, also the names
``optislip build --platforms`` takes): ``x86_64-linux``, ``aarch64-linux``, ``x86_64-windows``,
``x86_64-darwin`` and ``aarch64-darwin``. The native target uses the system C compiler (``$CC``, else
``cc``) when there is one; every other target, and the native one on a machine without a C compiler, uses
the ``ziglang`` package's clang (``python -m ziglang cc -target ...``), a complete cross toolchain that
needs nothing downloaded. FMI 2 knows three folders: ``linux64``, ``win64`` and ``darwin64``; the two
macOS architectures share ``darwin64`` as one universal Mach-O (:func:`fat_macho`), and ``aarch64-linux``
has no FMI 2 folder (it is left out of FMI 2 FMUs, with a log line).
"""

from __future__ import annotations

import os
import platform
import shutil
import struct
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Target:
    """One platform an FMU binary is built for."""

    name: str            # FMI 3 platform tuple, the --platforms name and the FMI 3 binaries/ folder
    zig_triple: str      # the ziglang (clang) -target
    fmi2_folder: str | None  # the FMI 2 binaries/ folder (None: FMI 2 has none)
    suffix: str          # shared-library file suffix
    system: str          # "linux", "windows" or "darwin"


TARGETS: dict[str, Target] = {t.name: t for t in (
    Target("x86_64-linux", "x86_64-linux-gnu", "linux64", ".so", "linux"),
    Target("aarch64-linux", "aarch64-linux-gnu", None, ".so", "linux"),
    Target("x86_64-windows", "x86_64-windows-gnu", "win64", ".dll", "windows"),
    Target("x86_64-darwin", "x86_64-macos", "darwin64", ".dylib", "darwin"),
    Target("aarch64-darwin", "aarch64-macos", "darwin64", ".dylib", "darwin"),
)}

#: FMI 2 folder names accepted as --platforms entries too (darwin64 is both macOS architectures)
FMI2_ALIASES: dict[str, tuple[str, ...]] = {
    "linux64": ("x86_64-linux",), "win64": ("x86_64-windows",), "darwin64": ("x86_64-darwin", "aarch64-darwin"),
}

def native_target() -> str | None:
    """The target of this machine (None when it is none of :data:`TARGETS`)."""
    machine = platform.machine().lower()
    arch = {"amd64": "x86_64", "x86_64": "x86_64", "arm64": "aarch64", "aarch64": "aarch64"}.get(machine)
    system = {"linux": "linux", "win32": "windows", "darwin": "darwin"}.get(sys.platform)
    name = f"{arch}-{system}"
    return name if name in TARGETS else None


def parse_platforms(value: str | Iterable[str] | None) -> tuple[str, ...]:
    """``native`` (default, also for None), ``all`` or a comma-separated list of target or FMI 2 folder names
    -> the target names, in :data:`TARGETS` order; ValueError naming the bad entry and what is accepted."""
    if value is None:
        value = "native"
    entries = [e.strip() for e in value.split(",")] if isinstance(value, str) else [str(e) for e in value]
    accepted = ["native", "all", *TARGETS, *FMI2_ALIASES]
    chosen: set[str] = set()
    for entry in entries:
        if entry == "native":
            native = native_target()
            if native is None:
                raise ValueError(f"platforms: this machine ({platform.machine()} {sys.platform}) is none of "
                                 f"{list(TARGETS)}; name the targets to build")
            chosen.add(native)
        elif entry == "all":
            chosen.update(TARGETS)
        elif entry in TARGETS:
            chosen.add(entry)
        elif entry in FMI2_ALIASES:
            chosen.update(FMI2_ALIASES[entry])
        else:
            raise ValueError(f"platforms: {entry[:80]!r} is not a platform: expected a comma-separated list of "
                             f"{accepted}")
    if not chosen:
        raise ValueError(f"platforms = {value!r}: expected at least one of {accepted}")
    return tuple(name for name in TARGETS if name in chosen)


def binary_folders(targets: Sequence[str], fmi_version: int) -> dict[str, tuple[Target, ...]]:
    """``{binaries/ folder: targets in it}`` of an FMI ``fmi_version`` FMU (FMI 2 puts both macOS
    architectures into ``darwin64`` and has no folder for ``aarch64-linux``)."""
    folders: dict[str, list[Target]] = {}
    for name in targets:
        t = TARGETS[name]
        folder = t.name if fmi_version == 3 else t.fmi2_folder
        if folder is not None:
            folders.setdefault(folder, []).append(t)
    return {k: tuple(v) for k, v in folders.items()}


# ---------------------------------------------------------------------------------------------- toolchain

def system_cc() -> str | None:
    """The system C compiler (``$CC``, else ``cc``) if it is on PATH."""
    cc = os.environ.get("CC", "cc")
    return cc if shutil.which(cc) else None


def zig_cc(triple: str) -> list[str]:
    """The ziglang clang command for one target; FileNotFoundError when the package is missing."""
    import importlib.util

    if importlib.util.find_spec("ziglang") is None:
        cc = os.environ.get("CC", "cc")
        raise FileNotFoundError(f"no C compiler for {triple}: {cc!r} is not on PATH (set CC or install cc) and "
                                "the ziglang package is not installed (pip install ziglang: the C toolchain of "
                                "the other platforms' binaries and of machines without a C compiler)")
    return [sys.executable, "-m", "ziglang", "cc", "-target", triple]


def uses_system_cc(target: Target) -> bool:
    """Whether ``target`` is built with the system C compiler (the native one, when there is one)."""
    return target.name == native_target() and system_cc() is not None


_IDS: dict[str, str] = {}


def toolchain_id(target: Target) -> str:
    """The compiler's version banner for ``target`` (part of the build-cache key)."""
    key = "cc" if uses_system_cc(target) else "zig"
    if key not in _IDS:
        cmd = [system_cc() or "cc", "--version"] if key == "cc" else [sys.executable, "-m", "ziglang", "version"]
        try:
            _IDS[key] = key + " " + subprocess.run(cmd, capture_output=True, text=True, timeout=60).stdout
        except (OSError, subprocess.SubprocessError):
            _IDS[key] = key
    return _IDS[key] + "\0" + target.zig_triple


def compile_target(target: Target, sources_dir: Path, c_files: Iterable[str], fmi_include: Path, out: Path,
                   cflags: Sequence[str], identifier: str) -> None:
    """Compile the C files of ``sources_dir`` into the shared library ``out`` for ``target``.

    ``-ffp-contract=off``: clang would otherwise fuse multiply-adds on aarch64 (the estimator output moved
    by up to 5e-7); the FMI headers are ``-isystem`` (their ``()`` prototypes fail clang's -Wpedantic
    -Werror). The compiler writes into a private folder and only the library is kept (zig writes an import
    library and a .pdb beside a DLL).
    """
    flags = [f for f in cflags if not (target.system == "windows" and f == "-fPIC")]
    if uses_system_cc(target):
        cmd = [system_cc() or "cc"]
    else:
        cmd = zig_cc(target.zig_triple)
    name = f"{identifier}{target.suffix}"
    if target.system == "linux":
        ldflags = ["-Wl,-z,defs", "-lm"]
    elif target.system == "darwin":
        ldflags = [f"-Wl,-install_name,@rpath/{name}", "-lm"]
    else:
        ldflags = []
    if not uses_system_cc(target):
        ldflags.append("-s")  # zig links debug information of its C runtime parts in; the FMU needs none
    with tempfile.TemporaryDirectory(prefix="optislip-cc-") as tmp:
        built = Path(tmp) / name
        cmd = [*cmd, *flags, "-ffp-contract=off", "-I", str(sources_dir), "-isystem", str(fmi_include),
               *[str(sources_dir / f) for f in c_files], "-o", str(built), *ldflags]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)
        if proc.returncode != 0 or not built.is_file():
            raise RuntimeError(f"compiling {name} for {target.name} failed ({' '.join(cmd)}):\n{proc.stderr}")
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(built), out)


# ---------------------------------------------------------------------------------------------- Mach-O

_FAT_MAGIC = 0xCAFEBABE
_FAT_ALIGN = 14  # 16 KiB: the arm64 page size (Apple's lipo uses it for both slices)


def fat_macho(slices: Sequence[bytes]) -> bytes:
    """One universal (fat) Mach-O from thin 64-bit Mach-O images, as ``lipo -create`` writes it."""
    headers = []
    offset = 8 + 20 * len(slices)
    for data in slices:
        magic, cputype, cpusubtype = struct.unpack_from("<III", data)
        if magic != 0xFEEDFACF:
            raise ValueError(f"fat_macho: a slice starts with 0x{magic:08x}: expected a thin 64-bit Mach-O")
        start = -(-offset // (1 << _FAT_ALIGN)) * (1 << _FAT_ALIGN)
        headers.append((cputype, cpusubtype, start, len(data), _FAT_ALIGN))
        offset = start + len(data)
    out = bytearray(struct.pack(">II", _FAT_MAGIC, len(slices)))
    for h in headers:
        out += struct.pack(">IIIII", *h)
    for (_, _, start, _, _), data in zip(headers, slices):
        out += b"\0" * (start - len(out))
        out += data
    return bytes(out)
