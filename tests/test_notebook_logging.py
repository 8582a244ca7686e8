"""What a notebook or a paper needs: short reprs and HTML views of results, the library's
decisions on the 'fruitcluster' logger, and figure options (title, size, font, views, dpi,
ground truth above the detections)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pytest

import fruitcluster as fc


@pytest.fixture(scope="module")
def scene() -> Any:
    from fruitcluster.scenes import make_scene

    return make_scene(seed=6, resolution=0.4)


def test_short_repr_and_html_view(scene: Any) -> None:
    det = fc.detect(scene.xyz, scene.rgb)
    assert len(repr(det)) < 1000 and "array(" not in repr(det)
    html = det._repr_html_()
    assert html.startswith("<div>") and f"Detection: {len(det)} fruits" in html
    assert html.count("<tr>") >= min(len(det), 10) + 1
    assert f"{det.centers[0, 0]:.4f}" in html
    for obj in (det.fruits, fc.evaluate(det.centers, scene.gt_centers, scene.gt_radii),
                fc.subtractive_clustering(scene.xyz[:2000], ra=0.02)):
        assert obj._repr_html_().startswith("<div><strong>")


def test_decisions_are_logged(scene: Any, caplog: pytest.LogCaptureFixture) -> None:
    xyz = scene.xyz.copy()
    xyz[:7] = np.nan
    with caplog.at_level(logging.DEBUG, logger="fruitcluster"):
        fc.detect(xyz, scene.rgb, drop_invalid=True, voxel_size=None, alpha=None)
    text = caplog.text
    assert "dropped 7 of" in text
    assert "voxel down-sampling skipped" in text and "outlier removal skipped" in text
    assert "refinement:" in text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="fruitcluster"):
        fc.detect(scene.xyz, scene.rgb, delta=255.0)
    assert "kept no point" in caplog.text
    # nothing reaches the root logger's handlers unless the user configures logging
    assert logging.getLogger("fruitcluster").handlers == []


def test_plot_options_for_a_paper_figure(scene: Any, tmp_path: Any) -> None:
    pytest.importorskip("matplotlib")
    from fruitcluster.plotting import plot_detections

    det = fc.detect(scene.xyz, scene.rgb)
    out = tmp_path / "fig.png"
    fig = plot_detections(scene.xyz, scene.rgb, det.centers, gt_centers=scene.gt_centers,
                          title="Plant 6", figsize=(3.5, 3.0), fontsize=7, views=("front",),
                          legend=False, out=out, dpi=200, up="z")
    assert tuple(fig.get_size_inches()) == (3.5, 3.0)
    assert fig._suptitle is not None and fig._suptitle.get_text() == "Plant 6"
    assert len(fig.axes) == 1 and fig.axes[0].get_title() == "front view"
    assert fig.axes[0].title.get_fontsize() == pytest.approx(7 * 1.2)  # 'large' of base 7
    assert not fig.legends
    coll = fig.axes[0].collections
    gt = [c for c in coll if c.get_label() == "ground truth"][0]
    crosses = [c for c in coll if str(c.get_label()).startswith("detections")][0]
    assert gt.get_zorder() > crosses.get_zorder()
    from PIL import Image

    with Image.open(out) as im:
        assert im.size == (700, 600)
    with pytest.raises(ValueError, match="views"):
        plot_detections(scene.xyz, scene.rgb, views=("side",))
