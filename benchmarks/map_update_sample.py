"""Local map update on sample streets: the paper's VPS table (All 3D against Unchanged 3D, and
against the re-mapped map), and how well re-mapping places the new cameras.

    python benchmarks/map_update_sample.py [--seeds 0 1 2] [--work DIR] [--num-workers N]

For each seed: the street's detected workspace (as benchmarks/propagate_sample.py builds it,
reused from --work), aggregate, describe and propagate with the defaults, `export` (the
filtered map), `remap` (SfM of the changed areas merged into it), then the held-apart t1
localisation images localised against the full, the filtered and the merged map. Prints the
localisation table for all of them and for those looking at changed areas (at least 5 % of
their pixels changed in the ground truth), the share of 3D points removed, and the distance of
the merged map's new camera centres to the queries' true positions.
"""

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import cv2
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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--work", type=Path, help="keep the built streets and workspaces here")
    parser.add_argument("--num-workers", type=int, default=0)
    args = parser.parse_args()
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    work = args.work or Path(tempfile.mkdtemp(prefix="colmap_cd_update_"))
    work.mkdir(parents=True, exist_ok=True)
    rows, placement = [], []
    for seed in args.seeds:
        street, base, _ = detected_workspace(seed, work, args.num_workers)
        ws = Workspace.at(work / f"update_{seed}")
        if ws.root.exists():
            shutil.rmtree(ws.root)
        shutil.copytree(base.root, ws.root)
        run_qmpost(ws, args.num_workers, {}, {}, {})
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
                     LocalizeOptions(num_workers=args.num_workers, progress=False))
            for subset, names in (("all", None), ("looking at changes", changed)):
                if names is not None and not names:
                    continue
                rows.append((seed, label, subset, evaluate_localization(poses, loc / "poses_true.txt", names)))
    print("| seed | map | queries | n | median inliers | median error (m) | 0-1 m | 1-3 m | > 3 m | "
          "median rotation (deg) | s/query |\n|---|---|---|---|---|---|---|---|---|---|---|")
    for seed, label, subset, r in rows:
        print(f"| {seed} | {label} | {subset} | {r['queries']} | {r['median_inliers']:.0f} | "
              f"{r['median_error_m']:.4f} | "
              f"{100 * r['within_1m']:.0f} % | {100 * r['within_1_3m']:.0f} % | {100 * r['beyond_3m']:.0f} % | "
              f"{r['median_rotation_deg']:.3f} | {r['seconds_per_query']:.2f} |")
    print("\n| seed | 3D points removed by export | changed map images | sites | queries merged | map points tied | "
          "new camera centre to true position, median / max (m) | export s | remap s |\n"
          "|---|---|---|---|---|---|---|---|---|")
    for seed, m, errors, e, t_export, t_remap in placement:
        share = e["points3D_removed"] / e["points3D_before"]
        print(f"| {seed} | {e['points3D_removed']} of {e['points3D_before']} ({100 * share:.1f} %) | "
              f"{m['changed_map_images']} | {m['sites']} | {m['new_images']} of {m['area_queries']} | "
              f"{m['map_points_tied']} | {np.median(errors):.4f} / {np.max(errors):.4f} | {t_export:.1f} | "
              f"{t_remap:.0f} |")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
