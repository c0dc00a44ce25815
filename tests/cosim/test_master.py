"""The FMPy master on stand-in FMUs, checked against closed forms.

Loop: controller u_k = -K (y_k - r) computed in doStep; plant x_(k+1) = x_k + h b u_k, y = x.
Gauss-Seidel (zero delay):  x_k = r + (x0 - r) (1 - K h b)^k,  u_k = -K (x_k - r).
Jacobi (one-step delay):    x_(k+1) = x_k + h b u_k,  u_k = -K (x_(k-1) - r),  u_0 = 0.
"""
import json
import math

import numpy as np
import pytest

from cosim.engine.run import run
from cosim.engine.recorder import CsvRecorder, read_result
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import load_scenario, with_overrides

from nfbc_testing.loops import loop_text

X0, R, H = 0.2, 1.0, 0.01


def run_text(text, standins, write_scenario, out, algorithm=None, engine="fmpy", **kw):
    sc = load_scenario(write_scenario(text, standins))
    if kw:
        sc = with_overrides(sc, **kw)
    outcome, summary = run(bind(sc, algorithm), out, engine=engine)
    return outcome, summary, read_result(out / "result.csv")


def jacobi_reference(n, K, b=1.0, x0=X0, r=R, h=H):
    x = np.empty(n)
    u = np.empty(n)
    x[0], u[0] = x0, 0.0
    for k in range(n - 1):
        u[k + 1] = -K * (x[k] - r)
        x[k + 1] = x[k] + h * b * u[k]
    return x, u


def test_gauss_seidel_has_zero_delay(standins, write_scenario, tmp_path):
    K = 3.0
    outcome, summary, res = run_text(loop_text(K=K), standins, write_scenario, tmp_path / "gs")
    assert outcome.status == "ok" and summary["order"] == ["controller", "plant"]
    k = np.arange(100)
    x = R + (X0 - R) * (1 - K * H) ** k
    assert len(res) == 100
    np.testing.assert_allclose(res["y"], x, rtol=0, atol=1e-13)
    np.testing.assert_allclose(res["u"], -K * (x - R), rtol=0, atol=1e-12)
    # the row holds the input in force over [t_k, t_k+1): connection identities hold exactly
    np.testing.assert_array_equal(res["u_in"], res["u"])
    np.testing.assert_array_equal(res["y_meas"], res["y"])


def test_jacobi_has_one_step_delay(standins, write_scenario, tmp_path):
    K = 3.0
    outcome, _, res = run_text(loop_text(K=K), standins, write_scenario, tmp_path / "j",
                               algorithm="jacobi")
    assert outcome.status == "ok"
    x, u = jacobi_reference(100, K)
    np.testing.assert_allclose(res["y"], x, rtol=0, atol=1e-13)
    np.testing.assert_allclose(res["u"], u, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res["u_in"], res["u"])


def test_time_comes_from_the_step_count(standins, write_scenario, tmp_path):
    t0, h = -0.5, 0.01
    _, summary, res = run_text(loop_text(t0=t0, t1=0.5, h=h), standins, write_scenario,
                               tmp_path / "neg")
    k = np.arange(100)
    assert summary["rows"] == 100 and summary["last_time"] == t0 + 99 * h
    np.testing.assert_array_equal(res["time"], t0 + k * h)
    # the plant received currentCommunicationPoint = t0 + k h (its doStep at row k-1)
    np.testing.assert_array_equal(res["t_last"][1:], t0 + k[:-1] * h)
    assert np.isnan(res["t_last"][0])
    assert res["time"][-1] != sum([h] * 99) + t0  # i.e. a running sum would differ


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_timed_parameter_event_takes_effect_at_its_step(standins, write_scenario, tmp_path,
                                                        algorithm):
    K = 3.0
    extra = """
        [[events]]
        time = 0.5
        set = { "controller.r" = 2.0 }
        [[events]]
        time = 0.705              # off the grid: applied at 0.71
        set = { "plant.b" = 0.5 }
    """
    text = loop_text(K=K).replace("[record]", extra + "\n[record]").replace(
        '"plant.t_last"]', '"plant.t_last", "controller.r", "plant.b"]')
    _, summary, res = run_text(text, standins, write_scenario, tmp_path / algorithm,
                               algorithm=algorithm)
    t = res["time"]
    assert [e["applied_at"] for e in summary["events"]] == [0.5, 0.71]
    np.testing.assert_array_equal(res["r"], np.where(np.arange(100) >= 50, 2.0, 1.0))
    np.testing.assert_array_equal(res["b"], np.where(np.arange(100) >= 71, 0.5, 1.0))
    # reference: the same recurrences with r and b switched at those steps
    x, u = np.empty(101), np.empty(101)
    x[0], u_prev = X0, 0.0
    for k in range(100):
        r = 2.0 if k >= 50 else 1.0
        b = 0.5 if k >= 71 else 1.0
        if algorithm == "gauss-seidel":
            u[k] = -K * (x[k] - r)
        else:
            u[k] = u_prev
            u_prev = -K * (x[k] - r)
        x[k + 1] = x[k] + H * b * u[k]
    np.testing.assert_allclose(res["y"], x[:100], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res["u"], u[:100], rtol=0, atol=1e-12)
    assert t[50] == 0.5


