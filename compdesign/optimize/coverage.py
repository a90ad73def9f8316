"""Coverage-constrained robust design: stable for every scenario, margins for a required share of them.

On a range as wide as the published identifications (``literature`` in
problems/human-ranges.toml) no two-section compensator meets the margins for every
human: lightly damped grasps (low b_f, high k_f) put a gain crossover where the phase
has turned, and the design that served them would give the others no band. A design for
coverage c over S scenarios (the nominal first) therefore

- requires closed-loop stability on every scenario;
- requires the margins (with the peak-gain and DC limits) on the nominal and on at
  least m of the S scenarios, m = :func:`required_count`: the fewest for which a range
  whose true coverage were only c would keep so many with probability at most
  ``SLACK_BETA`` (a one-sided binomial test). The slack above c·S is what lets fresh
  humans, not only the scenarios, reach c;
- maximises the Harrell–Davis estimate of the band's q-quantile over every scenario,
  plus ``W_MEDIAN`` × their median band (:meth:`CoverageObjective.value`). The humans
  that miss the margins keep their band in it: their percentile counts for a user, and
  an objective over the kept scenarios alone would gain by pushing narrow-band humans
  out of the margins.

The search ranks the problem's reference compensators, warm starts and a screened
sample on a subset of scenarios, runs Nelder–Mead on :meth:`CoverageObjective.merit`
(margins at the m-th scenario as a barrier) from the best starts, and restarts the best
with smaller simplices. The scenario approach with discarded constraints (Campi &
Garatti 2011, :func:`compdesign.optimize.robust.coverage_report`) is reported for the
S − m scenarios the design may leave out; the fresh-sample check of
:func:`compdesign.optimize._robust_report` gives the guarantee that holds whatever the
search (the fresh humans are independent of the design).

:func:`validate` then settles the design on a validation sample of the range: S
scenarios are few, so the m required over-deliver coverage, and a larger independent
sample can spend the surplus on band. Along the line (in θ) from the design toward the
design for a lower coverage it keeps the step with the best objective whose fraction
within the margins still has a one-sided Clopper–Pearson lower bound at confidence
1 − ``VALIDATION_BETA`` of at least the coverage, every validation human and scenario
stable.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from compdesign.analysis.evaluation import Evaluator
from compdesign.errors import InfeasibleError
from compdesign.optimize.robust import (
    BETA,
    SHORT,
    UNSTABLE,
    _binomial_cdf,
    _margin_shortfall,
    _simplex,
    _unstabilisable_message,
    band_statistic,
    coverage_report,
)
from compdesign.optimize.search import distinct_best, screen
from compdesign.optimize.spec import Assessment, DesignSpec, assess

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: the one-sided level of the slack above c·S: at most this chance that a range covered only c keeps m scenarios
SLACK_BETA = 0.25
#: weight of the median band beside the band quantile in the objective
W_MEDIAN = 1.0
#: scenarios that rank the screened starts (those feasible on the nominal), the screened sample, the Nelder–Mead starts
RANK_SCENARIOS, SCREEN_SAMPLES, STARTS = 16, 128, 3
#: Nelder–Mead: evaluations from each start, then the restarts of the best (simplex size, evaluations)
START_EVALUATIONS = 100
RESTARTS = ((0.1, 60),)
#: initial simplex size [ln units] from the starts
START_STEP = 0.3
#: Hz of objective worth one unit of margin shortfall [dB or deg] in the penalised merit of starts short of them
PENALTY = 0.02
#: merit offset of a compensator with no band (value 0) beyond its margin shortfall
NO_BAND = 500.0
#: merit offset per dB of peak gain above its limit (above every margin shortfall, below UNSTABLE)
PEAK = 1e3
#: the validation stage: steps t along the line θ(t) = (1 − t)·θ_c + t·θ_low, and the one-sided level of its bound
VALIDATION_STEPS = (0.0, 0.02, 0.04, 0.06, 0.08, 0.1, 0.12, 0.14, 0.16, 0.18, 0.2)
VALIDATION_BETA = 0.1
#: θ_low is the design for coverage − DIRECTION_DROP, not below DIRECTION_FLOOR (half the coverage below it)
DIRECTION_DROP, DIRECTION_FLOOR = 0.25, 0.5


def required_count(scenarios: int, coverage: float, level: float = SLACK_BETA) -> int:
    """m: the fewest of ``scenarios`` that must keep their margins for coverage c.

    The smallest m with P(Binomial(S, c) ≥ m) ≤ ``level``: if the range's true coverage
    were only c, S independent scenarios would keep their margins on m or more with
    probability at most ``level``. Coverage 1 requires every scenario.
    """
    if coverage >= 1.0:
        return scenarios
    m = math.ceil(coverage * scenarios)
    while m < scenarios and 1.0 - _binomial_cdf(scenarios, m - 1, coverage) > level:
        m += 1
    return m


def fresh_bound(meeting: int, samples: int, beta: float = BETA) -> float:
    """The one-sided Clopper–Pearson lower bound, at confidence 1 − β, of the coverage seen on fresh humans.

    ``meeting`` of ``samples`` independent humans keep their margins: the range's
    coverage is at least the β-quantile of Beta(meeting, samples − meeting + 1)
    (Clopper & Pearson, Biometrika 26:404, 1934). The humans are drawn independently of
    the design, so the bound holds whatever the search did with its scenarios.
    """
    if meeting <= 0:
        return 0.0
    from scipy.special import betaincinv

    return float(betaincinv(meeting, samples - meeting + 1, beta))


@dataclass(frozen=True)
class CoverageObjective:
    """How one compensator is ranked on S scenarios (an :class:`Assessment` with S rows).

    Attributes
    ----------
    required : scenarios that must keep their margins (the nominal, scenario 0, always among them)
    band_quantile : the quantile q of the band maximised over every scenario (0: the worst)
    max_gain_db : the peak-gain limit [dB]: one compensator's, the same for every scenario, it is
        kept before any margin (a search short of margins would otherwise spend gain on them)
    """

    required: int
    band_quantile: float = 0.05
    max_gain_db: float | None = None

    def shortfall(self, a: Assessment) -> float:
        """The margin shortfall still to remove [dB + deg]: the nominal's plus the sum of the m smallest.

        Zero exactly when the nominal and m scenarios keep their margins; the sum (not the m-th
        alone) moves with every scenario close to its margins, so a search short of them has a slope.
        """
        short = _margin_shortfall(a)
        return float(short[0] + np.sum(np.sort(short)[: max(0, min(self.required, short.size))]))

    def value(self, a: Assessment) -> float:
        """The objective [Hz]: Harrell–Davis q-quantile of every scenario's band + W_MEDIAN × the median."""
        return band_statistic(a.band_hz, self.band_quantile) + W_MEDIAN * band_statistic(a.band_hz, 0.5)

    def penalised(self, a: Assessment) -> float:
        """To minimise from the starts (every scenario stable): −value + PENALTY × shortfall (+ the peak's excess).

        Continuous across the margins, so that a start short of them descends toward them
        without first giving up its band (the margins of most humans are easiest met with no
        band at all); the search keeps the best point by :meth:`merit` met on the way.
        """
        peak = self.peak_excess(a)
        return -self.value(a) + PENALTY * self.shortfall(a) + (PEAK * (1.0 + peak) if peak > 0 else 0.0)

    def peak_excess(self, a: Assessment) -> float:
        """How far the compensator's peak gain is above ``max_gain_db`` [dB] (0 within it)."""
        return 0.0 if self.max_gain_db is None else max(0.0, float(a.peak_db[0]) - self.max_gain_db)

    def merit(self, a: Assessment) -> float:
        """To minimise: −value if feasible; SHORT + the shortfall (+ NO_BAND without a band, + PEAK × (1 + the peak gain's excess [dB]));
        UNSTABLE + 100 × the unstable count."""
        unstable = int(np.sum(~a.stable))
        if unstable:
            return UNSTABLE + 100.0 * unstable
        peak = self.peak_excess(a)
        short = self.shortfall(a)
        if peak > 0:
            return SHORT + PEAK * (1.0 + peak) + short
        value = self.value(a)
        if value <= 0:  # no band: never a design, and ranked below any band short of the margins
            return SHORT + NO_BAND + short
        return SHORT + short if short > 0 else -value


