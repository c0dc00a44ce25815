"""The FMUs' own linux64 FMI 2.0 binary and the Python interpreter it runs on.

Every FMU ``nfbc build`` writes carries, as ``binaries/linux64/<modelIdentifier>.so``, the
project's FMI 2.0 co-simulation binary compiled from ``fmu_src/fmi2_python.c`` (in place of
pythonfmu's generic binary; pythonfmu's ``win64`` binary is left as it is). The binary runs the FMU's
Python slave with the interpreter of the host process when there is one (Python hosts), and
otherwise starts the interpreter recorded in ``resources/python.cfg``:

.. code-block:: text

    # comment lines
    version = 3.11                       # the Python the binary is compiled for (major.minor)
    executable = /path/to/venv/bin/python
    libpython = /path/to/lib/libpython3.11.so.1.0
    home = /path/to/prefix               # sys.base_prefix[:sys.base_exec_prefix], the standard library
    site = /path/to/venv/lib/python3.11/site-packages     # one line per site directory

The environment variable ``NFBC_FMU_PYTHON``, when set, names a file of that form read instead (for
every FMU of the process). :func:`repoint` (``nfbc fmu-python FMU --python PATH``) rewrites the file
inside a built FMU (ClosedLoop.fmu: inside each FMU it embeds), recompiling the binary when the new
interpreter's version differs; :func:`write_config` (``--write FILE``) writes one for the variable.

The binary is compiled with the system C compiler (``$CC``, default ``cc``) against the
interpreter's own ``Python.h`` and the FMI 2.0 headers that FMPy ships, and links no Python symbol
(checked with ``-Wl,-z,defs``). ``NFBC_FMI_CFLAGS`` adds compiler flags (e.g. a sanitizer build).
"""
from __future__ import annotations

import hashlib
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from packaging.requirements import Requirement

from fmu_src.native import compile_once

REPO = Path(__file__).resolve().parents[1]
SOURCE = REPO / "fmu_src" / "fmi2_python.c"
CONFIG_NAME = "python.cfg"
ENV_VAR = "NFBC_FMU_PYTHON"
CFLAGS: tuple[str, ...] = ("-std=c11", "-O2", "-g", "-fPIC", "-shared", "-fvisibility=hidden",
                           "-Wall", "-Wextra", "-Wshadow")

__all__ = ["SOURCE", "CONFIG_NAME", "ENV_VAR", "Interpreter", "BinaryError", "probe",
           "config_text", "compile_binary", "install", "repoint", "write_config", "read_config"]


class BinaryError(RuntimeError):
    """The binary cannot be built or an FMU cannot be re-pointed (the message says why)."""


# Run by the interpreter to record (isolated: -I, as the binary starts it). Prints one JSON line.
_PROBE = r"""
import importlib.util, json, os, site, sys, sysconfig
cv = sysconfig.get_config_var
libdir = cv("LIBDIR") or ""
lib = None
for name in (cv("INSTSONAME"), cv("LDLIBRARY")):
    if name and ".so" in name and os.path.isfile(os.path.join(libdir, name)):
        lib = os.path.join(libdir, name)
        break
home = sys.base_prefix
if sys.base_exec_prefix != sys.base_prefix:
    home += ":" + sys.base_exec_prefix
print(json.dumps({
    "implementation": sys.implementation.name,
    "version": "%d.%d" % sys.version_info[:2],
    "full_version": sys.version.split()[0],
    "executable": sys.executable,
    "libpython": lib,
    "home": home,
    "site": [d for d in site.getsitepackages() if os.path.isdir(d)],
    "include": sysconfig.get_paths()["include"],
    "missing": [m for m in sys.argv[1:] if importlib.util.find_spec(m) is None],
}))
"""


@dataclass(frozen=True)
class Interpreter:
    """A Python installation as the binary needs it (see the module docstring)."""

    executable: str
    version: str                  # "3.11"
    full_version: str             # "3.11.7"
    libpython: str | None         # None: built without a shared libpython
    home: str
    site: tuple[str, ...]
    include: str
    missing: tuple[str, ...] = ()  # of the modules asked about, those it cannot import


