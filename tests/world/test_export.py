import numpy as np
import pycolmap
import pytest

from dran_lightning.io.images import read_image
from dran_lightning.world import export_scene, make_scene, raycast
from dran_lightning.world.export import rotation_to_quaternion


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    return export_scene(
        root,
        seed=2,
        num_db=8,
        queries_per_condition=2,
        conditions=("day", "night"),
        image_size=(160, 120),
    )


def _read_table(path):
    rows = [line.split() for line in path.read_text().splitlines()]
    return {r[0]: r[1:] for r in rows}


def test_layout_and_lists(bench):
    assert bench.sfm.is_dir() and (bench.sfm / "points3D.bin").is_file()
    assert len(bench.db_names) == 8 and len(bench.query_names) == 4
    for name in bench.db_names + bench.query_names:
        assert read_image(bench.images / name).shape == (120, 160, 3)
    assert (
        bench.query_names[0] == "query/day/0000.png"
        and bench.query_names[-1] == "query/night/0001.png"
    )
    intrinsics, poses = _read_table(bench.queries), _read_table(bench.gt_poses)
    assert list(intrinsics) == list(bench.query_names) == list(poses)
    model, w, h, *params = intrinsics["query/night/0000.png"]
    assert (model, w, h) == ("PINHOLE", "160", "120") and len(params) == 4
    assert float(params[2]) == 80.0 and float(params[3]) == 60.0  # COLMAP: centre at W/2, H/2
    q = np.array(poses["query/day/0000.png"][:4], float)
    assert abs(np.linalg.norm(q) - 1) < 1e-9 and q[0] >= 0
    night = read_image(bench.images / "query/night/0000.png").mean()
    assert night < read_image(bench.images / "query/day/0000.png").mean()


def test_model_is_an_sfm_map_consistent_with_the_scene(bench):
    rec = pycolmap.Reconstruction(str(bench.sfm))
    assert rec.num_reg_images() == 8 and rec.num_points3D() > 150
    assert sorted(im.name for im in rec.images.values()) == sorted(bench.db_names)
    world = make_scene("street", 2)
    depth = {}
    errors, depth_ratio, lengths = [], [], []
    for point in rec.points3D.values():
        lengths.append(point.track.length())
        for element in point.track.elements:
            image = rec.images[element.image_id]
            camera = rec.cameras[image.camera_id]
            p_cam = image.cam_from_world() * point.xyz
            uv = camera.img_from_cam(p_cam[None])[0]
            errors.append(np.linalg.norm(uv - image.points2D[element.point2D_idx].xy))
            if image.image_id not in depth:
                T = np.eye(4)
                T[:3] = image.cam_from_world().matrix()
                K = camera.calibration_matrix()
                K[:2, 2] -= 0.5  # COLMAP -> pixel-centre convention
                depth[image.image_id] = raycast(world, T, K, (160, 120)).depth
            x, y = np.round(uv - 0.5).astype(int)
            depth_ratio.append(depth[image.image_id][y, x] / p_cam[2])
    assert min(lengths) >= 3 and max(lengths) >= 5
    assert np.mean(errors) < 0.5 and np.max(errors) < 2.0
    # the points lie on the rendered surfaces (pixel-rounding slack at grazing angles)
    assert np.median(np.abs(np.array(depth_ratio) - 1)) < 0.01


def test_queries_are_off_the_db_trajectory(bench):
    rec = pycolmap.Reconstruction(str(bench.sfm))
    db_centres = np.array([im.projection_center() for im in rec.images.values()])
    for name, row in _read_table(bench.gt_poses).items():
        qw, qx, qy, qz, *t = map(float, row)
        R = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()
        centre = -R.T @ np.array(t)
        assert 0.3 < np.linalg.norm(db_centres - centre, axis=1).min() < 4.0, name


