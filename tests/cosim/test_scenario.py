"""Scenario files: strict validation with one-line errors, binding against model descriptions."""
import tomllib

import pytest

from cosim.scenarios.binding import bind
from cosim.scenarios.ordering import gauss_seidel_order
from cosim.scenarios.schema import (PROJECT_ROOT, ScenarioError, list_scenarios, load_scenario,
                                    parse_scenario, parse_set, with_overrides)

from nfbc_testing.loops import loop_text


def parse(text: str, **kw):
    return parse_scenario(tomllib.loads(text), name="t", **kw)


def error_of(fn, *args, **kw) -> str:
    with pytest.raises(ScenarioError) as info:
        fn(*args, **kw)
    msg = str(info.value)
    assert "\n" not in msg
    return msg


# --- the shipped scenarios -------------------------------------------------------------------

def test_paper_scenarios_parse_with_the_paper_settings():
    a = load_scenario("paper-payload")
    assert (a.start_time, a.stop_time, a.step) == (-10.0, 40.0, 0.01)   # commissioning from -10 s
    assert [(e.time, e.target, e.value) for e in a.events] == [
        (15.0, ("plant", "m_p"), 4.0), (25.0, ("plant", "m_p"), 1.0)]
    assert dict(a.start)[("plant", "m_p")] == 1.0
    assert {f.name: f.path for f in a.fmus} == {
        "controller": PROJECT_ROOT / "dist/NeuroFuzzyController.fmu",
        "plant": PROJECT_ROOT / "dist/FlexibleJointPlant.fmu"}
    assert a.order == ("controller", "plant")
    b = load_scenario("paper-100s")
    assert b.stop_time == 100.0 and b.events == () and dict(b.start)[("plant", "m_p")] == 1.0
    names = dict(list_scenarios())
    assert "paper-payload" in names and "paper-100s" in names
    assert not any(d.startswith("(invalid") for d in names.values())


def test_defaults_are_the_project_fmus_and_loop():
    sc = parse("stop_time = 1.0")
    assert [f.name for f in sc.fmus] == ["controller", "plant"]
    assert [(c.src, c.dst) for c in sc.connections] == [
        (("plant", "y"), ("controller", "y")), (("controller", "u"), ("plant", "u"))]
    assert (sc.start_time, sc.step, sc.algorithm) == (0.0, 0.01, "gauss-seidel")


def test_time_grid_from_step_count():
    sc = parse("start_time = -8.0\nstop_time = 40.0\nstep = 0.01")
    assert sc.n_steps == 4800
    assert sc.time_at(4800) == -8.0 + 4800 * 0.01
    assert sc.metrics_from == 0.0


# --- stage 1: structure -----------------------------------------------------------------------

@pytest.mark.parametrize("text, fragment", [
    ("stop_time = 1.0\nstpo = 2", "unknown key 'stpo' in the top level"),
    ("stop_time = '1.0'", "'stop_time' must be a number, got string"),
    ("stop_time = true", "'stop_time' must be a number, got boolean"),
    ("start_time = 0.0", "missing required key 'stop_time'"),
    ("stop_time = 1.0\nstep = 0.0", "'step' must be > 0"),
    ("stop_time = 1.0\nstep = 0.3", "not a whole number of steps"),
    ("stop_time = -1.0", "must be after start_time"),
    ("stop_time = 1.0\nalgorithm = 'newton'", "'algorithm' must be one of"),
    ("stop_time = 1.0\norder = ['plant']", "'order' must list every instance"),
    ("stop_time = 1.0\norder = ['plant', 'ctrl']", "unknown instance 'ctrl'"),
    ("stop_time = 1.0\nconnections = [{ from = 'plant.y' }]", "needs both 'from' and 'to'"),
    ("stop_time = 1.0\nconnections = [{ from = 'plant', to = 'controller.y' }]",
     "'plant' is not of the form 'instance.variable'"),
    ("stop_time = 1.0\nconnections = [{ from = 'plant.y', to = 'controller.y', gain = 2 }]",
     "unknown key 'gain' in connections[0]"),
    ("stop_time = 1.0\nconnections = [{ from = 'plant.y', to = 'controller.y' },"
     "{ from = 'plant.x', to = 'controller.y' }]", "fed by two connections"),
    ("stop_time = 1.0\n[fmus.plant]\npath = 3", "'fmus.plant.path' must be a string"),
    ("stop_time = 1.0\n[fmus.plant]\nfile = 'a.fmu'", "unknown key 'file' in [fmus.plant]"),
    ("stop_time = 1.0\n[start.plnt]\nm_p = 1.0", "unknown instance 'plnt'"),
    ("stop_time = 1.0\n[start.plant]\nm_p = [1.0]", "must be a number, boolean or string"),
    ("stop_time = 1.0\n[[events]]\ntime = 0.0\nset = { 'plant.m_p' = 4.0 }",
     "is not after start_time"),
    ("stop_time = 1.0\n[[events]]\ntime = 0.5", "needs 'time' and one of 'set'"),
    ("stop_time = 1.0\n[[events]]\ntime = 0.5\nset = { 'plant.m_p' = 4.0 }\nwhen = 1",
     "unknown key 'when' in events[0]"),
    ("stop_time = 1.0\n[record]\nvariables = []", "non-empty array"),
    ("stop_time = 1.0\n[record]\nvariables = ['plant.y', 'plant.y']", "lists 'plant.y' twice"),
    ("stop_time = 1.0\n[record]\nvariables = ['plant.y']\ncolumns = { 'plant.y' = 'time' }",
     "is not allowed"),
    ("stop_time = 1.0\n[record]\nvariables = ['plant.y']\ncolumns = { 'plant.u' = 'uu' }",
     "not in record.variables"),
    ("stop_time = 1.0\n[metrics]\nthreshold = -1.0", "metrics.threshold must be > 0"),
    ("stop_time = 1.0\n[metrics]\nerror = 'e'", "unknown key 'error' in [metrics]"),
])
def test_structural_errors_are_one_line_and_name_the_problem(text, fragment):
    assert fragment in error_of(parse, text)


