"""ROS without ROS: ``sensor_msgs/PointCloud2`` <-> NumPy, bag files, detections for ROS tools.

Needs nothing for the message conversion itself; reading bags needs the ``ros`` extra (the
pure-Python ``rosbags`` package, no ROS installation)::

    from fruitcluster import ros
    for msg in ros.read_bag("run.bag", topics="/camera/depth/color/points"):
        det = fruitcluster.detect(msg.xyz, msg.rgb)
        poses = ros.pose_array(det.centers, frame_id=msg.frame_id, stamp=msg.stamp)

* :func:`from_pointcloud2` reads a PointCloud2 message of rospy (ROS 1), rclpy (ROS 2) or
  rosbags (any object with the message's attributes): x/y/z as float32 or float64, colour as
  the packed ``rgb``/``rgba`` field (float32 or uint32 holding 0x00RRGGBB, as PCL packs it) or
  separate ``r``/``g``/``b`` fields, organised clouds (``height`` > 1) with NaN points, big- or
  little-endian data, padding inside a point (``point_step``) and at the end of a row
  (``row_step``).
* :func:`to_pointcloud2` / :func:`pointcloud2_parts` make one (with per-point extra fields such
  as a fruit label).
* :func:`read_bag` yields every PointCloud2 message of ROS 1 ``.bag`` files and ROS 2 bags
  (a bag folder, or its ``.db3`` (sqlite3) or ``.mcap`` file) as a :class:`CloudMessage`
  (stamp in ns, frame id, xyz, rgb).
* :func:`pose_array` / :func:`marker_array` give detections as plain data shaped like
  ``geometry_msgs/PoseArray`` and ``visualization_msgs/MarkerArray`` (JSON-ready dicts).

Coordinates are metres in the message's frame (``header.frame_id``).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from .io import CloudReadError, PointCloud

__all__ = [
    "BAG_EXTENSIONS",
    "CloudMessage",
    "POINTFIELD_TYPES",
    "bag_topics",
    "from_pointcloud2",
    "is_bag",
    "marker_array",
    "pointcloud2_parts",
    "pose_array",
    "read_bag",
    "stamp_to_ns",
    "to_pointcloud2",
]

_log = logging.getLogger(__name__)

#: ``sensor_msgs/PointField`` datatype codes and the NumPy type each one holds.
POINTFIELD_TYPES: Dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4",
                                    7: "f4", 8: "f8"}
_CODE_OF: Dict[str, int] = {v: k for k, v in POINTFIELD_TYPES.items()}

#: Files that :func:`read_bag` reads (a ROS 2 bag folder is also accepted).
BAG_EXTENSIONS = (".bag", ".db3", ".mcap")

_POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


@dataclass(frozen=True)
class CloudMessage:
    """One PointCloud2 message as arrays.

    Attributes:
        stamp: ``header.stamp`` in nanoseconds since the epoch (int).
        frame_id: ``header.frame_id``, the frame of ``xyz``.
        xyz: (N, 3) float32 or float64 (as stored in the message), metres; with
            ``skip_nans=True`` only the points whose three coordinates are finite.
        rgb: (N, 3) uint8 colours on the 0..255 scale, or None when the message has none.
        index: (N,) int64 position of each point in the message's ``height * width`` grid
            (row-major), to map per-point results back to an organised cloud's pixels.
        height, width: the message's grid (``height == 1`` for an unorganised cloud).
        topic: the topic it was read from ("" for a message given directly).
        fields: the message's other scalar fields (e.g. ``intensity``), (N,) each.
        log_time: the bag's receive time in nanoseconds (0 for a message given directly).
    """

    stamp: int
    frame_id: str
    xyz: np.ndarray
    rgb: Optional[np.ndarray]
    index: np.ndarray
    height: int = 1
    width: int = 0
    topic: str = ""
    fields: Dict[str, np.ndarray] = field(default_factory=dict)
    log_time: int = 0

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def __repr__(self) -> str:
        colour = "rgb" if self.rgb is not None else "no colour"
        return (f"CloudMessage(topic={self.topic!r}, stamp={self.stamp}, frame_id={self.frame_id!r}, "
                f"{len(self)} points of {self.height}x{self.width}, {colour})")

    @property
    def seconds(self) -> float:
        """``stamp`` in seconds (float)."""
        return self.stamp * 1e-9

    def to_point_cloud(self) -> PointCloud:
        """The points as a :class:`fruitcluster.io.PointCloud` (xyz as float64)."""
        return PointCloud(xyz=np.asarray(self.xyz, dtype=np.float64), rgb=self.rgb,
                          fields=dict(self.fields))


# ------------------------------------------------------------------------------- messages


def stamp_to_ns(stamp: Any) -> int:
    """A ROS time (``sec``/``nanosec`` of ROS 2 and rosbags, ``secs``/``nsecs`` of rospy, an
    object with ``to_nsec()``, or an int of nanoseconds) as integer nanoseconds."""
    if stamp is None:
        return 0
    if isinstance(stamp, (int, np.integer)):
        return int(stamp)
    if hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    if hasattr(stamp, "secs") and hasattr(stamp, "nsecs"):
        return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)
    if hasattr(stamp, "to_nsec"):
        return int(stamp.to_nsec())
    if hasattr(stamp, "nanoseconds"):  # rclpy.time.Time
        return int(stamp.nanoseconds)
    raise TypeError(f"stamp: not a ROS time ({type(stamp).__name__})")


def _bytes_of(data: Any) -> np.ndarray:
    """The message's ``data`` (bytes, bytearray, array.array('B'), a uint8 ndarray, or a list
    of ints) as a uint8 array, without a copy where the buffer protocol allows."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else \
            np.frombuffer(data.tobytes(), np.uint8)
    if isinstance(data, str):  # rospy on Python 2 era bags stored uint8[] as str
        return np.frombuffer(data.encode("latin-1"), np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast("B"), np.uint8)
    except TypeError:
        return np.asarray(list(data), dtype=np.uint8)


