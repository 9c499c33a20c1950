"""Readers and writers for the ecosystem's text formats.

- Poses, hloc's localisation result format: ``name qw qx qy qz tx ty tz`` per line, the
  cam_from_world rotation (unit quaternion, w first) and translation, as in COLMAP's
  images.txt.
- Intrinsics, hloc's ``queries_with_intrinsics.txt``: ``name MODEL WIDTH HEIGHT params...``
  with COLMAP camera model names.

Blank lines and lines starting with ``#`` are skipped. Every error names the file and line.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np
import pycolmap

from colmap_cd.errors import InputError

QUATERNION_NORM_TOLERANCE = 1e-3
MAX_IMAGE_PIXELS = 100_000_000  # a phone photo has 12-50 million

#: Models the pipeline can use: perspective projections, with or without lens distortion.
#: Homography alignment assumes a perspective image, so fisheye and panoramic models are out.
SUPPORTED_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV",
                           "FULL_OPENCV", "SIMPLE_DIVISION", "DIVISION")


@dataclass(frozen=True)
class PoseEntry:
    name: str
    qvec: np.ndarray  # (4,) w, x, y, z of cam_from_world
    tvec: np.ndarray  # (3,) cam_from_world translation
    line: int

    @property
    def cam_from_world(self) -> pycolmap.Rigid3d:
        w, x, y, z = self.qvec
        return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([x, y, z, w])), self.tvec.reshape(3, 1))


@dataclass(frozen=True)
class IntrinsicsEntry:
    name: str
    model: str
    width: int
    height: int
    params: np.ndarray
    line: int

    def camera(self, camera_id: int = pycolmap.INVALID_CAMERA_ID) -> pycolmap.Camera:
        cam = pycolmap.Camera.create_from_model_name(camera_id, self.model, 1.0, self.width, self.height)
        cam.params = self.params
        return cam


def validate_image_name(name: str, where: str) -> str:
    """Image names are relative POSIX paths inside an image folder: no '..', not absolute, no
    control characters."""
    if not name:
        raise InputError("empty image name", path=where)
    if any(ord(c) < 32 or ord(c) == 127 for c in name):  # a NUL byte ends the name for C code
        raise InputError(f"image name {name!r} contains a control character (NUL, tab, ...)", path=where)
    posix, windows = PurePosixPath(name), PureWindowsPath(name)
    if posix.is_absolute() or windows.is_absolute() or windows.drive or "\\" in name:
        raise InputError(f"image name {name!r} is an absolute path", path=where)
    if ".." in posix.parts:
        raise InputError(f"image name {name!r} escapes the image folder ('..')", path=where)
    return name


def _lines(path: Path):
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path=path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"not a UTF-8 text file ({e.reason})", path=path) from None
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            yield number, line.split()


def _numbers(fields, where: str, what: str) -> np.ndarray:
    try:
        values = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        bad = next(f for f in fields if not _is_float(f))
        raise InputError(f"{what}: {bad!r} is not a number", path=where) from None
    if not np.all(np.isfinite(values)):
        raise InputError(f"{what}: non-finite value (NaN or inf)", path=where)
    return values


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _check_unique(name: str, seen: dict, where: str, line: int):
    """``where`` is the file:line of the entry being checked."""
    if name in seen:
        raise InputError(f"duplicate image name {name!r} (first on line {seen[name]})", path=where)
    seen[name] = line


def read_poses(path: Path) -> list[PoseEntry]:
    """Parse a poses file; raises InputError naming the line of the first bad entry."""
    entries, seen = [], {}
    for number, fields in _lines(path):
        where = f"{path}:{number}"
        if len(fields) != 8:
            raise InputError(f"expected 8 fields 'name qw qx qy qz tx ty tz', got {len(fields)}", path=where)
        name = validate_image_name(fields[0], where)
        values = _numbers(fields[1:], where, "pose")
        q = values[:4]
        with np.errstate(over="ignore"):  # a huge quaternion has norm inf, refused below
            norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise InputError(f"quaternion norm {norm:.6f} is not 1 (tolerance "
                             f"{QUATERNION_NORM_TOLERANCE:g})", path=where)
        _check_unique(name, seen, where, number)
        entries.append(PoseEntry(name, q / norm, values[4:], number))
    if not entries:
        raise InputError("no poses in file", path=path)
    return entries


def read_intrinsics(path: Path) -> list[IntrinsicsEntry]:
    """Parse a queries_with_intrinsics file; raises InputError naming the bad line."""
    entries, seen = [], {}
    for number, fields in _lines(path):
        where = f"{path}:{number}"
        if len(fields) < 5:
            raise InputError(f"expected 'name MODEL WIDTH HEIGHT params...', got {len(fields)} fields", path=where)
        name = validate_image_name(fields[0], where)
        model = fields[1]
        if model not in pycolmap.CameraModelId.__members__ or model == "INVALID":
            raise InputError(f"unknown camera model {model!r}", path=where)
        if model not in SUPPORTED_CAMERA_MODELS:
            raise InputError(f"camera model {model} is not supported "
                             f"(supported: {', '.join(SUPPORTED_CAMERA_MODELS)})", path=where)
        try:
            width, height = int(fields[2]), int(fields[3])
        except ValueError:
            raise InputError(f"width and height must be integers, got "
                             f"{fields[2]!r} {fields[3]!r}", path=where) from None
        if width <= 0 or height <= 0:
            raise InputError(f"width and height must be positive, got {width} {height}", path=where)
        if width * height > MAX_IMAGE_PIXELS:
            raise InputError(f"a {width}x{height} camera has more than {MAX_IMAGE_PIXELS:,} pixels", path=where)
        params = _numbers(fields[4:], where, "camera parameters")
        expected = len(pycolmap.Camera.create_from_model_name(0, model, 1.0, width, height).params)
        if len(params) != expected:
            raise InputError(f"camera model {model} takes {expected} parameters, got {len(params)}", path=where)
        _check_unique(name, seen, where, number)
        entries.append(IntrinsicsEntry(name, model, width, height, params, number))
    if not entries:
        raise InputError("no intrinsics in file", path=path)
    return entries


@contextlib.contextmanager
def file_replaced(path: Path):
    """Yield a temporary path beside ``path`` to write; when the block returns it takes
    ``path``'s place in one rename, and when it raises ``path`` is as it was."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_pairs(path: Path) -> list[tuple[int, str, str]]:
    """An hloc pairs file (``pairs-*.txt``: two image names a line, the query's first in hloc's
    localisation pairs; blank lines and ``#`` comments skipped): (line number, name, name)."""
    out = []
    for number, fields in _lines(path):
        if len(fields) != 2:
            raise InputError(f"expected two image names, got {len(fields)} fields", path=path, line=number)
        out.append((number, validate_image_name(fields[0], f"{path}:{number}"),
                    validate_image_name(fields[1], f"{path}:{number}")))
    return out


