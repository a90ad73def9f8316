"""Parameter ranges and the sample tables of sweeps.

A :class:`ParameterRange` is one problem value (a dotted key such as
``human.kf``) between ``low`` and ``high`` with a distribution: ``log-uniform``
(the default: impedances of different people differ by factors, docs/references.md §3) or
``uniform``. Named ranges live in TOML files (``problems/human-ranges.toml``
ships ``thesis-neighbourhood`` and ``literature``) and are validated once, at
load time.

A :class:`SampleSpace` turns ranges into the sample table, a pure function of
(parameters, method, samples, seed, points) so that every process, cluster
worker and resumed run sees the same rows in the same order:

``sobol`` (default)
    the first N points of a scrambled Sobol sequence seeded with ``seed``
    (scipy.stats.qmc's, drawn without importing scipy.stats), mapped through each
    parameter's distribution;
``lhs``
    a Latin hypercube of N points seeded with ``seed``;
``grid``
    the Cartesian product of per-parameter grids, the first parameter varying
    slowest. A log-uniform parameter gets geometrically spaced points
    (``numpy.geomspace``), a uniform one evenly spaced points; the ends are
    ``low`` and ``high`` exactly.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from compdesign.errors import CompdesignError

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

DISTRIBUTIONS = ("log-uniform", "uniform")
SAMPLERS = ("sobol", "lhs")
#: the file ``--ranges NAME`` reads, found like the problem files
RANGES_FILE = "human-ranges.toml"
#: keys of one parameter's table in a ranges file
PARAMETER_FIELDS = ("low", "high", "distribution", "source")
#: ``--grid`` spacing suffixes and the distribution they stand for
SPACINGS = {"log": "log-uniform", "lin": "uniform"}


@dataclass(frozen=True)
class ParameterRange:
    """One swept value.

    Attributes
    ----------
    key : dotted problem key, e.g. ``human.kf``
    low, high : ends of the range, in the problem file's unit (SI), low < high
    distribution : ``log-uniform`` (low > 0) or ``uniform``
    source : where the numbers come from (a citation, or ``--grid``)
    """

    key: str
    low: float
    high: float
    distribution: str = "log-uniform"
    source: str = ""

    def from_unit(self, u: npt.ArrayLike) -> np.ndarray:
        """Unit-interval points u (N,) → values (N,) distributed as the range."""
        import numpy as np

        u = np.asarray(u, float)
        if self.distribution == "log-uniform":
            lo, hi = np.log(self.low), np.log(self.high)
            return np.exp(lo + u * (hi - lo))
        return self.low + u * (self.high - self.low)

    def grid(self, points: int) -> np.ndarray:
        """``points`` values from low to high (ends exact): geometric or even spacing, (points,)."""
        import numpy as np

        space = np.geomspace if self.distribution == "log-uniform" else np.linspace
        return space(self.low, self.high, points)

    def to_dict(self) -> dict:
        return {
            "key": self.key,
            "low": self.low,
            "high": self.high,
            "distribution": self.distribution,
            "source": self.source,
        }


def check_parameter(
    where: str, key: str, low: Any, high: Any, distribution: str, source: str, allowed: Collection[str]
) -> ParameterRange:
    """Validate one range; errors read ``<where>: <reason>``.

    ``allowed`` is the set of keys the sweep can vary; values are also checked
    against the problem schema (a mass must be positive, a gain non-negative, …).
    """
    from compdesign.model.problem import SCHEMA

    if key not in allowed:
        raise CompdesignError(f"{where}: {key} cannot be swept (known: {', '.join(allowed)})")
    for name, value in (("low", low), ("high", high)):
        if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)):
            raise CompdesignError(f"{where}: {name} must be a finite number, got {value!r}")
    if distribution not in DISTRIBUTIONS:
        raise CompdesignError(f"{where}: unknown distribution {distribution!r} (known: {', '.join(DISTRIBUTIONS)})")
    if not low < high:
        raise CompdesignError(f"{where}: needs low < high, got low {low!r}, high {high!r}")
    if distribution == "log-uniform" and low <= 0:
        raise CompdesignError(f"{where}: a log-uniform range needs low > 0, got {low!r}")
    table, _, name = key.partition(".")
    field = SCHEMA.get(table, {}).get(name)
    if field is not None:
        integer = getattr(field.check, "integer", False)
        for value in (low, high):
            reason = field.check(int(value) if integer and float(value).is_integer() else float(value))
            if reason:
                raise CompdesignError(f"{where}: {key} {reason}, got {value!r}")
    return ParameterRange(key, float(low), float(high), distribution, source)


# --------------------------------------------------------------------------- named ranges
@dataclass(frozen=True)
class NamedRange:
    """A named set of ranges from a ranges file (e.g. ``thesis-neighbourhood``)."""

    name: str
    path: str  #: the file it was read from
    description: str
    parameters: tuple[ParameterRange, ...]


def default_ranges_path() -> Path:
    """``problems/human-ranges.toml``: the repository's, or the copy shipped with the package."""
    from compdesign.model.problem import problems_dirs

    for folder in problems_dirs():
        candidate = folder / RANGES_FILE
        if candidate.is_file():
            return candidate
    raise CompdesignError(f"{RANGES_FILE}: not found in {', '.join(str(d) for d in problems_dirs())}")


