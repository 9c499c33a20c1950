"""The workspace database's connection and what every stage shares: transactions, COLMAP's
tables (images, cameras, features), the queries and pairs as they are read, cd_meta, the run log
(cd_runs) and the result sets a stage's results are cleared by.

Each cd_ table has one writer, the module of the stage that owns it, which holds that table's SQL
(docs/tables.md names them; tests/test_layers.py checks it): queries add appends COLMAP's rows
and cd_queries, pairs writes cd_pairs, align cd_alignments and so on. COLMAP's own rows are never
modified. Work that must land whole runs inside ``with store.transaction():``.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import hashlib
import json
import os
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pycolmap

from colmap_cd.errors import InputError, StorageError
from colmap_cd.kernel.poses import quaternions_to_rotations

#: Tables every COLMAP (>= 3.12, pycolmap 4) database has.
COLMAP_TABLES = frozenset({"cameras", "images", "keypoints", "descriptors", "matches",
                           "two_view_geometries", "rigs", "rig_sensors", "frames", "frame_data"})
CD_TABLES = ("cd_meta", "cd_queries", "cd_pairs", "cd_alignments", "cd_pair_masks",
             "cd_feature_votes", "cd_master_masks", "cd_global_descriptors", "cd_retrieval_models",
             "cd_observation_changes", "cd_point_changes", "cd_runs", "cd_probes", "cd_point_evidence",
             "cd_releases", "cd_release_changes", "cd_map_features", "cd_view_points")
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


# SQLite's result codes of a database that cannot take more writes (a full disk or quota, a
# read-only file, an I/O error); Python 3.10's sqlite3 names no codes, only the messages.
STORAGE_CODES = ("SQLITE_FULL", "SQLITE_READONLY", "SQLITE_IOERR")
STORAGE_MESSAGES = ("database or disk is full", "attempt to write a readonly database", "disk I/O error")


@contextlib.contextmanager
def storage_faults(path: Path):
    """SQLite's errors of a database that cannot take more writes raised as StorageError
    naming ``path`` (the workspace's database); any other error as it is."""
    try:
        yield
    except sqlite3.OperationalError as e:
        name = getattr(e, "sqlite_errorname", "") or ""
        if name.startswith(STORAGE_CODES) or (not name and any(m in str(e) for m in STORAGE_MESSAGES)):
            raise StorageError(str(e), path=path) from e
        raise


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




class Store:
    """A connection to a workspace's database.db."""

    def __init__(self, path: Path, readonly: bool = False):
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("no such database", path=self.path)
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
            raise InputError(f"not an SQLite database ({e})", path=self.path) from None
        self._in_transaction = False
        self._sift_view = None  # has_sift_view(), read once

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
        with storage_faults(self.path):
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

    def table_rows(self, table: str) -> list[tuple]:
        """Every row of a table, sorted: what two workspaces are compared on."""
        return sorted(self.conn.execute(f"SELECT * FROM {table}"), key=repr)  # noqa: S608

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check``: "ok", or what is wrong."""
        return "\n".join(r[0] for r in self.conn.execute("PRAGMA integrity_check"))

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

    def descriptor_shapes(self) -> dict[int, tuple[int, int]]:
        """image_id -> (rows, cols) of its row in COLMAP's descriptors table."""
        return {i: (r, c) for i, r, c in self.conn.execute("SELECT image_id, rows, cols FROM descriptors")}

    def _feature_blob(self, table: str, image_id: int, dtype, empty_cols: int) -> np.ndarray:
        row = self.conn.execute(f"SELECT rows, cols, data FROM {table} WHERE image_id = ?", (image_id,)).fetchone()
        if row is None:
            return np.zeros((0, empty_cols), dtype)
        rows, cols, data = row
        return np.frombuffer(data, dtype=dtype).reshape(rows, cols)

    def has_sift_view(self) -> bool:
        """Whether the map's features are a finished SIFT view (cd_map_features and cd_meta's
        ``sift_view``, sift_view.py) rather than the database's own keypoints and descriptors."""
        if self._sift_view is None:
            self._sift_view = self._readable("cd_meta") and self.conn.execute(
                "SELECT 1 FROM cd_meta WHERE key = 'sift_view'").fetchone() is not None
        return self._sift_view

    def _readable(self, table: str) -> bool:
        """Whether ``table`` can be read: in this database or one attached behind it (a
        staging database reads the workspace's tables so)."""
        try:
            self.conn.execute(f"SELECT 1 FROM {table} LIMIT 0")  # noqa: S608
        except sqlite3.OperationalError:
            return False
        return True

    def forget_sift_view(self) -> None:
        """Read has_sift_view() again (after the view was written)."""
        self._sift_view = None

    def _view_blob(self, column: str, image_id: int, dtype, cols: int, complete: bool = True) -> np.ndarray | None:
        if not (self.has_sift_view() if complete else self._readable("cd_map_features")):
            return None
        row = self.conn.execute(f"SELECT rows, {column} FROM cd_map_features WHERE image_id = ?",  # noqa: S608
                                (image_id,)).fetchone()
        return None if row is None else np.frombuffer(row[1], dtype=dtype).reshape(row[0], cols)

    def view_keypoints(self, image_id: int) -> np.ndarray | None:
        """(N, 6) float32: the image's SIFT view keypoints written so far (None: none)."""
        return self._view_blob("keypoints", image_id, np.float32, 6, complete=False)

    def view_descriptors(self, image_id: int) -> np.ndarray | None:
        """(N, 128) uint8: the image's SIFT view descriptors written so far (None: none)."""
        return self._view_blob("descriptors", image_id, np.uint8, 128, complete=False)

    def view_points(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """The SIFT view's own points (cd_view_points): [(view_point_id, xyz (3,) float64,
        observations (n, 2) int32 image_id and keypoint row)], by id; empty without them."""
        if not self._readable("cd_view_points"):
            return []
        return [(int(i), np.array([x, y, z], np.float64), np.frombuffer(blob, np.int32).reshape(-1, 2))
                for i, x, y, z, blob in self.conn.execute(
                    "SELECT view_point_id, x, y, z, observations FROM cd_view_points ORDER BY view_point_id")]

    def replace_view_points(self, rows) -> None:
        """Replace cd_view_points with ``rows`` (view_point_id, x, y, z, observations blob)."""
        self.conn.execute("DELETE FROM cd_view_points")
        self.conn.executemany("INSERT INTO cd_view_points (view_point_id, x, y, z, observations) "
                              "VALUES (?, ?, ?, ?, ?)", rows)

    def database_keypoints(self, image_id: int) -> np.ndarray:
        """(N, cols) float32: the image's keypoints in COLMAP's keypoints table, whatever the view."""
        return self._feature_blob("keypoints", image_id, np.float32, 6)

    def keypoints(self, image_id: int) -> np.ndarray:
        """(N, cols) float32 keypoints of an image, COLMAP's layout (x, y, a11, a12, a21, a22):
        for a map image of a SIFT view, the view's (cd_map_features)."""
        view = self._view_blob("keypoints", image_id, np.float32, 6)
        return view if view is not None else self.database_keypoints(image_id)

    def descriptors(self, image_id: int) -> np.ndarray:
        """(N, 128) uint8 SIFT descriptors of an image: for a map image of a SIFT view, the view's."""
        view = self._view_blob("descriptors", image_id, np.uint8, 128)
        return view if view is not None else self._feature_blob("descriptors", image_id, np.uint8, 128)

    def view_point2D_idx(self, complete: bool = True) -> dict[int, np.ndarray]:
        """The SIFT view's map images: image_id -> (N,) int32, the model's point2D each of its
        keypoints stands for (-1 none); empty without a finished view (``complete=False``: the
        rows written so far)."""
        if not (self.has_sift_view() if complete else self._readable("cd_map_features")):
            return {}
        return {i: np.frombuffer(blob, np.int32).reshape(rows) for i, rows, blob in self.conn.execute(
            "SELECT image_id, rows, point2D_idx FROM cd_map_features")}

    def feature_rows(self, image_ids) -> dict[int, tuple]:
        """Raw (keypoints row, descriptors row) of images, for the no-modification checks."""
        out = {}
        for iid in image_ids:
            k = self.conn.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (iid,)).fetchone()
            d = self.conn.execute("SELECT type, rows, cols, data FROM descriptors WHERE image_id = ?",
                                  (iid,)).fetchone()
            out[iid] = (k, d)
        return out

    # --- cd_ tables ------------------------------------------------------------------------

    def schema_version(self) -> int | None:
        """The cd_ schema version, or None when the database has no cd_ tables yet."""
        if "cd_meta" not in self.tables():
            return None
        row = self.conn.execute("SELECT value FROM cd_meta WHERE key = 'schema_version'").fetchone()
        if row is None:
            raise InputError("cd_meta has no schema_version", path=self.path)
        return int(row[0])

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

    def pair_image_ids(self) -> list[tuple[int, int]]:
        """(query_image_id, map_image_id) of every pair, whatever its status."""
        return self.conn.execute("SELECT query_image_id, map_image_id FROM cd_pairs ORDER BY pair_id").fetchall()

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

    def count_invalidation(self) -> None:
        """cd_meta.invalidations counts how often results were cleared (stage.invalidate)."""
        self.conn.execute("INSERT INTO cd_meta (key, value) VALUES ('invalidations', '1') "
                          "ON CONFLICT(key) DO UPDATE SET value = CAST(value AS INTEGER) + 1")

    # --- global descriptors -------------------------------------------------------------------

    # --- observation and point changes -----------------------------------------------------------

    def query_image_dirs(self) -> dict[int, str]:
        return dict(self.conn.execute("SELECT image_id, image_dir FROM cd_queries"))

    def previous_run_id(self, run_id: int) -> int | None:
        """The run recorded just before ``run_id``, of any stage; None for the first."""
        return self.conn.execute("SELECT max(run_id) FROM cd_runs WHERE run_id < ?", (run_id,)).fetchone()[0]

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

    def table_counts(self) -> dict[str, int]:
        present = self.tables()
        return {t: int(self.conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0])  # noqa: S608
                for t in CD_TABLES if t in present}
