"""PCD that PCL and Open3D read: F 4 coordinates by default, rgb packed as PCL packs it in every
encoding (binary: TYPE F holding 0x00RRGGBB's bits; ascii: TYPE U holding the integer, which
PCL and Open3D both read), float64 on request."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fruitcluster.io import read_pcd, write_pcd

ENCODINGS = ["ascii", "binary", "binary_compressed"]


def _cloud(n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    return rng.normal(0.0, 1.0, (n, 3)) + [0.5, -1.0, 2.0], rng.integers(0, 256, (n, 3), dtype=np.uint8)


def _header(path: Path) -> dict:
    head = path.read_bytes().split(b"DATA", 1)[0].decode("ascii")
    return {ln.split()[0]: ln.split()[1:] for ln in head.splitlines() if ln and not ln.startswith("#")}


@pytest.mark.parametrize("data", ENCODINGS)
def test_default_is_what_pcl_point_types_hold(tmp_path: Path, data: str) -> None:
    xyz, rgb = _cloud()
    path = tmp_path / f"c_{data}.pcd"
    write_pcd(path, xyz, rgb, data=data)
    h = _header(path)
    assert h["FIELDS"] == ["x", "y", "z", "rgb"]
    assert h["SIZE"] == ["4", "4", "4", "4"]
    assert h["TYPE"] == ["F", "F", "F", "U" if data == "ascii" else "F"]
    back = read_pcd(path)
    np.testing.assert_array_equal(back.xyz, xyz.astype(np.float32))
    np.testing.assert_array_equal(back.rgb, rgb)
    if data == "ascii":
        # the integer 0x00RRGGBB written out, as PCL writes and Open3D expects for TYPE U
        first = path.read_text().split("DATA ascii\n", 1)[1].splitlines()[0].split()
        r, g, b = (int(v) for v in rgb[0])
        assert int(first[3]) == (r << 16) | (g << 8) | b


@pytest.mark.parametrize("data", ENCODINGS)
def test_float64_on_request_is_exact(tmp_path: Path, data: str) -> None:
    xyz, rgb = _cloud(50)
    path = tmp_path / "d.pcd"
    write_pcd(path, xyz, rgb, data=data, dtype=np.float64)
    assert _header(path)["SIZE"][:3] == ["8", "8", "8"]
    np.testing.assert_array_equal(read_pcd(path).xyz, xyz)
    with pytest.raises(ValueError, match="dtype"):
        write_pcd(path, xyz, rgb, dtype=np.int32)


@pytest.fixture(scope="module")
def o3d() -> Any:
    return pytest.importorskip("open3d")


@pytest.mark.parametrize("data", ENCODINGS)
def test_open3d_reads_our_colours_and_we_read_open3d(tmp_path: Path, data: str, o3d: Any) -> None:
    xyz, rgb = _cloud()
    path = tmp_path / "ours.pcd"
    write_pcd(path, xyz, rgb, data=data)
    pcd = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(pcd.points), xyz, atol=1e-6)
    np.testing.assert_array_equal(np.rint(np.asarray(pcd.colors) * 255).astype(np.uint8), rgb)
    theirs = tmp_path / "theirs.pcd"
    out = o3d.geometry.PointCloud()
    out.points = o3d.utility.Vector3dVector(xyz)
    out.colors = o3d.utility.Vector3dVector(rgb / 255.0)
    o3d.io.write_point_cloud(str(theirs), out, write_ascii=data == "ascii",
                             compressed=data == "binary_compressed")
    back = read_pcd(theirs)
    np.testing.assert_array_equal(back.rgb, rgb)
    np.testing.assert_allclose(back.xyz, xyz, atol=1e-6)


def test_pcl_style_ascii_with_float_type_still_reads(tmp_path: Path) -> None:
    """PCL writes ascii rgb under TYPE F as the integer: read as the same colour."""
    path = tmp_path / "pcl.pcd"
    path.write_text("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\n"
                    "COUNT 1 1 1 1\nWIDTH 1\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\n"
                    f"DATA ascii\n1 2 3 {(200 << 16) | (10 << 8) | 5}\n")
    np.testing.assert_array_equal(read_pcd(path).rgb, [[200, 10, 5]])
    assert re.search(r"TYPE F F F F", path.read_text())


def test_binary_compressed_compresses(tmp_path: Path) -> None:
    """binary_compressed is real LZF (the Rust core's codec): on a scan at a scanner's 1 mm
    resolution it is well below binary (the synthetic scene's full-precision float noise does
    not compress, for Open3D's liblzf either)."""
    from fruitcluster.scenes import default_scene

    scene = default_scene()
    xyz = np.round(scene.xyz, 3)
    plain, comp = tmp_path / "plain.pcd", tmp_path / "comp.pcd"
    write_pcd(plain, xyz, scene.rgb, data="binary")
    write_pcd(comp, xyz, scene.rgb, data="binary_compressed")
    assert comp.stat().st_size < 0.7 * plain.stat().st_size
    back = read_pcd(comp)
    np.testing.assert_array_equal(back.xyz, xyz.astype(np.float32))
    np.testing.assert_array_equal(back.rgb, scene.rgb)
    empty = tmp_path / "empty.pcd"
    write_pcd(empty, np.zeros((0, 3)), None, data="binary_compressed")
    assert read_pcd(empty).xyz.shape == (0, 3)


def test_compressed_size_is_open3ds(tmp_path: Path, o3d: Any) -> None:
    """The same cloud compressed by Open3D (liblzf): ours is no more than 10 % larger."""
    from fruitcluster.scenes import default_scene

    scene = default_scene()
    xyz = np.round(scene.xyz, 3)
    ours, theirs = tmp_path / "ours.pcd", tmp_path / "theirs.pcd"
    write_pcd(ours, xyz, scene.rgb, data="binary_compressed")
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz.astype(np.float32).astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(scene.rgb / 255.0)
    o3d.io.write_point_cloud(str(theirs), pcd, compressed=True)
    assert ours.stat().st_size <= 1.1 * theirs.stat().st_size, (ours.stat().st_size,
                                                               theirs.stat().st_size)
    np.testing.assert_array_equal(read_pcd(theirs).rgb, scene.rgb)
