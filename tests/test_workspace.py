"""Workspace validation and the cd_ schema: creation, idempotency, migration, refusal."""

import json
import re
import shutil
import sqlite3
from pathlib import Path

import pycolmap
import pytest
from helpers import cd_rows, colmap_rows, sparse_checksums

from colmap_cd.colmap.workspace import Workspace, init_workspace, open_workspace
from colmap_cd.db import schema as schema_module
from colmap_cd.db import store as store_module
from colmap_cd.db.schema import SCHEMA_VERSION
from colmap_cd.db.store import CD_TABLES, Store
from colmap_cd.errors import InputError


def _sql(ws, statement, params=()):
    conn = sqlite3.connect(ws.database)
    with conn:
        conn.execute(statement, params)
    conn.close()


def test_init_creates_every_cd_table_and_records_options(map_copy):
    sparse_before = sparse_checksums(map_copy.sparse)
    rows_before = colmap_rows(map_copy.database)
    summary = init_workspace(map_copy)
    assert summary["schema"] == "created" and summary["map_images"] == 48
    with Store(map_copy.database) as s:
        assert set(CD_TABLES) <= s.tables()
        meta = s.meta()
    assert meta["schema_version"] == str(SCHEMA_VERSION)
    extraction = json.loads(meta["feature_extraction"])
    assert extraction["type"] == "SIFT"
    assert extraction["sift"]["max_num_features"] == pycolmap.FeatureExtractionOptions().sift.max_num_features
    assert sparse_checksums(map_copy.sparse) == sparse_before
    after = colmap_rows(map_copy.database)
    assert after == rows_before  # init appends nothing to COLMAP's tables


