"""Change detection on the sample street: the paper's metrics and an ablation, plus timing.

    python benchmarks/detect_sample.py [STREET_DIR] [--num-workers N]

Builds (or takes) the small sample street, ingests its queries, pairs and aligns them, then runs
`detect` with the default options and ablations (no semantics, no visual segmentation —
keypoint disks only —, no depth filter, one-way votes), each on a fresh copy, and prints map- and query-side
fwIOU / mIOU / F1 (pooled over pairs) and the time per pair with segmentations computed
(uncached) and read from the cache.
"""

import shutil
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
from sample_workspace import ingested_workspace, run_from_command_line, sample_street

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import align, detect, pairs
from colmap_cd.stages.stage import invalidate
from colmap_cd.tools.evaluate import evaluate_masks


def prepare(street: Path, root: Path) -> Workspace:
    """The street's map with its queries ingested, paired and aligned."""
    ws = ingested_workspace(street, root)
    pairs.main(ws, pairs.PairOptions())
    align.main(ws, align.AlignOptions(progress=False))
    return ws


def run(street: Path | None, num_workers: int):
    tmp = Path(tempfile.mkdtemp(prefix="colmap_cd_detect_"))
    try:
        street = sample_street(street, tmp)
        base = prepare(street, tmp / "base")
        labels = f"labels:{street / 'gt' / 'semantics'}"
        configs = [
            ("default (label-map semantics, Felzenszwalb segments, depth filter, guided test)", dict(semantics=labels)),
            ("the paper's nearest detected keypoint test (--match detected)", dict(semantics=labels, match="detected")),
            ("either test (--match both)", dict(semantics=labels, match="both")),
            ("without semantics", dict(semantics="none")),
            ("without visual segmentation (keypoint disks)", dict(semantics=labels, segments="none")),
            ("without the depth filter", dict(semantics=labels, min_depth_m=0.0)),
            ("one-way: own keypoints only, masks not combined", dict(semantics=labels, cross_votes=False,
                                                                     combine_sides=False)),
        ]
        print("| configuration | map fwIOU | map mIOU | map F1 | query fwIOU | query mIOU | query F1 "
              "| s/pair uncached | s/pair cached |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name, kw in configs:
            ws = Workspace.at(tmp / f"ws_{len(name)}")
            if ws.root.exists():
                shutil.rmtree(ws.root)
            shutil.copytree(base.root, ws.root)
            options = detect.DetectOptions(num_workers=num_workers, progress=False, **kw)
            t0 = time.perf_counter()
            counts = detect.main(ws, options)
            uncached = (time.perf_counter() - t0) / max(counts["pairs"], 1)
            with Store(ws.database) as s:
                with s.transaction():
                    invalidate(s, "detect")
            t0 = time.perf_counter()
            detect.main(ws, options)
            cached = (time.perf_counter() - t0) / max(counts["pairs"], 1)
            m = evaluate_masks(ws, street / "gt" / "change_masks", "map").pooled
            q = evaluate_masks(ws, street / "gt" / "change_masks", "query").pooled
            print(f"| {name} | {m['fwIOU']:.3f} | {m['mIOU']:.3f} | {m['F1']:.3f} | {q['fwIOU']:.3f} | "
                  f"{q['mIOU']:.3f} | {q['F1']:.3f} | {uncached:.2f} | {cached:.2f} |", flush=True)
            shutil.rmtree(ws.root)
        print(f"({counts['pairs']} aligned pairs, 640x480, {num_workers or 'all'} worker processes; "
              "times are wall-clock per pair for the whole stage)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    run_from_command_line(run, __doc__)
