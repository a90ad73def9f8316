"""Z-width against its oracles: Colgate & Schenkel's passivity bound, an independent
stability bisection on python-control's sampled-data loop, and monotonicity in physical damping."""

import json
from pathlib import Path

import control as ct
import numpy as np
import pytest
from helpers import MACHINE_PATH, run

from compdesign import Compensator
from compdesign.analysis.loops import HapticLoop, LoopConstants
from compdesign.model.plant import PlantParameters, force_input_plant
from compdesign.studies.zwidth import NO_HUMAN, passive_check, zwidth

DAMPING = np.linspace(-5.0, 50.0, 56)


def mass_damper(phi, bm: float):
    """A pure mass–damper device: no compensator, no force loop (open), no human."""
    return phi.with_overrides([f"manipulator.bm={bm}"])


@pytest.mark.parametrize("bm", [20.0, 60.0])
def test_passive_boundary_is_colgate_schenkel(phi, bm):
    """K_max(B) = 2(b − |B|)/T within 1 % on the whole grid; nothing is passive where |B| ≥ b."""
    prob = mass_damper(phi, bm)
    r = zwidth(prob, "open", None, DAMPING, criterion="passive", humans=NO_HUMAN, human="none")
    bound = 2 * (bm - np.abs(DAMPING)) / prob.T
    inside = bound > 0
    assert inside.sum() >= 10
    np.testing.assert_allclose(r.k_max_n_per_m[inside], bound[inside], rtol=0.01)
    assert np.all(np.isnan(r.k_max_n_per_m[~inside]))
    assert r.verified.all() and r.k_max_at_zero_damping == pytest.approx(2 * bm / prob.T, rel=0.01)
    # both sides of the supremum, with the criterion itself
    check = passive_check(HapticLoop(_no_human(prob), _constants(prob), prob.T, "open", "discrete"), Compensator(1.0))
    b = DAMPING[inside]
    assert check(0.99 * bound[inside], b).all()
    assert not check(1.01 * bound[inside], b).any()


def _no_human(prob):
    base = PlantParameters.from_problems([prob])
    return PlantParameters(**{**base.__dict__, "kf": np.zeros(1), "bf": np.zeros(1)})


def _constants(prob):
    return LoopConstants(np.array([prob.Ze]), np.array([prob.Kp]), np.array([prob.Ki]))


def test_more_physical_damping_never_shrinks_the_passive_region(phi):
    grid = np.linspace(-20.0, 20.0, 21)
    comp = phi.reference("open")
    previous = None
    for bm in (2.0, 5.0, 10.0, 20.0, 40.0):
        r = zwidth(mass_damper(phi, bm), "open", comp, grid, criterion="passive", humans=NO_HUMAN)
        k = np.nan_to_num(r.k_max_n_per_m, nan=0.0)
        if previous is not None:
            assert np.all(k >= previous * (1 - 1e-6))
        previous = k
    assert previous.max() > 0


def independent_stability_limit(prob, arch: str, comp: Compensator, damping: float) -> float:
    """Bisection on the eigenvalues of the sampled-data loop built with python-control.

    The plant is discretised by python-control's ZOH (scipy), C and the PI loop by
    Tustin, the environment is K + B(1 − z⁻¹)/T, and the loop is closed in state space
    by ``control.feedback``.
    """
    T = prob.T
    p = force_input_plant(PlantParameters.from_problems([prob]))
    plant = ct.c2d(ct.ss(p.a[0], p.b[0], p.c[0], p.d[0]), T, "zoh")
    c_d = ct.tf([comp.gain], [1.0], T)  # c2d of a static gain would add a cancelling pole at z = 1
    for z, q in zip(comp.zeros, comp.poles):
        c_d = c_d * ct.c2d(ct.tf([1.0, z], [1.0, q]), T, "tustin")
    pi = ct.c2d(ct.tf([prob.Kp, prob.Ki], [1.0, 0.0]), T, "tustin") if arch == "closed" else ct.tf([1.0], [1.0], T)

    def stable(k: float) -> bool:
        env = ct.tf([k + damping / T, -damping / T], [1.0, 0.0], T)
        # u = −C_m·(F_h + Z_e·C·X_m) closed, u = −Z_e·C·X_m open; one C_m for both inputs
        force_weight = 1.0 if arch == "closed" else 0.0
        inner = ct.ss([], [], [], [[force_weight, 1.0]], T) * ct.append(ct.ss([], [], [], [[1.0]], T), ct.ss(env * c_d))
        loop = ct.feedback(plant, ct.ss(-pi) * inner, sign=1)
        return bool(np.max(np.abs(loop.poles())) < 1)

    lo, hi = 1e-2, 1e6
    assert stable(lo) and not stable(hi)
    while hi / lo > 1 + 1e-7:
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


