import re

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


def test_overwritten_references_name_file_and_record(tmp_path):
    """Bytes overwritten in images.bin that COLMAP reports only as ``Check failed`` (no file)."""
    path, _, _ = make_reconstruction(tmp_path / "m", num_images=3, num_points=60)
    original = (path / "images.bin").read_bytes()
    name = b"db/000.png\0"
    first = original.index(name) + len(name) + 8  # image 0's first 2D point (x, y, point3D id)
    data = bytearray(original)
    data[first + 16 : first + 20] = b"\xff\xff\xff\xff"
    (path / "images.bin").write_bytes(bytes(data))
    with pytest.raises(ValueError) as info:
        read_model(path)
    message = str(info.value)
    assert "Check failed" not in message
    assert re.search(
        rf"{path}/points3D\.bin, point \d+ \(id \d+\) at byte \d+: its track names 2D point 0 of "
        rf"image 1, whose 3D point id is \d+ in {path}/images\.bin, image 0 at byte 8: the files "
        "disagree",
        message,
    ), message
    data = bytearray(original)
    data[8:12] = (9).to_bytes(4, "little")  # image 1 becomes image 9
    (path / "images.bin").write_bytes(bytes(data))
    absent = r"points3D\.bin, point 0 \(id 1\) at byte 8: its track names image 1, absent from "
    with pytest.raises(ValueError, match=absent + rf"{path}/images\.bin"):
        read_model(path)
    data = bytearray(original)
    data[original.index(name)] = 0xFF
    (path / "images.bin").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"images\.bin: the name of image 0 \(id 1, record at "
                                         r"byte 8\) is not UTF-8 text"):  # fmt: skip
        read_model(path)
    (path / "images.bin").write_bytes(original)
    frames = bytearray((path / "frames.bin").read_bytes())
    frames[8:12] = b"\xff\xff\xff\xff"
    (path / "frames.bin").write_bytes(bytes(frames))
    with pytest.raises(ValueError, match=r"frames\.bin: frame 0 \(byte 8\) has the invalid frame"):
        read_model(path)


def test_non_numeric_text_fields_name_file_and_line(tmp_path):
    path, _, _ = make_reconstruction(tmp_path / "m", num_images=2, num_points=20)
    text = tmp_path / "text"
    text.mkdir()
    pycolmap.Reconstruction(str(path)).write_text(str(text))
    files = {p.name: p.read_text() for p in text.iterdir()}

    def edit(name: str, line: int, field: int, token: str) -> int:
        """Replace a field of the line-th data line; returns its line number."""
        lines = files[name].splitlines()
        numbers = [i for i, li in enumerate(lines) if li.strip() and not li.startswith("#")]
        fields = lines[numbers[line]].split()
        fields[field] = token
        lines[numbers[line]] = " ".join(fields)
        (text / name).write_text("\n".join(lines) + "\n")
        return numbers[line] + 1

    cases = [
        ("cameras.txt", 0, 5, "abc", "a camera parameter must be a finite number, got 'abc'"),
        ("cameras.txt", 0, 2, "320.5", "WIDTH must be an integer, got '320.5'"),
        ("images.txt", 0, 3, "1e400", "QW QX QY QZ TX TY TZ must be a finite number, got '1e400'"),
        ("points3D.txt", 3, 2, "nan", "X Y Z must be a finite number, got 'nan'"),
        ("points3D.txt", 3, 9, "-1", None),  # a 2D point index before the first
        ("rigs.txt", 0, 2, "LIDAR", "unknown sensor type 'LIDAR' (expected CAMERA or IMU)"),
        ("frames.txt", 1, 5, "x", "RIG_FROM_WORLD must be a finite number, got 'x'"),
    ]
    for name, line, field, token, expected in cases:
        lineno = edit(name, line, field, token)
        with pytest.raises(ValueError) as info:
            read_model(text)
        message = str(info.value)
        if expected is None:
            assert re.search(rf"points3D\.txt:{lineno}: its track names 2D point -1 of image \d+",
                             message), message  # fmt: skip
        else:
            assert f"{text / name}:{lineno}: {expected}" in message, message
        (text / name).write_text(files[name])
    read_model(text)


def test_keypoint_order_follows_the_images_2d_points(tmp_path):
    """observed_points(order="keypoints") lists an image's points as its 2D points do (each at
    its first one), the order in which the reference collects them; "index" sorts them."""
    path, _, _ = make_reconstruction(tmp_path, num_images=3, num_points=50)
    model = read_model(path)
    rec = pycolmap.Reconstruction(str(path))
    index = {int(pid): k for k, pid in enumerate(model.point3D_ids)}
    for i, image_id in enumerate(model.image_ids):
        points2D = rec.image(int(image_id)).points2D
        expected = list(dict.fromkeys(index[p.point3D_id] for p in points2D if p.has_point3D()))
        long = [k for k in expected if model.track_lengths[k] >= 3]
        assert model.observed_points(i, 3, order="keypoints").tolist() == long
        assert model.observed_points(i, 3).tolist() == sorted(long) != long
    with pytest.raises(ValueError, match="order must be"):
        model.observed_points(0, order="random")
