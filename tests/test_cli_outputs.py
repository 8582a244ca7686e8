"""The command line's outputs for the next tool: one CSV schema, the scans table, labelled
clouds, JSON with versions and resolved parameters, ROS bags in and ROS-shaped JSON out,
evaluate / tune on one's own labelled scans, --version and defaults taken from detect()."""

from __future__ import annotations

import csv
import inspect
import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any, List

import numpy as np
import pytest

import fruitcluster
from fruitcluster.export import DETECTION_COLUMNS, SCAN_COLUMNS
from fruitcluster.io import read_cloud, write_cloud
from fruitcluster.scenes import make_scene, save_scene


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fruitcluster", *args], capture_output=True,
                          text=True, timeout=600, cwd=cwd)


def rows(text: str) -> List[dict]:
    return list(csv.DictReader(io.StringIO(text)))


@pytest.fixture(scope="module")
def plant(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("plant")
    scene = make_scene(seed=2, resolution=0.5)
    ply, _ = save_scene(scene, root / "plant.ply")
    empty = root / "leaves.ply"  # no fruit-coloured point at all
    rgb = scene.rgb.copy()
    rgb[:, 0] = np.minimum(rgb[:, 0], rgb[:, 1])
    write_cloud(empty, scene.xyz, rgb)
    det = fruitcluster.detect(scene.xyz, scene.rgb)
    assert len(det) > 2
    return {"root": root, "ply": ply, "empty": empty, "scene": scene, "det": det}


def test_one_schema_for_one_scan_or_many(plant: dict, tmp_path: Path) -> None:
    one = run("detect", str(plant["ply"]))
    many = run("detect", str(plant["ply"]), str(plant["empty"]))
    assert one.returncode == 0 and many.returncode == 0, one.stderr + many.stderr
    for text in (one.stdout, many.stdout):
        assert text.splitlines()[0] == ",".join(DETECTION_COLUMNS)
    r1, r2 = rows(one.stdout), rows(many.stdout)
    assert r1 == r2  # the fruitless scan adds no row here, and changes no column
    det = plant["det"]
    got = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in r1])
    np.testing.assert_allclose(got, det.centers, atol=5e-7)
    np.testing.assert_allclose([float(r["radius"]) for r in r1], det.radii, atol=5e-7)
    assert [int(r["n_points"]) for r in r1] == det.n_points.tolist()
    assert [int(r["fruit"]) for r in r1] == list(range(len(det)))
    assert all(r["frame_id"] == "" and r["stamp"] == "" for r in r1)


def test_scans_table_keeps_scans_without_fruit_and_failures(plant: dict, tmp_path: Path) -> None:
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nnot really\n")
    table = tmp_path / "scans.csv"
    proc = run("detect", str(plant["ply"]), str(plant["empty"]), str(bad), "--keep-going",
               "--scans", str(table), "--out", str(tmp_path / "fruit.csv"))
    assert proc.returncode == 3
    t = rows(table.read_text())
    assert table.read_text().splitlines()[0] == ",".join(SCAN_COLUMNS)
    assert [r["scan"] for r in t] == [str(plant["ply"]), str(plant["empty"]), str(bad)]
    assert int(t[0]["n_detections"]) == len(plant["det"]) and int(t[1]["n_detections"]) == 0
    assert int(t[0]["n_points"]) == len(plant["scene"].xyz)
    assert t[2]["error"] and "broken.ply" in t[2]["error"] and t[2]["n_detections"] == ""


@pytest.mark.parametrize("ext", ["ply", "pcd", "npz", "las"])
def test_labels_write_a_cloud_with_a_fruit_id_per_point(plant: dict, tmp_path: Path, ext: str) -> None:
    if ext == "las":
        pytest.importorskip("laspy")
    out = tmp_path / f"labels.{ext}"
    proc = run("detect", str(plant["ply"]), "--labels", str(out))
    assert proc.returncode == 0, proc.stderr
    back = read_cloud(out)
    det = plant["det"]
    np.testing.assert_allclose(back.xyz, plant["scene"].xyz, atol=1e-6)
    np.testing.assert_array_equal(back.fields["fruit"], det.labels)
    if ext == "las":
        np.testing.assert_array_equal(back.fields["classification"],
                                      np.where(det.labels >= 0, 64, 1))
    # the labelled cloud is ground truth in the minimal format: it scores the detections fully
    from fruitcluster.groundtruth import read_ground_truth

    truth = read_ground_truth(out)
    assert len(truth) == len(det)
    assert truth.evaluate(det.centers).f1 == 1.0


def test_labels_of_several_scans_are_numbered(plant: dict, tmp_path: Path) -> None:
    out = tmp_path / "lab.ply"
    proc = run("detect", str(plant["ply"]), str(plant["ply"]), "--labels", str(out))
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab-0000.ply", "lab-0001.ply"]
    assert run("detect", str(plant["ply"]), "--labels", str(tmp_path / "x.txt")).returncode == 2


