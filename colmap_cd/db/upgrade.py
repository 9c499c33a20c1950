"""Upgrade a COLMAP database from before 3.12 (no rigs and frames) as COLMAP 3.12+ does.

COLMAP 3.12 added rigs and frames: every image belongs to a frame of a rig. Opening an older
database with COLMAP 3.12+ (here pycolmap's ``Database.open``) creates the new tables, adds the
columns newer versions have (``descriptors.type``, the geometry blobs of
``two_view_geometries``) and moves ``pose_priors`` to its new layout, but leaves rigs and frames
empty; COLMAP then treats each camera as a trivial rig (``rig_id = camera_id``, the camera its
reference sensor) and each image as a trivial frame (``frame_id = image_id``). The upgrade
writes exactly those, so tools that read the tables (and colmap_cd's queries, which add rigs
and frames of their own) see a 3.12 database. Every existing value of COLMAP's tables is left
as it was; this is checked, and the database restored from its backup if not.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import pycolmap

from colmap_cd.db.store import Store
from colmap_cd.errors import InputError

log = logging.getLogger(__name__)

#: Tables every COLMAP database has had, and the ones 3.12 added.
LEGACY_TABLES = frozenset({"cameras", "images", "keypoints", "descriptors"})
RIG_TABLES = frozenset({"rigs", "rig_sensors", "frames", "frame_data"})
#: Tables whose existing values the upgrade must not change (every column they had), and of
#: two_view_geometries its inlier matches and configuration: COLMAP's migration replaces the
#: old "not set" sentinels of its F, E, H, qvec and tvec (zero or identity) with NULL.
CHECKED_TABLES = ("cameras", "images", "keypoints", "descriptors", "matches")
CHECKED_COLUMNS = {"two_view_geometries": ["pair_id", "rows", "cols", "data", "config"]}


def legacy_summary(store: Store) -> dict | None:
    """What a pre-3.12 database holds ({"images", "cameras", "user_version"}), or None when the
    database is not one (it is a 3.12+ database, or not COLMAP's at all)."""
    tables = store.tables()
    if not LEGACY_TABLES <= tables or RIG_TABLES <= tables:
        return None
    return {"images": store.count_rows("images"), "cameras": store.count_rows("cameras"),
            "user_version": store.user_version()}


def _backup_path(database: Path) -> Path:
    backup = database.with_name(database.name + ".pre-3.12.bak")
    n = 1
    while backup.exists():
        backup = database.with_name(f"{database.name}.pre-3.12.{n}.bak")
        n += 1
    return backup


def _digests(database: Path, columns: dict[str, list[str]]) -> dict[str, str]:
    with Store(database, readonly=True) as store:
        return {table: store.rows_digest(table, cols) for table, cols in columns.items()}


def _remove_wal(database: Path) -> None:
    for suffix in ("-wal", "-shm"):
        Path(f"{database}{suffix}").unlink(missing_ok=True)


def upgrade_database(database: Path) -> dict:
    """Upgrade a pre-3.12 COLMAP database in place, keeping a backup copy beside it; returns
    {"backup", "rigs", "frames"}. InputError when it is not a pre-3.12 database."""
    database = Path(database)
    with Store(database, readonly=True) as store:
        if legacy_summary(store) is None:
            raise InputError("not a COLMAP database from before 3.12 (nothing to upgrade)", path=database)
        present = store.tables()
        columns = {t: store.columns(t) for t in CHECKED_TABLES if t in present}
        columns.update({t: cols for t, cols in CHECKED_COLUMNS.items() if t in present})
    before = _digests(database, columns)
    backup = _backup_path(database)
    shutil.copy2(database, backup)
    log.info("upgrading %s as COLMAP 3.12+ does; the original is kept as %s", database, backup)
    try:
        db = pycolmap.Database.open(str(database))
        try:
            rigs = frames = 0
            for camera in db.read_all_cameras():
                if not db.exists_rig(camera.camera_id):
                    rig = pycolmap.Rig()
                    rig.rig_id = camera.camera_id
                    rig.add_ref_sensor(camera.sensor_id)
                    db.write_rig(rig, use_rig_id=True)
                    rigs += 1
            for image in db.read_all_images():
                if not db.exists_frame(image.image_id):
                    frame = pycolmap.Frame()
                    frame.frame_id = image.image_id
                    frame.rig_id = image.camera_id
                    frame.add_data_id(image.data_id)
                    db.write_frame(frame, use_frame_id=True)
                    frames += 1
        finally:
            db.close()
        after = _digests(database, columns)
        changed = sorted(t for t in columns if before[t] != after[t])
        if changed:
            raise RuntimeError(f"the upgrade changed existing rows of {', '.join(changed)}")
    except BaseException:
        _remove_wal(database)
        os.replace(shutil.copy2(backup, database.with_name(database.name + ".restore")), database)
        raise
    return {"backup": backup, "rigs": rigs, "frames": frames}
