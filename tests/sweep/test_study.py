"""The study schema and the pure functions of cosim.study (no Dask; one test reads the session's FMUs)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cosim.study.aggregation import aggregate, classify, flatten_metrics
from cosim.study.expansion import draw_value, expand, run_id
from cosim.study.outputs import read_journal
from cosim.study.schema import (STUDY_DIR, Divergence, StudyError, fault_target, list_studies,
                                load_study, parse_study)
from cosim.study.tables import table


def study(**kw):
    data = {"scenario": "paper-payload", **kw}
    return parse_study(data, name="t")


def test_grid_is_the_full_product_last_axis_fastest_relative_scaled():
    st = study(grid={"plant": {"m_p": [1.0, 2.0]},   # dotted TOML keys join back
                     "plant.k": {"values": [0.5, 2.0], "relative": True},
                     "controller.eta": {"linspace": [0.01, 0.03, 3]}})
    assert st.varied == ("plant.m_p", "plant.k", "controller.eta")
    assert st.n_runs == 12
    runs = expand(st, {"plant.k": 6.77})
    assert [r.index for r in runs] == list(range(12))
    assert runs[0].value_map == {"plant.m_p": 1.0, "plant.k": 0.5 * 6.77,
                                 "controller.eta": 0.01}
    assert runs[1].value_map["controller.eta"] == pytest.approx(0.02, rel=1e-15)
    assert runs[3].grid_index == (0, 1, 0) and runs[3].value_map["plant.k"] == 2.0 * 6.77
    assert runs[11].value_map == {"plant.m_p": 2.0, "plant.k": 2.0 * 6.77,
                                  "controller.eta": 0.03}
    assert len({r.run_id for r in runs}) == 12


def test_draws_depend_only_on_seed_sample_and_name():
    rnd = {"samples": 8, "seed": 7, "plant.k": {"rel": 0.3}, "controller.excitation_seed":
           {"seed": True}, "plant.c_l": {"loguniform": [0.001, 0.1]}}
    a = expand(study(random=rnd), {"plant.k": 6.77})
    more = dict(rnd, samples=16, **{"plant.m_l": {"normal": [3.5, 0.1]}})
    b = expand(study(random=more), {"plant.k": 6.77})
    for ra, rb in zip(a, b):  # more samples and one more quantity: the old draws unchanged
        for name in ("plant.k", "controller.excitation_seed", "plant.c_l"):
            assert ra.value_map[name] == rb.value_map[name]
    ks = np.array([r.value_map["plant.k"] for r in b])
    assert np.all((ks >= 0.7 * 6.77) & (ks <= 1.3 * 6.77)) and ks.std() > 0.3
    seeds = [r.value_map["controller.excitation_seed"] for r in b]
    assert all(isinstance(s, int) and 0 <= s < 2**31 for s in seeds) and len(set(seeds)) == 16
    c = expand(study(random=dict(rnd, seed=8)), {"plant.k": 6.77})
    assert all(ra.value_map["plant.k"] != rc.value_map["plant.k"] for ra, rc in zip(a, c))


def test_grid_times_samples_and_ids_are_stable():
    st = study(grid={"plant.m_p": [1.0, 4.0]},
               random={"samples": 3, "seed": 1, "controller.c[4]": {"uniform": [15, 25]}})
    runs = expand(st, {})
    assert [(r.grid_index, r.sample) for r in runs] == [((0,), 0), ((0,), 1), ((0,), 2),
                                                       ((1,), 0), ((1,), 1), ((1,), 2)]
    assert runs[4].run_id == run_id(runs[4].values, 1)
    assert [r.run_id for r in runs] == [r.run_id for r in expand(st, {})]
    assert run_id([("plant.m_p", 1.0)], None) != run_id([("plant.m_p", 1.0 + 1e-15)], None)


def test_integers_and_choice():
    d = study(random={"samples": 50, "seed": 3, "controller.ref_order": {"integers": [2, 4]},
                      "controller.derivative": {"choice": ["analytic", "filter"]}})
    runs = expand(d, {})
    assert {r.value_map["controller.ref_order"] for r in runs} == {2, 3, 4}
    assert {r.value_map["controller.derivative"] for r in runs} == {"analytic", "filter"}


@pytest.mark.parametrize("data, message", [
    ({}, "missing required key 'scenario'"),
    ({"scenario": "nope"}, "unknown scenario 'nope'"),
    ({"scenario": "paper-payload"}, "nothing is varied"),
    ({"scenario": "paper-payload", "grid": {"m_p": [1.0]}}, "'m_p' is not of the form"),
    ({"scenario": "paper-payload", "grid": {"plant.m_p": [1.0, 1.0]}}, "lists 1.0 twice"),
    ({"scenario": "paper-payload", "grid": {"plant.m_p": {"values": [1], "linspace": [1, 2, 2]}}},
     "exactly one of 'values' and 'linspace'"),
    ({"scenario": "paper-payload", "random": {"seed": 1, "plant.k": {"rel": 0.3}}},
     "[random] needs 'samples'"),
    ({"scenario": "paper-payload", "random": {"samples": 2, "seed": 1, "plant.k": {"rel": 1.5}}},
     "'rel' must be in [0, 1)"),
    ({"scenario": "paper-payload", "random": {"samples": 2, "seed": 1,
                                              "plant.k": {"uniform": [2, 1]}}}, "lo <= hi"),
    ({"scenario": "paper-payload", "grid": {"plant.k": [1.0]},
      "random": {"samples": 2, "seed": 1, "plant.k": {"rel": 0.1}}}, "more than once"),
    ({"scenario": "paper-payload", "grid": {"plant.k": [1.0]}, "engine": "x"}, "'engine'"),
    ({"scenario": "paper-payload", "grid": {"plant.k": [1.0]}, "timeout": 0}, "'timeout'"),
    ({"scenario": "paper-payload", "grid": {"plant.k": [1.0]}, "bogus": 1}, "unknown key 'bogus'"),
])
def test_schema_errors_are_one_line(data, message):
    with pytest.raises(StudyError) as ei:
        parse_study(data, name="t")
    assert message in str(ei.value) and "\n" not in str(ei.value)


@pytest.mark.parametrize("spec, message", [
    ({"grid": {"plant.k": {"linspace": [1, 2, 0]}}},
     "t: 'plant.k.linspace[2]' must be >= 1 ([start, stop, n]), got 0"),
    ({"random": {"samples": 2, "seed": 1, "plant.k": {"uniform": [1]}}},
     "t: 'plant.k.uniform' must be an array of 2 values ([lo, hi]), got array of 1"),
    ({"random": {"samples": 2, "seed": 1, "plant.k": {"rel": 0.3, "spread": 1}}},
     "t: unknown key 'spread' in [random] 'plant.k' (allowed: choice, integers, loguniform, "
     "normal, rel, relative, seed, uniform)"),
    ({"grid": {"plant.k": [1.0]}, "divergence": {"max_abs_e": -1.0}},
     "t: 'divergence.max_abs_e' must be > 0, got -1.0"),
])
def test_type_errors_name_key_path_value_and_rule(spec, message):
    with pytest.raises(StudyError) as ei:
        study(**spec)
    assert str(ei.value) == message


def test_relative_without_nominal_is_refused():
    st = study(grid={"plant.k": {"values": [1.0], "relative": True}})
    with pytest.raises(StudyError, match="no nominal value"):
        expand(st, {})


def test_shipped_studies_are_valid():
    names = dict(list_studies())
    assert set(names) >= {"payload-stiffness", "monte-carlo-plant"}
    assert not any(d.startswith("(invalid") for d in names.values())
    ps = load_study("payload-stiffness")
    assert [a.name for a in ps.grid] == ["plant.m_p", "plant.k"] and ps.grid[1].relative
    assert min(ps.grid[0].values) == 0.5 and max(ps.grid[0].values) == 5.0
    assert min(ps.grid[1].values) == 0.5 and max(ps.grid[1].values) == 2.0
    mc = load_study(STUDY_DIR / "monte-carlo-plant.toml")
    plant = [d for d in mc.draws if d.name.startswith("plant.")]
    assert mc.samples == 64 and len(plant) == 7
    assert all(d.relative and d.params == (0.7, 1.3) for d in plant)
    assert [d.kind for d in mc.draws if d.name == "faults[0].seed"] == ["seed"]
    assert mc.faults == ({"connection": "plant.y -> controller.y", "noise_std": 1e-4},)


def test_fault_quantities():
    assert fault_target("faults[0].seed") == (0, "seed")
    assert fault_target("faults[12].noise_std") == (12, "noise_std")
    assert fault_target("faults[0].dropouts") is None and fault_target("plant.k") is None
    with pytest.raises(StudyError, match="faults\\[i\\].noise_std"):
        study(grid={"faults[0].freeze": [1.0]})
    st = study(faults=[{"connection": "plant.y -> controller.y", "noise_std": 1e-3}],
               grid={"faults[0].noise_std": {"values": [0.5, 2.0], "relative": True}},
               random={"samples": 2, "seed": 5, "faults[0].seed": {"seed": True}})
    runs = expand(st, {"faults[0].noise_std": 1e-3})
    assert [r.value_map["faults[0].noise_std"] for r in runs] == [5e-4, 5e-4, 2e-3, 2e-3]
    assert runs[0].value_map["faults[0].seed"] == runs[2].value_map["faults[0].seed"]
    with pytest.raises(StudyError, match="array of tables"):
        study(faults={"connection": "x"}, grid={"plant.k": [1.0]})


B = Divergence(max_abs_e=1.0, max_abs_y=6.0)


def test_classify():
    ok = {"max_abs_e": 0.1}
    assert classify("ok", None, False, ok, {"max_abs_y": 1.2, "finite": True}, B) == ("ok", None)
    st, msg = classify("error", "controller: fmi2DoStep returned discard", False,
                       {"max_abs_e": 3.0}, {"max_abs_y": 40.0, "finite": True}, B)
    assert st == "diverged" and "max |y| = 40" in msg and "then controller" in msg
    assert classify("ok", None, False, ok, {"max_abs_y": None, "finite": False}, B)[0] \
        == "diverged"
    assert classify("error", "plant: boom", False, {}, None, B) == ("error", "plant: boom")
    assert classify("interrupted", "x", True, ok, None, B)[0] == "timeout"


def test_flatten_metrics():
    m = {"rms_e": 0.1, "recovery": [{"event_time": 15.0, "recovery_s": 0.28},
                                    {"event_time": 25.0, "recovery_s": None}], "samples": 3}
    assert flatten_metrics(m) == {"rms_e": 0.1, "recovery_15s": 0.28, "recovery_25s": None,
                                  "samples": 3}


def _rec(r, status, rms):
    return {"run_id": r.run_id, "index": r.index, "values": r.value_map, "status": status,
            "message": None if status == "ok" else "why", "metrics": {"rms_e": rms,
                                                                      "max_abs_u": 1.0}}


def test_aggregate_and_table():
    st = study(grid={"plant.m_p": [1.0, 2.0, 3.0, 4.0],
                     "plant.k": {"values": [1.0], "relative": True}})
    runs = expand(st, {"plant.k": 6.77})
    recs = {runs[0].run_id: _rec(runs[0], "ok", 0.01), runs[1].run_id: _rec(runs[1], "ok", 0.03),
            runs[2].run_id: _rec(runs[2], "diverged", 5.0)}
    agg = aggregate(st, runs, recs)
    assert agg["runs"] == 4 and agg["finished"] == 3 and not agg["complete"]
    assert agg["status_counts"]["ok"] == 2 and agg["status_counts"]["diverged"] == 1
    assert agg["success_rate"] == pytest.approx(2 / 3)
    m = agg["metrics"]["rms_e"]
    assert m["n"] == 2 and m["max"] == 0.03 and m["p50"] == pytest.approx(0.02)
    assert agg["worst_case"]["run_id"] == runs[1].run_id  # the diverged run is not "worst"
    assert [f["status"] for f in agg["failures"]] == ["diverged"]
    json.dumps(agg, allow_nan=False)
    header, rows = table(st, runs, recs, {"plant.k": 6.77})
    assert header[:6] == ["run_id", "index", "sample", "plant.m_p", "plant.k", "plant.k/nominal"]
    assert len(rows) == 3 and rows[2][header.index("status")] == "diverged"
    assert rows[0][header.index("plant.k/nominal")] == 1.0
    assert rows[1][header.index("rms_e")] == 0.03


def test_read_journal_drops_a_torn_last_line(tmp_path):
    p = tmp_path / "runs.jsonl"
    p.write_text('{"run_id": "a"}\n{"run_id": "b"}\n{"run_id": "c", "sta')
    assert [r["run_id"] for r in read_journal(p)] == ["a", "b"]
    p.write_text('{"run_id": "a"}\nnot json\n{"run_id": "b"}\n')
    with pytest.raises(StudyError, match="line 2"):
        read_journal(p)
    assert read_journal(tmp_path / "missing.jsonl") == []


def test_draw_value_relative_needs_nominal():
    st = study(random={"samples": 1, "seed": 0, "plant.k": {"rel": 0.2}})
    with pytest.raises(StudyError):
        draw_value(st.draws[0], 0, 0, None)
    x = draw_value(st.draws[0], 0, 0, 10.0)
    assert 8.0 <= x <= 12.0 and math.isfinite(x)


def test_a_study_may_set_the_communication_step(sweep_fmus, tmp_path):
    """`step` overrides the base scenario's (e.g. a grid over controller.T needs h = T/n of each)."""
    from cosim.scenarios.schema import SCENARIO_DIR
    from cosim.study.prepare import base_scenario

    # paper-payload (-10 .. 40 s) on the session's FMUs (a clean clone has no dist/)
    text = (SCENARIO_DIR / "paper-payload.toml").read_text(encoding="utf-8")
    for key, model in (("controller", "NeuroFuzzyController"), ("plant", "FlexibleJointPlant")):
        text = text.replace(f'path = "dist/{model}.fmu"', f'path = "{sweep_fmus[key]}"')
    scenario = tmp_path / "paper-payload.toml"
    scenario.write_text(text, encoding="utf-8")

    def study_of(**kw):
        return parse_study({"scenario": str(scenario), **kw}, name="t")

    st = study_of(step=0.001, grid={"controller.T": [0.01, 0.005, 0.001]})
    assert st.step == 0.001
    base = base_scenario(st)
    assert base.step == 0.001 and base.n_steps == 50_000
    with pytest.raises(StudyError, match="'step' must be > 0"):
        study(step=0.0)
    with pytest.raises(StudyError, match="whole number of steps"):
        base_scenario(study_of(step=0.003, grid={"plant.m_p": [1.0, 2.0]}))


