"""Test helpers: fingerprints of what colmap_cd must never modify."""

import hashlib
import sqlite3
from pathlib import Path

COLMAP_TABLES = ("cameras", "images", "keypoints", "descriptors", "matches", "two_view_geometries",
                 "rigs", "rig_sensors", "frames", "frame_data", "pose_priors")


def sparse_checksums(sparse: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(Path(sparse).iterdir())}


def colmap_rows(db_path: Path) -> dict[str, dict]:
    """Every row of COLMAP's tables, keyed by its first column (a hash of the row)."""
    conn = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    try:
        out = {}
        for table in COLMAP_TABLES:
            rows = {}
            for row in conn.execute(f"SELECT * FROM {table}"):
                rows[(row[0], hashlib.sha256(repr(row[1:]).encode()).hexdigest())] = True
            out[table] = rows
        return out
    finally:
        conn.close()


def assert_only_appended(before: dict, after: dict):
    """Every row present before is still there, unchanged."""
    for table, rows in before.items():
        missing = set(rows) - set(after[table])
        assert not missing, f"{table}: {len(missing)} rows changed or removed"


def cd_rows(db_path: Path) -> dict[str, list]:
    conn = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    try:
        tables = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table' AND name LIKE 'cd_%'")]
        return {t: sorted(map(repr, conn.execute(f"SELECT * FROM {t}"))) for t in tables}
    finally:
        conn.close()
