"""Homographies between a query and a map image: the paper's 5-DOF model with RANSAC and
refinement, and OpenCV's 8-DOF estimator.

The 5-DOF model keeps vertical lines vertical (upright cameras, mostly yaw between them):

    u = (a x + b) / (e x + 1),   v = (c y + d) / (e x + 1),
    H' = [[a, 0, b], [0, c, d], [e, 0, 1]]

mapping query coordinates (x, y) to map coordinates (u, v). Multiplying out gives linear
equations
    a x + b - e x u = u,   c y + d - e x v = v,
solved in the least-squares sense from >= 3 correspondences. (The supplementary's printed
matrix has -y v in the e column of the v rows; -x v is what its equation implies.)

The model is exact for level cameras only when y and v are measured from the principal point
(a plane seen by two level cameras gives v - cy = (y - cy) / (e x + 1); in top-left pixel
coordinates an x term appears in v's numerator). So coordinates are taken relative to each
image's principal point, and the returned H maps pixels to pixels:
H = T_map^-1 H' T_query with T a shift by minus the principal point.

All points are (N, 2) float arrays in COLMAP's pixel convention; H is (3, 3) float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_SAMPLE_5DOF = 3


@dataclass
class RansacResult:
    H: np.ndarray | None  # (3, 3) or None when no model was found
    inliers: np.ndarray  # (N,) bool
    num_inliers_initial: int  # before refinement (equal to the final count for 8-DOF)
    num_iterations: int


def params_to_H(p: np.ndarray) -> np.ndarray:
    """(..., 5) parameters a, b, c, d, e -> (..., 3, 3) homographies."""
    p = np.asarray(p, dtype=np.float64)
    H = np.zeros(p.shape[:-1] + (3, 3))
    H[..., 0, 0], H[..., 0, 2] = p[..., 0], p[..., 1]
    H[..., 1, 1], H[..., 1, 2] = p[..., 2], p[..., 3]
    H[..., 2, 0], H[..., 2, 2] = p[..., 4], 1.0
    return H


def transfer(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (3, 3) H to (N, 2) points -> (N, 2); points mapped to infinity give inf."""
    p = np.asarray(points, dtype=np.float64)
    h = p @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = h[:, :2] / h[:, 2:3]
    out[~np.isfinite(out)] = np.inf
    return out


