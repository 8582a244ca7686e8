"""The fruit model (the tapered, bent ellipsoid of rust/core/src/ellipsoid/) through Python:
fit_ellipsoid on synthetic fruit against the shapes that made them, its residual against a
plain-NumPy reference of the body, and the per-fruit description that refine_detections /
detect report with each fruit model."""

from __future__ import annotations

import numpy as np
import pytest

import fruitcluster as fc
import fruitcluster.refine as fr


def _rotation(axis: np.ndarray) -> np.ndarray:
    """Rows: axis, then two unit vectors perpendicular to it."""
    a = axis / np.linalg.norm(axis)
    b = np.cross(a, [0.3, 1.0, 0.1])
    b /= np.linalg.norm(b)
    return np.vstack([a, b, np.cross(a, b)])


def _ellipsoid(rng: np.random.Generator, c: np.ndarray, semi: np.ndarray, axis: np.ndarray, n: int,
               noise: float) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    local = d * semi * (1 + rng.normal(0, noise, (n, 1)) / semi[1])
    return c + local @ _rotation(axis)


@pytest.mark.parametrize("seed", range(4))
def test_fit_ellipsoid_recovers_random_fruit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    c = rng.uniform(-5, 5, 3)  # far from the origin: any frame
    width = rng.uniform(0.03, 0.045)
    semi = np.array([width * rng.uniform(1.0, 2.2), width, width])
    axis = rng.normal(size=3)
    f = fr.fit_ellipsoid(_ellipsoid(rng, c, semi, axis, 2000, 0.0005))
    assert f.ok and f.n == 2000
    assert np.linalg.norm(f.center - c) < 2e-3
    np.testing.assert_allclose(f.semi_axes, semi, rtol=0.06)
    assert abs(f.length - 2 * semi[0]) / (2 * semi[0]) < 0.06
    assert abs(f.width - 2 * width) / (2 * width) < 0.06
    if semi[0] > 1.2 * width:  # a round fruit has no main axis to recover
        assert abs(f.axis @ axis) / np.linalg.norm(axis) > 0.98
    np.testing.assert_allclose(f.rotation @ f.rotation.T, np.eye(3), atol=1e-9)
    # an ellipsoid's fit stays (nearly) undeformed; the volume is the tapered body's
    assert f.taper < 0.05 and np.linalg.norm(f.bend) < 0.05
    assert f.volume == pytest.approx(np.pi * np.prod(f.semi_axes) * (4 / 3 + 4 * f.taper**2 / 15))
    assert f.volume == pytest.approx(4 / 3 * np.pi * np.prod(f.semi_axes), rel=1e-3)


def test_fit_ellipsoid_degenerate_and_bad_arguments() -> None:
    assert not fr.fit_ellipsoid(np.zeros((5, 3))).ok
    assert not fr.fit_ellipsoid(np.ones((50, 3))).ok
    with pytest.raises(ValueError, match="max_aspect"):
        fr.fit_ellipsoid(np.zeros((20, 3)), max_aspect=0.5)
    with pytest.raises(ValueError, match="min_axis"):
        fr.fit_ellipsoid(np.zeros((20, 3)), min_axis=0.0)


