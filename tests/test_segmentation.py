"""Segmentation backends: label maps, superpixels, and TorchScript models the tests script."""

import cv2
import numpy as np
import pytest

from colmap_cd.change import SegmentationCache
from colmap_cd.errors import InputError
from colmap_cd.segmentation.ade20k import ADE20K_ID
from colmap_cd.segmentation.semantic import DEFAULT_EXCLUDED, excluded_ids, semantic_backend
from colmap_cd.segmentation.visual import segment_backend

torch = pytest.importorskip("torch")


def _image():
    img = np.zeros((120, 160, 3), np.uint8)
    img[:60] = (230, 160, 90)  # BGR: blue-ish top half ("sky")
    img[60:] = (60, 90, 160)  # brownish bottom half ("building")
    cv2.rectangle(img, (20, 80), (60, 110), (250, 250, 250), -1)
    return img


class SkyOrBuilding(torch.nn.Module):
    """Logits for 150 ADE20K classes: sky where blue dominates red, building elsewhere."""

    def forward(self, x):
        score = x[:, 2:3] - x[:, 0:1]  # blue - red (RGB input)
        logits = torch.zeros(x.shape[0], 150, x.shape[2], x.shape[3])
        logits[:, 2:3] = score
        logits[:, 1:2] = -score
        return logits


class ColourSegments(torch.nn.Module):
    """Segment ids from quantised brightness: (B, H, W) int64."""

    def forward(self, x):
        return (x.mean(1) * 4).floor().to(torch.int64)


def test_torchscript_semantics(tmp_path):
    path = tmp_path / "semantic.pt"
    torch.jit.script(SkyOrBuilding()).save(str(path))
    labels = semantic_backend(f"torchscript:{path}").predict("x.jpg", _image())
    assert labels.shape == (120, 160) and labels.dtype == np.uint8
    assert (labels[:55] == ADE20K_ID["sky"]).all() and (labels[65:, 100:] == ADE20K_ID["building"]).all()


def test_torchscript_segments(tmp_path):
    path = tmp_path / "segments.pt"
    torch.jit.script(ColourSegments()).save(str(path))
    seg = segment_backend(f"torchscript:{path}").predict(_image())
    assert seg.shape == (120, 160)
    assert len(np.unique(seg)) == 3  # sky, building, white rectangle


def test_torchscript_errors(tmp_path):
    with pytest.raises(InputError, match="no such TorchScript model"):
        semantic_backend(f"torchscript:{tmp_path / 'none.pt'}")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="not a TorchScript model"):
        segment_backend(f"torchscript:{bad}")


def test_label_maps(tmp_path):
    labels = np.full((120, 160), ADE20K_ID["building"], np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), labels)
    backend = semantic_backend(f"labels:{tmp_path}")
    np.testing.assert_array_equal(backend.predict("a.jpg", _image()), labels)
    with pytest.raises(InputError, match="missing or unreadable label map"):
        backend.predict("b.jpg", _image())
    with pytest.raises(InputError, match="label map is 160x120, the image 80x60"):
        backend.predict("a.jpg", _image()[:60, :80])
    with pytest.raises(InputError, match="unknown semantic backend"):
        semantic_backend("deeplab")


def test_superpixels_and_cache(tmp_path):
    for spec in ("felzenszwalb", "slic"):
        seg = segment_backend(spec).predict(_image())
        assert seg.shape == (120, 160) and len(np.unique(seg)) >= 3
    calls = []
    cache = SegmentationCache(tmp_path, "segments", "felzenszwalb:test")

    def compute():
        calls.append(1)
        return segment_backend("felzenszwalb").predict(_image())
    first = cache.get(7, compute)
    second = cache.get(7, compute)
    np.testing.assert_array_equal(first, second)
    assert len(calls) == 1


def test_excluded_class_names():
    ids = excluded_ids(DEFAULT_EXCLUDED)
    assert ADE20K_ID["sky"] in ids and ADE20K_ID["car"] in ids and ADE20K_ID["building"] not in ids
    with pytest.raises(InputError, match="unknown ADE20K class names: spaceship"):
        excluded_ids(["sky", "spaceship"])
