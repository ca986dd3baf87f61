"""The installed package is one namespace, ``lipsdf``: nothing generic (client, service, worker) at the top level."""

from __future__ import annotations

import subprocess
import sys
import zipfile

import pytest

from tests.jobs_fixtures import REPO

GENERIC = ("client", "service", "worker")


def _python(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_everything_imports_under_lipsdf_from_anywhere(tmp_path):
    result = _python(
        "import lipsdf, lipsdf.service.core.engine, lipsdf.service.api, lipsdf.worker.fit\n"
        "from lipsdf import AsyncClient, Client, errors\n"
        "assert lipsdf.Client is Client and lipsdf.errors is errors and lipsdf.service.core.engine\n"
        "assert issubclass(errors.NotFoundError, lipsdf.LipsdfError)\n"
        "print(Client.__module__)",
        cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "lipsdf._sync"


@pytest.mark.parametrize("name", GENERIC)
def test_generic_top_level_names_are_not_importable(tmp_path, name):
    elsewhere = _python(f"import {name}", cwd=tmp_path)
    assert elsewhere.returncode != 0 and "ModuleNotFoundError" in elsewhere.stderr, elsewhere.stderr
    # from the repository root the folder is on sys.path; it refuses to load under the generic name
    at_root = _python(f"import {name}", cwd=REPO)
    assert at_root.returncode != 0 and "import lipsdf" in at_root.stderr, at_root.stderr


def test_a_built_wheel_holds_only_the_lipsdf_package(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(tmp_path), str(REPO)], check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("lipsdf-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {name.split("/")[0] for name in names} == {"lipsdf", wheel.name.split("-py")[0] + ".dist-info"}
    for module in ("lipsdf/__init__.py", "lipsdf/_sync.py", "lipsdf/service/core/engine.py",
                   "lipsdf/worker/fit.py", "lipsdf/service/api/app.py"):
        assert module in names
    assert not any(name.startswith("lipsdf/tests") for name in names)
    entry_points = zipfile.ZipFile(wheel).read(wheel.name.split("-py")[0] + ".dist-info/entry_points.txt").decode()
    assert "lipsdf = lipsdf.worker.cli:main" in entry_points
