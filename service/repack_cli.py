"""``lipsdf repack``: rewrite model bundles of older formats in today's, losslessly.

A ``quantised-16`` bundle of format 3 stores its detail field as plain 16-bit
arrays (8 bytes a centre); format 4 packs the same grid values
(:mod:`lipsdf.service.core.centre_packing`, 4.3-4.6 bytes a centre on the
shared meshes' bundles), so a store of older bundles shrinks by about 1.7x
without fitting anything again. Each bundle is read and validated, its files
are built in today's format and decoded again in memory, and only if the
decoded field equals the original (each level's centres and weights, as a
set) is the directory replaced, atomically (a server on the store reloads the
model at its next use). Bundles already in today's format, and float32 ones
(there is nothing to pack), are left as they are.

Exit codes: 0 every bundle repacked or left as it is; 1 a bundle could not be
read or written (the others are still done, and a failed one is untouched);
2 bad command-line options.
"""

from __future__ import annotations

import sys
from pathlib import Path

from lipsdf.service.cli_support import EXIT_FAILED, OneLineParser


def repack(path: Path) -> str:
    """Rewrite the bundle at ``path`` in today's format if that packs it; returns what was done, one line.

    Raises
    ------
    BundleError, StorageFull, OSError
      The bundle cannot be read, or the new one not written (the old one is then untouched).
    """
    from lipsdf.service.core.bundle import (DETAIL_FILE, ENCODING_QUANTISED, FORMAT_VERSION,  # noqa: PLC0415
                                            PREVIEW_FILE, BundleError, bundle_files, parse_bundle, read_bundle,
                                            same_field, write_bundle_files)

    bundle = read_bundle(path)
    version = bundle.manifest["format_version"]
    encoding = bundle.manifest["detail"].get("encoding", "float32")
    if version >= FORMAT_VERSION:
        return f"{path}: already format {version}, left as it is"
    if encoding != ENCODING_QUANTISED:
        return f"{path}: format {version}, {encoding} detail field: nothing to pack, left as it is"
    preview = path / PREVIEW_FILE
    extra = {PREVIEW_FILE: preview.read_bytes()} if preview.is_file() else None
    files = bundle_files(bundle.manifest, bundle.network, bundle.centers, bundle.weights, extra, encoding)
    repacked = parse_bundle(files)
    if not same_field(repacked, bundle):
        raise BundleError("the repacked field differs from the stored one: left as it is")
    before = (path / DETAIL_FILE).stat().st_size
    write_bundle_files(path, files)
    after = len(files[DETAIL_FILE])
    return (f"{path}: format {version} -> {FORMAT_VERSION}, detail field {before / 1024:,.0f} KB -> "
            f"{after / 1024:,.0f} KB ({after / max(len(bundle.weights), 1):.2f} bytes a centre)")


def repack_main(argv: list[str]) -> int:
    """Entry point of ``lipsdf repack``; returns the exit status."""
    parser = OneLineParser(prog="lipsdf repack",
                           description="Rewrite model bundles of older formats in today's format, losslessly "
                                       "(format 4 packs a quantised detail field: about 1.7x smaller bundles). "
                                       "For a whole store: lipsdf repack STORE/*/")
    parser.add_argument("bundles", nargs="+", type=Path, metavar="BUNDLE", help="model bundle directories")
    args = parser.parse_args(argv)
    from lipsdf.service.core.bundle import BundleError  # noqa: PLC0415
    from lipsdf.service.core.errors import StorageFull  # noqa: PLC0415

    status = 0
    for path in args.bundles:
        try:
            print(repack(path))
        except (BundleError, StorageFull, OSError) as exc:
            print(f"lipsdf repack: error: {path}: {exc}", file=sys.stderr)
            status = EXIT_FAILED
    return status