def _record_dtype(msg: Any) -> Tuple[np.dtype, Dict[str, Tuple[str, int]]]:
    """A structured dtype over one point (itemsize ``point_step``) and name -> (type, count)."""
    order = ">" if bool(getattr(msg, "is_bigendian", False)) else "<"
    step = int(msg.point_step)
    names: List[str] = []
    formats: List[Any] = []
    offsets: List[int] = []
    kinds: Dict[str, Tuple[str, int]] = {}
    for f in msg.fields:
        name = str(f.name)
        code = POINTFIELD_TYPES.get(int(f.datatype))
        if not name or name in kinds:
            continue
        if code is None:
            raise ValueError(f"PointCloud2 field {name!r}: unknown datatype {f.datatype}")
        count = max(int(getattr(f, "count", 1) or 1), 1)
        size = np.dtype(code).itemsize * count
        offset = int(f.offset)
        if offset < 0 or offset + size > step:
            raise ValueError(f"PointCloud2 field {name!r} (offset {offset}, {size} bytes) does "
                             f"not fit in point_step {step}")
        names.append(name)
        formats.append((order + code, (count,)) if count > 1 else order + code)
        offsets.append(offset)
        kinds[name] = (code, count)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    return dt, kinds


def _records(msg: Any) -> np.ndarray:
    """The points of a PointCloud2 as a (height, width) structured array over its buffer."""
    height, width = int(msg.height), int(msg.width)
    step, row = int(msg.point_step), int(msg.row_step)
    dt, _ = _record_dtype(msg)
    buf = _bytes_of(msg.data)
    if height < 0 or width < 0 or step <= 0 and height * width > 0:
        raise ValueError(f"PointCloud2: bad geometry height={height} width={width} "
                         f"point_step={step}")
    if height * width == 0:
        return np.zeros((height, width), dtype=dt)
    if row < step * width:
        raise ValueError(f"PointCloud2: row_step {row} is smaller than point_step * width "
                         f"({step} * {width})")
    need = row * (height - 1) + step * width
    if buf.size < need:
        raise ValueError(f"PointCloud2: data has {buf.size} bytes, the header needs {need}")
    return np.ndarray(shape=(height, width), dtype=dt, buffer=buf, offset=0,
                      strides=(row, step))


def _packed_rgb(values: np.ndarray) -> np.ndarray:
    """PCL's packed colour (a 4-byte float32/uint32/int32 holding 0x(AA)RRGGBB) as (N, 3)
    uint8: the bits are read as an unsigned integer in the field's byte order."""
    arr = np.ascontiguousarray(values)
    bits = arr.view(arr.dtype.str[0] + "u4").astype(np.uint32)
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF],
                    axis=1).astype(np.uint8)


