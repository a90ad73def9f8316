"""Calibration of a device axis to the thesis's experimental margins.

The thesis measured, on each axis of its 3-DOF interface, the GM and PM (with
their crossover frequencies on Y and Z) and the ±3 dB band of four cases
(chapter IV): A open-loop force control, B the same with the thesis's compensator
C_h1, C closed-loop force control, D the same with C_h2. It gives no plant model
per axis. The free parameters of ``[calibration.bounds]`` (manipulator, actuator
lag, transport delay, force gain, …) are fitted by bounded least squares to the
uncompensated cases A and C on the exact discrete loop, from several
space-filling starts. B and D use the thesis's own compensators and are
validation only: they are reported, never fitted.

Residuals (dimensionless; the required fit is PM ±10°, GM ±3 dB):
(PM − PM*)/4°, (|GM| − GM*)/1.2 dB, ln(f/f*)/ln 2.5 for crossover frequencies,
and ln((b + 0.1 Hz)/(b* + 0.1 Hz))/ln 2.5 for bands (the offset lets a measured
band of 0 Hz count).
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from compdesign.analysis.evaluation import Evaluator
from compdesign.model.problem import SWEEPABLE
from compdesign.errors import ProblemError
from compdesign.model.compensator import Compensator
from compdesign.model.problem import CALIBRATION_CASES, from_dict

#: architecture and whether the thesis's compensator is used, per case
CASES = {"A": ("open", False), "B": ("open", True), "C": ("closed", False), "D": ("closed", True)}
FITTED = ("A", "C")
#: residual scales (module docstring)
PM_SCALE_DEG, GM_SCALE_DB, FREQ_SCALE, BAND_FLOOR_HZ = 4.0, 1.2, np.log(2.5), 0.1
#: the required fit on A and C
PM_TOL_DEG, GM_TOL_DB = 10.0, 3.0
#: a margin that does not exist (no crossover) is scored as this
MISSING_PM_DEG, MISSING_GM_DB, MISSING_HZ = 180.0, 100.0, 1e3


@dataclass(frozen=True)
class FreeParameters:
    """The free parameters: dotted keys, bounds and the unit-box ↔ value map.

    Ranges spanning more than a decade with a positive lower bound are searched
    logarithmically, the others linearly.
    """

    keys: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def of(cls, problem) -> "FreeParameters":
        if problem.calibration is None:
            raise ProblemError(f"{problem.source}: no [calibration] table: nothing to calibrate")
        keys = tuple(problem.calibration.bounds)
        fixed = [k for k in keys if k not in SWEEPABLE]
        if fixed:
            raise ProblemError(f"{problem.source}: calibration.bounds.{fixed[0]}: cannot be fitted "
                               f"(free parameters: {', '.join(SWEEPABLE)})")
        lo, hi = (np.array([problem.calibration.bounds[k][i] for k in keys]) for i in (0, 1))
        return cls(keys, lo, hi)

    @property
    def logarithmic(self) -> np.ndarray:
        return (self.low > 0) & (self.high / np.where(self.low > 0, self.low, 1.0) > 10)

    def _scale(self):
        """Per parameter: the searched coordinate's low end and span (ln for logarithmic ones)."""
        log = self.logarithmic
        lo = np.where(log, np.log(np.where(log, self.low, 1.0)), self.low)
        hi = np.where(log, np.log(np.where(log, self.high, 1.0)), self.high)
        return lo, hi - lo

    def values(self, unit: np.ndarray) -> np.ndarray:
        """Unit-box points (B, d) → parameter values (B, d)."""
        lo, span = self._scale()
        x = lo + unit * span
        return np.where(self.logarithmic, np.exp(np.where(self.logarithmic, x, 0.0)), x)

    def unit(self, values: np.ndarray) -> np.ndarray:
        """Parameter values (d,) → unit-box point (d,)."""
        lo, span = self._scale()
        x = np.where(self.logarithmic, np.log(np.where(self.logarithmic, values, 1.0)), values)
        return (x - lo) / span


def with_values(problem, free: FreeParameters, values: np.ndarray):
    """The problem with the free parameters set, validated like the file."""
    data = copy.deepcopy(problem.data)
    for key, value in zip(free.keys, values):
        table, name = key.split(".")
        data[table][name] = float(value)
    return from_dict(data, problem.source, problem.name)


def case_figures(problem, values: dict, case: str):
    """Band and margins of one case on the exact discrete loop, for ``problem`` with
    ``values`` (dotted key → (N,), empty for the problem itself): a BatchEvaluation."""
    arch, compensated = CASES[case]
    ev = Evaluator.for_values(problem, arch, "discrete", values)
    return ev.population(problem.reference(arch) if compensated else Compensator(1.0))