FAULT = "stop_time = 1.0\n[[faults]]\nconnection = 'plant.y -> controller.y'\n"


@pytest.mark.parametrize("text, message", [
    (FAULT + "seed = -1", "t: 'faults[0].seed' must be >= 0, got -1"),
    (FAULT + "freeze = [1.0]",
     "t: 'faults[0].freeze' must be an array of 2 values ([start_time, duration]), got array of 1"),
    (FAULT + "dropouts = [[1.0, 0]]",
     "t: 'faults[0].dropouts[0][1]' must be >= 1 ([[start_time, samples], ...]), got 0"),
    (FAULT + "lag = 1", "t: unknown key 'lag' in faults[0] (allowed: connection, dropouts, "
                        "freeze, noise_std, quantization, seed)"),
    (FAULT + "noise_std = inf", "t: 'faults[0].noise_std' must be finite, got inf"),
    ("stop_time = 1.0\nevents = 3", "t: 'events' must be an array of tables, got integer 3"),
])
def test_type_errors_name_file_key_path_value_and_rule(text, message):
    assert error_of(parse, text) == message


def test_event_keys_may_be_quoted_or_dotted():
    sc = parse("stop_time = 1.0\n[[events]]\ntime = 0.5\nset = { plant.m_p = 4.0, "
               "'plant.x[1]' = 0.1 }")
    assert [(e.target, e.value) for e in sc.events] == [
        (("plant", "m_p"), 4.0), (("plant", "x[1]"), 0.1)]


