"""Indirect change: the kernels on constructed data, against the brute-force reference, and the
stage on the sample street."""


import numpy as np
import pytest

from colmap_cd.db.store import Store
from colmap_cd.errors import InputError, MissingStageError
from colmap_cd.stages import propagate
from colmap_cd.stages.aggregate import observation_changes
from colmap_cd.stages.propagate import (
    ImageObservations,
    MasterVerdicts,
    PropagateOptions,
    brute_force_indirect,
    choose_masters,
    indirect_marks,
)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_choose_masters_takes_the_most_similar_within_the_angle():
    masters_desc = _unit([[1, 0, 0], [0.8, 0.6, 0], [0, 0, 1]])
    masters_axis = _unit([[1, 0, 0], [0, 1, 0], [1, 0, 0]])
    images_desc = _unit([[0.9, 0.45, 0], [0, 0.1, 1], [0, 1, 0]])
    images_axis = _unit([[1, 0.1, 0], [1, 0, 0], [1, 0, 0]])
    best, sim = choose_masters(images_desc, images_axis, masters_desc, masters_axis, 0.25, 0.4)
    # Image 0 is most similar to master 1, but master 1 looks 90 degrees away: master 0.
    assert best.tolist() == [0, 2, -1]
    assert np.isclose(sim[0], images_desc[0] @ masters_desc[0]) and np.isnan(sim[2])


def _street_side():
    """A master that judged a 1 m wide sign changed (x in [0, 1]) and the wall around it
    unchanged; an image whose points lie on the same wall, 5 cm in front of it."""
    xs = np.arange(-2.0, 3.0, 0.1)
    wall = np.stack([xs, np.full_like(xs, 8.0), np.full_like(xs, 2.0)], 1)
    master = MasterVerdicts(wall, (xs >= 0) & (xs <= 1.0))
    seen = wall + [0.05, -0.05, 0.0]
    obs = ImageObservations(np.arange(len(xs)), np.arange(100, 100 + len(xs)), seen)
    return master, obs, xs + 0.05


def test_nearest_verdict_stops_at_the_change_radius_rule_does_not():
    master, obs, x = _street_side()
    (hit, dist), = indirect_marks([obs], np.array([0]), [master], radius_m=1.0, rule="nearest")
    assert set(np.round(x[hit], 2)) == set(np.round(x[(x >= 0.05) & (x <= 1.0)], 2))
    assert (dist < 0.1).all()
    (hit, _), = indirect_marks([obs], np.array([0]), [master], radius_m=1.0, rule="radius")
    assert x[hit].min() < -0.8 and x[hit].max() > 1.8  # the 1 m halo around the sign
    (hit, _), = indirect_marks([obs], np.array([-1]), [master], radius_m=1.0)
    assert len(hit) == 0


@pytest.mark.parametrize("rule", ["nearest", "radius"])
def test_fast_path_equals_brute_force(rule):
    rng = np.random.default_rng(3)
    n_images, n_masters, d = 60, 7, 16
    desc, master_desc = _unit(rng.normal(size=(n_images, d))), _unit(rng.normal(size=(n_masters, d)))
    axes = _unit(rng.normal(size=(n_images, 3)) * [1, 1, 0.1])
    master_axes = _unit(rng.normal(size=(n_masters, 3)) * [1, 1, 0.1])
    observations = [ImageObservations(np.arange(k), np.arange(k), rng.uniform(0, 10, (k, 3)))
                    for k in rng.integers(0, 60, n_images)]
    masters = [MasterVerdicts(rng.uniform(0, 10, (k, 3)), rng.random(k) < 0.3) for k in rng.integers(0, 80, n_masters)]
    options = PropagateOptions(min_similarity=-0.2, max_angle_deg=float(np.degrees(1.2)), radius_m=1.5, rule=rule)
    chosen, _ = choose_masters(desc, axes, master_desc, master_axes, options.min_similarity, options.max_angle_rad)
    fast = indirect_marks(observations, chosen, masters, options.radius_m, rule)
    slow = brute_force_indirect(desc, axes, master_desc, master_axes, observations, masters, options)
    assert sum(len(h) for h, _ in fast) > 50
    for (h1, d1), (h2, d2) in zip(fast, slow):
        np.testing.assert_array_equal(h1, h2)
        np.testing.assert_allclose(d1, d2)


def _marks(ws):
    with Store(ws.database) as s:
        return observation_changes(s, "indirect")


def test_rerun_is_skipped_until_inputs_change(propagated_street, copy_workspace):
    ws = copy_workspace(propagated_street)
    assert propagate.main(ws, PropagateOptions(progress=False)) == {"skipped": True}
    before = _marks(ws)
    assert len(before) > 100
    with Store(ws.database) as s:
        with s.transaction():  # as if aggregate redid one master image
            s.conn.execute("UPDATE cd_master_masks SET num_pairs = num_pairs + 1 WHERE map_image_id ="
                           " (SELECT min(map_image_id) FROM cd_master_masks)")
    counts = propagate.main(ws, PropagateOptions(progress=False))
    assert counts["observations_indirect"] == len(before) and _marks(ws) == before
    without = propagate.main(ws, PropagateOptions(indirect=False, progress=False))
    assert without["observations_indirect"] == 0 and not _marks(ws)


def test_missing_inputs_are_input_errors(detected_street, propagated_street, copy_workspace):
    ws = copy_workspace(detected_street)
    with pytest.raises(MissingStageError, match="propagate needs the results of aggregate, and there are none; "
                                               "run 'colmap-cd aggregate' first"):
        propagate.main(ws, PropagateOptions(progress=False))
    ws = copy_workspace(propagated_street)
    with Store(ws.database) as s:
        with s.transaction():
            s.conn.execute("DELETE FROM cd_global_descriptors WHERE image_id = 1")
    with pytest.raises(InputError, match="1 map images have no vlad.* descriptor"):
        propagate.main(ws, PropagateOptions(progress=False))
    with pytest.raises(InputError, match="--rule must be one of nearest, radius"):
        PropagateOptions(rule="knn")


def test_results_cleared_and_rebuilt_with_the_same_inputs_are_propagated_again(propagated_street, copy_workspace):
    """describe with other options and back: the descriptors look as before, but propagation's
    results were cleared on the way, so it must run again, not be skipped."""
    from colmap_cd.stages import describe
    ws = copy_workspace(propagated_street)
    before = _marks(ws)
    describe.main(ws, describe.DescribeOptions(clusters=16, progress=False))
    describe.main(ws, describe.DescribeOptions(progress=False))
    counts = propagate.main(ws, PropagateOptions(progress=False))
    assert not counts.get("skipped")
    assert _marks(ws) == before
