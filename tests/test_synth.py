"""The synthetic street: what it promises (pairable queries, ground truth, a map triangulated
with the known poses) and determinism."""

import filecmp
import json

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_cd.cli import main as cli
from colmap_cd.errors import InputError
from colmap_cd.formats import read_poses
from colmap_cd.tools.evaluate import read_point_states
from colmap_cd.tools.synth import cameras as cams
from colmap_cd.tools.synth.build import SynthOptions, build_dataset, render_view
from colmap_cd.tools.synth.scene import build_scene


def _centres_axes(poses):
    """poses: iterable of (R, t) cam_from_world -> centres (N, 3), optical axes (N, 3)."""
    poses = list(poses)
    Rs = np.array([R for R, _ in poses])
    ts = np.array([np.asarray(t, dtype=float).reshape(3) for _, t in poses])
    return -np.einsum("nji,nj->ni", Rs, ts), Rs[:, 2, :]


def _pairable(street):
    """Brute force: for each map image, the queries within 1 m and 0.2 rad (VPS poses)."""
    model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    maps = [model.images[i] for i in sorted(model.reg_image_ids())]
    mc, ma = _centres_axes((im.cam_from_world().rotation.matrix(), im.cam_from_world().translation)
                           for im in maps)
    queries = read_poses(street / "queries" / "poses.txt")
    qc, qa = _centres_axes((q.cam_from_world.rotation.matrix(), q.tvec) for q in queries)
    dist = np.linalg.norm(mc[:, None] - qc[None], axis=-1)
    angle = np.arccos(np.clip(ma @ qa.T, -1, 1))
    return [m.name for m in maps], [q.name for q in queries], (dist <= 1.0) & (angle <= 0.2)


def test_summary_figures(street):
    s = json.loads((street / "summary.json").read_text())
    assert s["num_map_images"] >= 20
    assert s["num_points3D"] > 5000
    assert all(s["points3D_state_counts"][k] > 100 for k in ("changed", "unchanged", "nuisance"))
    assert s["median_verified_matches_per_map_pair"] >= 100
    assert s["map_pairs_verified"] == s["map_pairs_matched"]


def test_hot_map_images_have_twenty_pairable_queries(street):
    map_names, query_names, pairable = _pairable(street)
    per_map = dict(zip(map_names, pairable.sum(axis=1)))
    hot = json.loads((street / "summary.json").read_text())["hot_map_images"]
    assert len(hot) >= 3
    assert all(per_map[name] >= 20 for name in hot), {n: per_map[n] for n in hot}
    sources = json.loads((street / "gt" / "changes.json").read_text())["query_sources"]
    beyond = [i for i, q in enumerate(query_names) if sources[q].startswith("beyond")]
    assert len(beyond) >= 4
    assert not pairable[:, beyond].any()


def test_model_has_the_known_poses(street):
    model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    rng = np.random.default_rng([0, 1])
    views = {v.name: v for v in cams.map_views(build_scene(0, "small"), rng)}
    assert model.num_reg_images() == len(views)
    for image in model.images.values():
        pose = image.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), views[image.name].R, atol=1e-9)
        np.testing.assert_allclose(pose.translation, views[image.name].t, atol=1e-9)


