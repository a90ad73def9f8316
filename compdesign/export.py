"""``compdesign export``: verified discrete coefficients for the real-time controller.

A design result ``<axis>-<arch>.json`` becomes coefficient files for a controller running
at the problem's sampling period T:

- ``<axis>-<arch>.coeffs.json``, the schema below;
- ``<axis>-<arch>.sos.csv``, header ``b0,b1,b2,a0,a1,a2`` and one stage per row (scipy
  convention, float64), loadable by ``numpy.loadtxt(path, delimiter=",", skiprows=1)``;
- ``<axis>-<arch>.h``, a C99 header for CMSIS-DSP ``arm_biquad_cascade_df2T_f32``.

Nothing is trusted from the result but its problem echo (checked against its hash), its
constraints and its compensator. Before any file is written the export re-verifies, with
:func:`compdesign.optimize.result.verify` on the exact discrete loop, the discrete
compensator at float64 and the coefficients as the controller holds them, rounded to
float32 (and, for ``closed``, Ze and the PI section rounded too). The float32 stages are
mapped back exactly to an equivalent continuous compensator by the inverse bilinear map
(:mod:`compdesign.coefficients`). Both must meet the constraints, and the float32
realisation must also keep the float64 band to ``BAND_LOSS_REL``: designs sit on the
edge of the ±3 dB corridor, so a rounding that moves the transparency by a few hundredths
of a dB can take the whole band while every margin still holds. A failure exits 3 and
writes nothing; a malformed or edited result exits 2.

Stages. ``first-order`` (the default) gives each lead/lag section its own stage, ordered
like ``scipy.signal.zpk2sos``. ``biquad`` pairs them with ``zpk2sos`` and halves the
stage count, but a float32 biquad fixes two roots near z = 1 only to about the square root
of its coefficient rounding: the seed's open compensator (pole at 0.95 rad/s) loses 3 % of
its DC gain that way, and a double root a few rad/s from DC splits by several per cent.

coeffs.json, ``schema_version`` 1 (``format`` = ``compdesign-coefficients``)
------------------------------------------------------------------------------
axis, arch : the design's problem name and architecture
sample_period_s : T [s]
method : ``tustin`` (the design's own discretisation) or ``matched`` (matched pole-zero,
    DC gain kept)
stages : ``first-order`` (one stage per lead/lag section) or ``biquad``
    (``scipy.signal.zpk2sos`` pairing)
continuous : {gain [-], zeros [rad/s], poles [rad/s]}: C(s) = K·∏(s + z_i)/(s + p_i)
num_stages : S
sos : (S, 6) C(z) alone, rows [b0, b1, b2, a0 = 1, a1, a2]: a0·y[n] = Σ b_k·x[n−k] −
    Σ_{k≥1} a_k·y[n−k]. First-order stages have b2 = a2 = 0; the gain sits in stage 1;
    poles nearest the unit circle come last.
cmsis_df2t_f32 : (5·S,) {b0, b1, b2, −a1, −a2} per stage, the float32 values exactly
    (facts.md §5: CMSIS adds its feedback terms)
environment_gain : Ze [N/m], the virtual stiffness the controller applies
force_controller : ``null`` (open) or the PI force loop (closed, eq. 2-15): Kp [N/N],
    Ki [N/(N·s)], method ``tustin``, sos (1, 6) = [[Kp + Ki·T/2, Ki·T/2 − Kp, 0, 1, −1, 0]]
    and its cmsis_df2t_f32 (5,). A marginally stable integrator (pole at z = 1).
verification : constraints, and for ``float64`` and ``float32`` the figures of
    :func:`~compdesign.optimize.result.verify` (band_hz, gm_db, pm_deg, peak_gain_db,
    stable, spectral_radius, checks, passed, grid_points) with ``realised``: the
    equivalent continuous compensator, Ze and the PI gains that were verified; float32
    also has ``band_loss_rel``, its band's shortfall against float64 [-]
provenance : compdesign version, problem hash, result hash (``result_hash``), result file
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import CompdesignError, InfeasibleError

if TYPE_CHECKING:  # the heavy modules load inside the functions: `compdesign --help` imports this one
    import numpy as np

    from .compensator import Compensator
    from .optimize.spec import DesignSpec
    from .problem import Problem

#: format → file suffix
FORMATS = {"json": ".coeffs.json", "csv": ".sos.csv", "c": ".h"}
METHODS = ("tustin", "matched")
STAGES = ("first-order", "biquad")
#: the float32 band may fall short of the float64 band by this fraction at most
BAND_LOSS_REL = 1e-3
COEFFS_SCHEMA_VERSION = 1
DEFAULT_PREFIX = "COMPDESIGN"
#: upper-case C identifier, no leading, trailing or double underscore (reserved in C/C++)
PREFIX_PATTERN = re.compile(r"[A-Z](?:_?[A-Z0-9])*")
#: an axis name fit for a file name
AXIS_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
RESULT_KEYS = ("schema_version", "axis", "arch", "compensator", "spec", "constraints", "problem")
CONSTRAINT_KEYS = ("min_gm_db", "min_pm_deg", "max_gain_db")


# --------------------------------------------------------------------------- the design, validated
@dataclass(frozen=True)
class StoredDesign:
    """A design result read back and validated.

    Attributes
    ----------
    name : file stem of the outputs, ``<axis>-<arch>``
    source : where it came from, for messages
    data : the result JSON
    problem : rebuilt from the echo, whose hash matches the stored one
    spec : constraints of the design
    compensator : C(s), zeros and poles [rad/s]
    """

    name: str
    source: str
    data: dict
    problem: Problem
    spec: DesignSpec
    compensator: Compensator


def load_result(path: str | Path) -> dict:
    """The JSON object of a result file; exit 2 if unreadable or not JSON."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CompdesignError(f"{path}: cannot read: {exc.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CompdesignError(f"{path}: not a JSON result file ({exc})") from None
    return data


def read_design(data, source: str, name: str | None = None) -> StoredDesign:
    """Validate a result JSON: keys, schema version, problem hash, spec, constraints, compensator."""
    from .compensator import Compensator
    from .optimize.result import RESULT_SCHEMA_VERSION

    if not isinstance(data, dict):
        raise CompdesignError(f"{source}: not a design result (expected a JSON object)")
    for key in RESULT_KEYS:
        if key not in data:
            raise CompdesignError(f"{source}: {key}: missing (is this a `compdesign design` result?)")
    version = data["schema_version"]
    if isinstance(version, bool) or version != RESULT_SCHEMA_VERSION:
        raise CompdesignError(f"{source}: schema_version {version!r}: unknown (this compdesign reads result "
                              f"schema {RESULT_SCHEMA_VERSION})")
    if not isinstance(data["axis"], str) or not AXIS_PATTERN.fullmatch(data["axis"]):
        raise CompdesignError(f"{source}: axis: must be a problem name (letters, digits, _ . -), got {data['axis']!r}")
    problem = _read_problem(data["problem"], source)
    spec = _read_spec(data["spec"], data["arch"], problem, source)
    constraints = _table(data["constraints"], "constraints", source)
    for key in CONSTRAINT_KEYS:
        if key not in constraints:
            raise CompdesignError(f"{source}: constraints.{key}: missing")
        if constraints[key] != getattr(spec, key):
            raise CompdesignError(f"{source}: constraints.{key} = {constraints[key]!r} disagrees with spec.{key} = "
                                  f"{getattr(spec, key)!r} (edited result?)")
    comp = _table(data["compensator"], "compensator", source)
    for key in ("gain", "zeros", "poles"):
        if key not in comp:
            raise CompdesignError(f"{source}: compensator.{key}: missing")
    compensator = Compensator.from_values(comp["gain"], comp["zeros"], comp["poles"], f"{source}: compensator")
    return StoredDesign(name or f"{data['axis']}-{data['arch']}", source, data, problem, spec, compensator)


def _table(value, key: str, source: str) -> dict:
    if not isinstance(value, dict):
        raise CompdesignError(f"{source}: {key}: must be an object, got {value!r}")
    return value


def _read_problem(block, source: str):
    """The problem from its echo; the echo must hash to the stored hash."""
    import hashlib

    from .problem import from_dict

    block = _table(block, "problem", source)
    for key in ("name", "hash", "echo"):
        if key not in block:
            raise CompdesignError(f"{source}: problem.{key}: missing")
    echo = _table(block["echo"], "problem.echo", source)
    # the canonical form of Problem.hash, over the echo as the design stored it: a later
    # compdesign that fills in new defaults on validation still recognises an unedited echo
    digest = hashlib.sha256(json.dumps(echo, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    if digest != block["hash"]:
        raise CompdesignError(f"{source}: problem.echo: does not match problem.hash (the problem was edited after "
                              f"the design)")
    return from_dict(echo, f"{source}: problem.echo", str(block["name"]))


def _read_spec(raw, arch, problem, source: str):
    """The :class:`~compdesign.optimize.spec.DesignSpec` stored in ``spec``, checked field by field."""
    import math
    from dataclasses import fields

    from .optimize.spec import DesignSpec
    from .problem import ARCHITECTURES

    raw = _table(raw, "spec", source)
    names = [f.name for f in fields(DesignSpec)]
    for key in raw:
        if key not in names:
            raise CompdesignError(f"{source}: spec.{key}: unknown key (known: {', '.join(names)})")
    for key in names:
        if key not in raw:
            raise CompdesignError(f"{source}: spec.{key}: missing")

    def number(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    bad = []
    if raw["arch"] not in ARCHITECTURES or raw["arch"] != arch:
        bad.append(("arch", f"must be the result's arch {arch!r}, one of {', '.join(ARCHITECTURES)}"))
    bad += [(key, "must be a finite number") for key in ("min_gm_db", "min_pm_deg", "band_guard_db", "gm_guard_db",
                                                       "pm_guard_deg") if not number(raw[key])]
    if raw["max_gain_db"] is not None and not number(raw["max_gain_db"]):
        bad.append(("max_gain_db", "must be a finite number [dB] or null"))
    bad += [(key, "must be an integer") for key in ("sections", "seed")
            if not isinstance(raw[key], int) or isinstance(raw[key], bool)]
    bad += [(key, "must be [low, high]") for key in ("gain_bounds", "root_bounds_rad_s")
            if not (isinstance(raw[key], list) and len(raw[key]) == 2 and all(number(v) for v in raw[key]))]
    if bad:
        key, reason = bad[0]
        raise CompdesignError(f"{source}: spec.{key}: {reason}, got {raw[key]!r}")
    spec = DesignSpec(**{**raw, "gain_bounds": tuple(raw["gain_bounds"]),
                         "root_bounds_rad_s": tuple(raw["root_bounds_rad_s"])})
    try:
        spec.validate(problem)
    except CompdesignError as exc:
        raise CompdesignError(f"{source}: spec: {exc}") from None
    return spec


# --------------------------------------------------------------------------- realisation and verification
@dataclass(frozen=True)
class CoefficientExport:
    """A verified discrete realisation: everything the three formats write.

    Attributes
    ----------
    design : the validated result
    method : ``tustin`` or ``matched``
    stages : ``first-order`` or ``biquad``
    sos : (S, 6) float64 scipy rows of C(z)
    cmsis_f32 : (5·S,) float32 values (held as float64) of the CMSIS DF2T stages
    pi_sos : (1, 6) float64 PI section (closed), else ``None``
    pi_cmsis_f32 : (5,) float32 values of the PI stage (closed), else ``None``
    verification : ``constraints``, ``float64`` and ``float32`` figures (module docstring)
    provenance : version, problem hash, result hash, result file
    """

    design: StoredDesign
    method: str
    stages: str
    sos: np.ndarray
    cmsis_f32: np.ndarray
    pi_sos: np.ndarray | None
    pi_cmsis_f32: np.ndarray | None
    verification: dict
    provenance: dict

    def to_dict(self) -> dict:
        """The coeffs.json object."""
        d, problem = self.design, self.design.problem
        pi = None
        if self.pi_sos is not None:
            pi = {"Kp": problem.Kp, "Ki": problem.Ki, "method": "tustin", "sos": self.pi_sos.tolist(),
                  "cmsis_df2t_f32": self.pi_cmsis_f32.tolist(),
                  "note": "marginally stable integrator, pole at z = 1"}
        return {
            "format": "compdesign-coefficients", "schema_version": COEFFS_SCHEMA_VERSION,
            "axis": d.data["axis"], "arch": d.spec.arch, "sample_period_s": problem.T,
            "method": self.method, "stages": self.stages, "continuous": d.compensator.to_dict(),
            "num_stages": len(self.sos), "sos": self.sos.tolist(), "cmsis_df2t_f32": self.cmsis_f32.tolist(),
            "environment_gain": problem.Ze, "force_controller": pi,
            "verification": self.verification, "provenance": self.provenance,
        }


def realise(design: StoredDesign, method: str = "tustin", stages: str = "first-order") -> CoefficientExport:
    """Discretise, arrange in stages, round to float32 and verify both; refuse (exit 3) on any failure."""
    import numpy as np

    if method not in METHODS:
        raise CompdesignError(f"--method {method}: unknown method (known: {', '.join(METHODS)})")
    if stages not in STAGES:
        raise CompdesignError(f"--stages {stages}: unknown stage layout (known: {', '.join(STAGES)})")

    from . import __version__
    from . import coefficients as co
    from .optimize.result import result_hash, verify
    from .problem import from_dict

    problem, spec, T = design.problem, design.spec, design.problem.T
    zeros, poles, k = co.discrete_zpk(design.compensator, T, method)
    sos = co.to_sos(zeros, poles, k) if stages == "biquad" else co.first_order_sos(zeros, poles, k)
    cmsis32 = co.cmsis_df2t(co.round_float32(sos))
    closed = spec.arch == "closed"
    pi = co.pi_sos(problem.Kp, problem.Ki, T) if closed else None
    pi32 = pi.astype(np.float32).astype(float) if closed else None  # its roots are real whatever the rounding

    what = {"float64": f"the float64 discrete compensator ({method})",
            "float32": f"the float32 realisation ({method}, {stages} stages)"}

    def refusal(label: str, reason: str) -> InfeasibleError:
        return InfeasibleError(f"{design.source}: refused, no coefficient file written: {what[label]} {reason}")

    # float64: the discrete compensator itself, on the problem as designed
    try:
        realised64 = co.equivalent_compensator(zeros, poles, k, T)
    except ValueError as exc:
        raise refusal("float64", f"has no real first-order equivalent: {exc}") from None
    # float32: the CMSIS stages, Ze and PI section as the controller holds them
    zeros32, poles32, k32, labels32 = co.sos_zpk(co.from_cmsis_df2t(cmsis32))
    try:
        realised32 = co.equivalent_compensator(zeros32, poles32, k32, T, labels32)
    except ValueError as exc:
        raise refusal("float32", f"is not verifiable: {exc}") from None
    echo32 = problem.to_dict()
    echo32["environment"]["Ze"] = float(np.float32(problem.Ze))
    if closed:
        echo32["force_control"]["Kp"], echo32["force_control"]["Ki"] = co.pi_gains(pi32, T)
    problem32 = from_dict(echo32, f"{design.source}: float32 problem", problem.name)

    verification = {"loop": "discrete", "constraints": {key: getattr(spec, key) for key in CONSTRAINT_KEYS}}
    for label, prob, comp in (("float64", problem, realised64), ("float32", problem32, realised32)):
        figures = verify(prob, spec, comp)
        figures["realised"] = {"compensator": comp.to_dict(), "environment_gain": prob.Ze,
                               "force_controller": {"Kp": prob.Kp, "Ki": prob.Ki} if closed else None}
        verification[label] = figures
        if not figures["passed"]:
            raise refusal(label, f"fails on the exact discrete loop: {_failures(figures, spec)}")
    band64, band32 = verification["float64"]["band_hz"], verification["float32"]["band_hz"]
    verification["float32"]["band_loss_rel"] = (band64 - band32) / band64 if band64 > 0 else 0.0
    if verification["float32"]["band_loss_rel"] > BAND_LOSS_REL:
        raise refusal("float32", f"loses the band: {band32:.4f} Hz against {band64:.4f} Hz at float64 (more than "
                                 f"{BAND_LOSS_REL:.1%} short)" + ("; try --stages first-order" if stages == "biquad"
                                                                  else ""))
    provenance = {"compdesign": __version__, "problem_hash": design.data["problem"]["hash"],
                  "result_hash": result_hash(design.data), "result_file": _file_name(design.source)}
    return CoefficientExport(design, method, stages, sos, cmsis32, pi,
                             co.cmsis_df2t(pi32) if closed else None, verification, provenance)


def _failures(figures: dict, spec) -> str:
    """The failed checks of a :func:`verify` dict, with their figures."""
    from .report import fmt

    checks, out = figures["checks"], []
    if not checks["stable"]:
        out.append(f"closed loop unstable (spectral radius {figures['spectral_radius']:.6f})")
    if not checks["gm"]:
        out.append(f"|GM| {fmt(figures['gm_db'], '.4f')} dB < {spec.min_gm_db:g} dB")
    if not checks["pm"]:
        out.append(f"PM {fmt(figures['pm_deg'], '.4f')} deg < {spec.min_pm_deg:g} deg")
    if not checks["peak_gain"]:
        out.append(f"peak |C| {figures['peak_gain_db']:.6f} dB > {spec.max_gain_db:g} dB")
    return "; ".join(out)


def _file_name(source: str) -> str | None:
    path = Path(source)
    return path.name if path.suffix == ".json" else None


# --------------------------------------------------------------------------- formats
def render_json(export: CoefficientExport) -> str:
    from .report import to_json

    return to_json(export.to_dict()) + "\n"


def render_csv(export: CoefficientExport) -> str:
    rows = ["b0,b1,b2,a0,a1,a2"] + [",".join(repr(float(v)) for v in row) for row in export.sos]
    return "\n".join(rows) + "\n"


def render_header(export: CoefficientExport, prefix: str = DEFAULT_PREFIX) -> str:
    """The C99 header: CMSIS DF2T stages, T, Ze, PI (closed), and the design in a comment."""
    d, ver, prov = export.design, export.verification, export.provenance
    problem, spec, comp = d.problem, d.spec, d.compensator
    n = len(export.sos)
    peak = "none" if spec.max_gain_db is None else f"{spec.max_gain_db:g} dB"
    lines = [
        f"/* {d.name}.h: discrete lead/lag compensator C(z), axis {d.data['axis']}, {spec.arch} force control.",
        f" * Generated by compdesign {prov['compdesign']} (compdesign export); regenerate, do not edit.",
        " *",
        " * Layout: CMSIS-DSP arm_biquad_cascade_df2T_f32, 5 coefficients per stage {b0, b1, b2, a1, a2},",
        " * feedback terms negated (CMSIS adds them): y = b0*x + d1; d1 = b1*x + a1*y + d2; d2 = b2*x + a2*y.",
        f" *   arm_biquad_cascade_df2T_init_f32(&S, {prefix}_NUM_STAGES, {prefix}_COEFFS, state);",
        f" *   with float32_t state[2 * {prefix}_NUM_STAGES], run once every {prefix}_SAMPLE_PERIOD_S.",
        " *",
        f" * Continuous design: C(s) = {comp.zpk_string()}",
        f" *   gain {comp.gain!r}, zeros {list(comp.zeros)!r} rad/s, poles {list(comp.poles)!r} rad/s",
        f" * Discretisation: {export.method}, T = {problem.T!r} s, {n} {export.stages} stage(s)",
        f" * Constraints: |GM| >= {spec.min_gm_db:g} dB, PM >= {spec.min_pm_deg:g} deg, peak |C| <= {peak}, stable",
        f" * Verified on the exact discrete loop ({ver['float64']['grid_points']} frequencies):",
    ]
    for label in ("float64", "float32"):
        v = ver[label]
        lines.append(f" *   {label}: band {v['band_hz']:.6f} Hz, GM {_fmt(v['gm_db'])} dB, PM {_fmt(v['pm_deg'])} deg, "
                     f"peak {v['peak_gain_db']:.6f} dB, {'stable' if v['stable'] else 'UNSTABLE'}")
    lines += [
        f" * Provenance: problem sha256 {prov['problem_hash']}",
        f" *   result sha256 {prov['result_hash']} ({prov['result_file'] or d.name})",
        " */",
        f"#ifndef {prefix}_COEFFS_H",
        f"#define {prefix}_COEFFS_H",
        "",
        f"#define {prefix}_NUM_STAGES {n}",
        f"#define {prefix}_SAMPLE_PERIOD_S {_c_float(problem.T)} /* T [s] */",
        f"#define {prefix}_ENVIRONMENT_GAIN {_c_float(problem.Ze)} /* Ze [N/m] */",
        "",
        f"static const float {prefix}_COEFFS[5*{prefix}_NUM_STAGES] = {{",
        *[f"    {', '.join(_c_float(v) for v in export.cmsis_f32[5 * s:5 * s + 5])}," for s in range(n)],
        "};",
    ]
    if export.pi_sos is not None:
        lines += [
            "",
            f"/* PI force controller C_m(z) = Kp + Ki*(T/2)*(z + 1)/(z - 1) (Tustin): one DF2T stage, a marginally",
            " * stable integrator (pole at z = 1); bound its state in the application. */",
            f"#define {prefix}_PI_KP {_c_float(problem.Kp)} /* [N/N] */",
            f"#define {prefix}_PI_KI {_c_float(problem.Ki)} /* [N/(N*s)] */",
            f"#define {prefix}_PI_NUM_STAGES 1",
            f"static const float {prefix}_PI_COEFFS[5*{prefix}_PI_NUM_STAGES] = {{",
            f"    {', '.join(_c_float(v) for v in export.pi_cmsis_f32)},",
            "};",
        ]
    lines += ["", f"#endif /* {prefix}_COEFFS_H */", ""]
    return "\n".join(lines)


def _fmt(value, digits: int = 6) -> str:
    """A margin [dB or deg]; ``None`` is an infinite margin."""
    return "inf" if value is None else f"{value:.{digits}f}"


def _c_float(value: float) -> str:
    """A C float constant that parses to the float32 nearest ``value``: shortest round-trip digits + ``f``."""
    import numpy as np

    text = str(np.float32(value))
    return text + ("f" if any(c in text for c in ".e") else ".0f")


def render(fmt: str, export: CoefficientExport, prefix: str) -> str:
    """The text of one format."""
    if fmt == "json":
        return render_json(export)
    if fmt == "csv":
        return render_csv(export)
    return render_header(export, prefix)


# --------------------------------------------------------------------------- orchestration
def check_formats(formats) -> list[str]:
    """Validated formats, duplicates removed, in order."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise CompdesignError(f"--format {','.join(unknown)}: unknown format (known: {', '.join(FORMATS)})")
    return list(dict.fromkeys(formats))


def parse_formats(text: str) -> list[str]:
    """argparse type of ``--format`` and ``design --export``: comma-separated formats."""
    formats = [f.strip() for f in text.split(",") if f.strip()]
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise argparse.ArgumentTypeError(f"unknown format {','.join(unknown) or text!r} (known: {', '.join(FORMATS)})")
    return list(dict.fromkeys(formats))


def check_prefix(prefix: str) -> str:
    if not isinstance(prefix, str) or not PREFIX_PATTERN.fullmatch(prefix):
        raise CompdesignError(f"--prefix {prefix}: must be an upper-case C identifier (A-Z, 0-9 and single "
                              f"underscores, starting with a letter), e.g. {DEFAULT_PREFIX}")
    return prefix


def export_result(result, formats, out_dir=None, prefix: str = DEFAULT_PREFIX, method: str = "tustin",
                  stages: str = "first-order") -> list[Path]:
    """Validate a result, re-verify its realisation and write the coefficient files.

    Parameters
    ----------
    result : path of a result JSON, or its dict
    formats : some of ``json``, ``csv``, ``c``
    out_dir : output folder; default the result's own folder (required for a dict)
    prefix : C identifier prefix of the header
    method : ``tustin`` or ``matched``
    stages : ``first-order`` or ``biquad``

    Returns
    -------
    the written paths, ``DIR/<name>.coeffs.json``, ``.sos.csv``, ``.h``. Nothing is written
    if any check fails: :class:`CompdesignError` (exit 2) or :class:`InfeasibleError` (exit 3).
    """
    return _export(result, formats, out_dir, prefix, method, stages)[1]


def _export(result, formats, out_dir, prefix, method, stages) -> tuple[CoefficientExport, list[Path]]:
    from .report import write_atomic

    formats = check_formats(formats)
    prefix = check_prefix(prefix)
    if isinstance(result, dict):
        if out_dir is None:
            raise CompdesignError("export of a result dict needs an output folder")
        design = read_design(result, "result")
    else:
        path = Path(result)
        design = read_design(load_result(path), str(path), path.stem)
        out_dir = path.parent if out_dir is None else out_dir
    export = realise(design, method, stages)
    contents = {Path(out_dir) / f"{design.name}{FORMATS[f]}": render(f, export, prefix) for f in formats}
    return export, [write_atomic(p, text) for p, text in contents.items()]


# --------------------------------------------------------------------------- command line
def add_parser(sub) -> None:
    """Register ``compdesign export`` on the CLI's subparsers."""
    p = sub.add_parser(
        "export", help="write verified discrete coefficients (JSON, CSV, C header) of a design result",
        description="Re-verify a design result on the exact discrete loop at float64 and with its coefficients "
                    "rounded to float32, then write them: RESULT's <name>.coeffs.json (documented schema), "
                    "<name>.sos.csv (scipy rows b0,b1,b2,a0,a1,a2) or <name>.h (C99, CMSIS-DSP "
                    "arm_biquad_cascade_df2T_f32 order {b0,b1,b2,-a1,-a2}). Exit 3 and nothing written if the "
                    "realisation fails a constraint; exit 2 for a malformed or edited result.",
        epilog="example: compdesign export results/phi-closed.json --format json,c --prefix PHI",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("result", metavar="RESULT.json", help="a result written by compdesign design")
    p.add_argument("--format", type=parse_formats, required=True, metavar="json|csv|c",
                   help="one or more formats, comma-separated")
    p.add_argument("--out", metavar="DIR", help="output folder (default: the result's folder)")
    p.add_argument("--prefix", default=DEFAULT_PREFIX,
                   help=f"prefix of the C header's names, an upper-case C identifier (default {DEFAULT_PREFIX})")
    p.add_argument("--method", choices=METHODS, default="tustin",
                   help="tustin: the design's own discretisation (default); matched: matched pole-zero, DC gain "
                        "kept (verified as exported)")
    p.add_argument("--stages", choices=STAGES, default="first-order",
                   help="first-order: one CMSIS stage per lead/lag section (default); biquad: zpk2sos pairs them, "
                        "half the stages but ill-conditioned in float32 for roots far below Nyquist")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    export, paths = _export(args.result, args.format, args.out, args.prefix, args.method, args.stages)
    print(format_summary(export, paths))
    return 0


def format_summary(export: CoefficientExport, paths: list[Path]) -> str:
    """What ``compdesign export`` prints: realisation, float64/float32 figures, files."""
    d, ver = export.design, export.verification
    cons = ver["constraints"]
    peak = "none" if cons["max_gain_db"] is None else f"{cons['max_gain_db']:g} dB"
    lines = [
        f"{d.name}: C(s) = {d.compensator.zpk_string()}",
        f"  {export.method} at T = {d.problem.T * 1e3:g} ms, {len(export.sos)} {export.stages} stage(s)"
        + (", PI force controller: 1 stage (integrator)" if export.pi_sos is not None else ""),
        f"  verified on the exact discrete loop ({ver['float64']['grid_points']} frequencies; |GM| >= "
        f"{cons['min_gm_db']:g} dB, PM >= {cons['min_pm_deg']:g} deg, peak <= {peak}, stable):",
        f"    {'':8s} {'band Hz':>10s} {'GM dB':>10s} {'PM deg':>10s} {'peak dB':>10s}  stable",
    ]
    for label in ("float64", "float32"):
        v = ver[label]
        lines.append(f"    {label:8s} {v['band_hz']:10.5f} {_fmt(v['gm_db'], 5):>10s} {_fmt(v['pm_deg'], 5):>10s} "
                     f"{v['peak_gain_db']:10.5f}  {'yes' if v['stable'] else 'NO'}")
    lines += [f"  wrote {p}" for p in paths]
    return "\n".join(lines)
