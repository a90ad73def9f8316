"""Problem files: schema, validation at load time, overrides, location."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest

from compdesign import ProblemError, load_problem
from compdesign.model.problem import from_dict

REPO = Path(__file__).resolve().parents[1]


def test_phi_matches_table_2_1(phi):
    h, m = phi.human, phi.manipulator
    assert (h.Ma, h.ba, h.ka, h.bf, h.kf) == (3.25, 93.0, 4.3, 9.8, 46.0)
    assert (m.Mm, m.bm) == (1.85, 1.0)
    assert (phi.Ze, phi.Kp, phi.Ki, phi.T) == (100.0, 5.0, 25.0, 0.001)
    assert phi.reference("open").zeros == (1.4, 3.46)
    assert phi.reference("closed").gain == 6.75


def test_problem_is_frozen_and_hash_is_stable(phi):
    with pytest.raises(dataclasses.FrozenInstanceError):
        phi.Ze = 1.0  # type: ignore[misc]
    assert phi.hash == load_problem("phi").hash
    assert phi.with_overrides(["human.kf=47"]).hash != phi.hash


def _raw(phi):
    return phi.to_dict()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["human"].update(kq=1.0), "human.kq: unknown key"),
        (lambda d: d.update(bogus={}), "[bogus]: unknown table"),
        (lambda d: d["human"].update(Ma=-1.0), "human.Ma: must be a positive"),
        (lambda d: d["manipulator"].update(bm=0.0), "manipulator.bm: must be a positive"),
        (lambda d: d["sampling"].update(T=0), "sampling.T: must be a positive"),
        (lambda d: d["human"].pop("kf"), "human.kf: missing"),
        (lambda d: d["human"].update(kf="stiff"), "human.kf: must be a positive"),
        (lambda d: d["reference"]["open"].update(zeros=[1.0]), "equal counts"),
        (lambda d: d["reference"]["open"].update(poles=[1.0, -2.0]), "reference.open.poles"),
        (lambda d: d["reference"].update(sideways={"gain": 1, "zeros": [], "poles": []}), "unknown architecture"),
        (lambda d: d["analysis"].update(discretization="euler"), "analysis.discretization"),
    ],
)
def test_validation_names_file_key_and_reason(phi, mutate, message):
    raw = _raw(phi)
    mutate(raw)
    with pytest.raises(ProblemError) as err:
        from_dict(raw, "some/file.toml")
    text = str(err.value)
    assert text.startswith("some/file.toml: ")
    assert message in text


def test_malformed_toml_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[human\nMa = 3")
    with pytest.raises(ProblemError, match=r"bad.toml: malformed TOML"):
        load_problem(bad)


def test_override_is_validated_and_named(phi):
    assert phi.with_overrides(["human.kf=120"]).human.kf == 120.0
    with pytest.raises(ProblemError, match=r"^--set human.kf=-3: human.kf: must be a positive"):
        phi.with_overrides(["human.kf=-3"])
    with pytest.raises(ProblemError, match=r"^--set humankf: expected TABLE.KEY=VALUE"):
        phi.with_overrides(["humankf"])


def test_unknown_axis_lists_known_axes():
    with pytest.raises(ProblemError, match=r"--axis nope: unknown axis \(known: .*phi"):
        load_problem("nope")


def test_axis_resolves_from_any_directory(tmp_path):
    code = "import compdesign; print(compdesign.load_problem('phi').Ze)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "100.0"
