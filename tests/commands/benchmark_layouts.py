"""Tiny procedural datasets in the published layouts of Aachen Day-Night, Extended CMU Seasons
and RobotCar Seasons (file and folder names as published, real COLMAP models), for the tests of
``dran benchmark`` and ``io.dataset_layouts``.

Each is one or more ``export_scene`` scenes re-arranged: the db images become the map's
images under the benchmark's names (JPEG), the COLMAP model's image names are renamed to them,
the queries go where the benchmark keeps them, with the benchmark's query lists or intrinsics
files. Every writer returns a :class:`Layout`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from dran_lightning.io.images import read_image, write_image
from dran_lightning.io.lists import QueryEntry, read_poses, read_query_list, write_query_list
from dran_lightning.world import export_scene

SIZE = (160, 120)


@dataclass
class Layout:
    """What a fixture holds.

    Attributes:
        root: the dataset folder; maps: the folder of the ``sfm_superpoint+superglue`` models.
        queries: per part, the query names (relative to the part's query root), in the order
            ``dran benchmark`` runs them.
        gt: per part, ``{query name: (qvec, tvec)}``.
        cameras: per query name, where its camera comes from (``list``, ``exif``, ``default``).
    """

    root: Path
    maps: Path
    queries: dict[str, list[str]] = field(default_factory=dict)
    gt: dict[str, dict] = field(default_factory=dict)
    cameras: dict[str, str] = field(default_factory=dict)


def _scene(tmp: Path, seed: int, conditions, size=SIZE, **kwargs):
    return export_scene(tmp, seed=seed, num_db=6, queries_per_condition=2,
                            conditions=conditions, image_size=size, **kwargs)  # fmt: skip


def _copy_image(src: Path, dst: Path, focal_35mm: int | None = None) -> None:
    """``src`` as a JPEG at ``dst``, with an EXIF 35 mm focal length when given (Pillow)."""
    if focal_35mm is None:
        write_image(dst, read_image(src))
        return
    from PIL import Image
    from PIL.ExifTags import IFD, Base

    exif = Image.Exif()
    exif.get_ifd(IFD.Exif)[Base.FocalLengthIn35mmFilm] = focal_35mm
    dst.parent.mkdir(parents=True, exist_ok=True)
    Image.open(src).convert("RGB").save(dst, quality=95, exif=exif)


def _map(bench, names: dict[str, str], images: Path, model: Path, text: bool = False) -> None:
    """The scene's db images under ``names`` (old -> new) in ``images`` and its COLMAP model,
    renamed, in ``model`` (binary, or text)."""
    rec = pycolmap.Reconstruction(str(bench.sfm))
    for image_id in rec.images:
        image = rec.image(image_id)
        _copy_image(bench.images / image.name, images / names[image.name])
        image.name = names[image.name]
    model.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(model)) if text else rec.write(str(model))


def _simple_radial(entry: QueryEntry, name: str) -> QueryEntry:
    """A PINHOLE entry with fx = fy as the SIMPLE_RADIAL line of Aachen's lists (k = 0)."""
    fx, _, cx, cy = entry.params
    return QueryEntry(name, "SIMPLE_RADIAL", entry.width, entry.height, (fx, cx, cy, 0.0))


def write_aachen(tmp: Path) -> Layout:
    """Aachen: ``images/images_upright/{db,query/day/milestone,query/night/nexus5x}``, the two
    ``queries/*_time_queries_with_intrinsics.txt`` (each lacking one query: the day one has no
    EXIF data, the night one an EXIF focal length), ``sfm_superpoint+superglue/``."""
    bench = _scene(tmp / "scene_aachen", 11, ("day", "night"))
    root = tmp / "aachen"
    images = root / "images" / "images_upright"
    _map(bench, {n: f"db/{1000 + i}.jpg" for i, n in enumerate(bench.db_names)}, images,
         root / "sfm_superpoint+superglue")  # fmt: skip
    layout = Layout(root, root, {"aachen": []}, {"aachen": {}})
    gt, lists = read_poses(bench.gt_poses), {"day": [], "night": []}
    for k, entry in enumerate(read_query_list(bench.queries)):
        time = entry.name.split("/")[1]
        name = f"query/{time}/{'milestone' if time == 'day' else 'nexus5x'}/IMG_{k:04d}.jpg"
        unlisted = entry.name.endswith("0001.png")
        focal_35mm = None
        if unlisted and time == "night":  # the 35 mm equivalent of the true focal length
            focal_35mm = round(entry.params[0] * np.hypot(36, 24) / np.hypot(*SIZE))
        _copy_image(bench.images / entry.name, images / name, focal_35mm)
        if not unlisted:
            lists[time].append(_simple_radial(entry, name))
        layout.cameras[name] = "list" if not unlisted else ("exif" if focal_35mm else "default")
        layout.gt["aachen"][name] = gt[entry.name]
    for time, entries in lists.items():
        (root / "queries").mkdir(parents=True, exist_ok=True)
        write_query_list(root / "queries" / f"{time}_time_queries_with_intrinsics.txt", entries)
    listed = [e.name for entries in lists.values() for e in entries]
    layout.queries["aachen"] = listed + sorted(set(layout.cameras) - set(listed))
    return layout


def _cmu_name(index: int, camera: int) -> str:
    return f"img_{index:05d}_c{camera}_{1303398474779487 + 66666 * index}us.jpg"


def write_cmu(tmp: Path) -> Layout:
    """CMU: ``intrinsics.txt``; ``slice2`` (test: ``test-images-slice2.txt``, the published SIFT
    model in ``sparse/`` as text, no other model) and ``slice8`` (training:
    ``camera-poses/``, its model in ``<maps>/slice8/sfm_superpoint+superglue/model/``, no list
    of query names); OPENCV queries of cameras c0 and c1."""
    root, maps = tmp / "cmu", tmp / "cmu_outputs"
    layout = Layout(root, maps)
    params = None
    for n, seed in ((2, 21), (8, 28)):
        bench = _scene(tmp / f"scene_slice{n}", seed, ("day",), query_model="OPENCV")
        folder = root / f"slice{n}"
        model = folder / "sparse" if n == 2 else maps / f"slice{n}/sfm_superpoint+superglue/model"
        _map(bench, {name: _cmu_name(1000 * n + i, 0) for i, name in enumerate(bench.db_names)},
             folder / "database", model, text=n == 2)  # fmt: skip
        gt, names, lines = read_poses(bench.gt_poses), [], []
        for k, entry in enumerate(read_query_list(bench.queries)):
            name = _cmu_name(100 * n + k, k % 2)
            _copy_image(bench.images / entry.name, folder / "query" / name)
            names.append(name)
            params = entry.params
            q, t = gt[entry.name]
            R = pycolmap.Rotation3d(np.r_[q[1:], q[0]]).matrix()
            lines.append(" ".join([name, *map(repr, q.tolist()), *map(repr, (-R.T @ t).tolist())]))
            layout.cameras[name] = "list"
        layout.queries[f"slice{n}"] = names
        layout.gt[f"slice{n}"] = {name: gt[e] for name, e in zip(names, bench.query_names)}
        if n == 2:
            (folder / "test-images-slice2.txt").write_text("\n".join(names) + "\n")
        else:
            (folder / "camera-poses").mkdir()
            (folder / "camera-poses" / "slice8_camera_poses.txt").write_text("\n".join(lines))
    values = " ".join(repr(float(v)) for v in params)
    (root / "intrinsics.txt").write_text(
        f"# fx fy cx cy k1 k2 p1 p2\nc0 OPENCV {SIZE[0]} {SIZE[1]} {values}\n"
        f"c1 OPENCV {SIZE[0]} {SIZE[1]} {values}\n"
    )
    return layout


def write_robotcar(tmp: Path) -> Layout:
    """RobotCar: ``images/overcast-reference/{rear,left}/`` (the map, alternate keyframes per
    camera), ``images/{night,sun}/{rear,left}/`` queries, ``intrinsics/*_intrinsics.txt``, no
    query list (generated), the model in ``<maps>/sfm_superpoint+superglue/``."""
    size = (128, 128)
    bench = _scene(tmp / "scene_robotcar", 7, ("night", "day"), size=size)
    root, maps = tmp / "robotcar", tmp / "robotcar_outputs"
    images = root / "images"
    cameras = ("rear", "left")
    names = {n: f"overcast-reference/{cameras[i % 2]}/{1417176586339721 + 1000 * i}.jpg"
             for i, n in enumerate(bench.db_names)}  # fmt: skip
    _map(bench, names, images, maps / "sfm_superpoint+superglue")
    layout = Layout(root, maps)
    gt = read_poses(bench.gt_poses)
    for k, entry in enumerate(read_query_list(bench.queries)):
        condition = {"night": "night", "day": "sun"}[entry.name.split("/")[1]]
        name = f"{condition}/{cameras[k % 2]}/{1418235223450115 + 1000 * k}.jpg"
        _copy_image(bench.images / entry.name, images / name)
        layout.queries.setdefault(condition, []).append(name)
        layout.gt.setdefault(condition, {})[name] = gt[entry.name]
        layout.cameras[name] = "list"
        fx, fy, cx, cy = entry.params
    for condition, queries in layout.queries.items():  # the order of dran benchmark's groups
        layout.queries[condition] = sorted(queries, key=lambda q: (q.split("/")[1], q))
    (root / "intrinsics").mkdir(parents=True)
    for camera in ("left", "rear", "right"):
        (root / "intrinsics" / f"{camera}_intrinsics.txt").write_text(
            f"fx: {fx:.6f}\nfy: {fy:.6f}\ncx: {cx:.6f}\ncy: {cy:.6f}\nk1: 0.0\n"
        )
    return layout


WRITERS = {"aachen": write_aachen, "cmu": write_cmu, "robotcar": write_robotcar}
