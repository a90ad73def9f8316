"""Compensator design: every backend returns the same :class:`DesignResult`.

Backends (``backend=``): ``auto`` (default; screening, multistart IPOPT,
discrete polish, fallbacks), ``casadi`` (multistart IPOPT on the band-edge NLP),
``scipy`` (differential evolution on the exact metrics) and ``cvxpy`` (convex
program in the numerator with the poles fixed, bisection on the band edge).
Heavy solver modules are imported inside the backends.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from compdesign.errors import ProblemError
from compdesign.optimize.result import DesignResult, finalize
from compdesign.optimize.spec import DesignSpec

if TYPE_CHECKING:
    from compdesign.model.compensator import Compensator
    from compdesign.model.problem import Problem

BACKENDS = ("auto", "casadi", "scipy", "cvxpy")


def _backend_run(name: str) -> Callable:
    """The ``run(problem, spec) -> (theta, solver)`` of a backend (imported on demand)."""
    from compdesign.optimize.backends import auto, casadi, cvxpy, scipy

    runs: dict[str, Callable] = {"auto": auto.run, "casadi": casadi.run, "scipy": scipy.run, "cvxpy": cvxpy.run}
    return runs[name]


def design(
    problem: Problem,
    arch: str,
    backend: str = "auto",
    axis: str | None = None,
    spec: DesignSpec | None = None,
    robust: dict | None = None,
    starts: np.ndarray | None = None,
    on_compensator: Callable[[Problem, DesignSpec, Compensator], Any] | None = None,
    **overrides: Any,
) -> DesignResult:
    """Design a lead/lag compensator that maximises the transparency band.

    Parameters
    ----------
    problem : Problem
    arch : ``"open"`` or ``"closed"``
    backend : one of :data:`BACKENDS`
    axis : name recorded in the result (default: the problem's name)
    spec : a complete :class:`DesignSpec`; otherwise it is built from the
        problem's ``[design]`` table and ``overrides`` (``loop``, ``sections``,
        ``min_gm_db``, ``min_pm_deg``, ``max_gain_db``, ``seed``, guards)
    robust : a robust (multi-human) design instead of a nominal one (:mod:`.robust`):
        ``{"scenarios": {key: (S,)}, "population": {key: (N,)}, "coverage": c,
        "band_quantile": q, "nominal_starts": k, "range": name, ...}`` — scenario 0 the
        nominal, the population a fresh sample for the verification; coverage (default 1),
        band quantile (default 0.05) and nominal starts (default 0) as in
        :func:`compdesign.optimize.robust.run`; other keys are recorded in the result
    starts : extra start points θ = ln[K, z…, p…], (k, 1 + 2n), e.g. the neighbouring design of
        a trade-off curve: polished by the casadi NLP besides the backend's own search (nominal),
        or added to the robust search's starts; the best by exact merit is kept
    on_compensator : called with the problem, the spec and the designed compensator as soon as the
        search has fixed it, before its verification (a command starts drawing it meanwhile)
    """
    if backend not in BACKENDS:
        raise ProblemError(f"--backend {backend}: unknown backend (known: {', '.join(BACKENDS)})")
    if robust is not None and overrides.get("loop") is None:
        # the scenarios' margins are met on the design loop with no discrete polish after it: the zoh loop,
        # whose margins are the discrete loop's to the guards (the continuous loop's are up to ~1 dB higher)
        overrides = {**overrides, "loop": "zoh"}
    spec = spec or DesignSpec.from_problem(problem, arch, **overrides)
    t0 = time.perf_counter()
    validation = None  # the validation stage's report (a coverage-constrained design with a validation sample)
    if robust is None:
        theta, solver = _backend_run(backend)(problem, spec)
        if starts is not None and len(starts):
            theta, solver = _warm(problem, spec, theta, solver, np.atleast_2d(starts))
    elif robust.get("coverage", 1.0) < 1 or robust.get("search") == "coverage":
        from compdesign.optimize import coverage

        cover, quantile = robust.get("coverage", 1.0), robust.get("band_quantile", 0.05)
        theta, solver = coverage.run(problem, spec, robust["scenarios"], cover, quantile, starts)
        if robust.get("validation") is not None and cover < 1:
            theta, validation = coverage.validate(
                problem, spec, robust["scenarios"], cover, quantile, theta, robust["validation"]
            )
            validation = {"seed": robust.get("validation_seed"), **validation}
        backend = "robust"
    else:
        from compdesign.optimize import robust as robust_mod

        theta, solver = robust_mod.run(
            problem,
            spec,
            robust["scenarios"],
            robust.get("coverage", 1.0),
            robust.get("band_quantile", 0.05),
            robust.get("nominal_starts", 0),
            robust.get("corners"),
            starts,
        )
        backend = "robust"
    t1 = time.perf_counter()
    if on_compensator is not None:
        on_compensator(problem, spec, spec.compensator(theta))
    result = finalize(problem, axis or problem.name, spec, backend, theta, solver, {})
    changes = {}
    if robust is not None:
        changes = _robust_report(result, robust, solver, validation)
    t2 = time.perf_counter()
    timings = {"design": round(t1 - t0, 4), "verification": round(t2 - t1, 4), "total": round(t2 - t0, 4)}
    return DesignResult(**{**result.__dict__, **changes, "timings": timings})


def _warm(problem: Problem, spec: DesignSpec, theta: np.ndarray, solver: dict, starts: np.ndarray) -> tuple:
    """The backend's θ or the best warm start polished by the casadi NLP, whichever verifies the wider band.

    The exact discrete loop decides (as in ``auto``): a design-loop band can exceed the verified one.
    """
    from compdesign.optimize.backends import casadi
    from compdesign.optimize.result import verify

    def verified_band(th: np.ndarray) -> float:
        v = verify(problem, spec, spec.compensator(th))
        return v["band_hz"] if v["passed"] else -1.0

    polished = casadi.designer(problem, spec).polish(starts)
    best = max((r.theta for r in polished), key=verified_band)
    used = verified_band(best) > verified_band(theta)
    return (best if used else theta), {**solver, "warm_starts": {"count": len(polished), "used": bool(used)}}


def _robust_report(result: DesignResult, robust: dict, solver: dict, validation: dict | None = None) -> dict:
    """Every design scenario and a fresh population on the exact discrete loop; the verdict.

    The design passes if it passes nominally, is stable on every scenario, meets the
    margins on every scenario the coverage keeps (all but the discarded), and keeps a
    positive band at the objective's quantile; a coverage-constrained design
    (:mod:`.coverage`) also needs the coverage on the fresh humans. The fresh sample
    reports its Clopper–Pearson lower bound of the coverage at confidence 1 − BETA. After a
    validation stage (``validation``, :func:`compdesign.optimize.coverage.validate`) its
    bound on the validation sample replaces the scenario count as the coverage check (the
    scenarios are still reported).
    """
    from compdesign.optimize.coverage import fresh_bound
    from compdesign.optimize.robust import BETA, population_check

    scen = population_check(result.problem, result.spec, result.compensator, robust["scenarios"])
    pop = population_check(result.problem, result.spec, result.compensator, robust["population"])
    cover = solver["coverage"]
    required = (cover["scenarios"] - cover["discarded"]) / cover["scenarios"]
    verification = dict(result.verification)
    checks = {**verification["checks"], "every_scenario_stable": scen["fraction_stable"] == 1.0}
    if validation is not None:  # the validation sample's bound, not the scenario count, settled the coverage
        checks["validation_coverage"] = validation["bound_met"]
    else:
        checks["scenario_coverage"] = scen["fraction_meeting_constraints"] >= required - 1e-12
    checks["robust_band"] = solver["objective_hz"] > 0
    meeting = round(pop["fraction_meeting_constraints"] * pop["samples"])
    pop = {**pop, "coverage_lower_bound": fresh_bound(meeting, pop["samples"]), "coverage_confidence": 1 - BETA}
    if solver.get("search") == "coverage":  # the coverage asked for, seen on the fresh humans
        checks["fresh_coverage"] = pop["fraction_meeting_constraints"] >= robust.get("coverage", 1.0)
    verification.update(checks=checks, passed=all(checks.values()))
    meta = {k: v for k, v in robust.items() if k not in ("scenarios", "population", "validation", "corners")}
    report = {
        **meta,
        "coverage": robust.get("coverage", 1.0),
        "band_quantile": robust.get("band_quantile", 0.05),
        "scenario_bound": cover,
        "required_scenario_fraction": required,
        "design_scenarios": scen,
        "fresh_sample": pop,
        "validation": validation,
    }
    status = result.status if verification["passed"] else "infeasible"
    return {"verification": verification, "status": status, "robust": report}


__all__ = ["BACKENDS", "DesignResult", "DesignSpec", "design"]
