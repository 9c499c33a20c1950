"""The map model as the workers of ``detect`` and ``aggregate`` read it: flat arrays in
``WS/cd_cache/map_geometry/<model key>/``, memory-mapped, so a worker touches the pages of
the map images it meets and nothing else.

A pycolmap Reconstruction of a city-scale map (17,652 images, 45 M keypoints, 4.8 M points)
takes 2.2 GB in each process that reads it; the driver reads it once (open_workspace) and
builds these files when the model changed, and local or dask workers map them. Files:

    image_ids (N,) int64, sorted: the model's registered images
    cam_from_world (N, 3, 4) float64: [R | t], world -> camera
    keypoint_offsets (N + 1,) int64: image k's points2D are rows offsets[k]:offsets[k + 1]
    xy (K, 2) float64: points2D, pixels (COLMAP's convention: the centre of the top-left pixel is 0.5)
    point3D_ids (K,) int64: each point2D's 3D point, -1 for none
    point_ids (P,) int64, sorted, and point_xyz (P, 3) float64: the 3D points, world frame

Points2D and points are parsed from the model's binary files (COLMAP's documented layout);
a text model is written as binary to a temporary folder first.
"""

import hashlib
import os
import shutil
import struct
import tempfile
from array import array
from pathlib import Path

import numpy as np
import pycolmap

from .errors import InputError

NAMES = ("image_ids", "cam_from_world", "keypoint_offsets", "xy", "point3D_ids", "point_ids", "point_xyz")
_NO_POINT = np.uint64(2**64 - 1)  # COLMAP's invalid point3D_id
_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<u8")])
_POINT_HEAD = struct.Struct("<Q3d3BdQ")  # id, xyz, rgb, error, track length (then 8 bytes per element)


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
    """Changes when a file of the model does (path, size and modification time of each)."""
    parts = []
    for path in sorted(Path(model_dir).iterdir()):
        if path.suffix in (".bin", ".txt"):
            st = path.stat()
            parts.append(f"{path.resolve()}:{st.st_size}:{st.st_mtime_ns}")
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


def map_geometry(cache_root: Path, model_dir: Path, model: pycolmap.Reconstruction) -> MapGeometry:
    """The MapGeometry of model (read from model_dir), built under cache_root/map_geometry/
    unless already there; other models' folders there are removed."""
    parent = Path(cache_root) / "map_geometry"
    folder = parent / model_key(model_dir)
    if not (folder / "point_xyz.npy").is_file():
        parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=parent, prefix=".building-"))
        try:
            _build(staging, Path(model_dir), model)
            os.replace(staging, folder)
        except BaseException:  # a full disk or a broken file: nothing half-built stays
            shutil.rmtree(staging, ignore_errors=True)
            raise
        for other in parent.iterdir():
            if other != folder and not other.name.startswith("."):
                shutil.rmtree(other, ignore_errors=True)
    return MapGeometry(folder)


def _build(out: Path, model_dir: Path, model: pycolmap.Reconstruction) -> None:
    if (model_dir / "images.bin").is_file() and (model_dir / "points3D.bin").is_file():
        _write_arrays(out, model_dir, model)
        return
    with tempfile.TemporaryDirectory(dir=out) as binary:
        model.write_binary(binary)
        _write_arrays(out, Path(binary), model)


def _image_records(images_bin: Path) -> dict[int, tuple[int, int]]:
    """image_id -> (byte offset of its points2D, number of points2D) in images.bin."""
    records = {}
    with open(images_bin, "rb") as f:
        (count,) = struct.unpack("<Q", f.read(8))
        for _ in range(count):
            head = f.read(4 + 7 * 8 + 4)
            (image_id,) = struct.unpack_from("<I", head)
            while f.read(1) not in (b"\0", b""):  # the name, NUL-terminated
                pass
            (n,) = struct.unpack("<Q", f.read(8))
            records[image_id] = (f.tell(), n)
            f.seek(n * _POINT2D.itemsize, os.SEEK_CUR)
    return records


def _write_arrays(out: Path, model_dir: Path, model: pycolmap.Reconstruction) -> None:
    image_ids = np.array(sorted(model.reg_image_ids()), np.int64)
    records = _image_records(model_dir / "images.bin")
    missing = [int(i) for i in image_ids if int(i) not in records]
    if missing:
        raise InputError(f"{model_dir / 'images.bin'}: registered image {missing[0]} is not in the file")
    counts = np.array([records[int(i)][1] for i in image_ids], np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    poses = np.empty((len(image_ids), 3, 4))
    for k, image_id in enumerate(image_ids):
        poses[k] = model.images[int(image_id)].cam_from_world().matrix()
    np.save(out / "image_ids.npy", image_ids)
    np.save(out / "cam_from_world.npy", poses)
    np.save(out / "keypoint_offsets.npy", offsets)
    xy = np.lib.format.open_memmap(out / "xy.npy", "w+", np.float64, (int(offsets[-1]), 2))
    ids = np.lib.format.open_memmap(out / "point3D_ids.npy", "w+", np.int64, (int(offsets[-1]),))
    with open(model_dir / "images.bin", "rb") as f:
        for k, image_id in enumerate(image_ids):
            start, n = records[int(image_id)]
            f.seek(start)
            points = np.frombuffer(f.read(n * _POINT2D.itemsize), _POINT2D)
            rows = slice(int(offsets[k]), int(offsets[k + 1]))
            xy[rows, 0], xy[rows, 1] = points["x"], points["y"]
            ids[rows] = np.where(points["point3D_id"] == _NO_POINT, -1, points["point3D_id"].astype(np.int64))
    xy.flush()
    ids.flush()
    del xy, ids
    point_ids, point_xyz = _read_points(model_dir / "points3D.bin")
    order = np.argsort(point_ids, kind="stable")
    np.save(out / "point_ids.npy", point_ids[order])
    np.save(out / "point_xyz.npy", point_xyz[order])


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
