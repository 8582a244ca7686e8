"""fruitcluster.batch: detect over several scenes on a Dask LocalCluster."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

pytest.importorskip("distributed")

import fruitcluster  # noqa: E402
from fruitcluster.batching import DETECTION_COLUMNS, SCAN_COLUMNS, run_batch  # noqa: E402
from fruitcluster.io import write_ply  # noqa: E402
from fruitcluster.scenes import make_scene  # noqa: E402


@pytest.fixture(scope="module")
def scenes() -> list[Any]:
    return [make_scene(seed=s, resolution=0.5) for s in (1, 2, 3)]


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                      dashboard_address=None) as c:
        yield c


def _inputs(tmp_path: Path, scenes: list[Any]) -> list[Any]:
    paths = []
    for i, sc in enumerate(scenes[:2]):
        p = tmp_path / f"plant{i}.ply"
        write_ply(p, sc.xyz, sc.rgb)
        paths.append(str(p))
    return paths + [(scenes[2].xyz, scenes[2].rgb)]


def _check_against_detect(result: Any, scenes: list[Any], **params: Any) -> None:
    assert set(result.detections) == set(DETECTION_COLUMNS)
    assert set(result.scans) == set(SCAN_COLUMNS)
    assert result.scans["scan"].tolist() == [0, 1, 2]
    total = 0
    for i, sc in enumerate(scenes):
        det = fruitcluster.detect(sc.xyz, sc.rgb, **params)
        rows = result.detections["scan"] == i
        got = np.column_stack([result.detections[c][rows] for c in ("x", "y", "z")])
        np.testing.assert_array_equal(got, det.centers)
        np.testing.assert_array_equal(result.detections["potential"][rows], det.potentials)
        assert result.scans["n_detections"][i] == det.centers.shape[0]
        assert result.scans["n_points"][i] == len(sc)
        assert result.scans["n_fruit_points"][i] == int(det.fruit_mask.sum())
        assert result.scans["n_inliers"][i] == int(det.inlier_mask.sum())
        assert result.scans["error"][i] == ""
        total += det.centers.shape[0]
    assert len(result) == total > 0


def test_batch_on_embedded_local_cluster(tmp_path: Path, scenes: list[Any]) -> None:
    inputs = _inputs(tmp_path, scenes)
    result = run_batch(inputs, cluster_kwargs={"n_workers": 2, "processes": False})
    _check_against_detect(result, scenes)
    assert result.scans["source"].tolist() == [inputs[0], inputs[1], "array[2]"]
    assert np.all(result.scans["seconds"] > 0)


def test_batch_on_scheduler_address_with_params(tmp_path: Path, scenes: list[Any],
                                                cluster: Any) -> None:
    inputs = _inputs(tmp_path, scenes)
    result = run_batch(inputs, scheduler=cluster.scheduler_address, delta=40.0)
    _check_against_detect(result, scenes, delta=40.0)
    assert result.params == {"delta": 40.0}


def test_batch_errors(tmp_path: Path, scenes: list[Any], cluster: Any) -> None:
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nend_header\n")
    good = _inputs(tmp_path, scenes)[:1]
    with pytest.raises(ValueError, match="broken.ply"):
        run_batch(good + [str(bad)], scheduler=cluster.scheduler_address)
    result = run_batch(good + [str(bad)], scheduler=cluster.scheduler_address, errors="record")
    assert result.scans["error"][0] == ""
    assert "broken.ply" in result.scans["error"][1]
    assert result.scans["n_detections"][1] == 0
    assert set(result.detections["scan"].tolist()) == {0}
    with pytest.raises(TypeError):
        run_batch([42], scheduler=cluster.scheduler_address)  # type: ignore[list-item]


def test_empty_batch(cluster: Any) -> None:
    result = run_batch([], scheduler=cluster.scheduler_address)
    assert len(result) == 0
    assert result.detections["x"].shape == (0,)
    assert result.scans["scan"].shape == (0,)
