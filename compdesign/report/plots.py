"""Figures (matplotlib, imported lazily with the Agg backend)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from compdesign._util import TextLayer, agg_figure, decade_axis, pyplot, save_figure
from compdesign.analysis.loops import HapticLoop
from compdesign.model.compensator import Compensator

if TYPE_CHECKING:
    from compdesign.model.problem import Problem
    from compdesign.optimize.result import DesignResult
    from compdesign.optimize.spec import DesignSpec

#: frequency axis of every Bode plot [Hz]
PLOT_HZ = np.logspace(-2, np.log10(499.0), 1200)


def responses(
    problem: Problem,
    arch: str,
    comp: Compensator | None,
    kind: str = "discrete",
    freq_hz: np.ndarray = PLOT_HZ,
    transparency: str = "thesis",
) -> tuple[np.ndarray, np.ndarray]:
    """The transparency (``thesis`` or ``impedance``) and L of one compensator on ``freq_hz`` (F,) [Hz]:
    two (F,) complex arrays."""
    comp = comp or Compensator(1.0)
    loop = HapticLoop.from_problem(problem, arch, kind)
    gt, lo = loop.responses(2 * np.pi * freq_hz[None], *comp.arrays(), transparency=transparency)
    return gt[0], lo[0]


#: line styles of the two transparency definitions
DEFINITION_STYLE = {"thesis": "-", "impedance": "--"}
DEFINITION_LABEL = {"thesis": "thesis G_transp", "impedance": "impedance Z_t/Z_e"}


def plot_transparencies(
    problem: Problem, arch: str, comp: Compensator | None, evaluation: dict, path: str | Path, axis: str
) -> Path:
    """Both transparency definitions of one compensator (and of none) on the continuous loop, magnitude and phase.

    ``evaluation`` is the ``compdesign evaluate`` JSON of ``comp``: its continuous bands are marked.
    """
    plt = pyplot()
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    ax_m.axhspan(-problem.band_db, problem.band_db, color="0.9", zorder=0, label=f"±{problem.band_db:g} dB")
    bands = evaluation["loops"]["continuous"]["bands"]  # of comp (C = 1 if None)
    curves = [(None, "0.55", "uncompensated")] + ([(comp, None, "compensated")] if comp is not None else [])
    for name, color in (("thesis", "C0"), ("impedance", "C3")):
        for c, shade, what in curves:
            t, _ = responses(problem, arch, c, "continuous", transparency=name)
            label = f"{DEFINITION_LABEL[name]}, {what}"
            if c is comp:  # the evaluated compensator: its band
                label += f" (band {bands[name]['band_hz']:.2f} Hz)"
            ax_m.semilogx(
                PLOT_HZ, 20 * np.log10(np.abs(t)), color=shade or color, ls=DEFINITION_STYLE[name], label=label
            )
            ax_p.semilogx(PLOT_HZ, np.degrees(np.unwrap(np.angle(t))), color=shade or color, ls=DEFINITION_STYLE[name])
        ax_m.axvline(bands[name]["band_hz"], color=color, ls=":", lw=1)
    what = "no compensator" if comp is None else f"C(s) = {comp.zpk_string()}"
    ax_m.set_title(f"Two transparencies, continuous loop: {axis} · {arch} · {what}", fontsize=9)
    ax_m.set_ylabel("magnitude [dB]")
    ax_m.set_ylim(-20, 15)
    ax_m.legend(fontsize=8, loc="lower left")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    return save_figure(fig, path)


def plot_thesis_cases(problem: Problem, rows: list[dict], path: str | Path) -> Path:
    """The thesis's Figure 2-25/2-26 redrawn: transparency of cases A–D with the ±3 dB corridor."""
    plt = pyplot()
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for r in rows:
        comp = Compensator(**r["compensator"]) if r["compensator"] else None
        gt, _ = responses(problem, r["arch"], comp, "discrete")
        label = f"{r['case']}: {r['description']} (band {r['ours']['discrete_band_hz']:.2f} Hz)"
        (line,) = ax_m.semilogx(PLOT_HZ, 20 * np.log10(np.abs(gt)), label=label)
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
    return save_figure(fig, path)


