"""A map that keeps itself current: batches arriving over time through ``colmap-cd watch``, with
the changes happening meanwhile (issue 25).

    python benchmarks/timeline_sample.py [--size medium] [--batches 24] [--seed 0]
        [--release-every 4] [--work DIR] [--workers N] [--localize 0,1,3,6] [--config FILE.toml]

Builds the street with ``synth --batches`` (kept in --work; some changes there from the first
batch, some later, one undone half-way), then drops its batches into an inbox one at a time,
each with its READY file, and runs ``colmap-cd watch WS INBOX --once --release-every R`` after
each (as cron would; label-map semantics, as the demo). Prints one row per batch: its queries,
pairs aligned, the watcher's seconds, the changed-point precision and recall of the evidence
against that batch's ground truth (the changes in effect then), the share of the undone
change's points still marked, and the version released after it with its stored bytes against
its model written whole. Then localises the street's localisation images (taken after the last
batch) against a few versions (0: the map as built).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages.export import changed_points
from colmap_cd.tools import releases
from colmap_cd.tools.evaluate import evaluate_points, read_point_states
from colmap_cd.tools.localize import LocalizeOptions, evaluate_localization, localize
from colmap_cd.tools.releases import release_change_bytes
from colmap_cd.tools.synth.build import SynthOptions, build_dataset


def undone_points(street: Path) -> set[int]:
    """The map points of the undone change: changed before its undo, unchanged after."""
    timeline = json.loads((street / "gt" / "timeline.json").read_text())
    (undone,) = [c for c in timeline["changes"] if c["undone_batch"]]
    before = read_point_states(street / "gt" / "batches" / f"{undone['undone_batch'] - 1:03d}" / "points3D_state.txt")
    after = read_point_states(street / "gt" / "batches" / f"{undone['undone_batch']:03d}" / "points3D_state.txt")
    return {p for p, s in before.items() if s == "changed" and after[p] == "unchanged"}


def watch_once(ws: Workspace, inbox: Path, street: Path, release_every: int, workers: int,
               config: Path | None) -> tuple[list[str], float]:
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "colmap_cd.cli", "watch", str(ws.root), str(inbox), "--once",
                           "--quiet", "--release-every", str(release_every),
                           "--semantics", f"labels:{street / 'gt' / 'semantics'}",
                           "--workers", str(workers), *(["--config", str(config)] if config else [])],
                          capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"watch failed: {proc.stderr.strip()}")
    return proc.stdout.splitlines(), time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="medium")
    parser.add_argument("--batches", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--release-every", type=int, default=4)
    parser.add_argument("--localize", default="0,1,3,6", help="versions to localise against (0: the map as built)")
    parser.add_argument("--work", type=Path)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--config", type=Path, help="run's TOML options for every batch (e.g. [evidence] batch-switch)")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="timeline_sample_"))
    work.mkdir(parents=True, exist_ok=True)
    street = work / f"{args.size}_{args.seed}_batches{args.batches}"
    if not (street / "summary.json").is_file():
        build_dataset(street, SynthOptions(seed=args.seed, size=args.size, batches=args.batches,
                                           num_workers=args.workers, progress=False, overwrite=True))
    ws = Workspace.at(work / "ws")
    inbox = work / "inbox"
    for folder in (ws.root, inbox):
        shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(street / "map", ws.root)
    inbox.mkdir()
    subprocess.run([sys.executable, "-m", "colmap_cd.cli", "init", str(ws.root), "--quiet"], check=True,
                   capture_output=True)
    num_points = pycolmap.Reconstruction(ws.sparse).num_points3D()
    whole_copy = sum(p.stat().st_size for p in ws.sparse.glob("*.bin"))
    undone = undone_points(street)
    timeline = json.loads((street / "gt" / "timeline.json").read_text())
    print(f"{street.name}: {num_points:,} 3D points, model {whole_copy:,} bytes; {len(undone)} points of the undone "
          f"change (undone at batch {[c['undone_batch'] for c in timeline['changes'] if c['undone_batch']][0]})\n")
    print("| batch | changes in effect | queries | pairs aligned | watch s | changed points (GT) | P / R | "
          "undone change's points marked | release | stored bytes | stored / whole |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    totals = {"seconds": [], "stored": []}
    for b in range(1, args.batches + 1):
        name = f"{b:03d}"
        shutil.copytree(street / "batches" / name, inbox / name)
        (inbox / name / "READY").touch()
        lines, seconds = watch_once(ws, inbox, street, args.release_every, args.workers, args.config)
        batch_line = next(line for line in lines if line.startswith(f"{name}:"))
        parts = batch_line.split(", ")
        queries, aligned = parts[0].split()[1], parts[1].split()[0]
        truth = street / "gt" / "batches" / name / "points3D_state.txt"
        points = evaluate_points(ws, truth)["all"]
        num_true = sum(1 for state in read_point_states(truth).values() if state == "changed")
        with Store(ws.database, readonly=True) as s:
            marked = changed_points(s, releases.ReleaseOptions.min_confidence)
        in_effect = sum(1 for c in timeline["changes"] if c["appears_batch"] <= b
                        and not (c["undone_batch"] and c["undone_batch"] <= b))
        release = next((line for line in lines if line.startswith("release: version")), None)
        stored = ratio = ""
        if release:
            version = int(release.split()[2].rstrip(","))
            with Store(ws.database, readonly=True) as s:
                stored_bytes = release_change_bytes(s)[version]
            whole = sum(p.stat().st_size for p in releases.current_folder(ws).glob("*.bin"))
            stored, ratio = f"{stored_bytes:,}", f"{100 * stored_bytes / whole:.2f} %"
            totals["stored"].append(stored_bytes)
            release = f"v{version}: -{release.split()[3]} / +{release.split()[7]}"
        totals["seconds"].append(seconds)
        print(f"| {b} | {in_effect} of {len(timeline['changes'])} | {queries} | {aligned} | {seconds:.0f} | "
              f"{num_true:,} | {points['precision']:.3f} / {points['recall']:.3f} | "
              f"{len(undone & marked) / max(len(undone), 1):.0%} | {release or ''} | {stored} | {ratio} |", flush=True)
    print(f"\nwatch: median {np.median(totals['seconds']):.0f} s per batch, {sum(totals['seconds']) / 60:.1f} min in "
          f"all; {len(totals['stored'])} versions store {sum(totals['stored']):,} bytes, "
          f"{len(totals['stored'])} whole copies {len(totals['stored']) * whole_copy:,}")

    loc = street / "localization"
    print("\n| map | localised | median inliers | median error (m) | 0-1 m | median rotation (deg) |")
    print("|---|---|---|---|---|---|")
    versions = [int(v) for v in args.localize.split(",")]
    available = {v["version"] for v in releases.versions(ws)}
    for version in versions:
        if version and version not in available:
            continue
        model = ws.sparse
        if version:
            model = work / "checkout" / f"v{version}"
            model.parent.mkdir(exist_ok=True)
            releases.checkout(ws, version, model, overwrite=True)
        poses = work / f"loc_v{version}.txt"
        localize(model, ws.database, loc / "images", loc / "intrinsics.txt", poses,
                 LocalizeOptions(num_workers=args.workers, progress=False))
        r = evaluate_localization(poses, loc / "poses_true.txt")
        print(f"| {'the map as built' if version == 0 else f'version {version}'} | {r['localized']}/{r['queries']} | "
              f"{r['median_inliers']:.0f} | {r['median_error_m']:.3f} | {r['within_1m']:.0%} | "
              f"{r['median_rotation_deg']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    sys.exit(main())
