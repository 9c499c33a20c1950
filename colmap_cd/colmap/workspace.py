"""Open and validate a COLMAP workspace, and initialise its cd_ tables.

A workspace is COLMAP's usual layout: ``WS/database.db``, ``WS/images/``, ``WS/sparse/0/``
(binary or text model), each overridable. Validation reads everything and writes nothing;
``init_workspace`` then creates the cd_ tables, after re-extracting a few map images to check
that queries will be described as the map was. Existing rows of COLMAP's tables and the model
files are never modified.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmap_cd import __version__
from colmap_cd.colmap.map_geometry import ModelHeaders, headers_of, read_headers
from colmap_cd.colmap.models import write_model_rows
from colmap_cd.colmap.sift_view import (
    MIN_COVERAGE,
    check_view_model,
    extract_view,
    finish_view_with_points,
    read_h5_view,
    reason_for_view,
    write_h5_view,
)
from colmap_cd.db.schema import SCHEMA_VERSION, create_or_migrate_schema
from colmap_cd.db.store import COLMAP_TABLES, Store
from colmap_cd.db.upgrade import legacy_summary, upgrade_database
from colmap_cd.errors import InputError
from colmap_cd.formats import SUPPORTED_CAMERA_MODELS, validate_image_name
from colmap_cd.options import Options, option, progress_option

log = logging.getLogger(__name__)

MODEL_FILES = ("cameras", "images", "points3D")
AGREEMENT_IMAGES = 2  # map images re-extracted at init to check the queries' features will match


@dataclass(frozen=True)
class Workspace:
    root: Path
    database: Path
    images: Path
    sparse: Path

    @classmethod
    def at(cls, root, database=None, image_path=None, sparse=None) -> "Workspace":
        root = Path(root)
        return cls(root, Path(database) if database else root / "database.db",
                   Path(image_path) if image_path else root / "images",
                   Path(sparse) if sparse else root / "sparse" / "0")

    def open_store(self, readonly: bool = False) -> Store:
        return Store(self.database, readonly=readonly)

    def image_file(self, name: str) -> Path:
        """Path of a map image; names from the database never leave the image folder."""
        return self.images / validate_image_name(name, str(self.database))


# Databases this process holds the workspace lock of: resolved path -> (fd, depth).
_LOCKS: dict[str, list] = {}


@contextlib.contextmanager
def workspace_lock(ws: Workspace):
    """Hold the workspace's write lock for the block: an exclusive flock on its database file.

    Two colmap-cd processes never write one workspace at once; the second gets an InputError
    (exit 2) before it reads or writes anything. Re-entrant within a process (``run`` holds it
    over its stages) and released by the kernel when the process exits, even killed; forked
    workers let go of their inherited copy (``forget_inherited_locks``) so that a worker that
    outlives a killed driver does not hold it. SQLite's own locks are fcntl locks, which flock
    does not touch.
    """
    if not Path(ws.database).is_file():
        yield  # the store's own check says what is wrong
        return
    key = str(Path(ws.database).resolve())
    if key in _LOCKS:
        _LOCKS[key][1] += 1
        try:
            yield
        finally:
            _LOCKS[key][1] -= 1
        return
    fd = os.open(key, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise InputError("another colmap-cd process is working on this workspace; run again "
                         "when it has finished", path=ws.database) from None
    _LOCKS[key] = [fd, 1]
    try:
        yield
    finally:
        del _LOCKS[key]
        os.close(fd)


def forget_inherited_locks() -> None:
    """In a forked worker: close the inherited descriptors of the parent's workspace locks.
    The parent still holds each lock (a flock lasts while any descriptor of it is open)."""
    for fd, _ in _LOCKS.values():
        os.close(fd)
    _LOCKS.clear()


def _check_model_folder(path: Path) -> None:
    if not path.is_dir():
        raise InputError("no such model folder", path=path)
    for stem in MODEL_FILES:
        if not ((path / f"{stem}.bin").is_file() or (path / f"{stem}.txt").is_file()):
            raise InputError(f"not a COLMAP model ({stem}.bin or {stem}.txt is missing)", path=path)


def read_model(path: Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model folder (binary or text); InputError when it is missing or broken."""
    path = Path(path)
    _check_model_folder(path)
    try:
        return pycolmap.Reconstruction(path)
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
        first_line = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise InputError(f"cannot read the COLMAP model ({first_line})", path=path) from None


def read_model_headers(path: Path) -> ModelHeaders:
    """The ModelHeaders of a COLMAP model folder: from the binary files' headers, without
    points2D or tracks, or from the whole model when it is text; InputError when it is
    missing or broken."""
    path = Path(path)
    _check_model_folder(path)
    try:
        headers = read_headers(path)
    except (ValueError, OSError) as e:
        raise InputError(f"cannot read the COLMAP model ({e})", path=path) from None
    return headers if headers is not None else headers_of(read_model(path))


