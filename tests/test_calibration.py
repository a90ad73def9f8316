"""Per-axis problems calibrated to the thesis's experiments."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from compdesign import ProblemError, load_problem
from compdesign.model.problem import from_dict
from compdesign.studies.calibrate import (
    GM_TOL_DB,
    PM_TOL_DEG,
    calibrate,
    meets_requirement,
    report_cases,
    update_problem_text,
)

AXES = ("x", "y", "z")


@pytest.mark.parametrize("axis", AXES)
def test_stored_calibration_meets_the_required_fit(axis):
    """The committed problem files reproduce cases A and C within PM ±10°, GM ±3 dB (discrete loop)."""
    cases = report_cases(load_problem(axis))
    for case in ("A", "C"):
        d = cases[case]["difference"]
        assert abs(d["pm_deg"]) <= PM_TOL_DEG, (axis, case, d)
        assert abs(d["gm_db"]) <= GM_TOL_DB, (axis, case, d)
        assert cases[case]["model"]["stable"]
    assert set(cases) == {"A", "B", "C", "D"}  # B and D reported as validation
    assert not cases["B"]["fitted"] and not cases["D"]["fitted"]


@pytest.mark.parametrize("axis", AXES)
def test_axis_files_follow_table_3_1(axis):
    p = load_problem(axis)
    assert p.Ki == {"x": 15.0, "y": 30.0, "z": 50.0}[axis]
    if axis in ("x", "y"):
        assert p.Kp == 0.0
    assert p.reference("open").gain == {"x": 1.5, "y": 0.9, "z": 1.5}[axis]
    assert p.reference("closed").zeros == {"x": (7.7, 44.0), "y": (15.0, 30.0), "z": (9.5, 40.0)}[axis]


@pytest.mark.slow
@pytest.mark.parametrize("axis", AXES)
def test_calibration_from_scratch_reproduces_a_and_c(axis):
    result = calibrate(load_problem(axis))
    assert result.passed
    assert meets_requirement(result.cases)


def test_calibration_fit_runs_and_meets_the_requirement_on_y():
    result = calibrate(load_problem("y"), starts=2)
    assert result.passed
    assert result.cost < 5


def _raw(axis="y"):
    return load_problem(axis).to_dict()


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["calibration"]["bounds"].update({"manipulator.Mm": [2.0, 5.0]}), "outside [2.0, 5.0]"),
    (lambda d: d["calibration"]["bounds"].update({"manipulator.mass": [0.1, 1.0]}), "not a problem value"),
    (lambda d: d["calibration"]["bounds"].update({"manipulator.bm": [3.0, 1.0]}), "0 <= low < high"),
    (lambda d: d["calibration"].pop("bounds"), "calibration.bounds: missing"),
    (lambda d: d["calibration"]["targets"]["A"].pop("pm_deg"), "need pm_deg and gm_db"),
    (lambda d: d["calibration"]["targets"].update({"E": {"pm_deg": 1.0}}), "unknown case"),
    (lambda d: d["calibration"]["targets"]["B"].update({"phase": 3.0}), "targets.B.phase: unknown key"),
    (lambda d: d["calibration"].update({"starts": 0}), "starts: must be a positive integer"),
])
def test_bad_calibration_entries(mutate, message):
    raw = _raw()
    mutate(raw)
    with pytest.raises(ProblemError, match=re.escape(message)):
        from_dict(raw, "problems/y.toml")


def test_write_keeps_comments_and_round_trips(tmp_path):
    text = (tmp_path / "p.toml")
    src = Path(load_problem("y").source).read_text(encoding="utf-8")
    new = update_problem_text(src, {"manipulator.Mm": 0.5, "actuator.delay_s": 0.004})
    assert "# inertia [kg]" in new and "Mm = 0.5" in new and "delay_s = 0.004" in new
    assert new.count("\n") == src.count("\n")
    text.write_text(new)
    p = load_problem(text)
    assert p.manipulator.Mm == 0.5 and p.actuator.delay_s == 0.004


def test_cli_calibrate_writes_reports(tmp_path):
    prob = tmp_path / "y.toml"
    prob.write_text(Path(load_problem("y").source).read_text(encoding="utf-8"))
    out = subprocess.run([sys.executable, "-m", "compdesign", "calibrate", "--problem", str(prob), "--starts", "1",
                          "--out", str(tmp_path), "--write"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    data = json.loads((tmp_path / "calibration-y.json").read_text())
    assert data["passed"] and set(data["cases"]) == {"A", "B", "C", "D"}
    assert "| A | yes | PM |" in (tmp_path / "calibration-y.md").read_text()
    load_problem(prob)  # still a valid problem after --write


def test_cli_calibrate_needs_a_calibration_table(tmp_path):
    out = subprocess.run([sys.executable, "-m", "compdesign", "calibrate", "--axis", "phi", "--out", str(tmp_path)],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "no [calibration] table" in out.stderr
    assert list(tmp_path.iterdir()) == []
