"""The per-family validation harness counts as its docstring says (hand-made case, fake detector)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fruitcluster.scenes import BICOLOUR, GREEN, RED, Fruits, Scene
from fruitcluster.validation import (
    cached_scene, describe, detection_sizes, markdown, run, scene_cache_key, score_scene, select, to_json,
    total,
)


def _hand_scene() -> Scene:
    # fruits 0 and 1 touch (group 5), fruit 2 alone and less than half visible, fruit 3 green
    n = 4
    fruits = Fruits(
        centers=np.array([[0.0, 0, 0], [0.08, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]),
        radii=np.full(n, 0.05), mean_radii=np.full(n, 0.045), axes=np.tile([0.0, 0, 1], (n, 1)),
        kind=np.array([RED, BICOLOUR, RED, GREEN]), target=np.array([True, True, True, False]),
        visible_fraction=np.array([0.8, 0.7, 0.3, 0.9]), n_points=np.array([500, 400, 100, 0]),
        plant=np.zeros(n, np.int64), lengths=np.full(n, 0.10), widths=np.full(n, 0.08),
        group=np.array([5, 5, 2, 3]), cultivar=np.ones(n, np.int64))
    return Scene(xyz=np.zeros((0, 3)), rgb=np.zeros((0, 3), np.uint8), fruit_id=np.zeros(0, np.int64),
                 part=np.zeros(0, np.int64), fruits=fruits, frame="map", to_map=np.eye(4),
                 cameras=np.zeros((0, 4, 4)))


def test_hand_made_case_counts() -> None:
    s = _hand_scene()
    det = np.array([[0.005, 0, 0],    # fruit 0: its true positive, 5 mm off
                    [0.01, 0, 0],     # fruit 0 again: a second detection
                    [1.0, 0.02, 0],   # fruit 2 (less than half visible: no error counted)
                    [2.0, 0, 0],      # on the green fruit: a false positive on no counted fruit
                    [5.0, 5, 5]])     # on nothing
    lengths = np.array([0.11, 0.2, 0.1, 0.1, 0.1])
    widths = np.array([0.04, 0.2, 0.1, 0.1, 0.1])
    t = score_scene(s, det, lengths, widths)
    assert (t.n_fruits, t.tp, t.fp, t.fn) == (3, 2, 3, 1)
    assert (t.n_second, t.second_fruits, t.fp_none, t.fp_green) == (1, 1, 2, 1)
    assert (t.group_fruits, t.group_separated) == (2, 1)  # fruit 1 of the touching pair is missed
    assert t.centre_err == pytest.approx([0.005])
    assert t.length_err == pytest.approx([0.1]) and t.width_err == pytest.approx([0.5])
    r = t.row()
    assert r["tpr"] == pytest.approx(2 / 3) and r["fpr"] == pytest.approx(1.0)
    assert r["second"] == pytest.approx(1 / 3) and r["group_sep"] == pytest.approx(0.5)
    assert r["centre_mm"] == pytest.approx(5.0) and r["length_pct"] == pytest.approx(10.0)
    # no sizes: no size errors; sums over scenes add up
    t2 = score_scene(s, det[:1])
    assert t2.length_err == [] and (t2.tp, t2.fp, t2.fn) == (1, 0, 2)
    both = total({"a": t, "b": t2}).row()
    assert (both["scenes"], both["fruits"], both["tp"], both["fp"], both["fn"]) == (2, 6, 3, 3, 3)
    assert np.isnan(t2.row()["length_pct"])


def test_size_contract() -> None:
    with_fruits = SimpleNamespace(fruits=SimpleNamespace(lengths=[0.2, 0.1], widths=[0.05, 0.07]),
                                  radii=np.array([0.03, 0.03]))
    ln, wd = detection_sizes(with_fruits)
    assert ln is not None and wd is not None
    assert np.allclose(ln, [0.2, 0.1]) and np.allclose(wd, [0.05, 0.07])
    ln, wd = detection_sizes(SimpleNamespace(radii=np.array([0.03, 0.04])))
    assert ln is not None and wd is not None
    assert np.allclose(ln, [0.06, 0.08]) and np.allclose(wd, [0.06, 0.08])
    # lengths / widths on the detection itself (no ``fruits``), preferred to the radii
    ln, wd = detection_sizes(SimpleNamespace(lengths=np.array([0.2]), widths=np.array([0.05]),
                                             radii=np.array([0.03])))
    assert ln is not None and wd is not None and np.allclose(ln, [0.2]) and np.allclose(wd, [0.05])
    ln, wd = detection_sizes(SimpleNamespace(lengths=None, widths=None, radii=np.array([0.03])))
    assert ln is not None and np.allclose(ln, [0.06])
    assert detection_sizes(SimpleNamespace(radii=None)) == (None, None)
    assert detection_sizes(SimpleNamespace(fruits=None, radii=None)) == (None, None)


def test_run_with_a_perfect_detector_and_the_cache(tmp_path: Path) -> None:
    fam, seed = "bell/rgbd-single", 9102
    a = cached_scene(fam, seed, tmp_path)
    assert (tmp_path / (scene_cache_key(fam, seed) + ".npz")).exists()
    b = cached_scene(fam, seed, tmp_path)  # read back from the cache
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.rgb, b.rgb) and a.frame == b.frame
    assert np.array_equal(a.fruits.group, b.fruits.group) and np.allclose(a.to_map, b.to_map)
    g = a.gt_mask()

    def perfect(xyz: np.ndarray, rgb: np.ndarray, **kw: object) -> SimpleNamespace:
        f = a.fruits
        return SimpleNamespace(centers=f.centers[g], radii=None,
                               fruits=SimpleNamespace(lengths=f.lengths[g], widths=f.widths[g]))

    res = run(split=None, families=[fam], seeds=[seed], methods={"perfect": {}}, cache_dir=tmp_path,
              detector=perfect)
    r = res["perfect"][fam].row()
    assert r["tpr"] == 1.0 and r["fpr"] == 0.0 and r["second"] == 0.0 and r["misses"] == 0
    n_vis = int((a.fruits.visible_fraction[g] > 0.5).sum())
    assert r["n_sized"] == n_vis
    if n_vis:
        assert r["centre_mm"] == 0.0 and r["length_pct"] == 0.0 and r["width_pct"] == 0.0
    else:
        assert np.isnan(r["centre_mm"]) and np.isnan(r["length_pct"])
    if r["group_fruits"]:
        assert r["group_sep"] == 1.0
    md = markdown(res)
    assert fam in md and "| **all** |" in md and "TPR 100.0 %" in md
    js = to_json(res, split="none")
    assert js["methods"]["perfect"]["families"][fam]["rates"]["tp"] == int(g.sum())
    table = describe(select(None, [fam], [seed]), tmp_path)
    assert f"| {fam} | tuning | 1 |" in table and f"| {int(g.sum())} |" in table
    assert select("heldout", seeds=[9101]) == [(f, 9101) for f in ("pointed/rgbd-single", "conical/photo")]
    with pytest.raises(ValueError):
        run(split=None, families=[fam], detector=perfect)
    with pytest.raises(ValueError):
        run(split="validation", families=["bell/lidar"], detector=perfect)


def test_counts_add_up_for_any_detections() -> None:
    """Whatever the detections: tp + fp = K, tp + fn = fruits, fp = extra detections on fruits
    + detections on no fruit, separated group fruits <= group fruits."""
    hypothesis = pytest.importorskip("hypothesis")
    st = pytest.importorskip("hypothesis.strategies")
    s = _hand_scene()

    @hypothesis.settings(max_examples=60, deadline=None)
    @hypothesis.given(st.lists(st.tuples(st.floats(-0.2, 2.2), st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)),
                               max_size=12))
    def check(pts: list[tuple[float, float, float]]) -> None:
        det = np.array(pts, np.float64).reshape(-1, 3)
        t = score_scene(s, det, np.full(len(det), 0.1), np.full(len(det), 0.08))
        assert t.tp + t.fp == len(det) and t.tp + t.fn == t.n_fruits == 3
        assert t.fp == t.n_second + t.fp_none and t.second_fruits <= t.n_second
        assert 0 <= t.fp_green <= t.fp_none and 0 <= t.group_separated <= t.group_fruits == 2
        assert len(t.centre_err) <= t.tp and len(t.length_err) == len(t.centre_err)

    check()
