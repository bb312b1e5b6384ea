"""One BLAS thread where a result must not depend on the machine's thread count.

OpenBLAS splits a product's sums differently with another number of threads, so its last bits
change; assets written by different workers (or a resumed run) must be the same bytes. Each
asset runs on one thread (facegen.run.heads.make_item), and so do the cached builders whose
results every asset reuses (the interior model's SVD, the interior maps).
"""

from __future__ import annotations

import contextlib
import functools


@functools.lru_cache(maxsize=1)
def controller():
    """threadpoolctl's view of the loaded BLAS libraries, found once per process (finding them
    costs more than setting their thread count)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@contextlib.contextmanager
def one_thread():
    limit = controller().limit(limits=1, user_api="blas")
    try:
        yield
    finally:
        limit.restore_original_limits()


def single_threaded(fn):
    """Run ``fn`` on one BLAS thread (put it under functools.lru_cache, not over it)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_thread():
            return fn(*args, **kwargs)

    return wrapper