FAULTY = """
    stop_time = 2.0
    connections = [{{ from = "src.y", to = "f.u" }}]
    [fmus.src]
    path = "{{source}}"
    [fmus.f]
    path = "{{faulty}}"
    [start.f]
    mode = {mode}
    fail_at = 1.0
    [record]
    variables = ["f.y", "src.y", "f.u"]
"""


@pytest.mark.parametrize("mode, text", [(0, "stand-in refuses the step at t=1"),
                                        (1, "stand-in exploded at t=1")])
@pytest.mark.parametrize("algorithm, n_rows", [
    # order (f, src): the row of t = 1 still needed src's values when f failed
    ("gauss-seidel", 100),
    # the row is read before anyone steps: the row of t = 1 is kept
    ("jacobi", 101),
])
def test_fmu_failure_stops_cleanly_and_keeps_rows(standins, write_scenario, tmp_path, mode, text,
                                                  algorithm, n_rows):
    out = tmp_path / "fail"
    outcome, summary, res = run_text(FAULTY.format(mode=mode), standins, write_scenario, out,
                                     algorithm=algorithm)
    assert outcome.status == "error" and summary["status"] == "error"
    assert outcome.failed_instance == "f" and summary["failed_instance"] == "f"
    assert text in outcome.message and "fmi2DoStep" in outcome.message
    assert "t = 1" in outcome.message
    assert len(res) == n_rows and summary["rows"] == n_rows
    np.testing.assert_array_equal(res["time"], np.arange(n_rows) * 0.01)
    np.testing.assert_allclose(res["f.y"][1:], res["time"][1:], rtol=0, atol=1e-15)
    assert summary["steps_completed"] == 100
    saved = json.loads((out / "summary.json").read_text())
    assert saved["status"] == "error" and text in saved["message"]


def test_failing_fmu_alone_keeps_the_row_of_its_failure_time(standins, write_scenario, tmp_path):
    text = FAULTY.format(mode=0).replace('connections = [{ from = "src.y", to = "f.u" }]', "")
    text = text.replace('"src.y", ', "").replace('[fmus.src]\n    path = "{source}"\n', "")
    outcome, summary, res = run_text(text, standins, write_scenario, tmp_path / "alone")
    assert outcome.status == "error" and list(summary["fmus"]) == ["f"]
    assert len(res) == 101 and res["time"][-1] == 1.0


def test_failure_of_the_first_fmu_in_order_drops_the_incomplete_row(standins, write_scenario,
                                                                     tmp_path):
    scen = """
        stop_time = 2.0
        order = ["f", "plant"]
        connections = [{ from = "f.y", to = "plant.u" }]
        [fmus.f]
        path = "{faulty}"
        [fmus.plant]
        path = "{integrator}"
        [record]
        variables = ["f.y", "plant.y"]
    """
    outcome, summary, res = run_text(scen, standins, write_scenario, tmp_path / "first")
    assert outcome.status == "error"
    assert len(res) == 100 and res["time"][-1] == 0.99
    # jacobi reads the row before anyone steps, so it keeps the row of t = 1
    outcome, summary, res = run_text(scen, standins, write_scenario, tmp_path / "first_j",
                                     algorithm="jacobi")
    assert outcome.status == "error" and len(res) == 101