def from_pointcloud2(msg: Any, *, skip_nans: bool = True, topic: str = "",
                     log_time: int = 0) -> CloudMessage:
    """Convert a ``sensor_msgs/PointCloud2`` message to arrays.

    Args:
        msg: a PointCloud2 of rospy, rclpy or rosbags (any object with ``header``, ``height``,
            ``width``, ``fields``, ``is_bigendian``, ``point_step``, ``row_step``, ``data``).
        skip_nans: drop points with a NaN/inf coordinate (the missing-depth pixels of an
            organised cloud). ``False`` keeps all ``height * width`` points.

    Returns:
        A :class:`CloudMessage`; ``xyz`` keeps the message's float type (float32 or float64),
        in native byte order.

    Raises:
        ValueError: a message without x/y/z, or whose sizes do not match its data.
    """
    rec = _records(msg).reshape(-1)
    _, kinds = _record_dtype(msg)
    missing = [c for c in "xyz" if c not in kinds]
    if missing:
        raise ValueError(f"PointCloud2 has no {'/'.join(missing)} field "
                         f"(fields: {', '.join(kinds) or 'none'})")
    if any(kinds[c][1] != 1 for c in "xyz"):
        raise ValueError("PointCloud2 x/y/z fields must have count 1")
    codes = {kinds[c][0] for c in "xyz"}
    ftype = np.float64 if codes != {"f4"} else np.float32
    xyz = np.empty((rec.shape[0], 3), dtype=ftype)
    for j, c in enumerate("xyz"):
        xyz[:, j] = rec[c]
    if skip_nans:
        keep = np.isfinite(xyz).all(axis=1)
        index = np.flatnonzero(keep).astype(np.int64)
        if index.size != xyz.shape[0]:
            _log.info("PointCloud2 %s: %d of %d points have no finite coordinates and were "
                      "skipped", topic or "message", xyz.shape[0] - index.size, xyz.shape[0])
            xyz = xyz[index]
            rec = rec[index]
    else:
        index = np.arange(xyz.shape[0], dtype=np.int64)
    rgb: Optional[np.ndarray] = None
    used = {"x", "y", "z"}
    packed = next((p for p in ("rgb", "rgba") if p in kinds and kinds[p][1] == 1
                   and kinds[p][0] in ("f4", "u4", "i4")), None)
    if packed is not None:
        rgb = _packed_rgb(rec[packed])
        used.add(packed)
    else:
        from .io import normalize_colors

        for triple in (("r", "g", "b"), ("red", "green", "blue")):
            if all(c in kinds and kinds[c][1] == 1 for c in triple):
                rgb = normalize_colors(np.stack([rec[c] for c in triple], axis=1), "PointCloud2 colour")
                used.update(triple)
                break
    fields = {name: np.asarray(rec[name]).astype(np.dtype(code).newbyteorder("="))
              for name, (code, count) in kinds.items() if name not in used and count == 1}
    header = getattr(msg, "header", None)
    return CloudMessage(
        stamp=stamp_to_ns(getattr(header, "stamp", None)),
        frame_id=str(getattr(header, "frame_id", "") or ""),
        xyz=xyz, rgb=rgb, index=index, height=int(msg.height), width=int(msg.width),
        topic=topic, fields=fields, log_time=int(log_time))


@dataclass(frozen=True)
class PointCloud2Parts:
    """The contents of a PointCloud2 message, to fill any message class (rospy, rclpy).

    ``fields`` holds ``(name, offset, datatype, count)`` per field (``sensor_msgs/PointField``
    datatype codes, :data:`POINTFIELD_TYPES`); ``data`` the little-endian point records.
    """

    height: int
    width: int
    fields: List[Tuple[str, int, int, int]]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes
    is_dense: bool