def check_colmap_database(store: Store, root: Path | None = None):
    missing = COLMAP_TABLES - store.tables()
    legacy = legacy_summary(store) if missing else None
    if legacy is not None:
        raise InputError(
            f"a COLMAP database from before 3.12 ({legacy['images']} images, {legacy['cameras']} "
            f"cameras, no rigs or frames); run 'colmap-cd init {root or store.path.parent} --upgrade' to upgrade "
            "it as COLMAP 3.12+ does (a backup copy is kept)", path=store.path)
    if missing:
        raise InputError(f"not a COLMAP (>= 3.12) database: missing tables "
                         f"{', '.join(sorted(missing))}", path=store.path)
    if store.user_version() <= 0:
        raise InputError("not a COLMAP database (user_version is 0)", path=store.path)


def validate(ws: Workspace, store: Store, model: ModelHeaders, features: bool = True) -> dict:
    """Check that the database, the model and the image folder describe the same map.
    Raises InputError on the first inconsistency; returns a summary. ``features``: check too
    that the map's features can be compared with queries' SIFT (its own SIFT descriptors, or a
    SIFT view built by init)."""
    check_colmap_database(store, ws.root)
    db_images = store.images()
    counts = store.keypoint_counts()
    descriptors = store.descriptor_shapes()
    cameras = store.cameras()
    if not ws.images.is_dir():
        raise InputError("no such image folder", path=ws.images)
    if not model.images:
        raise InputError("the model has no registered images", path=ws.sparse)
    for image_id, image in sorted(model.images.items()):
        where = f"{ws.sparse}: image {image_id} {image.name!r}"
        db_image = db_images.get(image_id)
        if db_image is None:
            raise InputError(f"{where} is not in {ws.database}")
        if db_image.name != image.name:
            raise InputError(f"{where} is named {db_image.name!r} in {ws.database}")
        n_db = counts.get(image_id, 0)
        if n_db != image.num_points2D:
            raise InputError(f"{where} has {image.num_points2D} points2D but {n_db} keypoints in "
                             f"{ws.database}")
        n_descriptors = descriptors.get(image_id, (0, 0))[0]
        if n_descriptors not in (0, n_db):
            raise InputError(f"{where} has {n_db} keypoints but {n_descriptors} descriptors in {ws.database}")
        if not ws.image_file(image.name).is_file():
            raise InputError(f"image file {ws.image_file(image.name)} is missing", path=where)
    for camera_id in sorted({img.camera_id for img in model.images.values()}):
        if camera_id not in model.camera_models:
            raise InputError(f"image of camera {camera_id}, which the model does not have", path=ws.sparse)
        if model.camera_models[camera_id] not in SUPPORTED_CAMERA_MODELS:
            raise InputError(f"camera {camera_id} uses model {model.camera_models[camera_id]}, which "
                             f"is not supported (supported: {', '.join(SUPPORTED_CAMERA_MODELS)})", path=ws.sparse)
        if camera_id not in cameras:
            raise InputError(f"camera {camera_id} is not in {ws.database}", path=ws.sparse)
    if store.has_sift_view():
        check_view_model(store, model)
    elif features:
        reason = reason_for_view(store, sorted(model.images))
        if reason is not None:
            raise InputError(f"the map's features cannot be compared with queries' SIFT: {reason}; run "
                             f"'colmap-cd init {ws.root}' to build its SIFT view", path=ws.database)
    return {"map_images": len(model.images), "points3D": model.num_points3D,
            "cameras": len({img.camera_id for img in model.images.values()})}


def open_workspace(ws: Workspace, require_init: bool = True, readonly: bool = False, full_model: bool = True):
    """Open, validate and return (store, model). The caller closes the store. ``readonly``:
    for commands that only read (they work on a read-only workspace too). ``model`` is the
    pycolmap Reconstruction, or with ``full_model=False`` the model's ModelHeaders, for
    commands that need no points2D or tracks (2.2 GB and 5-10 s fewer on a city's map)."""
    store = ws.open_store(readonly)
    try:
        check_colmap_database(store, ws.root)
        if full_model:
            model = read_model(ws.sparse)
            validate(ws, store, headers_of(model))
        else:
            model = read_model_headers(ws.sparse)
            validate(ws, store, model)
        version = store.schema_version()
        if require_init and version is None:
            raise InputError(f"no cd_ tables; run 'colmap-cd init {ws.root}' first", path=ws.database)
        if require_init and version > SCHEMA_VERSION:
            raise InputError(f"cd_ schema version {version} is newer than this colmap_cd "
                             f"supports ({SCHEMA_VERSION}); upgrade colmap_cd", path=ws.database)
        if require_init and version < SCHEMA_VERSION:
            raise InputError(f"cd_ schema version {version} is older than this colmap_cd's "
                             f"({SCHEMA_VERSION}); run 'colmap-cd init {ws.root}' to migrate it", path=ws.database)
    except BaseException:
        store.close()
        raise
    return store, model


