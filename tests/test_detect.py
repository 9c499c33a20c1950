"""QMCHANGE on the sample street: masks and votes stored, idempotent, measured against the
ground truth."""

from collections import Counter

import cv2
import numpy as np
import pycolmap
import pytest
from helpers import cd_rows

from colmap_cd.db.blobs import decode_image
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel import guided
from colmap_cd.kernel.change_masks import detect_pair, warp_area
from colmap_cd.kernel.homography import footprint
from colmap_cd.kernel.keypoint_states import IgnoredBecause, KeypointState
from colmap_cd.kernel.lens import ImageTransfer, Lens
from colmap_cd.kernel.pair_inputs import DetectOptions, SideInputs
from colmap_cd.kernel.segmentation.ade20k import ADE20K_ID
from colmap_cd.stages import detect
from colmap_cd.stages.detect import mask_fractions, pair_masks, probes, votes
from colmap_cd.tools.evaluate import evaluate_masks

SIZE = (200, 100)  # (w, h)
HALVES = np.repeat((np.arange(SIZE[0]) >= 100)[None].astype(np.int32), SIZE[1], axis=0)  # 0 left, 1 right


def Detected(**kw) -> DetectOptions:
    """The voting tests below give keypoints and descriptors without images: the detected test."""
    return DetectOptions(match="detected", **kw)


def _grid(x0, x1, step=12):
    xs, ys = np.meshgrid(np.arange(x0 + 6, x1 - 5, step), np.arange(10, 95, step))
    return np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)


def _side(kp, desc, labels=None, is_map=True):
    n = len(kp)
    return SideInputs(kp, desc, np.ones(n, bool), np.full(n, 10.0) if is_map else np.full(n, np.inf),
                      labels, HALVES, SIZE)


def _blank_right_half_pair(rng):
    """The map image has keypoints on its left half only (a blank wall on the right); the query
    sees the same left half, with the same descriptors up to a small fixed perturbation, and new
    texture on the right half: keypoints whose descriptors appear nowhere in the map."""
    left = _grid(0, 100)
    map_desc = rng.integers(0, 120, (len(left), 128), dtype=np.uint8)
    query_desc = map_desc.copy()
    query_desc[:, 0] += 3  # every unchanged pair at the same distance, 3
    right = _grid(100, 200)
    new_desc = rng.integers(0, 120, (len(right), 128), dtype=np.uint8)
    map_image = _side(left, map_desc)
    query_image = _side(np.concatenate([left, right]), np.concatenate([query_desc, new_desc]), is_map=False)
    return map_image, query_image


def test_cross_votes_mark_change_seen_only_in_the_query():
    map_image, query_image = _blank_right_half_pair(np.random.default_rng(0))
    H = np.eye(3)
    right_half = HALVES == 1
    m, q = detect_pair(map_image, query_image, H, np.array([], int), Detected(min_blob_px=0, max_hole_px=0))
    assert (m.mask[right_half] == 255).all() and not m.mask[~right_half].any()
    assert (q.mask[right_half] == 255).all() and not q.mask[~right_half].any()
    assert set(m.states) == {KeypointState.UNCHANGED}  # the map's own keypoints all found their partners
    one_way = Detected(min_blob_px=0, max_hole_px=0, cross_votes=False, combine_sides=False)
    m, q = detect_pair(map_image, query_image, H, np.array([], int), one_way)
    assert not m.mask.any()  # no map keypoint says anything about the blank half
    assert (q.mask[right_half] == 255).all()
    # Combining alone brings the query side's changed half into the map image.
    m, _ = detect_pair(map_image, query_image, H, np.array([], int),
                       Detected(min_blob_px=0, max_hole_px=0, cross_votes=False))
    assert (m.mask[right_half] == 255).all() and not m.mask[~right_half].any()


