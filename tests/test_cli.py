"""The ``fruitcluster`` command, run in subprocesses (the console script and ``python -m``)."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import fruitcluster
from fruitcluster.io import read_ply, write_ply
from fruitcluster.scenes import make_scene, save_scene

SCRIPT = shutil.which("fruitcluster", path=os.path.dirname(sys.executable))


def run(*args: str, cwd: Path | None = None, module: bool = True
        ) -> subprocess.CompletedProcess[str]:
    """Run the CLI; ``module`` picks ``python -m fruitcluster`` over the console script."""
    cmd = [sys.executable, "-m", "fruitcluster"] if module or SCRIPT is None else [SCRIPT]
    return subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=300,
                          cwd=cwd)


def expected_csv(centers: np.ndarray) -> str:
    """The x,y,z columns the detections CSV must hold (6 decimals), with its header."""
    rows = "".join(f"{x:.6f},{y:.6f},{z:.6f}\n" for x, y, z in centers)
    return "x,y,z\n" + rows


def xyz_columns(csv_text: str) -> str:
    """The first three columns of a detections CSV (header included): the contract's x,y,z."""
    return "".join(",".join(line.split(",")[:3]) + "\n" for line in csv_text.splitlines())


def scan_column(csv_text: str) -> list[str]:
    import csv as _csv
    import io as _io

    return [row["scan"] for row in _csv.DictReader(_io.StringIO(csv_text))]


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Three small plant scans saved as binary PLY (with .gt.json), one also as ASCII PLY."""
    root = tmp_path_factory.mktemp("scans")
    folder = root / "row"
    folder.mkdir()
    paths = []
    for seed in (1, 2, 3):
        sc = make_scene(seed=seed, resolution=0.5)
        p, _ = save_scene(sc, folder / f"plant{seed}.ply")
        paths.append(p)
    text = root / "plant1_ascii.ply"
    save_scene(make_scene(seed=1, resolution=0.5), text, text=True)
    return {"root": root, "folder": folder, "paths": paths, "ascii": text}


def _one_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


# --------------------------------------------------------------------------- contract


def test_detect_prints_the_contract_csv(scans: dict[str, Any]) -> None:
    path = scans["paths"][0]
    cloud = read_ply(path)
    det = fruitcluster.detect(cloud.xyz, cloud.require_rgb())
    assert len(det) > 0
    for module in (False, True):
        proc = run("detect", str(path), module=module)
        assert proc.returncode == 0, proc.stderr
        assert xyz_columns(proc.stdout) == expected_csv(det.centers)
        assert scan_column(proc.stdout) == [str(path)] * len(det)
        assert proc.stderr == ""


def test_detect_ascii_ply_gives_the_same_rows(scans: dict[str, Any]) -> None:
    binary = run("detect", str(scans["paths"][0]))
    text = run("detect", str(scans["ascii"]))
    assert text.returncode == 0, text.stderr
    assert xyz_columns(text.stdout) == xyz_columns(binary.stdout)


def test_detect_out_file(scans: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "centers.csv"
    proc = run("detect", str(scans["paths"][0]), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    assert out.read_text() == run("detect", str(scans["paths"][0])).stdout
    assert oct(out.stat().st_mode & 0o777) != oct(0o600)  # normal permissions, not mkstemp's


@pytest.mark.parametrize("case", ["missing", "truncated", "garbage", "no_colour", "nan"])
def test_bad_input_one_line_and_no_output(case: str, scans: dict[str, Any],
                                          tmp_path: Path) -> None:
    src = scans["paths"][0]
    bad = tmp_path / f"{case}.ply"
    if case == "truncated":
        bad.write_bytes(src.read_bytes()[:-1000])
    elif case == "garbage":
        bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1e12\nend_header\n")
    elif case == "no_colour":
        write_ply(bad, read_ply(src).xyz)
    elif case == "nan":
        cloud = read_ply(src)
        xyz = cloud.xyz.copy()
        xyz[5] = np.nan
        write_ply(bad, xyz, cloud.rgb)
    out = tmp_path / "out.csv"
    proc = run("detect", str(bad), "--out", str(out))
    assert proc.returncode == 1
    line = _one_line(proc.stderr)
    assert str(bad) in line
    assert "Traceback" not in proc.stderr
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ([bad.name] if case != "missing"
                                                          else [])
    if case == "truncated":  # an existing output file is left untouched
        out.write_text("keep me\n")
        assert run("detect", str(bad), "--out", str(out)).returncode == 1
        assert out.read_text() == "keep me\n"


def test_nan_points_are_accepted_with_drop_invalid(scans: dict[str, Any],
                                                   tmp_path: Path) -> None:
    cloud = read_ply(scans["paths"][0])
    xyz = cloud.xyz.copy()
    xyz[0] = np.nan
    path = tmp_path / "holes.ply"
    write_ply(path, xyz, cloud.rgb)
    proc = run("detect", str(path), "--drop-invalid")
    assert proc.returncode == 0, proc.stderr
    det = fruitcluster.detect(xyz, cloud.rgb, drop_invalid=True)
    assert xyz_columns(proc.stdout) == expected_csv(det.centers)


# --------------------------------------------------------------------------- many files


def test_detect_folder_csv_and_progress(scans: dict[str, Any]) -> None:
    proc = run("detect", str(scans["folder"]), "--progress", "--jobs", "2")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("x,y,z,scan,")  # the same schema as for one scan
    expected = []
    for p in scans["paths"]:
        cloud = read_ply(p)
        det = fruitcluster.detect(cloud.xyz, cloud.require_rgb())
        expected += [f"{p},{x:.6f},{y:.6f},{z:.6f}" for x, y, z in det.centers]
    got = [f"{s},{xyz}" for s, xyz in zip(scan_column(proc.stdout),
                                          xyz_columns(proc.stdout).splitlines()[1:])]
    assert got == expected
    assert "3/3" in proc.stderr and "detect" in proc.stderr  # the tqdm bar


def test_detect_many_files_json(scans: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "all.json"
    files = [str(p) for p in scans["paths"][:2]]
    proc = run("detect", *files, "--json", "--out", str(out), "--ra", "0.025", "--t-min", "0.2")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["format"] == "fruitcluster-detections/1" and doc["units"] == "m"
    assert doc["params"]["ra"] == 0.025 and doc["params"]["t_min"] == 0.2
    assert [s["source"] for s in doc["scans"]] == files
    for scan, path in zip(doc["scans"], files):
        cloud = read_ply(path)
        det = fruitcluster.detect(cloud.xyz, cloud.require_rgb(), ra=0.025, t_min=0.2)
        got = np.array([d["center"] for d in scan["detections"]]).reshape(-1, 3)
        np.testing.assert_array_equal(got, det.centers)
        assert scan["n_detections"] == len(det)
        assert scan["counts"]["fruit"] == int(det.fruit_mask.sum())
        assert scan["counts"]["input"] == len(cloud)
        assert {"read", "clustering"} <= set(scan["timings"])
        if getattr(det, "radii", None) is not None:
            assert all("radius" in d and "refined_center" in d for d in scan["detections"])


def test_keep_going_and_fail_fast(scans: dict[str, Any], tmp_path: Path) -> None:
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"not a point cloud")
    good = str(scans["paths"][0])
    out = tmp_path / "rows.csv"
    proc = run("detect", good, str(bad), "--out", str(out))
    assert proc.returncode == 1
    assert "broken.ply" in _one_line(proc.stderr)
    assert not out.exists()
    proc = run("detect", good, str(bad), "--keep-going", "--out", str(out))
    assert proc.returncode == 3
    assert "broken.ply" in _one_line(proc.stderr)
    rows = out.read_text()
    assert rows.startswith("x,y,z,scan,") and len(rows.splitlines()) > 1
    assert set(scan_column(rows)) == {good}


def test_empty_folder_is_an_input_error(tmp_path: Path) -> None:
    proc = run("detect", str(tmp_path))
    assert proc.returncode == 1
    assert "no point-cloud files" in _one_line(proc.stderr)


def test_detection_parameters_are_passed(scans: dict[str, Any]) -> None:
    # no colour passes R - G > 255, so nothing is detected
    proc = run("detect", str(scans["paths"][0]), "--delta", "255")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("x,y,z,") and len(proc.stdout.splitlines()) == 1
    # the paper's method as published, with per-axis radii
    proc = run("detect", str(scans["paths"][0]), "--no-refine", "--ra", "0.02,0.02,0.025",
               "--voxel-size", "none")
    assert proc.returncode == 0, proc.stderr
    cloud = read_ply(scans["paths"][0])
    det = fruitcluster.detect(cloud.xyz, cloud.require_rgb(), refine=False,
                              ra=(0.02, 0.02, 0.025), voxel_size=None)
    assert xyz_columns(proc.stdout) == expected_csv(det.centers)


def test_other_formats(scans: dict[str, Any], tmp_path: Path) -> None:
    cloud = read_ply(scans["paths"][0])
    reference = run("detect", str(scans["paths"][0])).stdout
    for ext in ("pcd", "npz", "xyz"):
        path = tmp_path / f"plant.{ext}"
        fruitcluster.io.write_cloud(path, cloud.xyz, cloud.rgb)
        proc = run("detect", str(path))
        assert proc.returncode == 0, proc.stderr
        if ext != "pcd":
            assert xyz_columns(proc.stdout) == xyz_columns(reference)
            continue
        # PCD stores float32 coordinates (points move by up to ~6e-8 m): the same fruits, the
        # centres of the iteratively fitted bodies within a millimetre
        got, want = (np.loadtxt(io.StringIO(xyz_columns(t)), delimiter=",", skiprows=1, ndmin=2)
                     for t in (proc.stdout, reference))
        assert got.shape == want.shape
        np.testing.assert_allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-3)


# --------------------------------------------------------------------------- usage


def test_usage_errors_exit_2() -> None:
    assert run().returncode == 2
    proc = run("detect")
    assert proc.returncode == 2 and "usage:" in proc.stderr
    assert run("detect", "x.ply", "--no-such-option").returncode == 2
    assert run("detect", "x.ply", "--ra", "a,b").returncode == 2
    assert run("frobnicate").returncode == 2


def test_help_documents_exit_codes() -> None:
    for args in ((), ("detect",), ("plot",)):
        proc = run(*args, "--help")
        assert proc.returncode == 0
        assert "exit status:" in proc.stdout
        for code in ("0", "1", "2", "3"):
            assert f"\n  {code} " in proc.stdout


# --------------------------------------------------------------------------- plot, demo


def test_plot_writes_a_png(scans: dict[str, Any], tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    fig = tmp_path / "fig.png"
    proc = run("plot", str(scans["paths"][0]), "--out", str(fig), "--dpi", "60")
    assert proc.returncode == 0, proc.stderr
    data = fig.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # without a ground-truth side file there is no known up: the command says so
    plain = tmp_path / "plain.ply"
    shutil.copy(scans["paths"][0], plain)
    proc = run("plot", str(plain), "--out", str(tmp_path / "p.png"), "--dpi", "40")
    assert proc.returncode == 0 and "--up" in proc.stderr
    proc = run("plot", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "m.png"))
    assert proc.returncode == 1 and not (tmp_path / "m.png").exists()


def test_view_basis_follows_given_axes() -> None:
    from fruitcluster.plotting import view_basis

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * np.array([0.1, 0.02, 0.5])  # tall along z, thin along y
    b = view_basis(pts, up="z", forward="y")
    np.testing.assert_allclose(b.vertical, [0, 0, 1])
    np.testing.assert_allclose(b.forward, [0, 1, 0])
    np.testing.assert_allclose(b.horizontal, [1, 0, 0], atol=1e-12)  # y x z = x: right-handed
    cam = view_basis(pts @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]).T, up="-y")
    np.testing.assert_allclose(cam.vertical, [0, -1, 0])
    assert abs(cam.forward[2]) > 0.99  # the thin direction is the depth


def test_demo_runs() -> None:
    proc = run("demo")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[1] == "x,y,z"
    assert "detections:" in proc.stdout


def test_folder_ignores_result_tables(scans: dict[str, Any], tmp_path: Path) -> None:
    folder = tmp_path / "mixed"
    folder.mkdir()
    shutil.copy(scans["paths"][0], folder / "plant.ply")
    (folder / "centers.csv").write_text("x,y,z\n0.1,0.2,0.3\n")
    (folder / "notes.txt").write_text("scanned on Monday\n")
    proc = run("detect", str(folder))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("x,y,z,scan,") and len(proc.stdout.splitlines()) > 1
    assert set(scan_column(proc.stdout)) == {str(folder / "plant.ply")}


def test_plot_takes_up_and_viewing_direction_from_a_camera_frame_scene(tmp_path: Path) -> None:
    from fruitcluster.cli import _ground_truth

    path, _ = save_scene(make_scene(seed=4, resolution=0.3, frame="camera"), tmp_path / "c.ply")
    gt, up, forward = _ground_truth(str(path), "auto")
    assert gt is not None and gt[0].shape[1] == 3 and len(gt[0]) == len(gt[1])
    assert up[1] < -0.9  # camera y points down, so up is about -y
    assert forward[2] / np.linalg.norm(forward) > 0.9  # the cameras look along +z
    assert _ground_truth(str(path), "none") == (None, None, None)


def test_convert_between_formats(scans: dict[str, Any], tmp_path: Path) -> None:
    src = scans["paths"][0]
    cloud = read_ply(src)
    pcd, ply = tmp_path / "a.pcd", tmp_path / "b.ply"
    assert run("convert", str(src), str(pcd), "--double").returncode == 0
    proc = run("convert", str(pcd), str(ply), "--ascii")
    assert proc.returncode == 0, proc.stderr
    assert b"format ascii" in ply.read_bytes()[:40]
    back = read_ply(ply)
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    np.testing.assert_array_equal(back.rgb, cloud.rgb)
    proc = run("convert", str(src), str(tmp_path / "c.obj"))
    assert proc.returncode == 1 and "extension" in _one_line(proc.stderr)
    assert not (tmp_path / "c.obj").exists()
    assert run("convert", str(tmp_path / "none.ply"), str(tmp_path / "d.ply")).returncode == 1
