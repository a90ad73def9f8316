"""Figures of sweeps: distributions of band and margins, band against the swept values.

Every function takes the sweep table as columns (name → (rows,) array) and the
swept :class:`~compdesign.model.ranges.ParameterRange` objects, and writes one PNG
atomically (matplotlib with the Agg backend, imported lazily). A sweep has one
figure, so that a 10,000-sample sweep pays for one layout and one render.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compdesign._util import TEXT_MARGIN_PX, _pixels, agg_figure, save_figure, shown

if TYPE_CHECKING:
    from compdesign.model.ranges import ParameterRange

#: marker size of one sample in the band-vs-parameter panels [points]
MARKER_SIZE = 2
#: panels per row
COLUMNS = 3


def _log(ax: Any, axis: str = "x") -> None:
    """A log axis with plain tick labels (2, 5, 20 rather than 2×10⁰)."""
    from matplotlib.ticker import LogFormatter

    target = ax.xaxis if axis == "x" else ax.yaxis
    (ax.set_xscale if axis == "x" else ax.set_yscale)("log")
    target.set_major_formatter(LogFormatter())
    target.set_minor_formatter(LogFormatter(labelOnlyBase=False))


def _log_axis(ax: Any, parameter: ParameterRange, axis: str = "x") -> None:
    """A log axis for a log-uniform parameter."""
    if parameter.distribution == "log-uniform":
        _log(ax, axis)


def _bins(values: np.ndarray, count: int = 50) -> np.ndarray:
    """Histogram bins: logarithmic when the finite values span more than a decade."""
    lo, hi = float(values.min()), float(values.max())
    if lo > 0 and hi / lo > 10:
        return np.geomspace(lo, hi, count + 1)
    return np.linspace(lo, hi if hi > lo else lo + 1.0, count + 1)


def _histogram(ax: Any, values: np.ndarray, label: str, floor: float | None) -> None:
    """One histogram; infinite values (no crossover) are left out and counted in the legend."""
    finite = values[np.isfinite(values)]
    if finite.size:
        bins = _bins(finite)
        # one filled outline rather than a rectangle per bin: the same area, one artist to draw
        ax.hist(finite, bins=bins, histtype="stepfilled", color="C0", alpha=0.8, label=f"{finite.size} samples")
        if bins[0] > 0 and bins[-1] / bins[0] > 10:
            _log(ax)
    if finite.size < values.size:
        ax.plot([], [], " ", label=f"{values.size - finite.size} without crossover")
    if floor is not None:
        ax.axvline(floor, color="C3", ls="--", lw=1, label=f"required ≥ {floor:g}")
    ax.set_xlabel(label)
    ax.set_ylabel("samples")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)


def _band_against(
    ax: Any,
    x: np.ndarray,
    band: np.ndarray,
    ok: np.ndarray,
    parameter: ParameterRange,
    ok_label: str,
    ms: float = MARKER_SIZE,
) -> None:
    """Band [Hz] against one swept value; rows failing ``ok`` in red; markers of ``ms`` points."""
    ax.plot(x[ok], band[ok], ".", ms=ms, color="C0", alpha=0.6, label=ok_label)
    if not ok.all():
        ax.plot(x[~ok], band[~ok], ".", ms=ms, color="C3", alpha=0.8, label=f"fails ({int((~ok).sum())})")
    _log_axis(ax, parameter)
    ax.set_xlabel(parameter.key)
    ax.set_ylabel("band [Hz]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, markerscale=4)


def _panels(count: int, title: str) -> tuple[Any, list[Any]]:
    """A figure of ``count`` panels, COLUMNS per row; the spare ones hidden."""
    ncol = min(count, COLUMNS)
    nrow = -(-count // ncol)
    fig = agg_figure((4.3 * ncol, 3.3 * nrow))
    axes = fig.subplots(nrow, ncol, squeeze=False)
    for ax in axes.flat[count:]:
        ax.set_visible(False)
    fig.suptitle(title, fontsize=10)
    return fig, list(axes.flat[:count])


def plot_evaluate_sweep(
    columns: dict, parameters: Sequence[ParameterRange], constraints: dict, path: str | Path, title: str
) -> Path:
    """``sweep evaluate``: histograms of band [Hz], |GM| [dB] and PM [deg] with the constraint floors
    (first row), then band against each swept value with the rows failing a constraint in red."""
    return draw_evaluate_sweep(evaluate_canvas(len(parameters), title), columns, parameters, constraints, path)


def evaluate_canvas(parameters: int, title: str) -> tuple[Any, list[Any]]:
    """The figure of :func:`plot_evaluate_sweep` before its data: the panels of ``parameters`` swept
    values, the title, fixed spacing; a worker process makes it while the rows are evaluated
    (:class:`~compdesign._util.FigureWorker`). It is not drawn then: a first drawing took the rows'
    workers' cores about five times the time it saved the drawing of the data (measured on 2 cores)."""
    fig, axes = _panels(COLUMNS * (1 + -(-parameters // COLUMNS)), title)
    for ax in axes[COLUMNS + parameters :]:
        ax.set_visible(False)
    # fixed: tight_layout, or cropping when saved, would lay every tick label out again
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.05, wspace=0.3, hspace=0.35, top=0.94)
    return fig, axes


def draw_evaluate_sweep(
    canvas: tuple[Any, list[Any]],
    columns: dict,
    parameters: Sequence[ParameterRange],
    constraints: dict,
    path: str | Path,
    split: bool = False,
) -> Path:
    """Draw a sweep table's columns on an :func:`evaluate_canvas` and write it to ``path`` (PNG);
    ``split``: the band panels drawn in a forked process meanwhile (:func:`draw_in_two`)."""
    fig, axes = canvas
    _histogram(axes[0], np.asarray(columns["band_hz"], float), "band [Hz]", None)
    _histogram(axes[1], np.abs(np.asarray(columns["gm_db"], float)), "|GM| [dB]", constraints["min_gm_db"])
    _histogram(axes[2], np.asarray(columns["pm_deg"], float), "PM [deg]", constraints["min_pm_deg"])
    band, ok = np.asarray(columns["band_hz"], float), np.asarray(columns["meets_constraints"], bool)
    for ax, parameter in zip(axes[COLUMNS:], parameters):
        _band_against(ax, np.asarray(columns[parameter.key], float), band, ok, parameter, "meets constraints")
    # five band panels take about as long as the histograms, the title, the merge and the PNG encoding
    there = axes[COLUMNS : COLUMNS + len(parameters)]
    drawn = split and bool(there) and draw_in_two(fig, there, f"--out {shown(path)}")
    return save_figure(fig, path, tight=False, drawn=drawn)


def draw_in_two(fig: Any, there: list[Any], what: str) -> bool:
    """Draw ``fig`` on its canvas in two processes: the axes ``there`` in a forked one, everything else here.

    The two drawings are merged where the forked one drew. That is the figure drawn in one go,
    pixel for pixel, when neither drawing touched a pixel of the other's axes boxes or came within
    :data:`~compdesign._util.TEXT_MARGIN_PX` of a pixel the other drew (checked; a pixel counts as
    drawn where it differs from the figure's background, and what is drawn in the colour of the
    background lies inside an axes box: its patch, a legend's frame, or within that margin of what
    is seen: antialiased glyph edges): then no pixel is drawn by both, and each is what its own
    drawing left. Returns whether the canvas holds the merged drawing (``False``: draw the figure
    in one go).
    """
    import mmap

    from compdesign._util import ForkWorker
    from compdesign.errors import CompdesignError

    here = [ax for ax in fig.axes if ax.get_visible() and ax not in there]
    fig.canvas.get_renderer()  # the canvas at the figure's size, so that its pixels have their shape
    shape = (2, *_pixels(fig).shape)
    # the forked drawing's pixels come back through shared memory rather than pickled through a pipe
    shared = np.frombuffer(mmap.mmap(-1, 4 * shape[0] * shape[1] * shape[2]), np.uint32).reshape(shape)
    with ForkWorker(lambda: (fig, there, shared), what) as worker:
        worker.submit(_drawn_alone)
        with _hidden(there):
            fig.canvas.draw()
        ours = _pixels(fig)
        try:
            worker.result()
        except CompdesignError:  # the forked drawing failed: the figure is drawn in one go
            return False
    blank, theirs = shared
    drawn_here, drawn_there = ours != blank, theirs != blank
    if (_widened(drawn_here, TEXT_MARGIN_PX) & drawn_there).any() or (drawn_here & _boxes(fig, there)).any():
        return False
    if (drawn_there & _boxes(fig, here)).any():
        return False
    ours[drawn_there] = theirs[drawn_there]
    return True


def _drawn_alone(prepared: tuple[Any, list[Any], np.ndarray]) -> None:
    """A :class:`~compdesign._util.ForkWorker` job: the figure's background alone and with the axes
    ``there`` drawn on it, into ``out`` (2, H, W) uint32 (RGBA; memory shared with the caller)."""
    fig, there, out = prepared
    rest = [a for a in (*fig.axes, *fig.texts) if a not in there]
    with _hidden([*rest, *there]):
        fig.canvas.draw()
        out[0] = _pixels(fig)
    with _hidden(rest):
        fig.canvas.draw()
    out[1] = _pixels(fig)


@contextmanager
def _hidden(artists: list[Any]) -> Iterator[None]:
    """The visible ones of ``artists`` hidden inside the block."""
    hidden = [a for a in artists if a.get_visible()]
    for artist in hidden:
        artist.set_visible(False)
    try:
        yield
    finally:
        for artist in hidden:
            artist.set_visible(True)


def _widened(mask: np.ndarray, pixels: int) -> np.ndarray:
    """(H, W) bool: ``mask`` grown by ``pixels`` in every direction (a square neighbourhood)."""
    out = mask.copy()
    for _ in range(pixels):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        grown[:, 1:] |= grown[:, :-1].copy()
        grown[:, :-1] |= grown[:, 1:].copy()
        out = grown
    return out


def _boxes(fig: Any, axes: list[Any]) -> np.ndarray:
    """(H, W) bool: the pixels of the axes' boxes, widened by a pixel (rows from the top)."""
    height, width = _pixels(fig).shape
    mask = np.zeros((height, width), bool)
    for ax in axes:
        box = ax.get_window_extent()
        x0, x1 = max(int(np.floor(box.x0)) - 1, 0), min(int(np.ceil(box.x1)) + 1, width)
        y0, y1 = max(height - int(np.ceil(box.y1)) - 1, 0), min(height - int(np.floor(box.y0)) + 1, height)
        mask[y0:y1, x0:x1] = True
    return mask


def plot_design_sweep(
    columns: dict, parameters: Sequence[ParameterRange], points: tuple[int, ...], path: str | Path, title: str
) -> Path:
    """``sweep design``: the verified band of the optimal design over the grid.

    Two parameters: a heat map (first parameter on x), cells annotated with the
    band, unverified designs starred. Otherwise: band against each parameter,
    unverified designs in red.
    """
    band = np.asarray(columns["band_hz"], float)
    verified = np.asarray(columns["verified"], bool)
    if len(parameters) != 2:
        fig, axes = _panels(len(parameters), title)
        for ax, parameter in zip(axes, parameters):
            _band_against(
                ax, np.asarray(columns[parameter.key], float), band, verified, parameter, "verified", ms=3 * MARKER_SIZE
            )
        fig.tight_layout()
        return save_figure(fig, path)
    fig = agg_figure((7, 5))
    ax = fig.subplots()
    px, py = parameters
    grid = band.reshape(points)  # (n_x, n_y): the first parameter varies slowest
    xs = np.asarray(columns[px.key], float).reshape(points)[:, 0]
    ys = np.asarray(columns[py.key], float).reshape(points)[0, :]
    mesh = ax.pcolormesh(_edges(xs, px), _edges(ys, py), grid.T, cmap="viridis", shading="flat")
    fig.colorbar(mesh, ax=ax, label="verified band [Hz]")
    ok = verified.reshape(points)
    middle = (np.nanmin(grid) + np.nanmax(grid)) / 2  # dark text on the light half of viridis
    for i, xv in enumerate(xs):
        for j, yv in enumerate(ys):
            ax.annotate(
                f"{grid[i, j]:.3g}" + ("" if ok[i, j] else "*"),
                (xv, yv),
                ha="center",
                va="center",
                fontsize=7,
                color="k" if grid[i, j] > middle else "w",
            )
    _log_axis(ax, px, "x")
    _log_axis(ax, py, "y")
    ax.set_xlabel(px.key)
    ax.set_ylabel(py.key)
    if not ok.all():
        ax.set_title("* not verified", fontsize=8, loc="right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _edges(centres: np.ndarray, parameter: ParameterRange) -> np.ndarray:
    """Cell edges around grid centres (n,) → (n + 1,), midpoints in the parameter's spacing."""
    log = parameter.distribution == "log-uniform"
    c = np.log(centres) if log else centres
    mid = (c[1:] + c[:-1]) / 2
    edges = np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]])
    return np.exp(edges) if log else edges
