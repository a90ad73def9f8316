"""Robust (multi-human) design: the widest band that every sampled human keeps.

People differ far more than one nominal model: a band-optimal nominal design can
leave most humans with a narrow band. A robust design takes S scenarios (sampled
humans, the nominal always first) and maximises the band that every scenario
keeps (``worst``) or that all but the narrowest 5 % keep (``p5``), with the
margin and stability constraints on every scenario and the peak-gain limit
unchanged.

It screens the equal-section family on every scenario and a general sample on a
space-filling subset of them, then polishes the best with the scenario-exchange NLP of
:meth:`~compdesign.optimize.backends.casadi.CasadiDesigner.polish_robust`. The
result is verified like any design (nominal, exact discrete loop), on every
design scenario, and on a fresh, independent sample of humans.
"""

from __future__ import annotations

import time

import numpy as np

from compdesign.analysis.evaluation import Evaluator
from compdesign.analysis.loops import HapticLoop
from compdesign.optimize.backends.casadi import (
    CasadiDesigner,
    robust_band,
    robust_merit,
)
from compdesign.optimize.search import equal_sections, screen
from compdesign.optimize.spec import DesignSpec, assess

OBJECTIVES = ("worst", "p5")
#: NLP plant slots, screening subset and sample, starts polished on all scenarios (equal-section ones first)
SLOTS, SCREEN_SCENARIOS, SCREEN_SAMPLES, STARTS, EQUAL_STARTS = 8, 8, 256, 3, 2
#: the equal-section family is short-listed on this many scenarios, then ranked on all of them
EQUAL_SCENARIOS, EQUAL_SHORTLIST = 16, 24
#: chunk of the population check (bigger chunks get slower: memory traffic)
CHUNK = 500


def ignored_count(objective: str, scenarios: int, dim: int) -> int:
    """Scenarios left out of the band objective: none for ``worst``; for ``p5``, 5 % less the design's dimension.

    Discarding the k narrowest of S scenarios with d decision variables leaves an
    out-of-sample shortfall probability of roughly (k + d)/S (the scenario
    approach with discarding: Campi & Garatti, J. Optim. Theory Appl. 148:257,
    2011). Discarding a full 5 % of 64 scenarios was measured here to give a fresh
    5th percentile of 2.35 Hz against 6.34 Hz on the scenarios, so ``p5`` keeps
    k = ⌊0.05·S⌋ − (d + 1): none for 64 scenarios (it is then ``worst``), 6 for 256.
    """
    if objective != "p5":
        return 0
    return max(0, int(0.05 * scenarios) - (dim + 1))


def run(problem, spec: DesignSpec, scenarios: dict, objective: str = "worst"):
    """Robust design over ``scenarios`` (dotted key → (S,) values, nominal first). Returns θ and statistics."""
    t0 = time.perf_counter()
    nsc = len(next(iter(scenarios.values())))
    ignored = ignored_count(objective, nsc, spec.dim)
    loop = HapticLoop.from_values(problem, spec.arch, spec.loop, scenarios)
    designer = CasadiDesigner(problem, spec, loop=loop, slots=SLOTS)
    t_build = time.perf_counter() - t0

    # screening: the equal-section family short-listed on a subset and ranked on every scenario (a
    # double lead is often the robust optimum, and its basin is narrow), the general sample on a subset
    t0 = time.perf_counter()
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
    shortlist = np.array(_best(equal, per_scenario[:EQUAL_SCENARIOS], spec, 0, EQUAL_SHORTLIST))
    general = screen(problem, spec, SCREEN_SAMPLES).theta
    starts = [
        *_best(shortlist, per_scenario, spec, ignored, EQUAL_STARTS),
        *_best(general, per_scenario[:SCREEN_SCENARIOS], spec, 0, STARTS - EQUAL_STARTS),
    ]
    t_screen = time.perf_counter() - t0

    t0 = time.perf_counter()
    results = [designer.polish_robust(theta, ignored) for theta in starts]
    best = min(results, key=lambda r: robust_merit(r.assessment, ignored))
    a = best.assessment
    stats = {
        "objective": objective,
        "scenarios": nsc,
        "ignored_for_band": ignored,
        "slots": SLOTS,
        "robust_band_hz": robust_band(a, ignored),
        "worst_band_hz": float(a.band_hz.min()),
        "scenarios_meeting_constraints": int(np.sum(a.violation <= 0)),
        "starts": len(results),
        "ipopt_iterations": int(sum(r.iterations for r in results)),
        "exchange_rounds": [r.rounds for r in results],
        "seconds": {
            "nlp_build": round(t_build, 4),
            "screen": round(t_screen, 4),
            "polish": round(time.perf_counter() - t0, 4),
        },
    }
    return best.theta, stats


