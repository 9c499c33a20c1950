"""Segmentation backends: label maps, superpixels, and TorchScript models the tests script."""

import cv2
import numpy as np
import pytest

from colmap_cd.colmap.workspace import ImageReader
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.segmentation.ade20k import ADE20K_ID
from colmap_cd.kernel.segmentation.semantic import DEFAULT_EXCLUDED, excluded_ids, semantic_backend
from colmap_cd.kernel.segmentation.visual import segment_backend
from colmap_cd.kernel.torchscript import model_spec
from colmap_cd.stages.segmentation_cache import SegmentationCache, precompute_batched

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


class SkyWhenBatched(torch.nn.Module):
    """Sky everywhere when called with more than one image, building for a single image: shows
    whether images really share a forward pass."""

    def forward(self, x):
        logits = torch.full((x.shape[0], 150, x.shape[2], x.shape[3]), -1.0)
        logits[:, 1] = 0.0
        logits[:, 2] = float(x.shape[0]) - 1.5
        return logits


class WrongBatch(torch.nn.Module):
    def forward(self, x):
        return torch.zeros(1, 150, x.shape[2], x.shape[3])


def test_torchscript_batches_images_of_one_size(tmp_path):
    path = tmp_path / "semantic.pt"
    torch.jit.script(SkyOrBuilding()).save(str(path))
    backend = semantic_backend(f"torchscript:{path}")
    images = [_image(), _image()[:, ::-1].copy(), cv2.resize(_image(), (80, 60)), _image()[::-1].copy()]
    batched = backend.predict_batch(images)
    assert [b.shape for b in batched] == [(120, 160), (120, 160), (60, 80), (120, 160)]
    for image, labels in zip(images, batched):
        np.testing.assert_array_equal(labels, backend.predict("x.jpg", image))
    segments = tmp_path / "segments.pt"
    torch.jit.script(ColourSegments()).save(str(segments))
    seg_backend = segment_backend(f"torchscript:{segments}")
    for image, ids in zip(images, seg_backend.predict_batch(images)):
        np.testing.assert_array_equal(ids, seg_backend.predict(image))
    wrong = tmp_path / "wrong.pt"
    torch.jit.script(WrongBatch()).save(str(wrong))
    with pytest.raises(InputError, match=r"expected \(2, 150, h, w\) logits, got \(1, 150, 384, 512\)"):
        semantic_backend(f"torchscript:{wrong}").predict_batch(images[:2])


def test_precompute_runs_torchscript_in_batches_into_the_cache(aligned_street, copy_workspace, tmp_path):
    ws = copy_workspace(aligned_street)
    path = tmp_path / "batched.pt"
    torch.jit.script(SkyWhenBatched()).save(str(path))
    backend = semantic_backend(f"torchscript:{path}")
    with Store(ws.database, readonly=True) as store:
        query_ids = sorted(store.query_image_dirs())[:5]
        ran = precompute_batched(ws, store, {"semantics": backend, "segments": segment_backend("slic")},
                                 query_ids, batch_size=4, progress=False)
        image = ImageReader(ws, store).read(query_ids[0])[0]
    assert ran == 5  # superpixels are not batched: they run in the pair workers
    cache = SegmentationCache(ws.root, "semantics", backend.spec)
    labels = [cache.get(i, lambda: pytest.fail("not cached")) for i in query_ids]
    # Four images shared one pass (sky), the fifth ran alone (building).
    assert all((lab == ADE20K_ID["sky"]).all() for lab in labels[:4])
    assert (labels[4] == ADE20K_ID["building"]).all() and labels[4].shape == image.shape[:2]


def test_detect_with_torchscript_semantics_in_worker_processes(detected_street, copy_workspace, tmp_path):
    """torch runs in the main process only (batched pre-processing); the forked pair workers
    read its results from the cache."""
    from colmap_cd.stages import detect
    ws = copy_workspace(detected_street)  # its superpixel cache comes along
    with Store(ws.database) as s, s.transaction():  # 16 pairs are enough to run two workers
        keep = "SELECT pair_id FROM cd_pairs WHERE status = 'detected' ORDER BY pair_id LIMIT 16"
        for table in ("cd_feature_votes", "cd_pair_masks", "cd_alignments", "cd_pairs"):
            s.conn.execute(f"DELETE FROM {table} WHERE pair_id NOT IN ({keep})")
    path = tmp_path / "semantic.pt"
    torch.jit.script(SkyOrBuilding()).save(str(path))
    options = detect.DetectOptions(semantics=f"torchscript:{path}", num_workers=2, progress=False)
    counts = detect.main(ws, options)
    with Store(ws.database, readonly=True) as s:
        image_ids = {i for (_, query_id, map_id, *_) in s.pairs("detected") for i in (query_id, map_id)}
    cache = SegmentationCache(ws.root, "semantics", model_spec(path))
    assert counts["detected"] == counts["pairs"] == 16
    assert len(list(cache.folder.glob("*.png"))) == len(image_ids)


