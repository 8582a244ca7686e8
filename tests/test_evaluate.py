"""The paper's counting rule on hand-built cases."""

from __future__ import annotations

import numpy as np
import pytest

from fruitcluster.evaluate import Score, evaluate

GT = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.3, 0.0]])
RADII = np.array([0.04, 0.05, 0.03])


def test_one_detection_per_fruit_is_perfect() -> None:
    s = evaluate(GT + 0.01, GT, RADII)
    assert (s.tp, s.fp, s.fn) == (3, 0, 0)
    assert s.tpr == 1.0 and s.fpr == 0.0 and s.fnr == 0.0
    assert s.precision == 1.0 and s.recall == 1.0 and s.f1 == 1.0


def test_duplicate_on_one_fruit_is_a_false_positive() -> None:
    det = np.array([[0.0, 0.0, 0.03], [0.0, 0.0, -0.03], [0.2, 0.0, 0.0]])
    s = evaluate(det, GT, RADII)
    assert (s.tp, s.fp, s.fn) == (2, 1, 1)
    assert s.tpr == pytest.approx(2 / 3)
    assert s.fpr == pytest.approx(1 / 3)
    assert s.fnr == pytest.approx(1 / 3)
    assert s.precision == pytest.approx(2 / 3)
    assert s.recall == pytest.approx(2 / 3)
    assert s.f1 == pytest.approx(2 / 3)
    assert list(s.detection_fruit) == [0, 0, 1]
    assert list(s.fruit_detection) == [0, 2, -1]


def test_tolerance_boundary_is_inclusive() -> None:
    # radius 0.04 + tolerance 0.01 = 0.05 exactly (in binary: 0.05 is the sum as computed).
    edge = np.array([[0.04 + 0.01, 0.0, 0.0]])
    assert evaluate(edge, GT[:1], RADII[:1], tolerance=0.01).tp == 1
    beyond = np.array([[0.0505, 0.0, 0.0]])
    s = evaluate(beyond, GT[:1], RADII[:1], tolerance=0.01)
    assert (s.tp, s.fp, s.fn) == (0, 1, 1)
    assert evaluate(beyond, GT[:1], RADII[:1], tolerance=0.0).tp == 0


def test_far_detection_is_false_positive() -> None:
    s = evaluate(np.array([[5.0, 5.0, 5.0]]), GT, RADII)
    assert (s.tp, s.fp, s.fn) == (0, 1, 3)
    assert s.fpr == pytest.approx(1 / 3)
    assert s.precision == 0.0 and s.f1 == 0.0


def test_nearest_fruit_wins_when_two_qualify() -> None:
    # Two overlapping fruits; detection nearer fruit 1's centre counts for fruit 1 only.
    gt = np.array([[0.0, 0.0, 0.0], [0.06, 0.0, 0.0]])
    radii = np.array([0.05, 0.05])
    det = np.array([[0.04, 0.0, 0.0]])
    s = evaluate(det, gt, radii)
    assert list(s.detection_fruit) == [1]
    assert (s.tp, s.fp, s.fn) == (1, 0, 1)
    # A second detection nearer fruit 0 is then a true positive too, not a duplicate.
    s2 = evaluate(np.vstack([det, [[0.02, 0.0, 0.0]]]), gt, radii)
    assert (s2.tp, s2.fp, s2.fn) == (2, 0, 0)


def test_empty_inputs() -> None:
    s = evaluate(np.zeros((0, 3)), GT, RADII)
    assert (s.tp, s.fp, s.fn) == (0, 0, 3)
    assert s.fnr == 1.0 and s.precision == 0.0 and s.f1 == 0.0
    s = evaluate(np.ones((2, 3)), np.zeros((0, 3)), np.zeros(0))
    assert (s.tp, s.fp, s.fn) == (0, 2, 0)
    assert s.tpr == 0.0 and s.fpr == 0.0 and s.fnr == 0.0 and s.recall == 0.0
    s = evaluate([], [], [])
    assert isinstance(s, Score) and (s.tp, s.fp, s.fn) == (0, 0, 0)
    assert not any(np.isnan([s.tpr, s.fpr, s.fnr, s.precision, s.recall, s.f1]))


def test_float32_and_lists_accepted() -> None:
    s = evaluate(GT.astype(np.float32).tolist(), GT.astype(np.float32), RADII.tolist())
    assert s.tp == 3


@pytest.mark.parametrize(
    "args, name",
    [
        ((np.zeros((2, 2)), GT, RADII), "centers"),
        ((np.zeros(3), GT, RADII), "centers"),
        ((np.array([[np.nan, 0, 0]]), GT, RADII), "centers"),
        ((GT, np.zeros((3, 4)), RADII), "gt_centers"),
        ((GT, np.full((3, 3), np.inf), RADII), "gt_centers"),
        ((GT, GT, RADII[:2]), "gt_radii"),
        ((GT, GT, -RADII), "gt_radii"),
        ((GT, GT, np.array([0.04, 0.0, 0.03])), "gt_radii"),
        ((GT > 0, GT, RADII), "centers"),
        ((GT.astype(complex), GT, RADII), "centers"),
        ((GT.astype(str), GT, RADII), "centers"),
        ((GT, GT, np.array([0.1, np.nan, 0.1])), "gt_radii"),
        ((GT, GT, RADII, -0.1), "tolerance"),
        ((GT, GT, RADII, float("nan")), "tolerance"),
    ],
)
def test_bad_input_names_the_argument(args: tuple, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        evaluate(*args)


def test_wrong_type() -> None:
    with pytest.raises(TypeError, match="centers"):
        evaluate("abc", GT, RADII)
    with pytest.raises(TypeError, match="tolerance"):
        evaluate(GT, GT, RADII, tolerance="x")  # type: ignore[arg-type]


def test_report_tables_and_cli_verbs(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """run_report counts like evaluate(); the evaluate / report / scene verbs run end to end."""
    from fruitcluster.cli import main
    from fruitcluster.report import run_report
    from fruitcluster.scenes import make_scene

    s = make_scene(seed=105, resolution=0.6)
    rep = run_report([s], methods=("refined", "paper"))
    import fruitcluster as fc

    direct = fc.evaluate(fc.detect(s.xyz, s.rgb).centers, s.gt_centers, s.gt_radii)
    row = rep.results["refined"].rows[0]
    assert (row.tp, row.fp, row.fn) == (direct.tp, direct.fp, direct.fn)
    assert row.fruits == len(s.gt_centers) == row.occluded_lt50 + row.occluded_gt50
    t1 = rep.table1("refined")
    assert "Occlusion area >50%" in t1 and "| Total |" in t1
    assert rep.results["paper"].total.fp > rep.results["refined"].total.fp

    ply = tmp_path / "plant.ply"
    assert main(["scene", "--seed", "105", "--resolution", "0.6", "--out", str(ply)]) == 0
    assert ply.exists() and (tmp_path / "plant.gt.json").exists()
    capsys.readouterr()
    assert main(["evaluate", str(ply)]) == 0
    out = capsys.readouterr().out
    assert f"TP {direct.tp}, FP {direct.fp}, FN {direct.fn}" in out
    assert main(["report", str(ply), "--skip", "ransac"]) == 0
    out = capsys.readouterr().out
    assert "Table 1 (refined)" in out and "Table 1 (paper)" in out
