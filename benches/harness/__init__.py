"""The pieces of the benchmark harness; benches/run.py is the entry point.

scenes (the clouds), machine (CPU, versions, back ends), probes (the exact density's hardware
limit), cells (alternated timing), cases (what is timed against what), rss (peak memory in a
subprocess), render (console lines, targets, PNG, Markdown). The names tests and scripts use
are re-exported here.
"""

from .cases import build_cases, defaults, detect_params, fruit_inlier_voxels
from .cells import Case, Impl, run_cell
from .scenes import Scene, fallback_scene, make_scene, scenes_scene

__all__ = ["Case", "Impl", "Scene", "build_cases", "defaults", "detect_params",
           "fallback_scene", "fruit_inlier_voxels", "make_scene", "run_cell", "scenes_scene"]
