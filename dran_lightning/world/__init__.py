"""The procedural world: scenes, CPU ray-cast rendering, appearance conditions, camera paths, an
SfM-like COLMAP map of a scene's views, and the export of a scene as a localization dataset on
disk (`export`). It knows geometry and file formats (`geometry`, `io`) only; the Lightning
datamodules of `datamodules.synthetic` sample their training data from it."""

from .appearance import CONDITIONS, Appearance, appearance
from .export import ExportPaths, export_scene
from .render import RenderedView, camera_pose, pinhole_K, raycast, render, render_distorted
from .scene import Scene, make_scene
from .sfm import MapOptions, build_reconstruction
from .trajectory import QueryPerturbation, db_pose, query_pose

__all__ = [
    "CONDITIONS",
    "Appearance",
    "ExportPaths",
    "MapOptions",
    "QueryPerturbation",
    "RenderedView",
    "Scene",
    "appearance",
    "build_reconstruction",
    "camera_pose",
    "db_pose",
    "export_scene",
    "make_scene",
    "pinhole_K",
    "query_pose",
    "raycast",
    "render",
    "render_distorted",
]