def test_cross_votes_skip_excluded_pixels_of_this_image():
    map_image, query_image = _blank_right_half_pair(np.random.default_rng(1))
    road = ADE20K_ID["road"]  # excluded, but it hides nothing behind it
    map_image.labels = np.where(HALVES == 1, road, 1).astype(np.uint8)
    m, q = detect_pair(map_image, query_image, np.eye(3), np.array([road]), Detected(min_blob_px=0, max_hole_px=0))
    assert not m.mask.any()
    assert (q.mask[HALVES == 1] == 255).all()  # the query's view of that half is not excluded


def test_what_an_occluder_in_the_other_image_hides_is_not_judged():
    """A car parked over the map image's right half hides the wall behind it from the map
    camera: the query's keypoints there have nothing to be compared with, and are ignored."""
    map_image, query_image = _blank_right_half_pair(np.random.default_rng(1))
    car = ADE20K_ID["car"]
    map_image.labels = np.where(HALVES == 1, car, 1).astype(np.uint8)
    m, q = detect_pair(map_image, query_image, np.eye(3), np.array([car]), Detected(min_blob_px=0, max_hole_px=0))
    assert not m.mask.any() and not q.mask.any()
    right = query_image.kp[:, 0] >= 100
    assert set(q.reasons[right]) == {IgnoredBecause.HIDDEN} and set(q.states[right]) == {KeypointState.IGNORED}
    assert set(q.states[~right]) == {KeypointState.UNCHANGED}
    # The same car in the query instead: the map's keypoints behind it are ignored the same way.
    query_image.labels = np.where(HALVES == 1, car, 1).astype(np.uint8)
    map_image, _ = _blank_right_half_pair(np.random.default_rng(1))
    map_image.kp = np.concatenate([map_image.kp, _grid(100, 200)])
    wall = np.random.default_rng(2).integers(0, 120, (int(right.sum()), 128), dtype=np.uint8)  # the old texture
    map_image.desc = np.concatenate([map_image.desc, wall])
    map_image.has_3d, map_image.depth = np.ones(len(map_image.kp), bool), np.full(len(map_image.kp), 10.0)
    m, _ = detect_pair(map_image, query_image, np.eye(3), np.array([car]), Detected(min_blob_px=0, max_hole_px=0))
    behind = map_image.kp[:, 0] >= 100
    assert set(m.reasons[behind]) == {IgnoredBecause.HIDDEN} and not m.mask.any()
    assert set(m.states[~behind]) == {KeypointState.UNCHANGED}


def test_depth_filter_ignores_close_map_points():
    map_image, query_image = _blank_right_half_pair(np.random.default_rng(2))
    map_image.depth[::2] = 2.0  # e.g. a bollard right in front of the map camera
    m, _ = detect_pair(map_image, query_image, np.eye(3), np.array([], int), Detected())
    assert list(m.states[::2]) == [KeypointState.IGNORED] * len(m.states[::2])
    assert set(m.reasons[::2]) == {IgnoredBecause.TOO_CLOSE} and set(m.states[1::2]) == {KeypointState.UNCHANGED}
    m, _ = detect_pair(map_image, query_image, np.eye(3), np.array([], int), Detected(min_depth_m=0.0))
    assert set(m.states) == {KeypointState.UNCHANGED}


def _texture(rng, shape):
    return cv2.GaussianBlur(rng.integers(0, 256, shape).astype(np.uint8), (0, 0), 1.5)


