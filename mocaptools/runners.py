"""Running a batch's sessions: in which order, and where (local processes or a Dask cluster).

:class:`Plan` holds what is left to run. Calibrations (calibration and wand
sessions alike) and captures with a given rig are ready at once; a capture runs
only once its calibration has finished, and uses the rig that calibration wrote;
the part of it that needs no rig (its motors) runs earlier, while the
calibration does, so that no core waits idle for it. Captures that wait are
released biggest first, so that no long one runs last.

:func:`run_local` runs a plan in this process or in a pool of worker processes
(a worker that dies fails only the session it ran); :func:`run_dask` runs it on
a Dask cluster (:func:`connect`), one task per session, each capture's depending
on its calibration's, after checking that every worker runs this version and
sees the archive and the output folder.

What a session's work is, the runners do not know: the batch gives it to the
plan as a :class:`SessionWork`.
"""

from __future__ import annotations

import logging
import os
import uuid
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

from . import __version__
from .errors import MocapError
from .parallel import process_pool
from .progress import ProgressFn
from .sessions import Session, SessionResult

log = logging.getLogger(__name__)

__all__ = ["ProgressFn", "SessionWork", "Plan", "run_local", "connect", "run_dask"]



@dataclass(frozen=True)
class SessionWork:
    """The work of one session, which the runners run where and when the plan says.

    Attributes
    ----------
    process : callable
        ``process(session, calibration=None, motors=None) -> SessionResult``:
        process one session; ``calibration`` is the result of a capture's paired
        calibration, ``motors`` what ``prepare`` returned for it (None: the
        capture does that part itself). Never raises for a failing session.
    prepare : callable
        ``prepare(capture) -> motors``: the part of a capture that needs no rig,
        run while its calibration still runs. Never raises.
    preload : callable
        ``preload()``: import what the work needs, once per process (before a
        pool forks, for all its workers).
    """

    process: Callable[..., SessionResult]
    prepare: Callable[[Session], Any]
    preload: Callable[[], None]


class Plan:
    """What is left to run, and in which order.

    Calibrations (calibration and wand sessions alike) and captures with a given rig
    are ready at once. A capture of a calibration still to run waits for it; with
    ``early`` its motors step (``work.prepare``) is ready at once instead, to run
    on a worker that would otherwise wait, and the capture is released once both
    are done. When the calibration finishes, its captures whose motors step has
    not started drop that step and do the part themselves, in the pass that reads
    the recording for the reconstruction (no recording is read twice once the
    workers have other work). Sessions that cannot be processed
    (``error`` set) fail at once.

    Parameters
    ----------
    sessions : list of Session
        Every session of the batch, found and paired.
    work : SessionWork
        What to do with each.
    progress : callable or None
        ``progress(done, total)`` in sessions, called as they finish.
    early : bool
        Run the captures' motors steps while their calibrations run.

    Attributes
    ----------
    results : dict of str to SessionResult
        The finished sessions, by path.
    ready : deque of tuple
        ``(session, calibration result, motors result)``: ready to process.
    prepare : deque of Session
        Captures whose early motors step is ready to run.
    waiting : dict of str to Session
        Captures still waiting for their calibration or their motors step, by path.
    """

    def __init__(self, sessions: list[Session], work: SessionWork, progress: ProgressFn, early: bool):
        self.total = len(sessions)
        self.work = work
        self.results: dict[str, SessionResult] = {}
        self.progress = progress
        self.ready: deque[tuple[Session, Optional[SessionResult], Any]] = deque()
        self.prepare: deque[Session] = deque()
        self.waiting: dict[str, Session] = {}          # capture path -> capture
        self.motors: dict[str, Any] = {}                # capture path -> its early motors step, once done
        calibrations = {s.path for s in sessions if s.calibrates}
        for s in sorted(sessions, key=lambda s: -s.bytes):       # the biggest first: no long capture last
            if s.kind == "capture" and not s.error and s.rig is None and s.calibration in calibrations:
                self.waiting[s.path] = s
                if early:
                    self.prepare.append(s)
                else:
                    self.motors[s.path] = None
        held = set(self.waiting)                        # (a calibration failing at once releases its captures)
        for s in sorted(sessions, key=lambda s: (not s.calibrates, s.path)):
            if s.error:
                self.finish(s, work.process(s))         # fails at once, touching nothing
            elif s.path not in held:
                self.ready.append((s, None, None))
        if progress is not None:
            progress(len(self.results), self.total)

    def finish(self, session: Session, result: SessionResult) -> None:
        """A session is done: record its result and release the captures waiting for it."""
        self.results[session.path] = result
        if session.calibrates:
            for capture in [c for c in self.prepare if c.calibration == session.path]:
                self.prepare.remove(capture)                # not started: the capture does it itself
                self.motors[capture.path] = None
            for capture in [c for c in self.waiting.values() if c.calibration == session.path]:
                self._release(capture)
        if self.progress is not None:
            self.progress(len(self.results), self.total)

    def prepared(self, capture: Session, motors: Any) -> None:
        """A capture's early motors step is done (None: lost, the capture does it itself)."""
        self.motors[capture.path] = motors
        self._release(capture)

    def _release(self, capture: Session) -> None:
        calibration = self.results.get(capture.calibration)
        if calibration is not None and capture.path in self.motors and capture.path in self.waiting:
            del self.waiting[capture.path]
            self.ready.append((capture, calibration, self.motors[capture.path]))


