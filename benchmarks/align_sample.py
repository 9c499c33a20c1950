"""Pair selection and alignment on the sample street, checked against the scene's geometry.

    python benchmarks/align_sample.py [STREET_DIR] [--num-workers N]

Copies STREET_DIR/map (a fresh `colmap-cd synth` output; default: builds the small street,
seed 0, in a temporary folder) to a temporary workspace, ingests the queries, runs `pairs` and
`align`,
and prints: pairs selected / aligned / rejected by reason, 5-DOF vs 8-DOF wins, inliers before
and after the 5-DOF refinement, the ground-truth transfer error of every aligned pair (facade
points, from the known scene and true poses), and pairs per second.
"""

import collections
import shutil
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
from sample_workspace import ingested_workspace, run_from_command_line, sample_street

from colmap_cd.db.store import Store
from colmap_cd.stages import align, pairs
from colmap_cd.stages.align import alignments
from colmap_cd.tools.synth.geometry import pair_transfer_errors


def run(street: Path | None, num_workers: int):
    tmp = Path(tempfile.mkdtemp(prefix="colmap_cd_align_"))
    try:
        street = sample_street(street, tmp)
        ws = ingested_workspace(street, tmp / "ws")
        t0 = time.perf_counter()
        pair_counts = pairs.main(ws, pairs.PairOptions())
        t1 = time.perf_counter()
        align_counts = align.main(ws, align.AlignOptions(num_workers=num_workers, progress=False))
        t2 = time.perf_counter()
        with Store(ws.database) as s:
            all_pairs = s.pairs()
            rows = alignments(s)
        reasons = collections.Counter(
            (p[6] or "").split(" (")[0] for p in all_pairs if p[5] == "rejected")
        wins = collections.Counter(r["model"] for r in rows)
        errors = pair_transfer_errors(street, ws)
        print("| figure | value |\n|---|---|")
        print(f"| pairs selected | {pair_counts['pairs_found']} ({pair_counts['queries_with_pairs']} of "
              f"{pair_counts['queries']} queries) in {1000 * (t1 - t0):.0f} ms |")
        print(f"| aligned | {align_counts['aligned']} |")
        for reason, n in sorted(reasons.items()):
            print(f"| rejected: {reason} | {n} |")
        print(f"| model chosen: 5-DOF / 8-DOF | {wins.get('5dof', 0)} / {wins.get('8dof', 0)} |")
        five = [r for r in rows if r["inliers_5dof"] is not None]
        print(f"| median 5-DOF inliers before / after refinement | "
              f"{np.median([r['num_inliers_initial'] for r in rows if r['model'] == '5dof'] or [0]):.0f} / "
              f"{np.median([r['inliers_5dof'] for r in rows if r['model'] == '5dof'] or [0]):.0f} |")
        gains = np.array([r["inliers_5dof"] - r["num_inliers_initial"] for r in rows if r["model"] == "5dof"])
        print(f"| 5-DOF refinement: pairs that gained inliers / mean gain | {(gains > 0).sum()} of {len(gains)} / "
              f"{gains.mean() if len(gains) else 0:.2f} |")
        print(f"| median inliers 5-DOF / 8-DOF (all aligned pairs) | {np.median([r['inliers_5dof'] for r in five]):.0f}"
              f" / {np.median([r['inliers_8dof'] for r in five]):.0f} |")
        print(f"| median matches / epipolar inliers | {np.median([r['num_matches'] for r in rows]):.0f} / "
              f"{np.median([r['num_epipolar'] for r in rows]):.0f} |")
        e = np.array(list(errors.values()))
        print(f"| GT transfer error per pair: median / 90th pct / max (px) | {np.median(e):.2f} / "
              f"{np.percentile(e, 90):.2f} / {e.max():.2f} ({len(e)} pairs) |")
        print(f"| align throughput | {align_counts['pairs'] / (t2 - t1):.1f} pairs/s "
              f"({num_workers or 'all'} workers) |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    run_from_command_line(run, __doc__)
