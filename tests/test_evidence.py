"""3D point states from every pair's votes: the fusion on constructed votes and against its
brute-force reference, batches (newest wins, one dropped and restored), a rejected pair in
front of a rebuilt wall, and the stage, `changes` and `evaluate points` on the sample street."""

import json

import cv2
import numpy as np
import pytest

from colmap_cd.cli import main as cli
from colmap_cd.colmap.map_geometry import map_geometry
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.keypoint_states import CHANGED, UNCHANGED
from colmap_cd.kernel.pose_probe import probe_options, probe_pair
from colmap_cd.kernel.segmentation.semantic import semantic_backend
from colmap_cd.kernel.segmentation.visual import segment_backend
from colmap_cd.stages import evidence
from colmap_cd.stages.detect import DetectOptions, DetectWorker
from colmap_cd.stages.evidence import (
    STATE_RGB,
    STATES,
    EvidenceOptions,
    brute_force_fuse,
    from_neighbours,
    fuse,
    point_changes,
    point_evidence,
    states_of,
    vote_kinds,
)
from colmap_cd.tools.evaluate import evaluate_points, read_point_states

DEFAULTS = EvidenceOptions(progress=False)


def _fused_states(points, batches, changed, in_mask, probe=None, options=DEFAULTS, map_images=None):
    """Fused states of votes; by default every vote is of another map image's keypoint."""
    points, batches = np.asarray(points), np.asarray(batches)
    changed, in_mask = np.asarray(changed, bool), np.asarray(in_mask, bool)
    probe = np.zeros(len(points), bool) if probe is None else np.asarray(probe, bool)
    map_images = np.arange(len(points)) if map_images is None else np.asarray(map_images)
    llr = options.vote_llrs()[vote_kinds(changed, in_mask, probe)]
    f = fuse(points, map_images, batches, llr, changed, options.prior_log_odds, options.image_cap, options.batch_cap,
             options.batch_switch)
    return dict(zip(f.point_ids.tolist(), (evidence.STATES[s] for s in states_of(f.log_odds, options.min_confidence))))


def test_two_changed_pairs_against_thirty_unchanged_end_unchanged():
    # Point 1: 2 pairs see it changed (inside their masks), 30 see it unchanged; its track has
    # 4 map images, each in 8 of the pairs. Point 2: five changed votes inside masks and nothing
    # else. Point 3: one changed vote outside its pair's mask.
    points = [1] * 32 + [2] * 5 + [3]
    changed = [True] * 2 + [False] * 30 + [True] * 5 + [True]
    in_mask = [True] * 2 + [False] * 30 + [True] * 5 + [False]
    map_images = [100 + k % 4 for k in range(32)] + list(range(6))
    states = _fused_states(points, [0] * len(points), changed, in_mask, map_images=map_images)
    assert states == {1: "unchanged", 2: "changed", 3: "unknown"}


def test_one_map_keypoint_compared_with_many_queries_counts_as_one_image():
    # Point 1: 23 rejected pairs of one map image put its keypoint inside their probes' masks,
    # two pairs of other map images see it unchanged. Point 2: the same 23 probe votes spread
    # over 23 map images. Point 3: 3 masks of 3 map images.
    points = [1] * 25 + [2] * 25 + [3] * 3
    changed = [False] * 53
    in_mask = [True] * 23 + [False] * 2 + [True] * 23 + [False] * 2 + [True] * 3
    probe = [True] * 23 + [False] * 2 + [True] * 23 + [False] * 2 + [False] * 3
    map_images = [7] * 23 + [8, 9] + list(range(100, 125)) + [1, 2, 3]
    states = _fused_states(points, [0] * 53, changed, in_mask, probe, map_images=map_images)
    assert states == {1: "unknown", 2: "changed", 3: "changed"}
    # Without the cap one map image's 23 votes outweigh everything else.
    uncapped = EvidenceOptions(image_cap=100.0, progress=False)
    assert _fused_states(points, [0] * 53, changed, in_mask, probe, uncapped, map_images)[1] == "changed"