def test_guided_test_finds_unchanged_texture_under_new_light_and_new_texture_changed():
    """Map image: texture everywhere. Query: the left half the same texture under other light
    (darker, less contrast), the right half new texture. The guided test compares descriptors at
    the same frames, so it needs no keypoint to be detected again."""
    rng = np.random.default_rng(0)
    h, w = SIZE[1], SIZE[0]
    map_gray = _texture(rng, (h, w))
    query_gray = (0.6 * map_gray + 20).astype(np.uint8)
    query_gray[:, 100:] = _texture(rng, (h, 100))
    kp = _grid(0, 200, step=8)
    frames = np.tile([2.0, 0.0], (len(kp), 1))
    desc = np.zeros((len(kp), 128), np.uint8)  # unused by the guided test
    map_image, query_image = _side(kp, desc), _side(kp.copy(), desc, is_map=False)
    map_image.gray, map_image.frames = map_gray, frames
    query_image.gray, query_image.frames = query_gray, frames
    m, q = detect_pair(map_image, query_image, np.eye(3), np.array([], int), DetectOptions(min_blob_px=0,
                                                                                          max_hole_px=0))
    left = kp[:, 0] < 100 - 8  # away from the seam, where a patch sees both halves
    right = kp[:, 0] > 100 + 8
    for side in (m, q):
        assert (side.states[left] == KeypointState.UNCHANGED).mean() > 0.9
        # ~10 % of unrelated patches pass (quantile 0.1)
        assert (side.states[right] == KeypointState.CHANGED).mean() > 0.7
    assert (m.mask[HALVES == 1] == 255).all() and not m.mask[:, :90].any()
    with pytest.raises(ValueError, match="needs both images"):
        map_image.gray = None
        detect_pair(map_image, query_image, np.eye(3), np.array([], int), DetectOptions())


def test_octave_shift_moves_only_the_upper_part_of_an_octave():
    """With octave_shift 0.5 a frame in the lower half of an octave (sigma 1.8) is described as
    before and one in the upper half (sigma 3.0) in the next octave: another descriptor of the
    same patch, still closer to it than to an unrelated patch."""
    rng = np.random.default_rng(5)
    gray = _texture(rng, (200, 200))
    frames = np.array([[100.0, 100.0, 3.6, 0.3], [100.0, 100.0, 6.0, 0.3], [40.0, 150.0, 6.0, 0.3]])
    before, after = guided._sift_at(gray, frames), guided._sift_at(gray, frames, octave_shift=0.5)
    np.testing.assert_array_equal(after[0], before[0])
    assert np.linalg.norm(after[1] - before[1]) > 1
    assert np.linalg.norm(after[1] - before[1]) < np.linalg.norm(after[1] - before[2])
    with pytest.raises(InputError, match="--guided-octave-shift must be in"):
        DetectOptions(guided_octave_shift=1.5)


@pytest.mark.parametrize("search_px", [0.0, 4.0])
def test_guided_rounds_decide_as_the_full_search(search_px):
    """_GuidedTest computes the search's other offsets only for keypoints not found at the centre;
    its decisions equal those of every offset computed for every keypoint, with its threshold."""
    rng = np.random.default_rng(3)
    gray = _texture(rng, (240, 320))
    other = np.roll(gray, 3, axis=1)  # the texture, 3 px to the right: found within the search or not
    other[:, 200:] = _texture(rng, (240, 120))
    kp = np.stack(np.meshgrid(np.arange(20, 300, 9.0), np.arange(20, 220, 9.0)), -1).reshape(-1, 2)
    side = _side(kp, np.zeros((len(kp), 128), np.uint8))
    side.gray, side.frames = gray, np.tile([2.0, 0.0], (len(kp), 1))
    assert len(kp) > guided.NULL_SAMPLES  # the null is a sample
    options = DetectOptions(guided_search_px=search_px)
    frames = guided._guided_frames(side, ImageTransfer(np.eye(3)), np.ones(len(kp), bool), options)
    test = guided._GuidedTest(frames, options.guided_quantile)
    here = guided._sift_at(gray, frames.here)
    test.first(here, guided._sift_at(other, test.first_there()))
    test.second(guided._sift_at(other, test.second_there()))
    every = guided._sift_at(other, frames.there.reshape(-1, 4)).reshape(len(frames.there), len(kp), 128)
    best = np.linalg.norm(every - here[None], axis=2).min(0)
    np.testing.assert_array_equal(test.unchanged(len(kp)), best <= test.threshold)
    assert len(test.rest) < len(kp) / 2 if search_px else len(test.rest) == 0
    found = test.unchanged(len(kp))
    if search_px:  # the 3 px shift is within the 4 px search: the old texture is found
        assert found[kp[:, 0] < 180].mean() > 0.8
    assert found[kp[:, 0] > 220].mean() < 0.3


