"""The committed results: the README matches the files, and every figure is what the code computes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from helpers import MACHINE_PATH

from compdesign.optimize.result import verify
from compdesign.optimize.stored import read_design
from compdesign.report.summary import collect, collect_zwidth, summary_markdown

RESULTS = Path(__file__).resolve().parents[1] / "results"
DESIGN_FILES = sorted(
    p
    for p in RESULTS.glob("*-*.json")
    if not p.name.startswith(("calibration-", "sweep-", "zwidth-"))
    and not p.name.endswith(".coeffs.json")
    and "-tradeoff-" not in p.name
)
#: trade-off curves: each point was verified when the curve was made; their provenance is checked
TRADEOFF_FILES = sorted(RESULTS.glob("*-tradeoff-*.json"))
REL = 1e-9


def close(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return a == b or abs(a - b) <= REL * max(abs(a), abs(b))


def test_results_readme_is_the_summary_of_the_files():
    results, sweeps = collect(RESULTS)
    assert (RESULTS / "README.md").read_text(encoding="utf-8") == summary_markdown(
        results, sweeps, collect_zwidth(RESULTS)
    )


def test_there_are_results_to_check():
    assert len(DESIGN_FILES) >= 9  # phi, x, y, z × open, closed and the robust design


@pytest.mark.parametrize("path", DESIGN_FILES, ids=lambda p: p.stem)
def test_every_committed_design_verifies_to_its_stored_figures(path):
    """The stored compensator on the stored problem gives the stored verification to 1e-9."""
    data = json.loads(path.read_text(encoding="utf-8"))
    design = read_design(data, str(path), path.stem)
    fresh = verify(design.problem, design.spec, design.compensator)
    stored = data["verification"]
    for key in ("band_hz", "gm_db", "pm_deg", "peak_gain_db"):
        assert close(fresh[key], stored[key]), (key, fresh[key], stored[key])
    assert fresh["stable"] == stored["stable"] and fresh["passed"] == data["verified"]


@pytest.mark.parametrize("path", DESIGN_FILES + TRADEOFF_FILES, ids=lambda p: p.stem)
def test_committed_results_name_no_machine_and_no_modified_code(path):
    text = path.read_text(encoding="utf-8")
    assert "-dirty" not in text
    assert not MACHINE_PATH.search(text), MACHINE_PATH.search(text)
    assert json.loads(text)["provenance"].get("code_modified") is False


@pytest.mark.slow
@pytest.mark.parametrize("stem", ["phi-open", "phi-closed"])
def test_the_design_command_reproduces_the_committed_design(stem):
    from compdesign.optimize import design

    data = json.loads((RESULTS / f"{stem}.json").read_text(encoding="utf-8"))
    stored = read_design(data, stem, stem)
    again = design(stored.problem, stored.spec.arch, spec=stored.spec).to_dict()
    for key in ("gain",):
        assert close(again["compensator"][key], data["compensator"][key])
    for a, b in zip(
        again["compensator"]["zeros"] + again["compensator"]["poles"],
        data["compensator"]["zeros"] + data["compensator"]["poles"],
    ):
        assert math.isclose(a, b, rel_tol=REL)
    assert close(again["verification"]["band_hz"], data["verification"]["band_hz"])
