"""The garbage collector in a long-running server process: what exists at startup is not looked at again.

A full collection walks every object the collector tracks. A serving process tracks about 170k with two models
loaded, two thirds of them made at startup (the imported modules' functions, types and tuples, the app's routes
and schemas), so each full collection took 88-96 ms, with every thread that runs Python code stopped, about 20
times a minute under bench/load.py's mix (bench/results/load.md, session 22). Those objects live as long as the
process: :func:`freeze_startup_objects`, called by ``lipsdf serve`` once the app is built, moves them to the
collector's permanent generation, and a full collection then takes 14-21 ms. Objects made later (models,
requests) are collected as before. Library users who build the app in their own process keep their own
collector's settings: only the ``serve`` entry point calls it.
"""

from __future__ import annotations

import gc


def freeze_startup_objects() -> int:
    """Collect once, then exempt every object alive now from later collections; returns how many were exempted."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
