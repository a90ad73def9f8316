"""Coefficient export: SOS against the Tustin oracle, float32 realisation, C header under gcc, refusals."""

import json
import shutil
import subprocess

import numpy as np
import pytest
import scipy.signal as sig
from helpers import run
from hypothesis import given, settings
from hypothesis import strategies as st

from compdesign import CompdesignError, Compensator, InfeasibleError, load_problem
from compdesign._util import to_json
from compdesign.analysis.loops import HapticLoop
from compdesign.export import coefficients as co
from compdesign.export.formats import export_result, realise
from compdesign.model.compensator import discrete_response, discretize
from compdesign.optimize.result import finalize, result_hash
from compdesign.optimize.spec import DesignSpec
from compdesign.optimize.stored import read_design

T = 1e-3
#: the whole unit circle, ω·T in [0, 2π), Nyquist included
OMEGA = np.linspace(0.0, 2 * np.pi / T, 8192, endpoint=False)


def copy_result(results, arch, tmp_path, edit=None):
    """A copy of a result in its own folder, optionally edited in place by ``edit(data)``."""
    data = json.loads(results[arch].read_text())
    if edit:
        edit(data)
        if "result_hash" in data:  # re-hashed, as a careful forger would: the checks behind the hash are tested
            data["result_hash"] = result_hash(data)
    path = tmp_path / f"phi-{arch}.json"
    path.write_text(json.dumps(data))
    return path


def tustin_oracle(phi, arch, comp, omega=OMEGA):
    """The design's discrete compensator on the unit circle: C(jΩ), Ω = (2/T)·tan(ωT/2)."""
    return HapticLoop.from_problem(phi, arch, "discrete").compensator_response(omega[None], *comp.arrays())[0]


def sos_response(sos, omega=OMEGA):
    return sig.sosfreqz(np.asarray(sos), worN=omega * T)[1]


# --------------------------------------------------------------------------- SOS against the Tustin oracle
@pytest.mark.parametrize("stages", ["biquad", "first-order"])
@pytest.mark.parametrize("arch", ["open", "closed"])
def test_sos_is_the_tustin_compensator_on_the_whole_unit_circle(phi, results, arch, stages):
    export = realise(read_design(json.loads(results[arch].read_text()), "r"), "tustin", stages)
    ref = tustin_oracle(phi, arch, export.design.compensator)
    assert np.max(np.abs(sos_response(export.sos) / ref - 1)) < 1e-9
    rows = export.sos
    assert np.all(rows[:, 3] == 1.0)
    if stages == "first-order":
        assert len(rows) == export.design.compensator.sections and np.all(rows[:, [2, 5]] == 0)


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_sos_of_the_seed_compensators(phi, arch):
    comp = phi.reference(arch)
    zeros, poles, k = co.discrete_zpk(comp, T, "tustin")
    for sos in (co.to_sos(zeros, poles, k), co.first_order_sos(zeros, poles, k)):
        assert np.max(np.abs(sos_response(sos) / tustin_oracle(phi, arch, comp) - 1)) < 1e-9


roots = st.floats(5.0, 2000.0)


@settings(max_examples=60, deadline=None)
@given(gain=st.floats(0.01, 100.0), sections=st.lists(st.tuples(roots, roots), min_size=1, max_size=4))
def test_sos_matches_tustin_for_any_compensator_in_the_box(phi, gain, sections):
    """Biquads hold 1e-9 for roots ≥ 5 rad/s at T = 1 ms: below, the direct-form coefficients of
    two poles near z = 1 fix (1 − r)² only to eps/(1 − r)² (see the first-order test)."""
    comp = Compensator(gain, [z for z, _ in sections], [p for _, p in sections])
    zeros, poles, k = co.discrete_zpk(comp, T, "tustin")
    ref = tustin_oracle(phi, "open", comp)
    for sos in (co.to_sos(zeros, poles, k), co.first_order_sos(zeros, poles, k)):
        assert np.max(np.abs(sos_response(sos) / ref - 1)) < 1e-9


