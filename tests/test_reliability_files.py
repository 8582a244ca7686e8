"""Issue 16, hostile files (findings 2, 3, 4 and the file half of 9): every size a file declares
is checked against the file's length before anything is allocated or looped, unused PLY
elements are skipped at I/O speed, and PCD ``binary_compressed`` is decoded by the native LZF.

Each reader runs in a fresh interpreter under an address-space limit, so a reader that trusts a
header fails (or is killed) instead of taking the machine's memory; the test asserts a one-line
CloudReadError naming the claim, and a peak resident memory far below what the claim costs.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from reliability_tools import (ascii_ply_claiming, las14_with_evlrs, las_with_vlr_count,
                               npz_bomb, pcd_claiming, ply_with_empty_faces, python)

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_AS and ru_maxrss are Linux")

READ = """
import sys, fruitcluster.io as fio
try:
    cloud = fio.{reader}({path!r})
    print("READ", len(cloud))
except fio.CloudReadError as exc:
    print("ERROR", str(exc))
"""

LIMIT = 1 << 30  # 1 GiB of address space: any claim-sized allocation fails


def _read(reader: str, path, timeout: float = 60.0):
    r = python(READ.format(reader=reader, path=str(path)), timeout=timeout, limit_as=LIMIT)
    print(f"\n{reader}({path.name}): {r.line()}: {r.out.strip()[:200]} {r.err.strip()[-300:]}")
    return r


def _refused(r, *words: str) -> str:
    assert not r.killed, "the reader was still running at the bound"
    assert r.status == 0, f"the reader crashed: {r.err[-2000:]}"
    line = r.out.strip()
    assert line.startswith("ERROR"), f"not refused: {line}"
    assert "\n" not in line and len(line) < 400, line
    assert "memory" not in line, f"refused only after running out of memory: {line}"
    for w in words:
        assert w in line, f"{w!r} not in {line!r}"
    assert r.peak_mb < 300, f"peak RSS {r.peak_mb:.0f} MB before the refusal"
    return line


@pytest.mark.timeout(120)
def test_las_vlr_count_checked_against_the_file(tmp_path):
    """Finding 2: a 747-byte LAS claiming 2^32-1 VLRs ran 74 s to 1.8 GB."""
    pytest.importorskip("laspy")
    path = las_with_vlr_count(tmp_path / "vlr.las")
    assert path.stat().st_size < 2000
    _refused(_read("read_las", path), "VLR")


@pytest.mark.timeout(120)
def test_las14_evlr_count_and_offset_checked(tmp_path):
    pytest.importorskip("laspy")
    _refused(_read("read_las", las14_with_evlrs(tmp_path / "evlr.las")), "EVLR")
    far = las14_with_evlrs(tmp_path / "evlr_far.las", count=1, start=10**15)
    _refused(_read("read_las", far), "EVLR")


@pytest.mark.timeout(120)
def test_las_offset_to_points_past_the_end(tmp_path):
    pytest.importorskip("laspy")
    import struct

    path = las_with_vlr_count(tmp_path / "off.las", count=0)
    raw = bytearray(path.read_bytes())
    raw[96:100] = struct.pack("<I", 2**32 - 1)
    path.write_bytes(bytes(raw))
    _refused(_read("read_las", path))


@pytest.mark.timeout(120)
def test_pcd_compressed_size_checked_before_allocating(tmp_path):
    """Finding 3: a 167-byte PCD claiming 4 GiB uncompressed took 4.2 GB and 8 s."""
    path = pcd_claiming(tmp_path / "claim.pcd")
    assert path.stat().st_size < 300
    _refused(_read("read_pcd", path), "bytes")


def test_pcd_compressed_round_trip_through_native_lzf(tmp_path):
    """Finding 4: the pure-Python LZF decoder took 11.8 s for a 1 MB compressed PCD. The
    reader now decodes with the native codec, and the writer compresses with it."""
    from fruitcluster import _native
    from fruitcluster.io import read_pcd, write_pcd

    rng = np.random.default_rng(3)
    n = 400_000
    # a scanner's grid: many repeated coordinate values, so LZF has matches to find
    xyz = (rng.integers(0, 300, (n, 3)) * 1e-3).astype(np.float32)
    rgb = rng.integers(0, 4, (n, 3), dtype=np.uint8) * 60
    path = tmp_path / "scan.pcd"
    write_pcd(path, xyz, rgb, data="binary_compressed")
    size = path.stat().st_size
    assert size < 0.8 * n * 16, f"binary_compressed is not compressed: {size} bytes"
    cloud = read_pcd(path)
    assert np.array_equal(cloud.xyz, xyz.astype(np.float64))
    assert np.array_equal(cloud.rgb, rgb)
    raw = xyz.tobytes()
    assert _native.lzf_decompress(_native.lzf_compress(raw), len(raw)) == raw


@pytest.mark.timeout(120)
def test_pcd_lzf_corrupt_streams_refused(tmp_path):
    from fruitcluster.io import CloudReadError, read_pcd, write_pcd

    xyz = np.random.default_rng(4).random((1000, 3))
    path = tmp_path / "ok.pcd"
    write_pcd(path, xyz, data="binary_compressed")
    raw = path.read_bytes()
    start = raw.index(b"DATA binary_compressed\n") + len("DATA binary_compressed\n")
    for pos in (start + 8, start + 9, start + 40, len(raw) - 1):
        bad = bytearray(raw)
        bad[pos] = 0xFF
        p = tmp_path / f"bad{pos}.pcd"
        p.write_bytes(bytes(bad))
        try:
            cloud = read_pcd(p)
        except CloudReadError as exc:
            assert "\n" not in str(exc) and str(p) in str(exc)
        else:
            assert cloud.xyz.shape == (1000, 3)


@pytest.mark.timeout(120)
def test_ply_unused_faces_skipped(tmp_path):
    """Finding 9 (PLY): 5M empty face lists cost 24 s and 700 MB though faces are unused."""
    path = ply_with_empty_faces(tmp_path / "faces.ply")
    r = _read("read_ply", path)
    assert r.status == 0 and r.out.strip() == "READ 1000", (r.out, r.err[-2000:])
    assert r.peak_mb < 200, f"peak RSS {r.peak_mb:.0f} MB for 1000 vertices"


@pytest.mark.timeout(120)
def test_ply_faces_before_vertices_read_right(tmp_path):
    from fruitcluster.io import read_ply

    path = ply_with_empty_faces(tmp_path / "first.ply", n_vertices=50, n_faces=2000,
                                faces_first=True)
    cloud = read_ply(path)
    assert cloud.xyz.shape == (50, 3) and np.all(cloud.rgb[:, 0] == 200)


@pytest.mark.timeout(120)
def test_load_scene_uses_the_checked_reader(tmp_path):
    """Finding 9 (scenes): load_scene bypassed the checked reader (a 1e12-vertex ASCII header
    asked for 24.6 TiB)."""
    path = ascii_ply_claiming(tmp_path / "scene.ply")
    (tmp_path / "scene.gt.json").write_text("{}")
    code = f"""
