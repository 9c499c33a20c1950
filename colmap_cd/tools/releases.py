"""Map releases: numbered versions of the map a VPS serves, kept as deltas (the ``release``,
``versions``, ``diff``, ``checkout`` and ``rollback`` commands).

Version N is the workspace's model without the 3D points whose confidence of change (the
``evidence`` stage) reaches ``min_confidence``, as ``export`` writes it, or with ``--remap`` the
re-mapped areas merged in, as ``remap`` writes it. Version 0 is the workspace's own model, the
base: it is never copied. Each version is stored in the database as its change against the
version it was computed from (its parent: the current version when it was released), record by
record (model_records.py), with a manifest (the batches and runs it includes, its options,
counts, the checksums of its model files) and a changelog against its parent (3D points removed
and added, images added, map images significantly changed, sites re-mapped).

``WS/releases/current/`` holds the current version's model (COLMAP binary) with its
``manifest.json`` and ``changelog.json``, swapped in whole (outputs.py): what a VPS loads.
Every other version is rebuilt on demand by ``checkout`` from the base and the stored changes,
and is checked against its manifest's checksums. ``rollback`` makes an earlier version current
again; the versions after it are kept, marked withdrawn. The database is written before the
folder; a release or rollback cut off between the two leaves the folder at the previous version,
and the next command that writes (or ``versions``) says so and a release or rollback rewrites it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from colmap_cd import __version__
from colmap_cd.colmap.model_records import Change, apply, delta, model_records, records_digest, records_model
from colmap_cd.colmap.models import filter_model, observations_of
from colmap_cd.colmap.outputs import folder_written_atomically
from colmap_cd.colmap.sift_view import stage_model_dir, view_point_ids_from
from colmap_cd.colmap.workspace import Workspace, open_workspace, read_model, workspace_lock
from colmap_cd.db.store import Store, utc_now
from colmap_cd.errors import InputError
from colmap_cd.options import Options, StageOptions, json_option, option, option_of
from colmap_cd.stages.evidence import point_changes, significant_images
from colmap_cd.stages.export import ExportOptions, changed_points
from colmap_cd.stages.stage import require_stage, run_stage

log = logging.getLogger(__name__)

MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin")


@dataclass
class Release:
    """One map version (cd_releases)."""
    version: int
    parent: int  # the version its changes apply to (0: the workspace's model)
    created_at: str
    status: str  # released | withdrawn
    manifest: dict
    changelog: dict


def current_folder(ws: Workspace) -> Path:
    """The folder a VPS loads: the current version's model, manifest.json and changelog.json."""
    return ws.root / "releases" / "current"


@dataclass
class ReleaseOptions(StageOptions):
    remap: bool = option(False, "re-map the changed areas by SfM and merge them (remap's defaults) before releasing")
    min_confidence: float = option(ExportOptions.min_confidence, "the confidence of change a 3D point needs to be "
                                   "left out (with --remap: remap leaves out the points evidence marked changed)")
    text: bool = option(False, "write WS/releases/current as a text model (cameras.txt, images.txt, points3D.txt) "
                        "instead of binary", runtime=True)

    def check(self):
        self.require("min_confidence", 0 < self.min_confidence < 1, "must be in (0, 1)")


@dataclass
class VersionsOptions(Options):
    json: bool = json_option()


@dataclass
class DiffOptions(Options):
    a: int = option(help="a version (0: the workspace's model)", positional=True, metavar="A")
    b: int = option(help="another version", positional=True, metavar="B")
    json: bool = option(False, "print the ids and image names as JSON")


@dataclass
class CheckoutOptions(Options):
    version: int = option(help="the version (0: the workspace's model)", positional=True, metavar="VERSION")
    out: Path = option(help="model folder to write", positional=True, metavar="OUT")
    overwrite: bool = option(False, "replace an existing OUT")
    text: bool = option_of(ExportOptions, "text")


