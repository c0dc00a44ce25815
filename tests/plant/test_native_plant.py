"""The compiled plant steps (plant_model/_plant.c) against their Python references, bit for bit.

``step`` runs the C twin when it is available and ``step_python`` is the reference kept in Python:
over random states, inputs, parameters, step sizes and sub-step counts both must return exactly the
same doubles (==, not a tolerance), and ``NFBC_KERNEL=0`` must give the Python path. Also covers the
generic loader fmu_src/native.py (cache, prebuilt library, no compiler, unwritable cache).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fmu_src import native
from plant_model import _native, dc_motor_arm, flexible_joint
from plant_model.dc_motor_arm import DcMotorArmParams
from plant_model.flexible_joint import FlexibleJointParams

REPO = Path(__file__).resolve().parents[2]

needs_library = pytest.mark.skipif(_native.library() is None,
                                   reason="no C compiler: the compiled plant steps are unavailable")


def _random_fj_params(rng) -> FlexibleJointParams:
    d = FlexibleJointParams()
    scale = lambda v: float(v * rng.uniform(0.2, 5.0))  # noqa: E731
    return FlexibleJointParams(a=scale(d.a), b=scale(d.b), J_m=scale(d.J_m), J_s=scale(d.J_s),
                               J_l=scale(d.J_l), J_p=scale(d.J_p), m_l=scale(d.m_l),
                               m_p=float(rng.uniform(0.0, 6.0)), k=scale(d.k), d=scale(d.d),
                               c_m=scale(d.c_m), c_l=scale(d.c_l), r=scale(d.r), g=d.g)


def _random_dc_params(rng) -> DcMotorArmParams:
    d = DcMotorArmParams()
    scale = lambda v: float(v * rng.uniform(0.2, 5.0))  # noqa: E731
    return DcMotorArmParams(J=scale(d.J), b=scale(d.b), K=scale(d.K), R=scale(d.R), L=scale(d.L),
                            m=float(rng.uniform(0.0, 0.5)), l=scale(d.l), g=d.g)


@needs_library
def test_flexible_joint_c_step_is_bit_identical_to_python():
    rng = np.random.default_rng(7)
    for _ in range(400):
        p = _random_fj_params(rng) if rng.random() < 0.7 else FlexibleJointParams()
        x = rng.uniform([-3.0, -20.0, -15.0, -60.0], [3.0, 20.0, 15.0, 60.0])
        u = float(rng.uniform(-20.0, 20.0))
        h = float(rng.choice([0.01, 0.001, 0.02, rng.uniform(1e-4, 0.05)]))
        n = int(rng.choice([1, 2, 5, 10, 20, int(rng.integers(1, 60))]))
        c, ref = flexible_joint.step(x, u, h, p, n), flexible_joint.step_python(x, u, h, p, n)
        assert c.dtype == ref.dtype and c.shape == ref.shape == (4,)
        assert c.tolist() == ref.tolist(), (x.tolist(), u, h, n, p)


@needs_library
def test_flexible_joint_c_trajectory_is_bit_identical_to_python():
    # 2000 chained samples with the default parameters and a moving input: errors would compound
    p = FlexibleJointParams(m_p=2.5)
    xc = xp = np.full(4, 0.01)
    for k in range(2000):
        u = 3.0 * np.sin(0.01 * k) + 0.5 * np.sign(np.sin(0.37 * k))
        xc, xp = flexible_joint.step(xc, u, 0.01, p), flexible_joint.step_python(xp, u, 0.01, p)
        assert xc.tolist() == xp.tolist(), k


@needs_library
def test_dc_motor_arm_c_step_is_bit_identical_to_python():
    rng = np.random.default_rng(11)
    for _ in range(400):
        p = _random_dc_params(rng) if rng.random() < 0.7 else DcMotorArmParams()
        x = rng.uniform([-3.0, -20.0, -15.0], [3.0, 20.0, 15.0])
        u = float(rng.uniform(-20.0, 20.0))
        h = float(rng.choice([0.01, 0.001, rng.uniform(1e-4, 0.05)]))
        n = int(rng.choice([1, 3, 10, int(rng.integers(1, 40))]))
        c, ref = dc_motor_arm.step(x, u, h, p, n), dc_motor_arm.step_python(x, u, h, p, n)
        assert c.shape == ref.shape == (3,)
        assert c.tolist() == ref.tolist(), (x.tolist(), u, h, n, p)


@needs_library
def test_coefficients_follow_parameter_changes():
    # the C path caches the coefficients of the last parameters: a new payload must be used
    x = np.array([0.3, -1.0, 2.0, 5.0])
    p1, p2 = FlexibleJointParams(m_p=1.0), FlexibleJointParams(m_p=4.0)
    a, b = flexible_joint.step(x, 1.0, 0.01, p1), flexible_joint.step(x, 1.0, 0.01, p2)
    assert a.tolist() != b.tolist()
    assert b.tolist() == flexible_joint.step_python(x, 1.0, 0.01, p2).tolist()
    assert flexible_joint.step(x, 1.0, 0.01, p1).tolist() == a.tolist()


@pytest.mark.parametrize("module,params,n", [(flexible_joint, FlexibleJointParams, 4),
                                             (dc_motor_arm, DcMotorArmParams, 3)])
@pytest.mark.parametrize("bad,match", [
    (dict(h=0.0), "step size"), (dict(h=float("nan")), "step size"),
    (dict(u=float("inf")), "not finite"), (dict(x1=float("nan")), "not finite"),
])
def test_both_paths_refuse_the_same_inputs(module, params, n, bad, match):
    x = np.zeros(n)
    x[0] = bad.get("x1", 0.0)
    for fn in (module.step, module.step_python):
        with pytest.raises(ValueError, match=match):
            fn(x, bad.get("u", 0.0), bad.get("h", 0.01), params())


def _run(code: str, **env) -> dict:
    full = {**os.environ, **env}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=full, capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


_PROBE = """
import json, numpy as np
from plant_model import _native, flexible_joint as fj, dc_motor_arm as dc
x = np.array([0.4, -2.0, 3.0, 10.0])
print(json.dumps({"library": _native.library() is not None,
                  "fj": fj.step(x, 2.0, 0.01, fj.FlexibleJointParams()).tolist(),
                  "dc": dc.step(x[:3], 2.0, 0.01, dc.DcMotorArmParams()).tolist()}))
