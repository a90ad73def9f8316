"""Small shared services: strict and canonical JSON, content hashes, atomic writes,
provenance, and the lazily imported pyplot. Nothing here knows about haptics."""

from __future__ import annotations

import errno
import hashlib
import io
import json
import math
import os
import platform
import stat
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from compdesign.errors import CompdesignError

#: the folders whose state identifies the code that made a result
_CODE_PATHS = ("compdesign", "problems", "pyproject.toml")


def clean_json(obj: Any) -> Any:
    """``obj`` with numpy scalars as Python numbers and non-finite floats as ``None``."""
    if isinstance(obj, dict):
        return {k: clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):  # numpy scalars
        return clean_json(obj.item())
    return obj


def fmt(value: Any, spec: str = ".2f", unit: str = "") -> str:
    """A number for a table; ``None``/inf print as ``inf``, NaN as ``-``."""
    if value is None:
        return "inf"
    if isinstance(value, float) and math.isnan(value):
        return "-"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return f"{value:{spec}}{unit}"


def to_json(obj: Any) -> str:
    """Strict, indented JSON: non-finite floats become ``null``."""
    return json.dumps(clean_json(obj), indent=2, allow_nan=False)


def content_hash(obj: Any) -> str:
    """sha256 (hex) of the canonical JSON of ``obj``: sorted keys, no white space."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write a file atomically: a temporary file in the same folder, then rename.

    A symbolic link is written through: its target is replaced and the link stays.
    """
    path = Path(path)
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if isinstance(data, bytes):
            with os.fdopen(fd, "wb") as fb:
                fb.write(data)
        else:
            with os.fdopen(fd, "w", encoding="utf-8") as ft:
                ft.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


#: largest input file read (problem, ranges, result): anything bigger is not one of ours
MAX_INPUT_BYTES = 16 * 2**20


def shown(path: str | Path, limit: int = 120) -> str:
    """``path`` for a one-line message: at most ``limit`` characters (the middle elided)."""
    text = str(path)
    return text if len(text) <= limit else f"{text[: limit // 2 - 1]}…{text[-(limit // 2) :]}"


