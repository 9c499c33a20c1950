"""QMPOST aggregation: master masks from constructed masks and on the sample street."""

import numpy as np
import pytest
from helpers import cd_rows

from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.stages import aggregate, detect
from colmap_cd.stages.aggregate import (
    AggregateOptions,
    aggregate_masks,
    direct_marks,
    master_masks,
    observation_changes,
)
from colmap_cd.stages.describe import global_descriptor_backends, global_descriptors
from colmap_cd.stages.detect import detected_pair_counts
from colmap_cd.stages.evidence import point_changes
from colmap_cd.stages.stage import run_stage
from colmap_cd.tools.evaluate import evaluate_masks


def test_mean_is_over_the_pairs_that_cover_a_pixel():
    h, w = 4, 6
    full = np.ones((h, w), bool)
    left = np.zeros((h, w), bool)
    left[:, :3] = True
    changed = np.full((h, w), 255, np.uint8)
    clean = np.zeros((h, w), np.uint8)
    # Four pairs: three cover everything (one says changed everywhere), one only the left half
    # and says changed there.
    masks = [changed, clean, clean, changed]
    covers = [full, full, full, left]
    mean, binary, support = aggregate_masks(masks, covers, threshold=0.5, min_coverage=0.25)
    np.testing.assert_allclose(mean[:, :3], 0.5)  # 2 of the 4 covering pairs
    np.testing.assert_allclose(mean[:, 3:], 1 / 3)  # 1 of the 3 covering pairs
    assert binary[:, :3].all() and not binary[:, 3:].any() and support.all()
    # A pixel covered by fewer than min_coverage x pairs has no mean.
    mean, binary, support = aggregate_masks(masks, covers, threshold=0.5, min_coverage=1.0)
    assert not support[:, 3:].any() and (mean[:, 3:] == 0).all() and support[:, :3].all()


def test_masks_are_binarised_at_127():
    mask = np.array([[128, 127]], np.uint8)
    mean, _, _ = aggregate_masks([mask], [np.ones((1, 2), bool)], 0.5, 0.0)
    np.testing.assert_array_equal(mean, [[1.0, 0.0]])


def test_direct_marks_take_keypoints_with_3d_points_inside_the_mask():
    binary = np.zeros((10, 10), bool)
    binary[:, 5:] = True
    mean = np.where(binary, 0.8, 0.1).astype(np.float32)
    keypoints = np.array([[2.5, 2.5], [7.5, 2.5], [8.5, 9.5], [9.9, 0.1]])
    point_ids = np.array([11, 12, -1, 14])
    idx, points, evidence = direct_marks(keypoints, point_ids, mean, binary)
    assert idx.tolist() == [1, 3] and points.tolist() == [12, 14]
    np.testing.assert_allclose(evidence, 0.8)


@pytest.fixture(scope="module")
def aggregated(propagated_street):
    with Store(propagated_street.database) as s:
        return master_masks(s, with_mean_query=True), detected_pair_counts(s), observation_changes(s, "direct")


def test_master_masks_for_images_with_enough_pairs(aggregated, propagated_street):
    masters, detected, _ = aggregated
    expected = {i for i, n in detected.items() if n >= AggregateOptions.min_pairs}
    assert {m["map_image_id"] for m in masters} == expected and len(expected) == 5
    for m in masters:
        assert m["num_pairs"] == detected[m["map_image_id"]] and m["threshold"] == 0.5
        assert m["mean"].shape == m["binary"].shape == m["support"].shape == (480, 640)
        assert set(np.unique(m["binary"])) <= {0, 255} and m["mean_query"].shape == (480, 640, 3)
        # The binary mask is the mean at the threshold (means stored rounded to 0-255).
        assert not (m["binary"] & (m["mean"] < 127)).any()
        assert m["mean_query"][m["support"] > 0].mean() > 40  # queries' pixels, not black


def test_master_masks_follow_the_ground_truth(propagated_street, street):
    full = evaluate_masks(propagated_street, street / "gt" / "change_masks", masks="master", region="full")
    # The target is F1 >= 0.85 pooled over the full image (measured on seed 0: 0.894).
    assert full.num_masks == 5 and full.pooled["F1"] >= 0.85
    pairs = evaluate_masks(propagated_street, street / "gt" / "change_masks", region="full")
    # Averaging is what makes them robust: the same images' single pair masks score lower.
    assert full.pooled["F1"] > pairs.pooled["F1"]


def test_direct_marks_are_observations_inside_master_masks(aggregated, propagated_street):
    import pycolmap
    masters, _, direct = aggregated
    model = pycolmap.Reconstruction(propagated_street.sparse)
    binary = {m["map_image_id"]: m["binary"] for m in masters}
    assert len(direct) > 300
    for image_id, idx, point_id in direct:
        p = model.images[image_id].points2D[idx]
        assert p.point3D_id == point_id
        assert binary[image_id][int(p.xy[1]), int(p.xy[0])] == 255


def test_rerun_does_nothing_and_new_pairs_redo_only_their_image(propagated_street, copy_workspace):
    ws = copy_workspace(propagated_street)
    before = cd_rows(ws.database)
    counts = aggregate.main(ws, AggregateOptions(progress=False))
    assert counts["map_images"] == 0
    after = cd_rows(ws.database)
    assert {k: v for k, v in after.items() if k != "cd_runs"} == {k: v for k, v in before.items() if k != "cd_runs"}
    # A master image whose recorded pair count is off (as after a new batch) is done again.
    with Store(ws.database) as s:
        image_id = master_masks(s)[0]["map_image_id"]
        with s.transaction():
            s.conn.execute("UPDATE cd_master_masks SET num_pairs = 1 WHERE map_image_id = ?", (image_id,))
    counts = aggregate.main(ws, AggregateOptions(progress=False))
    assert counts["map_images"] == 1 and counts["master_masks"] == 1
    assert cd_rows(ws.database)["cd_master_masks"] == before["cd_master_masks"]


def test_changed_options_redo_masks_and_drop_propagation(propagated_street, copy_workspace):
    ws = copy_workspace(propagated_street)
    counts = aggregate.main(ws, AggregateOptions(threshold=0.3, progress=False))
    assert counts["map_images"] == 5
    with Store(ws.database) as s:
        assert point_changes(s) == [] and observation_changes(s, "indirect") == []
        assert all(m["threshold"] == 0.3 for m in master_masks(s))


def test_redetecting_with_other_options_invalidates_master_masks(propagated_street, copy_workspace, street):
    """run_stage compares the recorded options (here with a body that detects nothing, which
    is all this needs) and clears detect's results and everything downstream."""
    ws = copy_workspace(propagated_street)
    with Store(ws.database) as s:
        detected = [p.pair_id for p in s.pairs("detected")]
    assert len(detected) > 100
    options = detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", min_segment_votes=7)
    run_stage(ws, "detect", options, lambda ctx: None)
    with Store(ws.database) as s:
        assert [p.pair_id for p in s.pairs("aligned")] == detected and not s.pairs("detected")
        assert master_masks(s) == [] and observation_changes(s, "direct") == [] and point_changes(s) == []
        assert global_descriptors(s, global_descriptor_backends(s)[0])  # describe does not depend on detect


def test_bad_options():
    with pytest.raises(InputError, match="--threshold must be in"):
        AggregateOptions(threshold=0)
    with pytest.raises(InputError, match="--min-pairs must be at least 1"):
        AggregateOptions(min_pairs=0)
