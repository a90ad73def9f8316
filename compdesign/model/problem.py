"""Problem files: loading, validation and the frozen :class:`Problem`.

A problem is one device axis with its human operator, environment, force loop and
sampling, in SI units. It is a TOML file validated once, at load time: unknown
keys, out-of-range values and malformed tables are rejected with a message that
names the file, the key and the reason.

``--axis NAME`` resolves ``problems/NAME.toml`` in the current repository first,
then in the copy shipped with the package, so the CLI works from any directory.
"""

from __future__ import annotations

import copy
import functools
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from compdesign._util import content_hash, read_text, shown
from compdesign.errors import CompdesignError, ProblemError
from compdesign.model.compensator import Compensator

ARCHITECTURES = ("open", "closed")


# --------------------------------------------------------------------------- schema
@dataclass(frozen=True)
class Range:
    """The values a number may take: ``low``..``high``, each end closed unless marked open.

    Calls as a field check: ``Range(...)(value)`` is ``None`` if ``value`` is allowed,
    else the reason. ``integer`` allows only integers; ``none`` also allows the word
    ``"none"`` (a disabled element or constraint).
    """

    low: float
    high: float
    unit: str = ""
    low_open: bool = False
    high_open: bool = False
    integer: bool = False
    none: bool = False

    def describe(self) -> str:
        """``a positive number in (0, 1e+07] N/m`` and the like."""
        a, b = "(" if self.low_open else "[", ")" if self.high_open else "]"
        if self.integer:
            kind = "an integer"
        elif self.low > 0 or self.low == 0 and self.low_open:
            kind = "a positive number"
        else:
            kind = "a non-negative number" if self.low == 0 else "a finite number"
        unit = f" {self.unit}" if self.unit and self.unit != "-" else ""
        return f"must be {kind} in {a}{self.low:g}, {self.high:g}{b}{unit}" + (' or "none"' if self.none else "")

    def contains(self, values: np.ndarray) -> np.ndarray:
        """Elementwise: finite and inside the range."""
        v = np.asarray(values, float)
        with np.errstate(invalid="ignore"):
            above = v > self.low if self.low_open else v >= self.low
            below = v < self.high if self.high_open else v <= self.high
        return np.isfinite(v) & above & below

    def __call__(self, value: Any) -> str | None:
        if self.none and value == "none":
            return None
        ok = isinstance(value, int) if self.integer else _is_number(value)
        try:
            ok = ok and not isinstance(value, bool) and bool(self.contains(np.array([float(value)]))[0])
        except OverflowError:  # an integer beyond any float
            ok = False
        return None if ok else self.describe()


@dataclass(frozen=True)
class Field:
    """One key of a problem table: its check, default (``None`` = required) and unit.

    An ``optional`` key without a default is left out of the echo when absent (so that
    adding it changes no existing problem's hash).
    """

    check: Callable[[Any], str | None]
    default: Any = None
    unit: str = ""
    doc: str = ""
    optional: bool = False


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _bounds(limits: Range) -> Callable[[Any], str | None]:
    """Check of a ``[low, high]`` box whose ends lie in ``limits``."""

    def check(v: Any) -> str | None:
        ok = isinstance(v, list) and len(v) == 2 and all(limits(x) is None for x in v) and v[0] < v[1]
        return None if ok else f"must be [low, high] with low < high, each {limits.describe().removeprefix('must be ')}"

    return check


#: most lead/lag sections a design may have (the screening's Halton sequence has 15 dimensions: 1 + 2n)
MAX_SECTIONS = 7
#: the longest transport delay, in samples, the exact discrete loop takes (its state grows by one per sample,
#: and its eigenvalues cost the cube: 1000 samples take seconds per evaluation)
MAX_DELAY_SAMPLES = 1000
#: delays longer than this many samples make every evaluation slow: the CLI warns
SLOW_DELAY_SAMPLES = 200

# The ranges are physical plausibility with wide margins (masses 0.1 g to 1 t, stiffnesses up to
# 10 MN/m), chosen so that every state-space matrix stays far from overflow and singularity.
_MASS = Range(1e-4, 1e3, "kg")
_DAMPING = Range(1e-4, 1e5, "N·s/m")
_STIFFNESS = Range(1e-4, 1e7, "N/m")