def test_torchscript_backends_are_keyed_on_the_file_content(tmp_path):
    """New weights at the same path get another identity (cache folder and recorded options),
    the same weights at another path the same one."""
    path = tmp_path / "model.pt"
    torch.jit.script(SkyOrBuilding()).save(str(path))
    first = semantic_backend(f"torchscript:{path}").spec
    copy = tmp_path / "elsewhere.pt"
    copy.write_bytes(path.read_bytes())
    assert semantic_backend(f"torchscript:{copy}").spec == first
    torch.jit.script(ColourSegments()).save(str(path))
    assert segment_backend(f"torchscript:{path}").spec != first
    assert SegmentationCache(tmp_path, "semantics", first).folder != SegmentationCache(
        tmp_path, "semantics", segment_backend(f"torchscript:{path}").spec).folder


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
    assert len(calls) == 1 and cache.has(7) and not cache.has(8)
    # Ids beyond 16 bits are renumbered (same regions), not lost.
    wide = np.where(_image()[..., 0] > 100, 70000, -3).astype(np.int64)
    stored = cache.put(9, wide)
    np.testing.assert_array_equal(cache.get(9, compute), stored)
    assert len(np.unique(stored)) == 2 and ((stored == stored[0, 0]) == (wide == wide[0, 0])).all()


def test_felzenszwalb_gives_scikit_images_segments(street):
    """The compiled Felzenszwalb segments the street's map and query images as scikit-image does:
    the same ids at every pixel, in colour and in grey, at the defaults and finer."""
    from skimage.segmentation import felzenszwalb as skimage_felzenszwalb

    from colmap_cd.kernel.segmentation.felzenszwalb import felzenszwalb
    paths = (sorted((street / "map" / "images").glob("*.jpg"))[:3]
             + sorted((street / "queries" / "images").glob("*.jpg"))[:3])
    assert len(paths) == 6
    for path in paths:
        rgb = np.ascontiguousarray(cv2.imread(str(path))[..., ::-1])
        for scale, sigma, min_size in [(400, 0.8, 400), (100, 0.5, 50)]:
            ours = felzenszwalb(rgb, scale, sigma, min_size)
            theirs = skimage_felzenszwalb(rgb, scale=scale, sigma=sigma, min_size=min_size)
            assert ours.dtype == np.int32 and ours.max() > 10
            np.testing.assert_array_equal(ours, theirs, err_msg=f"{path.name} {scale} {sigma} {min_size}")
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        np.testing.assert_array_equal(felzenszwalb(grey, 400, 0.8, 400),
                                      skimage_felzenszwalb(grey, scale=400, sigma=0.8, min_size=400, channel_axis=None))


@pytest.mark.parametrize("num_pixels", [0, 1, 300, 640 * 480, 1024 * 683])
def test_felzenszwalb_sorts_its_edges_as_numpy_does(num_pixels):
    """The radix sort of the edge keys gives numpy's order: by weight, equal weights (most of a
    flat image's edges are 0) in edge order, whatever the number of index bits."""
    from colmap_cd.kernel.segmentation.felzenszwalb import _sorted_keys
    num_edges = 4 * num_pixels
    index_bits = num_edges.bit_length()
    rng = np.random.default_rng(num_pixels)
    weights = np.where(rng.random(num_edges) < 0.4, 0.0, rng.exponential(0.05, num_edges)).round(rng.integers(2, 9))
    keys = (weights.view(np.uint64) & ~np.uint64((1 << index_bits) - 1)) | np.arange(num_edges, dtype=np.uint64)
    expected = np.sort(keys.view(np.float64)).view(np.uint64)
    np.testing.assert_array_equal(_sorted_keys(keys.copy(), index_bits), expected)


def test_felzenszwalb_in_opencv_and_here(monkeypatch):
    from colmap_cd.kernel.segmentation import visual
    image = _image()
    ours, opencv = segment_backend("felzenszwalb"), segment_backend("felzenszwalb-opencv")
    assert ours.spec == "felzenszwalb:400,0.8,400" and opencv.spec == "felzenszwalb-opencv:400,0.8,400"
    # The same algorithm: the regions of the top half, the bottom half and the rectangle agree.
    a, b = opencv.predict(image), ours.predict(image)
    assert a.shape == b.shape == (120, 160) and a.dtype == b.dtype == np.int32
    for probe in [(10, 10), (100, 150), (95, 40)]:
        assert ((a == a[probe]) == (b == b[probe])).mean() > 0.95
    monkeypatch.setattr(visual, "_opencv_graph_segmentation", lambda: None)
    with pytest.raises(InputError, match="no contrib modules"):
        segment_backend("felzenszwalb-opencv")


def test_excluded_class_names():
    ids = excluded_ids(DEFAULT_EXCLUDED)
    assert ADE20K_ID["sky"] in ids and ADE20K_ID["car"] in ids and ADE20K_ID["building"] not in ids
    with pytest.raises(InputError, match="unknown ADE20K class names: spaceship"):
        excluded_ids(["sky", "spaceship"])
