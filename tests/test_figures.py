"""Figures drawn in a forked worker: the same pixels as in process, clean failures, no process left."""

from __future__ import annotations

import io
import os
import signal

import numpy as np
import pytest
from PIL import Image

from compdesign import _util, load_problem
from compdesign._util import FigureWorker, ForkWorker
from compdesign.errors import CompdesignError
from compdesign.report import plots
from compdesign.report.plots import DesignFigure, design_canvas, draw_design, plot_design


def _pid() -> int:
    return os.getpid()


def _report(prepared: int, extra: str) -> tuple[int, int, str]:
    return prepared, os.getpid(), extra


def _raise(prepared: object) -> None:
    raise ValueError("no ink")


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _gone(pid: int) -> bool:
    """``pid`` is no longer a child of this process (ended and reaped)."""
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


def test_worker_runs_prepare_and_job_in_another_process():
    with FigureWorker(_pid) as worker:
        pid = worker.pid
        worker.submit(_report, "x")
        prepared, ran, extra = worker.result()
    assert pid is not None and prepared == ran == pid != os.getpid() and extra == "x"
    assert _gone(pid)


def test_worker_failure_is_one_line_naming_the_figure():
    with FigureWorker(_pid, "--out a/b.png") as worker:
        worker.submit(_raise)
        with pytest.raises(CompdesignError, match=r"^--out a/b.png: cannot draw it: ValueError: no ink$"):
            worker.result()


def test_a_dead_worker_is_reported_and_nothing_outlives_the_block():
    with FigureWorker(_die, "--out c.png") as worker:
        pid = worker.pid
        worker.submit(_report, "y")
        with pytest.raises(
            CompdesignError, match=r"^--out c.png: the drawing process ended without drawing it \(signal 9\)$"
        ):
            worker.result()
    assert pid is not None and _gone(pid)
    with FigureWorker(_pid) as worker:  # never submitted: killed and reaped on exit
        pid = worker.pid
    assert pid is not None and _gone(pid)


def test_a_worker_serves_jobs_in_turn_and_fails_one_line(monkeypatch):
    with ForkWorker(_pid, "the multistart") as worker:
        for extra in ("a", "b"):
            worker.submit(_report, extra)
            assert worker.result()[2] == extra
        worker.submit(_raise)
        with pytest.raises(CompdesignError, match=r"^the multistart: cannot compute it: ValueError: no ink$"):
            worker.result()
        worker.submit(_report, "c")  # still serving
        assert worker.result()[0] == worker.pid
    monkeypatch.delattr(os, "fork")
    with ForkWorker(_pid) as worker:  # without os.fork: here, in result()
        assert worker.pid is None
        worker.submit(_report, "d")
        assert worker.result() == (os.getpid(), os.getpid(), "d")


@pytest.fixture(scope="module")
def phi_closed():
    from compdesign.optimize import design

    return design(load_problem("phi"), "closed", axis="phi")


def _pixels(path) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(path.read_bytes())))


def test_design_figure_in_a_worker_has_the_same_pixels(phi_closed, tmp_path):
    """As the command draws it: the worker's warm canvas, the compensator as soon as it is fixed; the same
    PNG as drawn in one go in process, of the same numbers as the result's."""
    here = plot_design(phi_closed, tmp_path / "here.png")
    problem = load_problem("phi")
    plots.prepare_design_figure(problem, "closed", "thesis")
    with FigureWorker(design_canvas) as worker:
        worker.submit(
            plots.draw_design_of, problem, phi_closed.spec, phi_closed.compensator, "phi", tmp_path / "there.png"
        )
        there, shown = worker.result()
    assert there == tmp_path / "there.png"
    assert shown.same_as(DesignFigure.of(phi_closed))
    assert here.read_bytes() == there.read_bytes()
    pixels = _pixels(here)
    assert pixels.shape[:2] == (960, 1440) and pixels.std() > 10  # 12 × 8 in at 120 dpi, not blank


def _pasted(monkeypatch) -> list[bool]:
    """What every :meth:`TextLayer.paste` of this process returns, in turn."""
    calls: list[bool] = []
    paste = _util.TextLayer.paste
    monkeypatch.setattr(_util.TextLayer, "paste", lambda self, fig: calls.append(paste(self, fig)) or calls[-1])
    return calls


