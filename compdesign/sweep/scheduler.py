"""Running a sweep's chunks: in-process, on a local process pool, or on a Dask cluster.

A sweep is cut into chunks, each an independent task ``fn(task) -> columns``
(``columns``: name → (rows,) array). The same chunks go through the same
module-level function in every mode, so the results are bitwise identical
whatever runs them.

Chunks are written as they finish, one Parquet file each, into a
:class:`ChunkStore` (``<out>.chunks/``). Its manifest holds the hash of the
sweep's full definition; a resumed run reuses the chunk files of the same sweep
and refuses those of another. The caller assembles the final table from the
store in chunk order and removes the folder.

Modes (:class:`Execution`):

* ``workers=1``: in the calling process;
* ``workers=N`` (default ``os.cpu_count()``): a ``ProcessPoolExecutor`` whose
  workers are spawned with a single-threaded BLAS (:data:`WORKER_ENVIRON`; the
  setting only takes effect in a fresh interpreter). As with any spawned pool, a
  script that calls a sweep needs the ``if __name__ == "__main__":`` guard. A
  command's own process, whose BLAS is single-threaded already, forks them instead
  (``Execution(fork=True)``): they inherit its imports and start at once;
* ``scheduler="tcp://HOST:PORT"``: ``dask.distributed.Client`` on a running
  scheduler; its workers need the same compdesign installed.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

from compdesign._util import write_atomic
from compdesign.errors import CompdesignError

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor

#: the manifest file of a chunk folder
MANIFEST = "sweep.json"
#: Parquet schema-metadata keys of a chunk file
HASH_KEY, CHUNK_KEY = b"compdesign.sweep", b"compdesign.chunk"
#: seconds to wait for a Dask scheduler
CONNECT_TIMEOUT_S = 10
#: environment of the local pool's workers: single-threaded BLAS. The kernels work on many tiny
#: matrices, where BLAS threads only contend for the cores (with 2 workers on 2 cores a threaded
#: OpenBLAS made the ZOH discretisation about 10× slower); Dask's nanny sets the same by default.
WORKER_ENVIRON = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class Execution:
    """Where chunks run.

    Attributes
    ----------
    workers : processes of the local pool; 1 runs in-process; ``None`` = every core
    scheduler : address of a Dask scheduler (``tcp://HOST:PORT``); overrides ``workers``
    progress : show a progress bar on stderr
    fork : fork the local pool's workers from this process, which has imported what they need,
        rather than spawn fresh interpreters: for a command's own process, whose entry point made
        its BLAS single-threaded (:data:`WORKER_ENVIRON`; with any other setting they are spawned)
    """

    workers: int | None = None
    scheduler: str | None = None
    progress: bool = False
    fork: bool = False

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 1:
            raise CompdesignError(f"--workers {self.workers}: need at least one worker")
        if self.scheduler is not None:
            parse_address(self.scheduler)

    def describe(self) -> str:
        if self.scheduler:
            return f"Dask scheduler {self.scheduler}"
        n = self.workers or os.cpu_count() or 1
        return "in-process" if n == 1 else f"{n} local processes"


class ChunkStore:
    """The chunk files of one sweep in ``folder``, tied to the sweep's definition hash.

    The chunks this store wrote are kept in memory too, so that :meth:`table` reads back only
    the chunks of an interrupted run (``--resume``).
    """

    def __init__(self, folder: str | Path, digest: str, definition: dict, chunks: int):
        self.folder, self.digest, self.definition, self.chunks = Path(folder), digest, definition, chunks
        #: chunk index → the ``pyarrow.Table`` this store wrote to its file
        self._written: dict[int, Any] = {}

    def path(self, index: int) -> Path:
        return self.folder / f"chunk-{index:05d}.parquet"

    def check(self, resume: bool) -> None:
        """Refuse a folder that belongs to another sweep, or any folder without ``resume``; writes nothing."""
        manifest = self.folder / MANIFEST
        if not self.folder.exists() or not manifest.exists() and not any(self.folder.glob("chunk-*.parquet")):
            return  # nothing there, or a folder killed before its manifest was in place
        if not resume:
            raise CompdesignError(
                f"{self.folder}: chunks of an unfinished sweep are there: add --resume to "
                f"continue it, or delete the folder to start over"
            )
        try:
            stored = json.loads(manifest.read_text(encoding="utf-8"))["hash"]
        except (OSError, ValueError, KeyError, TypeError):
            raise CompdesignError(
                f"{manifest}: missing or unreadable: not a sweep's chunk folder (delete it to start over)"
            ) from None
        if stored != self.digest:
            raise CompdesignError(
                f"{self.folder}: the chunks belong to a different sweep (definition "
                f"{stored[:12]}, this one {self.digest[:12]}): rerun that sweep's command "
                f"with --resume, or delete the folder"
            )

    def finished(self) -> set[int]:
        """Indices of the chunks already written (by this sweep)."""
        return {i for i in range(self.chunks) if self._finished(i)}

    def _finished(self, index: int) -> bool:
        """A readable chunk file of this sweep (an unreadable one is recomputed)."""
        path = self.path(index)
        if not path.is_file():
            return False
        import pyarrow.parquet as pq  # only once a chunk is there: a fresh sweep imports it while its workers compute

        try:
            meta = pq.read_schema(path).metadata or {}
        except (OSError, ValueError):
            return False
        if meta.get(HASH_KEY) != self.digest.encode():
            raise CompdesignError(f"{path}: belongs to a different sweep: delete {self.folder} to start over")
        return meta.get(CHUNK_KEY) == str(index).encode()

    def write(self, index: int, columns: dict) -> None:
        """Write one chunk atomically; the first one creates the folder and its manifest.

        So a sweep that fails before its first chunk (no cluster, a bad value) leaves nothing.
        """
        import pyarrow as pa

        from compdesign._util import to_json

        if not (self.folder / MANIFEST).exists():
            write_atomic(
                self.folder / MANIFEST,
                to_json({"hash": self.digest, "chunks": self.chunks, "definition": self.definition}) + "\n",
            )
        table = pa.table(columns).replace_schema_metadata(
            {HASH_KEY: self.digest.encode(), CHUNK_KEY: str(index).encode()}
        )
        write_atomic(self.path(index), parquet_bytes(table))
        self._written[index] = table

    def table(self, metadata: dict, rows: dict | None = None) -> Any:
        """Every chunk, in order, as one ``pyarrow.Table`` with ``metadata`` (JSON-ready) attached.

        Each chunk must carry this sweep's definition hash and its own index (and, with
        ``rows``: index → row count, that many rows), so a table never mixes the rows of two
        sweeps; a foreign or damaged chunk is an error naming the file. The chunks written by
        this store are taken from memory, the others read from their files.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        from compdesign._util import to_json

        parts = []
        for i in range(self.chunks):
            path, part = self.path(i), self._written.get(i)
            try:
                part = pq.read_table(path) if part is None else part
            except (OSError, ValueError) as exc:
                raise CompdesignError(
                    f"{path}: unreadable chunk ({exc}): rerun with --resume to recompute it"
                ) from None
            meta = part.schema.metadata or {}
            if meta.get(HASH_KEY) != self.digest.encode() or meta.get(CHUNK_KEY) != str(i).encode():
                raise CompdesignError(
                    f"{path}: not chunk {i} of this sweep (definition {self.digest[:12]}): "
                    f"another run wrote into {self.folder}; delete it and rerun"
                )
            if rows is not None and part.num_rows != rows[i]:
                raise CompdesignError(
                    f"{path}: {part.num_rows} rows, chunk {i} of this sweep has {rows[i]}: "
                    f"delete {self.folder} and rerun"
                )
            parts.append(part.replace_schema_metadata(None))
        return pa.concat_tables(parts).replace_schema_metadata({b"compdesign": to_json(metadata).encode()})

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def parquet_bytes(table: Any) -> bytes:
    """A ``pyarrow.Table`` serialised as a Parquet file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def run_chunks(
    fn: Callable[[Any], dict],
    tasks: Callable[[], dict],
    store: ChunkStore,
    execution: Execution,
    rows: dict,
    label: str,
    imports: tuple[str, ...] = (),
) -> int:
    """Run ``fn(task)`` for every chunk not yet in ``store`` and write each result as it finishes.

    Parameters
    ----------
    fn : module-level function, task → columns
    tasks : called once, when the workers are starting: chunk index → picklable task, for every chunk
        of the sweep (building them, e.g. the sample table, overlaps the pool's start-up)
    store : the chunk store, checked; chunks it holds are skipped
    execution : where to run
    rows : chunk index → rows of the chunk, for every chunk (the progress bar, the pending count)
    label : progress-bar label
    imports : modules a pool's workers import while ``tasks`` is called (besides ``fn``'s)

    Returns
    -------
    the number of chunks reused from the store
    """
    done = store.finished()

    def pending() -> dict:
        return {i: t for i, t in tasks().items() if i not in done}

    results = _results(fn, pending, len(rows) - len(done), execution, store.digest, imports)
    bar = None
    if execution.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=sum(rows.values()),
            initial=sum(rows[i] for i in done),
            unit="row",
            desc=label,
            file=sys.stderr,
            dynamic_ncols=True,
        )
    with bar or nullcontext():
        for index, columns in results:
            store.write(index, columns)
            if bar is not None:
                bar.update(rows[index])
    return len(done)


def _results(
    fn: Callable[[Any], dict],
    pending: Callable[[], dict],
    count: int,
    execution: Execution,
    digest: str,
    imports: tuple[str, ...],
) -> Iterator[tuple[int, dict]]:
    """An iterator of (index, columns) for the ``count`` chunks ``pending()`` gives, in completion order.

    A Dask scheduler is connected to right away, so that a bad address fails before any output.
    """
    if not count:
        return iter(())
    if execution.scheduler:
        client = _connect(execution.scheduler)
        return _dask(fn, pending(), client, digest)
    workers = min(execution.workers or os.cpu_count() or 1, count)
    if workers == 1:
        return ((index, fn(task)) for index, task in pending().items())
    return _pool(fn, pending, workers, (fn.__module__, *imports), start_method(execution))


def start_method(execution: Execution) -> str:
    """How the local pool starts its workers: ``fork`` for ``Execution(fork=True)`` where this process's
    BLAS settings are :data:`WORKER_ENVIRON` and ``os.fork`` exists, else ``spawn``."""
    single = all(os.environ.get(k) == v for k, v in WORKER_ENVIRON.items())
    return "fork" if execution.fork and single and hasattr(os, "fork") else "spawn"


def _pool(
    fn: Callable[[Any], dict], pending: Callable[[], dict], workers: int, imports: tuple[str, ...], method: str
) -> Iterator[tuple[int, dict]]:
    """The local process pool, its workers started by ``method`` (``fork`` or ``spawn``): every worker
    started at once (a spawned one importing ``imports`` while ``pending()`` builds the tasks here; a forked
    one inherits them, imported here first), then
    every chunk submitted, results as they complete.

    Workers ignore SIGINT (a Ctrl-C reaches the whole process group; the parent alone
    handles it), inherited from the parent, which blocks SIGINT while it spawns them. If
    the parent stops early, for an interrupt (SIGINT, or SIGTERM turned into
    :class:`~compdesign.errors.Interrupted` by the CLI), an error or a closed generator,
    the workers are terminated (and killed after :data:`TERMINATE_GRACE_S`), so no
    process outlives it; further signals are ignored meanwhile, so a second Ctrl-C
    cannot interrupt the clean-up.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if method == "fork":  # imported here once, inherited by every worker
        _warm(imports)
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(method), initializer=_worker_init)
    finished = False
    try:
        with _environ(WORKER_ENVIRON), _sigint_blocked():  # spawn starts a worker per task submitted to a busy pool
            for _ in range(workers):
                pool.submit(_warm, imports)
        tasks = pending()
        with _environ(WORKER_ENVIRON), _sigint_blocked():
            futures = {pool.submit(fn, task): index for index, task in tasks.items()}
        for future in as_completed(futures):
            yield futures[future], future.result()
        finished = True
    finally:
        if finished:
            pool.shutdown()
        else:
            _terminate(pool)


