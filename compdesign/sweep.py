"""``compdesign sweep``: batch sweeps over human-operator (or any problem) values (issue 6).

People differ by far more than one nominal model (facts.md §3), so a compensator
is judged over ranges of them:

``sweep evaluate``
    one compensator (a design result's, the problem's reference, or none) on
    every row of a sample table (:mod:`compdesign.ranges`), on the exact
    discrete loop. Each chunk of rows is one batch of plants
    (:meth:`~compdesign.loops.HapticLoop.from_values`) under the batched
    :class:`~compdesign.evaluation.Evaluator`: the plant response is computed
    per sample and vectorised over frequency.
``sweep design``
    one :func:`compdesign.optimize.design` per grid point: the optimal
    compensator and its band as functions of the swept values (gain scheduling).

Chunks run in-process, on a local process pool or on a Dask cluster, and are
written as they finish so that ``--resume`` continues an interrupted sweep
(:mod:`compdesign.scheduler`). Outputs next to ``--out X.parquet``:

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

import argparse
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import CompdesignError
from .ranges import SAMPLERS, SampleSpace
from .scheduler import ChunkStore, Execution, parquet_bytes, run_chunks

if TYPE_CHECKING:
    from .compensator import Compensator

#: rows per chunk of ``sweep evaluate`` (measured fastest per row at 150-300 rows: bigger batches build bigger
#: temporaries and get slower, smaller ones repeat the per-batch set-up)
EVALUATE_CHUNK_ROWS = 250
#: grid points per chunk of ``sweep design`` (each design takes about a second)
DESIGN_CHUNK_ROWS = 1
#: rows of ``sweep evaluate --ranges`` unless ``--samples`` says otherwise
DEFAULT_SAMPLES = 1024
PERCENTILE_METHOD = "inverted_cdf"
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
    def of(cls, problem) -> "ProblemData":
        return cls(problem.to_dict(), problem.source, problem.name)

    def load(self):
        from .problem import from_dict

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
    """

    problem: ProblemData
    arch: str
    compensator: Compensator
    min_gm_db: float
    min_pm_deg: float
    start: int
    values: dict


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


def _rows(values: dict) -> int:
    return len(next(iter(values.values())))


def evaluate_chunk(task: EvaluateTask) -> dict:
    """Figures of one compensator on every row of a chunk: column → (rows,) array.

    Columns: ``sample``, the swept values, ``band_hz`` [Hz], ``capped``,
    ``dc_db`` [dB], ``gm_db`` (signed, inf if no phase crossover) [dB], ``gm_hz``
    [Hz], ``pm_deg`` (inf if no gain crossover) [deg], ``pm_hz`` [Hz], ``stable``,
    ``spectral_radius``, ``gm_ok``, ``pm_ok``, ``meets_constraints``.
    """
    import numpy as np

    from .evaluation import Evaluator
    from .optimize.result import VERIFY_TOL

    problem = task.problem.load()
    n = _rows(task.values)
    m = Evaluator.for_values(problem, task.arch, "discrete", task.values).population(task.compensator)
    gm_ok = np.abs(m.gm_db) >= task.min_gm_db - VERIFY_TOL
    pm_ok = m.pm_deg >= task.min_pm_deg - VERIFY_TOL
    return {"sample": np.arange(task.start, task.start + n), **task.values,
            "band_hz": m.band_hz, "capped": m.capped, "dc_db": m.dc_db, "gm_db": m.gm_db, "gm_hz": m.gm_hz,
            "pm_deg": m.pm_deg, "pm_hz": m.pm_hz, "stable": m.stable, "spectral_radius": m.abscissa,
            "gm_ok": gm_ok, "pm_ok": pm_ok, "meets_constraints": m.stable & gm_ok & pm_ok}


def assignments(values: dict, row: int) -> list[str]:
    """``TABLE.KEY=VALUE`` overrides of one row (shortest round-trip repr: the exact float)."""
    return [f"{key}={float(v[row])!r}" for key, v in values.items()]