def pointcloud2_parts(xyz: Any, rgb: Any = None, *, fields: Optional[Mapping[str, Any]] = None,
                      dtype: Any = np.float32, height: int = 1) -> PointCloud2Parts:
    """Encode points as PointCloud2 contents.

    Args:
        xyz: (N, 3) coordinates, metres (NaN allowed: an organised cloud's empty pixels).
        rgb: optional (N, 3) colours (uint8, or float in [0, 1]), stored as PCL packs them:
            a float32 field ``rgb`` whose bits are 0x00RRGGBB.
        fields: extra per-point scalar fields, name -> (N,) numeric array (e.g.
            ``{"fruit": det.labels}``), stored with their own type (int64 as int32, bool
            as uint8; PointCloud2 has no 64-bit integers).
        dtype: float32 (default, what PCL and RViz expect) or float64 coordinates.
        height: rows of an organised cloud (N must be a multiple); 1 for an unorganised one.
    """
    from .io import normalize_colors

    pts = np.asarray(xyz)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz: expected shape (N, 3), got {pts.shape}")
    n = pts.shape[0]
    ft = np.dtype(dtype)
    if ft not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64, got {ft}")
    h = int(height)
    if h < 1 or (n and n % h) or (n == 0 and h != 1):
        raise ValueError(f"height {height} does not divide the {n} points")
    names: List[str] = ["x", "y", "z"]
    formats: List[str] = ["<" + ft.str[1:]] * 3
    columns: List[np.ndarray] = [pts[:, 0], pts[:, 1], pts[:, 2]]
    if rgb is not None:
        col = normalize_colors(np.asarray(rgb), "rgb")
        if col.shape != (n, 3):
            raise ValueError(f"rgb: expected shape ({n}, 3), got {col.shape}")
        c = col.astype(np.uint32)
        names.append("rgb")
        formats.append("<f4")
        columns.append(((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4").view("<f4"))
    for name, values in (fields or {}).items():
        arr = np.asarray(values)
        if arr.shape != (n,):
            raise ValueError(f"field {name!r}: expected shape ({n},), got {arr.shape}")
        if arr.dtype.kind == "b":
            arr = arr.astype(np.uint8)
        elif arr.dtype.kind in "iu" and arr.dtype.itemsize == 8:
            arr = arr.astype(np.int32 if arr.dtype.kind == "i" else np.uint32)
        elif arr.dtype.kind == "f" and arr.dtype.itemsize not in (4, 8):
            arr = arr.astype(np.float32)
        elif arr.dtype.kind not in "iuf":
            raise TypeError(f"field {name!r} must be numeric, got dtype {arr.dtype}")
        if str(name) in names:
            raise ValueError(f"field {name!r} is already a PointCloud2 field")
        names.append(str(name))
        formats.append("<" + arr.dtype.str[1:])
        columns.append(arr)
    rec = np.zeros(n, dtype=np.dtype({"names": names, "formats": formats}))
    for name, col_values in zip(names, columns):
        rec[name] = col_values
    offsets = [rec.dtype.fields[nm][1] for nm in names]  # type: ignore[index]
    codes = [_CODE_OF[np.dtype(f).str[1:]] for f in formats]
    step = rec.dtype.itemsize
    width = n // h if n else 0
    return PointCloud2Parts(
        height=h, width=width,
        fields=[(nm, int(off), code, 1) for nm, off, code in zip(names, offsets, codes)],
        is_bigendian=False, point_step=step, row_step=step * width, data=rec.tobytes(),
        is_dense=bool(np.isfinite(pts).all()) if n else True)


def _typestore(typestore: Any, ros1: bool = False) -> Any:
    if typestore is not None:
        return typestore
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise ImportError("this needs rosbags: pip install 'fruitcluster[ros]'") from None
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def to_pointcloud2(xyz: Any, rgb: Any = None, *, frame_id: str = "", stamp: Any = 0,
                   fields: Optional[Mapping[str, Any]] = None, dtype: Any = np.float32,
                   height: int = 1, typestore: Any = None) -> Any:
    """A rosbags ``sensor_msgs/msg/PointCloud2`` message (needs the ``ros`` extra), ready for
    ``typestore.serialize_cdr`` / a bag writer. Arguments as :func:`pointcloud2_parts`;
    ``stamp`` in nanoseconds (or a ROS time); ``typestore`` defaults to ROS 2 Humble's.
    For rospy / rclpy messages fill their own class from :func:`pointcloud2_parts`."""
    ts = _typestore(typestore)
    parts = pointcloud2_parts(xyz, rgb, fields=fields, dtype=dtype, height=height)
    ns = stamp_to_ns(stamp)
    types = ts.types
    header_cls = types["std_msgs/msg/Header"]
    time_cls = types["builtin_interfaces/msg/Time"]
    field_cls = types["sensor_msgs/msg/PointField"]
    time = time_cls(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    hdr_fields = getattr(header_cls, "__dataclass_fields__", {})
    header = (header_cls(seq=0, stamp=time, frame_id=frame_id) if "seq" in hdr_fields
              else header_cls(stamp=time, frame_id=frame_id))
    return types[_POINTCLOUD2](
        header=header, height=parts.height, width=parts.width,
        fields=[field_cls(name=nm, offset=off, datatype=code, count=cnt)
                for nm, off, code, cnt in parts.fields],
        is_bigendian=parts.is_bigendian, point_step=parts.point_step, row_step=parts.row_step,
        data=np.frombuffer(parts.data, dtype=np.uint8), is_dense=parts.is_dense)


# ----------------------------------------------------------------------------------- bags


def is_bag(path: Union[str, "os.PathLike[str]"]) -> bool:
    """True for a ``.bag``/``.db3``/``.mcap`` file or a ROS 2 bag folder (``metadata.yaml``)."""
    p = Path(os.fspath(path))
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix.lower() in BAG_EXTENSIONS


def _open_reader(path: Path) -> Any:
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise ImportError(f"reading {path} needs rosbags: pip install 'fruitcluster[ros]'") from None
    if not path.exists():
        raise CloudReadError(f"cannot read {path}: no such file")
    ros1 = path.suffix.lower() == ".bag"
    try:
        return AnyReader([path], default_typestore=_typestore(None, ros1=ros1))
    except Exception as exc:  # AnyReaderError, ReaderError: not a bag
        raise CloudReadError(f"cannot read {path}: not a readable bag "
                             f"({' '.join(str(exc).split())})") from None


def bag_topics(path: Union[str, "os.PathLike[str]"]) -> Dict[str, Tuple[str, int]]:
    """Every topic of a bag: name -> (message type, message count)."""
    p = Path(os.fspath(path))
    reader = _open_reader(p)
    try:
        with reader:
            return {name: (str(info.msgtype), int(info.msgcount))
                    for name, info in reader.topics.items()}
    except CloudReadError:
        raise
    except Exception as exc:
        raise CloudReadError(f"cannot read {p}: {' '.join(str(exc).split())}") from None


def read_bag(path: Union[str, "os.PathLike[str]"], topics: Union[None, str, Sequence[str]] = None,
             *, skip_nans: bool = True, start: Optional[int] = None,
             stop: Optional[int] = None) -> Iterator[CloudMessage]:
    """Yield the PointCloud2 messages of a bag, in time order, as :class:`CloudMessage`.

    Args:
        path: a ROS 1 ``.bag`` file, a ROS 2 bag folder, or a ROS 2 ``.db3`` (sqlite3) or
            ``.mcap`` file. Bags without embedded message definitions are decoded with the
            standard ROS 1 Noetic / ROS 2 Humble types.
        topics: a topic or topics to read; None reads every PointCloud2 topic.
        skip_nans: as in :func:`from_pointcloud2`.
        start, stop: only messages received at or after ``start`` and before ``stop``
            (bag time, nanoseconds).

    Raises:
        CloudReadError: the file is missing or not a bag, a named topic is not in it or is not
            a PointCloud2 topic, or the bag has no PointCloud2 topic (the message lists the
            bag's topics).
        ImportError: rosbags is not installed (extra ``ros``).
    """
    p = Path(os.fspath(path))
    wanted = [topics] if isinstance(topics, str) else (None if topics is None else list(topics))
    reader = _open_reader(p)
    try:
        reader.open()
    except Exception as exc:
        raise CloudReadError(f"cannot read {p}: {' '.join(str(exc).split())}") from None
    try:
        conns = reader.connections
        listing = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in conns)) or "none"
        clouds = [c for c in conns if c.msgtype in (_POINTCLOUD2, "sensor_msgs/PointCloud2")]
        if wanted is None:
            chosen = clouds
            if not chosen:
                raise CloudReadError(f"cannot read {p}: the bag has no sensor_msgs/PointCloud2 "
                                     f"topic (topics: {listing})")
        else:
            names = {c.topic for c in conns}
            absent = [t for t in wanted if t not in names]
            if absent:
                raise CloudReadError(f"cannot read {p}: no topic {', '.join(absent)} in the bag "
                                     f"(topics: {listing})")
            chosen = [c for c in clouds if c.topic in wanted]
            wrong = sorted({c.topic for c in conns if c.topic in wanted} - {c.topic for c in chosen})
            if wrong:
                raise CloudReadError(f"cannot read {p}: topic {', '.join(wrong)} is not a "
                                     f"sensor_msgs/PointCloud2 topic (topics: {listing})")
        for conn, t, raw in reader.messages(connections=chosen, start=start, stop=stop):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                yield from_pointcloud2(msg, skip_nans=skip_nans, topic=conn.topic, log_time=t)
            except (ValueError, TypeError) as exc:
                raise CloudReadError(f"cannot read {p}: message on {conn.topic} at {t}: "
                                     f"{' '.join(str(exc).split())}") from None
            except Exception as exc:  # a corrupt record inside the bag
                if isinstance(exc, (CloudReadError, KeyboardInterrupt)):
                    raise
                raise CloudReadError(f"cannot read {p}: malformed message on {conn.topic} "
                                     f"({type(exc).__name__}: {' '.join(str(exc).split())})") from None
    finally:
        try:
            reader.close()
        except Exception:  # pragma: no cover - already closed
            pass


# ------------------------------------------------------------------------ detections out


def _header(frame_id: str, stamp: Any) -> Dict[str, Any]:
    ns = stamp_to_ns(stamp)
    return {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000},
            "frame_id": str(frame_id)}


def _pose(c: Sequence[float]) -> Dict[str, Any]:
    return {"position": {"x": float(c[0]), "y": float(c[1]), "z": float(c[2])},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _centres(centers: Any) -> np.ndarray:
    arr = np.asarray(centers, dtype=np.float64).reshape(-1, 3) if np.size(centers) else \
        np.zeros((0, 3))
    if not np.isfinite(arr).all():
        raise ValueError("centers must be finite")
    return arr


def pose_array(centers: Any, *, frame_id: str = "", stamp: Any = 0) -> Dict[str, Any]:
    """Detections as a ``geometry_msgs/PoseArray``-shaped dict: one pose per fruit centre
    (metres, identity orientation), ``header`` with ``stamp`` {sec, nanosec} and
    ``frame_id``. ``centers`` (K, 3); ``stamp`` in ns or a ROS time."""
    return {"header": _header(frame_id, stamp), "poses": [_pose(c) for c in _centres(centers)]}


def marker_array(centers: Any, radii: Any = None, *, frame_id: str = "", stamp: Any = 0,
                 ns: str = "fruitcluster", default_diameter: float = 0.08,
                 color: Tuple[float, float, float, float] = (1.0, 0.25, 0.1, 0.8),
                 lifetime: float = 0.0) -> Dict[str, Any]:
    """Detections as a ``visualization_msgs/MarkerArray``-shaped dict: one SPHERE marker
    (type 2, action ADD) per fruit, ``id`` its index, ``scale`` its diameter (2 * radius,
    metres; ``default_diameter`` where ``radii`` is None or NaN), ``lifetime`` in seconds
    (0 = forever). The first marker is a DELETEALL (action 3) so that RViz drops the fruit
    of the previous message."""
    c = _centres(centers)
    r = None if radii is None else np.asarray(radii, dtype=np.float64).reshape(-1)
    if r is not None and r.shape[0] != c.shape[0]:
        raise ValueError(f"radii: expected {c.shape[0]} values, got {r.shape[0]}")
    header = _header(frame_id, stamp)
    life = {"sec": int(lifetime), "nanosec": int(round((lifetime - int(lifetime)) * 1e9))}
    markers: List[Dict[str, Any]] = [{"header": header, "ns": ns, "id": 0, "type": 2,
                                      "action": 3}]
    for i, centre in enumerate(c):
        d = default_diameter
        if r is not None and np.isfinite(r[i]) and r[i] > 0:
            d = 2.0 * float(r[i])
        markers.append({
            "header": header, "ns": ns, "id": i, "type": 2, "action": 0, "pose": _pose(centre),
            "scale": {"x": d, "y": d, "z": d},
            "color": {"r": color[0], "g": color[1], "b": color[2], "a": color[3]},
            "lifetime": life, "frame_locked": False,
        })
    return {"markers": markers}
