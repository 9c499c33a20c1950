"""Filtered export: no changed 3D point left (or, on the paper's path, no marked observation), the
workspace untouched, and COLMAP 3.8 reads what was written."""


import pycolmap
import pytest
from conftest import colmap_model_analyzer
from helpers import cd_rows, sparse_checksums

from colmap_cd.cli import main as cli
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.stages import export
from colmap_cd.stages.aggregate import observation_changes
from colmap_cd.stages.evidence import point_changes


def test_export_removes_exactly_the_changed_points(remapped_street):
    ws = remapped_street
    original = pycolmap.Reconstruction(ws.sparse)
    exported = pycolmap.Reconstruction(ws.root / "filtered")
    with Store(ws.database) as s:
        changed = {r.point3D_id for r in point_changes(s) if r.confidence >= 0.9}
        run = [r for r in s.runs() if r["stage"] == "export"][-1]
    marked = {(el.image_id, el.point2D_idx) for p in changed for el in original.points3D[p].track.elements}
    assert len(changed) > 1000 and run["status"] == "finished" and run["counts"]["points_changed"] == len(changed)
    assert not changed & set(exported.points3D.keys())
    kept = 0
    for image_id, image in original.images.items():
        out = exported.images[image_id]
        assert out.cam_from_world().matrix() == pytest.approx(image.cam_from_world().matrix())
        for idx in image.get_observation_point2D_idxs():
            if (image_id, idx) in marked:
                assert not out.points2D[idx].has_point3D()
            elif out.points2D[idx].has_point3D():
                kept += 1
                # A surviving observation still sees the same point.
                assert out.points2D[idx].point3D_id == image.points2D[idx].point3D_id
    assert kept == exported.compute_num_observations() == run["counts"]["observations_after"]
    assert all(p.track.length() >= 2 for p in exported.points3D.values())
    assert run["counts"]["points3D_removed"] == original.num_points3D() - exported.num_points3D() > 0


def test_colmap_reads_the_exported_model(remapped_street):
    exported = pycolmap.Reconstruction(remapped_street.root / "filtered")
    counts = colmap_model_analyzer(remapped_street.root / "filtered")
    assert counts["Images"] == counts["Registered images"] == exported.num_reg_images() == 48
    assert counts["Points"] == exported.num_points3D() and counts["Observations"] == exported.compute_num_observations()


def test_export_leaves_the_workspace_untouched_and_refuses_to_overwrite(propagated_street, copy_workspace, tmp_path,
                                                                      capsys):
    ws = copy_workspace(propagated_street)
    before = sparse_checksums(ws.sparse)
    out = tmp_path / "direct"
    assert cli(["export", str(ws.root), "--out", str(out), "--include", "direct", "--text", "--quiet"]) == 0
    assert "removed" in capsys.readouterr().out
    assert sparse_checksums(ws.sparse) == before
    direct = pycolmap.Reconstruction(out)
    with Store(ws.database) as s:
        indirect = observation_changes(s, "indirect")
        runs = len(s.runs())
    # Indirect marks are kept with --include direct (where their point survived).
    assert any(direct.images[i].points2D[j].has_point3D() for i, j, _ in indirect)
    assert (out / "points3D.txt").is_file()
    assert cli(["export", str(ws.root), "--out", str(out)]) == 2
    assert "exists already (pass --overwrite to replace it)" in capsys.readouterr().err
    with pytest.raises(InputError, match="refusing to overwrite the workspace's own model"):
        export.main(ws, export.ExportOptions(output=str(ws.sparse), overwrite=True))
    with Store(ws.database) as s:
        assert len(s.runs()) == runs  # refused before anything was recorded
    with pytest.raises(InputError, match="--include must be one of points, direct, all"):
        export.ExportOptions(output="x", include="some")


def test_export_before_change_detection_is_an_input_error(aligned_street, copy_workspace, tmp_path):
    ws = copy_workspace(aligned_street)
    before = cd_rows(ws.database)
    with pytest.raises(InputError, match="export needs the results of evidence, and there are none; "
                                         "run 'colmap-cd evidence' first"):
        export.main(ws, export.ExportOptions(output=str(tmp_path / "out")))
    assert not (tmp_path / "out").exists()
    assert cd_rows(ws.database) == before  # not even a cd_runs row: nothing was done
