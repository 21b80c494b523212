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
    assert [(s.path, c, m) for s, c, m in plan.ready] == [("a/big.mcap", calibration, "motors")]
    plan.prepared(plan.prepare.popleft(), None)
    assert [s.path for s, _, _ in plan.ready] == ["a/big.mcap", "a/small.mcap"] and not plan.waiting
    assert progress[-1] == (2, 5)


def test_one_job_runs_calibrations_first_and_captures_without_early_motors():
    work = Work()
    plan = Plan(sessions(), work.tasks(), None, early=False)
    run_local(plan, 1)
    assert work.calls == [("process", "a/bad.mcap", None, None), ("process", "a/cal.mcap", None, None),
                          ("process", "a/given.mcap", None, None), ("process", "a/big.mcap", "a/cal.mcap", None),
                          ("process", "a/small.mcap", "a/cal.mcap", None)]
    assert sorted(plan.results) == sorted(s.path for s in sessions())
    assert {r.status for path, r in plan.results.items() if path != "a/bad.mcap"} == {"ok"}
