"""The map model read from its files without pycolmap's Reconstruction, for what does not
need the whole of it.

A pycolmap Reconstruction of a city-scale map (17,652 images, 45 M points2D, 4.8 M points)
takes 2.2 GB and 5-10 s in each process that reads it. Two lighter views:

- ``ModelHeaders``: the registered images' ids, names, cameras, points2D counts and poses, the
  cameras' models and the number of points, read from the binary files' headers (points2D and
  tracks skipped): what validation, `pairs`, `align`, `detect`, `aggregate`, `describe` and
  `queries add` need in the driver. A text model is read whole (by pycolmap) instead.
- ``MapGeometry``: flat arrays in ``WS/cd_cache/map_geometry/<model key>/``, memory-mapped by
  the workers of detect and aggregate, so a worker touches the pages of the map images it
  meets and nothing else. The driver writes them once per model:

    image_ids (N,) int64, sorted: the model's registered images
    cam_from_world (N, 3, 4) float64: [R | t], world -> camera
    keypoint_offsets (N + 1,) int64: image k's points2D are rows offsets[k]:offsets[k + 1]
    xy (K, 2) float64: points2D, pixels (COLMAP's convention: the centre of the top-left pixel is 0.5)
    point3D_ids (K,) int64: each point2D's 3D point, -1 for none
    point_ids (P,) int64, sorted, and point_xyz (P, 3) float64: the 3D points, world frame

Binary files are parsed in COLMAP's documented layout (images.bin holds the registered images
only); a text model is written as binary to a temporary folder first.
"""

import contextlib
import hashlib
import os
import shutil
import struct
import tempfile
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from colmap_cd.errors import InputError

NAMES = ("image_ids", "cam_from_world", "keypoint_offsets", "xy", "point3D_ids", "point_ids", "point_xyz")
_NO_POINT = np.uint64(2**64 - 1)  # COLMAP's invalid point3D_id
_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<u8")])
_POINT_HEAD = struct.Struct("<Q3d3BdQ")  # id, xyz, rgb, error, track length (then 8 bytes per element)


@dataclass
class ImageHeader:
    name: str
    camera_id: int
    num_points2D: int
    cam_from_world: np.ndarray  # (3, 4) [R | t], world -> camera
    points2D_offset: int | None = None  # byte offset of its points2D in images.bin


@dataclass
class ModelHeaders:
    """What a model says about its registered images and cameras, without points2D or tracks."""
    images: dict[int, ImageHeader]  # registered images by id
    camera_models: dict[int, str]  # camera_id -> model name (pycolmap's)
    num_points3D: int

    @property
    def image_ids(self) -> np.ndarray:
        """(N,) int64, sorted."""
        return np.array(sorted(self.images), np.int64)


def headers_of(model: pycolmap.Reconstruction) -> ModelHeaders:
    """The ModelHeaders of a model already read."""
    images = {}
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        images[int(image_id)] = ImageHeader(image.name, int(image.camera_id), int(image.num_points2D()),
                                            image.cam_from_world().matrix())
    return ModelHeaders(images, {int(i): c.model.name for i, c in model.cameras.items()}, int(model.num_points3D()))


def read_headers(model_dir: Path) -> ModelHeaders | None:
    """The ModelHeaders of a binary model folder, or None when it is not binary. Raises
    ValueError on a file that ends early or holds what the layout does not allow."""
    model_dir = Path(model_dir)
    paths = [model_dir / f"{stem}.bin" for stem in ("cameras", "images", "points3D")]
    if not all(p.is_file() for p in paths):
        return None
    try:
        cameras = _read_camera_models(paths[0])
        images = _read_image_headers(paths[1])
        with open(paths[2], "rb") as f:
            (num_points,) = struct.unpack("<Q", f.read(8))
    except struct.error as e:
        raise ValueError(f"a file ends early ({e})") from None
    return ModelHeaders(images, cameras, int(num_points))


