"""The robots' SDPs on a Dask cluster: an executor whose calls go straight to the workers.

A Dask task goes from the client to the scheduler, which sends it on to a worker and tells
the client when its result is ready, and `Client.map` hashes every argument to name the task.
Each sample of 200 robots sends two 0.6 MB batches and waits for them: 50 ms a round trip
with the hashing, 23 ms with `pure=False` (a no-op task on a LocalCluster of two workers,
medians). A Dask actor on each worker takes the call on one connection and answers on it:
7 ms."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from typing import Any

from distributed import Client

from formation_sim.quiet import prepare_solvers


def prepare_workers() -> None:
    """On a worker, before its first SDP: the process set up as every process of the edge
    is, and the structured solver's kernel loaded (0.3-0.45 s from numba's cache, a
    minute's compile without it), so that the first sample does not wait for it."""
    from sim import structured_sdp

    prepare_solvers()
    structured_sdp.warm()


class Caller:
    """What lives on a worker: runs calls of a function on as many threads as the worker has
    (Dask runs an actor's methods on one thread of its own)."""

    def __init__(self, threads: int) -> None:
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="caller") if threads > 1 else None

    def call(self, fn: Callable[..., Any], calls: list[tuple[Any, ...]]) -> list[Any]:
        if self._pool is None:
            return [fn(*args) for args in calls]
        return list(self._pool.map(lambda args: fn(*args), calls))


class ClusterExecutor(Executor):
    """`map` through a `Caller` actor on each of the cluster's workers, one message each way
    per worker: call k goes to the worker of thread k (the workers' threads in turn, so that
    as many calls as threads keep every thread busy). `submit` goes as a plain task, through
    the scheduler. Actors are not moved when their worker leaves: a map that finds one gone
    makes them again on the workers there are, once, and goes again."""

    def __init__(self, client: Client) -> None:
        """Sets up the cluster's workers (`prepare_workers`) and places the actors."""
        client.run(prepare_workers)
        self._client = client
        self._actors: list[Any] = []
        self._slots: list[int] = []
        """Per worker thread, the index of its worker's actor."""
        self._place_actors()

    def _place_actors(self) -> None:
        nthreads = [(w, max(1, t)) for w, t in self._client.nthreads().items()]
        futures = [self._client.submit(Caller, t, actor=True, workers=[w], pure=False) for w, t in nthreads]
        self._actors = [f.result() for f in futures]
        self._slots = [a for a, (_, t) in enumerate(nthreads) for _ in range(t)]

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        return self._client.get_executor(pure=False).submit(fn, *args, **kwargs)

    def map(
        self, fn: Callable[..., Any], *iterables: Iterable[Any], timeout: float | None = None, chunksize: int = 1
    ) -> Iterator[Any]:
        calls = list(zip(*iterables, strict=False))  # as map() stops at the shortest
        try:
            return iter(self._map(fn, calls, timeout))
        except OSError:  # "Unable to contact Actor's worker": it left the cluster
            self._place_actors()
            return iter(self._map(fn, calls, timeout))

    def _map(self, fn: Callable[..., Any], calls: list[tuple[Any, ...]], timeout: float | None) -> list[Any]:
        if not self._slots:
            raise OSError("the Dask cluster has no workers")
        mine: list[list[int]] = [[] for _ in self._actors]
        for k in range(len(calls)):
            mine[self._slots[k % len(self._slots)]].append(k)
        sent = [(ks, a.call(fn, [calls[k] for k in ks])) for a, ks in zip(self._actors, mine, strict=True) if ks]
        out: list[Any] = [None] * len(calls)
        for ks, answer in sent:
            for k, res in zip(ks, answer.result(timeout), strict=True):
                out[k] = res
        return out