def test_warp_area_follows_the_homography():
    area = np.zeros((100, 200), bool)
    area[20:40, 30:50] = True
    shift = np.array([[1.0, 0, 25], [0, 1, 10], [0, 0, 1]])
    warped = warp_area(area, ImageTransfer(shift), SIZE)
    expected = np.zeros_like(area)
    expected[30:50, 55:75] = True
    assert (warped == expected).all()
    # From an image with distortion: each warped pixel comes from the area where the inverse
    # transfer of its centre lands.
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 1.0, 200, 100)
    cam.params = [150.0, 100.0, 50.0, -0.1]
    transfer = ImageTransfer(shift, Lens(cam), None)
    warped = warp_area(area, transfer, SIZE)
    rows, cols = np.nonzero(warped)
    back = transfer.inverse().points(np.column_stack([cols + 0.5, rows + 0.5]))
    assert len(rows) > 300 and area[back[:, 1].astype(int), back[:, 0].astype(int)].mean() > 0.97


def test_every_aligned_pair_gets_two_masks_and_votes(detected_street):
    with Store(detected_street.database) as s:
        detected = s.pairs("detected")
        assert detected and not s.pairs("aligned")
        masks = mask_fractions(s)
        all_votes = votes(s)
        map_masks = pair_masks(s, "map")
    states = Counter(v.state for v in all_votes)
    reasons = {v.reason for v in all_votes if v.state == "ignored"}
    assert len(masks) == 2 * len(detected)
    assert states["changed"] > 1000 and states["unchanged"] > 1000
    assert {"no 3D point", "outside common area", "excluded class"} <= reasons
    for _, _, _, H, mask in map_masks:
        assert mask.shape == (480, 640) and set(np.unique(mask)) <= {0, 255}
        assert not (mask & ~np.where(footprint(H, (640, 480), (640, 480)), 255, 0).astype(np.uint8)).any()


def test_masks_follow_the_ground_truth(detected_street, street):
    result = evaluate_masks(detected_street, street / "gt" / "change_masks", "map")
    # Measured on seed 0: fwIOU 0.958, mIOU 0.857, F1 0.849; on a CPU without AVX, which draws the
    # street a few pixels differently, 0.956, 0.848, 0.838. The floors leave 0.02 for that.
    assert result.pooled["fwIOU"] >= 0.94 and result.pooled["mIOU"] >= 0.83 and result.pooled["F1"] >= 0.82
    query = evaluate_masks(detected_street, street / "gt" / "change_masks", "query")
    # Measured: fwIOU 0.964, F1 0.856.
    assert query.pooled["fwIOU"] >= 0.945 and query.pooled["F1"] >= 0.83


def test_unchanged_map_image_has_little_change(detected_street):
    with Store(detected_street.database) as s:
        image_id = s.image_ids_by_name()["map_0002_R.jpg"]
        fractions = [m.changed_fraction for m in mask_fractions(s) if m.side == "map" and m.map_image_id == image_id]
    assert len(fractions) >= 20
    assert np.median(fractions) < 0.02


