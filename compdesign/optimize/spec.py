"""What a design must achieve: constraints, bounds, guards and the exact merit.

A compensator of n sections is a parameter vector θ = ln[K, z_1…z_n, p_1…p_n]
(natural logarithms, so that bounds are boxes and the optimisers see scale-free
steps). Every backend is judged by the same exact figures from
:func:`assess`: band, margins and stability from :mod:`compdesign.analysis.evaluation`
and the exact peak gain.

Guards. The design loop (by default the continuous loop times the exact ZOH)
differs slightly from the exact discrete loop that verifies the design, and an
optimum touches the ±3 dB corridor and the active margins exactly. During design
the corridor is narrowed by ``band_guard_db`` and the margin floors are raised by
``gm_guard_db`` and ``pm_guard_deg``, so that the verified design keeps its band
and margins on the discrete loop.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from compdesign.analysis.evaluation import BatchMetrics, Evaluator, cached_evaluator
from compdesign.analysis.loops import TRANSPARENCY_DEFINITIONS
from compdesign.errors import ProblemError
from compdesign.model.compensator import Compensator, peak_gain

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: loops a design can be computed on
DESIGN_LOOPS = ("zoh", "discrete", "continuous")
#: the default design loop of each transparency definition. The impedance transparency
#: a·C + b cancels the manipulator's mass term b with C, so the hold's half-sample lag
#: moves it by up to ~0.1 dB near the band edge (docs/transparency.md): it is designed
#: on the continuous loop whose band it reports, and verified on the exact discrete loop (robust
#: designs, which have no discrete polish, use the zoh loop: :func:`compdesign.optimize.design`).
DEFAULT_DESIGN_LOOP = {"thesis": "zoh", "impedance": "continuous"}


@dataclass(frozen=True)
class DesignSpec:
    """Constraints and bounds of one design (the problem's ``[design]`` table plus flags).

    Attributes
    ----------
    arch : ``open`` or ``closed``
    loop : design loop, ``zoh`` (continuous × exact ZOH), ``discrete`` or ``continuous``
        (default: :data:`DEFAULT_DESIGN_LOOP` of the transparency definition)
    sections : number of lead/lag sections n
    min_gm_db : every phase crossover needs |GM| ≥ this [dB]
    min_pm_deg : every gain crossover needs PM ≥ this [deg]
    max_gain_db : peak |C(jω)| [dB]; ``None`` disables the constraint
    max_dc_error_db : |G_transp(0)| within ± this [dB] (the rendered static stiffness);
        ``None`` leaves DC to the band corridor
    gain_bounds : box on K
    root_bounds_rad_s : box on every z_i and p_i [rad/s]
    band_guard_db, gm_guard_db, pm_guard_deg : design guards (module docstring); the corridor
        guard ``band_guard_db`` is also the guard against a knife-edge band
    seed : seed of every random choice
    transparency : the band maximised: ``thesis`` (G_transp, eqs. 2-13, 2-19) or
        ``impedance`` (Z_t/Z_e, docs/transparency.md)
    """

    arch: str
    loop: str = "zoh"
    sections: int = 2
    min_gm_db: float = 10.0
    min_pm_deg: float = 45.0
    max_gain_db: float | None = 20.0
    gain_bounds: tuple[float, float] = (0.01, 100.0)
    root_bounds_rad_s: tuple[float, float] = (0.1, 2000.0)
    band_guard_db: float = 0.02
    gm_guard_db: float = 0.5
    pm_guard_deg: float = 0.5
    seed: int = 0
    transparency: str = "thesis"
    max_dc_error_db: float | None = None

    @classmethod
    def from_problem(cls, problem: Problem, arch: str, **overrides: Any) -> DesignSpec:
        d = problem.design
        base = cls(
            arch=arch,
            sections=d.sections,
            min_gm_db=d.min_gm_db,
            min_pm_deg=d.min_pm_deg,
            max_gain_db=d.max_gain_db,
            gain_bounds=d.gain_bounds,
            root_bounds_rad_s=d.root_bounds_rad_s,
            max_dc_error_db=d.max_dc_error_db,
        )
        if d.corridor_guard_db is not None:
            base = replace(base, band_guard_db=d.corridor_guard_db)
        spec = replace(base, **{k: v for k, v in overrides.items() if v is not None})
        if overrides.get("loop") is None:
            spec = replace(spec, loop=DEFAULT_DESIGN_LOOP.get(spec.transparency, spec.loop))
        spec.validate(problem)
        return spec

    def validate(self, problem: Problem) -> None:
        if self.loop not in DESIGN_LOOPS:
            raise ProblemError(f"--loop {self.loop}: unknown design loop (known: {', '.join(DESIGN_LOOPS)})")
        if self.sections < 1:
            raise ProblemError(f"--sections {self.sections}: need at least one lead/lag section")
        if self.transparency not in TRANSPARENCY_DEFINITIONS:
            raise ProblemError(
                f"--transparency {self.transparency}: unknown definition (known: {', '.join(TRANSPARENCY_DEFINITIONS)})"
            )
        if not 0 <= self.band_guard_db < problem.band_db:
            raise ProblemError(
                f"--corridor-guard-db {self.band_guard_db}: must be non-negative and below "
                f"analysis.band_db ({problem.band_db:g} dB)"
            )
        if self.max_dc_error_db is not None and not 0 < self.max_dc_error_db < np.inf:
            raise ProblemError(f"--max-dc-error-db {self.max_dc_error_db}: must be a positive number [dB]")
        if self.max_dc_error_db is not None and self.max_dc_error_db <= self.band_guard_db:
            raise ProblemError(
                f"--max-dc-error-db {self.max_dc_error_db}: must exceed the corridor guard ({self.band_guard_db:g} dB)"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    # ------------------------------------------------------------------ parameters
    @property
    def dim(self) -> int:
        return 1 + 2 * self.sections

    def log_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box of θ = ln[K, z…, p…]: two (1 + 2n,) arrays."""
        n = self.sections
        lo = np.log([self.gain_bounds[0]] + [self.root_bounds_rad_s[0]] * 2 * n)
        hi = np.log([self.gain_bounds[1]] + [self.root_bounds_rad_s[1]] * 2 * n)
        return lo, hi

    def unpack(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """θ (B, 1 + 2n) → gain (B,), zeros (B, n), poles (B, n)."""
        theta = np.atleast_2d(theta)
        n = self.sections
        return np.exp(theta[:, 0]), np.exp(theta[:, 1 : 1 + n]), np.exp(theta[:, 1 + n :])

    def compensator(self, theta: np.ndarray) -> Compensator:
        """θ (1 + 2n,) → a compensator with its sections sorted by zero."""
        g, z, p = self.unpack(theta)
        order = np.argsort(z[0])
        return Compensator(float(g[0]), tuple(z[0][order]), tuple(p[0][order]))

    def theta(self, comp: Compensator) -> np.ndarray:
        return np.log(np.concatenate([[comp.gain], comp.zeros, comp.poles]))


@dataclass(frozen=True)
class Assessment:
    """Exact figures of a batch of candidates, arrays of shape (B,).

    ``violation`` is 0 for a feasible candidate and otherwise the sum of the
    shortfalls in dB (GM, peak gain, DC error) and degrees (PM), plus 100 if unstable.
    """

    band_hz: np.ndarray
    gm_db: np.ndarray
    pm_deg: np.ndarray
    stable: np.ndarray
    peak_db: np.ndarray
    violation: np.ndarray
    evaluation: BatchMetrics | None = field(repr=False, default=None)

    @property
    def feasible(self) -> np.ndarray:
        return self.violation <= 0

    def merit(self) -> np.ndarray:
        """To minimise: −band for feasible candidates, 1e3 + violation otherwise."""
        return np.where(self.feasible, -self.band_hz, 1e3 + self.violation)

    def rows(self, index: slice | np.ndarray) -> Assessment:
        """The candidates ``index`` selects, as an Assessment of their own (without the evaluation)."""
        return Assessment(
            self.band_hz[index],
            self.gm_db[index],
            self.pm_deg[index],
            self.stable[index],
            self.peak_db[index],
            self.violation[index],
        )


def assess(evaluator: Evaluator, spec: DesignSpec, theta: np.ndarray, guarded: bool = True) -> Assessment:
    """Exact band, margins, stability and peak gain of θ (B, 1 + 2n) on ``evaluator``'s loop.

    With ``guarded``, the margin floors include the design guards (the corridor
    guard is part of the evaluator, see :func:`design_evaluator`).
    """
    g, z, p = spec.unpack(theta)
    ev = evaluator(g, z, p)
    peak_db = 20 * np.log10(peak_gain(g, z, p)[0])
    gm_floor = spec.min_gm_db + (spec.gm_guard_db if guarded else 0.0)
    pm_floor = spec.min_pm_deg + (spec.pm_guard_deg if guarded else 0.0)
    with np.errstate(invalid="ignore"):
        short_gm = np.maximum(0.0, gm_floor - np.abs(ev.gm_db))
        short_pm = np.maximum(0.0, pm_floor - ev.pm_deg)
    short_peak = np.maximum(0.0, peak_db - spec.max_gain_db) if spec.max_gain_db is not None else 0.0
    short_dc = 0.0
    if spec.max_dc_error_db is not None:  # the DC limit keeps the corridor's guard
        short_dc = np.maximum(0.0, np.abs(ev.dc_db) - spec.max_dc_error_db + (spec.band_guard_db if guarded else 0.0))
    violation = np.nan_to_num(short_gm + short_pm + short_peak + short_dc, nan=1e3) + 100.0 * ~ev.stable
    return Assessment(ev.band_hz, ev.gm_db, ev.pm_deg, ev.stable, peak_db, violation, ev)


def design_evaluator(problem: Problem, spec: DesignSpec, loop: str | None = None) -> Evaluator:
    """The (cached) evaluator of the design loop, whose band uses the guarded corridor."""
    return cached_evaluator(
        problem,
        spec.arch,
        loop or spec.loop,
        band_db=problem.band_db - spec.band_guard_db,
        transparency=spec.transparency,
    )
