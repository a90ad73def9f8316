"""Identification from measured frequency responses: synthetic FRFs, simulated logs, the CLI."""

import json
import tomllib

import numpy as np
import pytest
from helpers import run

from compdesign import load_problem
from compdesign.errors import CompdesignError
from compdesign.model.compensator import Compensator
from compdesign.studies.calibrate import free_parameters, with_values
from compdesign.studies.identify import Experiment, fit_experiments, markdown, model_response, problem_text

DEVICE = ("manipulator.Mm", "manipulator.bm", "actuator.bandwidth_hz", "actuator.delay_s", "actuator.force_gain")
#: the device the tests' data come from (the fit starts from problems/y.toml and is not told these)
TRUTH = {
    "manipulator.Mm": 0.21,
    "manipulator.bm": 17.0,
    "actuator.bandwidth_hz": 22.0,
    "actuator.delay_s": 0.0035,
    "actuator.force_gain": 0.8,
}


def _synthetic(problem, space, truth: np.ndarray, kind: str, rel_error: float, seed: int) -> Experiment:
    """A measured response of ``kind`` made from the model at ``truth`` with log-normal noise of ``rel_error``."""
    f = np.geomspace(0.1, 60.0, 90)
    probe = Experiment(
        "synthetic",
        kind,
        "open",
        Compensator(1.0),
        f,
        np.ones(f.size, complex),
        np.full(f.size, rel_error),
        np.full(f.size, 0.99),
        np.ones(f.size, bool),
    )
    exact = model_response(problem, space, truth[None], probe)[0]
    rng = np.random.default_rng(seed)
    noisy = exact * np.exp(rel_error * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size)))
    return Experiment(
        f"synthetic-{kind}", kind, "open", Compensator(1.0), f, noisy, probe.error, probe.coherence, probe.used
    )


def test_synthetic_frfs_identify_the_truth_within_their_intervals():
    y = load_problem("y")
    space = free_parameters(y, DEVICE, {})
    truth = np.array([TRUTH[k] for k in DEVICE])
    exps = [_synthetic(y, space, truth, "transparency", 0.01, 1), _synthetic(y, space, truth, "loop", 0.01, 2)]
    result = fit_experiments(y, space, exps, starts=3)
    est = result.estimate
    assert all(s == "determined" for s in est.status)
    assert np.all(np.abs(est.values / truth - 1) < 0.02)
    # 95 % intervals: with 5 parameters, all inside is the usual outcome, and far outside never
    z = np.abs(np.log(est.values / truth)) / np.where(est.logarithmic, est.rse, est.std / est.values)
    assert np.all(z < 4.0)
    assert 0.5 < result.residual_rms[0]["rms_log_magnitude"] < 1.5  # residuals at the noise level


def test_a_parameter_the_data_do_not_see_is_reported_undetermined():
    y = load_problem("y")
    keys = (*DEVICE, "human.ka")  # the impedance transparency of open force control does not depend on the human
    space = free_parameters(y, keys, {})
    truth = np.array([*(TRUTH[k] for k in DEVICE), y.human.ka])
    result = fit_experiments(y, space, [_synthetic(y, space, truth, "transparency", 0.01, 3)], starts=2)
    status = dict(zip(result.estimate.keys, result.estimate.status))
    assert status["human.ka"] in ("undetermined", "on bound")
    assert status["manipulator.Mm"] == "determined"