def warn(message: str) -> None:
    """One ``compdesign: warning: …`` line on stderr, for a valid request that will be slow."""
    print(f"compdesign: warning: {message}", file=sys.stderr)


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def read_text(path: str | Path, what: str, max_bytes: int = MAX_INPUT_BYTES) -> str:
    """The UTF-8 text of a regular file, or a one-line :class:`CompdesignError` naming ``what``.

    Refuses before opening anything that is not a regular file (a folder, a FIFO or a
    device would block or mislead), files over ``max_bytes`` and text that is not UTF-8.
    """
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise CompdesignError(f"{shown(what)}: file not found") from None
    except OSError as exc:
        raise CompdesignError(f"{shown(what)}: cannot read: {_reason(exc)}") from None
    if stat.S_ISDIR(info.st_mode):
        raise CompdesignError(f"{shown(what)}: is a folder, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise CompdesignError(f"{shown(what)}: not a regular file (a pipe or device?)")
    if info.st_size > max_bytes:
        raise CompdesignError(
            f"{shown(what)}: {info.st_size} bytes, larger than any input compdesign reads ({max_bytes // 2**20} MiB)"
        )
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CompdesignError(f"{shown(what)}: cannot read: {_reason(exc)}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        enc = "UTF-16" if raw[:2] in (b"\xff\xfe", b"\xfe\xff") else "binary or another encoding"
        raise CompdesignError(f"{shown(what)}: not UTF-8 text ({enc}; byte {exc.start})") from None


def check_output(path: str | Path, flag: str, kind: str = "file") -> Path:
    """Check, before any work, that ``path`` can be written; creates nothing.

    ``kind`` ``file``: ``path`` must not be a folder; ``dir``: ``path`` must be a folder
    or not exist yet. The nearest existing ancestor must be a folder in which a file can be
    created (probed with a temporary file, removed at once, so read-only mounts and /proc
    are caught); an existing ``dir`` is checked with ``access`` and its mount flags instead.
    """
    path = Path(path)
    try:
        if kind == "dir":
            if path.exists() and not path.is_dir():
                raise CompdesignError(f"{flag} {shown(path)}: exists and is not a folder")
        elif path.is_dir():
            raise CompdesignError(f"{flag} {shown(path)}: is a folder, expected a file name")
        elif path.exists() and not path.is_file():
            raise CompdesignError(f"{flag} {shown(path)}: exists and is not a regular file")
        if kind == "dir" and path.is_dir():  # an existing folder is left untouched (its mtime too)
            if not os.access(path, os.W_OK | os.X_OK) or os.statvfs(path).f_flag & os.ST_RDONLY:
                raise CompdesignError(f"{flag} {shown(path)}: cannot create files in this folder")
            return path
        probe = path.parent if kind == "file" else path
        while not probe.exists():
            probe = probe.parent
        if not probe.is_dir():
            raise CompdesignError(f"{flag} {shown(path)}: {shown(probe)} is not a folder")
        try:
            fd, tmp = tempfile.mkstemp(prefix=".compdesign-probe-", dir=probe)
        except OSError as exc:
            raise CompdesignError(
                f"{flag} {shown(path)}: cannot create files in {shown(probe)}: {_reason(exc)}"
            ) from None
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise CompdesignError(f"{flag} {shown(path)}: cannot write there: {_reason(exc)}") from None
    return path


def write_all_atomic(contents: dict) -> list[Path]:
    """Write several files all or nothing: every temporary first, then the renames.

    If a rename fails, the files already renamed are put back as they were (removed, or
    the previous version restored), so either every file is new or none is.
    """
    staged: list[tuple[Path, str]] = []
    placed: list[tuple[Path, Path | None]] = []
    try:
        for path, data in contents.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            staged.append((path, tmp))
            with os.fdopen(fd, "wb") as fh:
                fh.write(data if isinstance(data, bytes) else data.encode("utf-8"))
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        for path, tmp in staged:
            backup = None
            if path.is_file():  # kept until every file is in place, to restore it on failure
                backup = path.with_name(f".{path.name}.{os.getpid()}.old")
                backup.unlink(missing_ok=True)
                os.link(path, backup)
            try:
                os.replace(tmp, path)
            except BaseException:
                if backup is not None:
                    backup.unlink(missing_ok=True)
                raise
            placed.append((path, backup))
    except BaseException:
        for _, tmp in staged:
            Path(tmp).unlink(missing_ok=True)
        for path, backup in reversed(placed):
            if backup is None:
                path.unlink(missing_ok=True)
            else:
                os.replace(backup, path)
        raise
    for _, backup in placed:
        if backup is not None:
            backup.unlink(missing_ok=True)
    return [p for p, _ in staged]


@contextmanager
def exclusive_lock(target: str | Path, flag: str) -> Iterator[Path]:
    """Hold an exclusive lock on ``target`` for the block: ``<target>.lock`` with ``fcntl.flock``.

    A second process asking for the same lock is refused at once (exit 2) with the pid
    that holds it. The lock file is removed on release, safely: a process that opened it
    before the removal finds it unlinked and retries on the new one.
    """
    import fcntl

    target = Path(target)
    lock = target.with_name(target.name + ".lock")
    existing = lock.parent
    while not existing.exists():
        existing = existing.parent
    lock.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                raise CompdesignError(
                    f"{flag} {shown(target)}: another compdesign run is writing it"
                    f"{f' (pid {holder})' if holder else ''}; wait for it or use another "
                    f"--out"
                ) from None
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # removed by the holder we waited behind: take the new file
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield lock
    finally:
        try:
            os.unlink(lock)
        except FileNotFoundError:
            pass
        os.close(fd)
        folder = lock.parent  # remove the folders made for the lock if nothing else went in
        while folder != existing and folder != folder.parent:
            try:
                folder.rmdir()
            except OSError:
                break
            folder = folder.parent


def memory_available_bytes() -> int | None:
    """Memory this process can still use [bytes]: MemAvailable, capped by a cgroup limit; ``None`` if unknown."""
    avail = None
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, AttributeError):
            avail = None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = Path("/sys/fs/cgroup/memory.current").read_text().strip()
        if limit != "max":
            room = int(limit) - int(used)
            avail = room if avail is None else min(avail, room)
    except (OSError, ValueError):
        pass
    return avail


#: a request may use at most this fraction of the available memory
MEMORY_FRACTION = 0.5


def check_memory(nbytes: float, what: str) -> None:
    """Refuse (exit 2) ``what`` if it needs more than half the available memory [bytes]."""
    avail = memory_available_bytes()
    if avail is not None and nbytes > MEMORY_FRACTION * avail:
        raise CompdesignError(f"{shown(what)}: needs about {_size(nbytes)} of memory, {_size(avail)} available")


def _size(nbytes: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if nbytes < 1024 or unit == "PiB":
            return f"{nbytes:.3g} {unit}"
        nbytes /= 1024
    return f"{nbytes:.3g} EiB"


def provenance() -> dict:
    """Versions and revision that produced a result (no machine paths)."""
    from compdesign import __version__

    versions = {}
    for name in ("numpy", "scipy", "control", "casadi", "cvxpy"):
        mod = sys.modules.get(name)
        versions[name] = getattr(mod, "__version__", None) if mod else _dist_version(name)
    revision, modified = _git_state()
    return {
        "compdesign": __version__,
        "git_revision": revision,
        "code_modified": modified,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "dependencies": versions,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def _dist_version(name: str) -> str | None:
    """The installed version of the distribution ``name``: from the first ``NAME-VERSION.dist-info`` folder on
    ``sys.path`` (the wheel's own record, no import: importing ``importlib.metadata`` costs more than writing
    a result), else as ``importlib.metadata`` finds it (eggs, zip archives); ``None`` if not installed."""
    import re

    prefix = re.sub(r"[-_.]+", "_", name).lower() + "-"
    for entry in sys.path:
        try:
            names = os.listdir(entry or ".")
        except OSError:
            continue
        for folder in names:
            if folder.endswith(".dist-info") and folder.lower().startswith(prefix):
                return folder[len(prefix) : -len(".dist-info")]
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _git_state() -> tuple[str | None, bool | None]:
    """The checkout's commit and whether the code (not results) differs from it."""
    here = Path(__file__).resolve().parents[1]
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if out.returncode != 0:
            return None, None
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", *_CODE_PATHS],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None, None
    return out.stdout.strip(), bool(status)


def repo_relative(path: str | Path) -> str:
    """``path`` relative to the working directory when inside it, else its file name only."""
    p = Path(path).resolve()
    try:
        return p.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.name


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend, imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def agg_figure(figsize: tuple[float, float], dpi: int = 120) -> Any:
    """A matplotlib ``Figure`` of ``figsize`` [in] on an Agg canvas, without pyplot (nothing to close).

    ``dpi`` [pixels per inch] is the one :func:`save_figure` writes at, so that saving does not lay
    every text out again at another resolution.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


#: superscript digits and minus of decade tick labels
_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def decade_axis(ax: Any, low: float, high: float) -> None:
    """A logarithmic frequency (x) axis of ``ax`` from ``low`` to ``high`` (positive, data units), cheap
    to draw: labelled decades 10ⁿ in plain text (no mathtext to lay out), and the 2…9 minor ticks
    and their grid lines as two artists rather than a tick object each (the grid in the style
    of ``ax.grid(alpha=0.3)``)."""
    from matplotlib import markers, rcParams
    from matplotlib.collections import LineCollection
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

    ax.set_xscale("log")
    ax.set_xlim(low, high)
    first, last = math.floor(math.log10(low)), math.ceil(math.log10(high))
    decades = [10.0**n for n in range(first, last + 1)]
    minor = [m * d for d in decades for m in range(2, 10) if low <= m * d <= high]
    ax.xaxis.set_major_locator(FixedLocator([d for d in decades if low <= d <= high]))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: "10" + str(round(math.log10(x))).translate(_SUPERSCRIPT)))
    ax.xaxis.set_minor_locator(NullLocator())
    on_axis = ax.get_xaxis_transform()  # x in data, y in axes fractions
    grid = LineCollection(
        [[(x, 0.0), (x, 1.0)] for x in minor],
        transform=on_axis,
        colors=rcParams["grid.color"],
        linewidths=rcParams["grid.linewidth"],
        linestyles=rcParams["grid.linestyle"],
        alpha=0.3,
        zorder=1.5,
    )
    ax.add_collection(grid, autolim=False)
    ax.plot(
        minor,
        [0.0] * len(minor),
        ls="none",
        marker=markers.TICKDOWN,
        ms=rcParams["xtick.minor.size"],
        mew=rcParams["xtick.minor.width"],
        color=rcParams["xtick.color"],
        transform=on_axis,
        clip_on=False,
        scalex=False,
        scaley=False,
        zorder=1.5,
    )


#: set by a command's entry (:func:`fork_workers`): this process may fork a :class:`ForkWorker` that
#: computes beside it. Off by default, so that a sweep's pool workers, Dask workers and library callers
#: never start one (they already fill the cores).
_FORK_WORKERS = False


@contextmanager
def fork_workers(allowed: bool = True) -> Iterator[None]:
    """Let code in the block fork a worker onto a spare core (:func:`spare_core`), as a command's entry
    does; ``allowed=False`` forbids it inside the block (code that already keeps both cores busy)."""
    global _FORK_WORKERS
    before, _FORK_WORKERS = _FORK_WORKERS, allowed
    try:
        yield
    finally:
        _FORK_WORKERS = before


def spare_core() -> bool:
    """Whether a worker may compute beside this process: allowed by :func:`fork_workers`, ``os.fork``
    exists and this process may run on two cores or more."""
    if not (_FORK_WORKERS and hasattr(os, "fork")):
        return False
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return cores >= 2


def _send(fd: int, obj: Any) -> None:
    """Write ``obj`` pickled to the pipe ``fd``, its length (8 bytes) first."""
    import pickle

    payload = pickle.dumps(obj)
    view = memoryview(len(payload).to_bytes(8, "little") + payload)
    while view:
        view = view[os.write(fd, view) :]


def _receive(fd: int) -> Any:
    """One object that :func:`_send` wrote to the pipe ``fd``; ``None`` if the writer closed it first."""
    import pickle

    def read(n: int) -> bytes | None:
        chunks, left = [], n
        while left:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                return None
            chunks.append(chunk)
            left -= len(chunk)
        return b"".join(chunks)

    head = read(8)
    body = None if head is None else read(int.from_bytes(head, "little"))
    return None if body is None else pickle.loads(body)


def prepared(value: Any) -> Any:
    """A :class:`ForkWorker` job that returns what the worker prepared (``ForkWorker(lambda: work())``)."""
    return value


class ForkWorker:
    """A forked process that computes beside this one, on another core.

    On entry the worker is forked and runs ``prepare()`` at once; being a fork, ``prepare`` may use
    anything this process holds, unpickled. Each :meth:`submit` sends ``fn`` and ``args`` (pickled;
    ``fn`` a module-level function); the worker runs ``fn(prepare(), *args)``; the next :meth:`result`
    waits for it and returns what ``fn`` returned, or raises a one-line :class:`CompdesignError` if
    it raised or the worker died. One job is out at a time; a worker serves any number in turn. On
    exit the worker is killed and reaped, so none outlives the block. The worker ends at
    SIGINT/SIGTERM (default handlers): the process group's Ctrl-C is this process's to report.
    With ``fork=False``, or without ``os.fork``, everything runs here, in :meth:`result`.
    """

    #: how a failed job and a dead worker are reported, after ``what``
    FAILED, ENDED = "cannot compute it", "the worker process ended without a result"

    def __init__(self, prepare: Callable[[], Any], what: str = "worker", fork: bool = True) -> None:
        self.prepare, self.what, self.fork = prepare, what, fork
        self.pid: int | None = None
        self._job: tuple[Callable[..., Any], tuple] | None = None
        self._jobs = self._results = -1
        self._prepared: Any = None

    def __enter__(self) -> ForkWorker:
        if not (self.fork and hasattr(os, "fork")):
            return self
        jobs_r, self._jobs = os.pipe()
        self._results, results_w = os.pipe()
        sys.stdout.flush()  # nothing buffered here is written twice
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the worker: never returns into the caller's code
            try:
                os.close(self._jobs)
                os.close(self._results)
                self._serve(jobs_r, results_w)
            finally:
                os._exit(0)
        os.close(jobs_r)
        os.close(results_w)
        self.pid = pid
        return self

    def _serve(self, jobs_r: int, results_w: int) -> None:
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        try:
            prepared, failed = self.prepare(), None
        except Exception as exc:  # every job reports it
            prepared, failed = None, _one_line(exc)
        while (job := _receive(jobs_r)) is not None:
            if failed is not None:
                reply = (False, failed)
            else:
                try:
                    fn, args = job
                    reply = (True, fn(prepared, *args))
                except Exception as exc:  # reported by the parent, one line
                    reply = (False, _one_line(exc))
            _send(results_w, reply)

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        """Start ``fn(prepare(), *args)`` in the worker."""
        if self.pid is None:
            self._job = (fn, args)
            return
        try:
            _send(self._jobs, (fn, args))
        except OSError:  # the worker died: result() reports it
            pass

    def result(self) -> Any:
        """What the submitted ``fn`` returned; :class:`CompdesignError` naming ``what`` if it failed."""
        if self.pid is None:
            if self._job is None:
                raise CompdesignError(f"{self.what}: nothing was submitted")
            (fn, args), self._job = self._job, None
            if self._prepared is None:
                self._prepared = self.prepare()
            return fn(self._prepared, *args)
        reply = _receive(self._results)
        if reply is None:
            _, status = os.waitpid(self.pid, 0)
            self.pid = None
            how = (
                f"signal {os.WTERMSIG(status)}"
                if os.WIFSIGNALED(status)
                else f"exit {os.waitstatus_to_exitcode(status)}"
            )
            raise CompdesignError(f"{self.what}: {self.ENDED} ({how})")
        ok, value = reply
        if not ok:
            raise CompdesignError(f"{self.what}: {self.FAILED}: {value}")
        return value

    def __exit__(self, *exc: object) -> None:
        for fd in (self._jobs, self._results):
            if fd >= 0:
                os.close(fd)
        self._jobs = self._results = -1
        if self.pid is not None:
            import signal

            os.kill(self.pid, signal.SIGKILL)
            os.waitpid(self.pid, 0)
            self.pid = None


def _one_line(exc: Exception) -> str:
    return str(exc) if isinstance(exc, CompdesignError) else f"{type(exc).__name__}: {exc}"


class FigureWorker(ForkWorker):
    """A :class:`ForkWorker` that draws a figure, so that matplotlib's import and the figure's fixed
    layout (``prepare``: imports, axes, a first draw) run on another core while this process computes
    what the figure shows; ``what`` names the figure's flag."""

    FAILED, ENDED = "cannot draw it", "the drawing process ended without drawing it"

    def _serve(self, jobs_r: int, results_w: int) -> None:
        import_agg_for_drawing()
        super()._serve(jobs_r, results_w)


def import_agg_for_drawing() -> None:
    """Import matplotlib's ``Figure`` and Agg canvas in a process that only draws (a forked
    :class:`FigureWorker`), without the property tables that matplotlib writes into the docstring of
    each artist class's ``set()`` as the class is defined (``matplotlib.artist.kwdoc``): a third of
    the import's CPU time, for text that only ``help()`` shows. Every class, method and signature is
    the same, and so is every drawing. Nothing is done if ``matplotlib.figure`` is imported already
    (then its classes exist, with their docstrings); a matplotlib without ``kwdoc`` is imported as it
    is."""
    if "matplotlib.figure" in sys.modules:
        return
    from matplotlib import artist

    kwdoc = getattr(artist, "kwdoc", None)
    if kwdoc is not None:
        artist.kwdoc = lambda artist: ""
    try:
        from matplotlib import figure  # noqa: F401
        from matplotlib.backends import backend_agg  # noqa: F401
    finally:
        if kwdoc is not None:
            artist.kwdoc = kwdoc


#: zlib level of every PNG: the pixels are the same at any level; 1 encodes about 1.5× faster
#: than Pillow's default 6 for files about 10 % larger
PNG_COMPRESS_LEVEL = 1


class TextLayer:
    """A figure's fixed texts (tick labels, axis labels, titles outside its axes) drawn once, before the
    figure's data exist, then pasted into every later drawing of it instead of drawn again: text is
    most of what drawing a figure costs (:func:`save_figure`).

    Made from a drawn figure (``fig.canvas.draw()`` done) and its fixed ``texts``: it keeps the
    drawing's pixels in each text's box (the text's window extent, widened by :data:`TEXT_MARGIN_PX`)
    and draws the figure again with the texts hidden, to keep the same boxes as they are without
    them. The pasted drawing is the one drawn in one go, pixel for pixel, when nothing but the texts
    differs between the two drawings outside the boxes (checked here, or the layer is not
    :attr:`usable`) and a later drawing with the texts hidden leaves the boxes as they were without
    them (checked by :meth:`paste`): then nothing else draws in the boxes, and what the texts draw
    there does not depend on when they are drawn.

    Attributes
    ----------
    texts : the fixed text artists
    mask : (H, W) bool, the pixels of the texts' boxes (rows from the top)
    drawn, bare : (M,) uint32 (RGBA bytes), the mask's pixels with the texts and without them
    state : each text's string, position, rotation, colour and size, as when the layer was made
    usable : whether the texts draw nothing outside the mask
    """

    def __init__(self, fig: Any, texts: list) -> None:
        import numpy as np

        renderer = fig.canvas.get_renderer()
        self.texts = [t for t in texts if t.get_visible()]
        drawn = _pixels(fig).copy()
        height, width = drawn.shape
        self.mask = np.zeros((height, width), dtype=bool)
        for text in self.texts:
            box = text.get_window_extent(renderer)
            if not text.get_text() or not np.isfinite(box.bounds).all():
                continue
            x0, x1 = max(math.floor(box.x0) - TEXT_MARGIN_PX, 0), min(math.ceil(box.x1) + TEXT_MARGIN_PX, width)
            y0 = max(height - math.ceil(box.y1) - TEXT_MARGIN_PX, 0)  # rows count from the top
            y1 = min(height - math.floor(box.y0) + TEXT_MARGIN_PX, height)
            self.mask[y0:y1, x0:x1] = True
        with self.hidden():
            fig.canvas.draw()
            bare = _pixels(fig)
            self.usable = not ((drawn != bare) & ~self.mask).any()
            self.drawn, self.bare = drawn[self.mask], bare[self.mask]
            self.state = self._state()

    def _state(self) -> list[tuple]:
        return [
            (t.get_text(), tuple(t.get_position()), t.get_rotation(), str(t.get_color()), t.get_fontsize())
            for t in self.texts
        ]

    @contextmanager
    def hidden(self) -> Iterator[None]:
        """The texts hidden for the block."""
        for text in self.texts:
            text.set_visible(False)
        try:
            yield
        finally:
            for text in self.texts:
                text.set_visible(True)

    def paste(self, fig: Any) -> bool:
        """Draw ``fig`` with the texts hidden and paste them in: ``True``; ``False`` (nothing pasted, the
        figure left to be drawn in one go) if the layer is not usable, a text changed since it was made
        or something else drew in the texts' boxes."""
        import numpy as np

        if not self.usable:
            return False
        with self.hidden():
            if self._state() != self.state:
                return False
            fig.canvas.draw()
        pixels = _pixels(fig)
        if not np.array_equal(pixels[self.mask], self.bare):
            return False
        pixels[self.mask] = self.drawn
        return True


#: pixels around a text's window extent that its drawing may touch (antialiased glyph edges)
TEXT_MARGIN_PX = 2


def _pixels(fig: Any) -> Any:
    """The drawn canvas of ``fig``, (H, W) uint32: one RGBA pixel each (a view: writing it writes the canvas)."""
    import numpy as np

    return np.asarray(fig.canvas.buffer_rgba()).view(np.uint32)[..., 0]


def save_figure(
    fig: Any, path: str | Path, dpi: int = 120, tight: bool = True, texts: TextLayer | None = None, drawn: bool = False
) -> Path:
    """Render ``fig`` to PNG, close it and write it atomically.

    ``tight``: crop to the drawn content (``bbox_inches="tight"``, which costs a second
    draw); a figure whose axes are placed at fixed positions passes ``False``. ``texts``: the
    figure's fixed texts drawn beforehand (:class:`TextLayer`, figures at ``dpi`` and not
    cropped): pasted in rather than drawn again when the layer allows it, the same PNG.
    ``drawn``: the canvas holds the figure drawn at ``dpi`` already (not cropped): encoded as it is.
    """
    buf = io.BytesIO()
    pil_kwargs = {"compress_level": PNG_COMPRESS_LEVEL}
    if not tight and fig.dpi == dpi and (drawn or texts is not None and texts.paste(fig)):
        from matplotlib.image import imsave

        # what savefig writes after its own drawing (FigureCanvasAgg.print_png)
        imsave(buf, fig.canvas.buffer_rgba(), format="png", origin="upper", dpi=dpi, pil_kwargs=pil_kwargs)
    else:
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight" if tight else None, pil_kwargs=pil_kwargs)
    if fig.canvas.manager is not None:  # a pyplot figure
        pyplot().close(fig)
    return write_atomic(path, buf.getvalue())
