"""A city-scale map and query batch made from the sample street, for the city-scale benchmarks.

The small street (48 map images, 13,177 points, 186 queries) is laid out again and again on a
grid of blocks, each copy moved by its block's offset (a translation, world frame: a point X of
the street is X + offset in copy c, so cam_from_world's translation becomes t - R offset). Every
copy is a COLMAP map as real as the street's: rendered images (symlinked, not copied), their
SIFT keypoints and descriptors, the map's matches and two-view geometries, the model's points
with their tracks. Queries are crowd-sourced where people go, so they cover the first blocks
only: the benchmark's 1,945 queries are the street's 186 in 11 blocks (the last one partial),
against a map of 17,652 images in 368 blocks, the size of the paper's D285 run.

Layout of OUT:
    map/database.db, map/sparse/0, map/images/cNNNN -> the street's map/images
    queries/poses.txt, queries/intrinsics.txt, queries/images/cNNNN -> the street's query images
    semantics/cNNNN -> the street's gt/semantics (label maps of map images and queries)
Image names are cNNNN/<the street's name>.
"""

import math
import shutil
import sqlite3
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap

from colmap_cd.formats import read_intrinsics, read_poses

BLOCK_SPACING_M = (80.0, 400.0)  # the street is 46 m long and its far points reach 180 m aside
BLOCKS_PER_ROW = 20
PAIR_ID_BASE = 2147483647  # COLMAP's pair_id = image_id1 * 2147483647 + image_id2


def block_offset(block: int) -> np.ndarray:
    """World-frame offset (3,) of block ``block``: row-major on the grid."""
    row, column = divmod(block, BLOCKS_PER_ROW)
    return np.array([column * BLOCK_SPACING_M[0], row * BLOCK_SPACING_M[1], 0.0])


def block_name(block: int, name: str) -> str:
    return f"c{block:04d}/{name}"


def _copy_database(street_db: Path, out_db: Path, blocks: int, last_block_images: int, stride: int) -> None:
    """The street's database once per block, image, frame and pair ids moved by block * stride;
    the last block keeps the images with id <= last_block_images."""
    shutil.copyfile(street_db, out_db)
    conn = sqlite3.connect(out_db)
    try:
        conn.execute("ATTACH DATABASE ? AS street", (f"file:{street_db}?mode=ro",))
        conn.execute("UPDATE images SET name = 'c0000/' || name")
        for block in range(1, blocks):
            off = block * stride
            limit = stride if block < blocks - 1 else last_block_images
            prefix = f"c{block:04d}/"
            conn.execute("INSERT INTO images SELECT image_id + ?, ? || name, camera_id FROM street.images "
                         "WHERE image_id <= ?", (off, prefix, limit))
            conn.execute("INSERT INTO frames SELECT frame_id + ?, rig_id FROM street.frames WHERE frame_id <= ?",
                         (off, limit))
            conn.execute("INSERT INTO frame_data SELECT frame_id + ?, data_id + ?, sensor_id, sensor_type "
                         "FROM street.frame_data WHERE data_id <= ?", (off, off, limit))
            for table in ("keypoints", "descriptors"):
                columns = [r[1] for r in conn.execute(f"PRAGMA street.table_info({table})")]
                rest = ", ".join(columns[1:])
                conn.execute(f"INSERT INTO {table} SELECT image_id + ?, {rest} FROM street.{table} "
                             "WHERE image_id <= ?", (off, limit))
            for table in ("matches", "two_view_geometries"):
                columns = [r[1] for r in conn.execute(f"PRAGMA street.table_info({table})")]
                rest = ", ".join(columns[1:])
                conn.execute(
                    f"INSERT INTO {table} SELECT (pair_id / :b + :off) * :b + (pair_id % :b) + :off, {rest} "
                    f"FROM street.{table} WHERE pair_id / :b <= :limit AND pair_id % :b <= :limit",
                    {"b": PAIR_ID_BASE, "off": off, "limit": limit})
        conn.commit()
    finally:
        conn.close()


