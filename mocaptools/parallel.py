"""Worker processes for the per-camera fits, the pieces of a reconstruction and batches."""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import multiprocessing
import os
import sys
import threading
from typing import Any, Iterator, Optional

__all__ = ["process_pool", "blas_thread_controls", "one_blas_thread"]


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


def blas_thread_controls() -> list[tuple[Any, Any]]:
    """``(get, set)`` thread-count functions of every OpenBLAS loaded in this process."""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split(None, 5)[5].strip() for line in f
                            if "openblas" in line.lower() and len(line.split(None, 5)) == 6})
    except OSError:
        return []
    controls = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix, suffix in (("", ""), ("scipy_", "64_"), ("scipy_", ""), ("", "64_")):
            get = getattr(lib, f"{prefix}openblas_get_num_threads{suffix}", None)
            put = getattr(lib, f"{prefix}openblas_set_num_threads{suffix}", None)
            if get is not None and put is not None:
                get.restype = ctypes.c_int
                put.argtypes = [ctypes.c_int]
                controls.append((get, put))
                break
    return controls


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with one OpenBLAS thread in this process (restored after).

    Small dense products (the normal equations of a few dozen parameters) run
    many times slower on several threads than on one when the cores are busy.
    """
    saved = []
    for get, put in blas_thread_controls():
        saved.append((put, get()))
        put(1)
    try:
        yield
    finally:
        for put, value in saved:
            put(value)
