"""Swapping two directories in one step, so that a replaced model is never missing.

Replacing a directory with ``os.rename`` takes two renames (the old one
aside, the new one in), and between them the path does not exist: a query
for a model being re-uploaded answers 404 (409 on a scene holding it; the
session-17 soak saw two in ten minutes). Linux's ``renameat2`` with
``RENAME_EXCHANGE`` swaps two paths atomically; the standard library does not
expose it (Python 3.11), so it is called through ``ctypes``. Where the C
library, the kernel or the filesystem lacks it, :func:`exchange` says so and
the caller falls back to the two renames.
"""

from __future__ import annotations

import ctypes
import errno
import os
from pathlib import Path

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2
# what renameat2 answers where the kernel or the filesystem cannot exchange (overlayfs: EXDEV for a lower layer)
_UNSUPPORTED = {errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV}


def _renameat2():
    try:
        function = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return None
    function.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    function.restype = ctypes.c_int
    return function


_RENAMEAT2 = _renameat2()


def exchange(first: str | os.PathLike, second: str | os.PathLike) -> bool:
    """Swap the two existing paths in one atomic step; False (nothing done) where that is not supported.

    Raises
    ------
    OSError
      Any other failure (a path missing, permissions).
    """
    if _RENAMEAT2 is None:
        return False
    first, second = os.fsencode(Path(first)), os.fsencode(Path(second))
    if _RENAMEAT2(_AT_FDCWD, first, _AT_FDCWD, second, _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in _UNSUPPORTED:
        return False
    raise OSError(code, os.strerror(code), os.fsdecode(first), None, os.fsdecode(second))
