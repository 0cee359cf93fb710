import numpy as np
import pycolmap
import pytest

from dran_lightning.io.colmap import model_files, read_model
from tests.localization.helpers import make_reconstruction


def test_read_model_arrays_match_pycolmap(tmp_path):
    path, _, poses = make_reconstruction(tmp_path, num_images=3, num_points=50)
    model = read_model(path)
    assert model.image_names == ("db/000.png", "db/001.png", "db/002.png")
    assert model.camera_models == ("PINHOLE",) * 3
    np.testing.assert_allclose(model.cameras[0, 4:6], [159.5, 119.5])  # -0.5 shift
    for i, cfw in enumerate(poses):
        np.testing.assert_allclose(model.R_cam_from_world[i], cfw.rotation.matrix(), atol=1e-12)
        np.testing.assert_allclose(model.t_cam_from_world[i], cfw.translation, atol=1e-12)
    rec = pycolmap.Reconstruction(str(path))
    for k, pid in enumerate(model.point3D_ids):
        point = rec.points3D[int(pid)]
        np.testing.assert_allclose(model.points3D[k], point.xyz)
        assert model.track_lengths[k] == point.track.length()
        observers = {e.image_id for e in point.track.elements}
        for i, image_id in enumerate(model.image_ids):
            assert (k in model.observations[i]) == (image_id in observers)
    long = model.observed_points(0, min_track_length=3)
    assert np.all(model.track_lengths[long] >= 3)
    assert model.index("db/001.png") == 1
    with pytest.raises(KeyError, match="not in the model"):
        model.index("nope.png")
    assert [p.name for p in model_files(path)][:2] == ["cameras.bin", "frames.bin"]


def test_read_model_text_format(tmp_path):
    path, _, _ = make_reconstruction(tmp_path, num_images=2, num_points=20)
    text = tmp_path / "text"
    text.mkdir()
    pycolmap.Reconstruction(str(path)).write_text(str(text))
    a, b = read_model(path), read_model(text)
    np.testing.assert_allclose(a.points3D, b.points3D)
    np.testing.assert_allclose(a.t_cam_from_world, b.t_cam_from_world)


def test_read_model_bad_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="directory not found"):
        read_model(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"missing cameras\.bin/\.txt"):
        read_model(tmp_path / "empty")

    path, _, _ = make_reconstruction(tmp_path / "a", num_images=2, num_points=20)
    with pytest.raises(FileNotFoundError, match=r"2 of 2 images .* absent") as info:
        read_model(path, image_root=tmp_path / "a")
    assert "db/000.png" in str(info.value)

    rec = pycolmap.Reconstruction(str(path))
    for pid in list(rec.point3D_ids()):
        rec.delete_point3D(pid)
    noPoints = tmp_path / "nopoints"
    noPoints.mkdir()
    rec.write(str(noPoints))
    with pytest.raises(ValueError, match="no 3D points"):
        read_model(noPoints)

    empty = tmp_path / "noimages"
    empty.mkdir()
    pycolmap.Reconstruction().write(str(empty))
    with pytest.raises(ValueError, match="no registered images"):
        read_model(empty)

    fisheye, _, _ = make_reconstruction(
        tmp_path / "f", 2, 20, model="OPENCV_FISHEYE", params=(200, 200, 160, 120, 0, 0, 0, 0)
    )
    with pytest.raises(ValueError, match="unsupported camera model 'OPENCV_FISHEYE'"):
        read_model(fisheye)

    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        (corrupt / name).write_bytes(b"\x01\x02garbage")
    with pytest.raises(ValueError, match="cannot read the COLMAP model"):
        read_model(corrupt)