def test_problem_file_says_where_each_value_came_from(tmp_path):
    y = load_problem("y")
    space = free_parameters(y, DEVICE, {})
    truth = np.array([TRUTH[k] for k in DEVICE])
    exps = [_synthetic(y, space, truth, "transparency", 0.01, 4), _synthetic(y, space, truth, "loop", 0.01, 5)]
    result = fit_experiments(y, space, exps, starts=2)
    text = problem_text(open(y.source, encoding="utf-8").read(), result, ["logs/human"])
    assert "Mm = " in text and "# identified from human: 95 % [" in text
    assert "[calibration.region]" in text
    path = tmp_path / "identified.toml"
    path.write_text(text)
    p = load_problem(path)
    assert p.manipulator.Mm == pytest.approx(float(result.estimate.values[0]), rel=1e-5)
    assert p.calibration.region["keys"] == list(DEVICE)
    assert "| `manipulator.Mm` |" in markdown(result, ["logs/human"])
    # a start problem without a [calibration] table gets one with the bounds
    bare = problem_text(tomllib_free_text(), result, ["logs/human"])
    (tmp_path / "bare.toml").write_text(bare)
    assert set(load_problem(tmp_path / "bare.toml").calibration.bounds) == set(DEVICE)


def tomllib_free_text() -> str:
    """problems/phi.toml's text: a problem without a [calibration] table, with an [actuator] table added."""
    text = open(load_problem("phi").source, encoding="utf-8").read()
    assert "[calibration]" not in text
    return text + "\n[actuator]\nbandwidth_hz = 20.0\ndelay_s = 0.003\nforce_gain = 0.9\n"


def test_read_experiment_needs_its_metadata(tmp_path):
    from compdesign.studies.identify import read_experiment

    with pytest.raises(CompdesignError, match="no logs"):
        read_experiment(tmp_path, 100.0)


# --------------------------------------------------------------------------- simulated logs
def _simulate(folder, excitation: str, duration: str = "30", trials: str = "2"):
    sets = [f"--set={k}={v}" for k, v in TRUTH.items()]
    out = run(
        "simulate",
        "--axis",
        "y",
        "--arch",
        "open",
        "--excitation",
        excitation,
        "--duration",
        duration,
        "--trials",
        trials,
        "--seed",
        "5",
        "--out",
        str(folder),
        "--quiet",
        *sets,
    )
    assert out.returncode == 0, out.stderr


