"""The virtual experiment against the exact discrete loop, float32 against float64, stability."""

from __future__ import annotations

import numpy as np
import pytest

from compdesign.analysis.loops import HapticLoop
from compdesign.analysis.transparency import transparency_response
from compdesign.lti import FrequencyResponse, StateSpaceBatch
from compdesign.measure import simulate as sim
from compdesign.measure.estimators import sine_phasor
from compdesign.model.compensator import Compensator
from compdesign.model.problem import load_problem


def _problem(extra=()):
    return load_problem("phi", list(extra))


def _phasors(run: sim.Simulation, f_hz: float, start_s: float) -> dict:
    return {k: sine_phasor(run.t_s, v[0], f_hz, start_s) for k, v in run.signals.items()}


def _exact_at_break(problem, arch: str, comp: Compensator, f_hz: float) -> dict:
    """Every logged signal per unit of the sine at B, from the exact discrete loop's responses."""
    loop = HapticLoop.from_problem(problem, arch, "discrete")
    w = np.array([[2 * np.pi * f_hz]])
    g, z, p = comp.arrays()
    _, big_l = loop.responses(w, g, z, p)
    pf, px = (r[0, 0] for r in loop.plant_response(w))
    c = loop.compensator_response(w, g, z, p)[0, 0]
    ze = loop.environment_response(w)[0, 0]  # Ze + Be·(1 − z⁻¹)/T
    if arch == "open":
        u = -ze * c
    else:
        cm = loop.force_controller_response(w)[0, 0]
        u = -cm * ze * c / (1 + cm * pf)
    # the arm position x_h: the exact ZOH plant (delay taps included) with the output row of state 2
    zz = np.exp(1j * w * problem.T)
    c_xh = np.zeros((1, 1, loop.plant.order))
    c_xh[0, 0, 2] = 1.0
    m = loop.plant.b.shape[2]  # [Γ0, Γ1] with a transport delay, else the ZOH input alone
    h = FrequencyResponse(StateSpaceBatch(loop.plant.a, loop.plant.b, c_xh, np.zeros((1, 1, m))))(zz)[0, 0, :, 0]
    xh = h[0] if m == 1 else (h[0] + h[1] / zz[0, 0]) * zz[0, 0] ** -int(loop.delay_samples[0])
    return {"x_m_m": -big_l[0, 0], "u_n": u, "f_h_n": pf * u, "f_d_n": ze, "x_h_m": xh * u, "inject": 1.0}


@pytest.mark.parametrize(
    "arch, extra",
    [
        ("open", []),
        ("closed", []),
        ("closed", ["actuator.delay_s=0.0013", "actuator.bandwidth_hz=80"]),
        ("open", ["environment.Be=0.4"]),
    ],
)
def test_sine_at_break_matches_exact_discrete_loop(arch, extra):
    """Started in its steady state, every logged signal is the exact discrete loop's response."""
    problem = _problem(extra)
    comp = problem.reference(arch)
    f_hz = 7.3
    ctl = sim.controller_from_compensator(problem, arch, comp, "float64")
    run = sim.simulate(problem, arch, ctl, sim.parse_excitation(f"sine:{f_hz}"), sim.Sensors.preset("off"), 5.0)
    got = _phasors(run, f_hz, 0.0)
    exact = _exact_at_break(problem, arch, comp, f_hz)
    d = got["inject"]
    for name, ref in exact.items():
        ratio = got[name] / d
        assert abs(ratio / ref - 1) < 1e-6, (name, ratio, ref)
    assert np.max(np.abs(run.signals["x_hv_m"])) == 0


