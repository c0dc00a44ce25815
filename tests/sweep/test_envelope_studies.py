"""The family studies (cosim/studies/envelope*.toml), short: the shipped study's first samples on
the session's LocalCluster (two workers), with the exact-model anchor, from freshly built FMUs.

The full studies (200 and 100 samples) run with ``make envelope``; their output is committed under
benchmarks/ (docs/design.md quotes it). The bounds below are what the default configuration
measures on these samples with a margin (a regression guard), not the issue's targets, which the
full studies report against.
"""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import pytest

from cosim.study.execution import run_study
from cosim.study.schema import STUDY_DIR, parse_study

pytestmark = pytest.mark.slow
SAMPLES = 12


@pytest.fixture(scope="module")
def family_root(project_dist) -> Path:
    """A project root whose dist/ holds the plant, controller and exact-model FMUs."""
    return project_dist("plant", "controller", "exact", name="family_project")


def _short(name: str, tmp_path: Path):
    data = tomllib.loads((STUDY_DIR / f"{name}.toml").read_text(encoding="utf-8"))
    data["random"]["samples"] = SAMPLES
    return parse_study(data, name=f"{name}-short", source=STUDY_DIR / f"{name}.toml")


def _run(name, family_root, cluster, tmp_path):
    study = _short(name, tmp_path)
    agg = run_study(study, tmp_path / name, root=family_root, scheduler=cluster, progress=False,
                    figures=False)
    assert agg["complete"]
    saved = json.loads((tmp_path / name / "study.json").read_text())
    assert saved["success_rate"] == agg["success_rate"]
    return agg


def _commissioning_within_bound(agg):
    """No ok run, adaptive or anchor, went over the top; a run that failed while commissioning
    (t < 0) stopped with the commissioning's own error (y_max = 1.6 rad, or a probe that moved
    nothing), never by diverging."""
    for part in (agg, agg["anchor"]):
        assert part["metrics"]["max_abs_y"]["max"] <= math.pi
    for f in agg["failures"]:
        msg = f["message"] or ""
        if "at t = -" in msg:
            assert f["status"] == "error" and "commissioning" in msg, msg


def test_envelope_short(family_root, cluster, tmp_path):
    agg = _run("envelope", family_root, cluster, tmp_path)
    assert agg["runs"] == SAMPLES and agg["anchor"]["runs"] == SAMPLES
    assert agg["success_rate"] >= 11 / 12
    assert agg["anchor"]["success_rate"] >= 11 / 12
    m = agg["metrics"]
    # measured on these 12 samples (adaptive runs through the FMUs): 11 ok (sample 7 stops
    # commissioning at the y_max bound, with its error); RMS e p50 0.0014, max 0.0018; RMS du
    # p50 0.59; max |u| p95 6.5
    assert m["rms_e"]["p50"] <= 0.005 and m["rms_e"]["max"] <= 0.005
    assert m["chatter_rms_du"]["p50"] <= 0.8 and m["max_abs_u"]["p95"] <= 10.0
    ratio = agg["anchor"]["ratio"]["rms_e"]["p95"]
    assert ratio is not None and 0.3 <= ratio <= 6.0
    _commissioning_within_bound(agg)


def test_envelope_payload_short(family_root, cluster, tmp_path):
    agg = _run("envelope-payload", family_root, cluster, tmp_path)
    assert agg["success_rate"] >= 11 / 12          # measured: 12 / 12
    m = agg["metrics"]
    assert m["rms_e"]["p50"] <= 0.01                 # measured: 0.0056
    for t in ("recovery_15s", "recovery_25s"):     # back within 0.05 rad after each change
        assert m[t]["n"] >= 8 and m[t]["p50"] <= 1.0
    _commissioning_within_bound(agg)
