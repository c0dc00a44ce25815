"""The family of arms, in process: the draws of a shipped study run by the in-process closed loop.

Reads the ``[random]`` table of ``cosim/studies/envelope.toml`` (or ``envelope-payload.toml``)
and draws the same samples as ``nfbc sweep`` does (:func:`cosim.study.expansion.draw_value`, nominal values
from Table 1), then runs each sample with :func:`cosim.simulate.simulate` (no FMI: seconds, not
minutes), once with the default adaptive controller and once with the exact-model anchor, and
prints the figures of the family (success rate, percentiles of RMS e, RMS du, max |u|, recovery,
ratio to the anchor). A research tool: the shipped studies are the measurement of record.

    .venv/bin/python benchmarks/envelope.py [--study envelope-payload] [--samples 40] [--jobs 2]
        [--indices 16,28] [--config my.toml] [--set lam=0.998 --set svf_lambda=30]

``--config`` runs a configuration file instead of the default (the format of
``fmu_src/configs/flexible_joint.toml``); ``--set NAME=VALUE`` replaces a field of it (VALUE read as
JSON, else as a string): a candidate compared with the default on the same draws.
"""
from __future__ import annotations

import os
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # small matrices: threads only cost
import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cosim.study.expansion import draw_value  # noqa: E402
from cosim.study.schema import fault_target, load_study  # noqa: E402
from cosim.simulate import Scenario, simulate  # noqa: E402
from plant_model.flexible_joint import FlexibleJointParams  # noqa: E402

BOUND_E, BOUND_Y = 1.0, math.pi


def draws(study: str, samples: int | None = None, first: int = 0) -> list[dict]:
    """The samples of the study's ``[random]`` table as ``{plant: {...}, noise_std, quantization,
    seed}`` (the draws of ``nfbc sweep``)."""
    st = load_study(study)
    seed, n = st.seed, st.samples if samples is None else samples
    specs = st.draws
    nominal = asdict(FlexibleJointParams())
    fault = dict(st.faults[0]) if st.faults else {}
    out = []
    for i in range(first, first + n):
        s = {"index": i, "plant": {}, "noise_std": fault.get("noise_std", 0.0),
             "quantization": fault.get("quantization", 0), "seed": fault.get("seed", 0)}
        for d in specs:
            if d.name.startswith("plant."):
                key = d.name.split(".", 1)[1]
                s["plant"][key] = draw_value(d, seed, i, nominal[key])
            else:
                s[fault_target(d.name)[1]] = draw_value(d, seed, i)
        out.append(s)
    return out


def _metrics(r: dict, events: list[float]) -> dict:
    t, e, u = r["t"], r["y"] - r["y_d"], r["u"]
    tr = t >= -1e-9
    out = {"status": r["status"], "message": r["message"],
           "max_abs_y_comm": float(np.max(np.abs(r["y"][~tr]))) if (~tr).any() else None}
    if r["status"] == "ok":
        if tr.any() and np.max(np.abs(e[tr])) > BOUND_E:
            out["status"], out["message"] = "diverged", f"max |e| = {np.max(np.abs(e[tr])):.3g}"
        if np.max(np.abs(r["y"])) > BOUND_Y:
            out["status"], out["message"] = "diverged", f"max |y| = {np.max(np.abs(r['y'])):.3g}"
    if tr.sum() > 1:
        et, ut = e[tr], u[tr]
        out.update(rms_e=float(np.sqrt(np.mean(et ** 2))), max_abs_e=float(np.max(np.abs(et))),
                   rms_du=float(np.sqrt(np.mean(np.diff(ut) ** 2))),
                   max_abs_u=float(np.max(np.abs(ut))),
                   max_abs_u_all=float(np.max(np.abs(u))))
        from cosim.engine.metrics import recovery_times
        out["recovery"] = recovery_times(t[tr], et, events, 0.05)
    return out


def run_sample(args) -> dict:
    s, stop, payload, config, with_exact = args
    events = ()
    if payload:
        mp = s["plant"]["m_p"]
        events = ((15.0, {"m_p": 4.0 * mp}), (25.0, {"m_p": mp}))
    sc = Scenario("envelope", stop, events=events, plant=s["plant"], noise_std=s["noise_std"],
                  quantization=s["quantization"], seed=s["seed"])
    out = {"index": s["index"], "plant": s["plant"], "noise_std": s["noise_std"],
           "quantization": s["quantization"]}
    cfg = "default" if config is None else config
    for name, exact in (("adaptive", False), ("exact", True)):
        if exact and not with_exact:
            out[name] = {"status": "not run"}
            continue
        r = simulate(sc, cfg, exact=exact)
        out[name] = _metrics(r, [ev[0] for ev in events])
    return out


