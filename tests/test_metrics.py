"""Band and margin kernels on loops with known answers, through the interval bounds."""

import numpy as np
import pytest

from compdesign.analysis import metrics
from compdesign.analysis.evaluation import Evaluator
from compdesign.analysis.grid import build_grid
from compdesign.analysis.metrics import (
    LoopFactors,
    interval_tests,
    loop_margins,
    phase_variation,
    phase_variation_bound,
    refine_roots,
    transparency_band,
)

NO_SECTIONS = np.zeros((1, 0))


def coarse_bounds(factors, gain, zeros, poles):
    """C (B, K+1) at every coarse point and the bounds (B, K) of |C|² over every interval, block by block
    as :func:`interval_tests` makes them (it makes C only where its phase test needs it)."""
    w = factors.coarse_comp_omega
    nb, npts = gain.shape[0], w.shape[1]
    c = np.empty((nb, npts), complex)
    lo, hi = np.empty((nb, npts - 1)), np.empty((nb, npts - 1))
    for blk in metrics._row_blocks(nb):
        metrics._bounds_block(metrics._rows_of(w, blk), gain[blk], zeros[blk], poles[blk], c[blk], lo[blk], hi[blk])
    return c, lo, hi


def unit_gain_band(fun, fac):
    """The ±3 dB band of ``fun`` with C = 1 over 1 mHz–1 kHz, from its factors ``fac``."""
    gain = np.array([1.0])
    exact = exact_of(fun, gain, NO_SECTIONS, NO_SECTIONS)
    return transparency_band(
        fac, gain, NO_SECTIONS, NO_SECTIONS, exact, 2 * np.pi * 1e-3, 2 * np.pi * 1e3, 3.0, np.ones(1)
    )


def test_refine_roots_converges_to_machine_precision():
    targets = np.array([1.7, 33.0, 410.0])
    roots = refine_roots(
        lambda sel, w: np.log(w / targets[sel]),
        targets * 0.8,
        targets * 1.3,
        np.log(0.8) * np.ones(3),
        np.log(1.3) * np.ones(3),
    )
    np.testing.assert_allclose(roots, targets, rtol=1e-12)


def test_refine_roots_probes_close_brackets_in_few_calls():
    # brackets one dense interval wide, as the grid gives them; the probes around each iterate
    # close a bracket where plain Illinois needs about six calls
    targets = np.array([1.7e3, 3.3e3, 4.1e3])
    lo, hi = targets * 0.99, targets * 1.013
    calls = []

    def h(sel, w):
        calls.append(sel.size)
        assert np.all(np.diff(sel) >= 0)
        assert np.all((w >= lo[sel] * (1 - 1e-14)) & (w <= hi[sel] * (1 + 1e-14)))  # never outside the bracket
        u = np.log(w / targets[sel])
        return u + 0.3 * u**2

    every = np.arange(3)
    lo_h, hi_h = h(every, lo), h(every, hi)
    calls.clear()
    roots = refine_roots(h, lo, hi, lo_h, hi_h)
    np.testing.assert_allclose(roots, targets, rtol=1e-12)
    assert len(calls) <= 4


def factors_for(fun, f_lo=1e-3, f_hi=1e3, ppd=16, m=6):
    """LoopFactors of a compensator-independent response ``fun(omega)`` used as both G and L."""
    grid = build_grid(f_lo, f_hi, np.zeros((1, 0)), ppd, m)
    x = fun(grid.omega)
    return LoopFactors.build(grid.omega, grid.omega, x, x)


def exact_of(fun, gain, zeros, poles):
    from compdesign.model.compensator import response

    def ev(rows, w):
        return response(1j * w[:, None], gain[rows], zeros[rows], poles[rows])[:, 0] * fun(w)

    return ev


@pytest.mark.parametrize("wc", [0.7, 10.0, 200.0])
def test_band_of_first_order_lag_is_exact(wc):
    fun = lambda w: 1.0 / (1.0 + 1j * w / wc)  # noqa: E731
    fac = factors_for(fun)
    band = unit_gain_band(fun, fac)
    assert band.band_hz[0] == pytest.approx(wc * np.sqrt(10**0.3 - 1) / (2 * np.pi), rel=1e-12)
    assert band.exit_db[0] == -3.0 and not band.capped[0]


