"""Sweeps: equivalence across execution modes, resume after a kill, summaries, CLI errors, phi figures."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers import DESIGNS, run, write_result

from compdesign import evaluate_batch, load_problem
from compdesign.model.problem import SWEEPABLE
from compdesign.model.ranges import SampleSpace, load_ranges
from compdesign.sweep.run import assignments, sweep_evaluate
from compdesign.sweep.scheduler import WORKER_ENVIRON, Execution, start_method

#: the band-optimal nominal design for closed on phi (compdesign design --axis phi --arch closed)
NOMINAL_CLOSED = DESIGNS["closed"].to_dict()


def columns(path) -> dict:
    table = pq.read_table(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}


def thesis(samples, seed=5, method="sobol"):
    rng = load_ranges("thesis-neighbourhood", SWEEPABLE)
    return SampleSpace(rng.name, rng.parameters, method, samples, seed)


def sweep(tmp, name, problem, execution, samples=600, arch="closed", comp="reference", chunk_rows=100):
    out = tmp / f"{name}.parquet"
    compensator = problem.reference(arch) if comp == "reference" else comp
    summary = sweep_evaluate(
        problem, arch, compensator, thesis(samples), out, execution=execution, chunk_rows=chunk_rows, plot=False
    )
    return out, summary


@pytest.fixture(scope="module")
def in_process(tmp_path_factory, phi):
    """600 humans, the thesis's C_h2 on closed, in this process, chunks of 100."""
    return sweep(tmp_path_factory.mktemp("sweep"), "in-process", phi, Execution(workers=1))


# --------------------------------------------------------------------------- equivalence
def test_table_layout(in_process):
    path, summary = in_process
    cols = columns(path)
    assert list(cols)[:6] == ["sample", "human.Ma", "human.ba", "human.ka", "human.bf", "human.kf"]
    for name in ("band_hz", "gm_db", "pm_deg", "stable", "gm_ok", "pm_ok", "meets_constraints"):
        assert name in cols
    assert np.array_equal(cols["sample"], np.arange(600))
    assert cols["meets_constraints"].dtype == bool
    meta = json.loads(pq.read_schema(path).metadata[b"compdesign"])
    assert meta["hash"] == summary["hash"] and meta["sampling"]["seed"] == 5
    assert meta["problem"]["hash"] == load_problem("phi").hash and "provenance" in meta
    assert not path.with_suffix(".chunks").exists()


@pytest.mark.parametrize("fork", [False, True])
def test_local_pool_is_identical_row_for_row(in_process, tmp_path, phi, monkeypatch, fork):
    """Spawned workers, and forked ones (a command's own process, its BLAS single-threaded)."""
    if fork:
        for key, value in WORKER_ENVIRON.items():
            monkeypatch.setenv(key, value)
    execution = Execution(workers=2, fork=fork)
    assert start_method(execution) == ("fork" if fork else "spawn")
    path, summary = sweep(tmp_path, "pool", phi, execution)
    assert pq.read_table(path).equals(pq.read_table(in_process[0]))
    assert summary["hash"] == in_process[1]["hash"]


def test_dask_cluster_is_identical_row_for_row(in_process, tmp_path, phi):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
    ) as cluster:
        path, summary = sweep(tmp_path, "dask", phi, Execution(scheduler=cluster.scheduler_address))
    assert pq.read_table(path).equals(pq.read_table(in_process[0]))
    assert summary["execution"].startswith("Dask scheduler tcp://")


def test_rows_agree_with_single_evaluations(in_process, phi):
    cols = columns(in_process[0])
    keys = [k for k in cols if k.startswith("human.")]
    values = {k: cols[k] for k in keys}
    for row in (0, 1, 599):
        one = evaluate_batch(phi.with_overrides(assignments(values, row)), "closed", *phi.reference("closed").arrays())
        assert cols["band_hz"][row] == pytest.approx(one.band_hz[0], rel=1e-12)
        assert cols["gm_db"][row] == pytest.approx(one.gm_db[0], abs=1e-9)
        assert cols["pm_deg"][row] == pytest.approx(one.pm_deg[0], abs=1e-9)
        assert cols["stable"][row] == one.stable[0]


