"""Robust design for a range of humans: stability on every scenario, margins on a covered fraction.

People differ far more than one nominal model: a band-optimal nominal design can
leave most humans with a narrow band, and a range of published identifications may
hold humans no two-section compensator serves within the margins. A robust design
takes S scenarios (sampled humans, the nominal always first) and

- requires closed-loop stability on every scenario;
- requires the margins (and the peak-gain and DC limits) on all scenarios but k,
  the k discarded being those with the largest shortfall (never the nominal). k is
  the largest number the scenario approach with discarded constraints allows for the
  requested coverage c: with d decision variables the fraction of the range that
  misses the margins exceeds ε with probability at most
  β = C(k+d−1, k) · Σ_{i<k+d} C(S, i) ε^i (1−ε)^{S−i}
  (Campi & Garatti, J. Optim. Theory Appl. 148:257–280, 2011), and k is the largest
  with ε ≤ 1 − c at β = ``BETA``;
- maximises, over the scenarios that keep their margins, the Harrell–Davis estimate
  of the band's q-quantile (default the 5th percentile), the smaller of its two
  estimates on the two halves of the scenarios (:func:`halves_statistic`), plus
  ``W_MIN`` × the narrowest band of those scenarios and of the range's corners (a box
  range's worst humans sit at its corners, which few scenarios reach), plus
  ``W_NOMINAL`` × the nominal's band (:meth:`ScenarioObjective.value`).

What limits the band on thesis-neighbourhood (phi, closed force control) is the
corridor, not the margins (GM stays above 40 dB): humans with little finger damping
(``human.bf`` near the range's low end) put a resonance peak above +3 dB near
2.5 Hz, and their band falls to 2–5 Hz; the others exit the corridor after the
peak, at 6–7 Hz, or far later. The fresh 5th percentile sits where these two modes
meet, so a design that lets a few more humans into the lower mode loses it at once
(a cliff in θ): the quantile of 64 scenarios rests on two or three of them and is
easily overfitted, hence the halves.

The search screens the equal-section family and a general sample on subsets of the
scenarios, adds the nominal optimum (``auto`` on the design loop) and, when given,
nominal designs for humans of the range and warm starts (``nominal_starts``,
``warm``), and ranks every start by the objective. Only if no start meets the
constraints on the kept scenarios does the scenario-exchange NLP of
:meth:`~compdesign.optimize.backends.casadi.CasadiDesigner.polish_robust` climb the
worst band from the best screened starts, and Nelder–Mead reduce the shortfall on
all of them. The best points, their sections tied, are refined on a small grid of
K, z and p (the robust optimum often leaves the peak-gain limit), and Nelder–Mead
climbs the objective from the best; its result is kept if the objective improves
and the narrowest band of the kept scenarios and corners does not fall. The
scenarios and the corners are one batch of plants: every candidate is one exact
evaluation.
A request that no compensator tried stabilises on every scenario raises
:class:`~compdesign.errors.InfeasibleError` naming the scenarios that none of them
stabilises; so does one whose margins are met on every scenario only without a band
(on a wide region the margins of its slowest devices need a loop gain far from 1 at
low frequencies, where the ±3 dB corridor needs |C| near 1), naming the scenarios that
the candidate keeping a band everywhere with the fewest failures misses the margins on. The result is verified like any design (nominal, exact discrete loop), on
every design scenario, and on a fresh, independent sample of humans.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from compdesign._util import ForkWorker, spare_core
from compdesign.analysis.evaluation import Evaluator
from compdesign.analysis.loops import HapticLoop
from compdesign.errors import InfeasibleError, ProblemError
from compdesign.optimize.search import distinct_best, equal_sections, screen
from compdesign.optimize.spec import Assessment, DesignSpec, assess

if TYPE_CHECKING:
    from compdesign.model.compensator import Compensator
    from compdesign.model.problem import Problem
    from compdesign.optimize.backends.casadi import CasadiDesigner, LocalResult

#: confidence parameter of the scenario bound (the guarantee holds with probability 1 − BETA)
BETA = 1e-2
#: NLP plant slots, screening subset and sample, screened starts (equal-section ones first)
SLOTS, SCREEN_SCENARIOS, SCREEN_SAMPLES, STARTS, EQUAL_STARTS = 8, 8, 256, 3, 2
#: the NLP starts that find the nominal optimum (a start of the robust search)
NOMINAL_NLP_STARTS = 5
#: IPOPT iterations per solve and exchange rounds of the climb beside the grid (a model identified from logs: 115 in 2 rounds;
#: phi over thesis-neighbourhood humans: 341, without gain over the grid, twice the grid's time)
CLIMB_MAX_ITER, CLIMB_ROUNDS = 80, 3
#: the best starts refined on a tied-section grid, and the grid's steps in ln K and ln z, ln p
TIED_BASES = 2
TIED_GAIN_STEPS, TIED_ROOT_STEPS = (0.0, -0.025, -0.05, -0.075), (-0.05, 0.0, 0.05)
#: the equal-section family is short-listed on this many scenarios, then ranked on all of them
EQUAL_SCENARIOS, EQUAL_SHORTLIST = 8, 24
#: whether the best point is polished by Nelder–Mead on the exact objective (0 or 1), and its evaluations
SIMPLEX_STARTS, SIMPLEX_EVALUATIONS = 1, 100
#: Nelder–Mead evaluations that reduce a margin shortfall on the kept scenarios before the polish
REPAIR_EVALUATIONS = 400
#: chunk of the population check (bigger chunks get slower: memory traffic)
CHUNK = 500
#: the worst humans listed by a population check
WORST_LISTED = 5
#: weights of the narrowest band (scenarios and corners) and of the nominal scenario's band in the objective
W_MIN, W_NOMINAL = 0.5, 0.02
#: merit offsets: margins short on the kept scenarios, unstable on some scenario
SHORT, UNSTABLE = 1e3, 1e5


def band_statistic(band_hz: np.ndarray, q: float) -> float:
    """The Harrell–Davis estimate of the q-quantile of a band sample [Hz].

    A weighted mean of the order statistics with Beta((n+1)q, (n+1)(1−q)) weights
    (Harrell & Davis, Biometrika 69:635, 1982): unlike one order statistic it moves
    smoothly with every band near the quantile, so that a search cannot buy the
    quantile by sacrificing the scenarios just below it. q = 0 is the minimum.
    """
    b = np.sort(np.asarray(band_hz, float))
    n = b.size
    if q <= 0 or n == 1:
        return float(b[0])
    from scipy.special import betainc

    weights = np.diff(betainc((n + 1) * q, (n + 1) * (1 - q), np.arange(n + 1) / n))
    return float(weights @ b)


def halves_statistic(band_hz: np.ndarray, keep: np.ndarray, q: float) -> float:
    """The smaller :func:`band_statistic` of the two halves of the kept scenarios [Hz].

    ``band_hz`` (S,) is split by scenario index (the nominal, scenario 0, in both
    halves; the odd and the even others), ``keep`` (S,) bool selects the scenarios
    counted. A quantile near 5 % of a few dozen scenarios rests on two or three of
    them: a design can buy it by pushing just enough scenarios into the lower mode
    of a bimodal band distribution, and on fresh humans that mode then holds more
    than 5 % (measured: fresh p5 4.9 Hz for a design whose 64-scenario p5 was the
    best). Both halves must then agree, which few such designs do. Ranges of fewer
    than 8 kept scenarios use the whole set.
    """
    index = np.flatnonzero(keep)
    if index.size < 8:
        return band_statistic(band_hz[index], q)
    halves = [index[(index == 0) | (index % 2 == r)] for r in (1, 0)]
    return min(band_statistic(band_hz[h], q) for h in halves)


# --------------------------------------------------------------------------- the scenario bound
def _binomial_cdf(n: int, m: int, eps: float) -> float:
    """P(X ≤ m) for X ~ Binomial(n, eps), summed in log space (n up to many thousands)."""
    if m < 0:
        return 0.0
    if m >= n or eps <= 0:
        return 1.0
    if eps >= 1:
        return 0.0
    le, l1 = math.log(eps), math.log1p(-eps)
    terms = [
        math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * le + (n - i) * l1 for i in range(m + 1)
    ]
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


def scenario_beta(scenarios: int, discarded: int, dim: int, eps: float) -> float:
    """β of the scenario approach with ``discarded`` of ``scenarios`` constraints removed (Campi & Garatti 2011).

    P{violation > eps} ≤ C(k+d−1, k) · P(Binomial(S, eps) ≤ k+d−1), at most 1.
    """
    return min(1.0, math.comb(discarded + dim - 1, discarded) * _binomial_cdf(scenarios, discarded + dim - 1, eps))


def scenario_epsilon(scenarios: int, discarded: int, dim: int, beta: float = BETA) -> float:
    """The violation level ε guaranteed with confidence 1 − β (bisection on :func:`scenario_beta`)."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if scenario_beta(scenarios, discarded, dim, mid) > beta else (lo, mid)
    return hi