def test_rerun_does_nothing(detected_street, street, copy_workspace):
    ws = copy_workspace(detected_street)
    before = cd_rows(ws.database)
    counts = detect.main(ws, DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", progress=False))
    assert counts == {"pairs": 0, "detected": 0, "rejected_pairs": 0, "probed": 0}
    after = cd_rows(ws.database)
    assert {k: v for k, v in after.items() if k != "cd_runs"} == {k: v for k, v in before.items() if k != "cd_runs"}


def test_bad_backends_are_input_errors(detected_street, copy_workspace, tmp_path):
    ws = copy_workspace(detected_street)
    with pytest.raises(InputError, match="no such label map folder"):
        detect.main(ws, DetectOptions(semantics=f"labels:{tmp_path / 'none'}"))
    with pytest.raises(InputError, match="unknown segmentation backend"):
        detect.main(ws, DetectOptions(segments="watershed"))


def test_evaluate_errors(detected_street, tmp_path):
    with pytest.raises(InputError, match="no such ground-truth folder"):
        evaluate_masks(detected_street, tmp_path / "none")
    with pytest.raises(InputError, match="missing or unreadable ground-truth mask"):
        evaluate_masks(detected_street, tmp_path)


def test_a_missing_label_map_is_one_line_even_from_worker_processes(aligned_street, copy_workspace, tmp_path):
    """Workers stopped after an error print nothing of their own (no stack dumps on SIGTERM)."""
    import subprocess
    import sys
    ws = copy_workspace(aligned_street)
    empty = tmp_path / "labels"
    empty.mkdir()
    proc = subprocess.run([sys.executable, "-m", "colmap_cd.cli", "detect", str(ws.root), "--semantics",
                           f"labels:{empty}", "--workers", "2", "--quiet"],
                          capture_output=True, text=True, timeout=600)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr[-2000:]
    assert lines[0].startswith(f"colmap-cd: error: {empty}/") and lines[0].endswith("missing or unreadable label map")


def test_same_structure_passes_a_shadowed_segment_and_keeps_a_new_texture():
    from colmap_cd.kernel.change_masks import same_structure
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (100, 200)).astype(np.float32), (0, 0), 3)
    texture = cv2.normalize(texture, None, 20, 230, cv2.NORM_MINMAX).astype(np.uint8)
    other = texture.copy()
    segments = np.zeros((100, 200), np.int32)
    segments[:, 50:100], segments[:, 100:150], segments[:, 150:] = 1, 2, 3
    other[:, 0:50] = (0.4 * texture[:, 0:50] + 10).astype(np.uint8)  # in shadow at the other time
    other[:, 50:100] = rng.permutation(texture[:, 50:100].ravel()).reshape(100, 50)  # a new texture
    texture[:, 150:] = other[:, 150:] = 128  # a flat wall: not judged
    area = np.ones((100, 200), bool)
    same = same_structure(texture, other, np.ones_like(area), area, segments, DetectOptions(structure_ncc=0.4))
    assert same[:, :50].all() and not same[:, 50:100].any() and same[:, 100:150].all() and not same[:, 150:].any()
    # Only segments of the area, and only where the other image covers this one.
    half = np.zeros_like(area)
    half[:, :100] = True
    assert not same_structure(texture, other, np.ones_like(area), half, segments,
                              DetectOptions(structure_ncc=0.4))[:, 100:].any()


def test_map_keypoints_in_front_of_the_plane_go_where_the_pose_projects_them():
    from colmap_cd.kernel.change_masks import projected_into
    kp = np.array([[10.0, 10], [20, 20], [30, 30]] * 5)
    xyz = np.column_stack([kp, np.ones(len(kp))])
    xyz[-1] = np.nan  # no 3D point: H's placement stays
    transferred = kp + [2.0, -1.0]  # H agrees with the pose up to a constant shift (the VPS error)
    transferred[0] += [15.0, 0]  # but this point stands in front of H's plane
    m = SideInputs(kp, np.zeros((15, 128), np.uint8), np.ones(15, bool), np.ones(15), None, None, SIZE, xyz=xyz)
    q = SideInputs(kp, np.zeros((15, 128), np.uint8), np.ones(15, bool), np.ones(15), None, None, SIZE,
                   project=lambda p: p[:, :2].copy())
    out = projected_into(m, q, transferred)
    np.testing.assert_allclose(out[:-1], kp[:-1] + [2.0, -1.0])
    np.testing.assert_array_equal(out[-1], transferred[-1])
    assert projected_into(m, SideInputs(kp, m.desc, m.has_3d, m.depth, None, None, SIZE), transferred) is transferred


