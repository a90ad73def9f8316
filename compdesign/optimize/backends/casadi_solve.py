"""IPOPT on the band-edge NLP: one solve from a point, cold or warm-started from a primal-dual point.

The first round of a start solves cold; later rounds restart from the previous
round's solution and multipliers (:data:`IPOPT_WARM`). A solve returns a
:class:`Solution`, never raises on an IPOPT failure: ``ok`` says whether the point is finite.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from compdesign.optimize.backends.casadi_nlp import BandEdgeNLP, Slot

#: later rounds restart from the previous round's primal-dual point
IPOPT_WARM = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-8,
    "ipopt.warm_start_mult_bound_push": 1e-8,
    "ipopt.mu_init": 1e-5,
}
IPOPT_OPTIONS = {
    "ipopt.print_level": 0,
    "print_time": False,
    "ipopt.sb": "yes",
    "ipopt.max_iter": 250,
    "ipopt.mu_strategy": "adaptive",
    "ipopt.tol": 1e-10,
    "ipopt.constr_viol_tol": 1e-10,
    "ipopt.acceptable_tol": 1e-8,
}
#: the derivative functions that IPOPT's solvers of one NLP share: nlpsol option → the built solver's function
DERIVATIVES = {"hess_lag": "nlp_hess_l", "jac_g": "nlp_jac_g", "grad_f": "nlp_grad_f"}


@dataclass(frozen=True)
class Duals:
    """IPOPT's multipliers of one solve: of the variable bounds (n_x,) and of the constraints (n_g,)."""

    lam_x: np.ndarray
    lam_g: np.ndarray


@dataclass(frozen=True)
class Solution:
    """One IPOPT solve: θ = ln[K, z…, p…] (d,), the band edge u = ln ω_b [ln rad/s], the multipliers
    (to warm-start the next round), IPOPT's iteration count and return status, and whether x is finite."""

    theta: np.ndarray
    u: float
    duals: Duals
    iterations: int
    status: str
    ok: bool


class BandEdgeSolver:
    """IPOPT solvers of one :class:`~compdesign.optimize.backends.casadi_nlp.BandEdgeNLP` (cold now, warm on first use)."""

    def __init__(self, nlp: BandEdgeNLP, max_iter: int | None = None) -> None:
        self.nlp = nlp
        self.options = {**IPOPT_OPTIONS, **({"ipopt.max_iter": max_iter} if max_iter else {})}
        self.cold = nlp.ca.nlpsol("band_edge", "ipopt", nlp.nlp, self.options)
        self._warm: Any = None

    @property
    def warm(self) -> Any:
        """The same NLP with IPOPT's warm start, built on first use from the cold solver's derivative
        functions (the same functions: the same iterates; a quarter of the build time)."""
        if self._warm is None:
            shared = {option: self.cold.get_function(name) for option, name in DERIVATIVES.items()}
            options = {**self.options, **IPOPT_WARM, **shared}
            self._warm = self.nlp.ca.nlpsol("band_edge_warm", "ipopt", self.nlp.nlp, options)
        return self._warm

    def solve(
        self,
        theta: np.ndarray,
        u: float,
        slots: list[Slot | None],
        peak: float | None,
        tied: bool,
        t_extra: dict[int, np.ndarray],
        w_extra: np.ndarray,
        duals: Duals | None,
    ) -> Solution:
        """One IPOPT solve from θ (d,) and u with slot contents ``slots`` (see :meth:`BandEdgeNLP.bounds`).

        Warm-started from ``duals`` when given, cold otherwise.
        """
        b = self.nlp.bounds(slots, peak, tied, t_extra, w_extra)
        x0 = np.clip(np.concatenate([theta, [u], b.x_slots]), b.lbx, b.ubx)
        args: dict[str, Any] = dict(x0=x0, lbx=b.lbx, ubx=b.ubx, lbg=b.lbg, ubg=b.ubg, p=b.params)
        solver = self.cold
        if duals is not None:
            solver = self.warm
            args.update(lam_x0=duals.lam_x, lam_g0=duals.lam_g)
        sol = solver(**args)
        stats = solver.stats()
        xs = np.array(sol["x"]).ravel()
        n_theta = self.nlp.n_theta
        return Solution(
            theta=xs[:n_theta],
            u=xs[n_theta],
            duals=Duals(np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel()),
            iterations=stats["iter_count"],
            status=stats["return_status"],
            ok=bool(np.all(np.isfinite(xs))),
        )