def test_ground_truth_masks_follow_the_changes(street):
    gt = street / "gt" / "change_masks"
    changed = {}
    for name in ("map_0004_L", "map_0008_R", "map_0012_L", "map_0016_R", "map_0020_L", "map_0002_R"):
        mask = cv2.imread(str(gt / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert mask.dtype == np.uint8 and mask.shape == (480, 640)
        assert set(np.unique(mask)) <= {0, 255}
        changed[name] = float((mask > 0).mean())
    assert changed["map_0002_R"] == 0.0  # an unchanged stretch (the static kiosk)
    for name in ("map_0004_L", "map_0008_R", "map_0012_L", "map_0016_R", "map_0020_L"):
        assert 0.01 < changed[name] < 0.95, changed
    seen = set()
    for path in (street / "gt" / "semantics").glob("map_*.png"):
        seen |= set(np.unique(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)).tolist())
    assert {1, 4, 6, 11, 20, 88} <= seen  # building, tree, road, sidewalk, car, booth (kiosk)


def test_changed_points_lie_at_the_changes(street):
    model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    changes = json.loads((street / "gt" / "changes.json").read_text())["changes"]
    states = {}
    for line in (street / "gt" / "points3D_state.txt").read_text().splitlines()[1:]:
        pid, state, *_ = line.split()
        states[int(pid)] = state
    assert set(states) == set(model.points3D)
    xyz = np.array([model.points3D[p].xyz for p, s in states.items() if s == "changed"])
    near = np.zeros(len(xyz), bool)
    for c in changes:
        same_side = np.sign(xyz[:, 1]) == c["side"]
        near |= same_side & (np.abs(xyz[:, 0] - c["x_m"]) < 12.0)
    assert near.mean() > 0.99
    nuisance = np.array([model.points3D[p].xyz for p, s in states.items() if s == "nuisance"])
    assert (np.abs(nuisance[:, 1]) < 7.9).mean() > 0.95  # cars, trees, road, pavement: not facades


def _colmap_rows(db_path) -> dict:
    """The map database's keypoints, descriptors and verified matches, by image and pair name."""
    db = pycolmap.Database.open(str(db_path))
    try:
        names = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        return {
            "keypoints": {n: db.read_keypoints(i).tobytes() for i, n in names.items()},
            "descriptors": {n: db.read_descriptors(i).data.tobytes() for i, n in names.items()},
            "verified matches": {tuple(names[i] for i in pycolmap.pair_id_to_image_pair(p)): g.inlier_matches.tobytes()
                                 for p, g in zip(pair_ids, geometries)},
        }
    finally:
        db.close()


def test_same_seed_same_dataset_through_the_command_line(street, tmp_path, capsys):
    again = tmp_path / "again"
    assert cli(["synth", str(again), "--seed", "0", "--size", "small", "--workers", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    # Rendered and written inputs first: when they agree and the summary does not, COLMAP's
    # part (extraction, matching, triangulation) is what differs.
    for sub in ("map/images", "queries/images", "localization/images", "gt/semantics", "gt/change_masks"):
        names = sorted(p.name for p in (street / sub).iterdir())
        assert names == sorted(p.name for p in (again / sub).iterdir())
        match, mismatch, errors = filecmp.cmpfiles(street / sub, again / sub, names, shallow=False)
        assert not mismatch and not errors, (sub, mismatch[:3])
    # Then COLMAP's rows, step by step: a failure names the first step whose output differs.
    rows = [_colmap_rows(d / "map" / "database.db") for d in (street, again)]
    for step in ("keypoints", "descriptors", "verified matches"):
        assert rows[0][step] == rows[1][step], f"COLMAP's {step} differ"
    # The counts are the street's own, not figures of one machine: the last bits of rendering
    # follow the CPU's SIMD, so another CPU draws a street with a few points more or fewer.
    n_points = len(pycolmap.Reconstruction(street / "map" / "sparse" / "0").points3D)
    n_changed = list(read_point_states(street / "gt" / "points3D_state.txt").values()).count("changed")
    assert 12000 < n_points < 15000 and 1000 < n_changed < 2000
    assert out.startswith(f"{again}: 48 map images, 186 queries, {n_points} 3D points ({n_changed} changed)")
    for f in ("queries/poses.txt", "queries/intrinsics.txt", "localization/poses_true.txt",
              "gt/queries_poses_true.txt", "gt/points3D_state.txt", "gt/changes.json"):
        assert (street / f).read_bytes() == (again / f).read_bytes(), f


def test_other_seed_other_street():
    a, b = build_scene(0, "small"), build_scene(1, "small")
    view = cams.map_views(a, np.random.default_rng(5))[10]
    img_a, *_ = render_view(view, a, 0)
    img_b, *_ = render_view(view, b, 0)
    assert np.abs(img_a.astype(int) - img_b.astype(int)).mean() > 10


def test_medium_is_four_times_larger():
    small, medium = build_scene(0, "small"), build_scene(0, "medium")
    n_small = len(cams.map_views(small, np.random.default_rng(0)))
    n_medium = len(cams.map_views(medium, np.random.default_rng(0)))
    assert n_medium >= 4 * n_small and len(medium.changes) == 4 * len(small.changes)


def test_refuses_to_overwrite(street):
    with pytest.raises(InputError, match=r"exists already \(pass --overwrite to replace it\)"):
        build_dataset(street, SynthOptions(seed=0, size="small", progress=False))


def test_a_quad_between_a_point_and_the_sun_shadows_it():
    from colmap_cd.tools.synth.render import Quad, sun_visibility
    ground = Quad(np.array([-10.0, -10, 0]), np.array([20.0, 0, 0]), np.array([0, 20.0, 0]), "g", 0, 1)
    roof = Quad(np.array([-1.0, -1, 3]), np.array([2.0, 0, 0]), np.array([0, 2.0, 0]), "r", 0, 2)
    sun = np.array([1.0, 0, 1]) / np.sqrt(2)  # 45 degrees: the roof's shadow is shifted 3 m in -x
    points = np.array([[-3.0, 0, 0], [-2.5, 0.5, 0], [0.0, 0, 0], [-3.0, 3, 0], [-3.0, 0, 3]])
    lit = sun_visibility(points, np.array([0, 0, 0, 0, -1]), [ground, roof], np.array([True, True]), {}, sun)
    np.testing.assert_array_equal(lit, [0, 0, 1, 1, 1])  # the last point lies on no quad
    assert sun_visibility(points[:1], np.array([0]), [ground, roof], np.array([True, False]), {}, sun)[0] == 1


def test_the_hard_preset_keeps_the_street_and_its_ground_truth():
    default, hard = build_scene(0, "small"), build_scene(0, "small", "hard")
    assert len(default.quads) == len(hard.quads) and hard.shadows and not default.shadows
    rng = np.random.default_rng([0, 1])
    maps = cams.map_views(default, rng)
    query = cams.query_views(default, maps, [4], 1, rng)[0]
    phone = cams.with_phone_nuisances(query, np.random.default_rng([0, 2]))
    assert phone.R is query.R and phone.camera != query.camera
    img_default, labels_default, mask_default, _ = render_view(query, default, 0)
    img_hard, labels_hard, mask_hard, _ = render_view(query, hard, 0)
    # Shadows and light change the pixels, not what is there or what changed.
    np.testing.assert_array_equal(labels_hard, labels_default)
    np.testing.assert_array_equal(mask_hard, mask_default)
    assert np.abs(img_hard.astype(int) - img_default.astype(int)).mean() > 10
    # Facades in the low t1 sun are partly in shadow: darker than the same facade lit.
    facade = labels_hard == 1  # ADE20K building
    ratio = (img_hard.astype(float).mean(2) + 1) / (img_default.astype(float).mean(2) + 1)
    assert facade.mean() > 0.2 and np.percentile(ratio[facade], 10) < 0.6 * np.percentile(ratio[facade], 90)


def test_a_modern_rebuild_changes_only_the_rebuilt_facade():
    facade, modern = build_scene(0, "small"), build_scene(0, "small", rebuilt="modern")
    rebuilt = [c for c in modern.changes if c.kind == "rebuilt"]
    assert len(rebuilt) == 1 and rebuilt[0].x_from_m < rebuilt[0].x_m < rebuilt[0].x_to_m
    assert [vars(c) for c in facade.changes if c.kind != "rebuilt"] == \
        [vars(c) for c in modern.changes if c.kind != "rebuilt"]
    assert facade.textures.keys() == modern.textures.keys()
    differ = [key for key in facade.textures if not np.array_equal(facade.textures[key], modern.textures[key])]
    assert len(differ) == 1 and differ[0][1] == 1  # one texture, at t1: the rebuilt front
    with pytest.raises(ValueError, match="unknown rebuilt facade 'brick'"):
        build_scene(0, "small", rebuilt="brick")


def test_changes_arrive_over_time_in_batches(street, tmp_path):
    out = tmp_path / "timeline"
    summary = build_dataset(out, SynthOptions(seed=0, size="small", batches=4, progress=False))
    timeline = json.loads((out / "gt" / "timeline.json").read_text())
    changes = {c["change_id"]: c for c in timeline["changes"]}
    assert summary["num_batches"] == 4 and not (out / "queries").exists()
    # The batches partition the queries: watch inbox batches.
    names = [line.split()[0] for b in range(1, 5) for line in (out / "batches" / f"{b:03d}" / "poses.txt")
             .read_text().splitlines()]
    assert sorted(names) == sorted(timeline["batch_of_query"]) and len(names) == summary["num_queries"] == 186
    assert sorted(p.name for p in (out / "batches" / "002" / "images").iterdir()) == sorted(
        q for q, b in timeline["batch_of_query"].items() if b == 2)
    # Some changes from the first batch, some later, one undone.
    appears = [c["appears_batch"] for c in changes.values()]
    undone = [c for c in changes.values() if c["undone_batch"]]
    assert 1 in appears and max(appears) > 1 and len(undone) == 1 and undone[0]["undone_batch"] == 3
    # The map and its ground truth after every change are those of the one-batch street.
    for f in ("gt/points3D_state.txt", "map/sparse/0/points3D.bin"):
        assert (out / f).read_bytes() == (street / f).read_bytes(), f

    def changed(batch):
        lines = (out / "gt" / "batches" / f"{batch:03d}" / "points3D_state.txt").read_text().splitlines()[1:]
        return {int(line.split()[0]) for line in lines if line.split()[1] == "changed"}

    everything = {int(line.split()[0]) for line in (out / "gt" / "points3D_state.txt").read_text().splitlines()[1:]
                  if line.split()[1] == "changed"}
    u = undone[0]["change_id"]
    model = pycolmap.Reconstruction(out / "map" / "sparse" / "0")
    near_undone = {p for p in everything if abs(model.points3D[p].xyz[0] - changes[u]["x_m"]) < 3
                   and np.sign(model.points3D[p].xyz[1]) == changes[u]["side"]}
    assert near_undone and near_undone <= changed(1) and not near_undone & changed(3)
    later = [c for c in changes.values() if c["appears_batch"] > 1]
    assert len(changed(1)) < len(changed(4)) and changed(4) <= everything
    # A query sees only the changes in effect at its batch.
    sources = json.loads((out / "gt" / "changes.json").read_text())["query_sources"]
    for c in later + undone:
        first, gone = c["appears_batch"], c["undone_batch"] or 99
        facing = f"map_{round(c['x_m'] / 2):04d}_{'L' if c['side'] > 0 else 'R'}.jpg"
        seen = [(timeline["batch_of_query"][q], cv2.imread(str(out / "gt" / "change_masks" / q.replace(".jpg", ".png")),
                                                          0).mean()) for q in sources if facing in sources[q]]
        assert seen and all((v > 1) == (first <= b < gone) for b, v in seen), (c, seen)
