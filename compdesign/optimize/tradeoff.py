"""Trade-off curves: the verified optimal band against one constraint, point by point.

Each point of the curve is a complete design (:func:`compdesign.optimize.design`),
verified on the exact discrete loop (and, for a robust design, on every scenario and
on fresh humans) with the varied value in its spec. The points are designed in
order, each warm-started from its neighbour's compensator as an extra start, so that
a curve is as smooth as the optimum allows and costs less than independent designs.
What a constraint costs is then read off the curve: the band given up per degree of
phase margin, per dB of peak gain, per point of coverage.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from compdesign.errors import CompdesignError, ProblemError

if TYPE_CHECKING:
    from compdesign.model.problem import Problem
    from compdesign.optimize.spec import DesignSpec

#: what a trade-off may vary: the DesignSpec field of each key ("coverage" and "band_quantile" are robust)
SPEC_KEYS = {
    "design.min_pm_deg": "min_pm_deg",
    "design.min_gm_db": "min_gm_db",
    "design.max_gain_db": "max_gain_db",
    "design.max_dc_error_db": "max_dc_error_db",
    "design.corridor_guard_db": "band_guard_db",
}
ROBUST_KEYS = ("coverage", "band_quantile")


@dataclass(frozen=True)
class TradeoffPoint:
    """One point: the varied value and the verified design's figures.

    ``band_hz`` is the verified nominal band; for a robust design ``fresh`` holds the
    fresh-sample figures (fractions stable and within the margins, band p5, p25,
    median, min [Hz]) and ``scenario_bound`` the coverage guarantee. ``infeasible``: why
    no design was made (exit 3 of ``design``); ``unmet``: what the best design found
    misses when it is not verified (e.g. a coverage the range does not allow).
    """

    value: float
    verified: bool
    band_hz: float
    gm_db: float | None
    pm_deg: float | None
    peak_gain_db: float
    dc_db: float
    compensator: dict
    design_seconds: float
    warm_start_used: bool
    fresh: dict | None = None
    scenario_bound: dict | None = None
    infeasible: str | None = None
    unmet: str | None = None

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Tradeoff:
    """A trade-off curve: the varied key, its points in order, and how it was made."""

    key: str
    axis: str
    arch: str
    points: tuple[TradeoffPoint, ...]
    robust: dict | None
    seconds: float

    def to_dict(self) -> dict:
        """The curve as JSON data, with the provenance of the code that made it."""
        from compdesign._util import provenance

        return {
            "key": self.key,
            "axis": self.axis,
            "arch": self.arch,
            "robust": self.robust,
            "points": [p.to_dict() for p in self.points],
            "seconds": self.seconds,
            "provenance": provenance(),
        }


def parse_vary(text: str, robust: bool) -> tuple[str, np.ndarray]:
    """``KEY=LOW:HIGH:N`` → (key, N values evenly spaced from LOW to HIGH)."""
    key, sep, rest = text.partition("=")
    parts = rest.split(":")
    known = [*SPEC_KEYS, *ROBUST_KEYS]
    if not sep or len(parts) != 3:
        raise CompdesignError(f"--vary {text}: expected KEY=LOW:HIGH:N (KEY one of {', '.join(known)})")
    if key not in known:
        raise CompdesignError(f"--vary {key}: cannot be varied (known: {', '.join(known)})")
    if key in ROBUST_KEYS and not robust:
        raise CompdesignError(f"--vary {key}: needs --robust RANGE")
    try:
        low, high, count = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise CompdesignError(f"--vary {text}: LOW and HIGH must be numbers and N an integer") from None
    if count < 2 or not np.isfinite(low) or not np.isfinite(high):
        raise CompdesignError(f"--vary {text}: need finite LOW, HIGH and N ≥ 2")
    return key, np.linspace(low, high, count)


def tradeoff(
    problem: Problem,
    arch: str,
    key: str,
    values: Sequence[float] | np.ndarray,
    axis: str | None = None,
    robust: dict | None = None,
    progress: Callable[[int, int], None] | None = None,
    **overrides: Any,
) -> Tradeoff:
    """Design at every value of ``key``, warm-started along the curve.

    ``robust``: a request as for :func:`compdesign.optimize.design` (``coverage`` and
    ``band_quantile`` may be the varied key); ``overrides``: DesignSpec overrides common
    to every point. An infeasible point (exit 3 of ``design``) is kept with its reason.

    A nominal curve is one chain from the first value to the last. A robust curve, whose
    every point is a robust design, is two chains warm-started inward from both ends (the
    lower half upward, the upper half downward); the upper one runs in a forked worker
    when a core is spare (:func:`compdesign._util.spare_core`), and in turn here otherwise,
    with the same points either way. The points skip the validation stage of a single
    coverage design (:func:`compdesign.optimize.coverage.validate`): each is the search's
    design, verified on its fresh humans (the curve's ``robust.validation`` says so).
    """
    from compdesign._util import ForkWorker, fork_workers, prepared, spare_core
    from compdesign.optimize.spec import DesignSpec

    t0 = time.perf_counter()
    if robust is not None:
        robust = {**robust, "validation": None, "validation_seed": None}
    base = DesignSpec.from_problem(problem, arch, **overrides)
    values = np.asarray(values, float)
    total = len(values)

    def run(chain: np.ndarray, report: Callable[[int, int], None] | None = None) -> list[TradeoffPoint]:
        with fork_workers(False):  # a chain's designs run serially: the other core has the other chain
            return _chain(problem, arch, key, chain, axis, robust, base, report)

    if robust is None or total < 4:
        points = run(values, progress)
    else:
        half = (total + 1) // 2
        lower, upper = values[:half], values[half:][::-1]
        with ForkWorker(lambda: run(upper), "the trade-off's upper half", fork=spare_core()) as worker:
            points = run(lower, progress)
            worker.submit(prepared)
            points += worker.result()[::-1]
        if progress is not None:
            progress(total, total)
    meta = None
    if robust is not None:
        meta = {k: v for k, v in robust.items() if k not in ("scenarios", "population", "validation", "corners")}
        meta["validation"] = "not run: each point is the search's design, verified on its fresh humans"
    return Tradeoff(key, axis or problem.name, arch, tuple(points), meta, round(time.perf_counter() - t0, 4))


def _chain(
    problem: Problem,
    arch: str,
    key: str,
    values: np.ndarray,
    axis: str | None,
    robust: dict | None,
    base: DesignSpec,
    progress: Callable[[int, int], None] | None = None,
) -> list[TradeoffPoint]:
    """The points of ``values`` (in that order), each design warm-started from the one before."""
    from compdesign.optimize import design

    points: list[TradeoffPoint] = []
    previous = None
    for i, value in enumerate(values):
        spec, request = base, robust
        if key in SPEC_KEYS:
            spec = replace(base, **{SPEC_KEYS[key]: float(value)})  # type: ignore[arg-type]
            try:
                spec.validate(problem)
            except ProblemError as exc:
                raise CompdesignError(f"--vary {key}={value:g}: {exc}") from None
        else:  # a coverage curve uses the coverage-constrained search at every point, coverage 1 included
            request = {**(robust or {}), key: float(value), **({"search": "coverage"} if key == "coverage" else {})}
        t1 = time.perf_counter()
        try:
            result = design(problem, arch, axis=axis, spec=spec, robust=request, starts=previous)
        except CompdesignError as exc:
            if getattr(exc, "exit_code", 2) != 3:
                raise
            points.append(
                TradeoffPoint(
                    float(value),
                    False,
                    0.0,
                    None,
                    None,
                    float("nan"),
                    float("nan"),
                    {},
                    round(time.perf_counter() - t1, 4),
                    False,
                    infeasible=str(exc),
                )
            )
            continue
        finally:
            if progress is not None:
                progress(i + 1, len(values))
        ver = result.verification
        rob = result.robust
        warm = result.solver.get("warm_starts", {}).get("used", False) if robust is None else False
        points.append(
            TradeoffPoint(
                value=float(value),
                verified=result.verified and result.status == "optimal",
                band_hz=result.band_hz,
                gm_db=ver["gm_db"],
                pm_deg=ver["pm_deg"],
                peak_gain_db=ver["peak_gain_db"],
                dc_db=ver["dc_db"],
                compensator=result.compensator.to_dict(),
                design_seconds=round(time.perf_counter() - t1, 4),
                warm_start_used=bool(warm),
                fresh=None
                if rob is None
                else {
                    k: rob["fresh_sample"][k]
                    for k in (
                        "fraction_stable",
                        "fraction_meeting_constraints",
                        "band_p5_hz",
                        "band_p25_hz",
                        "band_median_hz",
                        "band_min_hz",
                    )
                },
                scenario_bound=None if rob is None else rob["scenario_bound"],
                unmet=None if result.verified else _unmet(result.verification, rob),
            )
        )
        previous = spec.theta(result.compensator)[None]
    return points


def _unmet(verification: dict, robust: dict | None) -> str:
    """What an unverified point misses: the failed checks, and for a robust design its coverage figures."""
    failed = ", ".join(k for k, ok in verification["checks"].items() if not ok)
    if robust is None:
        return f"failed: {failed}"
    scen, fresh = robust["design_scenarios"], robust["fresh_sample"]
    return (
        f"failed: {failed} (the best design found keeps the margins on {scen['fraction_meeting_constraints']:.1%} "
        f"of the scenarios, {robust['required_scenario_fraction']:.1%} required, and on "
        f"{fresh['fraction_meeting_constraints']:.1%} of the fresh humans)"
    )
