"""The embedded procedural world: scenes, CPU ray-cast rendering, appearance conditions, and the
export of a scene as a COLMAP localization benchmark."""

from .appearance import CONDITIONS, Appearance, appearance
from .benchmark import BenchmarkPaths, export_benchmark
from .render import RenderedView, camera_pose, pinhole_K, raycast, render, render_distorted
from .scene import Scene, make_scene
from .sfm import MapOptions, build_reconstruction
from .trajectory import QueryPerturbation, db_pose, query_pose

__all__ = [
    "CONDITIONS",
    "Appearance",
    "BenchmarkPaths",
    "MapOptions",
    "QueryPerturbation",
    "RenderedView",
    "Scene",
    "appearance",
    "build_reconstruction",
    "camera_pose",
    "db_pose",
    "export_benchmark",
    "make_scene",
    "pinhole_K",
    "query_pose",
    "raycast",
    "render",
    "render_distorted",
]
