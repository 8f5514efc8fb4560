"""tests/conftest.py's handling of a worker killed by a native crash: up to twice per test, under xdist's group
scheduler."""
import pytest
from xdist.scheduler.load import LoadScheduling
from xdist.scheduler.loadgroup import LoadGroupScheduling

from tests import conftest


def _crash_report(nodeid):
    return pytest.TestReport(nodeid=nodeid, location=(nodeid, None, nodeid), keywords={}, outcome="failed",
                             longrepr=f"worker 'gw1' crashed while running {nodeid!r}", when="???")


def test_a_native_crash_is_a_rerun_up_to_twice_per_test_under_the_group_scheduler(monkeypatch):
    monkeypatch.setattr(conftest, "CRASH_RERUNS", {})
    group = LoadGroupScheduling.__new__(LoadGroupScheduling)  # only its type is read
    reports = [_crash_report("tests/a.py::t") for _ in range(conftest.MAX_CRASH_RERUNS + 1)]
    for r in reports[:-1]:
        conftest.pytest_handlecrashitem("tests/a.py::t", r, group)
        assert r.outcome == "rerun" and not r.failed
        assert conftest.pytest_report_teststatus(r) == ("rerun", "R", "RERUN")
    conftest.pytest_handlecrashitem("tests/a.py::t", reports[-1], group)  # one crash too many: a failure
    last = reports[-1]
    assert last.outcome == "failed" and last.failed and conftest.pytest_report_teststatus(last) is None
    assert conftest.MAX_CRASH_RERUNS == 2 and list(conftest.CRASH_RERUNS) == ["tests/a.py::t"]
    assert len(conftest.CRASH_RERUNS["tests/a.py::t"]) == 2 and "crashed" in conftest.CRASH_RERUNS["tests/a.py::t"][0]
    other = _crash_report("tests/a.py::u")  # another test has its own count
    conftest.pytest_handlecrashitem("tests/a.py::u", other, group)
    assert other.outcome == "rerun"


def test_a_crash_under_a_scheduler_that_does_not_run_it_again_stays_a_failure(monkeypatch):
    monkeypatch.setattr(conftest, "CRASH_RERUNS", {})
    report = _crash_report("tests/b.py::t")
    conftest.pytest_handlecrashitem("tests/b.py::t", report, LoadScheduling.__new__(LoadScheduling))
    assert report.outcome == "failed" and conftest.CRASH_RERUNS == {}