def test_a_run_takes_max_abs_y_from_its_summary(payload_scenario, tmp_path):
    """The study's max |y| (whole run, commissioning included) is the run summary's
    ``max_abs_y``, computed while the rows streamed: the same float as max |y| of result.csv,
    and what the divergence bound is checked against."""
    from cosim.engine.recorder import read_result
    from cosim.scenarios.schema import load_scenario, with_overrides
    from cosim.study.expansion import RunSpec
    from cosim.study.worker import RunTask, execute_run

    sc = with_overrides(load_scenario(payload_scenario), stop_time=1.0)
    spec = RunSpec("probe", 0, (), None, ())

    def run(bounds: Divergence, out):
        return execute_run(RunTask(spec, sc, "fmpy", 600.0, bounds, ()), work_dir=out)

    rec = run(Divergence(), tmp_path / "a")
    assert rec["status"] == "ok", rec["message"]
    assert "max_abs_y" in rec["summary"] or "max_abs_y" in rec["summary"]["metrics"]
    y = read_result(tmp_path / "a")["y"]
    assert rec["metrics"]["max_abs_y"] == float(np.max(np.abs(y))) > 0
    low = run(Divergence(max_abs_y=0.5 * rec["metrics"]["max_abs_y"]), tmp_path / "b")
    assert low["status"] == "diverged" and "max |y| = " in low["message"]


def test_varied_values_must_fit_their_variables_type(payload_scenario):
    """A value the variable cannot take is refused before anything runs, naming run and value."""
    from cosim.study.prepare import base_scenario, prepare

    st = parse_study({"scenario": str(payload_scenario), "grid": {"plant.m_p": [1.0, "heavy"]}},
                     name="t")
    with pytest.raises(StudyError, match="'plant.m_p' is Real, so its values must match; run 1 "
                                         "gets 'heavy'"):
        prepare(st, base_scenario(st))
    ok = parse_study({"scenario": str(payload_scenario), "grid": {"plant.m_p": [1, 2.5]}},
                     name="t")
    assert [r.value_map["plant.m_p"] for r in prepare(ok, base_scenario(ok)).runs] == [1, 2.5]