def test_json_has_versions_and_every_resolved_parameter(plant: dict) -> None:
    proc = run("detect", str(plant["ply"]), "--json", "--ra", "0.02")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["versions"]["fruitcluster"] == fruitcluster.__version__
    assert doc["versions"]["numpy"] == np.__version__
    p = doc["params"]
    assert p["ra"] == 0.02 and p["rb"] == pytest.approx(0.03)  # rb resolved, not null
    defaults = {n: q.default for n, q in inspect.signature(fruitcluster.detect).parameters.items()
                if q.kind is q.KEYWORD_ONLY}
    assert set(defaults) <= set(p)
    assert all(v is not None for k, v in p.items() if defaults.get(k) is not None)
    scan = doc["scans"][0]
    assert scan["scan"] == str(plant["ply"]) and scan["frame_id"] is None
    d0 = scan["detections"][0]
    assert {"center", "refined_center", "radius", "n_points", "paper_center"} <= set(d0)


def test_params_file_from_tune_feeds_detect(plant: dict, tmp_path: Path) -> None:
    folder = tmp_path / "my_scans"
    folder.mkdir()
    save_scene(plant["scene"], folder / "a.ply")
    out = tmp_path / "tuned.json"
    proc = run("tune", str(folder), "--grid", "delta=40,255", "--grid", "ra=0.015",
               "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "best: delta=40" in proc.stdout
    doc = json.loads(out.read_text())
    assert doc["params"] == {"delta": 40, "ra": 0.015} and len(doc["trials"]) == 2
    a = run("detect", str(plant["ply"]), "--params", str(out))
    b = run("detect", str(plant["ply"]), "--delta", "40", "--ra", "0.015")
    assert a.returncode == 0 and a.stdout == b.stdout
    # an option on the command line wins over the file
    c = run("detect", str(plant["ply"]), "--params", str(out), "--delta", "255")
    assert c.returncode == 0 and len(c.stdout.splitlines()) == 1
    (tmp_path / "bad.json").write_text('{"params": {"deltaa": 3}}')
    assert run("detect", str(plant["ply"]), "--params", str(tmp_path / "bad.json")).returncode == 2
    assert run("tune", str(folder), "--grid", "nonsense").returncode == 2


def test_evaluate_on_the_minimal_ground_truth(plant: dict, tmp_path: Path) -> None:
    scan = tmp_path / "scan.pcd"
    write_cloud(scan, plant["scene"].xyz, plant["scene"].rgb)
    sc = plant["scene"]
    lines = ["x,y,z,radius"] + [f"{c[0]:.17g},{c[1]:.17g},{c[2]:.17g},{r:.17g}"
                                for c, r in zip(sc.gt_centers, sc.gt_radii)]
    (tmp_path / "scan.gt.csv").write_text("\n".join(lines) + "\n")
    proc = run("evaluate", str(scan), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    ref = fruitcluster.evaluate(plant["det"].centers, sc.gt_centers, sc.gt_radii)
    assert (doc["total"]["tp"], doc["total"]["fp"], doc["total"]["fn"]) == (ref.tp, ref.fp, ref.fn)
    (tmp_path / "scan.gt.csv").unlink()
    proc = run("evaluate", str(scan))
    assert proc.returncode == 1 and "no ground truth" in proc.stderr


def test_version_and_defaults_in_help_follow_the_signature() -> None:
    proc = run("--version")
    assert proc.returncode == 0 and fruitcluster.__version__ in proc.stdout
    assert np.__version__ in proc.stdout
    text = " ".join(run("detect", "--help").stdout.split())
    defaults = {n: q.default for n, q in inspect.signature(fruitcluster.detect).parameters.items()
                if q.kind is q.KEYWORD_ONLY}
    for name, flag in (("delta", "--delta"), ("ra", "--ra"), ("t_min", "--t-min"), ("k", "--k"),
                       ("r", "--r"), ("min_redness", "--min-redness"), ("r_min", "--r-min")):
        value = defaults[name]
        shown = f"{value:g}" if isinstance(value, float) else str(value)
        after = text.split(f" {flag} ", 1)[1]
        assert f"(default {shown})" in after.split(" --", 1)[0], (name, shown)


# ---------------------------------------------------------------------------------- ROS


def _organised_bag(path: Path, scene: Any, kind: str) -> None:
    """Two PointCloud2 messages of an 'RGB-D camera': the scene in an organised grid with
    NaN pixels (no depth), on /camera/depth/color/points."""
    pytest.importorskip("rosbags")
    from rosbags.typesys import Stores, get_typestore

    from fruitcluster import ros

    n = len(scene.xyz)
    width = 320
    height = -(-(n + 500) // width)
    xyz = np.full((height * width, 3), np.nan, dtype=np.float32)
    rgb = np.zeros((height * width, 3), dtype=np.uint8)
    slots = np.sort(np.random.default_rng(0).choice(height * width, n, replace=False))
    xyz[slots], rgb[slots] = scene.xyz, scene.rgb
    if kind == "ros1":
        from rosbags.rosbag1 import Writer as W1

        ts = get_typestore(Stores.ROS1_NOETIC)
        writer: Any = W1(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        ts = get_typestore(Stores.ROS2_HUMBLE)
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if kind == "mcap"
                        else StoragePlugin.SQLITE3)
        ser = ts.serialize_cdr
    with writer:
        con = writer.add_connection("/camera/depth/color/points", "sensor_msgs/msg/PointCloud2",
                                    typestore=ts)
        for i in range(2):
            stamp = 1_700_000_000_000_000_000 + i * 33_000_000
            msg = ros.to_pointcloud2(xyz, rgb, frame_id="camera_color_optical_frame", stamp=stamp,
                                     height=height, typestore=ts)
            writer.write(con, stamp, ser(msg, "sensor_msgs/msg/PointCloud2"))
    return None


@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "ros1"])
def test_bag_to_csv_and_labelled_ply_in_one_command(plant: dict, tmp_path: Path, kind: str) -> None:
    pytest.importorskip("rosbags")
    bag = tmp_path / ("run.bag" if kind == "ros1" else "run")
    _organised_bag(bag, plant["scene"], kind)
    out, labels, ros_json = tmp_path / "fruit.csv", tmp_path / "fruit.ply", tmp_path / "ros.json"
    proc = run("detect", str(bag), "--topic", "/camera/depth/color/points", "--out", str(out),
               "--labels", str(labels), "--ros", str(ros_json))
    assert proc.returncode == 0, proc.stderr
    r = rows(out.read_text())
    det = plant["det"]
    # float32 coordinates in the message: the same fruit, to float32 precision
    assert len(r) == 2 * len(det)
    assert {x["frame_id"] for x in r} == {"camera_color_optical_frame"}
    assert sorted({int(x["stamp"]) for x in r}) == [1_700_000_000_000_000_000,
                                                   1_700_000_000_033_000_000]
    first = np.array([[float(x[c]) for c in "xyz"] for x in r if x["stamp"] == r[0]["stamp"]])
    assert np.abs(first - det.centers).max() < 2e-3
    assert all(x["scan"].startswith(f"{bag}#/camera/depth/color/points@1700000000.") for x in r)
    for i in range(2):
        cloud = read_cloud(tmp_path / f"fruit-{i:04d}.ply")
        assert len(cloud) == len(plant["scene"].xyz)  # the NaN pixels are not points
        assert set(np.unique(cloud.fields["fruit"])) == set(range(-1, len(det)))
    doc = json.loads(ros_json.read_text())
    pa = doc["messages"][0]["pose_array"]
    assert pa["header"]["frame_id"] == "camera_color_optical_frame"
    assert pa["header"]["stamp"] == {"sec": 1_700_000_000, "nanosec": 0}
    assert len(pa["poses"]) == len(det)
    # a topic that is not there: one line naming the bag and the topics it has
    proc = run("detect", str(bag), "--topic", "/nope")
    assert proc.returncode == 1 and "/camera/depth/color/points" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_fruit_model_fields_fill_their_columns() -> None:
    """Columns of a richer fruit model (lengths, widths, volumes, rms, axes) land in the
    documented CSV columns and in the JSON, whatever fields the model has."""
    from dataclasses import dataclass

    from fruitcluster import export
    from fruitcluster.scan import ScanResult

    @dataclass
    class Model:
        centers: np.ndarray
        radii: np.ndarray
        lengths: np.ndarray
        widths: np.ndarray
        volumes: np.ndarray
        rms: np.ndarray
        axes: np.ndarray
        n_points: np.ndarray

        def columns(self) -> dict:
            return dict(self.__dict__)

    c = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    m = Model(centers=c, radii=np.array([0.04, 0.03]), lengths=np.array([0.1, 0.09]),
              widths=np.array([0.07, 0.06]), volumes=np.array([2e-4, 1.5e-4]),
              rms=np.array([0.001, 0.002]), axes=np.array([[0, 0, 1.0], [0, 1.0, 0]]),
              n_points=np.array([120, 80]))
    res = ScanResult(source="a.ply", centers=c, potentials=np.array([5.0, 4.0]), fruits=m,  # type: ignore[arg-type]
                     frame_id="map", stamp=7)
    r = rows(export.detections_csv([res]))
    assert [float(x["length"]) for x in r] == [0.1, 0.09]
    assert [float(x["volume"]) for x in r] == [2e-4, 1.5e-4]
    assert [float(x["rms"]) for x in r] == [0.001, 0.002]
    assert [x["axis_z"] for x in r] == ["1.000000", "0.000000"]
    assert [x["frame_id"] for x in r] == ["map", "map"] and r[0]["stamp"] == "7"
    d = export.scan_json(res)["detections"][0]
    assert d["length"] == 0.1 and d["axis"] == [0.0, 0.0, 1.0] and d["refined_center"] == [0.1, 0.2, 0.3]
    empty = ScanResult(source="b.ply", centers=np.zeros((0, 3)), potentials=np.zeros(0))
    assert rows(export.scans_csv([res, empty]))[1]["n_detections"] == "0"