@dataclass(frozen=True)
class DesignFigure:
    """What :func:`draw_design` draws: plain values and arrays, computed without matplotlib, so that a
    worker process (:class:`compdesign._util.FigureWorker`) can draw them.

    Attributes
    ----------
    title : the figure's title (axis, arch, C(s))
    chosen, other : the transparency definition designed for, and the other one
    band_db : the ±band corridor [dB]
    f_min_hz, band_hz : the band's start and verified end [Hz]
    other_band_hz : the other definition's verified band [Hz], ``None`` if not reported
    transparency : (3, F) complex: uncompensated, compensated, compensated in the other definition
    loop : (2, F) complex L: uncompensated, compensated
    crossings : the compensated discrete loop's crossovers (``type``, ``freq_hz``, ``gm_db``, ``pm_deg``)
    """

    title: str
    chosen: str
    other: str
    band_db: float
    f_min_hz: float
    band_hz: float
    other_band_hz: float | None
    transparency: np.ndarray
    loop: np.ndarray
    crossings: tuple[dict, ...]

    @classmethod
    def of(cls, result: DesignResult) -> DesignFigure:
        """The figure of one design, everything on the exact discrete loop, the uncompensated loop beside it."""
        return cls._of(
            result.problem,
            result.spec,
            result.verification,
            result.evaluation.loops["discrete"].crossings.for_row(0),
            result.compensator,
            result.axis,
        )

    @classmethod
    def of_compensator(cls, problem: Problem, spec: DesignSpec, comp: Compensator, axis: str) -> DesignFigure:
        """The figure of the design of ``comp`` before its result exists: :meth:`of` of the result that
        :func:`compdesign.optimize.design` makes of it, its band and crossovers computed as the result's
        (:func:`~compdesign.optimize.result.finalize`: the verification, the discrete loop's evaluation)."""
        return cls._of(*_verified(problem, spec, comp), comp, axis)

    @classmethod
    def _of(
        cls, problem: Problem, spec: DesignSpec, verification: dict, crossings: list, comp: Compensator, axis: str
    ) -> DesignFigure:
        arch, chosen = spec.arch, spec.transparency
        other = "impedance" if chosen == "thesis" else "thesis"
        gt_c, lo_c = responses(problem, arch, comp, transparency=chosen)
        gt_u, lo_u = responses(problem, arch, None, transparency=chosen)
        gt_o, _ = responses(problem, arch, comp, transparency=other)
        return cls(
            title=f"{axis} · {arch}: C(s) = {comp.zpk_string()}",
            chosen=chosen,
            other=other,
            band_db=problem.band_db,
            f_min_hz=problem.f_min_hz,
            band_hz=verification["band_hz"],
            other_band_hz=verification.get("bands_hz", {}).get(other),
            transparency=np.stack([gt_u, gt_c, gt_o]),
            loop=np.stack([lo_u, lo_c]),
            crossings=tuple(crossings),
        )

    def same_as(self, other: DesignFigure) -> bool:
        """Whether ``other`` draws the same figure: every array equal, every other value written the same."""
        return all(
            np.array_equal(a, b) if isinstance(a, np.ndarray) else repr(a) == repr(b)
            for a, b in ((getattr(self, f.name), getattr(other, f.name)) for f in fields(self))
        )


#: axes of the design figure [left, bottom, width, height] in figure fractions: fixed, so that the
#: figure is laid out and drawn once (tight layout would draw every tick label several times)
DESIGN_AXES = {
    "transparency": (0.055, 0.56, 0.40, 0.36),
    "loop_gain": (0.56, 0.56, 0.40, 0.36),
    "nyquist": (0.055, 0.065, 0.40, 0.385),
    "loop_phase": (0.56, 0.065, 0.40, 0.385),
}
#: height of the design figure's axes titles [axes fractions]: fixed (nothing is drawn above the axes), so
#: that drawing does not measure every tick label to place them
TITLE_Y = 1.0
#: frequency limits of the design figure's Bode axes [Hz]: PLOT_HZ with 5 % of its log span either side
BODE_LIMITS_HZ = (
    float(PLOT_HZ[0] * (PLOT_HZ[0] / PLOT_HZ[-1]) ** 0.05),
    float(PLOT_HZ[-1] * (PLOT_HZ[-1] / PLOT_HZ[0]) ** 0.05),
)


