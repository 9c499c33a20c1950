"""The alignment of one image pair by a homography (QMALIGN's kernel): mutual k=2 SIFT matches
with the ratio test, an epipolar filter, then the 5-DOF homography RANSAC (with refinement) and
OpenCV's 8-DOF one; ``auto`` keeps whichever has more inliers. Arrays in, a ``PairAlignment`` out
(H maps query pixels to map pixels); the align stage and ``compare`` both call it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_cd.kernel.homography import RansacResult, ransac_5dof, ransac_8dof, transfer
from colmap_cd.kernel.matching import epipolar_inliers, mutual_ratio_matches
from colmap_cd.options import StageOptions, option

MODELS = ("auto", "5dof", "8dof")


@dataclass
class AlignOptions(StageOptions):
    model: str = option("auto", "homography model: 5dof (the paper's), 8dof (OpenCV's), or auto, the one with "
                        "more inliers", choices=MODELS)
    min_inliers: int = option(80, "inliers a pair needs to be aligned; fewer: rejected")
    ratio: float = option(0.8, "Lowe's ratio test of the mutual SIFT matches")
    max_error_px: float = option(3.0, "homography inlier threshold", unit="px")
    epipolar_max_error_px: float = option(3.0, "epipolar filter's threshold before the homography", unit="px")
    max_iterations: int = option(10000, "RANSAC iterations at most")
    confidence: float = option(0.999, "RANSAC confidence")
    refine: bool = option(True, "refine the 5-DOF homography on its inliers")
    # A homography fitted on a small patch extrapolates poorly over the rest of the common area.
    min_inlier_spread: float = option(0.12, "the inliers' standard deviation must reach this share of the map "
                                      "image's width and height; 0: no check")

    def check(self):
        self.require("model", self.model in MODELS, f"must be one of {', '.join(MODELS)}")
        self.require("min_inliers", self.min_inliers >= 4, "must be at least 4")
        self.require("ratio", 0 < self.ratio <= 1, "must be in (0, 1]")
        self.require("max_error_px", self.max_error_px > 0, "must be positive")
        self.require("confidence", 0 < self.confidence < 1, "must be in (0, 1)")
        self.require("min_inlier_spread", 0 <= self.min_inlier_spread < 1, "must be in [0, 1)")


@dataclass
class PairAlignment:
    """The outcome of one pair. H maps query (pinhole) pixels to map (pinhole) pixels."""

    status: str  # aligned / rejected
    reason: str | None = None
    model: str | None = None
    H: np.ndarray | None = None
    num_matches: int = 0
    num_epipolar: int = 0
    num_inliers: int = 0
    num_inliers_initial: int = 0  # 5-DOF before refinement (8-DOF: as found)
    inliers_5dof: int | None = None
    inliers_8dof: int | None = None
    sigma_x: float | None = None
    sigma_y: float | None = None
    rmse_px: float | None = None


def align_features(kp_query: np.ndarray, desc_query: np.ndarray, kp_map: np.ndarray,
                   desc_map: np.ndarray, options: AlignOptions, centre_query=(0.0, 0.0),
                   centre_map=(0.0, 0.0), map_size=None) -> PairAlignment:
    """Align one pair from its keypoints (N, >=2) / (M, >=2) pixels and descriptors.
    centre_query / centre_map: the principal points (the 5-DOF model's origin); map_size
    (width, height) of the map image, for the inlier spread check (None: no check)."""
    if len(kp_query) == 0 or len(kp_map) == 0:
        return PairAlignment("rejected", "an image has no keypoints")
    matches, _ = mutual_ratio_matches(desc_query, desc_map, options.ratio)
    if len(matches) < 3:
        return PairAlignment("rejected", f"too few matches ({len(matches)} < 3)", num_matches=len(matches))
    pq = np.asarray(kp_query[matches[:, 0], :2], np.float64)
    pm = np.asarray(kp_map[matches[:, 1], :2], np.float64)
    epi = epipolar_inliers(pq, pm, options.epipolar_max_error_px, options.confidence, options.max_iterations)
    result = PairAlignment("rejected", num_matches=len(matches), num_epipolar=int(epi.sum()))
    if epi.sum() < 3:
        result.reason = f"epipolar filter kept {int(epi.sum())} of {len(matches)} matches"
        return result
    pq, pm = pq[epi], pm[epi]
    candidates: dict[str, RansacResult] = {}
    if options.model in ("auto", "5dof"):
        candidates["5dof"] = ransac_5dof(pq, pm, options.max_error_px, options.confidence,
                                         options.max_iterations, refine=options.refine,
                                         centre_query=centre_query, centre_target=centre_map)
        result.inliers_5dof = int(candidates["5dof"].inliers.sum())
    if options.model in ("auto", "8dof"):
        candidates["8dof"] = ransac_8dof(pq, pm, options.max_error_px, options.confidence,
                                         options.max_iterations)
        result.inliers_8dof = int(candidates["8dof"].inliers.sum())
    found = {k: r for k, r in candidates.items() if r.H is not None}
    if not found:
        result.reason = "no homography found (degenerate matches)"
        return result
    # More inliers wins (the paper's rule); a tie goes to 5-DOF, the model with fewer
    # parameters, which extrapolates better from the same support.
    model = max(found, key=lambda k: (found[k].inliers.sum(), k == "5dof"))
    best = found[model]
    inliers = best.inliers
    result.model, result.H = model, best.H
    result.num_inliers, result.num_inliers_initial = int(inliers.sum()), best.num_inliers_initial
    if result.num_inliers < options.min_inliers:
        result.reason = f"too few inliers ({result.num_inliers} < {options.min_inliers}, {model})"
        result.H = None
        return result
    result.sigma_x, result.sigma_y = (float(s) for s in pm[inliers].std(axis=0))
    result.rmse_px = _rmse(best.H, pq[inliers], pm[inliers])
    if map_size is not None and options.min_inlier_spread > 0:
        min_x, min_y = options.min_inlier_spread * map_size[0], options.min_inlier_spread * map_size[1]
        if result.sigma_x < min_x or result.sigma_y < min_y:
            result.reason = (f"inliers too concentrated (sigma {result.sigma_x:.0f} x {result.sigma_y:.0f} px"
                             f" < {min_x:.0f} x {min_y:.0f} px, {model})")
            result.H = None
            return result
    result.status = "aligned"
    return result


def _rmse(H, query, target) -> float:
    return float(np.sqrt(np.mean(np.sum((transfer(H, query) - target) ** 2, axis=1)))) if len(query) else np.inf