def probe(python: str | os.PathLike = sys.executable, modules=("numpy", "scipy")) -> Interpreter:
    """Ask the interpreter ``python`` where its parts are (runs it once)."""
    python = str(python)
    try:
        out = subprocess.run([python, "-I", "-c", _PROBE, *modules], capture_output=True,
                             text=True, timeout=60, check=True).stdout
        info = json.loads(out.strip().splitlines()[-1])
    except (OSError, subprocess.SubprocessError, ValueError, IndexError) as exc:
        raise BinaryError(f"cannot run {python} to find its libpython and site-packages: {exc}") \
            from None
    if info["implementation"] != "cpython":
        raise BinaryError(f"{python} is {info['implementation']}, not CPython")
    for key, value in (("executable", info["executable"]), ("home", info["home"]),
                       *(("site", s) for s in info["site"])):
        if "\n" in value or "\r" in value:
            raise BinaryError(f"{python}: its {key} {value!r} contains a line break")
    return Interpreter(executable=info["executable"] or python, version=info["version"],
                       full_version=info["full_version"], libpython=info["libpython"],
                       home=info["home"], site=tuple(info["site"]), include=info["include"],
                       missing=tuple(info["missing"]))


def config_text(interp: Interpreter) -> str:
    """The ``python.cfg`` that points the binary at ``interp``."""
    lines = [
        "# The Python this FMU's binary starts when the host process runs none (C and C++ tools).",
        f"# Written by nfbc; `nfbc fmu-python FMU --python PATH` re-points it; {ENV_VAR}=FILE",
        "# makes every FMU read FILE instead.",
        f"version = {interp.version}",
        f"executable = {interp.executable}",
    ]
    if interp.libpython:
        lines.append(f"libpython = {interp.libpython}")
    else:
        lines.append(f"# no libpython: {interp.executable} was built without a shared library")
    lines.append(f"home = {interp.home}")
    lines += [f"site = {d}" for d in interp.site]
    return "\n".join(lines) + "\n"


def read_config(text: str) -> dict[str, list[str]]:
    """``{key: [values]}`` of a ``python.cfg`` text."""
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#") and "=" in line:
            key, _, value = line.partition("=")
            out.setdefault(key.strip(), []).append(value.strip())
    return out


def _fmi_headers() -> Path:
    import fmpy

    path = Path(fmpy.__file__).parent / "c-code"
    if not (path / "fmi2Functions.h").is_file():
        raise BinaryError(f"the FMI 2.0 headers are not in {path} (FMPy's c-code)")
    return path


def compile_binary(out: str | os.PathLike, interp: Interpreter | None = None,
                   extra_flags: tuple[str, ...] | None = None) -> Path:
    """Compile ``fmu_src/fmi2_python.c`` into ``out`` for ``interp`` (default: this Python).

    ``extra_flags`` default to ``$NFBC_FMI_CFLAGS``. Without sanitizer flags the link refuses any
    undefined symbol outside libc/libdl (``-Wl,-z,defs``): the binary must not need libpython
    to load. Raises :class:`BinaryError` with the compiler's first message.
    """
    interp = interp or probe(sys.executable, ())
    include = Path(interp.include)
    if not (include / "Python.h").is_file():
        raise BinaryError(f"no Python.h in {include} (the development headers of Python "
                          f"{interp.full_version}, e.g. the python{interp.version}-dev package)")
    if extra_flags is None:
        extra_flags = tuple(shlex.split(os.environ.get("NFBC_FMI_CFLAGS", "")))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sanitized = any(f.startswith("-fsanitize") for f in extra_flags)
    cc = os.environ.get("CC") or "cc"
    flags = [*CFLAGS, *extra_flags, *(() if sanitized else ("-Wl,-z,defs",)),
             f"-I{include}", f"-I{_fmi_headers()}"]
    # compiled once per process for these flags, source and compiler (fmu_src.native)
    key = ("fmi2 binary", tuple(flags), hashlib.sha256(SOURCE.read_bytes()).hexdigest())
    try:
        compile_once(out, cc, key, lambda tmp: subprocess.run(
            [cc, *flags, "-o", str(tmp), str(SOURCE), "-ldl", "-lpthread"],
            check=True, capture_output=True, text=True))
    except OSError as exc:
        raise BinaryError(f"no C compiler ({cc}): {exc}") from None
    except subprocess.CalledProcessError as exc:
        first = next((ln for ln in exc.stderr.splitlines() if "error" in ln), exc.stderr.strip())
        raise BinaryError(f"compiling {SOURCE.name} failed: {first}") from None
    return out


