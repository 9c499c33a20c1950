"""5-DOF solver and RANSAC, and the 8-DOF wrapper, on correspondences made from known models."""

import numpy as np
import pytest

from colmap_cd.kernel.homography import fit_5dof, params_to_H, ransac_5dof, ransac_8dof, transfer

TRUE = np.array([0.92, 31.0, 0.97, -12.0, 2.0e-4])  # a, b, c, d, e


def _points(rng, n):
    return np.column_stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n)])


def test_exact_parameters_from_noiseless_correspondences():
    rng = np.random.default_rng(0)
    H = params_to_H(TRUE)
    for n in (3, 4, 50):
        q = _points(rng, n)
        fitted = fit_5dof(q, transfer(H, q))
        np.testing.assert_allclose(fitted, TRUE, rtol=1e-8, atol=1e-8)


def test_vertical_lines_stay_vertical():
    q = np.array([[100.0, 0.0], [100.0, 240.0], [100.0, 480.0]])
    u = transfer(params_to_H(TRUE), q)[:, 0]
    assert np.ptp(u) < 1e-9


@pytest.mark.parametrize("degenerate", ["too few", "same x", "repeated point"])
def test_degenerate_input_gives_no_model(degenerate):
    if degenerate == "too few":
        q = np.array([[1.0, 2.0], [3.0, 4.0]])
    elif degenerate == "same x":
        q = np.array([[10.0, 2.0], [10.0, 40.0], [10.0, 400.0]])
    else:
        q = np.array([[10.0, 2.0], [10.0, 2.0], [10.0, 2.0]])
    t = transfer(params_to_H(TRUE), q)
    assert fit_5dof(q, t) is None
    result = ransac_5dof(q, t)
    assert result.H is None and not result.inliers.any()


def test_ransac_recovers_the_model_with_half_outliers_and_noise():
    rng = np.random.default_rng(1)
    n = 2000
    q = _points(rng, n)
    t = transfer(params_to_H(TRUE), q) + rng.normal(0, 1.0, (n, 2))
    outlier = rng.random(n) < 0.5
    t[outlier] = _points(rng, int(outlier.sum()))
    result = ransac_5dof(q, t, max_error_px=3.0)
    assert result.H is not None
    found = result.inliers
    assert (found & ~outlier).sum() / (~outlier).sum() > 0.95  # recall of true inliers
    assert (found & outlier).sum() < 0.01 * n  # few outliers accepted (they land near by chance)
    assert result.num_inliers_initial <= found.sum()
    grid = _points(rng, 200)
    err = np.linalg.norm(transfer(result.H, grid) - transfer(params_to_H(TRUE), grid), axis=1)
    assert np.median(err) < 0.5


def test_refinement_improves_the_fit():
    rng = np.random.default_rng(2)
    q = _points(rng, 400)
    t = transfer(params_to_H(TRUE), q) + rng.normal(0, 1.5, (400, 2))
    coarse = ransac_5dof(q, t, refine=False, seed=3)
    refined = ransac_5dof(q, t, refine=True, seed=3)
    assert coarse.num_inliers_initial == refined.num_inliers_initial

    def msac(H):
        return np.minimum(np.sum((transfer(H, q) - t) ** 2, axis=1), 9.0).sum()
    assert msac(refined.H) < msac(coarse.H)
    grid = _points(rng, 200)
    truth = transfer(params_to_H(TRUE), grid)
    err = [np.median(np.linalg.norm(transfer(r.H, grid) - truth, axis=1)) for r in (coarse, refined)]
    assert err[1] < err[0]


def test_polish_reaches_scipys_least_squares_minimum():
    """The Levenberg-Marquardt polish lands where MINPACK's (scipy's least_squares, which it
    replaced) does, from a minimal sample's fit to noisy matches with a strong projective term."""
    from scipy.optimize import least_squares

    from colmap_cd.kernel.homography import _polish, _transfer_jacobian, _transfer_residuals
    rng = np.random.default_rng(4)
    truth = np.array([0.9, 20.0, 1.1, -8.0, 8.0e-4])
    q = _points(rng, 300) - [320.0, 240.0]
    t = transfer(params_to_H(truth), q) + rng.normal(0, 2.0, (300, 2))
    start = fit_5dof(q[:3], t[:3])
    args = (q[:, 0], q[:, 1], t[:, 0], t[:, 1])
    polished = _polish(start, *args)
    reference = least_squares(_transfer_residuals, start, jac=lambda p, *a: _transfer_jacobian(p, *a[:2]),
                              args=args, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14).x
    assert not np.allclose(polished, start)
    np.testing.assert_allclose(transfer(params_to_H(polished), q), transfer(params_to_H(reference), q), atol=1e-6)
    gradient = _transfer_jacobian(polished, *args[:2]).T @ _transfer_residuals(polished, *args)
    assert np.abs(gradient).max() < 1e-6 * np.abs(_transfer_jacobian(start, *args[:2]).T
                                                @ _transfer_residuals(start, *args)).max()


def test_principal_point_centred_model_maps_pixels_to_pixels():
    """Fitted on centred coordinates, the returned H still maps pixels to pixels."""
    rng = np.random.default_rng(5)
    Hc = params_to_H(TRUE)
    c_q, c_t = np.array([320.0, 240.0]), np.array([310.0, 250.0])
    q = _points(rng, 300)
    t = transfer(Hc, q - c_q) + c_t
    result = ransac_5dof(q, t, centre_query=c_q, centre_target=c_t)
    assert result.inliers.all()
    np.testing.assert_allclose(transfer(result.H, q), t, atol=1e-6)


def test_tilted_homography_is_won_by_8dof():
    rng = np.random.default_rng(4)
    H = np.array([[0.95, 0.08, 20.0], [-0.06, 1.02, 15.0], [1e-4, 2e-4, 1.0]])  # roll and tilt
    q = _points(rng, 600)
    t = transfer(H, q) + rng.normal(0, 0.5, (600, 2))
    five = ransac_5dof(q, t)
    eight = ransac_8dof(q, t)
    assert eight.inliers.sum() > 0.95 * 600
    assert eight.inliers.sum() > five.inliers.sum() + 100


def _synthetic_pair(H, rng, n=600, outliers=0.3):
    """Keypoints and SIFT-like descriptors of a query and a map image related by H."""
    q = _points(rng, n)
    m = transfer(H, q) + rng.normal(0, 0.5, (n, 2))
    desc_q = rng.integers(0, 120, (n, 128)).astype(np.uint8)
    desc_m = np.clip(desc_q.astype(int) + rng.integers(-3, 4, (n, 128)), 0, 255).astype(np.uint8)
    bad = rng.random(n) < outliers
    m[bad] = _points(rng, int(bad.sum()))
    return q, desc_q, m, desc_m


@pytest.mark.parametrize("kind, expected", [("tilted", "8dof"), ("upright", "5dof")])
def test_auto_keeps_the_model_with_more_inliers(kind, expected):
    from colmap_cd.kernel.alignment import AlignOptions, align_features
    rng = np.random.default_rng(7)
    if kind == "tilted":
        H = np.array([[0.95, 0.08, 20.0], [-0.06, 1.02, 15.0], [1e-4, 2e-4, 1.0]])
    else:
        H = params_to_H(TRUE)
    q, dq, m, dm = _synthetic_pair(H, rng)
    result = align_features(q, dq, m, dm, AlignOptions(model="auto"), map_size=(640, 480))
    assert result.status == "aligned" and result.model == expected
    assert result.num_inliers == max(result.inliers_5dof, result.inliers_8dof)
    if kind == "tilted":
        assert result.inliers_8dof > result.inliers_5dof + 50
