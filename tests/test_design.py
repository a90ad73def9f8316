"""Design: every backend on the shared reference problems, constraints, determinism, CLI."""

import json
import os
import pickle

import numpy as np
import pytest
from helpers import run

from compdesign import evaluate
from compdesign._util import ForkWorker, fork_workers, spare_core
from compdesign.optimize import design
from compdesign.optimize.backends import casadi
from compdesign.optimize.search import screen
from compdesign.optimize.spec import DesignSpec

#: best bands of six long differential-evolution runs, phi axis, default constraints
BEST_KNOWN_HZ = {"open": 11.25, "closed": 59.4}


def check_constraints(result):
    """Re-verify independently of the result's own flags, on the dense discrete grid."""
    spec = result.spec
    ev = evaluate(result.problem, spec.arch, result.compensator).loops["discrete"]
    assert ev.stable[0]
    assert abs(ev.gm_db[0]) >= spec.min_gm_db - 1e-9
    assert ev.pm_deg[0] >= spec.min_pm_deg - 1e-9
    if spec.max_gain_db is not None:
        w = np.logspace(-3, 7, 400001)
        c = result.compensator
        mag = np.abs(c.gain * np.prod([(1j * w + z) / (1j * w + p) for z, p in zip(c.zeros, c.poles)], axis=0))
        assert 20 * np.log10(mag.max()) <= spec.max_gain_db + 1e-9
    assert result.verified and result.status == "optimal"


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_auto_reaches_best_known_band(phi, arch):
    r = design(phi, arch)
    check_constraints(r)
    assert r.band_hz >= 0.99 * BEST_KNOWN_HZ[arch]
    # the band survives a 40× grid refinement: no gap between grid points was exploited
    assert r.evaluation.verified
    assert r.verification["band_hz"] == pytest.approx(r.evaluation.loops["discrete"].band_hz[0], rel=1e-6)


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_casadi_backend(phi, arch):
    r = design(phi, arch, backend="casadi")
    check_constraints(r)
    assert r.band_hz >= 0.99 * BEST_KNOWN_HZ[arch]
    assert r.solver["ipopt_iterations"] > 0


@pytest.mark.parametrize("arch", ["open", "closed"])
def test_cvxpy_backend_meets_its_constraints(phi, arch):
    r = design(phi, arch, backend="cvxpy")
    check_constraints(r)
    assert r.solver["convex_designs"] >= 1


def test_scipy_backend_short_run_meets_its_constraints(phi):
    from compdesign.optimize import result as result_mod
    from compdesign.optimize.backends import scipy as scipy_backend

    spec = DesignSpec.from_problem(phi, "closed")
    theta, stats = scipy_backend.run(phi, spec, popsize=10, maxiter=20)
    r = result_mod.finalize(phi, "phi", spec, "scipy", theta, stats, {})
    check_constraints(r)
    assert stats["generations"] <= 20


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["open", "closed"])
def test_scipy_backend_full_run(phi, arch):
    r = design(phi, arch, backend="scipy")
    check_constraints(r)
    assert r.band_hz >= 0.9 * BEST_KNOWN_HZ[arch]


def test_peak_gain_constraint_is_active_by_default(phi):
    r = design(phi, "closed")
    assert any(a.startswith("peak gain") for a in r.active)
    assert r.verification["peak_gain_db"] == pytest.approx(20.0, abs=0.01)
    loose = design(phi, "closed", max_gain_db=26.0)
    check_constraints(loose)
    assert loose.band_hz > r.band_hz


def test_tightened_phase_margin_binds(phi):
    """PM ≥ 130° binds without costing band; at 135° it costs most of it (phi, closed)."""
    base = design(phi, "closed")
    assert base.verification["pm_deg"] < 130
    r = design(phi, "closed", min_pm_deg=130.0)
    check_constraints(r)
    assert any(a.startswith("phase margin") for a in r.active)
    assert r.verification["pm_deg"] == pytest.approx(130.0 + r.spec.pm_guard_deg, abs=0.1)
    assert r.design_loop["band_hz"] <= base.design_loop["band_hz"] * (1 + 1e-6)
    tight = design(phi, "closed", min_pm_deg=135.0)
    check_constraints(tight)
    assert tight.band_hz < 0.5 * base.band_hz