def discard_count(scenarios: int, coverage: float, dim: int, beta: float = BETA) -> int:
    """The most scenarios whose margins may be discarded with ε ≤ 1 − coverage at confidence 1 − β."""
    if coverage >= 1.0:
        return 0
    k = 0
    while k + 1 < scenarios and scenario_epsilon(scenarios, k + 1, dim, beta) <= 1.0 - coverage:
        k += 1
    return k


def coverage_report(scenarios: int, discarded: int, dim: int, coverage: float) -> dict:
    """ε at confidence 1 − BETA, and the confidence that the requested coverage holds."""
    return {
        "coverage": coverage,
        "scenarios": scenarios,
        "discarded": discarded,
        "decision_variables": dim,
        "beta": BETA,
        "epsilon": scenario_epsilon(scenarios, discarded, dim),
        "confidence_of_coverage": 1.0 - scenario_beta(scenarios, discarded, dim, 1.0 - coverage)
        if coverage < 1.0
        else None,
    }


# --------------------------------------------------------------------------- objective
@dataclass(frozen=True)
class ScenarioObjective:
    """How one compensator is ranked on S scenarios (an :class:`Assessment` with S rows).

    Attributes
    ----------
    discard : scenarios whose margins may be missed (the largest shortfalls, never scenario 0)
    band_quantile : the quantile q of the band maximised (0: the worst scenario)
    """

    discard: int = 0
    band_quantile: float = 0.05

    def discarded(self, a: Assessment) -> set[int]:
        """The ``discard`` stable scenarios with the largest margin shortfall (only those short)."""
        if self.discard <= 0:
            return set()
        short = _margin_shortfall(a)
        order = [int(s) for s in np.argsort(-short, kind="stable") if s != 0 and short[s] > 0 and a.stable[s]]
        return set(order[: self.discard])

    def kept(self, a: Assessment) -> np.ndarray:
        """Scenarios meeting their margins: (S,) bool."""
        return _margin_shortfall(a) <= 0

    def unbanded(self, a: Assessment) -> set[int]:
        """Scenarios without a band constraint in the NLP: the discarded ones."""
        return self.discarded(a)

    def band(self, a: Assessment) -> float:
        """The worst band of the scenarios not discarded [Hz] (what the NLP climbs)."""
        keep = np.ones(a.band_hz.size, bool)
        keep[list(self.discarded(a))] = False
        return float(a.band_hz[keep].min())

    def value(self, a: Assessment, corners: Assessment | None = None) -> float:
        """The objective [Hz] over the scenarios meeting their margins (and the range's corners that do).

        The Harrell–Davis estimate of the band's q-quantile, plus W_MIN × the narrowest
        band of those scenarios and corners, plus W_NOMINAL × the nominal's band.
        """
        keep = self.kept(a)
        if not keep.any():
            return 0.0
        bands = a.band_hz[keep]
        worst = float(bands.min())
        if corners is not None:
            ok = corners.violation <= 0
            if ok.any():
                worst = min(worst, float(corners.band_hz[ok].min()))
        quantile = halves_statistic(a.band_hz, keep, self.band_quantile)
        return quantile + W_MIN * worst + W_NOMINAL * float(a.band_hz[0]) * keep[0]

    def worst_merit(self, a: Assessment, corners: Assessment | None = None) -> float:
        """As :meth:`merit` with the narrowest band of the kept scenarios and corners as the objective."""
        m = self.merit(a)
        if m >= SHORT:
            return m
        worst = self.band(a)
        if corners is not None and (corners.violation <= 0).any():
            worst = min(worst, float(corners.band_hz[corners.violation <= 0].min()))
        return -worst

    def merit(self, a: Assessment, corners: Assessment | None = None) -> float:
        """To minimise: −objective if feasible; SHORT + margin shortfall; UNSTABLE + unstable count."""
        unstable = int(np.sum(~a.stable))
        short = _margin_shortfall(a)
        short[list(self.discarded(a))] = 0.0
        total = float(np.sum(short))
        if unstable:
            return UNSTABLE + 100.0 * unstable + total
        return -self.value(a, corners) if total <= 0 else SHORT + total


