"""fruitcluster.ros: PointCloud2 <-> arrays, bags of every kind, detections for ROS tools.

The messages are checked against records packed field by field with ``struct`` (not with the
module's own encoder); the bags are written at test time with rosbags' writers.
"""

from __future__ import annotations

import array
import struct
from pathlib import Path
from types import SimpleNamespace
from typing import Any, List, Optional

import numpy as np
import pytest

from fruitcluster import ros
from fruitcluster.io import CloudReadError

FLOAT32, FLOAT64, UINT8, UINT32, INT32 = 7, 8, 2, 6, 5
_STRUCT = {FLOAT32: "f", FLOAT64: "d", UINT8: "B", UINT32: "I", INT32: "i"}
_SIZE = {FLOAT32: 4, FLOAT64: 8, UINT8: 1, UINT32: 4, INT32: 4}


def _cloud(n: int, seed: int = 0, nan_rows: int = 0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-2.0, 2.0, (n, 3))
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    if nan_rows:
        xyz[rng.choice(n, nan_rows, replace=False)] = np.nan
    return xyz, rgb


def _pack_message(xyz: np.ndarray, rgb: Optional[np.ndarray], *, coord: int, colour: str,
                  big: bool, pad: int, row_pad: int, height: int, style: str) -> Any:
    """A PointCloud2-like object whose data is packed point by point with struct."""
    order = ">" if big else "<"
    layout: List[tuple] = []  # (name, offset, datatype)
    off = 0
    for c in "xyz":
        layout.append((c, off, coord))
        off += _SIZE[coord]
    off += pad  # padding between the coordinates and the colour (as Realsense drivers do)
    if rgb is not None:
        if colour in ("rgb_float", "rgb_uint", "rgba_uint"):
            name = "rgba" if colour == "rgba_uint" else "rgb"
            layout.append((name, off, FLOAT32 if colour == "rgb_float" else UINT32))
            off += 4
        else:
            for c in "rgb":
                layout.append((c, off, UINT8))
                off += 1
    step = off + pad
    n = xyz.shape[0]
    width = n // height
    rows = []
    for i in range(height):
        row = b""
        for j in range(width):
            p = i * width + j
            rec = bytearray(step)
            for name, o, dt in layout:
                if name in "xyz":
                    struct.pack_into(order + _STRUCT[dt], rec, o, float(xyz[p, "xyz".index(name)]))
                elif name in ("rgb", "rgba"):
                    bits = (int(rgb[p, 0]) << 16) | (int(rgb[p, 1]) << 8) | int(rgb[p, 2])
                    if name == "rgba":
                        bits |= 0x7F << 24
                    if dt == FLOAT32:
                        struct.pack_into(order + "I", rec, o, bits)  # the float's bits
                    else:
                        struct.pack_into(order + "I", rec, o, bits)
                else:
                    struct.pack_into("B", rec, o, int(rgb[p, "rgb".index(name)]))
            row += bytes(rec)
        rows.append(row + b"\xee" * row_pad)
    data = b"".join(rows)
    fields = [SimpleNamespace(name=nm, offset=o, datatype=dt, count=1) for nm, o, dt in layout]
    if style == "rospy":   # ROS 1: secs/nsecs, uint8[] as bytes
        header = SimpleNamespace(seq=3, stamp=SimpleNamespace(secs=12, nsecs=345), frame_id="cam")
        payload: Any = data
    else:                  # ROS 2 (rclpy): sec/nanosec, uint8[] as array.array('B')
        header = SimpleNamespace(stamp=SimpleNamespace(sec=12, nanosec=345), frame_id="cam")
        payload = array.array("B", data)
    return SimpleNamespace(header=header, height=height, width=width, fields=fields,
                           is_bigendian=big, point_step=step, row_step=width * step + row_pad,
                           data=payload, is_dense=False)


