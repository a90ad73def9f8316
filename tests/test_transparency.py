"""The impedance transparency Z_t/Z_e against an independent time-domain simulation.

The oracle below shares no code with compdesign: its own state equations of the
manipulator and human (eqs. 2-1 to 2-3, with the voluntary motion's derivative taken
from an oscillator state), the matrix exponential over each sample (split at the
fractional delay), the compensator and PI as scipy.signal Tustin sections run as
difference equations, and the environment force from the sampled position. The
periodic steady state under x_hv = sin(ωt) is found by shooting: the monodromy
matrix over one period is built by simulating the basis vectors, and the
simulation is then run from its fixed point. The ratio of the single-bin DFTs of
the sampled F_h and x_m over that period is what a spectral estimate converges to.
"""

import json

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from compdesign import Compensator, evaluate, load_problem
from compdesign.analysis.evaluation import Evaluator
from compdesign.analysis.loops import HapticLoop

# --------------------------------------------------------------------------- the oracle


def _values(problem) -> dict:
    h, m, a = problem.human, problem.manipulator, problem.actuator
    return {
        "Ma": h.Ma,
        "ba": h.ba,
        "ka": h.ka,
        "bf": h.bf,
        "kf": h.kf,
        "Mm": m.Mm,
        "bm": m.bm,
        "bandwidth_hz": a.bandwidth_hz,
        "delay_s": a.delay_s,
        "force_gain": a.force_gain,
        "Ze": problem.Ze,
        "Kp": problem.Kp,
        "Ki": problem.Ki,
        "T": problem.T,
    }


def _plant(p: dict, omega: float):
    """ẋ = A x + B u for x = [x_m, v_m, x_h, v_h, (f_a), sin ωt, cos ωt]; rows of F_h and x_m."""
    lag = np.isfinite(p["bandwidth_hz"])
    n = 5 if lag else 4
    s_i, c_i = n, n + 1
    a = np.zeros((n + 2, n + 2))
    b = np.zeros((n + 2, 1))
    f_h = np.zeros(n + 2)
    f_h[:4] = [p["kf"], p["bf"], -p["kf"], -p["bf"]]  # eq. 2-1
    a[0, 1] = a[2, 3] = 1.0
    a[1] = -f_h / p["Mm"]  # eq. 2-2: Mm·a_m = F_a − bm·v_m − F_h
    a[1, 1] -= p["bm"] / p["Mm"]
    a[3] = f_h / p["Ma"]  # eq. 2-3 with x_hv = sin ωt, ẋ_hv = ω cos ωt
    a[3, 3] -= p["ba"] / p["Ma"]
    a[3, 2] -= p["ka"] / p["Ma"]
    a[3, c_i] += p["ba"] * omega / p["Ma"]
    a[3, s_i] += p["ka"] / p["Ma"]
    if lag:
        w_a = 2 * np.pi * p["bandwidth_hz"]
        a[1, 4] = 1.0 / p["Mm"]
        a[4, 4] = -w_a
        b[4, 0] = w_a * p["force_gain"]
    else:
        b[1, 0] = p["force_gain"] / p["Mm"]
    a[s_i, c_i], a[c_i, s_i] = omega, -omega
    pos = np.zeros(n + 2)
    pos[0] = 1.0
    return a, b, f_h, pos, [s_i, c_i]


def _step(a, b, h):
    dim = a.shape[0]
    block = np.zeros((dim + 1, dim + 1))
    block[:dim, :dim], block[:dim, dim:] = a * h, b * h
    e = scipy.linalg.expm(block)
    return e[:dim, :dim], e[:dim, dim:]


def _tustin(zeros, poles, T):
    """First-order Tustin sections (b0, b1, a1) of ∏(s + z)/(s + p)."""
    out = []
    for z, p in zip(zeros, poles):
        bz, az = scipy.signal.bilinear([1.0, z], [1.0, p], 1 / T)
        out.append((bz[0] / az[0], bz[1] / az[0], az[1] / az[0]))
    return out


