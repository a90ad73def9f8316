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
(:mod:`compdesign.export.coefficients`). Both must meet the constraints, and the float32
realisation must also keep the float64 band to ``BAND_LOSS_REL``: designs sit on the
edge of the ±3 dB corridor, so a rounding that moves the transparency by a few hundredths
of a dB can take the whole band while every margin still holds. A failure exits 3 and
writes nothing; a malformed or edited result exits 2.

Stages. ``first-order`` (the default) gives each lead/lag section its own stage, ordered
like ``scipy.signal.zpk2sos``. ``biquad`` pairs them with ``zpk2sos`` and halves the
stage count, but a float32 biquad fixes two roots near z = 1 only to about the square root
of its coefficient rounding: the thesis's open compensator (pole at 0.95 rad/s) loses 3 % of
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
    (docs/references.md §5: CMSIS adds its feedback terms)
environment_gain : Ze [N/m], the virtual stiffness the controller applies
environment : the virtual environment Z_e(z) = Ze + Be·(1 − z⁻¹)/T: Ze [N/m], Be [N·s/m]
    (0 for a pure spring), ``method`` ``backward-difference``, ``taps`` [b0, b1] [N/m] with
    F_e[n] = b0·x[n] + b1·x[n−1] (b0 = Ze + Be/T, b1 = −Be/T) and ``taps_f32``, the
    float32 values exactly (added in compdesign 0.x; ``environment_gain`` is kept)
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

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from compdesign.errors import CompdesignError, InfeasibleError

if TYPE_CHECKING:  # the heavy modules load inside the functions: `compdesign --help` imports this one
    import numpy as np

    from compdesign.optimize.spec import DesignSpec
    from compdesign.optimize.stored import StoredDesign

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

    @property
    def environment_taps(self) -> np.ndarray:
        """[b0, b1] [N/m] of the sampled environment (:func:`~compdesign.coefficients.environment_fir`)."""
        from .coefficients import environment_fir

        p = self.design.problem
        return environment_fir(p.Ze, p.Be, p.T)

    def to_dict(self) -> dict:
        """The coeffs.json object."""
        import numpy as np

        d, problem = self.design, self.design.problem
        pi = None
        if self.pi_sos is not None and self.pi_cmsis_f32 is not None:
            pi = {
                "Kp": problem.Kp,
                "Ki": problem.Ki,
                "method": "tustin",
                "sos": self.pi_sos.tolist(),
                "cmsis_df2t_f32": self.pi_cmsis_f32.tolist(),
                "note": "marginally stable integrator, pole at z = 1",
            }
        return {
            "format": "compdesign-coefficients",
            "schema_version": COEFFS_SCHEMA_VERSION,
            "axis": d.data["axis"],
            "arch": d.spec.arch,
            "sample_period_s": problem.T,
            "method": self.method,
            "stages": self.stages,
            "continuous": d.compensator.to_dict(),
            "num_stages": len(self.sos),
            "sos": self.sos.tolist(),
            "cmsis_df2t_f32": self.cmsis_f32.tolist(),
            "environment_gain": problem.Ze,
            "force_controller": pi,
            "environment": {
                "Ze": problem.Ze,
                "Be": problem.Be,
                "method": "backward-difference",
                "taps": self.environment_taps.tolist(),
                "taps_f32": self.environment_taps.astype(np.float32).astype(float).tolist(),
            },
            "verification": self.verification,
            "provenance": self.provenance,
        }


def realise(design: StoredDesign, method: str = "tustin", stages: str = "first-order") -> CoefficientExport:
    """Discretise, arrange in stages, round to float32 and verify both; refuse (exit 3) on any failure."""
    import numpy as np

    if method not in METHODS:
        raise CompdesignError(f"--method {method}: unknown method (known: {', '.join(METHODS)})")
    if stages not in STAGES:
        raise CompdesignError(f"--stages {stages}: unknown stage layout (known: {', '.join(STAGES)})")

    from compdesign import __version__
    from compdesign.export import coefficients as co
    from compdesign.model.problem import from_dict
    from compdesign.optimize import stored
    from compdesign.optimize.result import result_hash, verify

    stored.check_claims(design)
    problem, spec, T = design.problem, design.spec, design.problem.T
    zeros, poles, k = co.discrete_zpk(design.compensator, T, method)
    sos = co.to_sos(zeros, poles, k) if stages == "biquad" else co.first_order_sos(zeros, poles, k)
    cmsis32 = co.cmsis_df2t(co.round_float32(sos))
    closed = spec.arch == "closed"
    pi = co.pi_sos(problem.Kp, problem.Ki, T) if closed else None
    pi32 = None if pi is None else pi.astype(np.float32).astype(float)  # its roots are real whatever the rounding

    what: dict[str, str] = {
        "float64": f"the float64 discrete compensator ({method})",
        "float32": f"the float32 realisation ({method}, {stages} stages)",
    }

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
    # the environment as the controller holds it: two float32 taps (Ze alone when Be = 0)
    echo32["environment"]["Ze"], echo32["environment"]["Be"] = co.environment_values(
        co.environment_fir(problem.Ze, problem.Be, T).astype(np.float32), T
    )
    if pi32 is not None:
        echo32["force_control"]["Kp"], echo32["force_control"]["Ki"] = co.pi_gains(pi32, T)
    problem32 = from_dict(echo32, f"{design.source}: float32 problem", problem.name)

    verification: dict = {"loop": "discrete", "constraints": {k: getattr(spec, k) for k in stored.CONSTRAINT_KEYS}}
    for label, prob, comp in (("float64", problem, realised64), ("float32", problem32, realised32)):
        figures = verify(prob, spec, comp)
        figures["realised"] = {
            "compensator": comp.to_dict(),
            "environment_gain": prob.Ze,
            "environment_damping": prob.Be,
            "force_controller": {"Kp": prob.Kp, "Ki": prob.Ki} if closed else None,
        }
        verification[label] = figures
        if not figures["passed"]:
            raise refusal(label, f"fails on the exact discrete loop: {_failures(figures, spec)}")
    band64, band32 = verification["float64"]["band_hz"], verification["float32"]["band_hz"]
    verification["float32"]["band_loss_rel"] = (band64 - band32) / band64 if band64 > 0 else 0.0
    if verification["float32"]["band_loss_rel"] > BAND_LOSS_REL:
        raise refusal(
            "float32",
            f"loses the band: {band32:.4f} Hz against {band64:.4f} Hz at float64 (more than "
            f"{BAND_LOSS_REL:.1%} short)" + ("; try --stages first-order" if stages == "biquad" else ""),
        )
    provenance = {
        "compdesign": __version__,
        "problem_hash": design.data["problem"]["hash"],
        "result_hash": result_hash(design.data),
        "result_file": _file_name(design.source),
    }
    return CoefficientExport(
        design,
        method,
        stages,
        sos,
        cmsis32,
        pi,
        None if pi32 is None else co.cmsis_df2t(pi32),
        verification,
        provenance,
    )