def test_query_keypoints_move_with_the_parallax_of_the_map_keypoints_around_them():
    """A kiosk 15 px off H's plane: the map keypoints on it, placed in the query by their 3D points,
    show H's error there, and the query keypoints among them move by it; elsewhere H stays."""
    from colmap_cd.kernel.change_masks import query_placed_by_neighbours
    H = ImageTransfer(np.eye(3))  # map_from_query
    kiosk = np.stack(np.meshgrid(np.arange(20.0, 60, 8), np.arange(20.0, 60, 8)), -1).reshape(-1, 2)
    wall = kiosk + [100.0, 0]
    map_kp = np.vstack([kiosk, wall])
    by_H = map_kp.copy()  # H puts every map keypoint at the same position in the query
    in_query = map_kp.copy()
    in_query[: len(kiosk)] -= [15.0, 0]  # but the kiosk's points project 15 px to the left
    query_kp = np.array([[30.0, 30], [130.0, 30], [190.0, 90]])  # among the kiosk's, the wall's, none
    transferred = H.points(query_kp)
    out = query_placed_by_neighbours(query_kp, transferred, map_kp, in_query, by_H, H, DetectOptions())
    np.testing.assert_allclose(out, [[45.0, 30], [130.0, 30], [190.0, 90]])
    from colmap_cd.kernel.change_masks import _grouped_median
    counts = np.array([3, 0, 4, 1])
    values = np.random.default_rng(0).normal(size=(8, 2))
    expected = [np.median(values[a:b], axis=0) if b > a else [np.nan] * 2 for a, b in [(0, 3), (3, 3), (3, 7), (7, 8)]]
    np.testing.assert_allclose(_grouped_median(values, counts), expected)
    # Without map keypoints placed by their points nothing moves.
    assert query_placed_by_neighbours(query_kp, transferred, map_kp, by_H, by_H, H, DetectOptions()) is transferred


def test_the_default_test_beats_the_papers_detected_test_on_the_same_pairs(aligned_street, copy_workspace, street):
    """The guided descriptor test (default) against the paper's detected-keypoint test it
    replaced, on the same 40 pairs (map side, common area, pooled)."""
    scores = {}
    for match in ("guided", "detected"):
        ws = copy_workspace(aligned_street)
        with Store(ws.database) as s, s.transaction():
            keep = "SELECT pair_id FROM cd_pairs WHERE status = 'aligned' ORDER BY pair_id LIMIT 40"
            for table in ("cd_alignments", "cd_pairs"):
                s.conn.execute(f"DELETE FROM {table} WHERE pair_id NOT IN ({keep})")
        detect.main(ws, DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", match=match,
                                      num_workers=2, progress=False))
        scores[match] = evaluate_masks(ws, street / "gt" / "change_masks", "map").pooled["F1"]
    # Measured: 0.709 against 0.695 on these pairs (0.849 against 0.791 over all of them); on a
    # CPU without AVX 0.705 against 0.695.
    assert scores["guided"] >= 0.68 and scores["guided"] > scores["detected"], scores


