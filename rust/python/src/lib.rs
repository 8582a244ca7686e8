//! The pyo3 binding of fruitcluster-core, imported as `fruitcluster._native`.
//!
//! Each function borrows its numpy arrays (float32 or float64, any memory order or
//! strides), copies the rows into the core's point type, releases the GIL and calls the
//! core. Core errors become `ValueError`; a Ctrl-C during a long call stops the kernel at its
//! next check and raises `KeyboardInterrupt`. The user-facing validation lives in Python
//! (fruitcluster/_checks.py); the checks here only keep the binding safe on its own.

use fruitcluster_core as fc;
use numpy::ndarray::{Array2, ArrayView2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyKeyboardInterrupt, PyTypeError, PyValueError};
use pyo3::prelude::*;
use rayon::prelude::*;
use std::sync::Mutex;

/// The extension's Rust allocations (not Python's or numpy's) go through mimalloc, which keeps
/// freed memory for reuse: a 1e6-point call allocates ~150 MB of buffers, and faulting them in
/// afresh on every call (as glibc's unmapped large blocks are) cost ~10 % of a k-NN call on the
/// benchmark machine.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn rows<T: Copy + Into<f64> + Sync>(a: ArrayView2<'_, T>, name: &str) -> PyResult<Vec<fc::Point>> {
    if a.ncols() != 3 {
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape (N, 3), got {:?}",
            a.shape()
        )));
    }
    // The usual C-ordered array on all cores; any other layout row by row.
    if let Some(flat) = a.as_slice() {
        return Ok(flat
            .par_chunks_exact(3)
            .map(|r| [r[0].into(), r[1].into(), r[2].into()])
            .collect());
    }
    Ok(a.rows()
        .into_iter()
        .map(|r| [r[0].into(), r[1].into(), r[2].into()])
        .collect())
}

/// Reads an (N, 3) float32 or float64 array without a Python-side copy.
fn points(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<fc::Point>> {
    if let Ok(a) = obj.extract::<PyReadonlyArray2<'_, f64>>() {
        return rows(a.as_array(), name);
    }
    if let Ok(a) = obj.extract::<PyReadonlyArray2<'_, f32>>() {
        return rows(a.as_array(), name);
    }
    Err(PyTypeError::new_err(format!(
        "{name}: expected a float32 or float64 numpy array of shape (N, 3)"
    )))
}

/// The points, and the arithmetic the exact density may use for them: float32 input may be
/// computed in float32 (the contract's 1e-4), float64 input is computed in float64.
fn points_and_precision(
    obj: &Bound<'_, PyAny>,
    name: &str,
) -> PyResult<(Vec<fc::Point>, fc::Precision)> {
    let precision = if obj.extract::<PyReadonlyArray2<'_, f32>>().is_ok() {
        fc::Precision::Single
    } else {
        fc::Precision::Double
    };
    Ok((points(obj, name)?, precision))
}

fn to_py(err: fc::Error, pending: &Mutex<Option<PyErr>>) -> PyErr {
    match err {
        fc::Error::Interrupted => pending
            .lock()
            .ok()
            .and_then(|mut p| p.take())
            .unwrap_or_else(|| PyKeyboardInterrupt::new_err("interrupted")),
        other => PyValueError::new_err(other.to_string()),
    }
}