def plot_design(result: DesignResult, path: str | Path) -> Path:
    """Transparency Bode with the band shaded, loop Bode with GM/PM marked, and Nyquist (:class:`DesignFigure`)."""
    return draw_design(design_canvas(result.spec.transparency, warm=False), DesignFigure.of(result), path)


def design_canvas(chosen: str = "thesis", warm: bool = True) -> dict:
    """The design figure's fixed part for a design of transparency definition ``chosen``: the figure and
    its four axes (``figure``, then the keys of :data:`DESIGN_AXES`), frequency axes, ticks, grids, labels
    and titles, and ``chosen``. ``warm``: drawn once, so that a worker process lays them out and loads
    the fonts before the data arrive (:class:`FigureWorker`), and the texts that no design changes kept
    as a :class:`~compdesign._util.TextLayer` (``texts``): every label of an axis whose limits are fixed
    (the frequency axes, the transparency's magnitude, the Nyquist plane) and the titles. (The loop's
    magnitude and phase scale to the design: their values and labels are drawn with it.)
    """
    fig = agg_figure((12, 8))
    ax_t = fig.add_axes(DESIGN_AXES["transparency"])
    ax_lm = fig.add_axes(DESIGN_AXES["loop_gain"])
    ax_lp = fig.add_axes(DESIGN_AXES["loop_phase"], sharex=ax_lm)
    ax_n = fig.add_axes(DESIGN_AXES["nyquist"])
    for ax in (ax_t, ax_lm, ax_lp):
        decade_axis(ax, *BODE_LIMITS_HZ)
    ax_t.set_ylim(-20, 10)
    ax_t.set_xlabel("frequency [Hz]")
    ax_t.set_ylabel(f"|{DEFINITION_LABEL[chosen].split()[-1]}| [dB]")
    ax_t.set_title(f"Transparency, {DEFINITION_LABEL[chosen]} (exact discrete loop)", y=TITLE_Y)
    ax_lm.set_ylabel("|L| [dB]")
    ax_lm.set_title("Loop L = Ze·C·Gm'·Yh (exact discrete loop)", y=TITLE_Y)
    ax_lp.set_ylabel("∠L [deg]")
    ax_lp.set_xlabel("frequency [Hz]")
    ax_n.set_xlim(-2.5, 1.5)
    ax_n.set_ylim(-2, 2)
    ax_n.set_aspect("equal")
    ax_n.set_title("Nyquist near −1", y=TITLE_Y)
    for ax in (ax_t, ax_lm, ax_lp, ax_n):  # the Bode axes' minor grid is decade_axis's
        ax.grid(True, alpha=0.3)
    canvas = {"figure": fig, "transparency": ax_t, "loop_gain": ax_lm, "loop_phase": ax_lp, "nyquist": ax_n}
    canvas["chosen"] = chosen
    if warm:
        fig.canvas.draw()
        fixed = [ax_t.xaxis, ax_t.yaxis, ax_lm.xaxis, ax_lp.xaxis, ax_n.xaxis, ax_n.yaxis]
        texts = [ax.title for ax in (ax_t, ax_lm, ax_n)]
        for axis in fixed:
            low, high = sorted(axis.get_view_interval())
            texts += [axis.label] + [t.label1 for t in axis.get_major_ticks() if low <= t.get_loc() <= high]
        canvas["texts"] = TextLayer(fig, texts)
    return canvas


