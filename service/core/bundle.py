"""The model bundle: the one place that knows its on-disk format.

A bundle is a directory::

    manifest.json   format version, normalisation, architecture, the detail
                    field's levels (sigma, kernel, count of each), Lipschitz
                    bound, fit record and quality report
    network.onnx    the 1-Lipschitz network f: input ``points`` (n, 3) float32 in
                    normalised coordinates; outputs ``value`` (n, 1) and
                    ``gradient`` (n, 3)
    detail.npz      the detail field d, N centres in normalised coordinates
                    and their weights, level after level in the order of
                    ``detail.levels`` (coarse first), in the encoding named by
                    ``detail.encoding``:
                    ``float32``: ``centers`` (N, 3) and ``weights`` (N,) float32;
                    ``quantised-16``: centres on a grid of 65535 steps over
                    [-R, R] (``center_range`` = R), weights int16 times a
                    power-of-two scale per level (``weight_scales``); from
                    format 4 packed losslessly (:mod:`.centre_packing`,
                    ``centers_packed`` and ``weights_packed``, 4.3-4.6 bytes
                    a centre; a level's centres in Morton order), in format 3
                    as plain ``centers_q`` (N, 3) uint16 and ``weights_q``
                    (N,) int16 (8 bytes a centre). The field is the decoded
                    one: the worker fits, bounds and checks it on the decoded
                    centres and weights.
    preview.png     optional picture of the field

Conventions: the field is ``F(x) = f(x) + d(x)``, negative inside. Normalised
coordinates ``x`` relate to the mesh's own ("world") coordinates by
``world = center + scale * x`` and world distances are ``scale`` times
normalised distances. Every length in the manifest names its unit in its key
(``sigma_normalised``, ``sigma_world``, ...).

The worker writes through :func:`write_bundle`; the service reads through
:func:`read_bundle`, which validates everything (version, checksums, shapes,
dtypes, finite values, ONNX input and output names) and raises
:class:`BundleError` for a bad or tampered bundle. Nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import shutil
import time
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import centre_packing
from .atomic_swap import exchange
from .errors import storage_guard
from .kernels import KERNELS

# 4: quantised-16 packed (centre_packing); 3: ``detail.encoding`` (float32 or
# quantised-16 as plain arrays); 2: the detail field in levels (``detail.levels``),
# float32; 1: one level, read as such.
FORMAT_VERSION = 4
READABLE_FORMAT_VERSIONS = (1, 2, 3, 4)
MANIFEST_FILE = "manifest.json"
NETWORK_FILE = "network.onnx"
DETAIL_FILE = "detail.npz"
PREVIEW_FILE = "preview.png"
REQUIRED_FILES = (MANIFEST_FILE, NETWORK_FILE, DETAIL_FILE)
OPTIONAL_FILES = (PREVIEW_FILE,)

ONNX_INPUT = "points"
ONNX_VALUE = "value"
ONNX_GRADIENT = "gradient"
DETAIL_CENTERS = "centers"
DETAIL_WEIGHTS = "weights"
ENCODING_FLOAT32 = "float32"
ENCODING_QUANTISED = "quantised-16"
DETAIL_ENCODINGS = (ENCODING_FLOAT32, ENCODING_QUANTISED)
QUANTISED_ARRAYS = ("centers_q", "center_range", "weights_q", "weight_scales")  # format 3
PACKED_ARRAYS = ("centers_packed", "center_range", "weights_packed", "weight_scales")  # format 4
# quantised centres: 65535 steps over [-CENTER_RANGE, CENTER_RANGE] (normalised, where the mesh spans
# [-1, 1] on its longest side): 6.1e-5 a step
CENTER_RANGE = 2.0
CENTER_STEPS = 65535
WEIGHT_STEPS = 32767

# Refuse bundles whose parts are larger than this (bytes, uncompressed).
DEFAULT_MAX_BUNDLE_BYTES = 512 * 1024 * 1024


@dataclass(frozen=True)
class Level:
    """One level of the detail field as the bundle records it."""

    sigma: float  # support radius, normalised units
    kernel: str  # one of KERNELS
    count: int  # its centres: the next ``count`` rows of ``centers`` and ``weights``


class BundleError(ValueError):
    """A bundle is missing, malformed, inconsistent or tampered with."""


@dataclass(frozen=True)
class Bundle:
    """A validated bundle held in memory.

    Attributes
    ----------
    path : Path or None
      Directory it was read from.
    manifest : dict
      Parsed manifest.json.
    network : bytes
      The serialized ONNX model.
    centers : (N, 3) float32
      RBF centres, normalised coordinates.
    weights : (N,) float32
      RBF weights, normalised distance units.
    """

    path: Path | None
    manifest: dict
    network: bytes
    centers: np.ndarray
    weights: np.ndarray

    @property
    def name(self) -> str:
        return str(self.manifest["name"])

    @property
    def center(self) -> np.ndarray:
        """(3,) float64: world position of the normalised origin."""
        return np.asarray(self.manifest["normalisation"]["center"], dtype=np.float64)

    @property
    def scale(self) -> float:
        """World length of one normalised unit."""
        return float(self.manifest["normalisation"]["scale"])

    @property
    def kernel(self) -> str:
        return str(self.manifest["detail"]["kernel"])

    @property
    def sigma(self) -> float:
        """The largest support radius of any RBF, normalised units."""
        return float(self.manifest["detail"]["sigma_normalised"])

    @property
    def levels(self) -> list[Level]:
        """The detail field's levels, coarse first; a format-1 bundle is one level."""
        detail = self.manifest["detail"]
        if "levels" not in detail:
            return [Level(self.sigma, self.kernel, int(detail["count"]))]
        return [Level(float(level["sigma_normalised"]), str(level["kernel"]), int(level["count"]))
                for level in detail["levels"]]

    @property
    def lipschitz_bound(self) -> float:
        """Certified upper bound K on |grad F| everywhere (unit-free)."""
        return float(self.manifest["lipschitz_bound"])


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fail(message: str) -> None:
    raise BundleError(message)