def _body(rng: np.random.Generator, c: np.ndarray, semi: np.ndarray, taper: float, bend: np.ndarray,
          axis: np.ndarray, n: int, noise: float, view: np.ndarray | None = None) -> np.ndarray:
    """Points on a tapered, bent ellipsoid (bend: end slopes along the two other rows of
    _rotation(axis)), moved by noise along their local radius; the half facing -view."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = d * semi
    zeta = w[:, 0] / semi[0]
    local = np.column_stack([w[:, 0], bend[0] * w[:, 0] * zeta / 2 + (1 + taper * zeta) * w[:, 1],
                             bend[1] * w[:, 0] * zeta / 2 + (1 + taper * zeta) * w[:, 2]])
    off = local - np.column_stack([np.zeros(n), bend[0] * w[:, 0] * zeta / 2, bend[1] * w[:, 0] * zeta / 2])
    local += off / np.linalg.norm(off, axis=1, keepdims=True) * rng.normal(0, noise, (n, 1))
    p = c + local @ _rotation(axis)
    if view is not None:  # the side facing the camera: the centreline-to-point direction against view
        keep = (off @ _rotation(axis)) @ view < 0
        p = p[keep]
    return p


def _reference_residual(f: fr.EllipsoidFit, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of each point from the body's surface: the offset to its surface point
    on its undeformed ray projected on the normal there (the gradient of the scaled norm s at
    the point; the cosine at least 0.2), and that surface point's distance from the centre
    (plain NumPy, from the definition)."""
    u = (p - f.center) @ f.rotation.T
    a0, a1, a2 = f.semi_axes
    k = f.rotation[1:] @ f.bend  # end slopes along the two equatorial axes
    z = u[:, 0]
    offset = np.outer(z * z / (2 * a0), k)
    raw = 1 + f.taper * z / a0
    fz = np.maximum(raw, 0.05)
    w = (u[:, 1:] - offset) / fz[:, None]
    s = np.sqrt((z / a0) ** 2 + (w[:, 0] / a1) ** 2 + (w[:, 1] / a2) ** 2)
    zs = z / s
    surf_pt = np.column_stack([zs, np.outer(zs * zs / (2 * a0), k) + (1 + f.taper * zs / a0)[:, None] * w / s[:, None]])
    d = u - surf_pt
    # s ds/du: s^2 = (z / a0)^2 + |w / a|^2, w = (u_eq - k z^2 / (2 a0)) / f(z)
    wa2 = w / np.array([a1, a2]) ** 2
    dfz = np.where(raw > 0.05, f.taper / a0, 0.0)
    dw_dz = -(np.outer(z / a0, k) + w * dfz[:, None]) / fz[:, None]
    grad = np.column_stack([z / a0**2 + np.sum(wa2 * dw_dz, axis=1), wa2 / fz[:, None]])
    dn = np.linalg.norm(d, axis=1)
    cos = np.abs(np.sum(d * grad, axis=1)) / (dn * np.linalg.norm(grad, axis=1))
    return np.sign(s - 1) * dn * np.clip(np.nan_to_num(cos, nan=1.0), 0.2, 1.0), np.linalg.norm(surf_pt, axis=1)


@pytest.mark.parametrize("seed", range(3))
def test_fit_ellipsoid_recovers_bent_tapered_fruit(seed: int) -> None:
    """Pointed and conical peppers, whole and half seen from one side, in any frame."""
    rng = np.random.default_rng(100 + seed)
    c = rng.uniform(-20, 20, 3)
    length, width = rng.uniform(0.14, 0.22), rng.uniform(0.045, 0.065)
    semi = np.array([length / 2, width / 2, width / 2])
    taper = rng.uniform(0.3, 0.8)
    phi = rng.uniform(0, 2 * np.pi)
    bend = rng.uniform(0.15, 0.4) * np.array([np.cos(phi), np.sin(phi)])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    truth_bend = _rotation(axis)[1:].T @ bend
    for view in (None, np.cross(axis, rng.normal(size=3))):
        p = _body(rng, c, semi, taper, bend, axis, 3000, 0.001, None if view is None else view / np.linalg.norm(view))
        f = fr.fit_ellipsoid(p)
        assert f.ok
        assert np.linalg.norm(f.center - c) < 5e-3
        assert f.axis @ axis > 0.98  # toward the wider end
        assert abs(f.taper - taper) < 0.2  # the prior pulls a strong taper down a little
        assert np.linalg.norm(f.bend - truth_bend) < 0.12
        assert abs(f.length / length - 1) < 0.1
        g = max(np.sqrt(1 - z * z) * (1 + taper * z) for z in np.linspace(-1, 1, 2001))
        assert abs(f.width / (width * g) - 1) < 0.1
        assert f.bend_angle == pytest.approx(np.degrees(np.arctan(np.linalg.norm(f.bend))))
        assert f.arc_length >= f.length
        # the distance the fit reports on is the reference's
        e, surf = _reference_residual(f, p)
        np.testing.assert_allclose(f.rms, np.sqrt(np.mean(np.minimum(e * e, 0.009**2))), rtol=1e-9)
        assert f.inlier_fraction == pytest.approx(np.mean(np.abs(e) <= 0.25 * surf), abs=2 / len(p))
        assert f.extent >= np.linalg.norm(p - f.center, axis=1)[np.abs(e) < 1e-4].max(initial=0.0)
        # the plain ellipsoid explains it worse
        plain = fr.fit_ellipsoid(p, max_taper=0.0, max_bend=0.0)
        assert plain.taper == 0.0 and np.all(plain.bend == 0.0) and plain.rms > f.rms


