"""Figures (matplotlib, imported lazily with the Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .compensator import Compensator
from .loops import HapticLoop
from .report import write_atomic

#: frequency axis of every Bode plot [Hz]
PLOT_HZ = np.logspace(-2, np.log10(499.0), 1200)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def responses(problem, arch: str, comp: Compensator | None, kind: str = "discrete", freq_hz=PLOT_HZ):
    """G_transp and L of one compensator on ``freq_hz`` (F,) [Hz]: two (F,) complex arrays."""
    comp = comp or Compensator(1.0)
    loop = HapticLoop.from_problem(problem, arch, kind)
    gt, lo = loop.responses(2 * np.pi * freq_hz[None], *comp.arrays())
    return gt[0], lo[0]


def save(fig, path: str | Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    _pyplot().close(fig)
    return write_atomic(path, buf.getvalue())


def plot_seed_cases(problem, rows: list[dict], path: str | Path) -> Path:
    """The seed's Figure 2-25/2-26 redrawn: transparency of cases A–D with the ±3 dB corridor."""
    plt = _pyplot()
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for r in rows:
        comp = Compensator(**r["compensator"]) if r["compensator"] else None
        gt, _ = responses(problem, r["arch"], comp, "discrete")
        label = f"{r['case']}: {r['description']} (band {r['ours']['discrete_band_hz']:.2f} Hz)"
        line, = ax_m.semilogx(PLOT_HZ, 20 * np.log10(np.abs(gt)), label=label)
        ax_m.axvline(r["ours"]["discrete_band_hz"], color=line.get_color(), ls=":", lw=1)
        ax_p.semilogx(PLOT_HZ, np.degrees(np.unwrap(np.angle(gt))), color=line.get_color())
    ax_m.axhspan(-problem.band_db, problem.band_db, color="0.9", zorder=0, label=f"±{problem.band_db:g} dB corridor")
    ax_m.set_ylabel("|G_transp| [dB]")
    ax_m.set_ylim(-30, 15)
    ax_m.legend(fontsize=8, loc="lower left")
    ax_m.set_title(f"Transparency on the exact discrete loop, {problem.name} axis (T = {problem.T * 1e3:g} ms)")
    ax_p.set_ylabel("∠G_transp [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    return save(fig, path)