def test_started_at_rest_the_slow_arm_mode_lingers():
    """From rest, the arm's slow mode (ka/ba on phi: 21 s) still moves x_m by ~1e-6 after 20 s: sines start
    in their steady state instead, and are exact from the first sample."""
    problem = _problem()
    comp = problem.reference("open")
    ctl = sim.controller_from_compensator(problem, "open", comp, "float64")
    exc = sim.parse_excitation("sine:3")
    exact = _exact_at_break(problem, "open", comp, 3.0)["x_m_m"]
    errors = {}
    for start in ("rest", "steady"):
        run = sim.simulate(problem, "open", ctl, exc, sim.Sensors.preset("off"), 30.0, start=start)
        got = _phasors(run, 3.0, 20.0)
        errors[start] = abs(got["x_m_m"] / got["inject"] / exact - 1)
    assert errors["steady"] < 1e-9 and 1e-7 < errors["rest"] < 1e-3, errors


def test_steady_start_is_periodic_with_sensor_delay_and_human_sine():
    problem = _problem(["actuator.delay_s=0.0021"])
    comp = problem.reference("closed")
    ctl = sim.controller_from_compensator(problem, "closed", comp, "float64")
    sensors = sim.Sensors(position_bits=0, force_noise_n=0.0, delay_samples=3)
    for text in ("sine:4", "human-sine:4"):
        run = sim.simulate(problem, "closed", ctl, sim.parse_excitation(text), sensors, 2.0)
        for name in ("x_m_m", "f_h_n", "u_n", "x_h_m"):
            x = run.signals[name][0]
            assert np.max(np.abs(x[:250] - x[-250:])) < 1e-9 * np.max(np.abs(x)), (text, name)


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_voluntary_sine_matches_impedance_model(arch):
    """human-sine: -F_h/x_m of the simulation is the exact sampled-data impedance of the model."""
    problem = _problem(["actuator.delay_s=0.0007", "environment.Be=0.3"])
    comp = problem.reference(arch)
    f_hz = 3.1
    ctl = sim.controller_from_compensator(problem, arch, comp, "float64")
    run = sim.simulate(problem, arch, ctl, sim.parse_excitation(f"human-sine:{f_hz}"), sim.Sensors.preset("off"), 5.0)
    got = _phasors(run, f_hz, 0.0)
    ze = HapticLoop.from_problem(problem, arch, "discrete").environment_response(np.array([[2 * np.pi * f_hz]]))[0, 0]
    zt = -got["f_h_n"] / got["x_m_m"] / ze
    ref = transparency_response(problem, arch, "discrete", "impedance", np.array([f_hz]), comp)[0]
    assert abs(zt / ref - 1) < 1e-6
    # and the voluntary motion itself is the exact sinusoid, resolved between samples by the generator
    assert abs(got["x_hv_m"] - (-0.005j)) < 1e-12


def test_float32_agrees_with_float64():
    """The float32 DF2T stages track float64 to float32 precision: the coefficient rounding (as exported)
    moves the signals by ~3e-6, the float32 arithmetic itself by ~1e-6 (x_m) and ~2.5e-7 (F_h, u)."""
    from dataclasses import replace

    problem = load_problem("phi")
    comp = problem.reference("closed")
    exc = sim.parse_excitation("human-noise")
    c32 = sim.controller_from_compensator(problem, "closed", comp, "float32")
    controllers = {
        "float32": c32,
        "float64": sim.controller_from_compensator(problem, "closed", comp, "float64"),
        "rounded64": replace(c32, precision="float64"),
    }  # float32 coefficients, float64 arithmetic
    runs = {
        k: sim.simulate(problem, "closed", c, exc, sim.Sensors.preset("off"), 10.0, 2, seed=3)
        for k, c in controllers.items()
    }

    def rel(a: str, b: str, name: str) -> float:
        x, y = runs[a].signals[name], runs[b].signals[name]
        return float(np.sqrt(np.mean((x - y) ** 2) / np.mean(y**2)))

    for name in ("x_m_m", "f_h_n", "u_n"):
        assert 0 < rel("float32", "float64", name) < 1e-5, name
        assert 0 < rel("float32", "rounded64", name) < 2e-6, name