def test_band_sees_a_narrow_bump_between_coarse_points():
    """A +4 dB resonance two grid widths wide must end the band even at 4 intervals per decade."""
    w0, zeta = 2 * np.pi * 7.3, 0.02
    fun = lambda w: (1 + 2 * 0.05 * 1j * w / w0 - (w / w0) ** 2) / (1 + 2 * zeta * 1j * w / w0 - (w / w0) ** 2)  # noqa
    fac = factors_for(fun, ppd=4, m=400)
    band = unit_gain_band(fun, fac)
    w = np.linspace(0.5 * w0, w0, 200001)
    first = w[np.argmax(20 * np.log10(np.abs(fun(w))) > 3)] / (2 * np.pi)
    assert band.band_hz[0] == pytest.approx(first, rel=1e-5)


def test_margins_of_known_loop_with_sections():
    """L = k·(s + 1)/(s + 1)·1/(s(s+1)(s+2)) with the sections as the compensator: GM = 6/k at √2 rad/s."""
    fun = lambda w: 1.0 / (1j * w * (1j * w + 1) * (1j * w + 2))  # noqa: E731
    fac = factors_for(fun, f_lo=1e-3, f_hi=10)
    gain = np.array([1.0, 3.0])
    zeros, poles = np.array([[3.0], [5.0]]), np.array([[3.0], [5.0]])  # flat sections
    m = loop_margins(fac, gain, zeros, poles, exact_of(fun, gain, zeros, poles))
    np.testing.assert_allclose(m.gm_db, 20 * np.log10(6 / gain), atol=1e-10)
    np.testing.assert_allclose(m.gm_hz, np.sqrt(2) / (2 * np.pi), rtol=1e-10)
    for b in range(2):
        wc = m.pm_hz[b] * 2 * np.pi
        assert gain[b] * abs(fun(np.array([wc])))[0] == pytest.approx(1.0, abs=1e-12)
        expected = 180 - 90 - np.degrees(np.arctan(wc) + np.arctan(wc / 2))
        assert m.pm_deg[b] == pytest.approx(expected, abs=1e-9)


def test_negative_gain_margin_for_conditionally_stable_loop():
    """A loop crossing −180° with |L| > 1 reports a negative (gain-reduction) GM."""
    fun = lambda w: 20.0 * (1j * w + 0.5) ** 2 / ((1j * w) ** 3 * (1j * w + 10))  # noqa: E731
    fac = factors_for(fun)
    gain = np.array([1.0])
    m = loop_margins(fac, gain, NO_SECTIONS, NO_SECTIONS, exact_of(fun, gain, NO_SECTIONS, NO_SECTIONS))
    gms = [c["gm_db"] for c in m.crossings.for_row(0) if c["type"] == "phase"]
    assert any(g < 0 for g in gms)
    assert m.gm_db[0] == min(gms, key=abs)


def test_interval_bounds_contain_the_dense_response(rng):
    """|C|² and ∠C stay inside the interval bounds at every dense point; the cheap phase bound holds."""
    fac = factors_for(lambda w: np.ones_like(w, dtype=complex), f_lo=1e-2, f_hi=1e4, ppd=8, m=50)
    gain = 10 ** rng.uniform(-1, 1, 30)
    zeros, poles = 10 ** rng.uniform(-1, 3.3, (30, 2)), 10 ** rng.uniform(-1, 3.3, (30, 2))
    _, mag2_lo, mag2_hi = coarse_bounds(fac, gain, zeros, poles)
    from compdesign.model.compensator import response

    c = response(1j * fac.omega.reshape(1, -1), gain, zeros, poles).reshape((30,) + fac.omega.shape[1:])
    m2 = np.abs(c) ** 2
    assert np.all(m2 <= mag2_hi[..., None] * (1 + 1e-12))
    assert np.all(m2 >= mag2_lo[..., None] * (1 - 1e-12))
    dphi = np.abs(np.angle(c / c[:, :, :1]))
    rows, k = (x.ravel() for x in np.indices(dphi.shape[:2]))
    var = phase_variation(fac, zeros, poles, rows, k).reshape(dphi.shape[:2])
    assert np.all(dphi <= var[..., None] + 1e-12)
    assert np.all(var <= phase_variation_bound(fac, 2) * (1 + 1e-12))


