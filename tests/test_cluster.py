"""The cluster executor `run --scheduler` and the bench use: calls through one actor per worker."""

import os
import signal

import pytest

pytestmark = pytest.mark.slow  # worker processes


def square_and_pid(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


@pytest.fixture
def client():
    from distributed import Client, LocalCluster

    with (
        LocalCluster(n_workers=2, threads_per_worker=2, processes=True, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        yield client


def test_the_map_is_the_calls_results_in_order_on_every_worker(client):
    from formation_sim.cluster import ClusterExecutor

    out = list(ClusterExecutor(client).map(square_and_pid, range(7)))
    assert [r for r, _ in out] == [x * x for x in range(7)]
    workers = set(client.run(os.getpid).values())
    assert {pid for _, pid in out} == workers and len(workers) == 2


def test_a_worker_lost_between_maps_leaves_the_map_to_the_others(client):
    from formation_sim.cluster import ClusterExecutor

    executor = ClusterExecutor(client)
    list(executor.map(square_and_pid, range(4)))
    pids = client.run(os.getpid)
    lost = sorted(pids)[0]
    os.kill(pids[lost], signal.SIGKILL)  # its actor goes with it; the nanny starts a new worker
    out = list(executor.map(square_and_pid, range(4)))
    assert [r for r, _ in out] == [0, 1, 4, 9]
    assert pids[lost] not in {pid for _, pid in out}