SCHEMA: dict[str, dict[str, Field]] = {
    "human": {  # Figure 2-2 and Table 2-1 of the thesis
        "Ma": Field(_MASS, unit="kg", doc="arm inertia"),
        "ba": Field(_DAMPING, unit="N·s/m", doc="arm damping"),
        "ka": Field(_STIFFNESS, unit="N/m", doc="arm stiffness"),
        "bf": Field(_DAMPING, unit="N·s/m", doc="finger (grasp) damping"),
        "kf": Field(_STIFFNESS, unit="N/m", doc="finger (grasp) stiffness"),
    },
    "manipulator": {
        "Mm": Field(_MASS, unit="kg", doc="manipulator inertia"),
        "bm": Field(_DAMPING, unit="N·s/m", doc="manipulator damping"),
    },
    "environment": {
        "Ze": Field(_STIFFNESS, unit="N/m", doc="virtual environment stiffness"),
        "Be": Field(
            Range(-1e5, 1e5, "N·s/m"),
            0.0,
            "N·s/m",
            "virtual environment damping: Ze + Be·s, backward difference when sampled",
        ),
    },
    "force_control": {  # eq. 2-15
        "Kp": Field(Range(0, 1e4, "N/N"), unit="N/N", doc="proportional gain of the PI force loop"),
        "Ki": Field(Range(0, 1e6, "N/(N·s)"), unit="N/(N·s)", doc="integral gain of the PI force loop"),
    },
    "sampling": {
        "T": Field(Range(1e-6, 1.0, "s"), unit="s", doc="sampling period of the digital loop"),
    },
    "analysis": {  # f_min_hz must also lie below the Nyquist frequency 1/(2T)
        "f_min_hz": Field(Range(1e-5, 1e5, "Hz"), 0.01, "Hz", "lower edge of the transparency band"),
        "band_db": Field(Range(0.01, 20.0, "dB"), 3.0, "dB", "half-width of the transparency corridor"),
    },
    "actuator": {  # optional model elements: all default to an ideal actuator
        "bandwidth_hz": Field(
            Range(1e-3, 1e7, "Hz", none=True), "none", "Hz", "first-order actuator/amplifier bandwidth"
        ),
        # at most MAX_DELAY_SAMPLES sampling periods, too
        "delay_s": Field(Range(0, 1.0, "s"), 0.0, "s", "transport delay of the force command (whole or fractional T)"),
        "force_gain": Field(Range(1e-3, 1e3, "-"), 1.0, "-", "static gain from commanded to applied force"),
    },
    "design": {
        "sections": Field(Range(1, MAX_SECTIONS, integer=True), 2, "", "number of lead/lag sections n"),
        "min_gm_db": Field(Range(0, 60.0, "dB"), 10.0, "dB", "minimum gain margin"),
        "min_pm_deg": Field(Range(0, 180.0, "deg", high_open=True), 45.0, "deg", "minimum phase margin"),
        "max_gain_db": Field(Range(-100.0, 200.0, "dB", none=True), 20.0, "dB", "peak compensator gain"),
        "gain_bounds": Field(_bounds(Range(1e-8, 1e8)), [0.01, 100.0], "-", "box bounds on K"),
        "root_bounds_rad_s": Field(
            _bounds(Range(1e-6, 1e7, "rad/s")), [0.1, 2000.0], "rad/s", "box bounds on every z_i and p_i"
        ),
        "max_dc_error_db": Field(
            Range(0, 60.0, "dB", low_open=True),
            None,
            "dB",
            "limit on |G_transp(0)|, the static stiffness error",
            optional=True,
        ),
        "corridor_guard_db": Field(
            Range(0, 60.0, "dB"), None, "dB", "design guard inside the ±band_db corridor", optional=True
        ),
    },
}
#: problem values that may differ across a batch of plants, and their field
SWEEPABLE = {
    **{f"human.{k}": k for k in ("Ma", "ba", "ka", "bf", "kf")},
    "manipulator.Mm": "Mm",
    "manipulator.bm": "bm",
    "environment.Ze": "Ze",
    "environment.Be": "Be",
    "force_control.Kp": "Kp",
    "force_control.Ki": "Ki",
    "actuator.bandwidth_hz": "actuator_bandwidth_hz",
    "actuator.delay_s": "delay_s",
    "actuator.force_gain": "force_gain",
}


