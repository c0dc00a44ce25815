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
"""
from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np

from .. import native
from .structure import Identified

__all__ = ["load", "KernelModel", "FastStep", "compile_kernel"]

_SRC = Path(__file__).with_name("_kernel.c")
_PREBUILT = Path(__file__).with_name("_kernel.so")
_lib = None
_tried = False


def compile_kernel(out: Path) -> Path:
    """Compile ``_kernel.c`` into the shared library ``out`` (raises on failure; see
    :func:`fmu_src.native.compile_to`)."""
    return native.compile_to(_SRC, out)


def load():
    """The kernel library, or None (disabled with ``NFBC_KERNEL=0``, no compiler, or not loadable;
    :func:`fmu_src.native.load`)."""
    global _lib, _tried
    if not _tried:
        _tried = True
        lib = native.load(_SRC, _PREBUILT)
        try:
            _lib = None if lib is None else _bind(lib)
        except AttributeError:        # a stale library without the current entry points
            _lib = None
    return _lib


def _bind(lib):
    P = ctypes.c_void_p
    D, I = ctypes.c_double, ctypes.c_int
    lib.nfbc_observer_advance.argtypes = [P, P, P, P, P, P, P, D, D, D, D, I, I]
    lib.nfbc_observer_advance.restype = I
    lib.nfbc_model_advance.argtypes = [P, P, P, P, P, P, P, D, D, I]
    lib.nfbc_model_advance.restype = I
    lib.nfbc_model_last.argtypes = [P, P, P, P, P, P, P, P]
    lib.nfbc_model_last.restype = I
    lib.nfbc_clip_eigenvalues.argtypes = [P, I, D, D]
    lib.nfbc_clip_eigenvalues.restype = I
    lib.nfbc_step.argtypes = [P, P, P, D, D]
    lib.nfbc_step.restype = I
    return lib


def _pack_anfis(net) -> tuple[np.ndarray, np.ndarray]:
    spec = net.spec
    P = len(spec.premises)
    ints = [P, net.n_rules, spec.order, spec.n_consequent]
    ints += [m.signal - 1 for m in spec.premises]
    ints += [m.size for m in spec.premises]
    ints += [int(v) for v in net._combos.ravel()]
    if spec.order == 1:
        ints += [s - 1 for s in spec.consequent_signals]
    dbl = [spec.output_scale]
    for m in spec.premises:
        for c, a, b in zip(m.centers, m.widths, m.exponents):
            dbl += [c, a, b]
    if spec.order == 1:
        dbl += list(spec.scales)
    return np.array(ints, dtype=np.intc), np.array(dbl, dtype=float)


def _fits(net) -> bool:
    """Whether a network fits the kernel's fixed buffers (MAXR, MAXN in _kernel.c)."""
    spec = net.spec
    return (net.n_rules <= 256 and spec.n_consequent <= 16 and len(spec.premises) <= 16
            and sum(m.size for m in spec.premises) <= 256)


