"""Coverage-constrained robust design: stable everywhere, margins on a required share, verified on fresh humans."""

import math

import numpy as np
import pytest

from compdesign.model.ranges import SampleSpace, load_ranges
from compdesign.optimize import design
from compdesign.optimize.coverage import (
    NO_BAND,
    PEAK,
    SLACK_BETA,
    VALIDATION_BETA,
    CoverageObjective,
    candidate_figures,
    choose,
    fresh_bound,
    required_count,
)
from compdesign.optimize.robust import (
    SHORT,
    UNSTABLE,
    VALIDATION_SAMPLES,
    _binomial_cdf,
    population_check,
    scenario_request,
)
from compdesign.optimize.spec import Assessment
from compdesign.optimize.tradeoff import tradeoff


def literature(problem, scenarios, coverage, seed=0, validation=0):
    """The literature request; without the validation stage unless ``validation`` humans are asked for."""
    return scenario_request(problem, "literature", scenarios, 1000, seed, coverage, validation_samples=validation)


def test_required_count_is_the_binomial_slack_above_the_coverage():
    """m is the fewest kept that a range covered only c reaches with probability ≤ SLACK_BETA."""
    m = required_count(256, 0.75)
    assert m > 0.75 * 256
    assert 1 - _binomial_cdf(256, m - 1, 0.75) <= SLACK_BETA < 1 - _binomial_cdf(256, m - 2, 0.75)
    assert m == 198  # SLACK_BETA = 0.25: 77.3 % of 256
    assert required_count(256, 1.0) == 256 and required_count(64, 1.0) == 64
    # more scenarios: less slack as a fraction
    assert required_count(1024, 0.75) / 1024 < m / 256 and required_count(1024, 0.75) > 768


def test_fresh_bound_is_the_clopper_pearson_lower_bound():
    from scipy.special import betainc

    # the bound L solves P(Binomial(1000, L) ≥ 787) = I_L(787, 214) = 0.01
    assert betainc(787, 214, fresh_bound(787, 1000, 0.01)) == pytest.approx(0.01, rel=1e-9)
    assert fresh_bound(0, 1000) == 0.0
    lows = [fresh_bound(k, 1000) for k in (700, 750, 800, 1000)]
    assert lows == sorted(lows) and lows[-1] < 1.0 and lows[2] < 0.8


def test_validation_choice_is_the_best_objective_whose_bound_keeps_the_coverage():
    """choose(): among stable candidates with Clopper–Pearson bound ≥ c, the largest objective; None if none."""
    rng = np.random.default_rng(3)
    n, c = 400, 0.75
    # within fractions falling and bands widening along the steps, as along a trade-off direction
    steps = [(0.83, 1.0, True), (0.80, 1.1, True), (0.79, 1.3, False), (0.785, 1.2, True), (0.76, 1.4, True)]
    cands = []
    for within, scale, stable in steps:
        meets = np.arange(n) < round(within * n)
        cands.append(candidate_figures(scale * rng.uniform(1, 3, n), meets, stable, 0.05))
    bounds = [x["bound"] for x in cands]
    assert bounds == [fresh_bound(round(w * n), n, VALIDATION_BETA) for w, _, _ in steps]
    assert bounds[0] > bounds[1] > c and bounds[3] >= c > bounds[4]  # 0.76 of 400: bound below 0.75
    assert cands[2]["objective_hz"] > cands[3]["objective_hz"] > cands[1]["objective_hz"]
    chosen = choose(cands, c)
    assert chosen == 3  # the unstable one (2) and the one below the bound (4) are passed over despite wider bands
    eligible = [i for i, x in enumerate(cands) if x["stable"] and x["bound"] >= c]
    assert cands[chosen]["bound"] >= c and all(
        cands[chosen]["objective_hz"] >= cands[i]["objective_hz"] for i in eligible
    )
    assert cands[0]["objective_hz"] == pytest.approx(cands[0]["band_quantile_hz"] + cands[0]["band_median_hz"])
    assert choose(cands, 0.9) is None  # no candidate certifies 90 %: the caller keeps t = 0


def _assessment(band, violation, stable, peak_db=0.0):
    band, violation = (np.asarray(x, float) for x in (band, violation))
    stable = np.asarray(stable, bool)
    return Assessment(band, band * 0, band * 0, stable, band * 0 + peak_db, violation + 100.0 * ~stable)


