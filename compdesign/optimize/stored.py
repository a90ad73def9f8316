"""A design result read back from its JSON and validated: the one reader of result files.

The problem is rebuilt from the stored echo, whose hash must match; the spec and
the constraints are checked field by field; the compensator is rebuilt. Anything
malformed or edited is a :class:`~compdesign.errors.CompdesignError` (exit 2).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from compdesign._util import content_hash
from compdesign.errors import CompdesignError
from compdesign.model.compensator import Compensator
from compdesign.model.problem import Problem
from compdesign.optimize.result import RESULT_SCHEMA_VERSION
from compdesign.optimize.spec import DesignSpec

AXIS_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
RESULT_KEYS = ("schema_version", "axis", "arch", "compensator", "spec", "constraints", "problem")
CONSTRAINT_KEYS = ("min_gm_db", "min_pm_deg", "max_gain_db")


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


def load_result(path: str | Path, label: str | None = None) -> dict:
    """The JSON object of a result file; exit 2 if missing, unreadable or not JSON.

    ``label`` names the file in messages (default: the path), e.g. ``--design d.json``.
    """
    from compdesign._util import read_text, shown

    path = Path(path)
    label = label or shown(path)
    try:
        data = json.loads(read_text(path, label))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise CompdesignError(f"{label}: not a JSON result file ({exc})") from None
    return data


def read_design_file(path: str | Path, arch: str | None = None, flag: str = "--design") -> StoredDesign:
    """Load and validate the result file ``path``; with ``arch``, it must be designed for it."""
    label = f"{flag} {path}"
    design = read_design(load_result(path, label), label, Path(path).stem)
    if arch is not None and design.spec.arch != arch:
        raise CompdesignError(f"{label}: designed for --arch {design.spec.arch}, not {arch}")
    return design


def design_compensator(path: str | Path, arch: str) -> Compensator:
    """The compensator of the result file ``path``, designed for ``arch``."""
    return read_design_file(path, arch).compensator


def read_design(data: Any, source: str, name: str | None = None) -> StoredDesign:
    """Validate a result JSON: keys, schema version, problem hash, spec, constraints, compensator."""

    if not isinstance(data, dict):
        raise CompdesignError(f"{source}: not a design result (expected a JSON object)")
    for key in RESULT_KEYS:
        if key not in data:
            raise CompdesignError(f"{source}: {key}: missing (is this a `compdesign design` result?)")
    version = data["schema_version"]
    if isinstance(version, bool) or version != RESULT_SCHEMA_VERSION:
        raise CompdesignError(
            f"{source}: schema_version {version!r}: unknown (this compdesign reads result "
            f"schema {RESULT_SCHEMA_VERSION})"
        )
    if not isinstance(data["axis"], str) or not AXIS_PATTERN.fullmatch(data["axis"]):
        raise CompdesignError(f"{source}: axis: must be a problem name (letters, digits, _ . -), got {data['axis']!r}")
    problem = _read_problem(data["problem"], source)
    spec = _read_spec(data["spec"], data["arch"], problem, source)
    constraints = _table(data["constraints"], "constraints", source)
    for key in CONSTRAINT_KEYS:
        if key not in constraints:
            raise CompdesignError(f"{source}: constraints.{key}: missing")
        if constraints[key] != getattr(spec, key):
            raise CompdesignError(
                f"{source}: constraints.{key} = {constraints[key]!r} disagrees with spec.{key} = "
                f"{getattr(spec, key)!r} (edited result?)"
            )
    comp = _table(data["compensator"], "compensator", source)
    for key in ("gain", "zeros", "poles"):
        if key not in comp:
            raise CompdesignError(f"{source}: compensator.{key}: missing")
    compensator = Compensator.from_values(comp["gain"], comp["zeros"], comp["poles"], f"{source}: compensator")
    if compensator.sections != spec.sections:
        raise CompdesignError(
            f"{source}: compensator: {compensator.sections} sections, spec.sections = {spec.sections} (edited result?)"
        )
    _check_integrity(data, problem, spec, source)
    return StoredDesign(name or f"{data['axis']}-{data['arch']}", source, data, problem, spec, compensator)


def _check_integrity(data: dict, problem: Problem, spec: DesignSpec, source: str) -> None:
    """The result's own hash, if it has one, and the constraints against the hashed problem echo.

    ``result_hash`` covers everything but provenance and timings, so an edited compensator,
    constraint or figure is refused. A result written before results carried their hash
    (still loadable) must at least have the constraints of its problem echo, whose hash
    is checked: its ``[design]`` table is what the design ran under.
    """
    from compdesign.optimize.result import DESIGN_TABLE_KEYS, result_hash

    if "result_hash" in data and data["result_hash"] != result_hash(data):
        raise CompdesignError(f"{source}: result_hash: does not match the result's content (edited after the design?)")
    for key in DESIGN_TABLE_KEYS:
        echo, given = getattr(problem.design, key), getattr(spec, key)
        if echo != given:
            raise CompdesignError(
                f"{source}: spec.{key} = {given!r} disagrees with the problem echo's design.{key} "
                f"= {echo!r} (edited result?)"
            )


#: how closely a result's claimed figures must match the figures re-verified from its compensator
CLAIM_REL, CLAIM_ABS = 1e-6, 1e-6


def check_claims(design: StoredDesign) -> dict:
    """Re-verify the compensator on the exact discrete loop; its band and margins must be the result's claims.

    Returns the fresh :func:`~compdesign.optimize.result.verify` figures. A result whose
    compensator does not give the figures it claims was edited: :class:`CompdesignError` (exit 2).
    """
    import math

    from compdesign.optimize.result import verify

    figures = verify(design.problem, design.spec, design.compensator)
    claims = _table(design.data.get("verification"), "verification", design.source)
    for key, unit in (("band_hz", "Hz"), ("gm_db", "dB"), ("pm_deg", "deg"), ("peak_gain_db", "dB"), ("stable", "")):
        if key not in claims:
            raise CompdesignError(f"{design.source}: verification.{key}: missing")
        claimed, fresh = claims[key], figures[key]
        if key == "stable" or claimed is None or fresh is None:
            same = claimed == fresh
        else:
            same = (
                isinstance(claimed, (int, float))
                and not isinstance(claimed, bool)
                and math.isclose(claimed, fresh, rel_tol=CLAIM_REL, abs_tol=CLAIM_ABS)
            )
        if not same:
            raise CompdesignError(
                f"{design.source}: verification.{key}: the result claims {claimed!r} {unit}, its "
                f"compensator gives {fresh!r} {unit} (edited result?)"
            )
    return figures


def _table(value: Any, key: str, source: str) -> dict:
    if not isinstance(value, dict):
        raise CompdesignError(f"{source}: {key}: must be an object, got {value!r}")
    return value


def _read_problem(block: Any, source: str) -> Problem:
    """The problem from its echo; the echo must hash to the stored hash."""
    from compdesign.model.problem import from_dict

    block = _table(block, "problem", source)
    for key in ("name", "hash", "echo"):
        if key not in block:
            raise CompdesignError(f"{source}: problem.{key}: missing")
    echo = _table(block["echo"], "problem.echo", source)
    # the canonical form of Problem.hash, over the echo as the design stored it: a later
    # compdesign that fills in new defaults on validation still recognises an unedited echo
    digest = content_hash(echo)
    if digest != block["hash"]:
        raise CompdesignError(
            f"{source}: problem.echo: does not match problem.hash (the problem was edited after the design)"
        )
    return from_dict(echo, f"{source}: problem.echo", str(block["name"]))


#: spec keys newer than the first results: their value when a stored result has none
SPEC_DEFAULTS = {"transparency": "thesis", "max_dc_error_db": None}


def _read_spec(raw: Any, arch: str, problem: Problem, source: str) -> DesignSpec:
    """The :class:`~compdesign.optimize.spec.DesignSpec` stored in ``spec``, checked field by field."""
    import math
    from dataclasses import fields

    from compdesign.model.problem import ARCHITECTURES

    raw = _table(raw, "spec", source)
    names = [f.name for f in fields(DesignSpec)]
    for key in raw:
        if key not in names:
            raise CompdesignError(f"{source}: spec.{key}: unknown key (known: {', '.join(names)})")
    raw = {**SPEC_DEFAULTS, **raw}
    for key in names:
        if key not in raw:
            raise CompdesignError(f"{source}: spec.{key}: missing")

    def number(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    bad = []
    if raw["arch"] not in ARCHITECTURES or raw["arch"] != arch:
        bad.append(("arch", f"must be the result's arch {arch!r}, one of {', '.join(ARCHITECTURES)}"))
    bad += [
        (key, "must be a finite number")
        for key in ("min_gm_db", "min_pm_deg", "band_guard_db", "gm_guard_db", "pm_guard_deg")
        if not number(raw[key])
    ]
    if not isinstance(raw["transparency"], str):
        bad.append(("transparency", "must be a definition name (thesis or impedance)"))
    bad += [
        (key, "must be a finite number [dB] or null")
        for key in ("max_gain_db", "max_dc_error_db")
        if raw[key] is not None and not number(raw[key])
    ]
    bad += [
        (key, "must be an integer")
        for key in ("sections", "seed")
        if not isinstance(raw[key], int) or isinstance(raw[key], bool)
    ]
    bad += [
        (key, "must be [low, high]")
        for key in ("gain_bounds", "root_bounds_rad_s")
        if not (isinstance(raw[key], list) and len(raw[key]) == 2 and all(number(v) for v in raw[key]))
    ]
    if bad:
        key, reason = bad[0]
        raise CompdesignError(f"{source}: spec.{key}: {reason}, got {raw[key]!r}")
    spec = DesignSpec(
        **{**raw, "gain_bounds": tuple(raw["gain_bounds"]), "root_bounds_rad_s": tuple(raw["root_bounds_rad_s"])}
    )
    try:
        spec.validate(problem)
    except CompdesignError as exc:
        raise CompdesignError(f"{source}: spec: {exc}") from None
    return spec
