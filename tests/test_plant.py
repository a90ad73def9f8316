"""The state-space plant against the thesis's printed transfer functions (eqs. 2-5 to 2-7)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compdesign.lti import FrequencyResponse, StateSpaceBatch, _solve_response
from compdesign.model.plant import (
    FORCE,
    POSITION,
    PlantParameters,
    human_admittance,
    human_manipulator,
)

S = 1j * 2 * np.pi * np.logspace(-2, 3, 400)


def seed_polynomials(Ma, ba, ka, bf, kf, Mm, bm):
    """Eqs. 2-5 to 2-7 as printed, except D (see test_seed_den_coefficient_D_typo)."""
    C = Ma * (bf + bm) + Mm * (ba + bf)
    D = ba * (bf + bm) + kf * (Ma + Mm) + bf * bm + ka * Mm  # printed: ka*Ma
    E = ka * (bf + bm) + kf * (ba + bm)
    den = [Ma * Mm, C, D, E, ka * kf]
    gm_num = [bf * Ma, ba * bf + kf * Ma, bf * ka + ba * kf, ka * kf]
    A = ba * bf * bm + Mm * bf * ka + Mm * ba * kf
    B = bf * bm * ka + ba * bm * kf + Mm * kf * ka
    ghv_num = [Mm * ba * bf, A, B, bm * kf * ka, 0.0]
    yh_num = [Ma, ba + bf, ka + kf]
    yh_den = [Ma * bf, ba * bf + Ma * kf, bf * ka + ba * kf, ka * kf]
    return den, gm_num, ghv_num, yh_num, yh_den


def params(**kw):
    return PlantParameters(**{k: np.atleast_1d(float(v)) for k, v in kw.items()})


PHI = dict(Ma=3.25, ba=93.0, ka=4.3, bf=9.8, kf=46.0, Mm=1.85, bm=1.0)

positive = st.floats(0.05, 500.0)


@settings(max_examples=40, deadline=None)
@given(Ma=positive, ba=positive, ka=positive, bf=positive, kf=positive, Mm=positive, bm=positive)
def test_state_space_equals_seed_polynomials(Ma, ba, ka, bf, kf, Mm, bm):
    p = params(Ma=Ma, ba=ba, ka=ka, bf=bf, kf=kf, Mm=Mm, bm=bm)
    fr = FrequencyResponse(human_manipulator(p))
    h = fr(S[None])[0]
    den, gm_num, ghv_num, yh_num, yh_den = seed_polynomials(Ma, ba, ka, bf, kf, Mm, bm)
    gm = np.polyval(gm_num, S) / np.polyval(den, S)
    yh = np.polyval(yh_num, S) / np.polyval(yh_den, S)
    np.testing.assert_allclose(h[FORCE, 0], gm, rtol=1e-7)
    # eq. 2-6 takes X_hv positive the other way: only the sign differs. G_hv is the least accurate channel:
    # its voluntary input enters with gains up to ~1e7 (1.4e-7 relative seen on extreme draws), and it has a
    # zero at s = 0, so at low frequency its modal terms cancel: the sum's rounding error is ~1e-16 of
    # Σ|r_k/(s − λ_k)|, up to 1e8 times |G_hv| when the poles spread over six decades
    ghv = -np.polyval(ghv_num, S) / np.polyval(den, S)
    terms = np.abs(fr.residues[0, FORCE, 1][:, None] / (S[None, :] - fr.poles[0][:, None])).sum(axis=0)
    cancellation = 1e-13 * terms if fr.modal[0] else 0.0  # a linear solve has no such sum
    assert np.all(np.abs(h[FORCE, 1] - ghv) <= 1e-6 * np.abs(ghv) + cancellation)
    # X_m/F_m = G_m·Y_h, with no polynomial product formed
    np.testing.assert_allclose(h[POSITION, 0], gm * yh, rtol=1e-7)
    ya = FrequencyResponse(human_admittance(p))(S[None])[0, 0, 0]
    np.testing.assert_allclose(ya, yh, rtol=1e-7)


def test_seed_den_coefficient_D_typo():
    """The printed D of eq. 2-6 has ka·Ma where the equations of motion give ka·Mm.

    The difference is ka·(Ma − Mm) = 6.02 on phi; the thesis's own loop figures are
    matched either way (PM 50.4° with the physical D, 50.7° with the printed one).
    """
    Ma, ba, ka, bf, kf, Mm, bm = PHI.values()
    printed = ba * (bf + bm) + kf * (Ma + Mm) + bf * bm + ka * Ma
    den = seed_polynomials(**PHI)[0]
    h = FrequencyResponse(human_manipulator(params(**PHI)))
    # the denominator's s² coefficient from the state space: char. polynomial of A
    char = np.poly(human_manipulator(params(**PHI)).a[0]) * Ma * Mm
    assert char[2] == pytest.approx(den[2], rel=1e-12)
    assert printed - den[2] == pytest.approx(ka * (Ma - Mm))
    assert h.modal.all()


def test_modal_and_solve_paths_agree(rng):
    p = params(**PHI)
    sys = human_manipulator(p)
    x = S[None]
    modal = FrequencyResponse(sys)(x)
    direct = _solve_response(sys, x, np.zeros(1, int))
    np.testing.assert_allclose(modal, direct, rtol=1e-10, atol=1e-14)


def test_ill_conditioned_plant_falls_back_to_solve():
    # a critically damped finger mode makes the eigenvector matrix nearly singular
    kf, Mm = 100.0, 1.0
    p = params(Ma=1e6, ba=1e6, ka=1e6, bf=2 * np.sqrt(kf * Mm) - 1.0, kf=kf, Mm=Mm, bm=1.0)
    fr = FrequencyResponse(human_manipulator(p))
    direct = _solve_response(fr.sys, S[None], np.zeros(1, int))
    np.testing.assert_allclose(fr(S[None]), direct, rtol=1e-9, atol=1e-15)


def test_one_system_broadcasts_over_rows_like_a_batch():
    # one system evaluates every row as one matrix product; a batch of two copies gathers per row
    sys = human_manipulator(params(**PHI))
    twice = StateSpaceBatch(*(np.concatenate([m, m]) for m in (sys.a, sys.b, sys.c, sys.d)))
    x = np.stack([S, 2 * S, 0.5 * S])
    one = FrequencyResponse(sys)(x, np.array([0, 0, 0]))
    np.testing.assert_allclose(one, FrequencyResponse(twice)(x, np.array([1, 0, 1])), rtol=1e-10, atol=1e-14)
    assert one.shape == (3, 2, 2, S.size)


def test_one_ill_conditioned_system_solves_every_row():
    kf, Mm = 100.0, 1.0
    p = params(Ma=1e6, ba=1e6, ka=1e6, bf=2 * np.sqrt(kf * Mm) - 1.0, kf=kf, Mm=Mm, bm=1.0)
    fr = FrequencyResponse(human_manipulator(p))
    assert not fr.modal.any()
    x = np.stack([S, 3 * S])
    np.testing.assert_array_equal(fr(x), _solve_response(fr.sys, x, np.zeros(2, int)))
