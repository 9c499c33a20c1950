"""colmap_cd's descriptor matching against the libraries': COLMAP's own SIFT matcher and OpenCV's
brute-force matcher, on the sample street's query-map pairs.

    python benchmarks/bench_matching.py [--work DIR] [--pairs 60] [--results FILE.json]

Builds (or reuses, under --work) the small street, ingests its queries and selects pairs, then
for the first --pairs pairs (the database's descriptors, as align reads them):
  1. mutual nearest neighbours with the ratio test (``matching.mutual_ratio_matches``, numpy)
     against ``pycolmap.FeatureMatcher`` (COLMAP's SIFT matcher: cross-check, ratio 0.8, max
     distance 0.7) and ``cv2.BFMatcher`` (k = 2 both ways, the same checks in numpy), one thread
     each and all threads: seconds per pair, matches, and matches shared with numpy's;
  2. the median nearest-neighbour distance of detect's ``--match detected`` test
     (``change_masks.median_nn_distance``, a dense product) against ``cv2.BFMatcher.knnMatch(k=1)`` and
     ``scipy.spatial.cKDTree``: seconds per pair and the largest difference of the result.
"""

import sys
import time

import cv2
import harness
import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.kernel.change_masks import median_nn_distance
from colmap_cd.kernel.matching import mutual_ratio_matches

RATIO = 0.8


def colmap_matcher(threads: int):
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = threads
    options.sift.max_ratio = RATIO
    matcher = pycolmap.FeatureMatcher.create(options, pycolmap.Device.cpu)

    def match(desc_query, desc_map):
        sift = pycolmap.FeatureExtractorType.SIFT
        return np.asarray(matcher.match(None, pycolmap.FeatureDescriptors(sift, desc_query), None,
                                        pycolmap.FeatureDescriptors(sift, desc_map)), np.int64).reshape(-1, 2)
    return match


def opencv_matcher(desc_query, desc_map):
    """Mutual best matches passing the ratio test both ways, from OpenCV's k = 2 brute force."""
    bf = cv2.BFMatcher(cv2.NORM_L2)
    q, m = desc_query.astype(np.float32), desc_map.astype(np.float32)

    def best(a, b):
        knn = bf.knnMatch(a, b, k=2)
        idx = np.array([k[0].trainIdx for k in knn])
        ok = np.array([k[0].distance < RATIO * k[1].distance for k in knn])
        return idx, ok
    fwd, fwd_ok = best(q, m)
    bwd, bwd_ok = best(m, q)
    i = np.nonzero(fwd_ok & bwd_ok[fwd] & (bwd[fwd] == np.arange(len(q))))[0]
    return np.column_stack([i, fwd[i]])


def timed(fn, items):
    start = time.perf_counter()
    out = [fn(*item) for item in items]
    return (time.perf_counter() - start) / len(items), out


def main():
    parser = harness.parser(__doc__)
    parser.add_argument("--pairs", type=int, default=60, metavar="N", help="pairs matched (default: 60)")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    with harness.work_folder(args.work, "colmap_cd_matching_") as work:
        street = harness.sample_street(work / "street_s0", seed=0)
        root = work / "ws_matching"
        ws = Workspace.at(root) if root.exists() else harness.sample_workspace(root, street, ("pairs",))
        with Store(ws.database, readonly=True) as store:
            chosen = sorted(store.pairs(), key=lambda p: p.pair_id)[:args.pairs]
            items = [(store.descriptors(p.query_image_id), store.descriptors(p.map_image_id)) for p in chosen]
        sizes = np.array([(len(a), len(b)) for a, b in items])
        print(f"{len(items)} pairs of the small street, {sizes[:, 0].mean():.0f} query x {sizes[:, 1].mean():.0f} "
              f"map descriptors on average")
        table = results.table("matchers", [
            ("matcher", "matcher", "{}"), ("threads", "threads", "{}"), ("seconds", "s per pair", "{:.4f}"),
            ("matches", "matches", "{}"), ("shared", "shared with numpy's", "{}")])
        reference = None
        for threads in (1, 0):
            with threadpool_limits(threads or None):
                cv2.setNumThreads(threads or -1)
                runs = [("colmap_cd mutual_ratio_matches (numpy, BLAS)",
                         lambda a, b: mutual_ratio_matches(a, b, RATIO)[0]),
                        ("pycolmap FeatureMatcher (COLMAP's SIFT matcher)", colmap_matcher(threads or -1)),
                        ("cv2.BFMatcher, k = 2 both ways", opencv_matcher)]
                for label, fn in runs:
                    seconds, out = timed(fn, items)
                    sets = [set(map(tuple, o.tolist())) for o in out]
                    reference = reference or sets
                    shared = sum(len(s & r) for s, r in zip(sets, reference))
                    table.add(matcher=label, threads=threads or "all", seconds=seconds, matches=sum(map(len, sets)),
                              shared=shared)
        nearest = results.table("nearest", [
            ("method", "median nearest-neighbour distance", "{}"), ("threads", "threads", "{}"),
            ("seconds", "s per pair", "{:.4f}"), ("difference", "largest difference", "{:.2g}")])
        for threads in (1, 0):
            with threadpool_limits(threads or None):
                cv2.setNumThreads(threads or -1)
                bf = cv2.BFMatcher(cv2.NORM_L2)
                runs = [("colmap_cd median_nn_distance (numpy, BLAS)", median_nn_distance),
                        ("cv2.BFMatcher.knnMatch(k = 1)", lambda a, b: float(np.median(
                            [k[0].distance for k in bf.knnMatch(a.astype(np.float32), b.astype(np.float32), k=1)]))),
                        ("scipy cKDTree (128-d)", lambda a, b: float(np.median(
                            cKDTree(b.astype(np.float32)).query(a.astype(np.float32), k=1,
                                                                workers=threads or -1)[0])))]
                values = None
                for label, fn in runs:
                    seconds, out = timed(fn, items)
                    values = values if values is not None else np.array(out)
                    error = np.abs(np.array(out) - values).max()
                    nearest.add(method=label, threads=threads or "all", seconds=seconds, difference=error)
    results.write()
    sys.exit(0)


if __name__ == "__main__":
    main()
