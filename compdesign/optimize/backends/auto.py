"""``auto``: screening, multistart IPOPT, discrete-loop polish, and fallbacks.

1. Screen a Halton sample of the box exactly on the design loop (one batch).
2. Polish the best distinct candidates with the casadi band-edge NLP.
3. Verify the best on the exact discrete loop. If a constraint fails there, or
   the verified band falls short of the design-loop band, polish it again with
   the discrete loop as the design loop and keep the better verified design.
4. If no start is feasible, seed IPOPT from the cvxpy convex initialiser (thesis
   transparency only), and as a last resort run a short differential evolution
   (the scipy backend).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from compdesign.optimize.backends import casadi as casadi_backend
from compdesign.optimize.backends import cvxpy as cvxpy_backend
from compdesign.optimize.backends import scipy as scipy_backend
from compdesign.optimize.result import verify
from compdesign.optimize.search import screen
from compdesign.optimize.spec import DesignSpec

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: a verified band below this fraction of the design-loop band triggers the discrete polish
DISCRETE_SHORTFALL = 0.999
#: generations of the last-resort differential evolution
FALLBACK_GENERATIONS = 60


def run(problem: Problem, spec: DesignSpec) -> tuple[np.ndarray, dict]:
    """The ``auto`` backend. Returns θ and statistics of every stage."""
    stages: dict[str, dict] = {}
    t0 = time.perf_counter()
    scr = screen(problem, spec)
    stages["screen"] = {
        "candidates": int(scr.theta.shape[0]),
        "feasible": int(scr.assessment.feasible.sum()),
        "seconds": round(time.perf_counter() - t0, 4),
    }
    t0 = time.perf_counter()
    results, stats = casadi_backend.polish_all(problem, spec, scr)
    best = casadi_backend.best_of(results)
    stages["casadi"] = {**stats, "seconds": round(time.perf_counter() - t0, 4)}

    if not best.assessment.feasible[0] and spec.transparency == "thesis":  # the convex program is G_transp's
        t0 = time.perf_counter()
        seeds = cvxpy_backend.initial_points(problem, spec, scr)
        more = casadi_backend.designer(problem, spec).polish(seeds) if len(seeds) else []
        stats = {"starts": len(more)}
        stages["cvxpy_init"] = {**stats, "seeds": int(len(seeds)), "seconds": round(time.perf_counter() - t0, 4)}
        best = casadi_backend.best_of(results + more)
    theta = best.theta
    if not best.assessment.feasible[0]:
        t0 = time.perf_counter()
        theta_de, stats = scipy_backend.run(problem, spec, maxiter=FALLBACK_GENERATIONS)
        stages["scipy_fallback"] = {**stats, "seconds": round(time.perf_counter() - t0, 4)}
        theta = theta_de

    # the exact discrete loop decides
    t0 = time.perf_counter()
    check = verify(problem, spec, spec.compensator(theta))
    design_band = float(best.assessment.band_hz[0])
    if spec.loop != "discrete" and (not check["passed"] or check["band_hz"] < DISCRETE_SHORTFALL * design_band):
        dspec = replace(spec, loop="discrete")
        polished = casadi_backend.designer(problem, dspec).polish(theta[None])[0]
        alt = verify(problem, spec, dspec.compensator(polished.theta))
        better = alt["passed"] and (not check["passed"] or alt["band_hz"] > check["band_hz"])
        stages["discrete_polish"] = {
            "used": bool(better),
            "band_hz": alt["band_hz"],
            "seconds": round(time.perf_counter() - t0, 4),
        }
        if better:
            theta = polished.theta
    return np.asarray(theta), {"stages": stages}
