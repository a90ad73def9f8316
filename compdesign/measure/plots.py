"""Figures of the measurements: estimate with its 95 % bounds, the model curve, and the coherence."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from compdesign._util import pyplot, save_figure


def _panels(title: str) -> tuple[Any, Any]:
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.4]})
    fig.suptitle(title, fontsize=11)
    return fig, axes


def _estimate(axes: Any, d: dict, usable: np.ndarray, label: str) -> None:
    f = np.asarray(d["freq_hz"])
    mag, ph = np.asarray(d["mag_db"], float), np.asarray(d["phase_deg"], float)
    lo = np.asarray([np.nan if v is None else v for v in d["mag_low_db"]], float)
    hi = np.asarray([np.nan if v is None else v for v in d["mag_high_db"]], float)
    axes[0].fill_between(f, lo, hi, color="C0", alpha=0.25, lw=0, label="95 % bounds")
    axes[0].semilogx(f, np.where(usable, mag, np.nan), "C0", lw=1.2, label=label)
    axes[0].semilogx(f, np.where(usable, np.nan, mag), "C0", lw=0.6, alpha=0.4, label=f"{label}, coherence too low")
    axes[1].fill_between(f, d["phase_low_deg"], d["phase_high_deg"], color="C0", alpha=0.25, lw=0)
    axes[1].semilogx(f, np.where(usable, ph, np.nan), "C0", lw=1.2)
    axes[1].semilogx(f, np.where(usable, np.nan, ph), "C0", lw=0.6, alpha=0.4)
    axes[2].semilogx(f, d["coherence"], "C2", lw=1.0)
    axes[2].axhline(d["min_coherence"], color="k", ls="--", lw=0.8, label=f"γ² = {d['min_coherence']:g}")
    axes[2].set_ylim(0, 1.05)
    axes[2].set_ylabel("coherence γ²")
    axes[2].set_xlabel("frequency [Hz]")
    axes[2].legend(loc="lower left", fontsize=8)
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)


def plot_transparency(d: dict, path: str | Path) -> Path:
    """The transparency estimate of :meth:`TransparencyMeasurement.to_dict` ``d`` with its band."""
    usable = np.asarray(d["coherence"]) >= d["min_coherence"]
    name = "Z_t/Z_e (impedance definition)" if d["definition"] == "impedance" else "G_transp (thesis definition)"
    fig, axes = _panels(
        f"measured transparency {name}: band {d['band_hz']:.3g} Hz [{d['band_low_hz']:.3g}, {d['band_high_hz']:.3g}]"
    )
    _estimate(axes, d, usable, "estimate")
    f = np.asarray(d["freq_hz"])
    model = d.get("model")
    if model is not None:
        axes[0].semilogx(
            f, model["mag_db"], "C3--", lw=1.0, label=f"model, exact discrete loop (band {model['band_hz']:.3g} Hz)"
        )
        axes[1].semilogx(f, model["phase_deg"], "C3--", lw=1.0)
    for side in (1, -1):
        axes[0].axhline(side * d["band_db"], color="k", lw=0.6, ls=":")
    axes[0].axvline(d["band_hz"], color="C1", lw=1.0, label="band")
    axes[0].axvspan(d["band_low_hz"], d["band_high_hz"], color="C1", alpha=0.2)
    axes[0].set_ylabel("magnitude [dB]")
    axes[1].set_ylabel("phase [deg]")
    axes[0].legend(loc="lower left", fontsize=8)
    return save_figure(fig, path)


def plot_loop(d: dict, path: str | Path) -> Path:
    """The loop estimate of :meth:`LoopMeasurement.to_dict` ``d``: where its phase is unusable, and why."""
    usable = np.asarray(d["phase_usable"], bool)
    fig, axes = _panels("measured loop L = -S_dx/S_dd (loop broken at B): phase unusable where the coherence is low")
    _estimate(axes, d, usable, "estimate")
    f = np.asarray(d["freq_hz"])
    model = d.get("model")
    if model is not None:
        axes[0].semilogx(f, model["mag_db"], "C3--", lw=1.0, label="model, exact discrete loop")
        axes[1].semilogx(f, model["phase_deg"], "C3--", lw=1.0)
    for lo, hi in d["unusable_hz"]:
        for ax in axes:
            ax.axvspan(lo, hi, color="0.5", alpha=0.15, lw=0)
    axes[0].axhline(0, color="k", lw=0.6, ls=":")
    axes[1].axhline(-180, color="k", lw=0.6, ls=":")
    axes[0].set_ylabel("|L| [dB]")
    axes[1].set_ylabel("∠L [deg]")
    axes[0].legend(loc="lower left", fontsize=8)
    return save_figure(fig, path)