def _best(candidates: np.ndarray, evaluators: list, spec: DesignSpec, ignored: int, count: int) -> list:
    """The ``count`` best distinct candidates by robust merit over the evaluators' scenarios."""
    bands = np.zeros((candidates.shape[0], len(evaluators)))
    shortfall = np.zeros(candidates.shape[0])
    for s, ev in enumerate(evaluators):
        a = assess(ev, spec, candidates)
        bands[:, s], shortfall = a.band_hz, shortfall + a.violation
    kept = np.sort(bands, axis=1)[:, min(ignored, bands.shape[1] - 1)]
    merit = np.where(shortfall > 0, 1e3 + shortfall, -kept)
    chosen: list[int] = []
    for i in np.argsort(merit, kind="stable"):
        if all(np.linalg.norm(candidates[i] - candidates[j]) > 0.5 for j in chosen):
            chosen.append(int(i))
        if len(chosen) == count:
            break
    return [candidates[i] for i in chosen]


def population_check(problem, spec: DesignSpec, comp, values: dict, chunk: int = CHUNK) -> dict:
    """A compensator on a population of humans, exact discrete loop, unguarded constraints.

    Returns the band's 5th percentile, median and minimum [Hz], the fraction meeting
    GM, PM and stability, and the worst human (narrowest band, or a failed
    constraint first).
    """
    n = len(next(iter(values.values())))
    band, gm, pm, stable = (np.zeros(n) for _ in range(4))
    for s in range(0, n, chunk):
        part = {k: np.asarray(v)[s : s + chunk] for k, v in values.items()}
        r = Evaluator.for_values(problem, spec.arch, "discrete", part, transparency=spec.transparency).population(comp)
        m = r.band_hz.size
        band[s : s + m], gm[s : s + m], pm[s : s + m], stable[s : s + m] = r.band_hz, r.gm_db, r.pm_deg, r.stable
    meets = (stable > 0) & (np.abs(gm) >= spec.min_gm_db) & (pm >= spec.min_pm_deg)
    worst = int(np.argmin(np.where(meets, band, -1.0)))

    def finite(x):
        return float(x) if np.isfinite(x) else None

    return {
        "samples": n,
        "band_p5_hz": float(np.percentile(band, 5)),
        "band_median_hz": float(np.median(band)),
        "band_min_hz": float(band.min()),
        "fraction_meeting_constraints": float(meets.mean()),
        "fraction_stable": float((stable > 0).mean()),
        "worst": {
            **{k: float(np.asarray(v)[worst]) for k, v in values.items()},
            "band_hz": float(band[worst]),
            "gm_db": finite(gm[worst]),
            "pm_deg": finite(pm[worst]),
            "stable": bool(stable[worst]),
            "meets_constraints": bool(meets[worst]),
        },
    }


#: the fresh verification sample of a robust design uses this seed offset
FRESH_SEED_OFFSET = 1_000_003


def scenario_request(
    problem, range_spec: str, scenarios: int, verify_samples: int, seed: int, objective: str = "worst"
) -> dict:
    """The ``robust`` request of :func:`compdesign.optimize.design` from a named range.

    Scenarios: the nominal first, then ``scenarios − 1`` scrambled Sobol draws of the
    range; the population: ``verify_samples`` draws of another scramble (an
    independent sample). Arrays (S,) and (N,) per swept key.
    """
    from compdesign._util import repo_relative
    from compdesign.errors import CompdesignError
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges

    if scenarios < 2:
        raise CompdesignError(f"--scenarios {scenarios}: need at least 2 (the nominal and one more)")
    if verify_samples < 1000:
        raise CompdesignError(f"--verify-samples {verify_samples}: at least 1000 humans verify a robust design")
    rng = load_ranges(range_spec, SWEEPABLE, "--robust")
    draws = SampleSpace(rng.name, rng.parameters, "sobol", samples=scenarios - 1, seed=seed).table()
    nominal = {k: float(problem.data[k.split(".")[0]][k.split(".")[1]]) for k in draws}
    table = {k: np.concatenate([[nominal[k]], v]) for k, v in draws.items()}
    population = SampleSpace(
        rng.name, rng.parameters, "sobol", samples=verify_samples, seed=seed + FRESH_SEED_OFFSET
    ).table()
    return {
        "scenarios": table,
        "population": population,
        "objective": objective,
        "range": rng.name,
        "range_file": repo_relative(rng.path),
        "sampler": "sobol",
        "seed": seed,
        "fresh_seed": seed + FRESH_SEED_OFFSET,
    }
