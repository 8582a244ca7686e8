"""Round trips for every point-cloud format and refusal of malformed files (fruitcluster.io)."""

from __future__ import annotations

import io as pyio
import struct
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from fruitcluster import io as fio
from fruitcluster.io import CloudReadError, PointCloud


def _cloud(n: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0.0, 0.3, size=(n, 3)) + np.array([1.0, -2.0, 0.5])
    rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    return xyz, rgb


# ---------------------------------------------------------------- round trips

EXACT = [("ply", True), ("ply", False), ("pcd", True), ("pcd", False), ("npz", True),
         ("xyz", True), ("xyzrgb", True), ("csv", True), ("txt", True)]


@pytest.mark.parametrize("ext,binary", EXACT)
def test_round_trip_exact(tmp_path: Path, ext: str, binary: bool) -> None:
    xyz, rgb = _cloud()
    path = tmp_path / f"scene.{ext}"
    if ext == "pcd":  # PCD stores float32 by default (what PCL reads): float64 on request
        fio.write_pcd(path, xyz, rgb, data="binary" if binary else "ascii", dtype=np.float64)
    else:
        fio.write_cloud(path, xyz, rgb, binary=binary)
    cloud = fio.read_cloud(path)
    assert isinstance(cloud, PointCloud)
    assert cloud.xyz.dtype == np.float64 and cloud.xyz.shape == (200, 3)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    assert cloud.rgb is not None and cloud.rgb.dtype == np.uint8
    np.testing.assert_array_equal(cloud.rgb, rgb)
    assert len(cloud) == 200
    assert cloud.path == str(path)


@pytest.mark.parametrize("ext", ["ply", "pcd", "npz", "xyz"])
def test_round_trip_without_colour(tmp_path: Path, ext: str) -> None:
    xyz, _ = _cloud(30)
    path = tmp_path / f"plain.{ext}"
    fio.write_cloud(path, xyz)
    cloud = fio.read_cloud(path)
    # PCD holds float32 by default (PCL's point types): exact to float32
    np.testing.assert_array_equal(cloud.xyz, xyz.astype(np.float32) if ext == "pcd" else xyz)
    assert cloud.rgb is None
    with pytest.raises(CloudReadError, match="no colour"):
        cloud.require_rgb()


@pytest.mark.parametrize("ext", ["ply", "pcd"])
def test_float32_is_kept_exactly(tmp_path: Path, ext: str) -> None:
    xyz, rgb = _cloud(40)
    xyz32 = xyz.astype(np.float32)
    path = tmp_path / f"f32.{ext}"
    fio.write_cloud(path, xyz32, rgb)
    if ext == "ply":
        assert b"property float x" in path.read_bytes()[:300]
    np.testing.assert_array_equal(fio.read_cloud(path).xyz, xyz32.astype(np.float64))


def test_pcd_binary_compressed_round_trip(tmp_path: Path) -> None:
    xyz, rgb = _cloud(100)
    path = tmp_path / "c.pcd"
    for dtype in (np.float64, np.float32):
        fio.write_pcd(path, xyz, rgb, data="binary_compressed", dtype=dtype)
        assert b"DATA binary_compressed" in path.read_bytes()[:400]
        cloud = fio.read_pcd(path)
        np.testing.assert_array_equal(cloud.xyz, xyz.astype(dtype))
        np.testing.assert_array_equal(cloud.rgb, rgb)


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_las_round_trip(tmp_path: Path, ext: str) -> None:
    pytest.importorskip("laspy")
    xyz, rgb = _cloud()
    path = tmp_path / f"scan.{ext}"
    fio.write_cloud(path, xyz, rgb)
    cloud = fio.read_cloud(path)
    # LAS stores integers: the default quantum is 1e-6 m
    np.testing.assert_allclose(cloud.xyz, xyz, rtol=0, atol=0.5e-6 + 1e-12)
    np.testing.assert_array_equal(cloud.rgb, rgb)
    if ext == "laz":
        import laspy

        with laspy.open(str(path)) as reader:
            assert reader.header.are_points_compressed