def sampled_data_ratio(p: dict, arch: str, comp: Compensator, f_hz: float) -> tuple[complex, complex]:
    """Steady-state amplitudes of the sampled F_h and x_m under x_hv = sin(2π f t), f = 1/(N·T)."""
    T = p["T"]
    N = int(round(1 / (f_hz * T)))
    assert abs(N * T * f_hz - 1) < 1e-12
    a, b, f_h, pos, osc = _plant(p, 2 * np.pi * f_hz)
    k = int(np.floor(p["delay_s"] / T + 1e-9))
    alpha = p["delay_s"] / T - k
    first = _step(a, b, alpha * T) if alpha > 1e-12 else None
    last = _step(a, b, (1 - alpha) * T)
    sections = _tustin(comp.zeros, comp.poles, T)
    bp, ap = scipy.signal.bilinear([p["Kp"], p["Ki"]], [1.0, 0.0], 1 / T)
    n_p, n_s, n_i = a.shape[0], len(sections), 1 if arch == "closed" else 0
    dim = n_p + n_s + n_i + k + 1  # plant, sections, PI, command history u[n-1] … u[n-k-1]

    def step(X):
        X = X.copy()
        y_f, y_x = f_h @ X[:n_p], pos @ X[:n_p]
        v = comp.gain * p["Ze"] * y_x  # C(Z_e·x_m), section by section (DF2T)
        for i, (b0, b1, a1) in enumerate(sections):
            out = b0 * v + X[n_p + i]
            X[n_p + i] = b1 * v - a1 * out
            v = out
        u = -v  # the environment force opposes the motion
        if arch == "closed":  # PI on the force error F_d − F_h
            e = u - y_f
            out = bp[0] / ap[0] * e + X[n_p + n_s]
            X[n_p + n_s] = bp[1] / ap[0] * e - ap[1] / ap[0] * out
            u = out
        hist = np.concatenate([u[None], X[n_p + n_s + n_i :]])  # hist[j] = u[n − j]
        xp = X[:n_p]
        if first is not None:  # u[n−k−1] until the fractional delay has passed, then u[n−k]
            xp = first[0] @ xp + first[1] @ hist[k + 1][None]
        xp = last[0] @ xp + last[1] @ hist[k][None]
        X[:n_p] = xp
        X[n_p + n_s + n_i :] = hist[: k + 1]
        return X, (y_f, y_x)

    monodromy = np.eye(dim)
    for _ in range(N):
        monodromy, _ = step(monodromy)
    rest = [i for i in range(dim) if i not in osc]
    o0 = np.array([0.0, 1.0])
    X = np.zeros(dim)
    X[osc] = o0
    X[rest] = np.linalg.solve(np.eye(len(rest)) - monodromy[np.ix_(rest, rest)], monodromy[np.ix_(rest, osc)] @ o0)
    start = X.copy()
    samples = []
    for _ in range(N):
        X, y = step(X)
        samples.append(y)
    assert np.max(np.abs(X - start)) <= 1e-9 * np.max(np.abs(start))  # periodic indeed
    dft = np.exp(-2j * np.pi * np.arange(N) / N) @ np.array(samples)
    return complex(dft[0]), complex(dft[1])


