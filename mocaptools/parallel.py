"""Worker processes for the per-camera fits and the pieces of a reconstruction."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import threading

__all__ = ["process_pool"]


def process_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of ``workers`` processes.

    Forked (fast to start, nothing to import again) while this process runs a
    single thread, where forking is safe; otherwise started by a fork server
    (or spawned where there is none), which needs the caller's main module to be
    importable without side effects (``if __name__ == "__main__":``).
    """
    methods = multiprocessing.get_all_start_methods()
    if "fork" in methods and threading.active_count() == 1:
        method = "fork"
    elif "forkserver" in methods:
        method = "forkserver"
    else:
        method = "spawn"
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(method))