@pytest.mark.parametrize("coord", [FLOAT32, FLOAT64])
@pytest.mark.parametrize("colour", ["rgb_float", "rgb_uint", "rgba_uint", "separate", "none"])
@pytest.mark.parametrize("big", [False, True])
def test_decode_matches_struct_packing(coord: int, colour: str, big: bool) -> None:
    xyz, rgb = _cloud(24, seed=coord + len(colour), nan_rows=5)
    if coord == FLOAT32:
        xyz = xyz.astype(np.float32).astype(np.float64)  # exactly representable
    msg = _pack_message(xyz, None if colour == "none" else rgb, coord=coord, colour=colour,
                        big=big, pad=3, row_pad=5, height=4, style="rospy" if big else "rclpy")
    got = ros.from_pointcloud2(msg)
    keep = np.isfinite(xyz).all(axis=1)
    assert got.stamp == 12 * 10**9 + 345 and got.frame_id == "cam"
    assert (got.height, got.width) == (4, 6)
    assert got.xyz.dtype == (np.float32 if coord == FLOAT32 else np.float64)
    assert got.xyz.dtype.isnative
    np.testing.assert_array_equal(got.index, np.flatnonzero(keep))
    np.testing.assert_array_equal(got.xyz.astype(np.float64), xyz[keep])
    if colour == "none":
        assert got.rgb is None
    else:
        assert got.rgb is not None and got.rgb.dtype == np.uint8
        np.testing.assert_array_equal(got.rgb, rgb[keep])
    everything = ros.from_pointcloud2(msg, skip_nans=False)
    assert len(everything) == 24
    np.testing.assert_array_equal(everything.index, np.arange(24))
    np.testing.assert_array_equal(np.isnan(everything.xyz).any(axis=1), ~keep)


def test_parts_round_trip_with_labels() -> None:
    xyz, rgb = _cloud(30, seed=4)
    labels = np.arange(30, dtype=np.int64) % 4 - 1
    for dtype in (np.float32, np.float64):
        parts = ros.pointcloud2_parts(xyz, rgb, fields={"fruit": labels}, dtype=dtype, height=5)
        assert (parts.height, parts.width) == (5, 6)
        assert [f[0] for f in parts.fields] == ["x", "y", "z", "rgb", "fruit"]
        assert parts.fields[3][2] == FLOAT32 and parts.fields[4][2] == INT32
        msg = SimpleNamespace(
            header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2), frame_id="map"),
            height=parts.height, width=parts.width,
            fields=[SimpleNamespace(name=a, offset=b, datatype=c, count=d) for a, b, c, d in parts.fields],
            is_bigendian=parts.is_bigendian, point_step=parts.point_step,
            row_step=parts.row_step, data=parts.data, is_dense=parts.is_dense)
        got = ros.from_pointcloud2(msg)
        np.testing.assert_allclose(got.xyz, xyz, rtol=1e-6 if dtype == np.float32 else 0)
        np.testing.assert_array_equal(got.rgb, rgb)
        np.testing.assert_array_equal(got.fields["fruit"], labels)
        # the packed rgb field holds PCL's bits 0x00RRGGBB
        rec = np.frombuffer(parts.data, dtype=np.uint8).reshape(30, parts.point_step)
        off = parts.fields[3][1]
        bits = rec[:, off:off + 4].copy().view("<u4").ravel()
        np.testing.assert_array_equal(bits >> 16, rgb[:, 0])


def test_bad_messages_name_the_problem() -> None:
    xyz, rgb = _cloud(4)
    msg = _pack_message(xyz, rgb, coord=FLOAT32, colour="rgb_float", big=False, pad=0,
                        row_pad=0, height=1, style="rclpy")
    msg.fields = [f for f in msg.fields if f.name != "z"]
    with pytest.raises(ValueError, match="no z field"):
        ros.from_pointcloud2(msg)
    msg = _pack_message(xyz, rgb, coord=FLOAT32, colour="rgb_float", big=False, pad=0,
                        row_pad=0, height=1, style="rclpy")
    msg.data = msg.data[:-3]
    with pytest.raises(ValueError, match="bytes"):
        ros.from_pointcloud2(msg)
    msg.point_step = 8  # the fields no longer fit
    with pytest.raises(ValueError, match="point_step"):
        ros.from_pointcloud2(msg)
    with pytest.raises(ValueError, match="height"):
        ros.pointcloud2_parts(xyz, rgb, height=3)


