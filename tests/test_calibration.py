"""Per-axis problems calibrated to the thesis's experiments; fit uncertainty and confidence regions."""

import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from compdesign import ProblemError, load_problem
from compdesign.model.problem import from_dict
from compdesign.studies.calibrate import (
    GM_TOL_DB,
    PM_TOL_DEG,
    calibrate,
    case_ok,
    free_parameters,
    global_search,
    measurement_consistency,
    region_scenarios,
    region_text,
    replace_region,
    report_cases,
    robust_request,
    update_problem_text,
)
from compdesign.studies.uncertainty import ParameterSpace, current_values, estimate, jacobian, region_draws

AXES = ("x", "y", "z")


#: the cases each committed fit reproduces within PM ±10°, GM ±3 dB. On X and Z the GM drop from A to B
#: that the thesis measured (13 and 12 dB) is far more than its C_h1 changes the loop near the phase
#: crossovers (~4 dB, flat phase): no plant of this model meets both; the fit splits the difference.
MEETS = {"x": "CD", "y": "ABCD", "z": "CD"}


@pytest.mark.parametrize("axis", AXES)
def test_stored_calibration_meets_the_required_fit(axis):
    """The committed problem files reproduce their cases within PM ±10°, GM ±3 dB (exact discrete loop)."""
    problem = load_problem(axis)
    cases = report_cases(problem, "ABCD")
    assert set(cases) == {"A", "B", "C", "D"}
    for case, c in cases.items():
        d = c["difference"]
        assert c["model"]["stable"], (axis, case)
        if case in MEETS[axis]:
            assert abs(d["pm_deg"]) <= PM_TOL_DEG, (axis, case, d)
            assert abs(d["gm_db"]) <= GM_TOL_DB, (axis, case, d)
            assert case_ok(c)
    if MEETS[axis] != "ABCD":  # the A/B conflict: the model's GM of A below the thesis's, of B above
        assert cases["A"]["difference"]["gm_db"] < 0 < cases["B"]["difference"]["gm_db"]
        gap = cases["B"]["difference"]["gm_db"] - cases["A"]["difference"]["gm_db"]
        assert 6.0 < gap < 10.0


@pytest.mark.parametrize("axis", AXES)
def test_axis_files_follow_table_3_1(axis):
    p = load_problem(axis)
    assert p.Ki == {"x": 15.0, "y": 30.0, "z": 50.0}[axis]
    if axis in ("x", "y"):
        assert p.Kp == 0.0
    assert p.reference("open").gain == {"x": 1.5, "y": 0.9, "z": 1.5}[axis]
    assert p.reference("closed").zeros == {"x": (7.7, 44.0), "y": (15.0, 30.0), "z": (9.5, 40.0)}[axis]


#: the thesis's chapter IV X-axis measurements (case text; its Table 4-2 is missing) and Table 4-1's bands:
#: case → (PM [deg], GM [dB], band [Hz]); C_h1x and C_h2x as printed in the case text
THESIS_X = {"A": (88.0, 26.0, 0.32), "B": (42.0, 13.0, 3.0), "C": (14.0, 7.0, 3.0), "D": (12.0, 12.0, 3.5)}
THESIS_X_COMPENSATORS = {"open": (1.5, (1.74, 38.5), (4.96, 27.1)), "closed": (1.015, (7.7, 44.0), (23.0, 19.2))}


def test_x_cases_match_the_thesis():
    """Every X target, compensator and loop setting is the thesis's (a transcription error would fake a conflict)."""
    x = load_problem("x")
    targets = x.calibration.targets
    assert set(targets) == set(THESIS_X)
    for case, (pm, gm, band) in THESIS_X.items():
        assert targets[case] == {"pm_deg": pm, "gm_db": gm, "band_hz": band}, case
    for arch, (gain, zeros, poles) in THESIS_X_COMPENSATORS.items():
        ref = x.reference(arch)
        assert (ref.gain, ref.zeros, ref.poles) == (gain, zeros, poles), arch
    assert (x.Kp, x.Ki, x.Ze, x.T) == (0.0, 15.0, 100.0, 0.001)  # Table 3-1, ch. III's spring, the 1 kHz loop