SIFT_VIEW = ("auto", "always", "never")


@dataclass
class InitOptions(Options):
    extraction_options: Path | None = option(None, "the SIFT options the map was extracted with, as JSON; none: "
                                             "COLMAP's defaults", metavar="FILE.json")
    upgrade: bool = option(False, "upgrade a database from before COLMAP 3.12 (rigs and frames) first, keeping a "
                           "backup")
    sift_view: str = option("auto", "build the map's own SIFT view, tied to its 3D points: auto (when its database "
                            "has no SIFT descriptors, or there is no database), always, or never", choices=SIFT_VIEW)
    features: Path | None = option(None, "hloc's features.h5 of the map, when it holds SIFT (hloc's sift "
                                   "configuration): its keypoints and descriptors become the map's SIFT view, not "
                                   "extracted again", metavar="FILE.h5")
    progress: bool = progress_option()

    def check(self):
        self.require("sift_view", self.sift_view in SIFT_VIEW, f"must be one of {', '.join(SIFT_VIEW)}")


def init_workspace(ws: Workspace, extraction_options: dict | None = None, upgrade: bool = False,
                   sift_view: str = "auto", progress: bool = True, features: Path | None = None) -> dict:
    """Validate the workspace and create (or migrate) its cd_ tables. Re-running is a no-op.

    ``extraction_options``: the SIFT options the map's features were extracted with (as in
    features.extraction_options_to_dict); default COLMAP's. Recorded in cd_meta so that
    queries are extracted the same way. ``upgrade``: upgrade a database from before COLMAP 3.12
    first (colmap_cd.db.upgrade, a backup copy kept); without it such a database is an InputError
    that says so. ``sift_view`` (SIFT_VIEW): when to build the map's SIFT view (sift_view.py);
    a model folder without a database first gets one made from the model (database_from_model).
    ``features``: hloc's features.h5 holding the map's SIFT, read as its view (sift_view.read_h5_view).
    """
    created = None
    if not Path(ws.database).exists() and sift_view != "never":
        created = database_from_model(ws)
    with workspace_lock(ws):
        summary = _init_workspace(ws, extraction_options, upgrade, sift_view, progress, features)
    summary["database_created"] = created
    return summary


def _init_workspace(ws: Workspace, extraction_options: dict | None, upgrade: bool, sift_view: str,
                    progress: bool, features: Path | None) -> dict:
    upgraded = None
    if upgrade:
        with ws.open_store() as store:
            is_legacy = legacy_summary(store) is not None
        if is_legacy:
            # Validate what can be validated before touching the database.
            read_model_headers(ws.sparse)
            upgraded = upgrade_database(ws.database)
    store = ws.open_store()
    try:
        check_colmap_database(store, ws.root)
        model = read_model_headers(ws.sparse)
        summary = validate(ws, store, model, features=False)
        reason = reason_for_view(store, sorted(model.images))
        if features is not None and sift_view == "never":
            raise InputError("--features makes the map's SIFT view: it cannot go with --sift-view never")
        if reason is not None and sift_view == "never":
            raise InputError(f"the map's features cannot be compared with queries' SIFT: {reason}; "
                             "init --sift-view auto builds its SIFT view", path=ws.database)
        view = store.has_sift_view() or sift_view == "always" or reason is not None or features is not None
        from colmap_cd.colmap.features import extraction_options_from_dict, extraction_options_to_dict
        extraction = extraction_options_from_dict(extraction_options or {})
        options = extraction_options_to_dict(extraction)
        agreement = None
        if store.schema_version() is None and not view:
            agreement = map_feature_agreement(ws, store, model, extraction)
        if store.schema_version() is not None and extraction_options is not None:
            recorded = json.loads(store.meta().get("feature_extraction", "{}"))
            if recorded != options:
                raise InputError(f"already initialised with other feature "
                                 f"extraction options ({json.dumps(recorded, sort_keys=True)})", path=ws.database)
        meta = {"feature_extraction": json.dumps(options, sort_keys=True), "created_by": f"colmap_cd {__version__}"}
        if agreement is not None:
            meta["feature_agreement"] = json.dumps(agreement, sort_keys=True)
        h5_rows = full_model = None
        if features is not None and not store.has_sift_view():  # read and checked before anything is written
            full_model = read_model(ws.sparse)
            h5_rows = read_h5_view(store, full_model, features)
        state = create_or_migrate_schema(store, meta)
        coverage = None
        if h5_rows is not None:
            coverage = write_h5_view(ws, store, full_model, h5_rows, features)
            # hloc's SIFT is not COLMAP's extractor: whether queries will find its keypoints again.
            agreement = map_feature_agreement(ws, store, model, extraction)
            with store.transaction():
                store.set_meta("feature_agreement", json.dumps(agreement, sort_keys=True))
        elif view and not store.has_sift_view():
            recorded = store.meta().get("feature_extraction")  # the options the map's tables were made with
            extraction = extraction_options_from_dict(json.loads(recorded)) if recorded else extraction
            log.info("building the map's SIFT view%s", f" ({reason})" if reason else "")
            coverage = extract_view(ws, store, read_model(ws.sparse), extraction, progress)
            if coverage["share_seen"] < MIN_COVERAGE:
                log.warning("the SIFT view covers only %.1f %% of the map's 3D points: changes of the others are "
                            "judged from their neighbours'", 100 * coverage["share_seen"])
        elif store.has_sift_view():
            coverage = json.loads(store.meta()["sift_view"])
            if "view_point_ids_from" not in coverage:  # a view made before its own points (cd_ schema 6)
                kept = {"source": coverage["source"]} if "source" in coverage else {}
                coverage = finish_view_with_points(ws, store, read_model(ws.sparse), **kept)
        summary["schema"] = state
        summary["schema_version"] = store.schema_version()
        summary["upgraded"] = upgraded
        summary["feature_agreement"] = agreement
        summary["sift_view"] = coverage
        summary["sift_view_reason"] = reason
        return summary
    finally:
        store.close()