def run(
    problem: Problem,
    spec: DesignSpec,
    scenarios: dict,
    coverage: float,
    band_quantile: float = 0.05,
    warm: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Coverage-constrained design over ``scenarios`` (dotted key → (S,), nominal first): θ and statistics.

    ``warm`` (k, d): extra starts (a neighbouring design of a trade-off curve). Raises
    InfeasibleError naming the scenarios no compensator tried stabilises. If no point
    tried keeps the margins on the required scenarios, the best (the smallest
    shortfall) is returned, and its verification fails.
    """
    t0 = time.perf_counter()
    nsc = len(next(iter(scenarios.values())))
    objective = CoverageObjective(required_count(nsc, coverage), band_quantile, spec.max_gain_db)
    guard_db = problem.band_db - spec.band_guard_db
    evaluator = Evaluator.for_values(problem, spec.arch, spec.loop, scenarios, guard_db, spec.transparency)
    lo, hi = spec.log_bounds()
    stabilised = np.zeros(nsc, bool)
    evaluations = 0

    def assess_one(theta: np.ndarray) -> Assessment:
        nonlocal evaluations
        evaluations += 1
        a = assess(evaluator, spec, np.repeat(np.clip(np.asarray(theta, float), lo, hi)[None], nsc, 0))
        stabilised[:] |= a.stable
        return a

    seen: list = [None, np.inf]  # the best point met by the merit, and its merit

    def merit_seen(theta: np.ndarray) -> tuple[float, Assessment]:
        """The merit of θ and its assessment; the best point met is kept in ``seen``."""
        a = assess_one(theta)
        m = objective.merit(a)
        if m < seen[1]:
            seen[0], seen[1] = np.clip(np.asarray(theta, float), lo, hi), m
        return m, a

    def merit(theta: np.ndarray) -> float:
        return merit_seen(theta)[0]

    def penalised(theta: np.ndarray) -> float:
        m, a = merit_seen(theta)
        return m if m >= UNSTABLE else objective.penalised(a)

    # starts: the problem's reference compensator, then the warm starts (a trade-off curve's neighbour, which
    # replace the screening) or the screened sample ranked on a subset of the scenarios
    starts = [
        np.clip(spec.theta(c), lo, hi) for k, c in problem.references if k == spec.arch and c.sections == spec.sections
    ]
    if warm is not None:
        starts += [np.asarray(w, float) for w in np.atleast_2d(warm)]
    else:
        scr = screen(problem, spec, SCREEN_SAMPLES)  # the equal-section family and a sample, on the nominal
        subset = np.unique(np.linspace(0, nsc - 1, min(RANK_SCENARIOS, nsc)).astype(int))
        sub = [
            Evaluator.for_values(
                problem,
                spec.arch,
                spec.loop,
                {k: np.asarray(v)[s : s + 1] for k, v in scenarios.items()},
                guard_db,
                spec.transparency,
            )
            for s in subset
        ]
        rank_objective = CoverageObjective(
            round(objective.required * subset.size / nsc), band_quantile, spec.max_gain_db
        )
        starts += _rank(scr.theta[scr.assessment.feasible], sub, spec, rank_objective)[: max(1, STARTS - len(starts))]
    t_screen = time.perf_counter() - t0

    t0 = time.perf_counter()
    # from each start the penalised merit (band and shortfall traded smoothly), then from the best point met
    # by the merit (the widest band keeping the margins, else the smallest shortfall) the merit itself
    for start in starts:
        _simplex(penalised, start, penalised(start), lo, hi, START_EVALUATIONS, START_STEP)
    theta, best = seen[0], float(seen[1])
    for step, count in RESTARTS:
        theta, best, _ = _simplex(merit, theta, best, lo, hi, count, step)
    t_simplex = time.perf_counter() - t0

    a = assess_one(theta)
    if best >= UNSTABLE:
        raise InfeasibleError(_unstabilisable_message(scenarios, stabilised, a.stable))
    kept = _margin_shortfall(a) <= 0
    stats = {
        "coverage": coverage_report(nsc, nsc - objective.required, spec.dim + 1, coverage),
        "search": "coverage",
        "required_scenarios": objective.required,
        "slack_level": SLACK_BETA,
        "band_quantile": band_quantile,
        "objective_hz": objective.value(a) if best < SHORT else 0.0,
        "scenarios": nsc,
        "scenarios_meeting_constraints": int(np.sum(kept & a.stable)),
        "scenarios_stable": int(np.sum(a.stable)),
        "starts": len(starts),
        "simplex_evaluations": evaluations,
        "seconds": {"screen": round(t_screen, 4), "simplex": round(t_simplex, 4)},
    }
    return theta, stats


def _rank(candidates: np.ndarray, evaluators: list[Evaluator], spec: DesignSpec, objective: CoverageObjective) -> list:
    """The ``STARTS`` best candidates (C, d) by ``objective``'s merit on one-scenario evaluators, distinct (ln distance > 0.5)."""
    rows = [assess(ev, spec, candidates) for ev in evaluators]
    cols = {
        f: np.stack([getattr(r, f) for r in rows], axis=1)
        for f in ("band_hz", "gm_db", "pm_deg", "stable", "violation")
    }
    merits = [
        objective.merit(
            Assessment(
                cols["band_hz"][i],
                cols["gm_db"][i],
                cols["pm_deg"][i],
                cols["stable"][i],
                cols["band_hz"][i] * 0,
                cols["violation"][i],
            )
        )
        for i in range(candidates.shape[0])
    ]
    return [candidates[i] for i in distinct_best(candidates, np.asarray(merits), STARTS)]


def candidate_figures(band_hz: np.ndarray, meets: np.ndarray, stable: bool, band_quantile: float) -> dict:
    """One validation candidate: bands (N,) [Hz], ``meets`` (N,) its margins, ``stable`` on every human and scenario.

    The fraction within the margins, its Clopper–Pearson lower bound at confidence
    1 − VALIDATION_BETA, the Harrell–Davis p_q and median band and the objective (as
    :meth:`CoverageObjective.value`: every human's band counts).
    """
    n, meeting = band_hz.size, int(np.sum(meets))
    quantile, median = band_statistic(band_hz, band_quantile), band_statistic(band_hz, 0.5)
    return {
        "stable": bool(stable),
        "within": meeting / n,
        "bound": fresh_bound(meeting, n, VALIDATION_BETA),
        "band_quantile_hz": quantile,
        "band_median_hz": median,
        "objective_hz": quantile + W_MEDIAN * median,
    }


def choose(candidates: list[dict], coverage: float) -> int | None:
    """The index of the candidate with the largest objective among the stable ones whose bound is ≥ ``coverage``.

    None if no candidate qualifies.
    """
    ok = [i for i, c in enumerate(candidates) if c["stable"] and c["bound"] >= coverage]
    return max(ok, key=lambda i: candidates[i]["objective_hz"]) if ok else None


def validate(
    problem: Problem,
    spec: DesignSpec,
    scenarios: dict,
    coverage: float,
    band_quantile: float,
    theta: np.ndarray,
    validation: dict,
) -> tuple[np.ndarray, dict]:
    """The validation stage: θ (d,) of :func:`run` moved along a trade-off direction as far as a validation sample allows.

    θ_low: :func:`run` for the lower coverage max(c − DIRECTION_DROP, DIRECTION_FLOOR) (c/2
    for c ≤ DIRECTION_FLOOR), warm-started from θ. Every θ(t), t in VALIDATION_STEPS, on
    the exact discrete loop over ``validation`` (key → (N_V,), humans independent of the
    scenarios and of the fresh sample) and the scenarios: :func:`choose` picks the step,
    t = 0 (θ itself) if none qualifies. Returns the chosen θ and the stage's report.
    """
    from compdesign._util import ForkWorker, prepared, spare_core
    from compdesign.optimize.robust import population_arrays

    t0 = time.perf_counter()
    theta = np.asarray(theta, float)
    lower = max(coverage - DIRECTION_DROP, DIRECTION_FLOOR) if coverage > DIRECTION_FLOOR else coverage / 2
    low, _ = run(problem, spec, scenarios, lower, band_quantile, warm=theta[None])
    lo, hi = spec.log_bounds()
    thetas = [np.clip((1 - t) * theta + t * low, lo, hi) for t in VALIDATION_STEPS]

    def figures(steps: list) -> list[dict]:
        out = []
        for th in steps:
            comp = spec.compensator(th)
            humans = population_arrays(problem, spec, comp, validation)
            stable = np.all(humans["stable"]) and np.all(population_arrays(problem, spec, comp, scenarios)["stable"])
            out.append(candidate_figures(humans["band_hz"], humans["meets"], bool(stable), band_quantile))
        return out

    # the upper steps in a forked worker when a core is spare (the same figures either way)
    half = (len(thetas) + 1) // 2
    with ForkWorker(lambda: figures(thetas[half:]), "the validation's upper steps", fork=spare_core()) as worker:
        candidates = figures(thetas[:half])
        worker.submit(prepared)
        candidates += worker.result()
    chosen = choose(candidates, coverage)
    index = 0 if chosen is None else chosen
    report = {
        "samples": len(next(iter(validation.values()))),
        "confidence": 1 - VALIDATION_BETA,
        "direction_coverage": lower,
        "search_design": spec.compensator(thetas[0]).to_dict(),
        "direction_design": spec.compensator(low).to_dict(),
        "steps": list(VALIDATION_STEPS),
        "candidates": [{"step": t, **c} for t, c in zip(VALIDATION_STEPS, candidates)],
        "chosen_step": VALIDATION_STEPS[index],
        "bound_met": chosen is not None,
        "seconds": round(time.perf_counter() - t0, 4),
    }
    return thetas[index], report