def test_the_newest_batch_wins():
    # Ten pairs of the first batch see point 1 changed, ten of the second unchanged (the change
    # undone, or a false alarm); point 2 the other way round.
    points = [1] * 20 + [2] * 20
    batches = [0] * 10 + [1] * 10 + [0] * 10 + [1] * 10
    changed = [True] * 10 + [False] * 10 + [False] * 10 + [True] * 10
    in_mask = changed
    assert _fused_states(points, batches, changed, in_mask) == {1: "unchanged", 2: "changed"}
    # Without forgetting the two batches cancel: too little evidence either way.
    no_decay = EvidenceOptions(batch_switch=0.0, progress=False)
    assert set(_fused_states(points, batches, changed, in_mask, options=no_decay).values()) == {"unknown"}


def test_small_batches_that_agree_add_up_and_a_long_change_undone_follows_the_newer():
    # Point 1: one mask covers it in each of 20 batches (a query or two per batch pass by).
    # Points 2 and 3: the same 20 batches, then two unchanged votes in each of 1 and of 3
    # batches (the change undone): 2 is no longer changed (a release keeps it), 3 is unchanged.
    undone = [b for b in range(20, 23) for _ in range(2)]
    points = [1] * 20 + [2] * 22 + [3] * 26
    batches = list(range(20)) + list(range(20)) + undone[:2] + list(range(20)) + undone
    changed = [True] * 20 + [True] * 20 + [False] * 2 + [True] * 20 + [False] * 6
    states = _fused_states(points, batches, changed, changed)
    assert states == {1: "changed", 2: "unknown", 3: "unchanged"}
    # Each batch alone is too little: the older batches must count.
    newest_only = EvidenceOptions(batch_switch=0.5, progress=False)
    assert _fused_states(points[:20], batches[:20], changed[:20], changed[:20], options=newest_only) == {1: "unknown"}
    # The log-odds carried never pass log((1 - p) / p), so the change undone is followed.
    np.testing.assert_allclose(evidence.carried(np.array([50.0, -50.0, 0.0]), 0.01), [np.log(99), -np.log(99), 0])


def test_a_point_no_query_judged_takes_its_neighbours_evidence():
    # Six changed points on a wall 0.2 m apart, a hidden point among them, one 3 m away, and
    # a hidden point beside unchanged ones.
    wall = np.array([[x, 8.0, z] for x in (0.0, 0.2, 0.4) for z in (1.0, 1.2)])
    xyz = np.vstack([wall, [[0.2, 8.0, 0.8]], [[3.2, 8.0, 1.0]], wall + [10, 0, 0], [[10.2, 8.0, 0.8]]])
    log_odds = np.array([7.0] * 6 + [-1.0, -1.0] + [-9.0] * 6 + [-1.0])
    judged = np.array([True] * 6 + [False, False] + [True] * 6 + [False])
    near, near_log_odds = from_neighbours(xyz, log_odds, judged, -1.0, 1.0, 5)
    assert near.tolist() == [6, 14]
    np.testing.assert_allclose(near_log_odds, [7.0, -9.0])
    assert states_of(near_log_odds, 0.9).tolist() == [0, 1]  # changed, unchanged
    assert from_neighbours(xyz, log_odds, judged, -1.0, 0.0, 5)[0].size == 0  # radius 0: off


def test_fusion_equals_the_brute_force_reference():
    rng = np.random.default_rng(0)
    n = 5000
    points, batches = rng.integers(0, 300, n), rng.integers(0, 4, n)
    changed, in_mask, probe = rng.random(n) < 0.3, rng.random(n) < 0.3, rng.random(n) < 0.2
    map_images = rng.integers(1, 20, n)
    llr = DEFAULTS.vote_llrs()[vote_kinds(changed, in_mask, probe)]
    f = fuse(points, map_images, batches, llr, changed, -1.0, 2.0, 6.0, 0.05)
    reference = brute_force_fuse(points, map_images, batches, llr, changed, -1.0, 2.0, 6.0, 0.05)
    assert sorted(reference) == f.point_ids.tolist()
    np.testing.assert_allclose(f.log_odds, [reference[p] for p in f.point_ids.tolist()], atol=1e-9)
    assert f.votes_total.sum() == n and f.votes_changed.sum() == changed.sum()
    assert (np.abs(f.batch_log_odds) <= 6.0).all() and f.batch_changed.sum() == changed.sum()