@pytest.mark.parametrize(
    "arch,which,damping",
    [("closed", "reference", 0.0), ("closed", "none", 0.0), ("open", "reference", 0.0), ("closed", "reference", 10.0)],
)
def test_stable_limit_matches_an_independent_bisection(phi, arch, which, damping):
    comp = phi.reference(arch) if which == "reference" else Compensator(1.0)
    r = zwidth(phi, arch, comp if which == "reference" else None, np.array([damping]))
    expected = independent_stability_limit(phi, arch, comp, damping)
    assert r.bounded[0] and r.verified[0]
    assert r.k_max_n_per_m[0] == pytest.approx(expected, rel=1e-5)


def test_default_damping_changes_nothing(phi):
    """Be = 0 is the pure spring: same responses and the same stability as before."""
    loop = HapticLoop.from_problem(phi, "closed", "discrete")
    omega = np.geomspace(0.1, 3000.0, 50)[None, :]
    np.testing.assert_array_equal(loop.environment_response(omega), np.full((1, 50), phi.Ze))
    damped = loop.with_environment(np.array([phi.Ze]), np.array([1e-9]))
    g, z, p = phi.reference("closed").arrays()
    np.testing.assert_allclose(damped.stability(g, z, p)[1], loop.stability(g, z, p)[1], rtol=1e-9)


def test_cli_json_schema_and_files(tmp_path):
    out = run(
        "zwidth",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--compensator",
        "reference",
        "--compare",
        "none",
        "--damping",
        "-5:50:12",
        "--out",
        str(tmp_path),
        "--json",
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["criterion"] == "stable" and data["human"] == "nominal" and data["humans"] == 1
    assert [p["damping"] for p in data["boundary"]] == pytest.approx(list(np.linspace(-5, 50, 12)))
    assert all(isinstance(p["k_max"], float) for p in data["boundary"])
    assert data["k_max_at_zero_damping"] == pytest.approx(data["boundary"][1]["k_max"])
    assert data["area"] > 0 and data["verified"]
    assert len(data["compare"]) == 1 and data["compare"][0]["label"] == "no compensator"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "zwidth-phi-closed-stable-nominal.json",
        "zwidth-phi-closed-stable-nominal.png",
    ]
    assert json.loads((tmp_path / "zwidth-phi-closed-stable-nominal.json").read_text()) == data