def load_ranges(spec: str, allowed: Collection[str], flag: str = "--ranges") -> NamedRange:
    """Load ``NAME`` (from ``problems/human-ranges.toml``) or ``FILE:NAME``.

    Every parameter is validated (:func:`check_parameter`); an error names the
    flag (``flag``, e.g. ``--robust``), the file, the range and the key.
    """
    from compdesign._util import read_text, shown

    path_text, sep, name = spec.rpartition(":")
    path = Path(path_text) if sep else default_ranges_path()
    try:
        data = tomllib.loads(read_text(path, f"{flag} {shown(spec)}: {shown(path)}"))
    except tomllib.TOMLDecodeError as exc:
        raise CompdesignError(f"{shown(path)}: malformed TOML: {exc}") from None
    if name not in data:
        known = ", ".join(k for k, v in data.items() if isinstance(v, dict)) or "none"
        raise CompdesignError(f"{flag} {shown(spec)}: {shown(path)}: no range {name!r} (known: {known})")
    table = data[name]
    if not isinstance(table, dict):
        raise CompdesignError(f"{path}: {name}: must be a table of parameters")
    description = table.get("description", "")
    if not isinstance(description, str):
        raise CompdesignError(f"{path}: {name}.description: must be a string")
    parameters = []
    for key, entry in _parameter_tables(table, path, name):
        where = f"{path}: {name}.{key}"
        unknown = sorted(set(entry) - set(PARAMETER_FIELDS))
        if unknown:
            raise CompdesignError(f"{where}: unknown field {unknown[0]!r} (known: {', '.join(PARAMETER_FIELDS)})")
        for field in ("low", "high"):
            if field not in entry:
                raise CompdesignError(f"{where}: missing {field}")
        source = entry.get("source", "")
        if not isinstance(source, str):
            raise CompdesignError(f"{where}: source must be a string (a citation)")
        parameters.append(
            check_parameter(
                where, key, entry["low"], entry["high"], entry.get("distribution", "log-uniform"), source, allowed
            )
        )
    if not parameters:
        raise CompdesignError(f"{path}: {name}: no parameters")
    return NamedRange(name, str(path), description, tuple(parameters))


def _parameter_tables(table: dict, path: Path, name: str, prefix: str = "") -> Iterator[tuple[str, dict]]:
    """(dotted key, parameter table) in file order; ``"human.kf"`` and ``[r.human.kf]`` both work."""
    for key, value in table.items():
        if not prefix and key == "description":
            continue
        dotted = f"{prefix}{key}"
        if not isinstance(value, dict):
            raise CompdesignError(f"{path}: {name}.{dotted}: must be a table with low, high, distribution, source")
        if set(value) & set(PARAMETER_FIELDS) or not value:
            yield dotted, value
        else:
            yield from _parameter_tables(value, path, name, f"{dotted}.")


# --------------------------------------------------------------------------- grids
def parse_grid(text: str, allowed: Collection[str]) -> tuple[ParameterRange, int]:
    """``KEY=LOW:HIGH:N[:log|lin]`` → (range, N).

    The spacing defaults to ``log`` (geometric) when LOW > 0 and ``lin`` otherwise.
    """
    where = f"--grid {text}"
    usage = f"{where}: expected KEY=LOW:HIGH:N[:log|lin], e.g. human.kf=20:1000:8"
    key, eq, spec = (part.strip() for part in text.partition("="))
    parts = spec.split(":")
    if not eq or not key or len(parts) not in (3, 4):
        raise CompdesignError(usage)
    try:
        low, high = float(parts[0]), float(parts[1])
        points = int(parts[2])
    except ValueError:
        raise CompdesignError(usage) from None
    if points < 2:
        raise CompdesignError(f"{where}: needs N >= 2 points (set a single value with --set)")
    if len(parts) == 4:
        if parts[3] not in SPACINGS:
            raise CompdesignError(f"{where}: unknown spacing {parts[3]!r} (known: {', '.join(SPACINGS)})")
        distribution = SPACINGS[parts[3]]
    else:
        distribution = "log-uniform" if low > 0 else "uniform"
    rng = check_parameter(where, key, low, high, distribution, "--grid", allowed)
    from compdesign.model.problem import value_range

    limits = value_range(key)
    if limits is not None and limits.integer:
        values = rng.grid(points)
        if not all(float(v).is_integer() for v in values):
            raise CompdesignError(
                f"{where}: {key} takes integers, the grid gives "
                f"{', '.join(f'{v:g}' for v in values)}: use e.g. {key}=1:3:3:lin"
            )
    return rng, points