def test_stamps_of_every_ros_flavour() -> None:
    assert ros.stamp_to_ns(SimpleNamespace(sec=3, nanosec=4)) == 3_000_000_004
    assert ros.stamp_to_ns(SimpleNamespace(secs=3, nsecs=4)) == 3_000_000_004
    assert ros.stamp_to_ns(SimpleNamespace(to_nsec=lambda: 7)) == 7
    assert ros.stamp_to_ns(9) == 9
    with pytest.raises(TypeError, match="stamp"):
        ros.stamp_to_ns("noon")


# ------------------------------------------------------------------------------------ bags



def _write_bag(path: Path, kind: str, clouds: list) -> None:
    """Write (topic, stamp_ns, xyz, rgb, frame) clouds plus a std_msgs/String topic."""
    pytest.importorskip("rosbags")
    from rosbags.typesys import Stores, get_typestore

    if kind == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        ts = get_typestore(Stores.ROS1_NOETIC)
        writer: Any = Writer1(path)
        serialize = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        ts = get_typestore(Stores.ROS2_HUMBLE)
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        serialize = ts.serialize_cdr
    string = ts.types["std_msgs/msg/String"]
    with writer:
        conns = {}
        for topic in sorted({c[0] for c in clouds}):
            conns[topic] = writer.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
        chat = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        writer.write(chat, 1, serialize(string(data="hello"), "std_msgs/msg/String"))
        for topic, stamp, xyz, rgb, frame in clouds:
            msg = ros.to_pointcloud2(xyz, rgb, frame_id=frame, stamp=stamp, typestore=ts)
            writer.write(conns[topic], stamp + 5, serialize(msg, "sensor_msgs/msg/PointCloud2"))