def test_unknown_scenario_and_malformed_toml(tmp_path):
    assert "unknown scenario 'no-such'" in error_of(load_scenario, "no-such")
    assert "scenario file not found" in error_of(load_scenario, str(tmp_path / "x.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("stop_time = = 3\n")
    assert error_of(load_scenario, bad).startswith("bad.toml: invalid TOML:")


def test_set_option_parsing():
    assert parse_set("controller.c[1]=20") == (("controller", "c[1]"), 20)
    assert parse_set("plant.m_p = 2.5") == (("plant", "m_p"), 2.5)
    assert parse_set("a.flag=true") == (("a", "flag"), True)
    assert "expected instance.variable=value" in error_of(parse_set, "plant.m_p")
    assert "not of the form" in error_of(parse_set, "m_p=2")
    sc = parse("stop_time = 1.0")
    assert "unknown instance 'plnt'" in error_of(with_overrides, sc, [(("plnt", "m_p"), 1.0)])
    assert "not a whole number of steps" in error_of(with_overrides, sc, [], stop_time=0.333)


# --- stage 2: binding -------------------------------------------------------------------------

def test_bind_resolves_and_names_columns(standins, write_scenario):
    plan = bind(load_scenario(write_scenario(loop_text(), standins)))
    # derived: controller.u is discrete (sampled), plant.y continuous without feedthrough
    assert plan.order == ("controller", "plant")
    assert plan.columns == ["y", "u", "u_in", "y_meas", "t_last"]
    assert [(a.qualified, b.qualified) for a, b in plan.connections] == [
        ("plant.y", "controller.y"), ("controller.u", "plant.u")]


def test_missing_and_broken_fmus(standins, write_scenario, tmp_path):
    base = loop_text().replace('path = "{integrator}"', 'path = "{{P}}"')

    def err(path) -> str:
        return error_of(bind, load_scenario(write_scenario(base.replace("{{P}}", str(path)),
                                                           standins)))

    assert "FMU not found" in err(tmp_path / "nope.fmu")
    assert "is not an FMU (not a zip file)" in err(standins["notzip"])
    assert "is not an FMU (no modelDescription.xml)" in err(standins["nomd"])


@pytest.mark.parametrize("extra, fragment", [
    ("[[events]]\ntime = 0.5\nset = { 'plant.nope' = 1.0 }", "has no variable 'nope'"),
    ("[[events]]\ntime = 0.5\nset = { 'plant.x0' = 1.0 }", "a fixed parameter"),
    ("[[events]]\ntime = 0.5\nset = { 'plant.u' = 1.0 }", "which is a connected input"),
    ("[[events]]\ntime = 0.5\nset = { 'plant.b' = 'fast' }", "must be a number"),
    ("[start.controller]\nnope = 1.0", "start value for 'controller.nope'"),
])
def test_binding_errors(standins, write_scenario, extra, fragment):
    text = loop_text()
    if extra.startswith("[start.controller]"):
        text = text.replace("[start.controller]", extra.splitlines()[0] + "\n"
                            + extra.splitlines()[1])
    else:
        text = text.replace("[record]", extra + "\n[record]")
    assert fragment in error_of(bind, load_scenario(write_scenario(text, standins)))


def test_binding_errors_on_connections_and_start_values(standins, write_scenario):
    def scen(body: str) -> str:
        return f"""
            stop_time = 1.0
            {body}
            [fmus.src]
            path = "{{source}}"
            [fmus.plant]
            path = "{{integrator}}"
        """

    cases = [
        ("connections = [{ from = 'plant.u', to = 'src.y' }]",
         "its causality is input, not output"),
        ("connections = [{ from = 'src.y', to = 'plant.y' }]",
         "its causality is output, not input"),
        ("connections = [{ from = 'src.n', to = 'plant.u' }]", "joins Integer to Real"),
        ("connections = [{ from = 'src.q', to = 'plant.u' }]", "has no variable 'q'"),
    ]
    for body, fragment in cases:
        assert fragment in error_of(bind, load_scenario(write_scenario(scen(body), standins)))
    text = scen("").replace('[fmus.plant]', "[start.src]\ny = 1.0\n[fmus.plant]")
    assert "cannot be set" in error_of(bind, load_scenario(write_scenario(text, standins)))
    text = scen("").replace('[fmus.plant]', "[start.src]\na = true\n[fmus.plant]")
    assert "src.a is Real" in error_of(bind, load_scenario(write_scenario(text, standins)))


def test_set_with_unknown_variable_fails_at_binding(standins, write_scenario):
    sc = load_scenario(write_scenario(loop_text(), standins))
    sc = with_overrides(sc, [parse_set("controller.c[1]=20")])
    assert "has no variable 'c[1]'" in error_of(bind, sc)


def test_gauss_seidel_order_derivation():
    assert gauss_seidel_order(["a", "b", "c"], [("c", "a"), ("a", "b")]) == ["c", "a", "b"]
    assert gauss_seidel_order(["a", "b"], []) == ["a", "b"]
    assert "loop through a, b" in error_of(gauss_seidel_order, ["a", "b", "c"],
                                           [("a", "b"), ("b", "a")])


def test_loop_without_declared_dependencies_needs_an_order(standins, write_scenario):
    text = """
        stop_time = 1.0
        connections = [{ from = "c.u", to = "f.u" }, { from = "f.y", to = "c.y" }]
        [fmus.c]
        path = "{gain}"
        [fmus.f]
        path = "{faulty}"
    """
    msg = error_of(bind, load_scenario(write_scenario(text, standins)))
    assert "cannot derive a Gauss-Seidel order" in msg and "order = [...]" in msg
    ok = text.replace("stop_time = 1.0", "stop_time = 1.0\norder = ['f', 'c']")
    assert bind(load_scenario(write_scenario(ok, standins))).order == ("f", "c")
    # Jacobi needs no order
    assert bind(load_scenario(write_scenario(text, standins)), algorithm="jacobi")


def test_source_without_inputs_steps_after_its_consumer(standins, write_scenario):
    text = """
        stop_time = 1.0
        connections = [{ from = "src.y", to = "plant.u" }]
        [fmus.src]
        path = "{source}"
        [fmus.plant]
        path = "{integrator}"
    """
    plan = bind(load_scenario(write_scenario(text, standins)))
    assert plan.order == ("plant", "src")
    # without a record section: every output, bare names where unique
    assert plan.columns == ["src.y", "n", "plant.y", "t_last"]



def test_relative_events_scale_the_start_value(standins, write_scenario):
    """``scale = {...}`` sets a variable to a factor of its start value: the scenario's [start]
    value, else the model's own start value."""
    text = loop_text(0.0, 1.0, 0.1, K=2.0) + (
        "\n[[events]]\ntime = 0.5\nscale = { \"controller.K\" = 3.0 }\n"
        "\n[[events]]\ntime = 0.7\nscale = { \"controller.K\" = 0.5, \"controller.r\" = 4.0 }\n")
    sc = load_scenario(write_scenario(text, standins))
    assert [(e.time, e.value, e.relative) for e in sc.events][:1] == [(0.5, 3.0, True)]
    plan = bind(sc)
    assert [(ev.target.name, ev.value) for ev in plan.events] == [("K", 6.0), ("K", 1.0),
                                                                  ("r", 4.0)]
    bad = text.replace('scale = { "controller.K" = 3.0 }', 'scale = { "controller.K" = "x" }')
    with pytest.raises(ScenarioError, match="must be a number"):
        load_scenario(write_scenario(bad, standins, name="bad.toml"))
