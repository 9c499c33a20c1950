"""Ingest a batch of localisation queries: images plus the poses a positioning service returned.

Each query becomes a COLMAP image in the workspace database (its own camera, a trivial rig and
frame as COLMAP 3.12+ requires, SIFT keypoints and descriptors extracted with the map's
options) and a cd_queries row holding the batch, the VPS pose and the time it was added.
Everything is checked before anything is written, and a batch is written in one transaction.
"""

from __future__ import annotations

import datetime
import json
import logging
import warnings
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import PIL.Image
import pycolmap

from colmap_cd.colmap.features import (
    EXTRACTION_MEMORY_GB,
    extract_sift,
    extraction_options_from_dict,
    extraction_options_to_dict,
)
from colmap_cd.colmap.workspace import Workspace, open_workspace, read_model, workspace_lock
from colmap_cd.db.store import CAMERA_SENSOR, Store, utc_now
from colmap_cd.errors import InputError
from colmap_cd.formats import (
    MAX_IMAGE_PIXELS,
    SUPPORTED_CAMERA_MODELS,
    IntrinsicsEntry,
    PoseEntry,
    read_intrinsics,
    read_poses,
    rotation_to_qvec,
    validate_image_name,
)
from colmap_cd.options import ExecutorOptions, option
from colmap_cd.stages.executors import WorkerState, executor_for

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class QueryRecord:
    """Everything one query image adds to the database."""

    name: str
    camera: pycolmap.Camera
    prior_focal_length: bool
    keypoints: tuple[int, int, bytes]  # rows, cols, float32 blob (COLMAP's 6-column layout)
    descriptors: tuple[int, int, int, bytes]  # type, rows, cols, uint8 blob
    qvec: np.ndarray  # (4,) VPS cam_from_world, w first
    tvec: np.ndarray  # (3,)
    batch: str
    added_at: str
    image_dir: str  # absolute folder of the image file


@dataclass
class QueryBatchOptions(ExecutorOptions):
    """A batch's files and how its SIFT is extracted: here on ``num_threads`` threads (-1: as many
    as ``num_workers``, whose 0 is every core), or with ``executor`` dask a few images per work
    unit on the cluster's workers."""

    images: Path = option(help="folder the query names are relative to", metavar="DIR")
    poses: Path = option(help="poses file 'name qw qx qy qz tx ty tz' (cam_from_world, hloc's format) or a "
                         "COLMAP model folder", metavar="PATH")
    intrinsics: Path | None = option(None, "queries_with_intrinsics.txt (name MODEL W H params...); none: read "
                                     "from the images", metavar="FILE")
    batch: str | None = option(None, "batch name; none: a UTC timestamp", metavar="NAME")
    num_threads: int = option(-1, "SIFT extraction threads; -1: as many as --workers", runtime=True)
    extraction_memory_gb: float = option(EXTRACTION_MEMORY_GB, "SIFT extracts fewer images at once when their "
                                         "scale spaces would take more memory than this (a 4000 x 3000 photo "
                                         "about 3 GB)", unit="GB", runtime=True)

    def check(self) -> None:
        check_extraction(self)


def check_extraction(options) -> None:
    """The checks of the extraction options, for every options class that takes them."""
    options.require("extraction_memory_gb", options.extraction_memory_gb > 0, "must be positive")


@dataclass
class QueryBatchResult:
    batch: str
    added: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # already ingested
    inferred_cameras: list[str] = field(default_factory=list)


