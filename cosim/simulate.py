"""In-process closed loop: the plant model and the controller core in one process, no FMI.

The reference implementation the FMU co-simulation must reproduce. Sampled data with zero
computational delay: at ``t_k`` the controller takes ``y(t_k)`` and returns ``u_k``, which the plant
holds over ``[t_k, t_(k+1)]``. Time 0 is the start of tracking; a commissioning phase runs at negative
times, and the plant starts there from its initial state.

A run that fails (non-finite values, divergence) keeps every sample computed before the failure and
says where and why in ``status`` and ``message``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from fmu_src.core.config_file import default_config
from fmu_src.core.configs import ControllerConfig, paper_config
from fmu_src.core.errors import ControllerError
from fmu_src.core.stack import Controller
from plant_model import dc_motor_arm as dc
from plant_model import flexible_joint as fj
from plant_model.normal_form import exact_model
from plant_model.stepping import substeps_for

__all__ = ["Scenario", "SCENARIOS", "PLANTS", "simulate", "write_run"]

# plant name -> (parameter class, step function, exact normal-form model factory, number of states,
# RK4 sub-steps per 0.01 s as the plant FMU's default)
PLANTS = {
    "flexible_joint": (fj.FlexibleJointParams, fj.step, exact_model, 4, 20),
    "dc_motor_arm": (dc.DcMotorArmParams, dc.step, dc.exact_model, 3, 10),
}


@dataclass(frozen=True)
class Scenario:
    """A closed-loop experiment on the flexible joint.

    Parameters
    ----------
    name : str
    stop_time : float  [s]  end of tracking
    events : tuple of (float, dict)
        ``(t, {plant parameter: value})`` applied before the step at ``t`` (e.g. payload changes).
    plant : dict
        Plant parameters different from the defaults (Table 1 for the flexible joint).
    x0 : tuple  initial plant state (None: 0.01 for every state, as in the paper)
    plant_model : str  a key of :data:`PLANTS`
    noise_std : float  [rad]  white measurement noise on y (0: none)
    quantization : int  counts per revolution of an encoder on y, after the noise (0: none)
    sensor_faults : tuple of cosim.scenarios.faults.SensorFault
        Applied after noise and quantization, in order (freeze, dropouts ...; their
        connection is ignored).
    seed : int
    divergence : float  [rad]  |y| beyond which the run is declared diverged
    """

    name: str
    stop_time: float
    events: tuple = ()
    plant: dict = field(default_factory=dict)
    x0: tuple | None = None
    noise_std: float = 0.0
    quantization: int = 0
    sensor_faults: tuple = ()
    seed: int = 0
    divergence: float = 20.0
    plant_model: str = "flexible_joint"


SCENARIOS = {
    "a": Scenario("paper-payload", 40.0, events=((15.0, {"m_p": 4.0}), (25.0, {"m_p": 1.0}))),
    "b": Scenario("paper-100s", 100.0),
    "dc": Scenario("dc-motor-arm", 40.0, events=((15.0, {"m": 0.1}), (25.0, {"m": 0.05})),
                   plant_model="dc_motor_arm"),
}


def simulate(scenario: Scenario | str, config: ControllerConfig | str = "default", *,
             exact: bool = False, stop_time: float | None = None, use_kernel: bool = True) -> dict:
    """Run the closed loop and return every signal.

    Parameters
    ----------
    scenario : Scenario or "a" / "b" (the paper's Fig. 4 and Figs. 5-8 experiments)
    config : ControllerConfig or "default" / "paper"
    exact : bool
        Give the observer and controller the true plant functions (exact-model baseline).
    stop_time : float, optional
        Override the scenario's stop time.
    use_kernel : bool
        Let the controller use its compiled kernel where available (False: numpy path).

    Returns
    -------
    dict
        ``t`` (N,), ``y``, ``y_d``, ``u``, ``m_p``, ``x`` (N, 4), ``x_hat`` (N, m), ``z`` (N, m),
        ``x_d`` (N, m-1: x_2d..x_md), ``f_hat``/``g_hat`` per identified function, ``sigma_hat``,
        ``phase``, plus ``status`` ("ok" | "failed"), ``message``, ``wall_time``.
    """
    if isinstance(scenario, str):
        scenario = SCENARIOS[scenario]
    if isinstance(config, str):
        config = {"default": default_config, "paper": paper_config}[config]()
    stop = scenario.stop_time if stop_time is None else stop_time
    params_cls, plant_step, exact_factory, n_x, per_10ms = PLANTS[scenario.plant_model]
    p = params_cls().with_(**scenario.plant)
    plant_now = [p]                  # the exact-model baseline knows the current plant

    def exact_now(zeta):
        return exact_factory(plant_now[0])(zeta)
    exact_now.kernel_plant = exact_factory(p).kernel_plant   # the compiled kernel runs it too
    ctrl = Controller(config, model=exact_now if exact else None, use_kernel=use_kernel)
    state = ctrl.initial_state()
    T = config.T
    substeps = substeps_for(T, per_10ms)     # as the plant FMU integrates a step of T
    n_comm = config.n_commissioning
    n = n_comm + int(round(stop / T)) + 1
    m = ctrl.m
    rng = np.random.default_rng(scenario.seed)
    q_step = 2.0 * math.pi / scenario.quantization if scenario.quantization else 0.0
    from cosim.engine.faults import FaultState
    fault_states = [FaultState(f, T) for f in scenario.sensor_faults]
    events = sorted(scenario.events, key=lambda e: e[0])
    ev_idx = 0
    x = np.full(n_x, 0.01) if scenario.x0 is None else np.array(scenario.x0, dtype=float)
    rec = {name: np.full(n, np.nan) for name in ("t", "y", "y_d", "u", "m_p", "phase")}
    rec["x"] = np.full((n, n_x), np.nan)
    rec["x_hat"] = np.full((n, m), np.nan)
    rec["z"] = np.full((n, m), np.nan)
    rec["x_d"] = np.full((n, m - 1), np.nan)
    ident = [f"{kind}_hat[{i}]" for kind, i in config.structure.identified()]
    for name in ident + ["sigma_hat", "y_i"]:
        rec[name] = np.full(n, np.nan)
    status, message = "ok", ""
    t0 = time.perf_counter()
    k = 0
    for k in range(n):
        t = (k - n_comm) * T
        while ev_idx < len(events) and t >= events[ev_idx][0] - 1e-9:
            p = p.with_(**events[ev_idx][1])
            plant_now[0] = p
            exact_now.kernel_plant = exact_factory(p).kernel_plant
            ev_idx += 1
        y = x[0] + (scenario.noise_std * rng.standard_normal() if scenario.noise_std else 0.0)
        if scenario.quantization:
            y = q_step * math.floor(y / q_step + 0.5)
        for fs in fault_states:
            y = fs.apply(y, t)
        try:
            u = ctrl.step(state, y)
        except ControllerError as exc:
            status, message = "failed", f"controller at t={t:.2f} s: {exc}"
            break
        out = ctrl.outputs(state)
        rec["t"][k], rec["y"][k], rec["u"][k] = t, x[0], u
        rec["m_p"][k] = getattr(p, "m_p", np.nan)
        rec["y_d"][k], rec["phase"][k] = out["y_d"], out["phase"]
        rec["x"][k] = x
        for i in range(m):
            rec["x_hat"][k, i] = out[f"x_hat[{i + 1}]"]
            rec["z"][k, i] = out[f"z[{i + 1}]"]
            if i >= 1:
                rec["x_d"][k, i - 1] = out[f"x_d[{i + 1}]"]
        for name in ident:
            rec[name][k] = out[name]
        rec["sigma_hat"][k] = out.get("sigma_hat", np.nan)
        rec["y_i"][k] = out["y_i"] if out["phase"] == 1 else np.nan
        if abs(x[0]) > scenario.divergence:
            status, message = "failed", f"diverged at t={t:.2f} s: |y|={abs(x[0]):.3g} rad"
            k += 1
            break
        if k == n - 1:
            k += 1
            break
        try:
            x = plant_step(x, u, T, p, substeps)
        except ValueError as exc:
            status, message = "failed", f"plant at t={t:.2f} s: {exc}"
            k += 1
            break
    result = {name: arr[:k] for name, arr in rec.items()}
    result.update(status=status, message=message, wall_time=time.perf_counter() - t0,
                  scenario=scenario.name, config=config.name, exact=exact)
    return result


def write_run(result: dict, out_dir, events=()) -> dict:
    """Write an in-process result as a run directory (``result.csv``, ``summary.json``).

    The columns and metrics are those of a co-simulation run (:mod:`cosim.engine.recorder`,
    :mod:`cosim.engine.metrics`), so figures and comparisons treat both alike.
    """
    from pathlib import Path

    from cosim.engine import metrics
    from cosim.engine.recorder import CsvRecorder, write_summary

    out_dir = Path(out_dir)
    cols, arrays = [], []
    for name in ("y", "y_d", "u"):
        cols.append(name)
        arrays.append(result[name])
    if np.any(np.isfinite(result["m_p"])):
        cols.append("m_p")
        arrays.append(result["m_p"])
    for base, arr, first in (("x", result["x"], 1), ("x_hat", result["x_hat"], 1),
                             ("z", result["z"], 1), ("x_d", result["x_d"], 2)):
        for j in range(arr.shape[1]):
            cols.append(f"{base}[{j + first}]")
            arrays.append(arr[:, j])
    for name in sorted(k for k in result if k.endswith("]") and "_hat[" in k):
        cols.append(name)
        arrays.append(result[name])
    for name in ("sigma_hat", "y_i", "phase"):
        cols.append(name)
        arrays.append(result[name])
    data = np.column_stack(arrays) if len(result["t"]) else np.zeros((0, len(cols)))
    with CsvRecorder(out_dir, cols) as rec:
        for t, row in zip(result["t"], data):
            rec.write_row(t, row)
    e = result["y"] - result["y_d"]
    summary = metrics.tracking_metrics(result["t"], e, result["u"], [ev[0] for ev in events],
                                       t_from=0.0)
    summary.update(status=result["status"], message=result["message"], engine="in-process",
                   scenario=result["scenario"], config=result["config"],
                   wall_time_s=result["wall_time"])
    write_summary(out_dir, summary)
    return summary
