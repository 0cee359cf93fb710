import cv2
import numpy as np
import pytest

from dran_lightning.world import (
    CONDITIONS,
    appearance,
    camera_pose,
    make_scene,
    pinhole_K,
    raycast,
    render,
)
from dran_lightning.world.trajectory import QueryPerturbation, db_pose, path_frame, query_pose

SIZE = (96, 72)


@pytest.fixture(scope="module")
def street():
    return make_scene("street", seed=3)


def _lift(view, step=3):
    """World points (N, 3) and pixels (N, 2) of every ``step``-th pixel with a surface."""
    ys, xs = np.mgrid[0 : view.depth.shape[0] : step, 0 : view.depth.shape[1] : step]
    z = view.depth[ys, xs]
    ok = z > 0
    xs, ys, z = xs[ok], ys[ok], z[ok]
    K, T = view.K, view.cam_from_world
    p_cam = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], 1)
    return (p_cam - T[:3, 3]) @ T[:3, :3], np.stack([xs, ys], 1)


def _project(view, xyz):
    T, K = view.cam_from_world, view.K
    p = xyz @ T[:3, :3].T + T[:3, 3]
    uv = p[:, :2] / p[:, 2:] @ K[:2, :2].T + K[:2, 2]
    return uv, p[:, 2]


def test_camera_pose_axes():
    T = camera_pose([1.0, 2.0, 1.5], yaw_deg=90.0)
    # looking along +y with z up: camera x (right) is world +x, camera y (down) is world -z
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ [1.0, 2.0, 1.5] + T[:3, 3], 0.0, atol=1e-12)


def test_query_heights_follow_a_symmetric_or_a_given_range(street):
    """A number h gives heights within the path's +-h, a pair (lo, hi) within [lo, hi] of it."""

    def heights(height):
        rng = np.random.default_rng(0)
        poses = [
            query_pose(street, 10.0, rng, QueryPerturbation(height=height)) for _ in range(200)
        ]
        return np.array([(-T[:3, :3].T @ T[:3, 3])[2] for T in poses]) - street.path[0, 2]

    symmetric, shifted = heights(0.8), heights((-0.6, 1.0))
    assert -0.8 <= symmetric.min() < -0.7 and 0.7 < symmetric.max() <= 0.8
    assert -0.6 <= shifted.min() < -0.5 and 0.9 < shifted.max() <= 1.0


def test_ground_depth_is_exact(street):
    """Ground pixels of a level camera at height h have z-depth h * fy / (y - cy)."""
    K = pinhole_K(*SIZE)
    T = camera_pose([10.0, 0.0, 1.6], yaw_deg=0.0)
    hits = raycast(street, T, K, SIZE)
    ys, xs = np.nonzero(hits.surface == 0)  # quad 0 is the ground plane
    assert len(ys) > 500
    np.testing.assert_allclose(hits.depth[ys, xs], 1.6 * K[1, 1] / (ys - K[1, 2]), rtol=1e-4)
    assert (hits.depth[hits.surface < 0] == 0).all() and (hits.depth[hits.surface >= 0] > 0).all()


def test_render_deterministic_and_in_range(street):
    K = pinhole_K(*SIZE)
    T = db_pose(street, 1, 4.0)
    a = render(street, T, K, SIZE, "night", seed=5)
    b = render(street, T, K, SIZE, "night", seed=5)
    c = render(street, T, K, SIZE, "night", seed=6)
    assert a.image.shape == (72, 96, 3) and a.image.dtype == np.float32
    assert 0.0 <= a.image.min() and a.image.max() <= 1.0
    np.testing.assert_array_equal(a.image, b.image)
    assert np.abs(a.image - c.image).mean() > 1e-3  # only the sensor noise differs
    np.testing.assert_array_equal(make_scene("street", 3).origins, street.origins)


