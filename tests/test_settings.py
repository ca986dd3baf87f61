"""Server settings: every one documented, and the optional bounds liftable from the environment."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from pydantic import ValidationError

from lipsdf.service.config import Settings

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_every_setting_has_a_row_in_a_settings_table():
    rows = set()
    for page in ("api.md", "jobs.md"):
        rows |= set(re.findall(r"^\| `(LIPSDF_[A-Z0-9_]+)` \|", (DOCS / page).read_text(), flags=re.MULTILINE))
    documented = sorted(f"LIPSDF_{name.upper()}" for name in Settings.model_fields)
    missing = [name for name in documented if name not in rows]
    assert missing == []


@pytest.mark.parametrize("text", ["", "none", "None"])
def test_an_empty_or_none_optional_bound_is_unset(monkeypatch, text):
    for name in ("LARGE_REQUESTS_RUNNING", "MAX_INFLIGHT_POINTS", "REQUEST_DEADLINE_S"):
        monkeypatch.setenv(f"LIPSDF_{name}", text)
    settings = Settings()
    assert settings.large_requests_running is None
    assert settings.max_inflight_points is None
    assert settings.request_deadline_s is None


def test_bounds_from_the_environment_are_checked(monkeypatch):
    monkeypatch.setenv("LIPSDF_LARGE_REQUESTS_RUNNING", "3")
    assert Settings().large_requests_running == 3
    monkeypatch.setenv("LIPSDF_LARGE_REQUESTS_RUNNING", "0")
    with pytest.raises(ValidationError):
        Settings()
    monkeypatch.setenv("LIPSDF_LARGE_REQUESTS_RUNNING", "two")
    with pytest.raises(ValidationError):
        Settings()
    monkeypatch.delenv("LIPSDF_LARGE_REQUESTS_RUNNING")
    assert Settings().large_requests_running == 2
