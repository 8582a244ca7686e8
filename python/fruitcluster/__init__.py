"""fruitcluster: find and count fruit in coloured 3D point clouds.

After Zhao et al., "Automatic sweet pepper detection based on point cloud images using
subtractive clustering", IJABE 2020, 13(3):154-160. Coordinates are metres; arrays are
NumPy; the kernels run in Rust (``fruitcluster._native``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._native import __version__
from .clustering import (
    color_filter,
    density,
    knn_mean_distance,
    remove_outliers,
    subtractive_clustering,
    voxel_downsample,
)
from .evaluate import evaluate
from .pipeline import detect
from .results import Clusters, Detection, FruitModels, Score, VoxelGrid

if TYPE_CHECKING:
    # loaded lazily by __getattr__ below; imported here for the type checker only
    from .batching import run_batch as batch
    from .estimator import SubtractiveClustering
    from .tiling import TiledDetection, detect_file


def __getattr__(name: str) -> object:
    # Optional parts load on first use, so that importing fruitcluster needs neither
    # scikit-learn nor dask.
    if name == "SubtractiveClustering":
        from .estimator import SubtractiveClustering

        return SubtractiveClustering
    if name == "batch":
        from .batching import run_batch

        return run_batch
    if name in ("detect_file", "TiledDetection"):
        from . import tiling

        return getattr(tiling, name)
    raise AttributeError(f"module 'fruitcluster' has no attribute {name!r}")


__all__ = [
    "Clusters",
    "Detection",
    "FruitModels",
    "Score",
    "SubtractiveClustering",
    "TiledDetection",
    "VoxelGrid",
    "__version__",
    "batch",
    "color_filter",
    "density",
    "detect",
    "detect_file",
    "evaluate",
    "knn_mean_distance",
    "remove_outliers",
    "subtractive_clustering",
    "voxel_downsample",
]
