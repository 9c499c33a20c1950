"""The cd_ schema: created from ``sql/schema.sql`` and migrated by the scripts in
``sql/migrations/`` (``N.sql`` upgrades schema version N-1 to N); the version is in cd_meta."""

from __future__ import annotations

import importlib.resources
import sqlite3

from colmap_cd import __version__
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError

SQL_DIR = importlib.resources.files("colmap_cd.sql")  # sql/ of the repository (pyproject.toml)
SCHEMA_VERSION = 7


def create_or_migrate_schema(store: Store, meta: dict[str, str]) -> str:
    """Create the cd_ tables, or migrate older ones. Returns 'created', 'migrated' or
    'current'. A newer schema than this toolkit knows is refused."""
    found = store.schema_version()
    if found is not None and found > SCHEMA_VERSION:
        raise InputError(f"cd_ schema version {found} is newer than this "
                         f"colmap_cd ({__version__}) supports ({SCHEMA_VERSION}); upgrade colmap_cd", path=store.path)
    if found == SCHEMA_VERSION:
        return "current"
    with store.transaction():
        if found is None:
            _execute_script(store.conn, (SQL_DIR / "schema.sql").read_text())
            for key, value in meta.items():
                store.set_meta(key, value)
        else:
            for version in range(found + 1, SCHEMA_VERSION + 1):
                script = SQL_DIR / "migrations" / f"{version}.sql"
                if not script.is_file():
                    raise InputError(f"no migration from cd_ schema version "
                                     f"{version - 1} to {version} ({script} is missing)", path=store.path)
                _execute_script(store.conn, script.read_text())
        store.set_meta("schema_version", str(SCHEMA_VERSION))
        store.set_meta("toolkit_version", __version__)
    return "created" if found is None else "migrated"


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
