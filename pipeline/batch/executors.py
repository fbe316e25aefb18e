"""Two executors behind one interface: `run_tasks(fn, tasks) -> iterator of results`.

`LocalExecutor` runs worker processes on this machine (spawned, one numba and BLAS thread each, so
`--workers` processes use that many cores); `DaskExecutor` sends the same tasks to an existing
Dask distributed cluster (`dask scheduler`, then `dask worker tcp://HOST:8786` on each machine).
Tasks are chunks of plans (tens to hundreds), never one plan per task.

Fault tolerance: a task whose worker process dies is run again. Locally, a dead worker breaks the
process pool: the pool is rebuilt and every unfinished task resubmitted; a task that breaks the
pool twice is split into single-plan tasks, and a plan that still kills its worker is reported
by `on_lost(task)` (an ERROR row) instead of retried forever. On Dask the scheduler reschedules a
dead worker's tasks itself (`allowed_failures`); exceptions are never retried because plans do
not raise (they become ERROR rows). Results do not depend on which worker ran what: each plan's
seed derives from the batch seed and its id.
"""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterator


# One thread per worker process for every thread pool a worker may start: numba's, and the BLAS
# under numpy (OpenBLAS' own threads turn each small matrix product of the per-plan screening into a
# thread hand-off; on a loaded 2-core machine that was 40x slower, measured). The BLAS reads these at
# import, so they are set in the parent before the spawn; Dask's nanny sets the same three by
# default (distributed.nanny.pre-spawn-environ).
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _init_worker() -> None:
    for k, v in WORKER_ENV.items():
        os.environ.setdefault(k, v)


class LocalExecutor:
    """Worker processes on this machine."""

    def __init__(self, workers: int):
        self.workers = max(1, int(workers))
        self.restarts = 0

    def close(self) -> None:
        pass

    def describe(self) -> str:
        return f"{self.workers} local worker process{'es' if self.workers != 1 else ''}"

    def _pool(self) -> ProcessPoolExecutor:
        import multiprocessing as mp

        os.environ.update(WORKER_ENV)  # inherited by the spawned workers (read at their numba / numpy import)
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                   initializer=_init_worker)

    def run_tasks(self, fn: Callable, tasks: list, split: Callable, on_lost: Callable) -> Iterator:
        """Yield fn(task) for every task (in completion order); see the module docstring."""
        saved = {k: os.environ.get(k) for k in WORKER_ENV}
        pending = deque((t, False) for t in tasks)  # (task, suspect): suspects run one at a time
        try:
            while pending:
                pool = self._pool()
                inflight: dict = {}
                broken = False
                try:
                    while (pending or inflight) and not broken:
                        isolating = bool(pending) and pending[0][1]
                        limit = 1 if isolating else 2 * self.workers
                        while pending and len(inflight) < limit and pending[0][1] == isolating:
                            t, sus = pending[0]
                            try:  # a worker that died since the last wait breaks the pool: submit raises
                                fut = pool.submit(fn, t)
                            except BrokenProcessPool:
                                broken = True
                                break
                            pending.popleft()
                            inflight[fut] = (t, sus)
                        if broken:
                            break
                        done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                        for f in done:
                            t, sus = inflight.pop(f)
                            try:
                                res = f.result()
                            except BrokenProcessPool:
                                broken = True
                                inflight[f] = (t, sus)
                                continue
                            yield res
                finally:
                    pool.shutdown(wait=False, cancel_futures=True)
                if not broken:
                    continue
                self.restarts += 1
                lost = list(inflight.values())
                if len(lost) == 1 and lost[0][1]:  # a suspect that ran alone: it is the culprit
                    t = lost[0][0]
                    if len(t.plans) > 1:
                        pending.extendleft((s, True) for s in reversed(split(t)))
                    else:
                        yield on_lost(t)
                else:  # the culprit is one of these: run each alone next
                    pending.extendleft((t, True) for t, _ in reversed(lost))
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def check_scheduler_address(address: str, timeout: float = 5.0) -> str | None:
    """None if `address` names a reachable Dask scheduler endpoint, else what is wrong (one line).

    The address must parse as Dask's (`distributed.comm.parse_address`: scheme://location, tcp if
    no scheme); for tcp/tls a host and port are required and a TCP connection to them is tried
    for `timeout` [s] first, so an unreachable address fails at once and cleanly instead of
    inside `distributed.Client` (an "internal error" after its 30 s, and a second traceback from
    the half-built client at exit)."""
    import socket

    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        scheme, loc = parse_address(address)
        if scheme not in ("tcp", "tls"):
            return None
        host, port = parse_host_port(loc)
    except (ValueError, TypeError) as exc:
        return f"expected a Dask scheduler address such as tcp://HOST:8786 ({exc}) (got {address!r})"
    if not host or not 0 < int(port) < 65536:
        return f"expected a Dask scheduler address such as tcp://HOST:8786 (got {address!r})"
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return None
    except OSError as exc:
        return f"no Dask scheduler reachable at {address} ({exc.strerror or exc})"


class DaskExecutor:
    """Tasks on an existing Dask distributed cluster at `address` (e.g. tcp://127.0.0.1:8786)."""

    def __init__(self, address: str, timeout: float = 30.0):
        from distributed import Client

        self.address = address
        self.client = Client(address, timeout=timeout, set_as_default=False)
        self.restarts = 0

    def describe(self) -> str:
        n = len(self.client.scheduler_info().get("workers", {}))
        return f"Dask cluster at {self.address} ({n} worker{'s' if n != 1 else ''})"

    def run_tasks(self, fn: Callable, tasks: list, split: Callable, on_lost: Callable) -> Iterator:
        from distributed import as_completed

        futs = [self.client.submit(fn, t, pure=False, key=f"sutm-batch-{os.getpid()}-{t.index}-{id(t)}")
                for t in tasks]
        by_key = {f.key: t for f, t in zip(futs, tasks)}
        for f in as_completed(futs, loop=self.client.loop):
            try:
                yield f.result()
            except Exception:  # noqa: BLE001 - a task the cluster gave up on (KilledWorker …)
                t = by_key[f.key]
                if len(t.plans) > 1:
                    yield from self.run_tasks(fn, split(t), split, on_lost)
                else:
                    yield on_lost(t)

    def close(self) -> None:
        self.client.close()
