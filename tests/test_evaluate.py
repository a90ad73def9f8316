"""Seed values pinned, batch kernel properties, grid invariance."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compdesign import evaluate, evaluate_batch
from compdesign.analysis.evaluation import Evaluator
from compdesign.studies.reproduce import THESIS_CASES, reproduce

# Our figures for the thesis's cases (physical plant; see test_plant's D note), and the
# figures docs/references.md §1 quotes: band 1.3/4.6/4.5/35.6 Hz, PM 50.7/85/91.3/119.2°
# (with the printed D) and discrete GM 46.7/46.6/46.1/42.7 dB.
PINNED = {
    #     band_hz (cont.), pm_deg (cont.), gm_db (discrete)
    "A": (1.288, 50.40, 46.66),
    "B": (4.587, 84.82, 46.57),
    "C": (4.480, 91.28, 46.10),
    "D": (35.63, 119.12, 42.67),
}


def test_seed_cases_reproduce_within_tolerance(phi):
    rows = reproduce(phi)
    assert [r["case"] for r in rows] == ["A", "B", "C", "D"]
    for r in rows:
        assert r["pass"], r
        assert r["verified"]
        band, pm, gm = PINNED[r["case"]]
        assert r["ours"]["band_hz"] == pytest.approx(band, abs=0.01)
        assert r["ours"]["pm_deg"] == pytest.approx(pm, abs=0.01)
        assert r["ours"]["gm_db"] == pytest.approx(gm, abs=0.01)


def test_seed_text_facts(phi):
    """Infinite continuous GM in every case; discrete PM equal to continuous within 0.5°."""
    for case in THESIS_CASES:
        comp = phi.reference(case.arch) if case.compensated else None
        ev = evaluate(phi, case.arch, comp)
        assert np.isinf(ev.loops["continuous"].gm_db[0])
        assert ev.loops["discrete"].pm_deg[0] == pytest.approx(ev.loops["continuous"].pm_deg[0], abs=0.5)
        assert all(ev.loops[k].stable[0] for k in ev.loops)


def test_batch_equals_one_by_one(phi, rng):
    gains = 10 ** rng.uniform(-1, 1, 20)
    zeros = 10 ** rng.uniform(-0.5, 3, (20, 2))
    poles = 10 ** rng.uniform(-0.5, 3, (20, 2))
    for loop in ("continuous", "pade", "discrete"):
        batch = evaluate_batch(phi, "closed", gains, zeros, poles, loop=loop)
        for b in range(20):
            one = evaluate_batch(phi, "closed", gains[b : b + 1], zeros[b : b + 1], poles[b : b + 1], loop=loop)
            for name in ("band_hz", "gm_db", "pm_deg", "stable"):
                a, o = getattr(batch, name)[b], getattr(one, name)[0]
                assert a == o or np.isclose(a, o, rtol=1e-12), (loop, name, a, o)


comps = st.tuples(
    st.floats(0.05, 20.0),
    st.lists(st.floats(0.3, 1500.0), min_size=2, max_size=2),
    st.lists(st.floats(0.3, 1500.0), min_size=2, max_size=2),
)


@settings(max_examples=40, deadline=None)
@given(comp=comps, k=st.floats(0.1, 10.0), arch=st.sampled_from(["open", "closed"]))
def test_gain_scaling_shifts_every_gm(phi, comp, k, arch):
    g, z, p = comp
    base = evaluate_batch(phi, arch, [g], [z], [p], loop="discrete")
    scaled = evaluate_batch(phi, arch, [g * k], [z], [p], loop="discrete")
    gm0 = sorted(c["gm_db"] for c in base.crossings.for_row(0) if c["type"] == "phase")
    gm1 = sorted(c["gm_db"] for c in scaled.crossings.for_row(0) if c["type"] == "phase")
    assert len(gm0) == len(gm1)
    np.testing.assert_allclose(gm1, np.array(gm0) - 20 * np.log10(k), atol=1e-7)


@settings(max_examples=25, deadline=None)
@given(comp=comps, arch=st.sampled_from(["open", "closed"]), loop=st.sampled_from(["continuous", "discrete"]))
def test_figures_are_invariant_under_grid_refinement(phi, comp, arch, loop):
    g, z, p = comp
    coarse = Evaluator.for_problem(phi, arch, loop, 100)([g], [z], [p])
    fine = Evaluator.for_problem(phi, arch, loop, 2000)([g], [z], [p])
    assert coarse.band_hz[0] == pytest.approx(fine.band_hz[0], rel=1e-8)
    for name in ("gm_db", "pm_deg"):
        a, b = getattr(coarse, name)[0], getattr(fine, name)[0]
        assert (np.isinf(a) and np.isinf(b)) or a == pytest.approx(b, abs=1e-7)
    assert len(coarse.crossings.row) == len(fine.crossings.row)


def test_uncompensated_dc_and_band_definition(phi):
    ev = evaluate_batch(phi, "closed", [1.0], np.zeros((1, 0)), np.zeros((1, 0)), loop="continuous")
    assert ev.dc_db[0] == pytest.approx(0.0, abs=1e-6)
    # a gain of 10 dB puts DC outside the ±3 dB corridor: band 0
    ev = evaluate_batch(phi, "closed", [10**0.5], np.zeros((1, 0)), np.zeros((1, 0)), loop="continuous")
    assert ev.band_hz[0] == 0.0
    assert not ev.capped[0]


def test_band_is_capped_at_nyquist(phi):
    """A pure environment (transparency identically 1) reaches the Nyquist cap."""
    flat = phi.with_overrides(
        ["human.kf=1e7", "human.bf=1e5", "manipulator.Mm=1e-4", "manipulator.bm=1e-4"]
    )  # range ends
    ev = evaluate_batch(flat, "open", [1.0], np.zeros((1, 0)), np.zeros((1, 0)), loop="continuous")
    assert ev.capped[0]
    assert ev.band_hz[0] == pytest.approx(flat.nyquist_hz)


def test_unstable_loop_is_flagged(phi):
    ev = evaluate_batch(phi, "closed", [300.0], np.zeros((1, 0)), np.zeros((1, 0)), loop="discrete")
    assert not ev.stable[0]
    assert ev.abscissa[0] > 1


def test_evaluation_json_shape(phi):
    d = evaluate(phi, "closed", phi.reference("closed")).to_dict("phi")
    assert set(d) >= {"axis", "arch", "compensator", "transparency", "loops"}
    assert set(d["loops"]) == {"continuous", "pade", "discrete"}
    assert d["loops"]["continuous"]["gm_db"] is None  # infinite margin → null
    for m in d["loops"].values():
        assert set(m) >= {"gm_db", "pm_deg", "gm_hz", "pm_hz", "stable", "crossings"}


def test_repeated_evaluate_builds_no_evaluator(phi, monkeypatch):
    # both grids' evaluators are cached per problem, arch, loop and definition
    comp = phi.reference("closed")
    first = evaluate(phi, "closed", comp)
    built = []
    init = Evaluator.__init__

    def counting(self, *args, **kwargs):
        built.append(args)
        init(self, *args, **kwargs)

    monkeypatch.setattr(Evaluator, "__init__", counting)
    again = evaluate(phi, "closed", comp)
    assert built == []
    assert again.to_dict("phi") == first.to_dict("phi")
    assert again.verified
