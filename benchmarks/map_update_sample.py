"""Local map update on sample streets: the paper's VPS table (All 3D against Unchanged 3D, and
against the re-mapped map), and how well re-mapping places the new cameras.

    python benchmarks/map_update_sample.py [--seeds 0 1 2] [--work DIR] [--workers N]

For each seed: the street's detected workspace (as benchmarks/propagate_sample.py builds it,
reused from --work), aggregate, describe and propagate with the defaults, `export` (the
filtered map), `remap` (SfM of the changed areas merged into it), then the held-apart t1
localisation images localised against the full, the filtered and the merged map. Prints the
localisation table for all of them and for those looking at changed areas (at least 5 % of
their pixels changed in the ground truth), the share of 3D points removed, and the distance of
the merged map's new camera centres to the queries' true positions.
"""

import shutil
import sys
import time
from pathlib import Path

import cv2
import harness
import numpy as np
import pycolmap
from propagate_sample import detected_workspace, run_qmpost

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.formats import read_poses
from colmap_cd.kernel.poses import quaternions_to_rotations
from colmap_cd.stages import export, remap
from colmap_cd.tools.localize import LocalizeOptions, evaluate_localization, localize


def looking_at_changes(street: Path, fraction: float = 0.05) -> set[str]:
    names = set()
    for line in (street / "localization" / "intrinsics.txt").read_text().splitlines():
        name = line.split()[0]
        mask = cv2.imread(str(street / "gt" / "change_masks" / Path(name).with_suffix(".png")), cv2.IMREAD_GRAYSCALE)
        if (mask > 127).mean() >= fraction:
            names.add(name)
    return names


def main() -> int:
    return harness.main(__file__, harness.parser(__doc__, seeds=(0, 1, 2)), run)


def run(args, work: Path, results: harness.Results) -> None:
    rows, placement = [], []
    for seed in args.seeds:
        street, base, _ = detected_workspace(seed, work, args.workers)
        ws = Workspace.at(work / f"update_{seed}")
        if ws.root.exists():
            shutil.rmtree(ws.root)
        shutil.copytree(base.root, ws.root)
        run_qmpost(ws, args.workers, {}, {}, {})
        t0 = time.perf_counter()
        exported = export.main(ws, export.ExportOptions(output=str(ws.root / "filtered"), progress=False))
        t_export = time.perf_counter() - t0
        t0 = time.perf_counter()
        merged = remap.main(ws, remap.RemapOptions(output=str(ws.root / "merged"), progress=False))
        t_remap = time.perf_counter() - t0
        true = {e.name: -quaternions_to_rotations(e.qvec)[0].T @ e.tvec
                for e in read_poses(street / "gt" / "queries_poses_true.txt")}
        model = pycolmap.Reconstruction(ws.root / "merged")
        errors = [np.linalg.norm(im.projection_center() - true[im.name]) for im in model.images.values()
                  if im.name in true]
        placement.append((seed, merged, errors, exported, t_export, t_remap))
        changed = looking_at_changes(street)
        loc = street / "localization"
        for label, model_dir in (("All 3D", ws.sparse), ("Unchanged 3D (filtered)", ws.root / "filtered"),
                                 ("re-mapped (merged)", ws.root / "merged")):
            poses = ws.root / f"loc_{label.split()[0]}.txt"
            localize(model_dir, ws.database, loc / "images", loc / "intrinsics.txt", poses,
                     LocalizeOptions(num_workers=args.workers, progress=False))
            for subset, names in (("all", None), ("looking at changes", changed)):
                if names is not None and not names:
                    continue
                rows.append((seed, label, subset, evaluate_localization(poses, loc / "poses_true.txt", names)))
    table = results.table("localisation", [
        ("seed", "seed", "{}"), ("map", "map", "{}"), ("queries", "queries", "{}"), ("n", "n", "{}"),
        ("median_inliers", "median inliers", "{:.0f}"), ("median_error_m", "median error (m)", "{:.4f}"),
        ("within_1m", "0-1 m", "{:.0f} %"), ("within_1_3m", "1-3 m", "{:.0f} %"), ("beyond_3m", "> 3 m", "{:.0f} %"),
        ("median_rotation_deg", "median rotation (deg)", "{:.3f}"), ("s_per_query", "s/query", "{:.2f}")])
    for seed, label, subset, r in rows:
        table.add(seed=seed, map=label, queries=subset, n=r["queries"], median_inliers=r["median_inliers"],
                  median_error_m=r["median_error_m"], within_1m=100 * r["within_1m"],
                  within_1_3m=100 * r["within_1_3m"], beyond_3m=100 * r["beyond_3m"],
                  median_rotation_deg=r["median_rotation_deg"], s_per_query=r["seconds_per_query"])
    table = results.table("update", [
        ("seed", "seed", "{}"), ("removed", "3D points removed by export", "{} of {} ({:.1f} %)"),
        ("changed_images", "changed map images", "{}"), ("sites", "sites", "{}"),
        ("merged", "queries merged", "{} of {}"), ("tied", "map points tied", "{}"),
        ("centre_error_m", "new camera centre to true position, median / max (m)", "{:.4f} / {:.4f}"),
        ("export_s", "export s", "{:.1f}"), ("remap_s", "remap s", "{:.0f}")])
    for seed, m, errors, e, t_export, t_remap in placement:
        share = e["points3D_removed"] / e["points3D_before"]
        table.add(seed=seed, removed=(e["points3D_removed"], e["points3D_before"], 100 * share),
                  changed_images=m["changed_map_images"], sites=m["sites"], merged=(m["new_images"], m["area_queries"]),
                  tied=m["map_points_tied"], centre_error_m=(float(np.median(errors)), float(np.max(errors))),
                  export_s=t_export, remap_s=t_remap)


if __name__ == "__main__":
    sys.exit(main())