def draw_design(canvas: dict, data: DesignFigure, path: str | Path) -> Path:
    """Draw :class:`DesignFigure` ``data`` on a :func:`design_canvas` of its definition and write it to
    ``path`` (PNG)."""
    if canvas["chosen"] != data.chosen:
        raise ValueError(f"a canvas of the {canvas['chosen']} transparency for a design of the {data.chosen} one")
    fig, ax_t, ax_lm = canvas["figure"], canvas["transparency"], canvas["loop_gain"]
    ax_lp, ax_n = canvas["loop_phase"], canvas["nyquist"]
    gt_u, gt_c, gt_o = data.transparency
    lo_u, lo_c = data.loop
    band = data.band_hz
    ax_t.axhspan(-data.band_db, data.band_db, color="0.9", zorder=0, label=f"±{data.band_db:g} dB")
    ax_t.plot(PLOT_HZ, 20 * np.log10(np.abs(gt_u)), color="0.5", label="uncompensated")
    ax_t.plot(PLOT_HZ, 20 * np.log10(np.abs(gt_c)), color="C0", label="compensated")
    ax_t.plot(
        PLOT_HZ,
        20 * np.log10(np.abs(gt_o)),
        color="C3",
        ls="--",
        lw=1,
        label=f"compensated, {DEFINITION_LABEL[data.other]}"
        + (f" (band {data.other_band_hz:.2f} Hz)" if data.other_band_hz is not None else ""),
    )
    ax_t.axvspan(data.f_min_hz, band, color="C0", alpha=0.08)
    ax_t.axvline(band, color="C0", ls="--", lw=1)
    ax_t.annotate(f"band {band:.2f} Hz", (band, data.band_db), xytext=(5, 8), textcoords="offset points", color="C0")
    ax_t.legend(fontsize=8, loc="lower left")

    for lo, color, label in ((lo_u, "0.5", "uncompensated"), (lo_c, "C1", "compensated")):
        ax_lm.plot(PLOT_HZ, 20 * np.log10(np.abs(lo)), color=color, label=label)
        ax_lp.plot(PLOT_HZ, np.degrees(np.unwrap(np.angle(lo))), color=color)
    ax_lm.axhline(0, color="k", lw=0.6)
    ax_lp.axhline(-180, color="k", lw=0.6)
    low, high = np.log10(BODE_LIMITS_HZ)
    for c in data.crossings:
        # a label near the right edge goes to the left of its marker, inside the axes
        left = (np.log10(c["freq_hz"]) - low) / (high - low) > 0.85
        offset, ha = (-5 if left else 5), ("right" if left else "left")
        if c["type"] == "gain":
            ax_lp.plot(c["freq_hz"], c["pm_deg"] - 180, "v", color="C1")
            ax_lp.annotate(
                f"PM {c['pm_deg']:.1f}°",
                (c["freq_hz"], c["pm_deg"] - 180),
                xytext=(offset, 5),
                textcoords="offset points",
                fontsize=8,
                ha=ha,
            )
        else:
            ax_lm.plot(c["freq_hz"], -c["gm_db"], "^", color="C1")
            ax_lm.annotate(
                f"GM {c['gm_db']:.1f} dB",
                (c["freq_hz"], -c["gm_db"]),
                xytext=(offset, -12),
                textcoords="offset points",
                fontsize=8,
                ha=ha,
            )
    ax_lm.legend(fontsize=8)

    theta = np.linspace(0, 2 * np.pi, 200)
    ax_n.plot(np.cos(theta), np.sin(theta), color="0.7", lw=0.8)
    for lo, color, label in ((lo_u, "0.5", "uncompensated"), (lo_c, "C1", "compensated")):
        ax_n.plot(lo.real, lo.imag, color=color, label=label)
        ax_n.plot(lo.real, -lo.imag, color=color, ls=":", lw=0.8)
    ax_n.plot(-1, 0, "r+", ms=12)
    ax_n.legend(fontsize=8, loc="lower right")
    fig.suptitle(data.title, fontsize=10)
    return save_figure(fig, path, tight=False, texts=canvas.get("texts"))


