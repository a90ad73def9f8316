"""Loops against independent oracles: python-control margins and sample_system responses."""

import control as ct
import numpy as np
import pytest

from compdesign import Compensator, evaluate_batch, to_control
from compdesign.analysis.loops import HapticLoop, exact_hold, pade_hold, pade_hold_ss
from compdesign.lti import FrequencyResponse, expm
from compdesign.model.plant import PlantParameters, force_input_plant

NEIGHBOURHOOD = dict(Ma=3.25, ba=93.0, ka=4.3, bf=9.8, kf=46.0)


def random_case(phi, rng):
    human = {k: v * 2.0 ** rng.uniform(-1, 1) for k, v in NEIGHBOURHOOD.items()}
    prob = phi.with_overrides([f"human.{k}={v!r}" for k, v in human.items()])
    comp = Compensator(
        10 ** rng.uniform(-1, 1), tuple(10 ** rng.uniform(-0.3, 2.7, 2)), tuple(10 ** rng.uniform(-0.3, 2.7, 2))
    )
    return prob, comp


def oracle_crossings(loop_ss, f_max_hz):
    """python-control's crossings below f_max_hz.

    python-control finds crossovers by polynomial root finding (np.roots): it
    reports spurious phase crossovers where |L| is at round-off level (seen here:
    GM ~1e15 at 1e8 rad/s), so phase crossovers beyond 100 dB are dropped.
    """
    gm, pm, _, wpc, wgc, _ = ct.stability_margins(loop_ss, returnall=True)
    gains = sorted((w / (2 * np.pi), p) for w, p in zip(wgc, pm) if w / (2 * np.pi) < f_max_hz)
    phases = sorted(
        (w / (2 * np.pi), 20 * np.log10(g))
        for w, g in zip(wpc, gm)
        if w / (2 * np.pi) < f_max_hz and 20 * np.log10(g) < 100 and w > 0
    )
    return gains, phases


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_continuous_margins_agree_with_python_control(phi, rng, arch):
    """50 random lead/lag compensators × humans per architecture."""
    for _ in range(50):
        prob, comp = random_case(phi, rng)
        ev = evaluate_batch(prob, arch, *comp.arrays(), loop="continuous")
        ours = ev.crossings.for_row(0)
        gains, phases = oracle_crossings(to_control(prob, arch, comp)["loop"], 5000.0)
        our_gains = [(c["freq_hz"], c["pm_deg"]) for c in ours if c["type"] == "gain"]
        our_phases = [(c["freq_hz"], c["gm_db"]) for c in ours if c["type"] == "phase" and c["gm_db"] < 100]
        assert len(our_gains) == len(gains), (comp, our_gains, gains)
        for (f, p), (fo, po) in zip(our_gains, gains):
            assert f == pytest.approx(fo, rel=1e-6)
            assert p == pytest.approx(po, abs=1e-5)
        assert len(our_phases) == len(phases), (comp, our_phases, phases)
        for (f, g), (fo, go) in zip(our_phases, phases):
            assert f == pytest.approx(fo, rel=1e-5)
            assert g == pytest.approx(go, abs=1e-5)
        # stability from eigenvalues agrees with the poles of feedback(L, 1): the spectral abscissa
        poles = ct.feedback(to_control(prob, arch, comp)["loop"], 1).poles()
        assert bool(ev.stable[0]) == bool(np.all(poles.real < 0))
        assert ev.abscissa[0] == pytest.approx(np.max(poles.real), rel=1e-8, abs=1e-9)


