"""The compiled kernel gives the numpy path's numbers; speed never changes results."""
import os
from pathlib import Path

import numpy as np
import pytest

from cosim.simulate import simulate
from fmu_src.core import kernel
from fmu_src.core.config_file import default_config
from fmu_src.core.config_file import load_config
from fmu_src.core.config_file import DEFAULT_CONFIG_FILE
from fmu_src.core.stack import Controller
from fmu_src.core.state import ControllerState

REFERENCE = np.load(__import__("pathlib").Path(__file__).with_name("data") / "reference_trajectories.npz")

lib = kernel.load()
needs_kernel = pytest.mark.skipif(lib is None, reason="no C compiler: the numpy path runs")


@needs_kernel
@pytest.mark.parametrize("config_file", ["flexible_joint.toml", "dc_motor_arm.toml"])
def test_kernel_observer_and_model_equal_the_numpy_path(config_file):
    cfg = load_config(DEFAULT_CONFIG_FILE.parent / config_file)
    ctrl = Controller(cfg, use_kernel=False)
    mdl = ctrl.models[0]
    km = kernel.KernelModel(lib, cfg.structure, mdl, ctrl.observer.gain, ctrl.observer.jac_inv)
    rng = np.random.default_rng(7)
    m = cfg.structure.m
    for _ in range(100):
        theta = mdl.theta0.copy()
        theta[:mdl.nf] = 0.5 * rng.normal(size=mdl.nf)
        F, grad_F1 = ctrl._model([theta])
        xe = rng.normal(size=ctrl.observer.n) * np.r_[1.0, 2.0, 5.0, 20.0, 100.0][:ctrl.observer.n]
        a, b = xe.copy(), xe.copy()
        ctrl.observer.advance(a, 0.1, 0.12, 0.7, cfg.T, F, grad_F1)
        assert km.observer_advance(theta, b, 0.1, 0.12, 0.7, cfg.T, cfg.observer_substeps) == 0
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
        x = xe[:m].copy()
        fa, ga = mdl.f_value(x, theta), mdl.g_value(x, theta)
        np.testing.assert_allclose(km.last(theta, x), (fa, ga), rtol=1e-13)


def test_numpy_path_reproduces_the_recorded_trajectory():
    """The reference implementation itself is pinned (first 15 s of scenario a, with commissioning)."""
    ctrl_cfg = default_config()
    r = simulate("a", ctrl_cfg, stop_time=15.0, use_kernel=False)
    n = len(r["y"])
    assert np.max(np.abs(r["y"] - REFERENCE["a_y"][:n])) <= 1e-12


# ---- the whole step in one kernel call (kernel.FastStep) ----------------------------------------

def _dc_config():
    return load_config(DEFAULT_CONFIG_FILE.parent / "dc_motor_arm.toml")


@needs_kernel
def test_one_call_step_covers_the_ordinary_samples(monkeypatch):
    """Only the first sample and the start of tracking take the numpy path in scenario (b)."""
    calls = []
    original = Controller._step
    monkeypatch.setattr(Controller, "_step", lambda self, *a: calls.append(a[0].k) or original(self, *a))
    ctrl = Controller(default_config())
    assert ctrl.fast is not None
    state = ctrl.initial_state()
    for y in REFERENCE["b_y"][:1500]:
        ctrl.step(state, float(y))
    assert calls == [0, ctrl.n_comm]


@needs_kernel
def test_one_call_step_equals_the_numpy_path_for_the_dc_motor_arm():
    """m = 3, other networks and a payload step (restart on the numpy path in between)."""
    cfg = _dc_config()
    fast = simulate("dc", cfg, stop_time=20.0)
    ref = simulate("dc", cfg, stop_time=20.0, use_kernel=False)
    assert fast["status"] == ref["status"] == "ok"
    assert np.max(np.abs(fast["y"] - ref["y"])) <= 1e-12
    assert np.max(np.abs(fast["u"] - ref["u"])) <= 1e-9 * max(1.0, np.max(np.abs(ref["u"])))