@pytest.mark.slow
def test_simulated_logs_identify_every_determined_parameter_within_10_percent(tmp_path):
    _simulate(tmp_path / "human", "human-noise")
    _simulate(tmp_path / "loop", "loop-noise")
    out = run(
        "identify",
        str(tmp_path / "human"),
        str(tmp_path / "loop"),
        "--axis",
        "y",
        "--free",
        ",".join((*DEVICE, "human.kf")),
        "--out",
        str(tmp_path / "identified.toml"),
        "--json",
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert set(data) >= {"parameters", "intervals", "determined", "cost"}
    truth = {**TRUTH, "human.kf": load_problem("y").human.kf}
    determined = [k for k, d in data["determined"].items() if d]
    assert set(DEVICE) <= set(determined)
    for key in determined:
        assert abs(data["parameters"][key] / truth[key] - 1) < 0.10, (key, data["parameters"][key], truth[key])
    written = tomllib.loads((tmp_path / "identified.toml").read_text())
    assert written["manipulator"]["Mm"] == pytest.approx(data["parameters"]["manipulator.Mm"], rel=1e-5)
    for suffix in (".md", ".json", ".png"):
        assert (tmp_path / f"identified{suffix}").is_file()
    identified = load_problem(tmp_path / "identified.toml")
    assert identified.calibration.region is not None


def test_cli_identify_bad_input(tmp_path):
    out = run("identify", str(tmp_path), "--axis", "y", "--free", "manipulator.Mm")
    assert out.returncode == 2 and "no logs" in out.stderr and "Traceback" not in out.stderr
    out = run("identify", str(tmp_path), "--axis", "y", "--free", "manipulator.Mm", "--out", "x.json")
    assert out.returncode == 2 and "--out x.json" in out.stderr
    out = run("identify", str(tmp_path), "--axis", "y", "--free", "environment.Ze")
    assert out.returncode == 2 and "no bounds" in out.stderr


def test_with_values_keeps_the_problem_valid():
    y = load_problem("y")
    p = with_values(y, ["manipulator.Mm"], [0.25])
    assert p.manipulator.Mm == 0.25 and p.Ze == y.Ze


@pytest.mark.slow
def test_robust_design_on_the_identified_model_holds_on_the_truth(tmp_path):
    """design --robust calibration on the identified model keeps ≥ 90 % of the band of the nominal design made
    on the truth, verified on the truth, and meets every margin there."""
    from compdesign.analysis.evaluation import evaluate
    from compdesign.optimize import design
    from compdesign.studies.calibrate import robust_request, update_problem_text

    _simulate(tmp_path / "human", "human-noise", duration="60", trials="4")
    _simulate(tmp_path / "loop", "loop-noise", duration="60", trials="4")
    out = run(
        "identify",
        str(tmp_path / "human"),
        str(tmp_path / "loop"),
        "--axis",
        "y",
        "--free",
        ",".join(DEVICE),
        "--out",
        str(tmp_path / "identified.toml"),
        "--no-plot",
    )
    assert out.returncode == 0, out.stderr
    y = load_problem("y")
    truth_path = tmp_path / "truth.toml"
    truth_path.write_text(update_problem_text(open(y.source, encoding="utf-8").read(), TRUTH))
    truth, identified = load_problem(truth_path), load_problem(tmp_path / "identified.toml")

    def on_truth(comp):
        return evaluate(truth, "closed", comp, loops=("discrete",), verify=False).loops["discrete"]

    reference = on_truth(design(truth, "closed").compensator).band_hz[0]
    robust = design(identified, "closed", robust=robust_request(identified, 16, 1000, seed=0))
    assert robust.verified
    check = on_truth(robust.compensator)
    assert check.band_hz[0] >= 0.9 * reference
    assert (
        check.stable[0] and abs(check.gm_db[0]) >= robust.spec.min_gm_db and check.pm_deg[0] >= robust.spec.min_pm_deg
    )


@pytest.mark.slow
def test_identify_intervals_cover_the_truth_over_noise_realisations(tmp_path):
    """Monte Carlo over sensor-noise and excitation seeds: simulate → measure → identify. The 95 %
    intervals must contain the truth in about 95 % of the runs, with no systematic bias: before the
    model was averaged over each smoothed point's bins like the estimate, Mm came out 2.3 standard
    errors low on average (0.4 % of its value) and its interval held the truth in 30 % of 20 runs."""
    from compdesign.studies.identify import identify

    y = load_problem("y")
    truth = {**TRUTH, "human.kf": y.human.kf}
    z, covered = [], []
    for seed in range(6):
        folders = []
        for excitation in ("human-noise", "loop-noise"):
            folder = tmp_path / f"{seed}-{excitation}"
            sets = [f"--set={k}={v}" for k, v in TRUTH.items()]
            out = run(
                "simulate", "--axis", "y", "--arch", "open", "--excitation", excitation, "--duration", "60",
                "--trials", "4", "--seed", str(100 + seed), "--out", str(folder), "--quiet", *sets,
            )  # fmt: skip
            assert out.returncode == 0, out.stderr
            folders.append(folder)
        est = identify(y, folders, (*DEVICE, "human.kf")).estimate
        assert all(est.determined)
        t = np.array([truth[k] for k in est.keys])
        assert np.all(np.abs(est.values / t - 1) < 0.10)
        coord = np.where(est.logarithmic, np.log(est.values) - np.log(t), est.values - t)
        z.append(coord / np.sqrt(np.diag(est.covariance)))
        covered.append((est.low <= t) & (t <= est.high))
    z, covered = np.array(z), np.array(covered)
    assert covered.mean() >= 0.85  # pooled over 6 runs × 6 parameters
    assert np.all(covered.sum(axis=0) >= 4)  # every parameter: ≥ 4 of 6 (P < 0.3 % at 95 % coverage)
    assert np.all(np.abs(z.mean(axis=0)) < 1.0)  # no bias of a standard error or more
