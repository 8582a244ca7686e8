"""Issue 6, validation: every public function rejects bad input with a ValueError or
TypeError whose message names the offending argument -- never a crash, a hang, a
PanicException or a silently wrong result.

The cases are a table (BAD) so the count is reported by test_bad_input_count.
"""

from __future__ import annotations

import numpy as np
import pytest

import fruitcluster as fc
from conftest import blob_cloud

N = 50
XYZ = blob_cloud(0, N)
RGB = np.random.default_rng(0).integers(0, 256, (N, 3), dtype=np.uint8)


def with_value(a: np.ndarray, value, row: int = 7, col: int = 1) -> np.ndarray:
    b = a.astype(np.float64 if a.dtype.kind != "f" else a.dtype, copy=True)
    b[row, col] = value
    return b


# Bad xyz values: (id, value). Each must give ValueError/TypeError naming "xyz".
BAD_XYZ = [
    ("shape(N,2)", XYZ[:, :2]),
    ("shape(N,4)", np.hstack([XYZ, XYZ[:, :1]])),
    ("shape(N,)", XYZ[:, 0]),
    ("shape(3N,)", XYZ.reshape(-1)),
    ("shape(N,3,1)", XYZ[:, :, None]),
    ("shape(3,N)", np.ascontiguousarray(XYZ.T)),
    ("0-d", np.float64(0.1)),
    ("shape(1,1)", np.zeros((1, 1))),
    ("nan", with_value(XYZ, np.nan)),
    ("+inf", with_value(XYZ, np.inf)),
    ("-inf", with_value(XYZ, -np.inf, row=0, col=0)),
    ("nan-last", with_value(XYZ, np.nan, row=N - 1, col=2)),
    ("nan-f32", with_value(XYZ.astype(np.float32), np.nan)),
    ("inf-f32", with_value(XYZ.astype(np.float32), np.inf)),
    ("nan-strided", with_value(np.asfortranarray(XYZ), np.nan, row=6)[::2]),
    ("int64", (XYZ * 1000).astype(np.int64)),
    ("int32", (XYZ * 1000).astype(np.int32)),
    ("uint8", (XYZ * 100).astype(np.uint8)),
    ("float16", XYZ.astype(np.float16)),
    ("bool", XYZ > 0.1),
    ("complex", XYZ.astype(np.complex128)),
    ("str-dtype", XYZ.astype(str)),
    ("object-dtype", XYZ.astype(object)),
    ("list-of-str", [["a", "b", "c"]] * 3),
    ("None", None),
    ("str", "points.ply"),
    ("dict", {"x": 1}),
    ("ragged-list", [[0.0, 0.0, 0.0], [1.0, 2.0]]),
]

BAD_RGB = [
    ("shape(N,2)", RGB[:, :2]),
    ("shape(N,4)", np.hstack([RGB, RGB[:, :1]])),
    ("shape(N,)", RGB[:, 0]),
    ("float>1", np.full((N, 3), 1.5)),
    ("float<0", with_value(RGB / 255.0, -0.1)),
    ("float-255-scale", RGB.astype(np.float64)),  # floats on the 0..255 scale: outside [0, 1]
    ("float32>1", np.full((N, 3), 2.0, dtype=np.float32)),
    ("nan", with_value(RGB / 255.0, np.nan)),
    ("inf", with_value(RGB / 255.0, np.inf)),
    ("int16-300", np.full((N, 3), 300, dtype=np.int16)),
    ("int64", RGB.astype(np.int64)),
    ("int8-negative", np.full((N, 3), -5, dtype=np.int8)),
    ("complex", RGB.astype(np.complex128)),
    ("str-dtype", RGB.astype(str)),
    ("list-of-str", [["r", "g", "b"]] * N),
    ("None", None),
]

BAD_K = [("0", 0), ("-1", -1), ("-100", -100), ("1.5", 1.5), ("str", "16"), ("None", None),
         ("nan", float("nan")), ("list", [16])]
BAD_RADIUS = [("0", 0.0), ("-0.02", -0.02), ("nan", float("nan")), ("inf", float("inf")),
              ("str", "0.02"), ("list-of-str", ["a", "b", "c"])]
BAD_RADIUS3 = [("len2", (0.02, 0.02)), ("len4", (0.02,) * 4), ("zero-axis", (0.02, 0.0, 0.02)),
               ("neg-axis", (0.02, 0.02, -0.01)), ("nan-axis", (np.nan, 0.02, 0.02)),
               ("inf-axis", (0.02, np.inf, 0.02)), ("2d", np.full((3, 3), 0.02))]
BAD_CUTOFF = [("0", 0.0), ("-1", -1.0), ("nan", float("nan")), ("str", "1")]
BAD_FLOAT = [("nan", float("nan")), ("str", "x"), ("None", None)]


