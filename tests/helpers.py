"""Test helpers: fingerprints of what colmap_cd must never modify, and query batches."""

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pycolmap

from colmap_cd.db.store import Store

COLMAP_TABLES = ("cameras", "images", "keypoints", "descriptors", "matches", "two_view_geometries",
                 "rigs", "rig_sensors", "frames", "frame_data", "pose_priors")


def sparse_checksums(sparse: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(Path(sparse).iterdir())}


def colmap_rows(db_path: Path) -> dict[str, dict]:
    """Every row of COLMAP's tables, keyed by its first column (a hash of the row)."""
    with Store(db_path, readonly=True) as store:
        return {table: {(row[0], hashlib.sha256(repr(row[1:]).encode()).hexdigest()): True
                        for row in store.table_rows(table)} for table in COLMAP_TABLES}


def assert_only_appended(before: dict, after: dict):
    """Every row present before is still there, unchanged."""
    for table, rows in before.items():
        missing = set(rows) - set(after[table])
        assert not missing, f"{table}: {len(missing)} rows changed or removed"


def cd_rows(db_path: Path) -> dict[str, list]:
    """Every row of every cd_ table (as reprs): {table: rows}."""
    with Store(db_path, readonly=True) as store:
        return {t: [repr(r) for r in store.table_rows(t)] for t in sorted(store.tables()) if t.startswith("cd_")}


def table_rows(db_path: Path, tables) -> dict[str, list]:
    """{table: its rows, sorted, as reprs} of each table named, for comparing two databases."""
    with Store(db_path, readonly=True) as store:
        return {t: [repr(r) for r in store.table_rows(t)] for t in tables}


def query_batch_near(street: Path, map_names, out: Path, max_distance_m: float = 0.8, limit: int = 12) -> Path:
    """A batch folder ``out`` (images/, poses.txt, intrinsics.txt) of the first ``limit`` street
    queries whose VPS camera centre lies within max_distance_m of one of the map images named."""
    truth = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    centres = np.array([im.projection_center() for im in truth.images.values() if im.name in set(map_names)])
    near = []
    for line in (street / "queries" / "poses.txt").read_text().splitlines():
        name, *values = line.split()
        q = np.array(values[:4], float)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), np.array(values[4:], float))
        if np.linalg.norm(centres - pose.inverse().translation, axis=1).min() < max_distance_m:
            near.append(line)
    near = near[:limit]
    names = {line.split()[0] for line in near}
    (out / "images").mkdir(parents=True)
    for name in names:
        shutil.copy(street / "queries" / "images" / name, out / "images" / name)
    (out / "poses.txt").write_text("\n".join(near) + "\n")
    (out / "intrinsics.txt").write_text("\n".join(
        line for line in (street / "queries" / "intrinsics.txt").read_text().splitlines()
        if line.split()[0] in names) + "\n")
    return out


def interrupted_after(function, calls: int):
    """``function`` that raises KeyboardInterrupt (Ctrl-C) on its call number ``calls`` + 1."""
    made = {"n": 0}

    def interrupted(*args, **kwargs):
        made["n"] += 1
        if made["n"] > calls:
            raise KeyboardInterrupt
        return function(*args, **kwargs)
    return interrupted


def keep_first_pairs(ws, n: int = 16, redo: str = "align"):
    """Keep the first n pairs of a workspace, their results from ``redo`` on cleared (``align``:
    sent back to ``selected``; ``detect``: aligned pairs back to ``aligned``)."""
    from colmap_cd.db.store import Store
    from colmap_cd.stages.stage import invalidate
    with Store(ws.database) as s, s.transaction():
        for table in ("cd_feature_votes", "cd_pair_masks", "cd_alignments", "cd_pairs"):
            s.conn.execute(f"DELETE FROM {table} WHERE pair_id NOT IN "
                           f"(SELECT pair_id FROM cd_pairs ORDER BY pair_id LIMIT {n})")
        invalidate(s, redo)


QUARTER = slice(None, None, 4)  # every fourth query of the street: 47 of 186, along the whole street
