"""QMGIPS pair selection: the k-d tree selection equals brute force, thresholds included."""

import numpy as np
import pycolmap
import pytest

from colmap_cd.errors import InputError
from colmap_cd.pairs import PairOptions, brute_force_pairs, main, select_pairs
from colmap_cd.poses import centres_and_axes
from colmap_cd.queries import QueryBatchOptions, add_queries
from colmap_cd.store import Store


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
    counts = main(workspace, PairOptions())
    assert counts["pairs_added"] == counts["pairs_found"] > 20
    again = main(workspace, PairOptions())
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