def _rewrite_zip(path: Path, replace: dict[str, bytes]) -> None:
    """Rewrite the zip ``path`` with the members ``replace`` (added or replaced), atomically."""
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".part", dir=path.parent)
    os.close(fd)
    try:
        with zipfile.ZipFile(path) as zin, zipfile.ZipFile(tmp, "w") as zout:
            items = {item.filename: item for item in zin.infolist()}
            for item in zin.infolist():
                if item.filename not in replace:
                    zout.writestr(item, zin.read(item.filename))
            for name, data in replace.items():   # as the member replaced was stored, if any
                old = items.get(name)
                info = zipfile.ZipInfo(name, date_time=old.date_time if old else
                                       time.localtime()[:6])
                info.compress_type = old.compress_type if old else zipfile.ZIP_STORED
                info.external_attr = (0o755 if name.endswith(".so") else 0o644) << 16
                zout.writestr(info, data)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def install(fmu: str | os.PathLike, model_identifier: str, binary: str | os.PathLike,
            interp: Interpreter) -> None:
    """Put ``binary`` into the FMU as its linux64 binary and ``python.cfg`` for ``interp``."""
    _rewrite_zip(Path(fmu), {
        f"binaries/linux64/{model_identifier}.so": Path(binary).read_bytes(),
        f"resources/{CONFIG_NAME}": config_text(interp).encode(),
    })


def _requirements(text: str) -> list[str]:
    """The module names to probe for the distributions of a requirements.txt (the name in lower
    case, ``-`` as ``_``: numpy, scipy, msgspec...)."""
    lines = (line.split("#")[0].strip() for line in text.splitlines())
    return [Requirement(line).name.lower().replace("-", "_") for line in lines if line]


def repoint(fmu: str | os.PathLike, python: str | os.PathLike = sys.executable,
            allow_missing: bool = False) -> list[str]:
    """Point every binary of ``fmu`` at the interpreter ``python``; returns what was done.

    Rewrites each ``resources/python.cfg`` of the FMU (of a container: of each FMU it embeds).
    Where the new interpreter's version differs from the one a binary was compiled for, that binary
    is compiled again for it (its ``Python.h`` and a C compiler are needed). Refuses an interpreter
    that lacks a package the FMU requires unless ``allow_missing``.
    """
    fmu = Path(fmu)
    with zipfile.ZipFile(fmu) as z:
        names = z.namelist()
        configs = [n for n in names if PurePosixPath(n).name == CONFIG_NAME
                   and PurePosixPath(n).parent.name == "resources"]
        if not configs:
            raise BinaryError(f"{fmu} has no resources/{CONFIG_NAME}: it was not built by nfbc "
                              "with the project's binary (rebuild it with `nfbc build`)")
        required: set[str] = set()
        old: dict[str, dict[str, list[str]]] = {}
        for cfg in configs:
            root = cfg[: -len(f"resources/{CONFIG_NAME}")]
            old[root] = read_config(z.read(cfg).decode())
            req = f"{root}resources/requirements.txt"
            if req in names:
                required.update(_requirements(z.read(req).decode()))
    interp = probe(python, tuple(sorted(required)))
    if interp.libpython is None:
        raise BinaryError(f"{interp.executable} (Python {interp.full_version}) has no shared "
                          "libpython: a C host cannot load it (use a Python built with "
                          "--enable-shared)")
    if interp.missing and not allow_missing:
        raise BinaryError(f"{interp.executable} cannot import {', '.join(interp.missing)}, which "
                          f"{fmu.name} requires: install them there first "
                          f"(`{interp.executable} -m pip install {' '.join(interp.missing)}`)")
    replace: dict[str, bytes] = {}
    done: list[str] = []
    binary: bytes | None = None
    for root, cfg in old.items():
        replace[f"{root}resources/{CONFIG_NAME}"] = config_text(interp).encode()
        where = root.rstrip("/") or fmu.name
        if cfg.get("version", [None])[0] != interp.version:
            if binary is None:
                with tempfile.TemporaryDirectory(prefix="nfbc_fmi_") as tmp:
                    binary = compile_binary(Path(tmp) / "fmi2.so", interp).read_bytes()
            for n in names:
                p = PurePosixPath(n)
                if n.startswith(f"{root}binaries/linux64/") and p.suffix == ".so" \
                        and p.parent == PurePosixPath(f"{root}binaries/linux64"):
                    replace[n] = binary
            done.append(f"{where}: binary recompiled for Python {interp.version}")
        done.append(f"{where}: runs on {interp.executable} (Python {interp.full_version})")
    _rewrite_zip(fmu, replace)
    return done


def write_config(path: str | os.PathLike, python: str | os.PathLike = sys.executable) -> Path:
    """Write a ``python.cfg`` for ``python`` to ``path`` (for ``NFBC_FMU_PYTHON``)."""
    interp = probe(python, ())
    if interp.libpython is None:
        raise BinaryError(f"{interp.executable} has no shared libpython")
    path = Path(path)
    path.write_text(config_text(interp))
    return path
