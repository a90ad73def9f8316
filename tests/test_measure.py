"""Estimators and logs: Welch H1 against known systems, bad logs, the measure CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from compdesign.cli import main
from compdesign.measure import estimators as est
from compdesign.measure import simulate as sim
from compdesign.measure.logs import LogSet, Trial, read_logs
from compdesign.model.problem import load_problem


def _logset(columns: list[dict], T: float = 1e-3) -> LogSet:
    return LogSet("mem", tuple(Trial(f"trial{i}", c, T) for i, c in enumerate(columns)), None)


def _columns(x, y, T=1e-3, inject=None) -> dict:
    n = len(x)
    zero = np.zeros(n)
    return {
        "t_s": np.arange(n) * T,
        "x_m_m": x,
        "f_h_n": y,
        "f_d_n": zero,
        "u_n": zero,
        "inject": zero if inject is None else inject,
    }


def test_h1_recovers_a_known_filter_with_coherence_and_honest_bounds():
    from scipy.signal import freqz, lfilter

    rng = np.random.default_rng(0)
    b, a = [0.2, 0.1], [1.0, -0.7]
    trials = []
    for _ in range(4):
        x = rng.standard_normal(60_000)
        y = lfilter(b, a, x) + 0.05 * rng.standard_normal(x.size)
        trials.append(_columns(x, y))
    e = est.h1(_logset(trials), "x_m_m", "f_h_n", 4096)
    _, ref = freqz(b, a, worN=e.freq_hz, fs=1000.0)
    err = np.abs(e.h / ref - 1)
    low = e.freq_hz < 100
    assert np.all(e.coherence[low] > 0.95) and e.coherence[-1] < 0.9  # the filter's gain falls into the noise
    # the Bendat & Piersol bound covers the error: at most a few of the points fall outside 95 %
    assert np.mean(err > est.Z95 * e.error) < 0.1
    assert np.max(err[low]) < 0.05
    assert e.bins[0] == 1 and e.bins[-1] > 10  # smoothing merges bins only where they are dense


def test_corridor_band_interpolates_and_stops_at_low_coherence():
    f = np.array([0.1, 0.2, 0.4, 0.8, 1.6])
    mag = np.array([0.0, -1.0, -2.0, -4.0, -6.0])
    band, why = est.corridor_band(f, mag, np.ones(5, bool), 3.0)
    assert why == "corridor" and 0.4 < band < 0.8
    assert band == pytest.approx(np.exp(np.log(0.4) + 0.5 * np.log(2)))
    band, why = est.corridor_band(f, mag, np.array([True, True, False, True, True]), 3.0)
    assert (band, why) == (0.2, "coherence")


def test_sine_phasor_is_exact_over_non_integer_periods():
    t = np.arange(7_777) * 1e-3
    x = 0.3 * np.cos(2 * np.pi * 13.7 * t - 0.4) + 0.01 + 0.002 * t
    assert abs(est.sine_phasor(t, x, 13.7, 1.0) - 0.3 * np.exp(-0.4j)) < 1e-12


def test_transparency_estimate_matches_the_impedance_model():
    """phi, closed, the thesis's C_h2: 4 × 60 s of human-noise with default sensor noise."""
    problem = load_problem("phi")
    comp = problem.reference("closed")
    ctl = sim.controller_from_compensator(problem, "closed", comp)
    run = sim.simulate(problem, "closed", ctl, sim.parse_excitation("human-noise"), sim.Sensors(), 60.0, 4, seed=1)
    logs = _logset([run.trial_columns(i) for i in range(4)])
    model = est.ModelContext(problem, "closed", comp)
    m = est.measure_transparency(logs, "impedance", problem.Ze, model=model).to_dict()
    assert m["model"]["coherent_points"] > 50
    assert m["model"]["max_abs_error_db"] < 1.0 and m["model"]["max_abs_error_deg"] < 5.0
    assert abs(m["model"]["band_rel_error"]) < 0.1
    assert m["band_low_hz"] <= m["band_hz"] <= m["band_high_hz"]
    # the impedance band is far below the thesis definition's (35.6 Hz continuous)
    assert m["band_hz"] < 2.0


def test_margins_by_sine_experiments_match_the_exact_discrete_loop():
    from compdesign.analysis.evaluation import evaluate

    problem = load_problem("phi")
    comp = problem.reference("closed")
    ctl = sim.controller_from_compensator(problem, "closed", comp)
    m = est.measure_margins(problem, "closed", ctl, sim.Sensors.preset("off"))
    ref = evaluate(problem, "closed", comp, loops=("discrete",)).to_dict("phi")["loops"]["discrete"]
    assert abs(m.gm_db - ref["gm_db"]) < 0.5 and abs(m.pm_deg - ref["pm_deg"]) < 1.0
    assert m.experiments <= 20


