"""Staging: a run that replaces a stage's results computes them in a database of its own
(``WS/database.db.<stage>-staging``) and swaps them in when it commits (stages/stage.py).

A staging database holds copies of the tables the run replaces, without the rows it replaces,
and ``cd_staging``, a header saying what run it belongs to; ``open_staged`` opens it with the
workspace's database attached behind it, so reads of other tables go to the workspace.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
from pathlib import Path

from colmap_cd.db.store import RESETS, RESULT_SETS, Store, storage_faults


def create_staging(store: Store, path: Path, tables: dict[str, list], resets: list[str], header: dict) -> None:
    """Create the staging database ``path`` for a run that replaces results: a copy of
    ``tables`` ({table: conditions of the rows it replaces, None for the whole table}) without
    the rows it replaces, ``resets`` applied, and ``header`` (what the run is) in
    cd_staging. Written to a temporary name and renamed: a file at ``path`` is whole."""
    path = Path(path)
    partial_path = path.with_name(path.name + ".part")
    partial_path.unlink(missing_ok=True)
    with storage_faults(store.path):
        conn = sqlite3.connect(partial_path, isolation_level=None)
        try:
            conn.execute("ATTACH DATABASE ? AS ws", (str(store.path),))
            conn.execute("BEGIN")
            conn.execute("CREATE TABLE cd_staging (key TEXT PRIMARY KEY NOT NULL, value TEXT NOT NULL)")
            conn.executemany("INSERT INTO cd_staging VALUES (?, ?)",
                             [(k, json.dumps(v, sort_keys=True)) for k, v in header.items()])
            for table, replaced in tables.items():
                for (sql,) in store.conn.execute("SELECT sql FROM sqlite_master WHERE tbl_name = ? AND sql IS NOT NULL"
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


def open_staged(path: Path, database: Path) -> "Store":
    """A store whose own tables are the staging database's, the workspace's database
    attached behind them: reads of tables the staging database lacks go to the workspace."""
    store = Store(path)
    store.conn.execute("ATTACH DATABASE ? AS ws", (str(database),))
    return store


def set_staging_value(store: Store, key: str, value) -> None:
    """In a staged store: update one header value."""
    with store.transaction():
        store.conn.execute("UPDATE cd_staging SET value = ? WHERE key = ?", (json.dumps(value, sort_keys=True), key))


@contextlib.contextmanager
def staging_attached(store: Store, path: Path):
    """The staging database attached as ``staged`` for the block (SQLite attaches and
    detaches only outside a transaction)."""
    store.conn.execute("ATTACH DATABASE ? AS staged", (str(path),))
    try:
        yield
    finally:
        store.conn.execute("DETACH DATABASE staged")


def adopt_staging(store: Store, result_sets, resets) -> None:
    """Copy a staged run's results from the attached staging database (``staging_attached``)
    into this one, inside the caller's transaction and after the replaced rows were
    cleared: the rows of ``result_sets``, and the columns ``resets`` update, by key."""
    for name in result_sets:
        table, where = RESULT_SETS[name]
        store.conn.execute(f"INSERT INTO main.{table} SELECT * FROM staged.{table}"  # noqa: S608
                          + (f" WHERE {where}" if where else ""))
    for name in resets:
        table, key, columns, _, _ = RESETS[name]
        assign = ", ".join(f"{c} = s.{c}" for c in columns)
        store.conn.execute(f"UPDATE main.{table} SET {assign} FROM staged.{table} AS s"  # noqa: S608
                          f" WHERE s.{key} = main.{table}.{key}")