def _states(ws):
    with Store(ws.database) as s:
        return {r.point3D_id: (r.state, round(r.log_odds, 9)) for r in point_changes(s)}


def test_dropping_a_batch_restores_the_states_without_it(propagated_street, copy_workspace, capsys):
    ws = copy_workspace(propagated_street)
    with Store(ws.database) as s, s.transaction():  # the second half of the queries as a later batch
        s.conn.execute("UPDATE cd_queries SET batch = 'later' WHERE image_id >"
                       " (SELECT image_id FROM cd_queries ORDER BY image_id LIMIT 1 OFFSET 92)")
    evidence.main(ws, EvidenceOptions(progress=False))
    both = _states(ws)
    assert cli(["evidence", str(ws.root), "--drop-batch", "later", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "batches later left out" in out
    dropped = _states(ws)
    # The same workspace as if the later batch had never voted.
    reference = copy_workspace(propagated_street)
    with Store(reference.database) as s, s.transaction():
        s.conn.execute("UPDATE cd_queries SET batch = 'later' WHERE image_id >"
                       " (SELECT image_id FROM cd_queries ORDER BY image_id LIMIT 1 OFFSET 92)")
        s.conn.execute("DELETE FROM cd_feature_votes WHERE pair_id IN (SELECT p.pair_id FROM cd_pairs p JOIN"
                       " cd_queries q ON q.image_id = p.query_image_id WHERE q.batch = 'later')")
    evidence.main(reference, EvidenceOptions(progress=False))
    assert dropped == _states(reference) != both
    with Store(ws.database) as s:  # every batch's contribution is kept, the dropped one too
        assert {b for _, b, *_ in point_evidence(s)} == {"later", s.batches()[0]}
    evidence.main(ws, EvidenceOptions(progress=False))
    assert _states(ws) == both
    with pytest.raises(InputError, match=r"--drop-batch: no batch 'nosuch' in .* \(batches: .*later\)"):
        evidence.main(ws, EvidenceOptions(drop_batches=("nosuch",), progress=False))


def _first_pair_probe(ws, street):
    """The first detected pair's (map SideInputs, query SideInputs, probe: (map side, query
    side) -> ProbeResult as if the pair had been rejected)."""
    options = DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", progress=False)
    worker = DetectWorker(ws, options, semantic_backend(options.semantics, ws),
                          segment_backend(options.segments, options.superpixels),
                          map_geometry(ws.root / "cd_cache", ws.sparse).folder)
    with Store(ws.database) as s:
        pair = s.pairs("detected")[0]

    def probe(map_side, query_side):
        return probe_pair(map_side, query_side, worker.query_poses[pair.query_image_id], worker.excluded,
                          probe_options(options))
    return worker.side_inputs(pair.map_image_id), worker.side_inputs(pair.query_image_id), probe


def test_a_rejected_pair_in_front_of_a_rebuilt_wall_votes_changed(detected_street, street):
    """An aligned pair treated as rejected, its query's middle third painted over with a new
    texture: the map keypoints projected there by the VPS pose vote changed, the rest unchanged."""
    map_side, query_side, probe = _first_pair_probe(detected_street, street)
    unchanged = probe(map_side, query_side)
    judged = (unchanged.states == CHANGED) | (unchanged.states == UNCHANGED)
    assert judged.sum() > 200 and (unchanged.states[judged] == UNCHANGED).mean() >= 0.9
    w, h = query_side.size
    rebuilt = np.random.default_rng(1).integers(0, 256, (h // 8, w // 24), np.uint8)
    gray = query_side.gray.copy()
    gray[:, w // 3: 2 * w // 3] = cv2.resize(rebuilt, (2 * w // 3 - w // 3, h), interpolation=cv2.INTER_NEAREST)
    query_side.gray = gray
    result = probe(map_side, query_side)
    projected = query_side.project(map_side.xyz[judged]) + np.array(result.offset_px)
    inside = (projected[:, 0] > w // 3 + 8) & (projected[:, 0] < 2 * w // 3 - 8)
    states = result.states[judged]
    assert inside.sum() > 50
    assert (states[inside] == CHANGED).mean() >= 0.8 and (states[~inside] == UNCHANGED).mean() >= 0.85
    assert result.in_mask[judged][inside].mean() >= 0.8


def test_a_probe_does_not_judge_points_it_sees_from_far_round(detected_street, street):
    """The same pair as if the map camera had stood 35 degrees round the points it sees: its
    points are ``oblique`` for the probe, none judged changed (such a pair is rejected for its
    view alone)."""
    from dataclasses import replace

    from colmap_cd.kernel.keypoint_states import IgnoredBecause
    map_side, query_side, probe = _first_pair_probe(detected_street, street)
    near = probe(map_side, query_side)
    assert (near.reasons == IgnoredBecause.OBLIQUE).sum() < 0.05 * (near.states != 0).sum()
    seen = map_side.xyz[np.all(np.isfinite(map_side.xyz), axis=1)].mean(0)
    a = np.radians(35)
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])  # about the vertical
    far = replace(map_side, centre=seen + turn @ (map_side.centre - seen))
    result = probe(far, query_side)
    assert (result.reasons == IgnoredBecause.OBLIQUE).sum() > 200
    assert (result.states == CHANGED).sum() == 0


def test_changed_points_on_the_sample(propagated_street, street):
    result = evaluate_points(propagated_street, street / "gt" / "points3D_state.txt")
    # Measured on seed 0 (benchmarks/README.md, "Issue 22"): precision 0.988, recall 0.924;
    # the master masks' path alone gave 0.993 / 0.455.
    assert result["all"]["precision"] >= 0.97 and result["all"]["recall"] >= 0.90
    # By source on seed 0: 619 in master masks, 37 propagated, 453 from the pairs alone, 299 from
    # their neighbours (nuisance points included), those at precision 0.960.
    assert result["direct"]["predicted"] > 580 and result["pairs"]["predicted"] > 420
    assert result["neighbours"]["predicted"] > 270 and result["neighbours"]["precision"] >= 0.91
    states = read_point_states(street / "gt" / "points3D_state.txt")
    assert result["nuisance_left_out"] == list(states.values()).count("nuisance") > 0


def test_changes_command_prints_states_and_confidence(propagated_street, capsys):
    root = str(propagated_street.root)
    assert cli(["changes", root, "--format", "json"]) == 0
    result = json.loads(capsys.readouterr().out)
    s = result["summary"]
    assert not result["stale"] and s["points_changed"] == len(result["points"]) > 1000
    assert all(p["state"] == "changed" and p["confidence"] >= 0.9 for p in result["points"])
    significant = [i for i in result["images"] if i["significant"]]
    assert s["significant_images"] == len(significant) >= 3 and all(i["fraction"] >= 0.05 for i in significant)
    for image in result["images"]:
        assert image["fraction"] == pytest.approx(image["changed"] / image["features_3d"])
    assert cli(["changes", root, "--format", "csv", "--list", "points", "--state", "all"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "point3D_id,x,y,z,state,confidence,log_odds,source,votes_changed,votes_total"
    assert len(lines) == s["points_with_votes"] + 1
    assert {line.split(",")[4] for line in lines[1:]} == {"changed", "unchanged", "unknown"}
    assert cli(["changes", root, "--list", "points", "--state", "unknown"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[1].startswith("| point3D_id |") and len(table) == s["points_unknown"] + 3
    assert all(" unknown | 0." in row for row in table[3:])


def test_changes_as_a_point_cloud_open3d_reads(propagated_street, tmp_path, capsys):
    """changes --format ply: every point with a state, in its state's colour, with its
    confidence, state and id as properties; Open3D reads the points, colours and properties."""
    import open3d as o3d
    root, out = str(propagated_street.root), tmp_path / "states.ply"
    assert cli(["changes", root, "--format", "json", "--state", "all"]) == 0
    points = {p["point3D_id"]: p for p in json.loads(capsys.readouterr().out)["points"]}
    assert cli(["changes", root, "--format", "ply", "--out", str(out), "--state", "all"]) == 0
    assert capsys.readouterr().out.startswith(f"{out}: {len(points)} 3D points (changed, unchanged, unknown)")
    cloud = o3d.io.read_point_cloud(str(out))
    assert len(cloud.points) == len(points) > 1000 and cloud.has_colors()
    tensor = o3d.t.io.read_point_cloud(str(out)).point
    ids = tensor["point3D_id"].numpy().ravel()
    confidence, state = tensor["confidence"].numpy().ravel(), tensor["state"].numpy().ravel()
    xyz, rgb = np.asarray(cloud.points), np.round(255 * np.asarray(cloud.colors)).astype(int)
    for k in (0, len(ids) // 2, len(ids) - 1):
        p = points[int(ids[k])]
        np.testing.assert_allclose(xyz[k], (p["x"], p["y"], p["z"]), atol=1e-6)
        assert STATES[state[k]] == p["state"] and tuple(rgb[k]) == STATE_RGB[p["state"]]
        assert confidence[k] == pytest.approx(p["confidence"], abs=1e-6)
    assert sorted(ids.tolist()) == sorted(points)
    # --out belongs to ply alone, and a ply goes to a file.
    for argv in (["--format", "ply"], ["--format", "csv", "--out", str(tmp_path / "x.ply")],
                 ["--format", "ply", "--out", str(tmp_path / "nosuch" / "x.ply")]):
        assert cli(["changes", root, *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("colmap-cd: error:") and err.count("\n") == 1, err
    assert not (tmp_path / "x.ply").exists()


def test_rerun_is_skipped_until_votes_change(propagated_street, copy_workspace):
    ws = copy_workspace(propagated_street)
    assert evidence.main(ws, EvidenceOptions(progress=False)) == {"skipped": True}
    before = _states(ws)
    with Store(ws.database) as s, s.transaction():
        # Every vote of one map image's pairs (one pair's alone may leave every state as it was:
        # a map image's votes of a point are capped).
        s.conn.execute("DELETE FROM cd_feature_votes WHERE pair_id IN (SELECT pair_id FROM cd_pairs WHERE"
                       " map_image_id = (SELECT map_image_id FROM cd_pairs WHERE status = 'detected' LIMIT 1))")
    counts = evidence.main(ws, EvidenceOptions(progress=False))
    assert not counts.get("skipped") and _states(ws) != before


def test_gt_means_one_thing_for_every_command(propagated_street, street, tmp_path, capsys):
    from colmap_cd.tools.evaluate import GroundTruth, ground_truth
    gt = street / "gt"
    assert ground_truth(gt).masks == gt / "change_masks" and ground_truth(gt).points == gt / "points3D_state.txt"
    assert ground_truth(gt / "change_masks").masks == gt / "change_masks"
    assert ground_truth(gt / "points3D_state.txt") == GroundTruth(None, gt / "points3D_state.txt")
    root = str(propagated_street.root)
    outputs = []
    for what, paths in (("points", (gt, gt / "points3D_state.txt")), ("masks", (gt, gt / "change_masks"))):
        for path in paths:
            assert cli(["evaluate", what, root, "--gt", str(path), "--json", "--quiet"]) == 0
            outputs.append(capsys.readouterr().out)
    assert outputs[0] == outputs[1] and outputs[2] == outputs[3]
    (tmp_path / "empty").mkdir()
    assert cli(["evaluate", "masks", root, "--gt", str(gt / "points3D_state.txt"), "--quiet"]) == 2
    assert "no change masks there" in capsys.readouterr().err
    with pytest.raises(InputError, match="neither change masks"):
        ground_truth(tmp_path / "empty")
