"""``compdesign sweep``: batch sweeps over human-operator (or any problem) values.

People differ by far more than one nominal model (docs/references.md §3), so a compensator
is judged over ranges of them:

``sweep evaluate``
    one compensator (a design result's, the problem's reference, or none) on
    every row of a sample table (:mod:`compdesign.model.ranges`), on the exact
    discrete loop. Each chunk of rows is one batch of plants
    (:meth:`~compdesign.analysis.loops.HapticLoop.from_values`) under the batched
    :class:`~compdesign.analysis.evaluation.Evaluator`: the plant response is computed
    per sample and vectorised over frequency.
``sweep design``
    one :func:`compdesign.optimize.design` per grid point: the optimal
    compensator and its band as functions of the swept values (gain scheduling).

Chunks run in-process, on a local process pool or on a Dask cluster, and are
written as they finish so that ``--resume`` continues an interrupted sweep
(:mod:`compdesign.sweep.scheduler`). Outputs next to ``--out X.parquet``:

* ``X.parquet``: one row per sample: ``sample`` (row index), the swept values
  (columns named by their dotted keys, in the problem file's units), the
  figures; the sweep's definition, hash and provenance as JSON under the
  schema-metadata key ``compdesign``;
* ``X.summary.json``: min, 5th percentile, median (and max, mean) of band and
  margins, the fraction meeting each constraint, the worst samples;
* ``X.png``: histograms of band and margins and band against each swept
  value (``sweep design``: the band over the grid, a heat map for two values).

Percentiles are empirical (numpy's ``inverted_cdf``): the q-th percentile is
the smallest sample value with at least q % of the samples at or below it, so it
is always one of the samples, and defined when a margin is infinite (no crossover).

"Constraints met" means stable, |GM| ≥ min_gm_db at every phase crossover and
PM ≥ min_pm_deg at every gain crossover, with the design result's constraints
(or else the problem's ``[design]`` table) and the verification tolerance of
:mod:`compdesign.optimize.result`.

Nothing heavy is imported at module level: ``compdesign --help`` loads this module.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from compdesign._util import FigureWorker, content_hash, exclusive_lock, shown, spare_core
from compdesign.errors import CompdesignError
from compdesign.model.ranges import SampleSpace
from compdesign.sweep.scheduler import ChunkStore, Execution, parquet_bytes, run_chunks

if TYPE_CHECKING:
    import numpy.typing as npt

    from compdesign.model.compensator import Compensator
    from compdesign.model.problem import Problem

#: rows per chunk of ``sweep evaluate`` (measured fastest per row at 150-300 rows: bigger batches build bigger
#: temporaries and get slower, smaller ones repeat the per-batch set-up)
EVALUATE_CHUNK_ROWS = 250
#: grid points per chunk of ``sweep design`` (each design takes about a second)
DESIGN_CHUNK_ROWS = 1
#: rows of ``sweep evaluate --ranges`` unless ``--samples`` says otherwise
DEFAULT_SAMPLES = 1024
PERCENTILE_METHOD: Final = "inverted_cdf"
#: schema of the summary JSON (bumped on incompatible changes)
SUMMARY_SCHEMA_VERSION = 1


# --------------------------------------------------------------------------- plain task values
@dataclass(frozen=True)
class ProblemData:
    """A problem as plain values, rebuilt in each worker: its validated echo, source and name."""

    data: dict
    source: str
    name: str

    @classmethod
    def of(cls, problem: Problem) -> ProblemData:
        return cls(problem.to_dict(), problem.source, problem.name)

    def load(self) -> Problem:
        from compdesign.model.problem import from_dict

        return from_dict(self.data, self.source, self.name)


@dataclass(frozen=True)
class EvaluateTask:
    """One chunk of ``sweep evaluate``.

    Attributes
    ----------
    problem : the base problem
    arch : ``open`` or ``closed``
    compensator : the compensator evaluated on every row (``Compensator(1.0)`` for none)
    min_gm_db, min_pm_deg : the constraints [dB], [deg]
    start : index of the chunk's first row in the sample table
    values : dotted key → (rows,) swept values [the key's unit]
    transparency : the definition of ``band_hz`` (``thesis`` or ``impedance``)
    """

    problem: ProblemData
    arch: str
    compensator: Compensator
    min_gm_db: float
    min_pm_deg: float
    start: int
    values: dict
    transparency: str = "thesis"


@dataclass(frozen=True)
class DesignTask:
    """One chunk of ``sweep design``: a design per row of ``values``."""

    problem: ProblemData
    arch: str
    axis: str
    backend: str
    seed: int
    start: int
    values: dict
    transparency: str = "thesis"
    #: columns z1…zN, p1…pN for N sections (a grid over ``design.sections``: the most of any point;
    #: NaN where a design has fewer), so that every chunk has the same columns
    sections: int = 0


def _rows(values: dict) -> int:
    return len(next(iter(values.values())))


def evaluate_chunk(task: EvaluateTask) -> dict:
    """Figures of one compensator on every row of a chunk: column → (rows,) array.

    Columns: ``sample``, the swept values, ``band_hz`` [Hz] (of the task's
    transparency definition), ``band_thesis_hz`` and ``band_impedance_hz`` [Hz] (both
    definitions), ``capped``, ``dc_db`` [dB], ``gm_db`` (signed, inf if no phase crossover) [dB], ``gm_hz``
    [Hz], ``pm_deg`` (inf if no gain crossover) [deg], ``pm_hz`` [Hz], ``stable``,
    ``spectral_radius``, ``gm_ok``, ``pm_ok``, ``meets_constraints``.
    """
    import numpy as np

    from compdesign.analysis.evaluation import Evaluator
    from compdesign.analysis.loops import TRANSPARENCY_DEFINITIONS
    from compdesign.optimize.result import CONSTRAINT_SLACK

    problem = task.problem.load()
    n = _rows(task.values)
    also = tuple(d for d in TRANSPARENCY_DEFINITIONS if d != task.transparency)
    m = Evaluator.for_values(
        problem, task.arch, "discrete", task.values, transparency=task.transparency, also=also
    ).population(task.compensator, both=True)
    gm_ok = np.abs(m.gm_db) >= task.min_gm_db - CONSTRAINT_SLACK
    pm_ok = m.pm_deg >= task.min_pm_deg - CONSTRAINT_SLACK
    return {
        "sample": np.arange(task.start, task.start + n),
        **task.values,
        "band_hz": m.band_hz,
        **{f"band_{name}_hz": b.band_hz for name, b in m.bands.items()},
        "capped": m.capped,
        "dc_db": m.dc_db,
        "gm_db": m.gm_db,
        "gm_hz": m.gm_hz,
        "pm_deg": m.pm_deg,
        "pm_hz": m.pm_hz,
        "stable": m.stable,
        "spectral_radius": m.abscissa,
        "gm_ok": gm_ok,
        "pm_ok": pm_ok,
        "meets_constraints": m.stable & gm_ok & pm_ok,
    }


def assignments(values: dict, row: int) -> list[str]:
    """``TABLE.KEY=VALUE`` overrides of one row: the exact float (shortest round-trip repr), or the
    integer for an integer key (``design.sections``)."""
    from compdesign.model.problem import value_range

    out = []
    for key, v in values.items():
        x, limits = float(v[row]), value_range(key)
        out.append(f"{key}={int(x)}" if limits is not None and limits.integer and x.is_integer() else f"{key}={x!r}")
    return out


def design_chunk(task: DesignTask) -> dict:
    """One design per row: column → (rows,) array.

    Columns: ``sample``, the swept values, ``gain``, ``z1``…``zn``, ``p1``…``pn``
    [rad/s], then the verified figures on the exact discrete loop: ``band_hz``
    [Hz] (the objective's definition), ``band_thesis_hz`` and ``band_impedance_hz``, ``gm_db`` [dB], ``pm_deg`` [deg] (inf if no crossover),
    ``peak_gain_db`` [dB], ``stable``, ``verified``, ``status``.
    """
    import numpy as np

    from compdesign.optimize import design

    problem = task.problem.load()
    out = []
    for row in range(_rows(task.values)):
        result = design(
            problem.with_overrides(assignments(task.values, row)),
            task.arch,
            backend=task.backend,
            axis=task.axis,
            seed=task.seed,
            transparency=task.transparency,
        )
        c, ver = result.compensator, result.verification
        pad = [float("nan")] * max(0, task.sections - c.sections)
        out.append(
            {
                "gain": c.gain,
                **{f"z{i + 1}": z for i, z in enumerate([*c.zeros, *pad])},
                **{f"p{i + 1}": p for i, p in enumerate([*c.poles, *pad])},
                "band_hz": ver["band_hz"],
                **{f"band_{k}_hz": v for k, v in ver["bands_hz"].items()},
                "gm_db": _inf(ver["gm_db"]),
                "pm_deg": _inf(ver["pm_deg"]),
                "peak_gain_db": ver["peak_gain_db"],
                "stable": ver["stable"],
                "verified": result.verified,
                "status": result.status,
            }
        )
    columns = {k: np.array([r[k] for r in out]) for k in out[0]}
    return {"sample": np.arange(task.start, task.start + len(out)), **task.values, **columns}


def _inf(value: float | None) -> float:
    return float("inf") if value is None else float(value)


# --------------------------------------------------------------------------- outputs
@dataclass(frozen=True)
class SweepPaths:
    """The files of a sweep, all next to the Parquet table."""

    table: Path

    @classmethod
    def of(cls, out: str | Path) -> SweepPaths:
        """The files of ``--out X.parquet``, each checked writable before any work (nothing is created)."""
        from compdesign._util import check_output

        path = Path(out)
        if path.suffix != ".parquet":
            raise CompdesignError(f"--out {shown(out)}: must name a .parquet file")
        paths = cls(path)
        for target in (paths.table, paths.summary, paths.figure):
            check_output(target, "--out", "file")
        check_output(paths.chunks, "--out", "dir")
        return paths

    @property
    def summary(self) -> Path:
        return self.table.with_suffix(".summary.json")

    @property
    def chunks(self) -> Path:
        return self.table.with_suffix(".chunks")

    @property
    def figure(self) -> Path:
        return self.table.with_suffix(".png")


@dataclass(frozen=True)
class SweepRun:
    """A sweep whose table is written: its columns, and what the summary needs.

    Attributes
    ----------
    definition : what defines the rows (hashed; chunk size included)
    digest : sha256 of ``definition``
    space : the sample table's definition
    columns : the table, column → (rows,) array
    paths, store, execution : where its files are and where it ran
    reused : chunks taken from an interrupted run (``--resume``)
    provenance : versions and revision that produced the table
    started : ``time.perf_counter()`` at the start [s]
    """

    definition: dict
    digest: str
    space: SampleSpace
    columns: dict
    paths: SweepPaths
    store: ChunkStore
    execution: Execution
    reused: int
    provenance: dict
    started: float


def _execute(
    definition: dict,
    space: SampleSpace,
    make_task: Callable[[int, dict], EvaluateTask | DesignTask],
    fn: Callable[[Any], dict],
    paths: SweepPaths,
    execution: Execution,
    resume: bool,
    chunk_rows: int,
    label: str,
    started: float,
    imports: tuple[str, ...] = (),
    ready: Callable[[dict], None] | None = None,
) -> SweepRun:
    """Run every chunk (skipping finished ones) and write the table; a pool's workers import
    ``imports`` while the sample table is drawn; ``ready(columns)`` gets the table's columns
    (column → (rows,) array) before it is written (a figure drawn meanwhile).

    The chunk store is left in place: :func:`_finish` removes it once summary and
    figures are written, so a failure before then can still be resumed.
    """
    from compdesign._util import provenance, write_atomic

    definition = {**definition, "chunk_rows": chunk_rows}
    digest = content_hash(definition)
    starts = list(range(0, space.rows, chunk_rows))
    store = ChunkStore(paths.chunks, digest, definition, len(starts))
    store.check(resume)
    rows = {i: min(start + chunk_rows, space.rows) - start for i, start in enumerate(starts)}

    def tasks() -> dict:
        table = space.table()
        return {
            i: make_task(start, {k: v[start : start + rows[i]] for k, v in table.items()})
            for i, start in enumerate(starts)
        }

    reused = run_chunks(fn, tasks, store, execution, rows, label, imports)
    origin = provenance()
    arrow = store.table({**definition, "hash": digest, "provenance": origin}, rows)
    columns = {name: arrow.column(name).to_numpy() for name in arrow.column_names}
    if ready is not None:
        ready(columns)
    write_atomic(paths.table, parquet_bytes(arrow))
    return SweepRun(definition, digest, space, columns, paths, store, execution, reused, origin, started)


#: bytes a sample table holds per row and column, counting its copies (sample table, chunk files, the
#: assembled Arrow table and its NumPy columns) [B]
BYTES_PER_CELL = 8 * 4
#: columns a sweep writes besides the swept values (evaluate: 14; design: up to 10 + 2·MAX_SECTIONS)
RESULT_COLUMNS = 24
#: seconds one row costs one worker, about: sweep evaluate (10,000 rows in about 3 s on 2 cores) and one design
SECONDS_PER_ROW = {"evaluate": 1e-3, "design": 3.0}
#: sweeps expected to take longer than this get a warning [s]
SLOW_SWEEP_S = 600.0


def check_size(kind: str, problem: Problem, space: SampleSpace, chunk_rows: int, execution: Execution) -> None:
    """Before any work: refuse a sweep that cannot fit in memory (exit 2), warn about one that will be slow.

    The table needs ``rows × (swept + RESULT_COLUMNS) × BYTES_PER_CELL``; each worker's
    chunk of the exact discrete loop needs about 8 copies of its (n × n) state matrices, n
    growing by one per sample of transport delay.
    """
    import os

    from compdesign._util import check_memory, warn

    if chunk_rows < 1:
        raise CompdesignError(f"--chunk-size {chunk_rows}: need at least one row per chunk")
    rows = space.rows
    delay_s = max([problem.actuator.delay_s] + [p.high for p in space.parameters if p.key == "actuator.delay_s"])
    states = 12 + int(delay_s / problem.T) + 2
    workers = 1 if execution.scheduler else min(execution.workers or os.cpu_count() or 1, max(1, rows // chunk_rows))
    table_bytes = float(rows) * (len(space.keys) + RESULT_COLUMNS) * BYTES_PER_CELL
    chunk_bytes = float(min(chunk_rows, rows)) * states**2 * 8 * 8 * workers
    what = "--samples" if space.method != "grid" else "--grid"
    check_memory(table_bytes + chunk_bytes, f"{what}: {rows} rows of {chunk_rows} per chunk")
    seconds = rows * SECONDS_PER_ROW[kind] * (1 + states / 100) ** 2 / (workers if not execution.scheduler else 1)
    if seconds > SLOW_SWEEP_S:
        warn(
            f"{rows} rows will take about {seconds / 60:.0f} min here ({'Dask: depends on its workers; ' if execution.scheduler else ''}"
            f"finished chunks are kept: --resume continues after an interruption)"
        )


def check_extremes(problem: Problem, space: SampleSpace) -> None:
    """Each swept value at its low and high end, validated with the rest of the problem (cross-field
    rules such as the delay limit in sampling periods), before any work."""
    for p in space.parameters:
        for end in (p.low, p.high):
            try:
                problem.with_overrides(assignments({p.key: [end]}, 0))
            except CompdesignError as exc:
                raise CompdesignError(f"{p.key} from {p.low:g} to {p.high:g}: {exc}") from None


def percentiles(values: npt.ArrayLike) -> dict:
    """min, 5th percentile, median, max and mean of (N,) values (module docstring)."""
    import numpy as np

    x = np.asarray(values, float)
    p5, p50 = np.percentile(x, [5, 50], method=PERCENTILE_METHOD)
    return {
        "min": float(x.min()),
        "p5": float(p5),
        "median": float(p50),
        "max": float(x.max()),
        "mean": float(x.mean()),
    }


def _sample(columns: dict, keys: list[str], row: int, fields: tuple[str, ...]) -> dict:
    """One row of the table: its sample index, swept values and ``fields``."""

    def plain(v: Any) -> Any:
        return v.item() if hasattr(v, "item") else v

    return {
        "sample": int(columns["sample"][row]),
        "parameters": {k: float(columns[k][row]) for k in keys},
        **{f: plain(columns[f][row]) for f in fields},
    }


def evaluate_summary(columns: dict, space: SampleSpace) -> dict:
    """Figures of a ``sweep evaluate`` table: percentiles, fractions, worst samples."""
    import numpy as np

    bands = {k: columns[k] for k in ("band_thesis_hz", "band_impedance_hz") if k in columns}
    metrics = {
        "band_hz": columns["band_hz"],
        **bands,
        "gm_abs_db": np.abs(columns["gm_db"]),
        "pm_deg": columns["pm_deg"],
    }
    shown = ("band_hz", *bands, "gm_db", "pm_deg", "stable", "meets_constraints")
    return {
        "metrics": {name: percentiles(v) for name, v in metrics.items()},
        "fraction": {k: float(np.mean(columns[k])) for k in ("stable", "gm_ok", "pm_ok", "meets_constraints")},
        "worst": {name: _sample(columns, space.keys, int(np.argmin(v)), shown) for name, v in metrics.items()},
    }


def design_summary(columns: dict, space: SampleSpace) -> dict:
    """Figures of a ``sweep design`` table: band percentiles, fraction verified, worst and best points."""
    import numpy as np

    band = columns["band_hz"]
    shown = tuple(k for k in columns if k not in ("sample", *space.keys))
    bands = {k: percentiles(columns[k]) for k in ("band_thesis_hz", "band_impedance_hz") if k in columns}
    return {
        "metrics": {"band_hz": percentiles(band), **bands},
        "fraction": {"verified": float(np.mean(columns["verified"]))},
        "worst": {"band_hz": _sample(columns, space.keys, int(np.argmin(band)), shown)},
        "best": {"band_hz": _sample(columns, space.keys, int(np.argmax(band)), shown)},
    }


def _finish(run: SweepRun, summary: dict, draw: Callable[[], Path] | None) -> dict:
    """Write the figure (``draw()`` → path; ``None``: no figure) and the summary JSON, remove the chunks.

    Returns the summary.
    """
    from compdesign._util import to_json, write_atomic

    written = [draw()] if draw else []
    summary = {
        "schema_version": SUMMARY_SCHEMA_VERSION,
        "command": run.definition["command"],
        "rows": run.space.rows,
        **summary,
        "definition": run.definition,
        "hash": run.digest,
        "table": str(run.paths.table),
        "summary": str(run.paths.summary),
        "figures": [str(f) for f in written],
        "execution": run.execution.describe(),
        "chunks": {"count": run.store.chunks, "rows": run.definition["chunk_rows"], "reused": run.reused},
        "timings_s": {"total": round(time.perf_counter() - run.started, 3)},
        "provenance": run.provenance,
    }
    write_atomic(run.paths.summary, to_json(summary) + "\n")
    run.store.remove()
    return summary


def _base_definition(kind: str, problem: Problem, arch: str, axis: str, space: SampleSpace) -> dict:
    """What every sweep's rows depend on; an unknown arch or a missing PI loop fails here, before any file."""
    from compdesign import __version__
    from compdesign.analysis.loops import HapticLoop

    HapticLoop.from_problem(problem, arch, "discrete")

    return {
        "command": f"sweep {kind}",
        "compdesign": __version__,
        "axis": axis,
        "arch": arch,
        "problem": {"name": problem.name, "hash": problem.hash, "echo": problem.to_dict()},
        "sampling": space.to_dict(),
    }


def _check_definition(transparency: str) -> None:
    from compdesign.analysis.loops import TRANSPARENCY_DEFINITIONS

    if transparency not in TRANSPARENCY_DEFINITIONS:
        raise CompdesignError(
            f"--transparency {transparency}: unknown definition (known: {', '.join(TRANSPARENCY_DEFINITIONS)})"
        )


def sweep_evaluate(
    problem: Problem,
    arch: str,
    compensator: Compensator | None,
    space: SampleSpace,
    out: str | Path,
    *,
    axis: str | None = None,
    label: str = "",
    constraints: dict | None = None,
    execution: Execution = Execution(),
    chunk_rows: int = EVALUATE_CHUNK_ROWS,
    resume: bool = False,
    plot: bool = True,
    transparency: str = "thesis",
) -> dict:
    """Evaluate one compensator on every row of ``space``; write table, summary and figures.

    Parameters
    ----------
    problem : the base Problem; the swept values replace its own
    arch : ``open`` or ``closed``
    compensator : the compensator, ``None`` for the uncompensated architecture
    space : the sample table; its keys must be in :data:`compdesign.model.problem.SWEEPABLE`
    out : the Parquet table ``X.parquet`` (see the module docstring for the other files)
    axis : name recorded in the outputs (default: the problem's name)
    label : where the compensator came from (``none``, ``reference``, ``design FILE``), for the summary
    constraints : ``min_gm_db`` [dB] and ``min_pm_deg`` [deg] (default: the problem's ``[design]``)
    execution, chunk_rows, resume : where chunks run, their size, and whether to reuse finished ones
    plot : write the figures
    transparency : the definition of ``band_hz`` (``thesis`` or ``impedance``); both bands are tabulated

    Returns
    -------
    the summary, as written to ``X.summary.json``
    """
    from compdesign.model.compensator import Compensator

    started = time.perf_counter()
    paths = SweepPaths.of(out)
    axis = axis or problem.name
    cons = constraints or {"min_gm_db": problem.design.min_gm_db, "min_pm_deg": problem.design.min_pm_deg}
    min_gm_db, min_pm_deg = float(cons["min_gm_db"]), float(cons["min_pm_deg"])
    _check_definition(transparency)
    definition = {
        **_base_definition("evaluate", problem, arch, axis, space),
        "loop": "discrete",
        "transparency": transparency,
        "compensator": compensator.to_dict() if compensator else None,
        "constraints": {"min_gm_db": min_gm_db, "min_pm_deg": min_pm_deg, "stable": True},
    }
    data, comp = ProblemData.of(problem), compensator or Compensator(1.0)

    def make_task(start: int, values: dict) -> EvaluateTask:
        return EvaluateTask(data, arch, comp, min_gm_db, min_pm_deg, start, values, transparency)

    what = "no compensator" if compensator is None else f"C(s) = {compensator.zpk_string()}"
    title = f"{axis} · {arch} · {what} · {space.rows} samples ({space.name}, {space.method})"

    check_extremes(problem, space)
    check_size("evaluate", problem, space, chunk_rows, execution)
    # matplotlib is imported and the figure laid out in a worker while the rows are evaluated; with a spare core
    # (a command's own process) the worker draws the last panels in a second process at the end
    figure = None
    if plot:
        from compdesign.sweep.plots import evaluate_canvas

        figure = FigureWorker(lambda: evaluate_canvas(len(space.parameters), title), f"--out {shown(paths.figure)}")

    def draw(columns: dict) -> None:  # the figure is drawn while the table and the summary are written
        from compdesign.sweep.plots import draw_evaluate_sweep

        assert figure is not None
        figure.submit(
            draw_evaluate_sweep, columns, space.parameters, definition["constraints"], paths.figure, spare_core()
        )

    with figure or nullcontext(), exclusive_lock(paths.table, "--out"):
        run = _execute(
            definition,
            space,
            make_task,
            evaluate_chunk,
            paths,
            execution,
            resume,
            chunk_rows,
            f"sweep {axis}/{arch}",
            started,
            ("compdesign.analysis.evaluation", "compdesign.optimize.result"),
            draw if figure else None,
        )
        summary = {
            "compensator_source": label or ("none" if compensator is None else "given"),
            **evaluate_summary(run.columns, space),
        }
        return _finish(run, summary, figure.result if figure else None)


def sweep_design(
    problem: Problem,
    arch: str,
    space: SampleSpace,
    out: str | Path,
    *,
    axis: str | None = None,
    backend: str = "auto",
    seed: int = 0,
    execution: Execution = Execution(),
    chunk_rows: int = DESIGN_CHUNK_ROWS,
    resume: bool = False,
    plot: bool = True,
    transparency: str = "thesis",
) -> dict:
    """One design per row of ``space`` (a grid); write table, summary and the band map.

    Every grid point's problem is built and validated before anything runs, so
    bad values write nothing. Design settings come from the problem's ``[design]``
    table (``--set design.KEY=…``); ``backend``, ``seed`` and ``transparency`` (the objective) as in
    :func:`compdesign.optimize.design`.
    """
    from compdesign.optimize import BACKENDS

    started = time.perf_counter()
    paths = SweepPaths.of(out)
    axis = axis or problem.name
    if backend not in BACKENDS:
        raise CompdesignError(f"--backend {backend}: unknown backend (known: {', '.join(BACKENDS)})")
    check_size("design", problem, space, chunk_rows, execution)
    table = space.table()
    sections = max(problem.with_overrides(assignments(table, row)).design.sections for row in range(space.rows))
    _check_definition(transparency)
    definition = {
        **_base_definition("design", problem, arch, axis, space),
        "backend": backend,
        "seed": seed,
        "transparency": transparency,
    }
    data = ProblemData.of(problem)

    def make_task(start: int, values: dict) -> DesignTask:
        return DesignTask(data, arch, axis, backend, seed, start, values, transparency, sections)

    title = f"{axis} · {arch} · optimal designs on a {' × '.join(map(str, space.points))} grid ({backend})"

    with exclusive_lock(paths.table, "--out"):
        run = _execute(
            definition,
            space,
            make_task,
            design_chunk,
            paths,
            execution,
            resume,
            chunk_rows,
            f"design {axis}/{arch}",
            started,
            ("compdesign.optimize",),
        )

        def draw() -> Path:
            from compdesign.sweep.plots import plot_design_sweep

            return plot_design_sweep(run.columns, space.parameters, space.points, paths.figure, title)

        return _finish(run, design_summary(run.columns, space), draw if plot else None)