"""


def test_nfbc_kernel_0_runs_the_python_path(tmp_path):
    got = _run(_PROBE, NFBC_KERNEL="0", XDG_CACHE_HOME=str(tmp_path))
    assert got["library"] is False
    x = np.array([0.4, -2.0, 3.0, 10.0])
    assert got["fj"] == flexible_joint.step_python(x, 2.0, 0.01, FlexibleJointParams()).tolist()
    assert got["dc"] == dc_motor_arm.step_python(x[:3], 2.0, 0.01, DcMotorArmParams()).tolist()
    assert not (tmp_path / "nfbc").exists()  # nothing compiled


def test_no_compiler_runs_the_python_path(tmp_path):
    if _native.PREBUILT.is_file():
        pytest.skip("a prebuilt plant_model/_plant.so is in the working tree")
    got = _run(_PROBE, CC=str(tmp_path / "no-such-cc"), XDG_CACHE_HOME=str(tmp_path / "cache"),
               NFBC_SANITIZE="0")
    assert got["library"] is False
    x = np.array([0.4, -2.0, 3.0, 10.0])
    assert got["fj"] == flexible_joint.step_python(x, 2.0, 0.01, FlexibleJointParams()).tolist()


# -- fmu_src/native.py ---------------------------------------------------------------------------
@pytest.fixture
def release(monkeypatch):
    """The loader's own behaviour (fall backs to None), also under make sanitize, where
    NFBC_SANITIZE=1 turns them into errors; what these tests compile is not the project's C."""
    monkeypatch.delenv("NFBC_SANITIZE", raising=False)


_C = "double nfbc_test_twice(double x) { return 2.0 * x; }\n"


def _source(tmp_path) -> Path:
    src = tmp_path / "src" / "_twice.c"
    src.parent.mkdir()
    src.write_text(_C)
    return src


def _twice(lib) -> float:
    import ctypes

    fn = lib.nfbc_test_twice
    fn.argtypes, fn.restype = [ctypes.c_double], ctypes.c_double
    return fn(21.0)


@needs_library
def test_native_load_compiles_into_the_cache_keyed_by_content(tmp_path, monkeypatch, release):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    src = _source(tmp_path)
    lib = native.load(src)
    assert lib is not None and _twice(lib) == 42.0
    cached = native.cache_path(src)
    assert cached.parent == tmp_path / "cache" / "nfbc" and cached.is_file()
    assert cached.name.startswith("_twice-") and len(cached.stem) == len("_twice-") + 16
    assert not list(cached.parent.glob("*.tmp"))  # the temporary file was renamed
    src.write_text(_C + "/* changed */\n")
    assert native.cache_path(src) != cached  # another source, another library


