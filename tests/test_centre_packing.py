"""Lossless packing of quantised centres and weights: exact round trips and refusal of bad blobs."""

from __future__ import annotations

import lzma

import numpy as np
import pytest

from lipsdf.service.core.centre_packing import CODE_BYTES, PackingError, morton_codes, pack, unpack


def interleaved(quantised: np.ndarray) -> np.ndarray:
    """Morton codes bit by bit: bit b of axis a goes to bit 3 b + a."""
    codes = np.zeros(len(quantised), dtype=np.uint64)
    for bit in range(16):
        for axis in range(3):
            codes |= ((quantised[:, axis].astype(np.uint64) >> np.uint64(bit)) & np.uint64(1)) << np.uint64(
                3 * bit + axis)
    return codes


def as_sets(quantised, weights, counts):
    rows, start = [], 0
    for count in counts:
        block = np.column_stack([quantised[start:start + count].astype(np.int64), weights[start:start + count]])
        rows.append(block[np.lexsort(block.T[::-1])])
        start += count
    return rows


def test_morton_codes_interleave_the_bits_of_the_three_coordinates():
    rng = np.random.default_rng(0)
    quantised = np.vstack([rng.integers(0, 65536, size=(5000, 3)), [[0, 0, 0], [65535, 65535, 65535]]])
    quantised = quantised.astype(np.uint16)
    np.testing.assert_array_equal(morton_codes(quantised), interleaved(quantised))
    assert morton_codes(quantised[-1:])[0] == np.uint64((1 << 48) - 1)


def test_each_level_round_trips_as_a_set_in_morton_order():
    rng = np.random.default_rng(1)
    counts = [300, 0, 2000, 1]
    quantised = rng.integers(0, 65536, size=(sum(counts), 3)).astype(np.uint16)
    quantised[10] = quantised[11]  # a repeated centre survives
    weights = rng.integers(-32767, 32768, size=sum(counts)).astype(np.int16)
    decoded, decoded_weights = unpack(*pack(quantised, weights, counts), counts)
    assert decoded.dtype == np.uint16 and decoded_weights.dtype == np.int16
    for got, expected in zip(as_sets(decoded, decoded_weights, counts), as_sets(quantised, weights, counts)):
        np.testing.assert_array_equal(got, expected)
    start = 0
    for count in counts:
        codes = morton_codes(decoded[start:start + count])
        assert np.all(codes[1:] >= codes[:-1])
        start += count


def test_centres_on_a_surface_pack_to_under_5_bytes_each():
    rng = np.random.default_rng(2)
    directions = rng.normal(size=(100_000, 3))
    on_sphere = 0.9 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    quantised = np.rint((on_sphere + 2.0) / (4.0 / 65535)).astype(np.uint16)
    weights = np.rint(rng.normal(scale=2000, size=len(quantised))).astype(np.int16)
    codes, packed_weights = pack(quantised, weights, [len(quantised)])
    assert (len(codes) + len(packed_weights)) / len(quantised) < 5.0


def test_blobs_that_do_not_decode_to_the_claimed_centres_are_refused():
    rng = np.random.default_rng(3)
    quantised = rng.integers(0, 65536, size=(500, 3)).astype(np.uint16)
    weights = rng.integers(-100, 100, size=500).astype(np.int16)
    codes, packed_weights = pack(quantised, weights, [500])
    with pytest.raises(PackingError, match="less"):
        unpack(codes, packed_weights, [600])
    with pytest.raises(PackingError, match="more"):
        unpack(codes, packed_weights, [400])
    with pytest.raises(PackingError, match="truncated"):
        unpack(codes[:-10], packed_weights, [500])
    with pytest.raises(PackingError, match="xz"):
        unpack(bytes(len(codes)), packed_weights, [500])
    # a stream far larger than its centres need is refused without being inflated whole
    with pytest.raises(PackingError, match="more"):
        unpack(lzma.compress(bytes(500 * CODE_BYTES * 1000)), packed_weights, [500])
    # differences whose sum leaves the 16-bit grid
    too_far = np.full(500, (1 << 47) // 100, dtype=np.uint64)
    planes = too_far.view(np.uint8).reshape(500, 8)[:, :CODE_BYTES].T.tobytes()
    with pytest.raises(PackingError, match="grid"):
        unpack(lzma.compress(planes), packed_weights, [500])


def test_pack_refuses_arrays_of_the_wrong_kind():
    with pytest.raises(ValueError, match="uint16"):
        pack(np.zeros((3, 3), np.float32), np.zeros(3, np.int16), [3])
    with pytest.raises(ValueError, match="int16"):
        pack(np.zeros((3, 3), np.uint16), np.zeros(3, np.float32), [3])
    with pytest.raises(ValueError, match="levels hold"):
        pack(np.zeros((3, 3), np.uint16), np.zeros(3, np.int16), [2])
