"""The virtual environment Ze + Be·s: problem files, every loop kind, casadi, sweeps, export."""

import json

import control as ct
import numpy as np
import pytest
from helpers import run

from compdesign import CompdesignError, load_problem, to_control
from compdesign._util import to_json
from compdesign.analysis.loops import LOOP_KINDS, HapticLoop
from compdesign.export import coefficients as co
from compdesign.export.formats import realise
from compdesign.optimize.result import finalize
from compdesign.optimize.spec import DesignSpec
from compdesign.optimize.stored import read_design

OMEGA = np.geomspace(0.05, 3000.0, 40)[None, :]


@pytest.fixture(scope="module")
def damped():
    return load_problem("phi", ["environment.Be=3.5"])


def test_damping_defaults_to_zero_and_is_validated(phi):
    assert phi.Be == 0.0 and phi.to_dict()["environment"]["Be"] == 0.0
    assert load_problem("phi", ["environment.Be=-2"]).Be == -2.0  # an active (negative) damper is allowed
    with pytest.raises(CompdesignError, match="environment.Be: must be a finite number"):
        load_problem("phi", ["environment.Be=inf"])


@pytest.mark.parametrize("kind", LOOP_KINDS)
@pytest.mark.parametrize("arch", ["open", "closed"])
def test_loop_is_linear_in_the_environment(phi, damped, arch, kind):
    """L(Ze, Be) = L(Ze, 0) + Be·s_e·L(1, 0)/1 with s_e = s, or (1 − z⁻¹)/T on the discrete loop."""
    comp = phi.reference(arch)
    spring = HapticLoop.from_problem(phi, arch, kind)
    loop = HapticLoop.from_problem(damped, arch, kind)
    t0, l0 = spring.responses(OMEGA, *comp.arrays())
    t1, l1 = loop.responses(OMEGA, *comp.arrays())
    x = np.exp(1j * OMEGA * phi.T) if kind == "discrete" else 1j * OMEGA
    s_e = (1 - 1 / x) / phi.T if kind == "discrete" else x
    np.testing.assert_allclose(t1, t0, rtol=1e-13)  # the transparency does not see the environment
    np.testing.assert_allclose(l1, l0 * (1 + damped.Be * s_e / phi.Ze), rtol=1e-10)


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_continuous_stability_with_damping_matches_python_control(damped, arch):
    """Eigenvalues of the damped loop against python-control's feedback of to_control's L."""
    comp = damped.reference(arch)
    for gain in (0.5, 5.0, 50.0):
        c = type(comp)(comp.gain * gain, comp.zeros, comp.poles)
        loop = to_control(damped, arch, c)["loop"]
        expected = np.max(ct.feedback(loop, 1).poles().real) < 0
        stable, _ = HapticLoop.from_problem(damped, arch, "continuous").stability(*c.arrays())
        assert stable[0] == expected


def test_casadi_factors_follow_the_environment(damped):
    ca = pytest.importorskip("casadi")
    from compdesign.optimize.backends.casadi import SymbolicLoop

    for kind in ("zoh", "discrete"):
        loop = HapticLoop.from_problem(damped, "closed", kind)
        fn = SymbolicLoop(loop, DesignSpec.from_problem(damped, "closed")).function(ca)
        par = SymbolicLoop(loop, DesignSpec.from_problem(damped, "closed")).parameters()[0]
        for w in (0.3, 40.0, 900.0):
            _, re, im, _ = (float(v) for v in fn(w, par))
            expected = loop.factors(np.array([[w]]))[1][0, 0]
            assert re + 1j * im == pytest.approx(expected, rel=1e-9)


def test_sweep_over_environment_damping(tmp_path):
    out = run(
        "sweep",
        "evaluate",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--compensator",
        "reference",
        "--grid",
        "environment.Be=-1:3:5:lin",
        "--workers",
        "1",
        "--no-plot",
        "--json",
        "--out",
        str(tmp_path / "be.parquet"),
    )
    assert out.returncode == 0, out.stderr
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "be.parquet").to_pydict()
    assert table["environment.Be"] == [-1.0, 0.0, 1.0, 2.0, 3.0]
    assert len(set(np.round(table["gm_db"], 9))) > 1  # the damping moves the margins


def test_export_writes_the_environment_taps(damped, tmp_path):
    spec = DesignSpec.from_problem(damped, "closed")
    comp = damped.reference("closed")
    result = finalize(damped, "phi", spec, "auto", spec.theta(comp), {}, {})
    path = tmp_path / "phi-closed.json"
    path.write_text(to_json(result.to_dict()) + "\n")
    export = realise(read_design(json.loads(path.read_text()), str(path)))
    env = export.to_dict()["environment"]
    T = damped.T
    assert env["Be"] == 3.5 and env["taps"] == [damped.Ze + 3.5 / T, -3.5 / T]
    assert env["taps_f32"] == [float(np.float32(v)) for v in env["taps"]]
    assert co.environment_values(np.array(env["taps"]), T) == pytest.approx((damped.Ze, 3.5), rel=1e-12)
    assert export.verification["float32"]["realised"]["environment_damping"] == pytest.approx(3.5, rel=1e-6)


def test_virtual_walls_range_spans_stiffness_and_damping(phi):
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import load_ranges

    rng = load_ranges("virtual-walls", SWEEPABLE)
    params = {p.key: p for p in rng.parameters}
    assert set(params) == {"environment.Ze", "environment.Be"}
    assert params["environment.Ze"].low <= phi.Ze < params["environment.Ze"].high
    assert params["environment.Be"].distribution == "uniform" and params["environment.Be"].low == 0.0
    assert all(p.source for p in rng.parameters)


@pytest.mark.slow
def test_design_for_a_range_of_virtual_walls(tmp_path):
    """One compensator for every wall of virtual-walls: margins and stability on each, fresh walls verified."""
    out = run(
        "design",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--robust",
        "virtual-walls",
        "--scenarios",
        "32",
        "--out",
        str(tmp_path),
        "--no-plot",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    rob = data["robust"]
    assert rob["range"] == "virtual-walls" and data["verified"]
    assert rob["design_scenarios"]["fraction_meeting_constraints"] == 1.0
    assert rob["fresh_sample"]["fraction_meeting_constraints"] == 1.0
    assert data["zwidth"]["k_max_at_zero_damping"] > 1000.0  # the stiffest wall of the range, with margin
