"""Compensator design: every backend returns the same :class:`DesignResult`.

Backends (``backend=``): ``auto`` (default; screening, multistart IPOPT,
discrete polish, fallbacks), ``casadi`` (multistart IPOPT on the band-edge NLP),
``scipy`` (differential evolution on the exact metrics) and ``cvxpy`` (convex
program in the numerator with the poles fixed, bisection on the band edge).
Heavy solver modules are imported inside the backends.
"""

from __future__ import annotations

import time
from importlib import import_module

from ..errors import ProblemError
from .result import DesignResult, finalize
from .spec import DesignSpec

BACKENDS = ("auto", "casadi", "scipy", "cvxpy")
_MODULES = {"auto": "auto", "casadi": "casadi_backend", "scipy": "scipy_backend", "cvxpy": "cvxpy_backend"}


def design(problem, arch: str, backend: str = "auto", axis: str | None = None, spec: DesignSpec | None = None,
           **overrides) -> DesignResult:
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
    """
    if backend not in BACKENDS:
        raise ProblemError(f"--backend {backend}: unknown backend (known: {', '.join(BACKENDS)})")
    spec = spec or DesignSpec.from_problem(problem, arch, **overrides)
    t0 = time.perf_counter()
    theta, solver = import_module(f".{_MODULES[backend]}", __name__).run(problem, spec)
    t1 = time.perf_counter()
    result = finalize(problem, axis or problem.name, spec, backend, theta, solver, {})
    t2 = time.perf_counter()
    return DesignResult(**{**result.__dict__, "timings": {"design": round(t1 - t0, 4),
                                                          "verification": round(t2 - t1, 4),
                                                          "total": round(t2 - t0, 4)}})


__all__ = ["BACKENDS", "DesignResult", "DesignSpec", "design"]
