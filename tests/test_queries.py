"""Query ingestion: rows written, SIFT like the map's, skips, and all-or-nothing on bad input."""

import shutil

import numpy as np
import pycolmap
import pytest
from helpers import assert_only_appended, cd_rows, colmap_rows, sparse_checksums

from colmap_cd.colmap.features import extract_sift, extraction_bytes, extraction_threads
from colmap_cd.colmap.workspace import init_workspace
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.stages.queries import QueryBatchOptions, add_queries


def _add(ws, images, poses, intrinsics=None, batch="b"):
    return add_queries(ws, QueryBatchOptions(images=images, poses=poses, intrinsics=intrinsics,
                                             batch=batch, progress=False))


def _fingerprint(ws):
    return cd_rows(ws.database), colmap_rows(ws.database), sparse_checksums(ws.sparse)


def test_batch_is_ingested_as_colmap_images(workspace, query_subset):
    images, poses, intrinsics = query_subset(6)
    rows_before = colmap_rows(workspace.database)
    sparse_before = sparse_checksums(workspace.sparse)
    result = _add(workspace, images, poses, intrinsics, batch="monday")
    assert len(result.added) == 6 and not result.skipped

    assert_only_appended(rows_before, colmap_rows(workspace.database))
    assert sparse_checksums(workspace.sparse) == sparse_before
    db = pycolmap.Database.open(str(workspace.database))
    try:
        for line in poses.read_text().splitlines():
            name, *values = line.split()
            image = db.read_image_with_name(name)
            camera = db.read_camera(image.camera_id)
            assert camera.model.name == "SIMPLE_PINHOLE"
            np.testing.assert_allclose(camera.params, [500, 320, 240])
            assert db.read_keypoints(image.image_id).shape[0] > 300
            assert db.read_descriptors(image.image_id).data.shape[1] == 128
            frame = db.read_frame(image.frame_id)
            assert frame.rig_id == db.read_rig_with_sensor(camera.sensor_id).rig_id
    finally:
        db.close()
    by_name = _query_rows(workspace)
    for line in poses.read_text().splitlines():
        name, *values = line.split()
        row = by_name[name]
        assert row["batch"] == "monday"
        np.testing.assert_allclose([row[k] for k in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")],
                                   [float(v) for v in values], atol=1e-9)
        assert row["added_at"].endswith("+00:00")


def _query_rows(ws) -> dict[str, dict]:
    """cd_queries' rows as the store reads them, by image name."""
    with Store(ws.database, readonly=True) as s:
        images, columns = s.images(), s.columns("cd_queries")
        return {images[r["image_id"]].name: r for r in (dict(zip(columns, row)) for row in s.table_rows("cd_queries"))}


def test_re_adding_skips_what_is_already_there(workspace, query_subset):
    images, poses, intrinsics = query_subset(4)
    _add(workspace, images, poses, intrinsics)
    before = cd_rows(workspace.database)["cd_queries"]
    result = _add(workspace, images, poses, intrinsics, batch="again")
    assert result.added == [] and len(result.skipped) == 4
    assert cd_rows(workspace.database)["cd_queries"] == before


def test_query_features_equal_the_maps_for_the_same_image(workspace, tmp_path):
    """A map image ingested as a query gets exactly the map's keypoints and descriptors."""
    folder = tmp_path / "q"
    folder.mkdir()
    shutil.copy(workspace.images / "map_0003_L.jpg", folder / "copy_of_map.jpg")
    (tmp_path / "p.txt").write_text("copy_of_map.jpg 1 0 0 0 0 0 0\n")
    (tmp_path / "i.txt").write_text("copy_of_map.jpg SIMPLE_PINHOLE 640 480 520 320 240\n")
    _add(workspace, folder, tmp_path / "p.txt", tmp_path / "i.txt")
    with Store(workspace.database) as s:
        ids = s.image_ids_by_name()
        np.testing.assert_array_equal(s.keypoints(ids["copy_of_map.jpg"]), s.keypoints(ids["map_0003_L.jpg"]))
        np.testing.assert_array_equal(s.descriptors(ids["copy_of_map.jpg"]), s.descriptors(ids["map_0003_L.jpg"]))


def test_extraction_threads_fit_the_memory_budget(workspace, query_subset, monkeypatch):
    """Large photos are extracted fewer at a time, with the same features."""
    defaults = pycolmap.FeatureExtractionOptions()
    phone = extraction_bytes(4000, 3000, defaults)
    assert 2 * 2**30 < phone < 4 * 2**30  # a 4000 x 3000 photo's scale space, upsampled once
    assert extraction_threads(-1, phone, 4.0) == 1 and extraction_threads(8, phone, 16.0) == 4
    assert extraction_threads(2, extraction_bytes(640, 480, defaults), 4.0) == 2
    used = []
    real = pycolmap.extract_features

    def spy(*args, extraction_options, **kwargs):
        used.append(extraction_options.num_threads)
        return real(*args, extraction_options=extraction_options, **kwargs)
    monkeypatch.setattr(pycolmap, "extract_features", spy)
    images, poses, intrinsics = query_subset(3)
    features = {}
    for budget in (4.0, 0.01):  # 0.01 GB holds no 640 x 480 scale space: one image at a time
        extracted = extract_sift(images, sorted(p.name for p in images.iterdir()), defaults, 2, progress=False,
                                 sizes={p.name: (640, 480) for p in images.iterdir()}, memory_gb=budget)
        features[budget] = {name: (k[2], d[3]) for name, (k, d) in extracted.items()}
    assert used == [2, 1]
    assert features[4.0] == features[0.01]
    with pytest.raises(InputError, match="extraction-memory-gb"):
        QueryBatchOptions(images=images, poses=poses, extraction_memory_gb=0)


def test_queries_use_the_extraction_options_recorded_at_init(map_copy, query_subset):
    init_workspace(map_copy, {"sift": {"max_num_features": 300}})
    images, poses, intrinsics = query_subset(2)
    _add(map_copy, images, poses, intrinsics)
    with Store(map_copy.database) as s:
        counts = s.keypoint_counts()
        for iid in s.query_image_ids():
            # COLMAP keeps max_num_features locations; extra orientations add a few rows.
            assert 0 < counts[iid] <= 300 * 2
        map_counts = [counts[i] for i in range(1, 49)]
    assert min(map_counts) > 1000


def test_without_intrinsics_the_camera_is_inferred_with_a_warning(workspace, query_subset, caplog):
    images, poses, _ = query_subset(2)
    result = _add(workspace, images, poses, None)
    assert len(result.inferred_cameras) == 2
    assert "cameras inferred" in caplog.text
    with Store(workspace.database) as s:
        cams = s.cameras()
        images_by_id = s.images()
        for iid in s.query_image_ids():
            cam = cams[images_by_id[iid].camera_id]
            assert (cam.width, cam.height) == (640, 480)


def test_poses_from_a_colmap_model_folder(workspace, query_subset, tmp_path):
    images, poses, intrinsics = query_subset(3)
    from colmap_cd.formats import read_intrinsics, read_poses
    rec = pycolmap.Reconstruction()
    for k, (p, i) in enumerate(zip(read_poses(poses), read_intrinsics(intrinsics)), start=1):
        rec.add_camera_with_trivial_rig(i.camera(k))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=p.name, camera_id=k, image_id=k), p.cam_from_world)
    model = tmp_path / "vps_model"
    model.mkdir()
    rec.write(model)
    result = _add(workspace, images, model)
    assert len(result.added) == 3 and not result.inferred_cameras
    expected = read_poses(poses)[0]
    q = _query_rows(workspace)[expected.name]
    assert abs(q["qw"]) == pytest.approx(abs(expected.qvec[0]), abs=1e-9)
    assert q["tx"] == pytest.approx(expected.tvec[0], abs=1e-9)


