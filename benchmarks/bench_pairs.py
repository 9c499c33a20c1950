"""QMGIPS pair selection at the paper's D285 scale: 17,652 map poses x 1,945 query poses along
a street, k-d tree selection (colmap_cd.stages.pairs.select_pairs) against brute-force numpy, one core.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_pairs.py
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402
import time  # noqa: E402

import harness  # noqa: E402
import numpy as np  # noqa: E402

from colmap_cd.stages.pairs import brute_force_pairs, select_pairs  # noqa: E402

NUM_MAP, NUM_QUERY = 17_652, 1_945


def street_poses(rng, n, length_m):
    """A camera every ~0.3 m along a street (D285 is a dense mapping run), looking sideways."""
    x = np.sort(rng.uniform(0, length_m, n))
    centres = np.column_stack([x, rng.uniform(-3, 3, n), rng.normal(1.6, 0.1, n)])
    yaw = rng.choice([-np.pi / 2, np.pi / 2, 0.0, np.pi], n) + rng.normal(0, 0.3, n)
    pitch = rng.normal(0, 0.05, n)
    axes = np.column_stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    return centres, axes


def best_of(fn, repeats=5):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main():
    args = harness.parse(harness.parser(__doc__))
    results = harness.Results(__file__, args)
    rng = np.random.default_rng(0)
    length = NUM_MAP * 0.3
    map_c, map_a = street_poses(rng, NUM_MAP, length)
    q_c, q_a = street_poses(rng, NUM_QUERY, length)
    t_tree, fast = best_of(lambda: select_pairs(map_c, map_a, q_c, q_a, 1.0, 0.2))
    t_brute, slow = best_of(lambda: brute_force_pairs(map_c, map_a, q_c, q_a, 1.0, 0.2), repeats=2)
    same = {(int(a), int(b)) for a, b in zip(*fast[:2])} == {(int(a), int(b)) for a, b in zip(*slow[:2])}
    print(f"map poses {NUM_MAP}, query poses {NUM_QUERY}, street {length / 1000:.1f} km, "
          f"pairs {len(fast[0])}, identical results: {same}")
    table = results.table("methods", [("method", "method", "{}"), ("seconds", "time (s, best of runs)", "{:.4f}"),
                                      ("speed_up", "speed-up", "{:.0f}x")])
    table.add(method=f"brute force numpy (all {NUM_MAP * NUM_QUERY / 1e6:.1f} M pairs)", seconds=t_brute, speed_up=1.0)
    table.add(method="k-d tree + exact test (colmap_cd)", seconds=t_tree, speed_up=t_brute / t_tree)
    results.write()
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
