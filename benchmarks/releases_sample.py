"""Map versions on the sample street: a release after each batch, what each version stores
against a full copy of its model, and checkout's time against release's (issue 25).

    python benchmarks/releases_sample.py [--batches 5] [--seed 0] [--preset default] [--remap-last]
        [--work DIR] [--workers N]

Builds the small street (kept in --work), splits its query batch into ``--batches`` batches of
consecutive queries (a drive along the street), and for each: ``run`` (label-map semantics, as
the demo), then ``release``; with ``--remap-last`` the last release re-maps the changed areas.
Then checks out every version and compares it with what ``release`` wrote. Prints one row per
version: the batches it includes, 3D points removed and added against its parent, the changed-
point precision and recall of the evidence at that time, the bytes its changes store (in the
database) against the bytes of its model written whole (COLMAP binary), and the seconds of the
batch's run, of the release and of the checkout.
"""

from __future__ import annotations

import hashlib
import shutil
import sys
import time
from pathlib import Path

import harness

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.tools import releases
from colmap_cd.tools.evaluate import evaluate_points
from colmap_cd.tools.releases import release_change_bytes
from colmap_cd.tools.run import BatchOptions, run_batch


def batch_folders(street: Path, work: Path, count: int) -> list[Path]:
    """``count`` batches of consecutive queries (poses.txt, intrinsics.txt, images/ linked)."""
    poses = (street / "queries" / "poses.txt").read_text().splitlines()
    intrinsics = {line.split()[0]: line for line in (street / "queries" / "intrinsics.txt").read_text().splitlines()}
    size = -(-len(poses) // count)
    folders = []
    for k in range(count):
        folder = work / "batches" / f"batch_{k + 1:02d}"
        shutil.rmtree(folder, ignore_errors=True)
        (folder / "images").mkdir(parents=True)
        lines = poses[k * size:(k + 1) * size]
        (folder / "poses.txt").write_text("\n".join(lines) + "\n")
        (folder / "intrinsics.txt").write_text("\n".join(intrinsics[line.split()[0]] for line in lines) + "\n")
        for line in lines:
            (folder / "images" / line.split()[0]).symlink_to(street / "queries" / "images" / line.split()[0])
        folders.append(folder)
    return folders


def files_digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("*.bin"))}


def main() -> int:
    parser = harness.parser(__doc__)
    parser.add_argument("--batches", type=int, default=5, metavar="N", help="batches of the queries (default: 5)")
    parser.add_argument("--seed", type=int, default=0, help="the street's seed (default: 0)")
    parser.add_argument("--preset", default="default", help="the street's preset (default: default)")
    parser.add_argument("--remap-last", action="store_true", help="the last release re-maps (release --remap)")
    return harness.main(__file__, parser, run)


def run(args, work: Path, results: harness.Results) -> None:
    street = harness.sample_street(work / f"{args.preset}_{args.seed}", seed=args.seed, preset=args.preset,
                                   num_workers=args.workers)
    ws = Workspace.at(work / "ws")
    shutil.rmtree(ws.root, ignore_errors=True)
    shutil.copytree(street / "map", ws.root)
    gt = street / "gt"
    table = results.table("versions", [
        ("version", "version", "{}"), ("batch", "batches", "{}"), ("points", "points removed / added", "{}"),
        ("PR", "changed points P / R", "{:.3f} / {:.3f}"), ("stored_bytes", "stored bytes", "{:,}"),
        ("model_bytes", "model bytes (whole)", "{:,}"), ("stored_share", "stored / whole", "{:.1f} %"),
        ("run_s", "run s", "{:.0f}"), ("release_s", "release s", "{:.1f}"), ("checkout_s", "checkout s", "{:.1f}"),
        ("same", "checkout = release", "{}")])
    released = {}
    folders = batch_folders(street, work, args.batches)
    for k, folder in enumerate(folders):
        started = time.perf_counter()
        run_batch(ws, BatchOptions(images=folder / "images", poses=folder / "poses.txt",
                                   intrinsics=folder / "intrinsics.txt", batch=folder.name,
                                   semantics=f"labels:{gt / 'semantics'}", num_workers=args.workers, progress=False))
        run_s = time.perf_counter() - started
        started = time.perf_counter()
        counts = releases.main(ws, releases.ReleaseOptions(remap=args.remap_last and k == len(folders) - 1,
                                                           progress=False))
        release_s = time.perf_counter() - started
        if counts.get("nothing_changed"):
            table.add(version="(none)", batch=folder.name, points="the map did not change", run_s=run_s,
                      release_s=release_s)
            continue
        version = counts["version"]
        points = evaluate_points(ws, gt / "points3D_state.txt")["all"]
        released[version] = files_digest(releases.current_folder(ws))
        whole = sum(p.stat().st_size for p in releases.current_folder(ws).glob("*.bin"))
        with Store(ws.database, readonly=True) as s:
            stored = release_change_bytes(s)[version]
        started = time.perf_counter()
        out = work / "checkout"
        releases.checkout(ws, version, out, overwrite=True)
        checkout_s = time.perf_counter() - started
        table.add(version=version, batch=folder.name,
                  points=f"{counts['points3D_removed']} / {counts['points3D_added']}",
                  PR=(points["precision"], points["recall"]), stored_bytes=stored, model_bytes=whole,
                  stored_share=100 * stored / whole, run_s=run_s, release_s=release_s, checkout_s=checkout_s,
                  same=files_digest(out) == released[version])
    # Every version again, after the last: the history rebuilds as it was released.
    same = []
    for version, digest in released.items():
        releases.checkout(ws, version, work / "checkout", overwrite=True)
        same.append(files_digest(work / "checkout") == digest)
    print(f"\nevery version checked out again after the last release equals what was released: {all(same)}")


if __name__ == "__main__":
    sys.exit(main())
