"""The environment variables that size the thread pools of the numerical libraries.

Worker processes (the parallel design, the benchmark and sweep workers) run
one thread each, so that K workers use K cores and do not oversubscribe
them: OpenMP, OpenBLAS and MKL read these variables when they load, Rayon
(Clarabel's thread pool) when it starts.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS")


@contextmanager
def one_thread_per_child() -> Iterator[None]:
    """Every `THREAD_VARS` set to 1 in ``os.environ`` while the block runs (for the processes it starts)."""
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update(dict.fromkeys(THREAD_VARS, "1"))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
