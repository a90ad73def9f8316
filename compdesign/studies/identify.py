"""Models from measurements: problem values fitted to the frequency responses of logs.

Each log folder is one experiment on the device (chapter III of the thesis): a
``human-noise`` run gives the impedance transparency Z_t/Z_e (H1 = S_xF/S_xx of the
sensed handle position and contact force, Z_t = −F_h/X_m), a ``loop-noise`` run the
loop FRF L = −S_dx/S_dd with the loop broken at B (Figure 3-2); both come from
:mod:`compdesign.measure.estimators`, with their coherence γ² and random error
ε = √(1 − γ²)/(|γ|·√(2 n_d)) (Bendat & Piersol, *Random Data*, §9.2.4), which is the
standard deviation of ln|H| and of ∠H [rad].

The free parameters θ (any sweepable key) are fitted by weighted complex least
squares on the exact discrete-loop model H(θ) of each experiment, at every point
whose coherence reaches the minimum:

    r = [ln|H(θ)/Ĥ| / ε,  ∠(H(θ)/Ĥ) / ε]

— log-magnitude and phase, each in units of its own standard deviation, so
coherent points count and noisy ones do not. The search starts from the start
problem's values and from the best distinct points of a space-filling screening of
the bounds (trust-region least squares from each). The uncertainty is the
Gauss–Newton covariance of :mod:`.uncertainty`.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from compdesign.analysis.loops import HapticLoop
from compdesign.errors import CompdesignError, ProblemError
from compdesign.model.compensator import Compensator
from compdesign.studies.calibrate import distinct_best, free_parameters, update_problem_text, with_values
from compdesign.studies.uncertainty import Estimate, ParameterSpace, current_values, estimate, jacobian

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: what each excitation measures
EXCITATIONS = {"human-noise": "transparency", "loop-noise": "loop"}
#: points below this coherence γ² are not fitted (the estimators' default)
MIN_COHERENCE = 0.9
#: screening points and local fits (the start problem's values and the best distinct screening points)
SCREEN_SAMPLES, STARTS, MAX_NFEV = 256, 4, 200


@dataclass(frozen=True)
class Experiment:
    """The measured response of one log folder.

    Attributes
    ----------
    folder : the log folder
    kind : ``transparency`` (Z_t/Z_e, human-noise logs) or ``loop`` (L, loop-noise logs)
    arch : ``open`` or ``closed``: the force control the device ran
    compensator : the compensator it ran (C = 1 when none)
    freq_hz : (F,) [Hz]
    response : (F,) complex [-], the estimate
    error : (F,) ε, the standard deviation of ln|Ĥ| and of ∠Ĥ [rad]
    coherence : (F,) γ² [-]
    used : (F,) bool, the points fitted (γ² ≥ minimum, finite error)
    nodes_hz : (F, 2) frequencies [Hz] over which the model is averaged to match a point of the
        smoothed estimate (``FrequencyResponseEstimate.nodes_hz``), or ``None``: ``freq_hz`` itself
    """

    folder: str
    kind: str
    arch: str
    compensator: Compensator
    freq_hz: np.ndarray
    response: np.ndarray
    error: np.ndarray
    coherence: np.ndarray
    used: np.ndarray
    nodes_hz: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {
            "folder": self.folder,
            "kind": self.kind,
            "arch": self.arch,
            "compensator": self.compensator.to_dict(),
            "points": int(self.freq_hz.size),
            "fitted_points": int(self.used.sum()),
            "fitted_hz": [float(self.freq_hz[self.used].min()), float(self.freq_hz[self.used].max())],
        }


def read_experiment(
    folder: str | Path,
    environment_gain: float,
    min_coherence: float = MIN_COHERENCE,
    segment_s: float | None = None,
    environment_damping: float = 0.0,
) -> Experiment:
    """Read a log folder and estimate its response (:mod:`compdesign.measure.estimators`).

    What the folder holds comes from its ``simulation.json`` (written by ``compdesign
    simulate``, or by hand next to device logs): ``arch``, ``compensator`` (null or
    {gain, zeros, poles}) and ``excitation.kind`` (``human-noise`` or ``loop-noise``).
    Nothing else of it is used: the problem echo of a simulation is never read. The
    transparency is normalised by the start problem's Z_e(z) = Ze + Be·(1 − z⁻¹)/T.
    """
    from compdesign.measure.estimators import SEGMENT_S, measure_loop, measure_transparency
    from compdesign.measure.logs import read_logs

    logs = read_logs(folder)
    meta = logs.meta
    where = f"{folder}: simulation.json"
    if meta is None:
        raise CompdesignError(
            f"{folder}: no simulation.json: device logs need one saying what they hold: "
            '{"arch": "open"|"closed", "compensator": null|{"gain", "zeros", "poles"}, '
            '"excitation": {"kind": "human-noise"|"loop-noise"}}'
        )
    arch = meta.get("arch")
    if arch not in ("open", "closed"):
        raise CompdesignError(f"{where}: arch must be open or closed, got {arch!r}")
    excitation = (meta.get("excitation") or {}).get("kind") if isinstance(meta.get("excitation"), dict) else None
    if excitation not in EXCITATIONS:
        raise CompdesignError(
            f"{where}: excitation.kind must be one of {', '.join(EXCITATIONS)} to identify from, got {excitation!r}"
        )
    comp = meta.get("compensator")
    try:
        compensator = (
            Compensator(1.0)
            if comp is None
            else Compensator.from_values(comp["gain"], comp["zeros"], comp["poles"], f"{where}: compensator")
        )
    except (KeyError, TypeError):
        raise CompdesignError(f"{where}: compensator must be null or {{gain, zeros, poles}}") from None
    seg = SEGMENT_S if segment_s is None else segment_s
    if EXCITATIONS[excitation] == "transparency":
        tm = measure_transparency(
            logs, "impedance", environment_gain, environment_damping, min_coherence=min_coherence, segment_s=seg
        )
        est, response = tm.estimate, tm.transparency
    else:
        lm = measure_loop(logs, min_coherence=min_coherence, segment_s=seg)
        est, response = lm.estimate, lm.loop
    used = (est.coherence >= min_coherence) & np.isfinite(est.error) & (est.error > 0) & np.isfinite(response)
    used &= np.abs(response) > 0
    if not used.any():
        raise CompdesignError(f"{folder}: no point reaches coherence {min_coherence}: nothing to identify from")
    return Experiment(
        str(folder),
        EXCITATIONS[excitation],
        arch,
        compensator,
        est.freq_hz,
        response,
        est.error,
        est.coherence,
        used,
        est.nodes_hz,
    )


def model_response(
    problem: Problem, space: ParameterSpace, values: np.ndarray, exp: Experiment, freq_hz: np.ndarray | None = None
) -> np.ndarray:
    """The exact discrete-loop response of ``exp``'s kind for B parameter sets ``values`` (B, d): (B, F).

    At ``exp``'s fitted points (``freq_hz`` None) it is the model as the smoothed estimate sees
    it: the mean of the response at each point's two nodes (``Experiment.nodes_hz``), so that a
    point merging bins over a steep input spectrum is not compared with the response at its
    centre. At given ``freq_hz`` (F,) it is the response there.
    """
    nodes = freq_hz is None and exp.nodes_hz is not None
    if freq_hz is not None:
        f = freq_hz
    elif exp.nodes_hz is not None:
        f = exp.nodes_hz[exp.used].ravel()
    else:
        f = exp.freq_hz[exp.used]
    loop = HapticLoop.from_values(problem, exp.arch, "discrete", space.columns(values))
    omega = np.broadcast_to(2 * np.pi * f, (values.shape[0], f.size))
    gain, zeros, poles = exp.compensator.arrays()
    if exp.kind == "transparency":
        h = loop.transparency_response("impedance", omega, gain, zeros, poles)
    else:
        h = loop.responses(omega, gain, zeros, poles)[1]
    return h.reshape(h.shape[0], -1, 2).mean(axis=2) if nodes else h


class FrfFit:
    """Weighted log-magnitude and phase residuals of every experiment for batches of unit-box points."""

    def __init__(self, problem: Problem, space: ParameterSpace, experiments: list[Experiment]) -> None:
        self.problem, self.space, self.experiments = problem, space, experiments

    def residuals(self, unit: np.ndarray) -> np.ndarray:
        """(B, d) → (B, r): per experiment, the log-magnitude then the phase residuals of its fitted points."""
        values = self.space.values(unit)
        parts = []
        for exp in self.experiments:
            ratio = model_response(self.problem, self.space, values, exp) / exp.response[exp.used]
            eps = exp.error[exp.used]
            with np.errstate(divide="ignore", invalid="ignore"):
                mag = np.log(np.abs(ratio)) / eps
            parts += [np.where(np.isfinite(mag), mag, 1e3), np.angle(ratio) / eps]
        return np.concatenate(parts, axis=1)

    def fun(self, u: np.ndarray) -> np.ndarray:
        return self.residuals(u[None])[0]

    def jac(self, u: np.ndarray, step: float = 1e-6) -> np.ndarray:
        """Forward differences, all d perturbations in one batch (inward at the box edge): (r, d)."""
        sign = np.where(u < 1 - step, 1.0, -1.0)
        r = self.residuals(np.vstack([u, u + np.diag(step * sign)]))
        return ((r[1:] - r[0]) / (step * sign[:, None])).T


@dataclass(frozen=True)
class IdentificationResult:
    """Identified values with their uncertainty and the fit's residuals.

    Attributes
    ----------
    problem : the start problem with the identified values
    bounds : key → (low, high) of the fit
    estimate : values, standard errors, 95 % intervals, determination, bound flags
    cost : ½·Σ r² at the optimum
    experiments : the measured responses fitted
    residual_rms : per experiment, rms of the log-magnitude and phase residuals and the residuals
        against frequency (``residual_freq_hz``, ``residual_log_magnitude``, ``residual_phase``) [in units of ε]
    starts : local fits run
    seconds : time of each stage [s]
    """

    problem: object
    bounds: dict
    estimate: Estimate
    cost: float
    experiments: list
    residual_rms: list
    starts: int
    seconds: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        est = self.estimate.to_dict()
        return {
            "parameters": est["parameters"],
            "intervals": est["intervals"],
            "determined": est["determined"],
            "cost": self.cost,
            "bounds": {k: list(v) for k, v in self.bounds.items()},
            "std": est["std"],
            "status": est["status"],
            "on_bound": est["on_bound"],
            "near_bound": est["near_bound"],
            "uncertainty": est,
            "experiments": [{**e.to_dict(), **r} for e, r in zip(self.experiments, self.residual_rms)],
            "starts": self.starts,
            "seconds": self.seconds,
        }


def identify(
    problem: Problem,
    folders: Iterable[str | Path],
    keys: Iterable[str],
    bounds: dict | None = None,
    min_coherence: float = MIN_COHERENCE,
    starts: int = STARTS,
    seed: int = 0,
    segment_s: float | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> IdentificationResult:
    """Fit ``keys`` of ``problem`` to the responses measured in ``folders``.

    Parameters
    ----------
    problem : the start problem (its values start the search; Z_e and the force loop gains are its own)
    folders : log folders (:func:`read_experiment`)
    keys : free parameters, any sweepable key; bounds from ``bounds``, ``[calibration.bounds]`` or, for
        ``human.*``, the ``literature`` range (:func:`~compdesign.studies.calibrate.free_parameters`)
    min_coherence : γ² of a fitted point
    starts : local fits: the start problem's values and the best distinct screening points
    seed : seed of the screening
    segment_s : Welch segment [s] (default: the estimators')
    """
    if not keys:
        raise ProblemError("--free: give the parameters to identify")
    if starts < 1:
        raise ProblemError(f"--starts {starts}: need at least one start")
    t0 = time.perf_counter()
    space = free_parameters(problem, keys, bounds)
    experiments = [read_experiment(f, problem.Ze, min_coherence, segment_s, problem.Be) for f in folders]
    return fit_experiments(
        problem, space, experiments, starts, seed, progress, {"read_and_estimate": time.perf_counter() - t0}
    )


def fit_experiments(
    problem: Problem,
    space: ParameterSpace,
    experiments: list[Experiment],
    starts: int = STARTS,
    seed: int = 0,
    progress: Callable[[str, int, int], None] | None = None,
    seconds: dict | None = None,
) -> IdentificationResult:
    """The fit of :func:`identify` on measured responses already estimated."""
    from scipy.optimize import least_squares
    from scipy.stats import qmc

    fit = FrfFit(problem, space, experiments)
    t1 = time.perf_counter()
    unit = qmc.Sobol(space.dim, scramble=True, seed=np.random.default_rng(seed)).random(SCREEN_SAMPLES)
    cost = 0.5 * np.sum(fit.residuals(unit) ** 2, axis=1)
    pts = [space.unit(current_values(problem, space.keys)), *distinct_best(unit, cost, starts - 1)]
    t2 = time.perf_counter()
    best = None
    for i, u0 in enumerate(pts):
        res = least_squares(fit.fun, u0, jac=fit.jac, bounds=(0.0, 1.0), method="trf", x_scale="jac", max_nfev=MAX_NFEV)
        if best is None or res.cost < best.cost:
            best = res
        if progress:
            progress("fit", i + 1, len(pts))
    t3 = time.perf_counter()
    assert best is not None
    x = best.x
    r = fit.fun(x)
    est = estimate(space, x, jacobian(fit.residuals, x, step=1e-5), r)
    rms, start = [], 0
    for exp in experiments:
        n = int(exp.used.sum())
        mag, ph = r[start : start + n], r[start + n : start + 2 * n]
        rms.append(
            {
                "rms_log_magnitude": float(np.sqrt(np.mean(mag**2))),
                "rms_phase": float(np.sqrt(np.mean(ph**2))),
                "residual_freq_hz": exp.freq_hz[exp.used].tolist(),
                "residual_log_magnitude": mag.tolist(),
                "residual_phase": ph.tolist(),
            }
        )
        start += 2 * n
    identified = with_values(problem, space.keys, est.values)
    seconds = {
        **{k: round(v, 4) for k, v in (seconds or {}).items()},
        "screen": round(t2 - t1, 4),
        "fit": round(t3 - t2, 4),
        "uncertainty": round(time.perf_counter() - t3, 4),
    }
    bounds = {k: (float(lo), float(hi)) for k, lo, hi in zip(space.keys, space.low, space.high)}
    return IdentificationResult(identified, bounds, est, float(best.cost), experiments, rms, len(pts), seconds)


# --------------------------------------------------------------------------- outputs
def _with_comment(note: str, m: re.Match) -> str:
    return f"{m.group(1)}   # {note}"


def problem_text(start_text: str, result: IdentificationResult, folders: Iterable[str | Path]) -> str:
    """The start problem file with the identified values, their provenance as line comments, and the
    confidence region (``[calibration.region]``) of the fit."""
    from compdesign.studies.calibrate import format_value, region_text, replace_region

    est = result.estimate
    text = update_problem_text(start_text, dict(zip(est.keys, est.values)))
    where = ", ".join(Path(f).name for f in folders)
    for j, key in enumerate(est.keys):
        table, name = key.split(".")
        note = f"identified from {where}: 95 % [{est.low[j]:.4g}, {est.high[j]:.4g}], {est.status[j]}" + (
            f" ({est.bound[j]} bound)" if est.bound[j] else ""
        )
        header = re.compile(rf"^\[{re.escape(table)}\][^\n]*$", re.M).search(text)
        assert header is not None  # update_problem_text found or made it
        nxt = re.compile(r"^\[", re.M).search(text, header.end())
        end = nxt.start() if nxt else len(text)
        line = re.compile(rf"^(\s*{re.escape(name)}\s*=\s*[^#\n]*?)(\s*#[^\n]*)?$", re.M)
        body = line.sub(partial(_with_comment, note), text[header.end() : end], count=1)
        text = text[: header.end()] + body + text[end:]
    bounds = result.bounds
    if not re.search(r"^\[calibration\]", text, re.M):
        lines = "\n".join(f'"{k}" = [{format_value(lo)}, {format_value(hi)}]' for k, (lo, hi) in bounds.items())
        text = text.rstrip("\n") + (
            "\n\n[calibration]      # written by `compdesign identify`\n\n"
            f"[calibration.bounds]   # the identification's bounds\n{lines}\n"
        )
    return replace_region(text, region_text(est, bounds, f"written by `compdesign identify` from {where}"))


def markdown(result: IdentificationResult, folders: Iterable[str | Path]) -> str:
    """The identification report: estimates with 95 % intervals, experiments and residuals."""
    est = result.estimate
    lines = [
        "# Identification",
        "",
        f"Fitted by `compdesign identify` to {', '.join(f'`{Path(f).name}`' for f in folders)}: weighted least "
        "squares of the log-magnitude and phase of the exact discrete-loop model, each point weighted by its "
        f"coherence-based standard error; cost {result.cost:.4g}, {result.starts} starts.",
        "",
        "Standard errors and 95 % intervals from the Jacobian at the optimum (variance factor "
        f"{est.s2:.3g}). *Determined*: relative standard error ≤ 2.5 %; *loose*: ≤ 25 %; *undetermined*: wider.",
        "",
        "| parameter | value | std. error | 95 % interval | bounds | status |",
        "|---|---|---|---|---|---|",
    ]
    for j, k in enumerate(est.keys):
        lo, hi = result.bounds[k]
        sd = "∞" if not np.isfinite(est.std[j]) else f"{est.std[j]:.3g}"
        lines.append(
            f"| `{k}` | {est.values[j]:.6g} | {sd} | [{est.low[j]:.4g}, {est.high[j]:.4g}] | [{lo:g}, {hi:g}] | "
            f"{est.status[j]}{f' ({est.bound[j]})' if est.bound[j] else ''} |"
        )
    if est.on_bound:
        lines += ["", "**On a bound:** " + ", ".join(f"`{k}`" for k in est.on_bound) + "."]
    lines += [
        "",
        "| experiment | measures | arch | compensator | fitted points | fitted range [Hz] | rms residual log-magnitude | "
        "rms residual phase |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for exp, r in zip(result.experiments, result.residual_rms):
        d = exp.to_dict()
        lines.append(
            f"| `{Path(exp.folder).name}` | {exp.kind} | {exp.arch} | {exp.compensator.zpk_string()} | "
            f"{d['fitted_points']} of {d['points']} | {d['fitted_hz'][0]:.3g}–{d['fitted_hz'][1]:.3g} | "
            f"{r['rms_log_magnitude']:.3g} ε | {r['rms_phase']:.3g} ε |"
        )
    lines += [
        "",
        "Residuals in units of each point's standard error ε: an rms near 1 is a fit within the noise. "
        "The residuals against frequency are in the JSON and the figure.",
    ]
    return "\n".join(lines) + "\n"


def plot(result: IdentificationResult, start: Problem, path: str | Path) -> Path:
    """Measured against identified (and start) responses per experiment, with the residuals against frequency."""
    from compdesign._util import pyplot, save_figure

    plt = pyplot()
    n = len(result.experiments)
    fig, axes = plt.subplots(
        3, n, figsize=(6 * n, 9), sharex="col", squeeze=False, gridspec_kw={"height_ratios": [3, 2, 1.6]}
    )
    est = result.estimate
    space = ParameterSpace(
        est.keys, np.array([result.bounds[k][0] for k in est.keys]), np.array([result.bounds[k][1] for k in est.keys])
    )
    for c, (exp, res) in enumerate(zip(result.experiments, result.residual_rms)):
        f, used = exp.freq_hz, exp.used
        ident = model_response(start, space, est.values[None], exp, f)[0]
        first = model_response(start, space, current_values(start, est.keys)[None], exp, f)[0]
        name = "Z_t/Z_e" if exp.kind == "transparency" else "L"
        ax = axes[:, c]
        meas_db = 20 * np.log10(np.abs(exp.response))
        band = 20 / np.log(10) * 1.959963984540054 * np.where(used, exp.error, np.nan)
        ax[0].fill_between(f, meas_db - band, meas_db + band, color="C0", alpha=0.25, lw=0, label="95 % bounds")
        ax[0].semilogx(f, np.where(used, meas_db, np.nan), "C0.", ms=3, label=f"measured {name}")
        ax[0].semilogx(f, 20 * np.log10(np.abs(ident)), "C3", lw=1.3, label="identified")
        ax[0].semilogx(f, 20 * np.log10(np.abs(first)), "k--", lw=0.8, label="start")
        ax[0].set_ylabel("magnitude [dB]")
        ax[0].set_title(f"{Path(exp.folder).name}: {exp.kind} ({exp.arch})", fontsize=10)
        ax[0].legend(fontsize=8)
        ax[1].semilogx(f, np.where(used, np.degrees(np.angle(exp.response)), np.nan), "C0.", ms=3)
        ax[1].semilogx(f, np.degrees(np.angle(ident)), "C3", lw=1.3)
        ax[1].semilogx(f, np.degrees(np.angle(first)), "k--", lw=0.8)
        ax[1].set_ylabel("phase [deg]")
        rf = np.asarray(res["residual_freq_hz"])
        ax[2].semilogx(rf, res["residual_log_magnitude"], "C1.", ms=3, label="ln|H| residual / ε")
        ax[2].semilogx(rf, res["residual_phase"], "C2.", ms=3, label="phase residual / ε")
        ax[2].axhline(0, color="k", lw=0.6)
        ax[2].set_ylabel("residual [ε]")
        ax[2].set_xlabel("frequency [Hz]")
        ax[2].legend(fontsize=8)
        for a in ax:
            a.grid(True, which="both", alpha=0.3)
    return save_figure(fig, path)