def test_objective_ranks_unstable_then_peak_then_no_band_then_shortfall_then_band():
    obj = CoverageObjective(required=3, band_quantile=0.05, max_gain_db=20.0)
    ok = _assessment([5, 6, 7, 8, 1], [0, 0, 0, 0, 9.0], [1, 1, 1, 1, 1])
    assert obj.shortfall(ok) == 0.0  # four of five keep the margins, three required
    assert obj.merit(ok) < 0 and obj.merit(ok) == pytest.approx(-obj.value(ok))
    # the quantile counts every scenario, also the one missing its margins (band 1 Hz)
    assert obj.value(ok) < obj.value(_assessment([5, 6, 7, 8, 9], [0, 0, 0, 0, 9.0], [1, 1, 1, 1, 1]))
    short = _assessment([5, 6, 7, 8, 9], [0, 2.0, 3.0, 0, 9.0], [1, 1, 1, 1, 1])
    assert obj.shortfall(short) == pytest.approx(2.0)  # the sum of the three smallest
    assert obj.merit(short) == pytest.approx(SHORT + 2.0)
    nominal = _assessment([5, 6, 7, 8, 9], [1.5, 0, 0, 0, 0], [1, 1, 1, 1, 1])
    assert obj.shortfall(nominal) == pytest.approx(1.5)  # the nominal always keeps its margins
    noband = _assessment([0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1])
    assert obj.merit(noband) == pytest.approx(SHORT + NO_BAND) and obj.merit(noband) > obj.merit(short)
    loud = _assessment([5, 6, 7, 8, 9], [0.5] * 5, [1, 1, 1, 1, 1], peak_db=20.5)
    assert obj.merit(loud) == pytest.approx(SHORT + PEAK * 1.5 + 0.5 + 1.5) and obj.merit(loud) > obj.merit(noband)
    unstable = _assessment([5, 6, 7, 8, 9], [0, 0, 0, 0, 0], [1, 1, 0, 1, 1])
    assert obj.merit(unstable) >= UNSTABLE > obj.merit(loud)
    # the penalised merit is continuous across the margins
    assert obj.penalised(short) == pytest.approx(-obj.value(short) + 0.02 * 2.0)


def test_coverage_design_keeps_the_required_scenarios_and_reports_fresh_bounds(phi):
    r = design(phi, "closed", robust=literature(phi, 16, 0.5))
    rob, bound = r.robust, r.robust["scenario_bound"]
    m = required_count(16, 0.5)
    assert r.solver["search"] == "coverage" and r.solver["required_scenarios"] == m
    assert bound["discarded"] == 16 - m and rob["required_scenario_fraction"] == m / 16
    assert r.verified and r.status == "optimal"
    assert rob["design_scenarios"]["fraction_stable"] == 1.0
    assert rob["design_scenarios"]["fraction_meeting_constraints"] >= m / 16
    fresh = rob["fresh_sample"]
    assert r.verification["checks"]["fresh_coverage"] and fresh["fraction_meeting_constraints"] >= 0.5
    assert 0 < fresh["coverage_lower_bound"] < fresh["fraction_meeting_constraints"]
    assert fresh["band_min_hz"] <= fresh["band_p5_hz"] <= fresh["band_p25_hz"] <= fresh["band_median_hz"]


def test_validation_stage_settles_the_design_on_its_own_humans(phi):
    """The design is the chosen step's, whose figures are those of its validation humans; the bound replaces the count."""
    request = literature(phi, 16, 0.5, validation=300)
    r = design(phi, "closed", robust=request)
    val = r.robust["validation"]
    assert val["samples"] == 300 and val["seed"] == request["validation_seed"] != request["fresh_seed"]
    assert val["direction_coverage"] == 0.25 and [c["step"] for c in val["candidates"]] == val["steps"]
    chosen = next(c for c in val["candidates"] if c["step"] == val["chosen_step"])
    assert val["bound_met"] and chosen["stable"] and chosen["bound"] >= 0.5
    assert chosen == val["candidates"][choose(val["candidates"], 0.5)]
    # the result's compensator on the validation humans gives the chosen candidate's figures
    check = population_check(phi, r.spec, r.compensator, request["validation"])
    assert check["fraction_meeting_constraints"] == pytest.approx(chosen["within"])
    assert "validation_coverage" in r.verification["checks"] and "scenario_coverage" not in r.verification["checks"]
    assert r.verified == all(r.verification["checks"].values())


