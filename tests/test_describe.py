"""Global descriptors: VLAD's parts on constructed data, the describe stage on the sample
street, and a TorchScript network the test scripts itself."""

import numpy as np
import pycolmap
import pytest

from colmap_cd.colmap.map_geometry import headers_of
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.poses import map_centres_and_axes
from colmap_cd.stages import describe
from colmap_cd.stages.describe import (
    DescribeOptions,
    VladModel,
    global_descriptor_backends,
    global_descriptors,
    retrieval_model,
    rootsift,
    train_whitening,
    vlad,
)
from colmap_cd.stages.evidence import point_changes


def test_rootsift_and_vlad_are_normalised():
    rng = np.random.default_rng(0)
    sift = rng.integers(0, 200, (300, 128)).astype(np.uint8)
    r = rootsift(sift)
    np.testing.assert_allclose((r ** 2).sum(1), 1.0, rtol=1e-5)  # sqrt of an L1-normalised vector
    centres = rootsift(rng.integers(0, 200, (8, 128)).astype(np.uint8))
    v = vlad(r, centres)
    assert v.shape == (8 * 128,) and np.isclose(np.linalg.norm(v), 1.0)
    assert not vlad(r[:0], centres).any()


def test_vlad_sums_residuals_per_nearest_centre():
    centres = np.zeros((2, 128), np.float32)
    centres[0, 0], centres[1, 1] = 1.0, 1.0
    d = np.zeros((3, 128), np.float32)
    d[0, 0], d[0, 2] = 1.0, 0.5  # near centre 0, residual +0.5 on dim 2
    d[1, 0], d[1, 3] = 1.0, 0.5  # near centre 0, residual +0.5 on dim 3
    d[2, 1], d[2, 4] = 1.0, -0.5  # near centre 1, residual -0.5 on dim 4
    v = vlad(d, centres).reshape(2, 128)
    # After intra-normalisation each centre's block has norm 1; signed square roots follow.
    assert np.allclose(v[0, 2], v[0, 3]) and v[0, 2] > 0 and v[1, 4] < 0
    assert np.count_nonzero(v) == 3


def test_whitening_keeps_enough_images_per_dimension():
    x = np.random.default_rng(1).normal(size=(48, 200)).astype(np.float32)
    mean, projection = train_whitening(x, 256, 0.5, 0.1, images_per_dim=6)
    assert projection.shape == (200, 8)
    _, projection = train_whitening(x, 256, 0.5, 0.1, images_per_dim=1)
    assert projection.shape == (200, 47)


def test_vlad_model_round_trip():
    rng = np.random.default_rng(2)
    model = VladModel(rng.random((4, 128), np.float32), rng.random(512, np.float32), rng.random((512, 3), np.float32))
    back = VladModel.from_bytes(model.to_bytes())
    for name in ("centres", "mean", "projection"):
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))


def _covisibility(ws):
    model = pycolmap.Reconstruction(ws.sparse)
    ids = sorted(model.reg_image_ids())
    points = [{p.point3D_id for p in model.images[i].points2D if p.has_point3D()} for i in ids]
    shared = np.array([[len(a & b) / max(1, min(len(a), len(b))) for b in points] for a in points])
    _, axes = map_centres_and_axes(headers_of(model), ids)
    return ids, shared, axes


def test_describe_separates_covisible_map_images(propagated_street):
    with Store(propagated_street.database) as s:
        (spec,) = global_descriptor_backends(s)
        descriptors = global_descriptors(s, spec)
        assert retrieval_model(s, spec) is not None
    ids, shared, axes = _covisibility(propagated_street)
    assert set(descriptors) == set(ids) and spec.startswith("vlad:k=64")
    X = np.stack([descriptors[i] for i in ids])
    np.testing.assert_allclose(np.linalg.norm(X, axis=1), 1.0, rtol=1e-5)
    S = X @ X.T
    iu = np.triu_indices(len(ids), 1)
    facing = (axes @ axes.T)[iu] > np.cos(0.4)
    covisible = S[iu][(shared[iu] > 0.1) & facing]
    unrelated = S[iu][(shared[iu] == 0) & facing]
    # Measured on seed 0: co-visible median 0.63, unrelated 95th percentile 0.16 (the rho of 0.25
    # propagate takes is the bound).
    assert np.median(covisible) > 0.58 and np.percentile(unrelated, 95) < 0.25


def test_describe_rerun_and_changed_options(propagated_street, copy_workspace):
    ws = copy_workspace(propagated_street)
    assert describe.main(ws, DescribeOptions(progress=False))["described"] == 0
    counts = describe.main(ws, DescribeOptions(clusters=16, progress=False))
    assert counts["described"] == 48 and "k=16" in counts["backend"]
    with Store(ws.database) as s:
        assert global_descriptor_backends(s) == [counts["backend"]]
        assert point_changes(s) == []  # propagation depended on the old descriptors


torch = pytest.importorskip("torch")


class MeanColour(torch.nn.Module):
    """A tiny 'global descriptor network': mean colour of each image quadrant, plus a bias
    the test changes to make new weights."""

    def __init__(self, bias: float = 0.0):
        super().__init__()
        self.bias = bias

    def forward(self, x):
        h, w = x.shape[2] // 2, x.shape[3] // 2
        quadrants = [x[:, :, :h, :w], x[:, :, :h, w:], x[:, :, h:, :w], x[:, :, h:, w:]]
        return torch.cat([q.mean(dim=(2, 3)) for q in quadrants], dim=1) + self.bias


def test_torchscript_global_descriptors(propagated_street, copy_workspace, tmp_path):
    ws = copy_workspace(propagated_street)
    path = tmp_path / "global.pt"
    torch.jit.script(MeanColour()).save(str(path))
    options = DescribeOptions(backend=f"torchscript:{path}", batch_size=5, progress=False)
    counts = describe.main(ws, options)
    assert counts["described"] == 48 and counts["backend"].startswith("torchscript:sha256=")
    with Store(ws.database) as s:
        descriptors = global_descriptors(s, counts["backend"])
    assert len(descriptors) == 48 and all(d.shape == (12,) for d in descriptors.values())
    # Batched and one-by-one give the same descriptors.
    network = describe.TorchScriptGlobal(path, options.input_size)
    from colmap_cd.colmap.workspace import ImageReader
    with Store(ws.database) as s:
        reader = ImageReader(ws, s)
        first = sorted(descriptors)[:3]
        images = [reader.read(i)[0] for i in first]
    for i, single in zip(first, [network.describe_batch([im])[0] for im in images]):
        np.testing.assert_allclose(single, descriptors[i], atol=1e-6)
    assert describe.main(ws, options)["described"] == 0
    # New weights at the same path: everything is described again.
    torch.jit.script(MeanColour(bias=0.5)).save(str(path))
    counts = describe.main(ws, options)
    assert counts["described"] == 48


class WrongShape(torch.nn.Module):
    def forward(self, x):
        return x.mean(dim=1)  # (B, h, w), not (B, D)


def test_torchscript_global_wrong_output_is_an_input_error(propagated_street, copy_workspace, tmp_path):
    ws = copy_workspace(propagated_street)
    path = tmp_path / "wrong.pt"
    torch.jit.script(WrongShape()).save(str(path))
    with pytest.raises(InputError, match=r"expected \(\d+, D\) global descriptors"):
        describe.main(ws, DescribeOptions(backend=f"torchscript:{path}", progress=False))


def test_bad_backend_spec():
    with pytest.raises(InputError, match="--global must be vlad or torchscript:PATH"):
        DescribeOptions(backend="netvlad")
