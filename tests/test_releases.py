"""Map releases: versions kept as deltas, rebuilt by checkout exactly as released, compared by
diff, withdrawn by rollback, and read by COLMAP 3.8."""

import hashlib
import json

import pycolmap
import pytest
from conftest import colmap_model_analyzer
from helpers import cd_rows, sparse_checksums

from colmap_cd.cli import main as cli
from colmap_cd.colmap.model_records import apply, delta, model_records, records_digest, records_model
from colmap_cd.colmap.models import filter_model, observations_of
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.stages.evidence import point_changes
from colmap_cd.tools import releases


def _files(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.suffix == ".bin"}


def _run(capsys, *argv):
    code = cli([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_records_rebuild_a_model_exactly_and_deltas_cost_what_changed(street, tmp_path):
    model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    base = model_records(model)
    filtered = pycolmap.Reconstruction(model)
    filter_model(filtered, observations_of(filtered, sorted(model.points3D)[:200]))
    changes = delta(base, model_records(filtered))
    assert records_digest(apply(base, changes)) == records_digest(model_records(filtered))
    # Images only lose observations: their change is the point ids, not their keypoints.
    assert {c.kind for c in changes if c.file == "images"} == {"point_ids"}
    assert sum(len(c.payload or "") for c in changes) < 0.05 * sum(len(r) for f in base.values() for r in f.values())
    written, rebuilt = tmp_path / "written", tmp_path / "rebuilt"
    written.mkdir(), rebuilt.mkdir()
    filtered.write_binary(str(written))
    records_model(apply(base, changes)).write_binary(str(rebuilt))
    assert _files(written) == _files(rebuilt)


def test_release_checkout_diff_and_rollback(propagated_street, copy_workspace, tmp_path, capsys):
    ws = copy_workspace(propagated_street)
    before = sparse_checksums(ws.sparse)
    code, out, err = _run(capsys, "release", ws.root, "--quiet")
    assert code == 0, err
    assert out.startswith("version 1 (from 0): ") and "3D points removed" in out
    current = ws.root / "releases" / "current"
    v1 = _files(current)
    manifest = json.loads((current / "manifest.json").read_text())
    assert manifest["version"] == 1 and manifest["checksums"] == v1 and manifest["batches"]
    # Version 1 is what export writes with the same confidence.
    assert _run(capsys, "export", ws.root, "--out", tmp_path / "export", "--quiet")[0] == 0
    assert _files(tmp_path / "export") == v1

    code, out, _ = _run(capsys, "release", ws.root, "--quiet")
    assert code == 0 and "has not changed since version 1: no new version" in out
    # --text: the current folder as COLMAP's text model, the same version; back to binary after.
    assert _run(capsys, "release", ws.root, "--text", "--quiet")[0] == 0
    assert (current / "images.txt").is_file() and not list(current.glob("*.bin"))
    assert json.loads((current / "manifest.json").read_text())["version"] == 1
    assert (records_digest(model_records(pycolmap.Reconstruction(current)))
            == records_digest(model_records(pycolmap.Reconstruction(tmp_path / "export"))))
    assert _run(capsys, "release", ws.root, "--quiet")[0] == 0
    assert _files(current) == v1
    # A lower confidence removes more points: version 2, against version 1.
    assert _run(capsys, "release", ws.root, "--min-confidence", "0.5", "--quiet")[0] == 0
    v2 = _files(current)
    assert v2 != v1
    code, out, _ = _run(capsys, "diff", ws.root, "1", "2", "--json")
    d = json.loads(out)
    assert d["points3D"]["removed"] and not d["points3D"]["added"] and not d["images"]["added"]
    with Store(ws.database, readonly=True) as s:
        confident = {r.point3D_id for r in point_changes(s) if (r.confidence or 0) >= 0.9}
        loose = {r.point3D_id for r in point_changes(s) if (r.confidence or 0) >= 0.5}
    assert set(d["points3D"]["removed"]) <= loose - confident

    for version, files in ((1, v1), (2, v2)):
        out_dir = tmp_path / f"v{version}"
        code, out, err = _run(capsys, "checkout", ws.root, version, out_dir)
        assert code == 0 and "checksums as released" in out, err
        assert _files(out_dir) == files
    assert _run(capsys, "checkout", ws.root, 0, tmp_path / "v0")[0] == 0
    assert (records_digest(model_records(pycolmap.Reconstruction(tmp_path / "v0")))
            == records_digest(model_records(pycolmap.Reconstruction(ws.sparse))))
    # --text: the same version as COLMAP's text model, checked against the released checksums.
    code, out, err = _run(capsys, "checkout", ws.root, 2, tmp_path / "v2_text", "--text")
    assert code == 0 and "checksums as released" in out, err
    assert {p.name for p in (tmp_path / "v2_text").iterdir()} >= {"cameras.txt", "images.txt", "points3D.txt"}
    assert not list((tmp_path / "v2_text").glob("*.bin"))
    assert (records_digest(model_records(pycolmap.Reconstruction(tmp_path / "v2_text")))
            == records_digest(model_records(pycolmap.Reconstruction(tmp_path / "v2"))))

    code, out, _ = _run(capsys, "rollback", ws.root, "1")
    assert code == 0 and "withdrawn: 2" in out
    assert _files(current) == v1
    rows = {r["version"]: r for r in json.loads(_run(capsys, "versions", ws.root, "--json")[1])}
    assert rows[1]["current"] and rows[2]["status"] == "withdrawn" and rows[0]["status"] == "base"
    assert 0 < rows[1]["stored_bytes"] < 0.2 * sum(p.stat().st_size for p in ws.sparse.iterdir())
    # Released again from version 1: version 3, the same model as the withdrawn 2.
    assert _run(capsys, "release", ws.root, "--min-confidence", "0.5", "--quiet")[0] == 0
    rows = {r["version"]: r for r in json.loads(_run(capsys, "versions", ws.root, "--json")[1])}
    assert rows[3]["current"] and rows[3]["parent"] == 1 and _files(current) == v2
    assert sparse_checksums(ws.sparse) == before

    counts = colmap_model_analyzer(tmp_path / "v2")
    assert counts["Points"] == manifest_counts(ws, 2)["points3D"]
    assert counts["Registered images"] == manifest_counts(ws, 2)["images"]


def manifest_counts(ws, version):
    with Store(ws.database, readonly=True) as s:
        return next(r for r in releases.read_releases(s) if r.version == version).manifest["counts"]


def test_release_with_remap_adds_the_queries_and_checks_out_as_released(quarter_propagated, copy_workspace, tmp_path,
                                                                        capsys):
    ws = copy_workspace(quarter_propagated)
    code, out, err = _run(capsys, "release", ws.root, "--remap", "--quiet")
    assert code == 0, err
    current = ws.root / "releases" / "current"
    changelog = json.loads((current / "changelog.json").read_text())
    assert changelog["remap"]["remapped"] and changelog["images"]["added"] and changelog["points3D"]["added"]
    assert _run(capsys, "checkout", ws.root, 1, tmp_path / "v1")[0] == 0
    assert _files(tmp_path / "v1") == _files(current)
    counts = colmap_model_analyzer(tmp_path / "v1")
    assert counts["Registered images"] == 48 + len(changelog["images"]["added"])


def test_bad_release_commands_are_one_line_exit_2_and_change_nothing(propagated_street, aligned_street,
                                                                     copy_workspace, tmp_path, capsys):
    ws = copy_workspace(propagated_street)
    assert _run(capsys, "release", ws.root, "--quiet")[0] == 0
    rows = cd_rows(ws.database)
    for argv, message in (
            (("checkout", ws.root, 7, tmp_path / "x"), "no map version 7 (versions: 0, the workspace's model; 1)"),
            (("checkout", ws.root, 1, ws.sparse), "refusing to overwrite the workspace's own model"),
            (("rollback", ws.root, 1), "is not older than the current one (1)"),
            (("diff", ws.root, 0, 5), "no map version 5"),
            (("release", ws.root, "--min-confidence", "1.5"), "must be in (0, 1)")):
        code, out, err = _run(capsys, *argv)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert cd_rows(ws.database) == rows and not (tmp_path / "x").exists()
    early = copy_workspace(aligned_street)
    code, _, err = _run(capsys, "release", early.root, "--quiet")
    assert code == 2 and "release needs the results of evidence" in err


def test_a_release_cut_off_before_its_folder_is_repaired_by_the_next(propagated_street, copy_workspace, monkeypatch,
                                                                    caplog):
    ws = copy_workspace(propagated_street)
    releases.main(ws, releases.ReleaseOptions(progress=False))
    v1 = _files(releases.current_folder(ws))

    def killed(*args, **kwargs):
        raise KeyboardInterrupt
    with monkeypatch.context() as m:
        m.setattr(releases, "write_version", killed)
        with pytest.raises(KeyboardInterrupt):
            releases.main(ws, releases.ReleaseOptions(min_confidence=0.5, progress=False))
    assert _files(releases.current_folder(ws)) == v1  # the folder still serves version 1
    rows = releases.versions(ws)
    assert rows[-1]["version"] == 2 and rows[-1]["current"]
    assert "holds version 1, not the current 2" in caplog.text
    releases.main(ws, releases.ReleaseOptions(min_confidence=0.5, progress=False))  # nothing new: repaired
    assert releases.published_version(ws) == 2
    with pytest.raises(InputError, match="no map version 3"):
        releases.checkout(ws, 3, ws.root / "x")


def test_the_workspace_decides_when_a_release_is_due(propagated_street, copy_workspace, tmp_path):
    from colmap_cd.stages.export import changed_points
    from colmap_cd.tools.watch import WatchOptions, _release_due
    ws, inbox = copy_workspace(propagated_street), tmp_path / "inbox"
    inbox.mkdir()
    pending = releases.pending_change_fraction(ws)
    with Store(ws.database, readonly=True) as s:
        marked = len(changed_points(s, releases.ReleaseOptions.min_confidence))
        batches = s.batches()
    assert 0 < pending and abs(pending - marked / pycolmap.Reconstruction(ws.sparse).num_points3D()) < 0.01
    assert _release_due(ws, inbox, WatchOptions(release_when_changed=pending * 0.9))
    assert not _release_due(ws, inbox, WatchOptions(release_when_changed=min(0.99, pending * 1.1)))
    # Batches count from the store: a watcher started per batch (cron) counts them too.
    assert releases.unreleased_batches(ws) == batches
    assert _release_due(ws, inbox, WatchOptions(release_every=len(batches)))
    assert not _release_due(ws, inbox, WatchOptions(release_every=len(batches) + 1))
    (inbox / batches[-1]).mkdir()
    (inbox / batches[-1] / "READY").touch()  # still in the inbox: in progress, not counted
    assert not _release_due(ws, inbox, WatchOptions(release_every=len(batches)))
    releases.main(ws, releases.ReleaseOptions(progress=False))
    assert releases.pending_change_fraction(ws) == 0 and releases.unreleased_batches(ws) == []
    assert not _release_due(ws, inbox, WatchOptions(release_when_changed=1e-9, release_every=1))
