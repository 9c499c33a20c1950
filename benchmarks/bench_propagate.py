"""`propagate`'s kernel at city scale against the brute-force reference, one core.

    python benchmarks/bench_propagate.py [--images 20000] [--masters 400] [--points 300]

A synthetic map along a street grid (no rendering): map images every 2 m on both sides of
5 km of streets, each looking at its facade, with 3D points on the facades; global
descriptors that are similar for images of one stretch of street (a random vector per 10 m
plus per-image noise); master images drawn at random, each having judged its points with
changes in 3 m wide patches. Times the fast path (descriptor matrix products in chunks + one
k-d tree per master) against plain loops over masters and full distance matrices, checks that
both mark the same observations, and prints one table.
"""

import sys
import time

import harness
import numpy as np
from threadpoolctl import threadpool_limits

from colmap_cd.stages.propagate import (
    ImageObservations,
    MasterVerdicts,
    PropagateOptions,
    brute_force_indirect,
    choose_masters,
    indirect_marks,
)


def synthetic_map(num_images: int, num_masters: int, points_per_image: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    spacing = 2.0
    n_side = num_images // 2
    x = np.arange(n_side) * spacing
    # Images on both sides of one long street (a grid unrolled: only the local geometry matters).
    centres = np.concatenate([np.stack([x, np.zeros(n_side), np.full(n_side, 1.6)], 1)] * 2)
    side = np.repeat([1.0, -1.0], n_side)
    yaw = np.pi / 2 * side + rng.normal(0, 0.08, len(centres))
    axes = np.stack([np.cos(yaw), np.sin(yaw), np.full(len(centres), 0.04)], 1)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    # Descriptors: one random direction per 10 m stretch and side, plus noise.
    dim = 256
    stretch = (centres[:, 0] // 10).astype(int) * 2 + (side > 0)
    base = rng.normal(size=(stretch.max() + 1, dim))
    descriptors = base[stretch] + 0.7 * rng.normal(size=(len(centres), dim))
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    # Points on the facade each image faces (y = +-8 m), within its 10 m wide view.
    observations = []
    for c, s in zip(centres, side):
        px = c[0] + rng.uniform(-5, 5, points_per_image)
        xyz = np.stack([px, np.full(points_per_image, 8.0 * s), rng.uniform(0.5, 9, points_per_image)], 1)
        observations.append(ImageObservations(np.arange(points_per_image), np.arange(points_per_image), xyz))
    masters = np.sort(rng.choice(len(centres), num_masters, replace=False))
    verdicts = []
    for m in masters:
        xyz = observations[m].xyz
        change_x = centres[m, 0] + rng.uniform(-3, 3)
        verdicts.append(MasterVerdicts(xyz, np.abs(xyz[:, 0] - change_x) < 1.5))
    others = np.setdiff1d(np.arange(len(centres)), masters)
    return descriptors, axes, observations, masters, verdicts, others


def main():
    parser = harness.parser(__doc__)
    parser.add_argument("--images", type=int, default=20000, metavar="N", help="map images (default: 20000)")
    parser.add_argument("--masters", type=int, default=400, metavar="N", help="master images (default: 400)")
    parser.add_argument("--points", type=int, default=300, metavar="N", help="3D points per image (default: 300)")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    descriptors, axes, observations, masters, verdicts, others = synthetic_map(args.images, args.masters, args.points)
    options = PropagateOptions()
    obs = [observations[i] for i in others]
    rows = []
    with threadpool_limits(1):
        t0 = time.perf_counter()
        chosen, _ = choose_masters(descriptors[others], axes[others], descriptors[masters], axes[masters],
                                   options.min_similarity, options.max_angle_rad)
        t1 = time.perf_counter()
        fast = indirect_marks(obs, chosen, verdicts, options.radius_m, options.rule)
        t2 = time.perf_counter()
        slow = brute_force_indirect(descriptors[others], axes[others], descriptors[masters], axes[masters], obs,
                                    verdicts, options)
        t3 = time.perf_counter()
    same = all(np.array_equal(a[0], b[0]) for a, b in zip(fast, slow))
    marked = sum(len(h) for h, _ in fast)
    rows.append(("brute force (loops over masters, full distance matrices)", t3 - t2, None))
    rows.append(("colmap_cd: descriptor products in chunks + k-d tree per master", t2 - t0, t1 - t0))
    print(f"{args.images} map images ({len(others)} without a master mask), {args.masters} master images, "
          f"{args.points} 3D points per image; one core")
    print(f"{int((chosen >= 0).sum())} images found a master; {marked} observations marked changed; "
          f"results identical: {same}")
    table = results.table("methods", [("method", "method", "{}"), ("seconds", "time (s)", "{:.2f}"),
                                      ("choose_s", "of which choosing masters (s)", "{:.2f}"),
                                      ("speed_up", "speed-up", "{:.1f}x")])
    for name, seconds, choose in rows:
        table.add(method=name, seconds=seconds, choose_s=choose, speed_up=rows[0][1] / seconds)
    results.write()
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