def value_range(dotted: str) -> Range | None:
    """The documented :class:`Range` of the number ``TABLE.KEY`` (``None`` for a box or an unknown key)."""
    table, _, key = dotted.partition(".")
    spec = SCHEMA.get(table, {}).get(key)
    return spec.check if spec is not None and isinstance(spec.check, Range) else None


def check_swept(dotted: str, values: np.ndarray) -> str:
    """Check an array (N,) of values for the sweepable key ``dotted`` like the file's
    values; return the plant or loop field it sets."""
    field = SWEEPABLE.get(dotted)
    if field is None:
        raise ProblemError(f"{dotted}: cannot be varied across a batch (known: {', '.join(SWEEPABLE)})")
    limits = value_range(dotted)
    assert limits is not None  # every sweepable key is a number
    ok = limits.contains(values)
    if not ok.all():
        bad = float(np.asarray(values, float)[~ok][0])
        raise ProblemError(f"{dotted}: {limits.describe()}, got {bad!r}")
    return field


REFERENCE_KEYS = ("gain", "zeros", "poles")


# --------------------------------------------------------------------------- dataclasses
@dataclass(frozen=True)
class Human:
    """Human operator (Figure 2-2 of the thesis): arm mass-spring-damper in series with the finger."""

    Ma: float  #: arm inertia [kg]
    ba: float  #: arm damping [N·s/m]
    ka: float  #: arm stiffness [N/m]
    bf: float  #: finger damping [N·s/m]
    kf: float  #: finger stiffness [N/m]


@dataclass(frozen=True)
class Manipulator:
    """Manipulator as a mass-damper (eq. 2-2)."""

    Mm: float  #: inertia [kg]
    bm: float  #: damping [N·s/m]


@dataclass(frozen=True)
class Actuator:
    """Unmodelled dynamics of the force path, as explicit model elements."""

    bandwidth_hz: float = np.inf  #: first-order lag bandwidth [Hz]; inf = ideal
    delay_s: float = 0.0  #: transport delay [s]
    force_gain: float = 1.0  #: applied/commanded force [-]


#: the thesis's experimental cases (Figure 2-6 architectures, chapter IV) and their measured figures
CALIBRATION_CASES = ("A", "B", "C", "D")
#: transparency definitions a measured band can follow
TRANSPARENCY_DEFINITIONS = ("thesis", "impedance")
TARGET_KEYS = ("pm_deg", "pm_hz", "gm_db", "gm_hz", "band_hz")


@dataclass(frozen=True)
class CalibrationSettings:
    """The ``[calibration]`` table: free parameters with bounds, and measured targets per case."""

    starts: int
    bounds: dict  #: "table.key" → (low, high)
    targets: dict  #: case → {pm_deg, pm_hz, gm_db, gm_hz, band_hz} (any subset)
    #: the transparency definition the measured bands used (``thesis`` or ``impedance``)
    transparency: str = "thesis"
    #: the fit's confidence region: {"keys", "log", "low", "high", "covariance"} and, from a calibration,
    #: "cases" (the cases fitted: the region is that fit's likelihood region), or None
    region: dict | None = None

    def to_dict(self) -> dict:
        out = {
            "starts": self.starts,
            "bounds": {k: list(v) for k, v in self.bounds.items()},
            "targets": {k: dict(v) for k, v in self.targets.items()},
        }
        if self.transparency != "thesis":
            out["transparency"] = self.transparency
        if self.region is not None:
            out["region"] = {
                k: (list(v) if k != "covariance" else [list(r) for r in v]) for k, v in self.region.items()
            }
        return out


@dataclass(frozen=True)
class DesignSettings:
    """The ``[design]`` table: constraints and box bounds of the optimiser."""

    sections: int
    min_gm_db: float
    min_pm_deg: float
    max_gain_db: float | None  #: ``None`` disables the peak-gain constraint
    gain_bounds: tuple[float, float]
    root_bounds_rad_s: tuple[float, float]
    max_dc_error_db: float | None = None  #: limit on |G_transp(0)| [dB]; ``None``: the band corridor only
    corridor_guard_db: float | None = None  #: design guard inside the corridor [dB]; ``None``: the default


