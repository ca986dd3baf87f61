"""Print ``name==version`` pins for the closure of lipsdf's extras, read from the installed environment.

    python requirements/pin.py service > requirements/service.txt
    python requirements/pin.py worker service client > requirements/worker.txt

The pins are constraints (``pip install -c FILE``): pyproject.toml keeps its
ranges, and the README and the Dockerfile install the same versions from
these files. Run it in the venv the README's command 1 made.
"""

from __future__ import annotations

import sys
from importlib import metadata

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

PROJECT = "lipsdf"


def closure(extras: list[str]) -> dict[str, str]:
    """Installed distributions needed by ``lipsdf[extras]``: canonical name -> version."""
    pins: dict[str, str] = {}
    pending = [(PROJECT, tuple(extras))]
    seen: set[tuple[str, tuple[str, ...]]] = set()
    while pending:
        name, wanted = pending.pop()
        if (name, wanted) in seen:
            continue
        seen.add((name, wanted))
        distribution = metadata.distribution(name)
        if canonicalize_name(name) != PROJECT:
            pins[canonicalize_name(name)] = distribution.version
        for line in distribution.requires or []:
            requirement = Requirement(line)
            environments = [{"extra": extra} for extra in wanted] or [{"extra": ""}]
            if requirement.marker and not any(requirement.marker.evaluate(env) for env in environments):
                continue
            pending.append((requirement.name, tuple(sorted(requirement.extras))))
    return pins


def main(extras: list[str]) -> int:
    print(f"# pip install -c this file: pins of lipsdf[{','.join(extras)}], from requirements/pin.py")
    for name, version in sorted(closure(extras).items()):
        # A local CPU build (torch 2.13.0+cpu) is pinned by its public version, which matches it.
        print(f"{name}=={version.split('+')[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
