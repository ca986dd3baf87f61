"""What the ``lipsdf`` subcommands share: exit codes and a one-line-error argument parser."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

EXIT_FAILED = 1  # the input could not be processed (bad mesh or bundle, failed fit, unwritable output)
EXIT_USAGE = 2  # bad command-line options
EXIT_INSTALLATION = 3  # this installation lacks a module the command needs (the operator must install it)


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line ``PROG: error: REASON`` and exit code 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def unwritable_store(store: str | os.PathLike) -> str | None:
    """Why the store directory cannot be written by this process, as one line for an operator; None if it can.

    Creates the directory if needed and writes (then removes) a probe file in it, so that a container started
    on a volume it does not own says so at once instead of failing later with a traceback.
    """
    store = Path(store)
    try:
        store.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=store, prefix=".write-probe-"):
            pass
    except OSError as exc:
        uid = os.getuid() if hasattr(os, "getuid") else "?"
        gid = os.getgid() if hasattr(os, "getgid") else "?"
        return (f"cannot write the store directory {store.resolve()} ({exc.strerror or exc}) as uid {uid} gid {gid}: "
                f"make it writable for that user (on the host: `chown -R {uid}:{gid} DIR` for a bind mount, "
                f"or use a volume), or pass another --store / LIPSDF_STORE")
    return None