@dataclass(frozen=True)
class Problem:
    """A validated, immutable problem. Build it with :func:`load_problem`.

    All quantities are SI: kg, N/m, N·s/m, s.
    """

    name: str
    source: str
    human: Human
    manipulator: Manipulator
    Ze: float  #: environment stiffness [N/m]
    Kp: float  #: PI proportional gain [N/N] (eq. 2-15)
    Ki: float  #: PI integral gain [N/(N·s)] (eq. 2-15)
    T: float  #: sampling period [s]
    actuator: Actuator
    f_min_hz: float
    band_db: float
    design: DesignSettings
    Be: float = 0.0  #: environment damping [N·s/m]: Z_e = Ze + Be·s (Ze + Be·(1 − z⁻¹)/T sampled)
    references: tuple[tuple[str, Compensator], ...] = ()
    calibration: CalibrationSettings | None = field(default=None, compare=False, repr=False)
    data: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def nyquist_hz(self) -> float:
        return 0.5 / self.T

    def reference(self, arch: str) -> Compensator:
        """The thesis's compensator for ``arch`` (``[reference.<arch>]``)."""
        for key, comp in self.references:
            if key == arch:
                return comp
        raise ProblemError(f"{self.source}: no [reference.{arch}] compensator in this problem")

    def to_dict(self) -> dict:
        """A JSON-ready echo of the validated problem, defaults filled in."""
        return copy.deepcopy(self.data)

    @functools.cached_property
    def hash(self) -> str:
        """sha256 of the canonical JSON echo: identifies the problem in results (computed once)."""
        return content_hash(self.data)

    def with_overrides(self, assignments: list[str]) -> Problem:
        """A new problem with ``TABLE.KEY=VALUE`` overrides, validated like the file.

        An invalid override is reported as ``--set TABLE.KEY=VALUE: <reason>``.
        """
        data = copy.deepcopy(self.data)
        for text in assignments:
            apply_assignment(data, text)
            from_dict(data, f"--set {text}", self.name)
        return from_dict(data, self.source, self.name)


# --------------------------------------------------------------------------- loading
def problems_dirs() -> list[Path]:
    """Where ``--axis`` looks: ./problems, the repository's problems/, the package copy."""
    here = Path(__file__).resolve().parent
    dirs = [Path.cwd() / "problems", here.parents[1] / "problems"]
    dirs.append(Path(str(resources.files("compdesign") / "problems")))
    unique = []
    for d in dirs:
        if d not in unique:
            unique.append(d)
    return unique


def available_axes() -> list[str]:
    names: set[str] = set()
    for d in problems_dirs():
        if d.is_dir():
            names.update(p.stem for p in d.glob("*.toml") if p.stem != "human-ranges")
    return sorted(names)


def resolve(name_or_path: str | Path) -> Path:
    """Turn an axis name or a path into an existing problem file."""
    text = str(name_or_path)
    path = Path(text)
    if path.suffix == ".toml" or path.parent != Path(".") or _is_dir(path):
        try:
            if path.is_dir():
                raise ProblemError(f"{shown(text)}: is a folder, not a problem file")
            if not path.exists():
                raise ProblemError(f"{shown(text)}: problem file not found")
        except OSError as exc:
            raise ProblemError(f"{shown(text)}: cannot read: {exc.strerror or exc}") from None
        return path
    for d in problems_dirs():
        candidate = d / f"{text}.toml"
        if candidate.is_file():
            return candidate
    known = ", ".join(available_axes()) or "none"
    raise ProblemError(f"--axis {shown(text)}: unknown axis (known: {known})")


def _is_dir(path: Path) -> bool:
    try:
        return path.is_dir()
    except OSError:
        return False


def load_problem(name_or_path: str | Path, overrides: list[str] | None = None) -> Problem:
    """Load and validate a problem by axis name (``"phi"``) or path.

    Parameters
    ----------
    name_or_path : str or Path
        An axis name found in ``problems/`` or a path to a TOML file.
    overrides : list of str, optional
        ``TABLE.KEY=VALUE`` assignments applied before validation.
    """
    path = resolve(name_or_path)
    try:
        data = tomllib.loads(read_text(path, shown(path)))
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"{shown(path)}: malformed TOML: {exc}") from None
    except CompdesignError as exc:
        raise ProblemError(str(exc)) from None
    problem = from_dict(data, str(path), path.stem)
    return problem.with_overrides(overrides) if overrides else problem