def _cases():
    """(id, callable, argument name) for every bad input."""
    cases = []

    def add(fid, fn, name):
        cases.append(pytest.param(fn, name, id=fid))

    xyz_funcs = {
        "knn_mean_distance": lambda x: fc.knn_mean_distance(x),
        "remove_outliers": lambda x: fc.remove_outliers(x),
        "remove_outliers_1s": lambda x: fc.remove_outliers(x, two_sided=False),
        "density": lambda x: fc.density(x),
        "density_exact": lambda x: fc.density(x, cutoff=None),
        "subtractive_clustering": lambda x: fc.subtractive_clustering(x),
        "voxel_downsample": lambda x: fc.voxel_downsample(x, 0.01),
        "detect": lambda x: fc.detect(x, RGB),
    }
    for fname, f in xyz_funcs.items():
        for vid, v in BAD_XYZ:
            add(f"{fname}-xyz-{vid}", (lambda f=f, v=v: f(v)), "xyz")
    for vid, v in BAD_RGB:
        add(f"color_filter-rgb-{vid}", (lambda v=v: fc.color_filter(v)), "rgb")
        add(f"detect-rgb-{vid}", (lambda v=v: fc.detect(XYZ, v)), "rgb")
    for vid, v in BAD_FLOAT:
        add(f"color_filter-delta-{vid}", (lambda v=v: fc.color_filter(RGB, delta=v)), "delta")
    for vid, v in BAD_K:
        add(f"knn_mean_distance-k-{vid}", (lambda v=v: fc.knn_mean_distance(XYZ, k=v)), "k")
        add(f"remove_outliers-k-{vid}", (lambda v=v: fc.remove_outliers(XYZ, k=v)), "k")
        add(f"detect-k-{vid}", (lambda v=v: fc.detect(XYZ, RGB, k=v)), "k")
    for vid, v in BAD_FLOAT:
        add(f"remove_outliers-alpha-{vid}", (lambda v=v: fc.remove_outliers(XYZ, alpha=v)), "alpha")
    for vid, v in BAD_RADIUS + BAD_RADIUS3:
        add(f"density-ra-{vid}", (lambda v=v: fc.density(XYZ, ra=v)), "ra")
        add(f"density_exact-ra-{vid}", (lambda v=v: fc.density(XYZ, ra=v, cutoff=None)), "ra")
        add(f"subtractive_clustering-ra-{vid}", (lambda v=v: fc.subtractive_clustering(XYZ, ra=v)), "ra")
        add(f"subtractive_clustering-rb-{vid}", (lambda v=v: fc.subtractive_clustering(XYZ, rb=v)), "rb")
        add(f"detect-ra-{vid}", (lambda v=v: fc.detect(XYZ, RGB, ra=v)), "ra")
    for vid, v in BAD_RADIUS:
        add(f"subtractive_clustering-r-{vid}", (lambda v=v: fc.subtractive_clustering(XYZ, r=v)), "r")
        add(f"voxel_downsample-voxel_size-{vid}", (lambda v=v: fc.voxel_downsample(XYZ, v)), "voxel_size")
        if vid != "0":  # detect(voxel_size=0) may mean "no down-sampling"
            add(f"detect-voxel_size-{vid}", (lambda v=v: fc.detect(XYZ, RGB, voxel_size=v)), "voxel_size")
    for vid, v in BAD_CUTOFF:
        add(f"density-cutoff-{vid}", (lambda v=v: fc.density(XYZ, cutoff=v)), "cutoff")
        add(f"subtractive_clustering-cutoff-{vid}",
            (lambda v=v: fc.subtractive_clustering(XYZ, cutoff=v)), "cutoff")
    for vid, v in BAD_FLOAT:
        add(f"subtractive_clustering-t_min-{vid}",
            (lambda v=v: fc.subtractive_clustering(XYZ, t_min=v)), "t_min")
    # evaluate
    gt = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2]])
    rad = np.array([0.04, 0.04])
    # evaluate may convert real numbers of any dtype; values that are not real numbers are bad
    lenient = {"int64", "int32", "uint8", "float16", "object-dtype"}
    for vid, v in BAD_XYZ:
        if vid in lenient:
            continue
        add(f"evaluate-centers-{vid}", (lambda v=v: fc.evaluate(v, gt, rad)), "centers")
        add(f"evaluate-gt_centers-{vid}", (lambda v=v: fc.evaluate(XYZ, v, rad)), "gt_centers")
    for vid, v in [("len1", [0.04]), ("len3", [0.04] * 3), ("zero", [0.04, 0.0]),
                   ("negative", [0.04, -0.04]), ("nan", [0.04, np.nan]), ("inf", [np.inf, 0.04]),
                   ("2d", np.full((2, 2), 0.04)), ("str", ["a", "b"]), ("None", None)]:
        add(f"evaluate-gt_radii-{vid}", (lambda v=v: fc.evaluate(XYZ, gt, v)), "gt_radii")
    for vid, v in [("nan", float("nan")), ("str", "0.01"), ("None", None)]:
        add(f"evaluate-tolerance-{vid}", (lambda v=v: fc.evaluate(XYZ, gt, rad, tolerance=v)), "tolerance")
    # mismatched lengths
    add("detect-mismatched-rgb-short", lambda: fc.detect(XYZ, RGB[:-1]), "rgb")
    add("detect-mismatched-rgb-long", lambda: fc.detect(XYZ[:-1], RGB), "rgb")
    add("detect-mismatched-empty", lambda: fc.detect(XYZ, RGB[:0]), "rgb")
    return cases