def test_source_is_sampled_at_t_k(standins, write_scenario, tmp_path):
    scen = """
        stop_time = 1.0
        connections = [{ from = "src.y", to = "plant.u" }]
        [fmus.src]
        path = "{source}"
        [fmus.plant]
        path = "{integrator}"
        [start.src]
        a = 1.5
        [record]
        variables = ["src.y", "plant.u", "plant.y", "src.n"]
        columns = { "src.y" = "f" }
    """
    for alg in ("gauss-seidel", "jacobi"):
        _, summary, res = run_text(scen, standins, write_scenario, tmp_path / alg, algorithm=alg)
        t = res["time"]
        f = 1.5 * np.sin(2.0 * t) + 0.5 * t
        np.testing.assert_allclose(res["f"], f, rtol=0, atol=1e-14)
        np.testing.assert_array_equal(res["u"], res["f"])
        np.testing.assert_allclose(res["y"], np.concatenate([[0.0], np.cumsum(H * f)[:-1]]),
                                   rtol=0, atol=1e-13)
        np.testing.assert_array_equal(res["n"], np.arange(len(t)))


def test_summary_contents(standins, write_scenario, tmp_path):
    text = loop_text().replace('y_d = "y_meas"', 'y_d = "y_meas"\nthreshold = 0.01')
    _, summary, _ = run_text(text, standins, write_scenario, tmp_path / "s")
    assert summary["status"] == "ok" and summary["engine"] == "fmpy"
    assert set(summary["versions"]) >= {"fmpy", "pythonfmu", "numpy", "python"}
    for name in ("plant", "controller"):
        assert len(summary["fmus"][name]["sha256"]) == 64
    m = summary["metrics"]
    assert m["rms_e"] == 0.0 and m["max_abs_u"] == pytest.approx(2.4)
    assert summary["wall_time_s"] > 0 and summary["real_time_factor"] > 0
    assert summary["start_values"]["controller.K"] == 3.0


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_summary_from_the_streamed_columns_equals_the_one_from_result_csv(
        standins, write_scenario, tmp_path, monkeypatch, algorithm):
    """The summary takes its columns from the recorder as the rows stream; the figures are those
    computed from result.csv read back (as before), exactly: metrics with a recovery after each
    event, and max |y| over the whole run (every row, as a study's divergence check reads it)."""
    import cosim.engine.recorder as recorder

    extra = """
        [[events]]
        time = 0.3
        set = { "controller.r" = 2.0 }
        [[events]]
        time = 0.6
        set = { "controller.r" = 0.5 }
    """
    text = loop_text(K=3.0, t1=2.0).replace("[record]", extra + "\n[record]").replace(
        'y_d = "y_meas"', 'y_d = "y_meas"\nthreshold = 0.02')
    _, streamed, res = run_text(text, standins, write_scenario, tmp_path / "stream",
                                algorithm=algorithm)

    class ReadBack(recorder.CsvRecorder):          # the former path: no column kept in memory
        def __init__(self, *a, **kw):
            super().__init__(*a, **{**kw, "keep": ()})

    monkeypatch.setattr(recorder, "CsvRecorder", ReadBack)
    _, read_back, _ = run_text(text, standins, write_scenario, tmp_path / "reread",
                               algorithm=algorithm)
    assert streamed["metrics"] == read_back["metrics"]
    assert [r["recovery_s"] for r in streamed["metrics"]["recovery"]] != [None, None]
    assert streamed["max_abs_y"] == read_back["max_abs_y"] == float(np.max(np.abs(res["y"])))
    assert streamed["y_finite"] is True
    assert (tmp_path / "stream" / "result.csv").read_bytes() == \
        (tmp_path / "reread" / "result.csv").read_bytes()


