"""The evidence stage's fusion at city scale, against a brute-force fusion in the same run.

    python benchmarks/bench_evidence.py [--images 20000] [--votes 10000000] [--batches 5]

Synthetic arrays shaped like a city's map: ``--images`` map images of 2,000 keypoints each,
60 % of them on 3D points (a point seen by 4 images on average), and ``--votes`` judged votes
(map image, keypoint, changed, in the mask, of a rejected pair, batch), as ``cd_feature_votes``
holds them; the points spread over a street 10 m wide and 15 m high, 40 m of it per 100 map
images. Times, on one core: the votes' 3D points (``vote_points``), their log-likelihood ratios,
the fusion (``fuse``: per map image and per batch capped, batches chained), the states, and the points
without a state of their own taking their neighbours' (``from_neighbours``, a k-d tree); then
the same fusion by dictionaries and loops (``brute_force_fuse``). Exits 1 when the two differ.
"""

import sys
import time
from types import SimpleNamespace

import harness
import numpy as np

from colmap_cd.stages.evidence import (
    EvidenceOptions,
    brute_force_fuse,
    confidence_of,
    from_neighbours,
    fuse,
    states_of,
    vote_kinds,
    vote_points,
)

KEYPOINTS_PER_IMAGE = 2000


def synthetic_map(num_images: int, rng) -> SimpleNamespace:
    """image_ids, keypoint_offsets, point3D_ids, point_ids and point_xyz as MapGeometry holds them."""
    keypoints = num_images * KEYPOINTS_PER_IMAGE
    num_points = int(0.6 * keypoints / 4)
    point3D_ids = np.where(rng.random(keypoints) < 0.6, rng.integers(0, num_points, keypoints), -1)
    xyz = rng.random((num_points, 3)) * [0.4 * num_images, 10.0, 15.0]
    return SimpleNamespace(image_ids=np.arange(1, num_images + 1, dtype=np.int64),
                           keypoint_offsets=np.arange(0, keypoints + 1, KEYPOINTS_PER_IMAGE, dtype=np.int64),
                           point3D_ids=point3D_ids.astype(np.int64), point_ids=np.arange(num_points, dtype=np.int64),
                           point_xyz=xyz)


def main() -> int:
    parser = harness.parser(__doc__)
    parser.add_argument("--images", type=int, default=20_000, metavar="N", help="map images (default: 20000)")
    parser.add_argument("--votes", type=int, default=10_000_000, metavar="N", help="votes (default: 10000000)")
    parser.add_argument("--batches", type=int, default=5, metavar="N", help="batches (default: 5)")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    rng = np.random.default_rng(0)
    geometry = synthetic_map(args.images, rng)
    n = args.votes
    map_image_ids = rng.integers(1, args.images + 1, n)
    point2D_idx = rng.integers(0, KEYPOINTS_PER_IMAGE, n)
    changed, in_mask, probe = rng.random(n) < 0.1, rng.random(n) < 0.1, rng.random(n) < 0.15
    batch = rng.integers(0, args.batches, n)
    o = EvidenceOptions(progress=False)

    timings = {}
    t = time.perf_counter()
    points = vote_points(geometry, map_image_ids, point2D_idx)
    timings["3D points of the votes"] = time.perf_counter() - t
    t = time.perf_counter()
    llr = o.vote_llrs()[vote_kinds(changed, in_mask, probe)]
    has = points >= 0
    points, images, batch, llr, changed = points[has], map_image_ids[has], batch[has], llr[has], changed[has]
    timings["log-likelihood ratios"] = time.perf_counter() - t
    t = time.perf_counter()
    fused = fuse(points, images, batch, llr, changed, o.prior_log_odds, o.image_cap, o.batch_cap, o.batch_switch)
    timings["fusion"] = time.perf_counter() - t
    t = time.perf_counter()
    states = states_of(fused.log_odds, o.min_confidence)
    confidence_of(fused.log_odds)
    timings["states and confidence"] = time.perf_counter() - t
    t = time.perf_counter()
    log_odds = np.full(len(geometry.point_ids), o.prior_log_odds)
    log_odds[fused.point_ids] = fused.log_odds
    near, _ = from_neighbours(geometry.point_xyz, log_odds, states_of(log_odds, o.min_confidence) != 2,
                              o.prior_log_odds, o.neighbour_radius_m, o.min_neighbours)
    timings["points without a state: their neighbours'"] = time.perf_counter() - t
    total = sum(timings.values())
    t = time.perf_counter()
    reference = brute_force_fuse(points, images, batch, llr, changed, o.prior_log_odds, o.image_cap, o.batch_cap,
                                 o.batch_switch)
    brute = time.perf_counter() - t

    same = sorted(reference) == fused.point_ids.tolist() and np.allclose(
        fused.log_odds, [reference[p] for p in fused.point_ids.tolist()], atol=1e-9)
    print(f"{args.images:,} map images, {n:,} votes ({int(has.sum()):,} on 3D points), {args.batches} batches, "
          f"{len(fused.point_ids):,} points with votes ({int((states == 0).sum()):,} changed), "
          f"{len(near):,} more from their neighbours\n")
    table = results.table("steps", [("step", "step", "{}"), ("seconds", "seconds", "{:.2f}")])
    for step, seconds in timings.items():
        table.add(step=step, seconds=seconds)
    table.add(step="**evidence, vectorised (total)**", seconds=total)
    table.add(step="brute force (dictionaries and loops), fusion only", seconds=brute)
    print(f"\nsame log-odds as the brute force: {'yes' if same else 'NO'}")
    results.write()
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