@settings(max_examples=60, deadline=None)
@given(
    gain=st.floats(0.01, 100.0),
    sections=st.lists(st.tuples(st.floats(0.1, 2000.0), st.floats(0.1, 2000.0)), min_size=1, max_size=4),
)
def test_first_order_stages_match_tustin_down_to_the_lowest_root(phi, gain, sections):
    comp = Compensator(gain, [z for z, _ in sections], [p for _, p in sections])
    sos = co.first_order_sos(*co.discrete_zpk(comp, T, "tustin"))
    assert np.max(np.abs(sos_response(sos) / tustin_oracle(phi, "open", comp) - 1)) < 1e-9


def test_equivalent_compensator_inverts_both_discretisations(phi):
    comp = phi.reference("open")
    back = co.equivalent_compensator(*co.discrete_zpk(comp, T, "tustin"), T)
    np.testing.assert_allclose([back.gain, *back.zeros, *back.poles], [comp.gain, *comp.zeros, *comp.poles], rtol=1e-12)
    zeros, poles, k = co.discrete_zpk(comp, T, "matched")
    np.testing.assert_allclose(zeros, np.exp(-np.array(comp.zeros) * T))
    matched = co.equivalent_compensator(zeros, poles, k, T)
    # the equivalent's Tustin image is the matched C(z), whose DC gain is C(0)
    assert tustin_oracle(phi, "open", matched, np.array([0.0]))[0].real == pytest.approx(
        comp.gain * np.prod(np.array(comp.zeros) / comp.poles), rel=1e-12
    )
    z = np.exp(1j * OMEGA * T)
    direct = k * np.prod([(z - a) / (z - b) for a, b in zip(zeros, poles)], axis=0)
    assert np.max(np.abs(tustin_oracle(phi, "open", matched) / direct - 1)) < 1e-9


def test_round_float32_keeps_double_real_roots_real(rng):
    r = rng.uniform(-0.999, 0.999, 2000)
    sos = np.column_stack([np.ones_like(r), -2 * r, r * r, np.ones_like(r), -2 * r, r * r])
    directed = co.round_float32(sos)
    assert np.all(directed.astype(np.float32) == directed)
    assert np.all(directed[:, 4] ** 2 - 4 * directed[:, 5] >= 0)
    assert np.all(directed[:, 1] ** 2 - 4 * directed[:, 0] * directed[:, 2] >= 0)
    nearest = sos.astype(np.float32).astype(float)
    assert np.mean(nearest[:, 4] ** 2 - 4 * nearest[:, 5] < 0) > 0.2  # why: nearest rounding splits them into pairs


def test_first_order_stages_hold_a_low_frequency_lag_in_float32(phi):
    """The thesis's open compensator has a pole at 0.95 rad/s: as one float32 biquad its DC gain moves by
    about 3 %, as first-order stages by about 4e-5."""
    comp = phi.reference("open")
    zpk = co.discrete_zpk(comp, T, "tustin")
    dc = comp.gain * np.prod(np.array(comp.zeros) / comp.poles)
    errors = {}
    for name, sos in (("biquad", co.to_sos(*zpk)), ("first-order", co.first_order_sos(*zpk))):
        z, p, k, labels = co.sos_zpk(co.round_float32(sos))
        eq = co.equivalent_compensator(z, p, k, T, labels)
        errors[name] = abs(eq.gain * np.prod(np.array(eq.zeros) / eq.poles) / dc - 1)
    assert errors["first-order"] < 1e-4 < 1e-2 < errors["biquad"]


