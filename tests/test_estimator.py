"""fruitcluster.SubtractiveClustering: scikit-learn compatibility and agreement with the core."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pytest.importorskip("sklearn")

from sklearn.base import clone  # noqa: E402
from sklearn.pipeline import make_pipeline  # noqa: E402
from sklearn.preprocessing import FunctionTransformer  # noqa: E402
from sklearn.utils.estimator_checks import check_estimator  # noqa: E402

import fruitcluster  # noqa: E402
from fruitcluster.estimator import SubtractiveClustering, _subtractive_numpy  # noqa: E402


def _blobs(seed: int = 0, n_per: int = 150) -> np.ndarray:
    """Three spherical blobs of radius ~2 cm, 15 cm apart, in metres."""
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0, 0.0], [0.15, 0.0, 0.02], [0.05, 0.14, -0.03]])
    return np.vstack([c + rng.normal(0.0, 0.008, size=(n_per, 3)) for c in centres])


def test_passes_check_estimator() -> None:
    # scikit-learn's generic checks use standardised blobs (unit scale), so the radius is set
    # to that scale; everything else is the estimator's default.
    check_estimator(SubtractiveClustering(ra=1.0))


def test_matches_the_core_function() -> None:
    x = _blobs()
    model = SubtractiveClustering(ra=0.02).fit(x)
    ref = fruitcluster.subtractive_clustering(x, ra=0.02, rb=0.03, r=0.04)
    np.testing.assert_array_equal(model.center_indices_, ref.center_indices)
    np.testing.assert_array_equal(model.cluster_centers_, ref.centers)
    np.testing.assert_array_equal(model.labels_, ref.labels)
    np.testing.assert_array_equal(model.potentials_, ref.potentials)
    assert model.n_clusters_ == ref.centers.shape[0] >= 3
    assert model.labels_.dtype == np.int64


def test_predict_on_training_data_gives_labels_and_far_points_are_noise() -> None:
    x = _blobs(1)
    model = SubtractiveClustering(ra=0.02).fit(x)
    np.testing.assert_array_equal(model.predict(x), model.labels_)
    far = np.array([[5.0, 5.0, 5.0]])
    assert model.predict(far).tolist() == [-1]
    np.testing.assert_array_equal(model.fit_predict(x), model.labels_)


def test_numpy_fallback_agrees_with_core_in_3d() -> None:
    """The >3-feature NumPy path, given 3-D data plus a constant column, finds what the Rust
    core finds on the 3-D data."""
    x = _blobs(2, n_per=60)
    x4 = np.hstack([x, np.full((x.shape[0], 1), 7.0)])
    for cutoff in (None, 1.0):
        core = SubtractiveClustering(ra=0.02, cutoff=cutoff).fit(x)
        wide = SubtractiveClustering(ra=0.02, cutoff=cutoff).fit(x4)
        np.testing.assert_array_equal(wide.center_indices_, core.center_indices_)
        np.testing.assert_allclose(wide.potentials_, core.potentials_, rtol=1e-9)
        np.testing.assert_array_equal(wide.labels_, core.labels_)


def test_numpy_fallback_rules() -> None:
    # two points 1 apart with ra large: one centre (the second is within r), lowest index wins
    x = np.array([[0.0, 0, 0, 0], [1.0, 0, 0, 0]])
    idx, pot = _subtractive_numpy(x, np.full(4, 10.0), np.full(4, 15.0), 0.0, 2.0, None)
    assert idx.tolist() == [0]
    np.testing.assert_allclose(pot, [1.0 + np.exp(-(1 / 5.0) ** 2)])


def test_lower_dimensional_data_is_padded() -> None:
    x = _blobs(3)[:, :2]
    model = SubtractiveClustering(ra=0.02).fit(x)
    assert model.cluster_centers_.shape[1] == 2
    ref = fruitcluster.subtractive_clustering(np.hstack([x, np.zeros((x.shape[0], 1))]),
                                              ra=0.02, rb=0.03, r=0.04)
    np.testing.assert_array_equal(model.center_indices_, ref.center_indices)


def test_params_clone_pickle_and_pipeline() -> None:
    model = SubtractiveClustering(ra=(0.02, 0.02, 0.03), t_min=0.2)
    assert model.get_params() == {"ra": (0.02, 0.02, 0.03), "rb": None, "t_min": 0.2,
                                  "r": None, "cutoff": 1.0, "allow_large": False}
    model.set_params(r=0.05)
    assert clone(model).get_params()["r"] == 0.05
    x = _blobs(4)
    fitted = model.fit(x)
    again = pickle.loads(pickle.dumps(fitted))
    np.testing.assert_array_equal(again.predict(x), fitted.labels_)
    # a pipeline that converts centimetres to metres first
    pipe = make_pipeline(FunctionTransformer(lambda a: a / 100.0), SubtractiveClustering())
    labels = pipe.fit_predict(x * 100.0)
    np.testing.assert_array_equal(labels, SubtractiveClustering().fit(x * 100.0 / 100.0).labels_)


def test_bad_parameters_raise_value_error() -> None:
    x = _blobs(5, n_per=10)
    for bad in ({"ra": -1.0}, {"ra": (0.1, 0.1)}, {"r": 0.0}, {"cutoff": -2.0}):
        with pytest.raises(ValueError):
            SubtractiveClustering(**bad).fit(x)  # type: ignore[arg-type]


def test_exported_lazily_from_the_package() -> None:
    import subprocess
    import sys

    assert fruitcluster.SubtractiveClustering is SubtractiveClustering
    from fruitcluster.batching import run_batch

    assert fruitcluster.batch is run_batch
    # importing fruitcluster loads none of the optional dependencies
    code = ("import sys, fruitcluster; "
            "print(sorted(m for m in ('sklearn', 'distributed', 'dask', 'matplotlib', 'laspy', "
            "'open3d') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.strip()
    assert out == "[]"