def test_loop_estimate_and_where_its_phase_is_unusable():
    problem = load_problem("phi")
    comp = problem.reference("open")
    ctl = sim.controller_from_compensator(problem, "open", comp)
    run = sim.simulate(problem, "open", ctl, sim.parse_excitation("loop-noise"), sim.Sensors(), 40.0, 2, seed=2)
    logs = _logset([run.trial_columns(i) for i in range(2)])
    d = est.measure_loop(logs, segment_s=4.0, model=est.ModelContext(problem, "open", comp)).to_dict()
    f, usable = np.array(d["freq_hz"]), np.array(d["phase_usable"])
    err = np.abs(np.array(d["mag_db"]) - np.array(d["model"]["mag_db"]))
    assert usable[(f > 0.2) & (f < 100)].all() and err[usable].max() < 1.0
    assert d["unusable_hz"] and d["unusable_hz"][-1][1] == pytest.approx(f[-1])  # above the injected band
    # the same logs measure the thesis's G_transp = C*G_m: force received per environment force commanded at B
    t = est.measure_transparency(
        logs, "thesis", problem.Ze, segment_s=4.0, model=est.ModelContext(problem, "open", comp)
    )
    t = t.to_dict()
    assert t["estimator"] == est.ESTIMATORS[1] and abs(t["model"]["band_rel_error"]) < 0.1
    assert t["model"]["max_abs_error_db"] < 1.0 and t["model"]["max_abs_error_deg"] < 5.0


