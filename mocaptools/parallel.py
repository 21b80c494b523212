"""Worker processes for the per-camera fits, the pieces of a reconstruction and batches."""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import multiprocessing
import os
import sys
import threading
from typing import Optional

__all__ = ["process_pool"]


def _worker_start(parent: Optional[int]) -> None:
    """Worker set-up: die with the process that made the pool (on Linux), even when
    it is killed, so that no worker goes on writing after its command is gone."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            ctypes.CDLL(None, use_errno=True).prctl(1, 9)      # PR_SET_PDEATHSIG, SIGKILL
    if parent is not None and os.getppid() != parent:
        os._exit(1)                                            # the parent died before the line above


def process_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of ``workers`` processes that die with this one.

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
    parent = None if method == "forkserver" else os.getpid()   # a fork server's workers are its children
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(method),
                                                  initializer=_worker_start, initargs=(parent,))