@pytest.mark.parametrize("axis", AXES)
def test_axis_files_carry_a_confidence_region(axis):
    region = load_problem(axis).calibration.region
    assert region is not None and region["keys"]
    cov = np.array(region["covariance"])
    assert cov.shape == (len(region["keys"]),) * 2


def test_measurements_checked_against_each_other_without_a_model():
    """Z: B's phase crossover at 2.8 Hz, where C_hz has ~0 phase and +4.15 dB, bounds A's GM by 12.15 dB; the
    thesis measured 20 dB (Table 4-4). Y has no such conflict."""
    z = {(c["at_case"], c["other_case"]): c for c in measurement_consistency(load_problem("z"))}
    assert z[("B", "A")]["compensator_db"] == pytest.approx(4.15, abs=0.01)
    assert z[("B", "A")]["inconsistent_by_db"] == pytest.approx(7.85, abs=0.01)
    assert all(c["inconsistent_by_db"] is None for k, c in z.items() if k != ("B", "A"))
    y = measurement_consistency(load_problem("y"))
    assert len(y) == 4 and all(c["inconsistent_by_db"] is None for c in y)
    assert measurement_consistency(load_problem("x")) == []  # the X text gives no crossover frequencies


# --------------------------------------------------------------------------- uncertainty
def _linear(a: np.ndarray, y: np.ndarray, low, high):
    """A linear fit r(θ) = A θ − y in a linear-coordinate space, solved exactly; (space, unit, jac, r)."""
    space = ParameterSpace(
        tuple(f"human.{k}" for k in ("Ma", "ba", "ka")[: a.shape[1]]), np.array(low, float), np.array(high, float)
    )
    theta = np.linalg.lstsq(a, y, rcond=None)[0]
    lo, span = space.scale()
    unit = (theta - lo) / span

    def fun_batch(u):
        return (lo + u * span) @ a.T - y

    return space, unit, jacobian(fun_batch, unit), fun_batch(unit[None])[0]


def test_estimate_is_the_gauss_newton_covariance_of_a_linear_fit():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(40, 3))
    y = a @ np.array([2.0, 3.0, 4.0]) + rng.normal(size=40)
    space, unit, jac, r = _linear(a, y, [1.0, 1.5, 2.0], [5.0, 6.0, 8.0])
    est = estimate(space, unit, jac, r)
    s2 = max(1.0, float(r @ r) / (40 - 3))
    assert np.allclose(est.covariance, s2 * np.linalg.inv(a.T @ a), rtol=1e-6)
    assert np.allclose(est.high - est.values, 1.959963984540054 * np.sqrt(np.diag(est.covariance)), rtol=1e-6)
    assert est.bound == ("", "", "")


def test_a_direction_the_data_cannot_see_is_undetermined_not_precise():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(200, 1))
    a = np.hstack([x, x, rng.normal(size=(200, 1))])  # only θ0 + θ1 is seen
    y = a @ np.array([2.0, 3.0, 4.0])
    space, unit, jac, r = _linear(a, y, [0.5, 0.5, 2.0], [4.5, 4.5, 8.0])
    est = estimate(space, unit, jac, r)
    assert est.status[0] == est.status[1] == "undetermined"
    assert np.isinf(est.std[:2]).all() and est.status[2] == "determined"
    assert est.low[0] == 0.5 and est.high[0] == 4.5  # the interval is the bounds, not a false precision