def continuous_ratio(p: dict, arch: str, comp: Compensator, f_hz: float) -> tuple[complex, complex]:
    """The same for the continuous loop (continuous C and PI, no hold, no delay), by expm over the period."""
    assert p["delay_s"] == 0
    omega = 2 * np.pi * f_hz
    a, b, f_h, pos, osc = _plant(p, omega)
    num, den = np.poly([-z for z in comp.zeros]) * comp.gain, np.poly([-q for q in comp.poles])
    ac, bc, cc, dc = (
        scipy.signal.tf2ss(num, den)
        if comp.zeros
        else (np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[comp.gain]]))
    )
    n_p, n_c = a.shape[0], ac.shape[0]
    n_i = 1 if arch == "closed" else 0
    dim = n_p + n_c + n_i
    acl = np.zeros((dim, dim))
    acl[:n_p, :n_p] = a
    # v = C(Z_e·x_m): xc' = ac xc + bc Ze x_m, v = cc xc + dc Ze x_m; F_d = −v
    acl[n_p : n_p + n_c, :n_p] = bc @ (p["Ze"] * pos[None])
    acl[n_p : n_p + n_c, n_p : n_p + n_c] = ac
    v_row = np.concatenate([dc[0, 0] * p["Ze"] * pos, cc[0], np.zeros(n_i)])
    if arch == "open":
        u_row = -v_row
    else:  # xi' = F_d − F_h, u = Kp (F_d − F_h) + Ki xi
        err = -v_row - np.concatenate([f_h, np.zeros(n_c + n_i)])
        acl[-1] = err
        u_row = p["Kp"] * err
        u_row[-1] += p["Ki"]
    acl[:n_p] += b @ u_row[None]
    N = 64
    period = 1 / f_hz
    step = scipy.linalg.expm(acl * period / N)
    monodromy = np.linalg.matrix_power(step, N)
    rest = [i for i in range(dim) if i not in osc]
    X = np.zeros(dim)
    X[osc] = [0.0, 1.0]
    X[rest] = np.linalg.solve(np.eye(len(rest)) - monodromy[np.ix_(rest, rest)], monodromy[np.ix_(rest, osc)] @ X[osc])
    samples = []
    for _ in range(N):
        samples.append((f_h @ X[:n_p], pos @ X[:n_p]))
        X = step @ X
    dft = np.exp(-2j * np.pi * np.arange(N) / N) @ np.array(samples)
    return complex(dft[0]), complex(dft[1])


def _model(problem, arch, kind, comp, f_hz):
    loop = HapticLoop.from_problem(problem, arch, kind)
    omega = 2 * np.pi * np.array([[f_hz]])
    return complex(loop.transparency_response("impedance", omega, *comp.arrays())[0, 0]), complex(
        loop.force_position_ratio(omega, *comp.arrays())[0, 0]
    )


CASES = [
    ("phi", [], "open", None),
    ("phi", [], "closed", "reference"),
    ("phi", [], "open", "reference"),
    ("y", [], "closed", "reference"),
    ("y", [], "open", None),
    ("y", ["actuator.delay_s=0.0044"], "closed", "reference"),  # a fractional-sample delay
    ("z", [], "open", "reference"),
]
FREQS_HZ = (0.5, 2.0, 10.0, 50.0, 250.0)  # whole samples per period at 1 kHz


@pytest.mark.parametrize("axis,overrides,arch,which", CASES)
def test_sampled_data_impedance_equals_time_domain_simulation(axis, overrides, arch, which):
    problem = load_problem(axis, overrides)
    comp = problem.reference(arch) if which else Compensator(1.0)
    for f in FREQS_HZ:
        y_f, y_x = sampled_data_ratio(_values(problem), arch, comp, f)
        transparency, ratio = _model(problem, arch, "discrete", comp, f)
        assert abs(y_f / y_x / ratio - 1) < 1e-6, (f, y_f / y_x, ratio)
        assert abs(-y_f / y_x / problem.Ze / transparency - 1) < 1e-6


@pytest.mark.parametrize(
    "axis,arch,which",
    [("phi", "open", None), ("phi", "closed", "reference"), ("y", "closed", "reference"), ("y", "open", "reference")],
)
def test_continuous_impedance_equals_time_domain_simulation(axis, arch, which):
    problem = load_problem(axis, ["actuator.delay_s=0"])
    comp = problem.reference(arch) if which else Compensator(1.0)
    for f in (0.3, 1.0, 7.0, 40.0):
        y_f, y_x = continuous_ratio(_values(problem), arch, comp, f)
        _, ratio = _model(problem, arch, "continuous", comp, f)
        assert abs(y_f / y_x / ratio - 1) < 1e-6, (f, y_f / y_x, ratio)


