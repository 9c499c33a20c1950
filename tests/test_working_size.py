"""Photos larger than the working size are judged at it, and their masks come back at their size.

The exact check: a photo upscaled twice by pixel replication, judged at half its size, is the
original photo again, so every keypoint state and vote is the original's and every mask the
original's mask upscaled.
"""

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_cd.db.store import Store
from colmap_cd.kernel.lens import Lens
from colmap_cd.kernel.working_size import rescaled_lens, working_size_of
from colmap_cd.stages import detect
from colmap_cd.stages.detect import aligned_pairs_with_H, feature_votes, pair_mask, probes
from colmap_cd.stages.evidence import judged_votes
from colmap_cd.tools.compare import compare_images, compare_options


def _twice(image: np.ndarray) -> np.ndarray:
    return cv2.resize(image, (image.shape[1] * 2, image.shape[0] * 2), interpolation=cv2.INTER_NEAREST)


def test_working_size_of_keeps_small_photos_and_the_aspect_of_large_ones():
    assert working_size_of((1024, 683), 1024) == (1024, 683)
    assert working_size_of((3072, 2048), 1024) == (1024, 683)
    assert working_size_of((2048, 3072), 1024) == (683, 1024)
    assert working_size_of((3072, 2048), 0) == (3072, 2048)


def test_a_rescaled_lens_is_the_camera_at_that_size():
    camera = pycolmap.Camera.create_from_model_name(1, "OPENCV", 1500.0, 3072, 2048)
    camera.params = [1500.0, 1490.0, 1530.0, 1010.0, -0.12, 0.03, 0.001, -0.002]
    photo, working = Lens(camera), rescaled_lens(Lens(camera), (1024, 683))
    s = np.array([1024 / 3072, 683 / 2048])
    pixels = np.array([[10.0, 20.0], [1536.0, 1024.0], [3000.0, 2000.0]])
    np.testing.assert_allclose(working.to_pinhole(pixels * s), photo.to_pinhole(pixels) * s, atol=1e-6)


def test_compare_judges_a_large_pair_as_its_working_size(street, aligned_street):
    with Store(aligned_street.database, readonly=True) as store:
        names = {i: n for n, i in store.image_ids_by_name().items()}
        _, query_id, map_id, _ = aligned_pairs_with_H(store)[0]
    a = cv2.imread(str(street / "map" / "images" / names[map_id]))
    b = cv2.imread(str(street / "queries" / "images" / names[query_id]))
    small = compare_images(a, b, compare_options())
    large = compare_images(_twice(a), _twice(b), compare_options(working_size=640))
    assert small.changed_fraction > 0.01
    np.testing.assert_array_equal(large.mask, _twice(small.mask))
    assert large.num_changed == small.num_changed and large.num_unchanged == small.num_unchanged
    S = np.diag([2.0, 2.0, 1.0])
    np.testing.assert_allclose(large.a_from_b, S @ small.a_from_b @ np.linalg.inv(S), rtol=1e-9, atol=1e-9)


