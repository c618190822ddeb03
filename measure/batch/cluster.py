"""The Dask client of a batch: a LocalCluster on this machine, or a running scheduler.

A local cluster has ``workers`` processes of one thread each (a session's pipeline
already uses its own threads for decoding and edge fits; Dask's nanny starts each worker
with ``OMP_NUM_THREADS=1``, the setting the project measured fastest on a shared
machine). Each worker runs under a nanny, which starts a new worker process when one
dies; the scheduler then gives the dead worker's task to another worker (up to
``distributed.scheduler.allowed-failures`` times, 3 by default).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

from measure.errors import MeasureError

#: Seconds to wait for a scheduler given by address to answer.
CONNECT_TIMEOUT_S = 10.0


class ClusterError(MeasureError):
    """The Dask scheduler cannot be reached or the local cluster cannot start."""

    def __init__(self, address: str, why: str):
        self.address = address
        super().__init__(f"--scheduler {address}: {why}")


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def open_client(*, workers: int | None = None, scheduler: str | None = None) -> Iterator:
    """A ``distributed.Client``, closed (with its local cluster) on exit.

    Parameters
    ----------
    workers : int, optional
        Worker processes of the local cluster (default: the cores). Ignored with
        ``scheduler``.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``) started with
        ``dask scheduler``, whose workers were started with ``dask worker ADDRESS``.

    Raises
    ------
    ClusterError
        When the scheduler does not answer within :data:`CONNECT_TIMEOUT_S`.
    """
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ClusterError(scheduler, f"no Dask scheduler answered ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or default_workers()
    if n < 1:
        raise MeasureError(f"--workers must be ≥ 1 (got {n})")
    # no dashboard; the scheduler's small HTTP server (health, metrics) on a free port, so
    # that a second batch on the machine does not warn about port 8787
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None, scheduler_kwargs={"dashboard_address": ":0"},
                           silence_logs=logging.ERROR)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()
