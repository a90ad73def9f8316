"""Bad input, faults, concurrent runs and signals: every case is answered in one line.

Each row of :data:`CASES` is a command, its exit code (2 bad input, 3 infeasible or unsafe,
1 a check failed), a fragment of its one-line message and the files that must not exist
afterwards. Every case must also leave its folder exactly as it found it (nothing partial),
print at most one line on stderr and no traceback. The rows run in this process (fast); the
concurrency, signal and scheduler cases run real processes.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import pytest

from compdesign.cli import main
from compdesign.optimize.result import result_hash

ROOT = Path(__file__).resolve().parents[1]
RESULT = ROOT / "results" / "phi-closed.json"
RESULT_OPEN = ROOT / "results" / "phi-open.json"


# --------------------------------------------------------------------------- the runner
def run_inprocess(argv: list[str], timeout_s: int = 120) -> tuple[int, str, str]:
    """``compdesign ARGV`` in this process: (exit code, stdout, stderr); SIGALRM guards a hang."""
    out, err = io.StringIO(), io.StringIO()

    def hang(signum, frame):
        raise TimeoutError(f"compdesign {' '.join(argv)} did not return within {timeout_s} s")

    old = signal.signal(signal.SIGALRM, hang)
    signal.alarm(timeout_s)
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    return code, out.getvalue(), err.getvalue()


def tree(folder: Path) -> dict[str, bytes | None]:
    """Every path under ``folder`` (files with their content, folders as ``None``)."""
    out: dict[str, bytes | None] = {}
    for p in sorted(folder.rglob("*")):
        if p.is_symlink() or p.is_fifo():
            out[str(p.relative_to(folder))] = b"<special>"
        elif p.is_file():
            out[str(p.relative_to(folder))] = p.read_bytes()
        else:
            out[str(p.relative_to(folder))] = None
    return out


def assert_one_line(err: str, fragment: str) -> None:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert fragment in lines[0], err


# --------------------------------------------------------------------------- fixtures of the cases
def current_result() -> dict:
    """The phi closed reference result as this compdesign writes it (with its own ``result_hash``)."""
    data = json.loads(RESULT.read_text())
    data["result_hash"] = result_hash(data)
    return data


def edited(name: str, edit, rehash: bool = False):
    """Setup: ``name`` is a copy of the phi closed result edited by ``edit(data)`` (re-hashed with ``rehash``)."""

    def setup(tmp: Path) -> None:
        data = current_result()
        edit(data)
        if rehash and "result_hash" in data:
            data["result_hash"] = result_hash(data)
        (tmp / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp / name).write_text(json.dumps(data))

    return setup


def _zeros(data):
    data["compensator"]["zeros"] = [0.5, 0.7]


def _triple_and_loosen(data):
    data["compensator"]["gain"] *= 3
    for block in (data["constraints"], data["spec"]):
        block["max_gain_db"] = 30.0


def _claim(data):
    data["verification"]["band_hz"] *= 2


def _drop_axis(data):
    del data["axis"]


def files(**contents):
    """Setup: files with the given bytes (names with ``__`` for ``/``), folders for ``None``."""

    def setup(tmp: Path) -> None:
        for name, content in contents.items():
            path = tmp / name.replace("__", "/")
            if content is None:
                path.mkdir(parents=True, exist_ok=True)
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(content)

    return setup


def fifo(name: str):
    def setup(tmp: Path) -> None:
        os.mkfifo(tmp / name)

    return setup


def result_copy(name: str = "phi-closed.json", then=None):
    def setup(tmp: Path) -> None:
        shutil.copy(RESULT, tmp / name)
        if then:
            then(tmp)

    return setup


def both(*setups):
    def setup(tmp: Path) -> None:
        for s in setups:
            s(tmp)

    return setup


@dataclass(frozen=True)
class Case:
    id: str
    argv: list[str]
    code: int
    fragment: str
    absent: tuple[str, ...] = ()
    setup: object = None
    marks: tuple = field(default=())


PROBLEM = "[human]\nMa = 3.25\n"
LONG = "x" * 5000
E = ["evaluate", "--arch", "closed"]
D = ["design", "--arch", "closed", "--out", "out", "--no-plot"]
SE = ["sweep", "evaluate", "--arch", "closed", "--ranges", "thesis-neighbourhood", "--out", "s.parquet", "--quiet"]
SD = ["sweep", "design", "--arch", "closed", "--out", "s.parquet", "--quiet"]
X = ["export", "phi-closed.json", "--format", "json,csv,c"]
EXPORTS = ("phi-closed.coeffs.json", "phi-closed.sos.csv", "phi-closed.h")
SWEEP_FILES = ("s.parquet", "s.summary.json", "s.png", "s.chunks", "s.parquet.lock")

CASES = [
    # ---- problem files the validator must refuse at load time
    Case(
        "binary-problem",
        [*E, "--problem", "bin.toml"],
        2,
        "not UTF-8 text",
        setup=files(**{"bin.toml": b"\x00\xff\xfe\x80"}),
    ),
    Case(
        "utf16-problem",
        [*E, "--problem", "u16.toml"],
        2,
        "not UTF-8 text (UTF-16",
        setup=files(**{"u16.toml": PROBLEM.encode("utf-16")}),
    ),
    Case("long-path", [*E, "--problem", f"{LONG}.toml"], 2, "cannot read: File name too long"),
    Case(
        "folder-as-problem",
        [*E, "--problem", "adir.toml"],
        2,
        "is a folder, not a problem file",
        setup=files(**{"adir.toml": None}),
    ),
    Case(
        "folder-as-problem-no-suffix",
        [*E, "--problem", "adir"],
        2,
        "adir: is a folder, not a problem file",
        setup=files(adir=None),
    ),
    Case("fifo-as-problem", [*E, "--problem", "p.toml"], 2, "not a regular file", setup=fifo("p.toml")),
    Case("kf-1e300", [*E, "--set", "human.kf=1e300"], 2, "human.kf: must be a positive number in [0.0001, 1e+07] N/m"),
    Case("Ma-1e-300", [*E, "--set", "human.Ma=1e-300"], 2, "human.Ma: must be a positive number in [0.0001, 1000] kg"),
    Case("band_db-1e9", [*E, "--set", "analysis.band_db=1e9"], 2, "analysis.band_db: must be a positive number in"),
    Case("delay-1e6", [*E, "--set", "actuator.delay_s=1e6"], 2, "actuator.delay_s: must be a non-negative number"),
    Case(
        "delay-5s",
        [*E, "--set", "actuator.delay_s=0.9", "--set", "sampling.T=1e-4"],
        2,
        "actuator.delay_s: at most 1000 sampling periods",
    ),
    Case("f_min-above-nyquist", [*E, "--set", "analysis.f_min_hz=600"], 2, "below the Nyquist frequency"),
    Case("T-1e-9", [*E, "--set", "sampling.T=1e-9"], 2, "sampling.T: must be a positive number in [1e-06, 1] s"),
    Case(
        "huge-integer",
        [*E, "--set", "design.sections=100000000000000000000000000000"],
        2,
        "design.sections: must be an integer in [1, 7]",
    ),
    Case(
        "gain-1e300",
        [*E, "--gain", "1e300", "--zeros", "14,94", "--poles", "84,122"],
        2,
        "gain: must be a positive finite number in [1e-08, 1e+08]",
    ),
    Case(
        "zero-1e300",
        [*E, "--gain", "1", "--zeros", "1e300,94", "--poles", "84,122"],
        2,
        "zeros: every value must be positive [rad/s]",
    ),
    Case(
        "negative-zeros",
        [*E, "--gain", "1", "--zeros", "-14,94", "--poles", "84,122"],
        2,
        "zeros: every value must be positive",
    ),
    # ---- design flags, validated like the problem file, before any work
    Case("sections-8", [*D, "--sections", "8"], 2, "--sections 8: must be in [1, 7]", ("out",)),
    Case(
        "set-sections-8",
        [*D, "--set", "design.sections=8"],
        2,
        "design.sections: must be an integer in [1, 7]",
        ("out",),
    ),
    Case("min-gm-nan", [*D, "--min-gm", "nan"], 2, "--min-gm nan: must be", ("out",)),
    Case("max-gain-nan", [*D, "--max-gain-db", "nan"], 2, "--max-gain-db nan: must be", ("out",)),
    Case(
        "min-gm-negative",
        [*D, "--min-gm", "-10"],
        2,
        "--min-gm -10.0: must be a non-negative number in [0, 60] dB",
        ("out",),
    ),
    Case(
        "min-pm-180",
        [*D, "--min-pm", "180"],
        2,
        "--min-pm 180.0: must be a non-negative number in [0, 180) deg",
        ("out",),
    ),
    Case("seed-negative", [*D, "--seed", "-1"], 2, "--seed -1: must be in [0, 4294967295]", ("out",)),
    Case("robust-nosuch", [*D, "--robust", "nosuch"], 2, "--robust nosuch:", ("out",)),
    Case(
        "scenarios-1",
        [*D, "--robust", "thesis-neighbourhood", "--scenarios", "1"],
        2,
        "--scenarios 1: need at least 2",
        ("out",),
    ),
    Case(
        "verify-samples-1e9",
        [*D, "--robust", "thesis-neighbourhood", "--verify-samples", "1000000000"],
        2,
        "of memory",
        ("out",),
    ),
    Case(
        "out-is-a-file",
        ["design", "--arch", "closed", "--out", "f"],
        2,
        "--out f: exists and is not a folder",
        setup=files(f=b"x"),
    ),
    Case(
        "out-under-proc",
        ["design", "--arch", "closed", "--out", "/proc/compdesign-out"],
        2,
        "cannot create files in /proc",
    ),
    Case("out-dash-export", [*D[:-3], "--out", "-", "--export", "json"], 2, "--export needs --out DIR"),
    Case(
        "export-target-is-folder",
        [*D, "--export", "json,csv,c"],
        2,
        "--out out/phi-closed.h: is a folder",
        setup=files(**{"out__phi-closed.h": None}),
    ),
    # ---- export integrity and output paths
    Case("export-edited-zeros", X, 2, "result_hash: does not match", EXPORTS, edited("phi-closed.json", _zeros)),
    Case(
        "export-edited-zeros-rehashed",
        X,
        2,
        "verification.band_hz: the result claims",
        EXPORTS,
        edited("phi-closed.json", _zeros, rehash=True),
    ),
    Case(
        "export-legacy-edited-zeros",
        X,
        2,
        "verification.band_hz: the result claims",
        EXPORTS,
        edited("phi-closed.json", lambda d: (_zeros(d), d.pop("result_hash", None))),
    ),
    Case(
        "export-tripled-gain-loosened",
        X,
        2,
        "disagrees with the problem echo's design.max_gain_db",
        EXPORTS,
        edited("phi-closed.json", _triple_and_loosen, rehash=True),
    ),
    Case("export-edited-claim", X, 2, "result_hash: does not match", EXPORTS, edited("phi-closed.json", _claim)),
    Case(
        "export-edited-claim-rehashed",
        X,
        2,
        "the result claims",
        EXPORTS,
        edited("phi-closed.json", _claim, rehash=True),
    ),
    Case(
        "export-third-target-folder",
        X,
        2,
        "phi-closed.h: is a folder",
        EXPORTS[:2],
        both(result_copy(), files(**{"phi-closed.h": None})),
    ),
    Case(
        "export-out-file",
        [*X, "--out", "f"],
        2,
        "--out f: exists and is not a folder",
        setup=both(result_copy(), files(f=b"x")),
    ),
    Case("export-out-proc", [*X, "--out", "/proc/compdesign"], 2, "cannot create files in /proc", setup=result_copy()),
    Case("export-out-dash", [*X, "--out", "-"], 2, "--out -: export writes coefficient files", setup=result_copy()),
    Case("export-fifo", ["export", "r.json", "--format", "json"], 2, "not a regular file", setup=fifo("r.json")),
    Case("export-folder", ["export", "r.json", "--format", "json"], 2, "is a folder", setup=files(**{"r.json": None})),
    # ---- sweeps: sizes, seeds, grids, outputs, schedulers
    Case("samples-1e9", [*SE, "--samples", "1000000000"], 2, "of memory", SWEEP_FILES),
    Case("samples-0", [*SE, "--samples", "0"], 2, "--samples 0: need at least one sample", SWEEP_FILES),
    Case("sweep-seed-negative", [*SE, "--seed", "-1"], 2, "--seed -1: must be in", SWEEP_FILES),
    Case("chunk-size-0", [*SE, "--chunk-size", "0"], 2, "--chunk-size 0: need at least one row per chunk", SWEEP_FILES),
    Case(
        "ranges-fifo", [*SE[:4], "--ranges", "r.toml:x", *SE[6:]], 2, "not a regular file", SWEEP_FILES, fifo("r.toml")
    ),
    Case(
        "ranges-delay-too-long",
        [*SE[:4], "--ranges", "r.toml:x", "--set", "sampling.T=1e-4", *SE[6:]],
        2,
        "actuator.delay_s from 0.001 to 0.5: --set actuator.delay_s=0.5: actuator.delay_s: at most 1000 sampling",
        SWEEP_FILES,
        files(**{"r.toml": b'[x."actuator.delay_s"]\nlow = 0.001\nhigh = 0.5\nsource = "test"\n'}),
    ),
    Case("grid-pm-200", [*SD, "--grid", "design.min_pm_deg=0:200:2"], 2, "design.min_pm_deg", SWEEP_FILES),
    Case(
        "grid-sections-fractional",
        [*SD, "--grid", "design.sections=1:3:4:lin"],
        2,
        "design.sections takes integers",
        SWEEP_FILES,
    ),
    Case(
        "sweep-out-folder",
        [*SE[:-3], "--out", "d.parquet", "--quiet"],
        2,
        "d.parquet: is a folder",
        setup=files(**{"d.parquet": None}),
    ),
    Case("sweep-out-proc", [*SE[:-3], "--out", "/proc/x/s.parquet", "--quiet"], 2, "cannot create files in /proc"),
    Case("scheduler-bogus", [*SE, "--scheduler", "bogus://x"], 2, "unknown protocol 'bogus'", SWEEP_FILES),
    Case("scheduler-no-port", [*SE, "--scheduler", "tcp://localhost"], 2, "expected tcp://HOST:PORT", SWEEP_FILES),
    Case("scheduler-refused", [*SE, "--scheduler", "tcp://127.0.0.1:1"], 2, "connection refused", SWEEP_FILES),
    # ---- summarize
    Case(
        "summarize-no-axis",
        ["summarize", "r"],
        2,
        "axis: missing",
        ("r/README.md",),
        edited("r/phi-closed.json", _drop_axis),
    ),
    Case("summarize-file", ["summarize", "f"], 2, "f: not a folder of results", setup=files(f=b"x")),
    # ---- reproduce / calibrate outputs, checked before the work
    Case("reproduce-plot-folder", ["reproduce", "--plot", "d"], 2, "--plot d: is a folder", setup=files(d=None)),
    Case("reproduce-plot-dash", ["reproduce", "--plot", "-"], 2, "--plot -: the figure needs a file name"),
    Case("reproduce-plot-proc", ["reproduce", "--plot", "/proc/x.png"], 2, "cannot create files in /proc"),
    Case(
        "calibrate-out-file",
        ["calibrate", "--axis", "y", "--out", "f"],
        2,
        "--out f: exists and is not a folder",
        setup=files(f=b"x"),
    ),
    Case("calibrate-seed", ["calibrate", "--axis", "y", "--seed", "-3"], 2, "--seed -3: must be in"),
    # ---- the newer commands share the same flag and output checks
    Case(
        "simulate-seed",
        ["simulate", "--arch", "closed", "--duration", "0.1", "--seed", "-1", "--out", "s"],
        2,
        "--seed -1: must be in",
        ("s",),
    ),
    Case(
        "simulate-out-proc",
        ["simulate", "--arch", "closed", "--duration", "0.1", "--quiet", "--out", "/proc/x"],
        2,
        "cannot create files in /proc",
    ),
    Case(
        "zwidth-seed", ["zwidth", "--arch", "closed", "--seed", "-1", "--out", "z"], 2, "--seed -1: must be in", ("z",)
    ),
    Case(
        "zwidth-out-file",
        ["zwidth", "--arch", "closed", "--out", "f"],
        2,
        "--out f: exists and is not a folder",
        setup=files(f=b"x"),
    ),
]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=c.marks) for c in CASES])
def test_bad_input_is_one_line_and_writes_nothing(workdir, case):
    if case.setup:
        case.setup(workdir)
    before = tree(workdir)
    code, _, err = run_inprocess(case.argv)
    assert code == case.code, err
    assert_one_line(err, case.fragment)
    for name in case.absent:
        assert not (workdir / name).exists(), name
    assert tree(workdir) == before


def test_the_table_covers_every_command():
    commands = {c.argv[0] if c.argv[0] != "sweep" else f"sweep {c.argv[1]}" for c in CASES}
    assert commands == {
        "evaluate",
        "design",
        "export",
        "sweep evaluate",
        "sweep design",
        "summarize",
        "reproduce",
        "calibrate",
        "simulate",
        "zwidth",
    }
    assert len({c.id for c in CASES}) == len(CASES)


# --------------------------------------------------------------------------- cases needing a server
class _Hello(BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 - http.server's name
        self.send_response(200)
        self.end_headers()
        self.wfile.write(b"dashboard")

    def log_message(self, *args):
        pass


def test_scheduler_at_an_http_server_says_so_quickly(workdir):
    server = HTTPServer(("127.0.0.1", 0), _Hello)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        t0 = time.perf_counter()
        code, _, err = run_inprocess([*SE, "--scheduler", f"tcp://127.0.0.1:{server.server_port}"])
        elapsed = time.perf_counter() - t0
    finally:
        server.shutdown()
    assert code == 2 and elapsed < 10, (elapsed, err)
    assert_one_line(err, "an HTTP server answered (HTTP/1.0 200 OK), not a Dask scheduler")
    assert list(workdir.iterdir()) == []


def test_scheduler_that_greets_with_something_else(workdir):
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()

    def greet():
        conn, _ = sock.accept()
        conn.sendall(b"SSH-2.0-OpenSSH_9.6\r\n")
        time.sleep(0.5)
        conn.close()

    threading.Thread(target=greet, daemon=True).start()
    code, _, err = run_inprocess([*SE, "--scheduler", f"tcp://127.0.0.1:{sock.getsockname()[1]}"])
    sock.close()
    assert code == 2
    assert_one_line(err, "not a Dask scheduler: it greeted with 'SSH-2.0-OpenSSH_9.6'")


# --------------------------------------------------------------------------- exit codes that tell the truth
def test_evaluate_exits_1_when_the_grid_verification_fails(workdir, monkeypatch):
    """The refined-grid check is the evaluation's own; a failure of it is exit 1 (the help's 'a check failed')."""
    from compdesign.analysis import evaluation

    original = evaluation.EvaluationReport.to_dict

    def failing(self, axis):
        data = original(self, axis)
        data["verified"] = False
        return data

    monkeypatch.setattr(evaluation.EvaluationReport, "to_dict", failing)
    code, out, err = run_inprocess([*E, "--compensator", "reference"])
    assert code == 1 and "FAILED" in out and err == ""


def test_a_slow_problem_is_warned_about(workdir):
    code, _, err = run_inprocess([*E, "--set", "actuator.delay_s=0.3"])
    assert code == 0
    assert_one_line(err, "warning: actuator.delay_s = 0.3 s is 300 sampling periods")


def test_summarize_wording_of_an_unverified_design(workdir):
    folder = workdir / "r"
    folder.mkdir()
    data = current_result()
    data["verified"] = False
    data["verification"]["passed"] = False
    data["result_hash"] = result_hash(data)
    (folder / "phi-closed.json").write_text(json.dumps(data))
    code, _, err = run_inprocess(["summarize", "r"])
    assert code == 0, err
    text = (folder / "README.md").read_text()
    assert "and is verified on the exact discrete loop" not in text
    assert '"verified" NO means it fails its constraints' in text and "| NO |" in text


def test_axis_path_names_outputs_by_the_file_stem():
    from argparse import Namespace

    from compdesign import load_problem
    from compdesign.cli.common import axis_name

    phi = load_problem("phi")
    assert axis_name(Namespace(axis=str(ROOT / "problems" / "phi.toml")), phi) == "phi"
    assert axis_name(Namespace(axis="problems/phi.toml"), phi) == "phi"
    assert axis_name(Namespace(axis="y"), phi) == "y"


def test_integer_grid_values_are_integers():
    from compdesign.sweep.run import assignments

    assert assignments({"design.sections": [1.0, 2.0], "human.kf": [46.0, 50.5]}, 1) == [
        "design.sections=2",
        "human.kf=50.5",
    ]


def test_write_atomic_keeps_a_symlink(tmp_path):
    from compdesign._util import write_atomic

    target = tmp_path / "real.toml"
    target.write_text("old")
    link = tmp_path / "link.toml"
    link.symlink_to(target)
    write_atomic(link, "new")
    assert link.is_symlink() and target.read_text() == "new"


def test_write_all_atomic_is_all_or_nothing(tmp_path):
    from compdesign._util import write_all_atomic

    (tmp_path / "a.json").write_text("old")
    (tmp_path / "c.h").mkdir()
    with pytest.raises(IsADirectoryError):
        write_all_atomic({tmp_path / "a.json": "new", tmp_path / "b.csv": "b", tmp_path / "c.h": "c"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "c.h"]
    assert (tmp_path / "a.json").read_text() == "old"


def test_chunks_of_another_sweep_are_refused_at_assembly(tmp_path):
    from compdesign.errors import CompdesignError
    from compdesign.sweep.scheduler import ChunkStore

    ours, theirs = (
        ChunkStore(tmp_path / "x.chunks", "a" * 64, {}, 2),
        ChunkStore(tmp_path / "x.chunks", "b" * 64, {}, 2),
    )
    ours.write(0, {"sample": [0, 1]})
    theirs.write(1, {"sample": [2, 3]})  # a second writer slipped a chunk in
    with pytest.raises(CompdesignError, match=r"chunk-00001.parquet: not chunk 1 of this sweep"):
        ours.table({}, {0: 2, 1: 2})
    theirs.write(1, {"sample": [2]})
    ours.write(1, {"sample": [2]})
    with pytest.raises(CompdesignError, match="1 rows, chunk 1 of this sweep has 2"):
        ours.table({}, {0: 2, 1: 2})


# --------------------------------------------------------------------------- real processes
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def spawn(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "compdesign", *args],
        cwd=cwd,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def run_sub(args: list[str], cwd: Path) -> tuple[int, str, str]:
    """``compdesign ARGS`` as its own process (single-threaded BLAS, as the entry point sets it)."""
    proc = spawn(args, cwd)
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


def wait_for(predicate, timeout_s: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"exited early: {proc.returncode} {proc.stderr.read() if proc.stderr else ''}")
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.05)


def assert_interrupted(proc: subprocess.Popen, sig: int, elapsed: float, err: str, reap_s: float) -> None:
    """The command ended by ``sig`` within 5 s with one line, and its whole session is gone within ``reap_s``."""
    assert proc.returncode == 128 + sig and elapsed < 5, (proc.returncode, elapsed, err)
    assert_one_line(err, "compdesign: interrupted")
    wait_for(lambda: session_processes(proc.pid) == [], reap_s)


def session_processes(sid: int) -> list[int]:
    """Live (not zombie) processes of the session ``sid``."""
    import psutil

    out = []
    for proc in psutil.process_iter(["pid", "status"]):
        try:
            if os.getsid(proc.pid) == sid and proc.info["status"] != psutil.STATUS_ZOMBIE:
                out.append(proc.pid)
        except (ProcessLookupError, PermissionError, psutil.Error):
            pass
    return out


def sweep_args(out: str, seed: int, samples: int, *extra: str) -> list[str]:
    return [
        "sweep",
        "evaluate",
        "--axis",
        "phi",
        "--arch",
        "closed",
        "--ranges",
        "thesis-neighbourhood",
        "--samples",
        str(samples),
        "--seed",
        str(seed),
        "--out",
        out,
        "--no-plot",
        "--quiet",
        *extra,
    ]


def table_rows(path: Path):
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[b"compdesign"])
    return table.to_pydict(), meta


def test_second_sweep_on_the_same_out_is_refused_at_once(workdir):
    """The critical case: two sweeps on one --out. The second is refused while the first holds the lock; the
    first's table holds its own rows only, and the lock is gone afterwards."""
    first = spawn(sweep_args("same.parquet", 1, 1200, "--workers", "1", "--chunk-size", "50"), workdir)
    try:
        wait_for(lambda: (workdir / "same.chunks").exists(), 60, first)  # working, lock held
        t0 = time.perf_counter()
        code, _, err = run_inprocess(sweep_args("same.parquet", 2, 1200, "--workers", "1"))
        refused_in = time.perf_counter() - t0
        assert code == 2 and refused_in < 5
        assert_one_line(err, f"--out same.parquet: another compdesign run is writing it (pid {first.pid})")
        out, err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, err
    rows, meta = table_rows(workdir / "same.parquet")
    assert meta["sampling"]["seed"] == 1 and len(rows["sample"]) == 1200
    assert sorted(p.name for p in workdir.iterdir()) == ["same.parquet", "same.summary.json"]
    # the same sweep again, now that the lock is free, gives the same rows
    code, _, err = run_sub(sweep_args("again.parquet", 1, 1200, "--workers", "1", "--chunk-size", "50"), workdir)
    assert code == 0, err
    assert table_rows(workdir / "again.parquet")[0] == rows


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGINT", "SIGINT twice", "SIGINT to the group", "SIGTERM", "SIGTERM to the group"])
def test_signals_end_the_whole_tree_and_keep_the_chunks(workdir, how):
    """A pool sweep interrupted mid-run: exit 130/143 within 5 s, one line, no process left (workers, resource
    tracker), the finished chunks kept; --resume then gives exactly the rows of an uninterrupted run."""
    args = sweep_args("s.parquet", 3, 3000, "--workers", "2", "--chunk-size", "100")
    proc = spawn(args, workdir)
    sig = signal.SIGTERM if "SIGTERM" in how else signal.SIGINT
    try:
        wait_for(lambda: len(list((workdir / "s.chunks").glob("chunk-*.parquet"))) >= 2, 120, proc)
        send = (lambda: os.killpg(proc.pid, sig)) if "group" in how else (lambda: os.kill(proc.pid, sig))
        t0 = time.perf_counter()
        send()
        if "twice" in how:
            time.sleep(0.05)
            send()
        out, err = proc.communicate(timeout=30)  # returns once every holder of its pipes is gone
        elapsed = time.perf_counter() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert_interrupted(proc, sig, elapsed, err, 5 - elapsed)  # the whole tree, within the 5 s
    kept = list((workdir / "s.chunks").glob("chunk-*.parquet"))
    assert kept and not (workdir / "s.parquet").exists() and not (workdir / "s.parquet.lock").exists()
    code, _, err = run_sub([*args, "--resume"], workdir)
    assert code == 0, err
    code, _, err = run_sub(sweep_args("whole.parquet", 3, 3000, "--workers", "1", "--chunk-size", "100"), workdir)
    assert code == 0, err
    assert table_rows(workdir / "s.parquet")[0] == table_rows(workdir / "whole.parquet")[0]