/// Runs `work` with the GIL released; the interrupt check re-takes the GIL briefly to run
/// Python's signal handlers, and a raised exception (Ctrl-C) stops the kernel.
fn detached<T, F>(py: Python<'_>, work: F) -> PyResult<T>
where
    T: Send,
    F: FnOnce(fc::Interrupt) -> fc::Result<T> + Send,
{
    let pending: Mutex<Option<PyErr>> = Mutex::new(None);
    let result = py.detach(|| {
        let check = || {
            Python::attach(|py| match py.check_signals() {
                Ok(()) => false,
                Err(e) => {
                    if let Ok(mut p) = pending.lock() {
                        *p = Some(e);
                    }
                    true
                }
            })
        };
        work(&check)
    });
    result.map_err(|e| to_py(e, &pending))
}

fn as_i64(v: Vec<usize>) -> Vec<i64> {
    v.into_iter().map(|x| x as i64).collect()
}

/// Mean distance to the k nearest other points (Eq. 2).
#[pyfunction]
fn knn_mean_distance<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    k: usize,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let pts = points(xyz, "xyz")?;
    let d = detached(py, |stop| fc::knn_mean_distance(&pts, k, stop))?;
    Ok(d.into_pyarray(py))
}

/// Inlier mask of the sparse outlier removal (Eqs. 2-4).
#[pyfunction]
fn remove_outliers<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    k: usize,
    alpha: f64,
    two_sided: bool,
) -> PyResult<Bound<'py, PyArray1<bool>>> {
    let pts = points(xyz, "xyz")?;
    let mask = detached(py, |stop| {
        fc::remove_outliers(&pts, k, alpha, two_sided, stop)
    })?;
    Ok(mask.into_pyarray(py))
}

/// Inlier mask (Eq. 4) of given distances.
#[pyfunction]
fn inlier_mask<'py>(
    py: Python<'py>,
    d: PyReadonlyArray1<'py, f64>,
    alpha: f64,
    two_sided: bool,
) -> PyResult<Bound<'py, PyArray1<bool>>> {
    let d: Vec<f64> = d.as_array().iter().copied().collect();
    let mask =
        fc::inlier_mask(&d, alpha, two_sided).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(mask.into_pyarray(py))
}

/// The Eq. 5 density; `cutoff=None` is the exact all-pairs sum.
#[pyfunction]
#[pyo3(signature = (xyz, ra, cutoff))]
fn density<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    ra: [f64; 3],
    cutoff: Option<f64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (pts, precision) = points_and_precision(xyz, "xyz")?;
    let d = detached(py, |stop| fc::density(&pts, ra, cutoff, precision, stop))?;
    Ok(d.into_pyarray(py))
}

type ClusterArrays<'py> = (
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
);

/// Subtractive clustering (Eqs. 5-7): (center_indices, potentials, labels).
#[pyfunction]
#[pyo3(signature = (xyz, ra, rb, t_min, r, cutoff))]
fn subtractive_clustering<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    ra: [f64; 3],
    rb: [f64; 3],
    t_min: f64,
    r: f64,
    cutoff: Option<f64>,
) -> PyResult<ClusterArrays<'py>> {
    let (pts, precision) = points_and_precision(xyz, "xyz")?;
    let params = fc::Params {
        ra,
        rb,
        t_min,
        r,
        cutoff,
        precision,
    };
    let c = detached(py, |stop| fc::subtractive_clustering(&pts, &params, stop))?;
    Ok((
        as_i64(c.center_indices).into_pyarray(py),
        c.potentials.into_pyarray(py),
        c.labels.into_pyarray(py),
    ))
}

type VoxelArrays<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<i64>>,
);

/// Voxel-grid down-sampling: (centroids (M, 3), inverse (N,), counts (M,)).
#[pyfunction]
fn voxel_downsample<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    voxel_size: f64,
) -> PyResult<VoxelArrays<'py>> {
    let pts = points(xyz, "xyz")?;
    let v = detached(py, |_| fc::voxel_downsample(&pts, voxel_size))?;
    Ok((
        point_array(py, v.centroids)?,
        as_i64(v.inverse).into_pyarray(py),
        as_i64(v.counts).into_pyarray(py),
    ))
}

type SphereTuple = ([f64; 3], f64, f64, f64, usize, bool);

