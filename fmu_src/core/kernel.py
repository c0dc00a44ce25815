"""Optional compiled kernel of the controller step.

The controller's reference implementation is numpy (:mod:`.stack` and its parts); for the common
structure -- a known chain ``x_i' = f_i + g_i x_(i+1)`` (i < m) with the last equation identified, as in
normal-form coordinates -- ``_kernel.c`` does the same arithmetic without Python overhead: the
observer (12), the identified system (4) and the last equation's ANFIS (:class:`KernelModel`), and,
for filter identification with analytic backstepping, the whole ordinary step in one call
(:class:`FastStep`: 6 us instead of about 1 ms on the paper configuration, benchmarks/bench.py). It is
compiled with the system C compiler (:mod:`fmu_src.native`: no contraction, no fast-math) when
first needed, into a per-user cache keyed by the source's hash, or shipped prebuilt next to this file
(``nfbc build`` puts one into the controller FMU). Without a compiler, or with ``NFBC_KERNEL=0``, the
numpy path runs: same results to rounding (tests/core/test_kernel.py: 1e-12 rad over the paper
scenarios).

The exact-model baseline (``Controller(config, model=exact)``, plant_model/exact_fmu.py) runs on
the kernel too when its model declares ``kernel_plant = (kind, told parameters)`` of a plant whose
exact normal form ``_kernel.c`` has (the flexible joint, the DC-motor arm: model kinds of the
descriptor, their told parameters in it, checked against the rules the kernel declares): the same
observer, identified system and control law as the adaptive controller's step, only the last
equation differs (tests/core/test_kernel_exact.py). The analytic backstepping of a normal form
needs only the last equation's value, no gradient of it: the virtual controls' derivatives follow
the known chain. A model without ``kernel_plant`` runs the numpy path.

Layouts and memory safety: the structs the kernel reads (a network, the model, the step's
constants, the state's arrays with their lengths, the scalars) are declared once, in ``_kernel.c``,
whose ``nfbc_layout`` exports each one's fields, offsets and size, and its capacities (MAXN, MAXR,
MAXP). :func:`load` builds the ctypes mirrors from these tables and checks that ctypes lays them
out at the same offsets and sizes, else the library is refused (numpy path); :mod:`fmu_src.native`
has already refused a library not built from this source with these flags. Python fills every
field by name (a field it does not know, or one it does not fill, is an error) and hands the kernel
only configurations within its capacities (:meth:`KernelModel.applies`, :meth:`FastStep.applies`);
the kernel checks every count, index and length again and declines.
"""
from __future__ import annotations

import ctypes
import math
import struct
from array import array
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .. import native
from .errors import ConfigError
from .structure import Identified

__all__ = ["load", "KernelModel", "FastStep", "compile_kernel", "LayoutError"]

_SRC = Path(__file__).with_name("_kernel.c")
_PREBUILT = Path(__file__).with_name("_kernel.so")
_lib = None
_tried = False


class LayoutError(RuntimeError):
    """A library whose declared layouts ctypes cannot mirror exactly (refused)."""


def compile_kernel(out: Path) -> Path:
    """Compile ``_kernel.c`` with the release flags (native.CFLAGS: what an FMU ships) into the
    shared library ``out`` (raises on failure; see
    :func:`fmu_src.native.compile_to`)."""
    return native.compile_to(_SRC, out, native.CFLAGS)


def load():
    """The bound kernel (:func:`_bind`), or None: disabled with ``NFBC_KERNEL=0``, no compiler,
    not loadable, or refused (built from another source or flags, :func:`fmu_src.native.load`;
    layouts ctypes does not mirror, :class:`LayoutError`)."""
    global _lib, _tried
    if not _tried:
        _tried = True
        lib = native.load(_SRC, _PREBUILT)
        try:
            _lib = None if lib is None else _bind(lib)
        except (AttributeError, LayoutError):   # entry points or layouts not this source's
            _lib = None
    return _lib


class _Field(ctypes.Structure):
    """An entry of the kernel's layout tables (``nfbc_field``; its size is checked too)."""

    _fields_ = [("name", ctypes.c_char_p), ("kind", ctypes.c_int32), ("offset", ctypes.c_int32),
                ("count", ctypes.c_int32)]