def _upscale_queries(ws, query_ids, folder):
    """Each query's photo twice its size in ``folder``, and its camera, keypoints and the
    homographies of its pairs with it, as if it had been taken and matched at that size."""
    folder.mkdir()
    with Store(ws.database) as s, s.transaction():
        images, dirs = s.images(), s.query_image_dirs()
        for q in query_ids:
            name = images[q].name
            # PNG under the query's own name: a JPEG would not be pixel replication any more.
            (folder / name).write_bytes(cv2.imencode(".png", _twice(cv2.imread(f"{dirs[q]}/{name}")))[1].tobytes())
            s.conn.execute("UPDATE cd_queries SET image_dir = ? WHERE image_id = ?", (str(folder), q))
            camera_id = images[q].camera_id
            width, height, params = s.conn.execute("SELECT width, height, params FROM cameras WHERE camera_id = ?",
                                                   (camera_id,)).fetchone()
            model = s.conn.execute("SELECT model FROM cameras WHERE camera_id = ?", (camera_id,)).fetchone()[0]
            assert model in (0, 1), "the sample's queries are pinholes"  # SIMPLE_PINHOLE, PINHOLE: all params scale
            s.conn.execute("UPDATE cameras SET width = ?, height = ?, params = ? WHERE camera_id = ?",
                           (width * 2, height * 2, (np.frombuffer(params, np.float64) * 2).tobytes(), camera_id))
            rows, cols, data = s.conn.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?",
                                              (q,)).fetchone()
            kp = np.frombuffer(data, np.float32).reshape(rows, cols).copy()
            kp[:, :min(cols, 6 if cols == 6 else 3)] *= 2  # x, y and the frame's affine matrix or scale
            s.conn.execute("UPDATE keypoints SET data = ? WHERE image_id = ?", (kp.tobytes(), q))
            for pair_id, blob in s.conn.execute("SELECT a.pair_id, a.H FROM cd_alignments a JOIN cd_pairs p "
                                                "USING (pair_id) WHERE p.query_image_id = ?", (q,)).fetchall():
                H = np.frombuffer(blob, np.float64).reshape(3, 3) @ np.diag([0.5, 0.5, 1.0])
                s.conn.execute("UPDATE cd_alignments SET H = ? WHERE pair_id = ?", (H.tobytes(), pair_id))


def test_detect_gives_large_queries_the_masks_and_votes_of_their_working_size(aligned_street, copy_workspace,
                                                                            tmp_path):
    small, large = copy_workspace(aligned_street), copy_workspace(aligned_street)
    keep = ("SELECT pair_id FROM (SELECT pair_id FROM cd_pairs WHERE status = 'aligned' ORDER BY pair_id LIMIT 6) "
            "UNION SELECT pair_id FROM (SELECT pair_id FROM cd_pairs WHERE status = 'rejected' ORDER BY pair_id "
            "LIMIT 2)")
    for ws in (small, large):
        with Store(ws.database) as s, s.transaction():
            for table in ("cd_alignments", "cd_pairs"):
                s.conn.execute(f"DELETE FROM {table} WHERE pair_id NOT IN ({keep})")
            queries = sorted({r[1] for r in s.pairs()})
            statuses = sorted(r[5] for r in s.pairs())
    assert statuses.count("aligned") == 6 and statuses.count("rejected") == 2
    _upscale_queries(large, queries, tmp_path / "large_queries")
    detect.main(small, detect.DetectOptions(progress=False, num_workers=1))
    detect.main(large, detect.DetectOptions(progress=False, num_workers=1, working_size=640))
    with Store(small.database, readonly=True) as a, Store(large.database, readonly=True) as b:
        pairs = [r[0] for r in a.pairs() if r[5] == "detected"]
        assert len(pairs) == 6
        for pair_id in pairs:
            np.testing.assert_array_equal(pair_mask(b, pair_id, "map"), pair_mask(a, pair_id, "map"))
            query_mask = pair_mask(a, pair_id, "query")
            np.testing.assert_array_equal(pair_mask(b, pair_id, "query"), _twice(query_mask))
            assert feature_votes(b, pair_id) == feature_votes(a, pair_id)
        votes_a, votes_b = judged_votes(a), judged_votes(b)
        assert votes_a["probe"].sum() > 0
        for key in votes_a:
            np.testing.assert_array_equal(votes_b[key], votes_a[key])
        probes_a, probes_b = probes(a), probes(b)
        assert len(probes_a) == 2 and [p[:3] for p in probes_b] == [p[:3] for p in probes_a]
        # The probe's pose correction is in the query's own pixels.
        np.testing.assert_allclose([p[3:] for p in probes_b], [[2 * v for v in p[3:]] for p in probes_a])


@pytest.mark.parametrize("size", [0, 63])
def test_bad_working_sizes_are_refused(size):
    from colmap_cd.errors import InputError
    if size == 0:
        detect.DetectOptions(working_size=0).check()
        return
    with pytest.raises(InputError, match="working_size|working-size"):
        detect.DetectOptions(working_size=size).check()