def test_matplotlib_imported_for_drawing_only_draws_the_same(phi_closed, tmp_path):
    """A fresh process that imports matplotlib as a figure worker does (without the property tables of
    the artists' docstrings) draws the design figure byte for byte as this process does, and its classes
    keep their methods and signatures."""
    import pickle
    import subprocess
    import sys

    here = plot_design(phi_closed, tmp_path / "here.png")
    (tmp_path / "data.pkl").write_bytes(pickle.dumps(DesignFigure.of(phi_closed)))
    script = (
        "import inspect, pickle, sys\n"
        "from compdesign import _util\n"
        "_util.import_agg_for_drawing()\n"
        "from matplotlib import artist, lines\n"
        "assert artist.kwdoc.__name__ == 'kwdoc', 'kwdoc restored'\n"
        "assert 'linewidth' in inspect.signature(lines.Line2D.set).parameters\n"
        "assert 'Properties' not in (lines.Line2D.set.__doc__ or '')\n"
        "from compdesign.report.plots import design_canvas, draw_design\n"
        "data = pickle.loads(open(sys.argv[1], 'rb').read())\n"
        "draw_design(design_canvas(data.chosen), data, sys.argv[2])\n"
    )
    there = tmp_path / "there.png"
    done = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "data.pkl"), str(there)], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert there.read_bytes() == here.read_bytes()
    _util.import_agg_for_drawing()  # matplotlib.figure is imported here: nothing changes
    from matplotlib import lines

    assert "Properties" in (lines.Line2D.set.__doc__ or "")


def test_fixed_texts_are_pasted_into_the_same_pixels(phi_closed, tmp_path, monkeypatch):
    """The warm canvas's fixed texts pasted in: the PNG of one drawing in one go, byte for byte; a text
    changed after the layer was made, or something drawn over a text, is drawn in one go instead."""
    data = DesignFigure.of(phi_closed)
    here = plot_design(phi_closed, tmp_path / "here.png").read_bytes()
    pasted = _pasted(monkeypatch)
    canvas = design_canvas()
    layer = canvas["texts"]
    assert layer.usable and 30 <= len(layer.texts) and 0 < layer.mask.mean() < 0.2
    assert draw_design(canvas, data, tmp_path / "pasted.png").read_bytes() == here
    assert pasted == [True]

    changed = design_canvas()
    changed["nyquist"].set_title("Nyquist near −1 (changed)", y=plots.TITLE_Y)
    draw_design(changed, data, tmp_path / "changed.png")
    covered = design_canvas()
    covered["figure"].text(0.06, 0.53, "over the frequency label", fontsize=14)  # not a fixed text
    draw_design(covered, data, tmp_path / "covered.png")
    assert pasted == [True, False, False]
    assert not np.array_equal(_pixels(tmp_path / "changed.png"), _pixels(tmp_path / "pasted.png"))
    one_go = design_canvas(warm=False)
    one_go["figure"].text(0.06, 0.53, "over the frequency label", fontsize=14)
    draw_design(one_go, data, tmp_path / "one-go.png")
    assert np.array_equal(_pixels(tmp_path / "covered.png"), _pixels(tmp_path / "one-go.png"))


def test_figure_of_the_compensator_is_the_results(phi_closed):
    """What the worker draws before the result exists is what the result shows, to the last bit."""
    shown = DesignFigure.of_compensator(load_problem("phi"), phi_closed.spec, phi_closed.compensator, "phi")
    assert shown.same_as(DesignFigure.of(phi_closed))
    assert not shown.same_as(
        DesignFigure.of_compensator(load_problem("phi"), phi_closed.spec, phi_closed.compensator, "x")
    )


def test_design_figure_content(phi_closed):
    """Four panels, the curves of both loops, and one annotation per crossover with its margin."""
    data = DesignFigure.of(phi_closed)
    canvas = design_canvas(warm=False)
    draw_design(canvas, data, os.devnull)
    fig = canvas["figure"]
    assert len(fig.axes) == 4
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    ver = phi_closed.verification
    assert f"band {ver['band_hz']:.2f} Hz" in texts
    for c in data.crossings:
        assert (f"PM {c['pm_deg']:.1f}°" if c["type"] == "gain" else f"GM {c['gm_db']:.1f} dB") in texts
    assert len(canvas["transparency"].lines) >= 3 and len(canvas["nyquist"].lines) >= 5
    assert [t.get_text() for t in canvas["loop_gain"].get_xticklabels()] == ["10⁻²", "10⁻¹", "10⁰", "10¹", "10²"]


def _full_disk(*args, **kwargs):
    raise OSError(28, "No space left on device")


def test_design_cli_reports_a_failed_figure_in_one_line(tmp_path, monkeypatch):
    from test_hardening import run_inprocess

    monkeypatch.setattr(plots, "save_figure", _full_disk)  # the forked worker inherits it
    code, _, err = run_inprocess(["design", "--axis", "phi", "--arch", "closed", "--out", str(tmp_path)])
    assert code == 2
    assert err.strip().splitlines() == [
        f"compdesign: --out {tmp_path / 'phi-closed.png'}: cannot draw it: OSError: [Errno 28] No space left on device"
    ]
    assert (tmp_path / "phi-closed.json").is_file() and not (tmp_path / "phi-closed.png").exists()


def _redraw_marked(canvas, data, path):
    (path.parent / "redrawn").touch()
    return _REDRAW(canvas, data, path)


_REDRAW = plots.redraw_design


