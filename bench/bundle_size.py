"""Bundle bytes against the mesh as binary PLY, and load time, for bundles re-written in today's format.

    python bench/bundle_size.py bench/out/MESH-default /work/shared/meshes/MESH.obj [...pairs] [--output FILE]

Each bundle is read, written again through ``write_bundle`` (today's format: the quantised detail field
packed, :mod:`lipsdf.service.core.centre_packing`) into a temporary directory, and read back; the decoded
field must equal the original (each level's centres and weights as a set). Reported per bundle: bytes of the
network, the detail field before and after (bytes a centre), the bundle without its preview picture against
the mesh exported as binary PLY by trimesh (issue 18's measure), and the load time: ``read_bundle`` (files,
checksums, decoding) and the engine's construction on top (the detail index, two onnxruntime sessions),
best of three.
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lipsdf.service.core.bundle import (DETAIL_FILE, MANIFEST_FILE, NETWORK_FILE, read_bundle,  # noqa: E402
                                        same_field, write_bundle)
from lipsdf.service.core.engine import SdfModel  # noqa: E402


def best_of(function, repeat: int = 3) -> tuple[object, float]:
    best, result = np.inf, None
    for _ in range(repeat):
        started = time.perf_counter()
        result = function()
        best = min(best, time.perf_counter() - started)
    return result, best


def measure(bundle_dir: Path, mesh_path: Path, executor) -> dict:
    source = read_bundle(bundle_dir)
    mesh = trimesh.load(mesh_path, force="mesh")
    ply = len(mesh.export(file_type="ply", encoding="binary"))
    with tempfile.TemporaryDirectory() as scratch:
        target = Path(scratch) / "bundle"
        written = write_bundle(target, source.manifest, source.network, source.centers, source.weights,
                               encoding=source.manifest["detail"].get("encoding", "float32"))
        same = same_field(written, source)
        _, read_seconds = best_of(lambda: read_bundle(target))
        _, engine_seconds = best_of(lambda: SdfModel(read_bundle(target), executor))
        sizes = {name: (target / name).stat().st_size for name in (MANIFEST_FILE, NETWORK_FILE, DETAIL_FILE)}
    before = (bundle_dir / DETAIL_FILE).stat().st_size
    count = len(source.weights)
    total = sum(sizes.values())
    return dict(mesh=mesh_path.stem, centres=count, network=sizes[NETWORK_FILE], detail_before=before,
                detail=sizes[DETAIL_FILE], total=total, total_before=total - sizes[DETAIL_FILE] + before, ply=ply,
                read=read_seconds, engine=engine_seconds, same=same)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pairs", nargs="+", metavar="BUNDLE MESH")
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    if len(args.pairs) % 2:
        parser.error("give bundles and meshes in pairs")
    out = io.StringIO()
    out.write("| mesh | centres | network KB | detail KB before -> packed (B a centre) | bundle KB before -> "
              "now (no preview) | binary PLY KB | bundle / PLY before -> now | read_bundle s | + engine s | "
              "same field |\n|---|---|---|---|---|---|---|---|---|---|\n")
    with ThreadPoolExecutor(2) as executor:
        for bundle_dir, mesh_path in zip(args.pairs[::2], args.pairs[1::2]):
            r = measure(Path(bundle_dir), Path(mesh_path), executor)
            out.write(f"| {r['mesh']} | {r['centres']:,} | {r['network'] / 1024:.0f} | "
                      f"{r['detail_before'] / 1024:.0f} ({r['detail_before'] / r['centres']:.2f}) -> "
                      f"{r['detail'] / 1024:.0f} ({r['detail'] / r['centres']:.2f}) | "
                      f"{r['total_before'] / 1024:.0f} -> {r['total'] / 1024:.0f} | {r['ply'] / 1024:.0f} | "
                      f"{r['total_before'] / r['ply']:.2f}x -> {r['total'] / r['ply']:.2f}x | {r['read']:.3f} | "
                      f"{r['engine']:.3f} | {'yes' if r['same'] else 'NO'} |\n")
            print(out.getvalue().splitlines()[-1], flush=True)
    if args.output:
        args.output.write_text(out.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(main())
