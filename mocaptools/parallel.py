"""Process and thread control: worker pools, cores, and the BLAS and OpenCV threads.

Worker processes for the per-camera fits, the pieces of a reconstruction and
batches (:func:`process_pool`: they die with the process that made them); the
cores this process may use (:func:`default_jobs`); and the thread counts of the
native libraries: every OpenBLAS loaded in the process, found through
``/proc/self/maps`` (:func:`blas_thread_controls`), limited to one for a block
(:func:`one_blas_thread`), or together with OpenCV's for as long as any thread of
the process needs it (:func:`single_threaded`). A pool's workers fork with the
objects the garbage collector tracks frozen (:func:`frozen_heap`).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import gc
import multiprocessing
import os
import sys
import threading
from typing import Any, Iterator, Optional

__all__ = ["process_pool", "frozen_heap", "default_jobs", "blas_thread_controls", "one_blas_thread",
           "single_threaded"]


def _worker_start(parent: Optional[int]) -> None:
    """Worker set-up: die with the process that made the pool (on Linux), even when
    it is killed, so that no worker goes on writing after its command is gone."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            ctypes.CDLL(None, use_errno=True).prctl(1, 9)      # PR_SET_PDEATHSIG, SIGKILL
    if parent is not None and os.getppid() != parent:
        os._exit(1)                                            # the parent died before the line above


class _Pool(concurrent.futures.ProcessPoolExecutor):
    """A process pool whose submissions, where its workers start (or one is replaced), hold the
    heap frozen (:func:`frozen_heap`); ``map`` submits through it too."""

    def submit(self, fn, /, *args, **kwargs):
        with frozen_heap():
            return super().submit(fn, *args, **kwargs)


def process_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of ``workers`` processes that die with this one.

    Forked (fast to start, nothing to import again) while this process runs a
    single thread, where forking is safe; otherwise started by a fork server
    (or spawned where there is none), which needs the caller's main module to be
    importable without side effects (``if __name__ == "__main__":``). Workers
    fork with the heap frozen (:func:`frozen_heap`).
    """
    methods = multiprocessing.get_all_start_methods()
    if "fork" in methods and threading.active_count() == 1:
        method = "fork"
    elif "forkserver" in methods:
        method = "forkserver"
    else:
        method = "spawn"
    parent = None if method == "forkserver" else os.getpid()   # a fork server's workers are its children
    return _Pool(workers, mp_context=multiprocessing.get_context(method), initializer=_worker_start,
                 initargs=(parent,))


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Freeze the objects the garbage collector tracks for the block (:func:`gc.freeze`), so that
    the workers a pool forks meanwhile leave what they inherit alone: their collections do not
    walk it, and fewer of its pages are copied into each of them."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def default_jobs() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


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


_THREADS_LOCK = threading.Lock()
_THREADS_USERS = 0
_THREADS_SAVED: list = []


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Run with one OpenCV and one BLAS thread (restored when the last user leaves).

    Sessions run side by side, so their own threads would oversubscribe the
    cores; and one thread everywhere keeps the numbers the same whichever worker
    computes them. Threads of one process (a threaded Dask worker) share the
    setting: the first to enter sets it, the last to leave restores it.
    """
    global _THREADS_USERS
    import cv2

    with _THREADS_LOCK:
        if _THREADS_USERS == 0:
            _THREADS_SAVED[:] = [(cv2.setNumThreads, cv2.getNumThreads())]
            cv2.setNumThreads(1)
            for get, put in blas_thread_controls():
                _THREADS_SAVED.append((put, get()))
                put(1)
        _THREADS_USERS += 1
    try:
        yield
    finally:
        with _THREADS_LOCK:
            _THREADS_USERS -= 1
            if _THREADS_USERS == 0:
                for put, value in _THREADS_SAVED:
                    put(value)
                _THREADS_SAVED.clear()