/// Robust sphere fit: (center, radius, rms, inlier_fraction, n, ok).
#[pyfunction]
#[pyo3(signature = (xyz, radius_prior, prior_weight, tol, iterations, huber, init, max_points))]
#[allow(clippy::too_many_arguments)]
fn fit_sphere(
    py: Python<'_>,
    xyz: &Bound<'_, PyAny>,
    radius_prior: f64,
    prior_weight: f64,
    tol: Option<f64>,
    iterations: usize,
    huber: f64,
    init: Option<([f64; 3], f64)>,
    max_points: usize,
) -> PyResult<SphereTuple> {
    let pts = points(xyz, "xyz")?;
    let params = fc::SphereParams {
        radius_prior,
        prior_weight,
        tol,
        iterations,
        huber,
        init,
        max_points,
    };
    let f = py.detach(|| fc::fit_sphere(&pts, &params));
    Ok((f.center, f.radius, f.rms, f.inlier_fraction, f.n, f.ok))
}

/// Robust ellipsoid fit: (center, semi-axes, rotation rows (main axis first), rms,
/// inlier_fraction, n, ok).
#[pyfunction]
#[pyo3(signature = (xyz, *, axis_prior, prior_weight, symmetry_weight, min_axis, max_axis,
    max_aspect, huber, iterations, tol, max_points))]
#[allow(clippy::too_many_arguments)]
fn fit_ellipsoid(
    py: Python<'_>,
    xyz: &Bound<'_, PyAny>,
    axis_prior: f64,
    prior_weight: f64,
    symmetry_weight: f64,
    min_axis: f64,
    max_axis: f64,
    max_aspect: f64,
    huber: f64,
    iterations: usize,
    tol: Option<f64>,
    max_points: usize,
) -> PyResult<EllipsoidTuple> {
    let pts = points(xyz, "xyz")?;
    let params = fc::EllipsoidParams {
        axis_prior,
        prior_weight,
        symmetry_weight,
        min_axis,
        max_axis,
        max_aspect,
        bound_weight: fc::EllipsoidParams::default().bound_weight,
        huber,
        iterations,
        tol,
        max_points,
    };
    let f = py.detach(|| fc::fit_ellipsoid(&pts, &params));
    Ok((
        f.center,
        f.axes,
        f.rotation,
        f.rms,
        f.inlier_fraction,
        f.n,
        f.ok,
    ))
}

type EllipsoidTuple = ([f64; 3], [f64; 3], [[f64; 3]; 3], f64, f64, usize, bool);

type ShapeArrays<'py> = (
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
);

type RefineArrays<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<i64>>,
    Option<Bound<'py, PyArray1<f64>>>,
    ShapeArrays<'py>,
);

fn point_array<'py>(py: Python<'py>, v: Vec<fc::Point>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let m = v.len();
    let flat: Vec<f64> = v.into_iter().flatten().collect();
    let a =
        Array2::from_shape_vec((m, 3), flat).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py))
}

/// Fruit-level refinement: (centers (K, 3), radii, paper_centers (K, 3), potentials,
/// n_points, rms, inlier_fraction, group (C,), labels (M,), redness or None, (lengths,
/// widths, axes (K, 3), semi_axes (K, 3), volumes)). `model`: "sphere" or "ellipsoid".
#[pyfunction]
#[pyo3(signature = (xyz, centers, potentials, redness, *, r_min, r_max, radius_prior, prior_weight,
    assign_radius, inlier_tol, merge_fraction, accept_fraction, min_points, reassign, adjacency_distance,
    duplicate_distance, merge_rms_ratio, absorb_fraction, accept_rms, min_redness, flat_ratio, merge_max_rms,
    model, max_axis, max_aspect, symmetry_weight, axis_prior_weight))]