def test_open_loop_closed_form(phi):
    """Z_t = Z_e·C + Z_m on the continuous loop, F_h/x_m = −(Z_e·C + Z_m)."""
    comp = phi.reference("open")
    omega = 2 * np.pi * np.logspace(-2, 2.5, 40)
    s = 1j * omega
    c = comp.gain * np.prod([(s + z) / (s + p) for z, p in zip(comp.zeros, comp.poles)], axis=0)
    z_m = phi.manipulator.Mm * s**2 + phi.manipulator.bm * s
    loop = HapticLoop.from_problem(phi, "open", "continuous")
    ratio = loop.force_position_ratio(omega[None], *comp.arrays())[0]
    np.testing.assert_allclose(ratio, -(phi.Ze * c + z_m), rtol=1e-12)


def test_closed_loop_closed_form(phi):
    """Z_t = (C_m·C·Z_e + Z_m)/(1 + C_m) on the continuous loop."""
    comp = phi.reference("closed")
    omega = 2 * np.pi * np.logspace(-2, 2.5, 40)
    s = 1j * omega
    c = comp.gain * np.prod([(s + z) / (s + p) for z, p in zip(comp.zeros, comp.poles)], axis=0)
    cm = phi.Kp + phi.Ki / s
    z_m = phi.manipulator.Mm * s**2 + phi.manipulator.bm * s
    loop = HapticLoop.from_problem(phi, "closed", "continuous")
    t = loop.transparency_response("impedance", omega[None], *comp.arrays())[0]
    np.testing.assert_allclose(t * phi.Ze, (cm * c * phi.Ze + z_m) / (1 + cm), rtol=1e-12)


# --------------------------------------------------------------------------- human (in)dependence
HUMANS = {
    "human.kf": [460.0, 4.6, 46.0],
    "human.Ma": [0.3, 3.25, 30.0],
    "human.ba": [93.0, 9.3, 930.0],
    "human.bf": [1.0, 98.0, 9.8],
    "human.ka": [4.3, 43.0, 0.43],
}


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_impedance_transparency_is_human_independent_on_continuous_loops(phi, arch):
    comp = phi.reference(arch)
    omega = 2 * np.pi * np.logspace(-2, np.log10(499), 300)
    for kind in ("continuous", "zoh", "pade"):
        nominal = HapticLoop.from_problem(phi, arch, kind).transparency_response(
            "impedance", omega[None], *comp.arrays()
        )
        people = HapticLoop.from_values(phi, arch, kind, {k: np.array(v) for k, v in HUMANS.items()})
        grid = np.broadcast_to(omega, (3, omega.size))
        imp = people.transparency_response("impedance", grid, *(np.repeat(x, 3, axis=0) for x in comp.arrays()))
        np.testing.assert_allclose(imp, np.broadcast_to(nominal, imp.shape), rtol=1e-9)
        # the thesis's G_transp is not: it moves by more than 10 % for these humans
        thesis = people.transparency_response("thesis", grid, *(np.repeat(x, 3, axis=0) for x in comp.arrays()))
        assert np.max(np.abs(thesis[0] / thesis[2] - 1)) > 0.1


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_sampled_data_impedance_depends_on_the_human_only_through_aliasing(phi, arch):
    """On the exact discrete loop the held command's images reach the human: a small dependence."""
    comp = phi.reference(arch)
    omega = 2 * np.pi * np.logspace(-2, np.log10(499), 300)
    people = HapticLoop.from_values(phi, arch, "discrete", {k: np.array(v) for k, v in HUMANS.items()})
    grid = np.broadcast_to(omega, (3, omega.size))
    imp = people.transparency_response("impedance", grid, *(np.repeat(x, 3, axis=0) for x in comp.arrays()))
    change = np.abs(imp / imp[2] - 1)
    assert change[:, omega < 2 * np.pi * 10].max() < 1e-3
    assert 1e-9 < change.max() < 0.05


