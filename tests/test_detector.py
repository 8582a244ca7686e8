"""fruitcluster.FruitDetector (the whole pipeline as a scikit-learn estimator scored by F1) and
SubtractiveClustering's check_estimator with its defaults."""

from __future__ import annotations

import inspect
import pickle

import numpy as np
import pytest

pytest.importorskip("sklearn")

from sklearn.base import clone  # noqa: E402
from sklearn.model_selection import GridSearchCV  # noqa: E402
from sklearn.utils.estimator_checks import check_estimator  # noqa: E402

import fruitcluster  # noqa: E402
from fruitcluster.estimator import EXPECTED_FAILED_CHECKS, SubtractiveClustering  # noqa: E402
from fruitcluster.groundtruth import GroundTruth  # noqa: E402
from fruitcluster.tuning import LabelledScan, evaluate_scans  # noqa: E402


@pytest.fixture(scope="module")
def scans() -> list:
    from fruitcluster.scenes import make_scene

    out = []
    for seed in (3, 4):
        sc = make_scene(seed=seed, resolution=0.5)
        out.append(LabelledScan(f"seed {seed}", sc.xyz, sc.rgb,
                                GroundTruth.make(sc.gt_centers, sc.gt_radii)))
    return out


def test_check_estimator_with_the_defaults() -> None:
    # every generic check passes with the defaults but the one stated (and explained) in
    # EXPECTED_FAILED_CHECKS; test_estimator.py runs all of them with ra at the data's scale
    assert set(EXPECTED_FAILED_CHECKS) == {"check_clustering"}
    assert all(len(reason) > 40 for reason in EXPECTED_FAILED_CHECKS.values())
    check_estimator(SubtractiveClustering(), expected_failed_checks=EXPECTED_FAILED_CHECKS)


def test_parameters_are_detects() -> None:
    det = {n: p.default for n, p in inspect.signature(fruitcluster.detect).parameters.items()
           if p.kind is p.KEYWORD_ONLY}
    params = fruitcluster.FruitDetector().get_params()
    assert params.pop("tolerance") == 0.01
    assert params == det
    est = fruitcluster.FruitDetector(ra=0.02, delta=35.0)
    assert clone(est).get_params() == est.get_params()
    assert pickle.loads(pickle.dumps(est)).get_params() == est.get_params()


def test_score_is_the_summed_f1(scans: list) -> None:
    est = fruitcluster.FruitDetector(ra=0.02)
    total, _ = evaluate_scans(scans, {"ra": 0.02})
    assert est.fit(scans).score(scans) == pytest.approx(total.f1)
    # y given explicitly, as GroundTruth or (centres, radii) pairs, and (xyz, rgb) pairs as X
    pairs = [(s.xyz, s.rgb) for s in scans]
    truth = [(s.truth.centers, s.truth.radii) for s in scans]
    assert est.score(pairs, truth) == pytest.approx(total.f1)
    assert est.score(pairs, [s.truth for s in scans]) == pytest.approx(total.f1)
    centres = est.predict(pairs)
    assert len(centres) == 2 and all(c.shape[1] == 3 for c in centres)
    with pytest.raises(ValueError, match="ground truth"):
        est.score(pairs)
    with pytest.raises(TypeError, match="X\\[0\\]"):
        est.fit(["not a scan"])


def test_grid_search_cv_picks_the_best_setting(scans: list) -> None:
    search = GridSearchCV(fruitcluster.FruitDetector(), {"delta": [40.0, 255.0]}, cv=2)
    search.fit(scans)
    assert search.best_params_ == {"delta": 40.0}
    scores = search.cv_results_["mean_test_score"]
    assert scores[1] == 0.0 and scores[0] > 0.5  # delta 255 leaves no fruit point
