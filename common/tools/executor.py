"""Where sweeps run: a pure task function over many items, on a local process pool or a Dask cluster.

A sweep (``bilateral stress``, ``bilateral sim --compare``) hands :func:`run_tasks` a module-level
function ``fn(item) -> result`` that depends on its item only (scenario + condition + seed ->
metrics), so any backend gives the same results bit for bit. Outcomes arrive in completion order,
for streaming to disk and a progress bar; a task that raises is an :class:`Outcome` with its error,
never the end of the sweep.

- :class:`LocalPool`: ``jobs`` processes (``concurrent.futures``), or in-process when ``jobs`` is 1.
  A worker process that dies takes the pool with it: the unfinished tasks run again in a new pool,
  up to ``retries`` times each.
- :class:`DaskCluster`: any Dask distributed scheduler (``tcp://HOST:PORT``). The workers must
  import the same ``bilateral`` code (checked on connecting, by :func:`code_fingerprint`). A lost
  worker's tasks are rescheduled by Dask, then retried ``retries`` times.
- :func:`loopback_cluster`: the stock ``dask scheduler`` and ``dask worker`` processes on
  127.0.0.1, for the tests and the bench.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import signal
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import UserError

DEFAULT_RETRIES = 2
ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("common", "master", "slave", "netem")


def code_fingerprint(root: Path = ROOT) -> str:
    """A hash of the project's sources (.py, .toml) as this process imports them: two processes
    with the same fingerprint run the same code, so a task gives them the same result."""
    h = hashlib.sha256()
    for pkg in PACKAGES:
        for f in sorted(p for ext in ("*.py", "*.toml") for p in (root / pkg).rglob(ext)):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class Outcome:
    """One finished task: its index in the submitted items, and its value or its error."""
    index: int
    value: Any = None
    error: str = ""  # "" = the task returned; else "ExceptionType: message"

    @property
    def ok(self) -> bool:
        return not self.error


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[-1] if text else ''}".rstrip(": ")


def describe(exc: BaseException) -> str:
    """One line for a table: "Type: message (at file.py:line)"."""
    tb = traceback.extract_tb(exc.__traceback__)
    return _describe(exc) + (f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else "")


def guarded(fn: Callable, item) -> tuple[bool, Any]:
    """Runs in the worker: (True, fn(item)), or (False, "Type: message") if it raised."""
    try:
        return True, fn(item)
    except Exception as exc:  # a failing run is a result, not the end of the sweep
        return False, describe(exc)


def _outcome(index: int, packed: tuple[bool, Any]) -> Outcome:
    ok, value = packed
    return Outcome(index, value) if ok else Outcome(index, None, value)


class LocalPool:
    """``jobs`` worker processes on this machine (in-process if ``jobs`` is 1)."""

    def __init__(self, jobs: int, retries: int = DEFAULT_RETRIES):
        if jobs < 1:
            raise UserError(f"--jobs must be >= 1, got {jobs}")
        self.jobs, self.retries = jobs, retries
        self._pool: ProcessPoolExecutor | None = None

    @property
    def description(self) -> str:
        return f"{self.jobs} local process" + ("es" if self.jobs > 1 else "")

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=exc[0] is None, cancel_futures=True)
            self._pool = None

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.jobs)
        return self._pool

    def map(self, fn: Callable, items: list) -> Iterator[Outcome]:
        task = functools.partial(guarded, fn)
        if self.jobs == 1:
            for i, item in enumerate(items):
                yield _outcome(i, task(item))
            return
        todo = list(range(len(items)))
        tries = dict.fromkeys(todo, 0)
        while todo:
            pool = self._get_pool()
            futures = {pool.submit(task, items[i]): i for i in todo}
            todo = []
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = futures[fut]
                    try:
                        packed = fut.result()
                    except BrokenProcessPool:  # a worker died: every unfinished task is lost
                        tries[i] += 1
                        if tries[i] > self.retries:
                            yield Outcome(i, None, f"worker process died ({tries[i]} attempts)")
                        else:
                            todo.append(i)
                        continue
                    yield _outcome(i, packed)
            if todo:
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
                todo.sort()


class DaskCluster:
    """A Dask distributed scheduler at ``address`` and whatever workers it has."""

    def __init__(self, address: str, retries: int = DEFAULT_RETRIES, worker_timeout_s: float = 60.0,
                 connect_timeout_s: float = 10.0):
        if not address.startswith(("tcp://", "tls://", "inproc://", "ucx://", "ws://", "wss://")):
            raise UserError(f"--scheduler must be an address like tcp://HOST:PORT, got {address!r}")
        self.address, self.retries, self.worker_timeout_s = address, retries, worker_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self._client = None

    @property
    def description(self) -> str:
        n = len(self._client.scheduler_info(n_workers=-1)["workers"]) if self._client else 0
        return f"Dask cluster {self.address} ({n} workers)"

    def __enter__(self) -> DaskCluster:
        try:
            from distributed import Client
        except ModuleNotFoundError:  # pragma: no cover - a dependency
            raise UserError("--scheduler needs Dask distributed: pip install distributed") from None
        try:
            self._client = Client(self.address, timeout=f"{self.connect_timeout_s}s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise UserError(f"--scheduler {self.address}: cannot connect ({_describe(exc)})") from None
        try:
            self._client.wait_for_workers(1, timeout=self.worker_timeout_s)
        except TimeoutError:
            self._client.close()
            raise UserError(f"--scheduler {self.address}: no worker joined within {self.worker_timeout_s:g} s "
                            "(start one: dask worker ADDRESS)") from None
        self._check_code()
        return self

    def _local_fingerprint(self) -> str:
        return code_fingerprint()

    def _check_code(self) -> None:
        """Every worker present must run this checkout's code, or its results would differ."""
        mine = self._local_fingerprint()
        theirs = self._client.run(code_fingerprint)
        other = sorted(w for w, f in theirs.items() if f != mine)
        if other:
            self.__exit__(None, None, None)
            raise UserError(f"--scheduler {self.address}: {len(other)} of {len(theirs)} workers run other "
                            f"bilateral code than this one ({', '.join(other[:3])}"
                            f"{', ...' if len(other) > 3 else ''}); install the same commit on every host")

    def __exit__(self, *exc) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def map(self, fn: Callable, items: list) -> Iterator[Outcome]:
        from distributed import as_completed

        task = functools.partial(guarded, fn)
        futures = {self._client.submit(task, item, pure=False, retries=self.retries): i
                   for i, item in enumerate(items)}
        try:
            for fut in as_completed(list(futures), loop=self._client.loop):
                i = futures.pop(fut)
                if fut.status == "finished":
                    yield _outcome(i, fut.result())
                else:  # lost on every attempt (KilledWorker), or cancelled
                    exc = fut.exception() if fut.status == "error" else None
                    yield Outcome(i, None, _describe(exc) if exc else f"task {fut.status}")
                fut.release()
        finally:
            if futures:  # interrupted: do not leave work queued on a shared cluster
                self._client.cancel(list(futures))


