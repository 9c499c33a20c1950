"""Maps whose features are not COLMAP's SIFT: init builds their SIFT view (colmap/sift_view.py)
and the stages run on it unchanged: a database without descriptors (as hloc writes), a model
folder without a database, and a map whose 3D points hang on ORB keypoints
(tools/synth/variants.py), each against the sample's own SIFT map on the quarter street."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from helpers import sparse_checksums

from colmap_cd.colmap.sift_view import (
    associate,
    extra_ties,
    stage_model_dir,
    untied_observations,
    view_point_ids_from,
)
from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.stages.detect import DetectOptions, map_masks_of
from colmap_cd.stages.detect import main as detect_main
from colmap_cd.stages.evidence import EvidenceOptions, judged_votes, point_changes, point_evidence
from colmap_cd.stages.evidence import main as evidence_main
from colmap_cd.stages.export import ExportOptions
from colmap_cd.stages.export import main as export
from colmap_cd.tools.evaluate import evaluate_points
from colmap_cd.tools.synth.variants import model_folder, orb_map, without_descriptors
from colmap_cd.tools.synth.workspaces import sample_workspace

STAGES = ("pairs", "align", "detect", "aggregate", "describe", "propagate", "evidence")
OPTIONS = {"aggregate": {"min_pairs": 5}}  # as quarter_propagated


def cli(*args):
    return subprocess.run([sys.executable, "-m", "colmap_cd.cli", *map(str, args)], capture_output=True, text=True)


def test_associate_ties_each_observation_to_one_keypoint_within_the_radius():
    observed = np.array([[10.0, 10.0], [50.0, 50.0], [80.0, 20.0]])
    # Two keypoints at one place (two orientations of one blob), one 2 px off, one far.
    sift = np.array([[10.0, 10.0], [10.0, 10.0], [52.0, 50.0], [200.0, 200.0], [80.0, 24.0]])
    tied = associate(sift, observed, radius_px=3.0)
    assert sorted(tied[:2].tolist()) == [-1, 0]  # one of the two, never both
    assert tied[2:].tolist() == [1, -1, -1]  # 4 px is beyond the radius
    assert (associate(sift, observed[:0]) == -1).all() and len(associate(sift[:0], observed)) == 0


def _points(ws, gt):
    result = evaluate_points(ws, gt)["all"]
    return result["precision"], result["recall"]


@pytest.fixture(scope="module")
def sift_figures(quarter_propagated, quarter_street):
    return _points(quarter_propagated, quarter_street / "gt" / "points3D_state.txt")


@pytest.fixture(scope="module")
def hloc_workspace(quarter_street, tmp_path_factory):
    """The quarter street's map without descriptors (as hloc writes it) through the chain."""
    folder = tmp_path_factory.mktemp("hloc")
    variant = without_descriptors(quarter_street / "map", folder / "hloc_map")
    before = sparse_checksums(variant / "sparse" / "0")
    ws = sample_workspace(folder / "ws", quarter_street, STAGES, batch="quarter", options=OPTIONS, map_dir=variant)
    assert sparse_checksums(ws.sparse) == before
    return ws


def test_a_map_without_descriptors_gets_the_maps_own_sift_back(hloc_workspace, quarter_street, quarter_propagated,
                                                               sift_figures):
    ws = hloc_workspace
    with Store(ws.database, readonly=True) as view, Store(quarter_propagated.database, readonly=True) as sift:
        assert view.has_sift_view() and not sift.has_sift_view()
        map_ids = set(pycolmap.Reconstruction(ws.sparse).reg_image_ids())
        assert not map_ids & set(view.descriptor_shapes())  # COLMAP's rows untouched: still none
        for image_id in (1, 24, 48):
            assert np.array_equal(view.keypoints(image_id), sift.keypoints(image_id))
            assert np.array_equal(view.descriptors(image_id), sift.descriptors(image_id))
        assert json.loads(view.meta()["sift_view"])["share_seen"] == 1.0
    precision, recall = _points(ws, quarter_street / "gt" / "points3D_state.txt")
    assert abs(precision - sift_figures[0]) <= 0.03 and abs(recall - sift_figures[1]) <= 0.03


def test_a_model_folder_without_a_database_runs_as_the_sift_map(quarter_street, sift_figures, tmp_path):
    variant = model_folder(quarter_street / "map", tmp_path / "export", text=True)
    out = cli("init", variant)
    assert out.returncode == 0, out.stderr
    assert "no database; wrote" in out.stdout and "SIFT view of the map" in out.stdout
    ws = sample_workspace(tmp_path / "ws", quarter_street, STAGES, batch="quarter", options=OPTIONS,
                          map_dir=variant)
    precision, recall = _points(ws, quarter_street / "gt" / "points3D_state.txt")
    assert abs(precision - sift_figures[0]) <= 0.03 and abs(recall - sift_figures[1]) <= 0.03


