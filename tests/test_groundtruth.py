"""The minimal ground-truth formats (CSV, JSON, labelled clouds) and tuning on labelled scans."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import fruitcluster as fc
from fruitcluster import groundtruth as gt
from fruitcluster import tuning
from fruitcluster.io import CloudReadError, write_cloud


@pytest.fixture(scope="module")
def scene():
    from fruitcluster.scenes import default_scene

    return default_scene()


def test_csv_and_json_read_the_same_fruit(tmp_path: Path) -> None:
    (tmp_path / "a.gt.csv").write_text(
        "# my two peppers\nx,y,z,radius,length\n0.1,0.2,0.9,0.04,0.09\n-0.2,0.0,1.1,0.035,\n")
    (tmp_path / "a.gt.json").write_text(json.dumps(
        {"units": "cm", "fruits": [{"center": [10, 20, 90], "radius": 4, "length": 9},
                                   {"center": [-20, 0, 110], "diameter": 7}]}))
    a = gt.read_ground_truth(tmp_path / "a.gt.csv")
    b = gt.read_ground_truth(tmp_path / "a.gt.json")
    for g in (a, b):
        assert len(g) == 2
        np.testing.assert_allclose(g.centers, [[0.1, 0.2, 0.9], [-0.2, 0.0, 1.1]])
        np.testing.assert_allclose(g.radii, [0.04, 0.035])
        assert g.lengths[0] == pytest.approx(0.09) and np.isnan(g.lengths[1])
    s = a.evaluate([[0.1, 0.2, 0.93], [0.5, 0.5, 0.5]])
    assert (s.tp, s.fp, s.fn) == (1, 1, 1)
    # a bare list of fruits
    (tmp_path / "c.json").write_text(json.dumps([{"center": [0, 0, 1], "radius": 0.03}]))
    assert len(gt.read_ground_truth(tmp_path / "c.json")) == 1


def test_bad_files_say_what_is_wrong(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z\n0,0,0\n")
    with pytest.raises(CloudReadError, match="radius"):
        gt.read_ground_truth(bad)
    bad.write_text("x,y,z,radius\n0,0,0,-1\n")
    with pytest.raises(CloudReadError, match="positive"):
        gt.read_ground_truth(bad)
    bad.write_text("x,y,z,radius\n0,zero,0,0.04\n")
    with pytest.raises(CloudReadError, match="fruit 1"):
        gt.read_ground_truth(bad)
    js = tmp_path / "bad.json"
    js.write_text('{"fruits": [{"center": [0, 0], "radius": 1}]}')
    with pytest.raises(CloudReadError, match="center has 2 values"):
        gt.read_ground_truth(js)
    js.write_text('{"units": "ft", "fruits": []}')
    with pytest.raises(CloudReadError, match="units"):
        gt.read_ground_truth(js)
    with pytest.raises(CloudReadError, match="no such file"):
        gt.read_ground_truth(tmp_path / "missing.csv")


def test_table_with_scan_column(tmp_path: Path) -> None:
    (tmp_path / "ground_truth.csv").write_text(
        "scan,x,y,z,radius\np1.ply,0,0,1,0.04\np1.ply,0.2,0,1,0.04\np2,0,0,2,0.05\n")
    for name in ("p1.ply", "p2.pcd", "p3.ply"):
        (tmp_path / name).write_text("")
    table = gt.read_ground_truth_table(tmp_path / "ground_truth.csv")
    assert list(table) == ["p1.ply", "p2"] and len(table["p1.ply"]) == 2
    assert gt.find_ground_truth(tmp_path / "p2.pcd") == tmp_path / "ground_truth.csv"
    assert gt.find_ground_truth(tmp_path / "p3.ply") is None
    one = gt.read_ground_truth(tmp_path / "ground_truth.csv", scan=str(tmp_path / "p2.pcd"))
    np.testing.assert_allclose(one.centers, [[0, 0, 2]])


def test_labelled_cloud_matches_the_scene_truth(scene, tmp_path: Path) -> None:
    """Centres from the labelled points lie within 1 cm of the true centres, and every true
    fruit (bounding radius) is covered by the estimated one within 1 cm."""
    write_cloud(tmp_path / "plant.ply", scene.xyz, scene.rgb, fields={"fruit": scene.fruit_id})
    g = gt.read_ground_truth(tmp_path / "plant.ply")
    want = np.flatnonzero(scene.gt_mask())
    pos = np.searchsorted(g.ids, want)
    assert np.all(g.ids[pos] == want)
    err = np.linalg.norm(g.centers[pos] - scene.gt_centers, axis=1)
    assert err.max() < 0.01
    assert np.all(np.abs(g.radii[pos] - scene.gt_radii) < 0.01)
    # background id and float labels (as some labelling tools write)
    lab = np.where(scene.fruit_id >= 0, scene.fruit_id + 1, 0).astype(np.float32)
    g0 = gt.from_labels(scene.xyz, lab, background=0)
    np.testing.assert_array_equal(g0.ids - 1, g.ids)
    with pytest.raises(CloudReadError, match="no per-point fruit id"):
        write_cloud(tmp_path / "plain.ply", scene.xyz, scene.rgb)
        gt.read_ground_truth(tmp_path / "plain.ply")


def test_write_read_round_trip(tmp_path: Path) -> None:
    g = gt.GroundTruth.make([[0.0, 0.1, 1.0], [0.3, 0.1, 1.2]], [0.04, 0.03], lengths=[0.1, np.nan],
                            visible=[0.5, 1.0])
    for name in ("t.csv", "t.json"):
        gt.write_ground_truth(tmp_path / name, g)
        back = gt.read_ground_truth(tmp_path / name)
        np.testing.assert_array_equal(back.centers, g.centers)
        np.testing.assert_array_equal(back.radii, g.radii)
        np.testing.assert_array_equal(back.visible, g.visible)
        np.testing.assert_array_equal(np.isnan(back.lengths), np.isnan(g.lengths))


def test_saved_scene_ground_truth_is_the_counted_fruit(scene, tmp_path: Path) -> None:
    from fruitcluster.scenes import save_scene

    ply, side = save_scene(scene, tmp_path / "plant.ply")
    g = gt.read_ground_truth(side)
    np.testing.assert_array_equal(g.centers, scene.gt_centers)
    np.testing.assert_array_equal(g.radii, scene.gt_radii)
    assert gt.find_ground_truth(ply) == side


# ------------------------------------------------------------------------------ tuning


def _labelled_folder(scene, folder: Path) -> None:
    """Two labelled scans: one with a CSV beside it, one labelled per point."""
    folder.mkdir()
    write_cloud(folder / "a.ply", scene.xyz, scene.rgb)
    g = gt.GroundTruth.make(scene.gt_centers, scene.gt_radii)
    gt.write_ground_truth(folder / "a.gt.csv", g)
    write_cloud(folder / "b.ply", scene.xyz, scene.rgb, fields={"fruit": scene.fruit_id})


def test_load_and_evaluate_labelled_scans(scene, tmp_path: Path) -> None:
    _labelled_folder(scene, tmp_path / "scans")
    scans = tuning.load_labelled_scans([tmp_path / "scans"])
    assert [Path(s.name).name for s in scans] == ["a.ply", "b.ply"]
    total, per = tuning.evaluate_scans(scans)
    det = fc.detect(scene.xyz, scene.rgb)
    ref = fc.evaluate(det.centers, scene.gt_centers, scene.gt_radii)
    assert (per[0].tp, per[0].fp, per[0].fn) == (ref.tp, ref.fp, ref.fn)
    assert total.tp == per[0].tp + per[1].tp and total.fn == per[0].fn + per[1].fn
    (tmp_path / "lonely").mkdir()
    write_cloud(tmp_path / "lonely" / "c.ply", scene.xyz, scene.rgb)
    with pytest.raises(CloudReadError, match="no ground truth"):
        tuning.load_labelled_scans([tmp_path / "lonely"])


def test_grid_search_ranks_by_f1_then_closeness_to_defaults(scene, tmp_path: Path) -> None:
    _labelled_folder(scene, tmp_path / "scans")
    scans = tuning.load_labelled_scans([tmp_path / "scans"])
    grid = {"delta": [40.0, 255.0], "ra": [0.015, 0.02]}
    res = tuning.grid_search(scans, grid)
    assert len(res.trials) == 4
    f1 = [t.score.f1 for t in res.trials]
    assert f1 == sorted(f1, reverse=True)
    # delta = 255 removes every fruit point: nothing found
    assert all(t.score.tp == 0 for t in res.trials if t.params["delta"] == 255.0)
    best = res.trials[0]
    assert best.params["delta"] == 40.0 and res.best == best.params
    # each trial's total is the sum of evaluate() over the scans with those parameters
    for t in res.trials[:2]:
        total, _ = tuning.evaluate_scans(scans, t.params)
        assert (total.tp, total.fp, total.fn) == (t.score.tp, t.score.fp, t.score.fn)
    ties = [t for t in res.trials if round(t.score.f1, 9) == round(best.score.f1, 9)]
    if len(ties) > 1:  # the tie goes to the default ra
        assert best.params["ra"] == tuning.detect_defaults()["ra"]
    doc = res.to_json()
    assert doc["params"] == res.params and len(doc["trials"]) == 4
    assert "| delta=40" in res.to_markdown()
    with pytest.raises(ValueError, match="unknown detect"):
        tuning.grid_search(scans, {"deltaa": [1]})


def test_parse_grid() -> None:
    assert tuning.parse_grid(["delta=30,40", "ra=0.02:0.02:0.03,0.02", "refine=false",
                              "voxel-size=none,0.004"]) == {
        "delta": (30, 40), "ra": ((0.02, 0.02, 0.03), 0.02), "refine": (False,),
        "voxel_size": (None, 0.004)}
    with pytest.raises(ValueError, match="NAME="):
        tuning.parse_grid(["delta"])