def test_recorder_writes_whole_rows_in_blocks(tmp_path):
    # long rows (30 columns of 17-digit values) do not reach the file between two flushes, so a
    # killed run never leaves a torn row; flush() and close() write what is pending
    rng = np.random.default_rng(3)
    cols = [f"c{j}" for j in range(30)]
    data = rng.standard_normal((25, 30)) * 10.0 ** rng.integers(-9, 9, (25, 30))
    data[3, 4], data[4, 5], data[6, 7] = math.nan, -0.0, math.inf
    rec = CsvRecorder(tmp_path, cols, flush_every=10)
    path = tmp_path / "result.csv"
    for k, row in enumerate(data[:15]):
        rec.write_row(0.01 * k, [*row[:-1], True] if k == 2 else row)
        assert path.read_text().count("\n") - 1 == 10 * ((k + 1) // 10)
    with pytest.raises(ValueError, match="29 values for 30 columns"):
        rec.write_row(1.0, data[0, :29])
    with pytest.raises(ValueError):
        rec.write_row(1.0, [*data[0, :29], "not a number"])
    rec.flush()
    assert path.read_text().count("\n") - 1 == 15 and rec.n_rows == 15
    for k, row in enumerate(data[15:], start=15):
        rec.write_row(0.01 * k, row)
    rec.close()
    lines = path.read_text().split("\n")
    assert lines[-1] == "" and len(lines) == 1 + 25 + 1
    expected = [[0.01 * k, *map(float, ([*row[:-1], True] if k == 2 else row))]
                for k, row in enumerate(data)]
    # each value reads back to the double written (bit for bit); a row with NaN or inf is repr's
    got = [[float(v) for v in line.split(",")] for line in lines[1:-1]]
    np.testing.assert_array_equal(np.array(got), np.array(expected))
    assert [np.signbit(v) for v in got[4]] == [np.signbit(v) for v in expected[4]]   # -0.0
    assert lines[1 + 3] == ",".join(map(repr, expected[3])) and "nan" in lines[1 + 3]
    assert rec.last_time == 0.01 * 24
    rec.flush()  # after close: nothing to do, no error


def test_recorder_flushes_every_n_rows(tmp_path):
    rec = CsvRecorder(tmp_path, ["a", "x[1]"], flush_every=3)
    for k in range(7):
        rec.write_row(0.1 * k, [k, 2.0 * k])
        on_disk = (tmp_path / "result.csv").read_text().splitlines()
        assert len(on_disk) - 1 == 3 * ((k + 1) // 3)
    rec.close()
    lines = (tmp_path / "result.csv").read_text().splitlines()
    assert lines[0] == '"time","a","x[1]"' and len(lines) == 8
    res = read_result(tmp_path)
    assert res["x[1]"][-1] == 12.0 and res["time"][3] == 0.1 * 3


@pytest.mark.parametrize("engine", ["fmpy", "libcosim"])
def test_interrupt_keeps_rows_and_marks_the_summary(standins, write_scenario, tmp_path, engine):
    def progress(k, n):
        if k == 30:
            raise KeyboardInterrupt

    plan = bind(load_scenario(write_scenario(loop_text(), standins)), "jacobi")
    outcome, summary = run(plan, tmp_path / engine, engine=engine, progress=progress)
    assert outcome.status == "interrupted" and summary["status"] == "interrupted"
    assert summary["steps_completed"] == 30
    res = read_result(tmp_path / engine)
    assert len(res) == 30  # rows 0 .. 29 (Jacobi reads row k before stepping)


def test_regression_fmu_message_attributed_by_instance_name(standins, write_scenario, tmp_path):
    """pythonfmu FMUs log through the callbacks of the FMU loaded last (here src, declared
    after f): the failure message must still be f's."""
    text = FAULTY.format(mode=0)
    src_block = '[fmus.src]\n    path = "{source}"\n'
    text = text.replace(src_block, "").replace("[start.f]", src_block + "    [start.f]")
    assert text.index("[fmus.f]") < text.index("[fmus.src]")
    out = tmp_path / "attr"
    outcome, summary, _ = run_text(text, standins, write_scenario, out)
    assert "stand-in refuses the step at t=1" in outcome.message
    assert summary["fmu_messages"][-1]["instance"] == "f"
    assert "[error] f logStatusError: stand-in refuses" in (out / "messages.log").read_text()


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("mode", [0, 1])
def test_prepared_fmi_calls_equal_fmpys_wrappers(standins, write_scenario, tmp_path, monkeypatch,
                                                 algorithm, mode):
    # batches of several types (Integer n and mode among Reals), a failure at t = 1: the master's
    # prepared calls and FMPy's wrappers (used when FMPy logs calls) give the same file and report
    from cosim.engine.instance import FmuInstance

    text = FAULTY.format(mode=mode).replace('variables = ["f.y", "src.y", "f.u"]',
                                            'variables = ["f.y", "src.n", "f.mode", "src.y", '
                                            '"f.u"]')
    assert '"src.n"' in text
    runs = {}
    for prepared in (True, False):
        if not prepared:
            monkeypatch.setattr(FmuInstance, "_fmi_functions", lambda self: None)
        out = tmp_path / str(prepared)
        outcome, summary, res = run_text(text, standins, write_scenario, out, algorithm=algorithm)
        runs[prepared] = ((out / "result.csv").read_bytes(), outcome.status, outcome.message,
                          summary["steps_completed"])
    assert runs[True] == runs[False]
    assert runs[True][1] == "error" and "fmi2DoStep" in runs[True][2]
    header = runs[True][0].decode().splitlines()[0]
    assert header == '"time","f.y","n","mode","src.y","u"'


# ---- the summary pairs values of the same sample ------------------------------------------------
def _echo_text(**kw) -> str:
    """The loop with the controller echoing its sample, u_k = y_k - 1 (K = -1, r = 1), and the
    metrics' y_d the controller's output: paired by sample, e = y_k - u_k = 1 in every row."""
    return loop_text(K=-1.0, **kw).replace('y_d = "y_meas"', 'y_d = "u"')


@pytest.mark.parametrize("algorithm,engine", [("gauss-seidel", "fmpy"), ("jacobi", "fmpy"),
                                              ("jacobi", "libcosim")])
def test_the_summary_pairs_y_with_the_controller_values_of_the_same_sample(
        standins, write_scenario, tmp_path, algorithm, engine):
    """With Jacobi (FMPy or libcosim) the row of t_k holds the controller's sample of t_(k-1)
    (read before its step): the metrics pair y(t_k) with the controller's sample of t_k, from the
    next row. Unpaired, e = y_k - u_(k-1) = 1 + (y_k - y_(k-1)) would be off by h |u| (1-2 %)."""
    if engine == "libcosim":
        pytest.importorskip("libcosimpy")
    outcome, summary, res = run_text(_echo_text(), standins, write_scenario,
                                     tmp_path / engine, algorithm=algorithm, engine=engine)
    assert outcome.status == "ok"
    lag = {"gauss-seidel": 0, "jacobi": -1}[algorithm]
    assert summary["sample_offsets"] == {"y": 0, "u": lag, "u_in": lag, "y_meas": 0,
                                         "t_last": 0}
    m = summary["metrics"]
    assert m["samples"] == 100 + lag                  # Jacobi: the last sample's u never read
    for key in ("rms_e", "max_abs_e", "rms_e_last_20s", "max_abs_e_last_20s"):
        if m[key] is not None:
            assert m[key] == pytest.approx(1.0, rel=0, abs=1e-12), key
    unpaired = res["y"] - res["u"]
    if lag:                                           # what the rows hold side by side
        assert np.max(np.abs(unpaired - 1.0)) > 1e-3


def test_sample_offsets_follow_variability_and_read_time():
    from types import SimpleNamespace

    from cosim.engine.algorithms import sample_offsets
    from cosim.scenarios.binding import VarRef

    def ref(inst, name, causality, variability):
        return VarRef(inst, name, 0, "Real", causality, variability)

    y = ref("plant", "y", "output", "continuous")
    u = ref("ctrl", "u", "output", "discrete")
    u_in = ref("plant", "u", "input", "continuous")
    k = ref("ctrl", "K", "parameter", "tunable")
    rec = (("y", y), ("u", u), ("u_in", u_in), ("K", k))
    conn = ((y, ref("ctrl", "y", "input", "continuous")), (u, u_in))
    gs = SimpleNamespace(algorithm="gauss-seidel", order=("ctrl", "plant"), connections=conn,
                         record=rec, rows_per_sample=1)
    assert sample_offsets(gs) == {"y": 0, "u": 0, "u_in": 0, "K": 0}
    gs_plant_first = SimpleNamespace(**{**vars(gs), "order": ("plant", "ctrl")})
    assert sample_offsets(gs_plant_first) == {"y": 1, "u": -1, "u_in": -1, "K": 0}
    jac = SimpleNamespace(**{**vars(gs), "algorithm": "jacobi"})
    assert sample_offsets(jac) == {"y": 0, "u": -1, "u_in": -1, "K": 0}
    # a sampled controller stepped at h = T/5: its last sample before an instant's row is 5 rows back
    jac5 = SimpleNamespace(**{**vars(jac), "rows_per_sample": 5})
    assert sample_offsets(jac5) == {"y": 0, "u": -5, "u_in": -5, "K": 0}
    assert sample_offsets(SimpleNamespace(**{**vars(gs), "rows_per_sample": 5})) == \
        {"y": 0, "u": 0, "u_in": 0, "K": 0}
