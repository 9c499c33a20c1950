"""QMGIPS pair selection: the k-d tree selection equals brute force, thresholds included."""

import shutil

import numpy as np
import pycolmap
import pytest

from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.poses import centres_and_axes
from colmap_cd.stages.pairs import PairOptions, brute_force_pairs, main, select_pairs
from colmap_cd.stages.queries import QueryBatchOptions, add_queries


def _street_poses(rng, n, length=200.0):
    """Camera centres along a street and viewing directions, mostly sideways."""
    centres = np.column_stack([rng.uniform(0, length, n), rng.uniform(-2, 2, n), rng.normal(1.6, 0.05, n)])
    yaw = rng.choice([-np.pi / 2, np.pi / 2], n) + rng.normal(0, 0.2, n)
    pitch = rng.normal(0, 0.05, n)
    axes = np.column_stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    return centres, axes


def _as_set(result):
    qi, mi, d, a = result
    return {(int(q), int(m)): (float(dd), float(aa)) for q, m, dd, aa in zip(qi, mi, d, a)}


def test_kdtree_selection_equals_brute_force_including_thresholds():
    rng = np.random.default_rng(0)
    map_c, map_a = _street_poses(rng, 3000)
    q_c, q_a = _street_poses(rng, 800)
    # Queries placed exactly at the distance threshold (integer-valued offsets are exact)
    # and exactly at the angle threshold of some map images.
    idx = rng.choice(3000, 40, replace=False)
    map_c[idx] = np.round(map_c[idx])
    q_c[:40] = map_c[idx] + np.array([1.0, 0.0, 0.0])
    q_a[:40] = map_a[idx]
    theta = 0.2
    for k, m in enumerate(idx[:20]):
        a = map_a[m]
        perp = np.cross(a, [0, 0, 1.0])
        perp /= np.linalg.norm(perp)
        q_c[40 + k] = map_c[m]
        q_a[40 + k] = np.cos(theta) * a + np.sin(theta) * perp
    fast = _as_set(select_pairs(map_c, map_a, q_c, q_a, 1.0, 0.2))
    slow = _as_set(brute_force_pairs(map_c, map_a, q_c, q_a, 1.0, 0.2))
    assert fast == slow
    at_distance = [v for v in fast.values() if v[0] == 1.0]
    assert len(at_distance) >= 40  # all boundary pairs at exactly 1 m are in
    # The angle-boundary pairs land on either side of 0.2 by rounding; both selectors agree.
    boundary = [(40 + k, int(idx[k])) for k in range(20)]
    assert [p in fast for p in boundary] == [p in slow for p in boundary]
    assert len(fast) > 200


def test_empty_inputs():
    empty = np.zeros((0, 3))
    qi, mi, d, a = select_pairs(empty, empty, np.ones((3, 3)), np.ones((3, 3)), 1.0, 0.2)
    assert len(qi) == len(mi) == len(d) == len(a) == 0


def test_centres_and_axes_from_cam_from_world():
    R = np.array([[[0, -1, 0], [0, 0, -1], [1, 0, 0.0]]])  # looking along world +x
    t = -R[0] @ np.array([2.0, 3.0, 1.5])
    c, a = centres_and_axes(R, t[None])
    np.testing.assert_allclose(c[0], [2, 3, 1.5])
    np.testing.assert_allclose(a[0], [1, 0, 0])


def test_stage_writes_selected_pairs_once(workspace, street, query_subset):
    images, poses, intrinsics = query_subset(30)
    add_queries(workspace, QueryBatchOptions(images, poses, intrinsics, batch="b", progress=False))
    counts = main(workspace, PairOptions(selection="gates"))
    assert counts["pairs_added"] == counts["pairs_found"] > 20
    again = main(workspace, PairOptions(selection="gates"))
    assert again["pairs_added"] == 0 and again["pairs_found"] == counts["pairs_found"]
    with Store(workspace.database) as s:
        rows = s.pairs()
        assert all(r[5] == "selected" for r in rows)
        assert all(r[3] <= 1.0 and r[4] <= 0.2 for r in rows)
        qids, qR, qt = s.query_poses()
    model = pycolmap.Reconstruction(workspace.sparse)
    mids = sorted(model.reg_image_ids())
    mR = np.array([model.images[i].cam_from_world().rotation.matrix() for i in mids])
    mt = np.array([np.asarray(model.images[i].cam_from_world().translation).reshape(3) for i in mids])
    expected = _as_set(brute_force_pairs(*centres_and_axes(mR, mt), *centres_and_axes(qR, qt), 1.0, 0.2))
    got = {(r[1], r[2]): (r[3], r[4]) for r in rows}
    assert got == {(int(qids[q]), int(mids[m])): v for (q, m), v in expected.items()}