def test_summary_matches_an_independent_computation(in_process, phi):
    path, summary = in_process
    cols = columns(path)
    assert json.loads(path.with_suffix(".summary.json").read_text()) == json.loads(json.dumps(summary))

    def empirical(x, q):  # smallest value with at least q % of the samples at or below it
        return np.sort(x)[math.ceil(q / 100 * x.size) - 1]

    for name, x in (("band_hz", cols["band_hz"]), ("gm_abs_db", np.abs(cols["gm_db"])), ("pm_deg", cols["pm_deg"])):
        got = summary["metrics"][name]
        assert got["min"] == x.min() and got["median"] == empirical(x, 50) and got["p5"] == empirical(x, 5)
    gm_ok = np.abs(cols["gm_db"]) >= phi.design.min_gm_db
    pm_ok = cols["pm_deg"] >= phi.design.min_pm_deg
    assert summary["fraction"]["meets_constraints"] == np.mean(gm_ok & pm_ok & cols["stable"])
    worst = summary["worst"]["band_hz"]
    i = int(np.argmin(cols["band_hz"]))
    assert worst["sample"] == i and worst["band_hz"] == cols["band_hz"][i]
    assert worst["parameters"] == {k: cols[k][i] for k in worst["parameters"]}
    assert summary["chunks"] == {"count": 6, "rows": 100, "reused": 0}


