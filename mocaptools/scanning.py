"""Reading a recording and detecting the markers of its frames, in worker processes.

This module owns the parallel first pass over a session's frames: worker
processes read the file's spans of whole chunks (:meth:`Recording.spans`:
each chunk is decompressed once, by one of them) and detect the blobs of their
frames (:func:`scan_events`); the calling process puts the frames of all spans
together into time steps, in file order (:func:`detected_steps`). At most a few
spans are at work at a time, so memory does not grow with the session's length.
A recording without a summary (a truncated one) is read in one pass in the
calling process. Reconstruction (:mod:`mocaptools.reconstruction`) and
calibration (:func:`mocaptools.calibration.collect_blobs`) both read this way.

The events of a reading can also be kept on disk and read back later
(:func:`spool_events`, :func:`spooled_events`): a batch detects a capture's
markers while its calibration still runs, and reconstructs from them once the
rig is known, without reading the recording again.
"""

from __future__ import annotations

import collections
import itertools
import os
import pickle
from pathlib import Path
from typing import Collection, Iterable, Iterator, Sequence

import numpy as np

from .parallel import process_pool
from .recording import Recording, TimeStep

__all__ = ["SPAN_BYTES", "SCANS_AHEAD", "centres", "scan_events", "in_order", "ordered_results", "closing",
           "detected_steps", "spool_events", "spooled_events", "of_topics"]

SPAN_BYTES = 32 << 20    # the uncompressed bytes of the file one worker task reads and detects
SCANS_AHEAD = 16         # spans at work or done ahead of the one the calling process waits for
_SPOOL_BLOCK = 2048      # events per block of a spool


def centres(image: np.ndarray) -> np.ndarray:
    """The blob centres of a frame (:func:`mocaptools.detection.detect_centres`), pixels, shape (n, 2)."""
    from .detection import detect_centres

    return detect_centres(image)


_opened: dict = {}


def _scan_job(args) -> list:
    """A worker's part of reading: the step events of one span, with the blobs detected."""
    path, cameras, span = args
    stat = os.stat(path)
    key = (path, stat.st_size, stat.st_mtime_ns)
    recording = _opened.get(key)
    if recording is None:
        _opened.clear()
        recording = _opened[key] = Recording(path)
    return list(recording.step_events(cameras, span, hook=centres))


def closing(pool, results: Iterator) -> Iterator:
    """``results``, with ``pool`` shut down when they end or are abandoned."""
    try:
        yield from results
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def in_order(pool, fn, jobs: Iterator, window: int) -> Iterator:
    """:func:`ordered_results`, with the first ``window`` jobs submitted at once rather than
    when the first result is asked for."""
    queue = collections.deque(pool.submit(fn, job) for job in itertools.islice(jobs, window))
    return ordered_results(pool, fn, jobs, window, queue)


def ordered_results(pool, fn, jobs: Iterator, window: int, queue: collections.deque) -> Iterator:
    """``fn(job)`` for each of ``jobs``, in order, computed by ``pool`` with
    ``window`` jobs at work (``queue`` holds those already submitted)."""
    try:
        queue.extend(pool.submit(fn, job) for job in itertools.islice(jobs, window - len(queue)))
        while queue:
            result = queue.popleft().result()
            queue.extend(pool.submit(fn, job) for job in itertools.islice(jobs, 1))
            yield result
    finally:
        for future in queue:
            future.cancel()


def scan_events(recording: Recording, cameras: Sequence, pool, span_bytes: int = SPAN_BYTES) -> Iterator:
    """The recording's step events (:meth:`Recording.step_events`) with every frame's blob centres as its
    data, read and detected span by span by ``pool``'s workers; in the calling process, in one pass,
    without a pool or where the file must be read in one pass.

    Parameters
    ----------
    recording : Recording
    cameras : sequence
        The cameras' joint mappings (:func:`mocaptools.recording.joint_mapping`) or rig cameras.
    pool : concurrent.futures.Executor or None
        Worker processes (forked after this call starts).
    span_bytes : int
        About how many uncompressed bytes one worker task reads.

    Returns
    -------
    iterator
    """
    spans = recording.spans(span_bytes) if pool is not None else None
    if spans is None:
        return recording.step_events(cameras, hook=centres)
    jobs = ((str(recording.path), cameras, span) for span in spans)
    try:
        return itertools.chain.from_iterable(in_order(pool, _scan_job, jobs, SCANS_AHEAD))  # forks
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise


def _load_detection() -> None:
    """Detect once on a made-up frame, so that the compiled kernels are loaded before the workers fork."""
    image = np.zeros((16, 16), np.uint8)
    image[7:10, 7:10] = 200
    centres(image)


def detected_steps(recording: Recording, cameras: Sequence, *, workers: int = 2,
                   span_bytes: int = SPAN_BYTES) -> Iterator[TimeStep]:
    """The recording's time steps (:meth:`Recording.steps`), each frame's ``data`` its blob centres
    (``image`` None), read and detected by ``workers`` processes.

    Parameters
    ----------
    recording : Recording
    cameras : sequence
        As for :meth:`Recording.steps`.
    workers : int
        Processes; 1 or less: the calling process alone.
    span_bytes : int
        About how many uncompressed bytes one worker task reads.

    Yields
    ------
    TimeStep
        In time order, as :meth:`Recording.steps` gives them.
    """
    if workers <= 1:
        yield from recording.assemble_steps(cameras, recording.step_events(cameras, hook=centres))
        return
    _load_detection()
    pool = process_pool(workers)
    try:
        yield from recording.assemble_steps(cameras, scan_events(recording, cameras, pool, span_bytes))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def spool_events(events: Iterable[tuple], path: str | os.PathLike) -> None:
    """Write step events (:meth:`Recording.step_events`, each frame's data its blob centres) to ``path``,
    a block at a time, so that :func:`spooled_events` gives them back in order; memory does not grow
    with their number.

    The file is a private format (pickled blocks) of this version, for a later step of the same
    run: read it back only with :func:`spooled_events`, never one from elsewhere. It appears whole
    or not at all.
    """
    from .files import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        events = iter(events)
        while block := list(itertools.islice(events, _SPOOL_BLOCK)):
            pickle.dump(block, f, protocol=pickle.HIGHEST_PROTOCOL)


def spooled_events(path: str | os.PathLike) -> Iterator[tuple]:
    """The events :func:`spool_events` wrote to ``path``, in order."""
    with open(Path(path), "rb") as f:
        while True:
            try:
                block = pickle.load(f)
            except EOFError:
                return
            yield from block


def of_topics(events: Iterable[tuple], topics: Collection[str]) -> Iterator[tuple]:
    """Step events made with a hook (each frame's image None), without the frames of image topics
    other than ``topics`` (the joint states all kept): those of some cameras, from those of more."""
    for event in events:
        if event[2] is not None or event[0] in topics:     # a joint state's names, or a frame of one of them
            yield event