def _read_camera_models(path: Path) -> dict[int, str]:
    names = {m.value: name for name, m in pycolmap.CameraModelId.__members__.items()}
    out = {}
    with open(path, "rb") as f:
        (count,) = struct.unpack("<Q", f.read(8))
        for _ in range(count):
            camera_id, model_id, _, _ = struct.unpack("<IiQQ", f.read(24))
            if model_id not in names or names[model_id] == "INVALID":
                raise ValueError(f"camera {camera_id} has an unknown model id {model_id}")
            num_params = len(pycolmap.Camera.create_from_model_name(camera_id, names[model_id], 1.0, 1, 1).params)
            f.seek(8 * num_params, os.SEEK_CUR)
            out[camera_id] = names[model_id]
    return out


def _read_image_headers(path: Path) -> dict[int, ImageHeader]:
    size = path.stat().st_size
    out = {}
    with open(path, "rb") as f:
        (count,) = struct.unpack("<Q", f.read(8))
        for _ in range(count):
            image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = struct.unpack("<I7dI", f.read(64))
            name = bytearray()
            while (c := f.read(1)) not in (b"\0", b""):
                name += c
            (n,) = struct.unpack("<Q", f.read(8))
            start = f.tell()
            if start + n * _POINT2D.itemsize > size:
                raise ValueError(f"image {image_id} has {n} points2D, more than the file holds")
            rotation = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()
            pose = np.column_stack([rotation, [tx, ty, tz]])
            out[image_id] = ImageHeader(name.decode("utf-8", "replace"), camera_id, n, pose, start)
            f.seek(n * _POINT2D.itemsize, os.SEEK_CUR)
    return out


class MapGeometry:
    """The arrays of one model (read-only memory maps); ``image(image_id)`` gives one image's."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        for name in NAMES:
            setattr(self, name, np.load(self.folder / f"{name}.npy", mmap_mode="r"))

    def __contains__(self, image_id: int) -> bool:
        k = np.searchsorted(self.image_ids, image_id)
        return bool(k < len(self.image_ids) and self.image_ids[k] == image_id)

    def image(self, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(cam_from_world (3, 4), xy (n, 2), point3D_ids (n,) -1 for none, xyz (n, 3) world
        frame, NaN without a 3D point) of a registered image."""
        k = int(np.searchsorted(self.image_ids, image_id))
        if k == len(self.image_ids) or self.image_ids[k] != image_id:
            raise KeyError(f"image {image_id} is not registered in the map model")
        rows = slice(int(self.keypoint_offsets[k]), int(self.keypoint_offsets[k + 1]))
        ids = np.array(self.point3D_ids[rows])
        xyz = np.full((len(ids), 3), np.nan)
        has = ids >= 0
        xyz[has] = self.point_xyz[np.searchsorted(self.point_ids, ids[has])]
        return np.array(self.cam_from_world[k]), np.array(self.xy[rows]), ids, xyz


def model_key(model_dir: Path) -> str:
    """Changes when a file of the model does (name, size and modification time of each; not
    its folder, so a workspace copied with its times keeps its arrays)."""
    parts = []
    for path in sorted(Path(model_dir).iterdir()):
        if path.suffix in (".bin", ".txt"):
            st = path.stat()
            parts.append(f"{path.name}:{st.st_size}:{st.st_mtime_ns}")
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


def keypoint_images(geometry: MapGeometry) -> np.ndarray:
    """(K,) the index into geometry.image_ids of every keypoint row."""
    return np.repeat(np.arange(len(geometry.image_ids)), np.diff(np.asarray(geometry.keypoint_offsets)))


def map_geometry(cache_root: Path, model_dir: Path) -> MapGeometry:
    """The MapGeometry of the model in model_dir, built under cache_root/map_geometry/ unless
    already there; other models' folders there are removed."""
    folder = Path(cache_root) / "map_geometry" / model_key(model_dir)
    try:
        cached_folder(folder, lambda staging: _build(staging, Path(model_dir)), "point_xyz.npy")
    except (struct.error, ValueError) as e:  # a file cut short, or not as its headers say
        raise InputError(f"cannot read the COLMAP model ({e})", path=model_dir) from None
    except OSError as e:  # a full disk: nothing half-built stays, and the error names the folder
        if e.filename is None:
            raise OSError(e.errno, e.strerror, str(folder)) from None
        raise
    return MapGeometry(folder)