def test_las_8bit_colours_written_unscaled_are_kept(tmp_path: Path) -> None:
    laspy = pytest.importorskip("laspy")
    xyz, rgb = _cloud(20)
    header = laspy.LasHeader(point_format=2, version="1.2")
    header.scales = np.array([1e-4, 1e-4, 1e-4])
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.red, las.green, las.blue = (rgb[:, j].astype(np.uint16) for j in range(3))
    path = tmp_path / "eight.las"
    las.write(str(path))
    np.testing.assert_array_equal(fio.read_las(path).rgb, rgb)


def test_empty_clouds_round_trip(tmp_path: Path) -> None:
    for ext in ["ply", "pcd", "npz", "xyz"]:
        path = tmp_path / f"empty.{ext}"
        fio.write_cloud(path, np.zeros((0, 3)), None)
        cloud = fio.read_cloud(path)
        assert cloud.xyz.shape == (0, 3) and cloud.xyz.dtype == np.float64


def test_extra_fields_round_trip(tmp_path: Path) -> None:
    xyz, rgb = _cloud(25)
    intensity = np.arange(25, dtype=np.float32) / 3
    for writer, ext in [(fio.write_ply, "ply"), (fio.write_pcd, "pcd"), (fio.write_npz, "npz")]:
        path = tmp_path / f"extra.{ext}"
        writer(path, xyz, rgb, fields={"intensity": intensity})
        got = fio.read_cloud(path).fields["intensity"]
        np.testing.assert_array_equal(got, intensity)


def test_open3d_round_trip() -> None:
    pytest.importorskip("open3d")
    xyz, rgb = _cloud(60)
    pcd = fio.to_open3d(xyz, rgb)
    back = fio.from_open3d(pcd)
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.rgb, rgb)


# ---------------------------------------------------------------- colour scales

def _ply_with(tmp_path: Path, colour_type: str, values: np.ndarray, name: str) -> Path:
    from plyfile import PlyData, PlyElement

    n = values.shape[0]
    rec = np.zeros(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"),
                             ("red", colour_type), ("green", colour_type), ("blue", colour_type)])
    rec["x"] = np.arange(n)
    rec["red"], rec["green"], rec["blue"] = values[:, 0], values[:, 1], values[:, 2]
    path = tmp_path / name
    PlyData([PlyElement.describe(rec, "vertex")]).write(str(path))
    return path


def test_float_and_uint16_colours_are_scaled(tmp_path: Path) -> None:
    _, rgb = _cloud(50)
    as_float = _ply_with(tmp_path, "f4", rgb.astype(np.float32) / 255, "f.ply")
    np.testing.assert_array_equal(fio.read_ply(as_float).rgb, rgb)
    as_u16 = _ply_with(tmp_path, "u2", rgb.astype(np.uint16) * 257, "u16.ply")
    np.testing.assert_array_equal(fio.read_ply(as_u16).rgb, rgb)


def test_out_of_range_float_colours_are_refused(tmp_path: Path) -> None:
    bad = _ply_with(tmp_path, "f4", np.array([[0.5, 300.0, 0.0]], np.float32), "bad.ply")
    with pytest.raises(CloudReadError, match="bad.ply"):
        fio.read_ply(bad)


def test_big_endian_ply(tmp_path: Path) -> None:
    from plyfile import PlyData, PlyElement

    xyz, rgb = _cloud(33)
    rec = np.zeros(33, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"),
                              ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for j, c in enumerate("xyz"):
        rec[c] = xyz[:, j]
    for j, c in enumerate(("red", "green", "blue")):
        rec[c] = rgb[:, j]
    path = tmp_path / "be.ply"
    PlyData([PlyElement.describe(rec, "vertex")], byte_order=">").write(str(path))
    assert b"binary_big_endian" in path.read_bytes()[:100]
    cloud = fio.read_ply(path)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.rgb, rgb)


def test_pcd_from_pcl_ascii_with_packed_rgb(tmp_path: Path) -> None:
    # written the way PCL >= 1.8 writes ascii clouds: packed rgb as its uint32 value
    packed = (200 << 16) | (30 << 8) | 10
    text = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\n"
            "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n"
            f"0.5 0.25 1 {packed}\nnan nan nan 0\n")
    path = tmp_path / "pcl.pcd"
    path.write_text(text)
    cloud = fio.read_pcd(path)
    np.testing.assert_array_equal(cloud.xyz[0], [0.5, 0.25, 1.0])
    assert np.isnan(cloud.xyz[1]).all()
    np.testing.assert_array_equal(cloud.rgb, [[200, 30, 10], [0, 0, 0]])