def footprint(H: np.ndarray, source_size, target_size) -> np.ndarray:
    """(h, w) bool: where the source image's rectangle of size (w', h') lands in the target
    image of size (w, h) under H (target_from_source)."""
    w, h = source_size
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    # Densify the edges: a homography maps straight lines to straight lines, but corners
    # behind the camera would not; points along the edges keep the polygon sane.
    t = np.linspace(0, 1, 16, endpoint=False)[:, None]
    edge = np.concatenate([corners[i] + t * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])
    hom = edge @ H[:, :2].T + H[:, 2]
    front = hom[:, 2] > 0
    out = np.zeros((target_size[1], target_size[0]), np.uint8)
    if front.sum() < 3:
        return out.astype(bool)
    pts = hom[front, :2] / hom[front, 2:3]
    pts = np.clip(pts, -1e4, 1e4)
    # COLMAP pixel centres are at +0.5: shift to OpenCV's integer-centred raster.
    cv2.fillPoly(out, [np.round((pts - 0.5) * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return out.astype(bool)


def warp_image(image: np.ndarray, target_from_source: np.ndarray, target_size, nearest: bool = False) -> np.ndarray:
    """Warp a source image (h', w'[, c]) into the target image's raster of size (w, h) by H in
    COLMAP pixel coordinates; pixels with no source are 0. nearest: nearest-neighbour
    sampling (masks, labels) instead of bilinear."""
    # COLMAP pixel coordinates are OpenCV's + 0.5: conjugate H into OpenCV's raster.
    shift = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    H = np.linalg.inv(shift) @ target_from_source @ shift
    return cv2.warpPerspective(image, H, tuple(int(v) for v in target_size),
                               flags=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)


def _scale(query: np.ndarray, target: np.ndarray) -> float:
    """One scale for every coordinate: shifts would break the 5-DOF form in v."""
    s = float(np.abs(np.concatenate([query, target])).max()) if len(query) else 1.0
    return s if s > 0 else 1.0


def _design(x, y, u, v):
    """Stacked linear system of the 5-DOF model for (..., N) coordinates:
    A (..., 2N, 5), b (..., 2N)."""
    zero, one = np.zeros_like(x), np.ones_like(x)
    rows_u = np.stack([x, one, zero, zero, -x * u], axis=-1)
    rows_v = np.stack([zero, zero, y, one, -x * v], axis=-1)
    return np.concatenate([rows_u, rows_v], axis=-2), np.concatenate([u, v], axis=-1)


def centred_to_pixels(H_centred: np.ndarray, centre_query, centre_target) -> np.ndarray:
    """H' on principal-point-centred coordinates -> H on pixels (normalised, H[2, 2] = 1)."""
    Tq = np.array([[1, 0, -centre_query[0]], [0, 1, -centre_query[1]], [0, 0, 1.0]])
    Tt_inv = np.array([[1, 0, centre_target[0]], [0, 1, centre_target[1]], [0, 0, 1.0]])
    H = Tt_inv @ H_centred @ Tq
    return H / H[2, 2]


def fit_5dof(query: np.ndarray, target: np.ndarray, centre_query=(0.0, 0.0),
             centre_target=(0.0, 0.0)) -> np.ndarray | None:
    """Least-squares 5-DOF parameters (a, b, c, d, e) of H' from >= 3 correspondences, in
    coordinates relative to the given centres; None when degenerate."""
    query = np.asarray(query, np.float64) - np.asarray(centre_query, np.float64)
    target = np.asarray(target, np.float64) - np.asarray(centre_target, np.float64)
    if len(query) < MIN_SAMPLE_5DOF:
        return None
    s = _scale(query, target)
    A, b = _design(query[:, 0] / s, query[:, 1] / s, target[:, 0] / s, target[:, 1] / s)
    p, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    if rank < 5:
        return None
    return _denormalise(p, s)


def _denormalise(p: np.ndarray, s: float) -> np.ndarray:
    """Parameters fitted on coordinates divided by s -> parameters for pixels."""
    p = np.array(p, dtype=np.float64)
    p[..., 1] *= s  # b
    p[..., 3] *= s  # d
    p[..., 4] /= s  # e
    return p


def _fit_batch(xq, yq, xt, yt):
    """Solve K minimal (or small) systems at once: inputs (K, n) -> params (K, 5), ok (K,)."""
    A, b = _design(xq, yq, xt, yt)
    At = np.swapaxes(A, -1, -2)
    AtA = At @ A
    Atb = (At @ b[..., None])[..., 0]
    # Well-posed systems have a normal matrix far from singular; collinear or repeated samples
    # do not. The check is relative to the matrix's own scale (coordinates are normalised).
    det = np.linalg.det(AtA)
    ok = np.abs(det) > 1e-12 * np.maximum(np.einsum("kii->k", AtA), 1e-30) ** 5
    params = np.zeros(A.shape[:-2] + (5,))
    if ok.any():
        params[ok] = np.linalg.solve(AtA[ok], Atb[ok][..., None])[..., 0]
    return params, ok


def _inlier_masks(params, xq, yq, xt, yt, thr2):
    """(K, N) bool: transfer error below the threshold for K hypotheses on N points; float32
    inputs, few temporaries (the RANSAC scoring loop)."""
    p = params.astype(np.float32)
    a, b, c, d, e = (p[:, i:i + 1] for i in range(5))
    w = e * xq[None]
    w += 1.0
    front = w > 0  # points sent behind the camera are never inliers
    # w = 0 (a point on the horizon of a hypothesis) gives inf and NaN below, masked by front.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        np.reciprocal(w, out=w)
        du = a * xq[None]
        du += b
        du *= w
        du -= xt[None]
        dv = c * yq[None]
        dv += d
        dv *= w
        dv -= yt[None]
        du *= du
        dv *= dv
        du += dv
    return (du < np.float32(thr2)) & front


def _squared_errors(params, xq, yq, xt, yt):
    """Transfer errors of K hypotheses on N points: params (K, 5) -> (K, N)."""
    a, b, c, d, e = (params[:, i:i + 1] for i in range(5))
    w = e * xq[None] + 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        du = (a * xq[None] + b) / w - xt[None]
        dv = (c * yq[None] + d) / w - yt[None]
        err = du * du + dv * dv
    err[~np.isfinite(err) | (w <= 0)] = np.inf  # points sent behind the camera
    return err


def ransac_5dof(query: np.ndarray, target: np.ndarray, max_error_px: float = 3.0,
                confidence: float = 0.999, max_iterations: int = 10000, min_iterations: int = 100,
                batch: int = 128, refine: bool = True, seed: int = 0, centre_query=(0.0, 0.0),
                centre_target=(0.0, 0.0)) -> RansacResult:
    """RANSAC for the 5-DOF homography: hypotheses from 3-point samples are fitted and scored
    in batches (vectorised), the iteration count adapts to the best inlier ratio, and the best
    model is refined by re-fitting on its inliers until the inlier set stops growing.

    Args: query (N, 2), target (N, 2) matched pixels; max_error_px the inlier threshold on the
    transfer error in the target image; centre_query / centre_target the principal points the
    model's coordinates are relative to. The result's H maps pixels to pixels.
    """
    query = np.asarray(query, np.float64) - np.asarray(centre_query, np.float64)
    target = np.asarray(target, np.float64) - np.asarray(centre_target, np.float64)
    n = len(query)
    none = RansacResult(None, np.zeros(n, bool), 0, 0)
    if n < MIN_SAMPLE_5DOF:
        return none
    s = _scale(query, target)
    xq, yq, xt, yt = query[:, 0] / s, query[:, 1] / s, target[:, 0] / s, target[:, 1] / s
    thr2 = (max_error_px / s) ** 2
    # Scoring is the hot loop: float32 halves its memory traffic (coordinates are ~1 here).
    xq32, yq32, xt32, yt32 = (a.astype(np.float32) for a in (xq, yq, xt, yt))
    rng = np.random.default_rng(seed)
    best_count, best_params, best_inliers = 0, None, np.zeros(n, bool)
    needed, done = max_iterations, 0
    while done < min(needed, max_iterations) or done < min_iterations:
        k = min(batch, max_iterations - done)
        if k <= 0:
            break
        # Three distinct indices per hypothesis (sampling without replacement per row).
        idx = np.argsort(rng.random((k, n)), axis=1)[:, :MIN_SAMPLE_5DOF] if n <= 64 else \
            _distinct_triples(rng, n, k)
        params, ok = _fit_batch(xq[idx], yq[idx], xt[idx], yt[idx])
        done += k
        if not ok.any():
            continue
        params = params[ok]
        inliers = _inlier_masks(params, xq32, yq32, xt32, yt32, thr2)
        counts = inliers.sum(axis=1)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best_count, best_params, best_inliers = int(counts[j]), params[j], inliers[j]
            needed = _iterations_needed(best_count / n, confidence, MIN_SAMPLE_5DOF)
    if best_params is None or best_count < MIN_SAMPLE_5DOF:
        return RansacResult(None, np.zeros(n, bool), 0, done)
    initial = best_count
    if refine:
        best_params, best_inliers = _refine(best_params, best_inliers, xq, yq, xt, yt, thr2)
    H = centred_to_pixels(params_to_H(_denormalise(best_params, s)), centre_query, centre_target)
    return RansacResult(H, best_inliers, initial, done)


def _distinct_triples(rng, n, k):
    """(k, 3) index triples with distinct entries, drawn uniformly."""
    i = rng.integers(0, n, k)
    j = rng.integers(0, n - 1, k)
    j += j >= i
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    m = rng.integers(0, n - 2, k)
    m += m >= lo
    m += m >= hi
    return np.stack([i, j, m], axis=1)


def _refine(params, inliers, xq, yq, xt, yt, thr2, max_rounds: int = 20):
    """Re-fit on the inliers and re-score while the inlier set grows (the paper's
    refinement), then polish the parameters by Levenberg-Marquardt on the inliers' transfer
    error: the algebraic fit weights points unevenly and extrapolates worse."""
    for _ in range(max_rounds):
        p, ok = _fit_batch(xq[inliers][None], yq[inliers][None], xt[inliers][None], yt[inliers][None])
        if not ok[0]:
            break
        new = _squared_errors(p, xq, yq, xt, yt)[0] < thr2
        if new.sum() <= inliers.sum():
            break
        params, inliers = p[0], new
    polished = _polish(params, xq[inliers], yq[inliers], xt[inliers], yt[inliers])
    # Keep the polished model when its MSAC cost (squared errors truncated at the threshold,
    # over all matches) is lower: it may trade a borderline inlier for a better fit.
    err_old = _squared_errors(params[None], xq, yq, xt, yt)[0]
    err_new = _squared_errors(polished[None], xq, yq, xt, yt)[0]
    if np.minimum(err_new, thr2).sum() < np.minimum(err_old, thr2).sum():
        params, inliers = polished, err_new < thr2
    return params, inliers


def _transfer_residuals(p, xq, yq, xt, yt):
    """(2N,) transfer errors of the centred 5-DOF model p (5,) on N matches: u's, then v's."""
    w = p[4] * xq + 1.0
    return np.concatenate([(p[0] * xq + p[1]) / w - xt, (p[2] * yq + p[3]) / w - yt])


def _transfer_jacobian(p, xq, yq):
    """(2N, 5) derivatives of _transfer_residuals by (a, b, c, d, e)."""
    w = p[4] * xq + 1.0
    zero = np.zeros_like(xq)
    du = np.stack([xq / w, 1 / w, zero, zero, -(p[0] * xq + p[1]) * xq / w ** 2], axis=1)
    dv = np.stack([zero, zero, yq / w, 1 / w, -(p[2] * yq + p[3]) * xq / w ** 2], axis=1)
    return np.concatenate([du, dv])


# The polish stops when a step lowers the squared transfer error by less than this share, or moves
# the parameters by less than this share of their norm; without either within _POLISH_EVALUATIONS
# trial steps it keeps the RANSAC fit. It replaced scipy's least_squares (MINPACK's LM), whose
# import every align process paid; the comparison is in benchmarks/README.md, "Issue 35".
_POLISH_TOLERANCE = 1e-10
_POLISH_EVALUATIONS = 50


def _polish(params, xq, yq, xt, yt):
    """Minimise the transfer error sum over (a, b, c, d, e) by Levenberg-Marquardt (Marquardt's
    scaling of the damping by the normal matrix's diagonal)."""
    if len(xq) < MIN_SAMPLE_5DOF + 1:
        return params
    p = np.asarray(params, np.float64)
    r = _transfer_residuals(p, xq, yq, xt, yt)
    J = _transfer_jacobian(p, xq, yq)
    cost, normal, gradient = r @ r, J.T @ J, J.T @ r
    damping = 1e-3 * np.max(np.diag(normal))
    for _ in range(_POLISH_EVALUATIONS):
        try:
            step = np.linalg.solve(normal + damping * np.diag(np.maximum(np.diag(normal), 1e-30)), -gradient)
        except np.linalg.LinAlgError:
            return params
        trial = p + step
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            r = _transfer_residuals(trial, xq, yq, xt, yt)
            trial_cost = r @ r
        if not (np.isfinite(trial_cost) and trial_cost <= cost):
            damping *= 10.0
            continue
        converged = (cost - trial_cost <= _POLISH_TOLERANCE * cost
                     or np.linalg.norm(step) <= _POLISH_TOLERANCE * (_POLISH_TOLERANCE + np.linalg.norm(trial)))
        p, cost = trial, trial_cost
        if converged:
            return p
        J = _transfer_jacobian(p, xq, yq)
        normal, gradient = J.T @ J, J.T @ r
        damping *= 0.1
    return params


def _iterations_needed(inlier_ratio: float, confidence: float, sample_size: int) -> int:
    """RANSAC's adaptive stopping: iterations for ``confidence`` of one all-inlier sample."""
    good = inlier_ratio ** sample_size
    if confidence >= 1.0 or good <= 0.0:
        return np.iinfo(np.int64).max  # never stop early
    if good >= 1.0:
        return 0
    return int(np.ceil(np.log(1 - confidence) / np.log(1 - good)))


def ransac_8dof(query: np.ndarray, target: np.ndarray, max_error_px: float = 3.0,
                confidence: float = 0.999, max_iterations: int = 10000,
                method: int = cv2.USAC_MAGSAC) -> RansacResult:
    """OpenCV's robust 8-DOF homography (USAC MAGSAC++ by default)."""
    n = len(query)
    if n < 4:
        return RansacResult(None, np.zeros(n, bool), 0, 0)
    try:
        H, mask = cv2.findHomography(np.asarray(query, np.float64), np.asarray(target, np.float64), method,
                                     max_error_px, maxIters=max_iterations, confidence=confidence)
    except cv2.error:  # OpenCV 5's USAC asserts on some degenerate sets instead of finding no model
        H = mask = None
    if H is None or mask is None:
        return RansacResult(None, np.zeros(n, bool), 0, max_iterations)
    H = H / H[2, 2]
    # Score with the same transfer-error threshold as the 5-DOF model, for a fair comparison.
    err = np.sum((transfer(H, query) - target) ** 2, axis=1)
    inliers = err < max_error_px ** 2
    return RansacResult(H, inliers, int(inliers.sum()), max_iterations)