@pytest.mark.slow
def test_dask_dashboard_and_a_killed_scheduler(workdir):
    """A real Dask scheduler: its dashboard port is named as such within 10 s; a scheduler killed mid-sweep is one
    line (exit 2) and the finished chunks stay for --resume."""
    pytest.importorskip("distributed")

    def free_port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    port, dash = free_port(), free_port()
    sched = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "distributed.cli.dask_scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--dashboard-address",
            f"127.0.0.1:{dash}",
        ],
        cwd=workdir,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    worker = None
    try:

        def listening(p: int) -> bool:
            try:
                socket.create_connection(("127.0.0.1", p), timeout=0.5).close()
                return True
            except OSError:
                return False

        wait_for(lambda: listening(port) and listening(dash), 60)
        t0 = time.perf_counter()
        code, _, err = run_inprocess(sweep_args("s.parquet", 1, 500, "--scheduler", f"tcp://127.0.0.1:{dash}"))
        assert code == 2 and time.perf_counter() - t0 < 10
        assert_one_line(err, "an HTTP server answered")
        worker = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_worker",
                f"tcp://127.0.0.1:{port}",
                "--nworkers",
                "1",
                "--nthreads",
                "1",
            ],
            cwd=workdir,
            env=ENV,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        proc = spawn(
            sweep_args("s.parquet", 1, 20000, "--scheduler", f"tcp://127.0.0.1:{port}", "--chunk-size", "100"), workdir
        )
        wait_for(lambda: len(list((workdir / "s.chunks").glob("chunk-*.parquet"))) >= 2, 120, proc)
        os.killpg(sched.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, err
        assert_one_line(err, "lost the cluster mid-sweep")
        assert list((workdir / "s.chunks").glob("chunk-*.parquet"))
    finally:
        for p in (worker, sched):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)


