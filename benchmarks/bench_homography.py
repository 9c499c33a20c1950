"""5-DOF homography RANSAC (colmap_cd, vectorised numpy) against OpenCV's C++ 8-DOF
cv2.findHomography on the same 2,000 matches (50 % outliers, 1 px noise), same iteration
budget, in one run.

    python benchmarks/bench_homography.py [--results FILE.json]
"""

import time

import cv2
import harness
import numpy as np

from colmap_cd.kernel.homography import params_to_H, ransac_5dof, transfer

N, REPEATS = 2000, 7


def data(rng):
    q = np.column_stack([rng.uniform(0, 640, N), rng.uniform(0, 480, N)])
    t = transfer(params_to_H(np.array([0.92, 31.0, 0.97, -12.0, 2.0e-4])), q) + rng.normal(0, 1.0, (N, 2))
    outlier = rng.random(N) < 0.5
    t[outlier] = np.column_stack([rng.uniform(0, 640, outlier.sum()), rng.uniform(0, 480, outlier.sum())])
    return q, t


def best(fn):
    times, out = [], None
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def opencv_iterations(inlier_ratio, confidence, sample_size=4):
    """The iteration count OpenCV's RANSAC stops at (RANSACUpdateNumIters) for this ratio."""
    return int(np.ceil(np.log(1 - confidence) / np.log(1 - inlier_ratio ** sample_size)))


def main():
    args = harness.parse(harness.parser(__doc__))
    results = harness.Results(__file__, args)
    cv2.setNumThreads(1)
    q, t = data(np.random.default_rng(0))
    # OpenCV refuses confidence 1 and stops adaptively, so the shared budget is the count its
    # RANSAC stops at with confidence 1 - 1e-12 (computed as OpenCV does), given to the 5-DOF
    # RANSAC as a fixed number of hypotheses.
    conf = 1 - 1e-12
    t8, (H8, m8) = best(lambda: cv2.findHomography(q, t, cv2.RANSAC, 3.0, maxIters=100000, confidence=conf))
    budget = opencv_iterations(m8.mean(), conf)
    t5, r5 = best(lambda: ransac_5dof(q, t, 3.0, confidence=1.0, max_iterations=budget,
                                      min_iterations=budget, refine=False))
    t5r, r5r = best(lambda: ransac_5dof(q, t, 3.0, confidence=1.0, max_iterations=budget,
                                        min_iterations=budget, refine=True))
    t5a, r5a = best(lambda: ransac_5dof(q, t, 3.0))  # defaults: adaptive stopping, refinement
    t8a, (_, m8a) = best(lambda: cv2.findHomography(q, t, cv2.RANSAC, 3.0))
    t8u, (_, m8u) = best(lambda: cv2.findHomography(q, t, cv2.USAC_MAGSAC, 3.0))
    print(f"{N} matches, 50 % outliers, 1 px noise; best of {REPEATS} runs; one thread")
    table = results.table("estimators", [
        ("estimator", "estimator", "{}"), ("hypotheses", "hypotheses", "{}"), ("ms", "time (ms)", "{:.2f}"),
        ("vs_opencv", "time vs OpenCV RANSAC, same budget", "{:.2f}x"), ("inliers", "inliers", "{}")])
    rows = [
        ("cv2.findHomography RANSAC (8-DOF, C++)", budget, t8, int(m8.sum())),
        ("colmap_cd 5-DOF RANSAC, no refinement", r5.num_iterations, t5, int(r5.inliers.sum())),
        ("colmap_cd 5-DOF RANSAC + refinement", r5r.num_iterations, t5r, int(r5r.inliers.sum())),
        ("colmap_cd 5-DOF, default options (adaptive, confidence 0.999)", r5a.num_iterations, t5a,
         int(r5a.inliers.sum())),
        ("cv2.findHomography RANSAC, default options", "adaptive", t8a, int(m8a.sum())),
        ("cv2.findHomography USAC_MAGSAC, default options", "adaptive", t8u, int(m8u.sum())),
    ]
    for name, its, secs, inl in rows:
        table.add(estimator=name, hypotheses=its, ms=1000 * secs, vs_opencv=secs / t8, inliers=inl)
    results.write()


if __name__ == "__main__":
    main()
