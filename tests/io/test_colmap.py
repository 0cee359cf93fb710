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


def _truncations(size: int) -> list[int]:
    cuts = {0, 1, 7, 8, 9, 100, 1000, size // 3, size // 2, size - 9, size - 1}
    return sorted(c for c in cuts if 0 <= c < size)


@pytest.mark.parametrize("name", ["cameras.bin", "images.bin", "points3D.bin", "frames.bin",
                                  "rigs.bin"])  # fmt: skip
def test_truncated_binary_file_is_named(tmp_path, name):
    path, _, _ = make_reconstruction(tmp_path / "m", num_images=3, num_points=60)
    data = (path / name).read_bytes()
    for size in _truncations(len(data)):
        (path / name).write_bytes(data[:size])
        with pytest.raises(ValueError, match=rf"cannot read the COLMAP model .*{name}"):
            read_model(path)
    (path / name).write_bytes(data + b"\0" * 5)
    with pytest.raises(ValueError, match=rf"{name}: 5 bytes after the last record"):
        read_model(path)


def test_overwritten_counts_never_allocate(tmp_path):
    path, _, _ = make_reconstruction(tmp_path / "m", num_images=3, num_points=60)
    data = bytearray((path / "points3D.bin").read_bytes())
    data[8 + 43 : 8 + 51] = (2**40).to_bytes(8, "little")  # the first track: 8 TB
    (path / "points3D.bin").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"points3D\.bin: truncated: the track of point 0"):
        read_model(path)
    data[:8] = (2**62).to_bytes(8, "little")
    (path / "points3D.bin").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"points3D\.bin: announces 4611686018427387904 points"):
        read_model(path)


def test_binary_model_references_and_models(tmp_path):
    path, _, _ = make_reconstruction(tmp_path / "m", num_images=2, num_points=20)
    cameras = bytearray((path / "cameras.bin").read_bytes())
    cameras[8:12] = (7).to_bytes(4, "little")  # camera 1 becomes camera 7
    (path / "cameras.bin").write_bytes(bytes(cameras))
    with pytest.raises(ValueError, match=r"images\.bin: images refer to cameras \[1\] absent"):
        read_model(path)
    cameras[12:16] = (99).to_bytes(4, "little")
    (path / "cameras.bin").write_bytes(bytes(cameras))
    with pytest.raises(ValueError, match="camera 0 has the unknown camera model id 99"):
        read_model(path)


def test_truncated_or_malformed_text_model_names_file_and_line(tmp_path):
    path, _, _ = make_reconstruction(tmp_path / "m", num_images=3, num_points=60)
    text = tmp_path / "text"
    text.mkdir()
    pycolmap.Reconstruction(str(path)).write_text(str(text))
    files = {p.name: p.read_text() for p in text.iterdir()}
    for name in ("cameras.txt", "images.txt", "points3D.txt", "frames.txt", "rigs.txt"):
        content = files[name]
        for size in range(len(content) // 5, len(content), max(1, len(content) // 7)):
            (text / name).write_text(content[:size])
            try:
                read_model(text)  # a cut at a line end can leave a valid, smaller model
            except ValueError as err:
                assert str(text) in str(err), err
        (text / name).write_text(content)
    lines = files["cameras.txt"].splitlines()
    (text / "cameras.txt").write_text("\n".join([*lines[:-1], lines[-1] + " 7.5"]) + "\n")
    with pytest.raises(ValueError, match=r"cameras\.txt:\d+: camera model PINHOLE has 4 param"):
        read_model(text)
    (text / "cameras.txt").write_text(files["cameras.txt"])
    images = files["images.txt"].rstrip("\n").splitlines()
    (text / "images.txt").write_text("\n".join(images[:-1]) + "\n")  # the last points line
    with pytest.raises(ValueError, match=r"images\.txt:\d+: truncated: image 3 has no points"):
        read_model(text)
    (text / "images.txt").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(ValueError, match=r"images\.txt: not a text file"):
        read_model(text)