_KINDS = {ord("i"): ctypes.c_int32, ord("d"): ctypes.c_double, ord("p"): ctypes.c_void_p}


def _table(lib, which: str) -> tuple[list[_Field], int]:
    size = ctypes.c_int32()
    ptr = lib.nfbc_layout(which.encode(), ctypes.byref(size))
    if not ptr:
        raise LayoutError(f"_kernel: no layout {which!r}")
    out, i = [], 0
    while ptr[i].name is not None:
        out.append(ptr[i])
        i += 1
    return out, size.value


def _structure(lib, which: str, nested: type | None = None) -> type:
    """The ctypes mirror of the kernel's struct ``which``, checked field by field."""
    fields, size = _table(lib, which)
    members = []
    for f in fields:
        kind = nested if f.kind == ord("a") else _KINDS.get(f.kind)
        if kind is None or f.count < 1:
            raise LayoutError(f"_kernel: layout {which!r}: field {f.name!r} of kind {f.kind}")
        members.append((f.name.decode(), kind * f.count if f.count > 1 else kind))
    cls = type(f"nfbc_{which}", (ctypes.Structure,), {"_fields_": members})
    wrong = [f.name.decode() for f in fields if getattr(cls, f.name.decode()).offset != f.offset]
    if wrong or ctypes.sizeof(cls) != size:
        raise LayoutError(f"_kernel: layout {which!r}: ctypes puts {wrong or 'the size'} elsewhere "
                          f"({ctypes.sizeof(cls)} bytes against {size})")
    return cls