def design_chunk(task: DesignTask) -> dict:
    """One design per row: column → (rows,) array.

    Columns: ``sample``, the swept values, ``gain``, ``z1``…``zn``, ``p1``…``pn``
    [rad/s], then the verified figures on the exact discrete loop: ``band_hz``
    [Hz], ``gm_db`` [dB], ``pm_deg`` [deg] (inf if no crossover),
    ``peak_gain_db`` [dB], ``stable``, ``verified``, ``status``.
    """
    import numpy as np

    from .optimize import design

    problem = task.problem.load()
    out = []
    for row in range(_rows(task.values)):
        result = design(problem.with_overrides(assignments(task.values, row)), task.arch, backend=task.backend,
                        axis=task.axis, seed=task.seed)
        c, ver = result.compensator, result.verification
        out.append({"gain": c.gain, **{f"z{i + 1}": z for i, z in enumerate(c.zeros)},
                    **{f"p{i + 1}": p for i, p in enumerate(c.poles)},
                    "band_hz": ver["band_hz"], "gm_db": _inf(ver["gm_db"]), "pm_deg": _inf(ver["pm_deg"]),
                    "peak_gain_db": ver["peak_gain_db"], "stable": ver["stable"], "verified": result.verified,
                    "status": result.status})
    columns = {k: np.array([r[k] for r in out]) for k in out[0]}
    return {"sample": np.arange(task.start, task.start + len(out)), **task.values, **columns}


def _inf(value) -> float:
    return float("inf") if value is None else float(value)


# --------------------------------------------------------------------------- outputs
@dataclass(frozen=True)
class SweepPaths:
    """The files of a sweep, all next to the Parquet table."""

    table: Path

    @classmethod
    def of(cls, out: str | Path) -> "SweepPaths":
        path = Path(out)
        if path.suffix != ".parquet":
            raise CompdesignError(f"--out {out}: must name a .parquet file")
        if path.is_dir():
            raise CompdesignError(f"--out {out}: is a folder")
        return cls(path)

    @property
    def summary(self) -> Path:
        return self.table.with_suffix(".summary.json")

    @property
    def chunks(self) -> Path:
        return self.table.with_suffix(".chunks")

    @property
    def figure(self) -> Path:
        return self.table.with_suffix(".png")


