"""The sanitizer build of the C parts (``make sanitize``): it is in use, and it reports.

``make sanitize`` runs this file and the tests of every C part (the Makefile's SANITIZE_TESTS)
with ``NFBC_SANITIZE=1`` and gcc's ASan runtime preloaded: every C part is then compiled with
AddressSanitizer and UndefinedBehaviorSanitizer (fmu_src.native.SANITIZE_FLAGS), and any report
aborts the run. :data:`C_PARTS` lists the parts; a new one is added there (with its loader) and
its tests to SANITIZE_TESTS.

In the ordinary suite the same checks run on the release build: each part is loaded with the
build id of this process's flags; and a canary compiled with the sanitizer flags, in a child
process, shows that this toolchain's sanitizers report an overflow and undefined behaviour
(skipped where gcc has no ASan runtime).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fmu_src import native

REPO = Path(__file__).resolve().parents[2]


def _kernel():
    from fmu_src.core import kernel

    lib = kernel.load()
    return None if lib is None else lib.lib


def _plant():
    from plant_model import _native

    return _native.library()


# every C part of the project: its source and how the project loads it
C_PARTS = {
    "fmu_src/core/_kernel.c": _kernel,
    "plant_model/_plant.c": _plant,
}


def _has_compiler() -> bool:
    return shutil.which(os.environ.get("CC") or "cc") is not None


@pytest.mark.skipif(not native.enabled(), reason="NFBC_KERNEL=0: no C part is loaded")
@pytest.mark.parametrize("source", sorted(C_PARTS))
def test_every_c_part_is_loaded_with_the_build_id_of_this_processs_flags(source):
    """Under make sanitize: the sanitizer build (never a release library); otherwise the
    release build. Either way a library built from this source with these flags."""
    if not _has_compiler() and not native.sanitizing():
        pytest.skip("no C compiler: the Python paths run")
    lib = C_PARTS[source]()
    assert lib is not None, f"{source}: not loaded"
    assert native.loaded_build_id(lib) == native.build_id(REPO / source)
    if native.sanitizing():
        assert native.build_id(REPO / source) != native.build_id(REPO / source, native.CFLAGS)


def _asan_runtime() -> str | None:
    cc = os.environ.get("CC") or "cc"
    try:
        out = subprocess.run([cc, "-print-file-name=libasan.so"], capture_output=True, text=True,
                             check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return out if os.path.isabs(out) and os.path.exists(out) else None


_CANARY = textwrap.dedent("""\
    #include <limits.h>
    #include <string.h>
    /* what the kernel once did with ref_order = 20: 20 doubles into a 16-double stack buffer */
    double nfbc_canary_overflow(const double *src, int n)
    {
        double buf[16];
        memcpy(buf, src, sizeof(double) * n);
        return buf[0] + buf[15];
    }
    int nfbc_canary_signed_overflow(int a) { return a + INT_MAX; }
    """)


@pytest.mark.parametrize("call,report", [
    ("lib.nfbc_canary_overflow((ctypes.c_double * 20)(), 20)", "stack-buffer-overflow"),
    ("lib.nfbc_canary_signed_overflow(5)", "runtime error: signed integer overflow"),
])
def test_the_sanitizer_build_reports_and_stops(tmp_path, call, report):
    """A child process loads a library built with the sanitizer flags and makes one bad call:
    the sanitizer reports it and the process stops (UBSan too: no recovery)."""
    runtime = _asan_runtime()
    if runtime is None or not _has_compiler():
        pytest.skip("no C compiler with an AddressSanitizer runtime")
    src = tmp_path / "_canary.c"
    src.write_text(_CANARY)
    lib = native.compile_to(src, tmp_path / "_canary.so", native.CFLAGS + native.SANITIZE_FLAGS)
    code = (f"import ctypes; lib = ctypes.CDLL({str(lib)!r}); "
            f"lib.nfbc_canary_overflow.restype = ctypes.c_double; r = {call}; "
            "print('no report', r)")
    env = {**os.environ, "LD_PRELOAD": runtime, "ASAN_OPTIONS": "detect_leaks=0",
           "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode != 0 and "no report" not in done.stdout, done.stdout
    assert report in done.stderr, done.stderr[-2000:]
