"""glibc's allocator settings for the server process: a fixed mmap threshold gives large arrays back."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from lipsdf.service.allocator import MAX_MMAP_THRESHOLD_BYTES, _glibc_mallopt, tune_malloc
from lipsdf.service.config import Settings

glibc_only = pytest.mark.skipif(_glibc_mallopt() is None, reason="the C library is not glibc")

# Frees a large mapped array (which raises glibc's dynamic threshold past its size), then allocates 40 arrays of
# 2 MB, each followed by a small long-lived block, and frees the arrays: with the dynamic threshold the arrays
# came from the heap and their holes between the small blocks stay resident; with a fixed threshold they were
# mapped and are unmapped.
HOLES = textwrap.dedent("""
    import sys
    from lipsdf.service.allocator import tune_malloc
    if sys.argv[1] == "fixed":
        tune_malloc(0, 1 << 20)
    import numpy as np

    def rss_mb():
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) for line in status if line.startswith("VmRSS")) / 1024

    np.ones(1 << 20).sum()  # 8 MB: mapped, then freed
    base = rss_mb()
    blocks, keep = [], []
    for _ in range(40):
        blocks.append(np.ones((2 << 20) // 8))
        keep.append(bytearray(1024))
    del blocks
    print(rss_mb() - base)
""")


def _growth_mb(mode: str) -> float:
    return float(subprocess.run([sys.executable, "-c", HOLES, mode], check=True, capture_output=True,
                                text=True).stdout)


@glibc_only
def test_a_fixed_mmap_threshold_gives_freed_arrays_back_to_the_system():
    dynamic, fixed = _growth_mb("dynamic"), _growth_mb("fixed")
    assert dynamic > 60  # 40 holes of 2 MB stay resident between the kept blocks
    assert fixed < 10  # the kept blocks alone: 40 x 1 KB


@glibc_only
def test_tune_malloc_reports_what_glibc_accepted():
    """In a subprocess: the settings last for the whole process, and this one runs the rest of the suite."""
    script = "from lipsdf.service.allocator import tune_malloc; print(tune_malloc(0, 0), tune_malloc(4, 1 << 20))"
    answer = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True, text=True).stdout
    assert answer.split() == ["{}", "{'arena_max':", "4,", "'mmap_threshold_bytes':", "1048576}"]


def test_out_of_range_settings_are_refused():
    with pytest.raises(ValueError, match="arena_max"):
        tune_malloc(-1, 0)
    with pytest.raises(ValueError, match="mmap_threshold_bytes"):
        tune_malloc(0, MAX_MMAP_THRESHOLD_BYTES + 1)
    with pytest.raises(ValueError):
        Settings(malloc_mmap_threshold_bytes=MAX_MMAP_THRESHOLD_BYTES + 1)
    assert Settings().malloc_arena_max == 2 and Settings().malloc_mmap_threshold_bytes == 1 << 20