# --------------------------------------------------------------------------- bands
# phi, continuous loop, ±3 dB (certified band machinery)
IMPEDANCE_BANDS_HZ = {
    ("open", None): 0.63357,
    ("open", "reference"): 1.38372,
    ("closed", None): 1.31483,
    ("closed", "reference"): 1.19102,
}


@pytest.mark.parametrize("arch,which", list(IMPEDANCE_BANDS_HZ))
def test_impedance_bands_of_the_thesis_cases(phi, arch, which):
    comp = phi.reference(arch) if which else None
    ev = evaluate(phi, arch, comp, loops=("continuous", "discrete"), transparency="impedance")
    assert ev.verified
    cont = ev.loops["continuous"]
    assert cont.transparency == "impedance"
    assert cont.band_hz[0] == pytest.approx(IMPEDANCE_BANDS_HZ[(arch, which)], abs=1e-5)
    assert cont.bands["impedance"].band_hz[0] == cont.band_hz[0]
    assert cont.bands["thesis"].band_hz[0] > 1.9 * cont.band_hz[0]  # the thesis's band is wider in every case


def _brute_force_band(loop, definition, comp, f_min_hz, band_db, points=400_000):
    f = np.logspace(np.log10(f_min_hz), np.log10(0.5 / loop.T * (1 - 1e-6)), points)
    db = 20 * np.log10(np.abs(loop.transparency_response(definition, 2 * np.pi * f[None], *comp.arrays())[0]))
    out = np.flatnonzero(np.abs(db) > band_db)
    return (0.0 if out.size and out[0] == 0 else f[out[0]] if out.size else f[-1]), f


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_certified_impedance_band_matches_a_dense_scan(phi, arch, rng):
    ev = Evaluator.for_problem(phi, arch, "discrete", transparency="impedance")
    for _ in range(6):
        zeros, poles = np.exp(rng.uniform(0, np.log(2000), (2, 2)))
        gain = rng.uniform(0.8, 1.2) * np.prod(poles / zeros)  # DC inside the corridor
        comp = Compensator(float(gain), tuple(zeros), tuple(poles))
        band = float(ev(*comp.arrays()).band_hz[0])
        scan, f = _brute_force_band(ev.loop, "impedance", comp, phi.f_min_hz, phi.band_db)
        step = f[1] / f[0]
        assert scan / step <= band * (1 + 1e-9) and band <= scan * (1 + 1e-9), (comp, band, scan)
        assert band > 0 or scan == 0


def test_problem_level_responses_match_the_loop(phi):
    from compdesign.analysis.transparency import force_position_ratio, transparency_response

    comp = phi.reference("closed")
    f = np.array([0.3, 3.0, 30.0])
    for definition in ("thesis", "impedance"):
        loop = HapticLoop.from_problem(phi, "closed", "discrete")
        expected = loop.transparency_response(definition, 2 * np.pi * f[None], *comp.arrays())[0]
        np.testing.assert_array_equal(transparency_response(phi, "closed", "discrete", definition, f, comp), expected)
    imp = transparency_response(phi, "closed", "discrete", "impedance", f, comp)
    np.testing.assert_allclose(force_position_ratio(phi, "closed", "discrete", f, comp), -phi.Ze * imp, rtol=1e-14)