# --------------------------------------------------------------------------- files
@pytest.fixture(scope="module")
def exported(results, tmp_path_factory):
    """Every format of both designs: arch → {format: path}."""
    out = tmp_path_factory.mktemp("coeffs")
    files = {}
    for arch, path in results.items():
        paths = export_result(path, ["json", "csv", "c"], out)
        files[arch] = dict(zip(["json", "csv", "c"], paths))
    return files


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_json_round_trip_is_the_designs_discrete_compensator(results, exported, arch):
    data = json.loads(exported[arch]["json"].read_text())
    assert exported[arch]["json"].name == f"phi-{arch}.coeffs.json"
    assert data["schema_version"] == 1 and data["method"] == "tustin" and data["sample_period_s"] == T
    comp = Compensator(**data["continuous"])
    assert comp == Compensator(**json.loads(results[arch].read_text())["compensator"])
    b0, b1, a1 = discretize(np.array([comp.zeros]), np.array([comp.poles]), T)
    ref = discrete_response(np.exp(1j * OMEGA * T)[None], np.array([comp.gain]), b0, b1, a1)[0]
    assert np.max(np.abs(sos_response(data["sos"]) / ref - 1)) < 1e-9
    # CMSIS: {b0, b1, b2, -a1, -a2} per stage, float32 values within one float32 ulp of the sos
    cmsis = np.array(data["cmsis_df2t_f32"])
    assert len(cmsis) == 5 * data["num_stages"] == 5 * len(data["sos"])
    assert np.all(cmsis.astype(np.float32) == cmsis)
    np.testing.assert_allclose(co.from_cmsis_df2t(cmsis), data["sos"], rtol=2**-23, atol=0)
    csv = np.loadtxt(exported[arch]["csv"], delimiter=",", skiprows=1, ndmin=2)
    assert exported[arch]["csv"].read_text().splitlines()[0] == "b0,b1,b2,a0,a1,a2"
    np.testing.assert_array_equal(csv, data["sos"])
    ver = data["verification"]
    assert ver["float64"]["passed"] and ver["float32"]["passed"]
    for key, tol in (("band_hz", 1e-3), ("gm_db", 1e-3), ("pm_deg", 1e-2), ("peak_gain_db", 1e-4)):
        assert ver["float32"][key] == pytest.approx(ver["float64"][key], abs=tol)
    prov = data["provenance"]
    assert prov["problem_hash"] == json.loads(results[arch].read_text())["problem"]["hash"]
    assert len(prov["result_hash"]) == 64 and prov["compdesign"]


def test_pi_force_controller_is_exported_for_closed_only(phi, exported):
    assert json.loads(exported["open"]["json"].read_text())["force_controller"] is None
    pi = json.loads(exported["closed"]["json"].read_text())["force_controller"]
    kp, ki = phi.Kp, phi.Ki
    assert pi["sos"] == [[kp + ki * T / 2, ki * T / 2 - kp, 0.0, 1.0, -1.0, 0.0]]
    assert pi["cmsis_df2t_f32"][3:] == [1.0, 0.0]
    z = np.exp(1j * OMEGA[1:64] * T)
    np.testing.assert_allclose(sos_response(pi["sos"], OMEGA[1:64]), kp + ki * T / 2 * (z + 1) / (z - 1), rtol=1e-12)
    header = exported["closed"]["c"].read_text()
    assert "COMPDESIGN_PI_KP" in header and "COMPDESIGN_PI_COEFFS[5*COMPDESIGN_PI_NUM_STAGES]" in header


def test_export_is_deterministic(results, exported, tmp_path):
    again = export_result(results["closed"], ["json", "c", "csv"], tmp_path)
    for path in again:
        assert path.read_bytes() == (exported["closed"]["json"].parent / path.name).read_bytes()


def test_header_prefix_and_layout(results, tmp_path):
    (path,) = export_result(results["open"], ["c"], tmp_path, prefix="PHI_OPEN")
    text = path.read_text()
    assert path.name == "phi-open.h"
    for line in (
        "#ifndef PHI_OPEN_COEFFS_H",
        "#define PHI_OPEN_NUM_STAGES 2",
        "static const float PHI_OPEN_COEFFS[5*PHI_OPEN_NUM_STAGES] = {",
        "#define PHI_OPEN_SAMPLE_PERIOD_S",
        "#define PHI_OPEN_ENVIRONMENT_GAIN 100.0f",
    ):
        assert line in text
    assert "PI_KP" not in text and "float32: band" in text and text.isascii()