def configured(settings: list[str], path: Path | None = None):
    """The default configuration (or the file ``path``) with ``NAME=VALUE`` replacements (None:
    the default itself)."""
    if not settings and path is None:
        return None
    from dataclasses import fields, replace
    from fmu_src.core.config_file import default_config, load_config
    cfg = default_config() if path is None else load_config(path)
    names = {f.name for f in fields(cfg)}
    changes = {}
    for item in settings:
        name, sep, text = item.partition("=")
        if not sep or name not in names:
            raise SystemExit(f"--set {item!r}: expected NAME=VALUE with NAME a configuration "
                             "field (fmu_src/core/configs.py ControllerConfig)")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        changes[name] = tuple(value) if isinstance(value, list) else value
    return replace(cfg, **changes)


def _pct(xs, p):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.percentile(xs, p)) if xs else math.nan


def summarise(results: list[dict], payload: bool) -> dict:
    fig = {}
    for name in ("adaptive", "exact"):
        ok = [r[name] for r in results if r[name]["status"] == "ok"]
        f = {"runs": len(results), "ok": len(ok), "success_rate": len(ok) / len(results)}
        for key in ("rms_e", "rms_du", "max_abs_u", "max_abs_u_all", "max_abs_y_comm"):
            vals = [o.get(key) for o in ok]
            f[key] = {"p50": _pct(vals, 50), "p95": _pct(vals, 95),
                      "max": max([v for v in vals if v is not None], default=math.nan)}
        if payload:
            rec = [x for o in ok for x in (o.get("recovery") or [])]
            f["recovery_p95"] = _pct([math.inf if x is None else x for x in rec], 95) \
                if rec else math.nan
            f["recovery_unsettled"] = sum(1 for x in rec if x is None)
        fig[name] = f
    a, x = fig["adaptive"]["rms_e"]["p95"], fig["exact"]["rms_e"]["p95"]
    fig["ratio_p95_rms_e"] = a / x if x and math.isfinite(x) else math.nan
    return fig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="envelope")
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--indices", default=None,
                    help="comma-separated sample indices (instead of --first / --samples)")
    ap.add_argument("--config", type=Path, default=None,
                    help="controller configuration file (default: the default configuration)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="replace a field of the default configuration (repeatable)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--stop-time", type=float, default=40.0)
    ap.add_argument("--json", type=Path, default=None, help="write every sample's figures here")
    ap.add_argument("--quiet", action="store_true", help="list only failed or poor samples")
    ap.add_argument("--no-exact", action="store_true", help="skip the exact-model anchor")
    args = ap.parse_args(argv)
    payload = "payload" in args.study
    if args.indices:
        samples = [draws(args.study, 1, int(i))[0] for i in args.indices.split(",")]
    else:
        samples = draws(args.study, args.samples, args.first)
    config = configured(args.set, args.config)
    t0 = time.perf_counter()
    tasks = [(s, args.stop_time, payload, config, not args.no_exact) for s in samples]
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as ex:
            results = list(ex.map(run_sample, tasks))
    else:
        results = [run_sample(t) for t in tasks]
    for r in results:
        a, x = r["adaptive"], r["exact"]
        if args.quiet and a["status"] == "ok" and a.get("rms_e", 1) < 0.01:
            continue
        p = r["plant"]
        print(f"#{r['index']:3d} m_p={p['m_p']:.2f} k={p['k']/6.77:.2f} m_l={p['m_l']/3.545:.2f} "
              f"J_l={p['J_l']/0.07:.2f} c_l={p['c_l']/0.01:.2f} c_m={p['c_m']/0.02:.2f} "
              f"n={r['noise_std']:.1e} q={r['quantization']} | "
              f"{a['status']} e={a.get('rms_e', math.nan):.4f} du={a.get('rms_du', math.nan):.3f} "
              f"u={a.get('max_abs_u', math.nan):.2f} ycomm={a.get('max_abs_y_comm') or 0:.2f}"
              f" | exact {x['status']} e={x.get('rms_e', math.nan):.4f} "
              f"du={x.get('rms_du', math.nan):.3f} {a['message'][:70]}")
    fig = summarise(results, payload)
    print(json.dumps(fig, indent=1))
    print(f"wall {time.perf_counter() - t0:.1f} s")
    if args.json:
        args.json.write_text(json.dumps({"figures": fig, "samples": results}, indent=1,
                                        default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