def test_sensors_quantise_delay_and_add_noise():
    problem = load_problem("phi")
    ctl = sim.controller_from_compensator(problem, "open", None, "float64")
    exc = sim.parse_excitation("human-noise")
    sensors = sim.Sensors(position_bits=12, position_range_m=0.2, force_noise_n=0.05, delay_samples=3)
    run = sim.simulate(problem, "open", ctl, exc, sensors, 5.0, 1, seed=2)
    ideal = sim.simulate(problem, "open", ctl, exc, sim.Sensors(0, 0.2, 0.0, 3), 5.0, 1, seed=2)
    x = run.signals["x_m_m"][0]
    assert np.allclose(x / sensors.lsb_m, np.rint(x / sensors.lsb_m), atol=1e-9)
    assert np.all(ideal.signals["x_m_m"][0, :3] == 0)  # three samples of sensor delay
    noise = run.signals["f_h_n"][0] - ideal.signals["f_h_n"][0]
    assert 0.045 < np.std(noise) < 0.055  # 0.05 N rms (the two loops differ slightly through the quantiser)
    assert np.allclose(run.signals["x_hv_m"], ideal.signals["x_hv_m"], rtol=1e-12, atol=1e-15)  # same seeded motion


def test_seeded_runs_repeat_and_trials_differ():
    problem = load_problem("phi")
    ctl = sim.controller_from_compensator(problem, "open", None)
    exc = sim.parse_excitation("human-noise")
    a = sim.simulate(problem, "open", ctl, exc, sim.Sensors(), 3.0, 2, seed=5)
    b = sim.simulate(problem, "open", ctl, exc, sim.Sensors(), 3.0, 2, seed=5)
    assert np.array_equal(a.signals["f_h_n"], b.signals["f_h_n"])
    assert not np.allclose(a.signals["x_hv_m"][0], a.signals["x_hv_m"][1])
    rms = np.std(a.signals["x_hv_m"])
    assert 0.002 < rms < 0.008  # 5 mm rms, band-limited, over a few seconds


@pytest.mark.slow
def test_stable_design_stays_bounded_over_a_long_run():
    problem = load_problem("phi")
    comp = problem.reference("closed")
    ctl = sim.controller_from_compensator(problem, "closed", comp)
    run = sim.simulate(problem, "closed", ctl, sim.parse_excitation("human-noise"), sim.Sensors(), 200.0, 1, seed=4)
    x = np.abs(run.signals["x_m_m"][0])
    first, last = x[:50_000].max(), x[-50_000:].max()
    assert np.isfinite(x).all() and last < 3 * first and last < 0.05


def test_unstable_design_is_detected_early():
    problem = load_problem("phi")
    ref = problem.reference("closed")
    comp = Compensator(300 * ref.gain, ref.zeros, ref.poles)
    ctl = sim.controller_from_compensator(problem, "closed", comp)
    with pytest.raises(sim.DivergedError, match="diverged at t = "):
        sim.simulate(problem, "closed", ctl, sim.parse_excitation("human-noise"), sim.Sensors(), 600.0, 4)


def test_force_square_tracks_with_the_pi_loop():
    problem = load_problem("phi")
    exc = sim.parse_excitation("force-square")
    for arch in ("open", "closed"):
        ctl = sim.controller_from_compensator(problem, arch, None)
        run = sim.simulate(problem, arch, ctl, exc, sim.Sensors(), 4.0, 1)
        f, r = run.signals["f_h_n"][0], run.signals["inject"][0]
        assert set(np.unique(r)) == {-2.0, 2.0}
        late = (run.t_s % 1.0) > 0.9  # the end of each half period
        err = np.abs(f[late] - r[late]).mean()
        if arch == "closed":
            assert err < 0.2  # the integrator removes the steady-state error (Figure 3-5)
        assert np.all(run.signals["f_d_n"] == 0)


def test_bad_settings_are_refused():
    with pytest.raises(Exception, match="--excitation"):
        sim.parse_excitation("sine")
    with pytest.raises(Exception, match="--excitation"):
        sim.parse_excitation("chirp")
    with pytest.raises(Exception, match="--sensor-delay"):
        sim.Sensors(delay_samples=-1)
