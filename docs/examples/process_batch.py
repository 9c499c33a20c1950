"""Process one batch of VPS queries with colmap_cd's stage functions, then re-map its changes.

    python docs/examples/process_batch.py WS --images DIR --poses FILE [--intrinsics FILE]
        [--batch NAME] [--semantics labels:DIR] [--min-pairs 20]

What ``colmap-cd run WS ... --export WS/filtered --remap WS/merged`` does, written out with the
Python API so each step can be changed: every stage function takes the workspace and its options
dataclass (the paper's values by default) and returns the counts it also records in cd_runs.
"""

import argparse
from pathlib import Path

import cv2  # noqa: F401  (import OpenCV before pycolmap, as colmap_cd does)

from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.stages import aggregate, align, describe, detect, evidence, export, pairs, propagate, remap
from colmap_cd.stages.queries import QueryBatchOptions, add_queries


def process_batch(ws: Workspace, images: Path, poses: Path, intrinsics: Path | None, batch: str,
                  semantics: str, min_pairs: int) -> dict:
    init_workspace(ws)  # a no-op on a workspace that has its cd_ tables already
    added = add_queries(ws, QueryBatchOptions(images, poses, intrinsics, batch=batch, progress=False))
    print(f"batch {batch}: {len(added.added)} queries added, {len(added.skipped)} known already")
    pairs.main(ws, pairs.PairOptions(max_distance_m=1.0, max_angle_deg=11.46))
    aligned = align.main(ws, align.AlignOptions(min_inliers=80, progress=False))
    print(f"aligned {aligned['aligned']} pairs")
    detect.main(ws, detect.DetectOptions(semantics=semantics, progress=False))
    masters = aggregate.main(ws, aggregate.AggregateOptions(min_pairs=min_pairs, progress=False))
    print(f"{masters['master_masks']} master masks")
    describe.main(ws, describe.DescribeOptions(progress=False))
    propagate.main(ws, propagate.PropagateOptions(progress=False))
    # Every pair's votes (rejected pairs' too) fused into 3D point states.
    changed = evidence.main(ws, evidence.EvidenceOptions(progress=False))
    print(f"{changed.get('points_changed', 0)} changed 3D points")
    # The filtered map to localise against now, and the changed areas re-mapped and merged.
    exported = export.main(ws, export.ExportOptions(output=str(ws.root / "filtered"), overwrite=True,
                                                    progress=False))
    print(f"filtered map: {exported['points3D_removed']} of {exported['points3D_before']} 3D points removed")
    merged = remap.main(ws, remap.RemapOptions(output=str(ws.root / "merged"), overwrite=True, progress=False))
    if merged["remapped"]:
        print(f"re-mapped {merged['sites']} sites: {merged['registered_queries']} query cameras merged")
    else:  # e.g. too few queries look at the changes yet: wait for more batches
        print(f"nothing re-mapped: {merged['nothing_to_remap']}")
    return {"masters": masters, "changed": changed, "exported": exported, "remapped": merged}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workspace", type=Path)
    parser.add_argument("--images", type=Path, required=True)
    parser.add_argument("--poses", type=Path, required=True)
    parser.add_argument("--intrinsics", type=Path)
    parser.add_argument("--batch", default="example")
    parser.add_argument("--semantics", default="none")
    parser.add_argument("--min-pairs", type=int, default=20, help="detected pairs a master mask needs")
    args = parser.parse_args()
    process_batch(Workspace.at(args.workspace), args.images, args.poses, args.intrinsics, args.batch,
                  args.semantics, args.min_pairs)
