"""colmap-cd compare: the QMCHANGE kernel on two photos, without a workspace."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from colmap_cd.cli import main
from colmap_cd.db.store import Store
from colmap_cd.kernel.metrics import confusion, scores
from colmap_cd.stages.detect import aligned_pairs_with_H
from colmap_cd.tools.compare import compare_images, compare_options, image_difference

TSUNAMI = Path(__file__).resolve().parents[2] / "shared" / "data" / "tsunami_dev"


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _changed_pair(street, aligned_street):
    """(map image path, query image path, GT mask of the map image) of the aligned pair with
    first aligned pair whose map image has at least 10 % changed pixels."""
    with Store(aligned_street.database, readonly=True) as store:
        names = {i: n for n, i in store.image_ids_by_name().items()}
        aligned = aligned_pairs_with_H(store)
    for _, query_id, map_id, _ in aligned:
        gt = cv2.imread(str(street / "gt" / "change_masks" / Path(names[map_id]).with_suffix(".png")), 0)
        if (gt > 127).mean() > 0.10:
            return (street / "map" / "images" / names[map_id], street / "queries" / "images" / names[query_id], gt)
    raise AssertionError("no aligned pair looks at a change")


def test_compare_finds_the_change_between_a_map_image_and_a_query(street, aligned_street, tmp_path, capsys):
    map_image, query_image, gt = _changed_pair(street, aligned_street)
    out, overlay = tmp_path / "mask.png", tmp_path / "overlay.jpg"
    code, text, err = _run(capsys, "compare", map_image, query_image, "--out", out, "--overlay", overlay,
                           "--semantics", f"labels:{street / 'gt' / 'semantics'}", "--quiet")
    assert code == 0, err
    assert "inliers" in text and "identity" not in text  # aligned by QMALIGN, not assumed
    mask = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert mask.shape == gt.shape and set(np.unique(mask)) <= {0, 255}
    assert cv2.imread(str(overlay)).shape[:2] == gt.shape
    f1 = scores(confusion(gt, mask))["F1"]
    every_pixel = scores(confusion(gt, np.full_like(gt, 255)))["F1"]
    # Measured on seed 0: F1 0.762 against 0.249 for every pixel marked.
    assert f1 > 0.71 and f1 > every_pixel + 0.45, (f1, every_pixel)


def test_an_image_against_itself_has_no_change(street):
    image = cv2.imread(str(sorted((street / "map" / "images").iterdir())[0]))
    for match in ("guided", "detected"):
        result = compare_images(image, image, compare_options(match=match), align="identity")
        assert result.num_changed == (0, 0) and not result.mask.any(), match


@pytest.mark.skipif(not TSUNAMI.is_dir(), reason="the TSUNAMI dev pairs are not beside the repository")
def test_real_street_pairs_beat_image_differencing_and_all_changed():
    """On the real TSUNAMI pairs the guided test gives better masks than the detected-keypoint test,
    than every pixel changed, and than image differencing at its best threshold on these pairs."""
    totals = {"guided": np.zeros((2, 2), np.int64), "detected": np.zeros((2, 2), np.int64)}
    gts, diffs = [], []
    for path in sorted((TSUNAMI / "t0").glob("*.jpg")):
        a, b = cv2.imread(str(path)), cv2.imread(str(TSUNAMI / "t1" / path.name))
        gt = cv2.imread(str(TSUNAMI / "mask" / path.with_suffix(".png").name), 0)
        for match in totals:
            totals[match] += confusion(gt, compare_images(a, b, compare_options(match=match), align="identity").mask)
        gts.append(gt)
        diffs.append(image_difference(a, b))
    guided, detected = (scores(totals[m])["F1"] for m in ("guided", "detected"))
    every_pixel = scores(sum(confusion(gt, np.full_like(gt, 255)) for gt in gts))["F1"]
    differencing = max(
        scores(sum(confusion(gt, np.where(d > t, 255, 0).astype(np.uint8)) for gt, d in zip(gts, diffs)))["F1"]
        for t in np.arange(0.0, 2.01, 0.1))
    assert guided > max(every_pixel, differencing) + 0.05, (guided, every_pixel, differencing)
    assert guided > detected + 0.1, (guided, detected)


def _swap_f1(a, b, align):
    """F1 of compare(A, B)'s mask against compare(B, A)'s warped into A, over the common area,
    with both results."""
    ab, ba = compare_images(a, b, align=align), compare_images(b, a, align=align)
    h, w = a.shape[:2]
    back = cv2.warpPerspective(ba.mask, ab.a_from_b, (w, h), flags=cv2.INTER_NEAREST)
    common = cv2.warpPerspective(np.full(b.shape[:2], 255, np.uint8), ab.a_from_b, (w, h),
                                 flags=cv2.INTER_NEAREST) > 0
    return scores(confusion(ab.mask, back, common))["F1"], ab, back, common


def test_the_same_masks_whichever_image_comes_first(street, aligned_street):
    """A pair and its swap: each side's votes and segments are judged the same way round, and the
    combined masks take both sides', so the two masks agree (F1 >= 0.9) and score alike."""
    map_image, query_image, gt = _changed_pair(street, aligned_street)
    a, b = cv2.imread(str(map_image)), cv2.imread(str(query_image))
    f1, ab, back, common = _swap_f1(a, b, "auto")
    assert ab.alignment in ("5dof", "8dof")
    assert f1 >= 0.9, f1
    one, other = (scores(confusion(gt, m, common))["F1"] for m in (ab.mask, back))
    assert one > 0.7 and other > 0.7, (one, other)  # measured: 0.750 and 0.768