def test_lzf_back_references() -> None:
    # "abcabcabc!" : literal "abc", then a back reference of length 6 at distance 3
    data = bytes([2]) + b"abc" + bytes([(4 << 5) | 0, 2]) + bytes([0]) + b"!"
    assert fio._lzf_decompress(data, 10) == b"abcabcabc!"
    with pytest.raises(ValueError):
        fio._lzf_decompress(data, 11)
    with pytest.raises(ValueError):
        fio._lzf_decompress(bytes([(1 << 5), 9]), 3)  # reference before the start


# ---------------------------------------------------------------- malformed files

def _good_ply(tmp_path: Path, binary: bool = True) -> Path:
    xyz, rgb = _cloud(100)
    path = tmp_path / ("good_bin.ply" if binary else "good_txt.ply")
    fio.write_ply(path, xyz, rgb, binary=binary)
    return path


def _bad(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _assert_refused(path: Path, pattern: str = "") -> str:
    with pytest.raises(CloudReadError) as info:
        fio.read_cloud(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    if pattern:
        assert pattern in msg, msg
    return msg


def test_missing_file(tmp_path: Path) -> None:
    _assert_refused(tmp_path / "nope.ply", "no such file")


def test_truncated_binary_ply(tmp_path: Path) -> None:
    data = _good_ply(tmp_path).read_bytes()
    _assert_refused(_bad(tmp_path, "trunc.ply", data[:-10]), "truncated")


def test_truncated_ascii_ply(tmp_path: Path) -> None:
    data = _good_ply(tmp_path, binary=False).read_bytes()
    lines = data.split(b"\n")
    _assert_refused(_bad(tmp_path, "trunc_txt.ply", b"\n".join(lines[:-40])))


def test_huge_vertex_count_is_refused_before_allocating(tmp_path: Path) -> None:
    data = _good_ply(tmp_path).read_bytes().replace(b"element vertex 100",
                                                    b"element vertex 1000000000000")
    path = _bad(tmp_path, "huge.ply", data)
    tracemalloc.start()
    try:
        _assert_refused(path, "1000000000000")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20


@pytest.mark.parametrize("header,pattern", [
    (b"ply\nformat binary_middle_endian 1.0\nelement vertex 1\nproperty float x\n"
     b"property float y\nproperty float z\nend_header\n", "format"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"end_header\n0 0\n", "z"),
    (b"ply\nformat ascii 1.0\nelement vertex -3\nproperty float x\nend_header\n", "negative"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
     b"property float z\n", "end_header"),
    (b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
     b"end_header\n3 0 1 2\n", "vertex"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quux x\nend_header\n", "property"),
    (b"PK\x03\x04 definitely not a ply", "not a PLY"),
])
def test_malformed_ply_headers(tmp_path: Path, header: bytes, pattern: str) -> None:
    _assert_refused(_bad(tmp_path, "bad.ply", header), pattern)


def test_ascii_ply_with_wrong_counts(tmp_path: Path) -> None:
    data = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n0 0 0\n1 1 1\n")
    _assert_refused(_bad(tmp_path, "short.ply", data))
    data = (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n0 0 0\n1 one 1\n")
    _assert_refused(_bad(tmp_path, "text.ply", data))


def test_truncated_and_malformed_pcd(tmp_path: Path) -> None:
    xyz, rgb = _cloud(50)
    good = tmp_path / "good.pcd"
    fio.write_pcd(good, xyz, rgb)
    data = good.read_bytes()
    _assert_refused(_bad(tmp_path, "trunc.pcd", data[:-5]), "truncated")
    _assert_refused(_bad(tmp_path, "huge.pcd", data.replace(b"WIDTH 50", b"WIDTH 10000000000000")
                         .replace(b"POINTS 50", b"POINTS 10000000000000")), "truncated")
    _assert_refused(_bad(tmp_path, "mismatch.pcd", data.replace(b"POINTS 50", b"POINTS 49")),
                    "POINTS")
    _assert_refused(_bad(tmp_path, "nodata.pcd", data.split(b"DATA")[0]), "DATA")
    _assert_refused(_bad(tmp_path, "type.pcd", data.replace(b"TYPE F", b"TYPE Q")), "TYPE")
    comp = tmp_path / "comp.pcd"
    fio.write_pcd(comp, xyz, rgb, data="binary_compressed")
    cdata = comp.read_bytes()
    _assert_refused(_bad(tmp_path, "ctrunc.pcd", cdata[:-7]), "truncated")
    ascii_path = tmp_path / "a.pcd"
    fio.write_pcd(ascii_path, xyz, rgb, data="ascii")
    adata = ascii_path.read_bytes()
    _assert_refused(_bad(tmp_path, "atrunc.pcd", adata[: adata.rindex(b"\n", 0, -2) + 1]))


def test_malformed_npz(tmp_path: Path) -> None:
    np.savez(tmp_path / "noxyz.npz", points=np.zeros((3, 3)))
    _assert_refused(tmp_path / "noxyz.npz", "xyz")
    np.savez(tmp_path / "obj.npz", xyz=np.array([[1, 2, 3]], dtype=object))
    _assert_refused(tmp_path / "obj.npz", "objects")
    np.savez(tmp_path / "shape.npz", xyz=np.zeros((4, 2)))
    _assert_refused(tmp_path / "shape.npz", "(N, 3)")
    _assert_refused(_bad(tmp_path, "junk.npz", b"not a zip at all"), "NPZ")
    # a member whose header claims a huge shape
    buf = pyio.BytesIO()
    np.lib.format.write_array(buf, np.zeros((2, 3)))
    raw = buf.getvalue().replace(b"(2, 3)", b"(10**12, 3)".replace(b"10**12", b"999999999999"))
    with zipfile.ZipFile(tmp_path / "huge.npz", "w") as zf:
        zf.writestr("xyz.npy", raw)
    _assert_refused(tmp_path / "huge.npz", "declares shape")


def test_malformed_las(tmp_path: Path) -> None:
    pytest.importorskip("laspy")
    xyz, rgb = _cloud(100)
    good = tmp_path / "good.las"
    fio.write_las(good, xyz, rgb)
    data = good.read_bytes()
    _assert_refused(_bad(tmp_path, "trunc.las", data[:-30]))
    _assert_refused(_bad(tmp_path, "junk.las", b"LASF" + b"\0" * 50))
    # the legacy point count lives at byte 107 of a LAS 1.2 header
    huge = bytearray(data)
    huge[107:111] = struct.pack("<I", 4_000_000_000)
    _assert_refused(_bad(tmp_path, "huge.las", bytes(huge)))


def test_malformed_text(tmp_path: Path) -> None:
    _assert_refused(_bad(tmp_path, "cols.xyz", b"0 0 0\n1 1\n"), "line 2")
    _assert_refused(_bad(tmp_path, "four.xyz", b"0 0 0 1\n"), "columns")
    _assert_refused(_bad(tmp_path, "word.xyz", b"0 0 0\n1 a 1\n"), "line 2")
    _assert_refused(_bad(tmp_path, "col.xyz", b"0 0 0 300 0 0\n"), "[0, 255]")
    _assert_refused(_bad(tmp_path, "bin.xyz", b"\xff\xfe\x00\x01"), "text")
    ok = _bad(tmp_path, "header.csv", b"X,Y,Z,R,G,B\n0.5,1,2,0.0,1.0,0.5\n")
    cloud = fio.read_cloud(ok)
    np.testing.assert_array_equal(cloud.xyz, [[0.5, 1.0, 2.0]])
    np.testing.assert_array_equal(cloud.rgb, [[0, 255, 128]])


def test_unknown_extension(tmp_path: Path) -> None:
    path = _bad(tmp_path, "scan.obj", b"v 0 0 0\n")
    _assert_refused(path, "extension")
    with pytest.raises(ValueError, match="extension"):
        fio.write_cloud(tmp_path / "out.obj", np.zeros((1, 3)))


def test_failed_write_leaves_no_file(tmp_path: Path) -> None:
    target = tmp_path / "never.ply"
    with pytest.raises(ValueError):
        fio.write_ply(target, np.zeros((2, 3)), np.zeros((3, 3), np.uint8))
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_ascii_ply_with_other_elements(tmp_path: Path) -> None:
    # an element before the vertices and faces (list property) after them
    text = (b"ply\nformat ascii 1.0\ncomment made by hand\nelement camera 1\nproperty float f\n"
            b"element vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"property uchar red\nproperty uchar green\nproperty uchar blue\n"
            b"property int label\n"
            b"element face 1\nproperty list uchar int vertex_indices\nend_header\n"
            b"500\n0 0 0 255 0 0 7\n1 0.5 0 0 255 0 -2\n0 1 2.25 0 0 255 3\n3 0 1 2\n")
    path = _bad(tmp_path, "mesh.ply", text)
    cloud = fio.read_ply(path)
    np.testing.assert_array_equal(cloud.xyz, [[0, 0, 0], [1, 0.5, 0], [0, 1, 2.25]])
    np.testing.assert_array_equal(cloud.rgb, [[255, 0, 0], [0, 255, 0], [0, 0, 255]])
    assert cloud.fields["label"].tolist() == [7, -2, 3]
    assert cloud.fields["label"].dtype == np.int32
    # the same file read by plyfile agrees
    from plyfile import PlyData

    ref = PlyData.read(str(path))["vertex"]
    np.testing.assert_array_equal(cloud.xyz[:, 1], ref["y"])
    bad = text.replace(b"0 1 2.25 0 0 255 3", b"0 1 2.25 0 0 255 3.5")
    _assert_refused(_bad(tmp_path, "frac.ply", bad), "label")


def test_large_clouds_round_trip_quickly(tmp_path: Path) -> None:
    """2e5 points through binary and ASCII PLY, PCD and text: exact, and each step well under
    the time the pure-Python paths took."""
    import time

    xyz, rgb = _cloud(200_000, seed=7)
    for name, binary in [("big.ply", True), ("big_txt.ply", False), ("big.pcd", False),
                         ("big.xyz", True)]:
        path = tmp_path / name
        t0 = time.perf_counter()
        # PCD exact in float64 on request (its default is float32, what PCL reads)
        fio.write_cloud(path, xyz, rgb, binary=binary, pcd_dtype=np.float64)
        cloud = fio.read_cloud(path)
        elapsed = time.perf_counter() - t0
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.rgb, rgb)
        assert elapsed < 30.0, (name, elapsed)


def test_pcd_binary_with_padding_fields_and_normals(tmp_path: Path) -> None:
    # PCL's PointXYZRGBNormal layout: x y z _ rgb _ normal_x ... with "_" padding fields
    n = 4
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_a", "u1", (4,)),
                      ("rgb", "<f4"), ("_b", "u1", (12,)), ("normal_x", "<f4")])
    rec = np.zeros(n, dtype=dtype)
    rec["x"] = np.arange(n, dtype=np.float32) / 4
    rec["z"] = 1.5
    rec["rgb"] = (np.array([(10 << 16) | (20 << 8) | 30] * n, dtype="<u4")).view("<f4")
    rec["normal_x"] = -1.0
    header = ("VERSION .7\nFIELDS x y z _ rgb _ normal_x\nSIZE 4 4 4 1 4 1 4\n"
              "TYPE F F F U F U F\nCOUNT 1 1 1 4 1 12 1\nWIDTH 4\nHEIGHT 1\n"
              "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA binary\n")
    path = tmp_path / "normals.pcd"
    path.write_bytes(header.encode() + rec.tobytes())
    cloud = fio.read_pcd(path)
    np.testing.assert_array_equal(cloud.xyz[:, 0], [0, 0.25, 0.5, 0.75])
    np.testing.assert_array_equal(cloud.xyz[:, 2], 1.5)
    np.testing.assert_array_equal(cloud.rgb, [[10, 20, 30]] * n)
    assert sorted(cloud.fields) == ["normal_x"]
    np.testing.assert_array_equal(cloud.fields["normal_x"], -1.0)
