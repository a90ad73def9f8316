"""Calibration of a device axis to the thesis's experimental margins and bands.

The thesis measured, on each axis of its 3-DOF interface, the GM and PM (with
their crossover frequencies on Y and Z) and the ±3 dB band of four cases
(chapter IV, Tables 4-1 to 4-4): A open-loop force control, B the same with the
thesis's compensator C_h1, C closed-loop force control, D the same with C_h2. It
gives no plant model per axis. The free parameters — those of
``[calibration.bounds]`` or any sweepable key with bounds given otherwise, the
human's included — are fitted by bounded least squares to every case with
targets (or the cases asked for) on the exact discrete loop: a space-filling
screening of the box, then trust-region least squares from the best distinct
screening points and from the problem's own values.

Residuals (dimensionless: each figure divided by the standard deviation assumed
for its measurement): (PM − PM*)/4°, (|GM| − GM*)/1.2 dB, ln(f/f*)/ln 2.5 for
crossover frequencies, and ln((b + 0.1 Hz)/(b* + 0.1 Hz))/ln 2.5 for bands (the
offset lets a measured band of 0 Hz count). A band target is compared with the
transparency definition the measurement used (``[calibration] transparency``).

Every fit reports its parameters' uncertainty (:mod:`.uncertainty`: standard
errors and a 95 % confidence region from the Jacobian, checked by a parametric
bootstrap), flags every value on a bound, and is validated case by case: for each
case, a fit on the other cases predicts it (leave-one-case-out). Where the fit misses,
:func:`global_search` asks the requirement itself of the whole box: the smallest largest
violation of PM ±10° / GM ±3 dB over the cases that differential evolution finds.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from compdesign.analysis.evaluation import BatchMetrics, Evaluator
from compdesign.errors import ProblemError
from compdesign.model.compensator import Compensator
from compdesign.model.problem import CALIBRATION_CASES, from_dict
from compdesign.studies.uncertainty import (
    Estimate,
    ParameterSpace,
    bootstrap,
    current_values,
    estimate,
    jacobian,
    with_bootstrap,
)

if TYPE_CHECKING:
    from scipy.optimize import OptimizeResult

    from compdesign.model.problem import Problem

#: architecture and whether the thesis's compensator is used, per case
CASES = {"A": ("open", False), "B": ("open", True), "C": ("closed", False), "D": ("closed", True)}
#: residual scales: the assumed measurement standard deviations (module docstring)
PM_SCALE_DEG, GM_SCALE_DB, FREQ_SCALE, BAND_FLOOR_HZ = 4.0, 1.2, np.log(2.5), 0.1
#: the required fit on every fitted case
PM_TOL_DEG, GM_TOL_DB = 10.0, 3.0
#: a margin that does not exist (no crossover) is scored as this
MISSING_PM_DEG, MISSING_GM_DB, MISSING_HZ = 180.0, 100.0, 1e3
#: residual added when a fitted case is unstable (an unstable model cannot be the device)
UNSTABLE_PENALTY = 10.0
#: space-filling screening points and their evaluation chunk
SCREEN_SAMPLES, SCREEN_CHUNK = 4096, 256
#: screening points closer than this (unit box) to a chosen start are not started from
START_SEPARATION = 0.25
#: least-squares budget of each start's probe and of a finalist, finalists, starts of a leave-one-case-out fit
PROBE_NFEV, MAX_NFEV, FINALISTS, LOO_STARTS = 12, 100, 3, 4
#: parametric bootstrap replicates checking the Jacobian's standard errors
BOOTSTRAP_SAMPLES = 32
#: named range giving the bounds of free human.* keys that [calibration.bounds] leaves out
HUMAN_RANGE = "literature"


def free_parameters(
    problem: Problem, keys: Iterable[str] | None = None, bounds: dict | None = None, human_range: str = HUMAN_RANGE
) -> ParameterSpace:
    """The free parameters of a calibration and their bounds.

    ``keys`` default to those of ``[calibration.bounds]``. A key's bounds come from
    ``bounds`` (``--bounds``), else ``[calibration.bounds]``, else, for ``human.*``
    keys, the named range ``human_range`` of ``problems/human-ranges.toml``.
    """
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import load_ranges

    table = dict(problem.calibration.bounds) if problem.calibration else {}
    keys = list(keys) if keys else list(table)
    given = dict(bounds or {})
    found: dict = {}
    human = None
    for key in keys:
        if key in given:
            found[key] = given[key]
        elif key in table:
            found[key] = table[key]
        elif key.startswith("human.") and key in SWEEPABLE:
            human = human or {p.key: (p.low, p.high) for p in load_ranges(human_range, SWEEPABLE).parameters}
            if key not in human:
                raise ProblemError(f"--free {key}: no bounds (not in [calibration.bounds], --bounds or {human_range})")
            found[key] = human[key]
        else:
            raise ProblemError(f"--free {key}: no bounds: give them in [calibration.bounds] or --bounds {key}=LOW:HIGH")
    unused = sorted(set(given) - set(found))
    if unused:
        raise ProblemError(f"--bounds {unused[0]}: not a free parameter (add it to --free)")
    space = ParameterSpace.from_bounds(found, f"{problem.source}: calibration")
    return space


def with_values(problem: Problem, keys: Iterable[str], values: Iterable[float]) -> Problem:
    """The problem with ``keys`` set to ``values``, validated like the file."""
    data = copy.deepcopy(problem.data)
    for key, value in zip(keys, values):
        table, name = key.split(".")
        data[table][name] = float(value)
    return from_dict(data, problem.source, problem.name)


def case_figures(
    problem: Problem, values: dict, cases: Iterable[str], transparency: str = "thesis"
) -> dict[str, BatchMetrics]:
    """Band and margins of ``cases`` on the exact discrete loop, for ``problem`` with
    ``values`` (dotted key → (N,), empty for the problem itself): case → BatchMetrics (N,).

    Cases of one architecture share its evaluator (the plant's response is computed
    once); ``transparency`` is the definition of the band (``thesis`` or ``impedance``).
    """
    evaluators: dict[str, Evaluator] = {}
    out = {}
    for case in cases:
        arch, compensated = CASES[case]
        if arch not in evaluators:
            evaluators[arch] = Evaluator.for_values(problem, arch, "discrete", values, transparency=transparency)
        out[case] = evaluators[arch].population(problem.reference(arch) if compensated else Compensator(1.0))
    return out


def figures_row(ev: BatchMetrics, b: int) -> dict:
    """The figures of row b that the thesis measured (None where a margin does not exist)."""

    def finite(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None

    return {
        "pm_deg": finite(ev.pm_deg[b]),
        "pm_hz": finite(ev.pm_hz[b]),
        "gm_db": finite(abs(ev.gm_db[b])) if np.isfinite(ev.gm_db[b]) else None,
        "gm_hz": finite(ev.gm_hz[b]),
        "band_hz": float(ev.band_hz[b]),
        "stable": bool(ev.stable[b]),
    }


def residuals(model: dict, target: dict) -> np.ndarray:
    """Scaled residuals of one case (module docstring), in the order of the target's keys: (r,)."""
    out = []
    for key, want in target.items():
        got = model[key]
        if key == "pm_deg":
            out.append(((got if got is not None else MISSING_PM_DEG) - want) / PM_SCALE_DEG)
        elif key == "gm_db":
            out.append(((got if got is not None else MISSING_GM_DB) - want) / GM_SCALE_DB)
        elif key == "band_hz":
            out.append(np.log((got + BAND_FLOOR_HZ) / (want + BAND_FLOOR_HZ)) / FREQ_SCALE)
        else:
            out.append(np.log((got if got is not None else MISSING_HZ) / want) / FREQ_SCALE)
    return np.array(out)