def test_infeasible_request_is_never_a_success(phi):
    """A force loop unstable on its own (Kp = 2000 at 1 kHz): no outer compensator can stabilise it."""
    unstable = phi.with_overrides(["force_control.Kp=2000"])
    r = design(unstable, "closed")
    assert r.status == "infeasible"
    assert not r.verified
    assert not r.verification["checks"]["stable"]


def test_same_seed_same_design(phi):
    a = design(phi, "open", seed=3)
    b = design(phi, "open", seed=3)
    assert a.compensator == b.compensator


def test_result_json_holds_what_the_issue_lists(phi):
    d = design(phi, "open").to_dict()
    for key in (
        "compensator",
        "transparency",
        "loops",
        "verified",
        "constraints",
        "solver",
        "problem",
        "provenance",
        "verification",
        "active_constraints",
        "timings_s",
    ):
        assert key in d
    assert d["problem"]["hash"] == phi.hash
    assert d["provenance"]["dependencies"]["casadi"]
    json.dumps(d, allow_nan=False)


def test_provenance_versions_are_the_installed_ones():
    """The versions read from the wheels' folder names are the ones importlib.metadata reads."""
    from importlib import metadata

    from compdesign._util import _dist_version

    for name in ("control", "cvxpy", "casadi", "numpy", "python-dateutil"):  # a dash in the name: matplotlib needs it
        assert _dist_version(name) == metadata.version(name)
    assert _dist_version("no-such-distribution") is None


def test_cli_design_writes_result_and_plot(tmp_path):
    out = run("design", "--axis", "phi", "--arch", "open", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert "verification (exact discrete loop" in out.stdout and "PASS" in out.stdout
    data = json.loads((tmp_path / "phi-open.json").read_text())
    assert data["verified"] is True
    assert (tmp_path / "phi-open.png").stat().st_size > 10000
    again = run("design", "--axis", "phi", "--arch", "open", "--out", "-", "--json")
    assert json.loads(again.stdout)["compensator"] == data["compensator"]


def test_cli_infeasible_exits_3_and_writes_unverified(tmp_path):
    out = run(
        "design",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--set",
        "force_control.Kp=2000",
        "--out",
        str(tmp_path),
        "--no-plot",
    )
    assert out.returncode == 3
    assert "no design meets the constraints" in out.stderr and "stable" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    (written,) = tmp_path.glob("phi-closed-*.json")  # named by the modified problem's hash
    assert json.loads(written.read_text())["verified"] is False
    assert not (tmp_path / "phi-closed.json").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (("--backend", "magic"), "invalid choice"),
        (("--max-gain-db", "loud"), "--max-gain-db expects a number"),
        (("--sections", "0"), "--sections 0: must be in [1, 7]"),
        (("--loop", "pade"), "invalid choice"),
    ],
)
def test_cli_design_bad_flags(tmp_path, args, message):
    out = run("design", "--axis", "phi", "--arch", "open", "--out", str(tmp_path), *args)
    assert out.returncode == 2
    assert message in out.stderr
    assert list(tmp_path.iterdir()) == []


def test_parallel_multistart_is_the_serial_one_to_the_bit(phi, monkeypatch):
    """The IPOPT solves of each round shared with a forked worker: the same θ, figures, iteration
    counts and statuses, bit for bit; the worker is reaped; no worker outside :func:`fork_workers`
    or without ``os.fork``."""
    spec = DesignSpec.from_problem(phi, "closed")
    d = casadi.designer(phi, spec)
    starts, tied = screen(phi, spec).starts(4)
    assert tied.any() and not tied.all()
    serial = d.polish(starts, tied)
    assert not spare_core()
    with fork_workers():
        if not spare_core():
            pytest.skip("one core: no worker")
        with casadi.solve_worker(d) as worker:
            assert isinstance(worker, ForkWorker) and worker.pid is not None
            pid = worker.pid
            parallel = d.polish(starts, tied, worker)
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)
        monkeypatch.delattr(os, "fork")
        assert not spare_core()
    assert [pickle.dumps(r) for r in parallel] == [pickle.dumps(r) for r in serial]
    assert sum(r.iterations for r in serial) > 0