def _expect_failure_and_nothing_written(ws, images, poses, intrinsics, message):
    before = _fingerprint(ws)
    with pytest.raises(InputError, match=message) as err:
        _add(ws, images, poses, intrinsics)
    assert "\n" not in str(err.value)
    assert _fingerprint(ws) == before
    return err


def test_missing_image_fails_the_whole_batch(workspace, query_subset):
    images, poses, intrinsics = query_subset(5)
    (images / poses.read_text().split()[0]).unlink()
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics, "no such image")


def test_corrupt_image_fails_the_whole_batch(workspace, query_subset):
    images, poses, intrinsics = query_subset(5)
    victim = images / poses.read_text().splitlines()[3].split()[0]
    victim.write_bytes(victim.read_bytes()[:200])
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics, "cannot decode image")


@pytest.mark.parametrize("size,message", [((0, 0), "cannot decode image"),
                                          ((20000, 20000), "has more than 100,000,000 pixels"),
                                          ((12000, 10000), r"\(12000x10000\) has more than")])
def test_empty_and_huge_images_are_refused_from_their_header(workspace, query_subset, size, message):
    """PNG headers that claim the size (the data is a 1 x 1 image's): refused before decoding."""
    import struct
    import zlib

    import cv2
    images, poses, intrinsics = query_subset(5)
    victim = images / poses.read_text().splitlines()[1].split()[0]
    png = bytearray(cv2.imencode(".png", np.zeros((1, 1), np.uint8))[1].tobytes())
    png[16:24] = struct.pack(">II", *size)
    png[29:33] = struct.pack(">I", zlib.crc32(bytes(png[12:29])))
    victim.write_bytes(bytes(png))
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics, message)


