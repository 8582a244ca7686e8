"""subtractive_clustering against the reference loop (tests/reference.py).

Two kinds of check:
- exact: centres and centre indices identical, potentials to 1e-9, labels identical,
  on seeds where no decision of the reference run is closer than 1e-7 (relative) to
  going the other way, so a correct float64 implementation cannot differ;
- replay: for every case (float32 too), the package's own sequence of centres is a
  valid run of the contract's loop within the contract's precision.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import fruitcluster as fc
import reference as ref
from conftest import RTOL, as_layout, blob_cloud

RAS = [0.02, (0.02, 0.03, 0.015)]
CUTOFFS = [None, 1.0, 2.5]
T_MIN = 0.15
MARGIN = 1e-7


@functools.lru_cache(maxsize=None)
def cloud(seed: int, dtype=np.float64, n: int = 600) -> np.ndarray:
    v = blob_cloud(seed, n, n_blobs=4, clutter=0.0).astype(dtype).astype(np.float64)
    v.setflags(write=False)
    return v


@functools.lru_cache(maxsize=None)
def ref_density(seed: int, dtype, ra, cutoff) -> np.ndarray:
    return ref.density(cloud(seed, dtype), ra, cutoff)


@functools.lru_cache(maxsize=None)
def ref_run(seed: int, ra, cutoff) -> ref.Clusters:
    return ref.subtractive_clustering(cloud(seed), ra=ra, t_min=T_MIN, r=0.04, cutoff=cutoff)


def check_structure(c, n: int) -> None:
    k = len(c.center_indices)
    assert c.centers.shape == (k, 3) and c.centers.dtype == np.float64
    assert c.center_indices.shape == (k,) and c.center_indices.dtype == np.int64
    assert c.potentials.shape == (k,) and c.potentials.dtype == np.float64
    assert c.labels.shape == (n,) and c.labels.dtype == np.int64
    assert np.all((c.labels >= -1) & (c.labels < k))


def check_labels(c, v, rb, rtol) -> None:
    want = ref.nearest_center_labels(v, c.centers, rb)
    amb = ref.ambiguous_labels(v, c.centers, rb, eps=max(rtol, 1e-12) * 10)
    bad = np.flatnonzero((c.labels != want) & ~amb)
    assert len(bad) == 0, f"labels differ at {bad[:5]}: got {c.labels[bad[:5]]}, want {want[bad[:5]]}"


@pytest.mark.parametrize("seed", [2, 4, 6, 9])  # seeds whose reference run is clear-cut
@pytest.mark.parametrize("ra", RAS, ids=["iso", "aniso"])
@pytest.mark.parametrize("cutoff", CUTOFFS, ids=["exact", "c1", "c2.5"])
def test_clustering_exactly_matches_reference_float64(seed, ra, cutoff, layout):
    v = cloud(seed)
    want = ref_run(seed, ra, cutoff)
    # precondition on the test data, not on the package: every decision is clear-cut
    margins = (want.min_argmax_gap, want.min_ratio_margin, want.min_r_margin)
    assert min(margins) > MARGIN, f"test data has a near-tie {margins}; pick another seed"
    assert len(want.center_indices) >= 4
    c = fc.subtractive_clustering(as_layout(v, layout), ra=ra, t_min=T_MIN, r=0.04, cutoff=cutoff)
    check_structure(c, len(v))
    np.testing.assert_array_equal(c.center_indices, want.center_indices)
    np.testing.assert_array_equal(c.centers, want.centers)
    np.testing.assert_allclose(c.potentials, want.potentials, rtol=1e-9, atol=0)
    np.testing.assert_array_equal(c.centers, v[c.center_indices])
    check_labels(c, v, 1.5 * np.broadcast_to(np.asarray(ra, float), 3), 1e-9)


@pytest.mark.parametrize("seed", [0, 1, 3, 5])
@pytest.mark.parametrize("ra", RAS, ids=["iso", "aniso"])
@pytest.mark.parametrize("cutoff", CUTOFFS, ids=["exact", "c1", "c2.5"])
@pytest.mark.parametrize("rb", [None, 0.05, (0.03, 0.045, 0.02)], ids=["rb=1.5ra", "rb", "rb-aniso"])
def test_clustering_is_a_valid_run(seed, ra, cutoff, rb, dtype):
    v = cloud(seed, dtype)
    layout = ["C", "F", "rows2", "cols", "neg"][(seed + len(str(rb))) % 5]
    c = fc.subtractive_clustering(as_layout(v, layout, dtype), ra=ra, rb=rb, t_min=T_MIN,
                                  r=0.04, cutoff=cutoff)
    check_structure(c, len(v))
    rtol = RTOL[np.dtype(dtype)]
    problems = ref.check_clustering_run(v, c.center_indices, c.potentials, ra=ra, rb=rb,
                                        t_min=T_MIN, r=0.04, cutoff=cutoff, rtol=rtol,
                                        dens=ref_density(seed, dtype, ra, cutoff))
    assert not problems, "\n".join(problems)
    np.testing.assert_array_equal(c.centers, v[c.center_indices])
    rbv = 1.5 * np.broadcast_to(np.asarray(ra, float), 3) if rb is None else rb
    check_labels(c, v, rbv, rtol)


@pytest.mark.parametrize("t_min", [0.05, 0.3, 0.6])
@pytest.mark.parametrize("r", [0.01, 0.04, 0.08])
def test_clustering_t_min_and_r(t_min, r):
    v = cloud(6)
    c = fc.subtractive_clustering(v, t_min=t_min, r=r)
    problems = ref.check_clustering_run(v, c.center_indices, c.potentials, t_min=t_min, r=r)
    assert not problems, "\n".join(problems)
    if len(c.center_indices) > 1:
        d = np.linalg.norm(c.centers[:, None] - c.centers[None], axis=-1)
        assert d[np.triu_indices(len(d), 1)].min() > r * (1 - 1e-9), "two centres within r"


def test_clustering_finds_every_well_separated_blob():
    v = blob_cloud(11, 800, n_blobs=5, clutter=0.0, min_sep=0.12)
    c = fc.subtractive_clustering(v, ra=0.02, t_min=0.3, r=0.06)
    want = ref.subtractive_clustering(v, ra=0.02, t_min=0.3, r=0.06)
    assert len(want.center_indices) >= 5
    np.testing.assert_array_equal(c.center_indices, want.center_indices)


def test_clustering_defaults():
    """rb defaults to 1.5 ra; the other defaults are the ones in the signature."""
    import inspect

    v = cloud(7)
    sig = inspect.signature(fc.subtractive_clustering).parameters
    assert sig["ra"].default == 0.02 and sig["rb"].default is None
    assert sig["r"].default == 0.04 and sig["cutoff"].default == 1.0
    t_min = sig["t_min"].default
    c = fc.subtractive_clustering(v)
    c2 = fc.subtractive_clustering(v, ra=0.02, rb=0.03, t_min=t_min, r=0.04, cutoff=1.0)
    np.testing.assert_array_equal(c.center_indices, c2.center_indices)
    np.testing.assert_array_equal(c.labels, c2.labels)
    problems = ref.check_clustering_run(v, c.center_indices, c.potentials, t_min=t_min)
    assert not problems, "\n".join(problems)


def test_first_potential_is_the_max_density():
    v = cloud(8)
    for cutoff in CUTOFFS:
        c = fc.subtractive_clustering(v, cutoff=cutoff)
        d = fc.density(v, cutoff=cutoff)
        assert c.center_indices[0] == int(np.argmax(d))
        assert c.potentials[0] == pytest.approx(d.max(), rel=1e-12)
