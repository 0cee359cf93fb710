"""The paper's benchmarks in their published layouts, as hloc and the DRAN reference read them.

Pure functions: they find the map, the image roots, the queries with their cameras and the
ground truth of each part of a benchmark, and name the queries as visuallocalization.net wants
them; nothing is written. ``root`` is the dataset folder as downloaded; ``maps`` the folder of
the ``sfm_superpoint+superglue`` models (hloc's or the reference's outputs folder; default
``root``). Image names of a map are relative to its ``map_images``, those of queries to
``query_images``.

Aachen Day-Night (one part, ``aachen``)::

    images/images_upright/db/, images/images_upright/query/{day,night}/<camera>/
        (or images_upright/ directly under the root)
    queries/*_time_queries_with_intrinsics.txt         name MODEL W H params
    <maps>/sfm_superpoint+superglue/                   COLMAP model of db/

Extended CMU Seasons (a part per slice, ``slice<N>``)::

    intrinsics.txt                          'c0 OPENCV 1024 768 fx fy cx cy k1 k2 p1 p2', c1
    slice<N>/database/, slice<N>/query/
    slice<N>/test-images-slice<N>.txt       the test slices' query names
    slice<N>/camera-poses/*.txt             the training slices' ground truth,
                                            'name qw qx qy qz cx cy cz' (camera centre)
    slice<N>/queries_with_intrinsics.txt    hloc's generated list (read when present)
    <maps>/slice<N>/sfm_superpoint+superglue[/model]/, else slice<N>/sparse/ (the published
                                            SIFT model of database/)

RobotCar Seasons (a part per condition; a retrieval group per camera)::

    images/overcast-reference/{left,rear,right}/   the map's images
    images/<condition>/{left,rear,right}/          queries, 9 conditions
    intrinsics/{left,rear,right}_intrinsics.txt    fx, fy, cx, cy: 2nd token of lines 1-4
    <condition>_queries_with_intrinsics.txt        in <maps>, root/queries/ or root (when present)
    <maps>/sfm_superpoint+superglue/               COLMAP model of overcast-reference/

The queries of a part are those of its query lists plus every image of its query folders that
no list names. Where no list exists, CMU's and RobotCar's are generated as hloc generates them:
CMU's from ``intrinsics.txt`` by the camera token of the name (``img_00122_c1_...``: ``c1``);
RobotCar's from the camera's intrinsics file as ``SIMPLE_RADIAL f cx cy 0`` at the image's size.
An image without intrinsics gets those of :func:`~dran_lightning.io.lists.infer_query_entry`
(EXIF focal length or the default field of view; its ``intrinsics`` says which).

RobotCar's retrieval is per camera: a query of ``<condition>/rear/`` retrieves among
``overcast-reference/rear/`` only (``QueryGroup.retrieval_filter``). The reference also masks
the retrieval by location (49 locations, lists in ``3D-models/individual/``); that is left out.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .colmap import model_files
from .images import IMAGE_SUFFIXES, image_size
from .lists import QueryEntry, infer_query_entry, read_query_list, read_query_lists

BENCHMARKS = ("aachen", "cmu", "robotcar")
MODEL_FOLDER = "sfm_superpoint+superglue"
CMU_TEST_SLICES = (2, 3, 4, 5, 6, 13, 14, 15, 16, 17, 18, 19, 20, 21)
CMU_TRAINING_SLICES = (7, 8, 9, 10, 11, 12, 22, 23, 24, 25)
ROBOTCAR_CONDITIONS = ("dawn", "dusk", "night", "night-rain", "overcast-summer",
                       "overcast-winter", "rain", "snow", "sun")  # fmt: skip
ROBOTCAR_CAMERAS = ("left", "rear", "right")
ROBOTCAR_REFERENCE = "overcast-reference"

Poses = Mapping[str, tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class QueryGroup:
    """Queries localized with one retrieval filter (a regex on keyframe names, None = all)."""

    retrieval_filter: str | None
    entries: tuple[QueryEntry, ...]


@dataclass(frozen=True)
class BenchmarkPart:
    """One run of a benchmark: a map and the queries localized in it.

    Attributes:
        benchmark: ``aachen``, ``cmu`` or ``robotcar``; name: the part (``aachen``, ``slice2``,
            ``night``).
        sfm: the COLMAP model; map_images: the root of its image names.
        query_images: the root of the query names.
        groups: the queries by retrieval filter.
        ground_truth: world-to-camera ``{query name: (qvec_wxyz, tvec)}`` where the layout has
            it (CMU's training slices), else None.
    """

    benchmark: str
    name: str
    sfm: Path
    map_images: Path
    query_images: Path
    groups: tuple[QueryGroup, ...]
    ground_truth: Poses | None = None

    @property
    def entries(self) -> tuple[QueryEntry, ...]:
        return tuple(e for group in self.groups for e in group.entries)

    def condition_of(self, name: str) -> str:
        """The group a query's recall is reported in: Aachen's ``day`` / ``night``, CMU's slice,
        RobotCar's condition."""
        if self.benchmark == "aachen":
            parts = name.split("/")
            return parts[1] if len(parts) > 2 and parts[0] == "query" else "query"
        return self.name


def submission_name(benchmark: str, name: str) -> str:
    """The name of a query in the file visuallocalization.net takes: the basename for Aachen and
    CMU, ``<camera>/<basename>`` for RobotCar. Applied to a name already in that form it
    returns it unchanged."""
    path = Path(name)
    if benchmark == "robotcar" and path.parent.name:
        return f"{path.parent.name}/{path.name}"
    return path.name


def find_model(candidates: Sequence[Path]) -> Path:
    """The first folder of ``candidates`` that holds a COLMAP model (``cameras``, ``images``,
    ``points3D`` as ``.bin`` or ``.txt``).

    Raises:
        FileNotFoundError: none does (every place looked at is named).
    """
    for folder in candidates:
        if folder.is_dir():
            stems = {p.stem for p in model_files(folder)}
            if {"cameras", "images", "points3D"} <= stems:
                return folder
    raise FileNotFoundError(
        f"no COLMAP model in {' or '.join(map(str, candidates))} (cameras, images, points3D as "
        ".bin or .txt; hloc's triangulation writes sfm_superpoint+superglue/)"
    )


def image_names(folder: Path, root: Path) -> list[str]:
    """The image files under ``folder`` (recursively, by suffix), relative to ``root``, sorted."""
    return sorted(
        p.relative_to(root).as_posix()
        for p in folder.rglob("*")
        if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
    )


def _require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise FileNotFoundError(f"{what} not found: {path}")
    return path


def _with_unlisted(
    listed: Iterable[QueryEntry], root: Path, names: Iterable[str]
) -> tuple[QueryEntry, ...]:
    """The listed entries, then an inferred entry for every image name no list has."""
    entries = list(listed)
    known = {e.name for e in entries}
    entries += [infer_query_entry(root, n) for n in names if n not in known]
    return tuple(entries)


def aachen_parts(root: str | Path, maps: str | Path | None = None) -> list[BenchmarkPart]:
    """Aachen Day-Night's one part (see the module docstring).

    Raises:
        FileNotFoundError: no ``images_upright`` folder, no query image, or no model.
    """
    root = Path(root)
    maps = Path(maps) if maps is not None else root
    images = next(
        (p for p in (root / "images" / "images_upright", root / "images_upright") if p.is_dir()),
        None,
    )
    if images is None:
        raise FileNotFoundError(
            f"Aachen images not found: neither {root}/images/images_upright nor "
            f"{root}/images_upright exists"
        )
    lists = sorted((root / "queries").glob("*_time_queries_with_intrinsics.txt"))
    names = image_names(_require_dir(images / "query", "Aachen query images"), images)
    entries = _with_unlisted(read_query_lists(lists, images) if lists else [], images, names)
    if not entries:
        raise FileNotFoundError(f"no Aachen query image in {images / 'query'}")
    sfm = find_model([maps / MODEL_FOLDER])
    return [BenchmarkPart("aachen", "aachen", sfm, images, images, (QueryGroup(None, entries),))]


def read_cmu_intrinsics(path: Path) -> dict[str, tuple[str, int, int, tuple[float, ...]]]:
    """``{camera token: (MODEL, W, H, params)}`` of CMU's ``intrinsics.txt``
    (``c0 OPENCV 1024 768 fx fy cx cy k1 k2 p1 p2`` per line), each checked as a query-list
    camera."""
    cameras = {}
    for entry in read_query_list(path):  # the same format, with the token as the name
        cameras[entry.name] = (entry.model, entry.width, entry.height, entry.params)
    return cameras


def read_camera_poses(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """CMU's ground truth: every ``folder/*.txt`` line ``name qw qx qy qz cx cy cz`` (the
    world-to-camera rotation and the camera centre) as ``{basename: (qvec_wxyz, tvec)}`` with
    ``t = -R c``.

    Raises:
        ValueError: a malformed line (file and line named).
    """
    from dran_lightning.geometry import Pose

    from .lists import read_poses

    poses = {}
    for path in sorted(folder.glob("*.txt")):
        for name, (q, c) in read_poses(path).items():  # the same fields, centre for t
            R = Pose.from_colmap(q, np.zeros(3)).R.numpy()
            poses[Path(name).name] = (q, -R @ c)
    return poses


def cmu_parts(
    root: str | Path, slices: Sequence[int] | None = None, maps: str | Path | None = None
) -> list[BenchmarkPart]:
    """Extended CMU Seasons' parts, one per slice (see the module docstring).

    Args:
        slices: slice numbers; None = the test slices (2-6, 13-21) present under ``root``.

    Raises:
        FileNotFoundError: a slice folder, its database/ or query/ folder, or its model is
            absent; no slice given and no test slice present.
    """
    root = Path(root)
    maps = Path(maps) if maps is not None else root
    _require_dir(root, "CMU dataset folder")
    if slices is None:
        slices = [n for n in CMU_TEST_SLICES if (root / f"slice{n}").is_dir()]
        if not slices:
            found = sorted(p.name for p in root.glob("slice*") if p.is_dir())
            raise FileNotFoundError(
                f"no test slice (slice2-6, 13-21) in {root}; found {', '.join(found) or 'none'}: "
                "name the slices to run"
            )
    intrinsics_file = root / "intrinsics.txt"
    cameras = read_cmu_intrinsics(intrinsics_file) if intrinsics_file.is_file() else {}
    parts = []
    for n in slices:
        folder = _require_dir(root / f"slice{n}", f"CMU slice {n}")
        database = _require_dir(folder / "database", f"slice {n}'s database images")
        query = _require_dir(folder / "query", f"slice {n}'s query images")
        sfm = find_model([maps / f"slice{n}" / MODEL_FOLDER / "model",
                          maps / f"slice{n}" / MODEL_FOLDER, folder / "sparse"])  # fmt: skip
        names = image_names(query, query)
        listed_file = folder / "queries_with_intrinsics.txt"
        if listed_file.is_file():
            listed = read_query_list(listed_file, query)
        else:
            test_file = folder / f"test-images-slice{n}.txt"
            wanted = _names_in(test_file) if test_file.is_file() else names
            listed = [_cmu_entry(name, cameras) for name in wanted]
            listed = [e for e in listed if e is not None]
        entries = _with_unlisted(listed, query, names)
        poses = folder / "camera-poses"
        gt = read_camera_poses(poses) if poses.is_dir() else None
        parts.append(BenchmarkPart("cmu", f"slice{n}", sfm, database, query,
                                   (QueryGroup(None, entries),), gt))  # fmt: skip
    return parts


def _names_in(path: Path) -> list[str]:
    """The first token of every non-empty line of a name list."""
    lines = path.read_text(encoding="utf-8").splitlines()
    return [line.split()[0] for line in lines if line.strip() and not line.startswith("#")]


def _cmu_entry(name: str, cameras: Mapping) -> QueryEntry | None:
    """The query-list entry of a CMU query from its camera token, None without one."""
    tokens = Path(name).name.split("_")
    camera = cameras.get(tokens[2]) if len(tokens) > 2 else None
    return None if camera is None else QueryEntry(name, *camera)


def read_robotcar_intrinsics(path: Path) -> tuple[float, float, float]:
    """``(f, cx, cy)`` of a RobotCar ``<camera>_intrinsics.txt``: the second token of its
    lines 1-4 (fx, fy, cx, cy), with fx = fy.

    Raises:
        ValueError: fewer than 4 such lines, non-numbers, or fx != fy (file named).
    """
    lines = [line.split() for line in path.read_text(encoding="utf-8").splitlines()[:4]]
    try:
        fx, fy, cx, cy = (float(tokens[1]) for tokens in lines)
    except (IndexError, ValueError):
        raise ValueError(f"{path}: expected fx, fy, cx, cy as the 2nd field of lines 1-4") from None
    if not np.isclose(fx, fy, rtol=1e-6):
        raise ValueError(f"{path}: fx = {fx} and fy = {fy} differ (SIMPLE_RADIAL needs one f)")
    return fx, cx, cy


def robotcar_parts(
    root: str | Path, conditions: Sequence[str] | None = None, maps: str | Path | None = None
) -> list[BenchmarkPart]:
    """RobotCar Seasons' parts, one per condition (see the module docstring).

    Args:
        conditions: of ``ROBOTCAR_CONDITIONS``; None = those present under ``root/images``.

    Raises:
        FileNotFoundError: no images folder, a condition's folder, or the model is absent.
        ValueError: an unknown condition.
    """
    root = Path(root)
    maps = Path(maps) if maps is not None else root
    images = _require_dir(root / "images", "RobotCar images")
    unknown = sorted(set(conditions or ()) - set(ROBOTCAR_CONDITIONS))
    if unknown:
        raise ValueError(f"unknown RobotCar condition {', '.join(unknown)}; the conditions are "
                         f"{', '.join(ROBOTCAR_CONDITIONS)}")  # fmt: skip
    if conditions is None:
        conditions = [c for c in ROBOTCAR_CONDITIONS if (images / c).is_dir()]
    intrinsics = {
        camera: read_robotcar_intrinsics(path)
        for camera in ROBOTCAR_CAMERAS
        if (path := root / "intrinsics" / f"{camera}_intrinsics.txt").is_file()
    }
    sfm = find_model([maps / MODEL_FOLDER])
    parts = []
    for condition in conditions:
        names = image_names(_require_dir(images / condition, f"RobotCar {condition}"), images)
        listed_file = next(
            (p for folder in (maps, root / "queries", root)
             if (p := folder / f"{condition}_queries_with_intrinsics.txt").is_file()),
            None,
        )  # fmt: skip
        if listed_file is not None:
            listed = read_query_list(listed_file, images)
        else:
            listed = [e for n in names if (e := _robotcar_entry(images, n, intrinsics))]
        by_camera: dict[str, list[QueryEntry]] = {}
        for entry in _with_unlisted(listed, images, names):
            by_camera.setdefault(Path(entry.name).parent.name, []).append(entry)
        groups = tuple(
            QueryGroup(f"^{ROBOTCAR_REFERENCE}/{re.escape(camera)}/", tuple(entries))
            for camera, entries in sorted(by_camera.items())
        )
        parts.append(BenchmarkPart("robotcar", condition, sfm, images, images, groups))
    return parts


def _robotcar_entry(images: Path, name: str, intrinsics: Mapping) -> QueryEntry | None:
    """The generated entry of a RobotCar query (its camera's intrinsics), None without them."""
    camera = intrinsics.get(Path(name).parent.name)
    if camera is None:
        return None
    width, height = image_size(images / name)
    return QueryEntry(name, "SIMPLE_RADIAL", width, height, (*camera, 0.0))


def benchmark_parts(
    benchmark: str,
    root: str | Path,
    maps: str | Path | None = None,
    slices: Sequence[int] | None = None,
    conditions: Sequence[str] | None = None,
) -> list[BenchmarkPart]:
    """The parts of ``benchmark`` (``aachen``, ``cmu`` or ``robotcar``) under ``root``;
    ``slices`` for CMU, ``conditions`` for RobotCar (None: see :func:`cmu_parts`,
    :func:`robotcar_parts`)."""
    root = Path(root)
    _require_dir(root, f"{benchmark} dataset folder")
    if benchmark == "aachen":
        return aachen_parts(root, maps)
    if benchmark == "cmu":
        return cmu_parts(root, slices, maps)
    if benchmark == "robotcar":
        return robotcar_parts(root, conditions, maps)
    raise ValueError(f"unknown benchmark {benchmark!r}; choose one of {', '.join(BENCHMARKS)}")
