"""Robust (multi-human) design: constraints on every scenario, verified on fresh humans."""

import json

import numpy as np
import pytest
from helpers import run

from compdesign.model.problem import SWEEPABLE
from compdesign.model.ranges import SampleSpace, load_ranges
from compdesign.optimize import design


def request(problem, scenarios, samples=1000, seed=0, objective="worst"):
    rng = load_ranges("thesis-neighbourhood", SWEEPABLE)
    draws = SampleSpace(rng.name, rng.parameters, "sobol", samples=scenarios - 1, seed=seed).table()
    nominal = {k: float(problem.data[k.split(".")[0]][k.split(".")[1]]) for k in draws}
    return {
        "scenarios": {k: np.concatenate([[nominal[k]], v]) for k, v in draws.items()},
        "population": SampleSpace(rng.name, rng.parameters, "sobol", samples=samples, seed=seed + 17).table(),
        "objective": objective,
        "range": rng.name,
    }


def test_robust_design_holds_every_scenario(phi):
    r = design(phi, "closed", robust=request(phi, 16))
    rob = r.robust
    assert r.verified and r.status == "optimal"
    assert rob["design_scenarios"]["samples"] == 16
    assert rob["design_scenarios"]["fraction_meeting_constraints"] == 1.0
    assert rob["fresh_sample"]["samples"] == 1000
    # the robust band is far wider, for most humans, than the nominal-optimal design gives them
    nominal = design(phi, "closed")
    from compdesign.optimize.robust import population_check

    pop = request(phi, 16)["population"]
    assert (
        rob["fresh_sample"]["band_p5_hz"]
        > 2 * population_check(phi, nominal.spec, nominal.compensator, pop)["band_p5_hz"]
    )
    assert r.to_dict()["robust"]["fresh_sample"]["worst"]["band_hz"] == rob["fresh_sample"]["band_min_hz"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_robust_requirement_on_phi_closed(phi, seed):
    """Issue 6: 64 scenarios; on 1000 unseen humans p5 band ≥ 5.7 Hz and ≥ 99 % meet GM/PM/stability."""
    r = design(phi, "closed", robust=request(phi, 64, seed=seed), seed=seed)
    fresh = r.robust["fresh_sample"]
    assert fresh["band_p5_hz"] >= 5.7
    assert fresh["fraction_meeting_constraints"] >= 0.99


@pytest.mark.parametrize(
    "args, message",
    [
        (("--robust", "nowhere"), "no range 'nowhere'"),
        (("--robust", "thesis-neighbourhood", "--scenarios", "1"), "--scenarios 1: need at least 2"),
        (("--robust", "thesis-neighbourhood", "--verify-samples", "10"), "at least 1000 humans"),
        (("--robust", "thesis-neighbourhood", "--robust-objective", "median"), "invalid choice"),
    ],
)
def test_cli_robust_bad_input(tmp_path, args, message):
    out = run("design", "--axis", "phi", "--arch", "closed", "--out", str(tmp_path), *args)
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []


def test_cli_robust_writes_its_own_result(tmp_path):
    out = run(
        "design",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--robust",
        "thesis-neighbourhood",
        "--scenarios",
        "8",
        "--out",
        str(tmp_path),
        "--no-plot",
    )
    assert out.returncode == 0, out.stderr
    assert "fresh sample of 1000 humans" in out.stdout
    data = json.loads((tmp_path / "phi-closed-robust-thesis-neighbourhood.json").read_text())
    assert data["solver"]["backend"] == "robust" and data["robust"]["objective"] == "worst"
