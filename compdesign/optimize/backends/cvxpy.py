"""cvxpy backend: with the poles fixed, a convex (inner-linearised) program in the numerator.

With the poles p_i fixed, C(s) = N(s)/D(s) where N(s) = Σ_k c_k·s^k is linear in
its coefficients c. Every response of the loop is then linear in c:
G_transp = N·(G_transp/C)/D and L = N·(L/C)/D. So

* the upper corridor |G_transp| ≤ 10^{ℓ/20} and the peak gain |C| ≤ 10^{g/20}
  are convex (second-order cone) constraints;
* the lower corridor |G_transp| ≥ 10^{−ℓ/20} is inner-linearised about the current
  phase φ: Re(G·e^{−jφ}) ≥ 10^{−ℓ/20} implies it;
* the margins are enforced by keeping L out of the disc |1 + L| < r with
  r = max(2·sin(PM/2), 1 − 10^{−GM/20}) (outside it, PM ≥ 2·arcsin(r/2) and
  GM ≥ −20·log10(1 − r)), inner-linearised about the current L.

For a band edge ω_b the program is a feasibility problem (minimal slack); the
edge is found by bisection, re-linearising at each step. The numerator's roots
are then projected onto real, negative roots (the lead/lag form), and the result
is assessed exactly like every other backend. Data enter as cvxpy Parameters, so
the program is compiled once per pole set (DPP).
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import numpy as np

from compdesign.analysis.loops import HapticLoop
from compdesign.errors import ProblemError
from compdesign.optimize.spec import DesignSpec, assess, design_evaluator

if TYPE_CHECKING:
    from compdesign.model.problem import Problem
    from compdesign.optimize.search import Screen

#: band points of the moving grid, loop and peak-gain grid sizes
BAND_POINTS, LOOP_POINTS, PEAK_POINTS = 40, 80, 40
#: bisection steps on ln ω_b and re-linearisations per step
BISECTION_STEPS, LINEARISATIONS = 14, 2
#: pole sets tried by the backend on its own, and when it seeds auto
POLE_SETS, SEED_POLE_SETS = 6, 3


class NumeratorProgram:
    """The convex program for one pole set (compiled once, re-solved with new data)."""

    def __init__(self, problem: Problem, spec: DesignSpec, poles: np.ndarray):
        import cvxpy as cp

        self.problem, self.spec, self.poles = problem, spec, np.asarray(poles, float)
        self.loop = HapticLoop.from_problem(problem, spec.arch, spec.loop)
        n = spec.sections
        self.c = cp.Variable(n + 1, nonneg=True)  # N(s) = Σ c_k s^k, positive coefficients
        self.slack = cp.Variable(nonneg=True)
        # DPP: every parameter multiplies the variable at most once
        self.band_re, self.band_im = cp.Parameter((BAND_POINTS, n + 1)), cp.Parameter((BAND_POINTS, n + 1))
        self.band_lin = cp.Parameter((BAND_POINTS, n + 1))  # Re(e^{−jφ}·basis): the linearised lower corridor
        self.loop_lin = cp.Parameter((LOOP_POINTS, n + 1))  # Re(conj(d)·basis), d the unit direction of 1 + L
        self.dir_re = cp.Parameter(LOOP_POINTS)
        half = problem.band_db - spec.band_guard_db
        hi, lo = 10 ** (half / 20), 10 ** (-half / 20)
        g_re, g_im = self.band_re @ self.c, self.band_im @ self.c
        pm = np.radians(spec.min_pm_deg + spec.pm_guard_deg)
        self.radius = max(2 * np.sin(pm / 2), 1 - 10 ** (-(spec.min_gm_db + spec.gm_guard_db) / 20))
        cons = [
            cp.square(g_re) + cp.square(g_im) <= hi**2,
            self.band_lin @ self.c >= lo - self.slack,
            self.dir_re + self.loop_lin @ self.c >= self.radius - self.slack,
        ]
        k_lo, k_hi = spec.gain_bounds
        cons += [self.c[n] >= k_lo, self.c[n] <= k_hi]
        if spec.max_gain_db is not None:
            w = np.logspace(
                np.log10(spec.root_bounds_rad_s[0]) - 2, np.log10(spec.root_bounds_rad_s[1]) + 2, PEAK_POINTS
            )
            p_re, p_im = self._basis(w, w)
            cons.append(cp.square(p_re @ self.c) + cp.square(p_im @ self.c) <= 10 ** (spec.max_gain_db / 10))
        self.program = cp.Problem(cp.Minimize(self.slack), cons)
        f_lo = max(0.05, problem.f_min_hz)
        w_loop = 2 * np.pi * np.logspace(np.log10(f_lo), np.log10(0.5 / problem.T * 0.999), LOOP_POINTS)
        t0, l0 = self.loop.factors(w_loop[None])
        self.loop_basis = self._basis(w_loop, self.loop.compensator_frequency(w_loop), l0[0])

    def _basis(
        self, omega: np.ndarray, comp_omega: np.ndarray, factor: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Re and Im of (jΩ)^k·factor/D(jΩ): (F, n + 1) each, so that response = basis @ c."""
        s = 1j * comp_omega
        d = np.prod(s[:, None] + self.poles[None, :], axis=1)
        rows = s[:, None] ** np.arange(self.spec.sections + 1)[None, :] / d[:, None]
        if factor is not None:
            rows = rows * factor[:, None]
        return rows.real, rows.imag

    def _band_basis(self, band_rad_s: float) -> tuple[np.ndarray, np.ndarray]:
        w = np.exp(np.linspace(np.log(2 * np.pi * self.problem.f_min_hz), np.log(band_rad_s), BAND_POINTS))
        t0, _ = self.loop.factors(w[None])
        return self._basis(w, self.loop.compensator_frequency(w), t0[0])

    def feasible(self, band_rad_s: float, c_ref: np.ndarray) -> np.ndarray | None:
        """Numerator coefficients meeting the program at this band edge, or None."""
        import cvxpy as cp

        b_re, b_im = self._band_basis(band_rad_s)
        self.band_re.value, self.band_im.value = b_re, b_im
        band, loop = b_re + 1j * b_im, self.loop_basis[0] + 1j * self.loop_basis[1]
        c = c_ref
        for _ in range(LINEARISATIONS):
            phase = np.exp(-1j * np.angle(band @ c))
            self.band_lin.value = (phase[:, None] * band).real
            one_l = 1 + loop @ c
            unit = one_l / np.maximum(np.abs(one_l), 1e-12)
            self.loop_lin.value = (np.conj(unit)[:, None] * loop).real
            self.dir_re.value = unit.real
            try:
                with warnings.catch_warnings():  # "may be inaccurate": every result is assessed exactly anyway
                    warnings.simplefilter("ignore", UserWarning)
                    self.program.solve(solver="CLARABEL")
            except cp.error.SolverError:  # a numerically failed conic solve is an infeasible step
                return None
            if self.c.value is None:
                return None
            c = np.maximum(self.c.value, 0.0)
        return c if self.slack.value is not None and self.slack.value <= 1e-7 else None

    def bisect(self, c_ref: np.ndarray) -> np.ndarray | None:
        """The widest band edge the program reaches from ``c_ref``; its coefficients."""
        lo = np.log(2 * np.pi * self.problem.f_min_hz * 1.05)
        hi = np.log(np.pi / self.problem.T)
        best = self.feasible(np.exp(lo), c_ref)
        if best is None:
            return None
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            c = self.feasible(np.exp(mid), best)
            if c is None:
                hi = mid
            else:
                lo, best = mid, c
        return best