@pytest.fixture(scope="module")
def orb_workspace(quarter_street, tmp_path_factory):
    folder = tmp_path_factory.mktemp("orb")
    variant = folder / "orb_map"
    counts = orb_map(quarter_street / "map", variant, quarter_street / "gt", num_threads=1)
    assert counts["points3D"] > 5000
    return sample_workspace(folder / "ws", quarter_street, STAGES, batch="quarter", options=OPTIONS,
                            map_dir=variant)


def test_a_map_on_orb_keypoints_finds_the_changed_points_of_its_own_model(orb_workspace, sift_figures, tmp_path):
    ws = orb_workspace
    with Store(ws.database, readonly=True) as store:
        assert store.descriptor_shapes()[1][1] == 32  # ORB's, left as they were
        assert store.has_sift_view()
    precision, recall = _points(ws, ws.root / "gt_points3D_state.txt")
    # Its own points, its own ground truth: no worse than the SIFT map's by more than 0.03.
    assert precision >= sift_figures[0] - 0.03 and recall >= sift_figures[1] - 0.03
    # export filters the map's own model: its ORB keypoints, its points.
    counts = export(ws, ExportOptions(output=str(tmp_path / "filtered"), progress=False))
    own = pycolmap.Reconstruction(ws.sparse)
    filtered = pycolmap.Reconstruction(tmp_path / "filtered")
    assert {i: im.num_points2D() for i, im in filtered.images.items()} == \
        {i: im.num_points2D() for i, im in own.images.items()}
    assert counts["points3D_removed"] > 0.5 * counts["points_changed"]
    assert set(filtered.point3D_ids()) <= set(own.point3D_ids())


def test_observations_without_a_view_keypoint_are_judged_by_the_masks_over_them(orb_workspace):
    """A 3D point no SIFT keypoint stands for, or lies near, in any of its images has no vote
    of its own: the map-side masks of its images' aligned and probed pairs judge it (one vote
    inside each, none outside), as they judge the keypoints they cover."""
    ws = orb_workspace
    with Store(ws.database, readonly=True) as store:
        untied = untied_observations(ws, store)
        _, _, near_a_keypoint = extra_ties(store, untied)
        view = pycolmap.Reconstruction(stage_model_dir(ws, store))
        tied = {p for p, point in view.points3D.items() if point.track.length()}  # a view keypoint stands for it
        covers = {}  # point -> map image -> aligned or probed pairs whose map-side mask covers it
        for image_id, xy, point_ids in untied:
            for _, _, _, mask in map_masks_of(store, image_id):
                inside = mask[xy[:, 1].astype(int), xy[:, 0].astype(int)] > 0
                for p in point_ids[inside].tolist():
                    covers.setdefault(p, {}).setdefault(image_id, 0)
                    covers[p][image_id] += 1
        rows = {r.point3D_id: r for r in point_changes(store)}
    alone = set().union(*(set(p.tolist()) for _, _, p in untied)) - tied - set(near_a_keypoint.tolist())
    # The default image cap counts 3 masks of one image; with the prior that makes it changed.
    judged = [p for p in alone if max(covers.get(p, {0: 0}).values()) >= 3]
    assert len(judged) >= 5
    assert all(rows[p].source == "pairs" and rows[p].changed for p in judged)
    assert all(p not in rows or rows[p].source != "pairs" for p in alone - set(covers))


def test_the_views_own_points_are_judged_and_never_reported(orb_workspace, hloc_workspace):
    """Its keypoints that stand for no ORB observation are triangulated into points of the
    view's own: in the view model beside the model's, judged by detect, and kept out of the
    point tables, whose ids are the model's."""
    ws = orb_workspace
    with Store(ws.database, readonly=True) as store:
        own_points = store.view_points()
        first = view_point_ids_from(store)
        stands_for = store.view_point2D_idx()
        view = pycolmap.Reconstruction(stage_model_dir(ws, store))
        votes = judged_votes(store)
        reported = {r.point3D_id for r in point_changes(store)}
        evidence_ids = {row[0] for row in point_evidence(store)}
        summary = json.loads(store.meta()["sift_view"])
    model_ids = set(pycolmap.Reconstruction(ws.sparse).point3D_ids())
    assert len(own_points) > 1000 and summary["view_points"] == len(own_points)
    assert first == max(model_ids) + 1
    assert set(view.point3D_ids()) == model_ids | {first + i for i, _, _ in own_points}
    for view_point_id, xyz, observations in own_points[::97]:
        assert len(observations) >= 2 and np.allclose(view.points3D[first + view_point_id].xyz, xyz)
        assert all(stands_for[i][k] == -1 for i, k in observations.tolist())  # no observation of the model
    keypoint_point = {(i, k): first + v for v, _, obs in own_points for i, k in obs.tolist()}
    judged = sum((i, k) in keypoint_point for i, k in zip(votes["map_image_id"].tolist(),
                                                           votes["point2D_idx"].tolist()))
    assert judged > 0.2 * len(votes["map_image_id"])
    assert reported and reported <= model_ids and evidence_ids <= model_ids
    with Store(hloc_workspace.database, readonly=True) as store:  # the map's own SIFT: nothing to add
        assert not store.view_points() and view_point_ids_from(store) is None


