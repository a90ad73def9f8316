"""One result type for every backend: :class:`DesignResult`, and the verification behind it.

Whatever the backend, a design ends here. Its figures are recomputed from the
compensator alone: on the design loop (guarded corridor, as optimised), on every
reported loop, and on the exact discrete loop at the problem's T on a verification
grid about 40× denser than the default, against the unguarded constraints. A design
that fails that verification is reported with ``verified: false`` and never as a
success.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from compdesign._util import clean_json, content_hash, provenance
from compdesign.analysis.accuracy import band_sensitivity
from compdesign.analysis.evaluation import (
    VERIFY_POINTS_PER_DECADE,
    VERIFY_SUBDIVISIONS,
    EvaluationReport,
    cached_evaluator,
    evaluate,
)
from compdesign.analysis.metrics import stiffness_error_pct
from compdesign.model.compensator import Compensator, peak_gain
from compdesign.model.problem import Problem
from compdesign.optimize.spec import DesignSpec, assess, design_evaluator

#: schema of the result JSON (bumped on incompatible changes)
RESULT_SCHEMA_VERSION = 1
#: a constraint within this much of its bound is reported as active
ACTIVE_DB, ACTIVE_DEG, ACTIVE_REL = 0.05, 0.05, 1e-6
#: tolerance of the verification checks (round-off of the exact figures)
CONSTRAINT_SLACK = 1e-9


@dataclass(frozen=True)
class DesignResult:
    """A designed compensator with its exact figures, verification and provenance.

    Attributes
    ----------
    axis : name of the problem
    problem : the problem designed for
    spec : constraints, bounds, guards and seed
    backend : ``auto``, ``casadi``, ``scipy`` or ``cvxpy``
    status : ``optimal`` (verified, the best the backend found) or ``infeasible``
    compensator : the design
    evaluation : figures on the continuous, Padé and discrete loops, grid-checked
    design_loop : figures on the design loop with the guarded corridor
    verification : discrete loop on the verification grid, checks and ``passed``
    active : the constraints and bounds that bind
    solver : backend statistics (starts, iterations, evaluations, stages)
    timings : wall times [s]
    reference : the problem's own compensator for this architecture (the thesis's) verified
        the same way, for comparison; ``None`` if the problem has none
    robust : for a robust design, its objective, range and the checks on every design
        scenario and on a fresh sample of humans (:mod:`.robust`)
    sensitivity : the verified band on plants with each model value 1 % off
        (:func:`~compdesign.analysis.accuracy.band_sensitivity`)
    """

    axis: str
    problem: Problem
    spec: DesignSpec
    backend: str
    status: str
    compensator: Compensator
    evaluation: EvaluationReport
    design_loop: dict
    verification: dict
    active: list
    solver: dict
    timings: dict = field(default_factory=dict)
    reference: dict | None = None
    robust: dict | None = None
    sensitivity: dict | None = None

    @property
    def verified(self) -> bool:
        return bool(self.verification["passed"])

    @property
    def band_hz(self) -> float:
        """The verified band: exact discrete loop, ±band_db [Hz]."""
        return float(self.verification["band_hz"])

    def to_dict(self) -> dict:
        """The result JSON (keys of ``compdesign evaluate --json`` plus design fields)."""
        out = self.evaluation.to_dict(self.axis)
        out.update(
            {
                "schema_version": RESULT_SCHEMA_VERSION,
                "status": self.status,
                "verified": self.verified,
                "verification": self.verification,
                "design_loop": self.design_loop,
                "constraints": {
                    "min_gm_db": self.spec.min_gm_db,
                    "min_pm_deg": self.spec.min_pm_deg,
                    "max_gain_db": self.spec.max_gain_db,
                    "max_dc_error_db": self.spec.max_dc_error_db,
                    "stable": True,
                },
                "active_constraints": self.active,
                "spec": self.spec.to_dict(),
                "sections": self.compensator.describe_sections(),
                "solver": {"backend": self.backend, "seed": self.spec.seed, **self.solver},
                "timings_s": self.timings,
                "reference": self.reference,
                "robust": self.robust,
                "sensitivity": self.sensitivity,
                "problem": {"name": self.problem.name, "hash": self.problem.hash, "echo": self.problem.to_dict()},
                "provenance": provenance(),
            }
        )
        return seal(out)


def verify(problem: Problem, spec: DesignSpec, comp: Compensator) -> dict:
    """Check a compensator against the unguarded constraints on the exact discrete loop.

    The figures come from the verification grid (``VERIFY_POINTS_PER_DECADE`` ×
    ``VERIFY_SUBDIVISIONS``); the peak gain is exact (Tustin preserves it).
    """
    ev = cached_evaluator(
        problem, spec.arch, "discrete", VERIFY_POINTS_PER_DECADE, VERIFY_SUBDIVISIONS, transparency=spec.transparency
    )(*comp.arrays(), both=True)
    peak_db = float(20 * np.log10(peak_gain(*comp.arrays())[0][0]))
    gm, pm = float(ev.gm_db[0]), float(ev.pm_deg[0])
    dc_db = float(ev.dc_db[0])
    checks = {
        # a band of 0 Hz, the transparency outside the corridor already at the band's lower edge f_min,
        # renders nothing, however good the margins. (The transparency at exactly 0 Hz is reported as dc_db
        # but not judged: an axis with a static force-gain factor, the X axis, sits above the corridor there
        # and inside it from f_min on.)
        "band": bool(ev.band_hz[0] > 0),
        "stable": bool(ev.stable[0]),
        "gm": bool(abs(gm) >= spec.min_gm_db - CONSTRAINT_SLACK),
        "pm": bool(pm >= spec.min_pm_deg - CONSTRAINT_SLACK),
        "peak_gain": spec.max_gain_db is None or peak_db <= spec.max_gain_db + CONSTRAINT_SLACK,
    }
    if spec.max_dc_error_db is not None:
        checks["dc_error"] = bool(abs(dc_db) <= spec.max_dc_error_db + CONSTRAINT_SLACK)
    return {
        "loop": "discrete",
        "sample_period_s": problem.T,
        "grid_points": ev.grid_points,
        "band_hz": float(ev.band_hz[0]),
        "capped": bool(ev.capped[0]),
        "dc_db": dc_db,
        "transparency": spec.transparency,
        "bands_hz": {name: float(b.band_hz[0]) for name, b in ev.bands.items()},
        "gm_db": gm if np.isfinite(gm) else None,
        "pm_deg": pm if np.isfinite(pm) else None,
        "peak_gain_db": peak_db,
        "static_stiffness_error_pct": float(stiffness_error_pct(dc_db)),
        "stable": bool(ev.stable[0]),
        "spectral_radius": float(ev.abscissa[0]),
        "checks": checks,
        "passed": all(checks.values()),
    }


def active_constraints(problem: Problem, spec: DesignSpec, theta: np.ndarray, design: dict) -> list[str]:
    """Names of the constraints and bounds that bind at θ (on the design loop, guards included)."""
    out = []
    gm_floor, pm_floor = spec.min_gm_db + spec.gm_guard_db, spec.min_pm_deg + spec.pm_guard_deg
    if design["gm_db"] is not None and abs(abs(design["gm_db"]) - gm_floor) <= ACTIVE_DB:
        out.append(f"gain margin {spec.min_gm_db:g} dB")
    if design["pm_deg"] is not None and abs(design["pm_deg"] - pm_floor) <= ACTIVE_DEG:
        out.append(f"phase margin {spec.min_pm_deg:g}°")
    if spec.max_gain_db is not None and abs(design["peak_gain_db"] - spec.max_gain_db) <= ACTIVE_DB:
        out.append(f"peak gain {spec.max_gain_db:g} dB")
    lo, hi = spec.log_bounds()
    names = ["K"] + [f"z{i + 1}" for i in range(spec.sections)] + [f"p{i + 1}" for i in range(spec.sections)]
    for name, t, a, b in zip(names, theta, lo, hi):
        if abs(t - a) <= ACTIVE_REL * max(1.0, abs(a)) or abs(t - b) <= ACTIVE_REL * max(1.0, abs(b)):
            out.append(f"bound {name} = {np.exp(t):.6g}")
    for touch in design["corridor_touches"]:
        out.append(f"corridor {touch['side_db']:+g} dB at {touch['freq_hz']:.4g} Hz")
    return out


def design_loop_figures(problem: Problem, spec: DesignSpec, theta: np.ndarray) -> dict:
    """Figures on the design loop as the optimiser saw them (guarded corridor and floors)."""
    ev_obj = design_evaluator(problem, spec)
    a = assess(ev_obj, spec, theta[None])
    g, z, p = spec.unpack(theta)
    omega = ev_obj.grid.flat()
    lg = 20 * np.log10(np.abs(ev_obj.loop.transparency_response(spec.transparency, omega, g, z, p)[0]))
    w = omega[0] / (2 * np.pi)
    half = problem.band_db - spec.band_guard_db
    inside = (w >= problem.f_min_hz) & (w <= a.band_hz[0])
    touches = []
    first = int(np.argmax(inside))
    if inside.any() and abs(lg[first]) >= half - 0.01:  # the corridor is spent at the band's lower edge
        touches.append({"freq_hz": float(w[first]), "side_db": float(np.sign(lg[first]) * half)})
    inner = np.flatnonzero(inside[1:-1]) + 1
    peaks = []  # (grid index, side) of each local maximum of side·lg at the corridor
    for side in (1, -1):
        v = side * lg
        at = inner[(v[inner] >= v[inner - 1]) & (v[inner] > v[inner + 1]) & (v[inner] >= half - 0.01)]
        peaks += [(i, side) for i in at.tolist()]
    for i, side in sorted(peaks, key=lambda peak: (peak[0], -peak[1])):  # by frequency, the upper side first
        touches.append({"freq_hz": float(w[i]), "side_db": side * half})
    return {
        "loop": spec.loop,
        "transparency": spec.transparency,
        "corridor_db": half,
        "band_hz": float(a.band_hz[0]),
        "gm_db": float(a.gm_db[0]) if np.isfinite(a.gm_db[0]) else None,
        "pm_deg": float(a.pm_deg[0]) if np.isfinite(a.pm_deg[0]) else None,
        "stable": bool(a.stable[0]),
        "peak_gain_db": float(a.peak_db[0]),
        "violation": float(a.violation[0]),
        "corridor_touches": touches,
    }


#: the spec fields that the problem's [design] table holds
DESIGN_TABLE_KEYS = ("sections", "min_gm_db", "min_pm_deg", "max_gain_db", "gain_bounds", "root_bounds_rad_s")


def with_design_table(problem: Problem, spec: DesignSpec) -> Problem:
    """``problem`` with its ``[design]`` table set to the spec's constraints and bounds (validated like the
    file), so that a result's hashed problem echo carries the constraints it was designed and verified under."""
    assignments = []
    for key in DESIGN_TABLE_KEYS:
        value = getattr(spec, key)
        if value != getattr(problem.design, key):
            text = "none" if value is None else repr(list(value)) if isinstance(value, tuple) else repr(value)
            assignments.append(f"design.{key}={text}")
    return problem.with_overrides(assignments) if assignments else problem