def run_local(plan: Plan, jobs: int) -> None:
    """Run the plan here (``jobs`` 1) or in a pool of ``jobs`` worker processes.

    A worker that dies (killed, out of memory, a crash in a native library) breaks
    the pool and fails every task it was running; those are run again one at a
    time in a fresh pool, so that a session that kills its worker fails alone.

    Parameters
    ----------
    plan : Plan
        The sessions to run; emptied as they run, each one's result going to ``plan.results``.
    jobs : int
        The worker processes; 1 runs every session in the calling process.

    Raises
    ------
    Exception
        What a session's work raises other than a dead worker's ``BrokenProcessPool`` (a bug,
        or ``KeyboardInterrupt``), after the pool is shut down.
    """
    if jobs == 1:
        while plan.ready:
            session, calibration, motors = plan.ready.popleft()
            plan.finish(session, plan.work.process(session, calibration, motors))
        return
    pool: Optional[ProcessPoolExecutor] = None
    running: dict[Any, tuple] = {}                # future -> task: (function, arguments)
    suspects: deque[tuple] = deque()
    died: set[tuple[str, str]] = set()
    alone: Any = None

    def submit(task: tuple) -> Any:
        nonlocal pool
        if pool is None:
            plan.work.preload()
            pool = process_pool(jobs)
        future = pool.submit(task[0], *task[1])
        running[future] = task
        return future

    def done(task: tuple, value: Any) -> None:
        function, arguments = task
        if function is plan.work.prepare:
            plan.prepared(arguments[0], value)
        else:
            plan.finish(arguments[0], value)

    try:
        while plan.ready or plan.prepare or running or suspects:
            if alone is None and suspects and not running:
                alone = submit(suspects.popleft())
            elif alone is None and not suspects:
                while plan.ready:                     # calibrations first, then the early steps
                    submit((plan.work.process, plan.ready.popleft()))
                while plan.prepare and len(running) < jobs:     # only on workers that would wait
                    submit((plan.work.prepare, (plan.prepare.popleft(),)))
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                task = running.pop(future)
                alone = None if future is alone else alone
                try:
                    done(task, future.result())
                except BrokenProcessPool:
                    if pool is not None:      # its workers are gone; join its thread, so the next one forks
                        pool.shutdown(wait=True, cancel_futures=True)
                        pool = None
                    function, arguments = task
                    session = arguments[0]
                    if function is plan.work.prepare:
                        done(task, None)               # the capture will do its motors itself
                    elif (session.path, function.__name__) not in died:
                        died.add((session.path, function.__name__))
                        suspects.append(task)
                    else:
                        done(task, SessionResult(session.path, session.kind, calibration=session.calibration,
                                                 note=session.note, error="the worker process running it "
                                                                          "died (killed, out of memory or crashed)"))
    except BaseException:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
            pool = None
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True)


