"""Experiment logs: one table per trial, simulated or from a real device.

Schema (one row per sample, uniform sampling, SI units; README "Log schema"):

====== ===== ============================================================================
column unit  meaning
====== ===== ============================================================================
t_s    s     sample instant, strictly increasing, uniform
x_m_m  m     manipulator (handle) position as sensed: what the environment uses
x_h_m  m     the human's arm position (simulation only; optional in device logs)
f_h_n  N     contact force as sensed: the force of the handle on the finger (eq. 2-1)
f_d_n  N     environment force F_d = Z_e·x computed by the controller
u_n    N     force command sent to the actuator
x_hv_m m     the human's voluntary motion (simulation only; optional in device logs)
inject m|N   signal injected at the loop break point B [m] (loop-noise, sine), the force
             reference [N] (force-square), 0 otherwise
====== ===== ============================================================================

A log folder holds ``trial-NNN.parquet`` (or ``.csv`` with a header row, any names ending
in .parquet/.csv) and optionally ``simulation.json`` (what made them). Every trial must
have the same sampling period.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from compdesign.errors import CompdesignError

if TYPE_CHECKING:
    from compdesign.measure.simulate import Simulation

#: every log column, in order, with its unit
SCHEMA = {
    "t_s": "s",
    "x_m_m": "m",
    "x_h_m": "m",
    "f_h_n": "N",
    "f_d_n": "N",
    "u_n": "N",
    "x_hv_m": "m",
    "inject": "m or N",
}
REQUIRED = ("t_s", "x_m_m", "f_h_n", "f_d_n", "u_n", "inject")
OPTIONAL = ("x_h_m", "x_hv_m")
#: sample intervals may differ from their mean by this fraction of T (timestamps written with rounding)
UNIFORM_RTOL = 1e-3
#: trials must share the sampling period to this relative tolerance
RATE_RTOL = 1e-6
META_NAME = "simulation.json"


class LogError(CompdesignError):
    """A log that cannot be measured (exit 2)."""


@dataclass(frozen=True)
class Trial:
    """One validated log.

    Attributes
    ----------
    source : file name, for messages
    columns : name → (N,) float64, the required columns and those optional ones present
    sample_period_s : T [s], from the time column
    """

    source: str
    columns: dict
    sample_period_s: float

    @property
    def samples(self) -> int:
        return self.columns["t_s"].size


@dataclass(frozen=True)
class LogSet:
    """The trials of one experiment and its ``simulation.json`` (``None`` for device logs)."""

    folder: str
    trials: tuple[Trial, ...]
    meta: dict | None = field(default=None)

    @property
    def sample_period_s(self) -> float:
        return self.trials[0].sample_period_s

    def signal(self, name: str) -> list[np.ndarray]:
        """One column of every trial."""
        return [t.columns[name] for t in self.trials]


def write_logs(sim: Simulation, folder: str | Path, meta: dict) -> list[Path]:
    """Write each trial of a :class:`~compdesign.measure.simulate.Simulation` as Parquet and the
    ``simulation.json`` beside them, atomically; returns the paths."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    from compdesign._util import to_json, write_atomic

    folder = Path(folder)
    paths = []
    names = []
    for i in range(sim.trials):
        cols = sim.trial_columns(i)
        table = pa.table({name: pa.array(np.asarray(cols[name], float)) for name in SCHEMA})
        buf = io.BytesIO()
        pq.write_table(table, buf)
        name = f"trial-{i + 1:03d}.parquet"
        paths.append(write_atomic(folder / name, buf.getvalue()))
        names.append(name)
    meta = {**meta, "files": names, "columns": SCHEMA}
    paths.append(write_atomic(folder / META_NAME, to_json(meta) + "\n"))
    return paths


def read_logs(path: str | Path, needed: tuple[str, ...] = REQUIRED) -> LogSet:
    """Read and validate a log folder (or one log file).

    Raises :class:`LogError` (one line, naming the file) on: no logs, unreadable files, a
    missing column of ``needed``, non-numeric values, NaN or infinite values, time that is not
    strictly increasing or not uniform, fewer than two samples, or trials sampled at
    different rates.
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in (".parquet", ".csv") and not p.name.startswith("."))
        if not files:
            raise LogError(f"{path}: no logs (*.parquet or *.csv) in this folder")
        meta_path = path / META_NAME
    elif path.is_file():
        files, meta_path = [path], path.parent / META_NAME
    else:
        raise LogError(f"{path}: no such log file or folder")
    meta = None
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise LogError(f"{meta_path}: not a readable simulation.json ({exc})") from None
        if not isinstance(meta, dict):
            raise LogError(f"{meta_path}: not a JSON object")
    trials = tuple(_read_trial(p, needed) for p in files)
    base = trials[0].sample_period_s
    for t in trials[1:]:
        if abs(t.sample_period_s - base) > RATE_RTOL * base:
            raise LogError(
                f"{t.source}: sampled every {t.sample_period_s:.9g} s, but {trials[0].source} every "
                f"{base:.9g} s: all trials must share one rate"
            )
    return LogSet(str(path), trials, meta)


def _read_table(path: Path) -> dict:
    """Column name → numpy array of a Parquet or CSV file."""
    try:
        if path.suffix == ".parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(path)
        else:
            import pyarrow.csv as pcsv

            table = pcsv.read_csv(path)
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise LogError(f"{path}: cannot read as {path.suffix[1:]}: {reason}") from None
    return {name: table.column(name) for name in table.column_names}


def _read_trial(path: Path, needed: tuple[str, ...]) -> Trial:
    raw = _read_table(path)
    missing = [c for c in dict.fromkeys((*REQUIRED, *needed)) if c not in raw]
    if missing:
        raise LogError(
            f"{path}: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
            f"(a log needs {', '.join(REQUIRED)})"
        )
    columns = {}
    for name in (*REQUIRED, *OPTIONAL):
        if name not in raw:
            continue
        try:
            values = np.asarray(raw[name].to_numpy(zero_copy_only=False), dtype=float)
        except (TypeError, ValueError):
            raise LogError(f"{path}: column {name} is not numeric") from None
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise LogError(
                f"{path}: column {name} has {int(bad.sum())} NaN or infinite value(s), the first in row {i + 1}"
            )
        columns[name] = values
    t = columns["t_s"]
    if t.size < 2:
        raise LogError(f"{path}: {t.size} sample(s); a log needs at least two")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0])
        raise LogError(f"{path}: t_s is not strictly increasing (row {i + 2}: {t[i + 1]!r} after {t[i]!r})")
    period = (t[-1] - t[0]) / (t.size - 1)
    dev = np.abs(dt - period)
    if dev.max() > UNIFORM_RTOL * period:
        i = int(np.argmax(dev))
        raise LogError(
            f"{path}: t_s is not uniformly sampled (interval {dt[i]!r} s at row {i + 2}, mean "
            f"{period!r} s; tolerance {UNIFORM_RTOL:g} of T)"
        )
    return Trial(str(path), columns, float(period))