def test_fit_ellipsoid_deformation_arguments() -> None:
    with pytest.raises(ValueError, match="max_taper"):
        fr.fit_ellipsoid(np.zeros((20, 3)), max_taper=1.0)
    with pytest.raises(ValueError, match="max_bend"):
        fr.fit_ellipsoid(np.zeros((20, 3)), max_bend=-0.1)
    with pytest.raises(ValueError, match="taper_weight"):
        fr.fit_ellipsoid(np.zeros((20, 3)), taper_weight=float("nan"))
    bad = fr.fit_ellipsoid(np.zeros((5, 3)))
    assert not bad.ok and np.isnan(bad.taper) and np.all(np.isnan(bad.bend))


def _two_fruits() -> tuple[np.ndarray, np.ndarray]:
    """A long fruit (16 x 7 cm) and a round one touching it side by side."""
    rng = np.random.default_rng(3)
    long_ = _ellipsoid(rng, np.array([0.0, 0.0, 1.0]), np.array([0.08, 0.035, 0.035]),
                       np.array([0.2, 0.1, 1.0]), 2500, 0.0005)
    round_ = _ellipsoid(rng, np.array([0.075, 0.0, 1.0]), np.array([0.04, 0.04, 0.04]),
                        np.array([0.0, 0.0, 1.0]), 1500, 0.0005)
    return np.vstack([long_, round_]), rng.choice(4000, 12, replace=False)


def test_refine_reports_the_fruit_model_per_fruit() -> None:
    xyz, pick = _two_fruits()
    ell = fr.refine_detections(xyz, centers=xyz[pick], fruit_model="ellipsoid")
    assert len(ell) == 2
    k = int(np.argmax(ell.lengths))
    assert abs(ell.lengths[k] - 0.16) < 0.01 and abs(ell.widths[k] - 0.07) < 0.007
    assert abs(ell.axes[k] @ np.array([0.2, 0.1, 1.0])) / np.linalg.norm([0.2, 0.1, 1.0]) > 0.98
    assert np.allclose(np.linalg.norm(ell.axes, axis=1), 1.0)
    # the bodies are (nearly) undeformed ellipsoids: volume and bounding radius close to theirs
    np.testing.assert_allclose(ell.volumes, 4 / 3 * np.pi * np.prod(ell.semi_axes, axis=1), rtol=2e-3)
    assert np.all(ell.volumes >= 4 / 3 * np.pi * np.prod(ell.semi_axes, axis=1) * (1 - 1e-12))
    assert np.all(ell.radii >= ell.semi_axes.max(axis=1) * (1 - 1e-12))
    np.testing.assert_allclose(ell.radii, ell.semi_axes.max(axis=1), rtol=0.03)
    assert ell.rms.shape == (2,) and np.all(ell.rms < 0.002)
    sph = fr.refine_detections(xyz, centers=xyz[pick], fruit_model="sphere")
    np.testing.assert_allclose(sph.lengths, 2 * sph.radii)
    np.testing.assert_allclose(sph.widths, 2 * sph.radii)
    assert np.all(np.isnan(sph.axes))


def test_detect_puts_the_fruit_model_on_the_detection() -> None:
    xyz, _ = _two_fruits()
    rgb = np.tile(np.array([[200, 30, 30]], np.uint8), (len(xyz), 1))
    for model in ("ellipsoid", "sphere"):
        det = fc.detect(xyz, rgb, fruit_model=model)
        assert det.params["fruit_model"] == model
        k, fm = len(det), det.fruits
        assert k >= 1 and fm is not None and fm.lengths.shape == (k,) and fm.axes.shape == (k, 3)
        assert fm.widths.shape == fm.volumes.shape == fm.rms.shape == (k,)
    assert len(fc.detect(xyz, rgb, fruit_model="ellipsoid")) == 2  # two fruits, one of them long
    with pytest.raises(ValueError, match="fruit_model"):
        fc.detect(xyz, rgb, fruit_model="box")
    paper = fc.detect(xyz, rgb, refine=False)  # the paper's method as published
    assert paper.fruits is None and len(paper) >= 1


_THREADS_SCRIPT = r"""
import hashlib
import numpy as np
import fruitcluster as fc
from fruitcluster.scenes import make_family_scene
s = make_family_scene("pointed/rgbd-multi", 100)
d = fc.detect(s.xyz, s.rgb, fruit_model="ellipsoid")
m = hashlib.sha256()
for a in (d.centers, d.labels, d.fruits.lengths, d.fruits.widths, d.fruits.axes, d.fruits.volumes, d.radii):
    m.update(np.ascontiguousarray(a).tobytes())
print(len(d), m.hexdigest())
"""


