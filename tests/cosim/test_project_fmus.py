"""The shipped scenarios against the project's real FMUs, built into a temporary directory."""
import numpy as np
import pytest

from cosim.engine.run import run
from cosim.engine.recorder import read_result
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import load_scenario, with_overrides


@pytest.fixture(scope="session")
def project_root(project_dist):
    """A directory with dist/ holding the session's project FMUs (the scenarios' relative paths),
    as ``build_fmus`` of the plant and the controller writes it."""
    return project_dist("plant", "controller", packages=True)


@pytest.mark.parametrize("name", ["paper-payload", "paper-100s"])
def test_shipped_scenarios_bind_to_the_real_fmus(project_root, name):
    plan = bind(load_scenario(name, root=project_root))
    assert plan.order == ("controller", "plant")
    assert {"y", "y_d", "u", "m_p", "x[1]", "x_hat[1]"} <= set(plan.columns)
    events = [(e.t_applied, e.target.qualified, e.value) for e in plan.events]
    assert events == ([(15.0, "plant.m_p", 4.0), (25.0, "plant.m_p", 1.0)]
                      if name == "paper-payload" else [])


def test_real_loop_runs_and_engines_agree(project_root, tmp_path):
    sc = with_overrides(load_scenario("paper-payload", root=project_root), stop_time=0.5)
    gs, _ = run(bind(sc), tmp_path / "gs")
    assert gs.status == "ok", gs.message
    plan = bind(sc, "jacobi")
    o1, _ = run(plan, tmp_path / "fmpy")
    o2, _ = run(plan, tmp_path / "libcosim", engine="libcosim")
    assert o1.status == o2.status == "ok", (o1.message, o2.message)
    a, b = read_result(tmp_path / "fmpy"), read_result(tmp_path / "libcosim")
    n = int(round((sc.stop_time - sc.start_time) / sc.step))     # commissioning from -10 s included
    assert len(a) == len(b) == n == 1050
    for name in ("y", "u", "x[1]", "x_hat[1]"):
        np.testing.assert_allclose(b[name], a[name], rtol=1e-9, atol=1e-12, err_msg=name)


@pytest.fixture(scope="module")
def paper_runs(project_root, tmp_path_factory):
    """Both paper scenarios through the FMPy master (Gauss-Seidel) from the two FMUs."""
    runs = {}
    for name in ("paper-payload", "paper-100s"):
        out = tmp_path_factory.mktemp(name)
        outcome, _ = run(bind(load_scenario(name, root=project_root)), out)
        assert outcome.status == "ok", outcome.message
        runs[name] = read_result(out)
    return runs


def test_fmu_loop_reproduces_the_in_process_closed_loop(paper_runs):
    """The wrappers add nothing and lose nothing: y of the FMU co-simulation equals the core's."""
    from cosim.simulate import simulate

    ref = simulate("a")
    csv = paper_runs["paper-payload"]
    n = len(csv)
    assert n == 5000
    np.testing.assert_allclose(csv["time"], ref["t"][:n], rtol=0, atol=1e-9)
    assert np.max(np.abs(csv["y"] - ref["y"][:n])) <= 1e-9
    assert np.max(np.abs(csv["u"] - ref["u"][:n])) <= 1e-9


def _e_u(csv, t0=0.0, t1=np.inf):
    m = (csv["time"] >= t0 - 1e-9) & (csv["time"] <= t1 + 1e-9)
    return csv["time"][m], (csv["y"] - csv["y_d"])[m], csv["u"][m]


def test_paper_scenarios_through_fmpy_meet_the_tracking_figures(paper_runs):
    """Metrics recomputed here from result.csv (not read from summary.json)."""
    from cosim.engine import metrics

    a = paper_runs["paper-payload"]
    t, e, u = _e_u(a, 0.0)
    assert metrics.rms(e) <= 0.015
    assert metrics.max_abs(u) <= 15.0
    for rec in metrics.recovery_times(t, e, [15.0, 25.0], threshold=0.05):
        assert rec is not None and rec <= 1.0
    b = paper_runs["paper-100s"]
    _, e, u = _e_u(b, 50.0)
    assert metrics.rms(e) <= 3e-3
    assert metrics.max_abs(e) <= 0.015
    assert metrics.chatter(u) <= 0.02
    assert metrics.max_abs(_e_u(b, 0.0)[2]) <= 5.0


def test_plant_row_read_at_the_start_of_the_step_changes_nothing(project_root, tmp_path,
                                                                 monkeypatch):
    """The plant declares no direct feedthrough (ModelStructure dependencies=""): its row values are
    read once at the start of the step and serve the connection y -> controller.y too. The file is
    the same, byte for byte, as with the two reads at their own points, through a payload event."""
    import cosim.engine.fmpy_engine as fmpy_engine
    from cosim.engine import algorithms

    sc = with_overrides(load_scenario("paper-payload", root=project_root), stop_time=15.5)
    plan = bind(sc)
    w = algorithms.wiring(plan)
    assert algorithms.early_readers(plan, w, algorithms.post_step_readers(plan)) == {"plant"}
    run(plan, tmp_path / "early")
    monkeypatch.setattr(fmpy_engine, "early_readers", lambda *a: set())
    run(plan, tmp_path / "late")
    early = (tmp_path / "early" / "result.csv").read_bytes()
    assert early == (tmp_path / "late" / "result.csv").read_bytes()
    assert len(early.splitlines()) == 1 + 2550


def test_recording_an_input_that_the_step_sets_keeps_the_late_read(project_root):
    """plant.u is set by the connection from the controller: the plant's row must be read after
    it, so the plant is not an early reader."""
    from cosim.engine import algorithms

    sc = load_scenario("paper-100s", root=project_root)
    sc = type(sc)(**{**sc.__dict__, "record": type(sc.record)(
        variables=sc.record.variables + (("plant", "u"),))})
    plan = bind(sc)
    w = algorithms.wiring(plan)
    assert algorithms.early_readers(plan, w, algorithms.post_step_readers(plan)) == set()


def test_prepared_read_of_a_mixed_batch_equals_fmpys(project_root):
    """A batch of Reals and an Integer in its own order (as a connection of mixed types is read):
    the prepared call gives FMPy's values and types."""
    import math

    from cosim.engine.algorithms import wiring
    from cosim.engine.instance import FmuInstance, LogRouter

    plan = bind(load_scenario("paper-100s", root=project_root))
    batch = wiring(plan).rec["controller"]
    assert {r.type for r in batch.refs} == {"Real", "Integer"}
    inst = FmuInstance("controller", plan.models["controller"], LogRouter([]))
    try:
        inst.instantiate()
        inst.slave.setupExperiment(startTime=-10.0)
        inst.slave.enterInitializationMode()
        inst.slave.exitInitializationMode()
        inst.initialized = True
        for k in range(5):
            inst.do_step(-10.0 + 0.01 * k, 0.01)
        got, expected = inst.reader(batch)(0.0), inst.get(batch, 0.0)
    finally:
        inst.close()
    assert [type(v) for v in got] == [type(v) for v in expected]
    assert all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in zip(got, expected))
    assert len(got) == len(batch.refs)
