"""Mutual nearest-neighbour matching with the ratio test, against a direct reference."""

import numpy as np
import pytest

from colmap_cd.kernel import matching
from colmap_cd.kernel.matching import epipolar_inliers, mutual_ratio_matches


def _reference(a, b, ratio):
    d = np.sqrt(((a[:, None, :].astype(float) - b[None].astype(float)) ** 2).sum(-1))
    fwd = np.argsort(d, axis=1)
    bwd = np.argsort(d, axis=0)
    out = set()
    for i in range(len(a)):
        j, j2 = fwd[i, 0], fwd[i, 1]
        i1, i2 = bwd[0, j], bwd[1, j]
        if bwd[0, j] == i and d[i, j] < ratio * d[i, j2] and d[i1, j] < ratio * d[i2, j]:
            out.add((i, j))
    return out


@pytest.mark.parametrize("chunk", [2048, 7])
def test_matches_equal_the_reference(monkeypatch, chunk):
    monkeypatch.setattr(matching, "ROW_CHUNK", chunk)
    rng = np.random.default_rng(0)
    b = rng.integers(0, 255, (300, 128)).astype(np.uint8)
    a = rng.integers(0, 255, (250, 128)).astype(np.uint8)
    a[:120] = np.clip(b[50:170].astype(int) + rng.integers(-6, 7, (120, 128)), 0, 255)  # planted matches
    got, dist = mutual_ratio_matches(a, b, 0.8)
    assert {tuple(m) for m in got} == _reference(a, b, 0.8)
    assert len(got) >= 110
    np.testing.assert_allclose(dist, np.linalg.norm(a[got[:, 0]].astype(float) - b[got[:, 1]], axis=1), rtol=1e-4)


def test_too_few_descriptors():
    one = np.zeros((1, 128), np.uint8)
    many = np.zeros((5, 128), np.uint8)
    assert len(mutual_ratio_matches(one, many)[0]) == 0
    assert len(mutual_ratio_matches(many, one)[0]) == 0


def test_epipolar_filter_keeps_consistent_matches():
    rng = np.random.default_rng(1)
    K = np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]])
    X = np.column_stack([rng.uniform(-4, 4, 300), rng.uniform(-2, 2, 300), rng.uniform(6, 12, 300)])
    t = np.array([0.8, 0.0, 0.1])
    p1 = (X @ K.T)[:, :2] / X[:, 2:]
    X2 = X - t
    p2 = (X2 @ K.T)[:, :2] / X2[:, 2:]
    p2[:60] = rng.uniform(0, 480, (60, 2))
    keep = epipolar_inliers(p1, p2)
    assert keep[60:].mean() > 0.97 and keep[:60].mean() < 0.2
    assert not epipolar_inliers(p1[:7], p2[:7]).any()


# Eleven matches of a pair of the hard sample street (seed 0) with one keypoint repeated (SIFT
# gives a keypoint two orientations): OpenCV 5's USAC asserted on them instead of finding no model.
DEGENERATE_QUERY = np.array([[167.47, 212.22], [424.58, 85.64], [418.64, 100.2], [440.9, 71.03], [441.96, 88.51],
                             [122.86, 201.31], [417.1, 88.01], [417.1, 88.01], [452.63, 93.49], [419.32, 153.3],
                             [429.27, 89.44]])
DEGENERATE_MAP = np.array([[410.94, 222.89], [470.78, 69.16], [463.54, 82.12], [489.56, 48.19], [491.71, 66.92],
                           [246.58, 429.62], [462.69, 68.85], [462.69, 68.85], [502.98, 74.92], [464.68, 142.38],
                           [476.53, 71.48]])


def test_degenerate_matches_give_no_model_not_an_error():
    from colmap_cd.kernel.homography import ransac_8dof
    inliers = epipolar_inliers(DEGENERATE_QUERY, DEGENERATE_MAP)
    assert inliers.shape == (11,) and inliers.dtype == bool
    result = ransac_8dof(DEGENERATE_QUERY, DEGENERATE_MAP)
    assert result.inliers.shape == (11,)
