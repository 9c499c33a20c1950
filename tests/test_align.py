"""QMALIGN on the sample street: alignments checked against the scene's geometry, reasons for
rejections, re-runs, option changes and resuming an interrupted run."""


import numpy as np
import pytest
from helpers import cd_rows, interrupted_after

from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.alignment import AlignOptions, align_features
from colmap_cd.stages import align
from colmap_cd.stages.align import alignments
from colmap_cd.stages.stage import invalidate
from colmap_cd.tools.synth.geometry import pair_transfer_errors


def _status(ws):
    with Store(ws.database) as s:
        return {p[0]: (p[5], p[6]) for p in s.pairs()}


def test_every_aligned_pair_transfers_facade_points_within_3_px(aligned_street, street):
    errors = pair_transfer_errors(street, aligned_street)
    with Store(aligned_street.database) as s:
        aligned = [p[0] for p in s.pairs("aligned")]
    assert len(aligned) >= 100
    assert set(errors) == set(aligned)
    worst = max(errors.values())
    assert worst < 3.0, sorted(errors.items(), key=lambda kv: -kv[1])[:5]
    assert np.median(list(errors.values())) < 1.0


def test_alignment_rows_and_rejection_reasons(aligned_street):
    with Store(aligned_street.database) as s:
        rows = alignments(s)
        statuses = s.pairs()
    assert {r["model"] for r in rows} == {"5dof", "8dof"}  # both models win somewhere
    for r in rows:
        assert r["num_inliers"] >= 80 and r["num_inliers"] <= r["num_epipolar"] <= r["num_matches"]
        assert r["num_inliers"] == max(r["inliers_5dof"], r["inliers_8dof"])
        assert r["H"].shape == (3, 3) and abs(r["H"][2, 2] - 1) < 1e-9
        assert r["sigma_x"] > 0 and r["sigma_y"] > 0 and 0 < r["rmse_px"] < 3
    rejected = [p for p in statuses if p[5] == "rejected"]
    assert rejected and all(p[6] for p in rejected)
    assert all(p[6].startswith(("too few inliers", "inliers too concentrated")) for p in rejected)


def test_rerun_does_nothing(aligned_street, copy_workspace):
    ws = copy_workspace(aligned_street)
    before = cd_rows(ws.database)
    counts = align.main(ws, AlignOptions(progress=False))
    assert counts == {"pairs": 0, "aligned": 0, "rejected": 0}
    after = cd_rows(ws.database)
    assert {k: v for k, v in after.items() if k != "cd_runs"} == {k: v for k, v in before.items() if k != "cd_runs"}


def test_changed_options_realign_every_pair(quarter_aligned, copy_workspace):
    ws = copy_workspace(quarter_aligned)
    before = _status(ws)
    counts = align.main(ws, AlignOptions(min_inliers=550, progress=False, num_workers=2))
    assert counts["pairs"] == len(before)
    after = _status(ws)
    assert sum(s == "aligned" for s, _ in after.values()) < sum(s == "aligned" for s, _ in before.values())
    assert any(r and "< 550" in r for _, r in after.values())
    with Store(ws.database) as s:
        assert all(r["num_inliers"] >= 550 for r in alignments(s))


def test_interrupted_run_resumes_where_it_stopped(quarter_aligned, copy_workspace, monkeypatch):
    ws = copy_workspace(quarter_aligned)
    reference = _status(ws)
    with Store(ws.database) as s:
        with s.transaction():
            invalidate(s, "align")
    real = align.align_features
    monkeypatch.setattr(align, "align_features", interrupted_after(real, 30))
    with pytest.raises(KeyboardInterrupt):
        align.main(ws, AlignOptions(progress=False, num_workers=1, write_batch=8))
    partial = _status(ws)
    done = [p for p, (status, _) in partial.items() if status != "selected"]
    assert len(done) == 24  # three full batches of 8 were committed
    with Store(ws.database) as s:
        last = s.runs()[-1]
    counts = last["counts"]
    assert (last["stage"], last["status"]) == ("align", "failed") and counts["aligned"] + counts["rejected"] == 24
    monkeypatch.setattr(align, "align_features", real)
    counts = align.main(ws, AlignOptions(progress=False, num_workers=1))
    assert counts["pairs"] == len(reference) - 24
    assert _status(ws) == reference


def _pair_features(ws, status="aligned"):
    with Store(ws.database) as s:
        pair = s.pairs(status)[0]
        q, m = pair[1], pair[2]
        return (s.keypoints(q)[:, :2], s.descriptors(q), s.keypoints(m)[:, :2], s.descriptors(m))


def test_forced_models(aligned_street):
    kq, dq, km, dm = _pair_features(aligned_street)
    for model in ("5dof", "8dof"):
        r = align_features(kq, dq, km, dm, AlignOptions(model=model), (320, 240), (320, 240), (640, 480))
        assert r.status == "aligned" and r.model == model
        assert (r.inliers_5dof is None) == (model == "8dof") and (r.inliers_8dof is None) == (model == "5dof")


def test_degenerate_pairs_are_rejected_with_a_reason(aligned_street):
    kq, dq, km, dm = _pair_features(aligned_street)
    opts = AlignOptions()
    assert align_features(kq[:0], dq[:0], km, dm, opts).reason == "an image has no keypoints"
    r = align_features(kq[:2], dq[:2], km, dm, opts)
    assert r.status == "rejected" and r.reason.startswith("too few matches")
    # Keypoints all on one vertical line: no homography can be fitted from them.
    line = kq.copy()
    line[:, 0] = 100.0
    r = align_features(line, dq, km, dm, opts)
    assert r.status == "rejected" and r.reason


def test_bad_options_are_input_errors():
    with pytest.raises(InputError, match="--model must be one of auto, 5dof, 8dof, got '7dof'"):
        AlignOptions(model="7dof")
    with pytest.raises(InputError, match="--min-inliers must be at least 4"):
        AlignOptions(min_inliers=2)
