import numpy as np
import pytest

from dran_lightning.io.lists import (
    QueryEntry,
    condition_of,
    read_poses,
    read_query_list,
    write_poses,
    write_query_list,
)


def test_query_list_round_trip_and_camera(tmp_path):
    path = tmp_path / "q.txt"
    path.write_text(
        "# comment\n"
        "query/day/0.png PINHOLE 640 480 500 510 320 240\n"
        "\n"
        "query/night/1.png SIMPLE_RADIAL 320 240 300 160 120 -0.01\n"
    )
    entries = read_query_list(path)
    assert [e.name for e in entries] == ["query/day/0.png", "query/night/1.png"]
    assert entries[1].condition == "query/night"
    cam = entries[0].camera()
    # COLMAP's +0.5 pixel-centre shift is removed.
    np.testing.assert_allclose(cam.c.numpy(), [319.5, 239.5])
    np.testing.assert_allclose(cam.f.numpy(), [500, 510])
    out = tmp_path / "q2.txt"
    write_query_list(out, entries)
    assert read_query_list(out) == entries


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("a.png PINHOLE 640", "expected 'name MODEL W H params"),
        ("a.png PINHOLE 640 x 1 2 3 4", "width/height must be integers"),
        ("a.png FISHEYE_X 640 480 1 2 3 4", "unsupported camera model"),
        ("a.png PINHOLE 640 480 1 2 3", "expects 4 parameters"),
        ("a.png PINHOLE 0 480 1 2 3 4", "must be positive"),
        ("a.png PINHOLE 640 480 1 nan 3 4", "finite"),
    ],
)
def test_query_list_malformed_line_names_line_number(tmp_path, line, message):
    path = tmp_path / "q.txt"
    path.write_text("ok.png PINHOLE 640 480 500 500 320 240\n# c\n" + line + "\n")
    with pytest.raises(ValueError, match=message) as info:
        read_query_list(path)
    assert f"{path}:3:" in str(info.value)


def test_query_list_missing_empty_duplicate(tmp_path):
    with pytest.raises(FileNotFoundError, match="list file not found"):
        read_query_list(tmp_path / "nope.txt")
    (tmp_path / "e.txt").write_text("# nothing\n")
    with pytest.raises(ValueError, match="no entries"):
        read_query_list(tmp_path / "e.txt")
    (tmp_path / "d.txt").write_text("a.png PINHOLE 4 4 1 1 2 2\na.png PINHOLE 4 4 1 1 2 2\n")
    with pytest.raises(ValueError, match="already listed on line 1"):
        read_query_list(tmp_path / "d.txt")


def test_poses_round_trip_normalises_quaternion(tmp_path):
    poses = {
        "query/a.png": (np.array([-2.0, 0.0, 0.0, 0.0]), np.array([1.0, 2.0, 3.0])),
        "b.png": (np.array([0.5, 0.5, -0.5, 0.5]), np.array([0.0, -1e-9, 7.25])),
    }
    path = tmp_path / "poses.txt"
    write_poses(path, poses)
    back = read_poses(path)
    assert list(back) == list(poses)
    np.testing.assert_allclose(back["query/a.png"][0], [1, 0, 0, 0])
    np.testing.assert_array_equal(back["b.png"][1], poses["b.png"][1])
    assert not (tmp_path / "poses.txt.tmp").exists()


def test_poses_malformed(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text("a 1 0 0 0 0 0 0\nb 1 0 0 0 0 0\n")
    with pytest.raises(ValueError, match=r"p.txt:2: expected 'name qw"):
        read_poses(path)
    path.write_text("a 0 0 0 0 0 0 0\n")
    with pytest.raises(ValueError, match="zero quaternion"):
        read_poses(path)
    path.write_text("a 1 0 0 0 0 0 0\na 1 0 0 0 0 0 0\n")
    with pytest.raises(ValueError, match="duplicate"):
        read_poses(path)


def test_condition_of():
    assert condition_of("query/night/x.png") == "query/night"
    assert condition_of("x.png") == ""
    assert QueryEntry("a/b.png", "PINHOLE", 2, 2, (1, 1, 1, 1)).condition == "a"
