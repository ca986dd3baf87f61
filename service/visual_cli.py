"""``lipsdf mesh`` and ``lipsdf plot``: see a model bundle from the command line.

Exit codes: 0 success; 1 the bundle cannot be read or the output cannot be
written; 2 bad command-line options. Every failure prints one line
``lipsdf <command>: error: <reason>`` on stderr and leaves the output file
untouched (outputs are written to a temporary sibling, then renamed).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from lipsdf.service.cli_support import EXIT_FAILED, OneLineParser


def _default_threads() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def build_mesh_parser() -> argparse.ArgumentParser:
    from lipsdf.service.core.extract import MESH_FORMATS  # noqa: PLC0415

    parser = OneLineParser(prog="lipsdf mesh",
                     description="Extract a level set of a model's field F as a triangle mesh (marching cubes, "
                                 "world units, faces oriented outward).")
    parser.add_argument("bundle", type=Path, help="model bundle directory")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE",
                        help=f"mesh file to write; its extension gives the format ({', '.join(MESH_FORMATS)})")
    parser.add_argument("--format", choices=MESH_FORMATS, help="mesh format (default: from --out's extension)")
    parser.add_argument("--resolution", type=_positive_int, default=256, metavar="N",
                        help="voxels along the longest side of the padded bounding box (default: 256)")
    parser.add_argument("--level", type=_finite_float, default=0.0, metavar="L",
                        help="iso-value of F in world units (default: 0, the surface)")
    parser.add_argument("--no-detail", action="store_true",
                        help="extract the network f alone, without the detail field")
    parser.add_argument("--dense", action="store_true",
                        help="evaluate every grid node instead of culling with the Lipschitz bound (slow; a check)")
    parser.add_argument("--threads", type=_positive_int, default=None, metavar="N",
                        help="threads evaluating the field (default: CPU cores)")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")
    return parser


def build_plot_parser() -> argparse.ArgumentParser:
    from lipsdf.service.core.preview import DEFAULT_HEIGHT, DEFAULT_RENDER_RESOLUTION, DEFAULT_WIDTH  # noqa: PLC0415

    parser = OneLineParser(prog="lipsdf plot",
                     description="Draw F on a cutting plane (iso-contours, zero contour, detail support), |grad F| "
                                 "with the > 1 region marked, and the shaded zero set, into a PNG.")
    parser.add_argument("bundle", type=Path, help="model bundle directory")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.png", help="PNG file to write")
    parser.add_argument("--axis", choices=["x", "y", "z"], default="z", help="normal of the cutting plane (default: z)")
    parser.add_argument("--offset", type=_finite_float, default=0.0, metavar="D",
                        help="world distance of the plane from the middle of the model's box (default: 0)")
    parser.add_argument("--width", type=_positive_int, default=DEFAULT_WIDTH, metavar="PX",
                        help=f"picture width in pixels (default: {DEFAULT_WIDTH})")
    parser.add_argument("--height", type=_positive_int, default=DEFAULT_HEIGHT, metavar="PX",
                        help=f"picture height in pixels (default: {DEFAULT_HEIGHT})")
    parser.add_argument("--render-resolution", type=_positive_int, default=DEFAULT_RENDER_RESOLUTION, metavar="N",
                        help=f"marching cubes resolution of the shaded zero set (default: {DEFAULT_RENDER_RESOLUTION})")
    parser.add_argument("--threads", type=_positive_int, default=None, metavar="N",
                        help="threads evaluating the field (default: CPU cores)")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")
    return parser


def _load_model(bundle_path: Path, executor):
    """The loaded model, or the exception saying why the bundle cannot be read."""
    from lipsdf.service.core.bundle import BundleError, read_bundle  # noqa: PLC0415
    from lipsdf.service.core.engine import SdfModel  # noqa: PLC0415

    try:
        return SdfModel(read_bundle(bundle_path), executor)
    except (BundleError, OSError) as exc:
        return exc


def mesh_main(argv: list[str]) -> int:
    """Entry point of ``lipsdf mesh``; returns the exit status."""
    parser = build_mesh_parser()
    args = parser.parse_args(argv)
    from lipsdf.service.core.errors import FeatureUnavailable, InvalidInput  # noqa: PLC0415
    from lipsdf.service.core.extract import extract_mesh, format_from_path, mesh_bytes, write_atomically  # noqa: PLC0415

    try:
        mesh_format = args.format or format_from_path(args.out)
        if args.format and args.out.suffix and args.out.suffix.lower().lstrip(".") != args.format:
            raise InvalidInput(f"--format {args.format} does not match the extension of --out {args.out}")
    except InvalidInput as exc:
        parser.error(exc.message)
    started = time.perf_counter()
    with ThreadPoolExecutor(args.threads or _default_threads(), thread_name_prefix="lipsdf-mesh") as executor:
        model = _load_model(args.bundle, executor)
        if isinstance(model, Exception):
            print(f"lipsdf mesh: error: {model}", file=sys.stderr)
            return EXIT_FAILED
        try:
            mesh = extract_mesh(model, args.resolution, level=args.level, include_detail=not args.no_detail,
                                dense=args.dense)
        except InvalidInput as exc:
            parser.error(exc.message)
        except FeatureUnavailable as exc:
            print(f"lipsdf mesh: error: {exc.message}", file=sys.stderr)
            return EXIT_FAILED
    try:
        write_atomically(args.out, mesh_bytes(mesh, mesh_format))
    except OSError as exc:
        print(f"lipsdf mesh: error: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILED
    if not args.quiet:
        stats = mesh.stats
        cells = "x".join(str(c) for c in stats["grid_cells"])
        print(f"{len(mesh.vertices)} vertices, {len(mesh.faces)} faces"
              f"{' (the level set misses the grid)' if len(mesh.faces) == 0 else ''}")
        print(f"grid {cells} voxels of {stats['voxel_world']:.4g} world, {stats['method']}: "
              f"{stats['evaluated_nodes']} field evaluations for {stats['grid_nodes']} nodes "
              f"({100 * stats['evaluated_nodes'] / stats['grid_nodes']:.1f}%)")
        print(f"level {args.level:g} world, {'network only' if args.no_detail else 'network + detail'}, "
              f"{time.perf_counter() - started:.2f} s")
        print(f"mesh written to {args.out}")
    return 0


def plot_main(argv: list[str]) -> int:
    """Entry point of ``lipsdf plot``; returns the exit status."""
    parser = build_plot_parser()
    args = parser.parse_args(argv)
    from lipsdf.service.core.errors import FeatureUnavailable, InvalidInput  # noqa: PLC0415
    from lipsdf.service.core.extract import write_atomically  # noqa: PLC0415
    from lipsdf.service.core.preview import render_preview_png  # noqa: PLC0415

    started = time.perf_counter()
    with ThreadPoolExecutor(args.threads or _default_threads(), thread_name_prefix="lipsdf-plot") as executor:
        model = _load_model(args.bundle, executor)
        if isinstance(model, Exception):
            print(f"lipsdf plot: error: {model}", file=sys.stderr)
            return EXIT_FAILED
        try:
            png = render_preview_png(model, model_id=args.bundle.resolve().name, axis=args.axis, offset=args.offset,
                                     width=args.width, height=args.height, render_resolution=args.render_resolution)
        except InvalidInput as exc:
            parser.error(exc.message)
        except FeatureUnavailable as exc:
            print(f"lipsdf plot: error: {exc.message}", file=sys.stderr)
            return EXIT_FAILED
    try:
        write_atomically(args.out, png)
    except OSError as exc:
        print(f"lipsdf plot: error: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILED
    if not args.quiet:
        print(f"{args.width}x{args.height} picture of the plane {args.axis} (offset {args.offset:g} world) "
              f"written to {args.out} in {time.perf_counter() - started:.2f} s")
    return 0
