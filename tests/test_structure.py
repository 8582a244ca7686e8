"""The package's structure: no import cycles, one front end, grouped parameters, result types,
one colour rule, one scan-one-file path."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

import fruitcluster as fc
from fruitcluster import _checks
from fruitcluster.params import DetectParams
from fruitcluster.ransac import detect_ransac
from fruitcluster.results import Detection, FruitModels
from fruitcluster.scan import ScanError, scan_file

PKG = Path(fc.__file__).resolve().parent


def _import_graph() -> dict[str, set[str]]:
    """Module -> fruitcluster modules it imports anywhere in its source (lazy imports too)."""
    mods: dict[str, tuple[Path, bool]] = {}
    for p in PKG.rglob("*.py"):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        mods[".".join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    graph: dict[str, set[str]] = {}
    for m, (p, is_pkg) in mods.items():
        pkg = m if is_pkg else m.rsplit(".", 1)[0]
        edges: set[str] = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    edges.add(sub if sub in mods or sub.endswith("._native") else target)
            elif isinstance(node, ast.Import):
                edges.update(a.name for a in node.names)
        graph[m] = {e for e in edges if e in mods and e != m}
    return graph


def test_no_import_cycles_lazy_ones_included() -> None:
    graph = _import_graph()
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(path[path.index(t):] + [t])
            elif t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles
    assert "fruitcluster" not in graph["fruitcluster.batching"]
    assert "fruitcluster" not in graph["fruitcluster.estimator"]
    assert "fruitcluster.pipeline" not in graph["fruitcluster.ransac"]


@pytest.fixture(scope="module")
def scene() -> object:
    from fruitcluster.scenes import default_scene

    return default_scene()


def test_methods_share_the_front_end(scene: object) -> None:
    xyz, rgb = scene.xyz, scene.rgb  # type: ignore[attr-defined]
    sub = fc.detect(xyz, rgb, r_min=0.02, r_max=0.07)
    ran = detect_ransac(xyz, rgb, iterations=50, max_failures=1)
    np.testing.assert_array_equal(sub.fruit_mask, ran.fruit_mask)
    np.testing.assert_array_equal(sub.inlier_mask, ran.inlier_mask)
    # labels only on inlier points, and only valid detection indices
    for det in (sub, ran):
        assert np.all(det.labels[~det.inlier_mask] == -1)
        assert det.labels.max() < len(det)


def test_detection_nests_the_fruit_model(scene: object) -> None:
    det = fc.detect(scene.xyz, scene.rgb)  # type: ignore[attr-defined]
    assert isinstance(det.fruits, FruitModels) and len(det.fruits) == len(det)
    assert det.radii is det.fruits.radii and det.refined_centers is det.fruits.centers
    assert det.paper_centers is det.fruits.paper_centers and det.n_points is det.fruits.n_points
    assert set(det.fruits.columns()) == {"centers", "radii", "n_points", "paper_centers",
                                         "lengths", "widths", "axes", "volumes", "rms"}
    plain = fc.detect(scene.xyz, scene.rgb, refine=False)  # type: ignore[attr-defined]
    assert plain.fruits is None and plain.radii is None and plain.paper_centers is None
    text = repr(det)
    assert len(text) < 1000 and f"({len(det)}, 3) float64" in text and "[" + str(int(det.fruit_mask.sum())) in text
    with pytest.raises(dataclasses.FrozenInstanceError):
        det.centers = det.centers  # type: ignore[misc]
    assert isinstance(det, Detection)


def test_params_are_resolved_and_round_trip(scene: object) -> None:
    det = fc.detect(scene.xyz, scene.rgb, ra=0.02)  # type: ignore[attr-defined]
    assert det.params["rb"] == pytest.approx(0.03) and det.params["ra"] == 0.02
    assert set(det.params) == set(fc.detect.__kwdefaults__)  # every keyword of detect, resolved
    again = DetectParams.from_kwargs(**det.params)
    assert again.as_dict() == det.params
    per_axis = DetectParams.from_kwargs(ra=[0.01, 0.02, 0.03])
    assert per_axis.clustering.rb == pytest.approx((0.015, 0.03, 0.045))
    with pytest.raises(TypeError, match="no_such"):
        DetectParams.from_kwargs(no_such=1)
    with pytest.raises(ValueError, match="^k: expected an integer >= 1, got 0$"):
        DetectParams.from_kwargs(k=0)


def test_one_colour_rule_for_arrays_and_files(tmp_path: Path) -> None:
    from fruitcluster.io import read_xyz, write_ply

    xyz = np.zeros((2, 3))
    with pytest.raises(ValueError, match="^rgb: expected float colours in"):
        write_ply(tmp_path / "a.ply", xyz, np.full((2, 3), 200.0))  # 0..255 floats are not guessed
    with pytest.raises(ValueError, match="^rgb: expected float colours in"):
        fc.color_filter(np.full((2, 3), 200.0))
    # a text file declares its colour type by how the numbers are written
    ints, floats = tmp_path / "i.xyz", tmp_path / "f.xyz"
    ints.write_text("0 0 0 1 0 0\n")
    floats.write_text("0 0 0 1.0 0.0 0.0\n")
    assert read_xyz(ints).rgb.tolist() == [[1, 0, 0]]  # type: ignore[union-attr]
    assert read_xyz(floats).rgb.tolist() == [[255, 0, 0]]  # type: ignore[union-attr]
    np.testing.assert_array_equal(_checks.file_colors(np.array([[0, 65535, 257]], np.uint16)), [[0, 255, 1]])
    with pytest.raises(ValueError, match="expected float values in"):
        _checks.file_colors(np.array([[0.0, 2.0, 0.0]], np.float32))


def test_scan_file_is_detect_on_the_file(tmp_path: Path, scene: object) -> None:
    from fruitcluster.io import read_cloud, write_ply

    path = tmp_path / "s.ply"
    write_ply(path, scene.xyz, scene.rgb)  # type: ignore[attr-defined]
    params = DetectParams.from_kwargs(refine=False)
    res = scan_file(path, params)
    cloud = read_cloud(path)
    det = fc.detect(cloud.xyz, cloud.rgb, refine=False)
    np.testing.assert_array_equal(res.centers, det.centers)
    assert res.n_points == len(cloud) and res.params == det.params and "read" in res.timings
    with pytest.raises(ScanError, match="missing.ply") as info:
        scan_file(tmp_path / "missing.ply", params)
    assert info.value.stage == "read" and "\n" not in str(info.value)


def test_estimator_fallback_blocks_do_not_change_results(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("sklearn")
    from fruitcluster import estimator

    x = np.random.default_rng(5).normal(size=(120, 5))
    want = estimator._subtractive_numpy(x, np.full(5, 1.0), np.full(5, 1.5), 0.15, 2.0, 1.0)
    monkeypatch.setattr(estimator, "_BLOCK_ELEMENTS", 7 * 120 * 5)  # 7 rows per block
    got = estimator._subtractive_numpy(x, np.full(5, 1.0), np.full(5, 1.5), 0.15, 2.0, 1.0)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