def database_from_model(ws: Workspace) -> dict:
    """Write a COLMAP database for a model folder that has none: its cameras, rigs, frames and
    images with their ids, and each image's points2D as its keypoints (what hloc writes, without
    descriptors). Checked first (the model, the image files); written beside and linked into
    place, so nothing is half-written and an existing database is never replaced. Returns counts."""
    model = read_model(ws.sparse)
    if not ws.images.is_dir():
        raise InputError("no such image folder", path=ws.images)
    for image_id in model.reg_image_ids():
        path = ws.image_file(model.images[image_id].name)
        if not path.is_file():
            raise InputError(f"image file {path} of the model's image {image_id} is missing", path=ws.sparse)
    target = Path(ws.database)
    target.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(dir=target.parent, prefix=".database-"))
    try:
        db = pycolmap.Database.open(str(scratch / "database.db"))
        try:
            write_model_rows(db, model)
            for image in model.images.values():
                db.write_keypoints(image.image_id, np.array([p.xy for p in image.points2D], np.float32).reshape(-1, 2))
        finally:
            db.close()
        try:
            os.link(scratch / "database.db", target)
        except FileExistsError:
            raise InputError("a database appeared while init wrote one; run init again", path=target) from None
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    log.info("wrote %s from the model: %d cameras, %d images", target, len(model.cameras), len(model.images))
    return {"path": str(target), "cameras": len(model.cameras), "images": len(model.images)}


def map_feature_agreement(ws: Workspace, store: Store, model: ModelHeaders,
                          options: pycolmap.FeatureExtractionOptions, num_images: int = AGREEMENT_IMAGES) -> dict:
    """features.feature_agreement on ``num_images`` registered map images spread over the map:
    whether queries extracted with ``options`` will be described as the map was."""
    ids = sorted(model.images)
    picked = [ids[i] for i in np.unique(np.linspace(0, len(ids) - 1, min(num_images, len(ids))).round().astype(int))]
    images = [(model.images[i].name, store.keypoints(i), store.descriptors(i)) for i in picked]
    from colmap_cd.colmap.features import feature_agreement
    return feature_agreement(ws.images, images, options)


class ImageReader:
    """Reads the images of pairs: map images from the workspace, queries from the folder
    recorded at ingestion (cd_queries.image_dir)."""

    def __init__(self, ws: Workspace, store: Store):
        self.ws, self.images, self.query_dirs = ws, store.images(), store.query_image_dirs()

    def read(self, image_id: int) -> tuple[np.ndarray, str]:
        """(BGR uint8 image, image name)."""
        name = self.images[image_id].name
        if image_id in self.query_dirs:
            path = Path(self.query_dirs[image_id]) / validate_image_name(name, str(self.ws.database))
        else:
            path = self.ws.image_file(name)
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError("missing or unreadable image", path=path)
        return image, name