def test_a_run_that_replaces_results_reads_the_view_as_the_first(orb_workspace, copy_workspace):
    """A second run of a stage computes in a staging database with the workspace's attached
    behind it: it reads the view there too (not the ORB model's keypoints), and a run back at
    the first options gives the first states."""
    ws = copy_workspace(orb_workspace)

    def changed():
        with Store(ws.database, readonly=True) as store:
            return {r.point3D_id for r in point_changes(store, changed_only=True)}
    first = changed()
    assert len(first) > 500
    evidence_main(ws, EvidenceOptions(min_confidence=0.7, progress=False))
    assert changed() != first
    evidence_main(ws, EvidenceOptions(progress=False))
    assert changed() == first


def test_a_view_that_gains_its_own_points_is_judged_again(orb_workspace, quarter_street, copy_workspace):
    """A view made before its own points (cd_ schema 6) gets them at the next init; detect's
    results then stand for another view, and its next run judges every pair again."""
    ws = copy_workspace(orb_workspace)
    detect = DetectOptions(semantics=f"labels:{quarter_street / 'gt' / 'semantics'}", progress=False)

    def votes_on_untied_keypoints() -> int:
        """Judged votes on view keypoints that stand for no observation of the model: only the
        view's own points give those a 3D point."""
        with Store(ws.database, readonly=True) as store:
            stands_for = store.view_point2D_idx()
            votes = judged_votes(store)
        return sum(stands_for[i][k] == -1 for i, k in zip(votes["map_image_id"].tolist(),
                                                           votes["point2D_idx"].tolist()))
    assert votes_on_untied_keypoints() > 1000
    with Store(ws.database) as store:
        summary = json.loads(store.meta()["sift_view"])
        with store.transaction():  # the view as cd_ schema 6 made it
            store.replace_view_points([])
            store.set_meta("sift_view", json.dumps({k: v for k, v in summary.items() if not k.startswith("view_point")},
                                                   sort_keys=True))
    detect_main(ws, detect)
    assert votes_on_untied_keypoints() == 0
    assert init_workspace(ws)["sift_view"]["view_points"] == summary["view_points"]
    detect_main(ws, detect)
    assert votes_on_untied_keypoints() > 1000