def perturbed_batch(rng, comp, size, spread):
    """``size`` copies of ``comp`` with gain, zeros and poles scaled by up to 10**±spread."""
    g, z, p = comp.arrays()
    return (
        g * 10 ** rng.uniform(-spread, spread, size),
        z * 10 ** rng.uniform(-spread, spread, (size, z.shape[1])),
        p * 10 ** rng.uniform(-spread, spread, (size, p.shape[1])),
    )


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_interval_tests_keep_every_dense_phase_crossover(phi, rng, monkeypatch, arch):
    """Each interval whose dense points show ∠L crossing ±180° passes the phase test, and the
    intervals do not depend on how the batch is cut into blocks."""
    ev = Evaluator.for_problem(phi, arch, "discrete")
    fac, batch = ev.factors, perturbed_batch(rng, phi.reference(arch), 200, 0.8)
    band = (2 * np.pi * phi.f_min_hz, ev.loop.nyquist, phi.band_db)
    whole = interval_tests(fac, *batch, band)
    omega = fac.omega[0]
    lo = ev.loop.responses(omega.reshape(1, -1), *batch)[1].reshape((200,) + omega.shape)
    im, re = lo.imag, lo.real
    rows, k, _ = np.nonzero((im[..., :-1] * im[..., 1:] < 0) & (np.minimum(re[..., :-1], re[..., 1:]) < 0))
    assert rows.size > 0  # the batch has phase crossovers to find
    assert set(zip(rows.tolist(), k.tolist())) <= set(zip(*(x.tolist() for x in whole.phase)))
    monkeypatch.setattr(metrics, "BOUNDS_BLOCK", 7)
    small = interval_tests(fac, *batch, band)
    assert np.array_equal(small.band, whole.band)
    for a, b in zip(small.gain + small.phase, whole.gain + whole.phase):
        assert np.array_equal(a, b)


def exact_phase_intervals(fac, gain, zeros, poles):
    """(row, k) of every interval where π − |∠L(Ω_a)| ≤ v, v from :func:`phase_variation`, on every interval."""
    c, mag2_lo, _ = coarse_bounds(fac, gain, zeros, poles)
    nb, n_int = mag2_lo.shape
    rows, k = (x.ravel() for x in np.indices((nb, n_int)))
    g = rows if fac.loop.shape[0] > 1 else np.zeros_like(rows)
    v = phase_variation(fac, zeros, poles, rows, k) + fac.loop_phase_var[g, k]
    lc = c[rows, k] * fac.loop[g, k, 0]
    near = np.pi - np.abs(np.angle(lc)) <= v
    return set(zip(rows[near].tolist(), k[near].tolist()))


@pytest.mark.parametrize(
    ("arch", "loop", "plants"),
    [
        ("open", "continuous", False),
        ("closed", "continuous", False),
        ("closed", "discrete", False),
        ("open", "discrete", True),
    ],
)
def test_phase_pretest_drops_no_interval_the_exact_test_keeps(phi, rng, monkeypatch, arch, loop, plants):
    """The block pre-test on the ranges of the roots only skips intervals the exact phase test rejects:
    the phase intervals are those of the exact test run on every interval, for lead and lag sections,
    negative gains and blocks of mixed signs (which skip the pre-test); a batch of plants (one per row)
    runs the exact test on every interval."""
    if plants:
        values = {"human.Ma": 3.25 * 2 ** rng.uniform(-1, 1, 300), "human.ba": 93 * 2 ** rng.uniform(-1, 1, 300)}
        ev = Evaluator.for_values(phi, arch, loop, values)
    else:
        ev = Evaluator.for_problem(phi, arch, loop)
    fac = ev.factors
    gain, zeros, poles = perturbed_batch(rng, phi.reference(arch), 300, 0.8)
    gain[::7] *= -1  # blocks of mixed signs
    gain[:40] = -np.abs(gain[:40])  # a block of negative gains only
    monkeypatch.setattr(metrics, "BOUNDS_BLOCK", 40)
    tests = interval_tests(fac, gain, zeros, poles, None)
    got = set(zip(*(x.tolist() for x in tests.phase)))
    assert got == exact_phase_intervals(fac, gain, zeros, poles)
    assert len(got) > 0  # the batch has intervals to keep
    if plants:
        return  # a batch of plants runs the exact test on every interval
    kept = metrics._phase_candidates(fac, metrics._row_blocks(300), gain, zeros, poles)
    assert kept[1].all()  # a block of mixed signs keeps every interval
    assert not kept[0].all()  # the pre-test does skip intervals