def definition_hash(definition: dict) -> str:
    """sha256 of the canonical JSON of a sweep's definition."""
    return hashlib.sha256(json.dumps(definition, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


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


def _execute(definition: dict, space: SampleSpace, make_task, fn, paths: SweepPaths, execution: Execution,
             resume: bool, chunk_rows: int, label: str, started: float) -> SweepRun:
    """Run every chunk (skipping finished ones) and write the table.

    The chunk store is left in place: :func:`_finish` removes it once summary and
    figures are written, so a failure before then can still be resumed.
    """
    from .optimize.result import provenance
    from .report import write_atomic

    if chunk_rows < 1:
        raise CompdesignError(f"--chunk-size {chunk_rows}: need at least one row per chunk")
    definition = {**definition, "chunk_rows": chunk_rows}
    digest = definition_hash(definition)
    starts = list(range(0, space.rows, chunk_rows))
    store = ChunkStore(paths.chunks, digest, definition, len(starts))
    store.check(resume)
    table = space.table()
    tasks, rows = {}, {}
    for i, start in enumerate(starts):
        stop = min(start + chunk_rows, space.rows)
        tasks[i] = make_task(start, {k: v[start:stop] for k, v in table.items()})
        rows[i] = stop - start
    reused = run_chunks(fn, tasks, store, execution, rows, label)
    origin = provenance()
    arrow = store.table({**definition, "hash": digest, "provenance": origin})
    write_atomic(paths.table, parquet_bytes(arrow))
    columns = {name: arrow.column(name).to_numpy() for name in arrow.column_names}
    return SweepRun(definition, digest, space, columns, paths, store, execution, reused, origin, started)


def percentiles(values) -> dict:
    """min, 5th percentile, median, max and mean of (N,) values (module docstring)."""
    import numpy as np

    x = np.asarray(values, float)
    p5, p50 = np.percentile(x, [5, 50], method=PERCENTILE_METHOD)
    return {"min": float(x.min()), "p5": float(p5), "median": float(p50), "max": float(x.max()),
            "mean": float(x.mean())}


def _sample(columns: dict, keys: list[str], row: int, fields: tuple[str, ...]) -> dict:
    """One row of the table: its sample index, swept values and ``fields``."""
    def plain(v):
        return v.item() if hasattr(v, "item") else v

    return {"sample": int(columns["sample"][row]), "parameters": {k: float(columns[k][row]) for k in keys},
            **{f: plain(columns[f][row]) for f in fields}}


def evaluate_summary(columns: dict, space: SampleSpace) -> dict:
    """Figures of a ``sweep evaluate`` table: percentiles, fractions, worst samples."""
    import numpy as np

    metrics = {"band_hz": columns["band_hz"], "gm_abs_db": np.abs(columns["gm_db"]), "pm_deg": columns["pm_deg"]}
    shown = ("band_hz", "gm_db", "pm_deg", "stable", "meets_constraints")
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
    return {
        "metrics": {"band_hz": percentiles(band)},
        "fraction": {"verified": float(np.mean(columns["verified"]))},
        "worst": {"band_hz": _sample(columns, space.keys, int(np.argmin(band)), shown)},
        "best": {"band_hz": _sample(columns, space.keys, int(np.argmax(band)), shown)},
    }


def _finish(run: SweepRun, summary: dict, draw) -> dict:
    """Write the figure (``draw(run)`` → path; ``None``: no figure) and the summary JSON, remove the chunks.

    Returns the summary.
    """
    from .report import to_json, write_atomic

    written = [draw(run)] if draw else []
    summary = {"schema_version": SUMMARY_SCHEMA_VERSION, "command": run.definition["command"],
               "rows": run.space.rows, **summary, "definition": run.definition, "hash": run.digest,
               "table": str(run.paths.table), "summary": str(run.paths.summary),
               "figures": [str(f) for f in written],
               "execution": run.execution.describe(),
               "chunks": {"count": run.store.chunks, "rows": run.definition["chunk_rows"], "reused": run.reused},
               "timings_s": {"total": round(time.perf_counter() - run.started, 3)}, "provenance": run.provenance}
    write_atomic(run.paths.summary, to_json(summary) + "\n")
    run.store.remove()
    return summary


def _base_definition(kind: str, problem, arch: str, axis: str, space: SampleSpace) -> dict:
    """What every sweep's rows depend on; an unknown arch or a missing PI loop fails here, before any file."""
    from . import __version__
    from .loops import HapticLoop

    HapticLoop.from_problem(problem, arch, "discrete")

    return {"command": f"sweep {kind}", "compdesign": __version__, "axis": axis, "arch": arch,
            "problem": {"name": problem.name, "hash": problem.hash, "echo": problem.to_dict()},
            "sampling": space.to_dict()}


def sweep_evaluate(problem, arch: str, compensator: Compensator | None, space: SampleSpace, out: str | Path, *,
                   axis: str | None = None, label: str = "", constraints: dict | None = None,
                   execution: Execution = Execution(), chunk_rows: int = EVALUATE_CHUNK_ROWS, resume: bool = False,
                   plot: bool = True) -> dict:
    """Evaluate one compensator on every row of ``space``; write table, summary and figures.

    Parameters
    ----------
    problem : the base Problem; the swept values replace its own
    arch : ``open`` or ``closed``
    compensator : the compensator, ``None`` for the uncompensated architecture
    space : the sample table; its keys must be in :data:`compdesign.loops.SWEEPABLE`
    out : the Parquet table ``X.parquet`` (see the module docstring for the other files)
    axis : name recorded in the outputs (default: the problem's name)
    label : where the compensator came from (``none``, ``reference``, ``design FILE``), for the summary
    constraints : ``min_gm_db`` [dB] and ``min_pm_deg`` [deg] (default: the problem's ``[design]``)
    execution, chunk_rows, resume : where chunks run, their size, and whether to reuse finished ones
    plot : write the figures

    Returns
    -------
    the summary, as written to ``X.summary.json``
    """
    from .compensator import Compensator

    started = time.perf_counter()
    paths = SweepPaths.of(out)
    axis = axis or problem.name
    cons = constraints or {"min_gm_db": problem.design.min_gm_db, "min_pm_deg": problem.design.min_pm_deg}
    min_gm_db, min_pm_deg = float(cons["min_gm_db"]), float(cons["min_pm_deg"])
    definition = {**_base_definition("evaluate", problem, arch, axis, space), "loop": "discrete",
                  "compensator": compensator.to_dict() if compensator else None,
                  "constraints": {"min_gm_db": min_gm_db, "min_pm_deg": min_pm_deg, "stable": True}}
    data, comp = ProblemData.of(problem), compensator or Compensator(1.0)

    def make_task(start, values):
        return EvaluateTask(data, arch, comp, min_gm_db, min_pm_deg, start, values)

    run = _execute(definition, space, make_task, evaluate_chunk, paths, execution, resume, chunk_rows,
                   f"sweep {axis}/{arch}", started)
    what = "no compensator" if compensator is None else f"C(s) = {compensator.zpk_string()}"
    title = f"{axis} · {arch} · {what} · {space.rows} samples ({space.name}, {space.method})"

    def draw(run: SweepRun) -> Path:
        from .sweep_plots import plot_evaluate_sweep

        return plot_evaluate_sweep(run.columns, space.parameters, definition["constraints"], paths.figure, title)

    summary = {"compensator_source": label or ("none" if compensator is None else "given"),
               **evaluate_summary(run.columns, space)}
    return _finish(run, summary, draw if plot else None)


def sweep_design(problem, arch: str, space: SampleSpace, out: str | Path, *, axis: str | None = None,
                 backend: str = "auto", seed: int = 0, execution: Execution = Execution(),
                 chunk_rows: int = DESIGN_CHUNK_ROWS, resume: bool = False, plot: bool = True) -> dict:
    """One design per row of ``space`` (a grid); write table, summary and the band map.

    Every grid point's problem is built and validated before anything runs, so
    bad values write nothing. Design settings come from the problem's ``[design]``
    table (``--set design.KEY=…``); ``backend`` and ``seed`` as in :func:`compdesign.optimize.design`.
    """
    from .optimize import BACKENDS

    started = time.perf_counter()
    paths = SweepPaths.of(out)
    axis = axis or problem.name
    if backend not in BACKENDS:
        raise CompdesignError(f"--backend {backend}: unknown backend (known: {', '.join(BACKENDS)})")
    table = space.table()
    for row in range(space.rows):
        problem.with_overrides(assignments(table, row))
    definition = {**_base_definition("design", problem, arch, axis, space), "backend": backend, "seed": seed}
    data = ProblemData.of(problem)

    def make_task(start, values):
        return DesignTask(data, arch, axis, backend, seed, start, values)

    run = _execute(definition, space, make_task, design_chunk, paths, execution, resume, chunk_rows,
                   f"design {axis}/{arch}", started)
    title = f"{axis} · {arch} · optimal designs on a {' × '.join(map(str, space.points))} grid ({backend})"

    def draw(run: SweepRun) -> Path:
        from .sweep_plots import plot_design_sweep

        return plot_design_sweep(run.columns, space.parameters, space.points, paths.figure, title)

    return _finish(run, design_summary(run.columns, space), draw if plot else None)


# --------------------------------------------------------------------------- text output
def _stat_line(name: str, s: dict) -> str:
    from .report import fmt

    return (f"  {name:9s} min {fmt(s['min'], '.3f'):>8s}   p5 {fmt(s['p5'], '.3f'):>8s}   "
            f"median {fmt(s['median'], '.3f'):>8s}   max {fmt(s['max'], '.3f'):>8s}")


def format_summary(summary: dict) -> str:
    """The readable report of ``compdesign sweep evaluate|design``."""
    d = summary["definition"]
    s = d["sampling"]
    how = (f"{s['name']}, {s['method']}, seed {s['seed']}" if s["method"] != "grid" else
           "grid " + " × ".join(f"{p['key']} {p['low']:g}..{p['high']:g} ({n})"
                                for p, n in zip(s["parameters"], s["points"])))
    lines = [f"{summary['command']} · axis {d['axis']} · arch {d['arch']} · {summary['rows']} rows ({how})"]
    names = {"band_hz": "band Hz", "gm_abs_db": "|GM| dB", "pm_deg": "PM deg"}
    if summary["command"] == "sweep evaluate":
        from .compensator import Compensator

        comp, source = d["compensator"], summary["compensator_source"]
        lines.append("  compensator: " + (source if comp is None else f"{Compensator(**comp).zpk_string()} ({source})"))
    lines += [_stat_line(names[k], v) for k, v in summary["metrics"].items()]
    frac = summary["fraction"]
    if "meets_constraints" in frac:
        c = d["constraints"]
        lines.append(f"  stable {frac['stable']:.1%} · |GM| ≥ {c['min_gm_db']:g} dB {frac['gm_ok']:.1%} · "
                     f"PM ≥ {c['min_pm_deg']:g}° {frac['pm_ok']:.1%} · "
                     f"all constraints {frac['meets_constraints']:.1%}")
    else:
        lines.append(f"  verified designs {frac['verified']:.1%}")
    worst = summary["worst"]["band_hz"]
    params = ", ".join(f"{k}={v:.4g}" for k, v in worst["parameters"].items())
    lines.append(f"  narrowest band {worst['band_hz']:.3f} Hz at sample {worst['sample']}: {params}")
    chunks = summary["chunks"]
    reused = f", {chunks['reused']} reused (--resume)" if chunks["reused"] else ""
    lines.append(f"  {summary['execution']}, {chunks['count']} chunks{reused}, {summary['timings_s']['total']:.2f} s")
    lines += [f"  wrote {p}" for p in (summary["table"], summary["summary"], *summary["figures"])]
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI
def read_design(path: str, arch: str) -> tuple[Compensator, dict | None]:
    """The compensator (and constraints, if any) of a design result JSON, for ``--arch arch``."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CompdesignError(f"--design {path}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CompdesignError(f"--design {path}: not a design result JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("compensator"), dict):
        raise CompdesignError(f"--design {path}: no \"compensator\" object {{gain, zeros, poles}}")
    if data.get("arch") != arch:
        raise CompdesignError(f"--design {path}: designed for --arch {data.get('arch')}, not {arch}")
    from .compensator import Compensator

    c = data["compensator"]
    missing = [k for k in ("gain", "zeros", "poles") if k not in c]
    if missing:
        raise CompdesignError(f"--design {path}: compensator.{missing[0]}: missing")
    comp = Compensator.from_values(c["gain"], c["zeros"], c["poles"], f"{path}: compensator")
    cons = data.get("constraints")
    if cons is None:
        return comp, None
    ok = isinstance(cons, dict) and all(isinstance(cons.get(k), (int, float)) and not isinstance(cons.get(k), bool)
                                        for k in ("min_gm_db", "min_pm_deg"))
    if not ok:
        raise CompdesignError(f"--design {path}: constraints must hold numbers min_gm_db and min_pm_deg")
    return comp, {"min_gm_db": float(cons["min_gm_db"]), "min_pm_deg": float(cons["min_pm_deg"])}


def _execution(args) -> Execution:
    return Execution(workers=args.workers, scheduler=args.scheduler, progress=not (args.quiet or args.json))


def _grid(args, allowed) -> SampleSpace:
    from .ranges import parse_grid

    return SampleSpace.grid([parse_grid(text, allowed) for text in args.grid])


def _print(args, summary: dict) -> None:
    from .report import to_json

    if args.json:
        print(to_json(summary))
    elif not args.quiet:
        print(format_summary(summary))


def cmd_evaluate(args) -> int:
    from .cli import axis_name, load_from_args
    from .loops import SWEEPABLE
    from .ranges import load_ranges

    problem = load_from_args(args)
    if args.grid:
        if args.samples is not None or args.seed is not None or args.sampler is not None:
            raise CompdesignError("--samples, --seed and --sampler go with --ranges, not --grid")
        space = _grid(args, SWEEPABLE)
    else:
        rng = load_ranges(args.ranges, SWEEPABLE)
        space = SampleSpace(rng.name, rng.parameters, args.sampler or "sobol",
                            DEFAULT_SAMPLES if args.samples is None else args.samples,
                            0 if args.seed is None else args.seed)
    constraints = None
    if args.design:
        comp, constraints = read_design(args.design, args.arch)
        label = f"design {args.design}"
    elif args.compensator == "reference":
        comp, label = problem.reference(args.arch), "reference"
    else:
        comp, label = None, "none"
    axis = axis_name(args, problem)
    out = args.out or f"results/sweep-{axis}-{args.arch}.parquet"
    summary = sweep_evaluate(problem, args.arch, comp, space, out, axis=axis, label=label, constraints=constraints,
                             execution=_execution(args), chunk_rows=args.chunk_size,
                             resume=args.resume, plot=args.plot)
    _print(args, summary)
    return 0


def cmd_design(args) -> int:
    from .cli import axis_name, load_from_args
    from .problem import SCHEMA

    problem = load_from_args(args)
    space = _grid(args, [f"{table}.{key}" for table, fields in SCHEMA.items() for key in fields])
    axis = axis_name(args, problem)
    out = args.out or f"results/sweep-design-{axis}-{args.arch}.parquet"
    summary = sweep_design(problem, args.arch, space, out, axis=axis, backend=args.backend, seed=args.seed,
                           execution=_execution(args), chunk_rows=args.chunk_size,
                           resume=args.resume, plot=args.plot)
    _print(args, summary)
    return 0


def _run_args(p: argparse.ArgumentParser, chunk_rows: int, default_out: str) -> None:
    """Outputs, execution, resume and verbosity: the same on both sweep commands."""
    p.add_argument("--out", metavar="X.parquet",
                   help=f"the table; X.summary.json and X.png go next to it (default {default_out})")
    p.add_argument("--chunk-size", type=int, default=chunk_rows, metavar="ROWS",
                   help=f"rows per chunk: the unit of parallel work and of --resume (default {chunk_rows})")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help="local worker processes (default: every core; 1 runs in this process)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="run the chunks on this Dask distributed scheduler instead")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted sweep: reuse the finished chunks in X.chunks/ (same sweep only)")
    p.add_argument("--plot", action=argparse.BooleanOptionalAction, default=True,
                   help="write the figure X.png next to the table (default on)")
    quiet = p.add_mutually_exclusive_group()
    quiet.add_argument("--json", action="store_true", help="print the summary JSON (no progress bar)")
    quiet.add_argument("--quiet", action="store_true", help="print nothing, no progress bar")


def add_parser(sub) -> None:
    """Register ``compdesign sweep evaluate|design`` on the CLI's subparsers."""
    from .cli import add_problem_args

    top = sub.add_parser("sweep", help="evaluate or design over ranges of human-operator (or any) values",
                         description="Batch sweeps over problem values, e.g. the human operator's impedance "
                                     "(problems/human-ranges.toml). 'evaluate' checks one compensator on every "
                                     "sample; 'design' optimises one compensator per grid point.")
    commands = top.add_subparsers(dest="sweep_command", metavar="COMMAND", parser_class=type(top))
    commands.required = True
    fmt = argparse.RawDescriptionHelpFormatter

    p = commands.add_parser(
        "evaluate", help="one compensator on every sample: band, margins, constraints",
        description="Evaluate one compensator (--design RESULT.json, or --compensator none|reference) on every "
                    "sample of a named range (Sobol or Latin-hypercube, seeded) or of a grid, on the exact "
                    "discrete loop. Writes a Parquet table (one row per sample: the swept values, band_hz, gm_db, "
                    "pm_deg, stable, gm_ok, pm_ok, meets_constraints), X.summary.json (min, 5th percentile, "
                    "median, fractions meeting the constraints, worst samples) and X.png (histograms of band and "
                    "margins, band against each swept value).",
        epilog="example: compdesign sweep evaluate --axis phi --arch closed --design results/phi-closed.json \\\n"
               "           --ranges thesis-neighbourhood --samples 10000 --seed 1 "
               "--out results/sweep-phi-closed.parquet\n"
               "ranges: NAME from problems/human-ranges.toml (thesis-neighbourhood, literature) or FILE:NAME;\n"
               "grid: KEY=LOW:HIGH:N[:log|lin], log (geometric) by default when LOW > 0",
        formatter_class=fmt)
    add_problem_args(p)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--design", metavar="RESULT.json", help="the compensator of a design result (same --arch)")
    which.add_argument("--compensator", choices=("none", "reference"), default="none",
                       help="none: C = 1 (default); reference: the problem's [reference.ARCH]")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--ranges", metavar="NAME|FILE:NAME", help="a named range of parameters to sample")
    source.add_argument("--grid", action="append", metavar="KEY=LOW:HIGH:N",
                        help="a grid axis instead of --ranges (repeatable; the first varies slowest)")
    p.add_argument("--samples", type=int, help=f"rows drawn from --ranges (default {DEFAULT_SAMPLES})")
    p.add_argument("--seed", type=int, help="seed of the sampler (default 0)")
    p.add_argument("--sampler", choices=SAMPLERS, help="sobol: scrambled Sobol (default); lhs: Latin hypercube")
    _run_args(p, EVALUATE_CHUNK_ROWS, "results/sweep-AXIS-ARCH.parquet")
    p.set_defaults(func=cmd_evaluate)

    p = commands.add_parser(
        "design", help="one optimal design per grid point: gain-scheduling data",
        description="Run compdesign design at every point of a grid of problem values. Writes a Parquet table "
                    "(the grid values, the compensator gain, z1..zn, p1..pn [rad/s], and its verified band_hz, "
                    "gm_db, pm_deg, peak_gain_db, stable, verified), X.summary.json and X.png (the band over the "
                    "grid, a heat map for two parameters). Design settings come from the problem's [design] table "
                    "(--set design.min_pm_deg=50).",
        epilog="example: compdesign sweep design --axis phi --arch closed --grid human.kf=20:1000:8 "
               "--grid human.ba=5:120:6",
        formatter_class=fmt)
    add_problem_args(p)
    p.add_argument("--grid", action="append", required=True, metavar="KEY=LOW:HIGH:N[:log|lin]",
                   help="a grid axis over any problem value (repeatable; the first varies slowest)")
    p.add_argument("--backend", default="auto", help="design backend (default auto; see compdesign design)")
    p.add_argument("--seed", type=int, default=0, help="seed of every design (default 0)")
    _run_args(p, DESIGN_CHUNK_ROWS, "results/sweep-design-AXIS-ARCH.parquet")
    p.set_defaults(func=cmd_design)