def _finite_number(value: Any, what: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(f"manifest: {what} must be a number")
    number = float(value)
    if not np.isfinite(number):
        _fail(f"manifest: {what} must be finite")
    if positive and number <= 0.0:
        _fail(f"manifest: {what} must be positive")
    return number


def _vector3(value: Any, what: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3:
        _fail(f"manifest: {what} must be a list of 3 numbers")
    return np.array([_finite_number(v, what) for v in value])


def validate_manifest(manifest: Any) -> dict:
    """Check the manifest's schema and values; return it unchanged.

    Raises
    ------
    BundleError
      With a message naming the first offending key.
    """
    if not isinstance(manifest, dict):
        _fail("manifest: must be a JSON object")
    version = manifest.get("format_version")
    if isinstance(version, bool) or version not in READABLE_FORMAT_VERSIONS:
        _fail(f"manifest: unsupported format_version {version!r} (this build reads "
              f"{', '.join(map(str, READABLE_FORMAT_VERSIONS))})")
    for key in ("name", "normalisation", "network", "detail", "lipschitz_bound"):
        if key not in manifest:
            _fail(f"manifest: missing key {key!r}")
    if not isinstance(manifest["name"], str) or not manifest["name"]:
        _fail("manifest: name must be a non-empty string")
    norm = manifest["normalisation"]
    if not isinstance(norm, dict):
        _fail("manifest: normalisation must be an object")
    _vector3(norm.get("center"), "normalisation.center")
    _finite_number(norm.get("scale"), "normalisation.scale", positive=True)
    network = manifest["network"]
    if not isinstance(network, dict):
        _fail("manifest: network must be an object")
    if network.get("input") != ONNX_INPUT or network.get("outputs") != [ONNX_VALUE, ONNX_GRADIENT]:
        _fail("manifest: network input/outputs must be 'points' -> ['value', 'gradient']")
    detail = manifest["detail"]
    if not isinstance(detail, dict):
        _fail("manifest: detail must be an object")
    if detail.get("kernel") not in KERNELS:
        _fail(f"manifest: detail.kernel must be one of {list(KERNELS)}")
    _finite_number(detail.get("sigma_normalised"), "detail.sigma_normalised", positive=True)
    count = detail.get("count")
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        _fail("manifest: detail.count must be a non-negative integer")
    if version >= 2:
        _validate_levels(detail, count)
    encoding = detail.get("encoding", ENCODING_FLOAT32)
    if encoding not in (DETAIL_ENCODINGS if version >= 3 else (ENCODING_FLOAT32,)):
        _fail(f"manifest: detail.encoding {encoding!r} is not one of {list(DETAIL_ENCODINGS)} "
              f"(format {version})")
    bound = _finite_number(manifest["lipschitz_bound"], "lipschitz_bound")
    if bound < 1.0:
        _fail("manifest: lipschitz_bound must be >= 1")
    for key, part in ((NETWORK_FILE, network), (DETAIL_FILE, detail)):
        digest = part.get("sha256")
        if not isinstance(digest, str) or len(digest) != 64:
            _fail(f"manifest: missing sha256 for {key}")
    return manifest


def _validate_levels(detail: dict, count: int) -> None:
    levels = detail.get("levels")
    if not isinstance(levels, list) or not levels:
        _fail("manifest: detail.levels must be a non-empty list")
    total = 0
    largest = 0.0
    for number, level in enumerate(levels):
        if not isinstance(level, dict):
            _fail(f"manifest: detail.levels[{number}] must be an object")
        if level.get("kernel") not in KERNELS:
            _fail(f"manifest: detail.levels[{number}].kernel must be one of {list(KERNELS)}")
        largest = max(largest, _finite_number(level.get("sigma_normalised"),
                                              f"detail.levels[{number}].sigma_normalised", positive=True))
        level_count = level.get("count")
        if isinstance(level_count, bool) or not isinstance(level_count, int) or level_count < 0:
            _fail(f"manifest: detail.levels[{number}].count must be a non-negative integer")
        total += level_count
    if total != count:
        _fail(f"manifest: detail.levels hold {total} centres, detail.count says {count}")
    if not np.isclose(largest, float(detail["sigma_normalised"]), rtol=1e-12, atol=0.0):
        _fail("manifest: detail.sigma_normalised must be the largest level's sigma")


def _validate_network(data: bytes) -> None:
    import onnx  # noqa: PLC0415 - keep import of this module cheap

    try:
        model = onnx.load_model_from_string(data)
        onnx.checker.check_model(model)
    except Exception as exc:  # onnx raises several unrelated types
        _fail(f"{NETWORK_FILE}: not a valid ONNX model ({exc.__class__.__name__})")
    inputs = [i.name for i in model.graph.input if i.name not in {t.name for t in model.graph.initializer}]
    outputs = [o.name for o in model.graph.output]
    if inputs != [ONNX_INPUT]:
        _fail(f"{NETWORK_FILE}: inputs must be ['{ONNX_INPUT}'], got {inputs}")
    if sorted(outputs) != sorted([ONNX_VALUE, ONNX_GRADIENT]):
        _fail(f"{NETWORK_FILE}: outputs must be {[ONNX_VALUE, ONNX_GRADIENT]}, got {outputs}")


def decode_centers(quantised: np.ndarray, center_range: float) -> np.ndarray:
    """(N, 3) float32 centres of their 16-bit grid indices."""
    step = 2.0 * center_range / CENTER_STEPS
    return (quantised.astype(np.float64) * step - center_range).astype(np.float32)


def quantise_centers(centers, center_range: float = CENTER_RANGE, bits: int = 16) -> np.ndarray:
    """Centres moved to the nearest point of the 16-bit grid: what a quantised bundle stores, as float32.

    With ``bits`` < 16 the nearest point of the coarser grid of every
    ``2 ** (16 - bits)``-th step, so the stored codes' low bits are zero
    (and pack into fewer bytes); the format and its decoding are the same.

    Raises ValueError for a centre outside [-center_range, center_range].
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    if centers.size and np.abs(centers).max() > center_range:
        raise ValueError(f"a centre lies beyond the quantised range +-{center_range} (normalised)")
    if not 1 <= bits <= 16:
        raise ValueError(f"bits must be in [1, 16], got {bits}")
    stride = 1 << (16 - bits)
    step = 2.0 * center_range / CENTER_STEPS
    strides = np.clip(np.rint((centers + center_range) / (step * stride)), 0, (CENTER_STEPS + 1) // stride - 1)
    return decode_centers((strides * stride).astype(np.uint16), center_range)


def _weight_scale(weights: np.ndarray) -> float:
    """The power of two that maps the largest |weight| into (WEIGHT_STEPS / 2, WEIGHT_STEPS] steps."""
    largest = float(np.abs(weights).max()) if weights.size else 0.0
    return 1.0 if largest == 0.0 else float(2.0 ** math.ceil(math.log2(largest / WEIGHT_STEPS)))


def quantise_weights(weights, counts) -> np.ndarray:
    """Weights rounded to 16-bit multiples of a power of two per level (``counts`` centres each), as float32.

    A power-of-two scale makes the decoded values exact in float32 and the
    rounding idempotent: quantising decoded weights returns them unchanged.
    """
    weights = np.asarray(weights, dtype=np.float64).ravel()
    decoded = np.empty(len(weights), dtype=np.float32)
    start = 0
    for count in counts:
        part = weights[start:start + count]
        scale = _weight_scale(part)
        decoded[start:start + count] = (np.rint(part / scale) * scale).astype(np.float32)
        start += count
    return decoded


def _load_detail(data: bytes, count: int, encoding: str = ENCODING_FLOAT32,
                 counts: list[int] | None = None, version: int = FORMAT_VERSION) -> tuple[np.ndarray, np.ndarray]:
    packed = encoding == ENCODING_QUANTISED and version >= 4
    if encoding == ENCODING_FLOAT32:
        expected = {DETAIL_CENTERS, DETAIL_WEIGHTS}
    else:
        expected = set(PACKED_ARRAYS if packed else QUANTISED_ARRAYS)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            keys = set(archive.files)
            if keys != expected:
                _fail(f"{DETAIL_FILE}: expected arrays {sorted(expected)} ({encoding}), got {sorted(keys)}")
            arrays = {key: archive[key] for key in expected}
    except BundleError:
        raise
    except Exception as exc:
        _fail(f"{DETAIL_FILE}: unreadable ({exc.__class__.__name__}: {exc})")
    if encoding == ENCODING_FLOAT32:
        centers, weights = arrays[DETAIL_CENTERS], arrays[DETAIL_WEIGHTS]
        if centers.dtype != np.float32 or weights.dtype != np.float32:
            _fail(f"{DETAIL_FILE}: centers and weights must be float32")
    else:
        if packed:
            arrays = _unpack_quantised(arrays, counts or [count])
        centers, weights = _decode_quantised(arrays, counts or [count])
    if centers.ndim != 2 or centers.shape[1] != 3:
        _fail(f"{DETAIL_FILE}: centers must have shape (N, 3), got {centers.shape}")
    if weights.shape != (centers.shape[0],):
        _fail(f"{DETAIL_FILE}: weights must have shape ({centers.shape[0]},), got {weights.shape}")
    if centers.shape[0] != count:
        _fail(f"{DETAIL_FILE}: holds {centers.shape[0]} centres, manifest says {count}")
    if not (np.isfinite(centers).all() and np.isfinite(weights).all()):
        _fail(f"{DETAIL_FILE}: centers and weights must be finite")
    return centers, weights


def _unpack_quantised(arrays: dict, counts: list[int]) -> dict:
    """Format 4's packed arrays as format 3's plain ones (``centers_q``, ``weights_q``).

    A packed field decodes to far more bytes than it stores, so the centres a manifest may claim are
    capped: decoded to float32 they take at most what a bundle may hold (``DEFAULT_MAX_BUNDLE_BYTES``).
    """
    if 16 * sum(counts) > DEFAULT_MAX_BUNDLE_BYTES:
        _fail(f"{DETAIL_FILE}: {sum(counts)} centres would decode to more than {DEFAULT_MAX_BUNDLE_BYTES} bytes")
    for key in ("centers_packed", "weights_packed"):
        if arrays[key].dtype != np.uint8 or arrays[key].ndim != 1:
            _fail(f"{DETAIL_FILE}: {key} must be a 1-d uint8 array")
    try:
        quantised, weights_q = centre_packing.unpack(arrays["centers_packed"].tobytes(),
                                                     arrays["weights_packed"].tobytes(), counts)
    except centre_packing.PackingError as exc:
        _fail(f"{DETAIL_FILE}: {exc}")
    return {"centers_q": quantised, "weights_q": weights_q, "center_range": arrays["center_range"],
            "weight_scales": arrays["weight_scales"]}


def _decode_quantised(arrays: dict, counts: list[int]) -> tuple[np.ndarray, np.ndarray]:
    quantised, weights_q = arrays["centers_q"], arrays["weights_q"]
    center_range, scales = arrays["center_range"], arrays["weight_scales"]
    if quantised.dtype != np.uint16 or quantised.ndim != 2 or quantised.shape[1:] != (3,):
        _fail(f"{DETAIL_FILE}: centers_q must be (N, 3) uint16")
    if weights_q.dtype != np.int16 or weights_q.shape != (quantised.shape[0],):
        _fail(f"{DETAIL_FILE}: weights_q must be (N,) int16")
    if center_range.shape != () or center_range.dtype != np.float64 or not (np.isfinite(center_range)
                                                                            and center_range > 0):
        _fail(f"{DETAIL_FILE}: center_range must be a positive float64 scalar")
    if scales.dtype != np.float64 or scales.shape != (len(counts),) or not (np.isfinite(scales).all()
                                                                           and (scales > 0).all()):
        _fail(f"{DETAIL_FILE}: weight_scales must be one positive float64 per level")
    if sum(counts) != quantised.shape[0]:
        _fail(f"{DETAIL_FILE}: holds {quantised.shape[0]} centres, the levels {sum(counts)}")
    weights = (weights_q.astype(np.float64) * np.repeat(scales, counts)).astype(np.float32)
    return decode_centers(quantised, float(center_range)), weights


def same_field(first: Bundle, second: Bundle) -> bool:
    """Whether two bundles hold the same detail field: the same levels, each the same (centre, weight) set.

    A level is a set (the field sums over it), and format 4 stores it in Morton order, so the order of the
    centres within a level is not compared.
    """
    if [(level.sigma, level.kernel, level.count) for level in first.levels] != \
            [(level.sigma, level.kernel, level.count) for level in second.levels]:
        return False
    start = 0
    for level in first.levels:
        rows = []
        for bundle in (first, second):
            block = np.column_stack([bundle.centers[start:start + level.count],
                                     bundle.weights[start:start + level.count]]).astype(np.float64)
            rows.append(block[np.lexsort(block.T[::-1])])
        if not np.array_equal(rows[0], rows[1]):
            return False
        start += level.count
    return True


def parse_bundle(files: dict[str, bytes], path: Path | None = None) -> Bundle:
    """Validate a bundle given as ``{file name: bytes}`` and return it.

    Raises
    ------
    BundleError
      If anything is missing, unexpected, malformed or fails its checksum.
    """
    missing = [name for name in REQUIRED_FILES if name not in files]
    if missing:
        _fail(f"bundle: missing {', '.join(missing)}")
    unexpected = sorted(set(files) - set(REQUIRED_FILES) - set(OPTIONAL_FILES))
    if unexpected:
        _fail(f"bundle: unexpected files {unexpected}")
    try:
        manifest = json.loads(files[MANIFEST_FILE].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        _fail(f"{MANIFEST_FILE}: not valid JSON ({exc})")
    validate_manifest(manifest)
    if sha256_bytes(files[NETWORK_FILE]) != manifest["network"]["sha256"]:
        _fail(f"{NETWORK_FILE}: checksum mismatch (truncated or modified)")
    if sha256_bytes(files[DETAIL_FILE]) != manifest["detail"]["sha256"]:
        _fail(f"{DETAIL_FILE}: checksum mismatch (truncated or modified)")
    _validate_network(files[NETWORK_FILE])
    detail = manifest["detail"]
    counts = [int(level["count"]) for level in detail["levels"]] if "levels" in detail else [detail["count"]]
    centers, weights = _load_detail(files[DETAIL_FILE], detail["count"], detail.get("encoding", ENCODING_FLOAT32),
                                    counts, manifest["format_version"])
    return Bundle(path=path, manifest=manifest, network=files[NETWORK_FILE], centers=centers, weights=weights)


def read_bundle(path: str | os.PathLike, *, max_bytes: int = DEFAULT_MAX_BUNDLE_BYTES) -> Bundle:
    """Read and fully validate the bundle directory at ``path``.

    Raises
    ------
    BundleError
      If the directory is missing, too large, or holds a bad bundle.
    """
    root = Path(path)
    if not root.is_dir():
        _fail(f"bundle: {root} is not a directory")
    files: dict[str, bytes] = {}
    total = 0
    for name in REQUIRED_FILES + OPTIONAL_FILES:
        part = root / name
        if part.is_file():
            total += part.stat().st_size
            if total > max_bytes:
                _fail(f"bundle: larger than {max_bytes} bytes")
            files[name] = part.read_bytes()
    return parse_bundle(files, path=root)


def encode_detail(centers: np.ndarray, weights: np.ndarray, encoding: str = ENCODING_FLOAT32,
                  counts: list[int] | None = None) -> bytes:
    """Serialize the detail field as an uncompressed .npz (no pickle) in ``encoding``, as format 4 stores it.

    ``quantised-16`` stores the arrays as they are only if they already lie
    on the grids (:func:`quantise_centers`, :func:`quantise_weights` per level
    of ``counts`` centres), so that the stored field is the one its bounds were
    computed for; otherwise ValueError.
    """
    centers = np.ascontiguousarray(centers, dtype=np.float32).reshape(-1, 3)
    weights = np.ascontiguousarray(weights, dtype=np.float32).ravel()
    buffer = io.BytesIO()
    if encoding == ENCODING_FLOAT32:
        np.savez(buffer, **{DETAIL_CENTERS: centers, DETAIL_WEIGHTS: weights})
        return buffer.getvalue()
    if encoding != ENCODING_QUANTISED:
        raise ValueError(f"unknown detail encoding {encoding!r} (one of {DETAIL_ENCODINGS})")
    counts = [len(weights)] if counts is None else [int(c) for c in counts]
    if not (np.array_equal(quantise_centers(centers), centers)
            and np.array_equal(quantise_weights(weights, counts), weights)):
        raise ValueError("centres or weights are not on the quantised grids: quantise them before the "
                         "field's bounds are computed (quantise_centers, quantise_weights)")
    step = 2.0 * CENTER_RANGE / CENTER_STEPS
    scales, start = [], 0
    for count in counts:
        scales.append(_weight_scale(weights[start:start + count].astype(np.float64)))
        start += count
    per_centre = np.repeat(np.asarray(scales), counts)
    codes, packed_weights = centre_packing.pack(
        np.rint((centers.astype(np.float64) + CENTER_RANGE) / step).astype(np.uint16),
        np.rint(weights.astype(np.float64) / per_centre).astype(np.int16), counts)
    np.savez(buffer, centers_packed=np.frombuffer(codes, dtype=np.uint8), center_range=np.float64(CENTER_RANGE),
             weights_packed=np.frombuffer(packed_weights, dtype=np.uint8),
             weight_scales=np.asarray(scales, dtype=np.float64))
    return buffer.getvalue()


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def install_directory(staged: Path, destination: Path) -> None:
    """Move the fully written directory ``staged`` to ``destination`` atomically.

    An existing ``destination`` is replaced as a whole: readers see either the
    old or the new directory, never a mix, and, where the filesystem can swap
    two directories (:mod:`.atomic_swap`: Linux), never neither. ``staged``
    must be on the same filesystem (a sibling).
    """
    destination = Path(destination)
    if destination.exists():
        retired = destination.parent / f".{destination.name}.old-{uuid.uuid4().hex[:8]}"
        if exchange(staged, destination):
            # ``staged`` holds the old bundle now: named as a retired one, so a crash here leaves what recovery removes
            os.rename(staged, retired)
            shutil.rmtree(retired, ignore_errors=True)
            return
        os.rename(destination, retired)
        try:
            os.rename(staged, destination)
        except OSError:
            os.rename(retired, destination)
            raise
        shutil.rmtree(retired, ignore_errors=True)
    else:
        os.rename(staged, destination)


# A staging directory older than this is a write that was killed (a live one is seconds old).
STALE_STAGING_S = 3600.0
_STAGED = re.compile(r"^\.(?P<name>.+)\.tmp-[0-9a-f]{8}$")
_RETIRED = re.compile(r"^\.(?P<name>.+)\.old-[0-9a-f]{8}$")


def recover_installs(root: str | os.PathLike, *, stale_after_s: float = STALE_STAGING_S) -> dict[str, list[str]]:
    """Undo what a process killed inside :func:`install_directory` or before it left in ``root``.

    - ``.NAME.old-*`` with no ``NAME`` beside it: the process died between
      moving the old bundle aside and moving the new one in; the old one is
      moved back, so the directory holds the old bundle, never none.
    - ``.NAME.old-*`` beside a ``NAME``: the install finished but its
      clean-up did not; removed.
    - ``.NAME.tmp-*`` older than ``stale_after_s``: an interrupted write
      (nothing was installed from it); removed. Younger ones may be another
      process's write in progress and are kept.

    Returns
    -------
    actions : dict
      ``{"restored": [...], "removed": [...]}``, directory names.
    """
    root = Path(root)
    actions: dict[str, list[str]] = {"restored": [], "removed": []}
    if not root.is_dir():
        return actions
    now = time.time()
    for entry in sorted(root.iterdir()):
        retired, staged = _RETIRED.match(entry.name), _STAGED.match(entry.name)
        try:
            if retired and entry.is_dir():
                target = root / retired["name"]
                if not target.exists():
                    os.rename(entry, target)
                    actions["restored"].append(target.name)
                else:
                    shutil.rmtree(entry, ignore_errors=True)
                    actions["removed"].append(entry.name)
            elif staged and entry.is_dir() and now - entry.stat().st_mtime > stale_after_s:
                shutil.rmtree(entry, ignore_errors=True)
                actions["removed"].append(entry.name)
        except OSError:
            continue  # another process got there first
    return actions


def staging_directory(destination: Path) -> Path:
    """A fresh hidden sibling of ``destination`` to write into before installing."""
    destination = Path(destination)
    destination.parent.mkdir(parents=True, exist_ok=True)
    staged = destination.parent / f".{destination.name}.tmp-{uuid.uuid4().hex[:8]}"
    staged.mkdir()
    return staged


def write_bundle(
    destination: str | os.PathLike,
    manifest: dict,
    network: bytes,
    centers: np.ndarray,
    weights: np.ndarray,
    extra_files: dict[str, bytes] | None = None,
    encoding: str = ENCODING_FLOAT32,
) -> Bundle:
    """Write a bundle atomically and return it as read back.

    Fills in the checksums and the centre count (:func:`bundle_files`),
    validates the result with the same checks as :func:`read_bundle`, then
    writes into a hidden sibling directory and renames it into place.

    Parameters
    ----------
    destination : path
      Bundle directory to create or replace.
    manifest, network, centers, weights, extra_files, encoding
      As :func:`bundle_files`.
    """
    return write_bundle_files(destination, bundle_files(manifest, network, centers, weights, extra_files, encoding))


def bundle_files(
    manifest: dict,
    network: bytes,
    centers: np.ndarray,
    weights: np.ndarray,
    extra_files: dict[str, bytes] | None = None,
    encoding: str = ENCODING_FLOAT32,
) -> dict[str, bytes]:
    """A bundle's files in today's format, ``{file name: bytes}``, not validated (:func:`parse_bundle` does that).

    Parameters
    ----------
    manifest : dict
      Manifest without checksums (they are computed here).
    network : bytes
      Serialized ONNX model.
    centers : (N, 3) float
      RBF centres, normalised coordinates, level after level in the order of
      ``manifest["detail"]["levels"]`` (absent: one level with the manifest's
      sigma and kernel, recorded as such).
    weights : (N,) float
      RBF weights.
    extra_files : dict, optional
      Optional files by name (only ``preview.png``).
    encoding : str
      ``float32`` or ``quantised-16`` (the arrays must then already be on its
      grids: :func:`quantise_centers`, :func:`quantise_weights`).
    """
    manifest = json.loads(json.dumps(manifest))
    levels = manifest["detail"].get("levels")
    # malformed levels are refused by the validation below, not here
    well_formed = isinstance(levels, list) and levels and all(
        isinstance(level, dict) and isinstance(level.get("count"), int) for level in levels)
    detail = encode_detail(centers, weights, encoding, [level["count"] for level in levels] if well_formed else None)
    manifest["format_version"] = FORMAT_VERSION
    manifest["network"]["sha256"] = sha256_bytes(network)
    manifest["network"]["file"] = NETWORK_FILE
    manifest["network"]["bytes"] = len(network)
    manifest["detail"]["sha256"] = sha256_bytes(detail)
    manifest["detail"]["file"] = DETAIL_FILE
    manifest["detail"]["bytes"] = len(detail)
    manifest["detail"]["encoding"] = encoding
    manifest["detail"]["count"] = int(np.asarray(weights).shape[0])
    if "levels" not in manifest["detail"]:
        # one level: the whole field shares the manifest's sigma and kernel
        manifest["detail"]["levels"] = [{"sigma_normalised": manifest["detail"]["sigma_normalised"],
                                         "kernel": manifest["detail"]["kernel"],
                                         "count": manifest["detail"]["count"]}]
    return {
        MANIFEST_FILE: json.dumps(manifest, indent=2, sort_keys=False, allow_nan=False).encode("utf-8"),
        NETWORK_FILE: network,
        DETAIL_FILE: detail,
        **(extra_files or {}),
    }


def bundle_to_zip(path: str | os.PathLike) -> bytes:
    """Pack a bundle directory into zip bytes (files at the archive's root)."""
    root = Path(path)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name in REQUIRED_FILES + OPTIONAL_FILES:
            if (root / name).is_file():
                archive.write(root / name, arcname=name)
    return buffer.getvalue()


def bundle_from_zip(data: bytes, *, max_bytes: int = DEFAULT_MAX_BUNDLE_BYTES) -> dict[str, bytes]:
    """Unpack and validate zip bytes into ``{file name: bytes}``.

    Accepts the bundle files at the archive's root or inside one top-level
    folder. Refuses path traversal, links, unknown members, archives whose
    uncompressed size exceeds ``max_bytes`` (zip bombs) and anything
    :func:`parse_bundle` refuses.

    Raises
    ------
    BundleError
    """
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        _fail(f"bundle: not a zip archive ({exc})")
    with archive:
        members = [m for m in archive.infolist() if not m.is_dir()]
        if len(members) > len(REQUIRED_FILES) + len(OPTIONAL_FILES):
            _fail("bundle: too many files in archive")
        declared = sum(m.file_size for m in members)
        if declared > max_bytes:
            _fail(f"bundle: uncompressed size {declared} exceeds {max_bytes} bytes")
        prefixes = {m.filename.rsplit("/", 1)[0] if "/" in m.filename else "" for m in members}
        if len(prefixes) > 1 or any("/" in p for p in prefixes):
            _fail("bundle: archive must hold the bundle files at its root or in one folder")
        files: dict[str, bytes] = {}
        for member in members:
            name = member.filename.rsplit("/", 1)[-1]
            if member.filename.startswith("/") or "\\" in member.filename or ".." in member.filename.split("/"):
                _fail(f"bundle: unsafe path {member.filename!r}")
            if (member.external_attr >> 16) & 0o170000 == 0o120000:
                _fail(f"bundle: {member.filename!r} is a link")
            if name not in REQUIRED_FILES + OPTIONAL_FILES:
                _fail(f"bundle: unexpected file {member.filename!r}")
            with archive.open(member) as handle:
                content = handle.read(member.file_size + 1)
            if len(content) != member.file_size:
                _fail(f"bundle: {member.filename!r} does not match its declared size")
            files[name] = content
    parse_bundle(files)
    return files


def write_bundle_files(destination: str | os.PathLike, files: dict[str, bytes]) -> Bundle:
    """Validate ``{file name: bytes}`` (e.g. from :func:`bundle_from_zip`) and install it atomically."""
    bundle = parse_bundle(files)
    destination = Path(destination)
    with storage_guard(f"the bundle {destination.name!r}"):
        staged = staging_directory(destination)
        try:
            for name, data in files.items():
                _write_file(staged / name, data)
            install_directory(staged, destination)
        except BaseException:
            shutil.rmtree(staged, ignore_errors=True)
            raise
    return Bundle(path=destination, manifest=bundle.manifest, network=bundle.network,
                  centers=bundle.centers, weights=bundle.weights)