def _verified(problem: Problem, spec: DesignSpec, comp: Compensator) -> tuple[Problem, DesignSpec, dict, list]:
    """The numbers of :meth:`DesignFigure.of_compensator` that its result computes: the problem as the
    result carries it, the spec, the verification and the exact discrete loop's crossovers (as
    :func:`~compdesign.optimize.result.finalize` makes them)."""
    from compdesign.analysis.evaluation import evaluate_batch
    from compdesign.optimize.result import verify, with_design_table

    problem = with_design_table(problem, spec)
    discrete = evaluate_batch(
        problem, spec.arch, *comp.arrays(), loop="discrete", transparency=spec.transparency, both=True
    )
    return problem, spec, verify(problem, spec, comp), discrete.crossings.for_row(0)


def prepare_design_figure(problem: Problem, arch: str, chosen: str) -> None:
    """Build the evaluators that :meth:`DesignFigure.of_compensator` uses for a design of ``problem`` on
    ``arch`` for the transparency ``chosen`` (by the numbers of C = 1, without its curves). A command calls
    it before it forks its figure worker, which then has them ready; the design's own verification uses
    the same ones."""
    from compdesign.optimize.spec import DesignSpec

    _verified(problem, DesignSpec.from_problem(problem, arch, transparency=chosen), Compensator(1.0))


def draw_design_of(
    canvas: dict, problem: Problem, spec: DesignSpec, comp: Compensator, axis: str, path: str | Path
) -> tuple[Path, DesignFigure]:
    """:func:`draw_design` of :meth:`DesignFigure.of_compensator` on a worker's ``canvas``, as soon as the
    design is fixed and while its result is made (:class:`compdesign._util.FigureWorker`): the PNG's path
    and the figure's data, for the command to check against the result's (:meth:`DesignFigure.same_as`)."""
    data = DesignFigure.of_compensator(problem, spec, comp, axis)
    return draw_design(canvas, data, path), data


def redraw_design(_canvas: dict, data: DesignFigure, path: str | Path) -> Path:
    """:func:`draw_design` of ``data`` on a new canvas (a worker's job once its canvas is drawn on)."""
    return draw_design(design_canvas(data.chosen, warm=False), data, path)


def plot_zwidth(results: list, path: str | Path, title: str = "") -> Path:
    """Z-width regions in the K–B plane, one outline per compensator.

    ``results`` are :class:`~compdesign.studies.zwidth.ZWidth` of one criterion and human on the
    same damping grid; each region {0 ≤ K ≤ K_max(B)} is drawn with its outline, a
    marker where K_max is only the search ceiling (nothing failed below it).
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for i, r in enumerate(results):
        color = f"C{i}"
        b, k = r.damping_n_s_per_m, r.k_max_n_per_m
        head = "none" if not np.isfinite(r.k_max_at_zero_damping) else f"{r.k_max_at_zero_damping:.4g} N/m"
        ax.plot(b, k, color=color, lw=1.8, label=f"{r.label}: K_max(B=0) {head}, area {r.area:.3g} N²·s/m²")
        ax.fill_between(b, np.nan_to_num(k, nan=0.0), 0.0, where=np.isfinite(k), color=color, alpha=0.08, lw=0)
        ceiling = np.isfinite(k) & ~r.bounded
        if ceiling.any():
            ax.plot(b[ceiling], k[ceiling], "^", color=color, ms=4, label=f"{r.label}: search ceiling, no failure")
    first = results[0]
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("virtual damping B [N·s/m]")
    ax.set_ylabel("largest stiffness K_max [N/m]")
    ax.axvline(0.0, color="0.6", lw=0.8)
    ax.grid(True, which="both", alpha=0.3)
    humans = f"{first.human} ({first.humans} human{'s' if first.humans != 1 else ''})"
    ax.set_title(title or f"Z-width, criterion {first.criterion}, human {humans}")
    ax.legend(fontsize=8, loc="upper left")
    return save_figure(fig, path)