def test_query_images_are_seen_from_their_gt_poses(bench):
    """A re-render from the GT pose correlates with the written day query, other poses less."""
    from dran_lightning.io.lists import read_poses
    from dran_lightning.world import pinhole_K, render

    world, K = make_scene("street", 2), pinhole_K(160, 120)
    poses = read_poses(bench.gt_poses)

    def gray_render(name):
        q, t = poses[name]
        T = np.eye(4)
        T[:3, :3] = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
        T[:3, 3] = t
        return render(world, T, K, (160, 120), "day").image.mean(2)

    def ncc(x, y):
        x, y = x - x.mean(), y - y.mean()
        return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))

    written = read_image(bench.images / "query/day/0000.png").mean(2)
    assert ncc(written, gray_render("query/day/0000.png")) > 0.9
    assert ncc(written, gray_render("query/day/0001.png")) < 0.6


def test_quaternion_convention():
    R = pycolmap.Rotation3d(np.array([0.3, -0.2, 0.1])).matrix()
    q = rotation_to_quaternion(R)
    back = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
    np.testing.assert_allclose(back, R, atol=1e-12)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_db"):
        export_scene(tmp_path, num_db=1)
    with pytest.raises(ValueError, match="appearance condition"):
        export_scene(tmp_path, num_db=4, conditions=("fog!",))


def test_queries_take_their_own_field_of_view(tmp_path):
    """With ``query_fov_deg`` the queries' focal (0.7 W) differs from the map camera's (0.9 W),
    and the query image is the view through the listed focal."""
    from dran_lightning.io.lists import read_query_list
    from dran_lightning.world import pinhole_K, render

    fov = lambda focal: 2 * np.degrees(np.arctan(0.5 / focal))  # noqa: E731
    bench = export_scene(
        tmp_path, seed=4, num_db=4, queries_per_condition=1, conditions=("day",),
        image_size=(160, 120), fov_deg=fov(0.9), query_fov_deg=fov(0.7),
    )  # fmt: skip
    camera = pycolmap.Reconstruction(str(bench.sfm)).cameras[1]
    np.testing.assert_allclose(camera.params[:2], 0.9 * 160)
    entry = read_query_list(bench.queries)[0]
    np.testing.assert_allclose(entry.camera().data[2:4].numpy(), 0.7 * 160)
    pose = _read_table(bench.gt_poses)[entry.name]
    T = np.eye(4)
    q = np.array(pose[:4], float)
    T[:3, :3] = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
    T[:3, 3] = np.array(pose[4:], float)
    written = read_image(bench.images / entry.name).mean(2)
    world = make_scene("street", 4)
    gray = {
        f: render(world, T, pinhole_K(160, 120, fov(f)), (160, 120), "day").image.mean(2)
        for f in (0.7, 0.9)
    }
    assert _ncc(written, gray[0.7]) > 0.9 > _ncc(written, gray[0.9])


def _ncc(x, y):
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "OPENCV"])
def test_distorted_queries_match_their_camera(tmp_path, model):
    """Pixels of a distorted query lifted with the listed camera and the GT pose lie on the
    surface rendered there; ignoring the distortion puts them far off it."""
    import torch

    from dran_lightning.geometry import Camera, Pose
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.world.render import render_distorted

    bench = export_scene(
        tmp_path,
        seed=4,
        num_db=4,
        queries_per_condition=1,
        conditions=("day",),
        image_size=(160, 120),
        query_model=model,
    )
    world = make_scene("street", 4)
    entry = read_query_list(bench.queries)[0]
    assert entry.model == model
    camera = entry.camera()
    pose = Pose.from_colmap(*map(torch.tensor, read_poses(bench.gt_poses)[entry.name]))
    fx, fy, cx, cy = camera.data[2:6].tolist()
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    view = render_distorted(world, pose.matrix().numpy(), K, camera.dist.tolist(), (160, 120))
    ys, xs = np.nonzero(view.surface >= 0)
    p2d = torch.tensor(np.stack([xs, ys], 1), dtype=torch.float64)
    z = torch.tensor(view.depth[ys, xs], dtype=torch.float64)
    quads = view.surface[ys, xs]
    off_plane = []
    for cam in (camera, Camera(torch.cat([camera.data[:6], torch.zeros(4)]), "PINHOLE")):
        xyz = pose.inv().transform(cam.unproject(p2d, z)).numpy()
        d = np.einsum("nd,nd->n", world.normals[quads], xyz - world.origins[quads])
        off_plane.append(np.median(np.abs(d)))
    assert off_plane[0] < 1e-3 and off_plane[1] > 20 * off_plane[0], off_plane
