"""Typed access to the workspace database: the only module that writes SQL.

COLMAP's own tables are read, and only ever appended to (query cameras, rigs, frames, images,
keypoints, descriptors); the cd_ tables are created from ``sql/schema.sql`` and migrated by the
scripts in ``sql/migrations/`` (``N.sql`` upgrades schema version N-1 to N).

Work that must land whole runs inside ``with store.transaction():``.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import hashlib
import importlib.resources
import json
import os
import sqlite3
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pycolmap

from colmap_cd import __version__
from colmap_cd.errors import InputError
from colmap_cd.kernel.keypoint_states import REASON_NAMES, STATE_NAMES
from colmap_cd.kernel.poses import quaternions_to_rotations

SQL_DIR = importlib.resources.files("colmap_cd.sql")  # sql/ of the repository (pyproject.toml)
SCHEMA_VERSION = 4

#: Tables every COLMAP (>= 3.12, pycolmap 4) database has.
COLMAP_TABLES = frozenset({"cameras", "images", "keypoints", "descriptors", "matches",
                           "two_view_geometries", "rigs", "rig_sensors", "frames", "frame_data"})
CD_TABLES = ("cd_meta", "cd_queries", "cd_pairs", "cd_alignments", "cd_pair_masks",
             "cd_feature_votes", "cd_master_masks", "cd_global_descriptors", "cd_retrieval_models",
             "cd_observation_changes", "cd_point_changes", "cd_runs", "cd_probes", "cd_point_evidence",
             "cd_releases", "cd_release_changes")
CAMERA_SENSOR = int(pycolmap.SensorType.CAMERA.value)

#: The results a stage writes, by name (registry.StageSpec.results): (table, the condition of
#: its rows, None for the whole table).
RESULT_SETS = {
    "alignments": ("cd_alignments", None),
    "pair_masks": ("cd_pair_masks", None),
    "feature_votes": ("cd_feature_votes", None),
    "master_masks": ("cd_master_masks", None),
    "direct_marks": ("cd_observation_changes", "source = 'direct'"),
    "global_descriptors": ("cd_global_descriptors", None),
    "retrieval_models": ("cd_retrieval_models", None),
    "indirect_marks": ("cd_observation_changes", "source = 'indirect'"),
    "point_changes": ("cd_point_changes", None),
    "probes": ("cd_probes", None),
    "point_evidence": ("cd_point_evidence", None),
}
#: Status updates that send a stage's work units back (registry.StageSpec.resets): (table, its
#: key, the columns the stage writes, the assignment, which rows).
RESETS = {
    "pairs_aligned": ("cd_pairs", "pair_id", ("status", "reason"), "status = 'selected', reason = NULL",
                      "status IN ('aligned', 'rejected')"),
    "pairs_detected": ("cd_pairs", "pair_id", ("status",), "status = 'aligned'", "status = 'detected'"),
}


def utc_now() -> str:
    """The time stamp format of the cd_ tables: ISO 8601, UTC, seconds."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


class PairRow(NamedTuple):
    """A cd_pairs row."""

    pair_id: int
    query_image_id: int
    map_image_id: int
    distance_m: float
    angle_rad: float
    status: str  # selected / aligned / rejected / detected
    reason: str | None


class AlignedPair(NamedTuple):
    """A pair with its homography, as the stages after align read it."""

    pair_id: int
    query_image_id: int
    map_image_id: int
    map_from_query: np.ndarray  # (3, 3) H, query pixels -> map pixels


class PairMask(NamedTuple):
    """One side's change mask of a detected pair."""

    pair_id: int
    query_image_id: int
    map_image_id: int
    map_from_query: np.ndarray  # (3, 3)
    mask: np.ndarray  # (h, w) uint8 0/255


class ObservationChange(NamedTuple):
    image_id: int
    point2D_idx: int
    point3D_id: int


class PointChange(NamedTuple):
    """A cd_point_changes row."""

    point3D_id: int
    changed: int  # 0 / 1
    source: str | None  # direct / indirect (a master mask marked an observation) / pairs
    votes_changed: int
    votes_total: int
    state: str  # changed / unchanged / unknown
    log_odds: float
    confidence: float  # P(changed)


class RejectedPair(NamedTuple):
    """A rejected pair detect probes by the query's VPS pose (no homography)."""

    pair_id: int
    query_image_id: int
    map_image_id: int
    map_from_query: None = None


@dataclass
class Release:
    """One map version (cd_releases)."""
    version: int
    parent: int  # the version its changes apply to (0: the workspace's model)
    created_at: str
    status: str  # released | withdrawn
    manifest: dict
    changelog: dict


@dataclass(frozen=True)
class DbImage:
    image_id: int
    name: str
    camera_id: int


@dataclass(frozen=True)
class DbCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray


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


