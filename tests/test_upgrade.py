"""A map built by COLMAP 3.8 (Debian's `colmap`, its model as text files): init refuses its pre-3.12
database, init --upgrade upgrades it as COLMAP 3.12+ does, and the pipeline runs on it."""

import json
import os
import shutil
import subprocess

import pycolmap
import pytest
from helpers import assert_only_appended, colmap_rows, query_batch_near

from colmap_cd.cli import main
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.schema import SCHEMA_VERSION
from colmap_cd.db.store import Store
from colmap_cd.stages import align, detect, pairs
from colmap_cd.stages.queries import QueryBatchOptions, add_queries

MAP_IMAGES = [f"map_{i:04d}_L.jpg" for i in range(8)]  # one facade, seen from 8 positions along the street


def _colmap(*args):
    proc = subprocess.run(["colmap", *map(str, args)], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    assert proc.returncode == 0, (args[0], proc.stdout[-2000:], proc.stderr[-2000:])
    return proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def colmap38_workspace(street, tmp_path_factory):
    """A workspace as a COLMAP 3.8 user makes it: feature_extractor (one SIMPLE_RADIAL camera),
    sequential_matcher, mapper, then model_aligner to the street's metric camera positions."""
    root = tmp_path_factory.mktemp("colmap38") / "ws"
    (root / "images").mkdir(parents=True)
    for name in MAP_IMAGES:
        shutil.copy(street / "map" / "images" / name, root / "images" / name)
    db = root / "database.db"
    _colmap("feature_extractor", "--database_path", db, "--image_path", root / "images",
            "--ImageReader.single_camera", 1, "--SiftExtraction.use_gpu", 0, "--SiftExtraction.num_threads", 2)
    _colmap("sequential_matcher", "--database_path", db, "--SiftMatching.use_gpu", 0,
            "--SiftMatching.num_threads", 2)
    (root / "unaligned").mkdir()
    _colmap("mapper", "--database_path", db, "--image_path", root / "images", "--output_path", root / "unaligned",
            "--Mapper.num_threads", 2)
    truth = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    centres = {im.name: im.projection_center() for im in truth.images.values()}
    ref = root / "ref_positions.txt"
    ref.write_text("".join(f"{n} {c[0]} {c[1]} {c[2]}\n" for n, c in centres.items() if n in MAP_IMAGES))
    (root / "aligned").mkdir()
    out = _colmap("model_aligner", "--input_path", root / "unaligned" / "0", "--output_path", root / "aligned",
                  "--ref_images_path", ref, "--ref_is_gps", 0, "--robust_alignment", 1,
                  "--robust_alignment_max_error", 0.2)
    assert "Alignment succeeded" in out
    # The map as a text model (cameras.txt, images.txt, points3D.txt), written by COLMAP 3.8.
    (root / "sparse" / "0").mkdir(parents=True)
    _colmap("model_converter", "--input_path", root / "aligned", "--output_path", root / "sparse" / "0",
            "--output_type", "TXT")
    assert sorted(p.name for p in (root / "sparse" / "0").iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]
    return Workspace.at(root)


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_colmap38_map_upgrades_and_runs_the_pipeline(colmap38_workspace, street, tmp_path, capsys):
    root = tmp_path / "ws"
    shutil.copytree(colmap38_workspace.root, root)
    ws = Workspace.at(root)
    with Store(ws.database, readonly=True) as s:
        assert "rigs" not in s.tables()  # a pre-3.12 database
    original = ws.database.read_bytes()

    code, _, err = _run(capsys, "init", root)
    assert code == 2 and "from before 3.12" in err and "--upgrade" in err and len(err.strip().splitlines()) == 1
    assert ws.database.read_bytes() == original  # refused: nothing written

    code, out, err = _run(capsys, "init", root, "--upgrade", "--quiet")
    assert code == 0, err
    assert "8 trivial frames" in out and f"created cd_ schema version {SCHEMA_VERSION}; 8 map images" in out
    # init compares the map's COLMAP 3.8 features with this toolkit's re-extraction of two map
    # images, prints the shares and keeps them in cd_meta.
    with Store(ws.database, readonly=True) as s:
        agreement = json.loads(s.meta()["feature_agreement"])
    assert agreement["images"] == 2 and agreement["keypoints"] > 500
    assert (f"{100 * agreement['keypoints_within']:.1f} % of their {agreement['keypoints']} keypoints within 0.5 px"
            in out)
    # COLMAP 3.8's SIFT is not pycolmap 4.2's, but its keypoints are found again by matching, so
    # init says nothing needs doing instead of sending the user after options that cannot help.
    assert not agreement["agree"] and agreement["matched"] >= 0.8 and agreement["matchable"]
    assert f"{100 * agreement['matched']:.1f} % of its keypoints are found again by matching" in out
    assert "nothing needs doing" in out and "--extraction-options" not in err
    backup = root / "database.db.pre-3.12.bak"
    assert backup.read_bytes() == original
    with Store(ws.database, readonly=True) as s:
        assert {"rigs", "rig_sensors", "frames", "frame_data"} <= s.tables()
        assert s.count_rows("frames") == 8 and s.count_rows("rigs") == 1
    # Every value the 3.8 database had is still there (COLMAP's rows, compared column by column).
    with Store(backup, readonly=True) as old, Store(ws.database, readonly=True) as new:
        for table in ("cameras", "images", "keypoints", "descriptors", "matches"):
            cols = old.columns(table)
            assert old.rows_digest(table, cols) == new.rows_digest(table, cols), table
    # COLMAP 3.12+ (pycolmap) reads the upgraded database with its frames.
    db = pycolmap.Database.open(str(ws.database))
    try:
        assert db.num_frames() == 8 and all(im.has_frame_id() for im in db.read_all_images())
    finally:
        db.close()

    # The queries of the street near these 8 map images, then pairs, align and detect.
    batch = query_batch_near(street, MAP_IMAGES, tmp_path / "batch")
    assert len((batch / "poses.txt").read_text().splitlines()) >= 6
    before = colmap_rows(ws.database)
    add_queries(ws, QueryBatchOptions(batch / "images", batch / "poses.txt", batch / "intrinsics.txt", batch="b",
                                      progress=False))
    assert_only_appended(before, colmap_rows(ws.database))
    found = pairs.main(ws, pairs.PairOptions())
    aligned = align.main(ws, align.AlignOptions(progress=False, num_workers=1))
    detected = detect.main(ws, detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}",
                                                    progress=False, num_workers=1))
    assert found["pairs_added"] > 0 and aligned["aligned"] > 0 and detected["detected"] == aligned["aligned"]
    assert_only_appended(before, colmap_rows(ws.database))