def test_only_rejected_pairs_within_the_gates_are_probed(aligned_street, copy_workspace):
    """A rejected pair whose cameras stand further apart than the probes' gates was never
    expected to align: it is not probed (no cd_probes row, no votes)."""
    ws = copy_workspace(aligned_street)
    with Store(ws.database) as s, s.transaction():
        rejected = [r.pair_id for r in s.pairs("rejected")][:3]
        assert len(rejected) == 3
        others = f"SELECT pair_id FROM cd_pairs WHERE pair_id NOT IN ({','.join(map(str, rejected))})"
        for table in ("cd_alignments", "cd_pairs"):
            s.conn.execute(f"DELETE FROM {table} WHERE pair_id IN ({others})")
        s.conn.execute("UPDATE cd_pairs SET distance_m = 1.5 WHERE pair_id = ?", (rejected[0],))
    counts = detect.main(ws, DetectOptions(progress=False, num_workers=1))
    assert counts["rejected_pairs"] == counts["probed"] == 2
    with Store(ws.database, readonly=True) as s:
        probed = [p.pair_id for p in probes(s)]
        voted = {v.pair_id for v in votes(s)}
    assert probed == rejected[1:] and voted == set(rejected[1:])
    # Wider gates probe it too.
    counts = detect.main(ws, DetectOptions(progress=False, num_workers=1, probe_max_distance_m=2.0))
    with Store(ws.database, readonly=True) as s:
        assert [p.pair_id for p in probes(s)] == rejected


def test_a_query_met_only_in_probes_is_never_segmented(aligned_street, copy_workspace):
    """A probe reads the map image's segments and the query's grey levels only: a query whose
    pairs were all rejected is not segmented (no segmentation in the cache), one with an aligned
    pair is, and so is every map image of either kind of pair."""
    from colmap_cd.kernel.segmentation.visual import segment_backend
    from colmap_cd.stages.segmentation_cache import segment_cache
    ws = copy_workspace(aligned_street)
    with Store(ws.database) as s, s.transaction():
        aligned, rejected = s.pairs("aligned")[:4], s.pairs("rejected")
        with_aligned = {p.query_image_id for p in s.pairs("aligned")}
        probe_only = [p for p in rejected if p.query_image_id not in with_aligned][:2]
        assert len(probe_only) == 2
        kept = [p.pair_id for p in aligned + probe_only]
        others = f"SELECT pair_id FROM cd_pairs WHERE pair_id NOT IN ({','.join(map(str, kept))})"
        for table in ("cd_alignments", "cd_pairs"):
            s.conn.execute(f"DELETE FROM {table} WHERE pair_id IN ({others})")
    options = DetectOptions(progress=False, num_workers=1)
    counts = detect.main(ws, options)
    assert counts["detected"] == 4 and counts["probed"] == 2
    cache = segment_cache(ws.root, segment_backend(options.segments, options.superpixels), options.working_size)
    assert all(cache.has(p.query_image_id) and cache.has(p.map_image_id) for p in aligned)
    assert all(not cache.has(p.query_image_id) and cache.has(p.map_image_id) for p in probe_only)


def test_a_probe_keeps_the_map_side_mask_its_votes_were_read_from(detected_street):
    """A probed pair's changed segments are stored at the map photo's size (cd_probes.mask), and
    a tested keypoint's in_mask is that mask at the keypoint."""
    ws = detected_street
    with Store(ws.database, readonly=True) as s:
        rows = s.conn.execute("SELECT r.pair_id, p.map_image_id, r.mask FROM cd_probes r JOIN cd_pairs p"
                              " USING (pair_id) WHERE r.mask IS NOT NULL").fetchall()
        assert len(rows) >= 3
        images = s.images()
        marked = 0
        for pair_id, map_id, blob in rows:
            mask = decode_image(blob)
            photo = cv2.imread(str(ws.images / images[map_id].name), cv2.IMREAD_GRAYSCALE)
            assert mask.shape == photo.shape and set(np.unique(mask)) <= {0, 255}
            kp = s.keypoints(map_id)[:, :2]
            tested = [(k, in_mask) for k, state, _, in_mask in s.conn.execute(
                "SELECT point2D_idx, state, reason, in_mask FROM cd_feature_votes WHERE pair_id = ?", (pair_id,))
                if state != "ignored"]
            at = np.array([mask[int(kp[k, 1]), int(kp[k, 0])] > 0 for k, _ in tested])
            assert np.array_equal(at, np.array([bool(m) for _, m in tested]))
            marked += int(at.sum())
    assert marked > 0