def _clouds():
    a, ca = _cloud(50, seed=1, nan_rows=4)
    b, cb = _cloud(40, seed=2)
    c, cc = _cloud(30, seed=3)
    return [("/points", 2_000_000_000, a, ca, "camera_color_optical_frame"),
            ("/points", 3_500_000_000, b, cb, "camera_color_optical_frame"),
            ("/other", 2_500_000_000, c, cc, "map")]


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_read_bag_every_storage(tmp_path: Path, kind: str) -> None:
    pytest.importorskip("rosbags")
    clouds = _clouds()
    path = tmp_path / ("run.bag" if kind == "ros1" else "run")
    _write_bag(path, kind, clouds)
    paths = [path]
    if kind != "ros1":
        paths += sorted(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
        assert len(paths) == 2
    for p in paths:
        assert ros.is_bag(p)
        topics = ros.bag_topics(p)
        assert topics["/points"] == ("sensor_msgs/msg/PointCloud2", 2)
        got = list(ros.read_bag(p, "/points"))
        assert [m.stamp for m in got] == [2_000_000_000, 3_500_000_000]
        assert [m.log_time for m in got] == [2_000_000_005, 3_500_000_005]
        for m, (topic, _, xyz, rgb, frame) in zip(got, clouds[:2]):
            keep = np.isfinite(xyz).all(axis=1)
            assert m.topic == topic and m.frame_id == frame
            np.testing.assert_allclose(m.xyz, xyz[keep], rtol=1e-6)
            np.testing.assert_array_equal(m.rgb, rgb[keep])
        every = list(ros.read_bag(p))  # every PointCloud2 topic, in time order
        assert [m.topic for m in every] == ["/points", "/other", "/points"]


def test_read_bag_errors(tmp_path: Path) -> None:
    pytest.importorskip("rosbags")
    path = tmp_path / "run.bag"
    _write_bag(path, "ros1", _clouds())
    with pytest.raises(CloudReadError, match=r"no topic /nope.*topics: /chatter"):
        list(ros.read_bag(path, "/nope"))
    with pytest.raises(CloudReadError, match="not a sensor_msgs/PointCloud2"):
        list(ros.read_bag(path, ["/points", "/chatter"]))
    bogus = tmp_path / "bogus.bag"
    bogus.write_bytes(b"#ROSBAG V2.0\nnot really")
    with pytest.raises(CloudReadError, match="bogus.bag"):
        list(ros.read_bag(bogus))
    with pytest.raises(CloudReadError, match="no such file"):
        list(ros.read_bag(tmp_path / "missing.mcap"))


# ------------------------------------------------------------------------ detections out


def _build(ts: Any, typename: str, value: Any) -> Any:
    """Build a rosbags message of ``typename`` from a plain dict, recursively: proof that the
    dict has exactly the message's shape (unknown or missing keys raise)."""
    cls = ts.types[typename]
    fields = ts.fielddefs[typename][1]
    kwargs = {}
    for name, desc in fields:
        node = desc[0]
        sub = value[name]
        if node == 2:  # a nested message
            kwargs[name] = _build(ts, desc[1], sub)
        elif node in (3, 4):  # array / sequence
            inner = desc[1][0]
            if inner[0] == 2:
                kwargs[name] = [_build(ts, inner[1], v) for v in sub]
            else:
                kwargs[name] = np.asarray(sub)
        else:
            kwargs[name] = sub
    extra = set(value) - {n for n, _ in fields}
    assert not extra, f"{typename}: unexpected keys {extra}"
    return cls(**kwargs)


def test_pose_and_marker_arrays_have_the_message_shapes() -> None:
    pytest.importorskip("rosbags")
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    centres = np.array([[0.1, 0.2, 0.9], [-0.3, 0.0, 1.2]])
    poses = ros.pose_array(centres, frame_id="cam", stamp=5_000_000_007)
    msg = _build(ts, "geometry_msgs/msg/PoseArray", poses)
    back = ts.deserialize_cdr(ts.serialize_cdr(msg, "geometry_msgs/msg/PoseArray"),
                              "geometry_msgs/msg/PoseArray")
    assert back.header.frame_id == "cam" and back.header.stamp.sec == 5
    assert back.header.stamp.nanosec == 7
    np.testing.assert_array_equal([[p.position.x, p.position.y, p.position.z] for p in back.poses],
                                  centres)
    markers = ros.marker_array(centres, [0.04, np.nan], frame_id="cam", stamp=5)
    fixed = {"markers": [dict(_marker_defaults(), **m) for m in markers["markers"]]}
    mk = _build(ts, "visualization_msgs/msg/MarkerArray", fixed)
    assert [m.action for m in mk.markers] == [3, 0, 0]
    assert mk.markers[1].scale.x == pytest.approx(0.08) and mk.markers[2].scale.x == 0.08
    assert ros.pose_array(np.zeros((0, 3)))["poses"] == []


def _marker_defaults() -> dict:
    """Marker fields the dicts leave out (empty: no mesh, no text, no points) and a full
    DELETEALL marker."""
    zero_pose = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    return {"pose": zero_pose, "scale": {"x": 0.0, "y": 0.0, "z": 0.0},
            "color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0},
            "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False, "points": [],
            "colors": [], "texture_resource": "", "texture": {
                "header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""}, "format": "",
                "data": np.zeros(0, np.uint8)},
            "uv_coordinates": [], "text": "", "mesh_resource": "",
            "mesh_file": {"filename": "", "data": np.zeros(0, np.uint8)},
            "mesh_use_embedded_materials": False}
