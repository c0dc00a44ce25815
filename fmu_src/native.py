"""Optional compiled C helpers: find a prebuilt shared library, or compile one into a per-user cache.

A module with a C twin of its hot loop (``plant_model/_plant.c``, ...) calls :func:`load` once and
falls back to its Python reference code when it returns ``None``. Lookup order:

1. ``prebuilt`` (the ``.so`` that ``cosim/build.py`` ships next to the source in an FMU), if it
   exists and loads;
2. ``${XDG_CACHE_HOME:-~/.cache}/nfbc/<stem>-<sha256[:16] of the source and flags>.so``, compiled there on
   first use (``$CC``, default ``cc``, with :data:`CFLAGS`); written to a pid-suffixed temporary
   file and renamed into place, so concurrent processes never load a half-written library;
3. if the cache directory is not writable, a fresh ``tempfile.mkdtemp`` directory.

``None`` when ``NFBC_KERNEL=0``, when there is no working compiler, or when the library does not
load. The flags forbid floating-point contraction and fast-math, so that C code written with the
same operation order as its Python reference gives bit-identical results.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["CFLAGS", "enabled", "cache_path", "compile_to", "load"]

# -O3 vectorises element-wise loops only: without contraction and fast-math no sum is reordered, so
# the results are those of -O2 (the kernel's 26 x 26 eigenvalue clipping runs 19 % faster).
CFLAGS: tuple[str, ...] = ("-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")


def enabled() -> bool:
    """Whether compiled helpers may be used (``NFBC_KERNEL`` is not ``"0"``).

    Returns
    -------
    bool
    """
    return os.environ.get("NFBC_KERNEL", "1") != "0"


def cache_path(source: Path) -> Path:
    """Where the cached library of ``source`` lives (keyed by the source's content).

    Parameters
    ----------
    source : Path
        The C source file.

    Returns
    -------
    Path
        ``${XDG_CACHE_HOME:-~/.cache}/nfbc/<stem>-<sha256[:16]>.so``, the hash of the source and
        the compiler flags.
    """
    source = Path(source)
    digest = hashlib.sha256(source.read_bytes() + " ".join(CFLAGS).encode()).hexdigest()[:16]
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "nfbc" / f"{source.stem}-{digest}.so"


def compile_to(source: Path, out: Path) -> Path:
    """Compile the C file ``source`` into the shared library ``out``.

    Parameters
    ----------
    source : Path
        The C source file.
    out : Path
        The library to write; its directory is created. Written atomically (a pid-suffixed
        temporary file renamed into place).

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
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    cc = os.environ.get("CC") or "cc"
    try:
        subprocess.run([cc, *CFLAGS, "-o", str(tmp), str(source), "-lm"], check=True,
                       capture_output=True)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def _open(path: Path) -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(str(path))
    except OSError:
        return None


def load(source: Path, prebuilt: Path | None = None) -> ctypes.CDLL | None:
    """The compiled library of ``source``, or ``None`` (disabled, no compiler, not loadable).

    Parameters
    ----------
    source : Path
        The C source file.
    prebuilt : Path, optional
        A library shipped next to the source, tried first. It is trusted to match the source
        (``cosim/build.py`` compiles it from the bundled source).

    Returns
    -------
    ctypes.CDLL or None
        ``None`` with ``NFBC_KERNEL=0``, or when neither the prebuilt library, the cached one,
        nor a fresh compilation can be loaded.
    """
    if not enabled():
        return None
    if prebuilt is not None and Path(prebuilt).is_file():
        lib = _open(prebuilt)
        if lib is not None:
            return lib
    source = Path(source)
    try:
        cached = cache_path(source)
    except OSError:  # the source is unreadable: nothing to compile
        return None
    if cached.is_file():
        lib = _open(cached)
        if lib is not None:
            return lib
    try:
        return _open(compile_to(source, cached))
    except subprocess.CalledProcessError:  # the compiler refused: it would again elsewhere
        return None
    except OSError:  # no compiler, or the cache is not writable: try a private directory
        pass
    try:
        out = Path(tempfile.mkdtemp(prefix="nfbc-native-")) / cached.name
    except OSError:
        return None
    try:
        return _open(compile_to(source, out))
    except (OSError, subprocess.CalledProcessError):
        shutil.rmtree(out.parent, ignore_errors=True)
        return None