class Store:
    """A connection to a workspace's database.db."""

    def __init__(self, path: Path, readonly: bool = False):
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such database")
        uri = f"file:{self.path}?mode={'ro' if readonly else 'rw'}"
        if os.statvfs(self.path).f_flag & os.ST_RDONLY:
            if not readonly:
                raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self.path))
            # A WAL database (COLMAP's are) cannot be opened there without its -shm file, and
            # nothing can write it there: it is read as immutable.
            uri += "&immutable=1"
        try:
            # isolation_level=None: transactions are explicit (BEGIN/COMMIT in transaction()).
            # A read-only connection may be closed by another thread than its user (a dask
            # worker's states are closed from its event loop once the stage is done).
            self.conn = sqlite3.connect(uri, uri=True, isolation_level=None, timeout=60,
                                        check_same_thread=not readonly)
            self.conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
        except sqlite3.DatabaseError as e:
            raise InputError(f"{self.path}: not an SQLite database ({e})") from None
        self._in_transaction = False

    def close(self):
        self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _rollback(self) -> None:
        if self.conn.in_transaction:  # SQLite itself rolls back on some errors (a full disk)
            self.conn.execute("ROLLBACK")

    @contextlib.contextmanager
    def transaction(self):
        """BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on any exception."""
        if self._in_transaction:
            yield
            return
        self.conn.execute("BEGIN IMMEDIATE")
        self._in_transaction = True
        try:
            yield
        except BaseException:
            self._rollback()
            raise
        else:
            self.conn.execute("COMMIT")
        finally:
            self._in_transaction = False

    # --- COLMAP's tables -------------------------------------------------------------------

    def tables(self) -> set[str]:
        return {r[0] for r in self.conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}

    def user_version(self) -> int:
        return int(self.conn.execute("PRAGMA user_version").fetchone()[0])

    def columns(self, table: str) -> list[str]:
        return [r[1] for r in self.conn.execute(f"PRAGMA table_info({table})")]  # noqa: S608

    def count_rows(self, table: str) -> int:
        return int(self.conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0])  # noqa: S608

    def rows_digest(self, table: str, columns: list[str]) -> str:
        """SHA-256 over the table's rows (those columns, in rowid order): whether rows changed."""
        digest = hashlib.sha256()
        for row in self.conn.execute(f"SELECT {', '.join(columns)} FROM {table} ORDER BY rowid"):  # noqa: S608
            digest.update(repr(row).encode())
        return digest.hexdigest()

    def images(self) -> dict[int, DbImage]:
        rows = self.conn.execute("SELECT image_id, name, camera_id FROM images")
        return {r[0]: DbImage(*r) for r in rows}

    def image_ids_by_name(self) -> dict[str, int]:
        return {r[1]: r[0] for r in self.conn.execute("SELECT image_id, name FROM images")}

    def cameras(self) -> dict[int, DbCamera]:
        models = {m.value: name for name, m in pycolmap.CameraModelId.__members__.items()}
        out = {}
        for cid, model, w, h, params in self.conn.execute(
                "SELECT camera_id, model, width, height, params FROM cameras"):
            out[cid] = DbCamera(cid, models.get(model, f"unknown model id {model}"), w, h,
                                np.frombuffer(params or b"", dtype=np.float64))
        return out

    def keypoint_counts(self) -> dict[int, int]:
        return dict(self.conn.execute("SELECT image_id, rows FROM keypoints"))

    def descriptor_counts(self) -> dict[int, int]:
        return dict(self.conn.execute("SELECT image_id, rows FROM descriptors"))

    def _feature_blob(self, table: str, image_id: int, dtype, empty_cols: int) -> np.ndarray:
        row = self.conn.execute(f"SELECT rows, cols, data FROM {table} WHERE image_id = ?", (image_id,)).fetchone()
        if row is None:
            return np.zeros((0, empty_cols), dtype)
        rows, cols, data = row
        return np.frombuffer(data, dtype=dtype).reshape(rows, cols)

    def keypoints(self, image_id: int) -> np.ndarray:
        """(N, cols) float32 keypoints of an image, COLMAP's layout (x, y, a11, a12, a21, a22)."""
        return self._feature_blob("keypoints", image_id, np.float32, 6)

    def descriptors(self, image_id: int) -> np.ndarray:
        """(N, 128) uint8 descriptors of an image."""
        return self._feature_blob("descriptors", image_id, np.uint8, 128)

    def feature_rows(self, image_ids) -> dict[int, tuple]:
        """Raw (keypoints row, descriptors row) of images, for the no-modification checks."""
        out = {}
        for iid in image_ids:
            k = self.conn.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (iid,)).fetchone()
            d = self.conn.execute("SELECT type, rows, cols, data FROM descriptors WHERE image_id = ?",
                                  (iid,)).fetchone()
            out[iid] = (k, d)
        return out

    def add_query_images(self, records: list[QueryRecord]) -> list[int]:
        """Append query images (camera, trivial rig and frame, image, features, cd_queries row)
        inside the caller's transaction. Returns the new image ids in order."""
        ids = []
        for r in records:
            cam = r.camera
            cur = self.conn.execute(
                "INSERT INTO cameras (model, width, height, params, prior_focal_length) VALUES (?, ?, ?, ?, ?)",
                (int(cam.model.value), cam.width, cam.height,
                 np.asarray(cam.params, dtype=np.float64).tobytes(), int(r.prior_focal_length)))
            camera_id = cur.lastrowid
            cur = self.conn.execute("INSERT INTO rigs (ref_sensor_id, ref_sensor_type) VALUES (?, ?)",
                                    (camera_id, CAMERA_SENSOR))
            rig_id = cur.lastrowid
            image_id = self.conn.execute("INSERT INTO images (name, camera_id) VALUES (?, ?)",
                                         (r.name, camera_id)).lastrowid
            frame_id = self.conn.execute("INSERT INTO frames (rig_id) VALUES (?)", (rig_id,)).lastrowid
            self.conn.execute(
                "INSERT INTO frame_data (frame_id, data_id, sensor_id, sensor_type) VALUES (?, ?, ?, ?)",
                (frame_id, image_id, camera_id, CAMERA_SENSOR))
            self.conn.execute("INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?, ?, ?, ?)",
                              (image_id, *r.keypoints))
            self.conn.execute(
                "INSERT INTO descriptors (image_id, type, rows, cols, data) VALUES (?, ?, ?, ?, ?)",
                (image_id, *r.descriptors))
            self.conn.execute(
                "INSERT INTO cd_queries (image_id, batch, qw, qx, qy, qz, tx, ty, tz, added_at, image_dir)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (image_id, r.batch, *map(float, r.qvec), *map(float, r.tvec), r.added_at, r.image_dir))
            ids.append(image_id)
        return ids

    # --- cd_ tables ------------------------------------------------------------------------

    def schema_version(self) -> int | None:
        """The cd_ schema version, or None when the database has no cd_ tables yet."""
        if "cd_meta" not in self.tables():
            return None
        row = self.conn.execute("SELECT value FROM cd_meta WHERE key = 'schema_version'").fetchone()
        if row is None:
            raise InputError(f"{self.path}: cd_meta has no schema_version")
        return int(row[0])

    def create_or_migrate_schema(self, meta: dict[str, str]) -> str:
        """Create the cd_ tables, or migrate older ones. Returns 'created', 'migrated' or
        'current'. A newer schema than this toolkit knows is refused."""
        found = self.schema_version()
        if found is not None and found > SCHEMA_VERSION:
            raise InputError(f"{self.path}: cd_ schema version {found} is newer than this "
                             f"colmap_cd ({__version__}) supports ({SCHEMA_VERSION}); upgrade colmap_cd")
        if found == SCHEMA_VERSION:
            return "current"
        with self.transaction():
            if found is None:
                _execute_script(self.conn, (SQL_DIR / "schema.sql").read_text())
                for key, value in meta.items():
                    self.set_meta(key, value)
            else:
                for version in range(found + 1, SCHEMA_VERSION + 1):
                    script = SQL_DIR / "migrations" / f"{version}.sql"
                    if not script.is_file():
                        raise InputError(f"{self.path}: no migration from cd_ schema version "
                                         f"{version - 1} to {version} ({script} is missing)")
                    _execute_script(self.conn, script.read_text())
            self.set_meta("schema_version", str(SCHEMA_VERSION))
            self.set_meta("toolkit_version", __version__)
        return "created" if found is None else "migrated"

    def set_meta(self, key: str, value: str):
        self.conn.execute("INSERT INTO cd_meta (key, value) VALUES (?, ?) "
                          "ON CONFLICT(key) DO UPDATE SET value = excluded.value", (key, value))

    def meta(self) -> dict[str, str]:
        return dict(self.conn.execute("SELECT key, value FROM cd_meta"))

    def batches(self) -> list[str]:
        """The query batches, in the order they were added."""
        return [r[0] for r in self.conn.execute("SELECT batch FROM cd_queries GROUP BY batch ORDER BY min(image_id)")]

    def query_image_ids(self) -> set[int]:
        return {r[0] for r in self.conn.execute("SELECT image_id FROM cd_queries")}

    def query_names(self) -> set[str]:
        return {r[0] for r in self.conn.execute(
            "SELECT images.name FROM cd_queries JOIN images USING (image_id)")}

    def query_poses(self, batch: str | None = None):
        """VPS poses of the queries (of one batch, or all): image ids (Q,), cam_from_world
        rotations (Q, 3, 3) and translations (Q, 3), ordered by image id."""
        sql = "SELECT image_id, qw, qx, qy, qz, tx, ty, tz FROM cd_queries"
        rows = self.conn.execute(sql + (" WHERE batch = ? ORDER BY image_id" if batch else " ORDER BY image_id"),
                                 (batch,) if batch else ()).fetchall()
        data = np.array(rows, dtype=np.float64).reshape(-1, 8)
        return data[:, 0].astype(np.int64), quaternions_to_rotations(data[:, 1:5]), data[:, 5:8]

    def add_pairs(self, query_ids, map_ids, distances, angles) -> int:
        """Insert selected pairs; pairs already present are left as they are. Returns how
        many were added."""
        before = self.conn.total_changes
        self.conn.executemany(
            "INSERT OR IGNORE INTO cd_pairs (query_image_id, map_image_id, distance_m, angle_rad, status)"
            " VALUES (?, ?, ?, ?, 'selected')",
            zip(map(int, query_ids), map(int, map_ids), map(float, distances), map(float, angles)))
        return self.conn.total_changes - before

    def pair_image_ids(self) -> list[tuple[int, int]]:
        """(query_image_id, map_image_id) of every pair, whatever its status."""
        return self.conn.execute("SELECT query_image_id, map_image_id FROM cd_pairs ORDER BY pair_id").fetchall()

    def copy_images_to(self, database: Path, image_ids) -> None:
        """Copy images with their ids into another COLMAP database of the same schema (an empty
        one): their cameras, rigs, frames, keypoints and descriptors (remap's scratch database)."""
        ids = sorted({int(i) for i in image_ids})
        marks = ",".join("?" * len(ids))
        self.conn.execute("ATTACH DATABASE ? AS scratch", (str(database),))
        try:
            self.conn.execute("BEGIN")
            frames = f"SELECT frame_id FROM frame_data WHERE data_id IN ({marks}) AND sensor_type = {CAMERA_SENSOR}"
            rigs = f"SELECT rig_id FROM frames WHERE frame_id IN ({frames})"
            for table, where in (
                    ("cameras", f"camera_id IN (SELECT camera_id FROM images WHERE image_id IN ({marks}))"),
                    ("rigs", f"rig_id IN ({rigs})"), ("rig_sensors", f"rig_id IN ({rigs})"),
                    ("frames", f"frame_id IN ({frames})"), ("frame_data", f"frame_id IN ({frames})"),
                    ("images", f"image_id IN ({marks})"), ("keypoints", f"image_id IN ({marks})"),
                    ("descriptors", f"image_id IN ({marks})")):
                # Named columns: a database upgraded from before COLMAP 3.12 keeps its old column
                # order and extra columns (images.prior_qw, ...), the scratch database has 3.12's.
                cols = ", ".join(r[1] for r in self.conn.execute(f"PRAGMA scratch.table_info({table})"))
                self.conn.execute(f"INSERT INTO scratch.{table} ({cols}) SELECT {cols} FROM main.{table}"  # noqa: S608
                                  f" WHERE {where}", ids * (where.count("?") // len(ids)))
            self.conn.execute("COMMIT")
        except BaseException:
            self._rollback()
            raise
        finally:
            self.conn.execute("DETACH DATABASE scratch")

    def pairs(self, status: str | None = None) -> list[PairRow]:
        """The pairs (of one status, or all), by pair id."""
        sql = "SELECT pair_id, query_image_id, map_image_id, distance_m, angle_rad, status, reason FROM cd_pairs"
        if status is None:
            rows = self.conn.execute(sql + " ORDER BY pair_id")
        else:
            rows = self.conn.execute(sql + " WHERE status = ? ORDER BY pair_id", (status,))
        return [PairRow(*r) for r in rows]

    def last_run_options(self, stage: str) -> dict | None:
        """Options of the latest run of a stage (finished or not), or None."""
        row = self.conn.execute("SELECT options FROM cd_runs WHERE stage = ? ORDER BY run_id DESC LIMIT 1",
                                (stage,)).fetchone()
        return None if row is None else json.loads(row[0])

    def clear_result_sets(self, result_sets, resets=()) -> int:
        """Delete the rows of ``result_sets`` and apply ``resets`` (names in RESULT_SETS and
        RESETS), inside the caller's transaction; returns how many rows the first of them
        (resets first) touched: the work units sent back."""
        touched = []
        for name in resets:
            table, _, _, assign, where = RESETS[name]
            touched.append(self.conn.execute(f"UPDATE {table} SET {assign} WHERE {where}").rowcount)  # noqa: S608
        for name in result_sets:
            table, where = RESULT_SETS[name]
            touched.append(self.conn.execute(f"DELETE FROM {table}" + (f" WHERE {where}" if where else "")).rowcount)
        return touched[0] if touched else 0

    def results_options(self, stage: str) -> dict | None:
        """The options (and identity) the stage's results in the database were computed with;
        None when it has none (never run, or cleared since). Workspaces from before this was
        recorded: the options of its last run."""
        row = self.conn.execute("SELECT value FROM cd_meta WHERE key = ?", (f"results:{stage}",)).fetchone()
        if row is None:
            return self.last_run_options(stage)
        return json.loads(row[0])

    def set_results_options(self, stage: str, options: dict | None) -> None:
        self.set_meta(f"results:{stage}", json.dumps(options, sort_keys=True))

    # --- staging: a run that replaces results computes them in a file of its own ------------

    def create_staging(self, path: Path, tables: dict[str, list], resets: list[str], header: dict) -> None:
        """Create the staging database ``path`` for a run that replaces results: a copy of
        ``tables`` ({table: conditions of the rows it replaces, None for the whole table}) without
        the rows it replaces, ``resets`` applied, and ``header`` (what the run is) in
        cd_staging. Written to a temporary name and renamed: a file at ``path`` is whole."""
        path = Path(path)
        partial_path = path.with_name(path.name + ".part")
        partial_path.unlink(missing_ok=True)
        conn = sqlite3.connect(partial_path, isolation_level=None)
        try:
            conn.execute("ATTACH DATABASE ? AS ws", (str(self.path),))
            conn.execute("BEGIN")
            conn.execute("CREATE TABLE cd_staging (key TEXT PRIMARY KEY NOT NULL, value TEXT NOT NULL)")
            conn.executemany("INSERT INTO cd_staging VALUES (?, ?)",
                             [(k, json.dumps(v, sort_keys=True)) for k, v in header.items()])
            for table, replaced in tables.items():
                for (sql,) in self.conn.execute("SELECT sql FROM sqlite_master WHERE tbl_name = ? AND sql IS NOT NULL"
                                                " ORDER BY type DESC", (table,)):
                    conn.execute(sql)
                if None in replaced:
                    continue
                keep = " AND ".join(f"NOT ({c})" for c in replaced) or "1"
                conn.execute(f"INSERT INTO main.{table} SELECT * FROM ws.{table} WHERE {keep}")  # noqa: S608
            for name in resets:
                table, _, _, assign, where = RESETS[name]
                conn.execute(f"UPDATE main.{table} SET {assign} WHERE {where}")  # noqa: S608
            conn.execute("COMMIT")
        finally:
            conn.close()
        os.replace(partial_path, path)

    @staticmethod
    def staging_header(path: Path) -> dict | None:
        """The header of a staging database, None when there is none or it is unreadable."""
        if not Path(path).is_file():
            return None
        try:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            try:
                return {k: json.loads(v) for k, v in conn.execute("SELECT key, value FROM cd_staging")}
            finally:
                conn.close()
        except (sqlite3.DatabaseError, ValueError):
            return None

    @classmethod
    def open_staged(cls, path: Path, database: Path) -> "Store":
        """A store whose own tables are the staging database's, the workspace's database
        attached behind them: reads of tables the staging database lacks go to the workspace."""
        store = cls(path)
        store.conn.execute("ATTACH DATABASE ? AS ws", (str(database),))
        return store

    def set_staging_value(self, key: str, value) -> None:
        """In a staged store: update one header value."""
        with self.transaction():
            self.conn.execute("UPDATE cd_staging SET value = ? WHERE key = ?", (json.dumps(value, sort_keys=True), key))

    @contextlib.contextmanager
    def staging_attached(self, path: Path):
        """The staging database attached as ``staged`` for the block (SQLite attaches and
        detaches only outside a transaction)."""
        self.conn.execute("ATTACH DATABASE ? AS staged", (str(path),))
        try:
            yield
        finally:
            self.conn.execute("DETACH DATABASE staged")

    def adopt_staging(self, result_sets, resets) -> None:
        """Copy a staged run's results from the attached staging database (``staging_attached``)
        into this one, inside the caller's transaction and after the replaced rows were
        cleared: the rows of ``result_sets``, and the columns ``resets`` update, by key."""
        for name in result_sets:
            table, where = RESULT_SETS[name]
            self.conn.execute(f"INSERT INTO main.{table} SELECT * FROM staged.{table}"  # noqa: S608
                              + (f" WHERE {where}" if where else ""))
        for name in resets:
            table, key, columns, _, _ = RESETS[name]
            assign = ", ".join(f"{c} = s.{c}" for c in columns)
            self.conn.execute(f"UPDATE main.{table} SET {assign} FROM staged.{table} AS s"  # noqa: S608
                              f" WHERE s.{key} = main.{table}.{key}")

    def aligned_pairs_with_H(self) -> list[AlignedPair]:
        """The pairs still ``aligned``, by pair id."""
        rows = self.conn.execute(
            "SELECT p.pair_id, p.query_image_id, p.map_image_id, a.H FROM cd_pairs p JOIN cd_alignments a"
            " USING (pair_id) WHERE p.status = 'aligned' ORDER BY p.pair_id").fetchall()
        return [AlignedPair(r[0], r[1], r[2], np.frombuffer(r[3], dtype=np.float64).reshape(3, 3)) for r in rows]

    def write_detections(self, results) -> None:
        """Record ``(pair_id, map SideResult, query SideResult)`` of aligned pairs (both masks
        as PNG, the map keypoints' votes with whether the map-side mask covers them, the status
        ``detected``) and ``(pair_id, ProbeResult, None)`` of rejected pairs (the votes and a
        cd_probes row; the status stays ``rejected``)."""
        for pair_id, map_side, query_side in results:
            if query_side is not None:
                for side, r in (("map", map_side), ("query", query_side)):
                    self.conn.execute("INSERT OR REPLACE INTO cd_pair_masks (pair_id, side, mask, changed_fraction)"
                                      " VALUES (?, ?, ?, ?)", (int(pair_id), side, _encode(r.mask), r.changed_fraction))
            else:
                self.conn.execute("INSERT OR REPLACE INTO cd_probes (pair_id, num_candidates, num_matched, offset_x,"
                                  " offset_y) VALUES (?, ?, ?, ?, ?)", (int(pair_id), map_side.num_candidates,
                                                                        map_side.num_matched, *map_side.offset_px))
            self.conn.execute("DELETE FROM cd_feature_votes WHERE pair_id = ?", (int(pair_id),))
            # One statement per pair, its rows as a JSON array that SQLite unpacks: half the time
            # of binding ~3,000 rows one by one (the driver writes while the workers detect).
            votes = json.dumps(list(zip(STATE_NAMES[map_side.states].tolist(), REASON_NAMES[map_side.reasons].tolist(),
                                        map_side.in_mask.astype(int).tolist())))
            self.conn.execute(
                "INSERT INTO cd_feature_votes (pair_id, point2D_idx, state, reason, in_mask) SELECT ?, key,"
                " json_extract(value, '$[0]'), json_extract(value, '$[1]'), json_extract(value, '$[2]')"
                " FROM json_each(?)", (int(pair_id), votes))
            if query_side is not None:
                self.conn.execute("UPDATE cd_pairs SET status = 'detected' WHERE pair_id = ?", (int(pair_id),))

    def rejected_pairs_to_probe(self, max_distance_m: float, max_angle_rad: float) -> list[RejectedPair]:
        """The rejected pairs without probe results whose cameras are within the distance and
        the axis angle, by pair id."""
        return [RejectedPair(*r) for r in self.conn.execute(
            "SELECT pair_id, query_image_id, map_image_id FROM cd_pairs WHERE status = 'rejected'"
            " AND distance_m <= ? AND angle_rad <= ?"
            " AND pair_id NOT IN (SELECT pair_id FROM cd_probes) ORDER BY pair_id",
            (float(max_distance_m), float(max_angle_rad)))]

    def judged_votes(self) -> dict[str, np.ndarray]:
        """Every changed or unchanged vote, as arrays of one length V: pair_id, map_image_id,
        point2D_idx, changed (bool), in_mask (bool), probe (bool: of a rejected pair) and batch
        (the query's batch's index in ``batches()``), ordered by map image."""
        batch_index = {b: i for i, b in enumerate(self.batches())}
        rows = self.conn.execute(
            "SELECT v.pair_id, p.map_image_id, v.point2D_idx, v.state = 'changed', coalesce(v.in_mask, 0),"
            " p.status = 'rejected', q.batch"
            " FROM cd_feature_votes v JOIN cd_pairs p USING (pair_id)"
            " JOIN cd_queries q ON q.image_id = p.query_image_id"
            " WHERE v.state != 'ignored' ORDER BY p.map_image_id, v.pair_id, v.point2D_idx").fetchall()
        columns = list(zip(*rows)) if rows else [()] * 7
        return {"pair_id": np.asarray(columns[0], np.int64), "map_image_id": np.asarray(columns[1], np.int64),
                "point2D_idx": np.asarray(columns[2], np.int64), "changed": np.asarray(columns[3], bool),
                "in_mask": np.asarray(columns[4], bool), "probe": np.asarray(columns[5], bool),
                "batch": np.asarray([batch_index[b] for b in columns[6]], np.int64)}

    def pair_masks(self, side: str) -> list[PairMask]:
        """One side's masks of every detected pair, by pair id."""
        rows = self.conn.execute(
            "SELECT p.pair_id, p.query_image_id, p.map_image_id, a.H, m.mask FROM cd_pair_masks m"
            " JOIN cd_pairs p USING (pair_id) JOIN cd_alignments a USING (pair_id)"
            " WHERE m.side = ? ORDER BY p.pair_id", (side,)).fetchall()
        return [PairMask(r[0], r[1], r[2], np.frombuffer(r[3], dtype=np.float64).reshape(3, 3), _decode(r[4]))
                for r in rows]

    def pair_mask(self, pair_id: int, side: str) -> np.ndarray | None:
        """(h, w) uint8 0/255 mask of one side of a detected pair, or None."""
        row = self.conn.execute("SELECT mask FROM cd_pair_masks WHERE pair_id = ? AND side = ?",
                                (int(pair_id), side)).fetchone()
        return None if row is None else _decode(row[0])

    def feature_votes(self, pair_id: int) -> list[tuple]:
        """(point2D_idx, state, reason) of the map image's keypoints in one detected pair."""
        return self.conn.execute("SELECT point2D_idx, state, reason FROM cd_feature_votes WHERE pair_id = ?"
                                 " ORDER BY point2D_idx", (int(pair_id),)).fetchall()

    def count_invalidation(self) -> None:
        """cd_meta.invalidations counts how often results were cleared (stage.invalidate)."""
        self.conn.execute("INSERT INTO cd_meta (key, value) VALUES ('invalidations', '1') "
                          "ON CONFLICT(key) DO UPDATE SET value = CAST(value AS INTEGER) + 1")

    def detected_image_ids(self) -> set[int]:
        """The query and map images of the detected pairs."""
        rows = self.conn.execute("SELECT query_image_id, map_image_id FROM cd_pairs WHERE status = 'detected'")
        return {int(i) for row in rows for i in row}

    def detected_pair_counts(self) -> dict[int, int]:
        """map_image_id -> number of its pairs with a map-side mask."""
        return dict(self.conn.execute(
            "SELECT p.map_image_id, count(*) FROM cd_pair_masks m JOIN cd_pairs p USING (pair_id)"
            " WHERE m.side = 'map' GROUP BY p.map_image_id"))

    def map_side_masks(self, map_image_id: int) -> list[tuple]:
        """(pair_id, query_image_id, H (3, 3) map_from_query, mask (h, w) uint8) of the map
        image's detected pairs, by pair id."""
        rows = self.conn.execute(
            "SELECT p.pair_id, p.query_image_id, a.H, m.mask FROM cd_pair_masks m JOIN cd_pairs p USING (pair_id)"
            " JOIN cd_alignments a USING (pair_id) WHERE m.side = 'map' AND p.map_image_id = ? ORDER BY p.pair_id",
            (int(map_image_id),)).fetchall()
        return [(r[0], r[1], np.frombuffer(r[2], dtype=np.float64).reshape(3, 3), _decode(r[3])) for r in rows]

    def master_mask_pair_counts(self) -> dict[int, int]:
        """map_image_id -> number of pairs its master mask was made of."""
        return dict(self.conn.execute("SELECT map_image_id, num_pairs FROM cd_master_masks"))

    def write_master_masks(self, results, threshold: float) -> None:
        """Record aggregate.MasterMask results: the masks, and the image's direct observation
        changes in place of any it had (an image with a master mask gets no indirect ones)."""
        for r in results:
            mean_query = _encode(r.mean_query, ".jpg") if r.mean_query is not None else None
            self.conn.execute(
                "INSERT OR REPLACE INTO cd_master_masks (map_image_id, num_pairs, mean_mask, binary_mask,"
                " mean_query, threshold, support_mask) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (int(r.map_image_id), int(r.num_pairs), _encode(np.round(r.mean * 255).astype(np.uint8)),
                 _encode(np.where(r.binary, 255, 0).astype(np.uint8)), mean_query, float(threshold),
                 _encode(np.where(r.support, 255, 0).astype(np.uint8))))
            self.conn.execute("DELETE FROM cd_observation_changes WHERE image_id = ?", (int(r.map_image_id),))
            self.conn.executemany(
                "INSERT INTO cd_observation_changes (image_id, point2D_idx, point3D_id, source, evidence,"
                " master_image_id) VALUES (?, ?, ?, 'direct', ?, ?)",
                ((int(r.map_image_id), int(i), int(p), float(e), int(r.map_image_id))
                 for i, p, e in zip(r.point2D_idx, r.point3D_ids, r.evidence)))

    def master_masks(self, with_mean_query: bool = False) -> list[dict]:
        """Every master mask, by map image id: map_image_id, num_pairs, threshold, mean (h, w)
        uint8 0-255, binary and support (h, w) uint8 0/255 and, when asked for, mean_query
        (h, w, 3) BGR."""
        out = []
        for image_id, num_pairs, mean, binary, mean_query, threshold, support in self.conn.execute(
                "SELECT map_image_id, num_pairs, mean_mask, binary_mask, mean_query, threshold, support_mask"
                " FROM cd_master_masks ORDER BY map_image_id"):
            out.append({"map_image_id": image_id, "num_pairs": num_pairs, "threshold": threshold,
                        "mean": _decode(mean), "binary": _decode(binary), "support": _decode(support),
                        "mean_query": _decode(mean_query, cv2.IMREAD_COLOR)
                        if with_mean_query and mean_query is not None else None})
        return out

    # --- global descriptors -------------------------------------------------------------------

    def global_descriptor_backends(self) -> list[str]:
        return [r[0] for r in self.conn.execute("SELECT DISTINCT backend FROM cd_global_descriptors ORDER BY backend")]

    def global_descriptor_ids(self, backend: str) -> set[int]:
        return {r[0] for r in self.conn.execute("SELECT image_id FROM cd_global_descriptors WHERE backend = ?",
                                                (backend,))}

    def global_descriptors(self, backend: str) -> dict[int, np.ndarray]:
        """image_id -> (dim,) float32 descriptor of one backend."""
        return {r[0]: np.frombuffer(r[1], np.float32) for r in self.conn.execute(
            "SELECT image_id, descriptor FROM cd_global_descriptors WHERE backend = ?", (backend,))}

    def write_global_descriptors(self, backend: str, results) -> None:
        """Record (image_id, (dim,) float32 descriptor) pairs."""
        self.conn.executemany(
            "INSERT OR REPLACE INTO cd_global_descriptors (image_id, backend, dim, descriptor) VALUES (?, ?, ?, ?)",
            ((int(i), backend, int(d.shape[0]), np.ascontiguousarray(d, np.float32).tobytes()) for i, d in results))

    def retrieval_model(self, backend: str) -> bytes | None:
        row = self.conn.execute("SELECT model FROM cd_retrieval_models WHERE backend = ?", (backend,)).fetchone()
        return None if row is None else row[0]

    def write_retrieval_model(self, backend: str, model: bytes, num_images: int, created_at: str) -> None:
        self.conn.execute("INSERT OR REPLACE INTO cd_retrieval_models (backend, model, num_images, created_at)"
                          " VALUES (?, ?, ?, ?)", (backend, model, int(num_images), created_at))

    # --- observation and point changes -----------------------------------------------------------

    def observation_changes(self, source: str) -> list[ObservationChange]:
        """The observations one source marked changed, by image and keypoint."""
        return [ObservationChange(*r) for r in self.conn.execute(
            "SELECT image_id, point2D_idx, point3D_id FROM cd_observation_changes WHERE source = ?"
            " ORDER BY image_id, point2D_idx", (source,))]

    def observation_change_counts(self) -> dict[int, tuple[int, int]]:
        """image_id -> (direct, indirect) observations marked changed."""
        out = {}
        for image_id, source, n in self.conn.execute(
                "SELECT image_id, source, count(*) FROM cd_observation_changes GROUP BY image_id, source"):
            d, i = out.get(image_id, (0, 0))
            out[image_id] = (n, i) if source == "direct" else (d, n)
        return out

    def evidence_inputs_summary(self) -> list[tuple]:
        """Rows that change whenever evidence's inputs do: the judged votes per pair, the
        batches, the observation marks per image and source, and the count of invalidations."""
        rows = self.conn.execute(
            "SELECT 'votes', pair_id, count(*), sum(state = 'changed'), sum(coalesce(in_mask, -1)), sum(point2D_idx)"
            " FROM cd_feature_votes WHERE state != 'ignored' GROUP BY pair_id ORDER BY pair_id").fetchall()
        rows += self.conn.execute("SELECT 'batch', batch, count(*), min(image_id) FROM cd_queries GROUP BY batch"
                                  " ORDER BY batch").fetchall()
        rows += self.conn.execute("SELECT 'marks', image_id, source, count(*) FROM cd_observation_changes"
                                  " GROUP BY image_id, source ORDER BY image_id, source").fetchall()
        rows += self.conn.execute("SELECT key, value FROM cd_meta WHERE key = 'invalidations'").fetchall()
        return rows

    def propagate_inputs_summary(self) -> list[tuple]:
        """Rows that change whenever propagate's inputs do: master masks with their pair
        counts, direct marks per image, descriptors per backend, and the count of
        invalidations (results cleared and made again with the same counts are new inputs)."""
        rows = self.conn.execute("SELECT 'master', map_image_id, num_pairs FROM cd_master_masks"
                                 " ORDER BY map_image_id").fetchall()
        rows += self.conn.execute("SELECT 'direct', image_id, count(*), sum(point3D_id) FROM cd_observation_changes"
                                  " WHERE source = 'direct' GROUP BY image_id ORDER BY image_id").fetchall()
        rows += self.conn.execute("SELECT 'descriptors', backend, count(*) FROM cd_global_descriptors"
                                  " GROUP BY backend ORDER BY backend").fetchall()
        rows += self.conn.execute("SELECT key, value FROM cd_meta WHERE key = 'invalidations'").fetchall()
        return rows

    def write_propagation(self, marks) -> None:
        """Replace the indirect observation changes with ``marks`` (image_id, point2D_idx,
        point3D_id, distance, master_image_id)."""
        self.clear_result_sets(("indirect_marks",))
        self.conn.executemany(
            "INSERT INTO cd_observation_changes (image_id, point2D_idx, point3D_id, source, evidence, master_image_id)"
            " VALUES (?, ?, ?, 'indirect', ?, ?)", marks)

    def marked_points(self) -> dict[int, str]:
        """point3D_id -> the source of its observations marked by master masks: direct when any
        is direct, else indirect."""
        return dict(self.conn.execute("SELECT point3D_id, min(source) FROM cd_observation_changes GROUP BY point3D_id"))

    def write_point_states(self, states, evidence) -> None:
        """Replace the point states with ``states`` (PointChange rows) and the per-batch
        contributions with ``evidence`` (point3D_id, batch, log_odds, votes_changed, votes_unchanged)."""
        self.clear_result_sets(("point_changes", "point_evidence"))
        self.conn.executemany(
            "INSERT INTO cd_point_changes (point3D_id, changed, source, votes_changed, votes_total, state, log_odds,"
            " confidence) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", states)
        self.conn.executemany("INSERT INTO cd_point_evidence (point3D_id, batch, log_odds, votes_changed, "
                              "votes_unchanged) VALUES (?, ?, ?, ?, ?)", evidence)

    def point_changes(self, changed_only: bool = False) -> list[PointChange]:
        """Every point with evidence (or only those changed), by point id."""
        where = " WHERE changed = 1" if changed_only else ""
        return [PointChange(*r) for r in self.conn.execute(
            "SELECT point3D_id, changed, source, votes_changed, votes_total, coalesce(state, CASE changed WHEN 1 THEN"
            " 'changed' ELSE 'unknown' END), log_odds, confidence FROM cd_point_changes" + where +
            " ORDER BY point3D_id")]

    def point_evidence(self) -> list[tuple]:
        """(point3D_id, batch, log_odds, votes_changed, votes_unchanged) of every point and batch."""
        return self.conn.execute("SELECT point3D_id, batch, log_odds, votes_changed, votes_unchanged"
                                 " FROM cd_point_evidence ORDER BY point3D_id, batch").fetchall()

    def query_image_dirs(self) -> dict[int, str]:
        return dict(self.conn.execute("SELECT image_id, image_dir FROM cd_queries"))

    def write_alignments(self, results) -> None:
        """Record ``(pair_id, PairAlignment)`` outcomes: the pair's status and reason, and for
        aligned pairs their cd_alignments row."""
        for pair_id, r in results:
            self.conn.execute("UPDATE cd_pairs SET status = ?, reason = ? WHERE pair_id = ?",
                              (r.status, r.reason, int(pair_id)))
            if r.status != "aligned":
                continue
            self.conn.execute(
                "INSERT OR REPLACE INTO cd_alignments (pair_id, model, H, num_matches, num_inliers, sigma_x,"
                " sigma_y, rmse_px, num_epipolar, num_inliers_initial, inliers_5dof, inliers_8dof)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (int(pair_id), r.model, np.ascontiguousarray(r.H, dtype=np.float64).tobytes(), r.num_matches,
                 r.num_inliers, r.sigma_x, r.sigma_y, r.rmse_px, r.num_epipolar, r.num_inliers_initial,
                 r.inliers_5dof, r.inliers_8dof))

    def alignments(self) -> list[dict]:
        """Every cd_alignments row joined with its pair, H as a (3, 3) array."""
        cur = self.conn.execute(
            "SELECT a.pair_id, p.query_image_id, p.map_image_id, a.model, a.H, a.num_matches, a.num_inliers,"
            " a.sigma_x, a.sigma_y, a.rmse_px, a.num_epipolar, a.num_inliers_initial, a.inliers_5dof,"
            " a.inliers_8dof FROM cd_alignments a JOIN cd_pairs p USING (pair_id) ORDER BY a.pair_id")
        names = [d[0] for d in cur.description]
        out = []
        for row in cur:
            item = dict(zip(names, row))
            item["H"] = np.frombuffer(item["H"], dtype=np.float64).reshape(3, 3)
            out.append(item)
        return out

    def last_run(self, stage: str) -> tuple[dict, str] | None:
        """(options, status) of the latest run of a stage, or None."""
        row = self.conn.execute("SELECT options, status FROM cd_runs WHERE stage = ? ORDER BY run_id DESC LIMIT 1",
                                (stage,)).fetchone()
        return None if row is None else (json.loads(row[0]), row[1])

    def last_finished_run_options(self, stage: str, default=None) -> dict | None:
        row = self.conn.execute("SELECT options FROM cd_runs WHERE stage = ? AND status = 'finished'"
                                " ORDER BY run_id DESC LIMIT 1", (stage,)).fetchone()
        return default if row is None else json.loads(row[0])

    def runs(self) -> list[dict]:
        cur = self.conn.execute("SELECT run_id, stage, options, started_at, finished_at, status, counts"
                                " FROM cd_runs ORDER BY run_id")
        return [{"run_id": r[0], "stage": r[1], "options": json.loads(r[2]), "started_at": r[3],
                 "finished_at": r[4], "status": r[5], "counts": json.loads(r[6]) if r[6] else None} for r in cur]

    def start_run(self, stage: str, options: dict, started_at: str) -> int:
        return self.conn.execute(
            "INSERT INTO cd_runs (stage, options, started_at, status) VALUES (?, ?, ?, 'running')",
            (stage, json.dumps(options, sort_keys=True), started_at)).lastrowid

    def delete_run(self, run_id: int) -> None:
        self.conn.execute("DELETE FROM cd_runs WHERE run_id = ?", (run_id,))

    def fail_cut_off_runs(self, ended_at: str) -> int:
        """Record the runs still ``running`` as failed, ``{"interrupted": true}``: called by the
        holder of the workspace lock, so their processes were killed or their machine stopped."""
        return self.conn.execute("UPDATE cd_runs SET finished_at = ?, status = 'failed', counts = ?"
                                 " WHERE status = 'running'",
                                 (ended_at, json.dumps({"interrupted": True}))).rowcount

    def finish_run(self, run_id: int, finished_at: str, counts: dict, status: str = "finished"):
        self.conn.execute("UPDATE cd_runs SET finished_at = ?, status = ?, counts = ? WHERE run_id = ?",
                          (finished_at, status, json.dumps(counts, sort_keys=True), run_id))

    # --- map releases (releases.py) ------------------------------------------------------------

    def releases(self) -> list[Release]:
        """Every version, oldest first."""
        return [Release(r[0], r[1], r[2], r[3], json.loads(r[4]), json.loads(r[5])) for r in self.conn.execute(
            "SELECT version, parent, created_at, status, manifest, changelog FROM cd_releases ORDER BY version")]

    def current_release(self) -> int:
        """The version a VPS should serve: the last released one not withdrawn, or the one a
        rollback made current (cd_meta current_release); 0 (the workspace's model) before any."""
        value = self.meta().get("current_release")
        return int(value) if value is not None else 0

    def add_release(self, release: Release, changes) -> None:
        """A new version and its model_records.Change rows; it becomes the current one."""
        self.conn.execute("INSERT INTO cd_releases (version, parent, created_at, status, manifest, changelog)"
                          " VALUES (?, ?, ?, ?, ?, ?)",
                          (release.version, release.parent, release.created_at, release.status,
                           json.dumps(release.manifest, sort_keys=True), json.dumps(release.changelog, sort_keys=True)))
        self.conn.executemany("INSERT INTO cd_release_changes (version, file, key, kind, payload)"
                              " VALUES (?, ?, ?, ?, ?)",
                              ((release.version, c.file, c.key, c.kind,
                                None if c.payload is None else zlib.compress(c.payload.encode(), 6)) for c in changes))
        self.set_meta("current_release", str(release.version))

    def release_changes(self, version: int) -> list[tuple[str, int, str, str | None]]:
        """(file, key, kind, payload) of one version against its parent."""
        rows = self.conn.execute("SELECT file, key, kind, payload FROM cd_release_changes WHERE version = ?"
                                 " ORDER BY file, key", (version,)).fetchall()
        return [(f, k, kind, None if p is None else zlib.decompress(p).decode()) for f, k, kind, p in rows]

    def release_change_bytes(self) -> dict[int, int]:
        """{version: bytes its change rows hold (compressed payloads, and 16 for a row's keys)}."""
        return dict(self.conn.execute("SELECT version, sum(coalesce(length(payload), 0) + 16) FROM cd_release_changes"
                                      " GROUP BY version"))

    def roll_back_to(self, version: int) -> list[int]:
        """Make ``version`` current; the versions released after it are withdrawn (kept).
        Returns the versions withdrawn."""
        later = [r[0] for r in self.conn.execute("SELECT version FROM cd_releases WHERE version > ?"
                                                 " AND status = 'released' ORDER BY version", (version,))]
        self.conn.execute("UPDATE cd_releases SET status = 'withdrawn' WHERE version > ?", (version,))
        self.set_meta("current_release", str(version))
        return later

    def table_counts(self) -> dict[str, int]:
        present = self.tables()
        return {t: int(self.conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0])  # noqa: S608
                for t in CD_TABLES if t in present}


def _encode(image: np.ndarray, ext: str = ".png") -> bytes:
    ok, data = cv2.imencode(ext, image)
    if not ok:
        raise RuntimeError(f"could not encode an image as {ext}")
    return data.tobytes()


def _decode(blob: bytes, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(blob, np.uint8), flags)


def _execute_script(conn: sqlite3.Connection, script: str):
    """Run a multi-statement script inside the current transaction (executescript would
    commit it)."""
    for statement in _split_statements(script):
        conn.execute(statement)


def _split_statements(script: str) -> list[str]:
    lines = [line for line in script.splitlines() if not line.strip().startswith("--")]
    out, buf = [], []
    for line in lines:
        buf.append(line)
        if sqlite3.complete_statement("\n".join(buf)):
            out.append("\n".join(buf).strip())
            buf = []
    if "".join(buf).strip():
        raise ValueError("unterminated SQL statement in script")
    return out
