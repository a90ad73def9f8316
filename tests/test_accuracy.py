"""DC accuracy (the rendered static stiffness), the band's sensitivity to model error, trade-off curves."""

import json

import numpy as np
import pytest
from helpers import DESIGNS, run

from compdesign import load_problem
from compdesign.analysis.accuracy import band_sensitivity, perturbable, stiffness_error_pct
from compdesign.optimize import design
from compdesign.optimize.tradeoff import parse_vary, tradeoff


def test_stiffness_error_from_dc():
    assert stiffness_error_pct(0.0) == 0.0
    assert stiffness_error_pct(-20 * np.log10(2)) == pytest.approx(-50.0)
    assert stiffness_error_pct(-2.98) == pytest.approx(-29.0, abs=0.1)


def test_sensitivity_finds_the_knife_edge(phi):
    """The pinned open design spends the corridor at DC: a 1 % force-gain error loses the band."""
    s = band_sensitivity(phi, "open", DESIGNS["open"])
    assert set(s["bands_hz"]) == set(perturbable(phi, "open")) and "force_control.Kp" not in s["bands_hz"]
    assert s["worst_band_hz"] == min(min(v.values()) for v in s["bands_hz"].values())
    assert s["worst_ratio"] < 0.5 and s["band_hz"] > 10
    closed = band_sensitivity(phi, "closed", DESIGNS["closed"])
    assert "force_control.Ki" in closed["bands_hz"]


@pytest.mark.slow
def test_dc_limit_holds_and_costs_band(phi):
    free = design(phi, "open")
    limited = design(phi, "open", max_dc_error_db=1.0)
    assert limited.verified and limited.verification["checks"]["dc_error"]
    assert abs(limited.verification["dc_db"]) <= 1.0 + 1e-9 < abs(free.verification["dc_db"])
    assert limited.band_hz < free.band_hz
    assert limited.to_dict()["constraints"]["max_dc_error_db"] == 1.0


def test_dc_limit_and_guard_from_the_design_table(tmp_path):
    from compdesign.model.problem import resolve

    text = resolve("phi").read_text()
    path = tmp_path / "p.toml"
    path.write_text(text.replace("\n[design]", "\n[design]\nmax_dc_error_db = 1.5\ncorridor_guard_db = 0.1\n#", 1))
    p = load_problem(path)
    from compdesign.optimize.spec import DesignSpec

    spec = DesignSpec.from_problem(p, "open")
    assert spec.max_dc_error_db == 1.5 and spec.band_guard_db == 0.1
    assert load_problem("phi").hash != p.hash
    assert "max_dc_error_db" not in load_problem("phi").to_dict()["design"]  # absent keys leave the echo alone


@pytest.mark.parametrize(
    "args, message",
    [
        (("--max-dc-error-db", "-1"), "--max-dc-error-db -1.0: must be a positive number"),
        (("--corridor-guard-db", "5"), "--corridor-guard-db 5.0: must be non-negative and below analysis.band_db"),
    ],
)
def test_cli_accuracy_bad_input(tmp_path, args, message):
    out = run("design", "--axis", "phi", "--arch", "open", "--out", str(tmp_path), *args)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr


def test_evaluate_reports_the_stiffness_error():
    out = run("evaluate", "--axis", "phi", "--arch", "closed", "--compensator", "reference", "--json")
    assert out.returncode == 0, out.stderr
    t = json.loads(out.stdout)["transparency"]
    assert t["static_stiffness_error_pct"] == pytest.approx(float(stiffness_error_pct(t["dc_db"])))
    text = run("evaluate", "--axis", "phi", "--arch", "closed", "--compensator", "reference").stdout
    assert "static stiffness" in text


def test_parse_vary():
    key, values = parse_vary("design.min_pm_deg=30:70:9", robust=False)
    assert key == "design.min_pm_deg" and values[0] == 30 and values[-1] == 70 and len(values) == 9
    with pytest.raises(Exception, match="needs --robust"):
        parse_vary("coverage=0.5:1:6", robust=False)
    with pytest.raises(Exception, match="cannot be varied"):
        parse_vary("human.kf=1:2:3", robust=False)


def test_tradeoff_curve_is_verified_and_monotone(phi):
    curve = tradeoff(phi, "open", "design.max_gain_db", [10.0, 20.0])
    a, b = curve.points
    assert a.verified and b.verified and a.peak_gain_db <= 10 + 1e-9
    assert b.band_hz >= a.band_hz  # a looser peak-gain limit never costs band
    assert curve.to_dict()["points"][1]["value"] == 20.0


def test_cli_tradeoff_writes_table_json_png(tmp_path):
    out = run(
        "tradeoff", "--axis", "phi", "--arch", "open", "--vary", "design.max_gain_db=14:20:2", "--out", str(tmp_path)
    )
    assert out.returncode == 0, out.stderr
    assert "design.max_gain_db" in out.stdout
    data = json.loads((tmp_path / "phi-open-tradeoff-max_gain_db.json").read_text())
    assert [p["value"] for p in data["points"]] == [14.0, 20.0]
    assert (tmp_path / "phi-open-tradeoff-max_gain_db.png").stat().st_size > 1000
    bad = run(
        "tradeoff", "--axis", "phi", "--arch", "open", "--vary", "design.min_pm_deg=30:70", "--out", str(tmp_path)
    )
    assert bad.returncode == 2 and "expected KEY=LOW:HIGH:N" in bad.stderr