@needs_kernel
def test_one_call_step_equals_the_numpy_step_from_the_same_state():
    """One sample from the same state, kernel vs numpy path, while commissioning (26 adapting
    consequents, exponential forgetting, clipping at p_max), settling and tracking (6 adapting,
    directional forgetting, clipping at p_min): every field agrees to rounding."""
    cfg = default_config()
    fast, ref = Controller(cfg), Controller(cfg, use_kernel=False)
    state = ref.initial_state()
    ks = set(range(1, 30)) | set(range(795, 805)) | set(range(995, 1000)) | set(range(1001, 1030))
    for k, y in enumerate(REFERENCE["b_y"][:1030]):
        y = float(y)
        if k in ks:
            sf, sr = state.copy(), state.copy()
            uf, ur = fast.step(sf, y), ref.step(sr, y)
            assert uf == pytest.approx(ur, rel=1e-12, abs=1e-14), f"k={k}"
            # rounding is relative to each array's size (sums with cancellation, e.g. the filters'
            # Phi @ w; EISPACK-style vs LAPACK eigenvectors in the clipping of P), not to each entry
            for name in ("xe", "wy", "wu", "wr", "K", "mem", "xi", "diag", "theta", "P"):
                a, b = getattr(sf, name), getattr(sr, name)
                a, b = (a[0], b[0]) if name in ("theta", "P") else (a, b)
                scale = np.nanmax(np.abs(b)) if np.any(np.isfinite(b)) else 0.0
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * scale, equal_nan=True,
                                           err_msg=f"{name} at k={k}")
            assert (sf.k, sf.phase, sf.id_quiet, sf.sensor_ok, sf.y_raw) == \
                (sr.k, sr.phase, sr.id_quiet, sr.sensor_ok, sr.y_raw)
            assert sf.id_level == pytest.approx(sr.id_level, rel=1e-12, nan_ok=True)
        ref.step(state, y)


@needs_kernel
def test_a_declined_step_leaves_the_state_untouched():
    """The kernel commits only a step it completes: here the observer fails (non-finite state)."""
    ctrl = Controller(default_config())
    state = ctrl.initial_state()
    for y in REFERENCE["b_y"][:1200]:
        ctrl.step(state, float(y))
    state.xe[1] = 1e308                       # makes the observer overflow within the sample
    before = state.to_bytes()
    assert ctrl.fast.step(state, float(REFERENCE["b_y"][1200]), ctrl.reference.square(200)) is None
    assert state.to_bytes() == before


@needs_kernel
def test_restored_state_continues_exactly():
    """A state copied mid-run (FMU get/set state) continues as the original: the kernel follows
    the arrays of whichever state it is given."""
    ctrl = Controller(default_config())
    state = ctrl.initial_state()
    ys = REFERENCE["b_y"]
    for y in ys[:1100]:
        ctrl.step(state, float(y))
    saved = ControllerState.from_bytes(state.to_bytes())
    first = [ctrl.step(state, float(y)) for y in ys[1100:1300]]
    again = [ctrl.step(saved, float(y)) for y in ys[1100:1300]]
    assert first == again