def _worker_check(archive: str, out_dir: str) -> dict:
    """Run on every Dask worker: its mocaptools version and whether it sees the shared folders."""
    problems = []
    if not os.path.isdir(archive):
        problems.append(f"cannot see the archive {archive}")
    if not (os.path.isdir(out_dir) and os.access(out_dir, os.W_OK)):
        problems.append(f"cannot write to {out_dir}")
    return {"version": __version__, "problems": problems}


def _dask() -> Any:
    """The ``dask.distributed`` module, or a clear error without it."""
    try:
        import dask.distributed
    except ImportError:
        raise MocapError("{scheduler} needs dask.distributed, which is not installed: "
                         "pip install 'mocaptools[dask]' (or 'dask[distributed]')", ["scheduler"]) from None
    return dask.distributed


def connect(address: str) -> Any:
    """A Dask client of the scheduler at ``address``."""
    distributed = _dask()
    try:
        return distributed.Client(address, timeout="20s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise MocapError(f"cannot connect to the Dask scheduler at {address}: {exc}") from None


def run_dask(plan: Plan, client: Any, address: str, archive: Path, out_dir: Path) -> None:
    """Run the plan on a Dask cluster: one task per session, each capture's depending on
    its calibration's.

    Parameters
    ----------
    plan : Plan
    client : dask.distributed.Client
        A client of the scheduler (:func:`connect`).
    address : str
        The scheduler's address, for the messages.
    archive, out_dir : Path
        The folders every worker must see at the same paths.

    Raises
    ------
    MocapError
        When the workers cannot run this batch (another mocaptools version, or
        the folders out of their sight).
    """
    as_completed = _dask().as_completed
    try:
        checks = client.run(_worker_check, str(archive), str(out_dir))
    except Exception as exc:         # e.g. mocaptools not installed on a worker
        raise MocapError(f"the Dask workers at {address} cannot run mocaptools: "
                         f"{type(exc).__name__}: {exc}") from None
    problems = [f"worker {w}: {p}" for w, c in sorted(checks.items()) for p in c["problems"]]
    problems += [f"worker {w}: runs mocaptools {c['version']}, this is {__version__}"
                 for w, c in sorted(checks.items()) if c["version"] != __version__]
    if problems:
        raise MocapError("the Dask workers cannot run this batch (they must share the archive and the "
                         "output folder at the same paths): " + "; ".join(problems))
    if not checks:
        log.warning("the Dask cluster at %s has no workers yet; the sessions wait for some", address)
    token = uuid.uuid4().hex[:8]
    futures: dict[str, Any] = {}
    sessions: dict[str, Session] = {}

    def submit(function, session: Session, *dependencies, priority: int) -> Any:
        key = f"mocap-batch-{token}-{function.__name__}-{session.path}"
        sessions[key] = session
        return client.submit(function, session, *dependencies, key=key, pure=False, priority=priority)

    # calibrations first, then the captures' early motors steps, then the captures depending on both
    for session, calibration, motors in plan.ready:
        futures[session.path] = submit(plan.work.process, session, calibration, motors, priority=2)
    early = {s.path: submit(plan.work.prepare, s, priority=1) for s in plan.prepare}
    for capture in plan.waiting.values():
        futures[capture.path] = submit(plan.work.process, capture, futures[capture.calibration],
                                       early.get(capture.path), priority=0)
    plan.ready.clear()
    plan.prepare.clear()
    plan.waiting.clear()
    for future in as_completed(list(futures.values()), loop=client.loop):
        session = sessions[future.key]
        try:
            result = future.result()
        except Exception as exc:      # a lost worker (KilledWorker), a cancelled task ...
            result = SessionResult(session.path, session.kind, calibration=session.calibration,
                                   note=session.note, error=f"the Dask task failed: {type(exc).__name__}: {exc}")
        plan.finish(session, result)
