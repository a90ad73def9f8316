"""Actuator lag, transport delay and force gain: consistent on every loop."""

import numpy as np
import pytest
import scipy.linalg

from compdesign import Compensator, ProblemError, evaluate_batch
from compdesign.analysis.loops import HapticLoop
from compdesign.lti import FrequencyResponse, delay_line
from compdesign.model.plant import PlantParameters, force_input_plant

W = 2 * np.pi * np.logspace(-1, np.log10(450), 80)[None]


def responses(problem, arch, kind, comp=None):
    return HapticLoop.from_problem(problem, arch, kind).responses(W, *(comp or Compensator(1.0)).arrays())


@pytest.mark.parametrize("k", [1, 2, 5])
@pytest.mark.parametrize("arch", ["open", "closed"])
def test_whole_sample_delay_shifts_discrete_phase_by_k_omega_t(phi, k, arch):
    delayed = phi.with_overrides([f"actuator.delay_s={k * phi.T!r}"])
    _, l0 = responses(phi, "open", "discrete")
    _, l1 = responses(delayed, "open", "discrete")
    if arch == "open":  # the delay multiplies the loop: exactly e^{−jkωT}
        np.testing.assert_allclose(l1, l0 * np.exp(-1j * k * W * phi.T), rtol=1e-10)
    else:  # inside the PI loop it is not a pure factor, but it is there on the force path
        _, lc1 = responses(delayed, "closed", "discrete")
        _, lc0 = responses(phi, "closed", "discrete")
        assert not np.allclose(lc1, lc0)


def test_fractional_delay_matches_a_fine_time_simulation(phi):
    """Impulse response of the delayed ZOH model equals a simulation on a 200× finer time grid."""
    tau = 1.37 * phi.T
    prob = phi.with_overrides([f"actuator.delay_s={tau!r}", "actuator.bandwidth_hz=40"])
    loop = HapticLoop.from_problem(prob, "open", "discrete")
    sys = force_input_plant(PlantParameters.from_problems([prob]))
    a, b, c = sys.a[0], sys.b[0], sys.c[0]
    sub = 200
    h = phi.T / sub
    ad = scipy.linalg.expm(a * h)
    bd = scipy.linalg.expm(np.block([[a, b], [np.zeros((1, a.shape[0] + 1))]]) * h)[: a.shape[0], -1:]
    steps = 40 * sub
    shift = int(round(tau / h))
    x = np.zeros((a.shape[0], 1))
    fine = []
    for i in range(steps):
        u = 1.0 if shift <= i < shift + sub else 0.0  # a unit pulse held for one T, delayed by τ
        if i % sub == 0:
            fine.append((c @ x)[:, 0])
        x = ad @ x + bd * u
    fine = np.array(fine)  # (40, 2): F_h and X_m at t = nT
    # the model's own state space (shift register + fractional hold), driven by u[0] = 1
    ss = delay_line(loop.plant, loop.delay_samples)
    xs = np.zeros((ss.order, 1))
    model = []
    for i in range(40):
        model.append((ss.c[0] @ xs)[:, 0])
        xs = ss.a[0] @ xs + ss.b[0] * (1.0 if i == 0 else 0.0)
    model = np.array(model)
    np.testing.assert_allclose(model, fine, rtol=1e-9, atol=1e-12 * np.abs(fine).max())
    # and the pointwise frequency response is that state space's response on the unit circle
    z = np.exp(1j * W * phi.T)
    direct = FrequencyResponse(ss)(z)[0, :, 0, :]
    pf, px = loop.plant_response(W)
    np.testing.assert_allclose(pf[0], direct[0], rtol=1e-8)
    np.testing.assert_allclose(px[0], direct[1], rtol=1e-8)


def test_delay_is_consistent_across_loops(phi):
    tau = 2.5e-3
    delayed = phi.with_overrides([f"actuator.delay_s={tau!r}"])
    for kind in ("continuous", "zoh"):
        _, l0 = responses(phi, "open", kind)
        _, l1 = responses(delayed, "open", kind)
        np.testing.assert_allclose(l1, l0 * np.exp(-1j * W * tau), rtol=1e-12)
    comp = phi.reference("open")
    pade = evaluate_batch(delayed, "open", *comp.arrays(), loop="pade")
    disc = evaluate_batch(delayed, "open", *comp.arrays(), loop="discrete")
    assert pade.pm_deg[0] == pytest.approx(disc.pm_deg[0], abs=0.5)
    assert pade.gm_db[0] == pytest.approx(disc.gm_db[0], abs=0.5)
    # the delay costs the phase margin ω_c·τ
    base = evaluate_batch(phi, "open", *comp.arrays(), loop="continuous")
    cont = evaluate_batch(delayed, "open", *comp.arrays(), loop="continuous")
    assert cont.pm_deg[0] == pytest.approx(base.pm_deg[0] - np.degrees(2 * np.pi * base.pm_hz[0] * tau), abs=1e-6)


def test_long_delay_destabilises_on_every_loop(phi):
    slow = phi.with_overrides(["actuator.delay_s=0.2"])
    comp = Compensator(3.0)
    for kind in ("continuous", "pade", "discrete"):
        ev = evaluate_batch(slow, "open", *comp.arrays(), loop=kind)
        assert not ev.stable[0], kind
        assert ev.pm_deg[0] < 0


def test_actuator_lag_multiplies_the_plant(phi):
    lagged = phi.with_overrides(["actuator.bandwidth_hz=30"])
    for kind in ("continuous", "discrete"):
        hl0, hl1 = HapticLoop.from_problem(phi, "open", kind), HapticLoop.from_problem(lagged, "open", kind)
        pf0, _ = hl0.plant_response(W)
        pf1, _ = hl1.plant_response(W)
        if kind == "continuous":
            wa = 2 * np.pi * 30
            np.testing.assert_allclose(pf1, pf0 * wa / (1j * W + wa), rtol=1e-10)
        else:  # sampled: not a pure factor, but close at low frequency
            np.testing.assert_allclose(pf1[:, :10], pf0[:, :10], rtol=0.05)


def test_force_gain_sets_the_dc_offset(phi):
    weak = phi.with_overrides(["actuator.force_gain=0.5"])
    ev = evaluate_batch(weak, "open", [1.0], np.zeros((1, 0)), np.zeros((1, 0)), loop="discrete")
    assert ev.dc_db[0] == pytest.approx(20 * np.log10(0.5), abs=1e-6)
    assert ev.band_hz[0] == 0.0  # −6 dB at DC: outside the corridor from the start
    closed = evaluate_batch(weak, "closed", [1.0], np.zeros((1, 0)), np.zeros((1, 0)), loop="discrete")
    assert closed.dc_db[0] == pytest.approx(0.0, abs=1e-6)  # the PI loop's integral removes it


def test_bad_actuator_values(phi):
    with pytest.raises(ProblemError, match="actuator.delay_s: must be a non-negative"):
        phi.with_overrides(["actuator.delay_s=-1"])
    with pytest.raises(ProblemError, match="actuator.bandwidth_hz"):
        phi.with_overrides(["actuator.bandwidth_hz=0"])