C_RUNNER = r"""
#include <stdio.h>
#include "HEADER"

#define N 600

/* arm_biquad_cascade_df2T_f32, stage by stage in CMSIS-DSP's order of operations */
static void df2t(const float *coeffs, int stages, float *state, const float *x, float *y, int n)
{
    for (int i = 0; i < n; i++) {
        float in = x[i];
        for (int s = 0; s < stages; s++) {
            const float *c = coeffs + 5 * s;
            float *d = state + 2 * s;
            float out = c[0] * in + d[0];
            d[0] = c[1] * in + d[1];
            d[0] += c[3] * out;
            d[1] = c[2] * in;
            d[1] += c[4] * out;
            in = out;
        }
        y[i] = in;
    }
}

static void run(const char *name, const float *coeffs, int stages, float *state)
{
    static float impulse[N], step[N], y[N];
    for (int i = 0; i < N; i++) {
        impulse[i] = i == 0 ? 1.0f : 0.0f;
        step[i] = 1.0f;
    }
    printf("%s_coeffs", name);
    for (int i = 0; i < 5 * stages; i++)
        printf(" %a", coeffs[i]);
    const float *inputs[2] = {impulse, step};
    const char *labels[2] = {"impulse", "step"};
    for (int k = 0; k < 2; k++) {
        for (int i = 0; i < 2 * stages; i++)
            state[i] = 0.0f;
        df2t(coeffs, stages, state, inputs[k], y, N);
        printf("\n%s_%s", name, labels[k]);
        for (int i = 0; i < N; i++)
            printf(" %.9e", y[i]);
    }
    printf("\n");
}

int main(void)
{
    float state[2 * COMPDESIGN_NUM_STAGES];
    run("c", COMPDESIGN_COEFFS, COMPDESIGN_NUM_STAGES, state);
#ifdef COMPDESIGN_PI_NUM_STAGES
    float pi_state[2 * COMPDESIGN_PI_NUM_STAGES];
    run("pi", COMPDESIGN_PI_COEFFS, COMPDESIGN_PI_NUM_STAGES, pi_state);
#endif
    return 0;
}
"""


