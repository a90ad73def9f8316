"""scipy backend: differential evolution on the exact metrics.

A global search with no model of the problem: every candidate is scored by
:func:`~compdesign.optimize.spec.assess` (exact band, margins, stability and peak
gain on the design loop), feasible ones by −band and infeasible ones by
10³ + their constraint shortfall. It is the backstop of ``auto`` and the
baseline of ``benchmarks/bench_design.py``. The population is evaluated as one
batch per generation (``vectorized``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from compdesign.optimize.spec import DesignSpec, assess, design_evaluator

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: the baseline the design targets are quoted against: population 30, 300 generations
POPSIZE, MAXITER = 30, 300


def run(
    problem: Problem, spec: DesignSpec, popsize: int = POPSIZE, maxiter: int = MAXITER, vectorized: bool = True
) -> tuple[np.ndarray, dict]:
    """Differential evolution over the log box. Returns θ (1 + 2n,) and statistics.

    ``vectorized`` scores each generation as one batch (``updating="deferred"``);
    otherwise scipy's default DE runs, one candidate per call with immediate
    updating (the classic algorithm, and much slower).
    """
    from scipy.optimize import differential_evolution

    ev = design_evaluator(problem, spec)
    lo, hi = spec.log_bounds()

    def merit(x: np.ndarray) -> np.ndarray | float:
        if vectorized:  # x (d, S): the whole population
            return assess(ev, spec, np.asarray(x).T).merit()
        return float(assess(ev, spec, np.asarray(x)[None]).merit()[0])

    options = {"vectorized": True, "updating": "deferred"} if vectorized else {}
    res = differential_evolution(
        merit, list(zip(lo, hi)), popsize=popsize, maxiter=maxiter, seed=spec.seed, polish=False, tol=0.0, **options
    )
    return res.x, {
        "generations": int(res.nit),
        "evaluations": int(res.nfev) * (popsize * spec.dim if vectorized else 1),
        "popsize": popsize,
        "maxiter": maxiter,
        "vectorized": vectorized,
        "message": str(res.message),
    }
