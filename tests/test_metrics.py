"""Mask metrics against hand-computed confusion matrices."""

import numpy as np
import pytest

from colmap_cd.kernel.metrics import confusion, scores


def test_confusion_counts_pixels_by_truth_and_prediction():
    gt = np.array([[1, 1, 0, 0], [1, 0, 0, 0]], np.uint8) * 255
    pred = np.array([[1, 0, 1, 0], [1, 0, 0, 0]], np.uint8) * 255
    # truth change: 3 px (2 predicted), truth background: 5 px (1 predicted)
    np.testing.assert_array_equal(confusion(gt, pred), [[4, 1], [1, 2]])
    valid = np.ones_like(gt, bool)
    valid[0, 2] = False
    np.testing.assert_array_equal(confusion(gt, pred, valid), [[4, 0], [1, 2]])


def test_confusion_binarises_at_127_like_csnet():
    gt = np.array([[255, 255, 0, 0]], np.uint8)
    mean_mask = np.array([[128, 127, 200, 1]], np.uint8)  # e.g. a mean mask, 0-255
    np.testing.assert_array_equal(confusion(gt, mean_mask), [[1, 1], [1, 1]])


def test_scores_hand_computed():
    p = np.array([[4, 1], [1, 2]])
    s = scores(p)
    iou_bg = 4 / (5 + 5 - 4)  # p00 / (s0 + col0 - p00)
    iou_ch = 2 / (3 + 3 - 2)
    assert s["mIOU"] == pytest.approx((iou_bg + iou_ch) / 2)
    assert s["fwIOU"] == pytest.approx((5 * iou_bg + 3 * iou_ch) / 8)
    assert s["F1"] == pytest.approx(2 * 2 / (2 * 2 + 1 + 1))
    assert s["precision"] == pytest.approx(2 / 3) and s["recall"] == pytest.approx(2 / 3)


def test_perfect_and_empty_cases():
    assert scores(np.array([[10, 0], [0, 5]])) == {"fwIOU": 1.0, "mIOU": 1.0, "F1": 1.0,
                                                   "precision": 1.0, "recall": 1.0}
    only_background = scores(np.array([[10, 0], [0, 0]]))
    assert only_background["mIOU"] == 1.0 and only_background["F1"] == 1.0
    all_wrong = scores(np.array([[0, 6], [4, 0]]))
    assert all_wrong["mIOU"] == 0.0 and all_wrong["F1"] == 0.0 and all_wrong["fwIOU"] == 0.0