def query_first(a, b, is_query, is_map):
    """A pairs file's line (a, b) as (query, map image), whichever it names first; None when it
    is not one of each."""
    if is_query(a) and is_map(b):
        return a, b
    if is_query(b) and is_map(a):
        return b, a
    return None


def write_pairs(path: Path, pairs) -> None:
    """``(name, name)`` pairs as an hloc pairs file, written beside ``path`` and renamed in."""
    with file_replaced(path) as tmp:
        tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs))


def rotation_to_qvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) quaternion w, x, y, z with w >= 0."""
    xyzw = pycolmap.Rotation3d(np.asarray(R, dtype=np.float64)).quat
    q = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    return q if q[0] >= 0 else -q


def write_poses(path: Path, entries) -> None:
    """Write ``(name, R, t)`` cam_from_world poses in hloc's format."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        for name, R, t in entries:
            q = rotation_to_qvec(R)
            f.write(f"{name} " + " ".join(f"{v:.12g}" for v in (*q, *np.asarray(t).ravel())) + "\n")


def write_intrinsics(path: Path, entries) -> None:
    """Write ``(name, camera)`` with camera a dict(model, width, height, params)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        for name, cam in entries:
            params = " ".join(f"{p:.12g}" for p in cam["params"])
            f.write(f"{name} {cam['model']} {cam['width']} {cam['height']} {params}\n")


def write_ply_points(path: Path, xyz: np.ndarray, rgb: np.ndarray, scalars: dict[str, np.ndarray]) -> None:
    """A binary little-endian PLY point cloud: ``xyz`` (N, 3) world coordinates as doubles,
    ``rgb`` (N, 3) uint8 as red, green, blue, and one vertex property per ``scalars`` item
    ((N,) arrays; floats as float, integers as int). Open3D, CloudCompare and MeshLab read it.
    Written beside ``path`` and renamed into place, so a failed write leaves what was there."""
    path = Path(path)
    xyz, rgb = np.asarray(xyz, np.float64).reshape(-1, 3), np.asarray(rgb, np.uint8).reshape(-1, 3)
    kinds = {name: ("f4", "float") if np.asarray(v).dtype.kind == "f" else ("i4", "int") for name, v in scalars.items()}
    vertex = np.empty(len(xyz), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"),
                                       ("blue", "u1"), *((name, "<" + k[0]) for name, k in kinds.items())])
    vertex["x"], vertex["y"], vertex["z"] = xyz.T
    vertex["red"], vertex["green"], vertex["blue"] = rgb.T
    for name, values in scalars.items():
        vertex[name] = values
    header = ["ply", "format binary_little_endian 1.0", "comment colmap_cd point states", f"element vertex {len(xyz)}",
              "property double x", "property double y", "property double z", "property uchar red",
              "property uchar green", "property uchar blue", *(f"property {k[1]} {name}" for name, k in kinds.items()),
              "end_header"]
    with file_replaced(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertex.tobytes())
