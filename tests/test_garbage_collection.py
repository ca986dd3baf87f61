"""`lipsdf serve` exempts what exists at startup from the garbage collector; later garbage is still collected."""

from __future__ import annotations

import gc
import weakref

import pytest

from lipsdf.service import cli
from lipsdf.service.garbage_collection import freeze_startup_objects


@pytest.fixture
def thawed():
    yield
    gc.unfreeze()


class Node:
    def __init__(self):
        self.itself = self


def test_objects_alive_at_the_freeze_leave_the_collector_s_walk_and_later_cycles_are_still_collected(thawed):
    tracked_before = len(gc.get_objects())
    kept = Node()
    frozen = freeze_startup_objects()
    assert frozen > 1000
    assert len(gc.get_objects()) < tracked_before - 1000
    assert not any(obj is kept for obj in gc.get_objects()), "an object alive at the freeze is not walked again"

    later = Node()
    alive = weakref.ref(later)
    del later
    gc.collect()
    assert alive() is None, "a reference cycle made after the freeze is collected"


def test_serve_freezes_once_the_app_is_built(tmp_path, monkeypatch, thawed):
    seen = {}

    def run(app, **_):
        seen["app_frozen"] = not any(obj is app for obj in gc.get_objects())
        seen["frozen"] = gc.get_freeze_count()

    monkeypatch.setattr("uvicorn.run", run)
    gc.unfreeze()
    assert cli.serve_main(["--store", str(tmp_path / "store"), "--no-worker"]) == 0
    assert seen["frozen"] > 1000 and seen["app_frozen"]
