"""run_report's typed parameters: the shared DetectParams, each method's keywords over them."""

from __future__ import annotations

import numpy as np
import pytest

import fruitcluster as fc
from fruitcluster.params import DetectParams
from fruitcluster.report import METHODS, method_params, run_report
from fruitcluster.scenes import make_scene


def test_method_params_put_the_method_over_the_shared_parameters() -> None:
    shared = DetectParams.from_kwargs(delta=35.0, ra=0.018, min_redness=50.0)
    assert method_params(shared, "refined") == shared
    paper = method_params(shared, "paper")
    # the method's own keywords win, the others are shared; rb follows the method's ra
    want = DetectParams.from_kwargs(**{"delta": 35.0, "ra": 0.018, "min_redness": 50.0,
                                       **METHODS["paper"]})
    assert paper == want
    assert paper.clustering.rb == pytest.approx(1.5 * METHODS["paper"]["ra"])
    assert paper.refinement.min_redness == 50.0 and paper.refine is False
    # an rb given apart from ra stays
    kept = method_params(DetectParams.from_kwargs(rb=0.05), "paper")
    assert kept.clustering.rb == 0.05
    # a mapping of detect() keywords (or None) means the same as the DetectParams it makes
    assert method_params({"delta": 35.0, "ra": 0.018, "min_redness": 50.0}, "paper") == paper
    assert method_params(None, "ransac") == DetectParams(method="ransac")
    with pytest.raises(ValueError, match="methods"):
        method_params(shared, "nope")
    with pytest.raises(TypeError, match="params"):
        method_params(42, "refined")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="colour"):
        method_params({"colour": 3}, "refined")


def test_run_report_with_typed_parameters_counts_as_detect_does() -> None:
    s = make_scene(seed=105, resolution=0.5)
    shared = {"delta": 35.0, "ra": 0.018}
    rep = run_report([s], DetectParams.from_kwargs(**shared), methods=("refined", "paper"))
    for m in ("refined", "paper"):
        res = rep.results[m]
        det = fc.detect(s.xyz, s.rgb, **{**shared, **METHODS[m]})  # the keywords, merged by hand
        score = fc.evaluate(det.centers, s.gt_centers, s.gt_radii)
        row = res.rows[0]
        assert (row.tp, row.fp, row.fn) == (score.tp, score.fp, score.fn)
        assert res.params.as_dict() == det.params
        assert rep.to_json()[m]["params"] == det.params
    again = run_report([s], shared, methods=("paper",))
    assert np.array_equal([r.tp for r in again.results["paper"].rows],
                          [r.tp for r in rep.results["paper"].rows])
