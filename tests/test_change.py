"""QMCHANGE on the sample street: masks and votes stored, idempotent, measured against the
ground truth."""

import numpy as np
import pytest

from colmap_cd import change
from colmap_cd.change import DetectOptions, footprint
from colmap_cd.errors import InputError
from colmap_cd.evaluate import evaluate_masks
from colmap_cd.store import Store

from helpers import cd_rows


def test_every_aligned_pair_gets_two_masks_and_votes(detected_street):
    with Store(detected_street.database) as s:
        detected = s.pairs("detected")
        assert detected and not s.pairs("aligned")
        masks = s.conn.execute("SELECT pair_id, side, changed_fraction FROM cd_pair_masks").fetchall()
        votes = dict(s.conn.execute("SELECT state, count(*) FROM cd_feature_votes GROUP BY state").fetchall())
        reasons = {r[0] for r in s.conn.execute("SELECT DISTINCT reason FROM cd_feature_votes WHERE state = 'ignored'")}
        map_masks = s.pair_masks("map")
    assert len(masks) == 2 * len(detected)
    assert votes["changed"] > 1000 and votes["unchanged"] > 1000
    assert {"no 3D point", "outside common area", "excluded class"} <= reasons
    for _, _, _, H, mask in map_masks:
        assert mask.shape == (480, 640) and set(np.unique(mask)) <= {0, 255}
        assert not (mask & ~np.where(footprint(H, (640, 480), (640, 480)), 255, 0).astype(np.uint8)).any()


def test_masks_follow_the_ground_truth(detected_street, street):
    result = evaluate_masks(detected_street, street / "gt" / "change_masks", "map")
    # Regression floor, well below the measured values (see the closing note / docs).
    assert result.pooled["fwIOU"] > 0.8 and result.pooled["F1"] > 0.4
    query = evaluate_masks(detected_street, street / "gt" / "change_masks", "query")
    assert query.pooled["fwIOU"] > 0.8 and query.pooled["F1"] > 0.4


def test_unchanged_map_image_has_little_change(detected_street):
    with Store(detected_street.database) as s:
        ids = s.image_ids_by_name()
        fractions = [f for (f,) in s.conn.execute(
            "SELECT m.changed_fraction FROM cd_pair_masks m JOIN cd_pairs p USING (pair_id)"
            " WHERE m.side = 'map' AND p.map_image_id = ?", (ids["map_0002_R.jpg"],))]
    assert len(fractions) >= 20
    assert np.median(fractions) < 0.02


def test_rerun_does_nothing(detected_street, street, copy_workspace):
    ws = copy_workspace(detected_street)
    before = cd_rows(ws.database)
    counts = change.main(ws, DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", progress=False))
    assert counts == {"pairs": 0, "detected": 0}
    after = cd_rows(ws.database)
    assert {k: v for k, v in after.items() if k != "cd_runs"} == {k: v for k, v in before.items() if k != "cd_runs"}


def test_bad_backends_are_input_errors(detected_street, copy_workspace, tmp_path):
    ws = copy_workspace(detected_street)
    with pytest.raises(InputError, match="no such label map folder"):
        change.main(ws, DetectOptions(semantics=f"labels:{tmp_path / 'none'}"))
    with pytest.raises(InputError, match="unknown segmentation backend"):
        change.main(ws, DetectOptions(segments="watershed"))


def test_evaluate_errors(detected_street, tmp_path):
    with pytest.raises(InputError, match="no such ground-truth folder"):
        evaluate_masks(detected_street, tmp_path / "none")
    with pytest.raises(InputError, match="missing or unreadable ground-truth mask"):
        evaluate_masks(detected_street, tmp_path)