@needs_kernel
@pytest.mark.parametrize("n", [1, 2, 6, 26, 64])
def test_kernel_eigenvalue_clipping_equals_numpy(n):
    """The kernel's Householder + QL clipping of P gives rls.clip_eigenvalues (LAPACK) to rounding,
    for spectra over 9 decades straddling both bounds, with repeated eigenvalues.

    The bound: both eigensolvers are backward stable, each computes the eigenpairs of S + E with
    ||E||_F <= c n eps ||S||_2 (Householder tridiagonalisation and QL/divide-and-conquer, c ~ 3:
    Wilkinson; Higham, Accuracy and Stability, 2nd ed., ch. 19); clipping the eigenvalues is
    1-Lipschitz in the Frobenius norm (as any 1-Lipschitz function of a symmetric matrix), so the
    clipped results differ by at most 2 c n eps ||S||_2, plus the rounding of the rank-k update
    S + V_o diag(shift) V_o' (sums of at most n terms, each of size <= ||S||_2: n eps ||S||_2 each
    side). 8 n eps ||P||_2 in all (measured: at most 2.8 n eps ||P||_2, at n = 2). The
    error scales with the norm of the input P (up to e^13 here), not with the clipped result's
    entries (<= p_max): which BLAS kernel runs (OPENBLAS_CORETYPE) moves it within that bound.
    Invariants of the result are checked too: symmetric, spectrum within the bounds, and unchanged
    where P's eigenvalues already were within them."""
    from fmu_src.core.rls import clip_eigenvalues

    eps = np.finfo(float).eps
    p_min, p_max = 0.01, 1e4
    rng = np.random.default_rng(n)
    for trial in range(50):
        w = np.exp(rng.uniform(-8.0, 13.0, n))
        if trial % 3 == 0:
            w[: n // 2] = w[0]
        Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        P = (Q * w) @ Q.T
        bound = 8 * n * eps * np.linalg.norm(P, 2)
        expected = clip_eigenvalues(P, p_min, p_max)
        got = P.copy()
        assert lib.nfbc_clip_eigenvalues(got.ctypes.data, got.size, n, p_min, p_max) == 0
        np.testing.assert_allclose(got, expected, rtol=0, atol=bound)
        np.testing.assert_array_equal(got, got.T)
        # invariants: the spectrum clipped (eigenvalues are perturbed by at most the bound, Weyl)
        w_got = np.linalg.eigvalsh(got)
        assert w_got[0] >= p_min - bound and w_got[-1] <= p_max + bound
        inside = (w >= p_min) & (w <= p_max)
        Qi = Q[:, inside]                    # directions whose eigenvalues were within the bounds
        np.testing.assert_allclose(Qi.T @ got @ Qi, np.diag(w[inside]), rtol=0, atol=2 * bound)


def test_networks_beyond_the_bounds_are_refused_before_the_kernel():
    """17 x 17 = 289 grid rules exceed the design bound (256, the kernel's MAXR too): refused by
    the configuration, naming the bound, before any rule table is built."""
    from fmu_src.core.anfis import Anfis, AnfisSpec, MembershipSet
    from fmu_src.core.errors import ConfigError

    def spec(n):
        ms = MembershipSet(1, tuple(float(j) for j in range(n)), (1.0,) * n, (2.0,) * n)
        ms2 = MembershipSet(2, tuple(float(j) for j in range(n)), (1.0,) * n, (2.0,) * n)
        return AnfisSpec(premises=(ms, ms2), consequent_signals=(1,))
    if lib is not None:
        assert kernel._fits(lib, Anfis(spec(16)))     # 256 rules
    with pytest.raises(ConfigError, match=r"network has 289 rules: must have between 1 and 256"):
        spec(17)
    with pytest.raises(ConfigError, match=r"network has 12960000 rules"):   # never built
        AnfisSpec(premises=tuple(MembershipSet(s, (0.0,) * 60, (1.0,) * 60, (2.0,) * 60)
                                 for s in range(1, 5)))


@needs_kernel
def test_more_parameters_than_the_one_call_step_holds_take_the_numpy_step():
    """65..256 consequent parameters are valid but exceed the one-call step's MAXP = 64: that
    controller has no FastStep (its observer still runs in the kernel) and steps like numpy."""
    cfg = default_config()
    s = cfg.structure
    from dataclasses import replace
    f_m = s.f[-1]
    prem = f_m.anfis.premises[0]
    n = 14          # 14 rules x 5 consequents = 70 parameters of f4, + g4's
    wide = replace(prem, centers=tuple(np.linspace(-2, 2, n)), widths=(0.3,) * n,
                   exponents=(2.0,) * n)
    f4 = replace(f_m, anfis=replace(f_m.anfis, premises=(wide,)))
    cfg = replace(cfg, structure=replace(s, f=(*s.f[:-1], f4)))
    fast, ref = Controller(cfg), Controller(cfg, use_kernel=False)
    assert fast.models[0].n_params > lib.capacity["MAXP"] and fast.fast is None
    assert fast.kernel is not None
    sf, sr = fast.initial_state(), ref.initial_state()
    for y in REFERENCE["b_y"][:20]:
        uf, ur = fast.step(sf, float(y)), ref.step(sr, float(y))
        assert uf == pytest.approx(ur, rel=1e-12, abs=1e-14)


@needs_kernel
def test_a_state_of_another_configuration_is_declined_not_read():
    """A state whose arrays do not have this controller's sizes (e.g. an FMU state of an m = 3
    controller set into an m = 4 one) never reaches the kernel's fixed-size reads."""
    big, small = Controller(default_config()), Controller(_dc_config())
    state = small.initial_state()
    for y in REFERENCE["b_y"][:50]:
        small.step(state, float(y))
    assert big.fast.step(state, 0.01, 0.0) is None
    assert small.fast.step(state.copy(), 0.01, 0.0) is not None


@needs_kernel
def test_kernel_flags_do_not_change_the_bits(tmp_path, monkeypatch):
    """native.CFLAGS (-O3) and -O2 give the same controls bit for bit: no contraction and no
    fast-math, so no sum is reordered; only element-wise loops may be vectorised."""
    import ctypes
    import subprocess

    from fmu_src import native

    out = tmp_path / "_kernel_O2.so"
    flags = [f if f != "-O3" else "-O2" for f in native.CFLAGS]
    assert flags != list(native.CFLAGS)
    subprocess.run([os.environ.get("CC") or "cc", *flags, "-o", str(out), str(kernel._SRC), "-lm"],
                   check=True, capture_output=True)

    def controls(lib):
        monkeypatch.setattr(kernel, "_lib", lib)
        monkeypatch.setattr(kernel, "_tried", True)
        ctrl = Controller(default_config())
        assert ctrl.fast is not None
        state = ctrl.initial_state()
        return [ctrl.step(state, float(y)) for y in REFERENCE["b_y"][:1500]]
    assert controls(kernel._bind(ctypes.CDLL(str(out)))) == controls(lib)


# ---- the kernel checks the sizes it is given against its buffers --------------------------------
@needs_kernel
@pytest.mark.parametrize("name,value", [("n_ref", 20), ("n_ref", 17), ("n_w", 17), ("n_w", 0),
                                        ("n_params", 65), ("m", 16), ("n", 17), ("nsub", 0),
                                        ("n_act", 65), ("nf", 3)])
def test_the_one_call_step_declines_sizes_beyond_its_buffers(name, value):
    """Whatever the descriptor says, the kernel writes nothing beyond its buffers: it declines
    (the step is the numpy path's, the state untouched). ref_order = 20 once wrote 160 bytes past
    a 16-double stack buffer."""
    ctrl = Controller(default_config())
    state = ctrl.initial_state()
    for y in REFERENCE["b_y"][:1100]:
        ctrl.step(state, float(y))
    y = float(REFERENCE["b_y"][1100])
    assert ctrl.fast.step(state.copy(), y, 0.0) is not None      # the unchanged descriptor runs
    setattr(ctrl.fast.consts, name, value)
    before = state.to_bytes()
    assert ctrl.fast.step(state, y, 0.0) is None
    assert state.to_bytes() == before


def _refused_everywhere(km, theta, xe, T):
    with pytest.raises(RuntimeError, match="descriptor refused"):
        km.observer_advance(theta, xe, 0.0, 0.0, 0.0, T, 4)
    with pytest.raises(RuntimeError, match="descriptor refused"):
        km.model_advance(theta, xe[:4].copy(), 0.0, T, 4)
    with pytest.raises(RuntimeError, match="descriptor refused"):
        km.last(theta, xe)


@needs_kernel
def test_the_model_functions_refuse_a_descriptor_beyond_their_buffers():
    cfg = default_config()
    ctrl = Controller(cfg, use_kernel=False)
    km = kernel.KernelModel(lib, cfg.structure, ctrl.models[0], ctrl.observer.gain,
                            ctrl.observer.jac_inv)
    theta, xe = ctrl.models[0].theta0.copy(), np.zeros(ctrl.observer.n)
    assert km.observer_advance(theta, xe, 0.0, 0.0, 0.0, cfg.T, 4) == 0
    d = km.descriptor
    for part, name, value in ((d, "m", 16), (d, "m", 1), (d, "n", 7), (d, "has_f", 2),
                              (d.fnet, "P", 17), (d.fnet, "R", 257), (d.fnet, "nc", 17),
                              (d.fnet, "order", 2)):
        saved = getattr(part, name)
        setattr(part, name, value)
        try:
            _refused_everywhere(km, theta, xe, cfg.T)
        finally:
            setattr(part, name, saved)
    for array, i, value in ((d.fnet.sig, 0, 9), (d.fnet.nmf, 0, 300), (d.fnet.combos, 0, 5),
                            (d.fnet.cons_idx, 0, -1)):     # indices out of their ranges
        saved = array[i]
        array[i] = value
        try:
            _refused_everywhere(km, theta, xe, cfg.T)
        finally:
            array[i] = saved
    assert km.observer_advance(theta, xe, 0.0, 0.0, 0.0, cfg.T, 4) == 0
    # the lengths it is given are checked too (Python's checks bypassed)
    assert lib.nfbc_observer_advance(km.address, theta.ctypes.data, theta.size - 1, xe.ctypes.data,
                                     xe.size, 0.0, 0.0, 0.0, cfg.T, 4, 0) == 3
    assert lib.nfbc_observer_advance(km.address, theta.ctypes.data, theta.size, xe.ctypes.data,
                                     xe.size + 1, 0.0, 0.0, 0.0, cfg.T, 4, 0) == 3
    assert lib.nfbc_observer_advance(km.address, theta.ctypes.data, theta.size, xe.ctypes.data,
                                     xe.size, 0.0, 0.0, 0.0, cfg.T, 0, 0) == 3
    with pytest.raises(ValueError, match=r"theta must be a contiguous float64 array of shape"):
        km.observer_advance(theta[:-1].copy(), xe, 0.0, 0.0, 0.0, cfg.T, 4)
    with pytest.raises(ValueError, match=r"state must be a contiguous float64 array of shape"):
        km.observer_advance(theta, np.zeros(3), 0.0, 0.0, 0.0, cfg.T, 4)
    P = np.eye(65)
    assert lib.nfbc_clip_eigenvalues(P.ctypes.data, P.size, 65, 0.01, 1e4) == 1
    P = np.eye(4)
    assert lib.nfbc_clip_eigenvalues(P.ctypes.data, P.size - 1, 4, 0.01, 1e4) == 1


# ---- one declared layout, and a library that matches its source ---------------------------------
@needs_kernel
def test_the_layouts_are_read_from_the_library_and_checked(tmp_path):
    """The ctypes mirrors are built from the kernel's own tables (names, offsets, sizes); a table
    that ctypes cannot reproduce is refused (LayoutError), and so is the library."""
    import ctypes

    from fmu_src import native

    assert ctypes.sizeof(lib.Consts) > 0 and lib.Model.fnet.size == ctypes.sizeof(lib.Anfis)
    assert lib.scalars["k"] == 0 and set(lib.capacity) == {"MAXN", "MAXR", "MAXP"}
    src = tmp_path / "_layout.c"
    src.write_text('''#include <stdint.h>
#include <string.h>
typedef struct { const char *name; int32_t kind, offset, count; } nfbc_field;
static const nfbc_field good[] = {{"a", 'i', 0, 1}, {"b", 'd', 8, 2}, {0, 0, 0, 0}};
static const nfbc_field bad[] = {{"a", 'i', 4, 1}, {"b", 'd', 8, 2}, {0, 0, 0, 0}};
const nfbc_field *nfbc_layout(const char *which, int32_t *size) {
    *size = strcmp(which, "field") == 0 ? (int32_t)sizeof(nfbc_field) : 24;
    return strcmp(which, "good") == 0 ? good : strcmp(which, "bad") == 0 ? bad : NULL; }
''')
    fake = ctypes.CDLL(str(native.compile_to(src, tmp_path / "_layout.so")))
    fake.nfbc_layout.argtypes = [ctypes.c_char_p, ctypes.POINTER(ctypes.c_int32)]
    fake.nfbc_layout.restype = ctypes.POINTER(kernel._Field)
    good = kernel._structure(fake, "good")
    assert good.b.offset == 8 and ctypes.sizeof(good) == 24
    with pytest.raises(kernel.LayoutError, match=r"layout 'bad': ctypes puts \['a'\] elsewhere"):
        kernel._structure(fake, "bad")
    with pytest.raises(kernel.LayoutError, match="no layout 'anfis'"):   # refused by load()
        kernel._bind(fake)


@needs_kernel
def test_filling_a_layout_names_every_field():
    s = lib.State()
    with pytest.raises(kernel.LayoutError, match=r"not filled \['n_xi', 'xi'\]"):
        kernel._fill(s, {f: 0 for f, _ in s._fields_ if f not in ("xi", "n_xi")})
    with pytest.raises(kernel.LayoutError, match=r"unknown \['colour'\]"):
        kernel._fill(s, {**{f: 0 for f, _ in s._fields_}, "colour": 1})
    c = lib.Consts()
    values = {f: 0 for f, _ in c._fields_}
    with pytest.raises(ValueError, match=r"ref_a has 17 values, the kernel holds 16"):
        kernel._fill(c, {**values, "ref_a": np.zeros(17)})


@needs_kernel
def test_the_kernel_of_an_older_source_is_refused(tmp_path, monkeypatch):
    """A prebuilt _kernel.so of another source (here one built from a changed source, as an FMU
    unpacked over an older one would ship) is never loaded: compiled afresh, or the numpy path
    without a compiler."""
    from fmu_src import native

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("NFBC_SANITIZE", raising=False)   # the loader's own fall back to None
    old_src = tmp_path / "_kernel.c"
    old_src.write_text(kernel._SRC.read_text() + "\n/* an older revision */\n")
    (tmp_path / "rk4.h").write_text((kernel._SRC.parent / "rk4.h").read_text())   # its header
    stale = native.compile_to(old_src, tmp_path / "_kernel.so")
    fresh = native.load(kernel._SRC, stale)
    assert fresh is not None and Path(fresh._name) != stale
    assert native.loaded_build_id(fresh) == native.build_id(kernel._SRC)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty-cache"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert native.load(kernel._SRC, stale) is None