def make_executor(scheduler: str | None, jobs: int, retries: int = DEFAULT_RETRIES):
    """The executor the CLI options name: a Dask cluster if ``scheduler``, else a local pool."""
    return DaskCluster(scheduler, retries) if scheduler else LocalPool(jobs, retries)


def run_tasks(fn: Callable, items: Iterable, executor=None) -> Iterator[Outcome]:
    """``fn`` over ``items`` on ``executor`` (default: a pool of all cores), in completion order."""
    items = list(items)
    if not items:
        return
    own = executor is None
    ex = LocalPool(min(os.cpu_count() or 1, len(items))) if own else executor
    if own:
        with ex:
            yield from ex.map(fn, items)
    else:
        yield from ex.map(fn, items)


# --------------------------------------------------------------------------- #
# a cluster of stock dask processes on loopback (tests, bench)
# --------------------------------------------------------------------------- #
def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _dask_cli() -> list[str]:
    exe = Path(sys.executable).with_name("dask")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "dask"]


@contextlib.contextmanager
def loopback_cluster(n_workers: int = 2, env: dict | None = None, timeout_s: float = 60.0,
                     log_dir: Path | None = None):
    """``dask scheduler`` + ``dask worker --nworkers N --nthreads 1`` on 127.0.0.1; yields
    ``(address, worker_process)``. The workers get ``env`` (e.g. a PYTHONPATH to this code)."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ if env is None else env)
    logs = [open(log_dir / name, "wb") if log_dir else subprocess.DEVNULL
            for name in ("dask-scheduler.log", "dask-worker.log")]
    procs: list[subprocess.Popen] = []
    try:
        procs.append(subprocess.Popen([*_dask_cli(), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], env=env, stdout=logs[0], stderr=subprocess.STDOUT,
                                      start_new_session=True))
        procs.append(subprocess.Popen([*_dask_cli(), "worker", address, "--nworkers", str(n_workers),
                                       "--nthreads", "1", "--no-dashboard", "--name", "loopback"],
                                      env=env, stdout=logs[1], stderr=subprocess.STDOUT, start_new_session=True))
        from distributed import Client

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with Client(address, timeout="5s", set_as_default=False) as c:
                    c.wait_for_workers(n_workers, timeout=max(1.0, deadline - time.monotonic()))
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise RuntimeError(f"loopback dask cluster at {address} did not start "
                                       f"with {n_workers} workers in {timeout_s:g} s") from None
                time.sleep(0.2)
        yield address, procs[1]
    finally:
        for p in reversed(procs):  # each in its own session: its group is the nannies and workers
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for f in logs:
            if f is not subprocess.DEVNULL:
                f.close()
