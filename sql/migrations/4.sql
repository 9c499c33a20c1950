-- cd_ schema version 3 -> 4: map releases, each a delta from its parent version (version 0 is
-- the workspace's own model), so that any version can be rebuilt and two compared.
CREATE TABLE IF NOT EXISTS cd_releases (
    version      INTEGER PRIMARY KEY NOT NULL,
    parent       INTEGER NOT NULL,
    created_at   TEXT    NOT NULL,
    status       TEXT    NOT NULL CHECK (status IN ('released', 'withdrawn')),
    manifest     TEXT    NOT NULL,
    changelog    TEXT    NOT NULL
);
CREATE TABLE IF NOT EXISTS cd_release_changes (
    version  INTEGER NOT NULL REFERENCES cd_releases(version),
    file     TEXT    NOT NULL,
    key      INTEGER NOT NULL,
    kind     TEXT    NOT NULL CHECK (kind IN ('remove', 'set', 'point_ids')),
    payload  BLOB,
    PRIMARY KEY (version, file, key)
);