def test_design_cli_redraws_a_figure_that_differs_from_the_result(phi_closed, tmp_path, monkeypatch):
    """Should the figure drawn before the result differ from the result's, the command draws it again."""
    from test_hardening import run_inprocess

    monkeypatch.setattr(DesignFigure, "same_as", lambda self, other: False)
    monkeypatch.setattr(plots, "redraw_design", _redraw_marked)
    code, _, err = run_inprocess(["design", "--axis", "phi", "--arch", "closed", "--out", str(tmp_path)])
    assert code == 0, err
    assert (tmp_path / "redrawn").is_file()
    here = plot_design(phi_closed, tmp_path / "here.png")
    assert here.read_bytes() == (tmp_path / "phi-closed.png").read_bytes()


def test_decade_labels_are_plain_text():
    fig = _util.agg_figure((2, 2))
    ax = fig.add_subplot()
    _util.decade_axis(ax, 0.005, 2000.0)
    labels = [t.get_text() for t in ax.get_xticklabels()]
    assert labels == ["10⁻²", "10⁻¹", "10⁰", "10¹", "10²", "10³"]
    assert not any("$" in s for s in labels)


def _sweep_columns(parameters, rows: int = 500) -> dict:
    rng = np.random.default_rng(0)
    columns = {p.key: rng.uniform(p.low, p.high, rows) for p in parameters}
    columns.update(
        band_hz=rng.lognormal(2.0, 1.0, rows),
        gm_db=np.where(rng.random(rows) < 0.05, np.inf, -rng.uniform(5.0, 40.0, rows)),
        pm_deg=rng.uniform(30.0, 150.0, rows),
        meets_constraints=rng.random(rows) < 0.9,
    )
    return columns


@pytest.mark.parametrize("split", [False, True], ids=["one process", "band panels in a second process"])
def test_sweep_figure_in_a_worker_has_the_same_pixels(tmp_path, split):
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import load_ranges
    from compdesign.sweep.plots import draw_evaluate_sweep, evaluate_canvas, plot_evaluate_sweep

    parameters = load_ranges("thesis-neighbourhood", SWEEPABLE).parameters
    columns = _sweep_columns(parameters)
    limits = {"min_gm_db": 6.0, "min_pm_deg": 45.0}
    here = plot_evaluate_sweep(columns, parameters, limits, tmp_path / "here.png", "a sweep")
    with FigureWorker(lambda: evaluate_canvas(len(parameters), "a sweep")) as worker:
        worker.submit(draw_evaluate_sweep, columns, parameters, limits, tmp_path / "there.png", split)
        there = worker.result()
    assert np.array_equal(_pixels(here), _pixels(there))


def test_a_figure_drawn_in_two_is_merged_only_where_the_halves_are_apart(tmp_path):
    """The sweep's figure: merged (True), the pixels of one drawing; two overlapping axes: refused (False)."""
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import load_ranges
    from compdesign.sweep import plots as sweep_plots

    parameters = load_ranges("literature", SWEEPABLE).parameters
    columns, limits = _sweep_columns(parameters), {"min_gm_db": 6.0, "min_pm_deg": 45.0}
    drawn = {}
    for split in (False, True):
        fig, axes = sweep_plots.evaluate_canvas(len(parameters), "a sweep")
        sweep_plots.draw_evaluate_sweep((fig, axes), columns, parameters, limits, tmp_path / "x.png")  # the data
        if split:
            assert sweep_plots.draw_in_two(fig, axes[3 : 3 + len(parameters)], "the figure")
        else:
            fig.canvas.draw()
        drawn[split] = np.asarray(fig.canvas.buffer_rgba()).copy()
    assert np.array_equal(drawn[False], drawn[True])

    fig = _util.agg_figure((4, 3))
    first, second = fig.add_axes((0.1, 0.1, 0.6, 0.6)), fig.add_axes((0.3, 0.3, 0.6, 0.6))
    first.plot([0, 1], [0, 1])
    second.plot([0, 1], [1, 0])
    fig.canvas.draw()
    assert not sweep_plots.draw_in_two(fig, [second], "the figure")


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGINT to the group", "SIGTERM"])
def test_an_interrupted_design_ends_its_figure_worker(tmp_path, how):
    """Interrupted while the worker lays the figure out: exit 130/143, one line, no process left."""
    import time

    from test_hardening import assert_interrupted, session_processes, spawn, wait_for

    proc = spawn(["design", "--axis", "phi", "--arch", "closed", "--out", str(tmp_path)], tmp_path)
    sig = signal.SIGTERM if "SIGTERM" in how else signal.SIGINT
    try:
        wait_for(lambda: len(session_processes(proc.pid)) >= 2, 60, proc)  # the worker is forked
        if "group" in how:
            os.killpg(proc.pid, sig)
        else:
            os.kill(proc.pid, sig)
        t0 = time.perf_counter()
        _, err = proc.communicate(timeout=30)
        elapsed = time.perf_counter() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert_interrupted(proc, sig, elapsed, err, 5)
    assert not (tmp_path / "phi-closed.png").exists()
