"""The C allocator's settings for a long-running server process.

glibc's malloc raises its mmap threshold each time a block it had mapped with mmap is freed (up to 32 MiB on
64-bit), so later blocks of that size come from the heap arenas instead, where a free hole below a live block
is never given back to the system; and each thread that allocates under contention gets an arena of its own
(up to 8 per core). A server whose request threads allocate and free arrays of many sizes (request bodies,
chunk results, concatenated answers) then grows its resident memory without leaking anything
(bench/results/soak.md, session 8). A fixed threshold keeps large arrays mapped, so their pages go back to the
system when they are freed, and a small number of arenas bounds the fragmentation of the small blocks.

``lipsdf serve`` applies :func:`tune_malloc` before it starts any thread (``LIPSDF_MALLOC_ARENA_MAX``,
``LIPSDF_MALLOC_MMAP_THRESHOLD_BYTES``; 0 leaves glibc's own behaviour). Elsewhere (musl, macOS) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

logger = logging.getLogger(__name__)

# mallopt parameters, from glibc's malloc.h
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8

# glibc refuses thresholds above HEAP_MAX_SIZE / 2 on 64-bit systems
MAX_MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024


def _glibc_mallopt():
    """glibc's ``mallopt``, or None where the C library is not glibc."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        libc.gnu_get_libc_version()
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt


def tune_malloc(arena_max: int, mmap_threshold_bytes: int) -> dict[str, int]:
    """Set glibc's arena count and a fixed mmap threshold for this process.

    Parameters
    ----------
    arena_max : int
      Most malloc arenas (>= 0; 0 leaves glibc's default of 8 per core).
    mmap_threshold_bytes : int
      Blocks at least this large are mapped with mmap and unmapped when freed; a set value also stops glibc
      from raising it (0 leaves the dynamic threshold). At most ``MAX_MMAP_THRESHOLD_BYTES``.

    Returns
    -------
    applied : dict
      The settings glibc accepted, by name; empty where the C library is not glibc.

    Raises
    ------
    ValueError
      A value out of range.
    """
    if arena_max < 0:
        raise ValueError(f"arena_max must be >= 0, got {arena_max}")
    if not 0 <= mmap_threshold_bytes <= MAX_MMAP_THRESHOLD_BYTES:
        raise ValueError(f"mmap_threshold_bytes must be in [0, {MAX_MMAP_THRESHOLD_BYTES}], got {mmap_threshold_bytes}")
    mallopt = _glibc_mallopt()
    if mallopt is None:
        return {}
    applied = {}
    for name, parameter, value in (("arena_max", M_ARENA_MAX, arena_max),
                                   ("mmap_threshold_bytes", M_MMAP_THRESHOLD, mmap_threshold_bytes)):
        if value and mallopt(parameter, value) == 1:
            applied[name] = value
        elif value:
            logger.warning("glibc refused mallopt %s = %d", name, value)
    return applied
