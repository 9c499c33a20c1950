"""Maps not made by COLMAP's SIFT (issue 33): the changed 3D points found through init's SIFT view
against the sample's own SIFT map, on the same street and queries.

    python benchmarks/map_variants.py [--seeds 0 1 2] [--variants sift hloc folder orb]
        [--work DIR] [--workers N]

For each seed, builds the small street (kept in --work) and four maps of its images
(tools/synth/variants.py): ``sift``, synth's own (COLMAP's SIFT, the reference); ``hloc``, its
database without descriptors, as hloc writes a map; ``folder``, its model as text with its
images and no database; ``orb``, a map whose 3D points hang on OpenCV ORB keypoints,
triangulated with the same poses (its own ground truth from the street's label maps). Each is
initialised (``init`` time, the view's share of 3D points with a SIFT keypoint and the median
reprojection error of its tied keypoints) and taken through ``colmap-cd run`` with the defaults
and label-map semantics, as the demo does; one row per map: changed points precision / recall
and their difference from the SIFT map's. Nothing was tuned on these rows but the association
radius (sift_view.ASSOCIATION_RADIUS_PX), on seed 0's ORB map.
"""

import shutil
import sys
import time
from pathlib import Path

import harness

from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.tools.evaluate import evaluate_points
from colmap_cd.tools.run import BatchOptions, run_batch
from colmap_cd.tools.synth.variants import model_folder, orb_map, without_descriptors

VARIANTS = ("sift", "hloc", "folder", "orb")


def make_map(variant: str, street: Path, out: Path) -> Path:
    """The variant's map folder at ``out`` and its ground-truth points file."""
    if out.exists():
        shutil.rmtree(out)
    if variant == "sift":
        shutil.copytree(street / "map", out)
    elif variant == "hloc":
        without_descriptors(street / "map", out)
    elif variant == "folder":
        model_folder(street / "map", out, text=True)
    else:
        orb_map(street / "map", out, street / "gt")
        return out / "gt_points3D_state.txt"
    return street / "gt" / "points3D_state.txt"


def main() -> int:
    parser = harness.parser(__doc__, seeds=(0, 1, 2))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS,
                        help="(default: sift hloc folder orb)")
    return harness.main(__file__, parser, run)


def run(args, work: Path, results: harness.Results) -> int:
    table = results.table("maps", [
        ("seed", "seed", "{}"), ("map", "map", "{}"), ("points3D", "3D points", "{}"),
        ("seen", "share seen by the view", "{:.3f}"), ("reprojection_px", "median reprojection px", "{}"),
        ("init_s", "init s", "{:.1f}"), ("PR", "changed points P / R", "{:.3f} / {:.3f}"),
        ("delta", "P / R - SIFT map's", "{:+.3f} / {:+.3f}"), ("run_s", "run s", "{:.0f}")])
    for seed in args.seeds:
        street = harness.sample_street(work / f"street_{seed}", seed=seed, num_workers=args.workers)
        reference = None
        for variant in args.variants:
            root = work / f"{variant}_{seed}"
            truth = make_map(variant, street, root)
            ws = Workspace.at(root)
            started = time.perf_counter()
            summary = init_workspace(ws, progress=False)
            init_s = time.perf_counter() - started
            q = street / "queries"
            started = time.perf_counter()
            run_batch(ws, BatchOptions(images=q / "images", poses=q / "poses.txt", intrinsics=q / "intrinsics.txt",
                                       batch="sample", semantics=f"labels:{street / 'gt' / 'semantics'}",
                                       num_workers=args.workers, progress=False))
            run_s = time.perf_counter() - started
            points = evaluate_points(ws, truth)["all"]
            pr = (points["precision"], points["recall"])
            reference = pr if variant == "sift" else reference
            view = summary["sift_view"] or {}
            table.add(seed=seed, map=variant, points3D=summary["points3D"], seen=view.get("share_seen", 1.0),
                      reprojection_px=view.get("median_reprojection_px", "-"), init_s=init_s, PR=pr,
                      delta=(pr[0] - reference[0], pr[1] - reference[1]) if reference else (float("nan"),) * 2,
                      run_s=run_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