@dataclass
class RollbackOptions(Options):
    version: int = option(help="the version to serve again (0: the workspace's model)", positional=True,
                          metavar="VERSION")


def main(ws: Workspace, options: ReleaseOptions) -> dict:
    """Release the next version when the map changed since the current one; returns counts
    (``version``, or ``nothing_changed``)."""
    with workspace_lock(ws):
        if not options.remap:
            return run_stage(ws, "release", options, lambda ctx: _release(ctx, options, None, None))
        from colmap_cd.stages import remap
        store, _ = open_workspace(ws, readonly=True, full_model=False)
        try:
            _require_evidence(ws, store)
        finally:
            store.close()
        for stale in ws.root.glob(".release_*"):  # a release with --remap cut off (the lock is ours)
            shutil.rmtree(stale, ignore_errors=True)
        with tempfile.TemporaryDirectory(prefix=".release_", dir=ws.root) as tmp:
            merged = Path(tmp) / "merged"
            remapped = remap.main(ws, remap.RemapOptions(output=str(merged), progress=options.progress))
            return run_stage(ws, "release", options, lambda ctx: _release(ctx, options, remapped, merged))


def _require_evidence(ws: Workspace, store: Store) -> None:
    require_stage(store, "release", "evidence")


def _release(ctx, options: ReleaseOptions, remapped: dict | None, merged: Path | None) -> None:
    ws, store = ctx.ws, ctx.store
    _require_evidence(ws, store)
    base = _base_records(ws, store, ctx.input_model)
    parent = current_release(store)
    parent_records = version_records(store, base, parent)
    if remapped is not None and remapped.get("remapped"):
        new_model = pycolmap.Reconstruction(str(merged))
        points = {r.point3D_id for r in point_changes(store, changed_only=True)}
    else:
        new_model = pycolmap.Reconstruction(ctx.input_model)
        points = changed_points(store, options.min_confidence)
        filter_model(new_model, observations_of(new_model, points))
    changes = delta(parent_records, model_records(new_model))
    if not changes:
        ctx.counts.update(nothing_changed=True, current=parent)
        publish(ws, store, base, options.text)
        return
    records = apply(parent_records, changes)
    version = max([r.version for r in read_releases(store)], default=0) + 1
    significant = significant_images(ws, stage_model_dir(ws, store), points,
                                     view_points_from=view_point_ids_from(store))
    names = {i: image.name for i, image in ctx.input_model.images.items()}
    remap_counts = {k: remapped[k] for k in ("remapped", "sites", "sub_models", "registered_queries",
                                             "nothing_to_remap") if k in remapped} if remapped is not None else None
    changelog = {**changelog_between(parent_records, records), "parent": parent,
                 "significantly_changed_map_images": sorted(names[i] for i, s in significant.items() if s[3]),
                 **({"remap": remap_counts} if remap_counts is not None else {})}
    model = records_model(records)
    manifest = {
        "version": version, "parent": parent, "toolkit_version": __version__,
        "base": {"model": str(ws.sparse), "records_digest": records_digest(base)},
        "records_digest": records_digest(records),
        "batches": store.batches(),
        "runs": {r["stage"]: r["run_id"] for r in store.runs() if r["status"] == "finished"},
        "options": options.result_options(),
        "counts": model_counts(model),
        "checksums": model_checksums(model),
    }
    with store.transaction():
        add_release(store, Release(version, parent, utc_now(), "released", manifest, changelog), changes)
    publish(ws, store, base, options.text)
    ctx.counts.update(version=version, parent=parent, changes=len(changes),
                      stored_bytes=release_change_bytes(store)[version],
                      points3D_removed=len(changelog["points3D"]["removed"]),
                      points3D_added=len(changelog["points3D"]["added"]),
                      images_added=len(changelog["images"]["added"]),
                      significantly_changed_map_images=len(changelog["significantly_changed_map_images"]))