def _metrics_fields(m):
    c = m.crossings
    return (
        m.band_hz,
        m.capped,
        m.dc_db,
        m.gm_db,
        m.gm_hz,
        m.pm_deg,
        m.pm_hz,
        m.stable,
        *(b.band_hz for b in m.bands.values()),
        c.row,
        c.kind.astype(str),
        c.freq_hz,
        c.value,
        c.delay_margin_s,
    )


@pytest.mark.parametrize(
    ("axis", "arch", "loop", "plants"),
    [
        ("phi", "open", "continuous", False),
        ("phi", "closed", "discrete", False),
        ("x", "closed", "pade", False),
        ("z", "open", "zoh", False),
        ("phi", "closed", "zoh", True),
    ],
)
def test_the_dense_search_gives_the_interval_tests_figures(axis, arch, loop, plants, rng, monkeypatch):
    """A few compensators (or a few plants, one per row) searched on every dense point and through the
    interval tests: the same band brackets, and every figure and crossing the same to the bit (both
    definitions)."""
    from compdesign import load_problem

    prob = load_problem(axis)
    if plants:
        values = {"human.Ma": 3.25 * 2 ** rng.uniform(-1, 1, 3), "human.kf": 200 * 2 ** rng.uniform(-1, 1, 3)}
        ev = Evaluator.for_values(prob, arch, loop, values)
    else:
        ev = Evaluator.for_problem(prob, arch, loop)
    batch = perturbed_batch(rng, prob.reference(arch), 3, 0.4)
    band = (2 * np.pi * prob.f_min_hz, ev.loop.nyquist, prob.band_db)
    got = {}
    for mode, limit in (("dense", 10**9), ("intervals", 0)):
        monkeypatch.setattr(metrics, "DENSE_SEARCH_POINTS", limit)
        got[mode] = (metrics.searches(ev.factors, *batch, band, crossings=False)[0], ev(*batch, both=True))
    (dense_band, dense), (interval_band, intervals) = got["dense"], got["intervals"]

    def search_fields(search):
        return (search.band, search.capped, search.exit_db, search.rows, search.side, *search.brackets)

    for a, b in zip(search_fields(dense_band), search_fields(interval_band)):
        assert np.array_equal(a, b)
    assert dense.crossings.row.size >= 3  # there are crossings to compare
    for a, b in zip(_metrics_fields(dense), _metrics_fields(intervals)):
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


@pytest.mark.parametrize(("loop", "zero_hz"), [("pade", np.sqrt(42) / (2 * np.pi * 1e-3)), ("zoh", 1000.0)])
def test_a_zero_of_the_loop_on_the_axis_is_no_phase_crossover(loop, zero_hz):
    """The holds' zeros on the jω axis (Padé: √42/T, exact: 1/T) make ∠L jump by π: on the z axis the
    search brackets the jump, and the refined point, where L is not real, is not reported as a phase
    crossover."""
    from compdesign import load_problem

    prob = load_problem("z")
    ev = Evaluator.for_problem(prob, "open", loop)
    gain, zeros, poles = prob.reference("open").arrays()
    search = metrics.searches(ev.factors, gain, zeros, poles, None)[1]
    lo, hi = (b[search.n_gain :] / (2 * np.pi) for b in search.brackets[:2])
    assert np.any((lo <= zero_hz) & (zero_hz <= hi))  # the jump is bracketed
    m = ev(gain, zeros, poles)
    phase_hz = m.crossings.freq_hz[m.crossings.kind == "phase"]
    assert phase_hz.size > 0 and not np.any(np.abs(phase_hz / zero_hz - 1) < 1e-6)


@pytest.mark.parametrize("loop", ["pade", "zoh"])
def test_a_bracket_across_a_hold_zero_is_split_not_refined(monkeypatch, loop):
    """Split at the hold's zeros, the jump's bracket costs one call of the exact response instead of a
    refinement that halves it call by call, and every figure and crossing is what refining it gave."""
    from compdesign import load_problem

    prob = load_problem("z")
    ev = Evaluator.for_problem(prob, "open", loop)
    gain, zeros, poles = prob.reference("open").arrays()
    calls = []
    responses = ev.loop.responses
    monkeypatch.setattr(ev.loop, "responses", lambda *a, **k: calls.append(1) or responses(*a, **k))
    split = ev(gain, zeros, poles)
    n_split = len(calls)
    monkeypatch.setattr(ev.loop, "axis_zeros", np.zeros(0))
    calls.clear()
    refined = ev(gain, zeros, poles)
    assert len(calls) > 3 * n_split  # 5 and 7 calls against 23 and 26
    for a, b in zip(_metrics_fields(split), _metrics_fields(refined)):
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=1e-12)
        else:
            assert np.array_equal(a, b)