@pytest.mark.slow
def test_validation_steps_on_two_cores_are_the_serial_steps(phi):
    """The validation's upper steps in a forked worker give the figures and the choice of the in-process run."""
    from compdesign._util import fork_workers, spare_core

    with fork_workers():
        if not spare_core():
            pytest.skip("needs os.fork and two cores")
    request = literature(phi, 16, 0.5, validation=300)
    serial = design(phi, "closed", robust=request)
    with fork_workers():
        parallel = design(phi, "closed", robust=request)
    a, b = serial.robust["validation"], parallel.robust["validation"]
    assert a["candidates"] == b["candidates"] and a["chosen_step"] == b["chosen_step"]
    assert serial.compensator == parallel.compensator


def test_coverage_curve_says_where_a_coverage_is_unattainable(phi):
    """No compensator keeps the margins of every literature human: that point is reported, not fatal."""
    curve = tradeoff(phi, "closed", "coverage", [0.5, 1.0], robust=literature(phi, 16, 0.5))
    low, full = curve.points
    assert low.verified and low.fresh["fraction_meeting_constraints"] >= 0.5 and low.unmet is None
    assert not full.verified and full.infeasible is None
    assert "scenario_coverage" in full.unmet and "100.0% required" in full.unmet
    assert full.fresh is not None and full.scenario_bound["discarded"] == 0


@pytest.mark.slow
def test_robust_curve_halves_on_two_cores_are_the_serial_curve(phi):
    """The upper half of a robust curve in a forked worker gives the points of the in-process run."""
    from compdesign._util import fork_workers, spare_core

    with fork_workers():
        if not spare_core():
            pytest.skip("needs os.fork and two cores")
    request, values = literature(phi, 16, 0.5), [0.5, 0.6, 0.9, 1.0]
    serial = tradeoff(phi, "closed", "coverage", values, robust=request)
    with fork_workers():
        parallel = tradeoff(phi, "closed", "coverage", values, robust=request)
    assert [p.value for p in parallel.points] == values
    for a, b in zip(serial.points, parallel.points):
        assert (a.compensator, a.fresh, a.verified) == (b.compensator, b.fresh, b.verified)


def test_coverage_request_with_an_unstabilisable_scenario_exits_3_naming_it(phi):
    from compdesign.errors import InfeasibleError

    kp = np.array([5.0, 5.5, 1000.0, 6.0])
    req = {
        "scenarios": {"force_control.Kp": kp},
        "population": {"force_control.Kp": np.full(1000, 5.0)},
        "coverage": 0.5,
        "range": "test",
    }
    with pytest.raises(InfeasibleError, match=r"not stabilised by any of them: scenario 2: force_control.Kp=1000"):
        design(phi, "closed", robust=req)


@pytest.fixture(scope="module")
def literature_design(phi):
    """`design --robust literature --coverage 0.75` (256 scenarios) and C_h2 on 2000 humans it has not seen."""
    from compdesign.model.problem import SWEEPABLE

    r = design(phi, "closed", robust=literature(phi, 256, 0.75, validation=VALIDATION_SAMPLES))
    rng = load_ranges("literature", SWEEPABLE, "--robust")
    unseen = SampleSpace(rng.name, rng.parameters, "sobol", samples=2000, seed=424242).table()
    ours = population_check(phi, r.spec, r.compensator, unseen)
    thesis = population_check(phi, r.spec, phi.reference("closed"), unseen)
    return r, ours, thesis


@pytest.mark.slow
def test_literature_coverage_design_does_not_lose_to_the_thesis_compensator(literature_design):
    """Every unseen human stable, ≥ 75 % within the margins, band p5 and median each ≥ C_h2's."""
    r, ours, thesis = literature_design
    assert r.verified
    assert ours["fraction_stable"] == 1.0
    assert ours["fraction_within_margins"] >= 0.75
    assert ours["band_p5_hz"] >= thesis["band_p5_hz"] and ours["band_median_hz"] >= thesis["band_median_hz"]


@pytest.mark.slow
def test_literature_coverage_design_dominates_the_thesis_compensator_by_20_percent(literature_design):
    """p5 or median at least 20 % above C_h2's on the unseen humans (the validation stage spends the coverage's surplus)."""
    _, ours, thesis = literature_design
    gain = max(ours["band_p5_hz"] / thesis["band_p5_hz"], ours["band_median_hz"] / thesis["band_median_hz"])
    assert gain >= 1.2 and not math.isnan(gain)
