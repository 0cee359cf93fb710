"""The benchmarks' published layouts: parts, maps, queries and their cameras, ground truth,
submission names, and the errors for what is missing."""

import shutil

import numpy as np
import pytest

from dran_lightning.io.dataset_layouts import (
    aachen_parts,
    benchmark_parts,
    cmu_parts,
    read_robotcar_intrinsics,
    robotcar_parts,
    submission_name,
)
from tests.commands.benchmark_layouts import WRITERS


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("layouts")
    return {name: write(tmp) for name, write in WRITERS.items()}


def test_submission_names():
    assert submission_name("aachen", "query/night/nexus5x/IMG_1.jpg") == "IMG_1.jpg"
    assert submission_name("cmu", "img_00122_c1_1303398475046031us.jpg") == (
        "img_00122_c1_1303398475046031us.jpg"
    )
    assert submission_name("robotcar", "night-rain/rear/1417.jpg") == "rear/1417.jpg"
    for benchmark, name in (("aachen", "IMG_1.jpg"), ("robotcar", "rear/1417.jpg")):
        assert submission_name(benchmark, name) == name  # already submission names


def test_aachen_part(layouts, tmp_path):
    layout = layouts["aachen"]
    (part,) = aachen_parts(layout.root)
    assert part.sfm == layout.root / "sfm_superpoint+superglue"
    assert part.map_images == part.query_images == layout.root / "images/images_upright"
    assert [e.name for e in part.entries] == layout.queries["aachen"]
    assert {e.name: e.intrinsics for e in part.entries} == layout.cameras
    assert {part.condition_of(e.name) for e in part.entries} == {"day", "night"}
    assert part.groups[0].retrieval_filter is None and part.ground_truth is None
    # hloc's pipeline keeps images_upright/ directly under the dataset folder
    moved = tmp_path / "aachen"
    shutil.copytree(layout.root, moved)
    (moved / "images/images_upright").rename(moved / "images_upright")
    assert aachen_parts(moved)[0].query_images == moved / "images_upright"
    shutil.rmtree(moved / "sfm_superpoint+superglue")
    with pytest.raises(FileNotFoundError, match=r"no COLMAP model in .*sfm_superpoint\+superglue"):
        aachen_parts(moved)
    with pytest.raises(FileNotFoundError, match="Aachen images not found"):
        aachen_parts(tmp_path)


def test_cmu_parts(layouts, tmp_path):
    layout = layouts["cmu"]
    (test_slice,) = cmu_parts(layout.root, maps=layout.maps)  # the test slices present
    assert test_slice.name == "slice2"
    assert test_slice.sfm == layout.root / "slice2/sparse"  # no other model: the SIFT one
    assert test_slice.map_images == layout.root / "slice2/database"
    assert test_slice.query_images == layout.root / "slice2/query"
    assert [e.name for e in test_slice.entries] == layout.queries["slice2"]
    assert {e.model for e in test_slice.entries} == {"OPENCV"}
    assert test_slice.ground_truth is None
    train = cmu_parts(layout.root, [8], layout.maps)[0]
    assert train.sfm == layout.maps / "slice8/sfm_superpoint+superglue/model"
    assert [e.name for e in train.entries] == layout.queries["slice8"]  # no list: the folder
    assert list(train.ground_truth) == list(layout.gt["slice8"])
    for name, (q, t) in layout.gt["slice8"].items():  # the centres became translations
        np.testing.assert_allclose(train.ground_truth[name][0], q, atol=1e-12)
        np.testing.assert_allclose(train.ground_truth[name][1], t, atol=1e-9)
    with pytest.raises(FileNotFoundError, match="CMU slice 9 not found"):
        cmu_parts(layout.root, [9])
    only_training = tmp_path / "cmu"
    (only_training / "slice8").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"no test slice .* found slice8"):
        cmu_parts(only_training)


def test_robotcar_parts(layouts):
    layout = layouts["robotcar"]
    parts = robotcar_parts(layout.root, maps=layout.maps)
    assert [p.name for p in parts] == ["night", "sun"]
    for part in parts:
        assert part.sfm == layout.maps / "sfm_superpoint+superglue"
        assert part.map_images == part.query_images == layout.root / "images"
        assert [e.name for e in part.entries] == layout.queries[part.name]
        assert [g.retrieval_filter for g in part.groups] == [
            "^overcast-reference/left/", "^overcast-reference/rear/"]  # fmt: skip
        for group in part.groups:
            camera = group.retrieval_filter.split("/")[1]
            assert all(e.name.split("/")[1] == camera for e in group.entries)
        f, cx, cy = read_robotcar_intrinsics(layout.root / "intrinsics/rear_intrinsics.txt")
        for e in part.entries:  # generated: SIMPLE_RADIAL at the image's own size, k = 0
            assert (e.model, e.width, e.height, e.intrinsics) == ("SIMPLE_RADIAL", 128, 128, "list")
            assert e.params == (f, cx, cy, 0.0)
    assert [p.name for p in benchmark_parts("robotcar", layout.root, layout.maps,
                                            conditions=["sun"])] == ["sun"]  # fmt: skip
    with pytest.raises(ValueError, match="unknown RobotCar condition fog"):
        robotcar_parts(layout.root, ["fog"], layout.maps)
    with pytest.raises(FileNotFoundError, match="RobotCar dawn not found"):
        robotcar_parts(layout.root, ["dawn"], layout.maps)


def test_robotcar_intrinsics_files_are_checked(tmp_path):
    path = tmp_path / "rear_intrinsics.txt"
    path.write_text("fx: 400.0\nfy: 400.0\ncx: 508.2\ncy: 498.2\n")
    assert read_robotcar_intrinsics(path) == (400.0, 508.2, 498.2)
    path.write_text("fx: 400.0\nfy: 410.0\ncx: 508.2\ncy: 498.2\n")
    with pytest.raises(ValueError, match=r"rear_intrinsics.txt: fx = 400.0 and fy = 410.0 differ"):
        read_robotcar_intrinsics(path)
    path.write_text("fx: 400.0\nfy:\n")
    with pytest.raises(ValueError, match="expected fx, fy, cx, cy as the 2nd field"):
        read_robotcar_intrinsics(path)


def test_an_absent_dataset_folder_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=f"cmu dataset folder not found: {tmp_path}/x"):
        benchmark_parts("cmu", tmp_path / "x")
    with pytest.raises(ValueError, match="unknown benchmark 'inloc'"):
        benchmark_parts("inloc", tmp_path)
