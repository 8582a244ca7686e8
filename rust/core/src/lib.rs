//! fruitcluster-core: the kernels behind fruitcluster, in safe Rust with no Python in sight.
//!
//! Zhao et al., "Automatic sweet pepper detection based on point cloud images using
//! subtractive clustering", IJABE 2020, 13(3):154-160:
//! - [`knn`] and [`outliers`]: sparse outlier removal (Eqs. 2-4), the k-NN on a cell grid;
//! - [`density`] and [`exact`]: the subtractive-clustering density (Eq. 5);
//! - [`subtractive`]: the clustering loop (Eqs. 6-7);
//! - [`voxel`]: voxel-grid down-sampling;
//! - [`sphere`] and [`refine`]: the robust sphere fit and the fruit-level refinement (one
//!   detection per fruit);
//! - [`spatial`] and [`grid`]: the Morton ordering, k-d tree and cell grid they share.
//!
//! Every entry point takes an [`Interrupt`] check, called on the calling thread between
//! chunks of work, and returns [`Result`].

pub mod density;
pub mod ellipsoid;
pub mod error;
pub mod exact;
pub mod grid;
pub mod knn;
mod knn_grid;
pub mod outliers;
pub mod refine;
pub mod spatial;
pub mod sphere;
pub mod subtractive;
pub mod voxel;

pub use density::density;
pub use ellipsoid::{fit_ellipsoid, EllipsoidFit, EllipsoidParams};
pub use error::{never, Error, Interrupt, Point, Result};
pub use exact::{density_exact, Kernel, Precision};
pub use knn::knn_mean_distance;
pub use outliers::{inlier_mask, mean_std, remove_outliers};
pub use refine::{refine, FruitModel, RefineParams, Refined};
pub use sphere::{fit_sphere, SphereFit, SphereParams};
pub use subtractive::{subtractive_clustering, Clusters, Params};
pub use voxel::{voxel_downsample, Voxels};
