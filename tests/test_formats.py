"""Parsing of hloc's pose and intrinsics formats: good files, and each kind of bad line."""

import numpy as np
import pytest

from colmap_cd.errors import InputError
from colmap_cd.formats import read_intrinsics, read_poses, rotation_to_qvec, write_intrinsics, write_poses

GOOD_POSE = "q1.jpg 1 0 0 0 0.5 -1 2"


def _write(tmp_path, text, name="f.txt"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_good_poses_with_comments_and_blank_lines(tmp_path):
    path = _write(tmp_path, "# hloc results\n\n" + GOOD_POSE + "\nsub/q2.png 0.7071068 0 0.7071068 0 1 2 3\n")
    entries = read_poses(path)
    assert [e.name for e in entries] == ["q1.jpg", "sub/q2.png"]
    assert entries[0].line == 3 and entries[1].line == 4
    np.testing.assert_allclose(entries[1].qvec, [0.7071068, 0, 0.7071068, 0], atol=1e-7)
    np.testing.assert_allclose(entries[0].tvec, [0.5, -1, 2])
    R = entries[1].cam_from_world.rotation.matrix()
    np.testing.assert_allclose(R, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-6)


@pytest.mark.parametrize("bad_line, message", [
    ("q2.jpg 1 0 0 0 0.5 -1", "expected 8 fields"),
    ("q2.jpg 1 0 0 0 0.5 -1 2 7", "expected 8 fields"),
    ("q2.jpg 1 0 0 zero 0.5 -1 2", "'zero' is not a number"),
    ("q2.jpg 1 0 0 0 nan -1 2", "non-finite"),
    ("q2.jpg 1 0 0 0 0.5 inf 2", "non-finite"),
    ("q2.jpg 1.01 0 0 0 0.5 -1 2", "quaternion norm 1.010000"),
    ("q2.jpg 0 0 0 0 0.5 -1 2", "quaternion norm 0.000000"),
    ("q1.jpg 1 0 0 0 0.5 -1 2", "duplicate image name 'q1.jpg' (first on line 1)"),
    ("../q2.jpg 1 0 0 0 0.5 -1 2", "escapes the image folder"),
    ("a/../../q2.jpg 1 0 0 0 0.5 -1 2", "escapes the image folder"),
    ("/abs/q2.jpg 1 0 0 0 0.5 -1 2", "absolute path"),
    ("C:\\q2.jpg 1 0 0 0 0.5 -1 2", "absolute path"),
    ("q\x002.jpg 1 0 0 0 0.5 -1 2", "contains a control character"),
])
def test_bad_pose_line_is_reported_with_its_number(tmp_path, bad_line, message):
    path = _write(tmp_path, GOOD_POSE + "\n# comment\n" + bad_line + "\n")
    with pytest.raises(InputError) as err:
        read_poses(path)
    assert f"{path}:3" in str(err.value)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_quaternion_within_tolerance_is_normalised(tmp_path):
    entries = read_poses(_write(tmp_path, "q.jpg 1.0009 0 0 0 0 0 0\n"))
    assert np.linalg.norm(entries[0].qvec) == pytest.approx(1.0)


def test_missing_and_empty_pose_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_poses(tmp_path / "nope.txt")
    with pytest.raises(InputError, match="no poses"):
        read_poses(_write(tmp_path, "# nothing\n"))
    with pytest.raises(InputError, match="not a UTF-8"):
        binary = tmp_path / "bin.txt"
        binary.write_bytes(b"\xff\xfe\x00")
        read_poses(binary)


def test_good_intrinsics(tmp_path):
    path = _write(tmp_path, "q1.jpg SIMPLE_RADIAL 640 480 500 320 240 0.01\n"
                            "q2.jpg PINHOLE 1024 768 800 810 512 384\n")
    a, b = read_intrinsics(path)
    assert (a.model, a.width, a.height) == ("SIMPLE_RADIAL", 640, 480)
    cam = b.camera()
    assert cam.model.name == "PINHOLE" and cam.width == 1024
    np.testing.assert_allclose(cam.params, [800, 810, 512, 384])


@pytest.mark.parametrize("bad_line, message", [
    ("q.jpg PINHOLE 640 480", "expected 'name MODEL WIDTH HEIGHT params...'"),
    ("q.jpg PINHOLLE 640 480 500 500 320 240", "unknown camera model 'PINHOLLE'"),
    ("q.jpg OPENCV_FISHEYE 640 480 500 500 320 240 0 0 0 0", "not supported"),
    ("q.jpg PINHOLE 640 480 500 500 320", "takes 4 parameters, got 3"),
    ("q.jpg PINHOLE 640.5 480 500 500 320 240", "must be integers"),
    ("q.jpg PINHOLE 0 480 500 500 320 240", "must be positive"),
    ("q.jpg PINHOLE 20000 20000 500 500 320 240", "a 20000x20000 camera has more than 100,000,000 pixels"),
    ("q.jpg PINHOLE 100000000000000000000000000000 480 500 500 320 240", "more than 100,000,000 pixels"),
    ("q.jpg PINHOLE 640 480 500 nan 320 240", "non-finite"),
    ("../q.jpg PINHOLE 640 480 500 500 320 240", "escapes the image folder"),
    ("ok.jpg PINHOLE 640 480 500 500 320 240", "duplicate image name 'ok.jpg' (first on line 1)"),
])
def test_bad_intrinsics_line(tmp_path, bad_line, message):
    path = _write(tmp_path, "ok.jpg PINHOLE 640 480 500 500 320 240\n" + bad_line + "\n")
    with pytest.raises(InputError) as err:
        read_intrinsics(path)
    assert f"{path}:2" in str(err.value) and message in str(err.value)


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    entries = []
    for i in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        entries.append((f"img{i}.jpg", R, rng.normal(size=3)))
    write_poses(tmp_path / "p.txt", entries)
    for (name, R, t), e in zip(entries, read_poses(tmp_path / "p.txt")):
        assert e.name == name
        np.testing.assert_allclose(e.cam_from_world.rotation.matrix(), R, atol=1e-9)
        np.testing.assert_allclose(e.tvec, t, atol=1e-9)
        np.testing.assert_allclose(np.abs(e.qvec), np.abs(rotation_to_qvec(R)), atol=1e-9)
    cam = dict(model="SIMPLE_PINHOLE", width=640, height=480, params=(500.0, 320.0, 240.0))
    write_intrinsics(tmp_path / "i.txt", [("a.jpg", cam)])
    (e,) = read_intrinsics(tmp_path / "i.txt")
    expected = ("a.jpg", "SIMPLE_PINHOLE", 640, 480, (500, 320, 240))
    assert (e.name, e.model, e.width, e.height, tuple(e.params)) == expected