def lead_lag_theta(spec: DesignSpec, c: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """θ of the lead/lag compensator nearest to N(s)/D(s): roots made real and negative, boxed."""
    roots = np.roots(c[::-1])
    zeros = np.abs(roots)  # mirror right-half-plane roots; complex pairs → their modulus
    lo, hi = spec.log_bounds()
    theta = np.log(np.concatenate([[c[-1]], np.sort(zeros), poles]))
    return np.clip(theta, lo, hi)


def _numerator(spec: DesignSpec, theta: np.ndarray) -> np.ndarray:
    g, z, _ = spec.unpack(theta)
    return (g[0] * np.poly(-z[0]))[::-1]  # ascending powers


def from_screen(problem: Problem, spec: DesignSpec, scr: Screen, pole_sets: int) -> list[np.ndarray]:
    """Convex designs for the poles of the best screened candidates (θ each)."""
    out = []
    for theta in scr.starts(pole_sets)[0]:
        poles = np.exp(theta[1 + spec.sections :])
        prog = NumeratorProgram(problem, spec, poles)
        c = prog.bisect(_numerator(spec, theta))
        if c is not None and np.all(np.isfinite(c)) and c[-1] > 0:
            out.append(lead_lag_theta(spec, c, poles))
    return out


def initial_points(problem: Problem, spec: DesignSpec, scr: Screen) -> np.ndarray:
    """Seeds for the casadi backend when the screening found nothing feasible."""
    pts = from_screen(problem, spec, scr, SEED_POLE_SETS)
    return np.array(pts) if pts else np.zeros((0, spec.dim))


def run(problem: Problem, spec: DesignSpec, pole_sets: int = POLE_SETS) -> tuple[np.ndarray, dict]:
    """The cvxpy backend on its own: best exact design over the screened pole sets."""
    from compdesign.optimize.search import screen

    if spec.transparency != "thesis":
        raise ProblemError(
            f"--backend cvxpy: designs for the thesis transparency only, not --transparency "
            f"{spec.transparency} (use auto, casadi or scipy)"
        )
    scr = screen(problem, spec)
    cands = from_screen(problem, spec, scr, pole_sets)
    if not cands:
        best = scr.starts(1)[0][0]
        return best, {"pole_sets": pole_sets, "convex_designs": 0}
    a = assess(design_evaluator(problem, spec), spec, np.array(cands))
    return np.array(cands)[int(np.argmin(a.merit()))], {"pole_sets": pole_sets, "convex_designs": len(cands)}