def cached_folder(folder: Path, build, last_file: str) -> Path:
    """``folder`` of a cache, made by ``build(staging)`` in a folder beside it and renamed unless
    it holds ``last_file`` already; the other keys' folders beside it are removed then. Nothing
    half-built stays when build fails."""
    folder = Path(folder)
    if (folder / last_file).is_file():
        return folder
    parent = folder.parent
    parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=parent, prefix=".building-"))
    try:
        build(staging)
        os.replace(staging, folder)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for other in parent.iterdir():
        if other != folder and not other.name.startswith("."):
            shutil.rmtree(other, ignore_errors=True)
    return folder


def _build(out: Path, model_dir: Path) -> None:
    if (model_dir / "images.bin").is_file() and (model_dir / "points3D.bin").is_file():
        _write_arrays(out, model_dir)
        return
    with tempfile.TemporaryDirectory(dir=out) as binary:
        pycolmap.Reconstruction(model_dir).write_binary(binary)
        _write_arrays(out, Path(binary))


def _write_arrays(out: Path, model_dir: Path) -> None:
    """The arrays of a binary model."""
    headers = read_headers(model_dir)
    image_ids = headers.image_ids
    images = [headers.images[int(i)] for i in image_ids]
    offsets = np.concatenate([[0], np.cumsum([im.num_points2D for im in images])]).astype(np.int64)
    np.save(out / "image_ids.npy", image_ids)
    np.save(out / "cam_from_world.npy", np.array([im.cam_from_world for im in images]).reshape(-1, 3, 4))
    np.save(out / "keypoint_offsets.npy", offsets)
    total = int(offsets[-1])
    # Written image by image with plain writes: a full disk is then an OSError, where a memory
    # map would die of SIGBUS; and the driver never holds all points2D at once.
    with open(model_dir / "images.bin", "rb") as f, _npy(out / "xy.npy", np.float64, (total, 2)) as xy, \
            _npy(out / "point3D_ids.npy", np.int64, (total,)) as ids:
        for image in images:
            f.seek(image.points2D_offset)
            points = np.frombuffer(f.read(image.num_points2D * _POINT2D.itemsize), _POINT2D)
            if len(points) != image.num_points2D:
                raise ValueError(f"image {image.name!r} has fewer points2D than its header says")
            xy.write(np.column_stack([points["x"], points["y"]]).astype("<f8").tobytes())
            ids.write(np.where(points["point3D_id"] == _NO_POINT, -1, points["point3D_id"].astype(np.int64))
                      .astype("<i8").tobytes())
    point_ids, point_xyz = _read_points(model_dir / "points3D.bin")
    order = np.argsort(point_ids, kind="stable")
    np.save(out / "point_ids.npy", point_ids[order])
    np.save(out / "point_xyz.npy", point_xyz[order])


@contextlib.contextmanager
def _npy(path: Path, dtype, shape: tuple):
    """A .npy file of dtype and shape opened for its data to be written in order, C order."""
    with open(path, "wb") as f:
        descr = np.lib.format.dtype_to_descr(np.dtype(dtype).newbyteorder("<"))
        np.lib.format.write_array_header_1_0(f, {"descr": descr, "fortran_order": False, "shape": shape})
        yield f


def _read_points(points_bin: Path) -> tuple[np.ndarray, np.ndarray]:
    """(ids (P,), xyz (P, 3)) of points3D.bin; tracks skipped."""
    data = points_bin.read_bytes()
    (count,) = struct.unpack_from("<Q", data)
    ids, xyz = array("q"), array("d")
    at, unpack, head = 8, _POINT_HEAD.unpack_from, _POINT_HEAD.size
    for _ in range(count):
        point_id, x, y, z, _, _, _, _, length = unpack(data, at)
        ids.append(point_id)
        xyz.extend((x, y, z))
        at += head + 8 * length
    return np.frombuffer(ids, np.int64), np.frombuffer(xyz, np.float64).reshape(-1, 3)
