"""Issue 16, the readers' fuzz target, bounded for CI: hypothesis mutates valid files of every
format (byte flips, truncation, inserted bytes, patched header numbers) and every read either
returns a cloud or raises a one-line CloudReadError naming the file -- never another exception,
a crash, a hang or a large allocation. A fixed small number of examples per format and a
per-example deadline keep it to a few seconds; run longer locally with
``FRUITCLUSTER_FUZZ_EXAMPLES=5000``.
"""

from __future__ import annotations

import os
import re
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fruitcluster import io as fio

EXAMPLES = int(os.environ.get("FRUITCLUSTER_FUZZ_EXAMPLES", "40"))
SETTINGS = settings(max_examples=EXAMPLES, deadline=2000, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

_BASE: dict = {}


def _base_files() -> dict:
    if _BASE:
        return _BASE
    rng = np.random.default_rng(0)
    xyz = rng.random((40, 3))
    rgb = rng.integers(0, 256, (40, 3), dtype=np.uint8)
    d = Path(tempfile.mkdtemp(prefix="fc-fuzz-"))
    writers = {
        "bin.ply": lambda p: fio.write_ply(p, xyz, rgb),
        "ascii.ply": lambda p: fio.write_ply(p, xyz, rgb, binary=False),
        "bin.pcd": lambda p: fio.write_pcd(p, xyz, rgb),
        "ascii.pcd": lambda p: fio.write_pcd(p, xyz, rgb, data="ascii"),
        "lzf.pcd": lambda p: fio.write_pcd(p, xyz, rgb, data="binary_compressed"),
        "a.npz": lambda p: fio.write_npz(p, xyz, rgb),
        "a.xyz": lambda p: fio.write_xyz(p, xyz, rgb),
    }
    try:
        import laspy  # noqa: F401

        writers["a.las"] = lambda p: fio.write_las(p, xyz, rgb)
        writers["a.laz"] = lambda p: fio.write_las(p, xyz, rgb)
    except ImportError:
        pass
    for name, write in writers.items():
        write(d / name)
        _BASE[name] = (d / name).read_bytes()
    return _BASE


NAMES = ["bin.ply", "ascii.ply", "bin.pcd", "ascii.pcd", "lzf.pcd", "a.npz", "a.xyz", "a.las",
         "a.laz"]


@st.composite
def mutated(draw, name: str):
    raw = bytearray(_base_files()[name])
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "truncate", "insert", "number", "zero"]))
        if not raw:
            break
        pos = draw(st.integers(0, len(raw) - 1))
        if kind == "flip":
            raw[pos] = draw(st.integers(0, 255))
        elif kind == "truncate":
            del raw[pos:]
        elif kind == "insert":
            raw[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif kind == "zero":
            raw[pos:pos + 8] = bytes(min(8, len(raw) - pos))
        else:  # replace a decimal number in the header by a huge or negative one
            text = bytes(raw[:512])
            nums = [m.span() for m in re.finditer(rb"\d+", text)]
            if nums:
                a, b = draw(st.sampled_from(nums))
                big = draw(st.sampled_from([b"0", b"-1", b"4294967295", b"1000000000000",
                                            b"18446744073709551617"]))
                raw[a:b] = big
    return bytes(raw)


def _check(name: str, data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_bytes(data)
        tracemalloc.start()
        try:
            cloud = fio.read_cloud(path)
        except fio.CloudReadError as exc:
            msg = str(exc)
            assert "\n" not in msg and str(path) in msg, msg
        else:
            assert cloud.xyz.ndim == 2 and cloud.xyz.shape[1] == 3
            assert cloud.xyz.dtype == np.float64
            if cloud.rgb is not None:
                assert cloud.rgb.shape == cloud.xyz.shape and cloud.rgb.dtype == np.uint8
        finally:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        assert peak < 64 << 20, f"{peak / 2**20:.0f} MB allocated for a {len(data)}-byte file"


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", NAMES)
def test_fuzz_reader(name):
    if name not in _base_files():
        pytest.skip("laspy is not installed")

    @SETTINGS
    @given(mutated(name))
    def run(data: bytes) -> None:
        _check(name, data)

    run()