def _copy_model(street_model: pycolmap.Reconstruction, blocks: int, last_block_images: int,
                stride: int) -> pycolmap.Reconstruction:
    """The street's model once per block: images (ids + block * stride, poses moved) and the
    points seen by the block's images (tracks restricted to them; points left with fewer than
    two observations dropped)."""
    city = pycolmap.Reconstruction()
    for camera in street_model.cameras.values():
        city.add_camera_with_trivial_rig(camera)
    images = sorted(street_model.images.values(), key=lambda im: im.image_id)
    keypoints = {im.image_id: np.array([p.xy for p in im.points2D], np.float64).reshape(-1, 2) for im in images}
    points = list(street_model.points3D.values())
    xyz = np.array([p.xyz for p in points])
    tracks = [[(e.image_id, e.point2D_idx) for e in p.track.elements] for p in points]
    for block in range(blocks):
        off, offset = block * stride, block_offset(block)
        limit = stride if block < blocks - 1 else last_block_images
        for im in images:
            if im.image_id > limit:
                continue
            pose = im.cam_from_world()
            R = pose.rotation.matrix()
            moved = pycolmap.Rigid3d(pose.rotation, np.asarray(pose.translation).reshape(3) - R @ offset)
            city.add_image_with_trivial_frame(pycolmap.Image(
                name=block_name(block, im.name), keypoints=keypoints[im.image_id], camera_id=im.camera_id,
                image_id=im.image_id + off), moved)
        for point, position, elements in zip(points, xyz + offset, tracks):
            kept = [(i + off, j) for i, j in elements if i <= limit]
            if len(kept) < 2:
                continue
            track = pycolmap.Track()
            for i, j in kept:
                track.add_element(i, j)
            city.add_point3D(position, track, point.color)
    return city


def _copy_queries(street: Path, out: Path, num_queries: int) -> int:
    """poses.txt, intrinsics.txt and image folders of num_queries queries, the street's in
    block order; returns the number of blocks with queries."""
    poses = read_poses(street / "queries" / "poses.txt")
    intrinsics = {e.name: e for e in read_intrinsics(street / "queries" / "intrinsics.txt")}
    folder = out / "queries"
    (folder / "images").mkdir(parents=True)
    lines, cams = [], []
    blocks = math.ceil(num_queries / len(poses))
    for block in range(blocks):
        (folder / "images" / f"c{block:04d}").symlink_to((street / "queries" / "images").resolve())
        offset = block_offset(block)
        for entry in poses[:num_queries - block * len(poses)]:
            q = np.asarray(entry.qvec, np.float64)
            R = entry.cam_from_world.rotation.matrix()
            t = np.asarray(entry.tvec, np.float64) - R @ offset
            name = block_name(block, entry.name)
            lines.append(f"{name} {' '.join(repr(float(v)) for v in q)} {' '.join(repr(float(v)) for v in t)}")
            intr = intrinsics[entry.name]
            params = ' '.join(repr(float(v)) for v in intr.params)
            cams.append(f"{name} {intr.model} {intr.width} {intr.height} {params}")
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    (folder / "intrinsics.txt").write_text("\n".join(cams) + "\n")
    return blocks


def build_city(street: Path, out: Path, num_map_images: int, num_queries: int) -> dict:
    """Write the city (layout in the module docstring) at out; returns its figures."""
    start = time.perf_counter()
    street_model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    stride = max(street_model.images)
    if sorted(street_model.images) != list(range(1, stride + 1)):
        raise ValueError(f"{street}: expected map image ids 1..{stride}")
    blocks = math.ceil(num_map_images / stride)
    last_block_images = num_map_images - (blocks - 1) * stride
    if out.exists():
        shutil.rmtree(out)
    (out / "map" / "images").mkdir(parents=True)
    (out / "semantics").mkdir()
    for block in range(blocks):
        (out / "map" / "images" / f"c{block:04d}").symlink_to((street / "map" / "images").resolve())
        (out / "semantics" / f"c{block:04d}").symlink_to((street / "gt" / "semantics").resolve())
    _copy_database(street / "map" / "database.db", out / "map" / "database.db", blocks, last_block_images, stride)
    city = _copy_model(street_model, blocks, last_block_images, stride)
    (out / "map" / "sparse" / "0").mkdir(parents=True)
    city.write_binary(str(out / "map" / "sparse" / "0"))
    query_blocks = _copy_queries(street, out, num_queries)
    return {"blocks": blocks, "query_blocks": query_blocks, "map_images": city.num_reg_images(),
            "points3D": city.num_points3D(), "observations": city.compute_num_observations(),
            "database_bytes": (out / "map" / "database.db").stat().st_size,
            "seconds": time.perf_counter() - start}
