"""Evaluation: transparency band, margins and stability of compensators on a problem.

:func:`evaluate_batch` is the vectorised kernel behind design and sweeps: the
plant response is computed once per problem and loop, and B compensators are
evaluated on it together. :func:`evaluate` gives the full report of one
compensator on every reported loop, verified on a refined grid.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from compdesign.analysis.grid import POINTS_PER_DECADE, SUBDIVISIONS
from compdesign.analysis.loops import REPORTED_LOOPS, TRANSPARENCY_DEFINITIONS, HapticLoop
from compdesign.analysis.metrics import (
    Band,
    Crossings,
    LoopFactors,
    Margins,
    refine_roots,
    searches,
    stiffness_error_pct,
    transparency_band,
)
from compdesign.errors import ProblemError
from compdesign.model import compensator as comp_mod
from compdesign.model.compensator import Compensator

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: the margins grid starts this factor below the band's f_min
MARGIN_GRID_LOW = 0.1
#: the DC transparency is evaluated at this frequency [Hz]
DC_HZ = 1e-7
#: the verification grid: coarse intervals per decade and their subdivision (~4000 points/decade)
VERIFY_POINTS_PER_DECADE, VERIFY_SUBDIVISIONS = 64, 64


@dataclass(frozen=True)
class BatchMetrics:
    """Metrics of B compensators on one loop; every array has shape (B,).

    Attributes
    ----------
    loop : loop kind (``continuous``, ``zoh``, ``pade`` or ``discrete``)
    band_hz : transparency band [Hz]
    capped : the band reached the Nyquist cap
    dc_db : DC transparency [dB]
    gm_db, gm_hz : worst gain margin [dB] (signed; ``inf`` if none) and its frequency [Hz]
    pm_deg, pm_hz : worst phase margin [deg] (``inf`` if none) and its frequency [Hz]
    stable : closed-loop stability from eigenvalues
    abscissa : spectral abscissa [1/s] (continuous) or spectral radius (discrete)
    crossings : every gain and phase crossover
    grid_points : dense frequency points per row of the grid used
    transparency : the definition ``band_hz``, ``capped`` and ``dc_db`` follow (``thesis``
        or ``impedance``, docs/transparency.md)
    bands : definition → :class:`~compdesign.analysis.metrics.Band` for every definition evaluated
        (the chosen one always; both for a full report)
    """

    loop: str
    band_hz: np.ndarray
    capped: np.ndarray
    dc_db: np.ndarray
    gm_db: np.ndarray
    gm_hz: np.ndarray
    pm_deg: np.ndarray
    pm_hz: np.ndarray
    stable: np.ndarray
    abscissa: np.ndarray
    crossings: Crossings = field(repr=False)
    grid_points: int = 0
    transparency: str = "thesis"
    bands: dict = field(default_factory=dict, repr=False)

    def row(self, b: int) -> dict:
        """JSON-ready metrics of row ``b``; infinite margins become ``None``."""
        return {
            "definition": self.transparency,
            "bands": {
                name: {"band_hz": float(v.band_hz[b]), "dc_db": float(v.dc_db[b]), "capped": bool(v.capped[b])}
                for name, v in self.bands.items()
            },
            "band_hz": float(self.band_hz[b]),
            "capped": bool(self.capped[b]),
            "dc_db": float(self.dc_db[b]),
            "gm_db": _finite(self.gm_db[b]),
            "gm_hz": _finite(self.gm_hz[b]),
            "pm_deg": _finite(self.pm_deg[b]),
            "pm_hz": _finite(self.pm_hz[b]),
            "stable": bool(self.stable[b]),
            "crossings": self.crossings.for_row(b),
        }


def _finite(x: float) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


class Evaluator:
    """A :class:`HapticLoop` with its interval grid and compensator-independent factors cached.

    ``transparency`` names the definition whose band the evaluation reports as
    ``band_hz`` (``thesis`` or ``impedance``, docs/transparency.md); the other
    definition's factors are built on first use (:meth:`band`), or at once, sharing the
    plant's response, when ``also`` names it.
    """

    def __init__(
        self,
        loop: HapticLoop,
        f_min_hz: float,
        band_db: float,
        points_per_decade: int = POINTS_PER_DECADE,
        subdivisions: int = SUBDIVISIONS,
        transparency: str = "thesis",
        also: Iterable[str] = (),
    ):
        if transparency not in TRANSPARENCY_DEFINITIONS:
            raise ProblemError(
                f"--transparency {transparency}: unknown definition (known: {', '.join(TRANSPARENCY_DEFINITIONS)})"
            )
        self.loop, self.f_min_hz, self.band_db, self.transparency = loop, f_min_hz, band_db, transparency
        self.grid = loop.grid(MARGIN_GRID_LOW * f_min_hz, points_per_decade, subdivisions, include_hz=(f_min_hz,))
        self._factors: dict[str, tuple[LoopFactors, np.ndarray, np.ndarray | None]] = {}
        self.prepare((transparency, *also))
        self.factors, self.dc0, self.dc_offset = self._definition(transparency)

    def _definition(self, definition: str) -> tuple[LoopFactors, np.ndarray, np.ndarray | None]:
        """Interval factors of one transparency definition, and its DC factor and offset (P,)."""
        if definition not in self._factors:
            self.prepare((definition,))
        return self._factors[definition]

    def prepare(self, definitions: Iterable[str]) -> None:
        """Build the factors of ``definitions`` not built yet, sharing the plant's response and L's bounds."""
        todo = tuple(d for d in definitions if d not in self._factors)
        if not todo:
            return
        loop, omega = self.loop, self.grid.omega
        shape = omega.shape
        flat = omega.reshape(shape[0], -1)
        dc_omega = np.full((shape[0], 1), 2 * np.pi * DC_HZ)
        grid, dc = loop.definition_factors(todo, flat), loop.definition_factors(todo, dc_omega)
        built = next(iter(self._factors.values()), (None,))[0]
        for definition in todo:
            t0, l0, b = grid[definition]
            offset = None if b is None else b.reshape(shape)
            if built is None:
                built = LoopFactors.build(
                    omega, loop.compensator_frequency(omega), t0.reshape(shape), l0.reshape(shape), offset
                )
                factors = built
            else:
                factors = built.with_transparency(t0.reshape(shape), offset)
            dc0, _, dc_b = dc[definition]
            self._factors[definition] = (factors, dc0[:, 0], None if dc_b is None else dc_b[:, 0])

    def band(
        self,
        definition: str,
        gain: npt.ArrayLike,
        zeros: npt.ArrayLike,
        poles: npt.ArrayLike,
    ) -> Band:
        """The ±band_db band of B compensators under ``definition``: a :class:`~compdesign.analysis.metrics.Band`."""
        factors = self._definition(definition)[0]
        gain, zeros, poles = comp_mod.as_batch(gain, zeros, poles)
        return transparency_band(
            factors,
            gain,
            zeros,
            poles,
            self.loop.exact(gain, zeros, poles, 0, definition),
            2 * np.pi * self.f_min_hz,
            self.loop.nyquist,
            self.band_db,
            self._dc(definition, gain, zeros, poles),
        )

    def _dc(self, definition: str, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray) -> np.ndarray:
        """The transparency of ``definition`` at ``DC_HZ``: (B,) complex."""
        _, dc0, dc_b = self._definition(definition)
        return comp_mod.dc_gain(gain, zeros, poles) * dc0 + (0.0 if dc_b is None else dc_b)

    @classmethod
    def for_problem(
        cls,
        problem: Problem,
        arch: str,
        loop: str,
        points_per_decade: int = POINTS_PER_DECADE,
        subdivisions: int = SUBDIVISIONS,
        transparency: str = "thesis",
    ) -> Evaluator:
        return cls(
            HapticLoop.from_problem(problem, arch, loop),
            problem.f_min_hz,
            problem.band_db,
            points_per_decade,
            subdivisions,
            transparency,
        )

    @classmethod
    def for_values(
        cls,
        problem: Problem,
        arch: str,
        loop: str,
        values: dict,
        band_db: float | None = None,
        transparency: str = "thesis",
        also: Iterable[str] = (),
    ) -> Evaluator:
        """Evaluator of N plants: ``problem`` with ``values`` (dotted key → (N,)) replaced.

        See :meth:`HapticLoop.from_values`; an empty ``values`` is the problem itself.
        """
        return cls(
            HapticLoop.from_values(problem, arch, loop, values),
            problem.f_min_hz,
            problem.band_db if band_db is None else band_db,
            transparency=transparency,
            also=also,
        )

    def population(self, comp: Compensator, both: bool = False) -> BatchMetrics:
        """One compensator on every plant of the batch: arrays (P,)."""
        n = self.loop.batch
        gain, zeros, poles = comp.arrays()
        return self(np.repeat(gain, n), np.repeat(zeros, n, axis=0), np.repeat(poles, n, axis=0), both)

    def __call__(
        self, gain: npt.ArrayLike, zeros: npt.ArrayLike, poles: npt.ArrayLike, both: bool = False
    ) -> BatchMetrics:
        """Evaluate B compensators: gain (B,), zeros and poles (B, n) [rad/s].

        ``band_hz`` follows the evaluator's transparency definition; with ``both``
        the other definition's band is computed too (``bands``).
        """
        gain, zeros, poles = comp_mod.as_batch(gain, zeros, poles)
        band, margins = self._band_and_margins(gain, zeros, poles)
        bands = {self.transparency: band}
        if both:
            for other in TRANSPARENCY_DEFINITIONS:
                if other != self.transparency:
                    bands[other] = self.band(other, gain, zeros, poles)
            bands = {name: bands[name] for name in TRANSPARENCY_DEFINITIONS}
        loop = self.loop
        stable, abscissa = loop.stability(gain, zeros, poles)
        return BatchMetrics(
            loop.kind,
            band.band_hz,
            band.capped,
            band.dc_db,
            margins.gm_db,
            margins.gm_hz,
            margins.pm_deg,
            margins.pm_hz,
            stable,
            abscissa,
            margins.crossings,
            self.grid.points,
            self.transparency,
            bands,
        )

    def _band_and_margins(self, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray) -> tuple[Band, Margins]:
        """The band of the evaluator's definition and the margins, their roots refined together.

        The band's exits and the crossovers are bracketed first (:func:`~compdesign.analysis.metrics.searches`);
        phase brackets across the hold's zeros on the jω axis are split there; one root refinement then
        evaluates the transparency and L once per iteration for all of them.
        """
        loop, nb = self.loop, gain.shape[0]
        band_range = (2 * np.pi * self.f_min_hz, loop.nyquist, self.band_db)
        band, cross = searches(self.factors, gain, zeros, poles, band_range)
        assert band is not None and cross is not None  # searched with both
        if loop.axis_zeros.size:
            cross = cross.split_at_axis_zeros(loop.axis_zeros, loop.exact(gain, zeros, poles, 1))
        n_band = band.rows.size
        rows = np.concatenate([band.rows, cross.rows])

        # L at each crossover's last iterate, which is where its refinement ends, and on a discrete
        # loop L(z = −1) of every row, evaluated with the refinement's first points
        have, l_last = np.zeros(cross.rows.size, bool), np.empty(cross.rows.size, complex)
        nyquist = loop.nyquist if loop.is_discrete else None
        l_nyquist: list[np.ndarray] = []

        def h(sel: np.ndarray, omega: np.ndarray) -> np.ndarray:
            k, at_rows = sel.size, rows[sel]
            first = nyquist is not None and not l_nyquist
            if first:
                omega, at_rows = np.concatenate([omega, np.full(nb, nyquist)]), np.concatenate([at_rows, np.arange(nb)])
            t, lo = loop.responses(omega[:, None], gain, zeros, poles, at_rows, self.transparency)
            if first:
                l_nyquist.append(lo[k:, 0])
            split = int(sel.searchsorted(n_band))  # sel is non-decreasing: the band's exits first
            at = sel[split:] - n_band
            last = np.ones(at.size, bool)  # each crossing's iterate comes last among its points
            last[:-1] = at[1:] != at[:-1]
            l_cross = lo[split:k, 0]
            have[at[last]], l_last[at[last]] = True, l_cross[last]
            return np.concatenate([band.value(sel[:split], t[:split, 0]), cross.value(at, l_cross)])

        roots = refine_roots(h, *(np.concatenate(pair) for pair in zip(band.brackets, cross.brackets)))
        margins = cross.finish(
            nb,
            roots[n_band:],
            loop.exact(gain, zeros, poles, 1),
            nyquist,
            (have, l_last),
            l_nyquist[0] if l_nyquist else None,
        )
        return band.finish(roots[:n_band], self._dc(self.transparency, gain, zeros, poles)), margins


_CACHE: dict[tuple, Evaluator] = {}
_CACHE_SIZE = 64


def cached_evaluator(
    problem: Problem,
    arch: str,
    loop: str = "discrete",
    points_per_decade: int = POINTS_PER_DECADE,
    subdivisions: int = SUBDIVISIONS,
    band_db: float | None = None,
    transparency: str = "thesis",
) -> Evaluator:
    """A cached :class:`Evaluator` for (problem, arch, loop, grid, corridor half-width [dB], definition)."""
    band_db = problem.band_db if band_db is None else band_db
    key = (problem.hash, arch, loop, points_per_decade, subdivisions, band_db, transparency)
    ev = _CACHE.get(key)
    if ev is None:
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        ev = _CACHE[key] = Evaluator(
            HapticLoop.from_problem(problem, arch, loop),
            problem.f_min_hz,
            band_db,
            points_per_decade,
            subdivisions,
            transparency,
        )
    return ev


def evaluate_batch(
    problem: Problem,
    arch: str,
    gain: npt.ArrayLike,
    zeros: npt.ArrayLike,
    poles: npt.ArrayLike,
    loop: str = "discrete",
    points_per_decade: int = POINTS_PER_DECADE,
    transparency: str = "thesis",
    both: bool = False,
) -> BatchMetrics:
    """Band, margins and stability of B compensators on one loop of a problem.

    Parameters
    ----------
    problem : Problem
    arch : ``"open"`` or ``"closed"``
    gain : (B,) [-]
    zeros, poles : (B, n) [rad/s], positive (roots at −z_i, −p_i)
    loop : ``"continuous"``, ``"zoh"``, ``"pade"`` or ``"discrete"``
    points_per_decade : density of the base frequency grid
    transparency : ``"thesis"`` or ``"impedance"``: the definition ``band_hz`` follows
    both : also compute the other definition's band (``bands``)

    Returns
    -------
    BatchMetrics with arrays of shape (B,)
    """
    return cached_evaluator(problem, arch, loop, points_per_decade, transparency=transparency)(gain, zeros, poles, both)


# --------------------------------------------------------------------------- full report
#: a refined figure may differ from the default grid's by at most this much
REFINEMENT_TOL = {"band_hz": 1e-6, "gm_db": 1e-6, "pm_deg": 1e-6}


@dataclass(frozen=True)
class EvaluationReport:
    """One compensator (or none) on every reported loop, with grid verification.

    Attributes
    ----------
    arch : ``open`` or ``closed``
    compensator : the compensator, ``None`` for the uncompensated architecture
    loops : loop kind → :class:`BatchMetrics` of batch one
    verification : loop kind → largest change of band [rel.] (either definition), GM [dB]
        and PM [deg] between the default grid and a grid of ``VERIFY_POINTS_PER_DECADE``
    transparency : the definition every ``band_hz`` follows (both are in ``bands``)
    """

    arch: str
    compensator: Compensator | None
    loops: dict[str, BatchMetrics]
    verification: dict[str, dict]
    transparency: str = "thesis"

    @property
    def verified(self) -> bool:
        return all(v["ok"] for v in self.verification.values())

    def to_dict(self, axis: str) -> dict:
        """The ``--json`` object of ``compdesign evaluate``."""
        disc = self.loops["discrete"].row(0)
        return {
            "axis": axis,
            "arch": self.arch,
            "compensator": self.compensator.to_dict() if self.compensator else None,
            "transparency": {
                "loop": "discrete",
                "definition": self.transparency,
                "band_hz": disc["band_hz"],
                "dc_db": disc["dc_db"],
                "capped": disc["capped"],
                "bands": disc["bands"],
                "static_stiffness_error_pct": float(stiffness_error_pct(disc["dc_db"])),
            },
            "loops": {kind: {**ev.row(0), "verification": self.verification[kind]} for kind, ev in self.loops.items()},
            "verified": self.verified,
        }


def evaluate(
    problem: Problem,
    arch: str,
    compensator: Compensator | None,
    loops: Iterable[str] = REPORTED_LOOPS,
    verify: bool = True,
    transparency: str = "thesis",
) -> EvaluationReport:
    """Full report of one compensator (``None``: uncompensated) on each loop.

    ``band_hz`` follows ``transparency`` (``thesis`` or ``impedance``); both
    definitions' bands are computed. With ``verify``, every figure is recomputed on
    a grid about 40× denser, and the change is reported; refinement must change
    nothing that is reported. Both grids' evaluators are cached per problem, arch,
    loop and definition (:func:`cached_evaluator`), so repeated calls build neither again.
    """
    comp = compensator or Compensator(1.0)
    arrays = comp.arrays()
    results, checks = {}, {}
    for kind in loops:
        ev = evaluate_batch(problem, arch, *arrays, loop=kind, transparency=transparency, both=True)
        results[kind] = ev
        if verify:
            dense = cached_evaluator(
                problem, arch, kind, VERIFY_POINTS_PER_DECADE, VERIFY_SUBDIVISIONS, transparency=transparency
            )(*arrays, both=True)
            checks[kind] = compare(ev, dense)
    return EvaluationReport(arch, compensator, results, checks, transparency)


def compare(coarse: BatchMetrics, dense: BatchMetrics) -> dict:
    """Largest change between two evaluations of the same batch, and whether it is within tolerance."""

    def diff(a: np.ndarray, b: np.ndarray) -> float:
        same_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
        with np.errstate(invalid="ignore"):
            d = np.where(same_inf, 0.0, np.abs(a - b))
        return float(np.max(np.where(np.isnan(d), np.inf, d), initial=0.0))

    band = max(
        (
            diff(b.band_hz, dense.bands[name].band_hz)
            / max(float(np.max(dense.bands[name].band_hz, initial=0.0)), 1e-12)
            for name, b in coarse.bands.items()
            if name in dense.bands
        ),
        default=0.0,
    )
    gm, pm = diff(coarse.gm_db, dense.gm_db), diff(coarse.pm_deg, dense.pm_deg)
    same_stability = bool(np.all(coarse.stable == dense.stable))
    ok = (
        band <= REFINEMENT_TOL["band_hz"]
        and gm <= REFINEMENT_TOL["gm_db"]
        and pm <= REFINEMENT_TOL["pm_deg"]
        and same_stability
    )
    return {
        "grid_points": dense.grid_points,
        "band_rel_change": band,
        "gm_db_change": gm,
        "pm_deg_change": pm,
        "ok": ok,
    }