@pytest.mark.slow
def test_degenerate_design_is_infeasible(workdir):
    """PM ≥ 179°: the optimiser can only give up the band; a 0 Hz band is no design (exit 3)."""
    code, _, err = run_inprocess(["design", "--arch", "closed", "--min-pm", "179", "--out", "out", "--no-plot"])
    assert code == 3
    assert_one_line(err, "no design meets the constraints (binding: band")
    assert json.loads((workdir / "out" / "phi-closed.json").read_text())["verified"] is False


@pytest.mark.slow
def test_sweep_design_with_every_point_infeasible_exits_3(workdir):
    code, _, err = run_inprocess([*SD, "--grid", "design.min_pm_deg=178:179:2:lin", "--workers", "1"])
    assert code == 3
    assert_one_line(err, "no grid point has a verified design (2 infeasible")


@pytest.mark.slow
def test_axis_path_honours_out(workdir):
    code, _, err = run_inprocess(
        [
            "design",
            "--axis",
            str(ROOT / "problems" / "phi.toml"),
            "--arch",
            "open",
            "--out",
            "o",
            "--no-plot",
            "--export",
            "json",
        ]
    )
    assert code == 0, err
    assert sorted(p.name for p in (workdir / "o").iterdir()) == ["phi-open.coeffs.json", "phi-open.json"]
