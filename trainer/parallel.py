"""Run independent fits in parallel: joblib processes locally, or a Dask cluster.

GPDM fits of different motions (or classes) share nothing, so they spread
over processes without coordination. Locally joblib's process pool runs them
(``n_jobs``); ``scheduler="tcp://host:8786"`` sends the same calls to a Dask
distributed scheduler instead. Results come back in the order of the inputs
either way. Every fit runs with one BLAS thread, in this process as in the
workers: a GPDM fit amplifies rounding, and a multi-threaded BLAS sums in
another order, so only then does a parallel run give exactly the serial result
(small kernel matrices gain nothing from more threads anyway).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

from threadpoolctl import threadpool_limits

from motiond.errors import ConfigError

_T = TypeVar("_T")
_log = logging.getLogger("motiond.trainer.parallel")


def run_parallel(
    func: Callable[..., _T],
    items: Iterable[Any],
    *,
    n_jobs: int = 1,
    scheduler: str | None = None,
    connect_timeout: float = 30.0,
) -> list[_T]:
    """``[func(item) for item in items]``, computed in parallel.

    Parameters
    ----------
    func : callable
        A module-level function (it is pickled to the workers).
    items : iterable
        Arguments, one call each.
    n_jobs : int
        Local worker processes; 1 runs in this process, -1 uses every core.
        Ignored when ``scheduler`` is given.
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:8786``); needs
        the ``dask`` extra (``pip install 'motiond[dask]'``).
    connect_timeout : float
        Seconds to wait for the scheduler before giving up.

    Returns
    -------
    list
        The results, in the order of ``items``.
    """
    if n_jobs == 0:
        raise ConfigError("n_jobs must not be 0: 1 runs in this process, -1 uses every core")
    work: Sequence[Any] = list(items)
    if scheduler is not None:
        return _run_dask(func, work, scheduler, connect_timeout)
    if n_jobs == 1 or len(work) <= 1:
        return [_one_thread(func, item) for item in work]
    from joblib import Parallel, delayed

    parallel = Parallel(n_jobs=n_jobs, backend="loky", inner_max_num_threads=1)
    return list(parallel(delayed(_one_thread)(func, item) for item in work))


def _one_thread(func: Callable[..., _T], item: Any) -> _T:
    """``func(item)`` with one BLAS thread, wherever it runs.

    Limited at call time in every process: loky keeps a user's
    ``OPENBLAS_NUM_THREADS`` in its workers and Dask workers set nothing.
    threadpoolctl reaches only loaded libraries, so numpy's and scipy's BLAS
    builds are loaded first.
    """
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS build beside numpy's)

    with threadpool_limits(limits=1, user_api="blas"):
        return func(item)


def _run_dask(
    func: Callable[..., _T], work: Sequence[Any], scheduler: str, timeout: float
) -> list[_T]:
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(
            f"--scheduler {scheduler} needs Dask distributed: pip install 'motiond[dask]'"
        ) from None
    try:
        client = Client(scheduler, timeout=timeout)
    except OSError as exc:
        raise ConfigError(
            f"cannot reach the Dask scheduler at {scheduler!r} ({exc}); "
            "check the address (tcp://host:port) and that the scheduler is running"
        ) from exc
    try:
        _log.info("sending %d fits to %s", len(work), scheduler)
        # pure=False: identical arguments are still separate fits, never deduplicated.
        futures = client.map(_one_thread, [func] * len(work), work, pure=False)
        results: list[_T] = client.gather(futures)
        return results
    finally:
        client.close()
