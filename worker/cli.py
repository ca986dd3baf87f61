"""The ``lipsdf`` command: ``fit``, ``serve``, ``worker``, ``mesh``, ``plot`` and ``repack`` subcommands.

Heavy modules are imported only by the subcommand that needs them, so
``lipsdf serve`` runs in an image without torch.
"""

from __future__ import annotations

import sys

USAGE = """usage: lipsdf <command> [options]

commands:
  fit     fit a mesh into a model bundle
  serve   serve a store of bundles over HTTP (with an embedded worker for fit jobs)
  worker  run the fit jobs queued in a store
  mesh    extract a bundle's zero level set as a mesh (ply, obj, stl, glb)
  plot    draw a bundle's field on a cutting plane into a PNG
  repack  rewrite bundles of older formats in today's, losslessly (smaller)

Run 'lipsdf <command> --help' for a command's options."""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in {"-h", "--help"}:
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "fit":
        from lipsdf.worker.fit_cli import fit_main

        return fit_main(rest)
    if command == "serve":
        from lipsdf.service.cli import serve_main

        return serve_main(rest)
    if command == "worker":
        from lipsdf.worker.jobs import worker_main

        return worker_main(rest)
    if command == "mesh":
        from lipsdf.service.visual_cli import mesh_main

        return mesh_main(rest)
    if command == "plot":
        from lipsdf.service.visual_cli import plot_main

        return plot_main(rest)
    if command == "repack":
        from lipsdf.service.repack_cli import repack_main

        return repack_main(rest)
    print(f"lipsdf: unknown command {command!r}\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
