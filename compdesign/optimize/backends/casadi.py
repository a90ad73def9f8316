"""casadi backend: IPOPT with automatic differentiation on a band-edge formulation.

Decision variables are θ = ln[K, z…, p…], the band edge u = ln ω_b and one
log-frequency per tracked crossover of L. The NLP is

    maximise u
    s.t.  |ln|G_transp(jω_j)|²| ≤ 2ℓ        at ω_j = ω_min·(ω_b/ω_min)^{t_j}, t_j ∈ [0, 1]
          ln|C(jω_k)|² ≤ 2·ln(peak)         on a fixed grid, at DC and at ω → ∞
          ln|L(jω_c)|² = 0,  Re L/|L| ≥ −cos(PM_min)        per gain crossover ω_c
          Im L/|L| = 0,  −10^{−GM/20} ≤ Re L ≤ 0             per phase crossover ω_p
          |ln|G_transp(j0)|²| ≤ 2ℓ_dc                        with a DC limit (max_dc_error_db)
          θ in its box

with ℓ the guarded corridor half-width (in nepers). The band grid moves with ω_b,
so the band edge is a smooth decision variable that a gradient method can climb.
CasADi has no complex type: every complex value is a pair of real expressions
(:class:`~.casadi_nlp.SymComplex`). The plant enters through its modal form, evaluated at the
symbolic frequency.

Semi-infinite refinement: after each solve the exact evaluator re-checks the
design on the full interval grid. A corridor exit between band points adds that
point, a peak-gain excess adds its frequency (both as parameters), and a change in
the set of crossovers or extrema moves them into or out of their variable slots
(by bounds: the NLP is built once); then the NLP is solved again, warm-started,
from where it stopped. A design is returned with its exact figures only.

For the impedance transparency (docs/transparency.md) the band points constrain
ln|a·C + b|² instead of ln|C·G_transp/C|², with a and b built from the same modal plant
data and the voluntary-motion path's.

Robust designs use the same NLP with several plant slots sharing θ and ω_b, each
filled with one scenario's plant data, exchanged until every scenario keeps the
band and the margins (:meth:`CasadiDesigner.polish_robust`).

The code is in three parts: the NLP (:mod:`~compdesign.optimize.backends.casadi_nlp`:
symbolic loop, tracked structure, constraints and bounds), one IPOPT solve
(:mod:`~compdesign.optimize.backends.casadi_solve`), and here the exchange loops and
the multistart driver.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from contextlib import nullcontext
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from compdesign._util import ForkWorker, spare_core
from compdesign.analysis.evaluation import Evaluator
from compdesign.analysis.loops import HapticLoop
from compdesign.model.compensator import peak_gain
from compdesign.model.problem import Problem
from compdesign.optimize.backends.casadi_nlp import (
    BAND_SLOTS,
    PEAK_GRID_RAD_S,
    PEAK_SLOTS,
    BandEdgeNLP,
    Slot,
    Structure,
    SymbolicLoop,
)
from compdesign.optimize.backends.casadi_solve import BandEdgeSolver, Duals, Solution
from compdesign.optimize.spec import Assessment, DesignSpec, assess, design_evaluator

if TYPE_CHECKING:
    from compdesign.optimize.search import Screen

__all__ = [
    "CasadiDesigner",
    "LocalResult",
    "Structure",
    "SymbolicLoop",
    "best_of",
    "designer",
    "polish_all",
    "run",
    "solve_worker",
]

#: refinement rounds per start, and scenario-exchange rounds of a robust design
EXCHANGE_ROUNDS, ROBUST_ROUNDS = 6, 14
#: transparency extrema this close to the corridor [dB] are tracked exactly, and phase
#: crossovers this far above the GM floor [dB] (the others cannot bind in one round)
EXTREMUM_DB, TRACK_GM_DB = 1.0, 20.0


@dataclass(frozen=True)
class LocalResult:
    """One polished start: the best θ met (exactly assessed on the design loop) and solver statistics."""

    theta: np.ndarray
    assessment: Assessment
    iterations: int
    rounds: int
    statuses: tuple[str, ...] = ()


class ScenarioRanking(Protocol):
    """What :meth:`CasadiDesigner.polish_robust` asks of a robust objective
    (:class:`~compdesign.optimize.robust.ScenarioObjective`)."""

    def worst_merit(self, a: Assessment) -> float: ...

    def band(self, a: Assessment) -> float: ...

    def unbanded(self, a: Assessment) -> set[int]: ...

    def discarded(self, a: Assessment) -> set[int]: ...


class CasadiDesigner:
    """The band-edge NLP of one problem and spec, built once, and its exchange loops.

    It has ``slots`` plant slots sharing θ and the band edge u; each slot takes
    any plant of ``loop``'s batch through parameters (one slot for a nominal
    design, several for the scenarios of a robust one). The tracked structure of
    each slot only changes bounds, never the NLP.
    """

    def __init__(
        self,
        problem: Problem,
        spec: DesignSpec,
        loop: HapticLoop | None = None,
        slots: int = 1,
        max_iter: int | None = None,
    ) -> None:
        import casadi as ca

        self.problem, self.spec, self.slots = problem, spec, slots
        if loop is None:
            self.evaluator = design_evaluator(problem, spec)
        else:
            self.evaluator = Evaluator(
                loop, problem.f_min_hz, problem.band_db - spec.band_guard_db, transparency=spec.transparency
            )
        t0 = time.perf_counter()
        self.nlp = BandEdgeNLP(ca, problem, spec, self.evaluator, slots)
        self.solver = BandEdgeSolver(self.nlp, max_iter)
        self.build_seconds = time.perf_counter() - t0
        self.plants, self.lw_min = self.nlp.plants, self.nlp.lw_min
        self.nyquist_possible = self.nlp.nyquist_possible

    def structures(self, theta: np.ndarray, band_hz: np.ndarray, assessment: Assessment) -> list[Structure]:
        """Crossovers and transparency extrema of each row of θ (B, d), assessed on the design loop."""
        gain, zeros, poles = self.spec.unpack(theta)
        omega = self.evaluator.grid.flat()
        lg = np.log(
            np.abs(self.evaluator.loop.transparency_response(self.spec.transparency, omega, gain, zeros, poles)) ** 2
        )
        # on the discrete loop a crossover at Nyquist is pinned there (L(−1) is real)
        nyq_hz = 0.5 / self.problem.T * (1 - 1e-9) if self.nyquist_possible else np.inf
        gm_floor = self.spec.min_gm_db + self.spec.gm_guard_db
        evaluation = assessment.evaluation
        assert evaluation is not None, "structures need an assessment with its evaluation"
        out = []
        for b in range(theta.shape[0]):
            cross = evaluation.crossings.for_row(b)
            gains = sorted((c for c in cross if c["type"] == "gain"), key=lambda c: c["pm_deg"])
            phases = sorted(
                (
                    c
                    for c in cross
                    if c["type"] == "phase" and c["freq_hz"] < nyq_hz and abs(c["gm_db"]) < gm_floor + TRACK_GM_DB
                ),
                key=lambda c: abs(c["gm_db"]),
            )
            out.append(
                Structure(
                    gains=tuple(np.log(2 * np.pi * c["freq_hz"]) for c in gains),
                    phases=tuple((np.log(2 * np.pi * c["freq_hz"]), 1 if c["gm_db"] > 0 else -1) for c in phases),
                    nyquist=any(c["type"] == "phase" and c["freq_hz"] >= nyq_hz for c in cross),
                    extrema=self._extrema(omega[min(b, omega.shape[0] - 1)], lg[b], band_hz[b]),
                )
            )
        return out

    def peak_point(self, theta: np.ndarray) -> float | None:
        """ln ω of the interior peak of |C(jω)| (None at DC or ω → ∞, or without the constraint)."""
        if self.spec.max_gain_db is None:
            return None
        w = peak_gain(*self.spec.unpack(theta))[1][0]
        return float(np.log(w)) if 0 < w < np.inf else None

    def _extrema(self, w: np.ndarray, lg: np.ndarray, band_hz: float) -> tuple[tuple[float, int], ...]:
        """Local extrema of ln|G_transp|² (``lg`` on ``w`` [rad/s]) inside the band, near the corridor first."""
        ell = 2 * (self.problem.band_db - self.spec.band_guard_db) * np.log(10) / 20
        near = 2 * EXTREMUM_DB * np.log(10) / 20
        inside = (w > 2 * np.pi * self.problem.f_min_hz) & (w < 2 * np.pi * band_hz)
        inner = np.flatnonzero(inside[1:-1]) + 1
        peaks = []  # (grid index, side) of each local maximum of side·lg near the corridor
        for side in (1, -1):
            a, b, c = side * lg[inner - 1], side * lg[inner], side * lg[inner + 1]
            peaks += [(i, side) for i in inner[(b > a) & (b >= c) & (b > ell - near)].tolist()]
        found = []
        for i, side in peaks:
            a, b, c = side * lg[i - 1], side * lg[i], side * lg[i + 1]
            h0, h1 = np.log(w[i] / w[i - 1]), np.log(w[i + 1] / w[i])
            den = h1 * (a - b) + h0 * (c - b)  # parabolic vertex in ln ω
            shift = 0.5 * (h1**2 * (a - b) - h0**2 * (c - b)) / den if den else 0.0
            found.append((ell - b, np.log(w[i]) + float(np.clip(shift, -h0, h1)), side))
        return tuple((logw, side) for _, logw, side in sorted(found))

    def _peak_exchange(self, theta: np.ndarray, peak_db: float, w_extra: np.ndarray, n_w: int) -> int:
        """Add the exact peak-gain frequency as a peak point if the grid let it through."""
        if self.spec.max_gain_db is not None and peak_db > self.spec.max_gain_db and n_w < PEAK_SLOTS:
            w_pk = peak_gain(*self.spec.unpack(theta))[1][0]
            if 0 < w_pk < np.inf:
                w_extra[n_w] = w_pk
                return n_w + 1
        return n_w

    # ------------------------------------------------------------------ solve
    def polish(
        self, starts: np.ndarray, tied: np.ndarray | None = None, worker: ForkWorker | None = None
    ) -> list[LocalResult]:
        """Climb the band edge from each start θ (k, d) on the nominal plant, with refinement.

        The starts advance in lockstep so that the exact checks of a round are one
        batch. ``tied`` (k,) bool keeps the sections of a start equal to each other.
        Each result is the best θ met, with its exact design-loop figures. With a
        ``worker`` (a :func:`solve_worker` of this designer) the IPOPT solves of a round
        are shared between the two processes; the results are the same to the bit.
        """
        spec = self.spec
        theta = np.array(starts, float, ndmin=2)
        k = theta.shape[0]
        tied = np.zeros(k, bool) if tied is None else np.asarray(tied, bool)
        if tied.any():  # start tied sections from their geometric means
            n = spec.sections
            theta[tied, 1 : 1 + n] = theta[tied, 1 : 1 + n].mean(axis=1, keepdims=True)
            theta[tied, 1 + n :] = theta[tied, 1 + n :].mean(axis=1, keepdims=True)
        first = assess(self.evaluator, spec, theta)
        u = np.log(np.maximum(2 * np.pi * first.band_hz, np.exp(self.lw_min) * 1.01))
        t_extra = [{0: np.ones(BAND_SLOTS)} for _ in range(k)]
        w_extra = np.full((k, PEAK_SLOTS), PEAK_GRID_RAD_S[0])
        n_t, n_w = np.zeros(k, int), np.zeros(k, int)
        iterations, rounds = np.zeros(k, int), np.zeros(k, int)
        statuses: list[list[str]] = [[] for _ in range(k)]
        structure = self.structures(theta, first.band_hz, first)
        best_theta = [theta[i].copy() for i in range(k)]
        best_row = [first.rows(slice(i, i + 1)) for i in range(k)]
        active = np.ones(k, bool)
        duals: list[Duals | None] = [None] * k
        for _ in range(EXCHANGE_ROUNDS):
            idx = np.flatnonzero(active)
            if not idx.size:
                break
            peaks = {i: self.peak_point(theta[i]) for i in idx.tolist()}
            jobs = [
                (
                    theta[i],
                    u[i],
                    [Slot(0, structure[i], True)],
                    peaks[i],
                    bool(tied[i]),
                    t_extra[i],
                    w_extra[i],
                    duals[i],
                )
                for i in idx.tolist()
            ]
            for i, sol in zip(idx.tolist(), self._solve_all(jobs, worker), strict=True):
                duals[i] = sol.duals
                iterations[i] += sol.iterations
                statuses[i].append(sol.status)
                rounds[i] += 1
                if sol.ok:
                    theta[i], u[i] = sol.theta, sol.u
                else:
                    active[i] = False
            idx = idx[active[idx]]
            if not idx.size:
                break
            exact = assess(self.evaluator, spec, theta[idx])
            band_nlp = np.exp(u[idx]) / (2 * np.pi)
            new = self.structures(theta[idx], np.maximum(exact.band_hz, band_nlp), exact)
            for j, i in enumerate(idx.tolist()):
                row = exact.rows(slice(j, j + 1))
                if row.merit()[0] <= best_row[i].merit()[0]:
                    best_theta[i], best_row[i] = theta[i].copy(), row
                changed = new[j].signature() != structure[i].signature()
                changed |= (self.peak_point(theta[i]) is None) != (peaks[i] is None)
                structure[i] = new[j]
                if 0 < exact.band_hz[j] < band_nlp[j] * (1 - 1e-7) and n_t[i] < BAND_SLOTS:
                    # a corridor exit between band points: make it a band point
                    t_extra[i][0][n_t[i]] = (np.log(2 * np.pi * exact.band_hz[j]) - self.lw_min) / (u[i] - self.lw_min)
                    n_t[i] += 1
                    changed = True
                before = n_w[i]
                n_w[i] = self._peak_exchange(theta[i], exact.peak_db[j], w_extra[i], n_w[i])
                active[i] = changed or n_w[i] != before
        return [
            LocalResult(best_theta[i], best_row[i], int(iterations[i]), int(rounds[i]), tuple(statuses[i]))
            for i in range(k)
        ]

    def _solve_all(self, jobs: list[tuple], worker: ForkWorker | None) -> list[Solution]:
        """:meth:`BandEdgeSolver.solve` of each job (its arguments), in order; with a ``worker`` the
        second half (the larger one) there while the first half is solved here."""
        if worker is None or len(jobs) < 2:
            return _solve_many(self.solver, jobs)
        half = len(jobs) // 2
        worker.submit(_solve_many, jobs[half:])
        here = _solve_many(self.solver, jobs[:half])
        return here + worker.result()

    def polish_robust(self, theta0: np.ndarray, objective: ScenarioRanking, rounds: int = ROBUST_ROUNDS) -> LocalResult:
        """Climb the band of the scenarios that ``objective`` keeps, with the margins on the scenarios it keeps.

        ``objective`` (a :class:`~compdesign.optimize.robust.ScenarioObjective`) ranks
        the iterates by the narrowest band of the kept scenarios (``worst_merit``, what
        the NLP climbs), gives the band level to climb
        (``band``), the scenarios left out of the band constraint (``unbanded``) and
        those whose margins are discarded (``discarded``, never brought into a slot).
        Scenario exchange: the NLP carries the nominal plant (scenario 0) and the
        scenarios that currently limit the band or violate a margin, up to the slot
        count; after each solve every scenario is checked exactly in one batch, and
        the worst offenders replace the scenarios with the most slack.
        """
        spec, nsc = self.spec, self.plants.shape[0]
        theta = np.asarray(theta0, float)
        t_extra = {s: np.ones(BAND_SLOTS) for s in range(nsc)}
        n_t = dict.fromkeys(range(nsc), 0)
        w_extra, n_w = np.full(PEAK_SLOTS, PEAK_GRID_RAD_S[0]), 0
        a = assess(self.evaluator, spec, np.repeat(theta[None], nsc, 0))
        merit = objective.worst_merit(a)
        best_theta, best_a, best_merit = theta.copy(), a, merit
        active = [0] + [int(s) for s in np.argsort(a.band_hz) if s != 0][: max(0, min(self.slots, 3) - 1)]
        u = np.log(max(2 * np.pi * objective.band(a), np.exp(self.lw_min) * 1.01))
        iterations, count = 0, 0
        duals: Duals | None = None
        statuses: list[str] = []
        for count in range(1, rounds + 1):  # noqa: B007  (the rounds made are reported)
            skip = objective.unbanded(a)
            structure = self.structures(
                np.repeat(theta[None], nsc, 0), np.maximum(a.band_hz, np.exp(u) / (2 * np.pi)), a
            )
            slots: list[Slot | None] = [Slot(s, structure[s], s not in skip) for s in active]
            slots += [None] * (self.slots - len(active))
            sol = self.solver.solve(theta, u, slots, self.peak_point(theta), False, t_extra, w_extra, duals)
            duals_new: Duals | None = sol.duals
            iterations += sol.iterations
            statuses.append(sol.status)
            if not sol.ok:
                break
            theta, u = sol.theta, sol.u
            a = assess(self.evaluator, spec, np.repeat(theta[None], nsc, 0))
            merit = objective.worst_merit(a)
            if merit <= best_merit:
                best_theta, best_a, best_merit = theta.copy(), a, merit
            skip, dropped = objective.unbanded(a), objective.discarded(a)
            u_hz = np.exp(u) / (2 * np.pi)
            short = [s for s in range(nsc) if s not in skip and 0 < a.band_hz[s] < u_hz * (1 - 1e-7)]
            offenders = [s for s in range(nsc) if (a.violation[s] > 0 and s not in dropped) or s in short]
            changed = False
            for s in short:
                if s in active and n_t[s] < BAND_SLOTS:
                    t_extra[s][n_t[s]] = (np.log(2 * np.pi * a.band_hz[s]) - self.lw_min) / (u - self.lw_min)
                    n_t[s] += 1
                    changed = True
            newcomers = sorted((s for s in offenders if s not in active), key=lambda s: (-a.violation[s], a.band_hz[s]))
            for s in newcomers:
                if len(active) < self.slots:
                    active.append(s)
                else:  # replace the active scenario with the most slack (never the nominal)
                    slack = [(a.band_hz[x] * (a.violation[x] <= 0), x) for x in active[1:] if x not in offenders]
                    if not slack:
                        break
                    active[active.index(max(slack)[1])] = s
                changed, duals_new = True, None
            before = n_w
            n_w = self._peak_exchange(theta, float(a.peak_db[0]), w_extra, n_w)
            duals = duals_new
            if not (changed or n_w != before):
                break
        return LocalResult(best_theta, best_a, iterations, count, tuple(statuses))


def _solve_many(solver: BandEdgeSolver, jobs: list[tuple]) -> list[Solution]:
    """:meth:`BandEdgeSolver.solve` of each job, in order (also what a :func:`solve_worker` runs)."""
    return [solver.solve(*job) for job in jobs]


def solve_worker(d: CasadiDesigner) -> ForkWorker | nullcontext[None]:
    """A worker that solves beside this process with ``d``'s IPOPT solvers (forked: the NLP is not
    built again) when a core is spare (:func:`compdesign._util.spare_core`); a null context otherwise.
    The warm-start solver is built before the fork, so that the two processes do not each build it
    for their second rounds."""
    if not spare_core():
        return nullcontext()
    d.solver.warm  # noqa: B018  (built here, once for both processes)
    return ForkWorker(lambda: d.solver, "the multistart")


# --------------------------------------------------------------------------- backend
#: NLPs kept per process (least recently used dropped first): each holds casadi functions of a few MB
DESIGNER_CACHE = 8
_DESIGNERS: OrderedDict[tuple[str, DesignSpec], CasadiDesigner] = OrderedDict()
#: starts of the multistart (equal-section ones included)
STARTS = 10


def designer(problem: Problem, spec: DesignSpec) -> CasadiDesigner:
    """A :class:`CasadiDesigner` cached per (problem, spec), the ``DESIGNER_CACHE`` most recent ones.

    NLPs are built once per problem and spec; designing for many humans in one
    process keeps the memory flat.
    """
    key = (problem.hash, spec)
    if key in _DESIGNERS:
        _DESIGNERS.move_to_end(key)
        return _DESIGNERS[key]
    d = _DESIGNERS[key] = CasadiDesigner(problem, spec)
    while len(_DESIGNERS) > DESIGNER_CACHE:
        _DESIGNERS.popitem(last=False)
    return d


def polish_all(problem: Problem, spec: DesignSpec, scr: Screen) -> tuple[list[LocalResult], dict[str, Any]]:
    """The multistart from a screening: equal-section starts tied, then released; statistics.

    The best equal-section candidates are polished with their sections tied (a
    double lead at full gain is often the optimum, and its basin is narrow), the
    pattern-diverse starts freely; the best tied result is then polished freely.
    """
    fresh = (problem.hash, spec) not in _DESIGNERS
    d = designer(problem, spec)
    starts, tied = scr.starts(STARTS)
    with solve_worker(d) as worker:
        results = d.polish(starts, tied, worker)
    if tied.any():
        best_tied = best_of([r for r, t in zip(results, tied) if t])
        results += d.polish(best_tied.theta[None])
    stats = {
        "starts": len(results),
        "ipopt_iterations": int(sum(r.iterations for r in results)),
        "refinement_rounds": [r.rounds for r in results],
        "ipopt_status": [r.statuses[-1] if r.statuses else "not run" for r in results],
        "nlp_build_s": round(d.build_seconds, 4) if fresh else 0.0,
    }
    return results, stats


def best_of(results: list[LocalResult]) -> LocalResult:
    """The best polished start by exact merit (feasible and widest band first)."""
    return min(results, key=lambda r: float(r.assessment.merit()[0]))


def run(problem: Problem, spec: DesignSpec) -> tuple[np.ndarray, dict[str, Any]]:
    """Multistart IPOPT from the screened candidates. Returns θ and statistics."""
    from compdesign.optimize.search import screen

    scr = screen(problem, spec)
    results, stats = polish_all(problem, spec, scr)
    return best_of(results).theta, {"screened": int(scr.theta.shape[0]), **stats}
