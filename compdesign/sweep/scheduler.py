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
  setting only takes effect in a fresh interpreter, hence spawn rather than
  fork). As with any spawned pool, a script that calls a sweep needs the
  ``if __name__ == "__main__":`` guard;
* ``scheduler="tcp://HOST:PORT"``: ``dask.distributed.Client`` on a running
  scheduler; its workers need the same compdesign installed.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from compdesign._util import write_atomic
from compdesign.errors import CompdesignError

#: the manifest file of a chunk folder
MANIFEST = "sweep.json"
#: Parquet schema-metadata keys of a chunk file
HASH_KEY, CHUNK_KEY = b"compdesign.sweep.run", b"compdesign.chunk"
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
    """

    workers: int | None = None
    scheduler: str | None = None
    progress: bool = False

    def __post_init__(self):
        if self.workers is not None and self.workers < 1:
            raise CompdesignError(f"--workers {self.workers}: need at least one worker")
        if self.scheduler is not None and "://" not in self.scheduler:
            raise CompdesignError(f"--scheduler {self.scheduler}: expected an address such as tcp://127.0.0.1:8786")

    def describe(self) -> str:
        if self.scheduler:
            return f"Dask scheduler {self.scheduler}"
        n = self.workers or os.cpu_count() or 1
        return "in-process" if n == 1 else f"{n} local processes"


class ChunkStore:
    """The chunk files of one sweep in ``folder``, tied to the sweep's definition hash."""

    def __init__(self, folder: str | Path, digest: str, definition: dict, chunks: int):
        self.folder, self.digest, self.definition, self.chunks = Path(folder), digest, definition, chunks

    def path(self, index: int) -> Path:
        return self.folder / f"chunk-{index:05d}.parquet"

    def check(self, resume: bool) -> None:
        """Refuse a folder that belongs to another sweep, or any folder without ``resume``; writes nothing."""
        manifest = self.folder / MANIFEST
        if not self.folder.exists() or not manifest.exists() and not any(self.folder.glob("chunk-*.parquet")):
            return  # nothing there, or a folder killed before its manifest was in place
        if not resume:
            raise CompdesignError(f"{self.folder}: chunks of an unfinished sweep are there: add --resume to "
                                  f"continue it, or delete the folder to start over")
        try:
            stored = json.loads(manifest.read_text(encoding="utf-8"))["hash"]
        except (OSError, ValueError, KeyError, TypeError):
            raise CompdesignError(f"{manifest}: missing or unreadable: not a sweep's chunk folder "
                                  f"(delete it to start over)") from None
        if stored != self.digest:
            raise CompdesignError(f"{self.folder}: the chunks belong to a different sweep (definition "
                                  f"{stored[:12]}, this one {self.digest[:12]}): rerun that sweep's command "
                                  f"with --resume, or delete the folder")

    def finished(self) -> set[int]:
        """Indices of the chunks already written (by this sweep)."""
        return {i for i in range(self.chunks) if self._finished(i)}

    def _finished(self, index: int) -> bool:
        """A readable chunk file of this sweep (an unreadable one is recomputed)."""
        import pyarrow.parquet as pq

        path = self.path(index)
        if not path.is_file():
            return False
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
            write_atomic(self.folder / MANIFEST, to_json({"hash": self.digest, "chunks": self.chunks,
                                                          "definition": self.definition}) + "\n")
        table = pa.table(columns).replace_schema_metadata({HASH_KEY: self.digest.encode(),
                                                           CHUNK_KEY: str(index).encode()})
        write_atomic(self.path(index), parquet_bytes(table))

    def table(self, metadata: dict):
        """Every chunk, in order, as one ``pyarrow.Table`` with ``metadata`` (JSON-ready) attached."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        from compdesign._util import to_json

        table = pa.concat_tables([pq.read_table(self.path(i)) for i in range(self.chunks)])
        return table.replace_schema_metadata({b"compdesign": to_json(metadata).encode()})

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def parquet_bytes(table) -> bytes:
    """A ``pyarrow.Table`` serialised as a Parquet file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def run_chunks(fn, tasks: dict, store: ChunkStore, execution: Execution, rows: dict, label: str) -> int:
    """Run ``fn(tasks[i])`` for every chunk not yet in ``store`` and write each result as it finishes.

    Parameters
    ----------
    fn : module-level function, task → columns
    tasks : chunk index → picklable task, for every chunk of the sweep
    store : the chunk store, checked; chunks it holds are skipped
    execution : where to run
    rows : chunk index → rows of the chunk (for the progress bar)
    label : progress-bar label

    Returns
    -------
    the number of chunks reused from the store
    """
    from tqdm import tqdm

    done = store.finished()
    pending = {i: t for i, t in tasks.items() if i not in done}
    results = _results(fn, pending, execution, store.digest)
    bar = tqdm(total=sum(rows.values()), initial=sum(rows[i] for i in done), unit="row", desc=label,
               file=sys.stderr, disable=not execution.progress, dynamic_ncols=True)
    with bar:
        for index, columns in results:
            store.write(index, columns)
            bar.update(rows[index])
    return len(done)


def _results(fn, pending: dict, execution: Execution, digest: str):
    """An iterator of (index, columns) for every pending chunk, in completion order.

    A Dask scheduler is connected to right away, so that a bad address fails before any output.
    """
    if not pending:
        return iter(())
    if execution.scheduler:
        return _dask(fn, pending, _connect(execution.scheduler), digest)
    workers = min(execution.workers or os.cpu_count() or 1, len(pending))
    if workers == 1:
        return ((index, fn(task)) for index, task in pending.items())
    return _pool(fn, pending, workers)


def _pool(fn, pending: dict, workers: int):
    """The local process pool: every chunk submitted at once, results as they complete."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        with _environ(WORKER_ENVIRON):  # spawn starts the workers as tasks are submitted
            futures = {pool.submit(fn, task): index for index, task in pending.items()}
        try:
            for future in as_completed(futures):
                yield futures[future], future.result()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


@contextmanager
def _environ(values: dict):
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


def _connect(address: str):
    """A ``dask.distributed.Client`` on ``address``."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise CompdesignError("--scheduler needs dask.distributed: pip install 'compdesign[dask]'") from None
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise CompdesignError(f"--scheduler {address}: cannot connect ({exc})") from None


def _dask(fn, pending: dict, client, digest: str):
    """The same chunks on a Dask cluster; task keys name the sweep and the chunk."""
    from dask.distributed import as_completed

    with client:
        futures = {client.submit(fn, task, key=f"compdesign-sweep-{digest[:16]}-{index:05d}", pure=False): index
                   for index, task in pending.items()}
        by_key = {f.key: i for f, i in futures.items()}
        for future in as_completed(list(futures), loop=client.loop):
            yield by_key[future.key], future.result()
