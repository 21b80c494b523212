"""Process and thread control: cores, and the OpenCV and BLAS thread counts."""

from __future__ import annotations

import threading

import cv2

from mocaptools.parallel import blas_thread_controls, default_jobs, one_blas_thread, single_threaded


def test_default_jobs_is_at_least_one():
    assert default_jobs() >= 1


def test_single_threaded_holds_until_the_last_user_leaves():
    import numpy  # noqa: F401  (loads an OpenBLAS, where there is one)

    saved = cv2.getNumThreads()
    cv2.setNumThreads(3)
    blas = blas_thread_controls()
    before = [get() for get, _ in blas]
    entered, leave = threading.Event(), threading.Event()

    def other():
        with single_threaded():
            entered.set()
            leave.wait(60)

    thread = threading.Thread(target=other)
    thread.start()
    try:
        assert entered.wait(60)
        with single_threaded():
            assert cv2.getNumThreads() == 1 and all(get() == 1 for get, _ in blas)
        assert cv2.getNumThreads() == 1                   # the other thread is still inside
        leave.set()
        thread.join(60)
        assert cv2.getNumThreads() == 3 and [get() for get, _ in blas] == before
    finally:
        leave.set()
        cv2.setNumThreads(saved)


def test_one_blas_thread_restores_the_count():
    blas = blas_thread_controls()
    before = [get() for get, _ in blas]
    with one_blas_thread():
        assert all(get() == 1 for get, _ in blas)
    assert [get() for get, _ in blas] == before