def test_cli_device_alone_is_colgate_schenkel(tmp_path):
    out = run(
        "zwidth",
        "--axis",
        "phi",
        "--arch",
        "open",
        "--set",
        "manipulator.bm=2",
        "--human",
        "none",
        "--criterion",
        "passive",
        "--damping",
        "-3:3:7",
        "--out",
        "-",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    k = {p["damping"]: p["k_max"] for p in data["boundary"]}
    assert k[-3.0] is None and k[3.0] is None and k[2.0] is None
    assert k[1.0] == pytest.approx(2000.0, rel=1e-4) and k[0.0] == pytest.approx(4000.0, rel=1e-4)
    assert data["human"] == "none"


def test_cli_population_reports_how_many_humans():
    out = run(
        "zwidth",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--human",
        "thesis-neighbourhood",
        "--samples",
        "8",
        "--damping",
        "0:10:3",
        "--out",
        "-",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    nominal = json.loads(
        run("zwidth", "--axis", "phi", "--arch", "closed", "--damping", "0:10:3", "--out", "-", "--json").stdout
    )
    assert data["humans"] == 8 and data["human"] == "thesis-neighbourhood"
    assert data["k_max_at_zero_damping"] <= nominal["k_max_at_zero_damping"]  # the nominal is one of the 8


@pytest.mark.parametrize(
    "args, message",
    [
        (("--damping", "5:1:3"), "--damping 5:1:3: needs finite LOW < HIGH"),
        (("--damping", "x"), "--damping x: expected LOW:HIGH:N"),
        (("--criterion", "passive"), "--criterion passive: needs --arch open"),
        (("--human", "nobody"), "nobody"),
        (("--k-range", "5:1"), "--k-range 5:1: needs 0 < FLOOR < CEILING"),
        (("--compare", "missing.json"), "--compare missing.json: file not found"),
    ],
)
def test_cli_bad_input_exits_2(tmp_path, args, message):
    out = run("zwidth", "--axis", "phi", "--arch", "closed", *args, "--out", str(tmp_path))
    assert out.returncode == 2, out.stderr
    assert message in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_evaluate_and_design_report_the_stable_stiffness_limit(phi):
    out = run("evaluate", "--axis", "phi", "--arch", "closed", "--compensator", "reference")
    assert out.returncode == 0, out.stderr
    expected = zwidth(phi, "closed", phi.reference("closed"), np.array([0.0])).k_max_at_zero_damping
    assert f"largest stable stiffness at B = 0 with the nominal human {expected:.6g} N/m" in out.stdout


RESULTS = Path(__file__).resolve().parents[1] / "results"


@pytest.mark.parametrize("path", sorted(RESULTS.glob("zwidth-*.json")), ids=lambda p: p.stem)
def test_committed_zwidth_results_are_what_the_code_computes(phi, path):
    """Every outline of a committed Z-width file, recomputed (humans of a range: the nominal only, for speed)."""
    from compdesign.optimize.stored import read_design_file

    data = json.loads(path.read_text(encoding="utf-8"))
    assert data["provenance"]["code_modified"] is False
    assert not MACHINE_PATH.search(path.read_text(encoding="utf-8"))
    damping = np.array([p["damping"] for p in data["boundary"]])
    for run_ in [data, *data["compare"]]:
        comp = run_["compensator"]
        stem = run_["label"]
        if (RESULTS / f"{stem}.json").is_file():
            assert read_design_file(RESULTS / f"{stem}.json", "closed").compensator.to_dict() == comp
        comp = Compensator(**comp) if comp else None
        if data["humans"] == 1:
            fresh = zwidth(phi, data["arch"], comp, damping, data["criterion"])
            stored = np.array([np.nan if p["k_max"] is None else p["k_max"] for p in run_["boundary"]])
            np.testing.assert_allclose(fresh.k_max_n_per_m, stored, rtol=1e-6)
        assert run_["verified"]


def test_margins_boundary_agrees_with_the_evaluator_on_the_problem_itself(phi):
    """Just inside K_max the problem with that environment meets GM/PM on the exact loop, just outside it fails."""
    from compdesign import evaluate_batch

    comp = phi.reference("closed")
    r = zwidth(phi, "closed", comp, np.array([0.0, 2.0]), criterion="margins")
    assert r.bounded.all() and r.verified.all()
    for b, k in zip(r.damping_n_s_per_m, r.k_max_n_per_m):
        for factor, expected in ((0.999, True), (1.001, False)):
            prob = phi.with_overrides([f"environment.Ze={float(k * factor)!r}", f"environment.Be={float(b)!r}"])
            ev = evaluate_batch(prob, "closed", *comp.arrays(), loop="discrete")
            ok = ev.stable[0] and abs(ev.gm_db[0]) >= 10.0 and ev.pm_deg[0] >= 45.0
            assert ok == expected, (b, k, factor, ev.gm_db[0], ev.pm_deg[0])