def figures_row(ev, b: int) -> dict:
    """The figures of row b that the thesis measured."""
    def finite(x):
        return float(x) if np.isfinite(x) else None

    return {"pm_deg": finite(ev.pm_deg[b]), "pm_hz": finite(ev.pm_hz[b]),
            "gm_db": finite(abs(ev.gm_db[b])) if np.isfinite(ev.gm_db[b]) else None,
            "gm_hz": finite(ev.gm_hz[b]), "band_hz": float(ev.band_hz[b]), "stable": bool(ev.stable[b])}


def residuals(model: dict, target: dict) -> np.ndarray:
    """Scaled residuals of one case (module docstring), in the order of the target's keys."""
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
    """Residuals of the fitted cases for batches of unit-box points, with a batched Jacobian."""

    def __init__(self, problem):
        self.problem, self.free = problem, FreeParameters.of(problem)
        self.targets = {c: problem.calibration.targets[c] for c in FITTED}

    def residuals(self, unit: np.ndarray) -> np.ndarray:
        """(B, d) → (B, r); an unstable loop scores its margins as measured (negative PM/GM)."""
        values = self.free.values(unit)
        columns = {key: values[:, j] for j, key in enumerate(self.free.keys)}
        figs = {c: case_figures(self.problem, columns, c) for c in FITTED}
        rows = []
        for b in range(values.shape[0]):
            r = [residuals(figures_row(figs[c], b), self.targets[c]) for c in FITTED]
            # an unstable case is infeasible for a calibrated model: push it away
            r.append(np.array([0.0 if all(figs[c].stable[b] for c in FITTED) else 10.0]))
            rows.append(np.concatenate(r))
        return np.array(rows)

    def fun(self, u: np.ndarray) -> np.ndarray:
        return self.residuals(u[None])[0]

    def jac(self, u: np.ndarray, step: float = 1e-4) -> np.ndarray:
        """Forward differences, all d perturbations in one batch (inward at the box edge)."""
        sign = np.where(u < 1 - step, 1.0, -1.0)
        pts = np.vstack([u, u + np.diag(step * sign)])
        r = self.residuals(pts)
        return ((r[1:] - r[0]) / (step * sign[:, None])).T


@dataclass(frozen=True)
class CalibrationResult:
    """Fitted parameters and the target-vs-model table of all four cases."""

    axis: str
    keys: tuple
    values: tuple
    bounds: dict
    cost: float
    starts: int
    cases: dict  #: case → {"target": {...}, "model": {...}, "residual": {...}, "fitted": bool}
    passed: bool  #: A and C within PM ±10°, GM ±3 dB

    def to_dict(self) -> dict:
        return {"axis": self.axis, "parameters": dict(zip(self.keys, self.values)),
                "bounds": {k: list(v) for k, v in self.bounds.items()}, "cost": self.cost, "starts": self.starts,
                "cases": self.cases, "required": {"pm_tol_deg": PM_TOL_DEG, "gm_tol_db": GM_TOL_DB,
                                                  "cases": list(FITTED)}, "passed": self.passed}


def calibrate(problem, starts: int | None = None, seed: int = 0, progress=None) -> CalibrationResult:
    """Fit the free parameters of ``problem`` to cases A and C; report A to D.

    ``progress(i, n)`` is called after each start.
    """
    from scipy.optimize import least_squares

    from compdesign.model.sampling import halton

    fit = Fit(problem)
    n_starts = starts or problem.calibration.starts
    current = fit.free.unit(np.array([_value(problem, k) for k in fit.free.keys]))
    pts = np.vstack([current, halton(n_starts - 1, len(fit.free.keys), seed)]) if n_starts > 1 else current[None]
    best = None
    for i, u0 in enumerate(pts):
        res = least_squares(fit.fun, u0, jac=fit.jac, bounds=(0.0, 1.0), method="trf", max_nfev=80)
        if best is None or res.cost < best.cost:
            best = res
        if progress:
            progress(i + 1, len(pts))
    values = fit.free.values(best.x)
    cases = report_cases(with_values(problem, fit.free, values))
    return CalibrationResult(
        axis=problem.name, keys=fit.free.keys, values=tuple(float(v) for v in values),
        bounds=dict(problem.calibration.bounds), cost=float(best.cost), starts=len(pts),
        cases=cases, passed=meets_requirement(cases))


def _value(problem, dotted: str) -> float:
    table, key = dotted.split(".")
    return float(problem.data[table][key])