class KernelModel:
    """Descriptor of a chain structure for the kernel, built once per controller.

    Parameters
    ----------
    structure : PlantStructure
        Must be a known chain with only equation m identified (:meth:`applies`).
    model : EquationModel
        The identified last equation.
    gains : ndarray, shape (n,)
        Observer gains ``eps^(-1) L`` (and the sigma gain).
    jac_inv : ndarray, shape (m, m)
    """

    def __init__(self, lib, structure, model, gains, jac_inv):
        m = structure.m
        self.lib = lib
        f, g = structure.f[m - 1], structure.g[m - 1]
        head = [m, len(gains), float(model.f_net is not None), float(model.g_net is not None),
                0.0 if isinstance(f, Identified) else f.value,
                0.0 if isinstance(g, Identified) else g.value,
                g.lower if isinstance(g, Identified) else -np.inf,
                g.upper if isinstance(g, Identified) else np.inf]
        chain_f = [structure.f[i].value for i in range(m - 1)]
        chain_g = [structure.g[i].value for i in range(m - 1)]
        self.dv = np.array(head + chain_f + chain_g + list(gains) + list(np.ravel(jac_inv)), float)
        empty_i, empty_d = np.zeros(1, np.intc), np.zeros(1)
        self.fi, self.fd = _pack_anfis(model.f_net) if model.f_net is not None else (empty_i, empty_d)
        self.gi, self.gd = _pack_anfis(model.g_net) if model.g_net is not None else (empty_i, empty_d)
        self._ptrs = (self.dv.ctypes.data, self.fi.ctypes.data, self.fd.ctypes.data,
                      self.gi.ctypes.data, self.gd.ctypes.data)
        self._fg = np.zeros(2)

    @staticmethod
    def applies(structure, models) -> bool:
        """True for a known chain whose only identified equation is the last one."""
        return (structure.is_known_chain() and len(models) == 1 and models[0].i == structure.m
                and structure.m <= 15
                and all(_fits(net) for net in (models[0].f_net, models[0].g_net) if net is not None))

    def observer_advance(self, theta: np.ndarray, xe: np.ndarray, y_prev: float, y_now: float,
                         u: float, T: float, nsub: int, open_loop: bool = False) -> int:
        """Integrate the observer state ``xe`` in place (``open_loop``: no output injection);
        0 ok, 1 undefined model, 2 non-finite."""
        return self.lib.nfbc_observer_advance(*self._ptrs, theta.ctypes.data, xe.ctypes.data,
                                              y_prev, y_now, u, T, nsub, int(open_loop))

    def model_advance(self, theta: np.ndarray, xi: np.ndarray, u: float, T: float, nsub: int) -> int:
        return self.lib.nfbc_model_advance(*self._ptrs, theta.ctypes.data, xi.ctypes.data, u, T, nsub)

    def last(self, theta: np.ndarray, x: np.ndarray) -> tuple[float, float]:
        """``(f_hat_m(x), g_hat_m(x))`` (g clipped to its bounds)."""
        self.lib.nfbc_model_last(*self._ptrs, theta.ctypes.data, x.ctypes.data, self._fg.ctypes.data)
        return float(self._fg[0]), float(self._fg[1])


# ---- the whole step ---------------------------------------------------------------------------
# Layouts shared with _kernel.c (enums there, same order).
_INTS = ("m", "n", "nsub", "n_comm", "n_excite", "n_params", "nf", "n_act", "n_ref", "n_w",
         "identify", "filter", "adapt_tracking", "normalize", "directional", "detect", "vsc",
         "extended", "obs_model_comm", "has_bounds", "n_holdoff", "n_restart", "f_identified",
         "g_identified", "has_active")
_DOUBLES = ("T", "lam", "p_min", "p_max", "track_lam", "track_p_min", "track_p_max",
            "threshold", "floor", "a_det", "ref_gain", "mu", "Gamma", "sigma", "K_min", "K_max",
            "g_min", "sigma_gain", "u_max", "f_known", "g_known")
_ARRAYS = ("Phi_y", "G0_y", "G1_y", "Phi_u", "G0_u", "C", "lower", "upper", "ref_a", "ref_Phi",
           "ref_Gam", "form_z", "form_xd", "form_num", "w_const", "theta_prior", "excitation")