def version_records(store: Store, base: dict, version: int) -> dict:
    """The records of ``version``: the base with the changes of each version from its oldest
    ancestor down to it applied."""
    by_version = {r.version: r for r in read_releases(store)}
    if version != 0 and version not in by_version:
        known = ", ".join(str(v) for v in sorted(by_version)) or "none"
        raise InputError(f"no map version {version} (versions: 0, the workspace's model; {known})", path=store.path)
    chain = []
    while version != 0:
        chain.append(version)
        version = by_version[version].parent
    records = base
    for v in reversed(chain):
        records = apply(records, [Change(*row) for row in release_changes(store, v)])
    return records


def changelog_between(old: dict, new: dict) -> dict:
    """Points3D and images removed, added and changed from records ``old`` to ``new`` (ids;
    image names for images)."""
    out = {}
    for file in ("points3D", "images"):
        a, b = old[file], new[file]
        removed, added = sorted(a.keys() - b.keys()), sorted(b.keys() - a.keys())
        changed = sorted(k for k in a.keys() & b.keys() if a[k] != b[k])
        if file == "images":
            def name(records, k):
                return records[k].split("\n", 1)[0].split(" ", 9)[9]
            removed, added = [name(a, k) for k in removed], [name(b, k) for k in added]
            changed = [name(b, k) for k in changed]
        out[file] = {"removed": removed, "added": added, "changed": changed}
    return out


def model_counts(model: pycolmap.Reconstruction) -> dict:
    return {"cameras": model.num_cameras(), "images": model.num_reg_images(), "points3D": model.num_points3D(),
            "observations": model.compute_num_observations()}


def model_checksums(model: pycolmap.Reconstruction) -> dict[str, str]:
    """sha256 of each binary model file the model writes."""
    with tempfile.TemporaryDirectory(prefix="colmap_cd_release_") as tmp:
        model.write_binary(tmp)
        return {f: hashlib.sha256((Path(tmp) / f).read_bytes()).hexdigest() for f in MODEL_FILES
                if (Path(tmp) / f).is_file()}


def write_version(store: Store, base: dict, version: int, out: Path, overwrite: bool,
                  text: bool = False) -> Release | None:
    """Version ``version`` rebuilt into ``out`` (its model, binary or ``text``, and its
    manifest.json and changelog.json unless it is 0), checked against its manifest (the
    checksums are the binary files'); returns its release."""
    release = next((r for r in read_releases(store) if r.version == version), None)
    records = version_records(store, base, version)
    if release is not None and records_digest(records) != release.manifest["records_digest"]:
        raise InputError(f"map version {version} does not rebuild as released (the stored changes "
                         "do not give its records' digest)", path=store.path)
    model = records_model(records)
    with folder_written_atomically(out, overwrite) as tmp:
        if text:
            model.write_text(str(tmp))
        else:
            model.write_binary(str(tmp))
        if release is not None:
            written = (model_checksums(model) if text else
                       {f: hashlib.sha256((tmp / f).read_bytes()).hexdigest() for f in release.manifest["checksums"]})
            if {f: written.get(f) for f in release.manifest["checksums"]} != release.manifest["checksums"]:
                raise InputError(f"map version {version} rebuilt into other model files than the "
                                 "released ones (checksums differ)", path=store.path)
            (tmp / "manifest.json").write_text(json.dumps({**release.manifest, "created_at": release.created_at,
                                                           "status": release.status}, indent=1, sort_keys=True) + "\n")
            (tmp / "changelog.json").write_text(json.dumps(release.changelog, indent=1, sort_keys=True) + "\n")
    return release


def published_version(ws: Workspace) -> int | None:
    """The version WS/releases/current holds (its manifest's), 0 for the base, None when absent."""
    folder = current_folder(ws)
    if not ((folder / "images.bin").is_file() or (folder / "images.txt").is_file()):
        return None
    manifest = folder / "manifest.json"
    return json.loads(manifest.read_text())["version"] if manifest.is_file() else 0