def test_a_value_on_its_bound_is_flagged_and_held():
    a = np.eye(2)
    space = ParameterSpace(("human.Ma", "human.ba"), np.array([1.0, 1.0]), np.array([3.0, 3.0]))
    unit = np.array([0.0, 0.5])  # Ma pushed to its low bound
    lo, span = space.scale()
    jac = a * span
    est = estimate(space, unit, jac, np.array([0.3, 0.0]))
    assert est.bound == ("low", "") and est.on_bound == ["human.Ma"]
    assert est.status[0] == "on bound" and est.covariance[0, 0] == 0.0


# --------------------------------------------------------------------------- fitting
def test_human_keys_take_their_bounds_from_the_literature_range():
    y = load_problem("y")
    space = free_parameters(y, ["manipulator.Mm", "human.Ma"], {"manipulator.Mm": (0.05, 2.0)})
    assert space.keys == ("manipulator.Mm", "human.Ma")
    assert tuple(space.low) == (0.05, 0.02) and tuple(space.high) == (2.0, 4.0)
    with pytest.raises(ProblemError, match="no bounds"):
        free_parameters(y, ["environment.Ze"], {})
    with pytest.raises(ProblemError, match="not a free parameter"):
        free_parameters(y, ["manipulator.Mm"], {"human.kf": (1.0, 2.0)})


def test_calibration_reports_uncertainty_bounds_and_leave_one_out():
    y = load_problem("y")
    result = calibrate(
        y, cases="AC", keys=["manipulator.Mm", "actuator.force_gain"], starts=2, bootstrap_samples=4, screen_samples=32
    )
    data = json.loads(json.dumps(result.to_dict()))
    assert data["fitted_cases"] == ["A", "C"] and set(data["cases"]) == {"A", "B", "C", "D"}
    assert data["cases"]["B"]["fitted"] is False
    assert set(data["leave_one_out"]) == {"A", "C"} and data["leave_one_out"]["A"]["fitted_on"] == ["C"]
    unc = data["uncertainty"]
    assert set(unc["intervals"]) == {"manipulator.Mm", "actuator.force_gain"}
    for key, (lo, hi) in unc["intervals"].items():
        assert lo <= data["parameters"][key] <= hi
    assert set(data["bootstrap"]["parameters"]) == set(unc["intervals"])


def test_cases_are_checked():
    with pytest.raises(ProblemError, match="no calibration.targets.E"):
        calibrate(load_problem("y"), cases="E")


# --------------------------------------------------------------------------- problem file and region
def _raw(axis="y"):
    return load_problem(axis).to_dict()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["calibration"]["bounds"].update({"manipulator.Mm": [2.0, 5.0]}), "outside [2.0, 5.0]"),
        (lambda d: d["calibration"]["bounds"].update({"manipulator.mass": [0.1, 1.0]}), "not a problem value"),
        (lambda d: d["calibration"]["bounds"].update({"manipulator.bm": [3.0, 1.0]}), "0 <= low < high"),
        (lambda d: d["calibration"].pop("bounds"), "calibration.bounds: missing"),
        (lambda d: d["calibration"]["targets"].update({"A": {}}), "targets.A: empty"),
        (lambda d: d["calibration"]["targets"].update({"E": {"pm_deg": 1.0}}), "unknown case"),
        (lambda d: d["calibration"]["targets"]["B"].update({"phase": 3.0}), "targets.B.phase: unknown key"),
        (lambda d: d["calibration"].update({"starts": 0}), "starts: must be a positive integer"),
        (lambda d: d["calibration"].update({"transparency": "wrong"}), "transparency: must be one of"),
        (lambda d: d["calibration"]["region"].update({"keys": ["manipulator.mass"]}), "region.keys"),
        (lambda d: d["calibration"]["region"].update({"covariance": [[1.0]]}), "region.covariance"),
        (lambda d: d["calibration"]["region"].update({"log": [1]}), "region.log"),
        (lambda d: d["calibration"]["region"].pop("low"), "region: missing low"),
        (lambda d: d["calibration"]["region"].update({"cases": ["E"]}), "region.cases: must be a list of cases"),
    ],
)
def test_bad_calibration_entries(mutate, message):
    raw = _raw()
    mutate(raw)
    with pytest.raises(ProblemError, match=re.escape(message)):
        from_dict(raw, "problems/y.toml")