@pytest.mark.parametrize("kind", ["street", "room", "courtyard"])
def test_views_are_geometrically_and_photometrically_consistent(kind):
    """Points lifted from one view's depth land on the same colours in a nearby view."""
    scene = make_scene(kind, seed=1)
    K = pinhole_K(*SIZE)
    point, heading = path_frame(scene, 0.5)
    T_a = camera_pose(point, heading + scene.yaw_offsets_deg[0])
    T_b = camera_pose(
        point + np.array([0.2, 0.15, 0.05]), heading + scene.yaw_offsets_deg[0] + 4.0, 2.0
    )
    look = appearance("overcast")  # no sun: shading is view independent, like the albedo
    view_a, view_b = (render(scene, T, K, SIZE, look, seed=0) for T in (T_a, T_b))
    xyz, px_a = _lift(view_a)
    uv, z = _project(view_b, xyz)
    r = np.round(uv).astype(int)
    inside = (r[:, 0] >= 0) & (r[:, 1] >= 0) & (r[:, 0] < SIZE[0]) & (r[:, 1] < SIZE[1])
    r, z, px_a = r[inside], z[inside], px_a[inside]
    depth_b = view_b.depth[r[:, 1], r[:, 0]]
    visible = np.abs(depth_b - z) < 0.02 * z
    assert visible.mean() > 0.6
    col_a = view_a.image[px_a[visible, 1], px_a[visible, 0]]
    col_b = view_b.image[r[visible, 1], r[visible, 0]]
    err = np.abs(col_a - col_b).mean()
    shuffled = np.abs(col_a - np.random.default_rng(0).permutation(col_b)).mean()
    assert err < 0.4 * shuffled, (err, shuffled)
    # the textures have contrast: neighbouring pixels differ
    assert np.abs(np.diff(view_a.image, axis=1)).mean() > 0.01


def test_conditions_change_appearance(street):
    K = pinhole_K(*SIZE)
    T = db_pose(street, 0, 2.0)
    day = render(street, T, K, SIZE, "day")
    night = render(street, T, K, SIZE, "night")
    np.testing.assert_array_equal(day.depth, night.depth)
    assert night.image.mean() < 0.6 * day.image.mean()
    for condition in CONDITIONS:
        view = render(street, T, K, SIZE, condition)
        assert np.isfinite(view.image).all()
    assert render(street, T, K, SIZE, "winter").image.mean() > day.image.mean()
    with pytest.raises(ValueError, match="appearance condition"):
        render(street, T, K, SIZE, "rainbow")
    with pytest.raises(ValueError, match="scene kind"):
        make_scene("castle", 0)


def test_supersampling_antialiases(street):
    """Supersampled views keep the exact depth and agree better across viewpoints."""
    from dataclasses import replace

    K = pinhole_K(*SIZE)
    point, heading = path_frame(street, 8.0)
    T_a = camera_pose(point, heading + 40.0)
    T_b = camera_pose(point + np.array([0.4, 0.2, 0.0]), heading + 44.0)
    look = replace(appearance("overcast"), noise_std=0.0)
    errors = []
    for s in (1, 3):
        view_a, view_b = (render(street, T, K, SIZE, look, supersample=s) for T in (T_a, T_b))
        xyz, px_a = _lift(view_a, step=1)
        uv, z = _project(view_b, xyz)
        r = np.round(uv).astype(int)
        ok = (r >= 0).all(1) & (r[:, 0] < SIZE[0]) & (r[:, 1] < SIZE[1])
        ok[ok] &= np.abs(view_b.depth[r[ok, 1], r[ok, 0]] - z[ok]) < 0.01 * z[ok]
        maps = uv[ok].astype(np.float32)[:, None]
        seen_b = cv2.remap(view_b.image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)[:, 0]
        diff = view_a.image[px_a[ok, 1], px_a[ok, 0]] - seen_b
        errors.append(np.abs(diff).mean())
        np.testing.assert_array_equal(view_a.depth, raycast(street, T_a, K, SIZE).depth)
    assert errors[1] < 0.85 * errors[0], errors
    with pytest.raises(ValueError, match="supersample"):
        render(street, T_a, K, SIZE, supersample=0)


def test_pinhole_lift_and_project_are_inverse():
    from dran_lightning.world.pinhole import lift, project

    K = np.array([[300.0, 0, 159.5], [0, 310.0, 119.5], [0, 0, 1]])
    xy = np.array([[0.0, 0.0], [159.5, 119.5], [300.2, 17.9]])
    depth = np.array([1.0, 2.5, 40.0])
    p = lift(K, xy, depth)
    assert np.allclose(p[1], [0.0, 0.0, 2.5]) and np.allclose(p[:, 2], depth)
    assert np.allclose(project(K, p), xy, atol=1e-9)
    per_point = np.stack([K, 2 * K, K])
    per_point[:, 2, 2] = 1
    assert np.allclose(project(per_point, lift(per_point, xy, depth)), xy, atol=1e-9)
