"""The controller's state: everything that evolves, as data (explicit, copyable, serialisable).

The fields are declared once, in :class:`ControllerState`; copying and the byte codec walk them
(``dataclasses.fields``) by the kind their annotation declares: ``int`` and ``float`` scalars,
``np.ndarray`` arrays, and ``list`` of arrays (one per identified equation). A field added to the
class is copied and serialised without another edit.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass, field, fields

import numpy as np

from .excitation import AdaptiveExcitation

__all__ = ["ControllerState", "PHASE_COMMISSIONING", "PHASE_TRACKING", "assign"]

PHASE_COMMISSIONING, PHASE_TRACKING = 0, 1


@dataclass
class ControllerState:
    """Everything that evolves in the controller (explicit, copyable, serialisable).

    Attributes
    ----------
    k : int                 samples taken so far
    xe : ndarray (n,)       observer state x_hat (and sigma_hat when extended)
    theta : list of ndarray consequents Theta_i, one per identified equation
    P : list of ndarray     RLS covariances (of the adapting subset; during a restart after a
                            detected change also of the filter-transient terms)
    wy, wu : ndarray        state-variable filter states of y and u
    wr : ndarray            reference filter state
    K : ndarray (m, n_w)    adaptive VSC bounds K_hat_i
    mem : ndarray (m+1,)    previous virtual controls x_1d..x_md and u
    cf : ndarray (m, 2)     command-filter states
    y_prev, u : float       last measurement and the control being held
    phase : int             0 commissioning, 1 tracking
    diag : ndarray          last y_d, z, x_d, f_hat, g_hat (for outputs)
    xi : ndarray (m,)       state of the identified system (4) run in parallel from t = 0,
                            driven by u alone (its output y_i = xi_1 shows what the model learned)
    theta_ref : list        consequents at the start of tracking (restart point after a change)
    id_level : float        running mean square of the normalised prediction error (NaN: none yet)
    k_change : int          sample of the last detected plant change (-1: none)
    nu : ndarray (m+1,)     coefficients of the filter-transient terms during a restart
    nu_scale : float        regressor norm at the last detected change (scales those terms)
    missing : int           consecutive missing samples (NaN measurements) bridged so far
    frozen : int            consecutive samples with y exactly equal to the previous one
    freeze_yd : float       y_d when y froze (a frozen y while y_d moves: stuck sensor)
    sensor_ok : float       1 when the last sample was a plausible measurement, else 0
    id_quiet : int          samples left without identification after a sensor fault
    y_raw : float           the last measurement as received (a stuck sensor repeats it)
    comm : ndarray          adaptive commissioning state (excitation.AdaptiveExcitation, C_*)
    level : int             smoothing level while tracking (noise.LEVELS: observer bandwidth,
                            output filter), chosen from the noise measured while commissioning
    hist : ndarray (h, n+1) ring of [x_hat before the sample, u held into it] of the last h
                            repeated samples (a stuck sensor is undone back to its first one)
    """

    k: int
    xe: np.ndarray
    theta: list
    P: list
    wy: np.ndarray
    wu: np.ndarray
    wr: np.ndarray
    K: np.ndarray
    mem: np.ndarray
    cf: np.ndarray
    y_prev: float
    u: float
    phase: int
    diag: np.ndarray
    xi: np.ndarray
    theta_ref: list
    id_level: float
    k_change: int
    nu: np.ndarray
    nu_scale: float
    missing: int = 0
    frozen: int = 0
    freeze_yd: float = 0.0
    sensor_ok: float = 1.0
    id_quiet: int = 0
    y_raw: float = math.nan
    comm: np.ndarray = field(default_factory=AdaptiveExcitation.initial)
    hist: np.ndarray = field(default_factory=lambda: np.zeros((1, 1)))
    level: int = 0

    def copy(self) -> "ControllerState":
        """An independent copy (arrays copied, scalars shared)."""
        return ControllerState(**{f.name: _COPY[f.type](getattr(self, f.name)) for f in fields(self)})

    def to_bytes(self) -> bytes:
        """Serialise (numpy ``.npz``, no pickle): one entry per scalar or array field, and per
        list field its length ``<name>.n`` and one entry ``<name>.<i>`` per element."""
        arrays = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "list":
                arrays[f"{f.name}.n"] = np.array(len(value))
                for i, a in enumerate(value):
                    arrays[f"{f.name}.{i}"] = a
            else:
                arrays[f.name] = np.asarray(value)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "ControllerState":
        """The state :meth:`to_bytes` wrote (ValueError for anything else)."""
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
            values = {}
            for f in fields(cls):
                if f.type == "list":
                    values[f.name] = [z[f"{f.name}.{i}"].copy() for i in range(int(z[f"{f.name}.n"]))]
                else:
                    values[f.name] = _READ[f.type](z[f.name])
            return cls(**values)
        except (ValueError, KeyError, OSError, TypeError) as exc:
            raise ValueError(f"not a serialised controller state: {exc}") from None


# what each declared kind of field (its annotation) is copied and read back with
_COPY = {"int": lambda v: v, "float": lambda v: v, "np.ndarray": np.copy,
         "list": lambda v: [a.copy() for a in v]}
_READ = {"int": int, "float": float, "np.ndarray": np.copy}


def assign(dst: ControllerState, src: ControllerState) -> None:
    """Commit a successfully computed step (the state is untouched when a step fails)."""
    dst.__dict__.update(src.__dict__)


def _check_kinds() -> None:
    """Every field's annotation is a kind the copy and the codec know (checked at import)."""
    unknown = [f"{f.name}: {f.type}" for f in fields(ControllerState) if f.type not in _COPY]
    if unknown:
        raise TypeError(f"ControllerState fields of no known kind: {', '.join(unknown)}")


_check_kinds()