_SCALARS = ("k", "y_prev", "u", "id_level", "id_quiet", "k_change", "phase", "p_dim")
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
    fault, any numerical failure); :meth:`Controller.step` then takes its numpy path, which is
    the reference (tests/core/test_kernel.py: the two paths agree to 1e-12 rad over the paper
    scenarios).

    Parameters
    ----------
    ctrl : Controller
        The controller whose derived constants are packed (once).
    """

    def __init__(self, ctrl, km: "KernelModel"):
        cfg, m = ctrl.config, ctrl.m
        mdl, act = ctrl.models[0], ctrl.active[0]
        bs = ctrl.backstepping
        s = cfg.structure
        f, g = s.f[m - 1], s.g[m - 1]
        ints = dict(
            m=m, n=ctrl.observer.n, nsub=cfg.observer_substeps, n_comm=ctrl.n_comm,
            n_excite=ctrl.n_excite, n_params=mdl.n_params, nf=mdl.nf,
            n_act=mdl.n_params if act is None else len(act), n_ref=cfg.ref_order,
            n_w=ctrl.n_w, identify=int(cfg.identify), filter=int(ctrl.C is not None),
            adapt_tracking=int(cfg.track_adapt != "none"), normalize=int(cfg.rls_normalize),
            directional=int(cfg.track_forgetting == "directional"),
            detect=int(ctrl.detector is not None), vsc=int(bool(bs.vsc_mask[m - 1])),
            extended=int(cfg.extended), obs_model_comm=int(cfg.observer_model_while_commissioning),
            has_bounds=int(mdl.has_bounds), n_holdoff=getattr(ctrl, "n_holdoff", 0),
            n_restart=getattr(ctrl, "n_restart", 0),
            f_identified=int(mdl.f_net is not None), g_identified=int(mdl.g_net is not None),
            has_active=int(act is not None))
        det = ctrl.detector
        dbl = dict(
            T=cfg.T, lam=cfg.lam, p_min=cfg.p_min, p_max=cfg.p_max, track_lam=cfg.track_lam,
            track_p_min=cfg.track_p_min, track_p_max=cfg.track_p_max,
            threshold=det.threshold if det else 0.0, floor=det.floor if det else 0.0,
            a_det=det.a if det else 0.0, ref_gain=ctrl.reference.gain,
            mu=bs.gains.mu[m - 1], Gamma=bs.gains.Gamma[m - 1], sigma=bs.gains.sigma[m - 1],
            K_min=bs.gains.K_min, K_max=bs.gains.K_max, g_min=bs.gains.g_min,
            sigma_gain=ctrl.sigma_gain, u_max=cfg.u_max,
            f_known=0.0 if isinstance(f, Identified) else f.value,
            g_known=0.0 if isinstance(g, Identified) else g.value)
        N = m + 1
        svf_y, svf_u = (ctrl.svf_y, ctrl.svf_u) if ctrl.C is not None else (None, None)
        z = np.zeros
        # adaptive commissioning: the excitation depends on y; step() sets it (self.adaptive)
        self.adaptive = ctrl.adaptive
        self.u_max, self.n_comm = cfg.u_max, ctrl.n_comm
        lvl = next((j for j, k in enumerate(getattr(ctrl, "kernels", [km])) if k is km), 0)
        self.a_filter = ctrl.levels[lvl][1] if hasattr(ctrl, "levels") else 0.0
        exc = (np.zeros(ctrl.n_excite) if ctrl.adaptive is not None else
               np.array([ctrl.excitation(k * cfg.T) for k in range(ctrl.n_excite)], float))
        arrays = dict(
            Phi_y=svf_y.Phi if svf_y else z((N, N)), G0_y=svf_y.G0 if svf_y else z(N),
            G1_y=svf_y.G1 if svf_y else z(N), Phi_u=svf_u.Phi if svf_u else z((N, N)),
            G0_u=svf_u.G0 if svf_u else z(N), C=ctrl.C if ctrl.C is not None else z((N, N + 1)),
            lower=mdl.lower, upper=mdl.upper, ref_a=ctrl.reference.a, ref_Phi=ctrl.reference.Phi,
            ref_Gam=ctrl.reference.Gam, form_z=bs.form_z, form_xd=bs.form_xd,
            form_num=bs.form_num, w_const=bs.const_w, theta_prior=ctrl.theta_prior[0],
            excitation=exc)
        sd = [float(dbl[k]) for k in _DOUBLES]
        offsets = []
        for name in _ARRAYS:
            offsets.append(len(sd))
            sd.extend(np.ravel(np.asarray(arrays[name], float)).tolist())
        si = [int(ints[k]) for k in _INTS] + offsets
        si += [int(i) for i in (act if act is not None else [])]
        self.si = np.array(si, dtype=np.intc)
        self.sd = np.array(sd, dtype=float)
        self.km = km
        self.consts = np.array([km.dv.ctypes.data, km.fi.ctypes.data, km.fd.ctypes.data,
                                km.gi.ctypes.data, km.gd.ctypes.data, self.si.ctypes.data,
                                self.sd.ctypes.data, 0], dtype=np.uintp)
        self._profile = None
        self.sc = np.zeros(len(_SCALARS))
        self._fn = km.lib.nfbc_step
        self._c, self._sc = self.consts.ctypes.data, self.sc.ctypes.data
        self._p_dims = (ints["n_params"], ints["n_act"])   # the covariance of either phase
        self._sizes = (ints["n"], ints["n_params"], None, N, N, cfg.ref_order, m * ctrl.n_w, m + 1,
                       1 + 4 * m, m)
        self._cached = None
        self._table = None
        self._t_addr = 0

    def profile(self, on: bool = True) -> None:
        """Start (reset) or stop timing the parts of every completed step (:meth:`timings`)."""
        self._profile = np.zeros(len(PROFILE_PARTS) + 1) if on else None
        self.consts[7] = 0 if self._profile is None else self._profile.ctypes.data

    def timings(self) -> dict[str, float]:
        """Mean time per completed step of each part since :meth:`profile` [us]."""
        if self._profile is None or self._profile[-1] == 0:
            return {}
        n = self._profile[-1]
        return {part: float(t / n) for part, t in zip(PROFILE_PARTS, self._profile[:-1])}

    @staticmethod
    def applies(ctrl) -> bool:
        """Configurations the one-call step covers (others run the numpy path every sample)."""
        cfg, bs = ctrl.config, ctrl.backstepping
        return (ctrl.kernel is not None and ctrl.exact is None and bs.analytic
                and bs.const_w is not None and (ctrl.C is not None or not cfg.identify)
                and len(ctrl.models) == 1 and ctrl.models[0].n_params <= 64
                and ctrl.n_excite <= ctrl.n_comm)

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
            if not (all(isinstance(a, np.ndarray) and a.flags.c_contiguous
                        and a.dtype == np.float64 for a in arrs)
                    and all(a.size == n for a, n in zip(arrs, self._sizes) if n is not None)
                    and arrs[2].ndim == 2 and arrs[2].shape[0] == arrs[2].shape[1]
                    and arrs[2].shape[0] in self._p_dims):
                return None                   # not a state of this controller: the numpy path says so
            self._cached = arrs
            self._table = np.array([a.ctypes.data for a in arrs], dtype=np.uintp)
            self._t_addr = self._table.ctypes.data
            self._pd = arrs[2].shape[0]
        adaptive = self.adaptive is not None and state.phase == 0 and 0 < state.k < self.n_comm
        if adaptive:                           # its errors first (they depend on comm, k, y only)
            self.adaptive(state.comm.copy(), state.k, y)
        sc = self.sc
        sc[0], sc[1], sc[2], sc[3] = state.k, state.y_prev, state.u, state.id_level
        sc[4], sc[5], sc[6], sc[7] = state.id_quiet, state.k_change, state.phase, self._pd
        if self._fn(self._c, self._t_addr, self._sc, y, r):
            return None
        u = float(sc[2])
        if state.phase == 1 and self.a_filter > 0.0:
            u = self.a_filter * state.u + (1.0 - self.a_filter) * u   # output filter (noise.py)
        if adaptive:                           # the excitation, from the observer's new estimate
            u = self.adaptive(state.comm, state.k, y, float(state.xe[1]))
            if math.isfinite(self.u_max):
                u = min(max(u, -self.u_max), self.u_max)
        state.id_level, state.id_quiet = float(sc[3]), int(sc[4])
        state.u, state.y_prev, state.y_raw = u, y, y
        state.missing = state.frozen = 0
        state.sensor_ok = 1.0
        state.k += 1
        return u
