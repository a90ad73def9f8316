"""The command line: outputs, exit codes, one-line errors, nothing written on failure."""

import json

import pytest
from helpers import run


def test_reproduce_table_and_json():
    out = run("reproduce")
    assert out.returncode == 0, out.stderr
    assert "C_h2" in out.stdout and "NO" not in out.stdout
    data = json.loads(run("reproduce", "--json").stdout)
    assert [c["case"] for c in data["cases"]] == ["A", "B", "C", "D"]


def test_evaluate_json_is_strict(tmp_path):
    out = run("evaluate", "--axis", "phi", "--arch", "closed", "--compensator", "reference", "--json", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "Infinity" not in out.stdout and "NaN" not in out.stdout
    data = json.loads(out.stdout)
    assert data["compensator"]["gain"] == 6.75
    assert data["loops"]["discrete"]["gm_db"] == pytest.approx(42.67, abs=0.01)
    assert data["loops"]["continuous"]["gm_db"] is None


def test_evaluate_explicit_compensator_and_set():
    out = run(
        "evaluate",
        "--arch",
        "open",
        "--gain",
        "5.9",
        "--zeros",
        "1.4,3.46",
        "--poles",
        "0.95,32",
        "--set",
        "human.kf=46",
        "--json",
    )
    assert json.loads(out.stdout)["loops"]["continuous"]["pm_deg"] == pytest.approx(84.82, abs=0.01)


@pytest.mark.parametrize(
    "args, message",
    [
        (("evaluate", "--axis", "nope", "--arch", "open"), "--axis nope: unknown axis"),
        (("evaluate", "--arch", "open", "--set", "human.kf=-1"), "--set human.kf=-1: human.kf: must be a positive"),
        (("evaluate", "--arch", "open", "--set", "human.kq=1"), "human.kq: unknown key"),
        (("evaluate", "--arch", "open", "--set", "nonsense"), "--set nonsense: expected TABLE.KEY=VALUE"),
        (("evaluate", "--arch", "open", "--gain", "1", "--zeros", "1,2", "--poles", "3"), "equal counts"),
        (("evaluate", "--arch", "open", "--zeros", "1,x"), "--zeros expects comma-separated numbers"),
        (("evaluate", "--arch", "sideways"), "invalid choice"),
        (("evaluate", "--problem", "missing.toml", "--arch", "open"), "missing.toml: problem file not found"),
        (
            ("evaluate", "--arch", "closed", "--set", "force_control.Kp=0", "--set", "force_control.Ki=0"),
            "no force loop",
        ),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, args, message):
    out = run(*args, cwd=tmp_path)
    assert out.returncode == 2
    assert message in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []


def test_malformed_problem_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[human]\nMa = = 3\n")
    out = run("evaluate", "--problem", str(bad), "--arch", "open")
    assert out.returncode == 2 and "bad.toml: malformed TOML" in out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_help_explains():
    out = run("evaluate", "--help")
    assert out.returncode == 0
    for word in ("--compensator", "--set", "rad/s", "--json"):
        assert word in out.stdout
