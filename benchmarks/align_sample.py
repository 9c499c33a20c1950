"""Pair selection and alignment on the sample street, checked against the scene's geometry.

    python benchmarks/align_sample.py [--work DIR] [--workers N]

Builds the small street (seed 0) in --work (reused when there), copies its map to a fresh
workspace, ingests the queries, runs `pairs` and `align`, and prints: pairs selected / aligned /
rejected by reason, 5-DOF vs 8-DOF wins, inliers before and after the 5-DOF refinement, the
ground-truth transfer error of every aligned pair (facade points, from the known scene and true
poses), and pairs per second.
"""

import collections
import shutil
import time

import harness
import numpy as np

from colmap_cd.db.store import Store
from colmap_cd.stages import align, pairs
from colmap_cd.stages.align import alignments
from colmap_cd.tools.synth.geometry import pair_transfer_errors


def main() -> None:
    args = harness.parse(harness.parser(__doc__))
    results, num_workers = harness.Results(__file__, args), args.workers
    with harness.work_folder(args.work, "colmap_cd_align_") as work:
        street = harness.sample_street(work / "street")
        shutil.rmtree(work / "ws", ignore_errors=True)
        ws = harness.ingested_workspace(street, work / "ws")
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
        table = results.table("figures", [("figure", "figure", "{}"), ("value", "value", "{}")])

        def row(figure, value):
            table.add(figure=figure, value=value)
        row("pairs selected", f"{pair_counts['pairs_found']} ({pair_counts['queries_with_pairs']} of "
            f"{pair_counts['queries']} queries) in {1000 * (t1 - t0):.0f} ms")
        row("aligned", align_counts["aligned"])
        for reason, n in sorted(reasons.items()):
            row(f"rejected: {reason}", n)
        row("model chosen: 5-DOF / 8-DOF", f"{wins.get('5dof', 0)} / {wins.get('8dof', 0)}")
        five = [r for r in rows if r["inliers_5dof"] is not None]
        row("median 5-DOF inliers before / after refinement",
            f"{np.median([r['num_inliers_initial'] for r in rows if r['model'] == '5dof'] or [0]):.0f} / "
            f"{np.median([r['inliers_5dof'] for r in rows if r['model'] == '5dof'] or [0]):.0f}")
        gains = np.array([r["inliers_5dof"] - r["num_inliers_initial"] for r in rows if r["model"] == "5dof"])
        row("5-DOF refinement: pairs that gained inliers / mean gain",
            f"{(gains > 0).sum()} of {len(gains)} / {gains.mean() if len(gains) else 0:.2f}")
        row("median inliers 5-DOF / 8-DOF (all aligned pairs)",
            f"{np.median([r['inliers_5dof'] for r in five]):.0f} / {np.median([r['inliers_8dof'] for r in five]):.0f}")
        row("median matches / epipolar inliers",
            f"{np.median([r['num_matches'] for r in rows]):.0f} / {np.median([r['num_epipolar'] for r in rows]):.0f}")
        e = np.array(list(errors.values()))
        row("GT transfer error per pair: median / 90th pct / max (px)",
            f"{np.median(e):.2f} / {np.percentile(e, 90):.2f} / {e.max():.2f} ({len(e)} pairs)")
        row("align throughput", f"{align_counts['pairs'] / (t2 - t1):.1f} pairs/s ({num_workers or 'all'} workers)")
    results.write()


if __name__ == "__main__":
    main()
