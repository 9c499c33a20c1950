"""Process one batch of VPS queries with colmap_cd's Python API, then re-map its changes.

    python docs/examples/process_batch.py WS --images DIR --poses FILE [--intrinsics FILE]
        [--batch NAME] [--semantics labels:DIR] [--min-pairs 20]

What ``colmap-cd run WS ... --export WS/filtered --remap WS/merged`` does, written out with the
Python API (docs/api.md) so each step can be changed: every function takes the workspace and
the command's options dataclass (the paper's values by default) and returns what the command
prints, as data (a stage's counts, as it records them in cd_runs).
"""

import argparse
from pathlib import Path

from colmap_cd import api


def process_batch(ws: Path, images: Path, poses: Path, intrinsics: Path | None, batch: str,
                  semantics: str, min_pairs: int) -> dict:
    api.init(ws)  # a no-op on a workspace that has its cd_ tables already
    added = api.add_queries(ws, api.QueryBatchOptions(images, poses, intrinsics, batch=batch, progress=False))
    print(f"batch {batch}: {len(added['added'])} queries added, {len(added['skipped'])} known already")
    api.pairs(ws, api.PairOptions(max_distance_m=1.0, max_angle_deg=11.46))
    aligned = api.align(ws, api.AlignOptions(min_inliers=80, progress=False))
    print(f"aligned {aligned['aligned']} pairs")
    api.detect(ws, api.DetectOptions(semantics=semantics, progress=False))
    masters = api.aggregate(ws, api.AggregateOptions(min_pairs=min_pairs, progress=False))
    print(f"{masters['master_masks']} master masks")
    api.describe(ws, api.DescribeOptions(progress=False))
    api.propagate(ws, api.PropagateOptions(progress=False))
    # Every pair's votes (rejected pairs' too) fused into 3D point states.
    changed = api.evidence(ws, api.EvidenceOptions(progress=False))
    print(f"{changed.get('points_changed', 0)} changed 3D points")
    # The filtered map to localise against now, and the changed areas re-mapped and merged.
    exported = api.export(ws, api.ExportOptions(output=str(ws / "filtered"), overwrite=True, progress=False))
    print(f"filtered map: {exported['points3D_removed']} of {exported['points3D_before']} 3D points removed")
    merged = api.remap(ws, api.RemapOptions(output=str(ws / "merged"), overwrite=True, progress=False))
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
    process_batch(args.workspace, args.images, args.poses, args.intrinsics, args.batch, args.semantics,
                  args.min_pairs)
