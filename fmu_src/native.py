"""Optional compiled C helpers: find a prebuilt shared library, or compile one into a per-user cache.

A module with a C twin of its hot loop (``plant_model/_plant.c``, ...) calls :func:`load` once and
falls back to its Python reference code when it returns ``None``. Lookup order:

1. ``prebuilt`` (the ``.so`` that ``cosim/build.py`` ships next to the source in an FMU), if it
   was built from this source with these flags and loads;
2. ``${XDG_CACHE_HOME:-~/.cache}/nfbc/<stem>-<build id>.so``, compiled there on first use
   (``$CC``, default ``cc``, with :func:`build_flags`); written to a pid-suffixed temporary file
   and renamed into place, so concurrent processes never load a half-written library;
3. if the cache directory is not writable, a fresh ``tempfile.mkdtemp`` directory.

Build id: every library is compiled with ``-DNFBC_BUILD_ID="<id>"`` and a one-line translation
unit that defines ``const char nfbc_build_id[] = "nfbc-build-id=" NFBC_BUILD_ID;``, ``<id>`` being
:func:`build_id` (the sha256 of the source and the flags). A library is used only when it holds
the id of the source beside it and the flags of this process: the file is searched for the id
before it is loaded (a stale library is never even loaded), and the symbol is compared after. A
stale prebuilt library (an FMU unpacked over an older one, a source edited after the build) or a
cached one that is not what its name says is refused, and the library compiled afresh; without a
compiler, the Python reference runs.

``None`` when ``NFBC_KERNEL=0``, when there is no working compiler, or when the library does not
load. The flags forbid floating-point contraction and fast-math, so that C code written with the
same operation order as its Python reference gives bit-identical results.

Compilations are remembered for the life of the process (:func:`compile_once`): a library of the
same source, flags and compiler is written again from memory instead of compiled again (``nfbc
build`` of several FMUs that ship the same kernel, plant steps or FMI binary compiles each once).

Sanitizers: with ``NFBC_SANITIZE=1`` (``make sanitize``) every library is built with
AddressSanitizer and UndefinedBehaviorSanitizer (:data:`SANITIZE_FLAGS`; other build ids, so
other cache entries; prebuilt libraries are refused), and a library that cannot be built or loaded
is an error instead of a silent fall back to Python: a sanitizer run that ran no C would prove
nothing. The interpreter must have the ASan runtime preloaded (the make target does it).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["CFLAGS", "SANITIZE_FLAGS", "enabled", "sanitizing", "build_flags", "build_id",
           "cache_path", "compile_to", "compile_once", "load", "loaded_build_id"]

# -O3 vectorises element-wise loops only: without contraction and fast-math no sum is reordered, so
# the results are those of -O2 (the kernel's 26 x 26 eigenvalue clipping runs 19 % faster).
CFLAGS: tuple[str, ...] = ("-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")
# Every report aborts the process (UBSan too: no recovery), with a stack trace (-g, frame pointers).
SANITIZE_FLAGS: tuple[str, ...] = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                                   "-fno-omit-frame-pointer", "-g")
_STAMP = "nfbc-build-id="


def enabled() -> bool:
    """Whether compiled helpers may be used (``NFBC_KERNEL`` is not ``"0"``).

    Returns
    -------
    bool
    """
    return os.environ.get("NFBC_KERNEL", "1") != "0"


def sanitizing() -> bool:
    """Whether libraries are built with the sanitizers (``NFBC_SANITIZE=1``)."""
    return os.environ.get("NFBC_SANITIZE", "0") == "1"


def build_flags() -> tuple[str, ...]:
    """The compiler flags of this process: :data:`CFLAGS`, and :data:`SANITIZE_FLAGS` when
    :func:`sanitizing`."""
    return CFLAGS + (SANITIZE_FLAGS if sanitizing() else ())


def build_id(source: Path, flags: tuple[str, ...] | None = None) -> str:
    """The id a library of ``source`` built with ``flags`` (default :func:`build_flags`) carries:
    the first 16 hex digits of the sha256 of the source, of the project headers it includes
    (``#include "..."``, relative to the source, e.g. the shared ``fmu_src/core/rk4.h``) and of the
    flags.

    Raises
    ------
    OSError
        The source or a header it includes cannot be read.
    """
    flags = build_flags() if flags is None else tuple(flags)
    source = Path(source)
    text = source.read_bytes()
    headers = b"".join((source.parent / name.decode()).read_bytes()
                       for name in _LOCAL_INCLUDE.findall(text))
    return hashlib.sha256(text + headers + " ".join(flags).encode()).hexdigest()[:16]


_LOCAL_INCLUDE = re.compile(rb'^[ \t]*#[ \t]*include[ \t]*"([^"]+)"', re.M)


def cache_path(source: Path) -> Path:
    """Where the cached library of ``source`` lives (keyed by its build id).

    Parameters
    ----------
    source : Path
        The C source file.

    Returns
    -------
    Path
        ``${XDG_CACHE_HOME:-~/.cache}/nfbc/<stem>-<build id>.so``.
    """
    source = Path(source)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "nfbc" / f"{source.stem}-{build_id(source)}.so"


def compile_to(source: Path, out: Path, flags: tuple[str, ...] | None = None) -> Path:
    """Compile the C file ``source`` into the shared library ``out``, with its build id (once per
    process and compiler: :func:`compile_once`).

    Parameters
    ----------
    source : Path
        The C source file.
    out : Path
        The library to write; its directory is created. Written atomically (a pid-suffixed
        temporary file renamed into place).
    flags : tuple of str, optional
        Compiler flags (default :func:`build_flags`; ``cosim/build.py`` ships :data:`CFLAGS`).

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    OSError
        The compiler cannot be run or ``out`` cannot be written.
    subprocess.CalledProcessError
        The compiler failed (its messages are in ``stderr``).
    """
    source, out = Path(source), Path(out)
    flags = build_flags() if flags is None else tuple(flags)
    ident = build_id(source, flags)
    cc = os.environ.get("CC") or "cc"
    stamp = f'const char nfbc_build_id[] = "{_STAMP}" NFBC_BUILD_ID;\n'.encode()

    def compile_into(tmp: Path) -> None:
        subprocess.run([cc, *flags, f'-DNFBC_BUILD_ID="{ident}"', "-o", str(tmp), str(source),
                        "-x", "c", "-", "-x", "none", "-lm"],
                       input=stamp, check=True, capture_output=True)

    return compile_once(out, cc, ("build id", ident), compile_into)


# What this process compiled (:func:`compile_once`): (key, compiler) -> (bytes, file mode).
_COMPILED: dict[tuple, tuple[bytes, int]] = {}


def compile_once(out: Path, cc: str, key: tuple, compile_into) -> Path:
    """``out`` written by ``compile_into(tmp)`` (a compiler run writing the file ``tmp``), or, when
    this process already compiled ``key`` with the compiler ``cc``, from the bytes it wrote then.

    Parameters
    ----------
    out : Path
        The file to write; its directory is created. Written atomically (a pid-suffixed temporary
        file renamed into place).
    cc : str
        The compiler command (``$CC``). It is part of the key as the file it runs (resolved path,
        size, modification time): a compiler replaced or a ``$CC`` changed compiles afresh; a
        ``cc`` not found is never remembered (the compilation reports it).
    key : tuple
        Everything else the output depends on: the source's content, the flags, the include
        directories (e.g. a build id).
    compile_into : callable
        ``compile_into(tmp)``; what it raises propagates and nothing is remembered.

    Returns
    -------
    Path
        ``out``.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    full = _compiler(cc)
    full = None if full is None else (key, full)
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    try:
        if full is not None and full in _COMPILED:
            data, mode = _COMPILED[full]
            tmp.write_bytes(data)
            os.chmod(tmp, mode)
        else:
            compile_into(tmp)
            if full is not None:
                _COMPILED[full] = tmp.read_bytes(), tmp.stat().st_mode & 0o7777
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def _compiler(cc: str) -> tuple | None:
    """The compiler ``cc`` runs, as (command, resolved path, size, modification time), or None
    when it cannot be found."""
    path = shutil.which(cc)
    if path is None:
        return None
    try:
        st = os.stat(path)
    except OSError:
        return None
    return cc, os.path.realpath(path), st.st_size, st.st_mtime_ns


def loaded_build_id(lib: ctypes.CDLL) -> str | None:
    """The build id a loaded library carries (its ``nfbc_build_id``), or None (none, or not one
    of ours)."""
    try:
        first = ctypes.c_char.in_dll(lib, "nfbc_build_id")
    except ValueError:
        return None
    n = len(_STAMP) + 16
    text = ctypes.string_at(ctypes.addressof(first), n + 1)     # the stamp's length and its NUL
    if not (text.startswith(_STAMP.encode()) and text.endswith(b"\0")):
        return None
    return text[len(_STAMP):n].decode("ascii", "replace")


def _open(path: Path, ident: str) -> ctypes.CDLL | None:
    """``path`` loaded if it carries build id ``ident`` (searched in the file before loading it,
    compared with its symbol after); None otherwise."""
    try:
        if f"{_STAMP}{ident}\0".encode() not in Path(path).read_bytes():
            return None                       # stale, foreign or damaged: never loaded
        lib = ctypes.CDLL(str(path))
    except OSError:
        return None
    return lib if loaded_build_id(lib) == ident else None


def load(source: Path, prebuilt: Path | None = None) -> ctypes.CDLL | None:
    """The compiled library of ``source``, or ``None`` (disabled, no compiler, not loadable).

    Parameters
    ----------
    source : Path
        The C source file.
    prebuilt : Path, optional
        A library shipped next to the source, tried first; used only if it carries the build
        id of ``source`` and the flags of this process.

    Returns
    -------
    ctypes.CDLL or None
        ``None`` with ``NFBC_KERNEL=0``, or when neither the prebuilt library, the cached one,
        nor a fresh compilation can be loaded.

    Raises
    ------
    RuntimeError
        With ``NFBC_SANITIZE=1``, when no library can be built and loaded (instead of None).
    """
    if not enabled():
        return None
    lib = _load(Path(source), prebuilt)
    if lib is None and sanitizing():
        raise RuntimeError(f"NFBC_SANITIZE=1: no sanitizer build of {source} could be built and "
                           "loaded (is the ASan runtime preloaded? see the Makefile's sanitize)")
    return lib


def _load(source: Path, prebuilt: Path | None) -> ctypes.CDLL | None:
    try:
        ident = build_id(source)
        cached = cache_path(source)
    except OSError:  # the source is unreadable: nothing to compile, nothing to check against
        return None
    if prebuilt is not None and Path(prebuilt).is_file():
        lib = _open(prebuilt, ident)
        if lib is not None:
            return lib
    if cached.is_file():
        lib = _open(cached, ident)
        if lib is not None:
            return lib
    try:
        return _open(compile_to(source, cached), ident)
    except subprocess.CalledProcessError:  # the compiler refused: it would again elsewhere
        return None
    except OSError:  # no compiler, or the cache is not writable: try a private directory
        pass
    try:
        out = Path(tempfile.mkdtemp(prefix="nfbc-native-")) / cached.name
    except OSError:
        return None
    try:
        return _open(compile_to(source, out), ident)
    except (OSError, subprocess.CalledProcessError):
        shutil.rmtree(out.parent, ignore_errors=True)
        return None