def test_localize_matches_queries_against_the_views_points(orb_workspace, quarter_street, tmp_path):
    ws = orb_workspace
    held_out = quarter_street / "localization"
    out = cli("localize", "--model", ws.sparse, "--database", ws.database, "--images", held_out / "images",
              "--intrinsics", quarter_street / "localization" / "intrinsics.txt", "--out", tmp_path / "poses.txt")
    assert out.returncode == 0, out.stderr
    out = cli("evaluate", "localization", "--poses", tmp_path / "poses.txt", "--gt",
              quarter_street / "localization" / "poses_true.txt", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    print(result)
    assert result["localized"] >= 10 and result["median_error_m"] < 0.1  # of the 12 held-out images


def _hloc_features(map_dir: Path, out: Path) -> Path:
    """The map's SIFT in hloc's features.h5 layout (its ``sift`` configuration): a group per image
    with keypoints (N, 2), pixel centres at 0, and descriptors (128, N) float16, rootsift."""
    import h5py
    model = pycolmap.Reconstruction(map_dir / "sparse" / "0")
    with Store(map_dir / "database.db", readonly=True) as store, h5py.File(out, "w") as h5:
        for image_id in model.reg_image_ids():
            group = h5.create_group(model.images[image_id].name)
            group["keypoints"] = store.keypoints(image_id)[:, :2] - 0.5
            group["descriptors"] = (store.descriptors(image_id).astype(np.float32) / 512).T.astype(np.float16)
    return out


def test_hlocs_sift_features_h5_is_read_not_extracted_again(quarter_street, tmp_path):
    h5 = _hloc_features(quarter_street / "map", tmp_path / "feats-sift.h5")
    variant = without_descriptors(quarter_street / "map", tmp_path / "hloc")
    out = cli("init", variant, "--features", h5)
    assert out.returncode == 0, out.stderr
    assert "SIFT view of the map" in out.stdout and "re-extracted as queries will be" in out.stdout
    with Store(variant / "database.db", readonly=True) as view, \
            Store(quarter_street / "map" / "database.db", readonly=True) as sift:
        for image_id in pycolmap.Reconstruction(variant / "sparse" / "0").reg_image_ids():
            assert np.array_equal(view.keypoints(image_id), sift.keypoints(image_id))
            assert np.array_equal(view.descriptors(image_id), sift.descriptors(image_id))
        assert json.loads(view.meta()["sift_view"])["share_seen"] == 1.0
    # Not this map's features, or not SIFT: one line, exit 2.
    other = without_descriptors(quarter_street / "map", tmp_path / "other")
    import h5py
    with h5py.File(h5, "a") as f:
        name = sorted(f)[0]
        del f[name]["keypoints"]
        f[name]["keypoints"] = np.zeros((5, 2), np.float32)
    out = cli("init", other, "--features", h5)
    assert out.returncode == 2 and f"the keypoints of {name!r} are not the database's" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    out = cli("init", other, "--features", tmp_path / "missing.h5")
    assert out.returncode == 2 and "no such file" in out.stderr


def test_bad_maps_are_one_line_errors_and_write_nothing(quarter_street, tmp_path):
    variant = model_folder(quarter_street / "map", tmp_path / "no_images")
    (variant / "images" / "map_0007_R.jpg").unlink()
    out = cli("init", variant)
    assert out.returncode == 2 and "map_0007_R.jpg" in out.stderr and "is missing" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert not (variant / "database.db").exists() and not list(variant.glob(".database-*"))
    hloc = without_descriptors(quarter_street / "map", tmp_path / "hloc")
    out = cli("init", hloc, "--sift-view", "never")
    assert out.returncode == 2 and "keypoints but no descriptors" in out.stderr
    with pytest.raises(InputError, match="run 'colmap-cd init .*' to build its SIFT view"):
        from colmap_cd.colmap.workspace import open_workspace
        with Store(hloc / "database.db") as store:
            from colmap_cd.db.schema import create_or_migrate_schema
            create_or_migrate_schema(store, {})  # cd_ tables without the view: as a killed init leaves them
        open_workspace(Workspace.at(hloc))
    init_workspace(Workspace.at(hloc), progress=False)  # init again builds the view
    with Store(hloc / "database.db", readonly=True) as store:
        assert store.has_sift_view()
    # The view belongs to the model it was built from: another model is refused, in one line.
    model = pycolmap.Reconstruction(hloc / "sparse" / "0")
    model.delete_point3D(min(model.point3D_ids()))
    model.write(str(hloc / "sparse" / "0"))
    out = cli("pairs", hloc)
    assert out.returncode == 2 and "not the one init built the map's SIFT view from" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_remap_and_release_write_the_maps_own_model(orb_workspace, copy_workspace, tmp_path):
    """remap merges the queries into the ORB map's own model, tied to its points through the
    view; release --remap versions that model; the map images keep their ORB keypoints."""
    from colmap_cd import api
    ws = copy_workspace(orb_workspace)
    own = pycolmap.Reconstruction(ws.sparse)
    counts = api.remap(ws, api.RemapOptions(output=str(tmp_path / "remapped"), progress=False))
    assert counts["remapped"] and counts["new_images"] >= 3 and counts["map_points_tied"] > 0
    merged = pycolmap.Reconstruction(tmp_path / "remapped")
    assert all(merged.images[i].num_points2D() == im.num_points2D() for i, im in own.images.items())
    assert counts["median_centre_error_to_vps_after_ba_m"] < 0.2
    released = api.release(ws, api.ReleaseOptions(remap=True, progress=False))
    assert released["version"] == 1
    api.checkout(ws, 1, tmp_path / "v1")
    version = pycolmap.Reconstruction(tmp_path / "v1")
    assert set(version.reg_image_ids()) == set(merged.reg_image_ids())
    assert all(version.images[i].num_points2D() == im.num_points2D() for i, im in own.images.items())


def test_watch_takes_batches_into_a_map_without_descriptors(quarter_street, tmp_path):
    """watch on an hloc map nobody initialised: its first batch's run builds the view."""
    from test_watch import _inbox

    from colmap_cd.tools.watch import WatchOptions, watch
    ws = Workspace.at(without_descriptors(quarter_street / "map", tmp_path / "hloc"))
    inbox = _inbox(quarter_street, tmp_path, batches=((0, 4), (4, 4)), bad=False)
    lines = []
    assert watch(ws, inbox, WatchOptions(once=True, progress=False, num_workers=1), report=lines.append) == 2
    assert [line.split(":")[0] for line in lines] == ["b1", "b2"]
    with Store(ws.database, readonly=True) as store:
        assert store.has_sift_view() and store.batches() == ["b1", "b2"]
        assert any(p.status == "detected" for p in store.pairs())
