"""What the ``lipsdf`` subcommands share: exit codes and a one-line-error argument parser."""

from __future__ import annotations

import argparse
import sys

EXIT_FAILED = 1  # the input could not be processed (bad mesh or bundle, failed fit, unwritable output)
EXIT_USAGE = 2  # bad command-line options
EXIT_INSTALLATION = 3  # this installation lacks a module the command needs (the operator must install it)


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line ``PROG: error: REASON`` and exit code 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)