# --------------------------------------------------------------------------- interfaces
def test_evaluate_impedance_json_keeps_the_keys_and_names_the_definition(tmp_path):
    from helpers import run

    thesis = json.loads(
        run(
            "evaluate", "--axis", "phi", "--arch", "closed", "--compensator", "reference", "--json", cwd=tmp_path
        ).stdout
    )
    out = run(
        "evaluate",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--compensator",
        "reference",
        "--transparency",
        "impedance",
        "--json",
        "--plot",
        str(tmp_path / "t.png"),
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert set(thesis) == set(data) and set(thesis["transparency"]) == set(data["transparency"])
    assert set(thesis["loops"]["discrete"]) == set(data["loops"]["discrete"])
    assert data["transparency"]["definition"] == "impedance" and thesis["transparency"]["definition"] == "thesis"
    for kind, m in data["loops"].items():
        assert m["band_hz"] == m["bands"]["impedance"]["band_hz"]
        # the same band, its exit refined alone here and with the crossovers there: equal to rounding
        assert thesis["loops"][kind]["band_hz"] == pytest.approx(m["bands"]["thesis"]["band_hz"], rel=1e-12)
    assert data["transparency"]["band_hz"] == pytest.approx(1.19238, abs=1e-4)
    assert data["loops"]["continuous"]["band_hz"] == pytest.approx(
        IMPEDANCE_BANDS_HZ[("closed", "reference")], abs=1e-5
    )
    assert (tmp_path / "t.png").stat().st_size > 0
    text = run(
        "evaluate",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--compensator",
        "reference",
        "--transparency",
        "impedance",
        cwd=tmp_path,
    ).stdout
    assert "thesis Hz" in text and "imped. Hz" in text and "1.191<" in text


def test_symbolic_impedance_factors_match_the_numeric_ones():
    casadi = pytest.importorskip("casadi")
    from compdesign.optimize.backends.casadi import SymbolicLoop
    from compdesign.optimize.spec import DesignSpec

    for axis in ("phi", "y"):
        problem = load_problem(axis)
        for arch in ("open", "closed"):
            for kind in ("continuous", "zoh", "discrete"):
                spec = DesignSpec.from_problem(problem, arch, loop=kind, transparency="impedance")
                loop = HapticLoop.from_problem(problem, arch, kind)
                sym = SymbolicLoop(loop, spec)
                fn, par = sym.impedance_function(casadi), sym.parameters()[0]
                omega = 2 * np.pi * np.array([0.1, 3.0, 40.0, 300.0])
                a, _, b = loop.transparency_factors("impedance", omega[None])
                values = np.array([[float(v) for v in fn(w, par)] for w in omega])
                np.testing.assert_allclose(values[:, 0] + 1j * values[:, 1], a[0], rtol=1e-10)
                np.testing.assert_allclose(values[:, 2] + 1j * values[:, 3], b[0], rtol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("arch,target_hz", [("closed", 6.3), ("open", 2.4)])
def test_impedance_design_reaches_the_target_and_is_verified(phi, arch, target_hz):
    from compdesign.optimize import design

    result = design(phi, arch, transparency="impedance")
    assert result.verified and result.status == "optimal"
    assert result.spec.loop == "continuous"
    cont = result.evaluation.loops["continuous"]
    assert cont.transparency == "impedance"
    assert cont.band_hz[0] >= target_hz
    assert result.band_hz >= target_hz  # the exact discrete loop, verification grid
    assert result.verification["bands_hz"]["thesis"] < 1.0  # the objectives pull apart


def test_sweep_tabulates_both_bands_and_the_impedance_band_barely_moves(tmp_path, phi):
    import pyarrow.parquet as pq

    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges
    from compdesign.sweep.run import sweep_evaluate
    from compdesign.sweep.scheduler import Execution

    rng = load_ranges("thesis-neighbourhood", SWEEPABLE)
    space = SampleSpace(rng.name, rng.parameters, "sobol", 64, 3)
    out = tmp_path / "s.parquet"
    summary = sweep_evaluate(
        phi,
        "closed",
        phi.reference("closed"),
        space,
        out,
        execution=Execution(workers=1),
        plot=False,
        transparency="impedance",
    )
    table = pq.read_table(out)
    cols = {name: table.column(name).to_numpy() for name in table.column_names}
    np.testing.assert_array_equal(cols["band_hz"], cols["band_impedance_hz"])
    assert summary["definition"]["transparency"] == "impedance"
    assert {"band_thesis_hz", "band_impedance_hz"} <= set(summary["metrics"])
    # exact discrete loop: the held command's images are all that reach the human
    imp, thesis = cols["band_impedance_hz"], cols["band_thesis_hz"]
    assert np.ptp(imp) / np.median(imp) < 1e-3
    assert np.ptp(thesis) / np.median(thesis) > 0.5