#[allow(clippy::too_many_arguments)]
fn refine<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    centers: &Bound<'py, PyAny>,
    potentials: PyReadonlyArray1<'py, f64>,
    redness: Option<PyReadonlyArray1<'py, f64>>,
    r_min: f64,
    r_max: f64,
    radius_prior: f64,
    prior_weight: f64,
    assign_radius: f64,
    inlier_tol: f64,
    merge_fraction: f64,
    accept_fraction: f64,
    min_points: usize,
    reassign: usize,
    adjacency_distance: f64,
    duplicate_distance: f64,
    merge_rms_ratio: f64,
    absorb_fraction: f64,
    accept_rms: f64,
    min_redness: f64,
    flat_ratio: f64,
    merge_max_rms: f64,
    model: &str,
    max_axis: f64,
    max_aspect: f64,
    symmetry_weight: f64,
    axis_prior_weight: f64,
) -> PyResult<RefineArrays<'py>> {
    let model = match model {
        "sphere" => fc::FruitModel::Sphere,
        "ellipsoid" => fc::FruitModel::Ellipsoid,
        other => {
            return Err(PyValueError::new_err(format!(
                "fruit_model must be 'sphere' or 'ellipsoid', got {other:?}"
            )))
        }
    };
    let pts = points(xyz, "xyz")?;
    let cen = points(centers, "centers")?;
    let pot: Vec<f64> = potentials.as_array().iter().copied().collect();
    let red: Option<Vec<f64>> = redness.map(|r| r.as_array().iter().copied().collect());
    let prm = fc::RefineParams {
        r_min,
        r_max,
        radius_prior,
        prior_weight,
        assign_radius,
        inlier_tol,
        merge_fraction,
        accept_fraction,
        min_points,
        reassign,
        adjacency_distance,
        duplicate_distance,
        merge_rms_ratio,
        absorb_fraction,
        accept_rms,
        min_redness,
        flat_ratio,
        merge_max_rms,
        model,
        max_axis,
        max_aspect,
        symmetry_weight,
        axis_prior_weight,
    };
    let r = detached(py, |stop| {
        fc::refine(&pts, &cen, &pot, red.as_deref(), &prm, stop)
    })?;
    Ok((
        point_array(py, r.centers)?,
        r.radii.into_pyarray(py),
        point_array(py, r.paper_centers)?,
        r.potentials.into_pyarray(py),
        as_i64(r.n_points).into_pyarray(py),
        r.rms.into_pyarray(py),
        r.inlier_fraction.into_pyarray(py),
        r.group.into_pyarray(py),
        r.labels.into_pyarray(py),
        r.redness.map(|v| v.into_pyarray(py)),
        (
            r.lengths.into_pyarray(py),
            r.widths.into_pyarray(py),
            point_array(py, r.axes)?,
            point_array(py, r.semi_axes)?,
            r.volumes.into_pyarray(py),
        ),
    ))
}

/// The exact-density kernel this CPU runs: "avx512", "avx2" or "baseline".
#[pyfunction]
fn exact_kernel() -> &'static str {
    match fc::exact::kernel() {
        fc::Kernel::Avx512 => "avx512",
        fc::Kernel::Avx2 => "avx2",
        fc::Kernel::Baseline => "baseline",
    }
}

/// The number of threads the kernels use (rayon's pool; set RAYON_NUM_THREADS before import).
#[pyfunction]
fn num_threads() -> usize {
    fc::spatial::current_threads()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(knn_mean_distance, m)?)?;
    m.add_function(wrap_pyfunction!(remove_outliers, m)?)?;
    m.add_function(wrap_pyfunction!(inlier_mask, m)?)?;
    m.add_function(wrap_pyfunction!(density, m)?)?;
    m.add_function(wrap_pyfunction!(subtractive_clustering, m)?)?;
    m.add_function(wrap_pyfunction!(voxel_downsample, m)?)?;
    m.add_function(wrap_pyfunction!(fit_sphere, m)?)?;
    m.add_function(wrap_pyfunction!(fit_ellipsoid, m)?)?;
    m.add_function(wrap_pyfunction!(refine, m)?)?;
    m.add_function(wrap_pyfunction!(exact_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