def test_write_keeps_comments_and_round_trips(tmp_path):
    text = tmp_path / "p.toml"
    src = Path(load_problem("y").source).read_text(encoding="utf-8")
    new = update_problem_text(src, {"manipulator.Mm": 0.5, "actuator.delay_s": 0.004})
    assert "# inertia [kg]" in new and "Mm = 0.5" in new and "delay_s = 0.004" in new
    assert new.count("\n") == src.count("\n")
    text.write_text(new)
    p = load_problem(text)
    assert p.manipulator.Mm == 0.5 and p.actuator.delay_s == 0.004


def _estimate_of(problem, keys, cov_diag):
    space = free_parameters(problem, keys, {})
    unit = space.unit(np.array([float(problem.data[k.split(".")[0]][k.split(".")[1]]) for k in keys]))
    lo, span = space.scale()
    jac = np.diag(1.0 / np.sqrt(cov_diag)) * span  # coordinates' covariance = diag(cov_diag)
    return space, estimate(space, unit, jac, np.zeros(len(keys)))


def test_region_round_trips_and_scenarios_stay_inside_it(tmp_path):
    y = load_problem("y")
    keys = ["manipulator.Mm", "actuator.force_gain"]
    space, est = _estimate_of(y, keys, [0.04, 0.0025])
    src = Path(y.source).read_text(encoding="utf-8")
    text = replace_region(
        src, region_text(est, {k: (lo, hi) for k, lo, hi in zip(keys, space.low, space.high)}, "test")
    )
    assert text.count("[calibration.region]") == 1 and replace_region(text, "").count("[calibration.region]") == 0
    path = tmp_path / "y.toml"
    path.write_text(text)
    p = load_problem(path)
    draws = region_scenarios(p, 4000, seed=1)
    assert set(draws) == set(keys)
    log = np.array(p.calibration.region["log"])
    centre = np.array([y.manipulator.Mm, y.actuator.force_gain])
    c = np.column_stack([draws[k] for k in keys])
    z = np.where(log, np.log(c) - np.log(centre), c - centre)
    maha = np.sum(z**2 / np.array([0.04, 0.0025]), axis=1)
    assert maha.max() <= 5.9915 + 1e-9  # χ²₂ 95 % quantile: inside the ellipsoid
    assert np.all((c >= space.low) & (c <= space.high))
    assert 0.6 < np.var(z[:, 0]) / 0.04 < 0.95  # a normal truncated at its 95 % ellipsoid
    req = robust_request(p, 8, 1000, seed=0)
    assert req["range"] == "calibration" and len(req["scenarios"]["manipulator.Mm"]) == 8
    assert req["scenarios"]["manipulator.Mm"][0] == p.manipulator.Mm  # the nominal first
    assert len(req["population"]["actuator.force_gain"]) == 1000
    on_top = robust_request(p, 8, 1000, seed=0, human_range="literature")
    assert on_top["range"] == "calibration+literature" and "human.kf" in on_top["population"]


def test_likelihood_region_of_a_linear_fit_is_its_truncated_gaussian():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(12, 3)) * 20.0
    centre = np.array([0.4, 0.5, 0.6])

    def fun(u):  # linear residuals, optimum at `centre`, cov = (AᵀA)⁻¹
        return (u - centre) @ a.T

    draws, info = region_draws(fun, centre, 1.0, 2000, seed=1)
    excess = np.sum(fun(draws) ** 2, axis=1)
    assert excess.max() <= info["threshold"] == pytest.approx(7.8147, rel=1e-4)  # χ²₃ 95 %
    cov = np.linalg.inv(a.T @ a)
    z = np.linalg.solve(np.linalg.cholesky(cov), (draws - centre).T)
    ratio = np.var(z, axis=1)
    assert np.all((0.6 < ratio) & (ratio < 1.0))  # a normal cut at its 95 % ellipsoid: 0.84 each
    assert 0.1 < info["acceptance"] < 0.9