def _warm(modules: tuple[str, ...]) -> None:
    """A pool worker's first task: import ``modules``."""
    from importlib import import_module

    for name in modules:
        import_module(name)


#: seconds the workers of an interrupted pool get to end after SIGTERM, before SIGKILL
TERMINATE_GRACE_S = 2.0


def _worker_init() -> None:
    """A pool worker ignores SIGINT and ends at SIGTERM (a forked one would inherit the command's handlers)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextmanager
def _sigint_blocked() -> Iterator[None]:
    """SIGINT blocked in this thread inside the block (delivered after it); children inherit the mask."""
    import signal

    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _terminate(pool: ProcessPoolExecutor) -> None:
    """End a pool's workers now: SIGTERM, then SIGKILL after the grace period; signals ignored meanwhile."""
    import signal
    import threading
    import time

    main = threading.current_thread() is threading.main_thread()
    if main:
        saved = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            if proc.is_alive():
                proc.terminate()
        deadline = time.monotonic() + TERMINATE_GRACE_S
        for proc in processes:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
    finally:
        if main:
            for sig, handler in saved.items():
                signal.signal(sig, handler)


@contextmanager
def _environ(values: dict) -> Iterator[None]:
    """``os.environ`` updated with ``values`` inside the block, restored after it."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _connect(address: str) -> Any:
    """A ``dask.distributed.Client`` on ``address``, once :func:`probe` found a scheduler there."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise CompdesignError("--scheduler needs dask.distributed: pip install 'compdesign[dask]'") from None
    probe(address)
    # the client logs a lost connection with tracebacks; the sweep reports it in one line instead
    for name in ["distributed", *logging.root.manager.loggerDict]:
        if name == "distributed" or name.startswith("distributed."):
            logging.getLogger(name).setLevel(logging.CRITICAL)
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise CompdesignError(f"--scheduler {address}: cannot connect ({exc})") from None


