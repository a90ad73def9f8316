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

from compdesign.errors import ProblemError
from compdesign.optimize.result import DesignResult, finalize
from compdesign.optimize.spec import DesignSpec

BACKENDS = ("auto", "casadi", "scipy", "cvxpy")


def _backend_run(name: str) -> Callable:
    """The ``run(problem, spec) -> (theta, solver)`` of a backend (imported on demand)."""
    from compdesign.optimize.backends import auto, casadi, cvxpy, scipy

    runs: dict[str, Callable] = {"auto": auto.run, "casadi": casadi.run, "scipy": scipy.run, "cvxpy": cvxpy.run}
    return runs[name]


def design(
    problem,
    arch: str,
    backend: str = "auto",
    axis: str | None = None,
    spec: DesignSpec | None = None,
    robust: dict | None = None,
    **overrides,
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
        ``{"scenarios": {key: (S,)}, "population": {key: (N,)}, "objective": "worst"|"p5",
        "range": name, ...}`` — scenario 0 the nominal, the population a fresh sample
        for the verification; other keys are recorded in the result
    """
    if backend not in BACKENDS:
        raise ProblemError(f"--backend {backend}: unknown backend (known: {', '.join(BACKENDS)})")
    if robust is not None and overrides.get("loop") is None:
        # the scenarios' margins are met on the design loop with no discrete polish after it: the zoh loop,
        # whose margins are the discrete loop's to the guards (the continuous loop's are up to ~1 dB higher)
        overrides = {**overrides, "loop": "zoh"}
    spec = spec or DesignSpec.from_problem(problem, arch, **overrides)
    t0 = time.perf_counter()
    if robust is None:
        theta, solver = _backend_run(backend)(problem, spec)
    else:
        from compdesign.optimize import robust as robust_mod

        if robust.get("objective", "worst") not in robust_mod.OBJECTIVES:
            raise ProblemError(f"--robust-objective {robust['objective']}: unknown (known: worst, p5)")
        theta, solver = robust_mod.run(problem, spec, robust["scenarios"], robust.get("objective", "worst"))
        backend = "robust"
    t1 = time.perf_counter()
    result = finalize(problem, axis or problem.name, spec, backend, theta, solver, {})
    changes = {}
    if robust is not None:
        changes = _robust_report(result, robust)
    t2 = time.perf_counter()
    timings = {"design": round(t1 - t0, 4), "verification": round(t2 - t1, 4), "total": round(t2 - t0, 4)}
    return DesignResult(**{**result.__dict__, **changes, "timings": timings})


def _robust_report(result: DesignResult, robust: dict) -> dict:
    """Every design scenario and a fresh population on the exact discrete loop; the verdict."""
    from compdesign.optimize.robust import population_check

    scen = population_check(result.problem, result.spec, result.compensator, robust["scenarios"])
    pop = population_check(result.problem, result.spec, result.compensator, robust["population"])
    verification = dict(result.verification)
    checks = {**verification["checks"], "every_scenario": scen["fraction_meeting_constraints"] == 1.0}
    verification.update(checks=checks, passed=all(checks.values()))
    meta = {k: v for k, v in robust.items() if k not in ("scenarios", "population")}
    report = {**meta, "objective": robust.get("objective", "worst"), "design_scenarios": scen, "fresh_sample": pop}
    status = result.status if verification["passed"] else "infeasible"
    return {"verification": verification, "status": status, "robust": report}


__all__ = ["BACKENDS", "DesignResult", "DesignSpec", "design"]