import fruitcluster.io as fio
from fruitcluster.scenes import load_scene
try:
    load_scene({str(path)!r})
    print("READ")
except (fio.CloudReadError, ValueError) as exc:
    print("ERROR", str(exc))
"""
    r = python(code, timeout=60, limit_as=LIMIT)
    print(f"\nload_scene: {r.line()}: {r.out.strip()[:200]}")
    _refused(r, "1000000000000")


@pytest.mark.timeout(120)
def test_npz_bomb_refused_before_inflating(tmp_path):
    """Finding 9 (NPZ): a 4.2 MB NPZ inflated to 4.2 GB (ratio check 1100:1). Here a 120 KB
    member of zeros that inflates to 120 MB: refused before it is inflated."""
    path = npz_bomb(tmp_path / "bomb.npz", n=5_000_000)
    assert path.stat().st_size < 1_000_000
    _refused(_read("read_npz", path), "xyz")


def test_npz_ordinary_compressed_scan_still_reads(tmp_path):
    from fruitcluster.io import read_npz, write_npz

    rng = np.random.default_rng(5)
    xyz = rng.random((20000, 3))
    rgb = np.full((20000, 3), 255, np.uint8)  # constant colour compresses ~1000:1
    path = tmp_path / "ok.npz"
    write_npz(path, xyz, rgb, fields={"intensity": np.zeros(20000, np.uint16)})
    cloud = read_npz(path)
    assert np.array_equal(cloud.xyz, xyz) and np.array_equal(cloud.rgb, rgb)