BAD = _cases()


def test_bad_input_count():
    print(f"\n{len(BAD)} bad inputs are tried across the public functions")
    assert len(BAD) >= 300


@pytest.mark.timeout(30)
@pytest.mark.parametrize("call,name", BAD)
def test_bad_input_raises_naming_the_argument(call, name):
    with pytest.raises((ValueError, TypeError)) as info:
        call()
    assert not isinstance(info.value, MemoryError)
    msg = str(info.value)
    assert name in msg, f"message does not name {name!r}: {msg!r}"
    assert len(msg) < 2000, "message should be short, not a dump of the input"


# ------------------------------------------------------------ good inputs stay accepted
GOOD_XYZ = [
    ("list-of-lists", XYZ.tolist()),
    ("tuple-rows", tuple(map(tuple, XYZ.tolist()))),
    ("f32-F", np.asfortranarray(XYZ.astype(np.float32))),
    ("readonly", np.require(XYZ, requirements="C").copy()),
    ("big-endian", XYZ.astype(">f8")),
]


@pytest.mark.parametrize("vid,value", GOOD_XYZ, ids=[g[0] for g in GOOD_XYZ])
def test_array_likes_of_float_are_accepted(vid, value):
    if vid == "readonly":
        value.setflags(write=False)
    np.testing.assert_allclose(fc.density(value), fc.density(XYZ), rtol=1e-4)
    np.testing.assert_array_equal(fc.knn_mean_distance(value).shape, (N,))


def test_numpy_integer_scalars_accepted_for_k():
    np.testing.assert_array_equal(fc.knn_mean_distance(XYZ, k=np.int64(5)), fc.knn_mean_distance(XYZ, k=5))
    np.testing.assert_array_equal(fc.remove_outliers(XYZ, k=np.int32(5)), fc.remove_outliers(XYZ, k=5))


@pytest.mark.parametrize("rgb", [RGB, RGB / 255.0, (RGB / 255.0).astype(np.float32),
                                 np.zeros((N, 3)), np.ones((N, 3))],
                         ids=["uint8", "f64", "f32", "zeros", "ones"])
def test_colour_forms_accepted(rgb):
    assert fc.color_filter(rgb).shape == (N,)


# ------------------------------------------------------------ drop_invalid
def _scene():
    rng = np.random.default_rng(2)
    xyz = blob_cloud(2, 600, n_blobs=3, clutter=0.05)
    rgb = np.zeros((600, 3), dtype=np.uint8)
    rgb[:, 0] = rng.integers(150, 256, 600)
    rgb[:, 1] = rng.integers(0, 60, 600)
    return xyz, rgb


def test_detect_raises_on_nan_by_default():
    xyz, rgb = _scene()
    xyz[[3, 50, 400]] = np.nan
    with pytest.raises(ValueError, match="xyz"):
        fc.detect(xyz, rgb)


def test_detect_drop_invalid_removes_and_reports():
    xyz, rgb = _scene()
    clean = fc.detect(xyz, rgb)
    bad_rows = [3, 50, 400, 599]
    dirty = xyz.copy()
    dirty[3, 0] = np.nan
    dirty[50] = np.inf
    dirty[400, 2] = -np.inf
    dirty[599] = np.nan
    d = fc.detect(dirty, rgb, drop_invalid=True)
    assert d.n_dropped == len(bad_rows)
    assert np.all(np.isfinite(d.centers))
    # masks and labels are over the input points; a dropped point is in no stage
    assert d.fruit_mask.shape == (600,) and d.inlier_mask.shape == (600,) and d.labels.shape == (600,)
    assert not d.inlier_mask[bad_rows].any() and np.all(d.labels[bad_rows] == -1)
    # the remaining points give the same detections as the clean scene without them
    keep = np.setdiff1d(np.arange(600), bad_rows)
    ref_d = fc.detect(xyz[keep], rgb[keep])
    np.testing.assert_array_equal(d.centers, ref_d.centers)
    assert clean.n_dropped == 0