def publish(ws: Workspace, store: Store, base: dict, text: bool | None = None) -> None:
    """WS/releases/current made the current version, unless it is already, as a text model or
    binary (``text``; None: as the folder is now, binary when there is none)."""
    current = current_release(store)
    if current == 0 and not read_releases(store):
        return  # nothing released yet: a VPS serves the workspace's model
    is_text = (current_folder(ws) / "images.txt").is_file()
    text = is_text if text is None else text
    if published_version(ws) != current or is_text != text:
        current_folder(ws).parent.mkdir(exist_ok=True)
        write_version(store, base, current, current_folder(ws), overwrite=True, text=text)
        log.info("%s: map version %d", current_folder(ws), current)


def _base_records(ws: Workspace, store: Store, model: pycolmap.Reconstruction | None = None) -> dict:
    """The workspace model's records, refused when they are not the base the releases were made from."""
    base = model_records(model if model is not None else read_model(ws.sparse))
    releases = read_releases(store)
    if releases and releases[0].manifest["base"]["records_digest"] != records_digest(base):
        raise InputError("the workspace's model is not the one the map versions were released from "
                         "(its records' digest differs); its versions cannot be rebuilt", path=ws.sparse)
    return base


def checkout(ws: Workspace, version: int, out: Path, overwrite: bool = False, text: bool = False) -> Release | None:
    """Write map version ``version`` as a COLMAP model folder ``out`` (binary, or ``text``)."""
    if Path(out).resolve() == Path(ws.sparse).resolve():
        raise InputError("refusing to overwrite the workspace's own model", path=out)
    store, _ = open_workspace(ws, readonly=True, full_model=False)
    try:
        return write_version(store, _base_records(ws, store), version, Path(out), overwrite, text)
    finally:
        store.close()


def rollback(ws: Workspace, version: int) -> list[int]:
    """Make ``version`` (older than the current one) current again; returns the versions withdrawn."""
    with workspace_lock(ws):
        store, _ = open_workspace(ws, full_model=False)
        try:
            current = current_release(store)
            if version >= current:
                raise InputError(f"map version {version} is not older than the current one ({current}); "
                                 "rollback goes back to an earlier version", path=ws.root)
            base = _base_records(ws, store)
            version_records(store, base, version)  # it exists
            with store.transaction():
                withdrawn = roll_back_to(store, version)
            publish(ws, store, base)
            return withdrawn
        finally:
            store.close()


def versions(ws: Workspace) -> list[dict]:
    """One row per version, 0 (the workspace's model) first: version, parent, created_at,
    status (base, released, withdrawn), current, counts, stored_bytes, changelog counts."""
    store, headers = open_workspace(ws, readonly=True, full_model=False)
    try:
        current, stored, releases = current_release(store), release_change_bytes(store), read_releases(store)
        rows = [{"version": 0, "parent": None, "created_at": None, "status": "base", "current": current == 0,
                 "counts": {"images": len(headers.images), "points3D": headers.num_points3D}, "stored_bytes": 0}]
        for r in releases:
            rows.append({"version": r.version, "parent": r.parent, "created_at": r.created_at, "status": r.status,
                         "current": r.version == current, "counts": r.manifest["counts"],
                         "stored_bytes": stored.get(r.version, 0), "batches": r.manifest["batches"],
                         "points3D_removed": len(r.changelog["points3D"]["removed"]),
                         "points3D_added": len(r.changelog["points3D"]["added"]),
                         "images_added": len(r.changelog["images"]["added"]),
                         "significantly_changed_map_images": len(r.changelog["significantly_changed_map_images"])})
        published = published_version(ws)
        if releases and published != current:
            log.warning("%s holds version %s, not the current %d: the next release or rollback rewrites it",
                        current_folder(ws), published, current)
        return rows
    finally:
        store.close()