@needs_library
def test_native_load_prefers_a_loadable_prebuilt_library(tmp_path, monkeypatch, release):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    src = _source(tmp_path)
    prebuilt = native.compile_to(src, tmp_path / "prebuilt" / "_twice.so")
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))  # a compilation now would fail
    assert _twice(native.load(src, prebuilt)) == 42.0
    assert not (tmp_path / "cache").exists()  # nothing compiled
    # an unloadable prebuilt file is skipped (then: no compiler, nothing cached -> None)
    bad = tmp_path / "bad.so"
    bad.write_bytes(b"not a shared library")
    assert native.load(src, bad) is None


@needs_library
def test_native_load_falls_back_to_a_private_directory_when_the_cache_is_unwritable(
        tmp_path, monkeypatch, release):
    blocker = tmp_path / "cache-is-a-file"
    blocker.write_text("")  # XDG_CACHE_HOME/nfbc cannot be created under a file
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    lib = native.load(_source(tmp_path))
    assert lib is not None and _twice(lib) == 42.0


def test_native_load_returns_none_without_compiler_or_when_disabled(
        tmp_path, monkeypatch, release):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    src = _source(tmp_path)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert native.load(src) is None
    monkeypatch.delenv("CC")
    monkeypatch.setenv("NFBC_KERNEL", "0")
    assert native.load(src) is None
    assert not native.enabled()


def test_native_compile_to_reports_a_compiler_error(tmp_path, monkeypatch, release):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    src = tmp_path / "broken.c"
    src.write_text("this is not C\n")
    if native.load(_source(tmp_path)) is None:
        pytest.skip("no C compiler")
    with pytest.raises(subprocess.CalledProcessError):
        native.compile_to(src, tmp_path / "broken.so")
    assert not list(tmp_path.glob("broken.so*"))  # no partial output left
    assert native.load(src) is None


@needs_library
@pytest.mark.parametrize("function,n_c,n_x", [("nfbc_flexible_joint_step", 9, 4),
                                              ("nfbc_dc_motor_arm_step", 6, 3)])
def test_the_c_steps_refuse_buffers_that_are_not_their_sizes(function, n_c, n_x):
    import ctypes

    fn = getattr(_native.library(), function)
    c = (ctypes.c_double * 16)(*([1.0] * 16))
    x = (ctypes.c_double * 16)(*([0.5] * 16))
    assert fn(c, n_c, x, n_x, 0.0, 0.01, 2) == 0
    before = list(x)
    for args in ((n_c + 1, n_x, 2), (n_c, n_x + 1, 2), (n_c - 1, n_x, 2), (n_c, n_x, 0),
                 (n_c, n_x, -5)):
        assert fn(c, args[0], x, args[1], 0.0, 0.01, args[2]) == 1
        assert list(x) == before


def test_plant_fmu_substeps_are_bounded():
    from plant_model.plant_slave import MAX_SUBSTEPS, SUBSTEPS_RULE

    assert MAX_SUBSTEPS == 100_000 and "[1, 100000]" in SUBSTEPS_RULE


# -- build ids: a library is used only with the source and flags it was built from ----------------
@needs_library
def test_a_stale_prebuilt_library_is_refused_then_rebuilt_or_left_to_python(
        tmp_path, monkeypatch, release):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    src = _source(tmp_path)
    prebuilt = native.compile_to(src, tmp_path / "prebuilt" / "_twice.so")
    assert f"nfbc-build-id={native.build_id(src)}".encode() in prebuilt.read_bytes()
    src.write_text(_C.replace("2.0 * x", "3.0 * x"))    # the source changed after the build
    lib = native.load(src, prebuilt)
    assert _twice(lib) == 63.0                          # not the stale 42: compiled afresh
    assert native.loaded_build_id(lib) == native.build_id(src)
    assert Path(lib._name) == native.cache_path(src)
    src.write_text(_C.replace("2.0 * x", "4.0 * x"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert native.load(src, prebuilt) is None           # stale and no compiler: the Python path


@needs_library
def test_libraries_of_other_flags_or_without_a_build_id_are_refused(
        tmp_path, monkeypatch, release):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    src = _source(tmp_path)
    other = native.compile_to(src, tmp_path / "o2" / "_twice.so",
                              tuple("-O2" if f == "-O3" else f for f in native.CFLAGS))
    plain = tmp_path / "plain" / "_twice.so"
    plain.parent.mkdir()
    subprocess.run([os.environ.get("CC") or "cc", *native.CFLAGS, "-o", str(plain), str(src)],
                   check=True)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    for stale in (other, plain):
        assert native.load(src, stale) is None          # refused, and nothing to compile with
    monkeypatch.setenv("NFBC_SANITIZE", "1")            # another flag set: another build id
    assert native.build_id(src) != native.build_id(src, native.CFLAGS)
    with pytest.raises(RuntimeError, match="NFBC_SANITIZE=1: no sanitizer build"):
        native.load(src, other)
