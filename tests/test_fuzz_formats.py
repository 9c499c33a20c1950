"""The pose and intrinsics parsers fuzzed with hypothesis: any text gives entries that hold
what the format promises or one InputError naming the file, never another exception; and
what the writers write reads back."""

import numpy as np
import pycolmap
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from colmap_cd.errors import InputError
from colmap_cd.formats import SUPPORTED_CAMERA_MODELS, read_intrinsics, read_poses, write_intrinsics, write_poses

FUZZ = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

NAMES = st.one_of(
    st.from_regex(r"[A-Za-z0-9_]{1,8}(/[A-Za-z0-9_]{1,8}){0,2}\.(jpg|png)", fullmatch=True),
    st.sampled_from(["../up.jpg", "/abs.jpg", "a/../../b.jpg", "C:\\x.jpg", "a\x00b.jpg", "#comment", "q.jpg"]),
    st.text(min_size=1, max_size=12))
NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**40, max_value=10**40).map(str),
    st.sampled_from(["nan", "-inf", "1e400", "0x10", "1_000", "1,5", "", "0", "1", "-1", "640", "480", "1e-320",
                     "3000000000", "100000000000000000000000000000"]),
    st.text(max_size=6))
TOKENS = st.one_of(NUMBERS, st.sampled_from([*SUPPORTED_CAMERA_MODELS, "OPENCV_FISHEYE", "INVALID", "pinhole"]))
LINES = st.lists(st.one_of(
    st.builds(lambda n, t: " ".join([n, *t]), NAMES, st.lists(TOKENS, max_size=10)),
    st.text(max_size=40)), min_size=0, max_size=5)


# Lines shaped like the formats' own, mostly valid field by field, so the fuzzing gets deep.
GOOD_NAMES = st.from_regex(r"[A-Za-z0-9_]{1,8}\.jpg", fullmatch=True)
GOOD_NUMBERS = st.one_of(st.floats(allow_nan=False, allow_infinity=False).map(repr), st.integers().map(str), NUMBERS)
SIDES = st.one_of(st.integers(-2, 40_000), st.integers(2**31, 10**40)).map(str) | NUMBERS
POSE_LINES = st.lists(st.builds(lambda n, t: " ".join([n, *t]), GOOD_NAMES | NAMES,
                                st.lists(GOOD_NUMBERS, min_size=7, max_size=7)), min_size=1, max_size=3)
INTRINSICS_LINES = st.lists(st.builds(
    lambda n, m, w, h, p: " ".join([n, m, w, h, *p]), GOOD_NAMES | NAMES, st.sampled_from(SUPPORTED_CAMERA_MODELS),
    SIDES, SIDES, st.lists(GOOD_NUMBERS, min_size=1, max_size=12)), min_size=1, max_size=3)


def _write(tmp_path, name, lines) -> object:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n", encoding="utf-8", errors="surrogatepass")
    return path


def _parsed(read, path):
    """read(path)'s entries, or None when it raised the one-line InputError naming the file."""
    try:
        return read(path)
    except InputError as e:
        assert str(e).startswith(str(path)) and "\n" not in str(e)
        return None


@FUZZ
@given(lines=st.one_of(LINES, POSE_LINES))
def test_any_poses_text_parses_or_names_the_file(tmp_path, lines):
    entries = _parsed(read_poses, _write(tmp_path, "poses.txt", lines))
    if entries is None:
        return
    assert entries and len({e.name for e in entries}) == len(entries)
    for e in entries:
        assert np.all(np.isfinite(e.qvec)) and np.all(np.isfinite(e.tvec))
        assert abs(np.linalg.norm(e.qvec) - 1) < 1e-12
        assert not e.name.startswith("/") and ".." not in e.name.split("/")
        e.cam_from_world  # a pycolmap pose can be made of it


@FUZZ
@given(lines=st.one_of(LINES, INTRINSICS_LINES))
def test_any_intrinsics_text_parses_or_names_the_file(tmp_path, lines):
    for e in _parsed(read_intrinsics, _write(tmp_path, "intrinsics.txt", lines)) or []:
        assert e.model in SUPPORTED_CAMERA_MODELS and e.width > 0 and e.height > 0
        assert np.all(np.isfinite(e.params))
        assert len(e.camera().params) == len(e.params)


unit_quaternions = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1).map(lambda q: np.asarray(q) / np.linalg.norm(q))
translations = st.lists(st.floats(-1e4, 1e4), min_size=3, max_size=3).map(np.asarray)


@FUZZ
@given(poses=st.lists(st.tuples(unit_quaternions, translations), min_size=1, max_size=6))
def test_written_poses_read_back(tmp_path, poses):
    entries = [(f"q{i:03d}.jpg", pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix(), t)
               for i, (q, t) in enumerate(poses)]
    write_poses(tmp_path / "poses.txt", entries)
    for (name, R, t), read in zip(entries, read_poses(tmp_path / "poses.txt")):
        assert read.name == name
        assert np.allclose(read.cam_from_world.rotation.matrix(), R, atol=1e-9)
        assert np.allclose(read.tvec, t, rtol=1e-10, atol=1e-8)


@FUZZ
@given(cams=st.lists(st.tuples(st.sampled_from(SUPPORTED_CAMERA_MODELS), st.integers(1, 8000), st.integers(1, 8000),
                               st.lists(st.floats(-1e4, 1e4), min_size=12, max_size=12)), min_size=1, max_size=4))
def test_written_intrinsics_read_back(tmp_path, cams):
    entries = []
    for i, (model, w, h, values) in enumerate(cams):
        n = len(pycolmap.Camera.create_from_model_name(0, model, 1.0, w, h).params)
        entries.append((f"q{i}.jpg", {"model": model, "width": w, "height": h, "params": values[:n]}))
    write_intrinsics(tmp_path / "intrinsics.txt", entries)
    for (name, cam), read in zip(entries, read_intrinsics(tmp_path / "intrinsics.txt")):
        assert (read.name, read.model, read.width, read.height) == (name, cam["model"], cam["width"], cam["height"])
        assert np.allclose(read.params, cam["params"], rtol=1e-11, atol=0)
