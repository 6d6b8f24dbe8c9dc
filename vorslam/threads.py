"""One BLAS thread for the pipeline, also when numpy was loaded before vorslam.

The matrices of a 2D SLAM step are small (3×3 blocks, a few hundred features): a
multi-threaded BLAS spends more on waking and spinning its threads than it saves. On the
first 300 Intel scans, one OpenBLAS thread instead of two took 16.7 s of process CPU
instead of 22.6 s and 24.4 s of wall time instead of 29.6 s. The command line asks for one
thread through the environment before numpy loads (:func:`vorslam.cli.main.main`); the
Python API's runs (:func:`vorslam.runner.run_log`, :func:`vorslam.bench.bench_pipeline`)
cannot count on that, so they limit the loaded BLAS for their duration with threadpoolctl.
A thread count the user set in the environment is left as it is.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def user_chose_blas_threads() -> bool:
    """True when the environment sets a BLAS thread count (then it is obeyed)."""
    return any(os.environ.get(name) for name in BLAS_THREAD_VARIABLES)


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Limit every loaded BLAS to one thread inside the block, unless the user chose."""
    if user_chose_blas_threads():
        yield
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