@pytest.mark.skipif(not TSUNAMI.is_dir(), reason="the TSUNAMI dev pairs are not beside the repository")
def test_a_real_pair_gives_the_same_mask_whichever_image_comes_first():
    path = sorted((TSUNAMI / "t0").glob("*.jpg"))[0]
    a, b = cv2.imread(str(path)), cv2.imread(str(TSUNAMI / "t1" / path.name))
    f1, ab, _, _ = _swap_f1(a, b, "identity")
    assert ab.mask.any() and f1 >= 0.9, f1


def test_bad_input_is_one_line_exit_2_and_writes_nothing(street, tmp_path, capsys):
    images = sorted((street / "map" / "images").iterdir())
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"\xff\xd8 not a jpeg")
    out = tmp_path / "mask.png"
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((480, 640, 3), np.uint8))
    cases = {
        "missing image": ([tmp_path / "nope.jpg", images[0], "--out", out], "no such image"),
        "corrupt image": ([corrupt, images[0], "--out", out], "not a readable image"),
        "no such output folder": ([images[0], images[1], "--out", tmp_path / "no" / "m.png"], "no such output folder"),
        "does not align": ([images[0], blank, "--out", out], "--align identity"),
        "unknown class": ([images[0], images[1], "--out", out, "--exclude", "skyy"], "unknown ADE20K"),
    }
    for case, (argv, message) in cases.items():
        code, _, err = _run(capsys, "compare", *argv, "--quiet")
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (case, err)
        assert not out.exists(), case
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_a_sparsely_voted_segment_is_not_judged_under_the_density_rule():
    """A wide segment with a few changed votes (a sky with clouds) changes without the rule and not
    with it; a small densely voted changed segment changes either way."""
    from colmap_cd.kernel.change_masks import changed_area
    from colmap_cd.kernel.pair_inputs import DetectOptions

    segments = np.zeros((300, 400), np.int32)
    segments[:50, :50] = 1  # 2,500 px against the wide segment's 117,500
    rng = np.random.default_rng(0)
    wide = np.column_stack([rng.uniform(100, 400, 12), rng.uniform(60, 300, 12)])
    small = np.column_stack([rng.uniform(0, 50, 30), rng.uniform(0, 50, 30)])
    points, changed = np.vstack([wide, small]), np.ones(42, bool)
    for density, wide_changes in ((0.0, True), (0.5, False)):
        area = changed_area((400, 300), points, changed, segments, DetectOptions(segment_min_density=density))
        assert area[:50, :50].all(), density
        assert area[100:, 100:].all() == wide_changes and area[100:, 100:].any() == wide_changes, density


def test_smoothed_votes_judge_a_segment_by_the_votes_over_its_pixels():
    """With vote_blur_px a segment is changed when the changed share of the smoothed votes,
    averaged over its pixels, is above the ratio: a densely voted changed segment is; a wide one
    with a few changed votes is not (its pixels far from them are sparse, so 0); a densely voted
    segment whose votes are mostly unchanged is not either."""
    from colmap_cd.kernel.change_masks import changed_area
    from colmap_cd.kernel.pair_inputs import DetectOptions

    segments = np.zeros((300, 400), np.int32)
    segments[:60, :60], segments[:60, 300:360] = 1, 2
    rng = np.random.default_rng(0)
    wide = np.column_stack([rng.uniform(100, 400, 12), rng.uniform(80, 300, 12)])
    changed_segment = np.column_stack([rng.uniform(0, 60, 60), rng.uniform(0, 60, 60)])
    kept_segment = np.column_stack([rng.uniform(300, 360, 60), rng.uniform(0, 60, 60)])
    points = np.vstack([wide, changed_segment, kept_segment])
    changed = np.concatenate([np.ones(72, bool), np.arange(60) % 4 == 0])  # a quarter of the kept segment's
    options = DetectOptions(vote_blur_px=7.0, segment_min_density=0.3, segment_change_ratio=0.55)
    area = changed_area((400, 300), points, changed, segments, options)
    assert area[:60, :60].all()
    assert not area[:60, 300:360].any()
    assert not area[100:, 100:].any()
    # The segment's own counts (the rule without the blur) mark the wide segment: 12 of 12 changed.
    assert changed_area((400, 300), points, changed, segments, DetectOptions(min_segment_votes=10))[100:, 100:].all()


def test_segment_scales_are_numbers_from_the_command_line(street, tmp_path, capsys):
    image = sorted((street / "map" / "images").iterdir())[0]
    out = tmp_path / "mask.png"
    code, _, err = _run(capsys, "compare", image, image, "--out", out, "--align", "identity",
                        "--segment-scales", "100,1600", "--quiet")
    assert code == 0, err
    assert not cv2.imread(str(out), cv2.IMREAD_GRAYSCALE).any()
    code, _, err = _run(capsys, "compare", image, image, "--out", tmp_path / "bad.png", "--align", "identity",
                        "--segment-scales", "100,big", "--quiet")
    assert code == 2 and "segment" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "bad.png").exists()