def test_malformed_pose_line_fails_with_its_line_number(workspace, query_subset):
    images, poses, intrinsics = query_subset(5)
    lines = poses.read_text().splitlines()
    lines[2] = lines[2].rsplit(" ", 1)[0]
    poses.write_text("\n".join(lines) + "\n")
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics, f"{poses}:3: expected 8 fields")


def test_nan_pose_fails(workspace, query_subset):
    images, poses, intrinsics = query_subset(3)
    lines = poses.read_text().splitlines()
    fields = lines[1].split()
    fields[5] = "nan"
    lines[1] = " ".join(fields)
    poses.write_text("\n".join(lines) + "\n")
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics, f"{poses}:2: .*non-finite")


def test_intrinsics_size_disagreeing_with_the_image(workspace, query_subset):
    images, poses, intrinsics = query_subset(3)
    intrinsics.write_text(intrinsics.read_text().replace("640 480", "800 600", 1))
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics,
                                        f"{intrinsics}:1: intrinsics say 800x600 but .* is 640x480")


def test_query_missing_from_the_intrinsics_file(workspace, query_subset):
    images, poses, intrinsics = query_subset(3)
    intrinsics.write_text("\n".join(intrinsics.read_text().splitlines()[1:]) + "\n")
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics, "no intrinsics for query")


def test_query_named_like_a_map_image(workspace, query_subset):
    images, poses, intrinsics = query_subset(3)
    first = poses.read_text().split()[0]
    shutil.copy(images / first, images / "map_0000_L.jpg")
    poses.write_text(poses.read_text().replace(first, "map_0000_L.jpg"))
    intrinsics.write_text(intrinsics.read_text().replace(first, "map_0000_L.jpg"))
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics, "has the name of a map image")


def test_name_escaping_the_image_folder(workspace, query_subset):
    images, poses, intrinsics = query_subset(2)
    first = poses.read_text().split()[0]
    poses.write_text(poses.read_text().replace(first, "../" + first))
    _expect_failure_and_nothing_written(workspace, images, poses, intrinsics, "escapes the image folder")


def test_uninitialised_workspace_is_refused(map_copy, query_subset):
    images, poses, intrinsics = query_subset(1)
    _expect_failure_and_nothing_written(map_copy, images, poses, intrinsics, "run 'colmap-cd init")
