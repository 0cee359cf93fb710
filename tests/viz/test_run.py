"""Pictures of a localization run: per query (a failed one too) and the 3D view."""

import numpy as np
import pytest

from dran_lightning.cli import main
from dran_lightning.io.images import read_image
from dran_lightning.io.lists import read_poses, read_query_list
from dran_lightning.localization import Localizer
from dran_lightning.viz.run import initial_pose, picture_name, write_run_pictures


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from dran_lightning.world import export_scene

    root = tmp_path_factory.mktemp("bench")  # a street whose day query the embedded model refines
    return export_scene(root / "b", seed=3, num_db=6, queries_per_condition=1,
                            image_size=(240, 180))  # fmt: skip


def check_picture(path, min_drawn=0.1, min_width=1200):
    """Written, wide enough, and showing something: many distinct colours, and a share of
    pixels that are not the white background (pictures of images more than plots on white)."""
    picture = read_image(path)
    assert picture.shape[1] >= min_width, (path, picture.shape)
    colours = np.unique((picture * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 300, (path, len(colours))
    drawn = (picture < 0.9).any(-1).mean()
    assert drawn > min_drawn, (path, drawn)


def test_every_query_gets_a_picture_and_the_map_a_3d_view(bench, tmp_path):
    localizer = Localizer.from_checkpoint(None, lm_iters=5, lm_damping=1e-2)
    localizer.load_map(bench.sfm, bench.images, tmp_path / "db.h5", progress=False)
    entries = read_query_list(bench.queries)
    missing = entries[1].name  # the night query
    (bench.images / missing).rename(tmp_path / "moved.png")
    try:
        results = localizer.localize_list(entries, bench.images, return_details=True)
    finally:
        (tmp_path / "moved.png").rename(bench.images / missing)
    assert results[1].status == "failed" and results[0].status != "failed"
    gt = read_poses(bench.gt_poses)
    names = [r.name for r in results]
    paths = write_run_pictures(tmp_path / "pics", localizer, results, bench.images, bench.sfm, gt,
                               features=names, progress=False)  # fmt: skip
    names = {p.relative_to(tmp_path / "pics").as_posix() for p in paths}
    assert names == {
        "map_3d.png",
        *(f"queries/{picture_name(r.name)}" for r in results),
        *(f"features/{picture_name(r.name)}" for r in results if r.details is not None),
    }
    failed = tmp_path / "pics" / "queries" / picture_name(missing)
    for path in paths:  # the failed query's: its image (there again) and why it failed
        check_picture(path, 0.01 if path in (failed, paths[-1]) else 0.1)
    # The initial pose shown is the one the refinement started from: the PnP pose, the pose of
    # the PnP-only mode.
    located = results[0]
    assert located.status == "refined" and located.num_inliers > 0
    pose, label = initial_pose(located)
    assert label == f"PnP ({located.num_inliers} inliers)"
    pnp_only = localizer.with_options(mode="R+P").localize_list(entries[:1], bench.images)[0]
    np.testing.assert_allclose(pose.matrix().numpy(), pnp_only.q_from_world.matrix().numpy(),
                               atol=1e-9)  # fmt: skip


def test_localize_pictures_flag(bench, tmp_path, capsys):
    args = ["localize", "--sfm", str(bench.sfm), "--images", str(bench.images), "--queries",
            str(bench.queries), "--output", str(tmp_path / "poses.txt"), "--database",
            str(tmp_path / "db.h5"), "--lm-iters", "3",
            "--pictures", str(tmp_path / "pics")]  # fmt: skip
    assert main(args) == 0
    assert f"wrote 2 query pictures and the 3D view to {tmp_path / 'pics'}" in (
        capsys.readouterr().out
    )
    for entry in read_query_list(bench.queries):
        check_picture(tmp_path / "pics" / "queries" / picture_name(entry.name))
    check_picture(tmp_path / "pics" / "map_3d.png", 0.01)
