"""Tuning of the PID baseline (fmu_src/core/pid.py) on the in-process closed loop.

The loop is that of :func:`cosim.simulate.simulate` (sampled data, zero computational delay, the
scenario's parameter events, commissioning time before tracking), with the PID in place of the
adaptive controller, run for a whole batch of gain candidates at once: the plant's RK4 and the PID
kernel :func:`fmu_src.core.pid.pid_step` work elementwise on arrays of candidates.

Objective: the RMS of ``e = y - y_d`` over tracking time ``[0, stop]``, among candidates that do
not diverge, whose chatter (RMS of ``u_k - u_(k-1)`` over the same window) stays below
``chatter_max``, and that settle: the RMS of ``e`` over the last 20 % of each half period of the
square wave (where ``y_d`` has come to rest: 8..10 s, 18..20 s, ... for the paper's 20 s period)
stays below ``settle_max``. Without that last condition the search ends at a lightly damped loop
that still rings at the end of the half periods (0.07 rad at 6 rad/s on the flexible joint), which
no one would commission. The output limit ``u_max`` and the anti-windup are part of the controller.

Search (seeded, deterministic): ``n_random`` log-uniform candidates in the box :data:`BOX`, then
``iterations`` rounds of the cross-entropy method (sample ``batch`` candidates from a normal
distribution in log-gain space fitted to the ``elite`` best so far). docs/baselines.md gives the
command, the result and its figures.

Usage::

    python -m cosim.pid_tuning --scenario a [--feedforward] [--seed 1]
    python -m cosim.pid_tuning --scenario a --check     # TUNED gains in the scalar loop
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from types import SimpleNamespace

import numpy as np

from fmu_src.core.config_file import default_config
from fmu_src.core.pid import TUNED, PidController, PidGains, pid_step
from fmu_src.core.reference import Reference
from fmu_src.core.rk4 import rk4_step
from plant_model import dc_motor_arm as dc
from plant_model import flexible_joint as fj

__all__ = ["BOX", "batch_plant_step", "evaluate_batch", "simulate_pid", "tune", "scenario_config"]

# log10 bounds of the search; ff bounds are linear. Units: those of u per rad (N.m or V).
BOX = {
    "Kp": (-1.0, 3.0), "Ki": (-2.0, 3.0), "Kd": (-3.0, 2.5), "Tf": (-2.0, 0.0),
    "Tt": (-1.5, 1.0),
}
FF_BOX = (-2.0, 2.0)
GAINS = ("Kp", "Ki", "Kd", "Tf", "Tt")


def scenario_config(key: str):
    """The controller configuration whose reference the scenario ``key`` tracks."""
    from cosim.simulate import SCENARIOS

    if SCENARIOS[key].plant_model == "dc_motor_arm":
        from fmu_src.core.config_file import load_config
        from fmu_src.core.config_file import DEFAULT_CONFIG_FILE

        return load_config(DEFAULT_CONFIG_FILE.parent / "dc_motor_arm.toml")
    return default_config()


_PLANTS = {"flexible_joint": fj, "dc_motor_arm": dc}


def batch_plant_step(plant: str, x, u, h: float, p, substeps: int):
    """Classical RK4 over ``h`` with ``u`` held, for a batch of states ``x`` of shape (n_x, N)."""
    derivatives = _PLANTS[plant].derivatives

    def f(x, u, p):
        return derivatives(x, u, p, sin=np.sin)
    dt = h / substeps
    for _ in range(substeps):
        x = rk4_step(lambda _c, x: f(x, u, p), x, dt)
    return x


def _setup(key: str, cfg, stop_time: float | None):
    from cosim.simulate import PLANTS, SCENARIOS

    sc = SCENARIOS[key]
    params_cls, plant_step, _, n_x, _ = PLANTS[sc.plant_model]
    stop = sc.stop_time if stop_time is None else stop_time
    n = cfg.n_commissioning + int(round(stop / cfg.T)) + 1
    return sc, params_cls().with_(**sc.plant), plant_step, n_x, n


def evaluate_batch(key: str, gains: dict[str, np.ndarray], u_max: float, cfg=None,
                   stop_time: float | None = None, substeps: int | None = None) -> dict:
    """Closed loops of scenario ``key`` for N candidates at once.

    gains : ``Kp, Ki, Kd, Tf, Tt`` arrays of shape (N,), ``ff`` of shape (4, N) (optional)

    Returns ``rms_e, max_abs_e, max_abs_u, chatter`` (shape (N,), over tracking time) and
    ``rms_e_settled`` (over the last 20 % of each half period of the square wave), NaN for a
    candidate that diverged (|y| > the scenario's divergence bound) or became non-finite.
    """
    cfg = cfg or scenario_config(key)
    sc, p, _, n_x, n = _setup(key, cfg, stop_time)
    substeps = substeps or (20 if sc.plant_model == "flexible_joint" else 10)
    N = len(gains["Kp"])
    g = SimpleNamespace(**{k: np.asarray(gains[k], dtype=float) for k in GAINS}, u_max=u_max)
    ff = np.asarray(gains.get("ff", np.zeros((4, N))), dtype=float)
    ref = Reference(cfg.ref_order, cfg.ref_pole, cfg.ref_gain, cfg.ref_amplitude, cfg.ref_period,
                    cfg.T, 3)
    wr = np.zeros(cfg.ref_order)
    x = np.full((n_x, N), 0.01)
    I, D = np.zeros(N), np.zeros(N)
    e_prev = None
    sq, mx, umx, dsq, ssq = (np.zeros(N) for _ in range(5))
    u_last, n_tr, n_settled = None, 0, 0
    half = int(round(cfg.ref_period / 2 / cfg.T))
    bad = np.zeros(N, dtype=bool)
    events = sorted(sc.events, key=lambda e: e[0])
    ev = 0
    with np.errstate(all="ignore"):
        for k in range(n):
            t = (k - cfg.n_commissioning) * cfg.T
            while ev < len(events) and t >= events[ev][0] - 1e-9:
                p = p.with_(**events[ev][1])
                ev += 1
            t_idx = k - cfg.n_commissioning
            if t_idx < 0:
                yd = np.zeros(4)
            else:
                r = ref.square(t_idx)
                yd = ref.derivatives(wr, r)[:4]
                ref.advance(wr, r)
            y = x[0]
            e = yd[0] - y
            u, I, D, _ = pid_step(g, cfg.T, I, D, e if e_prev is None else e_prev, e, yd @ ff)
            e_prev = e
            if t_idx >= 0:
                sq += e * e
                mx = np.maximum(mx, np.abs(e))
                umx = np.maximum(umx, np.abs(u))
                if u_last is not None:
                    dsq += (u - u_last) ** 2
                u_last = u
                n_tr += 1
                if t_idx % half >= 0.8 * half:
                    ssq += e * e
                    n_settled += 1
            bad |= ~np.isfinite(y) | (np.abs(y) > sc.divergence)
            if k < n - 1:
                x = batch_plant_step(sc.plant_model, x, u, cfg.T, p, substeps)
    out = {"rms_e": np.sqrt(sq / n_tr), "max_abs_e": mx, "max_abs_u": umx,
           "chatter": np.sqrt(dsq / max(n_tr - 1, 1)),
           "rms_e_settled": np.sqrt(ssq / max(n_settled, 1))}
    for v in out.values():
        v[bad | ~np.isfinite(v)] = np.nan
    return out


def _decode(z: np.ndarray, feedforward: bool) -> dict[str, np.ndarray]:
    """Search coordinates (log10 gains, then ff) of shape (d, N) -> gain arrays."""
    out = {name: 10.0 ** z[i] for i, name in enumerate(GAINS)}
    out["ff"] = z[len(GAINS):] if feedforward else np.zeros((4, z.shape[1]))
    return out


def tune(key: str = "a", *, feedforward: bool = False, u_max: float | None = None,
         chatter_max: float = 0.3, settle_max: float = 0.01, n_random: int = 1024, batch: int = 256, iterations: int = 20,
         elite: int = 24, seed: int = 1, start: dict | None = None, log=print) -> dict:
    """Search the PID gains for scenario ``key`` (see the module docstring); returns the best.

    start : optional gains (``Kp, Ki, Kd, Tf, Tt`` and ``ff``) to start the cross-entropy rounds
        from (normal distribution around them, 10 % of the box wide) instead of a random stage.
    """
    cfg = scenario_config(key)
    u_max = TUNED[cfg.name].u_max if u_max is None and cfg.name in TUNED else (u_max or math.inf)
    rng = np.random.default_rng(seed)
    lo = np.array([BOX[n][0] for n in GAINS] + ([FF_BOX[0]] * 4 if feedforward else []))
    hi = np.array([BOX[n][1] for n in GAINS] + ([FF_BOX[1]] * 4 if feedforward else []))
    d = len(lo)
    zs, scores, metrics = [], [], []

    def run(z):
        z = np.clip(z, lo[:, None], hi[:, None])
        t0 = time.perf_counter()
        m = evaluate_batch(key, _decode(z, feedforward), u_max, cfg)
        ok = (m["chatter"] <= chatter_max) & (m["rms_e_settled"] <= settle_max)
        score = np.where(ok, m["rms_e"], np.nan)
        score = np.where(np.isfinite(score), score, np.inf)
        zs.append(z)
        scores.append(score)
        metrics.append(m)
        best = float(np.min(np.concatenate(scores)))
        log(f"  {z.shape[1]} candidates in {time.perf_counter() - t0:.1f} s; best RMS e so far "
            f"{best:.5g} rad")

    if start is None:
        for first in range(0, n_random, batch):
            m = min(batch, n_random - first)
            run(lo[:, None] + (hi - lo)[:, None] * rng.random((d, m)))
    else:
        z0 = np.array([math.log10(start[n]) for n in GAINS]
                      + (list(start.get("ff", (0.0,) * 4)) if feedforward else []))
        run(z0[:, None] + 0.1 * (hi - lo)[:, None] * rng.standard_normal((d, batch)))
        run(z0[:, None])
    for _ in range(iterations):
        Z, S = np.concatenate(zs, axis=1), np.concatenate(scores)
        top = Z[:, np.argsort(S)[:elite]]
        mean, std = top.mean(axis=1), np.maximum(top.std(axis=1), 0.02 * (hi - lo))
        run(mean[:, None] + std[:, None] * rng.standard_normal((d, batch)))
    Z, S = np.concatenate(zs, axis=1), np.concatenate(scores)
    j = int(np.argmin(S))
    M = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    best = _decode(Z[:, j:j + 1], feedforward)
    gains = {k: float(best[k][0]) for k in GAINS}
    gains["ff"] = tuple(float(v) for v in best["ff"][:, 0])
    return {"scenario": key, "config": cfg.name, "u_max": u_max, "feedforward": feedforward,
            "gains": gains, "candidates": int(S.size), "seed": seed, "chatter_max": chatter_max,
            "settle_max": settle_max,
            "metrics": {k: float(v[j]) for k, v in M.items()}}


def simulate_pid(key: str, gains: PidGains | None = None, cfg=None,
                 stop_time: float | None = None) -> dict:
    """The scalar in-process loop of scenario ``key`` with :class:`PidController` (the reference
    the PID FMU must reproduce); ``t, y, y_d, u`` and the plant state ``x``."""
    cfg = cfg or scenario_config(key)
    sc, p, plant_step, n_x, n = _setup(key, cfg, stop_time)
    ctrl = PidController.from_config(cfg, gains)
    state = ctrl.initial_state()
    x = np.full(n_x, 0.01)
    rec = {k: np.zeros(n) for k in ("t", "y", "y_d", "u")}
    rec["x"] = np.zeros((n, n_x))
    events = sorted(sc.events, key=lambda e: e[0])
    ev = 0
    for k in range(n):
        t = (k - cfg.n_commissioning) * cfg.T
        while ev < len(events) and t >= events[ev][0] - 1e-9:
            p = p.with_(**events[ev][1])
            ev += 1
        u = ctrl.step(state, x[0])
        rec["t"][k], rec["y"][k], rec["u"][k] = t, x[0], u
        rec["y_d"][k], rec["x"][k] = ctrl.outputs(state)["y_d"], x
        if k < n - 1:
            x = plant_step(x, u, cfg.T, p)
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cosim.pid_tuning",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="a", help="key of cosim.simulate.SCENARIOS (a, b, dc)")
    ap.add_argument("--feedforward", action="store_true", help="also search ff[1..4]")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--n-random", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--start", default=None, metavar="JSON",
                    help="start the search from these gains (a previous run's output file)")
    ap.add_argument("--chatter-max", type=float, default=0.3)
    ap.add_argument("--settle-max", type=float, default=0.01,
                    help="bound of the RMS error at the end of the half periods [rad]")
    ap.add_argument("--check", action="store_true",
                    help="run the TUNED gains in the scalar loop and print the metrics")
    args = ap.parse_args(argv)
    if args.check:
        from cosim.engine import metrics

        r = simulate_pid(args.scenario)
        tr = r["t"] >= 0
        e, u = (r["y"] - r["y_d"])[tr], r["u"][tr]
        print(json.dumps({"rms_e": metrics.rms(e), "max_abs_e": metrics.max_abs(e),
                          "max_abs_u": metrics.max_abs(u), "chatter": metrics.chatter(u)}))
        return 0
    start = None
    if args.start is not None:
        with open(args.start, encoding="utf-8") as f:
            start = json.load(f)["gains"]
    result = tune(args.scenario, feedforward=args.feedforward, chatter_max=args.chatter_max,
                  settle_max=args.settle_max,
                  n_random=args.n_random, batch=args.batch, iterations=args.iterations,
                  seed=args.seed, start=start, log=lambda s: print(s, file=sys.stderr, flush=True))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