def report_cases(problem) -> dict:
    """Target vs model for every case A–D with targets (B and D with the thesis's compensators)."""
    out = {}
    for case in CALIBRATION_CASES:
        target = problem.calibration.targets.get(case)
        if not target:
            continue
        model = figures_row(case_figures(problem, {}, case), 0)
        res = residuals(model, target)
        diff = {k: (None if model[k] is None else model[k] - v) for k, v in target.items()}
        out[case] = {"architecture": CASES[case][0], "compensator": CASES[case][1], "fitted": case in FITTED,
                     "target": target, "model": model, "difference": diff,
                     "residual": dict(zip(target, (float(x) for x in res)))}
    return out


def meets_requirement(cases: dict) -> bool:
    ok = True
    for case in FITTED:
        d = cases[case]["difference"]
        ok &= d["pm_deg"] is not None and abs(d["pm_deg"]) <= PM_TOL_DEG
        ok &= d["gm_db"] is not None and abs(d["gm_db"]) <= GM_TOL_DB
        ok &= cases[case]["model"]["stable"]
    return bool(ok)


# --------------------------------------------------------------------------- reports
def markdown(result: CalibrationResult) -> str:
    """The calibration report as Markdown."""
    lines = [f"# Calibration of axis `{result.axis}`", "",
             "Fitted by `compdesign calibrate` on the exact discrete loop: bounded least squares on the thesis's "
             "uncompensated cases A and C (chapter IV); B and D use the thesis's own compensators and are "
             "validation only.", "",
             f"Required fit on A and C: PM ±{PM_TOL_DEG:g}°, GM ±{GM_TOL_DB:g} dB — "
             f"**{'met' if result.passed else 'NOT met'}** (cost {result.cost:.4g}, {result.starts} starts).", "",
             "| parameter | value | bounds |", "|---|---|---|"]
    for k, v in zip(result.keys, result.values):
        lo, hi = result.bounds[k]
        lines.append(f"| `{k}` | {v:.6g} | [{lo:g}, {hi:g}] |")
    lines += ["", "| case | fitted | figure | thesis | model | difference |", "|---|---|---|---|---|---|"]
    units = {"pm_deg": "°", "gm_db": " dB", "pm_hz": " Hz", "gm_hz": " Hz", "band_hz": " Hz"}
    names = {"pm_deg": "PM", "gm_db": "GM", "pm_hz": "PM crossover", "gm_hz": "GM crossover", "band_hz": "band"}
    for case, c in result.cases.items():
        for key, want in c["target"].items():
            got, diff = c["model"][key], c["difference"][key]
            got_s = "none" if got is None else f"{got:.3g}{units[key]}"
            diff_s = "-" if diff is None else f"{diff:+.3g}{units[key]}"
            lines.append(f"| {case} | {'yes' if c['fitted'] else 'no'} | {names[key]} | {want:g}{units[key]} | "
                         f"{got_s} | {diff_s} |")
        if not c["model"]["stable"]:
            lines.append(f"| {case} | | stability | stable | **unstable** | |")
    return "\n".join(lines) + "\n"


def update_problem_text(text: str, updates: dict) -> str:
    """Set ``table.key = value`` lines in TOML text, keeping comments and layout.

    A key missing from its table is added right after the table header.
    """
    for dotted, value in updates.items():
        table, key = dotted.split(".")
        header = re.compile(rf"^\[{re.escape(table)}\][^\n]*$", re.M)
        m = header.search(text)
        if m is None:
            raise ProblemError(f"cannot write {dotted}: no [{table}] table in the problem file")
        start = m.end()
        nxt = re.compile(r"^\[", re.M).search(text, start)
        end = nxt.start() if nxt else len(text)
        body = text[start:end]
        line = re.compile(rf"^(\s*{re.escape(key)}\s*=\s*)([^#\n]*?)(\s*(#[^\n]*)?)$", re.M)
        formatted = f"{value:.6g}" if "e" not in f"{value:.6g}" else repr(float(value))
        if "." not in formatted and "e" not in formatted and "inf" not in formatted:
            formatted += ".0"
        if line.search(body):
            body = line.sub(lambda mm: mm.group(1) + formatted + mm.group(3), body, count=1)
        else:
            body = f"\n{key} = {formatted}" + body
        text = text[:start] + body + text[end:]
    return text


def write_problem(path: str | Path, result: CalibrationResult) -> Path:
    """Write the fitted values into the problem file (comments kept), atomically, and re-validate."""
    import tomllib

    from compdesign._util import write_atomic

    path = Path(path)
    text = update_problem_text(path.read_text(encoding="utf-8"), dict(zip(result.keys, result.values)))
    from_dict(tomllib.loads(text), str(path), path.stem)  # never write a file that would not load
    return write_atomic(path, text)