# --------------------------------------------------------------------------- sample tables
@dataclass(frozen=True)
class SampleSpace:
    """What a sweep samples, and the sample table it defines.

    Attributes
    ----------
    name : the named range, or ``grid``
    parameters : the swept values, in column order
    method : ``sobol``, ``lhs`` or ``grid``
    samples : rows drawn by ``sobol`` or ``lhs``
    seed : seed of the scrambling (``sobol``) or permutation (``lhs``)
    points : grid points per parameter (``grid``)
    """

    name: str
    parameters: tuple[ParameterRange, ...]
    method: str
    samples: int = 0
    seed: int = 0
    points: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        keys = self.keys
        for key in keys:
            if keys.count(key) > 1:
                raise CompdesignError(f"{key}: swept twice")
        if self.method not in (*SAMPLERS, "grid"):
            raise CompdesignError(f"--sampler {self.method}: unknown sampler (known: {', '.join(SAMPLERS)})")
        if self.method == "grid" and len(self.points) != len(self.parameters):
            raise CompdesignError("a grid needs a number of points for every parameter")
        if self.method != "grid" and self.samples < 1:
            raise CompdesignError(f"--samples {self.samples}: need at least one sample")
        if self.method != "grid" and self.seed < 0:
            raise CompdesignError(f"--seed {self.seed}: must be a non-negative integer")

    @classmethod
    def grid(cls, axes: list[tuple[ParameterRange, int]]) -> SampleSpace:
        """The Cartesian product of ``parse_grid`` axes."""
        if not axes:
            raise CompdesignError("--grid: give at least one KEY=LOW:HIGH:N")
        return cls("grid", tuple(a for a, _ in axes), "grid", points=tuple(n for _, n in axes))

    @property
    def keys(self) -> list[str]:
        return [p.key for p in self.parameters]

    @property
    def rows(self) -> int:
        return math.prod(self.points) if self.method == "grid" else self.samples

    def table(self) -> dict:
        """The sample table: key → values (rows,) [the key's unit], row order fixed."""
        import numpy as np

        if self.method == "grid":
            mesh = np.meshgrid(*(p.grid(n) for p, n in zip(self.parameters, self.points)), indexing="ij")
            return {p.key: m.ravel() for p, m in zip(self.parameters, mesh)}
        unit = self.unit_points()
        return {p.key: p.from_unit(unit[:, i]) for i, p in enumerate(self.parameters)}

    def unit_points(self) -> np.ndarray:
        """The space-filling points in the unit cube, (samples, d).

        Sobol: the first ``samples`` points of the 2^m ≥ samples sequence of
        ``scipy.stats.qmc.Sobol`` (a prefix, identical to ``Sobol.random(samples)`` without its
        power-of-two warning), drawn by :func:`compdesign.model.sampling.sobol` without importing
        ``scipy.stats``. The generator is passed as ``seed=np.random.default_rng(seed)``, which scipy
        ≥ 1.11 accepts and which equals ``rng=seed`` where that exists.
        """
        d, n = len(self.parameters), self.samples
        if self.method == "sobol":
            from compdesign.model.sampling import sobol

            return sobol(n, d, self.seed)
        import numpy as np
        from scipy.stats import qmc

        gen = np.random.default_rng(self.seed)
        return qmc.LatinHypercube(d, seed=gen).random(n)

    def to_dict(self) -> dict:
        out = {
            "name": self.name,
            "method": self.method,
            "rows": self.rows,
            "parameters": [p.to_dict() for p in self.parameters],
        }
        out.update(
            {"points": list(self.points)} if self.method == "grid" else {"samples": self.samples, "seed": self.seed}
        )
        return out