def test_init_checks_that_queries_will_be_described_as_the_map_was(map_copy, street, tmp_path, capsys, caplog):
    from colmap_cd.cli import main
    # The street's map was extracted by pycolmap with COLMAP's defaults, as queries will be.
    summary = init_workspace(map_copy)
    agreement = summary["feature_agreement"]
    assert agreement["images"] == 2 and agreement["keypoints"] > 1000
    assert agreement["keypoints_within"] == 1.0 and agreement["descriptors_agree"] == 1.0 and agreement["agree"]
    with Store(map_copy.database) as s:
        assert json.loads(s.meta()["feature_agreement"]) == agreement
    # Declaring other options than the map's (half the octaves' resolution, a higher peak
    # threshold) makes the queries' features differ: init says so, and still initialises.
    other = tmp_path / "other"
    shutil.copytree(street / "map", other)
    options = tmp_path / "options.json"
    options.write_text(json.dumps({"sift": {"octave_resolution": 2, "peak_threshold": 0.02}}))
    capsys.readouterr()
    with caplog.at_level("WARNING"):
        assert main(["init", str(other), "--extraction-options", str(options), "--quiet"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if "re-extracted as queries will be" in x)
    share = float(re.search(r"will be: ([\d.]+) % of their", line).group(1))
    assert share < 90
    # Other options than the map's: few keypoints are found again by matching, and init says
    # what helps (the options the map was extracted with).
    warning = next(r.getMessage() for r in caplog.records if "found again by matching" in r.getMessage())
    assert float(re.search(r"only ([\d.]+) %", warning).group(1)) < 80 and "--extraction-options" in warning


def test_init_twice_is_a_no_op(map_copy):
    init_workspace(map_copy)
    before = cd_rows(map_copy.database)
    summary = init_workspace(map_copy)
    assert summary["schema"] == "current"
    assert cd_rows(map_copy.database) == before


def test_init_refuses_other_extraction_options_on_an_initialised_workspace(map_copy):
    init_workspace(map_copy)
    with pytest.raises(InputError, match="other feature extraction options"):
        init_workspace(map_copy, {"sift": {"max_num_features": 100}})


def test_newer_schema_is_refused(map_copy):
    init_workspace(map_copy)
    _sql(map_copy, "UPDATE cd_meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION + 1),))
    before = cd_rows(map_copy.database)
    with pytest.raises(InputError, match=f"schema version {SCHEMA_VERSION + 1} is newer"):
        init_workspace(map_copy)
    assert cd_rows(map_copy.database) == before


def test_older_schema_is_migrated(map_copy, tmp_path, monkeypatch):
    init_workspace(map_copy)
    sql = tmp_path / "sql"
    shutil.copytree(schema_module.SQL_DIR, sql)
    (sql / "migrations").mkdir(exist_ok=True)
    (sql / "migrations" / f"{SCHEMA_VERSION + 1}.sql").write_text(
        "-- test migration\nALTER TABLE cd_queries ADD COLUMN device TEXT;\n")
    monkeypatch.setattr(schema_module, "SQL_DIR", sql)
    monkeypatch.setattr(schema_module, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    assert init_workspace(map_copy)["schema"] == "migrated"
    with Store(map_copy.database) as s:
        assert s.schema_version() == SCHEMA_VERSION + 1
        columns = [r[1] for r in s.conn.execute("PRAGMA table_info(cd_queries)")]
    assert "device" in columns


def test_version_1_database_migrates_to_the_current_tables(street, workspace, tmp_path):
    """A database initialised by colmap_cd 0.1 (schema version 1, kept in tests/data) migrates
    to exactly the tables and columns a fresh one gets; until then the stages refuse it."""
    v1 = Path(__file__).parent / "data" / "schema_v1.sql"
    old = tmp_path / "old"
    shutil.copytree(street / "map", old)
    old_ws = Workspace.at(old)
    with Store(workspace.database) as s:
        extraction = s.meta()["feature_extraction"]
    with Store(old_ws.database) as s:
        with s.transaction():
            schema_module._execute_script(s.conn, v1.read_text())
            s.set_meta("schema_version", "1")
            s.set_meta("feature_extraction", extraction)
    with pytest.raises(InputError, match="cd_ schema version 1 is older .* run 'colmap-cd init"):
        open_workspace(old_ws)
    assert init_workspace(old_ws)["schema"] == "migrated"

    def columns(ws):
        with Store(ws.database) as s:
            return {t: [r[1:] for r in s.conn.execute(f"PRAGMA table_info({t})")] for t in store_module.CD_TABLES}
    assert columns(old_ws) == columns(workspace)


def test_missing_migration_is_an_error_and_writes_nothing(map_copy, monkeypatch):
    init_workspace(map_copy)
    before = cd_rows(map_copy.database)
    monkeypatch.setattr(schema_module, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    with pytest.raises(InputError, match="no migration from cd_ schema version"):
        init_workspace(map_copy)
    assert cd_rows(map_copy.database) == before


def test_not_a_database(tmp_path, map_copy):
    map_copy.database.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(InputError, match="not an SQLite database"):
        init_workspace(map_copy)


def test_truncated_database_is_one_line_and_left_as_it_was(map_copy, capsys):
    from colmap_cd.cli import main

    data = map_copy.database.read_bytes()
    map_copy.database.write_bytes(data[: len(data) // 2])  # a copy cut off half-way
    before = map_copy.database.read_bytes()
    assert main(["init", str(map_copy.root), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"colmap-cd: error: {map_copy.database}"), err
    assert map_copy.database.read_bytes() == before


def test_sqlite_database_that_is_not_colmaps(tmp_path, map_copy):
    map_copy.database.unlink()
    conn = sqlite3.connect(map_copy.database)
    conn.execute("CREATE TABLE images (image_id INTEGER, name TEXT)")
    conn.close()
    with pytest.raises(InputError, match="not a COLMAP .* database: missing tables"):
        init_workspace(map_copy)


def test_missing_database_and_model(tmp_path, map_copy):
    # Without a database init writes one from the model (test_sift_view), unless told not to.
    with pytest.raises(InputError, match="no such database"):
        init_workspace(Workspace.at(map_copy.root, database=tmp_path / "none.db"), sift_view="never")
    with pytest.raises(InputError, match="no such model folder"):
        init_workspace(Workspace.at(map_copy.root, database=tmp_path / "none.db", sparse=tmp_path / "none"))
    assert not (tmp_path / "none.db").exists()
    with pytest.raises(InputError, match="no such model folder"):
        init_workspace(Workspace.at(map_copy.root, sparse=tmp_path / "none"))
    (map_copy.sparse / "points3D.bin").unlink()
    with pytest.raises(InputError, match="points3D.bin or points3D.txt is missing"):
        init_workspace(map_copy)


def test_corrupt_model(map_copy):
    (map_copy.sparse / "images.bin").write_bytes(b"\x05" * 40)
    with pytest.raises(InputError, match="cannot read the COLMAP model"):
        init_workspace(map_copy)


def test_model_image_renamed_in_database(map_copy):
    name = pycolmap.Reconstruction(map_copy.sparse).images[3].name
    _sql(map_copy, "UPDATE images SET name = 'other.jpg' WHERE image_id = 3")
    with pytest.raises(InputError, match=rf"image 3 '{name}' is named 'other.jpg'"):
        init_workspace(map_copy)


def test_model_image_missing_from_database(map_copy):
    _sql(map_copy, "DELETE FROM images WHERE image_id = 5")
    with pytest.raises(InputError, match="image 5 .* is not in"):
        init_workspace(map_copy)


def test_keypoint_count_mismatch(map_copy):
    _sql(map_copy, "UPDATE keypoints SET rows = rows - 1 WHERE image_id = 7")
    with pytest.raises(InputError, match=r"image 7 .* points2D but \d+ keypoints"):
        init_workspace(map_copy)


def test_missing_image_file(map_copy):
    (map_copy.images / "map_0002_R.jpg").unlink()
    with pytest.raises(InputError, match="map_0002_R.jpg is missing"):
        init_workspace(map_copy)


def test_database_name_escaping_the_image_folder(map_copy):
    _sql(map_copy, "UPDATE images SET name = '../../etc/passwd' WHERE image_id = 1")
    rec = pycolmap.Reconstruction(map_copy.sparse)
    rec.images[1].name = "../../etc/passwd"
    rec.write(map_copy.sparse)
    with pytest.raises(InputError, match="escapes the image folder"):
        init_workspace(map_copy)


def test_unsupported_camera_model(map_copy):
    rec = pycolmap.Reconstruction(map_copy.sparse)
    cam = rec.cameras[1]
    fisheye = pycolmap.Camera.create_from_model_name(1, "OPENCV_FISHEYE", 520.0, cam.width, cam.height)
    rec.cameras[1] = fisheye
    rec.write(map_copy.sparse)
    with pytest.raises(InputError, match="OPENCV_FISHEYE, which is not supported"):
        init_workspace(map_copy)


def test_text_model_is_accepted(map_copy, tmp_path):
    text = tmp_path / "text_model"
    text.mkdir()
    pycolmap.Reconstruction(map_copy.sparse).write_text(text)
    summary = init_workspace(Workspace.at(map_copy.root, sparse=text))
    assert summary["map_images"] == 48 and summary["points3D"] > 1000