# --------------------------------------------------------------------------- logs and CLI
@pytest.fixture(scope="module")
def log_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("logs") / "phi-open"
    code = main(
        [
            "simulate",
            "--axis",
            "phi",
            "--arch",
            "open",
            "--excitation",
            "human-noise",
            "--duration",
            "20",
            "--trials",
            "2",
            "--seed",
            "1",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    return out


def test_simulate_writes_the_documented_schema(log_dir):
    logs = read_logs(log_dir)
    assert len(logs.trials) == 2 and logs.sample_period_s == pytest.approx(1e-3)
    meta = json.loads((log_dir / "simulation.json").read_text())
    assert meta["problem"]["hash"] and meta["excitation"]["kind"] == "human-noise" and meta["seed"] == 1
    units = ("s", "m", "m", "N", "N", "N", "m", "m or N")  # README, log schema
    names = ("t_s", "x_m_m", "x_h_m", "f_h_n", "f_d_n", "u_n", "x_hv_m", "inject")
    assert meta["columns"] == dict(zip(names, units))
    assert set(logs.trials[0].columns) == set(meta["columns"])


def test_measure_transparency_json(log_dir, capsys):
    assert main(["measure", "transparency", str(log_dir), "--json", "--segment", "8"]) == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("definition", "band_hz", "band_low_hz", "band_high_hz", "freq_hz", "mag_db", "phase_deg", "coherence"):
        assert key in d
    assert d["definition"] == "impedance" and len(d["freq_hz"]) == len(d["coherence"])
    assert (log_dir / "measure-transparency-impedance.png").is_file()


def test_csv_logs_are_accepted(log_dir, tmp_path, capsys):
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    for name in ("trial-001", "trial-002"):
        pcsv.write_csv(pq.read_table(log_dir / f"{name}.parquet"), tmp_path / f"{name}.csv")
    code = main(
        [
            "measure",
            "transparency",
            str(tmp_path),
            "--axis",
            "phi",
            "--arch",
            "open",
            "--json",
            "--segment",
            "8",
            "--no-plot",
        ]
    )
    assert code == 0
    assert json.loads(capsys.readouterr().out)["model"]["band_hz"] > 0


def _bad(tmp_path, edit) -> str:
    import pyarrow as pa
    import pyarrow.csv as pcsv

    n = 20_000
    cols = {
        "t_s": np.arange(n) * 1e-3,
        "x_m_m": np.sin(np.arange(n) * 0.01),
        "f_h_n": np.cos(np.arange(n) * 0.01),
        "f_d_n": np.zeros(n),
        "u_n": np.zeros(n),
        "inject": np.zeros(n),
    }
    edit(cols)
    pcsv.write_csv(pa.table(cols), tmp_path / "trial-001.csv")
    return str(tmp_path)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda c: c.pop("f_h_n"), "missing column f_h_n"),
        (lambda c: c["t_s"].__setitem__(slice(100, None), c["t_s"][100:] + 0.0004), "not uniformly sampled"),
        (lambda c: c["t_s"].__setitem__(50, c["t_s"][49]), "not strictly increasing"),
        (lambda c: c["x_m_m"].__setitem__(7, np.nan), "NaN"),
        (lambda c: [c.__setitem__(k, v[:1000]) for k, v in list(c.items())], "fewer than one Welch segment"),
    ],
)
def test_bad_logs_exit_2_with_one_line(tmp_path, capsys, edit, message):
    folder = _bad(tmp_path, edit)
    assert main(["measure", "transparency", folder, "--axis", "phi", "--arch", "open", "--no-plot"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("compdesign: ") and "\n" not in err and message in err


def test_trials_at_different_rates_are_refused(log_dir, tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    table = pq.read_table(log_dir / "trial-001.parquet")
    pcsv.write_csv(table, tmp_path / "a.csv")
    t = table.column("t_s").to_numpy() * 2
    pcsv.write_csv(table.set_column(0, "t_s", pa.array(t)), tmp_path / "b.csv")
    assert main(["measure", "transparency", str(tmp_path), "--axis", "phi", "--arch", "open", "--no-plot"]) == 2
    assert "share one rate" in capsys.readouterr().err


def test_unstable_simulation_exits_3(tmp_path, capsys):
    code = main(
        [
            "simulate",
            "--axis",
            "phi",
            "--arch",
            "closed",
            "--gain",
            "2025",
            "--zeros",
            "14,94",
            "--poles",
            "84,122",
            "--quiet",
            "--out",
            str(tmp_path / "u"),
        ]
    )
    assert code == 3
    assert "diverged" in capsys.readouterr().err
    assert not (tmp_path / "u").exists()


def test_measure_margins_json(capsys):
    code = main(["measure", "margins", "--axis", "phi", "--arch", "open", "--noise", "off", "--json"])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("gm_db", "gm_hz", "pm_deg", "pm_hz", "experiments"):
        assert key in d
    assert abs(d["model"]["gm_error_db"]) < 0.5 and abs(d["model"]["pm_error_deg"]) < 1.0


def test_voluntary_motion_makes_the_loop_phase_unusable_at_the_crossover():
    """The thesis found the loop-noise phase unusable; a person who does not hold still explains it."""
    problem = load_problem("phi")
    comp = problem.reference("closed")
    ctl = sim.controller_from_compensator(problem, "closed", comp)
    exc = sim.parse_excitation("loop-noise", motion_m=0.002)
    run = sim.simulate(problem, "closed", ctl, exc, sim.Sensors(), 40.0, 2, seed=2)
    d = est.measure_loop(_logset([run.trial_columns(i) for i in range(2)])).to_dict()
    f, usable = np.array(d["freq_hz"]), np.array(d["phase_usable"])
    assert not usable[(f > 1.0) & (f < 3.0)].any()  # the gain crossover is near 1.8 Hz
    assert usable[(f > 30) & (f < 150)].all()
    with pytest.raises(Exception, match="--motion"):
        sim.parse_excitation("human-noise", motion_m=0.001)


def test_margins_from_device_style_sine_logs():
    """Sine-experiment logs without a simulation.json: the frequency comes from the injected signal."""
    from compdesign.analysis.evaluation import evaluate

    problem = load_problem("phi")
    comp = problem.reference("open")
    ctl = sim.controller_from_compensator(problem, "open", comp)
    freqs = np.array([1.3, 1.8, 35.0, 45.0])
    run = sim.simulate(problem, "open", ctl, sim.parse_excitation("sine:1"), sim.Sensors(), 30.0, 4, freq_hz=freqs)
    assert est.sine_frequency(run.t_s, run.signals["inject"][0]) == pytest.approx(1.3, rel=1e-4)
    logs = [_logset([run.trial_columns(i)]) for i in range(4)]
    m = est.margins_from_logs(logs)
    ref = evaluate(problem, "open", comp, loops=("discrete",)).to_dict("phi")["loops"]["discrete"]
    assert m.experiments == 4
    assert abs(m.gm_db - ref["gm_db"]) < 0.5 and abs(m.pm_deg - ref["pm_deg"]) < 1.0


def test_crossings_skip_flat_brackets():
    """Two points at exactly the crossing value bracket nothing (no division by zero)."""
    pm, gm = est._crossings([1.0, 2.0, 4.0], np.array([0.0, 0.0, -3.0]), np.array([-90.0, -100.0, -120.0]))
    assert len(pm) == 1 and pm[0][1] == 1 and not gm
    task = est._Illinois(1.0, 2.0, 0.5, 0.5, 0.01)
    assert task.next_point() == pytest.approx(np.sqrt(2.0))