def discrete_oracle(prob, arch, comp, w):
    """L(e^{jωT}) from control.sample_system pieces, combined pointwise."""
    T = prob.T
    sys = force_input_plant(PlantParameters.from_problems([prob]))
    plant = ct.sample_system(ct.ss(sys.a[0], sys.b[0], sys.c[0], sys.d[0]), T, "zoh")
    c = ct.sample_system(to_control(prob, arch, comp)["C"], T, "tustin")
    z = np.exp(1j * w * T)
    resp = np.stack([plant(zi) for zi in z])  # (F, 2, 1)
    pf, px = resp[:, 0, 0], resp[:, 1, 0]
    cz = np.array([c(zi) for zi in z]).reshape(-1)
    if arch == "open":
        return cz * pf, prob.Ze * cz * px
    cm = ct.sample_system(ct.tf([prob.Kp, prob.Ki], [1, 0]), T, "tustin")
    cmz = np.array([cm(zi) for zi in z]).reshape(-1)
    return cz * cmz * pf / (1 + cmz * pf), prob.Ze * cz * cmz * px / (1 + cmz * pf)


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_discrete_stability_agrees_with_the_sampled_interconnection(phi, rng, arch):
    """The spectral radius of the discrete loop against the poles of python-control's feedback of
    L = Ze·C·X_m/F_m built from sample_system pieces and closed as state spaces."""
    T = phi.T
    for _ in range(10):
        prob, comp = random_case(phi, rng)
        sys = force_input_plant(PlantParameters.from_problems([prob]))
        plant = ct.sample_system(ct.ss(sys.a[0], sys.b[0], sys.c[0], sys.d[0]), T, "zoh")
        c = ct.sample_system(to_control(prob, arch, comp)["C"], T, "tustin")
        if arch == "open":
            to_position = plant[1, 0]
        else:
            cm = ct.sample_system(ct.ss([[0.0]], [[1.0]], [[prob.Ki]], [[prob.Kp]]), T, "tustin")
            to_position = ct.feedback(plant * cm, ct.ss([], [], [], [[1.0, 0.0]], T), sign=-1)[1, 0]
        radius = np.max(np.abs(ct.feedback(prob.Ze * c * to_position, 1).poles()))
        ev = evaluate_batch(prob, arch, *comp.arrays(), loop="discrete")
        assert ev.abscissa[0] == pytest.approx(radius, rel=1e-9)
        assert bool(ev.stable[0]) == bool(radius < 1)


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_discrete_loop_agrees_with_sample_system(phi, rng, arch):
    w = 2 * np.pi * np.logspace(-2, np.log10(499), 60)
    for _ in range(10):
        prob, comp = random_case(phi, rng)
        loop = HapticLoop.from_problem(prob, arch, "discrete")
        gt, lo = loop.responses(w[None], *comp.arrays())
        gt_o, lo_o = discrete_oracle(prob, arch, comp, w)
        np.testing.assert_allclose(gt[0], gt_o, rtol=1e-8)
        np.testing.assert_allclose(lo[0], lo_o, rtol=1e-8)


def test_pade_hold_state_space_and_accuracy():
    T = 1e-3
    w = 2 * np.pi * np.logspace(-2, np.log10(500), 200)
    ss = FrequencyResponse(pade_hold_ss(T))(1j * w[None])[0, 0, 0]
    np.testing.assert_allclose(ss, pade_hold(1j * w * T), rtol=1e-9)
    # (4,4) Padé: the hold is accurate to well below 0.01 dB / 0.1° up to Nyquist
    err = pade_hold(1j * w * T) / exact_hold(1j * w * T)
    assert np.max(np.abs(20 * np.log10(np.abs(err)))) < 0.01
    assert np.max(np.abs(np.degrees(np.angle(err)))) < 0.1


def test_pade_loop_approximates_the_exact_discrete_gm(phi):
    """docs/references.md §1: the Padé hold lands within about 0.3 dB of the exact discrete GMs."""
    for arch in ("open", "closed"):
        for comp in (None, phi.reference(arch)):
            arrays = (comp or Compensator(1.0)).arrays()
            pade = evaluate_batch(phi, arch, *arrays, loop="pade").gm_db[0]
            disc = evaluate_batch(phi, arch, *arrays, loop="discrete").gm_db[0]
            assert abs(pade - disc) < 0.3


@pytest.mark.parametrize("scale", [1e-6, 1e-2, 1.0, 3.0])
def test_expm_agrees_with_scipy_on_batches_of_every_size(scale):
    """The numpy matrix exponential behind the ZOH discretisation equals scipy.linalg.expm."""
    import scipy.linalg

    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 9):
        a = rng.normal(size=(20, n, n)) * scale
        ours, ref = expm(a), scipy.linalg.expm(a)
        assert np.max(np.abs(ours - ref)) <= 1e-12 * np.max(np.abs(ref), axis=(1, 2)).max()
    assert np.allclose(expm(np.zeros((3, 4, 4))), np.eye(4), rtol=0.0, atol=1e-15)