@pytest.mark.timeout(600)
def test_ellipsoid_detect_is_bit_identical_for_any_thread_count() -> None:
    from conftest import run_python

    out = []
    for threads in (1, 2):
        proc = run_python(_THREADS_SCRIPT, env={"RAYON_NUM_THREADS": str(threads)}, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        out.append(proc.stdout.strip().splitlines()[-1])
    assert int(out[0].split()[0]) > 0
    assert out[0] == out[1]


@pytest.mark.parametrize("seed", range(3))
def test_scale_prior_keeps_a_narrow_pointed_fruit_narrow(seed: int) -> None:
    # a pointed fruit 20 x 4.4 cm at its centre, strongly tapered, seen from one side across
    # its axis: the per-axis size prior pulls its unseen depth toward 4 cm, the scale prior
    # (the body detect() reports for narrow fruit) does not
    rng = np.random.default_rng(seed)
    c = rng.uniform(-3, 3, 3)
    semi, taper = np.array([0.1, 0.022, 0.022]), 0.8
    axis = np.array([0.2, 1.0, 0.3])
    rot = _rotation(axis)
    view = np.cross(rot[0], rot[1])  # across the axis
    p = _body(rng, c, semi, taper, np.zeros(2), axis, 4000, 0.001, view=view)
    kw = dict(min_axis=0.015, max_points=300, iterations=15)
    mean = fr.fit_ellipsoid(p, size_prior="mean", prior_weight=0.02, taper_weight=0.001, **kw)
    axes = fr.fit_ellipsoid(p, **kw)
    assert mean.ok and axes.ok
    truth_width = 2 * semi[1] * _widest(taper)
    assert abs(mean.width / truth_width - 1) < 0.06
    assert np.linalg.norm(mean.center - c) < 0.005
    assert abs(mean.taper - taper) < 0.2
    assert axes.width / truth_width - 1 > 2 * abs(mean.width / truth_width - 1)


def _widest(t: float) -> float:
    """max over |zeta| <= 1 of sqrt(1 - zeta^2) (1 + t zeta) (the taper's widest section)."""
    z = np.linspace(-1, 1, 200001)
    return float(np.max(np.sqrt(1 - z**2) * (1 + t * z)))


def test_size_prior_argument() -> None:
    p = _ellipsoid(np.random.default_rng(0), np.zeros(3), np.array([0.04, 0.04, 0.04]), np.ones(3), 300, 0.0)
    assert fr.fit_ellipsoid(p, size_prior="mean").ok
    with pytest.raises(ValueError, match="size_prior"):
        fr.fit_ellipsoid(p, size_prior="each")


def _thin_fruit_parts(rng: np.random.Generator, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """One side of a pointed fruit 20 x 5 cm (tapered, curved) along x, moved by ``shift``
    along y, and two cluster centres: the points nearest to +-6 cm along its axis."""
    axis, c = np.array([1.0, 0.0, 0.0]), np.array([0.0, shift, 1.0])
    view = np.cross(_rotation(axis)[0], _rotation(axis)[1])
    p = _body(rng, c, np.array([0.1, 0.025, 0.025]), 0.7, np.array([0.3, 0.0]), axis, 3000, 0.0005, view=view)
    pick = [int(np.argmin(np.linalg.norm(p - (c + t * axis), axis=1))) for t in (-0.06, 0.06)]
    return p, p[pick]


@pytest.mark.parametrize("seed", range(2))
def test_refine_keeps_a_thin_fruit_one_and_touching_thin_fruits_two(seed: int) -> None:
    # a pointed fruit's two halves are one detection, two such fruits hanging side by side,
    # touching, stay two: the narrow body the ellipsoid pass also tries (merge.rs) is not
    # narrow for the pair (the Rust tests of refine/merge.rs drive that body's own branch)
    rng = np.random.default_rng(seed)
    p, centres = _thin_fruit_parts(rng)
    one = fr.refine_detections(p, centers=centres, potentials=np.array([2.0, 1.0]))
    assert len(one) == 1
    assert abs(one.widths[0] / 0.05 - 1) < 0.2 and abs(one.lengths[0] / 0.2 - 1) < 0.15
    q, more = _thin_fruit_parts(rng, shift=0.052)
    two = fr.refine_detections(np.vstack([p, q]), centers=np.vstack([centres, more]),
                               potentials=np.array([4.0, 3.0, 2.0, 1.0]))
    assert len(two) == 2
    assert sorted(np.round(two.centers[:, 1] / 0.052).astype(int).tolist()) == [0, 1]