def apply_assignment(data: dict, text: str) -> None:
    """Apply one ``TABLE.KEY=VALUE`` (``--set``) to a raw problem dict in place."""
    where = f"--set {text}"
    if "=" not in text:
        raise ProblemError(f"{where}: expected TABLE.KEY=VALUE")
    dotted, value_text = (part.strip() for part in text.split("=", 1))
    keys = dotted.split(".")
    if len(keys) < 2 or not all(keys):
        raise ProblemError(f"{where}: expected TABLE.KEY=VALUE, e.g. human.kf=120")
    try:
        value = tomllib.loads(f"v = {value_text}")["v"]
    except tomllib.TOMLDecodeError:
        value = value_text  # a bare word such as tustin or none
    node = data
    for key in keys[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ProblemError(f"{where}: {key} is not a table")
    node[keys[-1]] = value


def from_dict(raw: dict, source: str = "<dict>", name: str = "problem") -> Problem:
    """Validate a raw problem dict (as parsed from TOML) into a :class:`Problem`."""
    raw = copy.deepcopy(raw)
    known_tables = set(SCHEMA) | {"reference", "calibration"}
    for table in raw:
        if table not in known_tables:
            raise ProblemError(f"{source}: [{table}]: unknown table (known: {', '.join(sorted(known_tables))})")
    data: dict[str, Any] = {}
    for table, fields in SCHEMA.items():
        given = raw.get(table, {})
        if not isinstance(given, dict):
            raise ProblemError(f"{source}: {table}: must be a table")
        for key in given:
            if key not in fields:
                raise ProblemError(f"{source}: {table}.{key}: unknown key (known: {', '.join(fields)})")
        out = {}
        for key, spec in fields.items():
            if key not in given:
                if spec.optional:
                    continue
                if spec.default is None:
                    raise ProblemError(f"{source}: {table}.{key}: missing ({spec.doc} [{spec.unit}])")
                out[key] = copy.deepcopy(spec.default)
                continue
            reason = spec.check(given[key])
            if reason:
                raise ProblemError(f"{source}: {table}.{key}: {reason}, got {given[key]!r}")
            value = given[key]
            out[key] = float(value) if _is_number(value) and not isinstance(spec.default, int) else value
        data[table] = out

    _check_together(data, source)
    references = []
    ref_raw = raw.get("reference", {})
    if not isinstance(ref_raw, dict):
        raise ProblemError(f"{source}: reference: must be a table")
    data["reference"] = {}
    for arch, table in ref_raw.items():
        where = f"{source}: reference.{arch}"
        if arch not in ARCHITECTURES:
            raise ProblemError(f"{where}: unknown architecture (known: {', '.join(ARCHITECTURES)})")
        if not isinstance(table, dict):
            raise ProblemError(f"{where}: must be a table with gain, zeros and poles")
        for key in table:
            if key not in REFERENCE_KEYS:
                raise ProblemError(f"{where}.{key}: unknown key (known: {', '.join(REFERENCE_KEYS)})")
        for key in REFERENCE_KEYS:
            if key not in table:
                raise ProblemError(f"{where}.{key}: missing")
        comp = Compensator.from_values(table["gain"], table["zeros"], table["poles"], where)
        references.append((arch, comp))
        data["reference"][arch] = comp.to_dict()

    calibration = None
    if "calibration" in raw:
        calibration = _calibration(raw["calibration"], data, source)
        data["calibration"] = calibration.to_dict()
    design = data["design"]
    return Problem(
        name=name,
        source=source,
        human=Human(**data["human"]),
        manipulator=Manipulator(**data["manipulator"]),
        Ze=data["environment"]["Ze"],
        Be=data["environment"]["Be"],
        Kp=data["force_control"]["Kp"],
        Ki=data["force_control"]["Ki"],
        T=data["sampling"]["T"],
        actuator=Actuator(
            bandwidth_hz=np.inf
            if data["actuator"]["bandwidth_hz"] == "none"
            else float(data["actuator"]["bandwidth_hz"]),
            delay_s=float(data["actuator"]["delay_s"]),
            force_gain=float(data["actuator"]["force_gain"]),
        ),
        f_min_hz=data["analysis"]["f_min_hz"],
        band_db=data["analysis"]["band_db"],
        design=DesignSettings(
            sections=int(design["sections"]),
            min_gm_db=float(design["min_gm_db"]),
            min_pm_deg=float(design["min_pm_deg"]),
            max_gain_db=None if design["max_gain_db"] == "none" else float(design["max_gain_db"]),
            gain_bounds=(float(design["gain_bounds"][0]), float(design["gain_bounds"][1])),
            root_bounds_rad_s=(float(design["root_bounds_rad_s"][0]), float(design["root_bounds_rad_s"][1])),
            max_dc_error_db=design.get("max_dc_error_db"),
            corridor_guard_db=design.get("corridor_guard_db"),
        ),
        references=tuple(references),
        calibration=calibration,
        data=data,
    )


def _check_together(data: dict, source: str) -> None:
    """The checks that involve two values: the band starts below Nyquist; the delay fits the discrete loop."""
    T = data["sampling"]["T"]
    if data["analysis"]["f_min_hz"] >= 0.5 / T:
        raise ProblemError(
            f"{source}: analysis.f_min_hz: must lie below the Nyquist frequency 1/(2T) = "
            f"{0.5 / T:g} Hz, got {data['analysis']['f_min_hz']!r}"
        )
    delay = data["actuator"]["delay_s"]
    if delay > MAX_DELAY_SAMPLES * T:
        raise ProblemError(
            f"{source}: actuator.delay_s: at most {MAX_DELAY_SAMPLES} sampling periods "
            f"({MAX_DELAY_SAMPLES * T:g} s at T = {T:g} s), got {delay!r}"
        )


def _calibration(raw: Any, data: dict, source: str) -> CalibrationSettings:
    """Validate ``[calibration]``: starts, free-parameter bounds and the thesis's targets."""
    where = f"{source}: calibration"
    _check_table(raw, where, ("starts", "bounds", "targets", "transparency", "region"))
    transparency = raw.get("transparency", "thesis")
    if transparency not in TRANSPARENCY_DEFINITIONS:
        raise ProblemError(
            f"{where}.transparency: must be one of {', '.join(TRANSPARENCY_DEFINITIONS)}, got {transparency!r}"
        )
    starts = raw.get("starts", 8)
    if not (isinstance(starts, int) and not isinstance(starts, bool) and starts >= 1):
        raise ProblemError(f"{where}.starts: must be a positive integer, got {starts!r}")
    bounds_raw = raw.get("bounds")
    if not isinstance(bounds_raw, dict) or not bounds_raw:
        raise ProblemError(f'{where}.bounds: missing (a table of "table.key" = [low, high] free parameters)')
    bounds = {}
    for dotted, pair in bounds_raw.items():
        parts = dotted.split(".")
        spec = SCHEMA.get(parts[0], {}).get(parts[1]) if len(parts) == 2 else None
        if spec is None:
            raise ProblemError(
                f"{where}.bounds.{dotted}: not a problem value (expected table.key, e.g. manipulator.Mm)"
            )
        ok = (
            isinstance(pair, list)
            and len(pair) == 2
            and all(_is_number(v) and math.isfinite(v) for v in pair)
            and 0 <= pair[0] < pair[1]
        )
        if not ok:
            raise ProblemError(f"{where}.bounds.{dotted}: must be [low, high] with 0 <= low < high, got {pair!r}")
        value = data[parts[0]][parts[1]]
        if not _is_number(value) or not pair[0] <= value <= pair[1]:
            raise ProblemError(f"{where}.bounds.{dotted}: current value {value!r} is outside [{pair[0]}, {pair[1]}]")
        bounds[dotted] = (float(pair[0]), float(pair[1]))
    targets_raw = raw.get("targets", {})
    if not isinstance(targets_raw, dict):
        raise ProblemError(f"{where}.targets: must be tables targets.A … targets.D of the thesis's measurements")
    targets = {}
    for case, table in targets_raw.items():
        if case not in CALIBRATION_CASES:
            raise ProblemError(f"{where}.targets.{case}: unknown case (known: {', '.join(CALIBRATION_CASES)})")
        if not isinstance(table, dict):
            raise ProblemError(f"{where}.targets.{case}: must be a table")
        for key, value in table.items():
            if key not in TARGET_KEYS:
                raise ProblemError(f"{where}.targets.{case}.{key}: unknown key (known: {', '.join(TARGET_KEYS)})")
            if not (_is_number(value) and math.isfinite(value) and value >= 0):
                raise ProblemError(f"{where}.targets.{case}.{key}: must be a non-negative number, got {value!r}")
        if not table:
            raise ProblemError(f"{where}.targets.{case}: empty (give at least one of {', '.join(TARGET_KEYS)})")
        targets[case] = {k: float(v) for k, v in table.items()}
    region = _region(raw["region"], f"{where}.region", targets) if "region" in raw else None
    return CalibrationSettings(int(starts), bounds, targets, transparency, region)


def _check_table(raw: Any, where: str, known: tuple[str, ...]) -> None:
    """``raw`` must be a table holding only ``known`` keys."""
    if not isinstance(raw, dict):
        raise ProblemError(f"{where}: must be a table")
    for key in raw:
        if key not in known:
            raise ProblemError(f"{where}.{key}: unknown key (known: {', '.join(known)})")


def _region(raw: Any, where: str, targets: dict) -> dict:
    """Validate ``[calibration.region]``: keys, log flags, bounds, a symmetric covariance of matching size
    and, optionally, the calibration cases whose fit it is."""
    fields = ("keys", "log", "low", "high", "covariance")
    _check_table(raw, where, (*fields, "cases"))
    missing = [k for k in fields if k not in raw]
    if missing:
        raise ProblemError(f"{where}: missing {missing[0]}")
    keys, log, low, high, cov = (raw[k] for k in fields)
    if not (isinstance(keys, list) and keys and all(isinstance(k, str) and k in SWEEPABLE for k in keys)):
        raise ProblemError(f"{where}.keys: must be a list of sweepable keys (known: {', '.join(SWEEPABLE)})")
    n = len(keys)
    if not (isinstance(log, list) and len(log) == n and all(isinstance(v, bool) for v in log)):
        raise ProblemError(f"{where}.log: must be {n} booleans, one per key")
    for name, vec in (("low", low), ("high", high)):
        if not (isinstance(vec, list) and len(vec) == n and all(_is_number(v) and math.isfinite(v) for v in vec)):
            raise ProblemError(f"{where}.{name}: must be {n} finite numbers, one per key")
    if any(not 0 <= lo < hi or (g and lo <= 0) for lo, hi, g in zip(low, high, log)):
        raise ProblemError(f"{where}: needs 0 <= low < high per key (low > 0 where log = true)")
    ok = (
        isinstance(cov, list)
        and len(cov) == n
        and all(
            isinstance(r, list) and len(r) == n and all(_is_number(v) and not math.isnan(v) for v in r) for r in cov
        )
    )
    if not ok:
        raise ProblemError(f"{where}.covariance: must be a {n}x{n} matrix of numbers")
    m = np.array(cov, float)
    with np.errstate(invalid="ignore"):
        sym = np.all((m == m.T) | (np.abs(m - m.T) <= 1e-9 * np.maximum(np.abs(m), 1e-300)))
    if not sym or np.any(np.diag(m) < 0):
        raise ProblemError(f"{where}.covariance: must be symmetric with a non-negative diagonal")
    out = {
        "keys": list(keys),
        "log": list(log),
        "low": [float(v) for v in low],
        "high": [float(v) for v in high],
        "covariance": [[float(v) for v in r] for r in cov],
    }
    if "cases" in raw:
        cases = raw["cases"]
        if not (isinstance(cases, list) and cases and all(c in CALIBRATION_CASES for c in cases)):
            raise ProblemError(f"{where}.cases: must be a list of cases ({', '.join(CALIBRATION_CASES)})")
        if any(c not in targets for c in cases):
            missing = next(c for c in cases if c not in targets)
            raise ProblemError(f"{where}.cases: {missing} has no calibration.targets.{missing}")
        out["cases"] = list(cases)
    return out