def _bind(lib):
    """The library with its entry points' signatures and its layouts mirrored.

    Returns
    -------
    SimpleNamespace
        ``lib``, the entry points (``nfbc_step``, ...), the ctypes structures ``Anfis``, ``Model``,
        ``Consts``, ``State``, ``scalars`` ({name: index}) and ``capacity`` ({"MAXN": 16, ...}).

    Raises
    ------
    AttributeError
        An entry point is missing.
    LayoutError
        A layout ctypes does not reproduce (offsets, sizes, table entries).
    """
    size = ctypes.c_int32()
    lib.nfbc_layout.argtypes = [ctypes.c_char_p, ctypes.POINTER(ctypes.c_int32)]
    lib.nfbc_layout.restype = ctypes.POINTER(_Field)
    lib.nfbc_layout(b"field", ctypes.byref(size))
    if size.value != ctypes.sizeof(_Field):
        raise LayoutError(f"_kernel: a layout entry is {size.value} bytes, not "
                          f"{ctypes.sizeof(_Field)}")
    anfis = _structure(lib, "anfis")
    k = SimpleNamespace(lib=lib, Anfis=anfis, Model=_structure(lib, "model", anfis),
                        Consts=_structure(lib, "step"), State=_structure(lib, "state"))
    fields, size_sc = _table(lib, "scalars")
    k.scalars = {f.name.decode(): f.offset // 8 for f in fields}
    if k.scalars != {name: i for i, name in enumerate(SCALARS)} or size_sc != 8 * len(SCALARS):
        raise LayoutError(f"_kernel: the scalars are {k.scalars}, not {SCALARS} (doubles)")
    k.capacity = {f.name.decode(): f.count for f in _table(lib, "capacities")[0]}
    # the exact plant models: {kind: (id, order)} and each one's told parameters, in order, with
    # their rules ('P' > 0, 'N' >= 0)
    k.kinds = {f.name.decode(): (f.offset, f.count) for f in _table(lib, "kinds")[0]}
    k.plant_params = {}
    k.max_plant = dict(k.Model._fields_)["plant"]._length_      # MAXPL, from the model's layout
    for kind in k.kinds:
        if kind == "identified":
            continue
        fields, n = _table(lib, kind)
        if [f.offset for f in fields] != [8 * i for i in range(n)] or n > k.max_plant:
            raise LayoutError(f"_kernel: the told parameters of {kind!r} are not plant[0..{n})")
        k.plant_params[kind] = tuple((f.name.decode(), chr(f.kind)) for f in fields)
    P, I32, D = ctypes.c_void_p, ctypes.c_int32, ctypes.c_double
    signatures = {
        # model, theta, n_theta, state, n_state, y_prev, y_now, u, T, nsub, open_loop
        "nfbc_observer_advance": [P, P, I32, P, I32, D, D, D, D, I32, I32],
        "nfbc_model_advance": [P, P, I32, P, I32, D, D, I32],   # model, theta, n, xi, n, u, T, nsub
        "nfbc_model_last": [P, P, I32, P, I32, P],              # model, theta, n, x, n, fg[2]
        "nfbc_model_law": [P, P, I32, P, I32, P],               # (the same)
        "nfbc_model_check": [P, P],                             # model, the refused parameter
        "nfbc_clip_eigenvalues": [P, I32, I32, D, D],           # P, its length, n, p_min, p_max
        # model, consts, state, scalars and their count, y, r, profile and its length
        "nfbc_step": [P, P, P, P, I32, D, D, P, I32],
    }
    for name, argtypes in signatures.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = argtypes, I32
        setattr(k, name, fn)
    return k


def _fill(struct: ctypes.Structure, values: dict) -> None:
    """Set every field of ``struct`` from ``values`` by name; arrays within their capacity."""
    names = [name for name, _ in struct._fields_]
    if set(names) != set(values):
        missing, unknown = sorted(set(names) - set(values)), sorted(set(values) - set(names))
        raise LayoutError(f"_kernel {type(struct).__name__}: not filled {missing}, "
                          f"unknown {unknown}")
    for name, kind in struct._fields_:
        v = values[name]
        if isinstance(v, ctypes.Structure) or not issubclass(kind, ctypes.Array):
            setattr(struct, name, v)
            continue
        a = np.ravel(np.asarray(v))
        if a.size > kind._length_:
            raise ValueError(f"_kernel: {name} has {a.size} values, the kernel holds "
                             f"{kind._length_}")
        np.ctypeslib.as_array(getattr(struct, name))[:a.size] = a


def _pack_anfis(k, net) -> ctypes.Structure:
    spec = net.spec
    mf = [v for m in spec.premises for c, a, b in zip(m.centers, m.widths, m.exponents)
          for v in (c, a, b)]
    out = k.Anfis()
    _fill(out, dict(
        P=len(spec.premises), R=net.n_rules, order=spec.order, nc=spec.n_consequent,
        sig=[m.signal - 1 for m in spec.premises], nmf=[m.size for m in spec.premises],
        combos=net._combos.ravel().astype(np.int32),
        cons_idx=[s - 1 for s in spec.consequent_signals] if spec.order == 1 else [],
        output_scale=spec.output_scale, mf=mf,
        cons_scale=list(spec.scales) if spec.order == 1 else []))
    return out


def _fits(k, net) -> bool:
    """Whether a network fits the kernel's fixed buffers (its MAXR, MAXN)."""
    spec, cap = net.spec, k.capacity
    return (net.n_rules <= cap["MAXR"] and spec.n_consequent <= cap["MAXN"]
            and len(spec.premises) <= cap["MAXN"]
            and sum(m.size for m in spec.premises) <= cap["MAXR"])


def _ready(a, n: int) -> bool:
    """Is ``a`` a contiguous float64 array of ``n`` values (what the kernel reads and writes)?"""
    return (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous
            and a.size == n)


class KernelModel:
    """Descriptor of a chain structure for the kernel, built once per controller.

    Parameters
    ----------
    lib : SimpleNamespace
        The bound kernel (:func:`load`).
    structure : PlantStructure
        Must be a known chain with only equation m identified (:meth:`applies`).
    model : EquationModel
        The identified last equation.
    gains : ndarray, shape (n,)
        Observer gains ``eps^(-1) L`` (and the sigma gain).
    jac_inv : ndarray, shape (m, m)
    exact : callable, optional
        The exact-model baseline's plant model (``Controller(config, model=exact)``), declaring
        ``exact.kernel_plant = (kind, {name: value})``: one of the kernel's plant kinds
        (``lib.plant_params``, the exact normal forms written in ``_kernel.c``) and its told
        parameters. The observer, the identified system and the control law then use that
        plant's last equation instead of the identified one (the identification and the
        identified f_hat, g_hat are the networks' still); the parameters are told again whenever
        ``kernel_plant`` is another object (:meth:`sync`). Default: the identified model.
    """

    def __init__(self, lib, structure, model, gains, jac_inv, exact=None):
        m = structure.m
        self.lib = lib
        f, g = structure.f[m - 1], structure.g[m - 1]
        empty = lib.Anfis()
        self.descriptor = lib.Model()
        self.exact, self._told = exact, None
        kind = "identified" if exact is None else exact.kernel_plant[0]
        if kind not in lib.kinds:
            raise ConfigError(f"exact model of plant {kind!r}: the compiled kernel has "
                              f"{sorted(lib.plant_params)}")
        _fill(self.descriptor, dict(
            m=m, n=len(gains), has_f=int(model.f_net is not None),
            has_g=int(model.g_net is not None), kind=lib.kinds[kind][0], n_plant=0, plant=[],
            f_m=0.0 if isinstance(f, Identified) else f.value,
            g_m=0.0 if isinstance(g, Identified) else g.value,
            g_lo=g.lower if isinstance(g, Identified) else -np.inf,
            g_hi=g.upper if isinstance(g, Identified) else np.inf,
            f=[structure.f[i].value for i in range(m - 1)],
            g=[structure.g[i].value for i in range(m - 1)],
            gain=np.asarray(gains, float), Jinv=np.asarray(jac_inv, float),
            fnet=_pack_anfis(lib, model.f_net) if model.f_net is not None else empty,
            gnet=_pack_anfis(lib, model.g_net) if model.g_net is not None else empty))
        self.address = ctypes.addressof(self.descriptor)
        self._fg = np.zeros(2)
        self.m, self.n = m, len(gains)
        self.n_theta = model.n_params
        if exact is not None:
            self.sync()

    @staticmethod
    def applies(lib, structure, models, exact=None) -> bool:
        """True for a known chain whose only identified equation is the last one, within the
        kernel's capacities; with an ``exact`` model, one whose ``kernel_plant`` is a plant kind
        of the kernel of the structure's order, in normal-form coordinates (``f_i = 0``,
        ``g_i = 1``, i < m: the chain of its normal form)."""
        m = structure.m
        ok = (structure.is_known_chain() and len(models) == 1 and models[0].i == m
              and 2 <= m <= lib.capacity["MAXN"] - 1
              and all(_fits(lib, net) for net in (models[0].f_net, models[0].g_net)
                      if net is not None))
        if not ok or exact is None:
            return ok
        told = getattr(exact, "kernel_plant", None)
        return (isinstance(told, tuple) and len(told) == 2 and told[0] in lib.plant_params
                and lib.kinds[told[0]][1] == m
                and all(structure.f[i].value == 0.0 and structure.g[i].value == 1.0
                        for i in range(m - 1)))

    def sync(self) -> None:
        """Tell the descriptor the exact model's parameters if ``exact.kernel_plant`` is another
        object than the one last told (a told parameter changed)."""
        told = self.exact.kernel_plant
        if told is not self._told:
            self.tell(told)

    def tell(self, told) -> None:
        """Write ``told = (kind, {name: value})`` into the descriptor, checked by the kernel.

        Raises
        ------
        ConfigError
            Another kind than the descriptor's, missing or unknown names, a value that is not a
            finite real number or not within its rule (> 0 for an inertia, a stiffness, a gear
            ratio ..., >= 0 otherwise), or values whose normal form is singular; the descriptor
            keeps the parameters it had.
        """
        kind, values = told
        params = self.lib.plant_params.get(kind)
        if params is None or self.lib.kinds[kind][0] != self.descriptor.kind:
            raise ConfigError(f"exact model: told plant {kind!r} is not the descriptor's")
        names = [name for name, _ in params]
        if set(values) != set(names):
            raise ConfigError(f"exact model of {kind}: told parameters {sorted(values)}, the "
                              f"kernel's are {names}")
        for name in names:
            v = values[name]
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ConfigError(f"exact model of {kind}: told parameter {name}={v!r}: must be "
                                  "a real number")
        d, n = self.descriptor, len(names)
        before = (d.n_plant, list(d.plant))
        d.n_plant = n
        d.plant[:n] = [float(values[name]) for name in names]
        bad = ctypes.c_int32()
        rc = self.lib.nfbc_model_check(self.address, ctypes.byref(bad))
        if rc:
            d.n_plant, d.plant[:] = before
            if rc == 2 and bad.value >= 0:
                name, rule = params[bad.value]
                raise ConfigError(f"exact model of {kind}: told parameter {name}="
                                  f"{values[name]!r}: must be finite and "
                                  f"{'> 0' if rule == 'P' else '>= 0'} (refused by the kernel)")
            if rc == 2 and bad.value == -1:
                raise ConfigError(f"exact model of {kind}: told parameters {values!r}: their "
                                  "normal form is singular (an inertia, the map to the state or "
                                  "the input gain is zero or not finite)")
            raise ConfigError(f"exact model of {kind}: descriptor refused by the kernel "
                              f"(code {rc}, {bad.value})")
        self._told = told

    def _check(self, theta: np.ndarray, x: np.ndarray, n_x: int) -> None:
        """The buffers the kernel reads (theta) and reads or writes (x) have its sizes."""
        for name, a, n in (("theta", theta, self.n_theta), ("state", x, n_x)):
            if not (_ready(a, n) and a.ndim == 1):
                raise ValueError(f"kernel: {name} must be a contiguous float64 array of shape "
                                 f"({n},), not {getattr(a, 'dtype', type(a))} "
                                 f"{getattr(a, 'shape', '')}")

    @staticmethod
    def _refused(rc: int) -> int:
        if rc == 3:        # never for a descriptor built here: applies() checked the sizes
            raise RuntimeError("compiled kernel: model descriptor refused (sizes out of range)")
        return rc

    def observer_advance(self, theta: np.ndarray, xe: np.ndarray, y_prev: float, y_now: float,
                         u: float, T: float, nsub: int, open_loop: bool = False) -> int:
        """Integrate the observer state ``xe`` in place (``open_loop``: no output injection);
        0 ok, 1 undefined model, 2 non-finite."""
        self._check(theta, xe, self.n)
        if self.exact is not None:
            self.sync()
        return self._refused(self.lib.nfbc_observer_advance(
            self.address, theta.ctypes.data, theta.size, xe.ctypes.data, xe.size, y_prev, y_now,
            u, T, nsub, int(open_loop)))

    def model_advance(self, theta: np.ndarray, xi: np.ndarray, u: float, T: float, nsub: int) -> int:
        self._check(theta, xi, self.m)
        if self.exact is not None:
            self.sync()
        return self._refused(self.lib.nfbc_model_advance(
            self.address, theta.ctypes.data, theta.size, xi.ctypes.data, xi.size, u, T, nsub))

    def last(self, theta: np.ndarray, x: np.ndarray) -> tuple[float, float]:
        """``(f_hat_m(x), g_hat_m(x))`` of the identified model (g clipped to its bounds),
        whatever the descriptor's kind."""
        x = np.ascontiguousarray(x, dtype=float)      # read only: a copy is as good
        self._check(theta, x[:self.m] if x.ndim == 1 else x, self.m)
        self._refused(self.lib.nfbc_model_last(self.address, theta.ctypes.data, theta.size,
                                               x.ctypes.data, x.size, self._fg.ctypes.data))
        return float(self._fg[0]), float(self._fg[1])

    def law(self, theta: np.ndarray, x: np.ndarray) -> tuple[float, float]:
        """The last equation's ``(f_m(x), g_m(x))`` the observer and the control law use: the
        identified one (as :meth:`last`) or the exact plant's ``(alpha(x), beta)``."""
        x = np.ascontiguousarray(x, dtype=float)
        self._check(theta, x[:self.m] if x.ndim == 1 else x, self.m)
        if self.exact is not None:
            self.sync()
        self._refused(self.lib.nfbc_model_law(self.address, theta.ctypes.data, theta.size,
                                              x.ctypes.data, x.size, self._fg.ctypes.data))
        return float(self._fg[0]), float(self._fg[1])


# ---- the whole step ---------------------------------------------------------------------------
_STATE = ("xe", "theta", "P", "wy", "wu", "wr", "K", "mem", "diag", "xi")   # state arrays, as named
# the step's scalars in the order FastStep.step writes them (checked against the library's table)
SCALARS = ("k", "y_prev", "u", "id_level", "id_quiet", "k_change", "phase", "p_dim")
PROFILE_PARTS = ("filters (2 SVF)", "regression (chain map, ANFIS regressor)", "change test",
                 "RLS (update, eigenvalue bounds)", "observer (12), RK4 sub-steps",
                 "identified system (4)", "reference and control law (13)-(15)",
                 "state in/out (commit on success)")


class FastStep:
    """The controller's whole ordinary step in one call of the kernel (``nfbc_step``).

    For a configuration that :meth:`applies` (filter identification of the last equation of a
    known chain, analytic derivatives, constant VSC weights at the last step), the kernel does a
    sample's work -- filters, change test, RLS with its eigenvalue bounds, observer, identified
    system, reference, control law and adaptive bound -- on the state's own arrays, and commits
    only when it succeeds. What it does not cover it declines without touching the state (the
    first sample, the start of tracking, a detected change and the restart after it, a sensor
    fault, any numerical failure, and anything out of range); :meth:`Controller.step` then takes
    its numpy path, which is the reference (tests/core/test_kernel.py: the two paths agree to
    1e-12 rad over the paper scenarios).

    Parameters
    ----------
    ctrl : Controller
        The controller whose derived constants are packed (once).
    km : KernelModel
        Its model descriptor.
    """

    def __init__(self, ctrl, km: "KernelModel"):
        cfg, m = ctrl.config, ctrl.m
        mdl, act = ctrl.models[0], ctrl.active[0]
        bs = ctrl.backstepping
        s = cfg.structure
        f, g = s.f[m - 1], s.g[m - 1]
        det = ctrl.detector
        ps = ctrl.per_sample          # the per-sample design parameters at cfg.T
        N = m + 1
        svf_y, svf_u = (ctrl.svf_y, ctrl.svf_u) if ctrl.C is not None else (None, None)
        z = np.zeros
        # adaptive commissioning: the excitation depends on y; step() sets it (self.adaptive)
        self.adaptive = ctrl.adaptive
        self.u_max, self.n_comm = cfg.u_max, ctrl.n_comm
        lvl = next((j for j, k in enumerate(getattr(ctrl, "kernels", [km])) if k is km), 0)
        self.a_filter = ctrl.levels[lvl][1] if hasattr(ctrl, "levels") else 0.0
        self.excitation = (np.zeros(ctrl.n_excite) if ctrl.adaptive is not None else
                           np.array([ctrl.excitation(k * cfg.T) for k in range(ctrl.n_excite)],
                                    float))
        lib = km.lib
        self.consts = lib.Consts()
        _fill(self.consts, dict(
            m=m, n=ctrl.observer.n, nsub=ps.observer_substeps, n_comm=ctrl.n_comm,
            n_excite=ctrl.n_excite, n_params=mdl.n_params, nf=mdl.nf,
            n_act=mdl.n_params if act is None else len(act), n_ref=cfg.ref_order,
            n_w=ctrl.n_w, identify=int(cfg.identify), filter=int(ctrl.C is not None),
            adapt_tracking=int(cfg.track_adapt != "none"), normalize=int(cfg.rls_normalize),
            directional=int(cfg.track_forgetting == "directional"),
            detect=int(det is not None), vsc=int(bool(bs.vsc_mask[m - 1])),
            extended=int(cfg.extended), obs_model_comm=int(cfg.observer_model_while_commissioning),
            has_bounds=int(mdl.has_bounds), n_holdoff=getattr(ctrl, "n_holdoff", 0),
            n_restart=getattr(ctrl, "n_restart", 0),
            f_identified=int(mdl.f_net is not None), g_identified=int(mdl.g_net is not None),
            has_active=int(act is not None), n_excitation=self.excitation.size,
            T=cfg.T, lam=ps.lam, p_min=ps.p_min, p_max=ps.p_max, track_lam=ps.track_lam,
            track_p_min=ps.track_p_min, track_p_max=ps.track_p_max,
            threshold=det.threshold if det else 0.0, floor=det.floor if det else 0.0,
            a_det=det.a if det else 0.0, ref_gain=ctrl.reference.gain,
            mu=bs.gains.mu[m - 1], Gamma=bs.gains.Gamma[m - 1], sigma=bs.gains.sigma[m - 1],
            K_min=bs.gains.K_min, K_max=bs.gains.K_max, g_min=bs.gains.g_min,
            sigma_gain=ctrl.sigma_gain, u_max=cfg.u_max,
            f_known=0.0 if isinstance(f, Identified) else f.value,
            g_known=0.0 if isinstance(g, Identified) else g.value,
            Phi_y=svf_y.Phi if svf_y else z((N, N)), G0_y=svf_y.G0 if svf_y else z(N),
            G1_y=svf_y.G1 if svf_y else z(N), Phi_u=svf_u.Phi if svf_u else z((N, N)),
            G0_u=svf_u.G0 if svf_u else z(N), C=ctrl.C if ctrl.C is not None else z((N, N + 1)),
            lower=mdl.lower if mdl.has_bounds else [], upper=mdl.upper if mdl.has_bounds else [],
            ref_a=ctrl.reference.a, ref_Phi=ctrl.reference.Phi, ref_Gam=ctrl.reference.Gam,
            form_z=bs.form_z, form_xd=bs.form_xd, form_num=bs.form_num, w_const=bs.const_w,
            theta_prior=ctrl.theta_prior[0], active=np.asarray(act if act is not None else [],
                                                               dtype=np.int32),
            excitation=self.excitation.ctypes.data if self.excitation.size else None))
        self.km = km
        self._exact = km.exact            # an exact model: its told parameters synced per step
        self._profile = None
        self._prof_addr, self._n_prof = None, 0
        # The call's arguments, prepared once: the entry point without ctypes argtypes (each
        # argument converted by ctypes' C code, no from_param call per argument), the pointers
        # as c_void_p objects (a bare int would be passed as a C int), y and r in two c_double
        # objects set per call; the scalars in an array('d') written with one pack_into.
        self.sc = array("d", bytes(8 * len(SCALARS)))   # in the order of SCALARS (checked)
        self._pack = struct.Struct(f"{len(SCALARS)}d").pack_into
        self._fn = lib.lib["nfbc_step"]           # a new function object: no argtypes
        self._fn.restype = ctypes.c_int32
        self._y, self._r = ctypes.c_double(), ctypes.c_double()
        self._m = ctypes.c_void_p(km.address)
        self._c = ctypes.c_void_p(ctypes.addressof(self.consts))
        self._sc = ctypes.c_void_p(self.sc.buffer_info()[0])
        self._n_sc = ctypes.c_int32(len(SCALARS))
        self._prof = (None, ctypes.c_int32(0))
        n_act = mdl.n_params if act is None else len(act)
        self._p_dims = (mdl.n_params, n_act)   # the covariance of either phase
        self._sizes = (ctrl.observer.n, mdl.n_params, None, N, N, cfg.ref_order, m * ctrl.n_w,
                       m + 1, 1 + 4 * m, m)
        self._cached = None
        self._state = None
        self._t_addr = None

    def profile(self, on: bool = True) -> None:
        """Start (reset) or stop timing the parts of every completed step (:meth:`timings`)."""
        self._profile = np.zeros(len(PROFILE_PARTS) + 1) if on else None
        self._prof_addr = None if self._profile is None else self._profile.ctypes.data
        self._n_prof = 0 if self._profile is None else self._profile.size
        self._prof = (None if self._prof_addr is None else ctypes.c_void_p(self._prof_addr),
                      ctypes.c_int32(self._n_prof))

    def timings(self) -> dict[str, float]:
        """Mean time per completed step of each part since :meth:`profile` [us]."""
        if self._profile is None or self._profile[-1] == 0:
            return {}
        n = self._profile[-1]
        return {part: float(t / n) for part, t in zip(PROFILE_PARTS, self._profile[:-1])}

    @staticmethod
    def applies(ctrl) -> bool:
        """Configurations the one-call step covers, within the kernel's capacities (others run
        the numpy path every sample)."""
        cfg, bs = ctrl.config, ctrl.backstepping
        if ctrl.kernel is None:
            return False
        cap = ctrl.kernel.lib.capacity
        act = ctrl.active[0] if ctrl.active else None
        return ((ctrl.exact is None or ctrl.kernel.exact is not None) and bs.analytic
                and bs.const_w is not None and (ctrl.C is not None or not cfg.identify)
                and len(ctrl.models) == 1 and 1 <= ctrl.models[0].n_params <= cap["MAXP"]
                and (act is None or 1 <= len(act) <= ctrl.models[0].n_params)
                and ctrl.observer.n <= cap["MAXN"] and ctrl.m + 1 <= cap["MAXN"]
                and 1 <= cfg.ref_order <= cap["MAXN"] and 1 <= ctrl.n_w <= cap["MAXN"]
                and 0 <= ctrl.n_excite <= ctrl.n_comm)

    def _arrays(self, state):
        return (state.xe, state.theta[0], state.P[0], state.wy, state.wu, state.wr, state.K,
                state.mem, state.diag, state.xi)

    def step(self, state, y: float, r: float) -> float | None:
        """``u_k`` with ``state`` advanced in place, or None (declined; ``state`` untouched)."""
        c = self._cached
        if (c is None or state.xe is not c[0] or state.theta[0] is not c[1] or state.P[0] is not c[2]
                or state.wy is not c[3] or state.wu is not c[4] or state.wr is not c[5]
                or state.K is not c[6] or state.mem is not c[7] or state.diag is not c[8]
                or state.xi is not c[9]):
            arrs = self._arrays(state)
            if not (all(isinstance(a, np.ndarray) for a in arrs)
                    and all(_ready(a, a.size if n is None else n)
                            for a, n in zip(arrs, self._sizes))
                    and arrs[2].ndim == 2 and arrs[2].shape[0] == arrs[2].shape[1]
                    and arrs[2].shape[0] in self._p_dims):
                return None                   # not a state of this controller: the numpy path says so
            table = self.km.lib.State()
            _fill(table, {**{name: a.ctypes.data for name, a in zip(_STATE, arrs)},
                          **{f"n_{name}": a.size for name, a in zip(_STATE, arrs)}})
            self._cached, self._state = arrs, table
            self._t_addr = ctypes.c_void_p(ctypes.addressof(table))
            self._pd = arrs[2].shape[0]
        adaptive = self.adaptive is not None and state.phase == 0 and 0 < state.k < self.n_comm
        if adaptive:                           # its errors first (they depend on comm, k, y only)
            self.adaptive(state.comm.copy(), state.k, y)
        if self._exact is not None and self._exact.kernel_plant is not self.km._told:
            self.km.sync()
        sc = self.sc
        self._pack(sc, 0, state.k, state.y_prev, state.u, state.id_level, state.id_quiet,
                   state.k_change, state.phase, self._pd)
        self._y.value, self._r.value = y, r
        prof = self._prof
        if self._fn(self._m, self._c, self._t_addr, self._sc, self._n_sc, self._y, self._r,
                    prof[0], prof[1]):
            return None
        u = sc[2]
        if state.phase == 1 and self.a_filter > 0.0:
            u = self.a_filter * state.u + (1.0 - self.a_filter) * u   # output filter (noise.py)
        if adaptive:                           # the excitation, from the observer's new estimate
            u = self.adaptive(state.comm, state.k, y, float(state.xe[1]))
            if math.isfinite(self.u_max):
                u = min(max(u, -self.u_max), self.u_max)
        state.id_level, state.id_quiet = sc[3], int(sc[4])
        state.u, state.y_prev, state.y_raw = u, y, y
        state.missing = state.frozen = 0
        state.sensor_ok = 1.0
        state.k += 1
        return u
