"""Featurizing spread over a Dask cluster, for `rws eval` of a data set too large for one machine.

``rws eval ... --dask-scheduler tcp://HOST:8786`` sends the CNN's batches
to the workers of a running Dask cluster (started with Dask's own
``dask scheduler`` and ``dask worker tcp://HOST:8786 --nthreads 1``, each
worker machine with rws installed); ``--dask-workers N`` starts a local
cluster of N worker processes instead. Everything else (reading,
segmenting, tracking, training, scoring) stays in the ``rws eval`` process.

Why Dask (``distributed``) rather than Ray: the work is a list of
independent numpy batches whose results come back in order, which Dask's
futures do with a scheduler and workers that are plain Python processes
over TCP (a few MB of pure-Python wheels); Ray brings a native object
store, a raylet per node and a cluster manager, several hundred MB, for
nothing this job needs.

The same results as one process: the batches are the ones ``collect_masks``
cuts anyway (256 crops, in order), each worker builds the same extractor
from the same parameters (the weights ship inside a Python package, so
nothing is downloaded) and runs it with one intra-op thread, and the
futures are read back in submission order. The feature cache key is the
single-process one, so a cache written either way serves both.
"""
from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

from services.featurizer.featurize import FeaturizerParams, extractor_from_params

log = logging.getLogger(__name__)

WORKER_THREADS = 1   # intra-op threads of the CNN on a worker: Dask runs one task per worker thread


@lru_cache(maxsize=4)
def _worker_extractor(extractor: str, backend: str, precision: str, model_cache_dir: str | None):
    """The extractor of one worker process, built at its first batch and kept."""
    from common.threads import COMPUTE, apply_thread_policy
    apply_thread_policy(COMPUTE, WORKER_THREADS, uses_torch=True)
    return extractor_from_params(FeaturizerParams(extractor=extractor, backend=backend, precision=precision),
                                 model_cache_dir)


def extract_on_worker(extractor: str, backend: str, precision: str, model_cache_dir: str | None,
                      crops: list) -> np.ndarray:
    """One batch's features, on a Dask worker (a module-level function, so workers import it by name)."""
    return _worker_extractor(extractor, backend, precision, model_cache_dir).extract(crops)


class DaskExtractor:
    """A feature extractor whose batches run on a Dask cluster.

    It has the local extractor's ``name`` and ``dim`` (so caches and reports
    are the same) and :meth:`submit`, which ``collect_masks`` calls instead
    of ``extract`` to keep every worker busy; :meth:`extract` waits for one.
    """

    def __init__(self, client, params: FeaturizerParams, model_cache_dir: str | None = None):
        self.client = client
        local = extractor_from_params(params, model_cache_dir)   # names the features; also checks the params
        self.name, self.dim, self.config = local.name, local.dim, getattr(local, "config", {})
        # the backend this machine resolved, not "auto": a worker with another runtime installed would
        # otherwise pick it and compute (slightly) different features
        self._task = (params.extractor, getattr(local, "backend", params.backend), params.precision, model_cache_dir)

    def submit(self, crops: list):
        """A future of the features of ``crops`` (an (n, dim) float32 array once done)."""
        return self.client.submit(extract_on_worker, *self._task, list(crops), pure=False)

    def extract(self, crops: list) -> np.ndarray:
        return self.submit(crops).result()


def connect(scheduler: str | None = None, workers: int | None = None):
    """A Dask client: of the cluster at ``scheduler``, or of a new local cluster of ``workers`` processes.

    Raises ValueError with what to install when ``distributed`` is missing."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ValueError("--dask-scheduler / --dask-workers need Dask's distributed scheduler: "
                         "pip install 'rws[distributed]'") from None
    if scheduler is not None:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=WORKER_THREADS, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    n = len(client.scheduler_info()["workers"])
    log.info("featurizing on %d Dask worker%s (%s)", n, "" if n == 1 else "s", client.scheduler.address)
    return client


def close(client) -> None:
    """Close ``client``, and the local cluster if it started one."""
    cluster = getattr(client, "cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()