@pytest.mark.parametrize("stages", ["biquad", "first-order"])
@pytest.mark.parametrize("arch", ["open", "closed"])
def test_header_compiles_and_runs_like_sosfilt(results, tmp_path, arch, stages):
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("no C compiler: gcc is not on PATH")
    header, coeffs = export_result(results[arch], ["c", "json"], tmp_path, stages=stages)
    data = json.loads(coeffs.read_text())
    (tmp_path / "runner.c").write_text(C_RUNNER.replace("HEADER", header.name))
    # the header alone, under every warning gcc has for C99
    (tmp_path / "only.c").write_text(f'#include "{header.name}"\nint main(void) {{ return 0; }}\n')
    strict = ["-Wextra", "-Wpedantic", "-Wconversion", "-Wdouble-promotion"]
    for source, flags in (("runner.c", []), ("only.c", strict)):
        build = subprocess.run(
            [gcc, "-std=c99", "-Wall", "-Werror", *flags, source, "-o", source[:-2]],
            cwd=tmp_path,
            capture_output=True,
            text=True,
        )
        assert build.returncode == 0, build.stderr
    out = subprocess.run(["./runner"], cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    lines = dict(line.split(" ", 1) for line in out.strip().splitlines())
    signals = [("c", data["sos"], data["cmsis_df2t_f32"])]
    if arch == "closed":
        signals.append(("pi", data["force_controller"]["sos"], data["force_controller"]["cmsis_df2t_f32"]))
    for name, sos, cmsis in signals:
        # the compiled constants are the JSON's float32 values, bit for bit
        assert [float.fromhex(v) for v in lines[f"{name}_coeffs"].split()] == cmsis
        for label, x in (("impulse", np.eye(1, 600)[0]), ("step", np.ones(600))):
            y_c = np.array(lines[f"{name}_{label}"].split(), float)
            y_ref = sig.sosfilt(np.array(sos), x)
            scale = np.max(np.abs(y_ref))
            # float32 arithmetic alone, against the float32 coefficients in float64 (measured ≤ 2e-6)
            np.testing.assert_allclose(y_c, sig.sosfilt(co.from_cmsis_df2t(cmsis), x), rtol=0, atol=1e-5 * scale)
            # and the float32 rounding of the coefficients too (measured ≤ 4e-6, and 1.1e-5 for the PI
            # ramp: its Ki·T = b0 + b1 is the difference of two numbers 200 times larger)
            np.testing.assert_allclose(y_c, y_ref, rtol=0, atol=3e-5 * scale)


# --------------------------------------------------------------------------- refusals and bad input
def test_destabilising_gain_is_an_edit_and_exits_2(results, tmp_path):
    """×100 on the gain of a result, even re-hashed: the compensator no longer gives the claimed figures."""

    def destabilise(data):
        data["compensator"]["gain"] *= 100  # GM ≈ 34 dB, so ×100 (40 dB) is past it

    path = copy_result(results, "closed", tmp_path, destabilise)
    out = run("export", str(path), "--format", "json,csv,c")
    assert out.returncode == 2, out.stderr
    assert "the result claims" in out.stderr and "(edited result?)" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-closed.json"]


def test_unverified_result_is_refused_and_nothing_written(phi, tmp_path):
    """A true result whose design fails verification (the reference compensator ×100: unstable) exits 3."""
    ref = phi.reference("closed")
    comp = Compensator(ref.gain * 100, ref.zeros, ref.poles)
    spec = DesignSpec.from_problem(phi, "closed")
    result = finalize(phi, "phi", spec, "auto", spec.theta(comp), {}, {})
    assert not result.verified
    path = tmp_path / "phi-closed.json"
    path.write_text(to_json(result.to_dict()))
    out = run("export", str(path), "--format", "json,csv,c")
    assert out.returncode == 3, out.stderr
    assert "refused, no coefficient file written" in out.stderr and "|GM| 2.67" in out.stderr
    assert "float64" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-closed.json"]


#: the z model this design was made on (the calibration to cases A and C only), pinned so that the
#: test does not follow later fits of problems/z.toml
Z_AS_DESIGNED = [
    "human.Ma=3.25",
    "human.ba=93.0",
    "human.ka=4.3",
    "human.bf=9.8",
    "human.kf=46.0",
    "manipulator.Mm=2.87958",
    "manipulator.bm=0.1",
    "actuator.bandwidth_hz=21.2683",
    "actuator.delay_s=1.5235458226078768e-11",
    "actuator.force_gain=1.22062",
    "force_control.Kp=2.33678",
]


def test_float32_biquad_that_loses_the_band_is_refused(tmp_path):
    """A z-axis open design (`compdesign design --axis z --arch open`, seed 0, on the z model pinned below)
    has a double zero at 5.35 rad/s and sits 0.015 dB inside the -3 dB corridor at DC: as one float32
    biquad the zeros split to 4.95 and 5.75 rad/s, the DC transparency leaves the corridor and the band
    drops from 7.04 Hz to 0 while every margin holds. First-order stages keep it."""
    z_axis = load_problem("z", Z_AS_DESIGNED)
    comp = Compensator(
        9.999884871857132, (5.350320801330681, 5.350320801330681), (22.197079075785684, 22.197079075785684)
    )
    spec = DesignSpec.from_problem(z_axis, "open")
    result = finalize(z_axis, "z", spec, "auto", spec.theta(comp), {}, {})
    assert result.verified and result.band_hz > 7.0
    path = tmp_path / "z-open.json"
    path.write_text(to_json(result.to_dict()))
    with pytest.raises(
        InfeasibleError,
        match=r"float32 realisation \(tustin, biquad stages\) fails on the exact "
        r"discrete loop: no band",
    ):
        export_result(path, ["json", "c"], stages="biquad")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["z-open.json"]
    (written,) = export_result(path, ["json"])
    ver = json.loads(written.read_text())["verification"]
    assert ver["float32"]["band_loss_rel"] < 1e-5 and ver["float32"]["passed"]


def test_matched_realisation_is_verified_as_exported(results, tmp_path):
    """Matched pole-zero keeps the DC gain but lifts the peak |C| above the design's 20 dB: refused."""
    path = copy_result(results, "closed", tmp_path)
    with pytest.raises(InfeasibleError, match=r"float64 discrete compensator \(matched\).*peak \|C\| 20\.00"):
        export_result(path, ["json"], method="matched")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-closed.json"]


def _set(keys, value):
    def edit(data):
        node = data
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value

    return edit


def _drop(*keys):
    def edit(data):
        node = data
        for key in keys[:-1]:
            node = node[key]
        del node[keys[-1]]

    return edit


@pytest.mark.parametrize(
    "edit, message",
    [
        (_drop("compensator"), "compensator: missing"),
        (_drop("problem", "hash"), "problem.hash: missing"),
        (_set(["schema_version"], 7), "schema_version 7: unknown"),
        (_set(["problem", "echo", "human", "kf"], 120.0), "problem.echo: does not match problem.hash"),
        (_set(["spec", "min_gm_db"], "ten"), "spec.min_gm_db: must be a finite number"),
        (_set(["spec", "colour"], "red"), "spec.colour: unknown key"),
        (_set(["constraints", "min_pm_deg"], 30.0), "constraints.min_pm_deg = 30.0 disagrees with spec.min_pm_deg"),
        (_set(["compensator", "zeros"], [1.0]), "equal counts"),
        (_set(["compensator", "gain"], -1.0), "compensator.gain: must be a positive"),
        (_set(["axis"], "../up"), "axis: must be a problem name"),
        (_set(["arch"], "closed"), "spec.arch: must be the result's arch 'closed'"),
    ],
)
def test_malformed_result_exits_2(results, tmp_path, edit, message):
    path = copy_result(results, "open", tmp_path, edit)
    with pytest.raises(CompdesignError, match=message) as err:
        export_result(path, ["json", "c"])
    assert err.value.exit_code == 2 and not isinstance(err.value, InfeasibleError)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-open.json"]


@pytest.mark.parametrize(
    "args, message",
    [
        (("--format", "xml"), "argument --format: unknown format 'xml'"),
        (("--format", "c", "--prefix", "phi"), "--prefix phi: must be an upper-case C identifier"),
        (("--format", "c", "--prefix", "_PHI"), "--prefix _PHI: must be"),
        (("--format", "c", "--method", "euler"), "argument --method: invalid choice: 'euler'"),
    ],
)
def test_bad_flags_exit_2(results, tmp_path, args, message):
    path = copy_result(results, "open", tmp_path)
    out = run("export", str(path), *args)
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-open.json"]


def test_unknown_method_or_layout_exits_2(results, tmp_path):
    path = copy_result(results, "open", tmp_path)
    for kwargs, message in (
        ({"method": "euler"}, "--method euler: unknown method"),
        ({"stages": "triple"}, "--stages triple: unknown stage layout"),
    ):
        with pytest.raises(CompdesignError, match=message) as err:
            export_result(path, ["json"], **kwargs)
        assert err.value.exit_code == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-open.json"]


def test_not_a_result_file_exits_2(tmp_path):
    bad = tmp_path / "phi-open.json"
    bad.write_text("{not json")
    out = run("export", str(bad), "--format", "json")
    assert out.returncode == 2 and "not a JSON result file" in out.stderr
    out = run("export", str(tmp_path / "missing.json"), "--format", "json")
    assert out.returncode == 2 and "missing.json: file not found" in out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-open.json"]


def test_echo_of_an_older_compdesign_is_recognised_by_its_own_hash(results, tmp_path):
    """A result whose echo lacks a table that this compdesign fills in with defaults (as [analysis]
    here) was not edited: its echo still hashes to the stored hash, though the rebuilt Problem's differs."""
    import hashlib

    def older(data):
        echo = data["problem"]["echo"]
        del echo["analysis"]
        data["problem"]["hash"] = hashlib.sha256(
            json.dumps(echo, sort_keys=True, separators=(",", ":")).encode()
        ).hexdigest()

    path = copy_result(results, "open", tmp_path, older)
    assert [p.name for p in export_result(path, ["json"])] == ["phi-open.coeffs.json"]


# --------------------------------------------------------------------------- CLI
def test_cli_export_defaults_to_the_results_folder(results, tmp_path):
    path = copy_result(results, "closed", tmp_path)
    out = run("export", str(path), "--format", "c,json")
    assert out.returncode == 0, out.stderr
    assert "float64" in out.stdout and "float32" in out.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-closed.coeffs.json", "phi-closed.h", "phi-closed.json"]


def test_design_and_export_in_one_go(tmp_path):
    out = run("design", "--axis", "phi", "--arch", "open", "--out", str(tmp_path), "--no-plot", "--export", "json,c")
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phi-open.coeffs.json", "phi-open.h", "phi-open.json"]
    out = run("design", "--axis", "phi", "--arch", "open", "--out", "-", "--export", "c", cwd=tmp_path)
    assert out.returncode == 2 and "--export needs --out DIR" in out.stderr