def diff(ws: Workspace, a: int, b: int) -> dict:
    """Points3D and images removed, added and changed from version ``a`` to version ``b``."""
    store, _ = open_workspace(ws, readonly=True, full_model=False)
    try:
        base = _base_records(ws, store)
        changes = changelog_between(version_records(store, base, a), version_records(store, base, b))
        return {"from": a, "to": b, **changes}
    finally:
        store.close()


def unreleased_batches(ws: Workspace) -> list[str]:
    """The workspace's query batches that the current version does not include, oldest first."""
    with Store(ws.database, readonly=True) as store:
        current = current_release(store)
        included = set(next((r.manifest["batches"] for r in read_releases(store) if r.version == current), []))
        return [b for b in store.batches() if b not in included]


def pending_change_fraction(ws: Workspace, min_confidence: float = ReleaseOptions.min_confidence) -> float:
    """The share of the workspace model's 3D points that a release now would leave out or put
    back against the current version (filtered releases; points left with one observation are
    not counted)."""
    store, headers = open_workspace(ws, readonly=True, full_model=False)
    try:
        current = current_release(store)
        base = _base_records(ws, store)
        base_ids = set(base["points3D"])
        kept = set(version_records(store, base, current)["points3D"])
        would_remove = changed_points(store, min_confidence) & base_ids
        return len(would_remove ^ (base_ids - kept)) / max(len(base_ids), 1)
    finally:
        store.close()


def read_releases(store: Store) -> list[Release]:
    """Every version, oldest first."""
    return [Release(r[0], r[1], r[2], r[3], json.loads(r[4]), json.loads(r[5])) for r in store.conn.execute(
        "SELECT version, parent, created_at, status, manifest, changelog FROM cd_releases ORDER BY version")]


def current_release(store: Store) -> int:
    """The version a VPS should serve: the last released one not withdrawn, or the one a
    rollback made current (cd_meta current_release); 0 (the workspace's model) before any."""
    value = store.meta().get("current_release")
    return int(value) if value is not None else 0


def add_release(store: Store, release: Release, changes) -> None:
    """A new version and its model_records.Change rows; it becomes the current one."""
    store.conn.execute("INSERT INTO cd_releases (version, parent, created_at, status, manifest, changelog)"
                       " VALUES (?, ?, ?, ?, ?, ?)",
                       (release.version, release.parent, release.created_at, release.status,
                       json.dumps(release.manifest, sort_keys=True), json.dumps(release.changelog, sort_keys=True)))
    store.conn.executemany("INSERT INTO cd_release_changes (version, file, key, kind, payload)"
                           " VALUES (?, ?, ?, ?, ?)",
                           ((release.version, c.file, c.key, c.kind,
                            None if c.payload is None else zlib.compress(c.payload.encode(), 6)) for c in changes))
    store.set_meta("current_release", str(release.version))


def release_changes(store: Store, version: int) -> list[tuple[str, int, str, str | None]]:
    """(file, key, kind, payload) of one version against its parent."""
    rows = store.conn.execute("SELECT file, key, kind, payload FROM cd_release_changes WHERE version = ?"
                              " ORDER BY file, key", (version,)).fetchall()
    return [(f, k, kind, None if p is None else zlib.decompress(p).decode()) for f, k, kind, p in rows]


def release_change_bytes(store: Store) -> dict[int, int]:
    """{version: bytes its change rows hold (compressed payloads, and 16 for a row's keys)}."""
    return dict(store.conn.execute("SELECT version, sum(coalesce(length(payload), 0) + 16) FROM cd_release_changes"
                                   " GROUP BY version"))


def roll_back_to(store: Store, version: int) -> list[int]:
    """Make ``version`` current; the versions released after it are withdrawn (kept).
    Returns the versions withdrawn."""
    later = [r[0] for r in store.conn.execute("SELECT version FROM cd_releases WHERE version > ?"
                                              " AND status = 'released' ORDER BY version", (version,))]
    store.conn.execute("UPDATE cd_releases SET status = 'withdrawn' WHERE version > ?", (version,))
    store.set_meta("current_release", str(version))
    return later
