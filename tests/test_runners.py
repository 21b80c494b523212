"""Running a batch: the order of the plan, and the local runner on one core."""

from __future__ import annotations

from mocaptools.runners import Plan, SessionWork, run_local
from mocaptools.sessions import Session, SessionResult


def sessions():
    return [
        Session("a/cal.mcap", "/x/a/cal.mcap", "calibration"),
        Session("a/small.mcap", "/x/a/small.mcap", "capture", calibration="a/cal.mcap", bytes=10),
        Session("a/big.mcap", "/x/a/big.mcap", "capture", calibration="a/cal.mcap", bytes=99),
        Session("a/given.mcap", "/x/a/given.mcap", "capture", rig="/x/rig.json", calibration="/x/rig.json"),
        Session("a/bad.mcap", "/x/a/bad.mcap", "unknown", error="unreadable"),
    ]


class Work:
    """Records what ran, in order."""

    def __init__(self):
        self.calls = []

    def process(self, session, calibration=None, motors=None):
        self.calls.append(("process", session.path, calibration and calibration.path, motors))
        status = "failed" if session.error else "ok"
        return SessionResult(session.path, session.kind, status=status, error=session.error)

    def prepare(self, session):
        self.calls.append(("prepare", session.path))
        return f"motors of {session.path}"

    def tasks(self):
        return SessionWork(process=self.process, prepare=self.prepare, preload=lambda: None)


def test_a_plan_holds_captures_until_their_calibration_and_motors_are_done():
    work, progress = Work(), []
    plan = Plan(sessions(), work.tasks(), lambda *a: progress.append(a), early=True)
    assert work.calls == [("process", "a/bad.mcap", None, None)]          # fails at once
    assert [s.path for s, _, _ in plan.ready] == ["a/cal.mcap", "a/given.mcap"]
    assert [s.path for s in plan.prepare] == ["a/big.mcap", "a/small.mcap"]   # the biggest first
    assert progress[-1] == (1, 5)
    plan.ready.clear()
    plan.prepared(plan.prepare.popleft(), "motors")                       # its calibration still runs
    assert not plan.ready
    calibration = SessionResult("a/cal.mcap", "calibration", status="ok")
    plan.finish(sessions()[0], calibration)
    # small's motors step had not started: it is dropped, and small does that part itself
    assert [(s.path, c, m) for s, c, m in plan.ready] == [("a/big.mcap", calibration, "motors"),
                                                          ("a/small.mcap", calibration, None)]
    assert not plan.prepare and not plan.waiting
    assert progress[-1] == (2, 5)


def test_a_started_motors_step_is_waited_for():
    work = Work()
    plan = Plan(sessions(), work.tasks(), None, early=True)
    started = plan.prepare.popleft()                                      # big's step runs
    calibration = SessionResult("a/cal.mcap", "calibration", status="ok")
    plan.finish(sessions()[0], calibration)
    assert [(s.path, m) for s, _, m in plan.ready] == [("a/cal.mcap", None), ("a/given.mcap", None),
                                                       ("a/small.mcap", None)]
    assert list(plan.waiting) == ["a/big.mcap"]
    plan.prepared(started, "motors")
    assert [(s.path, m) for s, _, m in plan.ready][-1] == ("a/big.mcap", "motors") and not plan.waiting


def test_one_job_runs_calibrations_first_and_captures_without_early_motors():
    work = Work()
    plan = Plan(sessions(), work.tasks(), None, early=False)
    run_local(plan, 1)
    assert work.calls == [("process", "a/bad.mcap", None, None), ("process", "a/cal.mcap", None, None),
                          ("process", "a/given.mcap", None, None), ("process", "a/big.mcap", "a/cal.mcap", None),
                          ("process", "a/small.mcap", "a/cal.mcap", None)]
    assert sorted(plan.results) == sorted(s.path for s in sessions())
    assert {r.status for path, r in plan.results.items() if path != "a/bad.mcap"} == {"ok"}


class FileWork(Work):
    """Records what ran in a file, from whichever process ran it."""

    def __init__(self, log_path):
        super().__init__()
        self.log_path = str(log_path)

    def process(self, session, calibration=None, motors=None):
        with open(self.log_path, "a") as log:
            log.write(f"process {session.path} {motors}\n")
        return super().process(session, calibration, motors)

    def prepare(self, session):
        with open(self.log_path, "a") as log:
            log.write(f"prepare {session.path}\n")
        return super().prepare(session)


def test_two_jobs_start_motors_steps_only_on_idle_workers(tmp_path):
    # the calibration and the capture with a given rig take both workers; when the
    # calibration is done its captures have had no idle worker, so each does its motors itself
    work = FileWork(tmp_path / "calls.txt")
    plan = Plan(sessions(), work.tasks(), None, early=True)
    run_local(plan, 2)
    calls = sorted((tmp_path / "calls.txt").read_text().splitlines())
    assert calls == ["process a/bad.mcap None", "process a/big.mcap None", "process a/cal.mcap None", "process a/given.mcap None",
                     "process a/small.mcap None"]
    assert sorted(plan.results) == sorted(s.path for s in sessions())


def test_a_calibration_failing_at_once_releases_its_captures_once():
    for early in (True, False):
        work = Work()
        plan = Plan([Session("b/cal.mcap", "/x/b/cal.mcap", "calibration", error="unreadable"),
                     Session("b/walk.mcap", "/x/b/walk.mcap", "capture", calibration="b/cal.mcap")],
                    work.tasks(), None, early=early)
        assert [(s.path, c.path, m) for s, c, m in plan.ready] == [("b/walk.mcap", "b/cal.mcap", None)]
        assert not plan.prepare and not plan.waiting
        run_local(plan, 1)
        assert plan.results["b/walk.mcap"].status == "ok"           # this Work does not look at the calibration
        assert [call[:3] for call in work.calls] == [("process", "b/cal.mcap", None),
                                                    ("process", "b/walk.mcap", "b/cal.mcap")]
