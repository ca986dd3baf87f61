"""Lossless packing of the quantised detail field: 4.3-4.6 bytes a centre instead of 8.

A ``quantised-16`` detail field is a set of centres on a 16-bit grid with
16-bit weights (:mod:`.bundle`); stored as plain arrays that is 8 bytes a
centre, and general-purpose compression barely shrinks it (lzma: 10%), since
the centres come in no useful order. The centres of a level form a set (the
field is a sum over them), so they may be stored in any order; in Morton
order (bits of the three coordinates interleaved) consecutive centres are
neighbours on the surface and their 48-bit codes differ by about 2^20, so
the differences' byte planes, then lzma, take 2.8-3.0 bytes a centre and the
weights (permuted alike, byte planes) 1.3-1.6 (the shared `default` bundles,
bench/results/fit.md, session 26). Decoding is exact (the same grid values,
so the same field) and takes tens of milliseconds for 300k centres.

Layout: per level, the centres sorted by their Morton codes; the first code
of a level stored whole, each next one as its difference to the one before.
``codes``: the codes' 6 low bytes as 6 planes (all first bytes, then all
second bytes, ...), xz-compressed; ``weights``: the int16 weights in the same
order, as 2 byte planes, xz-compressed. Decoding checks every length, the
codes' range and order, and bounds the decompressed size, so a truncated or
altered blob fails with :class:`PackingError` rather than decoding to
another field or exhausting memory.
"""

from __future__ import annotations

import lzma

import numpy as np

CODE_BYTES = 6  # a Morton code of three 16-bit coordinates has 48 bits
WEIGHT_BYTES = 2
LZMA_PRESET = 9 | lzma.PRESET_EXTREME  # once per fit: the smallest output is worth a second of writing


class PackingError(ValueError):
    """A packed detail field that does not decode to what it claims."""


def _spread(values: np.ndarray) -> np.ndarray:
    """Bit i of each (16-bit) value moved to bit 3i (uint64): the usual magic-number sequence."""
    x = values.astype(np.uint64) & np.uint64(0xFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x001F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x001F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


def _gather(codes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_spread`: bits 0, 3, 6, ... packed into 16 bits (uint16)."""
    x = codes & np.uint64(0x1249249249249249)
    x = (x ^ (x >> np.uint64(2))) & np.uint64(0x10C30C30C30C30C3)
    x = (x ^ (x >> np.uint64(4))) & np.uint64(0x100F00F00F00F00F)
    x = (x ^ (x >> np.uint64(8))) & np.uint64(0x001F0000FF0000FF)
    x = (x ^ (x >> np.uint64(16))) & np.uint64(0x001F00000000FFFF)
    x = (x ^ (x >> np.uint64(32))) & np.uint64(0xFFFF)
    return x.astype(np.uint16)


def morton_codes(quantised: np.ndarray) -> np.ndarray:
    """(N,) uint64 Morton codes of (N, 3) uint16 grid coordinates (x in bit 0, y in bit 1, z in bit 2)."""
    return _spread(quantised[:, 0]) | (_spread(quantised[:, 1]) << np.uint64(1)) | (_spread(quantised[:, 2])
                                                                                   << np.uint64(2))


def _planes(values: np.ndarray, width: int) -> bytes:
    """Little-endian bytes of each value, regrouped plane by plane (all first bytes first)."""
    return np.ascontiguousarray(values.view(np.uint8).reshape(len(values), -1)[:, :width].T).tobytes()


def _unplanes(data: bytes, count: int, width: int, dtype) -> np.ndarray:
    planes = np.frombuffer(data, dtype=np.uint8).reshape(width, count)
    full = np.zeros((count, np.dtype(dtype).itemsize), dtype=np.uint8)
    full[:, :width] = planes.T
    return full.view(dtype).ravel()


def pack(quantised: np.ndarray, weights: np.ndarray, counts) -> tuple[bytes, bytes]:
    """Pack a quantised detail field.

    Parameters
    ----------
    quantised : (N, 3) uint16
      Grid coordinates of the centres, level after level.
    weights : (N,) int16
      Their quantised weights.
    counts : sequence of int
      Centres per level (summing to N).

    Returns
    -------
    codes, weights : bytes
      The two xz blobs of the module docstring.
    """
    quantised = np.asarray(quantised)
    weights = np.asarray(weights)
    if quantised.dtype != np.uint16 or quantised.ndim != 2 or quantised.shape[1] != 3:
        raise ValueError("quantised centres must be (N, 3) uint16")
    if weights.dtype != np.int16 or weights.shape != (len(quantised),):
        raise ValueError("quantised weights must be (N,) int16")
    if sum(counts) != len(quantised):
        raise ValueError(f"the levels hold {sum(counts)} centres, not {len(quantised)}")
    differences = np.empty(len(quantised), dtype=np.uint64)
    ordered_weights = np.empty(len(quantised), dtype=np.int16)
    start = 0
    for count in counts:
        codes = morton_codes(quantised[start:start + count])
        order = np.argsort(codes, kind="stable")
        codes = codes[order]
        differences[start:start + count] = np.diff(codes, prepend=np.uint64(0))
        ordered_weights[start:start + count] = weights[start:start + count][order]
        start += count
    return (lzma.compress(_planes(differences, CODE_BYTES), preset=LZMA_PRESET),
            lzma.compress(_planes(ordered_weights, WEIGHT_BYTES), preset=LZMA_PRESET))


def _decompress(blob: bytes, size: int, what: str) -> bytes:
    decompressor = lzma.LZMADecompressor(format=lzma.FORMAT_XZ)
    try:
        data = decompressor.decompress(blob, max_length=size + 1)
    except lzma.LZMAError as exc:
        raise PackingError(f"{what}: not a valid xz stream ({exc})") from exc
    if len(data) != size or not decompressor.eof or decompressor.unused_data:
        raise PackingError(f"{what}: decodes to {'more' if len(data) > size else 'less'} than the "
                           f"{size} bytes its centres need (truncated or altered)")
    return data


def unpack(codes_blob: bytes, weights_blob: bytes, counts) -> tuple[np.ndarray, np.ndarray]:
    """The quantised centres and weights of :func:`pack`'s blobs (centres of a level in Morton order).

    Returns
    -------
    quantised : (N, 3) uint16
    weights : (N,) int16

    Raises
    ------
    PackingError
      If a blob is not what ``counts`` centres pack to.
    """
    total = int(sum(counts))
    differences = _unplanes(_decompress(codes_blob, total * CODE_BYTES, "centre codes"), total, CODE_BYTES,
                            np.uint64)
    weights = _unplanes(_decompress(weights_blob, total * WEIGHT_BYTES, "weights"), total, WEIGHT_BYTES, np.int16)
    codes = np.empty(total, dtype=np.uint64)
    start = 0
    for count in counts:
        # each level's codes are sorted: every sum below 2^48, so no sum can wrap around
        level = np.cumsum(differences[start:start + count], dtype=np.uint64)
        if count and level[-1] >= np.uint64(1 << 48):
            raise PackingError("centre codes: beyond the 16-bit grid (altered)")
        codes[start:start + count] = level
        start += count
    quantised = np.column_stack([_gather(codes), _gather(codes >> np.uint64(1)), _gather(codes >> np.uint64(2))])
    return quantised, weights