class Fit:
    """Scaled residuals of the fitted cases for batches of unit-box points.

    The residual vector is the cases' residuals in case order, then one stability
    residual (0, or ``UNSTABLE_PENALTY`` if a fitted case is unstable).
    """

    def __init__(
        self,
        problem: Problem,
        space: ParameterSpace,
        cases: Iterable[str],
        transparency: str = "thesis",
        figures: Collection[str] | None = None,
    ) -> None:
        self.problem, self.space, self.cases, self.transparency = problem, space, tuple(cases), transparency
        self.figures = tuple(figures) if figures is not None else None
        targets = problem.calibration.targets  # type: ignore[union-attr]
        #: case → its targets (only ``figures`` of them, when given)
        self.targets = {
            c: {k: v for k, v in targets[c].items() if self.figures is None or k in self.figures} for c in self.cases
        }
        sizes = [len(self.targets[c]) for c in self.cases]
        edges = np.cumsum([0, *sizes])
        #: case → slice of its residuals
        self.slices = {c: slice(int(edges[i]), int(edges[i + 1])) for i, c in enumerate(self.cases)}

    def residuals(self, unit: np.ndarray) -> np.ndarray:
        """(B, d) → (B, r)."""
        cols = self.space.columns(self.space.values(unit))
        figs = case_figures(self.problem, cols, self.cases, self.transparency)
        rows = []
        for b in range(unit.shape[0]):
            r = [residuals(figures_row(figs[c], b), self.targets[c]) for c in self.cases]
            r.append(np.array([0.0 if all(figs[c].stable[b] for c in self.cases) else UNSTABLE_PENALTY]))
            rows.append(np.concatenate(r))
        return np.array(rows)

    def fun(self, u: np.ndarray) -> np.ndarray:
        return self.residuals(u[None])[0]

    def jac(self, u: np.ndarray, step: float = 1e-4) -> np.ndarray:
        """Forward differences, all d perturbations in one batch (inward at the box edge): (r, d)."""
        sign = np.where(u < 1 - step, 1.0, -1.0)
        r = self.residuals(np.vstack([u, u + np.diag(step * sign)]))
        return ((r[1:] - r[0]) / (step * sign[:, None])).T

    def restrict(self, cases: Iterable[str]) -> Fit:
        return Fit(self.problem, self.space, cases, self.transparency, self.figures)

    def columns(self, cases: Iterable[str]) -> np.ndarray:
        """Indices of the residuals of ``cases`` and of the stability residual: (r',)."""
        idx = [np.arange(self.slices[c].start, self.slices[c].stop) for c in cases]
        return np.concatenate([*idx, [sum(len(t) for t in self.targets.values())]])


