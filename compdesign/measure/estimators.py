"""Estimators that turn logs into transparency, loop responses and margins (thesis chapter III).

* **Transparency** (§III "Transparency measurement"): the transmitted impedance from the
  logged motion x_m and force F_h by Welch's averaged cross-spectra, H1 = S_xF/S_xx
  (``scipy.signal.csd``/``welch``, one Hann window and segment length for every spectrum;
  the spectra are averaged over the trials first and divided afterwards, as the thesis
  averages four trials). F_h is the force of the handle on the finger, so the rendered
  impedance is Z_t = −H1 and the transparency Z_t/Z_e (the *impedance definition*).
  ``thesis`` estimates the thesis's G_transp = C·G_m (eq. 2-13) from a ``loop-noise`` log:
  the force the human receives per unit of the environment force Z_e·x_d commanded at B,
  G_transp = −S_dF/(Z_e·S_dd). On voluntary-motion logs it applies the thesis's own
  procedure, −S_xF/(Z_e·S_xx), which converges to the impedance definition: compared with the
  G_transp model, that shows the gap between the two.
* **Coherence** γ² = |S_xF|²/(S_xx·S_FF) and the random error of H1 (Bendat & Piersol,
  *Random Data*, 4th ed., eqs. 9.90 and 9.91): ε = √(1 − γ²)/(|γ|·√(2·n_d)) for the relative
  error of |H| and the standard deviation of its phase [rad], with n_d the effective number
  of averages (Welch's overlap correction for the Hann window at 50 %). The bounds are
  ±1.96·ε (95 %, normal approximation). Where adjacent bins are merged, ε comes from each
  bin's own noise spectrum S_nn = S_FF − |S_xF|²/S_xx: ε² = mean(S_xx·S_nn)/(2·n_eff·|mean S_xF|²),
  which is the formula above for a single bin. The merged spectra's coherence would also
  count the change of H across the merged bins as noise; at high frequencies, where many
  bins merge, that overstated ε five- to tenfold.
* **Band**: the ±band_db corridor (the thesis's ±3 dB) from the first estimated bin, on
  bins with γ² ≥ ``min_coherence`` only; where the coherence falls below it first, the band
  stops there (``limited_by: coherence``). Its uncertainty is the band of the lower and the
  upper 95 % magnitude bound.
* **Loop** (§III "Stability measurement"): L = −S_dx/S_dd from a ``loop-noise`` log, the
  loop broken at B; the phase is reported unusable where γ² < ``min_coherence``.
* **Margins**: sine experiments at B. Each measures L at one frequency from the steady
  state by a single-bin DFT over whole periods (its least-squares form with a constant and
  a linear trend, which stays exact when a period is not a whole number of samples); the
  gain crossover |L| = 1 and the phase crossover ∠L = −180° are bracketed by a logarithmic
  sweep and refined by the Illinois secant in log-frequency.

Sources: docs/references.md §8 (Welch; Bendat & Piersol; what the motion-to-force ratio
converges to).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compdesign.errors import CompdesignError
from compdesign.measure.logs import LogError, LogSet

if TYPE_CHECKING:
    import numpy.typing as npt

    from compdesign.measure.simulate import DigitalController, Sensors
    from compdesign.model.problem import Problem

#: default minimum coherence γ² of a usable bin
MIN_COHERENCE = 0.9
#: two-sided 95 % normal quantile of the confidence bounds
Z95 = 1.959963984540054
#: default Welch segment [s] (rounded to a power of two of samples)
SEGMENT_S = 16.0
#: default frequency smoothing: output points per decade (bins merged where they are denser)
POINTS_PER_DECADE = 48.0
DEFINITIONS = ("impedance", "thesis")
#: what the estimate is: the thesis's motion-to-force ratio, or the force per injected environment force
ESTIMATORS = ("-S_xF/(Z_e*S_xx), motion to force", "-S_dF/(Z_e*S_dd), injection at B")
SCHEMA_VERSION = 1


# --------------------------------------------------------------------------- spectra
@dataclass(frozen=True)
class FrequencyResponseEstimate:
    """H1 = S_xy/S_xx averaged over trials, with coherence and its random error.

    Attributes
    ----------
    freq_hz : (F,) bins, DC excluded [Hz]
    h : (F,) complex, the estimate (y per unit x)
    coherence : (F,) γ² [-]
    error : (F,) ε, relative error of |H| and phase standard deviation [rad] (Bendat & Piersol)
    averages : effective number of Welch averages n_d (overlap-corrected)
    segments : Welch segments over all trials
    nperseg : segment length [samples]
    bins : (F,) Welch bins merged into each point (log-frequency smoothing)
    effective_averages : (F,) n_d of each point, merged bins included
    resolution_hz : the Welch bin spacing fs/nperseg [Hz]; the first point is its second bin
    nodes_hz : (F, 2) the S_xx-weighted mean ± standard deviation of the merged bins' frequencies
        [Hz]: a merged point estimates Σ H(f_k)·S_xx(f_k) / Σ S_xx(f_k), not H at its mean
        frequency, and the average of H over these two nodes matches that to third order
        (``None``: the estimate's own frequencies)
    """

    freq_hz: np.ndarray
    h: np.ndarray
    coherence: np.ndarray
    error: np.ndarray
    averages: float
    segments: int
    nperseg: int
    bins: np.ndarray
    effective_averages: np.ndarray
    resolution_hz: float = 0.0
    nodes_hz: np.ndarray | None = None


def segment_length(seconds: float, T: float) -> int:
    """Samples of a Welch segment: the power of two nearest ``seconds``/T."""
    if not (math.isfinite(seconds) and seconds > 0):
        raise CompdesignError(f"--segment {seconds}: must be positive [s]")
    return int(2 ** round(math.log2(max(seconds / T, 8))))


def h1(
    logs: LogSet, x_name: str, y_name: str, nperseg: int, points_per_decade: float = POINTS_PER_DECADE
) -> FrequencyResponseEstimate:
    """Welch H1 of column ``y_name`` per ``x_name`` over every trial of ``logs``.

    Each trial gives S_xx, S_yy, S_xy (Hann, 50 % overlap, mean removed per segment); they are
    averaged over trials weighted by their segment counts, then over runs of adjacent bins at
    least 1/``points_per_decade`` decade wide (frequency smoothing: constant relative
    resolution, so that high frequencies, where a bin is narrow, average many bins), then divided.
    """
    from scipy.signal import csd, get_window, welch

    fs = 1.0 / logs.sample_period_s
    noverlap = nperseg // 2
    sxx = syy = sxy = None
    segments = 0
    for trial in logs.trials:
        if trial.samples < nperseg:
            raise LogError(
                f"{trial.source}: {trial.samples} samples, fewer than one Welch segment ({nperseg} samples, "
                f"{nperseg / fs:g} s); use a shorter --segment or longer logs"
            )
        x, y = trial.columns[x_name], trial.columns[y_name]
        k = 1 + (trial.samples - nperseg) // (nperseg - noverlap)
        kw = {"fs": fs, "window": "hann", "nperseg": nperseg, "noverlap": noverlap, "detrend": "constant"}
        f, pxx = welch(x, **kw)
        _, pyy = welch(y, **kw)
        _, pxy = csd(x, y, **kw)
        if sxx is None:
            sxx, syy, sxy = k * pxx, k * pyy, k * pxy
        else:
            sxx, syy, sxy = sxx + k * pxx, syy + k * pyy, sxy + k * pxy
        segments += k
    assert sxx is not None and syy is not None and sxy is not None
    sxx, syy, sxy = sxx / segments, syy / segments, sxy / segments
    # Welch's variance factor for overlapping segments: 1 + 2ρ²(1 − 1/K) per neighbour pair
    w = get_window("hann", nperseg)
    rho = float(np.sum(w[: nperseg - noverlap] * w[noverlap:]) / np.sum(w * w)) if noverlap else 0.0
    per_trial = segments / len(logs.trials)
    averages = segments / (1 + 2 * rho**2 * (1 - 1 / per_trial)) if per_trial > 1 else float(segments)
    # drop DC and the first bin: inside the Hann main lobe around DC, it is biased by the segments' mean removal
    f, sxx, syy, sxy = f[2:], sxx[2:], syy[2:], sxy[2:]
    groups = _log_groups(f, points_per_decade)
    counts = np.diff(groups)
    f_out = np.add.reduceat(f, groups[:-1]) / counts
    weight = np.add.reduceat(sxx, groups[:-1])
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_hz = np.add.reduceat(sxx * f, groups[:-1]) / weight
        var_hz2 = np.maximum(np.add.reduceat(sxx * f**2, groups[:-1]) / weight - mean_hz**2, 0.0)
    mean_hz = np.where(np.isfinite(mean_hz), mean_hz, f_out)
    spread = np.where(np.isfinite(var_hz2), np.sqrt(var_hz2), 0.0)
    nodes = np.stack([mean_hz - spread, mean_hz + spread], axis=1)
    # the noise of each bin, S_nn = S_yy − |S_xy|²/S_xx, before merging: the merged spectra's own
    # coherence also drops where H changes across the merged bins, which is shape, not noise
    with np.errstate(divide="ignore", invalid="ignore"):
        noise = np.where(sxx > 0, np.maximum(syy - np.abs(sxy) ** 2 / sxx, 0.0), np.inf) * sxx
    noise = np.add.reduceat(noise, groups[:-1]) / counts
    sxx, syy, sxy = (np.add.reduceat(v, groups[:-1]) / counts for v in (sxx, syy, sxy))
    n_eff = averages * counts / _bin_variance_factor(w, counts)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = sxy / sxx
        coh = np.clip(np.abs(sxy) ** 2 / (sxx * syy), 0.0, 1.0)
        coh = np.where(np.isfinite(coh), coh, 0.0)
        err = np.sqrt(noise / (2 * n_eff)) / np.abs(sxy)
    err = np.where(np.isfinite(err), err, np.inf)
    return FrequencyResponseEstimate(
        f_out, h, coh, err, float(averages), segments, nperseg, counts, n_eff, fs / nperseg, nodes
    )


def _log_groups(f: np.ndarray, points_per_decade: float) -> np.ndarray:
    """Start indices (and the end) of runs of bins, each at least 1/``points_per_decade`` decade wide.

    A bin narrower than that on its own is merged with its neighbours above; low bins, wider than
    the band, stay single. ``points_per_decade`` 0 keeps every bin.
    """
    if points_per_decade <= 0:
        return np.arange(f.size + 1)
    ratio = 10 ** (1 / points_per_decade)
    starts = [0]
    i = 0
    while i < f.size:
        j = i + 1
        while j < f.size and f[j] < f[i] * ratio:
            j += 1
        starts.append(j)
        i = j
    return np.array(starts)


def _bin_variance_factor(w: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Variance of a sum of q adjacent periodogram bins over q independent ones' (q ≥ 1), for window w.

    Adjacent bins of a windowed DFT of white noise correlate by ρ_d = Σw²e^{−j2πdn/N}/Σw² (Hann:
    −2/3, 1/6, then 0), their powers by |ρ_d|²: Var = q + 2·Σ_d (q − d)|ρ_d|².
    """
    n = w.size
    w2 = w * w
    idx = np.arange(n)
    rho2 = [abs(np.sum(w2 * np.exp(-2j * np.pi * d * idx / n)) / np.sum(w2)) ** 2 for d in range(1, 4)]
    q = counts.astype(float)
    var = q.copy()
    for d, r2 in enumerate(rho2, start=1):
        var += 2 * np.maximum(q - d, 0) * r2
    return var


def bounds_db_deg(h: np.ndarray, err: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """95 % bounds: magnitude low/high [dB] and phase low/high [deg] of an estimate with error ε."""
    mag = np.abs(h)
    with np.errstate(divide="ignore"):
        lo = 20 * np.log10(np.maximum(mag * (1 - Z95 * err), 0.0))
        hi = 20 * np.log10(mag * (1 + Z95 * err))
    dphi = np.degrees(np.minimum(Z95 * err, np.pi))
    ph = np.degrees(np.angle(h))
    return lo, hi, ph - dphi, ph + dphi


# --------------------------------------------------------------------------- band
def corridor_band(freq_hz: np.ndarray, mag_db: np.ndarray, usable: np.ndarray, band_db: float) -> tuple[float, str]:
    """The ±``band_db`` band of a sampled curve, from its first bin, on usable bins only.

    The band runs up to the first exit from the corridor (interpolated linearly in dB against
    log-frequency between the bins on either side) or to the last usable bin before the first
    unusable one. Returns the band [Hz] and what limits it: ``corridor``, ``coherence`` or
    ``range`` (the corridor holds on every bin).
    """
    if freq_hz.size == 0 or not usable[0]:
        return 0.0, "coherence"
    if abs(mag_db[0]) > band_db:
        return 0.0, "corridor"
    for i in range(1, freq_hz.size):
        if not usable[i]:
            return float(freq_hz[i - 1]), "coherence"
        if abs(mag_db[i]) > band_db:
            side = band_db if mag_db[i] > 0 else -band_db
            a, b = mag_db[i - 1], mag_db[i]
            frac = (side - a) / (b - a)
            lf = np.log(freq_hz[i - 1]) + frac * (np.log(freq_hz[i]) - np.log(freq_hz[i - 1]))
            return float(np.exp(lf)), "corridor"
    return float(freq_hz[-1]), "range"


# --------------------------------------------------------------------------- transparency
@dataclass(frozen=True)
class TransparencyMeasurement:
    """The measured transparency of a log folder (JSON: :meth:`to_dict`)."""

    definition: str
    estimate: FrequencyResponseEstimate
    transparency: np.ndarray  #: (F,) complex, Z_t/Z_e or G_transp
    environment_gain: float
    environment_damping: float
    band_hz: float
    band_low_hz: float
    band_high_hz: float
    limited_by: str
    min_coherence: float
    band_db: float
    points_per_decade: float = POINTS_PER_DECADE
    model: dict | None = None
    source: dict = field(default_factory=dict)
    estimator: str = ""

    def to_dict(self) -> dict:
        return {
            "format": "compdesign-transparency",
            "schema_version": SCHEMA_VERSION,
            "definition": self.definition,
            "estimator": self.estimator,
            "band_hz": self.band_hz,
            "band_low_hz": self.band_low_hz,
            "band_high_hz": self.band_high_hz,
            "band_limited_by": self.limited_by,
            "band_db": self.band_db,
            "min_coherence": self.min_coherence,
            "environment_gain_n_per_m": self.environment_gain,
            "environment_damping_n_s_per_m": self.environment_damping,
            **_spectrum_dict(self.estimate, self.transparency, self.points_per_decade),
            "model": self.model,
            "source": self.source,
        }


def _spectrum_dict(est: FrequencyResponseEstimate, resp: np.ndarray, points_per_decade: float) -> dict:
    """The JSON arrays of an estimated response ``resp`` (F,) with its coherence and bounds."""
    lo, hi, plo, phi = bounds_db_deg(resp, est.error)
    return {
        "freq_hz": est.freq_hz.tolist(),
        "mag_db": (20 * np.log10(np.abs(resp))).tolist(),
        "phase_deg": np.degrees(np.angle(resp)).tolist(),
        "real": resp.real.tolist(),
        "imag": resp.imag.tolist(),
        "coherence": est.coherence.tolist(),
        "mag_low_db": lo.tolist(),
        "mag_high_db": hi.tolist(),
        "phase_low_deg": plo.tolist(),
        "phase_high_deg": phi.tolist(),
        "random_error": est.error.tolist(),
        "bins": est.bins.tolist(),
        "effective_averages": est.effective_averages.tolist(),
        "welch": {
            "window": "hann",
            "nperseg": est.nperseg,
            "overlap": 0.5,
            "segments": est.segments,
            "averages": est.averages,
            "resolution_hz": est.resolution_hz,
            "points_per_decade": points_per_decade,
        },
    }


@dataclass(frozen=True)
class ModelContext:
    """The model a measurement is compared with: problem, architecture and compensator (``None``: C = 1)."""

    problem: Any
    arch: str
    compensator: Any = None
    label: str = ""

    def response(self, definition: str, freq_hz: np.ndarray) -> np.ndarray:
        """The transparency of ``definition`` on the exact discrete loop at ``freq_hz`` (F,): (F,) complex.

        ``impedance``: Z_t/Z_e at the sample instants for a continuous sinusoidal voluntary motion
        (:func:`compdesign.analysis.transparency.transparency_response`, docs/transparency.md).
        """
        from compdesign.analysis.transparency import transparency_response

        if definition not in DEFINITIONS:
            raise CompdesignError(f"--transparency {definition}: unknown definition (known: {', '.join(DEFINITIONS)})")
        return transparency_response(self.problem, self.arch, "discrete", definition, freq_hz, self.compensator)

    def band(self, definition: str) -> float:
        """The certified ±band_db band of ``definition`` on the exact discrete loop [Hz]."""
        from compdesign.analysis.evaluation import evaluate

        ev = evaluate(
            self.problem, self.arch, self.compensator, loops=("discrete",), verify=False, transparency=definition
        )
        return float(ev.loops["discrete"].row(0)["band_hz"])

    def loop(self, freq_hz: np.ndarray) -> np.ndarray:
        """L on the exact discrete loop at ``freq_hz`` (F,)."""
        from compdesign.analysis.loops import HapticLoop
        from compdesign.model.compensator import Compensator

        gain, zeros, poles = (self.compensator or Compensator(1.0)).arrays()
        loop = HapticLoop.from_problem(self.problem, self.arch, "discrete")
        return loop.responses(2 * np.pi * np.asarray(freq_hz, float)[None, :], gain, zeros, poles)[1][0]


def measure_transparency(
    logs: LogSet,
    definition: str,
    environment_gain: float,
    environment_damping: float = 0.0,
    band_db: float = 3.0,
    min_coherence: float = MIN_COHERENCE,
    segment_s: float = SEGMENT_S,
    points_per_decade: float = POINTS_PER_DECADE,
    model: ModelContext | None = None,
) -> TransparencyMeasurement:
    """Estimate the transparency of ``definition`` from ``logs``.

    Parameters
    ----------
    logs : a ``human-noise`` folder (impedance) or a ``loop-noise`` folder (thesis)
    definition : ``impedance`` or ``thesis``
    environment_gain, environment_damping : Ze [N/m] and Be [N·s/m] of Z_e(z) = Ze + Be·(1 − z⁻¹)/T,
        which normalises the estimate
    band_db : corridor half-width [dB]
    min_coherence : γ² of a usable point
    segment_s : Welch segment [s]; points_per_decade : frequency smoothing (0: none)
    model : optional; the JSON then holds the model curve of the same definition (exact discrete
        loop), its band and the differences on the coherent points
    """
    if definition not in DEFINITIONS:
        raise CompdesignError(f"--transparency {definition}: unknown definition (known: {', '.join(DEFINITIONS)})")
    _check_settings(min_coherence, points_per_decade)
    injected = max(float(np.max(np.abs(x))) for x in logs.signal("inject"))
    nperseg = segment_length(segment_s, logs.sample_period_s)
    if definition == "impedance":
        if injected > 0:
            raise LogError(
                f"{logs.folder}: the logs inject a signal at B (inject is not 0): the impedance definition "
                "needs the human's voluntary motion as the only excitation (human-noise logs)"
            )
        est, estimator = h1(logs, "x_m_m", "f_h_n", nperseg, points_per_decade), ESTIMATORS[0]
    elif injected > 0:
        est, estimator = h1(logs, "inject", "f_h_n", nperseg, points_per_decade), ESTIMATORS[1]
    else:  # the thesis's own procedure on voluntary-motion logs: it measures the impedance definition
        est, estimator = h1(logs, "x_m_m", "f_h_n", nperseg, points_per_decade), ESTIMATORS[0]
    from compdesign.analysis.loops import environment_response

    z = np.exp(2j * np.pi * est.freq_hz * logs.sample_period_s)
    tr = -est.h / environment_response(environment_gain, environment_damping, z, logs.sample_period_s, True)
    mag_db = 20 * np.log10(np.abs(tr))
    usable = est.coherence >= min_coherence
    band, limited = corridor_band(est.freq_hz, mag_db, usable, band_db)
    lo, hi, _, _ = bounds_db_deg(tr, est.error)
    bands = [
        band,
        corridor_band(est.freq_hz, lo, usable, band_db)[0],
        corridor_band(est.freq_hz, hi, usable, band_db)[0],
    ]
    model_out = None
    if model is not None:
        ref = model.response(definition, est.freq_hz)
        model_band_hz = model.band(definition)
        ref_db = 20 * np.log10(np.abs(ref))
        d_db = mag_db - ref_db
        d_deg = np.degrees(np.angle(tr / ref))
        model_out = {
            "loop": "discrete",
            "definition": definition,
            "compensator": model.label,
            "band_hz": model_band_hz,
            "mag_db": ref_db.tolist(),
            "phase_deg": np.degrees(np.angle(ref)).tolist(),
            "coherent_points": int(usable.sum()),
            "max_abs_error_db": float(np.max(np.abs(d_db[usable]))) if usable.any() else None,
            "max_abs_error_deg": float(np.max(np.abs(d_deg[usable]))) if usable.any() else None,
            "band_rel_error": (band - model_band_hz) / model_band_hz if model_band_hz > 0 else None,
        }
    return TransparencyMeasurement(
        definition,
        est,
        tr,
        environment_gain,
        environment_damping,
        band,
        min(bands),
        max(bands),
        limited,
        min_coherence,
        band_db,
        points_per_decade,
        model_out,
        _source(logs),
        estimator,
    )


def _check_settings(min_coherence: float, points_per_decade: float) -> None:
    if not 0 < min_coherence < 1:
        raise CompdesignError(f"--min-coherence {min_coherence}: must be in (0, 1)")
    if not (math.isfinite(points_per_decade) and points_per_decade >= 0):
        raise CompdesignError(f"--points-per-decade {points_per_decade}: must be 0 (no smoothing) or positive")


def _source(logs: LogSet) -> dict:
    """Where a measurement's logs came from, for its JSON."""
    meta = logs.meta
    sim = None
    if meta is not None:
        sim = {k: meta.get(k) for k in ("axis", "arch", "compensator", "excitation", "sensors", "seed")}
        sim["problem_hash"] = (meta.get("problem") or {}).get("hash")
    return {
        "folder": Path(logs.folder).name,
        "files": [Path(t.source).name for t in logs.trials],
        "trials": len(logs.trials),
        "sample_period_s": logs.sample_period_s,
        "samples": [t.samples for t in logs.trials],
        "simulation": sim,
    }


# --------------------------------------------------------------------------- loop
@dataclass(frozen=True)
class LoopMeasurement:
    """The loop FRF L = −S_dx/S_dd of a ``loop-noise`` folder (JSON: :meth:`to_dict`)."""

    estimate: FrequencyResponseEstimate
    loop: np.ndarray
    min_coherence: float
    points_per_decade: float = POINTS_PER_DECADE
    model: np.ndarray | None = None
    source: dict = field(default_factory=dict)

    def unusable_ranges(self) -> list[list[float]]:
        """[f_low, f_high] [Hz] of each run of bins whose coherence is below the minimum."""
        bad = self.estimate.coherence < self.min_coherence
        f = self.estimate.freq_hz
        out, start = [], None
        for i, b in enumerate(bad):
            if b and start is None:
                start = i
            if not b and start is not None:
                out.append([float(f[start]), float(f[i - 1])])
                start = None
        if start is not None:
            out.append([float(f[start]), float(f[-1])])
        return out

    def to_dict(self) -> dict:
        est = self.estimate
        usable = est.coherence >= self.min_coherence
        worst = float(np.degrees(np.max(np.minimum(Z95 * est.error[~usable], np.pi)))) if (~usable).any() else None
        model = None
        if self.model is not None:
            model = {
                "loop": "discrete",
                "mag_db": (20 * np.log10(np.abs(self.model))).tolist(),
                "phase_deg": np.degrees(np.angle(self.model)).tolist(),
            }
        return {
            "format": "compdesign-loop",
            "schema_version": SCHEMA_VERSION,
            **_spectrum_dict(est, self.loop, self.points_per_decade),
            "phase_usable": usable.tolist(),
            "min_coherence": self.min_coherence,
            "unusable_hz": self.unusable_ranges(),
            "worst_phase_bound_deg": worst,
            "model": model,
            "source": self.source,
        }


def measure_loop(
    logs: LogSet,
    min_coherence: float = MIN_COHERENCE,
    segment_s: float = SEGMENT_S,
    points_per_decade: float = POINTS_PER_DECADE,
    model: ModelContext | None = None,
) -> LoopMeasurement:
    """L = −S_dx/S_dd with d the signal injected at B and x the sensed x_m (the loop broken at B)."""
    _check_settings(min_coherence, points_per_decade)
    if max(float(np.max(np.abs(x))) for x in logs.signal("inject")) == 0:
        raise LogError(f"{logs.folder}: nothing is injected at B (inject = 0): the loop needs loop-noise logs")
    est = h1(logs, "inject", "x_m_m", segment_length(segment_s, logs.sample_period_s), points_per_decade)
    return LoopMeasurement(
        est, -est.h, min_coherence, points_per_decade, None if model is None else model.loop(est.freq_hz), _source(logs)
    )


# --------------------------------------------------------------------------- margins
#: a sine experiment settles for max(SETTLE_S, SETTLE_PERIODS periods), then measures over
#: max(WINDOW_S, WINDOW_PERIODS periods)
SETTLE_S, SETTLE_PERIODS = 3.0, 5
WINDOW_S, WINDOW_PERIODS = 4.0, 20
SWEEP_POINTS = 8
MAX_REFINE = 6


def sine_phasor(t: np.ndarray, x: np.ndarray, freq_hz: float, start_s: float) -> complex:
    """The phasor X of x(t) ≈ Re(X·e^{j2πft}) over the whole periods after ``start_s``.

    A single-bin DFT in its least-squares form: cos, sin, a constant and a linear trend fitted
    over the largest whole number of periods that ends at the last sample.
    """
    T = (t[-1] - t[0]) / (t.size - 1)
    n_avail = int(np.sum(t >= start_s))
    periods = math.floor(n_avail * T * freq_hz)
    if periods < 1:
        raise CompdesignError(f"sine experiment at {freq_hz:g} Hz: less than one period after settling")
    m = int(round(periods / (freq_hz * T)))
    tt, xx = t[-m:], x[-m:]
    w = 2 * np.pi * freq_hz
    tc = tt - tt.mean()
    basis = np.stack([np.cos(w * tt), np.sin(w * tt), np.ones_like(tt), tc], axis=1)
    coef = np.linalg.lstsq(basis, xx, rcond=None)[0]
    return complex(coef[0], -coef[1])


@dataclass(frozen=True)
class MarginMeasurement:
    """Margins measured by sine experiments at B (JSON: :meth:`to_dict`).

    gm_db : −20·log10|L| at the phase crossover [dB]; gm_hz its frequency; ``None`` if none found
    pm_deg : 180° + ∠L at the gain crossover [deg]; pm_hz its frequency
    experiments : distinct sine experiments run; per margin in ``experiments_gm``/``experiments_pm``
    history : every experiment: freq_hz, mag_db, phase_deg, and what it was for
    """

    gm_db: float | None
    gm_hz: float | None
    pm_deg: float | None
    pm_hz: float | None
    experiments: int
    experiments_gm: int
    experiments_pm: int
    history: tuple[dict, ...]
    settings: dict

    def to_dict(self) -> dict:
        return {
            "gm_db": self.gm_db,
            "gm_hz": self.gm_hz,
            "pm_deg": self.pm_deg,
            "pm_hz": self.pm_hz,
            "experiments": self.experiments,
            "experiments_gm": self.experiments_gm,
            "experiments_pm": self.experiments_pm,
            "history": list(self.history),
            "settings": self.settings,
        }


def measure_margins(
    problem: Problem,
    arch: str,
    controller: DigitalController,
    sensors: Sensors,
    seed: int = 0,
    amplitude: float = 0.005,
    f_lo_hz: float = 0.3,
    f_hi_hz: float | None = None,
    sweep_points: int = SWEEP_POINTS,
    max_refine: int = MAX_REFINE,
    tol_db: float = 0.01,
    tol_deg: float = 0.02,
    motion_m: float = 0.0,
    progress: Callable[[int], None] | None = None,
) -> MarginMeasurement:
    """GM and PM from sine experiments at B on the simulated loop (:func:`~compdesign.measure.simulate.simulate`).

    A logarithmic sweep of ``sweep_points`` experiments (run together, one trial each) from
    ``f_lo_hz`` to ``f_hi_hz`` (default 0.3/T) brackets the crossings; the gain crossover with the
    smallest PM and the phase crossover with the smallest |GM| are then refined together, one pair
    of experiments per iteration, by the Illinois secant on log f until |20·log10|L|| < ``tol_db``
    (PM) or |∠L + 180°| < ``tol_deg`` (GM), at most ``max_refine`` experiments each.
    """
    from compdesign.measure.simulate import parse_excitation, simulate

    T = problem.T
    f_hi_hz = 0.3 / T if f_hi_hz is None else f_hi_hz
    if not 0 < f_lo_hz < f_hi_hz < 0.5 / T:
        raise CompdesignError(
            f"margin sweep {f_lo_hz:g}–{f_hi_hz:g} Hz: need 0 < low < high < Nyquist ({0.5 / T:g} Hz)"
        )
    exc = parse_excitation(f"sine:{f_lo_hz}", amplitude=amplitude, motion_m=motion_m)
    history: list[dict] = []
    counter = [0]

    def experiments(freqs: list[float], purpose: list[str]) -> np.ndarray:
        freqs_a = np.asarray(freqs, float)
        settle = np.maximum(SETTLE_S, SETTLE_PERIODS / freqs_a)
        duration = float(np.max(settle + np.maximum(WINDOW_S, WINDOW_PERIODS / freqs_a)))
        sim = simulate(
            problem, arch, controller, exc, sensors, duration, len(freqs), seed + counter[0], freq_hz=freqs_a
        )
        counter[0] += len(freqs)
        out = np.empty(len(freqs), complex)
        for i, f in enumerate(freqs_a):
            d = sine_phasor(sim.t_s, sim.signals["inject"][i], f, settle[i])
            x = sine_phasor(sim.t_s, sim.signals["x_m_m"][i], f, settle[i])
            out[i] = -x / d
            history.append(
                {
                    "freq_hz": float(f),
                    "mag_db": _db(out[i]),
                    "phase_deg": float(np.degrees(np.angle(out[i]))),
                    "for": purpose[i],
                }
            )
        if progress is not None:
            progress(len(history))
        return out

    f_sweep = list(np.geomspace(f_lo_hz, f_hi_hz, sweep_points))
    l_sweep = experiments(f_sweep, ["sweep"] * sweep_points)
    # a response below the sensor's resolution (exactly 0) has no phase: such points bracket nothing
    valid = np.flatnonzero(np.abs(l_sweep) > 0)
    f_ok = [f_sweep[i] for i in valid]
    mag = np.array([_db(v) for v in l_sweep[valid]])
    phase = np.degrees(np.unwrap(np.angle(l_sweep[valid])))
    pm_candidates, gm_candidates = _crossings(f_ok, mag, phase)
    tasks = {}
    if pm_candidates:
        _, i, _ = min(pm_candidates)
        tasks["pm"] = _Illinois(f_ok[i], f_ok[i + 1], mag[i], mag[i + 1], tol_db)
    if gm_candidates:
        _, i, _, shift = min(gm_candidates)
        tasks["gm"] = _Illinois(f_ok[i], f_ok[i + 1], phase[i] + 180 - shift, phase[i + 1] + 180 - shift, tol_deg)
        tasks["gm"].shift = shift
    for _ in range(max_refine):
        active = [k for k, task in tasks.items() if not task.done]
        if not active:
            break
        freqs = [tasks[k].next_point() for k in active]
        values = experiments(freqs, [f"refine {k}" for k in active])
        for key, f, val in zip(active, freqs, values):
            task = tasks[key]
            if key == "pm":
                task.update(f, _db(val))
            else:
                # the phase near the bracket, unwrapped against the bracket's ends
                ph = np.degrees(np.angle(val)) + 180 - task.shift
                ph = ph - 360 * round((ph - 0.5 * (task.fa + task.fb)) / 360)
                task.update(f, ph)
            task.points.append((abs(task.fb), f, complex(val)))
    pm_deg = pm_hz = gm_db = gm_hz = None
    if "pm" in tasks:
        f, val = tasks["pm"].best(f_sweep, l_sweep)
        pm_deg, pm_hz = _wrap180(180 + float(np.degrees(np.angle(val)))), f
    if "gm" in tasks:
        f, val = tasks["gm"].best(f_sweep, l_sweep)
        gm_db, gm_hz = -_db(val), f
    n_pm = sweep_points + tasks["pm"].count if "pm" in tasks else sweep_points
    n_gm = sweep_points + tasks["gm"].count if "gm" in tasks else sweep_points
    settings = {
        "amplitude_m": amplitude,
        "sweep_hz": [float(f) for f in f_sweep],
        "tol_db": tol_db,
        "tol_deg": tol_deg,
        "settle": {"min_s": SETTLE_S, "min_periods": SETTLE_PERIODS},
        "window": {"min_s": WINDOW_S, "min_periods": WINDOW_PERIODS},
        "seed": seed,
        "motion_m": motion_m,
    }
    return MarginMeasurement(gm_db, gm_hz, pm_deg, pm_hz, len(history), n_gm, n_pm, tuple(history), settings)


def _crossings(freq_hz: npt.ArrayLike, mag_db: np.ndarray, phase_deg: np.ndarray) -> tuple[list, list]:
    """Gain and phase crossovers between sampled points of L, interpolated linearly in log f.

    ``phase_deg`` is unwrapped along the points. Returns ``pm`` candidates (PM [deg], i, f [Hz])
    for every sign change of 20·log10|L|, and ``gm`` candidates (|GM| [dB], i, (GM [dB], f [Hz]),
    shift [deg]) for every crossing of ∠L through −180° + k·360°; i indexes the bracket's left point.
    """
    lf = np.log(np.asarray(freq_hz, float))

    def brackets(values: np.ndarray) -> list[int]:
        return [
            i
            for i in range(len(values) - 1)
            if values[i] * values[i + 1] < 0 or (values[i] == 0 and values[i + 1] != 0)
        ]

    pm = []
    for i in brackets(mag_db):
        frac = mag_db[i] / (mag_db[i] - mag_db[i + 1])
        ph = phase_deg[i] + frac * (phase_deg[i + 1] - phase_deg[i])
        pm.append((_wrap180(180 + ph), i, float(np.exp(lf[i] + frac * (lf[i + 1] - lf[i])))))
    gm = []
    for k in range(-4, 5):
        shifted = phase_deg + 180 - 360 * k
        for i in brackets(shifted):
            frac = shifted[i] / (shifted[i] - shifted[i + 1])
            g = -(mag_db[i] + frac * (mag_db[i + 1] - mag_db[i]))
            gm.append((abs(g), i, (float(g), float(np.exp(lf[i] + frac * (lf[i + 1] - lf[i])))), 360 * k))
    return pm, gm


def sine_frequency(t: np.ndarray, x: np.ndarray) -> float:
    """The frequency [Hz] of the sinusoid in ``x``: the Hann-windowed spectrum's peak, refined by a
    parabola through the log-magnitudes of the peak bin and its neighbours."""
    n = x.size
    T = (t[-1] - t[0]) / (n - 1)
    spec = np.abs(np.fft.rfft((x - x.mean()) * np.hanning(n)))
    k = int(np.argmax(spec[1:-1])) + 1
    a, b, c = np.log(spec[k - 1 : k + 2] + 1e-300)
    shift = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c != 0 else 0.0
    return float((k + shift) / (n * T))


def margins_from_logs(logsets: list) -> MarginMeasurement:
    """GM and PM from sine-experiment logs (a device's, or ``simulate --excitation sine:F``).

    Each trial is one experiment: L = −X_m/X_d at its frequency (``simulation.json``'s, or the
    injected signal's spectral peak), from the second half of the log (the steady state) by
    :func:`sine_phasor`. The crossovers are interpolated between the experiments, linearly in
    log f; the worst of each is reported.
    """
    points = []
    for logs in logsets:
        exc = (logs.meta or {}).get("excitation") or {}
        per_trial = exc.get("freq_hz_per_trial")
        for i, trial in enumerate(logs.trials):
            t, d, x = trial.columns["t_s"], trial.columns["inject"], trial.columns["x_m_m"]
            if not np.any(d != 0):
                raise LogError(f"{trial.source}: nothing is injected at B (inject = 0): not a sine experiment")
            if per_trial:
                f = float(per_trial[i])
            elif exc.get("kind") == "sine" and exc.get("freq_hz"):
                f = float(exc["freq_hz"])
            else:
                f = sine_frequency(t, d)
            start = t[0] + 0.5 * (t[-1] - t[0])
            val = -sine_phasor(t, x, f, start) / sine_phasor(t, d, f, start)
            points.append((f, val, Path(trial.source).name))
    if not points:
        raise LogError("no sine-experiment logs")
    points.sort(key=lambda p: p[0])
    freqs = [p[0] for p in points]
    vals = np.array([p[1] for p in points])
    mag = np.array([_db(v) for v in vals])
    ok = np.abs(vals) > 0  # below the sensor's resolution: no phase
    phase = np.degrees(np.unwrap(np.angle(vals[ok])))
    pm_c, gm_c = _crossings([f for f, good in zip(freqs, ok) if good], mag[ok], phase)
    pm_deg = pm_hz = gm_db = gm_hz = None
    if pm_c:
        pm_deg, _, pm_hz = min(pm_c)
    if gm_c:
        _, _, (gm_db, gm_hz), _ = min(gm_c)
    history = tuple(
        {"freq_hz": f, "mag_db": m, "phase_deg": float(np.degrees(np.angle(v))), "for": f"log {name}"}
        for (f, v, name), m in zip(points, mag)
    )
    n = len(points)
    return MarginMeasurement(
        gm_db, gm_hz, pm_deg, pm_hz, n, n, n, history, {"source": "logs", "interpolation": "log f"}
    )


def _db(value: complex) -> float:
    """20·log10|value| [dB], floored at −400 dB: a response below the sensor's resolution reads as exactly 0."""
    return float(20 * np.log10(max(abs(value), 1e-20)))


def _wrap180(deg: float) -> float:
    """An angle wrapped to (−180°, 180°]."""
    out = (deg + 180.0) % 360.0 - 180.0
    return 180.0 if out == -180.0 else float(out)


class _Illinois:
    """Illinois (modified regula falsi) on h(log f) = 0 inside a bracket, one point at a time."""

    def __init__(self, f_a: float, f_b: float, h_a: float, h_b: float, tol: float):
        self.a, self.b = math.log(f_a), math.log(f_b)
        self.fa, self.fb = float(h_a), float(h_b)
        self.tol = tol
        self.count = 0
        self.done = False
        self.shift = 0
        self.points: list[tuple[float, float, complex]] = []  # |h|, f, L of every refinement

    def next_point(self) -> float:
        if self.fb == self.fa:  # no slope to follow: bisect
            return math.exp(0.5 * (self.a + self.b))
        x = self.b - self.fb * (self.b - self.a) / (self.fb - self.fa)
        return math.exp(min(max(x, min(self.a, self.b)), max(self.a, self.b)))

    def update(self, f: float, h: float) -> None:
        self.count += 1
        x = math.log(f)
        if abs(h) < self.tol:
            self.done = True
        if h * self.fb < 0:
            self.a, self.fa = self.b, self.fb
        else:
            self.fa *= 0.5
        self.b, self.fb = x, h

    def best(self, f_sweep: list[float], l_sweep: np.ndarray) -> tuple[float, complex]:
        """The refined experiment nearest the crossing, or the nearest sweep point when none was run."""
        if self.points:
            _, f, val = min(self.points)
            return f, val
        i = int(np.argmin(np.abs(np.log(np.asarray(f_sweep)) - self.b)))
        return float(f_sweep[i]), complex(l_sweep[i])