def _failures(figures: dict, spec: DesignSpec) -> str:
    """The failed checks of a :func:`verify` dict, with their figures."""
    from compdesign._util import fmt

    checks, out = figures["checks"], []
    if not checks.get("band", True):
        out.append("no band (the transparency is outside the corridor at f_min)")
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
    from compdesign._util import to_json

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
        lines.append(
            f" *   {label}: band {v['band_hz']:.6f} Hz, GM {_fmt(v['gm_db'])} dB, PM {_fmt(v['pm_deg'])} deg, "
            f"peak {v['peak_gain_db']:.6f} dB, {'stable' if v['stable'] else 'UNSTABLE'}"
        )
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
        f"#define {prefix}_ENVIRONMENT_DAMPING {_c_float(problem.Be)} /* Be [N*s/m] */",
        "/* environment force F_e[n] = B0*x[n] + B1*x[n-1]: Ze + Be*(1 - 1/z)/T, backward difference */",
        *[
            f"#define {prefix}_ENVIRONMENT_B{i} {_c_float(v)} /* [N/m] */"
            for i, v in enumerate(export.environment_taps)
        ],
        "",
        f"static const float {prefix}_COEFFS[5*{prefix}_NUM_STAGES] = {{",
        *[f"    {', '.join(_c_float(v) for v in export.cmsis_f32[5 * s : 5 * s + 5])}," for s in range(n)],
        "};",
    ]
    if export.pi_cmsis_f32 is not None:
        lines += [
            "",
            "/* PI force controller C_m(z) = Kp + Ki*(T/2)*(z + 1)/(z - 1) (Tustin): one DF2T stage, a marginally",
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


def _fmt(value: float | None, digits: int = 6) -> str:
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
def check_formats(formats: Sequence[str]) -> list[str]:
    """Validated formats, duplicates removed, in order."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise CompdesignError(f"--format {','.join(unknown)}: unknown format (known: {', '.join(FORMATS)})")
    return list(dict.fromkeys(formats))


def check_prefix(prefix: str) -> str:
    if not isinstance(prefix, str) or not PREFIX_PATTERN.fullmatch(prefix):
        raise CompdesignError(
            f"--prefix {prefix}: must be an upper-case C identifier (A-Z, 0-9 and single "
            f"underscores, starting with a letter), e.g. {DEFAULT_PREFIX}"
        )
    return prefix


def export_result(
    result: str | Path | dict,
    formats: Sequence[str],
    out_dir: str | Path | None = None,
    prefix: str = DEFAULT_PREFIX,
    method: str = "tustin",
    stages: str = "first-order",
) -> list[Path]:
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
    return realise_and_write(result, formats, out_dir, prefix, method, stages)[1]


def realise_and_write(
    result: str | Path | dict,
    formats: Sequence[str],
    out_dir: str | Path | None,
    prefix: str,
    method: str,
    stages: str,
) -> tuple[CoefficientExport, list[Path]]:
    """:func:`export_result`, also returning the verified realisation. Every file is written, or none."""
    from compdesign._util import check_output, write_all_atomic
    from compdesign.optimize.stored import load_result, read_design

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
    targets = {f: Path(out_dir) / f"{design.name}{FORMATS[f]}" for f in formats}
    check_output(out_dir, "--out", "dir")  # before the verification: nothing is computed for nowhere
    for target in targets.values():
        check_output(target, "--out", "file")
    export = realise(design, method, stages)
    return export, write_all_atomic({target: render(f, export, prefix) for f, target in targets.items()})
