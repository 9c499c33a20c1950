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

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import harness
import numpy as np
import pycolmap

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages.export import changed_points
from colmap_cd.tools import releases
from colmap_cd.tools.evaluate import evaluate_points, read_point_states
from colmap_cd.tools.localize import LocalizeOptions, evaluate_localization, localize
from colmap_cd.tools.releases import release_change_bytes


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
    parser = harness.parser(__doc__)
    parser.add_argument("--size", default="medium", help="the street's size (default: medium)")
    parser.add_argument("--batches", type=int, default=24, metavar="N", help="batches (default: 24)")
    parser.add_argument("--seed", type=int, default=0, help="the street's seed (default: 0)")
    parser.add_argument("--release-every", type=int, default=4, metavar="N",
                        help="watch's --release-every (default: 4)")
    parser.add_argument("--localize", default="0,1,3,6", help="versions to localise against (0: the map as built)")
    parser.add_argument("--config", type=Path, help="run's TOML options for every batch (e.g. [evidence] batch-switch)")
    return harness.main(__file__, parser, run, name=lambda args: f"timeline_sample_seed{args.seed}")


def run(args, work: Path, results: harness.Results) -> None:
    street = harness.sample_street(work / f"{args.size}_{args.seed}_batches{args.batches}", seed=args.seed,
                                   size=args.size, batches=args.batches, num_workers=args.workers)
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
    table = results.table("batches", [
        ("batch", "batch", "{}"), ("in_effect", "changes in effect", "{} of {}"), ("queries", "queries", "{}"),
        ("aligned", "pairs aligned", "{}"), ("watch_s", "watch s", "{:.0f}"),
        ("changed", "changed points (GT)", "{:,}"),
        ("PR", "P / R", "{:.3f} / {:.3f}"), ("undone_marked", "undone change's points marked", "{:.0%}"),
        ("release", "release", "{}"), ("stored", "stored bytes", "{}"), ("ratio", "stored / whole", "{}")])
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
        table.add(batch=b, in_effect=(in_effect, len(timeline["changes"])), queries=queries, aligned=aligned,
                  watch_s=seconds, changed=num_true, PR=(points["precision"], points["recall"]),
                  undone_marked=len(undone & marked) / max(len(undone), 1), release=release or "", stored=stored,
                  ratio=ratio)
    print(f"\nwatch: median {np.median(totals['seconds']):.0f} s per batch, {sum(totals['seconds']) / 60:.1f} min in "
          f"all; {len(totals['stored'])} versions store {sum(totals['stored']):,} bytes, "
          f"{len(totals['stored'])} whole copies {len(totals['stored']) * whole_copy:,}")

    loc = street / "localization"
    maps = results.table("localisation", [
        ("map", "map", "{}"), ("localised", "localised", "{}/{}"), ("median_inliers", "median inliers", "{:.0f}"),
        ("median_error_m", "median error (m)", "{:.3f}"), ("within_1m", "0-1 m", "{:.0%}"),
        ("median_rotation_deg", "median rotation (deg)", "{:.2f}")])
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
        maps.add(map="the map as built" if version == 0 else f"version {version}",
                 localised=(r["localized"], r["queries"]), median_inliers=r["median_inliers"],
                 median_error_m=r["median_error_m"], within_1m=r["within_1m"],
                 median_rotation_deg=r["median_rotation_deg"])


if __name__ == "__main__":
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    sys.exit(main())
