"""The libcosim engine against the FMPy master's Jacobi ordering, on stand-in FMUs."""
import numpy as np
import pytest

from cosim.engine.run import run
from cosim.engine.recorder import read_result
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import ScenarioError, load_scenario

from nfbc_testing.loops import loop_text

pytest.importorskip("libcosimpy")

EVENTS = """
    [[events]]
    time = 0.5
    set = { "controller.r" = 2.0 }
    [[events]]
    time = 0.705
    set = { "plant.b" = 0.5 }
"""


def both(text, standins, write_scenario, tmp_path):
    plan = bind(load_scenario(write_scenario(text, standins)), "jacobi")
    o1, s1 = run(plan, tmp_path / "fmpy", engine="fmpy")
    o2, s2 = run(plan, tmp_path / "libcosim", engine="libcosim")
    return (o1, s1, read_result(tmp_path / "fmpy")), (o2, s2, read_result(tmp_path / "libcosim"))


def assert_same(a, b, tol=1e-12):
    assert a.dtype.names == b.dtype.names and len(a) == len(b)
    np.testing.assert_array_equal(a["time"], b["time"])
    for name in a.dtype.names[1:]:
        np.testing.assert_allclose(b[name], a[name], rtol=0, atol=tol, err_msg=name)


@pytest.mark.parametrize("t0", [0.0, -0.3])
def test_closed_loop_with_events_matches_fmpy_jacobi(standins, write_scenario, tmp_path, t0):
    text = loop_text(t0=t0, t1=1.0).replace("[record]", EVENTS + "\n[record]").replace(
        '"plant.t_last"]', '"plant.t_last", "controller.r", "plant.b"]')
    (o1, s1, r1), (o2, s2, r2) = both(text, standins, write_scenario, tmp_path)
    assert o1.status == o2.status == "ok"
    assert s2["engine"] == "libcosim" and s2["algorithm"] == "jacobi"
    assert len(r1) == round((1.0 - t0) / 0.01)
    assert_same(r1, r2)
    # the event columns switch at the same row in both
    assert r2["r"][np.searchsorted(r2["time"], 0.5)] == 2.0


def test_open_chain_with_integer_output_matches(standins, write_scenario, tmp_path):
    text = """
        stop_time = 0.5
        connections = [{ from = "src.y", to = "plant.u" }]
        [fmus.src]
        path = "{source}"
        [fmus.plant]
        path = "{integrator}"
        [start.src]
        w = 7.0
        [[events]]
        time = 0.25
        set = { "src.a" = -2.0 }
        [record]
        variables = ["src.y", "plant.u", "plant.y", "src.n", "src.a"]
    """
    (_, _, r1), (_, _, r2) = both(text, standins, write_scenario, tmp_path)
    assert_same(r1, r2)
    np.testing.assert_array_equal(r2["n"], np.arange(50))


def test_failure_reported_with_the_fmu_message(standins, write_scenario, tmp_path):
    text = """
        stop_time = 2.0
        connections = [{ from = "src.y", to = "f.u" }]
        [fmus.src]
        path = "{source}"
        [fmus.f]
        path = "{faulty}"
        [start.f]
        fail_at = 1.0
        [record]
        variables = ["f.y", "src.y"]
    """
    (o1, _, r1), (o2, s2, r2) = both(text, standins, write_scenario, tmp_path)
    assert o2.status == "error" and s2["status"] == "error"
    assert o2.failed_instance == "f"
    assert "stand-in refuses the step at t=1" in o2.message
    assert len(r2) == len(r1) == 101
    assert_same(r1, r2)


def test_libcosim_refuses_gauss_seidel(standins, write_scenario, tmp_path):
    plan = bind(load_scenario(write_scenario(loop_text(), standins)))
    with pytest.raises(ScenarioError, match="Jacobi"):
        run(plan, tmp_path / "x", engine="libcosim")