def test_batch_option_restricts_queries(workspace, query_subset):
    a = query_subset(5, 0, "first")
    b = query_subset(5, 5, "second")
    add_queries(workspace, QueryBatchOptions(*a, batch="one", progress=False))
    add_queries(workspace, QueryBatchOptions(*b, batch="two", progress=False))
    one = main(workspace, PairOptions(batch="one"))
    assert one["queries"] == 5
    with pytest.raises(InputError, match=r"--batch nope: no such batch in .* \(batches: one, two\)"):
        main(workspace, PairOptions(batch="nope"))


def test_hloc_pairs_files_in_and_out(workspace, query_subset, tmp_path, capsys):
    """pairs --export writes hloc's pairs file (query, map image a line); --from takes one made
    elsewhere instead of selecting: either order, comments and blank lines skipped; a name the
    workspace does not know, or two map images, is one line naming the file's line."""
    from colmap_cd.cli import main as cli
    add_queries(workspace, QueryBatchOptions(*query_subset(8), batch="b", progress=False))
    other = workspace.root.parent / "other"  # the same queries, no pairs yet
    shutil.copytree(workspace.root, other)
    selected = tmp_path / "pairs-selected.txt"
    assert cli(["pairs", str(workspace.root), "--export", str(selected)]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == f"{len(selected.read_text().splitlines())} pairs written to " \
        f"{selected}"
    with Store(workspace.database, readonly=True) as s:
        images, pairs = s.images(), s.pairs()
        expected = {(images[p.query_image_id].name, images[p.map_image_id].name) for p in pairs}
    lines = selected.read_text().splitlines()
    assert len(lines) == len(pairs) >= 8 and {tuple(line.split()) for line in lines} == expected
    assert all(line.startswith("query_") for line in lines)

    given = tmp_path / "pairs-given.txt"
    first, second, *rest = lines
    given.write_text("# from retrieval\n" + first + "\n\n" + " ".join(second.split()[::-1]) + "\n")
    assert cli(["pairs", str(other), "--from", str(given), "--quiet"]) == 0
    assert capsys.readouterr().out.startswith(f"2 pairs from {given} for ")
    with Store(other / "database.db", readonly=True) as s:
        assert {(images[p.query_image_id].name, images[p.map_image_id].name) for p in s.pairs()} == {
            tuple(first.split()), tuple(second.split())}
    for bad, message in (("query_0000.jpg nosuch.jpg", "5: unknown image 'nosuch.jpg'"),
                         ("map_0001_L.jpg map_0002_L.jpg", "5: 'map_0001_L.jpg' and 'map_0002_L.jpg' are not a query"),
                         ("query_0000.jpg", "5: expected two image names, got 1 fields")):
        (tmp_path / "bad.txt").write_text(given.read_text() + bad + "\n")
        assert cli(["pairs", str(other), "--from", str(tmp_path / "bad.txt")]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"colmap-cd: error: {tmp_path / 'bad.txt'}:{message}") and err.count("\n") == 1, err
    assert cli(["pairs", str(other), "--from", str(tmp_path / "nosuch.txt")]) == 2
    assert "no such pairs file" in capsys.readouterr().err


def _look_at(centre, target):
    """cam_from_world (R, t) of a camera at centre looking at target, image-down along -z."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, -1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


def _wall_map(map_cameras):
    """A MapGeometry-shaped map: a 10 m x 4 m wall of points (y = 8, both faces: a point on each
    face 2 cm apart) and each map camera observing the points of the face it sees in its frame."""
    from types import SimpleNamespace
    xs, zs = np.meshgrid(np.linspace(0, 10, 60), np.linspace(0, 4, 24))
    front = np.column_stack([xs.ravel(), np.full(xs.size, 7.99), zs.ravel()])
    back = front + [0.0, 0.02, 0.0]
    xyz = np.vstack([front, back])
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480)
    camera.params = [500.0, 500.0, 320.0, 240.0]
    poses, observed = [], []
    for centre, target in map_cameras:
        R, t = _look_at(np.asarray(centre, float), target)
        in_cam = xyz @ R.T + t
        uv = camera.img_from_cam(in_cam)
        faces_it = np.arange(len(xyz)) < len(front) if centre[1] < 8 else np.arange(len(xyz)) >= len(front)
        seen = faces_it & (in_cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        poses.append(np.column_stack([R, t]))
        observed.append(np.nonzero(seen)[0])
    offsets = np.concatenate([[0], np.cumsum([len(o) for o in observed])]).astype(np.int64)
    return SimpleNamespace(image_ids=np.arange(1, len(map_cameras) + 1, dtype=np.int64),
                           cam_from_world=np.array(poses), keypoint_offsets=offsets,
                           point3D_ids=np.concatenate(observed).astype(np.int64),
                           point_ids=np.arange(len(xyz), dtype=np.int64), point_xyz=xyz), camera


def test_covisibility_pairs_a_turned_query_and_not_the_wall_behind():
    from colmap_cd.stages.pairs import QueryView, covisible_pairs
    # Map cameras 4 m in front of the wall looking straight at it, one 3 m behind it looking back.
    geometry, camera = _wall_map([((2.0, 4.0, 1.6), (2.0, 8.0, 1.6)), ((6.0, 4.0, 1.6), (6.0, 8.0, 1.6)),
                                  ((4.0, 11.0, 1.6), (4.0, 8.0, 1.6))])
    # The query stands 2.2 m from the second map camera, looking at the wall turned by 35 degrees:
    # beyond the paper's gates (1 m, 0.2 rad); its frustum holds most of that camera's points,
    # seen within 30 degrees of that camera's rays, and the back face's points are behind the
    # wall's front face for it (their rays from the camera behind the wall point the other way).
    query = np.array([4.0, 3.0, 1.6])
    R, t = _look_at(query, (4.0 + 5 * np.tan(np.radians(35)), 8.0, 1.6))
    views = [QueryView(R, t, camera)]
    qi, mi, shared = covisible_pairs(geometry, views, 50.0, np.radians(30), 2.0, 50, 0.2, 10)
    assert qi.tolist() == [0] and mi.tolist() == [1] and shared[0] >= 200
    map_c, map_a = centres_and_axes(geometry.cam_from_world[:, :, :3], geometry.cam_from_world[:, :, 3])
    query_c, query_a = centres_and_axes(R[None], t[None])
    assert len(select_pairs(map_c, map_a, query_c, query_a, 1.0, 0.2)[0]) == 0
    # Judged per point: the same points at 45 degrees apart are not alike at 30.
    far = QueryView(*_look_at(np.array([12.0, 3.0, 1.6]), (6.0, 8.0, 1.6)), camera)
    assert 0 not in covisible_pairs(geometry, [far], 50.0, np.radians(30), 2.0, 50, 0.2, 10)[1].tolist()


def test_hybrid_keeps_the_gates_pairs_and_pairs_a_query_they_refuse(workspace, query_subset):
    from colmap_cd.formats import read_poses, write_poses
    from colmap_cd.kernel.poses import quaternions_to_rotations
    images, poses, intrinsics = query_subset(12)
    # Turn the first query by 15 degrees about its own image-down axis, around its centre:
    # beyond the gates' 0.2 rad, while its frustum still holds the street it saw.
    entries = read_poses(poses)
    a = np.radians(15)
    turn = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    turned = entries[0].name
    rotations = quaternions_to_rotations(np.array([e.qvec for e in entries]))
    write_poses(poses, [(e.name, turn @ R, turn @ e.tvec) if e.name == turned else (e.name, R, e.tvec)
                        for e, R in zip(entries, rotations)])
    add_queries(workspace, QueryBatchOptions(images, poses, intrinsics, batch="b", progress=False))
    gates = main(workspace, PairOptions(selection="gates"))
    with Store(workspace.database) as s:
        gated = {(r[1], r[2]) for r in s.pairs()}
        turned_id = s.image_ids_by_name()[turned]
    assert gates["queries_with_pairs"] == 11 and all(q != turned_id for q, _ in gated)
    hybrid = main(workspace, PairOptions(selection="hybrid"))
    with Store(workspace.database) as s:
        now = {(r[1], r[2]) for r in s.pairs()}
    # The gates' pairs, unchanged, and co-visibility's for the turned query only.
    assert gated <= now and {q for q, _ in now - gated} == {turned_id}
    assert hybrid["queries_with_pairs"] == 12 and hybrid["queries_with_gated_pairs"] == 11
    assert hybrid["pairs_added"] == len(now - gated) >= 1