def _dask(fn: Callable[[Any], dict], pending: dict, client: Any, digest: str) -> Iterator[tuple[int, dict]]:
    """The same chunks on a Dask cluster; task keys name the sweep and the chunk.

    A scheduler that goes away mid-sweep (its futures cancelled, the connection closed)
    is a one-line error; the chunks finished until then stay for ``--resume``.
    """
    from concurrent.futures import CancelledError

    from dask.distributed import as_completed

    address = client.scheduler.address
    try:
        futures = {
            client.submit(fn, task, key=f"compdesign-sweep-{digest[:16]}-{index:05d}", pure=False): index
            for index, task in pending.items()
        }
        by_key = {f.key: i for f, i in futures.items()}
        try:
            for future in as_completed(list(futures), loop=client.loop):
                yield by_key[future.key], future.result()
        except (CancelledError, OSError, TimeoutError) as exc:
            reason = " ".join(str(exc).split())[:200]
            raise CompdesignError(
                f"--scheduler {address}: lost the cluster mid-sweep ({type(exc).__name__}: "
                f"{reason}); the finished chunks are kept: rerun with --resume"
            ) from None
    finally:
        try:
            client.close(timeout=CLOSE_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - a dead scheduler cannot be closed cleanly; nothing is left to free
            pass


#: seconds to close the client of a finished or failed Dask sweep
CLOSE_TIMEOUT_S = 3


# --------------------------------------------------------------------------- what listens at --scheduler
#: protocols a Dask client connects with (only tcp is probed)
PROTOCOLS = ("tcp", "tls")
#: seconds to wait for a connection, then for the scheduler's greeting
PROBE_TIMEOUT_S = 3.0


def parse_address(address: str) -> tuple[str, str, int]:
    """(protocol, host, port) of ``tcp://HOST:PORT``; exit 2 on anything else."""
    where = f"--scheduler {address}"
    if "://" not in address:
        raise CompdesignError(f"{where}: expected an address such as tcp://127.0.0.1:8786")
    try:
        parts = urlsplit(address)
        port = parts.port
    except ValueError as exc:
        raise CompdesignError(f"{where}: not an address ({exc})") from None
    if parts.scheme not in PROTOCOLS:
        raise CompdesignError(
            f"{where}: unknown protocol {parts.scheme!r} (a Dask scheduler listens on "
            f"{' or '.join(p + '://' for p in PROTOCOLS)})"
        )
    if not parts.hostname or port is None or parts.path not in ("", "/"):
        raise CompdesignError(f"{where}: expected {parts.scheme}://HOST:PORT, e.g. tcp://127.0.0.1:8786")
    return parts.scheme, parts.hostname, port


def probe(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Refuse (exit 2), within about ``2 * timeout_s``, an address where no Dask scheduler answers.

    A Dask scheduler greets a new connection at once with its handshake (msgpack with
    ``compression`` and ``python``); an HTTP server (the dashboard, port 8787 by default)
    waits for a request, so a silent peer is asked ``GET /`` and its status line reported.
    """
    protocol, host, port = parse_address(address)
    where = f"--scheduler {address}"
    if protocol != "tcp":
        return
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except ConnectionRefusedError:
        raise CompdesignError(
            f"{where}: connection refused: nothing listens on {host}:{port} (start one "
            f"with: dask scheduler --port {port})"
        ) from None
    except TimeoutError:
        raise CompdesignError(
            f"{where}: no answer from {host}:{port} within {timeout_s:g} s (firewall or wrong host?)"
        ) from None
    except OSError as exc:
        raise CompdesignError(f"{where}: cannot connect: {exc.strerror or exc}") from None
    with sock:
        sock.settimeout(timeout_s)
        try:
            greeting = sock.recv(512)
        except TimeoutError:
            greeting = None
        except OSError as exc:
            raise CompdesignError(f"{where}: the connection failed: {exc.strerror or exc}") from None
        if greeting and b"compression" in greeting and b"python" in greeting:
            return
        if greeting is None:  # silent: an HTTP server waits for a request
            try:
                sock.sendall(f"GET / HTTP/1.0\r\nHost: {host}\r\n\r\n".encode())
                reply = sock.recv(512)
            except OSError:
                reply = b""
            if reply.startswith(b"HTTP/"):
                status = reply.split(b"\r\n", 1)[0].decode("latin-1")
                hint = " (Dask's dashboard? the scheduler itself listens on 8786 by default)"
                raise CompdesignError(f"{where}: an HTTP server answered ({status}), not a Dask scheduler{hint}")
            raise CompdesignError(
                f"{where}: something listens on {host}:{port} but sent no Dask handshake within {timeout_s:g} s"
            )
        first = greeting.splitlines()[0][:60].decode("latin-1") if greeting.strip() else ""
        shown = first if first.isprintable() and first else f"{len(greeting)} bytes"
        raise CompdesignError(f"{where}: not a Dask scheduler: it greeted with {shown!r}")