def _poses_from_model(path: Path) -> tuple[list[PoseEntry], dict[str, IntrinsicsEntry]]:
    """Registered images of a COLMAP model as poses, with their cameras as intrinsics."""
    model = read_model(path)
    poses, intrinsics = [], {}
    for image_id in sorted(model.reg_image_ids()):
        image = model.images[image_id]
        name = validate_image_name(image.name, f"{path}: image {image_id}")
        pose = image.cam_from_world()
        poses.append(PoseEntry(name, rotation_to_qvec(pose.rotation.matrix()),
                               np.asarray(pose.translation, dtype=np.float64), image_id))
        cam = model.cameras[image.camera_id]
        if cam.model.name not in SUPPORTED_CAMERA_MODELS:
            raise InputError(f"camera {cam.camera_id} uses unsupported model {cam.model.name}", path=path)
        intrinsics[name] = IntrinsicsEntry(name, cam.model.name, cam.width, cam.height,
                                           np.asarray(cam.params, dtype=np.float64), image_id)
    return poses, intrinsics


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file; InputError when it is missing, cannot be decoded, or
    is larger than MAX_IMAGE_PIXELS. The size is read from the header before anything is
    decoded, so a 20,000 x 20,000 image is refused without allocating it."""
    if not path.is_file():
        raise InputError("no such image", path=path)
    try:
        with warnings.catch_warnings():  # PIL warns above 89 M pixels; the limit here is ours
            warnings.simplefilter("ignore", PIL.Image.DecompressionBombWarning)
            with PIL.Image.open(path) as header:
                width, height = header.size
    except PIL.Image.DecompressionBombError:
        width = height = None  # above PIL's own limit, which is above ours
    except (PIL.UnidentifiedImageError, OSError, ValueError, SyntaxError):
        raise InputError("cannot decode image (corrupt or not an image)", path=path) from None
    if width is None or width * height > MAX_IMAGE_PIXELS:
        size = "" if width is None else f" ({width}x{height})"
        raise InputError(f"the image{size} has more than {MAX_IMAGE_PIXELS:,} pixels; downscale it first", path=path)
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise InputError("cannot decode image (corrupt or not an image)", path=path)
    return image.shape[1], image.shape[0]


# Images per work unit on a cluster: one extraction call costs about 0.1 s besides its images.
MAX_IMAGES_PER_UNIT = 8


class ExtractionWorker(WorkerState):
    """What a worker extracting SIFT keeps: the image folder and the options (as a dict)."""

    def __init__(self, image_dir: str, options: dict):
        # COLMAP's INFO lines are chatter in a dask worker's log (the command line silences its own).
        pycolmap.logging.minloglevel = pycolmap.logging.ERROR
        self.image_dir, self.options = Path(image_dir), extraction_options_from_dict(options)


def extract_unit(worker: ExtractionWorker, names: list[str]) -> dict[str, tuple]:
    """One work unit: the SIFT rows of a few images (extract_sift's), on one thread."""
    return extract_sift(worker.image_dir, names, worker.options, 1, progress=False)


def extract_sift_on(executor, image_dir: Path, names: list[str], options: pycolmap.FeatureExtractionOptions,
                    progress: bool = True) -> dict[str, tuple]:
    """``extract_sift`` as work units on an executor (a dask cluster's workers: up to
    MAX_IMAGES_PER_UNIT images each, at least 8 units when there are 8 images, one thread each;
    the images read where the workers see ``image_dir``); the same rows."""
    state = partial(ExtractionWorker, str(Path(image_dir).resolve()), extraction_options_to_dict(options))
    size = min(max(len(names) // 8, 1), MAX_IMAGES_PER_UNIT)
    units = [names[i:i + size] for i in range(0, len(names), size)]
    extracted = {}
    for rows in executor.map(units, extract_unit, state, progress, unit="unit", desc="extract SIFT", chunksize=1):
        extracted.update(rows)
    return {name: extracted[name] for name in names}


def add_queries(ws: Workspace, options: QueryBatchOptions) -> QueryBatchResult:
    """Validate and ingest one batch of queries. Raises InputError, having written nothing,
    on any bad input."""
    with workspace_lock(ws):
        return _add_queries(ws, options)


def _add_queries(ws: Workspace, options: QueryBatchOptions) -> QueryBatchResult:
    images_dir = Path(options.images)
    if not images_dir.is_dir():
        raise InputError("no such image folder", path=images_dir)
    poses_path = Path(options.poses)
    if poses_path.is_dir():
        poses, model_intrinsics = _poses_from_model(poses_path)
    else:
        poses, model_intrinsics = read_poses(poses_path), {}
    if options.intrinsics is not None:
        intrinsics = {e.name: e for e in read_intrinsics(Path(options.intrinsics))}
    else:
        intrinsics = model_intrinsics

    batch = options.batch or datetime.datetime.now(datetime.timezone.utc).strftime("batch-%Y%m%dT%H%M%SZ")
    result = QueryBatchResult(batch)
    store, headers = open_workspace(ws, full_model=False)
    try:
        map_names = {image.name for image in headers.images.values()}
        existing = store.image_ids_by_name()
        ingested = store.query_names()
        new = []
        for entry in poses:
            where = f"{poses_path}:{entry.line}" if not poses_path.is_dir() else f"{poses_path}: image {entry.name!r}"
            if entry.name in map_names:
                raise InputError(f"query {entry.name!r} has the name of a map image", path=where)
            if entry.name in ingested:
                result.skipped.append(entry.name)
                continue
            if entry.name in existing:
                raise InputError(f"{entry.name!r} is already an image of {ws.database} "
                                 "that is neither a map image nor a query", path=where)
            new.append(entry)

        cameras = {}
        for entry in new:
            path = images_dir / entry.name
            width, height = _image_size(path)
            if entry.name in intrinsics:
                intr = intrinsics[entry.name]
                if (intr.width, intr.height) != (width, height):
                    src = (f"{options.intrinsics}:{intr.line}" if options.intrinsics is not None
                           else f"{poses_path}: camera of {entry.name!r}")
                    raise InputError(f"intrinsics say {intr.width}x{intr.height} but "
                                     f"{path} is {width}x{height}", path=src)
                cameras[entry.name] = (intr.camera(), True)
            elif options.intrinsics is not None:
                raise InputError(f"no intrinsics for query {entry.name!r}", path=options.intrinsics)
            else:
                cameras[entry.name] = (pycolmap.infer_camera_from_image(path), False)
                result.inferred_cameras.append(entry.name)
        if result.inferred_cameras:
            log.warning("no intrinsics given for %d queries: cameras inferred from the images "
                        "(COLMAP's default focal length guess); pass --intrinsics for real values",
                        len(result.inferred_cameras))

        extraction = extraction_options_from_dict(json.loads(store.meta()["feature_extraction"]))
        names = [e.name for e in new]
        if options.executor == "dask":
            features = extract_sift_on(executor_for(options), images_dir, names, extraction, options.progress)
        else:
            sizes = {e.name: (cameras[e.name][0].width, cameras[e.name][0].height) for e in new}
            # --workers bounds the threads unless --num-threads says how many.
            threads = options.num_threads if options.num_threads > 0 else options.num_workers or -1
            features = extract_sift(images_dir, names, extraction, threads, options.progress, sizes,
                                    options.extraction_memory_gb)
        added_at = utc_now()
        image_dir = str(images_dir.resolve())
        records = [QueryRecord(e.name, cameras[e.name][0], cameras[e.name][1], *features[e.name],
                               e.qvec, e.tvec, batch, added_at, image_dir) for e in new]
        with store.transaction():
            run_id = store.start_run("queries_add", {
                "images": str(images_dir), "poses": str(poses_path),
                "intrinsics": str(options.intrinsics) if options.intrinsics else None,
                "batch": batch}, added_at)
            add_query_images(store, records)
            store.finish_run(run_id, utc_now(), {"added": len(records), "skipped": len(result.skipped)})
        result.added = [r.name for r in records]
        return result
    finally:
        store.close()


def add_query_images(store: Store, records: list[QueryRecord]) -> list[int]:
    """Append query images (camera, trivial rig and frame, image, features, cd_queries row)
    inside the caller's transaction. Returns the new image ids in order."""
    ids = []
    for r in records:
        cam = r.camera
        cur = store.conn.execute(
            "INSERT INTO cameras (model, width, height, params, prior_focal_length) VALUES (?, ?, ?, ?, ?)",
            (int(cam.model.value), cam.width, cam.height,
             np.asarray(cam.params, dtype=np.float64).tobytes(), int(r.prior_focal_length)))
        camera_id = cur.lastrowid
        cur = store.conn.execute("INSERT INTO rigs (ref_sensor_id, ref_sensor_type) VALUES (?, ?)",
                                 (camera_id, CAMERA_SENSOR))
        rig_id = cur.lastrowid
        image_id = store.conn.execute("INSERT INTO images (name, camera_id) VALUES (?, ?)",
                                      (r.name, camera_id)).lastrowid
        frame_id = store.conn.execute("INSERT INTO frames (rig_id) VALUES (?)", (rig_id,)).lastrowid
        store.conn.execute(
            "INSERT INTO frame_data (frame_id, data_id, sensor_id, sensor_type) VALUES (?, ?, ?, ?)",
            (frame_id, image_id, camera_id, CAMERA_SENSOR))
        store.conn.execute("INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?, ?, ?, ?)",
                           (image_id, *r.keypoints))
        store.conn.execute(
            "INSERT INTO descriptors (image_id, type, rows, cols, data) VALUES (?, ?, ?, ?, ?)",
            (image_id, *r.descriptors))
        store.conn.execute(
            "INSERT INTO cd_queries (image_id, batch, qw, qx, qy, qz, tx, ty, tz, added_at, image_dir)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (image_id, r.batch, *map(float, r.qvec), *map(float, r.tvec), r.added_at, r.image_dir))
        ids.append(image_id)
    return ids