def finalize(
    problem: Problem, axis: str, spec: DesignSpec, backend: str, theta: np.ndarray, solver: dict, timings: dict
) -> DesignResult:
    """Build the :class:`DesignResult` of θ: exact figures, verification, active set.

    The result's problem carries the spec's constraints and bounds in its ``[design]`` table
    (:func:`with_design_table`), whatever the caller passed.
    """
    problem = with_design_table(problem, spec)
    comp = spec.compensator(theta)
    theta = spec.theta(comp)
    design = design_loop_figures(problem, spec, theta)
    verification = verify(problem, spec, comp)
    feasible = design["violation"] <= 0 and verification["passed"]
    reference = None
    if any(arch == spec.arch for arch, _ in problem.references):
        own = problem.reference(spec.arch)
        reference = {"compensator": own.to_dict(), **verify(problem, spec, own)}
    return DesignResult(
        axis=axis,
        problem=problem,
        spec=spec,
        backend=backend,
        status="optimal" if feasible else "infeasible",
        compensator=comp,
        evaluation=evaluate(problem, spec.arch, comp, transparency=spec.transparency),
        design_loop=design,
        verification=verification,
        active=active_constraints(problem, spec, theta, design),
        solver=solver,
        timings=timings,
        reference=reference,
        sensitivity=band_sensitivity(problem, spec.arch, comp, transparency=spec.transparency),
    )


def seal(data: dict) -> dict:
    """``data`` as JSON values with its ``result_hash``: call it again after adding anything to a result."""
    out = clean_json(data)  # the hash is of the JSON as written and read back
    out["result_hash"] = result_hash(out)
    return out


def result_hash(data: dict) -> str:
    """sha256 of a result JSON without its provenance and timings (which change run to run) and the hash itself.

    It covers the compensator, the constraints, the spec, the problem echo and every claimed
    figure; ``result_hash`` in the result holds it, and readers check it.
    """
    return content_hash({k: v for k, v in data.items() if k not in ("provenance", "timings_s", "result_hash")})
