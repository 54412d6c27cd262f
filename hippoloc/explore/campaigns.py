"""Monte Carlo campaigns on Dask: many seeded runs of one function, on a LocalCluster of this
machine's cores by default or on an existing scheduler given by its address.

Each task is one seed; results come back in seed order. Dask (``pip install
'hippoloc[campaign]'``) is imported only here.
"""

from __future__ import annotations

from typing import Callable, Sequence

from ..errors import HippolocError


def run_campaign(fn: Callable, tasks: Sequence, scheduler: str | None = None,
                 workers: int | None = None) -> list:
    """``[fn(t) for t in tasks]`` computed on Dask. ``scheduler``: an address such as
    ``tcp://10.0.0.5:8786``; without one a LocalCluster with one single-threaded process per
    core (``workers``) is started and closed again."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise HippolocError("Dask is not installed: pip install 'hippoloc[campaign]'") from None
    import os

    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                               processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        futures = client.map(fn, list(tasks), pure=False)
        return client.gather(futures)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