@pytest.mark.slow
def test_calibration_scenarios_are_consistent_with_the_fitted_cases():
    y = load_problem("y")
    region = y.calibration.region
    draws = region_scenarios(y, 64, seed=0)
    space = free_parameters(y, region["keys"])
    from compdesign.studies.calibrate import Fit

    fit = Fit(y, space, region["cases"], y.calibration.transparency)
    unit = np.array([space.unit(v) for v in np.column_stack([draws[k] for k in space.keys])])
    base = fit.fun(space.unit(current_values(y, space.keys)))
    s2 = base @ base / (base.size - space.dim)
    excess = np.sum(fit.residuals(unit) ** 2, axis=1) - base @ base
    assert excess.max() <= s2 * 18.307  # χ²₁₀ 95 %: every scenario explains the measurements
    lo, span = space.scale()
    spread = np.ptp(space.coordinates(np.column_stack([draws[k] for k in space.keys])), axis=0) / span
    assert spread.min() > 0.01  # not collapsed onto the optimum


def test_region_scenarios_need_a_region():
    with pytest.raises(ProblemError, match="no \\[calibration.region\\]"):
        region_scenarios(_without_region(), 4, 0)


def _without_region():
    raw = _raw()
    raw["calibration"].pop("region", None)
    return from_dict(raw, "problems/y.toml", "y")


# --------------------------------------------------------------------------- CLI
def test_cli_calibrate_writes_reports_and_the_region(tmp_path):
    prob = tmp_path / "y.toml"
    prob.write_text(Path(load_problem("y").source).read_text(encoding="utf-8"))
    out = run(
        "calibrate",
        "--problem",
        str(prob),
        "--cases",
        "A,C",
        "--free",
        "manipulator.Mm,actuator.force_gain",
        "--starts",
        "1",
        "--screen",
        "16",
        "--bootstrap",
        "0",
        "--no-validate",
        "--out",
        str(tmp_path),
        "--write",
    )
    assert out.returncode in (0, 1), out.stderr
    data = json.loads((tmp_path / "calibration-y.json").read_text())
    assert data["fitted_cases"] == ["A", "C"] and set(data["cases"]) == {"A", "B", "C", "D"}
    assert "| A | yes | PM |" in (tmp_path / "calibration-y.md").read_text()
    p = load_problem(prob)  # still a valid problem after --write
    assert set(p.calibration.region["keys"]) <= {"manipulator.Mm", "actuator.force_gain"}
    assert p.calibration.region["cases"] == ["A", "C"]  # designs sample this fit's likelihood region
    assert tomllib.loads(prob.read_text())["manipulator"]["Mm"] == pytest.approx(
        data["parameters"]["manipulator.Mm"], rel=1e-5
    )


def test_cli_calibrate_flags_values_on_a_bound(tmp_path):
    prob = tmp_path / "y.toml"
    prob.write_text(Path(load_problem("y").source).read_text(encoding="utf-8"))
    out = run(
        "calibrate",
        "--problem",
        str(prob),
        "--cases",
        "C",
        "--free",
        "actuator.force_gain",
        "--bounds",
        "actuator.force_gain=0.9:0.95",
        "--starts",
        "1",
        "--screen",
        "8",
        "--bootstrap",
        "0",
        "--no-validate",
        "--out",
        str(tmp_path),
    )
    data = json.loads((tmp_path / "calibration-y.json").read_text())
    assert data["on_bound"] == {"actuator.force_gain": data["uncertainty"]["on_bound"]["actuator.force_gain"]}
    assert "on a bound: actuator.force_gain" in out.stderr
    assert "**On a bound:**" in (tmp_path / "calibration-y.md").read_text()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--cases", "A,Q"], "--cases expects"),
        (["--bounds", "manipulator.Mm=1"], "expected KEY=LOW:HIGH"),
        (["--free", "environment.Ze"], "no bounds"),
        (["--bootstrap", "1"], "--bootstrap 1"),
    ],
)
def test_cli_calibrate_bad_flags(args, message, tmp_path):
    out = run("calibrate", "--axis", "y", "--out", str(tmp_path), *args)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []


def test_cli_calibrate_needs_a_calibration_table(tmp_path):
    out = run("calibrate", "--axis", "phi", "--out", str(tmp_path))
    assert out.returncode == 2
    assert "no [calibration] table" in out.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.parametrize("axis", AXES)
def test_calibration_from_scratch_meets_the_requirement(axis):
    result = calibrate(load_problem(axis), seed=1, bootstrap_samples=0, validate=False)
    assert set(result.fitted) == {"A", "B", "C", "D"}
    assert result.passed == (MEETS[axis] == "ABCD")
    assert all(case_ok(result.cases[c]) for c in MEETS[axis])


@pytest.mark.slow
def test_design_robust_calibration_holds_on_every_scenario(tmp_path):
    out = run(
        "design",
        "--axis",
        "y",
        "--arch",
        "closed",
        "--robust",
        "calibration",
        "--scenarios",
        "8",
        "--out",
        str(tmp_path),
        "--json",
        "--no-plot",
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["robust"]["range"] == "calibration"
    assert data["robust"]["design_scenarios"]["fraction_meeting_constraints"] == 1.0
    assert data["robust"]["fresh_sample"]["samples"] == 1000


def test_global_search_reports_the_point_it_found():
    """A tiny search: its largest violation is the one of its own point, and no worse than the problem's values."""
    x = load_problem("x")
    space = free_parameters(x)
    found, unit = global_search(x, space, "AB", generations=2, seed=0, population=2, polish_iterations=3)
    again = report_cases(from_dict_values(x, found.values), "AB", "AB")
    worst = max(abs(again[c]["difference"][k]) / tol for c in "AB" for k, tol in (("pm_deg", 10), ("gm_db", 3)))
    assert found.worst == pytest.approx(worst, rel=1e-9)
    start = report_cases(x, "AB", "AB")
    at_start = max(abs(start[c]["difference"][k]) / t for c in "AB" for k, t in (("pm_deg", 10), ("gm_db", 3)))
    assert found.worst <= at_start * (1 + 1e-9)  # the problem's own values are a member
    assert np.allclose(space.values(unit[None])[0], list(found.values.values()))
    assert found.to_dict()["consistent"] == (found.worst <= 1.0)


def from_dict_values(problem, values):
    from compdesign.studies.calibrate import with_values

    return with_values(problem, list(values), list(values.values()))


@pytest.mark.slow
def test_x_cases_are_inconsistent_under_the_model():
    """The whole physical box searched: A and B together with C and D miss the requirement; each pair alone meets it.

    The same search budget finds points meeting PM ±10°/GM ±3 dB on A,B and on C,D, so it can find one when
    one exists; on all four its best point violates the requirement by more than 15 %.
    """
    x = load_problem("x")
    space = free_parameters(x)
    for pair in ("AB", "CD"):
        found, _ = global_search(x, space, pair, generations=40, seed=0, population=8)
        assert found.consistent, (pair, found.worst)
    found, _ = global_search(x, space, "ABCD", generations=40, seed=0, population=8)
    assert found.worst > 1.15


def test_unit_box_corners_map_inside_the_bounds():
    """exp(ln 20) is 19.999999999999996: a value at a logarithmic bound must still be inside it."""
    from compdesign.studies.calibrate import free_parameters

    space = free_parameters(load_problem("x"))
    corners = space.values(np.stack([np.zeros(space.dim), np.ones(space.dim)]))
    assert np.all((space.low <= corners) & (corners <= space.high))
    assert np.allclose(corners, np.stack([space.low, space.high]), rtol=1e-12, atol=0)