def screen(fit: Fit, samples: int, seed: int, progress: Callable | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Scrambled-Sobol points of the unit box (N, d) and their residuals (N, r)."""
    from scipy.stats import qmc

    unit = qmc.Sobol(fit.space.dim, scramble=True, seed=np.random.default_rng(seed)).random(samples)
    rows = []
    for s in range(0, samples, SCREEN_CHUNK):
        rows.append(fit.residuals(unit[s : s + SCREEN_CHUNK]))
        if progress:
            progress(min(s + SCREEN_CHUNK, samples), samples)
    return unit, np.vstack(rows)


def distinct_best(unit: np.ndarray, cost: np.ndarray, count: int) -> list[np.ndarray]:
    """The ``count`` lowest-cost points, no two closer than ``START_SEPARATION``."""
    chosen: list[int] = []
    for i in np.argsort(cost, kind="stable"):
        if all(np.linalg.norm(unit[i] - unit[j]) > START_SEPARATION for j in chosen):
            chosen.append(int(i))
        if len(chosen) == count:
            break
    return [unit[i] for i in chosen]


def local_fits(
    fit: Fit, starts: list[np.ndarray], progress: Callable | None = None, keep: int = FINALISTS
) -> OptimizeResult:
    """Bounded trust-region least squares: ``PROBE_NFEV`` steps from every start, then the ``keep``
    best continued to convergence; the best result (scipy OptimizeResult)."""
    from scipy.optimize import least_squares

    def solve(u0: np.ndarray, nfev: int) -> OptimizeResult:
        return least_squares(fit.fun, u0, jac=fit.jac, bounds=(0.0, 1.0), method="trf", max_nfev=nfev)

    probes = []
    for i, u0 in enumerate(starts):
        probes.append(solve(u0, PROBE_NFEV))
        if progress:
            progress(i + 1, len(starts) + keep)
    probes.sort(key=lambda r: r.cost)
    best = probes[0]
    for i, r in enumerate(probes[:keep]):
        res = r if r.status != 0 else solve(r.x, MAX_NFEV)  # status 0: the probe ran out of steps
        if res.cost < best.cost:
            best = res
        if progress:
            progress(len(starts) + i + 1, len(starts) + keep)
    return best


@dataclass(frozen=True)
class CalibrationResult:
    """Fitted parameters, their uncertainty, and target vs model for every case.

    Attributes
    ----------
    axis : the problem's name
    fitted : the cases fitted
    transparency : the band definition compared with the band targets
    keys, values : the free parameters and their fitted values
    bounds : key → (low, high)
    cost : ½·Σ r² at the optimum
    starts : local fits run
    estimate : standard errors, intervals, determination and bound flags
    bootstrap : the parametric bootstrap's standard errors beside the Jacobian's
    cases : case → {"target", "model", "difference", "residual", "fitted", ...}
    leave_one_out : case → the same for a fit on the other cases, with its parameters
    consistency : model-free checks between the measurements (:func:`measurement_consistency`)
    global_search : the smallest largest violation over the whole box (:func:`global_search`), if run
    seed : the random seed of the screening and bootstrap
    passed : every fitted case within PM ±10°, GM ±3 dB and stable
    """

    axis: str
    fitted: tuple[str, ...]
    transparency: str
    keys: tuple[str, ...]
    values: tuple[float, ...]
    bounds: dict
    cost: float
    starts: int
    estimate: Estimate
    bootstrap: dict | None
    cases: dict
    leave_one_out: dict = field(default_factory=dict)
    consistency: list = field(default_factory=list)
    global_search: GlobalSearch | None = None
    seed: int = 0
    passed: bool = False

    @property
    def on_bound(self) -> list[str]:
        return self.estimate.on_bound

    def to_dict(self) -> dict:
        return {
            "axis": self.axis,
            "fitted_cases": list(self.fitted),
            "transparency": self.transparency,
            "parameters": dict(zip(self.keys, self.values)),
            "bounds": {k: list(v) for k, v in self.bounds.items()},
            "cost": self.cost,
            "starts": self.starts,
            "uncertainty": self.estimate.to_dict(),
            "bootstrap": self.bootstrap,
            "on_bound": {k: b for k, b in zip(self.keys, self.estimate.bound) if b},
            "near_bound": {k: b for k, b in zip(self.keys, self.estimate.near) if b},
            "cases": self.cases,
            "leave_one_out": self.leave_one_out,
            "consistency": self.consistency,
            "global_search": self.global_search.to_dict() if self.global_search else None,
            "seed": self.seed,
            "required": {"pm_tol_deg": PM_TOL_DEG, "gm_tol_db": GM_TOL_DB, "cases": list(self.fitted)},
            "passed": self.passed,
        }


def calibrate(
    problem: Problem,
    cases: Iterable[str] | None = None,
    keys: Iterable[str] | None = None,
    bounds: dict | None = None,
    starts: int | None = None,
    seed: int = 0,
    human_range: str = HUMAN_RANGE,
    validate: bool = True,
    bootstrap_samples: int = BOOTSTRAP_SAMPLES,
    screen_samples: int = SCREEN_SAMPLES,
    progress: Callable[[str, int, int], None] | None = None,
    global_generations: int = 0,
) -> CalibrationResult:
    """Fit the free parameters of ``problem`` to its measured cases; report every case.

    Parameters
    ----------
    problem : a Problem with a ``[calibration]`` table
    cases : cases to fit (default: every case with targets)
    keys, bounds, human_range : the free parameters (:func:`free_parameters`)
    starts : local fits (default ``[calibration].starts``): the problem's values and the best distinct
        screening points
    seed : seed of the screening's scrambled Sobol points and of the bootstrap
    validate : also run the leave-one-case-out fits
    bootstrap_samples : parametric bootstrap replicates (0: none)
    screen_samples : space-filling points screened for starts
    progress : ``progress(stage, i, n)`` after each step of a stage
    global_generations : generations of the :func:`global_search` over the whole box (0: none), reported
        beside the fit (which it leaves as it is)
    """
    if problem.calibration is None:
        raise ProblemError(f"{problem.source}: no [calibration] table: nothing to calibrate")
    targets = problem.calibration.targets
    if not targets:
        raise ProblemError(f"{problem.source}: no calibration.targets: no measured case to calibrate to")
    cases = tuple(cases) if cases else tuple(c for c in CALIBRATION_CASES if c in targets)
    for c in cases:
        if c not in targets:
            raise ProblemError(f"--cases {c}: {problem.source} has no calibration.targets.{c}")
    space = free_parameters(problem, keys, bounds, human_range)
    fit = Fit(problem, space, cases, problem.calibration.transparency)
    n_starts = starts or problem.calibration.starts

    def stage(name: str) -> Callable[[int, int], None] | None:
        return (lambda i, n: progress(name, i, n)) if progress else None

    unit, screened = screen(fit, screen_samples, seed, stage("screen"))
    cost = 0.5 * np.sum(screened**2, axis=1)
    current = space.unit(current_values(problem, space.keys))
    pts = [current, *distinct_best(unit, cost, n_starts - 1)] if n_starts > 1 else [current]
    searched = global_search(problem, space, cases, global_generations, seed)[0] if global_generations else None
    best = local_fits(fit, pts, stage("fit"))
    x = best.x
    jac = jacobian(fit.residuals, x)
    est = estimate(space, x, jac, fit.fun(x))
    boot = None
    if bootstrap_samples:
        boot = bootstrap(fit.fun, fit.jac, x, est, space, bootstrap_samples, seed, stage("bootstrap"))
        est = with_bootstrap(est, boot)
    values = space.values(x[None])[0]
    fitted_problem = with_values(problem, space.keys, values)
    report = report_cases(fitted_problem, cases)
    loo = {}
    if validate and len(cases) > 1:
        loo = leave_one_out(fit, unit, screened, x, stage("leave-one-out"))
    return CalibrationResult(
        axis=problem.name,
        fitted=cases,
        transparency=fit.transparency,
        keys=space.keys,
        values=tuple(float(v) for v in values),
        bounds={k: (float(lo), float(hi)) for k, lo, hi in zip(space.keys, space.low, space.high)},
        cost=float(best.cost),
        starts=len(pts),
        estimate=est,
        bootstrap=boot,
        cases=report,
        leave_one_out=loo,
        consistency=measurement_consistency(problem),
        global_search=searched,
        seed=seed,
        passed=meets_requirement(report, cases),
    )


def leave_one_out(
    fit: Fit, unit: np.ndarray, screened: np.ndarray, x_all: np.ndarray, progress: Callable | None = None
) -> dict:
    """For each fitted case, fit the others and predict it.

    Starts: the all-case optimum and the best distinct screening points re-ranked on
    the remaining cases' residuals (the screening is not repeated).
    """
    out = {}
    for i, held in enumerate(fit.cases):
        rest = tuple(c for c in fit.cases if c != held)
        sub = fit.restrict(rest)
        cost = 0.5 * np.sum(screened[:, fit.columns(rest)] ** 2, axis=1)
        best = local_fits(sub, [x_all, *distinct_best(unit, cost, LOO_STARTS - 1)], keep=2)
        values = fit.space.values(best.x[None])[0]
        predicted = report_cases(with_values(fit.problem, fit.space.keys, values), rest, (held,))[held]
        out[held] = {
            **predicted,
            "fitted_on": list(rest),
            "parameters": dict(zip(fit.space.keys, map(float, values))),
            "cost": float(best.cost),
        }
        if progress:
            progress(i + 1, len(fit.cases))
    return out


# --------------------------------------------------------------------------- global search
#: the figures the requirement concerns and their tolerances
REQUIRED = {"pm_deg": PM_TOL_DEG, "gm_db": GM_TOL_DB}
#: differential-evolution members per free parameter of :func:`global_search`
GLOBAL_POPULATION = 20
#: iterations of the minimax polish (SLSQP on the epigraph: min t subject to |v_i| ≤ t)
POLISH_ITERATIONS = 80


class Violations(Fit):
    """The requirement's violations v of the fitted cases for batches of unit-box points.

    v = (PM − PM*)/10° and (|GM| − GM*)/3 dB per case (a missing margin scored as in
    :func:`residuals`), then the stability residual (0, or ``UNSTABLE_PENALTY`` if a case is
    unstable): every |v| ≤ 1 is the required fit. :meth:`residuals` (and so :meth:`jac`) are v.
    """

    def __init__(self, problem: Problem, space: ParameterSpace, cases: Iterable[str], transparency: str) -> None:
        super().__init__(problem, space, cases, transparency, figures=tuple(REQUIRED))
        scale = {"pm_deg": PM_SCALE_DEG / PM_TOL_DEG, "gm_db": GM_SCALE_DB / GM_TOL_DB}
        #: residual → violation factor: (r,)
        self.factor = np.array([*(scale[k] for c in self.cases for k in self.targets[c]), 1.0])

    def residuals(self, unit: np.ndarray) -> np.ndarray:
        """v: (B, d) → (B, r)."""
        return super().residuals(unit) * self.factor

    def worst(self, unit: np.ndarray) -> np.ndarray:
        """The largest |v| of each point: (B, d) → (B,)."""
        return np.max(np.abs(self.residuals(unit)), axis=1)

    def polish(self, u0: np.ndarray, iterations: int = POLISH_ITERATIONS) -> tuple[np.ndarray, int]:
        """Minimax from u0 (d,): SLSQP on (u, t), min t subject to −t ≤ v_i(u) ≤ t (stability left out,
        checked by :meth:`worst`). Returns the point (d,) and the loop evaluations."""
        from scipy.optimize import minimize

        d = self.space.dim
        memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

        def vj(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            u = np.clip(x[:d], 0.0, 1.0)
            if u.tobytes() not in memo:
                memo[u.tobytes()] = (self.fun(u)[:-1], self.jac(u)[:-1])
            return memo[u.tobytes()]

        def both(x: np.ndarray, sign: float) -> np.ndarray:
            return x[d] + sign * vj(x)[0]

        def both_jac(x: np.ndarray, sign: float) -> np.ndarray:
            jac = vj(x)[1]
            return np.hstack([sign * jac, np.ones((jac.shape[0], 1))])

        x0 = np.r_[u0, float(np.max(np.abs(self.fun(u0)[:-1])))]
        res = minimize(
            lambda x: x[d],
            x0,
            jac=lambda x: np.r_[np.zeros(d), 1.0],
            method="SLSQP",
            bounds=[(0.0, 1.0)] * d + [(0.0, None)],
            constraints=[{"type": "ineq", "fun": both, "jac": both_jac, "args": (sign,)} for sign in (-1.0, 1.0)],
            options={"maxiter": iterations, "ftol": 1e-6},
        )
        return np.clip(res.x[:d], 0.0, 1.0), 1 + len(memo) * (d + 2)


@dataclass(frozen=True)
class GlobalSearch:
    """The smallest largest violation of the requirement found over the whole box.

    Attributes
    ----------
    cases : the cases searched
    worst : min over the points searched of max |v| (:class:`Violations`); ≤ 1 meets the requirement
    values : dotted key → value at that point
    figures : case → {figure: {"target", "model", "difference", "violation"}} at that point
    unstable : the cases unstable at that point
    generations, population, evaluations, seed : the differential evolution's budget and seed
    """

    cases: tuple[str, ...]
    worst: float
    values: dict
    figures: dict
    unstable: tuple[str, ...]
    generations: int
    population: int
    evaluations: int
    seed: int

    @property
    def consistent(self) -> bool:
        return self.worst <= 1.0

    def binding(self, within: float = 0.95) -> list[tuple[str, str, float, float]]:
        """(case, figure, difference, violation) of every figure with |v| ≥ ``within``·worst, largest first."""
        rows = [
            (case, key, f["difference"], f["violation"])
            for case, figs in self.figures.items()
            for key, f in figs.items()
            if f["violation"] is not None and abs(f["violation"]) >= within * self.worst
        ]
        return sorted(rows, key=lambda r: -abs(r[3]))

    def to_dict(self) -> dict:
        return {
            "cases": list(self.cases),
            "worst_violation": self.worst,
            "consistent": self.consistent,
            "parameters": self.values,
            "figures": self.figures,
            "unstable": list(self.unstable),
            "generations": self.generations,
            "population": self.population,
            "evaluations": self.evaluations,
            "seed": self.seed,
        }


def global_search(
    problem: Problem,
    space: ParameterSpace,
    cases: Iterable[str],
    generations: int,
    seed: int = 0,
    population: int = GLOBAL_POPULATION,
    polish_iterations: int = POLISH_ITERATIONS,
) -> tuple[GlobalSearch, np.ndarray]:
    """Minimise the requirement's largest violation over the whole box of ``space``.

    Differential evolution (scipy, vectorised: each generation is one batch on the exact
    discrete loop) of max |v| over the unit box, ``population``·d members started from a
    Latin-hypercube sample and the problem's own values, ``generations`` generations; then a
    minimax polish (:meth:`Violations.polish`, ``polish_iterations``) from the best member, kept if
    it lowers max |v|.
    A numerical search, not a certificate: its ``worst`` is an upper bound on the box's
    minimum; ``worst`` > 1 means no point it found meets PM ±10° and GM ±3 dB on every case.
    Returns the result and its unit-box point (d,).
    """
    from scipy.optimize import differential_evolution
    from scipy.stats import qmc

    cases = tuple(cases)
    calib = problem.calibration
    assert calib is not None
    vio = Violations(problem, space, cases, calib.transparency)
    members = population * space.dim
    init = np.vstack(
        [
            space.unit(current_values(problem, space.keys)),
            qmc.LatinHypercube(space.dim, seed=np.random.default_rng(seed)).random(members - 1),
        ]
    )
    de = differential_evolution(
        lambda u: vio.worst(u.T),
        [(0.0, 1.0)] * space.dim,
        maxiter=generations,
        popsize=population,
        init=init,
        seed=seed,
        tol=0.0,
        polish=False,
        vectorized=True,
        updating="deferred",
    )
    x, worst, evaluations = np.asarray(de.x), float(de.fun), int(de.nfev) * members
    if polish_iterations:
        polished, n_eval = vio.polish(x, polish_iterations)
        evaluations += n_eval
        w = float(vio.worst(polished[None])[0])
        if w < worst:
            x, worst = polished, w
    values = space.values(x[None])[0]
    report = report_cases(with_values(problem, space.keys, values), cases, cases)
    figures = {
        c: {
            k: {
                "target": report[c]["target"][k],
                "model": report[c]["model"][k],
                "difference": report[c]["difference"][k],
                "violation": None if report[c]["difference"][k] is None else report[c]["difference"][k] / tol,
            }
            for k, tol in REQUIRED.items()
            if k in report[c]["target"]
        }
        for c in cases
    }
    result = GlobalSearch(
        cases=cases,
        worst=worst,
        values=dict(zip(space.keys, map(float, values))),
        figures=figures,
        unstable=tuple(c for c in cases if not report[c]["model"]["stable"]),
        generations=generations,
        population=population,
        evaluations=evaluations,
        seed=seed,
    )
    return result, x


def report_cases(problem: Problem, fitted: Collection[str], cases: Iterable[str] | None = None) -> dict:
    """Target vs model for ``cases`` (default every case with targets); ``fitted`` marks the fitted ones."""
    out = {}
    targets = problem.calibration.targets  # type: ignore[union-attr]
    transparency = problem.calibration.transparency  # type: ignore[union-attr]
    for case in cases or [c for c in CALIBRATION_CASES if c in targets]:
        target = targets[case]
        model = figures_row(case_figures(problem, {}, (case,), transparency)[case], 0)
        res = residuals(model, target)
        diff = {k: (None if model[k] is None else model[k] - v) for k, v in target.items()}
        out[case] = {
            "architecture": CASES[case][0],
            "compensator": CASES[case][1],
            "fitted": case in fitted,
            "target": target,
            "model": model,
            "difference": diff,
            "residual": dict(zip(target, (float(r) for r in res))),
        }
    return out


def case_ok(case: dict) -> bool:
    """A case within PM ±10°, GM ±3 dB (where measured) and stable."""
    d = case["difference"]
    ok = case["model"]["stable"]
    for key, tol in (("pm_deg", PM_TOL_DEG), ("gm_db", GM_TOL_DB)):
        if key in d:
            ok = ok and d[key] is not None and abs(d[key]) <= tol
    return bool(ok)


def meets_requirement(cases: dict, fitted: Iterable[str]) -> bool:
    return all(case_ok(cases[c]) for c in fitted)


#: the thesis's cases that differ only by its compensator: (uncompensated, compensated, architecture)
PAIRS = (("A", "B", "open"), ("C", "D", "closed"))
#: a compensator phase within this of 0 leaves a phase crossover where it was (the phase measurement's resolution)
FLAT_PHASE_DEG = 5.0


def measurement_consistency(problem: Problem) -> list[dict]:
    """Model-free checks between cases that differ only by the thesis's compensator C.

    For cases U (uncompensated) and K = C·U (the same loop with C), a measured phase
    crossover of one at f gives the other's loop there: L_K(f) = C(f)·L_U(f). Where
    ∠C(f) is within ``FLAT_PHASE_DEG`` of 0, the other case has a phase crossover at f
    too (within the phase resolution), so its GM can be at most the implied value
    −20·log10|L(f)|; a measured GM above that by more than the required 3 dB means the
    two measurements cannot come from one linear loop. C is evaluated as it ran (Tustin).
    """
    from compdesign.model import compensator as comp_mod

    out = []
    targets = problem.calibration.targets  # type: ignore[union-attr]
    for unc, comp, arch in PAIRS:
        if unc not in targets or comp not in targets:
            continue
        c = problem.reference(arch)
        gain, zeros, poles = c.arrays()
        for at, other, sign in ((unc, comp, 1.0), (comp, unc, -1.0)):
            f, gm_at, gm_other = targets[at].get("gm_hz"), targets[at].get("gm_db"), targets[other].get("gm_db")
            if f is None or gm_at is None or gm_other is None:
                continue
            omega = 2 * np.pi * f
            s = 1j * (2 / problem.T) * np.tan(omega * problem.T / 2)
            cf = complex(comp_mod.response(np.array([[s]]), gain, zeros, poles)[0, 0])
            c_db, c_deg = float(20 * np.log10(abs(cf))), float(np.degrees(np.angle(cf)))
            implied = float(gm_at - sign * c_db)  # GM of `other` at f if f is a phase crossover of it
            flat = abs(c_deg) <= FLAT_PHASE_DEG
            excess = gm_other - implied
            out.append(
                {
                    "at_case": at,
                    "freq_hz": f,
                    "other_case": other,
                    "compensator_db": c_db,
                    "compensator_deg": c_deg,
                    "implied_gm_db": implied,
                    "measured_gm_db": gm_other,
                    "inconsistent_by_db": excess if flat and excess > GM_TOL_DB else None,
                }
            )
    return out


# --------------------------------------------------------------------------- scenarios
def region_scenarios(problem: Problem, samples: int, seed: int) -> dict:
    """Draws from the problem's stored confidence region (``[calibration.region]``): key → (samples,).

    A region written by ``compdesign calibrate`` names the cases it was fitted on
    (``cases``): it is then the likelihood region of that fit — the values whose
    residuals on those cases exceed the optimum's by at most s²·χ²_p(0.95) — sampled
    without linearising (:func:`~compdesign.studies.uncertainty.region_draws`, the stored
    covariance only spreads the chains' start). The thesis's few margins leave that
    region curved and, in some directions, open up to the bounds, where the Gaussian of
    the Jacobian misses it entirely. A region without ``cases`` (written by ``identify``,
    whose residuals need the logs) is drawn from its Gaussian: :func:`gaussian_region_draws`.
    """
    region = problem.calibration.region if problem.calibration else None
    if not region:
        raise ProblemError(
            f"{problem.source}: no [calibration.region]: run `compdesign calibrate --write` or "
            "`compdesign identify --out` first"
        )
    keys = tuple(region["keys"])
    space = ParameterSpace(keys, np.array(region["low"], float), np.array(region["high"], float))
    if not region.get("cases"):
        values = gaussian_region_draws(problem, region, space, samples, seed)
    else:
        from compdesign.studies.uncertainty import region_draws

        if list(space.logarithmic) != list(region["log"]):
            raise ProblemError(f"{problem.source}: calibration.region.log: does not match the bounds low..high")
        fit = Fit(problem, space, region["cases"], problem.calibration.transparency)  # type: ignore[union-attr]
        unit = space.unit(current_values(problem, keys))
        base = fit.fun(unit)
        s2 = max(1.0, float(base @ base) / (base.size - len(keys))) if base.size > len(keys) else 1.0
        _, span = space.scale()
        cov = np.array(region["covariance"], float) / np.outer(span, span)
        draws, _ = region_draws(fit.residuals, unit, s2, samples, seed, covariance=cov)
        values = space.values(draws)
    return {k: values[:, j] for j, k in enumerate(keys)}


def gaussian_region_draws(problem: Problem, region: dict, space: ParameterSpace, samples: int, seed: int) -> np.ndarray:
    """Draws (samples, d) of the linearised region N(θ̂, Σ) of the stored covariance.

    Coordinates (ln θ or θ) are drawn from N(θ̂, Σ), kept inside the 95 % ellipsoid
    (χ²_p quantile) and the bounds, by rejection. A parameter the data do not confine —
    infinite variance, or a standard deviation above half its bounds' width — is drawn
    uniformly within its bounds instead, independently (its correlations are dropped:
    the region only gets wider).
    """
    from scipy.stats import chi2

    keys = space.keys
    log = np.array(region["log"], bool)
    centre = np.where(log, np.log(np.maximum(current_values(problem, keys), 1e-300)), current_values(problem, keys))
    cov = np.array(region["covariance"], float)
    lo = np.where(log, np.log(np.maximum(space.low, 1e-300)), space.low)
    hi = np.where(log, np.log(space.high), space.high)
    var = np.diag(cov)
    inf = ~np.isfinite(var) | (np.sqrt(np.where(np.isfinite(var), var, 0.0)) > 0.5 * (hi - lo))
    fin = np.flatnonzero(~inf & (var > 0))
    rng = np.random.default_rng(seed)
    limit = chi2.ppf(0.95, max(len(fin), 1))
    sub = cov[np.ix_(fin, fin)]
    chol = None
    if len(fin):  # a square root of Σ; rounding in the file may leave tiny negative eigenvalues: dropped
        lam, vec = np.linalg.eigh(0.5 * (sub + sub.T))
        chol = vec * np.sqrt(np.clip(lam, 0.0, None))
    out = np.zeros((0, len(keys)))
    for _ in range(200):
        m = 4 * samples
        draw = np.tile(centre, (m, 1))
        if chol is not None:
            z = rng.standard_normal((m, len(fin)))
            z = z[np.sum(z**2, axis=1) <= limit]
            draw = draw[: z.shape[0]]
            draw[:, fin] += z @ chol.T
        draw[:, inf] = lo[inf] + rng.random((draw.shape[0], int(inf.sum()))) * (hi - lo)[inf]
        inside = np.all((draw >= lo - 1e-12) & (draw <= hi + 1e-12), axis=1)
        out = np.vstack([out, draw[inside]])
        if out.shape[0] >= samples:
            break
    if out.shape[0] < samples:
        raise ProblemError(f"{problem.source}: calibration.region: fewer than {samples} draws inside the bounds")
    return np.where(log, np.exp(out[:samples]), out[:samples])


def robust_request(
    problem: Problem,
    scenarios: int,
    verify_samples: int,
    seed: int,
    objective: str = "worst",
    human_range: str | None = None,
) -> dict:
    """The ``robust`` request of :func:`compdesign.optimize.design` from the confidence region.

    Scenarios: the nominal (the fitted values) first, then ``scenarios − 1`` draws of
    :func:`region_scenarios`; the population that verifies the design: ``verify_samples``
    independent draws. With ``human_range``, the human's values are drawn from that
    named range on top (replacing any human keys of the region).
    """
    from compdesign.errors import CompdesignError
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges
    from compdesign.optimize.robust import FRESH_SEED_OFFSET

    if scenarios < 2:
        raise CompdesignError(f"--scenarios {scenarios}: need at least 2 (the nominal and one more)")
    if verify_samples < 1000:
        raise CompdesignError(f"--verify-samples {verify_samples}: at least 1000 draws verify a robust design")
    draws = region_scenarios(problem, scenarios - 1, seed)
    population = region_scenarios(problem, verify_samples, seed + FRESH_SEED_OFFSET)
    name = "calibration"
    if human_range:
        rng = load_ranges(human_range, SWEEPABLE)
        for table, n, s in ((draws, scenarios - 1, seed), (population, verify_samples, seed + FRESH_SEED_OFFSET)):
            for k in [k for k in table if k.startswith("human.")]:
                del table[k]
            table.update(SampleSpace(rng.name, rng.parameters, "sobol", samples=n, seed=s).table())
        name = f"calibration+{rng.name}"
    nominal = dict(zip(draws, current_values(problem, list(draws))))
    table = {k: np.concatenate([[nominal[k]], v]) for k, v in draws.items()}
    return {
        "scenarios": table,
        "population": population,
        "objective": objective,
        "range": name,
        "sampler": "confidence region",
        "seed": seed,
        "fresh_seed": seed + FRESH_SEED_OFFSET,
    }


# --------------------------------------------------------------------------- reports
UNITS = {"pm_deg": "°", "gm_db": " dB", "pm_hz": " Hz", "gm_hz": " Hz", "band_hz": " Hz"}
NAMES = {"pm_deg": "PM", "gm_db": "GM", "pm_hz": "PM crossover", "gm_hz": "GM crossover", "band_hz": "band"}


def _case_lines(cases: dict, fitted_label: Callable[[str, dict], str]) -> list[str]:
    lines = []
    for case, c in cases.items():
        for key, want in c["target"].items():
            got, diff = c["model"][key], c["difference"][key]
            got_s = "none" if got is None else f"{got:.3g}{UNITS[key]}"
            diff_s = "-" if diff is None else f"{diff:+.3g}{UNITS[key]}"
            lines.append(
                f"| {case} | {fitted_label(case, c)} | {NAMES[key]} | {want:g}{UNITS[key]} | {got_s} | {diff_s} |"
            )
        if not c["model"]["stable"]:
            lines.append(f"| {case} | | stability | stable | **unstable** | |")
    return lines


def markdown(result: CalibrationResult) -> str:
    """The calibration report as Markdown: parameters with uncertainty, cases, leave-one-out."""
    est = result.estimate
    fitted = ", ".join(result.fitted)
    lines = [
        f"# Calibration of axis `{result.axis}`",
        "",
        f"Fitted by `compdesign calibrate` on the exact discrete loop: bounded least squares on cases {fitted} "
        "of the thesis's experiments (chapter IV, Tables 4-1 to 4-4; cases B and D with the thesis's own "
        f"compensators); band targets compared with the **{result.transparency}** transparency definition.",
        "",
        f"Required fit on every fitted case: PM ±{PM_TOL_DEG:g}°, GM ±{GM_TOL_DB:g} dB, stable — "
        f"**{'met' if result.passed else 'NOT met'}** (cost {result.cost:.4g}, {result.starts} starts).",
        "",
    ]
    if result.on_bound:
        lines += [
            "**On a bound:** "
            + ", ".join(
                f"`{k}` ({b} bound {result.bounds[k][0 if b == 'low' else 1]:g})"
                for k, b in zip(result.keys, est.bound)
                if b
            )
            + ".",
            "",
        ]
    else:
        lines += ["No fitted value is on a bound.", ""]
    if est.near_bound:
        lines += [
            "**Near a bound** (within 2 % of the searched range): "
            + ", ".join(
                f"`{k}` = {v:.4g} ({b} bound {result.bounds[k][0 if b == 'low' else 1]:g})"
                for k, v, b in zip(result.keys, result.values, est.near)
                if b
            )
            + ".",
            "",
        ]
    lines += [
        "## Parameters",
        "",
        "Standard errors and 95 % intervals from the Jacobian at the optimum (Gauss–Newton covariance, "
        f"variance factor {est.s2:.3g}, {est.residuals} residuals, {est.parameters} estimated parameters), "
        "in ln θ for parameters searched logarithmically. *Determined*: relative standard error ≤ "
        "2.5 %; *loose*: ≤ 25 %; *undetermined*: wider — the data do not pin it down. The bootstrap column "
        "is the ratio of the parametric bootstrap's standard error to the Jacobian's "
        f"({result.bootstrap['samples'] if result.bootstrap else 0} replicates, each refitted from the "
        "optimum; 1 where the linearisation holds). The status takes the larger of the two. Far below 1, "
        "the linearisation overstates an undetermined parameter's spread and the bootstrap, confined near "
        "the optimum and by the bounds, understates it: the data do not determine it either way.",
        "",
        "| parameter | value | std. error | 95 % interval | bounds | status | bootstrap / Jacobian |",
        "|---|---|---|---|---|---|---|",
    ]
    boot = (result.bootstrap or {}).get("parameters", {})
    for j, k in enumerate(result.keys):
        lo, hi = result.bounds[k]
        sd = "∞" if not np.isfinite(est.std[j]) else f"{est.std[j]:.3g}"
        ratio = boot.get(k, {}).get("ratio")
        lines.append(
            f"| `{k}` | {result.values[j]:.6g} | {sd} | [{est.low[j]:.4g}, {est.high[j]:.4g}] | "
            f"[{lo:g}, {hi:g}] | {est.status[j]} | {'-' if ratio is None else f'{ratio:.2f}'} |"
        )
    lines += [
        "",
        "## Cases",
        "",
        "| case | fitted | figure | thesis | model | difference |",
        "|---|---|---|---|---|---|",
    ]
    lines += _case_lines(result.cases, lambda case, c: "yes" if c["fitted"] else "no")
    if result.consistency:
        lines += [
            "",
            "## Consistency of the measurements",
            "",
            "Cases B and D are A and C with the thesis's compensator C: L_B = C·L_A, L_D = C·L_C. At a "
            "measured phase crossover of one case, C (as it ran, Tustin) gives the other's loop; where "
            f"|∠C| ≤ {FLAT_PHASE_DEG:g}° that frequency is a phase crossover of the other too, whose GM can "
            "then be at most the implied value — whatever the plant.",
            "",
            "| at | f | C there | implies for | GM at f | measured GM | verdict |",
            "|---|---|---|---|---|---|---|",
        ]
        for c in result.consistency:
            verdict = (
                "inconsistent by {:+.1f} dB".format(c["inconsistent_by_db"])
                if c["inconsistent_by_db"]
                else "no conflict"
                if abs(c["compensator_deg"]) <= FLAT_PHASE_DEG
                else "C shifts the phase: no bound"
            )
            lines.append(
                f"| {c['at_case']} | {c['freq_hz']:g} Hz | {c['compensator_db']:+.2f} dB, "
                f"{c['compensator_deg']:+.1f}° | {c['other_case']} | {c['implied_gm_db']:.1f} dB | "
                f"{c['measured_gm_db']:g} dB | {verdict} |"
            )
    if result.global_search:
        lines += ["", *global_lines(result.global_search)]
    if result.leave_one_out:
        lines += [
            "",
            "## Leave-one-case-out validation",
            "",
            "Each case predicted by a fit on the other cases (same free parameters, bounds and starts).",
            "",
            "| case | fitted on | figure | thesis | predicted | difference |",
            "|---|---|---|---|---|---|",
        ]
        lines += _case_lines(result.leave_one_out, lambda case, c: ",".join(c["fitted_on"]))
        lines += ["", consistency(result)]
    return "\n".join(lines) + "\n"


def global_lines(g: GlobalSearch) -> list[str]:
    """The global search's section of the report."""
    lines = [
        "## Global search",
        "",
        f"Differential evolution over the whole box of the free parameters (the bounds above) on cases "
        f"{', '.join(g.cases)}, minimising the largest violation of the requirement — |PM − PM*|/{PM_TOL_DEG:g}°, "
        f"|GM − GM*|/{GM_TOL_DB:g} dB, an unstable case counted as {UNSTABLE_PENALTY:g} — then polished "
        f"({g.generations} generations of {g.population} members per parameter, {g.evaluations} loop "
        f"evaluations, seed {g.seed}). A numerical search, not a certificate: its value bounds the box's "
        "minimum from above.",
        "",
    ]
    if g.consistent:
        lines.append(f"Best point: largest violation {g.worst:.3g} — it meets the requirement on every case.")
    else:
        worst = "; ".join(
            f"case {c} {NAMES[k]} {d:+.3g}{UNITS[k]} ({abs(v):.2f}× its tolerance)" for c, k, d, v in g.binding()
        )
        lines.append(
            f"Best point: largest violation {g.worst:.3g} — no point found meets the requirement on cases "
            f"{', '.join(g.cases)}: at the best, {worst}"
            + (f"; unstable: {', '.join(g.unstable)}" if g.unstable else "")
            + "."
        )
    lines += ["", "| case | figure | thesis | model | difference | violation |", "|---|---|---|---|---|---|"]
    for c, figs in g.figures.items():
        for k, f in figs.items():
            model = "none" if f["model"] is None else f"{f['model']:.3g}{UNITS[k]}"
            diff = "-" if f["difference"] is None else f"{f['difference']:+.3g}{UNITS[k]}"
            vio = "-" if f["violation"] is None else f"{f['violation']:+.2f}"
            lines.append(f"| {c} | {NAMES[k]} | {f['target']:g}{UNITS[k]} | {model} | {diff} | {vio} |")
    lines += ["", "| parameter | value |", "|---|---|"]
    lines += [f"| `{k}` | {v:.6g} |" for k, v in g.values.items()]
    return lines


def consistency(result: CalibrationResult) -> str:
    """One paragraph: which left-out cases the others do not predict within PM ±10°, GM ±3 dB, and by how much."""
    bad = []
    for case, c in result.leave_one_out.items():
        if not case_ok(c):
            d = c["difference"]
            parts = [f"{NAMES[k]} {d[k]:+.3g}{UNITS[k]}" for k in ("pm_deg", "gm_db") if k in d and d[k] is not None]
            bad.append(f"case {case} ({', '.join(parts) or 'no margin'}{'' if c['model']['stable'] else ', unstable'})")
    if not bad:
        return (
            "Every case is predicted within PM ±10° and GM ±3 dB by a fit on the others: the cases are "
            "consistent under this model."
        )
    return (
        "Predicted from the other cases outside PM ±10° / GM ±3 dB: "
        + "; ".join(bad)
        + ". Those cases carry information the others do not; where the all-case fit still meets the "
        "requirement, the data are consistent but the model is weakly determined without them."
    )


def update_problem_text(text: str, updates: dict) -> str:
    """Set ``table.key = value`` lines in TOML text, keeping comments and layout.

    A key missing from its table is added right after the table header; a missing table
    is appended at the end.
    """
    for dotted, value in updates.items():
        table, key = dotted.split(".")
        header = re.compile(rf"^\[{re.escape(table)}\][^\n]*$", re.M)
        m = header.search(text)
        if m is None:  # a table the file leaves to its defaults (e.g. [actuator]): append it
            text = text.rstrip("\n") + f"\n\n[{table}]\n"
            m = header.search(text)
            assert m is not None
        start = m.end()
        nxt = re.compile(r"^\[", re.M).search(text, start)
        end = nxt.start() if nxt else len(text)
        body = text[start:end]
        line = re.compile(rf"^(\s*{re.escape(key)}\s*=\s*)([^#\n]*?)(\s*(#[^\n]*)?)$", re.M)
        formatted = format_value(value)
        if line.search(body):
            body = line.sub(partial(_keep_comment, formatted), body, count=1)
        else:
            body = f"\n{key} = {formatted}" + body
        text = text[:start] + body + text[end:]
    return text


def _keep_comment(value: str, m: re.Match) -> str:
    return m.group(1) + value + m.group(3)


def format_value(value: float) -> str:
    """A float as TOML, 6 significant digits."""
    formatted = f"{value:.6g}"
    if "e" in formatted:
        formatted = repr(float(f"{value:.6g}"))
    if "." not in formatted and "e" not in formatted and "inf" not in formatted:
        formatted += ".0"
    return formatted


def region_text(est: Estimate, bounds: dict, note: str, cases: Iterable[str] = ()) -> str:
    """A ``[calibration.region]`` table: the confidence region of the fit, ``note`` its provenance comment,
    ``cases`` the calibration cases fitted (then designs sample the fit's likelihood region)."""
    keep = [j for j, b in enumerate(est.bound) if not b]
    cov = est.covariance[np.ix_(keep, keep)]

    def num(x: float) -> str:
        return "inf" if not np.isfinite(x) else f"{x:.6g}"

    rows = ",\n    ".join("[" + ", ".join(num(x) for x in row) + "]" for row in cov)
    keys = ", ".join(f'"{est.keys[j]}"' for j in keep)
    log = ", ".join("true" if est.logarithmic[j] else "false" for j in keep)
    low = ", ".join(format_value(bounds[est.keys[j]][0]) for j in keep)
    high = ", ".join(format_value(bounds[est.keys[j]][1]) for j in keep)
    names = ", ".join(f'"{c}"' for c in cases)
    return (
        f"\n[calibration.region]   # {note}\n"
        "# the 95 % confidence region of the fitted values: covariance of their coordinates\n"
        "# (ln of the value where log = true), from the Jacobian at the optimum (inf: undetermined),\n"
        "# within the fit's bounds low..high; values held on a bound are left out\n"
        + (
            "# cases: the region is this fit's likelihood region on them (`design --robust calibration`)\n"
            f"cases = [{names}]\n"
            if cases
            else ""
        )
        + f"keys = [{keys}]\nlog = [{log}]\nlow = [{low}]\nhigh = [{high}]\ncovariance = [\n    {rows},\n]\n"
    )


def replace_region(text: str, region: str) -> str:
    """``text`` with its ``[calibration.region]`` table (if any) replaced by ``region``, appended at the end."""
    m = re.search(r"^\n?\[calibration\.region\][^\n]*\n", text, re.M)
    if m:
        nxt = re.compile(r"^\[", re.M).search(text, m.end())
        text = text[: m.start()] + (text[nxt.start() :] if nxt else "")
    return text.rstrip("\n") + "\n" + region


def write_problem(path: str | Path, result: CalibrationResult) -> Path:
    """Write the fitted values and their confidence region into the problem file (comments kept),
    atomically, re-validated first."""
    import tomllib

    from compdesign._util import write_atomic

    path = Path(path)
    text = update_problem_text(path.read_text(encoding="utf-8"), dict(zip(result.keys, result.values)))
    note = f"written by `compdesign calibrate` (cases {','.join(result.fitted)}, {result.transparency} transparency)"
    text = replace_region(text, region_text(result.estimate, result.bounds, note, result.fitted))
    from_dict(tomllib.loads(text), str(path), path.stem)  # never write a file that would not load
    return write_atomic(path, text)
