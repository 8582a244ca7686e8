"""Issue 16 finding 4 (and issue 15's PCD writer): the native LZF codec. Round trips, a stream
made by hand, and hostile input: a declared size the input cannot hold is refused before
anything is allocated, corrupt streams are a ValueError, never a crash."""

from __future__ import annotations

import numpy as np
import pytest

from fruitcluster import _native


@pytest.mark.parametrize("data", [
    b"", b"a", b"ab", b"abc" * 1000, bytes(100_000),
    np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes(),
    (np.arange(30_000, dtype=np.float32) * 1e-3).tobytes(),
])
def test_round_trip(data):
    comp = _native.lzf_compress(data)
    assert len(comp) <= len(data) + len(data) // 32 + 1
    assert _native.lzf_decompress(comp, len(data)) == data


def test_reads_a_stream_made_by_hand():
    # literal "abc", then a back reference of length 3 + 2 at distance 3
    stream = bytes([2]) + b"abc" + bytes([(3 << 5), 2])
    assert _native.lzf_decompress(stream, 8) == b"abcabcab"


def test_compresses_repetitive_data():
    data = bytes(1 << 20)
    assert len(_native.lzf_compress(data)) * 50 < len(data)


def test_declared_size_beyond_the_input_refused_before_allocating():
    with pytest.raises(ValueError, match="expected"):
        _native.lzf_decompress(b"\x00\x01", 1 << 50)


@pytest.mark.parametrize("stream,expected", [
    (b"\x05\x01\x02", 6), (b"\x03\x01\x02\x03\x04", 2), (b"\x00\x01\x20\x05", 4),
    (b"\x00\x01\xe0", 12), (b"\x01\x01\x02", 5),
])
def test_corrupt_streams_are_value_errors(stream, expected):
    with pytest.raises(ValueError, match="LZF"):
        _native.lzf_decompress(stream, expected)


def test_random_streams_never_crash():
    rng = np.random.default_rng(1)
    for _ in range(3000):
        stream = rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8).tobytes()
        expected = int(rng.integers(0, 300))
        try:
            out = _native.lzf_decompress(stream, expected)
        except ValueError:
            continue
        assert len(out) == expected