@pytest.mark.parametrize("loop", ["pade", "zoh"])
def test_the_split_on_a_batch_of_plants_gives_what_refining_onto_the_jump_gave(loop):
    """Each bracket's row is its plant: L beside the zero comes from that row's plant (the delays turn
    ∠L there by up to 30 rad from plant to plant)."""
    from compdesign import load_problem

    prob = load_problem("z")
    values = {"actuator.delay_s": np.linspace(0.0005, 0.005, 12)}
    split = Evaluator.for_values(prob, "closed", loop, values)
    refined = Evaluator.for_values(prob, "closed", loop, values)
    refined.loop.axis_zeros = np.zeros(0)
    calls = []
    for ev in (split, refined):
        responses = ev.loop.responses
        ev.loop.responses = lambda *a, responses=responses, ev=ev, **k: calls.append(ev) or responses(*a, **k)
    a, b = split.population(prob.reference("closed")), refined.population(prob.reference("closed"))
    # a side kept by mistake would be refined onto the jump, as the unsplit brackets are
    assert 3 * calls.count(split) < calls.count(refined)
    assert a.crossings.row.size == b.crossings.row.size > 12
    for x, y in zip(_metrics_fields(a), _metrics_fields(b)):
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=1e-12)
        else:
            assert np.array_equal(x, y)


def test_splitting_at_an_axis_zero_keeps_a_crossover_on_each_side():
    """L(ω) = (ω − ω0)·e^{jθ(ω)} with θ rising from 0 at c1 < ω0 to π at c2 > ω0: one bracket holds the
    zero and a crossover on each side of it (L real and negative at c1 and c2), which the split finds;
    with θ constant the bracket is the jump alone, and nothing is left of it."""
    w0, c1, c2 = 100.0, 99.0, 101.5
    lo, hi = np.array([98.0]), np.array([102.0])
    rising, flat = (lambda w: np.pi * (w - c1) / (c2 - c1)), (lambda w: 0.5 + 0 * w)
    for theta, roots in ((rising, [c1, c2]), (flat, [])):

        def exact(rows, w, theta=theta):
            return (w - w0) * np.exp(1j * theta(w))

        def sine(sel, w, exact=exact):
            v = exact(sel, w)
            return v.imag / np.abs(v)

        f_lo, f_hi = sine(None, lo), sine(None, hi)
        assert f_lo * f_hi < 0 and exact(None, lo).real < 0  # a phase bracket as the search makes it
        search = metrics.CrossingSearch(np.array([0]), 0, (lo, hi, f_lo, f_hi))
        split = search.split_at_axis_zeros(np.array([w0]), exact)
        assert split.rows.tolist() == [0] * len(roots)
        np.testing.assert_allclose(refine_roots(sine, *split.brackets), roots, rtol=1e-12)


def test_a_few_brackets_refine_in_python_floats_to_the_vectorised_bits(monkeypatch):
    """:func:`metrics._refine_few` (at most ``REFINE_FEW`` brackets) takes the vectorised steps' values
    to the bit: on curved functions where Illinois steps, probes and a root on a bracket's end all occur."""
    rng = np.random.default_rng(5)
    targets = 10 ** rng.uniform(-1, 3, 4)
    lo, hi = targets * (1 - rng.uniform(0.001, 0.05, 4)), targets * (1 + rng.uniform(0.001, 0.05, 4))
    hi[3] = targets[3]  # a root on the bracket's end: h(hi) = 0 ends it at once

    def h(sel, w):
        u = np.log(w / targets[sel])
        return u + 40 * u**2 + 900 * u**3  # increasing: one root, at the target

    idx = np.arange(4)
    h_lo, h_hi = h(idx, lo), h(idx, hi)
    assert h_hi[3] == 0
    calls = []

    def counting(sel, w):
        calls.append(sel.size)
        return h(sel, w)

    few = refine_roots(counting, lo, hi, h_lo, h_hi)
    assert len(calls) >= 3  # more than one step with probes
    monkeypatch.setattr(metrics, "REFINE_FEW", 0)
    assert np.array_equal(few, refine_roots(h, lo, hi, h_lo, h_hi))
    np.testing.assert_allclose(few, targets, rtol=1e-12)
