"""Values built once off the request path: ready, failed, and stopped by their executor's shutdown."""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor

import pytest

from lipsdf.service.core.background_build import FAILED, NOT_STARTED, READY, BackgroundBuild
from lipsdf.service.core.query_scheduling import SmallFirstExecutor


def test_a_build_runs_once_and_reports_its_value():
    calls = []

    def build():
        calls.append(1)
        return 42

    build_once = BackgroundBuild("answer", build, describe_value=lambda value: {"value": value})
    assert build_once.state == NOT_STARTED and build_once.get() in (None, 42)
    assert build_once.get(wait=True) == 42 and build_once.get(wait=True) == 42
    assert calls == [1] and build_once.state == READY
    assert build_once.describe()["value"] == 42


def test_a_failing_build_warns_and_raises_to_whoever_waits(caplog):
    def build():
        raise ValueError("no surface")

    failing = BackgroundBuild("cover", build)
    with caplog.at_level(logging.INFO, logger="lipsdf.engine"), pytest.raises(ValueError, match="no surface"):
        failing.get(wait=True)
    assert failing.state == FAILED and "no surface" in failing.describe()["error"]
    assert [record.levelno for record in caplog.records] == [logging.WARNING]


@pytest.mark.parametrize("make_executor", [lambda: ThreadPoolExecutor(1), lambda: SmallFirstExecutor(1)])
def test_a_build_stopped_by_its_executor_s_shutdown_is_not_reported_as_a_failure(caplog, make_executor):
    executor = make_executor()
    executor.shutdown()
    stopped = BackgroundBuild("zero_set_cover", lambda: executor.submit(sum, [1, 2]).result())
    with caplog.at_level(logging.INFO, logger="lipsdf.engine"), pytest.raises(RuntimeError):
        stopped.get(wait=True)
    assert stopped.state == FAILED
    assert [record.levelno for record in caplog.records] == [logging.INFO]
    assert "stopped" in caplog.records[0].getMessage()