def _margin_shortfall(a: Assessment) -> np.ndarray:
    """Per-scenario shortfall of margins, peak gain and DC (stability left out): (S,)."""
    return np.maximum(0.0, a.violation - 100.0 * ~a.stable)


# --------------------------------------------------------------------------- search
def run(
    problem: Problem,
    spec: DesignSpec,
    scenarios: dict,
    coverage: float = 1.0,
    band_quantile: float = 0.05,
    nominal_starts: int = 0,
    corners: dict | None = None,
    warm: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Robust design over ``scenarios`` (dotted key → (S,) values, nominal first). Returns θ and statistics.

    ``corners`` (key → (2^p,)): the corners of the range, whose narrowest band (among
    those meeting the margins) enters the objective's minimum; ``warm`` (k, d): extra
    starts (a neighbouring design of a trade-off curve). Raises InfeasibleError
    when no compensator tried stabilises every scenario, or when those meeting every kept
    scenario's margins keep no band (naming the scenarios the best banded one misses).
    """
    if not 0 < coverage <= 1:
        raise ProblemError(f"--coverage {coverage}: must be in (0, 1]")
    if not 0 <= band_quantile < 0.5:
        raise ProblemError(f"--band-quantile {band_quantile}: must be in [0, 0.5)")
    t0 = time.perf_counter()
    nsc = len(next(iter(scenarios.values())))
    dim = spec.dim + 1  # θ and the band level
    objective = ScenarioObjective(discard_count(nsc, coverage, dim), band_quantile)
    ncorner = len(next(iter(corners.values()))) if corners else 0
    if corners and set(corners) != set(scenarios):
        raise ProblemError(f"robust corners {sorted(corners)}: need the scenarios' keys {sorted(scenarios)}")
    # the scenarios and the corners are one batch of plants: one exact evaluation per candidate
    plants = (
        {k: np.concatenate([np.asarray(v, float), corners[k]]) for k, v in scenarios.items()} if corners else scenarios
    )
    evaluator = Evaluator.for_values(
        problem, spec.arch, spec.loop, plants, problem.band_db - spec.band_guard_db, spec.transparency
    )

    def assess_both(theta: np.ndarray) -> tuple[Assessment, Assessment | None]:
        a = assess(evaluator, spec, np.repeat(np.asarray(theta, float)[None], nsc + ncorner, 0))
        return a.rows(slice(0, nsc)), (a.rows(slice(nsc, None)) if ncorner else None)

    def assess_one(theta: np.ndarray) -> Assessment:
        return assess_both(theta)[0]

    def merit_of(theta: np.ndarray) -> float:
        return objective.merit(*assess_both(theta))

    # screening: the equal-section family short-listed on a subset and ranked on every scenario (a
    # double lead is often the robust optimum, and its basin is narrow), the general sample on a subset
    per_scenario = [
        Evaluator.for_values(
            problem,
            spec.arch,
            spec.loop,
            {k: v[s : s + 1] for k, v in scenarios.items()},
            problem.band_db - spec.band_guard_db,
            spec.transparency,
        )
        for s in range(nsc)
    ]
    equal = equal_sections(spec)
    shortlist, stable_eq = _best(equal, per_scenario[:EQUAL_SCENARIOS], spec, EQUAL_SHORTLIST)
    general = screen(problem, spec, SCREEN_SAMPLES).theta
    ranked_eq, stable_sl = _best(np.array(shortlist), per_scenario, spec, EQUAL_STARTS)
    ranked_gen, stable_gen = _best(general, per_scenario[:SCREEN_SCENARIOS], spec, STARTS - EQUAL_STARTS)
    # when no start meets the constraints on the kept scenarios (a wide range), the NLP climbs the worst
    # band with the margins on the scenarios that limit them, from the best screened starts; otherwise
    # it climbs from the best screened start beside everything below (on the other core when one is
    # spare): the tied grid and Nelder–Mead cannot enter a narrow basin (measured on a model identified
    # from logs: 6.1 Hz on every scenario without the climb, 11.8 Hz with it)
    starts = [*ranked_eq, *ranked_gen]
    merits = [merit_of(th) for th in starts]
    climb = min(merits) < SHORT
    climber = partial(_robust_designer, problem, spec, scenarios, CLIMB_MAX_ITER)
    worker = ForkWorker(climber, "the robust NLP", climb and spare_core())
    with worker:
        if climb:
            worker.submit(_climb, starts[int(np.argmin(merits))], objective)
        more = [nominal_optimum(problem, spec)]
        if nominal_starts:
            more += nominal_designs(problem, spec, scenarios, nominal_starts)
        if warm is not None:
            more += [np.asarray(w, float) for w in np.atleast_2d(warm)]
        starts += more
        merits += [merit_of(th) for th in more]
        t_screen = time.perf_counter() - t0

        t0 = time.perf_counter()
        nlp = []
        if min(merits) >= SHORT:
            designer = _robust_designer(problem, spec, scenarios)
            nlp = [designer.polish_robust(theta, objective) for theta in starts[:STARTS]]
        t_nlp = time.perf_counter() - t0

        # the base: the best point met by the objective (the NLP's worst band alone can pick a basin whose
        # corners of the range lose their band: measured 4.49 Hz worst of 64 scenarios, 1.23 Hz on fresh humans),
        # refined on a tied-section grid; then Nelder–Mead on the objective from it
        t0 = time.perf_counter()
        met = [*(r.theta for r in nlp), *starts]
        merits = [merit_of(r.theta) for r in nlp] + merits
        theta, merit = met[int(np.argmin(merits))], min(merits)
        if merit < SHORT:
            # the best points' sections tied, on a small grid of K, z and p around each: the robust optimum
            # often leaves the peak-gain limit (a lower K lowers the resonance humans' peak), which the
            # NLP's worst band and the equal-section screening (K at the limit) do not reach
            bases = [met[i] for i in np.argsort(merits, kind="stable")[:TIED_BASES] if merits[i] < SHORT]
            grid = [g for base in bases for g in _tied_grid(base, spec)]
            merits_g = [merit_of(th) for th in grid]
            if min(merits_g) < merit:
                theta, merit = grid[int(np.argmin(merits_g))], min(merits_g)
        lo, hi = spec.log_bounds()
        evaluations, accepted = 0, 0
        if SIMPLEX_STARTS and SHORT <= merit < UNSTABLE:
            # margins short on kept scenarios (a wide range, coverage below 1): reduce the shortfall first
            repaired, merit_r, evaluations = _simplex(merit_of, theta, merit, lo, hi, REPAIR_EVALUATIONS)
            if merit_r < merit and objective.band(assess_one(repaired)) > 0:  # never trade the band away for it
                theta, merit = repaired, merit_r
        if SIMPLEX_STARTS and merit < SHORT:
            polished, merit_p, n_eval = _simplex(merit_of, theta, merit, lo, hi)
            evaluations += n_eval
            keeps_worst = objective.worst_merit(*assess_both(polished)) <= objective.worst_merit(*assess_both(theta))
            if merit_p < merit and keeps_worst:
                theta, merit, accepted = polished, merit_p, 1
        t_simplex = time.perf_counter() - t0
        if climb:
            t0 = time.perf_counter()
            climbed = worker.result()
            t_nlp += time.perf_counter() - t0
            nlp.append(climbed)
            if (merit_c := merit_of(climbed.theta)) < merit:
                theta, merit = climbed.theta, merit_c
    a = assess_one(theta)
    objective_hz = -merit if merit < 0 else 0.0
    if merit >= UNSTABLE:
        stabilised = np.zeros(nsc, bool)
        stabilised[:EQUAL_SCENARIOS] |= stable_eq
        stabilised |= stable_sl
        stabilised[:SCREEN_SCENARIOS] |= stable_gen
        for th in met:
            stabilised |= assess_one(th).stable
        raise InfeasibleError(_unstabilisable_message(scenarios, stabilised, a.stable))
    if merit < SHORT and objective_hz <= 0:
        raise InfeasibleError(_bandless_message(scenarios, objective, theta, [(th, assess_one(th)) for th in met]))
    kept = objective.kept(a)
    stats = {
        "coverage": coverage_report(nsc, objective.discard, dim, coverage),
        "band_quantile": band_quantile,
        "corners": ncorner,
        "objective_hz": objective_hz,
        "scenarios": nsc,
        "slots": SLOTS,
        "scenarios_meeting_constraints": int(np.sum(kept & a.stable)),
        "scenarios_stable": int(np.sum(a.stable)),
        "worst_kept_band_hz": objective.band(a),
        "starts": len(starts),
        "nominal_starts": nominal_starts,
        "ipopt_iterations": int(sum(r.iterations for r in nlp)),
        "exchange_rounds": [r.rounds for r in nlp],
        "simplex_evaluations": evaluations,
        "simplex_accepted": accepted,
        "seconds": {"screen": round(t_screen, 4), "nlp": round(t_nlp, 4), "simplex": round(t_simplex, 4)},
    }
    return theta, stats


def _robust_designer(
    problem: Problem, spec: DesignSpec, scenarios: dict, max_iter: int | None = None
) -> CasadiDesigner:
    """The robust NLP over ``scenarios``' plants (:meth:`CasadiDesigner.polish_robust`), IPOPT's
    iterations per solve capped at ``max_iter`` (None: the nominal NLP's cap)."""
    from compdesign.optimize.backends.casadi import CasadiDesigner

    loop = HapticLoop.from_values(problem, spec.arch, spec.loop, scenarios)
    return CasadiDesigner(problem, spec, loop=loop, slots=SLOTS, max_iter=max_iter)


def _climb(designer: CasadiDesigner, theta: np.ndarray, objective: ScenarioObjective) -> LocalResult:
    """The robust NLP's climb from ``theta``, ``CLIMB_ROUNDS`` rounds of exchange (a job of the worker)."""
    return designer.polish_robust(theta, objective, CLIMB_ROUNDS)


def _unstabilisable_message(scenarios: dict, stabilised: np.ndarray, best_stable: np.ndarray) -> str:
    """The exit-3 message: the scenarios no candidate stabilises (or, failing that, those the best leaves unstable)."""
    never = np.flatnonzero(~stabilised)
    which = never if never.size else np.flatnonzero(~best_stable)
    humans = "; ".join(
        f"scenario {s}: " + ", ".join(f"{k}={float(v[s]):.4g}" for k, v in scenarios.items())
        for s in which[:WORST_LISTED]
    )
    more = f" (and {which.size - WORST_LISTED} more)" if which.size > WORST_LISTED else ""
    if never.size:
        return (
            f"--robust: no compensator tried stabilises every scenario; {never.size} scenario human(s) are not "
            f"stabilised by any of them: {humans}{more} (stability is required on every scenario, whatever "
            f"the --coverage: narrow the range)"
        )
    return (
        f"--robust: every scenario is stabilised by some compensator tried, but none stabilises them all; "
        f"the best leaves {which.size} unstable: {humans}{more}"
    )


def _bandless_message(scenarios: dict, objective: ScenarioObjective, theta: np.ndarray, tried: list) -> str:
    """The exit-3 message when every scenario's margins are met only without a band.

    ``theta``: the search's result (margins met, no band); ``tried``: (θ, Assessment) of the
    candidates. Names the scenarios that the candidate keeping a band on every scenario with the
    fewest margin failures (ties: the widest narrowest band) misses the margins on.
    """
    zeros, poles = np.split(np.asarray(theta[1:], float), 2)  # θ = ln[K, z…, p…]
    dc_db = 20 / np.log(10) * float(theta[0] + zeros.sum() - poles.sum())  # C(0) = K·∏z/∏p
    head = (
        "--robust: no compensator tried keeps a band on every scenario within the margins: those meeting every "
        f"scenario's margins have none (the result: C(0) {dc_db:+.1f} dB)"
    )
    banded = []
    for _, a in tried:
        if a.band_hz.min() > 0:
            short = _margin_shortfall(a) > 0
            short[list(objective.discarded(a))] = False
            banded.append((int(short.sum()), -float(a.band_hz.min()), a, short))
    if not banded:
        return head + ", and none keeps a band on every scenario: lower --coverage or narrow the range"
    count, neg_band, a, short = min(banded, key=lambda b: b[:2])
    which = np.flatnonzero(short)
    listed = "; ".join(
        f"scenario {s}: GM {a.gm_db[s]:.1f} dB, PM {a.pm_deg[s]:.1f}°"
        + ("" if a.stable[s] else ", unstable")
        + " ("
        + ", ".join(f"{k}={float(v[s]):.4g}" for k, v in scenarios.items())
        + ")"
        for s in which[:WORST_LISTED]
    )
    more = f" (and {which.size - WORST_LISTED} more)" if which.size > WORST_LISTED else ""
    return (
        f"{head}, and the one keeping a band on every scenario (narrowest {-neg_band:.3g} Hz) with the fewest "
        f"failures misses the margins on {count} of {a.band_hz.size}: {listed}{more}; lower --coverage or "
        "narrow the range"
    )


def _simplex(
    f: Callable[[np.ndarray], float],
    theta0: np.ndarray,
    merit0: float,
    lo: np.ndarray,
    hi: np.ndarray,
    evaluations: int | None = None,
    step: float = 0.05,
) -> tuple[np.ndarray, float, int]:
    """Nelder–Mead from θ0 inside the box (clipped), at most ``evaluations`` (SIMPLEX_EVALUATIONS).

    The initial simplex has edges of ``step`` [ln units]; returns the best point met, its merit, the evaluations.
    """
    from scipy.optimize import minimize

    best_merit, best_theta = merit0, np.asarray(theta0, float)

    def g(theta: np.ndarray) -> float:
        nonlocal best_merit, best_theta
        th = np.clip(theta, lo, hi)
        m = f(th)
        if m < best_merit:
            best_merit, best_theta = m, th.copy()
        return m

    simplex = np.vstack([theta0, theta0 + step * np.eye(theta0.size)])
    r = minimize(
        g,
        theta0,
        method="Nelder-Mead",
        options={
            "maxfev": evaluations or SIMPLEX_EVALUATIONS,
            "xatol": 1e-4,
            "fatol": 1e-4,
            "initial_simplex": simplex,
        },
    )
    return best_theta, best_merit, int(r.nfev)


def _best(candidates: np.ndarray, evaluators: list, spec: DesignSpec, count: int) -> tuple[list, np.ndarray]:
    """The ``count`` best distinct candidates over the evaluators' scenarios, and which scenarios any stabilises.

    Rank: stable and meeting the margins on all, by worst band; then by shortfall.
    """
    bands = np.zeros((candidates.shape[0], len(evaluators)))
    shortfall = np.zeros(candidates.shape[0])
    stabilised = np.zeros(len(evaluators), bool)
    for s, ev in enumerate(evaluators):
        a = assess(ev, spec, candidates)
        bands[:, s], shortfall = a.band_hz, shortfall + a.violation
        stabilised[s] = bool(a.stable.any())
    merit = np.where(shortfall > 0, 1e3 + shortfall, -bands.min(axis=1))
    return [candidates[i] for i in distinct_best(candidates, merit, count)], stabilised


def _tied_grid(theta: np.ndarray, spec: DesignSpec) -> list[np.ndarray]:
    """θ with its zeros and poles each replaced by their geometric mean, on a grid around it (in the box).

    K × TIED_GAIN_STEPS (at or below θ's K: the peak-gain limit is usually active),
    z and p × TIED_ROOT_STEPS: a list of (d,).
    """
    n = spec.sections
    lo, hi = spec.log_bounds()
    k0, z0, p0 = theta[0], float(np.mean(theta[1 : 1 + n])), float(np.mean(theta[1 + n :]))
    out = []
    for dk in TIED_GAIN_STEPS:
        for dz in TIED_ROOT_STEPS:
            for dp in TIED_ROOT_STEPS:
                th = np.r_[k0 + dk, np.full(n, z0 + dz), np.full(n, p0 + dp)]
                out.append(np.clip(th, lo, hi))
    return out


def nominal_optimum(problem: Problem, spec: DesignSpec) -> np.ndarray:
    """θ of the nominal band-optimal design on the robust design loop: a start of the robust search.

    The ``auto`` backend's screening and multistart NLP with its ``NOMINAL_NLP_STARTS``
    best screened starts (of its 10), without the discrete polish: the robust search
    ranks it on the scenarios. A range whose nominal optimum meets every scenario's
    constraints (e.g. walls the nominal design already renders) must not end below it.
    """
    from compdesign.optimize.backends import casadi

    scr = screen(problem, spec)
    starts, tied = scr.starts(NOMINAL_NLP_STARTS)
    d = casadi.designer(problem, spec)
    with casadi.solve_worker(d) as worker:
        return np.asarray(casadi.best_of(d.polish(starts, tied, worker)).theta, float)


def nominal_designs(problem: Problem, spec: DesignSpec, scenarios: dict, count: int) -> list[np.ndarray]:
    """θ of nominal band-optimal designs (``auto``) for the first ``count`` non-nominal scenarios."""
    from compdesign.optimize.backends import auto

    out = []
    nsc = len(next(iter(scenarios.values())))
    for s in range(1, min(nsc, count + 1)):
        sets = [f"{k}={float(v[s])!r}" for k, v in scenarios.items()]
        theta, _ = auto.run(problem.with_overrides(sets), spec)
        out.append(np.asarray(theta, float))
    return out


# --------------------------------------------------------------------------- verification on populations
def population_arrays(
    problem: Problem, spec: DesignSpec, comp: Compensator, values: dict, chunk: int = CHUNK
) -> dict[str, np.ndarray]:
    """A compensator on a population of N humans, exact discrete loop, unguarded constraints: arrays (N,).

    ``band_hz`` [Hz], ``gm_db``, ``pm_deg``, ``dc_db``, ``stable`` and ``meets`` (stable, the
    margins and the DC limit kept), evaluated ``chunk`` humans at a time.
    """
    n = len(next(iter(values.values())))
    band, gm, pm, stable, dc = (np.zeros(n) for _ in range(5))
    for s in range(0, n, chunk):
        part = {k: np.asarray(v)[s : s + chunk] for k, v in values.items()}
        r = Evaluator.for_values(problem, spec.arch, "discrete", part, transparency=spec.transparency).population(comp)
        m = r.band_hz.size
        band[s : s + m], gm[s : s + m], pm[s : s + m], stable[s : s + m] = r.band_hz, r.gm_db, r.pm_deg, r.stable
        dc[s : s + m] = r.dc_db
    with np.errstate(invalid="ignore"):
        within = (np.abs(gm) >= spec.min_gm_db) & (pm >= spec.min_pm_deg)
    if spec.max_dc_error_db is not None:
        within &= np.abs(dc) <= spec.max_dc_error_db
    return {
        "band_hz": band,
        "gm_db": gm,
        "pm_deg": pm,
        "dc_db": dc,
        "stable": stable > 0,
        "meets": (stable > 0) & within,
    }


def population_check(problem: Problem, spec: DesignSpec, comp: Compensator, values: dict, chunk: int = CHUNK) -> dict:
    """A compensator on a population of humans, exact discrete loop, unguarded constraints.

    Returns the band's 5th and 25th percentiles, median and minimum [Hz], the fractions
    stable and meeting GM, PM, stability (and the DC limit), and the worst humans
    (failed constraints first, then the narrowest bands).
    """
    arrays = population_arrays(problem, spec, comp, values, chunk)
    band, gm, pm, stable, meets = (arrays[k] for k in ("band_hz", "gm_db", "pm_deg", "stable", "meets"))
    order = np.lexsort((band, meets))  # failures first, then by band

    def finite(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None

    def human(i: int) -> dict:
        return {
            **{k: float(np.asarray(v)[i]) for k, v in values.items()},
            "band_hz": float(band[i]),
            "gm_db": finite(gm[i]),
            "pm_deg": finite(pm[i]),
            "stable": bool(stable[i]),
            "meets_constraints": bool(meets[i]),
        }

    return {
        "samples": band.size,
        "band_p5_hz": float(np.percentile(band, 5)),
        "band_p25_hz": float(np.percentile(band, 25)),
        "band_median_hz": float(np.median(band)),
        "band_min_hz": float(band.min()),
        "fraction_meeting_constraints": float(meets.mean()),
        "fraction_stable": float(stable.mean()),
        "fraction_within_margins": float(meets.mean()),
        "worst": human(int(order[0])),
        "worst_humans": [human(int(i)) for i in order[:WORST_LISTED]],
    }


#: ranges of at most this many values add their 2^p corners to the objective's minimum
MAX_CORNER_PARAMETERS = 6
#: the fresh verification sample of a robust design uses this seed offset
FRESH_SEED_OFFSET = 1_000_003
#: the validation sample of a coverage-constrained design (:func:`compdesign.optimize.coverage.validate`) uses this one
VALIDATION_SEED_OFFSET = 2_000_029
#: humans of that validation sample
VALIDATION_SAMPLES = 4000


def scenario_request(
    problem: Problem,
    range_spec: str,
    scenarios: int,
    verify_samples: int,
    seed: int,
    coverage: float = 1.0,
    band_quantile: float = 0.05,
    validation_samples: int = VALIDATION_SAMPLES,
) -> dict:
    """The ``robust`` request of :func:`compdesign.optimize.design` from a named range.

    Scenarios: the nominal first, then ``scenarios − 1`` scrambled Sobol draws of the
    range; the population: ``verify_samples`` draws of another scramble (an
    independent sample). Arrays (S,) and (N,) per swept key. Below full coverage also
    ``validation``: ``validation_samples`` draws of a third scramble, (N_V,) per key, on
    which :func:`compdesign.optimize.coverage.validate` settles the design (0: none).
    """
    from compdesign._util import repo_relative
    from compdesign.errors import CompdesignError
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges

    if scenarios < 2:
        raise CompdesignError(f"--scenarios {scenarios}: need at least 2 (the nominal and one more)")
    if verify_samples < 1000:
        raise CompdesignError(f"--verify-samples {verify_samples}: at least 1000 humans verify a robust design")
    if not 0 < coverage <= 1:
        raise CompdesignError(f"--coverage {coverage}: must be in (0, 1]")
    if not 0 <= band_quantile < 0.5:
        raise CompdesignError(f"--band-quantile {band_quantile}: must be in [0, 0.5)")
    rng = load_ranges(range_spec, SWEEPABLE, "--robust")
    draws = SampleSpace(rng.name, rng.parameters, "sobol", samples=scenarios - 1, seed=seed).table()
    nominal = {k: float(problem.data[k.split(".")[0]][k.split(".")[1]]) for k in draws}
    table = {k: np.concatenate([[nominal[k]], v]) for k, v in draws.items()}
    population = SampleSpace(
        rng.name, rng.parameters, "sobol", samples=verify_samples, seed=seed + FRESH_SEED_OFFSET
    ).table()
    validation = None
    if coverage < 1 and validation_samples > 0:
        validation = SampleSpace(
            rng.name, rng.parameters, "sobol", samples=validation_samples, seed=seed + VALIDATION_SEED_OFFSET
        ).table()
    corners = None
    if len(rng.parameters) <= MAX_CORNER_PARAMETERS:
        grid = np.array(np.meshgrid(*[(p.low, p.high) for p in rng.parameters], indexing="ij")).reshape(
            len(rng.parameters), -1
        )
        corners = {p.key: grid[i] for i, p in enumerate(rng.parameters)}
    return {
        "scenarios": table,
        "population": population,
        "validation": validation,
        "corners": corners,
        "coverage": coverage,
        "band_quantile": band_quantile,
        "range": rng.name,
        "range_file": repo_relative(rng.path),
        "sampler": "sobol",
        "seed": seed,
        "fresh_seed": seed + FRESH_SEED_OFFSET,
        "validation_seed": None if validation is None else seed + VALIDATION_SEED_OFFSET,
    }