# --------------------------------------------------------------------------- resume
def test_resume_after_a_kill_gives_exactly_the_uninterrupted_rows(tmp_path):
    args = [
        "sweep",
        "evaluate",
        "--arch",
        "open",
        "--ranges",
        "thesis-neighbourhood",
        "--samples",
        "1500",
        "--seed",
        "2",
        "--chunk-size",
        "50",
        "--workers",
        "1",
        "--no-plot",
    ]
    out = tmp_path / "killed.parquet"
    chunks = out.with_suffix(".chunks")
    proc = subprocess.Popen(
        [sys.executable, "-m", "compdesign", *args, "--quiet", "--out", str(out)],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 60
    while len(list(chunks.glob("chunk-*.parquet"))) < 3 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL and not out.exists()
    finished = len(list(chunks.glob("chunk-*.parquet")))
    assert 3 <= finished < 30

    resumed = run(*args, "--out", str(out), "--resume", "--json", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout)["chunks"] == {"count": 30, "rows": 50, "reused": finished}
    assert not chunks.exists()
    whole = run(*args, "--quiet", "--out", str(tmp_path / "whole.parquet"), cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr
    assert pq.read_table(out).equals(pq.read_table(tmp_path / "whole.parquet"))
    assert np.array_equal(columns(out)["sample"], np.arange(1500))


# --------------------------------------------------------------------------- CLI
def test_cli_writes_table_summary_and_figures_with_progress(tmp_path):
    write_result(tmp_path / "d.json", "closed", min_pm_deg=90.0)
    out = run(
        "sweep",
        "evaluate",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--design",
        "d.json",
        "--ranges",
        "literature",
        "--samples",
        "300",
        "--sampler",
        "lhs",
        "--chunk-size",
        "100",
        "--out",
        "o/s.parquet",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert "300/300" in out.stderr  # the progress bar
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["s.parquet", "s.png", "s.summary.json"]
    assert "all constraints" in out.stdout and "wrote o/s.summary.json" in out.stdout
    summary = json.loads((tmp_path / "o" / "s.summary.json").read_text())
    assert summary["definition"]["sampling"]["method"] == "lhs" and summary["compensator_source"] == "design d.json"
    assert summary["definition"]["compensator"] == NOMINAL_CLOSED
    cols = columns(tmp_path / "o" / "s.parquet")  # the design's own constraints, not the problem's
    assert np.array_equal(cols["pm_ok"], cols["pm_deg"] >= 90.0) and 0 < cols["pm_ok"].mean() < 1


def test_cli_quiet_and_json_are_silent_on_stderr(tmp_path):
    quiet = run(
        "sweep",
        "evaluate",
        "--arch",
        "open",
        "--grid",
        "human.kf=20:1000:4",
        "--grid",
        "environment.Ze=50:400:3:lin",
        "--no-plot",
        "--quiet",
        cwd=tmp_path,
    )
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == ""
    table = columns(tmp_path / "results" / "sweep-phi-open.parquet")  # the default --out
    assert table["human.kf"].size == 12 and table["environment.Ze"][:3].tolist() == [50.0, 225.0, 400.0]
    js = run(
        "sweep",
        "evaluate",
        "--arch",
        "open",
        "--grid",
        "human.kf=20:1000:4",
        "--no-plot",
        "--json",
        "--out",
        "j.parquet",
        cwd=tmp_path,
    )
    assert js.returncode == 0 and js.stderr == ""
    assert json.loads(js.stdout)["rows"] == 4


def _bad_ranges(tmp_path):
    (tmp_path / "bad.toml").write_text('[r."design.min_pm_deg"]\nlow = 40\nhigh = 50\n')


def _malformed_ranges(tmp_path):
    (tmp_path / "bad.toml").write_text("[r\n")


def _open_design(tmp_path):
    write_result(tmp_path / "open.json", "open")


def _other_sweep(tmp_path):
    folder = tmp_path / "s.chunks"
    folder.mkdir()
    (folder / "sweep.json").write_text(json.dumps({"hash": "0" * 64, "chunks": 1, "definition": {}}))


EVALUATE = ("sweep", "evaluate", "--arch", "closed")


@pytest.mark.parametrize(
    "args, prepare, message",
    [
        (
            (*EVALUATE, "--ranges", "nope"),
            None,
            "no range 'nope' (known: thesis-neighbourhood, literature, virtual-walls)",
        ),
        (
            (*EVALUATE, "--ranges", "bad.toml:r"),
            _bad_ranges,
            "bad.toml: r.design.min_pm_deg: design.min_pm_deg cannot be swept",
        ),
        ((*EVALUATE, "--ranges", "bad.toml:r"), _malformed_ranges, "bad.toml: malformed TOML"),
        ((*EVALUATE, "--grid", "human.kf=20:1000"), None, "--grid human.kf=20:1000: expected KEY=LOW:HIGH:N"),
        ((*EVALUATE, "--grid", "human.kf=20:1000:3", "--samples", "9"), None, "go with --ranges, not --grid"),
        ((*EVALUATE, "--ranges", "literature", "--samples", "0"), None, "--samples 0: need at least one sample"),
        (
            (*EVALUATE, "--ranges", "literature", "--design", "open.json"),
            _open_design,
            "open.json: designed for --arch open, not closed",
        ),
        ((*EVALUATE, "--ranges", "literature", "--design", "none.json"), None, "--design none.json: file not found"),
        ((*EVALUATE, "--ranges", "literature", "--out", "s.csv"), None, "--out s.csv: must name a .parquet file"),
        ((*EVALUATE, "--ranges", "literature", "--workers", "0"), None, "--workers 0: need at least one worker"),
        ((*EVALUATE, "--ranges", "literature", "--chunk-size", "0"), None, "--chunk-size 0: need at least one row"),
        ((*EVALUATE, "--ranges", "literature", "--scheduler", "localhost"), None, "expected an address such as tcp://"),
        ((*EVALUATE, "--ranges", "literature", "--set", "human.kf=0"), None, "human.kf: must be a positive"),
        (
            (*EVALUATE, "--ranges", "literature", "--out", "s.parquet"),
            _other_sweep,
            "s.chunks: chunks of an unfinished sweep are there: add --resume",
        ),
        (
            (*EVALUATE, "--ranges", "literature", "--out", "s.parquet", "--resume"),
            _other_sweep,
            "s.chunks: the chunks belong to a different sweep",
        ),
        (
            ("sweep", "design", "--arch", "closed", "--grid", "human.kf=-1:5:3:lin"),
            None,
            "--grid human.kf=-1:5:3:lin: human.kf must be a positive",
        ),
        (
            ("sweep", "design", "--arch", "closed", "--grid", "analysis.nope=1:5:3"),
            None,
            "analysis.nope cannot be swept",
        ),
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, args, prepare, message):
    if prepare:
        prepare(tmp_path)
    before = sorted((p.relative_to(tmp_path), p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))
    out = run(*args, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    assert sorted((p.relative_to(tmp_path), p.stat().st_mtime_ns) for p in tmp_path.rglob("*")) == before


# --------------------------------------------------------------------------- the phi figures
@pytest.fixture(scope="module")
def phi_sweeps(tmp_path_factory, phi):
    """The issue's measurement: 2000 humans, thesis-neighbourhood, seed 1, on every core."""
    tmp = tmp_path_factory.mktemp("phi")
    from compdesign import Compensator

    cases = {
        "closed-none": ("closed", None),
        "open-none": ("open", None),
        "closed-nominal": ("closed", Compensator(**NOMINAL_CLOSED)),
    }
    out = {}
    for name, (arch, comp) in cases.items():
        out[name] = sweep_evaluate(phi, arch, comp, thesis(2000, seed=1), tmp / f"{name}.parquet", plot=False)
    return out


def test_uncompensated_closed_loop_band_percentiles(phi_sweeps):
    band = phi_sweeps["closed-none"]["metrics"]["band_hz"]
    assert band["p5"] == pytest.approx(3.4, abs=0.25) and band["median"] == pytest.approx(4.8, abs=0.3)


def test_uncompensated_open_loop_misses_pm_for_about_a_third(phi_sweeps):
    assert 0.25 <= 1 - phi_sweeps["open-none"]["fraction"]["pm_ok"] <= 0.45


def test_nominal_design_is_worse_than_none_at_the_5th_percentile(phi_sweeps):
    nominal, none = phi_sweeps["closed-nominal"]["metrics"]["band_hz"], phi_sweeps["closed-none"]["metrics"]["band_hz"]
    assert nominal["p5"] == pytest.approx(1.7, abs=0.25) and nominal["p5"] < none["p5"]
    assert nominal["max"] > 55  # the nominal human keeps its ~60 Hz band


# --------------------------------------------------------------------------- sweep design
def test_sweep_design_grid_gives_the_designs_of_each_point(tmp_path, phi):
    out = run(
        "sweep",
        "design",
        "--arch",
        "closed",
        "--grid",
        "human.kf=20:1000:2",
        "--grid",
        "human.bf=5:20:2",
        "--workers",
        "2",
        "--json",
        "--out",
        "d.parquet",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    cols = columns(tmp_path / "d.parquet")
    assert cols["human.kf"].tolist() == [20.0, 20.0, 1000.0, 1000.0]
    assert cols["human.bf"].tolist() == [5.0, 20.0, 5.0, 20.0]
    for name in ("gain", "z1", "z2", "p1", "p2", "band_hz", "gm_db", "pm_deg", "peak_gain_db", "verified"):
        assert name in cols
    assert cols["verified"].all() and summary["fraction"]["verified"] == 1.0
    assert (tmp_path / "d.png").is_file() and (tmp_path / "d.summary.json").is_file()
    assert summary["best"]["band_hz"]["band_hz"] == cols["band_hz"].max()
    # the designed compensator reproduces its band on that point's problem
    point = phi.with_overrides(["human.kf=1000.0", "human.bf=20.0"])
    ev = evaluate_batch(
        point,
        "closed",
        cols["gain"][3:4],
        np.array([[cols["z1"][3], cols["z2"][3]]]),
        np.array([[cols["p1"][3], cols["p2"][3]]]),
    )
    assert ev.band_hz[0] == pytest.approx(cols["band_hz"][3], rel=1e-6)
