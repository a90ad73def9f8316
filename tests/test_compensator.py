"""Lead/lag sections: responses, peak gain, discretisation round trips."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compdesign import Compensator, ProblemError
from compdesign.model import compensator as cm

roots = st.floats(0.1, 2000.0)


def test_response_matches_zpk_product():
    s = 1j * np.logspace(-1, 4, 50)[None]
    c = cm.response(s, np.array([6.75]), np.array([[14.0, 94.0]]), np.array([[84.0, 122.0]]))
    expected = 6.75 * (s + 14) * (s + 94) / ((s + 84) * (s + 122))
    np.testing.assert_allclose(c, expected, rtol=1e-14)


@settings(max_examples=60, deadline=None)
@given(k=st.floats(0.01, 100.0), z=st.lists(roots, min_size=1, max_size=3), data=st.data())
def test_peak_gain_is_the_supremum(k, z, data):
    p = data.draw(st.lists(roots, min_size=len(z), max_size=len(z)))
    peak, w_peak = cm.peak_gain(np.array([k]), np.array([z]), np.array([p]))
    w = np.logspace(-4, 7, 200001)
    dense = np.abs(cm.response(1j * w[None], np.array([k]), np.array([z]), np.array([p])))
    assert peak[0] >= dense.max() * (1 - 1e-9)
    assert peak[0] <= max(dense.max(), k, abs(cm.dc_gain(np.array([k]), np.array([z]), np.array([p]))[0])) * (1 + 1e-6)


@settings(max_examples=60, deadline=None)
@given(z=st.lists(roots, min_size=1, max_size=3), data=st.data())
def test_tustin_sections_equal_bilinear_substitution(z, data):
    p = data.draw(st.lists(roots, min_size=len(z), max_size=len(z)))
    T = 1e-3
    w = np.linspace(1e-3, np.pi / T * (1 - 1e-9), 2001)[None]
    zz = np.exp(1j * w * T)
    b0, b1, a1 = cm.discretize(np.array([z]), np.array([p]), T)
    disc = cm.discrete_response(zz, np.array([2.0]), b0, b1, a1)
    s_equiv = 1j * (2 / T) * np.tan(w * T / 2)  # the bilinear map of e^{jωT}
    expected = cm.response(s_equiv, np.array([2.0]), np.array([z]), np.array([p]))
    np.testing.assert_allclose(disc, expected, rtol=1e-9)


def test_section_state_space_matches_response():
    z, p, T = np.array([[5.0, 300.0]]), np.array([[50.0, 30.0]]), 1e-3
    for kind in ("continuous", "tustin"):
        if kind == "continuous":
            alpha, beta, delta = cm.continuous_sections(z, p)
            x = 1j * np.array([0.3, 7.0, 90.0])
            resp = cm.response(x[None], np.array([1.0]), z, p)[0]
        else:
            alpha, beta, delta = cm.discrete_sections(z, p, T)
            x = np.exp(1j * np.array([0.3, 7.0, 90.0]) * T)
            resp = cm.discrete_response(x[None], np.array([1.0]), *cm.discretize(z, p, T))[0]
        prod = np.ones_like(x)
        for i in range(2):
            prod *= beta[0, i] / (x - alpha[0, i]) + delta[0, i]
        np.testing.assert_allclose(prod, resp, rtol=1e-12)


def test_compensator_validation():
    with pytest.raises(ProblemError, match="equal counts"):
        Compensator.from_values(1.0, [1.0], [])
    with pytest.raises(ProblemError, match="gain: must be a positive"):
        Compensator.from_values(-1.0, [], [])
    c = Compensator.from_values(6.75, [14, 94], [84, 122])
    assert c.describe_sections()[0].startswith("lead")
    assert Compensator(**c.to_dict()) == c
